"""The ``narrowpass`` command line."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from narrowpass.cli import main
from narrowpass.errors import ConfigError


def test_entry_point_help_lists_commands():
    exe = Path(sys.executable).parent / "narrowpass"
    cmd = [str(exe)] if exe.exists() else [shutil.which("narrowpass") or "narrowpass"]
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, check=True).stdout
    for word in ("plan", "demos", "irl", "irl-eval", "train", "rl-irl", "evaluate", "episode", "map"):
        assert word in out


@pytest.mark.parametrize("command", ["plan", "demos", "irl", "irl-eval", "train", "rl-irl", "evaluate", "episode", "map"])
def test_subcommand_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_plan_prints_status_and_draws(tmp_path, capsys):
    code = main(["plan", "--planner", "rrtconnect", "--time", "5", "--seed", "2",
                 "--plot", str(tmp_path / "p.png"), "--gif", str(tmp_path / "p.gif")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "status       exact" in out and "cost" in out and "0 blocked moves, reached [True, True]" in out
    assert (tmp_path / "p.png").stat().st_size > 1000 and Image.open(tmp_path / "p.gif").n_frames > 10


def test_plan_reports_invalid_start(capsys):
    assert main(["plan", "--planner", "rrt", "--starts", "3", "1", "1", "5", "--time", "1"]) == 3
    assert "invalid start" in capsys.readouterr().out


def test_episode_writes_png_and_gif(tmp_path, capsys):
    assert main(["episode", "--out", str(tmp_path), "--steps", "25", "--seed", "1"]) == 0
    for name in ("map.png", "episode.png", "episode.gif"):
        assert (tmp_path / name).stat().st_size > 1000
    gif = Image.open(tmp_path / "episode.gif")
    assert gif.n_frames == 13  # 26 frames, every second one
    assert "steps        25" in capsys.readouterr().out


def test_map_command_and_errors(tmp_path, capsys):
    assert main(["map", "narrow_passage", "--plot", str(tmp_path / "m.png")]) == 0
    assert "117 rows x 167 cols" in capsys.readouterr().out
    assert main(["map", str(tmp_path / "missing.yaml")]) == 1
    assert "missing.yaml" in capsys.readouterr().err


def test_irl_trains_checkpoints_and_plots(tmp_path, capsys):
    pytest.importorskip("torch")
    demos = tmp_path / "d.h5"
    assert main(["demos", "--n", "3", "--chunk", "3", "--candidates", "2", "--time", "1", "--out", str(demos)]) == 0
    out = tmp_path / "r.pt"
    args = ["irl", "--demos", str(demos), "--out", str(out), "--samples", "4", "--paths", "1", "--iterations", "3",
            "--holdout", "0.34", "--plot", str(tmp_path / "h.png")]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "held-out     Spearman" in text and "effective sample size" in text
    assert out.stat().st_size > 0 and (tmp_path / "h.png").stat().st_size > 1000
    assert main([*args[:-2]]) == 0  # resumes from the finished checkpoint


def test_irl_choice_estimator_additive_network_sample_cache_and_irl_eval(tmp_path, capsys):
    pytest.importorskip("torch")
    from narrowpass.irl.maxent import load_checkpoint, load_reward
    from narrowpass.irl.networks import AdditiveReward

    demos = tmp_path / "d.h5"
    assert main(["demos", "--n", "3", "--chunk", "3", "--candidates", "3", "--time", "1", "--out", str(demos)]) == 0
    out, cache = tmp_path / "r.pt", tmp_path / "cache"
    args = ["irl", "--demos", str(demos), "--out", str(out), "--samples", "4", "--proposal", "planner", "--estimator",
            "choice", "--architecture", "additive", "--pin-shaping", "--hidden", "4", "--iterations", "2",
            "--holdout", "0.34", "--sample-cache", str(cache)]
    assert main(args) == 0
    assert "choice estimator" in capsys.readouterr().out
    config = load_checkpoint(out)["config"]
    assert config.choice_candidates == 3  # the dataset's expert setting
    assert config.pin_shaping
    net = load_reward(out)[0]
    assert isinstance(net, AdditiveReward) and net.detrended
    assert len(list(cache.rglob("episode_*.npz"))) == 3  # every problem's samples kept
    assert main(["irl-eval", "--demos", str(demos), "--rewards", str(out), "--sample-cache", str(cache)]) == 0
    text = capsys.readouterr().out
    assert "choice among 3, additive, pinned" in text and "true reward -c*" in text
    trackers = ["irl", "--demos", str(demos), "--out", str(tmp_path / "t.pt"), "--estimator", "choice"]
    assert main(trackers) == 1  # --proposal trackers is the default: the choice estimator needs planner samples
    assert "proposal='planner'" in capsys.readouterr().err


def test_plan_with_the_shipped_policy(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from narrowpass.planning.policy_planner import DEFAULT_POLICY
    from narrowpass.rl.policy import load_policy

    _, meta = load_policy(DEFAULT_POLICY)
    assert meta["command"].startswith("narrowpass train") and "seed" in meta["config"]
    code = main(["plan", "--planner", "policy", "--time", "60", "--seed", "0", "--gif", str(tmp_path / "p.gif"),
                 "--gif-every", "8"])
    out = capsys.readouterr().out
    # Exit status 0 when both robots arrive, 3 when not (the shipped policy misses this query).
    assert code in (0, 3), out
    assert "planner      policy" in out and ("status       exact" in out) == (code == 0)
    assert Image.open(tmp_path / "p.gif").n_frames > 2
    # behind the safety filter, with the stall escape: no move is refused
    code = main(["plan", "--planner", "policy", "--time", "60", "--seed", "0", "--shield-samples", "8",
                 "--escape-steps", "3", "--stall-steps", "20"])
    out = capsys.readouterr().out
    assert code in (0, 3) and "refused      0 moves (shield interventions" in out, out
    assert "planner      policy + shield 8 + escape 3 on stall 20" in out
    assert main(["plan", "--planner", "rrtconnect", "--shield-samples", "8"]) == 1
    assert "options of --planner policy" in capsys.readouterr().err
    # evaluate names the hybrid
    assert main(["evaluate", "--methods", "policy", "--instances", "1", "--shield-samples", "4", "--escape-steps", "3",
                 "--stall-steps", "20", "--shield", "prioritized"]) == 0
    assert "| policy + shield 4 prioritized + escape 3 on stall 20 | 1 |" in capsys.readouterr().out


def test_evaluate_prints_the_table(capsys):
    code = main(["evaluate", "--methods", "rrtconnect", "--instances", "2", "--time", "2"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "| rrtconnect | 2 | 100 % | 0 |" in out


def test_evaluate_checks_every_option_before_the_first_query(tmp_path, capsys, monkeypatch):
    import narrowpass.evaluate

    def no_queries(*args, **kwargs):
        raise AssertionError("queries ran before the options were checked")

    monkeypatch.setattr(narrowpass.evaluate, "held_out_problems", no_queries)
    for argv, message in [
        (["--methods", "rrtconnect,policy", "--policy", str(tmp_path / "missing.pt")], "missing.pt: file does not exist"),
        (["--methods", "rrtconnect,policy", "--stall-steps", "-1"], "--stall-steps: must be a non-negative integer"),
        (["--methods", "rrtconnect,policy", "--stall-steps", "5"], "--stall-steps: a stall starts an escape: set "
                                                                   "--escape-steps > 0 as well"),
        (["--methods", "rrtconnect,bogus"], "--methods: unknown method(s) ['bogus']"),
        (["--methods", "rrtconnect", "--shield-samples", "4"], "add policy to --methods"),
        (["--methods", "rrtconnect", "--time", "-1"], "--time: must be a positive number of seconds"),
        (["--methods", "rrtconnect", "--time", "nan"], "--time: must be a positive number of seconds"),
    ]:
        assert main(["evaluate", *argv]) == 1, argv
        assert message in capsys.readouterr().err, argv
    monkeypatch.undo()
    assert main(["evaluate", "--methods", "rrtconnect", "--instances", "0"]) == 1
    assert "--instances: must be a positive number of queries, got 0" in capsys.readouterr().err


def test_summary_table_marks_medians_over_no_solved_query():
    from narrowpass.evaluate import QueryResult, format_summary, summarize

    failed = QueryResult("policy", 0, False, 7, math.inf, math.inf, math.inf, 0.5, math.inf, [])
    table = format_summary([summarize([failed])])
    assert "| policy | 1 | 0 % | 7 | – | – | 0.5000 |" in table and "inf" not in table
    with pytest.raises(ConfigError, match="rows"):
        summarize([])


def test_train_calibrates_the_goal_bonus_on_the_demonstrations(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    import json

    demos = tmp_path / "d.h5"
    assert main(["demos", "--n", "2", "--chunk", "2", "--candidates", "2", "--time", "1", "--out", str(demos)]) == 0
    out = tmp_path / "ppo"
    start = tmp_path / "start.pt"
    from narrowpass.envs.pettingzoo import robot_observation_space
    from narrowpass.rl.policy import make_policy, save_policy
    from narrowpass.sim import SimConfig

    save_policy(start, make_policy(robot_observation_space(SimConfig(), 20.0)), {"command": "test"})
    # with a starting policy, --demos serves only the calibration (no behaviour cloning)
    assert main(["train", "--reward", "true", "--demos", str(demos), "--init-policy", str(start), "--goal-bonus", "auto",
                 "--normalize-reward", "--critic-warmup", "32", "--timesteps", "64", "--worlds", "1",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "calibrated on" in printed
    state = torch.load(out / "state.pt", weights_only=True)
    config = json.loads(state["config"])
    assert config["goal_bonus"] > 0 and f"{config['goal_bonus']:g}" in printed
    assert config["normalize_reward"] and config["critic_warmup"] == 32 and "reward_rms" in state
    assert config["demos"] == "" and config["init_policy"] == str(start)
    with pytest.raises(SystemExit):  # argparse refuses a negative bonus
        main(["train", "--reward", "true", "--goal-bonus", "-1", "--out", str(out)])
    assert main(["train", "--reward", "true", "--goal-bonus", "auto", "--out", str(tmp_path / "x")]) == 1
    assert "pass --demos" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["plan", "--planner", "rrtconnect"], ["episode", "--out", "unused"]])
def test_gif_every_must_be_positive(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([*command, "--gif-every", "0"])
    assert info.value.code == 2 and "--gif-every: must be a positive integer, got '0'" in capsys.readouterr().err


def test_errors_name_options_as_typed_but_leave_values_and_paths_alone():
    from narrowpass.cli import _in_option_terms, build_parser

    parser = build_parser()
    cases = [("evaluate", ConfigError("stall_steps", "a stall starts an escape: set escape_steps > 0 as well")),
             ("evaluate", ConfigError("planner", "unknown planner 'first_seed'")),
             ("train", ConfigError("demos", "runs/demo_resets/d.h5 was recorded with demo_resets.")),
             ("train", ConfigError("data", "see stall_steps (not an option of train)"))]
    assert [_in_option_terms(exc, parser, command) for command, exc in cases] == [
        "--stall-steps: a stall starts an escape: set --escape-steps > 0 as well",
        "planner: unknown planner 'first_seed'",
        "--demos: runs/demo_resets/d.h5 was recorded with --demo-resets.",
        "data: see stall_steps (not an option of train)"]

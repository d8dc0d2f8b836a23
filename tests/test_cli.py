"""The ``narrowpass`` command line."""

from __future__ import annotations

import importlib.util
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from narrowpass.cli import main
from narrowpass.core.errors import ConfigError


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


def test_plan_refuses_a_start_in_collision_before_planning(capsys):
    assert main(["plan", "--planner", "rrt", "--starts", "3", "1", "1", "5", "--time", "1"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == (
        "narrowpass plan: error: --starts: robot 0's start (3, 1) is in collision with an obstacle "
        "(map 'narrow_passage', 0.4 m robots)\n")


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


@pytest.mark.slow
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
    if importlib.util.find_spec("tensorboard"):  # live curves beside the checkpoint
        from narrowpass.core.scalars import read_scalars

        assert [s for s, _ in read_scalars(tmp_path / "r.pt.tensorboard")["irl/loss"]] == [1, 2, 3]
    assert main([*args[:-2]]) == 0  # resumes from the finished checkpoint


@pytest.mark.slow
def test_irl_choice_estimator_additive_network_sample_cache_and_irl_eval(tmp_path, capsys):
    pytest.importorskip("torch")
    from narrowpass.irl.checkpoint import load_checkpoint, load_reward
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
    (tmp_path / "other").mkdir()  # two checkpoints of one name (several runs' reward.pt): a row each
    (tmp_path / "other" / "r.pt").write_bytes(out.read_bytes())
    assert main(["irl-eval", "--demos", str(demos), "--rewards", str(out), str(tmp_path / "other" / "r.pt"),
                 "--sample-cache", str(cache)]) == 0
    text = capsys.readouterr().out
    assert f"| {out} (" in text and f"| {tmp_path / 'other' / 'r.pt'} (" in text
    assert main(["irl-eval", "--demos", str(demos), "--rewards", str(out), str(out), "--sample-cache", str(cache)]) == 1
    assert "given twice" in capsys.readouterr().err
    trackers = ["irl", "--demos", str(demos), "--out", str(tmp_path / "t.pt"), "--estimator", "choice"]
    assert main(trackers) == 1  # --proposal trackers is the default: the choice estimator needs planner samples
    assert "proposal='planner'" in capsys.readouterr().err


@pytest.mark.slow
def test_plan_with_the_shipped_policy(tmp_path, capsys):
    pytest.importorskip("torch")
    from narrowpass.pipelines.policy_planner import DEFAULT_POLICY
    from narrowpass.rl.masked_policy import load_masked_policy

    _, meta = load_masked_policy(DEFAULT_POLICY)
    assert meta["command"].startswith("narrowpass train") and meta["config"]["policy"]["mask_rule"] == "convention"
    assert meta["config"]["maps"] == "mix" and meta["config"]["policy"]["guidance"]  # trained across maps
    assert len(meta["config"]["map_mix"]["families"]) == 5  # across every map family (issue 31)
    code = main(["plan", "--planner", "policy", "--time", "60", "--seed", "0", "--gif", str(tmp_path / "p.gif"),
                 "--gif-every", "8"])
    out = capsys.readouterr().out
    # The shipped masked policy solves the reference query of seed 0 (exit status 0; 3 would be unsolved),
    # deterministically (its actions are drawn from the query's seed), and its own masks leave the
    # simulator nothing to refuse.
    assert code == 0, out
    assert "planner      policy" in out and "status       exact" in out, out
    assert "cost         24.451 m" in out and "iterations 111" in out, out
    assert "refused      0 moves\n" in out, out
    # 111 decisions, a robot moving in each of them
    assert "executed     111 env steps, 0 blocked moves, reached [True, True]" in out, out
    assert Image.open(tmp_path / "p.gif").n_frames == 14  # 111 steps, every 8th frame
    assert main(["plan", "--planner", "rrtconnect", "--no-mask"]) == 1
    assert "options of --planner policy" in capsys.readouterr().err
    # the safety filter and the escape left with the squashed-Gaussian policy they were for
    with pytest.raises(SystemExit):
        main(["plan", "--planner", "policy", "--shield-samples", "8"])
    assert "unrecognized arguments: --shield-samples" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_prints_the_table(capsys):
    code = main(["evaluate", "--methods", "rrtconnect", "--instances", "2", "--time", "2"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "| rrtconnect | 2 | 100 % | 0 |" in out


def test_evaluate_checks_every_option_before_the_first_query(tmp_path, capsys, monkeypatch):
    import narrowpass.pipelines.evaluate

    def no_queries(*args, **kwargs):
        raise AssertionError("queries ran before the options were checked")

    monkeypatch.setattr(narrowpass.pipelines.evaluate, "held_out_problems", no_queries)
    for argv, message in [
        (["--methods", "rrtconnect,policy", "--policy", str(tmp_path / "missing.pt")], "missing.pt: file does not exist"),
        (["--methods", "rrtconnect,bogus"], "--methods: unknown method(s) ['bogus']"),
        (["--methods", "rrtconnect", "--no-mask"], "add policy to --methods"),
        (["--methods", "rrtconnect", "--time", "-1"], "--time: must be a positive number of seconds"),
        (["--methods", "rrtconnect", "--time", "nan"], "--time: must be a positive number of seconds"),
    ]:
        assert main(["evaluate", *argv]) == 1, argv
        assert message in capsys.readouterr().err, argv
    monkeypatch.undo()
    assert main(["evaluate", "--methods", "rrtconnect", "--instances", "0"]) == 1
    assert "--instances: must be a positive number of queries, got 0" in capsys.readouterr().err


def test_summary_table_marks_medians_over_no_solved_query():
    from narrowpass.pipelines.evaluate import QueryResult, format_summary, summarize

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
    from narrowpass.rl.masked_policy import MaskedPolicy, save_masked_policy

    save_masked_policy(start, MaskedPolicy(), {"command": "test"})
    # --demos serves only the calibration here (not GAIL's or AIRL's discriminator, nor demo resets)
    assert main(["train", "--reward", "true", "--demos", str(demos), "--init-policy", str(start), "--goal-bonus", "auto",
                 "--normalize-reward", "--critic-warmup", "32", "--timesteps", "128", "--worlds", "1",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "calibrated on" in printed
    if importlib.util.find_spec("tensorboard"):  # live curves in the run folder
        from narrowpass.core.scalars import read_scalars

        assert {"loss/policy", "loss/value", "time/steps_per_s"} <= set(read_scalars(out / "tensorboard"))
    state = torch.load(out / "state.pt", weights_only=True)
    config = json.loads(state["config"])
    assert config["goal_bonus"] > 0 and f"{config['goal_bonus']:g}" in printed
    assert config["normalize_reward"] and config["critic_warmup"] == 32 and json.loads(state["scale"])["count"] > 100
    assert config["demos"] == "" and config["init_policy"] == str(start)
    with pytest.raises(SystemExit):  # argparse refuses a negative bonus
        main(["train", "--reward", "true", "--goal-bonus", "-1", "--out", str(out)])
    capsys.readouterr()
    assert main(["train", "--reward", "true", "--goal-bonus", "auto", "--out", str(tmp_path / "x")]) == 1
    assert "--goal-bonus: 'auto' calibrates on demonstrations: give demos" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["plan", "--planner", "rrtconnect"], ["episode", "--out", "unused"]])
def test_gif_every_must_be_positive(command, capsys):
    with pytest.raises(SystemExit) as info:
        main([*command, "--gif-every", "0"])
    assert info.value.code == 2 and "--gif-every: must be a positive integer, got '0'" in capsys.readouterr().err


def test_errors_name_the_field_as_the_option_typed_by_exact_lookup():
    """A ConfigError names a field; the command line writes it as the flag of that field (nested
    fields by their path or name), and leaves a field that is no option, and the message, alone."""
    from narrowpass.cli import COMMANDS, build_parser
    from narrowpass.cli.common import in_option_terms, option_flags

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction)).choices
    import importlib

    def flags(command):
        return option_flags(importlib.import_module(COMMANDS[command].module), sub[command])

    cases = [("train", ConfigError("demo_resets", "resets to demonstration states need a time_penalty of 0")),
             ("evaluate", ConfigError("planner", "unknown planner 'first_seed'")),
             ("train", ConfigError("policy.view_pixels", "must be 100, 50 or 25")),  # a nested config's field
             ("train", ConfigError("view_pixels", "must be 100, 50 or 25")),  # raised by the nested config itself
             ("train", ConfigError("discriminator.reward_form", "must be 'log_d' or 'logit', got 'x'")),
             ("train", ConfigError("seeds", "must be a range")),  # MapMix.seeds is --map-seeds
             ("demos", ConfigError("cost.w_clearance", "must be a non-negative number")),
             ("demos", ConfigError("chunk_size", "must be a positive integer")),
             ("irl", ConfigError("samples_per_problem", "must be a positive integer")),
             ("plan", ConfigError("time_budget", "must be a positive number of seconds")),
             ("plan", ConfigError("cell_size", "must be a positive finite number")),  # a hand-declared option
             ("train", ConfigError("data", "see policy_steps (not an option of train)"))]
    assert [in_option_terms(exc, flags(command)) for command, exc in cases] == [
        "--demo-resets: resets to demonstration states need a time_penalty of 0",
        "planner: unknown planner 'first_seed'",
        "--view-pixels: must be 100, 50 or 25",
        "--view-pixels: must be 100, 50 or 25",
        "--disc-reward: must be 'log_d' or 'logit', got 'x'",
        "--map-seeds: must be a range",
        "--w-clearance: must be a non-negative number",
        "--chunk: must be a positive integer",
        "--samples: must be a positive integer",
        "--time: must be a positive number of seconds",
        "--cell-size: must be a positive finite number",
        "data: see policy_steps (not an option of train)"]


def test_train_refuses_an_option_of_another_learner_naming_whose_it_is(tmp_path, capsys):
    """One rule derived from the configs: an option given that the chosen --algo's config lacks."""
    for argv, words in [(["--algo", "bc", "--timesteps", "5"], "--timesteps is an option of --algo ppo and dagger, "
                                                               "not of --algo bc"),
                        (["--algo", "bc", "--normalize-reward"], "--normalize-reward is an option of --algo ppo, not "
                                                                 "of --algo bc"),
                        (["--algo", "dagger", "--critic-warmup", "5"], "--critic-warmup is an option of --algo ppo, "
                                                                       "not of --algo dagger"),
                        (["--dagger-iterations", "2"], "--dagger-iterations is an option of --algo dagger, not of "
                                                       "--algo ppo"),
                        (["--algo", "bc", "--shaping", "1.0"], "--shaping is an option of --algo ppo")]:  # even at its default
        assert main(["train", "--demos", "d.h5", *argv, "--out", str(tmp_path / "x")]) == 1, argv
        assert f"narrowpass train: error: --algo: {words}" in capsys.readouterr().err, argv
    assert not (tmp_path / "x").exists()


def test_the_learners_rules_live_in_their_configs():
    """What the command line refuses, the Python API refuses too (narrowpass.rl.config)."""
    from narrowpass.rl.config import BCConfig, DAggerConfig, DiscriminatorConfig, FastPPOConfig, MapMix, MaskedPolicyConfig

    for make, words in [
        (lambda: FastPPOConfig(reward="true", discriminator=DiscriminatorConfig(reward_form="logit")),
         "discriminator.reward_form: configures the discriminator of reward='gail' or 'airl'"),
        (lambda: FastPPOConfig(reward="gail", demos="d.h5", goal_bonus="auto"), "goal_bonus: 'auto' calibrates on a fixed"),
        (lambda: FastPPOConfig(seed=2**64), "seed: must be below 2**63"),
        (lambda: DAggerConfig(bc=BCConfig(demos="d.h5", policy=MaskedPolicyConfig(encoder="nature", view_pixels=50))),
         "encoder: DAgger trains the small encoder"),
        (lambda: DAggerConfig(bc=BCConfig(demos="d.h5", seed=-1)), "seed: must be a non-negative integer"),
        (lambda: DAggerConfig(bc=BCConfig(demos="d.h5")).with_total_timesteps(0), "total_timesteps: must be a positive"),
        (lambda: BCConfig(more_demos=("f.h5",)), "more_demos: are cloned together with demos"),
        (lambda: BCConfig(seed=2**63), "seed: must be below 2**63"),
        (lambda: MapMix(seeds=(0, 2**64)), "seeds: must be below 2**63")]:
        with pytest.raises(ConfigError, match=words.replace("*", r"\*").replace("(", r"\(").replace(")", r"\)")):
            make()
    assert FastPPOConfig(reward="true", demos="d.h5").reads_demos is False
    assert FastPPOConfig(reward="true", demos="d.h5", goal_bonus="auto").reads_demos


def test_ctrl_c_in_train_says_truthfully_what_was_kept(tmp_path, capsys, monkeypatch):
    """Behaviour cloning keeps no checkpoint before its end; DAgger resumes after its last finished
    iteration, PPO from its last checkpoint: the hint says which, and when there is none yet."""
    pytest.importorskip("torch")
    import narrowpass.cli.train as train

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "run"
    for name in ("train_bc", "train_dagger", "train_fast_ppo"):
        monkeypatch.setattr(train, name, interrupted)
    for argv, hint in [(["--algo", "bc", "--demos", "d.h5"], "behaviour cloning keeps no checkpoint before it ends: "
                                                               "run the same command again to start over"),
                       (["--algo", "dagger", "--demos", "d.h5"], "no DAgger iteration had finished: run the same "
                                                                 "command again to start over"),
                       (["--reward", "hand"], "no checkpoint was written yet: run the same command again to start over")]:
        argv = ["train", *argv, "--out", str(out)]
        assert main(argv) == 130
        assert capsys.readouterr().err == f"narrowpass train: interrupted; {hint}: narrowpass {' '.join(argv)}\n"
    out.mkdir()
    for kept, argv, hint in [("policy.pt", ["--algo", "dagger", "--demos", "d.h5"],
                              "run the same command again to resume after the last finished DAgger iteration in --out"),
                             ("state.pt", ["--reward", "hand"],
                              "run the same command again to resume from the last checkpoint in --out")]:
        (out / kept).write_bytes(b"")
        assert main(["train", *argv, "--out", str(out)]) == 130
        assert hint in capsys.readouterr().err


def test_help_lists_every_command_without_importing_one():
    import json

    code = ("import contextlib, io, json, sys\nfrom narrowpass.cli import main\ntext = io.StringIO()\n"
            "with contextlib.redirect_stdout(text), contextlib.suppress(SystemExit):\n    main(['--help'])\n"
            "print(json.dumps([text.getvalue(), sorted(m for m in sys.modules if m.startswith('narrowpass.cli.') "
            "and m != 'narrowpass.cli.common')]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    text, loaded = json.loads(out.strip().splitlines()[-1])
    from narrowpass.cli import COMMANDS

    assert loaded == [] and all(name in text and command.help[:40] in " ".join(text.split())
                                for name, command in COMMANDS.items())


def test_every_command_module_is_short():
    folder = Path(__import__("narrowpass.cli", fromlist=["x"]).__file__).parent
    lengths = {p.name: len(p.read_text().splitlines()) for p in folder.glob("*.py")}
    assert len(lengths) >= 10 and max(lengths.values()) < 250, lengths


# --- every bad input: one line on stderr, before the work ------------------------------------------------------
def _one_error_line(err: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


SEED_OPTIONS = [["plan", "--seed"], ["episode", "--seed"], ["demos", "--seed"], ["irl", "--demos", "d.h5", "--seed"],
                ["irl-eval", "--demos", "d.h5", "--rewards", "r.pt", "--seed"], ["train", "--seed"],
                ["rl-irl", "--demos", "d", "--reward-checkpoint", "r", "--init-policy", "p", "--seed"],
                ["evaluate", "--first-seed"]]


@pytest.mark.parametrize("argv", SEED_OPTIONS, ids=lambda argv: argv[0])
def test_every_seed_option_refuses_a_negative_seed_in_one_line(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([*argv, "-1"])
    assert info.value.code == 2  # "a non-negative integer" (train) or "an integer in [0, 2**63)" (errors.check_seed)
    _one_error_line(capsys.readouterr().err, f"argument {argv[-1]}: must be ", "integer", "got '-1'",
                    f"see 'narrowpass {argv[0]} --help'")


@pytest.fixture
def no_work(monkeypatch):
    """Every command's work raises: what is refused must be refused before it."""
    import importlib

    from narrowpass.cli import COMMANDS

    def work(args):
        raise AssertionError("the work started before the output paths were checked")

    for command in COMMANDS.values():
        monkeypatch.setattr(importlib.import_module(command.module), "run", work)


def test_output_paths_are_checked_before_any_work(tmp_path, capsys, no_work):
    a_file = tmp_path / "map.pgm"
    a_file.write_bytes(b"P5")
    cases = [
        (["plan", "--gif", str(tmp_path)], f"--gif: {tmp_path} is a folder; give a file name"),
        (["plan", "--gif", str(a_file / "x.gif")], f"--gif: {a_file / 'x.gif'}: {a_file} is a file, not a folder"),
        (["plan", "--plot", str(tmp_path / "out.xyz")], "--plot: ", "extension '.xyz' is not supported; use one of .png"),
        (["plan", "--gif", str(tmp_path / "out.png")], "extension '.png' is not supported; use one of .gif"),
        (["map", "narrow_passage", "--plot", str(tmp_path / "noext")], "--plot: ", "has no extension"),
        (["episode", "--out", str(a_file)], f"--out: {a_file} is a file, not a folder"),
        (["demos", "--out", str(tmp_path)], "--out: ", "is a folder; give a file name"),
        (["irl", "--demos", "d.h5", "--plot", str(tmp_path / "r.txt")], "--plot: ", "'.txt' is not supported"),
        (["irl", "--demos", "d.h5", "--sample-cache", str(a_file)], "--sample-cache: ", "is a file, not a folder"),
        (["irl-eval", "--demos", "d", "--rewards", "r", "--sample-cache", str(a_file)], "--sample-cache: "),
        (["train", "--out", str(a_file / "policy")], "--out: ", f"{a_file} is a file, not a folder"),
        (["rl-irl", "--demos", "d", "--reward-checkpoint", "r", "--init-policy", "p", "--out", str(a_file)], "--out: "),
    ]
    for argv, *words in cases:
        assert main(argv) == 1, argv
        _one_error_line(capsys.readouterr().err, f"narrowpass {argv[0]}: error: ", *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.pgm"]  # nothing was written


def test_plan_names_time_as_typed_and_a_start_outside_the_map(capsys):
    assert main(["plan", "--planner", "rrtconnect", "--time", "-1"]) == 1
    _one_error_line(capsys.readouterr().err, "narrowpass plan: error: --time: must be a positive number of seconds")
    assert main(["demos", "--time", "0", "--out", "unused.h5"]) == 1
    _one_error_line(capsys.readouterr().err, "narrowpass demos: error: --time: must be a positive number")
    assert main(["plan", "--planner", "rrtconnect", "--time", "1", "--starts", "-5", "-5", "1", "1"]) == 1
    line = _one_error_line(capsys.readouterr().err, "--starts: robot 0's start (-5, -5) puts its footprint outside the map")
    assert "collision" not in line


def test_starts_and_goals_are_accepted_without_a_scenario_on_any_map(tmp_path, capsys):
    import numpy as np

    free = tmp_path / "room.npy"
    np.save(free, np.zeros((40, 40), dtype=bool))  # 4 m x 4 m, no obstacle
    assert main(["plan", "--map", str(free), "--resolution", "0.1", "--planner", "rrtconnect", "--time", "2",
                 "--starts", "0.5", "0.5", "3.5", "0.5", "--goals", "0.5", "3.5", "3.5", "3.5"]) == 0
    out = capsys.readouterr().out
    assert "problem      room / random" in out and "robot 0 [0.5, 0.5] -> [0.5, 3.5]" in out
    assert "status       exact" in out
    # no --starts/--goals on another map: a random draw too, instead of refusing the default swap
    assert main(["plan", "--map", str(free), "--resolution", "0.1", "--planner", "rrtconnect", "--time", "2"]) == 0
    assert "problem      room / random" in capsys.readouterr().out
    # swap on another map is a crossing of a single-lane place (CrossingScenario): an empty room has none
    assert main(["plan", "--map", str(free), "--resolution", "0.1", "--scenario", "swap"]) == 1
    _one_error_line(capsys.readouterr().err, "no 'swap' crossing found on map 'room'")


def test_ctrl_c_in_demos_says_what_is_saved_and_how_to_resume(tmp_path, capsys, monkeypatch):
    import importlib

    generate = importlib.import_module("narrowpass.demos.generate")  # the module, not the function it exports

    def demonstrate(spec, i, world=None):  # problems 0-1 are skipped at once; Ctrl-C during problem 2
        if i >= 2:
            raise KeyboardInterrupt
        return i, "skipped by the test"

    monkeypatch.setattr(generate, "demonstrate", demonstrate)
    out = tmp_path / "d.h5"
    argv = ["demos", "--n", "4", "--chunk", "2", "--out", str(out)]
    assert main(argv) == 130
    err = capsys.readouterr().err  # the progress bar, then one line
    line = err.strip().splitlines()[-1]
    assert "Traceback" not in err and line == (
        f"narrowpass demos: interrupted: 2 of 4 problems are saved (1 of 2 chunks, in {out}.parts); "
        f"run the same command again to resume: narrowpass demos --n 4 --chunk 2 --out {out}")
    monkeypatch.setattr(generate, "demonstrate", lambda spec, i, world=None: (i, "skipped by the test"))
    assert main(argv) == 0  # the hint is right: the same command resumes and finishes
    assert "resuming: 1 of 2 chunks already done" in capsys.readouterr().out
    assert not Path(f"{out}.parts").exists() and out.exists()


def test_ctrl_c_in_any_command_is_one_line_and_exit_130(capsys, monkeypatch):
    import narrowpass.pipelines.evaluate

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(narrowpass.pipelines.evaluate, "held_out_problems", interrupted)
    assert main(["evaluate", "--methods", "rrtconnect"]) == 130
    assert capsys.readouterr().err == "narrowpass evaluate: interrupted\n"


def test_a_missing_optional_dependency_names_its_extra(capsys, monkeypatch):
    for module, argv, extra in [("torch", ["plan", "--planner", "policy"], "rl"),
                                ("torch", ["evaluate", "--methods", "rrtconnect,policy"], "rl"),
                                ("ompl", ["plan", "--planner", "ompl-rrtconnect"], "ompl"),
                                ("torch", ["irl", "--demos", "d.h5"], "irl"),
                                ("torch", ["train", "--reward", "hand"], "rl"),
                                ("ray", ["demos", "--backend", "ray"], "ray")]:
        with monkeypatch.context() as m:
            m.setitem(sys.modules, module, None)  # import fails as if not installed
            assert main(argv) == 1, argv
        _one_error_line(capsys.readouterr().err, f"needs {module}, which is not installed: pip install "
                                                 f"'narrowpass[{extra}]'")
    # an import that no up-front check foresaw is reported the same way
    import narrowpass.cli.map

    def deep_import(args):
        raise ModuleNotFoundError("No module named 'stable_baselines3'", name="stable_baselines3")

    monkeypatch.setattr(narrowpass.cli.map, "run", deep_import)
    assert main(["map", "narrow_passage"]) == 1
    _one_error_line(capsys.readouterr().err, "this command needs stable_baselines3", "pip install 'narrowpass[sb3]'")


@pytest.mark.parametrize(("command", "words"), [
    ("plan", "policy, each robot on its own observation; needs the rl extra"), ("evaluate", "policy needs the rl extra"),
    ("demos", "needs the ray extra"), ("train", "Needs the rl extra: pip install 'narrowpass[rl]'"),
    ("rl-irl", "Needs the rl extra"), ("irl", "Needs the irl extra: pip install 'narrowpass[irl]'"),
    ("irl-eval", "Needs the irl extra")])
def test_help_names_the_right_extra(command, words, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert words in text and ("irl extra" not in text) == (command not in ("irl", "irl-eval"))
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("MaxEnt deep IRL (needs the irl extra)", "expert's known cost (needs the irl extra)",
                  "behaviour cloning or PPO (needs the rl extra)", "PPO on the learned reward (needs the rl extra)"):
        assert words in text, words


def test_bad_values_found_by_trying_every_command(tmp_path, capsys):
    folder, empty = tmp_path / "adir", tmp_path / "empty.map"
    folder.mkdir()
    empty.write_text("")
    cases = [(["map", str(folder)], "is a folder, not a map file"),
             (["map", str(empty), "--cell-size", "1"], "empty.map: file is empty"),
             (["plan", "--cell-size", "1"], "--cell-size: not used by the built-in map narrow_passage"),
             (["episode", "--steps", "0", "--out", str(tmp_path / "e")], "--steps: must be a positive integer, got 0"),
             (["demos", "--chunk", "0", "--out", str(tmp_path / "x.h5")], "--chunk: must be a positive integer"),
             (["demos", "--w-clearance", "-1", "--out", str(tmp_path / "x.h5")], "--w-clearance: must be a non-negative"),
             (["demos", "--map", str(folder), "--out", str(tmp_path / "x.h5")], "is a folder, not a map file"),
             (["irl", "--demos", str(folder)], "holds no dataset (.h5 file)")]
    for argv, words in cases:
        assert main(argv) == 1, argv
        _one_error_line(capsys.readouterr().err, words)
    assert not (tmp_path / "x.h5.parts").exists()  # a refused run leaves no parts folder to trip the next one
    for argv in (["demos", "--workers", "0"], ["irl", "--demos", "d", "--choice-candidates", "0"]):
        with pytest.raises(SystemExit):
            main(argv)
        _one_error_line(capsys.readouterr().err, "must be a positive integer, got '0'")
    from narrowpass.core.fileio import load_torch_file

    with pytest.raises(ConfigError, match="adir: is a folder, not a reward checkpoint file"):
        load_torch_file(folder, "reward checkpoint", lambda message: ConfigError("rewards", message))


def test_a_pgm_without_its_yaml_warns_in_one_line(tmp_path, capsys):
    import numpy as np

    pixels = np.full((20, 30), 254, dtype=np.uint8)
    pixels[:, :10] = 205  # map_saver's unknown grey
    pixels[:, 25:] = 0
    Image.fromarray(pixels).save(tmp_path / "scan.pgm")
    (tmp_path / "scan.yaml").write_text("image: scan.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    assert main(["map", str(tmp_path / "scan.pgm"), "--resolution", "0.1"]) == 0
    captured = capsys.readouterr()
    _one_error_line(captured.err, "narrowpass map: warning: ", "scan.pgm: 200 pixels have the grey of a ROS map's "
                    "unknown cells", "made 200 of them free", f"load {tmp_path / 'scan.yaml'} instead")
    assert "occupied     16.7%" in captured.out  # as a plain image: only the black fifth
    assert main(["map", str(tmp_path / "scan.yaml")]) == 0  # the YAML reads unknown as occupied
    assert "occupied     50.0%" in capsys.readouterr().out


def test_gif_frames_draw_goals_as_outlines_and_robots_filled(tmp_path):
    import numpy as np

    from narrowpass.envs.render import FREE_RGB, ROBOT_COLORS, frame_scale, render_rgb, save_gif
    from narrowpass.maps import load_map

    grid = load_map("narrow_passage")
    robots, goals = np.array([[1.0, 1.0], [1.0, 5.0]]), np.array([[9.0, 1.0], [9.0, 5.0]])
    frame = render_rgb(grid, robots, goals, 0.4)
    save_gif([frame, frame], tmp_path / "f.gif")
    gif = Image.open(tmp_path / "f.gif")
    s = frame_scale(grid)  # pixels per cell

    def at(picture, xy, dx=0.0):
        col = int((xy[0] + dx - grid.origin[0]) / grid.resolution * s)
        row = int(picture.shape[0] - (xy[1] - grid.origin[1]) / grid.resolution * s)
        return tuple(int(v) for v in picture[row, col])

    for picture in (frame, np.asarray(gif.convert("RGB"))):  # as rendered, and as the GIF stores it
        def pixel(xy, dx=0.0, picture=picture):
            return at(picture, xy, dx)

        for i in range(2):
            assert pixel(goals[i]) == FREE_RGB  # the goal's inside is background
            assert pixel(goals[i], dx=0.2 - 0.5 * grid.resolution / s) == ROBOT_COLORS[i]  # its outline is the robot's
            assert pixel(robots[i]) == ROBOT_COLORS[i]  # the robot is filled
            assert pixel(robots[i], dx=0.1) == ROBOT_COLORS[i]


def test_plan_pictures_replay_the_whole_plan_however_long(tmp_path, capsys):
    """A plan of more than the simulator's 400 steps is replayed to its end for --plot/--gif."""
    import numpy as np

    hall = tmp_path / "hall.npy"
    np.save(hall, np.zeros((30, 480), dtype=bool))  # 48 m x 3 m, no obstacle
    assert main(["plan", "--map", str(hall), "--resolution", "0.1", "--planner", "rrtconnect", "--time", "5",
                 "--starts", "1", "1", "1", "2", "--goals", "47", "1", "47", "2", "--plot", str(tmp_path / "p.png")]) == 0
    out = capsys.readouterr().out
    steps = int(out.split("executable steps of 0.1 s: ")[1].split()[0])
    assert steps > 400, out
    assert f"executed     {steps} env steps, 0 blocked moves, reached [True, True]" in out, out
    assert "warning" not in out

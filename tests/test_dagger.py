"""DAgger with the planner expert (narrowpass.rl.dagger): the expert's labels, the aggregate, resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from narrowpass.maps.grid import OccupancyGrid
from narrowpass.world.actions import ActionSet
from narrowpass.world.sim import SimConfig

ACTIONS = ActionSet(5)


def _index(vx: float, vy: float) -> int:
    return int(np.flatnonzero(np.all(np.isclose(ACTIONS.velocities, (vx, vy)), axis=1))[0])


def test_expert_labels_are_the_first_step_of_the_expert_path_on_an_open_map():
    from narrowpass.rl.dagger import expert_action_labels

    grid = OccupancyGrid(np.zeros((100, 100), dtype=bool), 0.1)
    cfg = SimConfig()
    positions = np.array([[[2.0, 2.0], [2.0, 7.0]], [[2.0, 2.0], [2.0, 9.0]], [[6.0, 2.0], [2.0, 9.0]]])
    goals = np.array([[[6.0, 2.0], [2.0, 9.0]]] * 3)  # a robot not active is parked on its goal
    active = np.array([[True, True], [True, False], [False, False]])
    masks = np.ones((3, 2, ACTIONS.size), dtype=bool)
    targets, failures, _ = expert_action_labels(grid, cfg, positions, goals, active, masks, ACTIONS.velocities, 1, 10,
                                             20_000, np.random.default_rng(0))
    # one straight joint segment, both robots synchronized: robot 0 at 0.95 vmax along x, robot 1
    # (2 m against 4 m) at about half that along y
    assert failures == 0
    assert targets.tolist() == [[_index(1, 0), _index(0, 0.5)], [_index(1, 0), -1], [-1, -1]]
    masks[0, 0, _index(1, 0)] = False  # the nearest valid action instead: (0.5, 0) at 0.45, (1, +-0.5) at 0.50
    targets, _, _ = expert_action_labels(grid, cfg, positions[:1], goals[:1], active[:1], masks[:1], ACTIONS.velocities, 1,
                                      10, 20_000, np.random.default_rng(0))
    assert targets[0, 0] == _index(0.5, 0)


def test_no_label_from_a_plan_that_moves_a_parked_robot():
    """A single-lane corridor with a pocket above its middle. Robot 1 parked in the corridor: the
    joint plan must move it into the pocket and back, which a parked robot cannot do, so no label.
    Robot 1 parked in the pocket: robot 0 passes, labelled with +x."""
    from narrowpass.rl.dagger import expert_action_labels

    occupied = np.ones((30, 100), dtype=bool)  # 10 x 3 m, rows are y
    occupied[12:18, 5:95] = False  # the corridor, y in [1.2, 1.8]
    occupied[18:27, 47:53] = False  # the pocket, x in [4.7, 5.3], y up to 2.7
    grid = OccupancyGrid(occupied, 0.1)
    cfg = SimConfig()
    positions = np.array([[[2.0, 1.5], [5.0, 1.5]], [[2.0, 1.5], [5.0, 2.2]]])
    goals = np.array([[[8.0, 1.5], [5.0, 1.5]], [[8.0, 1.5], [5.0, 2.2]]])
    active = np.array([[True, False], [True, False]])
    masks = np.ones((2, 2, ACTIONS.size), dtype=bool)
    targets, failures, _ = expert_action_labels(grid, cfg, positions, goals, active, masks, ACTIONS.velocities, 1, 10,
                                             20_000, np.random.default_rng(0))
    assert failures == 1
    assert targets.tolist() == [[-1, -1], [_index(1, 0), -1]]


def test_dagger_labels_the_policys_states_counts_its_steps_and_resumes_exactly(tiny_demos, tmp_path):
    from narrowpass.core.errors import ConfigError
    from narrowpass.rl.config import BCConfig, DAggerConfig
    from narrowpass.rl.dagger import DAggerStateError, train_dagger
    from narrowpass.rl.masked_policy import load_masked_policy

    _, demos = tiny_demos
    config = DAggerConfig(bc=BCConfig(demos=str(demos), epochs=2, batch_size=64), iterations=2, rollout_steps=64,
                          num_worlds=2, label_every=4, epochs=1)
    whole = train_dagger(config, tmp_path / "whole", progress=False)
    from dataclasses import replace
    train_dagger(replace(config, iterations=1), tmp_path / "parts", progress=False)
    parts = train_dagger(config, tmp_path / "parts", progress=False)
    a, meta = load_masked_policy(whole)
    b, _ = load_masked_policy(parts)
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), name
    records = meta["history"]
    assert [r["iteration"] for r in records] == [0, 1, 2] and meta["algo"] == "dagger"
    assert [r["env_steps"] for r in records] == [0, 64, 64] and records[-1]["env_steps_total"] == 128
    with np.load(tmp_path / "whole" / "labels_01.npz") as f:
        mask, target = f["mask"], f["target"]
        assert len(target) == records[1]["labels"] > 0 and f["image"].shape[1:] == (4, 25, 25)
    assert mask[np.arange(len(target)), target].all()  # every label is a valid action where it was given
    assert records[2]["aggregate"] == records[0]["demo_steps"] + records[1]["labels"] + records[2]["labels"]

    with pytest.raises(DAggerStateError, match="holds another run"):
        train_dagger(replace(config, label_every=2), tmp_path / "whole", progress=False)
    (tmp_path / "whole" / "dagger.json").unlink()  # the readable copy; the records live in policy.pt
    (tmp_path / "whole" / "labels_01.npz").write_bytes(b"truncated")
    with pytest.raises(DAggerStateError, match="labels_01.npz: not a readable DAgger label file"):
        train_dagger(replace(config, iterations=3), tmp_path / "whole", progress=False)
    with pytest.raises(ConfigError, match="demos"):
        DAggerConfig()
    with pytest.raises(ConfigError, match="label_every"):
        DAggerConfig(bc=BCConfig(demos="d.h5"), label_every=0)
    from narrowpass.rl.config import MaskedPolicyConfig
    from narrowpass.rl.masked_policy import save_masked_policy

    with pytest.raises(ConfigError, match="guidance"):
        DAggerConfig(bc=BCConfig(demos="d.h5", policy=MaskedPolicyConfig(guidance=True)))
    # runs recorded before behaviour cloning's config nested in DAgger's (demos, bc_epochs, batch_size, lr, seed and
    # the policy's config at its top level), and before that the policy's config too (flat view_pixels, mask_rule),
    # go on; one whose flat fields differ does not
    policy, meta = load_masked_policy(parts)
    record = meta["history"][0]["config"]
    bc = record["bc"]
    flat = {**{k: v for k, v in record.items() if k != "bc"}, "demos": bc["demos"], "bc_epochs": bc["epochs"],
            "batch_size": bc["batch_size"], "lr": bc["lr"], "seed": bc["seed"]}
    for old in ({**flat, "policy": bc["policy"]}, {**flat, "view_pixels": 25, "mask_rule": "any"}):
        meta["history"][0]["config"] = old
        save_masked_policy(parts, policy, meta)
        assert train_dagger(config, tmp_path / "parts", progress=False) == parts
    for other in ({"lr": 0.5}, {"bc_epochs": 3}, {"view_pixels": 50}):
        meta["history"][0]["config"] = {**flat, "view_pixels": 25, "mask_rule": "any", **other}
        save_masked_policy(parts, policy, meta)
        with pytest.raises(DAggerStateError, match="holds another run"):
            train_dagger(config, tmp_path / "parts", progress=False)


def test_the_train_command_refuses_ppo_options_for_imitation(tiny_demos, capsys):
    from narrowpass.cli import main

    _, demos = tiny_demos
    for algo, extra, option in (("dagger", ["--goal-bonus", "5"], "--goal-bonus"), ("bc", ["--shaping", "3"], "--shaping"),
                                ("dagger", ["--critic-warmup", "5"], "--critic-warmup")):
        assert main(["train", "--algo", algo, "--demos", str(demos), *extra, "--out", "unused"]) == 1
        assert f"--algo: {option} is an option of --algo ppo, not of --algo {algo}" in capsys.readouterr().err
    # DAgger's policy is configured as PPO's, but its config refuses the guidance input it cannot label
    assert main(["train", "--algo", "dagger", "--guidance", "--demos", str(demos), "--out", "unused"]) == 1
    assert "--guidance: DAgger's policy takes no guidance input" in capsys.readouterr().err
    # across maps it starts from a guided checkpoint, not from the reference map's demonstrations
    assert main(["train", "--algo", "dagger", "--maps", "mix", "--demos", str(demos), "--out", "unused"]) == 1
    assert "--maps: --maps mix needs --init-policy" in capsys.readouterr().err
    assert main(["train", "--algo", "dagger", "--encoder", "nature", "--view-pixels", "50", "--demos", str(demos),
                 "--out", "unused"]) == 1
    assert "--encoder: DAgger trains the small encoder" in capsys.readouterr().err


def test_the_train_command_builds_daggers_config_with_its_rollouts_spread_over_the_iterations(tmp_path, monkeypatch):
    """``--timesteps`` is DAgger's rollout steps in all (DAggerConfig.with_total_timesteps), its
    default DAGGER_TIMESTEPS; behaviour cloning's options go to its nested config."""
    from narrowpass.cli import main
    from narrowpass.cli import train as train_command
    from narrowpass.rl.config import DAGGER_TIMESTEPS, BCConfig, DAggerConfig

    assert DAggerConfig(bc=BCConfig(demos="d.h5"), iterations=3).with_total_timesteps(100).rollout_steps == 34
    built = []
    monkeypatch.setattr(train_command, "train_dagger", lambda config, out, command, parallel: built.append(config) or out)
    base = ["train", "--algo", "dagger", "--demos", "d.h5", "--dagger-iterations", "3", "--out", str(tmp_path / "x")]
    assert main([*base, "--timesteps", "100", "--more-demos", "f.h5", "--seed", "4"]) == 0
    assert main(base) == 0
    assert [c.rollout_steps for c in built] == [34, -(-DAGGER_TIMESTEPS // 3)]
    assert built[0].bc == BCConfig(demos="d.h5", more_demos=("f.h5",), epochs=6, seed=4)  # --bc-epochs: the command's 6

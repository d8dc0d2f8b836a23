"""Live training curves (narrowpass.core.scalars): the learners write their scalars as TensorBoard
event files beside their JSON records, read back here with TensorBoard's own loader; the numbers
in TensorBoard are the JSON record's."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("tensorboard")
torch = pytest.importorskip("torch")

from narrowpass.core.scalars import ScalarLog, read_scalars, tensorboard_folder  # noqa: E402


def test_scalar_log_round_trip_skips_what_is_not_a_finite_number(tmp_path):
    with ScalarLog(tmp_path / "tb") as log:
        log.add("train", {"success": 0.5, "refused": 3, "nan": math.nan, "inf": math.inf, "flag": True, "name": "x",
                          "none": None}, 10)
        log.add("train", {"success": 0.75}, 20)
    assert read_scalars(tmp_path / "tb") == {"train/success": [(10, 0.5), (20, 0.75)], "train/refused": [(10, 3.0)]}


def test_a_disabled_log_writes_nothing(tmp_path):
    log = ScalarLog(tmp_path / "tb", enabled=False)
    log.add("train", {"success": 1.0}, 1)
    log.close()
    assert not log.active and not (tmp_path / "tb").exists()
    ScalarLog(None).add("train", {"success": 1.0}, 1)  # no folder: nothing, no error


def test_the_folder_of_a_run_folder_and_of_a_checkpoint_file(tmp_path):
    assert tensorboard_folder(tmp_path / "run") == tmp_path / "run" / "tensorboard"
    assert tensorboard_folder(tmp_path / "reward.pt") == tmp_path / "reward.pt.tensorboard"


def test_ppo_writes_losses_success_and_throughput_per_update(tmp_path):
    from narrowpass.rl.fast_ppo import FastPPOConfig, train_fast_ppo

    config = FastPPOConfig(num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=1, max_steps=12, checkpoint_every=64,
                           total_timesteps=128)
    train_fast_ppo(config, tmp_path / "ppo", progress=False)
    got = read_scalars(tmp_path / "ppo" / "tensorboard")
    updates = [c for c in json.loads((tmp_path / "ppo" / "curve.json").read_text()) if "update_steps" in c]
    assert [s for s, _ in got["loss/policy"]] == [c["update_steps"] for c in updates] == [64, 128]
    np.testing.assert_allclose([v for _, v in got["loss/value"]], [c["value_loss"] for c in updates], rtol=1e-6)
    np.testing.assert_allclose([v for _, v in got["loss/entropy"]], [c["entropy"] for c in updates], rtol=1e-6)
    assert {"time/steps_per_s", "train/success", "train/refused", "train/reached", "train/length"} <= set(got)


def test_irl_writes_its_loss_and_effective_sample_size_per_update(tmp_path, random_problem_set):
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.maxent import train

    problems = random_problem_set(np.random.default_rng(0), 2, 4, 6, random_log_q=True)
    result = train(problems, IRLConfig(iterations=6, checkpoint_every=3, hidden=8), tmp_path / "reward.pt",
                   progress=False)
    got = read_scalars(tmp_path / "reward.pt.tensorboard")
    assert [s for s, _ in got["irl/loss"]] == list(range(1, 7))
    np.testing.assert_allclose([v for _, v in got["irl/loss"]], [h["loss"] for h in result.history], rtol=1e-6)
    assert {"irl/ess_mean", "irl/ess_min", "irl/seconds"} <= set(got) and "irl/iteration" not in got


def test_behaviour_cloning_writes_each_epochs_losses(tiny_demos, tmp_path):
    from narrowpass.rl.bc import BCConfig, train_bc
    from narrowpass.rl.masked_policy import load_masked_policy

    _, demos = tiny_demos
    path = train_bc(BCConfig(demos=str(demos), epochs=3, seed=0), tmp_path / "bc", progress=False)
    got = read_scalars(tmp_path / "bc" / "tensorboard")
    history = load_masked_policy(path)[1]["history"]
    assert [s for s, _ in got["bc/train_nll"]] == [1, 2, 3]
    np.testing.assert_allclose([v for _, v in got["bc/train_nll"]], [h["train_nll"] for h in history], rtol=1e-6)


def test_ppo_logs_each_robots_return_under_the_training_reward_and_resumes_it_exactly(tmp_path):
    from dataclasses import replace

    from narrowpass.rl.fast_ppo import FastPPOConfig, train_fast_ppo

    config = FastPPOConfig(reward="true", num_worlds=2, n_steps=16, minibatch_size=32, n_epochs=1, max_steps=12,
                           checkpoint_every=64, total_timesteps=192)
    train_fast_ppo(config, tmp_path / "whole", progress=False)
    train_fast_ppo(replace(config, total_timesteps=64), tmp_path / "split", progress=False)
    train_fast_ppo(config, tmp_path / "split", progress=False)  # resumed at 64 steps, mid-episode

    def returns(run):
        return [c["robot_return"] for c in json.loads((tmp_path / run / "curve.json").read_text()) if "update_steps" in c]

    whole = returns("whole")
    assert len(whole) == 3 and all(r is not None and r < 0 for r in whole)  # the true cost: every metre costs
    assert returns("split") == whole
    got = read_scalars(tmp_path / "whole" / "tensorboard")["train/robot_return"]
    np.testing.assert_allclose([v for _, v in got], whole, rtol=1e-6)

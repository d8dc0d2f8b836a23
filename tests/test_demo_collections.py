"""Demonstrations on many maps (a collection: one dataset per map), IRL fitted across them and judged per
map family, and the hand reward scored beside the learned ones (issue 32)."""

from __future__ import annotations

import numpy as np
import pytest

from narrowpass.cli import main
from narrowpass.core.errors import ConfigError

FAST_EXPERT = ["--candidates", "2", "--time", "1"]


@pytest.fixture(scope="module")
def collections(tmp_path_factory):
    """A training collection (2 puzzle maps, 2 problems each) and a fresh one on other maps of two
    families (1 puzzle map, 1 walls map, 1 problem each)."""
    root = tmp_path_factory.mktemp("collections")
    train, fresh = root / "train", root / "fresh"
    assert main(["demos", "--map", "generated:puzzle", "--map-seeds", "0:2", "--n", "2", "--seed", "5", *FAST_EXPERT,
                 "--out", str(train)]) == 0
    for family in ("puzzle", "walls"):
        assert main(["demos", "--map", f"generated:{family}", "--map-seeds", "1000100:1000101", "--n", "1", "--seed",
                     "9", *FAST_EXPERT, "--out", str(fresh / family)]) == 0
    return train, fresh


@pytest.mark.slow
def test_a_collection_is_one_dataset_per_map_seeded_per_map_and_resumes(collections, capsys):
    from dataclasses import replace

    from narrowpass.demos import load_collection
    from narrowpass.demos.generate import GenerationSpec, generate_collection
    from narrowpass.experts.expert import ExpertConfig

    train, _ = collections
    files = sorted(p.name for p in train.iterdir())
    assert files == ["puzzle_0.h5", "puzzle_1.h5"]  # no parts folder is left
    loaded = load_collection([train])
    assert [ds.grid.name for _, ds in loaded] == ["generated-puzzle-0", "generated-puzzle-1"]
    assert [ds.seed for _, ds in loaded] == [5, 7]  # map k's problems: seed + k n, as evaluate's queries
    assert all(len(ds) + len(ds.skipped) == 2 for _, ds in loaded)
    # the same run again keeps every finished dataset; another seed is refused, naming the file and field
    spec = GenerationSpec(n=2, seed=5, expert=ExpertConfig(candidates=2, time_budget=1.0).to_dict())
    maps = [(f"puzzle:{k}", f"generated:puzzle:{k}", {}, 5 + 2 * k) for k in range(2)]
    again = generate_collection(spec, maps, train, progress=False)
    assert [made for _, _, made in again] == [False, False]
    assert [len(ds) for _, ds, _ in again] == [len(ds) for _, ds in loaded]
    with pytest.raises(ConfigError, match=r"puzzle_0.h5 was generated with another seed") as err:
        generate_collection(spec, [(label, source, kw, seed + 1) for label, source, kw, seed in maps], train,
                            progress=False)
    assert err.value.field == "seed"
    with pytest.raises(ConfigError, match=r"puzzle_0.h5 was generated with another store_observations"):
        generate_collection(replace(spec, store_observations=True), maps, train, progress=False)
    # a run stopped between a dataset's merge and its clean-up: the leftover parts folder goes on the rerun
    (train / "puzzle_1.h5.parts").mkdir()
    generate_collection(spec, maps, train, progress=False)
    assert not (train / "puzzle_1.h5.parts").exists()
    capsys.readouterr()
    # what many maps refuse, in the user's words
    assert main(["demos", "--map", "generated:puzzle", "--map-seeds", "0:2", "--out", str(train / "x.h5")]) == 1
    assert "many maps write a folder of datasets" in capsys.readouterr().err
    assert main(["demos", "--map", "generated:puzzle:3", "--map-seeds", "0:2", "--out", str(train / "y.h5")]) == 1
    assert "--map-seeds: is for many maps" in capsys.readouterr().err
    assert main(["demos", "--map", "generated:puzzle", "--map-seeds", "0:2", "--minari", "narrowpass/p-v0",
                 "--out", str(train)]) == 1
    assert "--minari: exports one dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_collection_files_refuse_what_is_not_a_dataset(collections, tmp_path):
    from narrowpass.demos.dataset import collection_files

    train, _ = collections
    assert [p.name for p in collection_files([train / "puzzle_1.h5", train / "puzzle_0.h5"])] == ["puzzle_1.h5",
                                                                                                   "puzzle_0.h5"]
    with pytest.raises(ConfigError, match="holds no dataset"):
        collection_files([tmp_path])
    with pytest.raises(ConfigError, match="no such dataset file or folder"):
        collection_files([tmp_path / "missing"])
    with pytest.raises(ConfigError, match="is given twice"):
        collection_files([train, train / "puzzle_0.h5"])


def test_an_unfinished_collection_and_two_maps_on_one_file_are_refused(tmp_path):
    from narrowpass.demos.dataset import collection_files
    from narrowpass.demos.generate import GenerationSpec, generate_collection

    (tmp_path / "walls_3.h5.parts").mkdir()  # a dataset whose chunks are not merged yet
    with pytest.raises(ConfigError, match=r"unfinished collection: .*walls_3.h5.parts") as err:
        collection_files([tmp_path])
    assert err.value.field == "demos"
    maps = [("rooms/a", "generated:rooms:1", {}, 0), ("rooms_a", "generated:rooms:2", {}, 2)]
    with pytest.raises(ConfigError, match=r"maps 'rooms/a' and 'rooms_a' would both write .*rooms_a.h5") as err:
        generate_collection(GenerationSpec(n=1), maps, tmp_path / "out", progress=False)
    assert err.value.field == "map" and not (tmp_path / "out").exists()


def test_map_group_names_the_family_of_a_generated_map_and_leaves_other_maps_alone():
    from narrowpass.world.map_families import generate_family_map, map_group

    assert map_group("generated-12") == "walls"  # the original generator's maps
    assert map_group("generated-warehouse-1000100") == "warehouse"
    assert map_group(generate_family_map("corridors", 3).grid.name) == "corridors"
    assert map_group("narrow_passage") == "narrow_passage"
    assert map_group("generated-nosuchfamily-3") == "generated-nosuchfamily-3"


@pytest.mark.slow
def test_irl_across_maps_pools_their_problems_and_irl_eval_tables_each_family(collections, tmp_path, capsys,
                                                                              monkeypatch):
    pytest.importorskip("torch")
    from dataclasses import replace

    from narrowpass.demos import load_collection
    from narrowpass.irl.checkpoint import load_checkpoint
    from narrowpass.irl.config import IRLConfig
    from narrowpass.irl.samples import HorizonError, build_problem_sets, build_problems, concat_problems, dataset_parts

    train, fresh = collections
    reward, cache = tmp_path / "r.pt", tmp_path / "cache"
    common = ["--samples", "4", "--proposal", "planner", "--estimator", "choice", "--architecture", "additive",
              "--hidden", "4", "--horizon", "400", "--sample-cache", str(cache)]
    assert main(["irl", "--demos", str(train), "--out", str(reward), "--iterations", "2", "--holdout", "0.25",
                 *common]) == 0
    assert "3 training problems on 2 maps x 4 samples" in capsys.readouterr().out
    meta = load_checkpoint(reward)["meta"]
    assert len(meta["demos"]) == 2 and len(meta["train"]) == 3 and len(meta["test"]) == 1
    # the pooled numbering: dataset 0's problems, then dataset 1's; one pool builds the same sets as one per map
    datasets = [ds for _, ds in load_collection([train])]
    parts = dataset_parts(datasets, [3, 0, 2])
    assert [(ds.grid.name, ids) for ds, ids in parts] == [("generated-puzzle-0", [0]), ("generated-puzzle-1", [0, 1])]
    config = IRLConfig(samples_per_problem=4, proposal="planner", estimator="choice", choice_candidates=2, horizon=400)
    pooled = concat_problems(build_problem_sets(parts, config, progress=False, cache=cache))
    alone = concat_problems([build_problems(ds, config, ids, progress=False, cache=cache) for ds, ids in parts])
    assert len(pooled) == 3 and np.array_equal(pooled.sample_feats, alone.sample_feats)
    # PPO's goal bonus calibrates on every dataset the reward was fitted on, each on its own map
    from narrowpass.rl.config import FastPPOConfig
    from narrowpass.rl.fast_ppo import prepared_config
    from narrowpass.rl.reward import calibrated_goal_bonus

    each = [calibrated_goal_bonus("learned", reward, f, 0.99) for f in meta["demos"]]
    ppo, shown = prepared_config(FastPPOConfig(reward="learned", reward_checkpoint=str(reward), goal_bonus="auto",
                                               gamma=0.99))
    assert ppo.goal_bonus == round(max(each), 3) and shown.startswith("2 datasets: ") and ppo.demos == ""
    # the held-out split of its own datasets, then fresh maps of two families: a table per family and one of all
    assert main(["irl-eval", "--demos", str(train), "--rewards", str(reward), "--sample-cache", str(cache)]) == 0
    assert "1 held-out problems x 4 proposal samples" in capsys.readouterr().out
    assert main(["irl-eval", "--demos", str(fresh), "--all-problems", "--rewards", str(reward), "--horizon", "600",
                 "--sample-cache", str(cache)]) == 0
    text = capsys.readouterr().out
    assert "2 held-out problems (all)" in text and "(2 maps)" in text
    for title in ("puzzle: 1 maps, 1 problems", "walls: 1 maps, 1 problems", "all maps: 2 maps, 2 problems"):
        assert title in text
    assert text.count("| hand reward |") == 3 and text.count("| true reward -c* | 1.000 | 1.000 | 0.000 | 0.000 |") == 3
    # problems that do not fit the horizon: refused, or with --drop-unfit left out (here all of them)
    short = ["irl-eval", "--demos", str(fresh), "--all-problems", "--rewards", str(reward), "--horizon", "20"]
    assert main(short) == 1
    assert "--horizon: episode 0: its demonstration has" in capsys.readouterr().err
    assert main([*short, "--drop-unfit"]) == 1
    assert "--horizon: no held-out problem fits the horizon of 20 steps" in capsys.readouterr().err
    # a training dataset is not fresh; another dataset's numbering is not the reward's held-out split
    assert main(["irl-eval", "--demos", str(train), "--all-problems", "--rewards", str(reward)]) == 1
    assert "a dataset the rewards were trained on" in capsys.readouterr().err
    assert main(["irl-eval", "--demos", str(fresh), "--rewards", str(reward)]) == 1
    assert "numbers the problems of the datasets it was trained on" in capsys.readouterr().err
    # a checkpoint resumes only on the datasets it was fitted on
    assert main(["irl", "--demos", str(fresh), "--out", str(reward), "--iterations", "2", "--holdout", "0.25",
                 *common]) == 1
    assert "it was trained on other datasets (maps, scenarios, seeds)" in capsys.readouterr().err
    # the datasets a checkpoint names are found from any directory (given relative to another one)
    monkeypatch.chdir(train.parent)
    relative = tmp_path / "relative.pt"
    assert main(["irl", "--demos", train.name, "--out", str(relative), "--iterations", "2", "--holdout", "0.25",
                 *common]) == 0
    monkeypatch.chdir(tmp_path)
    assert main(["irl-eval", "--demos", str(train), "--rewards", str(relative), "--sample-cache", str(cache)]) == 0
    assert main(["irl-eval", "--demos", str(train), "--all-problems", "--rewards", str(relative)]) == 1
    capsys.readouterr()
    # a problem whose demonstration outlasts the horizon is left out and recorded with its reason
    dropped = []
    short = build_problem_sets(parts, replace(config, horizon=20), progress=False, dropped=dropped, cache=cache)
    assert [len(ps) for ps in short] == [0, 0]
    assert [(k, e) for k, e, _ in dropped] == [(0, 0), (1, 0), (1, 1)]
    assert all(why.startswith("its demonstration has ") for _, _, why in dropped)
    again = []  # the sample cache remembers them: the same reasons, and without dropping the same refusal
    build_problem_sets(parts, replace(config, horizon=20), progress=False, dropped=again, cache=cache)
    assert again == dropped
    with pytest.raises(HorizonError, match="episode 0: its demonstration has"):
        build_problem_sets(parts, replace(config, horizon=20), progress=False, cache=cache)


def test_the_hand_reward_scores_what_the_simulator_pays(tiny_demos):
    """Replayed in the simulator with its absorbing goal, a demonstration earns, step by step and
    summed, exactly what :class:`HandReward` gives its positions."""
    from dataclasses import replace

    from narrowpass.irl.evaluate import HandReward, pooled_rows
    from narrowpass.world.sim import TwoRobotSim

    ds, _ = tiny_demos
    config = replace(ds.sim_config, absorbing_goal=True, max_steps=10**6)  # a dataset's own, with PPO's parked goal
    hand = HandReward(config)
    with pytest.raises(ConfigError, match="absorbing_goal"):
        HandReward(replace(config, absorbing_goal=False))
    for ep in ds.episodes:
        sim = TwoRobotSim(ds.grid, config)
        sim.reset(ep.starts, ep.goals)
        positions, paid = [sim.positions[0].copy()], []
        for a in ep.actions:
            out = sim.step(a)
            assert (out.collisions == 0).all()  # collision-free: the hand reward's collision term never enters
            positions.append(sim.positions[0].copy())
            paid.append(out.rewards[0].sum())
        positions = np.asarray(positions)
        assert hand.returns(positions[None], ep.goals[None])[0] == pytest.approx(sum(paid), abs=1e-9)
        s = np.concatenate([positions[:-1], np.broadcast_to(ep.goals, positions[:-1].shape)], axis=1)
        s_next = np.concatenate([positions[1:], np.broadcast_to(ep.goals, positions[1:].shape)], axis=1)
        assert np.allclose(hand.transition(s, s_next), paid, atol=1e-12)
    rows = pooled_rows([(1, [{"reward": "a", "epic": 0.2, "spearman_pooled": 1.0, "spearman_per_problem": 1.0,
                              "dard": 0.1, "heldout_loglik": float("nan"), "ess": 1.0, "demo_margin": 0.0,
                              "permutation_p": 1.0}]),
                        (3, [{"reward": "a", "epic": 0.6, "spearman_pooled": 0.0, "spearman_per_problem": 0.5,
                              "dard": 0.1, "heldout_loglik": float("nan"), "ess": 1.0, "demo_margin": 0.0,
                              "permutation_p": 1.0}])])
    assert rows[0]["epic"] == pytest.approx(0.5) and rows[0]["problems"] == 4 and rows[0]["maps"] == 2
    assert rows[0]["spearman_per_problem"] == pytest.approx(0.625) and np.isnan(rows[0]["heldout_loglik"])


def test_the_reward_fitted_across_maps_is_shipped_with_its_record():
    """``data/reward_maps.pt``, the reward of docs/results/irl-quality.md's across-maps entry, loads as a
    reward and is the file its record names."""
    pytest.importorskip("torch")
    import hashlib
    import json
    from pathlib import Path

    import narrowpass
    from narrowpass.irl.checkpoint import load_checkpoint, load_reward

    data = Path(narrowpass.__file__).parent / "data"
    record = json.loads((data / "reward_maps.json").read_text())
    assert hashlib.sha256((data / record["checkpoint"]).read_bytes()).hexdigest() == record["sha256"]
    net, config = load_reward(data / "reward_maps.pt")
    assert config.architecture == "additive" and config.pin_shaping and config.horizon == 1000
    meta = load_checkpoint(data / "reward_maps.pt")["meta"]
    assert len(meta["datasets"]) == 121 and len(meta["dropped"]) == 32


@pytest.mark.slow
def test_the_rl_irl_loop_runs_across_maps_judged_on_maps_the_reward_never_saw(collections, tmp_path, monkeypatch):
    """Issue 32, item 6: the loop's rounds on the maps the reward was fitted on, each problem's rollouts,
    features and true cost on its own map, the reward's figures on held-out maps (per family) and the
    policy's on generated maps against the expert; refusals of datasets that are not the reward's."""
    pytest.importorskip("torch")
    import json
    from dataclasses import replace

    from narrowpass.demos import load_collection
    from narrowpass.irl.features import pad_absorbing
    from narrowpass.pipelines import rl_irl_loop as loop_module
    from narrowpass.pipelines.config import LoopConfig
    from narrowpass.pipelines.evaluate import QueryResult
    from narrowpass.pipelines.map_suite import MapRows
    from narrowpass.pipelines.policy_proposal import MaskedPolicyRollouts
    from narrowpass.rl.config import FastPPOConfig, MapMix, MaskedPolicyConfig

    train, fresh = collections
    reward, cache = tmp_path / "r.pt", tmp_path / "cache"
    assert main(["irl", "--demos", str(train), "--out", str(reward), "--iterations", "2", "--holdout", "0.25",
                 "--validation", "0.25", "--samples", "4", "--proposal", "planner", "--estimator", "choice",
                 "--architecture", "additive", "--hidden", "4", "--horizon", "400", "--sample-cache", str(cache)]) == 0
    # each problem's rollouts stood in for by its demonstration (a policy this small reaches no goal), looked up
    # by its start on the map the sampler is called for: a call with another map's problem fails
    demo_of = {}
    for _, ds in load_collection([train, fresh]):
        for ep in ds.episodes:
            demo_of[ds.grid.name, tuple(np.round(ep.starts.ravel(), 9))] = pad_absorbing(ep.positions, 400)
    calls = []

    def demonstrations(self, grid, starts, goals, n, horizon, rng):
        calls.append(grid.name)
        pos = np.stack([demo_of[grid.name, tuple(np.round(s.ravel(), 9))] for s in starts])
        return np.repeat(pos, n, axis=0), -np.arange(len(starts) * n, dtype=float), np.ones(len(starts) * n, bool)

    monkeypatch.setattr(MaskedPolicyRollouts, "sample", demonstrations)
    evaluated = []

    def fake_evaluate_maps(suite, params=None, parallel=None, out=None, progress=True):
        """Two queries a map: the expert solves both (c* 10), the policy the first (c* 12)."""
        method = suite.evaluation.names[0]
        evaluated.append((suite.maps, method, out, (params or {}).get("policy", {}).get("checkpoint")))
        rows = [QueryResult(method, i, method == "expert" or i == 0, 0, 5.0, 1.1, 5.0, 0.1, 0.1, [],
                            true_cost=10.0 if method == "expert" else 12.0) for i in range(2)]
        return [MapRows(f"{suite.family}:{seed}", "crossing", method, rows) for seed in suite.map_seeds]

    monkeypatch.setattr(loop_module, "evaluate_maps", fake_evaluate_maps)
    ppo = FastPPOConfig(reward="learned", reward_checkpoint=str(reward), goal_bonus=1.0, maps="mix",
                        map_mix=MapMix(seeds=(0, 2), families=("puzzle",), reference_fraction=0.0), num_worlds=2,
                        n_steps=16, minibatch_size=32, n_epochs=1, max_steps=30, checkpoint_every=64,
                        policy=MaskedPolicyConfig(guidance=True))
    config = LoopConfig(ppo=ppo, rounds=1, policy_samples=2, irl_updates=2, ppo_timesteps=64,
                        reward_demos=(str(train),), heldout_demos=(str(fresh),), eval_families=("puzzle", "walls"),
                        eval_map_seeds=range(1000100, 1000101))
    loop = tmp_path / "loop"
    out = loop_module.rl_irl_loop(config, loop, progress=False, sample_cache=cache)
    assert out == loop.resolve() / "round_1" / "ppo" / "policy.pt"
    log = json.loads((loop / "loop.json").read_text())
    assert log["loop"]["eval_map_seeds"] == "1000100:1000101" and log["loop"]["reward_demos"] == [str(train)]
    rec = log["rounds"][1]
    # the reward's figures on the two held-out maps, each family's own and both pooled
    assert rec["maps"] == 2 and set(rec["by_family"]) == {"puzzle", "walls"}
    assert log["rounds"][0]["problems"] == {"train": 2, "validation": 1, "test": 2}
    assert log["rounds"][0]["dropped_problems"] == 0
    assert all(v["maps"] == 1 and -1 <= v["spearman_pooled"] <= 1 for v in rec["by_family"].values())
    assert "spearman_with_rollouts_pooled" in rec and rec["records"] >= 1 and rec["rollouts_reached"] == 1.0
    # rollouts on each map of each split: the two training maps (train and validation) and the two held-out maps
    # (a walls map is named as the first generator named its maps)
    assert set(calls) == {"generated-puzzle-0", "generated-puzzle-1", "generated-puzzle-1000100", "generated-1000100"}
    # the policy against the expert per family: the expert answered into one folder for every round
    assert set(rec["policy"]) == {"puzzle", "walls"}
    fig = rec["policy"]["walls"]
    assert fig["success"] == 0.5 and fig["expert_success"] == 1.0 and fig["both_solved"] == 1
    assert fig["true_cost"] == 12.0 and fig["expert_true_cost"] == 10.0 and fig["cost_over_expert"] == pytest.approx(1.2)
    experts = [o for _, m, o, _ in evaluated if m == "expert"]
    assert set(experts) == {loop.resolve() / "evaluation_expert" / f for f in ("puzzle", "walls")}
    assert {ck for _, m, _, ck in evaluated if m == "policy"} == {str(out)}
    assert (loop / "loop.png").exists()
    # datasets that are not the reward's are refused, naming the field
    with pytest.raises(ConfigError, match="was fitted on 2 datasets that these 2 are not") as err:
        loop_module.rl_irl_loop(replace(config, reward_demos=(str(fresh),), heldout_demos=()), tmp_path / "l2",
                                progress=False, sample_cache=cache)
    assert err.value.field == "reward_demos"
    with pytest.raises(ConfigError, match="on a map the reward was fitted on") as err:
        loop_module.rl_irl_loop(replace(config, heldout_demos=(str(train / "puzzle_0.h5"),)), tmp_path / "l3",
                                progress=False, sample_cache=cache)
    assert err.value.field == "heldout_demos"
    one_map = replace(config, reward_demos=(), heldout_demos=(), eval_families=(), eval_map_seeds=None,
                      ppo=replace(ppo, demos=str(train / "puzzle_0.h5")))
    with pytest.raises(ConfigError, match=r"fitted on 2 datasets \(across maps\).*--reward-demos") as err:
        loop_module.rl_irl_loop(one_map, tmp_path / "l4", progress=False, sample_cache=cache)
    assert err.value.field == "reward_demos"


def test_the_loop_across_maps_refuses_settings_that_do_not_go_with_it():
    from dataclasses import replace

    from narrowpass.pipelines.config import LoopConfig
    from narrowpass.rl.config import FastPPOConfig

    ppo = FastPPOConfig(reward="learned", reward_checkpoint="r.pt", goal_bonus=1.0)
    for fields, field, words in (
            ({}, "demos", "--reward-demos across maps"),
            ({"reward_demos": ("d",), "select_queries": 5}, "select_queries", "judge each round's policy on --eval-families"),
            ({"heldout_demos": ("h",), "ppo": replace(ppo, demos="d")}, "heldout_demos", "across maps"),
            ({"reward_demos": ("d",), "eval_families": ("walls",)}, "eval_map_seeds", "needs the seeds"),
            ({"reward_demos": ("d",), "eval_families": ("walls", "walls"), "eval_map_seeds": range(0, 2)},
             "eval_families", "twice"),
            ({"reward_demos": ("d",), "eval_families": ("lawns",), "eval_map_seeds": range(0, 2)}, "eval_families",
             "lawns"),
            ({"reward_demos": ("d",), "eval_map_seeds": range(0, 2)}, "eval_map_seeds", "is for --eval-families"),
            ({"reward_demos": ("d",), "eval_families": ("walls",), "eval_map_seeds": range(3, 3)}, "eval_map_seeds",
             "holds no map"),
            ({"reward_demos": ("d",), "eval_queries_per_map": 0}, "eval_queries_per_map", "positive")):
        with pytest.raises(ConfigError, match=words) as err:
            LoopConfig(**{"ppo": ppo, **fields})
        assert err.value.field == field, fields
    assert LoopConfig(ppo=ppo, reward_demos=("d",), eval_families=("walls",), eval_map_seeds=range(0, 2)).across_maps

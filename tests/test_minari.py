"""The Minari export (issue 34): a dataset a Minari user loads, recovers the env of, and replays."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("minari")

import narrowpass  # noqa: E402
from narrowpass.core.errors import ConfigError  # noqa: E402
from narrowpass.demos.minari_export import MinariExport, env_kwargs, export_minari  # noqa: E402
from narrowpass.envs.registration import ENV_ID  # noqa: E402
from narrowpass.envs.world import embedded_map  # noqa: E402
from narrowpass.experts.convert import DemonstrationError  # noqa: E402
from narrowpass.maps.grid import OccupancyGrid  # noqa: E402

# What a Minari user runs: Minari and NumPy, nothing of narrowpass imported by hand (the env's entry
# point imports it when the env is made). Prints one JSON line of what it found.
USER_SCRIPT = textwrap.dedent("""
    import json, sys, warnings
    warnings.simplefilter("error")
    import minari
    import numpy as np

    dataset = minari.load_dataset(sys.argv[1])
    meta = dataset.storage.metadata
    loaded_before_recovery = "narrowpass" in sys.modules
    env = dataset.recover_environment()
    report = {"episodes": dataset.total_episodes, "narrowpass_loaded_before_recovery": loaded_before_recovery,
              "metadata": {k: str(meta.get(k)) for k in ("author", "author_email", "code_permalink", "requirements")},
              "episodes_replayed": []}
    for ep in dataset.iterate_episodes():
        options = next(iter(dataset.storage.get_episode_metadata([ep.id])))["options"]
        obs, info = env.reset(options={"starts": ep.infos["positions"][0], "goals": ep.infos["goals"][0]})
        same_options = bool(np.array_equal(options["starts"], ep.infos["positions"][0]))
        observations, infos, rewards, ends = [obs], [info], [], []
        for action in ep.actions:
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs); infos.append(info); rewards.append(reward); ends.append((terminated, truncated))
        positions = np.stack([i["positions"] for i in infos])
        masks = np.stack([i["action_mask"] for i in infos])
        report["episodes_replayed"].append({
            "positions_equal": bool(np.array_equal(positions, ep.infos["positions"])),
            "masks_equal": bool(np.array_equal(masks, ep.infos["action_mask"])),
            "observations_equal": all(bool(np.array_equal(np.stack([o[k] for o in observations]), ep.observations[k]))
                                      for k in ("image", "goal")),
            "rewards_equal": bool(np.array_equal(np.asarray(rewards), ep.rewards)),
            "ends_equal": [list(e) for e in ends] == [[bool(a), bool(b)] for a, b in zip(ep.terminations, ep.truncations)],
            "options_are_the_starts": same_options,
            "observations_in_space": all(dataset.observation_space.contains(o) for o in observations),
        })
    task = dataset.recover_environment(eval_env=True).unwrapped.world.config
    report["eval"] = {"absorbing_goal": task.absorbing_goal, "max_steps": task.max_steps,
                      "same_spaces": env.observation_space == dataset.observation_space}
    print(json.dumps(report))
""")


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def export_quietly(ds, dataset_id: str, settings: MinariExport | None = None) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no missing-metadata (or any other) warning on export
        export_minari(ds, dataset_id, settings or MinariExport())


def test_a_minari_user_loads_recovers_and_replays_every_episode_to_its_positions(tiny_demos, minari_root):
    import minari

    ds, _ = tiny_demos
    export_quietly(ds, "narrowpass/round-trip-v0")
    run = subprocess.run([sys.executable, "-c", USER_SCRIPT, "narrowpass/round-trip-v0"], capture_output=True,
                         text=True, timeout=300, env={**os.environ, "MINARI_DATASETS_PATH": str(minari_root)})
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert report["episodes"] == len(ds) == 3
    assert report["narrowpass_loaded_before_recovery"] is False  # loading the data needs Minari only
    for replayed in report["episodes_replayed"]:
        assert all(replayed.values()), replayed
    assert report["eval"] == {"absorbing_goal": True, "max_steps": 400, "same_spaces": True}
    assert report["metadata"]["author_email"] == "{'not given'}"
    assert report["metadata"]["code_permalink"].startswith(f"narrowpass {narrowpass.__version__}")
    assert report["metadata"]["requirements"] == f"['narrowpass=={narrowpass.__version__}']"

    # what the episodes hold, against the demonstrations they came from
    dataset = minari.load_dataset("narrowpass/round-trip-v0")
    assert dataset.spec.env_spec.id == ENV_ID and dataset.spec.env_spec.kwargs["map"] == "narrow_passage"
    for e, mep in enumerate(dataset.iterate_episodes()):
        demo = ds.episodes[e]
        np.testing.assert_allclose(mep.infos["positions"], demo.positions, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(mep.actions, demo.actions.reshape(-1, 4).astype(np.float32))
        assert mep.terminations[-1] and not mep.terminations[:-1].any() and not mep.truncations.any()
        assert mep.infos["expert_step_cost"].sum() == pytest.approx(demo.cost, rel=1e-9)
        # each robot's own input, as the description says to take it apart (rendered where the env's robots
        # are: the float32 actions move them up to 1e-6 m from the demonstration's float64 ones)
        replayed = replace(ds, episodes=[replace(demo, positions=mep.infos["positions"])])
        images, goal = replayed.robot_observations(0, view_pixels=25)
        np.testing.assert_array_equal(mep.observations["image"].reshape(-1, 2, 4, 25, 25), images)
        np.testing.assert_array_equal(mep.observations["goal"].reshape(-1, 2, 5)[..., :3], goal)
        assert mep.infos["action_mask"].shape == (len(mep) + 1, 2, 25)


def test_without_guidance_and_at_another_view_the_spaces_follow(tiny_demos, minari_root):
    import minari

    ds, _ = tiny_demos
    ds = replace(ds, episodes=ds.episodes[:1])
    export_quietly(ds, "narrowpass/plain-v0", MinariExport(view_pixels=50, guidance=False))
    dataset = minari.load_dataset("narrowpass/plain-v0")
    assert dataset.observation_space["image"].shape == (8, 50, 50)
    assert dataset.observation_space["goal"].shape == (6,)
    env = dataset.recover_environment()
    assert env.observation_space == dataset.observation_space and not env.unwrapped.guidance


def test_bad_ids_are_refused_before_any_work_and_a_failed_export_leaves_nothing(tiny_demos, minari_root):
    ds, _ = tiny_demos
    with pytest.raises(ConfigError, match="^dataset_id: 'narrowpass/no-version' is not a Minari id"):
        export_minari(ds, "narrowpass/no-version")
    one = replace(ds, episodes=ds.episodes[:1])
    export_quietly(one, "narrowpass/taken-v0")
    with pytest.raises(ConfigError, match="^dataset_id: the Minari dataset 'narrowpass/taken-v0' already exists"):
        export_minari(ds, "narrowpass/taken-v0")
    # the third demonstration does not replay (moved goals): the two written before it are removed
    broken = ds.episodes[2]
    broken = replace(broken, positions=broken.positions + np.array([0.0, 1e-3]))
    with pytest.raises(DemonstrationError, match=r"^demonstration 2 \(problem \d+\) does not replay in narrowpass/"):
        export_minari(replace(ds, episodes=[*ds.episodes[:2], broken]), "narrowpass/broken-v0",
                      MinariExport(episodes_per_write=1))
    assert not (minari_root / "narrowpass" / "broken-v0").exists()
    assert (minari_root / "narrowpass" / "taken-v0").exists()
    with pytest.raises(ConfigError, match="^scenario: the dataset's scenario 'swap\\+follow' is not one env scenario"):
        export_minari(replace(ds, scenario="swap+follow"), "narrowpass/mixed-v0")
    with pytest.raises(ConfigError, match="^view_pixels: must be 100, 50 or 25"):
        MinariExport(view_pixels=30)
    with pytest.raises(ConfigError, match="^author_email: must be a non-empty string"):
        MinariExport(author_email=" ")


def test_a_map_other_than_the_reference_is_embedded_in_the_env_spec(tiny_demos):
    ds, _ = tiny_demos
    occupied = ds.grid.occupied.copy()
    occupied[0, 0] = not occupied[0, 0]
    other = OccupancyGrid(occupied, ds.grid.resolution, ds.grid.origin, name="edited")
    kwargs = env_kwargs(replace(ds, grid=other), MinariExport(), recording=True)
    assert kwargs["map"] == embedded_map(other) and json.loads(json.dumps(kwargs)) == kwargs
    assert gym.make(ENV_ID, **kwargs).unwrapped.world.grid == other
    assert env_kwargs(ds, MinariExport(), recording=True)["map"] == "narrow_passage"

"""The generated maps kept on disk (narrowpass.world.map_cache): a cached map is the drawn map, a damaged
entry is drawn again, the cache can be turned off, an unwritable folder only warns, and a change of the code
starts a fresh folder."""

from __future__ import annotations

import numpy as np
import pytest

from narrowpass.rl import map_mix
from narrowpass.rl.config import REFERENCE, family_map_id
from narrowpass.world import geodesic, lattice, map_cache
from narrowpass.world.map_cache import CACHE_ENV, cache_folder, cached_family_grid, cached_map_fact
from narrowpass.world.map_families import MAP_FAMILIES, generate_family_map
from narrowpass.world.sim import SimConfig


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.mark.parametrize("family", list(MAP_FAMILIES))
def test_a_cached_map_is_the_drawn_map(cache, family):
    drawn = generate_family_map(family, 3).grid
    first = cached_family_grid(family, 3)  # drawn and written
    entry = cache_folder() / f"{family}-3.npz"
    assert entry.is_file() and cache_folder().parent == cache
    again = cached_family_grid(family, 3)  # read from the file
    for grid in (first, again):
        assert grid == drawn and grid.name == drawn.name and grid.fingerprint() == drawn.fingerprint()
        assert grid.occupied.dtype == np.bool_ and grid.origin == drawn.origin


def test_the_read_comes_from_the_file(cache, monkeypatch):
    cached_family_grid("puzzle", 1)
    monkeypatch.setattr(map_cache, "generate_family_map", lambda *a: pytest.fail("drawn again"))
    assert cached_family_grid("puzzle", 1) == generate_family_map("puzzle", 1).grid


@pytest.mark.parametrize("damage", [b"", b"not a zip archive", None])
def test_a_damaged_entry_is_drawn_again_and_rewritten(cache, damage):
    good = cached_family_grid("puzzle", 2)
    entry = cache_folder() / "puzzle-2.npz"
    data = entry.read_bytes()
    if damage is None:  # a well-formed file whose cells do not match its fingerprint
        import io

        with np.load(entry) as f:
            arrays = {k: f[k] for k in f.files}
        arrays["cells"] = arrays["cells"] ^ np.uint8(1)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        damage = buf.getvalue()
    else:
        damage = damage or data[: len(data) // 2]  # b"": truncated
    entry.write_bytes(damage)
    assert cached_family_grid("puzzle", 2) == good
    assert entry.read_bytes() != damage
    assert cached_family_grid("puzzle", 2) == good


@pytest.mark.parametrize("off", ["", "off", " off "])
def test_the_cache_can_be_turned_off(tmp_path, monkeypatch, off):
    monkeypatch.setenv(CACHE_ENV, off)
    monkeypatch.chdir(tmp_path)
    assert cache_folder() is None
    assert cached_family_grid("puzzle", 4) == generate_family_map("puzzle", 4).grid
    assert cached_map_fact("puzzle", 4, "probe", lambda: True) is True
    assert list(tmp_path.iterdir()) == []


def test_the_default_folder_is_the_users_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_folder() == tmp_path / "xdg" / "narrowpass" / f"maps-{map_cache.code_version()}"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_folder() == tmp_path / "home" / ".cache" / "narrowpass" / f"maps-{map_cache.code_version()}"


def test_an_unwritable_folder_warns_once_and_still_draws(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache's folder should be")
    monkeypatch.setenv(CACHE_ENV, str(blocker))
    monkeypatch.setattr(map_cache, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="not cached there"):
        grid = cached_family_grid("puzzle", 5)
    assert grid == generate_family_map("puzzle", 5).grid
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cached_family_grid("puzzle", 6)


def test_facts_are_kept_and_a_damaged_one_is_computed_again(cache):
    calls = []

    def compute():
        calls.append(1)
        return False

    assert cached_map_fact("rooms", 7, "probe-r0.4", compute) is False
    assert cached_map_fact("rooms", 7, "probe-r0.4", compute) is False
    assert len(calls) == 1
    (cache_folder() / "rooms-7.probe-r0.4").write_bytes(b"maybe")
    assert cached_map_fact("rooms", 7, "probe-r0.4", lambda: True) is True
    assert (cache_folder() / "rooms-7.probe-r0.4").read_bytes() == b"1"
    with pytest.raises(ValueError, match="fact must be"):
        cached_map_fact("rooms", 7, "../escape", compute)


def test_the_folder_follows_the_code(tmp_path, monkeypatch):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(map_cache, "_PACKAGE", package)
    map_cache.code_version.cache_clear()
    try:
        before = map_cache.code_version()
        (package / "a.py").write_text("x = 2\n")
        map_cache.code_version.cache_clear()
        assert map_cache.code_version() != before
    finally:
        map_cache.code_version.cache_clear()


def test_the_training_mix_reads_both_through_the_cache(cache, monkeypatch):
    config = SimConfig()
    map_id = family_map_id("puzzle", 8)
    monkeypatch.setattr(map_mix, "_GRIDS", {})
    monkeypatch.setattr(map_mix, "_USABLE", {})
    assert map_mix.map_grid(map_id) == generate_family_map("puzzle", 8).grid
    ok = map_mix.usable(map_id, config)
    facts = sorted(p.name for p in cache_folder().iterdir())
    assert facts == ["puzzle-8.npz", f"puzzle-8.usable-r{config.robot_size!r}-m{config.margin!r}-g{config.goal_tolerance!r}"]
    monkeypatch.setattr(map_mix, "_USABLE", {})
    monkeypatch.setattr(map_mix, "sample_problem", lambda *a, **k: pytest.fail("sampled again"))
    assert map_mix.usable(map_id, config) is ok
    assert map_mix.usable(REFERENCE, config) is True


def test_prepare_maps_draws_every_map_of_the_mix(cache, monkeypatch):
    from narrowpass.rl.config import MapMix

    monkeypatch.setattr(map_mix, "_GRIDS", {})
    monkeypatch.setattr(map_mix, "_USABLE", {})
    mix = MapMix(seeds=(10, 13), families=("puzzle", "rooms"))
    config = SimConfig()
    maps, ok = map_mix.prepare_maps(mix, config, progress=False)
    assert maps == 6 and ok == sum(map_mix.usable(family_map_id(f, s), config) for f in ("puzzle", "rooms")
                                   for s in range(10, 13))
    names = {p.name for p in cache_folder().iterdir()}
    assert {f"{f}-{s}.npz" for f in ("puzzle", "rooms") for s in range(10, 13)} <= names
    assert len(names) == 12  # a grid and a fact each
    walls = MapMix(seeds=(0, 2))
    assert map_mix.prepare_maps(walls, config, progress=False)[0] == 2
    assert {"walls-0.npz", "walls-1.npz"} <= {p.name for p in cache_folder().iterdir()}


def test_the_env_steps_alike_with_the_cache_off_and_warm(tmp_path, monkeypatch):
    from narrowpass.rl.config import MapMix

    mix = MapMix(seeds=(20, 23), families=("puzzle", "corridors"), reference_fraction=0.2, episodes_per_map=1)
    config = SimConfig()
    runs = []
    for setting in ("off", str(tmp_path / "c"), str(tmp_path / "c")):  # off, then cold, then warm
        monkeypatch.setenv(CACHE_ENV, setting)
        # as in a fresh process: nothing of the last setting's maps in memory
        for module, name in ((map_mix, "_GRIDS"), (map_mix, "_USABLE"), (geodesic, "_GUIDES"),
                             (geodesic, "_REAL_ROBOT_GUIDES"), (geodesic, "_REAL_ROBOT_FIELDS"), (lattice, "_LATTICES")):
            monkeypatch.setattr(module, name, {})
        env = map_mix.MapMixVecEnv(mix, config, num_worlds=3, seed=4)
        obs, rng, seen = env.reset(), np.random.default_rng(0), []
        for t in range(60):
            obs, reward, done, info = env.step(rng.uniform(-1, 1, (env.num_envs, 2)))
            seen.append((obs["image"].copy(), obs["goal"].copy(), reward.copy(), done.copy(), env.map_of.copy()))
            if t % 15 == 14:  # episodes here outlast the test: each world moves on to its next map now
                for w in range(env.num_worlds):
                    env._draw_map(w)
        assert env.maps_drawn.tolist() == [5, 5, 5]
        runs.append(seen)
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)


def test_train_prepares_only_a_mix(tmp_path, capsys):
    from narrowpass.cli import main

    assert main(["train", "--reward", "hand", "--prepare-maps", "--timesteps", "4096", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err == "narrowpass train: error: --prepare-maps: draws the maps of --maps mix; this run trains on --maps reference\n"
    assert not (tmp_path / "policy.pt").exists()


def test_prepare_maps_needs_the_cache(tmp_path, capsys, monkeypatch):
    from narrowpass.cli import main

    monkeypatch.setenv(CACHE_ENV, "off")
    assert main(["train", "--reward", "hand", "--maps", "mix", "--prepare-maps", "--timesteps", "4096",
                 "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err == ("narrowpass train: error: --prepare-maps: keeps the maps in the map cache, which "
                                       "NARROWPASS_CACHE_DIR turns off\n")


def test_a_folder_it_cannot_enter_is_a_miss(cache, monkeypatch):
    grid = cached_family_grid("puzzle", 9)

    def refuse(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(map_cache.Path, "is_file", refuse)
    monkeypatch.setattr(map_cache, "_WARNED", set())
    assert cached_family_grid("puzzle", 9) == grid
    assert cached_map_fact("puzzle", 9, "probe", lambda: True) is True

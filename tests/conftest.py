"""Fixtures shared by several test modules."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest

# generated maps cached on disk (narrowpass.world.map_cache) go to a folder of this test run, never to
# the user's cache: no test depends on what an earlier run left there (workers the tests start inherit it)
_MAP_CACHE = tempfile.mkdtemp(prefix="narrowpass-test-maps-")
os.environ["NARROWPASS_CACHE_DIR"] = _MAP_CACHE
atexit.register(shutil.rmtree, _MAP_CACHE, True)


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory):
    """``(dataset, path)``: three expert demonstrations on the reference map (2 candidates, 1 s each)."""
    from narrowpass.demos import GenerationSpec, generate
    from narrowpass.demos.dataset import sim_config_to_dict
    from narrowpass.experts.expert import ExpertConfig
    from narrowpass.world.sim import SimConfig

    out = tmp_path_factory.mktemp("demos") / "demos.h5"
    spec = GenerationSpec(n=3, seed=0, chunk_size=3, expert=ExpertConfig(candidates=2, time_budget=1.0).to_dict(),
                          sim_config=sim_config_to_dict(SimConfig()))
    return generate(spec, out, progress=False), out


@pytest.fixture(scope="session")
def random_problem_set():
    """A factory of synthetic IRL problem sets: ``make(rng, problems, samples, steps, random_log_q)``
    draws the demonstrations' and samples' features (then, with ``random_log_q``, the proposal's
    log-densities) from ``rng`` in that order; positions and goals are zeros, no rollouts."""
    import numpy as np

    from narrowpass.irl.features import NUM_FEATURES
    from narrowpass.irl.samples import ProblemSet

    def make(rng, p, j, t, random_log_q=False):
        demo = rng.normal(size=(p, t + 1, 2, NUM_FEATURES)).astype(np.float32)
        samples = rng.normal(size=(p, j, t + 1, 2, NUM_FEATURES)).astype(np.float32)
        log_q, demo_log_q = (rng.normal(size=(p, j)), rng.normal(size=p)) if random_log_q else (np.zeros((p, j)),
                                                                                               np.zeros(p))
        return ProblemSet(demo_feats=demo, sample_feats=samples, log_q=log_q, demo_log_q=demo_log_q,
                          sample_positions=np.zeros((p, j, t + 1, 2, 2)), demo_positions=np.zeros((p, t + 1, 2, 2)),
                          goals=np.zeros((p, 2, 2)), rollout_feats=np.zeros((p, 0, t + 1, 2, NUM_FEATURES), np.float32),
                          rollout_log_q=np.zeros((p, 0)))

    return make

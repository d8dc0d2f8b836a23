"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest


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

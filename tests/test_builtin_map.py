"""The reference narrow-passage map and the validation of its dimensions."""

from __future__ import annotations

import numpy as np
import pytest

from narrowpass.errors import ConfigError
from narrowpass.maps import NarrowPassageSpec, OccupancyGrid, narrow_passage


def free_run(column: np.ndarray, row: int) -> int:
    lo = hi = row
    while lo > 0 and not column[lo - 1]:
        lo -= 1
    while hi < len(column) - 1 and not column[hi + 1]:
        hi += 1
    return hi - lo + 1


def test_reference_dimensions():
    g = narrow_passage()
    assert g.shape == (117, 167) and g.resolution == 0.06 and g.origin == (0.0, 0.0)
    res = g.resolution
    row = int(3.5 / res)
    corridor_cols = [c for c in range(g.width) if 2.5 <= (c + 0.5) * res < 4.1 or 5.9 < (c + 0.5) * res <= 7.5]
    chamber_cols = [c for c in range(g.width) if 4.1 <= (c + 0.5) * res <= 5.9]
    assert {free_run(g.occupied[:, c], row) for c in corridor_cols} == {10}  # 0.60 m
    assert {free_run(g.occupied[:, c], row) for c in chamber_cols} == {30}  # 1.80 m
    # The wall spans the whole height outside the passage; the open areas are free.
    assert g.occupied[0, corridor_cols].all() and g.occupied[-1, chamber_cols].all()
    assert not g.occupied[:, : int(2.5 / res) - 1].any() and not g.occupied[:, int(7.5 / res) + 2 :].any()


def test_world_cell_round_trip():
    g = narrow_passage()
    rc = np.array([[0, 0], [116, 166], [58, 83]])
    np.testing.assert_array_equal(g.world_to_cell(g.cell_to_world(rc)), rc)
    assert g.occupied_at(np.array([[3.0, 1.0], [1.0, 1.0], [-0.1, 1.0]])).tolist() == [True, False, True]


@pytest.mark.parametrize(
    ("kwargs", "field", "words"),
    [
        (dict(corridor_width=0.35), "corridor_width", "narrower than the robot"),
        (dict(corridor_width=0.45, robot_size=0.44), "corridor_width", "rasterizes to a 0.42 m"),  # loses width to the grid
        (dict(corridor_width=0.9), "corridor_width", "two"),
        (dict(chamber_height=0.7), "chamber_height", "side by side"),
        (dict(chamber_x0=6.0), "wall_x0/chamber_x0/chamber_x1/wall_x1", "0 < wall_x0"),
        (dict(resolution=0.0), "resolution", "positive"),
        (dict(width=float("nan")), "width", "finite"),
        (dict(passage_y=0.2), "passage_y", "outside the map"),
    ],
)
def test_invalid_dimensions_are_explained(kwargs, field, words):
    with pytest.raises(ConfigError, match=words) as info:
        narrow_passage(**kwargs)
    assert info.value.field == field


def test_two_lane_corridor_allowed_when_asked():
    g = narrow_passage(corridor_width=0.9, single_lane=False)
    assert isinstance(g, OccupancyGrid)


def test_spec_shape_and_fingerprint_are_stable():
    assert NarrowPassageSpec().shape() == (117, 167)
    assert narrow_passage().fingerprint() == narrow_passage().fingerprint()
    assert narrow_passage().fingerprint() != narrow_passage(corridor_width=0.54).fingerprint()


def test_grid_validation():
    with pytest.raises(ConfigError, match="2-D"):
        OccupancyGrid(np.zeros(5), 0.1)
    with pytest.raises(ConfigError, match="resolution"):
        OccupancyGrid(np.zeros((2, 2)), -1)
    with pytest.raises(ConfigError, match="NaN"):
        OccupancyGrid(np.array([[0.0, np.nan]]), 0.1)
    g = OccupancyGrid(np.array([[0, 2]]), 0.5, origin=(1, 2))
    assert g.occupied.dtype == bool and not g.occupied.flags.writeable
    assert g.extent == (1.0, 2.0, 2.0, 2.5)

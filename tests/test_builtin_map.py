"""The reference narrow-passage map and the validation of its dimensions."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from narrowpass.core.errors import ConfigError
from narrowpass.maps import NarrowPassageSpec, OccupancyGrid, load_movingai_map, narrow_passage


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


def free_rows(g: OccupancyGrid, col: int) -> list[int]:
    return np.flatnonzero(~g.occupied[:, col]).tolist()


@pytest.mark.parametrize(("kwargs", "corridor_rows"), [
    # cell centres (r + 0.5) * 0.06 within 0.30 m of y = 3.5: rows 53..62, 10 cells = 0.60 m
    ({}, range(53, 63)),
    # a two-lane corridor of 0.90 m: rows 51..65, 15 cells
    (dict(corridor_width=0.9, single_lane=False), range(51, 66)),
])
def test_passage_profile_in_cells(kwargs, corridor_rows):
    g = narrow_passage(**kwargs)
    # 10 m x 7 m at 6 cm cells: ceil(166.67) x ceil(116.67) cells
    assert g.shape == (117, 167) and g.width == 167 and g.height == 117
    # the wall band: the cells with centres in 2.5 <= x <= 7.5, columns 42..124 (83 cells)
    assert np.flatnonzero(g.occupied.any(axis=0)).tolist() == list(range(42, 125))
    # the corridors, at a few x positions along each
    for col in (42, 45, 60, 67, 98, 110, 124):
        assert free_rows(g, col) == list(corridor_rows), col
    # the chamber: centres in 4.1 <= x <= 5.9 (columns 68..97) and |y - 3.5| <= 0.9 (rows 43..72): 30 x 30 cells
    for col in range(68, 98):
        assert free_rows(g, col) == list(range(43, 73)), col
    assert free_rows(g, 41) == list(range(117)) and free_rows(g, 125) == list(range(117))


# Datasets and checkpoints store the map's fingerprint and refuse a map that does not match it, so
# these values may change only with a deliberate format change (and a note that old files break).
REFERENCE_FINGERPRINT = "f50566e9725e4bb66ee1927365a7719c2b227a37293fa40ef450114d7275f0a1"
MOVINGAI_FINGERPRINT = "1c77fe6a97e7497a03926c65209680459ebba3123449913612870a289df2da28"


def test_spec_shape_and_fingerprint_are_stable(tmp_path):
    assert NarrowPassageSpec().shape() == (117, 167)
    g = narrow_passage()
    assert g.fingerprint() == REFERENCE_FINGERPRINT
    assert narrow_passage(corridor_width=0.54).fingerprint() != REFERENCE_FINGERPRINT
    # the recipe: SHA-256 of the shape (int64), the packed cells and (resolution, x0, y0) as float64
    recipe = hashlib.sha256(np.asarray(g.shape, np.int64).tobytes() + np.packbits(g.occupied).tobytes()
                            + np.asarray([g.resolution, *g.origin], np.float64).tobytes())
    assert recipe.hexdigest() == REFERENCE_FINGERPRINT
    # a small map read from a file
    path = tmp_path / "m.map"
    path.write_bytes(b"type octile\nheight 3\nwidth 4\nmap\n@...\nGSOT\nW..@\n")
    small = load_movingai_map(path, 0.5, origin=(1.0, -2.0))
    assert small.fingerprint() == MOVINGAI_FINGERPRINT
    assert OccupancyGrid(small.occupied, 0.5, (1.0, -2.0)).fingerprint() == MOVINGAI_FINGERPRINT  # the name is not hashed
    assert OccupancyGrid(small.occupied, 0.5, (1.0, -2.5)).fingerprint() != MOVINGAI_FINGERPRINT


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

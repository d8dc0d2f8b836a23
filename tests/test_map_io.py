"""Tests of narrowpass.maps.io (ROS, MovingAI, image and .npy maps) and narrowpass.core.fileio."""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from narrowpass.core.errors import ConfigError, MapFormatError
from narrowpass.core.fileio import atomic_write_bytes
from narrowpass.maps import (
    OccupancyGrid,
    load_image_map,
    load_map,
    load_movingai_map,
    load_npy_map,
    load_ros_map,
    narrow_passage,
    save_npy_map,
    save_ros_map,
)

SHARED_MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"
TURTLEBOT_YAML = SHARED_MAPS / "ros_turtlebot3" / "map.yaml"
MOVINGAI_DIR = SHARED_MAPS / "movingai"

needs_turtlebot = pytest.mark.skipif(
    not TURTLEBOT_YAML.is_file(), reason=f"shared map {TURTLEBOT_YAML} not present (shared/ is not checked out next to the repo)"
)
needs_movingai = pytest.mark.skipif(
    not MOVINGAI_DIR.is_dir(), reason=f"shared maps folder {MOVINGAI_DIR} not present "
    "(shared/ is not checked out next to the repo)"
)

# A 3 x 2 (width x height) test image; row 0 is the TOP row of the picture.
PIXELS = np.array([[0, 205, 254], [254, 0, 205]], dtype=np.uint8)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def write_pgm(path: Path, pixels: np.ndarray, plain: bool = False) -> Path:
    """Write an 8-bit PGM by hand (independently of the code under test)."""
    pixels = np.asarray(pixels, dtype=np.uint8)
    h, w = pixels.shape
    if plain:
        body = "\n".join(" ".join(str(int(v)) for v in row) for row in pixels)
        path.write_bytes(f"P2\n{w} {h}\n255\n{body}\n".encode())
    else:
        path.write_bytes(f"P5\n{w} {h}\n255\n".encode() + pixels.tobytes())
    return path


def write_ros(folder: Path, name: str = "tiny", pixels: np.ndarray = PIXELS, **keys: object) -> Path:
    """Write ``<name>.pgm`` and ``<name>.yaml`` with default keys overridden by ``keys``.

    A key given the value ``None`` is left out of the YAML.
    """
    write_pgm(folder / f"{name}.pgm", pixels)
    doc: dict[str, object] = {"image": f"{name}.pgm", "resolution": 0.1, "origin": [1.0, 2.0, 0.0]}
    doc.update(keys)
    doc = {k: v for k, v in doc.items() if v is not None}
    yaml_path = folder / f"{name}.yaml"
    yaml_path.write_text(yaml.safe_dump(doc))
    return yaml_path


def write_yaml_text(folder: Path, text: str, name: str = "bad") -> Path:
    write_pgm(folder / "img.pgm", PIXELS)
    path = folder / f"{name}.yaml"
    path.write_text(text)
    return path


def write_movingai(folder: Path, text: str, name: str = "m") -> Path:
    path = folder / f"{name}.map"
    path.write_bytes(text.encode())
    return path


small_grids = st.builds(
    OccupancyGrid,
    arrays(np.bool_, st.tuples(st.integers(1, 9), st.integers(1, 9))),
    st.floats(1e-3, 10.0, allow_nan=False, allow_infinity=False),
    st.tuples(
        st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False),
        st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False),
    ),
)


# ----------------------------------------------------------------------------------------------
# real maps
# ----------------------------------------------------------------------------------------------
@needs_turtlebot
def test_turtlebot3_map_loads_with_right_geometry_and_cells() -> None:
    grid = load_ros_map(TURTLEBOT_YAML)
    img = np.asarray(Image.open(TURTLEBOT_YAML.parent / "map.pgm"), dtype=np.float64)
    h, w = img.shape
    assert grid.shape == (h, w) == (384, 384)
    assert grid.resolution == 0.05
    assert grid.origin == (-10.0, -10.0)
    assert grid.name == "map"
    p = (255.0 - img) / 255.0
    occ_img, free_img = p > 0.65, p < 0.196
    # unknown (grey 205) counts as occupied by default
    assert np.array_equal(grid.occupied, np.flipud(~free_img))
    assert 0 < (~grid.occupied).sum() == free_img.sum()
    strict = load_ros_map(TURTLEBOT_YAML, unknown_as_occupied=False)
    assert np.array_equal(strict.occupied, np.flipud(occ_img))
    assert 0 < strict.occupied.sum() == occ_img.sum() < (~strict.occupied).sum()


@needs_turtlebot
def test_turtlebot3_map_image_rows_are_flipped() -> None:
    grid = load_ros_map(TURTLEBOT_YAML, unknown_as_occupied=False)
    img = np.asarray(Image.open(TURTLEBOT_YAML.parent / "map.pgm"))
    h = img.shape[0]
    # a black (occupied) pixel whose vertical mirror is not black: tells a flip from no flip
    candidates = np.argwhere((img == 0) & (np.flipud(img) != 0))
    assert len(candidates) > 0
    r, c = (int(v) for v in candidates[0])
    assert grid.occupied[h - 1 - r, c]
    assert not grid.occupied[r, c]
    # the world position of that cell is where ROS puts image pixel (r, c)
    x, y = grid.cell_to_world(np.array([h - 1 - r, c]))
    assert x == pytest.approx(-10.0 + (c + 0.5) * 0.05)
    assert y == pytest.approx(-10.0 + (h - 1 - r + 0.5) * 0.05)
    assert grid.occupied_at(np.array([x, y]))


@needs_movingai
@pytest.mark.parametrize("name", ["maze-32-32-2", "room-32-32-4"])
def test_movingai_real_maps(name: str) -> None:
    path = MOVINGAI_DIR / f"{name}.map"
    grid = load_movingai_map(path, 0.25)
    rows = path.read_text().splitlines()[4:36]
    assert grid.shape == (32, 32)
    assert grid.resolution == 0.25
    assert grid.origin == (0.0, 0.0)
    assert grid.name == name
    assert grid.size_m == (8.0, 8.0)
    n_blocked = sum(row.count("@") + row.count("T") + row.count("O") + row.count("W") for row in rows)
    assert 0 < int(grid.occupied.sum()) == n_blocked
    # the file's first row is the top of the map
    top = np.array([ch in "@TOW" for ch in rows[0]])
    bottom = np.array([ch in "@TOW" for ch in rows[-1]])
    assert np.array_equal(grid.occupied[-1], top)
    assert np.array_equal(grid.occupied[0], bottom)
    assert load_map(path, cell_size=0.25) == grid


# ----------------------------------------------------------------------------------------------
# round trips
# ----------------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(small_grids)
def test_ros_round_trip_is_exact(grid: OccupancyGrid) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        yaml_path = Path(tmp) / "g.yaml"
        save_ros_map(grid, yaml_path)
        back = load_ros_map(yaml_path)
        assert back == grid
        assert back.resolution == grid.resolution and back.origin == grid.origin
        assert sorted(os.listdir(tmp)) == ["g.pgm", "g.yaml"]


@settings(max_examples=40, deadline=None)
@given(small_grids)
def test_npy_round_trip_is_exact(grid: OccupancyGrid) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.npy"
        save_npy_map(grid, path)
        assert load_npy_map(path, grid.resolution, grid.origin) == grid
        assert os.listdir(tmp) == ["g.npy"]


def test_save_ros_map_writes_trinary_p5_and_yaml(tmp_path: Path) -> None:
    occ = np.zeros((2, 3), dtype=bool)
    occ[0, 0] = True  # bottom-left cell
    grid = OccupancyGrid(occ, 0.05, (-1.5, 2.25), name="x")
    yaml_path = tmp_path / "out.yaml"
    image = save_ros_map(grid, yaml_path, image_name="cells.pgm")
    assert image == tmp_path / "cells.pgm"
    doc = yaml.safe_load(yaml_path.read_text())
    assert doc == {
        "image": "cells.pgm",
        "resolution": 0.05,
        "origin": [-1.5, 2.25, 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
        "mode": "trinary",
    }
    with Image.open(image) as im:
        assert im.format == "PPM" and im.mode == "L"
        pixels = np.asarray(im)
    assert image.read_bytes().startswith(b"P5")
    # bottom-left cell is the image's last row, first column
    assert pixels.tolist() == [[254, 254, 254], [0, 254, 254]]
    assert load_ros_map(yaml_path) == grid
    assert sorted(os.listdir(tmp_path)) == ["cells.pgm", "out.yaml"]


@pytest.mark.parametrize("bad", ["sub/x.pgm", "x.png", "", "../x.pgm"])
def test_save_ros_map_rejects_bad_image_name(tmp_path: Path, bad: str) -> None:
    with pytest.raises(ConfigError, match="image_name"):
        save_ros_map(narrow_passage(), tmp_path / "m.yaml", image_name=bad)


def test_save_ros_map_keeps_old_files_if_replace_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    yaml_path = tmp_path / "m.yaml"
    old = OccupancyGrid(np.eye(3, dtype=bool), 0.1)
    save_ros_map(old, yaml_path)

    def boom(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        save_ros_map(OccupancyGrid(np.ones((4, 4), dtype=bool), 0.2), yaml_path)
    monkeypatch.undo()
    assert load_ros_map(yaml_path) == old
    assert sorted(os.listdir(tmp_path)) == ["m.pgm", "m.yaml"]


# ----------------------------------------------------------------------------------------------
# ROS semantics on tiny synthetic maps
# ----------------------------------------------------------------------------------------------
def test_ros_trinary_unknown_as_occupied_both_ways(tmp_path: Path) -> None:
    yaml_path = write_ros(tmp_path)
    grid = load_ros_map(yaml_path)
    assert grid.shape == (2, 3)
    assert grid.resolution == 0.1 and grid.origin == (1.0, 2.0) and grid.name == "tiny"
    # image top row [0, 205, 254] is grid row 1
    assert grid.occupied.tolist() == [[False, True, True], [True, True, False]]
    free_unknown = load_ros_map(yaml_path, unknown_as_occupied=False)
    assert free_unknown.occupied.tolist() == [[False, True, False], [True, False, False]]


def test_ros_negate(tmp_path: Path) -> None:
    # negate: p = v / 255, so 0 is free and 205, 254 are occupied
    grid = load_ros_map(write_ros(tmp_path, negate=1), unknown_as_occupied=False)
    assert grid.occupied.tolist() == [[True, False, True], [False, True, True]]
    assert load_ros_map(write_ros(tmp_path, negate=0)) == load_ros_map(write_ros(tmp_path))


def test_ros_scale_mode_thresholds_like_trinary(tmp_path: Path) -> None:
    pixels = np.array([[0, 150, 254]], dtype=np.uint8)  # 150: p = 0.41, between the thresholds
    yaml_path = write_ros(tmp_path, pixels=pixels, mode="scale")
    assert load_ros_map(yaml_path).occupied.tolist() == [[True, True, False]]
    assert load_ros_map(yaml_path, unknown_as_occupied=False).occupied.tolist() == [[True, False, False]]
    trinary = write_ros(tmp_path, name="t", pixels=pixels, mode="trinary")
    assert load_ros_map(trinary) == load_ros_map(yaml_path)


def test_ros_raw_mode_is_percent(tmp_path: Path) -> None:
    pixels = np.array([[0, 19, 50, 66, 100, 101, 255]], dtype=np.uint8)
    yaml_path = write_ros(tmp_path, pixels=pixels, mode="raw")
    # p = v/100: 0, 0.19 free; 0.5 unknown; 0.66, 1.0 occupied; v > 100 unknown
    assert load_ros_map(yaml_path).occupied.tolist() == [[False, False, True, True, True, True, True]]
    assert load_ros_map(yaml_path, unknown_as_occupied=False).occupied.tolist() == [
        [False, False, False, True, True, False, False]
    ]


def test_ros_custom_thresholds(tmp_path: Path) -> None:
    # 205 has p = 0.196: with free_thresh 0.25 it is free, with occupied_thresh 0.1 occupied
    assert load_ros_map(write_ros(tmp_path, free_thresh=0.25)).occupied.tolist() == [
        [False, True, False],
        [True, False, False],
    ]
    low_thresholds = write_ros(tmp_path, occupied_thresh=0.1, free_thresh=0.01)
    assert load_ros_map(low_thresholds, unknown_as_occupied=False).occupied.tolist() == [
        [False, True, True],
        [True, True, False],
    ]


def test_ros_default_keys_and_extra_keys_ignored(tmp_path: Path) -> None:
    plain = load_ros_map(write_ros(tmp_path))
    explicit = write_ros(
        tmp_path, name="e", negate=0, occupied_thresh=0.65, free_thresh=0.196, mode="trinary", something_else=[1, 2]
    )
    assert load_ros_map(explicit) == plain


def test_ros_image_paths_relative_and_absolute(tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    write_pgm(tmp_path / "imgs" / "pic.pgm", PIXELS)
    expected = load_ros_map(write_ros(tmp_path))
    for image in ("imgs/pic.pgm", "./imgs/pic.pgm", str(tmp_path / "imgs" / "pic.pgm")):
        yaml_path = tmp_path / "m.yaml"
        yaml_path.write_text(yaml.safe_dump({"image": image, "resolution": 0.1, "origin": [1.0, 2.0, 0.0]}))
        assert load_ros_map(yaml_path) == expected, image
    # relative to the YAML's folder, not to the working directory
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "m.yaml").write_text(yaml.safe_dump({"image": "../imgs/pic.pgm", "resolution": 0.1, "origin": [1, 2, 0]}))
    assert load_ros_map(other / "m.yaml") == expected


def test_ros_plain_pgm_and_png_colour(tmp_path: Path) -> None:
    write_pgm(tmp_path / "plain.pgm", PIXELS, plain=True)
    (tmp_path / "p.yaml").write_text(yaml.safe_dump({"image": "plain.pgm", "resolution": 0.1, "origin": [1, 2, 0]}))
    assert load_ros_map(tmp_path / "p.yaml") == load_ros_map(write_ros(tmp_path))
    # RGBA: green (0,255,0) has mean 85 -> p 0.667 occupied (luma would say 150 -> unknown);
    # alpha is ignored: a transparent white pixel is free
    rgba = np.array([[[0, 255, 0, 255], [255, 255, 255, 0], [205, 205, 205, 255]]], dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "c.png")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"image": "c.png", "resolution": 0.1, "origin": [0, 0, 0]}))
    assert load_ros_map(tmp_path / "c.yaml", unknown_as_occupied=False).occupied.tolist() == [[True, False, False]]


def test_ros_accepts_yaml11_exponent_strings_and_tiny_yaw(tmp_path: Path) -> None:
    yaml_path = write_yaml_text(tmp_path, "image: img.pgm\nresolution: 5e-2\norigin: [0, 0, 1e-12]\n")
    grid = load_ros_map(yaml_path)
    assert grid.resolution == 0.05 and grid.origin == (0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# malformed ROS maps
# ----------------------------------------------------------------------------------------------
GOOD = {"image": "img.pgm", "resolution": 0.1, "origin": [0.0, 0.0, 0.0]}
BAD_ROS_CASES = [
    ("no_image", {"image": None}, "image"),
    ("no_resolution", {"resolution": None}, "resolution"),
    ("no_origin", {"origin": None}, "origin"),
    ("image_not_str", {"image": 3}, "image"),
    ("image_empty", {"image": ""}, "image"),
    ("resolution_str", {"resolution": "fine"}, "resolution"),
    ("resolution_bool", {"resolution": True}, "resolution"),
    ("resolution_list", {"resolution": [0.1]}, "resolution"),
    ("resolution_zero", {"resolution": 0}, "resolution"),
    ("resolution_negative", {"resolution": -0.05}, "resolution"),
    ("resolution_nan", {"resolution": float("nan")}, "resolution"),
    ("resolution_inf", {"resolution": float("inf")}, "resolution"),
    ("origin_scalar", {"origin": 0.0}, "origin"),
    ("origin_two", {"origin": [0.0, 0.0]}, "origin"),
    ("origin_text", {"origin": ["a", 0.0, 0.0]}, "origin"),
    ("origin_nan", {"origin": [float("nan"), 0.0, 0.0]}, "origin"),
    ("origin_rotated", {"origin": [0.0, 0.0, 0.1]}, "rotated"),
    ("negate_two", {"negate": 2}, "negate"),
    ("negate_text", {"negate": "yes"}, "negate"),
    ("negate_half", {"negate": 0.5}, "negate"),
    ("occupied_thresh_high", {"occupied_thresh": 1.5}, "occupied_thresh"),
    ("free_thresh_negative", {"free_thresh": -0.1}, "free_thresh"),
    ("thresh_text", {"occupied_thresh": "high"}, "occupied_thresh"),
    ("thresh_order", {"free_thresh": 0.7, "occupied_thresh": 0.6}, "free_thresh"),
    ("thresh_equal", {"free_thresh": 0.5, "occupied_thresh": 0.5}, "free_thresh"),
    ("mode_unknown", {"mode": "fancy"}, "mode"),
    ("mode_not_str", {"mode": 1}, "mode"),
    ("image_missing", {"image": "nope.pgm"}, "nope.pgm"),
]


@pytest.mark.parametrize(("name", "change", "needle"), BAD_ROS_CASES, ids=[c[0] for c in BAD_ROS_CASES])
def test_ros_malformed_yaml(tmp_path: Path, name: str, change: dict[str, object], needle: str) -> None:
    doc = {**GOOD, **change}
    doc = {k: v for k, v in doc.items() if v is not None}
    yaml_path = write_yaml_text(tmp_path, yaml.safe_dump(doc), name=name)
    with pytest.raises(MapFormatError) as info:
        load_ros_map(yaml_path)
    msg = str(info.value)
    assert f"{name}.yaml" in msg
    assert needle in msg
    assert info.value.path == yaml_path


def test_ros_missing_key_message_says_missing(tmp_path: Path) -> None:
    yaml_path = write_yaml_text(tmp_path, "image: img.pgm\norigin: [0, 0, 0]\n")
    with pytest.raises(MapFormatError, match="missing required key 'resolution'"):
        load_ros_map(yaml_path)


@pytest.mark.parametrize(
    ("text", "needle"),
    [("- a\n- b\n", "mapping"), ("image: [unclosed\n", "invalid YAML"), ("", "mapping"), ("just a string\n", "mapping")],
)
def test_ros_yaml_not_a_mapping(tmp_path: Path, text: str, needle: str) -> None:
    yaml_path = write_yaml_text(tmp_path, text, name="weird")
    with pytest.raises(MapFormatError, match=needle) as info:
        load_ros_map(yaml_path)
    assert "weird.yaml" in str(info.value)


def test_ros_yaml_file_missing(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="does not exist") as info:
        load_ros_map(tmp_path / "ghost.yaml")
    assert "ghost.yaml" in str(info.value)


def test_ros_missing_image_names_yaml_and_image(tmp_path: Path) -> None:
    yaml_path = tmp_path / "m.yaml"
    yaml_path.write_text(yaml.safe_dump({**GOOD, "image": "lost.pgm"}))
    with pytest.raises(MapFormatError, match="does not exist") as info:
        load_ros_map(yaml_path)
    assert "m.yaml" in str(info.value) and "lost.pgm" in str(info.value) and "image" in str(info.value)


@pytest.mark.parametrize(
    "cut",
    [
        lambda b: b[:-1],  # one pixel short
        lambda b: b[: len(b) // 2],  # half the data
        lambda b: b[:12],  # header only
        lambda b: b[:5],  # inside the header
    ],
    ids=["minus_one_byte", "half", "header_only", "mid_header"],
)
def test_ros_truncated_pgm(tmp_path: Path, cut) -> None:  # type: ignore[no-untyped-def]
    yaml_path = write_ros(tmp_path, pixels=np.full((4, 5), 254, dtype=np.uint8))
    image = tmp_path / "tiny.pgm"
    image.write_bytes(cut(image.read_bytes()))
    with pytest.raises(MapFormatError) as info:
        load_ros_map(yaml_path)
    assert "tiny.pgm" in str(info.value)
    assert "tiny.yaml" in str(info.value)


def test_ros_undecodable_image(tmp_path: Path) -> None:
    yaml_path = write_ros(tmp_path)
    (tmp_path / "tiny.pgm").write_bytes(b"this is not an image at all")
    with pytest.raises(MapFormatError, match="cannot decode") as info:
        load_ros_map(yaml_path)
    assert "tiny.pgm" in str(info.value)


def test_ros_sixteen_bit_image_rejected(tmp_path: Path) -> None:
    yaml_path = write_ros(tmp_path)
    (tmp_path / "tiny.pgm").write_bytes(b"P5\n3 2\n65535\n" + bytes(12))
    with pytest.raises(MapFormatError, match="unsupported image mode") as info:
        load_ros_map(yaml_path)
    assert "tiny.pgm" in str(info.value)


def test_ros_image_is_a_directory(tmp_path: Path) -> None:
    (tmp_path / "dir.pgm").mkdir()
    yaml_path = tmp_path / "m.yaml"
    yaml_path.write_text(yaml.safe_dump({**GOOD, "image": "dir.pgm"}))
    with pytest.raises(MapFormatError, match="image") as info:
        load_ros_map(yaml_path)
    assert "m.yaml" in str(info.value)


# ----------------------------------------------------------------------------------------------
# MovingAI
# ----------------------------------------------------------------------------------------------
def test_movingai_terrain_flip_crlf_and_trailing_blank_lines(tmp_path: Path) -> None:
    text = "type octile\r\nheight 3\r\nwidth 4\r\nmap\r\n@...\r\nGSOT\r\nW..@\r\n\r\n\r\n"
    grid = load_movingai_map(write_movingai(tmp_path, text), 0.5, origin=(1.0, -2.0))
    assert grid.shape == (3, 4)
    assert grid.resolution == 0.5 and grid.origin == (1.0, -2.0) and grid.name == "m"
    assert grid.occupied.tolist() == [
        [True, False, False, True],  # last file row "W..@" is the bottom
        [False, False, True, True],  # "GSOT"
        [True, False, False, False],  # first file row "@..." is the top
    ]


def test_movingai_without_final_newline(tmp_path: Path) -> None:
    grid = load_movingai_map(write_movingai(tmp_path, "type octile\nheight 1\nwidth 2\nmap\n.@"), 1.0)
    assert grid.occupied.tolist() == [[False, True]]


HEADER = "type octile\nheight 2\nwidth 3\nmap\n"
BAD_MOVINGAI_CASES = [
    ("no_type", "kind octile\nheight 2\nwidth 3\nmap\n...\n...\n", "line 1"),
    ("empty", "", "file is empty"),
    ("height_text", "type octile\nheight two\nwidth 3\nmap\n...\n...\n", "line 2"),
    ("height_float", "type octile\nheight 2.0\nwidth 3\nmap\n...\n...\n", "line 2"),
    ("height_zero", "type octile\nheight 0\nwidth 3\nmap\n", "line 2"),
    ("width_negative", "type octile\nheight 2\nwidth -3\nmap\n...\n...\n", "line 3"),
    ("width_missing", "type octile\nheight 2\nmap\n...\n...\n", "line 3"),
    ("swapped_keyword", "type octile\nwidth 3\nheight 2\nmap\n...\n...\n", "line 2"),
    ("no_map_line", "type octile\nheight 2\nwidth 3\n...\n...\n", "line 4"),
    ("header_only", "type octile\nheight 2\nwidth 3\n", "line 4"),
    ("too_few_rows", HEADER + "...\n", "line 6"),
    ("too_many_rows", HEADER + "...\n...\n...\n", "line 7"),
    ("row_too_short", HEADER + "...\n..\n", "line 6"),
    ("row_too_long", HEADER + "....\n...\n", "line 5"),
    ("blank_row_inside", HEADER + "\n...\n...\n", "line 5"),
    ("bad_char", HEADER + "...\n.x.\n", "line 6"),
]


@pytest.mark.parametrize(("name", "text", "needle"), BAD_MOVINGAI_CASES, ids=[c[0] for c in BAD_MOVINGAI_CASES])
def test_movingai_malformed(tmp_path: Path, name: str, text: str, needle: str) -> None:
    path = write_movingai(tmp_path, text, name=name)
    with pytest.raises(MapFormatError) as info:
        load_movingai_map(path, 0.25)
    assert f"{name}.map" in str(info.value)
    assert needle in str(info.value)


def test_movingai_bad_char_message_names_char_and_column(tmp_path: Path) -> None:
    path = write_movingai(tmp_path, HEADER + "...\n.x.\n")
    with pytest.raises(MapFormatError, match=r"line 6, column 2: unknown terrain character 'x'"):
        load_movingai_map(path, 0.25)


def test_movingai_non_ascii(tmp_path: Path) -> None:
    path = tmp_path / "u.map"
    path.write_bytes(HEADER.encode() + "...\n.é.\n".encode())
    with pytest.raises(MapFormatError, match="u.map"):
        load_movingai_map(path, 0.25)


@pytest.mark.parametrize("cell_size", [0, -0.25, float("nan"), float("inf"), "0.25", None, True])
def test_movingai_bad_cell_size(tmp_path: Path, cell_size: object) -> None:
    path = write_movingai(tmp_path, HEADER + "...\n...\n")
    with pytest.raises(ConfigError, match="cell_size"):
        load_movingai_map(path, cell_size)  # type: ignore[arg-type]


def test_movingai_missing_file(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="does not exist"):
        load_movingai_map(tmp_path / "ghost.map", 0.25)


# ----------------------------------------------------------------------------------------------
# plain images
# ----------------------------------------------------------------------------------------------
def test_image_map_threshold_negate_and_flip(tmp_path: Path) -> None:
    pixels = np.array([[0, 127, 128], [255, 10, 200]], dtype=np.uint8)
    Image.fromarray(pixels, mode="L").save(tmp_path / "pic.png")
    grid = load_image_map(tmp_path / "pic.png", 0.2, origin=(3.0, 4.0))
    assert grid.resolution == 0.2 and grid.origin == (3.0, 4.0) and grid.name == "pic"
    assert grid.occupied.tolist() == [[False, True, False], [True, True, False]]
    neg = load_image_map(tmp_path / "pic.png", 0.2, negate=True)
    assert np.array_equal(neg.occupied, ~grid.occupied)
    assert load_image_map(tmp_path / "pic.png", 0.2, threshold=201).occupied.tolist() == [
        [False, True, True],
        [True, True, True],
    ]


def test_image_map_rgb_uses_channel_mean(tmp_path: Path) -> None:
    rgb = np.array([[[0, 255, 0], [255, 255, 255]]], dtype=np.uint8)  # green: mean 85 (< 128), luma 150
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "c.png")
    assert load_image_map(tmp_path / "c.png", 1.0).occupied.tolist() == [[True, False]]


def test_image_map_bad_arguments_and_files(tmp_path: Path) -> None:
    write_pgm(tmp_path / "a.pgm", PIXELS)
    with pytest.raises(ConfigError, match="resolution"):
        load_image_map(tmp_path / "a.pgm", 0)
    with pytest.raises(ConfigError, match="threshold"):
        load_image_map(tmp_path / "a.pgm", 1.0, threshold=float("nan"))
    with pytest.raises(ConfigError, match="origin"):
        load_image_map(tmp_path / "a.pgm", 1.0, origin=(0.0,))
    with pytest.raises(MapFormatError, match="does not exist"):
        load_image_map(tmp_path / "ghost.png", 1.0)
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(MapFormatError, match="junk.png"):
        load_image_map(tmp_path / "junk.png", 1.0)


# ----------------------------------------------------------------------------------------------
# .npy
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [np.bool_, np.int8, np.uint8, np.int64, np.float32, np.float64])
def test_npy_accepts_bool_and_01_numbers_without_flip(tmp_path: Path, dtype: type) -> None:
    arr = np.array([[1, 0, 0], [0, 1, 1]]).astype(dtype)
    np.save(tmp_path / "a.npy", arr)
    grid = load_npy_map(tmp_path / "a.npy", 0.5, (1.0, 1.0))
    assert grid.occupied.tolist() == [[True, False, False], [False, True, True]]  # row 0 stays row 0
    assert grid.name == "a" and grid.resolution == 0.5 and grid.origin == (1.0, 1.0)


@pytest.mark.parametrize(
    ("name", "make", "needle"),
    [
        ("three_d", lambda p: np.save(p, np.zeros((2, 2, 2), dtype=bool)), "2-D"),
        ("one_d", lambda p: np.save(p, np.zeros(4, dtype=bool)), "2-D"),
        ("empty", lambda p: np.save(p, np.zeros((0, 3), dtype=bool)), "no cells"),
        ("twos", lambda p: np.save(p, np.array([[0, 2], [1, 0]])), "0 or 1"),
        ("nan", lambda p: np.save(p, np.array([[0.0, np.nan]])), "0 or 1"),
        ("strings", lambda p: np.save(p, np.array([["a", "b"]])), "dtype"),
        ("complex", lambda p: np.save(p, np.array([[1j, 0]])), "dtype"),
        ("pickled", lambda p: np.save(p, np.array([[object(), None]], dtype=object), allow_pickle=True), "pickled"),
        ("garbage", lambda p: p.write_bytes(b"not numpy"), "npy"),
        ("npz", lambda p: p.write_bytes(_npz_bytes()), "npz"),
    ],
)
def test_npy_malformed(tmp_path: Path, name: str, make, needle: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / f"{name}.npy"
    make(path)
    with pytest.raises(MapFormatError, match=needle) as info:
        load_npy_map(path, 0.1)
    assert f"{name}.npy" in str(info.value)


def _npz_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, a=np.zeros((2, 2)))
    return buf.getvalue()


def test_npy_truncated(tmp_path: Path) -> None:
    path = tmp_path / "t.npy"
    save_npy_map(OccupancyGrid(np.ones((20, 20), dtype=bool), 0.1), path)
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(MapFormatError, match="t.npy"):
        load_npy_map(path, 0.1)


def test_save_npy_writes_exact_path(tmp_path: Path) -> None:
    grid = OccupancyGrid(np.eye(2, dtype=bool), 0.1)
    save_npy_map(grid, tmp_path / "cells.bin")
    assert os.listdir(tmp_path) == ["cells.bin"]
    assert np.array_equal(np.load(tmp_path / "cells.bin", allow_pickle=False), grid.occupied)


# ----------------------------------------------------------------------------------------------
# load_map dispatch
# ----------------------------------------------------------------------------------------------
def test_load_map_builtin() -> None:
    assert load_map("narrow_passage") == narrow_passage()
    assert load_map("builtin:narrow_passage") == narrow_passage()
    assert load_map("narrow_passage", corridor_width=0.5) == narrow_passage(corridor_width=0.5)
    assert load_map("narrow_passage", resolution=0.05) == narrow_passage(resolution=0.05)
    with pytest.raises(ConfigError, match="spec"):
        load_map("builtin:maze")
    with pytest.raises(ConfigError, match="cell_size"):
        load_map("narrow_passage", cell_size=0.1)


@pytest.mark.filterwarnings("ignore::narrowpass.core.errors.MapWarning")  # the ROS .pgm read as an image, on purpose
def test_load_map_dispatch_by_extension(tmp_path: Path) -> None:
    yaml_path = write_ros(tmp_path)
    assert load_map(yaml_path) == load_ros_map(yaml_path)
    assert load_map(str(yaml_path), unknown_as_occupied=False) == load_ros_map(yaml_path, unknown_as_occupied=False)
    yml = tmp_path / "copy.yml"
    yml.write_text(yaml_path.read_text())
    assert load_map(yml) == load_ros_map(yaml_path)

    mai = write_movingai(tmp_path, HEADER + "@..\n..@\n")
    assert load_map(mai, cell_size=0.25, origin=(1.0, 0.0)) == load_movingai_map(mai, 0.25, (1.0, 0.0))

    pgm = tmp_path / "tiny.pgm"
    assert load_map(pgm, resolution=0.1) == load_image_map(pgm, 0.1)
    assert load_map(pgm, resolution=0.1, threshold=255) == load_image_map(pgm, 0.1, threshold=255)
    png = tmp_path / "UPPER.PNG"
    Image.fromarray(PIXELS, mode="L").save(png, format="PNG")
    assert load_map(png, resolution=0.1) == load_image_map(pgm, 0.1)

    npy = tmp_path / "g.npy"
    save_npy_map(narrow_passage(), npy)
    assert load_map(npy, resolution=0.06) == narrow_passage()


def test_load_map_errors(tmp_path: Path) -> None:
    mai = write_movingai(tmp_path, HEADER + "...\n...\n")
    with pytest.raises(ConfigError, match="cell_size"):
        load_map(mai)
    pgm = write_pgm(tmp_path / "a.pgm", PIXELS)
    with pytest.raises(ConfigError, match="resolution"):
        load_map(pgm)
    np.save(tmp_path / "a.npy", np.zeros((2, 2), dtype=bool))
    with pytest.raises(ConfigError, match="resolution"):
        load_map(tmp_path / "a.npy")
    yaml_path = write_ros(tmp_path)
    with pytest.raises(ConfigError, match="resolution"):
        load_map(yaml_path, resolution=0.1)
    with pytest.raises(ConfigError, match="corridor_width"):
        load_map(yaml_path, corridor_width=0.5)
    with pytest.raises(MapFormatError, match="does not exist") as info:
        load_map(tmp_path / "ghost.yaml")
    assert "ghost.yaml" in str(info.value)
    with pytest.raises(MapFormatError, match="does not exist"):
        load_map("narow_passage")  # typo of the built-in name
    (tmp_path / "m.txt").write_text("hello")
    with pytest.raises(MapFormatError, match="unsupported map extension") as info:
        load_map(tmp_path / "m.txt")
    for ext in (".yaml", ".map", ".png", ".pgm", ".npy", "narrow_passage"):
        assert ext in str(info.value)


# ----------------------------------------------------------------------------------------------
# atomic_write_bytes
# ----------------------------------------------------------------------------------------------
def test_atomic_write_creates_and_replaces_without_temp_files(tmp_path: Path) -> None:
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"first")
    assert target.read_bytes() == b"first"
    atomic_write_bytes(target, bytearray(b"second"))
    assert target.read_bytes() == b"second"
    atomic_write_bytes(str(target), memoryview(b""))
    assert target.read_bytes() == b""
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_keeps_old_file_when_replace_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")

    def boom(src: object, dst: object) -> None:
        raise OSError("simulated failure")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="simulated failure"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_cleans_up_when_write_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")

    def boom(fd: int) -> None:
        raise OSError("fsync failed")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="fsync failed"):
        atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_atomic_write_rejects_non_bytes_and_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="data"):
        atomic_write_bytes(tmp_path / "f.txt", "text")  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(tmp_path / "no" / "f.bin", b"x")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("kind", ["hexagonal", "tile", ""])
def test_movingai_types_other_than_octile_are_refused(tmp_path, kind):
    path = write_movingai(tmp_path, HEADER.replace("octile", kind) + "...\n...\n", name="hex")
    with pytest.raises(MapFormatError, match=r"hex\.map: line 1: map type '\w*' is not supported \(only 'octile'"):
        load_movingai_map(path, 1.0)
    with pytest.raises(MapFormatError, match=r"hex\.map"):
        load_map(path, cell_size=1.0)


def test_a_folder_or_an_empty_file_given_as_a_map(tmp_path):
    for name in ("m.map", "m.yaml", "m.png", "m.npy"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(MapFormatError, match=f"{name}: file is empty"):
            load_map(tmp_path / name, **({"cell_size": 1.0} if name.endswith(".map") else
                                         {} if name.endswith(".yaml") else {"resolution": 0.1}))
    folder = tmp_path / "maps.png"
    folder.mkdir()
    for spec in (tmp_path, folder):
        with pytest.raises(MapFormatError, match="is a folder, not a map file"):
            load_map(spec, resolution=0.1)


def test_a_ros_pgm_without_its_yaml_warns_that_unknown_cells_became_free(tmp_path):
    from narrowpass.core.errors import MapWarning

    pixels = np.full((4, 6), 254, dtype=np.uint8)
    pixels[0, :3] = 205  # map_saver's unknown grey: free for a plain threshold of 128
    pixels[1, 0] = 100  # unknown for ROS too, but occupied for the plain threshold
    Image.fromarray(pixels).save(tmp_path / "lab.pgm")
    with pytest.warns(MapWarning, match=r"lab\.pgm: 4 pixels have the grey of a ROS map's unknown cells and the plain "
                                        r"image threshold made 3 of them free; load it through its ROS \.yaml instead"):
        grid = load_map(tmp_path / "lab.pgm", resolution=0.1)
    assert grid.occupied.sum() == 1
    save_ros_map(grid, tmp_path / "clean.yaml")  # black and white only: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_map(tmp_path / "clean.pgm", resolution=0.1) == load_map(tmp_path / "clean.yaml")
    Image.fromarray(pixels).save(tmp_path / "lab.png")  # other image types are plain pictures
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_map(tmp_path / "lab.png", resolution=0.1)

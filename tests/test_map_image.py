"""Maps from images (`map.image`, a ROS map_server map): the pixels become the grid map_server's
trinary mode says, resampled to the team file's cell ("any pixel occupied or unknown" blocks a
cell), the right way up; every bad map is one line naming the file, exit 2; the scenario (and
so its hash) holds the map's content."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from deploy import cli
from deploy.experiment.plan import scenario_hash
from deploy.experiment.processes import write_team_yaml
from miucb_world.kernel.geometry import GridMap
from miucb_world.kernel.map_image import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    MapYaml,
    grid_size,
    image_to_grid,
    occupancy,
)
from miucb_world.kernel.scenario import load_scenario, load_team_file
from miucb_world.kernel.wire import fingerprint

from .conftest import ROOT

O, F, U = 0, 254, 205  # noqa: E741 (map_saver's occupied, free and unknown greys)

# 8 x 6 pixels, row 0 the top: occupied top-left, an unknown near the top-right, an occupied
# pixel in the middle, an unknown at the bottom
PIXELS = np.array([
    [O, F, F, F, F, F, F, F],
    [F, F, F, F, F, F, F, U],
    [F, F, F, O, F, F, F, F],
    [F, F, F, F, F, F, F, F],
    [F, F, F, F, F, F, F, F],
    [F, F, F, F, F, F, U, F],
], dtype=np.uint8)

# the grid each (resolution, cell) makes, as the team file's ascii (top row = highest y)
EXPECTED = {
    (0.5, 0.5): ["#.......",  # one pixel a cell: the image itself
                 ".......#",
                 "...#....",
                 "........",
                 "........",
                 "......#."],
    (0.5, 1.0): ["#..#",  # 2 x 2 pixels a cell
                 ".#..",
                 "...#"],
    (0.25, 0.75): ["###",  # 3 x 3 pixels a cell; the right column reaches past the image
                   "..#"],
    (1.0, 0.5): ["##..............",  # a pixel is 2 x 2 cells
                 "##..............",
                 "..............##",
                 "..............##",
                 "......##........",
                 "......##........",
                 "................",
                 "................",
                 "................",
                 "................",
                 "............##..",
                 "............##.."],
}

SENSORS = {
    "lr": {"kind": "scout", "range": 3.0, "visibility": [[0, 0.9], [3, 0.4]],
           "p_detect": 0.9, "p_false": 0.05},
    "cam": {"kind": "task", "radius": 1.0},
}


def meta(**over) -> MapYaml:
    return MapYaml(**{"image": "m.pgm", "resolution": 0.5, "origin": [0.0, 0.0, 0.0],
                      "occupied_thresh": 0.65, "free_thresh": 0.196, "negate": 0, **over})


def map_yaml(**change) -> dict:
    """A map_server YAML as map_saver writes it (`None` leaves a key out)."""
    data = {"image": "m.pgm", "resolution": 0.5, "origin": [-3.0, 1.5, 0.0],
            "occupied_thresh": 0.65, "free_thresh": 0.196, "negate": 0, **change}
    return {k: v for k, v in data.items() if v is not None}


def write_map(where: Path, pixels: np.ndarray = PIXELS, name: str = "m.pgm",
              **change) -> Path:
    """A map_server map in `where`: the image (its format from `name`) and m.yaml beside it."""
    where.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(where / name)
    (where / "m.yaml").write_text(yaml.safe_dump(map_yaml(image=name, **change)))
    return where / "m.yaml"


def write_team(where: Path, map_section: dict) -> Path:
    """A two-robot team file in `where` on `map_section`; red starts at `start` (m)."""
    team = {"name": "image-map", "map": map_section, "targets": {"count": 1}, "prior": 0.05,
            "sensors": SENSORS,
            "robots": [{"id": "red", "roles": ["scout", "task"], "start": [0.75, 0.25],
                        "step": 0.5},
                       {"id": "green", "roles": ["task"], "start": [2.25, 1.25], "step": 0.5}],
            "mission": {"steps": 3}, "planner": {"horizon": 3, "iterations": 40, "rounds": 2}}
    path = where / "team.yaml"
    path.write_text(yaml.safe_dump(team, sort_keys=False))
    return path


def ascii_of(grid: np.ndarray) -> list[str]:
    return ["".join("#" if b else "." for b in row) for row in grid[::-1]]


# ---------------------------------------------------------------------------- the conversion


def test_map_server_trinary_thresholds_are_strict():
    # p = (255 - x) / 255: 51 is p = 0.8 exactly, not above occupied_thresh 0.8; 204 is
    # p = 0.2 exactly, not below free_thresh 0.2: both unknown
    px = np.array([[50, 51, 204, 205]], dtype=np.uint8)
    got = occupancy(px, meta(occupied_thresh=0.8, free_thresh=0.2))
    assert got.tolist() == [[OCCUPIED, UNKNOWN, UNKNOWN, FREE]]


def test_colour_pixels_average_every_channel_alpha_included():
    # map_server's trinary mode averages the channels, alpha too: opaque black is
    # (0 + 0 + 0 + 255) / 4 = 63.75, p = 0.75 (occupied); transparent white p = 0.25 (unknown)
    rgba = np.array([[[0, 0, 0, 255], [255, 255, 255, 0], [255, 255, 255, 255]]],
                    dtype=np.uint8)
    assert occupancy(rgba, meta()).tolist() == [[OCCUPIED, UNKNOWN, FREE]]
    rgb = np.array([[[0, 0, 0], [255, 255, 255], [205, 205, 205]]], dtype=np.uint8)
    assert occupancy(rgb, meta()).tolist() == [[OCCUPIED, FREE, UNKNOWN]]


@pytest.mark.parametrize("resolution, cell", sorted(EXPECTED))
def test_pixels_resample_to_the_expected_grid(resolution, cell):
    grid = image_to_grid(PIXELS, meta(resolution=resolution), cell)
    assert ascii_of(grid) == EXPECTED[(resolution, cell)]


def test_negate_reads_white_as_occupied():
    negated = 255 - PIXELS  # what was black is white: occupied only with negate
    assert (image_to_grid(negated, meta(negate=1), 0.5)
            == image_to_grid(PIXELS, meta(), 0.5)).all()
    assert image_to_grid(negated, meta(), 0.5).sum() != image_to_grid(PIXELS, meta(), 0.5).sum()


def _reference(blocked_px: np.ndarray, res: Fraction, cell: Fraction) -> np.ndarray:
    """Cell by cell, in exact arithmetic: an obstacle if any pixel it overlaps (by a positive
    length along both axes) is blocked, or if it reaches past the image."""
    h, w = blocked_px.shape
    bottom_up = blocked_px[::-1]
    nx, ny = -(-w * res // cell), -(-h * res // cell)  # ceil
    out = np.zeros((ny, nx), dtype=bool)
    for j in range(ny):
        for i in range(nx):
            x0, x1, y0, y1 = i * cell, (i + 1) * cell, j * cell, (j + 1) * cell
            if x1 > w * res or y1 > h * res:
                out[j, i] = True
                continue
            px = [p for p in range(w) if max(x0, p * res) < min(x1, (p + 1) * res)]
            py = [q for q in range(h) if max(y0, q * res) < min(y1, (q + 1) * res)]
            out[j, i] = bottom_up[np.ix_(py, px)].any()
    return out


@pytest.mark.parametrize("seed", range(6))
def test_resampling_equals_cell_by_cell_overlap(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(1, 14, 2)
    pixels = rng.choice(np.array([O, F, F, F, F, U], dtype=np.uint8), size=(h, w))
    blocked = occupancy(pixels, meta()) != FREE
    for res_q, cell_q in [(4, 4), (4, 8), (4, 6), (6, 4), (4, 10), (8, 3), (3, 7)]:
        res, cell = Fraction(res_q, 20), Fraction(cell_q, 20)
        got = image_to_grid(pixels, meta(resolution=float(res)), float(cell))
        assert got.shape[::-1] == grid_size(w, h, float(res), float(cell))
        assert (got == _reference(blocked, res, cell)).all(), (h, w, res, cell)


# ------------------------------------------------------------------- through the team file


@pytest.mark.parametrize("resolution, cell", [(0.5, 0.5), (0.5, 1.0), (1.0, 0.5)])
@pytest.mark.parametrize("name", ["m.pgm", "m.png"])
def test_a_map_server_yaml_and_image_load_as_the_grid(tmp_path, name, resolution, cell):
    write_map(tmp_path / "maps", name=name, resolution=resolution)
    team = write_team(tmp_path, {"image": "maps/m.yaml", "cell": cell})
    sc = load_scenario(team)
    grid = GridMap(sc.map)
    assert ascii_of(grid.blocked) == EXPECTED[(resolution, cell)]
    assert sc.map.size == (len(EXPECTED[(resolution, cell)][0]), len(EXPECTED[(resolution,
                                                                                cell)]))


def test_the_grid_is_the_image_the_right_way_up(tmp_path):
    """What `miucb plot` draws (blocked[j, i] at x = i, y = j, origin lower) is the image:
    its top-left pixel is the top-left cell, its bottom row the lowest cells."""
    write_map(tmp_path / "maps")
    sc = load_scenario(write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5}))
    blocked = GridMap(sc.map).blocked
    ny = sc.map.size[1]
    assert blocked[ny - 1, 0] and blocked[0, 6] and not blocked[0, 0]
    assert (blocked[::-1] == (occupancy(PIXELS, meta()) != FREE)).all()


def test_rectangles_add_to_the_image_and_an_explicit_size_must_match(tmp_path, capsys):
    write_map(tmp_path / "maps")
    sc = load_scenario(write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5, "size": [8, 6],
                                             "obstacles": [[2, 0, 4, 1]]}))
    blocked = GridMap(sc.map).blocked
    assert blocked[0, 2] and blocked[0, 3] and blocked.sum() == 6
    team = write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5, "size": [8, 5]})
    assert run(["simulate", str(team)]) == 2
    assert "map.size: [8, 5], but the image maps/m.yaml makes [8, 6] cells" in one_line(capsys)


def test_simulate_runs_on_an_image_map(tmp_path, capsys):
    write_map(tmp_path / "maps", name="m.png")
    team = write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5})
    assert run(["simulate", str(team), "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "step   1/3" in out and "mission image-map seed 1 objective mi_ucb:" in out
    assert "targets confirmed" in out and "distance red" in out


def test_the_scenario_holds_the_maps_content_so_its_hash_does(tmp_path):
    """The hash that keys an experiment's runs, and the fingerprint every process of a mission
    compares, change with the image's content, not with its path."""
    write_map(tmp_path / "a" / "maps")
    write_map(tmp_path / "b" / "elsewhere")
    changed = PIXELS.copy()
    changed[4, 4] = O
    write_map(tmp_path / "c" / "maps", changed)
    a = load_scenario(write_team(tmp_path / "a", {"image": "maps/m.yaml", "cell": 0.5}))
    b = load_scenario(write_team(tmp_path / "b", {"image": "elsewhere/m.yaml", "cell": 0.5}))
    c = load_scenario(write_team(tmp_path / "c", {"image": "maps/m.yaml", "cell": 0.5}))
    assert scenario_hash(a) == scenario_hash(b) != scenario_hash(c)
    assert fingerprint(a, 1, "lockstep") == fingerprint(b, 1, "lockstep")
    assert fingerprint(a, 1, "lockstep") != fingerprint(c, 1, "lockstep")


def test_a_scenario_written_back_needs_no_image(tmp_path):
    # `miucb experiment --processes` writes the overridden scenario as a team file elsewhere
    write_map(tmp_path / "maps")
    sc = load_scenario(write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5}))
    out = tmp_path / "out"
    out.mkdir()
    shutil.rmtree(tmp_path / "maps")
    write_team_yaml(out / "team.yaml", sc, {})
    again, _ = load_team_file(out / "team.yaml")
    assert again == sc


# ---------------------------------------------------------------------------- bad maps


def run(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("miucb: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def _yaml(**change) -> str:
    return yaml.safe_dump(map_yaml(**change))


# name: (what to do to the map in `maps/`, the file the error names, what it says)
BAD = {
    "no map YAML": (lambda d: (d / "m.yaml").unlink(), "m.yaml", "cannot read the map YAML"),
    "no image": (lambda d: (d / "m.pgm").unlink(), "m.pgm", "no such image file"),
    "not an image": (lambda d: (d / "m.pgm").write_bytes(b"P5\nnot a header at all\n"),
                     "m.pgm", "cannot read the image"),
    "a truncated image": (lambda d: (d / "m.pgm").write_bytes(b"P5\n8 6\n255\n" + bytes(10)),
                          "m.pgm", "cannot read the image"),
    "a JPEG": (lambda d: Image.fromarray(PIXELS).save(d / "m.pgm", format="JPEG"),
               "m.pgm", "a map image is a PGM or PNG file"),
    "a 16-bit image": (lambda d: Image.fromarray(PIXELS.astype(np.uint16) * 200).save(
        d / "m.pgm"), "m.pgm", "pixel mode I"),
    "too many pixels": (lambda d: (d / "m.pgm").write_bytes(b"P5\n6000 6000\n255\n"),
                        "m.pgm", "a map image is at most 25,000,000 pixels"),
    "too many cells": (lambda d: (d / "m.yaml").write_text(_yaml(resolution=1000.0)),
                       "m.pgm", "a map is at most 4,000,000 cells"),
    "not YAML": (lambda d: (d / "m.yaml").write_text("image: [m.pgm\n"), "m.yaml",
                 "not valid YAML"),
    "not a mapping": (lambda d: (d / "m.yaml").write_text("- m.pgm\n"), "m.yaml",
                      "must be a mapping"),
    "an unknown key": (lambda d: (d / "m.yaml").write_text(_yaml(ocupied_thresh=0.6)),
                       "m.yaml", "ocupied_thresh: Extra inputs are not permitted"),
    "a rotated origin": (lambda d: (d / "m.yaml").write_text(_yaml(origin=[0.0, 0.0, 0.3])),
                         "m.yaml", "origin: yaw 0.3: only an unrotated map"),
    "a bad origin": (lambda d: (d / "m.yaml").write_text(_yaml(origin=[0.0, 0.0])),
                     "m.yaml", "origin"),
    "resolution 0": (lambda d: (d / "m.yaml").write_text(_yaml(resolution=0)), "m.yaml",
                     "resolution: Input should be greater than 0"),
    "negate 2": (lambda d: (d / "m.yaml").write_text(_yaml(negate=2)), "m.yaml",
                 "negate: 2: 0 or 1 expected"),
    "a threshold above 1": (lambda d: (d / "m.yaml").write_text(_yaml(occupied_thresh=1.5)),
                            "m.yaml", "occupied_thresh: Input should be less than or equal"),
    "thresholds the wrong way": (lambda d: (d / "m.yaml").write_text(_yaml(free_thresh=0.9)),
                                 "m.yaml", "free_thresh: 0.9 is above occupied_thresh"),
    "mode scale": (lambda d: (d / "m.yaml").write_text(_yaml(mode="scale")), "m.yaml",
                   "mode: 'scale': only trinary"),
    **{f"no {key}": (lambda d, key=key: (d / "m.yaml").write_text(_yaml(**{key: None})),
                     "m.yaml", f"{key}: missing")
       for key in ("image", "resolution", "origin", "occupied_thresh", "free_thresh",
                   "negate")},
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_map_is_one_line_naming_the_file_exit_2(tmp_path, capsys, case):
    spoil, file, says = BAD[case]
    write_map(tmp_path / "maps")
    spoil(tmp_path / "maps")
    team = write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5})
    assert run(["simulate", str(team)]) == 2
    err = one_line(capsys)
    assert f"{team}: map.image: {tmp_path / 'maps' / file}: " in err, err
    assert says in err, err


@pytest.mark.parametrize("section, says", [
    ({"image": "maps/m.yaml", "ascii": "#"}, "map: give either 'image' or 'ascii', not both"),
    ({"image": 3}, "map.image: 3: expected the path of a map_server YAML file"),
    ({"image": "maps/m.yaml", "cell": -1}, "map.cell: -1: a map from an image needs"),
])
def test_a_bad_map_section_is_one_line_exit_2(tmp_path, capsys, section, says):
    write_map(tmp_path / "maps")
    team = write_team(tmp_path, section)
    assert run(["simulate", str(team)]) == 2
    err = one_line(capsys)
    assert err.startswith(f"miucb: {team}: ") and says in err, err


@pytest.mark.processes
def test_a_miucb_process_reports_a_bad_map_in_one_line(tmp_path):
    write_map(tmp_path / "maps")
    (tmp_path / "maps" / "m.pgm").unlink()
    team = write_team(tmp_path, {"image": "maps/m.yaml", "cell": 0.5})
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "simulate", str(team)],
                       capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 2 and p.stdout == "", p.stderr
    assert p.stderr == (f"miucb: {team}: map.image: {tmp_path / 'maps' / 'm.pgm'}: no such "
                        "image file\n")

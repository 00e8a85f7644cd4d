"""Draw the demonstration maps (`demo-station`, `demo-airbase`) as ROS map_server maps: a YAML
and an 8-bit grey image beside it, at 0.5 m a pixel. Run from anywhere:

    python3 deploy/teams/maps/make_maps.py          # writes the files beside this script
    python3 deploy/teams/maps/make_maps.py --check  # exit 1 if a committed file differs

Shapes are rectangles given in metres, x east and y north from the image's lower-left corner
(the team file's frame). Obstacles are black or dark grey (occupied: map_server's p above 0.65);
roads, rails, asphalt and grass are light greys that map_server reads as free (p below 0.196),
so the image shows them and the grid does not block them. Every building is laid on whole
2 m cells, the team files' cell, so no building grows in the resampling; a parked car is smaller
than its 2 m x 4 m bay and blocks the bay's two cells.

The environments are in the spirit of the paper's practical demonstrations (Lee et al.,
section VI-B), not surveys of the places: an urban block by a railway station (Roma St.,
Brisbane) and an air base's rows of hangars (RAAF Base Point Cook).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
RESOLUTION = 0.5  # metres per pixel
SIZE_M = 60.0  # both maps are 60 m x 60 m: 30 x 30 cells of 2 m

# greys (0 black .. 255 white); map_server: p = (255 - v) / 255, occupied above 0.65, free
# below 0.196
FREE = 254  # map_saver's free
GRASS = 242
ASPHALT = 232
RAIL = 212  # still free (p = 0.17)
BUILDING = 0
CAR = 70  # occupied (p = 0.73)
TREE = 40

MAP_YAML = ("image: {image}\nresolution: {resolution}\norigin: [0.0, 0.0, 0.0]\n"
            "occupied_thresh: 0.65\nfree_thresh: 0.196\nnegate: 0\n")


class Canvas:
    """A grey image drawn in metres, y up."""

    def __init__(self, size_m: float, background: int = FREE):
        n = round(size_m / RESOLUTION)
        self.px = np.full((n, n), background, dtype=np.uint8)

    def rect(self, x0: float, y0: float, x1: float, y1: float, value: int) -> None:
        """Fill [x0, x1) x [y0, y1) metres."""
        h = self.px.shape[0]
        c0, c1 = round(x0 / RESOLUTION), round(x1 / RESOLUTION)
        r0, r1 = h - round(y1 / RESOLUTION), h - round(y0 / RESOLUTION)  # row 0 is the top
        self.px[r0:r1, c0:c1] = value


def station() -> np.ndarray:
    """An urban block by a railway station: the rail corridor along the south edge (tracks,
    two platform canopies, the station building), a street, a tall building in the east, a
    parking lot in the upper middle with three rows of parked cars, open ground in the west."""
    c = Canvas(SIZE_M)
    # the rail corridor, y 0-18 m: ballast and six rails
    c.rect(0, 0, 60, 18, ASPHALT)
    for y in (2.5, 4.0, 6.5, 8.0, 13.5, 15.0):
        c.rect(0, y, 60, y + 0.5, RAIL)
    c.rect(4, 10, 24, 12, BUILDING)  # platform canopies between the track pairs
    c.rect(36, 10, 56, 12, BUILDING)
    c.rect(26, 10, 34, 18, BUILDING)  # the station building, over the platforms
    # a street north of the station and one north-south past the tall building
    c.rect(0, 18, 60, 22, ASPHALT)
    c.rect(38, 22, 42, 60, ASPHALT)
    # the tall building
    c.rect(44, 28, 56, 44, BUILDING)
    c.rect(46, 48, 52, 54, BUILDING)  # its annexe
    # the parking lot, x 12-36 m, y 38-58 m: three rows of bays 2 m x 4 m, aisles of 2 m
    c.rect(12, 38, 36, 58, ASPHALT)
    rng = np.random.default_rng(15)  # which bays hold a car: fixed, so the map is reproducible
    for y in (40, 46, 52):
        for x in range(12, 36, 2):
            if rng.random() < 0.6:
                c.rect(x + 0.5, y + 0.5, x + 2, y + 4, CAR)  # 1.5 m x 3.5 m
    # open ground in the west, a few trees, and a low block by the street
    c.rect(0, 22, 10, 60, GRASS)
    for x, y in ((2, 30), (6, 40), (2, 50), (6, 56)):
        c.rect(x, y, x + 2, y + 2, TREE)
    c.rect(14, 24, 24, 30, BUILDING)
    return c.px


def airbase() -> np.ndarray:
    """An air base: an apron along the south, three rows of hangars 8 m deep with taxiways of
    6 m between the rows and alleyways of 4 m between the hangars of a row (not in line from
    row to row, so no alley looks through the next row), a long workshop east of the rows with
    a strip of 4 m behind it, seen only from its two ends, and a shed and a control tower on
    the grass to the north. From a taxiway an alley is seen only straight down it."""
    c = Canvas(SIZE_M, GRASS)
    c.rect(0, 0, 60, 12, ASPHALT)  # the apron
    c.rect(0, 12, 60, 50, ASPHALT)  # the rows, their alleys and the taxiways between them
    rows = {14: ((2, 12), (16, 26), (30, 40), (44, 50)),  # a row's y: its hangars' x spans
            28: ((2, 18), (22, 34), (38, 50)),
            42: ((2, 10), (14, 24), (28, 38), (42, 50))}
    for y0, hangars in rows.items():
        for x0, x1 in hangars:
            c.rect(x0, y0, x1, y0 + 8, BUILDING)
    c.rect(52, 14, 56, 44, BUILDING)  # the workshop
    c.rect(48, 52, 60, 56, BUILDING)  # a shed
    c.rect(20, 54, 24, 58, BUILDING)  # the control tower
    return c.px


MAPS = {"demo-station": (station, "pgm"), "demo-airbase": (airbase, "png")}


def files() -> dict[str, bytes]:
    """Every file this script writes: name -> bytes."""
    from io import BytesIO

    out: dict[str, bytes] = {}
    for name, (draw, ext) in MAPS.items():
        buf = BytesIO()
        Image.fromarray(draw()).save(buf, format="PPM" if ext == "pgm" else "PNG")
        out[f"{name}.{ext}"] = buf.getvalue()
        out[f"{name}.yaml"] = MAP_YAML.format(image=f"{name}.{ext}",
                                              resolution=RESOLUTION).encode()
    return out


def main(argv: list[str]) -> int:
    check = argv == ["--check"]
    if argv and not check:
        print("usage: make_maps.py [--check]", file=sys.stderr)
        return 2
    stale = []
    for name, data in files().items():
        path = HERE / name
        if check:
            if not path.is_file() or path.read_bytes() != data:
                stale.append(name)
        else:
            path.write_bytes(data)
            print(f"wrote {path}")
    if stale:
        print(f"differ from what make_maps.py draws: {', '.join(stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

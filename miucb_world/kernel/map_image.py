"""Maps from images: a ROS map_server map (a YAML file and a PGM or PNG beside it) as the team
file's obstacle grid.

The conversion is pure (`image_to_grid`: pixels and parameters in, blocked cells out) and
follows map_server's trinary mode: a pixel's value is the mean of its channels (alpha
included, as map_server does), `p = (255 - value) / 255` (`value` itself if `negate`), occupied
if `p > occupied_thresh`, free if `p < free_thresh`, unknown otherwise. Two choices of ours, for
a grid whose cells are only free or obstacle:

- unknown is an obstacle: a robot is never sent into, nor a target placed in, ground the map
  does not know, and the unknown band map_server maps carry around the mapped area becomes
  their border;
- a coarse cell is an obstacle if any pixel it overlaps is occupied or unknown: walls in these
  maps are one or two pixels thick, so a majority vote at a coarser cell would erase them and
  let robots see and drive through walls; "any" keeps every wall, at the price of obstacles
  growing by up to a cell (as a costmap's inflation does).

The grid covers the whole image: its lower-left corner is the image's (map_server's `origin`),
and a cell reaching past the image's top or right edge is partly unknown, hence an obstacle.
Row 0 of the image is its top (the highest y); row 0 of the grid is the lowest y.

Reading the files (`read_map`) is the edge: bounded sizes, Pillow for the image (PGM or PNG
only), every failure a MapImageError naming the file.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)

MAX_MAP_YAML_BYTES = 64 << 10  # a map_server YAML is a few lines
MAX_IMAGE_PIXELS = 25_000_000  # 5,000 x 5,000: a 250 m square at map_server's usual 0.05 m
IMAGE_FORMATS = ("PNG", "PPM")  # Pillow's names: PPM reads PGM (and PBM, PPM)
_EPS = 1e-6  # pixels: cell edges this close to a pixel edge are on it (float round-off)


class MapImageError(ValueError):
    """A map YAML or image that cannot be used; the message names the file."""


class MapYaml(BaseModel):
    """A map_server map's YAML (ROS 1 map_server, ROS 2 nav2_map_server): every key map_server
    requires; `mode` may be given, and only its default, trinary, is supported."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image: str = Field(min_length=1, description="the image, relative to the YAML file")
    resolution: float = Field(gt=0, allow_inf_nan=False, description="metres per pixel")
    origin: tuple[float, float, float] = Field(
        description="[x, y, yaw] of the image's lower-left pixel in the map frame (m, rad)")
    occupied_thresh: float = Field(ge=0, le=1)
    free_thresh: float = Field(ge=0, le=1)
    negate: bool = Field(description="0 or 1: 1 reads white as occupied")
    mode: str = "trinary"

    @field_validator("origin")
    @classmethod
    def _origin(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("three finite numbers [x, y, yaw] expected")
        if v[2] != 0:
            raise ValueError(f"yaw {v[2]:g}: only an unrotated map (yaw 0) is supported")
        return v

    @field_validator("negate", mode="before")
    @classmethod
    def _negate(cls, v: object) -> object:
        if v not in (0, 1) or isinstance(v, float):
            raise ValueError(f"{v!r}: 0 or 1 expected")
        return bool(v)

    @field_validator("mode")
    @classmethod
    def _mode(cls, v: str) -> str:
        if v != "trinary":
            raise ValueError(f"{v!r}: only trinary is supported (occupied, free, unknown)")
        return v

    @field_validator("free_thresh")
    @classmethod
    def _order(cls, v: float, info: ValidationInfo) -> float:
        occ = info.data.get("occupied_thresh")
        if occ is not None and v > occ:
            raise ValueError(f"{v:g} is above occupied_thresh ({occ:g})")
        return v


# --------------------------------------------------------------------------------------------
# The conversion (pure)

OCCUPIED, FREE, UNKNOWN = 100, 0, -1  # map_server's OccupancyGrid values


def occupancy(pixels: np.ndarray, meta: MapYaml) -> np.ndarray:
    """(H, W) int8 OCCUPIED / FREE / UNKNOWN per pixel, as map_server's trinary mode decides,
    for (H, W) or (H, W, channels) uint8 pixels, row 0 the image's top."""
    px = pixels if pixels.ndim == 3 else pixels[:, :, None]
    channels = px.shape[2]
    total = px.sum(axis=2, dtype=np.uint16)
    # every possible channel sum, decided with map_server's own arithmetic (exact at the edges)
    value = np.arange(255 * channels + 1) / channels
    if meta.negate:
        value = 255 - value
    p = (255 - value) / 255.0
    table = np.where(p > meta.occupied_thresh, OCCUPIED,
                     np.where(p < meta.free_thresh, FREE, UNKNOWN)).astype(np.int8)
    return table[total]


def grid_size(width_px: int, height_px: int, resolution: float, cell: float) -> tuple[int, int]:
    """Cells along x and y that cover a `width_px` x `height_px` image of `resolution` m."""
    ratio = cell / resolution  # pixels per cell
    return (max(1, math.ceil(width_px / ratio - _EPS)),
            max(1, math.ceil(height_px / ratio - _EPS)))


def _any_per_cell(blocked: np.ndarray, n: int, ratio: float, axis: int) -> np.ndarray:
    """Along `axis`, cell k holds the pixels overlapping [k, k + 1) * ratio: True if any of
    them is; pixels past the array's end (beyond the image) count as True (unknown)."""
    starts = np.floor(np.arange(n) * ratio + _EPS).astype(np.int64)
    ends = np.maximum(np.ceil(np.arange(1, n + 1) * ratio - _EPS).astype(np.int64), starts + 1)
    pad = max(1, int(ends[-1]) - blocked.shape[axis] + 1)  # + 1: reduceat's indices in range
    widths = [(0, 0), (0, 0)]
    widths[axis] = (0, pad)
    padded = np.pad(blocked, widths, constant_values=True)
    return np.logical_or.reduceat(padded, np.stack([starts, ends], 1).ravel(), axis=axis).take(
        np.arange(0, 2 * n, 2), axis=axis)


def image_to_grid(pixels: np.ndarray, meta: MapYaml, cell: float) -> np.ndarray:
    """The (ny, nx) bool obstacle grid, row 0 the lowest y (the team file's grid), of a
    map_server image resampled to `cell` m: a cell is an obstacle if any pixel it overlaps is
    occupied or unknown (see the module's docstring for why)."""
    blocked = (occupancy(pixels, meta) != FREE)[::-1]  # row 0 = the image's bottom
    h, w = blocked.shape
    nx, ny = grid_size(w, h, meta.resolution, cell)
    ratio = cell / meta.resolution
    return _any_per_cell(_any_per_cell(blocked, nx, ratio, axis=1), ny, ratio, axis=0)


def ascii_rows(grid: np.ndarray) -> str:
    """A (ny, nx) bool grid as the team file's `ascii` map: '#' obstacle, '.' free, top row =
    highest y."""
    ny, nx = grid.shape
    out = np.full((ny, nx + 1), ord("\n"), dtype=np.uint8)
    out[:, :nx] = np.where(grid[::-1], ord("#"), ord("."))
    return out.tobytes().decode("ascii")


# --------------------------------------------------------------------------------------------
# Reading the files (the edge)


def read_map_yaml(path: Path) -> MapYaml:
    """The map YAML at `path`, checked; MapImageError naming the file if it is unusable."""
    try:
        size = path.stat().st_size
        if size > MAX_MAP_YAML_BYTES:
            raise MapImageError(f"{path}: {size:,} bytes; a map YAML is at most "
                                f"{MAX_MAP_YAML_BYTES:,}")
        data = yaml.safe_load(path.read_bytes()[:MAX_MAP_YAML_BYTES + 1].decode("utf-8"))
    except OSError as e:
        raise MapImageError(f"{path}: cannot read the map YAML: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise MapImageError(f"{path}: not UTF-8 text (byte {e.start}); a map is YAML") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise MapImageError(f"{path}: not valid YAML: {getattr(e, 'problem', None) or e}"
                            f"{where}") from None
    if not isinstance(data, dict):
        raise MapImageError(f"{path}: a map_server YAML must be a mapping (image, resolution, "
                            "origin, occupied_thresh, free_thresh, negate)")
    try:
        return MapYaml.model_validate(data)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: "
            f"{'missing' if e['type'] == 'missing' else e['msg'].removeprefix('Value error, ')}"
            for e in err.errors())
        raise MapImageError(f"{path}: invalid map YAML: {problems}") from None


def read_image(path: Path, resolution: float, cell: float, max_cells: int) -> np.ndarray:
    """The image's pixels, (H, W) or (H, W, channels) uint8, row 0 its top; refused before
    decoding if over MAX_IMAGE_PIXELS or if its grid at `cell` m would exceed `max_cells`."""
    from PIL import Image  # only a team file with a map image needs Pillow

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our limit is lower
            im = Image.open(path, formats=IMAGE_FORMATS)
        with im:
            w, h = im.size
            if w * h > MAX_IMAGE_PIXELS:
                raise MapImageError(f"{path}: {w} x {h} pixels; a map image is at most "
                                    f"{MAX_IMAGE_PIXELS:,} pixels")
            nx, ny = grid_size(w, h, resolution, cell)
            if nx * ny > max_cells:
                raise MapImageError(
                    f"{path}: {w} x {h} pixels of {resolution:g} m make {nx} x {ny} cells of "
                    f"{cell:g} m; a map is at most {max_cells:,} cells (a larger map.cell "
                    f"makes fewer)")
            if im.mode in ("1", "P", "PA"):
                im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info
                                else ("L" if im.mode == "1" else "RGB"))
            if im.mode not in ("L", "LA", "RGB", "RGBA"):
                raise MapImageError(f"{path}: pixel mode {im.mode}: a map image is 8-bit "
                                    "grey, grey and alpha, RGB or RGBA")
            return np.asarray(im, dtype=np.uint8)
    except Image.DecompressionBombError:
        raise MapImageError(f"{path}: a map image is at most {MAX_IMAGE_PIXELS:,} pixels") \
            from None
    except FileNotFoundError:
        raise MapImageError(f"{path}: no such image file") from None
    except Image.UnidentifiedImageError:
        raise MapImageError(f"{path}: cannot read the image (not one Pillow reads as PGM or "
                            "PNG); a map image is a PGM or PNG file") from None
    except (OSError, ValueError, SyntaxError, EOFError) as e:
        if isinstance(e, MapImageError):
            raise
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise MapImageError(f"{path}: cannot read the image ({' '.join(reason.split())}); a "
                            f"map image is a PGM or PNG file") from None


def read_map(yaml_path: Path, cell: float, max_cells: int) -> np.ndarray:
    """The obstacle grid, (ny, nx) bool with row 0 the lowest y, of the map_server map whose
    YAML is `yaml_path`, at `cell` m per cell."""
    meta = read_map_yaml(yaml_path)
    image = yaml_path.parent / meta.image
    pixels = read_image(image, meta.resolution, cell, max_cells)
    return image_to_grid(pixels, meta, cell)

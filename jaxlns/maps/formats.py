"""Map sources (SPEC §4.2): ROS map_server YAML, Moving AI ``.map``, PNG/PGM images, ``.npy``
occupancy arrays and ``jaxlns.obstacles/1`` obstacle lists, read into :class:`Occupancy` (a
grid of cells) or :class:`Obstacles` (polygons in 2-D, boxes in 3-D). Host side, numpy.

Every reader raises :class:`MapError` (a :class:`jaxlns.problem.ProblemError`) naming the file
and the field: ``depot.yaml: resolution: must be > 0, got -1``.

Cells are stored in **world-axis order**: ``state[ix, iy]`` is the cell in column ``ix`` and
row ``iy`` counted from the *bottom* of the image, so that cell ``(ix, iy)`` spans
``[ix, ix+1] × [iy, iy+1]`` times the resolution in the map's frame (its origin and yaw).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxlns.problem import MAX_ABS, ProblemError, read_json

__all__ = [
    "FREE", "OCCUPIED", "UNKNOWN", "MapError", "Obstacles", "Occupancy", "read_source",
    "to_local", "to_world",
]

FREE, OCCUPIED, UNKNOWN = 0, 1, -1
#: the extensions :func:`read_source` reads by
IMAGE_SUFFIXES = (".png", ".pgm", ".ppm", ".bmp", ".jpg", ".jpeg", ".tif", ".tiff")
#: nav2 map_server's defaults for an image without a YAML
DEFAULT_OCCUPIED_THRESH, DEFAULT_FREE_THRESH = 0.65, 0.25
#: Moving AI terrain: passable ('.', 'G' ground, 'S' swamp); every other character blocks
MOVINGAI_FREE = ".GS"
MOVINGAI_BLOCKED = "@OTW"
#: largest grid accepted (cells), far above any public map
MAX_CELLS = 50_000_000


class MapError(ProblemError):
    """A map source or map file is malformed; the message names the file and the field."""


@dataclasses.dataclass(frozen=True, eq=False)
class Occupancy:
    """A grid map. ``state``: int8 (nx, ny) in world-axis order (module docstring), values
    :data:`FREE`, :data:`OCCUPIED`, :data:`UNKNOWN`; one cell is ``resolution`` map units;
    ``origin``: (x, y, yaw), the pose of the lower-left corner of cell (0, 0) (map_server's
    convention); ``kind``: "ros", "movingai", "image" or "npy"."""

    state: np.ndarray
    resolution: float = 1.0
    origin: tuple = (0.0, 0.0, 0.0)
    kind: str = "image"
    source: str = ""

    @property
    def free(self) -> np.ndarray:
        return self.state == FREE

    def rows(self) -> list[str]:
        """The grid as text, top row first: '.' free, '@' occupied, '?' unknown."""
        chars = np.array(["?", ".", "@"])  # index state + 1
        img = self.state[:, ::-1].T  # rows from the top
        return ["".join(chars[r + 1]) for r in img]


@dataclasses.dataclass(frozen=True, eq=False)
class Obstacles:
    """Obstacles in a bounded world: ``bounds`` (2, d), ``polygons`` (2-D, each (V, 2)) or
    ``boxes`` (3-D, each (2, 3): lower and upper corner)."""

    bounds: np.ndarray
    polygons: tuple = ()
    boxes: tuple = ()
    source: str = ""

    @property
    def dim(self) -> int:
        return int(self.bounds.shape[1])

    def inner_bounds(self, radius: float, where: str) -> tuple[np.ndarray, np.ndarray]:
        """The bounds moved in by ``radius`` (the robot's centre keeps it from the world's
        walls); :class:`MapError` naming ``--robot-radius`` when nothing is left."""
        lo, hi = self.bounds[0] + radius, self.bounds[1] - radius
        if np.any(hi <= lo):
            raise MapError(where, "--robot-radius", f"the robot radius {radius:g} leaves no "
                           f"room inside the bounds")
        return lo, hi


def to_world(local: np.ndarray, origin) -> np.ndarray:
    """Map-frame points (..., 2) to the world: rotated by the origin's yaw, then shifted by its
    position (map_server's convention)."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return np.asarray(local, float) @ np.array([[c, s], [-s, c]]) + np.asarray(origin[:2], float)


def to_local(world: np.ndarray, origin) -> np.ndarray:
    """World points (..., 2) to the map frame (:func:`to_world`'s inverse)."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return (np.asarray(world, float) - np.asarray(origin[:2], float)) @ np.array([[c, -s],
                                                                                   [s, c]])


def read_source(path: str | Path, resolution: float | None = None,
                origin: tuple | None = None) -> Occupancy | Obstacles:
    """Read a map source by its extension: ``.yaml``/``.yml`` (ROS map_server), ``.map``
    (Moving AI), an image (:data:`IMAGE_SUFFIXES`), ``.npy``, ``.json`` (jaxlns.obstacles/1).
    ``resolution`` and ``origin`` (x, y[, yaw]) place an image or array in the world (default
    1 and 0 0); a ROS YAML and a Moving AI map bring their own, and giving them there is bad
    input."""
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise MapError(src, "", "no such file")
    if path.is_dir():
        raise MapError(src, "", "is a directory, not a map")
    suffix = path.suffix.lower()
    placed = resolution is not None or origin is not None
    if suffix in (".yaml", ".yml", ".map", ".json") and placed:
        raise MapError(src, "--resolution/--origin", "apply to images and .npy arrays only "
                       "(a ROS YAML and a Moving AI map set their own frame)")
    if suffix in (".yaml", ".yml"):
        return read_ros(path)
    if suffix == ".map":
        return read_movingai(path)
    if suffix == ".json":
        return read_obstacles(path)
    res = 1.0 if resolution is None else _positive(src, "--resolution", resolution)
    org = _origin(src, "--origin", [0.0, 0.0] if origin is None else list(origin))
    if suffix == ".npy":
        return read_npy(path, res, org)
    if suffix in IMAGE_SUFFIXES:
        state = _image_state(path, src, DEFAULT_OCCUPIED_THRESH, DEFAULT_FREE_THRESH, False,
                             "trinary")
        return Occupancy(state, res, org, "image", src)
    raise MapError(src, "", f"unknown map format {suffix or '(no extension)'!r}: expected a "
                   ".yaml (ROS map_server), .map (Moving AI), image (.png, .pgm), .npy or "
                   ".json (jaxlns.obstacles/1)")


# ---------------------------------------------------------------------------------------------
def _positive(src: str, field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise MapError(src, field, f"must be a finite number, got {v!r}")
    if v <= 0:
        raise MapError(src, field, f"must be > 0, got {v:g}")
    if v > MAX_ABS:
        raise MapError(src, field, f"magnitude {v:g} exceeds {MAX_ABS:g}")
    return float(v)


def _number(src: str, field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or abs(v) > MAX_ABS:
        raise MapError(src, field, f"must be a finite number, got {v!r}")
    return float(v)


def _origin(src: str, field: str, v: Any) -> tuple:
    if not isinstance(v, (list, tuple)) or len(v) not in (2, 3):
        raise MapError(src, field, f"must be [x, y] or [x, y, yaw], got {v!r}")
    vals = [_number(src, f"{field}[{i}]", e) for i, e in enumerate(v)]
    if len(vals) == 2:
        vals.append(0.0)
    return tuple(vals)


def read_ros(path: Path) -> Occupancy:
    """A ROS map_server YAML (``image``, ``resolution``, ``origin`` [x, y, yaw], ``negate``,
    ``occupied_thresh``, ``free_thresh``, ``mode``) and its image, classified by nav2's rule:
    ``occ = 1 - shade`` (``shade`` when ``negate``), occupied when ``occ > occupied_thresh``,
    free when ``occ < free_thresh``, else unknown; unknown is not free."""
    import yaml

    src = str(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise MapError(src, "", f"is not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise MapError(src, "", "must be a YAML mapping with image, resolution and origin")
    for key in ("image", "resolution", "origin"):
        if key not in doc:
            raise MapError(src, key, "is missing")
    image = doc["image"]
    if not isinstance(image, str) or not image:
        raise MapError(src, "image", f"must be a file name, got {image!r}")
    res = _positive(src, "resolution", doc["resolution"])
    org = _origin(src, "origin", doc["origin"])
    negate = doc.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise MapError(src, "negate", f"must be 0 or 1, got {negate!r}")
    occ_t = _number(src, "occupied_thresh", doc.get("occupied_thresh",
                                                     DEFAULT_OCCUPIED_THRESH))
    free_t = _number(src, "free_thresh", doc.get("free_thresh", DEFAULT_FREE_THRESH))
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise MapError(src, "free_thresh", f"thresholds must satisfy 0 <= free_thresh "
                       f"({free_t:g}) <= occupied_thresh ({occ_t:g}) <= 1")
    mode = doc.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise MapError(src, "mode", f"must be trinary, scale or raw, got {mode!r}")
    img = Path(image) if Path(image).is_absolute() else path.parent / image
    state = _image_state(img, f"{src}: image {image}", occ_t, free_t, bool(negate), mode)
    return Occupancy(state, res, org, "ros", src)


def _image_state(path: Path, src: str, occ_t: float, free_t: float, negate: bool,
                 mode: str) -> np.ndarray:
    """Cell states of an image by map_server's rule (:func:`read_ros`), world-axis order."""
    from PIL import Image, UnidentifiedImageError

    if not path.exists():
        raise MapError(src, "", "no such image file")
    try:
        with Image.open(path) as im:
            im.load()
            if im.width * im.height > MAX_CELLS:
                raise MapError(src, "", f"{im.width} x {im.height} pixels exceed "
                               f"{MAX_CELLS} cells")
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            if im.mode == "1":
                im = im.convert("L")
            if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                a = np.asarray(im, np.float64)
                a = a[..., None] / (65535.0 if a.max() > 255 else 255.0)
                alpha = None
            else:
                if im.mode not in ("L", "LA", "RGB", "RGBA"):
                    im = im.convert("RGBA" if "A" in im.mode else "RGB")
                a = np.asarray(im, np.float64) / 255.0
                if a.ndim == 2:
                    a = a[..., None]
                alpha = a[..., -1] if im.mode in ("LA", "RGBA") else None
                if alpha is not None:
                    a = a[..., :-1]
    except MapError:
        raise
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise MapError(src, "", f"is not a readable image ({e})") from None
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise MapError(src, "", "the image has no pixels")
    if alpha is not None and mode == "trinary":
        # map_server averages the opacity in with the colour channels in trinary mode
        shade = (a.sum(axis=-1) + alpha) / (a.shape[-1] + 1)
    else:
        shade = a.mean(axis=-1)
    occ = shade if negate else 1.0 - shade
    state = np.full(shade.shape, UNKNOWN, np.int8)
    if mode == "raw":
        v = np.rint(shade * 255)
        state[v == 0] = FREE
        state[(v > 0) & (v <= 100)] = OCCUPIED  # any occupancy at all is not free
    else:
        state[occ > occ_t] = OCCUPIED
        state[occ < free_t] = FREE
        if mode == "scale" and alpha is not None:
            state[alpha < 1.0] = UNKNOWN
    return np.ascontiguousarray(state[::-1].T)  # rows from the top -> world-axis order


def read_movingai(path: Path) -> Occupancy:
    """A Moving AI grid map: ``type``, ``height``, ``width``, ``map``, then ``height`` rows of
    ``width`` characters; '.', 'G', 'S' are passable, '@', 'O', 'T', 'W' are not (SPEC
    §4.2: cell (x, y), y counted from the top, is the unit square [x, x+1] × [H-1-y, H-y])."""
    src = str(path)
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except UnicodeDecodeError:
        raise MapError(src, "", "is not an ASCII Moving AI map") from None
    header: dict[str, str] = {}
    k = 0
    while k < len(lines) and lines[k].strip() != "map":
        parts = lines[k].split()
        if len(parts) != 2 or parts[0] not in ("type", "height", "width"):
            raise MapError(src, f"line {k + 1}", f"expected 'type T', 'height H', 'width W' "
                           f"or 'map', got {lines[k][:40]!r}")
        header[parts[0]] = parts[1]
        k += 1
    for key in ("height", "width"):
        if key not in header:
            raise MapError(src, key, "is missing from the header")
        if not header[key].isdigit() or int(header[key]) == 0:
            raise MapError(src, key, f"must be a positive integer, got {header[key]!r}")
    if k == len(lines):
        raise MapError(src, "map", "the 'map' line is missing")
    H, W = int(header["height"]), int(header["width"])
    if H * W > MAX_CELLS:
        raise MapError(src, "", f"{W} x {H} cells exceed {MAX_CELLS}")
    rows = lines[k + 1 : k + 1 + H]
    if len(rows) < H:
        raise MapError(src, "map", f"has {len(rows)} rows, the header says height {H}")
    grid = np.empty((H, W), np.int8)
    for y, row in enumerate(rows):
        row = row.rstrip("\r")
        if len(row) < W:
            raise MapError(src, f"row {y}", f"has {len(row)} cells, the header says width {W}")
        chars = np.frombuffer(row[:W].encode("ascii"), np.uint8)
        free = np.isin(chars, np.frombuffer(MOVINGAI_FREE.encode(), np.uint8))
        blocked = np.isin(chars, np.frombuffer(MOVINGAI_BLOCKED.encode(), np.uint8))
        bad = ~(free | blocked)
        if bad.any():
            x = int(np.argmax(bad))
            raise MapError(src, f"row {y}", f"column {x}: unknown terrain {row[x]!r} "
                           f"(passable {MOVINGAI_FREE!r}, blocked {MOVINGAI_BLOCKED!r})")
        grid[y] = np.where(free, FREE, OCCUPIED)
    return Occupancy(np.ascontiguousarray(grid[::-1].T), 1.0, (0.0, 0.0, 0.0), "movingai",
                     src)


def read_npy(path: Path, resolution: float = 1.0, origin=(0.0, 0.0, 0.0)) -> Occupancy:
    """A ``.npy`` occupancy array laid out as an image (row 0 at the top): ``True`` or 1 is
    occupied, ``False`` or 0 free, a negative value unknown (not free)."""
    src = str(path)
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise MapError(src, "", f"is not a readable .npy array ({e})") from None
    if a.ndim != 2:
        raise MapError(src, "", f"must be a 2-D array (rows, columns), got shape {a.shape}")
    if a.size == 0:
        raise MapError(src, "", "the array is empty")
    if a.size > MAX_CELLS:
        raise MapError(src, "", f"{a.size} cells exceed {MAX_CELLS}")
    if a.dtype == bool:
        state = np.where(a, OCCUPIED, FREE).astype(np.int8)
    elif np.issubdtype(a.dtype, np.number):
        if not np.all(np.isfinite(a)):
            raise MapError(src, "", "holds NaN or infinite values")
        ok = (a == 0) | (a == 1) | (a < 0)
        if not ok.all():
            r, c = np.argwhere(~ok)[0]
            raise MapError(src, f"[{r}, {c}]", f"value {a[r, c]!r}: expected 1 (occupied), 0 "
                           f"(free) or a negative value (unknown)")
        state = np.where(a == 1, OCCUPIED, np.where(a == 0, FREE, UNKNOWN)).astype(np.int8)
    else:
        raise MapError(src, "", f"must hold booleans or numbers, got dtype {a.dtype}")
    return Occupancy(np.ascontiguousarray(state[::-1].T), resolution, tuple(origin), "npy", src)


def read_obstacles(path: Path) -> Obstacles:
    """A ``jaxlns.obstacles/1`` JSON file: ``bounds`` [[lo...], [hi...]] and ``polygons``
    [[[x, y], ...], ...] (2-D) or ``boxes`` [[[lo...], [hi...]], ...] (3-D)."""

    src = str(path)
    try:
        d = read_json(path, "obstacle file")
    except ProblemError as e:
        raise MapError(e.source, e.field, e.what) from None
    return obstacles_from_dict(d, src)


def obstacles_from_dict(d: Any, src: str = "<obstacles>") -> Obstacles:
    """Validate a parsed ``jaxlns.obstacles/1`` document (:func:`read_obstacles`)."""
    if not isinstance(d, dict):
        raise MapError(src, "", "must be a JSON object")
    if d.get("format") != "jaxlns.obstacles/1":
        raise MapError(src, "format", f"must be 'jaxlns.obstacles/1', got {d.get('format')!r}")
    b = d.get("bounds")
    if not isinstance(b, list) or len(b) != 2 or not all(isinstance(v, list) for v in b) \
            or len(b[0]) != len(b[1]) or len(b[0]) not in (2, 3):
        raise MapError(src, "bounds", "must be [[lo...], [hi...]] with 2 or 3 coordinates each")
    bounds = np.array([[_number(src, f"bounds[{i}][{k}]", v) for k, v in enumerate(row)]
                       for i, row in enumerate(b)])
    if np.any(bounds[1] <= bounds[0]):
        raise MapError(src, "bounds", "every upper coordinate must exceed the lower one")
    dim = bounds.shape[1]
    polys = d.get("polygons", [])
    boxes = d.get("boxes", [])
    if not isinstance(polys, list) or not isinstance(boxes, list):
        raise MapError(src, "polygons" if not isinstance(polys, list) else "boxes",
                       "must be a list")
    if dim == 2 and boxes:
        raise MapError(src, "boxes", "a 2-D world takes polygons (boxes are for 3-D worlds)")
    if dim == 3 and polys:
        raise MapError(src, "polygons", "a 3-D world takes boxes (polygons are for 2-D worlds)")
    out_p = []
    for i, p in enumerate(polys):
        f = f"polygons[{i}]"
        if not isinstance(p, list) or len(p) < 3 or not all(
                isinstance(v, list) and len(v) == 2 for v in p):
            raise MapError(src, f, "must be a list of at least 3 [x, y] vertices")
        v = np.array([[_number(src, f"{f}[{j}][{k}]", c) for k, c in enumerate(q)]
                      for j, q in enumerate(p)])
        area = 0.5 * (np.dot(v[:, 0], np.roll(v[:, 1], -1)) - np.dot(v[:, 1],
                                                                     np.roll(v[:, 0], -1)))
        if abs(area) <= 1e-12:
            raise MapError(src, f, "has no area")
        out_p.append(v if area > 0 else v[::-1])  # counter-clockwise
    out_b = []
    for i, bx in enumerate(boxes):
        f = f"boxes[{i}]"
        if not isinstance(bx, list) or len(bx) != 2 or not all(
                isinstance(v, list) and len(v) == 3 for v in bx):
            raise MapError(src, f, "must be [[x, y, z], [x, y, z]] (lower, upper corner)")
        v = np.array([[_number(src, f"{f}[{j}][{k}]", c) for k, c in enumerate(q)]
                      for j, q in enumerate(bx)])
        if np.any(v[1] <= v[0]):
            raise MapError(src, f, "every upper coordinate must exceed the lower one")
        out_b.append(v)
    return Obstacles(bounds, tuple(out_p), tuple(out_b), src)

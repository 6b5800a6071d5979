"""The map file ``jaxlns.map/1`` (SPEC §4.2): a map's safe regions and what figures and the
grid check need, and :func:`import_map`, which decomposes a source's free space into them.

A grid source (ROS, Moving AI, image, ``.npy``) is eroded by the robot's radius and covered by
overlapping boxes (:mod:`jaxlns.maps.boxes`); a 3-D obstacle list is cut into the cells between
its boxes' faces (grown by the radius) and covered the same way; a 2-D polygon list gets
IRIS regions (:mod:`jaxlns.maps.iris`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from jaxlns.io import atomic_write_text
from jaxlns.maps import boxes as _boxes
from jaxlns.maps.formats import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    MapError,
    Obstacles,
    Occupancy,
    obstacles_from_dict,
    read_source,
    to_world,
)
from jaxlns.maps.iris import iris_regions
from jaxlns.problem import MAX_ABS, ProblemError, Region, read_json, regions_from_list

FORMAT = "jaxlns.map/1"
_ROUND = 9  # decimals kept of every world coordinate (0.05 * 7 is 0.35, not 0.35000000000000003)


@dataclasses.dataclass(frozen=True, eq=False)
class Map:
    """A decomposed map. ``regions``: the safe regions (H-polytopes, world frame);
    ``frame``: ``{"origin": [x, y, yaw], "resolution": r}`` (grids) or ``{}``;
    ``robot_radius``: the erosion; ``grid``: the source grid (:class:`Occupancy`) or None;
    ``obstacles``: the source obstacles (:class:`Obstacles`) or None; ``cells``: for a grid,
    each region's cells, int (K, 2, 2) ``[lo, hi)`` in world-axis order; ``stats``: how the
    decomposition went (seconds, free cells, ...)."""

    name: str
    regions: tuple
    frame: dict
    robot_radius: float = 0.0
    grid: Occupancy | None = None
    obstacles: Obstacles | None = None
    cells: np.ndarray | None = None
    stats: dict = dataclasses.field(default_factory=dict)

    @property
    def dim(self) -> int:
        return int(self.regions[0].A.shape[1])

    @property
    def n_regions(self) -> int:
        return len(self.regions)

    def bounds(self) -> np.ndarray:
        """(2, d): the world box holding the map (the grid's extent, or the obstacle list's
        bounds)."""
        if self.obstacles is not None:
            return np.array(self.obstacles.bounds, float)
        g = self.grid
        nx_, ny_ = g.state.shape
        corners = np.array([[0, 0], [nx_, 0], [0, ny_], [nx_, ny_]], float) * g.resolution
        w = to_world(corners, g.origin)
        return np.array([w.min(axis=0), w.max(axis=0)])

    def eroded(self) -> np.ndarray:
        """A grid map's eroded free cells (bool, world-axis order): where a region may lie."""
        if self.grid is None:
            raise ValueError("the map has no grid")
        return _boxes.erode(self.grid.free, self.robot_radius / self.grid.resolution)

    # -- file ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d: dict[str, Any] = {"format": FORMAT, "name": self.name, "dim": self.dim,
                             "regions": [{"A": r.A.tolist(), "b": r.b.tolist()}
                                         for r in self.regions],
                             "frame": self.frame, "robot_radius": self.robot_radius}
        d.update(self.figure_fields())
        if self.cells is not None:
            d["cells"] = self.cells.tolist()
        d["stats"] = self.stats
        return d

    def figure_fields(self) -> dict:
        """What a problem of this map carries for figures and the grid check: ``map`` (a
        grid's rows, frame and radius), ``obstacles`` (2-D polygons) or ``obstacle_boxes``
        (3-D), and ``bounds``."""
        out: dict[str, Any] = {"bounds": self.bounds().tolist()}
        if self.grid is not None:
            out["grid"] = {"kind": self.grid.kind, "rows": self.grid.rows(),
                           "legend": {".": "free", "@": "occupied", "?": "unknown"}}
        if self.obstacles is not None:
            if self.obstacles.polygons:
                out["obstacles"] = [p.tolist() for p in self.obstacles.polygons]
            if self.obstacles.boxes:
                out["obstacle_boxes"] = [b.reshape(-1).tolist() for b in self.obstacles.boxes]
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False) + "\n"


def save_map(m: Map, path: str | Path) -> None:
    """Write ``jaxlns.map/1`` atomically."""

    atomic_write_text(path, m.to_json())


def load_map(path: str | Path) -> Map:
    """Read and validate a ``jaxlns.map/1`` file; bad content raises :class:`MapError`."""

    try:
        d = read_json(path, "map file")
    except ProblemError as e:
        raise MapError(e.source, e.field, e.what) from None
    return map_from_dict(d, str(path))


def map_from_dict(d: Any, source: str = "<map>") -> Map:
    """Validate a parsed ``jaxlns.map/1`` document and build the :class:`Map`."""
    if not isinstance(d, dict):
        raise MapError(source, "", "must be a JSON object")
    if d.get("format") != FORMAT:
        raise MapError(source, "format", f"must be {FORMAT!r}, got {d.get('format')!r}")
    regions = _regions(d.get("regions"), source)
    frame = d.get("frame") or {}
    if not isinstance(frame, dict):
        raise MapError(source, "frame", "must be an object")
    radius = d.get("robot_radius", 0.0)
    if isinstance(radius, bool) or not isinstance(radius, (int, float)) \
            or not math.isfinite(radius) or radius < 0:
        raise MapError(source, "robot_radius", f"must be a number >= 0, got {radius!r}")
    grid = obstacles = cells = None
    if "grid" in d:
        grid = _grid_from_dict(d["grid"], frame, source)
    if "obstacles" in d or "obstacle_boxes" in d:
        obs = {"format": "jaxlns.obstacles/1", "bounds": d.get("bounds"),
               "polygons": d.get("obstacles", []),
               "boxes": [[b[:3], b[3:]] for b in d.get("obstacle_boxes", [])]}
        obstacles = obstacles_from_dict(obs, source)
    elif grid is None and "bounds" in d:
        obstacles = obstacles_from_dict({"format": "jaxlns.obstacles/1",
                                         "bounds": d["bounds"]}, source)
    if grid is None and obstacles is None:
        raise MapError(source, "grid", "a map needs its grid or its obstacles and bounds")
    if d.get("cells") is not None:
        cells = np.asarray(d["cells"], int)
        if cells.shape != (len(regions), 2, 2):
            raise MapError(source, "cells", f"must be {len(regions)} [[lo], [hi]] pairs")
    stats = d.get("stats") or {}
    return Map(str(d.get("name") or Path(source).stem), regions, frame, float(radius), grid,
               obstacles, cells, stats if isinstance(stats, dict) else {})


def _regions(raw: Any, source: str) -> tuple:
    """The regions of a map document, validated as a problem's are (SPEC §2)."""
    if not isinstance(raw, list) or not raw:
        raise MapError(source, "regions", "must be a non-empty list")

    try:
        return regions_from_list(raw, source)
    except ProblemError as e:
        raise MapError(e.source, e.field, e.what) from None


def _grid_from_dict(g: Any, frame: dict, source: str) -> Occupancy:
    if not isinstance(g, dict) or not isinstance(g.get("rows"), list) or not g["rows"]:
        raise MapError(source, "grid.rows", "must be a non-empty list of strings")
    rows = g["rows"]
    W = len(rows[0]) if isinstance(rows[0], str) else 0
    if W == 0 or not all(isinstance(r, str) and len(r) == W for r in rows):
        raise MapError(source, "grid.rows", "must be strings of one length")
    table = np.full(256, 9, np.int8)
    table[ord(".")], table[ord("@")], table[ord("?")] = FREE, OCCUPIED, UNKNOWN
    try:
        img = table[np.frombuffer("".join(rows).encode("ascii"), np.uint8)].reshape(len(rows), W)
    except UnicodeEncodeError:
        raise MapError(source, "grid.rows", "must hold only '.', '@' and '?'") from None
    if np.any(img == 9):
        raise MapError(source, "grid.rows", "must hold only '.', '@' and '?'")
    res = frame.get("resolution", 1.0)
    org = frame.get("origin", [0.0, 0.0, 0.0])
    if isinstance(res, bool) or not isinstance(res, (int, float)) or not res > 0:
        raise MapError(source, "frame.resolution", f"must be > 0, got {res!r}")
    if not isinstance(org, list) or len(org) != 3:
        raise MapError(source, "frame.origin", f"must be [x, y, yaw], got {org!r}")
    return Occupancy(np.ascontiguousarray(img[::-1].T), float(res), tuple(map(float, org)),
                     str(g.get("kind", "image")), source)


# ---------------------------------------------------------------------------------------------
# import
# ---------------------------------------------------------------------------------------------
def import_map(source: str | Path | Occupancy | Obstacles, robot_radius: float = 0.0,
               resolution: float | None = None, origin: tuple | None = None,
               name: str | None = None, coverage: float = 0.99, seed: int = 0) -> Map:
    """Read a map source (a path, :func:`jaxlns.maps.formats.read_source`, or an
    :class:`Occupancy` / :class:`Obstacles` in memory) and decompose its free space, eroded by
    ``robot_radius`` (map units), into safe regions. ``coverage``: the share of the free area
    IRIS regions must cover (polygon maps); ``seed``: their sample points'.
    Raises :class:`MapError` when the map has no free cell (after the erosion)."""
    t0 = time.perf_counter()
    if isinstance(source, (str, Path)):
        src = read_source(source, resolution, origin)
        label = name or Path(source).stem
    else:
        src = source
        label = name or "map"
    where = getattr(src, "source", "") or label
    if isinstance(robot_radius, bool) or not isinstance(robot_radius, (int, float)) \
            or not math.isfinite(robot_radius) or robot_radius < 0 or robot_radius > MAX_ABS:
        raise MapError(where, "--robot-radius", f"must be a number >= 0, got {robot_radius!r}")
    t_read = time.perf_counter() - t0
    if isinstance(src, Occupancy):
        m = _grid_map(src, float(robot_radius), label, where)
    elif src.dim == 3:
        m = _box_world_map(src, float(robot_radius), label, where)
    else:
        regions, stats = iris_regions(src, float(robot_radius), where, coverage=coverage,
                                      seed=seed)
        m = Map(label, regions, {}, float(robot_radius), None, src, None, stats)
    stats = dict(m.stats, read_s=round(t_read, 4),
                 seconds=round(time.perf_counter() - t0, 4), regions=m.n_regions)
    return dataclasses.replace(m, stats=stats)


def _rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def box_region(lo, hi, origin=None) -> Region:
    """The box ``lo <= q <= hi`` of a map frame as a world-frame region, rows ``+e_k`` then
    ``-e_k`` of the frame's axes, as :func:`jaxlns.problem.box` writes them; ``origin``: the
    2-D frame's (x, y, yaw) (None: the world's own axes)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = len(lo)
    if origin is None:
        axes, shift = np.eye(d), np.zeros(d)
    else:
        axes = _rotation(origin[2]).T  # rows: the frame's axes in world coordinates
        shift = axes @ np.asarray(origin[:2], float)
    A = np.vstack([axes, -axes])
    b = np.concatenate([hi + shift, -(lo + shift)])
    return Region(np.round(A, 12) + 0.0, np.round(b, _ROUND) + 0.0)


def _grid_map(g: Occupancy, radius: float, name: str, where: str) -> Map:
    t0 = time.perf_counter()
    free = g.free
    if not free.any():
        raise MapError(where, "", "the map has no free cell")
    eroded = _boxes.erode(free, radius / g.resolution)
    t_erode = time.perf_counter() - t0
    if not eroded.any():
        raise MapError(where, "--robot-radius", f"no free cell is left after eroding by the "
                       f"robot radius {radius:g} (cells are {g.resolution:g} wide)")
    t1 = time.perf_counter()
    cells = _boxes.cover(eroded)
    t_cover = time.perf_counter() - t1
    res = g.resolution
    org = g.origin
    regions = tuple(box_region(lo * res, hi * res, org) for lo, hi in cells)
    stats = {"method": "boxes", "free_cells": int(free.sum()), "eroded_cells":
             int(eroded.sum()), "erode_s": round(t_erode, 4), "cover_s": round(t_cover, 4)}
    return Map(name, regions, {"origin": list(org), "resolution": res}, radius, g, None,
               cells, stats)


def _box_world_map(obs: Obstacles, radius: float, name: str, where: str) -> Map:
    """A 3-D world of obstacle boxes: the cells between the faces of the boxes grown by the
    radius (each face moved out by it: a ball of the radius around a point outside the grown
    box misses the box) and of the bounds moved in by it, covered by boxes."""
    t0 = time.perf_counter()
    lo_w, hi_w = obs.inner_bounds(radius, where)
    grown = [np.array([b[0] - radius, b[1] + radius]) for b in obs.boxes]
    edges = []
    for k in range(3):
        cuts = [lo_w[k], hi_w[k]] + [v for b in grown for v in b[:, k]]
        cuts = np.unique(np.clip(cuts, lo_w[k], hi_w[k]))
        edges.append(cuts)
    centres = np.meshgrid(*[(e[1:] + e[:-1]) / 2 for e in edges], indexing="ij")
    pts = np.stack([c.ravel() for c in centres], axis=1)
    blocked = np.zeros(len(pts), bool)
    for b in grown:
        blocked |= np.all((pts > b[0]) & (pts < b[1]), axis=1)
    free = ~blocked.reshape(centres[0].shape)
    if not free.any():
        raise MapError(where, "", "the obstacles leave no free space")
    cells = _boxes.cover(free)
    regions = []
    for lo, hi in cells:
        a = np.array([edges[k][lo[k]] for k in range(3)])
        b = np.array([edges[k][hi[k]] for k in range(3)])
        regions.append(box_region(a, b))
    stats = {"method": "boxes", "cells": int(free.size), "free_cells": int(free.sum()),
             "cover_s": round(time.perf_counter() - t0, 4)}
    return Map(name, tuple(regions), {}, radius, None, obs, None, stats)

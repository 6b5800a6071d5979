"""Independent checks of a plan against a map's grid, not its regions (host side, numpy).

:func:`grid_clearance` samples every straight segment of a plan's polyline and looks each
sample up in the eroded grid: a plan whose every sample lies in a free cell (a closed square:
a point on the border of a free cell counts as in it) keeps the robot's disk clear of every
obstacle. :func:`octile_length` is the grid's shortest 8-connected path (no corner cutting),
the Moving AI ``.scen`` optimum, to compare a plan's path length with.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxlns.maps.formats import to_local, to_world
from jaxlns.maps.mapfile import Map


@dataclasses.dataclass(frozen=True)
class Clearance:
    """``samples`` checked, ``blocked`` of them outside the eroded free cells, ``share``:
    the share of the path's length (by samples) outside, ``first``: the first blocked sample
    (world point) or None."""

    samples: int
    blocked: int
    share: float
    first: np.ndarray | None

    @property
    def clear(self) -> bool:
        return self.blocked == 0


def grid_clearance(m: Map, points: np.ndarray, step: float | None = None,
                   tol: float = 1e-6, eroded: np.ndarray | None = None) -> Clearance:
    """Sample the polyline through ``points`` (T, >= 2) every ``step`` map units (default a
    quarter cell) and count the samples outside the map's eroded free cells (outside the grid
    counts as blocked). A sample within ``tol`` cells of a free cell's border counts as in it.
    ``eroded``: :meth:`Map.eroded`, computed once for many plans."""
    if m.grid is None:
        raise ValueError("the map has no grid")
    g = m.grid
    free = m.eroded() if eroded is None else eroded
    pts = np.asarray(points, float)[:, :2]
    h = g.resolution / 4 if step is None else float(step)
    seg = np.diff(pts, axis=0)
    n = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / h).astype(int))
    samples = [pts[:1]]
    for a, d, k in zip(pts[:-1], seg, n):
        s = (np.arange(1, k + 1) / k)[:, None]
        samples.append(a + s * d)
    q = to_local(np.vstack(samples), g.origin) / g.resolution  # cell units
    nx_, ny_ = free.shape
    ok = np.zeros(len(q), bool)
    for dx in (-tol, tol):
        for dy in (-tol, tol):
            i = np.floor(q[:, 0] + dx).astype(int)
            j = np.floor(q[:, 1] + dy).astype(int)
            inside = (i >= 0) & (i < nx_) & (j >= 0) & (j < ny_)
            hit = np.zeros(len(q), bool)
            hit[inside] = free[i[inside], j[inside]]
            ok |= hit
    bad = ~ok
    first = None
    if bad.any():
        first = to_world(q[int(np.argmax(bad))] * g.resolution, g.origin)
    return Clearance(len(q), int(bad.sum()), float(bad.mean()), first)


def octile_length(free: np.ndarray, start_cell, goal_cell) -> float:
    """Length of the shortest 8-connected path of free cells (cells ``free[ix, iy]``) from
    ``start_cell`` to ``goal_cell``, a diagonal step costing √2 and allowed only where both
    cells beside it are free (Moving AI's rule); inf when none. In cells."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    free = np.asarray(free, bool)
    nx_, ny_ = free.shape
    idx = np.arange(free.size).reshape(free.shape)
    rows, cols, w = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = free[max(0, -dx): nx_ - max(0, dx), max(0, -dy): ny_ - max(0, dy)]
        b = free[max(0, dx): nx_ + min(0, dx) or None, max(0, dy): ny_ + min(0, dy) or None]
        ok = a & b
        if dx and dy:  # both orthogonal neighbours free
            c1 = free[max(0, dx): nx_ + min(0, dx) or None, max(0, -dy): ny_ - max(0, dy)]
            c2 = free[max(0, -dx): nx_ - max(0, dx), max(0, dy): ny_ + min(0, dy) or None]
            ok &= c1 & c2
        ia = idx[max(0, -dx): nx_ - max(0, dx), max(0, -dy): ny_ - max(0, dy)][ok]
        ib = idx[max(0, dx): nx_ + min(0, dx) or None, max(0, dy): ny_ + min(0, dy) or None][ok]
        rows.append(ia)
        cols.append(ib)
        w.append(np.full(len(ia), np.sqrt(2.0) if dx and dy else 1.0))
    G = sp.csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(free.size, free.size))
    s = idx[tuple(start_cell)]
    t = idx[tuple(goal_cell)]
    d = dijkstra(G, directed=False, indices=s)
    return float(d[t])


def path_length(x: np.ndarray, dim: int = 2) -> float:
    """Length of a plan's polyline of positions, ``x`` (T, nx)."""
    p = np.asarray(x, float)[:, :dim]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

"""IRIS regions among obstacle polygons (2-D): large convex safe regions grown from seed points
(Deits & Tedrake, "Computing large convex regions of obstacle-free space through semidefinite
programming", WAFR 2014), seeded until the regions cover a share of the free area.

One region, from a seed point ``d``, alternates two steps until its ellipse grows by less than
:data:`GROWTH_TOL`:

1. **Separating lines.** With the ellipse ``E = {C u + d : |u| <= 1}``, every obstacle is
   mapped by ``y = C⁻¹(x − d)``; nearest first, an obstacle not yet cut off gets the line
   tangent to the ellipse's scaled copy at the obstacle's nearest point (the line through
   that point, normal to it in ``y``), which cuts it off and keeps the ellipse.
2. **The largest ellipse** in the polygon of those lines and the world's bounds,
   ``max log det C  s.t.  |C a_i| + a_i·d <= b_i`` (a convex program, Clarabel through cvxpy,
   compiled once per row count).

Obstacles are triangulated (ear clipping) when not convex and grown by the robot radius (each
convex piece replaced by its vertices pushed out along 16 directions by the radius over
cos(π/16): a polygon holding the piece's disk-grown set, so the margin is never smaller than
the radius). Seeds are the uncovered sample points of the free area farthest from every
obstacle; once the samples are covered, pairs of regions that come within a small distance of
each other without overlapping get a region seeded between them, so that the region graph joins
what the free space joins.
"""

from __future__ import annotations

import math
import time

import numpy as np

from jaxlns.maps.formats import MapError, Obstacles
from jaxlns.problem import Region

#: an ellipse whose area grows by less than this share ends the region's iterations
GROWTH_TOL = 0.02
MAX_ITERATIONS = 8
#: free-area sample points used to measure coverage and to pick seeds
SAMPLES = 4000
MAX_REGIONS = 400
_DIRECTIONS = 16


def _convex(poly: np.ndarray) -> bool:
    v = np.asarray(poly, float)
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross >= -1e-12) or np.all(cross <= 1e-12))


def triangulate(poly: np.ndarray) -> list[np.ndarray]:
    """Ear clipping of a simple polygon given counter-clockwise, (V, 2) -> triangles; a convex
    polygon is returned whole."""
    v = [np.asarray(p, float) for p in poly]
    if _convex(np.array(v)):
        return [np.array(v)]
    out = []
    idx = list(range(len(v)))
    guard = 0
    while len(idx) > 3 and guard < 10 * len(v) ** 2:
        guard += 1
        for k in range(len(idx)):
            a, b, c = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            pa, pb, pc = v[a], v[b], v[c]
            cross = (pb[0] - pa[0]) * (pc[1] - pa[1]) - (pb[1] - pa[1]) * (pc[0] - pa[0])
            if cross <= 1e-12:
                continue  # reflex
            tri = np.array([pa, pb, pc])
            inside = False
            for m in idx:
                if m in (a, b, c):
                    continue
                if _in_triangle(v[m], tri):
                    inside = True
                    break
            if inside:
                continue
            out.append(tri)
            del idx[k]
            break
        else:
            break
    if len(idx) == 3:
        out.append(np.array([v[i] for i in idx]))
    return out


def _in_triangle(p, tri) -> bool:
    d = []
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        d.append((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))
    return all(x >= -1e-12 for x in d)


def grow(piece: np.ndarray, radius: float) -> np.ndarray:
    """A convex polygon holding ``piece`` grown by a disk of ``radius`` (module docstring):
    the convex hull of its vertices pushed along 16 directions, (V', 2)."""
    if radius <= 0:
        return np.asarray(piece, float)
    from scipy.spatial import ConvexHull

    ang = 2 * np.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
    r = radius / math.cos(math.pi / _DIRECTIONS)
    pts = (np.asarray(piece, float)[:, None, :]
           + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)[None]).reshape(-1, 2)
    hull = ConvexHull(pts)
    return pts[hull.vertices]


def _halfplanes(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` of a convex polygon given counter-clockwise: ``A x <= b`` inside."""
    v = np.asarray(poly, float)
    e = np.roll(v, -1, axis=0) - v
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)  # outward for counter-clockwise
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-14
    n = n[keep] / norm[keep, None]
    return n, np.einsum("ij,ij->i", n, v[keep])


def _ccw(poly: np.ndarray) -> np.ndarray:
    v = np.asarray(poly, float)
    area = 0.5 * (np.dot(v[:, 0], np.roll(v[:, 1], -1)) - np.dot(v[:, 1], np.roll(v[:, 0], -1)))
    return v if area > 0 else v[::-1]


def _nearest_on_polygon(V: np.ndarray) -> tuple[np.ndarray, float]:
    """The point of the convex polygon with vertices ``V`` (ccw) nearest the origin, and its
    distance (0 when the origin is inside)."""
    A, b = _halfplanes(V)
    if np.all(b >= -1e-12):  # origin inside (or on the border)
        return np.zeros(2), 0.0
    a = V
    e = np.roll(V, -1, axis=0) - V
    t = np.clip(-np.einsum("ij,ij->i", a, e) / np.maximum(np.einsum("ij,ij->i", e, e), 1e-300),
                0, 1)
    p = a + t[:, None] * e
    dist = np.linalg.norm(p, axis=1)
    k = int(np.argmin(dist))
    return p[k], float(dist[k])


class _Ellipse:
    """The largest-ellipse program, compiled once per row count (cvxpy parameters)."""

    _cache: dict = {}

    @classmethod
    def solve(cls, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        import cvxpy as cp

        m = len(b)
        size = 8
        while size < m:
            size *= 2
        prog = cls._cache.get(size)
        if prog is None:
            C = cp.Variable((2, 2), PSD=True)
            d = cp.Variable(2)
            Ap = cp.Parameter((size, 2))
            bp = cp.Parameter(size)
            cons = [cp.norm(C @ Ap[i]) + Ap[i] @ d <= bp[i] for i in range(size)]
            prog = (cp.Problem(cp.Maximize(cp.log_det(C)), cons), C, d, Ap, bp)
            cls._cache[size] = prog
        pr, C, d, Ap, bp = prog
        Apad = np.zeros((size, 2))
        bpad = np.ones(size)
        Apad[:m], bpad[:m] = A, b
        Ap.value, bp.value = Apad, bpad
        try:
            pr.solve(solver="CLARABEL")
        except Exception:  # noqa: BLE001 - a failed solve keeps the previous ellipse
            return None
        if C.value is None or pr.status not in ("optimal", "optimal_inaccurate"):
            return None
        Cv = (C.value + C.value.T) / 2
        w, U = np.linalg.eigh(Cv)
        return (U * np.maximum(w, 1e-12)) @ U.T, np.asarray(d.value, float)


def iris_region(seed: np.ndarray, obstacles: list[np.ndarray], bounds: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """The IRIS region grown from ``seed`` among the convex ``obstacles`` (each (V, 2), ccw)
    inside ``bounds`` (2, 2): ``(A, b)``, or None when the seed lies in an obstacle."""
    seed = np.asarray(seed, float)
    lo, hi = bounds
    box_A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    box_b = np.array([hi[0], hi[1], -lo[0], -lo[1]])
    scale = float(np.min(hi - lo))
    C = np.eye(2) * 1e-3 * scale
    d = seed.copy()
    A, b = box_A, box_b
    area = None
    for _ in range(MAX_ITERATIONS):
        Ci = np.linalg.inv(C)
        planes_A, planes_b = [], []
        items = []
        for V in obstacles:
            Y = (V - d) @ Ci.T
            y, dist = _nearest_on_polygon(Y)
            if dist <= 1e-12:
                return None if area is None else (A, b)
            items.append((dist, y, V))
        items.sort(key=lambda t: t[0])
        for dist, y, V in items:
            if planes_A:  # cut off already: every vertex beyond some line
                PA, Pb = np.array(planes_A), np.array(planes_b)
                if np.any(np.all(V @ PA.T >= Pb - 1e-12, axis=0)):
                    continue
            n = Ci.T @ (y / dist)  # C symmetric: C^{-T} = C^{-1}
            nn = np.linalg.norm(n)
            a = n / nn
            bb = (dist + n @ d) / nn
            planes_A.append(a)
            planes_b.append(bb)
        A = np.vstack([box_A] + ([np.array(planes_A)] if planes_A else []))
        b = np.concatenate([box_b] + ([np.array(planes_b)] if planes_b else []))
        got = _Ellipse.solve(A, b)
        if got is None:
            break
        C, d = got
        new_area = float(np.linalg.det(C))
        if area is not None and new_area <= area * (1 + GROWTH_TOL):
            area = new_area
            break
        area = new_area
    return _tidy(A, b)


def _tidy(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop redundant rows (those no vertex of the polygon lies on) and round."""
    from jaxlns.graph import region_vertices

    V = region_vertices(Region(A, b))
    if len(V) < 3:
        return A, b
    on = np.any(np.abs(V @ A.T - b) <= 1e-7 * (1 + np.abs(b)), axis=0)
    return np.round(A[on], 12) + 0.0, np.round(b[on], 9) + 0.0


def _inside_any(P: np.ndarray, pieces) -> np.ndarray:
    hit = np.zeros(len(P), bool)
    for A, b in pieces:
        hit |= np.all(P @ A.T <= b + 1e-12, axis=1)
    return hit


def iris_regions(obs: Obstacles, radius: float, where: str, coverage: float = 0.99,
                 seed: int = 0) -> tuple[tuple[Region, ...], dict]:
    """IRIS regions among ``obs``'s polygons grown by ``radius``, covering ``coverage`` of the
    free area's sample points (module docstring): ``(regions, stats)``."""
    t0 = time.perf_counter()
    lo, hi = obs.inner_bounds(radius, where)
    bounds = np.array([lo, hi])
    pieces = []
    for poly in obs.polygons:
        for tri in triangulate(_ccw(poly)):
            pieces.append(_ccw(grow(tri, radius)))
    halfplanes = [_halfplanes(p) for p in pieces]
    rng = np.random.default_rng(seed)
    P = lo + rng.random((SAMPLES, 2)) * (hi - lo)
    P = P[~_inside_any(P, halfplanes)]
    if len(P) == 0:
        raise MapError(where, "", "the obstacles leave no free space")
    clearance = _clearance(P, pieces, bounds)
    covered = np.zeros(len(P), bool)
    regions: list[tuple[np.ndarray, np.ndarray]] = []
    failed = np.zeros(len(P), bool)
    while covered.mean() < coverage and len(regions) < MAX_REGIONS:
        cand = np.flatnonzero(~covered & ~failed)
        if len(cand) == 0:
            break
        k = cand[int(np.argmax(clearance[cand]))]
        got = iris_region(P[k], pieces, bounds)
        if got is None:
            failed[k] = True
            continue
        A, b = got
        inside = np.all(P @ A.T <= b + 1e-9, axis=1)
        if not inside[k]:  # a degenerate region that misses its own seed
            failed[k] = True
            continue
        covered |= inside
        regions.append((A, b))
    regions = _join(regions, pieces, bounds)
    regs = tuple(Region(A, b) for A, b in regions)
    inside = np.zeros(len(P), bool)
    for A, b in regions:
        inside |= np.all(P @ A.T <= b + 1e-9, axis=1)
    stats = {"method": "iris", "samples": int(len(P)), "covered": float(inside.mean()),
             "coverage_target": coverage, "iris_s": round(time.perf_counter() - t0, 4)}
    return regs, stats


def _clearance(P: np.ndarray, pieces, bounds) -> np.ndarray:
    """Distance of each point to the nearest grown obstacle or bound (a seed far from all of
    them grows a large region)."""
    d = np.min(np.c_[P - bounds[0], bounds[1] - P], axis=1)
    for V in pieces:
        e = np.roll(V, -1, axis=0) - V
        for a, ed in zip(V, e):
            t = np.clip(((P - a) @ ed) / max(ed @ ed, 1e-300), 0, 1)
            d = np.minimum(d, np.linalg.norm(P - (a + t[:, None] * ed), axis=1))
    return d


def _join(regions: list, pieces, bounds, gap: float | None = None, rounds: int = 3) -> list:
    """Regions seeded between pairs of regions that come within ``gap`` (default 2% of the
    world's size) of each other without overlapping, where the point between them is free,
    until no such pair joins two parts of the region graph."""
    import networkx as nx

    from jaxlns.graph import region_vertices

    gap = 0.02 * float(np.min(bounds[1] - bounds[0])) if gap is None else gap
    for _ in range(rounds):
        n = len(regions)
        verts = [region_vertices(Region(A, b)) for A, b in regions]
        G = nx.Graph()
        G.add_nodes_from(range(n))
        close = []
        for i in range(n):
            for j in range(i + 1, n):
                dist, mid = _poly_distance(verts[i], verts[j])
                if dist <= 1e-9:
                    G.add_edge(i, j)
                elif dist <= gap:
                    close.append((i, j, mid))
        comp = {v: c for c, part in enumerate(nx.connected_components(G)) for v in part}
        added = False
        for i, j, mid in close:
            if comp[i] == comp[j]:
                continue
            got = iris_region(mid, pieces, bounds)
            if got is None:
                continue
            regions.append(got)
            c = comp[j]
            for v, cv in comp.items():
                if cv == c:
                    comp[v] = comp[i]
            added = True
        if not added:
            break
    return regions


def _poly_distance(U: np.ndarray, V: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance between two convex polygons (vertex lists) and the midpoint of their nearest
    points (0 and a shared point when they meet)."""
    from scipy.optimize import linprog

    # meet: an LP feasibility check on the two hulls' half-planes
    Au, bu = _halfplanes(_ccw(U))
    Av, bv = _halfplanes(_ccw(V))
    res = linprog(np.zeros(2), A_ub=np.vstack([Au, Av]), b_ub=np.r_[bu, bv],
                  bounds=[(None, None)] * 2, method="highs")
    if res.status == 0:
        return 0.0, np.asarray(res.x)
    best = (np.inf, None)
    for P, Q in ((U, V), (V, U)):
        e = np.roll(Q, -1, axis=0) - Q
        for p in P:
            t = np.clip(((p - Q) * e).sum(1) / np.maximum((e * e).sum(1), 1e-300), 0, 1)
            q = Q + t[:, None] * e
            dd = np.linalg.norm(q - p, axis=1)
            k = int(np.argmin(dd))
            if dd[k] < best[0]:
                best = (float(dd[k]), (p + q[k]) / 2)
    return best

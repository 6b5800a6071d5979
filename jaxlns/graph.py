"""The region graph of SPEC §1 and start→goal paths through it (host side, networkx).

Nodes are the safe regions ``R_i = {p : A_i p <= b_i}``; an edge joins ``i`` and ``j`` when
``R_i ∩ R_j`` is non-empty (touching counts), decided by the LP

.. math::  s^* = \\min_{p, s} s \\quad \\text{s.t.}\\quad \\hat A_i p - \\hat b_i \\le s,\\
    \\hat A_j p - \\hat b_j \\le s,

with rows normalised to unit length, so ``s^*`` is minus the radius of the largest ball in the
intersection; the regions overlap when ``s^* <= OVERLAP_TOL``. Pairs whose bounding boxes are
further apart than the tolerance are disjoint without an LP.

A region path ``[r_0, …, r_k]`` becomes an assignment (SPEC §1) by choosing ``k`` switch
positions: entries ``[sw_{j-1}, sw_j)`` of the assignment hold ``r_j``; in segment mode the
waypoint ``sw_j`` is then shared by ``r_j`` and ``r_{j+1}`` and must lie in their overlap.

One module beyond 500 lines: the region graph and the region geometry it is built from (overlap
LPs, closed forms for boxes, vertices, centres, sampled points) are used together by every layer
above, and each half would import the other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import weakref

import networkx as nx
import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from jaxlns.problem import INSIDE_TOL, Problem, Region

#: two regions overlap when the minimal normalised violation of both is at most this
OVERLAP_TOL = 1e-9
_CACHE_SIZE = 64
_SOURCE, _SINK = "source", "sink"


# ---------------------------------------------------------------------------------------------
# geometry of one region
# ---------------------------------------------------------------------------------------------
def region_vertices(region: Region, tol: float = 1e-9) -> np.ndarray:
    """Vertices of a bounded H-polytope ``{p in R^d : A p <= b}``, (V, d): in 2-D
    counter-clockwise (:func:`_polygon_vertices`), in 3-D in lexicographic order
    (:func:`_polytope_vertices`)."""
    A = np.asarray(region.A, float)
    b = np.asarray(region.b, float)
    if A.shape[1] == 2:
        return _polygon_vertices(A, b, tol)
    return _polytope_vertices(A, b)


def _polygon_vertices(A: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    """Vertices of a bounded 2-D H-polytope, counter-clockwise, (V, 2).

    Every pair of facet lines is intersected and the points satisfying all rows (within
    ``tol``, scaled) are kept; fine for the handful of facets a region has."""
    norms = np.linalg.norm(A, axis=1)
    keep = norms > 0
    A, b, norms = A[keep], b[keep], norms[keep]
    An, bn = A / norms[:, None], b / norms
    scale = 1.0 + float(np.max(np.abs(bn), initial=0.0))
    pts = []
    for i, j in itertools.combinations(range(len(bn)), 2):
        M = An[[i, j]]
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        if abs(det) < 1e-12:
            continue
        p = np.linalg.solve(M, bn[[i, j]])
        if np.all(An @ p - bn <= tol * scale):
            pts.append(p)
    if not pts:
        return np.zeros((0, 2))
    pts = np.array(pts)
    # dedupe (several lines through one vertex)
    uniq: list[np.ndarray] = []
    for p in pts:
        if all(np.max(np.abs(p - q)) > 1e-9 * scale for q in uniq):
            uniq.append(p)
    pts = np.array(uniq)
    c = pts.mean(axis=0)
    order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]), kind="stable")
    return pts[order]


def _polytope_vertices(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vertices of a bounded H-polytope of any dimension, (V, d), in lexicographic order: the
    dual convex hull of :class:`scipy.spatial.HalfspaceIntersection` (Qhull) from the Chebyshev
    centre, an interior point. Vertices closer than 1e-9 (scaled) are merged (Qhull reports a
    vertex once per facet triple through it). Empty for a set without interior."""

    d = A.shape[1]
    keep = np.linalg.norm(A, axis=1) > 0
    A, b = A[keep], b[keep]
    centre, radius = chebyshev_centre(A, b)
    if radius <= 0:
        return np.zeros((0, d))
    try:
        hs = HalfspaceIntersection(np.c_[A, -b], centre)
    except (QhullError, ValueError):
        return np.zeros((0, d))
    pts = hs.intersections
    scale = 1.0 + float(np.max(np.abs(pts), initial=0.0))
    uniq: list[np.ndarray] = []
    for p in pts:
        if all(np.max(np.abs(p - q)) > 1e-9 * scale for q in uniq):
            uniq.append(p)
    pts = np.array(uniq)
    key = np.round(pts / scale, 9)  # the order is not swayed by rounding noise
    return pts[np.lexsort(key.T[::-1])]


def region_measure(vertices: np.ndarray) -> float:
    """Area (2-D, :func:`polygon_area`) or volume (3-D, the convex hull's) of a region given by
    its vertices (:func:`region_vertices`), (V, d) -> float."""
    v = np.asarray(vertices, float)
    if v.ndim != 2 or v.shape[1] == 2:
        return polygon_area(v)
    if len(v) <= v.shape[1]:
        return 0.0

    try:
        return float(ConvexHull(v).volume)
    except QhullError:  # flat: no volume
        return 0.0


def polygon_area(vertices: np.ndarray) -> float:
    """Shoelace area of a simple polygon given by its vertices in order, (V, 2) -> float."""
    v = np.asarray(vertices, float)
    if len(v) < 3:
        return 0.0
    x, y = v[:, 0], v[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def chebyshev_centre(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of the largest ball in ``{p : A p <= b}`` (one HiGHS LP).

    A negative radius means the set is empty: then the centre minimises the largest
    normalised violation. ``A``: (m, d), ``b``: (m,) -> ((d,), float)."""
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    d = A.shape[1]
    norms = np.linalg.norm(A, axis=1)
    keep = norms > 0
    A, b, norms = A[keep] / norms[keep, None], b[keep] / norms[keep], norms[keep]
    # min s  s.t.  A p - b <= s   (s = -radius)
    res = linprog(
        c=[0.0] * d + [1.0],
        A_ub=np.c_[A, -np.ones(len(b))],
        b_ub=b,
        bounds=[(None, None)] * d + [(-1e6, None)],
        method="highs",
    )
    if res.status != 0:  # pragma: no cover - bounded regions always solve
        raise RuntimeError(f"Chebyshev LP failed: {res.message}")
    return np.array(res.x[:d]), float(-res.x[d])


@dataclasses.dataclass(frozen=True)
class RegionGeometry:
    """What the region graph, the route search and the map features read of the regions."""

    overlap: np.ndarray  # (N, N) bool
    centres: np.ndarray  # (N, d) Chebyshev centres
    radii: np.ndarray  # (N,)
    areas: np.ndarray  # (N,) areas (2-D) or volumes (3-D)
    vertices: tuple[np.ndarray, ...]
    pair_centres: dict  # (i, j), i < j, overlapping: Chebyshev centre of the intersection


_cache: dict[str, RegionGeometry] = {}


def regions_key(problem: Problem) -> str:
    """What the geometry depends on: the regions alone (queries of one map, new x0/xf each,
    share it)."""
    h = hashlib.sha256()
    for r in problem.regions:
        h.update(np.ascontiguousarray(r.A, float).tobytes())
        h.update(np.ascontiguousarray(r.b, float).tobytes())
        h.update(repr(r.A.shape).encode())
    return h.hexdigest()


#: from this many regions on, boxes get their centres in closed form (the box's centre, the
#: centre of each overlap) instead of one LP each; below it the LPs' Chebyshev centres, which
#: the generated families' plans were measured with, are kept
CLOSED_FORM_REGIONS = 64


def box_frame(regions) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(axes, lo, hi)`` when every region is a box in one common frame, rows laid out as
    :func:`jaxlns.problem.box` writes them (the first ``d`` rows orthonormal after scaling,
    the last ``d`` their negatives): ``axes`` (d, d), rows the frame's directions in world
    coordinates; ``lo``, ``hi`` (N, d), each box ``lo <= axes @ p <= hi``. None otherwise."""
    if not regions:
        return None
    d = regions[0].A.shape[1]
    A0 = np.asarray(regions[0].A, float)
    if A0.shape != (2 * d, d):
        return None
    n0 = np.linalg.norm(A0, axis=1)
    if np.any(n0 <= 0):
        return None
    axes = A0[:d] / n0[:d, None]
    if not np.allclose(axes @ axes.T, np.eye(d), atol=1e-12, rtol=0):
        return None
    lo = np.empty((len(regions), d))
    hi = np.empty((len(regions), d))
    for i, r in enumerate(regions):
        A = np.asarray(r.A, float)
        if A.shape != (2 * d, d):
            return None
        n = np.linalg.norm(A, axis=1)
        if np.any(n <= 0):
            return None
        N = A / n[:, None]
        if not (np.allclose(N[:d], axes, atol=1e-12, rtol=0)
                and np.allclose(N[d:], -axes, atol=1e-12, rtol=0)):
            return None
        c = np.asarray(r.b, float) / n
        hi[i], lo[i] = c[:d], -c[d:]
    return axes, lo, hi


def _box_corners(lo: np.ndarray, hi: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Corners of the box ``lo <= axes @ p <= hi`` in world coordinates: 2-D counter-clockwise
    (as :func:`_polygon_vertices`), 3-D in lexicographic order of the world coordinates."""
    d = len(lo)
    if d == 2:
        local = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        pts = local @ axes  # axes orthonormal: p = axes.T q
        if np.linalg.det(axes) < 0:
            pts = pts[::-1]
        c = pts.mean(axis=0)
        order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]), kind="stable")
        return pts[order]
    local = np.array(list(itertools.product(*zip(lo, hi))), float)
    pts = local @ axes
    scale = 1.0 + float(np.max(np.abs(pts), initial=0.0))
    key = np.round(pts / scale, 9)
    return pts[np.lexsort(key.T[::-1])]


def _box_geometry(problem: Problem, frame) -> RegionGeometry:
    """:func:`region_geometry` of box regions sharing a frame, in closed form: overlaps by
    interval tests (touching counts, as the LP's ``OVERLAP_TOL``), areas as products of the
    sides; the centres are the boxes' and the overlaps' own (from :data:`CLOSED_FORM_REGIONS`
    regions on) or the LPs' Chebyshev centres (fewer)."""
    axes, lo, hi = frame
    n, d = lo.shape
    verts = tuple(_box_corners(lo[i], hi[i], axes) for i in range(n))
    width = hi - lo
    areas = np.prod(width, axis=1)
    # overlap: every axis' intervals meet (2 x the LP's tolerance on the half-width)
    ov = np.ones((n, n), bool)
    for k in range(d):
        ov &= (np.minimum(hi[:, None, k], hi[None, :, k])
               - np.maximum(lo[:, None, k], lo[None, :, k])) >= -2 * OVERLAP_TOL
    np.fill_diagonal(ov, True)
    pair_centres = {}
    ii, jj = np.nonzero(np.triu(ov, k=1))
    if n >= CLOSED_FORM_REGIONS:
        centres = ((lo + hi) / 2) @ axes
        radii = np.min(width, axis=1) / 2
        mid = (np.maximum(lo[ii], lo[jj]) + np.minimum(hi[ii], hi[jj])) / 2 @ axes
        for i, j, c in zip(ii.tolist(), jj.tolist(), mid):
            pair_centres[(i, j)] = c
    else:
        regs = problem.regions
        cr = [chebyshev_centre(r.A, r.b) for r in regs]
        centres = np.array([c for c, _ in cr]).reshape(n, d)
        radii = np.array([r for _, r in cr])
        for i, j in zip(ii.tolist(), jj.tolist()):
            A = np.vstack([regs[i].A, regs[j].A])
            b = np.concatenate([regs[i].b, regs[j].b])
            pair_centres[(i, j)] = chebyshev_centre(A, b)[0]
    return RegionGeometry(ov, centres, radii, areas, verts, pair_centres)


def region_geometry(problem: Problem) -> RegionGeometry:
    """The geometry of ``problem``'s regions (overlaps, centres, radii, areas, vertices, the
    centres of the overlaps), computed once per list of regions: every query of one map
    shares it."""
    key = regions_key(problem)
    g = _cache.get(key)
    if g is not None:
        return g
    frame = box_frame(problem.regions)
    g = _box_geometry(problem, frame) if frame is not None else _polytope_geometry(problem)
    if len(_cache) >= _CACHE_SIZE:
        _cache.pop(next(iter(_cache)))
    _cache[key] = g
    return g


def _polytope_geometry(problem: Problem) -> RegionGeometry:
    """:func:`region_geometry` of general polytopes: vertices, one Chebyshev LP per region, and one
    LP per pair whose bounding boxes meet (the others are apart without one)."""
    regs = problem.regions
    n = len(regs)
    verts = tuple(region_vertices(r) for r in regs)
    cr = [chebyshev_centre(r.A, r.b) for r in regs]
    centres = np.array([c for c, _ in cr]).reshape(n, problem.dim)
    radii = np.array([r for _, r in cr])
    areas = np.array([region_measure(v) for v in verts])
    lo = np.array([v.min(axis=0) if len(v) else c for v, c in zip(verts, centres, strict=True)])
    hi = np.array([v.max(axis=0) if len(v) else c for v, c in zip(verts, centres, strict=True)])
    ov = np.eye(n, dtype=bool)
    pair_centres = {}
    scale = 1.0 + np.abs(hi).max(axis=1)
    slack = 1e-7 * np.maximum(scale[:, None], scale[None, :])
    near = np.ones((n, n), bool)
    for k in range(problem.dim):
        near &= ~((lo[:, None, k] > hi[None, :, k] + slack)
                  | (lo[None, :, k] > hi[:, None, k] + slack))
    ii, jj = np.nonzero(np.triu(near, k=1))
    for i, j in zip(ii.tolist(), jj.tolist()):  # bounding boxes meet: the LP decides
        A = np.vstack([regs[i].A, regs[j].A])
        b = np.concatenate([regs[i].b, regs[j].b])
        c, r = chebyshev_centre(A, b)
        ov[i, j] = ov[j, i] = -r <= OVERLAP_TOL
        if ov[i, j]:
            pair_centres[(i, j)] = c
    return RegionGeometry(ov, centres, radii, areas, verts, pair_centres)


# ---------------------------------------------------------------------------------------------
# the graph
# ---------------------------------------------------------------------------------------------
def overlap_points(problem: Problem) -> dict[tuple[int, int], np.ndarray]:
    """A point of each overlap: ``{(i, j): (d,)}`` for every overlapping pair ``i < j``, the
    Chebyshev centre of the intersection (the intersection box's centre for boxes of one
    frame from :data:`CLOSED_FORM_REGIONS` regions on). A copy."""
    return {k: np.array(v, float) for k, v in region_geometry(problem).pair_centres.items()}


def _lp_box(region: Region) -> tuple[np.ndarray, np.ndarray]:
    """A region's bounding box by ``2 d`` LPs, widened by a relative ``1e-7`` for their
    tolerance (where its vertices could not be enumerated)."""
    d = region.A.shape[1]
    lo, hi = np.empty(d), np.empty(d)
    for k in range(d):
        e = np.zeros(d)
        e[k] = 1.0
        for sign, out in ((1.0, lo), (-1.0, hi)):
            r = linprog(sign * e, A_ub=region.A, b_ub=region.b, bounds=[(None, None)] * d,
                        method="highs")
            out[k] = sign * r.fun if r.status == 0 else -sign * np.inf
    pad = 1e-7 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    return lo - pad, hi + pad


def bounding_boxes(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, (N, d) each: every region's axis-aligned bounding box (each holds its
    region: by LPs where its vertices could not be enumerated)."""
    g = region_geometry(problem)
    lo, hi = [], []
    for reg, v in zip(problem.regions, g.vertices):
        a, b = (v.min(axis=0), v.max(axis=0)) if len(v) else _lp_box(reg)
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


def overlap_boxes(problem: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pairs, lo, hi)``: every overlapping pair of regions ``i < j``, (M, 2) in order, and a
    box holding each overlap, (M, d) each: the meet of the two regions' bounding boxes."""
    I, J = np.nonzero(np.triu(region_geometry(problem).overlap, k=1))
    blo, bhi = bounding_boxes(problem)
    return np.stack([I, J], 1), np.maximum(blo[I], blo[J]), np.minimum(bhi[I], bhi[J])


def overlaps_by_region(pairs: np.ndarray, n: int, keep: np.ndarray | None = None
                       ) -> list[list[int]]:
    """For each of ``n`` regions, the indices into ``pairs`` (:func:`overlap_boxes`) of its
    overlaps; with ``keep`` ((n,) bool), only the overlaps of two kept regions."""
    members: list[list[int]] = [[] for _ in range(n)]
    for k, (i, j) in enumerate(np.asarray(pairs).tolist()):
        if keep is None or (keep[i] and keep[j]):
            members[i].append(k)
            members[j].append(k)
    return members


def overlap_matrix(problem: Problem) -> np.ndarray:
    """``(N, N)`` bool: True where regions ``i`` and ``j`` intersect (touching counts);
    the diagonal is True. Decided by one LP per pair whose bounding boxes meet."""
    return region_geometry(problem).overlap.copy()


def region_graph(problem: Problem) -> nx.Graph:
    """Undirected graph with a node per region (attributes ``centre``: (d,) Chebyshev centre,
    ``radius``, ``area``: the area in 2-D, the volume in 3-D) and an edge where two regions
    overlap; no self loops."""
    g = region_geometry(problem)
    G = nx.Graph()
    for i in range(problem.n_regions):
        G.add_node(i, centre=g.centres[i].copy(), radius=float(g.radii[i]), area=float(g.areas[i]))
    ii, jj = np.nonzero(np.triu(g.overlap, k=1))
    for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
        G.add_edge(i, j, length=float(np.linalg.norm(g.centres[i] - g.centres[j])))
    return G


#: problem -> its regions' facets stacked (facet_stack), once per problem object
_stacks: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def facet_stack(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Every region's facets padded to the most facets of a region: ``A`` (N, m, d) with zero
    rows and ``b`` (N, m) with ``inf`` (``0·p <= inf`` always holds); once per problem."""
    got = _stacks.get(problem)
    if got is None:
        regs = problem.regions
        m = max(len(r.b) for r in regs)
        A = np.zeros((len(regs), m, problem.dim))
        b = np.full((len(regs), m), np.inf)
        for i, r in enumerate(regs):
            A[i, : len(r.b)], b[i, : len(r.b)] = r.A, r.b
        got = _stacks[problem] = (A, b)
    return got


def regions_holding(problem: Problem, p, tol: float = INSIDE_TOL) -> np.ndarray:
    """Indices of the regions holding the point ``p`` (d,) within ``tol``, ascending (what
    :meth:`jaxlns.problem.Region.contains` says of each, at once)."""
    A, b = facet_stack(problem)
    return np.flatnonzero(np.all(A @ np.asarray(p, float) - b <= tol, axis=1))


def _containing(problem: Problem, p: np.ndarray) -> list[int]:
    return [int(i) for i in regions_holding(problem, p)]


def start_regions(problem: Problem) -> list[int]:
    """Indices of the regions holding ``x0[:d]`` (within ``INSIDE_TOL``), ascending."""
    return _containing(problem, problem.x0[: problem.dim])


def goal_regions(problem: Problem) -> list[int]:
    """Indices of the regions holding ``xf[:d]`` (within ``INSIDE_TOL``), ascending."""
    return _containing(problem, problem.xf[: problem.dim])


def augmented_graph(problem: Problem, graph: nx.Graph | None = None) -> nx.Graph:
    """The region graph (``graph``, or the problem's) plus a super-source joined to every
    start region and a super-sink joined to every goal region (a copy)."""
    return _augmented(problem, graph)


def _augmented(problem: Problem, graph: nx.Graph | None) -> nx.Graph:
    """The region graph plus a super-source joined to every start region and a super-sink
    joined to every goal region."""
    G = (region_graph(problem) if graph is None else graph).copy()
    G.add_node(_SOURCE)
    G.add_node(_SINK)
    for i in start_regions(problem):
        G.add_edge(_SOURCE, i)
    for i in goal_regions(problem):
        G.add_edge(i, _SINK)
    return G


def simple_paths(
    problem: Problem, max_paths: int = 1000, graph: nx.Graph | None = None
) -> list[list[int]]:
    """Simple region paths from a start region to a goal region, fewest regions first, at
    most ``max_paths`` of them; ``[[i]]``-style paths of length 1 where one region holds both
    ends. Empty when start and goal are disconnected."""
    G = _augmented(problem, graph)
    out: list[list[int]] = []
    if not nx.has_path(G, _SOURCE, _SINK):
        return out
    for p in nx.shortest_simple_paths(G, _SOURCE, _SINK):
        out.append([int(v) for v in p[1:-1]])
        if len(out) >= max_paths:
            break
    return out


def random_path(
    problem: Problem, rng: np.random.Generator, graph: nx.Graph | None = None,
    augmented: nx.Graph | None = None,
) -> list[int] | None:
    """A random simple start→goal region path: the shortest path under i.i.d. exponential
    edge weights drawn from ``rng``. None when start and goal are disconnected.
    ``augmented``: :func:`augmented_graph` of the problem, built once for many draws (its
    edge weights are overwritten)."""
    G = _augmented(problem, graph) if augmented is None else augmented
    if not nx.has_path(G, _SOURCE, _SINK):
        return None
    edges = sorted(G.edges(), key=lambda e: (str(e[0]), str(e[1])))
    w = rng.exponential(1.0, size=len(edges)) + 1e-3
    for (a, b_), wi in zip(edges, w, strict=True):
        G.edges[a, b_]["w"] = float(wi)
    p = nx.shortest_path(G, _SOURCE, _SINK, weight="w")
    return [int(v) for v in p[1:-1]]


def transition_points(problem: Problem, path: list[int]) -> np.ndarray:
    """The route through ``path``: ``x0[:d]``, a Chebyshev centre of each consecutive
    overlap, ``xf[:d]``; (len(path)+1, d)."""
    regs = problem.regions
    d = problem.dim
    known = region_geometry(problem).pair_centres  # the overlap LPs already found these centres
    pts = [np.asarray(problem.x0[:d], float)]
    for a, b_ in zip(path[:-1], path[1:], strict=True):
        c = known.get((min(a, b_), max(a, b_)))
        if c is None:  # not an overlapping pair: solve its LP here
            A = np.vstack([regs[a].A, regs[b_].A])
            b = np.concatenate([regs[a].b, regs[b_].b])
            c, _ = chebyshev_centre(A, b)
        pts.append(np.array(c, float))
    pts.append(np.asarray(problem.xf[:d], float))
    return np.array(pts)


def path_to_assignment(problem: Problem, path, switch_times=None) -> np.ndarray:
    """Expand a region path into an assignment, int (n_assign,) (T-1 in segment mode, T in
    waypoint mode).

    ``switch_times``: sorted ints, (len(path)-1,), strictly increasing in ``1 … n_assign-1``;
    entry ``j`` is the first assignment position holding ``path[j+1]``. By default they split
    ``n_assign`` in proportion to the length of the route ``x0 → overlap centres → xf``
    (:func:`transition_points`), each region keeping at least one entry."""
    path = [int(r) for r in path]
    n = problem.n_assign
    k = len(path)
    if k == 0:
        raise ValueError("path must hold at least one region")
    if any(r < 0 or r >= problem.n_regions for r in path):
        raise ValueError(f"path holds a region outside 0..{problem.n_regions - 1}")
    if k > n:
        raise ValueError(f"a path of {k} regions does not fit {n} assignment entries")
    if switch_times is None:
        if k == 1:
            sw = np.zeros(0, int)
        else:
            pts = transition_points(problem, path)
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1) + 1e-9
            frac = np.cumsum(seg)[:-1] / seg.sum()
            sw = np.rint(frac * n).astype(int)
            # each region keeps >= 1 entry: clip, then force strict increase both ways
            sw = np.clip(sw, np.arange(1, k), n - k + np.arange(1, k))
            for j in range(1, k - 1):
                sw[j] = max(sw[j], sw[j - 1] + 1)
            for j in range(k - 3, -1, -1):
                sw[j] = min(sw[j], sw[j + 1] - 1)
    else:
        sw = np.asarray(switch_times, int).reshape(-1)
        if sw.shape != (k - 1,):
            raise ValueError(f"switch_times must have {k - 1} entries, got {sw.size}")
        if k > 1 and (sw[0] < 1 or sw[-1] > n - 1 or np.any(np.diff(sw) <= 0)):
            raise ValueError(f"switch_times must increase strictly within 1..{n - 1}")
    out = np.empty(n, int)
    bounds = np.concatenate([[0], sw, [n]])
    for j, r in enumerate(path):
        out[bounds[j] : bounds[j + 1]] = r
    return out


def random_assignments(problem: Problem, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` test assignments, int (n, n_assign), in turn: a short region path with its
    default switch times, one of them with random switch times, a random path
    (:func:`random_path`) with random switch times, and a random jump between 2-4 regions
    (mostly infeasible). For tests and benchmarks of the fixed-assignment solvers."""
    paths = simple_paths(problem, max_paths=20)
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0 and paths:
            out.append(path_to_assignment(problem, paths[i % len(paths)]))
            continue
        if kind == 1 and paths:
            path = paths[rng.integers(len(paths))]
        elif kind == 2:
            path = random_path(problem, rng) or [int(rng.integers(problem.n_regions))]
        else:
            path = list(rng.integers(0, problem.n_regions, rng.integers(2, 5)))
        k = min(len(path), problem.n_assign)
        path = path[:k]
        sw = np.sort(rng.choice(np.arange(1, problem.n_assign), k - 1, replace=False))
        out.append(path_to_assignment(problem, path, sw if k > 1 else None))
    return np.array(out)


def union_box(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box ``(lo, hi)`` of the union of the regions."""
    v = np.vstack([region_vertices(r) for r in problem.regions])
    return v.min(axis=0), v.max(axis=0)


def sample_points(problem: Problem, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` points (n, d) uniform over the union of the regions: uniform in its bounding box,
    kept when inside some region (rejection sampling; a point in an overlap counts once, so
    the density is uniform over the union)."""
    lo, hi = union_box(problem)
    A = [np.asarray(r.A, float) for r in problem.regions]
    b = [np.asarray(r.b, float) for r in problem.regions]
    out: list[np.ndarray] = []
    while len(out) < n:
        pts = rng.uniform(lo, hi, size=(max(64, 2 * (n - len(out))), len(lo)))
        inside = np.zeros(len(pts), bool)
        for Ai, bi in zip(A, b):
            inside |= np.all(pts @ Ai.T - bi <= 0.0, axis=1)
        out += list(pts[inside])
    return np.array(out[:n])

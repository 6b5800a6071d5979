"""Routes by geometry (host side): the shortest region routes by length, the shortest polyline
through a route's regions, and switch times from that polyline.

- :func:`line_graph`: a node per overlap of two regions (at the overlap's centre, or at
  :func:`representative_points`) plus the start and the goal; two overlaps sharing a region
  are joined by an edge as long as the straight line between their points (``via``: that
  region). A path of this graph from start to goal is a region route with a polyline through
  it, so its shortest paths are the region routes of least length: on a map of hundreds of
  regions, what a route search starts from (Fast Path Planning's line graph, Marcucci et al.
  2024).
- :func:`refine`: Fast Path Planning's polygonal phase: a route's shortest polyline, the
  regions it crosses in no length dropped and those that cut its bends inserted, until it is
  no shorter.
- :func:`polyline`: the shortest path from ``x0`` to ``xf`` through a route's regions in turn,
  one point in each consecutive overlap (a small SOCP solved by Clarabel): the route's length.
- :func:`switch_times`: an assignment's switch times from that polyline: each switch where a
  rest-to-rest motion along it with the minimum-energy profile of a double integrator,
  ``s(τ) = 3τ² − 2τ³``, reaches the switch point's share of the length.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from jaxlns import graph as _graph
from jaxlns.problem import Problem


@dataclasses.dataclass(frozen=True)
class LineGraph:
    """The overlap (line) graph of the module's docstring as arrays: node ``n`` is the overlap
    ``pairs[n]`` (i < j) at ``points[n]``; the last two nodes are the start and the goal.
    ``length`` (csr, symmetric) holds the straight distance of each edge (a zero distance is
    stored as ``ZERO``), ``via`` (csr, same pattern) the region both ends lie in, plus one."""

    pairs: np.ndarray  # (n - 2, 2)
    points: np.ndarray  # (n, d)
    length: object  # scipy.sparse.csr_matrix (n, n)
    via: object  # scipy.sparse.csr_matrix (n, n), region + 1

    @property
    def start(self) -> int:
        return len(self.points) - 2

    @property
    def goal(self) -> int:
        return len(self.points) - 1


#: the length stored for an edge between coinciding points (csgraph reads 0 as no edge)
ZERO = 1e-12


#: the points :func:`line_graph` places its overlap nodes at
POINTS = ("centres", "representative")


def _overlap_nodes(problem: Problem) -> tuple[list, np.ndarray, dict[int, list[int]]]:
    """The overlaps as nodes: their keys ``(i, j)`` in order, the overlaps' centres (n, d)
    and each region's nodes."""
    centres = _graph.overlap_points(problem)
    keys = sorted(centres)
    pts = np.array([centres[k] for k in keys]).reshape(len(keys), problem.dim)
    members: dict[int, list[int]] = {}
    for n, (i, j) in enumerate(keys):
        members.setdefault(i, []).append(n)
        members.setdefault(j, []).append(n)
    return keys, pts, members


def _cliques(members: dict[int, list[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, cols, vias)``: every pair of nodes of one region, and that region."""
    rows, cols, vias = [], [], []
    for r, nodes in members.items():
        nodes = np.array(nodes, int)
        a, b = np.triu_indices(len(nodes), k=1)
        rows.append(nodes[a])
        cols.append(nodes[b])
        vias.append(np.full(len(a), r))
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vias)


#: :func:`representative_points`: the most L-BFGS-B iterations, and the smoothing of each
#: distance (a share of the boxes' median side)
POINT_ITERATIONS = 100
POINT_SMOOTHING = 1e-3
_points_cache: dict[str, np.ndarray] = {}


def representative_points(problem: Problem) -> np.ndarray:
    """Fast Path Planning's representative points (Marcucci et al. 2024, section IV): one point
    in each overlap, in the order of :func:`line_graph`'s nodes, placed together to make the
    summed length of the line graph's edges between overlaps least, so that a path of the
    graph measures a route about as its shortest polyline would (the overlaps' centres
    zig-zag where overlaps are wide). For boxes of one frame: each distance smoothed by
    :data:`POINT_SMOOTHING` of the boxes' median side, minimised by L-BFGS-B within the
    overlap boxes from their centres, at most :data:`POINT_ITERATIONS` iterations (FPP solves
    the cone program; on a map whose boxes overlap in cliques of dozens, as turtlebot3's or
    depot's, that takes seconds to minutes, this a second or so). Other regions: the
    overlaps' centres. Once per list of regions (every query of a map shares it), (n, d)."""
    from scipy.optimize import minimize

    key = _graph.regions_key(problem)
    got = _points_cache.get(key)
    if got is not None:
        return got.copy()
    keys, pts, members = _overlap_nodes(problem)
    frame = _graph.box_frame(problem.regions)
    rows, cols, _ = _cliques(members)
    if frame is not None and len(rows):
        axes, lo, hi = frame
        pairs = np.array(keys, int).reshape(-1, 2)
        lo_ov = np.maximum(lo[pairs[:, 0]], lo[pairs[:, 1]])
        hi_ov = np.maximum(np.minimum(hi[pairs[:, 0]], hi[pairs[:, 1]]), lo_ov)
        n, d = pts.shape
        eps = max(POINT_SMOOTHING * float(np.median(hi - lo)), 1e-12)

        def length(z):
            y = z.reshape(n, d)
            diff = y[rows] - y[cols]
            dist = np.sqrt((diff ** 2).sum(axis=1) + eps ** 2)
            g = diff / dist[:, None]
            grad = np.stack([np.bincount(rows, g[:, a], n) - np.bincount(cols, g[:, a], n)
                             for a in range(d)], axis=1)
            return float(dist.sum()), grad.ravel()

        y0 = np.clip(pts @ axes.T, lo_ov, hi_ov)  # the frame's coordinates
        res = minimize(length, y0.ravel(), jac=True, method="L-BFGS-B",
                       bounds=np.c_[lo_ov.ravel(), hi_ov.ravel()],
                       options={"maxiter": POINT_ITERATIONS})
        if np.all(np.isfinite(res.x)) and res.fun <= length(y0.ravel())[0]:
            pts = np.clip(res.x.reshape(n, d), lo_ov, hi_ov) @ axes
    if len(_points_cache) >= 16:
        _points_cache.pop(next(iter(_points_cache)))
    _points_cache[key] = pts
    return pts.copy()


def line_graph(problem: Problem, points: str = "centres") -> LineGraph:
    """The overlap graph of the module's docstring (:class:`LineGraph`): two overlaps are
    joined when they share a region (every pair of overlaps of one region: a clique), the
    start to the overlaps of each region holding it, the goal likewise, and the start to the
    goal when one region holds both. ``points`` (:data:`POINTS`): the overlaps' centres or
    their :func:`representative_points`."""
    if points not in POINTS:
        raise ValueError(f"points must be one of {POINTS}, got {points!r}")
    keys, centres, members = _overlap_nodes(problem)
    d = problem.dim
    pairs = np.array(keys, int).reshape(-1, 2)
    n_ov = len(keys)
    p0 = np.asarray(problem.x0[:d], float)
    pf = np.asarray(problem.xf[:d], float)
    at = representative_points(problem) if points == "representative" else centres
    points = np.vstack([at, p0, pf])
    start, goal = n_ov, n_ov + 1
    for r in _graph.start_regions(problem):
        members.setdefault(r, []).append(start)
    for r in _graph.goal_regions(problem):
        members.setdefault(r, []).append(goal)
    rows, cols, vias = _cliques(members)
    w = np.maximum(np.linalg.norm(points[rows] - points[cols], axis=1), ZERO)
    # one edge per node pair: the shortest (two overlaps share at most one region, but the
    # start and the goal may share several)
    order = np.lexsort((w, cols, rows))
    rows, cols, vias, w = rows[order], cols[order], vias[order], w[order]
    first = np.ones(len(rows), bool)
    first[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1])
    rows, cols, vias, w = rows[first], cols[first], vias[first], w[first]
    n = n_ov + 2
    length = sp.csr_matrix((np.r_[w, w], (np.r_[rows, cols], np.r_[cols, rows])), shape=(n, n))
    via = sp.csr_matrix((np.r_[vias, vias] + 1.0, (np.r_[rows, cols], np.r_[cols, rows])),
                        shape=(n, n))
    return LineGraph(pairs, points, length, via)


def _route_of(L: LineGraph, nodes: list[int]) -> list[int]:
    """The region route of a start→goal node path of the line graph, loops cut out (a region
    entered twice keeps its first visit and continues from its last)."""
    route = [int(L.via[a, b]) - 1 for a, b in zip(nodes[:-1], nodes[1:])]
    return cut_loops(route, [None] * max(len(route) - 1, 0))[0]


def _path(pred: np.ndarray, start: int, goal: int) -> list[int] | None:
    if pred[goal] < 0 and goal != start:
        return None
    nodes = [goal]
    while nodes[-1] != start:
        nodes.append(int(pred[nodes[-1]]))
    return nodes[::-1]


def shortest_routes(problem: Problem, k: int = 1, L: LineGraph | None = None,
                    max_regions: int | None = None, penalty: float = 1.5,
                    rng: np.random.Generator | None = None, spread: float = 0.0,
                    ) -> list[tuple[list[int], float]]:
    """Up to ``k`` distinct region routes, ``[(route, length)]``: the shortest line-graph
    path, then the shortest after the edges through the regions of every route found so far
    are made ``penalty`` times longer (alternative routes, each one Dijkstra search);
    ``length`` is the path's length under the true edge lengths. With ``rng`` and ``spread``
    > 0, every edge length is also scaled by an independent ``exp(spread · N(0, 1))``: random
    routes, shortest-first in expectation. ``max_regions`` drops longer routes. Empty when
    start and goal are not joined."""

    L = line_graph(problem) if L is None else L
    W = L.length.copy()
    if rng is not None and spread > 0:
        W.data = W.data * np.exp(spread * rng.standard_normal(len(W.data)))
        W = (W + W.T) / 2  # symmetric again
        W.data = np.maximum(W.data, ZERO)
    via = L.via.tocsr()
    out: list[tuple[list[int], float]] = []
    seen: set = set()
    for _ in range(3 * k):
        _, pred = dijkstra(W, directed=False, indices=L.start, return_predecessors=True)
        nodes = _path(pred, L.start, L.goal)
        if nodes is None:
            break
        route = _route_of(L, nodes)
        key = tuple(route)
        if key not in seen and (max_regions is None or len(route) <= max_regions):
            seen.add(key)
            true = float(sum(L.length[a, b] for a, b in zip(nodes[:-1], nodes[1:])))
            out.append((route, true))
            if len(out) >= k:
                break
        hit = np.isin(via.data - 1, np.array(route))
        W.data = np.where(hit, W.data * penalty, W.data)
    return out


def polyline(problem: Problem, route) -> tuple[np.ndarray, float]:
    """The shortest polyline ``x0 → q_1 → … → q_k → xf`` with ``q_j`` in the overlap of
    ``route[j-1]`` and ``route[j]`` (each straight piece then lies in one region of the
    route): ``(points (k+2, d), length)``. A second-order cone program (Clarabel); the overlap
    centres when it fails."""
    route = [int(r) for r in route]
    d = problem.dim
    p0 = np.asarray(problem.x0[:d], float)
    pf = np.asarray(problem.xf[:d], float)
    if len(route) == 1:
        pts = np.array([p0, pf])
        return pts, float(np.linalg.norm(pf - p0))
    regs = problem.regions
    q = _shortest(p0, pf, [(regs[a], regs[b]) for a, b in zip(route[:-1], route[1:])])
    pts = _graph.transition_points(problem, route) if q is None else np.vstack([p0, q, pf])
    return pts, float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def _shortest(p0: np.ndarray, pf: np.ndarray, sets) -> np.ndarray | None:
    """The points ``q_1 … q_k`` (k, d) of the shortest polyline ``p0 → q_1 → … → q_k → pf``
    with ``q_j`` in every region of ``sets[j-1]``: a second-order cone program, solved by
    Clarabel; None when it fails."""
    import clarabel

    d, k = len(p0), len(sets)
    # variables: q (k, d) flattened, then t (k+1); minimise sum t
    nq, nt = k * d, k + 1
    n = nq + nt
    c = np.r_[np.zeros(nq), np.ones(nt)]
    rows, cols, vals, rhs = [], [], [], []
    r = 0
    for j, regions in enumerate(sets):  # q_j in each region of its set
        for reg in regions:
            A, b = np.asarray(reg.A, float), np.asarray(reg.b, float)
            for m in range(len(b)):
                for a in range(d):
                    if A[m, a] != 0.0:
                        rows.append(r)
                        cols.append(j * d + a)
                        vals.append(A[m, a])
                rhs.append(b[m])
                r += 1
    n_lin = r
    # SOC (t_j, q_{j+1} - q_j): -t_j + s_0 = 0, -(q_{j+1} - q_j) + s = 0 (A x + s = b form)
    for j in range(k + 1):
        rows.append(r)
        cols.append(nq + j)
        vals.append(-1.0)
        rhs.append(0.0)
        r += 1
        for a in range(d):
            const = 0.0
            if j < k:  # q_{j+1}
                rows.append(r)
                cols.append(j * d + a)
                vals.append(-1.0)
            else:
                const += pf[a]
            if j > 0:  # - q_j
                rows.append(r)
                cols.append((j - 1) * d + a)
                vals.append(1.0)
            else:
                const -= p0[a]
            rhs.append(const)
            r += 1
    A = sp.csc_matrix((vals, (rows, cols)), shape=(r, n))
    cones = [clarabel.NonnegativeConeT(n_lin)] + [clarabel.SecondOrderConeT(d + 1)] * (k + 1)
    s = clarabel.DefaultSettings()
    s.verbose = False
    try:
        sol = clarabel.DefaultSolver(sp.csc_matrix((n, n)), c, A, np.array(rhs), cones,
                                     s).solve()
    except Exception:  # noqa: BLE001 - a failed solve: the caller's fallback
        return None
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    return np.asarray(sol.x)[:nq].reshape(k, d)


#: :func:`refine`'s tolerance: a point closer than this to the next is the same point, a
#: bend or a gain smaller than this (map units) is none
REFINE_TOL = 1e-6


def refine(problem: Problem, route, max_rounds: int = 50) -> tuple[list[int], np.ndarray, float]:
    """Fast Path Planning's polygonal phase (Marcucci et al. 2024, section V), for any convex
    regions: from ``route``'s shortest polyline (:func:`polyline`), repeatedly

    - drop a region its polyline crosses in no length (its entry and exit points coincide:
      that point lies in both neighbours, which then overlap);
    - at each bend ``q_j`` (between ``route[j-1]`` and ``route[j]``), insert the region that
      holds ``q_j`` and shortens the most the local path ``q_{j-1} → x_1 → x_2 → q_{j+1}``
      with ``x_1`` in its overlap with ``route[j-1]`` and ``x_2`` in its overlap with
      ``route[j]`` (a small cone program per candidate; FPP decides the same by the
      multiplier of ``x_1 = x_2``, for boxes);
    - cut the loops (:func:`cut_loops`) and solve the polyline again,

    while the polyline gets shorter. ``(route, points, length)``; the route's regions are
    joined in turn, the polyline stays in them, and its length is at most ``route``'s. A
    route through wide overlaps, found on the overlaps' centres, often bends where a
    neighbouring region would cut the corner: this is what straightens it."""
    route = [int(r) for r in route]
    pts, length = polyline(problem, route)
    regs = problem.regions
    ov = _graph.overlap_matrix(problem)
    tol = REFINE_TOL
    for _ in range(max_rounds):
        new = list(route)
        # regions crossed in no length (not the first or the last), where their neighbours
        # overlap (a gap within the tolerance is no overlap)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        j = 1
        while j < len(new) - 1:
            if seg[j] <= tol and ov[new[j - 1], new[j + 1]]:
                del new[j]
                seg = np.delete(seg, j)
            else:
                j += 1
        if new == route:  # nothing dropped: look for regions to insert at the bends
            inserts = []
            for j in range(1, len(route)):
                a, x, b = pts[j - 1], pts[j], pts[j + 1]
                here = np.linalg.norm(x - a) + np.linalg.norm(b - x)
                if here - np.linalg.norm(b - a) <= tol:  # no bend
                    continue
                r1, r2 = route[j - 1], route[j]
                best, gain = None, tol
                holding = _graph.regions_holding(problem, x, tol)
                for r3 in holding:
                    r3 = int(r3)
                    if r3 in (r1, r2):
                        continue
                    q = _shortest(a, b, [(regs[r1], regs[r3]), (regs[r3], regs[r2])])
                    if q is None:
                        continue
                    got = here - float(np.linalg.norm(np.diff(np.vstack([a, q, b]), axis=0),
                                                      axis=1).sum())
                    if got > gain:
                        best, gain = r3, got
                if best is not None:
                    inserts.append((j, best))
            for j, r3 in reversed(inserts):
                new.insert(j, r3)
            new = cut_loops(new, [None] * max(len(new) - 1, 0))[0]
        if new == route:
            break
        new_pts, new_len = polyline(problem, new)
        if new_len > length + tol:  # a failed solve (the centres' fallback): keep the last
            break
        route, pts, length = new, new_pts, new_len
    return route, pts, length


def min_energy_time(s: np.ndarray) -> np.ndarray:
    """The inverse of ``s(τ) = 3τ² − 2τ³`` on [0, 1] (rest-to-rest minimum energy of a
    double integrator along a line): ``τ = 1/2 − sin(asin(1 − 2s) / 3)``."""
    s = np.clip(np.asarray(s, float), 0.0, 1.0)
    return 0.5 - np.sin(np.arcsin(1.0 - 2.0 * s) / 3.0)


#: the speed profiles of :func:`switch_times`
PROFILES = ("min-energy", "uniform")


def switch_times(problem: Problem, route, points: np.ndarray | None = None,
                 profile: str = "min-energy") -> np.ndarray:
    """Switch times (int, len(route) - 1, strictly increasing in 1..n_assign-1) of ``route``
    along the polyline ``points`` (default :func:`polyline`): switch ``j`` at the waypoint
    where the motion along the polyline reaches the share of its length at the switch point
    ``q_{j+1}``, with the ``profile`` "min-energy" (:func:`min_energy_time`: rest to rest,
    fast in the middle; best in the open) or "uniform" (constant speed: best where every
    turn slows the robot, as in a maze)."""
    route = [int(r) for r in route]
    k = len(route)
    n = problem.n_assign
    if k > n:
        raise ValueError(f"a route of {k} regions does not fit {n} assignment entries")
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    if k == 1:
        return np.zeros(0, int)
    if points is None:
        points, _ = polyline(problem, route)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1) + 1e-12
    frac = np.cumsum(seg)[:-1] / seg.sum()  # at q_1 .. q_{k-1}
    tau = min_energy_time(frac) if profile == "min-energy" else frac
    sw = np.rint(tau * (problem.T - 1)).astype(int)  # the switch waypoint of segment mode
    sw = np.clip(sw, np.arange(1, k), n - k + np.arange(1, k))
    for j in range(1, k - 1):
        sw[j] = max(sw[j], sw[j - 1] + 1)
    for j in range(k - 3, -1, -1):
        sw[j] = min(sw[j], sw[j + 1] - 1)
    return sw


def cut_loops(route: list[int], points: list) -> tuple[list[int], list]:
    """A route that visits a region twice keeps its first visit and goes on from its last;
    ``points[j]`` is the switch point between ``route[j]`` and ``route[j+1]`` (those between
    the two visits are dropped with them)."""
    route, points = list(route), list(points)
    i = 0
    while i < len(route):
        last = len(route) - 1 - route[::-1].index(route[i])
        if last > i:
            route, points = route[:i] + route[last:], points[:i] + points[last:]
        i += 1
    return route, points


def shortcut(route, overlap: np.ndarray) -> list[int]:
    """``route`` with every region whose neighbours in the route overlap each other dropped,
    first to last, until none is left (``overlap``: :func:`jaxlns.graph.overlap_matrix`). The
    line graph's routes pass through regions that only join two overlaps; fewer regions leave
    the switch times more room."""
    out = [int(v) for v in route]
    i = 1
    while i < len(out) - 1:
        if overlap[out[i - 1], out[i + 1]]:
            del out[i]
            i = max(1, i - 1)
        else:
            i += 1
    return out


def timed_routes(problem: Problem, routes) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Each route with the switch times of both :data:`PROFILES` along both its shortest
    polyline (:func:`polyline`) and the polyline through its overlaps' centres
    (:func:`jaxlns.graph.transition_points`): ``[(route, switch_times)]``, duplicates
    removed, routes longer than ``n_assign`` left out."""
    out: list = []
    for route in routes:
        route = [int(r) for r in route]
        if len(route) > problem.n_assign:
            continue
        lines = [polyline(problem, route)[0]] if len(route) > 1 else []
        if len(route) > 1:
            lines.append(_graph.transition_points(problem, route))
        for pts in lines or [None]:
            for prof in PROFILES:
                sw = switch_times(problem, route, pts, prof) if pts is not None \
                    else np.zeros(0, int)
                c = (tuple(route), tuple(int(v) for v in sw))
                if c not in out:
                    out.append(c)
    return out


def route_length(problem: Problem) -> tuple[list[int], float] | None:
    """The shortest route by length and the length of its shortest polyline
    (:func:`polyline`), or None when start and goal are not joined."""
    routes = shortest_routes(problem, 1)
    if not routes:
        return None
    route = routes[0][0]
    return route, polyline(problem, route)[1]


__all__ = ["POINTS", "LineGraph", "cut_loops", "line_graph", "min_energy_time", "polyline",
           "refine", "representative_points", "route_length", "shortcut", "shortest_routes",
           "switch_times", "timed_routes"]


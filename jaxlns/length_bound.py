r"""A sound lower bound from the length of the way: the shortest path through the regions, and
the least energy that covers it.

On a map the route from start to goal is long and winding while the boundary states are close:
the minimum energy of the boundary states (:func:`jaxlns.dynamics.energy_bound`) ignores the
regions and is 1% of the optimum on a maze. This bound keeps what every plan must do: travel
the length of the shortest way through the regions, starting and ending at the boundary speeds.

**The length** (:func:`shortest_length`). In segment mode a plan's waypoints form a polyline
from the start to the goal whose every segment lies in one region, so it passes from region to
region at points of their overlaps. Its length is at least the shortest such path, a shortest
path in the graph of convex sets whose vertices are the overlaps (and the two end points) and
whose edges join two overlaps of one region (Marcucci et al. 2024). Its convex relaxation, an
SOCP over the edges (a flow ``phi_e`` with the perspective of each end point,
``y_e in phi_e O_u``, ``z_e in phi_e O_v``, the points of a vertex' in- and out-edges equal,
length ``||z_e - y_e||``), is a lower bound on every such path: a shortest path need not visit
an overlap twice (the part between two visits can be the straight segment inside it), so its
flows are 0 or 1.

**The energy** (:func:`length_energy`). With the default dynamics (``pdot = v``,
``vdot = -c v + beta u`` on every axis, trapezoid steps), the speeds ``s_t = ||v_t||`` and the
control norms ``a_t = ||u_t||`` of any plan satisfy, by the triangle inequality,

.. math::
    \big|\,|1+ch|\,s_{t+1} - |1-ch|\,s_t\big| \le h|\beta|(a_t + a_{t+1}),\qquad
    \textstyle\sum_t h(s_t + s_{t+1}) \ge \sum_t \|p_{t+1} - p_t\| \ge L,

with ``h = dt/2``, ``s`` at the boundary speeds, ``s <= sqrt(d) v_max`` and
``a <= sqrt(d) u_max``, while ``sum_t u_t' R u_t >= lambda_min(R) sum_t a_t^2``. The least
``lambda_min(R) sum a_t^2`` under these constraints, a QP in ``2T`` numbers, is a lower bound
on the MIQP optimum. It needs the speed bound (without it nothing bounds the speeds of the
Lagrangian's minimiser) and segment safety (in waypoint mode a segment may cut a corner).

**Soundness.** Both programs are solved by Clarabel, and neither bound is its objective: each
is the Lagrangian dual function at Clarabel's multipliers (projected onto the dual cones),
minimised exactly over a box that holds the values of a plan's variables (flows in
``[0, 1]``, points in the world's box scaled by them, lengths up to its diagonal; speeds up to
``sqrt(d) v_max``, control norms non-negative), less a relative ``1e-9`` for the rounding of
that evaluation, as in :mod:`jaxlns.bound`.
"""

from __future__ import annotations

import dataclasses
import time

import clarabel
import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from jaxlns.graph import (
    bounding_boxes,
    facet_stack,
    overlap_boxes,
    overlaps_by_region,
    region_geometry,
    regions_holding,
)
from jaxlns.problem import EVAL_MARGIN, Problem
from jaxlns.route import route_length

#: expected seconds of the length's relaxation per edge of its graph: 0.1-0.3 ms measured on
#: the queries of public maps (178-11,644 edges, 2-core AMD EPYC VM), with a margin; Clarabel
#: is also told to stop in time (its multipliers then still give a sound bound)
LENGTH_S_PER_EDGE = 3e-4
#: edges beyond which the relaxation's time grows faster than their number (Clarabel's
#: factorization: 1.8 ms per edge at 326,000 edges, nav2's depot)
LENGTH_LINEAR_UP_TO = 20_000
#: graphs of more candidate edges (the sum of the squared overlap counts of the regions) are
#: not built: the bound is then the straight distance's
MAX_EDGES = 2_000_000
#: the relative gain over the bound in hand (``floor``) below which the relaxation is not
#: solved: the shortest route's polyline, an upper bound on the length, cannot give more
MIN_GAIN = 1e-2


@dataclasses.dataclass(frozen=True)
class _Conic:
    """``min 1/2 x'diag(p)x + q'x`` s.t. ``A x + s = b``, ``s`` in the cones: ``n_zero`` rows
    of the zero cone, ``n_nonneg`` of the orthant, then second-order cones of ``soc`` rows
    each; ``lo <= x <= hi`` holds at every point the bound speaks of (not a constraint)."""

    p: np.ndarray
    q: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    n_zero: int
    n_nonneg: int
    n_soc: int
    soc: int
    lo: np.ndarray
    hi: np.ndarray

    def cones(self) -> list:
        c = [clarabel.ZeroConeT(self.n_zero), clarabel.NonnegativeConeT(self.n_nonneg)]
        return c + [clarabel.SecondOrderConeT(self.soc)] * self.n_soc


def _dual_cone(prog: _Conic, z: np.ndarray) -> np.ndarray:
    """``z`` projected onto the dual cone (zero cone: free; orthant and second-order cones:
    self-dual)."""
    z = np.array(z, float)
    a = prog.n_zero
    b = a + prog.n_nonneg
    z[a:b] = np.maximum(z[a:b], 0.0)
    if prog.n_soc:
        w = z[b:].reshape(prog.n_soc, prog.soc)
        t, v = w[:, 0], w[:, 1:]
        nv = np.linalg.norm(v, axis=1)
        inside = nv <= t
        zero = nv <= -t
        scale = np.where(nv > 0, (t + nv) / (2.0 * np.where(nv > 0, nv, 1.0)), 0.0)
        out = np.empty_like(w)
        out[:, 0] = np.where(inside, t, np.where(zero, 0.0, (t + nv) / 2.0))
        out[:, 1:] = np.where(inside[:, None], v, np.where(zero[:, None], 0.0,
                                                           scale[:, None] * v))
        z[b:] = out.ravel()
    return z


def _dual_value(prog: _Conic, z: np.ndarray) -> float:
    """The Lagrangian dual function at ``z`` (projected onto the dual cone), minimised exactly
    over the box ``lo <= x <= hi``: ``min 1/2 p x^2 + c x`` per coordinate, ``c = q + A'z``."""
    z = _dual_cone(prog, z)
    c = prog.q + prog.A.T @ z
    p, lo, hi = prog.p, prog.lo, prog.hi
    with np.errstate(invalid="ignore"):
        quad = p > 0
        x = np.where(quad, np.clip(-c / np.where(quad, p, 1.0), lo, hi),
                     np.where(c > 0, lo, np.where(c < 0, hi, 0.0)))
        terms = 0.5 * p * x * x + c * x
    terms = np.where((c == 0) & ~quad, 0.0, terms)
    if not np.all(np.isfinite(terms)):
        return -np.inf
    const = -float(prog.b @ z)
    value = const + float(terms.sum())
    scale = abs(const) + float(np.abs(terms).sum())
    return value - EVAL_MARGIN * (scale + 1.0)


def _solve(prog: _Conic, time_limit: float | None) -> float:
    s = clarabel.DefaultSettings()
    s.verbose = False
    if time_limit is not None:
        s.time_limit = max(float(time_limit), 1e-3)
    # Clarabel's "auto" takes faer on graphs this large: 2-8x slower than qdldl on the
    # public maps' queries (2.5 s against 21 s on one of random-32-32-10's, 11,000 edges)
    s.direct_solve_method = "qdldl"
    P = sp.diags(prog.p).tocsc()
    try:
        sol = clarabel.DefaultSolver(P, prog.q, prog.A, prog.b, prog.cones(), s).solve()
    except Exception:  # noqa: BLE001 - a failed solve gives no bound, never an error
        return -np.inf
    if str(sol.status) not in ("Solved", "AlmostSolved", "MaxTime", "MaxIterations",
                               "InsufficientProgress", "AlmostInsufficientProgress"):
        return -np.inf
    return _dual_value(prog, np.asarray(sol.z, float))


def _overlap_nodes(problem: Problem):
    """The overlaps: their region pairs ``(M, 2)``, facets ``F`` (M, m, d) and ``f`` (M, m)
    (``F p <= f``, both regions' facets; zero rows pad), and bounding boxes ``lo, hi``
    (M, d) (each holds its overlap)."""
    pairs, lo, hi = overlap_boxes(problem)
    I, J = pairs[:, 0], pairs[:, 1]
    A, b = facet_stack(problem)
    b = np.where(np.isfinite(b), b, 0.0)  # padding rows: 0 p <= 0
    return pairs, np.concatenate([A[I], A[J]], axis=1), np.concatenate([b[I], b[J]], axis=1), \
        lo, hi


def _live_facets(F: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(M, m)`` bool: the facets each node keeps, none of the padding and, of facets with
    the same normal (two boxes' faces on one axis), the tightest only."""
    same = np.all(F[:, :, None, :] == F[:, None, :, :], axis=-1)  # (M, m, m)
    m = F.shape[1]
    first = np.arange(m)[:, None] < np.arange(m)[None, :]  # j earlier than i: [j, i]
    tighter = (f[:, :, None] < f[:, None, :]) | ((f[:, :, None] == f[:, None, :]) & first)
    beaten = np.any(same & tighter, axis=1)  # some j with the same normal beats row i
    return ~beaten & np.any(F != 0, axis=-1)


def _box_distance(alo, ahi, blo, bhi) -> np.ndarray:
    gap = np.maximum(0.0, np.maximum(blo - ahi, alo - bhi))
    return np.sqrt((gap * gap).sum(axis=-1))


def _through(problem: Problem, pairs: np.ndarray, starts, goals) -> np.ndarray:
    """``(N,)`` bool: the regions on some simple path of the region graph from a start region
    to a goal region, the blocks (biconnected components) on the block-cut tree's path between
    the two. A shortest polyline need not visit a region twice (the part between its first
    arrival in a region and its last departure can be a straight segment inside it), so its
    regions form such a path."""
    N = problem.n_regions
    S, G = N, N + 1
    g = nx.Graph()
    g.add_nodes_from(range(N + 2))
    g.add_edges_from(map(tuple, pairs.tolist()))
    g.add_edges_from((S, int(r)) for r in starts)
    g.add_edges_from((G, int(r)) for r in goals)
    blocks = [frozenset(b) for b in nx.biconnected_components(g)]
    cuts = set(nx.articulation_points(g))
    tree = nx.Graph()
    home = {}
    for k, b in enumerate(blocks):
        for v in b:
            if v in cuts:
                tree.add_edge(("b", k), ("c", v))
            else:
                home[v] = ("b", k)
    end = [("c", v) if v in cuts else home.get(v) for v in (S, G)]
    keep = np.zeros(N, bool)
    if end[0] is None or end[1] is None:
        return keep
    if end[0] == end[1]:
        path = [end[0]]
    elif nx.has_path(tree, *end):
        path = nx.shortest_path(tree, *end)
    else:
        return keep
    for kind, k in path:
        members = blocks[k] if kind == "b" else {k}
        keep[[v for v in members if v < N]] = True
    return keep


def _edges(problem: Problem, pairs, lo, hi, p0, pf, starts, goals, upper: float = np.inf):
    """``(uv, lower)``: the directed edges ``(u, v)`` of the graph of convex sets (overlap
    nodes ``0..M-1``, the start ``M``, the goal ``M + 1``) that a shortest path may use, those
    within the regions of :func:`_through` whose lower bound through them (Dijkstra over the
    distances of the nodes' boxes) is within the length of a known path (``upper``, or the
    polyline through the overlaps' centres), and ``lower``, that Dijkstra's length from the
    start to the goal: at most the length of every polyline the regions allow. ``starts``,
    ``goals``: the regions holding ``p0`` and ``pf`` (int arrays). None when the graph would
    exceed ``MAX_EDGES``."""
    keep = _through(problem, pairs, starts, goals)
    starts, goals = starts[keep[starts]], goals[keep[goals]]
    M = len(pairs)
    s_node, g_node = M, M + 1
    members = overlaps_by_region(pairs, problem.n_regions, keep)
    for r in starts:
        members[r].append(s_node)
    for r in goals:
        members[r].append(g_node)
    if sum(len(m) ** 2 for m in members) > MAX_EDGES:
        return None
    us, vs = [], []
    for m in members:
        if len(m) > 1:
            a, b = np.meshgrid(m, m, indexing="ij")
            us.append(a.ravel())
            vs.append(b.ravel())
    if not us:
        return None
    uv = np.unique(np.stack([np.concatenate(us), np.concatenate(vs)], 1), axis=0)
    uv = uv[(uv[:, 0] != uv[:, 1]) & (uv[:, 0] != g_node) & (uv[:, 1] != s_node)]
    nlo, nhi = np.vstack([lo, p0, pf]), np.vstack([hi, p0, pf])
    w = _box_distance(nlo[uv[:, 0]], nhi[uv[:, 0]], nlo[uv[:, 1]], nhi[uv[:, 1]])
    ds, dg = dijkstra(sp.csr_matrix((w + 1e-300, (uv[:, 0], uv[:, 1])), shape=(M + 2,) * 2),
                      directed=False, indices=[s_node, g_node])
    # a known path: the polyline through the overlaps' centres (each hop inside the region
    # the two share), the shortest by Dijkstra; a margin for the centres' tolerance
    centres = region_geometry(problem).pair_centres
    c = np.vstack([[centres[(int(i), int(j))] for i, j in pairs] or np.zeros((0, len(p0))),
                   p0, pf])
    up = np.linalg.norm(c[uv[:, 0]] - c[uv[:, 1]], axis=1)
    U = dijkstra(sp.csr_matrix((up + 1e-300, (uv[:, 0], uv[:, 1])), shape=(M + 2,) * 2),
                 indices=[s_node])[0, g_node]
    U = min(U, upper)
    keep = ds[uv[:, 0]] + w + dg[uv[:, 1]] <= U * (1 + 1e-6) + 1e-6
    return uv[keep], float(ds[g_node])


@dataclasses.dataclass(frozen=True)
class _Way:
    """The graph of convex sets of a problem: its overlap nodes (``pairs``, facets ``F``,
    ``f``) and the edges a shortest path may use (``uv``), with Dijkstra's lower bound on the
    length (``lower``)."""

    pairs: np.ndarray
    F: np.ndarray
    f: np.ndarray
    uv: np.ndarray
    lower: float


def _way(problem: Problem, upper: float = np.inf, ends=None) -> _Way | None:
    """The graph of :func:`_edges`, or None when no region holds the start or the goal, or
    there is no graph. ``ends``: the regions holding the start and the goal, when known."""
    d = problem.dim
    p0, pf = np.asarray(problem.x0[:d], float), np.asarray(problem.xf[:d], float)
    starts, goals = ends or (regions_holding(problem, p0), regions_holding(problem, pf))
    if len(starts) == 0 or len(goals) == 0:
        return None
    pairs, F, f, lo, hi = _overlap_nodes(problem)
    found = _edges(problem, pairs, lo, hi, p0, pf, starts, goals, upper)
    if found is None or len(found[0]) == 0:
        return None
    return _Way(pairs, F, f, *found)


def _seconds(edges: int) -> float:
    """The relaxation's expected time on a graph of ``edges`` edges."""
    return LENGTH_S_PER_EDGE * edges * max(1.0, edges / LENGTH_LINEAR_UP_TO) ** 0.7


def _length_program(problem: Problem, way: _Way | None = None) -> _Conic | None:
    """The shortest-path relaxation of :func:`shortest_length` on the graph ``way`` (by
    default :func:`_way`'s) as a conic program, or None when there is no graph."""
    way = _way(problem) if way is None else way
    if way is None:
        return None
    d = problem.dim
    p0, pf = np.asarray(problem.x0[:d], float), np.asarray(problem.xf[:d], float)
    pairs, F, f, uv = way.pairs, way.F, way.f, way.uv
    M = len(pairs)
    s_node, g_node = M, M + 1
    eu, ev = uv[:, 0], uv[:, 1]
    E = len(eu)
    n = E * (2 + 2 * d)
    iphi = np.arange(E)
    iy = E + np.arange(E * d).reshape(E, d)
    iz = E + E * d + np.arange(E * d).reshape(E, d)
    it = E + 2 * E * d + np.arange(E)
    rows: list = []
    cols: list = []
    vals: list = []
    rhs: list = []
    row = 0

    def put(r, c, v):
        r = np.asarray(r)
        rows.append(r.ravel())
        cols.append(np.broadcast_to(np.asarray(c), r.shape).ravel())
        vals.append(np.broadcast_to(np.asarray(v, float), r.shape).ravel())

    # zero cone: flow conservation (in - out = -1 at the start, +1 at the goal), one row per
    # node an edge uses
    used, at = np.unique(np.concatenate([eu, ev]), return_inverse=True)
    nu_, nv_ = at[:E], at[E:]
    put(row + nv_, iphi, 1.0)
    put(row + nu_, iphi, -1.0)
    b_flow = np.where(used == s_node, -1.0, np.where(used == g_node, 1.0, 0.0))
    rhs.append(b_flow)
    row += len(used)
    # zero cone: the points of an overlap's in-edges and out-edges agree
    inner_v, inner_u = ev < M, eu < M
    put(row + nv_[inner_v, None] * d + np.arange(d), iz[inner_v], 1.0)
    put(row + nu_[inner_u, None] * d + np.arange(d), iy[inner_u], -1.0)
    rhs.append(np.zeros(len(used) * d))
    row += len(used) * d
    # zero cone: the end points, y_e = phi_e p0 out of the start, z_e = phi_e pf into the goal
    for mask, pts, point in ((eu == s_node, iy, p0), (ev == g_node, iz, pf)):
        e = np.nonzero(mask)[0]
        r = row + np.arange(e.size * d).reshape(e.size, d)
        put(r, pts[e], 1.0)
        put(r, iphi[e, None], -np.broadcast_to(point, (e.size, d)))
        rhs.append(np.zeros(e.size * d))
        row += e.size * d
    n_zero = row
    # orthant: phi >= 0 and the perspectives F y_e <= f phi_e, F z_e <= f phi_e
    put(row + np.arange(E), iphi, -1.0)
    rhs.append(np.zeros(E))
    row += E
    live = _live_facets(F, f)
    for ends, pts in ((eu, iy), (ev, iz)):
        e = np.nonzero(ends < M)[0]
        on = live[ends[e]]  # (e, m): the rows each edge's end keeps
        r = np.full(on.shape, -1)
        r[on] = row + np.arange(int(on.sum()))
        ee, kk = np.nonzero(on)
        put(np.repeat(r[ee, kk][:, None], d, axis=1), pts[e[ee]], F[ends[e[ee]], kk])
        put(r[ee, kk], iphi[e[ee]], -f[ends[e[ee]], kk])
        rhs.append(np.zeros(len(ee)))
        row += len(ee)
    n_nonneg = row - n_zero
    # second-order cones: (t_e, z_e - y_e)
    r = row + np.arange(E * (d + 1)).reshape(E, d + 1)
    put(r[:, 0], it, -1.0)
    put(r[:, 1:], iz, -1.0)
    put(r[:, 1:], iy, 1.0)
    rhs.append(np.zeros(E * (d + 1)))
    row += E * (d + 1)
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(row, n))
    q = np.zeros(n)
    q[it] = 1.0
    blo, bhi = bounding_boxes(problem)
    wlo, whi = blo.min(axis=0), bhi.max(axis=0)
    wlo, whi = np.minimum(wlo, np.minimum(p0, pf)), np.maximum(whi, np.maximum(p0, pf))
    lo_x, hi_x = np.zeros(n), np.zeros(n)
    hi_x[iphi] = 1.0
    for idx in (iy, iz):
        lo_x[idx] = np.minimum(wlo, 0.0)
        hi_x[idx] = np.maximum(whi, 0.0)
    hi_x[it] = float(np.linalg.norm(whi - wlo))
    return _Conic(np.zeros(n), q, A, np.concatenate(rhs), n_zero, n_nonneg, E, d + 1, lo_x,
                  hi_x)


def shortest_length(problem: Problem, time_limit: float | None = None,
                    upper: float = np.inf) -> float | None:
    """A sound lower bound on the length of every polyline from the start to the goal whose
    segments each lie in one region: the relaxation above where its expected time fits in
    ``time_limit`` seconds (Clarabel is also told to stop in time), and never below the
    straight distance nor Dijkstra's over the boxes of the overlaps. ``upper``: the length of
    a known such polyline, which prunes the graph. None when no region holds the start or the
    goal."""
    t0 = time.perf_counter()
    d = problem.dim
    straight = float(np.linalg.norm(problem.xf[:d] - problem.x0[:d])) * (1 - EVAL_MARGIN)
    ends = regions_holding(problem, problem.x0[:d]), regions_holding(problem, problem.xf[:d])
    if len(ends[0]) == 0 or len(ends[1]) == 0:
        return None
    way = _way(problem, upper, ends)
    if way is None:  # too large a graph, or none: the straight distance
        return straight
    lower = max(straight, way.lower * (1 - EVAL_MARGIN))
    left = None if time_limit is None else time_limit - (time.perf_counter() - t0)
    if left is not None and _seconds(len(way.uv)) > left:
        return lower
    value = _solve(_length_program(problem, way), left)
    return max(lower, value if np.isfinite(value) else 0.0)


def speed_model(problem: Problem) -> tuple[float, float] | None:
    """``(c, beta)`` when the dynamics are the default double integrator of the problem's
    dimension (``pdot = v``, ``vdot = -c v + beta u`` on every axis), else None."""
    d = problem.dim
    A, B = np.asarray(problem.A, float), np.asarray(problem.B, float)
    if A.shape != (2 * d, 2 * d) or B.shape != (2 * d, d):
        return None
    c = -A[d, d]
    beta = B[d, 0]
    eye = np.eye(d)
    ok = (np.array_equal(A[:d, :d], 0 * eye) and np.array_equal(A[:d, d:], eye)
          and np.array_equal(A[d:, :d], 0 * eye) and np.array_equal(A[d:, d:], -c * eye)
          and np.array_equal(B[:d], np.zeros((d, d))) and np.array_equal(B[d:], beta * eye))
    return (float(c), float(beta)) if ok and beta != 0 else None


def _energy_program(problem: Problem, length: float, c: float, beta: float) -> _Conic:
    """The QP of :func:`length_energy` on ``x = (s_0..s_{T-1}, a_0..a_{T-1})``."""
    T, d = problem.T, problem.dim
    h = 0.5 * problem.dt
    al, be, hb = abs(1 + c * h), abs(1 - c * h), h * abs(beta)
    r = float(np.linalg.eigvalsh(np.asarray(problem.R, float)).min())
    n = 2 * T
    s, a = np.arange(T), T + np.arange(T)
    t = np.arange(T - 1)
    speeds = np.linalg.norm(problem.x0[d:]), np.linalg.norm(problem.xf[d:])
    A_rows = [sp.csr_matrix(([1.0, 1.0], ([0, 1], [s[0], s[-1]])), shape=(2, n))]
    b_rows = [np.array(speeds, float)]
    for sign in (1.0, -1.0):  # +-(al s_{t+1} - be s_t) - hb (a_t + a_{t+1}) <= 0
        m = sp.csr_matrix((np.concatenate([np.full(T - 1, sign * al), np.full(T - 1, -sign * be),
                                           np.full(2 * (T - 1), -hb)]),
                           (np.tile(t, 4), np.concatenate([s[1:], s[:-1], a[:-1], a[1:]]))),
                          shape=(T - 1, n))
        A_rows.append(m)
        b_rows.append(np.zeros(T - 1))
    w = np.zeros(n)  # -h sum_t (s_t + s_{t+1}) <= -L
    np.add.at(w, s[:-1], -h)
    np.add.at(w, s[1:], -h)
    A_rows.append(sp.csr_matrix(w[None, :]))
    b_rows.append(np.array([-length]))
    A_rows.append(-sp.eye(n, format="csr"))  # s, a >= 0
    b_rows.append(np.zeros(n))
    vmax = np.sqrt(d) * problem.v_max
    umax = np.inf if problem.u_max is None else np.sqrt(d) * problem.u_max
    A_rows.append(sp.eye(T, n, format="csr"))
    b_rows.append(np.full(T, vmax))
    if np.isfinite(umax):
        A_rows.append(sp.eye(T, n, k=T, format="csr"))
        b_rows.append(np.full(T, umax))
    A = sp.vstack(A_rows).tocsc()
    b = np.concatenate(b_rows)
    p = np.zeros(n)
    p[a] = 2.0 * r
    lo = np.zeros(n)
    hi = np.concatenate([np.full(T, vmax), np.full(T, umax)])
    return _Conic(p, np.zeros(n), A, b, 2, A.shape[0] - 2, 0, 0, lo, hi)


def length_energy(problem: Problem, length: float, time_limit: float | None = None
                  ) -> float | None:
    """A sound lower bound on ``sum_t u_t' R u_t`` of every plan whose polyline is at least
    ``length`` long (the QP above); None where the model does not apply (other dynamics, no
    speed bound, waypoint safety)."""
    if not applies(problem):
        return None
    value = _solve(_energy_program(problem, length, *speed_model(problem)), time_limit)
    return value if np.isfinite(value) and value > 0 else None


def applies(problem: Problem) -> bool:
    """Whether :func:`length_bound` speaks of ``problem``: the default dynamics, a speed
    bound, segment safety and a positive definite ``R``."""
    return (speed_model(problem) is not None and problem.v_max is not None
            and problem.safety == "segment"
            and bool(np.all(np.linalg.eigvalsh(np.asarray(problem.R, float)) > 0)))


def length_bound(problem: Problem, time_limit: float | None = None,
                 floor: float | None = None) -> float | None:
    """:func:`length_energy` of :func:`shortest_length`: the least energy of a plan that
    covers the shortest way through the regions. None where it does not apply, or where it
    could not exceed ``floor`` (a bound in hand) by ``MIN_GAIN``: the energy of the shortest
    route's polyline (:func:`jaxlns.route.route_length`), a length no shorter than the
    shortest, is not that much above it. ``time_limit``: seconds for the whole."""
    if not applies(problem):
        return None
    t0 = time.perf_counter()

    def left() -> float | None:
        return None if time_limit is None else max(time_limit - (time.perf_counter() - t0),
                                                   1e-3)

    def spent() -> bool:
        return time_limit is not None and time.perf_counter() - t0 >= time_limit

    known = route_length(problem)
    # the route's polyline, Clarabel's points: within its feasibility tolerance (1e-4 where
    # it stops at "AlmostSolved") of the overlaps, so a margin per point
    upper = np.inf if known is None else known[1] * (1 + 1e-3) + 1e-3 * (len(known[0]) + 1)
    if spent():
        return None
    if floor is not None and np.isfinite(upper):
        top = length_energy(problem, known[1])
        if top is None or top <= floor * (1 + MIN_GAIN):
            return None
    if spent():
        return None
    L = shortest_length(problem, left(), upper)
    if L is None:
        return None
    return length_energy(problem, L, left())


__all__ = ["LENGTH_LINEAR_UP_TO", "LENGTH_S_PER_EDGE", "MAX_EDGES", "MIN_GAIN", "applies",
           "length_bound", "length_energy", "shortest_length", "speed_model"]

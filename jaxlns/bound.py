r"""A sound lower bound on the MIQP optimum: the convex relaxation on a time-expanded region graph.

Every assignment is a walk through a *time-expanded graph*: layer ``k`` holds the regions entry
``k`` of the assignment may take (a vertex per region, or, at a node of :mod:`jaxlns.bnb`, per
run of a region route), and an edge joins ``(k, a)`` to ``(k+1, b)`` where entry ``k+1`` may
follow entry ``k`` (segment mode: the same or an overlapping region). The relaxation gives
every vertex a flow ``f >= 0`` (one unit through every layer, conserved along the edges) and
every point the assignment constrains a copy per vertex, ``q_v`` with ``A_v q_v <= b_v f_v``
(the perspective of ``p in R_v``), the point being the sum of its copies:

.. math::
    \min \sum_t u_t^T R u_t \ \text{s.t. dynamics, boundary states, bounds},\quad
    p = \sum_{v \in \text{layer}} q_v,\ A_v q_v \le b_v f_v,\
    \text{flow conservation},\ 0 \le f \le 1.

Where the flows are integral this is the fixed-assignment QP of the walk; otherwise it is the
convex hull of each entry's choices, joined by the flows (the graph-of-convex-sets relaxation
of the time-expanded graph, Marcucci et al. 2024; with region-independent dynamics and cost its
edge copies merge into these vertex copies). It is a QP, assembled as sparse matrices and solved
by Clarabel.

**Soundness.** Clarabel's answer is approximate, so the bound is not its objective: it is the
Lagrangian dual function evaluated exactly at Clarabel's multipliers. Weak duality holds for any
multipliers (inequality ones clipped to ``>= 0``), so the number is a lower bound whatever the
solver's accuracy. The dynamics and the initial state are kept as constraints (they determine
``x`` from ``u``, eliminated by one sparse solve); every other constraint is dualised; the
Lagrangian is minimised in closed form over ``u`` (``R`` is positive definite) and over a box
that holds every feasible value of the flows (``[0, 1]``) and of the copies (the box of their
region, or 0); a relative ``1e-9`` of the terms' magnitude covers the rounding of that
evaluation. A relaxation Clarabel proves infeasible is bounded the same way along its
certificate (the dual ray).

One module beyond 500 lines: the time-expanded graph's construction and its relaxation's solve
are one computation, shared by ``jaxlns bound``, every plan's bound and bnb.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import splu

from jaxlns.dynamics import bound_rows, dynamics_rows, energy_bound
from jaxlns.problem import EVAL_MARGIN, Problem

FORMAT = "jaxlns.bound/1"


@dataclasses.dataclass(frozen=True)
class TimeGraph:
    """A time-expanded graph over the ``K = n_assign`` entries of an assignment.

    ``labels[k]``: int (V_k,), the region of each vertex of layer ``k``.
    ``edges[k]``: int (E_k, 2), pairs ``(a, b)`` joining vertex ``a`` of layer ``k`` to vertex
    ``b`` of layer ``k+1``; ``None`` for a layer pair whose transitions are free (every vertex
    may follow every vertex: waypoint mode), where only ``sum f = 1`` is kept."""

    labels: tuple[np.ndarray, ...]
    edges: tuple[np.ndarray | None, ...]

    @property
    def n_vertices(self) -> int:
        return int(sum(len(v) for v in self.labels))

    @property
    def n_edges(self) -> int:
        return int(sum(0 if e is None else len(e) for e in self.edges))


def _hops(adj: np.ndarray, sources) -> np.ndarray:
    """Fewest hops from any of ``sources`` to each region along ``adj`` (no self loops needed);
    a large number where unreachable."""
    import networkx as nx

    n = len(adj)
    G = nx.from_numpy_array(np.asarray(adj, int) - np.diag(np.diag(np.asarray(adj, int))))
    out = np.full(n, 10**9, np.int64)
    src = [int(s) for s in sources]
    if src:
        for v, d in nx.multi_source_dijkstra_path_length(G, src, weight=None).items():
            out[v] = d
    return out


def allowed_mask(problem: Problem) -> np.ndarray:
    """``(K, N)`` bool: the regions entry ``k`` can take in some assignment that could be
    feasible. Segment mode: a region ``h`` hops from every start region is reachable from entry
    ``h`` on, and must be no further than ``K-1-k`` hops from a goal region (each change of region
    is a hop of the region graph); waypoint mode: the first entry in a start region, the last in a
    goal region, the others anywhere. Start and goal regions use ``INSIDE_TOL``, the graph the
    overlap LPs' tolerance: supersets of the exact ones, so no feasible assignment is lost."""
    from jaxlns.graph import goal_regions, overlap_matrix, start_regions

    K, N = problem.n_assign, problem.n_regions
    starts, goals = start_regions(problem), goal_regions(problem)
    mask = np.zeros((K, N), bool)
    if problem.safety == "segment":
        adj = overlap_matrix(problem)
        ds, dg = _hops(adj, starts), _hops(adj, goals)
        k = np.arange(K)[:, None]
        mask = (ds[None, :] <= k) & (dg[None, :] <= K - 1 - k)
        reach = _steps_needed(problem)
        if reach is not None:  # the speed bound: far regions only late, and only early ones
            ss, sg = reach  # near the goal
            mask &= (ss[None, :] <= k) & (sg[None, :] <= K - 1 - k)
    else:
        mask[:] = True
        mask[0] = False
        mask[0, starts] = True
        last = np.zeros(N, bool)
        last[goals] = True
        mask[-1] &= last
    return mask


def _steps_needed(problem: Problem) -> tuple[np.ndarray, np.ndarray] | None:
    """``(from_start, to_goal)``, int (N,): the fewest time steps in which a plan's waypoints
    can reach region ``i`` from ``x0`` and ``xf`` from it, by the speed bound; None without
    ``v_max`` (or with a state that is not a double integrator's ``(p, v)``).

    With ``|v| <= v_max`` per entry, the trapezoid step ``p_{t+1} - p_t = dt/2 (v_t + v_{t+1})``
    moves a waypoint at most ``dt · v_max`` along each axis (the max-norm). A walk of waypoints
    from ``x0`` into region ``i`` passes through a chain of overlaps of consecutive regions
    (segment mode: the waypoint of each change of region lies in both), so its max-norm length
    is at least the shortest chain of max-norm distances between consecutive overlaps' bounding
    boxes (:func:`jaxlns.route.line_graph`'s nodes; a box bounds any overlap from outside, so the
    distances are never too long). Sound: a region is dropped from an entry only when no plan
    passing the check can put that entry there. The straight max-norm distance from the point to
    each region's bounding box bounds it too (the larger of the two is used): a chain crosses a
    long overlap for nothing, the straight line does not."""
    if problem.v_max is None or problem.nx != 2 * problem.dim \
            or not np.allclose(problem.A[: problem.dim, problem.dim:], np.eye(problem.dim)) \
            or np.any(problem.A[: problem.dim, : problem.dim]):
        return None

    from jaxlns.graph import (
        bounding_boxes,
        goal_regions,
        overlap_boxes,
        overlaps_by_region,
        start_regions,
    )

    d = problem.dim
    N = problem.n_regions
    lo, hi = bounding_boxes(problem)
    pairs, olo, ohi = overlap_boxes(problem)
    n = len(pairs)
    if n == 0:
        return None

    def gap(alo, ahi, blo, bhi):  # max-norm distance between boxes
        return np.max(np.maximum(0.0, np.maximum(alo - bhi, blo - ahi)), axis=-1)

    rows, cols, w = [], [], []
    by_region = overlaps_by_region(pairs, N)
    for nodes in filter(None, by_region):
        a = np.array(nodes)
        ia, ib = np.triu_indices(len(a), k=1)
        rows.append(a[ia])
        cols.append(a[ib])
        w.append(gap(olo[a[ia]], ohi[a[ia]], olo[a[ib]], ohi[a[ib]]))
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    # the check lets a point leave a region by 1e-5 on a row: a gap between two overlaps may
    # shrink by twice that over the smallest row norm, once per change of region, and a plan
    # changes region at most once per step; the speed bound holds within 1e-5 too
    norms = np.concatenate([np.linalg.norm(r.A, axis=1) for r in problem.regions])
    eps = 1e-5 / max(float(norms[norms > 0].min()), 1e-12)
    step = problem.dt * (problem.v_max + 1e-5) * (1 + 1e-9) + 2 * eps + 1e-12

    def steps_from(point, ends) -> np.ndarray:
        """Steps to each region: Dijkstra from a node joined to the overlaps of the regions
        holding ``point`` (at its distance to each)."""
        first = np.full(n, np.inf)
        for r in ends:
            for k in by_region[r]:
                first[k] = min(first[k], float(gap(point, point, olo[k], ohi[k])))
        src = np.flatnonzero(np.isfinite(first))
        G = sp.csr_matrix((np.r_[np.maximum(w, 1e-300), np.maximum(first[src], 1e-300)],
                           (np.r_[rows, np.full(len(src), n)], np.r_[cols, src])),
                          shape=(n + 1, n + 1))
        dist = dijkstra(G, directed=False, indices=n)[:n]
        reach = np.full(N, np.inf)
        for r, ks in enumerate(by_region):  # a region is entered at one of its overlaps
            if ks:
                reach[r] = float(np.min(dist[ks]))
        for r in ends:
            reach[r] = 0.0
        # the chain skips across a long overlap for nothing; the straight max-norm distance
        # to the region's box is a lower bound too, and the larger of two is one
        reach = np.maximum(reach, gap(point[None, :], point[None, :], lo, hi))
        return np.where(np.isfinite(reach), np.floor(reach / step), 1e9)

    ss = steps_from(problem.x0[:d], start_regions(problem)).astype(np.int64)
    sg = steps_from(problem.xf[:d], goal_regions(problem)).astype(np.int64)
    return ss, sg


def region_graph_layers(problem: Problem, mask: np.ndarray | None = None) -> TimeGraph:
    """The time-expanded region graph: a vertex per allowed (entry, region), edges between
    allowed regions that may follow each other (segment mode: equal or overlapping; waypoint
    mode: free). ``mask``: (K, N) bool, default :func:`allowed_mask`; entries whose mask is
    empty make the relaxation infeasible."""
    from jaxlns.graph import overlap_matrix

    if mask is None:
        mask = allowed_mask(problem)
    mask = np.asarray(mask, bool)
    K = problem.n_assign
    labels = tuple(np.flatnonzero(mask[k]) for k in range(K))
    edges: list[np.ndarray | None] = []
    if problem.safety == "segment":
        adj = overlap_matrix(problem)
        for k in range(K - 1):
            a, b = labels[k], labels[k + 1]
            ia, ib = np.nonzero(adj[np.ix_(a, b)])
            edges.append(np.stack([ia, ib], axis=1).astype(np.int64))
    else:
        edges = [None] * (K - 1)
    return TimeGraph(labels, tuple(edges))


@dataclasses.dataclass(frozen=True)
class Relaxation:
    """The relaxation's answer. ``lower_bound``: sound (see the module docstring), ``-inf``
    when nothing could be proved; ``objective``: Clarabel's primal objective (not a bound);
    ``status``: "optimal", "infeasible" (Clarabel's certificate; the bound is then large) or
    "error"; ``x``, ``u``: the relaxed trajectory (None unless optimal); ``flows``: per layer,
    the vertex flows."""

    lower_bound: float
    objective: float
    status: str
    solve_time: float
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    flows: tuple[np.ndarray, ...] | None = None
    solver_status: str = ""


@dataclasses.dataclass
class _Rows:
    """COO triplets of constraint rows and their right-hand sides."""

    r: list
    c: list
    v: list
    rhs: list
    n: int = 0

    @classmethod
    def empty(cls) -> _Rows:
        return cls([], [], [], [])

    def add(self, rows, cols, vals, rhs) -> None:
        """Rows numbered from 0 within this block; ``rhs``: one per new row."""
        rows = np.asarray(rows, np.int64)
        self.r.append(rows + self.n)
        self.c.append(np.asarray(cols, np.int64))
        self.v.append(np.asarray(vals, float))
        rhs = np.asarray(rhs, float)
        self.rhs.append(rhs)
        self.n += len(rhs)

    def matrix(self, n_cols: int) -> tuple[sp.csr_matrix, np.ndarray]:
        if not self.r:
            return sp.csr_matrix((0, n_cols)), np.zeros(0)
        M = sp.csr_matrix(
            (np.concatenate(self.v), (np.concatenate(self.r), np.concatenate(self.c))),
            shape=(self.n, n_cols),
        )
        return M, np.concatenate(self.rhs)


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Column offsets: x (T·nx), u (T·nu), flows f (one per vertex), edge flows y, copies q
    (one d-vector per (point role, vertex))."""

    T: int
    nx: int
    nu: int
    d: int
    f0: int
    y0: int
    q0: int
    n: int


@dataclasses.dataclass(frozen=True)
class Polytopes:
    """The polytopes a time graph's labels index: ``A[i]`` (m_i, d), ``b[i]`` (m_i,), and a box
    ``lo[i] <= p <= hi[i]`` holding each (for the dual evaluation)."""

    A: tuple[np.ndarray, ...]
    b: tuple[np.ndarray, ...]
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def of(cls, problem: Problem) -> Polytopes:
        """The problem's regions."""
        from jaxlns.graph import region_vertices

        v = [region_vertices(r) for r in problem.regions]
        return cls(tuple(np.asarray(r.A, float) for r in problem.regions),
                   tuple(np.asarray(r.b, float) for r in problem.regions),
                   np.array([x.min(0) for x in v]), np.array([x.max(0) for x in v]))


def _build(problem: Problem, g: TimeGraph, polys: Polytopes):
    """The relaxation as Clarabel data, plus what the dual evaluation needs."""
    import clarabel

    T, nx, nu = problem.T, problem.nx, problem.nu
    d = polys.A[0].shape[1]
    K = problem.n_assign
    seg = problem.safety == "segment"
    roles = 2 if seg else 1  # segment: the entry's start and end point; waypoint: its point
    vstart = np.cumsum([0] + [len(v) for v in g.labels])
    estart = np.cumsum([0] + [0 if e is None else len(e) for e in g.edges])
    nV, nE = int(vstart[-1]), int(estart[-1])
    f0 = T * (nx + nu)
    y0 = f0 + nV
    q0 = y0 + nE
    n = q0 + roles * nV * d
    lay = _Layout(T, nx, nu, d, f0, y0, q0, n)
    lab = np.concatenate(g.labels) if nV else np.zeros(0, np.int64)
    ent = np.repeat(np.arange(K), np.diff(vstart))  # entry of each vertex

    def qcol(role: int, vert: np.ndarray, j: int) -> np.ndarray:
        return q0 + (role * nV + vert) * d + j

    # --- equality rows: dynamics and x0 (kept: they define x), then the others (dualised)
    G, gr = dynamics_rows(problem)  # (T-1)·nx dynamics, nx for x0, nx for xf
    G = G.tocsr()
    n_dyn = (T - 1) * nx
    keep = np.r_[np.arange(n_dyn), n_dyn + np.arange(nx)]
    G_keep = sp.hstack([G[keep], sp.csr_matrix((len(keep), n - f0))]).tocsr()
    eq = _Rows.empty()
    xf_rows = G[n_dyn + nx:]
    xf_coo = xf_rows.tocoo()
    eq.add(xf_coo.row, xf_coo.col, xf_coo.data, gr[n_dyn + nx:])
    # point links: p_t[j] = sum over the entry's vertices of the copies
    for role in range(roles):
        for j in range(d):
            # one row per entry: the point of that entry in this role
            t = np.arange(K) + (role if seg else 0)
            rows_p = np.arange(K)
            rr = np.r_[rows_p, ent]
            cc = np.r_[t * nx + j, qcol(role, np.arange(nV), j)]
            vv = np.r_[np.ones(K), -np.ones(nV)]
            eq.add(rr, cc, vv, np.zeros(K))
    # flows: one unit in layer 0; conservation along edges, or sum f = 1 in free layers
    eq.add(np.zeros(len(g.labels[0])), f0 + np.arange(vstart[0], vstart[1]),
           np.ones(len(g.labels[0])), [1.0])
    for k, e in enumerate(g.edges):
        a0, b0 = vstart[k], vstart[k + 1]
        if e is None:
            nb = len(g.labels[k + 1])
            eq.add(np.zeros(nb), f0 + b0 + np.arange(nb), np.ones(nb), [1.0])
            continue
        na, nb = len(g.labels[k]), len(g.labels[k + 1])
        ycols = y0 + estart[k] + np.arange(len(e))
        # out of (k, a): sum y = f_a
        eq.add(np.r_[e[:, 0], np.arange(na)], np.r_[ycols, f0 + a0 + np.arange(na)],
               np.r_[np.ones(len(e)), -np.ones(na)], np.zeros(na))
        # into (k+1, b): sum y = f_b
        eq.add(np.r_[e[:, 1], np.arange(nb)], np.r_[ycols, f0 + b0 + np.arange(nb)],
               np.r_[np.ones(len(e)), -np.ones(nb)], np.zeros(nb))
    # --- inequality rows: the perspective of each region, then the bounds
    ineq = _Rows.empty()
    for role in range(roles):
        rr, cc, vv = [], [], []
        row = 0
        for v in range(nV):
            rA, rb = polys.A[int(lab[v])], polys.b[int(lab[v])]
            m = len(rb)
            rows = row + np.arange(m)
            for j in range(d):
                rr.append(rows)
                cc.append(np.full(m, qcol(role, np.array(v), j)))
                vv.append(rA[:, j])
            rr.append(rows)
            cc.append(np.full(m, f0 + v))
            vv.append(-rb)
            row += m
        if row:
            ineq.add(np.concatenate(rr), np.concatenate(cc), np.concatenate(vv), np.zeros(row))
    Bd, bd = bound_rows(problem)
    if Bd.shape[0]:
        c = Bd.tocoo()
        ineq.add(c.row, c.col, c.data, bd)
    A_eq, b_eq = eq.matrix(n)
    A_in, b_in = ineq.matrix(n)
    P = sp.block_diag([sp.csr_matrix((T * nx, T * nx)), sp.kron(sp.eye(T), 2.0 * problem.R),
                       sp.csr_matrix((n - f0, n - f0))], format="csc")
    A = sp.vstack([G_keep, A_eq, A_in], format="csc")
    b = np.concatenate([gr[keep], b_eq, b_in])
    cones = [clarabel.ZeroConeT(len(keep) + A_eq.shape[0]),
             clarabel.NonnegativeConeT(A_in.shape[0])]
    # boxes of the dualised variables (f, y in [0, 1]; copies within their region's box or 0)
    rlo, rhi = polys.lo, polys.hi  # (N, d)
    lo = np.zeros(n - f0)
    hi = np.zeros(n - f0)
    hi[: nV + nE] = 1.0
    qlo = np.minimum(rlo[lab], 0.0)  # (nV, d)
    qhi = np.maximum(rhi[lab], 0.0)
    for role in range(roles):
        sl = slice(q0 - f0 + role * nV * d, q0 - f0 + (role + 1) * nV * d)
        lo[sl] = qlo.ravel()
        hi[sl] = qhi.ravel()
    extra = dict(G_keep=G_keep, e_keep=gr[keep], n_keep=len(keep), A_eq=A_eq, b_eq=b_eq,
                 A_in=A_in, b_in=b_in, lo=lo, hi=hi, vstart=vstart)
    return P, A, b, cones, lay, extra


def _dual_value(problem: Problem, lay: _Layout, ex: dict, z_eq: np.ndarray,
                z_in: np.ndarray, ray: bool = False) -> float:
    """The Lagrangian dual function at multipliers ``z_eq`` (free) and ``z_in`` (clipped to
    >= 0) of the dualised rows, minimised exactly: over ``u`` in closed form, over ``x`` through
    the kept dynamics, over the other variables on their boxes. ``ray``: the value per unit of a
    certificate of infeasibility, the best multiple of which is taken."""

    T, nx, nu = lay.T, lay.nx, lay.nu
    z_in = np.maximum(z_in, 0.0)
    g = ex["A_eq"].T @ z_eq + ex["A_in"].T @ z_in  # gradient of the dualised part
    const = -(ex["b_eq"] @ z_eq) - (ex["b_in"] @ z_in)
    nX = T * nx
    Gk = ex["G_keep"]
    Gx = Gk[:, :nX].tocsc()
    Gu = Gk[:, nX:lay.f0]
    phi = splu(Gx).solve(np.asarray(g[:nX], float), trans="T")  # Gx' phi = g_x
    c_u = g[nX:lay.f0] - Gu.T @ phi
    const_x = float(phi @ ex["e_keep"])
    go = g[lay.f0:]
    box = np.minimum(go * ex["lo"], go * ex["hi"])
    Rinv = np.linalg.inv(problem.R)
    cu = c_u.reshape(T, nu)
    quad = 0.25 * float(np.einsum("ti,ij,tj->", cu, Rinv, cu))  # min_u u'Ru + c'u = -quad
    lin = const + const_x + float(box.sum())
    scale = abs(const) + abs(const_x) + float(np.abs(box).sum()) + quad
    if ray:  # value(s) = s * lin - s^2 * quad, s >= 0
        if lin <= 0:
            return -np.inf
        if quad <= 0:
            return np.inf
        best = lin * lin / (4.0 * quad)
        return best - EVAL_MARGIN * (best + 1.0)
    return lin - quad - EVAL_MARGIN * scale


def relax(problem: Problem, graph: TimeGraph | None = None, *, polytopes: Polytopes | None = None,
          verbose: bool = False, time_limit: float | None = None) -> Relaxation:
    """Solve the relaxation on ``graph`` (default :func:`region_graph_layers`) with Clarabel and
    return its sound lower bound (see the module docstring). ``polytopes``: what the graph's
    labels index (default: the problem's regions). ``time_limit``: seconds from the call,
    building included, after which Clarabel stops; the multipliers it has then still give a
    sound (weaker) bound, status "error" with ``solver_status`` "MaxTime"."""
    import clarabel

    if graph is None:
        graph = region_graph_layers(problem)
    t0 = time.perf_counter()
    if any(len(v) == 0 for v in graph.labels):  # an entry with no region: nothing is feasible
        return Relaxation(np.inf, np.inf, "infeasible", time.perf_counter() - t0,
                          solver_status="empty layer")
    P, A, b, cones, lay, ex = _build(problem, graph, polytopes or Polytopes.of(problem))
    s = clarabel.DefaultSettings()
    s.verbose = verbose
    s.presolve_enable = True
    if time_limit is not None:
        s.time_limit = max(1e-6, float(time_limit) - (time.perf_counter() - t0))
    solver = clarabel.DefaultSolver(P, np.zeros(lay.n), A, b, cones, s)
    sol = solver.solve()
    st = str(sol.status)
    z = np.asarray(sol.z, float)
    nk, ne = ex["n_keep"], ex["A_eq"].shape[0]
    z_eq, z_in = z[nk:nk + ne], z[nk + ne:]
    dt = time.perf_counter() - t0
    if st in ("Solved", "AlmostSolved"):
        lb = _dual_value(problem, lay, ex, z_eq, z_in)
        v = np.asarray(sol.x)
        x = v[: lay.T * lay.nx].reshape(lay.T, lay.nx)
        u = v[lay.T * lay.nx: lay.f0].reshape(lay.T, lay.nu)
        f = v[lay.f0: lay.y0]
        vs = ex["vstart"]
        flows = tuple(f[vs[k]: vs[k + 1]] for k in range(len(vs) - 1))
        obj = float(np.einsum("ti,ij,tj->", u, problem.R, u))
        return Relaxation(lb, obj, "optimal", dt, x, u, flows, st)
    if st in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        lb = _dual_value(problem, lay, ex, z_eq, z_in, ray=True)
        return Relaxation(lb, np.inf, "infeasible", dt, solver_status=st)
    # any other stop: the multipliers still give a valid (perhaps weak) bound
    lb = _dual_value(problem, lay, ex, z_eq, z_in) if np.all(np.isfinite(z)) else -np.inf
    return Relaxation(lb if np.isfinite(lb) else -np.inf, np.nan, "error", dt, solver_status=st)


#: seconds per vertex or edge of the time graph that the relaxation's solve takes at most up
#: to ``RELAX_LINEAR_UP_TO`` elements (on the 2-core VM of docs/bounds.md: 0.1 s for 1,600,
#: 2-6 s for 29,000); past it the estimate grows with the square of the excess ratio, as
#: Clarabel's first factorization does (forest3d at T = 200: 43,000 elements, 6 s before the
#: first iteration, 14 s in all)
RELAX_S_PER_ELEMENT = 2e-4
RELAX_LINEAR_UP_TO = 20_000
#: the relaxation's measured seconds in this process, by (vertices, edges, dimension)
_RELAX_SECONDS: dict[tuple[int, int, int], float] = {}


def _size(problem: Problem, graph: TimeGraph) -> tuple[int, int, int]:
    return graph.n_vertices, graph.n_edges, problem.dim


def relax_seconds(problem: Problem, graph: TimeGraph) -> float:
    """The relaxation's expected seconds on ``graph``: as measured in this process for a
    graph of that size, else the estimate of ``RELAX_S_PER_ELEMENT``."""
    measured = _RELAX_SECONDS.get(_size(problem, graph))
    if measured is not None:
        return measured
    return _estimate(graph.n_vertices + graph.n_edges)


def _estimate(n: int) -> float:
    """Expected seconds of a relaxation of ``n`` vertices and edges (``RELAX_S_PER_ELEMENT``)."""
    return RELAX_S_PER_ELEMENT * n * max(1.0, n / RELAX_LINEAR_UP_TO) ** 2


def _better(best: tuple, value: float | None, source: str) -> tuple:
    if value is not None and np.isfinite(value) and (best[0] is None or value > best[0]):
        return float(value), source
    return best


def plan_bound(problem: Problem, time_left: float) -> tuple[float | None, str | None]:
    """The best sound bound that fits in ``time_left`` seconds: the minimum energy, the
    length bound (:func:`jaxlns.length_bound.length_bound`) and the relaxation, each where its
    expected time fits; ``(value, source)`` with source "relaxation", "length" or "energy",
    ``(None, None)`` when none gives one."""
    from jaxlns.length_bound import length_bound  # networkx and Clarabel

    t0 = time.perf_counter()
    best = _better((None, None), energy_bound(problem, sound=True), "energy")
    if time_left > 0.05:
        # (milliseconds where the relaxation fits a plan's time left; on a map, where it
        # does not, the time left is the length bound's)
        best = _better(best, length_bound(problem, time_limit=time_left, floor=best[0]),
                       "length")
        left = time_left - (time.perf_counter() - t0)
        mask = allowed_mask(problem)
        vertices = int(mask.sum())
        # the vertices alone take longer than the time left: the edges need not be built (on
        # a map of 1,000 regions at T = 800 that alone takes seconds)
        if _estimate(vertices) > left:
            return best
        g = region_graph_layers(problem, mask)
        if relax_seconds(problem, g) <= left:
            # an estimate, not a promise: Clarabel is also told to stop in time
            rel = relax(problem, g, time_limit=time_left - (time.perf_counter() - t0))
            if rel.solver_status != "MaxTime":
                _RELAX_SECONDS[_size(problem, g)] = rel.solve_time
            best = _better(best, rel.lower_bound, "relaxation")
    return best


@dataclasses.dataclass(frozen=True)
class BoundResult:
    """What ``jaxlns bound`` writes (``jaxlns.bound/1``)."""

    problem: str
    lower_bound: float
    runtime_s: float
    vertices: int
    edges: int
    status: str
    source: str | None = None  # which bound is the highest: "relaxation", "length", "energy"

    def to_dict(self) -> dict:
        lb = self.lower_bound
        return {"format": FORMAT, "problem": self.problem,
                "lower_bound": float(lb) if np.isfinite(lb) else None,
                "runtime_s": float(self.runtime_s),
                "graph": {"vertices": int(self.vertices), "edges": int(self.edges)},
                "status": self.status, "source": self.source}


def lower_bound(problem: Problem, time_limit: float | None = None) -> BoundResult:
    """The relaxation's sound lower bound on the MIQP optimum of ``problem``, never below the
    closed-form minimum energy of the boundary states (:func:`jaxlns.dynamics.energy_bound`)
    nor the length bound (:func:`jaxlns.length_bound.length_bound`, where it applies).

    ``time_limit``: seconds for the whole, at most half of them the length bound's; when the
    relaxation's expected time (:func:`relax_seconds`) exceeds the time left it is not
    started (status "too large": the higher of the other two bounds), else Clarabel stops at
    the limit (its multipliers still give a sound bound). None: no limit."""
    from jaxlns.length_bound import length_bound  # networkx and Clarabel

    t0 = time.perf_counter()
    mask = allowed_mask(problem)
    best = _better((None, None), energy_bound(problem, sound=True), "energy")
    best = _better(best, length_bound(problem, floor=best[0],
                                      time_limit=None if time_limit is None else time_limit / 2),
                   "length")

    def result(vertices: int, edges: int, status: str) -> BoundResult:
        lb = best[0] if best[0] is not None else -np.inf
        return BoundResult(problem.label(), float(lb), time.perf_counter() - t0, vertices,
                           edges, status, best[1])

    def left() -> float:
        return np.inf if time_limit is None else time_limit - (time.perf_counter() - t0)

    if _estimate(int(mask.sum())) > left():
        return result(int(mask.sum()), 0, "too large")
    g = region_graph_layers(problem, mask)
    if relax_seconds(problem, g) > left():
        return result(g.n_vertices, g.n_edges, "too large")
    rel = relax(problem, g, time_limit=None if time_limit is None else left())
    best = _better(best, rel.lower_bound, "relaxation")
    return result(g.n_vertices, g.n_edges, rel.status)

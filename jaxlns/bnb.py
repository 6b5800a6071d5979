r"""``--method bnb``: proofs of optimality by branch-and-bound, every node a fixed-assignment QP.

A node restricts each assignment entry ``k`` to a set ``S_k`` of regions (a ``(K, N)`` mask; the
root allows what :func:`jaxlns.bound.allowed_mask` allows). Its bound is the QP in which the
points of entry ``k`` lie in the convex hull of ``S_k``'s regions: a relaxation of every
assignment the node holds, and the per-step hull relaxation of the MIQP restricted to the node
(equal to the flow relaxation of :mod:`jaxlns.bound` on it). Such a QP is a fixed-assignment
QP over a *vocabulary* of polytopes (the regions, and the hulls of the sets the search has
met), so thousands of nodes are bounded at once by the batched JAX solver
(:func:`jaxlns.qp.batched.solve_fixed_batch`'s engine), whose ``lower_bound`` is the dual
function at its final multipliers: sound whether or not a node's QP converged.

The relaxed trajectory of a node tells where it cuts a corner: entry ``k`` is *violated* when no
single region of ``S_k`` holds its points. The node branches on the most violated entry:
``S_k = {i*}`` (the region that is violated least) or ``S_k \ {i*}``; both children cut the
corner off. Consecutive entries of segment mode must overlap, which propagates each restriction
through the mask (arc consistency on the time-expanded region graph). Where no entry is
violated the relaxed trajectory is feasible for a real assignment, whose exact QP then equals
the node's bound: it becomes an incumbent candidate. A node is discarded exactly when its bound
is at least ``(1 - mip_gap)`` times the incumbent, so when no node is left the incumbent is
optimal to the relative gap ``mip_gap``; stopped by the time limit, the smallest bound of the
nodes left is the plan's ``lower_bound``. The first incumbent comes from batched-lns. A problem
of more than :data:`MAX_ENTRIES` entries times regions (a map of hundreds of regions at a long
horizon) is not searched: its plan is batched-lns's, with the bound every plan gets.

Nodes are taken best-first (smallest bound; ties: the most restricted), ``batch`` at a time,
and all children are bounded in one batched call. An assignment whose batched QP neither
converged nor was screened out gets its bound from Clarabel (:func:`jaxlns.bound.relax` on its
single-vertex graph: the dual function at Clarabel's multipliers, or along its infeasibility
certificate), so the search always ends.

One module beyond 500 lines: the node bound, the branching and the tree share the node's mask
encoding and its virtual regions.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import threading
import time
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from jaxlns.lns.incumbent import Progress
from jaxlns.options import MethodOptions, SolveRequest, boolean, integer, number, option
from jaxlns.plan import Plan, check_plan, gap_proven, relative_gap
from jaxlns.problem import Problem

if TYPE_CHECKING:
    from jaxlns.options import SolveRequest


@dataclasses.dataclass(frozen=True)
class BnBOptions(MethodOptions):
    """Options of ``--method bnb``.

    ``mip_gap``: the relative gap at which the incumbent counts as proven optimal (SPEC §3's
    solver gap); ``batch``: nodes bounded per batched call; ``incumbent_share``: the share of
    the time limit batched-lns may take for the first incumbent (it stops earlier when its
    search converges); ``facet_cap``: most facets of a hull in the vocabulary (a hull with more
    is relaxed to its bounding box and the facets that cut most off it, still a superset);
    ``incumbent``: start from batched-lns's plan (False: from the search's own leaves);
    ``max_nodes``: stop after bounding this many nodes (None: only the time limit)."""

    METHOD: ClassVar[str] = "bnb"

    mip_gap: float = option(1e-4, check=number(gt=0, le=0.5))
    batch: int = option(64, check=integer(2))
    incumbent_share: float = option(0.3, check=number(gt=0, le=0.9))
    facet_cap: int = option(8, check=integer(4))
    incumbent: bool = option(True, check=boolean())
    max_nodes: int | None = option(None, check=integer(1, none=True))


# ---------------------------------------------------------------------------------------------
# the vocabulary of polytopes: the regions, then hulls of region sets
# ---------------------------------------------------------------------------------------------
class _Vocabulary:
    """Polytopes the node QPs use: index ``i < N`` is region ``i``; later ones are the convex
    hulls of region sets, added as the search meets them. The padded arrays the solver reads
    (facets, box corners, overlaps) are kept at a fixed capacity and facet count and updated
    row by row, so a new hull costs one row and recompiles nothing until the capacity
    doubles; unused rows repeat region 0."""

    def __init__(self, problem: Problem, facet_cap: int, capacity: int):
        from jaxlns.graph import overlap_matrix, region_vertices

        self.N = problem.n_regions
        self.d = problem.regions[0].A.shape[1]
        self.m = max(facet_cap, max(len(r.b) for r in problem.regions))
        verts = [region_vertices(r) for r in problem.regions]
        self.verts = list(verts)  # the members' vertices, for hulls of sets
        self.V = max(max(len(v) for v in verts), 2 ** self.d)
        span = np.abs(np.vstack(verts)).max()
        self.slack = 1e-7 * (1.0 + span)
        self.n = 0
        self.capacity = 0
        self._grow(max(capacity, self.N + 1))
        for r, v in zip(problem.regions, verts, strict=True):
            self._put(np.asarray(r.A, float), np.asarray(r.b, float), v)
        self.ov[: self.N, : self.N] = overlap_matrix(problem)  # the regions' exact overlaps
        self.index_of: dict[bytes, int] = {}
        self._data = None

    def __len__(self) -> int:
        return self.n

    # -- the padded arrays ------------------------------------------------------------------
    def _grow(self, capacity: int) -> None:
        """Arrays of ``capacity`` rows, the old rows kept, the new ones copies of row 0."""
        m, d, V, old = self.m, self.d, self.V, self.capacity
        fA, fb = np.zeros((capacity, m, d)), np.ones((capacity, m))
        vv, lo, hi = np.zeros((capacity, V, d)), np.zeros((capacity, d)), np.zeros((capacity, d))
        ov = np.ones((capacity, capacity), bool)
        if old:
            fA[:old], fb[:old], vv[:old] = self.fA, self.fb, self.vv
            lo[:old], hi[:old], ov[:old, :old] = self.lo, self.hi, self.ov
            fA[old:], fb[old:], vv[old:], lo[old:], hi[old:] = (
                self.fA[0], self.fb[0], self.vv[0], self.lo[0], self.hi[0])
            ov[old:, :] = ov[0, :][None, :]
            ov[:, old:] = ov[:, 0][:, None]
        self.fA, self.fb, self.vv, self.lo, self.hi, self.ov = fA, fb, vv, lo, hi, ov
        self.capacity = capacity
        self._data = None

    def _put(self, A: np.ndarray, b: np.ndarray, verts: np.ndarray) -> int:
        """Write polytope ``A p <= b`` (its vertices or box corners ``verts``) as the next row;
        a hull's overlaps: disjoint only where the boxes are (the regions' rows are exact)."""
        if self.n == self.capacity:
            self._grow(2 * self.capacity)
        i = self.n
        k = len(b)
        self.fA[i], self.fb[i] = 0.0, 1.0
        self.fA[i, :k], self.fb[i, :k] = A, b
        self.vv[i, : len(verts)], self.vv[i, len(verts):] = verts, verts[-1]
        self.lo[i], self.hi[i] = verts.min(axis=0), verts.max(axis=0)
        meet = np.all((self.lo[i] <= self.hi + self.slack)
                      & (self.lo <= self.hi[i] + self.slack), axis=-1)
        self.ov[i, :], self.ov[:, i] = meet, meet
        if i == 0:  # the padding rows copy row 0
            self.fA[1:], self.fb[1:], self.vv[1:] = self.fA[0], self.fb[0], self.vv[0]
            self.lo[1:], self.hi[1:] = self.lo[0], self.hi[0]
            self.ov[:, :] = True
        self.n += 1
        self._data = None
        return i

    # -- sets ----------------------------------------------------------------------------------
    def index(self, row: np.ndarray) -> int:
        """The vocabulary index of the set of regions ``row`` (N,) bool marks."""
        key = np.packbits(row).tobytes()
        i = self.index_of.get(key)
        if i is not None:
            return i
        members = np.flatnonzero(row)
        i = int(members[0]) if len(members) == 1 else self._add_hull(members)
        self.index_of[key] = i
        return i

    def _add_hull(self, members: np.ndarray) -> int:
        from scipy.spatial import ConvexHull

        pts = np.vstack([self.verts[i] for i in members])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        hull = ConvexHull(pts)
        A = hull.equations[:, :-1]
        b = -hull.equations[:, -1]
        # merge (near-)duplicate facets, then widen every facet by a hair: rounding in the
        # hull must never cut a point of a member region off (a superset stays a relaxation)
        key = np.round(np.c_[A, b] / self.slack).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        A, b = A[np.sort(first)], b[np.sort(first)]
        b = b + self.slack
        if len(b) > self.m:  # keep the bounding box and the facets that cut the most off it
            eye = np.eye(self.d)
            box_A = np.vstack([eye, -eye])
            box_b = np.r_[hi, -lo] + self.slack
            corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
            cut = (corners @ A.T - b[None, :]).max(axis=0)  # how far a corner lies outside
            keep = np.argsort(-cut)[: self.m - 2 * self.d]
            A, b = np.vstack([box_A, A[keep]]), np.r_[box_b, b[keep]]
        return self._put(A, b, np.array(list(itertools.product(*zip(lo, hi, strict=True)))))

    def polytope(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(A, b)`` of entry ``i`` (its padding rows ``0·p <= 1`` included)."""
        return self.fA[i], self.fb[i]

    def data(self, base_data, st):
        """The solver data of the current vocabulary (device arrays, rebuilt when it grew)."""
        from jaxlns.qp.batched.prepare import with_regions

        if self._data is None:
            self._data = with_regions(base_data, st, self.fA, self.fb, self.vv, self.ov)
        return self._data


# ---------------------------------------------------------------------------------------------
# nodes
# ---------------------------------------------------------------------------------------------
class _Search:
    """Masks, their propagation, the batched bounds and the branching choices."""

    def __init__(self, problem: Problem, opts: BnBOptions):
        from jaxlns.bound import allowed_mask
        from jaxlns.graph import overlap_matrix
        from jaxlns.qp.arrays import to_arrays
        from jaxlns.qp.batched import BatchSolver

        self.problem = problem
        self.opts = opts
        self.K, self.N = problem.n_assign, problem.n_regions
        self.segment = problem.safety == "segment"
        self.adj = overlap_matrix(problem).astype(np.int32)
        self.root = self.propagate(allowed_mask(problem))
        n_rows = len({r.tobytes() for r in self.root})
        need = self.N + max(1024, 16 * n_rows)  # a power of two: problems of one size share it
        self.vocab = _Vocabulary(problem, opts.facet_cap, 1 << (need - 1).bit_length())
        self.solver = BatchSolver(problem, opts.batch)
        pa = to_arrays(problem)
        self.fA = np.asarray(pa.facets_A)  # (N, m, d) for the violations
        self.d = self.fA.shape[-1]
        self.fb = np.asarray(pa.facets_b)
        self.bounds_by_clarabel = 0
        self.batches = 0
        self.compile_s = 0.0  # the node solver's first call: its compilation on a new shape

    # -- masks --------------------------------------------------------------------------------
    def propagate(self, m: np.ndarray) -> np.ndarray:
        """Arc consistency (segment mode): a region stays at entry k only if an overlapping
        (or the same) region is allowed at entries k-1 and k+1."""
        m = m.copy()
        if not self.segment:
            return m
        while True:
            mi = m.astype(np.int32)
            keep = m.copy()
            keep[1:] &= (mi[:-1] @ self.adj) > 0
            keep[:-1] &= (mi[1:] @ self.adj) > 0
            if np.array_equal(keep, m):
                return m
            m = keep

    def virtual(self, m: np.ndarray) -> np.ndarray:
        """(K,) vocabulary indices of a mask's entry sets."""
        return np.array([self.vocab.index(row) for row in m], np.int32)

    # -- bounds -------------------------------------------------------------------------------
    def run(self, rows: np.ndarray):
        """Batched QPs of virtual assignments ``rows`` (n, K), ``batch`` per call (padded: one
        compiled shape): a :class:`jaxlns.qp.batched.BatchResult`, batch first."""
        data = self.vocab.data(self.solver.data, self.solver.static)
        self.batches += -(-len(rows) // self.solver.batch)
        return self.solver.solve(rows, data=data)

    def evaluate(self, rows: np.ndarray):
        """:meth:`run`'s (lower_bound, objective, feasible, converged, positions (n, T, d))."""
        r = self.run(rows)
        return r.lower_bound, r.objective, r.feasible, r.converged, r.x[:, :, :self.d]

    def compile_in_background(self) -> threading.Event:
        """Compile the node solver for this shape in a thread; the event is set when it is."""
        done = threading.Event()
        rows = np.zeros((1, self.K), np.int32)

        def work():
            t = time.perf_counter()
            try:
                self.run(rows)
                self.batches -= 1
            finally:
                self.compile_s = time.perf_counter() - t
                done.set()

        threading.Thread(target=work, daemon=False).start()
        return done

    def lns_evaluator(self, ready: threading.Event):
        """The node solver as batched-lns's evaluator of real assignments (indices < N are the
        regions): the first incumbent and the proof share one compilation."""
        from jaxlns.lns.candidates import Evaluator

        return Evaluator(ready, self.run)

    def clarabel_bound(self, row: np.ndarray) -> tuple[float, float | None]:
        """A rigorous bound of one virtual assignment (vocabulary indices) by Clarabel, and its
        objective if it solved."""
        from jaxlns.bound import Polytopes, TimeGraph, relax

        K = self.K
        V = self.vocab
        g = TimeGraph(tuple(np.array([int(a)]) for a in row),
                      tuple(np.zeros((1, 2), np.int64) for _ in range(K - 1)))
        n = len(V)
        polys = Polytopes(tuple(V.fA[:n]), tuple(V.fb[:n]), V.lo[:n].copy(), V.hi[:n].copy())
        rel = relax(self.problem, g, polytopes=polys)
        self.bounds_by_clarabel += 1
        return rel.lower_bound, (rel.objective if rel.status == "optimal" else None)

    def violations(self, pos: np.ndarray, masks: np.ndarray) -> np.ndarray:
        """(n, K, N): how far the points of entry k lie outside region i (inf where the mask
        does not allow i)."""
        vals = np.einsum("btd,imd->btim", pos, self.fA) - self.fb[None, None]
        pv = vals.max(axis=-1)  # (n, T, N)
        if self.segment:
            pv = np.maximum(pv[:, :-1], pv[:, 1:])
        return np.where(masks, pv, np.inf)


@dataclasses.dataclass(order=True)
class _Node:
    bound: float
    depth: int
    seq: int
    mask: bytes = dataclasses.field(compare=False)
    branch: tuple = dataclasses.field(compare=False)  # (entry k, region i*, leaf or None)


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """Branch-and-bound (see the module docstring). ``req.options``: the fields of
    :class:`BnBOptions`. Two phases: :func:`first_incumbent` (batched-lns while the node
    solver compiles), then :meth:`Tree.search` (best-first over the masks), and the plan of
    what the tree proved (:meth:`Tree.plan`)."""
    from jaxlns.infeasibility import infeasible_plan  # networkx

    opts = BnBOptions.from_options(req.options)
    proof = infeasible_plan(problem, "bnb")
    if proof is not None:
        return proof
    if problem.n_assign * problem.n_regions > MAX_ENTRIES:
        return _too_large(problem, req)
    t0 = time.perf_counter()
    deadline = t0 + req.time_limit
    S = _Search(problem, opts)
    ready = S.compile_in_background()  # the node solver compiles while batched-lns starts
    best = first_incumbent(problem, req, opts, S, ready)
    t_inc = time.perf_counter() - t0
    t_wait = time.perf_counter()
    ready.wait(timeout=max(0.0, deadline - time.perf_counter()))
    t_wait = time.perf_counter() - t_wait  # the compilation outlasting the first incumbent
    if not ready.is_set():  # the node solver is not compiled within the limit: no search
        stats = dict(_stats(S, 0, 0, t_inc, t_wait, [], True, opts),
                     reason="the node solver's compilation outlasted the time limit")
        if best is None:
            return Plan.empty("bnb", "no_solution", stats=stats)
        return best.replace(method="bnb", status="feasible",
                            stats=dict(best.stats or {}, **stats))
    tree = Tree(problem, S, opts, best)
    progress = Progress(req.progress, "bnb", req.time_limit)
    try:
        tree.search(deadline, lambda: progress.update(
            time.perf_counter() - t0, objective=tree.U, nodes=tree.nodes, open=len(tree.heap)))
    finally:
        progress.close()
    return tree.plan(_stats(S, tree.nodes, tree.improved, t_inc, t_wait, tree.heap,
                            tree.stopped, opts))


def first_incumbent(problem: Problem, req: SolveRequest, opts: BnBOptions, S: _Search,
                    ready: threading.Event) -> Plan | None:
    """The first phase: batched-lns (no certification) on Clarabel until the node solver is
    compiled (``ready``), for at most ``incumbent_share`` of the limit, ending when the node
    solver is ready and a plan is found; its plan if valid."""
    if not opts.incumbent:
        return None
    from jaxlns.lns.batched import search  # the search imports JAX's compile threads

    sub = SolveRequest(time_limit=max(0.5, opts.incumbent_share * req.time_limit),
                       seed=req.seed, regions=req.regions,
                       options={"certify": False, "batch": opts.batch})
    # until the node solver is ready: then the tree, which finds better plans itself, starts
    inc = search(problem, sub, evaluator=S.lns_evaluator(ready), until=ready.is_set)
    if inc.status in ("optimal", "feasible") and check_plan(problem, inc).valid:
        return inc
    return None


class Tree:
    """The second phase: the open nodes (a heap by bound, then depth), the incumbent ``U``
    (its plan ``best``), the smallest bound of a discarded node (each >= (1 - tol) U then),
    and the counts the stats report."""

    def __init__(self, problem: Problem, S: _Search, opts: BnBOptions, best: Plan | None):
        self.problem, self.S, self.opts = problem, S, opts
        self.best = best
        self.U = best.objective if best is not None else np.inf
        self.tol = opts.mip_gap
        self.seq = itertools.count()
        self.heap: list[_Node] = []
        self.pruned_min = np.inf
        self.nodes = self.improved = 0
        self.stopped = False

    def pack(self, m: np.ndarray) -> bytes:
        return np.packbits(m).tobytes()

    def unpack(self, b: bytes) -> np.ndarray:
        K, N = self.S.K, self.S.N
        return np.unpackbits(np.frombuffer(b, np.uint8), count=K * N).reshape(K, N).astype(bool)

    def consider(self, assignment: np.ndarray, objective: float) -> None:
        """A real assignment of objective below the incumbent's: re-solved exactly by
        Clarabel, it becomes the incumbent when it stays below."""
        if objective < self.U:
            from jaxlns.qp.reference import solve_fixed  # cvxpy

            q = solve_fixed(self.problem, assignment)  # the plan's trajectory, exactly
            if q.status == "optimal" and q.objective < self.U:
                self.U = q.objective
                self.best = Plan.found("bnb", q.objective, assignment, q.x, q.u)
                self.improved += 1

    def bound_children(self, masks: list[np.ndarray], depth: list[int],
                       parent: list[float]) -> None:
        """Bound the masks in batched calls and push those not discarded. A child holds a
        subset of its parent's assignments: its bound is at least the parent's."""
        if not masks:
            return
        S, U_tol = self.S, lambda: self.U * (1 - self.tol)
        M = np.array(masks)
        rows = np.array([S.virtual(m) for m in M])
        lb, obj, feas, conv, pos = S.evaluate(rows)
        self.nodes += len(M)
        real = np.all(rows < S.N, axis=1)
        viol = S.violations(pos, M)
        vk = viol.min(axis=2)  # (n, K): violation of each entry's best region
        for j in range(len(M)):
            b = max(float(lb[j]), parent[j])
            if real[j]:  # a real assignment: nothing to branch; its bound closes it
                if feas[j]:
                    self.consider(rows[j], float(obj[j]))
                if b < U_tol():  # not discarded yet: a rigorous bound by Clarabel
                    b2, o2 = S.clarabel_bound(rows[j])
                    b = max(b, b2)
                    if o2 is not None:
                        self.consider(rows[j], o2)
                self.pruned_min = min(self.pruned_min, b)
                continue
            if b < U_tol() and not conv[j] and lb[j] <= parent[j]:
                # the batched QP stopped without adding to the parent's bound (mostly an
                # infeasible node, whose multipliers diverged): Clarabel bounds it
                b = max(b, S.clarabel_bound(rows[j])[0])
            if b >= U_tol():
                self.pruned_min = min(self.pruned_min, b)
                continue
            multi = M[j].sum(axis=1) > 1  # entries that can still branch
            k = int(np.argmax(np.where(multi, vk[j], -np.inf)))
            leaf = None
            if vk[j, multi].max() <= 1e-6 * (1.0 + np.abs(pos[j]).max()):
                # the relaxed trajectory fits a real assignment: evaluate that one first
                leaf = viol[j].argmin(axis=1).astype(np.int32)
            branch = (k, int(viol[j, k].argmin()), leaf)
            heapq.heappush(self.heap, _Node(b, -depth[j], next(self.seq), self.pack(M[j]),
                                            branch))

    def children(self) -> tuple[list, list, list]:
        """Pop up to ``batch`` open nodes and branch each: its leaf first when the relaxed
        trajectory fits one (the node goes back without it), else on its entry ``k`` into
        region ``i*`` and the rest. ``(masks, depths, parent bounds)``."""
        kids, depth, parent = [], [], []
        K = self.S.K
        while self.heap and len(kids) < self.opts.batch:
            nd = heapq.heappop(self.heap)
            if nd.bound >= self.U * (1 - self.tol):
                self.pruned_min = min(self.pruned_min, nd.bound)
                continue
            m = self.unpack(nd.mask)
            k, istar, leaf = nd.branch
            if leaf is not None:  # the assignment the relaxed trajectory fits, then the node
                one = np.zeros_like(m)
                one[np.arange(K), leaf] = True
                kids.append(one)
                depth.append(-nd.depth + 1)
                parent.append(nd.bound)
                heapq.heappush(self.heap, dataclasses.replace(nd, branch=(k, istar, None)))
                continue
            for part in ([istar], [i for i in np.flatnonzero(m[k]) if i != istar]):
                c = m.copy()
                c[k] = False
                c[k, part] = True
                c = self.S.propagate(c)
                if c.any(axis=1).all():  # else no assignment is left: discarded
                    kids.append(c)
                    depth.append(-nd.depth + 1)
                    parent.append(nd.bound)
        return kids, depth, parent

    def search(self, deadline: float, on_round=lambda: None) -> None:
        """Best-first from the root until no node is open, the deadline passes or
        ``max_nodes`` are bounded (``stopped``)."""
        self.bound_children([self.S.root], [0], [-np.inf])
        while self.heap:
            if time.perf_counter() >= deadline or (self.opts.max_nodes is not None
                                                   and self.nodes >= self.opts.max_nodes):
                self.stopped = True
                break
            self.bound_children(*self.children())
            on_round()

    def plan(self, stats: dict) -> Plan:
        """The plan of what the tree proved: the incumbent, the smallest bound of an open or
        discarded node as its lower bound, "optimal" when the tree closed within the gap;
        "infeasible" when it closed with no incumbent and no finite bound."""
        open_min = min((h.bound for h in self.heap), default=np.inf)
        lower = min(open_min, self.pruned_min)
        closed = not self.heap and not self.stopped
        if self.best is None:
            status = "infeasible" if closed and np.isinf(lower) else "no_solution"
            return Plan.empty("bnb", status,
                              lower_bound=None if np.isinf(lower) else float(lower), stats=stats)
        lower = min(lower, self.U)
        proven = closed and gap_proven(self.U, lower, self.tol)
        stats.update(gap=relative_gap(self.U, lower), mip_gap_target=self.tol,
                     incumbent=("batched-lns" if self.improved == 0 else "bnb"))
        return self.best.replace(method="bnb", status="optimal" if proven else "feasible",
                                 lower_bound=float(lower),
                                 stats=dict(self.best.stats or {}, **stats))


#: above this many (entry, region) pairs the search's masks, hulls and node QPs outgrow the
#: time limits bnb is given (a 986-region map at T = 384: 380,000); the plan is then
#: batched-lns's, with the bound every plan gets
MAX_ENTRIES = 40_000


def _too_large(problem: Problem, req: SolveRequest) -> Plan:
    """bnb on a problem of more than :data:`MAX_ENTRIES` entries x regions: batched-lns
    (certification off) for the whole limit, the reason in ``stats["bnb"]``."""
    from jaxlns.lns.batched import search

    sub = SolveRequest(time_limit=req.time_limit, seed=req.seed, regions=req.regions,
                       progress=req.progress, options={"certify": False})
    plan = search(problem, sub)
    why = (f"{problem.n_assign} entries x {problem.n_regions} regions exceed {MAX_ENTRIES}: "
           f"the plan is batched-lns's")
    return plan.replace(method="bnb", stats=dict(plan.stats, bnb={"status": "skipped",
                                                                  "reason": why}))


def _stats(S: _Search, nodes: int, improved: int, t_inc: float, t_wait: float, heap,
           stopped: bool, opts: BnBOptions) -> dict:
    return {"nodes": int(nodes), "open_nodes": len(heap), "batches": S.batches,
            "vocabulary": len(S.vocab), "bounds_by_clarabel": S.bounds_by_clarabel,
            "incumbent_s": round(t_inc, 3), "compile_s": round(S.compile_s, 3),
            "compile_wait_s": round(t_wait, 3),
            "improved": int(improved),
            "stopped_by_time_limit": bool(stopped), "batch": opts.batch}


solve.options = BnBOptions.names()  # the names jaxlns.solve knows (it warns about others)

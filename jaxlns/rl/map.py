"""One map, many queries: the host side of map policies.

A **map** is a problem without its boundary states: regions, dynamics, cost, ``T``, ``dt``,
bounds and safety mode. A **query** is the map with a start ``x0`` and a goal ``xf``
(:func:`query`). :func:`map_fingerprint` identifies a map (a checkpoint records it, and a
query on another map is refused naming the field that differs, :func:`map_mismatch`);
:func:`sample_queries` draws rest-to-rest queries uniformly over the union of the regions.

:class:`MapGeometry` holds what every query of a map shares (the region graph, hop
distances, the overlap points and the geometric distances between them) and turns a query
into its features in a few hundred microseconds (:meth:`MapGeometry.features`).
:class:`MapSolver` is the batched QP solver of the map: one :func:`jaxlns.qp.batched.prepare`
for every query (:func:`jaxlns.qp.batched.prepare.with_boundary`), a ladder of batch sizes
compiled ahead, and the measured time of each, so that a caller can fit its batch to the time
it has (:meth:`MapSolver.fit`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra, shortest_path

from jaxlns.assignment import default_assignment
from jaxlns.graph import region_geometry, region_graph, sample_points, union_box
from jaxlns.infeasibility import infeasibility_proof
from jaxlns.problem import INSIDE_TOL, Problem, ProblemError
from jaxlns.qp.compiled import SEARCH_OPTIONS, wait_compiled
from jaxlns.route import cut_loops

#: the fields of a problem that are not part of its map (SPEC §4.1: x0/xf are the query)
QUERY_FIELDS = ("x0", "xf")
#: what :func:`jaxlns.maps.query` records of each query beside the map (its shortest route,
#: its Moving AI scenario): not part of the map either
QUERY_NOTES = ("route", "scen")
_NOT_MAP = ("format", "name", *QUERY_FIELDS, *QUERY_NOTES)
#: batch sizes of the map's fast path (each compiled once per map shape)
LADDER = (8, 16, 32, 64)


def dim(problem: Problem) -> int:
    """The position dimension d: the regions' column count."""
    return int(problem.regions[0].A.shape[1])


# ---------------------------------------------------------------------------------------------
# maps and queries
# ---------------------------------------------------------------------------------------------
def map_dict(problem: Problem) -> dict:
    """The problem's ``jaxlns.problem/1`` document without ``x0``, ``xf`` and ``name``."""
    return {k: v for k, v in problem.to_dict().items() if k not in _NOT_MAP}


def _canonical(d: dict) -> bytes:
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def map_fingerprint(problem: Problem) -> str:
    """sha256 (hex) of the canonical JSON of :func:`map_dict`: equal for every query of one
    map, different for another map (other regions, dynamics, ``T``, bounds, safety mode)."""
    return hashlib.sha256(_canonical(map_dict(problem))).hexdigest()


def map_mismatch(recorded: dict, problem: Problem) -> str | None:
    """The first field (in file order) in which ``problem``'s map differs from the map
    document ``recorded``; None when they are the same map."""
    mine = map_dict(problem)
    for k in list(recorded) + [k for k in mine if k not in recorded]:
        a, b = recorded.get(k), mine.get(k)
        if a is None and b is None:
            continue
        if a is None or b is None or _canonical({"v": a}) != _canonical({"v": b}):
            return k
    return None


def query(problem: Problem, x0, xf, name: str | None = None) -> Problem:
    """The query of ``problem``'s map from ``x0`` to ``xf`` (full states, (nx,)): the problem
    with new boundary states, built without re-validating the map (its regions' LPs take
    0.05-0.2 s). Raises :class:`ProblemError` when a state has the wrong size, is not finite,
    or its position lies in no region."""
    out = {}
    for field, v in (("x0", x0), ("xf", xf)):
        a = np.array(v, float).reshape(-1)
        if a.shape != (problem.nx,) or not np.all(np.isfinite(a)):
            raise ProblemError(name or "<query>", field,
                               f"must be {problem.nx} finite numbers, got shape {a.shape}")
        p = a[: dim(problem)]
        if not any(r.contains(p, INSIDE_TOL) for r in problem.regions):
            raise ProblemError(name or "<query>", field, "position lies in no region")
        a.setflags(write=False)
        out[field] = a
    return dataclasses.replace(problem, x0=out["x0"], xf=out["xf"], name=name,
                               file_sha256=None)


def rest_state(problem: Problem, position) -> np.ndarray:
    """The state (nx,) at ``position`` (d,) with every other entry zero (at rest)."""
    x = np.zeros(problem.nx)
    x[: dim(problem)] = position
    return x


def sample_queries(problem: Problem, n: int, seed: int = 0,
                   prefix: str | None = None) -> list[Problem]:
    """``n`` rest-to-rest queries of ``problem``'s map (zero velocity at both ends), start and
    goal drawn independently and uniformly over the union of the regions
    (:func:`sample_points`), seeded; pairs the region graph proves infeasible
    (:func:`jaxlns.infeasibility.infeasibility_proof`: no path of overlapping regions short
    enough) are drawn again. Named ``{prefix}-q{i}`` when ``prefix`` is given."""

    rng = np.random.default_rng(seed)
    out: list[Problem] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 100 * n + 1000:
            raise ValueError("the map has too few feasible start/goal pairs to sample from")
        a, b = sample_points(problem, rng, 2)
        q = query(problem, rest_state(problem, a), rest_state(problem, b),
                  name=None if prefix is None else f"{prefix}-q{len(out)}")
        if infeasibility_proof(q) is None:
            out.append(q)
    return out


# ---------------------------------------------------------------------------------------------
# what the queries of one map share
# ---------------------------------------------------------------------------------------------
#: hop distance of a region from which no goal region is reachable
FAR = 10_000


def N_STATIC(d: int) -> int:  # noqa: N802 (a size, like the env's N_REGION_FEATURES)
    """Static features of a region: centre, bounding box (low, high corners), log-measure,
    degree, Chebyshev radius."""
    return 3 * d + 3


class QueryFeatures(NamedTuple):
    """One query's features on its map (host arrays; N regions).

    start, goal: (N,) bool, the regions holding x0's / xf's position
    hop:     (N,) int, fewest overlap hops to a goal region (FAR when none)
    rest:    (N, N) geometric length of the shortest route from the overlap point of
             ``(a, b)`` to the goal continuing in ``b`` (inf where a and b do not overlap)
    first:   (N, N) distance from x0 to the overlap point of ``(a, b)`` (for a start region a)
    to_goal: (N,) distance from each region's centre to the goal position, scaled
    from_start: (N,) the same from the start
    """

    start: np.ndarray
    goal: np.ndarray
    hop: np.ndarray
    rest: np.ndarray
    first: np.ndarray
    to_goal: np.ndarray
    from_start: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class MapGeometry:
    """Host precomputation for one map (built once, :meth:`of`): the overlap graph, hops
    between every pair of regions, the overlap points (Chebyshev centres of the pairwise
    intersections) and the geometric shortest routes between them.

    A route through regions ``r_0 … r_k`` passes the overlap points ``o(r_j, r_{j+1})``; its
    geometric length is that of the polyline ``x0 → o(r_0, r_1) → … → xf``. ``link`` is the
    directed line graph: node ``(a, b)`` (at ``o(a, b)``, now in ``b``) leads to ``(b, c)`` at
    the cost ``|o(a, b) - o(b, c)|``; ``link_dist`` its all-pairs shortest lengths."""

    problem: Problem
    n: int
    d: int
    K: int
    adj: np.ndarray  # (N, N) bool, overlap, diagonal False
    hops: np.ndarray  # (N, N) int, fewest overlap hops (FAR when disconnected)
    points: np.ndarray  # (N, N, d) overlap points (0 where no overlap)
    facets_A: np.ndarray  # (N, m, d) padded
    facets_b: np.ndarray  # (N, m)
    centres: np.ndarray  # (N, d)
    lo: np.ndarray  # (d,) union bounding box
    scale: float
    links: tuple[tuple[int, int], ...]  # directed overlap pairs
    link_dist: np.ndarray  # (E, E) shortest geometric lengths along the line graph
    static: np.ndarray  # (N, F) static region features

    @staticmethod
    def of(problem: Problem) -> MapGeometry:
        geo = region_geometry(problem)
        G = region_graph(problem)
        n, d = problem.n_regions, dim(problem)
        adj = np.asarray(geo.overlap, bool).copy()
        np.fill_diagonal(adj, False)
        # scipy's C searches: networkx's all-pairs Dijkstra on the line graph of a map of 100
        # boxes (1,008 links) took 7 s of a policy's load
        hop = shortest_path(sp.csr_matrix(adj.astype(float)), unweighted=True)
        hops = np.where(np.isfinite(hop), hop, FAR).astype(int)
        points = np.zeros((n, n, d))
        for (i, j), c in geo.pair_centres.items():
            points[i, j] = points[j, i] = c
        m = max(len(r.b) for r in problem.regions)
        fa, fb = np.zeros((n, m, d)), np.ones((n, m))
        for i, r in enumerate(problem.regions):
            fa[i, : len(r.b)], fb[i, : len(r.b)] = r.A, r.b
        lo, hi = union_box(problem)
        scale = float(max(np.max(hi - lo), 1e-9))
        links = tuple((int(a), int(b)) for a, b in zip(*np.nonzero(adj)))
        index = {e: k for k, e in enumerate(links)}
        src, dst, w = [], [], []
        for k, (a, b) in enumerate(links):
            for c in np.flatnonzero(adj[b]):
                if c != a:
                    src.append(k)
                    dst.append(index[(b, int(c))])
                    w.append(float(np.linalg.norm(points[a, b] - points[b, c])))
        E = len(links)
        # (a tiny weight keeps a zero-length step between overlaps that share a point an edge)
        dist = dijkstra(sp.csr_matrix((np.asarray(w) + 1e-300, (src, dst)), shape=(E, E)),
                        directed=True) if E else np.zeros((0, 0))
        verts = geo.vertices
        static = np.zeros((n, N_STATIC(d)))
        for i in range(n):
            v = verts[i] if len(verts[i]) else geo.centres[i][None]
            static[i] = np.r_[(v.mean(axis=0) - lo) / scale, (v.min(axis=0) - lo) / scale,
                              (v.max(axis=0) - lo) / scale,
                              np.log(max(geo.areas[i], 1e-12) / scale**d) / 5.0,
                              G.degree[i] / 5.0, float(geo.radii[i]) / scale]
        return MapGeometry(problem=problem, n=n, d=d, K=problem.n_assign, adj=adj, hops=hops,
                           points=points, facets_A=fa, facets_b=fb,
                           centres=np.asarray(geo.centres, float), lo=lo, scale=scale,
                           links=links, link_dist=dist, static=static)

    def inside(self, p) -> np.ndarray:
        """(N,) bool: the regions holding the position ``p`` (within INSIDE_TOL)."""
        v = np.einsum("nmd,d->nm", self.facets_A, np.asarray(p, float)) - self.facets_b
        return np.all(v <= INSIDE_TOL, axis=1)

    def routes(self, x0, xf, k: int) -> list[tuple[list[int], np.ndarray]]:
        """Up to ``k`` region routes of the query ``x0 -> xf`` by length on the line graph
        (``link_dist``, precomputed for the map): ``[(route, points)]``, ``points`` the
        polyline ``x0``, the overlap point of each switch, ``xf`` ((len(route) + 1, d)). The
        shortest first, then the shortest through each other first link out of the start's
        regions (one link per route's first switch), each followed link by link to the goal
        along the exact distances that remain; a start region that holds the goal gives the
        one-region route first. Empty when no route joins them."""
        d = self.d
        p0, pf = np.asarray(x0, float)[:d], np.asarray(xf, float)[:d]
        start, goal = self.inside(p0), self.inside(pf)
        out: list[tuple[list[int], np.ndarray]] = []
        both = np.flatnonzero(start & goal)
        if len(both):
            out.append(([int(both[0])], np.stack([p0, pf])))
        if not self.links or k <= len(out):
            return out[:k]
        la, lb, pts = self.link_arrays()
        end, rest = self.left_to_goal(pf, goal)
        first = np.where(start[la], np.linalg.norm(pts - p0, axis=1), np.inf) + rest
        succ = self.successors()
        for e in np.argsort(first, kind="stable")[: k - len(out)]:
            if not np.isfinite(first[e]):
                break
            route, chain, seen = [int(la[e]), int(lb[e])], [pts[e]], {int(e)}
            while end[e] > rest[e] * (1 + 1e-12) + 1e-12:
                nxt, w = succ[e]
                # each link once, and among the links on a shortest way the one with the
                # least left to go: overlaps that share one point join at zero length, and
                # ties among them must not go round in a circle
                cost = np.where([j in seen for j in nxt], np.inf, w + rest[nxt])
                if not len(nxt) or not np.isfinite(cost.min()):
                    break
                tie = cost <= cost.min() * (1 + 1e-12) + 1e-12
                e = int(nxt[np.argmin(np.where(tie, rest[nxt], np.inf))])
                seen.add(e)
                route.append(int(lb[e]))
                chain.append(pts[e])
            route, chain = cut_loops(route, chain)
            if not goal[route[-1]] or len(route) > self.K:
                continue
            out.append((route, np.vstack([p0, *chain, pf])))
        return out

    def link_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The links as arrays (built on the first call, kept): ``(a (E,), b (E,), points (E,
        d))``, each link ``(a, b)`` and its overlap point."""
        cached = self.__dict__.get("_link_arrays")
        if cached is None:
            la = np.array([a for a, _ in self.links], int)
            lb = np.array([b for _, b in self.links], int)
            cached = (la, lb, self.points[la, lb])
            object.__setattr__(self, "_link_arrays", cached)
        return cached

    def left_to_goal(self, pf, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each link: ``(end (E,), rest (E,))``, the straight length from its point to the
        goal position ``pf`` where its region ``b`` holds the goal (``goal`` (N,) bool; inf
        elsewhere), and the shortest length left to the goal along the line graph."""
        _, lb, pts = self.link_arrays()
        end = np.where(goal[lb], np.linalg.norm(pts - pf, axis=1), np.inf)  # stop in b
        last = np.flatnonzero(np.isfinite(end))  # the links into a goal region: a few
        if not len(last):
            return end, end.copy()
        return end, np.minimum(np.min(self.link_dist[:, last] + end[None, last], axis=1), end)

    def successors(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """For each link ``(a, b)``: the links ``(b, c)``, ``c != a``, and their lengths
        (built on the first call, kept)."""
        cached = self.__dict__.get("_succ")
        if cached is None:
            index = {e: i for i, e in enumerate(self.links)}
            cached = []
            for a, b in self.links:
                nxt = [index[(b, int(c))] for c in np.flatnonzero(self.adj[b]) if c != a]
                nxt_a = np.array(nxt, int)
                w = np.array([np.linalg.norm(self.points[a, b] - self.points[self.links[j]])
                              for j in nxt]) if nxt else np.zeros(0)
                cached.append((nxt_a, w))
            object.__setattr__(self, "_succ", cached)
        return cached

    def features(self, x0, xf) -> QueryFeatures:
        """The query's features (see :class:`QueryFeatures`)."""
        d = self.d
        p0, pf = np.asarray(x0, float)[:d], np.asarray(xf, float)[:d]
        start, goal = self.inside(p0), self.inside(pf)
        gi = np.flatnonzero(goal)
        hop = self.hops[:, gi].min(axis=1) if len(gi) else np.full(self.n, FAR)
        rest = np.full((self.n, self.n), np.inf)
        if self.links:
            la, lb, _ = self.link_arrays()
            rest[la, lb] = self.left_to_goal(pf, goal)[1]
        first = np.linalg.norm(self.points - p0, axis=2)
        to_goal = np.linalg.norm(self.centres - pf, axis=1) / self.scale
        from_start = np.linalg.norm(self.centres - p0, axis=1) / self.scale
        return QueryFeatures(start=start, goal=goal, hop=hop.astype(np.int32), rest=rest,
                             first=first, to_goal=to_goal, from_start=from_start)


# ---------------------------------------------------------------------------------------------
# the map's batched QP solver
# ---------------------------------------------------------------------------------------------
class MapSolver:
    """The batched QP solver for every query of one map: a
    :class:`jaxlns.qp.batched.BatchSolver` at each batch size of ``ladder`` (one prepared
    data, with batched-lns's options: its batch of 64 is the same compilation), each query's
    boundary states swapped in (:meth:`~jaxlns.qp.batched.BatchSolver.for_query`).

    :meth:`compile` compiles every batch size (once per shape and process, through
    :mod:`jaxlns.qp.compiled`) and times each warm; :meth:`fit` picks the largest batch
    whose time fits a budget; :meth:`solve` runs one batch and keeps the time it took."""

    def __init__(self, problem: Problem, ladder: tuple[int, ...] | None = None):
        from jaxlns.qp.batched import BatchSolver

        self.problem = problem
        self.ladder = tuple(sorted(LADDER if ladder is None else ladder))
        # batched-lns's options (T in its bucket): its refinement shares the compilation
        first = BatchSolver(problem, self.ladder[0], **SEARCH_OPTIONS)
        self.solvers = {k: first.with_batch(k) for k in self.ladder}
        #: the device function's arguments (the route MDP's evaluation runs it under jit)
        self.data, self.st, self.basis = first.data, first.static, first.basis
        self.seconds: dict[int, float] = {}  # batch size -> recent warm time of one call
        self.measured: dict[int, float] = {}  # batch size -> its time measured by compile

    def compile(self, timeout: float = 1800.0, timed: bool = True) -> None:
        """Compile every batch size of the ladder (in this thread; a shape this process has
        compiled is not compiled again), each timed once compiled so that it serves at once,
        then, when ``timed``, all timed again (:meth:`time_ladder`; a caller that compiles
        more after this times them after that)."""

        for k in self.ladder:
            wait_compiled(self.problem, k, timeout=timeout, **SEARCH_OPTIONS)
            self.time_ladder((k,))
        if timed:
            self.time_ladder()

    def time_ladder(self, sizes=None, calls: int = 5) -> None:
        """Time the batch sizes ``sizes`` (default the whole ladder; compiled: :meth:`compile`):
        the median of ``calls`` warm calls, taken again once all are compiled (a compilation
        beside a timing inflates it for good: only a call of that size moves its estimate,
        and an inflated one is never called), and a smaller batch never estimated slower than
        a larger one (padded, the larger call answers it)."""
        a = default_assignment(self.problem)
        for k in self.ladder if sizes is None else sizes:
            regions = np.repeat(a[None], k, axis=0)
            times = []
            for _ in range(calls):
                t = time.perf_counter()
                self.solve(self.problem.x0, self.problem.xf, regions, record=False)
                times.append(time.perf_counter() - t)
            self.seconds[k] = self.measured[k] = float(np.median(times))
        self._monotone(self.measured)
        self._monotone(self.seconds)

    def _monotone(self, est: dict[int, float]) -> None:
        low = np.inf
        for k in sorted(est, reverse=True):
            low = est[k] = min(est[k], low)

    def fit(self, budget: float) -> int | None:
        """The largest compiled batch size whose measured time is within ``budget`` seconds;
        None when even the smallest is not."""
        fits = [k for k in self.ladder if k in self.seconds and self.seconds[k] <= budget]
        return max(fits) if fits else None

    def relax(self) -> None:
        """Move every estimate halfway back to the time :meth:`compile` measured. Only a call
        updates an estimate, so one slow call (a load spike) could keep a batch size out of
        every later budget: the fast path calls this when no batch fitted."""
        for k, ref in self.measured.items():
            if k in self.seconds:
                self.seconds[k] = max(ref, 0.5 * (self.seconds[k] + ref))
        self._monotone(self.seconds)

    def solve(self, x0, xf, regions: np.ndarray, record: bool = True):
        """Solve the QPs of ``regions`` (k, n_assign), k a ladder size, for the query
        ``x0 → xf``: ``(objective (k,) inf where infeasible, x (T, nx, k), u (T, nu, k))`` as
        numpy arrays. ``record`` folds the call's time into the batch's estimate."""
        t = time.perf_counter()
        k = len(regions)
        s = self.solvers.get(k)
        if s is None:  # not a ladder size: its own compiled shape
            s = self.solvers[k] = self.solvers[self.ladder[0]].with_batch(k)
        res = s.for_query(x0, xf).solve(regions)
        obj = res.objective  # inf where not feasible
        x, u = np.moveaxis(res.x, 0, -1), np.moveaxis(res.u, 0, -1)
        if record and k in self.seconds:  # an estimate that follows the machine's load
            self.seconds[k] = 0.7 * self.seconds[k] + 0.3 * (time.perf_counter() - t)
            self._monotone(self.seconds)
        return obj, x, u

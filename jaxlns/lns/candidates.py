"""The candidates of batched-lns's search (:mod:`jaxlns.lns.batched`) and their evaluation.

:class:`CandidateSearch` holds the host side of the search: it generates candidates (region
paths with switch times: the global sample, geometric routes, neighbourhood moves, the rescue
sample) and evaluates them, thousands at a time on the batched solver, or one at a time by
Clarabel while the batched solver compiles and on routes longer than its active set holds.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable
from math import comb
from typing import Any, NamedTuple

import networkx as nx
import numpy as np

from jaxlns.assignment import (
    Candidate,
    default_switches,
    jump_path,
    slack_moves,
    to_regions,
    valid_switches,
)
from jaxlns.graph import (
    augmented_graph,
    overlap_matrix,
    random_path,
    region_graph,
    simple_paths,
)
from jaxlns.lns import windows as win
from jaxlns.problem import Problem
from jaxlns.qp import boxes, compiled
from jaxlns.route import line_graph, refine, shortcut, shortest_routes, timed_routes

#: from this many regions on, a map is searched by routes of least length (the line graph of
#: jaxlns.route), which come first, before the global sample, as their own stage
GEOMETRIC_FROM = 64
#: a shortest route of more regions than this is evaluated by Clarabel, not the batched
#: solver: each corner of a long route holds about two constraints active, more than the
#: batched solver's 48 slots (k_active), and with the slots raised to fit (192 for 90 regions
#: at T = 280) it solves 30-60 QPs/s, as Clarabel does (docs/maps.md)
SPARSE_ROUTE_REGIONS = 20
#: candidates Clarabel evaluates before the search checks for an improvement (sparse mode)
SPARSE_CHUNK = 16
#: sparse mode with the interior-point solver: this many new candidates or fewer go to
#: Clarabel (40 ms a QP at T = 512 against 170 ms for a padded batch of 32, 2-core VM)
FEW_FOR_CLARABEL = 3
#: sparse mode: blocks of this many consecutive switches are also moved together
BLOCKS = (3, 6)

def _jitter(rng, sw: tuple[int, ...], K: int, scale: float) -> tuple[int, ...] | None:
    """Random switch times near ``sw``: Dirichlet-perturbed interval lengths."""
    if not sw:
        return sw
    lengths = np.diff(np.r_[0, sw, K]).astype(float)
    new = rng.dirichlet(lengths / lengths.sum() * (1.0 / max(scale, 1e-3)) * len(lengths))
    cut = np.rint(np.cumsum(new)[:-1] * K).astype(int)
    out = tuple(int(c) for c in cut)
    return out if valid_switches(out, K) else None


def shortest_route_regions(problem: Problem, line=None) -> int:
    """Regions of the shortest route by length (0 on a map of at most
    :data:`SPARSE_ROUTE_REGIONS` regions, or when start and goal are not joined); ``line``:
    the problem's :func:`jaxlns.route.line_graph`, built here when not given."""
    if problem.n_regions <= SPARSE_ROUTE_REGIONS:  # no route can be that long
        return 0
    routes = shortest_routes(problem, 1, line if line is not None else line_graph(problem))
    return len(routes[0][0]) if routes else 0


class Evaluator(NamedTuple):
    """A batched evaluator for the search: ``solve(regions)`` on an int (batch, n_assign) array
    returns objective, feasible, x, u like :func:`jaxlns.solve_fixed_batch`, once ``ready`` is
    set (until then the search evaluates with Clarabel)."""

    ready: threading.Event
    solve: Callable[[np.ndarray], Any]


class RouteChanges:
    """Moves that change a candidate's route (host side, on the region graph ``G``; each pair
    of regions' alternative paths found once and kept): a region dropped where its neighbours
    overlap, a window of up to ``span`` regions re-routed by one of the ``alts`` next shortest
    paths between its ends, a splice onto each of ``others`` where it meets their route. The
    switch times around a change stay; those inside it are spread evenly."""

    def __init__(self, G: nx.Graph, K: int):
        self.G = G
        self.K = K
        self._subpaths: dict = {}  # (a, b, alts) -> the shortest region paths from a to b

    def __call__(self, c: Candidate, others: list[Candidate] = ()) -> list[Candidate]:
        K, out = self.K, []
        sw = list(c.sw)
        for i in range(1, len(c.path) - 1):
            if self.G.has_edge(c.path[i - 1], c.path[i + 1]):
                s = sw[: i - 1] + [int(round((sw[i - 1] + sw[i]) / 2))] + sw[i + 1 :]
                out.append(Candidate(c.path[:i] + c.path[i + 1 :], tuple(s)))
        out += self.reroutes(c)
        for o in others:
            out += self.splices(c, o)
        return [n for n in out if valid_switches(n.sw, K) and len(set(n.path)) == len(n.path)]

    def reroutes(self, c: Candidate, span: int = 3, alts: int = 3) -> list[Candidate]:
        out = []
        path, sw = c.path, list(c.sw)
        for i, j in itertools.combinations(range(len(path)), 2):
            if j - i > span:
                continue
            a, b = path[i], path[j]
            key = (a, b, alts)
            subs = self._subpaths.get(key)
            if subs is None:  # the graph does not change: each pair's alternatives once
                try:
                    gen = nx.shortest_simple_paths(self.G, a, b)
                    subs = [tuple(s) for s in itertools.islice(gen, alts + 1)]
                except nx.NetworkXNoPath:
                    subs = []
                self._subpaths[key] = subs
            for sub in subs:
                if sub == path[i : j + 1]:
                    continue
                new = path[:i] + sub + path[j + 1 :]
                if len(new) > self.K or len(set(new)) != len(new):
                    continue
                lo = sw[i - 1] if i > 0 else 0
                hi = sw[j] if j < len(sw) else self.K
                inner = np.linspace(lo, hi, len(sub) + 1)[1:-1]
                left = sw[:i] if i > 0 else []
                mid = [int(round(v)) for v in inner]  # switches into sub[1:]
                right = sw[j:] if j < len(sw) else []
                out.append(Candidate(new, tuple(left + mid + right)))
        return out

    @staticmethod
    def splices(c: Candidate, o: Candidate) -> list[Candidate]:
        out = []
        for a, r in enumerate(c.path):
            if r not in o.path:
                continue
            b = o.path.index(r)
            new = c.path[: a + 1] + o.path[b + 1 :]
            if new == c.path or len(set(new)) != len(new):
                continue
            sw = tuple(c.sw[:a]) + tuple(o.sw[b:])
            out.append(Candidate(new, sw))
        return out


class CandidateSearch:
    """The host side of the search: candidate bookkeeping around a batched evaluator."""

    def __init__(self, problem: Problem, batch: int, rng: np.random.Generator,
                 solver_options: dict, time_limit: float | None = None,
                 evaluator: Evaluator | None = None, route: tuple | None = None,
                 box_ipm: bool = True, windows: bool = True):
        """``solver_options``: keyword arguments of the batched solver; ``time_limit``: the
        search's, for the CLI's short-run compile rule (:func:`jaxlns.qp.compiled.ready`);
        None always compiles. ``evaluator``: another batched evaluator to use instead (the one
        bnb compiles), with its own readiness event."""
        self.p = problem
        self.K = problem.n_assign
        self.batch = batch
        self.rng = rng
        self.seen: dict[bytes, float] = {}
        self.qps = 0
        self.G = region_graph(problem)
        self._changes = RouteChanges(self.G, self.K)
        self._line = None  # jaxlns.route.line_graph, built when first asked for
        self._rows = None  # the regions' rows, padded (pressure)
        self._by_length: dict = {}  # n_routes -> routes_by_length
        self.route = None if route is None else tuple(int(r) for r in route)
        self._opts = dict(solver_options)
        self._box_ipm = box_ipm
        self._windows = windows and problem.T >= win.MIN_T
        self._window_search: win.WindowSearch | None = None
        self._window_ready = threading.Event()
        self._bounded: set[bytes] = set()  # recorded upper bounds (record)
        self._start = None  # starts the evaluator's compilation once a plan is found
        # JAX compiles the batched solver for this shape in the background (seconds, once per
        # shape and process; the CLI's persistent cache makes it once per machine); until it
        # is ready, Clarabel evaluates candidates one at a time, so a short time limit holds
        self.clarabel_qps = 0
        #: routes of more regions than the batched solver's active set holds (its slots fill
        #: before the optimum and it answers "not feasible"): Clarabel evaluates, as fast
        self.sparse = evaluator is None and "k_active" not in self._opts \
            and self.route_regions() > SPARSE_ROUTE_REGIONS
        if evaluator is not None:
            self.ready, self._solve_batch = evaluator.ready, evaluator.solve
        elif self.sparse and self.box_ipm:
            # a long route on a box map: the interior-point solver, compiled in the background
            # once Clarabel has a first plan (tracing it holds Python's lock for a second or
            # two, which would delay that plan); Clarabel evaluates meanwhile
            # (JAX is imported then too: a fresh process's first plan does not wait for it)
            self.ready, self._solve_batch = threading.Event(), None
            self._start = lambda: self._start_ipm(min(batch, boxes.BATCH), time_limit)
        elif self.sparse:
            self.ready = threading.Event()  # never set: no compilation, Clarabel throughout
            self._solve_batch = None
        else:
            self.ready = compiled.ready(problem, batch, self._opts, time_limit)
            self._solve_batch = lambda part: compiled.solve_batch(
                self.p, part, self.batch, **self._opts)

    def _start_ipm(self, batch: int, time_limit: float | None) -> None:
        from jaxlns.qp import ipm  # JAX

        solver = ipm.BoxSolver(self.p, batch=batch)
        self._solve_batch = solver.solve
        self.ready = ipm.ready(solver, time_limit)
        if self._windows:
            self._window_search = win.WindowSearch(self.p, solver)
            self._window_ready = ipm.ready(solver, time_limit, window=win.WINDOW)

    @property
    def windows(self) -> win.WindowSearch | None:
        """The window moves of a long route (:mod:`jaxlns.lns.windows`), once their solver
        is compiled; None before, and where they do not apply (not a long route on a box map,
        ``T`` below :data:`jaxlns.lns.windows.MIN_T`, or batched-lns's ``windows`` off)."""
        return self._window_search if self._window_ready.is_set() else None

    @property
    def window_qps(self) -> int:
        """Window QPs solved (:attr:`windows`)."""
        return 0 if self._window_search is None else self._window_search.qps

    def record(self, c: Candidate, objective: float) -> None:
        """Record ``objective``, an upper bound on ``c``'s optimum (the energy of a trajectory
        of it that window moves composed): it is not evaluated again until :meth:`exact`."""
        key = to_regions(self.p, c).astype(np.int16).tobytes()
        self.seen[key] = float(objective)
        self._bounded.add(key)

    def exact(self, c: Candidate) -> bool:
        """Whether ``c``'s recorded objective is its optimum (False for an upper bound that
        :meth:`record` recorded); an upper bound is dropped, so that :meth:`evaluate` solves
        ``c`` again."""
        key = to_regions(self.p, c).astype(np.int16).tobytes()
        if key not in self._bounded:
            return True
        self._bounded.discard(key)
        self.seen.pop(key, None)
        return False

    def objective_of(self, c: Candidate) -> float | None:
        """The objective :meth:`evaluate` found for ``c`` (inf: infeasible), None if not
        evaluated."""
        return self.seen.get(to_regions(self.p, c).astype(np.int16).tobytes())

    @property
    def box_ipm(self) -> bool:
        """Long routes are evaluated by :mod:`jaxlns.qp.ipm` (every region a box on the
        world's axes, and batched-lns's ``box_ipm`` option on), not by Clarabel alone."""
        return self._box_ipm and boxes.world_boxes(self.p) is not None

    @property
    def chunk(self) -> int:
        """Candidates per evaluation in sparse mode: a batch of the interior-point solver
        once it is compiled, else a few for Clarabel."""
        live = self._solve_batch is not None and self.ready.is_set()
        return boxes.BATCH if live else SPARSE_CHUNK

    def _evaluate_one(self, a: np.ndarray):
        from jaxlns.qp.reference import solve_fixed  # cvxpy: seconds to import

        r = solve_fixed(self.p, a)
        self.qps += 1
        self.clarabel_qps += 1
        return (r.objective, r.x, r.u) if r.status == "optimal" else (np.inf, None, None)

    def _fresh(self, cands: list[Candidate]) -> tuple[list[Candidate], list[np.ndarray]]:
        """The candidates not evaluated yet (valid, once each) and their assignments."""
        fresh, arrays, keys = [], [], set()
        for c in cands:
            if not valid_switches(c.sw, self.K) or len(set(c.path)) != len(c.path) \
                    or len(c.sw) != len(c.path) - 1:
                continue
            if self.route is not None and c.path != self.route:
                continue
            a = to_regions(self.p, c)
            key = a.astype(np.int16).tobytes()
            if key in self.seen or key in keys:
                continue
            keys.add(key)
            fresh.append(c)
            arrays.append(a)
        return fresh, arrays

    def fresh(self, cands: list[Candidate]) -> list[Candidate]:
        """:meth:`evaluate`'s new candidates among ``cands``: a chunk of them fills a batch."""
        return self._fresh(cands)[0]

    def evaluate(self, cands: list[Candidate], stop=lambda: False, on_batch=None):
        """Objectives of new candidates (inf where infeasible); already seen ones are skipped.
        Batches are launched until ``stop()`` says the time is up; ``on_batch(results)`` sees
        each batch's results as they come. Returns ``[(objective, candidate, x, u)]`` for the
        feasible ones."""
        fresh, arrays = self._fresh(cands)
        out = []
        i = 0
        # a second evaluator (STYLE: one way) while JAX compiles, 5-10 s on 2 cores: Clarabel
        # evaluates hundreds of candidates meanwhile (jaxlns.qp.compile_cache); with the
        # interior-point solver also until a first plan, and for a few candidates (one QP
        # answers sooner than a padded batch)
        few = self.sparse and len(fresh) <= FEW_FOR_CLARABEL
        while i < len(fresh) and (few or not self.ready.is_set() or self._start is not None):
            if i > 0 and stop():
                return out
            obj, x, u = self._evaluate_one(arrays[i])
            self.seen[arrays[i].astype(np.int16).tobytes()] = obj
            if np.isfinite(obj):
                out.append((obj, fresh[i], x, u))
                if on_batch is not None:
                    on_batch(out[-1:])
                if self._start is not None:  # after the plan is recorded
                    self._start, start = None, self._start
                    start()
            i += 1
        fresh, arrays = fresh[i:], arrays[i:]
        for i in range(0, len(fresh), self.batch):
            if (i > 0 or out) and stop():
                break
            part = np.array(arrays[i : i + self.batch])
            n = len(part)
            res = self._solve_batch(part)  # padded to the batch: one shape, one compilation
            self.qps += n
            got = []
            for j in range(n):
                obj = float(res.objective[j]) if res.feasible[j] else np.inf
                self.seen[arrays[i + j].astype(np.int16).tobytes()] = obj
                if np.isfinite(obj):
                    got.append((obj, fresh[i + j], res.x[j], res.u[j]))
            if on_batch is not None:
                on_batch(got)
            out += got
        return out

    # -- candidate generators ----------------------------------------------------------------
    @property
    def large(self) -> bool:
        """A map of many regions (:data:`GEOMETRIC_FROM` on): routes come from the line graph
        by length (:mod:`jaxlns.route`), not from region counts."""
        return self.p.n_regions >= GEOMETRIC_FROM

    def route_regions(self) -> int:
        """The route's regions (the ``route`` option's, else :func:`shortest_route_regions`)."""
        if self.route is not None:
            return len(self.route)
        if self.p.n_regions <= SPARSE_ROUTE_REGIONS:  # no route can be that long
            return 0
        return shortest_route_regions(self.p, self.line_graph())

    def line_graph(self):
        if self._line is None:
            self._line = line_graph(self.p)
        return self._line

    def paths(self, n_paths: int) -> list[tuple[int, ...]]:
        """The ``n_paths`` shortest start→goal region paths and up to ``n_paths`` random ones,
        those that fit ``K`` entries. On a large map (:attr:`large`): the shortest routes by
        length and alternatives to them (a quarter of ``n_paths``), then random routes by
        length (:func:`jaxlns.route.shortest_routes`), since the shortest paths by region
        count (Yen's algorithm, one search per node of the path) take seconds there and wind
        through the map."""
        if self.route is not None:
            return [self.route]
        if self.large:
            L = self.line_graph()
            paths = [tuple(r) for r, _ in shortest_routes(self.p, max(1, n_paths // 4), L,
                                                          max_regions=self.K)]
            for _ in range(n_paths - len(paths)):
                for r, _ in shortest_routes(self.p, 1, L, max_regions=self.K, rng=self.rng,
                                            spread=0.5):
                    if tuple(r) not in paths:
                        paths.append(tuple(r))
            return paths
        paths = [tuple(p) for p in simple_paths(self.p, max_paths=n_paths)]
        aug = augmented_graph(self.p, self.G)  # once: a copy per draw took 2 ms of 2.5
        for _ in range(n_paths):
            rp = random_path(self.p, self.rng, augmented=aug)
            if rp is not None and tuple(rp) not in paths:
                paths.append(tuple(rp))
        return [p for p in paths if len(p) <= self.K]

    def routes_by_length(self, n_routes: int) -> list[list[int]]:
        """The ``n_routes`` shortest routes on the centres' line graph
        (:func:`jaxlns.route.shortest_routes`, at most ``K`` regions), once per count: the
        geometric and the refined stages both start from them."""
        got = self._by_length.get(n_routes)
        if got is None:
            got = self._by_length[n_routes] = [
                list(r) for r, _ in shortest_routes(self.p, n_routes, self.line_graph(),
                                                    max_regions=self.K)]
        return got

    def geometric(self, n_routes: int) -> list[Candidate]:
        """The shortest routes by length and alternatives to them (:func:`jaxlns.route.
        shortest_routes`), each timed by its geometry (:func:`jaxlns.route.timed_routes`:
        both speed profiles along the shortest polyline and along the overlaps' centres)."""

        if self.route is not None:
            routes = [self.route]
        else:
            ov = overlap_matrix(self.p)
            routes = []
            for r in self.routes_by_length(n_routes):
                short = shortcut(r, ov)
                routes += [r] + ([short] if short != r else [])
        return [Candidate(r, sw) for r, sw in timed_routes(self.p, routes)]

    def refined(self, n_routes: int, stop=lambda: False) -> list[Candidate]:
        """Routes as Fast Path Planning finds them: the shortest routes by length on the line
        graph at its representative points (:func:`jaxlns.route.representative_points`) and
        on the overlaps' centres, each refined by its polygonal phase
        (:func:`jaxlns.route.refine`), with its shortcut, timed by its geometry; only routes
        :meth:`geometric` does not give. Where overlaps are wide, the centres' line graph
        misjudges routes: these are the shortest polylines' routes. ``stop()``, asked
        between routes, ends the refinement early (the routes refined so far)."""
        if self.route is not None:
            return []
        ov = overlap_matrix(self.p)
        centres = [tuple(r) for r in self.routes_by_length(n_routes)]
        known = set(centres) | {tuple(shortcut(r, ov)) for r in centres}
        starts = [tuple(r) for r, _ in shortest_routes(
            self.p, n_routes, line_graph(self.p, "representative"), max_regions=self.K)]
        starts += [r for r in centres if r not in starts]
        routes: list = []
        for r in starts:
            if stop():
                break
            better = refine(self.p, r)[0]
            for v in (better, shortcut(better, ov)):
                if tuple(v) not in known and len(v) <= self.K:
                    known.add(tuple(v))
                    routes.append(v)
        return [Candidate(r, sw) for r, sw in timed_routes(self.p, routes)]

    def initial(self, n_paths: int, per_path: int):
        """``(defaults, jitters)``: each path with its distance-proportional switch times, and
        ``per_path - 1`` random jitters of each."""
        paths = self.paths(n_paths)
        defaults = [Candidate(path, default_switches(self.p, path)) for path in paths]
        jitters = []
        for _ in range(per_path - 1):
            for c in defaults:
                j = _jitter(self.rng, c.sw, self.K, scale=0.3)
                if j is not None:
                    jitters.append(Candidate(c.path, j))
        return defaults, jitters

    def rescue(self, n_paths: int, per_path: int) -> list[Candidate]:
        """Switch times far from the defaults, for when no candidate near them is feasible (a
        horizon with little slack: the distance-proportional split need not be the one that
        fits). For each path (the shortest, random ones, and in waypoint mode a start→goal
        jump, which needs no overlap), every choice of its switch times, nearest the default
        first, when there are at most ``per_path``, else ``per_path`` uniformly random ones;
        the paths take turns."""

        K = self.K
        paths = self.paths(n_paths)
        if self.p.safety == "waypoint":
            j = tuple(jump_path(self.p))
            if j not in paths:
                paths.append(j)
        per = []
        for path in paths:
            k = len(path) - 1
            if k == 0:
                per.append([Candidate(path, ())])
                continue
            if comb(K - 1, k) <= per_path:
                d = np.array(default_switches(self.p, path))
                sws = sorted(itertools.combinations(range(1, K), k),
                             key=lambda sw: (int(np.abs(np.array(sw) - d).sum()), sw))
            else:
                sws = [tuple(int(v) for v in np.sort(self.rng.choice(np.arange(1, K), k,
                                                                     replace=False)))
                       for _ in range(per_path)]
            per.append([Candidate(path, sw) for sw in sws])
        out = []
        for group in itertools.zip_longest(*per):
            out += [c for c in group if c is not None]
        return out

    def neighbours(self, c: Candidate, others: list[Candidate], step: int) -> list[Candidate]:
        """Moves of ``c``: each switch shifted by ``step`` (alone and with the next), all of
        them stretched or squeezed, a region dropped where its neighbours overlap, a window
        re-routed, a splice with each of ``others``. With Clarabel evaluating one at a time
        (:attr:`sparse`) the few moves that change the route come first: on a long route they
        are the large steps."""
        shifts = self._shifts(c, step)
        if self.route is not None:  # switch times only
            return shifts
        changes = self.route_changes(c, others)
        return changes + shifts if self.sparse else shifts + changes

    def _shifts(self, c: Candidate, step: int) -> list[Candidate]:
        K, out = self.K, []
        sw = list(c.sw)
        for j in range(len(sw)):
            for d in (-step, step):
                s = sw.copy()
                s[j] += d
                out.append(Candidate(c.path, tuple(s)))
                if j + 1 < len(sw):  # move a region's whole interval
                    s2 = sw.copy()
                    s2[j] += d
                    s2[j + 1] += d
                    out.append(Candidate(c.path, tuple(s2)))
        if sw:
            for f in (1 - step / K, 1 + step / K):  # stretch / squeeze around the middle
                mid = K / 2
                out.append(Candidate(c.path, tuple(int(round(mid + (s - mid) * f)) for s in sw)))
        return [n for n in out if valid_switches(n.sw, K)]

    def pressure(self, c: Candidate, x: np.ndarray, width: int) -> np.ndarray:
        """For each switch of ``c``, the region rows its trajectory ``x`` (T, nx) presses on
        (within 1e-6 of the boundary) at the waypoints within ``width`` of the switch: where
        the timing binds, and a move of that switch is most likely to pay. (n_switches,)."""
        pts = x[:, : self.p.dim]
        a = to_regions(self.p, c)
        if self._rows is None:  # every region's rows, padded to one count (never tight)
            m = max(len(r.b) for r in self.p.regions)
            A = np.zeros((self.p.n_regions, m, self.p.dim))
            b = np.ones((self.p.n_regions, m))
            for i, r in enumerate(self.p.regions):
                A[i, : len(r.b)], b[i, : len(r.b)] = r.A, r.b
            self._rows = A, b
        A, b = self._rows

        def tight_rows(reg, at):  # rows of region reg[k] tight at point at[k]
            return (np.einsum("kmd,kd->km", A[reg], at) - b[reg] > -1e-6).sum(axis=1)

        if self.p.safety == "segment":  # a waypoint's regions: its two segments', once each
            tight = np.zeros(self.p.T)
            tight[:-1] += tight_rows(a, pts[:-1])
            tight[1:] += np.where(a != np.r_[a[1:], -1], tight_rows(a, pts[1:]), 0)
        else:
            tight = tight_rows(a, pts).astype(float)
        cum = np.r_[0.0, np.cumsum(tight)]
        sw = np.array(c.sw, int)
        lo = np.clip(sw - width, 0, self.p.T)
        hi = np.clip(sw + width + 1, 0, self.p.T)
        return cum[hi] - cum[lo]

    def pressed_shifts(self, c: Candidate, x: np.ndarray, step: int) -> list[Candidate]:
        """:meth:`_shifts` of ``c``, the moves of the switches under most pressure first
        (:meth:`pressure`); the stretch moves last."""
        moves = self._shifts(c, step)
        if not c.sw:
            return moves
        sw = list(c.sw)
        for w in BLOCKS:  # a block of consecutive switches moved together
            for j in range(0, max(1, len(sw) - w + 1)):
                for d in (-step, step):
                    s = sw[:j] + [v + d for v in sw[j:j + w]] + sw[j + w:]
                    if valid_switches(s, self.K):
                        moves.append(Candidate(c.path, tuple(s)))
        order = np.argsort(-self.pressure(c, x, max(2, step)), kind="stable")
        rank = {int(j): k for k, j in enumerate(order)}

        def key(n: Candidate):
            moved = [j for j, (u, v) in enumerate(zip(n.sw, c.sw)) if u != v]
            if len(moved) > max(BLOCKS):  # stretch / squeeze
                return len(rank) + 1
            return min(rank[j] for j in moved) if moved else len(rank)

        return sorted(moves, key=key)

    def route_changes(self, c: Candidate, others: list[Candidate]) -> list[Candidate]:
        """:class:`RouteChanges` of ``c`` (and splices with ``others``)."""
        return self._changes(c, others)

    def slack_moves(self, c: Candidate, x: np.ndarray) -> list[Candidate]:
        """:func:`slack_moves` of ``c`` and its trajectory ``x``."""
        return slack_moves(self.p, c, x)

    def perturb(self, c: Candidate, step: int, n: int) -> list[Candidate]:
        """``n`` random moves of all switch times at once, each by up to ``step``."""
        if not c.sw:
            return []
        sw = np.array(c.sw)
        d = self.rng.integers(-step, step + 1, size=(n, len(sw)))
        return [Candidate(c.path, tuple(int(v) for v in np.sort(sw + di))) for di in d]

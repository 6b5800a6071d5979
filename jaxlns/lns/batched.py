"""``batched-lns``: jaxlns's own planner. Candidate assignments are evaluated thousands at a time
by :func:`jaxlns.solve_fixed_batch`; the best is then certified by Clarabel and the MIQP.

A candidate is a region path of the region graph and its switch times (the first assignment
entry of each region after the first). The search:

1. **Global sample.** The shortest start→goal paths (by region count) and random ones, each
   with its distance-proportional switch times and random jitters of them.
2. **Neighbourhood moves** of the best few candidates, evaluated together in one batch:
   shift one switch time, shift two neighbouring ones together, stretch or squeeze all
   switch times, drop a region whose neighbours overlap, re-route a window of the path through
   another short sub-path, splice the head of one candidate onto the tail of another at a shared
   region. Repeats until a round brings no improvement with every move size tried.
   When no candidate is feasible yet (a horizon with little slack), the next stage follows
   anyway, and last a **rescue** stage: many switch times per path, far from the defaults.
3. **Certification.** The best assignment is re-solved exactly by Clarabel (when 0.1 s are
   left); then the MIQP (SCIP, in a child process), warm-started from it, runs in the time
   left (when at least 2 s are; a limit too short for that gives the search all of it) and
   reports its dual bound as ``lower_bound``. A better MIQP incumbent replaces the plan; a
   proven optimum makes the status "optimal". When the search found nothing, the MIQP
   searches alone in the time left and may prove the problem infeasible; in segment mode a
   region graph in which no short enough path joins start and goal proves it before any
   search.

Every batch has the same size (padded), so the batched solver compiles once per problem shape.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections.abc import Callable
from math import comb
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import networkx as nx
import numpy as np

from jaxlns.assignment import (
    Candidate,
    default_switches,
    from_regions,
    jump_path,
    slack_moves,
    to_regions,
    valid_switches,
)
from jaxlns.graph import (
    augmented_graph,
    goal_regions,
    overlap_matrix,
    random_path,
    region_graph,
    simple_paths,
    start_regions,
)
from jaxlns.lns.common import Clock, Incumbent, Progress, infeasible_plan
from jaxlns.miqp import solve_miqp
from jaxlns.options import MethodOptions, OptionError, assignments, boolean, integer, option
from jaxlns.options import route as route_check
from jaxlns.plan import Plan, gap_proven, relative_gap
from jaxlns.problem import Problem
from jaxlns.qp import compiled
from jaxlns.route import line_graph, shortcut, shortest_routes, timed_routes

if TYPE_CHECKING:
    from jaxlns.options import SolveRequest


#: the MIQP's certification runs when at least this many seconds are left after the search
MIQP_MIN_S = 2.0
#: the batch of batched-lns's evaluations on the batched solver (option ``batch``)
BATCH = 64
_LEFT_MARGIN_S = 0.3  # kept back from the MIQP's limit (its child's start-up and exit)
#: the incumbent is re-solved by Clarabel when this many seconds are left (30-40 ms at T=100)
CLARABEL_MIN_S = 0.1
#: from this many regions on, a map is searched by routes of least length (the line graph of
#: jaxlns.route), which come first, before the global sample, as their own stage
GEOMETRIC_FROM = 64
#: a shortest route of more regions than this is evaluated by Clarabel, not the batched
#: solver: each corner of a long route holds about two constraints active, more than the
#: batched solver's 48 slots (k_active), and with the slots raised to fit (192 for 90 regions
#: at T = 280) it solves 30-60 QPs/s, as Clarabel does (docs/maps.md)
SPARSE_ROUTE_REGIONS = 20
#: sparse mode: blocks of this many consecutive switches are also moved together
BLOCKS = (3, 6)
#: candidates Clarabel evaluates before the search checks for an improvement (sparse mode)
SPARSE_CHUNK = 16
#: the MIQP's certification runs on models of at most this many binaries (entries times
#: regions): cvxpy and SCIP take minutes to build larger ones
MIQP_MAX_BINARIES = 40_000


def _jitter(rng, sw: tuple[int, ...], K: int, scale: float) -> tuple[int, ...] | None:
    """Random switch times near ``sw``: Dirichlet-perturbed interval lengths."""
    if not sw:
        return sw
    lengths = np.diff(np.r_[0, sw, K]).astype(float)
    new = rng.dirichlet(lengths / lengths.sum() * (1.0 / max(scale, 1e-3)) * len(lengths))
    cut = np.rint(np.cumsum(new)[:-1] * K).astype(int)
    out = tuple(int(c) for c in cut)
    return out if valid_switches(out, K) else None


def _rank(objective: float, c: Candidate) -> tuple:
    """The search's order of candidates: the objective to 9 significant digits, then the
    candidate itself. Clarabel (while JAX compiles) and the batched solver agree to ~1e-9, so
    ties and near-ties are broken the same way whichever evaluated them: same seed, same
    plan, cold or warm."""
    return (float(f"{objective:.9g}"), c.path, c.sw)


class Evaluator(NamedTuple):
    """A batched evaluator for the search: ``solve(regions)`` on an int (batch, n_assign) array
    returns objective, feasible, x, u like :func:`jaxlns.solve_fixed_batch`, once ``ready`` is
    set (until then the search evaluates with Clarabel)."""

    ready: threading.Event
    solve: Callable[[np.ndarray], Any]


class _Search:
    """The host side of the search: candidate bookkeeping around a batched evaluator."""

    def __init__(self, problem: Problem, batch: int, rng: np.random.Generator,
                 solver_options: dict, time_limit: float | None = None,
                 evaluator: Evaluator | None = None, route: tuple | None = None):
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
        self._line = None  # jaxlns.route.line_graph, built when first asked for
        self._subpaths: dict = {}  # (a, b, alts) -> the shortest region paths from a to b
        self.route = None if route is None else tuple(int(r) for r in route)
        self._opts = dict(solver_options)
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
        elif self.sparse:
            self.ready = threading.Event()  # never set: no compilation, Clarabel throughout
            self._solve_batch = None
        else:
            self.ready = compiled.ready(problem, batch, self._opts, time_limit)
            self._solve_batch = lambda part: compiled.solve_batch(
                self.p, part, self.batch, **self._opts)

    def _evaluate_one(self, a: np.ndarray):
        from jaxlns.qp.reference import solve_fixed

        r = solve_fixed(self.p, a)
        self.qps += 1
        self.clarabel_qps += 1
        return (r.objective, r.x, r.u) if r.status == "optimal" else (np.inf, None, None)

    def evaluate(self, cands: list[Candidate], stop=lambda: False, on_batch=None):
        """Objectives of new candidates (inf where infeasible); already seen ones are skipped.
        Batches are launched until ``stop()`` says the time is up; ``on_batch(results)`` sees
        each batch's results as they come. Returns ``[(objective, candidate, x, u)]`` for the
        feasible ones."""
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
        out = []
        i = 0
        # a second evaluator (STYLE: one way) while JAX compiles, 5-10 s on 2 cores: Clarabel
        # evaluates hundreds of candidates meanwhile (jaxlns.qp.compile_cache)
        while i < len(fresh) and not self.ready.is_set():  # Clarabel until JAX is compiled
            if i > 0 and stop():
                return out
            obj, x, u = self._evaluate_one(arrays[i])
            self.seen[arrays[i].astype(np.int16).tobytes()] = obj
            if np.isfinite(obj):
                out.append((obj, fresh[i], x, u))
                if on_batch is not None:
                    on_batch(out[-1:])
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
        """Regions of the shortest route by length (0 on a map of at most
        :data:`SPARSE_ROUTE_REGIONS` regions, or when start and goal are not joined)."""
        if self.route is not None:
            return len(self.route)
        if self.p.n_regions <= SPARSE_ROUTE_REGIONS:  # no route can be that long
            return 0

        routes = shortest_routes(self.p, 1, self.line_graph())
        return len(routes[0][0]) if routes else 0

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

    def geometric(self, n_routes: int) -> list[Candidate]:
        """The shortest routes by length and alternatives to them (:func:`jaxlns.route.
        shortest_routes`), each timed by its geometry (:func:`jaxlns.route.timed_routes`:
        both speed profiles along the shortest polyline and along the overlaps' centres)."""

        if self.route is not None:
            routes = [self.route]
        else:
            ov = overlap_matrix(self.p)
            routes = []
            for r, _ in shortest_routes(self.p, n_routes, self.line_graph(),
                                        max_regions=self.K):
                short = shortcut(r, ov)
                routes += [r] + ([short] if short != r else [])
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
        changes = self._route_changes(c, others)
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
        p = x[:, : self.p.dim]
        a = to_regions(self.p, c)
        tight = np.zeros(self.p.T)
        for r in set(c.path):
            reg = self.p.regions[r]
            act = (p @ reg.A.T - reg.b > -1e-6).sum(axis=1)
            ent = np.flatnonzero(a == r)
            pts = np.unique(np.r_[ent, ent + 1]) if self.p.safety == "segment" else ent
            tight[pts[pts < self.p.T]] += act[pts[pts < self.p.T]]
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

    def _route_changes(self, c: Candidate, others: list[Candidate]) -> list[Candidate]:
        K, out = self.K, []
        sw = list(c.sw)
        # drop a region whose neighbours overlap
        for i in range(1, len(c.path) - 1):
            if self.G.has_edge(c.path[i - 1], c.path[i + 1]):
                s = sw[: i - 1] + [int(round((sw[i - 1] + sw[i]) / 2))] + sw[i + 1 :]
                out.append(Candidate(c.path[:i] + c.path[i + 1 :], tuple(s)))
        out += self._reroutes(c)
        for o in others:
            out += self._splices(c, o)
        return [n for n in out if valid_switches(n.sw, K) and len(set(n.path)) == len(n.path)]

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

    def _reroutes(self, c: Candidate, span: int = 3, alts: int = 3) -> list[Candidate]:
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

    def _splices(self, c: Candidate, o: Candidate) -> list[Candidate]:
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


@dataclasses.dataclass(frozen=True)
class BatchedLNSOptions(MethodOptions):
    """Options of ``batched-lns`` (keyword arguments of ``jaxlns.solve``); a bad value raises
    :class:`jaxlns.options.OptionError`.

    batch:     candidates per batched call (the batched solver compiles once per batch size)
    paths:     shortest and as many random start→goal region paths in the first sample
    per_path:  switch-time samples per path: its default switch times and ``per_path - 1``
               random jitters of them
    pool:      candidates whose neighbourhoods are searched
    rescue_per_path: switch-time choices per path when nothing near the defaults is feasible
               (0: no rescue candidates)
    warm:      assignments to start from, besides ``regions``
    warm_first: search from the warm starts alone before the global sample
    certify:   run Clarabel and the warm-started MIQP in the time left
    geometric: routes by length timed by their geometry in the first sample (four
               switch-time choices each, :func:`jaxlns.route.timed_routes`; 0: none)
    route:     plan along this region route only (region indices, start region first): the
               search moves switch times alone (timed by the route's geometry, then
               neighbourhood moves of its switches); no MIQP (it would leave the route), the
               plan's bound is the relaxation's of the whole problem
    k_active, rounds, shard: options of the batched solver
               (:class:`jaxlns.qp.batched.BatchOptions`); None leaves its default
    """

    METHOD: ClassVar[str] = "batched-lns"

    batch: int = option(BATCH, check=integer(1))
    paths: int = option(32, check=integer(1))
    per_path: int = option(8, check=integer(1))
    pool: int = option(4, check=integer(1))
    rescue_per_path: int = option(256, check=integer(0))
    warm: tuple = option((), check=assignments)
    warm_first: bool = option(False, check=boolean())
    certify: bool = option(True, check=boolean())
    route: tuple | None = option(None, check=route_check)
    geometric: int = option(4, check=integer(0))
    k_active: int | None = option(None, check=integer(1, none=True), solver=True)
    rounds: int | None = option(None, check=integer(1, none=True), solver=True)
    shard: bool | None = option(None, check=boolean(none=True), solver=True)

    def solver_options(self) -> dict:
        """The batched solver's options that are set (keyword arguments of
        :func:`jaxlns.solve_fixed_batch`; part of the compiled shape's key)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.metadata.get("solver") and getattr(self, f.name) is not None}


def check_route(problem: Problem, route) -> tuple[int, ...]:
    """``route`` validated for ``problem``: region indices, no region twice, at most
    ``n_assign`` of them, the first holding the start and the last the goal, and (segment mode)
    each overlapping the next. Raises :class:`jaxlns.options.OptionError` naming what is
    wrong."""

    r = tuple(int(v) for v in route)

    def bad(what: str):
        raise OptionError(f"batched-lns: route: {what}")

    if any(v < 0 or v >= problem.n_regions for v in r):
        bad(f"regions must lie in 0..{problem.n_regions - 1}")
    if len(set(r)) != len(r):
        bad("visits a region twice")
    if len(r) > problem.n_assign:
        bad(f"{len(r)} regions do not fit the {problem.n_assign} entries of T={problem.T}")
    if r[0] not in start_regions(problem):
        bad(f"region {r[0]} does not hold the start")
    if r[-1] not in goal_regions(problem):
        bad(f"region {r[-1]} does not hold the goal")
    if problem.safety == "segment":
        ov = overlap_matrix(problem)
        for a, b_ in zip(r[:-1], r[1:]):
            if not ov[a, b_]:
                bad(f"regions {a} and {b_} do not overlap (segment safety)")
    return r


def warm_up(problem: Problem, timeout: float = 1800.0) -> list[int]:
    """Compile what batched-lns runs on ``problem``'s shape (its batched solver at
    :data:`BATCH`); the batches compiled. RuntimeError if that takes over ``timeout`` s."""
    if not compiled.wait_compiled(problem, BATCH, timeout=timeout):
        raise RuntimeError(f"the batched solver did not compile in {timeout:g} s")
    return [BATCH]


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """The method: :func:`search` with the batched solver of the problem's own shape."""
    return search(problem, req)


def search(problem: Problem, req: SolveRequest, evaluator: Evaluator | None = None) -> Plan:
    """``req.options``: the fields of :class:`BatchedLNSOptions`; ``evaluator``: the batched
    evaluator to use (default: :func:`jaxlns.solve_fixed_batch` on the problem's shape).

    When no candidate of the global sample and its local search is feasible, switch times far
    from the defaults are tried (:meth:`_Search.rescue`, for at most half the time left), and
    then, with ``certify``, the MIQP searches on its own in the time left: "no_solution" means
    that none was found in the time given, "infeasible" that the MIQP (or, in segment mode, the
    region graph) proved there is none."""
    from jaxlns.qp.reference import solve_fixed

    opts = BatchedLNSOptions.from_options(req.options)
    clock = Clock(req.time_limit)
    # a cheap test when a short region path exists
    proof = infeasible_plan(problem, "batched-lns", interrupted=False, qps_evaluated=0)
    if proof is not None:  # no assignment can be feasible: nothing to search or compile
        return proof
    rng = np.random.default_rng(req.seed)
    pool_n, certify = opts.pool, opts.certify
    route = None if opts.route is None else check_route(problem, opts.route)
    if route is not None:
        certify = False  # the MIQP would leave the route
    finder = _Search(problem, opts.batch, rng, opts.solver_options(), time_limit=req.time_limit,
                    evaluator=evaluator, route=route)
    inc = Incumbent(t0=clock.t0)
    best: list[tuple[float, Candidate]] = []
    bar = Progress(req.progress, "batched-lns", req.time_limit)

    traj: dict[Candidate, np.ndarray] = {}
    inc_rank = None

    def take(results):
        nonlocal best, inc_rank
        for obj, c, x, u in results:
            r = _rank(obj, c)
            if inc_rank is None or r < inc_rank:
                inc.offer(to_regions(problem, c), obj, x, u, force=True)
                inc_rank = r
            best.append((obj, c))
            traj[c] = x
        best = sorted(set(best), key=lambda t: _rank(*t))[: max(8 * pool_n, 32)]
        for c in list(traj):
            if all(c != b for _, b in best):
                del traj[c]
        bar.update(clock.elapsed(), best=inc.objective, QPs=finder.qps)

    # warm starts first: the given assignment, then any ``warm`` ones (the policy method's)
    warm = ([] if req.regions is None else [req.regions]) + list(opts.warm)
    warm = [c for c in map(from_regions, warm) if c is not None]

    def stages():
        """The candidate sets evaluated in turn, each followed by local search: the warm
        starts with every path's default switch times, then random switch-time jitters of
        every path (to diversify); with ``warm_first``, the warm starts alone come first and
        the global sample is drawn only after their local search."""
        first = bool(warm) and opts.warm_first
        if first:
            yield "warm", warm
        geometric = finder.geometric(opts.geometric) if opts.geometric else []
        # the routes by length first: on a map, the plan of the first second
        if finder.large or route is not None:
            yield "routes", ([] if first else warm) + geometric
        defaults, jitters = finder.initial(opts.paths, opts.per_path)
        if finder.large or route is not None:
            yield "global", defaults
        else:
            yield "global", ([] if first else warm) + defaults + geometric
        yield "jitters", jitters
        if not inc.found:  # nothing feasible near the default switch times: look further
            yield "rescue", finder.rescue(opts.paths, opts.rescue_per_path)
    # the search stops when it converges (usually within seconds) or at 70% of the limit,
    # leaving the rest to the MIQP's certification where that rest is long enough for it;
    # else at 95% (certification still runs when the search converges early enough)
    miqp_fits = problem.n_assign * problem.n_regions <= MIQP_MAX_BINARIES
    reserve = certify and miqp_fits and 0.3 * req.time_limit - _LEFT_MARGIN_S >= MIQP_MIN_S
    search_budget = req.time_limit * (0.7 if reserve else 0.95)
    rounds, converged, interrupted = 0, False, False
    stage_log: list[dict] = []  # when each stage began (stats["stages"])

    def pool_now():
        """The best candidate of each of the best few routes: the pool stays diverse. Routes
        whose best costs the same (to 1e-7) are one trajectory under other names (a region
        entered and left at the same waypoint), and count once."""
        pool, routes, costs = [], set(), []
        for obj, c in best:
            if len(pool) == pool_n:
                break
            if c.path in routes or any(abs(obj - o) <= 1e-7 * o for o in costs):
                continue
            pool.append((obj, c))
            routes.add(c.path)
            costs.append(obj)
        return pool

    def slack_descent() -> None:
        """Clarabel's search (:attr:`_Search.sparse`): the best candidate's switches all moved
        within the windows its trajectory allows (:func:`slack_moves`, never uphill), one QP at
        a time, while that improves it."""
        while best and not out_of_time():
            obj, c = best[0]
            moves = finder.slack_moves(c, traj[c])[-3:]  # all switches together
            finder.evaluate(moves, out_of_time, take)
            if not best or best[0][0] >= obj * (1 - 1e-9):
                return

    def local_search() -> bool:
        """Neighbourhood rounds from the pool until no move size improves any pool route;
        True when it converged (rather than ran out of time)."""
        nonlocal rounds
        # Clarabel's search starts close (the geometric timing): small steps; block moves
        steps, si = ([2, 1] if finder.sparse else [8, 4, 2, 1]), 0
        cursor = [0]  # sparse mode: where the switch moves of the next round start
        while clock.elapsed() < search_budget and best:
            pool = pool_now()
            before = {c.path: obj for obj, c in pool}
            if finder.sparse:
                slack_descent()
                pool = pool_now()
                before = {c.path: obj for obj, c in pool}
            neigh = []
            if finder.sparse:
                # one QP at a time, the next round from the first improvement: the moves that
                # change the route first (few, and the large steps on a long route), then the
                # switch moves, from where the last round stopped (a round that starts over at
                # the first switch every time never reaches the last ones)
                changes, moves = [], []
                for _, c in pool:
                    others = [o for _, o in pool if o != c]
                    if finder.route is None:
                        changes += finder._route_changes(c, others)
                    moves += finder.slack_moves(c, traj[c])[::-1] \
                        + finder.pressed_shifts(c, traj[c], steps[si])
                start = cursor[0] % max(1, len(moves))
                top = inc.objective
                for part, rotate in ((changes, False), (moves[start:] + moves[:start], True)):
                    for i in range(0, len(part), SPARSE_CHUNK):
                        finder.evaluate(part[i : i + SPARSE_CHUNK], out_of_time, take)
                        if rotate:
                            cursor[0] = start + i + SPARSE_CHUNK
                        if inc.objective < top * (1 - 1e-9) or out_of_time():
                            break
                    if inc.objective < top * (1 - 1e-9) or out_of_time():
                        break
            else:
                for _, c in pool:
                    others = [o for _, o in pool if o != c]
                    neigh += finder.slack_moves(c, traj[c])
                    neigh += finder.neighbours(c, others, steps[si])
                    neigh += finder.perturb(c, steps[si], n=16)
                finder.evaluate(neigh, out_of_time, take)
            rounds += 1
            after = {c.path: obj for obj, c in pool_now()}
            if any(after.get(r, np.inf) < v * (1 - 1e-9) for r, v in before.items()) \
                    or set(after) != set(before):
                continue
            if si + 1 == len(steps):
                return True
            si += 1
        return False

    try:
        try:
            out_of_time = lambda: clock.elapsed() >= search_budget  # noqa: E731
            # each stage's candidates, then local search from the best: a good plan early
            for i, (name, cands) in enumerate(stages()):
                # the next stage once the search has converged, or while nothing is found
                if i > 0 and not ((converged or not inc.found)
                                  and clock.elapsed() < search_budget):
                    break
                stage_log.append({"stage": name, "start_s": clock.elapsed(), "rounds": rounds,
                                  "qps": finder.qps})
                stop = out_of_time
                if name == "rescue":  # until one is found; half the time left for the MIQP
                    end = min(search_budget, clock.elapsed() + 0.5 * clock.left()) \
                        if certify else search_budget
                    stop = lambda end=end: inc.found or clock.elapsed() >= end  # noqa: E731
                finder.evaluate(cands, stop, take)
                # the incumbent once the stage's candidates are evaluated, before its search
                stage_log[-1]["incumbent"] = inc.objective if inc.found else None
                converged = local_search()
        except KeyboardInterrupt:  # SIGINT/SIGTERM: stop searching, keep the incumbent
            interrupted = True
        stats = {"interrupted": interrupted, "qps_evaluated": finder.qps,
                 "qps_by_clarabel_while_compiling": finder.clarabel_qps, "rounds": rounds,
                 "evaluator": "clarabel" if finder.sparse else "batched",
                 **({"route": list(route)} if route is not None else {}),
                 "search_converged": converged, "search_s": clock.elapsed(),
                 "stages": stage_log,
                 "history": list(inc.history)}
        if inc.found:
            if clock.left() >= CLARABEL_MIN_S:  # else the batched solver's (checked) plan
                exact = solve_fixed(problem, inc.regions)
                if exact.status == "optimal" and exact.objective <= inc.objective * (1 + 1e-9):
                    inc.objective, inc.x, inc.u = exact.objective, exact.x, exact.u
            stats["search_objective"] = inc.objective
        # else the MIQP, not warm-started, searches in the time left
        status, lower, m = "feasible", None, None
        left = clock.left() - _LEFT_MARGIN_S
        if certify and not miqp_fits:
            stats["miqp"] = {"status": "skipped", "reason": f"{problem.n_assign} entries x "
                             f"{problem.n_regions} regions exceed {MIQP_MAX_BINARIES} binaries"}
        if certify and miqp_fits and left >= MIQP_MIN_S and not interrupted:
            bar.update(clock.elapsed(), best=inc.objective, QPs=finder.qps, phase="MIQP")
            try:
                m = solve_miqp(problem, time_limit=left, warm_start=inc.regions)
            except KeyboardInterrupt:
                m = None
                stats["interrupted"] = True
        if m is not None:
            stats["interrupted"] |= bool(m.stats.get("interrupted"))
            stats["miqp"] = {"status": m.status, "objective": m.objective,
                             "lower_bound": m.lower_bound, "gap": m.gap,
                             "nodes": m.stats.get("nodes"), "error": m.stats.get("error"),
                             "mip_gap_target": m.stats.get("mip_gap_target")}
            if m.objective is not None and m.x is not None:
                inc.offer(m.regions, m.objective, m.x, m.u)
            if not inc.found:
                stats["history"] = list(inc.history)
                if m.status == "infeasible":
                    return Plan.empty("batched-lns", "infeasible", stats=stats)
                return Plan.empty("batched-lns", "no_solution", lower_bound=m.lower_bound,
                                  stats=stats)
            if m.lower_bound is not None:
                lower = min(m.lower_bound, inc.objective)
            # "optimal" for the incumbent: the MIQP's proof, re-measured on the incumbent
            target = m.stats.get("mip_gap_target")
            if m.status == "optimal" and target is not None \
                    and gap_proven(inc.objective, lower, float(target)):
                status = "optimal"
        if not inc.found:
            return Plan.empty("batched-lns", "no_solution", stats=stats)
        stats["history"] = list(inc.history)
        if lower is not None:

            stats["gap"] = relative_gap(inc.objective, lower)
        return Plan.found("batched-lns", inc.objective, inc.regions, inc.x, inc.u, status=status,
                          lower_bound=lower, stats=stats)
    finally:
        bar.close()


solve.options = BatchedLNSOptions.names()  # the names jaxlns.solve knows (it warns about others)

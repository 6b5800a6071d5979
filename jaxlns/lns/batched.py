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
from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from jaxlns.assignment import Candidate, from_regions, to_regions
from jaxlns.graph import goal_regions, overlap_matrix, start_regions
from jaxlns.infeasibility import infeasible_plan
from jaxlns.lns import windows
from jaxlns.lns.candidates import (
    BLOCKS,
    SPARSE_CHUNK,
    SPARSE_ROUTE_REGIONS,
    CandidateSearch,
    Evaluator,
    shortest_route_regions,
)
from jaxlns.lns.incumbent import Clock, Incumbent, Progress
from jaxlns.miqp import solve_miqp
from jaxlns.options import MethodOptions, OptionError, assignments, boolean, integer, option
from jaxlns.options import route as route_check
from jaxlns.plan import Plan, gap_proven, relative_gap
from jaxlns.problem import Problem
from jaxlns.qp import boxes, compiled

if TYPE_CHECKING:
    from jaxlns.options import SolveRequest


#: the MIQP's certification runs when at least this many seconds are left after the search
MIQP_MIN_S = 2.0
#: the batch of batched-lns's evaluations on the batched solver (option ``batch``)
BATCH = 64
_LEFT_MARGIN_S = 0.3  # kept back from the MIQP's limit (its child's start-up and exit)
#: the incumbent is re-solved by Clarabel when this many seconds are left (30-40 ms at T=100)
CLARABEL_MIN_S = 0.1
#: the MIQP's certification runs on models of at most this many binaries (entries times
#: regions): cvxpy and SCIP take minutes to build larger ones
MIQP_MAX_BINARIES = 40_000


def _rank(objective: float, c: Candidate) -> tuple:
    """The search's order of candidates: the objective to 9 significant digits, then the
    candidate itself. Clarabel (while JAX compiles) and the batched solver agree to ~1e-9, so
    ties and near-ties are broken the same way whichever evaluated them: same seed, same
    plan, cold or warm."""
    return (float(f"{objective:.9g}"), c.path, c.sw)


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
    box_ipm:   on a box map, routes longer than the batched solver's active set holds are
               evaluated by the interior-point solver of :mod:`jaxlns.qp.ipm`, batches of
               :data:`jaxlns.qp.boxes.BATCH` (False: by Clarabel, one at a time)
    windows:   with ``box_ipm``, on such a route of ``T`` >= 144, the local moves are solved
               on windows of the trajectory first (:mod:`jaxlns.lns.windows`)
    k_active, rounds, shard: options of the batched solver
               (:class:`jaxlns.qp.batched.BatchOptions`); None leaves its default
    buckets:   the batched solver pads T to its bucket (``BatchOptions.buckets``: the same QPs;
               one compilation, in this process and in the persistent cache, serves every T
               of a bucket); False: the problem's own T, compiled for it alone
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
    box_ipm: bool = option(True, check=boolean())
    windows: bool = option(True, check=boolean())
    k_active: int | None = option(None, check=integer(1, none=True), solver=True)
    rounds: int | None = option(None, check=integer(1, none=True), solver=True)
    shard: bool | None = option(None, check=boolean(none=True), solver=True)
    buckets: bool = option(compiled.SEARCH_OPTIONS["buckets"], check=boolean(), solver=True)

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
    :data:`BATCH`, with its default solver options: T in its bucket; on a box map whose
    route is longer than that solver's active set holds, the interior-point solver the
    search evaluates it with instead, and its windows from ``T`` >=
    :data:`jaxlns.lns.windows.MIN_T`); the batches compiled. RuntimeError if that takes over
    ``timeout`` s."""
    # (decided as CandidateSearch decides, without its constructor, which would start a
    # compilation of its own)
    if shortest_route_regions(problem) > SPARSE_ROUTE_REGIONS:
        if boxes.world_boxes(problem) is None:  # Clarabel evaluates: nothing compiles
            return []
        from jaxlns.qp import ipm  # JAX

        solver = ipm.BoxSolver(problem, batch=min(BATCH, boxes.BATCH))
        events = [ipm.ready(solver)] + ([ipm.ready(solver, window=windows.WINDOW)]
                                        if problem.T >= windows.MIN_T else [])
        if not all(e.wait(timeout) for e in events):
            raise RuntimeError(f"the interior-point solver did not compile in {timeout:g} s")
        return [solver.batch]
    if not compiled.wait_compiled(problem, BATCH, timeout=timeout,
                                  **BatchedLNSOptions().solver_options()):
        raise RuntimeError(f"the batched solver did not compile in {timeout:g} s")
    return [BATCH]


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """The method: :func:`search` with the batched solver of the problem's own shape."""
    return search(problem, req)


def search(problem: Problem, req: SolveRequest, evaluator: Evaluator | None = None,
           until: Callable[[], bool] | None = None) -> Plan:
    """``req.options``: the fields of :class:`BatchedLNSOptions`; ``evaluator``: the batched
    evaluator to use (default: :func:`jaxlns.solve_fixed_batch` on the problem's shape);
    ``until``: once it returns True and a plan is found, the search ends as at its time limit
    (bnb ends its first incumbent's search when its node solver is ready).

    Three phases: :func:`global_search` (each stage's candidates, each followed by
    :func:`local_search`), then :func:`certify` (Clarabel re-solves the incumbent, the MIQP
    runs in the time left). When no candidate of the global sample and its local search is
    feasible, switch times far from the defaults are tried (:meth:`CandidateSearch.rescue`,
    for at most half the time left), and then, with ``certify``, the MIQP searches on its own
    in the time left: "no_solution" means that none was found in the time given,
    "infeasible" that the MIQP (or, in segment mode, the region graph) proved there is none."""
    opts = BatchedLNSOptions.from_options(req.options)
    clock = Clock(req.time_limit)
    # a cheap test when a short region path exists
    proof = infeasible_plan(problem, "batched-lns", interrupted=False, qps_evaluated=0)
    if proof is not None:  # no assignment can be feasible: nothing to search or compile
        return proof
    route = None if opts.route is None else check_route(problem, opts.route)
    certify_ = opts.certify and route is None  # the MIQP would leave the route
    finder = CandidateSearch(problem, opts.batch, np.random.default_rng(req.seed),
                             opts.solver_options(), time_limit=req.time_limit,
                             evaluator=evaluator, route=route, box_ipm=opts.box_ipm,
                             windows=opts.windows)
    # the search stops when it converges (usually within seconds) or at 70% of the limit,
    # leaving the rest to the MIQP's certification where that rest is long enough for it;
    # else at 95% (certification still runs when the search converges early enough)
    miqp_fits = problem.n_assign * problem.n_regions <= MIQP_MAX_BINARIES
    reserve = certify_ and miqp_fits and 0.3 * req.time_limit - _LEFT_MARGIN_S >= MIQP_MIN_S
    state = SearchState(problem, finder, clock, Incumbent(t0=clock.t0),
                        Progress(req.progress, "batched-lns", req.time_limit), pool_n=opts.pool,
                        budget=req.time_limit * (0.7 if reserve else 0.95), until=until)
    # warm starts first: the given assignment, then any ``warm`` ones (the policy method's)
    warm = ([] if req.regions is None else [req.regions]) + list(opts.warm)
    warm = [c for c in map(from_regions, warm) if c is not None]
    try:
        stats = global_search(state, stages(state, opts, warm), certify_)
        return certify(state, stats, certify_ and miqp_fits, certify_ and not miqp_fits)
    finally:
        state.bar.close()


@dataclasses.dataclass
class SearchState:
    """What the phases of one search share: the candidates, the best found so far (ranked by
    :func:`_rank`) with their trajectories, the incumbent, the clock and the search's time
    budget (seconds from the start)."""

    problem: Problem
    finder: CandidateSearch
    clock: Clock
    inc: Incumbent
    bar: Progress
    pool_n: int
    budget: float
    best: list = dataclasses.field(default_factory=list)  # [(objective, Candidate)], best first
    traj: dict = dataclasses.field(default_factory=dict)  # Candidate -> its trajectory x
    ctrl: dict = dataclasses.field(default_factory=dict)  # Candidate -> its controls u
    inc_rank: tuple | None = None
    rounds: int = 0
    until: Callable[[], bool] | None = None  # an end besides the budget, once a plan is found

    def out_of_time(self) -> bool:
        return self.clock.elapsed() >= self.budget or (
            self.until is not None and self.inc.found and self.until())

    def take(self, results) -> None:
        """Record a batch of results ``[(objective, candidate, x, u)]``: the incumbent, the
        best few (8 per pool slot, at least 32) and their trajectories; a candidate recorded
        twice (a window move's upper bound, its exact optimum) keeps its better one."""
        known = {c: o for o, c in self.best}
        for obj, c, x, u in results:
            r = _rank(obj, c)
            if self.inc_rank is None or r < self.inc_rank:
                self.inc.offer(to_regions(self.problem, c), obj, x, u, force=True)
                self.inc_rank = r
            if c in known and known[c] <= obj:
                continue
            known[c] = obj
            self.traj[c], self.ctrl[c] = x, u
        self.best = sorted(((o, c) for c, o in known.items()),
                           key=lambda t: _rank(*t))[: max(8 * self.pool_n, 32)]
        kept = {c for _, c in self.best}
        for c in list(self.traj):
            if c not in kept:
                del self.traj[c], self.ctrl[c]
        self.bar.update(self.clock.elapsed(), best=self.inc.objective, QPs=self.finder.qps)

    def evaluate(self, cands: list[Candidate], stop=None) -> None:
        self.finder.evaluate(cands, stop or self.out_of_time, self.take)

    def search_apart(self, cands: list[Candidate], stop) -> None:
        """Evaluate ``cands`` and run :func:`local_search` from them alone, then rank them
        with the rest: routes whose geometric timing is worse than the best few of the
        search so far would never enter its pool, however good they become once timed."""
        kept, kept_traj, kept_ctrl = self.best, self.traj, self.ctrl
        self.best, self.traj, self.ctrl = [], {}, {}
        try:
            self.evaluate(cands, stop)
            local_search(self)
        finally:  # rank the union (take keeps the best few and their trajectories)
            self.best = kept + self.best
            self.traj, self.ctrl = {**kept_traj, **self.traj}, {**kept_ctrl, **self.ctrl}
            self.take([])

    def pool(self) -> list[tuple[float, Candidate]]:
        """The best candidate of each of the best few routes: the pool stays diverse. Routes
        whose best costs the same (to 1e-7) are one trajectory under other names (a region
        entered and left at the same waypoint), and count once."""
        pool, routes, costs = [], set(), []
        for obj, c in self.best:
            if len(pool) == self.pool_n:
                break
            if c.path in routes or any(abs(obj - o) <= 1e-7 * o for o in costs):
                continue
            pool.append((obj, c))
            routes.add(c.path)
            costs.append(obj)
        return pool


def stages(state: SearchState, opts: BatchedLNSOptions, warm: list[Candidate]):
    """The candidate sets evaluated in turn, each followed by local search: the warm starts
    with every path's default switch times, then random switch-time jitters of every path (to
    diversify); with ``warm_first``, the warm starts alone come first and the global sample
    is drawn only after their local search. On a large map the routes by length come first,
    then Fast Path Planning's refined routes (:meth:`CandidateSearch.refined`). Yields
    ``(name, candidates)``."""
    finder = state.finder
    first = bool(warm) and opts.warm_first
    if first:
        yield "warm", warm
    geometric = finder.geometric(opts.geometric) if opts.geometric else []
    # the routes by length first: on a map, the plan of the first second
    if finder.large or finder.route is not None:
        yield "routes", ([] if first else warm) + geometric
    if finder.large and finder.route is None and opts.geometric and not state.out_of_time():
        # Fast Path Planning's routes (CandidateSearch.refined), once those converged (a
        # search out of time stops at the next stage: their geometry is not computed)
        refined = finder.refined(opts.geometric, stop=state.out_of_time)
        if refined:
            yield "refined", refined
    if state.out_of_time():  # the sample below takes a second to draw on a large map
        return
    defaults, jitters = finder.initial(opts.paths, opts.per_path)
    if finder.large or finder.route is not None:
        yield "global", defaults
    else:
        yield "global", ([] if first else warm) + defaults + geometric
    yield "jitters", jitters
    if not state.inc.found:  # nothing feasible near the default switch times: look further
        yield "rescue", finder.rescue(opts.paths, opts.rescue_per_path)


def global_search(state: SearchState, stage_sets, certify_: bool) -> dict:
    """The search phase: each stage's candidates (:func:`stages`), then :func:`local_search`
    from the best; the next stage once the search has converged, or while nothing is found.
    The rescue stage runs until a candidate is found, for at most half the time left when the
    MIQP follows. Ctrl-C (SIGINT/SIGTERM) stops it, keeping the incumbent. The stats."""
    clock, inc, finder = state.clock, state.inc, state.finder
    converged, interrupted = False, False
    stage_log: list[dict] = []  # when each stage began (stats["stages"])
    try:
        for i, (name, cands) in enumerate(stage_sets):
            if i > 0 and not ((converged or not inc.found) and not state.out_of_time()):
                break
            stage_log.append({"stage": name, "start_s": clock.elapsed(), "rounds": state.rounds,
                              "qps": finder.qps})
            stop = state.out_of_time
            if name == "rescue":  # until one is found; half the time left for the MIQP
                end = min(state.budget, clock.elapsed() + 0.5 * clock.left()) \
                    if certify_ else state.budget
                stop = lambda end=end: inc.found or clock.elapsed() >= end  # noqa: E731
            if name == "refined":  # new routes timed by geometry alone: searched apart
                state.search_apart(cands, stop)
            else:
                state.evaluate(cands, stop)
            # the incumbent once the stage's candidates are evaluated, before its search
            stage_log[-1]["incumbent"] = inc.objective if inc.found else None
            converged = local_search(state)
    except KeyboardInterrupt:
        interrupted = True
    return {"interrupted": interrupted, "qps_evaluated": finder.qps,
            "window_qps": finder.window_qps,
            "qps_by_clarabel_while_compiling": finder.clarabel_qps, "rounds": state.rounds,
            "evaluator": ("box-ipm" if finder.ready.is_set() else "clarabel")
            if finder.sparse else "batched",
            **({"route": list(finder.route)} if finder.route is not None else {}),
            "search_converged": converged, "search_s": clock.elapsed(), "stages": stage_log,
            "history": list(inc.history)}


def local_search(state: SearchState) -> bool:
    """Neighbourhood rounds from the pool until no move size improves any pool route; True
    when it converged (rather than ran out of time)."""
    finder = state.finder
    # Clarabel's search starts close (the geometric timing): small steps; block moves
    steps, si = ([2, 1] if finder.sparse else [8, 4, 2, 1]), 0
    cursor = [0]  # sparse mode: where the switch moves of the next round start
    while not state.out_of_time() and state.best:
        if finder.sparse:
            _window_descent(state)
            _slack_descent(state)
        before = {c.path: obj for obj, c in state.pool()}
        if finder.sparse:
            _sparse_round(state, steps[si], cursor)
        else:
            _batched_round(state, steps[si])
        state.rounds += 1
        after = {c.path: obj for obj, c in state.pool()}
        if any(after.get(r, np.inf) < v * (1 - 1e-9) for r, v in before.items()) \
                or set(after) != set(before):
            continue
        if si + 1 == len(steps):
            return True
        si += 1
    return False


def _batched_round(state: SearchState, step: int) -> None:
    """One round on the batched solver: every pool candidate's slack moves, neighbours
    (:meth:`CandidateSearch.neighbours`) and random perturbations, evaluated together."""
    finder, pool, neigh = state.finder, state.pool(), []
    for _, c in pool:
        others = [o for _, o in pool if o != c]
        neigh += finder.slack_moves(c, state.traj[c])
        neigh += finder.neighbours(c, others, step)
        neigh += finder.perturb(c, step, n=16)
    state.evaluate(neigh)


def _sparse_round(state: SearchState, step: int, cursor: list[int]) -> None:
    """One round with Clarabel (:attr:`CandidateSearch.sparse`), one QP at a time, ending at
    the first improvement: the moves that change the route first (few, and the large steps on
    a long route), then the switch moves from where the last round stopped (``cursor``; a
    round that starts over at the first switch every time never reaches the last ones)."""
    finder, pool, inc = state.finder, state.pool(), state.inc
    changes, moves = [], []
    for _, c in pool:
        others = [o for _, o in pool if o != c]
        if finder.route is None:
            changes += finder.route_changes(c, others)
        moves += finder.slack_moves(c, state.traj[c])[::-1] \
            + finder.pressed_shifts(c, state.traj[c], step)
    start = cursor[0] % max(1, len(moves))
    top = inc.objective
    base_obj, base = pool[0] if pool else (np.inf, None)
    for part, rotate in ((changes, False), (moves[start:] + moves[:start], True)):
        chunk = finder.chunk
        batched = chunk > SPARSE_CHUNK
        if batched:  # a batched evaluator: chunks of new candidates fill it
            part = finder.fresh(part)
        for i in range(0, len(part), chunk):
            state.evaluate(part[i : i + chunk])
            if rotate:
                cursor[0] = start + i + chunk
            if inc.objective < top * (1 - 1e-9) or state.out_of_time():
                if rotate and batched and base is not None:
                    _merge(state, base_obj, base, part[: i + chunk])
                break
        if inc.objective < top * (1 - 1e-9) or state.out_of_time():
            break


def _merge(state: SearchState, base_obj: float, base: Candidate, moves: list) -> None:
    """The improving switch moves of ``base`` among ``moves`` (evaluated) applied together,
    the best first, each kept apart from the others by at least one untouched switch (far
    apart, the timing of one corner barely changes another's): one candidate that takes the
    gains of a whole batch of single moves at once."""
    finder = state.finder
    sw0 = np.array(base.sw, int)
    gains = []
    for n in moves:
        if n.path != base.path or len(n.sw) != len(sw0):
            continue
        obj = finder.objective_of(n)
        if obj is None or not obj < base_obj * (1 - 1e-9):
            continue
        d = np.array(n.sw, int) - sw0
        gains.append((base_obj - obj, np.flatnonzero(d), d))
    if len(gains) < 2:
        return
    taken = np.zeros(len(sw0), bool)
    total = np.zeros(len(sw0), int)
    merged = 0
    for _, J, d in sorted(gains, key=lambda g: -g[0]):
        if taken[max(J.min() - 1, 0) : J.max() + 2].any():
            continue
        taken[J] = True
        total += d
        merged += 1
    if merged >= 2:
        state.evaluate([Candidate(base.path, tuple(int(v) for v in sw0 + total))])


def _window_descent(state: SearchState) -> None:
    """A long route's window moves (:mod:`jaxlns.lns.windows`, once compiled): from the best
    candidate, its switches shifted by 1 and 2 (alone, in pairs and blocks; those under most
    pressure first), its slack moves and, off a fixed route, its route changes, each solved
    on a window around its change; each sweep's improving moves that fit side by side are
    taken together, recorded with the energy of the trajectory they compose (an upper bound
    on the assignment's optimum), until a sweep finds none; then the best is solved whole
    (its optimum lies below what the windows composed, often by tenths of a percent) and,
    when that moved it, the sweeps go on from there."""
    finder, p = state.finder, state.problem
    search = finder.windows
    while search is not None and state.best and not state.out_of_time():
        obj, c = state.best[0]
        x, u = state.traj[c], state.ctrl[c]
        base = to_regions(p, c)
        moves = windows.shift_windows(p, c.path, c.sw, finder.pressure(c, x, 2),
                                      blocks=(1, 2) + BLOCKS)
        others = finder.slack_moves(c, x) + (finder.route_changes(c, [])
                                             if finder.route is None else [])
        moves += windows.assignment_windows(
            p, base, [to_regions(p, n) for n in finder.fresh(others)])
        found = search.improving(x, u, moves, state.out_of_time)
        if not found:
            if finder.exact(c):
                return
            state.evaluate([c])  # its optimum: Clarabel, one QP
            continue
        a, x, u, _ = windows.compose(p, base, x, u, found,
                                     valid=lambda a: from_regions(a) is not None)
        new, value = from_regions(a), float(windows.energy(p, u).sum())
        if new is None or finder.objective_of(new) is not None or not value < obj * (1 - 1e-9):
            return
        finder.record(new, value)
        state.take([(value, new, x, u)])


def _slack_descent(state: SearchState) -> None:
    """Clarabel's search (:attr:`CandidateSearch.sparse`): the best candidate's switches all
    moved within the windows its trajectory allows (:func:`slack_moves`, never uphill), one QP
    at a time, while that improves it."""
    while state.best and not state.out_of_time():
        obj, c = state.best[0]
        moves = state.finder.slack_moves(c, state.traj[c])
        # all switches together; a batched evaluator's batch takes the single moves too
        moves = moves[-3:] if state.finder.chunk <= SPARSE_CHUNK else moves[-state.finder.chunk:]
        state.evaluate(moves)
        if not state.best or state.best[0][0] >= obj * (1 - 1e-9):
            return


def certify(state: SearchState, stats: dict, run_miqp: bool, too_large: bool) -> Plan:
    """The certification phase: Clarabel re-solves the incumbent exactly (when
    :data:`CLARABEL_MIN_S` are left), then with ``run_miqp`` the MIQP, warm-started from it,
    runs in the time left (when :data:`MIQP_MIN_S` are) and gives the plan's lower bound; its
    proven optimum makes the status "optimal", a better incumbent replaces the plan. Without
    an incumbent the MIQP searches alone and may prove the problem infeasible. ``too_large``:
    the MIQP was asked for but its model exceeds :data:`MIQP_MAX_BINARIES`."""
    from jaxlns.qp.reference import solve_fixed  # cvxpy: seconds to import

    problem, clock, inc = state.problem, state.clock, state.inc
    if inc.found:
        if clock.left() >= CLARABEL_MIN_S:  # else the batched solver's (checked) plan
            exact = solve_fixed(problem, inc.regions)
            if exact.status == "optimal" and exact.objective <= inc.objective * (1 + 1e-9):
                inc.objective, inc.x, inc.u = exact.objective, exact.x, exact.u
        stats["search_objective"] = inc.objective
    # else the MIQP, not warm-started, searches in the time left
    status, lower, m = "feasible", None, None
    left = clock.left() - _LEFT_MARGIN_S
    if too_large:
        stats["miqp"] = {"status": "skipped", "reason": f"{problem.n_assign} entries x "
                         f"{problem.n_regions} regions exceed {MIQP_MAX_BINARIES} binaries"}
    if run_miqp and left >= MIQP_MIN_S and not stats["interrupted"]:
        state.bar.update(clock.elapsed(), best=inc.objective, QPs=state.finder.qps,
                         phase="MIQP")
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


solve.options = BatchedLNSOptions.names()  # the names jaxlns.solve knows (it warns about others)

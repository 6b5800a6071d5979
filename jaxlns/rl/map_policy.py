"""A policy trained on one map (:class:`MapPolicy`) and its fast queries.

:meth:`MapPolicy.plan` answers a query of its map: the policy's best routes by a beam search
over the route MDP's factored actions (:func:`jaxlns.rl.beam.beam`: the likeliest region at
each step, each region's likeliest switch time and its two runners-up), then around each route
small moves of its switch times (the runners-up, ±1, ±2, ...; the cost is flat wherever the
trajectory crosses the overlap of two regions, so a switch time near the label's is often
exact); ahead of them the query's own shortest region routes by length, timed along their
polylines (:meth:`MapPolicy.routes`), and beside them the **strategy library**'s candidates
(:class:`jaxlns.rl.strategies.Library`: the whole assignments of the training queries nearest
to the query by start/goal distance, each label also reversed in time (``both_ways``), their
switch times moved to the query by ``retime_rows``), the two kinds interleaved (``merge``),
as many as the time left
allows (the batch size fitted to it, :meth:`jaxlns.rl.map.MapSolver.fit`), all solved by ONE
batched QP call. When the time limit admits the smallest batch but not the beam search before
it, or a larger batch without the beam than with it that the library's strategies fill, the
beam is skipped and the library alone answers (and when none of its strategies is valid, the
beam's candidates follow in a second call, if one fits after the beam search). The beam's time,
like each batch size's, is a running estimate that follows the machine's load, moved back
toward its compile-time measure while it is skipped. Then, while a
call fits, calls around the best so far: the switch times its trajectory already allows
(batched-lns's never-uphill slack moves) and its switches moved by ±1, ±2, ...
(:meth:`MapPolicy._moves`); with more time still, batched-lns continues from the best proposals
after one such call. A plan is
returned only when the batched solver's SPEC §1 check passed (and ``jaxlns.solve`` checks it
again); with none in time the answer is ``no_solution``.

Checkpoints: one msgpack file, ``jaxlns.map-policy/1`` (:mod:`jaxlns.rl.map_checkpoint`), holding
the parameters, observation statistics, the strategy library (absent from older files: an
empty library) and a JSON header with the map itself (so the policy needs no other file) and
its fingerprint.

One module beyond 500 lines because it is one concept, how a query's time limit is spent (the
fast path's scheduler and its cold path); what it schedules lives in :mod:`jaxlns.rl.beam`,
:mod:`jaxlns.rl.strategies` and :mod:`jaxlns.rl.map_checkpoint`.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import NamedTuple

import numpy as np

from jaxlns.assignment import (
    default_assignment,
    from_regions,
    pad_rows,
    slack_moves,
    to_regions,
)
from jaxlns.bound import plan_bound
from jaxlns.graph import path_to_assignment, region_graph
from jaxlns.lns.batched import solve as batched_lns
from jaxlns.lns.candidates import RouteChanges
from jaxlns.lns.incumbent import Clock
from jaxlns.options import SolveRequest
from jaxlns.plan import Plan, check_plan
from jaxlns.problem import FORMAT, Problem, problem_from_dict
from jaxlns.qp import compile_cache
from jaxlns.rl import learning, route_mdp
from jaxlns.rl.beam import Beam, beam, candidates
from jaxlns.rl.map import MapGeometry, MapSolver, map_fingerprint, map_mismatch
from jaxlns.rl.networks import Norm
from jaxlns.rl.strategies import (
    BEAM,
    LIBRARY,
    ROUTES,
    ROW_HASH,
    SOURCES,
    Library,
    both_ways,
    first_of_each,
    merge,
    nearest,
    put_first,
    region_paths,
    switch_moves,
    switch_table,
)
from jaxlns.rl.train import PolicyError
from jaxlns.route import PROFILES, switch_times

#: beam width of the route search
WIDTH = 6
#: seconds a plan's check and lower bound take after the method returns (jaxlns.solve), at
#: least; measured per map by :meth:`MapPolicy.compile`
FINISH_S = 0.0005
#: seconds the host takes to build the first batch (the library's nearest strategies, the
#: beam's switch moves, their merge; the library's alone when the beam is skipped), at least;
#: measured per map by :meth:`MapPolicy.compile`
HOST_S = 0.0005
#: seconds the host takes to build a call around the best (:meth:`MapPolicy._moves`), at
#: first; a running estimate after each such call
MOVES_S = 0.001
#: time left after the fast path from which batched-lns continues from its proposals
REFINE_AFTER_S = 0.25
#: the background compilation's nice increment (Linux: per thread, inherited by the threads it
#: starts), so that the queries it runs beside keep their time
COMPILE_NICE = 10
#: the interpreter's switch interval (s) while the fast path compiles in the background
COMPILE_SWITCH_S = 0.0005
#: while the fast path compiles: the library's nearest strategies Clarabel may solve, at most
COLD_CANDIDATES = 8
#: while the fast path compiles: seconds of one Clarabel solve assumed before the first is
#: timed (a running estimate after it)
CLARABEL_S = 0.02


class Proposal(NamedTuple):
    """The best candidate of one batched call: its objective, assignment (K,), trajectory
    ``x`` (T, nx) and ``u`` (T, nu), and its index in the call's candidates."""

    objective: float
    regions: np.ndarray
    x: np.ndarray
    u: np.ndarray
    index: int


class MapPolicy:
    """A policy trained on one map: ``jaxlns.rl.load_policy(CKPT)`` returns one for a map
    checkpoint; ``jaxlns.solve(query, "policy", policy=pol, time_limit=0.02)`` plans with it
    (:meth:`plan`). The map's geometry is built at load; the batched QP solver and the beam
    search compile on first use or ahead, by :meth:`compile` (``jaxlns.compile(problem,
    policy=pol)``)."""

    def __init__(self, params: dict, norm: Norm, cfg: learning.TrainConfig, meta: dict,
                 source: str = "<policy>", library: Library | None = None):
        self.params, self.norm, self.cfg, self.meta, self.source = params, norm, cfg, meta, \
            source
        self.map = meta["map"]
        self.fingerprint = meta["fingerprint"]
        anchor = meta["anchor"]
        self.problem: Problem = problem_from_dict(dict(self.map, format=FORMAT, **anchor),
                                                  source=source)
        self.geo = MapGeometry.of(self.problem)
        self._paths = region_paths(self.geo.adj, self.geo.centres, self.geo.points)
        self._changes = RouteChanges(region_graph(self.problem), self.geo.K)
        #: the calls around the best also change its route, as batched-lns's moves do (a
        #: region dropped, a few re-routed: :class:`jaxlns.lns.candidates.RouteChanges`)
        self.route_changes = True
        self.geo.successors()  # what a query's routes follow, built before the first query
        self._solver: MapSolver | None = None
        self.rcfg = route_mdp.RouteConfig(N=self.geo.n, K=self.geo.K, L=int(meta["L"]),
                                          d=self.geo.d)
        self.shared = route_mdp.shared_of(self.geo, None)
        self.seconds = {"beam": None, "finish": FINISH_S, "host": HOST_S,
                        "host_library": HOST_S, "moves": MOVES_S}
        self._beam_measured: float | None = None  # the beam's seconds as compile measured
        self.library = library if library is not None else Library.empty(self.geo.d,
                                                                          self.geo.K)
        self._state_lock = threading.Lock()  # guards _compiling (held for microseconds)
        self._run_lock = threading.Lock()  # held while compile runs
        self._solver_lock = threading.Lock()  # held while the solver's data are prepared
        self._compiling: threading.Thread | None = None
        self.compiled = False  # the fast path compiled and timed (:meth:`compile`)
        self.compile_error: str | None = None  # why a background compilation failed

    @property
    def library(self) -> Library:
        """The strategy library (:class:`Library`; empty for a checkpoint without one)."""
        return self._library

    @library.setter
    def library(self, lib: Library) -> None:
        lib = Library(np.asarray(lib.features, np.float32), np.asarray(lib.assignment, np.int16),
                      None if lib.positions is None else np.asarray(lib.positions, np.float32))
        self._library = lib
        self._search = both_ways(lib, self.geo.d)
        a = self._search.assignment
        self._lib_hash = a.astype(np.int64) @ ROW_HASH[: a.shape[1]]
        self._lib_distinct = len(np.unique(self._lib_hash))
        self._switches = None if lib.positions is None or not lib.n else \
            switch_table(a, self._search.positions)

    def nearest(self, problem: Problem, k: int) -> np.ndarray:
        """The library's candidates for ``problem``: at most ``k`` distinct assignments of the
        nearest training queries, each label also as its reverse (:func:`both_ways`),
        nearest first, their routes grafted onto the query's start and goal regions where
        they begin or end elsewhere and retimed to the query (:func:`nearest`)."""
        d = self.geo.d
        ends = (self.geo.inside(problem.x0[:d]), self.geo.inside(problem.xf[:d]), self._paths)
        return nearest(self._search, self._lib_hash, problem.x0, problem.xf, k, d,
                       self._switches, ends)

    def routes(self, problem: Problem, n: int) -> np.ndarray:
        """The query's own ``n`` shortest region routes by length (:meth:`MapGeometry.routes`,
        on the map's precomputed line-graph distances), each with the switch times of both
        speed profiles along its polyline (:func:`jaxlns.route.switch_times`): ``(m, K)``
        assignments, m <= 2n. What a strategy library far from the query lacks: a route of
        its own (batched-lns's global stage starts from the same)."""
        rows = []
        for route, pts in self.geo.routes(problem.x0, problem.xf, n):
            for prof in PROFILES:
                sw = switch_times(problem, route, pts, prof)
                rows.append(path_to_assignment(problem, route, sw))
        return first_of_each(np.array(rows)) if rows else np.zeros((0, self.rcfg.K), int)

    def first_candidates(self, problem: Problem, k: int, b: Beam | None):
        """The first call's candidates, at most ``k``: the query's shortest routes
        (:meth:`routes`, one per 16 of the batch, at least one), then the library's
        (:meth:`nearest`) and the beam's (``b``, when it ran) interleaved (:func:`merge`).
        ``(candidates (m, K), source (m,))``."""
        lib_c = self.nearest(problem, k)
        beam_c = candidates(b, k, self.rcfg.K) if b is not None else \
            np.zeros((0, self.rcfg.K), int)
        cands, src = merge(lib_c, beam_c, k)
        return put_first(self.routes(problem, max(1, k // 16)), cands, src, k)

    # -- set-up ------------------------------------------------------------------------------
    @property
    def solver(self) -> MapSolver:
        with self._solver_lock:  # one solver, whichever thread asks first
            if self._solver is None:
                self._solver = MapSolver(self.problem)
            return self._solver

    def check(self, problem: Problem) -> None:
        """Raise :class:`PolicyError` naming the field when ``problem`` is not a query of the
        policy's map."""
        if map_fingerprint(problem) == self.fingerprint:
            return
        field = map_mismatch(self.map, problem) or "map"
        raise PolicyError(self.source, "map", f"the policy was trained on another map: the "
                          f"problem's {field!r} differs (a map policy answers queries of its "
                          f"own map: new x0/xf only)")

    def warm_up(self, problem: Problem) -> None:
        """:meth:`compile` (every query of the map runs the same shapes)."""
        del problem
        self.compile()

    def answer(self, problem: Problem, req, opts, lns: dict, clock) -> Plan:
        """The policy method's plan (:class:`jaxlns.rl.policy.Policy`): :meth:`plan`, the
        family policy's ``samples`` ignored."""
        return self.plan(problem, req.time_limit, clock=clock, refine=opts.refine,
                         seed=req.seed, progress=req.progress, lns_options=lns)

    def compile_in_background(self) -> bool:
        """Start :meth:`compile` in a background thread, unless it has run or is running; True
        when it started one. Until it is done, :meth:`plan` answers from the strategy library
        with Clarabel (or batched-lns, given the time), and each batch size is used as soon
        as it is compiled. Not in a process that exits after one solve (the CLI): there the
        compilation would outlast the query, and the persistent cache serves the next run."""
        if compile_cache.EXITS_AFTER_SOLVE:
            return False
        with self._state_lock:
            if self.compiled or self._compiling is not None:
                return False
            # not a daemon: a daemon thread inside XLA at interpreter exit aborts the process
            self._compiling = threading.Thread(target=self._compile_quietly,
                                               name="map-policy-compile", daemon=False)
            self._compiling.start()
        return True

    def _compile_quietly(self) -> None:
        try:  # below the queries' priority: the cold path's Clarabel keeps its core
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), COMPILE_NICE)
        except (AttributeError, OSError):  # not Linux, or not allowed: the same priority
            pass
        # JAX's tracing holds the GIL: a query's thread waits at most this long for it
        # (the interpreter's default is 5 ms), until the compilation is done
        interval = sys.getswitchinterval()
        sys.setswitchinterval(min(interval, COMPILE_SWITCH_S))
        try:
            self.compile()
        except Exception as e:  # noqa: BLE001 - the cold path keeps answering; said in stats
            self.compile_error = f"{type(e).__name__}: {e}"
        finally:
            sys.setswitchinterval(interval)

    def compile(self) -> None:
        """Compile and time everything the fast path runs: the beam search, the batched QP
        solver at every ladder size, the host's building of the first batch, the plan's
        check and bound. Once per policy: a later call (or one while
        :meth:`compile_in_background` runs) waits for the first."""
        with self._state_lock:
            running = self._compiling
        if running is not None and running is not threading.current_thread():
            running.join()
        with self._run_lock:
            if not self.compiled:
                self._compile()
                self.compiled = True

    def _compile(self) -> None:
        import jaxlns.qp.reference  # noqa: F401 (cvxpy: the cold path's, before it needs it)

        self.solver.compile(timed=False)  # timed below, once the beam is compiled too
        q = self.problem
        times, host, host_lib = [], [], []
        k = self.solver.ladder[0]  # the batch of the shortest limits, where the time counts
        for _ in range(8):  # the medians of the last 7: a thread's pause is not the measure
            t = time.perf_counter()
            b = self.propose(q)
            times.append(time.perf_counter() - t)
            t = time.perf_counter()
            self.first_candidates(q, k, b)
            host.append(time.perf_counter() - t)
            t = time.perf_counter()
            self.first_candidates(q, k, None)
            host_lib.append(time.perf_counter() - t)
        self.seconds["beam"] = self._beam_measured = float(np.median(times[1:]))
        self.solver.time_ladder()  # again, with nothing compiling beside it
        self.seconds["host"] = max(HOST_S, 1.25 * float(np.median(host[1:])))
        self.seconds["host_library"] = max(HOST_S, 1.25 * float(np.median(host_lib[1:])))
        a = default_assignment(q)
        obj, x, u = self.solver.solve(q.x0, q.xf, np.repeat(a[None], k, 0), record=False)
        if np.isfinite(obj[0]):
            plan = Plan.found("policy", float(obj[0]), a, x[..., 0], u[..., 0])
            times = []
            for _ in range(3):
                t = time.perf_counter()
                check_plan(q, plan)
                plan_bound(q, 0.0)
                times.append(time.perf_counter() - t)
            self.seconds["finish"] = max(FINISH_S, 1.5 * float(np.median(times)))

    # -- proposals ---------------------------------------------------------------------------
    def propose(self, problem: Problem, width: int = WIDTH) -> Beam:
        """The beam search's routes for ``problem`` (a query of the map)."""
        p = route_mdp.params_of(self.geo, problem.x0, problem.xf)
        # numpy leaves straight into the jitted search: one transfer in its dispatch, not an
        # eager device_put per leaf (1.2 ms of 2.8 on 2 CPU cores)
        out = beam(self.cfg, self.rcfg, self.params, self.norm, self.shared, p, int(width))
        return Beam(*(np.asarray(v) for v in out))

    def _timed_propose(self, problem: Problem, width: int) -> Beam:
        """:meth:`propose`, its time folded into the beam's estimate (one that follows the
        machine's load, as the solver's batch estimates do)."""
        t = time.perf_counter()
        b = self.propose(problem, width)
        now, ref = self.seconds["beam"], self._beam_measured
        if now is not None:  # one sample counts at most 4x the estimate (a width compiled
            # for the first time takes seconds: that is not the machine's load)
            took = min(time.perf_counter() - t, 4.0 * max(now, ref or now))
            self.seconds["beam"] = 0.7 * now + 0.3 * took
        return b

    def _relax_beam(self) -> None:
        """The beam's estimate an eighth of the way back to the time compile measured, on
        every call that skipped it: a search slowed by a load spike does not keep the beam
        out of every later budget, and under lasting load the library answers most calls
        (a skipped beam costs little; one that overruns costs the call)."""
        ref, now = self._beam_measured, self.seconds["beam"]
        if ref is not None and now is not None:
            self.seconds["beam"] = max(ref, now - 0.125 * (now - ref))

    def plan(self, problem: Problem, time_limit: float, *, clock=None, refine: bool = True,
             seed: int = 0, progress: bool = False, lns_options: dict | None = None,
             width: int = WIDTH) -> Plan:
        """The fast path (see the module's docstring); ``clock`` counts from the caller's
        start (default: now).

        ``plan.stats``: ``candidates_library`` / ``candidates_beam``, how many of the first
        call's candidates each source gave; ``source``, where the returned plan's assignment
        came from (``library``, ``beam``, ``slack`` / ``moves``: a later call's slack moves
        or switch moves around the best, or ``batched-lns``: the refinement);
        ``beam_skipped`` when the time limit admitted the smallest batch but not the beam
        search before it, or a larger batch without it that the library fills;
        ``rescue_batch``, the batch of the beam's candidates solved after a first batch of
        library strategies none of which was valid; ``second_batch`` and ``move_calls``, the
        batch of the first call around the best and how many such calls ran."""

        clock = clock or Clock(time_limit)
        stats: dict = {"policy": self.source, "map_policy": True}
        if not self.compiled:
            self.compile_in_background()
            if self._solver is None or not self._solver.seconds:  # no batch size ready yet
                return self._cold_plan(problem, clock, stats, refine, seed, progress,
                                       lns_options)
        finish = self.seconds["finish"]
        solver = self.solver
        beam_s = self.seconds["beam"]
        host, host_lib = self.seconds["host"], self.seconds["host_library"]
        # decided up front: the beam search runs only where it costs the batch nothing the
        # library could fill; a limit that admits a batch of the library's strategies but not
        # the beam and its candidates before it, or a larger batch without the beam than with
        # it that the library's distinct strategies fill past the smaller one, is answered
        # from the library alone
        k_lib = solver.fit(clock.left() - finish - host_lib)
        fits = k_lib is not None
        k_beam = None if beam_s is None else solver.fit(clock.left() - beam_s - finish - host)
        skip = (self.library.n > 0 and beam_s is not None and fits
                and (k_beam is None or (k_beam < k_lib and self._lib_distinct > k_beam)))
        # no batch in time and no refinement after it: the beam would only cost time
        idle = not fits and not (refine and clock.left() >= REFINE_AFTER_S)
        # not compiled (a fresh process): its first call compiles for seconds (in the
        # background, :meth:`compile_in_background`); the library answers without it
        cold = beam_s is None
        b = None if skip or idle or cold else self._timed_propose(problem, width)
        stats["beam_skipped"] = skip
        if skip:
            self._relax_beam()
        stats["beam_s"] = clock.elapsed()
        k = solver.fit(clock.left() - finish - (host_lib if skip else host))
        if k is None:  # nothing compiled (or too little time): batched-lns, if it has time
            solver.relax()
            stats["reason"] = "no batch of the ladder fits the time left"
            if refine and clock.left() >= REFINE_AFTER_S:
                stats["history"] = []
                return self._refine(problem, clock, None, b, np.zeros((0, self.rcfg.K), int),
                                    stats, seed, progress, lns_options)
            return Plan.empty("policy", "no_solution", stats=stats)
        cands, src = self.first_candidates(problem, k, b)
        stats.update(batch=k, candidates=len(cands),
                     candidates_library=int(np.sum(src == LIBRARY)),
                     candidates_beam=int(np.sum(src == BEAM)),
                     candidates_routes=int(np.sum(src == ROUTES)),
                     routes=0 if b is None else int(np.sum(np.isfinite(b.score))))
        if not len(cands):
            return Plan.empty("policy", "no_solution", stats=dict(stats, reason="no route"))
        best = self._solve(problem, cands, k)
        source = None if best is None else SOURCES[int(src[best.index])]
        stats["first_batch_s"] = clock.elapsed()
        # none of the library's strategies valid and the beam skipped for a larger batch:
        # the beam's routes in a second call, if one fits after the beam search
        k3 = None if best is not None or b is not None or beam_s is None else \
            solver.fit(clock.left() - beam_s - finish - host)
        if k3 is not None:
            b = self._timed_propose(problem, width)
            # the first call's candidates are distinct: what follows them is new
            more = first_of_each(np.concatenate(
                [cands, candidates(b, k3 + len(cands), self.rcfg.K)]))[len(cands):][:k3]
            stats["rescue_batch"] = k3
            if len(more):
                best = self._solve(problem, more, k3)
                source = None if best is None else "beam"
                cands = np.concatenate([cands, more])
        stats["history"] = [(clock.elapsed(), best.objective)] if best is not None else []
        # further calls around the best, while one fits: the switch times its trajectory
        # already allows, then its switches moved (:meth:`_moves`); one call when
        # batched-lns will refine after them, else until the moves run out
        calls = 0
        while best is not None and (calls == 0 or not (refine and
                                                        clock.left() >= REFINE_AFTER_S)):
            # the moves' host time (a running estimate) and half a millisecond of margin
            k2 = solver.fit(clock.left() - finish - self.seconds["moves"] - 0.0005)
            if k2 is None:
                break
            t = time.perf_counter()
            more, n_slack = self._moves(problem, best, cands, k2)
            self.seconds["moves"] = 0.7 * self.seconds["moves"] + 0.3 * (time.perf_counter()
                                                                         - t)
            if not len(more):
                break
            again = self._solve(problem, more, k2)
            cands = np.concatenate([cands, more])
            if calls == 0:
                stats["second_batch"] = k2
            calls += 1
            if again is not None and again.objective < best.objective:
                best, source = again, "slack" if again[4] < n_slack else "moves"
                stats["history"].append((clock.elapsed(), best.objective))
        stats["move_calls"] = calls
        stats["proposal_objective"] = None if best is None else best.objective
        stats["proposal_source"] = source
        if refine and clock.left() >= REFINE_AFTER_S:
            return self._refine(problem, clock, best, b, cands, stats, seed, progress,
                                lns_options)
        if best is None:
            return Plan.empty("policy", "no_solution", stats=dict(stats, reason="no proposal "
                                                                 "passed the check"))
        obj, a, x, u = best.objective, best.regions, best.x, best.u
        return Plan.found("policy", obj, a, x, u, stats=dict(stats, source=source))

    def _cold_plan(self, problem: Problem, clock, stats: dict, refine: bool, seed: int,
                   progress: bool, lns_options: dict | None) -> Plan:
        """A query before any batch size of the fast path is compiled: batched-lns from the
        library's nearest strategies given :data:`REFINE_AFTER_S` and ``refine``, else those
        strategies solved by Clarabel (:meth:`_clarabel_plan`)."""
        stats["reason"] = ("the fast path is compiling in the background"
                           if self._compiling is not None and self.compile_error is None
                           else "the fast path is not compiled (jaxlns.compile(problem, "
                           "policy=...))")
        stats["beam_skipped"] = True
        if refine and clock.left() >= REFINE_AFTER_S:
            stats["history"] = []
            return self._refine(problem, clock, None, None, np.zeros((0, self.rcfg.K), int),
                                stats, seed, progress, lns_options)
        return self._clarabel_plan(problem, clock, stats)

    def _clarabel_plan(self, problem: Problem, clock, stats: dict) -> Plan:
        """While the fast path compiles: the query's shortest route (:meth:`routes`, both
        timings) and then the library's nearest strategies (retimed to the query), nearest
        first, solved by Clarabel one at a time while another solve fits the time left (a
        running estimate per policy; the first is always tried); the best optimal one.
        ``no_solution`` when none is feasible in time."""
        from jaxlns.qp.reference import solve_fixed  # cvxpy

        finish = self.seconds["finish"]
        lib = self.nearest(problem, COLD_CANDIDATES) if self.library.n else \
            np.zeros((0, self.rcfg.K), int)
        cands, srcs = put_first(self.routes(problem, 1), lib, np.full(len(lib), LIBRARY),
                                COLD_CANDIDATES + 2)
        best, tried = None, 0
        for a, src in zip(cands, srcs):
            est = self.seconds.get("clarabel", CLARABEL_S)
            if tried and clock.left() < est + finish:
                break
            t = time.perf_counter()
            r = solve_fixed(problem, a)
            took = time.perf_counter() - t
            self.seconds["clarabel"] = took if "clarabel" not in self.seconds else \
                0.7 * self.seconds["clarabel"] + 0.3 * took
            tried += 1
            if r.status == "optimal" and (best is None or r.objective < best[0]):
                best = (float(r.objective), np.asarray(a).copy(), r.x, r.u,
                        SOURCES[int(src)])
        stats.update(evaluator="clarabel", candidates=tried,
                     candidates_library=int(np.sum(srcs[:tried] == LIBRARY)),
                     candidates_routes=int(np.sum(srcs[:tried] == ROUTES)),
                     history=[] if best is None else [(clock.elapsed(), best[0])])
        if best is None:
            why = "none of the query's shortest routes was feasible" if not self.library.n \
                else "none of the library's nearest strategies was feasible in time"
            return Plan.empty("policy", "no_solution",
                              stats=dict(stats, reason=f"{stats['reason']}; {why}"))
        obj, a, x, u, source = best
        return Plan.found("policy", obj, a, x, u, stats=dict(stats, source=source))

    def _solve(self, problem: Problem, cands: np.ndarray, k: int) -> Proposal | None:
        """The best valid candidate of one batched call; None when none passed the batched
        solver's check."""
        obj, x, u = self.solver.solve(problem.x0, problem.xf, pad_rows(cands, k))
        obj = obj[: len(cands)]
        j = int(np.argmin(obj))
        if not np.isfinite(obj[j]):
            return None
        return Proposal(float(obj[j]), cands[j].copy(), x[..., j].copy(), u[..., j].copy(), j)

    def _moves(self, problem: Problem, best, tried: np.ndarray, k: int) -> tuple[np.ndarray,
                                                                             int]:
        """At most ``k`` assignments near ``best``'s not in ``tried``: first the switch times
        its trajectory already allows (batched-lns's never-uphill slack moves), then its
        switches moved (:func:`switch_moves`: each by ±1, ±2, all together, neighbouring
        pairs, each by ±3, ±4) in turn with changes of its route (:attr:`route_changes`).
        ``(candidates, how many of them are slack moves)``. A library strategy retimed to the
        query keeps its route exactly; what it misses is most often a switch a few waypoints
        off, and on maps of a hundred boxes a region or two of the route (measured in
        docs/policies.md)."""

        K = self.rcfg.K
        none = np.zeros((0, K), int), 0
        c = from_regions(best.regions)
        if c is None:
            return none
        slack = [to_regions(problem, m) for m in slack_moves(problem, c, best.x)]
        sw = np.asarray(c.sw, int)
        moves = switch_moves(sw, np.stack([sw, sw], axis=1), K)
        route = np.asarray(c.path, int)
        shifted = route[(moves[:, None, :] <= np.arange(K)[None, :, None]).sum(axis=2)]
        changed = np.array([to_regions(problem, m) for m in
                            (self._changes(c) if self.route_changes else ())], int
                           ).reshape(-1, K)
        # the switch moves and the route changes taken in turn
        n = max(len(shifted), len(changed))
        both = np.full((2 * n, K), -1, int)
        both[0: 2 * len(shifted): 2] = shifted
        both[1: 2 * len(changed): 2] = changed
        both = both[both[:, 0] >= 0]
        # the new rows in order, each once (``tried`` is distinct: the calls' candidates)
        tried = np.asarray(tried, int).reshape(-1, K)
        slack = np.concatenate([tried, np.array(slack, int).reshape(-1, K)])
        n_slack = len(first_of_each(slack)) - len(tried)
        fresh = first_of_each(np.concatenate([slack, both]))[len(tried):]
        return fresh[:k], min(n_slack, k)

    def _refine(self, problem, clock, best, b: Beam | None, cands: np.ndarray, stats, seed,
                progress, lns_options):
        """batched-lns from the proposals (the best, the beam's routes, the first call's
        library candidates), in the time left."""

        warm = ([best.regions] if best is not None else []) + \
            ([a for a, s in zip(b.assignment, b.score) if np.isfinite(s)] if b is not None
             else [])
        if not warm:  # the beam skipped or empty: the library's nearest
            warm = list(cands[:WIDTH]) or list(self.nearest(problem, WIDTH))
        offset = clock.elapsed()
        sub = SolveRequest(time_limit=clock.left(), seed=seed, progress=progress,
                           options=dict({"warm_first": True}, **(lns_options or {}),
                                        warm=warm))
        plan = batched_lns(problem, sub)
        st = dict(plan.stats)
        st["history"] = stats["history"] + [(t + offset, v) for t, v in st.get("history", [])]
        st["stages"] = [dict(g, start_s=g["start_s"] + offset) for g in st.get("stages", [])]
        plan = plan.replace(stats=dict(st, **{k: v for k, v in stats.items()
                                              if k != "history"}, refined=True))
        if best is not None and (plan.objective is None or best.objective < plan.objective):
            obj, a, x, u = best.objective, best.regions, best.x, best.u
            return Plan.found("policy", obj, a, x, u,
                              stats=dict(plan.stats, kept="proposal",
                                         source=stats.get("proposal_source")))
        if plan.objective is not None:
            plan = plan.replace(stats=dict(plan.stats, source="batched-lns"))
        return plan.replace(method="policy")



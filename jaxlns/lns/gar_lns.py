"""``gar-lns``: Graph-Augmented Randomized LNS, the report's Algorithm 2 (§3.4).

Each restart draws a random start→goal path in the region graph, expands it into an initial
assignment (switch times spread by distance), then slides a window of ``window`` (Δt)
consecutive entries from the start of the horizon to its end, re-optimizing each window by
FIX_AND_OPTIMIZE (the MIQP over the window, everything else fixed). New random paths follow
until the time limit. When no window ever yields a feasible plan — the report saw this on hard
environments — the result is ``no_solution``; "infeasible" when, in segment mode, no short
enough path of overlapping regions joins start and goal (a proof). Where no region path fits,
the sweeps start from a start→goal jump (waypoint mode) and go on from their last assignment.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from jaxlns.assignment import default_assignment
from jaxlns.graph import path_to_assignment, random_path, region_graph
from jaxlns.infeasibility import infeasible_plan
from jaxlns.lns.fix_and_optimize import fix_and_optimize
from jaxlns.lns.incumbent import Clock, Incumbent, Progress, SubBudget
from jaxlns.options import MethodOptions, integer, number, option
from jaxlns.plan import Plan
from jaxlns.problem import Problem
from jaxlns.qp.reference import solve_fixed

if TYPE_CHECKING:
    from jaxlns.options import SolveRequest


@dataclasses.dataclass(frozen=True)
class GarLNSOptions(MethodOptions):
    """Options of ``gar-lns`` (keyword arguments of ``jaxlns.solve``); a bad value raises
    :class:`jaxlns.options.OptionError`.

    window:         Δt, assignment entries per window (None: :meth:`window_for`'s default)
    sub_time_limit: seconds per window MIQP
    """

    METHOD: ClassVar[str] = "gar-lns"

    window: int | None = option(None, check=integer(1, none=True))
    sub_time_limit: float = option(10.0, check=number(gt=0))

    def window_for(self, n_assign: int) -> int:
        """``window``, or by default a fifth of the ``n_assign`` entries (at least 2)."""
        return self.window if self.window is not None else max(2, int(np.ceil(n_assign / 5)))


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """``req.options``: the fields of :class:`GarLNSOptions`."""
    opts = GarLNSOptions.from_options(req.options)
    clock = Clock(req.time_limit)
    K = problem.n_assign
    window = opts.window_for(K)
    budget = SubBudget(clock, opts.sub_time_limit, problem, free=window)
    rng = np.random.default_rng(req.seed)
    G = region_graph(problem)
    inc = Incumbent(t0=clock.t0)
    proof = infeasible_plan(problem, "gar-lns", interrupted=False)
    if proof is not None:  # no assignment can be feasible (segment mode, region graph)
        return proof
    bar = Progress(req.progress, "gar-lns", req.time_limit)
    restarts = subs = failed_paths = 0
    interrupted = False
    S = None
    try:
        while budget.fits() or restarts == 0:  # the first path's QP, even with no sub-MIQP
            if restarts == 0 and req.regions is not None:
                S = np.asarray(req.regions, int)
            else:
                path = random_path(problem, rng, graph=G)
                if path is not None and len(path) <= K:
                    S = path_to_assignment(problem, path)
                elif S is None:  # no region path fits: a jump from start to goal
                    S = default_assignment(problem)
                # else: the next sweep of windows goes on from the last assignment
            restarts += 1
            qp = solve_fixed(problem, S)
            feasible = qp.status == "optimal"
            if feasible:
                inc.offer(S, qp.objective, qp.x, qp.u)
            for w in range(0, K, window):
                limit = budget.grant()
                if limit is None:
                    break
                free = np.arange(w, min(K, w + window))
                r = fix_and_optimize(problem, S, free, limit, warm=feasible)
                budget.record(r)
                subs += 1
                if r.regions is not None:
                    S, feasible = r.regions, True
                    inc.offer(r.regions, r.objective, r.x, r.u)
                bar.update(clock.elapsed(), best=inc.objective, restarts=restarts)
            failed_paths += not feasible
    except KeyboardInterrupt:  # SIGINT/SIGTERM: hand back the incumbent
        interrupted = True
    finally:
        bar.close()
    stats = {"interrupted": interrupted, "restarts": restarts, "sub_miqps": subs, "window": window,
             "paths_without_plan": failed_paths, "history": inc.history}
    if not inc.found:
        return Plan.empty("gar-lns", "no_solution", stats=stats)
    return Plan.found("gar-lns", inc.objective, inc.regions, inc.x, inc.u, stats=stats)


solve.options = GarLNSOptions.names()  # the names jaxlns.solve knows (it warns about others)

"""``random-lns``: the report's Algorithm 1 with purely random disjoint subsets (§3.2.1).

Starting from a feasible assignment (:func:`initial_assignment`), each round draws a random
partition of the assignment entries into disjoint subsets ``X_1 … X_k`` (entries scattered
over the whole horizon, not windows) and, for each subset in turn, re-solves the MIQP over that
subset with every other entry fixed (FIX_AND_OPTIMIZE), keeping the result when it is better.
Rounds repeat until the time limit. "infeasible" when, in segment mode, no short enough path
of overlapping regions joins start and goal (a proof); "no_solution" when nothing was found.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from jaxlns.infeasibility import infeasible_plan
from jaxlns.lns.fix_and_optimize import fix_and_optimize, initial_assignment
from jaxlns.lns.incumbent import Clock, Incumbent, Progress, SubBudget
from jaxlns.options import MethodOptions, number, option
from jaxlns.plan import Plan
from jaxlns.problem import Problem

if TYPE_CHECKING:
    from jaxlns.options import SolveRequest


@dataclasses.dataclass(frozen=True)
class RandomLNSOptions(MethodOptions):
    """Options of ``random-lns`` (keyword arguments of ``jaxlns.solve``); a bad value raises
    :class:`jaxlns.options.OptionError`.

    subset_frac:    share of the assignment entries freed per sub-MIQP (at least one entry)
    sub_time_limit: seconds per sub-MIQP
    """

    METHOD: ClassVar[str] = "random-lns"

    subset_frac: float = option(0.2, check=number(gt=0, le=1))
    sub_time_limit: float = option(10.0, check=number(gt=0))


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """``req.options``: the fields of :class:`RandomLNSOptions`."""
    opts = RandomLNSOptions.from_options(req.options)
    clock = Clock(req.time_limit)
    rng = np.random.default_rng(req.seed)
    frac = opts.subset_frac
    K = problem.n_assign
    budget = SubBudget(clock, opts.sub_time_limit, problem,
                       free=max(1, int(round(frac * K))))
    inc = Incumbent(t0=clock.t0)
    proof = infeasible_plan(problem, "random-lns", interrupted=False)
    if proof is not None:  # no assignment can be feasible (segment mode, region graph)
        return proof
    start = req.regions
    if start is None:
        start, qp = initial_assignment(problem, rng)
    else:
        from jaxlns.qp.reference import solve_fixed

        qp = solve_fixed(problem, start)
    if qp.status == "optimal":
        inc.offer(start, qp.objective, qp.x, qp.u)
    current = np.asarray(start, int)
    bar = Progress(req.progress, "random-lns", req.time_limit)
    size = max(1, int(round(frac * K)))
    rounds = subs = improved = 0
    interrupted = False
    try:
        while budget.fits():
            perm = rng.permutation(K)
            for X in np.array_split(perm, max(1, int(np.ceil(K / size)))):
                limit = budget.grant()
                if limit is None:
                    break
                r = fix_and_optimize(problem, current, X, limit, warm=inc.found)
                budget.record(r)
                subs += 1
                if r.regions is not None and inc.offer(r.regions, r.objective, r.x, r.u):
                    current = inc.regions
                    improved += 1
                bar.update(clock.elapsed(), best=inc.objective, subMIQPs=subs)
            rounds += 1
    except KeyboardInterrupt:  # SIGINT/SIGTERM: hand back the incumbent
        interrupted = True
    finally:
        bar.close()
    stats = {"interrupted": interrupted, "rounds": rounds, "sub_miqps": subs,
             "improvements": improved, "subset_size": size, "history": inc.history}
    if not inc.found:
        return Plan.empty("random-lns", "no_solution", stats=stats)
    return Plan.found("random-lns", inc.objective, inc.regions, inc.x, inc.u, stats=stats)


solve.options = RandomLNSOptions.names()  # the names jaxlns.solve knows (it warns about others)

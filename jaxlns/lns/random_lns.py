"""``random-lns``: the report's Algorithm 1 with purely random disjoint subsets (§3.2.1).

Starting from a feasible assignment (:func:`initial_assignment`), each round draws a random
partition of the assignment entries into disjoint subsets ``X_1 … X_k`` (entries scattered
over the whole horizon, not windows) and, for each subset in turn, re-solves the MIQP over that
subset with every other entry fixed (FIX_AND_OPTIMIZE), keeping the result when it is better.
Rounds repeat until the time limit. "infeasible" when, in segment mode, no short enough path
of overlapping regions joins start and goal (a proof); "no_solution" when nothing was found.
"""

from __future__ import annotations

import numpy as np

from jaxlns.lns.common import (
    Clock,
    Incumbent,
    Progress,
    fix_and_optimize,
    infeasible_plan,
    initial_assignment,
)
from jaxlns.plan import Plan
from jaxlns.problem import Problem


def solve(problem: Problem, req) -> Plan:
    """``req.options``: ``subset_frac`` (share of entries freed per sub-MIQP, default 0.2),
    ``sub_time_limit`` (s per sub-MIQP, default 10)."""
    clock = Clock(req.time_limit)
    rng = np.random.default_rng(req.seed)
    frac = float(req.options.get("subset_frac", 0.2))
    sub_limit = float(req.options.get("sub_time_limit", 10.0))
    K = problem.n_assign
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
        while clock.left() > 0.3:
            perm = rng.permutation(K)
            for X in np.array_split(perm, max(1, int(np.ceil(K / size)))):
                left = clock.left()
                if left <= 0.3:
                    break
                r = fix_and_optimize(problem, current, X, min(sub_limit, left - 0.1),
                                     warm=inc.found)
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
        return Plan("", "random-lns", "no_solution", stats=stats)
    return Plan("", "random-lns", "feasible", inc.objective, None, inc.regions, inc.x, inc.u,
                stats=stats)


solve.options = frozenset(("subset_frac", "sub_time_limit"))  # jaxlns.solve warns about others

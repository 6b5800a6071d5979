"""The report's FIX_AND_OPTIMIZE (a sub-MIQP over some assignment entries, the others fixed)
and the first feasible assignment its LNS planners (:mod:`jaxlns.lns.random_lns`,
:mod:`jaxlns.lns.gar_lns`) start from."""

from __future__ import annotations

import numpy as np

from jaxlns.assignment import default_assignment
from jaxlns.graph import path_to_assignment, random_path, simple_paths
from jaxlns.miqp import solve_miqp
from jaxlns.problem import Problem


def fix_and_optimize(
    problem: Problem,
    current: np.ndarray,
    free: np.ndarray,
    time_limit: float,
    warm: bool = True,
    formulation: str = "bigm",
):
    """FIX_AND_OPTIMIZE of the report's Algorithm 1: the MIQP over the entries ``free``
    (bool (n_assign,) or indices), every other entry fixed to ``current``; warm-started from
    ``current`` when ``warm``. Runs in this process (no child start-up per call: LNS makes many
    small calls; SCIP's NLP path stays disabled). Returns a :class:`jaxlns.miqp.MIQPResult`."""

    K, N = problem.n_assign, problem.n_regions
    mask = np.zeros(K, bool)
    mask[free] = True
    allowed = np.zeros((K, N), bool)
    allowed[np.arange(K), current] = True
    allowed[mask] = True
    return solve_miqp(problem, allowed=allowed, time_limit=max(0.2, time_limit),
                      warm_start=current if warm else None, isolate=False,
                      formulation=formulation)


def initial_assignment(problem: Problem, rng: np.random.Generator, tries: int = 8):
    """A first feasible assignment for Algorithm 1: the shortest region paths, then random
    ones, each with distance-proportional switch times, solved by Clarabel. Returns
    ``(regions, QPResult)``; the QP is infeasible when no try succeeded (then ``regions`` is
    the first try, or :func:`default_assignment` when no region path fits ``n_assign``)."""
    from jaxlns.qp.reference import solve_fixed

    paths = simple_paths(problem, max_paths=tries)
    while len(paths) < tries:
        p = random_path(problem, rng)
        if p is None:
            break
        paths.append(p)
    first = None
    for p in paths:
        if len(p) > problem.n_assign:
            continue
        s = path_to_assignment(problem, p)
        r = solve_fixed(problem, s)
        if first is None:
            first = (s, r)
        if r.status == "optimal":
            return s, r
    if first is None:
        s = default_assignment(problem)
        return s, solve_fixed(problem, s)
    return first

"""``jaxlns.solve``: one entry point for every planning method, each returning a checked Plan.

A method is a function ``(problem, SolveRequest) -> Plan`` registered in :data:`METHODS`. The
dispatcher times the whole call (start-up included), stamps the problem label, and re-checks
every plan that claims a trajectory: a plan that fails the SPEC §1 rule is never returned as
"feasible" or "optimal".
"""

from __future__ import annotations

import importlib
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxlns.miqp import MIQPOptions, solve_miqp
from jaxlns.options import SolveRequest
from jaxlns.plan import Plan, check_plan, relative_gap
from jaxlns.problem import Problem

Method = Callable[[Problem, SolveRequest], Plan]
#: seconds the bound of an interrupted plan may take (the relaxation only where it fits)
INTERRUPTED_BOUND_S = 1.0
#: name -> method, or "module:function" imported on first use (keeps `import jaxlns` light)
METHODS: dict[str, Method | str] = {
    "random-lns": "jaxlns.lns.random_lns:solve",
    "gar-lns": "jaxlns.lns.gar_lns:solve",
    "batched-lns": "jaxlns.lns.batched:solve",
    "policy": "jaxlns.rl.policy:solve",
    "bnb": "jaxlns.bnb:solve",
}


def _resolve(name: str) -> Method:
    fn = METHODS[name]
    if isinstance(fn, str):
        module, attr = fn.split(":")
        fn = METHODS[name] = getattr(importlib.import_module(module), attr)
    return fn


def register(name: str) -> Callable[[Method], Method]:
    def deco(fn: Method) -> Method:
        METHODS[name] = fn
        return fn

    return deco


def default_method() -> str:
    return "batched-lns" if "batched-lns" in METHODS else "miqp"


def check_regions(problem: Problem, regions: Any) -> np.ndarray:
    """Validate a user-given assignment; raises ValueError naming what is wrong."""
    try:
        r = np.asarray(regions, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ValueError("regions: entries must be integers") from None
    if r.ndim != 1 or r.size != problem.n_assign:
        raise ValueError(
            f"regions: needs {problem.n_assign} entries ({problem.safety} mode, T={problem.T}), "
            f"got {r.size}"
        )
    if not np.all(np.isfinite(r)) or np.any(r != np.round(r)):
        raise ValueError("regions: entries must be integers")
    if np.any((r < 0) | (r >= problem.n_regions)):
        raise ValueError(f"regions: entries must lie in 0..{problem.n_regions - 1}")
    return r.astype(int)


@register("qp")
def _solve_qp(problem: Problem, req: SolveRequest) -> Plan:
    from jaxlns.qp.reference import solve_fixed

    if req.regions is None:
        from jaxlns.assignment import default_assignment
        from jaxlns.infeasibility import infeasible_plan

        proof = infeasible_plan(problem, "qp", assignment=None)
        if proof is not None:  # no assignment at all can be feasible: the MIQP is infeasible
            return proof
        regions = default_assignment(problem)
    else:
        regions = req.regions
    res = solve_fixed(problem, regions)
    stats = {"solver": "CLARABEL", "solver_status": res.solver_status,
             "solve_s": res.solve_time, "assignment": "given" if req.regions is not None
             else "shortest graph path"}
    if res.status == "optimal":
        return Plan.found("qp", res.objective, regions, res.x, res.u, stats=stats)
    status = "infeasible" if res.status == "infeasible" else "error"
    return Plan("", "qp", status, None, None, regions, None, None, 0.0, stats)


_solve_qp.options = frozenset()  # the QP of one assignment has no options


@register("miqp")
def _solve_miqp(problem: Problem, req: SolveRequest) -> Plan:
    opts = dict(req.options)
    if req.regions is not None:
        opts.setdefault("warm_start", req.regions)
    res = solve_miqp(problem, MIQPOptions.from_options(opts, time_limit=req.time_limit))
    # the solver's own status and fields: with or without a trajectory
    return Plan("", "miqp", res.status, res.objective, res.lower_bound, res.regions, res.x,
                res.u, stats=res.stats)


def _miqp_options() -> frozenset:
    return MIQPOptions.names() - {"time_limit"}


_solve_miqp.options = _miqp_options()  # MIQPOptions' fields, but the limit jaxlns.solve sets


def _with_bound(problem: Problem, plan: Plan, time_left: float) -> Plan:
    """Every plan carries a sound lower bound: the method's (the MIQP's dual bound, bnb's), or
    :func:`jaxlns.bound.plan_bound` (the relaxation where the time left allows it, else the
    minimum energy) where that is higher; never above the plan's objective."""
    from jaxlns.bound import plan_bound

    t = time.perf_counter()
    try:
        lb, source = plan_bound(problem, time_left)
    except KeyboardInterrupt:  # the plan stands with the method's bound, and says it was stopped
        return plan.replace(stats=dict(plan.stats, interrupted=True))
    if lb is None or (plan.lower_bound is not None and plan.lower_bound >= lb):
        return plan
    lb = min(lb, plan.objective)
    stats = dict(plan.stats, lower_bound_source=source,
                 lower_bound_s=round(time.perf_counter() - t, 4))
    if "gap" in stats or plan.lower_bound is None:
        stats["gap"] = relative_gap(plan.objective, lb)
    return plan.replace(lower_bound=lb, stats=stats)


def solve(
    problem: Problem,
    method: str | None = None,
    time_limit: float = 60.0,
    seed: int = 0,
    regions: Any = None,
    policy: Any = None,
    progress: bool = False,
    **options: Any,
) -> Plan:
    """Plan with ``method`` (``jaxlns.METHODS`` lists them; default "batched-lns").

    ``time_limit`` (s) bounds the run, ``seed`` fixes every random choice, ``regions`` gives an
    assignment (the QP's, or a warm start), ``policy`` the policy method's checkpoint (a path,
    or a policy :func:`jaxlns.rl.load_policy` returned: a process that plans many queries
    loads it once), further keyword arguments go to the method; a
    method that declares its option names (``fn.options``; every built-in one does: the fields
    of its options dataclass) warns about others (``UserWarning``: they are ignored), so a
    misspelt option is not silent. A declared option with a bad value raises
    :class:`jaxlns.options.OptionError` (a ``ValueError`` naming the method and the option).
    """
    method = method or default_method()
    if method not in METHODS:
        raise ValueError(
            f"method {method!r} is not available in this build (have: {', '.join(sorted(METHODS))})"
        )
    if not (time_limit > 0):
        raise ValueError(f"time_limit must be > 0, got {time_limit}")
    if regions is not None:
        regions = check_regions(problem, regions)
    # the method's module first (the policy method's imports flax and optax: ~1 s, once per
    # process), so that its clock, which the time limit bounds, and runtime_s start together
    fn = _resolve(method)
    known = getattr(fn, "options", None)  # the option names a method declares, if it does
    unknown = sorted(set(options) - set(known)) if known is not None else []
    if unknown:  # a warning, not an error: a loop over methods may pass one set of options

        warnings.warn(f"method {method!r} ignores option(s) {', '.join(unknown)} (it knows: "
                      f"{', '.join(sorted(known)) or 'none'})", stacklevel=2)
    t0 = time.perf_counter()
    req = SolveRequest(float(time_limit), int(seed), regions, policy, progress, dict(options))
    plan = fn(problem, req)
    plan = plan.replace(problem=problem.label(), method=method,
                        runtime_s=time.perf_counter() - t0)
    if plan.status in ("optimal", "feasible"):
        report = check_plan(problem, plan)
        if not report.valid:
            stats = dict(plan.stats, error="plan failed the check: " + "; ".join(report.failures))
            plan = plan.replace(status="error", stats=stats)
    if plan.status == "feasible":  # an optimal plan's bound is its proof already
        left = float(time_limit) - (time.perf_counter() - t0)
        if plan.stats.get("interrupted"):  # stopped by its user: a bound in a moment
            left = min(left, INTERRUPTED_BOUND_S)
        plan = _with_bound(problem, plan, left)
        plan = plan.replace(runtime_s=time.perf_counter() - t0)
    if plan.status not in ("optimal", "feasible"):
        keep_regions = plan.regions if plan.status == "infeasible" else None
        plan = plan.replace(objective=None, x=None, u=None, regions=keep_regions)
    return plan

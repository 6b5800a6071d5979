"""Plans (``jaxlns.result/1``, SPEC §3) and the validity check of SPEC §1.

:func:`check_plan` is the one implementation of the rule that ``jaxlns check`` runs and that
every solver applies before it calls a plan ``feasible`` or ``optimal``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxlns.io import atomic_write_text
from jaxlns.problem import Problem, ProblemError, objective, read_json, trapezoid_residual

FORMAT = "jaxlns.result/1"
STATUSES = ("optimal", "feasible", "infeasible", "no_solution", "error")
#: tolerances of SPEC §1
TOL_DYN = 1e-5  # max |trapezoid residual| / (1 + max|x|)
TOL_BOUNDARY = 1e-5
TOL_BOUND = 1e-5
TOL_REGION = 1e-5
TOL_OBJECTIVE = 1e-6  # relative


#: the smallest objective magnitude a relative gap divides by
GAP_FLOOR = 1e-12


def relative_gap(objective: float, lower_bound: float) -> float:
    """``max(0, objective - lower_bound) / max(|objective|, GAP_FLOOR)``."""
    return max(0.0, objective - lower_bound) / max(abs(objective), GAP_FLOOR)


def gap_proven(objective: float, lower_bound: float | None, mip_gap: float) -> bool:
    """Whether ``lower_bound`` proves ``objective`` optimal to the relative gap ``mip_gap``:
    ``objective - lower_bound <= mip_gap * max(|objective|, GAP_FLOOR)``."""
    if lower_bound is None or not np.isfinite(lower_bound) or not np.isfinite(objective):
        return False
    return objective - lower_bound <= mip_gap * max(abs(objective), GAP_FLOOR)


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """One result of SPEC §3. ``x``: (T, nx), ``u``: (T, nu), ``regions``: (n_assign,) int;
    all three are ``None`` when no trajectory was found."""

    problem: str
    method: str
    status: str
    objective: float | None = None
    lower_bound: float | None = None
    regions: np.ndarray | None = None
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    runtime_s: float = 0.0
    stats: dict = dataclasses.field(default_factory=dict)

    @property
    def has_trajectory(self) -> bool:
        return self.x is not None and self.u is not None and self.regions is not None

    @property
    def gap(self) -> float | None:
        """Relative gap ``(objective - lower_bound) / objective`` when both are known."""
        if self.objective is None or self.lower_bound is None:
            return None
        return relative_gap(self.objective, self.lower_bound)

    @classmethod
    def found(cls, method: str, objective: float, regions, x, u, *, status: str = "feasible",
              lower_bound: float | None = None, stats: dict | None = None,
              problem: str = "") -> Plan:
        """A plan with a trajectory: ``regions`` (n_assign,), ``x`` (T, nx), ``u`` (T, nu) and
        its ``objective``; ``status`` "feasible" unless a bound proves it "optimal".
        ``problem``: the label :func:`jaxlns.solve` fills in when empty."""
        return cls(problem, method, status, objective, lower_bound, regions, x, u,
                   stats={} if stats is None else stats)

    @classmethod
    def empty(cls, method: str, status: str, *, lower_bound: float | None = None,
              stats: dict | None = None, problem: str = "") -> Plan:
        """A plan without a trajectory: ``status`` "no_solution", "infeasible" or "error"
        (with ``stats["reason"]``, ``["proof"]`` or ``["error"]`` saying why)."""
        return cls(problem, method, status, None, lower_bound,
                   stats={} if stats is None else stats)

    def replace(self, **changes: Any) -> Plan:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "problem": self.problem,
            "method": self.method,
            "status": self.status,
            "objective": _num(self.objective),
            "lower_bound": _num(self.lower_bound),
            "regions": None if self.regions is None else [int(r) for r in self.regions],
            "x": None if self.x is None else np.asarray(self.x, float).tolist(),
            "u": None if self.u is None else np.asarray(self.u, float).tolist(),
            "runtime_s": float(self.runtime_s),
            "stats": _jsonable(self.stats),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, self.to_json())


def _num(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(v: Any) -> Any:
    """Stats as plain JSON: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, dict):
        return {str(k): _jsonable(e) for k, e in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(e) for e in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _num(v)
    if v is None or isinstance(v, str):
        return v
    return str(v)


def plan_from_dict(d: Any, source: str = "<plan>") -> Plan:
    """Parse a ``jaxlns.result/1`` document; shapes are checked against a problem by
    :func:`check_plan`, not here."""

    def fail(field, what):
        raise ProblemError(source, field, what)

    if not isinstance(d, dict):
        fail("", "must be a JSON object")
    if d.get("format") != FORMAT:
        fail("format", f"must be {FORMAT!r}, got {d.get('format')!r}")
    status = d.get("status")
    if status not in STATUSES:
        fail("status", f"must be one of {', '.join(STATUSES)}, got {status!r}")
    for k in ("problem", "method"):
        if not isinstance(d.get(k), str):
            fail(k, "must be a string")
    nums = {}
    for k in ("objective", "lower_bound", "runtime_s"):
        v = d.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            fail(k, "must be a number or null")
        try:
            nums[k] = None if v is None else float(v)
        except OverflowError:  # a JSON integer beyond float range
            fail(k, "magnitude exceeds the float range")
    arrays = {}
    for k in ("regions", "x", "u"):
        v = d.get(k)
        if v is None:
            arrays[k] = None
            continue
        try:
            a = np.array(v, dtype=float)
        except (ValueError, TypeError, OverflowError):
            fail(k, "must be a (nested) list of numbers")
        if k == "regions":
            if a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(a != np.round(a)) \
                    or np.any(np.abs(a) > 2**31):
                fail(k, "must be a list of integers")
            a = a.astype(int)
        elif a.ndim != 2:
            fail(k, "must be a list of rows")
        arrays[k] = a
    stats = d.get("stats") or {}
    if not isinstance(stats, dict):
        fail("stats", "must be an object")
    return Plan(
        problem=d["problem"], method=d["method"], status=status,
        objective=nums["objective"], lower_bound=nums["lower_bound"],
        regions=arrays["regions"], x=arrays["x"], u=arrays["u"],
        runtime_s=nums["runtime_s"] or 0.0, stats=stats,
    )


def load_plan(path: str | Path) -> Plan:
    return plan_from_dict(read_json(path, "plan file"), source=str(path))


# ---------------------------------------------------------------------------------------------
# the validity rule of SPEC §1
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class CheckReport:
    """Outcome of :func:`check_plan`: ``valid`` and, when not, every rule that failed."""

    valid: bool
    failures: tuple[str, ...]
    measures: dict

    def __bool__(self) -> bool:
        return self.valid


def assignment_points(problem: Problem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each assignment entry the points it constrains: ``(first, second)`` index arrays
    into ``x`` (segment mode: ``t`` and ``t+1``; waypoint mode: ``t`` twice)."""
    if problem.safety == "segment":
        t = np.arange(problem.T - 1)
        return t, t + 1
    t = np.arange(problem.T)
    return t, t


def region_violation(problem: Problem, regions: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``max (A_s p - b_s)`` over the points each assignment entry constrains, (n_assign,)."""
    i0, i1 = assignment_points(problem, x)
    p = np.asarray(x, float)[:, : problem.dim]
    s = np.asarray(regions, int)
    out = np.empty(len(s))
    for r in np.unique(s):  # one product per region used (a loop per entry: 1 ms at T=50)
        k = np.flatnonzero(s == r)
        reg = problem.regions[int(r)]
        out[k] = np.maximum(reg.violation(p[i0[k]]), reg.violation(p[i1[k]]))
    return out


def check_plan(problem: Problem, plan: Plan) -> CheckReport:
    """Apply the validity rule of SPEC §1 to ``plan``'s trajectory; status is not consulted."""
    fails: list[str] = []
    m: dict[str, float] = {}
    if not plan.has_trajectory:
        return CheckReport(False, ("the plan has no trajectory (x, u, regions)",), m)
    x = np.asarray(plan.x, float)
    u = np.asarray(plan.u, float)
    s = np.asarray(plan.regions)
    T, nx, nu = problem.T, problem.nx, problem.nu
    if x.shape != (T, nx):
        fails.append(f"x has shape {x.shape}, expected ({T}, {nx})")
    if u.shape != (T, nu):
        fails.append(f"u has shape {u.shape}, expected ({T}, {nu})")
    if s.shape != (problem.n_assign,):
        fails.append(
            f"regions has {s.size} entries, expected {problem.n_assign} ({problem.safety} mode)"
        )
    elif np.any((s < 0) | (s >= problem.n_regions)):
        fails.append(f"regions holds an index outside 0..{problem.n_regions - 1}")
    if fails:
        return CheckReport(False, tuple(fails), m)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
        return CheckReport(False, ("x or u holds a NaN or infinite value",), m)

    # every test below is written "not (measure <= tol)": a NaN from overflow (inf - inf)
    # must fail, never pass
    scale = 1.0 + float(np.max(np.abs(x)))
    with np.errstate(over="ignore", invalid="ignore"):
        res = trapezoid_residual(problem, x, u)
    m["dynamics"] = float(np.max(np.abs(res), initial=0.0)) / scale
    if not m["dynamics"] <= TOL_DYN:
        fails.append(f"trapezoid dynamics residual {m['dynamics']:.3g} (scaled) > {TOL_DYN:g}")
    m["boundary"] = float(
        max(np.max(np.abs(x[0] - problem.x0)), np.max(np.abs(x[-1] - problem.xf)))
    )
    if not m["boundary"] <= TOL_BOUNDARY:
        fails.append(f"boundary state error {m['boundary']:.3g} > {TOL_BOUNDARY:g}")
    if problem.u_max is not None:
        m["u_bound"] = float(np.max(np.abs(u)) - problem.u_max)
        if not m["u_bound"] <= TOL_BOUND:
            fails.append(f"|u| exceeds u_max = {problem.u_max:g} by {m['u_bound']:.3g}")
    d = problem.dim
    if problem.v_max is not None and nx > d:
        m["v_bound"] = float(np.max(np.abs(x[:, d:])) - problem.v_max)
        if not m["v_bound"] <= TOL_BOUND:
            fails.append(f"|x[k>={d}]| exceeds v_max = {problem.v_max:g} by {m['v_bound']:.3g}")
    with np.errstate(over="ignore", invalid="ignore"):
        viol = region_violation(problem, s, x)
    m["region"] = float(viol.max())
    if not m["region"] <= TOL_REGION:
        k = int(np.argmax(np.where(np.isnan(viol), np.inf, viol)))
        fails.append(
            f"assignment entry {k} (region {int(s[k])}) is violated by {m['region']:.3g} "
            f"> {TOL_REGION:g}"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        true_obj = objective(problem, u)
    m["objective_true"] = true_obj
    if not math.isfinite(true_obj):
        fails.append(f"sum u'Ru = {true_obj} is not finite (u is out of range)")
    elif plan.objective is None or not math.isfinite(plan.objective):
        fails.append("the stated objective is missing")
    else:
        err = abs(plan.objective - true_obj)
        m["objective_rel_err"] = err / max(abs(true_obj), 1e-300)
        if not err <= TOL_OBJECTIVE * max(abs(true_obj), abs(plan.objective)) + 1e-300:
            fails.append(
                f"stated objective {plan.objective:.9g} differs from sum u'Ru = {true_obj:.9g}"
            )
    return CheckReport(not fails, tuple(fails), m)

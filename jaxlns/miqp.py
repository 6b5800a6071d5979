"""The full MIQP (the report's eq. 3-7, SPEC §1) through cvxpy, solved by SCIP, Gurobi or any
other MIQP-capable cvxpy solver.

Binary ``z[k, i] = 1`` when assignment entry ``k`` (a segment, or a waypoint in "waypoint" mode)
lies in region ``i``; ``sum_i z[k, i] = 1``. Two formulations of "the points of entry k lie in
``R_i`` when ``z[k, i] = 1``":

* ``"hull"`` (convex hull / perspective): every constrained point is split into one copy per
  region, ``p = sum_i q_i`` with ``A_i q_i <= b_i z[k, i]``. Its relaxation is the convex hull of
  each disjunction, the tightest possible; it costs 2N extra continuous variables per point.
* ``"bigm"``: ``A_i p <= b_i + M_i (1 - z[k, i])`` with ``M_i`` per facet from the bounding box of
  all regions (a point always lies in that box). Small model, weak relaxation.

``transitions=True`` adds ``z[k+1, j] <= sum_{i ~ j} z[k, i]`` (a region may change only to an
overlapping one). In "segment" mode this is implied by the model (consecutive segments share a
point), so it only tightens the relaxation; in "waypoint" mode it is a restriction of the problem
and therefore off by default there.

The model is solved in scaled units (:class:`Scaling`): states and controls divided by a
power of ten near a tenth of the regions' extent, and the objective divided by a reference
value (the warm start's QP optimum, else the closed-form minimum-energy bound of
:func:`energy_bound`), so that the solver's absolute tolerances (SCIP: feasibility 1e-6, epsilon
1e-9) act on numbers of order one whatever the units of the problem. Every value handed back
(trajectory, objective, bound, incumbents) is in the problem's own units.

"optimal" is reported only when the solver stopped with a proof (SCIP: optimal or gap limit)
*and* ``objective - lower_bound <= mip_gap * max(|objective|, GAP_FLOOR)`` holds for the
returned (re-solved) objective and the solver's dual bound; otherwise a valid plan is
"feasible". ``stats`` states ``mip_gap_target``, ``gap_floor`` and ``gap``.

Solver calls run in a child process (``isolate=True``, default) so that a solver crash - SCIP's
Ipopt path can corrupt the heap on large MIQPs - is reported as ``status="error"`` instead of
taking the caller down. Every returned trajectory is re-solved as the fixed-assignment QP by
Clarabel (which can only lower the objective) and passed through :func:`jaxlns.plan.check_plan`.

One module beyond 500 lines: the model, its two formulations, each solver's run and the child
process that a time limit can stop are one solve, sharing the model's scaling and its warm
start.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from jaxlns.dynamics import energy_bound
from jaxlns.options import (
    MethodOptions,
    assignment,
    boolean,
    integer,
    mapping,
    number,
    option,
    region_mask,
    text,
)
from jaxlns.plan import GAP_FLOOR, Plan, check_plan, gap_proven, relative_gap
from jaxlns.problem import Problem, problem_from_dict

FORMULATIONS = ("hull", "bigm")
#: SCIP parameters always set. ``nlp/disable``: SCIP's NLP path (Ipopt) corrupts the heap on
#: 18-region MIQPs (pyscipopt 5.7 and 6.3); the quadratic objective reaches SCIP as a second-order
#: cone, which SCIP handles by outer approximation without an NLP solver.
SCIP_SAFE_PARAMS = {"nlp/disable": True}
#: the absolute floor of the relative gap's denominator: ``gap = (obj - lb) / max(|obj|, floor)``
#: the solver is asked for this share of ``mip_gap``, so that the certificate, re-measured on
#: the re-solved objective in the problem's units, still meets ``mip_gap``
SOLVER_GAP_SHARE = 0.5


@dataclasses.dataclass(frozen=True)
class MIQPOptions(MethodOptions):
    """Options of :func:`solve_miqp` and of the ``miqp`` method (all but ``time_limit``, which
    ``jaxlns.solve`` sets); a bad value raises :class:`jaxlns.options.OptionError`.

    ``solver``: "auto" (GUROBI when gurobipy has a licence, else SCIP), "SCIP", "GUROBI" or any
    MIQP-capable cvxpy solver name. ``formulation``: "bigm" or "hull" (module docstring).
    ``transitions``: add the region-transition constraints (None: in segment mode only).
    ``time_limit``: seconds (> 0). ``mip_gap``: the relative gap that proves optimality (>= 0).
    ``warm_start``: an assignment (n_assign,) handed to the solver as a starting incumbent.
    ``allowed``: (n_assign, N) bool, the regions each entry may take (LNS fixes entries by
    allowing one region); ``None`` allows all. ``isolate``: solve in a child process.
    ``threads``: solver threads (>= 1). ``solver_params``: extra solver parameters (a dict).
    ``verbose``: the solver's log on stdout.
    """

    METHOD: ClassVar[str] = "miqp"

    solver: str = option("auto", check=text())
    formulation: str = option("bigm", check=text(*FORMULATIONS))
    transitions: bool | None = option(None, check=boolean(none=True))
    time_limit: float = option(60.0, check=number(gt=0))
    mip_gap: float = option(1e-4, check=number(ge=0))
    warm_start: Any = option(None, check=assignment(none=True))
    allowed: Any = option(None, check=region_mask(none=True))
    isolate: bool = option(True, check=boolean())
    threads: int = option(1, check=integer(1))
    solver_params: dict = option(default_factory=dict, check=mapping)
    verbose: bool = option(False, check=boolean())


@dataclasses.dataclass(frozen=True)
class MIQPResult:
    """``status``: "optimal" | "feasible" | "infeasible" | "no_solution" | "error"."""

    status: str
    objective: float | None
    lower_bound: float | None
    regions: np.ndarray | None
    x: np.ndarray | None
    u: np.ndarray | None
    runtime_s: float
    stats: dict

    @property
    def gap(self) -> float | None:
        if self.objective is None or self.lower_bound is None:
            return None
        return relative_gap(self.objective, self.lower_bound)


def gurobi_available() -> bool:
    """True when gurobipy imports and a licence lets it build a model."""
    try:
        import gurobipy

        with gurobipy.Env(params={"OutputFlag": 0}) as env, gurobipy.Model(env=env):
            return True
    except Exception:
        return False


def resolve_solver(name: str) -> str:
    name = name.upper()
    if name == "AUTO":
        return "GUROBI" if gurobi_available() else "SCIP"
    import cvxpy as cp

    have = cp.installed_solvers()
    if name not in have:
        raise ValueError(f"MIQP solver {name!r} is not installed (installed: {', '.join(have)})")
    return name


# ---------------------------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------------------------
def big_m(problem: Problem) -> list[np.ndarray]:
    """Per region, per facet: ``max (a p - b)`` over the bounding box of all regions (>= 0),
    the maximum of a linear function over a box: at one of its ``2^d`` corners."""

    from jaxlns.graph import region_vertices

    pts = np.vstack([region_vertices(r) for r in problem.regions])
    lo, hi = pts.min(0), pts.max(0)
    corners = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    return [np.maximum((corners @ r.A.T - r.b).max(0), 0.0) + 1e-6 for r in problem.regions]


@dataclasses.dataclass(frozen=True)
class Scaling:
    """The model's units: ``x = length * x_model``, ``u = length * u_model`` (one factor for
    every state and control keeps the linear dynamics unchanged), and ``sum u'Ru = objective *
    (model objective)``."""

    length: float = 1.0
    objective: float = 1.0


def length_scale(problem: Problem) -> float:
    """A power of ten near a tenth of the largest side of the regions' bounding box (1 for the
    0..10 worlds of the generated families: their models are the unscaled ones)."""
    from jaxlns.graph import region_vertices

    pts = np.vstack([region_vertices(r) for r in problem.regions])
    if pts.size == 0:
        return 1.0
    L = float((pts.max(0) - pts.min(0)).max())
    if not np.isfinite(L) or L <= 0:
        return 1.0
    return float(10.0 ** round(np.log10(L / 10.0)))


def model_scaling(problem: Problem, reference: float | None = None) -> Scaling:
    """:class:`Scaling` of ``problem``'s model. ``reference``: an objective of the order of the
    optimum (a warm start's QP optimum); else :func:`energy_bound`. Kept within 1e-10..1e10 of
    ``length^2 * |R|``, the cost of a control of one model unit."""
    length = length_scale(problem)
    unit = length**2 * float(np.linalg.norm(problem.R, 2))
    ref = reference if reference is not None and np.isfinite(reference) and reference > 0 \
        else energy_bound(problem)
    if ref is None or not np.isfinite(ref) or ref <= 0:
        ref = unit
    return Scaling(length, float(np.clip(ref, 1e-10 * unit, 1e10 * unit)))


@dataclasses.dataclass
class Model:
    """The cvxpy problem and its variables (in the units of ``scaling``); ``hull[g][i]`` is the
    copy of point group ``g`` (segment starts, segment ends; or waypoints) for region ``i`` in
    the hull formulation."""

    prob: Any
    x: Any
    u: Any
    z: Any
    hull: list
    scaling: Scaling = dataclasses.field(default_factory=Scaling)

    def values_for(self, problem: Problem, regions: np.ndarray, x: np.ndarray, u: np.ndarray):
        """Values of every variable (model units) at the trajectory ``(x, u)`` (the problem's
        units) of assignment ``regions``."""
        K, N = problem.n_assign, problem.n_regions
        zv = np.zeros((K, N))
        zv[np.arange(K), regions] = 1.0
        x = np.asarray(x, float) / self.scaling.length
        u = np.asarray(u, float) / self.scaling.length
        vals = [(self.x, x), (self.u, u), (self.z, zv)]
        p = x[:, : problem.dim]
        groups = [p[: problem.T - 1], p[1:]] if problem.safety == "segment" else [p]
        for pts, copies in zip(groups, self.hull):
            for i, q in enumerate(copies):
                vals.append((q, pts * (regions == i)[:, None]))
        return vals


def build_model(problem: Problem, options: MIQPOptions, scaling: Scaling | None = None) -> Model:
    """The cvxpy model of the MIQP with ``options``' formulation, in the units of ``scaling``
    (default :func:`model_scaling`)."""
    import cvxpy as cp

    from jaxlns.graph import overlap_matrix

    sc = scaling if scaling is not None else model_scaling(problem)
    ell = sc.length
    T, nx, nu, N = problem.T, problem.nx, problem.nu, problem.n_regions
    K = problem.n_assign
    x = cp.Variable((T, nx), name="x")
    u = cp.Variable((T, nu), name="u")
    z = cp.Variable((K, N), boolean=True, name="z")
    h = 0.5 * problem.dt
    A, B = problem.A, problem.B
    cons = [
        x[1:] - x[:-1] == h * (x[1:] @ A.T + u[1:] @ B.T + x[:-1] @ A.T + u[:-1] @ B.T),
        x[0] == problem.x0 / ell,
        x[T - 1] == problem.xf / ell,
        cp.sum(z, axis=1) == 1,
    ]
    if problem.u_max is not None:
        cons.append(cp.abs(u) <= problem.u_max / ell)
    d = problem.dim
    if problem.v_max is not None and nx > d:  # every non-position state
        cons.append(cp.abs(x[:, d:]) <= problem.v_max / ell)
    if options.allowed is not None:
        allowed = np.asarray(options.allowed, bool)
        if allowed.shape != (K, N):
            raise ValueError(f"allowed must have shape ({K}, {N}), got {allowed.shape}")
        if not allowed.any(1).all():
            raise ValueError("allowed leaves some assignment entry with no region")
        if (~allowed).any():
            cons.append(cp.multiply((~allowed).astype(float), z) == 0)
    # the points each assignment entry constrains
    p = x[:, :d]
    groups = [p[: T - 1], p[1:]] if problem.safety == "segment" else [p]
    hull = []
    if options.formulation == "hull":
        for pts in groups:
            copies = []
            hull.append(copies)
            for i, reg in enumerate(problem.regions):
                q = cp.Variable((K, d), name=f"q{i}")
                copies.append(q)
                # A_i q_k <= b_i z_ki, for every k at once: (K, m_i)
                cons.append(q @ reg.A.T
                            <= cp.reshape(z[:, i], (K, 1), order="F") @ (reg.b / ell)[None, :])
            cons.append(pts == sum(copies))
    elif options.formulation == "bigm":
        M = big_m(problem)
        for pts in groups:
            for i, reg in enumerate(problem.regions):
                slack = cp.reshape(1 - z[:, i], (K, 1), order="F") @ (M[i] / ell)[None, :]
                cons.append(pts @ reg.A.T <= (reg.b / ell)[None, :] + slack)
    else:
        raise ValueError(f"formulation must be one of {FORMULATIONS}, got {options.formulation!r}")
    transitions = options.transitions
    if transitions is None:
        transitions = problem.safety == "segment"
    if transitions and K > 1:
        adj = overlap_matrix(problem).astype(float)  # includes the diagonal
        cons.append(z[1:] <= z[:-1] @ adj)
    # sum u'Ru / objective = sum |u_model L ell / sqrt(objective)|^2
    L = np.linalg.cholesky(problem.R) * (ell / np.sqrt(sc.objective))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u @ L)), cons)
    return Model(prob, x, u, z, hull, sc)


def _warm_scip_class():
    """cvxpy's SCIP interface with a warm start. cvxpy hands SCIP no starting point, so this
    subclass sets the given values of the model's own variables (columns found through
    ``var_id_to_col``) as a partial solution; SCIP's completion heuristic fills in the
    auxiliary columns of the cone reformulation and keeps it as the first incumbent."""
    from cvxpy.reductions.solvers.conic_solvers.scip_conif import SCIP

    class WarmSCIP(SCIP):
        def __init__(self, warm: dict[int, np.ndarray] | None, deadline: float | None):
            super().__init__()
            self._warm = warm
            self._deadline = deadline
            self.last_model = None

        def name(self):
            return "JAXLNS_SCIP"

        def _solve(self, model, variables, constraints, data, dims):
            import cvxpy.settings as cs

            self.last_model = model
            sol = super()._solve(model, variables, constraints, data, dims)
            # stopped by Ctrl-C with an incumbent: cvxpy calls that an error; it is a solution
            if model.getStatus() == "userinterrupt" and model.getNSols() > 0 and "primal" in sol:
                sol["status"] = cs.OPTIMAL_INACCURATE
            return sol

        def _set_params(self, model, verbose, solver_opts, data, dims):
            super()._set_params(model, verbose, solver_opts, data, dims)
            if self._deadline is not None:  # cvxpy's compilation has used part of the time
                model.setParam("limits/time", max(0.2, self._deadline - time.time()))
            started = os.environ.get("JAXLNS_MIQP_STARTED")
            if started:  # tells the parent that SCIP (which honours Ctrl-C) is running
                open(started, "w").close()
            if not self._warm:
                return
            col_of = data["param_prob"].var_id_to_col
            by_name = {v.name: v for v in model.getVars()}
            sol = model.createPartialSol()
            for vid, vals in self._warm.items():
                c0 = col_of.get(vid)
                if c0 is None:
                    continue
                for k, val in enumerate(vals):
                    var = by_name.get(f"x_{c0 + k}")
                    if var is not None:
                        model.setSolVal(sol, var, float(val))
            model.addSol(sol)

    return WarmSCIP


def _solve_here(problem: Problem, options: MIQPOptions, deadline: float | None = None,
                in_child: bool = False) -> dict:
    """Solve in this process; returns plain data (picklable). ``deadline``: wall-clock time
    (``time.time()``) by which the solver must stop. Two phases: the model and its warm start
    (:func:`_model_and_warm_start`), then the solver's run (:func:`_run_scip`,
    :func:`_run_gurobi`, :func:`_run_cvxpy`: whether it has a solution, its lower bound,
    whether it proved the optimum or infeasibility)."""
    t0 = time.perf_counter()
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    solver = resolve_solver(options.solver)
    model, scaling, warm_vals = _model_and_warm_start(problem, options)
    build_s = time.perf_counter() - t0
    solver_gap = float(options.mip_gap) * SOLVER_GAP_SHARE
    stats: dict[str, Any] = {"solver": solver, "formulation": options.formulation,
                             "build_s": build_s, "mip_gap_target": options.mip_gap,
                             "gap_floor": GAP_FLOOR, "solver_gap_limit": solver_gap,
                             "scaling": {"length": scaling.length,
                                         "objective": scaling.objective}}
    run = {"SCIP": _run_scip, "GUROBI": _run_gurobi}.get(solver, _run_cvxpy)
    has_sol, lb, proven, infeasible = run(model, options, warm_vals, stats, solver=solver,
                                          deadline=deadline, in_child=in_child)
    if lb is not None:
        lb *= scaling.objective
    out = {"lower_bound": lb, "proven": proven, "infeasible": infeasible, "stats": stats,
           "x": None, "u": None, "z": None}
    x = model.x
    if has_sol and x.value is not None:
        out.update(x=np.asarray(x.value) * scaling.length,
                   u=np.asarray(model.u.value) * scaling.length, z=np.asarray(model.z.value))
    stats["solve_s"] = time.perf_counter() - t0 - build_s
    return out


def _model_and_warm_start(problem: Problem, options: MIQPOptions):
    """The scaled cvxpy model and its warm start: ``(model, scaling, [(variable, value)] or
    None)``. A warm-start assignment is solved by Clarabel first: its trajectory scales the
    model and starts the solver; an infeasible one gives the assignment alone (the solver may
    still repair it)."""
    K = problem.n_assign
    qp = w = None
    if options.warm_start is not None:
        from jaxlns.qp.reference import solve_fixed  # cvxpy

        w = np.asarray(options.warm_start, int)
        if w.shape != (K,):
            raise ValueError(f"warm_start must have {K} entries, got shape {w.shape}")
        qp = solve_fixed(problem, w)
    scaling = model_scaling(problem, qp.objective if qp is not None and qp.status == "optimal"
                            else None)
    model = build_model(problem, options, scaling)
    warm_vals = None
    if qp is not None:
        if qp.status == "optimal":
            warm_vals = model.values_for(problem, w, qp.x, qp.u)
        else:
            warm_vals = model.values_for(problem, w, np.zeros((problem.T, problem.nx)),
                                         np.zeros((problem.T, problem.nu)))[2:3]
    return model, scaling, warm_vals


def _run_scip(model, options: MIQPOptions, warm_vals, stats: dict, *, solver: str,
              deadline: float | None, in_child: bool):
    """SCIP through cvxpy, warm-started and stopped at ``deadline`` by the class of
    :func:`_warm_scip_class`. ``(has_solution, scaled lower bound, proven, infeasible)``;
    its status, nodes, times and incumbents in ``stats``."""
    import cvxpy as cp

    build_s = stats["build_s"]
    params = {
        "limits/time": max(1.0, float(options.time_limit) - build_s),
        "limits/gap": stats["solver_gap_limit"],
        "limits/absgap": 0.0,
        "parallel/maxnthreads": int(options.threads),
        **SCIP_SAFE_PARAMS,
        # in this process Ctrl-C belongs to Python (the CLI's handler, or the disposition
        # the process was started with): SCIP's own handler, installed and restored around
        # every sub-solve, would take SIGINT even where it is ignored; Python raises
        # KeyboardInterrupt once SCIP returns (at most a sub-MIQP's limit later). The child
        # process keeps SCIP's handler: its parent stops it with SIGINT for its incumbent
        **({} if in_child else {"misc/catchctrlc": False}),
        **options.solver_params,
    }
    inst = _warm_scip_class()(
        None if warm_vals is None
        else {v.id: np.asarray(val, float).flatten(order="F") for v, val in warm_vals},
        deadline,
    )
    prob = model.prob
    try:
        prob.solve(solver=inst, verbose=options.verbose, scip_params=params)
        scip = prob.solver_stats.extra_stats["model"]
    except cp.error.SolverError:
        # cvxpy raises when SCIP stops without a solution (time limit, interrupt); the
        # SCIP model still says what happened
        scip = inst.last_model
        if scip is None:
            raise
    status = scip.getStatus()
    stats["solver_status"] = status
    stats["nodes"] = int(scip.getNNodes())
    stats["scip_s"] = float(scip.getSolvingTime())  # SCIP's clock: presolve included
    stats["presolve_s"] = float(scip.getPresolvingTime())
    # when each incumbent was found (SCIP's clock, from the start of its solve)
    try:
        sols = sorted((scip.getSolTime(q), scip.getSolObjVal(q)) for q in scip.getSols())
        stats["incumbents"] = [(build_s + t, v * stats["scaling"]["objective"])
                               for t, v in sols]
    except Exception:  # not every SCIP build keeps them
        pass
    has_sol = scip.getNSols() > 0 and model.x.value is not None
    lb = float(scip.getDualbound()) if status != "infeasible" else None
    if lb is not None:  # SCIP's infinity means no bound; u'Ru >= 0 bounds it below
        lb = None if not np.isfinite(lb) or abs(lb) >= 1e19 else max(lb, 0.0)
    if status == "userinterrupt" and not in_child:
        # SCIP took this process's Ctrl-C for itself; the caller must see it too
        raise KeyboardInterrupt
    return has_sol, lb, status in ("optimal", "gaplimit"), status == "infeasible"


def _run_gurobi(model, options: MIQPOptions, warm_vals, stats: dict, *, solver: str,
                deadline: float | None, in_child: bool):
    """Gurobi through cvxpy, its time limit what is left of ``deadline``; as
    :func:`_run_scip`."""
    import cvxpy as cp

    left = float(options.time_limit) - stats["build_s"] if deadline is None \
        else deadline - time.time()
    kw = {"TimeLimit": max(0.2, left), "MIPGap": stats["solver_gap_limit"], "MIPGapAbs": 0.0,
          "Threads": int(options.threads), **options.solver_params}
    for v, val in warm_vals or ():
        v.value = val
    prob = model.prob
    prob.solve(solver="GUROBI", verbose=options.verbose, warm_start=warm_vals is not None,
               **kw)
    stats["solver_status"] = prob.status
    try:
        lb = max(float(prob.solver_stats.extra_stats.ObjBound), 0.0)
    except Exception:
        lb = None
    return model.x.value is not None, lb, prob.status == cp.OPTIMAL, \
        prob.status == cp.INFEASIBLE


def _run_cvxpy(model, options: MIQPOptions, warm_vals, stats: dict, *, solver: str,
               deadline: float | None, in_child: bool):
    """Any other MIQP-capable cvxpy solver; as :func:`_run_scip`, its proven optimum the
    bound (a generic cvxpy solver reports no dual bound)."""
    import cvxpy as cp

    for v, val in warm_vals or ():
        v.value = val
    prob = model.prob
    prob.solve(solver=solver, verbose=options.verbose, warm_start=warm_vals is not None,
               **options.solver_params)
    stats["solver_status"] = prob.status
    proven = prob.status == cp.OPTIMAL
    lb = max(float(prob.value), 0.0) \
        if proven and prob.value is not None and np.isfinite(prob.value) else None
    return model.x.value is not None, lb, proven, prob.status == cp.INFEASIBLE


def _worker_main(in_path: str, out_path: str) -> None:
    """The child process: ``python -m jaxlns.miqp IN OUT`` reads the pickled request, solves,
    writes the pickled answer. A plain interpreter, not multiprocessing, so the caller's
    ``__main__`` is never re-imported (scripts without a main guard work)."""

    warnings.filterwarnings("ignore", module="cvxpy")
    # Ctrl-C reaches the child too; only SCIP should act on it (it installs its own handler
    # while it solves, stops and returns its incumbent), so Python here ignores it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if os.environ.get("JAXLNS_TEST_SOLVER_CRASH"):  # lets the tests play a solver crash
        os.abort()
    with open(in_path, "rb") as f:
        problem_dict, options, deadline = pickle.load(f)
    try:
        answer = ("ok", _solve_here(problem_from_dict(problem_dict), options, deadline,
                                    in_child=True))
    except BaseException as e:  # reported to the parent as a status, never raised across
        answer = ("error", f"{type(e).__name__}: {e}")
    tmp = out_path + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(answer, f)
    os.replace(tmp, out_path)


def _solve_isolated(problem: Problem, options: MIQPOptions, deadline: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="jaxlns-miqp-") as d:
        inp, out, err = Path(d) / "in.pkl", Path(d) / "out.pkl", Path(d) / "stderr.txt"
        started = Path(d) / "started"
        inp.write_bytes(pickle.dumps((problem.to_dict(), options, deadline)))
        env = dict(os.environ, JAXLNS_MIQP_STARTED=str(started))
        with open(err, "wb") as ferr:
            proc = subprocess.Popen([sys.executable, "-m", "jaxlns.miqp", str(inp), str(out)],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=ferr, env=env)
        # the child honours the time limit itself (SCIP's limit is set when it starts); if it is
        # still busy past the deadline (slow start-up on a loaded machine), SCIP is asked to
        # stop like Ctrl-C (it hands back its incumbent) or, not started yet, the child is
        # killed
        soft_stop = time.monotonic() + max(0.0, deadline - time.time()) + 0.2
        hard_stop = soft_stop + 60.0
        interrupted = hung = timed_out = False
        try:
            while proc.poll() is None:
                now = time.monotonic()
                if now > soft_stop and not timed_out:
                    timed_out = True
                    if started.exists():
                        proc.send_signal(signal.SIGINT)
                        hard_stop = min(hard_stop, now + 1.0)
                    else:
                        hard_stop = now
                if now > hard_stop:
                    hung = not timed_out
                    break
                try:
                    time.sleep(0.05)
                except KeyboardInterrupt:
                    # SIGINT/SIGTERM here: ask SCIP to stop (it returns its incumbent) and wait
                    # a little for that answer; before SCIP runs there is nothing to wait for
                    interrupted = True
                    if started.exists():
                        proc.send_signal(signal.SIGINT)
                        hard_stop = min(hard_stop, time.monotonic() + 5.0)
                    else:
                        hard_stop = time.monotonic()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
        msg = pickle.loads(out.read_bytes()) if out.exists() else None
        if interrupted:
            if msg is None or msg[0] != "ok":
                raise KeyboardInterrupt
            msg[1]["stats"]["interrupted"] = True
        if msg is None:
            code = proc.returncode
            if timed_out and not hung:
                return {"timeout": True}
            if hung:
                why = "the solver process hung past its time limit and was killed"
            elif code is not None and code < 0:
                why = f"the solver process died ({signal.Signals(-code).name})"
            else:
                why = f"the solver process died (exit code {code})"
            tail = err.read_text(errors="replace").strip().splitlines()[-1:] if err.exists() else []
            return {"crash": why + (f": {tail[0][:200]}" if tail else "")}
        if msg[0] == "error":
            return {"crash": msg[1]}
        return msg[1]


def solve_miqp(problem: Problem, options: MIQPOptions | None = None, **kw: Any) -> MIQPResult:
    """Solve the MIQP of ``problem``. Keyword arguments override fields of ``options``."""
    from jaxlns.qp.reference import solve_fixed

    options = dataclasses.replace(options or MIQPOptions(), **kw)  # checks the values of kw
    t0 = time.perf_counter()
    # the solver stops early enough to leave time for polishing and the hand-back
    deadline = time.time() + float(options.time_limit) * 0.97 - 0.2
    raw = (_solve_isolated(problem, options, deadline) if options.isolate
           else _solve_here(problem, options, deadline))
    if "timeout" in raw:
        return MIQPResult("no_solution", None, None, None, None, None, time.perf_counter() - t0,
                          {"solver": options.solver, "error": "the time limit passed before the "
                           "solver returned (start-up and model building included)"})
    if "crash" in raw:
        return MIQPResult("error", None, None, None, None, None, time.perf_counter() - t0,
                          {"error": raw["crash"], "solver": options.solver})
    stats = raw["stats"]
    lb = raw["lower_bound"]
    if raw["infeasible"]:
        return MIQPResult("infeasible", None, None, None, None, None,
                          time.perf_counter() - t0, stats)
    if raw["z"] is None:
        return MIQPResult("no_solution", None, lb, None, None, None,
                          time.perf_counter() - t0, stats)
    regions = np.argmax(raw["z"], axis=1).astype(int)
    x, u = raw["x"], raw["u"]
    # polish: the exact QP of the solver's assignment, by Clarabel
    qp = solve_fixed(problem, regions)
    candidates = []
    if qp.status == "optimal":
        candidates.append((qp.objective, qp.x, qp.u, "clarabel"))
    candidates.append((float(np.einsum("ti,ij,tj->", u, problem.R, u)), x, u, "solver"))
    for obj, xc, uc, src in sorted(candidates, key=lambda c: c[0]):
        plan = Plan.found("miqp", obj, regions, xc, uc, lower_bound=lb)
        if check_plan(problem, plan).valid:
            stats["trajectory_from"] = src
            if lb is not None and np.isfinite(lb):
                lb = min(lb, obj)  # the bound is proven to the solver's tolerance
                stats["gap"] = relative_gap(obj, lb)
            else:
                lb = None
            # "optimal" needs the solver's proof and the gap, re-measured here on the returned
            # objective: a solver's absolute tolerances can end a solve far from the target
            status = "feasible"
            if raw["proven"]:
                if gap_proven(obj, lb, float(options.mip_gap)):
                    status = "optimal"
                else:
                    stats["not_proven"] = (
                        "the solver reported an optimum, but the gap of the returned "
                        f"objective to its bound is above the target {options.mip_gap:g}")
            return MIQPResult(status, obj, lb, regions, xc, uc, time.perf_counter() - t0, stats)
    stats["error"] = "the solver's solution failed the plan check"
    return MIQPResult("error", None, lb, None, None, None, time.perf_counter() - t0, stats)


if __name__ == "__main__":
    import sys

    _worker_main(sys.argv[1], sys.argv[2])

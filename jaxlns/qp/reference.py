"""Reference solver of the fixed-assignment subproblem: a sparse QP handed to Clarabel.

For a fixed assignment ``s`` (SPEC §1) the MIQP is the convex QP

.. math::
    \\min_{x,u} \\sum_t u_t^T R u_t \\quad \\text{s.t. trapezoid dynamics},\\ x_0 = x0,\\
    x_{T-1} = xf,\\ |u| \\le u_{max},\\ |x_{k \\ge d}| \\le v_{max},\\
    A_{s_t} p_t \\le b_{s_t}\\ (\\text{and } A_{s_t} p_{t+1} \\le b_{s_t} \\text{ in segment mode}).

The matrices are built directly (scipy.sparse, variables ``v = [vec(x), vec(u)]``, row-major)
rather than through cvxpy, so a caller solving many QPs pays Clarabel's solve time and a cheap
assembly, nothing more. :func:`build_qp` and :func:`solve_built` split the two for benchmarks.
Clarabel proves infeasibility with a certificate; that is reported as ``status="infeasible"``.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import clarabel
import numpy as np
import scipy.sparse as sp

from jaxlns.dynamics import bound_rows, dynamics_rows
from jaxlns.problem import Problem


@dataclasses.dataclass(frozen=True)
class QPResult:
    """``status``: "optimal", "infeasible" or "error"; ``x``: (T, nx), ``u``: (T, nu)."""

    status: str
    objective: float
    x: np.ndarray | None
    u: np.ndarray | None
    solve_time: float
    solver_status: str = ""


@dataclasses.dataclass(frozen=True)
class BuiltQP:
    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    cones: list
    T: int
    nx: int
    nu: int


@functools.lru_cache(maxsize=16)
def _region_table(problem: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every region's rows stacked: ``(A (M, d), b (M,), start (N+1,))``, region ``i`` owning
    rows ``start[i]:start[i+1]`` (kept per problem object, like :func:`_fixed_parts`)."""
    A = np.vstack([np.asarray(r.A, float) for r in problem.regions])
    b = np.concatenate([np.asarray(r.b, float) for r in problem.regions])
    start = np.r_[0, np.cumsum([len(r.b) for r in problem.regions])]
    return A, b, start


def _region_rows(problem: Problem, regions: np.ndarray) -> tuple[sp.spmatrix, np.ndarray]:
    """Inequality rows ``H v <= h`` of the safety constraints for assignment ``regions``:
    for each constrained point (segment mode: both ends of every segment, the first ends then
    the second; waypoint mode: every waypoint) its region's rows on the point's position."""
    T, nx, nu = problem.T, problem.nx, problem.nu
    d = problem.dim
    regions = np.asarray(regions, int)
    if problem.safety == "segment":
        ks = np.r_[np.arange(T - 1), np.arange(T - 1)]
        ts = np.r_[np.arange(T - 1), np.arange(1, T)]
    else:
        ks = ts = np.arange(T)
    At, bt, start = _region_table(problem)
    reg = regions[ks]
    counts = start[reg + 1] - start[reg]
    # the table rows of each point's region, in order
    offs = np.repeat(start[reg] - np.r_[0, np.cumsum(counts)[:-1]], counts)
    src = np.arange(int(counts.sum())) + offs
    point_t = np.repeat(ts, counts)
    r = len(src)
    rows = np.repeat(np.arange(r), d)
    cols = (point_t[:, None] * nx + np.arange(d)[None, :]).ravel()
    vals = At[src].ravel()
    H = sp.csr_matrix((vals, (rows, cols)), shape=(r, T * (nx + nu)))
    return H, bt[src]


@functools.lru_cache(maxsize=16)
def _fixed_parts(problem: Problem):
    """What does not depend on the assignment: the cost, the dynamics and the bounds (kept
    per problem object, which hashes by identity: the dynamics rows take two thirds of the
    assembly time of a T=50 QP)."""
    T, nx = problem.T, problem.nx
    P = sp.block_diag(
        [sp.csr_matrix((T * nx, T * nx)), sp.kron(sp.eye(T), 2.0 * problem.R)], format="csc"
    )
    G, g = dynamics_rows(problem)
    Bd, bd = bound_rows(problem)
    return P, G.tocsr(), g, Bd.tocsr(), bd


def build_qp(problem: Problem, regions) -> BuiltQP:
    """Clarabel data ``min 1/2 v'Pv  s.t.  A v + s = b, s in cones`` for one assignment."""
    regions = np.asarray(regions, int)
    if regions.shape != (problem.n_assign,):
        raise ValueError(
            f"regions must have {problem.n_assign} entries ({problem.safety} mode), "
            f"got shape {regions.shape}"
        )
    if np.any((regions < 0) | (regions >= problem.n_regions)):
        raise ValueError(f"regions must lie in 0..{problem.n_regions - 1}")
    P, G, g, Bd, bd = _fixed_parts(problem)
    T, nx, nu = problem.T, problem.nx, problem.nu
    H, h = _region_rows(problem, regions)
    A = sp.vstack([G, H, Bd], format="csc")
    b = np.concatenate([g, h, bd])
    cones = [clarabel.ZeroConeT(G.shape[0]), clarabel.NonnegativeConeT(H.shape[0] + Bd.shape[0])]
    return BuiltQP(P, np.zeros(P.shape[0]), A, b, cones, T, nx, nu)


def _settings(verbose: bool = False) -> clarabel.DefaultSettings:
    s = clarabel.DefaultSettings()
    s.verbose = verbose
    s.presolve_enable = True
    return s


def solve_built(qp: BuiltQP, settings: clarabel.DefaultSettings | None = None) -> QPResult:
    """Solve prebuilt data; ``solve_time`` is Clarabel's own."""
    t0 = time.perf_counter()
    solver = clarabel.DefaultSolver(qp.P, qp.q, qp.A, qp.b, qp.cones, settings or _settings())
    sol = solver.solve()
    elapsed = time.perf_counter() - t0
    st = str(sol.status)
    n_x = qp.T * qp.nx
    if st in ("Solved", "AlmostSolved"):
        v = np.asarray(sol.x)
        x = v[:n_x].reshape(qp.T, qp.nx)
        u = v[n_x:].reshape(qp.T, qp.nu)
        return QPResult("optimal", float(2 * sol.obj_val), x, u, elapsed, st)
    if st in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        return QPResult("infeasible", float("inf"), None, None, elapsed, st)
    return QPResult("error", float("inf"), None, None, elapsed, st)


def solve_fixed(problem: Problem, regions) -> QPResult:
    """Solve the fixed-assignment QP of ``regions`` (int, (n_assign,)) with Clarabel.

    The objective returned is recomputed from ``u`` (``sum u'Ru``), so it matches the plan check.
    """
    res = solve_built(build_qp(problem, regions))
    if res.u is not None:
        obj = float(np.einsum("ti,ij,tj->", res.u, problem.R, res.u))
        res = dataclasses.replace(res, objective=obj)
    return res

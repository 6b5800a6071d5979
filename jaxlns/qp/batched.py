"""Batched fixed-assignment QPs in JAX: ``solve_fixed_batch(problem, regions)`` (SPEC §5).

For every row ``s`` of ``regions`` (B, n_assign) the fixed-assignment subproblem of SPEC §1

.. math::
    \\min_{x,u} \\sum_t u_t^T R u_t \\ \\text{s.t.}\\ x_{t+1} = M x_t + N(u_t + u_{t+1}),\\
    x_0 = x0,\\ x_{T-1} = xf,\\ |u| \\le u_{max},\\ |x_{k\\ge2}| \\le v_{max},\\
    p \\in R_{s_t}\\ \\text{for the points of every assignment entry}

is solved by a **dual active-set method** (Goldfarb-Idnani) on the Green's function of the
*unconstrained* equality QP. That QP (dynamics and boundary states only) is the same for every
sequence: its Riccati gains, its optimum ``y*`` and its (T·ny)² Green's function ``Gpos``
(``y = y* - Gpos f`` for a force ``f`` on ``y``) are computed once per problem on the host.
Every sequence starts from ``y*`` with an empty active set. A *search* computes the exact
trajectory of the multipliers (one linear pass with forces ``C_J' λ``: the base LQ problem has
no state weight, so it is an LTI recursion, run blocked in ~2√T sequential steps) and the
values of all constraints; the most violated constraint of each of a few time windows becomes a
candidate. The *cheap iterations* that follow need no trajectory: a candidate enters if it is
still violated (its value ``c y* - d - S_p'λ`` from its Schur column ``S_p = C Gpos c_p'``,
``k`` gathers of ``Gpos``) and its multiplier rises while the active set stays tight, dropping a
multiplier that reaches zero (any violated constraint may enter: the dual objective still
rises). The inverse of the active set's Schur complement ``S_JJ = C_J Gpos C_J'`` is kept by
rank-one updates (O(k²) per step); with ``refactor``, in the last compaction stage, where the
few long-running sequences end up, it is recomputed from scratch every few searches and the
tight set re-tightened (:func:`_refactor`), since rounding builds up in nearly dependent active
sets. Multipliers
stay ``>= 0``, so when a search finds nothing
violated the point satisfies KKT: it is the QP optimum (``converged``). All arrays have the batch
as the last (wide) axis; a large batch iterates as cache-sized blocks, and when few sequences
remain live they are moved to a batch ``shrink`` times smaller (down to 16), so a handful of
hard or infeasible sequences never make the whole batch iterate. In blocks of 256 sequences or
more the cheap iterations run on the first third or two thirds of the slots while no sequence
of the block can outgrow them (the rank-one updates cost t², not k²). ``converged`` also
needs the duality gap ``sum lam_j (d_j - c_j y)`` of the final trajectory to be small: it bounds
the distance to the optimum even where rounding in a nearly dependent active set broke the
tightness the iterations assume (the sequence is then feasible but not ``converged``).

The returned trajectory is re-checked with the exact rule of SPEC §1 (trapezoid residual /
(1+max|x|), boundary, bounds, ``A_i p - b_i``, all at 0.9·1e-5 so rounding never disagrees with
:func:`jaxlns.plan.check_plan`); a sequence that fails it is ``feasible=False``,
``objective=inf``. Infeasible assignments (jumps between disjoint regions, goal out of reach)
therefore never pass: they are screened (end points, region overlaps), found by the dual method
(no dual step possible), or fail the check.

Importing this module turns on ``jax_enable_x64``: the solver runs in float64 by default.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from jaxlns.graph import overlap_matrix  # noqa: E402
from jaxlns.plan import TOL_BOUND, TOL_BOUNDARY, TOL_DYN, TOL_REGION  # noqa: E402
from jaxlns.problem import Problem  # noqa: E402
from jaxlns.qp.arrays import ProblemArrays, to_arrays  # noqa: E402

#: internal safety factor on the SPEC §1 tolerances: a "feasible" here is feasible there
CHECK_MARGIN = 0.9
#: "converged" needs a duality gap below this, relative to 1 + objective
GAP_TOL = 1e-6
#: the refactorization touches only sequences that have taken this many steps (fewer rank-one
#: updates have not accumulated rounding worth the cost, or the perturbation)
REFACTOR_STEPS = 24


# ---------------------------------------------------------------------------------------------
# options, results
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BatchOptions:
    """Solver settings (hashable: they are static arguments of the jitted solver).

    k_active: active constraints the dual active-set method can hold per sequence (slots)
    rounds:  dual active-set iterations (cap for the whole batch)
    chunk:   largest batch solved in one call; larger batches are split
    shard:   spread the batch over all local devices (jax.sharding) when there are several
    candidates: entering candidates per search (the most violated constraint of each of this
             many time windows)
    inner:   cheap iterations (no trajectory) per search
    block:   a larger batch iterates as blocks of this many sequences (cache-sized; 0: never)
    shrink:  compaction factor: live sequences move to a batch this many times smaller
             (0, the default: 2 for batches of 1024 or more, where the finer stages pay for
             their longer compilation, else 4)
    refactor: in the last compaction stage, every this many searches recompute the inverse
             Schur complement from scratch and re-tighten the active set of the sequences
             that have taken REFACTOR_STEPS steps (0, the default: never; 4 settles the rare
             nearly dependent active sets of the hard family, at +35-65% time on its
             batches of 128)
    """

    k_active: int = 48
    rounds: int = 100
    chunk: int = 2048
    shard: bool = True
    candidates: int = 3
    inner: int = 3
    block: int = 256
    shrink: int = 0
    refactor: int = 0


class BatchResult(NamedTuple):
    """Result of :func:`solve_fixed_batch`; host numpy arrays, B = number of assignments.

    objective: (B,) ``sum u'Ru`` of the returned trajectory; ``inf`` where not feasible
    feasible:  (B,) bool, the trajectory is valid within the tolerances of SPEC §1
    violation: (B,) largest violation of the returned trajectory (dynamics scaled as in §1)
    x, u:      (B, T, nx), (B, T, nu)
    converged: (B,) bool, optimality is proved: no constraint violated, multipliers >= 0 and a
               duality gap ``<= GAP_TOL (1 + objective)``
    iterations: (B,) dual active-set iterations used
    gap:       (B,) duality gap of the returned trajectory and multipliers, an upper bound on
               ``objective - QP optimum`` where feasible
    """

    objective: np.ndarray
    feasible: np.ndarray
    violation: np.ndarray
    x: np.ndarray
    u: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    gap: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# host side: Riccati factorisation of the batch-independent LQ problem
# ---------------------------------------------------------------------------------------------
class Gains(NamedTuple):
    """Factored LQ tracking problem ``min sum u'Ru + 1/2 sum_t y_t' diag(W_t) y_t + h_t'y_t``,
    ``y_t = (x_t, u_t)``, in the coordinates ``z_t = x_t - N u_t`` where the trapezoid rule is
    the LTI system ``z_{t+1} = M z_t + Bd u_t``, ``Bd = (M + I) N``.

    K: (T, nu, nx) feedback gains, Qi: (T, nu, nu) inverse control Hessians (entry 0 unused),
    G0: (nu, nu), c0: (nu,) stage-0 solve (x_0 = x0 fixed), Vx: (T, nx, nx), Vu: (T, nu, nx)
    response to the terminal multiplier, XVinv: (nx, nx)."""

    M: jnp.ndarray
    N: jnp.ndarray
    Bd: jnp.ndarray
    K: jnp.ndarray
    Qi: jnp.ndarray
    G0: jnp.ndarray
    c0: jnp.ndarray
    x0: jnp.ndarray
    xf: jnp.ndarray
    Vx: jnp.ndarray
    Vu: jnp.ndarray
    XVinv: jnp.ndarray


def _riccati(pa: ProblemArrays, W: np.ndarray) -> Gains:
    """Backward Riccati recursion for weights ``W``: (T, nx+nu) on ``y_t = (x_t, u_t)``."""
    M, N, R = pa.M, pa.N, pa.R
    nx, nu = N.shape
    T = W.shape[0]
    Bd = (M + np.eye(nx)) @ N
    O = np.block([[np.eye(nx), N], [np.zeros((nu, nx)), np.eye(nu)]])  # (z,u) -> (x,u)
    K = np.zeros((T, nu, nx))
    Qi = np.zeros((T, nu, nu))
    P = np.zeros((nx, nx))
    for t in range(T - 1, 0, -1):
        H = O.T @ np.diag(W[t]) @ O
        H[nx:, nx:] += 2 * R
        Qzz = H[:nx, :nx] + M.T @ P @ M
        Quu = H[nx:, nx:] + Bd.T @ P @ Bd
        Quz = H[nx:, :nx] + Bd.T @ P @ M
        Qi[t] = np.linalg.inv(0.5 * (Quu + Quu.T))
        K[t] = -Qi[t] @ Quz
        P = Qzz + Quz.T @ K[t]
        P = 0.5 * (P + P.T)
    G0 = np.linalg.inv(2 * R + np.diag(W[0, nx:]) + N.T @ P @ N)
    c0 = N.T @ P @ M @ pa.x0
    g = Gains(M=M, N=N, Bd=Bd, K=K, Qi=Qi, G0=G0, c0=c0, x0=pa.x0, xf=pa.xf,
              Vx=np.zeros((T, nx, nx)), Vu=np.zeros((T, nu, nx)), XVinv=np.eye(nx))
    # response to a terminal multiplier: a homogeneous pass (x0 = 0) with h = e_i on x_{T-1}
    hy = np.zeros((T, nx + nu, nx))
    hy[T - 1, :nx] = np.eye(nx)
    xv, uv = _np_pass(g._replace(c0=0 * c0, x0=0 * pa.x0), hy, terminal=False)
    # a pseudo-inverse: with (A, B) not controllable (a constant or decaying state no control
    # reaches) the terminal response is singular, and no multiplier acts in those directions;
    # there x_{T-1} = xf either holds by itself or fails the final check (infeasible)
    return g._replace(Vx=xv, Vu=uv, XVinv=np.linalg.pinv(xv[-1], rcond=1e-13))


def _np_pass(g: Gains, hy: np.ndarray, terminal: bool = True):
    """numpy twin of :func:`lq_pass` (host precomputation); ``hy``: (T, ny, B)."""
    nx = g.M.shape[0]
    T = hy.shape[0]
    hx = hy[:, :nx]
    hu = np.einsum("xu,txb->tub", g.N, hx) + hy[:, nx:]
    p = np.zeros((nx, hy.shape[2]))
    k = np.zeros((T,) + hu.shape[1:])
    for t in range(T - 1, 0, -1):
        qz = hx[t] + g.M.T @ p
        qu = hu[t] + g.Bd.T @ p
        k[t] = -g.Qi[t] @ qu
        p = qz + g.K[t].T @ qu
    u = np.zeros_like(k)
    z = np.zeros((T, nx, hy.shape[2]))
    u[0] = -g.G0 @ (g.c0[:, None] + hu[0] - g.N.T @ hx[0] + g.N.T @ p)
    z[0] = g.x0[:, None] - g.N @ u[0]
    for t in range(1, T):
        z[t] = g.M @ z[t - 1] + g.Bd @ u[t - 1]
        u[t] = g.K[t] @ z[t] + k[t]
    x = z + np.einsum("xu,tub->txb", g.N, u)
    if terminal:
        nu_ = g.XVinv @ (g.xf[:, None] - x[-1])
        x = x + np.einsum("txn,nb->txb", g.Vx, nu_)
        u = u + np.einsum("tun,nb->tub", g.Vu, nu_)
    return x, u


def lq_pass(g: Gains, hy: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Solve the factored LQ problem for linear terms ``hy``: (T, ny, B) -> x (T, nx, B),
    u (T, nu, B); exact dynamics and boundary states (one backward, one forward scan)."""
    nx = g.M.shape[0]
    hx = hy[:, :nx]
    hu = jnp.einsum("xu,txb->tub", g.N, hx) + hy[:, nx:]

    def back(p, inp):
        hx_t, hu_t, K_t, Qi_t = inp
        qu = hu_t + g.Bd.T @ p
        return hx_t + g.M.T @ p + K_t.T @ qu, -(Qi_t @ qu)

    p0 = jnp.zeros((nx, hy.shape[2]), hy.dtype)
    p1, ks = lax.scan(back, p0, (hx[1:], hu[1:], g.K[1:], g.Qi[1:]), reverse=True)
    # stage 0: x_0 = x0 is fixed, so only u_0 is free (z_0 = x0 - N u_0)
    u0 = -(g.G0 @ (g.c0[:, None] + hy[0, nx:] + g.N.T @ p1))
    z0 = g.x0[:, None] - g.N @ u0

    def fwd(carry, inp):
        z, u = carry
        K_t, k_t = inp
        z = g.M @ z + g.Bd @ u
        u = K_t @ z + k_t
        return (z, u), (z, u)

    _, (zs, us) = lax.scan(fwd, (z0, u0), (g.K[1:], ks))
    z = jnp.concatenate([z0[None], zs])
    u = jnp.concatenate([u0[None], us])
    x = z + jnp.einsum("xu,tub->txb", g.N, u)
    nu_ = g.XVinv @ (g.xf[:, None] - x[-1])
    x = x + jnp.einsum("txn,nb->txb", g.Vx, nu_)
    u = u + jnp.einsum("tun,nb->tub", g.Vu, nu_)
    return x, u


# ---------------------------------------------------------------------------------------------
# per-problem solver data
# ---------------------------------------------------------------------------------------------
class SolverData(NamedTuple):
    """Everything the jitted solver needs about one problem (device arrays)."""

    pa: ProblemArrays
    base: Gains  # Riccati of the unconstrained equality QP (weights 0)
    Gpos: jnp.ndarray  # (T*ny, T*ny) response of y to a unit force on y (PSD)
    vstar: jnp.ndarray  # (T*ny,) unconstrained optimum, y flattened t-major
    lo: jnp.ndarray  # (ny,) box bounds of y_t
    hi: jnp.ndarray
    overlap: jnp.ndarray  # (N, N) bool, regions i and j intersect
    box_lo: jnp.ndarray  # (N, 2) bounding boxes of the regions (padded by a margin)
    box_hi: jnp.ndarray
    step: jnp.ndarray  # (2,) bound on |p_{t+1} - p_t| per axis (0 where no reach screen)
    reach_tol: jnp.ndarray  # () slack of the reach test's L_t <= H_t (rounding in t * step)


@dataclasses.dataclass(frozen=True)
class _Static:
    T: int
    nx: int
    nu: int
    n_pts: int  # points per assignment entry: 2 (segment) or 1 (waypoint)
    box: tuple  # components of y_t with bounds
    opts: BatchOptions
    reach: bool = False  # the position steps are bounded: screen with the reach test


def _ny(st: _Static) -> int:
    return st.nx + st.nu


def prepare(problem: Problem, options: BatchOptions | None = None):
    """Host precomputation for one problem: ``(SolverData, static)``; reuse it across calls."""
    opts = options or BatchOptions()
    pa = to_arrays(problem)
    T, nx, nu = problem.T, problem.nx, problem.nu
    ny = nx + nu
    n_pts = 2 if problem.safety == "segment" else 1
    base = _riccati(pa, np.zeros((T, ny)))
    # no state weight: the gains vanish and the device pass is the LTI recursion of base_pass
    assert not np.any(base.K) and np.allclose(base.Qi[1:], base.G0) and not np.any(base.c0)
    # Green's function of the unconstrained QP: y = vstar - Gpos f for a force f on y
    eye = np.eye(T * ny).reshape(T * ny, T, ny).transpose(1, 2, 0)
    hom = base._replace(c0=0 * base.c0, x0=0 * pa.x0, xf=0 * pa.xf)
    gx, gu = _np_pass(hom, eye)
    Gpos = -np.concatenate([gx, gu], axis=1).transpose(0, 1, 2).reshape(T * ny, T * ny)
    Gpos = 0.5 * (Gpos + Gpos.T)
    vx, vu = _np_pass(base, np.zeros((T, ny, 1)))
    vstar = np.concatenate([vx, vu], axis=1)[:, :, 0].reshape(-1)
    lo = np.full(ny, -np.inf)
    hi = np.full(ny, np.inf)
    if np.isfinite(pa.v_max) and nx > 2:
        lo[2:nx], hi[2:nx] = -pa.v_max, pa.v_max
    if np.isfinite(pa.u_max):
        lo[nx:], hi[nx:] = -pa.u_max, pa.u_max
    step, box_lo, box_hi, reach_tol = _reach_bounds(pa, T)
    data = SolverData(pa=pa, base=base, Gpos=Gpos, vstar=vstar, lo=lo, hi=hi,
                      overlap=overlap_matrix(problem), box_lo=box_lo, box_hi=box_hi,
                      step=np.where(np.isfinite(step), step, 0.0), reach_tol=reach_tol)
    data = jax.tree_util.tree_map(jnp.asarray, data)
    box = tuple(int(i) for i in np.nonzero(np.isfinite(hi))[0])
    return data, _Static(T=T, nx=nx, nu=nu, n_pts=n_pts, box=box, opts=opts,
                         reach=bool(np.all(np.isfinite(step))))


def _reach_bounds(pa: ProblemArrays, T: int):
    """For the reach screen: a bound on the position step ``|p_{t+1} - p_t|`` per axis, the
    regions' bounding boxes, each widened by a margin that covers rounding, and the slack of
    the test ``L_t <= H_t`` (rounding in ``t * step``).

    The trapezoid rule gives ``p_{t+1} - p_t = dt/2 (pdot_t + pdot_{t+1})``. Where the rows of
    ``pdot = A x + B u`` for the position read only non-position states, which ``v_max`` bounds
    (the boundary states may exceed it), ``|pdot_k| <= sum_j |A_kj| vm``, so each step moves
    at most ``dt`` times that. Otherwise the bound is ``inf`` and the screen is off."""
    A, B = np.asarray(pa.A, float), np.asarray(pa.B, float)
    nx = A.shape[0]
    scale = 1.0 + max(np.abs(pa.verts).max(), np.abs(pa.x0[:2]).max(), np.abs(pa.xf[:2]).max())
    eps = 1e-7 * scale
    box_lo, box_hi = pa.verts.min(axis=1) - eps, pa.verts.max(axis=1) + eps
    step = np.full(2, np.inf)
    if np.isfinite(pa.v_max) and nx > 2:
        vm = max(float(pa.v_max), np.abs(pa.x0[2:]).max(), np.abs(pa.xf[2:]).max())
        pure = ~np.any(A[:2, :2], axis=1) & ~np.any(B[:2], axis=1)
        rate = np.abs(A[:2, 2:]).sum(axis=1) * vm
        step = np.where(pure, float(pa.dt) * rate * (1 + 1e-9) + eps, np.inf)
    span = 1.0 + np.abs(box_lo).max() + np.abs(box_hi).max() + T * np.where(
        np.isfinite(step), step, 0.0).max()
    return step, box_lo, box_hi, np.array(1e-9 * span)


# ---------------------------------------------------------------------------------------------
# device side (batch = last axis everywhere)
# ---------------------------------------------------------------------------------------------
class _Reg(NamedTuple):
    """Facets of the assigned region of every entry: ``A0 p_x + A1 p_y <= b``, (n, m, B)."""

    A0: jnp.ndarray
    A1: jnp.ndarray
    b: jnp.ndarray


def _gather_regions(pa: ProblemArrays, s: jnp.ndarray) -> _Reg:
    """``s``: (n_assign, B) int (one gather per call, outside the iterations)."""

    def g(a):  # (N, m) -> (n, m, B)
        return jnp.transpose(a[s], (0, 2, 1))

    return _Reg(A0=g(pa.facets_A[:, :, 0]), A1=g(pa.facets_A[:, :, 1]), b=g(pa.facets_b))


def _copies(st: _Static, p: jnp.ndarray) -> jnp.ndarray:
    """Position component ``p`` (T, B) at every (entry, point): (n_assign, P, B)."""
    if st.n_pts == 2:
        return jnp.stack([p[:-1], p[1:]], axis=1)
    return p[:, None]


def _facet_values(st: _Static, reg: _Reg, x: jnp.ndarray) -> jnp.ndarray:
    """``A_i p - b_i`` at every (entry, point, facet): (n_assign, P, m, B)."""
    px, py = _copies(st, x[:, 0]), _copies(st, x[:, 1])
    return (reg.A0[:, None] * px[:, :, None] + reg.A1[:, None] * py[:, :, None]
            - reg.b[:, None])


def _mat(M: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """``M @ x_t`` for x (T, n, B) with a tiny constant M, as broadcast products (XLA's CPU
    batched dots are slow for these shapes)."""
    return sum(M[None, :, j, None] * x[:, j][:, None] for j in range(M.shape[1]))


def _argmax0(v: jnp.ndarray):
    """``(max, first argmax)`` over axis 0: two plain reductions (XLA's CPU argmax over a
    major axis is several times slower)."""
    m = jnp.max(v, axis=0)
    i = jnp.min(jnp.where(v == m[None], jnp.arange(v.shape[0])[:, None], v.shape[0]), axis=0)
    return m, jnp.minimum(i, v.shape[0] - 1)


class _Check(NamedTuple):
    valid: jnp.ndarray  # (B,)
    violation: jnp.ndarray  # (B,)
    objective: jnp.ndarray  # (B,)


def check_batch(data: SolverData, st: _Static, reg: _Reg, x, u) -> _Check:
    """The validity rule of SPEC §1 in JAX, per sequence; x: (T, nx, B), u: (T, nu, B)."""
    pa = data.pa
    h = 0.5 * pa.dt
    f = _mat(pa.A, x) + _mat(pa.B, u)
    res = x[1:] - x[:-1] - h * (f[1:] + f[:-1])
    scale = 1.0 + jnp.max(jnp.abs(x), axis=(0, 1))
    dyn = jnp.max(jnp.abs(res), axis=(0, 1)) / scale
    bnd = jnp.maximum(jnp.max(jnp.abs(x[0] - pa.x0[:, None]), axis=0),
                      jnp.max(jnp.abs(x[-1] - pa.xf[:, None]), axis=0))
    ub = jnp.max(jnp.abs(u), axis=(0, 1)) - pa.u_max
    vb = jnp.max(jnp.abs(x[:, 2:]), axis=(0, 1)) - pa.v_max if st.nx > 2 else -jnp.inf + 0 * dyn
    rg = jnp.max(_facet_values(st, reg, x), axis=(0, 1, 2))
    c = CHECK_MARGIN
    finite = jnp.all(jnp.isfinite(x), axis=(0, 1)) & jnp.all(jnp.isfinite(u), axis=(0, 1))
    valid = (finite & (dyn <= c * TOL_DYN) & (bnd <= c * TOL_BOUNDARY) & (ub <= c * TOL_BOUND)
             & (vb <= c * TOL_BOUND) & (rg <= c * TOL_REGION))
    viol = jnp.maximum(jnp.maximum(dyn, bnd), jnp.maximum(jnp.maximum(ub, vb), rg))
    viol = jnp.where(finite, jnp.maximum(viol, 0.0), jnp.inf)
    obj = jnp.sum(u * _mat(pa.R, u), axis=(0, 1))
    return _Check(valid=valid, violation=viol, objective=obj)


class _Dual(NamedTuple):
    """State of the dual active-set method (Goldfarb-Idnani), k slots per sequence, batch last.

    A constraint is ``c0 y[i0] + c1 y[i1] <= d`` on ``y`` (T*ny) flattened t-major; its index
    ``sel`` numbers the facets first (entry, point, facet), then the boxes (time, upper/lower,
    bounded component). ``cand`` holds the entering candidates of the last search (one per
    time window, most violated first) that the cheap iterations take in turn."""

    asg: jnp.ndarray  # (n_assign, B) int: the region of every entry
    sel: jnp.ndarray  # (k, B) constraint in each slot
    i0: jnp.ndarray  # (k, B)
    i1: jnp.ndarray
    c0: jnp.ndarray
    c1: jnp.ndarray
    d: jnp.ndarray
    on: jnp.ndarray  # (k, B) slot in use (tight, or the pending one)
    pend: jnp.ndarray  # (k, B) the constraint being added (at most one)
    lam: jnp.ndarray  # (k, B) multipliers, >= 0
    H: jnp.ndarray  # (k, k, B) inverse of S_JJ = C_J Gpos C_J' on the tight slots, else 0
    Sp: jnp.ndarray  # (k, B) C_slots Gpos c_p' of the pending constraint p (its own slot: S_pp)
    gp: jnp.ndarray  # (B,) value c_p y - d_p of the pending constraint at the current point
    tol: jnp.ndarray  # (B,) violation tolerance (from the last search)
    cand: jnp.ndarray  # (W, B) candidate constraints of the last search
    cval: jnp.ndarray  # (W, B) their values then; -inf: none, or already tried
    done: jnp.ndarray  # (B,) no violated constraint left (optimal)
    full: jnp.ndarray  # (B,) stopped without an optimum (out of slots, or infeasible)
    bad: jnp.ndarray  # (B,) proved infeasible (pre-screen or the dual step)
    steps: jnp.ndarray  # (B,) iterations used


# -- exact linear pass of the base LQ problem (no state weight: K = 0, an LTI recursion) --------
def _mv(A: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """``A @ v`` over axis -2 of ``v`` (..., n, B) for a tiny constant ``A`` (m, n), as
    broadcast products (XLA's CPU batched dots are slow for these shapes)."""
    return sum(A[:, j, None] * v[..., j, None, :] for j in range(A.shape[1]))


def _blocks(T: int) -> tuple[int, int]:
    L = max(1, int(math.ceil(math.sqrt(T))))
    return L, -(-T // L)


def _filter(A: jnp.ndarray, a: jnp.ndarray, reverse: bool) -> jnp.ndarray:
    """``r_t = a_t + A r_{t-1}`` (``r_{-1} = 0``), or with ``reverse`` ``r_t = a_t + A r_{t+1}``
    (``r_T = 0``), for ``a`` (T, n, B). Blocked: ~sqrt(T) blocks run their L steps side by
    side from a zero carry, then ~sqrt(T) steps pass the carries across the blocks and a
    power of ``A`` adds each block's carry-in (2 sqrt(T) sequential steps, not T)."""
    T, n, B = a.shape
    L, nb = _blocks(T)
    pad = nb * L - T
    if pad:
        a = jnp.concatenate([a, jnp.zeros((pad, n, B), a.dtype)])
    a = jnp.swapaxes(a.reshape(nb, L, n, B), 0, 1)  # (L, nb, n, B)
    P = [jnp.eye(n, dtype=a.dtype)]
    for _ in range(L):
        P.append(A @ P[-1])
    P = jnp.stack(P)  # A^0 .. A^L

    def local(r, a_l):
        r = a_l + _mv(A, r)
        return r, r

    _, rho = lax.scan(local, jnp.zeros((nb, n, B), a.dtype), a, reverse=reverse)
    AL = P[L]

    def across(c, e):
        return e + _mv(AL, c), c

    _, cin = lax.scan(across, jnp.zeros((n, B), a.dtype), rho[0] if reverse else rho[-1],
                      reverse=reverse)  # carry into each block
    Pl = P[L - np.arange(L)] if reverse else P[1 + np.arange(L)]  # (L, n, n)
    r = rho + sum(Pl[:, None, :, j, None] * cin[None, :, j, None, :] for j in range(n))
    return jnp.swapaxes(r, 0, 1).reshape(nb * L, n, B)[:T]


def base_pass(g: Gains, f: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """:func:`lq_pass` for the base gains of :func:`prepare` (weights 0, so ``K = 0``,
    ``Qi = G0 = (2R)^-1``, ``c0 = 0``): ``f`` (T, ny, B) -> x (T, nx, B), u (T, nu, B).
    The costate and the state are LTI recursions, each one blocked :func:`_filter`."""
    nx = g.M.shape[0]
    T, _, B = f.shape
    Q = g.Qi[-1]
    fx, fu = f[:, :nx], f[:, nx:]
    # costate after stage t: p_t = f_x,t+1 + M' p_{t+1}
    p = _filter(g.M.T, jnp.concatenate([fx[1:], jnp.zeros((1, nx, B), f.dtype)]), True)
    # u_t = -Q (N' f_x,t + f_u,t + Bd' p_t) for t >= 1; u_0 = -Q (f_u,0 + N' p_0) (x_0 fixed)
    qu = fu + jnp.concatenate([_mv(g.N.T, p[:1]), _mv(g.N.T, fx[1:]) + _mv(g.Bd.T, p[1:])])
    u = -_mv(Q, qu)
    z0 = g.x0[:, None] - _mv(g.N, u[0])
    z = _filter(g.M, jnp.concatenate([z0[None], _mv(g.Bd, u[:-1])]), False)
    x = z + _mv(g.N, u)
    nu_ = _mv(g.XVinv, g.xf[:, None] - x[-1])
    x = x + sum(g.Vx[:, :, j, None] * nu_[None, j, None, :] for j in range(nx))
    u = u + sum(g.Vu[:, :, j, None] * nu_[None, j, None, :] for j in range(nx))
    return x, u


def _trajectory(data: SolverData, st: _Static, s: _Dual | _Final):
    """x (T, nx, B), u (T, nu, B) of the multipliers: one exact linear pass with the forces
    ``C_J' lam`` (so no error accumulates in the primal iterate)."""
    T, ny = st.T, _ny(st)
    nb = s.lam.shape[-1]
    cols = jnp.arange(nb)[None, :]
    f = jnp.zeros((T * ny, nb), s.lam.dtype)
    f = f.at[s.i0, cols].add(s.c0 * s.lam).at[s.i1, cols].add(s.c1 * s.lam)
    return base_pass(data.base, f.reshape(T, ny, nb))


def _values(data: SolverData, st: _Static, reg: _Reg, s: _Dual, x, y):
    """Values ``c y - d`` of every constraint that may enter the set: facets (n_f, B), boxes
    (n_b, B), both time-major; -inf at the fixed end points, for absent bounds and for the
    slots in use. ``reg``: the facets of ``s.asg`` (gathered once per loop, not per search)."""
    T, nx = st.T, st.nx
    nb = x.shape[-1]
    vf = _facet_values(st, reg, x)  # (n, P, m, B)
    n, P = vf.shape[:2]
    t_pt = np.arange(n)[:, None] + (np.arange(P)[None, :] if P == 2 else 0)
    free = (t_pt > 0) & (t_pt < T - 1)
    vf = jnp.where(free[:, :, None, None], vf, -jnp.inf).reshape(-1, nb)
    bc = np.array(st.box, int)  # bounded components (static)
    if st.box:
        lim = jnp.stack([data.hi[bc], -data.lo[bc]])  # (2, nbc)
        fixed = ((np.arange(T) == 0) | (np.arange(T) == T - 1))[:, None] & (bc < nx)[None]
        yb = y[:, bc]  # (T, nbc, B)
        vb = jnp.stack([yb, -yb], axis=1) - lim[None, :, :, None]  # (T, 2, nbc, B)
        vb = jnp.where(fixed[:, None, :, None], -jnp.inf, vb).reshape(-1, nb)
    else:  # no bounds: one never-violated dummy row
        vb = jnp.full((1, nb), -jnp.inf, x.dtype)
    # the slots in use: a scatter into a small mask (the values themselves stay fused into
    # the reductions that read them)
    n_f = vf.shape[0]
    cols = jnp.arange(nb)[None, :]
    used = jnp.zeros((n_f + vb.shape[0], nb), bool).at[jnp.where(s.on, s.sel, n_f + vb.shape[0]),
                                                        cols].set(True, mode="drop")
    vf = jnp.where(used[:n_f], -jnp.inf, vf)
    vb = jnp.where(used[n_f:], -jnp.inf, vb)
    return vf, vb


def _n_facet_rows(data: SolverData, st: _Static) -> int:
    return (st.T - 1 if st.n_pts == 2 else st.T) * st.n_pts * data.pa.facets_b.shape[1]


def _coefficients(data: SolverData, st: _Static, asg: jnp.ndarray, q: jnp.ndarray, n_f: int):
    """``(i0, i1, c0, c1, d)`` of constraint ``q`` (B,) int, from the structure."""
    T, ny = st.T, _ny(st)
    m = data.pa.facets_b.shape[1]
    P = st.n_pts
    cols = jnp.arange(q.shape[0])
    qf = jnp.clip(q, 0, n_f - 1)
    e, pt, f = qf // (P * m), (qf // m) % P, qf % m
    t = e + pt if P == 2 else e
    r = asg[e, cols]
    c0f = data.pa.facets_A[r, f, 0]
    c1f = data.pa.facets_A[r, f, 1]
    df = data.pa.facets_b[r, f]
    bc = np.array(st.box or (0,), int)
    nbc = len(bc)
    qb = jnp.clip(q - n_f, 0, T * 2 * nbc - 1)
    tb, side, cb = qb // (2 * nbc), (qb // nbc) % 2, qb % nbc
    ib = tb * ny + jnp.asarray(bc)[cb]
    db = jnp.stack([data.hi[bc], -data.lo[bc]])[side, cb]  # (never used without bounds)
    is_f = q < n_f
    i0 = jnp.where(is_f, t * ny, ib).astype(jnp.int32)
    i1 = jnp.where(is_f, t * ny + 1, ib).astype(jnp.int32)
    c0 = jnp.where(is_f, c0f, 1.0 - 2.0 * side)
    c1 = jnp.where(is_f, c1f, 0.0)
    d = jnp.where(is_f, df, db)
    return i0, i1, c0, c1, d


def _schur_col(G: jnp.ndarray, i0, i1, c0, c1, p):
    """``C_slots Gpos c_p'``: (k, B) for slot arrays (k, B) and constraint ``p`` (B,) arrays."""
    n = G.shape[0]
    Gf = G.reshape(-1)
    a0, a1, b0, b1 = p
    return (c0 * (b0 * Gf[i0 * n + a0] + b1 * Gf[i0 * n + a1])
            + c1 * (b0 * Gf[i1 * n + a0] + b1 * Gf[i1 * n + a1]))


def _pin(*xs):
    """The arrays ``xs`` (batch last), computed once and stored. XLA:CPU fuses cheap chains of
    per-sequence scalars into every element of their (k, B) and (k, k, B) consumers, so they
    are recomputed k or k^2 times over, and it drops optimization barriers; a scatter is never
    fused into, so this identity scatter keeps each chain in one place."""
    out = tuple(jnp.zeros_like(x).at[..., jnp.arange(x.shape[-1])].set(
        x, unique_indices=True, indices_are_sorted=True) for x in xs)
    return out if len(out) > 1 else out[0]


def _order_key(v: jnp.ndarray) -> jnp.ndarray:
    """float64 -> int64 with the same order (``-0.0 < +0.0``; NaN above ``+inf``)."""
    b = lax.bitcast_convert_type(v, jnp.int64)
    return jnp.where(b >= 0, b, b ^ jnp.int64(0x7FFFFFFFFFFFFFFF))


def _from_key(k: jnp.ndarray) -> jnp.ndarray:
    return lax.bitcast_convert_type(jnp.where(k >= 0, k, k ^ jnp.int64(0x7FFFFFFFFFFFFFFF)),
                                    jnp.float64)


def _window_max(v: jnp.ndarray, W: int):
    """Largest value and its row in each of ``W`` consecutive row windows of ``v`` (n, B):
    (W, B) values, (W, B) rows (first maximum).

    In float64 each window is one max-reduction over int64 keys: the order-preserving bits of
    the value with the row in the low bits (so the first maximal row wins), the values fused
    into it (a two-pass argmax reads them, and recomputes them, twice). The value returned
    keeps 52 - log2(rows) mantissa bits, rounded towards zero (relative error < 2^-40 for
    windows up to 4096 rows)."""
    n, nb = v.shape
    c = -(-n // W)
    keyed = v.dtype == jnp.float64
    nbits = max(1, (c - 1).bit_length())
    low = (1 << nbits) - 1
    ms, ids = [], []
    for w in range(W):  # static slices: the values stay fused into the reductions
        lo, hi = w * c, min(n, (w + 1) * c)
        if lo >= hi:
            ms.append(jnp.full((nb,), -jnp.inf, v.dtype))
            ids.append(jnp.zeros((nb,), jnp.int32))
            continue
        if keyed:
            r = jnp.arange(hi - lo, dtype=jnp.int64)[:, None]
            km = jnp.max((_order_key(v[lo:hi]) & jnp.int64(~low)) | (low - r), axis=0)
            # the value of the key's high bits, rounded towards zero (so -inf stays -inf)
            ms.append(_from_key(jnp.where(km < 0, km | low, km & jnp.int64(~low))))
            ids.append((low - (km & low)).astype(jnp.int32) + lo)
        else:
            m, i = _argmax0(v[lo:hi])
            ms.append(m)
            ids.append(i + lo)
    return jnp.stack(ms), jnp.stack(ids)


def _search(data: SolverData, st: _Static, reg: _Reg, s: _Dual) -> _Dual:
    """The exact point of the multipliers and the violated constraints: sequences with nothing
    violated (and nothing pending) are optimal; the others get the most violated constraint of
    each time window as candidates, most violated first; the pending value is refreshed."""
    nb = s.lam.shape[-1]
    W = s.cand.shape[0]
    x, u = _trajectory(data, st, s)
    y = jnp.concatenate([x, u], axis=1)  # (T, ny, B)
    yf = y.reshape(-1, nb)
    cols = jnp.arange(nb)
    vf, vb = _values(data, st, reg, s, x, y)
    n_f = vf.shape[0]
    tol = 1e-8 * (1.0 + jnp.max(jnp.abs(x), axis=(0, 1)))
    live = ~s.done & ~s.full
    has_pend = jnp.any(s.pend, axis=0)
    (mf, jf), (mb, jb) = _window_max(vf, W), _window_max(vb, W)
    val = jnp.maximum(mf, mb)
    ids = jnp.where(mb > mf, n_f + jb, jf).astype(jnp.int32)
    cval = jnp.where(val > tol[None], val, -jnp.inf)
    gmax = jnp.max(val, axis=0)
    opt = live & ~has_pend & (gmax <= tol)
    pi = jnp.argmax(s.pend, axis=0)
    gp = (s.c0[pi, cols] * yf[s.i0[pi, cols], cols] + s.c1[pi, cols] * yf[s.i1[pi, cols], cols]
          - s.d[pi, cols])
    return s._replace(done=s.done | opt, tol=tol, cand=ids, cval=cval,
                      gp=jnp.where(has_pend, gp, s.gp))


def _gi_step(data: SolverData, st: _Static, s: _Dual) -> _Dual:
    """One Goldfarb-Idnani iteration of every live sequence, without a trajectory.

    Without a pending constraint, the next candidate ``p`` of the last search enters
    (multiplier 0) if it is still violated: its value ``c_p y - d_p = c_p y* - d_p - S_p' lam``
    comes from its Schur column ``S_p = C Gpos c_p'``. Its multiplier then rises while the tight
    set stays tight (direction ``dl = -H S_Jp``); a tight multiplier reaching 0 first is dropped
    (partial step, ``p`` stays pending), otherwise ``p`` becomes tight (full step). ``H =
    S_JJ^-1`` is kept by rank-one updates: the bordered inverse when ``p`` is added, the
    principal-submatrix inverse when ``j`` is dropped. Any violated constraint may enter (the
    dual objective still rises), so candidates need not be the most violated ones."""
    k, nb = s.lam.shape
    W = s.cand.shape[0]
    cols = jnp.arange(nb)
    n_f = _n_facet_rows(data, st)
    live = ~s.done & ~s.full
    has_pend = jnp.any(s.pend, axis=0)
    cv, ci = _argmax0(s.cval)  # the most violated untried candidate (at the last search)
    q = s.cand[ci, cols]
    want = live & ~has_pend & (cv > -jnp.inf)
    free = ~s.on
    full = s.full | (want & ~jnp.any(free, axis=0))
    want = want & ~full
    slot = jnp.argmax(free, axis=0)
    cq = _coefficients(data, st, s.asg, q, n_f)
    q, want, full, slot, *cq = _pin(q, want, full, slot, *cq)
    a0, a1, b0, b1, dq = cq
    S_c = _schur_col(data.Gpos, s.i0, s.i1, s.c0, s.c1, (a0, a1, b0, b1))  # (k, B)
    S_cc = _schur_col(data.Gpos, a0, a1, b0, b1, (a0, a1, b0, b1))
    vs = data.vstar
    g_c = b0 * vs[a0] + b1 * vs[a1] - dq - jnp.sum(jnp.where(s.on, S_c * s.lam, 0.0), axis=0)
    accept = _pin(want & (g_c > s.tol))
    cval = jnp.where((jnp.arange(W)[:, None] == ci[None]) & want[None], -jnp.inf, s.cval)
    onehot = (jnp.arange(k)[:, None] == slot[None]) & accept[None]
    sel = jnp.where(onehot, q[None], s.sel)
    i0, i1, c0, c1, d = (jnp.where(onehot, a[None], b)
                         for a, b in zip(cq, (s.i0, s.i1, s.c0, s.c1, s.d)))
    on = s.on | onehot
    pend = s.pend | onehot
    lam = jnp.where(onehot, 0.0, s.lam)
    Sp = jnp.where(accept[None], jnp.where(onehot, S_cc[None], S_c), s.Sp)
    g_p = jnp.where(accept, g_c, s.gp)
    active = live & (has_pend | accept) & ~full
    tol = s.tol
    # the dual step along the pending constraint p
    pi = jnp.argmax(pend, axis=0)
    S_pp = Sp[pi, cols]
    J = on & ~pend
    S_Jp = jnp.where(J, Sp, 0.0)
    # a reduce, not an unrolled sum: XLA would fuse that into the k^2 H update (k times over)
    dl = jnp.where(J, -jnp.sum(s.H * S_Jp[None], axis=1), 0.0)
    s_pp = S_pp + jnp.sum(S_Jp * dl, axis=0)
    t_f = jnp.maximum(g_p, 0.0) / jnp.maximum(s_pp, 1e-300)
    ratio = jnp.where(J & (dl < 0), lam / jnp.where(dl < 0, -dl, 1.0), jnp.inf)
    t_p = jnp.min(ratio, axis=0)
    j_blk = jnp.argmin(ratio, axis=0)
    # p is (numerically) a combination of the tight set and nothing can be dropped: the
    # constraints are inconsistent, the QP is infeasible (Goldfarb-Idnani's exit)
    infeas = active & (s_pp <= 1e-9 * S_pp) & ~jnp.isfinite(t_p) & (g_p > tol)
    bad = s.bad | infeas
    active = active & ~infeas
    t = jnp.minimum(t_f, t_p)
    full_step = t_f <= t_p
    t, full_step, active, bad = _pin(t, full_step, active, bad)
    pf = pend.astype(lam.dtype)
    lam_n = jnp.maximum(lam + t[None] * (dl + pf), 0.0)
    drop = (jnp.arange(k)[:, None] == j_blk[None]) & (active & ~full_step)[None]
    lam_n = jnp.where(drop, 0.0, lam_n)
    a = active[None]
    lam_n = jnp.where(a, lam_n, lam)
    g_p = g_p - jnp.sum(Sp * (lam_n - lam), axis=0)
    # H update: + w w'/s_pp (p becomes tight) or - h_j h_j'/H_jj (j dropped), one rank-one form
    h_j = jnp.take_along_axis(s.H, j_blk[None, None, :], axis=1)[:, 0]  # (k, B)
    H_jj = h_j[j_blk, cols]
    w = jnp.where(full_step[None], dl + pf, h_j)
    coef = jnp.where(full_step, 1.0 / jnp.maximum(s_pp, 1e-300),
                     -1.0 / jnp.where(H_jj != 0, H_jj, 1.0))
    coef = jnp.where(active, coef, 0.0)
    w, coef, drop = _pin(w, coef, drop)
    H = s.H + coef[None, None] * w[:, None] * w[None, :]
    H = jnp.where(drop[:, None] | drop[None, :], 0.0, H)
    pend_n = pend & ~(full_step & active)[None]
    return _Dual(
        asg=s.asg, sel=sel, i0=i0, i1=i1, c0=c0, c1=c1, d=d,
        on=jnp.where(a, on & ~drop, on), pend=jnp.where(a, pend_n, pend),
        lam=lam_n, H=H, Sp=Sp, gp=g_p, tol=tol, cand=s.cand, cval=cval,
        done=s.done, full=full | bad, bad=bad, steps=s.steps + active,
    )


_SLOTTED = ("sel", "i0", "i1", "c0", "c1", "d", "on", "pend", "lam", "Sp")


#: blocks narrower than this run their cheap iterations on all slots (the tiers' extra
#: compilation pays off only where the k^2 updates are wide)
_TIER_LANES = 256


def _tiers(k: int) -> tuple[int, ...]:
    """Slot counts the cheap iterations may run on: thirds of ``k`` (``k`` itself last)."""
    return tuple(sorted({t for t in (k // 3, (2 * k) // 3) if t >= 8} | {k}))


def _inner(data: SolverData, st: _Static, s: _Dual) -> _Dual:
    """``st.opts.inner`` cheap iterations on the first ``t`` slots only, for the smallest tier
    ``t`` that no sequence of the block can outgrow in them: a new constraint takes the lowest
    free slot, so ``inner`` steps after the round starts every used slot is below ``t`` when
    the highest used one is below ``t - inner``. The rank-one updates of H then cost
    ``t^2``, not ``k^2`` (most sequences hold a handful of constraints)."""
    k = s.lam.shape[0]
    n = st.opts.inner

    def steps(s):
        return lax.fori_loop(0, n, lambda _, s: _gi_step(data, st, s), s)

    tiers = _tiers(k)
    if len(tiers) == 1 or s.lam.shape[1] < _TIER_LANES:  # small blocks: not worth compiling
        return steps(s)
    top = jnp.max(jnp.where(s.on, jnp.arange(1, k + 1)[:, None], 0))  # highest used slot + 1

    def on_slots(t):
        def run(s):
            sub = s._replace(H=s.H[:t, :t], **{f: getattr(s, f)[:t] for f in _SLOTTED})
            out = steps(sub)
            return out._replace(H=s.H.at[:t, :t].set(out.H),
                                **{f: getattr(s, f).at[:t].set(getattr(out, f))
                                   for f in _SLOTTED})
        return run

    branches = [on_slots(t) for t in tiers[:-1]] + [steps]
    which = jnp.sum(top + n > jnp.array(tiers[:-1]))
    return lax.switch(which, branches, s)


def _round(data: SolverData, st: _Static, reg: _Reg, s: _Dual) -> _Dual:
    """One search and ``st.opts.inner`` cheap iterations (``reg``: the facets of ``s.asg``)."""
    return _inner(data, st, _search(data, st, reg, s))


def _shrink(opts: BatchOptions, nb: int) -> int:
    return opts.shrink or (2 if nb >= 1024 else 4)


def _stages(nb: int, shrink: int = 2) -> list[int]:
    """Batch sizes of the compaction stages: B, B/shrink, B/shrink^2, ... (>= 16)."""
    out = [nb]
    while out[-1] // shrink >= 16:
        out.append(out[-1] // shrink)
    return out


def _to_blocks(tree, nblk: int):
    """(..., nblk * b) -> (nblk, ..., b) for every leaf."""
    return jax.tree_util.tree_map(
        lambda a: jnp.moveaxis(a.reshape(a.shape[:-1] + (nblk, -1)), -2, 0), tree)


def _from_blocks(tree):
    return jax.tree_util.tree_map(
        lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (-1,)), tree)


def _nblocks(st: _Static, nb: int) -> int:
    """Blocks of ``st.opts.block`` sequences that a batch of ``nb`` is cut into (1: whole)."""
    b = st.opts.block
    return nb // b if b and nb > b and nb % b == 0 else 1


def _loop(data: SolverData, st: _Static, s: _Dual, it, nxt: int):
    """Rounds while more than ``nxt`` sequences are live (and the round cap allows); in the
    last stage (``nxt == 0``) every ``refactor``-th search starts from :func:`_refactor`
    for the sequences that have taken ``REFACTOR_STEPS`` steps."""
    reg = _gather_regions(data.pa, s.asg)  # loop-invariant: one gather, not one per search

    def cond(c):
        i, s = c
        return (i < st.opts.rounds) & (jnp.sum(~s.done & ~s.full) > nxt)

    def body(c):
        i, s = c
        r = st.opts.refactor
        if r and nxt == 0:  # the last compaction stage: the few long-running sequences
            deep = jnp.any(~s.done & ~s.full & (s.steps >= REFACTOR_STEPS))
            s = lax.cond(deep & ((i // st.opts.inner) % r == r - 1),
                         lambda s: _refactor(data, st, s), lambda s: s, s)
        return i + st.opts.inner, _round(data, st, reg, s)

    return lax.while_loop(cond, body, (it, s))


def _sweep_inverse(M: jnp.ndarray, J: jnp.ndarray) -> jnp.ndarray:
    """The inverse of the symmetric positive (semi)definite submatrices ``M[J, J]`` of ``M``
    (k, k, B), batch last, for index masks ``J`` (k, B) (0 elsewhere), by the sweep operator:
    one fused rank-one step per index, each sweeping the index of ``J`` with the largest
    remaining diagonal (symmetric pivoting, as in pivoted Cholesky: the nearly dependent
    active sets this is for need it), as many steps as the largest ``J`` holds. Pure XLA on
    purpose: the batched LAPACK inverse behind ``jnp.linalg.inv`` went from 1 ms to 120-170 ms
    (16 matrices of 48 x 48) while other processes loaded the CPU."""
    k, nb = M.shape[0], M.shape[-1]
    ar = jnp.arange(k)
    cols = jnp.arange(nb)
    M = jnp.where(J[:, None] & J[None, :], M, 0.0)

    def step(_, c):
        M, left = c
        diag = M[ar, ar]  # (k, B)
        j = jnp.argmax(jnp.where(left, diag, -jnp.inf), axis=0)  # (B,)
        e = (ar[:, None] == j[None]) & jnp.any(left, axis=0)[None]  # (k, B); none: no-op
        col = jnp.take_along_axis(M, j[None, None], axis=1)[:, 0]  # (k, B)
        w = jnp.where(e, -1.0, col)
        piv = jnp.where(jnp.any(e, axis=0), col[j, cols], jnp.inf)
        cut = e[:, None] | e[None, :]
        return jnp.where(cut, 0.0, M) - w[:, None] * w[None, :] / piv, left & ~e

    M, _ = lax.fori_loop(0, jnp.max(jnp.sum(J, axis=0)), step, (M, J))
    return -M


def _refactor(data: SolverData, st: _Static, s: _Dual) -> _Dual:
    """``H`` recomputed from scratch, ``(C_J Gpos C_J')^-1`` on the tight slots, and the tight
    multipliers moved by one Newton step, ``lam_J += H g_J``, so that the tight constraints are
    tight again at the exact trajectory (clipped at 0: the multipliers stay dual feasible).
    The rank-one updates lose precision once an active set turns nearly dependent (cond 1e19
    seen on the hard family); the iterations then stop with a constraint violated by ~1e-5 or
    run out of slots. Costs two gathers of ``k^2`` Schur entries, a batched ``k x k`` inverse
    and one trajectory pass; done on the few sequences of the last compaction stage only."""
    k, nb = s.lam.shape
    J = s.on & ~s.pend
    n = data.Gpos.shape[0]
    Gf = data.Gpos.reshape(-1)

    def g(ia, ib):  # Gpos[ia_a, ib_b] for slot arrays (k, B): (k, k, B)
        return Gf[ia[:, None] * n + ib[None]]

    S = (s.c0[:, None] * (s.c0[None] * g(s.i0, s.i0) + s.c1[None] * g(s.i0, s.i1))
         + s.c1[:, None] * (s.c0[None] * g(s.i1, s.i0) + s.c1[None] * g(s.i1, s.i1)))
    H = _sweep_inverse(S, J)
    x, u = _trajectory(data, st, s)
    yf = jnp.concatenate([x, u], axis=1).reshape(-1, nb)
    cols = jnp.arange(nb)[None, :]
    gJ = jnp.where(J, s.c0 * yf[s.i0, cols] + s.c1 * yf[s.i1, cols] - s.d, 0.0)
    lam = jnp.where(J, jnp.maximum(s.lam + jnp.sum(H * gJ[None], axis=1), 0.0), s.lam)
    on = (~s.done & ~s.full & (s.steps >= REFACTOR_STEPS))[None]  # live, long-running
    return s._replace(H=jnp.where(on[None], H, s.H), lam=jnp.where(on, lam, s.lam))


class _Final(NamedTuple):
    """What the final check needs of the dual state (the forces and the flags)."""

    asg: jnp.ndarray
    i0: jnp.ndarray
    i1: jnp.ndarray
    c0: jnp.ndarray
    c1: jnp.ndarray
    d: jnp.ndarray
    lam: jnp.ndarray
    done: jnp.ndarray
    full: jnp.ndarray
    steps: jnp.ndarray


def _final(s: _Dual) -> _Final:
    return _Final(*(getattr(s, f) for f in _Final._fields))


def _take_lanes(a: jnp.ndarray, blk: jnp.ndarray, col: jnp.ndarray) -> jnp.ndarray:
    """Lanes of a blocked leaf ``a`` (nblk, ..., b): ``out[i, ..., j] = a[blk[i, j], ...,
    col[i, j]]`` for index arrays (nblk2, b2), the result blocked as it is stored (one gather,
    no transposes)."""
    nd = a.ndim
    dn = lax.GatherDimensionNumbers(offset_dims=tuple(range(1, nd - 1)),
                                    collapsed_slice_dims=(0, nd - 1),
                                    start_index_map=(0, nd - 1))
    idx = jnp.stack([blk, col], axis=-1).astype(jnp.int32)
    return lax.gather(a, idx, dn, (1,) + a.shape[1:-1] + (1,),
                      mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def _run(data: SolverData, st: _Static, s: _Dual, it, sizes: list[int]):
    """Iterate while more than ``sizes[1]`` sequences are live, then move the live ones to a
    batch of that size and go on there (so a few hard or infeasible sequences run alone).
    The state is stored blocked, (nblk, ..., b) with lane ``blk * b + col``: the blocks of
    ``st.opts.block`` sequences iterate one after the other (each block's working set stays
    in cache; each stops at ``sizes[1] / nblk`` live), and the moves gather straight from
    one blocked layout into the next. Returns the :class:`_Final` part of the state, blocked
    (moving results back is a gather: XLA's CPU scatter is slow)."""
    nblk, b = s.done.shape
    nxt = sizes[1] if len(sizes) > 1 else 0
    its, s = lax.map(lambda blk: _loop(data, st, blk, it, nxt // nblk), s)
    it = jnp.max(its)
    fin = _final(s)
    if nxt:
        nb = nblk * b
        idx = jnp.argsort((s.done | s.full).reshape(-1), stable=True)[:nxt].astype(jnp.int32)
        nblk2 = _nblocks(st, nxt)
        b2 = nxt // nblk2
        i2 = idx.reshape(nblk2, b2)
        sub = jax.tree_util.tree_map(lambda a: _take_lanes(a, i2 // b, i2 % b), s)
        it, fsub = _run(data, st, sub, it, sizes[1:])
        pos = jnp.zeros((nb,), jnp.int32).at[idx].set(jnp.arange(nxt, dtype=jnp.int32))
        moved = jnp.zeros((nb,), bool).at[idx].set(True)
        pos, moved = pos.reshape(nblk, b), moved.reshape(nblk, b)

        def back(a, c):
            m = moved.reshape((nblk,) + (1,) * (a.ndim - 2) + (b,))
            return jnp.where(m, _take_lanes(c, pos // b2, pos % b2), a)

        fin = jax.tree_util.tree_map(back, fin, fsub)
    return it, fin


class _Best(NamedTuple):
    x: jnp.ndarray
    u: jnp.ndarray
    valid: jnp.ndarray
    objective: jnp.ndarray
    violation: jnp.ndarray
    converged: jnp.ndarray
    rounds: jnp.ndarray
    gap: jnp.ndarray


def _screen(data: SolverData, st: _Static, reg: _Reg, s: jnp.ndarray) -> jnp.ndarray:
    """(B,) True where the assignment is certainly infeasible: a fixed end point outside its
    region, or (segment mode) consecutive regions that do not overlap."""
    pa = data.pa
    tol = 1e-7 * (1.0 + jnp.max(jnp.abs(pa.x0)) + jnp.max(jnp.abs(pa.xf)))
    v0 = jnp.max(reg.A0[0] * pa.x0[0] + reg.A1[0] * pa.x0[1] - reg.b[0], axis=0)
    vf = jnp.max(reg.A0[-1] * pa.xf[0] + reg.A1[-1] * pa.xf[1] - reg.b[-1], axis=0)
    bad = (v0 > tol) | (vf > tol)
    if st.n_pts == 2:
        bad = bad | jnp.any(~data.overlap[s[:-1], s[1:]], axis=0)
    return bad


def _reach_screen(data: SolverData, st: _Static, s: jnp.ndarray) -> jnp.ndarray:
    """(B,) True where no position path can follow the assignment ``s`` (n_assign, B) at all:
    ``p_t`` must lie in the bounding box ``[a_t, b_t]`` of its regions (``x0`` and ``xf`` at
    the ends) and move at most ``step`` per axis and waypoint. Per axis that relaxation is
    exact by interval propagation, ``L_t = max(L_{t-1} - step, a_t)``, ``H_t = min(H_{t-1} +
    step, b_t)``, i.e. ``L_t = cummax_s (a_s + s step) - t step``; the path exists iff
    ``L_t <= H_t`` for every t. It catches switch times that leave no time to reach a region
    (most infeasible sequences, which otherwise iterate until they run out of slots)."""
    pa = data.pa
    T = st.T
    lo, hi = data.box_lo[s], data.box_hi[s]  # (n_assign, B, 2)
    if st.n_pts == 2:  # p_t is in the regions of segments t-1 and t
        a = jnp.maximum(jnp.concatenate([lo[:1], lo]), jnp.concatenate([lo, lo[-1:]]))
        b = jnp.minimum(jnp.concatenate([hi[:1], hi]), jnp.concatenate([hi, hi[-1:]]))
    else:
        a, b = lo, hi
    a = a.at[0].set(jnp.maximum(a[0], pa.x0[:2])).at[-1].set(jnp.maximum(a[-1], pa.xf[:2]))
    b = b.at[0].set(jnp.minimum(b[0], pa.x0[:2])).at[-1].set(jnp.minimum(b[-1], pa.xf[:2]))
    ts = (jnp.arange(T, dtype=a.dtype)[:, None, None] * data.step)  # (T, 1, 2)
    L = lax.cummax(a + ts, axis=0) - ts
    H = lax.cummin(b - ts, axis=0) + ts
    return jnp.any(L > H + data.reach_tol, axis=(0, 2))


def _finish(data: SolverData, st: _Static, fin: _Final) -> _Best:
    """The exact trajectory of the final multipliers and the check of SPEC §1."""
    nb = fin.lam.shape[-1]
    T, ny = st.T, _ny(st)
    cols = jnp.arange(nb)[None, :]
    x, u = _trajectory(data, st, fin)
    chk = check_batch(data, st, _gather_regions(data.pa, fin.asg), x, u)
    # duality gap: the trajectory minimises the Lagrangian of the multipliers exactly, so
    # objective - dual value = sum lam_j (d_j - c_j y) bounds the distance to the QP optimum
    # (rounding in the rank-one updates of a nearly dependent active set can break the
    # tightness the iterations assume; then "converged" must not be claimed)
    yf = jnp.concatenate([x, u], axis=1).reshape(T * ny, nb)
    g = fin.c0 * yf[fin.i0, cols] + fin.c1 * yf[fin.i1, cols] - fin.d
    gap = jnp.sum(fin.lam * jnp.abs(g), axis=0)
    tight = gap <= GAP_TOL * (1.0 + jnp.abs(chk.objective))
    conv = fin.done & ~fin.full & chk.valid & tight
    return _Best(x=x, u=u, valid=chk.valid, objective=jnp.where(chk.valid, chk.objective, jnp.inf),
                 violation=chk.violation, converged=conv, rounds=fin.steps, gap=gap)


def _solve(data: SolverData, st: _Static, s: jnp.ndarray) -> _Best:
    """Solve the batch ``s``: (n_assign, B) int. Pure; jit with ``st`` static."""
    o = st.opts
    nb = s.shape[1]
    k = o.k_active
    bad = _screen(data, st, _gather_regions(data.pa, s[np.array([0, -1])]), s)  # end entries
    if st.reach:
        bad = bad | _reach_screen(data, st, s)
    nblk = _nblocks(st, nb)
    b = nb // nblk
    zi = jnp.zeros((nblk, k, b), jnp.int32)
    zf = jnp.zeros((nblk, k, b), data.vstar.dtype)
    zb = jnp.zeros((nblk, k, b), bool)
    z1 = jnp.zeros((nblk, b), data.vstar.dtype)
    bad = _to_blocks(bad, nblk)
    s0 = _Dual(asg=_to_blocks(s.astype(jnp.int32), nblk), sel=zi, i0=zi, i1=zi, c0=zf, c1=zf,
               d=zf, on=zb, pend=zb, lam=zf, H=jnp.zeros((nblk, k, k, b), zf.dtype), Sp=zf,
               gp=z1, tol=z1, cand=jnp.zeros((nblk, o.candidates, b), jnp.int32),
               cval=jnp.full((nblk, o.candidates, b), -jnp.inf, zf.dtype),
               done=jnp.zeros((nblk, b), bool), full=bad, bad=bad,
               steps=jnp.zeros((nblk, b), jnp.int32))
    _, fin = _run(data, st, s0, jnp.array(0), _stages(nb, _shrink(o, nb)))
    return _from_blocks(lax.map(lambda f: _finish(data, st, f), fin))


@functools.partial(jax.jit, static_argnums=(1,))
def _solve_jit(data: SolverData, st: _Static, s: jnp.ndarray) -> _Best:
    return _solve(data, st, s)


def _check_regions(problem: Problem, regions) -> np.ndarray:
    r = np.asarray(regions)
    if r.ndim == 1:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != problem.n_assign:
        raise ValueError(
            f"regions must have shape (B, {problem.n_assign}) ({problem.safety} mode), "
            f"got {r.shape}"
        )
    if r.size and (np.any(r != np.round(r)) or r.min() < 0 or r.max() >= problem.n_regions):
        raise ValueError(f"regions must be integers in 0..{problem.n_regions - 1}")
    return r.astype(np.int32)


def _batch_sharding(nb: int, shard: bool):
    """NamedSharding of the batch (last) axis over all local devices, or None."""
    devs = jax.local_devices()
    if not shard or len(devs) < 2 or nb % len(devs):
        return None
    mesh = jax.sharding.Mesh(np.array(devs), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "batch"))


def solve_fixed_batch(problem: Problem, regions, **options) -> BatchResult:
    """Solve the fixed-assignment QP of every row of ``regions``: int (B, n_assign).

    ``options`` are the fields of :class:`BatchOptions`. Batches larger than ``chunk`` are
    split, each chunk padded to the same shape (and to a multiple of the device count), so
    one compilation serves all; the batch axis is sharded over all local devices."""
    opts = BatchOptions(**options)
    r = _check_regions(problem, regions)
    nb = r.shape[0]
    if nb == 0:  # nothing to solve (and nothing to compile)
        z, zi, zb = np.zeros(0), np.zeros(0, np.int32), np.zeros(0, bool)
        return BatchResult(objective=z, feasible=zb, violation=z,
                           x=np.zeros((0, problem.T, problem.nx)),
                           u=np.zeros((0, problem.T, problem.nu)), converged=zb,
                           iterations=zi, gap=z)
    data, st = _prepared(problem, opts)
    ndev = jax.local_device_count() if opts.shard else 1
    chunk = max(1, min(opts.chunk, nb))
    chunk = -(-chunk // ndev) * ndev
    sharding = _batch_sharding(chunk, opts.shard)
    outs = []
    for i in range(0, nb, chunk):
        part = r[i : i + chunk]
        n = len(part)
        if n < chunk:
            part = np.concatenate([part, np.repeat(part[-1:], chunk - n, axis=0)])
        s = jnp.asarray(part.T)
        if sharding is not None:
            s = jax.device_put(s, sharding)
        best = _solve_jit(data, st, s)
        outs.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[..., :n], best))
    best = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=-1), *outs)
    return BatchResult(
        objective=best.objective, feasible=best.valid, violation=best.violation,
        x=np.transpose(best.x, (2, 0, 1)), u=np.transpose(best.u, (2, 0, 1)),
        converged=best.converged, iterations=best.rounds, gap=best.gap,
    )


def make_batch_evaluator(problem: Problem, **options):
    """A jitted device-side ``fn(regions) -> (objective (B,), feasible (B,))`` for LNS / RL
    inner loops: ``regions`` is an int device array (B, n_assign); nothing goes to the host.
    Compiles once per B. ``options`` as for :func:`solve_fixed_batch` (``chunk`` unused)."""
    opts = BatchOptions(**options)
    data, st = prepare(problem, opts)

    @jax.jit
    def evaluate(regions: jnp.ndarray):
        best = _solve(data, st, jnp.asarray(regions).T)
        return best.objective, best.valid

    return evaluate


_CACHE: dict = {}


def _prepared(problem: Problem, opts: BatchOptions):
    key = (id(problem), opts)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is problem:
        return hit[1], hit[2]
    data, st = prepare(problem, opts)
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[key] = (problem, data, st)
    return data, st

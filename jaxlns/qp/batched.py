"""Batched fixed-assignment QPs in JAX: ``solve_fixed_batch(problem, regions)`` (SPEC §5).

For every row ``s`` of ``regions`` (B, n_assign) the fixed-assignment subproblem of SPEC §1

.. math::
    \\min_{x,u} \\sum_t u_t^T R u_t \\ \\text{s.t.}\\ x_{t+1} = M x_t + N(u_t + u_{t+1}),\\
    x_0 = x0,\\ x_{T-1} = xf,\\ |u| \\le u_{max},\\ |x_{k\\ge2}| \\le v_{max},\\
    p \\in R_{s_t}\\ \\text{for the points of every assignment entry}

is solved in two stages, both with the batch as the wide (last) array axis:

1. **ADMM** (OSQP-style splitting, fixed ``rho``, over-relaxation ``alpha``). The split
   variable holds one copy of the position for every (assignment entry, point) and the boxed
   states/controls; its projection is the exact Euclidean projection onto a convex polygon
   (inside test, else nearest point on the edges) or a clip. The other update is an
   equality-constrained LQ tracking problem whose Hessian is *the same for every sequence*:
   its Riccati gains are factored once on the host, and each iteration runs one backward and
   one forward linear pass (``lax.scan`` over time) on ``(dim, B)`` slices, with the terminal
   state ``x_{T-1} = xf`` enforced by a multiplier whose response is precomputed.
2. **Active-set polish** (primal-dual active set, fixed rounds). The active constraints guessed
   from the ADMM duals are imposed as equalities: with ``Gpos`` the (T·ny)² Green's function of
   the *unconstrained* equality QP (host, once per problem), the multipliers solve the small
   Schur system ``(C_J Gpos C_J') λ = C_J v* - d_J`` (k×k per sequence, gathered from
   ``Gpos``), and the trajectory is one exact linear pass with forces ``C_J'λ``. Rounds add
   violated constraints and drop negative multipliers; ``converged`` means KKT holds
   (primal feasible, ``λ >= 0``), so the objective is the QP optimum.

Every candidate trajectory (each polish round and the ADMM iterate) is re-checked with the exact
rule of SPEC §1 (trapezoid residual / (1+max|x|), boundary, bounds, ``A_i p - b_i``, all at
0.9·1e-5 so rounding never disagrees with :func:`jaxlns.plan.check_plan`); the cheapest valid
one is returned, and a sequence with none is ``feasible=False``, ``objective=inf``. Infeasible
assignments (jumps between disjoint regions, goal out of reach) therefore never pass.

Importing this module turns on ``jax_enable_x64``: the solver runs in float64 by default.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from jaxlns.plan import TOL_BOUND, TOL_BOUNDARY, TOL_DYN, TOL_REGION  # noqa: E402
from jaxlns.problem import Problem  # noqa: E402
from jaxlns.qp.arrays import ProblemArrays, to_arrays  # noqa: E402

#: internal safety factor on the SPEC §1 tolerances: a "feasible" here is feasible there
CHECK_MARGIN = 0.9
_DEBUG = False


# ---------------------------------------------------------------------------------------------
# options, results
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BatchOptions:
    """Solver settings (hashable: they are static arguments of the jitted solver).

    rho:     ADMM penalty, relative to the problem's own scale (1/median Green's diagonal)
    alpha:   over-relaxation in (0, 2)
    iters:   ADMM iterations (fixed cap)
    k_active: active constraints the polish can impose per sequence (slots)
    k_warm:  slots filled from the ADMM guess before the dual active-set iterations
    rounds:  dual active-set iterations of the polish (fixed cap)
    chunk:   largest batch solved in one call; larger batches are split
    shard:   spread the batch over all local devices (jax.sharding) when there are several
    """

    rho: float = 1.0
    alpha: float = 1.6
    iters: int = 60
    k_active: int = 48
    k_warm: int = 32
    rounds: int = 40
    chunk: int = 1024
    shard: bool = True


class BatchResult(NamedTuple):
    """Result of :func:`solve_fixed_batch`; host numpy arrays, B = number of assignments.

    objective: (B,) ``sum u'Ru`` of the returned trajectory; ``inf`` where not feasible
    feasible:  (B,) bool, the trajectory is valid within the tolerances of SPEC §1
    violation: (B,) largest violation of the returned trajectory (dynamics scaled as in §1)
    x, u:      (B, T, nx), (B, T, nu)
    converged: (B,) bool, the polish proved optimality (KKT, multipliers >= 0)
    iterations: (B,) ADMM iterations + polish rounds used
    """

    objective: np.ndarray
    feasible: np.ndarray
    violation: np.ndarray
    x: np.ndarray
    u: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray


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
    return g._replace(Vx=xv, Vu=uv, XVinv=np.linalg.inv(xv[-1]))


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
    admm: Gains  # Riccati of the ADMM x-update (weights rho)
    base: Gains  # Riccati of the unconstrained equality QP (weights 0), for the polish
    Gpos: jnp.ndarray  # (T*ny, T*ny) response of y to a unit force on y (PSD)
    vstar: jnp.ndarray  # (T*ny,) unconstrained optimum, y flattened t-major
    w_pos: jnp.ndarray  # () rho on each position copy
    w_box: jnp.ndarray  # (ny,) rho on the boxed components (0 where unbounded)
    lo: jnp.ndarray  # (ny,) box bounds of y_t
    hi: jnp.ndarray
    overlap: jnp.ndarray  # (N, N) bool, regions i and j intersect


@dataclasses.dataclass(frozen=True)
class _Static:
    T: int
    nx: int
    nu: int
    n_pts: int  # points per assignment entry: 2 (segment) or 1 (waypoint)
    opts: BatchOptions


def _ny(st: _Static) -> int:
    return st.nx + st.nu


def _overlap(problem: Problem) -> np.ndarray:
    """Region intersection matrix by LPs (a common point with a 1e-9 slack)."""
    from scipy.optimize import linprog

    n = problem.n_regions
    out = np.eye(n, dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            A = np.vstack([problem.regions[i].A, problem.regions[j].A])
            b = np.concatenate([problem.regions[i].b, problem.regions[j].b]) + 1e-9
            res = linprog(np.zeros(2), A_ub=A, b_ub=b, bounds=[(None, None)] * 2,
                          method="highs")
            out[i, j] = out[j, i] = res.status == 0
    return out


def prepare(problem: Problem, options: BatchOptions | None = None):
    """Host precomputation for one problem: ``(SolverData, static)``; reuse it across calls."""
    opts = options or BatchOptions()
    pa = to_arrays(problem)
    T, nx, nu = problem.T, problem.nx, problem.nu
    ny = nx + nu
    n_pts = 2 if problem.safety == "segment" else 1
    base = _riccati(pa, np.zeros((T, ny)))
    # Green's function of the unconstrained QP: y = vstar - Gpos f for a force f on y
    eye = np.eye(T * ny).reshape(T * ny, T, ny).transpose(1, 2, 0)
    hom = base._replace(c0=0 * base.c0, x0=0 * pa.x0, xf=0 * pa.xf)
    gx, gu = _np_pass(hom, eye)
    Gpos = -np.concatenate([gx, gu], axis=1).transpose(0, 1, 2).reshape(T * ny, T * ny)
    Gpos = 0.5 * (Gpos + Gpos.T)
    vx, vu = _np_pass(base, np.zeros((T, ny, 1)))
    vstar = np.concatenate([vx, vu], axis=1)[:, :, 0].reshape(-1)
    # the problem's own scale: typical response of a position to a unit force
    d = np.diag(Gpos).reshape(T, ny)
    scale_pos = 1.0 / max(np.median(d[1:-1, :2]), 1e-300)
    lo = np.full(ny, -np.inf)
    hi = np.full(ny, np.inf)
    w_box = np.zeros(ny)
    if np.isfinite(pa.v_max) and nx > 2:
        lo[2:nx], hi[2:nx] = -pa.v_max, pa.v_max
        w_box[2:nx] = opts.rho / max(np.median(d[1:-1, 2:nx]), 1e-300)
    if np.isfinite(pa.u_max):
        lo[nx:], hi[nx:] = -pa.u_max, pa.u_max
        w_box[nx:] = opts.rho / max(np.median(d[:, nx:]), 1e-300)
    w_pos = opts.rho * scale_pos
    W = np.tile(w_box, (T, 1))
    cnt = np.zeros(T)
    if n_pts == 2:
        cnt[:-1] += 1
        cnt[1:] += 1
    else:
        cnt += 1
    W[:, :2] = w_pos * cnt[:, None]
    admm = _riccati(pa, W)
    data = SolverData(
        pa=pa, admm=admm, base=base, Gpos=Gpos, vstar=vstar, w_pos=np.array(w_pos),
        w_box=w_box, lo=lo, hi=hi, overlap=_overlap(problem),
    )
    data = jax.tree_util.tree_map(jnp.asarray, data)
    return data, _Static(T=T, nx=nx, nu=nu, n_pts=n_pts, opts=opts)


# ---------------------------------------------------------------------------------------------
# device side
# ---------------------------------------------------------------------------------------------
class _Regions(NamedTuple):
    """The assigned regions gathered per (entry, facet, batch)."""

    A: jnp.ndarray  # (n_assign, m, 2, B)
    b: jnp.ndarray  # (n_assign, m, B)
    v: jnp.ndarray  # (n_assign, m, 2, B) vertices
    e: jnp.ndarray  # (n_assign, m, 2, B) edges v_{j+1} - v_j
    ie2: jnp.ndarray  # (n_assign, m, B) 1 / |e|^2 (0 for padded edges)


def _gather_regions(pa: ProblemArrays, s: jnp.ndarray) -> _Regions:
    """``s``: (n_assign, B) int."""
    verts = pa.verts
    edges = jnp.roll(verts, -1, axis=1) - verts
    e2 = jnp.sum(edges**2, axis=-1)
    ie2 = jnp.where(e2 > 0, 1.0 / jnp.where(e2 > 0, e2, 1.0), 0.0)

    def g3(a):  # (N, m, 2) -> (n, m, 2, B)
        return jnp.transpose(a[s], (0, 2, 3, 1))

    def g2(a):  # (N, m) -> (n, m, B)
        return jnp.transpose(a[s], (0, 2, 1))

    return _Regions(A=g3(pa.facets_A), b=g2(pa.facets_b), v=g3(verts), e=g3(edges), ie2=g2(ie2))


def _project_polygon(reg: _Regions, q: jnp.ndarray) -> jnp.ndarray:
    """Euclidean projection of points ``q``: (n, P, 2, B) onto their entry's polygon."""
    val = jnp.einsum("nmkb,npkb->npmb", reg.A, q) - reg.b[:, None]
    inside = jnp.max(val, axis=2) <= 0.0  # (n, P, B)
    v = reg.v[:, None]
    e = reg.e[:, None]
    d = q[:, :, None] - v  # (n, P, m, 2, B)
    tt = jnp.clip(jnp.sum(d * e, axis=3) * reg.ie2[:, None], 0.0, 1.0)  # (n, P, m, B)
    c = v + tt[:, :, :, None] * e
    dist = jnp.sum((q[:, :, None] - c) ** 2, axis=3)
    j = jnp.argmin(dist, axis=2)  # (n, P, B)
    best = jnp.take_along_axis(c, j[:, :, None, None], axis=2)[:, :, 0]
    return jnp.where(inside[:, :, None], q, best)


def _copies(st: _Static, x: jnp.ndarray) -> jnp.ndarray:
    """Positions of every (entry, point): (n_assign, P, 2, B)."""
    p = x[:, :2]
    if st.n_pts == 2:
        return jnp.stack([p[:-1], p[1:]], axis=1)
    return p[:, None]


def _uncopy(st: _Static, c: jnp.ndarray) -> jnp.ndarray:
    """Adjoint of :func:`_copies`: sum of the copies of each point, (T, 2, B)."""
    if st.n_pts == 2:
        z = jnp.zeros((st.T,) + c.shape[2:], c.dtype)
        return z.at[:-1].add(c[:, 0]).at[1:].add(c[:, 1])
    return c[:, 0]


class _Admm(NamedTuple):
    zc: jnp.ndarray  # (n, P, 2, B) projected position copies
    wc: jnp.ndarray  # scaled duals
    zb: jnp.ndarray  # (T, ny, B) projected boxed y
    wb: jnp.ndarray
    x: jnp.ndarray  # (T, nx, B) last x-update
    u: jnp.ndarray


def _admm(data: SolverData, st: _Static, reg: _Regions, nb: int) -> _Admm:
    o = st.opts
    T, nx, ny = st.T, st.nx, _ny(st)
    dt = data.vstar.dtype
    lo = data.lo[None, :, None]
    hi = data.hi[None, :, None]
    wb_ = data.w_box[None, :, None]
    ystar = data.vstar.reshape(T, ny)[:, :, None] * jnp.ones((1, 1, nb), dt)
    xs, us = ystar[:, :nx], ystar[:, nx:]
    zc0 = _project_polygon(reg, _copies(st, xs))
    s0 = _Admm(zc=zc0, wc=jnp.zeros_like(zc0), zb=jnp.clip(ystar, lo, hi),
               wb=jnp.zeros_like(ystar), x=xs, u=us)

    def step(s: _Admm, _):
        hpos = -data.w_pos * _uncopy(st, s.zc - s.wc)
        hy = -wb_ * (s.zb - s.wb)
        hy = hy.at[:, :2].add(hpos)
        x, u = lq_pass(data.admm, hy)
        yc = _copies(st, x)
        yb = jnp.concatenate([x, u], axis=1)
        yc = o.alpha * yc + (1 - o.alpha) * s.zc
        yb = o.alpha * yb + (1 - o.alpha) * s.zb
        zc = _project_polygon(reg, yc + s.wc)
        zb = jnp.clip(yb + s.wb, lo, hi)
        return _Admm(zc=zc, wc=s.wc + yc - zc, zb=zb, wb=s.wb + yb - zb, x=x, u=u), None

    s, _ = lax.scan(step, s0, None, length=o.iters)
    return s


class _Check(NamedTuple):
    valid: jnp.ndarray  # (B,)
    violation: jnp.ndarray  # (B,)
    objective: jnp.ndarray  # (B,)


def check_batch(data: SolverData, st: _Static, reg: _Regions, x, u) -> _Check:
    """The validity rule of SPEC §1 in JAX, per sequence; x: (T, nx, B), u: (T, nu, B)."""
    pa = data.pa
    h = 0.5 * pa.dt
    f = jnp.einsum("ij,tjb->tib", pa.A, x) + jnp.einsum("ij,tjb->tib", pa.B, u)
    res = x[1:] - x[:-1] - h * (f[1:] + f[:-1])
    scale = 1.0 + jnp.max(jnp.abs(x), axis=(0, 1))
    dyn = jnp.max(jnp.abs(res), axis=(0, 1)) / scale
    bnd = jnp.maximum(jnp.max(jnp.abs(x[0] - pa.x0[:, None]), axis=0),
                      jnp.max(jnp.abs(x[-1] - pa.xf[:, None]), axis=0))
    ub = jnp.max(jnp.abs(u), axis=(0, 1)) - pa.u_max
    vb = jnp.max(jnp.abs(x[:, 2:]), axis=(0, 1)) - pa.v_max if st.nx > 2 else -jnp.inf + 0 * dyn
    q = _copies(st, x)
    val = jnp.einsum("nmkb,npkb->npmb", reg.A, q) - reg.b[:, None]
    rg = jnp.max(val, axis=(0, 1, 2))
    c = CHECK_MARGIN
    finite = jnp.all(jnp.isfinite(x), axis=(0, 1)) & jnp.all(jnp.isfinite(u), axis=(0, 1))
    valid = (finite & (dyn <= c * TOL_DYN) & (bnd <= c * TOL_BOUNDARY) & (ub <= c * TOL_BOUND)
             & (vb <= c * TOL_BOUND) & (rg <= c * TOL_REGION))
    viol = jnp.maximum(jnp.maximum(dyn, bnd), jnp.maximum(jnp.maximum(ub, vb), rg))
    viol = jnp.where(finite, jnp.maximum(viol, 0.0), jnp.inf)
    obj = jnp.einsum("tib,ij,tjb->b", u, pa.R, u)
    return _Check(valid=valid, violation=viol, objective=obj)


class _Cons(NamedTuple):
    """Every inequality constraint ``c0 y[i0] + c1 y[i1] <= d`` of each sequence, (B, n_c)."""

    i0: jnp.ndarray  # (n_c,) int, index into y flattened t-major
    i1: jnp.ndarray
    c0: jnp.ndarray  # (B, n_c)
    c1: jnp.ndarray
    d: jnp.ndarray
    ok: jnp.ndarray  # (B, n_c) bool: may be made active (free point, not a duplicate)


def _constraints(data: SolverData, st: _Static, reg: _Regions, s: jnp.ndarray) -> _Cons:
    T, ny = st.T, _ny(st)
    n, m = reg.b.shape[:2]
    P = st.n_pts
    nb = reg.b.shape[-1]
    t_pt = np.arange(n)[:, None] + (np.arange(P)[None, :] if P == 2 else 0)  # (n, P)
    t_f = np.broadcast_to(t_pt[:, :, None], (n, P, m))
    i0f = (t_f * ny).reshape(-1)
    i1f = i0f + 1
    free = (t_f > 0) & (t_f < T - 1)
    c0f = jnp.broadcast_to(reg.A[:, None, :, 0], (n, P, m, nb)).reshape(-1, nb).T
    c1f = jnp.broadcast_to(reg.A[:, None, :, 1], (n, P, m, nb)).reshape(-1, nb).T
    df = jnp.broadcast_to(reg.b[:, None], (n, P, m, nb)).reshape(-1, nb).T
    real = jnp.broadcast_to(jnp.any(reg.A != 0, axis=2)[:, None], (n, P, m, nb))
    okf = real & free[..., None]
    if P == 2:  # point t of entry t repeats point t of entry t-1 when the region is the same
        dup = jnp.concatenate([jnp.zeros((1, nb), bool), s[1:] == s[:-1]], axis=0)  # (n, B)
        okf = okf.at[:, 0].set(okf[:, 0] & ~dup[:, None])
    okf = okf.reshape(-1, nb).T
    # boxes: y_t[i] <= hi_i and -y_t[i] <= -lo_i for bounded components
    tb = np.arange(T)[:, None] * ny + np.arange(ny)[None, :]
    ib = np.concatenate([tb.reshape(-1), tb.reshape(-1)])
    sg = np.concatenate([np.ones(T * ny), -np.ones(T * ny)])
    lim = jnp.concatenate([jnp.tile(data.hi, T), -jnp.tile(data.lo, T)])
    finite = jnp.isfinite(lim)
    tt = np.concatenate([np.arange(T).repeat(ny)] * 2)
    comp = np.concatenate([np.tile(np.arange(ny), T)] * 2)
    fixed = ((tt == 0) | (tt == T - 1)) & (comp < st.nx)  # x_0 and x_{T-1} are not free
    okb = finite & ~fixed
    db = jnp.where(finite, lim, 1.0)
    ones = jnp.ones((nb, 1))
    return _Cons(
        i0=jnp.asarray(np.concatenate([i0f, ib])),
        i1=jnp.asarray(np.concatenate([i1f, ib])),
        c0=jnp.concatenate([c0f, ones * sg[None]], axis=1),
        c1=jnp.concatenate([c1f, ones * 0.0 * sg[None]], axis=1),
        d=jnp.concatenate([df, ones * db[None]], axis=1),
        ok=jnp.concatenate([okf, jnp.broadcast_to(okb[None], (nb, okb.shape[0]))], axis=1),
    )


def _con_values(st: _Static, data: SolverData, reg: _Regions, x, u) -> jnp.ndarray:
    """``c0 y[i0] + c1 y[i1] - d`` of every constraint of :func:`_constraints`, computed from
    the structure (facets on the copies, then the boxes) rather than by gathers: (B, n_c)."""
    nb = x.shape[-1]
    val = jnp.einsum("nmkb,npkb->npmb", reg.A, _copies(st, x)) - reg.b[:, None]
    y = jnp.concatenate([x, u], axis=1)
    hi = jnp.where(jnp.isfinite(data.hi), data.hi, -1.0 + 0 * data.hi)[None, :, None]
    lo = jnp.where(jnp.isfinite(data.lo), data.lo, 1.0 + 0 * data.lo)[None, :, None]
    allv = jnp.concatenate([val.reshape(-1, nb), (y - hi).reshape(-1, nb),
                            (lo - y).reshape(-1, nb)], axis=0)
    return allv.T


def _schur(data: SolverData, cons: _Cons, sel: jnp.ndarray):
    """Gathered Schur complement of the constraints in slots ``sel`` (B, k):
    ``S = C_J Gpos C_J'`` (B, k, k) and ``r = C_J y* - d_J`` (B, k)."""
    take = functools.partial(jnp.take_along_axis, axis=1)
    i0 = cons.i0[sel]
    i1 = cons.i1[sel]
    c0 = take(cons.c0, sel)
    c1 = take(cons.c1, sel)
    G = data.Gpos

    def gg(ia, ib):
        return G[ia[:, :, None], ib[:, None, :]]

    a0, a1 = c0[:, :, None], c1[:, :, None]
    b0, b1 = c0[:, None, :], c1[:, None, :]
    S = (a0 * b0 * gg(i0, i0) + a0 * b1 * gg(i0, i1)
         + a1 * b0 * gg(i1, i0) + a1 * b1 * gg(i1, i1))
    r = c0 * data.vstar[i0] + c1 * data.vstar[i1] - take(cons.d, sel)
    return S, r


def _masked_solve(S: jnp.ndarray, b: jnp.ndarray, on: jnp.ndarray) -> jnp.ndarray:
    """Solve ``S_JJ x_J = b_J`` for the slots ``on`` (B, k); 0 elsewhere. A relative 1e-11
    ridge keeps the solve defined when active constraints are linearly dependent."""
    k = S.shape[-1]
    both = on[:, :, None] & on[:, None, :]
    diag = jnp.diagonal(S, axis1=1, axis2=2)
    ridge = 1e-11 * jnp.max(jnp.where(on, diag, 0.0), axis=1, keepdims=True) + 1e-300
    Sm = jnp.where(both, S, 0.0) + jnp.eye(k)[None] * jnp.where(on, ridge, 1.0)[:, :, None]
    L = jnp.linalg.cholesky(Sm)
    x = jax.scipy.linalg.cho_solve((L, True), jnp.where(on, b, 0.0)[..., None])[..., 0]
    return jnp.where(on, x, 0.0)


def _primal(data: SolverData, st: _Static, cons: _Cons, sel, lam):
    """Trajectory of multipliers ``lam`` (B, k) on constraints ``sel``: one exact linear pass
    with forces ``C_J' lam``; returns x (T, nx, B), u (T, nu, B)."""
    take = functools.partial(jnp.take_along_axis, axis=1)
    T, ny = st.T, _ny(st)
    nb = sel.shape[0]
    rows = jnp.arange(nb)[:, None]
    f = jnp.zeros((nb, T * ny), lam.dtype)
    f = f.at[rows, cons.i0[sel]].add(take(cons.c0, sel) * lam)
    f = f.at[rows, cons.i1[sel]].add(take(cons.c1, sel) * lam)
    return lq_pass(data.base, jnp.transpose(f.reshape(nb, T, ny), (1, 2, 0)))


class _Dual(NamedTuple):
    """State of the dual active-set method (Goldfarb-Idnani), k slots per sequence."""

    sel: jnp.ndarray  # (B, k) constraint of each slot
    on: jnp.ndarray  # (B, k) slot in use (tight, or the pending one)
    pend: jnp.ndarray  # (B, k) the constraint being added (at most one)
    lam: jnp.ndarray  # (B, k) multipliers, >= 0
    done: jnp.ndarray  # (B,) no violated constraint left (optimal)
    full: jnp.ndarray  # (B,) stopped without an optimum (out of slots, or infeasible)
    done_bad: jnp.ndarray  # (B,) proved infeasible (or pre-screened as such)
    steps: jnp.ndarray  # (B,) iterations used


def _dual_active_set(data: SolverData, st: _Static, reg: _Regions, cons: _Cons, sel,
                     on, bad) -> _Dual:
    """Goldfarb-Idnani dual active-set iterations from the tight set ``on`` (B, k).

    First the warm start is made dual feasible (constraints with negative multipliers are
    dropped, a few times). Each iteration then takes the most violated constraint ``q`` and
    raises its multiplier while the tight set stays tight; a multiplier reaching 0 first drops
    its constraint (partial step), otherwise ``q`` becomes tight (full step). Multipliers stay
    >= 0 throughout, so when nothing is violated the point satisfies KKT: it is the QP optimum.
    """
    o = st.opts
    nb, k = sel.shape
    S, r = _schur(data, cons, sel)
    for _ in range(3):
        lam = _masked_solve(S, r, on)
        on = on & (lam > 0)
    lam = _masked_solve(S, r, on)
    cold = jnp.any(on & (lam <= 0), axis=1, keepdims=True)
    on = on & ~cold
    lam = jnp.where(on, lam, 0.0)
    rows = jnp.arange(nb)[:, None]
    n_c = cons.d.shape[1]

    def step(s: _Dual, _):
        x, u = _primal(data, st, cons, s.sel, s.lam)
        g_raw = _con_values(st, data, reg, x, u)
        in_set = jnp.zeros((nb, n_c), bool).at[rows, s.sel].set(s.on)
        g = jnp.where(cons.ok & ~in_set, g_raw, -jnp.inf)
        tol = 1e-8 * (1.0 + jnp.max(jnp.abs(x), axis=(0, 1)))
        q = jnp.argmax(g, axis=1)
        gq = jnp.max(g, axis=1)
        has_pend = jnp.any(s.pend, axis=1)
        free = ~s.on
        slot = jnp.argmax(free, axis=1)
        new = ~has_pend & (gq > tol) & ~s.done
        full = s.full | (new & ~jnp.any(free, axis=1))
        new = new & ~full
        done = s.done | (~has_pend & (gq <= tol))
        onehot = jax.nn.one_hot(slot, k, dtype=bool) & new[:, None]
        sel_ = jnp.where(onehot, q[:, None].astype(s.sel.dtype), s.sel)
        on_ = s.on | onehot
        pend = s.pend | onehot
        lam = jnp.where(onehot, 0.0, s.lam)
        active = (has_pend | new) & ~done & ~full
        # direction: d lam_J per unit increase of the pending multiplier
        S, _ = _schur(data, cons, sel_)
        J = on_ & ~pend
        pf = pend.astype(S.dtype)
        S_jp = jnp.einsum("bij,bj->bi", S, pf)
        dl = _masked_solve(S, -S_jp, J)
        s_pp = jnp.einsum("bi,bi->b", pf, S_jp) + jnp.einsum("bi,bi->b", S_jp, dl)
        s_pp = jnp.maximum(s_pp, 1e-300)
        # the pending constraint's violation now (x was computed with its current lam)
        g_p = jnp.sum(jnp.where(pend, jnp.take_along_axis(g_raw, sel_, axis=1), 0.0), axis=1)
        t_f = jnp.maximum(g_p, 0.0) / s_pp
        ratio = jnp.where(J & (dl < 0), lam / jnp.where(dl < 0, -dl, 1.0), jnp.inf)
        t_p = jnp.min(ratio, axis=1)
        j_blk = jnp.argmin(ratio, axis=1)
        t = jnp.minimum(t_f, t_p)
        lam_n = jnp.maximum(lam + t[:, None] * jnp.where(J, dl, 0.0) + t[:, None] * pf, 0.0)
        full_step = t_f <= t_p
        # q is (numerically) a combination of the tight set and nothing can be dropped: the
        # constraints are inconsistent, the QP is infeasible (Goldfarb-Idnani's exit)
        s_diag = jnp.einsum("bi,bi->b", pf, S_jp)
        infeas = active & (s_pp <= 1e-9 * s_diag) & ~jnp.isfinite(t_p) & (g_p > tol)
        done_bad = s.done_bad | infeas
        active = active & ~infeas
        drop = jax.nn.one_hot(j_blk, k, dtype=bool) & ~full_step[:, None]
        on_n = on_ & ~drop
        lam_n = jnp.where(drop, 0.0, lam_n)
        pend_n = jnp.where(full_step[:, None], False, pend)
        a = active[:, None]
        return _Dual(
            sel=jnp.where(a, sel_, s.sel), on=jnp.where(a, on_n, s.on),
            pend=jnp.where(a, pend_n, s.pend), lam=jnp.where(a, lam_n, s.lam),
            done=done, full=full | done_bad, done_bad=done_bad, steps=s.steps + active,
        ), None

    s0 = _Dual(sel=sel, on=on, pend=jnp.zeros_like(on), lam=lam,
               done=jnp.zeros((nb,), bool), full=bad, done_bad=bad,
               steps=jnp.zeros((nb,), jnp.int32))
    def body(c):
        it, s = c
        return it + 1, step(s, None)[0]

    def cond(c):
        it, s = c
        return (it < o.rounds) & jnp.any(~s.done & ~s.full)

    _, s = lax.while_loop(cond, body, (jnp.array(0), s0))
    return s


def _flat_y(x, u):
    """(T, nx, B), (T, nu, B) -> (B, T*ny)."""
    y = jnp.concatenate([x, u], axis=1)
    return jnp.transpose(y, (2, 0, 1)).reshape(y.shape[2], -1)


class _Best(NamedTuple):
    x: jnp.ndarray
    u: jnp.ndarray
    valid: jnp.ndarray
    objective: jnp.ndarray
    violation: jnp.ndarray
    converged: jnp.ndarray
    rounds: jnp.ndarray


def _keep_better(best: _Best, x, u, chk: _Check, conv, rnd) -> _Best:
    """Prefer valid over invalid, then lower objective (valid) or lower violation (invalid)."""
    cand_obj = jnp.where(chk.valid, chk.objective, jnp.inf)
    better = jnp.where(
        chk.valid,
        ~best.valid | (cand_obj < best.objective) | (conv & ~best.converged),
        ~best.valid & (chk.violation < best.violation),
    )
    better = better & ~(best.converged & ~conv)

    def pick(a, b):
        return jnp.where(better, a, b)

    return _Best(
        x=pick(x, best.x), u=pick(u, best.u), valid=pick(chk.valid, best.valid),
        objective=pick(cand_obj, best.objective), violation=pick(chk.violation, best.violation),
        converged=pick(conv, best.converged), rounds=pick(rnd, best.rounds),
    )


def _screen(data: SolverData, st: _Static, reg: _Regions, s: jnp.ndarray) -> jnp.ndarray:
    """(B,) True where the assignment is certainly infeasible."""
    pa = data.pa
    tol = 1e-7 * (1.0 + jnp.max(jnp.abs(pa.x0)) + jnp.max(jnp.abs(pa.xf)))
    v0 = jnp.max(jnp.einsum("mkb,k->mb", reg.A[0], pa.x0[:2]) - reg.b[0], axis=0)
    vf = jnp.max(jnp.einsum("mkb,k->mb", reg.A[-1], pa.xf[:2]) - reg.b[-1], axis=0)
    bad = (v0 > tol) | (vf > tol)
    if st.n_pts == 2:
        bad = bad | jnp.any(~data.overlap[s[:-1], s[1:]], axis=0)
    return bad


def _solve(data: SolverData, st: _Static, s: jnp.ndarray) -> _Best:
    """Solve the batch ``s``: (n_assign, B) int. Pure; jit with ``st`` static."""
    o = st.opts
    nb = s.shape[1]
    reg = _gather_regions(data.pa, s)
    adm = _admm(data, st, reg, nb)
    chk = check_batch(data, st, reg, adm.x, adm.u)
    inf = jnp.full((nb,), jnp.inf)
    best = _Best(x=adm.x, u=adm.u, valid=chk.valid,
                 objective=jnp.where(chk.valid, chk.objective, inf),
                 violation=chk.violation, converged=jnp.zeros((nb,), bool),
                 rounds=jnp.full((nb,), o.iters))
    cons = _constraints(data, st, reg, s)
    # initial active set: facets the projected copies touch, boxes at their bound, weighted by
    # the dual force on that copy
    zc = adm.zc
    tol_act = 1e-7 * (1.0 + jnp.max(jnp.abs(zc)))
    val_f = jnp.einsum("nmkb,npkb->npmb", reg.A, zc) - reg.b[:, None]
    force = jnp.sqrt(jnp.sum(adm.wc**2, axis=2))[:, :, None]  # (n, P, 1, B)
    sc_f = jnp.where(val_f >= -tol_act, force, 0.0)
    sc_f = jnp.moveaxis(sc_f.reshape(-1, nb), 0, 1)
    wbf = _flat_y(adm.wb[:, : st.nx], adm.wb[:, st.nx :])
    sc_b = jnp.concatenate([jnp.maximum(wbf, 0.0), jnp.maximum(-wbf, 0.0)], axis=1)
    score = jnp.concatenate([sc_f, sc_b], axis=1)
    k = min(o.k_active, score.shape[1])
    score = jnp.where(cons.ok, score, 0.0)
    top, sel = lax.top_k(score, k)
    on = (top > 0) & (jnp.arange(k) < o.k_warm)[None]
    # cheap screen: fixed end points outside their region, or (segment mode) consecutive regions
    # that do not overlap, are infeasible; those sequences skip the polish
    bad = _screen(data, st, reg, s)
    dual = _dual_active_set(data, st, reg, cons, sel, on, bad)
    x, u = _primal(data, st, cons, dual.sel, dual.lam)
    chk = check_batch(data, st, reg, x, u)
    if _DEBUG:
        jax.debug.print("dual: steps {s} done {d} full {f} n_on {n}", s=dual.steps, d=dual.done,
                        f=dual.full, n=jnp.sum(dual.on, axis=1))
    conv = dual.done & ~dual.full & chk.valid
    best = _keep_better(best, x, u, chk, conv, o.iters + dual.steps)
    return best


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
    data, st = _prepared(problem, opts)
    nb = r.shape[0]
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
        converged=best.converged, iterations=best.rounds,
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

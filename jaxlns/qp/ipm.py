"""A batched interior-point solver of the fixed-assignment QP when every region is a box.

With axis-aligned box regions (the maps of :mod:`jaxlns.maps`) every constraint of the
fixed-assignment QP (SPEC §1) is a bound on one coordinate of ``y_t = (x_t, u_t)``: a
waypoint's position lies in the intersection of its segments' boxes (a box), the velocity and
the control in their bounds. The QP is then

.. math::
    \\min \\sum_t u_t^T R u_t \\quad \\text{s.t. trapezoid dynamics},\\ x_0 = x0,\\
    x_{T-1} = xf,\\ lo_t \\le y_t \\le hi_t,

and a primal-dual interior-point method (Mehrotra's predictor-corrector, as HPIPM and the
MPC literature solve it) reduces each Newton step to an LQ problem whose state and control
weights are diagonal (the barrier's ``z/s``): one Riccati factorization and two linear passes
per iteration (the first in the factorization's scan), ``O(T)`` work however many constraints
are active. The active-set solver of :mod:`jaxlns.qp.batched` keeps a few dozen active
constraints; a route through hundreds of boxes holds more, and this method answers there
(:mod:`jaxlns.lns.candidates` uses it for long routes on box maps).

The terminal state is held by a penalty ``rho/2 |x_{T-1} - xf|^2`` (:data:`RHO`) with its
multiplier updated every iteration (the method of multipliers), until ``x_{T-1}`` is within
:data:`END_TOL` of ``xf``; ``x_0`` is fixed in the LQ pass itself. A window of a longer
trajectory (:meth:`BoxSolver.solve_windows`, :mod:`jaxlns.lns.windows`) holds ``u_0`` the
same way as ``x_0`` and the last ``(x, u)`` by the same penalty. An answer is feasible when
the iteration converged (the gap ``m mu`` within :data:`GAP_TOL` of the objective, the
infeasibility left below :data:`INFEAS_TOL`) and its trajectory meets every bound and the
boundary states within the plan check's tolerance; anything else is reported not feasible
(an infeasible QP never converges). Callers that keep a plan re-solve it with Clarabel
(batched-lns's certification does).

Everything on the device is a pure function of named arrays (:class:`BoxQP`); the host builds
the bounds of each assignment (:func:`jaxlns.qp.boxes.assignment_bounds`).
"""

from __future__ import annotations

import functools
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxlns.problem import Problem, discrete_step
from jaxlns.qp import compile_cache
from jaxlns.qp.batched.ops import mat_vec
from jaxlns.qp.boxes import CHECK_TOL, assignment_bounds, world_boxes

jax.config.update("jax_enable_x64", True)  # float64, as jaxlns.qp.batched

#: the terminal penalty weight (relative to the control weight's scale)
RHO = 1e8
#: converged when ``m mu <= GAP_TOL (1 + objective)``
GAP_TOL = 1e-9
#: and the infeasibility left (the product of ``1 - alpha`` over the steps) below this
INFEAS_TOL = 1e-10
#: and the terminal state within this of xf (relative to 1 + |xf|)
END_TOL = 1e-10
#: iterations at most
MAX_ITERS = 40
#: a QP whose infeasibility left is above STALL_LEFT after STALL_ITERS stops (infeasible)
STALL_ITERS = 8
STALL_LEFT = 1e-2
#: fraction of the step to the boundary taken
STEP = 0.99
#: the starting barrier, times the unconstrained trajectory's energy per bound
INIT_MU = 1e4


class BoxQP(NamedTuple):
    """One problem's dynamics in the coordinates of :class:`jaxlns.qp.batched.lq.Gains`
    (``z_t = x_t - N u_t``, ``z_{t+1} = M z_t + Bd u_t``): M (nx, nx), N, Bd (nx, nu),
    R2 = 2R (nu, nu). The boundary values are the batch's (:func:`solve_batch`)."""

    M: jnp.ndarray
    N: jnp.ndarray
    Bd: jnp.ndarray
    R2: jnp.ndarray


def box_qp(problem: Problem) -> BoxQP:
    M, N = discrete_step(problem)
    nx = M.shape[0]
    return BoxQP(M=M, N=N, Bd=(M + np.eye(nx)) @ N, R2=2.0 * np.asarray(problem.R, float))


# -- the batch on the device: every array batch-last, (..., B) ---------------------------------
# products of tiny matrices as unrolled broadcasts over the batch axis (the layout of
# jaxlns.qp.batched, whose ops.mat_vec is the constant-matrix case: XLA's CPU batched dots
# are slow for 2x4 and 4x4 blocks)
def _cm(A, X):
    """Constant A (m, n) times batched X (n, k, B)."""
    return sum(A[:, j, None, None] * X[None, j] for j in range(A.shape[1]))


def _mc(X, A):
    """Batched X (m, n, B) times constant A (n, k)."""
    return sum(X[:, j, None, :] * A[None, j, :, None] for j in range(A.shape[0]))


def _mm(X, Y):
    """Batched X (m, n, B) times batched Y (n, k, B)."""
    return sum(X[:, j, None, :] * Y[None, j] for j in range(X.shape[1]))


def _mv(X, v):
    """Batched X (m, n, B) times batched v (n, B)."""
    return sum(X[:, j] * v[j] for j in range(X.shape[1]))


def _tr(X):
    return jnp.swapaxes(X, 0, 1)


def _diag(w):
    """(n, B) -> (n, n, B)."""
    return jnp.eye(w.shape[0], dtype=w.dtype)[:, :, None] * w[None]


def _inv_spd(X):
    """Inverse of symmetric positive definite X (n, n, B), n tiny: Gauss-Jordan unrolled
    (no pivoting needed)."""
    n = X.shape[0]
    a = [[X[i, j] for j in range(n)] for i in range(n)]
    e = [[jnp.ones_like(X[0, 0]) if i == j else jnp.zeros_like(X[0, 0]) for j in range(n)]
         for i in range(n)]
    for k in range(n):
        piv = 1.0 / a[k][k]
        a[k] = [v * piv for v in a[k]]
        e[k] = [v * piv for v in e[k]]
        for i in range(n):
            if i != k:
                f = a[i][k]
                a[i] = [v - f * w for v, w in zip(a[i], a[k])]
                e[i] = [v - f * w for v, w in zip(e[i], e[k])]
    return jnp.stack([jnp.stack(r) for r in e])


def _split_h(q: BoxQP, h: jnp.ndarray):
    """Linear terms on ``y_t`` as terms on ``(z_t, u_t)``: h'y = hx'(z + N u) + hu'u."""
    nx = q.M.shape[0]
    hx = h[:, :nx]
    hu = mat_vec(q.N.T, hx) + h[:, nx:]
    return hx, hu


def _factor(q: BoxQP, W: jnp.ndarray, h: jnp.ndarray):
    """Riccati factorization of the LQ problems with diagonal weights ``W`` (T, ny, B) on
    ``y_t``, and in the same backward scan the linear pass of the terms ``h`` (T, ny, B):
    ``(fac, lin)``, fac = (feedback gains K (T-1, nu, nx, B), inverse control Hessians Qi
    (T-1, nu, nu, B) of steps 1..T-1, the stage-0 inverse G0 (nu, nu, B), the cost-to-go
    P_1 (nx, nx, B)), lin = :func:`_back`'s for ``h``."""
    nx = q.M.shape[0]
    B = W.shape[-1]
    R2 = q.R2[:, :, None]
    hx, hu = _split_h(q, h)

    def back(carry, inp):
        P, p = carry
        w, hx_t, hu_t = inp
        wx, wu = w[:nx], w[nx:]
        BP = _cm(q.Bd.T, P)
        NW = q.N.T[:, :, None] * wx[None]  # N' diag(wx)
        Quz = NW + _mc(BP, q.M)
        Quu = _mc(NW, q.N) + _diag(wu) + R2 + _mc(BP, q.Bd)
        Qi = _inv_spd(0.5 * (Quu + _tr(Quu)))
        K = -_mm(Qi, Quz)
        P = _diag(wx) + _mc(_cm(q.M.T, P), q.M) + _mm(_tr(Quz), K)
        qu = hu_t + mat_vec(q.Bd.T, p)
        p = hx_t + mat_vec(q.M.T, p) + _mv(_tr(K), qu)
        return (0.5 * (P + _tr(P)), p), (K, Qi, -_mv(Qi, qu))

    zero = (jnp.zeros((nx, nx, B), W.dtype), jnp.zeros((nx, B), W.dtype))
    (P1, p1), (K, Qi, ks) = lax.scan(back, zero, (W[1:], hx[1:], hu[1:]), reverse=True)
    G0 = _inv_spd(R2 + _diag(W[0, nx:]) + _mc(_cm(q.N.T, P1), q.N))
    return (K, Qi, G0, P1), (p1, ks)


def _back(q: BoxQP, fac, h: jnp.ndarray):
    """The backward linear pass for terms ``h`` on the factorization ``fac``: the costate
    after stage 0, p_1 (nx, B), and the feedforward terms k (T-1, nu, B)."""
    K, Qi, _, _ = fac
    nx = q.M.shape[0]
    hx, hu = _split_h(q, h)

    def back(p, inp):
        hx_t, hu_t, K_t, Qi_t = inp
        qu = hu_t + mat_vec(q.Bd.T, p)
        return hx_t + mat_vec(q.M.T, p) + _mv(_tr(K_t), qu), -_mv(Qi_t, qu)

    zero = jnp.zeros((nx, h.shape[-1]), h.dtype)
    return lax.scan(back, zero, (hx[1:], hu[1:], K, Qi), reverse=True)


def _forward(q: BoxQP, fac, lin, h: jnp.ndarray, y0: jnp.ndarray, window: bool) -> jnp.ndarray:
    """The LQ problems' solution ``y`` (T, ny, B) from the factorization and the linear
    pass of ``h`` (dynamics exact, ``x_0 = y0[:nx]``; with ``window`` also ``u_0 =
    y0[nx:]``)."""
    K, _, G0, P1 = fac
    p1, ks = lin
    nx = q.M.shape[0]
    x0 = y0[:nx]
    if window:
        u0 = y0[nx:]
    else:
        Mx0 = mat_vec(q.M, x0)
        u0 = -_mv(G0, mat_vec(q.N.T, _mv(P1, Mx0)) + h[0, nx:] + mat_vec(q.N.T, p1))
    z0 = x0 - mat_vec(q.N, u0)

    def fwd(carry, inp):
        z, u = carry
        K_t, k_t = inp
        z = mat_vec(q.M, z) + mat_vec(q.Bd, u)
        u = _mv(K_t, z) + k_t
        return (z, u), (z, u)

    _, (zs, us) = lax.scan(fwd, (z0, u0), (K, ks))
    z = jnp.concatenate([z0[None], zs])
    u = jnp.concatenate([u0[None], us])
    x = z + mat_vec(q.N, u)
    return jnp.concatenate([x, u], axis=1)


def _total(v):
    """Per-QP sums over (T, ny, B) -> (B,)."""
    return jnp.sum(v, axis=(0, 1))


def _max_step(v: jnp.ndarray, dv: jnp.ndarray, live: jnp.ndarray) -> jnp.ndarray:
    """Per QP, the largest ``a <= 1`` keeping ``v + a dv >= 0`` where ``live``: (B,)."""
    ratio = jnp.where(live & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, axis=(0, 1)))


@functools.partial(jax.jit, static_argnames="window")
def solve_batch(q: BoxQP, lo: jnp.ndarray, hi: jnp.ndarray, live: jnp.ndarray,
                y0: jnp.ndarray, yf: jnp.ndarray, window: bool = False):
    """Mehrotra's predictor-corrector on a batch: lo, hi (T, ny, B) bounds (``+-inf`` where
    none), live (B,), boundary values y0, yf (ny, B): ``x_0 = y0[:nx]``, ``x_{T-1} =
    yf[:nx]``, and with ``window`` also ``u_0 = y0[nx:]`` and ``u_{T-1} = yf[nx:]`` (a window
    of a longer trajectory whose ends stay put, :meth:`BoxSolver.solve_windows`) -> y (T, ny,
    B), objective (B,), converged and within the bounds (B,), iterations (B,), infeasibility
    left (B,). A QP stops when it converges or stalls; the loop runs while any goes on."""
    T, ny, B = lo.shape
    nx = q.M.shape[0]
    ne = ny if window else nx  # the fixed terminal values
    fl, fu = jnp.isfinite(lo), jnp.isfinite(hi)
    m = jnp.maximum(_total(fl) + _total(fu), 1)
    lo0, hi0 = jnp.where(fl, lo, 0.0), jnp.where(fu, hi, 0.0)
    # the terminal penalty, scaled to the control weight
    rho = RHO * jnp.max(jnp.abs(q.R2))
    end_scale = 1.0 + jnp.max(jnp.abs(yf[:ne]), axis=0)
    Wt = jnp.zeros((T, ny, B), lo.dtype).at[T - 1, :ne].set(rho)
    ht = jnp.zeros((T, ny, B), lo.dtype).at[T - 1, :ne].set(-rho * yf[:ne])

    def objective(y):
        u = y[:, nx:]
        return 0.5 * _total(mat_vec(q.R2, u) * u)

    # start: the unconstrained minimum-energy trajectory, the slacks centred in each bound
    # pair, the duals at a barrier INIT_MU times the energy per bound (bench/box_ipm.py: 11
    # iterations where the trajectory's own slacks with a small barrier take 30-50)
    fac, lin = _factor(q, Wt, ht)
    y = _forward(q, fac, lin, ht, y0, window)
    width = jnp.where(fl & fu, hi0 - lo0, jnp.inf)
    sl = jnp.where(fl, jnp.where(fu, 0.5 * width, jnp.maximum(y - lo0, 1.0)), 1.0)
    su = jnp.where(fu, jnp.where(fl, 0.5 * width, jnp.maximum(hi0 - y, 1.0)), 1.0)
    mu0 = INIT_MU * jnp.maximum(objective(y), 1e-6) / m
    zl = jnp.where(fl, mu0 / sl, 0.0)
    zu = jnp.where(fu, mu0 / su, 0.0)

    def gap(sl, su, zl, zu):
        return _total(sl * zl * fl) + _total(su * zu * fu)

    def rhs(y, sl, su, zl, zu, htn, rcl, rcu):
        """The Newton step's LQ terms for complementarity residuals ``rcl``, ``rcu``."""
        rpl = jnp.where(fl, y - lo0 - sl, 0.0)
        rpu = jnp.where(fu, hi0 - y - su, 0.0)
        h = htn - zl + (rcl + zl * rpl) / sl - (zl / sl) * y \
            + zu - (rcu + zu * rpu) / su - (zu / su) * y
        return h, rpl, rpu

    def newton(y, sl, su, zl, zu, rcl, rcu, rpl, rpu, y_new):
        dy = y_new - y
        dsl = jnp.where(fl, dy + rpl, 0.0)
        dsu = jnp.where(fu, -dy + rpu, 0.0)
        dzl = jnp.where(fl, -(rcl + zl * dsl) / sl, 0.0)
        dzu = jnp.where(fu, -(rcu + zu * dsu) / su, 0.0)
        a = jnp.minimum(jnp.minimum(_max_step(sl, dsl, fl), _max_step(su, dsu, fu)),
                        jnp.minimum(_max_step(zl, dzl, fl), _max_step(zu, dzu, fu)))
        return dy, dsl, dsu, dzl, dzu, a

    def step(state):
        y, sl, su, zl, zu, nu, left, it, done = state
        mu = gap(sl, su, zl, zu) / m
        htn = ht.at[T - 1, :ne].add(nu)  # the terminal multiplier's term on x_{T-1}
        W = Wt + jnp.where(fl, zl / sl, 0.0) + jnp.where(fu, zu / su, 0.0)
        # predictor (affine scaling): its linear pass rides on the factorization's scan
        rcl, rcu = sl * zl, su * zu
        h, rpl, rpu = rhs(y, sl, su, zl, zu, htn, rcl, rcu)
        fac, lin = _factor(q, W, h)
        dy, dsl, dsu, dzl, dzu, a = newton(y, sl, su, zl, zu, rcl, rcu, rpl, rpu,
                                           _forward(q, fac, lin, h, y0, window))
        mu_aff = gap(sl + a * dsl, su + a * dsu, zl + a * dzl, zu + a * dzu) / m
        sigma = jnp.clip(mu_aff / mu, 0.0, 1.0) ** 3
        # corrector
        rcl = sl * zl + dsl * dzl - sigma * mu
        rcu = su * zu + dsu * dzu - sigma * mu
        h, rpl, rpu = rhs(y, sl, su, zl, zu, htn, rcl, rcu)
        dy, dsl, dsu, dzl, dzu, a = newton(y, sl, su, zl, zu, rcl, rcu, rpl, rpu,
                                           _forward(q, fac, _back(q, fac, h), h, y0,
                                                    window))
        a = jnp.minimum(1.0, STEP * a)

        def keep(old, new):  # a QP done stays put
            return jnp.where(done, old, new)

        y = keep(y, y + a * dy)
        sl = keep(sl, jnp.where(fl, sl + a * dsl, 1.0))
        su = keep(su, jnp.where(fu, su + a * dsu, 1.0))
        zl, zu = keep(zl, zl + a * dzl), keep(zu, zu + a * dzu)
        left = keep(left, left * (1.0 - a))
        # the terminal multiplier's update (the method of multipliers on x_{T-1} = xf)
        end = y[T - 1, :ne] - yf[:ne]
        nu = keep(nu, nu + rho * end)
        conv = (gap(sl, su, zl, zu) <= GAP_TOL * (1.0 + objective(y))) & (left <= INFEAS_TOL) \
            & (jnp.max(jnp.abs(end), axis=0) <= END_TOL * end_scale)
        # an infeasible QP's steps stall: after STALL_ITERS its infeasibility stays near 1
        stalled = (it + 1 >= STALL_ITERS) & (left > STALL_LEFT)
        return y, sl, su, zl, zu, nu, left, it + jnp.where(done, 0, 1), done | conv | stalled

    def going(state):
        return jnp.any(~state[8]) & (jnp.max(state[7]) < MAX_ITERS)

    nu = jnp.zeros((ne, B), lo.dtype)
    init = (y, sl, su, zl, zu, nu, jnp.ones(B, lo.dtype), jnp.zeros(B, jnp.int32), ~live)
    y, sl, su, zl, zu, nu, left, it, done = lax.while_loop(going, step, init)
    viol = jnp.maximum(jnp.max(jnp.where(fl, lo0 - y, 0.0), axis=(0, 1)),
                       jnp.max(jnp.where(fu, y - hi0, 0.0), axis=(0, 1)))
    end = jnp.max(jnp.abs(y[T - 1, :ne] - yf[:ne]), axis=0)
    ok = live & (left <= INFEAS_TOL) & (viol <= CHECK_TOL) & (end <= CHECK_TOL) \
        & (gap(sl, su, zl, zu) <= GAP_TOL * (1.0 + objective(y)))
    return y, objective(y), ok, it, left


class BoxSolver:
    """The host side: the batch of assignments -> objective, feasible, x, u as
    :func:`jaxlns.solve_fixed_batch` returns them (numpy). ``batch``: the compiled batch
    size (shorter batches are padded, longer ones split)."""

    def __init__(self, problem: Problem, batch: int = 32):
        boxes = world_boxes(problem)
        if boxes is None:
            raise ValueError("BoxSolver needs regions that are boxes on the world's axes")
        self.problem, self.boxes, self.batch = problem, boxes, int(batch)
        self.q = BoxQP(*(jnp.asarray(a) for a in box_qp(problem)))

    def solve(self, regions: np.ndarray):
        """The fixed-assignment QPs of ``regions`` (n, n_assign)."""
        regions = np.atleast_2d(np.asarray(regions, int))
        p = self.problem
        y0, yf = np.zeros((2, len(regions), p.nx + p.nu))
        y0[:, : p.nx], yf[:, : p.nx] = p.x0, p.xf
        return self._run(regions, y0, yf, window=False)

    def solve_windows(self, regions: np.ndarray, y0: np.ndarray, yf: np.ndarray):
        """Windows of a longer trajectory, each with its ends held: the QPs over ``W``
        waypoints whose first and last ``y = (x, u)`` are ``y0``, ``yf`` (n, ny) and whose
        segments (or waypoints) lie in ``regions`` (n, W-1 or W). Their objectives are the
        windows' energies, ends included: where two windows do not overlap, their changes
        to a trajectory add up."""
        return self._run(np.atleast_2d(np.asarray(regions, int)), np.atleast_2d(y0),
                         np.atleast_2d(yf), window=True)

    def _run(self, regions: np.ndarray, y0: np.ndarray, yf: np.ndarray, window: bool):
        n = len(regions)
        nx = self.problem.nx
        objs, feas, xs, us, its = [], [], [], [], []
        for i in range(0, n, self.batch):
            part, a, b = regions[i : i + self.batch], y0[i : i + self.batch], \
                yf[i : i + self.batch]
            k = len(part)
            if k < self.batch:  # one shape, one compilation
                pad = self.batch - k
                part, a, b = (np.concatenate([v, np.repeat(v[-1:], pad, axis=0)])
                              for v in (part, a, b))
            lo, hi, ok = assignment_bounds(self.problem, self.boxes, part, (a, b), window)
            y, obj, conv, it, _ = jax.device_get(solve_batch(
                self.q, jnp.asarray(np.moveaxis(lo, 0, -1)),
                jnp.asarray(np.moveaxis(hi, 0, -1)), jnp.asarray(ok),
                jnp.asarray(a.T), jnp.asarray(b.T), window=window))
            y = np.moveaxis(y, -1, 0)  # (B, T, ny)
            objs.append(obj[:k])
            feas.append((conv & ok)[:k])
            xs.append(y[:k, :, :nx])
            us.append(y[:k, :, nx:])
            its.append(it[:k])
        return _Result(np.concatenate(objs), np.concatenate(feas), np.concatenate(xs),
                       np.concatenate(us), np.concatenate(its))


_LOCK = threading.Lock()
_READY: dict[tuple, threading.Event] = {}


def ready(solver: BoxSolver, time_limit: float | None = None,
          window: int | None = None) -> threading.Event:
    """The event set once :func:`solve_batch` is compiled for ``solver``'s shape (compiled
    in a thread on first request, once per shape and process; JAX's persistent cache, which
    the CLI turns on, keeps it across processes); with ``window``, for its windows of that
    many waypoints (:meth:`BoxSolver.solve_windows`). ``time_limit``: the search's, for the
    CLI's short-run rule (:func:`jaxlns.qp.compile_cache.worth_compiling`: a run too short
    to gain from compiling keeps to Clarabel, and the event is never set); None always
    compiles."""
    p = solver.problem
    key = ("box-ipm", p.T, p.nx, p.nu, solver.batch) if window is None else \
        ("box-ipm-window", int(window), p.nx, p.nu, solver.batch)
    with _LOCK:
        if key in _READY:
            return _READY[key]
        if time_limit is not None and not compile_cache.worth_compiling(key, time_limit):
            return threading.Event()
        done = _READY[key] = threading.Event()

    def compile_() -> None:
        try:
            if window is None:
                solver.solve(np.zeros((1, p.n_assign), int))
            else:
                n = window - 1 if p.safety == "segment" else window
                ends = np.zeros((1, p.nx + p.nu))
                solver.solve_windows(np.zeros((1, n), int), ends, ends)
        except Exception:  # never set: the search keeps to Clarabel
            with _LOCK:
                _READY.pop(key, None)
            return
        compile_cache.mark_cached(key)
        done.set()

    # not a daemon: a daemon thread inside XLA at interpreter exit aborts the process
    threading.Thread(target=compile_, daemon=False).start()
    return done


class _Result(NamedTuple):
    objective: np.ndarray
    feasible: np.ndarray
    x: np.ndarray
    u: np.ndarray
    iterations: np.ndarray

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
per iteration, ``O(T)`` work however many constraints are active. The active-set solver of
:mod:`jaxlns.qp.batched` keeps a few dozen active constraints; a route through hundreds of
boxes holds more, and this method answers there (:mod:`jaxlns.lns.candidates` uses it for
long routes on box maps).

The terminal state is held by a penalty ``rho/2 |x_{T-1} - xf|^2`` (:data:`RHO`; its error,
the terminal multiplier over ``rho``, is far below the plan check's 1e-5); ``x_0`` is fixed in
the LQ pass itself. An answer is feasible when the iteration converged (the gap ``m mu``
within :data:`GAP_TOL` of the objective, the infeasibility left below :data:`INFEAS_TOL`) and
its trajectory meets every bound and the boundary states within the plan check's tolerance;
anything else is reported not feasible (an infeasible QP never converges). Callers that keep
a plan re-solve it with Clarabel (batched-lns's certification does).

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
from jaxlns.qp.boxes import CHECK_TOL, assignment_bounds, world_boxes

jax.config.update("jax_enable_x64", True)  # float64, as jaxlns.qp.batched

#: the terminal penalty weight (relative to the control weight's scale)
RHO = 1e8
#: converged when ``m mu <= GAP_TOL (1 + objective)``
GAP_TOL = 1e-9
#: and the infeasibility left (the product of ``1 - alpha`` over the steps) below this
INFEAS_TOL = 1e-10
#: iterations at most
MAX_ITERS = 40
#: a QP whose infeasibility left is above STALL_LEFT after STALL_ITERS stops (infeasible)
STALL_ITERS = 8
STALL_LEFT = 1e-2
#: fraction of the step to the boundary taken
STEP = 0.99
FLOOR=0.25
CENTRED=True
MU_SCALE=1e4


class BoxQP(NamedTuple):
    """One problem's dynamics in the coordinates of :class:`jaxlns.qp.batched.lq.Gains`
    (``z_t = x_t - N u_t``, ``z_{t+1} = M z_t + Bd u_t``): M (nx, nx), N, Bd (nx, nu),
    R2 = 2R (nu, nu), x0, xf (nx,)."""

    M: jnp.ndarray
    N: jnp.ndarray
    Bd: jnp.ndarray
    R2: jnp.ndarray
    x0: jnp.ndarray
    xf: jnp.ndarray


def box_qp(problem: Problem) -> BoxQP:
    M, N = discrete_step(problem)
    nx = M.shape[0]
    return BoxQP(M=M, N=N, Bd=(M + np.eye(nx)) @ N, R2=2.0 * np.asarray(problem.R, float),
                 x0=np.asarray(problem.x0, float), xf=np.asarray(problem.xf, float))


# -- one QP on the device (vmapped over the batch) ----------------------------------------------
def _factor(q: BoxQP, W: jnp.ndarray):
    """Riccati factorization of the LQ problem with diagonal weights ``W`` (T, ny) on
    ``y_t``: feedback gains K (T-1, nu, nx), inverse control Hessians Qi (T-1, nu, nu) of
    steps 1..T-1, the stage-0 inverse G0 (nu, nu) and the cost-to-go P_1 (nx, nx)."""
    nx = q.M.shape[0]

    def back(P, w):
        wx, wu = w[:nx], w[nx:]
        BP = q.Bd.T @ P
        Quz = q.N.T * wx[None, :] + BP @ q.M
        Quu = (q.N.T * wx[None, :]) @ q.N + jnp.diag(wu) + q.R2 + BP @ q.Bd
        Qi = jnp.linalg.inv(0.5 * (Quu + Quu.T))
        K = -Qi @ Quz
        P = jnp.diag(wx) + q.M.T @ P @ q.M + Quz.T @ K
        return 0.5 * (P + P.T), (K, Qi)

    P1, (K, Qi) = lax.scan(back, jnp.zeros((nx, nx), W.dtype), W[1:], reverse=True)
    G0 = jnp.linalg.inv(q.R2 + jnp.diag(W[0, nx:]) + q.N.T @ P1 @ q.N)
    return K, Qi, G0, P1


def _lq_solve(q: BoxQP, fac, h: jnp.ndarray) -> jnp.ndarray:
    """The LQ problem ``min sum u'Ru + 1/2 y' diag(W) y + h'y`` (dynamics, ``x_0 = x0``) for
    linear terms ``h`` (T, ny), on the factorization ``fac`` of ``W``: y (T, ny)."""
    K, Qi, G0, P1 = fac
    nx = q.M.shape[0]
    hx = h[:, :nx]
    hu = hx @ q.N + h[:, nx:]  # h'y = hx'(z + N u) + hu'u

    def back(p, inp):
        hx_t, hu_t, K_t, Qi_t = inp
        qu = hu_t + q.Bd.T @ p
        return hx_t + q.M.T @ p + K_t.T @ qu, -(Qi_t @ qu)

    p1, ks = lax.scan(back, jnp.zeros(nx, h.dtype), (hx[1:], hu[1:], K, Qi), reverse=True)
    u0 = -(G0 @ (q.N.T @ (P1 @ (q.M @ q.x0)) + h[0, nx:] + q.N.T @ p1))
    z0 = q.x0 - q.N @ u0

    def fwd(carry, inp):
        z, u = carry
        K_t, k_t = inp
        z = q.M @ z + q.Bd @ u
        u = K_t @ z + k_t
        return (z, u), (z, u)

    _, (zs, us) = lax.scan(fwd, (z0, u0), (K, ks))
    z = jnp.concatenate([z0[None], zs])
    u = jnp.concatenate([u0[None], us])
    return jnp.concatenate([z + u @ q.N.T, u], axis=1)


def _max_step(v: jnp.ndarray, dv: jnp.ndarray, live: jnp.ndarray) -> jnp.ndarray:
    """The largest ``a <= 1`` keeping ``v + a dv >= 0`` where ``live``."""
    ratio = jnp.where(live & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def solve_one(q: BoxQP, lo: jnp.ndarray, hi: jnp.ndarray, live: jnp.ndarray):
    """One QP by Mehrotra's predictor-corrector: ``(y (T, ny), objective, converged)``."""
    T, ny = lo.shape
    nx = q.M.shape[0]
    fl, fu = jnp.isfinite(lo), jnp.isfinite(hi)
    m = jnp.maximum(fl.sum() + fu.sum(), 1)
    lo0, hi0 = jnp.where(fl, lo, 0.0), jnp.where(fu, hi, 0.0)
    # the terminal penalty, scaled to the control weight
    rho = RHO * jnp.max(jnp.abs(q.R2))
    Wt = jnp.zeros((T, ny), lo.dtype).at[T - 1, :nx].set(rho)
    ht = jnp.zeros((T, ny), lo.dtype).at[T - 1, :nx].set(-rho * q.xf)

    def objective(y):
        u = y[:, nx:]
        return 0.5 * jnp.sum((u @ q.R2) * u)

    # start: the unconstrained minimum-energy trajectory, slacks pushed into the interior
    y = _lq_solve(q, _factor(q, Wt), ht)
    width = jnp.where(fl & fu, hi0 - lo0, jnp.inf)
    floor = jnp.clip(FLOOR * width, 1e-6, 1.0)
    if CENTRED:
        sl = jnp.where(fl, jnp.where(fu, 0.5 * width, jnp.maximum(y - lo0, 1.0)), 1.0)
        su = jnp.where(fu, jnp.where(fl, 0.5 * width, jnp.maximum(hi0 - y, 1.0)), 1.0)
    else:
        sl = jnp.where(fl, jnp.maximum(y - lo0, floor), 1.0)
        su = jnp.where(fu, jnp.maximum(hi0 - y, floor), 1.0)
    mu0 = MU_SCALE * jnp.maximum(objective(y), 1e-6) / m
    zl = jnp.where(fl, mu0 / sl, 0.0)
    zu = jnp.where(fu, mu0 / su, 0.0)

    def newton(y, sl, su, zl, zu, fac, rcl, rcu):
        rpl = jnp.where(fl, y - lo0 - sl, 0.0)
        rpu = jnp.where(fu, hi0 - y - su, 0.0)
        h = ht - zl + (rcl + zl * rpl) / sl - (zl / sl) * y \
            + zu - (rcu + zu * rpu) / su - (zu / su) * y
        dy = _lq_solve(q, fac, h) - y
        dsl = jnp.where(fl, dy + rpl, 0.0)
        dsu = jnp.where(fu, -dy + rpu, 0.0)
        dzl = jnp.where(fl, -(rcl + zl * dsl) / sl, 0.0)
        dzu = jnp.where(fu, -(rcu + zu * dsu) / su, 0.0)
        a = jnp.minimum(jnp.minimum(_max_step(sl, dsl, fl), _max_step(su, dsu, fu)),
                        jnp.minimum(_max_step(zl, dzl, fl), _max_step(zu, dzu, fu)))
        return dy, dsl, dsu, dzl, dzu, a

    def step(state):
        y, sl, su, zl, zu, left, it, _ = state
        mu = (jnp.sum(sl * zl * fl) + jnp.sum(su * zu * fu)) / m
        W = Wt + jnp.where(fl, zl / sl, 0.0) + jnp.where(fu, zu / su, 0.0)
        fac = _factor(q, W)
        # predictor (affine scaling)
        dy, dsl, dsu, dzl, dzu, a = newton(y, sl, su, zl, zu, fac, sl * zl, su * zu)
        mu_aff = (jnp.sum((sl + a * dsl) * (zl + a * dzl) * fl)
                  + jnp.sum((su + a * dsu) * (zu + a * dzu) * fu)) / m
        sigma = jnp.clip(mu_aff / mu, 0.0, 1.0) ** 3
        # corrector
        rcl = sl * zl + dsl * dzl - sigma * mu
        rcu = su * zu + dsu * dzu - sigma * mu
        dy, dsl, dsu, dzl, dzu, a = newton(y, sl, su, zl, zu, fac, rcl, rcu)
        a = jnp.minimum(1.0, STEP * a)
        y, sl, su = y + a * dy, jnp.where(fl, sl + a * dsl, 1.0), jnp.where(fu, su + a * dsu, 1.0)
        zl, zu = zl + a * dzl, zu + a * dzu
        left = left * (1.0 - a)
        mu = (jnp.sum(sl * zl * fl) + jnp.sum(su * zu * fu)) / m
        done = (m * mu <= GAP_TOL * (1.0 + objective(y))) & (left <= INFEAS_TOL)
        # an infeasible QP's steps stall: after STALL_ITERS its infeasibility stays near 1
        stalled = (it + 1 >= STALL_ITERS) & (left > STALL_LEFT)
        return y, sl, su, zl, zu, left, it + 1, done | stalled

    def going(state):
        return (state[6] < MAX_ITERS) & ~state[7]

    init = (y, sl, su, zl, zu, jnp.ones((), lo.dtype), jnp.zeros((), jnp.int32), ~live)
    y, sl, su, zl, zu, left, it, done = lax.while_loop(going, step, init)
    viol = jnp.maximum(jnp.max(jnp.where(fl, lo0 - y, 0.0)), jnp.max(jnp.where(fu, y - hi0, 0.0)))
    end = jnp.max(jnp.abs(y[T - 1, :nx] - q.xf))
    ok = live & done & (left <= INFEAS_TOL) & (viol <= CHECK_TOL) & (end <= CHECK_TOL)
    return y, objective(y), ok, it, left


@functools.partial(jax.jit)
def solve_batch(q: BoxQP, lo: jnp.ndarray, hi: jnp.ndarray, live: jnp.ndarray):
    """:func:`solve_one` over a batch: lo, hi (B, T, ny) -> y (B, T, ny), objective (B,),
    converged and within the bounds (B,), iterations (B,)."""
    return jax.vmap(solve_one, in_axes=(None, 0, 0, 0))(q, lo, hi, live)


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
        regions = np.atleast_2d(np.asarray(regions, int))
        n = len(regions)
        nx = self.problem.nx
        objs, feas, xs, us, its = [], [], [], [], []
        for i in range(0, n, self.batch):
            part = regions[i : i + self.batch]
            k = len(part)
            if k < self.batch:  # one shape, one compilation
                part = np.concatenate([part, np.repeat(part[-1:], self.batch - k, axis=0)])
            lo, hi, ok = assignment_bounds(self.problem, self.boxes, part)
            y, obj, conv, it, left = jax.device_get(solve_batch(
                self.q, jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(ok)))
            self.left = left[:k]
            objs.append(obj[:k])
            feas.append((conv & ok)[:k])
            xs.append(y[:k, :, :nx])
            us.append(y[:k, :, nx:])
            its.append(it[:k])
        return _Result(np.concatenate(objs), np.concatenate(feas), np.concatenate(xs),
                       np.concatenate(us), np.concatenate(its))


_LOCK = threading.Lock()
_READY: dict[tuple, threading.Event] = {}


def ready(solver: BoxSolver, time_limit: float | None = None) -> threading.Event:
    """The event set once :func:`solve_batch` is compiled for ``solver``'s shape (compiled
    in a thread on first request, once per shape and process; JAX's persistent cache, which
    the CLI turns on, keeps it across processes). ``time_limit``: the search's, for the CLI's
    short-run rule (:func:`jaxlns.qp.compile_cache.worth_compiling`: a run too short to gain
    from compiling keeps to Clarabel, and the event is never set); None always compiles."""
    from jaxlns.qp import compile_cache

    p = solver.problem
    key = ("box-ipm", p.T, p.nx, p.nu, solver.batch)
    with _LOCK:
        if key in _READY:
            return _READY[key]
        if time_limit is not None and not compile_cache.worth_compiling(key, time_limit):
            return threading.Event()
        done = _READY[key] = threading.Event()

    def compile_() -> None:
        try:
            solver.solve(np.zeros((1, p.n_assign), int))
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

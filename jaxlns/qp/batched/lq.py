"""The LQ problem behind every fixed-assignment QP: dynamics and boundary states, no
inequality. :func:`riccati` factors it on the host (:class:`Gains`), :func:`np_lq_pass` is its
numpy solve for the host precomputation, :func:`lq_pass` the same on the device, and
:func:`base_pass` the device solve for the base gains of :func:`prepare` (no state weight, so
an LTI recursion run blocked by :func:`_filter` in ~2√T sequential steps)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxlns.qp.arrays import ProblemArrays
from jaxlns.qp.batched.ops import mat_vec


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


def riccati(pa: ProblemArrays, W: np.ndarray) -> Gains:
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
    xv, uv = np_lq_pass(g._replace(c0=0 * c0, x0=0 * pa.x0), hy, terminal=False)
    # a pseudo-inverse: with (A, B) not controllable (a constant or decaying state no control
    # reaches) the terminal response is singular, and no multiplier acts in those directions;
    # there x_{T-1} = xf either holds by itself or fails the final check (infeasible)
    return g._replace(Vx=xv, Vu=uv, XVinv=np.linalg.pinv(xv[-1], rcond=1e-13))


# a second copy of the pass (STYLE: one way) for the host: 4 ms in numpy for the Green's
# function against 0.95 s to compile the jitted pass once per shape (bench/qp_layout.py)
def np_lq_pass(g: Gains, hy: np.ndarray, terminal: bool = True):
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

    def back(p, inp):  # scan tuples are unpacked by name at once: no reads by index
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


# -- exact linear pass of the base LQ problem (no state weight: K = 0, an LTI recursion) --------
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
        r = a_l + mat_vec(A, r)
        return r, r

    _, rho = lax.scan(local, jnp.zeros((nb, n, B), a.dtype), a, reverse=reverse)
    AL = P[L]

    def across(c, e):
        return e + mat_vec(AL, c), c

    _, cin = lax.scan(across, jnp.zeros((n, B), a.dtype), rho[0] if reverse else rho[-1],
                      reverse=reverse)  # carry into each block
    Pl = P[L - np.arange(L)] if reverse else P[1 + np.arange(L)]  # (L, n, n)
    r = rho + sum(Pl[:, None, :, j, None] * cin[None, :, j, None, :] for j in range(n))
    return jnp.swapaxes(r, 0, 1).reshape(nb * L, n, B)[:T]


# batch last, not jax.vmap of a one-problem pass (STYLE's qpax habit): 0.68 against 1.57 ms at
# B = 256, T = 50 (bench/qp_layout.py, 2 CPU cores); every array of the solver follows it
def base_pass(g: Gains, f: jnp.ndarray, n=None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """:func:`lq_pass` for the base gains of :func:`prepare` (weights 0, so ``K = 0``,
    ``Qi = G0 = (2R)^-1``, ``c0 = 0``): ``f`` (T, ny, B) -> x (T, nx, B), u (T, nu, B).
    The costate and the state are LTI recursions, each one blocked :func:`_filter`.

    ``n`` (a traced int, ``<= T``): the problem's own horizon, its gains padded to ``T``
    (``BatchOptions.buckets``) and no force on the steps past it. Then the costate vanishes
    from step ``n - 1`` on, so steps ``< n`` are exactly the ``n``-step pass with the
    terminal state at step ``n - 1``; the steps past it are returned as ``(xf, 0)``."""
    nx = g.M.shape[0]
    T, _, B = f.shape
    Q = g.Qi[-1]
    fx, fu = f[:, :nx], f[:, nx:]
    # costate after stage t: p_t = f_x,t+1 + M' p_{t+1}
    p = _filter(g.M.T, jnp.concatenate([fx[1:], jnp.zeros((1, nx, B), f.dtype)]), True)
    # u_t = -Q (N' f_x,t + f_u,t + Bd' p_t) for t >= 1; u_0 = -Q (f_u,0 + N' p_0) (x_0 fixed)
    qu = fu + jnp.concatenate([mat_vec(g.N.T, p[:1]),
                               mat_vec(g.N.T, fx[1:]) + mat_vec(g.Bd.T, p[1:])])
    u = -mat_vec(Q, qu)
    z0 = g.x0[:, None] - mat_vec(g.N, u[0])
    z = _filter(g.M, jnp.concatenate([z0[None], mat_vec(g.Bd, u[:-1])]), False)
    x = z + mat_vec(g.N, u)
    if n is None:
        last = x[-1]
    else:  # row n - 1 as a masked sum (exact: one term): a dynamic slice stops XLA fusing
        # the pass into its consumers (0.83 against 0.90 of the unmasked rate at T = 224)
        last = jnp.sum(jnp.where((jnp.arange(T) == n - 1)[:, None, None], x, 0.0), axis=0)
    nu_ = mat_vec(g.XVinv, g.xf[:, None] - last)
    x = x + sum(g.Vx[:, :, j, None] * nu_[None, j, None, :] for j in range(nx))
    u = u + sum(g.Vu[:, :, j, None] * nu_[None, j, None, :] for j in range(nx))
    if n is not None:
        live = (jnp.arange(T) < n)[:, None, None]
        x = jnp.where(live, x, g.xf[:, None].astype(x.dtype))
        u = jnp.where(live, u, 0.0)
    return x, u

"""The linear algebra of the model that the QPs, the MIQP and the bound all build from.

The trapezoid dynamics and the two boundary states as sparse equality rows
(:func:`dynamics_rows`), the speed and control bounds as inequality rows (:func:`bound_rows`),
on the variables ``v = [vec(x), vec(u)]`` (row-major), and the controllability Gramian of the
boundary-state problem with its closed-form minimum energy (:func:`energy_gramian`,
:func:`energy_bound`), the bound that needs no region.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from jaxlns.problem import Problem, discrete_step

if TYPE_CHECKING:
    import scipy.sparse as sp


def dynamics_rows(problem: Problem) -> tuple[sp.spmatrix, np.ndarray]:
    """Equality rows ``G v = g``: trapezoid dynamics then the two boundary states."""
    import scipy.sparse as sp  # 0.25 s, which `import jaxlns` (the MIQP's scaling) need not pay

    T, nx, nu = problem.T, problem.nx, problem.nu
    h = 0.5 * problem.dt
    eye = np.eye(nx)
    # (I - hA) x_{t+1} - (I + hA) x_t - hB (u_t + u_{t+1}) = 0
    shift_next = sp.eye(T - 1, T, k=1)
    shift_cur = sp.eye(T - 1, T, k=0)
    Gx = sp.kron(shift_next, eye - h * problem.A) - sp.kron(shift_cur, eye + h * problem.A)
    Gu = -sp.kron(shift_next + shift_cur, h * problem.B)
    sel0 = sp.csr_matrix(([1.0], ([0], [0])), shape=(1, T))
    selT = sp.csr_matrix(([1.0], ([0], [T - 1])), shape=(1, T))
    Bx = sp.vstack([sp.kron(sel0, eye), sp.kron(selT, eye)])
    G = sp.vstack([sp.hstack([Gx, Gu]), sp.hstack([Bx, sp.csr_matrix((2 * nx, T * nu))])])
    g = np.concatenate([np.zeros((T - 1) * nx), problem.x0, problem.xf])
    return G, g


def bound_rows(problem: Problem) -> tuple[sp.spmatrix, np.ndarray]:
    """Inequality rows ``S v <= l`` of the bounds: ``|x_k| <= v_max`` on every non-position
    state, ``|u| <= u_max`` (none when a bound is absent)."""
    import scipy.sparse as sp  # as in dynamics_rows

    T, nx, nu = problem.T, problem.nx, problem.nu
    n = T * (nx + nu)
    idx, lim = [], []
    d = problem.dim
    if problem.v_max is not None and nx > d:  # v_max bounds every non-position state
        i = (np.arange(T)[:, None] * nx + np.arange(d, nx)[None, :]).ravel()
        idx.append(i)
        lim.append(np.full(i.size, problem.v_max))
    if problem.u_max is not None:
        i = T * nx + np.arange(T * nu)
        idx.append(i)
        lim.append(np.full(i.size, problem.u_max))
    if not idx:
        return sp.csr_matrix((0, n)), np.zeros(0)
    i = np.concatenate(idx)
    L = np.concatenate(lim)
    S = sp.csr_matrix((np.ones(i.size), (np.arange(i.size), i)), shape=(i.size, n))
    return sp.vstack([S, -S]), np.concatenate([L, L])


_GRAMIANS: dict = {}


def _gramian(problem: Problem, M: np.ndarray, N: np.ndarray) -> np.ndarray:
    """``W = sum_k G_k R^-1 G_k'`` of :func:`energy_gramian`: the same for every pair of
    boundary states, so kept per dynamics, cost and horizon (0.5 ms a plan at T = 50)."""
    T = problem.T
    key = (M.tobytes(), N.tobytes(), np.asarray(problem.R, float).tobytes(), M.shape, N.shape,
           T)
    W = _GRAMIANS.get(key)
    if W is None:
        P = np.empty((T - 1, problem.nx, problem.nu))  # P[j] = M^j N
        P[0] = N
        for j in range(1, T - 1):
            P[j] = M @ P[j - 1]
        rev = P[::-1]
        G = np.zeros((T, problem.nx, problem.nu))
        G[: T - 1] += rev
        G[1:] += rev
        W = np.einsum("kia,ab,kjb->ij", G, np.linalg.inv(problem.R), G)
        W.setflags(write=False)
        if len(_GRAMIANS) > 16:
            _GRAMIANS.clear()
        _GRAMIANS[key] = W
    return W


def energy_gramian(problem: Problem) -> tuple[np.ndarray, np.ndarray] | None:
    """``(W, d)`` of the minimum-energy problem of :func:`energy_bound`: the controllability
    Gramian ``W = sum_k G_k R^-1 G_k'`` and the state error ``d = xf - M^{T-1} x0``; None when
    they overflow."""
    T = problem.T
    try:
        with np.errstate(all="ignore"):
            M, N = discrete_step(problem)
            W = _gramian(problem, M, N)
            xT = problem.x0.copy()
            for _ in range(T - 1):
                xT = M @ xT
            d = problem.xf - xT
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(d))):
        return None
    return W, d


def energy_bound(problem: Problem, sound: bool = False) -> float | None:
    """``min sum_t u_t' R u_t`` subject to the trapezoid dynamics and the two boundary states
    only (no regions, no bounds): a lower bound of the MIQP optimum, in closed form.

    ``x_{T-1} = M^{T-1} x0 + sum_k G_k u_k`` with ``G_k = M^{T-2-k} N + M^{T-1-k} N`` (the terms
    that exist), so the bound is ``d' W^+ d`` with ``d = xf - M^{T-1} x0`` and the Gramian
    ``W = sum_k G_k R^-1 G_k'`` (:func:`energy_gramian`). None when it is not a finite positive
    number (overflowing powers of ``M``, or ``d = 0``).

    ``sound``: as a bound that a proof may use: only where the Gramian is well conditioned
    (``cond < 1e8``, so its solve is accurate to far better than the ``1e-7`` taken off),
    else None."""
    wd = energy_gramian(problem)
    if wd is None:
        return None
    W, d = wd
    if sound:
        if not np.any(d) or np.linalg.cond(W) >= 1e8:
            return None
        J = float(d @ np.linalg.solve(W, d))
        return J * (1 - 1e-7) if np.isfinite(J) and J > 0 else None
    try:
        y = np.linalg.lstsq(W, d, rcond=1e-12)[0]
    except (np.linalg.LinAlgError, ValueError):
        return None
    J = float(d @ y)
    return J if np.isfinite(J) and J > 0 else None

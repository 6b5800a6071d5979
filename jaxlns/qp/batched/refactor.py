"""The refactorization of the active set (:func:`refactorize`): the inverse Schur complement
recomputed from scratch by the sweep operator (:func:`_sweep_inverse`) and the tight
multipliers moved back onto the tight set, for the long-running sequences of the last
compaction stage."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from jaxlns.qp.batched.active_set import DualState, dual_trajectory
from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.ops import lincomb

#: the refactorization touches only sequences that have taken this many steps (fewer rank-one
#: updates have not accumulated rounding worth the cost, or the perturbation)
REFACTOR_STEPS = 24


def _sweep_inverse(M: jnp.ndarray, J: jnp.ndarray) -> jnp.ndarray:
    """The inverse of the symmetric positive (semi)definite submatrices ``M[J, J]`` of ``M``
    (k, k, B), batch last, for index masks ``J`` (k, B) (0 elsewhere), by the sweep operator:
    one fused rank-one step per index, each sweeping the index of ``J`` with the largest
    remaining diagonal (symmetric pivoting, as in pivoted Cholesky: the nearly dependent
    active sets this is for need it), as many steps as the largest ``J`` holds. Pure XLA on
    purpose: the batched LAPACK inverse behind ``jnp.linalg.inv`` takes 1 ms for 16 matrices of
    48 x 48 on an idle machine but 120-170 ms while other processes load the CPU; this takes
    3-7 ms either way (docs/batched-qp.md)."""
    k, nb = M.shape[0], M.shape[-1]
    ar = jnp.arange(k)
    cols = jnp.arange(nb)
    M = jnp.where(J[:, None] & J[None, :], M, 0.0)

    def step(_, c):  # the carry: a pair unpacked by name at once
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


def refactorize(data: SolverData, st: SolverStatic, s: DualState) -> DualState:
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

    terms = list(zip(s.idx, s.coef))  # S_ab = sum_jl c_aj c_bl Gpos[i_aj, i_bl]
    S = lincomb((ca[:, None], lincomb((cb[None], g(ia, ib)) for ib, cb in terms))
                for ia, ca in terms)
    H = _sweep_inverse(S, J)  # hand-written, not jnp.linalg.inv: see its docstring (CPU load)
    x, u = dual_trajectory(data, st, s)
    yf = jnp.concatenate([x, u], axis=1).reshape(-1, nb)
    cols = jnp.arange(nb)[None, :]
    gJ = jnp.where(J, lincomb((c, yf[i, cols]) for i, c in zip(s.idx, s.coef)) - s.d, 0.0)
    lam = jnp.where(J, jnp.maximum(s.lam + jnp.sum(H * gJ[None], axis=1), 0.0), s.lam)
    on = (~s.done & ~s.full & (s.steps >= REFACTOR_STEPS))[None]  # live, long-running
    return s._replace(H=jnp.where(on[None], H, s.H), lam=jnp.where(on, lam, s.lam))

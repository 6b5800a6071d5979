"""Screens that mark assignments infeasible before any iteration:
:func:`screen_infeasible` (end points outside their regions, consecutive regions that do not
overlap) and the reach screen (:func:`reach_screen`, with its bounds from
:func:`reach_bounds`): switch times that leave no time to reach a region."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxlns.qp.arrays import ProblemArrays
from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.ops import lincomb
from jaxlns.qp.batched.regions import RegionFacets


def reach_bounds(pa: ProblemArrays, T: int):
    """For the reach screen: a bound on the position step ``|p_{t+1} - p_t|`` per axis, the
    regions' bounding boxes, each widened by a margin that covers rounding, and the slack of
    the test ``L_t <= H_t`` (rounding in ``t * step``).

    The trapezoid rule gives ``p_{t+1} - p_t = dt/2 (pdot_t + pdot_{t+1})``. Where the rows of
    ``pdot = A x + B u`` for the position read only non-position states, which ``v_max`` bounds
    (the boundary states may exceed it), ``|pdot_k| <= sum_j |A_kj| vm``, so each step moves
    at most ``dt`` times that. Otherwise the bound is ``inf`` and the screen is off. Each of
    the ``d`` position axes gets its own bound."""
    A, B = np.asarray(pa.A, float), np.asarray(pa.B, float)
    nx = A.shape[0]
    d = pa.verts.shape[-1]
    scale = 1.0 + max(np.abs(pa.verts).max(), np.abs(pa.x0[:d]).max(), np.abs(pa.xf[:d]).max())
    eps = 1e-7 * scale
    box_lo, box_hi = pa.verts.min(axis=1) - eps, pa.verts.max(axis=1) + eps
    step = np.full(d, np.inf)
    if np.isfinite(pa.v_max) and nx > d:
        vm = max(float(pa.v_max), np.abs(pa.x0[d:]).max(), np.abs(pa.xf[d:]).max())
        pure = ~np.any(A[:d, :d], axis=1) & ~np.any(B[:d], axis=1)
        rate = np.abs(A[:d, d:]).sum(axis=1) * vm
        step = np.where(pure, float(pa.dt) * rate * (1 + 1e-9) + eps, np.inf)
    span = 1.0 + np.abs(box_lo).max() + np.abs(box_hi).max() + T * np.where(
        np.isfinite(step), step, 0.0).max()
    return step, box_lo, box_hi, np.array(1e-9 * span)


def screen_infeasible(data: SolverData, st: SolverStatic, reg: RegionFacets,
                      s: jnp.ndarray) -> jnp.ndarray:
    """(B,) True where the assignment is certainly infeasible: a fixed end point outside its
    region, or (segment mode) consecutive regions that do not overlap."""
    pa = data.pa
    tol = 1e-7 * (1.0 + jnp.max(jnp.abs(pa.x0)) + jnp.max(jnp.abs(pa.xf)))
    v0 = jnp.max(lincomb((a[0], pa.x0[k]) for k, a in enumerate(reg.A)) - reg.b[0], axis=0)
    vf = jnp.max(lincomb((a[-1], pa.xf[k]) for k, a in enumerate(reg.A)) - reg.b[-1], axis=0)
    bad = (v0 > tol) | (vf > tol)
    if st.n_pts == 2:
        bad = bad | jnp.any(~data.overlap[s[:-1], s[1:]], axis=0)
    return bad


def reach_screen(data: SolverData, st: SolverStatic, s: jnp.ndarray) -> jnp.ndarray:
    """(B,) True where no position path can follow the assignment ``s`` (n_assign, B) at all:
    ``p_t`` must lie in the bounding box ``[a_t, b_t]`` of its regions (``x0`` and ``xf`` at
    the ends) and move at most ``step`` per axis and waypoint. Per axis that relaxation is
    exact by interval propagation, ``L_t = max(L_{t-1} - step, a_t)``, ``H_t = min(H_{t-1} +
    step, b_t)``, i.e. ``L_t = cummax_s (a_s + s step) - t step``; the path exists iff
    ``L_t <= H_t`` for every t, on each of the d axes. It catches switch times that leave no
    time to reach a region (most infeasible sequences, which otherwise iterate until they run
    out of slots)."""
    pa = data.pa
    T = st.T
    d = data.box_lo.shape[-1]
    lo, hi = data.box_lo[s], data.box_hi[s]  # (n_assign, B, d)
    if st.n_pts == 2:  # p_t is in the regions of segments t-1 and t
        a = jnp.maximum(jnp.concatenate([lo[:1], lo]), jnp.concatenate([lo, lo[-1:]]))
        b = jnp.minimum(jnp.concatenate([hi[:1], hi]), jnp.concatenate([hi, hi[-1:]]))
    else:
        a, b = lo, hi
    a = a.at[0].set(jnp.maximum(a[0], pa.x0[:d])).at[-1].set(jnp.maximum(a[-1], pa.xf[:d]))
    b = b.at[0].set(jnp.minimum(b[0], pa.x0[:d])).at[-1].set(jnp.minimum(b[-1], pa.xf[:d]))
    if st.opts.buckets:  # padded steps (entries copied from the last): every point from the
        # problem's last on is xf
        end = (jnp.arange(T) >= data.n_steps - 1)[:, None, None]
        a = jnp.where(end, jnp.maximum(a, pa.xf[:d]), a)
        b = jnp.where(end, jnp.minimum(b, pa.xf[:d]), b)
    ts = (jnp.arange(T, dtype=a.dtype)[:, None, None] * data.step)  # (T, 1, d)
    L = lax.cummax(a + ts, axis=0) - ts
    H = lax.cummin(b - ts, axis=0) + ts
    return jnp.any(L > H + data.reach_tol, axis=(0, 2))

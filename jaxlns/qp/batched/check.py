"""The validity rule of SPEC §1 in JAX (:func:`check_batch`), at :data:`CHECK_MARGIN` of its
tolerances so that a "feasible" here is feasible for :func:`jaxlns.plan.check_plan`."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from jaxlns.plan import TOL_BOUND, TOL_BOUNDARY, TOL_DYN, TOL_REGION
from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.ops import mat_apply
from jaxlns.qp.batched.regions import RegionFacets, facet_values

#: internal safety factor on the SPEC §1 tolerances: a "feasible" here is feasible there
CHECK_MARGIN = 0.9


class _Check(NamedTuple):
    valid: jnp.ndarray  # (B,)
    violation: jnp.ndarray  # (B,)
    objective: jnp.ndarray  # (B,)


def equality_errors(data: SolverData, x, u, n=None):
    """Per sequence: the largest trapezoid residual over ``1 + max|x|`` (SPEC §1's scaling),
    the largest boundary-state error, and that scale; x: (T, nx, B), u: (T, nu, B). ``n``: the
    problem's own horizon where the solver pads past it (a traced int; the padded steps,
    held at ``xf``, are no steps of the problem), else None."""
    pa = data.pa
    h = 0.5 * pa.dt
    f = mat_apply(pa.A, x) + mat_apply(pa.B, u)
    res = x[1:] - x[:-1] - h * (f[1:] + f[:-1])
    if n is None:
        last = x[-1]
    else:
        res = jnp.where((jnp.arange(res.shape[0]) < n - 1)[:, None, None], res, 0.0)
        last = lax.dynamic_index_in_dim(x, n - 1, 0, keepdims=False)
    scale = 1.0 + jnp.max(jnp.abs(x), axis=(0, 1))
    dyn = jnp.max(jnp.abs(res), axis=(0, 1)) / scale
    bnd = jnp.maximum(jnp.max(jnp.abs(x[0] - pa.x0[:, None]), axis=0),
                      jnp.max(jnp.abs(last - pa.xf[:, None]), axis=0))
    return dyn, bnd, scale


def check_batch(data: SolverData, st: SolverStatic, reg: RegionFacets, x, u) -> _Check:
    """The validity rule of SPEC §1 in JAX, per sequence; x: (T, nx, B), u: (T, nu, B)."""
    pa = data.pa
    dyn, bnd, _ = equality_errors(data, x, u, data.n_steps if st.opts.buckets else None)
    ub = jnp.max(jnp.abs(u), axis=(0, 1)) - pa.u_max
    d = pa.facets_A.shape[-1]  # v_max bounds the states past the position
    vb = jnp.max(jnp.abs(x[:, d:]), axis=(0, 1)) - pa.v_max if st.nx > d else -jnp.inf + 0 * dyn
    rg = jnp.max(facet_values(st, reg, x), axis=(0, 1, 2))
    c = CHECK_MARGIN
    finite = jnp.all(jnp.isfinite(x), axis=(0, 1)) & jnp.all(jnp.isfinite(u), axis=(0, 1))
    valid = (finite & (dyn <= c * TOL_DYN) & (bnd <= c * TOL_BOUNDARY) & (ub <= c * TOL_BOUND)
             & (vb <= c * TOL_BOUND) & (rg <= c * TOL_REGION))
    viol = jnp.maximum(jnp.maximum(dyn, bnd), jnp.maximum(jnp.maximum(ub, vb), rg))
    viol = jnp.where(finite, jnp.maximum(viol, 0.0), jnp.inf)
    obj = jnp.sum(u * mat_apply(pa.R, u), axis=(0, 1))
    return _Check(valid=valid, violation=viol, objective=obj)

"""The facets of the assigned regions (:func:`_gather_regions`, one gather per call) and the
values ``A_i p - b_i`` at the points of every assignment entry (:func:`_facet_values`)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxlns.qp.arrays import ProblemArrays
from jaxlns.qp.batched.data import _Static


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

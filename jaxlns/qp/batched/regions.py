"""The facets of the assigned regions (:func:`gather_regions`, one gather per call) and the
values ``A_i p - b_i`` at the points of every assignment entry (:func:`facet_values`)."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxlns.qp.arrays import ProblemArrays
from jaxlns.qp.batched.data import SolverStatic
from jaxlns.qp.batched.ops import lincomb


class RegionFacets(NamedTuple):
    """Facets of the assigned region of every entry: ``sum_k A[k] p_k <= b`` over the ``d``
    position axes; each ``A[k]`` and ``b`` (n, m, B)."""

    A: tuple[jnp.ndarray, ...]
    b: jnp.ndarray


def gather_regions(pa: ProblemArrays, s: jnp.ndarray) -> RegionFacets:
    """``s``: (n_assign, B) int (one gather per call, outside the iterations)."""

    def g(a):  # (N, m) -> (n, m, B)
        return jnp.transpose(a[s], (0, 2, 1))

    d = pa.facets_A.shape[-1]
    return RegionFacets(A=tuple(g(pa.facets_A[:, :, k]) for k in range(d)), b=g(pa.facets_b))


def _copies(st: SolverStatic, p: jnp.ndarray) -> jnp.ndarray:
    """Position component ``p`` (T, B) at every (entry, point): (n_assign, P, B)."""
    if st.n_pts == 2:
        return jnp.stack([p[:-1], p[1:]], axis=1)
    return p[:, None]


def facet_values(st: SolverStatic, reg: RegionFacets, x: jnp.ndarray) -> jnp.ndarray:
    """``A_i p - b_i`` at every (entry, point, facet): (n_assign, P, m, B)."""
    ps = [_copies(st, x[:, k]) for k in range(len(reg.A))]
    return lincomb((a[:, None], p[:, :, None]) for a, p in zip(reg.A, ps)) - reg.b[:, None]

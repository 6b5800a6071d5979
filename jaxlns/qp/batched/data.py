"""What the jitted solver knows about one problem: :class:`SolverData` (device arrays) and
:class:`SolverStatic` (sizes and options, a static argument)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from jaxlns.qp.arrays import ProblemArrays
from jaxlns.qp.batched.lq import Gains
from jaxlns.qp.batched.options import BatchOptions


class SolverData(NamedTuple):
    """Everything the jitted solver needs about one problem (device arrays)."""

    pa: ProblemArrays
    base: Gains  # Riccati of the unconstrained equality QP (weights 0)
    Gpos: jnp.ndarray  # (T*ny, T*ny) response of y to a unit force on y (PSD)
    vstar: jnp.ndarray  # (T*ny,) unconstrained optimum, y flattened t-major
    lo: jnp.ndarray  # (ny,) box bounds of y_t
    hi: jnp.ndarray
    overlap: jnp.ndarray  # (N, N) bool, regions i and j intersect
    box_lo: jnp.ndarray  # (N, d) bounding boxes of the regions (padded by a margin)
    box_hi: jnp.ndarray
    step: jnp.ndarray  # (d,) bound on |p_{t+1} - p_t| per axis (0 where no reach screen)
    reach_tol: jnp.ndarray  # () slack of the reach test's L_t <= H_t (rounding in t * step)
    n_steps: jnp.ndarray  # () int: the problem's own T; the steps past it (static.T, padded
    # with ``opts.buckets``) are held at xf with no control and carry no constraint


@dataclasses.dataclass(frozen=True)
class SolverStatic:
    T: int  # the steps the solver runs: the problem's T, or its bucket (``opts.buckets``)
    nx: int
    nu: int
    n_pts: int  # points per assignment entry: 2 (segment) or 1 (waypoint)
    box: tuple  # components of y_t with bounds
    opts: BatchOptions
    reach: bool = False  # the position steps are bounded: screen with the reach test


def n_y(st: SolverStatic) -> int:
    return st.nx + st.nu

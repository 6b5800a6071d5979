"""Host side of the box-region QPs (:mod:`jaxlns.qp.ipm`): whether a problem's regions are
boxes on the world's axes, and the bounds on ``y_t = (x_t, u_t)`` that an assignment of them
gives. numpy only: the search asks these before it imports JAX."""

from __future__ import annotations

import numpy as np

from jaxlns.graph import box_frame
from jaxlns.problem import Problem

#: the plan check's tolerance on bounds and boundary states (SPEC §1), with a margin
CHECK_TOL = 1e-6
#: the compiled batch of the search's evaluator (bench/box_ipm.py)
BATCH = 32


def world_boxes(problem: Problem) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo, hi)`` (N, d) when every region is a box whose faces are the world's axes (the
    frame of :func:`jaxlns.graph.box_frame` is the identity), else None."""
    frame = box_frame(problem.regions)
    if frame is None:
        return None
    axes, lo, hi = frame
    if not np.allclose(axes, np.eye(len(axes)), atol=1e-12, rtol=0):
        return None
    return lo, hi


def assignment_bounds(problem: Problem, boxes, regions: np.ndarray, ends=None,
                      window: bool = False):
    """Bounds ``lo, hi`` (B, T, nx+nu) of the assignments ``regions`` (B, n_assign) on
    ``y_t = (x_t, u_t)``, and ``ok`` (B,): False where a waypoint's boxes do not meet or a
    boundary state lies outside its bounds (the QP is infeasible; its bounds are then
    relaxed so that the solve stays finite, and its answer is discarded). ``boxes``:
    :func:`world_boxes`. ``T`` follows from the assignments' length (a window of the
    problem's trajectory has fewer waypoints); ``ends``: the boundary values ``(y0, yf)``
    (B, ny) of each (default the problem's x0 and xf); ``window``: the controls at both ends
    are fixed too (no bound on them either)."""
    blo, bhi = boxes
    regions = np.asarray(regions, int)
    B = regions.shape[0]
    nx, nu, d = problem.nx, problem.nu, problem.dim
    T = regions.shape[1] + (1 if problem.safety == "segment" else 0)
    lo = np.full((B, T, nx + nu), -np.inf)
    hi = np.full((B, T, nx + nu), np.inf)
    if problem.safety == "segment":
        plo = np.full((B, T, d), -np.inf)
        phi = np.full((B, T, d), np.inf)
        plo[:, :-1] = blo[regions]
        phi[:, :-1] = bhi[regions]
        plo[:, 1:] = np.maximum(plo[:, 1:], blo[regions])
        phi[:, 1:] = np.minimum(phi[:, 1:], bhi[regions])
    else:
        plo, phi = blo[regions], bhi[regions]
    lo[:, :, :d], hi[:, :, :d] = plo, phi
    if problem.v_max is not None and nx > d:
        lo[:, :, d:nx], hi[:, :, d:nx] = -problem.v_max, problem.v_max
    if problem.u_max is not None:
        lo[:, :, nx:], hi[:, :, nx:] = -problem.u_max, problem.u_max
    ok = np.all(lo <= hi, axis=(1, 2))
    if ends is None:
        x0 = np.broadcast_to(np.asarray(problem.x0, float), (B, nx))
        xf = np.broadcast_to(np.asarray(problem.xf, float), (B, nx))
    else:
        x0, xf = ends[0][:, :nx], ends[1][:, :nx]
    fixed = nx + nu if window else nx
    for t, s in ((0, x0), (T - 1, xf)):  # fixed states: checked here, no bound in the solve
        ok &= np.all((lo[:, t, :nx] <= s + CHECK_TOL) & (s - CHECK_TOL <= hi[:, t, :nx]), axis=1)
        lo[:, t, :fixed], hi[:, t, :fixed] = -np.inf, np.inf
    bad = ~ok
    lo[bad], hi[bad] = -np.inf, np.inf
    return lo, hi, ok

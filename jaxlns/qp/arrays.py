"""Host -> device conversion of a :class:`~jaxlns.problem.Problem` (STYLE habit 1).

:func:`to_arrays` is the one place where the numpy problem becomes fixed-shape arrays: region
facets padded to a common count ``m_max`` with always-true rows ``0·p <= 1``, the vertices of
each region (2-D: counter-clockwise; padded by repeating the last vertex, so padded edges have
zero length) to :func:`vertex_rows` rows, the trapezoid step ``x_{t+1} = M x_t + N (u_t +
u_{t+1})`` and the bounds (``inf`` when the problem has none). Everything downstream is pure
and jit-friendly.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxlns.graph import facet_stack, region_vertices
from jaxlns.problem import Problem, discrete_step


class ProblemArrays(NamedTuple):
    """Fixed-shape numpy arrays of one problem (a pytree of leaves; ``T``, sizes are shapes).

    facets_A: (N, m_max, d)   region facets, padded with zero rows (d: the position dimension)
    facets_b: (N, m_max)      right-hand sides, padded with ones (0·p <= 1 always holds)
    verts:    (N, V, d)       region vertices (2-D: counter-clockwise), padded by repetition;
                              V = vertex_rows(m_max, d)
    M, N:     (nx, nx), (nx, nu)  trapezoid step ``x_{t+1} = M x_t + N (u_t + u_{t+1})``
    A, B:     continuous dynamics, for the residual of SPEC §1
    R:        (nu, nu)
    x0, xf:   (nx,)
    u_max, v_max, dt: () scalars; ``inf`` where the problem has no bound
    """

    facets_A: np.ndarray
    facets_b: np.ndarray
    verts: np.ndarray
    M: np.ndarray
    N: np.ndarray
    A: np.ndarray
    B: np.ndarray
    R: np.ndarray
    x0: np.ndarray
    xf: np.ndarray
    u_max: np.ndarray
    v_max: np.ndarray
    dt: np.ndarray


#: the smallest padded horizon: shorter problems share one bucket
MIN_BUCKET = 16


def padded_horizon(T: int, buckets: bool = True) -> int:
    """The horizon the batched solver runs ``T`` waypoints at: with ``buckets`` the smallest
    of ``2^k · {1, 5/4, 3/2, 7/4}`` at least ``T`` (and at least :data:`MIN_BUCKET`), so the
    ladder 16, 20, 24, 28, 32, 40, 48, 56, 64, 80, … pads by at most a quarter; else ``T``."""
    T = int(T)
    if not buckets:
        return T
    if T <= MIN_BUCKET:
        return MIN_BUCKET
    k = (T - 1).bit_length() - 1  # 2^k < T <= 2^(k+1)
    return next(m * (1 << k) // 4 for m in (5, 6, 7, 8) if m * (1 << k) // 4 >= T)


def vertex_rows(m_max: int, d: int) -> int:
    """Rows of :attr:`ProblemArrays.verts` for regions of at most ``m_max`` facets in R^d: a
    polygon has at most ``m`` vertices, a 3-polytope at most ``2m - 4`` (Euler: ``V - E + F =
    2`` with ``E >= 3V/2``). A function of the shapes alone, so problems of one shape share
    one compilation."""
    return m_max if d == 2 else max(m_max, 2 * m_max - 4)


def to_arrays(problem: Problem) -> ProblemArrays:
    """Pad and stack the problem's regions and dynamics; see :class:`ProblemArrays`."""
    A, b = facet_stack(problem)  # padded rows 0·p <= inf there; <= 1 on the device
    n, m_max, d = A.shape
    padded = np.arange(m_max)[None, :] >= np.array([len(r.b) for r in problem.regions])[:, None]
    fa, fb = A.copy(), np.where(padded, 1.0, b)
    verts = np.zeros((n, vertex_rows(m_max, d), d))
    for i, r in enumerate(problem.regions):
        v = region_vertices(r)
        verts[i, : len(v)] = v
        verts[i, len(v) :] = v[-1]
    M, N = discrete_step(problem)
    inf = np.inf
    return ProblemArrays(
        facets_A=fa, facets_b=fb, verts=verts, M=M, N=N,
        A=np.array(problem.A, float), B=np.array(problem.B, float), R=np.array(problem.R, float),
        x0=np.array(problem.x0, float), xf=np.array(problem.xf, float),
        u_max=np.array(inf if problem.u_max is None else problem.u_max),
        v_max=np.array(inf if problem.v_max is None else problem.v_max),
        dt=np.array(problem.dt),
    )

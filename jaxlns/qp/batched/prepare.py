"""Host precomputation for one problem (:func:`prepare`): the base Riccati gains, the
unconstrained optimum ``vstar``, its Green's function ``Gpos``, the box bounds and the data of
the screens."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np

from jaxlns.graph import overlap_matrix
from jaxlns.problem import Problem
from jaxlns.qp.arrays import ProblemArrays, padded_horizon, to_arrays
from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.lq import Gains, np_lq_pass, riccati
from jaxlns.qp.batched.options import BatchOptions
from jaxlns.qp.batched.screen import reach_bounds


def to_device(a):
    """A host value as a device array of the same dtype and weak type: ``jax.device_put`` of a
    copy (on CPU ``device_put`` may share a numpy array's memory, and callers such as bnb's
    vocabulary grow theirs in place), not ``jnp.asarray``, whose eager conversion compiles
    once per new shape (0.35 s of a fresh process's first prepare at T = 20)."""
    return jax.device_put(np.array(a) if isinstance(a, np.ndarray) else a)


def prepare(problem: Problem, options: BatchOptions | None = None):
    """Host precomputation for one problem: ``(SolverData, static)``; reuse it across calls."""
    opts = options or BatchOptions()
    pa = to_arrays(problem)
    T, nx, nu = problem.T, problem.nx, problem.nu
    ny = nx + nu
    n_pts = 2 if problem.safety == "segment" else 1
    base = riccati(pa, np.zeros((T, ny)))
    # no state weight: the gains vanish and the device pass is the LTI recursion of base_pass
    assert not np.any(base.K) and np.allclose(base.Qi[1:], base.G0) and not np.any(base.c0)
    # Green's function of the unconstrained QP: y = vstar - Gpos f for a force f on y
    eye = np.eye(T * ny).reshape(T * ny, T, ny).transpose(1, 2, 0)
    hom = base._replace(c0=0 * base.c0, x0=0 * pa.x0, xf=0 * pa.xf)
    gx, gu = np_lq_pass(hom, eye)
    Gpos = -np.concatenate([gx, gu], axis=1).transpose(0, 1, 2).reshape(T * ny, T * ny)
    Gpos = 0.5 * (Gpos + Gpos.T)
    vx, vu = np_lq_pass(base, np.zeros((T, ny, 1)))
    vstar = np.concatenate([vx, vu], axis=1)[:, :, 0].reshape(-1)
    Tp = padded_horizon(T, opts.buckets)
    if Tp > T:  # the padded steps: held at xf (vstar), no response to any force (Gpos)
        base, Gpos, vstar = _padded(base, Gpos, vstar, pa.xf, ny, Tp)
    lo = np.full(ny, -np.inf)
    hi = np.full(ny, np.inf)
    d = problem.dim
    if np.isfinite(pa.v_max) and nx > d:  # every non-position state
        lo[d:nx], hi[d:nx] = -pa.v_max, pa.v_max
    if np.isfinite(pa.u_max):
        lo[nx:], hi[nx:] = -pa.u_max, pa.u_max
    step, box_lo, box_hi, reach_tol = reach_bounds(pa, T)
    data = SolverData(pa=pa, base=base, Gpos=Gpos, vstar=vstar, lo=lo, hi=hi,
                      overlap=overlap_matrix(problem), box_lo=box_lo, box_hi=box_hi,
                      step=np.where(np.isfinite(step), step, 0.0), reach_tol=reach_tol,
                      n_steps=np.array(T, np.int32))
    data = jax.tree_util.tree_map(to_device, data)
    box = tuple(int(i) for i in np.nonzero(np.isfinite(hi))[0])
    # the device code never reads ``chunk`` (the host splits batches): one compilation per
    # batch shape whatever chunk a caller passes (batched-lns passes its batch, a map
    # policy's solver the default)
    opts = dataclasses.replace(opts, chunk=BatchOptions.chunk)
    return data, SolverStatic(T=Tp, nx=nx, nu=nu, n_pts=n_pts, box=box, opts=opts,
                              reach=bool(np.all(np.isfinite(step))))


def _padded(base: Gains, Gpos: np.ndarray, vstar: np.ndarray, xf: np.ndarray, ny: int,
            Tp: int):
    """The base gains, Green's function and unconstrained optimum of ``T`` steps padded to
    ``Tp``: no gain and no terminal response past ``T`` (the device pass masks those steps,
    :func:`~jaxlns.qp.batched.lq.base_pass`), zero rows and columns of ``Gpos``, and
    ``y_t = (xf, 0)`` in ``vstar``."""
    T = base.K.shape[0]
    n = Tp - T

    def pad(a):
        return np.concatenate([a, np.zeros((n,) + a.shape[1:])])

    base = base._replace(K=pad(base.K), Qi=np.concatenate([base.Qi, np.repeat(base.Qi[-1:], n, 0)]),
                         Vx=pad(base.Vx), Vu=pad(base.Vu))
    G = np.zeros((Tp * ny, Tp * ny))
    G[: T * ny, : T * ny] = Gpos
    rest = np.tile(np.concatenate([xf, np.zeros(ny - len(xf))]), n)
    return base, G, np.concatenate([vstar, rest])


def _real(g: Gains, n: int) -> Gains:
    """The gains of the problem's own ``n`` steps (those of :func:`prepare` before padding)."""
    return g._replace(K=g.K[:n], Qi=g.Qi[:n], Vx=g.Vx[:n], Vu=g.Vu[:n])


def with_regions(data: SolverData, st: SolverStatic, facets_A, facets_b, verts,
                 overlap) -> SolverData:
    """``data`` of the same problem with another list of regions: ``facets_A`` (N, m, d),
    ``facets_b`` (N, m) (pad with ``0·p <= 1`` rows), ``verts`` (N, V, d) (each region's
    vertices, padded by repeating one), ``overlap`` (N, N) bool (True unless the two regions
    are known to be disjoint). Dynamics, cost and bounds stay; the screens' boxes are those of
    the new regions. Arrays of unchanged shapes reuse the compiled solver."""
    pa = data.pa._replace(facets_A=np.asarray(facets_A, float),
                          facets_b=np.asarray(facets_b, float), verts=np.asarray(verts, float))
    pa_np = jax.tree_util.tree_map(np.asarray, pa)
    step, box_lo, box_hi, reach_tol = reach_bounds(pa_np, int(data.n_steps))
    return data._replace(
        pa=jax.tree_util.tree_map(to_device, pa),
        overlap=to_device(np.asarray(overlap, bool)), box_lo=to_device(box_lo),
        box_hi=to_device(box_hi), reach_tol=to_device(reach_tol))



class BoundaryBasis(NamedTuple):
    """What :func:`with_boundary` needs: ``vstar = V0 @ x0 + Vf @ xf`` (each (T*ny, nx)) and
    the problem's arrays on the host (for the screens' reach bounds)."""

    V0: np.ndarray
    Vf: np.ndarray
    pa: ProblemArrays
    T: int


def boundary_basis(data: SolverData) -> BoundaryBasis:
    """The unconstrained optimum is linear in the boundary states (the base LQ problem has no
    linear term: ``c0 = 0``): its basis, one numpy pass per boundary entry. With
    :func:`with_boundary`, the queries of one map (same regions, dynamics and horizon, new
    ``x0``/``xf``) reuse one :func:`prepare`."""
    T = int(data.n_steps)
    g = _real(jax.tree_util.tree_map(np.asarray, data.base), T)
    nx = g.M.shape[0]
    Tp = data.base.K.shape[0]
    ny = nx + g.N.shape[1]
    cols = []
    for side in ("x0", "xf"):
        for i in range(nx):
            e = np.zeros(nx)
            e[i] = 1.0
            z = np.zeros(nx)
            gi = g._replace(x0=e if side == "x0" else z, xf=e if side == "xf" else z)
            vx, vu = np_lq_pass(gi, np.zeros((T, ny, 1)))
            cols.append(np.concatenate([vx, vu], axis=1)[:, :, 0].reshape(-1))
    V = np.stack(cols, axis=1)
    if Tp > T:  # the padded steps: y_t = (xf, 0)
        rest = np.zeros(((Tp - T) * ny, 2 * nx))
        rest[:, nx:] = np.tile(np.eye(ny, nx), (Tp - T, 1))
        V = np.concatenate([V, rest])
    return BoundaryBasis(V[:, :nx], V[:, nx:], jax.tree_util.tree_map(np.asarray, data.pa), T)


def with_boundary(data: SolverData, basis: BoundaryBasis, x0, xf) -> SolverData:
    """``data`` of the same problem with other boundary states ``x0``, ``xf`` (nx,): the
    unconstrained optimum from ``basis`` (:func:`boundary_basis`), the screens' reach bounds
    recomputed; everything else (gains, Green's function, regions) is shared, so the result
    equals :func:`prepare` of the problem with those boundary states, and arrays of unchanged
    shapes reuse the compiled solver."""
    x0, xf = np.asarray(x0, float), np.asarray(xf, float)
    step, box_lo, box_hi, reach_tol = reach_bounds(basis.pa._replace(x0=x0, xf=xf), basis.T)
    # the swapped leaves stay numpy: the jitted solver takes them in its dispatch (an eager
    # device_put each took 0.05 ms)
    return data._replace(
        pa=data.pa._replace(x0=x0, xf=xf), base=data.base._replace(x0=x0, xf=xf),
        vstar=basis.V0 @ x0 + basis.Vf @ xf, box_lo=box_lo, box_hi=box_hi,
        step=np.where(np.isfinite(step), step, 0.0), reach_tol=np.asarray(reach_tol, float))

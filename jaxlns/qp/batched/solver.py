"""One batch on the device (:func:`solve_device`, jitted as :func:`solve_jit`), in its phases:
the screens (:func:`screens`), the starting state (:func:`initial_state`), the dual iterations
with their compaction stages (:func:`iterate`), and the exact trajectory of the final
multipliers with its check and duality gap (:func:`finish`)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxlns.qp.batched.active_set import DualState, FinalState, dual_trajectory, horizon
from jaxlns.qp.batched.check import check_batch, equality_errors
from jaxlns.qp.batched.data import SolverData, SolverStatic, n_y
from jaxlns.qp.batched.ops import lincomb
from jaxlns.qp.batched.regions import gather_regions
from jaxlns.qp.batched.screen import reach_screen, screen_infeasible
from jaxlns.qp.batched.stages import (
    from_blocks,
    n_blocks,
    run_stage,
    shrink_factor,
    stage_sizes,
    to_blocks,
)

#: "converged" needs a duality gap below this, relative to 1 + objective
GAP_TOL = 1e-6
#: the dual bound: relative allowance for rounding, and the largest residual of the dynamics
#: and boundary states (relative to 1 + max|x|) at which the trajectory counts as satisfying them
DUAL_MARGIN = 1e-9
DUAL_EQ_TOL = 1e-9


class Solved(NamedTuple):
    """One batch's answers, every field batch last (see :class:`~jaxlns.qp.batched.options.
    BatchResult` for what each means)."""

    x: jnp.ndarray
    u: jnp.ndarray
    valid: jnp.ndarray
    objective: jnp.ndarray
    violation: jnp.ndarray
    converged: jnp.ndarray
    rounds: jnp.ndarray
    gap: jnp.ndarray
    lower_bound: jnp.ndarray


def _finish(data: SolverData, st: SolverStatic, fin: FinalState) -> Solved:
    """The exact trajectory of the final multipliers and the check of SPEC §1."""
    nb = fin.lam.shape[-1]
    T, ny = st.T, n_y(st)
    cols = jnp.arange(nb)[None, :]
    x, u = dual_trajectory(data, st, fin)
    chk = check_batch(data, st, gather_regions(data.pa, fin.asg), x, u)
    # duality gap: the trajectory minimises the Lagrangian of the multipliers exactly, so
    # objective - dual value = sum lam_j (d_j - c_j y) bounds the distance to the QP optimum
    # (rounding in the rank-one updates of a nearly dependent active set can break the
    # tightness the iterations assume; then "converged" must not be claimed)
    yf = jnp.concatenate([x, u], axis=1).reshape(T * ny, nb)
    g = lincomb((c, yf[i, cols]) for i, c in zip(fin.idx, fin.coef)) - fin.d
    gap = jnp.sum(fin.lam * jnp.abs(g), axis=0)
    tight = gap <= GAP_TOL * (1.0 + jnp.abs(chk.objective))
    conv = fin.done & ~fin.full & chk.valid & tight
    lb = _dual_bound(data, st, x, u, chk.objective, jnp.sum(fin.lam * g, axis=0), gap)
    return Solved(x=x, u=u, valid=chk.valid, objective=jnp.where(chk.valid, chk.objective, jnp.inf),
                 violation=chk.violation, converged=conv, rounds=fin.steps, gap=gap,
                 lower_bound=lb)


def _dual_bound(data: SolverData, st: SolverStatic, x, u, objective, lagr, lagr_abs):
    """A lower bound on the QP optimum from the dual function at the final multipliers, for
    every sequence (converged or not): the trajectory of the multipliers minimises the
    Lagrangian ``sum u'Ru + sum lam_j (c_j y - d_j)`` over the dynamics and boundary states
    exactly, so by weak duality its value is a lower bound (inf where the QP is infeasible and
    the value grew past every feasible objective is still a bound). Kept only where the
    trajectory does satisfy the dynamics and boundary states (else -inf: nothing is claimed),
    less ``DUAL_MARGIN`` of the terms' magnitude for rounding."""
    dyn, bnd, scale = equality_errors(data, x, u, horizon(data, st))
    bnd = bnd / scale
    value = objective + lagr
    ok = jnp.isfinite(value) & (dyn <= DUAL_EQ_TOL) & (bnd <= DUAL_EQ_TOL)
    return jnp.where(ok, value - DUAL_MARGIN * (1.0 + jnp.abs(objective) + lagr_abs), -jnp.inf)


def screens(data: SolverData, st: SolverStatic, s: jnp.ndarray) -> jnp.ndarray:
    """(B,) bool: the assignments ``s`` (n_assign, B) that the screens prove infeasible (a jump
    between regions that do not overlap, an end point outside its region, and with
    ``st.reach`` no position path within the speed bound)."""
    ends = gather_regions(data.pa, s[np.array([0, -1])])  # the end entries
    bad = screen_infeasible(data, st, ends, s)
    if st.reach:
        bad = bad | reach_screen(data, st, s)
    return bad


def initial_state(data: SolverData, st: SolverStatic, s: jnp.ndarray,
                  bad: jnp.ndarray) -> DualState:
    """The dual state every sequence starts from (the unconstrained optimum, no active
    constraint; a screened one stopped), blocked as :func:`run_stage` iterates it."""
    o = st.opts
    nb = s.shape[1]
    k = o.k_active
    nblk = n_blocks(st, nb)
    b = nb // nblk
    zi = jnp.zeros((nblk, k, b), jnp.int32)
    zf = jnp.zeros((nblk, k, b), data.vstar.dtype)
    zb = jnp.zeros((nblk, k, b), bool)
    z1 = jnp.zeros((nblk, b), data.vstar.dtype)
    bad = to_blocks(bad, nblk)
    K = data.pa.facets_A.shape[-1]  # one term per position axis
    return DualState(asg=to_blocks(s.astype(jnp.int32), nblk), sel=zi, idx=(zi,) * K,
                     coef=(zf,) * K, d=zf, on=zb, pend=zb, lam=zf,
                     H=jnp.zeros((nblk, k, k, b), zf.dtype), Sp=zf, gp=z1, tol=z1,
                     cand=jnp.zeros((nblk, o.candidates, b), jnp.int32),
                     cval=jnp.full((nblk, o.candidates, b), -jnp.inf, zf.dtype),
                     done=jnp.zeros((nblk, b), bool), full=bad, bad=bad,
                     steps=jnp.zeros((nblk, b), jnp.int32))


def iterate(data: SolverData, st: SolverStatic, s0: DualState):
    """The dual iterations with their compaction stages (:func:`run_stage`): ``(fin,
    searches)``, the final state (blocked) and the searches each stage ran."""
    nb = s0.done.size
    _, fin, searches = run_stage(data, st, s0, jnp.array(0),
                                 stage_sizes(nb, shrink_factor(st.opts, nb)))
    return fin, searches


def finish(data: SolverData, st: SolverStatic, fin: FinalState, bad: jnp.ndarray) -> Solved:
    """The check of every sequence's final multipliers (:func:`_finish`, block by block),
    batch last; a screened assignment is infeasible (the screens are sound): no finite
    bound."""
    best = from_blocks(lax.map(lambda f: _finish(data, st, f), fin))
    return best._replace(lower_bound=jnp.where(bad, jnp.inf, best.lower_bound))


def solve_device(data: SolverData, st: SolverStatic, s: jnp.ndarray) -> Solved:
    """Solve the batch ``s``: (n_assign, B) int. Pure; jit with ``st`` static. The phases:
    :func:`screens`, :func:`initial_state`, :func:`iterate`, :func:`finish`."""
    bad = screens(data, st, s)
    fin, _ = iterate(data, st, initial_state(data, st, s, bad))
    return finish(data, st, fin, bad)


@functools.partial(jax.jit, static_argnums=(1,))
def solve_jit(data: SolverData, st: SolverStatic, s: jnp.ndarray) -> Solved:
    return solve_device(data, st, s)

"""Batched fixed-assignment QPs in JAX: ``solve_fixed_batch(problem, regions)`` (SPEC §5).

For every row ``s`` of ``regions`` (B, n_assign) the fixed-assignment subproblem of SPEC §1

.. math::
    \\min_{x,u} \\sum_t u_t^T R u_t \\ \\text{s.t.}\\ x_{t+1} = M x_t + N(u_t + u_{t+1}),\\
    x_0 = x0,\\ x_{T-1} = xf,\\ |u| \\le u_{max},\\ |x_{k\\ge2}| \\le v_{max},\\
    p \\in R_{s_t}\\ \\text{for the points of every assignment entry}

is solved by a **dual active-set method** (Goldfarb-Idnani) on the Green's function of the
*unconstrained* equality QP. That QP (dynamics and boundary states only) is the same for every
sequence: its Riccati gains, its optimum ``y*`` and its (T·ny)² Green's function ``Gpos``
(``y = y* - Gpos f`` for a force ``f`` on ``y``) are computed once per problem on the host.
Every sequence starts from ``y*`` with an empty active set. A *search* computes the exact
trajectory of the multipliers (one linear pass with forces ``C_J' λ``: the base LQ problem has
no state weight, so it is an LTI recursion, run blocked in ~2√T sequential steps) and the
values of all constraints; the most violated constraint of each of a few time windows becomes a
candidate. The *cheap iterations* that follow need no trajectory: a candidate enters if it is
still violated (its value ``c y* - d - S_p'λ`` from its Schur column ``S_p = C Gpos c_p'``,
``k`` gathers of ``Gpos``) and its multiplier rises while the active set stays tight, dropping a
multiplier that reaches zero (any violated constraint may enter: the dual objective still
rises). The inverse of the active set's Schur complement ``S_JJ = C_J Gpos C_J'`` is kept by
rank-one updates (O(k²) per step); with ``refactor``, in the last compaction stage, where the
few long-running sequences end up, it is recomputed from scratch every few searches and the
tight set re-tightened (:func:`refactorize`), since rounding builds up in nearly dependent active
sets. Multipliers
stay ``>= 0``, so when a search finds nothing
violated the point satisfies KKT: it is the QP optimum (``converged``). All arrays have the batch
as the last (wide) axis; a large batch iterates as cache-sized blocks, and when few sequences
remain live they are moved to a batch ``shrink`` times smaller (down to 16), so a handful of
hard or infeasible sequences never make the whole batch iterate. In blocks of 256 sequences or
more the cheap iterations run on the first third or two thirds of the slots while no sequence
of the block can outgrow them (the rank-one updates cost t², not k²). ``converged`` also
needs the duality gap ``sum lam_j (d_j - c_j y)`` of the final trajectory to be small: it bounds
the distance to the optimum even where rounding in a nearly dependent active set broke the
tightness the iterations assume (the sequence is then feasible but not ``converged``).

The returned trajectory is re-checked with the exact rule of SPEC §1 (trapezoid residual /
(1+max|x|), boundary, bounds, ``A_i p - b_i``, all at 0.9·1e-5 so rounding never disagrees with
:func:`jaxlns.plan.check_plan`); a sequence that fails it is ``feasible=False``,
``objective=inf``. Infeasible assignments (jumps between disjoint regions, goal out of reach)
therefore never pass: they are screened (end points, region overlaps), found by the dual method
(no dual step possible), or fail the check.

Importing this package turns on ``jax_enable_x64``: the solver runs in float64 by default.

The modules, in the order the solve runs: :mod:`~jaxlns.qp.batched.options` (BatchOptions,
BatchResult), :mod:`~jaxlns.qp.batched.lq` (Riccati gains, the LQ passes),
:mod:`~jaxlns.qp.batched.data` and :mod:`~jaxlns.qp.batched.prepare` (the per-problem solver
data), :mod:`~jaxlns.qp.batched.regions` (assigned facets), :mod:`~jaxlns.qp.batched.screen`
(infeasibility screens), :mod:`~jaxlns.qp.batched.active_set` (the dual active-set method),
:mod:`~jaxlns.qp.batched.refactor` (refactorization), :mod:`~jaxlns.qp.batched.stages`
(blocks and compaction), :mod:`~jaxlns.qp.batched.check` (the SPEC §1 check),
:mod:`~jaxlns.qp.batched.solver` (one jitted batch), :mod:`~jaxlns.qp.batched.api` (the host
entry points); :mod:`~jaxlns.qp.batched.ops` holds array operations written for XLA:CPU.
"""

import jax

# before any submodule creates an array: the solver runs in float64
jax.config.update("jax_enable_x64", True)

from jaxlns.qp.batched.api import (  # noqa: E402
    BatchSolver,
    make_batch_evaluator,
    solve_fixed_batch,
)
from jaxlns.qp.batched.check import CHECK_MARGIN, check_batch  # noqa: E402
from jaxlns.qp.batched.data import SolverData  # noqa: E402
from jaxlns.qp.batched.lq import Gains, base_pass, lq_pass  # noqa: E402
from jaxlns.qp.batched.options import BatchOptions, BatchResult  # noqa: E402
from jaxlns.qp.batched.prepare import prepare  # noqa: E402
from jaxlns.qp.batched.refactor import REFACTOR_STEPS  # noqa: E402
from jaxlns.qp.batched.solver import GAP_TOL  # noqa: E402

__all__ = [
    "CHECK_MARGIN",
    "GAP_TOL",
    "REFACTOR_STEPS",
    "BatchOptions",
    "BatchResult",
    "BatchSolver",
    "Gains",
    "SolverData",
    "base_pass",
    "check_batch",
    "lq_pass",
    "make_batch_evaluator",
    "prepare",
    "solve_fixed_batch",
]

"""Options and results of the batched solver: :class:`BatchOptions` (static arguments of the
jitted solve) and :class:`BatchResult` (what :func:`solve_fixed_batch` returns)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class BatchOptions:
    """Solver settings (hashable: they are static arguments of the jitted solver).

    k_active: active constraints the dual active-set method can hold per sequence (slots)
    rounds:  dual active-set iterations (cap for the whole batch)
    chunk:   largest batch solved in one call; larger batches are split
    shard:   spread the batch over all local devices (jax.sharding) when there are several
    candidates: entering candidates per search (the most violated constraint of each of this
             many time windows)
    inner:   cheap iterations (no trajectory) per search
    block:   a larger batch iterates as blocks of this many sequences (cache-sized; 0: never)
    shrink:  compaction factor: live sequences move to a batch this many times smaller
             (0, the default: 2 for batches of 1024 or more, where the finer stages pay for
             their longer compilation, else 4)
    refactor: in the last compaction stage, every this many searches recompute the inverse
             Schur complement from scratch and re-tighten the active set of the sequences
             that have taken REFACTOR_STEPS steps (0, the default: never; 4 settles the rare
             nearly dependent active sets of the hard family, at +35-65% time on its
             batches of 128)
    buckets: pad the horizon ``T`` up to :func:`jaxlns.qp.arrays.padded_horizon` (the
             smallest of 2^k·{1, 5/4, 3/2, 7/4} at least ``T``, at least 16), its padded
             steps masked (held at ``xf`` with no control, no constraint on them): the same
             QP, so one compilation serves every ``T`` of a bucket, at the padded steps'
             cost in each call (at most a quarter more steps)
    """

    k_active: int = 48
    rounds: int = 100
    chunk: int = 2048
    shard: bool = True
    candidates: int = 3
    inner: int = 3
    block: int = 256
    shrink: int = 0
    refactor: int = 0
    buckets: bool = False


class BatchResult(NamedTuple):
    """Result of :func:`solve_fixed_batch`; host numpy arrays, B = number of assignments.

    objective: (B,) ``sum u'Ru`` of the returned trajectory; ``inf`` where not feasible
    feasible:  (B,) bool, the trajectory is valid within the tolerances of SPEC §1
    violation: (B,) largest violation of the returned trajectory (dynamics scaled as in §1)
    x, u:      (B, T, nx), (B, T, nu)
    converged: (B,) bool, optimality is proved: no constraint violated, multipliers >= 0 and a
               duality gap ``<= GAP_TOL (1 + objective)``
    iterations: (B,) dual active-set iterations used
    gap:       (B,) duality gap of the returned trajectory and multipliers, an upper bound on
               ``objective - QP optimum`` where feasible
    lower_bound: (B,) a lower bound on the QP optimum of every assignment, converged or not:
               the dual function at the final multipliers (``inf`` where a screen proved the
               assignment infeasible, ``-inf`` where nothing could be claimed)
    """

    objective: np.ndarray
    feasible: np.ndarray
    violation: np.ndarray
    x: np.ndarray
    u: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    gap: np.ndarray | None = None
    lower_bound: np.ndarray | None = None

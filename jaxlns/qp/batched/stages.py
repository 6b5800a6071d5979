"""How a batch iterates: blocks of ``block`` sequences one after the other
(:func:`to_blocks`), rounds while enough sequences are live (:func:`_loop`), and compaction
stages that move the live sequences to a batch ``shrink`` times smaller (:func:`run_stage`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxlns.qp.batched.active_set import DualState, active_set_round, final_state
from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.options import BatchOptions
from jaxlns.qp.batched.refactor import REFACTOR_STEPS, refactorize
from jaxlns.qp.batched.regions import gather_regions


def shrink_factor(opts: BatchOptions, nb: int) -> int:
    return opts.shrink or (2 if nb >= 1024 else 4)


def stage_sizes(nb: int, shrink: int = 2) -> list[int]:
    """Batch sizes of the compaction stages: B, B/shrink, B/shrink^2, ... (>= 16)."""
    out = [nb]
    while out[-1] // shrink >= 16:
        out.append(out[-1] // shrink)
    return out


def to_blocks(tree, nblk: int):
    """(..., nblk * b) -> (nblk, ..., b) for every leaf."""
    return jax.tree_util.tree_map(
        lambda a: jnp.moveaxis(a.reshape(a.shape[:-1] + (nblk, -1)), -2, 0), tree)


def from_blocks(tree):
    return jax.tree_util.tree_map(
        lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (-1,)), tree)


def n_blocks(st: SolverStatic, nb: int) -> int:
    """Blocks of ``st.opts.block`` sequences that a batch of ``nb`` is cut into (1: whole)."""
    b = st.opts.block
    return nb // b if b and nb > b and nb % b == 0 else 1


def _loop(data: SolverData, st: SolverStatic, s: DualState, it, nxt: int):
    """Rounds while more than ``nxt`` sequences are live (and the round cap allows); in the
    last stage (``nxt == 0``) every ``refactor``-th search starts from :func:`refactorize`
    for the sequences that have taken ``REFACTOR_STEPS`` steps."""
    reg = gather_regions(data.pa, s.asg)  # loop-invariant: one gather, not one per search

    def cond(c):  # the carry: (round counter, dual state), unpacked by name at once
        i, s = c
        return (i < st.opts.rounds) & (jnp.sum(~s.done & ~s.full) > nxt)

    def body(c):
        i, s = c
        r = st.opts.refactor
        if r and nxt == 0:  # the last compaction stage: the few long-running sequences
            deep = jnp.any(~s.done & ~s.full & (s.steps >= REFACTOR_STEPS))
            s = lax.cond(deep & ((i // st.opts.inner) % r == r - 1),
                         lambda s: refactorize(data, st, s), lambda s: s, s)
        return i + st.opts.inner, active_set_round(data, st, reg, s)

    return lax.while_loop(cond, body, (it, s))


def _take_lanes(a: jnp.ndarray, blk: jnp.ndarray, col: jnp.ndarray) -> jnp.ndarray:
    """Lanes of a blocked leaf ``a`` (nblk, ..., b): ``out[i, ..., j] = a[blk[i, j], ...,
    col[i, j]]`` for index arrays (nblk2, b2), the result blocked as it is stored (one gather,
    no transposes)."""
    nd = a.ndim
    dn = lax.GatherDimensionNumbers(offset_dims=tuple(range(1, nd - 1)),
                                    collapsed_slice_dims=(0, nd - 1),
                                    start_index_map=(0, nd - 1))
    idx = jnp.stack([blk, col], axis=-1).astype(jnp.int32)
    return lax.gather(a, idx, dn, (1,) + a.shape[1:-1] + (1,),
                      mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def run_stage(data: SolverData, st: SolverStatic, s: DualState, it, sizes: list[int]):
    """Iterate while more than ``sizes[1]`` sequences are live, then move the live ones to a
    batch of that size and go on there (so a few hard or infeasible sequences run alone).
    The state is stored blocked, (nblk, ..., b) with lane ``blk * b + col``: the blocks of
    ``st.opts.block`` sequences iterate one after the other (each block's working set stays
    in cache; each stops at ``sizes[1] / nblk`` live), and the moves gather straight from
    one blocked layout into the next. Returns ``(it, fin, searches)``: the round counter, the
    :class:`FinalState` part of the state, blocked (moving results back is a gather: XLA's CPU
    scatter is slow), and (len(sizes),) the searches each stage ran, summed over its blocks
    (what a profile of the iterations counts; unused, it costs nothing)."""
    nblk, b = s.done.shape
    nxt = sizes[1] if len(sizes) > 1 else 0
    its, s = lax.map(lambda blk: _loop(data, st, blk, it, nxt // nblk), s)
    searches = (jnp.sum(its - it) // st.opts.inner)[None]
    it = jnp.max(its)
    fin = final_state(s)
    if nxt:
        nb = nblk * b
        idx = jnp.argsort((s.done | s.full).reshape(-1), stable=True)[:nxt].astype(jnp.int32)
        nblk2 = n_blocks(st, nxt)
        b2 = nxt // nblk2
        i2 = idx.reshape(nblk2, b2)
        sub = jax.tree_util.tree_map(lambda a: _take_lanes(a, i2 // b, i2 % b), s)
        it, fsub, more = run_stage(data, st, sub, it, sizes[1:])
        searches = jnp.concatenate([searches, more])
        pos = jnp.zeros((nb,), jnp.int32).at[idx].set(jnp.arange(nxt, dtype=jnp.int32))
        moved = jnp.zeros((nb,), bool).at[idx].set(True)
        pos, moved = pos.reshape(nblk, b), moved.reshape(nblk, b)

        def back(a, c):
            m = moved.reshape((nblk,) + (1,) * (a.ndim - 2) + (b,))
            return jnp.where(m, _take_lanes(c, pos // b2, pos % b2), a)

        fin = jax.tree_util.tree_map(back, fin, fsub)
    return it, fin, searches

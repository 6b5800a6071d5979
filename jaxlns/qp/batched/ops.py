"""Small array operations written for XLA:CPU: products with tiny constant matrices as
broadcasts, maxima over a major axis as plain reductions, the identity scatter that keeps a
chain of per-sequence scalars from being fused (and recomputed) into wide consumers, and the
windowed argmax over order-preserving integer keys. Each docstring names the slow path it
avoids."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax


# broadcasts, not jnp.einsum / dot: 0.05 against 0.19 ms for M @ v at B = 256, T = 50
# (bench/qp_layout.py, 2 CPU cores)
def mat_vec(A: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """``A @ v`` over axis -2 of ``v`` (..., n, B) for a tiny constant ``A`` (m, n), as
    broadcast products (XLA's CPU batched dots are slow for these shapes)."""
    return sum(A[:, j, None] * v[..., j, None, :] for j in range(A.shape[1]))


def mat_apply(M: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """``M @ x_t`` for x (T, n, B) with a tiny constant M, as broadcast products (XLA's CPU
    batched dots are slow for these shapes)."""
    return sum(M[None, :, j, None] * x[:, j][:, None] for j in range(M.shape[1]))


def lincomb(terms):
    """``c_0 v_0 + c_1 v_1 + ...`` over the pairs ``(c_k, v_k)`` of ``terms``, summed left to
    right: the linear forms of the position coordinates (one term per axis) and of the
    constraint terms, unrolled over their static count."""
    it = iter(terms)
    c, v = next(it)
    acc = c * v
    for c, v in it:
        acc = acc + c * v
    return acc


def argmax0(v: jnp.ndarray):
    """``(max, first argmax)`` over axis 0: two plain reductions (XLA's CPU argmax over a
    major axis is several times slower)."""
    m = jnp.max(v, axis=0)
    i = jnp.min(jnp.where(v == m[None], jnp.arange(v.shape[0])[:, None], v.shape[0]), axis=0)
    return m, jnp.minimum(i, v.shape[0] - 1)


def pin(*xs):
    """The arrays ``xs`` (batch last), computed once and stored. XLA:CPU fuses cheap chains of
    per-sequence scalars into every element of their (k, B) and (k, k, B) consumers, so they
    are recomputed k or k^2 times over, and it drops optimization barriers; a scatter is never
    fused into, so this identity scatter keeps each chain in one place."""
    out = tuple(jnp.zeros_like(x).at[..., jnp.arange(x.shape[-1])].set(
        x, unique_indices=True, indices_are_sorted=True) for x in xs)
    return out if len(out) > 1 else out[0]


def _order_key(v: jnp.ndarray) -> jnp.ndarray:
    """float64 -> int64 with the same order (``-0.0 < +0.0``; NaN above ``+inf``)."""
    b = lax.bitcast_convert_type(v, jnp.int64)
    return jnp.where(b >= 0, b, b ^ jnp.int64(0x7FFFFFFFFFFFFFFF))


def _from_key(k: jnp.ndarray) -> jnp.ndarray:
    return lax.bitcast_convert_type(jnp.where(k >= 0, k, k ^ jnp.int64(0x7FFFFFFFFFFFFFFF)),
                                    jnp.float64)


def window_max(v: jnp.ndarray, W: int):
    """Largest value and its row in each of ``W`` consecutive row windows of ``v`` (n, B):
    (W, B) values, (W, B) rows (first maximum).

    In float64 each window is one max-reduction over int64 keys: the order-preserving bits of
    the value with the row in the low bits (so the first maximal row wins), the values fused
    into it (a two-pass argmax reads them, and recomputes them, twice). The value returned
    keeps 52 - log2(rows) mantissa bits, rounded towards zero (relative error < 2^-40 for
    windows up to 4096 rows)."""
    n, nb = v.shape
    c = -(-n // W)
    keyed = v.dtype == jnp.float64
    nbits = max(1, (c - 1).bit_length())
    low = (1 << nbits) - 1
    ms, ids = [], []
    for w in range(W):  # static slices: the values stay fused into the reductions
        lo, hi = w * c, min(n, (w + 1) * c)
        if lo >= hi:
            ms.append(jnp.full((nb,), -jnp.inf, v.dtype))
            ids.append(jnp.zeros((nb,), jnp.int32))
            continue
        if keyed:
            r = jnp.arange(hi - lo, dtype=jnp.int64)[:, None]
            km = jnp.max((_order_key(v[lo:hi]) & jnp.int64(~low)) | (low - r), axis=0)
            # the value of the key's high bits, rounded towards zero (so -inf stays -inf)
            ms.append(_from_key(jnp.where(km < 0, km | low, km & jnp.int64(~low))))
            ids.append((low - (km & low)).astype(jnp.int32) + lo)
        else:
            m, i = argmax0(v[lo:hi])
            ms.append(m)
            ids.append(i + lo)
    return jnp.stack(ms), jnp.stack(ids)

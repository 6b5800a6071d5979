"""Layout: why the batched QP keeps the batch as the last axis of its own arrays, writes its tiny
matrix products as broadcasts, and runs its host precomputation in numpy.

    python bench/qp_layout.py [--T 50] [--family average] [--repeat 60]

Times, on one problem's base gains (:func:`jaxlns.qp.batched.prepare`): :func:`base_pass` on a
batch-last (T, ny, B) array against ``jax.vmap`` of the same pass written for one problem, at
B = 256 and 1024; ``M @ v`` for the (nx, nx) dynamics matrix as broadcast products
(:func:`jaxlns.qp.batched.ops.mat_vec`) against ``jnp.einsum``; and the Green's function of
``prepare`` (T·ny right-hand sides) by the numpy pass against the jitted device pass, first
call (compilation included) and second. Each device time is the fastest of ``--repeat`` runs
(the minimum is the least disturbed by other processes). Writes bench/results/qp_layout.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.envs import generate
from jaxlns.qp.batched import BatchOptions, base_pass, lq_pass, prepare
from jaxlns.qp.batched.lq import np_lq_pass
from jaxlns.qp.batched.ops import mat_vec

OUT = Path(__file__).parent / "results"


def fastest_ms(f, *args, repeat: int) -> float:
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--family", default="average")
    ap.add_argument("--repeat", type=int, default=60)
    args = ap.parse_args()
    p = generate(args.family, 3, T=args.T)
    data, st = prepare(p, BatchOptions())
    g = data.base
    T, ny = st.T, st.nx + st.nu
    rng = np.random.default_rng(0)
    rows = []
    for B in (256, 1024):
        f = jnp.asarray(rng.normal(size=(T, ny, B)))
        last = jax.jit(lambda f: base_pass(g, f))
        one = jax.jit(jax.vmap(lambda fi: base_pass(g, fi[..., None]), in_axes=2, out_axes=-1))
        v = jnp.asarray(rng.normal(size=(T, st.nx, B)))
        bro = jax.jit(lambda v: mat_vec(g.M, v))
        ein = jax.jit(lambda v: jnp.einsum("mn,tnb->tmb", g.M, v))
        rows.append(dict(B=B, base_pass_batch_last_ms=fastest_ms(last, f, repeat=args.repeat),
                         base_pass_vmap_one_ms=fastest_ms(one, f, repeat=args.repeat),
                         mv_broadcast_ms=fastest_ms(bro, v, repeat=args.repeat),
                         mv_einsum_ms=fastest_ms(ein, v, repeat=args.repeat)))
    host = jax.tree_util.tree_map(np.asarray, g)
    hom = host._replace(c0=0 * host.c0, x0=0 * host.x0, xf=0 * host.xf)
    eye = np.eye(T * ny).reshape(T * ny, T, ny).transpose(1, 2, 0)
    t0 = time.perf_counter()
    np_lq_pass(hom, eye)
    numpy_ms = 1e3 * (time.perf_counter() - t0)
    jitted = jax.jit(lq_pass)
    t0 = time.perf_counter()
    jax.block_until_ready(jitted(hom, jnp.asarray(eye)))
    first_ms = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    jax.block_until_ready(jitted(hom, jnp.asarray(eye)))
    second_ms = 1e3 * (time.perf_counter() - t0)
    out = dict(family=args.family, seed=3, T=T, batches=rows,
               greens_function=dict(numpy_ms=numpy_ms, jitted_first_call_ms=first_ms,
                                    jitted_second_call_ms=second_ms),
               load_average=os.getloadavg()[0], date=time.strftime("%Y-%m-%d"),
               machine=f"{platform.machine()}, {os.cpu_count()} cores, CPU float64")
    print(json.dumps(out, indent=1))
    OUT.mkdir(exist_ok=True)
    (OUT / "qp_layout.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()

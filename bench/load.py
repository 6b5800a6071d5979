"""Load: solve_fixed_batch on 100,000 sequences, in chunks, within its memory bound.

    python bench/load.py [--n 100000] [--T 50] [--family average]

Sequences are graph paths with random switch times (about a quarter infeasible, like an LNS
batch). Reports wall time, QPs/s, peak resident memory (ru_maxrss) before and after, the number
of chunks, and how many came back feasible; writes bench/results/load.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import numpy as np

from jaxlns.envs import generate
from jaxlns.graph import path_to_assignment, simple_paths
from jaxlns.qp.batched import BatchOptions, solve_fixed_batch

OUT = Path(__file__).parent / "results"


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def assignments(p, n: int, rng) -> np.ndarray:
    paths = [q for q in simple_paths(p, max_paths=32) if len(q) <= p.n_assign]
    out = np.empty((n, p.n_assign), np.int32)
    for i in range(n):
        path = paths[i % len(paths)]
        a = path_to_assignment(p, path)
        sw = np.flatnonzero(np.diff(a)) + 1
        if len(sw):
            sw = np.sort(sw + rng.integers(-4, 5, size=len(sw)))
            if np.all(np.diff(sw) > 0) and sw[0] >= 1 and sw[-1] <= p.n_assign - 1:
                a = path_to_assignment(p, path, sw)
        out[i] = a
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--family", default="average")
    args = ap.parse_args()
    p = generate(args.family, 0, T=args.T)
    regs = assignments(p, args.n, np.random.default_rng(0))
    chunk = BatchOptions().chunk
    solve_fixed_batch(p, regs[:chunk])  # compile
    before = rss_gb()
    t0 = time.perf_counter()
    res = solve_fixed_batch(p, regs)
    wall = time.perf_counter() - t0
    row = dict(n=args.n, T=args.T, family=args.family, chunk=chunk,
               chunks=-(-args.n // chunk), wall_s=wall, qps_per_s=args.n / wall,
               feasible=int(res.feasible.sum()), rss_gb_after_compile=before,
               rss_gb_peak=rss_gb(), machine=f"{platform.machine()}, 2 cores, CPU float64")
    print(json.dumps(row, indent=1))
    OUT.mkdir(exist_ok=True)
    (OUT / "load.json").write_text(json.dumps(row, indent=1))


if __name__ == "__main__":
    main()

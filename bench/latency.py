"""Warm latency of batched-lns (issue 4): on a problem whose shape is already compiled in this
process, the time from calling ``jaxlns.solve(..., certify=False)`` to its first plan within 5%
of the best known (the best of a 20 s run). The figure that decides whether jaxlns fits a
receding-horizon controller (goal: <= 0.2 s at T=100 on 2 cores).

    python bench/latency.py [--families simple average hard] [--T 50 100 200] [--seed 0]
                            [--repeats 3] [--out bench/results/latency.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from planners import first_time_below  # bench/ is on sys.path when run as a script

import jaxlns
from jaxlns.lns.batched import warm_up

OUT = Path(__file__).parent / "results"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", nargs="+", default=["simple", "average", "hard"])
    ap.add_argument("--T", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(OUT / "latency.json"))
    args = ap.parse_args()
    rows = []
    for fam in args.families:
        for T in args.T:
            p = jaxlns.generate(fam, seed=args.seed, T=T)
            t0 = time.perf_counter()
            ref = jaxlns.solve(p, "batched-lns", time_limit=20, certify=False)  # compiles
            cold = time.perf_counter() - t0
            # a small problem can converge (by Clarabel) before its compilation is done
            warm_up(p)
            lat, total = [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                pl = jaxlns.solve(p, "batched-lns", time_limit=20, certify=False)
                total.append(time.perf_counter() - t0)
                best = min(ref.objective, pl.objective)
                hit = first_time_below(pl.stats["history"], 1.05 * best)
                lat.append(hit)
            rows.append(dict(problem=p.name, T=T, best=ref.objective, cold_s=cold,
                             latency_s=lat, runtime_s=total))
            print(f"{p.name:11s} T={T:3d}: latency to 5% {[round(x, 3) for x in lat]} s, "
                  f"converged in {np.median(total):.2f} s (first call {cold:.1f} s)",
                  flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(
        machine=f"{platform.machine()}, 2-core VM, JAX CPU", rows=rows), indent=1))


if __name__ == "__main__":
    main()

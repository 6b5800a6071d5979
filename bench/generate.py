"""Generation: seconds per `generate` call for every family, T = 50/100/200.

    python bench/generate.py [--seeds 10] [--T 50 100 200]

Each call draws a world, builds its region graph (overlap LPs) and verifies a feasible path,
as `jaxlns generate` does. Reports the median and maximum seconds per call over the seeds;
writes bench/results/generate.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from jaxlns import envs

OUT = Path(__file__).parent / "results"


def main():
    from batch import machine  # bench/batch.py: the machine line every bench writes

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--T", type=int, nargs="+", default=[50, 100, 200])
    args = ap.parse_args()
    envs.generate("simple", 0, T=20)  # imports and first LP out of the timings
    rows = []
    for family in envs.FAMILIES:
        for T in args.T:
            secs = []
            for seed in range(args.seeds):
                t0 = time.perf_counter()
                p = envs.generate(family, seed, T=T)
                secs.append(time.perf_counter() - t0)
            rows.append(dict(family=family, T=T, regions=len(p.regions),
                             median_s=float(np.median(secs)), max_s=float(max(secs))))
            r = rows[-1]
            print(f"{family:11s} T={T:3d} regions={r['regions']:3d} "
                  f"median {r['median_s']:.3f} s  max {r['max_s']:.3f} s", flush=True)
    OUT.mkdir(exist_ok=True)
    (OUT / "generate.json").write_text(json.dumps(
        {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "seeds": args.seeds,
         "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()

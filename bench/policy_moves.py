"""A map policy's calls around the best, with and without changes of the route.

After its first batched call, a map policy's fast path (``MapPolicy.plan``) calls the batched
QP around the best candidate while a call fits: its slack moves, its switches moved, and (with
``MapPolicy.route_changes``, the default) changes of its route as batched-lns makes them
(a region dropped where its neighbours overlap, up to three consecutive regions re-routed:
``jaxlns.lns.candidates.RouteChanges``). This compares the two arms on a Moving AI map's
``.scen`` queries: the same policy, the arms alternated query by query at each limit, against
warm batched-lns at ``--ref-limit`` s (certification off) on the same queries.

    jaxlns map import random-32-32-10.map --out random.json
    jaxlns train --map random.json --algo imitation --time-limit 400 --out random.ckpt
    python bench/policy_moves.py --policy random.ckpt [--map random-32-32-10] [--test 40]
                                 [--limits 0.016 0.064 0.128 0.256] [--ref-limit 3]

Writes ``bench/results/policy_moves.json``: per limit and arm the fraction of queries within
1% / 5% of the reference, the median and largest ratio, the median and largest wall time of
``jaxlns.solve``, and where the answers came from (``plan.stats["source"]``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np
from maps import machine  # bench/ is on sys.path when run as a script
from policy_map import test_queries

import jaxlns
import jaxlns.rl

OUT = Path(__file__).parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="map policy checkpoint of the map")
    ap.add_argument("--map", default="random-32-32-10", help="Moving AI map with a .scen")
    ap.add_argument("--test", type=int, default=40)
    ap.add_argument("--limits", type=float, nargs="+", default=[0.016, 0.064, 0.128, 0.256])
    ap.add_argument("--ref-limit", type=float, default=3.0)
    ap.add_argument("--out", default=str(OUT / "policy_moves.json"))
    args = ap.parse_args()
    t0 = time.perf_counter()
    pol = jaxlns.rl.load_policy(args.policy)
    jaxlns.compile(pol.problem, policy=pol)
    tests = test_queries(f"scen:{args.map}", pol.problem, args.test)
    ref = [jaxlns.solve(q, "batched-lns", time_limit=args.ref_limit, certify=False).objective
           for q in tests]
    rows = []
    for limit in args.limits:
        got: dict = {arm: {"ratio": [], "wall": [], "source": Counter()}
                     for arm in ("route changes", "switch moves only")}
        for i, (q, r) in enumerate(zip(tests, ref)):
            arms = list(got) if i % 2 == 0 else list(got)[::-1]
            for arm in arms:
                pol.route_changes = arm == "route changes"
                t = time.perf_counter()
                plan = jaxlns.solve(q, "policy", policy=pol, time_limit=limit, certify=False)
                got[arm]["wall"].append(time.perf_counter() - t)
                ok = plan.objective is not None and jaxlns.check_plan(q, plan).valid
                got[arm]["ratio"].append(plan.objective / r if ok and r else np.inf)
                got[arm]["source"][str(plan.stats.get("source"))] += 1
        for arm, g in got.items():
            ratio, wall = np.array(g["ratio"]), np.array(g["wall"])
            rows.append({"limit_s": limit, "arm": arm, "n": len(ratio),
                         "answered": int(np.isfinite(ratio).sum()),
                         "within_1pct": float(np.mean(ratio <= 1.01)),
                         "within_5pct": float(np.mean(ratio <= 1.05)),
                         "ratio_median": float(np.median(ratio)),
                         "ratio_max": float(np.max(ratio)),
                         "wall_s_median": float(np.median(wall)),
                         "wall_s_max": float(np.max(wall)), "source": dict(g["source"])})
            row = rows[-1]
            print(f"{limit * 1e3:5.0f} ms {arm:18s} within 1% {row['within_1pct']:4.0%} "
                  f"5% {row['within_5pct']:4.0%} median {row['ratio_median']:.4f} wall "
                  f"{row['wall_s_median'] * 1e3:.1f} / {row['wall_s_max'] * 1e3:.1f} ms",
                  flush=True)
    pol.route_changes = True
    doc = {"benchmark": "policy_moves",
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": machine(),
           "args": vars(args), "map_regions": pol.problem.n_regions, "T": pol.problem.T,
           "labels": int(pol.library.n), "reference": ref, "rows": rows,
           "wall_s": round(time.perf_counter() - t0, 1)}
    Path(args.out).write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

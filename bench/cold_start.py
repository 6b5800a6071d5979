"""Fresh-process planning, the way a user runs the CLI: ``jaxlns solve`` in a new process per
problem, for batched-lns and for the policy method, with JAX's persistent compilation cache
already holding the problem's shapes (one untimed run of each method first; the very first run
on a machine compiles and is slower; a short run leaves the compilation to a detached child,
which this waits for). Records the process's wall time and, from the plan's
history, when its first plan came and when it first reached batched-lns's final objective,
counted from the process's start.

    python bench/cold_start.py --policy CKPT [--family average] [--seeds 0 1 ...] [--T 50]
                               [--time-limit 10] [--tag TAG]

The plan's history counts from the method's clock, which starts after the imports; the
offset to the process start is taken as the wall time less the plan's runtime (so it also
holds the few milliseconds of writing the plan file).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from planners import first_time_below  # bench/ is on sys.path when run as a script

from jaxlns.cli import compilation_cache
from jaxlns.qp import compile_cache

OUT = Path(__file__).parent / "results"
METHODS = ("batched-lns", "policy")


def run(problem: Path, method: str, policy: str, limit: float, out: Path) -> dict:
    cmd = [sys.executable, "-m", "jaxlns", "solve", str(problem), "--method", method,
           "--time-limit", str(limit), "--quiet", "--out", str(out)]
    if method == "policy":
        cmd += ["--policy", policy]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    plan = json.loads(out.read_text())
    start = wall - plan["runtime_s"]  # interpreter, imports, reading the problem
    hist = [(t + start, v) for t, v in plan["stats"]["history"]]
    return dict(wall_s=wall, startup_s=start, objective=plan["objective"], history=hist,
                first_plan_s=hist[0][0] if hist else None)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="checkpoint for the policy method")
    ap.add_argument("--family", default="average")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    compilation_cache()  # the CLI's cache location, where the children's lock lives
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for seed in args.seeds:
            prob = tmp / f"{args.family}-s{seed}.json"
            subprocess.run([sys.executable, "-m", "jaxlns", "generate", "--family",
                            args.family, "--seed", str(seed), "--T", str(args.T), "--out",
                            str(prob)], check=True, stdout=subprocess.DEVNULL)
            for m in METHODS:  # fill the persistent cache for this shape
                run(prob, m, args.policy, 4.0, tmp / "warmup.json")
            # a 4 s run leaves the batched solver's compilation to a detached child: wait
            assert compile_cache.wait_for_child(), "the precompiling child did not finish"
            row = {"problem": prob.stem, "T": args.T}
            for m in METHODS:
                row[m] = run(prob, m, args.policy, args.time_limit, tmp / f"{m}.json")
            target = row["batched-lns"]["objective"] * (1 + 1e-6)
            for m in METHODS:
                row[m]["time_to_lns_s"] = first_time_below(row[m]["history"], target)
            rows.append(row)
            b, p = row["batched-lns"], row["policy"]
            print(f"{prob.stem}: first plan {b['first_plan_s']:.2f} s (batched-lns) vs "
                  f"{p['first_plan_s']:.2f} s (policy); batched-lns's objective at "
                  f"{b['time_to_lns_s']:.2f} s vs {p['time_to_lns_s'] or float('nan'):.2f} s;"
                  f" start-up {b['startup_s']:.2f} / {p['startup_s']:.2f} s", flush=True)

    def med(m, k):
        v = [r[m][k] for r in rows if r[m][k] is not None]
        return float(np.median(v)) if v else None

    ratio = [r["batched-lns"]["time_to_lns_s"] / r["policy"]["time_to_lns_s"]
             if r["policy"]["time_to_lns_s"] else 0.0 for r in rows]
    summary = {m: {k: med(m, k) for k in ("startup_s", "first_plan_s", "time_to_lns_s",
                                           "wall_s")} for m in METHODS}
    summary["policy"]["reached"] = sum(r["policy"]["time_to_lns_s"] is not None for r in rows)
    summary["median_speedup_to_lns_objective"] = float(np.median(ratio))
    print(json.dumps(summary, indent=1))
    stem = f"cold_start_{args.tag}" if args.tag else "cold_start"
    OUT.mkdir(exist_ok=True)
    (OUT / f"{stem}.json").write_text(json.dumps(dict(
        machine=f"{platform.machine()}, {os.cpu_count()}-core VM, JAX CPU",
        policy=args.policy, time_limit=args.time_limit, summary=summary, rows=rows),
        indent=1))


if __name__ == "__main__":
    main()

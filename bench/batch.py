"""Batch throughput: problems per minute of ``jaxlns.batch.run_tasks`` on 1 worker (in
process), 2 pool workers and a local Ray instance of 2 CPUs.

    python bench/batch.py [--families simple average hard] [--T 50 100 200] [--seeds 0 1 2]
                          [--time-limit 10] [--method batched-lns] [--configs 1 2 ray]

The grid (by default 27 problems: 3 families x 3 T x 3 seeds), each solved with the method at
the time limit (batched-lns with its defaults, certification included, as ``jaxlns solve``
runs it). Each configuration runs in a fresh process of its own, with a fresh, empty
compilation cache, so each compiles every shape it needs, as a first batch on a machine does
(workers of a pool share their cache, so a shape one compiled, the others load). The time is
the whole ``run_tasks`` call: starting the pool or Ray, every solve, stopping. Writes
bench/results/batch.json (machine, date, command, the load average before and after each
configuration: the machine is shared).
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

OUT = Path(__file__).parent / "results"


def machine() -> str:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.machine()}, {os.cpu_count()} cores{', ' + cpu if cpu else ''}, no GPU"


def run_config(args) -> dict:
    """One configuration, in this process (the child): the grid through run_tasks."""
    from jaxlns.batch import Task, run_tasks
    from jaxlns.envs import generate

    problems = [generate(f, s, T=T) for f in args.families for T in args.T for s in args.seeds]
    tasks = [Task(p, args.method, args.time_limit) for p in problems]
    workers, ray = (2, True) if args.config == "ray" else (int(args.config), None)
    t0 = time.perf_counter()
    plans = run_tasks(tasks, workers=workers, ray=ray)
    wall = time.perf_counter() - t0
    rows = [dict(problem=p.name, T=p.T, status=pl.status, objective=pl.objective,
                 runtime_s=pl.runtime_s) for p, pl in zip(problems, plans)]
    return dict(config=args.config, workers=workers, ray=bool(ray), problems=len(tasks),
                wall_s=wall, problems_per_min=60.0 * len(tasks) / wall,
                valid=sum(pl.status in ("optimal", "feasible") for pl in plans),
                mean_runtime_s=sum(r["runtime_s"] for r in rows) / len(rows), rows=rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", nargs="+", default=["simple", "average", "hard"])
    ap.add_argument("--T", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--method", default="batched-lns")
    ap.add_argument("--configs", nargs="+", default=["1", "2", "ray"],
                    help="worker counts, or ray (a local instance of 2 CPUs)")
    ap.add_argument("--config", default=None, help=argparse.SUPPRESS)  # the child's
    ap.add_argument("--tag", default="", help="suffix of the result file (batch_TAG.json)")
    args = ap.parse_args()
    if args.config is not None:
        print(json.dumps(run_config(args)), flush=True)
        os._exit(0)  # not waiting for a compilation still running in this process
    results = []
    for config in args.configs:
        with tempfile.TemporaryDirectory(prefix="jaxlns-bench-cache-") as cache:
            env = dict(os.environ, JAXLNS_CACHE_DIR=cache, JAX_COMPILATION_CACHE_DIR=cache,
                       JAXLNS_PRECOMPILE="0")
            load = os.getloadavg()
            cmd = [sys.executable, __file__, "--config", config, "--families", *args.families,
                   "--T", *map(str, args.T), "--seeds", *map(str, args.seeds),
                   "--time-limit", str(args.time_limit), "--method", args.method]
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            res = json.loads(r.stdout.strip().splitlines()[-1])
            res["load_before"], res["load_after"] = load, os.getloadavg()
        print(f"{config:>4}: {res['wall_s']:.0f} s, {res['problems_per_min']:.2f} problems/min, "
              f"{res['valid']}/{res['problems']} valid, mean runtime {res['mean_runtime_s']:.1f} "
              f"s; load average {res['load_before'][0]:.1f} -> {res['load_after'][0]:.1f}",
              flush=True)
        results.append(res)
    meta = dict(machine=machine(), date=time.strftime("%Y-%m-%d"),
                command=" ".join(["python bench/batch.py", *sys.argv[1:]]),
                method=args.method, time_limit_s=args.time_limit,
                cache="fresh and empty per configuration")
    OUT.mkdir(exist_ok=True)
    name = "batch" + (f"_{args.tag}" if args.tag else "") + ".json"
    (OUT / name).write_text(json.dumps(dict(meta=meta, results=results), indent=1))


if __name__ == "__main__":
    main()

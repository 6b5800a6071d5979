"""Horizon buckets (``BatchOptions.buckets``): what padding T to its bucket costs in QP
throughput, against what it saves in compilation on a stream of queries with varied T.

Three measurements, each in fresh processes (no persistent compilation cache), the exact horizon
and the buckets in the same run:

- **throughput**: warm QP/s of one batch (B = ``--B``, default 1024; random region paths of
  the ``average`` family, seed 0, default and random switch times) at T in ``--T``, exact
  against padded, the fastest of ``--reps`` alternated runs (default 5); and whether the
  two agree (objectives of the rows both converged within their duality gaps);
- **stream**: ``--queries`` queries (default 100) on the world of ``average`` seed 0, T drawn
  uniformly from ``--T-range`` (default 40..120), each solved once as a batch of 64
  assignments by ``BatchSolver``: the stream's wall time, the calls that compiled (a new jit
  entry taking over 1 s) and their time;
- **search**: ``--searches`` queries (default 20) of the same kind, each planned by
  batched-lns with ``--search-limit`` s (default 2; certification off), one after another in
  one process: how many of its candidates the batched solver evaluated (the rest Clarabel's,
  while a shape compiled), the objectives, the distinct shapes (each compiled in the
  background).

Writes bench/results/buckets.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "results"


def _assignments(problem, B, rng):
    from jaxlns import graph

    paths = graph.simple_paths(problem, max_paths=50)
    out = []
    for i in range(B):
        path = paths[i % len(paths)]
        sw = None
        if i % 2 and len(path) > 1:
            sw = np.sort(rng.choice(np.arange(1, problem.n_assign), len(path) - 1,
                                    replace=False))
        out.append(graph.path_to_assignment(problem, path, sw))
    return np.array(out)


def throughput(Ts, B, reps):
    from jaxlns import envs
    from jaxlns.qp.arrays import padded_horizon
    from jaxlns.qp.batched import BatchSolver

    rows = []
    for T in Ts:
        p = envs.generate("average", 0, T=T)
        S = _assignments(p, B, np.random.default_rng(T))
        row = {"T": T, "bucket": padded_horizon(T), "B": B}
        res, solvers, best = {}, {}, {}
        for name, opts in (("exact", {}), ("buckets", {"buckets": True})):
            solvers[name] = BatchSolver(p, B, **opts)
            t = time.perf_counter()
            solvers[name].solve(S)
            row[f"{name}_first_s"] = time.perf_counter() - t
            best[name] = np.inf
        for _ in range(reps):  # alternated: a load spike hits both alike
            for name, s in solvers.items():
                t = time.perf_counter()
                res[name] = s.solve(S)
                best[name] = min(best[name], time.perf_counter() - t)
        for name in solvers:
            row[f"{name}_qps"] = B / best[name]
        a, b = res["exact"], res["buckets"]
        both = a.converged & b.converged
        allowed = a.gap[both] + b.gap[both] + 1e-9 * (1 + np.abs(a.objective[both]))
        row.update(ratio=row["buckets_qps"] / row["exact_qps"],
                   both_converged=int(both.sum()),
                   agree=int(np.sum(np.abs(a.objective[both] - b.objective[both]) <= allowed)),
                   feasible_exact=int(a.feasible.sum()), feasible_buckets=int(b.feasible.sum()))
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def stream(mode, queries, lo, hi):
    from jaxlns import envs
    from jaxlns.qp.arrays import padded_horizon
    from jaxlns.qp.batched import BatchSolver
    from jaxlns.qp.batched.solver import solve_jit

    rng = np.random.default_rng(0)
    Ts = [int(t) for t in rng.integers(lo, hi + 1, queries)]
    opts = {"buckets": True} if mode == "buckets" else {}
    t0 = time.perf_counter()
    compile_s, times, shapes, compiling = 0.0, [], set(), 0
    for i, T in enumerate(Ts):
        p = envs.generate("average", 0, T=T)
        S = _assignments(p, 64, np.random.default_rng(i))
        n = solve_jit._cache_size()
        t = time.perf_counter()
        BatchSolver(p, 64, **opts).solve(S)
        dt = time.perf_counter() - t
        times.append(dt)
        if solve_jit._cache_size() > n:  # a new dispatch entry: a compilation when it took
            # seconds (a new shape), not when it only traced onto a compiled one (numpy leaves
            # where jax arrays were before: a query of a T seen before)
            compiling += dt > 1.0
            compile_s += dt
        shapes.add(padded_horizon(T, mode == "buckets"))
    return {"mode": mode, "queries": queries, "T_range": [lo, hi], "distinct_T": len(set(Ts)),
            "shapes": len(shapes), "jit_entries": int(solve_jit._cache_size()),
            "compiling_calls": int(compiling),
            "wall_s": time.perf_counter() - t0, "compiling_calls_s": compile_s,
            "warm_call_median_s": float(np.median([t for t in times if t < 0.5 * max(times)]
                                                  or times))}


def search(mode, queries, lo, hi, limit):
    import jaxlns
    from jaxlns import envs
    from jaxlns.lns.batched import BATCH, BatchedLNSOptions
    from jaxlns.qp import compiled

    shapes = set()
    rng = np.random.default_rng(1)
    Ts = [int(t) for t in rng.integers(lo, hi + 1, queries)]
    rows = []
    t0 = time.perf_counter()
    for T in Ts:
        p = envs.generate("average", 0, T=T)
        plan = jaxlns.solve(p, "batched-lns", time_limit=limit, certify=False, seed=0,
                            buckets=mode == "buckets")
        st = plan.stats
        opts = BatchedLNSOptions(buckets=mode == "buckets").solver_options()
        shapes.add(compiled.shape_key(p, BATCH, opts))
        rows.append({"T": T, "objective": plan.objective, "runtime_s": plan.runtime_s,
                     "qps": st.get("qps_evaluated"),
                     "clarabel_qps": st.get("qps_by_clarabel_while_compiling"),
                     "compiled_after": compiled.is_compiled(p, BATCH, opts)})
    wall = time.perf_counter() - t0
    return {"mode": mode, "queries": queries, "T_range": [lo, hi], "time_limit": limit,
            "wall_s": wall, "shapes": len(shapes),
            "batched_qps": int(sum((r["qps"] or 0) - (r["clarabel_qps"] or 0) for r in rows)),
            "clarabel_qps": int(sum(r["clarabel_qps"] or 0 for r in rows)), "rows": rows}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--T", type=int, nargs="+", default=[33, 50, 100, 129, 200])
    ap.add_argument("--B", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--T-range", type=int, nargs=2, default=[40, 120])
    ap.add_argument("--searches", type=int, default=20)
    ap.add_argument("--search-limit", type=float, default=2.0)
    ap.add_argument("--part", choices=["all", "throughput", "stream", "search"], default="all")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        kind, _, mode = a.child.partition(":")
        if kind == "throughput":
            out = throughput(a.T, a.B, a.reps)
        elif kind == "stream":
            out = stream(mode, a.queries, *a.T_range)
        else:
            out = search(mode, a.searches, *a.T_range, a.search_limit)
        print("RESULT " + json.dumps(out), flush=True)
        os._exit(0)  # background compilations of the exact shapes may still run: not waited

    result = {"machine": {"cpu": _cpu(), "cores": os.cpu_count(),
                          "python": platform.python_version()},
              "date": time.strftime("%Y-%m-%d"), "load_before": os.getloadavg()}
    parts = {"throughput": ["throughput"],
             "stream": ["stream:exact", "stream:buckets"],
             "search": ["search:exact", "search:buckets"]}
    todo = sum(parts.values(), []) if a.part == "all" else parts[a.part]
    path = OUT / "buckets.json"
    if path.exists() and a.part != "all":  # one part again: the others' figures kept
        result = dict(json.loads(path.read_text()), **result)
    for part in todo:
        cmd = [sys.executable, __file__, "--child", part, "--B", str(a.B), "--reps", str(a.reps),
               "--queries", str(a.queries), "--T-range", *map(str, a.T_range),
               "--T", *map(str, a.T), "--searches", str(a.searches),
               "--search-limit", str(a.search_limit)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        res = json.loads(next(ln for ln in out.stdout.splitlines()
                              if ln.startswith("RESULT "))[7:])
        print(part, json.dumps(res, indent=1), flush=True)
        result[part.replace(":", "_")] = res
    if "stream_exact" in result and "stream_buckets" in result:
        result["stream_wall_ratio"] = (result["stream_exact"]["wall_s"]
                                       / result["stream_buckets"]["wall_s"])
    result["load_after"] = os.getloadavg()
    OUT.mkdir(exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    print("wrote", path)


def _cpu() -> str:
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                return ln.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    main()

"""A map policy's first queries in a fresh process: ``load_policy``, then a stream of unseen
start/goal queries of its map at a short limit while the fast path compiles in the background
(from the load on), for the first ``--seconds`` after the load and at least ``--queries``
queries. Each answer's status, validity (``jaxlns.check_plan``), objective, runtime, evaluator
and time since the load are recorded; its quality is the ratio to the best of batched-lns at
``--ref-limit`` seconds (in the parent process, warm) and the policy's own answers once
compiled, for the first :data:`N_REF` queries.

    python bench/first_queries.py --policy CKPT [--limit 0.05] [--seconds 60] [--queries 100]
                                  [--ref-limit 2] [--tag TAG]

Writes ``bench/results/first_queries[_TAG].json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "results"
#: the queries' seed: the training queries are drawn from seeds 100000 on
SEED = 7
#: the queries whose quality is measured (the first ones; all are counted)
N_REF = 200
#: the queries drawn (the stream ends before them)
N_QUERIES = 3000


def child(ckpt: str, limit: float, seconds: float, n_min: int, out: str, cache: bool) -> None:
    """The fresh process: import, load, answer queries until ``seconds`` after the load and at
    least ``n_min`` queries; then wait for the compilation and answer the same queries again.
    ``cache``: with JAX's persistent compilation cache (as the CLI has it)."""
    t_import = time.perf_counter()
    if cache:
        from jaxlns.cli import compilation_cache

        compilation_cache()  # before JAX is imported
    import jaxlns
    from jaxlns.rl.map import sample_queries
    from jaxlns.rl.map_checkpoint import load_map_checkpoint
    from jaxlns.rl.policy import load_policy

    import_s = time.perf_counter() - t_import
    # the queries drawn before the load (from the map the checkpoint holds), so that the
    # stream starts at the load
    queries = sample_queries(load_map_checkpoint(ckpt).problem, N_QUERIES, seed=SEED)
    t0 = time.perf_counter()
    pol = load_policy(ckpt)  # its fast path starts compiling in the background
    load_s = time.perf_counter() - t0
    rows = []
    for i, q in enumerate(queries):
        at = time.perf_counter() - t0
        if at >= seconds and i >= n_min:
            break
        compiled = pol.compiled
        plan = jaxlns.solve(q, "policy", policy=pol, time_limit=limit, certify=False)
        st = plan.stats or {}
        rows.append({"query": i, "at_s": at, "status": plan.status,
                     "valid": plan.objective is not None and jaxlns.check_plan(q, plan).valid,
                     "objective": plan.objective, "runtime_s": plan.runtime_s,
                     "evaluator": st.get("evaluator", "batched"), "source": st.get("source"),
                     "reason": st.get("reason"), "compiled": compiled})
    t = time.perf_counter()
    pol.compile()
    ready_s = time.perf_counter() - t0
    for r in rows[:N_REF]:  # the same queries, compiled
        plan = jaxlns.solve(queries[r["query"]], "policy", policy=pol, time_limit=limit,
                            certify=False)
        r["warm_objective"] = plan.objective if jaxlns.check_plan(queries[r["query"]],
                                                                  plan).valid else None
    Path(out).write_text(json.dumps({"import_s": import_s, "load_s": load_s,
                                     "compiled_at_s": ready_s, "wait_s": ready_s - (t - t0),
                                     "rows": rows}))


def _machine() -> dict:
    import jax

    cpu = next((line.split(":", 1)[1].strip() for line in
                Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name")),
               platform.machine()) if Path("/proc/cpuinfo").exists() else platform.machine()
    return {"cpu": cpu, "cores": len(__import__("os").sched_getaffinity(0)),
            "python": platform.python_version(), "jax": jax.__version__}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="a map policy's checkpoint")
    ap.add_argument("--limit", type=float, default=0.05, help="each query's limit (s)")
    ap.add_argument("--seconds", type=float, default=60.0, help="the stream's length (s)")
    ap.add_argument("--queries", type=int, default=100, help="queries at least")
    ap.add_argument("--ref-limit", type=float, default=2.0, help="batched-lns's limit (s)")
    ap.add_argument("--cache", action="store_true", help="the fresh process uses JAX's "
                    "persistent compilation cache (run once before, to fill it)")
    ap.add_argument("--tag", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a.policy, a.limit, a.seconds, a.queries, a.child, a.cache)
    tmp = OUT / ".first_queries_child.json"
    t = time.perf_counter()
    subprocess.run([sys.executable, __file__, "--policy", a.policy, "--limit", str(a.limit),
                    "--seconds", str(a.seconds), "--queries", str(a.queries),
                    "--child", str(tmp)] + (["--cache"] if a.cache else []), check=True)
    wall = time.perf_counter() - t
    res = json.loads(tmp.read_text())
    tmp.unlink()

    import jaxlns
    from jaxlns.rl.map import sample_queries
    from jaxlns.rl.policy import load_policy

    pol = load_policy(a.policy)
    queries = sample_queries(pol.problem, N_QUERIES, seed=SEED)
    jaxlns.compile(pol.problem, policy=pol)
    rows = res["rows"]
    for r in rows[:N_REF]:
        q = queries[r["query"]]
        ref = jaxlns.solve(q, "batched-lns", time_limit=a.ref_limit, certify=False)
        objs = [v for v in (ref.objective if ref.objective is not None
                            and jaxlns.check_plan(q, ref).valid else None,
                            r.get("warm_objective"), r["objective"] if r["valid"] else None)
                if v is not None]
        r["reference"] = min(objs) if objs else None
        r["ratio"] = r["objective"] / r["reference"] \
            if r["valid"] and r["reference"] else None
    cold = [r for r in rows if not r["compiled"]]

    def summary(part):
        ratios = np.array([r["ratio"] for r in part if r.get("ratio") is not None])
        n = len(part)
        return {"queries": n,
                "answered_valid": sum(r["valid"] for r in part),
                "no_solution": sum(r["status"] == "no_solution" for r in part),
                "measured": len(ratios),
                "within_1pct": int(np.sum(ratios <= 1.01)) if n else 0,
                "within_5pct": int(np.sum(ratios <= 1.05)) if n else 0,
                "median_ratio": float(np.median(ratios)) if len(ratios) else None,
                "max_ratio": float(ratios.max()) if len(ratios) else None,
                "median_runtime_s": float(np.median([r["runtime_s"] for r in part]))
                if n else None,
                "max_runtime_s": float(max(r["runtime_s"] for r in part)) if n else None,
                "over_limit": sum(r["runtime_s"] > a.limit for r in part),
                "by_clarabel": sum(r["evaluator"] == "clarabel" for r in part)}

    out = {"benchmark": "first_queries", "policy": a.policy, "map": pol.problem.name,
           "regions": pol.problem.n_regions, "T": pol.problem.T, "limit_s": a.limit,
           "persistent_cache": a.cache,
           "seconds": a.seconds, "ref_limit_s": a.ref_limit, "child_wall_s": wall,
           "import_s": res["import_s"], "load_s": res["load_s"],
           "compiled_at_s": res["compiled_at_s"],
           "first_100": summary(rows[:100]), "while_compiling": summary(cold),
           "all": summary(rows), "rows": rows,
           "machine": _machine(),
           "date": time.strftime("%Y-%m-%d")}
    OUT.mkdir(exist_ok=True)
    path = OUT / f"first_queries{'_' + a.tag if a.tag else ''}.json"
    path.write_text(json.dumps(out, indent=1))
    for k in ("first_100", "while_compiling", "all"):
        print(k, json.dumps(out[k]))
    print(f"compiled {res['compiled_at_s']:.1f} s after the load; wrote {path}")


if __name__ == "__main__":
    main()

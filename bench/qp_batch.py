"""Throughput of the batched JAX fixed-assignment QP solver against Clarabel (issue 3).

QPs per second for T in {50, 100, 200, 400} and B in {1, 64, 1024, 4096} on the ``average``
family (seed 0; ``--family`` another, e.g. ``building3d`` or ``forest3d`` for positions in R³),
region paths from the overlap graph with default and random switch times.
Compilation is timed apart (first call at each shape); the Clarabel baseline solves a sample of
the same QPs one by one from prebuilt matrices (``build_qp`` once, ``solve_built`` timed).
Writes bench/results/qp_batch.json and qp_batch.png (``qp_batch_<family>.*`` for another
family). ``--quick``: T in {50, 200}, B in {1, 64};
``--T``/``--B`` pick other cells, ``--reps`` timed repetitions (the fastest is reported).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import jax
import numpy as np

from jaxlns import envs, graph
from jaxlns.qp.batched import solve_fixed_batch
from jaxlns.qp.reference import build_qp, solve_built

OUT = Path(__file__).parent / "results"


def assignments(problem, B, rng):
    paths = graph.simple_paths(problem, max_paths=50)
    out = []
    for i in range(B):
        path = paths[i % len(paths)]
        k = len(path)
        sw = None
        if i % 2 and k > 1:
            sw = np.sort(rng.choice(np.arange(1, problem.n_assign), k - 1, replace=False))
        out.append(graph.path_to_assignment(problem, path, sw))
    return np.array(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--clarabel-sample", type=int, default=100)
    ap.add_argument("--family", default="average", help="problem family (seed 0)")
    ap.add_argument("--out", default=None, help="result file (default "
                    "bench/results/qp_batch.json, qp_batch_<family>.json for another family)")
    ap.add_argument("--T", type=int, nargs="+", default=None, help="horizons (overrides)")
    ap.add_argument("--B", type=int, nargs="+", default=None, help="batch sizes (overrides)")
    ap.add_argument("--reps", type=int, default=None, help="timed repetitions per cell "
                    "(default 3 for B <= 64, else 1); the best is reported")
    a = ap.parse_args()
    if a.out is None:
        a.out = str(OUT / ("qp_batch.json" if a.family == "average"
                           else f"qp_batch_{a.family}.json"))
    load_start = os.getloadavg()  # the machine may be shared: said beside the numbers
    Ts = a.T or ([50, 200] if a.quick else [50, 100, 200, 400])
    Bs = a.B or ([1, 64] if a.quick else [1, 64, 1024, 4096])
    rows = []
    for T in Ts:
        p = envs.generate(a.family, 0, T=T)
        rng = np.random.default_rng(T)
        S_all = assignments(p, max(Bs), rng)
        # Clarabel baseline on a sample of the same QPs
        ns = min(a.clarabel_sample, len(S_all))
        built = [build_qp(p, s) for s in S_all[:ns]]
        t_cl = sum(solve_built(q).solve_time for q in built)
        cl_rate = ns / t_cl
        for B in Bs:
            S = S_all[:B]
            t0 = time.perf_counter()
            solve_fixed_batch(p, S)  # compile (and run once)
            t_first = time.perf_counter() - t0
            reps = a.reps or (3 if B <= 64 else 1)
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                r = solve_fixed_batch(p, S)
                times.append(time.perf_counter() - t0)
            t = min(times)
            row = dict(T=T, B=B, d=p.dim, regions=p.n_regions, seconds=t, times=times,
                       qps=B / t, compile_s=max(t_first - t, 0.0),
                       clarabel_qps=cl_rate, ratio=(B / t) / cl_rate,
                       feasible=float(r.feasible.mean()), converged=float(r.converged.mean()),
                       max_iterations=int(r.iterations.max()),
                       peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
            rows.append(row)
            print(f"T={T:4d} B={B:5d}  {row['qps']:9.1f} QPs/s  (Clarabel {cl_rate:6.1f}/s, "
                  f"ratio {row['ratio']:6.2f})  compile {row['compile_s']:.1f}s  "
                  f"feasible {row['feasible']:.2f} converged {row['converged']:.2f}  "
                  f"rss {row['peak_rss_gb']:.2f} GB", flush=True)
    meta = dict(machine=os.uname().nodename, cpus=os.cpu_count(), devices=str(jax.devices()),
                jax=jax.__version__, family=a.family, seed=0, quick=a.quick,
                date=time.strftime("%Y-%m-%d %H:%M"), load_avg_start=load_start,
                load_avg_end=os.getloadavg())
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for T in Ts:
        rr = [r for r in rows if r["T"] == T]
        ax[0].loglog([r["B"] for r in rr], [r["qps"] for r in rr], "o-", label=f"JAX T={T}")
        ax[0].axhline(rr[0]["clarabel_qps"], ls=":", color=ax[0].lines[-1].get_color())
    ax[0].set_xlabel("batch B")
    ax[0].set_ylabel("QPs / s")
    ax[0].set_title("throughput vs B (dotted: Clarabel)")
    ax[0].legend()
    for B in Bs:
        rr = [r for r in rows if r["B"] == B]
        ax[1].loglog([r["T"] for r in rr], [r["qps"] for r in rr], "o-", label=f"B={B}")
    ax[1].set_xlabel("horizon T")
    ax[1].set_title("throughput vs T")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(Path(a.out).with_suffix(".png"), dpi=100)
    print("wrote", a.out)


if __name__ == "__main__":
    main()

"""Planners side by side, like the report's Tables 1-2 and Figures 4-5.

Every method (random-lns, gar-lns, batched-lns) and the plain MIQP (SCIP, given
``--miqp-time``) on the same problems. "Best known" is the best objective any of them found.
For batched-lns and SCIP the time each first reached ``1.01 x best`` is read off their
incumbent histories (SCIP's from its own clock, cvxpy compilation included but not the child
start-up: a bias in SCIP's favour). The warm latency is a second ``jaxlns.solve`` of
batched-lns (certify=False) on the same problem, its shape compiled: the time to its first plan
within 5% of the best known.

    python bench/planners.py [--families average hard] [--T 100] [--seeds 0 1]
                             [--time-limit 30] [--miqp-time 300] [--quick]

Writes bench/results/planners.json, bench/results/planners.md and one path-comparison PNG per
problem (bench/results/planners_<problem>.png).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import jaxlns
from jaxlns.envs import generate
from jaxlns.plot import plot_problem, save_figure

HERE = Path(__file__).parent
OUT = HERE / "results"
METHODS = ("random-lns", "gar-lns", "batched-lns")


def first_time_below(history, target):
    """First time in ``[(t, objective)]`` with objective <= target, else None."""
    best = np.inf
    for t, v in sorted(history):
        best = min(best, v)
        if best <= target:
            return float(t)
    return None


def run_problem(p, args):
    rows, plans = {}, {}
    m = jaxlns.solve(p, method="miqp", time_limit=args.miqp_time)
    rows["miqp"] = dict(objective=m.objective, runtime_s=m.runtime_s, status=m.status,
                        lower_bound=m.lower_bound, gap=m.gap,
                        history=m.stats.get("incumbents", []))
    plans["miqp"] = m
    for method in METHODS:
        pl = jaxlns.solve(p, method=method, time_limit=args.time_limit, seed=0)
        rows[method] = dict(objective=pl.objective, runtime_s=pl.runtime_s, status=pl.status,
                            lower_bound=pl.lower_bound, gap=pl.gap,
                            history=pl.stats.get("history", []))
        plans[method] = pl
        print(f"  {method:12s} {pl.status:11s} {pl.objective} {pl.runtime_s:.1f} s", flush=True)
    objs = [r["objective"] for r in rows.values() if r["objective"] is not None]
    best = min(objs) if objs else None
    for r in rows.values():
        r["ratio"] = None if (best is None or r["objective"] is None) else r["objective"] / best
    if best is not None:
        t_b = first_time_below(rows["batched-lns"]["history"], 1.01 * best)
        t_s = first_time_below(rows["miqp"]["history"], 1.01 * best)
        rows["batched-lns"]["time_to_1pct_s"] = t_b
        rows["miqp"]["time_to_1pct_s"] = t_s
    return best, rows, plans


def warm_latency(p, best_known):
    """A further solve of the same problem (its shape compiled): seconds to a plan within 5% of
    the best known."""
    t0 = time.perf_counter()
    pl = jaxlns.solve(p, method="batched-lns", time_limit=30.0, certify=False)
    total = time.perf_counter() - t0
    t5 = first_time_below(pl.stats.get("history", []), 1.05 * best_known)
    return dict(problem=p.name, total_s=total, time_to_5pct_s=t5, objective=pl.objective,
                best_known=best_known)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--families", nargs="+", default=["average", "hard"])
    ap.add_argument("--T", type=int, nargs="+", default=[100])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--miqp-time", type=float, default=300.0)
    ap.add_argument("--tag", default="", help="suffix of the result files (planners_TAG.*)")
    ap.add_argument("--quick", action="store_true", help="simple+average, T=50, 1 seed, "
                    "10 s per method, MIQP 60 s")
    args = ap.parse_args()
    if args.quick:
        args.families, args.T, args.seeds = ["simple", "average"], [50], [0]
        args.time_limit, args.miqp_time = 10.0, 60.0
    OUT.mkdir(exist_ok=True)
    results = []
    for fam in args.families:
        for T in args.T:
            for seed in args.seeds:
                p = generate(fam, seed, T=T)
                print(f"{p.name} T={T} ({p.n_regions} regions)", flush=True)
                best, rows, plans = run_problem(p, args)
                results.append(dict(problem=p.name, family=fam, T=T, seed=seed,
                                    regions=p.n_regions, best_known=best, methods=rows))
                if best is not None:
                    results[-1]["warm_latency"] = warm_latency(p, best)
                fig = plot_problem(p, [pl for pl in plans.values() if pl.x is not None],
                                   labels=[k for k, pl in plans.items() if pl.x is not None])
                save_figure(fig, OUT / f"planners_{p.name}-T{T}.png")
    meta = {"machine": f"{platform.machine()}, 2 cores, jax CPU float64",
            "time_limit_s": args.time_limit, "miqp_time_s": args.miqp_time,
            "date": time.strftime("%Y-%m-%d")}
    stem = "planners" + (f"_{args.tag}" if args.tag else "")
    (OUT / f"{stem}.json").write_text(json.dumps({"meta": meta, "results": results},
                                                 indent=1, default=float))
    lines = [f"Machine: {meta['machine']}; methods {args.time_limit:g} s, MIQP "
             f"{args.miqp_time:g} s.", "",
             "| problem | T | method | objective | runtime (s) | ratio to best | gap | "
             "time to 1.01x best (s) |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for name, m in r["methods"].items():
            obj = "—" if m["objective"] is None else f"{m['objective']:.5g}"
            ratio = "—" if m["ratio"] is None else f"{m['ratio']:.3f}"
            gap = "—" if m.get("gap") is None else f"{100 * m['gap']:.1f}%"
            t1 = m.get("time_to_1pct_s", "")
            t1 = "" if t1 == "" else ("never" if t1 is None else f"{t1:.1f}")
            lines.append(f"| {r['problem']} | {r['T']} | {name} | {obj} | "
                         f"{m['runtime_s']:.1f} | {ratio} | {gap} | {t1} |")
    lines.append("")
    for r in results:
        if "warm_latency" in r:
            w = r["warm_latency"]
            t5 = "never" if w["time_to_5pct_s"] is None else f"{w['time_to_5pct_s']:.2f} s"
            lines.append(f"- warm latency {w['problem']} T={r['T']}: within 5% of best after "
                         f"{t5} (converged search, whole call: {w['total_s']:.2f} s)")
    (OUT / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

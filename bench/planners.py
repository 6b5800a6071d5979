"""Planners side by side, like the report's Tables 1-2 and Figures 4-5.

Every method (random-lns, gar-lns, batched-lns) and the plain MIQP (SCIP, given
``--miqp-time``) on the same problems. "Best known" is the best objective any of them found.
For batched-lns and SCIP the time each first reached ``1.01 x best`` is read off their
incumbent histories (SCIP's from its own clock, cvxpy compilation included but not the child
start-up: a bias in SCIP's favour). The warm latency is a second ``jaxlns.solve`` of
batched-lns (certify=False) on the same problem, its shape compiled: the time to its first plan
within 5% of the best known.

    python bench/planners.py [--families average hard] [--T 100] [--seeds 0 1]
                             [--time-limit 30] [--miqp-time 300] [--part all|methods|miqp|none]
                             [--tag TAG] [--quick] [--workers N] [--ray [ADDRESS]]
                             [--methods gar-lns batched-lns] [--warm-time S]

``--workers N`` / ``--ray``: the solves of the grid run side by side (jaxlns.batch.run_tasks),
each timed while the others share the machine; the warm latency is then measured here,
beside the workers, after the shape is loaded from the compilation cache. The published
tables run one solve at a time (``--workers 1``, the default).

Each part of each cell (the jaxlns methods; the MIQP) is saved under
bench/results/planners_cells/ as it finishes, so a long grid resumes where it stopped and the
single-threaded MIQP parts can run two at a time on disjoint cells. The merge writes
bench/results/planners[_TAG].json and .md and one path-comparison PNG per problem
(bench/results/planners_<problem>-T<T>.png).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

import jaxlns
from jaxlns.batch import Task, compilation_cache_env, run_tasks
from jaxlns.envs import generate
from jaxlns.lns.batched import warm_up
from jaxlns.plot import plot_problem, save_figure

HERE = Path(__file__).parent
OUT = HERE / "results"
METHODS = ("random-lns", "gar-lns", "batched-lns")
MACHINE = f"{platform.machine()}, {os.cpu_count()} cores, jax CPU float64"


def first_time_below(history, target):
    """First time in ``[(t, objective)]`` with objective <= target, else None."""
    best = np.inf
    for t, v in sorted(history):
        best = min(best, v)
        if best <= target:
            return float(t)
    return None


def _row(plan, history_key):
    return dict(objective=plan.objective, runtime_s=plan.runtime_s, status=plan.status,
                lower_bound=plan.lower_bound, gap=plan.gap,
                history=plan.stats.get(history_key, []))


def part_tasks(p, part, args):
    """The solves of one part of a cell: ``methods`` (the jaxlns planners) or ``miqp`` (SCIP
    alone)."""
    if part == "miqp":
        return [Task(p, "miqp", args.miqp_time)]
    return [Task(p, method, args.time_limit, seed=0) for method in args.methods]


def finish_part(p, part, plans, args):
    """Rows of one part from its plans; for ``methods``, then the warm latency of
    batched-lns. Returns ``{method: row}`` and ``{method: plan}``."""
    names = ["miqp"] if part == "miqp" else list(args.methods)
    rows = {}
    for name, pl in zip(names, plans):
        rows[name] = _row(pl, "incumbents" if name == "miqp" else "history")
        print(f"  {name:12s} {pl.status:11s} {pl.objective} {pl.runtime_s:.1f} s", flush=True)
    if part == "methods" and "batched-lns" in rows and args.warm_time > 0:
        # The warm latency needs the best known, which needs the MIQP; keep the raw run here
        # and score it when the cell is merged.
        rows["batched-lns"]["warm"] = warm_latency(p, args.warm_time)
    return rows, dict(zip(names, plans))


def merge(rows):
    """Ratios and times to 1.01x best for one cell whose parts are all in ``rows``."""
    objs = [r["objective"] for r in rows.values() if r["objective"] is not None]
    best = min(objs) if objs else None
    for r in rows.values():
        r["ratio"] = None if (best is None or r["objective"] is None) else r["objective"] / best
    if best is not None:
        for name in ("batched-lns", "miqp"):
            if name in rows:
                rows[name]["time_to_1pct_s"] = first_time_below(rows[name]["history"],
                                                                1.01 * best)
    return best


def warm_latency(p, limit=30.0):
    """A further solve of the same problem (its shape compiled), for at most ``limit`` s: its
    history, scored against the best known once the cell is complete (the time to a plan
    within 5% of it)."""
    warm_up(p)  # here already, unless the first solve ran in a worker process
    t0 = time.perf_counter()
    pl = jaxlns.solve(p, method="batched-lns", time_limit=limit, certify=False)
    return dict(total_s=time.perf_counter() - t0, objective=pl.objective,
                history=pl.stats.get("history", []))


def score_warm(warm, best_known):
    return dict(total_s=warm["total_s"], objective=warm["objective"], best_known=best_known,
                time_to_5pct_s=first_time_below(warm["history"], 1.05 * best_known))


def cells_dir(tag):
    """Where the parts of each cell are saved: one folder per ``--tag``."""
    return OUT / ("planners_cells" + (f"_{tag}" if tag else ""))


def cell_file(cells, name, T, what):
    return cells / f"{name}-T{T}.{what}.json"


def run_cells(cells, parts, args):
    """Runs every missing part of every cell; each part is saved as it finishes, so an
    interrupted run resumes where it stopped (``--force`` reruns). The solves run on
    ``--workers`` processes or ``--ray`` (jaxlns.batch.run_tasks)."""
    folder = cells_dir(args.tag)
    folder.mkdir(parents=True, exist_ok=True)
    todo = []  # (problem, T, part) not saved yet
    for fam, T, seed in cells:
        p = generate(fam, seed, T=T)
        todo += [(p, T, part) for part in parts
                 if args.force or not cell_file(folder, p.name, T, part).exists()]
    tasks, owner = [], []  # the solves, and the part each belongs to
    for j, (p, _, part) in enumerate(todo):
        for task in part_tasks(p, part, args):
            tasks.append(task)
            owner.append(j)
    got: dict[int, dict[int, object]] = {}

    def save_part(i, plan):
        j = owner[i]
        got.setdefault(j, {})[i] = plan
        if len(got[j]) < owner.count(j):
            return
        p, T, part = todo[j]
        print(f"{p.name} T={T} ({p.n_regions} regions): {part}", flush=True)
        rows, plans = finish_part(p, part, [got[j][k] for k in sorted(got[j])], args)
        for method, pl in plans.items():
            if pl.x is not None:
                pl.save(cell_file(folder, p.name, T, f"{method}.plan"))
        meta = dict(time_limit_s=args.time_limit, miqp_time_s=args.miqp_time,
                    date=time.strftime("%Y-%m-%d %H:%M"), machine=MACHINE,
                    workers=args.workers, ray=args.ray, load_avg=os.getloadavg())
        cell_file(folder, p.name, T, part).write_text(
            json.dumps(dict(meta=meta, rows=rows), indent=1, default=float))

    run_tasks(tasks, workers=args.workers, ray=args.ray, on_result=save_part)


def collect(cells, tag, methods=METHODS):
    """Merges the saved parts of each cell; a cell lacking a part is reported as missing."""
    folder = cells_dir(tag)
    results, missing = [], []
    for fam, T, seed in cells:
        p = generate(fam, seed, T=T)
        parts = {part: cell_file(folder, p.name, T, part) for part in ("methods", "miqp")}
        if not all(f.exists() for f in parts.values()):
            missing.append(f"{p.name}-T{T}")
            continue
        rows, meta = {}, {}
        for part in ("miqp", "methods"):
            d = json.loads(parts[part].read_text())
            rows.update(d["rows"])
            meta[part] = d["meta"]
        best = merge(rows)
        r = dict(problem=p.name, family=fam, T=T, seed=seed, regions=p.n_regions,
                 best_known=best, methods=rows, meta=meta)
        warm = rows["batched-lns"].pop("warm", None)
        if best is not None and warm is not None:
            r["warm_latency"] = score_warm(warm, best)
        results.append(r)
        plans, labels = [], []
        for method in ("miqp", *methods):
            f = cell_file(folder, p.name, T, f"{method}.plan")
            if f.exists():
                plans.append(jaxlns.load_plan(f))
                labels.append(method)
        save_figure(plot_problem(p, plans, labels=labels), OUT / f"planners_{p.name}-T{T}.png")
    return results, missing


def speedup_line(r):
    """batched-lns against SCIP on one cell: the time each took to reach 1.01x best."""
    tb = r["methods"]["batched-lns"].get("time_to_1pct_s")
    ts = r["methods"]["miqp"].get("time_to_1pct_s")
    if tb is None:
        return "batched-lns never within 1.01x best"
    if ts is None:
        miqp_s = r["methods"]["miqp"]["runtime_s"]
        return f"SCIP never within 1.01x best in {miqp_s:.0f} s: > {miqp_s / tb:.0f}x"
    return f"SCIP {ts:.1f} s vs batched-lns {tb:.1f} s: {ts / tb:.1f}x"


def report(results, missing, args):
    meta = {"machine": MACHINE, "time_limit_s": args.time_limit,
            "miqp_time_s": args.miqp_time, "date": time.strftime("%Y-%m-%d"),
            "missing_cells": missing}
    stem = "planners" + (f"_{args.tag}" if args.tag else "")
    (OUT / f"{stem}.json").write_text(json.dumps({"meta": meta, "results": results},
                                                 indent=1, default=float))
    lines = [f"Machine: {MACHINE}; methods {args.time_limit:g} s, MIQP "
             f"{args.miqp_time:g} s. Best known = the best objective any method found.", "",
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
    lines += ["", "Methods per cell: how often each found the best known (ratio <= 1.001) "
              "and its median ratio.", "", "| method | best known | median ratio |",
              "|---|---|---|"]
    for name in ("miqp", *args.methods):
        ratios = [r["methods"][name]["ratio"] for r in results]
        finite = [x if x is not None else np.inf for x in ratios]
        wins = sum(x <= 1.001 for x in finite)
        med = float(np.median(finite)) if finite else np.nan
        lines.append(f"| {name} | {wins}/{len(finite)} | {med:.3f} |")
    lines += ["", "batched-lns against SCIP, time to 1.01x best (the issue's target is a "
              "ratio >= 20 on average and hard at T=100):", ""]
    for r in results:
        lines.append(f"- {r['problem']} T={r['T']}: {speedup_line(r)}")
    lines.append("")
    for r in results:
        if "warm_latency" in r:
            w = r["warm_latency"]
            t5 = "never" if w["time_to_5pct_s"] is None else f"{w['time_to_5pct_s']:.2f} s"
            lines.append(f"- warm latency {r['problem']} T={r['T']}: within 5% of best after "
                         f"{t5} (converged search, whole call: {w['total_s']:.2f} s)")
    if missing:
        lines += ["", "Cells not yet run: " + ", ".join(missing)]
    (OUT / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--families", nargs="+", default=["average", "hard"])
    ap.add_argument("--T", type=int, nargs="+", default=[100])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--miqp-time", type=float, default=300.0)
    ap.add_argument("--part", choices=["all", "methods", "miqp", "none"], default="all",
                    help="which part of each cell to run (none: only merge what is saved); "
                    "two miqp runs on disjoint cells can share the 2 cores, SCIP being "
                    "single-threaded, but methods must run alone to time them fairly")
    ap.add_argument("--force", action="store_true", help="rerun parts already saved")
    ap.add_argument("--tag", default="", help="suffix of the result files (planners_TAG.*)")
    ap.add_argument("--quick", action="store_true", help="simple+average, T=50, 1 seed, "
                    "10 s per method, MIQP 60 s")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                    help="the jaxlns planners of the grid (default all three)")
    ap.add_argument("--warm-time", type=float, default=30.0, help="time limit of the warm "
                    "batched-lns solve of each cell (0: none)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes for the solves "
                    "(default 1: one after another, each timed alone)")
    ap.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                    help="the solves as Ray tasks (one CPU each) on the cluster at ADDRESS; "
                    "alone: a local Ray instance")
    args = ap.parse_args()
    if args.quick:
        args.families, args.T, args.seeds = ["simple", "average"], [50], [0]
        args.time_limit, args.miqp_time = 10.0, 60.0
    OUT.mkdir(exist_ok=True)
    if args.workers != 1 or args.ray:  # the workers and the warm latency share one cache
        for k, v in compilation_cache_env().items():
            os.environ.setdefault(k, v)
    cells = [(fam, T, seed) for fam in args.families for T in args.T for seed in args.seeds]
    parts = {"all": ["methods", "miqp"], "methods": ["methods"], "miqp": ["miqp"],
             "none": []}[args.part]
    run_cells(cells, parts, args)
    report(*collect(cells, args.tag, args.methods), args)


if __name__ == "__main__":
    main()

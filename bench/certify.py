"""Bounds and proofs (issue 20): the relaxation bound of :mod:`jaxlns.bound` and ``--method bnb``
beside SCIP, on the planners' grid.

For every problem: the sound bound (``jaxlns.bound.lower_bound``: its time and value); SCIP's
dual bound after the same time (``jaxlns.miqp.solve_miqp`` with that limit, at least 2 s, its
child process and model building included); SCIP's bound after 300 s, read from the planners
grid (``bench/results/planners_grid.json``, same machine); and bnb with ``--bnb-time`` (its
status, bound, time to the proof, nodes, and the time of its first batched call, which holds the
compilation of a new shape). On the problems SCIP proves in 300 s the proof times are compared.

    python bench/certify.py [--families simple average hard] [--T 50 100 200] [--seeds 0 1 2]
                            [--bnb-time 300] [--tag TAG]

Each problem's row is saved under bench/results/certify_cells/ as it finishes (a long grid
resumes where it stopped); the merge writes bench/results/certify[_TAG].json and .md and the
gap figure bench/results/certify[_TAG]_gaps.png.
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
from jaxlns import bound
from jaxlns.envs import generate
from jaxlns.miqp import solve_miqp
from jaxlns.plan import relative_gap

HERE = Path(__file__).parent
OUT = HERE / "results"
MACHINE = f"{platform.machine()}, {os.cpu_count()} cores, jax CPU float64"


def grid_rows() -> dict:
    """The planners grid's rows by (family, seed, T): SCIP's 300 s result and the best known."""
    d = json.loads((OUT / "planners_grid.json").read_text())
    return {(r["family"], r["seed"], r["T"]): r for r in d["results"]}


def cell(fam: str, seed: int, T: int, args, grid: dict, old: dict | None = None) -> dict:
    """One problem's row; ``old``: a saved row whose SCIP runs are kept (``--redo-bnb``)."""
    p = generate(fam, seed=seed, T=T)
    g = grid.get((fam, seed, T))
    best = g["best_known"] if g else None
    scip300 = g["methods"]["miqp"] if g else None
    b = bound.lower_bound(p)
    t_scip = max(2.0, b.runtime_s)
    # where SCIP proved the optimum in the grid, its proof is timed again here, in the same
    # run as bnb (the machine's load is then the same for both)
    proof = None
    if old is not None:
        same, proof = old["scip_same_time"], old.get("scip_proof")
    else:
        s = solve_miqp(p, time_limit=t_scip)
        same = dict(time_limit_s=t_scip, lower_bound=s.lower_bound, status=s.status)
    if old is None and scip300 is not None and scip300["status"] == "optimal":
        m = solve_miqp(p, time_limit=300.0)
        proof = dict(status=m.status, runtime_s=m.runtime_s, lower_bound=m.lower_bound,
                     objective=m.objective)
    plan = jaxlns.solve(p, "bnb", time_limit=args.bnb_time)
    if best is None or (plan.objective is not None and plan.objective < best):
        best = plan.objective
    row = dict(problem=f"{fam}-s{seed}", family=fam, seed=seed, T=T, regions=p.n_regions,
               best_known=best,
               bound=dict(lower_bound=b.lower_bound, runtime_s=b.runtime_s, status=b.status,
                          vertices=b.vertices, edges=b.edges),
               scip_same_time=same,
               scip_proof=proof,
               scip_300=None if scip300 is None else dict(
                   lower_bound=scip300["lower_bound"], status=scip300["status"],
                   runtime_s=scip300["runtime_s"]),
               bnb=dict(status=plan.status, objective=plan.objective,
                        lower_bound=plan.lower_bound, runtime_s=plan.runtime_s,
                        **{k: plan.stats.get(k) for k in (
                            "nodes", "open_nodes", "batches", "vocabulary",
                            "bounds_by_clarabel", "incumbent_s", "compile_s", "compile_wait_s",
                            "improved", "stopped_by_time_limit")}))
    for key in ("bound", "scip_same_time", "scip_300", "bnb"):
        r = row[key]
        if r is not None:
            lb = r.get("lower_bound")
            r["gap"] = None if lb is None or best is None else relative_gap(best, lb)
    return row


def table(rows: list[dict]) -> str:
    out = ["| problem | T | best known | bound (s) | gap | SCIP, same time: gap | SCIP 300 s: "
           "gap (proof here) | bnb: status, gap | bnb: time (s), nodes | of which waiting for "
           "the compilation (s) |",
           "|---|---|---|---|---|---|---|---|---|---|"]

    def pct(g):
        return "—" if g is None else f"{100 * g:.1f}%"

    for r in rows:
        s3, sp = r["scip_300"], r.get("scip_proof")
        s3s = "—" if s3 is None else pct(s3["gap"]) + (
            f" (proof {sp['runtime_s']:.1f} s)" if sp and sp["status"] == "optimal" else "")
        bn = r["bnb"]
        out.append(
            f"| {r['problem']} | {r['T']} | {r['best_known']:.5g} | "
            f"{r['bound']['lower_bound']:.4g} ({r['bound']['runtime_s']:.2f}) | "
            f"{pct(r['bound']['gap'])} | {pct(r['scip_same_time']['gap'])} | {s3s} | "
            f"{bn['status']}, {pct(bn['gap'])} | {bn['runtime_s']:.1f}, {bn['nodes']} | "
            f"{bn['compile_wait_s']:.1f} |")
    return "\n".join(out)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"{r['problem']} T{r['T']}" for r in rows]
    x = np.arange(len(rows))

    def gaps(key):
        return [100 * (r[key]["gap"] if r[key] and r[key]["gap"] is not None else 1.0)
                for r in rows]

    fig, ax = plt.subplots(figsize=(max(8, 0.45 * len(rows)), 4.2))
    w = 0.27
    ax.bar(x - w, gaps("bound"), w, label="relaxation bound (jaxlns bound)", color="#bbbbbb")
    ax.bar(x, gaps("scip_300"), w, label="SCIP, 300 s", color="#4477aa")
    ax.bar(x + w, gaps("bnb"), w, label="bnb", color="#cc3311")
    for off, key, color in ((0, "scip_300", "#4477aa"), (w, "bnb", "#cc3311")):
        done = [i for i, g in enumerate(gaps(key)) if g <= 0.01]
        ax.plot(x[done] + off, np.full(len(done), 2.5), "v", color=color, ms=5,
                label=f"{'SCIP' if key == 'scip_300' else 'bnb'}: proven optimal")
    ax.set_xticks(x, names, rotation=70, ha="right", fontsize=7)
    ax.set_ylabel("gap to the best known plan (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("Lower bounds: gap per problem (0 = proven optimal)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", nargs="+", default=["simple", "average", "hard"])
    ap.add_argument("--T", nargs="+", type=int, default=[50, 100, 200])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--bnb-time", type=float, default=300.0)
    ap.add_argument("--tag", default="")
    ap.add_argument("--redo-bnb", action="store_true",
                    help="recompute the bound and bnb of every saved row, keeping its SCIP runs")
    args = ap.parse_args()
    cells = OUT / "certify_cells"
    cells.mkdir(parents=True, exist_ok=True)
    grid = grid_rows()
    rows = []
    for T in args.T:
        for fam in args.families:
            for seed in args.seeds:
                f = cells / f"{fam}-s{seed}-T{T}.json"
                old = json.loads(f.read_text()) if f.exists() else None
                if old is not None and not args.redo_bnb:
                    rows.append(old)
                    continue
                t0 = time.perf_counter()
                row = cell(fam, seed, T, args, grid, old)
                f.write_text(json.dumps(row, indent=1))
                rows.append(row)
                print(f"{fam}-s{seed} T={T}: bnb {row['bnb']['status']} in "
                      f"{row['bnb']['runtime_s']:.1f} s ({time.perf_counter() - t0:.0f} s)",
                      flush=True)
    tag = f"_{args.tag}" if args.tag else ""
    def med(xs):
        return float(np.median(xs)) if xs else None

    def optimal(r, key):
        return r.get(key) is not None and r[key]["status"] == "optimal"

    # SCIP's proofs timed in this run (same load as bnb), and in the grid's run
    here = [r for r in rows if optimal(r, "scip_proof")]
    grid_proved = [r for r in rows if optimal(r, "scip_300")]
    summary = dict(
        scip_proved_in_grid=len(grid_proved),
        bnb_proved_of_those=sum(optimal(r, "bnb") for r in grid_proved),
        scip_proved_here=len(here),
        median_speedup_vs_scip_here=med([r["scip_proof"]["runtime_s"] / r["bnb"]["runtime_s"]
                                         for r in here if optimal(r, "bnb")]),
        median_speedup_vs_scip_grid=med([r["scip_300"]["runtime_s"] / r["bnb"]["runtime_s"]
                                         for r in grid_proved if optimal(r, "bnb")]),
        bnb_proved=sum(optimal(r, "bnb") for r in rows),
        bnb_proved_where_scip_did_not=sum(optimal(r, "bnb") and not optimal(r, "scip_300")
                                          for r in rows),
        bound_max_s=max(r["bound"]["runtime_s"] for r in rows),
    )
    meta = dict(machine=MACHINE, date=time.strftime("%Y-%m-%d"), bnb_time_s=args.bnb_time,
                scip_300_from="bench/results/planners_grid.json", summary=summary)
    (OUT / f"certify{tag}.json").write_text(json.dumps(dict(meta=meta, results=rows), indent=1))
    (OUT / f"certify{tag}.md").write_text(table(rows) + "\n")
    figure(rows, OUT / f"certify{tag}_gaps.png")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()

"""Accuracy of the batched QP solver against Clarabel, and what the refactorization costs.

For every family x seed x T x safety mode, ``--B`` test assignments
(:func:`jaxlns.graph.random_assignments`: region paths with default and random switch times,
random jumps) are solved by Clarabel (one by one) and by ``solve_fixed_batch`` with each
``--refactor`` setting (0: rank-one updates only). Counted per setting: assignments Clarabel
solves that the batch leaves unsettled (not converged), wrong optima claimed (converged but
off by more than 1e-4 relative), feasibility claimed where Clarabel proves infeasibility; and
the batch time (fastest of ``--reps``, settings alternated in one process, compile apart).
Writes bench/results/qp_accuracy.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from jaxlns import envs, graph
from jaxlns.qp.batched import solve_fixed_batch
from jaxlns.qp.reference import solve_fixed

OUT = Path(__file__).parent / "results"
REL = 1e-4


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", nargs="+", default=["simple", "average", "hard"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--T", type=int, nargs="+", default=[30, 60])
    ap.add_argument("--safety", nargs="+", default=["segment", "waypoint"])
    ap.add_argument("--B", type=int, default=128)
    ap.add_argument("--refactor", type=int, nargs="+", default=[0, 4])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=str(OUT / "qp_accuracy.json"))
    args = ap.parse_args()

    rows = []
    for fam in args.families:
        for seed in args.seeds:
            for T in args.T:
                for safety in args.safety:
                    p = envs.generate(fam, seed, T=T)
                    if safety != p.safety:
                        p = p.replace(safety=safety)
                    S = graph.random_assignments(p, np.random.default_rng(seed), args.B)
                    refs = [solve_fixed(p, s) for s in S]
                    row = dict(problem=p.name, T=T, safety=safety,
                               clarabel_optimal=sum(r.status == "optimal" for r in refs),
                               clarabel_infeasible=sum(r.status == "infeasible" for r in refs),
                               settings={})
                    for r in args.refactor:
                        solve_fixed_batch(p, S, refactor=r)  # compile
                    times = {r: [] for r in args.refactor}
                    for _ in range(args.reps):  # alternated: the machine's noise hits both
                        for r in args.refactor:
                            t0 = time.perf_counter()
                            res = solve_fixed_batch(p, S, refactor=r)
                            times[r].append(time.perf_counter() - t0)
                    for r in args.refactor:
                        res = solve_fixed_batch(p, S, refactor=r)
                        unsettled = wrong = false_feasible = 0
                        for i, ref in enumerate(refs):
                            if ref.status == "optimal":
                                unsettled += not res.converged[i]
                                wrong += bool(res.converged[i] and abs(
                                    res.objective[i] - ref.objective) > REL * ref.objective)
                            elif ref.status == "infeasible":
                                false_feasible += bool(res.feasible[i])
                        row["settings"][str(r)] = dict(
                            unsettled=unsettled, wrong=wrong, false_feasible=false_feasible,
                            seconds=min(times[r]), max_iterations=int(res.iterations.max()))
                    rows.append(row)
                    print(p.name, T, safety, row["clarabel_optimal"],
                          {r: (v["unsettled"], v["wrong"], v["false_feasible"],
                               round(v["seconds"], 4)) for r, v in row["settings"].items()},
                          flush=True)

    summary = {}
    for r in map(str, args.refactor):
        summary[r] = dict(
            unsettled=sum(x["settings"][r]["unsettled"] for x in rows),
            wrong=sum(x["settings"][r]["wrong"] for x in rows),
            false_feasible=sum(x["settings"][r]["false_feasible"] for x in rows),
            seconds=sum(x["settings"][r]["seconds"] for x in rows))
    base = str(args.refactor[0])
    for r in summary:
        summary[r]["time_ratio_to_" + base] = summary[r]["seconds"] / summary[base]["seconds"]
    out = dict(machine=f"{platform.machine()}, {platform.processor() or 'cpu'}, 2-core VM",
               args=vars(args), clarabel_optimal=sum(x["clarabel_optimal"] for x in rows),
               summary=summary, rows=rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(dict(clarabel_optimal=out["clarabel_optimal"], summary=summary), indent=1))


if __name__ == "__main__":
    main()

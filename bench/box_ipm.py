"""The interior-point solver of box-region QPs (jaxlns.qp.ipm) against Clarabel on the QPs
batched-lns's search makes on long routes of a Moving AI maze.

    python bench/box_ipm.py [--map maze-128-128-2] [--queries 0 1 2] [--n 256] [--batch 32]

For each query (bench/maps.py's seeded queries of the map): a plan from a short batched-lns
run (Clarabel only), then ``--n`` of the search's switch moves from it (slack moves and
pressed shifts of steps 1 and 4, feasible and infeasible), solved by the interior-point solver
in batches of ``--batch`` (its compilation timed apart) and the first 32 by Clarabel one at a
time. Reports ms per QP of each and their ratio (same run), the iteration histogram, and
whether the two agree on feasibility and objective (rel. 1e-6). ``--short``: also the
``average`` family (boxes) at T = 200 on bench/qp_batch.py's assignments, the interior-point
solver at ``--batch`` against the active-set batched solver at B = 1024 (where its rate is
near its best) and Clarabel: where routes are short, which is faster. Writes
bench/results/box_ipm.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
OUT = HERE / "results"


def main() -> None:
    from maps import machine, seeded_queries

    import jaxlns
    from jaxlns.assignment import from_regions, to_regions
    from jaxlns.lns.candidates import CandidateSearch
    from jaxlns.qp.ipm import BoxSolver
    from jaxlns.qp.reference import solve_fixed

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maze-128-128-2")
    ap.add_argument("--queries", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--short", action="store_true")
    ap.add_argument("--maps-dir", default=str(HERE.parent.parent / "shared" / "maps"))
    args = ap.parse_args()
    rows = []
    for k, p in zip(args.queries, seeded_queries(args.map, args.maps_dir, args.queries)):
        rng = np.random.default_rng(k)
        plan = jaxlns.solve(p, time_limit=5, seed=0, certify=False, box_ipm=False)
        finder = CandidateSearch(p, 32, rng, {}, time_limit=None, box_ipm=False)
        c = from_regions(plan.regions)
        mv = finder.slack_moves(c, plan.x) + finder.pressed_shifts(c, plan.x, 1) \
            + finder.pressed_shifts(c, plan.x, 4)
        pick = rng.choice(len(mv), size=min(args.n, len(mv)), replace=False)
        cands = np.array([to_regions(p, mv[i]) for i in pick])
        n_ref = min(32, len(cands))
        t = time.perf_counter()
        ref = [solve_fixed(p, a) for a in cands[:n_ref]]
        clarabel_ms = 1e3 * (time.perf_counter() - t) / n_ref
        solver = BoxSolver(p, batch=args.batch)
        t = time.perf_counter()
        solver.solve(cands[:1])
        compile_s = time.perf_counter() - t
        t = time.perf_counter()
        res = solver.solve(cands)
        ipm_ms = 1e3 * (time.perf_counter() - t) / len(cands)
        feas = [r.status == "optimal" for r in ref]
        agree = bool(np.array_equal(res.feasible[:n_ref], feas))
        rel = [abs(res.objective[i] - ref[i].objective) / ref[i].objective
               for i in range(n_ref) if feas[i] and res.feasible[i]]
        row = {"query": p.name, "T": p.T, "route_regions": p.extra["route"]["regions"],
               "candidates": len(cands), "feasible": int(res.feasible.sum()),
               "ipm_ms_per_qp": ipm_ms, "clarabel_ms_per_qp": clarabel_ms,
               "ratio": clarabel_ms / ipm_ms, "compile_s": compile_s,
               "iterations": np.bincount(res.iterations).tolist(),
               "feasibility_agrees": agree, "max_rel_objective_diff": max(rel) if rel else None}
        rows.append(row)
        print(json.dumps(row), flush=True)
    short = _short(args.batch) if args.short else None
    doc = {"command": "python bench/box_ipm.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for k, v in vars(args).items() if k != "maps_dir"),
        "machine": machine(), "date": time.strftime("%Y-%m-%d"), "batch": args.batch,
        "rows": rows, "short": short}
    OUT.mkdir(exist_ok=True)
    (OUT / "box_ipm.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")


def _short(batch: int, T: int = 200, n: int = 1024) -> dict:
    from qp_batch import assignments

    from jaxlns import envs
    from jaxlns.qp.batched import solve_fixed_batch
    from jaxlns.qp.ipm import BoxSolver
    from jaxlns.qp.reference import solve_fixed

    p = envs.generate("average", 0, T)
    a = assignments(p, n, np.random.default_rng(0))
    t = time.perf_counter()
    ref = [solve_fixed(p, r) for r in a[:32]]
    clarabel_ms = 1e3 * (time.perf_counter() - t) / 32
    solver = BoxSolver(p, batch=batch)
    solver.solve(a[:1])
    t = time.perf_counter()
    res = solver.solve(a)
    ipm_ms = 1e3 * (time.perf_counter() - t) / n
    solve_fixed_batch(p, a)  # compile
    t = time.perf_counter()
    act = solve_fixed_batch(p, a)
    active_ms = 1e3 * (time.perf_counter() - t) / n
    feas = np.array([r.status == "optimal" for r in ref])
    row = {"problem": p.name, "T": T, "B": n, "ipm_ms_per_qp": ipm_ms,
           "active_set_ms_per_qp": active_ms, "clarabel_ms_per_qp": clarabel_ms,
           "ipm_feasible": int(res.feasible.sum()),
           "active_set_feasible": int(np.asarray(act.feasible).sum()),
           "ipm_agrees_with_clarabel": bool(np.array_equal(res.feasible[:32], feas))}
    print(json.dumps(row), flush=True)
    return row


if __name__ == "__main__":
    main()

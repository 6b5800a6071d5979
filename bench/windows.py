"""Window moves (jaxlns.lns.windows) against full QPs on the long routes of a Moving AI maze.

    python bench/windows.py [--map maze-128-128-2] [--queries 0 1 2] [--windows 24 32 48 64]

For each query (bench/maps.py's seeded queries of the map): a plan from a 5 s batched-lns run,
its assignment's optimum (Clarabel) the base, then every switch of its route shifted by +-1 and +-2
(the first ``--n`` such moves), each solved whole by the interior-point solver
(jaxlns.qp.ipm, batches of 32) and on a window of each size around its change, its ends held
at the plan's trajectory. Reports ms per QP of each (same run), how many windows are
feasible where the whole QP is, how many bound the whole QP's optimum from above (all must:
a window's trajectory joined to the plan is a trajectory of the move), and the median share
of an improving move's gain that its window finds. Writes bench/results/windows.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
OUT = HERE / "results"


def _timed(f, *args):
    f(*args)  # compiled (and warm) first
    t = time.perf_counter()
    out = f(*args)
    return out, time.perf_counter() - t


def main() -> None:
    from maps import machine, seeded_queries

    import jaxlns
    from jaxlns.assignment import Candidate, from_regions, to_regions
    from jaxlns.lns.windows import energy, window_start
    from jaxlns.qp.ipm import BoxSolver
    from jaxlns.qp.reference import solve_fixed

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", default="maze-128-128-2")
    ap.add_argument("--queries", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--windows", type=int, nargs="+", default=[24, 32, 48, 64])
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--maps-dir", default=str(HERE.parent.parent / "shared" / "maps"))
    args = ap.parse_args()
    rows = []
    for k, p in zip(args.queries, seeded_queries(args.map, args.maps_dir, args.queries)):
        plan = jaxlns.solve(p, time_limit=5, seed=0, certify=False)
        a0 = np.asarray(plan.regions)
        base = solve_fixed(p, a0)  # the assignment's optimum, whatever the search ended on
        x, u = np.asarray(base.x), np.asarray(base.u)
        c = from_regions(a0)
        sw = np.array(c.sw)
        cands = []
        for j in range(len(sw)):
            for d in (-1, 1, -2, 2):
                s = sw.copy()
                s[j] += d
                if np.all(np.diff(np.r_[0, s, p.n_assign]) > 0):
                    cands.append(to_regions(p, Candidate(c.path, tuple(int(v) for v in s))))
        cands = np.array(cands[: args.n])
        solver = BoxSolver(p, batch=32)
        full, full_s = _timed(solver.solve, cands)
        e = energy(p, u)
        e0 = float(e.sum())
        true = np.where(full.feasible, full.objective, np.inf)
        improving = true < e0 * (1 - 1e-9)
        row = {"query": k, "T": p.T, "route_regions": len(c.path), "moves": len(cands),
               "base_objective": e0, "full_ms_per_qp": 1e3 * full_s / len(cands),
               "full_feasible": int(full.feasible.sum()), "improving": int(improving.sum()),
               "windows": []}
        for W in args.windows:
            # centred on the change (a shift of one switch fits every size's margin)
            t0s = np.array([window_start(p, np.flatnonzero(a != a0), W, margin=W // 4)
                            for a in cands])
            ends = t0s + W - 1
            n_win = W - 1 if p.safety == "segment" else W
            regs = np.array([a[t : t + n_win] for a, t in zip(cands, t0s)])
            win, win_s = _timed(solver.solve_windows, regs, np.c_[x[t0s], u[t0s]],
                                np.c_[x[ends], u[ends]])
            est = np.where(win.feasible, e0 - (np.array([e[t : t + W].sum() for t in t0s])
                                               - win.objective), np.inf)
            share = (e0 - est[improving]) / (e0 - true[improving])
            row["windows"].append({
                "W": W, "ms_per_qp": 1e3 * win_s / len(cands),
                "speedup": full_s / win_s,
                "feasible": int(win.feasible.sum()),
                "feasible_where_full_is": int((win.feasible & full.feasible).sum()),
                "below_full_optimum": int(np.sum(est < true * (1 - 1e-7))),
                "improving_found": int(np.sum(est < e0 * (1 - 1e-9))),
                "median_gain_share": float(np.median(share)) if len(share) else None,
            })
            print(f"q{k} T={p.T} W={W}: {1e3 * win_s / len(cands):.2f} ms/QP against "
                  f"{1e3 * full_s / len(cands):.2f} whole ({full_s / win_s:.1f}x), "
                  f"improving {row['windows'][-1]['improving_found']}/{improving.sum()}, "
                  f"gain share {row['windows'][-1]['median_gain_share']}", flush=True)
        rows.append(row)
    out = {"command": "python bench/windows.py " + " ".join(
               f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
               for k, v in vars(args).items() if k != "maps_dir"),
           "machine": machine(), "date": time.strftime("%Y-%m-%d"), "map": args.map,
           "queries": rows}
    OUT.mkdir(exist_ok=True)
    (OUT / "windows.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""The batched QP on box regions (``BatchOptions.box_terms``): one term per constraint against
the general layout of d terms, on the same QPs of imported maps, and Clarabel on a sample of
them.

For each map (``--maps``; files in ``--maps-dir``, default the tests' copies) and its first
query (bench/maps.py's: the map's ``.scen`` file where it has one, else a random pair of
cells), at ``--T`` (default 200): ``--B`` (default 4096) region paths of the overlap graph
with default and random switch times (bench/qp_batch.py's), each layout compiled once and then
timed in ``--reps`` alternated calls (default 3; the fastest is reported), Clarabel solving
``--clarabel-sample`` of the same QPs one by one from prebuilt matrices in the same run. The
two layouts must agree: the rows both converged within their duality gaps, the same rows
feasible.

    python bench/box_terms.py [--maps room-32-32-4 random-32-32-10] [--T 200] [--B 4096]

Writes ``bench/results/box_terms.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import maps as mapbench  # noqa: E402  bench/maps.py: the maps and their queries
import qp_batch  # noqa: E402  bench/qp_batch.py: the assignments

OUT = HERE / "results"


def one_map(name: str, args) -> dict:
    from jaxlns.maps import import_map, query
    from jaxlns.qp.batched import BatchSolver
    from jaxlns.qp.reference import build_qp, solve_built

    file, radius = mapbench.MAPS[name]
    m = import_map(Path(args.maps_dir) / file, robot_radius=radius)
    q, _ = mapbench._queries(m, name, 1, Path(args.maps_dir))[0]
    d = q.dim
    p = query(m, q.x0[:d], q.xf[:d], T=args.T, name=q.name)
    S = qp_batch.assignments(p, args.B, np.random.default_rng(args.T))
    solvers, first, times, res = {}, {}, {"box": [], "general": []}, {}
    for lay, box in (("box", True), ("general", False)):
        solvers[lay] = BatchSolver(p, args.B, box_terms=box)
        t0 = time.perf_counter()
        solvers[lay].solve(S)
        first[lay] = time.perf_counter() - t0
    for _ in range(args.reps):  # alternated: the machine's load falls on both alike
        for lay in ("box", "general"):
            t0 = time.perf_counter()
            res[lay] = solvers[lay].solve(S)
            times[lay].append(time.perf_counter() - t0)
    ns = min(args.clarabel_sample, len(S))
    built = [build_qp(p, s) for s in S[:ns]]
    cl = ns / sum(solve_built(b).solve_time for b in built)
    a, b = res["box"], res["general"]
    both = a.converged & b.converged
    agree = np.abs(a.objective[both] - b.objective[both]) <= (
        a.gap[both] + b.gap[both] + 1e-9 * (1 + np.abs(a.objective[both])))
    row = dict(map=name, regions=p.n_regions, T=p.T, B=args.B, query=p.name,
               terms={lay: int(s.data.term_coef.shape[-1]) for lay, s in solvers.items()},
               first_s=first, times=times, clarabel_qps=cl,
               feasible=int(a.feasible.sum()), same_feasible=bool(np.array_equal(
                   a.feasible, b.feasible)), both_converged=int(both.sum()),
               agree=int(agree.sum()))
    for lay in ("box", "general"):
        row[f"{lay}_qps"] = args.B / min(times[lay])
        row[f"{lay}_ratio"] = row[f"{lay}_qps"] / cl
    row["speedup"] = row["box_qps"] / row["general_qps"]
    print(f"{name}: {p.n_regions} boxes, T={p.T}, B={args.B}: box {row['box_qps']:.0f} QP/s "
          f"({row['box_ratio']:.1f}x Clarabel), general {row['general_qps']:.0f} "
          f"({row['general_ratio']:.1f}x), {row['speedup']:.2f}x; Clarabel {cl:.1f} QP/s; "
          f"agree {row['agree']}/{row['both_converged']}, feasible {row['feasible']}",
          flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", nargs="+", default=["room-32-32-4", "random-32-32-10"],
                    choices=sorted(mapbench.MAPS))
    ap.add_argument("--maps-dir", default=str(HERE.parent / "tests" / "data" / "maps"))
    ap.add_argument("--T", type=int, default=200)
    ap.add_argument("--B", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--clarabel-sample", type=int, default=100)
    ap.add_argument("--out", default=str(OUT / "box_terms.json"))
    args = ap.parse_args()
    load = os.getloadavg()
    rows = [one_map(n, args) for n in args.maps]
    doc = dict(benchmark="box_terms", machine=dict(cpu=mapbench.machine(),
                                                   cores=os.cpu_count(),
                                                   python=platform.python_version()),
               date=time.strftime("%Y-%m-%d"), load_before=load, load_after=os.getloadavg(),
               rows=rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print("wrote", args.out)


if __name__ == "__main__":
    main()

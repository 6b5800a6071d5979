"""Which MIQP formulation should be the default? SCIP on the same problems with each
formulation (hull / big-M) and with or without the region-transition constraints.

    python bench/miqp_formulations.py [--time-limit 120] [--quick]

Writes bench/results/miqp_formulations.json: per (problem, variant) status, objective, bound,
gap and wall time (child-process start-up included, as a user sees it).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from jaxlns.miqp import solve_miqp
from jaxlns.problem import load_problem

HERE = Path(__file__).parent
DATA = HERE.parent / "tests" / "data"

VARIANTS = [("hull", True), ("hull", False), ("bigm", True), ("bigm", False)]


def problems(quick: bool):
    out = [(n, load_problem(DATA / f"{n}.json"))
           for n in ("simple4-T30", "cross6-T30", "cross6-T30-waypoint")]
    if not quick:
        from jaxlns.envs import generate

        out += [("simple-s0-T50", generate("simple", 0, T=50)),
                ("average-s0-T40", generate("average", 0, T=40)),
                ("average-s1-T40", generate("average", 1, T=40))]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--time-limit", type=float, default=120.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", default=None,
                    help="rerun just these problems; other rows of the JSON are kept")
    args = ap.parse_args()
    out = HERE / "results" / "miqp_formulations.json"
    rows = []
    if args.only and out.exists():
        rows = [r for r in json.loads(out.read_text())["rows"] if r["problem"] not in args.only]
    for name, p in problems(args.quick):
        if args.only and name not in args.only:
            continue
        for form, trans in VARIANTS:
            if p.safety == "waypoint" and trans:
                continue  # a restriction of the problem there, not a cut
            t0 = time.perf_counter()
            r = solve_miqp(p, formulation=form, transitions=trans, time_limit=args.time_limit)
            row = dict(problem=name, regions=p.n_regions, T=p.T, safety=p.safety,
                       formulation=form, transitions=trans, status=r.status,
                       objective=r.objective, lower_bound=r.lower_bound, gap=r.gap,
                       wall_s=time.perf_counter() - t0, nodes=r.stats.get("nodes"))
            rows.append(row)
            print(json.dumps(row), flush=True)
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"machine": f"{platform.machine()} {platform.processor()} "
                               "2 cores", "time_limit_s": args.time_limit, "rows": rows},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

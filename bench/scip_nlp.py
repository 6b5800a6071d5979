"""Does SCIP's NLP path (Ipopt) crash on our MIQPs when called through cvxpy?

The issue reported heap corruption ("free(): invalid pointer") on 18-region, T=60 MIQPs with
SCIP's NLP enabled. This runs hard-family MIQPs through jaxlns.miqp (cvxpy -> SCIP, each in a
child process) with ``nlp/disable`` False and True and records crashes, statuses and bounds.

    python bench/scip_nlp.py [--seeds 0 1 2] [--T 60] [--time-limit 60]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from jaxlns.envs import generate
from jaxlns.miqp import solve_miqp

HERE = Path(__file__).parent


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--T", type=int, default=60)
    ap.add_argument("--time-limit", type=float, default=60.0)
    args = ap.parse_args()
    out = HERE / "results" / "scip_nlp.json"
    names = {f"hard-s{s}" for s in args.seeds}
    rows = []
    if out.exists():  # keep the rows of other seeds
        rows = [r for r in json.loads(out.read_text())["rows"] if r["problem"] not in names]
    for seed in args.seeds:
        p = generate("hard", seed, T=args.T)
        for disable in (False, True):
            t0 = time.perf_counter()
            r = solve_miqp(p, time_limit=args.time_limit,
                           solver_params={"nlp/disable": disable})
            row = dict(problem=p.name, regions=p.n_regions, T=p.T, nlp_disable=disable,
                       status=r.status, objective=r.objective, lower_bound=r.lower_bound,
                       error=r.stats.get("error"), wall_s=time.perf_counter() - t0)
            rows.append(row)
            print(json.dumps(row), flush=True)
    out.write_text(json.dumps({"machine": f"{platform.machine()} 2 cores", "rows": rows},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

"""bnb's proofs in a fresh process beside SCIP's: ``jaxlns solve --method bnb`` and ``--method
miqp`` (SCIP), each in a new process as a user runs them, on generated problems; bnb after one
untimed run of the same shape, so that JAX's persistent compilation cache holds its solvers
(as on a machine that has run bnb before). Records each process's wall time, the proof (status
``optimal``), and bnb's own phases from its stats: the first incumbent (batched-lns), the node
solver's compilation, the wait for it after the incumbent, and the search.

    python bench/bnb_fresh.py [--family average] [--seeds 11 12 13] [--T 40 60 80]
                              [--time-limit 120] [--tag TAG]

Writes ``bench/results/bnb_fresh[_TAG].json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "results"


def run(problem: Path, method: str, limit: float, out: Path) -> dict:
    cmd = [sys.executable, "-m", "jaxlns", "solve", str(problem), "--method", method,
           "--time-limit", str(limit), "--quiet", "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    plan = json.loads(out.read_text())
    st = plan.get("stats") or {}
    return {"wall_s": wall, "runtime_s": plan["runtime_s"], "status": plan["status"],
            "objective": plan["objective"], "lower_bound": plan["lower_bound"],
            "start_s": wall - plan["runtime_s"],
            **{k: st.get(k) for k in ("incumbent_s", "compile_s", "compile_wait_s", "nodes")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="average")
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    ap.add_argument("--T", type=int, nargs="+", default=[40, 60, 80])
    ap.add_argument("--time-limit", type=float, default=120.0)
    ap.add_argument("--tag", default=None)
    a = ap.parse_args()
    import jaxlns

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for T in a.T:
            for seed in a.seeds:
                p = Path(d) / f"{a.family}-s{seed}-T{T}.json"
                jaxlns.save_problem(jaxlns.generate(a.family, seed=seed, T=T), p)
                run(p, "bnb", a.time_limit, Path(d) / "warm.json")  # fills the cache
                bnb = run(p, "bnb", a.time_limit, Path(d) / "bnb.json")
                scip = run(p, "miqp", a.time_limit, Path(d) / "scip.json")
                row = {"problem": p.stem, "T": T, "bnb": bnb, "scip": scip,
                       "ratio": scip["wall_s"] / bnb["wall_s"]
                       if bnb["status"] == scip["status"] == "optimal" else None}
                rows.append(row)
                print(p.stem, f"bnb {bnb['status']} {bnb['wall_s']:.2f} s (start "
                      f"{bnb['start_s']:.2f}, incumbent {bnb['incumbent_s']}, compile wait "
                      f"{bnb['compile_wait_s']}), scip {scip['status']} {scip['wall_s']:.2f} s",
                      flush=True)
    proven = [r for r in rows if r["ratio"] is not None and r["scip"]["wall_s"] >= 4.0]
    out = {"benchmark": "bnb_fresh", "family": a.family, "time_limit_s": a.time_limit,
           "rows": rows, "proven_by_both_scip_ge_4s": len(proven),
           "median_ratio": float(np.median([r["ratio"] for r in proven])) if proven else None,
           "min_ratio": float(min(r["ratio"] for r in proven)) if proven else None,
           "machine": {"cpu": platform.processor() or platform.machine(),
                       "cores": len(os.sched_getaffinity(0)),
                       "python": platform.python_version()},
           "date": time.strftime("%Y-%m-%d")}
    OUT.mkdir(exist_ok=True)
    path = OUT / f"bnb_fresh{'_' + a.tag if a.tag else ''}.json"
    path.write_text(json.dumps(out, indent=1))
    print(f"median SCIP/bnb wall {out['median_ratio']}, min {out['min_ratio']} over "
          f"{len(proven)} problems SCIP proves in >= 4 s -> {path}")


if __name__ == "__main__":
    main()

"""Short CLI runs on shapes never compiled: does the background compilation pay? ``jaxlns
solve --method batched-lns --time-limit S`` in a fresh process with an empty persistent cache,
once with ``JAXLNS_COMPILE=always`` (compile beside Clarabel whatever the time limit) and
once with the default rule (a short run leaves the compilation to a detached child; the
child is off here, so nothing runs beside the next measurement). Alternated per problem.

With ``--cached`` the shape is in the persistent cache (``jaxlns compile`` first, untimed) and
the arms are ``always`` (load the batched solver beside Clarabel) and ``never`` (Clarabel
alone): what loading a cached shape buys at a short limit.

    python bench/short_runs.py [--family hard] [--seeds 0 1 2 3 4 5] [--T 50] [--time-limit 5]
                               [--with-child | --cached]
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

from jaxlns.qp import compile_cache

OUT = Path(__file__).parent / "results"


def solve(prob: Path, limit: float, mode: str, tmp: Path, child: bool = False,
          cache: Path | None = None) -> dict:
    cache = cache or Path(tempfile.mkdtemp(dir=tmp))  # empty: the shape is new
    env = dict(os.environ, JAXLNS_CACHE_DIR=str(cache), JAX_COMPILATION_CACHE_DIR=str(cache),
               JAXLNS_PRECOMPILE="1" if child else "0", JAXLNS_COMPILE=mode)
    out = tmp / "plan.json"
    subprocess.run([sys.executable, "-m", "jaxlns", "solve", str(prob), "--method",
                    "batched-lns", "--time-limit", str(limit), "--quiet", "--out", str(out)],
                   check=True, env=env, stdout=subprocess.DEVNULL)
    if child:  # let the detached child finish before the next measurement
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(cache)
        assert compile_cache.wait_for_child(900)
        del os.environ["JAX_COMPILATION_CACHE_DIR"]
    plan = json.loads(out.read_text())
    st = plan["stats"]
    return dict(objective=plan["objective"], runtime_s=plan["runtime_s"],
                qps=st["qps_evaluated"], qps_clarabel=st["qps_by_clarabel_while_compiling"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="hard")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(6)))
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--time-limit", type=float, default=5.0)
    ap.add_argument("--with-child", action="store_true",
                    help="the default arm with its detached compiling child on (as users run "
                         "it), waited for after each run")
    ap.add_argument("--cached", action="store_true",
                    help="the shape in the persistent cache: loading it (always) against "
                         "Clarabel alone (never)")
    args = ap.parse_args()
    arms = ("always", "never") if args.cached else ("always", "auto")
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i, seed in enumerate(args.seeds):
            prob = tmp / f"{args.family}-s{seed}.json"
            subprocess.run([sys.executable, "-m", "jaxlns", "generate", "--family",
                            args.family, "--seed", str(seed), "--T", str(args.T), "--out",
                            str(prob)], check=True, stdout=subprocess.DEVNULL)
            order = arms if i % 2 == 0 else arms[::-1]
            row = {"problem": prob.stem, "T": args.T}
            cache = None
            if args.cached:  # one cache per problem, filled ahead (untimed)
                cache = Path(tempfile.mkdtemp(dir=tmp))
                subprocess.run([sys.executable, "-m", "jaxlns", "compile", str(prob)], check=True,
                               stdout=subprocess.DEVNULL,
                               env=dict(os.environ, JAXLNS_CACHE_DIR=str(cache),
                                        JAX_COMPILATION_CACHE_DIR=str(cache)))
            for mode in order:
                row[mode] = solve(prob, args.time_limit, mode, tmp,
                                  child=args.with_child and mode == "auto", cache=cache)
            rows.append(row)
            a, b = row["always"], row[arms[1]]
            print(f"{prob.stem}: compile/load beside Clarabel {a['objective']:.4f} ({a['qps']} "
                  f"QPs, {a['qps_clarabel']} by Clarabel) | {arms[1]} {b['objective']:.4f} "
                  f"({b['qps']} QPs)", flush=True)
    ratio = [r[arms[1]]["objective"] / r["always"]["objective"] for r in rows]
    qps = [r[arms[1]]["qps"] / max(r["always"]["qps"], 1) for r in rows]
    summary = dict(arms=list(arms),
                   median_objective_ratio_default_to_compiling=float(np.median(ratio)),
                   better=sum(x < 1 - 1e-9 for x in ratio), worse=sum(x > 1 + 1e-9 for x in ratio),
                   median_qps_ratio=float(np.median(qps)))
    print(json.dumps(summary, indent=1))
    OUT.mkdir(exist_ok=True)
    tag = "_with_child" if args.with_child else "_cached" if args.cached else ""
    (OUT / f"short_runs_{args.family}_T{args.T}_{args.time_limit:g}s{tag}.json").write_text(
        json.dumps(dict(machine=f"{platform.machine()}, {os.cpu_count()}-core VM, JAX CPU",
                        date=time.strftime("%Y-%m-%d"),
                        time_limit=args.time_limit, summary=summary, rows=rows), indent=1))


if __name__ == "__main__":
    main()

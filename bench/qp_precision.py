"""The batched QP in float32 against float64 (issue 32, "mixed precision"): the whole solver
traced with ``jax_enable_x64`` off (every array float32) beside the default float64, on the
cells of bench/qp_batch.py (average seed 0, its assignments). Each arm runs in its own process
(x64 is process-wide); the fastest of 3 timed calls after the compiling one. Reports QP/s, the
share that pass the solver's own SPEC §1 check and converge, and the objectives' agreement
where both pass: float32 iterations pay only if they are much faster, since every answer they
give would need a float64 polish and check.

    python bench/qp_precision.py [--T 100 200] [--B 4096]

Writes ``bench/results/qp_precision.json``.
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


def arm(mode: str, T: int, B: int, out: str) -> None:
    """One arm in this process: ``mode`` "float32" or "float64"."""
    import jax

    import jaxlns
    from jaxlns.qp.batched import BatchOptions, prepare
    from jaxlns.qp.batched.solver import solve_jit

    sys.path.insert(0, str(Path(__file__).parent))
    from qp_batch import assignments

    if mode == "float32":
        jax.config.update("jax_enable_x64", False)  # after the package turned it on
    p = jaxlns.generate("average", seed=0, T=T)
    S = assignments(p, B, np.random.default_rng(0))
    data, st = prepare(p, BatchOptions())
    s = jax.device_put(np.ascontiguousarray(S.T.astype(np.int32)))
    t = time.perf_counter()
    jax.block_until_ready(solve_jit(data, st, s))
    compile_s = time.perf_counter() - t
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        r = jax.block_until_ready(solve_jit(data, st, s))
        best = min(best, time.perf_counter() - t)
    Path(out).write_text(json.dumps(dict(
        dtype=str(r.objective.dtype), compile_s=compile_s, call_s=best, qps=B / best,
        objective=np.asarray(r.objective, float).tolist(), valid=np.asarray(r.valid).tolist(),
        converged=np.asarray(r.converged).tolist())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, nargs="+", default=[100, 200])
    ap.add_argument("--B", type=int, nargs="+", default=[4096])
    ap.add_argument("--arm", nargs=4, help=argparse.SUPPRESS)  # mode T B out (the child)
    a = ap.parse_args()
    if a.arm:
        arm(a.arm[0], int(a.arm[1]), int(a.arm[2]), a.arm[3])
        return
    cells = []
    with tempfile.TemporaryDirectory() as d:
        for T in a.T:
            for B in a.B:
                res = {}
                for mode in ("float64", "float32"):
                    f = os.path.join(d, f"{mode}.json")
                    subprocess.run([sys.executable, __file__, "--arm", mode, str(T), str(B), f],
                                   check=True)
                    res[mode] = json.loads(Path(f).read_text())
                f64, f32 = res["float64"], res["float32"]
                o64, o32 = np.array(f64["objective"]), np.array(f32["objective"])
                v64, v32 = np.array(f64["valid"]), np.array(f32["valid"])
                both = v64 & v32
                rel = np.abs(o64[both] - o32[both]) / (1 + np.abs(o64[both]))
                cell = {"T": T, "B": B, "speedup_float32": f32["qps"] / f64["qps"],
                        "false_feasible_float32": int((v32 & ~v64).sum())}
                for mode, r in res.items():
                    cell[mode] = {"dtype": r["dtype"], "qps": r["qps"], "call_s": r["call_s"],
                                  "compile_s": r["compile_s"], "valid": int(sum(r["valid"])),
                                  "converged": int(sum(r["converged"]))}
                cell["max_rel_objective_diff_both_valid"] = float(rel.max()) if both.any() else None
                cells.append(cell)
                print(f"T={T} B={B}: float64 {f64['qps']:.0f} QP/s ({sum(f64['valid'])} valid), "
                      f"float32 {f32['qps']:.0f} QP/s ({sum(f32['valid'])} valid, "
                      f"{sum(f32['converged'])} converged): {cell['speedup_float32']:.2f}x",
                      flush=True)
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), platform.processor())
    OUT.mkdir(exist_ok=True)
    path = OUT / "qp_precision.json"
    path.write_text(json.dumps({"benchmark": "qp_precision", "cells": cells,
                                "machine": {"cpu": cpu, "cores": len(os.sched_getaffinity(0))},
                                "date": time.strftime("%Y-%m-%d")}, indent=1))
    print(f"-> {path}")


if __name__ == "__main__":
    main()

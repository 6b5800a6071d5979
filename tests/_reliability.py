"""Helpers of the reliability tests (test_fuzz, test_properties, test_faults): case counters,
small valid problems, an in-process and a subprocess CLI runner, strict JSON checks."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
SIMPLE4 = DATA / "simple4-T30.json"

#: cases tried per test, printed by each test and summed by the last test of a module
COUNTS: Counter = Counter()


def report(name: str, n: int, what: str = "all held") -> None:
    COUNTS[name] += n
    print(f"\nreliability-results: {name}: {n} cases tried, {what}")


def base_doc() -> dict:
    return json.loads(SIMPLE4.read_text())


def small_doc(T: int = 10) -> dict:
    """Two overlapping boxes, start in one, goal in the other: cheap to validate and solve."""
    A = [[1, 0], [0, 1], [-1, 0], [0, -1]]
    return {
        "format": "jaxlns.problem/1",
        "name": "two-boxes",
        "regions": [{"A": A, "b": [6, 4, 0, 0]}, {"A": A, "b": [10, 10, -4, 0]}],
        "dynamics": {"A": [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -0.1, 0], [0, 0, 0, -0.1]],
                     "B": [[0, 0], [0, 0], [1, 0], [0, 1]]},
        "R": [[1.0, 0.0], [0.0, 1.0]],
        "T": T, "dt": 0.5,
        "x0": [1, 1, 0, 0], "xf": [9, 9, 0, 0],
        "u_max": 20.0, "v_max": 10.0, "safety": "segment",
    }


def strict_json(text: str):
    """Parse JSON refusing NaN/Infinity tokens and out-of-range numbers (1e400)."""

    def bad_constant(name):
        raise ValueError(f"non-finite token {name}")

    def finite_float(s):
        v = float(s)
        if not math.isfinite(v):
            raise ValueError(f"out-of-range number {s}")
        return v

    return json.loads(text, parse_constant=bad_constant, parse_float=finite_float)


def all_finite(v) -> bool:
    if isinstance(v, dict):
        return all(all_finite(e) for e in v.values())
    if isinstance(v, list):
        return all(all_finite(e) for e in v)
    if isinstance(v, float):
        return math.isfinite(v)
    return True


def cli(*argv: str) -> tuple[int, str, str]:
    """``jaxlns.cli.main(argv)`` in this process; returns (exit code, stdout, stderr)."""
    from jaxlns.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def cli_subprocess(*argv: str, timeout: float = 120, env: dict | None = None):
    """``python -m jaxlns ARGV`` from the repository root: a CompletedProcess."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e.pop("JAXLNS_DEBUG", None)
    if env:
        e.update(env)
    return subprocess.run([sys.executable, "-m", "jaxlns", *map(str, argv)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, env=e)


def popen_cli(*argv: str, env: dict | None = None) -> subprocess.Popen:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    e.pop("JAXLNS_DEBUG", None)
    if env:
        e.update(env)
    # a parent that ignores SIGINT (a background job, some CI runners) passes that on; the
    # child here stands for a program run in a terminal, where Ctrl-C is live
    # (done in the child's first line: a preexec_fn would fork a multithreaded JAX process)
    boot = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "runpy.run_module('jaxlns', run_name='__main__', alter_sys=True)")
    return subprocess.Popen([sys.executable, "-c", boot, *map(str, argv)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e)


def plan_json_is_clean(text: str) -> dict:
    """A written plan file: strict JSON, only finite numbers, a known format and status."""
    d = strict_json(text)
    assert all_finite(d)
    assert d["format"] == "jaxlns.result/1"
    assert d["status"] in ("optimal", "feasible", "infeasible", "no_solution", "error")
    if d["status"] not in ("optimal", "feasible"):
        assert d["objective"] is None and d["x"] is None and d["u"] is None
    return d


def same_plan(a, b) -> bool:
    """Plans equal in everything a seed fixes: status, objective, regions, x, u."""
    if a.status != b.status or a.objective != b.objective:
        return False
    for k in ("regions", "x", "u"):
        va, vb = getattr(a, k), getattr(b, k)
        if (va is None) != (vb is None):
            return False
        if va is not None and not np.array_equal(np.asarray(va), np.asarray(vb)):
            return False
    return True

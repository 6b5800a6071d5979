"""Statuses at small and large scales ("optimal" only with a proof), the plan's
problem label, progress output on a non-terminal stderr, SoPlex notes from in-process solves,
``generate --T`` below 10 and ``"safety": null``."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxlns import dynamics
from jaxlns.cli import main
from jaxlns.miqp import solve_miqp
from jaxlns.problem import box, load_problem, make_problem, problem_from_dict, save_problem
from jaxlns.qp.reference import solve_fixed

T = 20


def base_problem(s: float = 1.0, r: float = 1.0, name: str | None = "base"):
    """Three boxes in a chain, (1,1) -> (9,9); ``s`` scales every length (positions, regions,
    bounds), ``r`` the cost matrix. Its optimum is ``s^2 * r`` times the one at s = r = 1."""
    regs = [box(0, 0, 6 * s, 4 * s), box(4 * s, 0, 10 * s, 4 * s),
            box(6 * s, 2 * s, 10 * s, 10 * s)]
    return make_problem(regs, [s, s, 0, 0], [9 * s, 9 * s, 0, 0], T=T, dt=0.5, u_max=20.0 * s,
                        v_max=10.0 * s, R=r * np.eye(2), name=name)


@pytest.fixture(scope="module")
def base_optimum():
    """Best QP over every monotone assignment 0..0 1..1 2..2 (the region graph is the chain
    0-1-2 plus the touching pair 0-2): an upper bound of the optimum found without the MIQP."""
    p = base_problem()
    K = p.n_assign
    best = np.inf
    for i in range(K + 1):
        for j in range(i, K + 1):
            s = np.array([0] * i + [1] * (j - i) + [2] * (K - j))
            q = solve_fixed(p, s)
            if q.status == "optimal":
                best = min(best, q.objective)
    assert np.isfinite(best)
    return best


# -- 1. "optimal" only with the gap proven ---------------------------------------------------
def test_solver_gap_limit_above_target_is_not_optimal():
    """SCIP told to stop at a 50% gap says "gaplimit" (a proof, to its own limit); the plan's
    gap is far above mip_gap_target, so it must be "feasible", the gap stated in stats."""
    p = base_problem()
    r = solve_miqp(p, isolate=False, time_limit=20, solver_params={"limits/gap": 0.5})
    assert r.stats["solver_status"] in ("gaplimit", "optimal")
    assert r.lower_bound is not None
    gap = (r.objective - r.lower_bound) / max(abs(r.objective), 1e-12)
    assert r.stats["gap"] == pytest.approx(gap)
    assert r.stats["mip_gap_target"] == 1e-4 and r.stats.get("gap_floor") == 1e-12
    if gap > 1e-4:
        assert r.status == "feasible", r.stats
    else:
        assert r.status == "optimal"


@pytest.mark.parametrize("s, r", [(1e-4, 1.0), (1e-2, 1.0), (1.0, 1e-6), (100.0, 1.0)])
def test_small_and_large_scales_are_proven(s, r, base_optimum):
    """The base problem in other units: "optimal" only with gap <= target, and then the
    objective is the optimum; the model's scaling lets SCIP prove it in any units."""
    p = base_problem(s, r)
    res = solve_miqp(p, isolate=False, time_limit=30)
    truth = base_optimum * s * s * r
    assert res.objective is not None and res.lower_bound is not None
    assert res.lower_bound <= truth * (1 + 1e-6)  # a valid bound
    assert res.objective >= truth * (1 - 1e-4)
    if res.status == "optimal":
        assert res.objective - res.lower_bound <= 1e-4 * res.objective, res.stats
        assert res.objective <= truth * (1 + 1e-4)
    assert res.status == "optimal", res.stats  # scaled model: proven in about a second


def test_energy_bound_is_the_unconstrained_optimum():
    p = make_problem([box(-100, -100, 100, 100)], [1, 1, 0, 0], [9, 4, 0, 0], T=25, dt=0.25,
                     R=np.diag([1.0, 2.0]))
    qp = solve_fixed(p, np.zeros(p.n_assign, int))
    assert dynamics.energy_bound(p) == pytest.approx(qp.objective, rel=1e-6)
    still = make_problem([box(0, 0, 1, 1)], [0.5, 0.5, 0, 0], [0.5, 0.5, 0, 0], T=5, dt=0.5)
    assert dynamics.energy_bound(still) is None  # nothing to move: no scale from it


# -- 2. the plan's "problem" of an unnamed problem is the file's sha256 ----------------------
def test_unnamed_problem_label_is_file_sha256(tmp_path, capsys):
    d = json.loads(base_problem(name=None).to_json())
    f = tmp_path / "P.json"
    f.write_text(json.dumps(d, separators=(",", ":")))  # not jaxlns's canonical layout
    out = tmp_path / "R.json"
    assert main(["solve", str(f), "--method", "qp", "--quiet", "--out", str(out)]) == 0
    plan = json.loads(out.read_text())
    assert plan["problem"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert main(["check", str(f), str(out)]) == 0
    capsys.readouterr()
    # in memory: the sha256 of the canonical JSON, which is the saved file's sha256
    p = base_problem(name=None)
    g = tmp_path / "Q.json"
    save_problem(p, g)
    assert p.label() == p.digest() == hashlib.sha256(g.read_bytes()).hexdigest()
    assert load_problem(g).label() == p.label()
    assert load_problem(f).replace(T=21).label() == load_problem(f).replace(T=21).digest()
    assert base_problem().label() == "base"


# -- 3. no progress output when stderr is not a terminal; no SoPlex notes --------------------
def test_no_progress_line_on_a_pipe(tmp_path):
    f, out = tmp_path / "P.json", tmp_path / "R.json"
    save_problem(base_problem(), f)
    env = dict(os.environ, JAXLNS_PRECOMPILE="0")
    r = subprocess.run([sys.executable, "-m", "jaxlns", "solve", str(f), "--method", "qp",
                        "--out", str(out)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr == "" and "qp: feasible" in r.stdout


def test_in_process_miqp_leaves_no_soplex_notes(capfd):
    """Coordinates in the hundreds (in-process, as the LNS sub-MIQPs): SoPlex printed "Cannot
    set feasibility tolerance to small value ... without GMP" on stderr."""
    p = base_problem(100.0)
    capfd.readouterr()
    r = solve_miqp(p, isolate=False, time_limit=20)
    err = capfd.readouterr().err
    assert r.status in ("optimal", "feasible")
    assert "without GMP" not in err, err


# -- 4. generate with small T; "safety": null -------------------------------------------------
def test_generate_small_T(tmp_path, capsys):
    f = tmp_path / "P.json"
    assert main(["generate", "--family", "simple", "--seed", "0", "--T", "5",
                 "--out", str(f)]) == 0
    p = load_problem(f)
    assert p.T == 5
    assert solve_fixed(p, p.n_assign * [0]).status in ("optimal", "infeasible")  # well formed
    capsys.readouterr()
    assert main(["generate", "--family", "simple", "--seed", "0", "--T", "3",
                 "--out", str(tmp_path / "Q.json")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and ">= 5" in err and "Traceback" not in err
    assert not (tmp_path / "Q.json").exists()


def test_safety_null_means_default():
    d = json.loads(base_problem().to_json())
    d["safety"] = None
    assert problem_from_dict(d).safety == "segment"
    del d["safety"]
    assert problem_from_dict(d).safety == "segment"


def test_integral_float_seed_is_an_integer():
    """``"seed": 3.0`` was refused while ``"T": 20.0`` was read as 20; 3.5 stays bad input."""
    d = json.loads(base_problem().to_json())
    d["seed"] = 3.0
    assert problem_from_dict(d).seed == 3
    d["seed"] = 3.5
    with pytest.raises(Exception, match="seed"):
        problem_from_dict(d)

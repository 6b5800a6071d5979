"""LNS planners: valid plans, never below a proven optimum, time limits kept, seeds honoured."""

from __future__ import annotations

import time

import numpy as np
import pytest

import jaxlns
from tests.conftest import DATA, KNOWN_OPTIMA

METHODS = ["random-lns", "gar-lns", "batched-lns"]


@pytest.mark.parametrize("method", METHODS)
def test_valid_and_not_below_optimum(instance, method):
    p = instance("simple4-T30")
    t0 = time.perf_counter()
    plan = jaxlns.solve(p, method=method, time_limit=8.0, seed=1)
    wall = time.perf_counter() - t0
    assert plan.status in ("feasible", "optimal")
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective >= KNOWN_OPTIMA["simple4-T30"] * (1 - 1e-5)
    # +5 s: the first call's imports in this process (cvxpy, SCIP), a sub-solve's hand-back
    # after the deadline, on a loaded machine 3-5x slower than usual
    assert plan.runtime_s <= 8.0 * 1.1 + 5.0
    assert wall <= 8.0 * 1.1 + 5.0
    if plan.lower_bound is not None:
        assert plan.lower_bound <= plan.objective


def test_batched_lns_finds_public_optimum(instance):
    p = instance("cross6-T30")
    # the search ends when it converges (seconds); the limit only has to outlast a cold
    # compilation on a loaded machine
    plan = jaxlns.solve(p, method="batched-lns", time_limit=120.0, certify=False)
    assert plan.objective == pytest.approx(KNOWN_OPTIMA["cross6-T30"], rel=1e-3)
    assert plan.stats["search_converged"]


def test_batched_lns_seed_determinism_cold_and_warm(tmp_path):
    """A cold first run (it evaluates candidates with Clarabel while JAX compiles) and a warm
    second run in the same fresh process reach the same objective. The search ranks candidates
    by objective to 9 digits, then by the candidate, and classifies boundary points with a
    tolerance above the two solvers' 1e-9 disagreement, so on this machine both take the same
    path; but the two solvers round differently (and XLA's rounding follows the CPU it compiled
    for), so what is promised across them is the objective, to the plan check's 1e-6, not the
    assignment: two assignments may tie."""
    import json
    import subprocess
    import sys

    script = tmp_path / "det.py"
    script.write_text(
        "import json, sys, jaxlns\n"
        "from jaxlns.lns.batched import warm_up\n"
        "p = jaxlns.generate('average', seed=0, T=30)\n"
        "out = []\n"
        "for k in range(2):\n"
        "    if k:  # the first run may end before its compilation does: wait for it\n"
        "        warm_up(p, timeout=300)\n"
        "    pl = jaxlns.solve(p, 'batched-lns', time_limit=60, certify=False, seed=3)\n"
        "    out.append(dict(regions=[int(r) for r in pl.regions], objective=pl.objective,\n"
        "                    clarabel=pl.stats['qps_by_clarabel_while_compiling']))\n"
        "print(json.dumps(out))\n")
    import os

    root = str(DATA.parent.parent)
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=600, cwd=root, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    cold, warm = json.loads(r.stdout.strip().splitlines()[-1])
    assert cold["clarabel"] > 0 and warm["clarabel"] == 0  # really one cold, one warm run
    assert cold["objective"] == pytest.approx(warm["objective"], rel=1e-6)


def test_batched_lns_certifies_with_bound(instance):
    p = instance("simple4-T30")
    plan = jaxlns.solve(p, method="batched-lns", time_limit=40.0)
    assert plan.lower_bound is not None and plan.lower_bound <= plan.objective * (1 + 1e-9)
    assert plan.lower_bound <= KNOWN_OPTIMA["simple4-T30"] * (1 + 1e-4)
    assert "miqp" in plan.stats


def test_waypoint_mode(instance):
    p = instance("cross6-T30-waypoint")
    plan = jaxlns.solve(p, method="batched-lns", time_limit=20.0, certify=False)
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective >= KNOWN_OPTIMA["cross6-T30-waypoint"] * (1 - 1e-5)


def test_given_regions_are_a_warm_start(instance):
    p = instance("simple4-T30")
    opt = np.array([0] * 9 + [1] * 11 + [2] * 9)
    plan = jaxlns.solve(p, method="gar-lns", time_limit=4.0, regions=opt)
    assert plan.objective == pytest.approx(KNOWN_OPTIMA["simple4-T30"], rel=1e-5)


def test_warm_first_searches_from_the_warm_starts(instance):
    """With ``warm_first`` the first incumbent is the (worse than optimal) warm start itself, at
    Clarabel's objective; the global sample still follows, and the plan is valid and no worse
    than the warm start."""
    from jaxlns.qp.reference import solve_fixed

    p = instance("simple4-T30")
    warm = np.array([0] * 6 + [1] * 17 + [2] * 6)
    ref = solve_fixed(p, warm)
    assert ref.status == "optimal" and ref.objective > KNOWN_OPTIMA["simple4-T30"] * 1.001
    # (without certification the searches end when they have converged: the limit only has
    # to outlast a loaded machine, and both converge to the same plan)
    plan = jaxlns.solve(p, method="batched-lns", time_limit=120.0, certify=False,
                        warm=[warm], warm_first=True)
    first = plan.stats["history"][0][1]
    assert first == pytest.approx(ref.objective, rel=1e-6)
    st = plan.stats["stages"]
    assert [s["stage"] for s in st][:2] == ["warm", "global"]
    assert st[0]["qps"] == 0 and st[1]["rounds"] >= 1  # local search before the global sample
    plain = jaxlns.solve(p, method="batched-lns", time_limit=120.0, certify=False,
                         warm=[warm])
    assert plain.stats["stages"][0]["stage"] == "global"
    assert plain.objective == pytest.approx(plan.objective, rel=1e-6)
    assert jaxlns.check_plan(p, plan).valid
    assert KNOWN_OPTIMA["simple4-T30"] * (1 - 1e-5) <= plan.objective <= first



def test_sub_budget_starts_no_sub_miqp_its_overhead_would_overrun():
    """A sub-MIQP is started only when the time left covers the overhead last measured (wall
    time beyond SCIP's own) plus a minimum of solver time; its limit never passes the
    deadline (less the hand-back margin)."""
    from types import SimpleNamespace

    from jaxlns.lns.incumbent import SubBudget

    class FakeClock:
        def __init__(self, left):
            self.t = left

        def left(self):
            return self.t

    clock = FakeClock(12.0)
    b = SubBudget(clock, sub_limit=10.0)
    assert b.grant() == 10.0  # capped by the sub-MIQP limit
    b._start -= 4.0  # the call took 4 s of wall time, SCIP ran 1.5 of them
    b.record(SimpleNamespace(stats={"scip_s": 1.5}))
    assert b.overhead == pytest.approx(2.5, abs=0.05)
    clock.t = 2.5 + SubBudget.MARGIN_S + SubBudget.MIN_SOLVE_S + 0.05
    assert b.fits() and b.grant() == pytest.approx(clock.t - SubBudget.MARGIN_S)
    b.record(SimpleNamespace(stats={"scip_s": 0.0}))  # ~0 s: overhead ~0
    b.overhead = 2.5
    clock.t = 2.5 + SubBudget.MARGIN_S + SubBudget.MIN_SOLVE_S - 0.05
    assert not b.fits() and b.grant() is None


def test_first_sub_miqp_overhead_follows_the_model_size(instance):
    """Before any sub-MIQP is measured, its overhead is estimated from its model's region rows
    (cvxpy and SCIP build them one by one): the least on simple4, over a second for 9 free
    entries on a map of 100 boxes, where a 1 s limit then starts no sub-MIQP; gar-lns and
    random-lns still hand back their first assignment's QP, within the limit's logic."""
    from jaxlns.lns.incumbent import SubBudget
    from jaxlns.maps import import_map, query

    small = SubBudget.first_overhead(instance("simple4-T30"), 6)
    assert small <= SubBudget.FIRST_OVERHEAD_S + SubBudget.CVXPY_IMPORT_S
    m = import_map(DATA / "maps" / "random-32-32-10.map")
    p = query(m, [1.5, 1.5], [30.5, 29.5], T=48)
    rows = sum(len(r.b) for r in p.regions)
    est = SubBudget.first_overhead(p, 9)
    base = SubBudget.OVERHEAD_S_PER_ROW * 2 * (9 * rows + (p.n_assign - 9) * rows / p.n_regions)
    assert est >= base > 1.0
    for method in ("gar-lns", "random-lns"):
        plan = jaxlns.solve(p, method=method, time_limit=1.0, seed=0)
        assert plan.stats["sub_miqps"] == 0, (method, plan.stats)
        assert plan.status == "feasible" and jaxlns.check_plan(p, plan).valid


def test_one_compilation_serves_every_T_of_a_bucket():
    """batched-lns pads T to its bucket: once the shape of T = 30 (bucket 32) is compiled, a
    problem of T = 29 on the same world is searched by the batched solver from its first
    candidate (none by Clarabel while compiling), its plan valid; buckets=False is the exact
    T's shape, not compiled here."""
    from jaxlns.lns.batched import BATCH, BatchedLNSOptions, warm_up
    from jaxlns.qp import compiled

    p = jaxlns.generate("average", seed=1, T=30)
    q = jaxlns.generate("average", seed=1, T=29)
    warm_up(p, timeout=600)
    opts = BatchedLNSOptions().solver_options()
    assert opts == compiled.SEARCH_OPTIONS and compiled.is_compiled(q, BATCH, opts)
    assert not compiled.is_compiled(q, BATCH, {})
    plan = jaxlns.solve(q, "batched-lns", time_limit=60, certify=False)
    st = plan.stats
    assert st["evaluator"] == "batched" and st["qps_by_clarabel_while_compiling"] == 0
    assert st["qps_evaluated"] > 0 and jaxlns.check_plan(q, plan).valid

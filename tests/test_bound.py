"""Sound lower bounds (jaxlns.bound, the batched QP's dual bound) and proofs by branch-and-bound
(jaxlns.bnb) against independent truth: brute-force enumeration of every assignment with the
Clarabel QP on tiny problems (both safety modes, with and without u/v bounds), the proven
optima of the public instances, and the QP itself where one region leaves nothing to choose."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxlns
from jaxlns import bound
from jaxlns.cli import main
from jaxlns.length_bound import length_bound
from jaxlns.problem import box, make_problem, save_problem
from jaxlns.qp.reference import solve_fixed
from tests.conftest import KNOWN_OPTIMA
from tests.test_miqp import brute_force, tiny


def _without_bounds(p):
    return p.replace(u_max=None, v_max=None, name=p.name + "-free")


@pytest.fixture(scope="module")
def tiny_cases():
    """(problem, brute-force optimum) for each safety mode, with and without u/v bounds."""
    out = {}
    for safety, T in (("segment", 7), ("waypoint", 6)):
        p = tiny(safety, T)
        for q in (p, _without_bounds(p)):
            out[q.name] = (q, brute_force(q)[0])
    return out


def test_relaxation_stopped_by_its_time_limit_is_still_sound(instance):
    """Clarabel stopped after its first iteration (a time limit far below the solve): the bound
    from its multipliers is weaker but still below the proven optimum, and ``plan_bound``
    keeps its time by the measured or estimated solve time (never below the energy bound)."""
    p = instance("simple4-T30")
    full = bound.relax(p)
    cut = bound.relax(p, time_limit=1e-9)
    assert cut.solver_status == "MaxTime" and cut.status == "error"
    assert cut.lower_bound <= full.lower_bound * (1 + 1e-9) + 1e-12
    assert cut.lower_bound <= KNOWN_OPTIMA["simple4-T30"]
    lb, source = bound.plan_bound(p, 60.0)
    # the higher of the relaxation and the length bound (here the length bound: the
    # relaxation's hulls let the trajectory cut the corner)
    length = length_bound(p)
    assert lb == pytest.approx(max(full.lower_bound, length), rel=1e-6)
    assert source == ("relaxation" if full.lower_bound > length else "length")
    g = bound.region_graph_layers(p)
    assert bound.relax_seconds(p, g) < 60.0  # now the measured time of this graph's solve
    lb0, source0 = bound.plan_bound(p, 0.0)  # no time: the closed-form energy bound only
    assert source0 in ("energy", None) and (lb0 is None or lb0 <= lb)


def test_relaxation_bound_is_below_the_brute_force_optimum(tiny_cases):
    for name, (p, best) in tiny_cases.items():
        r = bound.lower_bound(p)
        assert np.isfinite(best)
        assert r.lower_bound <= best * (1 + 1e-9), (name, r.lower_bound, best)
        assert r.lower_bound > 0 and r.vertices > 0


@pytest.mark.parametrize("name", sorted(KNOWN_OPTIMA))
def test_relaxation_bound_is_below_the_public_optima(instance, name):
    p = instance(name)
    r = bound.lower_bound(p)
    assert 0 < r.lower_bound <= KNOWN_OPTIMA[name] * (1 + 1e-6)


def test_one_region_bound_equals_the_qp():
    """One region: the relaxation is the fixed-assignment QP itself, so its sound bound is the
    QP optimum, less only the evaluation's margin."""
    for kw in ({}, {"u_max": 3.0, "v_max": 2.0}):
        p = make_problem([box(0, 0, 10, 4)], [1, 1, 0, 0], [9, 3, 0, 0], T=20, dt=0.4, **kw)
        q = solve_fixed(p, np.zeros(p.n_assign, int))
        b = bound.lower_bound(p).lower_bound
        assert q.status == "optimal"
        assert q.objective * (1 - 1e-6) <= b <= q.objective * (1 + 1e-9)


def test_infeasible_relaxation_gives_a_large_bound():
    """Too slow to get there: Clarabel proves the relaxation infeasible and the bound along its
    certificate exceeds any plan (the miqp, too, finds none)."""
    p = make_problem([box(0, 0, 10, 1), box(9, 0, 10, 10)], [0.5, 0.5, 0, 0], [9.5, 9.5, 0, 0],
                     T=6, dt=0.2, v_max=1.0)
    rel = bound.relax(p)
    assert rel.status == "infeasible" and rel.lower_bound > 1e3


@pytest.mark.numeric  # XLA computes it (the batched QP, bnb's node solver)
def test_dual_bound_of_the_batched_qp(instance):
    """Every row's ``lower_bound`` is at most Clarabel's optimum (to rounding), tight where the
    row converged; ``inf`` only where Clarabel proves the assignment infeasible."""
    from jaxlns.graph import random_assignments

    for name in ("cross6-T30", "cross6-T30-waypoint"):
        p = instance(name)
        S = random_assignments(p, np.random.default_rng(4), 32)
        r = jaxlns.solve_fixed_batch(p, S)
        n_inf = 0
        for i, s in enumerate(S):
            q = solve_fixed(p, s)
            if q.status == "optimal":
                assert r.lower_bound[i] <= q.objective * (1 + 1e-9) + 1e-12, (name, i)
                if r.converged[i]:
                    assert r.lower_bound[i] >= q.objective * (1 - 1e-5), (name, i)
            if np.isinf(r.lower_bound[i]):
                assert q.status == "infeasible", (name, i)
                n_inf += 1
        assert n_inf >= 3


@pytest.mark.numeric  # XLA computes it (the batched QP, bnb's node solver)
# the SSE4.2 rerun keeps one case (each takes 20 s; the other two once, in the first run)
@pytest.mark.parametrize("name", ["tiny-segment",
                                  pytest.param("tiny-waypoint", marks=pytest.mark.slow),
                                  pytest.param("tiny-segment-free", marks=pytest.mark.slow)])
def test_bnb_proves_the_brute_force_optimum(tiny_cases, name):
    p, best = tiny_cases[name]
    # (bnb ends at its proof: the limit only has to outlast a loaded machine)
    plan = jaxlns.solve(p, "bnb", time_limit=600, incumbent=False)
    assert plan.status == "optimal", plan.stats
    assert plan.objective == pytest.approx(best, rel=1e-4)
    assert plan.lower_bound <= best * (1 + 1e-9)
    assert jaxlns.check_plan(p, plan).valid


@pytest.mark.slow
def test_bnb_on_a_public_instance(instance):
    p = instance("simple4-T30")
    plan = jaxlns.solve(p, "bnb", time_limit=600)  # (it ends at its proof)
    assert plan.status == "optimal", plan.stats
    assert plan.objective == pytest.approx(KNOWN_OPTIMA["simple4-T30"], rel=2e-4)
    assert plan.lower_bound <= KNOWN_OPTIMA["simple4-T30"] * (1 + 1e-6)
    assert plan.stats["nodes"] >= 1 and plan.stats["open_nodes"] == 0


def test_bnb_stopped_early_reports_a_sound_bound(instance):
    p = instance("cross6-T30")
    plan = jaxlns.solve(p, "bnb", time_limit=120, incumbent=False, max_nodes=3)
    assert plan.status in ("feasible", "no_solution")
    assert plan.lower_bound is None or plan.lower_bound <= KNOWN_OPTIMA["cross6-T30"] * (1 + 1e-6)


def test_cli_bound(tmp_path, instance, capsys):
    prob, out = tmp_path / "P.json", tmp_path / "B.json"
    save_problem(instance("simple4-T30"), prob)
    assert main(["bound", str(prob), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["format"] == "jaxlns.bound/1" and d["problem"] == "simple4-T30"
    assert 0 < d["lower_bound"] <= KNOWN_OPTIMA["simple4-T30"]
    assert d["graph"]["vertices"] > 0 and d["graph"]["edges"] > 0 and d["runtime_s"] >= 0
    # the relaxation's hulls cut the corner here: the length bound is the higher
    assert d["source"] == "length" and d["lower_bound"] == pytest.approx(
        length_bound(instance("simple4-T30")), rel=1e-9)
    assert "from the length bound" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["bound", str(bad), "--out", str(tmp_path / "C.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0]
    assert not (tmp_path / "C.json").exists()


@pytest.mark.parametrize("method,kw", [("qp", {}), ("random-lns", {"time_limit": 3.0})])
def test_every_feasible_plan_carries_a_sound_bound(instance, method, kw):
    """jaxlns.solve adds the relaxation's bound (where the time left allows), the length bound
    or the minimum energy to a plan whose method has none: never above the proven optimum nor
    the objective."""
    p = instance("simple4-T30")
    plan = jaxlns.solve(p, method, **kw)
    assert plan.status == "feasible"
    assert plan.lower_bound is not None and plan.stats["lower_bound_source"] in (
        "relaxation", "length", "energy")
    best = KNOWN_OPTIMA["simple4-T30"]  # proven to a relative 1e-6
    assert plan.lower_bound <= best * (1 + 1e-6) and plan.objective >= best * (1 - 1e-6)
    assert plan.gap is not None and 0 <= plan.gap < 1

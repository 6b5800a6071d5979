"""What the planners do when their first candidates fail: batched-lns searches on (switch times
far from the defaults, then the MIQP) instead of giving up, and every method reports a problem
without a plan as "infeasible" (proven) or "no_solution" (SPEC §3), exit 1 with a plan file
(SPEC §4), never an internal error."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxlns
from jaxlns.cli import main
from jaxlns.problem import box, make_problem, save_problem

METHODS = ["qp", "random-lns", "gar-lns", "batched-lns", "miqp"]


#: batched-lns's limit where it runs without certification: its search ends when it has
#: converged (the rescue stage once a plan is found), in seconds; the limit only has to outlast
#: a loaded machine
SEARCH_LIMIT = 30.0


@pytest.fixture(autouse=True)
def _clarabel_only(monkeypatch):
    # no JAX compilation in these short runs: batched-lns evaluates with Clarabel
    monkeypatch.setenv("JAXLNS_COMPILE", "never")


def bigfirst():
    """A big region, then a thin strip: the horizon has little slack and the default
    (distance-proportional) switch time is infeasible; the MIQP optimum is 35.3916."""
    return make_problem([box(0, 0, 10, 10), box(9.5, 9, 20, 10)], [0.5, 0.5, 0, 0],
                        [19.5, 9.5, 0, 0], 20, 0.5, v_max=2.3, name="bigfirst")


def disconnected(safety="segment", v_max=10.0):
    """Start and goal in regions that do not overlap."""
    return make_problem([box(0, 0, 4, 4), box(6, 6, 10, 10)], [1, 1, 0, 0], [9, 9, 0, 0],
                        20, 0.5, u_max=20.0, v_max=v_max, safety=safety, name="disc-" + safety)


def chain3(safety="segment"):
    """Three regions in a row and T=3: in segment mode 2 assignment entries for a 3-region
    path."""
    return make_problem([box(0, 0, 4, 4), box(3, 0, 7, 4), box(6, 0, 10, 4)], [1, 1, 0, 0],
                        [9, 1, 0, 0], 3, 3.0, safety=safety, name="chain3-" + safety)


def test_bigfirst_default_switch_times_infeasible_but_batched_lns_finds_a_plan():
    p = bigfirst()
    from jaxlns.graph import path_to_assignment

    assert jaxlns.solve(p, "qp", regions=path_to_assignment(p, [0, 1])).status == "infeasible"
    from jaxlns.route import timed_routes

    timed = [jaxlns.solve(p, "qp", regions=path_to_assignment(p, list(r), np.array(sw)))
             for r, sw in timed_routes(p, [[0, 1]])]
    assert any(t.status == "feasible" for t in timed)  # the geometry times it
    plan = jaxlns.solve(p, "batched-lns", time_limit=SEARCH_LIMIT, certify=False)
    assert plan.status == "feasible", plan.stats
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective >= 35.3916 * (1 - 1e-5)


def test_batched_lns_rescue_stage_tries_far_switch_times():
    p = bigfirst()
    # geometric=0: without the routes timed by their geometry, which time this one feasibly
    plan = jaxlns.solve(p, "batched-lns", time_limit=SEARCH_LIMIT, certify=False, per_path=1,
                        geometric=0)
    assert plan.status == "feasible", plan.stats
    assert [s["stage"] for s in plan.stats["stages"]][-1] == "rescue"
    assert jaxlns.check_plan(p, plan).valid


def test_batched_lns_falls_back_to_the_miqp():
    p = bigfirst()
    # no jitters, no rescue candidates: only the MIQP can find the plan (SCIP proves it in
    # about a second; the generous limit holds on a loaded machine, and the run ends when
    # SCIP does)
    plan = jaxlns.solve(p, "batched-lns", time_limit=60.0, per_path=1, rescue_per_path=0,
                        geometric=0)
    assert plan.status in ("feasible", "optimal"), plan.stats
    assert "miqp" in plan.stats and "search_objective" not in plan.stats
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective == pytest.approx(35.3916, rel=1e-4)


def test_batched_lns_warm_first_goes_on_after_infeasible_warm_starts():
    p = make_problem([box(0, 0, 10, 10), box(8, 8, 20, 10)], [1, 1, 0, 0], [19, 9, 0, 0],
                     20, 0.5, v_max=10.0)
    bad = np.array([1] * p.n_assign)  # x0 is not in region 1
    plan = jaxlns.solve(p, "batched-lns", time_limit=SEARCH_LIMIT, certify=False, warm=[bad],
                        warm_first=True)
    assert plan.status == "feasible", plan.stats
    assert [s["stage"] for s in plan.stats["stages"]][:2] == ["warm", "global"]


def test_infeasibility_proof():
    from jaxlns.infeasibility import infeasibility_proof

    assert "no path" in infeasibility_proof(disconnected())
    assert "3 regions" in infeasibility_proof(chain3())
    # waypoint mode: consecutive waypoints may lie in regions that do not overlap
    assert infeasibility_proof(disconnected("waypoint")) is None
    assert infeasibility_proof(chain3("waypoint")) is None
    assert infeasibility_proof(bigfirst()) is None
    # a gap far below SPEC §1's 1e-5 tolerance is not a proof (a plan may pass the check)
    gap = make_problem([box(0, 0, 4, 4), box(4 + 1e-7, 0, 8, 4)], [1, 1, 0, 0],
                       [7, 1, 0, 0], 20, 0.5)
    assert infeasibility_proof(gap) is None


@pytest.mark.parametrize("make", [disconnected, chain3])
@pytest.mark.parametrize("method", ["qp", "random-lns", "gar-lns", "batched-lns"])
def test_proven_infeasible_without_solver(make, method):
    plan = jaxlns.solve(make(), method, time_limit=3.0)
    assert plan.status == "infeasible" and plan.x is None and plan.objective is None
    assert plan.stats["proof"]


@pytest.mark.parametrize("method", ["qp", "batched-lns"])
def test_waypoint_disconnected_graph_is_not_a_proof(method):
    p = disconnected("waypoint")  # a jump between the two regions is allowed
    opts = {"certify": False} if method == "batched-lns" else {}  # qp has no certification
    plan = jaxlns.solve(p, method, time_limit=SEARCH_LIMIT, **opts)  # (qp: one QP)
    assert plan.status == "feasible", plan.stats
    assert jaxlns.check_plan(p, plan).valid


def test_waypoint_no_plan_batched_lns_miqp_proves_infeasible():
    p = disconnected("waypoint", v_max=0.5)  # too slow to jump the gap
    plan = jaxlns.solve(p, "batched-lns", time_limit=60.0)  # ends when SCIP's proof does
    assert plan.status == "infeasible", plan.stats
    assert plan.stats["miqp"]["status"] == "infeasible"


@pytest.mark.parametrize("method", METHODS)
def test_cli_no_plan_exit_1_with_plan_file(tmp_path, capsys, method):
    prob, out = tmp_path / "P.json", tmp_path / "R.json"
    save_problem(chain3(), prob)
    # the miqp proves it in its child process; the others from the region graph
    code = main(["solve", str(prob), "--method", method, "--time-limit", "60", "--quiet",
                 "--out", str(out)])
    assert code == 1, capsys.readouterr()
    d = json.loads(out.read_text())
    assert d["status"] == "infeasible" and d["x"] is None
    assert main(["check", str(prob), str(out)]) == 1
    capsys.readouterr()

"""The SPEC §1 plan check: accepts a Clarabel plan, rejects each hand-broken one."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxlns.plan import Plan, check_plan, load_plan, plan_from_dict
from jaxlns.problem import ProblemError
from jaxlns.qp.reference import solve_fixed

OPT_REGIONS = [0] * 9 + [1] * 11 + [2] * 9  # simple4-T30, optimum 1.107381


@pytest.fixture(scope="module")
def good(instance):
    p = instance("simple4-T30")
    r = solve_fixed(p, OPT_REGIONS)
    assert r.status == "optimal"
    return p, Plan("simple4-T30", "qp", "feasible", r.objective, None,
                   np.array(OPT_REGIONS), r.x, r.u)


def test_good_plan_valid(good):
    p, plan = good
    rep = check_plan(p, plan)
    assert rep.valid, rep.failures
    assert abs(plan.objective - 1.107381) < 1e-5


def _broken(p, plan, what):
    x, u, s = plan.x.copy(), plan.u.copy(), plan.regions.copy()
    obj = plan.objective
    if what == "dynamics":
        x[10, 2] += 1e-3
    elif what == "boundary_start":
        x[0, 0] += 1e-3
    elif what == "boundary_goal":
        x[-1, 3] += 1e-3
    elif what == "u_max":
        u[5, 0] = p.u_max + 1e-3
        obj = float(np.einsum("ti,ij,tj->", u, p.R, u))
    elif what == "v_max":
        x[5, 2] = p.v_max + 1e-3
    elif what == "region":
        s[0] = 2  # waypoint 0 at (1, 1) is not in region 2
    elif what == "objective":
        obj = obj * (1 - 1e-5)
    elif what == "shape":
        x = x[:-1]
    elif what == "nan":
        u[3, 1] = np.nan
    elif what == "index":
        s[4] = 7
    elif what == "regions_length":
        s = s[:-1]
    return Plan("p", "qp", "feasible", obj, None, s, x, u)


@pytest.mark.parametrize("what", ["dynamics", "boundary_start", "boundary_goal", "u_max",
                                  "v_max", "region", "objective", "shape", "nan", "index",
                                  "regions_length"])
def test_broken_plan_rejected(good, what):
    p, plan = good
    rep = check_plan(p, _broken(p, plan, what))
    assert not rep.valid
    assert rep.failures


def test_segment_second_point_checked(good):
    """In segment mode p_{t+1} must lie in R_{s_t} too: move the switch one step late."""
    p, plan = good
    s = plan.regions.copy()
    s[9] = 0  # segment 9 in region 0 although its end point has left region 0
    rep = check_plan(p, Plan("p", "qp", "feasible", plan.objective, None, s, plan.x, plan.u))
    assert not rep.valid and any("region" in f for f in rep.failures)


def test_tolerances_are_those_of_spec(good):
    p, plan = good
    # tiny perturbations inside the tolerance still pass
    x = plan.x.copy()
    x[0, 0] += 5e-6
    assert check_plan(p, plan.replace(x=x)).measures["boundary"] < 1e-5
    assert check_plan(p, plan.replace(objective=plan.objective * (1 + 5e-7))).valid


def test_no_trajectory_invalid(good):
    p, _ = good
    assert not check_plan(p, Plan("p", "miqp", "no_solution")).valid


def test_plan_json_round_trip(good, tmp_path):
    _, plan = good
    plan = plan.replace(stats={"gap": np.float64(0.1), "n": np.int64(3), "inf": float("inf")})
    plan.save(tmp_path / "r.json")
    q = load_plan(tmp_path / "r.json")
    assert q.to_json() == plan.to_json()
    d = json.loads(plan.to_json())
    assert d["format"] == "jaxlns.result/1" and d["stats"]["inf"] is None
    assert np.array_equal(q.x, plan.x) and np.array_equal(q.regions, plan.regions)


@pytest.mark.parametrize("doc,field", [
    ({"format": "x"}, "format"),
    ({"format": "jaxlns.result/1", "status": "great"}, "status"),
    ({"format": "jaxlns.result/1", "status": "feasible", "problem": "p", "method": "m",
      "regions": [0.5]}, "regions"),
    ({"format": "jaxlns.result/1", "status": "feasible", "problem": "p", "method": "m",
      "objective": "1"}, "objective"),
])
def test_bad_plan_files(doc, field):
    with pytest.raises(ProblemError) as e:
        plan_from_dict(doc, "r.json")
    assert e.value.field == field

"""Properties (issue 5): no valid plan beats a proven MIQP optimum; the plan check accepts every
plan jaxlns writes and rejects hand-broken ones; problem and plan files round-trip exactly;
``solve_fixed_batch`` agrees with Clarabel; same input and seed give the same plan.

Kept fast: tiny generated problems (T 10-14) for the MIQP-vs-everything property (MIQP in this
process, no child start-up), one fixed batch shape (B = 256, the batched-lns default, so the
batched solver compiles once for this module), small time limits.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import jaxlns
from jaxlns.plan import Plan, check_plan, load_plan, plan_from_dict, region_violation
from jaxlns.problem import load_problem, problem_from_dict, save_problem
from tests._reliability import all_finite, plan_json_is_clean, report, same_plan, strict_json
from tests.conftest import KNOWN_OPTIMA

PROPS = settings(deadline=None, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
B = 256  # the one batch shape of this module
OPT_SIMPLE4 = np.array([0] * 9 + [1] * 11 + [2] * 9)

#: every trajectory plan produced in this module, re-checked through its file at the end
WRITTEN: list[tuple[object, Plan]] = []


def _keep(problem, plan: Plan) -> Plan:
    WRITTEN.append((problem, plan))
    return plan


def _tiny(seed: int, T: int, family: str = "simple", safety: str = "segment"):
    return jaxlns.generate(family, seed=seed, T=T, safety=safety)


# -- 1. no valid plan beats a proven optimum -----------------------------------------------------
@pytest.mark.parametrize("name", sorted(KNOWN_OPTIMA))
def test_no_plan_beats_known_optimum(name, instance):
    p = instance(name)
    opt = KNOWN_OPTIMA[name]
    n = 0
    runs = [("qp", {}), ("random-lns", {"time_limit": 2.0}), ("gar-lns", {"time_limit": 2.0})]
    if name == "simple4-T30":
        runs.append(("batched-lns", {"time_limit": 60.0, "certify": False, "batch": B}))
    for method, kw in runs:
        plan = _keep(p, jaxlns.solve(p, method=method, seed=1, **kw))
        n += 1
        if plan.status in ("optimal", "feasible"):
            assert check_plan(p, plan).valid
            # the optima are quoted to ~1e-6 relative
            assert plan.objective >= opt * (1 - 1e-5), (method, plan.objective, opt)
    report(f"properties: no plan beats the known optimum of {name}", n)


def test_no_plan_beats_proven_miqp_bound():
    """Hypothesis over tiny generated problems: the MIQP proves a lower bound; the MIQP plan,
    the shortest-path QP, random-lns and every Clarabel QP of a drawn assignment stay above it."""
    from jaxlns.graph import path_to_assignment, simple_paths
    from jaxlns.miqp import solve_miqp

    n = 0
    proven = 0

    @settings(PROPS, max_examples=4)
    @given(st.sampled_from(["simple", "average"]), st.integers(0, 10_000), st.integers(10, 14),
           st.sampled_from(["segment", "waypoint"]), st.randoms(use_true_random=False))
    def case(family, seed, T, safety, rnd):
        nonlocal n, proven
        try:
            p = _tiny(seed, T, family, safety)
        except RuntimeError:  # no feasible world at this tiny T: nothing to test
            return
        m = solve_miqp(p, time_limit=20, isolate=False)
        if m.lower_bound is None:
            return
        proven += m.status == "optimal"
        lb = m.lower_bound
        plans = [jaxlns.solve(p, method="qp"), jaxlns.solve(p, method="random-lns",
                                                            time_limit=1.0, seed=seed)]
        if m.x is not None:
            plans.append(Plan("", "miqp", m.status, m.objective, m.lower_bound, m.regions, m.x,
                              m.u))
        for path in simple_paths(p, max_paths=4):
            if len(path) <= p.n_assign:
                k = len(path)
                sw = sorted(rnd.sample(range(1, p.n_assign), k - 1)) if k > 1 else None
                plans.append(jaxlns.solve(p, method="qp",
                                          regions=path_to_assignment(p, path, sw)))
        for plan in plans:
            n += 1
            if plan.status in ("optimal", "feasible"):
                _keep(p, plan)
                assert check_plan(p, plan).valid
                assert plan.objective >= lb * (1 - 1e-6) - 1e-9, (plan.method, plan.objective,
                                                                  lb)

    case()
    report("properties: plans vs a proven MIQP lower bound (tiny generated problems)", n,
           f"all held; {proven} MIQPs proven optimal")


# -- 2. solve_fixed_batch agrees with Clarabel ----------------------------------------------------
@pytest.fixture(scope="module")
def simple4(instance):
    return instance("simple4-T30")


@pytest.mark.numeric
def test_batch_agrees_with_clarabel(simple4):
    from jaxlns.graph import path_to_assignment, simple_paths
    from jaxlns.qp.reference import solve_fixed

    p = simple4
    paths = [pa for pa in simple_paths(p, max_paths=8) if len(pa) <= p.n_assign]
    K = p.n_assign
    stats = {"rows": 0, "both_optimal": 0, "both_infeasible": 0, "batch_missed": 0,
             "not_converged": 0}

    @st.composite
    def assignment(draw):
        kind = draw(st.sampled_from(["path", "path", "random", "opt"]))
        if kind == "opt":
            return OPT_SIMPLE4
        if kind == "random":
            return np.array(draw(st.lists(st.integers(0, p.n_regions - 1), min_size=K,
                                          max_size=K)))
        path = draw(st.sampled_from(paths))
        if len(path) == 1:
            return path_to_assignment(p, path)
        sw = sorted(draw(st.sets(st.integers(1, K - 1), min_size=len(path) - 1,
                                 max_size=len(path) - 1)))
        return path_to_assignment(p, path, sw)

    @settings(PROPS, max_examples=5)
    @given(st.lists(assignment(), min_size=24, max_size=24))
    def case(rows):
        regions = np.array(rows)
        full = np.concatenate([regions, np.resize(regions, (B - len(regions), K))])
        res = jaxlns.solve_fixed_batch(p, full, chunk=B)
        for i, s in enumerate(regions):
            stats["rows"] += 1
            ref = solve_fixed(p, s)
            if res.feasible[i]:
                plan = Plan("", "batch", "feasible", float(res.objective[i]), None, s,
                            res.x[i], res.u[i])
                assert check_plan(p, plan).valid, check_plan(p, plan).failures
                assert ref.status != "infeasible", "batch feasible where Clarabel proves not"
            else:
                assert not np.isfinite(res.objective[i])
            if ref.status == "optimal":
                if not res.feasible[i]:
                    stats["batch_missed"] += 1
                    continue
                stats["both_optimal"] += 1
                rel = (res.objective[i] - ref.objective) / max(1.0, abs(ref.objective))
                assert rel >= -1e-4, (i, res.objective[i], ref.objective)
                if res.converged[i]:
                    assert abs(rel) <= 1e-4, (i, res.objective[i], ref.objective)
                else:
                    stats["not_converged"] += 1
            elif ref.status == "infeasible":
                stats["both_infeasible"] += 1
                assert not res.feasible[i]
        # the padding repeats rows: the same assignment gives the same answer in any slot
        j = len(regions)
        np.testing.assert_array_equal(res.objective[j: j + len(regions)], res.objective[:j])

    case()
    report("properties: solve_fixed_batch vs Clarabel (B=256, simple4-T30)", stats["rows"],
           f"held: {stats}")
    assert stats["batch_missed"] <= 0.05 * max(1, stats["both_optimal"] + stats["batch_missed"])


# -- 3. the plan check: accepts what jaxlns writes, rejects what is broken -----------------------
def _one_valid_plan(p) -> Plan:
    plan = jaxlns.solve(p, method="qp", regions=OPT_SIMPLE4)
    assert plan.status == "feasible"
    return plan


def test_check_rejects_hand_broken_plans(simple4):
    p = simple4
    good = _one_valid_plan(p)
    assert check_plan(p, good).valid
    T, nx, nu = p.T, p.nx, p.nu
    n = 0

    # entries whose point lies well outside some region: moving them there must fail
    x = good.x
    moves = [(k, j) for k in range(p.n_assign) for j in range(p.n_regions)
             if region_violation(p, np.full(p.n_assign, j), x)[k] > 1e-3]

    @settings(PROPS, max_examples=300)
    @given(st.sampled_from(["x", "u", "region", "objective", "nan", "shape", "drop_u_row"]),
           st.integers(0, T - 1), st.integers(0, 16), st.floats(1e-3, 10.0),
           st.sampled_from([-1.0, 1.0]), st.integers(0, len(moves) - 1))
    def case(kind, t, i, size, sign, mv):
        nonlocal n
        n += 1
        xb, ub = good.x.copy(), good.u.copy()
        regions, obj = good.regions.copy(), good.objective
        if kind == "x":
            xb[t, i % nx] += sign * size
        elif kind == "u":
            ub[t, i % nu] += sign * max(size, 1e-2)
        elif kind == "region":
            k, j = moves[mv]
            regions[k] = j
        elif kind == "objective":
            obj = obj * (1 + sign * max(size, 1e-5) * 1e-2)
        elif kind == "nan":
            (xb if i % 2 else ub)[t, 0] = [np.nan, np.inf, -np.inf][i % 3]
        elif kind == "shape":
            xb = xb[:-1]
        else:
            ub = ub[:-1]
        bad = good.replace(x=xb, u=ub, regions=regions, objective=obj)
        rep = check_plan(p, bad)
        assert not rep.valid, (kind, t, i, size)
        assert rep.failures

    case()
    report("properties: hand-broken plans (x, u, regions, objective, NaN, shapes) rejected", n)


def test_zz_check_accepts_every_written_plan():
    """Every plan with a trajectory produced by this module, through its file and back."""
    assert WRITTEN, "the solve tests above produce plans"
    n = 0
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "plan.json"
        for problem, plan in WRITTEN:
            plan = plan.replace(problem=problem.label())
            plan.save(f)
            plan_json_is_clean(f.read_text())
            back = load_plan(f)
            if plan.status in ("optimal", "feasible"):
                assert check_plan(problem, back).valid, (plan.method, check_plan(problem,
                                                                                 back).failures)
            n += 1
    report("properties: the plan check accepts every plan jaxlns wrote", n)


# -- 4. round trips ------------------------------------------------------------------------------
def test_problem_files_round_trip():
    n = 0
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "p.json"

        @settings(PROPS, max_examples=25)
        @given(st.sampled_from(["simple", "average"]), st.integers(0, 10**6),
               st.integers(10, 40), st.sampled_from(["segment", "waypoint"]))
        def case(family, seed, T, safety):
            nonlocal n
            try:
                p = _tiny(seed, T, family, safety)
            except RuntimeError:
                return
            n += 1
            text = p.to_json()
            save_problem(p, f)
            assert f.read_text() == text
            q = load_problem(f)
            assert q.to_json() == text and q.digest() == p.digest()
            for a, b in [(p.A, q.A), (p.B, q.B), (p.R, q.R), (p.x0, q.x0), (p.xf, q.xf)]:
                np.testing.assert_array_equal(a, b)
            for ra, rb in zip(p.regions, q.regions):
                np.testing.assert_array_equal(ra.A, rb.A)
                np.testing.assert_array_equal(ra.b, rb.b)
            assert (q.T, q.dt, q.u_max, q.v_max, q.safety) == (p.T, p.dt, p.u_max, p.v_max,
                                                                p.safety)

        case()
    # the data files: canonical text written by save_problem round-trips as well
    for name in sorted(KNOWN_OPTIMA):
        path = Path(__file__).parent / "data" / f"{name}.json"
        p = load_problem(path)
        assert problem_from_dict(json.loads(p.to_json())).to_json() == p.to_json()
        n += 1
    report("properties: problem files round-trip byte for byte", n)


FINITE = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)
STATS = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**62), 2**62) | FINITE | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
    max_leaves=10,
)


@st.composite
def plans(draw):
    T, nx, nu = draw(st.integers(1, 12)), draw(st.integers(2, 5)), draw(st.integers(1, 3))
    has = draw(st.booleans())
    status = draw(st.sampled_from(["optimal", "feasible", "infeasible", "no_solution", "error"]))
    num = st.none() | FINITE | st.sampled_from([float("nan"), float("inf")])
    return Plan(
        problem=draw(st.text(max_size=10)), method=draw(st.text(min_size=1, max_size=10)),
        status=status, objective=draw(num), lower_bound=draw(num),
        regions=draw(arrays(np.int64, T, elements=st.integers(0, 40))) if has else None,
        x=draw(arrays(np.float64, (T, nx), elements=FINITE)) if has else None,
        u=draw(arrays(np.float64, (T, nu), elements=FINITE)) if has else None,
        runtime_s=draw(st.floats(0, 1e6)), stats=draw(st.dictionaries(st.text(max_size=5),
                                                                       STATS, max_size=4)),
    )


def test_plan_files_round_trip():
    n = 0

    @settings(PROPS, max_examples=300)
    @given(plans())
    def case(plan):
        nonlocal n
        n += 1
        text = plan.to_json()
        assert all_finite(strict_json(text))  # NaN/inf became null, never a token
        back = plan_from_dict(json.loads(text))
        assert back.to_json() == text
        for k in ("regions", "x", "u"):
            a, b = getattr(plan, k), getattr(back, k)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
        for k in ("objective", "lower_bound"):
            a, b = getattr(plan, k), getattr(back, k)
            assert b == (a if a is not None and np.isfinite(a) else None)

    case()
    report("properties: plan files round-trip byte for byte (non-finite numbers -> null)", n)


# -- 5. determinism --------------------------------------------------------------------------------
@pytest.mark.parametrize("method,kw", [
    ("qp", {}),
    ("batched-lns", {"time_limit": 60.0, "certify": False, "batch": B}),
])
def test_same_seed_same_plan(method, kw, simple4):
    p = simple4
    if method == "batched-lns":  # compiled first: a cold run starts with Clarabel
        from jaxlns.lns.batched import BatchedLNSOptions
        from jaxlns.qp.compiled import wait_compiled

        assert wait_compiled(p, B, timeout=300, **BatchedLNSOptions().solver_options())
    runs = [jaxlns.solve(p, method=method, seed=7, **kw) for _ in range(2)]
    for r in runs:
        _keep(p, r)
    if method == "batched-lns":
        # the search must have converged (not stopped by the clock) for the answer to be a
        # function of the input and seed alone
        assert all(r.stats["search_converged"] for r in runs)
    assert same_plan(runs[0], runs[1]), (runs[0].objective, runs[1].objective)
    a, b = (json.loads(r.to_json()) for r in runs)
    for d in (a, b):
        d.pop("runtime_s")
        # timings (every "*_s" key) and what depends on the wall clock: the history's times
        # and the QPs Clarabel evaluated while JAX compiled
        d["stats"] = {k: v for k, v in d["stats"].items()
                      if not k.endswith("_s")
                      and k not in ("history", "qps_by_clarabel_while_compiling")}
        for stage in d["stats"].get("stages", []):
            stage.pop("start_s")  # wall clock
    assert a == b
    report(f"properties: same input and seed -> same plan ({method})", 2)

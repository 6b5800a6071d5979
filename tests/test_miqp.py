"""The full MIQP against independent truth: brute-force enumeration of every assignment with
the Clarabel QP on tiny problems, the proven optima of the public instances, the closed-form
unconstrained solution (the report's Figure 1)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from jaxlns.miqp import solve_miqp
from jaxlns.problem import box, discrete_step, make_problem
from jaxlns.qp.reference import solve_fixed
from tests.conftest import KNOWN_OPTIMA


def tiny(safety: str = "segment", T: int = 7):
    """3 regions, one rotated: routes bottom->right, diagonal->right, bottom->diagonal->right."""
    diag = (np.array([[1.0, -1.0], [-1.0, 1.0], [1, 1], [-1, -1]]) / np.sqrt(2),
            np.array([0.5, 0.5, 10.0, -1.0]) / np.sqrt(2))
    regs = [box(0, 0, 6, 1.5), box(4.5, 0, 6, 6), diag]
    return make_problem(regs, [1, 1, 0, 0], [5.5, 4.2, 0, 0], T=T, dt=6 / (T - 1), u_max=8.0,
                        v_max=4.0, safety=safety, name=f"tiny-{safety}")


def brute_force(p):
    best = (np.inf, None)
    for s in itertools.product(range(p.n_regions), repeat=p.n_assign):
        r = solve_fixed(p, np.array(s))
        if r.objective < best[0]:
            best = (r.objective, np.array(s))
    return best


@pytest.fixture(scope="module")
def tiny_truth():
    out = {}
    for safety, T in (("segment", 7), ("waypoint", 6)):
        p = tiny(safety, T)
        out[safety] = (p, *brute_force(p))
    return out


@pytest.mark.parametrize("safety", ["segment", "waypoint"])
@pytest.mark.parametrize("formulation", ["hull", "bigm"])
def test_miqp_equals_brute_force(tiny_truth, safety, formulation):
    p, best, _ = tiny_truth[safety]
    r = solve_miqp(p, formulation=formulation, time_limit=60, isolate=False, mip_gap=1e-6)
    assert r.status == "optimal"
    assert r.objective == pytest.approx(best, rel=1e-5)
    assert r.lower_bound <= r.objective + 1e-9
    assert r.lower_bound >= best * (1 - 1e-4)


def test_transitions_only_cut_in_segment_mode(tiny_truth):
    p, best, _ = tiny_truth["segment"]
    for trans in (True, False):
        r = solve_miqp(p, transitions=trans, time_limit=60, isolate=False, mip_gap=1e-6)
        assert r.objective == pytest.approx(best, rel=1e-5)


def test_allowed_mask_fixes_assignment(tiny_truth):
    """All entries fixed: the MIQP is the QP of that assignment."""
    p, _, _ = tiny_truth["segment"]
    s = np.array([0, 0, 0, 1, 1, 1])
    allowed = np.zeros((p.n_assign, p.n_regions), bool)
    allowed[np.arange(p.n_assign), s] = True
    r = solve_miqp(p, allowed=allowed, time_limit=30, isolate=False)
    assert np.array_equal(r.regions, s)
    assert r.objective == pytest.approx(solve_fixed(p, s).objective, rel=1e-6)


def test_isolated_child_and_warm_start(tiny_truth):
    p, best, s = tiny_truth["segment"]
    r = solve_miqp(p, time_limit=30, warm_start=s)  # in a child process (the default)
    assert r.status == "optimal" and r.objective == pytest.approx(best, rel=1e-4)


def test_solver_crash_is_a_status(tiny_truth, monkeypatch):
    p, _, _ = tiny_truth["segment"]
    monkeypatch.setenv("JAXLNS_TEST_SOLVER_CRASH", "1")
    r = solve_miqp(p, time_limit=10)
    assert r.status == "error" and "died" in r.stats["error"]


def test_infeasible_miqp_proven():
    """The goal cannot be reached in 3 steps under |u| <= 1: SCIP proves infeasibility."""
    p = make_problem([box(0, 0, 10, 10)], [1, 1, 0, 0], [9, 9, 0, 0], T=3, dt=0.1, u_max=1.0)
    r = solve_miqp(p, time_limit=30, isolate=False)
    assert r.status == "infeasible"


def test_warm_start_gives_incumbent_at_once(instance):
    """With a short limit SCIP rarely finds a plan on its own; a warm start is kept, as its
    first incumbent (on its own SCIP's first is thousands of times worse)."""
    p = instance("cross6-T30")
    w = np.array([0] * 14 + [1] * 15)
    q = solve_fixed(p, w)
    assert q.status == "optimal"
    # 10 s: the model's build (cvxpy) counts against the limit, seconds on a loaded machine
    r = solve_miqp(p, time_limit=10, warm_start=w, isolate=False)
    assert r.status in ("feasible", "optimal")
    assert r.objective <= q.objective * (1 + 1e-6)
    assert r.lower_bound is not None and r.lower_bound <= r.objective
    if "incumbents" in r.stats:  # (kept by SCIP builds that record them)
        assert r.stats["incumbents"][0][1] <= q.objective * (1 + 1e-6), r.stats["incumbents"]


@pytest.mark.parametrize("name", ["simple4-T30", "cross6-T30-waypoint"])
def test_public_instances_optimum(instance, name):
    p = instance(name)
    r = solve_miqp(p, time_limit=200, isolate=False)
    assert r.status == "optimal", r.stats
    assert r.objective == pytest.approx(KNOWN_OPTIMA[name], rel=2e-4)
    assert r.lower_bound <= KNOWN_OPTIMA[name] * (1 + 1e-5)


def closed_form_unconstrained(p):
    """min sum u'Ru s.t. x_{T-1} = xf with x_{t+1} = M x_t + N (u_t + u_{t+1}), x_0 = x0:
    x_{T-1} = M^{T-1} x0 + C u, so u = R^-1 C' (C R^-1 C')^-1 (xf - M^{T-1} x0)."""
    M, N = discrete_step(p)
    T, nx, nu = p.T, p.nx, p.nu
    C = np.zeros((nx, T * nu))
    for t in range(T - 1):
        Mk = np.linalg.matrix_power(M, T - 2 - t) @ N  # effect of u_t + u_{t+1}
        C[:, t * nu:(t + 1) * nu] += Mk
        C[:, (t + 1) * nu:(t + 2) * nu] += Mk
    Rbig_inv = np.kron(np.eye(T), np.linalg.inv(p.R))
    d = p.xf - np.linalg.matrix_power(M, T - 1) @ p.x0
    u = Rbig_inv @ C.T @ np.linalg.solve(C @ Rbig_inv @ C.T, d)
    return float(u @ np.kron(np.eye(T), p.R) @ u), u.reshape(T, nu)


def test_figure1_one_region_everything_agrees():
    """The report's Figure 1: one region covering everything, no bounds."""
    p = make_problem([box(-100, -100, 100, 100)], [1, 1, 0, 0], [9, 4, 0, 0], T=25, dt=0.25,
                     R=np.diag([1.0, 2.0]))
    cf, u_cf = closed_form_unconstrained(p)
    qp = solve_fixed(p, np.zeros(p.n_assign, int))
    mi = solve_miqp(p, time_limit=30, isolate=False)
    assert qp.objective == pytest.approx(cf, rel=1e-6)
    assert mi.objective == pytest.approx(cf, rel=1e-6)
    assert np.abs(qp.u - u_cf).max() < 1e-4

"""Window moves (jaxlns.lns.windows) against Clarabel on the same assignments: a window of an
optimal trajectory is that trajectory's own restriction; a moved window joined to the rest is
a feasible trajectory of the moved assignment, whose energy bounds that assignment's optimum
from above; moves in disjoint windows add up; and the search that takes them plans valid,
grid-clear trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jaxlns.maps import import_map, query

MAPS = Path(__file__).parent / "data" / "maps"
T = 160  # long enough for windows (jaxlns.lns.windows.MIN_T)


@pytest.fixture(scope="module")
def route():
    """maze-32-32-2's long query at T = 160, the best geometric timing of its route solved by
    Clarabel, and the window solver."""
    from jaxlns.assignment import to_regions
    from jaxlns.lns.candidates import CandidateSearch
    from jaxlns.lns.windows import MIN_T, WindowSearch
    from jaxlns.qp.ipm import BoxSolver
    from jaxlns.qp.reference import solve_fixed

    m = import_map(MAPS / "maze-32-32-2.map")
    p = query(m, [28.5, 8.5], [4.5, 24.5], T=T)
    assert p.T >= MIN_T and p.extra["route"]["regions"] > 20
    finder = CandidateSearch(p, 32, np.random.default_rng(0), {}, time_limit=None,
                             box_ipm=False)
    timed = finder.geometric(4)
    res = [solve_fixed(p, to_regions(p, c)) for c in timed]
    k = int(np.argmin([r.objective if r.status == "optimal" else np.inf for r in res]))
    assert res[k].status == "optimal"
    return m, p, finder, timed[k], res[k], WindowSearch(p, BoxSolver(p, batch=32))


@pytest.mark.numeric
def test_a_window_of_an_optimal_trajectory_is_its_restriction(route):
    from jaxlns.assignment import to_regions
    from jaxlns.lns.windows import WINDOW, energy

    _, p, _, c, base, search = route
    a = to_regions(p, c)
    e = energy(p, base.u)
    t0s = np.linspace(0, p.T - WINDOW, 7).round().astype(int)
    ends = t0s + WINDOW - 1
    res = search.solver.solve_windows(np.array([a[t : t + WINDOW - 1] for t in t0s]),
                                      np.c_[base.x[t0s], base.u[t0s]],
                                      np.c_[base.x[ends], base.u[ends]])
    assert res.feasible.all()
    want = [e[t : t + WINDOW].sum() for t in t0s]
    assert np.allclose(res.objective, want, rtol=1e-6, atol=1e-9)
    assert np.allclose(res.x[:, :, :2], [base.x[t : t + WINDOW, :2] for t in t0s], atol=1e-4)


@pytest.mark.numeric
def test_window_moves_bound_their_optima_and_add_up(route):
    from jaxlns.assignment import from_regions, to_regions
    from jaxlns.lns.candidates import BLOCKS
    from jaxlns.lns.windows import (
        WINDOW,
        assignment_windows,
        compose,
        energy,
        shift_windows,
    )
    from jaxlns.maps.check import grid_clearance
    from jaxlns.plan import Plan, check_plan
    from jaxlns.qp.reference import solve_fixed

    m, p, finder, c, base, search = route
    a0 = to_regions(p, c)
    cands = finder.pressed_shifts(c, base.x, 1) + finder.pressed_shifts(c, base.x, 2) \
        + finder.route_changes(c, [])
    moves = assignment_windows(p, a0, [to_regions(p, n) for n in finder.fresh(cands)])
    found = search.improving(base.x, base.u, moves, batches=100)
    assert len(found) >= 2
    e0 = float(energy(p, base.u).sum())
    n_win = WINDOW - 1
    for mv in found[:12]:  # each an upper bound on its assignment's optimum (Clarabel)
        moved = a0.copy()
        moved[mv.t0 : mv.t0 + n_win] = mv.regions
        exact = solve_fixed(p, moved)
        assert exact.status == "optimal"
        assert e0 - mv.gain >= exact.objective * (1 - 1e-6)
    a, x, u, taken = compose(p, a0, base.x, base.u, found,
                             valid=lambda r: from_regions(r) is not None)
    assert len(taken) >= 2
    value = float(energy(p, u).sum())
    gains = sum(mv.gain for mv in taken)
    assert value == pytest.approx(e0 - gains, rel=1e-9)  # disjoint windows: gains add up
    plan = Plan.found("windows", value, a, x, u)
    report = check_plan(p, plan)
    assert report.valid, report.failures
    assert grid_clearance(m, x).clear
    exact = solve_fixed(p, a)
    assert exact.status == "optimal" and value >= exact.objective * (1 - 1e-6)
    # a window already answered on an unchanged base is not solved again
    qps = search.qps
    assert search.improving(base.x, base.u, moves, batches=100) == []
    assert search.qps == qps
    # one move taken: the windows that hold a waypoint it moved are solved again, the rest
    # are remembered
    one, x1, u1, _ = compose(p, a0, base.x, base.u, found[:1])
    new = from_regions(one)
    again = shift_windows(p, new.path, new.sw, finder.pressure(new, x1, 2), steps=(1,),
                          blocks=(1, 2) + BLOCKS)
    t = found[0].t0
    near = sum(1 for t0, _ in again if t0 + WINDOW - 1 > t and t0 < t + WINDOW - 1)
    search.improving(x1, u1, again, batches=100)
    assert 0 < search.qps - qps <= near < len(again)
    # the window moves of the switches are the search's own switch moves, in windows (and
    # its two stretch moves of every switch, which fit no window)
    want = {(t0, r.tobytes()) for t0, r in assignment_windows(
        p, one, [to_regions(p, n) for n in finder.fresh(finder.pressed_shifts(new, x1, 1))])}
    got = {(t0, r.tobytes()) for t0, r in again}
    assert got <= want and len(want - got) <= 2


def test_the_search_takes_window_moves(route):
    import jaxlns
    from jaxlns.lns.batched import warm_up
    from jaxlns.maps.check import grid_clearance
    from jaxlns.plan import check_plan
    from jaxlns.qp.reference import solve_fixed

    m, p, *_ = route
    warm_up(p)  # the interior-point solver and its windows compiled for this shape
    plan = jaxlns.solve(p, time_limit=8, certify=False)
    assert plan.status == "feasible" and plan.stats["evaluator"] == "box-ipm"
    assert plan.stats["window_qps"] > 0
    assert check_plan(p, plan).valid
    assert grid_clearance(m, plan.x).clear
    # the plan is its assignment's optimum, as Clarabel solves it (certification re-solves
    # what the windows composed)
    assert plan.objective == pytest.approx(solve_fixed(p, plan.regions).objective, rel=1e-6)
    off = jaxlns.solve(p, time_limit=8, certify=False, windows=False)
    assert off.stats["window_qps"] == 0 and check_plan(p, off).valid

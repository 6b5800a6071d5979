"""The interior-point solver of box-region QPs (jaxlns.qp.ipm) against Clarabel on the same
QPs: the assignments batched-lns's search makes on a long route of a Moving AI maze (its
switch moves, feasible and infeasible), and the search that evaluates with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jaxlns.maps import import_map, query

MAPS = Path(__file__).parent / "data" / "maps"


@pytest.fixture(scope="module")
def maze():
    m = import_map(MAPS / "maze-32-32-2.map")
    p = query(m, [28.5, 8.5], [4.5, 24.5])  # cells (28, 8) and (4, 24): 25 regions apart
    assert p.extra["route"]["regions"] > 20
    return m, p


@pytest.fixture(scope="module")
def moves(maze):
    """32 assignments: the route's geometric timings and the search's switch moves from the
    best of them (Clarabel's trajectory), with Clarabel's answer for each."""
    from jaxlns.assignment import to_regions
    from jaxlns.lns.candidates import CandidateSearch
    from jaxlns.qp.reference import solve_fixed

    _, p = maze
    rng = np.random.default_rng(0)
    finder = CandidateSearch(p, 32, rng, {}, time_limit=None, box_ipm=False)
    timed = finder.geometric(4)
    res = [solve_fixed(p, to_regions(p, c)) for c in timed]
    k = int(np.argmin([r.objective for r in res]))
    c, x = timed[k], res[k].x
    mv = finder.slack_moves(c, x) + finder.pressed_shifts(c, x, 1) \
        + finder.pressed_shifts(c, x, 4)
    pick = rng.choice(len(mv), size=min(len(mv), 32 - len(timed)), replace=False)
    cands = np.array([to_regions(p, c) for c in timed]
                     + [to_regions(p, mv[i]) for i in pick])
    return cands, [solve_fixed(p, a) for a in cands]


def test_world_boxes_only_for_axis_aligned_boxes(maze):
    from jaxlns.problem import Region, load_problem
    from jaxlns.qp.boxes import world_boxes

    _, p = maze
    lo, hi = world_boxes(p)
    assert lo.shape == (p.n_regions, 2) and np.all(lo < hi)
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s], [s, c]])
    # one region turned about its centre: a box, but not on the world's axes
    k = next(i for i, r in enumerate(p.regions)
             if np.any(r.A @ p.x0[:2] > r.b) and np.any(r.A @ p.xf[:2] > r.b))
    r = p.regions[k]
    mid = 0.5 * (lo[k] + hi[k])
    regions = list(p.regions)
    regions[k] = Region(r.A @ rot.T, r.b - r.A @ mid + r.A @ rot.T @ mid)
    assert world_boxes(p.replace(regions=regions)) is None
    from jaxlns.envs import generate

    assert world_boxes(generate("hard", 0, 30)) is None  # polygons
    assert world_boxes(load_problem(Path(__file__).parent / "data" / "simple4-T30.json"))


@pytest.mark.numeric
def test_ipm_finds_the_proven_optima(instance):
    from conftest import KNOWN_OPTIMA

    from jaxlns.qp.ipm import BoxSolver
    from jaxlns.qp.reference import solve_fixed

    # simple4-T30 (segment safety): its proven optimum's assignment, two infeasible jumps
    p = instance("simple4-T30")
    rows = np.array([[0] * 9 + [1] * 11 + [2] * 9, [0] * 29, [0] * 14 + [2] * 15])
    res = BoxSolver(p, batch=4).solve(rows)
    assert res.feasible.tolist() == [True, False, False]
    assert res.objective[0] == pytest.approx(KNOWN_OPTIMA["simple4-T30"], rel=1e-6)
    # cross6-T30-waypoint (waypoint safety): switch times on a grid for its shortest paths,
    # against Clarabel; none beats the proven optimum
    import itertools

    from jaxlns.graph import simple_paths

    p = instance("cross6-T30-waypoint")
    K = p.n_assign
    rows = []
    for path in simple_paths(p, 4):
        for sw in itertools.combinations(range(2, K - 1, 4), len(path) - 1):
            rows.append(np.repeat(path, np.diff(np.r_[0, sw, K])))
    rows = np.array(rows)
    ref = [solve_fixed(p, a) for a in rows]
    res = BoxSolver(p, batch=16).solve(rows)
    assert res.feasible.tolist() == [r.status == "optimal" for r in ref]
    assert res.feasible.sum() >= 4
    got = res.objective[res.feasible]
    assert np.allclose(got, [r.objective for r in ref if r.status == "optimal"], rtol=1e-6)
    assert got.min() >= KNOWN_OPTIMA["cross6-T30-waypoint"] * (1 - 1e-6)


@pytest.mark.numeric
def test_ipm_matches_clarabel_on_the_searchs_moves(maze, moves):
    from jaxlns.plan import Plan, check_plan
    from jaxlns.qp.ipm import BoxSolver

    _, p = maze
    cands, ref = moves
    feasible = np.array([r.status == "optimal" for r in ref])
    assert feasible.sum() >= 8 and (~feasible).sum() >= 1  # both kinds are tested
    res = BoxSolver(p, batch=16).solve(cands)  # two batches, the second padded
    assert np.array_equal(res.feasible, feasible)
    for k in np.flatnonzero(feasible):
        assert res.objective[k] == pytest.approx(ref[k].objective, rel=1e-6)
        plan = Plan.found("ipm", float(res.objective[k]), cands[k], res.x[k], res.u[k])
        assert check_plan(p, plan).valid, check_plan(p, plan).failures


def test_the_search_evaluates_a_long_route_with_the_ipm(maze):
    import jaxlns
    from jaxlns.lns.batched import warm_up
    from jaxlns.maps.check import grid_clearance
    from jaxlns.plan import check_plan
    from jaxlns.qp.reference import solve_fixed

    m, p = maze
    warm_up(p)  # the interior-point solver compiled for this shape
    plan = jaxlns.solve(p, time_limit=10, certify=False)
    assert plan.status == "feasible" and plan.stats["evaluator"] == "box-ipm"
    assert check_plan(p, plan).valid
    assert grid_clearance(m, plan.x).clear
    # the plan's objective is its assignment's optimum, as Clarabel solves it
    assert plan.objective == pytest.approx(solve_fixed(p, plan.regions).objective, rel=1e-6)

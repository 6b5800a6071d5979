"""The length bound (jaxlns.length_bound) against independent truth: every simple path of the
region graph enumerated, each with its shortest polyline (jaxlns.route.polyline, its own
Clarabel SOCP), on generated 2-D and 3-D worlds; the proven optima of the public instances;
the closed-form minimum energy; weak duality at multipliers other than Clarabel's; and the
bound inside jaxlns.bound on a map's query, below a feasible plan."""

from __future__ import annotations

import clarabel
import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from jaxlns import bound, length_bound, route
from jaxlns.dynamics import energy_bound
from jaxlns.envs import generate
from jaxlns.graph import path_to_assignment, region_geometry, regions_holding
from jaxlns.maps import import_map, query
from jaxlns.qp.reference import solve_fixed
from tests.conftest import DATA, KNOWN_OPTIMA


def _region_paths(p, cap: int):
    """The shortest polyline's length over the simple region paths from a start region to a
    goal region (at most ``cap`` of them), and whether that was all of them."""
    g = nx.from_numpy_array(np.triu(region_geometry(p).overlap, 1).astype(int))
    d = p.dim
    best, n = np.inf, 0
    for s in regions_holding(p, p.x0[:d]):
        for t in regions_holding(p, p.xf[:d]):
            paths = [[int(s)]] if s == t else nx.all_simple_paths(g, int(s), int(t))
            for path in paths:
                best = min(best, route.polyline(p, path)[1])
                n += 1
                if n >= cap:
                    return best, False
    return best, True


@pytest.mark.parametrize("family,seed", [("simple", 0), ("average", 0), ("hard", 0),
                                         ("building3d", 1)])
def test_shortest_length_is_below_every_region_path(family, seed):
    p = generate(family, seed, T=30)
    L = length_bound.shortest_length(p)
    best, complete = _region_paths(p, cap=300)
    straight = float(np.linalg.norm(p.xf[:p.dim] - p.x0[:p.dim]))
    assert np.isfinite(best) and L >= straight * (1 - 1e-8)
    assert L <= best * (1 + 1e-9), (L, best)
    if complete:
        # the relaxation's own slack on these worlds (its flows split where the graph has
        # cycles): within 10% of the enumerated shortest
        assert L >= 0.9 * best, (L, best)


@pytest.fixture(scope="module")
def maze():
    return import_map(DATA / "maps" / "maze-32-32-2.map")


@pytest.fixture(scope="module")
def maze_queries(maze):
    free = np.argwhere(maze.grid.free)
    rng = np.random.default_rng(3)
    return [query(maze, *(free[rng.integers(len(free), size=2)] + 0.5)) for _ in range(3)]


def test_shortest_length_is_tight_on_a_maze(maze_queries):
    """A maze's corridors leave one way through: the relaxation's length is the length of
    the shortest route's polyline (jaxlns.route), far above the straight distance."""
    for p in maze_queries:
        L = length_bound.shortest_length(p)
        _, length = route.route_length(p)
        assert L == pytest.approx(length, rel=1e-5)
        assert L <= length * (1 + 1e-9)


def test_length_energy_of_the_straight_distance_is_the_minimum_energy(maze_queries):
    """At rest at both ends, the least energy covering the straight distance is the
    closed-form minimum energy (the speed and control bounds do not bind): the scalar speed
    model is the dynamics'."""
    for p in maze_queries:
        straight = float(np.linalg.norm(p.xf[:2] - p.x0[:2]))
        e = energy_bound(p, sound=True)
        assert length_bound.length_energy(p, straight) == pytest.approx(e, rel=2e-3)


@pytest.mark.parametrize("name", ["simple4-T30", "cross6-T30"])
def test_length_bound_is_below_the_proven_optimum(instance, name):
    p = instance(name)
    lb = length_bound.length_bound(p)
    assert energy_bound(p, sound=True) < lb <= KNOWN_OPTIMA[name] * (1 + 1e-9)


def test_dual_values_at_other_multipliers_stay_below(instance):
    """Weak duality: the dual function at any multipliers (Clarabel's perturbed, or random)
    is below the enumerated shortest length and below the proven optimum."""
    rng = np.random.default_rng(0)
    p = generate("average", 0, T=30)
    best, _ = _region_paths(p, cap=300)
    length = length_bound._length_program(p)
    q = instance("simple4-T30")
    energy = length_bound._energy_program(q, length_bound.shortest_length(q),
                                          *length_bound.speed_model(q))
    for prog, above in ((length, best), (energy, KNOWN_OPTIMA["simple4-T30"])):
        n = prog.A.shape[0]
        s = clarabel.DefaultSettings()
        s.verbose = False
        z = np.asarray(clarabel.DefaultSolver(sp.diags(prog.p).tocsc(), prog.q, prog.A, prog.b,
                                              prog.cones(), s).solve().z, float)
        assert length_bound._dual_value(prog, z) <= above * (1 + 1e-9)
        for scale in (1e-3, 1e-1, 1.0, 10.0):
            for _ in range(20):
                v = length_bound._dual_value(prog, z + scale * rng.standard_normal(n))
                assert v <= above * (1 + 1e-9)


def test_where_the_length_bound_does_not_apply(instance):
    p = instance("simple4-T30")
    assert length_bound.applies(p)
    assert length_bound.length_bound(instance("cross6-T30-waypoint")) is None
    assert length_bound.length_bound(p.replace(v_max=None)) is None
    A = np.array(p.A, float)
    A[0, 1] = 0.5  # not the default double integrator
    assert length_bound.speed_model(p.replace(A=A)) is None
    assert length_bound.length_bound(p.replace(A=A)) is None

def test_without_time_for_the_relaxation_dijkstra_bounds_the_length():
    """No time for the relaxation: Dijkstra over the overlaps' boxes, between the straight
    distance and the relaxation; below every region path."""
    p = generate("hard", 0, T=30)
    quick = length_bound.shortest_length(p, time_limit=1e-6)
    full = length_bound.shortest_length(p)
    straight = float(np.linalg.norm(p.xf[:2] - p.x0[:2]))
    assert straight * (1 - 1e-8) <= quick <= full * (1 + 1e-9)
    # a bound in hand that the energy of the route's polyline does not beat by 1%: nothing
    lb = length_bound.length_bound(p)
    top = length_bound.length_energy(p, route.route_length(p)[1])
    assert lb <= top
    assert length_bound.length_bound(p, floor=top / 1.005) is None
    assert length_bound.length_bound(p, floor=0.5 * lb) == pytest.approx(lb, rel=1e-9)


def test_plan_bound_on_a_map_query_is_the_length_bound(maze_queries):
    """On a maze the relaxation is not started in a short time left; the plan's bound is the
    length bound, many times the minimum energy and below a feasible plan's objective."""
    for p in maze_queries:
        lb, source = bound.plan_bound(p, 0.5)
        e = energy_bound(p, sound=True)
        assert source in ("length", "relaxation") and lb >= length_bound.length_bound(p) * (
            1 - 1e-9)
        assert lb > 3 * e
        r, _ = route.route_length(p)
        # a feasible plan: the route, its entries split in proportion to its length
        qp = solve_fixed(p, path_to_assignment(p, r))
        assert np.isfinite(qp.objective) and lb <= qp.objective
        assert bound.plan_bound(p, 0.0)[1] == "energy"

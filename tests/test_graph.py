"""Region graph: overlaps against brute-force geometry, paths, assignments."""

from __future__ import annotations

import itertools

import networkx as nx
import numpy as np
import pytest

from jaxlns import graph
from jaxlns.problem import make_problem

BOX_A = [[1, 0], [0, 1], [-1, 0], [0, -1]]


def box(x0, x1, y0, y1):
    return (BOX_A, [x1, y1, -x0, -y0])


def boxes_problem(boxes, x0=(0.5, 0.5), xf=None, T=12, safety="segment"):
    xf = xf if xf is not None else x0
    return make_problem(
        [box(*b) for b in boxes],
        [*x0, 0, 0],
        [*xf, 0, 0],
        T=T,
        dt=20 / (T - 1),
        u_max=20.0,
        v_max=10.0,
        safety=safety,
    )


def boxes_meet(a, b):
    """Closed boxes (x0, x1, y0, y1) intersect: interval overlap on both axes."""
    return a[0] <= b[1] and b[0] <= a[1] and a[2] <= b[3] and b[2] <= a[3]


def test_overlap_known_boxes():
    boxes = [
        (0, 2, 0, 2),  # 0
        (2, 4, 0, 2),  # 1 touches 0 along an edge
        (4, 5, 2, 3),  # 2 touches 1 at a corner only
        (1, 3, 1, 3),  # 3 overlaps 0 and 1 with interior
        (6, 7, 6, 7),  # 4 disjoint from all
        (2.000001, 3, 5, 6),  # 5 disjoint (by 1e-6 in x from 0; far in y)
    ]
    p = boxes_problem(boxes)
    M = graph.overlap_matrix(p)
    expect = np.array([[boxes_meet(a, b) for b in boxes] for a in boxes])
    assert M.dtype == bool and M.shape == (6, 6)
    np.testing.assert_array_equal(M, expect)
    assert M[0, 1] and M[1, 2] and not M[2, 3] and M[4].sum() == 1
    assert np.all(np.diag(M))


def test_overlap_near_miss_is_disjoint():
    p = boxes_problem([(0, 1, 0, 1), (1 + 1e-6, 2, 0, 1), (0, 1, 1 - 1e-12, 2)])
    M = graph.overlap_matrix(p)
    assert not M[0, 1]
    assert M[0, 2]  # overlapping by 1e-12: within tolerance anyway


@pytest.mark.parametrize("seed", range(3))
def test_overlap_random_boxes_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    boxes = []
    for _ in range(8):
        x0, y0 = np.round(rng.uniform(0, 8, size=2), 1)
        w, h = np.round(rng.uniform(0.5, 3, size=2), 1)
        boxes.append((x0, x0 + w, y0, y0 + h))
    p = boxes_problem(boxes, x0=(boxes[0][0] + 0.1, boxes[0][2] + 0.1))
    M = graph.overlap_matrix(p)
    for i, j in itertools.combinations(range(8), 2):
        assert M[i, j] == boxes_meet(boxes[i], boxes[j]), (i, j, boxes[i], boxes[j])


def test_overlap_rotated_against_sampling():
    """A rotated square against boxes: overlap iff some sampled point lies in both (the
    sampling is fine enough for these clear-cut cases)."""
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    # a square turned 45 degrees, centred at (3, 3), half-width 1: rows n.(p - m) <= 1
    A = np.array([[c, s], [-s, c], [-c, -s], [s, -c]])
    b = A @ np.array([3.0, 3.0]) + 1.0
    regs = [(A, b), box(0, 1.5, 0, 1.5), box(3.5, 5, 3.5, 5), box(4.5, 6, 2.5, 3.5)]
    p = make_problem(regs, [3, 3, 0, 0], [3, 3, 0, 0], T=10, dt=1.0)
    M = graph.overlap_matrix(p)
    g = np.stack(np.meshgrid(np.linspace(0, 6, 301), np.linspace(0, 6, 301)), -1).reshape(-1, 2)
    inside = np.array(
        [np.all(g @ np.asarray(r[0], float).T - np.asarray(r[1]) <= 1e-9, axis=1) for r in regs]
    )
    for i, j in itertools.combinations(range(4), 2):
        assert M[i, j] == bool(np.any(inside[i] & inside[j])), (i, j)
    assert M[0, 2] and not M[0, 1] and not M[0, 3]


def test_region_vertices_and_area():
    v = graph.region_vertices(boxes_problem([(1, 3, 2, 5)], x0=(2, 3)).regions[0])
    assert v.shape == (4, 2)
    assert sorted(map(tuple, v)) == [(1, 2), (1, 5), (3, 2), (3, 5)]
    assert graph.polygon_area(v) == pytest.approx(6.0)


def test_region_graph_attributes():
    p = boxes_problem([(0, 2, 0, 2), (1, 4, 0, 1), (5, 6, 5, 6)])
    G = graph.region_graph(p)
    assert set(G.nodes) == {0, 1, 2}
    assert set(map(frozenset, G.edges)) == {frozenset((0, 1))}
    assert not any(u == v for u, v in G.edges)
    np.testing.assert_allclose(G.nodes[0]["centre"], [1, 1], atol=1e-7)
    assert G.nodes[1]["area"] == pytest.approx(3.0)


def test_start_goal_and_simple_paths_hand_made():
    # a ring 0-1-3, 0-2-3 plus a dead end 4 off 1; start in 0, goal in 3
    boxes = [
        (0, 2, 0, 2),  # 0 start
        (2, 6, 0, 1),  # 1 bottom
        (0, 1, 2, 6),  # 2 left
        (5, 6, 1, 6),  # 3 goal, touches 1 along an edge and 2? no: joined by 5
        (6, 7, 0, 0.5),  # 4 dead end off 1
        (1, 5, 5, 6),  # 5 top: touches 2 and 3
    ]
    p = boxes_problem(boxes, x0=(0.5, 0.5), xf=(5.5, 5.5))
    assert graph.start_regions(p) == [0]
    assert graph.goal_regions(p) == [3]
    paths = graph.simple_paths(p)
    assert paths[0] == [0, 1, 3]
    assert sorted(map(tuple, paths)) == [(0, 1, 3), (0, 2, 5, 3)]
    assert [len(q) for q in paths] == sorted(len(q) for q in paths)
    assert graph.simple_paths(p, max_paths=1) == [[0, 1, 3]]
    G = graph.region_graph(p)
    for path in paths:  # each is a simple path of the graph
        assert len(set(path)) == len(path)
        assert all(G.has_edge(a, b) for a, b in zip(path[:-1], path[1:], strict=True))
    rng = np.random.default_rng(0)
    seen = {tuple(graph.random_path(p, rng)) for _ in range(40)}
    assert seen == {(0, 1, 3), (0, 2, 5, 3)}


def test_paths_single_region_and_disconnected():
    p = boxes_problem([(0, 4, 0, 4), (5, 6, 5, 6)], x0=(1, 1), xf=(3, 3))
    assert graph.simple_paths(p) == [[0]]
    q = boxes_problem([(0, 2, 0, 2), (3, 4, 3, 4)], x0=(1, 1), xf=(3.5, 3.5))
    assert graph.simple_paths(q) == []
    assert graph.random_path(q, np.random.default_rng(0)) is None


def test_simple_paths_accepts_graph():
    p = boxes_problem([(0, 2, 0, 2), (1, 4, 0, 2)], x0=(0.5, 0.5), xf=(3.5, 1))
    G = graph.region_graph(p)
    assert graph.simple_paths(p, graph=G) == [[0, 1]]
    assert isinstance(G, nx.Graph)


@pytest.mark.parametrize("safety", ["segment", "waypoint"])
def test_path_to_assignment(safety):
    p = boxes_problem(
        [(0, 2, 0, 2), (1, 6, 0, 2), (4, 6, 0, 6)], x0=(0.5, 0.5), xf=(5, 5), T=20, safety=safety
    )
    n = 19 if safety == "segment" else 20
    assert p.n_assign == n
    s = graph.path_to_assignment(p, [0, 1, 2])
    assert s.shape == (n,) and s.dtype.kind == "i"
    assert s[0] == 0 and s[-1] == 2
    assert np.all(np.diff(s) >= 0) and set(s.tolist()) == {0, 1, 2}
    s2 = graph.path_to_assignment(p, [0, 1, 2], switch_times=[3, 10])
    np.testing.assert_array_equal(s2, [0] * 3 + [1] * 7 + [2] * (n - 10))
    np.testing.assert_array_equal(graph.path_to_assignment(p, [1]), [1] * n)
    for bad in ([10, 3], [0, 10], [3, n], [3]):
        with pytest.raises(ValueError):
            graph.path_to_assignment(p, [0, 1, 2], switch_times=bad)
    with pytest.raises(ValueError):
        graph.path_to_assignment(p, [0, 1, 7])


def test_path_to_assignment_tight_and_feasible():
    from jaxlns.qp.reference import solve_fixed

    p = boxes_problem([(0, 2, 0, 2), (1, 6, 0, 2), (4, 6, 0, 6)], x0=(0.5, 0.5), xf=(5, 5), T=4)
    s = graph.path_to_assignment(p, [0, 1, 2])  # 3 entries, one each
    np.testing.assert_array_equal(s, [0, 1, 2])
    with pytest.raises(ValueError):
        graph.path_to_assignment(p, [0, 1, 2, 1])
    q = p.replace(T=30, dt=20 / 29)
    res = solve_fixed(q, graph.path_to_assignment(q, [0, 1, 2]))
    assert res.status == "optimal"


def test_public_instance_paths(instance):
    p = instance("cross6-T30")
    paths = graph.simple_paths(p, max_paths=5)
    assert len(paths) == 5 and all(len(q) >= 2 for q in paths)
    assert graph.overlap_matrix(p).sum() == 6 + 2 * 9


def test_regions_holding_is_each_regions_contains():
    """The stacked test of every region at once says what each region's own ``contains``
    says, on points inside, outside and on facets (within the tolerance), for regions of
    different facet counts."""
    from jaxlns.graph import regions_holding
    from jaxlns.problem import Region, box, make_problem

    tri = Region(np.array([[-1.0, 0], [0, -1], [1, 1]]), np.array([0.0, 0, 3]))
    p = make_problem([box(0, 0, 2, 2), tri, box(1, 1, 4, 3)], [0.5, 0.5, 0, 0], [3, 2, 0, 0],
                     T=10, dt=0.1)
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.uniform(-1, 5, (300, 2)), [[2, 2], [1.5, 1.5], [2 + 5e-7, 1], [4, 3]]])
    for q in pts:
        want = [i for i, r in enumerate(p.regions) if r.contains(q)]
        assert regions_holding(p, q).tolist() == want, q
        want = [i for i, r in enumerate(p.regions) if r.contains(q, 0.1)]
        assert regions_holding(p, q, 0.1).tolist() == want, q


def test_bounding_boxes_by_lps_hold_their_regions():
    """A region whose vertices could not be enumerated gets its box from LPs: the vertices'
    box, widened by no more than the LPs' allowance."""
    from jaxlns.envs import generate

    p = generate("hard", 0, T=30)  # rotated polygons
    lo, hi = graph.bounding_boxes(p)
    for k, reg in enumerate(p.regions):
        a, b = graph._lp_box(reg)
        assert np.all(a <= lo[k] + 1e-9) and np.all(b >= hi[k] - 1e-9)
        assert np.allclose(a, lo[k], atol=1e-5) and np.allclose(b, hi[k], atol=1e-5)

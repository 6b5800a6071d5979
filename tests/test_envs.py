"""Generated problems: deterministic, well formed, within each family's shape, feasible."""

from __future__ import annotations

import functools
import json
import subprocess
import sys

import numpy as np
import pytest

from jaxlns import envs, envs3d, graph
from jaxlns.problem import problem_from_dict
from jaxlns.qp.reference import solve_fixed

COUNTS = {"simple": (3, 4), "average": (6, 10), "hard": (12, 30), "building3d": (12, 30),
          "forest3d": (12, 30)}


FAMILIES_2D = tuple(f for f in envs.FAMILIES if f not in envs3d.FAMILIES)


@functools.cache
def gen(family: str, seed: int, T: int = 20, safety: str = "segment"):
    """``envs.generate``, once per argument tuple in this test process (problems are frozen;
    a 3-D world takes about a second, most of it the reader's LPs)."""
    return envs.generate(family, seed, T=T, safety=safety)


@pytest.mark.parametrize("family", envs.FAMILIES)
def test_deterministic_and_seed_dependent(family):
    a = envs.generate(family, 0, T=20).to_json()
    assert a == gen(family, 0).to_json()
    assert a != gen(family, 1).to_json()


def test_deterministic_across_processes():
    code = (
        "from jaxlns import envs; import hashlib;"
        "print(hashlib.sha256(''.join(envs.generate(f, 0, T=20).to_json() "
        "for f in envs.FAMILIES).encode()).hexdigest())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    import hashlib

    here = hashlib.sha256(
        "".join(gen(f, 0).to_json() for f in envs.FAMILIES).encode()
    ).hexdigest()
    assert out.stdout.strip() == here


@pytest.mark.parametrize("family", envs.FAMILIES)
def test_shape_of_family(family):
    lo, hi = COUNTS[family]
    for seed in range(3 if family in envs3d.FAMILIES else 6):
        p = gen(family, seed)
        assert lo <= p.n_regions <= hi, (seed, p.n_regions)
        assert p.name == f"{family}-s{seed}" and p.family == family and p.seed == seed
        assert p.T == 20 and p.dt == pytest.approx(20 / 19)
        assert p.u_max == 20.0 and p.v_max == 10.0
        d = p.dim  # 2, or 3 for the 3-D families
        assert d == (3 if family.endswith("3d") else 2) and p.nx == 2 * d
        np.testing.assert_array_equal(p.R, np.eye(d))
        assert p.A[d, d] == pytest.approx(-0.1) and p.A[0, d] == 1.0
        np.testing.assert_array_equal(p.x0[d:], 0.0)
        np.testing.assert_array_equal(p.xf[d:], 0.0)
        assert np.linalg.norm(p.xf[:d] - p.x0[:d]) >= (4.0 if d == 3 else 8.0)
        assert len(p.obstacles if d == 2 else p.extra["obstacle_boxes"]) >= 1
        # round trip through the validating reader: every region bounded, non-empty
        q = problem_from_dict(json.loads(p.to_json()))
        assert q.to_json() == p.to_json()
        starts, goals = graph.start_regions(p), graph.goal_regions(p)
        assert starts and goals and not set(starts) & set(goals)


def test_simple_has_one_route_average_several():
    for seed in range(5):
        assert len(graph.simple_paths(envs.generate("simple", seed, T=20))) == 1
        assert len(graph.simple_paths(envs.generate("average", seed, T=20), max_paths=5)) >= 2
        assert len(graph.simple_paths(envs.generate("hard", seed, T=20), max_paths=5)) >= 2


def test_hard_has_general_polygons():
    for seed in range(3):
        p = envs.generate("hard", seed, T=20)
        tilted = [
            r for r in p.regions if np.any(np.min(np.abs(r.A), axis=1) > 1e-3)
        ]  # a facet normal with both components non-zero
        assert tilted, seed
        # regions stay clear of the obstacles' interiors: the centroid of each obstacle
        # lies in no region
        for o in p.obstacles:
            c = np.asarray(o).mean(axis=0)
            assert not any(r.contains(c, tol=-1e-9) for r in p.regions)


def test_world_does_not_depend_on_T_or_safety():
    a = envs.generate("average", 5, T=15).to_dict()
    b = envs.generate("average", 5, T=60, safety="waypoint").to_dict()
    assert a["regions"] == b["regions"] and a["obstacles"] == b["obstacles"]
    assert b["safety"] == "waypoint"


@pytest.mark.parametrize("family", envs.FAMILIES)
@pytest.mark.parametrize("safety", ["segment", "waypoint"])
def test_feasible_at_small_T(family, safety):
    # the 3-D worlds (a second each) at one seed and a smaller T
    for seed, T in ([(0, 10)] if family in envs3d.FAMILIES else [(s, 15) for s in range(4)]):
        p = envs.generate(family, seed, T=T, safety=safety)
        ok = False
        for path in graph.simple_paths(p, max_paths=6):
            if len(path) > p.n_assign:
                continue
            res = solve_fixed(p, graph.path_to_assignment(p, path))
            if res.status == "optimal":
                ok = True
                break
        if not ok:  # generate verified a path; it may have been a random one
            rng = np.random.default_rng(0)
            for _ in range(20):
                path = graph.random_path(p, rng)
                if len(path) <= p.n_assign and (
                    solve_fixed(p, graph.path_to_assignment(p, path)).status == "optimal"
                ):
                    ok = True
                    break
        assert ok, (family, seed, safety)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"family": "medium", "seed": 0},
        {"family": "simple", "seed": -1},
        {"family": "simple", "seed": 1.5},
        {"family": "simple", "seed": 0, "T": 3},
        {"family": "simple", "seed": 0, "T": 20.0},
        {"family": "simple", "seed": 0, "safety": "corners"},
    ],
)
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError, match=r"family|seed|T|safety"):
        envs.generate(**kwargs)


def test_redraws_a_world_whose_goal_is_uncovered():
    """average seed 1613 first draws a world whose goal lies outside every region (found by
    hypothesis in test_problem_files_round_trip): generate draws again instead of raising."""
    from jaxlns.graph import goal_regions, start_regions

    for T in (10, 50):
        p = envs.generate("average", 1613, T=T)
        assert start_regions(p) and goal_regions(p)
        assert p.to_dict() == envs.generate("average", 1613, T=T).to_dict()


@pytest.mark.parametrize("family", envs3d.FAMILIES)
def test_3d_worlds_are_boxes_clear_of_the_obstacles(family):
    """The 3-D families' regions are boxes (rows +x, +y, +z, -x, -y, -z) that never enter an
    obstacle box; the region graph's overlap LPs find exactly the pairs of boxes that meet
    (interval arithmetic); start and goal lie in free space; the forest's boxes cover its
    free space (samples outside the obstacles, under the highest region)."""
    rows = np.vstack([np.eye(3), -np.eye(3)]).tolist()
    rng = np.random.default_rng(0)
    for seed in range(3):
        p = gen(family, seed)
        assert all(r.A.tolist() == rows for r in p.regions)
        R = np.array([np.r_[-r.b[3:], r.b[:3]] for r in p.regions])  # (lo, hi) of each box
        O = np.array(p.extra["obstacle_boxes"])
        assert O.shape[1] == 6 and np.all(O[:, 3:] > O[:, :3])
        depth = np.minimum(R[:, None, 3:], O[None, :, 3:]) - np.maximum(R[:, None, :3],
                                                                        O[None, :, :3])
        assert not np.any(np.all(depth > 1e-9, axis=-1)), seed  # no shared volume
        meet = np.all(np.minimum(R[:, None, 3:], R[None, :, 3:])
                      >= np.maximum(R[:, None, :3], R[None, :, :3]) - 1e-9, axis=-1)
        want = {(i, j) for i in range(len(R)) for j in range(i + 1, len(R)) if meet[i, j]}
        assert {tuple(sorted(e)) for e in graph.region_graph(p).edges()} == want, seed
        for q in (p.x0[:3], p.xf[:3]):
            assert not np.any(np.all((q >= O[:, :3]) & (q <= O[:, 3:]), axis=1))
        if family == "forest3d":
            pts = rng.uniform(0, 1, (4000, 3)) * R[:, 3:].max(axis=0)
            free = ~np.any(np.all((pts[:, None] >= O[:, :3]) & (pts[:, None] <= O[:, 3:]),
                                  axis=-1), axis=1)
            inside = np.any(np.all((pts[:, None] >= R[:, :3]) & (pts[:, None] <= R[:, 3:]),
                                   axis=-1), axis=1)
            assert inside[free].mean() > 0.95, seed

"""Maps (SPEC §4.2) against independent truth: the erosion against its definition, the box
cover's invariants on random grids, each reader against the format's rule computed here
directly, the Moving AI scenarios' own optimal lengths, brute-force enumeration on a tiny grid,
and an independent grid check of every plan (a hand-broken plan must fail it)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from jaxlns.dynamics import energy_bound
from jaxlns.length_bound import length_bound
from jaxlns.maps import MapError, import_map, load_map, query, read_scen, save_map
from jaxlns.maps.boxes import cover, erode
from jaxlns.maps.check import grid_clearance, octile_length
from jaxlns.maps.formats import FREE, OCCUPIED, UNKNOWN, Occupancy, read_source, to_world

MAPS = Path(__file__).parent / "data" / "maps"


# ---------------------------------------------------------------------------------------------
# erosion and the cover
# ---------------------------------------------------------------------------------------------
def _erode_by_definition(free: np.ndarray, radius: float) -> np.ndarray:
    """A cell stays when every blocked cell (and every cell outside the grid) is at least
    ``radius`` away, the distance between two closed unit cells: |max(0, |c - o| - 1)|."""
    out = free.copy()
    pad = int(math.ceil(radius)) + 2
    padded = np.pad(~free, pad, constant_values=True)
    blocked = np.argwhere(padded) - pad
    for c in np.argwhere(free):
        gap = np.maximum(0, np.abs(blocked - c) - 1)
        if np.any(np.sqrt((gap ** 2).sum(axis=1)) < radius):
            out[tuple(c)] = False
    return out


@pytest.mark.parametrize("radius", [0.0, 0.4, 1.0, 1.7, 2.5])
def test_erosion_matches_its_definition(radius):
    rng = np.random.default_rng(int(10 * radius))
    for shape in ((14, 17), (7, 8, 6)):
        free = rng.random(shape) > 0.08
        assert np.array_equal(erode(free, radius), _erode_by_definition(free, radius))


def _greedy_reference(free: np.ndarray) -> int:
    """The plain greedy maximal-rectangle cover (first uncovered cell, grow along the first
    axis then the second, no pruning): the count the box cover must not exceed."""
    left = free.copy()
    n = 0
    while left.any():
        i, j = np.argwhere(left)[0]
        i1 = i
        while i1 + 1 < free.shape[0] and free[i1 + 1, j]:
            i1 += 1
        i0 = i
        while i0 - 1 >= 0 and free[i0 - 1, j]:
            i0 -= 1
        j0, j1 = j, j
        while j1 + 1 < free.shape[1] and free[i0:i1 + 1, j1 + 1].all():
            j1 += 1
        while j0 - 1 >= 0 and free[i0:i1 + 1, j0 - 1].all():
            j0 -= 1
        left[i0:i1 + 1, j0:j1 + 1] = False
        n += 1
    return n


def _components(free: np.ndarray) -> int:
    from scipy.ndimage import label

    return int(label(free)[1])  # face-connected cells


def _box_graph_components(boxes: np.ndarray) -> int:
    """Components of the boxes joined where they share cells (a positive overlap)."""
    import networkx as nx

    G = nx.Graph()
    G.add_nodes_from(range(len(boxes)))
    lo, hi = boxes[:, 0], boxes[:, 1]
    for i, j in itertools.combinations(range(len(boxes)), 2):
        if np.all(np.minimum(hi[i], hi[j]) - np.maximum(lo[i], lo[j]) > 0):
            G.add_edge(i, j)
    return nx.number_connected_components(G)


@pytest.mark.parametrize("seed", range(6))
def test_cover_invariants_on_random_grids(seed):
    rng = np.random.default_rng(seed)
    shape = (18, 23) if seed % 3 else (7, 6, 5)
    free = rng.random(shape) > 0.15
    boxes = cover(free)
    covered = np.zeros(shape, int)
    for lo, hi in boxes:
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        assert free[sl].all(), "a box holds a blocked cell"
        covered[sl] += 1
        for k in range(len(shape)):  # maximal: no face can move outward
            for side in (-1, 1):
                lo2, hi2 = list(lo), list(hi)
                if side < 0:
                    lo2[k] -= 1
                else:
                    hi2[k] += 1
                if lo2[k] < 0 or hi2[k] > shape[k]:
                    continue
                assert not free[tuple(slice(a, b) for a, b in zip(lo2, hi2))].all()
    assert np.array_equal(covered > 0, free), "every free cell lies in a box"
    # what the free cells join (through faces), overlapping boxes join
    assert _box_graph_components(boxes) == _components(free)
    if len(shape) == 2:
        assert len(boxes) <= _greedy_reference(free)


def test_public_maps_need_no_more_boxes_than_the_greedy_cover():
    """The counts of the greedy maximal-rectangle cover on these maps (issue 28's table)."""
    for name, most in (("room-32-32-4", 145), ("maze-32-32-2", 62), ("random-32-32-10", 117)):
        m = import_map(MAPS / f"{name}.map")
        assert m.n_regions <= most, name
        assert m.n_regions <= _greedy_reference(m.grid.free)


# ---------------------------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------------------------
def _centre(m, ix, iy) -> np.ndarray:
    g = m.grid
    return to_world(np.array([ix + 0.5, iy + 0.5]) * g.resolution, g.origin)


def _in_some_region(m, p) -> bool:
    return any(r.contains(p, 1e-9) for r in m.regions)


def _write_pgm(path: Path, pixels: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(pixels.astype(np.uint8), mode="L").save(path)


@pytest.mark.parametrize("negate", [0, 1])
@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_ros_yaml_thresholds_negate_origin_and_yaw(tmp_path, negate, yaw):
    rng = np.random.default_rng(3)
    pix = rng.choice([0, 30, 120, 205, 230, 254], size=(9, 12))
    _write_pgm(tmp_path / "m.pgm", pix)
    (tmp_path / "m.yaml").write_text(
        f"image: m.pgm\nresolution: 0.25\norigin: [1.5, -2.0, {yaw}]\nnegate: {negate}\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    m = import_map(tmp_path / "m.yaml")
    # nav2's rule, computed here from the pixels: occ = 1 - p/255 (p/255 when negated)
    occ = pix / 255.0 if negate else 1 - pix / 255.0
    want = np.where(occ > 0.65, OCCUPIED, np.where(occ < 0.196, FREE, UNKNOWN))
    H = pix.shape[0]
    for r in range(H):
        for c in range(pix.shape[1]):
            assert m.grid.state[c, H - 1 - r] == want[r, c]
            p = _centre(m, c, H - 1 - r)
            assert _in_some_region(m, p) == (want[r, c] == FREE)
    # the lower-left pixel's corner sits at the origin
    assert np.allclose(to_world(np.zeros(2), m.grid.origin), [1.5, -2.0])


def test_turtlebot3_world_with_a_robot_radius():
    m = import_map(MAPS / "turtlebot3_world.yaml", robot_radius=0.1)
    from PIL import Image

    pix = np.asarray(Image.open(MAPS / "turtlebot3_world.pgm"), float)
    free = (1 - pix / 255.0) < 0.196
    assert int(free.sum()) == m.stats["free_cells"]
    cells = free[::-1].T
    lo, hi = np.argwhere(cells).min(axis=0) - 4, np.argwhere(cells).max(axis=0) + 5
    kept = np.zeros_like(cells)
    kept[lo[0]:hi[0], lo[1]:hi[1]] = _erode_by_definition(cells[lo[0]:hi[0], lo[1]:hi[1]], 2.0)
    assert np.array_equal(m.eroded(), kept)
    assert m.n_regions <= 122  # issue 28's greedy cover at this radius
    # every region lies in kept cells only: its corners' cells
    for lo, hi in m.cells:
        assert kept[lo[0]:hi[0], lo[1]:hi[1]].all()


def test_moving_ai_cells_and_terrain(tmp_path):
    text = "type octile\nheight 3\nwidth 4\nmap\n.@T.\n..S.\nG.@W\n"
    (tmp_path / "t.map").write_text(text)
    m = import_map(tmp_path / "t.map")
    rows = text.split("map\n")[1].split()
    for y, row in enumerate(rows):  # cell (x, y) is [x, x+1] x [H-1-y, H-y]
        for x, ch in enumerate(row):
            p = np.array([x + 0.5, 3 - 1 - y + 0.5])
            assert _in_some_region(m, p) == (ch in ".GS"), (x, y, ch)


def test_png_and_npy_with_resolution_and_origin(tmp_path):
    occ = np.zeros((6, 8), bool)
    occ[2:4, 3:6] = True
    _write_pgm(tmp_path / "m.png", np.where(occ, 0, 255))
    np.save(tmp_path / "m.npy", occ)
    np.save(tmp_path / "i.npy", occ.astype(int))
    for f in ("m.png", "m.npy", "i.npy"):
        src = read_source(tmp_path / f, resolution=0.5, origin=(2.0, 1.0))
        assert np.array_equal(src.state == OCCUPIED, occ[::-1].T)
        m = import_map(tmp_path / f, resolution=0.5, origin=(2.0, 1.0))
        lo, hi = m.bounds()
        assert np.allclose(lo, [2.0, 1.0]) and np.allclose(hi, [6.0, 4.0])
        assert not _in_some_region(m, np.array([2 + 4.5 * 0.5, 1 + 2.5 * 0.5]))  # occupied
        assert _in_some_region(m, np.array([2.25, 1.25]))


def test_map_file_round_trip(tmp_path):
    m = import_map(MAPS / "maze-32-32-2.map")
    save_map(m, tmp_path / "m.json")
    m2 = load_map(tmp_path / "m.json")
    assert m2.n_regions == m.n_regions
    assert np.array_equal(m2.grid.state, m.grid.state)
    assert all(np.array_equal(a.b, b.b) for a, b in zip(m.regions, m2.regions))
    d = json.loads((tmp_path / "m.json").read_text())
    assert d["format"] == "jaxlns.map/1" and d["robot_radius"] == 0.0


def _dist_to_convex(p: np.ndarray, poly: np.ndarray) -> float:
    """Euclidean distance from ``p`` to a convex polygon (0 inside)."""
    from jaxlns.maps.iris import _ccw, _nearest_on_polygon

    return _nearest_on_polygon(_ccw(poly) - p)[1]


def test_iris_regions_cover_the_free_area_and_keep_the_radius(tmp_path):
    doc = {"format": "jaxlns.obstacles/1", "bounds": [[0, 0], [10, 8]],
           "polygons": [[[2, 2], [4, 2], [4, 6], [2, 6]], [[6, 1], [8, 3], [7, 5]],
                        [[5, 6], [9, 6], [7, 7.5]]]}
    (tmp_path / "o.json").write_text(json.dumps(doc))
    R = 0.2
    m = import_map(tmp_path / "o.json", robot_radius=R)
    polys = [np.array(p, float) for p in doc["polygons"]]
    rng = np.random.default_rng(11)  # fresh samples, not the ones the regions were grown on
    pts = rng.random((2000, 2)) * [10, 8]
    clear = np.array([min(_dist_to_convex(p, q) for q in polys) >= R for p in pts])
    inside_bounds = np.all((pts >= R) & (pts <= np.array([10, 8]) - R), axis=1)
    free = pts[clear & inside_bounds]
    covered = np.array([_in_some_region(m, p) for p in free])
    assert covered.mean() >= 0.97
    for r in m.regions:  # every point of every region keeps the radius
        from jaxlns.graph import region_vertices

        v = region_vertices(r)
        w = rng.dirichlet(np.ones(len(v)), size=50) @ v
        for p in np.vstack([v, w]):
            assert min(_dist_to_convex(p, q) for q in polys) >= R - 1e-7


def test_3d_obstacle_boxes(tmp_path):
    doc = {"format": "jaxlns.obstacles/1", "bounds": [[0, 0, 0], [6, 5, 3]],
           "boxes": [[[2, 0, 0], [3, 3.5, 3]], [[4, 2, 0], [5, 5, 1.5]]]}
    (tmp_path / "b.json").write_text(json.dumps(doc))
    R = 0.25
    m = import_map(tmp_path / "b.json", robot_radius=R)
    assert m.dim == 3
    rng = np.random.default_rng(0)
    boxes = [np.array(b, float) for b in doc["boxes"]]
    pts = rng.random((3000, 3)) * [6, 5, 3]
    for p in pts:
        d = min(np.linalg.norm(np.maximum(0, np.maximum(b[0] - p, p - b[1]))) for b in boxes)
        inside = any(r.contains(p, 1e-9) for r in m.regions)
        if inside:
            assert d >= R - 1e-9
        elif d >= R * math.sqrt(3) + 1e-9 and np.all((p >= R) & (p <= [6 - R, 5 - R, 3 - R])):
            raise AssertionError(f"{p} is clear by far and in no region")


@pytest.mark.parametrize("content, field", [
    ("resolution: 0.05\norigin: [0, 0, 0]\n", "image"),
    ("image: none.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", ""),
    ("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "resolution"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0]\nfree_thresh: 0.9\n", "free_thresh"),
    ("image: m.pgm\nresolution: 0.05\norigin: zero\n", "origin"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "mode"),
    (": : :\n", ""),
])
def test_malformed_ros_yaml_names_the_field(tmp_path, content, field):
    _write_pgm(tmp_path / "m.pgm", np.full((3, 3), 254))
    (tmp_path / "m.yaml").write_text(content)
    with pytest.raises(MapError) as e:
        import_map(tmp_path / "m.yaml")
    assert e.value.field == field
    assert "m.yaml" in str(e.value)


@pytest.mark.parametrize("text, field", [
    ("type octile\nwidth 3\nmap\n...\n", "height"),
    ("type octile\nheight 2\nwidth 3\n...\n...\n", "line 4"),
    ("type octile\nheight 2\nwidth 3\nmap\n...\n", "map"),
    ("type octile\nheight 2\nwidth 3\nmap\n...\n..\n", "row 1"),
    ("type octile\nheight 1\nwidth 3\nmap\n.x.\n", "row 0"),
    ("type octile\nheight 1\nwidth 3\nmap\n@@@\n", ""),
])
def test_malformed_moving_ai_map_names_the_field(tmp_path, text, field):
    (tmp_path / "t.map").write_text(text)
    with pytest.raises(MapError) as e:
        import_map(tmp_path / "t.map")
    assert e.value.field == field


def test_other_bad_sources(tmp_path):
    np.save(tmp_path / "v.npy", np.array([[0, 2], [1, 0]]))
    np.save(tmp_path / "full.npy", np.ones((3, 3), bool))
    (tmp_path / "x.txt").write_text("hello")
    (tmp_path / "o.json").write_text('{"format": "jaxlns.obstacles/1", "bounds": [[0, 0], [1]]}')
    (tmp_path / "p.png").write_bytes(b"not a png")
    cases = {"v.npy": "[0, 1]", "x.txt": "", "o.json": "bounds", "p.png": ""}
    for f, field in cases.items():
        with pytest.raises(MapError) as e:
            import_map(tmp_path / f)
        assert e.value.field == field, f
    with pytest.raises(MapError, match="no free cell"):
        import_map(tmp_path / "full.npy")
    with pytest.raises(MapError) as e:
        import_map(MAPS / "maze-32-32-2.map", robot_radius=5.0)
    assert e.value.field == "--robot-radius"
    with pytest.raises(MapError) as e:
        import_map(MAPS / "maze-32-32-2.map", resolution=2.0)
    assert e.value.field == "--resolution/--origin"


# ---------------------------------------------------------------------------------------------
# queries and scenarios
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def random_map():
    return import_map(MAPS / "random-32-32-10.map")


def test_scen_optimal_lengths_are_the_grids_octile_lengths(random_map):
    """octile_length (used by the benchmarks) against the scenario file's own optima."""
    scen = read_scen(MAPS / "random-32-32-10-random-1.scen")
    free = random_map.grid.free
    for s in scen[::7]:
        a = (s.start[0], s.height - 1 - s.start[1])
        b = (s.goal[0], s.height - 1 - s.goal[1])
        assert octile_length(free, a, b) == pytest.approx(s.optimal, abs=1e-6)


def test_query_ends_and_bad_queries(random_map):
    scen = read_scen(MAPS / "random-32-32-10-random-1.scen")
    from jaxlns.maps import scen_problems

    (s, p), = list(scen_problems(random_map, scen, count=1))
    assert p.name == "random-32-32-10-1"
    assert np.allclose(p.x0[:2], [s.start[0] + 0.5, 32 - 1 - s.start[1] + 0.5])
    assert np.allclose(p.x0[2:], 0) and np.allclose(p.xf[2:], 0)
    assert p.extra["scen"]["optimal_length"] == s.optimal
    assert p.T in (20, 32, 48, 64, 96, 128)
    blocked = np.argwhere(~random_map.grid.free)[0] + 0.5
    with pytest.raises(MapError) as e:
        query(random_map, blocked, p.xf[:2])
    assert e.value.field == "--start" and "obstacle" in str(e.value)
    with pytest.raises(MapError) as e:
        query(random_map, p.x0[:2], [40.0, 3.0])
    assert e.value.field == "--goal" and "outside the map" in str(e.value)


# ---------------------------------------------------------------------------------------------
# plans on maps
# ---------------------------------------------------------------------------------------------
def _brute_force(p):
    from jaxlns.qp.reference import solve_fixed

    best = np.inf
    for s in itertools.product(range(p.n_regions), repeat=p.n_assign):
        r = solve_fixed(p, np.array(s))
        best = min(best, r.objective)
    return best


def test_tiny_grid_plan_is_the_brute_force_optimum(monkeypatch):
    """A 5 x 4 grid with a wall: batched-lns (Clarabel evaluating: no compilation) and the
    MIQP reach the optimum of every assignment enumerated."""
    import jaxlns
    from jaxlns.miqp import solve_miqp

    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    state = np.full((5, 4), FREE, np.int8)
    state[2, 0:3] = OCCUPIED
    m = import_map(Occupancy(state))
    assert m.n_regions == 3
    p = query(m, [0.5, 0.5], [4.5, 0.5], T=6)
    best = _brute_force(p)
    assert np.isfinite(best)
    assert energy_bound(p, sound=True) < length_bound(p) <= best * (1 + 1e-9)
    plan = jaxlns.solve(p, time_limit=8, certify=False)
    assert plan.objective == pytest.approx(best, rel=1e-6)
    r = solve_miqp(p, time_limit=60, isolate=False, mip_gap=1e-7)
    assert r.objective == pytest.approx(best, rel=1e-5)
    assert grid_clearance(m, plan.x).clear


def test_scenario_plans_are_clear_on_the_grid_and_a_broken_plan_is_not(random_map,
                                                                      monkeypatch):
    import jaxlns
    from jaxlns.maps import scen_problems
    from jaxlns.plan import check_plan

    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    scen = read_scen(MAPS / "random-32-32-10-random-1.scen")
    free = random_map.eroded()
    for _, p in scen_problems(random_map, scen[:40:13]):
        # (batched-lns on Clarabel finds its first plan in a fraction of a second; the limit,
        # which a loaded machine's search reaches before it converges, bounds the run time)
        plan = jaxlns.solve(p, time_limit=8, certify=False)
        assert plan.status == "feasible"
        assert check_plan(p, plan).valid
        assert grid_clearance(random_map, plan.x, eroded=free).clear
        assert plan.lower_bound is not None and plan.lower_bound <= plan.objective
    # hand-broken: one waypoint moved to the centre of a blocked cell
    x = plan.x.copy()
    cell = np.argwhere(~free)[len(np.argwhere(~free)) // 2]
    x[p.T // 2, :2] = cell + 0.5
    broken = plan.replace(x=x)
    assert not check_plan(p, broken).valid
    c = grid_clearance(random_map, x, eroded=free)
    assert not c.clear and c.blocked > 0


def test_map_figure_leaves_labels_out_and_keeps_to_the_map(tmp_path):
    from matplotlib.image import AxesImage

    from jaxlns.plot import plot_problem

    m = import_map(MAPS / "room-32-32-4.map")
    p = query(m, [1.5, 1.5], [30.5, 30.5])
    fig = plot_problem(p)
    ax = fig.axes[0]
    assert not ax.texts  # 145 regions: no labels
    assert any(isinstance(a, AxesImage) for a in ax.get_children())  # the grid, drawn
    assert ax.get_xlim() == (0.0, 32.0) and ax.get_ylim() == (0.0, 32.0)
    fig = plot_problem(p, show_labels=True)
    assert len(fig.axes[0].texts) == m.n_regions
    # a ROS map's unknown border is left out of the view: the known cells and a margin
    m = import_map(MAPS / "turtlebot3_world.yaml", robot_radius=0.1)
    g = m.grid
    known = np.argwhere(g.state != UNKNOWN)  # (x, y) cell indices
    lo = np.asarray(g.origin[:2]) + (known.min(axis=0) - 4) * g.resolution
    hi = np.asarray(g.origin[:2]) + (known.max(axis=0) + 5) * g.resolution
    free = np.argwhere(m.eroded())
    a, b = (to_world((free[i] + 0.5) * g.resolution, g.origin) for i in (0, -1))
    ax = plot_problem(query(m, a, b)).axes[0]
    assert np.allclose([ax.get_xlim(), ax.get_ylim()], np.c_[lo, hi])
    assert hi[0] - lo[0] < 0.5 * g.state.shape[0] * g.resolution  # the border: most of it


# ---------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------
def _run(capsys, *argv):
    from jaxlns.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_map_commands(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    m, q, d = tmp_path / "m.json", tmp_path / "q.json", tmp_path / "scen"
    code, out, _ = _run(capsys, "map", "import", MAPS / "random-32-32-10.map", "--out", m)
    assert code == 0 and "regions (boxes)" in out
    code, out, _ = _run(capsys, "map", "query", m, "--start", "11.5", "25.5", "--goal", "7.5",
                        "13.5", "--out", q)
    assert code == 0 and q.exists(), out
    code, out, _ = _run(capsys, "map", "scen", m, MAPS / "random-32-32-10-random-1.scen",
                        "--count", "3", "--out", d)
    assert code == 0 and sorted(f.name for f in d.iterdir()) == [
        "random-32-32-10-1.json", "random-32-32-10-2.json", "random-32-32-10-3.json"]
    r = tmp_path / "r.json"
    code, out, _ = _run(capsys, "solve", d / "random-32-32-10-1.json", "--time-limit", "3",
                        "--quiet", "--out", r)
    assert code == 0, out
    code, out, _ = _run(capsys, "check", d / "random-32-32-10-1.json", r)
    assert code == 0 and out.startswith("valid")
    code, out, _ = _run(capsys, "plot", d / "random-32-32-10-1.json", r, "--out",
                        tmp_path / "f.png")
    assert code == 0 and (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("argv, says", [
    (["map", "import", "MISSING.map"], "no such file"),
    (["map", "import", "BAD.map"], "height"),
    (["map", "import", "FULL.npy"], "no free cell"),
    (["map", "import", "ROOM", "--origin", "1"], "--origin"),
    (["map", "query", "MAP", "--start", "0.5", "0.5", "--goal", "30.5", "30.5"], "--start"),
    (["map", "query", "MAP", "--start", "1", "--goal", "30.5", "30.5"], "--start"),
    (["map", "scen", "MAP", "BAD.scen"], "line 2"),
])
def test_map_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, argv, says):
    (tmp_path / "BAD.map").write_text("type octile\nwidth 3\nmap\n...\n")
    np.save(tmp_path / "FULL.npy", np.ones((2, 2), bool))
    (tmp_path / "BAD.scen").write_text("version 1\n0\tx.map\t32\n")
    m = import_map(MAPS / "room-32-32-4.map")  # (0.5, 0.5) is a wall cell
    save_map(m, tmp_path / "MAP")
    subst = {"MISSING.map": tmp_path / "missing.map", "BAD.map": tmp_path / "BAD.map",
             "FULL.npy": tmp_path / "FULL.npy", "ROOM": MAPS / "room-32-32-4.map",
             "MAP": tmp_path / "MAP", "BAD.scen": tmp_path / "BAD.scen"}
    out = tmp_path / "out"
    code, _, err = _run(capsys, *[subst.get(a, a) for a in argv], "--out", out)
    assert code == 2
    assert err.count("\n") == 1 and says in err, err
    assert not out.exists()


def _route_of(regions) -> list[int]:
    out = [int(regions[0])]
    for r in regions[1:]:
        if int(r) != out[-1]:
            out.append(int(r))
    return out


def test_plan_along_a_route(random_map, monkeypatch):
    """``route=``: the plan keeps to the route, and is no worse than the route's own
    geometric timings solved by Clarabel (the search starts from them)."""
    import jaxlns
    from jaxlns.graph import path_to_assignment
    from jaxlns.options import OptionError
    from jaxlns.qp.reference import solve_fixed
    from jaxlns.route import shortest_routes, timed_routes

    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    p = query(random_map, [11.5, 25.5], [7.5, 13.5])
    routes = [r for r, _ in shortest_routes(p, 3, max_regions=p.n_assign)]
    alt = routes[-1]
    plan = jaxlns.solve(p, time_limit=3, route=alt)
    assert plan.status == "feasible" and _route_of(plan.regions) == alt
    assert plan.stats["route"] == alt
    timed = [solve_fixed(p, path_to_assignment(p, list(r), np.array(sw)))
             for r, sw in timed_routes(p, [alt])]
    assert plan.objective <= min(t.objective for t in timed) * (1 + 1e-7)
    with pytest.raises(OptionError, match="does not hold the start"):
        jaxlns.solve(p, time_limit=1, route=alt[1:])
    with pytest.raises(OptionError, match="twice"):
        jaxlns.solve(p, time_limit=1, route=alt + alt[-1:])
    far = next(r for r in range(p.n_regions) if not
               any(np.array_equal(r, q) for q in alt) and r != alt[0])
    with pytest.raises(OptionError):
        jaxlns.solve(p, time_limit=1, route=[alt[0], far, alt[-1]])


# ---------------------------------------------------------------------------------------------
# routes by geometry, and the planners at scale
# ---------------------------------------------------------------------------------------------
def test_polyline_is_the_shortest_through_the_overlaps(random_map):
    """jaxlns.route.polyline (Clarabel, built by hand) against the same SOCP in cvxpy."""
    import cvxpy as cp

    from jaxlns.graph import box_frame
    from jaxlns.route import min_energy_time, polyline, shortest_routes, switch_times

    p = query(random_map, [11.5, 25.5], [7.5, 13.5])
    _, lo, hi = box_frame(p.regions)
    for route, _ in shortest_routes(p, 3):
        pts, length = polyline(p, route)
        q = cp.Variable((len(route) + 1, 2))
        cons = [q[0] == p.x0[:2], q[-1] == p.xf[:2]]
        for j in range(len(route) - 1):
            a, b = route[j], route[j + 1]
            cons += [q[j + 1] >= np.maximum(lo[a], lo[b]), q[j + 1] <= np.minimum(hi[a], hi[b])]
        ref = cp.Problem(cp.Minimize(cp.sum(cp.norm(q[1:] - q[:-1], 2, axis=1))), cons)
        ref.solve(solver="SCS", eps=1e-9)
        assert length == pytest.approx(ref.value, rel=1e-5)
        for prof in ("min-energy", "uniform"):
            sw = switch_times(p, route, pts, prof)
            assert np.all(np.diff(sw) > 0) and sw[0] >= 1 and sw[-1] <= p.n_assign - 1
    s = np.linspace(0, 1, 11)
    tau = min_energy_time(s)
    assert np.allclose(3 * tau ** 2 - 2 * tau ** 3, s)


def test_representative_points_against_the_cone_program(random_map):
    """FPP's representative points (L-BFGS-B on the smoothed lengths) lie in their overlaps
    and sum the line graph's edges to within 0.5% of the cone program's optimum (cvxpy,
    Clarabel), shorter than the centres; the line graph at them keeps the centres' edges."""
    import cvxpy as cp
    import scipy.sparse as sp

    from jaxlns.graph import box_frame
    from jaxlns.route import line_graph, representative_points

    p = query(random_map, [11.5, 25.5], [7.5, 13.5])
    axes, lo, hi = box_frame(p.regions)
    L = line_graph(p)
    n = len(L.pairs)
    pts = representative_points(p)
    i, j = L.pairs[:, 0], L.pairs[:, 1]
    lo_ov, hi_ov = np.maximum(lo[i], lo[j]), np.minimum(hi[i], hi[j])
    y = pts @ axes.T  # the frame's coordinates, where the overlaps are boxes
    assert pts.shape == (n, 2) and np.all(y >= lo_ov - 1e-9) and np.all(y <= hi_ov + 1e-9)
    W = sp.triu(L.length.tocoo(), k=1).tocoo()
    keep = (W.row < n) & (W.col < n)
    r, c = W.row[keep], W.col[keep]
    x = cp.Variable((n, 2))
    ref = cp.Problem(cp.Minimize(cp.sum(cp.norm(x[r] - x[c], 2, axis=1))),
                     [x >= lo_ov, x <= hi_ov])
    ref.solve(solver="CLARABEL")

    def total(q):
        return float(np.linalg.norm(q[r] - q[c], axis=1).sum())

    assert ref.value * (1 - 1e-6) <= total(y) <= 1.005 * ref.value
    assert total(pts) < total(L.points[:n])
    R = line_graph(p, "representative")
    assert np.allclose(R.points[:n], pts) and (R.length != 0).nnz == (L.length != 0).nnz
    with pytest.raises(ValueError, match="points"):
        line_graph(p, "corners")


def _boxes_problem(boxes, x0, xf):
    from jaxlns.problem import box, make_problem

    return make_problem([box(*lo, *hi) for lo, hi in boxes], np.r_[x0, 0.0, 0.0],
                        np.r_[xf, 0.0, 0.0], T=12, dt=0.5)


def test_refine_inserts_the_region_that_cuts_the_corner_and_drops_a_pass_through():
    """Fast Path Planning's polygonal phase on an L-shaped corridor (A up, B across) with a box C
    over the corner: from [A, B], and from [A, D, B] with D a sliver at the corner crossed in
    no length, it ends at [A, C, B], the shortest of every simple route (each one's shortest
    polyline, enumerated)."""
    import networkx as nx

    from jaxlns.graph import overlap_matrix
    from jaxlns.route import polyline, refine

    A, B, C, D = ([0, 0], [2, 10]), ([0, 8], [10, 10]), ([1.5, 1], [9, 8.5]), \
        ([1.9, 8], [2, 8.1])
    p = _boxes_problem([A, B, C, D], [1, 0.5], [9.5, 9])
    ov = overlap_matrix(p)
    G = nx.Graph([(a, b) for a in range(4) for b in range(a + 1, 4) if ov[a, b]])
    best = min((polyline(p, r)[1], r) for r in nx.all_simple_paths(G, 0, 1))
    assert best[1] == [0, 2, 1]
    for start in ([0, 1], [0, 3, 1]):
        route, pts, length = refine(p, start)
        assert route == [0, 2, 1] and length == pytest.approx(best[0], rel=1e-6)
        assert length < polyline(p, start)[1] - 0.1
        assert np.allclose(pts[0], [1, 0.5]) and np.allclose(pts[-1], [9.5, 9])
    assert refine(p, [0, 2, 1])[0] == [0, 2, 1]  # the shortest stays as it is


def test_the_search_tries_the_refined_routes_on_a_large_map(random_map, monkeypatch):
    """On a map of 100 boxes the routes CandidateSearch.refined gives are routes of the map
    (consecutive regions overlap, the ends hold the start and the goal), new to the routes
    by length; with the time for it the search runs that stage and its plan is no worse
    than any of them at its geometric timing (each solved by Clarabel)."""
    import jaxlns
    from jaxlns.graph import overlap_matrix
    from jaxlns.lns.candidates import CandidateSearch
    from jaxlns.qp.reference import solve_fixed

    p = query(random_map, [25.5, 5.5], [20.5, 15.5])
    f = CandidateSearch(p, 64, np.random.default_rng(0), {}, time_limit=None)
    assert f.large
    cands = f.refined(4)
    known = {c.path for c in f.geometric(4)}
    ov = overlap_matrix(p)
    assert cands and not known & {c.path for c in cands}
    for c in cands:
        r = c.path
        assert all(ov[a, b] for a, b in zip(r[:-1], r[1:])) and len(r) <= f.K
        assert p.regions[r[0]].contains(p.x0[:2]) and p.regions[r[-1]].contains(p.xf[:2])
    # Clarabel evaluates (no compilation); one route searched at a time: the stages end in
    # seconds, the limit only bounds a loaded machine
    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    plan = jaxlns.solve(p, time_limit=40, certify=False, pool=1)
    assert "refined" in [s["stage"] for s in plan.stats["stages"]]
    assert jaxlns.check_plan(p, plan).valid
    from jaxlns.assignment import to_regions

    objs = [solve_fixed(p, to_regions(p, c)) for c in cands]
    best = min(o.objective for o in objs if o.status == "optimal")
    assert plan.objective <= best * (1 + 1e-6)


def test_the_speed_bound_keeps_every_plans_assignment(random_map, monkeypatch):
    """The relaxation's mask drops (entry, region) pairs the speed bound cannot reach; every
    entry of every valid plan, on a map and on generated problems, is kept."""
    import jaxlns
    from jaxlns.bound import allowed_mask

    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    cases = [query(random_map, [11.5, 25.5], [7.5, 13.5], horizon=20.0),
             jaxlns.generate("hard", seed=2, T=30)]
    for p in cases:
        # (the search ends when it has converged, in seconds; the limit bounds a loaded
        # machine's run)
        plan = jaxlns.solve(p, time_limit=10, certify=False)
        assert plan.status == "feasible"
        mask = allowed_mask(p)
        assert mask[np.arange(p.n_assign), plan.regions].all()
    tight = cases[0]
    assert allowed_mask(tight).sum() < allowed_mask(tight.replace(v_max=None)).sum()


def test_long_routes_are_planned_with_clarabel_and_bnb_keeps_its_limit(monkeypatch):
    import time

    import jaxlns
    import jaxlns.bnb as bnb

    m = import_map(MAPS / "maze-32-32-2.map")
    p = query(m, [28.5, 8.5], [4.5, 24.5])  # cells (28, 8) and (4, 24): 25 regions apart
    assert p.extra["route"]["regions"] > 20
    # (the search ends when it has converged, in seconds; the limit bounds a loaded
    # machine's run)
    plan = jaxlns.solve(p, time_limit=10, certify=False, box_ipm=False)
    assert plan.status == "feasible" and plan.stats["evaluator"] == "clarabel"
    assert grid_clearance(m, plan.x).clear
    monkeypatch.setattr(bnb, "MAX_ENTRIES", 100)
    t = time.perf_counter()
    plan = jaxlns.solve(p, "bnb", time_limit=4)
    assert time.perf_counter() - t < 4 + 3
    assert plan.status == "feasible" and plan.stats["bnb"]["status"] == "skipped"
    assert plan.lower_bound is not None and plan.lower_bound <= plan.objective


def test_bound_time_limit_leaves_out_a_relaxation_too_large():
    from jaxlns.bound import lower_bound
    from jaxlns.dynamics import energy_bound

    m = import_map(MAPS / "room-32-32-4.map")
    p = query(m, [1.5, 5.5], [30.5, 28.5])
    r = lower_bound(p, time_limit=1e-3)
    assert r.status == "too large"
    assert r.lower_bound == pytest.approx(energy_bound(p, sound=True))


def test_map_policy_template_and_train_flags(tmp_path, capsys, random_map):
    """``jaxlns train --map MAP.json``'s map problem: T and horizon from the map's long
    queries; the queries ``map scen --T --horizon`` writes are queries of that map."""
    from jaxlns.maps.query import template
    from jaxlns.rl.map import map_fingerprint

    p = template(random_map)
    assert p.T in (20, 32, 48, 64, 96) and p.dt > 0
    scen = read_scen(MAPS / "random-32-32-10-random-1.scen")
    from jaxlns.maps import scen_problems

    h = float(f"{p.dt * (p.T - 1):g}")  # the horizon as train --map prints it
    for _, q in scen_problems(random_map, scen[:3], T=p.T, horizon=h):
        assert map_fingerprint(q) == map_fingerprint(p)
    save_map(random_map, tmp_path / "m.json")
    code, _, err = _run(capsys, "train", "--map", MAPS / "random-32-32-10.map", "--out",
                        tmp_path / "c.ckpt")
    assert code == 2  # a Moving AI file is not a map file
    code, _, err = _run(capsys, "train", "--map", tmp_path / "m.json", "--windows", "3",
                        "--out", tmp_path / "c.ckpt")
    assert code == 2 and "--windows" in err
    code, _, err = _run(capsys, "train", "--family", "average", "--horizon", "3", "--out",
                        tmp_path / "c.ckpt")
    assert code == 2 and "--horizon" in err

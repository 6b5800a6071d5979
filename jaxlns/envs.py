"""Seeded generators of planning problems: the 2-D ``simple``, ``average`` and ``hard``
families and the 3-D ``building3d`` and ``forest3d`` (:mod:`jaxlns.envs3d`).

Each family draws a 2-D world of obstacles whose free space is covered by overlapping convex safe
regions, like the report's Figure 2, and wraps it in the default problem of SPEC §1: the double
integrator with drag 0.1, ``R = I``, ``|u| <= 20``, ``|v| <= 10``, start and goal at rest and a
horizon of 20 s (``dt = 20 / (T - 1)``).

- ``simple``: a 10×10 world, 3–4 axis-aligned corridors in a chain (one route), (1,1) → (9,9).
- ``average``: a 10×10 street grid of 2–3 × 3 corridors with some streets closed, 6–10
  axis-aligned regions and several routes, (1,1) → (9,9).
- ``hard``: a 12×12 world cluttered with rotated rectangles and random convex polygons; 12–30
  general convex regions grown around seed points (a one-step IRIS: one separating line per
  obstacle), with narrow passages and routes of very different cost, (1,1) → (11,11).

- ``building3d``, ``forest3d``: 3-D worlds of boxes (:mod:`jaxlns.envs3d`), 12–30 box regions,
  the 3-D double integrator of the same drag and bounds; their obstacle boxes are kept in the
  extra field ``obstacle_boxes``.

``generate(family, seed)`` is a pure function of its arguments: it draws everything from
``np.random.default_rng(seed)`` and rounds every coordinate, so ``problem.to_json()`` is the same
bytes in every process. Every problem it returns is feasible: a fixed-assignment QP along a
region path was solved to optimality by :func:`jaxlns.qp.reference.solve_fixed`.

One module beyond 500 lines: the 2-D families share the world drawing, the region cover and its
Clarabel check; the 3-D families are :mod:`jaxlns.envs3d`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxlns import envs3d, graph
from jaxlns.problem import SAFETY_MODES, Problem, ProblemError, make_problem
from jaxlns.qp.reference import solve_fixed

FAMILIES = ("simple", "average", "hard", *envs3d.FAMILIES)
#: total horizon of every generated problem, seconds
HORIZON = 20.0
DRAG = 0.1
U_MAX = 20.0
V_MAX = 10.0
#: fewest waypoints: start and goal never share a region and routes cross several regions, so
#: with T <= 4 (at most 3 segments) no drawn world of any family is feasible (every seed tried
#: for simple and average, all but a few for hard); T = 5 works for every seed tried
MIN_T = 5
MAX_T = 100_000
_REGION_COUNTS = {"simple": (3, 4), "average": (6, 10), "hard": (12, 30),
                  "building3d": (12, 30), "forest3d": (12, 30)}
_MAX_WORLDS = 25  # worlds drawn before giving up
_PATHS_TRIED = 4  # shortest paths tried per world, then as many random ones

_BOX_A = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))


def _box(x0: float, x1: float, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray]:
    """``[x0, x1] × [y0, y1]`` as ``(A, b)``, rows +x, +y, -x, -y (as the public instances)."""
    return np.array(_BOX_A), np.array([x1, y1, -x0, -y0], float) + 0.0  # no -0.0


def _u(rng: np.random.Generator, lo: float, hi: float, nd: int = 2) -> float:
    return round(float(rng.uniform(lo, hi)), nd)


# ---------------------------------------------------------------------------------------------
# axis-aligned worlds: regions are boxes, obstacles are the rest of the world
# ---------------------------------------------------------------------------------------------
def _complement_rects(boxes: list[tuple[float, float, float, float]], W: float, H: float):
    """Rectangles covering ``[0,W]×[0,H]`` minus the union of ``boxes`` ((x0, x1, y0, y1)),
    as vertex lists (4, 2): cells of the grid the box edges make, merged along rows, then
    rows merged upwards."""
    xs = sorted({0.0, W, *(b[0] for b in boxes), *(b[1] for b in boxes)})
    ys = sorted({0.0, H, *(b[2] for b in boxes), *(b[3] for b in boxes)})
    xs = [x for x in xs if 0.0 <= x <= W]
    ys = [y for y in ys if 0.0 <= y <= H]

    def covered(cx: float, cy: float) -> bool:
        return any(b[0] <= cx <= b[1] and b[2] <= cy <= b[3] for b in boxes)

    strips: list[list[float]] = []  # [x0, x1, y0, y1], open at the top while extendable
    open_: dict[tuple[float, float], int] = {}
    for j in range(len(ys) - 1):
        cy = 0.5 * (ys[j] + ys[j + 1])
        runs, start = [], None
        for i in range(len(xs) - 1):
            free = not covered(0.5 * (xs[i] + xs[i + 1]), cy)
            if free and start is None:
                start = xs[i]
            if not free and start is not None:
                runs.append((start, xs[i]))
                start = None
        if start is not None:
            runs.append((start, xs[-1]))
        new_open = {}
        for run in runs:
            k = open_.get(run)
            if k is not None:
                strips[k][3] = ys[j + 1]
            else:
                strips.append([run[0], run[1], ys[j], ys[j + 1]])
                k = len(strips) - 1
            new_open[run] = k
        open_ = new_open
    return [np.array([[a, c], [b, c], [b, d], [a, d]]) for a, b, c, d in strips]


def _simple_world(rng: np.random.Generator):
    """A chain of 3 or 4 corridors alternating horizontal / vertical from (1,1) to (9,9)."""
    k = int(rng.integers(3, 5))
    h0, hz = _u(rng, 2.0, 2.6), _u(rng, 2.0, 2.6)
    w1 = _u(rng, 1.4, 2.4)
    if k == 3:
        xa = _u(rng, 4.5, 7.0)
        boxes = [(0.0, xa, 0.0, h0), (xa - w1, xa, 0.0, 10.0), (xa - w1, 10.0, 10.0 - hz, 10.0)]
    else:
        w3 = _u(rng, 2.0, 2.6)
        h2 = _u(rng, 1.4, 2.4)
        xa = _u(rng, 4.0, 10.0 - w3 - 0.8)
        yb = _u(rng, h0 + h2 + 0.8, 7.5)
        boxes = [
            (0.0, xa, 0.0, h0),
            (xa - w1, xa, 0.0, yb),
            (xa - w1, 10.0, yb - h2, yb),
            (10.0 - w3, 10.0, yb - h2, 10.0),
        ]
    if rng.random() < 0.5:  # mirror in the diagonal: start vertical instead
        boxes = [(c, d, a, b) for a, b, c, d in boxes]
    boxes = [tuple(round(v, 2) for v in bx) for bx in boxes]
    return boxes, _complement_rects(boxes, 10.0, 10.0), (1.0, 1.0), (9.0, 9.0)


def _corridors(rng: np.random.Generator, n: int) -> list[tuple[float, float]]:
    """``n`` disjoint corridor intervals across [0, 10]: the two borders (2.0–2.4 wide, so
    (1, 1) and (9, 9) sit inside) and, for n = 3, one narrower street in the middle."""
    lo = (0.0, _u(rng, 2.0, 2.4))
    hi = (_u(rng, 7.6, 8.0), 10.0)
    if n == 2:
        return [lo, hi]
    w = _u(rng, 1.0, 2.0)
    c = _u(rng, lo[1] + 0.8 + w / 2, hi[0] - 0.8 - w / 2)
    return [lo, (round(c - w / 2, 2), round(c + w / 2, 2)), hi]


def _average_world(rng: np.random.Generator):
    """A street grid: vertical corridors ``cols`` × horizontal ``rows``; streets between
    adjacent crossings are closed at random; each corridor's open runs of streets become boxes,
    and long runs are split at a crossing (the two pieces overlap there) up to a target count."""
    nv, nh = [(3, 3), (3, 3), (3, 3), (2, 3), (3, 2)][int(rng.integers(0, 5))]
    cols, rows = _corridors(rng, nv), _corridors(rng, nh)
    # streets: ("h", row j, between cols i, i+1) and ("v", col i, between rows j, j+1)
    streets = [("h", j, i) for j in range(nh) for i in range(nv - 1)]
    streets += [("v", i, j) for i in range(nv) for j in range(nh - 1)]
    n_closed = int(rng.integers(0, 3)) if nv * nh == 9 else 0
    closed = {streets[int(k)] for k in rng.choice(len(streets), size=n_closed, replace=False)}
    runs = []  # (kind, corridor, first crossing, last crossing)
    for kind, n_c, n_along in (("h", nh, nv), ("v", nv, nh)):
        for c in range(n_c):
            start = None
            for a in range(n_along):
                if start is None:
                    start = a
                if a == n_along - 1 or (kind, c, a) in closed:
                    if a > start:
                        runs.append([kind, c, start, a])
                    start = None
    target = int(rng.integers(6, 11))
    while len(runs) < target:
        long = [r for r in runs if r[3] - r[2] >= 2]
        if not long:
            break
        r = long[int(rng.integers(0, len(long)))]
        mid = int(rng.integers(r[2] + 1, r[3]))
        runs.append([r[0], r[1], mid, r[3]])
        r[3] = mid
    boxes = []
    for kind, c, a, e in sorted(runs):
        if kind == "h":
            boxes.append((cols[a][0], cols[e][1], rows[c][0], rows[c][1]))
        else:
            boxes.append((cols[c][0], cols[c][1], rows[a][0], rows[e][1]))
    return boxes, _complement_rects(boxes, 10.0, 10.0), (1.0, 1.0), (9.0, 9.0)


# ---------------------------------------------------------------------------------------------
# cluttered worlds: convex obstacles, regions grown around seed points
# ---------------------------------------------------------------------------------------------
_HARD_SIZE = 12.0


def _convex_hull(pts: np.ndarray) -> np.ndarray:
    """Monotone-chain hull, counter-clockwise, (V, 2)."""
    pts = sorted(map(tuple, np.asarray(pts, float)))

    def half(seq):
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2:
                (ax, ay), (bx, by) = out[-2], out[-1]
                if (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax) > 1e-12:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def _random_obstacle(rng: np.random.Generator, L: float, small: bool = False) -> np.ndarray:
    """A rotated rectangle or a random convex polygon (smaller ones when ``small``)."""
    c = rng.uniform(1.0, L - 1.0, size=2)
    k = 0.6 if small else 1.0
    if rng.random() < 0.5:
        w, h = k * rng.uniform(0.5, 1.2), k * rng.uniform(1.5, 3.5)
        th = rng.uniform(0, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
        poly = corners @ R.T + c
    else:
        r = k * rng.uniform(0.8, 1.6)
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=int(rng.integers(5, 8))))
        rad = r * rng.uniform(0.6, 1.0, size=ang.size)
        poly = _convex_hull(c + np.c_[rad * np.cos(ang), rad * np.sin(ang)])
    return np.round(poly, 3)


def _seg_closest(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
    return a + t * d


def _closest_point(poly: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Closest point of the boundary of convex polygon ``poly`` (V, 2) to ``p`` (outside)."""
    best, bd = poly[0], np.inf
    for k in range(len(poly)):
        q = _seg_closest(p, poly[k], poly[(k + 1) % len(poly)])
        dq = float(np.sum((q - p) ** 2))
        if dq < bd:
            best, bd = q, dq
    return best


def _inside_any(obstacles: list[np.ndarray], pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(P,) bool: point lies inside (or within ``margin`` of) some convex ccw obstacle."""
    out = np.zeros(len(pts), bool)
    for poly in obstacles:
        e = np.roll(poly, -1, axis=0) - poly
        n = np.c_[e[:, 1], -e[:, 0]]  # outward normals of a ccw polygon
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        viol = pts @ n.T - np.sum(n * poly, axis=1)
        out |= np.max(viol, axis=1) <= margin
    return out


def _grow_region(p: np.ndarray, obstacles: list[np.ndarray], L: float):
    """A convex obstacle-free polygon around ``p``: the world box cut by one separating line
    per obstacle not yet excluded, nearest obstacle first (normals rounded to 1e-6, offsets
    rounded down, so the rounding never lets an obstacle in). Returns ``(A, b)`` with only the
    rows that touch the polygon."""
    A = [list(r) for r in _BOX_A]
    b = [L, L, 0.0, 0.0]
    order = sorted(
        range(len(obstacles)),
        key=lambda k: float(np.sum((_closest_point(obstacles[k], p) - p) ** 2)),
    )
    for k in order:
        poly = obstacles[k]
        An, bn = np.array(A), np.array(b)
        if np.any(np.min(poly @ An.T - bn, axis=0) >= -1e-9):
            continue  # one line already puts the whole obstacle outside
        q = _closest_point(poly, p)
        n = q - p
        n = np.round(n / np.linalg.norm(n), 6)
        c = np.floor(float(np.min(poly @ n)) * 1e6) / 1e6
        A.append([float(n[0]), float(n[1])])
        b.append(c)
    A, b = np.array(A), np.array(b) + 0.0
    verts = graph.region_vertices(_RegionLike(A, b))
    active = np.array(
        [np.any(np.abs(verts @ a - bi) <= 1e-7 * (1 + abs(bi))) for a, bi in zip(A, b, strict=True)]
    )
    return A[active], b[active]


class _RegionLike:
    def __init__(self, A: np.ndarray, b: np.ndarray):
        self.A, self.b = A, b


def _clip_to_box(poly: np.ndarray, L: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (V, 2) to ``[0, L]²``."""
    pts = [tuple(p) for p in poly]
    for axis, lim, keep_below in ((0, L, True), (1, L, True), (0, 0.0, False), (1, 0.0, False)):
        out = []
        for k in range(len(pts)):
            p, q = np.array(pts[k]), np.array(pts[(k + 1) % len(pts)])
            pin = p[axis] <= lim if keep_below else p[axis] >= lim
            qin = q[axis] <= lim if keep_below else q[axis] >= lim
            if pin:
                out.append(tuple(p))
            if pin != qin:
                t = (lim - p[axis]) / (q[axis] - p[axis])
                out.append(tuple(p + t * (q - p)))
        pts = out
        if not pts:
            break
    return np.array(pts).reshape(-1, 2)


def _walls(rng: np.random.Generator, L: float):
    """Two walls across the start→goal diagonal, each a chain of rotated rectangles split by
    1–2 narrow gaps (0.45–0.8 wide); the walls stop short of the border at one end or both,
    leaving wide detours. Returns (obstacle polygons, gap centres)."""
    polys, gaps = [], []
    diag = np.array([1.0, 1.0]) / np.sqrt(2.0)
    for f in (_u(rng, 0.3, 0.4, 3), _u(rng, 0.6, 0.7, 3)):
        centre = np.array([L * f, L * f])
        th = np.pi * 0.75 + rng.uniform(-0.3, 0.3)
        d = np.array([np.cos(th), np.sin(th)])
        if abs(d @ diag) > 0.6:  # keep it across the diagonal
            d = np.array([-1.0, 1.0]) / np.sqrt(2.0)
        nrm = np.array([-d[1], d[0]])
        half = 0.5 * rng.uniform(0.45, 0.7)  # half thickness
        # extent along d from the centre to the border, in both directions
        ext = []
        for sgn in (1.0, -1.0):
            ts = [
                (lim - centre[a]) / (sgn * d[a])
                for a in range(2)
                for lim in (0.0, L)
                if abs(d[a]) > 1e-9 and (lim - centre[a]) / (sgn * d[a]) > 0
            ]
            ext.append(min(ts))
        ends = np.array([ext[0], -ext[1]])
        # open one end (a detour) or both
        open_end = int(rng.integers(0, 3))  # 0: +d end open, 1: -d end open, 2: both
        if open_end in (0, 2):
            ends[0] -= rng.uniform(1.2, 2.2)
        if open_end in (1, 2):
            ends[1] += rng.uniform(1.2, 2.2)
        n_gaps = int(rng.integers(1, 3))
        cuts = np.sort(rng.uniform(ends[1] + 1.0, ends[0] - 1.0, size=n_gaps))
        if n_gaps == 2 and cuts[1] - cuts[0] < 1.5:
            cuts = cuts[:1]
        widths = rng.uniform(0.45, 0.8, size=len(cuts))
        stops = [ends[1]]
        for c, w in zip(cuts, widths, strict=True):
            stops += [c - w / 2, c + w / 2]
            gaps.append(centre + c * d)
        stops.append(ends[0])
        for a, b in zip(stops[0::2], stops[1::2], strict=True):
            if b - a < 0.3:
                continue
            corners = [
                centre + a * d - half * nrm,
                centre + b * d - half * nrm,
                centre + b * d + half * nrm,
                centre + a * d + half * nrm,
            ]
            poly = _clip_to_box(np.array(corners), L)
            if len(poly) >= 3:
                polys.append(np.round(poly, 3))
    return polys, gaps


def _hard_world(rng: np.random.Generator):
    """Two walls with narrow gaps across the diagonal plus random clutter (none near start or
    goal); regions grown from the start, the goal, the gaps, then uncovered free sample points
    until the free space is covered (at most 30); regions whose samples are all covered by
    others are dropped again."""
    L = _HARD_SIZE
    start, goal = np.array([1.0, 1.0]), np.array([L - 1.0, L - 1.0])
    ends = np.array([start, goal])
    obstacles, gaps = _walls(rng, L)
    obstacles = [o for o in obstacles if not _inside_any([o], ends, margin=0.9).any()]
    n_clutter = int(rng.integers(3, 7))
    tries = 0
    while n_clutter and tries < 200:
        tries += 1
        poly = _clip_to_box(_random_obstacle(rng, L, small=True), L)
        if len(poly) < 3 or _inside_any([poly], ends, margin=0.9).any():
            continue
        if gaps and _inside_any([poly], np.array(gaps), margin=0.6).any():
            continue  # keep the gaps open
        obstacles.append(np.round(poly, 3))
        n_clutter -= 1
    samples = rng.uniform(0.0, L, size=(800, 2))
    samples = samples[~_inside_any(obstacles, samples, margin=0.02)]
    regions: list[tuple[np.ndarray, np.ndarray]] = []
    cover: list[np.ndarray] = []
    covered = np.zeros(len(samples), bool)
    seeds = [start, goal, *gaps]
    n_fixed = len(seeds)
    lo, hi = _REGION_COUNTS["hard"]
    while len(regions) < hi:
        if seeds:
            p = seeds.pop(0)
            recentre = False
        else:
            idx = np.flatnonzero(~covered)
            if idx.size == 0:
                break
            p = samples[int(idx[int(rng.integers(0, idx.size))])]
            recentre = True
        A, b = _grow_region(p, obstacles, L)
        if recentre:  # regrow from the Chebyshev centre: rounder regions
            c, _ = graph.chebyshev_centre(A, b)
            A2, b2 = _grow_region(c, obstacles, L)
            if np.all(A2 @ p - b2 <= 0):
                A, b = A2, b2
        inside = np.all(samples @ A.T - b <= 1e-9, axis=1)
        if any(
            A.shape == R[0].shape and np.allclose(A, R[0]) and np.allclose(b, R[1]) for R in regions
        ):
            covered |= inside  # the same region again: nothing new
            continue
        regions.append((A, b))
        cover.append(inside)
        covered |= inside
    # drop redundant regions (all their samples covered elsewhere), smallest first
    keep = list(range(len(regions)))
    counts = np.sum(cover, axis=0)
    for k in sorted(range(n_fixed, len(regions)), key=lambda k: int(cover[k].sum())):
        if len(keep) <= lo:
            break
        if np.all(counts[cover[k]] >= 2):
            keep.remove(k)
            counts = counts - cover[k]
    return [regions[k] for k in keep], obstacles, tuple(start), tuple(goal)


# ---------------------------------------------------------------------------------------------
# the public generator
# ---------------------------------------------------------------------------------------------
def _draw_world(family: str, rng: np.random.Generator):
    if family == "simple":
        boxes, obstacles, s, g = _simple_world(rng)
        return [_box(*bx) for bx in boxes], obstacles, s, g
    if family == "average":
        boxes, obstacles, s, g = _average_world(rng)
        return [_box(*bx) for bx in boxes], obstacles, s, g
    if family in envs3d.FAMILIES:
        return envs3d.draw_world(family, rng)
    return _hard_world(rng)


def _feasible(problem: Problem, rng: np.random.Generator, need_routes: int) -> bool:
    """Whether the world has ``need_routes`` start→goal paths and a fixed-assignment QP along
    one of a few paths (shortest ones, then random ones) is solved to optimality."""
    G = graph.region_graph(problem)
    paths = graph.simple_paths(problem, max_paths=max(_PATHS_TRIED, need_routes), graph=G)
    if len(paths) < need_routes:
        return False
    tries = paths[:_PATHS_TRIED]
    for _ in range(_PATHS_TRIED):
        p = graph.random_path(problem, rng, graph=G)
        if p is not None:
            tries.append(p)
    for path in tries:
        if len(path) > problem.n_assign:
            continue
        res = solve_fixed(problem, graph.path_to_assignment(problem, path))
        if res.status == "optimal":
            return True
    return False


def generate(family: str, seed: int, T: int = 100, safety: str = "segment") -> Problem:
    """A feasible problem of ``family`` (one of :data:`FAMILIES`) drawn from ``seed``, with
    ``T`` waypoints (``dt = 20 / (T - 1)``) and ``safety`` mode "segment" or "waypoint".

    The same arguments give the same problem, byte for byte; the world does not depend on ``T``
    or ``safety`` unless its first draw was infeasible at that ``T``. Raises ``ValueError`` for
    bad arguments (``T`` outside :data:`MIN_T`..:data:`MAX_T`) and ``RuntimeError`` when no
    feasible world was found in a bounded number of draws."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(T, bool) or not isinstance(T, (int, np.integer)):
        raise ValueError(f"T must be an integer, got {T!r}")
    if T < MIN_T:
        raise ValueError(
            f"T must be >= {MIN_T} for the generated families, got {T}: start and goal lie in "
            f"different regions and every route crosses several of them, so with fewer "
            f"waypoints the generator finds no feasible world (a problem file may have any "
            f"T >= 2)")
    if T > MAX_T:
        raise ValueError(f"T must be <= {MAX_T}, got {T}")
    if safety not in SAFETY_MODES:
        raise ValueError(f"safety must be 'segment' or 'waypoint', got {safety!r}")
    seed, T = int(seed), int(T)
    rng = np.random.default_rng(seed)
    lo, hi = _REGION_COUNTS[family]
    need_routes = 1 if family == "simple" else 2
    for _ in range(_MAX_WORLDS):
        regions, obstacles, start, goal = _draw_world(family, rng)
        if not lo <= len(regions) <= hi:
            continue
        boxes = None
        if family in envs3d.FAMILIES:  # obstacle boxes, not the polygons of "obstacles"
            boxes, obstacles = [[float(v) for v in b] for b in obstacles], []
        try:
            problem = make_problem(
                regions,
                x0=[*start, *[0.0] * len(start)],  # at rest
                xf=[*goal, *[0.0] * len(goal)],
                T=T,
                dt=HORIZON / (T - 1),
                u_max=U_MAX,
                v_max=V_MAX,
                safety=safety,
                obstacles=obstacles,
                name=f"{family}-s{seed}",
                family=family,
                seed=seed,
            )
        except ProblemError as e:
            if e.field not in ("x0", "xf"):
                raise
            continue  # the start or the goal lies outside every drawn region: draw again
        if boxes is not None:  # an unknown field, kept as read (plain finite JSON: no check)
            problem = dataclasses.replace(problem, extra={"obstacle_boxes": boxes})
        starts, goals = graph.start_regions(problem), graph.goal_regions(problem)
        if set(starts) & set(goals):
            continue
        if _feasible(problem, rng, need_routes):
            return problem
    raise RuntimeError(
        f"no feasible {family} world found for seed {seed} at T={T} in {_MAX_WORLDS} draws"
    )

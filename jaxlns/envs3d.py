"""Seeded 3-D worlds of :func:`jaxlns.envs.generate`: the ``building3d`` and ``forest3d``
families.

Both are made of axis-aligned boxes ``(xmin, ymin, zmin, xmax, ymax, zmax)``: the safe regions
are boxes of R³ (rows +x, +y, +z, -x, -y, -z) that cover the free space, overlapping where it
connects, and the obstacles are boxes too, kept in the problem's extra field
``obstacle_boxes`` (for drawing only; the SPEC's ``obstacles`` field holds 2-D polygons).

- ``building3d``: a building of 2–3 storeys, 12 × 10 m, 3 m a storey. Each storey has a
  corridor along x and 1–3 rooms on either side, each room joined to the corridor by a door
  (a box through the wall, overlapping room and corridor), some neighbouring rooms by a door
  in their shared wall; floors are 0.4 m slabs, crossed by 1–2 shafts per pair of storeys (a
  box through the slab, overlapping the rooms or corridors it joins). Regions: the rooms,
  corridors, doors and shafts (12–30). Obstacles drawn: the slabs, as boxes around the
  shafts' holes. Start in a room of the ground floor, goal in a room of the top floor on the
  other side of the corridor.
- ``forest3d``: a 12 × 12 × 6 m box with 7–10 vertical trunks (square, 0.6–1.0 m; the one
  near the middle of the start-goal diagonal 1.2–1.6 m) and 5–9
  horizontal branches (0.3 m thick, 2–4 m long, 1.2–4.8 m up); the free space is covered by
  boxes grown from seed points until they meet an obstacle or the border on every side (an
  axis-aligned IRIS: the start, the goal, then uncovered free samples), redundant boxes
  dropped (12–30 regions). Start near (1, 1, 1), goal near (11, 11, 4.5).

Every draw uses only the ``rng`` passed in and rounds every coordinate to 0.01 m, so the same
seed gives the same file byte for byte.
"""

from __future__ import annotations

import numpy as np

FAMILIES = ("building3d", "forest3d")

Box = tuple[float, float, float, float, float, float]

_STOREY = 3.0  # storey height (m)
_SLAB = 0.4  # floor slab thickness
_WALL = 0.4  # wall thickness
_DOOR_W, _DOOR_H = 1.0, 2.1
_BUILDING = (12.0, 10.0)  # x, y extent
_FOREST = (12.0, 12.0, 6.0)


def box_region(b: Box) -> tuple[np.ndarray, np.ndarray]:
    """A box as ``(A, b)``, rows +x, +y, +z, -x, -y, -z (no -0.0 entries)."""
    lo, hi = np.array(b[:3], float), np.array(b[3:], float)
    A = np.vstack([np.eye(3), -np.eye(3) + 0.0])
    return A, np.concatenate([hi, -lo]) + 0.0


def _r(v: float) -> float:
    return round(float(v), 2) + 0.0


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return _r(rng.uniform(lo, hi))


def _rounded(b) -> Box:
    return tuple(_r(v) for v in b)  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------
# the building
# ---------------------------------------------------------------------------------------------
def _room_cuts(rng: np.random.Generator, n: int, W: float) -> list[float]:
    """x of the walls between ``n`` rooms side by side across [0, W] (jittered even split)."""
    return [_r(W * k / n + rng.uniform(-0.6, 0.6)) for k in range(1, n)]


def building_world(rng: np.random.Generator):
    """Regions (boxes as ``(A, b)``), obstacle boxes, start and goal of one building."""
    W, D = _BUILDING
    t, m = _WALL, 0.2  # walls; margin to the outer walls
    while True:
        F = int(rng.integers(2, 4))
        rooms_per = [[int(rng.integers(1, 4)) for _ in range(2)] for _ in range(F)]
        n_rooms = sum(sum(r) for r in rooms_per)
        n_shafts = F - 1
        # corridor + rooms + their doors, + shafts: at most 30 regions, with room for the
        # optional doors between rooms
        if 12 <= F + 2 * n_rooms + n_shafts <= 27:
            break
    cy0 = _u(rng, 4.0, 4.6)
    cy1 = _r(cy0 + rng.uniform(1.6, 2.1))
    sides = {0: (m, cy0 - t), 1: (cy1 + t, D - m)}  # y extents of the rooms: south, north
    boxes: list[Box] = []
    rooms: dict[tuple[int, int, int], Box] = {}
    corridors: list[Box] = []
    for f in range(F):
        z0, z1 = f * _STOREY + _SLAB / 2, (f + 1) * _STOREY - _SLAB / 2
        corridor = _rounded((m, cy0, z0, W - m, cy1, z1))
        corridors.append(corridor)
        boxes.append(corridor)
        for side in (0, 1):
            n = rooms_per[f][side]
            cuts = [0.0, *_room_cuts(rng, n, W), W]
            ylo, yhi = sides[side]
            for k in range(n):
                xlo = cuts[k] + (t / 2 if k > 0 else m)
                xhi = cuts[k + 1] - (t / 2 if k < n - 1 else m)
                room = _rounded((xlo, ylo, z0, xhi, yhi, z1))
                rooms[(f, side, k)] = room
                boxes.append(room)
                # the door to the corridor: through the wall, 0.3 into each side
                xc = _u(rng, xlo + 0.7, xhi - 0.7)
                wy = (cy0 - t, cy0) if side == 0 else (cy1, cy1 + t)
                boxes.append(_rounded((xc - _DOOR_W / 2, wy[0] - 0.3, z0, xc + _DOOR_W / 2,
                                       wy[1] + 0.3, z0 + _DOOR_H)))
            if n > 1 and rng.random() < 0.5:  # a door between two neighbouring rooms
                k = int(rng.integers(0, n - 1))
                yc = _u(rng, ylo + 0.7, yhi - 0.7)
                x = cuts[k + 1]
                boxes.append(_rounded((x - t / 2 - 0.3, yc - _DOOR_W / 2, z0, x + t / 2 + 0.3,
                                       yc + _DOOR_W / 2, z0 + _DOOR_H)))
    shafts: list[Box] = []
    for f in range(F - 1):  # the shafts from storey f up to f + 1
        z0, z1 = f * _STOREY + _SLAB / 2, (f + 2) * _STOREY - _SLAB / 2
        n_sh = 1 + int(rng.random() < 0.5 and len(boxes) + F - 1 - f < 30)
        ends = [int(e) for e in rng.permutation(2)[:n_sh]]
        for e in ends:  # at the west or east end of the corridor
            x0 = _u(rng, m + 0.1, m + 1.0) if e == 0 else _u(rng, W - m - 2.6, W - m - 1.7)
            shafts.append(_rounded((x0, cy0 + 0.15, z0, x0 + 1.5, cy1 - 0.15, z1)))
            boxes.append(shafts[-1])
    # start in a room of the ground floor, goal in a room of the top floor across the corridor
    s_side = int(rng.integers(0, 2))
    s_room = rooms[(0, s_side, int(rng.integers(0, rooms_per[0][s_side])))]
    g_room = rooms[(F - 1, 1 - s_side, int(rng.integers(0, rooms_per[F - 1][1 - s_side])))]

    def inside(b: Box) -> tuple[float, float, float]:
        return (_r((b[0] + b[3]) / 2), _r((b[1] + b[4]) / 2), _r(b[2] + 1.0))

    slabs = []
    for f in range(1, F):  # the slab under storey f, with the holes of its shafts
        holes = [b for b in shafts if b[2] < f * _STOREY < b[5]]
        slabs += _slab_pieces(W, D, f * _STOREY - _SLAB / 2, f * _STOREY + _SLAB / 2, holes)
    return [box_region(b) for b in boxes], slabs, inside(s_room), inside(g_room)


def _slab_pieces(W: float, D: float, z0: float, z1: float, holes: list[Box]) -> list[Box]:
    """The slab ``[0, W] x [0, D] x [z0, z1]`` less the (x, y) rectangles of ``holes``, as
    boxes: the grid of the holes' edges, its cells outside every hole merged along x."""
    xs = sorted({0.0, W, *(h[0] for h in holes), *(h[3] for h in holes)})
    ys = sorted({0.0, D, *(h[1] for h in holes), *(h[4] for h in holes)})
    out: list[Box] = []
    for y0, y1 in zip(ys, ys[1:]):
        run = None  # the x interval of the piece being merged
        for x0, x1 in zip(xs, xs[1:]):
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            hole = any(h[0] < cx < h[3] and h[1] < cy < h[4] for h in holes)
            if not hole:
                run = (run[0] if run else x0, x1)
            if run and (hole or x1 == xs[-1]):
                out.append(_rounded((run[0], y0, z0, run[1], y1, z1)))
                run = None
    return out


# ---------------------------------------------------------------------------------------------
# the forest
# ---------------------------------------------------------------------------------------------
def _inside_boxes(boxes: list[Box], pts: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(P,) bool: points within ``margin`` of some box."""
    if not boxes:
        return np.zeros(len(pts), bool)
    B = np.array(boxes)
    lo, hi = B[:, None, :3] - margin, B[:, None, 3:] + margin
    return np.any(np.all((pts[None] >= lo) & (pts[None] <= hi), axis=-1), axis=0)


def grow_box(p: np.ndarray, obstacles: list[Box], world: np.ndarray, step: float = 0.5) -> Box:
    """The box grown from the point ``p`` by turns in the six directions (+x, -x, +y, -y,
    +z, -z), each turn by at most ``step``, until every side meets an obstacle or the border
    of ``[0, world]`` (an axis-aligned, one-step-at-a-time IRIS)."""
    lo, hi = np.array(p, float), np.array(p, float)
    B = np.array(obstacles, float).reshape(-1, 6)
    olo, ohi = B[:, :3], B[:, 3:]
    moved = True
    while moved:
        moved = False
        for a in range(3):
            others = [k for k in range(3) if k != a]
            # obstacles whose cross-section meets the box's (open intervals)
            meet = np.all((olo[:, others] < hi[others]) & (ohi[:, others] > lo[others]), axis=1)
            for sign in (1, -1):
                if sign > 0:
                    ahead = meet & (olo[:, a] >= hi[a] - 1e-9)
                    limit = min([world[a], *olo[ahead, a]])
                    new = min(hi[a] + step, limit)
                    if new > hi[a] + 1e-9:
                        hi[a], moved = new, True
                else:
                    ahead = meet & (ohi[:, a] <= lo[a] + 1e-9)
                    limit = max([0.0, *ohi[ahead, a]])
                    new = max(lo[a] - step, limit)
                    if new < lo[a] - 1e-9:
                        lo[a], moved = new, True
                meet = np.all((olo[:, others] < hi[others]) & (ohi[:, others] > lo[others]),
                              axis=1)
    return _rounded((*lo, *hi))


def forest_world(rng: np.random.Generator):
    """Regions (boxes as ``(A, b)``), obstacle boxes, start and goal of one forest."""
    L, _, Hz = _FOREST
    world = np.array(_FOREST)
    start = (1.0, 1.0, 1.0)
    goal = (L - 1.0, L - 1.0, _u(rng, 3.5, 5.0))
    ends = np.array([start, goal])
    # an old tree on the start-goal diagonal, then the others anywhere
    c = L / 2 + rng.uniform(-0.8, 0.8, size=2)
    h = 0.5 * rng.uniform(1.2, 1.6)
    trunks: list[Box] = [_rounded((c[0] - h, c[1] - h, 0.0, c[0] + h, c[1] + h, Hz))]
    n_trunks, tries = int(rng.integers(7, 11)), 0
    while len(trunks) < n_trunks and tries < 500:
        tries += 1
        c = rng.uniform(1.5, L - 1.5, size=2)
        h = 0.5 * rng.uniform(0.6, 1.0)
        if np.min(np.abs(ends[:, :2] - c).max(axis=1)) < h + 1.0:
            continue
        if any(np.abs(np.array([(b[0] + b[3]) / 2, (b[1] + b[4]) / 2]) - c).max() < h + 1.3
               for b in trunks):
            continue
        trunks.append(_rounded((c[0] - h, c[1] - h, 0.0, c[0] + h, c[1] + h, Hz)))
    branches: list[Box] = []
    n_br, tries = int(rng.integers(5, 10)), 0
    while len(branches) < n_br and tries < 200:
        tries += 1
        tr = trunks[int(rng.integers(0, len(trunks)))]
        a = int(rng.integers(0, 2))  # along x or y
        sgn = 1 if rng.random() < 0.5 else -1
        length, z = rng.uniform(2.0, 4.0), rng.uniform(1.2, 4.8)
        c = [(tr[0] + tr[3]) / 2, (tr[1] + tr[4]) / 2]
        lo, hi = [c[0] - 0.15, c[1] - 0.15, z - 0.15], [c[0] + 0.15, c[1] + 0.15, z + 0.15]
        if sgn > 0:
            hi[a] = min(L, c[a] + length)
        else:
            lo[a] = max(0.0, c[a] - length)
        br = _rounded((*lo, *hi))
        if _inside_boxes([br], ends, margin=0.8).any():
            continue
        branches.append(br)
    obstacles = trunks + branches
    samples = np.round(rng.uniform(0.0, 1.0, size=(1500, 3)) * world, 2)
    samples = samples[~_inside_boxes(obstacles, samples, margin=0.02)]
    regions: list[Box] = []
    cover: list[np.ndarray] = []
    covered = np.zeros(len(samples), bool)
    seeds = [np.array(start), np.array(goal)]
    n_fixed = len(seeds)
    while len(regions) < 30:
        if seeds:
            p = seeds.pop(0)
        else:
            idx = np.flatnonzero(~covered)
            if idx.size == 0:
                break
            p = samples[int(idx[int(rng.integers(0, idx.size))])]
        b = grow_box(p, obstacles, world)
        inside = np.all((samples >= np.array(b[:3]) - 1e-9) & (samples <= np.array(b[3:]) + 1e-9),
                        axis=1)
        covered |= inside
        if b in regions:
            continue
        regions.append(b)
        cover.append(inside)
    # drop redundant boxes (all their samples covered elsewhere), smallest first
    keep = list(range(len(regions)))
    counts = np.sum(cover, axis=0)
    for k in sorted(range(n_fixed, len(regions)), key=lambda k: int(cover[k].sum())):
        if len(keep) <= 12:
            break
        if np.all(counts[cover[k]] >= 2):
            keep.remove(k)
            counts = counts - cover[k]
    return [box_region(regions[k]) for k in keep], obstacles, start, goal


def draw_world(family: str, rng: np.random.Generator):
    """``(regions, obstacle boxes, start, goal)`` of one world of a 3-D ``family``."""
    return building_world(rng) if family == "building3d" else forest_world(rng)

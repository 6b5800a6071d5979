"""Occupancy grids to overlapping axis-aligned boxes: erosion by the robot's radius and a
greedy cover of the free cells by maximal boxes (2-D and 3-D; host side, numpy).

Cells are indexed ``(i0, i1[, i2])`` in array order; a box is ``(lo, hi)``, integer cell
indices with ``hi`` exclusive, so it covers the cells ``lo <= i < hi``. :mod:`jaxlns.maps`
places cells in the world.

The cover (:func:`cover`):

1. **Greedy maximal boxes.** Free cells are visited in array order; at the first uncovered one,
   a box grows from the cell along each axis in turn as far as the free cells allow (both
   ways), for every order of the axes, and the grown box that covers the most uncovered cells
   is kept. Every box is maximal (no face can move outward), so neighbouring boxes overlap
   wherever the free cells let two boxes share cells: a switch between them is an area, not a
   shared edge.
2. **Redundant boxes dropped:** smallest first, a box whose every cell another box covers.
3. **Bridges.** Two boxes that only touch along a face (no shared cell), where the cells
   across that face are free and no chain of overlapping boxes joins them, get the maximal box
   grown from those cells added: whatever the free cells join through their faces, a chain of
   boxes with positive overlaps joins too. Redundant boxes are dropped again, keeping those
   chains. (Bridging every touching pair instead adds 15-20% more boxes on cluttered grids,
   more than the plain greedy cover has; on rooms and mazes neither adds any. On random
   clutter of a quarter of the cells or more, the bridges alone can take the count past the
   plain greedy cover's, which joins nothing by overlaps.)

Every free cell lies in a box and no box holds a non-free cell (both tested).
"""

from __future__ import annotations

import itertools

import numpy as np

__all__ = ["cover", "erode", "summed_area"]


def erode(free: np.ndarray, radius: float) -> np.ndarray:
    """The free cells whose whole cell keeps ``radius`` (in cell units) from every non-free
    cell and from the grid's outside: bool, the shape of ``free``.

    A cell ``c`` stays free when for every blocked cell ``o`` the distance between the two
    closed unit cells, ``|max(0, |c - o| - 1)|`` (Euclidean over the axes), is at least
    ``radius``: a disk (ball) of that radius centred anywhere in a kept cell misses every
    blocked cell. Exact for the cells-as-squares model; stricter than nav2's inflation, which
    measures between cell centres. ``radius <= 0`` returns ``free`` unchanged."""
    free = np.asarray(free, bool)
    if radius <= 0:
        return free.copy()
    from scipy.ndimage import binary_dilation, distance_transform_edt

    # the offsets o with |max(0, |o| - 1)| < radius are the 3x3(x3) block of offsets grown by
    # the open disk (ball) of the radius: dilate by the block, then keep the cells whose
    # centre is at least the radius from every dilated cell's centre (one distance transform)
    blocked = np.pad(~free, 1, constant_values=True)  # outside the grid is not free
    block = binary_dilation(blocked, structure=np.ones((3,) * free.ndim, bool))
    pad = int(np.ceil(radius)) + 1
    block = np.pad(block, pad, constant_values=True)
    dist = distance_transform_edt(~block)
    inner = tuple(slice(pad + 1, pad + 1 + n) for n in free.shape)
    return free & (dist[inner] >= radius)


def summed_area(a: np.ndarray) -> np.ndarray:
    """The summed-area table of ``a`` with a zero border: ``S[i+1, j+1] = a[:i+1, :j+1].sum()``
    (any dimension); int64."""
    s = np.asarray(a, np.int64)
    for k in range(s.ndim):
        s = np.cumsum(s, axis=k)
    return np.pad(s, [(1, 0)] * s.ndim)


def _box_sum(S: np.ndarray, lo, hi) -> int:
    """Sum of the cells ``lo <= i < hi`` from the summed-area table ``S``."""
    d = len(lo)
    total = 0
    for corner in itertools.product((0, 1), repeat=d):
        idx = tuple(hi[k] if c else lo[k] for k, c in enumerate(corner))
        sign = (-1) ** (d - sum(corner))
        total += sign * int(S[idx])
    return total


def _slab_sums(S: np.ndarray, lo, hi, axis: int) -> np.ndarray:
    """For every index ``i`` along ``axis``, the sum over the box ``lo..hi`` with its ``axis``
    range replaced by ``[i, i+1)``: (n_axis,)."""
    d = S.ndim
    n = S.shape[axis] - 1
    out = np.zeros(n, np.int64)
    for corner in itertools.product((0, 1), repeat=d - 1):
        idx: list = []
        sign = 1
        it = iter(corner)
        for k in range(d):
            if k == axis:
                idx.append(slice(None))
            else:
                c = next(it)
                idx.append(hi[k] if c else lo[k])
                sign *= 1 if c else -1
        line = S[tuple(idx)]
        out += sign * (line[1:] - line[:-1])
    return out


def _grow(S_blocked: np.ndarray, lo, hi, order) -> tuple[list, list]:
    """The box ``lo..hi`` grown along each axis of ``order`` in turn, both ways, as far as the
    blocked cells (summed-area table ``S_blocked``) allow."""
    lo, hi = list(lo), list(hi)
    for axis in order:
        bad = _slab_sums(S_blocked, lo, hi, axis) > 0
        below = np.flatnonzero(bad[: lo[axis]])
        above = np.flatnonzero(bad[hi[axis]:])
        lo[axis] = int(below[-1]) + 1 if len(below) else 0
        hi[axis] = hi[axis] + int(above[0]) if len(above) else len(bad)
    return lo, hi


def _maximal(S_blocked, lo, hi, orders) -> list[tuple[list, list]]:
    """Maximal boxes grown from ``lo..hi``, one per axis order (duplicates removed); each is
    grown until no face can move (a second pass catches an axis that a later one freed)."""
    out = []
    for order in orders:
        a, b = _grow(S_blocked, lo, hi, order)
        while True:
            a2, b2 = _grow(S_blocked, a, b, order)
            if (a2, b2) == (a, b):
                break
            a, b = a2, b2
        if (a, b) not in out:
            out.append((a, b))
    return out


def cover(free: np.ndarray) -> np.ndarray:
    """Overlapping boxes covering every ``True`` cell of ``free`` (2-D or 3-D), none holding a
    ``False`` cell: int (K, 2, d), ``[lo, hi]`` per box (``hi`` exclusive). See the module's
    docstring for the three steps. Empty (0, 2, d) when no cell is free."""
    free = np.asarray(free, bool)
    d = free.ndim
    if not free.any():
        return np.zeros((0, 2, d), int)
    S_blocked = summed_area(~free)
    orders = list(itertools.permutations(range(d)))
    uncovered = free.copy()
    boxes: list[tuple[list, list]] = []
    flat_uncovered = uncovered.reshape(-1)  # a view: covering cells updates it
    pos = 0
    while True:
        step = int(np.argmax(flat_uncovered[pos:]))
        pos += step
        if not flat_uncovered[pos]:
            break
        idx = np.unravel_index(pos, free.shape)
        seed_lo = [int(i) for i in idx]
        seed_hi = [i + 1 for i in seed_lo]
        best, best_n = None, -1
        for a, b in _maximal(S_blocked, seed_lo, seed_hi, orders):
            n = int(uncovered[tuple(slice(x, y) for x, y in zip(a, b))].sum())
            if n > best_n:
                best, best_n = (a, b), n
        a, b = best
        uncovered[tuple(slice(x, y) for x, y in zip(a, b))] = False
        boxes.append(best)
    boxes = _drop_redundant(free.shape, boxes)
    boxes = _bridge(free, S_blocked, boxes, orders)
    return np.array([[a, b] for a, b in boxes], int).reshape(-1, 2, d)


def _drop_redundant(shape, boxes: list) -> list:
    """``boxes`` less those, smallest first, whose every cell the others cover."""
    count = np.zeros(shape, np.int32)
    sl = [tuple(slice(x, y) for x, y in zip(a, b)) for a, b in boxes]
    for s in sl:
        count[s] += 1
    vol = [int(np.prod(np.subtract(b, a))) for a, b in boxes]
    keep = np.ones(len(boxes), bool)
    for k in np.argsort(vol, kind="stable"):
        if count[sl[k]].min() >= 2:
            count[sl[k]] -= 1
            keep[k] = False
    return [bx for bx, k in zip(boxes, keep) if k]


def _bridge(free, S_blocked, boxes: list, orders) -> list:
    """Add, for each pair of boxes that touch along a face without sharing a cell where the
    cells on both sides of the touching part are free, and that no chain of overlapping boxes
    joins yet, the maximal box grown from those cells (:func:`touching_faces`); then drop,
    smallest first, every box whose cells the others cover and whose removal splits no such
    chain."""
    if len(boxes) < 2:
        return boxes
    arr = np.array([[a, b] for a, b in boxes], int)
    pairs = [(i, j) for i, j, lo, hi in touching_faces(arr) if _box_sum(S_blocked, lo, hi) == 0]
    if not pairs:
        return boxes
    parent = list(range(len(boxes)))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def join(a: int, b: int) -> None:
        parent[find(a)] = find(b)

    lo, hi = arr[:, 0], arr[:, 1]
    for i in range(len(boxes)):  # components of the overlap graph (shared cells)
        share = np.all(np.minimum(hi[i], hi[i + 1:]) - np.maximum(lo[i], lo[i + 1:]) > 0, axis=1)
        for j in np.flatnonzero(share) + i + 1:
            join(i, int(j))
    out = list(boxes)
    added = False
    for i, j in pairs:
        if find(i) == find(j):
            continue
        a_lo, a_hi = _cross_slab(arr, i, j)
        for a, b in _maximal(S_blocked, a_lo, a_hi, orders[:1]):
            out.append((a, b))
            parent.append(len(parent))
            join(len(out) - 1, i)
            join(i, j)
            added = True
    return _drop_redundant_connected(free.shape, out) if added else out


def _drop_redundant_connected(shape, boxes: list) -> list:
    """:func:`_drop_redundant` keeping the overlap graph's components: a box is dropped only
    when the others cover its cells and the boxes it overlaps stay joined without it."""
    import networkx as nx

    arr = np.array([[a, b] for a, b in boxes], int)
    lo, hi = arr[:, 0], arr[:, 1]
    G = nx.Graph()
    G.add_nodes_from(range(len(boxes)))
    for i in range(len(boxes)):
        share = np.all(np.minimum(hi[i], hi[i + 1:]) - np.maximum(lo[i], lo[i + 1:]) > 0, axis=1)
        G.add_edges_from((i, int(j)) for j in np.flatnonzero(share) + i + 1)
    count = np.zeros(shape, np.int32)
    sl = [tuple(slice(x, y) for x, y in zip(a, b)) for a, b in boxes]
    for s in sl:
        count[s] += 1
    vol = [int(np.prod(np.subtract(b, a))) for a, b in boxes]
    for k in np.argsort(vol, kind="stable"):
        if count[sl[k]].min() < 2:
            continue
        nb = list(G.neighbors(k))
        H = G.subgraph([v for v in G if v != k])
        if len(nb) > 1 and not all(nx.has_path(H, nb[0], v) for v in nb[1:]):
            continue
        count[sl[k]] -= 1
        G.remove_node(k)
    return [boxes[k] for k in sorted(G.nodes)]


def _cross_slab(arr: np.ndarray, i: int, j: int):
    """The cells of boxes ``i`` and ``j`` on both sides of their touching face."""
    for _, _, lo, hi in touching_faces(arr[[i, j]]):
        return lo, hi
    raise ValueError("boxes do not touch")  # pragma: no cover


def touching_faces(arr: np.ndarray):
    """Pairs of boxes (int (K, 2, d)) that touch along a face of positive measure without
    sharing a cell: yields ``(i, j, lo, hi)`` with ``lo..hi`` the cells of both boxes next to
    the touching part (a slab two cells thick across the face)."""
    lo, hi = arr[:, 0], arr[:, 1]
    K, d = lo.shape[0], lo.shape[1]
    for i in range(K):
        # j > i touching i along axis k: hi_i[k] == lo_j[k] (or the reverse), ranges of the
        # other axes overlapping with positive length
        for k in range(d):
            others = [a for a in range(d) if a != k]
            ov = np.ones(K, bool)
            for a in others:
                ov &= (np.minimum(hi[i, a], hi[:, a]) - np.maximum(lo[i, a], lo[:, a])) > 0
            for side in (0, 1):
                touch = (lo[:, k] == hi[i, k]) if side == 0 else (hi[:, k] == lo[i, k])
                for j in np.flatnonzero(ov & touch):
                    if j <= i:
                        continue
                    s_lo = [0] * d
                    s_hi = [0] * d
                    for a in others:
                        s_lo[a] = int(max(lo[i, a], lo[j, a]))
                        s_hi[a] = int(min(hi[i, a], hi[j, a]))
                    face = int(hi[i, k]) if side == 0 else int(lo[i, k])
                    s_lo[k], s_hi[k] = face - 1, face + 1
                    yield int(i), int(j), s_lo, s_hi

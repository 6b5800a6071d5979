"""The strategy library of a map policy: the training labels' whole assignments (:class:`Library`,
each label also reversed in time by :func:`both_ways`), the nearest to a query
(:func:`nearest`), their ends re-routed to the query's start and goal regions where they lie
elsewhere (:func:`graft_table`), their switch times moved to the query (:func:`retime_rows`),
the moves of a
route's switch times (:func:`switch_moves`), and the merge of the library's candidates with the
beam's (:func:`merge`)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from jaxlns.route import cut_loops

#: most strategies a checkpoint's library holds (the first labels, in training order)
LIBRARY_MAX = 8192
#: the candidates' sources in ``plan.stats["source"]``: the library, the beam, the query's own
#: shortest routes by length
LIBRARY, BEAM, ROUTES = 0, 1, 2
SOURCES = ("library", "beam", "routes")


@functools.lru_cache(maxsize=64)
def _offsets(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The move patterns of :func:`switch_moves` for ``k`` switches, in order: ``(kind (P,),
    offset (P, k))`` — kind 0 adds the offset, kind 1 / 2 puts the first / second runner-up at
    the switch marked 1 in the offset."""
    eye = np.eye(k, dtype=int)
    rows, kinds = [np.zeros((1, k), int)], [0]

    def add(block, kind=0):
        rows.append(block)
        kinds.extend([kind] * len(block))

    add(eye, 1)
    add(-eye)
    add(eye)
    add(eye, 2)
    add(-2 * eye)
    add(2 * eye)
    add(np.array([[d] * k for d in (-1, 1, -2, 2)]))
    pairs = [np.eye(k, dtype=int)[j] * d1 + np.eye(k, dtype=int)[j + 1] * d2
             for j in range(k - 1) for d1 in (-1, 1) for d2 in (-1, 1)]
    if pairs:
        add(np.array(pairs))
    for d in (-3, 3, -4, 4):
        add(d * eye)
    return np.array(kinds), np.concatenate(rows)


def switch_moves(sw: np.ndarray, alt: np.ndarray, K: int) -> np.ndarray:
    """Switch-time vectors near ``sw`` (a route's real switches, (k,)), the likeliest first:
    ``sw`` itself, each switch replaced by its runner-up, each moved by ±1, replaced by its
    second runner-up, moved by ±2, all moved together by ±1, ±2, pairs of neighbours moved by
    ±1, then each by ±3 and ±4; only strictly increasing vectors within 1..K-1. (M, k)."""
    k = len(sw)
    if k == 0:
        return np.zeros((1, 0), int)
    kinds, off = _offsets(k)
    moves = np.asarray(sw, int)[None, :] + np.where(kinds[:, None] == 0, off, 0)
    for kind, col in ((1, 0), (2, 1)):
        rows = np.flatnonzero(kinds == kind)
        j = np.argmax(off[rows], axis=1)
        moves[rows, j] = np.asarray(alt, int)[j, col]
    ok = np.all(moves >= 1, axis=1) & np.all(moves <= K - 1, axis=1)
    if k > 1:
        ok &= np.all(np.diff(moves, axis=1) > 0, axis=1)
    return first_of_each(moves[ok])


ROW_HASH = np.random.default_rng(0).integers(1, 2**62, size=4096)


def first_index(rows: np.ndarray) -> np.ndarray:
    """The indices of the first occurrence of each distinct row of ``rows`` (M, n) int, in
    order (rows told apart by a random 64-bit projection: np.unique's row comparison took
    0.2 ms a call)."""
    if len(rows) < 2:
        return np.arange(len(rows))
    h = rows.astype(np.int64) @ ROW_HASH[: rows.shape[1]]
    _, first = np.unique(h, return_index=True)
    return np.sort(first)


def first_of_each(rows: np.ndarray) -> np.ndarray:
    """``rows`` (M, n) int without repeats, first occurrences in order (:func:`first_index`)."""
    return rows[first_index(rows)] if len(rows) >= 2 else rows


class Library(NamedTuple):
    """The strategy library: the training labels' queries and whole strategies (host arrays).

    features: (n, 2d) float32, each label's start and goal positions (x0[:d], xf[:d]);
    assignment: (n, K) int16, its batched-lns assignment; positions: (n, P, d) float32, the
    positions of its planned trajectory (P waypoints), from which :func:`retime_rows` moves its
    switch times to a new query (None: a library without them, whose strategies are used as
    they are)."""

    features: np.ndarray
    assignment: np.ndarray
    positions: np.ndarray | None = None

    @staticmethod
    def empty(d: int, K: int) -> Library:
        return Library(np.zeros((0, 2 * d), np.float32), np.zeros((0, K), np.int16))

    @staticmethod
    def of(labels, d: int, K: int, limit: int = LIBRARY_MAX) -> Library:
        """The library of ``labels`` (objects with ``query``, ``regions`` and ``x``, as
        :class:`jaxlns.rl.map_train.Label`), the first ``limit`` of them."""
        labels = list(labels)[:limit]
        if not labels:
            return Library.empty(d, K)
        f = np.array([np.r_[lab.query.x0[:d], lab.query.xf[:d]] for lab in labels], np.float32)
        a = np.array([np.asarray(lab.regions).reshape(K) for lab in labels], np.int16)
        x = np.array([np.asarray(lab.x)[:, :d] for lab in labels], np.float32)
        return Library(f, a, x)

    @property
    def n(self) -> int:
        """The number of strategies."""
        return int(self.assignment.shape[0])


def both_ways(lib: Library, d: int) -> Library:
    """The library with each label also reversed in time: the query from its goal to its
    start, the assignment read backwards (segment or waypoint ``t`` becomes ``K-1-t``), the
    trajectory's positions backwards. Training queries are drawn with start and goal alike,
    so the reverse of a label is as likely a query as the label; its strategy is a candidate
    like any other (the batched QP solves it for the query's own dynamics and checks it).
    Twice the strategies for no labelling time."""
    if not lib.n:
        return lib
    f = np.concatenate([lib.features, np.c_[lib.features[:, d:], lib.features[:, :d]]])
    a = np.concatenate([lib.assignment, lib.assignment[:, ::-1]])
    x = None if lib.positions is None else \
        np.concatenate([lib.positions, lib.positions[:, ::-1]])
    return Library(f, a, x)


class Switches(NamedTuple):
    """The library's strategies as routes and switch points, padded (host arrays; ``S`` the
    most switches of any strategy, at least 1), for :func:`retime_rows`.

    route: (n, S+1) regions in order (-1 past the route's end); cut: (n, S) the switch times,
    the first entry of each next region (K past the end); n_sw: (n,) switches; point: (n, S,
    d) the trajectory's positions at its switches; mid: (n, S) the length of the polyline
    through the switch points from the first to each; profile: (n, P) the fraction of the
    trajectory's arc length covered at each waypoint, strictly increasing from 0 to 1;
    moving: (n,) the trajectory moves at all."""

    route: np.ndarray
    cut: np.ndarray
    n_sw: np.ndarray
    point: np.ndarray
    mid: np.ndarray
    profile: np.ndarray
    moving: np.ndarray


def switch_table(assignment: np.ndarray, positions: np.ndarray) -> Switches:
    """The :class:`Switches` of strategies ``assignment`` (n, K) and their trajectories'
    ``positions`` (n, P, d)."""
    a = np.asarray(assignment, int)
    x = np.asarray(positions, float)
    n, K = a.shape
    P = x.shape[1]
    change = np.diff(a, axis=1) != 0
    n_sw = change.sum(axis=1)
    S = max(1, int(n_sw.max(initial=0)))
    r, c = np.nonzero(change)  # row-major: each row's switches in order
    rank = np.arange(len(r)) - np.r_[0, np.cumsum(n_sw)][r]
    cut = np.full((n, S), K, int)
    cut[r, rank] = c + 1
    route = np.full((n, S + 1), -1, int)
    route[:, 0] = a[:, 0]
    route[r, rank + 1] = a[r, c + 1]
    point = x[np.arange(n)[:, None], np.minimum(cut, P - 1)]
    seg = np.linalg.norm(np.diff(point, axis=1), axis=2) * (np.arange(1, S) < n_sw[:, None])
    mid = np.c_[np.zeros(n), np.cumsum(seg, axis=1)]
    arc = np.c_[np.zeros(n), np.cumsum(np.linalg.norm(np.diff(x, axis=1), axis=2), axis=1)]
    end = arc[:, -1:]
    moving = end[:, 0] > 0
    # strictly increasing (a waypoint at rest repeats its predecessor's arc length)
    profile = (arc + 1e-9 * end * np.arange(P)) / np.where(moving, end[:, 0], 1.0)[:, None] \
        / (1 + 1e-9 * (P - 1))
    return Switches(route, cut, n_sw, point, mid, profile, moving)


def retime_rows(tab: Switches, rows: np.ndarray, x0, xf, K: int) -> np.ndarray:
    """Strategies ``rows`` of ``tab`` with their switch times moved to the query ``x0 ->
    xf``: ``(len(rows), K)`` assignments, the same routes.

    A rest-to-rest trajectory over a fixed horizon covers its path with much the same profile
    of progress over time whatever the path's length, so each strategy's trajectory gives its
    profile (the fraction of its arc length covered at each waypoint); the new query's path is
    estimated as the polyline from ``x0`` through the trajectory's switch points (its
    positions at the switches, in the overlaps of consecutive regions) to ``xf``; each switch
    moves to the waypoint where the profile reaches the switch point's fraction of that
    polyline (linear between waypoints, rounded). The training query's own switch times fit a
    new start and goal only where the legs to them keep their lengths; these follow the new
    legs (measured in docs/policies.md). Switch times stay strictly increasing within
    ``1..K-1``; a strategy without switches, or one the horizon cannot retime (or whose
    trajectory does not move), keeps its own."""
    rows = np.asarray(rows, int)
    m = len(rows)
    n_sw, o, mid, prof = tab.n_sw[rows], tab.point[rows], tab.mid[rows], tab.profile[rows]
    d = o.shape[2]
    S, P = o.shape[1], prof.shape[1]
    ar = np.arange(m)
    last = np.maximum(n_sw - 1, 0)
    first = np.linalg.norm(o[:, 0] - np.asarray(x0, float)[:d], axis=1)
    total = first + mid[ar, last] + np.linalg.norm(o[ar, last] - np.asarray(xf, float)[:d],
                                                   axis=1)
    frac = (first[:, None] + mid) / np.where(total > 0, total, 1.0)[:, None]
    i = np.clip((prof[:, None, :] < frac[:, :, None]).sum(axis=2), 1, P - 1)
    p0 = np.take_along_axis(prof, i - 1, axis=1)
    p1 = np.take_along_axis(prof, i, axis=1)
    t = i - 1 + np.clip((frac - p0) / np.maximum(p1 - p0, 1e-300), 0.0, 1.0)
    step = np.arange(S)
    sw = np.clip(np.rint(t).astype(int), 1, K - 1)
    sw = np.maximum.accumulate(sw - step, axis=1) + step  # strictly increasing
    real = step[None, :] < n_sw[:, None]
    ok = tab.moving[rows] & (total > 0) & (np.where(real, sw, 0).max(axis=1) <= K - 1)
    sw = np.where(ok[:, None], np.where(real, sw, K), tab.cut[rows])
    j = (sw[:, None, :] <= np.arange(K)[None, :, None]).sum(axis=2)
    return np.take_along_axis(tab.route[rows], j, axis=1)


def retime(assignment, positions, x0, xf) -> np.ndarray:
    """One strategy (``assignment`` (K,), its trajectory's ``positions`` (P, d)) retimed to
    the query ``x0 -> xf`` (:func:`retime_rows`): ``(K,)``."""
    a = np.asarray(assignment, int)[None]
    return retime_rows(switch_table(a, np.asarray(positions, float)[None]), [0], x0, xf,
                       a.shape[1])[0]


class RegionPaths(NamedTuple):
    """Shortest region paths of a map between region centres (host arrays, :func:`region_paths`):
    ``dist`` (N, N) their lengths (inf: not joined), ``pred`` (N, N) each path's predecessor
    (negative at its source), ``centres`` (N, d), ``points`` (N, N, d) the overlap point of each
    pair of regions (where two routes' regions switch)."""

    dist: np.ndarray
    pred: np.ndarray
    centres: np.ndarray
    points: np.ndarray

    def path(self, a: int, b: int) -> list[int]:
        """The regions from ``a`` to ``b`` (both included)."""
        out = [int(b)]
        while out[-1] != a:
            out.append(int(self.pred[a, out[-1]]))
        return out[::-1]


def region_paths(adj: np.ndarray, centres: np.ndarray, points: np.ndarray) -> RegionPaths:
    """:class:`RegionPaths` of the overlap graph ``adj`` (N, N) bool, each edge as long as the
    distance of its regions' ``centres`` (one Dijkstra search from every region)."""
    c = np.asarray(centres, float)
    i, j = np.nonzero(np.triu(adj, 1))
    w = np.maximum(np.linalg.norm(c[i] - c[j], axis=1), 1e-12)
    n = len(c)
    g = sp.csr_matrix((w, (i, j)), shape=(n, n))
    dist, pred = dijkstra(g, directed=False, return_predecessors=True)
    return RegionPaths(dist, pred, c, np.asarray(points, float))


def _joins(paths: RegionPaths, route: np.ndarray, n: np.ndarray, p, ends: np.ndarray,
           head: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where routes ``route`` (m, S+1), padded past their ``n`` (m,) regions, best join the
    shortest region path from the position ``p`` (through one of the regions ``ends``,
    indices; ``head``) or to it (else): the route region that makes the whole shortest
    (region centres measured). ``(end region (m,), route index (m,), finite (m,))``."""
    c = paths.centres
    m, S1 = route.shape
    valid = np.arange(S1)[None] < n[:, None]
    r = np.where(valid, route, route[:, :1])
    step = np.linalg.norm(np.diff(c[r], axis=1), axis=2) * valid[:, 1:]
    leg = np.c_[np.zeros(m), np.cumsum(step, axis=1)]  # (m, S+1) along the route from its start
    to_end = np.linalg.norm(c[ends] - np.asarray(p, float), axis=1)  # (E,)
    via = to_end[:, None, None] + paths.dist[ends][:, r]  # (E, m, S+1)
    rest = (leg[np.arange(m), n - 1][:, None] - leg) if head else leg
    cost = np.where(valid[None], via + rest[None], np.inf)
    flat = cost.transpose(1, 0, 2).reshape(m, -1)
    k = np.argmin(flat, axis=1)
    e, i = np.divmod(k, S1)
    return ends[e], i, np.isfinite(flat[np.arange(m), k])


def graft_table(tab: Switches, rows: np.ndarray, x0, xf, K: int, start: np.ndarray,
                goal: np.ndarray, paths: RegionPaths) -> tuple[Switches, np.ndarray]:
    """Strategies ``rows`` of ``tab`` whose route does not begin in a region of ``start`` (N,
    bool, the regions holding the query's start) or does not end in one of ``goal``, re-routed
    there: a label of another query near this one shares most of its route, but on a map of
    hundreds of regions rarely its first and last regions. Each end joins the route through
    the shortest region path where that makes the whole route shortest (:func:`_joins`), what
    the route had before (after) it dropped. ``(table, which)``: the grafted strategies as a
    :class:`Switches` table that :func:`retime_rows` times to the query with each label's own
    progress profile, and the positions in ``rows`` they replace. A route that cannot be
    grafted (no start or goal region, one not joined, or longer than ``K``) is left out."""
    d = tab.point.shape[2]
    rows = np.asarray(rows, int)
    s_idx, g_idx = np.flatnonzero(start), np.flatnonzero(goal)
    n = tab.n_sw[rows] + 1
    route = tab.route[rows]
    need = ~(start[route[:, 0]] & goal[route[np.arange(len(rows)), n - 1]])
    out, which = [], []
    if len(s_idx) and len(g_idx) and need.any():
        sub = np.flatnonzero(need)
        a, i, ok_a = _joins(paths, route[sub], n[sub], np.asarray(x0, float)[:d], s_idx, True)
        b, j, ok_b = _joins(paths, route[sub], n[sub], np.asarray(xf, float)[:d], g_idx, False)
        for q, pos in enumerate(sub):
            r = rows[pos]
            if not (ok_a[q] and ok_b[q]):
                continue
            rt = [int(v) for v in tab.route[r, : n[pos]]]
            pts = list(tab.point[r, : n[pos] - 1])
            i0, j0 = (0, n[pos] - 1) if start[rt[0]] else (int(i[q]), None)
            j0 = n[pos] - 1 if goal[rt[-1]] else int(j[q])
            if i0 > j0:  # the ends join the route in the wrong order: nothing of it is kept
                continue
            head = paths.path(int(a[q]), rt[i0]) if not start[rt[0]] else [rt[0]]
            tail = paths.path(rt[j0], int(b[q])) if not goal[rt[-1]] else [rt[-1]]
            reg = head[:-1] + rt[i0:j0] + tail
            sw = ([paths.points[u, v] for u, v in zip(head[:-1], head[1:])] + pts[i0:j0]
                  + [paths.points[u, v] for u, v in zip(tail[:-1], tail[1:])])
            reg, sw = cut_loops(reg, sw)
            if len(reg) > K:
                continue
            out.append((reg, sw, r))
            which.append(pos)
    m = len(out)
    S = max([1] + [len(rt) - 1 for rt, _, _ in out])
    route = np.full((m, S + 1), -1, int)
    point = np.zeros((m, S, d))
    n_sw = np.zeros(m, int)
    for q, (rt, pt, _) in enumerate(out):
        route[q, : len(rt)] = rt
        n_sw[q] = len(rt) - 1
        if pt:
            point[q, : len(pt)] = np.array(pt)[:, :d]
    seg = np.linalg.norm(np.diff(point, axis=1), axis=2) * (np.arange(1, S) < n_sw[:, None])
    mid = np.c_[np.zeros(m), np.cumsum(seg, axis=1)]
    src = np.array([r for _, _, r in out], int)
    # the fallback times (a route the horizon cannot retime): switches spread evenly
    even = np.rint(np.arange(1, S + 1)[None] * K / np.maximum(n_sw + 1, 1)[:, None]).astype(int)
    cut = np.where(np.arange(S)[None] < n_sw[:, None], np.clip(even, 1, K - 1), K)
    table = Switches(route, cut, n_sw, point, mid, tab.profile[src], tab.moving[src])
    return table, np.array(which, int)


def nearest(lib: Library, hashes: np.ndarray, x0, xf, k: int, d: int,
            table: Switches | None = None,
            ends: tuple[np.ndarray, np.ndarray, RegionPaths] | None = None) -> np.ndarray:
    """``(m, K)`` int, m <= k: the library's candidates for the query ``x0 -> xf``, from the
    training queries nearest to it (Euclidean distance of the stacked start and goal
    positions), nearest first, one per distinct assignment. With the trajectories' positions
    (``lib.positions``; ``table`` their :func:`switch_table`, built here when not given),
    each strategy retimed to the query (:func:`retime_rows`), and the nearest one also as it
    is, right after its retimed self (so a training query's own strategy is among its
    candidates); without them, the assignments as they are. With ``ends`` (the start and
    goal regions of the query, (N,) bool each, and the map's :class:`RegionPaths`), a
    strategy whose route begins or ends elsewhere is grafted onto them first
    (:func:`graft_table`). Each candidate once. ``hashes``: the rows' :func:`first_of_each`
    projections (precomputed)."""
    if not lib.n or k <= 0:
        return np.zeros((0, lib.assignment.shape[1]), int)
    me = np.r_[np.asarray(x0, float)[:d], np.asarray(xf, float)[:d]]
    dist = np.sum((lib.features - me) ** 2, axis=1)
    order = np.argsort(dist, kind="stable")
    _, first = np.unique(hashes[order], return_index=True)
    rows = order[np.sort(first)[:k]]
    if lib.positions is None or not lib.positions.size:
        return lib.assignment[rows].astype(int)
    if table is None:
        table = switch_table(lib.assignment, lib.positions)
    K = lib.assignment.shape[1]
    out = retime_rows(table, rows, x0, xf, K)
    grafted = np.zeros(len(rows), bool)
    if ends is not None:
        gt, which = graft_table(table, rows, x0, xf, K, *ends)
        if len(which):
            out[which] = retime_rows(gt, np.arange(len(which)), x0, xf, K)
            grafted[which] = True
    if not grafted[0]:
        out = np.insert(out, 1, lib.assignment[rows[0]], axis=0)
    return first_of_each(out)[:k]


def put_first(rows: np.ndarray, cands: np.ndarray, src: np.ndarray, k: int,
              source: int = ROUTES) -> tuple[np.ndarray, np.ndarray]:
    """``rows`` (m, K) ahead of the candidates ``cands`` and their sources ``src`` (as
    :func:`merge` gives them), each assignment once, at most ``k``: ``(candidates, source)``,
    ``rows`` counted as ``source``."""
    if not len(rows):
        return cands[:k], src[:k]
    allc = np.concatenate([np.asarray(rows, int), cands])
    alls = np.r_[np.full(len(rows), source), np.asarray(src, int)].astype(int)
    keep = first_index(allc)[:k]
    return allc[keep], alls[keep]


def merge(lib: np.ndarray, beam: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``k`` distinct candidates from the library's (nearest first) and the beam's
    (likeliest first), alternately, a library one first; when one kind runs out the other
    fills the rest. ``(candidates (m, K), source (m,))``, source :data:`LIBRARY` or
    :data:`BEAM` (an assignment both propose counts once, for the kind placed first)."""
    K = lib.shape[1] if lib.ndim == 2 and lib.size else beam.shape[1] if beam.ndim == 2 else 0
    rows, src, seen = [], [], set()
    i = j = 0
    turn = LIBRARY
    while len(rows) < k and (i < len(lib) or j < len(beam)):
        if turn == LIBRARY and i >= len(lib):
            turn = BEAM
        elif turn == BEAM and j >= len(beam):
            turn = LIBRARY
        if turn == LIBRARY:
            a, i = lib[i], i + 1
        else:
            a, j = beam[j], j + 1
        key = np.asarray(a, np.int16).tobytes()
        if key not in seen:
            seen.add(key)
            rows.append(np.asarray(a, int))
            src.append(turn)
        turn = BEAM if turn == LIBRARY else LIBRARY
    if not rows:
        return np.zeros((0, K), int), np.zeros(0, int)
    return np.array(rows), np.array(src)

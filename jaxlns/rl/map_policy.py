"""A policy trained on one map (:class:`MapPolicy`) and its fast queries.

:meth:`MapPolicy.plan` answers a query of its map: the policy's best routes by a beam search
over the route MDP's factored actions (:func:`beam`: the likeliest region at each step, each
region's likeliest switch time and its two runners-up), then around each route small moves of
its switch times (the runners-up, ±1, ±2, ...; the cost is flat wherever the trajectory crosses
the overlap of two regions, so a switch time near the label's is often exact); beside them the
**strategy library**'s candidates (:class:`Library`: the whole assignments of the training
queries nearest to the query by start/goal distance, each label also reversed in time
(:func:`both_ways`), their switch times moved to the query by :func:`retime_rows`), the two
kinds interleaved (:func:`merge`), as many as the time left
allows (the batch size fitted to it, :meth:`jaxlns.rl.map.MapSolver.fit`), all solved by ONE
batched QP call. When the time limit admits the smallest batch but not the beam search before
it, or a larger batch without the beam than with it that the library's strategies fill, the
beam is skipped and the library alone answers (and when none of its strategies is valid, the
beam's candidates follow in a second call, if one fits after the beam search); then, while a
call fits, calls around the best so far: the switch times its trajectory already allows
(batched-lns's never-uphill slack moves) and its switches moved by ±1, ±2, ...
(:meth:`MapPolicy._moves`); with more time still, batched-lns continues from the best proposals
after one such call. A plan is
returned only when the batched solver's SPEC §1 check passed (and ``jaxlns.solve`` checks it
again); with none in time the answer is ``no_solution``.

Checkpoints: one msgpack file, ``jaxlns.map-policy/1`` (:func:`save_map_checkpoint`), holding
the parameters, observation statistics, the strategy library (absent from older files: an
empty library) and a JSON header with the map itself (so the policy needs no other file) and
its fingerprint.
"""

from __future__ import annotations

import functools
import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.assignment import (
    default_assignment,
    from_regions,
    pad_rows,
    slack_moves,
    to_regions,
)
from jaxlns.plan import Plan
from jaxlns.problem import FORMAT, Problem, problem_from_dict
from jaxlns.rl import common, route_mdp
from jaxlns.rl.map import MapGeometry, MapSolver, map_fingerprint, map_mismatch
from jaxlns.rl.networks import NetConfig, Norm, RoutePolicyNet, init_params, normalize
from jaxlns.rl.train import PolicyError, fit_params, read_checkpoint

MAP_FORMAT = "jaxlns.map-policy/1"
#: beam width of the route search
WIDTH = 6
#: seconds a plan's check and lower bound take after the method returns (jaxlns.solve), at
#: least; measured per map by :meth:`MapPolicy.compile`
FINISH_S = 0.0005
#: seconds the host takes to build the first batch (the library's nearest strategies, the
#: beam's switch moves, their merge; the library's alone when the beam is skipped), at least;
#: measured per map by :meth:`MapPolicy.compile`
HOST_S = 0.0005
#: seconds the host takes to build a call around the best (:meth:`MapPolicy._moves`), at
#: first; a running estimate after each such call
MOVES_S = 0.001
#: time left after the fast path from which batched-lns continues from its proposals
REFINE_AFTER_S = 0.25
#: most strategies a checkpoint's library holds (the first labels, in training order)
LIBRARY_MAX = 8192
#: the candidates' sources in ``plan.stats["source"]``
LIBRARY, BEAM = 0, 1
SOURCES = ("library", "beam")


class Beam(NamedTuple):
    """The beam search's routes, best first (host arrays; ``width`` of them).

    route: (width, L) regions (-1 unused); sw: (width, L) switch times (sw[:, 0] = 0, K
    unused); alt: (width, L, 2) the two runner-up switch times of each decision; score:
    (width,) log-probability of the route's regions (-inf: no route); assignment: (width, K)"""

    route: np.ndarray
    sw: np.ndarray
    alt: np.ndarray
    score: np.ndarray
    assignment: np.ndarray


def _gather(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


@functools.partial(jax.jit, static_argnums=(0, 1, 6))
def beam(cfg: common.TrainConfig, rcfg: route_mdp.RouteConfig, params, norm,
         sh: route_mdp.RouteShared, q: route_mdp.RouteParams, width: int):
    """Beam search over the route MDP for query ``q``: at each step every beam's regions
    (and STOP) extend it, scored by the sum of the regions' log-probabilities, the best
    ``width`` kept, each new region with its likeliest switch time. Returns the fields of
    :class:`Beam` (device arrays)."""
    net = RoutePolicyNet(cfg.net, rcfg.K)
    s0 = route_mdp.reset(rcfg, q)
    states = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (width,) + a.shape), s0)
    score = jnp.full((width,), -jnp.inf).at[0].set(0.0)
    alt = jnp.full((width, rcfg.L, 2), -1, jnp.int32)
    n1 = rcfg.N + 1

    def one(s):
        obs = route_mdp.observe(rcfg, sh, q, s)
        nobs = normalize(norm, obs)
        logits, ctx = net.apply(params["policy"], nobs, method=RoutePolicyNet.encode)
        return nobs, jax.nn.log_softmax(logits), ctx

    def body(carry, t):
        states, score, alt = carry
        nobs, lsm, ctx = jax.vmap(one)(states)
        cand = jnp.where(lsm > -1e8, score[:, None] + lsm, -jnp.inf).reshape(-1)
        top, idx = jax.lax.top_k(cand, width)
        parent, r = idx // n1, idx % n1
        rr = jnp.minimum(r, rcfg.N - 1)
        swl = jax.vmap(lambda c, h, lo, hi: net.apply(
            params["policy"], c, h, lo, hi, method=RoutePolicyNet.switch))(
            ctx[parent, rr], nobs.heur[parent, rr], nobs.sw_lo[parent], nobs.sw_hi[parent, rr])
        _, best3 = jax.lax.top_k(swl, 3)
        sw = best3[:, 0]
        ps = _gather(states, parent)
        new = jax.vmap(lambda s, a: route_mdp.step(rcfg, sh, s, a))(ps, jnp.stack([r, sw], 1))
        alt = alt[parent].at[:, t].set(jnp.where((r < rcfg.N)[:, None] & (t > 0),
                                                 best3[:, 1:], -1))
        return (new, top, alt), None

    (states, score, alt), _ = jax.lax.scan(body, (states, score, alt), jnp.arange(rcfg.L))
    asg = jax.vmap(lambda s: route_mdp.to_assignment(rcfg, s))(states)
    return states.route, states.sw, alt, score, asg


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
    return _first_of_each(moves[ok])


_HASH = np.random.default_rng(0).integers(1, 2**62, size=4096)


def _first_of_each(rows: np.ndarray) -> np.ndarray:
    """``rows`` (M, n) int without repeats, first occurrences in order (rows told apart by a
    random 64-bit projection: np.unique's row comparison took 0.2 ms a call)."""
    if len(rows) < 2:
        return rows
    h = rows.astype(np.int64) @ _HASH[: rows.shape[1]]
    _, first = np.unique(h, return_index=True)
    return rows[np.sort(first)]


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


def nearest(lib: Library, hashes: np.ndarray, x0, xf, k: int, d: int,
            table: Switches | None = None) -> np.ndarray:
    """``(m, K)`` int, m <= k: the library's candidates for the query ``x0 -> xf``, from the
    training queries nearest to it (Euclidean distance of the stacked start and goal
    positions), nearest first, one per distinct assignment. With the trajectories' positions
    (``lib.positions``; ``table`` their :func:`switch_table`, built here when not given),
    each strategy retimed to the query (:func:`retime_rows`), and the nearest one also as it
    is, right after its retimed self (so a training query's own strategy is among its
    candidates); without them, the assignments as they are. Each candidate once.
    ``hashes``: the rows' :func:`_first_of_each` projections (precomputed)."""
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
    out = retime_rows(table, rows, x0, xf, lib.assignment.shape[1])
    out = np.insert(out, 1, lib.assignment[rows[0]], axis=0)
    return _first_of_each(out)[:k]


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


def candidates(b: Beam, k: int, K: int) -> np.ndarray:
    """``(m, K)`` assignments, m <= k, to solve: each route's switch moves
    (:func:`switch_moves`), the routes interleaved by likelihood (a route's ``i``-th move
    ranks by its log-probability less ``0.5 i``), each assignment once."""
    prio, rows = [], []
    for i in np.flatnonzero(np.isfinite(b.score) & (b.score > -1e8)):
        n_r = int(np.sum(b.route[i] >= 0))
        moves = switch_moves(b.sw[i, 1:n_r], b.alt[i, 1:n_r], K)[:k]
        # entry t in route region j: j = number of switches <= t
        j = (moves[:, None, :] <= np.arange(K)[None, :, None]).sum(axis=2)
        rows.append(b.route[i, :n_r][j])
        prio.append(b.score[i] - 0.5 * np.arange(len(moves)))
    if not rows:
        return np.zeros((0, K), int)
    a, pr = np.concatenate(rows), np.concatenate(prio)
    return _first_of_each(a[np.argsort(-pr, kind="stable")])[:k].astype(int)


class MapPolicy:
    """A policy trained on one map: ``jaxlns.rl.load_policy(CKPT)`` returns one for a map
    checkpoint; ``jaxlns.solve(query, "policy", policy=pol, time_limit=0.02)`` plans with it
    (:meth:`plan`). The map's geometry is built at load; the batched QP solver and the beam
    search compile on first use or ahead, by :meth:`compile` (``jaxlns.compile(problem,
    policy=pol)``)."""

    def __init__(self, params: dict, norm: Norm, cfg: common.TrainConfig, meta: dict,
                 source: str = "<policy>", library: Library | None = None):
        self.params, self.norm, self.cfg, self.meta, self.source = params, norm, cfg, meta, \
            source
        self.map = meta["map"]
        self.fingerprint = meta["fingerprint"]
        anchor = meta["anchor"]
        self.problem: Problem = problem_from_dict(dict(self.map, format=FORMAT, **anchor),
                                                  source=source)
        self.geo = MapGeometry.of(self.problem)
        self._solver: MapSolver | None = None
        self.rcfg = route_mdp.RouteConfig(N=self.geo.n, K=self.geo.K, L=int(meta["L"]),
                                          d=self.geo.d)
        self.shared = route_mdp.shared_of(self.geo, None)
        self.seconds = {"beam": None, "finish": FINISH_S, "host": HOST_S,
                        "host_library": HOST_S, "moves": MOVES_S}
        self.library = library if library is not None else Library.empty(self.geo.d,
                                                                          self.geo.K)

    @property
    def library(self) -> Library:
        """The strategy library (:class:`Library`; empty for a checkpoint without one)."""
        return self._library

    @library.setter
    def library(self, lib: Library) -> None:
        lib = Library(np.asarray(lib.features, np.float32), np.asarray(lib.assignment, np.int16),
                      None if lib.positions is None else np.asarray(lib.positions, np.float32))
        self._library = lib
        self._search = both_ways(lib, self.geo.d)
        a = self._search.assignment
        self._lib_hash = a.astype(np.int64) @ _HASH[: a.shape[1]]
        self._lib_distinct = len(np.unique(self._lib_hash))
        self._switches = None if lib.positions is None or not lib.n else \
            switch_table(a, self._search.positions)

    def nearest(self, problem: Problem, k: int) -> np.ndarray:
        """The library's candidates for ``problem``: at most ``k`` distinct assignments of the
        nearest training queries, each label also as its reverse (:func:`both_ways`),
        nearest first, retimed to the query (:func:`nearest`)."""
        return nearest(self._search, self._lib_hash, problem.x0, problem.xf, k, self.geo.d,
                       self._switches)

    # -- set-up ------------------------------------------------------------------------------
    @property
    def solver(self) -> MapSolver:
        if self._solver is None:
            self._solver = MapSolver(self.problem)
        return self._solver

    def check(self, problem: Problem) -> None:
        """Raise :class:`PolicyError` naming the field when ``problem`` is not a query of the
        policy's map."""
        if map_fingerprint(problem) == self.fingerprint:
            return
        field = map_mismatch(self.map, problem) or "map"
        raise PolicyError(self.source, "map", f"the policy was trained on another map: the "
                          f"problem's {field!r} differs (a map policy answers queries of its "
                          f"own map: new x0/xf only)")

    def compile(self) -> None:
        """Compile and time everything the fast path runs: the beam search, the batched QP
        solver at every ladder size, the host's building of the first batch, the plan's
        check and bound."""
        from jaxlns.bound import plan_bound
        from jaxlns.plan import check_plan

        self.solver.compile()
        q = self.problem
        times, host, host_lib = [], [], []
        k = self.solver.ladder[0]  # the batch of the shortest limits, where the time counts
        none = np.zeros((0, self.rcfg.K), int)
        for _ in range(4):
            t = time.perf_counter()
            b = self.propose(q)
            times.append(time.perf_counter() - t)
            t = time.perf_counter()
            merge(self.nearest(q, k), candidates(b, k, self.rcfg.K), k)
            host.append(time.perf_counter() - t)
            t = time.perf_counter()
            merge(self.nearest(q, k), none, k)
            host_lib.append(time.perf_counter() - t)
        self.seconds["beam"] = float(np.median(times[1:]))
        self.seconds["host"] = max(HOST_S, 1.25 * float(np.median(host[1:])))
        self.seconds["host_library"] = max(HOST_S, 1.25 * float(np.median(host_lib[1:])))
        a = default_assignment(q)
        obj, x, u = self.solver.solve(q.x0, q.xf, np.repeat(a[None], k, 0), record=False)
        if np.isfinite(obj[0]):
            plan = Plan.found("policy", float(obj[0]), a, x[..., 0], u[..., 0])
            times = []
            for _ in range(3):
                t = time.perf_counter()
                check_plan(q, plan)
                plan_bound(q, 0.0)
                times.append(time.perf_counter() - t)
            self.seconds["finish"] = max(FINISH_S, 1.5 * float(np.median(times)))

    # -- proposals ---------------------------------------------------------------------------
    def propose(self, problem: Problem, width: int = WIDTH) -> Beam:
        """The beam search's routes for ``problem`` (a query of the map)."""
        p = route_mdp.params_of(self.geo, problem.x0, problem.xf)
        # numpy leaves straight into the jitted search: one transfer in its dispatch, not an
        # eager device_put per leaf (1.2 ms of 2.8 on 2 CPU cores)
        out = beam(self.cfg, self.rcfg, self.params, self.norm, self.shared, p, int(width))
        return Beam(*(np.asarray(v) for v in out))

    def plan(self, problem: Problem, time_limit: float, *, clock=None, refine: bool = True,
             seed: int = 0, progress: bool = False, lns_options: dict | None = None,
             width: int = WIDTH) -> Plan:
        """The fast path (see the module's docstring); ``clock`` counts from the caller's
        start (default: now).

        ``plan.stats``: ``candidates_library`` / ``candidates_beam``, how many of the first
        call's candidates each source gave; ``source``, where the returned plan's assignment
        came from (``library``, ``beam``, ``slack`` / ``moves``: a later call's slack moves
        or switch moves around the best, or ``batched-lns``: the refinement);
        ``beam_skipped`` when the time limit admitted the smallest batch but not the beam
        search before it, or a larger batch without it that the library fills;
        ``rescue_batch``, the batch of the beam's candidates solved after a first batch of
        library strategies none of which was valid; ``second_batch`` and ``move_calls``, the
        batch of the first call around the best and how many such calls ran."""
        from jaxlns.lns.common import Clock

        clock = clock or Clock(time_limit)
        stats: dict = {"policy": self.source, "map_policy": True}
        finish = self.seconds["finish"]
        solver = self.solver
        beam_s = self.seconds["beam"]
        host, host_lib = self.seconds["host"], self.seconds["host_library"]
        # decided up front: the beam search runs only where it costs the batch nothing the
        # library could fill; a limit that admits a batch of the library's strategies but not
        # the beam and its candidates before it, or a larger batch without the beam than with
        # it that the library's distinct strategies fill past the smaller one, is answered
        # from the library alone
        k_lib = solver.fit(clock.left() - finish - host_lib)
        fits = k_lib is not None
        k_beam = None if beam_s is None else solver.fit(clock.left() - beam_s - finish - host)
        skip = (self.library.n > 0 and beam_s is not None and fits
                and (k_beam is None or (k_beam < k_lib and self._lib_distinct > k_beam)))
        # no batch in time and no refinement after it: the beam would only cost time
        idle = not fits and not (refine and clock.left() >= REFINE_AFTER_S)
        # not compiled (a fresh process): its first call compiles for seconds, and the
        # library's strategies warm-start batched-lns without it
        cold = beam_s is None and self.library.n > 0
        b = None if skip or idle or cold else self.propose(problem, width)
        stats["beam_skipped"] = skip
        stats["beam_s"] = clock.elapsed()
        k = solver.fit(clock.left() - finish - (host_lib if skip else host))
        if k is None:  # nothing compiled (or too little time): batched-lns, if it has time
            solver.relax()
            stats["reason"] = ("the fast path is not compiled (jaxlns.compile(problem, "
                               "policy=...))" if not solver.seconds else
                               "no batch of the ladder fits the time left")
            if refine and clock.left() >= REFINE_AFTER_S:
                stats["history"] = []
                return self._refine(problem, clock, None, b, np.zeros((0, self.rcfg.K), int),
                                    stats, seed, progress, lns_options)
            return Plan.empty("policy", "no_solution", stats=stats)
        lib_c = self.nearest(problem, k)
        beam_c = candidates(b, k, self.rcfg.K) if b is not None else \
            np.zeros((0, self.rcfg.K), int)
        cands, src = merge(lib_c, beam_c, k)
        stats.update(batch=k, candidates=len(cands),
                     candidates_library=int(np.sum(src == LIBRARY)),
                     candidates_beam=int(np.sum(src == BEAM)),
                     routes=0 if b is None else int(np.sum(np.isfinite(b.score))))
        if not len(cands):
            return Plan.empty("policy", "no_solution", stats=dict(stats, reason="no route"))
        best = self._solve(problem, cands, k)
        source = None if best is None else SOURCES[int(src[best[4]])]
        stats["first_batch_s"] = clock.elapsed()
        # none of the library's strategies valid and the beam skipped for a larger batch:
        # the beam's routes in a second call, if one fits after the beam search
        k3 = None if best is not None or b is not None or beam_s is None else \
            solver.fit(clock.left() - beam_s - finish - host)
        if k3 is not None:
            b = self.propose(problem, width)
            # the first call's candidates are distinct: what follows them is new
            more = _first_of_each(np.concatenate(
                [cands, candidates(b, k3 + len(cands), self.rcfg.K)]))[len(cands):][:k3]
            stats["rescue_batch"] = k3
            if len(more):
                best = self._solve(problem, more, k3)
                source = None if best is None else "beam"
                cands = np.concatenate([cands, more])
        stats["history"] = [(clock.elapsed(), best[0])] if best is not None else []
        # further calls around the best, while one fits: the switch times its trajectory
        # already allows, then its switches moved (:meth:`_moves`); one call when
        # batched-lns will refine after them, else until the moves run out
        calls = 0
        while best is not None and (calls == 0 or not (refine and
                                                        clock.left() >= REFINE_AFTER_S)):
            # the moves' host time (a running estimate) and half a millisecond of margin
            k2 = solver.fit(clock.left() - finish - self.seconds["moves"] - 0.0005)
            if k2 is None:
                break
            t = time.perf_counter()
            more, n_slack = self._moves(problem, best, cands, k2)
            self.seconds["moves"] = 0.7 * self.seconds["moves"] + 0.3 * (time.perf_counter()
                                                                         - t)
            if not len(more):
                break
            again = self._solve(problem, more, k2)
            cands = np.concatenate([cands, more])
            if calls == 0:
                stats["second_batch"] = k2
            calls += 1
            if again is not None and again[0] < best[0]:
                best, source = again, "slack" if again[4] < n_slack else "moves"
                stats["history"].append((clock.elapsed(), best[0]))
        stats["move_calls"] = calls
        stats["proposal_objective"] = None if best is None else best[0]
        stats["proposal_source"] = source
        if refine and clock.left() >= REFINE_AFTER_S:
            return self._refine(problem, clock, best, b, cands, stats, seed, progress,
                                lns_options)
        if best is None:
            return Plan.empty("policy", "no_solution", stats=dict(stats, reason="no proposal "
                                                                 "passed the check"))
        obj, a, x, u, _ = best
        return Plan.found("policy", obj, a, x, u, stats=dict(stats, source=source))

    def _solve(self, problem: Problem, cands: np.ndarray, k: int):
        """The best valid candidate of one batched call: (objective, assignment, x, u, its
        index in ``cands``); None when none passed the batched solver's check."""
        obj, x, u = self.solver.solve(problem.x0, problem.xf, pad_rows(cands, k))
        obj = obj[: len(cands)]
        j = int(np.argmin(obj))
        if not np.isfinite(obj[j]):
            return None
        return float(obj[j]), cands[j].copy(), x[..., j].copy(), u[..., j].copy(), j

    def _moves(self, problem: Problem, best, tried: np.ndarray, k: int) -> tuple[np.ndarray,
                                                                             int]:
        """At most ``k`` assignments near ``best``'s not in ``tried``: first the switch times
        its trajectory already allows (batched-lns's never-uphill slack moves), then its
        switches moved (:func:`switch_moves`: each by ±1, ±2, all together, neighbouring
        pairs, each by ±3, ±4). ``(candidates, how many of them are slack moves)``. A
        library strategy retimed to the query keeps its route exactly; what it misses is most
        often a switch a few waypoints off (measured in docs/policies.md)."""

        K = self.rcfg.K
        none = np.zeros((0, K), int), 0
        c = from_regions(best[1])
        if c is None:
            return none
        slack = [to_regions(problem, m) for m in slack_moves(problem, c, best[2])]
        sw = np.asarray(c.sw, int)
        moves = switch_moves(sw, np.stack([sw, sw], axis=1), K)
        route = np.asarray(c.path, int)
        shifted = route[(moves[:, None, :] <= np.arange(K)[None, :, None]).sum(axis=2)]
        # the new rows in order, each once (``tried`` is distinct: the calls' candidates)
        tried = np.asarray(tried, int).reshape(-1, K)
        slack = np.concatenate([tried, np.array(slack, int).reshape(-1, K)])
        n_slack = len(_first_of_each(slack)) - len(tried)
        fresh = _first_of_each(np.concatenate([slack, shifted]))[len(tried):]
        return fresh[:k], min(n_slack, k)

    def _refine(self, problem, clock, best, b: Beam | None, cands: np.ndarray, stats, seed,
                progress, lns_options):
        """batched-lns from the proposals (the best, the beam's routes, the first call's
        library candidates), in the time left."""
        from jaxlns.lns.batched import solve as batched_lns
        from jaxlns.options import SolveRequest

        warm = ([best[1]] if best is not None else []) + \
            ([a for a, s in zip(b.assignment, b.score) if np.isfinite(s)] if b is not None
             else [])
        if not warm:  # the beam skipped or empty: the library's nearest
            warm = list(cands[:WIDTH]) or list(self.nearest(problem, WIDTH))
        offset = clock.elapsed()
        sub = SolveRequest(time_limit=clock.left(), seed=seed, progress=progress,
                           options=dict({"warm_first": True}, **(lns_options or {}),
                                        warm=warm))
        plan = batched_lns(problem, sub)
        st = dict(plan.stats)
        st["history"] = stats["history"] + [(t + offset, v) for t, v in st.get("history", [])]
        st["stages"] = [dict(g, start_s=g["start_s"] + offset) for g in st.get("stages", [])]
        plan = plan.replace(stats=dict(st, **{k: v for k, v in stats.items()
                                              if k != "history"}, refined=True))
        if best is not None and (plan.objective is None or best[0] < plan.objective):
            obj, a, x, u, _ = best
            return Plan.found("policy", obj, a, x, u,
                              stats=dict(plan.stats, kept="proposal",
                                         source=stats.get("proposal_source")))
        if plan.objective is not None:
            plan = plan.replace(stats=dict(plan.stats, source="batched-lns"))
        return plan.replace(method="policy")


# ---------------------------------------------------------------------------------------------
# checkpoints
# ---------------------------------------------------------------------------------------------
def save_map_checkpoint(path, params: dict, norm: Norm, meta: dict,
                        library: Library | None = None) -> None:
    """One msgpack file: the JSON header ``meta`` (format, map, fingerprint, network, …), the
    parameters, the observation statistics and the strategy ``library`` (its features and
    assignments; none: no library entry), written atomically."""
    from flax import serialization

    from jaxlns.io import atomic_write_bytes

    blob = {"meta": json.dumps(dict(meta, format=MAP_FORMAT), allow_nan=True),
            "params": serialization.to_state_dict(jax.tree_util.tree_map(np.asarray, params)),
            "norm": {k: np.asarray(v) for k, v in norm._asdict().items()}}
    if library is not None:
        blob["library"] = {"features": np.asarray(library.features, np.float32),
                           "assignment": np.asarray(library.assignment, np.int16),
                           "n": library.n}
        if library.positions is not None:
            blob["library"]["positions"] = np.asarray(library.positions, np.float32)
    atomic_write_bytes(path, serialization.msgpack_serialize(blob))


def _read_library(src: str, raw, d: int, K: int, n_regions: int) -> Library:
    """The checkpoint's library entry (``raw``: None for a file without one: empty), checked
    against the map: ``(n, 2d)`` finite features, ``(n, K)`` assignments of its regions,
    ``(n, P, d)`` finite positions where the file has them."""
    if raw is None:
        return Library.empty(d, K)
    try:
        n = int(raw["n"])
        f = np.asarray(raw["features"], np.float32).reshape(n, 2 * d)
        a = np.asarray(raw["assignment"]).reshape(n, K)
        x = raw.get("positions")
        x = None if x is None else np.asarray(x, np.float32).reshape(n, -1, d)
    except Exception:
        raise PolicyError(src, "library", "strategy library malformed") from None
    if not np.all(np.isfinite(f)) or (n and (a.min() < 0 or a.max() >= n_regions)) or \
            (x is not None and not np.all(np.isfinite(x))):
        raise PolicyError(src, "library", "strategy library does not fit the map "
                          "(features or positions not finite, or regions out of range)")
    return Library(f, a.astype(np.int16), x)


def is_map_checkpoint(raw: bytes) -> bool:
    from flax import serialization

    try:
        return json.loads(serialization.msgpack_restore(raw)["meta"]).get("format") == MAP_FORMAT
    except Exception:
        return False


def load_map_checkpoint(path) -> MapPolicy:
    """The :class:`MapPolicy` of a ``jaxlns.map-policy/1`` file; :class:`PolicyError`
    (``file: field: what``) for a file that is not one or whose parameters do not fit the
    network its header records."""
    src = str(path)
    blob, meta = read_checkpoint(path, MAP_FORMAT)
    for field in ("map", "anchor", "fingerprint", "L", "net"):
        if field not in meta:
            raise PolicyError(src, field, "missing")
    try:
        net = NetConfig(**meta["net"])
    except Exception:
        raise PolicyError(src, "net", "network shape missing or malformed") from None
    cfg = common.TrainConfig(algo=meta.get("algo", "imitation"), net=net)
    try:
        pol = MapPolicy({}, None, cfg, meta, source=src)
    except Exception as e:
        raise PolicyError(src, "map", f"the recorded map does not load ({e})") from None
    if map_fingerprint(pol.problem) != meta["fingerprint"]:
        raise PolicyError(src, "fingerprint", "does not match the recorded map")
    q = jax.tree_util.tree_map(jnp.asarray, route_mdp.params_of(pol.geo, pol.problem.x0,
                                                        pol.problem.xf))
    obs = route_mdp.observe(pol.rcfg, pol.shared, q, route_mdp.reset(pol.rcfg, q))
    if list(meta.get("features", [])) != [obs.regions.shape[-1], obs.glob.shape[-1]]:
        raise PolicyError(src, "features", "feature layout of another jaxlns version")
    want = jax.eval_shape(functools.partial(init_params, net, K=pol.rcfg.K),
                          jax.ShapeDtypeStruct((2,), jnp.uint32), obs)
    pol.params = fit_params(src, want, blob.get("params"), net)
    try:
        pol.norm = Norm(**{k: jnp.asarray(v) for k, v in blob["norm"].items()})
    except Exception:
        raise PolicyError(src, "norm", "observation statistics missing or malformed") from None
    pol.library = _read_library(src, blob.get("library"), pol.geo.d, pol.geo.K, pol.geo.n)
    return pol

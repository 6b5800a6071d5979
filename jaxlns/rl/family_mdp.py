r"""The MDP of the report's §3.5 as a pure functional environment (gymnax style).

An episode builds one region sequence for a problem, window by window. The assignment's
``n_assign`` entries are cut into ``W`` windows of about equal length (``Δt = n_assign / W``);
step ``t`` chooses the region of window ``t``.

* **state**: the windows chosen so far (``-1`` for those still open), the step ``t`` and the
  previous window's region;
* **action**: the region of window ``t``, restricted by the *action filter* of §3.5, a mask on
  the logits: window 0 lies in a start region, each later window in a region overlapping the
  previous one (staying counts), and — the report's case 2, generalised so that every masked
  sequence reaches the goal — only regions from which a goal region is at most ``W-1-t`` hops
  away, so the last window lies in a goal region;
* **reward**: when the sequence is complete, its fixed-assignment QP is solved by the batched JAX
  solver (:func:`jaxlns.qp.batched.solver.solve_device`, no external solver) and
  :math:`R = \mathrm{clip}((C^* - \hat C)/C^*, -1000, 0)`, ``-1000`` when infeasible, with
  :math:`C^*` the best known cost of that problem. Earlier steps get 0: the report's per-step
  reward needs the cost of an unfinished sequence, which is undefined, so the return of an
  episode (``γ = 1``) equals the report's reward of the finished sequence.

Everything device-side is a pure function of named pytrees (:class:`EnvParams`,
:class:`EnvState`) and a static :class:`EnvConfig`; :func:`make_env` is the host side that
turns a list of problems of one shape into stacked, padded :class:`EnvParams` (leading problem
axis), so many problems vmap at once.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np

from jaxlns.graph import goal_regions, overlap_matrix, region_graph, region_vertices, start_regions
from jaxlns.problem import Problem
from jaxlns.qp import batched as qpb
from jaxlns.qp.arrays import vertex_rows
from jaxlns.qp.batched.data import SolverStatic
from jaxlns.qp.batched.solver import solve_device

REWARD_MIN = -1000.0
_FAR = 10_000  # hop distance of a region that cannot reach the goal

#: static features of each region (see :func:`region_features`)
N_REGION_FEATURES = 13
#: features of each region that change during the episode (see :func:`observe`)
N_DYNAMIC_FEATURES = 6
N_GLOBAL_FEATURES = 7


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static description shared by every problem of a batch (hashable: a jit static arg)."""

    T: int
    safety: str
    n_assign: int
    W: int  # windows (steps) per episode
    N: int  # regions, padded
    bounds: tuple[int, ...]  # (W + 1,) first entry of each window, then n_assign
    solver: SolverStatic | None  # static part of the batched QP solver

    @property
    def entry_window(self) -> np.ndarray:
        """(n_assign,) window of each assignment entry."""
        b = np.array(self.bounds)
        return np.searchsorted(b, np.arange(self.n_assign), side="right") - 1


class EnvParams(NamedTuple):
    """One problem, padded to ``N`` regions (arrays get a leading problem axis when stacked)."""

    feats: jnp.ndarray  # (N, N_REGION_FEATURES) static region features
    valid: jnp.ndarray  # (N,) bool: a real region (not padding)
    adj: jnp.ndarray  # (N, N) bool: regions overlap (diagonal True for real regions)
    start: jnp.ndarray  # (N,) bool: holds x0's position
    dist_goal: jnp.ndarray  # (N,) int: fewest hops to a goal region (_FAR when none)
    glob: jnp.ndarray  # (4,) start and goal positions, normalised
    c_star: jnp.ndarray  # () best known cost
    solver: qpb.SolverData | None  # the batched QP solver's data, regions padded to N


class EnvState(NamedTuple):
    windows: jnp.ndarray  # (W,) int32 region of each window, -1 while open
    t: jnp.ndarray  # () int32 next window to choose
    prev: jnp.ndarray  # () int32 region of window t-1 (-1 at t = 0)


class Obs(NamedTuple):
    regions: jnp.ndarray  # (N, N_REGION_FEATURES + N_DYNAMIC_FEATURES)
    glob: jnp.ndarray  # (N_GLOBAL_FEATURES,)
    adj: jnp.ndarray  # (N, N) bool, for message passing
    valid: jnp.ndarray  # (N,) bool
    mask: jnp.ndarray  # (N,) bool: the action filter


# ---------------------------------------------------------------------------------------------
# host side
# ---------------------------------------------------------------------------------------------
def window_bounds(n_assign: int, W: int) -> tuple[int, ...]:
    """First assignment entry of each of ``W`` nearly equal windows, then ``n_assign``."""
    if not 1 <= W <= n_assign:
        raise ValueError(f"windows must lie in 1..{n_assign} (n_assign), got {W}")
    return tuple(int(v) for v in np.rint(np.linspace(0, n_assign, W + 1)).astype(int))


def region_features(problem: Problem) -> np.ndarray:
    """(n_regions, N_REGION_FEATURES): centre, bounding box, log-area, start/goal membership,
    offsets to the start and goal, hop distance to the goal and degree — positions scaled to
    the environment's bounding box, so families of different size share one network.

    In 3-D the same 13 columns hold: centre (x, y, z), the bounding box's sides (x, y, z),
    log-volume, start/goal membership, the distances from the centre to the start and to the
    goal, hop distance and degree (the first two columns are the centre's x and y in both)."""
    G = region_graph(problem)
    verts = [region_vertices(r) for r in problem.regions]
    allv = np.vstack(verts)
    lo, hi = allv.min(0), allv.max(0)
    scale = float(max(np.max(hi - lo), 1e-9))

    def pos(p):
        return (np.asarray(p, float) - lo) / scale

    starts, goals = set(start_regions(problem)), set(goal_regions(problem))
    dist = hop_distance_to_goal(problem, G)
    n = problem.n_regions
    out = np.zeros((n, N_REGION_FEATURES))
    d = problem.dim
    x0, xf = pos(problem.x0[:d]), pos(problem.xf[:d])
    for i in range(n):
        c = pos(G.nodes[i]["centre"])
        blo, bhi = pos(verts[i].min(0)), pos(verts[i].max(0))
        if d == 2:
            out[i] = [*c, *blo, *bhi, np.log(max(G.nodes[i]["area"], 1e-12) / scale**2),
                      float(i in starts), float(i in goals), *(c - x0)[:1], *(c - xf)[:1],
                      min(dist[i], 50) / 10.0, G.degree[i] / 10.0]
        else:  # the same 13 columns: sides for the box, distances for the offsets
            out[i] = [*c, *(bhi - blo), np.log(max(G.nodes[i]["area"], 1e-12) / scale**3),
                      float(i in starts), float(i in goals), np.linalg.norm(c - x0),
                      np.linalg.norm(c - xf), min(dist[i], 50) / 10.0, G.degree[i] / 10.0]
    return out


def hop_distance_to_goal(problem: Problem, G: nx.Graph | None = None) -> np.ndarray:
    """(n_regions,) int: fewest overlap hops from each region to a goal region (0 in one)."""
    G = region_graph(problem) if G is None else G
    d = np.full(problem.n_regions, _FAR, int)
    goals = goal_regions(problem)
    if goals:
        lengths = nx.multi_source_dijkstra_path_length(G, goals, weight=None)
        for k, v in lengths.items():
            d[k] = v
    return d


def _pad_solver(data: qpb.SolverData, N: int, m: int) -> qpb.SolverData:
    pa = data.pa
    n, m0 = pa.facets_b.shape

    def pad(a, fill_rows, rows=m - m0):
        a = np.asarray(a)
        if rows > 0:  # facets: always-true rows (0·p <= 1), vertices: repeat the last
            extra = np.repeat(a[:, -1:], rows, axis=1) if fill_rows is None else \
                np.full((n, rows) + a.shape[2:], fill_rows)
            a = np.concatenate([a, extra], axis=1)
        return _pad_regions(a, N)

    v0 = pa.verts.shape[1]  # vertex rows for m facets (m in 2-D): stackable across problems
    pa = pa._replace(facets_A=pad(pa.facets_A, 0.0), facets_b=pad(pa.facets_b, 1.0),
                     verts=pad(pa.verts, None, vertex_rows(m, pa.verts.shape[-1]) - v0))
    ov = np.zeros((N, N), bool)
    ov[:n, :n] = np.asarray(data.overlap)
    return jax.tree_util.tree_map(jnp.asarray, data._replace(
        pa=pa, overlap=ov, box_lo=_pad_regions(data.box_lo, N),
        box_hi=_pad_regions(data.box_hi, N)))


def _pad_regions(a, N: int) -> np.ndarray:
    """(n, ...) per-region array padded to N rows with copies of region 0 (never chosen: the
    padded regions are masked out)."""
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[:1], N - len(a), axis=0)]) if N > len(a) else a


def make_env(problems: list[Problem], windows: int, c_star=None, n_regions: int | None = None,
             options: qpb.BatchOptions | None = None,
             solver_data: bool = True) -> tuple[EnvConfig, EnvParams]:
    """Host side: the static config and the stacked, padded params of ``problems`` (all with
    the same T, safety mode and dynamics shapes). ``c_star``: (P,) best known costs (default
    inf: set them with :func:`with_c_star`). ``n_regions`` pads to at least that many.
    ``solver_data=False`` leaves out the QP solver's data (sampling only, no rewards)."""
    if not problems:
        raise ValueError("make_env needs at least one problem")
    p0 = problems[0]
    for p in problems[1:]:
        if (p.T, p.safety, p.nx, p.nu) != (p0.T, p0.safety, p0.nx, p0.nu):
            raise ValueError("all problems of one environment batch need the same T, safety "
                             "mode and state/control sizes")
    N = max(max(p.n_regions for p in problems), n_regions or 0)
    m = max(max(len(r.b) for r in p.regions) for p in problems)
    opts = options or qpb.BatchOptions()
    rows, st0 = [], None
    for i, p in enumerate(problems):
        if solver_data:
            data, st = qpb.prepare(p, opts)
            overlap = np.asarray(data.overlap)
        else:
            data, st, overlap = None, st0, overlap_matrix(p)
        if st0 is None:
            st0 = st
        elif st is not None and (st.box, st.reach) != (st0.box, st0.reach):
            raise ValueError("all problems of one environment batch need the same bounds "
                             "(u_max / v_max present or absent alike) and dynamics structure")
        n = p.n_regions
        feats = np.zeros((N, N_REGION_FEATURES))
        feats[:n] = region_features(p)
        valid = np.zeros(N, bool)
        valid[:n] = True
        adj = np.zeros((N, N), bool)
        adj[:n, :n] = overlap
        start = np.zeros(N, bool)
        start[start_regions(p)] = True
        dist = np.full(N, _FAR, int)
        dist[:n] = hop_distance_to_goal(p)
        verts = np.vstack([region_vertices(r) for r in p.regions])
        lo, scale = verts.min(0), max(float(np.max(verts.max(0) - verts.min(0))), 1e-9)
        # x and y of the start and goal (in 3-D too: the region features carry the distances)
        glob = np.r_[(p.x0[:2] - lo[:2]) / scale, (p.xf[:2] - lo[:2]) / scale]
        cs = np.inf if c_star is None else float(c_star[i])
        rows.append(EnvParams(feats=feats, valid=valid, adj=adj, start=start,
                              dist_goal=dist.astype(np.int32), glob=glob, c_star=np.array(cs),
                              solver=None if data is None else _pad_solver(data, N, m)))
    params = jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *rows)
    cfg = EnvConfig(T=p0.T, safety=p0.safety, n_assign=p0.n_assign, W=int(windows), N=N,
                    bounds=window_bounds(p0.n_assign, int(windows)), solver=st0)
    return cfg, params


def with_c_star(params: EnvParams, c_star) -> EnvParams:
    return params._replace(c_star=jnp.asarray(c_star, params.feats.dtype))


# ---------------------------------------------------------------------------------------------
# device side: one problem, one episode (vmap for more)
# ---------------------------------------------------------------------------------------------
def reset(cfg: EnvConfig, params: EnvParams) -> EnvState:
    del params
    return EnvState(windows=jnp.full((cfg.W,), -1, jnp.int32), t=jnp.array(0, jnp.int32),
                    prev=jnp.array(-1, jnp.int32))


def action_mask(cfg: EnvConfig, params: EnvParams, state: EnvState) -> jnp.ndarray:
    """(N,) bool: the action filter. Never empty for a problem whose goal is reachable: if the
    reach condition leaves nothing (too few windows), it falls back to adjacency alone."""
    first = state.t == 0
    near = jnp.where(first, params.start, params.adj[jnp.maximum(state.prev, 0)])
    near = near & params.valid
    reach = params.dist_goal <= (cfg.W - 1 - state.t)
    ok = near & reach
    return jnp.where(jnp.any(ok), ok, near)


def observe(cfg: EnvConfig, params: EnvParams, state: EnvState) -> Obs:
    mask = action_mask(cfg, params, state)
    prev = jnp.maximum(state.prev, 0)
    has_prev = state.prev >= 0
    is_prev = (jnp.arange(cfg.N) == state.prev) & has_prev
    visited = jnp.sum(state.windows[None, :] == jnp.arange(cfg.N)[:, None], axis=1) / cfg.W
    left = cfg.W - 1 - state.t
    slack = (left - jnp.minimum(params.dist_goal, 50)) / cfg.W
    dyn = jnp.stack([is_prev, params.adj[prev] & has_prev, mask, visited, slack,
                     jnp.broadcast_to(state.t / cfg.W, (cfg.N,))], axis=1).astype(
        params.feats.dtype)
    prev_c = jnp.where(has_prev, params.feats[prev, :2], params.glob[:2])
    glob = jnp.concatenate([params.glob, prev_c, (state.t / cfg.W)[None]]).astype(
        params.feats.dtype)
    return Obs(regions=jnp.concatenate([params.feats, dyn], axis=1), glob=glob, adj=params.adj,
               valid=params.valid, mask=mask)


def step(cfg: EnvConfig, state: EnvState, action: jnp.ndarray) -> EnvState:
    """Choose ``action`` as the region of window ``state.t``."""
    a = jnp.asarray(action, jnp.int32)
    return EnvState(windows=state.windows.at[state.t].set(a), t=state.t + 1, prev=a)


def to_assignment(cfg: EnvConfig, windows: jnp.ndarray) -> jnp.ndarray:
    """(..., W) window regions -> (..., n_assign) assignment."""
    return jnp.take(windows, jnp.asarray(cfg.entry_window), axis=-1)


class Outcome(NamedTuple):
    objective: jnp.ndarray  # (B,) QP optimum, inf where infeasible
    feasible: jnp.ndarray  # (B,) bool
    reward: jnp.ndarray  # (B,)


def evaluate(cfg: EnvConfig, params: EnvParams, windows: jnp.ndarray) -> Outcome:
    """Solve the fixed-assignment QPs of ``windows`` (B, W) for one problem and score them."""
    return evaluate_assignments(cfg, params, to_assignment(cfg, windows))


def evaluate_assignments(cfg: EnvConfig, params: EnvParams, regions: jnp.ndarray) -> Outcome:
    """As :func:`evaluate` for full assignments ``regions``: (B, n_assign) int."""
    best = solve_device(params.solver, cfg.solver, jnp.asarray(regions, jnp.int32).T)
    return Outcome(objective=best.objective, feasible=best.valid,
                   reward=reward(params.c_star, best.objective, best.valid))


def reward(c_star, objective, feasible):
    r = (c_star - objective) / c_star
    r = jnp.where(feasible & jnp.isfinite(objective), r, REWARD_MIN)
    return jnp.clip(jnp.nan_to_num(r, nan=REWARD_MIN), REWARD_MIN, 0.0)

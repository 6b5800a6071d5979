r"""The route MDP of a map policy: one decision per region change, an action space that can
express every assignment of a walk through the region graph.

An episode builds one assignment for one query of a map. Step ``t`` chooses the region
``r_t`` of the route's ``t``-th region and, for ``t >= 1``, its **switch time** ``s_t``, the
first assignment entry in ``r_t`` (the dwell of ``r_{t-1}`` is ``s_t - s_{t-1}``); or
**STOP**, when the current region holds the goal: it keeps every entry left. The factored
action ``(r, s)`` is masked so that every masked sequence is a walk that reaches the goal in
time, and every such walk (of at most ``L - 1`` regions) is allowed:

* ``r_0`` holds the start; ``r_t`` (``t >= 1``) overlaps ``r_{t-1}`` and differs from it
  (revisits are allowed: a walk, not a path);
* ``hop(r_t) <= L - 2 - t`` (decisions left for the regions to the goal, then STOP), and
  ``s_t`` in ``[s_{t-1} + 1, K - 1 - hop(r_t)]`` (every later region keeps one entry);
* STOP only in a goal region. A finished episode's later steps are no-ops.

The switch-time head scores each entry against a geometric estimate (:func:`heuristic`): the
fraction ``f`` of the route's length from the start to the overlap point of ``(r_{t-1},
r_t)`` (the route so far, then the shortest geometric continuation to the goal), mapped
through the rest-to-rest minimum-energy profile of a double integrator, ``3τ² - 2τ³ = f``.

Device side: pure functions of :class:`RouteParams` (one query, stack for many),
:class:`RouteState` and the static :class:`RouteConfig`; the reward of a finished sequence
comes from the batched QP solver on the map's shared data (:class:`RouteShared`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.assignment import Candidate, switch_windows
from jaxlns.qp.batched.api import pad_entries
from jaxlns.qp.batched.solver import solve_jit
from jaxlns.rl.family_mdp import reward
from jaxlns.rl.map import FAR, N_STATIC, MapGeometry, QueryFeatures

#: features of each region that the query adds (start, goal, hop, distances)
N_QUERY = 5
#: features of each region that change during the episode
N_DYNAMIC = 9
#: the value of ``rest``/``first`` where no route exists (in units of the map's scale)
_NO_ROUTE = 4.0


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """Static description of a map's route MDP (hashable: a jit static argument)."""

    N: int  # regions
    K: int  # assignment entries
    L: int  # decisions per episode: at most L - 1 regions, then STOP
    d: int  # position dimension
    solver: object = None  # the batched QP solver's static part (SolverStatic), for rewards

    @property
    def STOP(self) -> int:  # noqa: N802 (an action index, like a constant)
        return self.N

    @property
    def n_global(self) -> int:
        return 3 * self.d + 4

    @property
    def n_region(self) -> int:
        return N_STATIC(self.d) + N_QUERY + N_DYNAMIC


class RouteShared(NamedTuple):
    """What every query of the map shares (device arrays)."""

    static: jnp.ndarray  # (N, N_STATIC) region features
    adj: jnp.ndarray  # (N, N) bool overlap, diagonal False
    points: jnp.ndarray  # (N, N, d) overlap points, scaled to the map's box
    solver: object  # qp.batched SolverData of the map (None: no rewards)
    V0: jnp.ndarray  # (T*ny, nx) the unconstrained optimum's basis (prepare.boundary_basis)
    Vf: jnp.ndarray


class RouteParams(NamedTuple):
    """One query (arrays get a leading axis when stacked)."""

    start: jnp.ndarray  # (N,) bool
    goal: jnp.ndarray  # (N,) bool
    hop: jnp.ndarray  # (N,) int32 hops to a goal region (FAR: none)
    rest: jnp.ndarray  # (N, N) scaled geometric length from o(a, b) to the goal via b
    qfeat: jnp.ndarray  # (N, N_QUERY) the query's region features
    p0: jnp.ndarray  # (d,) start position, scaled
    pf: jnp.ndarray  # (d,) goal position, scaled
    x0: jnp.ndarray  # (nx,) boundary states (the QP's)
    xf: jnp.ndarray
    c_star: jnp.ndarray  # () best known cost (the label's)


class RouteState(NamedTuple):
    route: jnp.ndarray  # (L,) int32 regions, -1 unused
    sw: jnp.ndarray  # (L,) int32 first entry of each route region (K unused)
    t: jnp.ndarray  # () int32 decisions taken
    cur: jnp.ndarray  # () int32 current region (-1 before the first decision)
    n: jnp.ndarray  # () int32 first entry of the current region
    entry: jnp.ndarray  # (d,) where the route entered the current region (scaled)
    length: jnp.ndarray  # () route length from the start to ``entry`` (scaled)
    done: jnp.ndarray  # () bool


class RouteObs(NamedTuple):
    regions: jnp.ndarray  # (N, n_region)
    glob: jnp.ndarray  # (n_global,)
    adj: jnp.ndarray  # (N, N) bool, for message passing
    valid: jnp.ndarray  # (N,) bool (all True: one map, no padding)
    mask: jnp.ndarray  # (N + 1,) bool: the region filter, then STOP
    sw_lo: jnp.ndarray  # () int32 first allowed switch time
    sw_hi: jnp.ndarray  # (N,) int32 last allowed switch time into each region
    heur: jnp.ndarray  # (N,) float the switch time the geometry suggests for each region
    switching: jnp.ndarray  # () bool: the step chooses a switch time (t >= 1, not done)
    cur: jnp.ndarray  # () int32 current region (-1 before the first decision)
    entries: jnp.ndarray  # (K,) int32 0..K-1: the switch times (its shape carries K)


class RouteEnv(NamedTuple):
    """A batch of queries of one map: the shared arrays and the queries' params (leading
    axis P)."""

    shared: RouteShared
    query: RouteParams


# ---------------------------------------------------------------------------------------------
# host side
# ---------------------------------------------------------------------------------------------
def make_config(geo: MapGeometry, L: int, solver_static=None) -> RouteConfig:
    return RouteConfig(N=geo.n, K=geo.K, L=int(L), d=geo.d, solver=solver_static)


def shared_of(geo: MapGeometry, solver=None) -> RouteShared:
    """The map's shared arrays; ``solver``: a :class:`jaxlns.rl.map.MapSolver` (rewards) or
    None (sampling only)."""
    pts = np.where(geo.adj[..., None], (geo.points - geo.lo) / geo.scale, 0.0)
    if solver is None:
        data, V0, Vf = None, jnp.zeros((0, 0)), jnp.zeros((0, 0))
    else:
        data, V0, Vf = solver.data, jnp.asarray(solver.basis.V0), jnp.asarray(solver.basis.Vf)
    return RouteShared(static=jnp.asarray(geo.static, jnp.float32), adj=jnp.asarray(geo.adj),
                       points=jnp.asarray(pts), solver=data, V0=V0, Vf=Vf)


def params_of(geo: MapGeometry, x0, xf, c_star: float = 1.0,
              feats: QueryFeatures | None = None) -> RouteParams:
    """One query's params (host numpy arrays; :func:`stack` several)."""
    f = geo.features(x0, xf) if feats is None else feats
    rest = np.where(np.isfinite(f.rest), f.rest / geo.scale, _NO_ROUTE)
    qfeat = np.stack([f.start, f.goal, np.minimum(f.hop, 20) / 5.0, f.to_goal, f.from_start],
                     axis=1).astype(np.float32)
    d = geo.d
    return RouteParams(start=f.start, goal=f.goal, hop=f.hop.astype(np.int32), rest=rest,
                       qfeat=qfeat, p0=(np.asarray(x0, float)[:d] - geo.lo) / geo.scale,
                       pf=(np.asarray(xf, float)[:d] - geo.lo) / geo.scale,
                       x0=np.asarray(x0, float), xf=np.asarray(xf, float),
                       c_star=np.asarray(c_star, float))


def stack(rows: list[RouteParams]) -> RouteParams:
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *rows)


def route_length(assignments) -> int:
    """Most regions in the routes of ``assignments`` (..., K)."""
    a = np.asarray(assignments).reshape(-1, np.shape(assignments)[-1])
    return int(max(1 + np.count_nonzero(np.diff(r)) for r in a)) if len(a) else 1


def expert_actions(cfg: RouteConfig, geo: MapGeometry, assignment, x=None,
                   window: bool = True):
    """The actions that build ``assignment`` (K,): ``(actions (L, 2) int32, lo (L,), hi (L,))``
    — at step ``t`` the region and switch time, then STOP (and no-op STOPs); ``[lo, hi]`` the
    switch times the label's trajectory ``x`` (T, nx) also allows at each step (where every
    entry between the two stays in the region it would get: a switch anywhere in it leaves
    ``x`` feasible, so the cost is the label's or lower), the label's own without ``x`` or
    with ``window=False``. None when the route does not fit ``L - 1`` regions or has two
    consecutive regions that do not overlap (waypoint mode allows such jumps)."""
    a = np.asarray(assignment, int)
    cut = np.flatnonzero(np.diff(a)) + 1
    route = np.r_[a[0], a[cut]]
    sw = np.r_[0, cut]
    if len(route) > cfg.L - 1 or any(not geo.adj[p, q] for p, q in zip(route, route[1:])):
        return None
    acts = np.zeros((cfg.L, 2), np.int32)
    acts[:, 0] = cfg.STOP
    acts[: len(route), 0], acts[: len(route), 1] = route, sw
    lo, hi = acts[:, 1].copy(), acts[:, 1].copy()
    if x is not None and window and len(route) > 1:
        c = Candidate(tuple(int(r) for r in route), tuple(int(v) for v in sw[1:]))
        early, late = switch_windows(geo.problem, c, np.asarray(x, float))
        lo[1 : len(route)], hi[1 : len(route)] = early, late
    return acts, lo, hi


# ---------------------------------------------------------------------------------------------
# device side: one query, one episode (vmap for more)
# ---------------------------------------------------------------------------------------------
def reset(cfg: RouteConfig, p: RouteParams) -> RouteState:
    return RouteState(route=jnp.full((cfg.L,), -1, jnp.int32),
                      sw=jnp.full((cfg.L,), cfg.K, jnp.int32), t=jnp.array(0, jnp.int32),
                      cur=jnp.array(-1, jnp.int32), n=jnp.array(0, jnp.int32),
                      entry=jnp.asarray(p.p0), length=jnp.zeros((), p.p0.dtype),
                      done=jnp.array(False))


def masks(cfg: RouteConfig, sh: RouteShared, p: RouteParams, s: RouteState):
    """``(mask (N + 1,), lo (), hi (N,))``: the allowed regions and STOP, and the range of
    switch times into each region (see the module's docstring)."""
    first = s.t == 0
    cur = jnp.maximum(s.cur, 0)
    near = jnp.where(first, p.start, sh.adj[cur])
    hi = cfg.K - 1 - jnp.minimum(p.hop, FAR)
    lo = jnp.where(first, 0, s.n + 1)
    ok = near & (p.hop <= cfg.L - 2 - s.t) & (lo <= hi) & ~s.done
    stop = s.done | (~first & p.goal[cur])
    # never empty: where the goal cannot be reached in time (a query beyond the map's
    # decisions), the overlapping regions (the sequence's QP is then infeasible)
    ok = jnp.where(jnp.any(ok) | stop, ok, near & ~s.done)
    return jnp.concatenate([ok, stop[None]]), lo.astype(jnp.int32), hi.astype(jnp.int32)


def scurve_time(f):
    """τ in [0, 1] with ``3τ² - 2τ³ = f``: when a rest-to-rest minimum-energy motion of a
    double integrator along a line has covered the fraction ``f`` of its length."""
    f = jnp.clip(f, 0.0, 1.0)
    return 0.5 - jnp.sin(jnp.arcsin(1.0 - 2.0 * f) / 3.0)


def heuristic(cfg: RouteConfig, sh: RouteShared, p: RouteParams, s: RouteState):
    """``(N,)`` the switch time the geometry suggests for each next region (see the module's
    docstring) and the fraction ``f`` of the route's length at its overlap point."""
    cur = jnp.maximum(s.cur, 0)
    step = jnp.linalg.norm(sh.points[cur] - s.entry, axis=-1)  # entry -> o(cur, r)
    done_len = s.length + step
    f = done_len / jnp.maximum(done_len + p.rest[cur], 1e-9)
    return cfg.K * scurve_time(f), f


def observe(cfg: RouteConfig, sh: RouteShared, p: RouteParams, s: RouteState) -> RouteObs:
    mask, lo, hi = masks(cfg, sh, p, s)
    heur, f = heuristic(cfg, sh, p, s)
    first = s.t == 0
    cur = jnp.maximum(s.cur, 0)
    is_cur = (jnp.arange(cfg.N) == s.cur) & ~first
    visits = jnp.sum(s.route[None, :] == jnp.arange(cfg.N)[:, None], axis=1) / cfg.L
    K = float(cfg.K)
    dyn = jnp.stack([is_cur, sh.adj[cur] & ~first, mask[: cfg.N], visits,
                     jnp.where(first, 0.0, f), jnp.where(first, 0.0, heur / K),
                     (hi - lo) / K, jnp.minimum(p.rest[cur], _NO_ROUTE) / 2.0,
                     jnp.linalg.norm(sh.points[cur] - s.entry, axis=-1)], axis=1)
    regions = jnp.concatenate([sh.static, p.qfeat, dyn.astype(jnp.float32)], axis=1)
    glob = jnp.concatenate([p.p0, p.pf, s.entry,
                            jnp.stack([s.n / K, s.t / cfg.L, s.length, s.done])]).astype(
        jnp.float32)
    return RouteObs(regions=regions, glob=glob, adj=sh.adj, valid=jnp.ones(cfg.N, bool),
                    mask=mask, sw_lo=lo, sw_hi=hi, heur=heur, switching=~first & ~s.done,
                    cur=s.cur, entries=jnp.arange(cfg.K, dtype=jnp.int32))


def step(cfg: RouteConfig, sh: RouteShared, s: RouteState, action) -> RouteState:
    """Apply ``action`` = (region or STOP, switch time) (2,) int."""
    r = jnp.asarray(action[0], jnp.int32)
    first = s.t == 0
    sw = jnp.where(first, 0, jnp.asarray(action[1], jnp.int32))
    stop = (r >= cfg.N) | s.done
    rr = jnp.minimum(r, cfg.N - 1)
    cur = jnp.maximum(s.cur, 0)
    point = jnp.where(first, s.entry, sh.points[cur, rr])
    moved = RouteState(route=s.route.at[s.t].set(rr), sw=s.sw.at[s.t].set(sw), t=s.t + 1,
                       cur=rr, n=sw, entry=point,
                       length=s.length + jnp.linalg.norm(point - s.entry), done=s.done)
    halted = s._replace(t=s.t + 1, done=jnp.array(True))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(stop, a, b), halted, moved)


def to_assignment(cfg: RouteConfig, s: RouteState) -> jnp.ndarray:
    """(K,) the assignment of a finished episode: entry ``i`` in the route region whose
    switch time is the last at or before ``i``."""
    j = jnp.searchsorted(s.sw[1:], jnp.arange(cfg.K), side="right")
    return s.route[j]


class Outcome(NamedTuple):
    objective: jnp.ndarray  # (E,) QP optimum, inf where infeasible
    feasible: jnp.ndarray  # (E,) bool
    reward: jnp.ndarray  # (E,)


def query_data(sh: RouteShared, p: RouteParams):
    """The QP solver's data for query ``p``: the map's, with its boundary states (device
    side; the reach bounds are the map's, which holds for every query whose positions lie in
    the regions and whose velocities are within ``v_max``: :func:`jaxlns.rl.map.sample_queries`)."""
    data = sh.solver
    vstar = sh.V0 @ p.x0 + sh.Vf @ p.xf
    return data._replace(pa=data.pa._replace(x0=p.x0, xf=p.xf),
                         base=data.base._replace(x0=p.x0, xf=p.xf), vstar=vstar)


def evaluate(cfg: RouteConfig, sh: RouteShared, p: RouteParams, assignments) -> Outcome:
    """Solve the QPs of ``assignments`` (E, K) for one query and score them (the window
    MDP's reward: ``clip((C* - Ĉ)/C*, -1000, 0)``, -1000 when infeasible)."""
    a = pad_entries(cfg.solver, jnp.asarray(assignments, jnp.int32))  # to a padded horizon
    best = solve_jit(query_data(sh, p), cfg.solver, a.T)
    return Outcome(objective=best.objective, feasible=best.valid,
                   reward=reward(p.c_star, best.objective, best.valid))

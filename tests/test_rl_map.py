"""Map policies (jaxlns.rl.map, route, map_train, map_policy): the map's fingerprint, query
sampling, the route MDP's factored mask against networkx, labels it expresses exactly, the
boundary-state swap against prepare, imitation and the RL learners on the route MDP, the fast
path's mechanism (batch fitted to the time left, one batched call, never an invalid plan),
its strategy library (in the checkpoint, merged with the beam's candidates, alone when the
beam does not fit the limit), jaxlns.compile, and the command line.

One small map (a ring of four boxes, T = 12), one short training run and one rollout
compilation serve the module; the fast path's ladder is (8, 64) here (64: batched-lns's batch),
so that the module compiles few shapes."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time

import jax
import networkx as nx
import numpy as np
import pytest

import jaxlns
from jaxlns.assignment import default_assignment
from jaxlns.graph import overlap_matrix
from jaxlns.lns.incumbent import Clock
from jaxlns.problem import box, make_problem
from jaxlns.rl import learning, route_mdp
from jaxlns.rl import map as M
from jaxlns.rl import policy as P
from jaxlns.rl.networks import NetConfig, init_params, norm_init
from jaxlns.rl.train import PolicyError

T = 12
NET = NetConfig(hidden=16, layers=1)
#: ``jaxlns train --map`` options that build the ``trained`` fixture's configuration
CLI_TRAIN = ("--algo", "imitation", "--time-limit", 1, "--queries", 8, "--label-time", 0.5,
             "--hidden", 16, "--layers", 1, "--lr", 3e-3, "--episodes", 4)


def ring(T: int = T, shift: float = 0.0):
    """Four boxes in a ring (two routes between opposite corners)."""
    regions = [box(0, 0, 3, 1), box(2, 0, 3, 3 + shift), box(0, 2, 3, 3), box(0, 0, 1, 3)]
    return make_problem(regions, x0=[0.5, 0.5, 0, 0], xf=[2.5, 2.5, 0, 0], T=T, dt=0.4,
                        u_max=20.0, v_max=10.0, name="ring")


@pytest.fixture(scope="module", autouse=True)
def small_ladder():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(M, "LADDER", (8, 64))
        yield


@pytest.fixture(scope="module")
def world():
    p = ring()
    geo = M.MapGeometry.of(p)
    return p, geo


@pytest.fixture(scope="module")
def trained(world, tmp_path_factory):
    """8 training queries labelled by batched-lns and a short imitation run on them (its
    checkpoint): what ``jaxlns train --map`` runs with ``CLI_TRAIN`` (the same compiled
    shapes)."""
    from jaxlns.rl.map_train import train_map

    p, _ = world
    out = tmp_path_factory.mktemp("map") / "ring.ckpt"
    cfg = learning.TrainConfig(algo="imitation", lr=3e-3, episodes=4, net=NET)
    res = train_map(p, cfg, time_limit=1.0, queries=8, label_time=0.5, out=out)
    return res.labels, res, out


@pytest.fixture(scope="module")
def policy(trained):
    from jaxlns.rl.policy import load_policy

    pol = load_policy(str(trained[2]))
    jaxlns.compile(pol.problem, policy=pol)
    return pol


class _Frozen(Clock):
    """A clock on which no time passes until ``thaw()`` first says True (default: never),
    the real clock from then on (its time counted from the start, as a ``Clock``'s): the fast
    path's decisions before that moment follow its estimates alone, not a loaded machine's
    speed nor a thread's pause; those after it keep their real time limit (a loop that runs
    while time is left still ends)."""

    def __init__(self, time_limit: float, thaw=lambda: False):
        super().__init__(time_limit)
        self._thaw, self._thawed = thaw, False

    def elapsed(self) -> float:
        if not self._thawed:
            if not self._thaw():
                return 0.0
            self._thawed = True
        return super().elapsed()


def _frozen_solve(monkeypatch, thaw=lambda: False) -> None:
    """``jaxlns.solve(..., "policy")``'s clock (created in jaxlns/rl/policy.py) a
    :class:`_Frozen` one."""
    monkeypatch.setattr(P, "Clock", lambda limit: _Frozen(limit, thaw))


@pytest.fixture(autouse=True)
def _beam_estimate_as_measured(request):
    """The beam's running estimate back at its compile-time measure after each test that used
    the shared policy: a slow beam in one test does not decide another's schedule."""
    yield
    if "policy" in request.fixturenames:
        pol = request.getfixturevalue("policy")
        pol.seconds["beam"] = pol._beam_measured


# -- the map and its queries ------------------------------------------------------------------
def test_fingerprint_is_the_map_without_the_query(world):
    p, _ = world
    q = M.query(p, [2.5, 0.5, 0, 0], [0.5, 2.5, 0, 0])
    assert M.map_fingerprint(q) == M.map_fingerprint(p)
    assert M.map_fingerprint(p.replace(name="other")) == M.map_fingerprint(p)
    other = ring(shift=0.5)
    assert M.map_fingerprint(other) != M.map_fingerprint(p)
    assert M.map_mismatch(M.map_dict(p), other) == "regions"
    assert M.map_mismatch(M.map_dict(p), p.replace(T=T + 1)) == "T"
    assert M.map_mismatch(M.map_dict(p), q) is None
    with pytest.raises(jaxlns.ProblemError, match="xf"):
        M.query(p, [0.5, 0.5, 0, 0], [5.0, 5.0, 0, 0])  # in no region


def test_query_sampling_uniform_rest_to_rest_seeded(world):
    p, geo = world
    a = M.sample_queries(p, 40, seed=3)
    b = M.sample_queries(p, 40, seed=3)
    c = M.sample_queries(p, 40, seed=4)
    assert [q.x0.tolist() + q.xf.tolist() for q in a] == [q.x0.tolist() + q.xf.tolist()
                                                          for q in b]
    assert a[0].x0.tolist() != c[0].x0.tolist()
    for q in a:
        assert np.all(q.x0[2:] == 0) and np.all(q.xf[2:] == 0)
        assert geo.inside(q.x0[:2]).any() and geo.inside(q.xf[:2]).any()
        assert M.map_fingerprint(q) == M.map_fingerprint(p)
    # uniform over the union: the ring's four arms hold 3, 2, 2 and 1 unit of area outside
    # the corners they share; the fraction of points in box 0 (area 3 of 8) is about 3/8
    pts = M.sample_points(p, np.random.default_rng(0), 4000)
    assert abs(np.mean([p.regions[0].contains(x) for x in pts]) - 3 / 8) < 0.03


# -- the route MDP ----------------------------------------------------------------------------
def _walk_mask(rcfg, sh, q):
    """Every (route, switch times) the factored mask allows, by walking it."""
    q = jax.tree_util.tree_map(jax.numpy.asarray, q)  # a jitted closure's constants
    masks = jax.jit(lambda s: route_mdp.masks(rcfg, sh, q, s))
    step = jax.jit(lambda s, a: route_mdp.step(rcfg, sh, s, a))
    out = set()

    def walk(s, route, sw):
        mask, lo, hi = (np.asarray(v) for v in masks(s))
        if mask[rcfg.STOP] and not bool(s.done):
            out.add((tuple(route), tuple(sw)))
        for r in np.flatnonzero(mask[: rcfg.N]):
            times = [0] if not route else range(int(lo), int(hi[r]) + 1)
            for t in times:
                walk(step(s, np.array([r, t])), route + [int(r)], sw + ([t] if route else []))

    walk(route_mdp.reset(rcfg, q), [], [])
    return out


def test_factored_mask_allows_exactly_the_walks_that_reach_the_goal(world):
    """The mask allows exactly the walks of the overlap graph (no region twice in a row) from a
    start region to a goal region in at most L - 1 regions, with strictly increasing switch
    times in 1..K-1: enumerated independently with networkx."""
    p, geo = world
    K, L = 6, 5
    p6 = ring(T=K + 1)
    geo6 = M.MapGeometry.of(p6)
    rcfg = route_mdp.RouteConfig(N=geo6.n, K=K, L=L, d=2)
    sh = route_mdp.shared_of(geo6)
    G = nx.Graph(geo6.adj)
    for x0, xf in [([0.5, 0.5], [2.5, 2.5]), ([2.5, 0.5], [2.5, 0.5]), ([0.5, 2.5], [2.9, 1.5])]:
        q = jax.tree_util.tree_map(np.asarray, route_mdp.params_of(geo6, [*x0, 0, 0], [*xf, 0, 0]))
        starts = np.flatnonzero(q.start)
        goals = set(np.flatnonzero(q.goal).tolist())
        want = set()
        for n in range(1, L):
            for route in itertools.product(range(geo6.n), repeat=n):
                if route[0] not in starts or route[-1] not in goals:
                    continue
                if any(not G.has_edge(a, b) for a, b in zip(route, route[1:])):
                    continue
                for sw in itertools.combinations(range(1, K), n - 1):
                    want.add((route, sw))
        got = _walk_mask(rcfg, sh, q)
        assert got == want and want, (x0, xf, len(got), len(want))


def test_labels_are_expressed_exactly(world, trained):
    """The expert actions of every label rebuild the label's assignment, each allowed by the
    mask, and the switch-time target range holds the label's own switch time."""
    p, geo = world
    labels, res, _ = trained
    rcfg = route_mdp.RouteConfig(N=geo.n, K=geo.K, L=res.meta["L"], d=2)
    sh = route_mdp.shared_of(geo)
    for lab in labels:
        acts, lo, hi = route_mdp.expert_actions(rcfg, geo, lab.regions, lab.x)
        q = jax.tree_util.tree_map(np.asarray, route_mdp.params_of(geo, lab.query.x0, lab.query.xf))
        s = route_mdp.reset(rcfg, q)
        for t, a in enumerate(acts):
            mask, mlo, mhi = route_mdp.masks(rcfg, sh, q, s)
            assert bool(mask[a[0]]), (t, a)
            if a[0] < rcfg.N and t > 0:
                assert mlo <= a[1] <= mhi[a[0]] and lo[t] <= a[1] <= hi[t]
            s = route_mdp.step(rcfg, sh, s, a)
        assert bool(s.done)
        np.testing.assert_array_equal(np.asarray(route_mdp.to_assignment(rcfg, s)), lab.regions)



def test_label_time_adapts_to_the_first_labels(world, trained, monkeypatch):
    """Without ``label_time`` the first chunk is labelled at the probe limit and the rest at
    LABEL_FACTOR times its labels' median time to their final objective, clipped to
    LABEL_TIME_MIN..probe; a given ``label_time`` is used for every chunk."""
    from jaxlns.rl import map_train as MT

    p, _ = world
    lab = trained[0][0]
    limits = []

    def fake(queries, limit, *a):
        limits.append(limit)
        return [MT.Label(q, 1.0, lab.regions, lab.x, 0.1 * (i + 1)) for i, q in
                enumerate(queries)]

    monkeypatch.setattr(MT, "label_queries", fake)
    labels, _ = MT.label_map(p, 60.0, queries=24)
    # the first chunk's times: 0.1 .. 0.8, median 0.45
    assert len(labels) == 24 and limits[0] == MT.LABEL_PROBE_S
    assert limits[1:] == [pytest.approx(MT.LABEL_FACTOR * 0.45)] * 2
    limits.clear()
    MT.label_map(p, 60.0, queries=16, label_time=0.3)
    assert limits == [0.3, 0.3]
    short = [MT.Label(lab.query, 1.0, lab.regions, lab.x, 1e-3)] * 3
    assert MT.adaptive_label_time(short) == MT.LABEL_TIME_MIN
    slow = [MT.Label(lab.query, 1.0, lab.regions, lab.x, 9.0)]
    assert MT.adaptive_label_time(slow) == MT.LABEL_PROBE_S
    assert MT.adaptive_label_time([]) == MT.LABEL_PROBE_S

@pytest.mark.numeric
def test_boundary_swap_equals_prepare(world):
    """The map's solver data with a query's boundary states equals prepare() of the query, and
    the route MDP's QP rewards equal Clarabel's objectives."""
    from jaxlns.qp.batched import prepare
    from jaxlns.qp.batched.prepare import boundary_basis, with_boundary
    from jaxlns.qp.reference import solve_fixed

    p, geo = world
    data, _ = prepare(p)
    basis = boundary_basis(data)
    for q in M.sample_queries(p, 3, seed=9):
        want, _ = prepare(q)
        got = with_boundary(data, basis, q.x0, q.xf)
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
    solver = M.MapSolver(p, ladder=(8,))
    rcfg = route_mdp.RouteConfig(N=geo.n, K=geo.K, L=5, d=2, solver=solver.st)
    sh = route_mdp.shared_of(geo, solver)
    q = M.sample_queries(p, 1, seed=11)[0]
    qp = jax.tree_util.tree_map(np.asarray, route_mdp.params_of(geo, q.x0, q.xf, 1.0))
    route = [int(np.flatnonzero(qp.start)[0])]
    while not qp.goal[route[-1]]:
        route.append(int(np.flatnonzero(geo.adj[route[-1]] & (geo.hops[:, np.flatnonzero(
            qp.goal)].min(1) < geo.hops[route[-1], np.flatnonzero(qp.goal)].min()))[0]))
    from jaxlns.graph import path_to_assignment

    a = path_to_assignment(q, route)
    out = route_mdp.evaluate(rcfg, sh, qp, np.repeat(a[None], 8, 0))  # the ladder's shape
    ref = solve_fixed(q, a)
    assert bool(out.feasible[0]) and ref.status == "optimal"
    assert float(out.objective[0]) == pytest.approx(ref.objective, rel=1e-6)


# -- learning ---------------------------------------------------------------------------------
def test_imitation_learns_the_labels_routes(world, trained):
    """After the short imitation run the beam's best route is the label's on most training
    queries, and the learning curve is finite."""
    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    labels, res, out = trained
    assert res.meta["labels"] == len(labels) and res.meta["fingerprint"] == \
        M.map_fingerprint(world[0])
    assert all(np.isfinite(r["loss"]) for r in res.curves)
    pol = load_map_checkpoint(out)
    hit = 0
    for lab in labels:
        b = pol.propose(lab.query)
        route = b.route[0][b.route[0] >= 0]
        cut = np.flatnonzero(np.diff(lab.regions)) + 1
        hit += list(route) == list(np.r_[lab.regions[0], lab.regions[cut]])
    assert hit >= 0.6 * len(labels), (hit, len(labels))


@pytest.fixture(scope="module")
def route_rl(world, trained):
    """Six labelled queries as a route environment with QP rewards, a fresh network and one
    jitted rollout (4 episodes each) shared by the learners."""
    p, geo = world
    labels, res, _ = trained
    cfg = learning.TrainConfig(algo="ppo", episodes=4, lr=3e-3, epochs=1, minibatches=1, net=NET)
    solver = M.MapSolver(p, ladder=(8,))
    rcfg = route_mdp.RouteConfig(N=geo.n, K=geo.K, L=res.meta["L"], d=2, solver=solver.st)
    sh = route_mdp.shared_of(geo, solver)
    env = route_mdp.RouteEnv(sh, route_mdp.stack([
        route_mdp.params_of(geo, lab.query.x0, lab.query.xf, lab.objective)
        for lab in labels[:6]]))
    q0 = jax.tree_util.tree_map(lambda a: a[0], env.query)
    obs0 = route_mdp.observe(rcfg, sh, q0, route_mdp.reset(rcfg, q0))
    params = init_params(cfg.net, jax.random.PRNGKey(0), obs0, K=rcfg.K)
    norm = norm_init(obs0.regions.shape[-1], obs0.glob.shape[-1])
    ro_fn = jax.jit(lambda prm, key: learning.rollout(cfg, rcfg, prm, norm, env, key, cfg.episodes))
    return cfg, params, norm, ro_fn


@pytest.mark.parametrize("algo", ["reinforce", "ppo", "trpo"])
def test_policy_gradient_learners_run_on_the_route_mdp(world, route_rl, algo):
    """A few iterations of each learner on the route MDP (from scratch): finite losses, the
    sampled sequences stay valid assignments, and the update changes the policy."""
    import dataclasses

    from jaxlns.rl import ppo, reinforce, trpo
    from jaxlns.rl.train import learning_rewards

    _, geo = world
    cfg0, params, norm, ro_fn = route_rl
    cfg = dataclasses.replace(cfg0, algo=algo)
    learner = {"reinforce": reinforce, "ppo": ppo, "trpo": trpo}[algo]
    opt = learner.optimizer(cfg).init(params["value"] if algo == "trpo" else params)
    upd = jax.jit(lambda prm, o, ro, k, rw: learner.update(cfg, prm, o, norm, ro, k, rw))
    lp_fn = jax.jit(lambda prm, ro: learning.log_probs(cfg, prm, norm, ro.obs, ro.actions)[0])

    key = jax.random.PRNGKey(1)
    first = params
    for _ in range(3):
        key, k1, k2 = jax.random.split(key, 3)
        ro = ro_fn(params, k1)
        params, opt, info = upd(params, opt, ro, k2, learning_rewards(cfg, ro.rewards))
        assert all(np.isfinite(float(v)) for v in info.values()), info
        a = np.asarray(ro.windows)
        assert a.min() >= 0 and a.max() < geo.n
        assert np.all(np.isfinite(np.asarray(lp_fn(first, ro))))
    moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b))
                                                      .max()), first["policy"],
                                   params["policy"])
    assert max(jax.tree_util.tree_leaves(moved)) > 0


# -- the fast path ----------------------------------------------------------------------------
def test_fast_path_plans_are_valid_and_near_batched_lns(policy, monkeypatch):
    pol = policy
    # the estimates fixed where both the beam and the largest batch fit the limit, and the
    # clock frozen (the calls around the best go on until their moves run out): measured on a
    # loaded machine, or after a thread's pause, the batch would shrink or not start; what is
    # tested is the plans' validity and quality (batched-lns ends when it has converged)
    _timed(pol, monkeypatch, {8: 0.002, 64: 0.02}, finish=0.001, host=0.001,
           host_library=0.001, moves=0.001)
    _frozen_solve(monkeypatch)
    for q in M.sample_queries(pol.problem, 4, seed=5):
        monkeypatch.setitem(pol.seconds, "beam", 0.001)  # a call's search moves its estimate
        plan = jaxlns.solve(q, "policy", policy=pol, time_limit=0.1, certify=False)
        ref = jaxlns.solve(q, "batched-lns", time_limit=30.0, certify=False)
        assert plan.status == "feasible" and jaxlns.check_plan(q, plan).valid
        assert plan.stats["map_policy"] and plan.stats["batch"] in pol.solver.ladder
        assert plan.objective <= ref.objective * 1.2
        assert plan.lower_bound is not None and plan.lower_bound <= plan.objective


def test_fast_path_fits_its_batch_to_the_time_left_in_one_call(policy, monkeypatch):
    """The batch is the largest ladder size whose measured time fits the time left, solved by
    one call (a second only with time for it); nothing fits: no_solution at once."""
    pol = policy
    q = M.sample_queries(pol.problem, 1, seed=6)[0]
    calls = []
    real = pol.solver.solve

    def counted(x0, xf, regions, record=True):
        calls.append(len(regions))
        return real(x0, xf, regions, record=False)

    monkeypatch.setattr(pol.solver, "solve", counted)
    monkeypatch.setitem(pol.seconds, "finish", 0.001)
    assert pol.seconds["host"] > 0 and pol.seconds["host_library"] > 0  # measured by compile
    monkeypatch.setitem(pol.seconds, "host", 0.001)
    monkeypatch.setitem(pol.seconds, "host_library", 0.0005)
    for secs, want in (({8: 0.001, 64: 1.0}, 8), ({8: 0.001, 64: 0.0035}, 64)):
        monkeypatch.setattr(pol.solver, "seconds", secs)
        calls.clear()
        # no time passes until the first call (the beam search before it, real, would take
        # more than the limit on a loaded machine); the real clock from then on
        plan = pol.plan(q, 0.03, refine=False, clock=_Frozen(0.03, lambda: bool(calls)))
        assert plan.status == "feasible" and calls[0] == want and len(calls) <= 2, calls
        assert plan.stats["batch"] == want
    calls.clear()
    monkeypatch.setattr(pol.solver, "seconds", {8: 1.0, 64: 4.0})
    plan = pol.plan(q, 0.03, refine=False)
    assert plan.status == "no_solution" and calls == []
    # the host's time to build the batch is budgeted too: a batch that fits the time left
    # only without it is not started
    monkeypatch.setattr(pol.solver, "seconds", {8: 0.001, 64: 1.0})
    monkeypatch.setitem(pol.seconds, "host", 0.05)
    monkeypatch.setitem(pol.seconds, "host_library", 0.05)
    plan = pol.plan(q, 0.03, refine=False)
    assert plan.status == "no_solution" and calls == []
    # an estimate left high by one slow call decays back to the compile-time measure (only a
    # call updates it): refused at first, answered again after a few refusals
    monkeypatch.setattr(pol.solver, "seconds", {8: 1.0})
    monkeypatch.setattr(pol.solver, "measured", {8: 0.001})
    monkeypatch.setitem(pol.seconds, "host", 0.001)
    monkeypatch.setitem(pol.seconds, "host_library", 0.0005)
    # (the beam left out: its own time is the next part's)
    monkeypatch.setitem(pol.seconds, "beam", None)
    got = [pol.plan(q, 0.03, refine=False).status for _ in range(12)]
    assert got[0] == "no_solution" and got[-1] == "feasible", got
    assert pol.solver.seconds[8] < 0.03
    # a beam search slower than its estimate (a loaded machine) leaves no batch time at
    # first; its running estimate rises until the beam is skipped and the library answers
    monkeypatch.setitem(pol.seconds, "beam", 0.001)
    monkeypatch.setattr(pol, "_beam_measured", 0.001)
    monkeypatch.setattr(pol.solver, "seconds", {8: 0.001})
    slow, ran = pol.propose, []

    def slow_beam(problem, width):
        ran.append(1)
        time.sleep(0.035)
        return slow(problem, width)

    monkeypatch.setattr(pol, "propose", slow_beam)
    plans = [pol.plan(q, 0.03, refine=False) for _ in range(12)]
    got = [p.status for p in plans]
    assert got[0] == "no_solution" and "feasible" in got, got
    first = got.index("feasible")
    assert plans[first].stats["beam_skipped"] and pol.seconds["beam"] > 0.01
    assert len(ran) >= 2  # refused while the estimate rose, then skipped


def test_fast_path_never_returns_an_invalid_plan(policy, monkeypatch):
    """A policy whose proposals are all infeasible (a jump between regions that do not overlap,
    a start outside its region: from the beam, the library and the routes) gives no_solution,
    not a plan."""
    from jaxlns.rl import map_policy as MP

    pol = policy
    q = M.query(pol.problem, [0.5, 0.5, 0, 0], [2.5, 2.5, 0, 0])
    K = pol.rcfg.K

    def bad(b, k, K_):
        jump = np.r_[np.zeros(K // 2, int), np.full(K - K // 2, 2)]  # 0 and 2 do not overlap
        wrong = np.full(K, 2)  # x0 is not in region 2
        return np.array([jump, wrong])

    monkeypatch.setattr(MP, "candidates", bad)
    monkeypatch.setattr(pol, "library", _infeasible_library(pol, q))
    monkeypatch.setattr(pol, "routes", lambda problem, n: bad(None, n, K))
    for limit in (0.02, 0.1):
        plan = jaxlns.solve(q, "policy", policy=pol, time_limit=limit, certify=False,
                            refine=False)
        assert plan.status == "no_solution" and plan.x is None


def _no_routes(problem, n):
    """A policy's ``routes`` that finds none (the tests of the library's and the beam's
    mechanisms)."""
    return np.zeros((0, problem.n_assign), int)


def _infeasible_library(pol, q):
    """A library of strategies infeasible for ``q`` (0.5, 0.5 to 2.5, 2.5), recorded at
    ``q``'s own start and goal: a jump between boxes 0 and 2 (which do not overlap) and every
    single box (none holds both ends)."""
    from jaxlns.rl.strategies import Library

    K = pol.rcfg.K
    rows = [np.r_[np.zeros(K // 2, int), np.full(K - K // 2, 2)]] + \
        [np.full(K, r) for r in range(4)]
    f = np.repeat(np.r_[q.x0[:2], q.xf[:2]][None], len(rows), 0)
    return Library(f.astype(np.float32), np.array(rows, np.int16))


# -- the strategy library ---------------------------------------------------------------------
def test_library_round_trips_through_the_checkpoint(world, trained):
    """The checkpoint carries the kept labels' start/goal positions and assignments, and the
    loaded policy's library equals them."""
    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    labels, res, out = trained
    lib = res.library
    assert lib.n == len(labels) == res.meta["library"] > 0
    assert lib.features.shape == (len(labels), 4) and lib.assignment.dtype == np.int16
    for i, lab in enumerate(labels):
        np.testing.assert_allclose(lib.features[i], np.r_[lab.query.x0[:2], lab.query.xf[:2]],
                                   rtol=1e-6)
        np.testing.assert_array_equal(lib.assignment[i], lab.regions)
        np.testing.assert_allclose(lib.positions[i], lab.x[:, :2], rtol=1e-6)
    got = load_map_checkpoint(out).library
    np.testing.assert_array_equal(got.features, lib.features)
    np.testing.assert_array_equal(got.assignment, lib.assignment)
    np.testing.assert_array_equal(got.positions, lib.positions)


def test_checkpoint_without_library_loads_empty_and_a_bad_one_is_refused(trained, tmp_path):
    from flax import serialization

    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    blob = serialization.msgpack_restore(trained[2].read_bytes())
    old = {k: v for k, v in blob.items() if k != "library"}
    f = tmp_path / "old.ckpt"
    f.write_bytes(serialization.msgpack_serialize(old))
    pol = load_map_checkpoint(f)
    assert pol.library.n == 0 and pol.library.assignment.shape == (0, pol.rcfg.K)
    assert pol.nearest(pol.problem, 8).shape == (0, pol.rcfg.K)
    # a library without the trajectories' positions: its strategies as they are
    lib = blob["library"]
    f.write_bytes(serialization.msgpack_serialize(
        dict(blob, library={k: v for k, v in lib.items() if k != "positions"})))
    pol = load_map_checkpoint(f)
    assert pol.library.positions is None and pol.library.n == int(lib["n"])
    got = pol.nearest(pol.problem, 4)
    own = np.asarray(lib["assignment"])
    assert {a.astype(np.int16).tobytes() for a in got} <= \
        {a.astype(np.int16).tobytes() for a in np.concatenate([own, own[:, ::-1]])}
    for broken in (dict(lib, assignment=np.full_like(lib["assignment"], 9)),
                   dict(lib, positions=np.full_like(lib["positions"], np.nan))):
        f.write_bytes(serialization.msgpack_serialize(dict(blob, library=broken)))
        with pytest.raises(PolicyError, match="library"):
            load_map_checkpoint(f)
    # the observation's layout (taken from shapes alone) must be the recorded one
    meta = json.loads(blob["meta"])
    n_reg, n_glob = meta["features"]
    for wrong in ([n_reg + 1, n_glob], [n_reg, n_glob - 1]):
        f.write_bytes(serialization.msgpack_serialize(
            dict(blob, meta=json.dumps(dict(meta, features=wrong)))))
        with pytest.raises(PolicyError, match="features"):
            load_map_checkpoint(f)


def test_retime_moves_switches_with_the_legs():
    """retime: a straight trajectory at constant speed from x = 0 to 10, switching regions at
    x = 5 (waypoint 10 of 21); a query from x = -10 puts the switch point at 3/4 of the new
    polyline, so the switch moves to waypoint 15; the trajectory's own query keeps it; no
    switch, nothing to move; on random strategies the route is kept and the switch times stay
    strictly increasing within 1..K-1."""
    from jaxlns.rl.strategies import retime

    P, K = 21, 20
    pos = np.c_[np.linspace(0, 10, P), np.zeros(P)]
    a = np.r_[np.zeros(10, int), np.ones(K - 10, int)]
    np.testing.assert_array_equal(retime(a, pos, [0, 0], [10, 0]), a)
    got = retime(a, pos, [-10, 0], [10, 0])
    assert np.flatnonzero(np.diff(got)).tolist() == [14] and got[0] == 0 and got[-1] == 1
    got = retime(a, pos, [0, 0], [30, 0])  # the switch point at 1/6 of the way
    assert np.flatnonzero(np.diff(got)).tolist() == [2]
    np.testing.assert_array_equal(retime(np.full(K, 3), pos, [-5, 0], [10, 0]), np.full(K, 3))
    rng = np.random.default_rng(3)
    for _ in range(200):
        n_sw = int(rng.integers(1, 8))
        sw = np.sort(rng.choice(np.arange(1, K), n_sw, replace=False))
        route = rng.permutation(9)[: n_sw + 1]
        a = route[np.searchsorted(sw, np.arange(K), side="right")]
        pos = np.cumsum(rng.normal(size=(P, 2)), axis=0)
        got = retime(a, pos, rng.normal(size=2) * 5, rng.normal(size=2) * 5)
        cut = np.flatnonzero(np.diff(got)) + 1
        np.testing.assert_array_equal(got[np.r_[0, cut]], route)
        assert len(cut) == n_sw and cut.min() >= 1 and cut.max() <= K - 1


def test_nearest_retimes_with_positions(trained):
    """With the trajectories' positions, the library's candidates are the nearest strategies
    retimed to the query, the nearest one also as it is (second); the same rows without
    positions give the assignments as they are."""
    from jaxlns.rl.strategies import ROW_HASH, Library, nearest, retime

    lib = trained[1].library
    h = lib.assignment.astype(np.int64) @ ROW_HASH[: lib.assignment.shape[1]]
    q = M.sample_queries(trained[0][0].query, 1, seed=77)[0]
    plain = nearest(Library(lib.features, lib.assignment), h, q.x0, q.xf, 6, 2)
    got = nearest(lib, h, q.x0, q.xf, 6, 2)
    first = [j for j in np.argsort(np.sum((lib.features - np.r_[q.x0[:2], q.xf[:2]]) ** 2, 1),
                                   kind="stable")
             if (lib.assignment[j] == plain[0]).all()][0]
    np.testing.assert_array_equal(got[0], retime(lib.assignment[first], lib.positions[first],
                                                 q.x0, q.xf))
    assert any((row == plain[0]).all() for row in got[:2])
    assert len({r.astype(np.int16).tobytes() for r in got}) == len(got) <= 6


def test_graft_reroutes_a_neighbours_strategy_onto_the_querys_ends():
    """graft: a corridor of six boxes along x; a label's strategy through boxes 2 -> 3, and
    another 1 -> 2 -> 3; a query from box 0 to box 5 gets the route 0..5 (networkx's shortest
    region path, which the labels' parts lie on), its switch times strictly increasing, and
    Clarabel finds the QP of each grafted assignment feasible; a strategy the other way
    (3 -> 2 -> 1) keeps nothing and is left out; one that already starts and ends in the
    query's regions is not touched."""
    from jaxlns.graph import region_graph
    from jaxlns.qp.reference import solve_fixed
    from jaxlns.rl.strategies import (
        ROW_HASH,
        Library,
        graft_table,
        nearest,
        region_paths,
        retime_rows,
        switch_table,
    )

    K = 29
    regions = [box(2 * i, 0, 2 * i + 3, 1) for i in range(6)]
    p = make_problem(regions, x0=[0.5, 0.5, 0, 0], xf=[12.5, 0.5, 0, 0], T=K + 1, dt=0.5,
                     u_max=20.0, v_max=10.0, name="corridor")
    geo = M.MapGeometry.of(p)
    paths = region_paths(geo.adj, geo.centres, geo.points)
    P = K + 1
    a1 = np.r_[np.full(15, 2), np.full(K - 15, 3)]  # x from 4.5 to 7.5, switching at 5.5
    x1 = np.c_[np.linspace(4.5, 7.5, P), np.full(P, 0.5)]
    a2 = np.r_[np.full(10, 1), np.full(10, 2), np.full(K - 20, 3)]  # x from 2.5 to 7.5
    x2 = np.c_[np.linspace(2.5, 7.5, P), np.full(P, 0.5)]
    a3 = np.r_[np.zeros(10, int), np.full(K - 10, 1)]
    x3 = np.c_[np.linspace(0.5, 2.5, P), np.full(P, 0.5)]
    tab = switch_table(np.array([a1, a2, a3, a2[::-1]]), np.array([x1, x2, x3, x2[::-1]]))
    start, goal = geo.inside(p.x0[:2]), geo.inside(p.xf[:2])
    gt, which = graft_table(tab, [0, 1, 3], p.x0, p.xf, K, start, goal, paths)
    assert which.tolist() == [0, 1]
    want = nx.shortest_path(region_graph(p), 0, 5)
    got = retime_rows(gt, np.arange(2), p.x0, p.xf, K)
    for row in got:
        cut = np.flatnonzero(np.diff(row)) + 1
        assert row[np.r_[0, cut]].tolist() == want
        assert np.all(np.diff(cut) > 0) and cut.min() >= 1 and cut.max() <= K - 1
        assert solve_fixed(p, row).status == "optimal"
    # the query from box 0 to box 1: the third label fits as it is, the others are grafted
    q = M.query(p, [0.5, 0.5, 0, 0], [2.5, 0.5, 0, 0])
    gt, which = graft_table(tab, [0, 1, 2], q.x0, q.xf, K, geo.inside(q.x0[:2]),
                            geo.inside(q.xf[:2]), paths)
    assert 2 not in which.tolist()
    lib = Library(np.zeros((3, 4), np.float32), np.array([a1, a2, a3], np.int16),
                  np.array([x1, x2, x3], np.float32))
    h = lib.assignment.astype(np.int64) @ ROW_HASH[:K]
    ends = (geo.inside(q.x0[:2]), geo.inside(q.xf[:2]), paths)
    rows = nearest(lib, h, q.x0, q.xf, 8, 2, ends=ends)
    assert len(rows) >= 2 and all(r[0] == 0 and r[-1] in (0, 1) for r in rows)


def test_map_routes_are_the_line_graphs_shortest(world):
    """MapGeometry.routes: on the ring (the start in boxes 0 and 3, the goal in 1 and 2) the
    shortest as long as jaxlns.route's own line-graph shortest route (an independent Dijkstra
    search) and none shorter, every route distinct, from a start region to a goal region
    through overlapping regions; one region that
    holds both ends gives the one-region route; three boxes whose overlaps share one point
    (links of zero length between them) still end at the goal."""
    from jaxlns.route import shortest_routes

    p, geo = world
    got = geo.routes(p.x0, p.xf, 4)
    assert len(got) >= 2 and len({tuple(r) for r, _ in got}) == len(got)
    length = [float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) for _, pts in got]
    best = shortest_routes(p, 1)[0][1]
    assert np.isclose(length[0], best) and min(length) >= best - 1e-9
    for route, pts in got:
        assert geo.inside(p.x0[:2])[route[0]] and geo.inside(p.xf[:2])[route[-1]]
        assert all(geo.adj[a, b] for a, b in zip(route[:-1], route[1:]))
        assert len(pts) == len(route) + 1
    one = geo.routes([0.5, 0.5, 0, 0], [2.5, 0.5, 0, 0], 2)
    assert one[0][0] == [0]
    tri = make_problem([box(0, 0, 2, 2), box(1, 0, 3, 2), box(1, 0, 2, 5), box(1, 4, 6, 5)],
                       x0=[0.5, 1.0, 0, 0], xf=[5.5, 4.5, 0, 0], T=12, dt=0.4, u_max=20.0,
                       v_max=10.0)
    g3 = M.MapGeometry.of(tri)
    r3 = g3.routes(tri.x0, tri.xf, 3)
    assert r3 and all(r[0] == 0 and r[-1] == 3 for r, _ in r3)


def test_nearest_and_merge():
    """nearest: distinct assignments of the nearest training queries, nearest first; merge:
    library and beam alternate (library first), repeats once, the longer kind fills up."""
    from jaxlns.rl.strategies import BEAM, LIBRARY, Library, merge, nearest

    a = np.array([[0, 0, 1], [0, 1, 1], [0, 0, 1], [2, 2, 2]], np.int16)
    f = np.array([[0, 0, 5, 5], [1, 0, 5, 5], [0.1, 0, 5, 5], [9, 9, 9, 9]], np.float32)
    lib = Library(f, a)
    h = a.astype(np.int64) @ np.random.default_rng(0).integers(1, 2**62, size=3)
    got = nearest(lib, h, [0.05, 0, 0, 0], [5, 5, 0, 0], 8, 2)
    np.testing.assert_array_equal(got, [[0, 0, 1], [0, 1, 1], [2, 2, 2]])
    assert nearest(lib, h, [0.9, 0, 0, 0], [5, 5, 0, 0], 1, 2).tolist() == [[0, 1, 1]]
    beam = np.array([[0, 1, 1], [1, 1, 1], [3, 3, 3], [4, 4, 4]])
    c, src = merge(got, beam, 6)
    assert c.tolist() == [[0, 0, 1], [0, 1, 1], [1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]]
    assert src.tolist() == [LIBRARY, BEAM, BEAM, LIBRARY, BEAM, BEAM]
    c, src = merge(got, beam, 2)
    assert c.tolist() == [[0, 0, 1], [0, 1, 1]] and src.tolist() == [LIBRARY, BEAM]
    c, src = merge(np.zeros((0, 3), int), beam, 3)
    assert c.tolist() == beam[:3].tolist() and set(src.tolist()) == {BEAM}
    c, src = merge(got, np.zeros((0, 3), int), 8)
    assert c.tolist() == got.tolist() and set(src.tolist()) == {LIBRARY}


def test_fast_path_merges_library_and_beam_and_its_plans_pass_the_check(policy, trained,
                                                                         monkeypatch):
    """The first batch holds both kinds; a training query's own strategy is among its
    library candidates, so the plan is at most the label's objective; with the beam's
    candidates removed the library alone answers, and its plans pass jaxlns.check_plan."""
    from jaxlns.rl import map_policy as MP

    pol = policy
    labels = trained[0]
    # the estimates fixed where both the beam and the largest batch fit the limit: measured on
    # a loaded machine they would (rightly) skip the beam or shrink the batch
    fixed = dict(finish=0.001, host=0.001, host_library=0.001, moves=0.001)
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 0.02}, **fixed)
    for lab in labels[:3]:
        q = lab.query
        monkeypatch.setitem(pol.seconds, "beam", 0.001)  # a call's search moves its estimate
        n = len(calls)  # no time passes before the first batched call (a pause, a slow beam)
        plan = pol.plan(q, 0.1, refine=False, clock=_Frozen(0.1, lambda n=n: len(calls) > n))
        st = plan.stats
        assert st["candidates_library"] >= 1 and st["candidates_beam"] >= 1, st
        assert st["candidates_routes"] >= 1
        assert (st["candidates_library"] + st["candidates_beam"] + st["candidates_routes"]
                == st["candidates"])
        assert plan.status == "feasible" and jaxlns.check_plan(q, plan).valid
        assert plan.objective <= lab.objective * (1 + 1e-6)
        assert st["source"] in ("library", "beam", "routes", "slack", "moves")
        assert not st["beam_skipped"]
    monkeypatch.setattr(MP, "candidates", lambda b, k, K: np.zeros((0, K), int))
    for q in [lab.query for lab in labels[:3]] + M.sample_queries(pol.problem, 3, seed=21):
        plan = jaxlns.solve(q, "policy", policy=pol, time_limit=0.1, certify=False,
                            refine=False)
        st = plan.stats
        assert st["candidates_beam"] == 0
        assert st["candidates_library"] + st["candidates_routes"] == st["candidates"] > 0
        if plan.status == "feasible":
            assert st["source"] in ("library", "routes", "slack", "moves")
            assert jaxlns.check_plan(q, plan).valid
        else:
            assert plan.x is None


def _timed(pol, monkeypatch, solver_seconds: dict, **seconds) -> list:
    """The policy's solver counting its calls and not folding their times into its estimates,
    its batch sizes' measured times replaced by ``solver_seconds`` and the fast path's by
    ``seconds``: the list of the calls' batch sizes, in order."""
    calls = []
    real = pol.solver.solve

    def counted(x0, xf, regions, record=True):
        calls.append(len(regions))
        return real(x0, xf, regions, record=False)

    monkeypatch.setattr(pol.solver, "solve", counted)
    monkeypatch.setattr(pol.solver, "seconds", solver_seconds)
    for key, v in seconds.items():
        monkeypatch.setitem(pol.seconds, key, v)
    if "beam" in seconds:  # the beam's estimate relaxes back towards its measured time
        monkeypatch.setattr(pol, "_beam_measured", seconds["beam"])
    return calls


def _no_beam(*a, **kw):
    raise AssertionError("the beam search ran")


def test_too_short_for_the_beam_the_library_answers(policy, trained, monkeypatch):
    """A limit that admits the smallest batch but not the beam search before it (measured
    times) skips the beam: the answer comes from the library (or the query's own routes
    ahead of it), in one call of 8, checked."""
    pol = policy
    lab = trained[0][0]
    # (the host's estimates fixed too: measured on a loaded machine they can exceed the limit)
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 1.0}, finish=0.001, beam=0.5, host=0.001,
                   host_library=0.001)
    # (and no time passes until the first call: a thread's pause would leave no batch time)
    _frozen_solve(monkeypatch, lambda: bool(calls))
    monkeypatch.setattr(pol, "propose", _no_beam)
    plan = jaxlns.solve(lab.query, "policy", policy=pol, time_limit=0.05, certify=False)
    st = plan.stats
    assert st["beam_skipped"] and st["candidates_beam"] == 0 and calls[0] == 8, (st, calls)
    assert plan.status == "feasible"
    assert st["source"] in ("library", "routes", "slack", "moves")
    assert jaxlns.check_plan(lab.query, plan).valid
    assert plan.objective <= lab.objective * (1 + 1e-6)  # its own label is the nearest
    # with time for the beam as well, it runs (and the library is merged with it)
    monkeypatch.setitem(pol.seconds, "beam", 0.001)
    with pytest.raises(AssertionError, match="beam search ran"):
        pol.plan(lab.query, 0.05, refine=False, clock=_Frozen(0.05))


def test_the_beam_is_skipped_where_it_costs_batch_the_library_fills(policy, monkeypatch):
    """Measured times that admit a batch of 64 without the beam and 8 with it: a library of
    20 distinct strategies (40 with their reverses) fills more than 8, so the beam is skipped
    and the batch is 64; a library of 3 (6) does not, so the beam runs."""
    from jaxlns.rl.strategies import Library

    pol = policy
    K = pol.rcfg.K
    q = M.query(pol.problem, [0.5, 0.5, 0, 0], [2.5, 2.5, 0, 0])
    rows = [np.r_[np.zeros(s, int), np.full(K - s, r)] for r in (1, 2) for s in range(1, 11)]
    f = np.repeat(np.r_[q.x0[:2], q.xf[:2]][None], len(rows), 0).astype(np.float32)
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 0.02}, finish=0.001, host=0.001,
                   host_library=0.001, beam=0.04)
    monkeypatch.setattr(pol, "propose", _no_beam)
    monkeypatch.setattr(pol, "routes", _no_routes)
    monkeypatch.setattr(pol, "library", Library(f, np.array(rows, np.int16)))
    # no time passes until the first call: the schedule follows the estimates alone
    plan = pol.plan(q, 0.05, refine=False, clock=_Frozen(0.05, lambda: bool(calls)))
    assert plan.stats["beam_skipped"] and plan.stats["batch"] == 64 and calls[0] == 64
    assert plan.stats["candidates_library"] == 40  # each strategy and its reverse
    monkeypatch.setattr(pol, "library", Library(f[:3], np.array(rows[:3], np.int16)))
    with pytest.raises(AssertionError, match="beam search ran"):
        pol.plan(q, 0.05, refine=False, clock=_Frozen(0.05))


def test_an_infeasible_library_never_gives_an_invalid_plan(policy, monkeypatch):
    """Every library strategy infeasible and no route of the query's own: the answer is a plan
    from the beam (checked) or no_solution; with the beam skipped, no_solution; with the
    query's own shortest routes, a checked plan from them."""
    pol = policy
    q = M.query(pol.problem, [0.5, 0.5, 0, 0], [2.5, 2.5, 0, 0])
    monkeypatch.setattr(pol, "library", _infeasible_library(pol, q))
    monkeypatch.setattr(pol, "routes", _no_routes)
    assert len(pol.nearest(q, 8)) == 6  # the jump both ways, each single box once
    # (the estimates fixed: measured on a loaded machine no batch might fit 0.1 s; and no
    # time passes until the first call: the real beam search before it may take longer)
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 1.0}, finish=0.001, beam=0.001,
                   host=0.001, host_library=0.001)
    plan = pol.plan(q, 0.1, refine=False, clock=_Frozen(0.1, lambda: bool(calls)))
    assert plan.stats["candidates_library"] >= 1
    if plan.status == "feasible":
        assert plan.stats["source"] in ("beam", "slack", "moves")
        assert jaxlns.check_plan(q, plan).valid
    else:
        assert plan.status == "no_solution" and plan.x is None
    monkeypatch.setattr(pol.solver, "seconds", {8: 0.002, 64: 1.0})
    monkeypatch.setitem(pol.seconds, "beam", 0.5)
    n = len(calls)
    _frozen_solve(monkeypatch, lambda: len(calls) > n)
    plan = jaxlns.solve(q, "policy", policy=pol, time_limit=0.05, certify=False)
    assert plan.stats["beam_skipped"] and plan.status == "no_solution" and plan.x is None
    monkeypatch.undo()
    monkeypatch.setattr(pol, "library", _infeasible_library(pol, q))
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 1.0}, finish=0.001, beam=0.5,
                   host=0.001, host_library=0.001)
    _frozen_solve(monkeypatch, lambda: bool(calls))
    plan = jaxlns.solve(q, "policy", policy=pol, time_limit=0.05, certify=False)
    assert plan.stats["candidates_routes"] >= 1 and plan.status == "feasible"
    assert plan.stats["source"] in ("routes", "slack", "moves")
    assert jaxlns.check_plan(q, plan).valid


def test_no_valid_library_strategy_calls_the_beam_after(policy, monkeypatch):
    """The beam skipped for a batch of 64 that 20 distinct library strategies fill, none of
    them valid for the query (a jump between boxes that do not overlap, or a start outside
    the first box): the beam search runs after the first call and its candidates go in a
    second; whatever is returned passes the check."""
    from jaxlns.rl.strategies import Library

    pol = policy
    K = pol.rcfg.K
    q = M.query(pol.problem, [0.5, 0.5, 0, 0], [2.5, 2.5, 0, 0])
    rows = [np.r_[np.full(s, a), np.full(K - s, b)] for a, b in ((0, 2), (1, 3))
            for s in range(1, 11)]
    f = np.repeat(np.r_[q.x0[:2], q.xf[:2]][None], len(rows), 0).astype(np.float32)
    beams, real_propose = [], pol.propose
    calls = _timed(pol, monkeypatch, {8: 0.002, 64: 0.5}, finish=0.001, host=0.001,
                   host_library=0.001, beam=0.9)

    def propose(*a, **kw):
        beams.append(len(calls))
        return real_propose(*a, **kw)

    monkeypatch.setattr(pol, "propose", propose)
    monkeypatch.setattr(pol, "routes", _no_routes)
    monkeypatch.setattr(pol, "library", Library(f, np.array(rows, np.int16)))
    # no time passes until the second call (the first call of 64 and the beam search, real,
    # may take more than the 0.1 s the estimates leave on a loaded machine)
    plan = pol.plan(q, 1.0, refine=False, clock=_Frozen(1.0, lambda: len(calls) >= 2))
    st = plan.stats
    assert st["beam_skipped"] and calls[0] == 64 and beams == [1], (st, calls, beams)
    assert st["rescue_batch"] == 8 and calls[1:] and calls[1] == 8
    if plan.status == "feasible":
        assert st["source"] in ("beam", "slack", "moves") and jaxlns.check_plan(q, plan).valid
    else:
        assert plan.x is None


def test_calls_around_the_best_reach_its_routes_best_switch_time(policy, monkeypatch):
    """A library of one strategy, its switch 4 waypoints from the route's best (every switch
    time solved by Clarabel): each call around the best holds new assignments of the same
    route, the slack moves first and never uphill; with the beam's candidates removed and
    time for several calls, the fast path reaches the route's best switch time."""
    from jaxlns.qp.reference import solve_fixed
    from jaxlns.rl import map_policy as MP

    pol = policy
    K = pol.rcfg.K
    q = M.query(pol.problem, [0.5, 0.5, 0, 0], [2.5, 2.5, 0, 0])
    rows = np.array([np.r_[np.zeros(s, int), np.ones(K - s, int)] for s in range(1, K)])
    exact = np.array([solve_fixed(q, a).objective if solve_fixed(q, a).status == "optimal"
                      else np.inf for a in rows])  # route 0 -> 1, switch at 1 .. K-1
    best_s = int(np.argmin(exact)) + 1
    start = best_s + 4 if best_s + 4 <= K - 1 and np.isfinite(exact[best_s + 3]) else \
        best_s - 4
    assert 1 <= start <= K - 1 and np.isfinite(exact[start - 1]), (exact, best_s)
    first = pol._solve(q, rows[start - 1][None], 8)
    tried = rows[start - 1][None]
    more, n_slack = pol._moves(q, first, tried, 64)
    assert len(more) and not any(np.array_equal(m, tried[0]) for m in more)
    assert len(MP.first_of_each(more)) == len(more)
    same = [set(np.unique(m)) <= {0, 1} and np.all(np.diff(m) >= 0) for m in more]
    assert all(same[:n_slack]) and sum(same) > n_slack  # the slack moves, the switch moves
    # the route changes: other region paths between the same ends, each region's waypoints
    # in one run, consecutive regions overlapping
    ov = overlap_matrix(q)
    for m in np.asarray(more)[~np.array(same)]:
        path = m[np.r_[True, np.diff(m) != 0]]
        assert path[0] == 0 and path[-1] == 1 and len(set(path)) == len(path), m
        assert all(ov[a, b] for a, b in zip(path[:-1], path[1:])), m
    if n_slack:
        obj = pol.solver.solve(q.x0, q.xf, np.concatenate(
            [more[:n_slack], np.repeat(more[:1], 8 - n_slack, 0)])[:8], record=False)[0]
        assert np.all(obj[:n_slack] <= first[0] * (1 + 1e-6))
    f = np.r_[q.x0[:2], q.xf[:2]][None].astype(np.float32)
    monkeypatch.setattr(pol, "library", MP.Library(f, rows[start - 1][None].astype(np.int16)))
    monkeypatch.setattr(MP, "candidates", lambda b, k, K: np.zeros((0, K), int))
    # the clock frozen: the calls around the best go on until their moves run out, however
    # slow the machine (what is tested is where they lead, not how many fit 0.5 s)
    plan = pol.plan(q, 0.5, refine=False, clock=_Frozen(0.5))
    st = plan.stats
    assert plan.status == "feasible" and jaxlns.check_plan(q, plan).valid
    assert st["move_calls"] >= 1 and st["source"] in ("slack", "moves"), st
    assert plan.objective <= exact.min() * (1 + 1e-6), (plan.objective, exact.min())


def test_batch_estimates_never_rank_a_smaller_batch_slower(policy):
    """MapSolver's per-size estimates: a small batch timed beside a compilation (or met by a
    load spike) is never estimated slower than a larger one, which answers it padded; the
    ladder re-timed is in order too."""
    s = policy.solver
    saved = dict(s.seconds), dict(s.measured)
    try:
        small, large = s.ladder[0], s.ladder[-1]
        s.seconds[small] = 10.0
        s.relax()
        assert s.seconds[small] <= s.seconds[large] < 10.0
        s.seconds[small] = s.measured[small] = 10.0
        s.solve(policy.problem.x0, policy.problem.xf,
                np.repeat(default_assignment(policy.problem)[None], small, 0))
        assert s.seconds[small] <= s.seconds[large]
        s.time_ladder(calls=1)
        for est in (s.seconds, s.measured):
            assert all(est[a] <= est[b] for a, b in zip(s.ladder, s.ladder[1:])), est
            assert est[small] < 10.0
    finally:
        s.seconds.clear(), s.measured.clear()
        s.seconds.update(saved[0]), s.measured.update(saved[1])


def test_fast_path_honours_a_20ms_limit_warm(policy):
    """In a warm process, answers at 20 ms take about that long: the median of eight within
    50 ms and all within 1 s (a loaded 2-core machine, where one query can meet a pause of
    the scheduler; the latency itself is measured by bench/), each a checked plan."""
    pol = policy
    qs = M.sample_queries(pol.problem, 8, seed=12)
    times = []
    for q in qs:
        plan = jaxlns.solve(q, "policy", policy=pol, time_limit=0.02, certify=False)
        assert plan.status in ("feasible", "no_solution")
        if plan.status == "feasible":
            assert jaxlns.check_plan(q, plan).valid
        times.append(plan.runtime_s)
    assert np.median(times) <= 0.05 and max(times) <= 1.0, times


def test_a_policy_not_compiled_answers_from_its_library_without_the_beam(trained,
                                                                         monkeypatch):
    """A freshly loaded policy (nothing compiled or timed, as in a new process) does not
    compile the beam search inside a query's limit: batched-lns answers, warm-started from the
    library's nearest strategies, with a checked plan at most the label's objective."""
    from jaxlns.qp import compile_cache
    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    labels, _, ckpt = trained
    pol = load_map_checkpoint(ckpt)  # a new object (load_policy's is cached, compiled)
    assert pol.seconds["beam"] is None and not pol.solver.seconds
    monkeypatch.setattr(pol, "propose", _no_beam)
    # as in the CLI, whose process exits after the query: nothing compiles in the background
    monkeypatch.setattr(compile_cache, "EXITS_AFTER_SOLVE", True)
    lab = labels[0]
    # (batched-lns, without certification, ends when its search has converged: the limit
    # only has to outlast a loaded machine)
    plan = jaxlns.solve(lab.query, "policy", policy=pol, time_limit=30.0, certify=False)
    assert plan.status == "feasible" and plan.stats.get("refined"), plan.stats
    assert "not compiled" in plan.stats["reason"]
    assert jaxlns.check_plan(lab.query, plan).valid
    assert plan.objective <= lab.objective * (1 + 1e-6)
    assert not pol.compiled and pol._compiling is None


def test_a_fresh_policy_answers_short_limits_while_it_compiles(trained, monkeypatch):
    """A freshly loaded policy compiles its fast path in the background from its first query;
    meanwhile a short query (below REFINE_AFTER_S: no batched-lns) is answered from the
    query's own shortest routes and the library by Clarabel (a checked plan no worse than the
    training label it retimes), and once compiled by the fast path's batched call."""
    import threading

    from jaxlns.rl import map_policy as MP
    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    labels, _, ckpt = trained
    pol = load_map_checkpoint(ckpt)
    # the background compilation held until the cold queries are answered: a fast machine
    # could finish it before the first, a loaded one gives its CPU to it; and no time passes
    # on the queries' clock, with Clarabel's running estimate started at its default, so that
    # each cold query reaches its own label's strategy however slow the machine (what is
    # tested is where the answer comes from and how good it is, not how many fit)
    gate, real_compile = threading.Event(), pol._compile_quietly

    def held():
        gate.wait()
        real_compile()

    monkeypatch.setattr(pol, "_compile_quietly", held)
    monkeypatch.setitem(pol.seconds, "clarabel", MP.CLARABEL_S)
    _frozen_solve(monkeypatch)
    limit = 0.2
    assert limit < MP.REFINE_AFTER_S  # the Clarabel path, not batched-lns
    try:
        for lab in labels[:4]:
            plan = jaxlns.solve(lab.query, "policy", policy=pol, time_limit=limit,
                                certify=False)
            assert not pol.compiled and pol._compiling is not None
            assert plan.status == "feasible", plan.stats
            assert plan.stats["evaluator"] == "clarabel"
            assert plan.stats["source"] in ("library", "routes")
            assert "compiling in the background" in plan.stats["reason"]
            assert jaxlns.check_plan(lab.query, plan).valid
            assert plan.objective <= lab.objective * (1 + 1e-6)
    finally:
        gate.set()  # (a thread left waiting would hold the process at its exit)
    pol.compile()  # waits for the background thread; compiles nothing again
    assert pol.compiled and pol.compile_error is None and pol.seconds["beam"] is not None
    # no time passes until the first batched call (a pause before it would leave no batch
    # time); the real clock from then on; the same limit, which the estimates measured on a
    # loaded machine still fit
    calls, real_solve = [], pol.solver.solve

    def counted(x0, xf, regions, record=True):
        calls.append(len(regions))
        return real_solve(x0, xf, regions, record)

    monkeypatch.setattr(pol.solver, "solve", counted)
    _frozen_solve(monkeypatch, lambda: bool(calls))
    lab = labels[0]
    plan = jaxlns.solve(lab.query, "policy", policy=pol, time_limit=limit, certify=False)
    assert plan.status == "feasible" and plan.stats.get("batch") in pol.solver.ladder, \
        str({k: v for k, v in plan.stats.items() if k != "history"})
    assert calls and calls[0] == plan.stats["batch"]
    assert jaxlns.check_plan(lab.query, plan).valid


def test_compile_ahead_then_no_compilation(policy):
    """jaxlns.compile registers every ladder shape and batched-lns's; a later fast query and a
    short batched-lns solve of a new query compile nothing."""
    from jaxlns.qp import compiled

    pol = policy
    p = pol.problem
    out = jaxlns.compile(p, policy=pol)
    for b in out["batches"]:
        assert compiled.is_compiled(p, b, compiled.SEARCH_OPTIONS)
    compiles = []

    def listen(name, dur, **kw):
        if "backend_compile" in name:
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        q = M.sample_queries(p, 1, seed=13)[0]
        jaxlns.solve(q, "policy", policy=pol, time_limit=0.05, certify=False)
        jaxlns.solve(q, "batched-lns", time_limit=0.3, certify=False)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == []


def test_query_on_another_map_is_refused_naming_the_field(policy, tmp_path, trained, capsys):
    pol = policy
    other = ring(shift=0.5)
    with pytest.raises(PolicyError, match="regions"):
        jaxlns.solve(other, "policy", policy=pol, time_limit=0.1)
    with pytest.raises(PolicyError, match="'T'"):
        jaxlns.solve(ring(T=T + 2), "policy", policy=pol, time_limit=0.1)
    f = tmp_path / "other.json"
    jaxlns.save_problem(other, f)
    code, _, se = _main(capsys, "solve", f, "--method", "policy", "--policy", trained[2],
                        "--quiet", "--out", tmp_path / "r.json")
    assert code == 2 and "regions" in se and len(se.strip().splitlines()) == 1, se


# -- command line -----------------------------------------------------------------------------
def _cli(*argv, timeout=600):
    r = subprocess.run([sys.executable, "-m", "jaxlns", *map(str, argv)], capture_output=True,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout, r.stderr


def _main(capsys, *argv):
    """``jaxlns.cli.main`` in this process (its compiled shapes reused)."""
    from jaxlns.cli import main

    capsys.readouterr()
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_train_map_bad_input(tmp_path, world):
    p, _ = world
    f = tmp_path / "ring.json"
    jaxlns.save_problem(p, f)
    for argv, what in [(["--map", f, "--family", "average"], "not allowed with"),
                       (["--map", f, "--T", 20], "--T"),
                       (["--map", f, "--steps", 3], "--steps"),
                       (["--map", tmp_path / "none.json"], "none.json")]:
        code, _, se = _cli("train", *argv, "--quiet", "--out", tmp_path / "x.ckpt")
        assert code == 2 and what in se and len(se.strip().splitlines()) == 1, se


def test_cli_train_map_then_solve(tmp_path, world, trained, capsys):
    """jaxlns train --map writes a map checkpoint and its curve; jaxlns solve plans a query of
    the map with it, and jaxlns check accepts the plan."""
    p, _ = world
    f, ck = tmp_path / "ring.json", tmp_path / "ring.ckpt"
    jaxlns.save_problem(p, f)
    code, so, se = _main(capsys, "train", "--map", f, *CLI_TRAIN, "--quiet", "--out", ck)
    assert code == 0, se
    assert "trained imitation on the map" in so and ck.with_suffix(".png").exists()
    from jaxlns.rl.map_checkpoint import load_map_checkpoint

    assert load_map_checkpoint(ck).fingerprint == M.map_fingerprint(p)
    q = tmp_path / "q.json"
    jaxlns.save_problem(M.query(p, [2.5, 0.5, 0, 0], [0.5, 2.5, 0, 0], name="q"), q)
    code, _, se = _main(capsys, "solve", q, "--method", "policy", "--policy", trained[2],
                        "--time-limit", 2, "--quiet", "--out", tmp_path / "r.json")
    assert code == 0, se
    assert _cli("check", q, tmp_path / "r.json")[0] == 0
    assert json.loads((tmp_path / "r.json").read_text())["method"] == "policy"

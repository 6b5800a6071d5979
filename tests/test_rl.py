"""Learned policies (jaxlns.rl): the MDP against independent enumeration and Clarabel, GAE
against a plain loop, TRPO's trust region, learning that actually improves the reward,
imitation that reproduces its expert, checkpoints and the policy method."""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

import jaxlns
from jaxlns.graph import goal_regions, region_graph, start_regions
from jaxlns.qp.reference import solve_fixed
from jaxlns.rl import family_mdp, imitation, learning, trpo
from jaxlns.rl import train as TR
from jaxlns.rl.networks import NetConfig, init_params, norm_init

T, W = 20, 5
SMALL = dict(T=T, windows=W, problems=3)


@pytest.fixture(scope="module")
def bank():
    """Three training problems of the average family (different region counts: padding)."""
    probs = [jaxlns.generate("average", seed=s, T=T) for s in (0, 1, 3)]
    ecfg, env = family_mdp.make_env(probs, W)
    return probs, ecfg, env


def _sub(env, i):
    return jax.tree_util.tree_map(lambda x: x[i], env)


_WALKS: dict = {}


def _masked_sequences(ecfg, params):
    """Every sequence the action filter allows, by walking the mask (jax side); kept per
    problem (its mask and start region), since the walk steps the environment eagerly."""
    key = (ecfg, *(np.asarray(a).tobytes() for a in (params.adj, params.start,
                                                      params.dist_goal, params.valid)))
    if key not in _WALKS:
        _WALKS[key] = _walk_mask(ecfg, params)
    return _WALKS[key]


def _walk_mask(ecfg, params):
    out = []

    def walk(state, prefix):
        if len(prefix) == ecfg.W:
            out.append(tuple(prefix))
            return
        mask = np.asarray(family_mdp.action_mask(ecfg, params, state))
        for a in np.flatnonzero(mask):
            walk(family_mdp.step(ecfg, state, int(a)), prefix + [int(a)])

    walk(family_mdp.reset(ecfg, params), [])
    return set(out)


def test_action_filter_is_exactly_the_graph_walks_to_the_goal(bank):
    """The mask allows exactly the walks (staying allowed) on the overlap graph from a start
    region that end in a goal region after W windows — enumerated independently by networkx."""
    probs, ecfg, env = bank
    for i, p in enumerate(probs):
        G = region_graph(p)
        adj = {v: set(G.neighbors(v)) | {v} for v in G.nodes}
        want = set()
        for s in start_regions(p):
            for rest in itertools.product(range(p.n_regions), repeat=W - 1):
                seq = (s, *rest)
                if all(b in adj[a] for a, b in zip(seq, seq[1:])) and seq[-1] in \
                        goal_regions(p):
                    want.add(seq)
        got = _masked_sequences(ecfg, _sub(env, i))
        assert got == want and want, (p.name, len(got), len(want))
        assert nx.has_path(G, start_regions(p)[0], goal_regions(p)[0])


def test_environment_costs_match_clarabel(bank):
    """Rewards come from the batched JAX solver on the padded problems; the objective of each
    window sequence equals Clarabel's on the same assignment, infeasible ones get -1000."""
    probs, ecfg, env = bank
    rng = np.random.default_rng(0)
    for i, p in enumerate(probs):
        seqs = sorted(_masked_sequences(ecfg, _sub(env, i)))
        pick = [seqs[k] for k in rng.choice(len(seqs), size=min(6, len(seqs)), replace=False)]
        w = jnp.asarray(np.array(pick, np.int32))
        ref = [solve_fixed(p, np.asarray(family_mdp.to_assignment(ecfg, w[k])))
               for k in range(len(w))]
        c_star = min([r.objective for r in ref if r.status == "optimal"], default=1.0)
        out = family_mdp.evaluate(ecfg, family_mdp.with_c_star(_sub(env, i), c_star), w)
        for k, r in enumerate(ref):
            if r.status == "optimal":
                assert out.feasible[k]
                assert abs(out.objective[k] - r.objective) <= 1e-4 * r.objective
                assert out.reward[k] == pytest.approx(
                    max(-1000.0, (c_star - r.objective) / c_star), abs=1e-6)
            else:
                assert not out.feasible[k] and out.reward[k] == -1000.0


def test_gae_matches_a_plain_loop():
    rng = np.random.default_rng(1)
    r, v = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    adv, ret = learning.gae(jnp.asarray(r), jnp.asarray(v), 0.9, 0.8)
    want = np.zeros_like(r)
    for b in range(3):
        a = 0.0
        for t in reversed(range(7)):
            vn = v[t + 1, b] if t + 1 < 7 else 0.0
            a = r[t, b] + 0.9 * vn - v[t, b] + 0.9 * 0.8 * a
            want[t, b] = a
    np.testing.assert_allclose(adv, want, rtol=1e-12)
    np.testing.assert_allclose(ret, want + v, rtol=1e-12)
    g = learning.returns_to_go(jnp.asarray(r), 1.0)
    np.testing.assert_allclose(g, np.cumsum(r[::-1], 0)[::-1], rtol=1e-12)


@functools.cache
def _compiled_rollout(cfg, ecfg, episodes, kw):
    """One jitted rollout per (config, options): the tests that share them compile once."""
    return jax.jit(lambda p, n, env, k, temperature=1.0: learning.rollout(
        cfg, ecfg, p, n, env, k, episodes, temperature=temperature, **dict(kw)))


def _rollout(bank, cfg, key=0, temperature=1.0, **kw):
    probs, ecfg, env = bank
    env = family_mdp.with_c_star(env, TR.quick_best(ecfg, env, probs)[0])
    obs0 = family_mdp.observe(ecfg, _sub(env, 0), family_mdp.reset(ecfg, _sub(env, 0)))
    params = init_params(cfg.net, jax.random.PRNGKey(key), obs0)
    norm = norm_init(obs0.regions.shape[-1], obs0.glob.shape[-1])
    ro = _compiled_rollout(cfg, ecfg, 8, tuple(sorted(kw.items())))(
        params, norm, env, jax.random.PRNGKey(key), temperature)
    return env, params, norm, ro


def test_rollout_sequences_obey_the_filter_and_logp_is_consistent(bank):
    cfg = learning.TrainConfig(net=NetConfig(hidden=16, layers=1))
    probs, ecfg, _ = bank
    env, params, norm, ro = _rollout(bank, cfg)
    for i, _p in enumerate(probs):
        allowed = _masked_sequences(ecfg, _sub(env, i))
        for w in np.asarray(ro.windows[i]):
            assert tuple(int(a) for a in w) in allowed
    lp, _, _ = learning.log_probs(cfg, params, norm, ro.obs, ro.actions)
    np.testing.assert_allclose(lp, ro.logp, rtol=1e-5, atol=1e-6)  # float32 networks
    assert np.all(np.asarray(ro.rewards[:-1]) == 0)
    assert np.all(np.asarray(ro.rewards[-1]) <= 0) and np.all(np.asarray(ro.rewards[-1]) >= -1000)


def test_one_problem_rollout_matches_the_batched_one(bank):
    """A single problem takes its own (unbatched) path through the rollout: greedy sequences,
    log-probabilities, values and observations equal those of the same problem in a batch;
    per-episode temperatures, 0 meaning greedy, sample only where positive."""
    cfg = learning.TrainConfig(net=NetConfig(hidden=16, layers=1))
    probs, ecfg, _ = bank
    env, params, norm, ro = _rollout(bank, cfg, greedy=True, evaluate=False)
    for i in range(len(probs)):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i : i + 1], env)
        r1 = _compiled_rollout(cfg, ecfg, 8, (("evaluate", False), ("greedy", True)))(
            params, norm, one, jax.random.PRNGKey(0))
        np.testing.assert_array_equal(r1.windows[0], ro.windows[i])
        sl = slice(8 * i, 8 * i + 8)
        np.testing.assert_allclose(r1.logp, ro.logp[:, sl], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(r1.values, ro.values[:, sl], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(r1.obs.mask, ro.obs.mask[:, sl])
        tau = jnp.array([0.0, 1e6] * 4)
        hot = _compiled_rollout(cfg, ecfg, 8, (("evaluate", False), ("values", False)))(
            params, norm, one, jax.random.PRNGKey(1), tau)
        np.testing.assert_array_equal(hot.windows[0, ::2],
                                      np.broadcast_to(ro.windows[i, 0], (4, ecfg.W)))
        assert np.all(np.asarray(hot.values) == 0)


def test_trpo_step_respects_the_trust_region(bank):
    base = learning.TrainConfig(net=NetConfig(hidden=16, layers=1))
    cfg = dataclasses.replace(base, algo="trpo", max_kl=0.005)
    env, params, norm, ro = _rollout(bank, base, key=3)
    rw = TR.learning_rewards(cfg, ro.rewards)
    opt = trpo.optimizer(cfg).init(params["value"])
    new, _, info = jax.jit(lambda p, o: trpo.update(cfg, p, o, norm, ro, None, rw))(params, opt)
    lp0, _, d0 = learning.log_probs(cfg, params, norm, ro.obs, ro.actions)
    lp1, _, d1 = learning.log_probs(cfg, new, norm, ro.obs, ro.actions)
    l0, l1 = jax.nn.log_softmax(d0.logits[0]), jax.nn.log_softmax(d1.logits[0])
    kl = float(jnp.mean(jnp.sum(jnp.where(ro.obs.mask, jnp.exp(l0) * (l0 - l1), 0.0), -1)))
    assert kl <= cfg.max_kl * (1 + 1e-6)
    assert kl == pytest.approx(float(info["kl"]), rel=1e-4, abs=1e-9)  # float32 networks
    adv = learning.normalise_adv(learning.gae(rw, ro.values, cfg.gamma, cfg.gae_lambda)[0])
    sur = lambda lp: float(jnp.mean(jnp.exp(lp - lp0) * adv))  # noqa: E731
    if kl > 0:  # a step was taken: it improved the surrogate
        assert sur(lp1) > sur(lp0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A short PPO run (fixed seed) and its checkpoint."""
    path = tmp_path_factory.mktemp("rl") / "ppo.ckpt"
    cfg = learning.TrainConfig(algo="ppo", episodes=16, lr=3e-3, iters_per_chunk=5,
                        net=NetConfig(hidden=32, layers=1))
    res = TR.train("average", cfg, steps=30, seeds=2, out=path, **SMALL)
    return res, path


def test_ppo_improves_the_reward_on_every_seed(trained):
    res, _ = trained
    assert res.meta["iterations"] == 30 and len(res.curves) == 2
    for c in res.curves:
        first = np.mean([r["reward"] for r in c[:3]])
        last = np.mean([r["reward"] for r in c[-3:]])
        ratio0 = np.mean([r["ratio_median"] for r in c[:3]])
        ratio1 = np.mean([r["ratio_median"] for r in c[-3:]])
        assert last > first and ratio1 < ratio0, (first, last, ratio0, ratio1)
    # the two seeds are different runs
    assert res.curves[0][0]["reward"] != res.curves[1][0]["reward"]


def test_checkpoint_round_trip_and_refusals(trained, tmp_path):
    res, path = trained
    ck, meta = TR.load_checkpoint(path, family="average")
    assert meta["format"] == TR.CHECKPOINT_FORMAT and meta["iterations"] == 30
    assert meta["windows"] == W and meta["T"] == T and len(meta["curves"]) == 2
    sd = meta["best_seed"]
    want = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[sd],
                                                            res.state.params))
    for a, b in zip(jax.tree_util.tree_leaves(ck["params"]), want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(TR.PolicyError, match="family"):
        TR.load_checkpoint(path, family="hard")
    with pytest.raises(TR.PolicyError, match="net"):
        TR.load_checkpoint(path, net=NetConfig(hidden=64))
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not msgpack at all")
    with pytest.raises(TR.PolicyError, match="format"):
        TR.load_checkpoint(bad)
    # the header says hidden=32 but the parameters are cut: refused, not mis-loaded
    from flax import serialization

    blob = serialization.msgpack_restore(path.read_bytes())
    blob["params"]["policy"]["params"].popitem()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(serialization.msgpack_serialize(blob))
    with pytest.raises(TR.PolicyError, match="params"):
        TR.load_checkpoint(cut)


def test_training_is_deterministic(trained):
    res, _ = trained
    cfg = learning.TrainConfig(algo="ppo", episodes=16, lr=3e-3, iters_per_chunk=5,
                        net=NetConfig(hidden=32, layers=1))
    again = TR.train("average", cfg, steps=5, seeds=2, **SMALL)
    for a, b in zip(again.curves[0], res.curves[0][:5]):
        assert a["reward"] == b["reward"] and a["loss"] == b["loss"]


def test_init_from_a_checkpoint_starts_where_it_ended(trained):
    """--init: a run started from the checkpoint begins at the trained policy's level, far
    better than a fresh start (same seed, same compiled chunk)."""
    res, path = trained
    cfg = learning.TrainConfig(algo="ppo", episodes=16, lr=3e-3, iters_per_chunk=5,
                        net=NetConfig(hidden=32, layers=1))
    warm = TR.train("average", cfg, steps=5, seeds=2, init_from=path, **SMALL)
    fresh = res.curves[0][0]["ratio_median"]
    start = warm.curves[0][0]["ratio_median"]
    end = res.curves[res.best_seed][-1]["ratio_median"]
    assert start < fresh and start <= 1.5 * end, (fresh, start, end)
    with pytest.raises(TR.PolicyError, match="net"):
        TR.train("average", learning.TrainConfig(algo="ppo", net=NetConfig(hidden=8, layers=1)),
                 steps=1, init_from=path, **SMALL)


def test_policy_method_gives_checked_plans_on_unseen_problems(trained):
    _, path = trained
    for seed in (5, 6):
        p = jaxlns.generate("average", seed=seed, T=T)
        plan = jaxlns.solve(p, "policy", time_limit=20, policy=str(path), samples=32,
                            certify=False)
        assert plan.status == "feasible" and jaxlns.check_plan(p, plan).valid
        assert plan.stats["samples"] == 32 and plan.stats["refined"]
        assert plan.objective <= plan.stats["policy_objective"] * (1 + 1e-9)
        # the samples are batched-lns's first stage; its times count from the policy's start
        first = plan.stats["stages"][0]
        assert first["stage"] == "warm" and first["incumbent"] == plan.stats["policy_objective"]
        assert first["start_s"] >= plan.stats["sample_s"]
        assert plan.stats["history"][0][0] >= first["start_s"]
        raw = jaxlns.solve(p, "policy", time_limit=20, policy=str(path), samples=32,
                           refine=False)
        assert raw.status == "feasible" and jaxlns.check_plan(p, raw).valid
        assert raw.objective == pytest.approx(raw.stats["policy_objective"], rel=1e-6)
    with pytest.raises(TR.PolicyError, match="family"):
        jaxlns.solve(jaxlns.generate("simple", seed=0, T=T), "policy", policy=str(path))
    with pytest.raises(ValueError, match="checkpoint"):
        jaxlns.solve(jaxlns.generate("average", seed=0, T=T), "policy")


def test_warm_starts_greedy_first_then_most_often_sampled():
    from jaxlns.rl.policy import _by_frequency

    r = np.array([[0, 0], [1, 1], [2, 2], [1, 1], [3, 3], [2, 2], [1, 1], [0, 0]])
    got = [tuple(a) for a in _by_frequency(r)]
    assert got == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert [tuple(a) for a in _by_frequency(r[1:])] == [(1, 1), (2, 2), (3, 3), (0, 0)]


def test_sampling_temperatures(trained, bank):
    """Near zero every sample is the greedy sequence; very hot, the samples spread over the
    sequences the filter allows; ``logp`` stays the untempered policy's; bad values refused."""
    from jaxlns.rl.policy import sample_plans

    _, path = trained
    p = jaxlns.generate("average", seed=5, T=T)
    cold = sample_plans(p, str(path), 24, temperatures=1e-6)
    assert cold.regions.shape == (25, p.n_assign)
    assert (cold.regions == cold.regions[0]).all()
    hot = sample_plans(p, str(path), 24, temperatures=1e6)
    assert len({r.tobytes() for r in hot.regions}) > 3
    mixed = sample_plans(p, str(path), 10, temperatures=(1.0, 2.0, 4.0))
    assert mixed.regions.shape == (11, p.n_assign) and np.isfinite(mixed.objective[0])
    for bad in (0.0, -1.0, (), (1.0, np.nan)):
        with pytest.raises(ValueError, match="temperatures"):
            sample_plans(p, str(path), 4, temperatures=bad)
    cfg = learning.TrainConfig(net=NetConfig(hidden=16, layers=1))
    _, params, norm, ro = _rollout(bank, cfg, key=1, evaluate=False, temperature=3.0)
    lp, _, _ = learning.log_probs(cfg, params, norm, ro.obs, ro.actions)
    np.testing.assert_allclose(lp, ro.logp, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algo", ["reinforce", "trpo"])
def test_other_learners_improve(algo):
    cfg = learning.TrainConfig(algo=algo, episodes=16, lr=3e-3, iters_per_chunk=5, max_kl=0.02,
                        net=NetConfig(hidden=32, layers=1))
    res = TR.train("average", cfg, steps=20, **SMALL)
    c = res.curves[0]
    first = np.mean([r["ratio_median"] for r in c[:3]])
    last = np.mean([r["ratio_median"] for r in c[-3:]])
    assert last < first, (algo, first, last)


def test_imitation_reproduces_its_expert(bank):
    """Expert windows obey the filter; after imitation the greedy policy picks the expert's
    window regions on (nearly) every training window."""
    cfg = learning.TrainConfig(algo="imitation", episodes=4, lr=1e-2, epochs=20, iters_per_chunk=5,
                        net=NetConfig(hidden=32, layers=1))
    res = TR.train("average", cfg, steps=10, expert_time=1.0, **SMALL)
    probs = TR.training_problems("average", SMALL["problems"], T)
    ecfg, env = family_mdp.make_env(probs, W)
    params = jax.tree_util.tree_map(lambda x: x[0], res.state.params)
    norm = jax.tree_util.tree_map(lambda x: x[0], res.state.norm)
    greedy = learning.rollout(cfg, ecfg, params, norm, env, jax.random.PRNGKey(0), 1, greedy=True,
                       evaluate=False).windows[:, 0]
    experts = []
    for i, p in enumerate(probs):
        plan = jaxlns.solve(p, "batched-lns", time_limit=1.0, certify=False)
        e = imitation.expert_windows(ecfg, _sub(env, i), plan.regions)
        assert tuple(int(a) for a in e) in _masked_sequences(ecfg, _sub(env, i))
        experts.append(e)
    agree = np.mean(np.asarray(greedy) == np.array(experts))
    assert agree >= 0.8, agree


# -- command line ---------------------------------------------------------------------------
def _cli(*argv, timeout=600):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "jaxlns", *map(str, argv)], capture_output=True,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout, r.stderr


def _main(capsys, *argv):
    """``jaxlns.cli.main`` in this process (its compiled shapes reused): (exit code, stdout,
    stderr)."""
    from jaxlns.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_train_then_solve_with_the_policy(tmp_path, trained, capsys):
    _, ckpt = trained
    out, png = tmp_path / "imit.ckpt", tmp_path / "curve.png"
    code, so, se = _main(capsys, "train", "--family", "average", "--algo", "imitation",
                         "--steps", "2", "--T", T, "--windows", W, "--problems", 2,
                         "--episodes", 4, "--hidden", 16, "--layers", 1, "--expert-time", 1,
                         "--quiet", "--curve", png, "--out", out)
    assert code == 0, se
    assert "trained imitation" in so and png.read_bytes()[:4] == b"\x89PNG"
    _, meta = TR.load_checkpoint(out, family="average")
    assert meta["algo"] == "imitation" and meta["iterations"] == 2
    prob, plan = tmp_path / "P.json", tmp_path / "R.json"
    assert _main(capsys, "generate", "--family", "average", "--seed", 7, "--T", T,
                 "--out", prob)[0] == 0
    code, so, se = _main(capsys, "solve", prob, "--method", "policy", "--policy", ckpt,
                         "--time-limit", 5, "--quiet", "--out", plan)
    assert code == 0, se
    assert _main(capsys, "check", prob, plan)[0] == 0
    # unusable checkpoints are bad input: one line, exit 2
    hard = tmp_path / "H.json"
    assert _main(capsys, "generate", "--family", "hard", "--seed", 0, "--T", T,
                 "--out", hard)[0] == 0
    for problem, pol, what in [(hard, ckpt, "family"), (prob, prob, "format"),
                               (prob, tmp_path / "none.ckpt", "no such checkpoint")]:
        code, so, se = _main(capsys, "solve", problem, "--method", "policy", "--policy", pol,
                             "--quiet", "--out", tmp_path / "X.json")
        assert code == 2 and what in se and len(se.strip().splitlines()) == 1, se
    code, _, se = _main(capsys, "solve", prob, "--method", "policy", "--quiet", "--out", plan)
    assert code == 2 and "--policy" in se
    # and through the installed entry point, in a process of its own
    code, _, se = _cli("train", "--family", "nope", "--out", out)
    assert code == 2 and "--family" in se and len(se.strip().splitlines()) == 1


def test_interrupted_train_keeps_its_last_checkpoint(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run.ckpt"
    # Ctrl-C live in the child even when this runs in a background job (which ignores SIGINT)
    boot = ("import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "runpy.run_module('jaxlns', run_name='__main__', alter_sys=True)")
    proc = subprocess.Popen([sys.executable, "-c", boot, "train", "--family", "simple",
                             "--T", str(T), "--windows", str(W), "--problems", "2",
                             "--episodes", "4", "--hidden", "16", "--layers", "1",
                             "--time-limit", "300", "--checkpoint-every", "0.1", "--quiet",
                             "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not out.exists() and time.time() - t0 < 240 and proc.poll() is None:
        time.sleep(0.2)
    assert out.exists(), proc.communicate()
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    so, se = proc.communicate(timeout=120)
    assert proc.returncode == 130, se
    assert "checkpoint is kept" in se and "Traceback" not in se
    # and the learning curve so far beside it
    assert "learning curve so far" in se
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    _, meta = TR.load_checkpoint(out, family="simple")
    assert meta["iterations"] >= 2
    assert not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]

"""Training: ``make_train(cfg, ecfg) -> (init, chunk)`` (purejaxrl style: ``chunk`` runs
``iters_per_chunk`` iterations of rollout + learner update as one ``lax.scan``, vmapped over
seeds and jitted once), the host loop around it (:func:`train`: progress bar, time or step
limit, checkpoints, Ctrl-C) and checkpoint files (:func:`save_checkpoint`,
:func:`load_checkpoint`).

Training problems are seeds ``TRAIN_SEED0 + i`` of the family, so seeds below ``TRAIN_SEED0``
(those users and benchmarks generate) are unseen. ``C*`` of each training problem starts as the
best of a quick sample of graph paths × switch times solved by the batched QP and becomes the
best cost any rollout has found (so the reward stays in [-1000, 0]).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxlns.batch import run_many
from jaxlns.graph import path_to_assignment, simple_paths
from jaxlns.io import atomic_write_bytes
from jaxlns.problem import ProblemError
from jaxlns.rl import family_mdp, imitation, learning, ppo, reinforce, trpo
from jaxlns.rl.networks import NetConfig, Norm, init_params, norm_init, norm_update

TRAIN_SEED0 = 100_000
CHECKPOINT_FORMAT = "jaxlns.policy/1"
_LEARNERS = {"reinforce": reinforce, "ppo": ppo, "trpo": trpo, "imitation": imitation}


class PolicyError(ProblemError):
    """A checkpoint that cannot be used (or does not fit the problem): ``file: field: what``;
    bad input like a malformed problem file (the CLI exits 2)."""


class TrainState(NamedTuple):
    params: dict
    opt: Any
    norm: Norm
    c_star: jnp.ndarray  # (P,) best known cost of each training problem
    key: jax.Array
    it: jnp.ndarray

#: the observation's feature counts a checkpoint records: per region, global
_FEATURES = [family_mdp.N_REGION_FEATURES + family_mdp.N_DYNAMIC_FEATURES,
             family_mdp.N_GLOBAL_FEATURES]


def learning_rewards(cfg: learning.TrainConfig, rewards: jnp.ndarray) -> jnp.ndarray:
    """What the learner sees. The environment's reward is the report's, in [-1000, 0]; the
    learner gets its symmetric log, ``-log(1 - R)``: the same order, but an infeasible
    sequence (-6.9) does not drown the 1e-2-sized differences between feasible ones."""
    return -jnp.log1p(-rewards)


def make_train(cfg: learning.TrainConfig, ecfg: family_mdp.EnvConfig):
    """``init(key, env) -> TrainState`` and ``chunk(state, env, expert) -> (state, metrics)``
    (pure; jit and vmap over seeds at the call site). ``expert``: (P, W) window regions (used
    by imitation only)."""
    learner = _LEARNERS[cfg.algo]
    opt = learner.optimizer(cfg)

    def first_obs(env):
        p0 = jax.tree_util.tree_map(lambda x: x[0], env)
        return family_mdp.observe(ecfg, p0, family_mdp.reset(ecfg, p0))

    def init(key, env):
        k0, k1 = jax.random.split(key)
        obs = first_obs(env)
        params = init_params(cfg.net, k0, obs)
        opt_params = params["value"] if cfg.algo == "trpo" else params
        norm = norm_init(obs.regions.shape[-1], obs.glob.shape[-1])
        return TrainState(params, opt.init(opt_params), norm, env.c_star, k1,
                          jnp.array(0, jnp.int32))

    def iteration(ts: TrainState, env: family_mdp.EnvParams, expert):
        key, k1, k2 = jax.random.split(ts.key, 3)
        env_c = env._replace(c_star=ts.c_star)
        ro = learning.rollout(cfg, ecfg, ts.params, ts.norm, env_c, k1, cfg.episodes)
        rw = learning_rewards(cfg, ro.rewards)
        if cfg.algo == "imitation":
            params, o, info = imitation.update(cfg, ts.params, ts.opt, ts.norm, ro, k2, rw,
                                               env_c, ecfg, expert)
        else:
            params, o, info = learner.update(cfg, ts.params, ts.opt, ts.norm, ro, k2, rw)
        norm = norm_update(ts.norm, ro.obs)
        obj = jnp.where(ro.outcome.feasible, ro.outcome.objective, jnp.inf)  # (P, E)
        c_star = jnp.minimum(ts.c_star, obj.min(1))
        ratio = obj / ts.c_star[:, None]
        metrics = dict(info, reward=ro.outcome.reward.mean(),
                       valid=ro.outcome.feasible.mean(),
                       ratio_median=jnp.nanmedian(jnp.where(jnp.isfinite(ratio), ratio,
                                                            jnp.nan)),
                       ratio_best=jnp.mean(jnp.min(ratio, 1)))
        return TrainState(params, o, norm, c_star, key, ts.it + 1), metrics

    def chunk(ts, env, expert):
        return jax.lax.scan(lambda s, _: iteration(s, env, expert), ts, None,
                            length=cfg.iters_per_chunk)

    return init, chunk


# ---------------------------------------------------------------------------------------------
# host side
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _compiled_chunk(cfg: learning.TrainConfig, ecfg: family_mdp.EnvConfig):
    """The jitted chunk, vmapped over seeds; one per (config, environment shape) and process,
    so a second ``train`` of the same shape does not compile again."""
    return jax.jit(jax.vmap(make_train(cfg, ecfg)[1], in_axes=(0, None, None)))


@functools.lru_cache(maxsize=8)
def _compiled_eval(ecfg: family_mdp.EnvConfig):
    return jax.jit(jax.vmap(lambda d, a: family_mdp.evaluate_assignments(ecfg, d, a)))


def quick_best(ecfg: family_mdp.EnvConfig, env: family_mdp.EnvParams, problems, n_paths: int = 8,
               per_path: int = 8, seed: int = 0):
    """(P,) best cost and (P, n_assign) assignment of a sample of graph paths × jittered
    switch times per problem, solved in one batched call (one compilation for all problems)."""

    rng = np.random.default_rng(seed)
    K = n_paths * per_path
    rows = []
    for p in problems:
        cands = []
        paths = [q for q in simple_paths(p, max_paths=n_paths) if len(q) <= p.n_assign]
        for q in paths:
            cands.append(path_to_assignment(p, q))
            for _ in range(per_path - 1):
                if len(q) == 1:
                    break
                sw = np.sort(rng.choice(np.arange(1, p.n_assign), len(q) - 1, replace=False))
                cands.append(path_to_assignment(p, q, sw))
        cands = (cands * K)[:K] if cands else [np.zeros(p.n_assign, int)] * K
        rows.append(np.array(cands))
    s = jnp.asarray(np.stack(rows))  # (P, K, n_assign)
    out = _compiled_eval(ecfg)(env, s)
    obj = np.where(np.asarray(out.feasible), np.asarray(out.objective), np.inf)
    j = np.argmin(obj, 1)
    return obj[np.arange(len(problems)), j], np.asarray(s)[np.arange(len(problems)), j]


@dataclasses.dataclass
class TrainResult:
    state: TrainState  # stacked over seeds
    best_seed: int
    curves: list[list[dict]]  # per seed, per iteration
    meta: dict
    interrupted: bool = False


def training_problems(family: str, n: int, T: int, safety: str = "segment"):
    from jaxlns.envs import generate

    return [generate(family, seed=TRAIN_SEED0 + i, T=T, safety=safety) for i in range(n)]


def train(
    family: str,
    cfg: learning.TrainConfig,
    *,
    T: int = 50,
    safety: str = "segment",
    windows: int = 10,
    problems: int = 16,
    steps: int | None = None,
    time_limit: float | None = None,
    seed: int = 0,
    seeds: int = 1,
    out: str | Path | None = None,
    init_from: str | Path | None = None,
    expert_time: float = 2.0,
    progress: bool = False,
    checkpoint_every_s: float = 30.0,
    snapshots: dict | None = None,
    log: Callable[[str], None] | None = None,
    workers: int = 1,
    ray: str | bool | None = None,
) -> TrainResult:
    """Train ``seeds`` policies at once on ``problems`` training problems of ``family`` for
    ``steps`` iterations or ``time_limit`` seconds (whichever comes first; one of them is
    required; at least one chunk of iterations runs). Writes a checkpoint to ``out`` every
    ``checkpoint_every_s`` seconds and at the end; on Ctrl-C the last complete checkpoint
    stays and ``interrupted`` is set (then the KeyboardInterrupt is raised again).
    ``snapshots``: {iteration: path}, a checkpoint written as soon as that many iterations are
    done (PPO(500) and PPO(1000) of one run). ``safety``: the training problems' safety mode
    (SPEC §1; a policy serves problems of its own mode). Iterations run
    ``cfg.iters_per_chunk`` at a time, or one at a time when ``steps`` is not a multiple of
    it, so ``steps`` is exact. The KeyboardInterrupt re-raised carries the
    :class:`TrainResult` so far as its ``result`` attribute (None before the first chunk).
    ``workers`` / ``ray``: where imitation's batched-lns experts are solved
    (:func:`jaxlns.batch.run_many`; 1, the default: one after another, here)."""
    if steps is None and time_limit is None:
        raise ValueError("give steps or time_limit")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    t0 = time.perf_counter()
    say = log or (lambda s: None)
    if steps is not None and steps % cfg.iters_per_chunk:
        cfg = dataclasses.replace(cfg, iters_per_chunk=1)
    probs = training_problems(family, problems, T, safety)
    ecfg, env = family_mdp.make_env(probs, windows)
    c_star, best_a = quick_best(ecfg, env, probs, seed=seed)
    expert = np.zeros((len(probs), windows), np.int32)
    if cfg.algo == "imitation":
        say(f"imitation: batched-lns experts, {expert_time:g} s per training problem")
        plans = run_many(probs, "batched-lns", time_limit=expert_time, seed=seed,
                         options={"certify": False}, workers=workers, ray=ray)
        for i, plan in enumerate(plans):
            a = best_a[i]
            if plan.objective is not None and plan.objective < c_star[i]:
                c_star[i], a = plan.objective, np.asarray(plan.regions)
            pi = jax.tree_util.tree_map(lambda x, i=i: x[i], env)
            expert[i] = imitation.expert_windows(ecfg, pi, a)
    if not np.all(np.isfinite(c_star)):
        bad = [TRAIN_SEED0 + i for i in np.flatnonzero(~np.isfinite(c_star))]
        raise RuntimeError(f"no feasible sample found for training seeds {bad}")
    env = family_mdp.with_c_star(env, c_star)
    init, _ = make_train(cfg, ecfg)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    state = jax.vmap(init, in_axes=(0, None))(keys, env)
    if init_from is not None:
        params0, meta0 = load_checkpoint(init_from, family=family, net=cfg.net)
        state = state._replace(params=jax.tree_util.tree_map(
            lambda a, b: jnp.broadcast_to(b, a.shape), state.params, params0["params"]),
            norm=jax.tree_util.tree_map(lambda a, b: jnp.broadcast_to(b, a.shape), state.norm,
                                        Norm(**params0["norm"])))
        opt_src = state.params if cfg.algo != "trpo" else state.params["value"]
        state = state._replace(opt=jax.vmap(_LEARNERS[cfg.algo].optimizer(cfg).init)(opt_src))
    step_fn = _compiled_chunk(cfg, ecfg)
    expert_j = jnp.asarray(expert)
    meta = {"format": CHECKPOINT_FORMAT, "family": family, "T": T, "safety": ecfg.safety,
            "windows": windows, "n_regions": ecfg.N,
            "net": dataclasses.asdict(cfg.net), "algo": cfg.algo,
            "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "net"},
            "train_seeds": [TRAIN_SEED0, TRAIN_SEED0 + problems - 1], "seed": seed,
            "seeds": seeds, "features": _FEATURES}
    curves: list[list[dict]] = [[] for _ in range(seeds)]
    bar = None
    if progress:
        from tqdm import tqdm

        total = steps if steps is not None else None
        bar = tqdm(total=total, desc=f"train {cfg.algo}", unit="it", leave=False,
                   dynamic_ncols=True)
    result = None
    last_ckpt = time.perf_counter()
    say(f"setup {time.perf_counter() - t0:.1f} s; compiling")
    it = 0
    try:
        while True:
            if steps is not None and it >= steps:
                break
            if it and time_limit is not None and time.perf_counter() - t0 >= time_limit:
                break
            before = time.perf_counter() - t0
            new_state, m = step_fn(state, env, expert_j)
            m = jax.device_get(m)
            state = new_state
            now = time.perf_counter() - t0
            n = cfg.iters_per_chunk
            for k in range(n):
                for sd in range(seeds):
                    row = {name: float(v[sd, k]) for name, v in m.items()}
                    # one compiled call runs the chunk: its iterations share its time evenly
                    row.update(iteration=it + k + 1, time_s=before + (now - before) * (k + 1) / n)
                    curves[sd].append(row)
            it += cfg.iters_per_chunk
            result = TrainResult(state, _best_seed(curves), curves, dict(meta, iterations=it,
                                 train_time_s=now))
            if bar is not None:
                last = curves[result.best_seed][-1]
                bar.update(cfg.iters_per_chunk)
                bar.set_postfix(reward=f"{last['reward']:.3g}", valid=f"{last['valid']:.2f}",
                                ratio=f"{last['ratio_median']:.3f}", t=f"{now:.0f}s")
            for k in sorted(snapshots or {}):
                if it - cfg.iters_per_chunk < k <= it:
                    save_checkpoint(snapshots[k], result)
            if out is not None and time.perf_counter() - last_ckpt >= checkpoint_every_s:
                save_checkpoint(out, result)
                last_ckpt = time.perf_counter()
    except KeyboardInterrupt as e:
        if result is not None:
            result.interrupted = True
            if out is not None:
                save_checkpoint(out, result)
        e.result = result
        raise
    finally:
        if bar is not None:
            bar.close()
    if out is not None:
        save_checkpoint(out, result)
    return result


def _best_seed(curves) -> int:
    """The seed with the highest mean reward over its last (up to) 5 iterations."""
    scores = [np.mean([r["reward"] for r in c[-5:]]) if c else -np.inf for c in curves]
    return int(np.argmax(scores))


# ---------------------------------------------------------------------------------------------
# checkpoints: one msgpack file (flax.serialization) with a JSON header
# ---------------------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, result: TrainResult) -> None:
    """The best seed's parameters and observation statistics, the metadata and every seed's
    learning curve, written atomically."""

    sd = result.best_seed
    pick = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x[sd]), t)  # noqa: E731
    meta = dict(result.meta, best_seed=sd, curves=result.curves,
                interrupted=result.interrupted)
    blob = {"meta": json.dumps(meta, allow_nan=True),
            "params": serialization.to_state_dict(pick(result.state.params)),
            "norm": pick(result.state.norm)._asdict()}
    atomic_write_bytes(path, serialization.msgpack_serialize(blob))


def read_checkpoint(path: str | Path, fmt: str) -> tuple[dict, dict]:
    """``(blob, meta)`` of a policy checkpoint of format ``fmt`` (its msgpack blob and the
    header's JSON); :class:`PolicyError` for a file that cannot be read or is not one."""

    src = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise PolicyError(src, "file", e.strerror or str(e)) from None
    try:
        blob = serialization.msgpack_restore(raw)
        meta = json.loads(blob["meta"])
    except Exception:
        raise PolicyError(src, "format", "not a jaxlns policy checkpoint "
                          f"(expected {fmt})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise PolicyError(src, "format", f"expected {fmt}, got {got!r}")
    return blob, meta


def fit_params(src: str, want, got, net: NetConfig):
    """The stored parameters ``got`` as the pytree ``want`` (shapes of the recorded network
    ``net``, from ``jax.eval_shape``); :class:`PolicyError` where any shape differs."""

    shapes = lambda t: jax.tree_util.tree_map(lambda x: tuple(np.shape(x)), t)  # noqa: E731
    try:
        same = shapes(serialization.to_state_dict(want)) == shapes(got)
    except Exception:
        same = False
    if not same:
        raise PolicyError(src, "params", f"parameters do not fit the recorded network {net}")
    return jax.tree_util.tree_map(jnp.asarray, serialization.from_state_dict(want, got))


def load_checkpoint(path: str | Path, family: str | None = None,
                    net: NetConfig | None = None) -> tuple[dict, dict]:
    """``({"params", "norm"}, meta)``; raises :class:`PolicyError` (``file: field: what``) for
    a file that is not a jaxlns policy, was trained on another family, or whose parameters do
    not fit the network its header records."""
    src = str(path)
    blob, meta = read_checkpoint(path, CHECKPOINT_FORMAT)
    if family is not None and meta.get("family") != family:
        raise PolicyError(src, "family", f"trained on family {meta.get('family')!r}, "
                          f"not {family!r}")
    try:
        rec = NetConfig(**meta["net"])
    except Exception:
        raise PolicyError(src, "net", "network shape missing or malformed") from None
    if net is not None and rec != net:
        raise PolicyError(src, "net", f"network {rec} does not match the requested {net}")
    if list(meta.get("features", [])) != _FEATURES:
        raise PolicyError(src, "features", "feature layout of another jaxlns version")
    for field in ("windows", "n_regions"):
        v = meta.get(field)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise PolicyError(src, field, f"missing or not a positive integer ({v!r})")
    # the parameters must have exactly the shapes of the recorded network
    n_feat, n_glob = meta["features"]
    N = meta["n_regions"]
    # shapes only, no computation (an eager init took ~3.5 s in a fresh process)
    sds = jax.ShapeDtypeStruct
    obs = family_mdp.Obs(regions=sds((N, n_feat), jnp.float32), glob=sds((n_glob,), jnp.float32),
                adj=sds((N, N), bool), valid=sds((N,), bool), mask=sds((N,), bool))
    want = jax.eval_shape(functools.partial(init_params, rec), sds((2,), jnp.uint32), obs)
    params = fit_params(src, want, blob.get("params"), rec)
    try:
        norm = {k: jnp.asarray(v) for k, v in blob["norm"].items()}
        Norm(**norm)
    except Exception:
        raise PolicyError(src, "norm", "observation statistics missing or malformed") from None
    return {"params": params, "norm": norm,
            "config": rec}, meta

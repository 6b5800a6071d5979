"""Training a policy on one map (``jaxlns train --map P.json``): labels, imitation, then
REINFORCE, PPO or TRPO on the route MDP (:mod:`jaxlns.rl.route_mdp`).

1. **Queries and labels.** Rest-to-rest queries of the map (:func:`jaxlns.rl.map.
   sample_queries`, seeded), each labelled by batched-lns (certification off, its shape
   compiled first) until ``label_share`` of the time limit is spent or ``queries`` are done
   (:func:`label_map`: :func:`label_queries` through :func:`jaxlns.batch.run_many`,
   ``workers`` processes; each at ``label_time`` seconds at most, by default a multiple of
   the first labels' time to their final objective).
2. **Imitation** of the labels (teacher forcing, :mod:`jaxlns.rl.imitation`): minibatches of
   queries, a chunk of steps per compiled call.
3. With ``algo`` reinforce, ppo or trpo: that learner on the route MDP from the imitation
   policy (``imitation_share`` of the training time, 0: from scratch), the reward of each
   sampled sequence its QP's cost against the label's (the window MDP's reward).

The time limit counts everything (labels, compilation, training). The checkpoint
(:func:`jaxlns.rl.map_checkpoint.save_map_checkpoint`) records the map and its fingerprint, and
the labels' strategies as the policy's strategy library
(:class:`jaxlns.rl.strategies.Library`: each label's start and goal positions and its
assignment; the first :data:`jaxlns.rl.strategies.LIBRARY_MAX`), which the fast path
searches beside the policy's own proposals.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.batch import run_many
from jaxlns.lns.batched import warm_up
from jaxlns.problem import Problem
from jaxlns.rl import imitation, learning, ppo, reinforce, route_mdp, trpo
from jaxlns.rl.map import MapGeometry, MapSolver, map_dict, map_fingerprint, sample_queries
from jaxlns.rl.map_checkpoint import save_map_checkpoint
from jaxlns.rl.networks import init_params, norm_init, norm_update
from jaxlns.rl.strategies import Library
from jaxlns.rl.train import learning_rewards

_LEARNERS = {"reinforce": reinforce, "ppo": ppo, "trpo": trpo, "imitation": imitation}
#: training queries are drawn from this seed on (benchmarks draw test queries below it)
QUERY_SEED0 = 100_000


@dataclasses.dataclass(frozen=True)
class Label:
    """batched-lns's plan of one training query: objective, assignment (K,), trajectory
    (T, nx) and the time its incumbent first reached that objective."""

    query: Problem
    objective: float
    regions: np.ndarray
    x: np.ndarray
    time_to_final: float


def label_queries(queries: list[Problem], time_limit: float = 3.0, seed: int = 0,
                  workers: int = 1, ray=None) -> list[Label | None]:
    """batched-lns (certification off) on each query, in this process one after another
    (``workers=1``), on a pool of ``workers`` processes or on Ray (:func:`jaxlns.batch.
    run_many`); None where it found no plan."""

    plans = run_many(queries, "batched-lns", time_limit=time_limit, seed=seed,
                     options={"certify": False}, workers=workers, ray=ray)
    out: list[Label | None] = []
    for q, pl in zip(queries, plans):
        if pl.objective is None or pl.x is None:
            out.append(None)
            continue
        hist = pl.stats.get("history") or [(pl.runtime_s, pl.objective)]
        t = next((t for t, v in hist if v <= pl.objective * (1 + 1e-9)), pl.runtime_s)
        out.append(Label(q, float(pl.objective), np.asarray(pl.regions, int),
                         np.asarray(pl.x, float), float(t)))
    return out


#: without a given label time, the map's first chunk of training queries is labelled at this
#: limit and the rest at :data:`LABEL_FACTOR` times the median time those labels took to
#: reach their final objective, at least :data:`LABEL_TIME_MIN` (:func:`label_map`)
LABEL_PROBE_S = 2.0
LABEL_FACTOR = 4.0
LABEL_TIME_MIN = 0.25


def adaptive_label_time(labels: list[Label], cap: float = LABEL_PROBE_S) -> float:
    """The label time for the rest of a map's queries after ``labels``: :data:`LABEL_FACTOR`
    times their median time to the final objective, within ``LABEL_TIME_MIN..cap``."""
    t = [lab.time_to_final for lab in labels]
    if not t:
        return cap
    return float(np.clip(LABEL_FACTOR * np.median(t), min(LABEL_TIME_MIN, cap), cap))


def label_map(problem: Problem, seconds: float, *, queries: int = 4000,
              label_time: float | None = None, seed: int = 0, workers: int = 1, ray=None,
              say: Callable[[str], None] | None = None) -> tuple[list[Label], float]:
    """Label ``problem``'s map for ``seconds`` (its first chunk of queries always): at most
    ``queries`` training queries (seeds ``QUERY_SEED0 + seed``) by :func:`label_queries`, in
    chunks of ``max(8, 4 workers)``. ``label_time``: batched-lns's limit per query; None
    (default): the first chunk at :data:`LABEL_PROBE_S`, the rest at
    :func:`adaptive_label_time` of the labels so far (batched-lns reaches its final
    objective long before its search has converged: on hard-T50 in a median 0.14 s of 0.8 s,
    and at 0.5 s each of 48 queries was labelled within 1% of its 2 s label; docs/policies.md).
    Returns the labels and the seconds spent."""

    t0 = time.perf_counter()
    say = say or (lambda s: None)
    if workers <= 1 and not ray:  # labels here: warm, the search's shape compiled first
        warm_up(problem)
    pool = sample_queries(problem, queries, seed=QUERY_SEED0 + seed)
    labels: list[Label] = []
    i, step = 0, max(8, 4 * workers)
    limit = LABEL_PROBE_S if label_time is None else label_time
    # the first chunk always (a limit shorter than the set-up is overrun, as a compiled
    # chunk of training is)
    while i < len(pool) and (i == 0 or time.perf_counter() - t0 < seconds):
        got = label_queries(pool[i : i + step], limit, seed, workers, ray)
        labels += [g for g in got if g is not None]
        if i == 0 and label_time is None:
            limit = adaptive_label_time(labels)
        i += step
        say(f"labelled {len(labels)} queries in {time.perf_counter() - t0:.0f} s "
            f"(at most {limit:.2g} s each)")
    return labels, time.perf_counter() - t0


class Data(NamedTuple):
    """The labelled queries on the device: params (Q, ...) and experts (Q, L, ...)."""

    query: route_mdp.RouteParams
    expert: imitation.RouteExpert


def route_data(geo: MapGeometry, rcfg: route_mdp.RouteConfig, labels: list[Label],
               window: bool = True) -> tuple[Data, list[Label]]:
    """The labels the route MDP expresses (all but a waypoint-mode jump between regions that
    do not overlap, or a route longer than ``L - 1``) as device arrays, and those labels."""
    rows, acts, los, his, kept = [], [], [], [], []
    for lab in labels:
        e = route_mdp.expert_actions(rcfg, geo, lab.regions, lab.x, window=window)
        if e is None:
            continue
        rows.append(route_mdp.params_of(geo, lab.query.x0, lab.query.xf, lab.objective))
        acts.append(e[0])
        los.append(e[1])
        his.append(e[2])
        kept.append(lab)
    if not rows:
        raise RuntimeError("no label fits the route MDP")
    ex = imitation.RouteExpert(jnp.asarray(np.stack(acts)), jnp.asarray(np.stack(los)),
                               jnp.asarray(np.stack(his)))
    return Data(route_mdp.stack(rows), ex), kept


def decisions(geo: MapGeometry, labels: list[Label]) -> int:
    """L: the labels' longest route and the graph's longest shortest route, each with a spare
    region, then STOP."""
    longest = route_mdp.route_length(np.stack([lab.regions for lab in labels])) if labels else 1
    finite = geo.hops[geo.hops < 10_000]
    diameter = int(finite.max()) + 1 if finite.size else 1
    return max(longest, diameter) + 2


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


@functools.lru_cache(maxsize=8)
def _imitation_chunk(cfg: learning.TrainConfig, rcfg: route_mdp.RouteConfig):
    """``chunk(params, opt, norm, shared, data, idx (S, P))``: S imitation steps."""

    def chunk(params, opt_state, norm, sh, data: Data, idx):
        def one(carry, ix):
            p, o = carry
            env = route_mdp.RouteEnv(sh, _take(data.query, ix))
            p, o, info = imitation.update(cfg, p, o, norm, None, None, None, env, rcfg,
                                          _take(data.expert, ix))
            return (p, o), info["loss"]

        (params, opt_state), loss = jax.lax.scan(one, (params, opt_state), idx)
        return params, opt_state, loss

    return jax.jit(chunk)


@functools.lru_cache(maxsize=8)
def _teacher_norm(cfg: learning.TrainConfig, rcfg: route_mdp.RouteConfig):
    """The observation statistics of the labels' own sequences."""

    def f(norm, sh, data: Data):
        env = route_mdp.RouteEnv(sh, data.query)
        return norm_update(norm, imitation.teacher_obs(rcfg, env, data.expert))

    return jax.jit(f)


@functools.lru_cache(maxsize=8)
def _rl_chunk(cfg: learning.TrainConfig, rcfg: route_mdp.RouteConfig):
    """``chunk(params, opt, norm, key, shared, data, idx (S, P))``: S iterations of rollout
    (``cfg.episodes`` per query), QPs and the learner's update; metrics per iteration."""
    learner = _LEARNERS[cfg.algo]

    def chunk(params, opt_state, norm, key, sh, data: Data, idx):
        def one(carry, ix):
            p, o, nm, k = carry
            k, k1, k2 = jax.random.split(k, 3)
            env = route_mdp.RouteEnv(sh, _take(data.query, ix))
            ro = learning.rollout(cfg, rcfg, p, nm, env, k1, cfg.episodes)
            rw = learning_rewards(cfg, ro.rewards)
            p, o, info = learner.update(cfg, p, o, nm, ro, k2, rw)
            nm = norm_update(nm, ro.obs)
            ratio = ro.outcome.objective / env.query.c_star[:, None]
            m = dict(info, reward=ro.outcome.reward.mean(), valid=ro.outcome.feasible.mean(),
                     ratio_median=jnp.nanmedian(jnp.where(jnp.isfinite(ratio), ratio,
                                                          jnp.nan)),
                     ratio_best=jnp.mean(jnp.min(ratio, 1)))
            return (p, o, nm, k), m

        (params, opt_state, norm, key), m = jax.lax.scan(one, (params, opt_state, norm, key),
                                                         idx)
        return params, opt_state, norm, key, m

    return jax.jit(chunk)


@functools.lru_cache(maxsize=8)
def _sample_metrics(cfg: learning.TrainConfig, rcfg: route_mdp.RouteConfig):
    """Reward, valid rate and median ratio to the labels of the policy's samples (for the
    learning curve of imitation)."""

    def f(params, norm, key, sh, query: route_mdp.RouteParams):
        ro = learning.rollout(cfg, rcfg, params, norm, route_mdp.RouteEnv(sh, query), key,
                            cfg.episodes, values=False)
        ratio = ro.outcome.objective / query.c_star[:, None]
        return dict(reward=ro.outcome.reward.mean(), valid=ro.outcome.feasible.mean(),
                    ratio_median=jnp.nanmedian(jnp.where(jnp.isfinite(ratio), ratio, jnp.nan)),
                    ratio_best=jnp.mean(jnp.min(ratio, 1)))

    return jax.jit(f)


@dataclasses.dataclass
class MapTrainResult:
    params: dict
    norm: object
    meta: dict
    curves: list[dict]
    labels: list[Label]
    interrupted: bool = False
    library: object = None  # jaxlns.rl.strategies.Library of the kept labels


def train_map(
    problem: Problem,
    cfg: learning.TrainConfig,
    *,
    time_limit: float = 600.0,
    queries: int = 4000,
    label_time: float | None = None,
    label_share: float = 0.6,
    imitation_share: float = 0.5,
    batch: int = 64,
    seed: int = 0,
    out: str | Path | None = None,
    labels: list[Label] | None = None,
    init: dict | None = None,
    workers: int = 1,
    ray=None,
    checkpoint_every_s: float = 60.0,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
) -> MapTrainResult:
    """Train a route policy on ``problem``'s map in ``time_limit`` seconds, everything
    included (see the module's docstring). ``queries``: at most this many training queries
    are labelled (seeds ``QUERY_SEED0 + seed``), for at most ``label_share`` of the limit;
    ``labels``: labelled queries to use instead (their time is not counted). ``batch``:
    queries per training step (``cfg.episodes`` episodes each for the RL learners).
    ``init``: ``{"params", "norm"}`` to start from (a previous result's). The checkpoint is
    written to ``out`` every ``checkpoint_every_s`` seconds and at the end; on Ctrl-C the
    last one stays and the KeyboardInterrupt is raised again, carrying the result so far as
    its ``result`` attribute. ``label_time``, ``workers`` / ``ray``: each label's limit and
    where the labels are solved (:func:`label_map`)."""
    t0 = time.perf_counter()
    say = log or (lambda s: None)
    if cfg.algo not in _LEARNERS:
        raise ValueError(f"algo must be one of {', '.join(_LEARNERS)}, got {cfg.algo!r}")
    geo = MapGeometry.of(problem)
    solver = MapSolver(problem)
    label_s = 0.0
    if labels is None:
        labels, label_s = label_map(problem, label_share * time_limit, queries=queries,
                                    label_time=label_time, seed=seed, workers=workers, ray=ray,
                                    say=say)
    L = decisions(geo, labels)
    rcfg = route_mdp.make_config(geo, L, solver.st)
    sh = route_mdp.shared_of(geo, solver)
    data, kept = route_data(geo, rcfg, labels)
    Q = len(kept)

    library = Library.of(kept, geo.d, geo.K)
    rng = np.random.default_rng(seed)
    val = rng.permutation(Q)[: max(1, min(Q // 10, batch))]
    train_ix = np.setdiff1d(np.arange(Q), val) if Q > len(val) else np.arange(Q)
    q0 = _take(data.query, 0)
    obs0 = route_mdp.observe(rcfg, sh, q0, route_mdp.reset(rcfg, q0))
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    params = init_params(cfg.net, k0, obs0, K=rcfg.K)
    norm = norm_init(obs0.regions.shape[-1], obs0.glob.shape[-1])
    if init is not None:
        params, norm = init["params"], init["norm"]
    else:
        norm = _teacher_norm(cfg, rcfg)(norm, sh, data)
    P = min(batch, len(train_ix))
    meta = {"kind": "map", "map": map_dict(problem), "fingerprint": map_fingerprint(problem),
            "anchor": {"x0": problem.x0.tolist(), "xf": problem.xf.tolist()},
            "T": problem.T, "safety": problem.safety, "L": L, "n_regions": problem.n_regions,
            "K": rcfg.K, "net": dataclasses.asdict(cfg.net), "algo": cfg.algo,
            "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "net"},
            "features": [int(obs0.regions.shape[-1]), int(obs0.glob.shape[-1])],
            "labels": Q, "library": library.n, "label_time_s": round(label_s, 1),
            "seed": seed}
    curves: list[dict] = []
    result = MapTrainResult(params, norm, dict(meta, iterations=0, train_time_s=0.0), curves,
                            kept, library=library)
    left = lambda: time_limit - (time.perf_counter() - t0)  # noqa: E731
    end_imitation = time.perf_counter() + (left() if cfg.algo == "imitation"
                                           else imitation_share * left())
    if init is not None and cfg.algo != "imitation":
        end_imitation = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc=f"train {cfg.algo} on the map", unit="it", leave=False,
                   dynamic_ncols=True)
    last_ckpt = time.perf_counter()
    it = 0

    def record(stage, info, n):
        nonlocal it
        now = time.perf_counter() - t0
        for k in range(n):
            row = {name: float(np.asarray(v)[k]) if np.ndim(v) else float(v)
                   for name, v in info.items()}
            row.update(iteration=it + k + 1, time_s=now, stage=stage)
            curves.append(row)
        it += n
        result.params, result.norm = params, norm
        result.meta = dict(meta, iterations=it, train_time_s=now, curves=curves)
        if bar is not None:
            bar.update(n)
            bar.set_postfix(stage=stage, ratio=f"{curves[-1].get('ratio_median', 0):.3f}",
                            t=f"{now:.0f}s")

    def checkpoint(force=False):
        nonlocal last_ckpt
        if out is not None and (force or time.perf_counter() - last_ckpt >= checkpoint_every_s):
            save_map_checkpoint(out, result.params, result.norm, result.meta, library)
            last_ckpt = time.perf_counter()

    steps = 20
    try:
        # imitation first: alone, or before an RL learner that starts neither from a
        # checkpoint nor from scratch (imitation_share=0)
        if cfg.algo == "imitation" or (init is None and imitation_share > 0):
            step_fn = _imitation_chunk(cfg, rcfg)
            icfg = dataclasses.replace(cfg, algo="imitation")
            opt = imitation.optimizer(icfg).init(params)
            metrics = _sample_metrics(dataclasses.replace(cfg, episodes=4), rcfg)
            vq = _take(data.query, jnp.asarray(val))
            say(f"imitation of {Q} labels (L={L}); compiling")
            first = True
            while first or time.perf_counter() < end_imitation:
                first = False
                idx = np.stack([rng.choice(train_ix, P, replace=P > len(train_ix))
                                for _ in range(steps)])
                params, opt, loss = step_fn(params, opt, norm, sh, data, jnp.asarray(idx))
                key, k = jax.random.split(key)
                m = jax.device_get(metrics(params, norm, k, sh, vq))
                loss = np.asarray(loss)
                record("imitation", dict(m, loss=loss[-1]), 1)
                it += steps - 1
                checkpoint()
        if cfg.algo != "imitation":
            learner = _LEARNERS[cfg.algo]
            opt_src = params["value"] if cfg.algo == "trpo" else params
            opt = learner.optimizer(cfg).init(opt_src)
            step_fn = _rl_chunk(cfg, rcfg)
            say(f"{cfg.algo} on the route MDP; compiling")
            n_rl = 2
            first = True
            while first or left() > 0:
                first = False
                idx = np.stack([rng.choice(train_ix, P, replace=P > len(train_ix))
                                for _ in range(n_rl)])
                params, opt, norm, key, m = step_fn(params, opt, norm, key, sh, data,
                                                    jnp.asarray(idx))
                record(cfg.algo, jax.device_get(m), n_rl)
                checkpoint()
    except KeyboardInterrupt as e:
        result.interrupted = True
        checkpoint(force=True)
        e.result = result
        raise
    finally:
        if bar is not None:
            bar.close()
    result.params, result.norm = params, norm
    result.meta = dict(meta, iterations=it, train_time_s=time.perf_counter() - t0,
                       curves=curves)
    checkpoint(force=True)
    return result

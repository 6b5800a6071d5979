"""What every learner shares: the training configuration, the rollout of the policy in the
environment (one ``lax.scan`` over the windows, every problem and episode at once), GAE, and the
log-probabilities the policy-gradient losses need. Pure functions on named pytrees."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxlns.rl import env as E
from jaxlns.rl.networks import NetConfig, Norm, PolicyNet, ValueNet, normalize

ALGOS = ("reinforce", "ppo", "trpo", "imitation")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters (hashable; static under jit)."""

    algo: str = "ppo"
    net: NetConfig = NetConfig()
    episodes: int = 32  # per problem and iteration
    lr: float = 3e-4
    gamma: float = 1.0
    gae_lambda: float = 0.95
    # PPO (Algorithm 3)
    epochs: int = 4
    minibatches: int = 4
    clip: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    # TRPO (Algorithm 4)
    max_kl: float = 0.01
    cg_iters: int = 10
    cg_damping: float = 0.1
    ls_steps: int = 10
    ls_backtrack: float = 0.5
    value_epochs: int = 5
    value_lr: float = 1e-3
    iters_per_chunk: int = 2  # iterations per compiled call (progress, checkpoints between)

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        if self.episodes < 1 or self.minibatches < 1 or self.epochs < 1:
            raise ValueError("episodes, epochs and minibatches must be >= 1")


class Rollout(NamedTuple):
    """One iteration's experience, time-major: (W, B, ...) with B = problems × episodes."""

    obs: E.Obs
    actions: jnp.ndarray  # (W, B) int32
    logp: jnp.ndarray  # (W, B) log-probability under the acting policy
    values: jnp.ndarray  # (W, B)
    rewards: jnp.ndarray  # (W, B): zero but at the last window
    windows: jnp.ndarray  # (P, E, W) the sequences built
    outcome: E.Outcome  # (P, E)


def _apply_pe(fn, params, obs):
    """Apply a per-observation network over the leading (P, E) axes."""
    return jax.vmap(jax.vmap(lambda o: fn(params, o)))(obs)


def policy_logits(cfg: TrainConfig, params: dict, norm: Norm, obs: E.Obs) -> jnp.ndarray:
    """Masked logits for one observation (vmap for more)."""
    return PolicyNet(cfg.net).apply(params["policy"], normalize(norm, obs))


def value(cfg: TrainConfig, params: dict, norm: Norm, obs: E.Obs) -> jnp.ndarray:
    # float64 like the rewards (the networks compute in float32)
    return ValueNet(cfg.net).apply(params["value"], normalize(norm, obs)).astype(jnp.float64)


def _per_episode(env: E.EnvParams, f, xs):
    """``f(problem, x)`` over the leading (P, E) axes of the pytree ``xs``, ``env`` batched over
    P only. One problem is passed unbatched: XLA then keeps the network's products with the
    shared adjacency as plain matrix products, three times faster on CPU than batched over P."""
    tm = jax.tree_util.tree_map
    if env.feats.shape[0] == 1:
        one = tm(lambda a: a[0], env)
        out = jax.vmap(lambda x: f(one, x))(tm(lambda a: a[0], xs))
        return tm(lambda a: a[None], out)
    return jax.vmap(lambda p, x: jax.vmap(lambda xi: f(p, xi))(x))(env, xs)


def rollout(cfg: TrainConfig, ecfg: E.EnvConfig, params: dict, norm: Norm, env: E.EnvParams,
            key: jax.Array, episodes: int, greedy: bool = False,
            evaluate: bool = True, temperature=1.0, values: bool = True) -> Rollout:
    """Run the policy for ``episodes`` episodes on every problem of ``env`` (leading axis P);
    ``evaluate=False`` leaves out the QPs (``outcome`` and ``rewards`` are then None).
    ``temperature`` (a scalar or one per episode, shape ``(episodes,)``) > 1 samples from
    ``softmax(logits / temperature)`` (more diverse sequences; ``logp`` stays the policy's own),
    0 takes the argmax; training rollouts use 1. ``values=False`` skips the value network
    (``values`` are then zeros): sampling plans needs only the policy."""
    P = env.feats.shape[0]

    def act(p, s):
        obs = E.observe(ecfg, p, s)
        logits = policy_logits(cfg, params, norm, obs)
        v = value(cfg, params, norm, obs) if values else jnp.zeros((), jnp.float64)
        return obs, logits, v

    state0 = _per_episode(env, lambda p, i: E.reset(ecfg, p),
                          jnp.broadcast_to(jnp.arange(episodes), (P, episodes)))

    tau = jnp.broadcast_to(jnp.asarray(temperature, jnp.float32), (episodes,))
    hot_div = jnp.where(tau > 0, tau, 1.0)[:, None]  # 0: argmax (the divisor is unused)

    def body(carry, k):
        states = carry
        obs, logits, vals = _per_episode(env, act, states)
        a = jnp.argmax(logits, -1)
        if not greedy:
            a = jnp.where(tau > 0, jax.random.categorical(k, logits / hot_div), a)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), a[..., None], -1)[..., 0]
        states = jax.vmap(jax.vmap(lambda s, ai: E.step(ecfg, s, ai)))(states, a)
        return states, (obs, a.astype(jnp.int32), logp, vals)

    states, (obs, a, logp, vals) = jax.lax.scan(body, state0, jax.random.split(key, ecfg.W))
    W, B = ecfg.W, P * episodes
    flat = lambda x: x.reshape((W, B) + x.shape[3:])  # noqa: E731
    outcome = rewards = None
    if evaluate:
        outcome = jax.vmap(lambda p, w: E.evaluate(ecfg, p, w))(env, states.windows)
        rewards = jnp.zeros((W, B), outcome.reward.dtype).at[-1].set(outcome.reward.reshape(-1))
    return Rollout(obs=jax.tree_util.tree_map(flat, obs), actions=flat(a), logp=flat(logp),
                   values=flat(vals), rewards=rewards, windows=states.windows, outcome=outcome)


def gae(rewards: jnp.ndarray, values: jnp.ndarray, gamma: float, lam: float):
    """Generalised advantage estimates and returns (reverse scan); the episode ends after the
    last window (value 0 beyond it). ``rewards``, ``values``: (W, B)."""

    def back(carry, inp):
        adv_next, v_next = carry
        r, v = inp
        delta = r + gamma * v_next - v
        adv = delta + gamma * lam * adv_next
        return (adv, v), adv

    z = jnp.zeros_like(values[0])
    _, adv = jax.lax.scan(back, (z, z), (rewards, values), reverse=True)
    return adv, adv + values


def returns_to_go(rewards: jnp.ndarray, gamma: float) -> jnp.ndarray:
    def back(g, r):
        g = r + gamma * g
        return g, g

    _, out = jax.lax.scan(back, jnp.zeros_like(rewards[0]), rewards, reverse=True)
    return out


def log_probs(cfg: TrainConfig, params: dict, norm: Norm, obs: E.Obs, actions):
    """(log π(a|s), entropy, logits) over flat leading axes (W, B)."""
    logits = jax.vmap(jax.vmap(lambda o: policy_logits(cfg, params, norm, o)))(obs)
    lsm = jax.nn.log_softmax(logits)
    lp = jnp.take_along_axis(lsm, actions[..., None], -1)[..., 0]
    p = jnp.exp(lsm)
    ent = -jnp.sum(jnp.where(obs.mask, p * lsm, 0.0), -1)
    return lp, ent, logits


def values_of(cfg: TrainConfig, params: dict, norm: Norm, obs: E.Obs):
    return jax.vmap(jax.vmap(lambda o: value(cfg, params, norm, o)))(obs)


def clipped_adam(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam at ``cfg.lr`` after clipping the global gradient norm to ``cfg.max_grad_norm``
    (REINFORCE, PPO and imitation)."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def normalise_adv(adv: jnp.ndarray) -> jnp.ndarray:
    return (adv - adv.mean()) / (adv.std() + 1e-8)

"""What every learner shares: the training configuration, the rollout of the policy in an
environment (one ``lax.scan`` over the decisions, every problem and episode at once), GAE, and
the policy's distribution (:mod:`jaxlns.rl.distributions`) and value at the visited states,
and the optimiser. Pure functions on named pytrees.

Two MDPs share this plumbing, picked by the environment's config: the window MDP of the report
(:class:`jaxlns.rl.family_mdp.EnvConfig`, one region per window) and a map's route MDP
(:class:`jaxlns.rl.route_mdp.RouteConfig`, a region and a switch time per region change). Each
policy is a :class:`~jaxlns.rl.distributions.Factored` categorical distribution (one
component for the window MDP, two for the route MDP), so REINFORCE, PPO, TRPO and imitation
serve both unchanged."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxlns.rl import family_mdp, route_mdp
from jaxlns.rl.distributions import Factored, factored_entropy, factored_log_prob
from jaxlns.rl.networks import NetConfig, Norm, PolicyNet, RoutePolicyNet, ValueNet, normalize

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
    """One iteration's experience, time-major: (W, B, ...) with W decisions per episode and
    B = problems × episodes."""

    obs: family_mdp.Obs  # or route.RouteObs
    actions: jnp.ndarray  # (W, B) int32 (window MDP), (W, B, 2) (route MDP: region, switch)
    logp: jnp.ndarray  # (W, B) log-probability under the acting policy
    values: jnp.ndarray  # (W, B)
    rewards: jnp.ndarray  # (W, B): zero but at the last decision
    windows: jnp.ndarray  # (P, E, W) window regions, or (P, E, n_assign) route assignments
    outcome: family_mdp.Outcome  # (P, E)


def _apply_pe(fn, params, obs):
    """Apply a per-observation network over the leading (P, E) axes."""
    return jax.vmap(jax.vmap(lambda o: fn(params, o)))(obs)


def policy_logits(cfg: TrainConfig, params: dict, norm: Norm, obs: family_mdp.Obs) -> jnp.ndarray:
    """Masked logits for one observation (vmap for more)."""
    return PolicyNet(cfg.net).apply(params["policy"], normalize(norm, obs))


def value(cfg: TrainConfig, params: dict, norm: Norm, obs: family_mdp.Obs) -> jnp.ndarray:
    # float64 like the rewards (the networks compute in float32)
    return ValueNet(cfg.net).apply(params["value"], normalize(norm, obs)).astype(jnp.float64)


def _per_episode(env: family_mdp.EnvParams, f, xs):
    """``f(problem, x)`` over the leading (P, E) axes of the pytree ``xs``, ``env`` batched over
    P only. One problem is passed unbatched: XLA then keeps the network's products with the
    shared adjacency as plain matrix products, three times faster on CPU than batched over P."""
    tm = jax.tree_util.tree_map
    if env.feats.shape[0] == 1:
        one = tm(lambda a: a[0], env)
        out = jax.vmap(lambda x: f(one, x))(tm(lambda a: a[0], xs))
        return tm(lambda a: a[None], out)
    return jax.vmap(lambda p, x: jax.vmap(lambda xi: f(p, xi))(x))(env, xs)


def _window_step(cfg: TrainConfig, ecfg: family_mdp.EnvConfig, params, norm, env, states, key, tau,
                 greedy: bool, values: bool):
    """One decision of every (problem, episode) of the window MDP: (obs, action, logp, value)."""

    def act(p, s):
        obs = family_mdp.observe(ecfg, p, s)
        logits = policy_logits(cfg, params, norm, obs)
        v = value(cfg, params, norm, obs) if values else jnp.zeros((), jnp.float64)
        return obs, logits, v

    hot_div = jnp.where(tau > 0, tau, 1.0)[:, None]  # 0: argmax (the divisor is unused)
    obs, logits, vals = _per_episode(env, act, states)
    a = jnp.argmax(logits, -1)
    if not greedy:
        a = jnp.where(tau > 0, jax.random.categorical(key, logits / hot_div), a)
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), a[..., None], -1)[..., 0]
    return obs, a.astype(jnp.int32), logp, vals


class _WindowMDP:
    """The window MDP's side of :func:`rollout` (jaxlns.rl.route_mdp.RouteMDP is the route's)."""

    @staticmethod
    def n_steps(ecfg: family_mdp.EnvConfig) -> int:
        return ecfg.W

    @staticmethod
    def reset(ecfg: family_mdp.EnvConfig, env: family_mdp.EnvParams, episodes: int):
        P = env.feats.shape[0]
        return _per_episode(env, lambda p, i: family_mdp.reset(ecfg, p),
                            jnp.broadcast_to(jnp.arange(episodes), (P, episodes)))

    step_all = staticmethod(_window_step)

    @staticmethod
    def advance(ecfg: family_mdp.EnvConfig, env: family_mdp.EnvParams, states, a):
        return jax.vmap(jax.vmap(lambda s, ai: family_mdp.step(ecfg, s, ai)))(states, a)

    @staticmethod
    def finish(ecfg: family_mdp.EnvConfig, env: family_mdp.EnvParams, states, evaluate: bool):
        """``(sequences (P, E, ...), outcome or None)``."""
        out = jax.vmap(lambda p, w: family_mdp.evaluate(ecfg, p, w))(env, states.windows) \
            if evaluate else None
        return states.windows, out


def _route_policy(cfg: TrainConfig, params: dict, obs_n, region):
    """Region/STOP logits, and the switch-time logits of ``region``, for one normalised
    route observation."""
    net = RoutePolicyNet(cfg.net, obs_n.entries.shape[0])
    logits, ctx = net.apply(params["policy"], obs_n, method=RoutePolicyNet.encode)
    if region is None:
        return logits, ctx, net
    rr = jnp.minimum(region, logits.shape[0] - 2)
    sw = net.apply(params["policy"], ctx[rr], obs_n.heur[rr], obs_n.sw_lo, obs_n.sw_hi[rr],
                   method=RoutePolicyNet.switch)
    return logits, sw


def _route_step(cfg: TrainConfig, rcfg: route_mdp.RouteConfig, params, norm,
                env: route_mdp.RouteEnv, states, key, tau, greedy: bool, values: bool):
    """One decision of every (query, episode) of the route MDP: sample the region (or STOP),
    then its switch time given it."""
    sh = env.shared

    def one(q, s, k, t):
        obs = route_mdp.observe(rcfg, sh, q, s)
        nobs = normalize(norm, obs)
        logits, ctx, net = _route_policy(cfg, params, nobs, None)
        k1, k2 = jax.random.split(k)
        hot = (t > 0) & (not greedy)
        div = jnp.where(t > 0, t, 1.0)
        r = jnp.where(hot, jax.random.categorical(k1, logits / div), jnp.argmax(logits))
        rr = jnp.minimum(r, rcfg.N - 1)
        swl = net.apply(params["policy"], ctx[rr], nobs.heur[rr], nobs.sw_lo, nobs.sw_hi[rr],
                        method=RoutePolicyNet.switch)
        sw = jnp.where(hot, jax.random.categorical(k2, swl / div), jnp.argmax(swl))
        on = obs.switching & (r < rcfg.N)
        lp = jax.nn.log_softmax(logits)[r] + jnp.where(on, jax.nn.log_softmax(swl)[sw], 0.0)
        v = value(cfg, params, norm, obs) if values else jnp.zeros((), jnp.float64)
        return obs, jnp.stack([r, sw]).astype(jnp.int32), lp, v

    P, E_ = states.t.shape
    keys = jax.random.split(key, P * E_).reshape(P, E_, -1)
    return jax.vmap(lambda q, s, k: jax.vmap(lambda si, ki, ti: one(q, si, ki, ti))(s, k, tau))(
        env.query, states, keys)


class _RouteMDP:
    """The route MDP's side of :func:`rollout`."""

    @staticmethod
    def n_steps(rcfg: route_mdp.RouteConfig) -> int:
        return rcfg.L

    @staticmethod
    def reset(rcfg: route_mdp.RouteConfig, env: route_mdp.RouteEnv, episodes: int):
        return jax.vmap(lambda q: jax.vmap(lambda _: route_mdp.reset(rcfg, q))(
            jnp.arange(episodes)))(env.query)

    step_all = staticmethod(_route_step)

    @staticmethod
    def advance(rcfg: route_mdp.RouteConfig, env: route_mdp.RouteEnv, states, a):
        return jax.vmap(jax.vmap(lambda s, ai: route_mdp.step(rcfg, env.shared, s, ai)))(states, a)

    @staticmethod
    def finish(rcfg: route_mdp.RouteConfig, env: route_mdp.RouteEnv, states, evaluate: bool):
        asg = jax.vmap(jax.vmap(lambda s: route_mdp.to_assignment(rcfg, s)))(states)
        out = jax.vmap(lambda q, a: route_mdp.evaluate(rcfg, env.shared, q, a))(env.query, asg) \
            if evaluate else None
        return asg, out


def _mdp(ecfg):
    """The MDP side of :func:`rollout` for an environment config."""
    return _RouteMDP if isinstance(ecfg, route_mdp.RouteConfig) else _WindowMDP


def rollout(cfg: TrainConfig, ecfg, params: dict, norm: Norm, env,
            key: jax.Array, episodes: int, greedy: bool = False,
            evaluate: bool = True, temperature=1.0, values: bool = True) -> Rollout:
    """Run the policy for ``episodes`` episodes on every problem of ``env`` (the window MDP's
    :class:`~jaxlns.rl.family_mdp.EnvParams`, leading axis P, or a map's
    :class:`~jaxlns.rl.route_mdp.RouteEnv`, P queries); ``evaluate=False`` leaves out the QPs
    (``outcome`` and ``rewards`` are then None). ``temperature`` (a scalar or one per episode,
    shape ``(episodes,)``) > 1 samples from ``softmax(logits / temperature)`` (more diverse
    sequences; ``logp`` stays the policy's own), 0 takes the argmax; training rollouts use 1.
    ``values=False`` skips the value network (``values`` are then zeros): sampling plans needs
    only the policy."""
    mdp = _mdp(ecfg)
    tau = jnp.broadcast_to(jnp.asarray(temperature, jnp.float32), (episodes,))
    state0 = mdp.reset(ecfg, env, episodes)

    def body(states, k):
        obs, a, logp, vals = mdp.step_all(cfg, ecfg, params, norm, env, states, k, tau,
                                          greedy, values)
        return mdp.advance(ecfg, env, states, a), (obs, a, logp, vals)

    W = mdp.n_steps(ecfg)
    states, (obs, a, logp, vals) = jax.lax.scan(body, state0, jax.random.split(key, W))
    B = logp.shape[1] * logp.shape[2]
    flat = lambda x: x.reshape((W, B) + x.shape[3:])  # noqa: E731
    seqs, outcome = mdp.finish(ecfg, env, states, evaluate)
    rewards = None
    if evaluate:
        rewards = jnp.zeros((W, B), outcome.reward.dtype).at[-1].set(outcome.reward.reshape(-1))
    return Rollout(obs=jax.tree_util.tree_map(flat, obs), actions=flat(a), logp=flat(logp),
                   values=flat(vals), rewards=rewards, windows=seqs, outcome=outcome)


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


def _route_dist(cfg: TrainConfig, params: dict, norm: Norm, obs: route_mdp.RouteObs, action):
    logits, sw = _route_policy(cfg, params, normalize(norm, obs), action[0])
    on = obs.switching & (action[0] < logits.shape[0] - 1)
    return Factored((logits, sw), (action[0], action[1]), (jnp.ones((), bool), on))


def dist(cfg: TrainConfig, params: dict, norm: Norm, obs, actions) -> Factored:
    """The policy's :class:`Factored` distribution at ``obs`` (flat leading axes (W, B)),
    evaluated at ``actions``."""
    if isinstance(obs, route_mdp.RouteObs):
        return jax.vmap(jax.vmap(lambda o, a: _route_dist(cfg, params, norm, o, a)))(obs,
                                                                                    actions)
    logits = jax.vmap(jax.vmap(lambda o: policy_logits(cfg, params, norm, o)))(obs)
    return Factored((logits,), (actions,), (jnp.ones(actions.shape, bool),))


def log_probs(cfg: TrainConfig, params: dict, norm: Norm, obs, actions):
    """(log π(a|s), entropy, :class:`Factored` distribution) over flat leading axes (W, B)."""
    d = dist(cfg, params, norm, obs, actions)
    return factored_log_prob(d), factored_entropy(d), d


def values_of(cfg: TrainConfig, params: dict, norm: Norm, obs):
    return jax.vmap(jax.vmap(lambda o: value(cfg, params, norm, o)))(obs)


def clipped_adam(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam at ``cfg.lr`` after clipping the global gradient norm to ``cfg.max_grad_norm``
    (REINFORCE, PPO and imitation)."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr))


def normalise_adv(adv: jnp.ndarray) -> jnp.ndarray:
    return (adv - adv.mean()) / (adv.std() + 1e-8)

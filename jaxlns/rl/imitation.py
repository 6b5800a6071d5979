"""Supervised imitation of expert assignments (batched-lns or MIQP plans) as a warm start,
by cross-entropy on the expert's action at every step of the expert's own sequence (teacher
forcing).

Window MDP: the expert's assignment is cut into the environment's windows
(:func:`expert_windows`, the region held longest in each window, repaired to satisfy the
action filter). Route MDP (a map's): the expert's actions are its assignment's own regions and
switch times (:func:`jaxlns.rl.route_mdp.expert_actions`: the action space expresses every label
exactly); the switch time's target is the range of switch times the label's trajectory allows
(each as cheap as the label's own), so its likelihood is the policy's mass on that range."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxlns.rl import distributions, family_mdp, learning, route_mdp

optimizer = learning.clipped_adam  # one optimizer for policy and value


def expert_windows(ecfg: family_mdp.EnvConfig, params: family_mdp.EnvParams,
                   assignment) -> np.ndarray:
    """(W,) window regions of one expert assignment (n_assign,) for one problem's (unstacked)
    params: in each window the region held longest; where that breaks the action filter, the
    allowed region that comes soonest along the expert's route (else the allowed region nearest
    the goal)."""
    a = np.asarray(assignment, int)
    b = ecfg.bounds
    cut = np.flatnonzero(np.diff(a)) + 1
    route = list(np.r_[a[0], a[cut]])
    state = family_mdp.reset(ecfg, params)
    out = []
    for t in range(ecfg.W):
        seg = a[b[t] : b[t + 1]]
        vals, counts = np.unique(seg, return_counts=True)
        want = int(vals[np.argmax(counts)])
        mask = np.asarray(family_mdp.action_mask(ecfg, params, state))
        if not mask[want]:
            pos = route.index(want) if want in route else 0
            later = [r for r in route[pos:] + route[:pos][::-1] if mask[r]]
            if later:
                want = int(later[0])
            else:
                d = np.where(mask, np.asarray(params.dist_goal), np.iinfo(np.int32).max)
                want = int(np.argmin(d))
        out.append(want)
        state = family_mdp.step(ecfg, state, want)
    return np.array(out, np.int32)


def teacher_obs(ecfg, env, expert):
    """The observations along the experts' own sequences, time-major (W, P, ...)."""
    if isinstance(ecfg, route_mdp.RouteConfig):
        def states_of(q, acts):
            def body(s, a):
                return (route_mdp.step(ecfg, env.shared, s, a),
                        route_mdp.observe(ecfg, env.shared, q, s))

            return jax.lax.scan(body, route_mdp.reset(ecfg, q), acts)[1]

        obs = jax.vmap(states_of)(env.query, expert.actions)
    else:
        def states_of(p, w):
            def body(s, a):
                return family_mdp.step(ecfg, s, a), family_mdp.observe(ecfg, p, s)

            return jax.lax.scan(body, family_mdp.reset(ecfg, p), w)[1]

        obs = jax.vmap(states_of)(env, expert)  # (P, W, ...)
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), obs)


def log_likelihood(cfg: learning.TrainConfig, params, norm, obs, expert):
    """``(log-likelihood (W, P), counted (W, P) bool, entropy (W, P))`` of the experts'
    actions at the teacher-forced observations ``obs`` (:func:`teacher_obs`)."""
    if isinstance(obs, route_mdp.RouteObs):
        acts = jnp.swapaxes(expert.actions, 0, 1)  # (W, P, 2)
        d = learning.dist(cfg, params, norm, obs, acts)
        lsm_r = jax.nn.log_softmax(d.logits[0])
        lp_r = jnp.take_along_axis(lsm_r, acts[..., :1], -1)[..., 0]
        lo, hi = expert.lo.T[..., None], expert.hi.T[..., None]
        s = jnp.arange(d.logits[1].shape[-1])
        lsm_s = jax.nn.log_softmax(d.logits[1])
        inside = (s >= lo) & (s <= hi)
        lp_s = jax.nn.logsumexp(jnp.where(inside, lsm_s, -jnp.inf), -1)
        lp = lp_r + jnp.where(d.active[1], lp_s, 0.0)
        # the steps up to the expert's STOP (later ones are no-ops)
        counted = jnp.take_along_axis(obs.mask, acts[..., :1], -1)[..., 0] & \
            (obs.switching | (obs.cur < 0))
        return lp, counted & jnp.isfinite(lp), distributions.factored_entropy(d)
    acts = expert.T
    allowed = jnp.take_along_axis(obs.mask, acts[..., None], -1)[..., 0]
    lp, ent, _ = learning.log_probs(cfg, params, norm, obs, acts)
    return lp, allowed, ent


class RouteExpert(NamedTuple):
    """The route MDP's experts: actions (P, L, 2) and the switch-time target ranges
    ``[lo, hi]`` (P, L) (:func:`jaxlns.rl.route_mdp.expert_actions`)."""

    actions: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray


def update(cfg: learning.TrainConfig, params, opt_state, norm, ro: learning.Rollout, key, rewards,
           env, ecfg, expert):
    """``expert``: (P, W) window regions (window MDP) or a :class:`RouteExpert` (route MDP).
    ``ro`` is only used for its metrics."""
    del key, rewards, ro
    obs = teacher_obs(ecfg, env, expert)
    opt = optimizer(cfg)

    def loss_fn(p):
        lp, counted, ent = log_likelihood(cfg, p, norm, obs, expert)
        return -jnp.sum(jnp.where(counted, lp, 0.0)) / jnp.maximum(counted.sum(), 1), \
            ent.mean()

    for_epochs = max(cfg.epochs, 1)

    def step(carry, _):
        p, s = carry
        (loss, ent), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), (loss, ent)

    (params, opt_state), (loss, ent) = jax.lax.scan(step, (params, opt_state), None,
                                                    length=for_epochs)
    z = jnp.zeros(())
    return params, opt_state, {"loss": loss[-1], "policy_loss": loss[-1], "value_loss": z,
                               "entropy": ent[-1], "kl": z}

"""REINFORCE with a learned baseline (Monte-Carlo policy gradient, the report's §4.2):
one gradient step per rollout on ``-E[log π(a|s) (G - V(s))] + c_v (V(s) - G)^2``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jaxlns.rl import learning

optimizer = learning.clipped_adam  # one optimizer for policy and value


def update(cfg: learning.TrainConfig, params, opt_state, norm, ro: learning.Rollout, key, rewards):
    del key
    G = learning.returns_to_go(rewards, cfg.gamma)

    def loss_fn(p):
        lp, ent, _ = learning.log_probs(cfg, p, norm, ro.obs, ro.actions)
        v = learning.values_of(cfg, p, norm, ro.obs)
        adv = learning.normalise_adv(jax.lax.stop_gradient(G - v))
        pg = -jnp.mean(lp * adv)
        vl = jnp.mean((v - G) ** 2)
        return pg + cfg.vf_coef * vl - cfg.ent_coef * ent.mean(), (pg, vl, ent.mean())

    (loss, (pg, vl, ent)), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
    upd, opt_state = optimizer(cfg).update(g, opt_state, params)
    params = optax.apply_updates(params, upd)
    return params, opt_state, {"loss": loss, "policy_loss": pg, "value_loss": vl,
                               "entropy": ent, "kl": jnp.zeros(())}

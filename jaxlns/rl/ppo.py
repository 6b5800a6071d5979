r"""PPO, the report's Algorithm 3: GAE advantages, then ``epochs`` passes of ``minibatches``
minibatches (over episodes) of the clipped surrogate

.. math:: L = -E[\min(r_t(θ) \hat A_t, \mathrm{clip}(r_t(θ), 1-ε, 1+ε) \hat A_t)]
          + c_v E[(V(s_t) - \hat R_t)^2] - c_e E[H(π(\cdot|s_t))]

with ``r_t = π_θ(a_t|s_t) / π_old(a_t|s_t)``, one Adam optimizer for policy and value."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jaxlns.rl import learning

optimizer = learning.clipped_adam  # one optimizer for policy and value


def update(cfg: learning.TrainConfig, params, opt_state, norm, ro: learning.Rollout, key, rewards):
    adv, ret = learning.gae(rewards, ro.values, cfg.gamma, cfg.gae_lambda)
    B = ro.actions.shape[1]
    n_mb = min(cfg.minibatches, B)  # fewer episodes than minibatches: one episode each
    mb = B // n_mb
    opt = optimizer(cfg)

    def loss_fn(p, idx):
        take = lambda x: x[:, idx]  # noqa: E731
        obs = jax.tree_util.tree_map(take, ro.obs)
        lp, ent, _ = learning.log_probs(cfg, p, norm, obs, take(ro.actions))
        v = learning.values_of(cfg, p, norm, obs)
        a = learning.normalise_adv(take(adv))
        ratio = jnp.exp(lp - take(ro.logp))
        pg = -jnp.mean(jnp.minimum(ratio * a, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * a))
        vl = jnp.mean((v - take(ret)) ** 2)
        kl = jnp.mean(take(ro.logp) - lp)
        return pg + cfg.vf_coef * vl - cfg.ent_coef * ent.mean(), (pg, vl, ent.mean(), kl)

    def minibatch(carry, idx):
        p, s = carry
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(p, idx)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), (loss, *aux)

    def epoch(carry, k):
        perm = jax.random.permutation(k, B)[: mb * n_mb].reshape(n_mb, mb)
        return jax.lax.scan(minibatch, carry, perm)

    (params, opt_state), (loss, pg, vl, ent, kl) = jax.lax.scan(
        epoch, (params, opt_state), jax.random.split(key, cfg.epochs))
    return params, opt_state, {"loss": loss.mean(), "policy_loss": pg.mean(),
                               "value_loss": vl.mean(), "entropy": ent.mean(), "kl": kl[-1, -1]}

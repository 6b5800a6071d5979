r"""TRPO, the report's Algorithm 4: the policy gradient :math:`\hat g` of the surrogate
:math:`E[π_θ/π_{old} \hat A]`; :math:`\hat x ≈ H^{-1}\hat g` by ``cg_iters`` conjugate-gradient
steps on Fisher(KL-Hessian)-vector products (damped); the step
:math:`θ + α^j \sqrt{2δ / \hat x^T H \hat x}\, \hat x` with the smallest ``j < ls_steps`` that
improves the surrogate and keeps the mean KL ≤ δ (else no step); then the value function is fit
by ``value_epochs`` Adam steps on the mean squared error to the returns."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from jaxlns.rl import distributions, learning


class _CG(NamedTuple):
    """Conjugate-gradient state: the iterate, the residual, the direction and ``r·r``."""

    x: jnp.ndarray
    r: jnp.ndarray
    p: jnp.ndarray
    rr: jnp.ndarray


def optimizer(cfg: learning.TrainConfig) -> optax.GradientTransformation:
    """The value function's optimizer (the policy moves by the natural-gradient step)."""
    return optax.adam(cfg.value_lr)


def update(cfg: learning.TrainConfig, params, opt_state, norm, ro: learning.Rollout, key, rewards):
    del key
    adv, ret = learning.gae(rewards, ro.values, cfg.gamma, cfg.gae_lambda)
    adv = learning.normalise_adv(adv)
    flat0, unravel = ravel_pytree(params["policy"])

    def dist(flat):
        return learning.dist(cfg, dict(params, policy=unravel(flat)), norm, ro.obs, ro.actions)

    d_old = jax.lax.stop_gradient(dist(flat0))
    lp_old = distributions.factored_log_prob(d_old)

    def surrogate(flat):
        return jnp.mean(jnp.exp(distributions.factored_log_prob(dist(flat)) - lp_old) * adv)

    def kl(flat):
        return jnp.mean(distributions.factored_kl(d_old, dist(flat)))

    g = jax.grad(surrogate)(flat0)

    def fvp(v):
        return jax.jvp(jax.grad(kl), (flat0,), (v,))[1] + cfg.cg_damping * v

    def cg_step(_, c: _CG) -> _CG:
        Ap = fvp(c.p)
        alpha = c.rr / (c.p @ Ap + 1e-12)
        x, r = c.x + alpha * c.p, c.r - alpha * Ap
        rr_new = r @ r
        return _CG(x=x, r=r, p=r + (rr_new / (c.rr + 1e-12)) * c.p, rr=rr_new)

    x = jax.lax.fori_loop(0, cfg.cg_iters, cg_step, _CG(jnp.zeros_like(g), g, g, g @ g)).x
    shs = x @ fvp(x)
    full = jnp.sqrt(2 * cfg.max_kl / (shs + 1e-12)) * x
    L0 = surrogate(flat0)
    fracs = cfg.ls_backtrack ** jnp.arange(cfg.ls_steps)
    cand = flat0[None] + fracs[:, None] * full[None]
    Ls, KLs = jax.vmap(lambda f: (surrogate(f), kl(f)))(cand)
    ok = (Ls > L0) & (KLs <= cfg.max_kl) & jnp.isfinite(Ls)
    j = jnp.argmax(ok)
    new = jnp.where(jnp.any(ok), cand[j], flat0).astype(flat0.dtype)
    kl_taken = jnp.where(jnp.any(ok), KLs[j], 0.0)
    params = dict(params, policy=unravel(new))

    opt = optimizer(cfg)

    def vloss(vp):
        v = learning.values_of(cfg, dict(params, value=vp), norm, ro.obs)
        return jnp.mean((v - ret) ** 2)

    def vstep(carry, _):
        vp, s = carry
        loss, gr = jax.value_and_grad(vloss)(vp)
        upd, s = opt.update(gr, s, vp)
        return (optax.apply_updates(vp, upd), s), loss

    (vp, opt_state), vl = jax.lax.scan(vstep, (params["value"], opt_state), None,
                                       length=cfg.value_epochs)
    params = dict(params, value=vp)
    _, ent, _ = learning.log_probs(cfg, params, norm, ro.obs, ro.actions)
    return params, opt_state, {"loss": -L0, "policy_loss": -L0, "value_loss": vl[-1],
                               "entropy": ent.mean(), "kl": kl_taken}

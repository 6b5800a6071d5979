"""Supervised imitation of expert assignments (batched-lns or MIQP plans) as a warm start:
the expert's assignment is cut into the environment's windows (:func:`expert_windows`, the
region held longest in each window, repaired to satisfy the action filter), and the policy is
trained by cross-entropy on the expert's action at every window of the expert's own sequence
(teacher forcing)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxlns.rl import common as C
from jaxlns.rl import env as E

optimizer = C.clipped_adam  # one optimizer for policy and value


def expert_windows(ecfg: E.EnvConfig, params: E.EnvParams, assignment) -> np.ndarray:
    """(W,) window regions of one expert assignment (n_assign,) for one problem's (unstacked)
    params: in each window the region held longest; where that breaks the action filter, the
    allowed region that comes soonest along the expert's route (else the allowed region nearest
    the goal)."""
    a = np.asarray(assignment, int)
    b = ecfg.bounds
    cut = np.flatnonzero(np.diff(a)) + 1
    route = list(np.r_[a[0], a[cut]])
    state = E.reset(ecfg, params)
    out = []
    for t in range(ecfg.W):
        seg = a[b[t] : b[t + 1]]
        vals, counts = np.unique(seg, return_counts=True)
        want = int(vals[np.argmax(counts)])
        mask = np.asarray(E.action_mask(ecfg, params, state))
        if not mask[want]:
            pos = route.index(want) if want in route else 0
            later = [r for r in route[pos:] + route[:pos][::-1] if mask[r]]
            if later:
                want = int(later[0])
            else:
                d = np.where(mask, np.asarray(params.dist_goal), np.iinfo(np.int32).max)
                want = int(np.argmin(d))
        out.append(want)
        state = E.step(ecfg, state, want)
    return np.array(out, np.int32)


def update(cfg: C.TrainConfig, params, opt_state, norm, ro: C.Rollout, key, rewards,
           env: E.EnvParams, ecfg: E.EnvConfig, expert: jnp.ndarray):
    """``expert``: (P, W) window regions. ``ro`` is only used for its metrics."""
    del key, rewards, ro

    def states_of(p, w):
        def body(s, a):
            return E.step(ecfg, s, a), E.observe(ecfg, p, s)

        _, obs = jax.lax.scan(body, E.reset(ecfg, p), w)
        return obs  # (W, ...)

    obs = jax.vmap(states_of)(env, expert)  # (P, W, ...)
    obs = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), obs)  # (W, P, ...)
    acts = expert.T
    allowed = jnp.take_along_axis(obs.mask, acts[..., None], -1)[..., 0]
    opt = optimizer(cfg)

    def loss_fn(p):
        lp, ent, _ = C.log_probs(cfg, p, norm, obs, acts)
        return -jnp.sum(jnp.where(allowed, lp, 0.0)) / jnp.maximum(allowed.sum(), 1), ent.mean()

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

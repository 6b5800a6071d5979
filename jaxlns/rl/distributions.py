"""A policy's distribution as a product of categorical components (:class:`Factored`): its
log-probability, entropy and KL divergence, masked where a component is not part of the
action. The window MDP's policy has one component, the route MDP's two (region, switch time)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxlns.rl.networks import NEG


class Factored(NamedTuple):
    """A policy's distribution at a batch of states, evaluated at given actions: a product of
    categorical components (each ``(..., n_c)`` logits, masked entries at
    :data:`jaxlns.rl.networks.NEG`), the action's index in each, and whether the component
    is part of the action (the route MDP's switch time is not, at the first decision or at
    STOP). Later components may be conditioned on earlier ones: each ``logits`` entry is the
    one for the action's own earlier choices."""

    logits: tuple
    index: tuple
    active: tuple


def _component_lsm(logits):
    return jax.nn.log_softmax(logits)


def factored_log_prob(d: Factored) -> jnp.ndarray:
    """log π(a|s), (...)."""
    out = 0.0
    for lg, i, on in zip(d.logits, d.index, d.active):
        lp = jnp.take_along_axis(_component_lsm(lg), i[..., None], -1)[..., 0]
        out = out + jnp.where(on, lp, 0.0)
    return out


def factored_entropy(d: Factored) -> jnp.ndarray:
    """The entropy of each active component, summed (the later components' at the action's
    earlier choices: an unbiased sample of the conditional entropy), (...)."""
    out = 0.0
    for lg, on in zip(d.logits, d.active):
        lsm = _component_lsm(lg)
        h = -jnp.sum(jnp.where(lg > NEG / 2, jnp.exp(lsm) * lsm, 0.0), -1)
        out = out + jnp.where(on, h, 0.0)
    return out


def factored_kl(old: Factored, new: Factored) -> jnp.ndarray:
    """KL(old || new) of each active component, summed (a sample of the KL of the joint at
    the old policy's actions), (...)."""
    out = 0.0
    for lo, ln, on in zip(old.logits, new.logits, old.active):
        a, b = _component_lsm(lo), _component_lsm(ln)
        k = jnp.sum(jnp.where(lo > NEG / 2, jnp.exp(a) * (a - b), 0.0), -1)
        out = out + jnp.where(on, k, 0.0)
    return out

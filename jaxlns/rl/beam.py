"""The map policy's route search: a beam search over the route MDP's factored actions
(:func:`beam`, jitted) and the candidates around its routes (:func:`candidates`)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.rl import learning, route_mdp
from jaxlns.rl.networks import RoutePolicyNet, normalize
from jaxlns.rl.strategies import first_of_each, switch_moves


class Beam(NamedTuple):
    """The beam search's routes, best first (host arrays; ``width`` of them).

    route: (width, L) regions (-1 unused); sw: (width, L) switch times (sw[:, 0] = 0, K
    unused); alt: (width, L, 2) the two runner-up switch times of each decision; score:
    (width,) log-probability of the route's regions (-inf: no route); assignment: (width, K)"""

    route: np.ndarray
    sw: np.ndarray
    alt: np.ndarray
    score: np.ndarray
    assignment: np.ndarray


def _gather(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


@functools.partial(jax.jit, static_argnums=(0, 1, 6))
def beam(cfg: learning.TrainConfig, rcfg: route_mdp.RouteConfig, params, norm,
         sh: route_mdp.RouteShared, q: route_mdp.RouteParams, width: int):
    """Beam search over the route MDP for query ``q``: at each step every beam's regions
    (and STOP) extend it, scored by the sum of the regions' log-probabilities, the best
    ``width`` kept, each new region with its likeliest switch time. Returns the fields of
    :class:`Beam` (device arrays)."""
    net = RoutePolicyNet(cfg.net, rcfg.K)
    s0 = route_mdp.reset(rcfg, q)
    states = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (width,) + a.shape), s0)
    score = jnp.full((width,), -jnp.inf).at[0].set(0.0)
    alt = jnp.full((width, rcfg.L, 2), -1, jnp.int32)
    n1 = rcfg.N + 1

    def one(s):
        obs = route_mdp.observe(rcfg, sh, q, s)
        nobs = normalize(norm, obs)
        logits, ctx = net.apply(params["policy"], nobs, method=RoutePolicyNet.encode)
        return nobs, jax.nn.log_softmax(logits), ctx

    def body(carry, t):
        states, score, alt = carry
        nobs, lsm, ctx = jax.vmap(one)(states)
        cand = jnp.where(lsm > -1e8, score[:, None] + lsm, -jnp.inf).reshape(-1)
        top, idx = jax.lax.top_k(cand, width)
        parent, r = idx // n1, idx % n1
        rr = jnp.minimum(r, rcfg.N - 1)
        swl = jax.vmap(lambda c, h, lo, hi: net.apply(
            params["policy"], c, h, lo, hi, method=RoutePolicyNet.switch))(
            ctx[parent, rr], nobs.heur[parent, rr], nobs.sw_lo[parent], nobs.sw_hi[parent, rr])
        _, best3 = jax.lax.top_k(swl, 3)
        sw = best3[:, 0]
        ps = _gather(states, parent)
        new = jax.vmap(lambda s, a: route_mdp.step(rcfg, sh, s, a))(ps, jnp.stack([r, sw], 1))
        alt = alt[parent].at[:, t].set(jnp.where((r < rcfg.N)[:, None] & (t > 0),
                                                 best3[:, 1:], -1))
        return (new, top, alt), None

    (states, score, alt), _ = jax.lax.scan(body, (states, score, alt), jnp.arange(rcfg.L))
    asg = jax.vmap(lambda s: route_mdp.to_assignment(rcfg, s))(states)
    return states.route, states.sw, alt, score, asg


def candidates(b: Beam, k: int, K: int) -> np.ndarray:
    """``(m, K)`` assignments, m <= k, to solve: each route's switch moves
    (:func:`switch_moves`), the routes interleaved by likelihood (a route's ``i``-th move
    ranks by its log-probability less ``0.5 i``), each assignment once."""
    prio, rows = [], []
    for i in np.flatnonzero(np.isfinite(b.score) & (b.score > -1e8)):
        n_r = int(np.sum(b.route[i] >= 0))
        moves = switch_moves(b.sw[i, 1:n_r], b.alt[i, 1:n_r], K)[:k]
        # entry t in route region j: j = number of switches <= t
        j = (moves[:, None, :] <= np.arange(K)[None, :, None]).sum(axis=2)
        rows.append(b.route[i, :n_r][j])
        prio.append(b.score[i] - 0.5 * np.arange(len(moves)))
    if not rows:
        return np.zeros((0, K), int)
    a, pr = np.concatenate(rows), np.concatenate(prio)
    return first_of_each(a[np.argsort(-pr, kind="stable")])[:k].astype(int)

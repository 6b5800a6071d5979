"""Policy and value networks (Flax linen) over padded region features, and observation
normalisation.

``gnn`` (default): a graph network — every region is encoded by a shared MLP from its features
and the global ones, then ``layers`` rounds of message passing over the overlap graph (mean of
the neighbours' codes, plus the mean over all regions); the policy's logit of a region is a
linear read-out of its code, so one network serves problems with any number of regions.
``mlp``: the flattened padded observation through an MLP (fixed region count).
The value network has the same body and reads out from the pooled region codes.

A map's route MDP (:mod:`jaxlns.rl.route_mdp`) has a factored action: :class:`RoutePolicyNet`
gives the logits of the next region and of STOP (the body's read-out, as above) and, for a
chosen region, those of its switch time: every entry is scored by a small MLP of its offset
from the geometric estimate (``obs.heur``) and of the allowed range, added to a context code of
the region, the current region and the global features.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxlns.rl.family_mdp import Obs

NEG = -1e9  # logit of a masked action


@dataclasses.dataclass(frozen=True)
class NetConfig:
    kind: str = "gnn"  # "gnn" | "mlp"
    hidden: int = 32
    layers: int = 2

    def __post_init__(self):
        if self.kind not in ("gnn", "mlp"):
            raise ValueError(f"network kind must be 'gnn' or 'mlp', got {self.kind!r}")
        if self.hidden < 1 or self.layers < 1:
            raise ValueError("network hidden size and layers must be >= 1")


class _Body(nn.Module):
    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Obs) -> jnp.ndarray:
        """(N, hidden) region codes."""
        h, c = self.cfg.hidden, self.cfg
        n = obs.regions.shape[0]
        valid = obs.valid.astype(obs.regions.dtype)
        if c.kind == "mlp":
            x = jnp.concatenate([obs.regions.reshape(-1), obs.glob])
            for _ in range(c.layers):
                x = nn.tanh(nn.Dense(h)(x))
            return nn.Dense(n * h)(x).reshape(n, h)
        g = jnp.broadcast_to(obs.glob, (n, obs.glob.shape[0]))
        z = nn.tanh(nn.Dense(h)(jnp.concatenate([obs.regions, g], axis=1)))
        A = obs.adj.astype(z.dtype) * valid[None, :]
        deg = jnp.maximum(A.sum(1, keepdims=True), 1.0)
        for _ in range(c.layers):
            msg = (A @ z) / deg
            pool = jnp.sum(z * valid[:, None], 0) / jnp.maximum(valid.sum(), 1.0)
            pool = jnp.broadcast_to(pool, z.shape)
            z = z + nn.tanh(nn.Dense(h)(jnp.concatenate([z, msg, pool], axis=1)))
        return z * valid[:, None]


class PolicyNet(nn.Module):
    """Masked logits (N,) of the next window's region."""

    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Obs) -> jnp.ndarray:
        z = _Body(self.cfg)(obs)
        logits = nn.Dense(1, kernel_init=nn.initializers.normal(0.01))(z)[:, 0]
        return jnp.where(obs.mask, logits, NEG)


class ValueNet(nn.Module):
    """State value (scalar)."""

    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Obs) -> jnp.ndarray:
        z = _Body(self.cfg)(obs)
        valid = obs.valid.astype(z.dtype)[:, None]
        mean = jnp.sum(z * valid, 0) / jnp.maximum(valid.sum(), 1.0)
        mx = jnp.max(jnp.where(valid > 0, z, -1e9), 0)
        x = nn.tanh(nn.Dense(self.cfg.hidden)(jnp.concatenate([mean, mx, obs.glob])))
        return nn.Dense(1)(x)[0]


class RoutePolicyNet(nn.Module):
    """The route MDP's policy: :meth:`encode` an observation into masked region/STOP logits
    (N + 1,) and a context per region (N, hidden); :meth:`switch` the masked switch-time
    logits (K,) of one region from its context."""

    cfg: NetConfig
    K: int

    def setup(self):
        h = self.cfg.hidden
        self.body = _Body(self.cfg)
        self.region_out = nn.Dense(1, kernel_init=nn.initializers.normal(0.01))
        self.glob_in = nn.Dense(h)
        self.stop_hidden = nn.Dense(h)
        self.stop_out = nn.Dense(1, kernel_init=nn.initializers.normal(0.01))
        self.ctx = nn.Dense(h)
        self.phi = nn.Dense(h)
        self.sw_hidden = nn.Dense(h)
        self.sw_out = nn.Dense(1, kernel_init=nn.initializers.normal(0.01))

    def encode(self, obs) -> tuple[jnp.ndarray, jnp.ndarray]:
        z = self.body(obs)
        n = z.shape[0]
        cur = jnp.maximum(obs.cur, 0)
        z_cur = jnp.where(obs.cur >= 0, z[cur], 0.0)
        pool = jnp.mean(z, 0)
        g = nn.tanh(self.glob_in(obs.glob))
        stop = self.stop_out(nn.tanh(self.stop_hidden(jnp.concatenate([z_cur, pool, g]))))
        logits = jnp.concatenate([self.region_out(z)[:, 0], stop])
        ctx = self.ctx(jnp.concatenate([z, jnp.broadcast_to(z_cur, z.shape),
                                        jnp.broadcast_to(g, (n, g.shape[0]))], axis=1))
        return jnp.where(obs.mask, logits, NEG), ctx

    def switch(self, ctx_r, heur_r, lo, hi_r) -> jnp.ndarray:
        """(K,) logits of the switch time into a region with context ``ctx_r`` (hidden,),
        geometric estimate ``heur_r`` and allowed range ``[lo, hi_r]``."""
        K = self.K
        s = jnp.arange(K, dtype=jnp.float32)
        off = s - heur_r
        near = jnp.clip(off / 2.0, -8.0, 8.0)
        phi = jnp.stack([near, near**2 / 8.0, jnp.clip(off / (K / 10.0), -5.0, 5.0), s / K,
                         (s - lo) / K, (hi_r - s) / K], axis=1)
        x = nn.tanh(self.phi(phi) + ctx_r)
        x = nn.tanh(self.sw_hidden(x))
        prior = -0.5 * (off / (K / 10.0)) ** 2  # broad, around the estimate: a start for RL
        logits = self.sw_out(x)[:, 0] + prior
        ok = (s >= lo) & (s <= hi_r)
        return jnp.where(ok, logits, NEG)

    def __call__(self, obs):
        logits, ctx = self.encode(obs)
        return logits, self.switch(ctx[0], obs.heur[0], obs.sw_lo, obs.sw_hi[0])


# ---------------------------------------------------------------------------------------------
# observation normalisation (running mean / variance, Chan et al. parallel update)
# ---------------------------------------------------------------------------------------------
class Norm(NamedTuple):
    count: jnp.ndarray  # ()
    mean_r: jnp.ndarray  # (F,) region features
    var_r: jnp.ndarray
    mean_g: jnp.ndarray  # (G,) global features
    var_g: jnp.ndarray


def norm_init(n_region: int, n_global: int) -> Norm:
    z = jnp.zeros
    return Norm(jnp.array(1e-4), z(n_region), jnp.ones(n_region), z(n_global), jnp.ones(n_global))


def _merge(count, mean, var, n, bmean, bvar):
    tot = count + n
    d = bmean - mean
    mean2 = mean + d * n / tot
    m2 = var * count + bvar * n + d**2 * count * n / tot
    return mean2, m2 / tot


def norm_update(norm: Norm, obs: Obs) -> Norm:
    """Fold a batch of observations (any leading axes) into the running statistics; only real
    regions count."""
    F, G = obs.regions.shape[-1], obs.glob.shape[-1]
    r = obs.regions.reshape(-1, F)
    w = obs.valid.reshape(-1).astype(r.dtype)
    nr = jnp.maximum(w.sum(), 1.0)
    mr = (r * w[:, None]).sum(0) / nr
    vr = (((r - mr) ** 2) * w[:, None]).sum(0) / nr
    g = obs.glob.reshape(-1, G)
    ng = g.shape[0]
    # the region and global statistics weigh their own sample counts; one count is kept (the
    # number of observations), so region moments use the same relative weight per batch
    mean_r, var_r = _merge(norm.count, norm.mean_r, norm.var_r, ng, mr, vr)
    mean_g, var_g = _merge(norm.count, norm.mean_g, norm.var_g, ng, g.mean(0), g.var(0))
    return Norm(norm.count + ng, mean_r, var_r, mean_g, var_g)


def normalize(norm: Norm, obs: Obs) -> Obs:
    r = (obs.regions - norm.mean_r) / jnp.sqrt(norm.var_r + 1e-8)
    g = (obs.glob - norm.mean_g) / jnp.sqrt(norm.var_g + 1e-8)
    # float32 for the networks (their parameters are float32): half the cost of float64 on CPU
    return obs._replace(regions=jnp.clip(r, -10, 10).astype(jnp.float32),
                        glob=jnp.clip(g, -10, 10).astype(jnp.float32))


def init_params(cfg: NetConfig, key: jax.Array, obs: Obs, K: int | None = None) -> dict:
    """``{"policy": …, "value": …}`` for one (unbatched) observation's shapes; ``K`` (the
    assignment's entries) for a route observation."""
    kp, kv = jax.random.split(key)
    pol = PolicyNet(cfg) if K is None else RoutePolicyNet(cfg, K)
    return {"policy": pol.init(kp, obs), "value": ValueNet(cfg).init(kv, obs)}

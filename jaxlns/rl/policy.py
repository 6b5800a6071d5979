"""The ``policy`` planning method: a trained policy samples ``samples`` region sequences (plus
its greedy one) for the problem, the batched JAX QP solver evaluates them all in one call, and
the best few become the warm starts of ``batched-lns``, which refines them and certifies the
result (Clarabel + warm-started MIQP) in the time left.

Also :func:`sample_plans`, the policy alone (no refinement), which the benchmark uses.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.plan import Plan
from jaxlns.problem import Problem
from jaxlns.rl import common as C
from jaxlns.rl import env as E
from jaxlns.rl.train import PolicyError, load_checkpoint


class Loaded(NamedTuple):
    params: dict
    norm: object
    meta: dict
    cfg: C.TrainConfig


@functools.lru_cache(maxsize=4)
def _load(path: str, mtime: float) -> Loaded:
    del mtime  # part of the cache key: a rewritten checkpoint is read again
    from jaxlns.rl.networks import Norm

    ck, meta = load_checkpoint(path)
    cfg = C.TrainConfig(algo=meta.get("algo", "ppo"), net=ck["config"])
    return Loaded(ck["params"], Norm(**ck["norm"]), meta, cfg)


def load_policy(path: str) -> Loaded:
    import os

    try:
        mtime = os.path.getmtime(path)
    except OSError as e:
        raise PolicyError(str(path), "file", e.strerror or str(e)) from None
    return _load(str(path), mtime)


def _compatible(pol: Loaded, problem: Problem, source: str) -> None:
    meta = pol.meta
    if problem.family is not None and meta.get("family") not in (None, problem.family):
        raise PolicyError(source, "family", f"trained on family {meta['family']!r}, the "
                          f"problem is {problem.family!r}")
    if meta.get("safety") != problem.safety:
        raise PolicyError(source, "safety", f"trained for {meta.get('safety')!r} safety, the "
                          f"problem uses {problem.safety!r}")
    if int(meta["windows"]) > problem.n_assign:
        raise PolicyError(source, "windows", f"{meta['windows']} windows do not fit "
                          f"{problem.n_assign} assignment entries")
    if pol.cfg.net.kind == "mlp" and problem.n_regions > int(meta["n_regions"]):
        raise PolicyError(source, "n_regions", f"an mlp policy for at most "
                          f"{meta['n_regions']} regions, the problem has {problem.n_regions}")


#: default sampling temperatures (chosen on validation seeds 50-57 of the average family,
#: disjoint from the training and the benchmark's test seeds; see README)
TEMPERATURES = (1.0, 4.0)


@functools.partial(jax.jit, static_argnums=(0, 1, 5, 7))
def _sample(cfg, ecfg, params, norm, env, samples, key, temperatures):
    """(1 + samples, W) window regions: the greedy sequence, then sampled ones, split evenly
    over ``temperatures``, all in one rollout without the value network (no QPs here: the
    batched solver runs outside, at the shape batched-lns compiles anyway)."""
    per = -(-samples // len(temperatures))
    tau = [0.0] + [temperatures[i // per] for i in range(samples)]  # 0: greedy
    ro = C.rollout(cfg, ecfg, params, norm, env, key, 1 + samples, evaluate=False,
                   temperature=jnp.asarray(tau), values=False)
    return E.to_assignment(ecfg, ro.windows[0])


class Samples(NamedTuple):
    regions: np.ndarray  # (K+1, n_assign), greedy first
    objective: np.ndarray  # (K+1,) inf where infeasible
    seconds: float


def sample_plans(problem: Problem, policy: str, samples: int = 256, seed: int = 0,
                 chunk: int = 64, temperatures=TEMPERATURES) -> Samples:
    """The policy's greedy sequence and ``samples`` sampled ones, each solved by
    :func:`jaxlns.solve_fixed_batch` (each distinct sequence once, ``chunk`` per call: 64 is
    batched-lns's batch, so the compilation serves both). The samples are split evenly over
    ``temperatures`` (a float or a sequence of floats > 0): a policy trained to
    near-determinism (PPO often is) still proposes varied sequences at 4, while those at 1
    follow it. Raises :class:`PolicyError` for an unusable checkpoint."""
    from jaxlns.qp.batched import solve_fixed_batch

    t0 = time.perf_counter()
    temps = tuple(float(t) for t in np.atleast_1d(temperatures))
    if not temps or not all(np.isfinite(t) and t > 0 for t in temps):
        raise ValueError(f"temperatures must be positive numbers, got {temperatures!r}")
    pol = load_policy(policy)
    _compatible(pol, problem, str(policy))
    n_pad = int(pol.meta.get("n_regions", problem.n_regions))
    ecfg, env = E.make_env([problem], int(pol.meta["windows"]), c_star=[1.0],
                           n_regions=max(n_pad, problem.n_regions), solver_data=False)
    regions = np.asarray(_sample(pol.cfg, ecfg, pol.params, pol.norm, env, int(samples),
                                 jax.random.PRNGKey(seed), temps))
    # the samples repeat (a trained policy is sharp: often a fifth are distinct): each
    # distinct sequence is solved once, padded to whole chunks so that the compiled shape
    # does not depend on how many there are
    uniq, back = np.unique(regions, axis=0, return_inverse=True)
    pad = -len(uniq) % chunk
    res = solve_fixed_batch(problem, np.concatenate([uniq, np.repeat(uniq[:1], pad, 0)]),
                            chunk=chunk)
    obj = np.where(res.feasible, res.objective, np.inf)[back.reshape(-1)]
    return Samples(regions, obj, time.perf_counter() - t0)


def solve(problem: Problem, req) -> Plan:
    """``req.options``: ``samples`` (default 256), ``temperatures`` (default 1 and 4: see
    :func:`sample_plans`), ``warm`` (how many of the best distinct sampled assignments seed
    batched-lns, default 8), ``refine`` (default True; False returns the best sample), and
    batched-lns options (``warm_first`` defaults to True here: the local search starts from
    the policy's samples, batched-lns's own global sample comes after it)."""
    from jaxlns.lns.common import Clock

    if req.policy is None:
        raise ValueError("method 'policy' needs a checkpoint (policy=..., --policy CKPT)")
    clock = Clock(req.time_limit)
    opts = dict(req.options)
    samples = int(opts.pop("samples", 256))
    n_warm = int(opts.pop("warm", 8))
    refine = bool(opts.pop("refine", True))
    temps = opts.pop("temperatures", TEMPERATURES)
    s = sample_plans(problem, req.policy, samples, req.seed, temperatures=temps)
    order = np.argsort(s.objective, kind="stable")
    seen, warm = set(), []
    for i in order:
        if not np.isfinite(s.objective[i]) or len(warm) >= n_warm:
            break
        key = s.regions[i].tobytes()
        if key not in seen:
            seen.add(key)
            warm.append(s.regions[i])
    stats = {"policy": str(req.policy), "samples": samples, "sample_s": s.seconds,
             "samples_feasible": int(np.isfinite(s.objective).sum()),
             "policy_objective": float(s.objective[order[0]])
             if np.isfinite(s.objective[order[0]]) else None,
             "greedy_objective": float(s.objective[0]) if np.isfinite(s.objective[0]) else None}
    if not refine or clock.left() < 0.5:
        if not warm:
            return Plan("", "policy", "no_solution", stats=stats)
        from jaxlns.qp.reference import solve_fixed

        r = solve_fixed(problem, warm[0])
        if r.status != "optimal":
            return Plan("", "policy", "no_solution", stats=stats)
        return Plan("", "policy", "feasible", r.objective, None, warm[0], r.x, r.u,
                    stats=dict(stats, refined=False))
    from jaxlns.lns import batched
    from jaxlns.solve import SolveRequest

    # the local search starts from the policy's best; batched-lns's own global sample follows
    sub = SolveRequest(time_limit=clock.left(), seed=req.seed, regions=req.regions,
                       progress=req.progress,
                       options=dict({"warm_first": True}, **opts, warm=warm))
    plan = batched.solve(problem, sub)
    hist = [(t + s.seconds, v) for t, v in plan.stats.get("history", [])]
    if stats["policy_objective"] is not None:
        hist.insert(0, (s.seconds, stats["policy_objective"]))
    return plan.replace(method="policy", stats=dict(plan.stats, **stats, refined=True,
                                                   history=hist))

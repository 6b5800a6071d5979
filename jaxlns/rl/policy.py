"""The ``policy`` planning method: a trained policy samples ``samples`` region sequences (plus
its greedy one) for the problem in one rollout, and they become the warm starts of
``batched-lns``, which evaluates them in its batches, searches from the best and certifies the
result (Clarabel + warm-started MIQP) in the time left.

Also :func:`sample_sequences` (the rollout alone) and :func:`sample_plans` (the policy alone:
every sample solved, no refinement), which the benchmark uses.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path
from typing import ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.lns.batched import BatchedLNSOptions
from jaxlns.lns.batched import solve as batched_lns
from jaxlns.lns.incumbent import Clock
from jaxlns.options import BadValue, MethodOptions, SolveRequest, boolean, integer, option
from jaxlns.plan import Plan
from jaxlns.problem import Problem
from jaxlns.qp.batched import solve_fixed_batch
from jaxlns.qp.compiled import SEARCH_OPTIONS, wait_compiled
from jaxlns.rl import family_mdp, learning
from jaxlns.rl.map import LADDER
from jaxlns.rl.map_checkpoint import is_map_checkpoint, load_map_checkpoint
from jaxlns.rl.networks import Norm
from jaxlns.rl.train import PolicyError, load_checkpoint


class Policy(Protocol):
    """What a loaded policy answers, whichever kind it is (:class:`FamilyPolicy` or
    :class:`jaxlns.rl.map_policy.MapPolicy`): the policy method needs nothing else."""

    def check(self, problem: Problem) -> None:
        """Raise :class:`PolicyError`, naming the field, for a problem the policy cannot plan."""

    def warm_up(self, problem: Problem) -> None:
        """Compile what answering ``problem`` (a problem it passed :meth:`check` for) runs."""

    def answer(self, problem: Problem, req: SolveRequest, opts: PolicyOptions, lns: dict,
               clock) -> Plan:
        """The policy method's plan: ``opts`` its options, ``lns`` batched-lns's, ``clock``
        counting from the method's start."""


class FamilyPolicy(NamedTuple):
    """A policy for the problems of one family (``jaxlns train --family``): its parameters,
    observation statistics, checkpoint header and training configuration."""

    params: dict
    norm: object
    meta: dict
    cfg: learning.TrainConfig
    source: str = "<policy>"  # the checkpoint's path, for error messages

    def check(self, problem: Problem) -> None:
        _compatible(self, problem, self.source)

    def warm_up(self, problem: Problem) -> None:
        sample_sequences(problem, self, 256)

    def answer(self, problem: Problem, req: SolveRequest, opts: PolicyOptions, lns: dict,
               clock) -> Plan:
        return _family_plan(self, problem, req, opts, lns, clock)


@functools.lru_cache(maxsize=4)
def _load(path: str, mtime: float) -> FamilyPolicy:
    del mtime  # part of the cache key: a rewritten checkpoint is read again

    ck, meta = load_checkpoint(path)
    cfg = learning.TrainConfig(algo=meta.get("algo", "ppo"), net=ck["config"])
    return FamilyPolicy(ck["params"], Norm(**ck["norm"]), meta, cfg, source=path)


@functools.lru_cache(maxsize=4)
def _load_any(path: str, mtime: float):
    try:
        with open(path, "rb") as f:
            head = f.read()
    except OSError as e:
        raise PolicyError(path, "file", e.strerror or str(e)) from None
    if is_map_checkpoint(head):
        pol = load_map_checkpoint(path)
        pol.compile_in_background()  # the fast path, while the first queries answer without
        return pol
    return _load(path, mtime)


def load_policy(path):
    """The policy of a checkpoint written by ``jaxlns train``: a family policy
    (:class:`FamilyPolicy`) or a map policy (:class:`jaxlns.rl.map_policy.MapPolicy`, from
    ``jaxlns train --map``); read once per file version and process. A loaded policy is
    returned as it is. Raises :class:`PolicyError` for a file that is not a checkpoint.

    A map policy starts compiling its fast path in the background
    (:meth:`~jaxlns.rl.map_policy.MapPolicy.compile_in_background`; seconds to a minute):
    queries meanwhile are answered from its strategy library by Clarabel, or by batched-lns
    when their limit allows, and short limits work once it is done. ``jaxlns.compile(problem,
    policy=pol)`` waits for it."""

    if hasattr(path, "answer"):  # loaded already (the Policy protocol)
        return path
    try:
        mtime = os.path.getmtime(path)
    except OSError as e:
        raise PolicyError(str(path), "file", e.strerror or str(e)) from None
    return _load_any(str(path), mtime)


def _compatible(pol: FamilyPolicy, problem: Problem, source: str) -> None:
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
    ro = learning.rollout(cfg, ecfg, params, norm, env, key, 1 + samples, evaluate=False,
                   temperature=jnp.asarray(tau), values=False)
    return family_mdp.to_assignment(ecfg, ro.windows[0])


class Samples(NamedTuple):
    regions: np.ndarray  # (K+1, n_assign), greedy first
    objective: np.ndarray  # (K+1,) inf where infeasible
    seconds: float


def _temperatures(temperatures) -> tuple[float, ...]:
    temps = tuple(float(t) for t in np.atleast_1d(temperatures))
    if not temps or not all(np.isfinite(t) and t > 0 for t in temps):
        raise ValueError(f"temperatures must be positive numbers, got {temperatures!r}")
    return temps


def sample_sequences(problem: Problem, policy, samples: int = 256, seed: int = 0,
                     temperatures=TEMPERATURES) -> np.ndarray:
    """``(1 + samples, n_assign)`` assignments: the policy's greedy sequence, then
    ``samples`` sampled ones split evenly over ``temperatures`` (a float or a sequence of
    floats > 0), drawn in one rollout; none is solved here. Raises :class:`PolicyError` for
    an unusable checkpoint."""
    temps = _temperatures(temperatures)
    pol = load_policy(policy)
    _compatible(pol, problem, pol.source)
    n_pad = pol.meta["n_regions"]  # load_checkpoint has checked it
    ecfg, env = family_mdp.make_env([problem], int(pol.meta["windows"]), c_star=[1.0],
                           n_regions=max(n_pad, problem.n_regions), solver_data=False)
    return np.asarray(_sample(pol.cfg, ecfg, pol.params, pol.norm, env, int(samples),
                              jax.random.PRNGKey(seed), temps))


def sample_plans(problem: Problem, policy, samples: int = 256, seed: int = 0,
                 chunk: int = 64, temperatures=TEMPERATURES) -> Samples:
    """:func:`sample_sequences`, each solved by :func:`jaxlns.solve_fixed_batch` (each
    distinct sequence once, ``chunk`` per call: 64 is batched-lns's batch, so the
    compilation serves both). A policy trained to near-determinism (PPO often is) still
    proposes varied sequences at temperature 4, while those at 1 follow it."""

    t0 = time.perf_counter()
    regions = sample_sequences(problem, policy, samples, seed, temperatures)
    # the samples repeat (a trained policy is sharp: often a fifth are distinct): each
    # distinct sequence is solved once, padded to whole chunks so that the compiled shape
    # does not depend on how many there are
    uniq, back = np.unique(regions, axis=0, return_inverse=True)
    pad = -len(uniq) % chunk
    res = solve_fixed_batch(problem, np.concatenate([uniq, np.repeat(uniq[:1], pad, 0)]),
                            chunk=chunk)
    obj = np.where(res.feasible, res.objective, np.inf)[back.reshape(-1)]
    return Samples(regions, obj, time.perf_counter() - t0)


def _by_frequency(regions: np.ndarray) -> list[np.ndarray]:
    """The distinct sequences, the greedy one (row 0) first, then the most often sampled."""
    uniq, first, counts = np.unique(regions, axis=0, return_index=True, return_counts=True)
    order = sorted(range(len(uniq)), key=lambda i: (first[i] != 0, -counts[i], first[i]))
    return [uniq[i] for i in order]


def _temperatures_option(v) -> tuple[float, ...]:
    try:
        return _temperatures(v)
    except (TypeError, ValueError):
        raise BadValue("a positive number or a non-empty sequence of them") from None


@dataclasses.dataclass(frozen=True)
class PolicyOptions(MethodOptions):
    """The ``policy`` method's own options (keyword arguments of ``jaxlns.solve``, beside the
    fields of :class:`jaxlns.lns.batched.BatchedLNSOptions`, which it passes on); a bad value
    raises :class:`jaxlns.options.OptionError`.

    samples:      sequences sampled from the policy (besides its greedy one)
    temperatures: sampling temperatures, the samples split evenly over them (see
                  :func:`sample_sequences`)
    refine:       refine the samples with batched-lns; False returns the best sample solved
    warm:         at most this many distinct samples seed batched-lns (None: all)
    """

    METHOD: ClassVar[str] = "policy"

    samples: int = option(256, check=integer(0))
    temperatures: tuple[float, ...] = option(TEMPERATURES, check=_temperatures_option)
    refine: bool = option(True, check=boolean())
    warm: int | None = option(None, check=integer(1, none=True))


def warm_up(problem: Problem, policy=None, timeout: float = 1800.0) -> list[int]:
    """Compile what the policy method runs on ``problem``'s shape: the batched solver at every
    batch size of a map policy's fast path (:data:`jaxlns.rl.map.LADDER`) and, with
    ``policy`` (a checkpoint's path or a loaded policy), the policy's own: a map policy's beam
    search and timings (:meth:`jaxlns.rl.map_policy.MapPolicy.compile`), a family policy's
    sampling rollout. The batches compiled; RuntimeError if one takes over ``timeout`` s."""

    for b in LADDER:
        if not wait_compiled(problem, b, timeout=timeout, **SEARCH_OPTIONS):
            raise RuntimeError(f"the batched solver did not compile in {timeout:g} s")
    if policy is not None:
        pol = load_policy(policy)
        pol.check(problem)
        pol.warm_up(problem)
    return list(LADDER)


def solve(problem: Problem, req: SolveRequest) -> Plan:
    """``req.options``: the fields of :class:`PolicyOptions` and those of
    :class:`jaxlns.lns.batched.BatchedLNSOptions` but its ``warm``; ``req.policy``: a
    checkpoint's path or a policy :func:`load_policy` returned.

    A map policy (``jaxlns train --map``) answers a query of its map by its fast path
    (:meth:`jaxlns.rl.map_policy.MapPolicy.plan`: its best proposals in one batched QP call
    sized to the time left; with ``refine`` and time to spare, batched-lns continues from
    them); a query on another map raises :class:`PolicyError` naming the field.

    A family policy's samples: refined, every distinct
    sample (the greedy one first, then the most often sampled) is a warm start of batched-lns
    with ``warm_first`` (its local search starts from the best of them; its own global sample
    comes after): batched-lns evaluates them in its batches, or with Clarabel while its batch
    compiles in the background, so a fresh process does not wait for the compilation."""

    if req.policy is None:
        raise ValueError("method 'policy' needs a checkpoint (policy=..., --policy CKPT)")
    opts = PolicyOptions.from_options(req.options)
    passed_on = BatchedLNSOptions.names() - PolicyOptions.names()
    lns = {k: v for k, v in req.options.items() if k in passed_on}  # batched-lns's options
    BatchedLNSOptions(**lns)  # checked here, before the rollout
    clock = Clock(req.time_limit)
    pol = load_policy(req.policy)
    pol.check(problem)
    return pol.answer(problem, req, opts, lns, clock)


def _family_plan(pol: FamilyPolicy, problem: Problem, req: SolveRequest, opts: PolicyOptions,
                 lns: dict, clock) -> Plan:
    """A family policy's answer (:func:`solve`'s docstring)."""
    samples, refine, n_warm, temps = opts.samples, opts.refine, opts.warm, opts.temperatures
    stats = {"policy": str(req.policy) if isinstance(req.policy, (str, Path)) else "<loaded>",
             "samples": samples}
    if not refine:
        s = sample_plans(problem, pol, samples, req.seed, temperatures=temps)
        i = int(np.argmin(s.objective))
        stats.update(sample_s=s.seconds, samples_feasible=int(np.isfinite(s.objective).sum()),
                     policy_objective=float(s.objective[i])
                     if np.isfinite(s.objective[i]) else None,
                     greedy_objective=float(s.objective[0])
                     if np.isfinite(s.objective[0]) else None)
        if not np.isfinite(s.objective[i]):
            return Plan.empty("policy", "no_solution", stats=stats)
        from jaxlns.qp.reference import solve_fixed

        r = solve_fixed(problem, s.regions[i])
        if r.status != "optimal":
            return Plan.empty("policy", "no_solution", stats=stats)
        return Plan.found("policy", r.objective, s.regions[i], r.x, r.u,
                          stats=dict(stats, refined=False))
    t0 = time.perf_counter()
    warm = _by_frequency(sample_sequences(problem, pol, samples, req.seed, temps))
    stats.update(sample_s=time.perf_counter() - t0, samples_distinct=len(warm))
    warm = warm if n_warm is None else warm[:n_warm]
    offset = clock.elapsed()  # batched-lns's times count from its own start: shift them
    sub = SolveRequest(time_limit=clock.left(), seed=req.seed, regions=req.regions,
                       progress=req.progress,
                       options=dict({"warm_first": True}, **lns, warm=warm))
    plan = batched_lns(problem, sub)
    st = dict(plan.stats)
    st["history"] = [(t + offset, v) for t, v in st.get("history", [])]
    st["stages"] = [dict(g, start_s=g["start_s"] + offset) for g in st.get("stages", [])]
    # the best of the policy's samples (and of ``regions``, when given): the warm stage's
    warm_stage = next((g for g in st["stages"] if g["stage"] == "warm"), {})
    stats["policy_objective"] = warm_stage.get("incumbent")
    return plan.replace(method="policy", stats=dict(st, **stats, refined=True))


#: its own options and batched-lns's, which it passes on (``jaxlns.solve`` warns about others)
solve.options = PolicyOptions.names() | BatchedLNSOptions.names()

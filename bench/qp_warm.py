"""Warm starts for the batched QP (issue 32, "warm starts from the parent"): how many searches
and how much time a dual active-set solve saves when its first cheap iterations are fed a
guess of the active set instead of starting from the unconstrained optimum with nothing known.

An LNS-like batch: a parent assignment (the route of the most regions among the overlap
graph's first paths, default switch times) and B children, each one switch time moved by
1-5 steps. Three arms on the same children, each one jitted call of B (15 calls per arm, the arms
alternated; the fastest and the median):

- ``cold``: the solver as it is (the first search from the unconstrained optimum);
- ``parent``: every child's first rounds of cheap iterations (the solver's own, on its slot
  tiers) take the constraints tight at the parent's optimum as their candidates, a round's
  worth at a time, instead of a search's (Goldfarb-Idnani lets any violated constraint enter
  and skips the others, so a wrong guess costs steps, never correctness), then the solver
  goes on with its searches;
- ``oracle``: the same with each child's own tight set at its optimum (from the cold run):
  the most any warm start of this kind can save.

Searches counted by the solver's stages; every arm's objectives compared with the cold one.

    python bench/qp_warm.py [--T 100] [--B 256] [--seeds 48]

Writes ``bench/results/qp_warm_T<T>.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import jaxlns
from jaxlns import graph
from jaxlns.qp.batched import BatchOptions, prepare
from jaxlns.qp.batched.active_set import _inner, _values
from jaxlns.qp.batched.regions import gather_regions
from jaxlns.qp.batched.solver import finish, initial_state, screens
from jaxlns.qp.batched.stages import from_blocks, run_stage, shrink_factor, stage_sizes, to_blocks

OUT = Path(__file__).parent / "results"


def _solve(data, st, s, s0):
    """The solver from the dual state ``s0`` (blocked): its answers and searches."""
    nb = s.shape[1]
    bad = screens(data, st, s)
    _, fin, searches = run_stage(data, st, s0, jnp.array(0),
                                 stage_sizes(nb, shrink_factor(st.opts, nb)))
    return finish(data, st, fin, bad), jnp.sum(searches)


@functools.partial(jax.jit, static_argnums=(1,))
def cold(data, st, s):
    bad = screens(data, st, s)
    return _solve(data, st, s, initial_state(data, st, s, bad))


@functools.partial(jax.jit, static_argnums=(1, 3))
def tight_set(data, st, s, n_seeds):
    """(n_seeds, B) the constraints tightest at each column's cold optimum, and which of them
    are tight (value >= -1e-7 (1 + max|x|))."""
    best, _ = cold(data, st, s)
    s0 = from_blocks(initial_state(data, st, s, jnp.zeros(s.shape[1], bool)))
    x, u = best.x, best.u  # (T, nx, B), (T, nu, B)
    y = jnp.concatenate([x, u], axis=1)
    reg = gather_regions(data.pa, s)
    vf, vb = _values(data, st, reg, s0, x, y)
    v = jnp.concatenate([vf, vb])  # (n, B), -inf where fixed or absent
    top, ids = lax.top_k(v.T, n_seeds)  # (B, n_seeds)
    tol = 1e-7 * (1.0 + jnp.max(jnp.abs(x), axis=(0, 1)))
    return ids.T.astype(jnp.int32), (top.T >= -tol[None]) & best.valid[None]


@functools.partial(jax.jit, static_argnums=(1,))
def seeded(data, st, s, seeds, ok):
    """The solver whose first cheap iterations take ``seeds`` (S, B) in turn (``ok``: which
    are real), then goes on as usual."""
    S = seeds.shape[0]
    bad = screens(data, st, s)
    s0 = initial_state(data, st, s, bad)
    flat = from_blocks(s0)
    W = flat.cand.shape[0]

    n_ok = jnp.sum(ok, axis=0)  # the seeds are the tightest first: the real ones lead
    g = jnp.arange(W)[:, None]

    def step(c):  # the next W seeds as the candidates of one round of cheap iterations
        i, d = c
        rows = jnp.minimum(i * W + g, S - 1)
        real = jnp.take_along_axis(ok, rows, axis=0) & (i * W + g < S)
        d = d._replace(cand=jnp.take_along_axis(seeds, rows, axis=0),
                       cval=jnp.where(real, 1.0, -jnp.inf).astype(d.cval.dtype))
        return i + 1, _inner(data, st, d)

    def more(c):  # until every live lane has been offered its seeds
        i, d = c
        return (i * W < S) & jnp.any((i * W < n_ok) & ~d.done & ~d.full)

    _, flat = lax.while_loop(more, step, (0, flat))
    flat = flat._replace(cval=jnp.full_like(flat.cval, -jnp.inf))
    return _solve(data, st, s, to_blocks(flat, s0.done.shape[0]))


def _timed(calls: dict, reps: int) -> dict:
    """Each named ``(fn, *args)`` compiled, then timed ``reps`` times, the arms alternated in
    every repetition (a shared machine's load falls on all of them): name -> (output, fastest
    call, median call)."""
    out = {k: jax.block_until_ready(f(*a)) for k, (f, *a) in calls.items()}
    times: dict = {k: [] for k in calls}
    for _ in range(reps):
        for k, (f, *a) in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            times[k].append(time.perf_counter() - t)
    return {k: (out[k], min(v), float(np.median(v))) for k, v in times.items()}


def children(problem, B: int, rng) -> tuple[np.ndarray, np.ndarray]:
    paths = graph.simple_paths(problem, max_paths=50)
    path = max(paths, key=len)
    parent = graph.path_to_assignment(problem, path)
    sw = np.flatnonzero(np.diff(parent)) + 1  # the switch times
    out = []
    while len(out) < B:
        j = rng.integers(len(sw))
        new = sw.copy()
        new[j] += rng.choice([-5, -4, -3, -2, -1, 1, 2, 3, 4, 5])
        if np.all(np.diff(np.r_[0, new, problem.n_assign]) > 0):
            out.append(graph.path_to_assignment(problem, path, new))
    return parent, np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="average")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--B", type=int, default=256)
    ap.add_argument("--seeds", type=int, default=16, help="guessed constraints fed at most")
    ap.add_argument("--reps", type=int, default=15, help="timed calls per arm, alternated")
    a = ap.parse_args()
    p = jaxlns.generate(a.family, seed=a.seed, T=a.T)
    data, st = prepare(p, BatchOptions())
    parent, kids = children(p, a.B, np.random.default_rng(0))
    s = jax.device_put(np.ascontiguousarray(kids.T.astype(np.int32)))
    sp = jax.device_put(np.ascontiguousarray(np.repeat(parent[None], a.B, 0).T.astype(np.int32)))
    pid, pok = tight_set(data, st, sp, a.seeds)
    oid, ook = tight_set(data, st, s, a.seeds)
    res = _timed({"cold": (cold, data, st, s), "parent": (seeded, data, st, s, pid, pok),
                  "oracle": (seeded, data, st, s, oid, ook)}, a.reps)
    (c_best, _), _, _ = res["cold"]
    obj = np.asarray(c_best.objective)
    ok = np.asarray(c_best.valid)
    arms = {}
    for name, ((best, nsearch), t, t_med) in res.items():
        o = np.asarray(best.objective)
        v = np.asarray(best.valid)
        both = ok & v
        arms[name] = {"call_s": t, "call_median_s": t_med, "qps": a.B / t,
                      "searches": int(nsearch),
                      "valid": int(v.sum()), "converged": int(np.asarray(best.converged).sum()),
                      "max_rel_diff_vs_cold": float(np.max(np.abs(o[both] - obj[both])
                                                           / (1 + np.abs(obj[both]))))
                      if both.any() else None,
                      "valid_where_cold_not": int((v & ~ok).sum()),
                      "steps_median": float(np.median(np.asarray(best.rounds)))}
        print(f"{name:7s} {t * 1e3:7.1f} ms (median {t_med * 1e3:.1f}; {a.B / t:6.0f} QP/s), "
              f"{int(nsearch)} searches, "
              f"{int(v.sum())} valid, median steps {arms[name]['steps_median']:.0f}, "
              f"max rel diff {arms[name]['max_rel_diff_vs_cold']}", flush=True)
    print(f"tight constraints per child at its optimum: median {np.median(np.asarray(ook).sum(0))}"
          f", of the parent's {int(np.asarray(pok)[:, 0].sum())}")
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), platform.processor())
    OUT.mkdir(exist_ok=True)
    path = OUT / f"qp_warm_T{a.T}.json"
    path.write_text(json.dumps({
        "benchmark": "qp_warm", "problem": f"{a.family}-s{a.seed}-T{a.T}", "B": a.B,
        "n_seeds": a.seeds, "reps": a.reps, "arms": arms,
        "tight_per_child_median": float(np.median(np.asarray(ook).sum(0))),
        "tight_parent": int(np.asarray(pok)[:, 0].sum()),
        "machine": {"cpu": cpu, "cores": len(os.sched_getaffinity(0))},
        "date": time.strftime("%Y-%m-%d")}, indent=1))
    print(f"-> {path}")


if __name__ == "__main__":
    main()

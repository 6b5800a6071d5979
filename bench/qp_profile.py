"""Where the time of one batched fixed-assignment QP call goes (issue 32), phase by phase.

One problem (``--family``, seed 0, ``--T``) and ``--B`` assignments (bench/qp_batch.py's: region
paths of the overlap graph, default and random switch times). Each phase of the device function
(``jaxlns.qp.batched.solver``: :func:`screens`, :func:`initial_state`, :func:`iterate`,
:func:`finish`) is jitted and timed on its own, after its compilation, fastest of ``--reps``:

* ``prepare``: the host precomputation (Riccati gains, Green's function, screens' data);
* ``screens``: the overlap, end-point and reach screens;
* ``iterations``: the dual active-set iterations with their compaction stages, split by a
  model: each stage's searches (counted by the solver itself) times the measured cost of one
  search and of one round's cheap iterations on a block of that stage's width, from the state
  the batch is in after a few rounds (a search is the LQ pass of the multipliers and the values
  of every constraint; the cheap iterations are ``inner`` Goldfarb-Idnani steps each);
* ``check``: the exact trajectory of the final multipliers, the plan check and the duality gap;
* ``host``: what ``solve_fixed_batch`` adds around the device call (padding, transfers).

Also: the Goldfarb-Idnani steps per sequence (their histogram over the batch), the active
constraints at the end, the FLOPs of a search and of a cheap step counted from the algorithm
(multiply-adds of the LQ pass, the constraint values, the rank-one updates), the achieved FLOP/s
against the machine's float64 matrix-multiply rate (``numpy`` DGEMM on all cores, the practical
peak), the bytes a search and a cheap step touch, and Clarabel's rate on a sample of the same
QPs. Writes ``bench/results/qp_profile_<family>_T<T>_B<B>.json`` (``--out`` another).

    python bench/qp_profile.py [--family average] [--T 200] [--B 4096] [--reps 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from qp_batch import assignments  # bench/ is on sys.path when run as a script

from jaxlns import envs
from jaxlns.qp.batched import solve_fixed_batch
from jaxlns.qp.batched.active_set import active_set_round, search, slot_tiers
from jaxlns.qp.batched.data import n_y
from jaxlns.qp.batched.options import BatchOptions
from jaxlns.qp.batched.prepare import prepare
from jaxlns.qp.batched.regions import gather_regions
from jaxlns.qp.batched.solver import finish, initial_state, iterate, screens, solve_jit
from jaxlns.qp.batched.stages import n_blocks, shrink_factor, stage_sizes
from jaxlns.qp.reference import build_qp, solve_built

OUT = Path(__file__).parent / "results"


def best_time(fn, reps: int) -> float:
    """Fastest of ``reps`` calls of ``fn`` (each blocks until its result is ready)."""
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return min(out)


def dgemm_rate(n: int = 2048, reps: int = 3) -> float:
    """float64 FLOP/s of numpy's matrix multiply (all cores): the practical peak."""
    a = np.random.default_rng(0).standard_normal((n, n))
    a @ a
    t = min(_timed(lambda: a @ a) for _ in range(reps))
    return 2 * n**3 / t


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def search_flops(st, m: int, K: int, n_facet_rows: int, n_box_rows: int) -> int:
    """Floating-point operations of one search per sequence, counted from the algorithm: the
    LQ pass of the multipliers (two blocked LTI filters of size nx over T steps, each a local
    pass and a carry correction; the control and terminal terms), the value of every facet row
    (``d`` multiply-adds) and bound row, and one comparison per value in the window maxima."""
    T, nx, nu = st.T, st.nx, st.nu
    lq = T * (8 * nx * nx + 8 * nx * nu + 2 * nu * nu + 2 * nx * (nx + nu))
    values = n_facet_rows * 2 * K + n_box_rows
    return int(lq + values + n_facet_rows + n_box_rows)


def step_flops(t: int, K: int) -> int:
    """Floating-point operations of one Goldfarb-Idnani step per sequence on ``t`` slots: the
    rank-one update of the t x t inverse (multiply, add, mask), the direction ``-H S_Jp``, the
    Schur column (``t`` terms of ``K x K`` products) and the ratio test."""
    return int(5 * t * t + t * (2 * K * K + 12))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", default="average")
    ap.add_argument("--T", type=int, default=200)
    ap.add_argument("--B", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--clarabel-sample", type=int, default=100)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    out = Path(a.out) if a.out else OUT / f"qp_profile_{a.family}_T{a.T}_B{a.B}.json"
    problem = envs.generate(a.family, seed=0, T=a.T)
    rng = np.random.default_rng(0)
    regions = assignments(problem, a.B, rng)
    # the phases of one device call of the shape the API runs (batches over ``chunk`` are
    # split into chunks of it)
    s = jnp.asarray(regions[: BatchOptions().chunk].T.astype(np.int32))

    t = time.perf_counter()
    data, st = prepare(problem)
    t_prepare = time.perf_counter() - t
    o = st.opts
    nb = int(s.shape[1])
    print(f"{a.family} T={a.T} B={a.B}: prepare {t_prepare:.3f} s", flush=True)

    j_screens = jax.jit(screens, static_argnums=1)
    j_init = jax.jit(initial_state, static_argnums=1)
    j_iter = jax.jit(iterate, static_argnums=1)
    j_finish = jax.jit(finish, static_argnums=1)
    t = time.perf_counter()
    bad = jax.block_until_ready(j_screens(data, st, s))
    s0 = jax.block_until_ready(j_init(data, st, s, bad))
    fin, searches = jax.block_until_ready(j_iter(data, st, s0))
    best = jax.block_until_ready(j_finish(data, st, fin, bad))
    jax.block_until_ready(solve_jit(data, st, s))
    t_compile = time.perf_counter() - t
    print(f"compiled the phases and the whole call in {t_compile:.1f} s", flush=True)

    r = a.reps
    t_screens = best_time(lambda: j_screens(data, st, s), r)
    t_init = best_time(lambda: j_init(data, st, s, bad), r)
    t_iter = best_time(lambda: j_iter(data, st, s0), r)
    t_finish = best_time(lambda: j_finish(data, st, fin, bad), r)
    t_device = best_time(lambda: solve_jit(data, st, s), r)
    solve_fixed_batch(problem, regions)
    t_api = best_time(lambda: solve_fixed_batch(problem, regions), r)

    # the model of the iterations: each stage's searches at the cost of one round there
    sizes = stage_sizes(nb, shrink_factor(o, nb))
    searches = np.asarray(searches)
    nblk0 = n_blocks(st, nb)
    blk = jax.tree_util.tree_map(lambda v: v[0], s0)  # one block of the first stage
    reg = gather_regions(data.pa, blk.asg)
    j_round = jax.jit(active_set_round, static_argnums=1)
    for _ in range(3):  # the state a few rounds in: candidates found, constraints active
        blk = j_round(data, st, reg, blk)

    def repeated(f, n):
        """n calls of f inside one jitted loop (no state copied between them); the
        multipliers are multiplied by ``1 + 0 * i`` each time, so that XLA cannot hoist a
        search (which does not change them) out of the loop."""
        def run(d, rg, b):
            def body(i, b):
                return f(d, st, rg, b._replace(lam=b.lam * (1.0 + 0.0 * i)))
            return lax.fori_loop(0, n, body, b)
        return jax.jit(run)

    def per_call(f, sub, sreg):  # (11 calls - 1 call) / 10: the dispatch and copies cancel
        one, eleven = repeated(f, 1), repeated(f, 11)
        jax.block_until_ready(one(data, sreg, sub))
        jax.block_until_ready(eleven(data, sreg, sub))
        return max(best_time(lambda: eleven(data, sreg, sub), 5)
                   - best_time(lambda: one(data, sreg, sub), 5), 0.0) / 10

    stages = []
    for size, n_search in zip(sizes, searches.tolist()):
        nblk = n_blocks(st, size)
        b = size // nblk
        sub = jax.tree_util.tree_map(lambda v, b=b: v[..., :b], blk)
        sreg = gather_regions(data.pa, sub.asg)
        t_round = per_call(active_set_round, sub, sreg)
        t_search = per_call(search, sub, sreg)
        stages.append({"batch": size, "blocks": nblk, "block_width": b, "searches": n_search,
                       "search_s": t_search, "cheap_round_s": max(t_round - t_search, 0.0),
                       "model_s": n_search * max(t_round, t_search)})
        print(f"stage B={size}: {n_search} searches of blocks of {b}, search "
              f"{1e3 * t_search:.2f} ms, cheap iterations {1e3 * (t_round - t_search):.2f} ms "
              f"a round", flush=True)
    model = sum(x["model_s"] for x in stages)
    search_s = sum(x["searches"] * x["search_s"] for x in stages)
    cheap_s = sum(x["searches"] * x["cheap_round_s"] for x in stages)

    # per-sequence counts
    steps = np.asarray(best.rounds)
    feas = np.asarray(best.valid)
    lam = np.asarray(jnp.moveaxis(fin.lam, 0, -2).reshape(fin.lam.shape[1], -1))
    active = (lam > 0).sum(axis=0)
    hist, edges = np.histogram(steps, bins=[0, 1, 5, 10, 20, 30, 40, 60, 80, 120, 1000])

    # FLOPs and bytes, counted from the algorithm
    K = data.pa.facets_A.shape[-1]
    m = data.pa.facets_b.shape[1]
    n_facet_rows = (st.T - 1 if st.n_pts == 2 else st.T) * st.n_pts * m
    n_box_rows = st.T * 2 * len(st.box)
    f_search = search_flops(st, m, K, n_facet_rows, n_box_rows)
    tiers = slot_tiers(o.k_active)
    f_step = {t: step_flops(t, K) for t in tiers}
    total_searches = int(searches.sum())
    width_searches = sum(x["searches"] * x["block_width"] for x in stages)  # sequence-searches
    # a round: one search and ``inner`` steps on (at most) the largest tier, for every lane of
    # the block (finished lanes compute too: the arrays are dense)
    flops = width_searches * (f_search + o.inner * f_step[tiers[0]])
    flops_hi = width_searches * (f_search + o.inner * f_step[tiers[-1]])
    ny = n_y(st)
    bytes_search = 8 * (st.T * ny * 4 + n_facet_rows * (2 * K + 1) + n_box_rows)
    bytes_step = {t: 8 * (3 * t * t + 8 * t) + 64 * (t * K * K + K * K) for t in tiers}
    peak = dgemm_rate()

    # Clarabel on a sample of the same QPs
    sample = regions[rng.choice(len(regions), min(a.clarabel_sample, len(regions)), False)]
    built = [build_qp(problem, row) for row in sample]
    t = time.perf_counter()
    for q in built:
        solve_built(q)
    clarabel_qps = len(built) / (time.perf_counter() - t)

    phases = {"screens": t_screens, "initial_state": t_init, "iterations": t_iter,
              "check": t_finish}
    res = {
        "command": "python bench/qp_profile.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v is not None),
        "date": datetime.date.today().isoformat(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "lscpu": _lscpu(),
                    "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
                    "xla_flags": os.environ.get("XLA_FLAGS", "")},
        "problem": {"family": a.family, "seed": 0, "T": a.T, "B": a.B, "nx": st.nx,
                    "nu": st.nu, "regions": problem.n_regions, "facets_per_region": m,
                    "safety": problem.safety, "options": dataclasses.asdict(o)},
        "prepare_s": t_prepare, "compile_s": t_compile,
        "phases_s": phases, "device_call_s": t_device, "api_call_s": t_api,
        "host_s": max(t_api - t_device, 0.0),
        "device_call_batch": nb,
        "qps": a.B / t_api, "clarabel_qps": clarabel_qps,
        "ratio": a.B / t_api / clarabel_qps,
        "iterations": {"stages": stages, "model_s": model, "search_s": search_s,
                       "cheap_s": cheap_s, "searches_total": total_searches,
                       "steps_histogram": {"edges": edges.tolist(), "counts": hist.tolist()},
                       "steps_mean": float(steps.mean()), "steps_max": int(steps.max()),
                       "active_mean": float(active.mean()), "active_max": int(active.max()),
                       "feasible": int(feas.sum()), "blocks_first_stage": nblk0},
        "flops": {"per_search": f_search, "per_step_by_tier": f_step,
                  "iterations_low": flops, "iterations_high": flops_hi,
                  "achieved_low": flops / t_iter, "achieved_high": flops_hi / t_iter,
                  "dgemm_peak": peak, "fraction_of_peak_high": flops_hi / t_iter / peak},
        "bytes": {"per_search": bytes_search, "per_step_by_tier": bytes_step,
                  "per_qp": width_searches * (bytes_search + o.inner * bytes_step[tiers[-1]])
                  / nb},
        "limit": {"searches_per_qp": width_searches / nb,
                  "at_peak_s": flops / peak,
                  "note": "the iterations' counted FLOPs at the DGEMM rate: a floor for this "
                          "algorithm's operation count on this machine"},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=float))
    tot = sum(phases.values())
    print(f"device call {t_device:.3f} s (phases {tot:.3f} s: "
          + ", ".join(f"{k} {v:.3f}" for k, v in phases.items())
          + f") for {nb}; API {t_api:.3f} s for {a.B} = {a.B / t_api:.0f} QP/s; Clarabel "
          f"{clarabel_qps:.1f} QP/s -> {a.B / t_api / clarabel_qps:.1f}x")
    print(f"iterations {t_iter:.3f} s, model {model:.3f} s (searches {search_s:.3f}, cheap "
          f"{cheap_s:.3f}); {total_searches} block searches, {width_searches / nb:.1f} "
          f"sequence-searches per QP; GI steps mean {steps.mean():.1f} max {steps.max()}; "
          f"active at the end mean {active.mean():.1f}")
    print(f"FLOP/s {flops / t_iter / 1e9:.2f}-{flops_hi / t_iter / 1e9:.2f} G against DGEMM "
          f"{peak / 1e9:.1f} G; at peak the counted operations take {flops / peak:.3f} s")
    print(f"-> {out}")


def _lscpu() -> str:
    try:
        return subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


if __name__ == "__main__":
    main()

"""How fast could ``--method policy`` be with a perfect policy? (issue 6's 10x target)

For each test problem: batched-lns (warm, certification off) runs once; its final assignment
is the *oracle*, the sequence a perfect policy would propose. Then, all warm (shapes compiled):

* ``rollout_s``: a real checkpoint's rollout of its greedy sequence alone (1 episode) and of
  the policy method's default 1 + ``--samples`` episodes — the cost of asking any policy of
  this network for its proposal;
* ``oracle_qp_s``: :func:`jaxlns.solve_fixed_batch` on the oracle alone — the least work that
  turns a proposal into a plan;
* ``oracle_method_s``: batched-lns warm-started from the oracle alone (``warm_first``, the
  policy method's path), time until its incumbent reaches batched-lns's objective;
* ``windowed_method_s``: the same from the oracle cut into the checkpoint's windows (what a
  perfect policy of that many windows can express: each window the region the oracle holds
  longest in it, as imitation's experts are), until batched-lns's objective, None if never.

Speed-up bounds, against batched-lns's own time to its final objective:
``lns / (greedy rollout + oracle QP)`` (a perfect greedy policy, evaluated once, no search) and
``lns / (rollout of 1 + samples + oracle in the method)`` (the policy method as it is, with a
perfect sample) and ``bound_windowed``, the same with the windowed oracle. Writes
``bench/results/policy_oracle.json``.

    python bench/policy_oracle.py --policy CKPT [--family average] [--T 50]
                                   [--test-seeds 0 1 ...] [--samples 256] [--windows W]
                                  [--tag X]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np
from planners import first_time_below  # bench/ is on sys.path when run as a script

import jaxlns
from jaxlns.envs import generate
from jaxlns.lns.batched import warm_up
from jaxlns.rl import family_mdp
from jaxlns.rl.imitation import expert_windows
from jaxlns.rl.policy import load_policy, sample_sequences

OUT = Path(__file__).parent / "results"


def _best_time(f, repeat=5):
    """Least wall time of ``repeat`` calls (the machine is shared and noisy)."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


def _row(p, args) -> dict:
    """One test problem's times and bounds (see the module's docstring)."""
    jaxlns.solve(p, "batched-lns", time_limit=3, certify=False)
    warm_up(p)
    lns = jaxlns.solve(p, "batched-lns", time_limit=args.time_limit, certify=False)
    target = lns.objective * (1 + 1e-6)
    t_lns = first_time_below(lns.stats["history"], target)
    oracle = np.asarray(lns.regions)
    sample_sequences(p, args.policy, 0)
    sample_sequences(p, args.policy, args.samples)
    greedy_s = _best_time(lambda: sample_sequences(p, args.policy, 0))
    full_s = _best_time(lambda: sample_sequences(p, args.policy, args.samples))
    jaxlns.solve_fixed_batch(p, oracle[None])
    qp_s = _best_time(lambda: jaxlns.solve_fixed_batch(p, oracle[None]))
    ecfg, env = family_mdp.make_env([p], int(load_policy(args.policy).meta["windows"]),
                            c_star=[1.0], solver_data=False)
    p0 = jax.tree_util.tree_map(lambda x: x[0], env)
    windowed = np.asarray(family_mdp.to_assignment(ecfg, expert_windows(ecfg, p0, oracle)))

    def via_method(start):
        hits = []
        for _ in range(3):
            m = jaxlns.solve(p, "batched-lns", time_limit=args.time_limit, certify=False,
                              warm=[start], warm_first=True)
            hits.append(first_time_below(m.stats["history"], target))
        return min(h for h in hits if h is not None) if any(hits) else None

    method_s, windowed_s = via_method(oracle), via_method(windowed)
    return dict(problem=p.name, T=args.T, lns_objective=lns.objective,
                lns_time_to_final=t_lns, rollout_greedy_s=greedy_s,
                rollout_samples_s=full_s, oracle_qp_s=qp_s, oracle_method_s=method_s,
                windowed_method_s=windowed_s,
                bound_greedy=t_lns / (greedy_s + qp_s),
                bound_method=t_lns / (full_s + method_s) if method_s else None,
                bound_windowed=t_lns / (full_s + windowed_s) if windowed_s else None)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="checkpoint whose network is timed")
    ap.add_argument("--family", default="average")
    ap.add_argument("--T", type=int, default=50)
    ap.add_argument("--test-seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--windows", type=int, default=None,
                    help="windows of the windowed oracle (default: the checkpoint's)")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    rows = []
    for seed in args.test_seeds:
        row = _row(generate(args.family, seed=seed, T=args.T), args)
        rows.append(row)
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()},
              flush=True)
    med = lambda k: float(np.median([r[k] for r in rows if r[k] is not None]))  # noqa: E731
    summary = {k: med(k) for k in ("lns_time_to_final", "rollout_greedy_s", "rollout_samples_s",
                                    "oracle_qp_s", "oracle_method_s", "windowed_method_s",
                                    "bound_greedy", "bound_method", "bound_windowed")}
    summary["bound_greedy_at_least_10x"] = f"{sum(r['bound_greedy'] >= 10 for r in rows)}/" \
                                            f"{len(rows)}"
    summary["bound_method_at_least_10x"] = (
        f"{sum((r['bound_method'] or 0) >= 10 for r in rows)}/{len(rows)}")
    summary["bound_windowed_at_least_10x"] = (
        f"{sum((r['bound_windowed'] or 0) >= 10 for r in rows)}/{len(rows)}")
    print(summary)
    OUT.mkdir(exist_ok=True)
    stem = f"policy_oracle_{args.tag}" if args.tag else "policy_oracle"
    (OUT / f"{stem}.json").write_text(json.dumps(dict(
        machine=f"{platform.machine()}, 2-core VM, JAX {__import__('jax').__version__} CPU",
        args=vars(args), summary=summary, rows=rows), indent=1))


if __name__ == "__main__":
    main()

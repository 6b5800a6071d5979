"""Learned policies side by side (issue 6): REINFORCE, PPO, TRPO and imitation, each trained on
one family, then judged on unseen seeds of it.

For every learner: a training run (``--train-time`` seconds for PPO, ``--other-time`` for the
others, set-up included; ``--problems`` training problems (16), seeds 100000+, ``--episodes``
episodes each per iteration (32)), then on each test problem
(seeds ``--test-seeds``, never trained on) at each ``--eval-T``:

* the policy alone: its greedy sequence and ``--samples`` sampled ones, solved by the batched QP
  solver; valid-plan rate (problems where the best of them is valid), the per-sample valid
  rate, the objective ratio to the best known, and the time to plan (warm: shapes compiled);
* ``--method policy``: those samples as warm starts of batched-lns (certification off), and the
  time its incumbent first reaches batched-lns's own final objective, against the time
  batched-lns (certification off, same limit, warm: its compilation finished) needs to reach
  it; a miss counts as a speed-up of 0. Beside it, the same to within 1% of that objective.

"Best known" is the best objective of every run on that problem. Writes
bench/results/policy.json, policy.md and policy_curves.png (the report's Figure 6); ``--tag X``
writes policy_X.json, policy_X.md and policy_X_curves.png instead.

    python bench/policy.py [--family average] [--T 50] [--train-time 600] [--other-time 300]
                           [--algos reinforce ppo trpo imitation] [--test-seeds 0 1 ...]
                           [--eval-T 50 100] [--time-limit 10] [--samples 256]
                           [--temperatures 1 4] [--reuse] [--quick] [--tag X]

``--reuse`` judges the checkpoints already in ``--ckpt-dir`` (their recorded training time and
learning curves) instead of training again.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
from planners import first_time_below  # bench/ is on sys.path when run as a script

import jaxlns
from jaxlns.envs import generate
from jaxlns.lns.batched import warm_up
from jaxlns.plot import plot_learning_curves, save_figure
from jaxlns.rl.learning import TrainConfig
from jaxlns.rl.policy import TEMPERATURES, sample_plans
from jaxlns.rl.train import load_checkpoint, train

HERE = Path(__file__).parent
OUT = HERE / "results"


def _speedups(rows, algo_rows, lns_key, policy_key):
    """batched-lns's time over the policy method's, per problem; a problem where the policy
    method never got there counts as a speed-up of 0 (in the median over all problems)."""
    return [r[lns_key] / x[policy_key] if x[policy_key] else 0.0
            for x, r in zip(algo_rows, rows)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="average")
    ap.add_argument("--T", type=int, default=50, help="training T")
    ap.add_argument("--train-time", type=float, default=600.0, help="PPO training seconds")
    ap.add_argument("--other-time", type=float, default=300.0, help="other learners' seconds")
    ap.add_argument("--algos", nargs="+", default=["reinforce", "ppo", "trpo", "imitation"])
    ap.add_argument("--test-seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("--eval-T", type=int, nargs="+", default=[50, 100])
    ap.add_argument("--time-limit", type=float, default=10.0)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--ckpt-dir", default="/tmp/jaxlns-bench-policy")
    ap.add_argument("--reuse", action="store_true", help="judge the checkpoints already in "
                    "--ckpt-dir (their recorded training time and curves) instead of training")
    ap.add_argument("--temperatures", type=float, nargs="+", default=list(TEMPERATURES),
                    help="sampling temperatures of the policy (samples split evenly)")
    ap.add_argument("--quick", action="store_true", help="tiny run (smoke test)")
    ap.add_argument("--tag", default="", help="suffix of the result files (policy_TAG.*)")
    ap.add_argument("--problems", type=int, default=16, help="training problems")
    ap.add_argument("--episodes", type=int, default=32,
                    help="episodes per training problem and iteration")
    args = ap.parse_args()
    if args.quick:
        args.train_time, args.other_time, args.test_seeds = 40.0, 30.0, [0, 1]
        args.eval_T, args.time_limit, args.samples = [args.T], 5.0, 64
    ck = Path(args.ckpt_dir)
    ck.mkdir(parents=True, exist_ok=True)
    OUT.mkdir(exist_ok=True)

    curves, training = {}, {}
    for algo in args.algos:
        t0 = time.perf_counter()
        limit = args.train_time if algo == "ppo" else args.other_time
        if args.reuse:
            _, meta = load_checkpoint(ck / f"{algo}.ckpt")
            seconds, its, algo_curves, best_seed = (meta["train_time_s"], meta["iterations"],
                                                     meta["curves"], meta["best_seed"])
        else:
            res = train(args.family, TrainConfig(algo=algo, episodes=args.episodes), T=args.T,
                        problems=args.problems, time_limit=limit, out=ck / f"{algo}.ckpt",
                        log=lambda m: print("  ", m, flush=True))
            seconds, its = time.perf_counter() - t0, res.meta["iterations"]
            algo_curves, best_seed = res.curves, res.best_seed
        curves[algo] = algo_curves
        last = algo_curves[best_seed][-5:]
        training[algo] = dict(seconds=seconds, iterations=its,
                              reward=float(np.mean([r["reward"] for r in last])),
                              valid=float(np.mean([r["valid"] for r in last])),
                              ratio_median=float(np.mean([r["ratio_median"] for r in last])))
        print(f"trained {algo}: {training[algo]}", flush=True)
    stem = f"policy_{args.tag}" if args.tag else "policy"
    save_figure(plot_learning_curves(curves, x="time_s"), OUT / f"{stem}_curves.png")

    rows = []
    temps = tuple(args.temperatures)
    for T in args.eval_T:
        for seed in args.test_seeds:
            p = generate(args.family, seed=seed, T=T)
            jaxlns.solve(p, "batched-lns", time_limit=3, certify=False)  # compile this shape
            # the compilation runs on in the background (Clarabel stands in meanwhile): wait
            # for it, or the "warm" baseline below is partly cold (10 s on hard T=50)
            warm_up(p)
            lns = jaxlns.solve(p, "batched-lns", time_limit=args.time_limit, certify=False)
            row = dict(problem=p.name, T=T, lns_objective=lns.objective,
                       lns_time_to_final=first_time_below(lns.stats["history"],
                                                          lns.objective * (1 + 1e-6)),
                       lns_time_to_1pct=first_time_below(lns.stats["history"],
                                                         lns.objective * 1.01),
                       lns_runtime=lns.runtime_s, algos={})
            best = lns.objective
            for algo in args.algos:
                pol = str(ck / f"{algo}.ckpt")
                sample_plans(p, pol, args.samples, temperatures=temps)  # compile
                s = sample_plans(p, pol, args.samples, seed=1, temperatures=temps)
                raw = float(np.min(s.objective))
                plan = jaxlns.solve(p, "policy", time_limit=args.time_limit, policy=pol,
                                    samples=args.samples, temperatures=temps, certify=False)
                t_hit = first_time_below(plan.stats.get("history", []),
                                         lns.objective * (1 + 1e-6))
                row["algos"][algo] = dict(
                    raw_objective=raw if np.isfinite(raw) else None,
                    raw_valid=bool(np.isfinite(raw)),
                    sample_valid_rate=float(np.mean(np.isfinite(s.objective))),
                    sample_s=s.seconds, policy_objective=plan.objective,
                    policy_runtime=plan.runtime_s, policy_time_to_lns=t_hit,
                    policy_time_to_1pct=first_time_below(plan.stats.get("history", []),
                                                         lns.objective * 1.01))
                for v in (raw, plan.objective):
                    if v is not None and np.isfinite(v):
                        best = min(best, v)
            row["best_known"] = best
            rows.append(row)
            print(p.name, T, {a: (r["raw_objective"], r["policy_objective"],
                                  round(r["sample_s"], 3), r["policy_time_to_lns"])
                              for a, r in row["algos"].items()},
                  "lns", lns.objective, row["lns_time_to_final"], flush=True)

    summary = {}
    for T in args.eval_T:
        sub = [r for r in rows if r["T"] == T]
        for algo in args.algos:
            a = [r["algos"][algo] for r in sub]
            ratios = [x["raw_objective"] / r["best_known"] for x, r in zip(a, sub)
                      if x["raw_objective"] is not None]
            pol_ratio = [x["policy_objective"] / r["best_known"] for x, r in zip(a, sub)
                         if x["policy_objective"] is not None]
            speed = _speedups(sub, a, "lns_time_to_final", "policy_time_to_lns")
            reached = [v for v in speed if v > 0]
            # supplementary: the time to a plan within 1% of batched-lns's objective
            speed1 = _speedups(sub, a, "lns_time_to_1pct", "policy_time_to_1pct")
            summary[f"{algo}@T{T}"] = dict(
                valid_plan_rate=float(np.mean([x["raw_valid"] for x in a])),
                sample_valid_rate=float(np.mean([x["sample_valid_rate"] for x in a])),
                median_ratio_policy_alone=float(np.median(ratios)) if ratios else None,
                median_ratio_policy_method=float(np.median(pol_ratio)) if pol_ratio else None,
                median_time_to_plan_s=float(np.median([x["sample_s"] for x in a])),
                reached_lns_objective=f"{sum(x['policy_time_to_lns'] is not None for x in a)}"
                                      f"/{len(a)}",
                median_speedup_to_lns_objective=float(np.median(speed)),
                median_speedup_where_reached=float(np.median(reached)) if reached else None,
                speedup_at_least_10x=f"{sum(v >= 10 for v in speed)}/{len(speed)}",
                median_speedup_to_1pct=float(np.median(speed1)),
                median_lns_time_to_final_s=float(np.median(
                    [r["lns_time_to_final"] for r in sub if r["lns_time_to_final"]])),
            )
    result = dict(machine=f"{platform.machine()} {platform.node()}, 2-core VM, JAX "
                  f"{__import__('jax').__version__} CPU", args=vars(args), training=training,
                  summary=summary, rows=rows)
    (OUT / f"{stem}.json").write_text(json.dumps(result, indent=1))
    lines = ["| learner @ T | trained (s, iters) | valid plans | valid samples | median ratio "
             "(policy alone) | median ratio (policy + batched-lns) | time to plan (s) | "
             "reached batched-lns obj. | speed-up to it (misses 0) | where reached | >= 10x | "
             "speed-up to within 1% of it |", "|---" * 12 + "|"]
    for key, s in summary.items():
        algo = key.split("@")[0]
        tr = training[algo]
        fmt = lambda v, f="{:.3f}": "—" if v is None else f.format(v)  # noqa: E731
        lines.append(f"| {key} | {tr['seconds']:.0f}, {tr['iterations']} | "
                     f"{100 * s['valid_plan_rate']:.0f}% | {100 * s['sample_valid_rate']:.0f}% | "
                     f"{fmt(s['median_ratio_policy_alone'])} | "
                     f"{fmt(s['median_ratio_policy_method'])} | "
                     f"{s['median_time_to_plan_s']:.3f} | {s['reached_lns_objective']} | "
                     f"{fmt(s['median_speedup_to_lns_objective'], '{:.2f}x')} | "
                     f"{fmt(s['median_speedup_where_reached'], '{:.2f}x')} | "
                     f"{s['speedup_at_least_10x']} | "
                     f"{fmt(s['median_speedup_to_1pct'], '{:.2f}x')} |")
    (OUT / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""``jaxlns experiment report``: the report's §4 experiments, rerun, with jaxlns's own methods
beside them.

For the average and the simple environment (seed 0 of each family — never a training seed):
Tables 1 and 2 — GAR LNS, the MIQP (SCIP here; Gurobi in the report), TRPO(n), PPO(n₁),
PPO(n₂) — plus random-lns, batched-lns and the policy method. The report counts RL budgets in
"timesteps" without defining them; here they are training iterations (each: 16 problems × 32
episodes × 10 windows in the full run), and an RL row's objective is the best of the policy's
sampled sequences (the policy alone), its runtime the training time plus the planning time.
Figures: 1 (unconstrained dynamics), 2 (environment and region graph), 4–5 (path
comparisons), 6 (learning curves). Host-side orchestration only.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

import jaxlns
from jaxlns.batch import Task, run_tasks
from jaxlns.problem import box, make_problem


@dataclasses.dataclass(frozen=True)
class Budget:
    """The budgets of one run of the experiment."""

    T: int
    miqp_time: float
    lns_time: float
    rl_T: int
    rl_problems: int
    rl_episodes: int
    trpo_iters: int
    ppo_iters: tuple[int, int]
    samples: int
    families: tuple[str, ...] = ("average", "simple")

    def expected_seconds(self) -> float:
        """A rough forecast on 2 CPU cores (measured per iteration / per method)."""
        # per iteration at 16 problems x 32 episodes, T=50 (bench/policy.py, loaded 2-core VM):
        # PPO ~2.4 s, TRPO ~5.5 s (conjugate gradient + line search over the whole batch)
        per_it = 2.4 * self.rl_problems * self.rl_episodes / 512 * self.rl_T / 50
        rl = (2.3 * self.trpo_iters + self.ppo_iters[1]) * per_it + 2 * 40.0
        solve = self.miqp_time + 3 * self.lns_time + self.lns_time + 40.0
        return len(self.families) * (rl + solve)


FULL = Budget(T=100, miqp_time=300.0, lns_time=60.0, rl_T=50, rl_problems=16, rl_episodes=32,
             trpo_iters=300, ppo_iters=(500, 1000), samples=256)
QUICK = Budget(T=30, miqp_time=10.0, lns_time=4.0, rl_T=30, rl_problems=4, rl_episodes=16,
              trpo_iters=10, ppo_iters=(16, 32), samples=64)


def run_report(out_dir: str | Path, quick: bool = False, progress: bool = False,
               log: Callable[[str], None] = print, budget: Budget | None = None,
               workers: int = 1, ray: str | bool | None = None) -> dict:
    """Run every experiment, write ``report.md``, ``report.json`` and the figures into
    ``out_dir``; returns the JSON document. ``budget`` overrides FULL / QUICK. ``workers`` /
    ``ray``: where the four method solves of each environment (MIQP, GAR LNS, random-lns,
    batched-lns) run (:func:`jaxlns.batch.run_tasks`); beside each other they share the
    cores, which their runtimes then show (1, the default: one after another, here)."""
    from jaxlns import plot
    from jaxlns.envs import generate
    from jaxlns.rl.learning import TrainConfig
    from jaxlns.rl.policy import sample_plans
    from jaxlns.rl.train import train

    cfg = budget or (QUICK if quick else FULL)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    log(f"experiment report ({'quick' if quick else 'full'}): expected about "
        f"{cfg.expected_seconds() / 60:.0f} min on 2 CPU cores; writing to {out}")
    steps = ["figure 1"] + [f"{f}: {s}" for f in cfg.families for s in
                            ("figure 2", "MIQP", "GAR LNS", "random-lns", "batched-lns",
                             "TRPO", "PPO", "policies")] + ["figures 4-6"]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(steps), desc="experiment", unit="step", leave=False)

    def done(name):
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)
        log(f"  [{time.perf_counter() - t_start:6.0f} s] {name}")

    doc: dict = {"mode": "quick" if quick else "full", "budgets": dataclasses.asdict(cfg),
                 "tables": {}, "figures": {}}
    # Figure 1: the unconstrained dynamics (one region holding everything, no bounds)
    p0 = generate("average", seed=0, T=cfg.T)
    free = make_problem([box(-1e3, -1e3, 1e3, 1e3)], p0.x0, p0.xf, T=cfg.T, dt=p0.dt, A=p0.A,
                        B=p0.B, R=p0.R, name="unconstrained")
    qp = jaxlns.solve(free, "qp")
    f1 = out / "fig1_unconstrained.png"
    plot.save_figure(plot.plot_trajectory(free, qp, title="Figure 1: unconstrained dynamics "
                                          f"(objective {qp.objective:.4g})"), f1)
    doc["figures"]["1"] = f1.name
    done("figure 1")
    curves, plans_of = {}, {}
    try:
        for fam in cfg.families:
            p = generate(fam, seed=0, T=cfg.T)
            f2 = out / f"fig2_environment_{fam}.png"
            plot.save_figure(plot.plot_environment(p), f2)
            doc["figures"][f"2-{fam}"] = f2.name
            done(f"{fam}: figure 2")
            rows, plans = [], {}

            def add(name, plan, train_s=0.0, plan_s=None, rows=rows, plans=plans):
                plan_s = plan.runtime_s if plan_s is None else plan_s
                rows.append(dict(method=name, status=plan.status, objective=plan.objective,
                                 lower_bound=plan.lower_bound, gap=plan.gap,
                                 train_s=train_s, plan_s=plan_s, runtime_s=train_s + plan_s))
                plans[name] = plan

            solves = {"MIQP (SCIP)": ("miqp", cfg.miqp_time, "MIQP"),
                      "GAR LNS": ("gar-lns", cfg.lns_time, "GAR LNS"),
                      "random-lns": ("random-lns", cfg.lns_time, "random-lns"),
                      "batched-lns": ("batched-lns", cfg.lns_time, "batched-lns")}
            steps_of = [f"{fam}: {step}" for _, _, step in solves.values()]
            got = run_tasks([Task(p, m, t) for m, t, _ in solves.values()], workers=workers,
                            ray=ray, on_result=lambda i, _, s=steps_of: done(s[i]))
            for name, plan in zip(solves, got):
                add(name, plan)
            ck = {}
            for algo, iters in (("trpo", (cfg.trpo_iters,)), ("ppo", cfg.ppo_iters)):
                snaps = {k: out / f"policy_{fam}_{algo}{k}.ckpt" for k in iters}
                res = train(fam, TrainConfig(algo=algo, episodes=cfg.rl_episodes),
                            T=cfg.rl_T, problems=cfg.rl_problems, steps=max(iters),
                            snapshots=snaps)
                curves[f"{algo.upper()} ({fam})"] = [res.curves[res.best_seed]]
                for k in iters:
                    row = next(r for r in res.curves[res.best_seed] if r["iteration"] >= k)
                    ck[f"{algo.upper()}({k})"] = (snaps[k], row["time_s"])
                done(f"{fam}: {algo.upper()}")
            for name, (path, train_s) in ck.items():
                s = sample_plans(p, str(path), cfg.samples)  # compiles this shape
                s = sample_plans(p, str(path), cfg.samples, seed=1)
                j = int(np.argmin(s.objective))
                if np.isfinite(s.objective[j]):
                    plan = jaxlns.solve(p, "qp", regions=s.regions[j])
                else:
                    plan = jaxlns.Plan.empty("policy", "no_solution")
                add(name, plan.replace(method=name), train_s=train_s, plan_s=s.seconds)
            best_ppo = ck[f"PPO({cfg.ppo_iters[1]})"]
            add(f"policy (PPO({cfg.ppo_iters[1]}) + batched-lns)",
                jaxlns.solve(p, "policy", time_limit=cfg.lns_time, policy=str(best_ppo[0]),
                             samples=cfg.samples), train_s=best_ppo[1])
            done(f"{fam}: policies")
            best = min((r["objective"] for r in rows if r["objective"] is not None),
                       default=None)
            for r in rows:
                r["ratio"] = None if r["objective"] is None or not best else r["objective"] / best
            doc["tables"][fam] = dict(problem=p.name, T=p.T, best_known=best, rows=rows)
            plans_of[fam] = (p, plans)
        for k, fam in (("4", "average"), ("5", "simple")):
            if fam not in plans_of:
                continue
            p, plans = plans_of[fam]
            keep = ["MIQP (SCIP)", "GAR LNS", "batched-lns", f"PPO({cfg.ppo_iters[1]})"]
            shown = [plans[n] for n in keep if n in plans and plans[n].x is not None]
            labels = [f"{n} ({plans[n].objective:.4g})" for n in keep
                      if n in plans and plans[n].x is not None]
            fk = out / f"fig{k}_paths_{fam}.png"
            plot.save_figure(plot.plot_problem(p, shown, labels=labels, show_graph=False), fk)
            doc["figures"][k] = fk.name
        f6 = out / "fig6_learning_curves.png"
        plot.save_figure(plot.plot_learning_curves(curves, x="iteration"), f6)
        doc["figures"]["6"] = f6.name
        done("figures 4-6")
    finally:
        if bar is not None:
            bar.close()

    import jax

    doc["machine"] = f"{platform.machine()}, {jax.device_count()} JAX device(s) " \
                     f"({jax.devices()[0].platform}), JAX {jax.__version__}"
    doc["seconds"] = time.perf_counter() - t_start
    (out / "report.json").write_text(json.dumps(doc, indent=1))
    (out / "report.md").write_text(markdown(doc))
    return doc


def _fmt(v, f="{:.6g}"):
    return "—" if v is None else f.format(v)


def markdown(doc: dict) -> str:
    lines = [f"# jaxlns experiment report ({doc['mode']})", "",
             f"Machine: {doc.get('machine', '?')}; total {doc.get('seconds', 0):.0f} s. "
             "RL rows: the best of the policy's sampled sequences (the policy alone); runtime "
             "= training + planning. Ratio: objective / best of the table.", ""]
    for k, (fam, t) in enumerate(doc["tables"].items(), 1):
        lines += [f"## Table {k}: {fam} environment ({t['problem']}, T={t['T']})", "",
                  "| method | status | objective | ratio | lower bound | runtime (s) | "
                  "training (s) | planning (s) |", "|---" * 8 + "|"]
        for r in t["rows"]:
            lines.append(f"| {r['method']} | {r['status']} | {_fmt(r['objective'])} | "
                         f"{_fmt(r['ratio'], '{:.3f}')} | {_fmt(r['lower_bound'])} | "
                         f"{r['runtime_s']:.2f} | {r['train_s']:.1f} | {r['plan_s']:.2f} |")
        lines.append("")
    lines += ["## Figures", ""] + [f"- Figure {k}: ![{k}]({v})" for k, v in
                                   doc["figures"].items()]
    return "\n".join(lines) + "\n"

"""`jaxlns experiment report` with a tiny budget: every table row and figure is there, the
ratios are against the table's best, the RL rows are plans the checker accepts."""

from __future__ import annotations

import json

import numpy as np

import jaxlns
from jaxlns.experiment import Budget, markdown, run_report

TINY = Budget(T=20, miqp_time=2.0, lns_time=1.5, rl_T=20, rl_problems=2, rl_episodes=4,
              trpo_iters=2, ppo_iters=(2, 4), samples=8, families=("simple",))


def test_report_tables_and_figures(tmp_path):
    doc = run_report(tmp_path, budget=TINY, log=lambda m: None)
    t = doc["tables"]["simple"]
    names = [r["method"] for r in t["rows"]]
    assert names == ["MIQP (SCIP)", "GAR LNS", "random-lns", "batched-lns", "TRPO(2)", "PPO(2)",
                     "PPO(4)", "policy (PPO(4) + batched-lns)"]
    objs = [r["objective"] for r in t["rows"] if r["objective"] is not None]
    assert t["best_known"] == min(objs)
    for r in t["rows"]:
        if r["objective"] is not None:
            assert r["ratio"] >= 1 - 1e-12
            assert np.isclose(r["runtime_s"], r["train_s"] + r["plan_s"])
        if r["method"].startswith(("TRPO", "PPO")):
            assert r["train_s"] > 0
    # a proven lower bound never exceeds any valid plan of the table
    lbs = [r["lower_bound"] for r in t["rows"] if r["lower_bound"] is not None]
    assert all(lb <= min(objs) * (1 + 1e-6) for lb in lbs)
    for name in doc["figures"].values():
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(doc["figures"]) == {"1", "2-simple", "5", "6"}
    md = (tmp_path / "report.md").read_text()
    assert md == markdown(json.loads((tmp_path / "report.json").read_text()))
    assert "| PPO(4) |" in md and "Table 1: simple" in md
    # the policy checkpoint the table used gives plans that the SPEC checker accepts
    p = jaxlns.generate("simple", seed=0, T=TINY.T)
    plan = jaxlns.solve(p, "policy", policy=str(tmp_path / "policy_simple_ppo4.ckpt"),
                        time_limit=5, samples=8, refine=False)
    assert plan.status == "feasible" and jaxlns.check_plan(p, plan).valid

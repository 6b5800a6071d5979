"""One map, many queries: do map policies answer new start/goal queries sooner than batched-lns?

For each map: rest-to-rest training queries labelled by warm batched-lns (certification off)
for ``--label-s`` seconds, as ``jaxlns train --map`` labels them (``label_map``); on those
labels an imitation policy (``--imitation-s``) and PPO fine-tuned from it (``--ppo-s``); the
labels also form the strategy library of the k-nearest-neighbour baseline (no learning: a query
is answered with the assignments of the training queries nearest to it by start/goal distance,
all solved in one batched call, the best valid kept). Then unseen queries (seed 0), everything warm:

* ``reference``: batched-lns (``certify=False``, ``--ref-limit`` s) converged objective and
  the time its incumbent first reached it; the policy limit is ``max(10 ms, median / 10)``;
* at that limit: the imitation policy and PPO (``jaxlns.solve(q, "policy", policy=pol,
  time_limit=limit, certify=False)``: the map policy's fast path, its first batch the merge of
  its strategy library's candidates and its beam search's, or the library's alone when the
  limit leaves no time for the beam; per method the count of answers from each source), the
  standalone library baseline (``library``), the policy's library candidates alone (the same
  nearest strategies retimed to the query, ``library-retimed``), and batched-lns itself; and
  batched-lns at 0.2 s;
* per method: how many plans pass ``jaxlns.check_plan`` (every returned plan must), the
  objective ratio to the reference, the fraction within 1% / 5%, the wall time of each call.

Writes ``bench/results/policy_map.json``, a figure of one map with 20 queries' planned paths
(``policy_map_paths.png``) and the histogram of the ratios (``policy_map_ratios.png``).

A map ``scen:<name>`` is a Moving AI map decomposed by ``jaxlns.maps.import_map``, its unseen
queries its ``.scen`` file's scenarios (``--test`` of them, spread over the file).

    python bench/policy_map.py [--maps average-T50 hard-T50 hard-T100 narrow-T50
                                scen:random-32-32-10]
                               [--test 100] [--label-s 350] [--imitation-s 90] [--ppo-s 120]
                               [--figures-only]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from planners import first_time_below  # bench/ is on sys.path when run as a script

import jaxlns
from jaxlns.lns.batched import warm_up
from jaxlns.problem import box, make_problem
from jaxlns.rl.learning import TrainConfig
from jaxlns.rl.map import dim, sample_queries
from jaxlns.rl.map_train import label_map, train_map
from jaxlns.rl.networks import NetConfig

OUT = Path(__file__).parent / "results"


def narrow(T: int = 50) -> jaxlns.Problem:
    """Two rooms of two halves each, joined by two corridors 0.4 wide and one 1.0 wide along
    the bottom: three routes between the rooms, the short ones through narrow passages."""
    regions = [box(0, 0, 4, 5.5), box(0, 4.5, 4, 10), box(6, 0, 10, 5.5), box(6, 4.5, 10, 10),
               box(3.5, 2.8, 6.5, 3.2), box(3.5, 7.8, 6.5, 8.2), box(3.5, 0, 6.5, 1.0)]
    return make_problem(regions, x0=[1, 1, 0, 0], xf=[9, 9, 0, 0], T=T, dt=20 / (T - 1),
                        u_max=20.0, v_max=10.0, name=f"narrow-T{T}")


#: where ``scen:<map>`` specs find their Moving AI map and scenarios
MAPS_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps"


def map_of(spec: str) -> jaxlns.Problem:
    """A map spec: ``<family>-T<T>`` (a generated problem's map), ``narrow-T<T>``, or
    ``scen:<moving ai map>`` (the decomposed map, its queries' T and horizon from its long
    queries, as ``jaxlns train --map MAP.json`` sets them)."""
    if spec.startswith("scen:"):
        from jaxlns.maps import import_map
        from jaxlns.maps.query import template

        return template(import_map(MAPS_DIR / f"{spec[5:]}.map"))
    name, t = spec.rsplit("-T", 1)
    if name == "narrow":
        return narrow(int(t))
    return jaxlns.generate(name, seed=0, T=int(t))


def library(pol, labels, q, limit: float, finish: float = 0.002, retimed: bool = False):
    """The k-nearest-neighbour strategy library: the assignments of the training queries
    nearest to ``q`` (start/goal distance), k the largest batch fitted to ``limit``, one
    batched call; the best valid, or None. ``retimed``: the policy's library candidates
    instead (the same strategies with their switch times moved to ``q``, ``MapPolicy.
    nearest``), as the fast path uses them."""
    t0 = time.perf_counter()
    d = dim(q)
    k = pol.solver.fit(limit - finish) or pol.solver.ladder[0]
    if retimed:
        cands = list(pol.nearest(q, k))
    else:
        feats = np.array([np.r_[lab.query.x0[:d], lab.query.xf[:d]] for lab in labels])
        me = np.r_[q.x0[:d], q.xf[:d]]
        near = np.argsort(np.linalg.norm(feats - me, axis=1))
        seen, cands = set(), []
        for j in near:
            key = labels[j].regions.astype(np.int16).tobytes()
            if key not in seen:
                seen.add(key)
                cands.append(labels[j].regions)
            if len(cands) == k:
                break
    cands = np.array(cands + [cands[-1]] * (k - len(cands)))
    obj, x, u = pol.solver.solve(q.x0, q.xf, cands)
    j = int(np.argmin(obj))
    wall = time.perf_counter() - t0
    if not np.isfinite(obj[j]):
        return None, wall
    plan = jaxlns.Plan.found("library", float(obj[j]), cands[j], x[..., j], u[..., j],
                             problem=q.name or "")
    return plan, wall


def test_queries(spec: str, p: jaxlns.Problem, n: int) -> list[jaxlns.Problem]:
    """The unseen queries: ``n`` of the map's Moving AI scenarios spread over the file
    (``scen:`` specs, with the map's T and horizon), else ``n`` sampled ones (seed 0)."""
    if not spec.startswith("scen:"):
        return sample_queries(p, n, seed=0, prefix=spec)
    from jaxlns.maps import import_map, read_scen
    from jaxlns.maps.query import cell_centre
    from jaxlns.rl.map import query, rest_state

    name = spec[5:]
    m = import_map(MAPS_DIR / f"{name}.map")
    scen = [s for f in sorted(MAPS_DIR.glob(f"{name}-*.scen")) for s in read_scen(f)]
    pick = [scen[i] for i in np.linspace(0, len(scen) - 1, n).round().astype(int)]
    # the map's own problem with each scenario's ends: the policy's map, bit for bit
    return [query(p, rest_state(p, cell_centre(m, s.start, s.height)),
                  rest_state(p, cell_centre(m, s.goal, s.height)), name=f"{name}-{s.line}")
            for s in pick]


def summarise(ratios: list, valid: list, walls: list) -> dict:
    r = np.array([np.inf if v is None else v for v in ratios])
    return {"n": len(r), "answered": int(np.isfinite(r).sum()),
            "invalid_returned": int(sum(not v for v in valid)),
            "within_1pct": float(np.mean(r <= 1.01)), "within_5pct": float(np.mean(r <= 1.05)),
            "better_than_reference": float(np.mean(r < 1 - 1e-6)),
            "ratio_median": float(np.median(r)) if len(r) else None,
            "wall_s_median": float(np.median(walls)), "wall_s_max": float(np.max(walls))}


def run_map(spec: str, args, ckdir: Path) -> dict:
    p = map_of(spec)
    t_map = time.perf_counter()
    print(f"== {spec}: {p.n_regions} regions, T={p.T}", flush=True)
    warm_up(p)
    jaxlns.solve(p, "batched-lns", time_limit=2, certify=False)
    labels, label_s = label_map(p, args.label_s, label_time=args.label_time)
    print(f"  {len(labels)} labels in {label_s:.0f} s", flush=True)
    net = NetConfig(hidden=args.hidden, layers=2)
    res_im = train_map(p, TrainConfig(algo="imitation", lr=3e-3, net=net),
                       time_limit=args.imitation_s, labels=labels, batch=64,
                       out=ckdir / f"{spec}-imitation.ckpt")
    res_ppo = train_map(p, TrainConfig(algo="ppo", lr=1e-3, episodes=8, net=net),
                        time_limit=args.ppo_s, labels=labels, batch=32,
                        init={"params": res_im.params, "norm": res_im.norm},
                        out=ckdir / f"{spec}-ppo.ckpt")
    train_s = time.perf_counter() - t_map
    pols = {name: jaxlns.rl.load_policy(str(ckdir / f"{spec}-{name}.ckpt"))
            for name in ("imitation", "ppo")}
    for pol in pols.values():
        jaxlns.compile(p, policy=pol)
    tests = test_queries(spec, p, args.test)
    ref, t_conv = [], []
    for q in tests:
        pl = jaxlns.solve(q, "batched-lns", time_limit=args.ref_limit, certify=False)
        ref.append(pl)
        t_conv.append(first_time_below(pl.stats.get("history", []), pl.objective * (1 + 1e-6))
                      if pl.objective is not None else None)
    med = float(np.median([t for t in t_conv if t is not None]))
    limit = max(0.01, med / 10)
    print(f"  batched-lns converges in a median {med:.3f} s; policy limit {limit * 1e3:.0f} ms",
          flush=True)
    rows: dict[str, dict] = {m: {"ratio": [], "valid": [], "wall": []}
                             for m in ("imitation", "ppo", "library", "library-retimed",
                                       "batched-lns", "batched-lns-0.2s")}
    paths = []
    for i, (q, r) in enumerate(zip(tests, ref)):
        for m in rows:
            t0 = time.perf_counter()
            if m in pols:
                pl = jaxlns.solve(q, "policy", policy=pols[m], time_limit=limit, certify=False)
                wall = time.perf_counter() - t0
            elif m.startswith("library"):
                pl, wall = library(pols["imitation"], labels, q, limit,
                                   retimed=m.endswith("retimed"))
            else:
                pl = jaxlns.solve(q, "batched-lns", certify=False,
                                  time_limit=0.2 if m.endswith("0.2s") else limit)
                wall = time.perf_counter() - t0
            ok = pl is not None and pl.objective is not None
            valid = (not ok) or jaxlns.check_plan(q, pl).valid
            rows[m]["ratio"].append(pl.objective / r.objective if ok and valid else None)
            rows[m]["valid"].append(bool(valid))
            rows[m]["wall"].append(wall)
            if not ok and pl is not None:
                why = pl.stats.get("reason", pl.status)
                rows[m].setdefault("unanswered", {}).setdefault(why, 0)
                rows[m]["unanswered"][why] += 1
            if ok and valid and pl.stats.get("map_policy"):
                src = str(pl.stats.get("source"))
                rows[m].setdefault("source", {}).setdefault(src, 0)
                rows[m]["source"][src] += 1
                rows[m].setdefault("beam_skipped", 0)
                rows[m]["beam_skipped"] += bool(pl.stats.get("beam_skipped"))
            if m == "ppo" and i < 20 and ok:
                paths.append(np.asarray(pl.x)[:, : dim(q)].tolist())
    out = {"map": spec, "regions": p.n_regions, "T": p.T, "labels": len(labels),
           "label_s": round(label_s, 1), "train_s_total": round(train_s, 1),
           "imitation": {"iterations": res_im.meta["iterations"],
                         "train_s": round(res_im.meta["train_time_s"], 1)},
           "ppo": {"iterations": res_ppo.meta["iterations"],
                   "train_s": round(res_ppo.meta["train_time_s"], 1)},
           "reference_converge_s_median": med, "policy_limit_s": limit,
           "reference_converge_s": t_conv,
           "methods": {m: dict(summarise(v["ratio"], v["valid"], v["wall"]), ratios=v["ratio"],
                               unanswered=v.get("unanswered", {}),
                               **({"source": v.get("source", {}),
                                   "beam_skipped": v.get("beam_skipped", 0)}
                                  if m in pols else {}))
                       for m, v in rows.items()},
           "paths_ppo": paths,
           "queries": [[q.x0.tolist(), q.xf.tolist()] for q in tests]}
    for m, s in out["methods"].items():
        print(f"  {m:17s} answered {s['answered']}/{s['n']} within 1% {s['within_1pct']:.0%} "
              f"5% {s['within_5pct']:.0%} median ratio {s['ratio_median']:.4f} wall "
              f"{s['wall_s_median'] * 1e3:.1f} ms"
              + (f" from {s['source']}" if s.get("source") else ""), flush=True)
    return out


def figures(results: list[dict], tag: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxlns.graph import region_vertices
    from jaxlns.plot import save_figure

    res = max(results, key=lambda r: len(r["paths_ppo"]))  # the map with the most paths
    p = map_of(res["map"])
    fig, ax = plt.subplots(figsize=(6, 6))
    for r in p.regions:
        v = region_vertices(r)
        c = v.mean(axis=0)
        v = v[np.argsort(np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]))]
        ax.fill(v[:, 0], v[:, 1], alpha=0.15, color="tab:blue", lw=0.5, ec="tab:blue")
    for x in res["paths_ppo"]:
        x = np.array(x)
        ax.plot(x[:, 0], x[:, 1], lw=1)
        ax.plot(x[0, 0], x[0, 1], "go", ms=3)
        ax.plot(x[-1, 0], x[-1, 1], "rs", ms=3)
    ax.set_aspect("equal")
    ax.set_title(f"{res['map']}: {len(res['paths_ppo'])} unseen queries, PPO policy at "
                 f"{res['policy_limit_s'] * 1e3:.0f} ms")
    save_figure(fig, OUT / f"policy_map_paths{tag}.png")
    fig, axes = plt.subplots(1, len(results), figsize=(4.5 * len(results), 3.5), squeeze=False)
    for ax, res in zip(axes[0], results):
        for m in ("imitation", "ppo", "library", "library-retimed", "batched-lns"):
            r = np.array([v for v in res["methods"][m]["ratios"] if v is not None])
            ax.hist(np.clip(r, 0.95, 1.3), bins=np.linspace(0.95, 1.3, 36), histtype="step",
                    label=m)
        for tol in (1.01, 1.05):  # the targets' tolerances
            ax.axvline(tol, color="0.6", ls=":", lw=1)
        ax.set_title(f"{res['map']} at {res['policy_limit_s'] * 1e3:.0f} ms")
        ax.set_xlabel("objective / batched-lns converged (clipped to 1.3)")
    axes[0][0].legend(fontsize=7)
    save_figure(fig, OUT / f"policy_map_ratios{tag}.png")


def record(name: str, args, t0: float, results: list) -> dict:
    """The results file's document: the benchmark, when, on what machine, its arguments and
    wall time (since ``t0``), and the per-map ``results``."""
    return {"benchmark": name, "date": datetime.datetime.now(datetime.timezone.utc)
            .strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{platform.machine()} {os.cpu_count()} CPUs "
                       f"({platform.processor() or '?'}); load average at the end "
                       f"{os.getloadavg()[0]:.1f}",
            "jax": __import__("jax").__version__, "args": vars(args),
            "wall_s": round(time.perf_counter() - t0, 1), "maps": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+",
                    default=["average-T50", "hard-T50", "hard-T100", "narrow-T50"])
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--label-s", type=float, default=350.0)
    ap.add_argument("--label-time", type=float, default=None,
                    help="batched-lns seconds per label (default: jaxlns train --map's)")
    ap.add_argument("--imitation-s", type=float, default=90.0)
    ap.add_argument("--ppo-s", type=float, default=120.0)
    ap.add_argument("--ref-limit", type=float, default=3.0)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--tag", default="")
    ap.add_argument("--ckpt-dir", default="/tmp/policy_map")
    ap.add_argument("--figures-only", action="store_true", help="redraw the figures from the "
                    "results JSON")
    args = ap.parse_args()
    tag = f"_{args.tag}" if args.tag else ""
    if args.figures_only:
        figures(json.loads((OUT / f"policy_map{tag}.json").read_text())["maps"], tag)
        return
    ckdir = Path(args.ckpt_dir)
    ckdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = [run_map(s, args, ckdir) for s in args.maps]
    doc = record("policy_map", args, t0, results)
    (OUT / f"policy_map{tag}.json").write_text(json.dumps(doc, indent=1) + "\n")
    figures(results, tag)
    print(f"wrote {OUT / f'policy_map{tag}.json'} in {doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()

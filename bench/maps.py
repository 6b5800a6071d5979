"""Planning on public maps: regions, decomposition time, first plans cold and warm, the
objective after 1, 5 and 20 s against the best known, path length against the grid's octile
optimum, the bound's gap, memory.

    python bench/maps.py [--maps room-32-32-4 ...] [--queries 6] [--time-limit 20]
                         [--reference 60] [--cold 3] [--maps-dir ../shared/maps]

Each map runs in its own process (its peak memory is that process's): the map is imported
(``jaxlns.maps.import_map``, timed), ``--queries`` start/goal queries are drawn (the
``.scen`` file's where the map has one, spread over its buckets; else seeded pairs of free
cells at least 40% of the map's size apart), each solved by batched-lns in that process
("warm": the batched solver's shape compiled first where it is used, the compilation timed
apart) for ``--time-limit`` seconds and again for ``--reference`` seconds (the best known is
the better of the two). ``--cold`` of the queries are also solved by a fresh ``jaxlns``
process: its first plan's time counts from the process's launch. Every plan is checked by
``jaxlns check``'s rule and by the grid (``jaxlns.maps.check.grid_clearance``).

Writes bench/results/maps.json and maps.md and the figure docs/figures/map_<map>.png of each
map's first query.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
ROOT = HERE.parent
OUT = HERE / "results"
#: the maps of issue 28's table and their robot radii (map units)
MAPS = {
    "room-32-32-4": ("room-32-32-4.map", 0.0),
    "maze-32-32-2": ("maze-32-32-2.map", 0.0),
    "random-32-32-10": ("random-32-32-10.map", 0.0),
    "den312d": ("den312d.map", 0.0),
    "warehouse-10-20-10-2-1": ("warehouse-10-20-10-2-1.map", 0.0),
    "maze-128-128-2": ("maze-128-128-2.map", 0.0),
    "depot": ("depot.yaml", 0.2),
    "turtlebot3_world": ("turtlebot3_world.yaml", 0.1),
}
SCEN = {"random-32-32-10": "random-32-32-10-random-1.scen"}


def machine() -> str:
    import jax
    from batch import machine as cpu  # bench/batch.py: the CPU's model name

    return f"{cpu()}, JAX {jax.__version__} on CPU"


def _queries(m, name: str, n: int, maps_dir: Path, seed: int = 0):
    """``[(problem, octile length in map units or None)]``."""
    from jaxlns.maps import query, read_scen, scen_problems
    from jaxlns.maps.check import octile_length

    out = []
    if name in SCEN:
        scen = read_scen(maps_dir / SCEN[name])
        pick = np.linspace(0, len(scen) - 1, n).round().astype(int)
        for s, p in scen_problems(m, [scen[i] for i in pick], skip_blocked=True):
            if p is not None:
                out.append((p, s.optimal * m.grid.resolution))
        return out
    free = m.eroded()
    cells = np.argwhere(free)
    rng = np.random.default_rng(seed)
    ext = cells.max(axis=0) - cells.min(axis=0) + 1
    size = max(ext)  # the free space's extent (a map may hold it in a corner)
    tries = 0
    while len(out) < n and tries < 10_000:
        tries += 1
        a, b = cells[rng.integers(len(cells), size=2)]
        if np.linalg.norm(a - b) < 0.4 * size:
            continue
        from jaxlns.maps.formats import to_world

        pa = to_world((a + 0.5) * m.grid.resolution, m.grid.origin)
        pb = to_world((b + 0.5) * m.grid.resolution, m.grid.origin)
        p = query(m, pa, pb, name=f"{name}-q{len(out)}")
        if p.extra.get("route", {}).get("regions", 0) > p.n_assign:
            continue
        octile = octile_length(free, a, b) * m.grid.resolution
        if np.isfinite(octile):
            out.append((p, octile))
    return out


def seeded_queries(name: str, maps_dir: str, ks) -> list:
    """The problems of queries ``ks`` (indices) of map ``name`` (:data:`MAPS`), as this
    benchmark draws them (bench/box_ipm.py and bench/windows.py measure on the same)."""
    from jaxlns.maps import import_map

    file, radius = MAPS[name]
    m = import_map(Path(maps_dir) / file, robot_radius=radius)
    qs = _queries(m, name, max(ks) + 1, Path(maps_dir))
    return [qs[k][0] for k in ks]


def _at(history, t: float) -> float:
    """The incumbent's objective at ``t`` seconds (inf before the first)."""
    v = np.inf
    for s, o in history:
        if s <= t:
            v = min(v, o)
    return v


def _plus(a: float, b: float | None) -> float | None:
    return None if b is None else a + b


def _first_within(history, target: float) -> float | None:
    for s, o in sorted(history):
        if o <= target:
            return float(s)
    return None


def one_map(name: str, args) -> dict:
    import jaxlns
    from jaxlns.lns.batched import warm_up
    from jaxlns.maps import import_map
    from jaxlns.maps.check import grid_clearance, path_length
    from jaxlns.plan import check_plan

    maps_dir = Path(args.maps_dir)
    file, radius = MAPS[name]
    t0 = time.perf_counter()
    m = import_map(maps_dir / file, robot_radius=radius)
    decompose_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    from jaxlns.graph import overlap_matrix

    qs = _queries(m, name, args.queries, maps_dir)
    overlap_matrix(qs[0][0])
    graph_s = time.perf_counter() - t0
    eroded = m.eroded()
    rows = []
    for k, (p, octile) in enumerate(qs):
        # the evaluator of the search compiled first (the batched solver, or on a long route
        # of a box map the interior-point solver); none for Clarabel alone
        t = time.perf_counter()
        compile_s = time.perf_counter() - t if warm_up(p, timeout=900) else None
        runs = {}
        for tl in (args.time_limit, args.reference):
            plan = jaxlns.solve(p, time_limit=tl, seed=0)
            ok = plan.status in ("optimal", "feasible") and check_plan(p, plan).valid
            clear = grid_clearance(m, plan.x, eroded=eroded) if plan.x is not None else None
            runs[tl] = {"status": plan.status, "objective": plan.objective, "valid": ok,
                        "grid_clear": None if clear is None else clear.clear,
                        "grid_blocked_share": None if clear is None else clear.share,
                        "history": plan.stats.get("history") or [],
                        "lower_bound": plan.lower_bound,
                        "lower_bound_source": plan.stats.get("lower_bound_source"),
                        "runtime_s": plan.runtime_s,
                        "path_length": None if plan.x is None else path_length(plan.x),
                        "evaluator": plan.stats.get("evaluator"),
                        "miqp": (plan.stats.get("miqp") or {}).get("status")}
            if k == 0 and tl == args.time_limit:
                _figure(p, plan, name)
        short, ref = runs[args.time_limit], runs[args.reference]
        objs = [r["objective"] for r in (short, ref) if r["objective"] is not None]
        best = min(objs) if objs else None
        h = short["history"]
        row = {"query": p.name, "T": p.T, "route_regions": p.extra["route"]["regions"],
               "evaluator": short["evaluator"], "compile_s": compile_s,
               "valid": short["valid"] and (ref["valid"] or ref["objective"] is None),
               "grid_clear": bool(short["grid_clear"]) and ref["grid_clear"] is not False,
               "first_s": h[0][0] if h else None, "best": best,
               "octile": octile, "path_length": short["path_length"],
               "lower_bound": short["lower_bound"], "short": short, "reference": ref}
        for t in (1, 5, args.time_limit):
            v = _at(h, t)
            row[f"ratio_{t:g}s"] = (v / best) if best and np.isfinite(v) else None
        final = short["objective"]
        row["to_1pct_s"] = _first_within(h, 1.01 * best) if best else None
        row["to_1pct_converged_s"] = _first_within(h, 1.01 * final) if final else None
        row["gap"] = (final - short["lower_bound"]) / final if final and \
            short["lower_bound"] is not None else None
        rows.append(row)
        print(f"{name} {p.name}: T={p.T}, route {row['route_regions']} regions, first "
              f"{row['first_s']}, ratio@20 {row[f'ratio_{args.time_limit:g}s']}", flush=True)
    cold = _cold(qs[: args.cold], args)
    return {"map": name, "commit": _commit(), "source": file, "robot_radius": radius,
            "regions": m.n_regions,
            "decompose_s": decompose_s, "graph_s": graph_s, "stats": m.stats,
            "queries": rows, "cold": cold,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _commit() -> str | None:
    """The git commit the benchmark ran at (with ``+`` when the tree had changes)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True, timeout=10).stdout
        return head + ("+" if dirty.strip() else "") if head else None
    except (OSError, subprocess.SubprocessError):
        return None


def _cold(qs, args) -> list[dict]:
    """Each problem solved by a fresh process (the CLI's own cache of compiled shapes left as
    it is): the first plan's time from the launch, and the time to within 1% of the run's own
    final objective."""
    out = []
    with tempfile.TemporaryDirectory() as d:
        for p, _ in qs:
            from jaxlns.problem import save_problem

            f = Path(d) / f"{p.name}.json"
            save_problem(p, f)
            r = Path(d) / "r.json"
            code = ("import json, sys, time; t=time.time(); from jaxlns.cli import main; "
                    "rc = main(sys.argv[1:]); "
                    "json.dump({'t_import': t, 't_end': time.time(), 'rc': rc}, "
                    "open(sys.argv[-1] + '.t', 'w'))")
            launch = time.time()
            subprocess.run([sys.executable, "-c", code, "solve", str(f), "--time-limit",
                            str(args.cold_limit), "--quiet", "--out", str(r)],
                           capture_output=True, timeout=args.cold_limit + 120)
            plan = json.loads(r.read_text())
            h = plan["stats"].get("history") or []
            tt = json.loads(Path(str(r) + ".t").read_text())
            # the solve's clock starts after the start-up: launch -> import -> load -> solve
            startup = (tt["t_end"] - launch) - plan["runtime_s"]
            out.append({"query": p.name, "status": plan["status"],
                        "first_s": startup + h[0][0] if h else None,
                        "to_1pct_s": _plus(startup, _first_within(h, 1.01 * plan["objective"])
                                           if h and plan["objective"] else None),
                        "startup_s": startup, "objective": plan["objective"]})
    return out


def _figure(p, plan, name: str) -> None:
    from jaxlns.plot import plot_problem, save_figure

    fig = plot_problem(p, [plan], labels=[f"batched-lns ({plan.objective:.4g})"
                                          if plan.objective else "batched-lns"])
    save_figure(fig, ROOT / "docs" / "figures" / f"map_{name}.png")


def _median(v):
    v = [x for x in v if x is not None]
    return float(np.median(v)) if v else None


def _max(v):
    v = [x for x in v if x is not None]
    return float(np.max(v)) if v else None


def table(results: list[dict], tl: float) -> str:
    head = (f"| map | regions | decompose | cold first plan (max) | warm first plan (median / "
            f"max) | ratio @1 s | @5 s | @{tl:g} s (median / max) | within 1% @{tl:g} s | path / "
            "octile | gap | peak memory |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in results:
        q = r["queries"]
        first = [x["first_s"] for x in q]
        def rat(k, q=q):
            return [x[k] for x in q]

        within = sum(1 for x in q if x[f"ratio_{tl:g}s"] is not None
                     and x[f"ratio_{tl:g}s"] <= 1.01)
        path = [x["path_length"] / x["octile"] for x in q if x["path_length"] and x["octile"]]
        cold = _max([c["first_s"] for c in r["cold"]])

        def f(v, d=3):
            return "–" if v is None else f"{v:.{d}f}"

        lines.append(
            f"| {r['map']} | {r['regions']} | {r['decompose_s']:.2f} s | "
            f"{f(cold, 1)} s | {f(_median(first), 2)} / {f(_max(first), 2)} s | "
            f"{f(_median(rat('ratio_1s')))} | {f(_median(rat('ratio_5s')))} | "
            f"{f(_median(rat(f'ratio_{tl:g}s')))} / {f(_max(rat(f'ratio_{tl:g}s')))} | "
            f"{within}/{len(q)} | {f(_median(path))} | {f(_median([x['gap'] for x in q]), 2)} | "
            f"{r['peak_rss_mb']:.0f} MB |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", nargs="+", default=list(MAPS))
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--time-limit", type=float, default=20.0)
    ap.add_argument("--reference", type=float, default=60.0)
    ap.add_argument("--cold", type=int, default=2, help="queries per map solved cold")
    ap.add_argument("--cold-limit", type=float, default=10.0)
    ap.add_argument("--maps-dir", default=str(ROOT.parent / "shared" / "maps"))
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    if args.one:
        res = one_map(args.one, args)
        Path(os.environ["BENCH_MAPS_PART"]).write_text(json.dumps(res, default=float))
        return
    OUT.mkdir(exist_ok=True)
    results = []
    t0 = time.time()
    with tempfile.TemporaryDirectory() as d:
        for name in args.maps:
            part = Path(d) / f"{name}.json"
            cmd = [sys.executable, __file__, "--one", name, "--queries", str(args.queries),
                   "--time-limit", str(args.time_limit), "--reference", str(args.reference),
                   "--cold", str(args.cold), "--cold-limit", str(args.cold_limit),
                   "--maps-dir", args.maps_dir]
            env = dict(os.environ, BENCH_MAPS_PART=str(part))
            subprocess.run(cmd, check=True, env=env)
            results.append(json.loads(part.read_text()))
    doc = {"command": "python bench/maps.py " + " ".join(sys.argv[1:]), "machine": machine(),
           "date": time.strftime("%Y-%m-%d"), "seconds": time.time() - t0,
           "time_limit": args.time_limit, "reference": args.reference, "maps": results}
    tag = f"_{args.tag}" if args.tag else ""
    (OUT / f"maps{tag}.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    md = (f"# Planning on public maps\n\n`{doc['command']}`, {doc['date']}, {doc['machine']}.\n\n"
          + table(results, args.time_limit) + "\n")
    (OUT / f"maps{tag}.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()

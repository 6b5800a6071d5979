"""jaxlns beside the field's peers on the same boxes and queries: Fast Path Planning
(Marcucci, Nobel, Tedrake, Boyd, T-RO 2024; ``fastpathplanning``) and Drake's
``GcsTrajectoryOptimization`` (Marcucci et al., Science Robotics 2023).

    pip install -e '.[peers]'
    python bench/peers.py [--maps room-32-32-4 ...] [--queries 20] [--big-queries 5]
                          [--time-limit 20] [--route-time 10] [--gcs-timeout 120]
                          [--gcs-max-regions 160]

The objectives differ (FPP penalises a derivative of its Bézier curve, GCS trades time against
length, jaxlns minimises control energy over a fixed horizon with drag), so each peer is judged
three ways on every query, all in one process per map:

1. **Runtime**: the peer's preprocessing (once per map: FPP's box intersections and line
   graph; GCS's graph of the boxes) and its query (FPP: route, polygonal and smoothing phases
   apart; GCS: its SolvePath with the convex relaxation and rounding). jaxlns's time to a first
   valid plan and to within 1% of its converged objective, warm (the shape compiled first where
   the batched solver is used; the compilation reported apart) and, for ``--cold`` queries per
   map, cold (a fresh process; bench/maps.py's measurement).
2. **The route, judged by jaxlns's objective**: the peer's box sequence, each box it only passes
   inside the overlap of its neighbours dropped (a box whose neighbours overlap; the route stays
   in the same corridor), is planned by ``jaxlns.solve(problem, route=...)`` (batched-lns
   searching the switch times of that route alone) for ``--route-time`` seconds; its objective
   against jaxlns's own plan.
3. **The path, judged by geometry**: length against the grid's octile optimum, and the share of
   the path (sampled every quarter cell) outside the eroded free cells: a curve may cut corners
   between its control points.

GCS runs in a child process per query, killed after ``--gcs-timeout`` seconds, and only on maps
of at most ``--gcs-max-regions`` boxes (on the 374 boxes of nav2's depot one query ran past 15
minutes on 2 cores).

Writes bench/results/peers.json and peers.md, and docs/figures/peers_<map>.png (the three
paths of the first query).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
import maps as mapbench  # noqa: E402  bench/maps.py: the maps, queries, cold runs

OUT = HERE / "results"
DEFAULT_MAPS = ("room-32-32-4", "maze-32-32-2", "random-32-32-10", "den312d",
                "warehouse-10-20-10-2-1", "turtlebot3_world", "depot", "maze-128-128-2")


def simplify(route: list[int], overlap: np.ndarray) -> list[int]:
    """``route`` without repeats (a loop cut out) and without the boxes whose neighbours in
    the route overlap (dropped in turn, first to last, until none is left)."""
    out: list[int] = []
    for r in route:
        if r in out:
            del out[out.index(r) + 1:]
            continue
        out.append(int(r))
    changed = True
    while changed and len(out) > 2:
        changed = False
        for i in range(1, len(out) - 1):
            if overlap[out[i - 1], out[i + 1]]:
                del out[i]
                changed = True
                break
    return out


def sample_curve(curve, n: int = 2000) -> np.ndarray:
    ts = np.linspace(curve.a, curve.b, n) if hasattr(curve, "a") else np.linspace(
        curve.start_time(), curve.end_time(), n)
    if hasattr(curve, "value"):
        return np.array([np.asarray(curve.value(t)).ravel() for t in ts])
    return np.array([curve(t) for t in ts])


def run_fpp(S, p, lo, hi) -> dict:
    """FPP's three phases on one query (its own defaults: alpha = (0, 0, 1), the jerk's square
    integral, our horizon, rest at both ends)."""
    from fastpathplanning.polygonal import iterative_planner
    from fastpathplanning.smooth import optimize_bezier_with_retiming

    p0, pf = np.asarray(p.x0[:2]), np.asarray(p.xf[:2])
    horizon = p.dt * (p.T - 1)
    t0 = time.perf_counter()
    try:
        planner, _ = S.G.shortest_path(pf)
        seq, _, _ = planner(p0)
        t_route = time.perf_counter() - t0
        t0 = time.perf_counter()
        seq, traj, length, _ = iterative_planner(S.B, p0, pf, seq, verbose=False)
        t_poly = time.perf_counter() - t0
    except Exception as e:  # its route or polygonal phase raised: no route to judge
        return {"status": f"failed ({type(e).__name__}: {str(e)[:80]})",
                "query_s": time.perf_counter() - t0}
    t0 = time.perf_counter()
    L = np.array([S.B.boxes[i].l for i in seq])
    U = np.array([S.B.boxes[i].u for i in seq])
    durations = np.linalg.norm(traj[1:] - traj[:-1], axis=1)
    durations *= horizon / durations.sum()
    zero = np.zeros(2)
    try:
        path, _ = optimize_bezier_with_retiming(L, U, durations, {3: 1.0}, {0: p0, 1: zero},
                                                {0: pf, 1: zero}, verbose=False)
        points, smooth = sample_curve(path), "solved"
    except Exception as e:  # its smoothing's solver returned no solution: the route stands,
        # the geometry is then its polygonal path's
        points, smooth = np.asarray(traj, float), f"failed ({type(e).__name__})"
    t_smooth = time.perf_counter() - t0
    return {"route": [int(i) for i in seq], "route_s": t_route, "polygonal_s": t_poly,
            "smooth_s": t_smooth, "query_s": t_route + t_poly + t_smooth, "smooth": smooth,
            "polyline_length": float(length), "points": points}


def _gcs_child(lo, hi, p0, pf, horizon, v_max, conn) -> None:
    try:
        from pydrake.all import (
            GcsTrajectoryOptimization,
            GraphOfConvexSetsOptions,
            HPolyhedron,
            Point,
        )

        t0 = time.perf_counter()
        gcs = GcsTrajectoryOptimization(2)
        main = gcs.AddRegions([HPolyhedron.MakeBox(a, b) for a, b in zip(lo, hi)], order=3,
                              h_min=0.0, h_max=horizon)
        gcs.AddTimeCost()
        gcs.AddPathLengthCost()
        if v_max is not None:
            gcs.AddVelocityBounds([-v_max, -v_max], [v_max, v_max])
        pre = time.perf_counter() - t0
        t0 = time.perf_counter()
        src = gcs.AddRegions([Point(p0)], order=0)
        dst = gcs.AddRegions([Point(pf)], order=0)
        gcs.AddEdges(src, main)
        gcs.AddEdges(main, dst)
        opts = GraphOfConvexSetsOptions()
        opts.max_rounded_paths = 5
        traj, result = gcs.SolvePath(src, dst, opts)
        q = time.perf_counter() - t0
        if not result.is_success():
            conn.send({"status": "failed", "preprocess_s": pre, "query_s": q})
            return
        g = gcs.graph_of_convex_sets()
        ids = {v.id(): k for k, v in enumerate(main.Vertices())}
        edges = g.GetSolutionPath(src.Vertices()[0], dst.Vertices()[0], result)
        route = [ids[e.v().id()] for e in edges if e.v().id() in ids]
        ts = np.linspace(traj.start_time(), traj.end_time(), 2000)
        pts = np.array([np.asarray(traj.value(t)).ravel() for t in ts])
        conn.send({"status": "solved", "preprocess_s": pre, "query_s": q, "route": route,
                   "points": pts, "duration": traj.end_time() - traj.start_time(),
                   "solver": result.get_solver_id().name()})
    except Exception as e:  # noqa: BLE001 - reported as the peer's failure
        conn.send({"status": "error", "error": f"{type(e).__name__}: {e}"})


def run_gcs(p, lo, hi, timeout: float) -> dict:
    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_gcs_child, args=(lo, hi, np.asarray(p.x0[:2]),
                                                np.asarray(p.xf[:2]), p.dt * (p.T - 1),
                                                p.v_max, b))
    t0 = time.perf_counter()
    proc.start()
    if a.poll(timeout):
        out = a.recv()
    else:
        out = {"status": "timeout", "query_s": time.perf_counter() - t0}
    proc.kill()
    proc.join()
    return out


def judge(m, p, route, overlap, time_limit: float, eroded, octile) -> dict:
    """The peer's route planned by jaxlns (``route=``), and geometry of nothing else."""
    import jaxlns

    r = simplify(route, overlap)
    out = {"route_regions": len(route), "simplified_regions": len(r)}
    try:
        plan = jaxlns.solve(p, time_limit=time_limit, route=r)
    except ValueError as e:  # the route does not fit the problem (too many regions, ...)
        out.update(status="not a route of the problem", error=str(e))
        return out
    out.update(status=plan.status, objective=plan.objective)
    return out


def geometry(m, points, eroded, octile) -> dict:
    from jaxlns.maps.check import grid_clearance, path_length

    c = grid_clearance(m, points, eroded=eroded)
    L = path_length(points)
    return {"length": L, "length_over_octile": L / octile if octile else None,
            "outside_share": c.share, "clear": c.clear}


def jaxlns_row(row: dict, m, p, octile, eroded, args):
    """jaxlns's plan of ``p`` (warm: the batched solver's shape compiled first, its time in
    ``row["compile_s"]``) into ``row["jaxlns"]``; the plan."""
    import jaxlns
    from jaxlns.lns.batched import warm_up
    from jaxlns.lns.candidates import CandidateSearch
    from jaxlns.plan import check_plan

    sparse = CandidateSearch(p, 64, np.random.default_rng(0), {}, time_limit=None).sparse
    if not sparse:
        t = time.perf_counter()
        warm_up(p, timeout=900)
        row["compile_s"] = time.perf_counter() - t
    plan = jaxlns.solve(p, time_limit=args.time_limit)
    h = plan.stats.get("history") or []
    row["jaxlns"] = {"status": plan.status, "objective": plan.objective,
                     "valid": plan.status in ("optimal", "feasible")
                     and check_plan(p, plan).valid,
                     "first_s": h[0][0] if h else None,
                     "to_1pct_s": mapbench._first_within(h, 1.01 * plan.objective)
                     if plan.objective else None,
                     "evaluator": plan.stats.get("evaluator")}
    if plan.x is not None:
        row["jaxlns"].update(geometry(m, plan.x[:, :2], eroded, octile))
    return plan


def _map_and_queries(name: str, n: int, args):
    """The map ``name`` as imported for the benchmark and its first ``n`` queries."""
    from jaxlns.maps import import_map

    file, radius = mapbench.MAPS[name]
    m = import_map(Path(args.maps_dir) / file, robot_radius=radius)
    return m, mapbench._queries(m, name, n, Path(args.maps_dir))


def jaxlns_again(stored: dict, args) -> dict:
    """``stored`` (a map's entry of the results file) with jaxlns's plans, warm and cold,
    measured again on the same queries (``--jaxlns-only``): the peers' measurements are kept
    as they were, and ``jaxlns_rerun`` says when and at which commit jaxlns ran."""
    name = stored["map"]
    m, qs = _map_and_queries(name, len(stored["queries"]), args)
    eroded = m.eroded()
    out = dict(stored, queries=[], jaxlns_rerun={"commit": mapbench._commit(),
                                                 "date": time.strftime("%Y-%m-%d"),
                                                 "time_limit": args.time_limit})
    for row, (p, octile) in zip(stored["queries"], qs, strict=True):
        if row["query"] != p.name:
            raise SystemExit(f"{name}: stored query {row['query']} is not {p.name}")
        row = dict(row)
        before = row["jaxlns"]["objective"]
        plan = jaxlns_row(row, m, p, octile, eroded, args)
        print(f"{name} {p.name}: jaxlns {plan.objective} (was {before}); fpp route -> "
              f"{row['fpp'].get('judged', {}).get('objective')}", flush=True)
        out["queries"].append(row)
    out["cold"] = cold_again(stored, args, qs)["cold"]
    return out


def cold_again(stored: dict, args, qs=None) -> dict:
    """``stored`` with its cold runs (fresh ``jaxlns solve`` processes) measured again."""
    if qs is None:
        qs = _map_and_queries(stored["map"], len(stored["cold"]), args)[1]
    return dict(stored, cold=mapbench._cold(qs[: len(stored["cold"])], args),
                cold_rerun={"commit": mapbench._commit(), "date": time.strftime("%Y-%m-%d")})


def one_map(name: str, args) -> dict:
    from fastpathplanning import SafeSet

    from jaxlns.graph import box_frame, overlap_matrix
    from jaxlns.maps import import_map

    file, radius = mapbench.MAPS[name]
    m = import_map(Path(args.maps_dir) / file, robot_radius=radius)
    n = args.queries if m.n_regions <= args.big_regions else args.big_queries
    qs = mapbench._queries(m, name, n, Path(args.maps_dir))
    frame = box_frame(m.regions)
    assert frame is not None and np.allclose(frame[0], np.eye(2)), "axis-aligned boxes only"
    _, lo, hi = frame
    t0 = time.perf_counter()
    S = SafeSet(lo, hi, verbose=False)
    fpp_pre = time.perf_counter() - t0
    overlap = overlap_matrix(qs[0][0])
    eroded = m.eroded()
    gcs_on = m.n_regions <= args.gcs_max_regions
    rows = []
    for k, (p, octile) in enumerate(qs):
        row = {"query": p.name, "T": p.T, "octile": octile}
        plan = jaxlns_row(row, m, p, octile, eroded, args)
        f = run_fpp(S, p, lo, hi)
        row["fpp"] = {k2: v for k2, v in f.items() if k2 != "points"}
        row["fpp"]["judged"] = {}
        if "route" in f:
            row["fpp"].update(geometry(m, f["points"], eroded, octile))
            row["fpp"]["judged"] = judge(m, p, f["route"], overlap, args.route_time, eroded,
                                         octile)
        g = None
        if gcs_on or k < args.gcs_big_queries:
            g = run_gcs(p, lo, hi, args.gcs_timeout)
            row["gcs"] = {k2: v for k2, v in g.items() if k2 != "points"}
            if g.get("status") == "solved":
                row["gcs"].update(geometry(m, g["points"], eroded, octile))
                row["gcs"]["judged"] = judge(m, p, g["route"], overlap, args.route_time,
                                             eroded, octile)
        if k == 0:
            _figure(p, plan, f, g, name)
        print(f"{name} {p.name}: jaxlns {plan.objective} first {row['jaxlns']['first_s']}; "
              f"fpp {f['query_s']:.2f} s route -> {row['fpp']['judged'].get('objective')}; "
              f"gcs {row.get('gcs', {}).get('status')} "
              f"{row.get('gcs', {}).get('judged', {}).get('objective')}", flush=True)
        rows.append(row)
    cold = mapbench._cold(qs[: args.cold], args)
    return {"map": name, "commit": mapbench._commit(), "regions": m.n_regions,
            "fpp_preprocess_s": fpp_pre,
            "gcs": gcs_on, "queries": rows, "cold": cold}


def _figure(p, plan, f, g, name: str) -> None:
    from jaxlns.plot import plot_problem, save_figure

    class Path_:
        def __init__(self, x, method):
            self.x, self.method, self.objective = x, method, None

    plans, labels = [plan], [f"jaxlns batched-lns (energy {plan.objective:.4g})"]
    if "points" in f:
        plans.append(Path_(f["points"], "FPP (Bézier, its own objective)"))
        labels.append("FPP")
    if g is not None and g.get("status") == "solved":
        plans.append(Path_(g["points"], "Drake GCS"))
        labels.append("Drake GCS (time + length)")
    fig = plot_problem(p, plans, labels=labels)
    save_figure(fig, ROOT / "docs" / "figures" / f"peers_{name}.png")


def _ratio(a, b):
    return a / b if a is not None and b else None


def table(results: list[dict]) -> str:
    lines = ["| map | boxes | FPP pre | FPP query (median / max) | GCS query (median) | jaxlns "
             "first plan, warm (median / max) | jaxlns cold: first / within 1% (max) | "
             "FPP route / jaxlns | GCS route / jaxlns | jaxlns no worse (FPP, GCS) | "
             "path / octile (jaxlns, FPP, GCS) | outside free space (FPP, GCS) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    med = mapbench._median
    mx = mapbench._max

    def f(v, d=2):
        return "–" if v is None else f"{v:.{d}f}"

    for r in results:
        q = r["queries"]
        fq = [x["fpp"]["query_s"] for x in q]
        gq = [x["gcs"]["query_s"] for x in q if x.get("gcs", {}).get("status") == "solved"]
        jf = [x["jaxlns"]["first_s"] for x in q]
        fr = [_ratio(x["fpp"]["judged"].get("objective"), x["jaxlns"]["objective"]) for x in q]
        gr = [_ratio(x.get("gcs", {}).get("judged", {}).get("objective"),
                     x["jaxlns"]["objective"]) for x in q]
        no_worse_f = sum(1 for v in fr if v is not None and v >= 1 - 1e-6)
        no_worse_g = sum(1 for v in gr if v is not None and v >= 1 - 1e-6)
        n_f = sum(1 for v in fr if v is not None)  # the peer's route planned by jaxlns
        n_g = sum(1 for v in gr if v is not None)
        lines.append(
            f"| {r['map']} | {r['regions']} | {f(r['fpp_preprocess_s'])} s | {f(med(fq))} / "
            f"{f(mx(fq))} s | {f(med(gq))} s | {f(med(jf))} / {f(mx(jf))} s | "
            f"{f(mx([c['first_s'] for c in r['cold']]), 1)} / "
            f"{f(mx([c.get('to_1pct_s') for c in r['cold']]), 1)} s | {f(med(fr), 3)} | "
            f"{f(med(gr), 3)} | {no_worse_f}/{n_f}, {no_worse_g}/{n_g} | "
            f"{f(med([x['jaxlns'].get('length_over_octile') for x in q]), 3)}, "
            f"{f(med([x['fpp'].get('length_over_octile') for x in q]), 3)}, "
            f"{f(med([x.get('gcs', {}).get('length_over_octile') for x in q]), 3)} | "
            f"{f(med([x['fpp'].get('outside_share') for x in q]), 4)}, "
            f"{f(med([x.get('gcs', {}).get('outside_share') for x in q]), 4)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS))
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--big-queries", type=int, default=5,
                    help="queries on a map of more boxes than --big-regions")
    ap.add_argument("--big-regions", type=int, default=200)
    ap.add_argument("--time-limit", type=float, default=20.0)
    ap.add_argument("--route-time", type=float, default=10.0)
    ap.add_argument("--gcs-timeout", type=float, default=120.0)
    ap.add_argument("--gcs-max-regions", type=int, default=160)
    ap.add_argument("--gcs-big-queries", type=int, default=2,
                    help="queries GCS gets on a map of more boxes than --gcs-max-regions")
    ap.add_argument("--cold", type=int, default=2)
    ap.add_argument("--cold-limit", type=float, default=10.0)
    ap.add_argument("--maps-dir", default=str(ROOT.parent / "shared" / "maps"))
    ap.add_argument("--tag", default="")
    ap.add_argument("--resume", action="store_true", help="keep the maps already in the "
                    "results file and run the others")
    ap.add_argument("--table-only", action="store_true", help="rewrite the table from the "
                    "results file")
    ap.add_argument("--jaxlns-only", action="store_true", help="measure jaxlns's plans "
                    "(warm and cold) again on the results file's queries of --maps, keeping "
                    "the peers' measurements")
    ap.add_argument("--cold-only", action="store_true", help="measure jaxlns's cold runs "
                    "again on the results file's queries of --maps")
    args = ap.parse_args()
    if args.table_only:
        tag = f"_{args.tag}" if args.tag else ""
        doc = json.loads((OUT / f"peers{tag}.json").read_text())
        (OUT / f"peers{tag}.md").write_text(_markdown(doc))
        print(table(doc["maps"]))
        return
    OUT.mkdir(exist_ok=True)
    if args.jaxlns_only or args.cold_only:
        tag = f"_{args.tag}" if args.tag else ""
        doc = json.loads((OUT / f"peers{tag}.json").read_text())
        t0 = time.time()
        again = cold_again if args.cold_only else jaxlns_again
        doc["maps"] = [again(r, args) if r["map"] in args.maps else r for r in doc["maps"]]
        doc["cold_rerun" if args.cold_only else "jaxlns_rerun"] = {
            "command": "python bench/peers.py " + " ".join(sys.argv[1:]),
            "machine": mapbench.machine(), "date": time.strftime("%Y-%m-%d"),
            "seconds": time.time() - t0}
        (OUT / f"peers{tag}.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
        (OUT / f"peers{tag}.md").write_text(_markdown(doc))
        print(table(doc["maps"]))
        return
    t0 = time.time()
    results = []
    tag = f"_{args.tag}" if args.tag else ""
    if args.resume and (OUT / f"peers{tag}.json").exists():
        old = json.loads((OUT / f"peers{tag}.json").read_text())
        results = [r for r in old["maps"] if r["map"] in args.maps]
        t0 -= old["seconds"]
    for name in args.maps:
        if any(r["map"] == name for r in results):
            continue
        results.append(one_map(name, args))
        results.sort(key=lambda r: args.maps.index(r["map"]))
        _write(results, args, t0)
    print(table(results))


def _write(results, args, t0) -> None:
    doc = {"command": "python bench/peers.py " + " ".join(sys.argv[1:]),
           "machine": mapbench.machine(), "date": time.strftime("%Y-%m-%d"),
           "seconds": time.time() - t0, "maps": results}
    tag = f"_{args.tag}" if args.tag else ""
    (OUT / f"peers{tag}.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
    (OUT / f"peers{tag}.md").write_text(_markdown(doc))


def _markdown(doc: dict) -> str:
    return (f"# jaxlns beside Fast Path Planning and Drake's GCS\n\n`{doc['command']}`, "
            f"{doc['date']}, {doc['machine']}.\n\n" + table(doc["maps"]) + "\n")


if __name__ == "__main__":
    main()

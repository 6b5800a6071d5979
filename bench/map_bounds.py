"""The lower bounds on public maps' queries: the minimum energy, the length bound (its
shortest way through the regions against the shortest route's polyline) and the relaxation,
each with its time, and each one's gap against the best known objective of the query (the
length bound's own, given ``--relax-limit`` seconds, whether or not it beats the energy).

    python bench/map_bounds.py [--maps maze-128-128-2 ...] [--queries 6] [--relax-limit 10]
                               [--plan-time 1] [--maps-dir ../shared/maps]

The queries are bench/maps.py's (the same draws, the same names); the best known objective of
each is the lowest that bench/results/maps*.json record for it. ``--relax-limit``: the
seconds ``jaxlns bound`` is given (``jaxlns.bound.lower_bound``: the relaxation where its
expected time fits, else not started). ``--plan-time``: the time a plan's bound is given
(``jaxlns.bound.plan_bound``, what ``jaxlns.solve`` calls with the time left; batched-lns
leaves 5% of its limit, 1 s of 20 s). Writes bench/results/map_bounds.json and
map_bounds.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
OUT = HERE / "results"


def best_known() -> dict[str, float]:
    best: dict[str, float] = {}
    for f in sorted(OUT.glob("maps*.json")):
        for m in json.loads(f.read_text())["maps"]:
            for q in m["queries"]:
                if q.get("best") is not None:
                    best[q["query"]] = min(best.get(q["query"], np.inf), q["best"])
    return best


def _timed(fn, *a, **k):
    t = time.perf_counter()
    v = fn(*a, **k)
    return v, time.perf_counter() - t


def one_map(name: str, args, best: dict) -> dict:
    from maps import MAPS, _queries

    from jaxlns import bound, length_bound, route
    from jaxlns.dynamics import energy_bound
    from jaxlns.maps import import_map

    file, radius = MAPS[name]
    m = import_map(Path(args.maps_dir) / file, robot_radius=radius)
    rows = []
    for p, _ in _queries(m, name, args.queries, Path(args.maps_dir)):
        e, e_s = _timed(energy_bound, p, sound=True)
        L, L_s = _timed(length_bound.shortest_length, p, args.relax_limit)
        lb, lb_s = _timed(length_bound.length_bound, p, args.relax_limit)
        rl = route.route_length(p)
        full, full_s = _timed(bound.lower_bound, p, time_limit=args.relax_limit)
        (pb, source), pb_s = _timed(bound.plan_bound, p, args.plan_time)
        b = best.get(p.name)

        def gap(v, b=b):
            return None if b is None or v is None else (b - v) / b

        row = {"query": p.name, "T": p.T, "best": b,
               "energy": e, "energy_s": e_s, "energy_gap": gap(e),
               "length": L, "length_s": L_s, "route_polyline": None if rl is None else rl[1],
               "length_bound": lb, "length_bound_s": lb_s, "length_gap": gap(lb),
               "bound": full.lower_bound, "bound_status": full.status,
               "bound_source": full.source, "bound_s": full.runtime_s,
               "bound_gap": gap(full.lower_bound),
               "plan_bound": pb, "plan_bound_source": source, "plan_bound_s": pb_s,
               "plan_gap": gap(pb)}
        rows.append(row)
        print(f"{p.name}: energy gap {row['energy_gap']}, length gap {row['length_gap']} "
              f"({lb_s:.2f} s), plan's bound {source} {row['plan_gap']} ({pb_s:.2f} s)",
              flush=True)
    return {"map": name, "regions": m.n_regions, "queries": rows}


def _range(xs, digits=2):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "–"
    lo, hi = min(xs), max(xs)
    return f"{lo:.{digits}f}" if round(lo, digits) == round(hi, digits) else \
        f"{lo:.{digits}f}–{hi:.{digits}f}"


def main() -> None:
    from maps import MAPS, machine

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", nargs="*", default=list(MAPS))
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--relax-limit", type=float, default=10.0)
    ap.add_argument("--plan-time", type=float, default=1.0)
    ap.add_argument("--maps-dir", default=str(HERE.parent.parent / "shared" / "maps"))
    ap.add_argument("--tag", default=None)
    args = ap.parse_args()
    best = best_known()
    t0 = time.perf_counter()
    maps = [one_map(n, args, best) for n in args.maps]
    cmd = "python bench/map_bounds.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
        for k, v in vars(args).items() if v is not None and k != "maps_dir")
    out = {"command": cmd, "machine": machine(), "date": time.strftime("%Y-%m-%d"),
           "seconds": time.perf_counter() - t0, "maps": maps}
    stem = "map_bounds" + (f"_{args.tag}" if args.tag else "")
    (OUT / f"{stem}.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = ["# Lower bounds on public maps", "",
             f"`{cmd}`, {out['date']}, {out['machine']}. Gap: (best known − bound) / best "
             "known, the best known from bench/results/maps*.json.", "",
             "| map | regions | energy gap | length / route polyline | length bound gap "
             "(time) | `jaxlns bound` gap (source, time) | plan's bound gap (source, time) |",
             "|---|---|---|---|---|---|---|"]
    for m in maps:
        q = m["queries"]
        ratio = [r["length"] / r["route_polyline"] for r in q
                 if r["length"] is not None and r["route_polyline"]]
        src = sorted({r["bound_source"] or "none" for r in q})
        psrc = sorted({r["plan_bound_source"] or "none" for r in q})
        lines.append(
            f"| {m['map']} | {m['regions']} | {_range([r['energy_gap'] for r in q])} | "
            f"{_range(ratio, 3)} | {_range([r['length_gap'] for r in q])} "
            f"({_range([r['length_bound_s'] for r in q])} s) | "
            f"{_range([r['bound_gap'] for r in q])} ({', '.join(src)}; "
            f"{_range([r['bound_s'] for r in q])} s) | "
            f"{_range([r['plan_gap'] for r in q])} ({', '.join(psrc)}; "
            f"{_range([r['plan_bound_s'] for r in q])} s) |")
    (OUT / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""The strategy library's candidates: as they are, or retimed to the query, and how to rank them.

For each map: training queries labelled by warm batched-lns (certification off, at most
``--label-time`` s each) for ``--label-s`` seconds, as ``bench/policy_map.py`` labels them,
each label also as its reverse (``jaxlns.rl.strategies.both_ways``, as the policies' library);
then unseen queries (seed 0), each answered by one batched QP call on candidates built from the
labels (the best valid kept), at batch sizes 8, 16, 32 and 64, against warm batched-lns's
converged objective (``--ref-limit`` s, certification off). The candidate rules:

* ``as-is``: the distinct assignments of the training queries nearest by start/goal distance
  (the k-nearest-neighbour baseline of ``bench/policy_map.py``);
* ``retimed``: the same strategies retimed to the query (``jaxlns.rl.strategies.
  retime_rows``: the label's own progress profile), the nearest also as it is (what
  ``MapPolicy.nearest`` gives the fast path);
* ``smoothstep``: retimed with the straight-line minimum-energy profile ``3s^2 - 2s^3`` in place
  of each label's own;
* ``polyline-map``: the label's polyline fractions mapped piecewise linearly to its own switch
  times, read at the query's fractions (exact on the label's own query);
* ``retimed+smoothstep``: the two retimings alternated;
* ``retimed-by-length``: the retimed strategies of the 64 nearest ranked by the length of the
  query's polyline through their switch points, shortest first.

Writes ``bench/results/policy_library.json``.

    python bench/policy_library.py [--maps average-T50 narrow-T50 hard-T100] [--label-s 150]
                                   [--test 30]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from policy_map import map_of, record  # bench/ is on sys.path when run as a script

import jaxlns
from jaxlns.lns.batched import warm_up
from jaxlns.rl.map import MapSolver, dim, sample_queries
from jaxlns.rl.map_train import label_map
from jaxlns.rl.strategies import (
    ROW_HASH,
    Library,
    both_ways,
    first_of_each,
    retime_rows,
    switch_table,
)

OUT = Path(__file__).parent / "results"
BATCHES = (8, 16, 32, 64)
RULES = ("as-is", "retimed", "smoothstep", "polyline-map", "retimed+smoothstep",
         "retimed-by-length")


def polyline_map(tab, ends, rows, x0, xf, K: int) -> np.ndarray:
    """The ``polyline-map`` rule: each label's switch times at its own polyline fractions
    (``ends``: the labels' start and goal positions, (n, 2, d)), interpolated at the
    query's."""
    out = []
    for j in rows:
        n = int(tab.n_sw[j])
        if n == 0:
            out.append(np.full(K, tab.route[j, 0]))
            continue
        o = tab.point[j, :n]
        P = tab.profile.shape[1]

        def frac(a, b, o=o):
            pts = np.vstack([a, o, b])
            leg = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
            return leg / max(leg[-1], 1e-12)

        d = o.shape[1]
        sw = np.interp(frac(x0[:d], xf[:d])[1:-1], frac(ends[j, 0], ends[j, 1]),
                       np.r_[0, tab.cut[j, :n], P - 1])
        sw = np.clip(np.rint(sw).astype(int), 1, K - 1)
        sw = np.maximum.accumulate(sw - np.arange(n)) + np.arange(n)
        if sw[-1] > K - 1:
            sw = tab.cut[j, :n]
        out.append(tab.route[j, :n + 1][np.searchsorted(sw, np.arange(K), side="right")])
    return np.array(out)


def candidates(rule: str, lib: dict, rows64, x0, xf, K: int) -> np.ndarray:
    """Up to 64 distinct candidates of ``rule`` from the 64 nearest distinct strategies
    (``lib``: the labels' ``assignment``, their switch tables ``tab`` and ``smooth``, and
    their trajectories' ``ends``)."""
    tab, smooth, assignment = lib["tab"], lib["smooth"], lib["assignment"]
    if rule == "as-is":
        return assignment[rows64].astype(int)
    if rule == "retimed":
        c = retime_rows(tab, rows64, x0, xf, K)
        c = np.insert(c, 1, assignment[rows64[0]], axis=0)
    elif rule == "smoothstep":
        c = retime_rows(smooth, rows64, x0, xf, K)
    elif rule == "polyline-map":
        c = polyline_map(tab, lib["ends"], rows64, x0, xf, K)
    elif rule == "retimed+smoothstep":
        a, b = retime_rows(tab, rows64, x0, xf, K), retime_rows(smooth, rows64, x0, xf, K)
        c = np.stack([a, b], 1).reshape(-1, K)
    else:  # retimed-by-length
        d = tab.point.shape[2]
        o, n_sw = tab.point[rows64], tab.n_sw[rows64]
        last = np.maximum(n_sw - 1, 0)
        ar = np.arange(len(rows64))
        length = (np.linalg.norm(o[:, 0] - x0[:d], axis=1) + tab.mid[rows64, last]
                  + np.linalg.norm(o[ar, last] - xf[:d], axis=1))
        c = retime_rows(tab, rows64[np.argsort(length, kind="stable")], x0, xf, K)
    return first_of_each(c)[:64]


def run_map(spec: str, args) -> dict:
    p = map_of(spec)
    d = dim(p)
    print(f"== {spec}: {p.n_regions} regions, T={p.T}", flush=True)
    warm_up(p)
    jaxlns.solve(p, "batched-lns", time_limit=2, certify=False)
    labels, label_s = label_map(p, args.label_s, label_time=args.label_time)
    print(f"  {len(labels)} labels in {label_s:.0f} s", flush=True)
    solver = MapSolver(p)
    solver.compile()
    K = labels[0].regions.shape[0]
    both = both_ways(Library.of(labels, d, K), d)  # the labels and their reverses
    feats, assignment, positions = both.features, both.assignment, both.positions
    tab = switch_table(assignment, positions)
    n, P = positions.shape[:2]
    s = np.linspace(0, 1, P)
    smooth = tab._replace(profile=np.broadcast_to(3 * s**2 - 2 * s**3 + 1e-9 * np.arange(P),
                                                  (n, P)))
    lib = {"tab": tab, "smooth": smooth, "assignment": assignment,
           "ends": positions[:, [0, -1]]}
    hashes = assignment.astype(np.int64) @ ROW_HASH[:K]
    ratios = {r: {b: [] for b in BATCHES} for r in RULES}
    for q in sample_queries(p, args.test, seed=0, prefix=spec):
        ref = jaxlns.solve(q, "batched-lns", time_limit=args.ref_limit, certify=False)
        order = np.argsort(np.sum((feats - np.r_[q.x0[:d], q.xf[:d]]) ** 2, axis=1),
                           kind="stable")
        _, first = np.unique(hashes[order], return_index=True)
        rows64 = order[np.sort(first)[:64]]
        for rule in RULES:
            c = candidates(rule, lib, rows64, q.x0, q.xf, K)
            for b in BATCHES:
                cb = c[:b]
                pad = np.concatenate([cb, np.repeat(cb[-1:], b - len(cb), 0)])
                obj, _, _ = solver.solve(q.x0, q.xf, pad, record=False)
                best = float(np.min(obj[: len(cb)]))
                ratios[rule][b].append(best / ref.objective if np.isfinite(best) else None)
    out = {"map": spec, "regions": p.n_regions, "T": p.T, "labels": len(labels),
           "label_s": round(label_s, 1), "rules": {}}
    for rule in RULES:
        out["rules"][rule] = {}
        for b in BATCHES:
            r = np.array([np.inf if v is None else v for v in ratios[rule][b]])
            out["rules"][rule][str(b)] = {
                "within_1pct": float(np.mean(r <= 1.01)),
                "within_5pct": float(np.mean(r <= 1.05)),
                "ratio_median": float(np.median(r)), "ratios": ratios[rule][b]}
        print(f"  {rule:19s} " + "  ".join(
            f"{b}: {out['rules'][rule][str(b)]['within_1pct']:.0%}/"
            f"{out['rules'][rule][str(b)]['within_5pct']:.0%}" for b in BATCHES), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=["average-T50", "narrow-T50", "hard-T100"])
    ap.add_argument("--test", type=int, default=30)
    ap.add_argument("--label-s", type=float, default=150.0)
    ap.add_argument("--label-time", type=float, default=None,
                    help="batched-lns seconds per label (default: jaxlns train --map's)")
    ap.add_argument("--ref-limit", type=float, default=3.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    results = [run_map(s, args) for s in args.maps]
    doc = record("policy_library", args, t0, results)
    (OUT / "policy_library.json").write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {OUT / 'policy_library.json'} in {doc['wall_s']:.0f} s")


if __name__ == "__main__":
    main()

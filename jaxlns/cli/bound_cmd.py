"""``jaxlns bound``: a sound lower bound on a problem's optimum."""

from __future__ import annotations

import json
import sys

from jaxlns.cli.common import (
    EXIT_OK,
    out_path,
    positive_float,
    say,
)
from jaxlns.io import atomic_write_text
from jaxlns.problem import load_problem


def cmd_bound(args) -> int:
    from jaxlns.bound import lower_bound

    out = out_path(args.out) if args.out else None
    problem = load_problem(args.problem)
    say(args, f"bounding {args.problem}: the hull relaxation on the time-expanded region graph")
    res = lower_bound(problem, time_limit=args.time_limit)
    d = res.to_dict()
    if out is not None:
        atomic_write_text(out, json.dumps(d, indent=1) + "\n")
    lb = "none" if d["lower_bound"] is None else f"{d['lower_bound']:.6g}"
    source = {"relaxation": "the relaxation", "length": "the length bound",
              "energy": "the minimum energy"}.get(res.source, "none")
    if res.status == "too large":
        print(f"jaxlns: warning: the relaxation ({res.vertices} vertices) would take longer "
              f"than --time-limit {args.time_limit:g} s: the bound is {source} alone",
              file=sys.stderr)
    print(f"lower bound {lb} ({res.status}; from {source}), "
          f"{res.vertices} vertices, {res.edges} edges, "
          f"{res.runtime_s:.2f} s" + (f" -> {out}" if out is not None else ""))
    return EXIT_OK


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    b = sub.add_parser("bound", help="a sound lower bound on a problem's optimum",
                       description="A lower bound on the MIQP optimum that is sound whatever "
                       "the solver's accuracy: the convex relaxation on the time-expanded region "
                       "graph (each entry's regions convexified, joined by flows), solved by "
                       "Clarabel and evaluated as its exact Lagrangian dual, never below the "
                       "closed-form minimum energy nor, with the default dynamics and a speed "
                       "bound, the least energy that covers the shortest way through the "
                       "regions (the length bound). Writes jaxlns.bound/1 with --out. Exit 0, "
                       "2 on bad input.")
    b.add_argument("problem", help="problem file (jaxlns.problem/1)")
    b.add_argument("--time-limit", type=positive_float("--time-limit"), default=300.0,
                   help="seconds for the bound (default 300; the length bound takes at most "
                   "half); a relaxation expected to take longer is not started and the bound "
                   "is the higher of the minimum energy and the length bound (status 'too "
                   "large')")
    b.add_argument("--out", default=None, help="bound file to write (JSON, jaxlns.bound/1)")
    b.add_argument("--quiet", action="store_true", help="no progress output")
    b.set_defaults(func=cmd_bound)

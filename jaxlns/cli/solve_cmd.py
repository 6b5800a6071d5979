"""``jaxlns solve``: plan on a problem file."""

from __future__ import annotations

import sys
from pathlib import Path

import jaxlns
from jaxlns.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_NO_PLAN,
    EXIT_OK,
    BadInput,
    integer,
    out_path,
    positive_float,
    progress_enabled,
    region_list,
    route_list,
    say,
    summary,
)
from jaxlns.problem import load_problem
from jaxlns.solve import METHODS, check_regions, default_method


def cmd_solve(args) -> int:
    method = args.method or default_method()
    if method not in METHODS:
        raise BadInput(
            f"--method: {method!r} is not available in this build "
            f"(available: {', '.join(sorted(METHODS))})"
        )
    out = out_path(args.out)
    problem = load_problem(args.problem)
    regions = None
    if args.regions is not None:
        try:
            regions = check_regions(problem, args.regions)
        except ValueError as e:
            raise BadInput(f"{args.problem}: --{e}") from None
    options = {}
    if args.route is not None:
        if method != "batched-lns":
            raise BadInput(f"--route: plans along a route with batched-lns only (the method is "
                           f"{method!r})")
        options["route"] = args.route
    if method == "policy" and not args.policy:
        raise BadInput("--policy: method 'policy' needs --policy CHECKPOINT")
    if args.policy and not Path(args.policy).exists():
        raise BadInput(f"{args.policy}: --policy: no such checkpoint")
    if args.policy and method != "policy":  # after every bad-input check: one line each
        print(f"jaxlns: warning: --policy is ignored: only method 'policy' uses a checkpoint "
              f"(the method is {method!r})", file=sys.stderr)
    say(args, f"solving {args.problem} with {method} (time limit {args.time_limit:g} s)")
    plan = jaxlns.solve(
        problem, method=method, time_limit=args.time_limit, seed=args.seed, regions=regions,
        policy=args.policy, progress=progress_enabled(args), **options,
    )
    plan.save(out)
    print(summary(plan) + f" -> {out}")
    if plan.stats.get("interrupted"):
        print("jaxlns: interrupted: the plan written is the incumbent at that moment",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if plan.status in ("optimal", "feasible") else EXIT_NO_PLAN


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    s = sub.add_parser("solve", help="plan on a problem file",
                       description="Solve a problem file and write a jaxlns.result/1 plan. "
                       "Exit 0 with a valid plan, 1 when none was found, 2 on bad input, 130 "
                       "when interrupted (the incumbent is written).")
    s.add_argument("problem", help="problem file (jaxlns.problem/1)")
    s.add_argument("--method", default=None, help="planning method: batched-lns (the default: "
                   "batched JAX QPs, neighbourhood search, then MIQP certification), miqp "
                   "(full MIQP, SCIP or Gurobi, with a proven lower bound), qp (the QP of one "
                   "fixed assignment, --regions or the shortest graph path), random-lns and "
                   "gar-lns (the report's Algorithms 1-2), policy (a trained policy's "
                   "proposals refined by batched-lns; needs --policy), bnb (branch-and-bound "
                   "over the regions of each entry, nodes bounded by batched QPs: a proof of "
                   "optimality, or the gap)")
    s.add_argument("--time-limit", type=positive_float("--time-limit"), default=60.0,
                   help="wall-clock limit in seconds (default 60)")
    s.add_argument("--seed", type=integer("--seed", 0), default=0, help="random seed (default 0)")
    s.add_argument("--regions", type=region_list, default=None, help="an assignment, comma "
                   "separated region indices (T-1 for segment safety, T for waypoint): the QP's "
                   "assignment, or a warm start for the other methods")
    s.add_argument("--route", type=route_list, default=None, metavar="R0,R1,...",
                   help="batched-lns: plan along this region route only, comma-separated "
                   "region indices from a region holding the start to one holding the goal "
                   "(each overlapping the next); only the switch times are searched")
    s.add_argument("--policy", default=None, help="policy checkpoint written by `jaxlns "
                   "train` (method policy: the policy proposes region sequences, batched-lns "
                   "refines and certifies the best)")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--out", required=True, help="plan file to write (JSON)")
    s.set_defaults(func=cmd_solve)

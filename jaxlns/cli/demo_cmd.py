"""``jaxlns demo``: plan on a built-in problem and draw it."""

from __future__ import annotations

import jaxlns
from jaxlns.cli.common import (
    EXIT_NO_PLAN,
    EXIT_OK,
    BadInput,
    integer,
    out_path,
    positive_float,
    progress_enabled,
    summary,
)
from jaxlns.solve import default_method


def cmd_demo(args) -> int:
    from jaxlns.envs import FAMILIES, generate
    from jaxlns.plot import plot_problem, save_figure

    out = out_path(args.out)
    if out.suffix.lower() != ".png":
        raise BadInput(f"{args.out}: --out: the figure is written as PNG; name it *.png")
    if args.family not in FAMILIES:
        raise BadInput(f"--family: must be one of {', '.join(FAMILIES)}, got {args.family!r}")
    try:
        problem = generate(args.family, seed=args.seed, T=args.T)
    except (ValueError, RuntimeError) as e:
        raise BadInput(f"demo: {e}") from None
    method = default_method()
    print(
        f"demo problem {problem.name}: {problem.n_regions} convex safe regions, T={problem.T} "
        f"waypoints, {problem.dim}-D double integrator with drag"
    )
    print(f"planning with {method}, time limit {args.time_limit:g} s ...")
    plan = jaxlns.solve(problem, method=method, time_limit=args.time_limit, seed=args.seed,
                        progress=progress_enabled(args))
    print(summary(plan))
    if plan.regions is not None and plan.status in ("optimal", "feasible"):
        seq = [int(plan.regions[0])]
        for r in plan.regions[1:]:
            if int(r) != seq[-1]:
                seq.append(int(r))
        print(f"region sequence: {' -> '.join(map(str, seq))}")
        report = jaxlns.check_plan(problem, plan)
        print(f"plan check (SPEC §1): {'valid' if report.valid else 'INVALID'}")
    fig = plot_problem(problem, [plan])
    save_figure(fig, out)
    print(f"figure: {out}")
    return EXIT_OK if plan.status in ("optimal", "feasible") else EXIT_NO_PLAN


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    d = sub.add_parser("demo", help="plan on a built-in problem and draw it",
                       description="Generate the built-in demo problem (average family, or "
                       "--family), plan on it with the default method, print the result and "
                       "write a figure (a 3-D family: two views side by side). Exit 0 with a "
                       "valid plan, 1 when none was found, 2 on bad input.")
    d.add_argument("--family", default="average", help="family of the problem (default "
                   "average; any of generate's, e.g. building3d)")
    d.add_argument("--seed", type=integer("--seed", 0), default=0, help="problem seed (default 0)")
    d.add_argument("--T", type=integer("--T", 5), default=50, help="waypoints (default 50, at "
                   "least 5)")
    d.add_argument("--time-limit", type=positive_float("--time-limit"), default=30.0,
                   help="seconds (default 30)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.add_argument("--out", default="jaxlns-demo.png", help="figure (default jaxlns-demo.png)")
    d.set_defaults(func=cmd_demo)

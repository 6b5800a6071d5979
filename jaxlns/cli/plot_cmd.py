"""``jaxlns plot``: a problem and plans as a PNG."""

from __future__ import annotations

import sys

from jaxlns.cli.common import (
    EXIT_OK,
    BadInput,
    out_path,
)
from jaxlns.plan import load_plan
from jaxlns.problem import load_problem


def cmd_plot(args) -> int:
    from jaxlns.plot import fails_check, plot_problem, save_figure

    out = out_path(args.out)
    if out.suffix.lower() != ".png":
        raise BadInput(f"{args.out}: --out: the figure is written as PNG; name it *.png")
    problem = load_problem(args.problem)
    plans = [load_plan(r) for r in args.results]
    for r, plan in zip(args.results, plans):
        if plan.x is not None and plan.x.shape != (problem.T, problem.nx):
            raise BadInput(
                f"{r}: x: shape {plan.x.shape} does not fit the problem ({problem.T}, {problem.nx})"
            )
    invalid = [fails_check(problem, plan) for plan in plans]  # checked once, drawn and said
    for r, plan, bad in zip(args.results, plans, invalid):
        # drawn anyway (the figure is how one looks at a broken plan), but never silently
        if plan.problem and plan.problem != problem.label():
            print(f"jaxlns: warning: {r}: problem: the plan is for {plan.problem!r}, not "
                  f"{problem.label()!r}", file=sys.stderr)
        if bad:
            print(f"jaxlns: warning: {r}: the plan fails `jaxlns check` (drawn dashed, "
                  f"marked INVALID)", file=sys.stderr)
    fig = plot_problem(problem, plans, show_graph=args.graph, invalid=invalid,
                       show_labels=args.labels)
    save_figure(fig, out)
    print(f"wrote {out}")
    return EXIT_OK


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    pl = sub.add_parser("plot", help="draw a problem and plans as PNG",
                        description="Draw the regions, obstacles (polygons, or a map's grid), "
                        "region graph, start/goal and any number of plans; above 40 regions the "
                        "region numbers and the graph are left out unless asked for. A plan that "
                        "fails `jaxlns check` is drawn dashed and marked INVALID, with a warning "
                        "on stderr; a plan of another problem gets a warning too. Exit 0 when "
                        "the figure is written, 2 on bad input.")
    pl.add_argument("problem", help="problem file")
    pl.add_argument("results", nargs="*", help="plan files to draw")
    pl.add_argument("--graph", dest="graph", action="store_true", default=None,
                    help="draw the region graph (default: up to 40 regions and 60 edges)")
    pl.add_argument("--no-graph", dest="graph", action="store_false",
                    help="leave out the region graph")
    pl.add_argument("--labels", dest="labels", action="store_true", default=None,
                    help="number the regions (default: up to 40 regions)")
    pl.add_argument("--no-labels", dest="labels", action="store_false",
                    help="leave out the region numbers")
    pl.add_argument("--out", required=True, help="figure to write (.png)")
    pl.set_defaults(func=cmd_plot)

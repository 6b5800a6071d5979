"""``jaxlns demo``: plan on a built-in problem and draw it."""

from __future__ import annotations

import time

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
    clock = time.perf_counter()
    # 1. a plan first: the search alone, until it converges (seconds), drawn at once
    first_limit = min(args.time_limit, FIRST_S)
    print(f"planning with {method} (up to {first_limit:g} s, then certifying in the rest of "
          f"the {args.time_limit:g} s limit) ...")
    options = {"certify": False} if method == "batched-lns" else {}
    plan = jaxlns.solve(problem, method=method, time_limit=first_limit, seed=args.seed,
                        progress=progress_enabled(args), **options)
    found = plan.status in ("optimal", "feasible")
    print(f"first plan after {time.perf_counter() - clock:.1f} s: {summary(plan)}")
    if found:
        _describe(problem, plan)
    _draw(problem, plan, out)
    # 2. its certificate: the MIQP from the plan, in the time left, until it proves the gap
    left = args.time_limit - (time.perf_counter() - clock)
    if found and plan.status != "optimal" and method == "batched-lns" and left >= 1.0:
        print(f"certifying with the MIQP (SCIP), warm-started from the plan, up to {left:.0f} "
              f"s ...")
        cert = jaxlns.solve(problem, method="miqp", time_limit=left, regions=plan.regions,
                            progress=progress_enabled(args))
        better = cert.objective is not None and cert.objective < plan.objective * (1 - 1e-9) \
            and jaxlns.check_plan(problem, cert).valid
        final = cert.replace(method=method) if better else plan.replace(
            status=cert.status if cert.status == "optimal" else plan.status,
            lower_bound=None if cert.lower_bound is None
            else min(cert.lower_bound, plan.objective))
        final = final.replace(runtime_s=time.perf_counter() - clock)
        print(f"after {final.runtime_s:.1f} s: {summary(final)}"
              + (" (the MIQP found a better plan)" if better else ""))
        if better:
            _describe(problem, final)
            _draw(problem, final, out)
        plan = final
    return EXIT_OK if plan.status in ("optimal", "feasible") else EXIT_NO_PLAN


#: the first phase's limit: batched-lns converges within it on the demo's problems
FIRST_S = 5.0


def _describe(problem, plan) -> None:
    seq = [int(plan.regions[0])]
    for r in plan.regions[1:]:
        if int(r) != seq[-1]:
            seq.append(int(r))
    print(f"region sequence: {' -> '.join(map(str, seq))}")
    report = jaxlns.check_plan(problem, plan)
    print(f"plan check (docs/spec.md §1): {'valid' if report.valid else 'INVALID'}")


def _draw(problem, plan, out) -> None:
    from jaxlns.plot import plot_problem, save_figure  # matplotlib

    save_figure(plot_problem(problem, [plan]), out)
    print(f"figure: {out}")


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    d = sub.add_parser("demo", help="plan on a built-in problem and draw it",
                       description="Generate the built-in demo problem (average family, or "
                       "--family), plan on it with the default method and draw the plan as "
                       "soon as the search has converged (seconds; a 3-D family: two views "
                       "side by side); then certify it with the MIQP, warm-started from it, in "
                       "the rest of the time limit, ending once the gap is proven. Exit 0 "
                       "with a valid plan, 1 when none was found, 2 on bad input.")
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

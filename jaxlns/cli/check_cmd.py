"""``jaxlns check``: a plan against the validity rule (docs/spec.md §1)."""

from __future__ import annotations

from jaxlns.cli.common import (
    EXIT_NO_PLAN,
    EXIT_OK,
)
from jaxlns.plan import check_plan, load_plan
from jaxlns.problem import load_problem


def cmd_check(args) -> int:
    problem = load_problem(args.problem)
    plan = load_plan(args.result)
    report = check_plan(problem, plan)
    if report.valid:
        print(f"valid: {plan.method} plan, objective {plan.objective:.9g} (status {plan.status})")
        return EXIT_OK
    print(f"invalid: {args.result} ({plan.method}, status {plan.status})")
    for f in report.failures:
        print(f"  - {f}")
    return EXIT_NO_PLAN


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    c = sub.add_parser("check", help="check a plan against SPEC §1",
                       description="Exit 0 when the plan is valid (dynamics, boundary states, "
                       "bounds, regions, stated objective, within SPEC §1 tolerances), else 1.")
    c.add_argument("problem", help="problem file")
    c.add_argument("result", help="plan file")
    c.set_defaults(func=cmd_check)

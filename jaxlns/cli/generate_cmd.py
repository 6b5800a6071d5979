"""``jaxlns generate``: a seeded problem of one family."""

from __future__ import annotations

from jaxlns.cli.common import (
    EXIT_OK,
    BadInput,
    integer,
    out_path,
)
from jaxlns.problem import save_problem


def cmd_generate(args) -> int:
    from jaxlns.envs import FAMILIES, generate

    if args.family not in FAMILIES:
        raise BadInput(f"--family: must be one of {', '.join(FAMILIES)}, got {args.family!r}")
    out = out_path(args.out)
    try:
        problem = generate(args.family, seed=args.seed, T=args.T, safety=args.safety)
    except (ValueError, RuntimeError) as e:  # RuntimeError: no feasible world was drawn
        raise BadInput(f"generate: {e}") from None
    save_problem(problem, out)
    print(
        f"wrote {out}: {problem.name}, {problem.n_regions} regions, T={problem.T}, "
        f"dt={problem.dt:.4g}, safety={problem.safety}"
    )
    return EXIT_OK


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    g = sub.add_parser("generate", help="write a seeded random problem",
                       description="Write a seeded problem of one family (same family, seed "
                       "and T give the same file, byte for byte).")
    g.add_argument("--family", required=True, help="simple (3-4 regions, one route), average "
                   "(6-10 regions, several routes), hard (12-30 regions, narrow passages), or "
                   "3-D: building3d (storeys, rooms, doors, shafts) or forest3d (trunks and "
                   "branches), 12-30 box regions each")
    g.add_argument("--seed", required=True, type=integer("--seed", 0), help="random seed (>= 0)")
    g.add_argument("--T", type=integer("--T", 2), default=100, help="number of waypoints "
                   "(default 100; the generated families need T >= 5)")
    g.add_argument("--safety", choices=("segment", "waypoint"), default="segment",
                   help="segment: every segment in one region (default); waypoint: the "
                   "report's eq. 7, waypoints only")
    g.add_argument("--out", required=True, help="problem file to write (JSON)")
    g.set_defaults(func=cmd_generate)

"""``jaxlns experiment report``: the report's experiments, rerun."""

from __future__ import annotations

from jaxlns.cli.common import (
    EXIT_OK,
    add_pool_options,
    out_dir,
    progress_enabled,
    ray_arg,
    say,
)
from jaxlns.experiment import run_report


def cmd_experiment(args) -> int:
    out = out_dir(args.out)
    doc = run_report(out, quick=args.quick, progress=progress_enabled(args),
                     log=lambda m: say(args, m), workers=args.workers, ray=ray_arg(args))
    print(f"wrote {out / 'report.md'} ({len(doc['tables'])} tables, {len(doc['figures'])} "
          f"figures) in {doc['seconds']:.0f} s")
    return EXIT_OK


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    e = sub.add_parser("experiment", help="rerun the report's experiments (tables, figures)",
                       description="Rerun the report's §4 experiments: Tables 1-2 (GAR LNS, "
                       "MIQP, TRPO, PPO on the average and simple environments) with "
                       "random-lns, batched-lns and the policy method beside them, and Figures "
                       "1, 2, 4-6, into a directory (report.md, report.json, PNGs). The full "
                       "run (T=100, MIQP 300 s, TRPO(300), PPO(500), PPO(1000)) states its "
                       "expected time first; --quick shrinks every budget (<= 5 min). Exit 0 when "
                       "the report is written, 2 on bad input, 130 when interrupted.")
    e.add_argument("name", choices=("report",), help="which experiment (report)")
    e.add_argument("--quick", action="store_true", help="small budgets (T=30, short limits)")
    add_pool_options(e, "the four method solves of each environment", 1,
                      note=", one after another; side by side they share the cores their "
                      "runtimes are measured on")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.add_argument("--out", required=True, help="directory to write (created if missing)")
    e.set_defaults(func=cmd_experiment)

"""``jaxlns batch``: many problems on a process pool or a Ray cluster."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from jaxlns import batch
from jaxlns.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_NO_PLAN,
    EXIT_OK,
    BadInput,
    add_pool_options,
    integer,
    out_dir,
    positive_float,
    progress_enabled,
    ray_arg,
    say,
)
from jaxlns.solve import METHODS, default_method


def cmd_batch(args) -> int:
    method = args.method or default_method()
    if method not in METHODS:
        raise BadInput(f"--method: {method!r} is not available in this build "
                       f"(available: {', '.join(sorted(METHODS))})")
    if args.problems and args.manifest:
        raise BadInput("give problem files or --manifest M.jsonl, not both")
    if not args.problems and not args.manifest:
        raise BadInput("no problems: give problem files or --manifest M.jsonl")
    try:
        options = json.loads(args.options) if args.options else {}
    except ValueError as e:
        raise BadInput(f"--options: not valid JSON ({e})") from None
    if not isinstance(options, dict):
        raise BadInput('--options: must be a JSON object, e.g. \'{"certify": false}\'')
    ray = ray_arg(args)
    if args.gpus_per_task and ray is None:
        raise BadInput("--gpus-per-task: GPUs are given to Ray tasks; add --ray")
    if args.policy and not Path(args.policy).exists():
        raise BadInput(f"{args.policy}: --policy: no such checkpoint")
    if method == "policy" and not args.policy and not args.manifest:
        raise BadInput("--policy: method 'policy' needs --policy CHECKPOINT")
    out = out_dir(args.out)
    defaults = batch.Task("", method, args.time_limit, args.seed, None, args.policy, options)
    try:
        entries = batch.read_manifest(args.manifest, defaults) if args.manifest else \
            [dataclasses.replace(defaults, problem=f) for f in args.problems]
    except batch.BatchInputError as e:
        raise BadInput(str(e)) from None
    if not entries:
        raise BadInput(f"{args.manifest}: no problems: the manifest has no lines")
    where = ("a local Ray instance" if args.ray == "" else f"the Ray cluster at {args.ray}") \
        if args.ray is not None else f"{args.workers or 'one per core'} worker process(es)"
    say(args, f"batch: {len(entries)} problems on {where} -> {out}")
    try:
        rep = batch.run_directory(entries, out, workers=args.workers, ray=ray,
                              retries=args.retries, gpus_per_task=args.gpus_per_task,
                              progress=progress_enabled(args))
    except batch.BatchInputError as e:
        raise BadInput(str(e)) from None
    except KeyboardInterrupt:
        print(f"jaxlns: interrupted: the finished problems' plans and {batch.SUMMARY} are kept in "
              f"{out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    valid = sum(d["status"] in ("optimal", "feasible") for d in rep.lines)
    print(f"batch: {len(rep.lines)} problems: {rep.solved} solved, {rep.skipped} finished "
          f"earlier, {valid} with a valid plan, {rep.failed} errors -> {out / batch.SUMMARY}")
    return EXIT_OK if rep.all_valid else EXIT_NO_PLAN


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    bt = sub.add_parser("batch", help="solve many problems, on a process pool or a Ray "
                        "cluster",
                        description="Solve many problems into a folder: DIR/<problem "
                        "label>.result.json per problem (jaxlns.result/1) and DIR/summary.jsonl "
                        "(one line per problem: problem, input, file, method, status, "
                        "objective, lower_bound, runtime_s, error, skipped). Each solve runs "
                        "in a worker process (--workers) or as a Ray task (--ray). Running the "
                        "same command again skips the problems with a complete plan for the "
                        "same method and solves the others; a worker that dies has its task "
                        "run again; a problem that is bad input or whose solve raises is "
                        "recorded with its error and the batch goes on. Exit 0 when every "
                        "problem has a valid plan, 1 when some has none, 2 on bad input for "
                        "the whole batch, 130 when interrupted (what is finished is kept).")
    bt.add_argument("problems", nargs="*", help="problem files (or --manifest)")
    bt.add_argument("--manifest", default=None, help="a JSON-lines file, one problem per line: "
                    '{"problem": "P.json", "method": ..., "time_limit": ..., "seed": ..., '
                    '"regions": [...], "policy": ..., "options": {...}} (paths relative to '
                    "the manifest's folder; what a line leaves out comes from the options "
                    "here)")
    bt.add_argument("--method", default=None, help="planning method (default batched-lns; "
                    "see `jaxlns solve --help`)")
    bt.add_argument("--time-limit", type=positive_float("--time-limit"), default=60.0,
                    help="seconds per problem (default 60)")
    bt.add_argument("--seed", type=integer("--seed", 0), default=0, help="random seed of every "
                    "solve (default 0)")
    bt.add_argument("--policy", default=None, help="policy checkpoint for --method policy")
    bt.add_argument("--options", default=None, help="the method's options as a JSON object, "
                    "for every problem, e.g. '{\"certify\": false}'")
    add_pool_options(bt, "the solves", None)
    bt.add_argument("--gpus-per-task", type=positive_float("--gpus-per-task"), default=0.0,
                    help="with --ray: GPUs each task asks for (a fraction shares one)")
    bt.add_argument("--retries", type=integer("--retries", 0), default=2,
                    help="re-runs of a task whose worker process died (default 2)")
    bt.add_argument("--quiet", action="store_true", help="no progress output")
    bt.add_argument("--out", required=True, help="directory to write (created if missing)")
    bt.set_defaults(func=cmd_batch)

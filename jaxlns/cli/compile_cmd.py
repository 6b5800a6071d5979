"""``jaxlns compile``: the batched solver compiled for problems' shapes."""

from __future__ import annotations

import time

from jaxlns.cli.common import (
    EXIT_OK,
    integer,
)
from jaxlns.problem import load_problem
from jaxlns.qp import compile_cache


def cmd_compile(args) -> int:
    from jaxlns.lns.batched import BatchedLNSOptions
    from jaxlns.qp import compiled  # its solver imports JAX

    opts = BatchedLNSOptions().solver_options()  # the shape batched-lns runs
    problems = [load_problem(f) for f in args.problems]  # all read before any compiles
    for f, problem in zip(args.problems, problems):
        key = compiled.shape_key(problem, args.batch, opts)
        was = compile_cache.is_cached(key)
        t0 = time.perf_counter()
        if not compiled.wait_compiled(problem, args.batch, timeout=3600.0, **opts):
            raise RuntimeError(f"{f}: the compilation did not finish in an hour")
        print(f"{f}: T={problem.T} (bucket {key[0]}), {problem.n_regions} regions, "
              f"{problem.safety} safety: {'in the cache, loaded' if was else 'compiled'} in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    return EXIT_OK


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    k = sub.add_parser("compile", help="compile the batched solver for problems' shapes",
                       description="Compile the batched QP solver for each problem's shape "
                       "into the persistent cache, in the foreground. A later `jaxlns solve` "
                       "of that shape (or of any problem with a T of the same bucket, the "
                       "same region count, most facets per region and safety mode) then runs "
                       "on it from 3 s of time limit up; without this, a solve under 20 s on "
                       "a new shape evaluates with Clarabel and leaves the compilation to a "
                       "background process. Exit 0 when every shape is compiled, 2 on bad "
                       "input.")
    k.add_argument("problems", nargs="+", help="problem files")
    k.add_argument("--batch", type=integer("--batch", 1), default=64,
                   help="candidates per batched call (default 64, batched-lns's)")
    k.set_defaults(func=cmd_compile)

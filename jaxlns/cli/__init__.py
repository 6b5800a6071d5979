"""The ``jaxlns`` command (SPEC §4). The only package that prints or exits:
one module per command, each declaring its options beside its handler.

Exit codes: 0 success; 1 no valid plan found (for ``check``: the plan is invalid); 2 bad input
(one line on stderr naming the file and the field, nothing written); 3 an internal error (one
line; set JAXLNS_DEBUG=1 for the traceback); 130 interrupted.
"""

from __future__ import annotations

import argparse
import enum
import gc
import os
import signal
import sys
import threading

from jaxlns.batch import compilation_cache_env
from jaxlns.cli import (
    batch_cmd,
    bound_cmd,
    check_cmd,
    compile_cmd,
    demo_cmd,
    experiment_cmd,
    generate_cmd,
    map_cmd,
    plot_cmd,
    solve_cmd,
    train_cmd,
)
from jaxlns.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_NO_PLAN,
    EXIT_OK,
    BadInput,
    Parser,
)
from jaxlns.options import OptionError
from jaxlns.problem import ProblemError
from jaxlns.qp import compile_cache

__all__ = ["EXIT_BAD_INPUT", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "EXIT_NO_PLAN", "EXIT_OK",
           "build_parser", "entry", "main"]

#: the commands in the order ``jaxlns --help`` lists them
COMMANDS = (generate_cmd, solve_cmd, check_cmd, bound_cmd, compile_cmd, plot_cmd, train_cmd,
            experiment_cmd, batch_cmd, map_cmd, demo_cmd)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="jaxlns",
        description="Plan robot trajectories through a union of convex safe regions (MIQP), "
        "fast: batched fixed-assignment QPs in JAX, large neighbourhood search, MIQP "
        "certification. Files follow jaxlns.problem/1 and jaxlns.result/1.",
        epilog="Exit codes: 0 success, 1 no valid plan (check: invalid plan), 2 bad input, "
        "3 internal error, 130 interrupted.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True

    for command in COMMANDS:
        command.add_parser(sub)
    return p


#: the file names of the import system's frames, and of enum's, which nanobind's enums call
#: from C++
_IMPORTING = ("<frozen importlib._bootstrap>", "<frozen importlib._bootstrap_external>",
              enum.__file__)


def _unraisable(frame) -> bool:
    """True when ``frame`` runs where a KeyboardInterrupt must not be raised: where Python
    ignores exceptions ("Exception ignored in": a gc callback, JAX registers one, or a
    ``__del__``), where it would be lost; or inside an import, where an extension module's
    initialisation may be calling Python from C++ (nanobind's enums set their attributes
    so), and an exception there ends the process (``std::terminate``: exit -6)."""

    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        code = frame.f_code
        if code in codes or code.co_name == "__del__" or code.co_filename in _IMPORTING:
            return True
        frame = frame.f_back
    return False


#: the signals :func:`_on_interrupt` turned into KeyboardInterrupt, the last one last
_raised: list[int] = []


def _redeliver(signum: int) -> None:
    """The signal again, 50 ms later, as a real signal (it also wakes a blocking sleep)."""
    threading.Timer(0.05, os.kill, args=(os.getpid(), signum)).start()


def _on_interrupt(signum, frame):
    """SIGINT/SIGTERM end a run like Ctrl-C: KeyboardInterrupt, which the solvers turn into
    their incumbent. Never raised inside a gc callback or ``__del__`` (it would be swallowed
    and the run would go on to its time limit) nor inside an import (:func:`_unraisable`):
    re-delivered 50 ms later instead."""
    if _unraisable(frame):
        _redeliver(signum)
        return
    _raised.append(signum)
    raise KeyboardInterrupt


def _lost_interrupts(previous):
    """A ``sys.unraisablehook`` that catches what :func:`_unraisable` cannot see: a
    KeyboardInterrupt of :func:`_on_interrupt` swallowed where Python ignores exceptions (a
    weakref callback, an extension's callback) is re-delivered as its signal, not printed;
    everything else goes to ``previous``."""

    def hook(unraisable):
        if _raised and unraisable.exc_type is not None \
                and issubclass(unraisable.exc_type, KeyboardInterrupt):
            _redeliver(_raised[-1])
            return
        previous(unraisable)

    hook.jaxlns_lost_interrupts = True
    return hook


#: set by :func:`entry` (the ``jaxlns`` command): the process ends with its command
_EXITS_AFTER_COMMAND = False


def compilation_cache() -> None:
    """JAX's persistent compilation cache: a second run of the same shape does not compile
    (``jaxlns batch``'s workers share it)."""

    for k, v in compilation_cache_env().items():
        os.environ.setdefault(k, v)


def _one_line(msg: str) -> str:
    """A message as exactly one line: a file name or argument may hold a line break."""
    return msg.replace("\r", "\\r").replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:

    compilation_cache()
    try:
        signal.signal(signal.SIGTERM, _on_interrupt)  # SIGTERM ends a run like Ctrl-C
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _on_interrupt)
        if not getattr(sys.unraisablehook, "jaxlns_lost_interrupts", False):
            sys.unraisablehook = _lost_interrupts(sys.unraisablehook)
    except ValueError:  # not the main thread (e.g. called from a worker)
        pass
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if _EXITS_AFTER_COMMAND and args.command in ("solve", "demo"):
            # one solve, then the process ends: a compilation it cannot finish is lost
            # (train and experiment solve many times in one process and compile as the API)
            compile_cache.EXITS_AFTER_SOLVE = True
        return args.func(args)
    except (BadInput, ProblemError, OptionError) as e:  # OptionError: a method's bad option
        print(f"jaxlns: error: {_one_line(str(e))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("jaxlns: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as e:  # --help
        return int(e.code or 0)
    except Exception as e:
        if os.environ.get("JAXLNS_DEBUG"):
            raise
        print(f"jaxlns: internal error: {type(e).__name__}: {_one_line(str(e))[:300]}",
              file=sys.stderr)
        return EXIT_INTERNAL


def entry() -> None:
    global _EXITS_AFTER_COMMAND
    _EXITS_AFTER_COMMAND = True
    code = main()
    # leave at once: a background JAX compilation (batched-lns starts one) must not hold the
    # process after the plan is written
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

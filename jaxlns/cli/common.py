"""What the commands share: exit codes, bad input, argument types and checks, output
paths, progress messages, the pool options and the one-line summary of a plan."""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path

from jaxlns.batch import ray_available

EXIT_OK, EXIT_NO_PLAN, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class BadInput(Exception):
    """Raised for bad command-line input; printed as one line, exit 2."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit code 2."""

    def error(self, message: str):
        raise BadInput(f"{self.prog}: {message} (see {self.prog} --help)")


def positive_float(name: str):
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {s!r}")
        return v

    return parse


def integer(name: str, minimum: int | None = None):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
        if minimum is not None and v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {v}")
        return v

    return parse


def _integers(s: str, expected: str) -> list[int]:
    """The comma-separated integers of ``s``; ``expected`` says what the option takes."""
    try:
        return [int(t) for t in s.replace(" ", "").split(",") if t != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{expected}, got {s[:40]!r}") from None


def region_list(s: str) -> list[int]:
    out = _integers(s, "--regions must be comma-separated integers like 0,0,1,2")
    big = [v for v in out if abs(v) >= 2**31]  # numpy would make an object array of them
    if big:
        raise argparse.ArgumentTypeError(f"{str(big[0])[:20]} is not a region index")
    return out


def route_list(s: str) -> list[int]:
    out = _integers(s, "--route must be comma-separated region indices like 3,7,12")
    if not out:
        raise argparse.ArgumentTypeError("--route: no region given")
    if any(abs(v) >= 2**31 for v in out):
        raise argparse.ArgumentTypeError("--route: a region index is out of range")
    return out


def out_path(path: str, flag: str = "--out") -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise BadInput(f"{path}: {flag}: is a directory, expected a file name")
    if not parent.is_dir():
        raise BadInput(f"{path}: {flag}: directory {str(parent)!r} does not exist")
    if not writable(parent):
        raise BadInput(f"{path}: {flag}: directory {str(parent)!r} is not writable")
    return p


def writable(directory: Path) -> bool:
    """Whether a file can be created in ``directory``: tried, not asked (``os.access`` says
    yes to root everywhere, even in /proc, and the write would fail after a long run)."""
    if not os.access(directory, os.W_OK):
        return False
    try:
        with tempfile.TemporaryFile(dir=directory):
            return True
    except OSError:
        return False


def out_dir(path: str) -> Path:
    """An output directory: an existing one, or one that can be created, writable."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise BadInput(f"{path}: --out: exists and is not a directory")
    if not out.parent.is_dir():
        raise BadInput(f"{path}: --out: directory {str(out.parent)!r} does not exist")
    where = out if out.is_dir() else out.parent
    if not writable(where):
        raise BadInput(f"{path}: --out: directory {str(where)!r} is not writable")
    return out


def floats(flag: str, n: tuple[int, ...]):
    def parse(values: list[str]) -> list[float]:
        try:
            v = [float(s) for s in values]
        except ValueError:
            raise BadInput(f"{flag}: expected numbers, got {' '.join(values)!r}") from None
        if len(v) not in n or not all(math.isfinite(x) for x in v):
            want = " or ".join(str(k) for k in n)
            raise BadInput(f"{flag}: expected {want} finite numbers, got {' '.join(values)!r}")
        return v

    return parse


def progress_enabled(args) -> bool:
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def say(args, msg: str) -> None:
    """A progress message: on stderr only when progress output is on (SPEC §4: off with
    --quiet and whenever stderr is not a terminal)."""
    if progress_enabled(args):
        print(msg, file=sys.stderr)


def add_pool_options(parser: argparse.ArgumentParser, what: str, workers: int | None,
                      note: str = "") -> None:
    """--workers and --ray: where ``what`` runs (:func:`jaxlns.batch.run_tasks`)."""
    default = "one per core" if workers is None else workers
    parser.add_argument("--workers", type=integer("--workers", 1), default=workers,
                        help=f"worker processes for {what} (default {default}; 1: in this "
                        f"process{note}); with --ray alone, the CPUs of the local Ray instance")
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help=f"run {what} as Ray tasks (one CPU each) on the cluster at ADDRESS "
                        "(e.g. auto, or HEAD:6379); --ray alone starts a local instance; "
                        "needs pip install -e '.[ray]'")


def ray_arg(args) -> str | bool | None:
    """The ``ray`` argument of :func:`jaxlns.batch.run_tasks` from --ray; bad input when Ray
    is not installed."""

    if args.ray is None:
        return None
    if not ray_available():
        raise BadInput("--ray: Ray is not installed: pip install -e '.[ray]'")
    return args.ray or True


def summary(plan) -> str:
    parts = [f"{plan.method}: {plan.status}"]
    if plan.objective is not None:
        parts.append(f"objective {plan.objective:.6g}")
    if plan.lower_bound is not None:
        parts.append(f"lower bound {plan.lower_bound:.6g}")
        if plan.gap is not None:
            parts.append(f"gap {100 * plan.gap:.2f}%")
    parts.append(f"{plan.runtime_s:.2f} s")
    if plan.status == "error" and plan.stats.get("error"):
        parts.append(f"({plan.stats['error']})")
    return ", ".join(parts)

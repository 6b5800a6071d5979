"""When a short-lived process should compile the batched solver, and the detached child that
compiles for the next run (host side: files and a child process, no JAX here; the compilation
itself is :mod:`jaxlns.qp.compiled`).

JAX compiles the batched solver once per problem shape: 5-10 s on 2 CPU cores, about 0.5 s
when JAX's persistent cache (the CLI keeps one) already holds it and its exported module
(:mod:`jaxlns.qp.batched.exported`) spares the tracing. A ``jaxlns solve`` that leaves before
its background compilation is done loses that work (the cache is written only when the
compilation ends), and meanwhile the compilation halves what Clarabel evaluates: measured on
fresh hard T=50 shapes at ``--time-limit 5``, 80-226 candidates instead of 429-503. So a
process that exits after its solve (:data:`EXITS_AFTER_SOLVE`, set by the CLI) compiles only
when the time limit leaves room for it: :data:`MIN_LIMIT_S`, or :data:`MIN_LIMIT_CACHED_S`
when the shape is known to be cached (a marker written beside JAX's cache after each
compilation, named by the shape, the versions of jax and jaxlib and the package's source;
:data:`MIN_LIMIT_CACHED_NO_EXPORT_S` with ``JAXLNS_EXPORT=0``). Otherwise Clarabel has the
CPU, and, for a shape not cached yet, a detached child at the lowest priority (``nice 19``,
one at a time) compiles it for the next run. ``JAXLNS_PRECOMPILE=0`` turns the child off;
``JAXLNS_COMPILE=always`` (every search compiles at once) or ``never`` overrides the rule.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

from jaxlns.problem import save_problem

#: set by the CLI: the process ends when its solve does, so an unfinished compilation is lost
EXITS_AFTER_SOLVE = False
#: a limit this long leaves a cold compilation (5-10 s alone, over 8 s beside Clarabel on
#: 2 cores) time to pay off within the run
MIN_LIMIT_S = 20.0
#: the same when the persistent cache holds the shape: importing JAX and loading the exported
#: solver take about 1 s beside Clarabel (bench/short_runs.py --cached, hard T=50, 2-core AMD
#: EPYC VM): at a 1 s limit they do not finish and Clarabel alone is better on 6 of 6, at 2 s
#: loading is better on 4 and worse on 1, at 3 s better on 5 and worse on none
MIN_LIMIT_CACHED_S = 3.0
#: the same with the exported modules off (``JAXLNS_EXPORT=0``): tracing and lowering the solver
#: add about 1.5-2 s
MIN_LIMIT_CACHED_NO_EXPORT_S = 7.0


def exports_on() -> bool:
    """Whether the batched solver's exported modules are used (:mod:`jaxlns.qp.batched.
    exported`; ``JAXLNS_EXPORT=0`` turns them off)."""
    return os.environ.get("JAXLNS_EXPORT", "1") != "0"


def marker_dir() -> str | None:
    """Where the markers live: beside JAX's persistent cache, None when there is none."""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    return None if not cache else os.path.normpath(cache) + "-shapes"


_SOURCE: list = []  # the package source's digest, computed once


def source_digest() -> str:
    """sha1 of the ``jaxlns`` package's Python source: what a marker and an exported solver
    module (:mod:`jaxlns.qp.batched.exported`) belong to, so that a changed solver is never
    taken for a cached one."""
    if not _SOURCE:
        h = hashlib.sha1()
        root = Path(__file__).resolve().parents[1]
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        _SOURCE.append(h.hexdigest())
    return _SOURCE[0]


def _name(key: tuple) -> str:
    try:
        versions = (metadata.version("jax"), metadata.version("jaxlib"))
    except metadata.PackageNotFoundError:  # pragma: no cover
        versions = ()
    return hashlib.sha1(repr((key, versions, source_digest())).encode()).hexdigest()


def is_cached(key: tuple) -> bool:
    d = marker_dir()
    return d is not None and os.path.exists(os.path.join(d, _name(key)))


def mark_cached(key: tuple) -> None:
    """Record that JAX's persistent cache now holds the compilation of ``key``."""
    d = marker_dir()
    if d is None:
        return
    try:
        os.makedirs(d, exist_ok=True)
        with open(os.path.join(d, _name(key)), "w") as f:
            f.write(repr(key) + "\n")
    except OSError:
        pass


def worth_compiling(key: tuple, time_limit: float | None) -> bool:
    """Whether a search with ``time_limit`` should compile the batched solver now
    (``JAXLNS_COMPILE=always`` or ``never`` overrides the rule, in any process)."""
    force = os.environ.get("JAXLNS_COMPILE", "auto")
    if force in ("always", "never"):
        return force == "always"
    if not EXITS_AFTER_SOLVE or time_limit is None or time_limit >= MIN_LIMIT_S:
        return True
    cached = MIN_LIMIT_CACHED_S if exports_on() else MIN_LIMIT_CACHED_NO_EXPORT_S
    return time_limit >= cached and is_cached(key)


def _lock_path(d: str) -> str:
    return os.path.join(d, "precompile.lock")


def try_lock(d: str):
    """An open file holding the child's lock, or None if another child holds it."""
    import fcntl  # POSIX only (the caller catches its ImportError)

    os.makedirs(d, exist_ok=True)
    f = open(_lock_path(d), "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        return None
    return f


def wait_for_child(timeout: float = 600.0) -> bool:
    """Block until no detached child is compiling (benchmarks call this between runs, so a
    run does not start beside one); False if ``timeout`` seconds pass first."""

    d = marker_dir()
    if d is None:
        return True
    deadline = time.monotonic() + timeout
    while True:
        held = try_lock(d)
        if held is not None:
            held.close()
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.2)


def precompile_detached(key: tuple, problem, batch: int, options: dict) -> bool:
    """Start the detached child that compiles ``problem``'s shape (``key``) into the
    persistent cache, unless that is off, impossible (no cache), done already or another
    child is busy; True if started."""
    d = marker_dir()
    if d is None or os.environ.get("JAXLNS_PRECOMPILE", "1") == "0" \
            or os.environ.get("JAXLNS_COMPILE") == "never" or is_cached(key):
        return False
    try:
        args = json.dumps({"batch": int(batch), "options": options})
        held = try_lock(d)
        if held is None:  # a child is compiling another shape: no second one
            return False
        held.close()

        fd, path = tempfile.mkstemp(prefix="problem-", suffix=".json", dir=d)
        os.close(fd)
        save_problem(problem, path)
        subprocess.Popen([sys.executable, "-m", "jaxlns.qp.compiled", path, args],
                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)
        return True
    except (OSError, TypeError, ValueError, ImportError):  # ImportError: no fcntl (Windows)
        return False

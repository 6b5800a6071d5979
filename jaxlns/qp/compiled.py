"""The batched solver's compilation for one problem shape: once per shape and process.

JAX compiles :func:`jaxlns.solve_fixed_batch` once per problem shape (:func:`shape_key`). A
search asks :func:`ready` for the event that is set when its shape is compiled: a shape this
process has compiled is ready at once, one being compiled shares that compilation's event,
and a new one starts compiling in a background thread, unless
:func:`jaxlns.qp.compile_cache.worth_compiling` says that a short run in a process that exits
after its solve should leave it to the detached child, which ``python -m
jaxlns.qp.compiled`` runs (:func:`_child`). :func:`wait_compiled` blocks until a shape is
compiled (``jaxlns compile``, the child, benchmarks of warm latency).

Only the compilation thread and :func:`solve_batch` import JAX, on first use.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import numpy as np

from jaxlns.assignment import default_assignment
from jaxlns.problem import Problem, load_problem
from jaxlns.qp import compile_cache
from jaxlns.qp.arrays import padded_horizon

#: shapes the batched solver has been compiled for in this process (see shape_key), and
#: those being compiled now (shape -> the event set when done): one compilation per shape
_COMPILED: set = set()
_COMPILING: dict = {}
_FAILED: dict = {}  # shape key -> the error of its last compilation
_LOCK = threading.Lock()
#: the batched solver's options in jaxlns's own searches (batched-lns, a map policy's fast
#: path): T padded to its bucket, so one compilation serves every T of the bucket
SEARCH_OPTIONS = {"buckets": True}


def shape_key(problem: Problem, batch: int, opts: dict) -> tuple:
    """What the batched solver's compilation depends on: sizes (the position dimension
    among them), safety mode, which bounds exist, the batch and the solver options ``opts``
    (fields of ``BatchOptions``)."""
    m_max = max(len(r.b) for r in problem.regions)
    T = padded_horizon(problem.T, bool(opts.get("buckets", False)))
    return (T, problem.nx, problem.nu, problem.safety, problem.n_regions, m_max,
            problem.dim, problem.u_max is None, problem.v_max is None, batch,
            tuple(sorted(opts.items())))


def solve_batch(problem: Problem, regions: np.ndarray, batch: int, **options):
    """The QPs of ``regions`` on :class:`jaxlns.qp.batched.BatchSolver` at ``batch`` (every
    call padded to that one shape), imported on the first call (importing JAX takes 0.5 s,
    once per process)."""
    from jaxlns.qp.batched import BatchSolver

    return BatchSolver(problem, batch, **options).solve(regions)


def ready(problem: Problem, batch: int, opts: dict,
          time_limit: float | None = None) -> threading.Event:
    """The event set once the batched solver is compiled for ``problem``'s shape at ``batch``
    with the solver options ``opts``; starts that compilation when no one has.

    ``time_limit``: the calling search's, for the CLI's short-run rule
    (:func:`jaxlns.qp.compile_cache.worth_compiling`): when the run is too short to gain from
    compiling, the event is never set (the search keeps to Clarabel) and a detached child
    compiles a shape not cached yet for the next run. None always compiles."""
    key = shape_key(problem, batch, opts)
    with _LOCK:
        if key in _COMPILED:  # this process has compiled the shape: no warm-up
            done = threading.Event()
            done.set()
            return done
        if key in _COMPILING:  # an earlier search is compiling it: share its wait
            return _COMPILING[key]
        if time_limit is not None and not compile_cache.worth_compiling(key, time_limit):
            # a search too short to gain from compiling in a process that exits after it:
            # Clarabel keeps the CPU, a detached child compiles a shape not cached
            compile_cache.precompile_detached(key, problem, batch, opts)
            return threading.Event()
        done = _COMPILING[key] = threading.Event()
        _FAILED.pop(key, None)
        # not a daemon: a daemon thread inside XLA at interpreter exit aborts the process
        threading.Thread(target=_compile, args=(key, problem, batch, opts, done),
                         daemon=False).start()
        return done


def _compile(key: tuple, problem: Problem, batch: int, opts: dict,
             done: threading.Event) -> None:
    try:
        a = default_assignment(problem)  # any assignment: the shape is what compiles
        solve_batch(problem, a[None], batch, **opts)
    except Exception as e:  # the batched path is then never used; Clarabel carries on
        with _LOCK:
            _COMPILING.pop(key, None)  # a later search tries again
            _FAILED[key] = f"{type(e).__name__}: {e}"  # wait_compiled stops waiting
        return
    with _LOCK:
        _COMPILED.add(key)
        _COMPILING.pop(key, None)
    compile_cache.mark_cached(key)
    done.set()


def wait_compiled(problem: Problem, batch: int = 64, timeout: float = 600.0,
                  **options) -> bool:
    """Block until the batched solver is compiled for ``problem``'s shape at ``batch`` (and
    the batched-solver ``options``, fields of ``BatchOptions``), starting that compilation if
    no search has, whatever the CLI's short-run rule (``jaxlns compile`` and the precompiling
    child call this); False if ``timeout`` seconds pass first; RuntimeError (at once, not
    after ``timeout``) if the compilation raises. A search started before then runs on
    Clarabel while it waits, so benchmarks of warm latency call this first."""

    done = ready(problem, batch, options)
    key = shape_key(problem, batch, options)
    end = time.monotonic() + timeout
    while not done.wait(min(0.5, max(0.0, end - time.monotonic()))):
        err = _FAILED.get(key)
        if err is not None:  # the compilation raised: it will never be ready
            raise RuntimeError(f"the batched solver did not compile: {err}")
        if time.monotonic() >= end:
            return False
    return True


def wait_all(timeout: float = 600.0) -> bool:
    """Block until no background compilation of this process is running (those started
    before the call); False if ``timeout`` seconds pass first."""
    end = time.monotonic() + timeout
    with _LOCK:
        events = list(_COMPILING.values())
    return all(e.wait(max(0.0, end - time.monotonic())) for e in events)


def is_compiled(problem: Problem, batch: int, opts: dict) -> bool:
    """Whether this process has compiled the batched solver for ``problem``'s shape at
    ``batch`` with the solver options ``opts`` (a search of that shape waits for nothing)."""
    with _LOCK:
        return shape_key(problem, batch, opts) in _COMPILED


def _child(path: str, args: str) -> None:
    """The detached child of :func:`jaxlns.qp.compile_cache.precompile_detached`: at the
    lowest priority and holding the child's lock, compile the shape of the problem file
    ``path`` (deleted afterwards) with the batch and options of ``args`` (JSON)."""
    os.nice(19)
    d = compile_cache.marker_dir()
    held = compile_cache.try_lock(d) if d else None
    try:
        if held is None:
            return

        problem = load_problem(path)
        a = json.loads(args)
        wait_compiled(problem, a["batch"], timeout=1800.0, **a["options"])
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2])
    sys.stdout.flush()
    os._exit(0)  # the compilation thread has finished (or failed): nothing left to wait for

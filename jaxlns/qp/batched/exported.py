"""The jitted batch (:func:`~jaxlns.qp.batched.solver.solve_jit`) kept as a serialized module
beside JAX's persistent compilation cache, so that a new process skips tracing and lowering.

JAX's persistent cache keeps the compiled executable, but each process still traces and lowers
the solver to look its key up: 1.4 s of a fresh ``jaxlns solve --method bnb`` at T = 20 on a
2-core CPU, against 0.4 s to load the executable. :func:`call` solves one batch as ``solve_jit``
does; where a persistent cache is configured (``jax_compilation_cache_dir``, which the ``jaxlns``
command sets) it exports the solver of each new signature once with :mod:`jax.export`
(StableHLO, about 0.1 MB a shape) into ``<cache>-exported/``, and a later process deserializes
it (milliseconds) and compiles it, a persistent-cache hit. The file's name hashes everything the
module depends on: the static (sizes and options), the shapes and dtypes of the data, the
versions of jax and jaxlib, the export platform, and the source of the ``jaxlns`` package.
Anything that fails (no cache, no ``flatbuffers``, a file that does not load or run) falls
back to ``solve_jit``; a file that does not run is removed.
``JAXLNS_EXPORT=0`` turns the files off; ``JAXLNS_EXPORT_DIR`` puts them elsewhere.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import threading
from pathlib import Path

import jax
import jaxlib
import numpy as np

from jaxlns.qp.batched.data import SolverData, SolverStatic
from jaxlns.qp.batched.solver import Solved, solve_device, solve_jit
from jaxlns.qp.compile_cache import exports_on, source_digest

#: signature -> the jitted deserialized solver, or None where this process uses solve_jit
_FNS: dict = {}
#: signature -> the lock its first caller holds while loading or exporting it (one shape's
#: export never holds up another's)
_LOCKS: dict = {}
_LOCK = threading.Lock()


def export_dir() -> Path | None:
    """Where the exported solvers live: ``JAXLNS_EXPORT_DIR`` if set, else
    ``<jax_compilation_cache_dir>-exported``; None when neither is set or ``JAXLNS_EXPORT=0``."""
    if not exports_on():
        return None
    if os.environ.get("JAXLNS_EXPORT_DIR"):
        return Path(os.environ["JAXLNS_EXPORT_DIR"])
    cache = jax.config.jax_compilation_cache_dir
    return Path(os.path.normpath(cache) + "-exported") if cache else None


def _aval(a) -> tuple:
    if hasattr(a, "dtype"):
        return (tuple(np.shape(a)), str(a.dtype), bool(getattr(a, "weak_type", False)))
    return (tuple(np.shape(a)), str(np.result_type(a)), True)  # a Python scalar: weak


def file_name(sig: tuple) -> str:
    """The exported module's file name for a signature (:func:`signature`)."""
    st, tdef, leaves, s = sig
    key = repr((st, str(tdef), leaves, s, jax.__version__, jaxlib.__version__,
                jax.export.default_export_platform(), bool(jax.config.jax_enable_x64),
                source_digest()))
    return hashlib.sha1(key.encode()).hexdigest() + ".jaxexport"


def signature(data: SolverData, st: SolverStatic, s) -> tuple:
    """What the exported module of one batch call depends on in this process: the static, the
    data's tree and its leaves' shapes, dtypes and weak types, and those of ``s``."""
    leaves, tdef = jax.tree_util.tree_flatten(data)
    return _signature(st, tdef, leaves, s)


def _signature(st: SolverStatic, tdef, leaves: list, s) -> tuple:
    return (st, tdef, tuple(_aval(a) for a in leaves), _aval(s))


def _write(path: Path, blob: bytes) -> None:
    """``blob`` into ``path`` atomically (a concurrent reader sees the whole file or none),
    readable by every user of a shared cache; nothing left behind if it fails."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load(path: Path, data: SolverData, st: SolverStatic, s):
    """The jitted solver deserialized from ``path`` (a function of the data's leaves and
    ``s``), exported there first if it is not there yet or does not load."""
    from jax import export

    leaves, tdef = jax.tree_util.tree_flatten(data)
    try:
        exp = export.deserialize(bytearray(path.read_bytes()))
        if export.default_export_platform() not in exp.platforms:
            exp = None  # another platform's module under this name: export again
    except Exception:  # none yet, or a truncated or foreign file: export (again)
        exp = None
    if exp is None:
        def flat(leaves, s):
            return tuple(solve_device(jax.tree_util.tree_unflatten(tdef, leaves), st, s))

        exp = export.export(jax.jit(flat))(leaves, s)
        try:
            _write(path, exp.serialize())
        except Exception:  # a read-only or full disk: this process still runs the module
            pass
    return jax.jit(exp.call)


def _first(sig: tuple, d: Path, data: SolverData, st: SolverStatic, s):
    """The first call of a signature in this process: load (or export) its module and run
    it, falling back to ``solve_jit`` (and removing a file that does not run) on any error."""
    path = d / file_name(sig)
    try:
        fn = load(path, data, st, s)
        out = Solved(*fn(jax.tree_util.tree_leaves(data), s))
    except Exception:  # not exportable here, or a module that does not run: jit as before
        _FNS[sig] = None
        try:
            path.unlink()
        except OSError:
            pass
        return solve_jit(data, st, s)
    _FNS[sig] = fn
    return out


def call(data: SolverData, st: SolverStatic, s) -> Solved:
    """``solve_jit(data, st, s)``, through the exported module where there is a cache."""
    d = export_dir()
    if d is None:
        return solve_jit(data, st, s)
    leaves, tdef = jax.tree_util.tree_flatten(data)  # once per call: the hot path
    try:
        sig = _signature(st, tdef, leaves, s)
    except Exception:  # a leaf of no array type: the jitted solver takes it as it did
        return solve_jit(data, st, s)
    fn = _FNS.get(sig, False)
    if fn is False:
        with _LOCK:
            lock = _LOCKS.setdefault(sig, threading.Lock())
        with lock:
            fn = _FNS.get(sig, False)
            if fn is False:
                return _first(sig, d, data, st, s)
    if fn is None:
        return solve_jit(data, st, s)
    return Solved(*fn(leaves, s))

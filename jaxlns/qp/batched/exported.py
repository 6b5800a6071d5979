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
versions of jax and jaxlib, the backend, and the source of the ``jaxlns`` package. Anything
that fails (no cache, no ``flatbuffers``, a file from elsewhere) falls back to ``solve_jit``.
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

#: signature -> the jitted deserialized solver, or None where this process uses solve_jit
_FNS: dict = {}
_LOCK = threading.Lock()
_SOURCE: list = []  # the package source's digest, computed once


def export_dir() -> Path | None:
    """Where the exported solvers live: ``JAXLNS_EXPORT_DIR`` if set, else
    ``<jax_compilation_cache_dir>-exported``; None when neither is set or ``JAXLNS_EXPORT=0``."""
    if os.environ.get("JAXLNS_EXPORT", "1") == "0":
        return None
    if os.environ.get("JAXLNS_EXPORT_DIR"):
        return Path(os.environ["JAXLNS_EXPORT_DIR"])
    cache = jax.config.jax_compilation_cache_dir
    return Path(os.path.normpath(cache) + "-exported") if cache else None


def source_digest() -> str:
    """sha1 of the ``jaxlns`` package's Python source: a changed solver never loads an old
    module."""
    if not _SOURCE:
        h = hashlib.sha1()
        root = Path(__file__).resolve().parents[2]
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        _SOURCE.append(h.hexdigest())
    return _SOURCE[0]


def _aval(a) -> tuple:
    return (tuple(np.shape(a)), str(a.dtype), bool(getattr(a, "weak_type", False)))


def file_name(sig: tuple) -> str:
    """The exported module's file name for a signature (:func:`call`'s)."""
    st, tdef, leaves, s = sig
    key = repr((st, str(tdef), leaves, s, jax.__version__, jaxlib.__version__,
                jax.default_backend(), bool(jax.config.jax_enable_x64), source_digest()))
    return hashlib.sha1(key.encode()).hexdigest() + ".jaxexport"


def signature(data: SolverData, st: SolverStatic, s) -> tuple:
    """What the exported module of one batch call depends on in this process: the static, the
    data's tree and its leaves' shapes, dtypes and weak types, and those of ``s``."""
    leaves, tdef = jax.tree_util.tree_flatten(data)
    return (st, tdef, tuple(_aval(a) for a in leaves), _aval(s))


def load(path: Path, data: SolverData, st: SolverStatic, s):
    """The jitted solver deserialized from ``path`` (a function of the data's leaves and
    ``s``), exported there first if it is not there yet or does not load."""
    from jax import export

    leaves, tdef = jax.tree_util.tree_flatten(data)
    try:
        exp = export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # none yet, or a truncated or foreign file: export (again)
        exp = None
    if exp is None:
        def flat(leaves, s):
            return tuple(solve_device(jax.tree_util.tree_unflatten(tdef, leaves), st, s))

        exp = export.export(jax.jit(flat))(leaves, s)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(exp.serialize())
            os.replace(tmp, path)  # atomic: a concurrent reader sees the whole file or none
        except OSError:  # a read-only or full disk: this process still runs the module
            pass
    return jax.jit(exp.call)


def call(data: SolverData, st: SolverStatic, s) -> Solved:
    """``solve_jit(data, st, s)``, through the exported module where there is a cache."""
    d = export_dir()
    if d is None:
        return solve_jit(data, st, s)
    sig = signature(data, st, s)
    fn = _FNS.get(sig, False)
    if fn is False:
        with _LOCK:
            fn = _FNS.get(sig, False)
            if fn is False:
                try:
                    fn = load(d / file_name(sig), data, st, s)
                except Exception:  # not exportable here (or no flatbuffers): jit as before
                    fn = None
                _FNS[sig] = fn
    if fn is None:
        return solve_jit(data, st, s)
    return Solved(*fn(jax.tree_util.tree_leaves(data), s))

"""The host entry points: :func:`solve_fixed_batch` (docs/spec.md §5: split into chunks,
padded, sharded over the local devices, results as numpy arrays), :class:`BatchSolver` (one
problem's solver at a fixed batch size, for searches that call it many times, and its queries)
and :func:`make_batch_evaluator` (a jitted device-side evaluator for inner loops).

Code that runs under ``jax.jit`` calls the device function itself:
``jaxlns.qp.batched.solver.solve_device(data, static, regions)``, with ``data`` and ``static``
those of a :class:`BatchSolver` (or :func:`prepared`) and ``regions`` an int32 device array
(n_assign, B), batch last; it returns the solver's result with every field batch last. With
``BatchOptions.buckets`` the static's ``T`` is the padded horizon: pad ``regions`` to its
entries with :func:`pad_entries` and read the first ``problem.T`` steps of ``x`` and ``u``."""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.assignment import pad_rows
from jaxlns.problem import Problem
from jaxlns.qp.batched import exported
from jaxlns.qp.batched.options import BatchOptions, BatchResult
from jaxlns.qp.batched.prepare import boundary_basis, prepare, with_boundary
from jaxlns.qp.batched.solver import solve_device, solve_jit


def _check_regions(problem: Problem, regions) -> np.ndarray:
    r = np.asarray(regions)
    if r.ndim == 1:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != problem.n_assign:
        raise ValueError(
            f"regions must have shape (B, {problem.n_assign}) ({problem.safety} mode), "
            f"got {r.shape}"
        )
    if r.size and (np.any(r != np.round(r)) or r.min() < 0 or r.max() >= problem.n_regions):
        raise ValueError(f"regions must be integers in 0..{problem.n_regions - 1}")
    return r.astype(np.int32)


def _batch_sharding(nb: int, shard: bool):
    """NamedSharding of the batch (last) axis over all local devices, or None."""
    devs = jax.local_devices()
    if not shard or len(devs) < 2 or nb % len(devs):
        return None
    mesh = jax.sharding.Mesh(np.array(devs), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "batch"))


def solve_fixed_batch(problem: Problem, regions, **options) -> BatchResult:
    """Solve the fixed-assignment QP of every row of ``regions``: int (B, n_assign).

    ``options`` are the fields of :class:`BatchOptions`. Batches larger than ``chunk`` are
    split, each chunk padded to the same shape (and to a multiple of the device count), so
    one compilation serves all; the batch axis is sharded over all local devices."""
    opts = BatchOptions(**options)
    r = _check_regions(problem, regions)
    nb = r.shape[0]
    if nb == 0:  # nothing to solve (and nothing to compile)
        z, zi, zb = np.zeros(0), np.zeros(0, np.int32), np.zeros(0, bool)
        return BatchResult(objective=z, feasible=zb, violation=z,
                           x=np.zeros((0, problem.T, problem.nx)),
                           u=np.zeros((0, problem.T, problem.nu)), converged=zb,
                           iterations=zi, gap=z, lower_bound=z)
    data, st = prepared(problem, opts)
    ndev = jax.local_device_count() if opts.shard else 1
    chunk = max(1, min(opts.chunk, nb))
    chunk = -(-chunk // ndev) * ndev
    return _solve_chunks(data, st, r, chunk, _batch_sharding(chunk, opts.shard))


def pad_entries(st, r):
    """Assignments ``r`` (B, n_assign) of a problem of fewer steps than ``st.T`` (padded
    horizon, ``BatchOptions.buckets``) with their last entry repeated to the solver's entries
    (numpy or a JAX array; unchanged when there is nothing to pad)."""
    n = st.T - 1 if st.n_pts == 2 else st.T
    if r.shape[1] == n:
        return r
    xp = np if isinstance(r, np.ndarray) else jnp
    return xp.concatenate([r, xp.repeat(r[:, -1:], n - r.shape[1], axis=1)], axis=1)


def _solve_chunks(data, st, r: np.ndarray, chunk: int, sharding=None) -> BatchResult:
    """The rows ``r`` (B, n_assign) in calls of ``chunk`` rows (the last padded): one
    compiled shape; numpy results, batch first (the problem's own steps only where the
    solver's horizon is padded)."""
    T = r.shape[1] + 1 if st.n_pts == 2 else r.shape[1]
    r = pad_entries(st, r)
    outs = []
    for i in range(0, len(r), chunk):
        part = r[i : i + chunk]
        n = len(part)
        s = jax.device_put(np.ascontiguousarray(pad_rows(part, chunk).T), sharding)
        best = solve_jit(data, st, s) if sharding is not None else exported.call(data, st, s)
        outs.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[..., :n], best))
    best = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=-1), *outs)
    return BatchResult(
        objective=best.objective, feasible=best.valid, violation=best.violation,
        x=np.transpose(best.x[:T], (2, 0, 1)), u=np.transpose(best.u[:T], (2, 0, 1)),
        converged=best.converged, iterations=best.rounds, gap=best.gap,
        lower_bound=best.lower_bound,
    )


class BatchSolver:
    """The batched solver of one problem at one batch size: its data prepared once
    (:func:`prepared`), every call split into calls of ``batch`` rows, the last padded, so
    that one compiled shape serves every call.

    ``options``: fields of :class:`BatchOptions`. :meth:`solve` returns a
    :class:`BatchResult` (numpy, batch first); :meth:`for_query` gives the solver of the same
    map with other boundary states (1 ms: nothing prepared again). Whether this process has
    compiled the shape, and compiling it in the background, is host-side work that needs no
    JAX: :mod:`jaxlns.qp.compiled` (``is_compiled``, ``ready``). :attr:`data` and
    :attr:`static` are the arguments of the device function (this module's docstring);
    :attr:`problem` is the map's, the same for every query."""

    def __init__(self, problem: Problem, batch: int = 64, **options):
        if batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch}")
        self.problem = problem
        self.batch = int(batch)
        self.options = dict(options)
        opts = BatchOptions(**options)
        self.data, self.static = prepared(problem, opts)
        self._sharding = _batch_sharding(self.batch, opts.shard)
        self._basis = None

    def solve(self, regions, data=None) -> BatchResult:
        """The QPs of ``regions`` (n, n_assign) int; ``data``: other solver data of this
        shape (another query's, or bnb's virtual regions) instead of the problem's own."""
        r = _check_regions(self.problem, regions) if data is None \
            else np.asarray(regions, np.int32).reshape(-1, self.problem.n_assign)
        if len(r) == 0:
            return solve_fixed_batch(self.problem, r)
        return _solve_chunks(self.data if data is None else data, self.static, r, self.batch,
                             self._sharding)

    @property
    def basis(self):
        """The unconstrained optimum's basis in the boundary states
        (:func:`~jaxlns.qp.batched.prepare.boundary_basis`, computed once, shared by
        :meth:`for_query` and :meth:`with_batch`)."""
        if self._basis is None:
            self._basis = boundary_basis(self.data)
        return self._basis

    def _copy(self, batch: int) -> BatchSolver:
        other = object.__new__(BatchSolver)
        other.problem = self.problem  # the map's: shapes and compilation do not see x0, xf
        other.batch, other.options, other.static = int(batch), self.options, self.static
        other._sharding = self._sharding if batch == self.batch else \
            _batch_sharding(int(batch), BatchOptions(**self.options).shard)
        other.data, other._basis = self.data, self._basis
        return other

    def for_query(self, x0, xf) -> BatchSolver:
        """The solver of the same map (regions, dynamics, horizon) from ``x0`` to ``xf``."""
        other = self._copy(self.batch)
        other.data = with_boundary(self.data, self.basis, np.asarray(x0, float),
                                   np.asarray(xf, float))
        return other

    def with_batch(self, batch: int) -> BatchSolver:
        """The same problem's solver at another batch size (another compiled shape), its
        prepared data and boundary basis shared."""
        if batch < 1:
            raise ValueError(f"batch must be a positive integer, got {batch}")
        self.basis  # noqa: B018 (computed once, before the copies share it)
        return self._copy(batch)


def make_batch_evaluator(problem: Problem, **options):
    """A jitted device-side ``fn(regions) -> (objective (B,), feasible (B,))`` for LNS / RL
    inner loops: ``regions`` is an int device array (B, n_assign); nothing goes to the host.
    Compiles once per B. ``options`` as for :func:`solve_fixed_batch` (``chunk`` unused)."""
    opts = BatchOptions(**options)
    data, st = prepare(problem, opts)

    @jax.jit
    def evaluate(regions: jnp.ndarray):
        best = solve_device(data, st, pad_entries(st, jnp.asarray(regions)).T)
        return best.objective, best.valid

    return evaluate


_CACHE: dict = {}
#: map key (everything but x0/xf) and options -> [data, static, boundary basis or None]
_MAPS: dict = {}


def _map_key(problem: Problem) -> str:
    """What :func:`prepare` depends on but the boundary states."""

    h = hashlib.sha1()
    for r in problem.regions:
        h.update(np.ascontiguousarray(r.A, float).tobytes())
        h.update(np.ascontiguousarray(r.b, float).tobytes())
    for a in (problem.A, problem.B, problem.R):
        h.update(np.ascontiguousarray(a, float).tobytes())
    h.update(repr((problem.T, problem.dt, problem.u_max, problem.v_max, problem.safety,
                   problem.A.shape, problem.B.shape)).encode())
    return h.hexdigest()


def prepared(problem: Problem, opts: BatchOptions):
    """:func:`prepare` of ``problem``, once per problem object; a second problem of the same
    map (new x0/xf only: the queries of a map policy, batched-lns on each) reuses the first's
    with its own boundary states (:func:`~jaxlns.qp.batched.prepare.with_boundary`: 1 ms
    instead of 30-50 ms at T = 100)."""

    key = (id(problem), opts)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is problem:
        return hit[1], hit[2]
    mk = (_map_key(problem), opts)
    base = _MAPS.get(mk)
    if base is None:
        data, st = prepare(problem, opts)
        if len(_MAPS) > 8:
            _MAPS.clear()
        _MAPS[mk] = [data, st, None]
    else:
        if base[2] is None:  # a second query of this map: worth the basis (2 nx passes)
            base[2] = boundary_basis(base[0])
        data, st = with_boundary(base[0], base[2], problem.x0, problem.xf), base[1]
    if len(_CACHE) > 8:
        _CACHE.clear()
    _CACHE[key] = (problem, data, st)
    return data, st

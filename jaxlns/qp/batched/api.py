"""The host entry points: :func:`solve_fixed_batch` (SPEC §5: split into chunks, padded,
sharded over the local devices, results as numpy arrays) and :func:`make_batch_evaluator` (a
jitted device-side evaluator for inner loops)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxlns.problem import Problem
from jaxlns.qp.batched.options import BatchOptions, BatchResult
from jaxlns.qp.batched.prepare import prepare
from jaxlns.qp.batched.solver import _solve, _solve_jit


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
    data, st = _prepared(problem, opts)
    ndev = jax.local_device_count() if opts.shard else 1
    chunk = max(1, min(opts.chunk, nb))
    chunk = -(-chunk // ndev) * ndev
    sharding = _batch_sharding(chunk, opts.shard)
    outs = []
    for i in range(0, nb, chunk):
        part = r[i : i + chunk]
        n = len(part)
        if n < chunk:
            part = np.concatenate([part, np.repeat(part[-1:], chunk - n, axis=0)])
        s = jnp.asarray(part.T)
        if sharding is not None:
            s = jax.device_put(s, sharding)
        best = _solve_jit(data, st, s)
        outs.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[..., :n], best))
    best = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=-1), *outs)
    return BatchResult(
        objective=best.objective, feasible=best.valid, violation=best.violation,
        x=np.transpose(best.x, (2, 0, 1)), u=np.transpose(best.u, (2, 0, 1)),
        converged=best.converged, iterations=best.rounds, gap=best.gap,
        lower_bound=best.lower_bound,
    )


def make_batch_evaluator(problem: Problem, **options):
    """A jitted device-side ``fn(regions) -> (objective (B,), feasible (B,))`` for LNS / RL
    inner loops: ``regions`` is an int device array (B, n_assign); nothing goes to the host.
    Compiles once per B. ``options`` as for :func:`solve_fixed_batch` (``chunk`` unused)."""
    opts = BatchOptions(**options)
    data, st = prepare(problem, opts)

    @jax.jit
    def evaluate(regions: jnp.ndarray):
        best = _solve(data, st, jnp.asarray(regions).T)
        return best.objective, best.valid

    return evaluate


_CACHE: dict = {}
#: map key (everything but x0/xf) and options -> [data, static, boundary basis or None]
_MAPS: dict = {}


def _map_key(problem: Problem) -> str:
    """What :func:`prepare` depends on but the boundary states."""
    import hashlib

    h = hashlib.sha1()
    for r in problem.regions:
        h.update(np.ascontiguousarray(r.A, float).tobytes())
        h.update(np.ascontiguousarray(r.b, float).tobytes())
    for a in (problem.A, problem.B, problem.R):
        h.update(np.ascontiguousarray(a, float).tobytes())
    h.update(repr((problem.T, problem.dt, problem.u_max, problem.v_max, problem.safety,
                   problem.A.shape, problem.B.shape)).encode())
    return h.hexdigest()


def _prepared(problem: Problem, opts: BatchOptions):
    """:func:`prepare` of ``problem``, once per problem object; a second problem of the same
    map (new x0/xf only: the queries of a map policy, batched-lns on each) reuses the first's
    with its own boundary states (:func:`~jaxlns.qp.batched.prepare.with_boundary`: 1 ms
    instead of 30-50 ms at T = 100)."""
    from jaxlns.qp.batched.prepare import boundary_basis, with_boundary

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

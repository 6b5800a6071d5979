"""Map policy checkpoints, ``jaxlns.map-policy/1``: one msgpack file holding the parameters,
the observation statistics, the strategy library and a JSON header with the map itself and its
fingerprint."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxlns.io import atomic_write_bytes
from jaxlns.rl import learning, route_mdp
from jaxlns.rl.map import map_fingerprint
from jaxlns.rl.map_policy import MapPolicy
from jaxlns.rl.networks import NetConfig, Norm, init_params
from jaxlns.rl.strategies import Library
from jaxlns.rl.train import PolicyError, fit_params, read_checkpoint

#: the file format of a map policy's checkpoint
MAP_FORMAT = "jaxlns.map-policy/1"


def save_map_checkpoint(path, params: dict, norm: Norm, meta: dict,
                        library: Library | None = None) -> None:
    """One msgpack file: the JSON header ``meta`` (format, map, fingerprint, network, …), the
    parameters, the observation statistics and the strategy ``library`` (its features and
    assignments; none: no library entry), written atomically."""

    blob = {"meta": json.dumps(dict(meta, format=MAP_FORMAT), allow_nan=True),
            "params": serialization.to_state_dict(jax.tree_util.tree_map(np.asarray, params)),
            "norm": {k: np.asarray(v) for k, v in norm._asdict().items()}}
    if library is not None:
        blob["library"] = {"features": np.asarray(library.features, np.float32),
                           "assignment": np.asarray(library.assignment, np.int16),
                           "n": library.n}
        if library.positions is not None:
            blob["library"]["positions"] = np.asarray(library.positions, np.float32)
    atomic_write_bytes(path, serialization.msgpack_serialize(blob))


def _read_library(src: str, raw, d: int, K: int, n_regions: int) -> Library:
    """The checkpoint's library entry (``raw``: None for a file without one: empty), checked
    against the map: ``(n, 2d)`` finite features, ``(n, K)`` assignments of its regions,
    ``(n, P, d)`` finite positions where the file has them."""
    if raw is None:
        return Library.empty(d, K)
    try:
        n = int(raw["n"])
        f = np.asarray(raw["features"], np.float32).reshape(n, 2 * d)
        a = np.asarray(raw["assignment"]).reshape(n, K)
        x = raw.get("positions")
        x = None if x is None else np.asarray(x, np.float32).reshape(n, -1, d)
    except Exception:
        raise PolicyError(src, "library", "strategy library malformed") from None
    if not np.all(np.isfinite(f)) or (n and (a.min() < 0 or a.max() >= n_regions)) or \
            (x is not None and not np.all(np.isfinite(x))):
        raise PolicyError(src, "library", "strategy library does not fit the map "
                          "(features or positions not finite, or regions out of range)")
    return Library(f, a.astype(np.int16), x)


def is_map_checkpoint(raw: bytes) -> bool:
    try:
        return json.loads(serialization.msgpack_restore(raw)["meta"]).get("format") == MAP_FORMAT
    except Exception:
        return False


def load_map_checkpoint(path) -> MapPolicy:
    """The :class:`MapPolicy` of a ``jaxlns.map-policy/1`` file; :class:`PolicyError`
    (``file: field: what``) for a file that is not one or whose parameters do not fit the
    network its header records."""
    src = str(path)
    blob, meta = read_checkpoint(path, MAP_FORMAT)
    for field in ("map", "anchor", "fingerprint", "L", "net"):
        if field not in meta:
            raise PolicyError(src, field, "missing")
    try:
        net = NetConfig(**meta["net"])
    except Exception:
        raise PolicyError(src, "net", "network shape missing or malformed") from None
    cfg = learning.TrainConfig(algo=meta.get("algo", "imitation"), net=net)
    try:
        pol = MapPolicy({}, None, cfg, meta, source=src)
    except Exception as e:
        raise PolicyError(src, "map", f"the recorded map does not load ({e})") from None
    if map_fingerprint(pol.problem) != meta["fingerprint"]:
        raise PolicyError(src, "fingerprint", "does not match the recorded map")
    q = jax.tree_util.tree_map(jnp.asarray, route_mdp.params_of(pol.geo, pol.problem.x0,
                                                        pol.problem.xf))
    # shapes only: run eagerly, the observation's ops took 2.7 s of one-off compilations in a
    # fresh process (a map of 100 boxes)
    obs = jax.eval_shape(lambda q: route_mdp.observe(pol.rcfg, pol.shared, q,
                                                     route_mdp.reset(pol.rcfg, q)), q)
    if list(meta.get("features", [])) != [obs.regions.shape[-1], obs.glob.shape[-1]]:
        raise PolicyError(src, "features", "feature layout of another jaxlns version")
    want = jax.eval_shape(functools.partial(init_params, net, K=pol.rcfg.K),
                          jax.ShapeDtypeStruct((2,), jnp.uint32), obs)
    pol.params = fit_params(src, want, blob.get("params"), net)
    try:
        pol.norm = Norm(**{k: jnp.asarray(v) for k, v in blob["norm"].items()})
    except Exception:
        raise PolicyError(src, "norm", "observation statistics missing or malformed") from None
    pol.library = _read_library(src, blob.get("library"), pol.geo.d, pol.geo.K, pol.geo.n)
    return pol

"""Start/goal queries on a map (SPEC §4.2): ``jaxlns.problem/1`` problems of the map's regions
with the default dynamics of its dimension, and Moving AI ``.scen`` scenarios.

The horizon and the waypoint count default from the query's shortest route
(:func:`jaxlns.route.shortest_routes`, its length by :func:`jaxlns.route.polyline`):

- ``horizon = HORIZON_FACTOR · length / v_max`` s: a rest-to-rest motion along the route at
  a third of the speed bound on average (the minimum-energy profile peaks at 1.5 times the
  average, half the bound on a straight line); the route's turns and the polyline's cut corners
  take the rest (at twice the length over the bound, long maze routes had no feasible timing);
- ``T``: the smallest of :data:`T_LADDER` at least ``T_PER_REGION · regions + T_EXTRA``:
  every region of the route gets a few segments, enough to turn inside each overlap, and the
  queries of a map share a few shapes (the batched solver compiles once per shape).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxlns.maps.formats import MapError, to_world
from jaxlns.maps.mapfile import Map
from jaxlns.problem import Problem, double_integrator, make_problem

HORIZON_FACTOR = 3.0
T_PER_REGION, T_EXTRA = 3, 10
#: the waypoint counts a query's default T is rounded up to
T_LADDER = (20, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)
#: defaults of a query's bounds and dynamics (map units: metres for ROS maps, cells for
#: Moving AI maps)
V_MAX, U_MAX, DRAG = 1.0, None, 0.1


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One line of a Moving AI ``.scen`` file: ``line`` (1-based among the scenarios),
    bucket, map name, map width and height, start and goal cell (column, row from the top),
    and the optimal octile length (cells)."""

    line: int
    bucket: int
    map: str
    width: int
    height: int
    start: tuple[int, int]
    goal: tuple[int, int]
    optimal: float


def read_scen(path: str | Path) -> list[Scenario]:
    """The scenarios of a Moving AI ``.scen`` file (header ``version 1``, then one per line:
    bucket, map, width, height, start x, start y, goal x, goal y, optimal length; tabs or
    spaces). Raises :class:`MapError` naming the line."""
    src = str(path)
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise MapError(src, "", "no such scenario file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MapError(src, "", f"cannot be read ({e})") from None
    out = []
    body = lines
    if lines and lines[0].split()[:1] == ["version"]:
        body = lines[1:]
    first = len(lines) - len(body) + 1
    for k, raw in enumerate(body):
        if not raw.strip():
            continue
        f = raw.split("\t") if "\t" in raw else raw.split()
        f = [v for v in f if v != ""]
        where = f"line {first + k}"
        if len(f) != 9:
            raise MapError(src, where, f"expected 9 fields (bucket map width height sx sy gx "
                           f"gy optimal), got {len(f)}")
        try:
            ints = [int(v) for v in (f[0], f[2], f[3], f[4], f[5], f[6], f[7])]
            opt = float(f[8])
        except ValueError:
            raise MapError(src, where, "bucket, width, height and the cells must be integers, "
                           "the optimal length a number") from None
        b, w, h, sx, sy, gx, gy = ints
        for name, (x, y) in (("start", (sx, sy)), ("goal", (gx, gy))):
            if not (0 <= x < w and 0 <= y < h):
                raise MapError(src, where, f"{name} cell ({x}, {y}) lies outside the {w} x {h} "
                               f"map")
        out.append(Scenario(len(out) + 1, b, f[1], w, h, (sx, sy), (gx, gy), opt))
    if not out:
        raise MapError(src, "", "holds no scenario")
    return out


def cell_centre(m: Map, cell: tuple[int, int], height: int) -> np.ndarray:
    """The world point of a Moving AI cell (column x, row y from the top) of a map ``height``
    rows high: the centre of ``[x, x+1] × [H-1-y, H-y]`` (SPEC §4.2), placed by the map's
    frame."""

    x, y = cell
    local = np.array([x + 0.5, height - 1 - y + 0.5], float)
    if m.grid is None:
        return local
    return to_world(local * m.grid.resolution, m.grid.origin)


def _containing(m: Map, p: np.ndarray) -> bool:
    return any(r.contains(p, 1e-7) for r in m.regions)


def query(m: Map, start, goal, T: int | None = None, horizon: float | None = None,
          v_max: float | None = V_MAX, u_max: float | None = U_MAX, drag: float = DRAG,
          safety: str = "segment", name: str | None = None, extra: dict | None = None,
          ) -> Problem:
    """The problem of moving from ``start`` to ``goal`` (points of the map's dimension) at
    rest on the map ``m``; ``T`` and ``horizon`` default from the shortest route (module
    docstring). Raises :class:`MapError` when an end lies outside the map's free space (an
    obstacle, or closer to one than the robot radius)."""
    d = m.dim
    ends = {}
    for what, p in (("start", start), ("goal", goal)):
        p = np.asarray(p, float).reshape(-1)
        if p.shape != (d,) or not np.all(np.isfinite(p)):
            raise MapError(m.name, f"--{what}", f"must be {d} finite coordinates, got "
                           f"{np.asarray(start if what == 'start' else goal).tolist()}")
        if not _containing(m, p):
            where = ", ".join(f"{v:g}" for v in p)
            lo, hi = m.bounds()
            inside = bool(np.all(p >= lo) and np.all(p <= hi))
            why = ("lies in an obstacle or within the robot radius "
                   f"{m.robot_radius:g} of one" if inside else "lies outside the map")
            raise MapError(m.name, f"--{what}", f"({where}) {why}")
        ends[what] = p
    if v_max is not None and not v_max > 0:
        raise MapError(m.name, "--v-max", f"must be > 0, got {v_max}")
    A, B = double_integrator(drag, d)
    zeros = [0.0] * d
    x0 = [*ends["start"].tolist(), *zeros]
    xf = [*ends["goal"].tolist(), *zeros]
    fields = dict(m.figure_fields())
    obstacles = fields.pop("obstacles", None)
    fields["map"] = {"name": m.name, "frame": m.frame, "robot_radius": m.robot_radius,
                     **({"grid": fields.pop("grid")} if "grid" in fields else {})}
    fields.update(extra or {})
    label = name or f"{m.name}-query"
    probe = make_problem(list(m.regions), x0, xf, T=max(T or T_LADDER[0], 2), dt=1.0, A=A, B=B,
                         u_max=u_max, v_max=v_max, safety=safety, name=label)
    from jaxlns.route import polyline, shortest_routes

    routes = shortest_routes(probe, 1)
    if routes:
        route = routes[0][0]
        length = polyline(probe, route)[1]
        k = len(route)
    else:  # not joined: the problem is written all the same (solve proves it infeasible)
        length = float(np.linalg.norm(ends["goal"] - ends["start"]))
        k = 1
    if T is None:
        need = T_PER_REGION * k + T_EXTRA
        T = next((t for t in T_LADDER if t >= need), need)
    if horizon is None:
        speed = v_max if v_max is not None else 1.0
        horizon = max(HORIZON_FACTOR * length / speed, 1e-3)
    if not (isinstance(T, int) and T >= 2):
        raise MapError(m.name, "--T", f"must be an integer >= 2, got {T!r}")
    if not (horizon > 0 and math.isfinite(horizon)):
        raise MapError(m.name, "--horizon", f"must be > 0, got {horizon!r}")
    fields["route"] = {"regions": k, "length": round(length, 9)}
    return make_problem(list(m.regions), x0, xf, T=T, dt=horizon / (T - 1), A=A, B=B,
                        u_max=u_max, v_max=v_max, safety=safety, obstacles=obstacles,
                        name=label, extra=fields)


def template(m: Map, T: int | None = None, horizon: float | None = None, samples: int = 24,
             seed: int = 0, **kw) -> Problem:
    """A problem of the map ``m`` whose ``T`` and horizon fit its long queries, for what plans
    many queries of one map with one shape (``jaxlns train --map MAP.json``: a map policy
    answers queries of its map's ``T`` and ``dt``): ``T`` and the horizon default from the
    95th percentile of the shortest routes' region counts and lengths of ``samples`` seeded
    queries between free points (module docstring's rules), ``x0``/``xf`` those of the first
    one. ``kw``: :func:`query`'s bounds, drag and safety mode."""
    from jaxlns.graph import sample_points
    from jaxlns.route import polyline, shortest_routes

    rng = np.random.default_rng(seed)
    probe = query(m, _inner(m, 0), _inner(m, 0), T=T_LADDER[0], horizon=1.0, **kw)
    pts = sample_points(probe, rng, 2 * samples)
    regions, lengths, first = [], [], None
    for a, b in zip(pts[0::2], pts[1::2]):
        q = query(m, a, b, T=T_LADDER[0], horizon=1.0, **kw)
        routes = shortest_routes(q, 1)
        if not routes:
            continue
        first = first or (a, b)
        regions.append(len(routes[0][0]))
        lengths.append(polyline(q, routes[0][0])[1])
    if first is None:
        raise MapError(m.name, "", "no two sampled points of the map are joined")
    k = int(np.ceil(np.percentile(regions, 95)))
    if T is None:
        need = T_PER_REGION * k + T_EXTRA
        T = next((t for t in T_LADDER if t >= need), need)
    if horizon is None:  # 4 significant digits: the value printed is the value used
        v = kw.get("v_max", V_MAX) or 1.0
        horizon = float(f"{max(HORIZON_FACTOR * float(np.percentile(lengths, 95)) / v, 1e-3):.4g}")
    return query(m, first[0], first[1], T=T, horizon=horizon, name=f"{m.name}-map", **kw)


def _inner(m: Map, i: int) -> np.ndarray:
    """A point well inside region ``i`` (its Chebyshev centre)."""
    from jaxlns.graph import chebyshev_centre

    return chebyshev_centre(m.regions[i].A, m.regions[i].b)[0]


def scen_problems(m: Map, scenarios: list[Scenario], count: int | None = None,
                  T: int | None = None, skip_blocked: bool = False,
                  horizon: float | None = None, **kw):
    """Yield ``(scenario, problem or None)`` for the first ``count`` scenarios (all by
    default): the query between the scenario's cells' centres (:func:`cell_centre`), named
    ``<map>-<line>``. A scenario whose map size differs from the map's grid is bad input; one
    whose start or goal lies outside the free space is bad input too, or skipped (None) with
    ``skip_blocked``."""
    for s in scenarios[: count if count is not None else len(scenarios)]:
        if m.grid is not None:
            nx_, ny_ = m.grid.state.shape
            if (s.width, s.height) != (nx_, ny_):
                raise MapError(f"scenario {s.line}", "width/height",
                               f"{s.width} x {s.height} does not match the map's grid "
                               f"{nx_} x {ny_}")
        try:
            p = query(m, cell_centre(m, s.start, s.height), cell_centre(m, s.goal, s.height),
                      T=T, horizon=horizon, name=f"{m.name}-{s.line}",
                      extra={"scen": {"line": s.line, "bucket": s.bucket, "map": s.map,
                                      "start": list(s.start), "goal": list(s.goal),
                                      "optimal_length": s.optimal}}, **kw)
        except MapError as e:
            if skip_blocked and e.field in ("--start", "--goal"):
                yield s, None
                continue
            raise MapError(f"scenario {s.line}", e.field, e.what) from None
        yield s, p

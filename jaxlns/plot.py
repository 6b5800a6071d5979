"""Figures of problems and plans (matplotlib); nothing else in jaxlns imports this.

Figures are built as bare :class:`matplotlib.figure.Figure` objects, never through pyplot, so
importing this module changes no global backend and PNGs are rendered by Agg.

- :func:`plot_problem`: the world (obstacles red, safe regions blue with their indices, the
  region graph as grey dashed lines between centres, start and goal) and each plan's path. A
  3-D problem is drawn twice, from two viewing angles side by side: its regions as translucent
  polytopes (their vertices by :func:`jaxlns.graph.region_vertices`, faces by
  :class:`scipy.spatial.ConvexHull`), the obstacle boxes of its ``obstacle_boxes`` field, each
  path as a line with its waypoints.
- :func:`plot_graph`: the region graph drawn as an abstract graph (the report's Figure 2b).
- :func:`plot_environment`: both side by side (Figure 2a + 2b).
- :func:`plot_learning_curves`: reward, valid-plan rate and objective ratio per training
  iteration (the report's Figure 6), one colour per learner, one line per seed.
- :func:`save_figure`: a PNG, written atomically.

One module beyond 500 lines: every figure shares the drawing of the world (regions, obstacles,
the region graph, paths, the 3-D views).
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import networkx as nx
import numpy as np
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.ticker import (
    FuncFormatter,
    Locator,
    MaxNLocator,
    NullFormatter,
    SymmetricalLogLocator,
)
from matplotlib.transforms import Affine2D
from scipy.spatial import ConvexHull, QhullError

from jaxlns import graph
from jaxlns.io import atomic_write_bytes
from jaxlns.maps.boxes import erode
from jaxlns.plan import Plan, check_plan
from jaxlns.problem import Problem

_OBSTACLE = "#d62728"
_REGION = "#1f77b4"
_PLAN_COLOURS = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
# one marker per drawn plan, so that coinciding plans stay told apart
_PLAN_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">")
_LW_THIN = 1.5  # the last plan drawn, on top
_LW_SPAN = 4.0  # at most this much wider for the first plan, underneath


def _new_axes(ax, size=(6.0, 6.0)):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=size)
    return fig, fig.add_subplot(1, 1, 1)


def _plan_label(plan, k: int, labels) -> str:
    if labels is not None and k < len(labels):
        return str(labels[k])
    method = getattr(plan, "method", None) or f"plan {k}"
    obj = getattr(plan, "objective", None)
    return f"{method} ({obj:.4g})" if obj is not None else str(method)


def fails_check(problem: Problem, plan) -> bool:
    """Whether ``plan`` is a :class:`jaxlns.plan.Plan` with a trajectory that fails
    :func:`jaxlns.plan.check_plan` (a check that raises counts as failed); other objects, and
    plans without a trajectory, are not checked (False)."""

    if not isinstance(plan, Plan) or not plan.has_trajectory:
        return False
    try:
        # check_plan checks the shapes of x, u, regions first and fails on a mismatch
        return not check_plan(problem, plan).valid
    except Exception:  # noqa: BLE001 - any failure of the check means "not shown valid"
        return True


def _drawable(x) -> np.ndarray | None:
    """``x`` as a (T, >=2) float array, or None when it cannot be drawn as a path."""
    try:
        a = np.asarray(x, float)
    except (TypeError, ValueError):
        return None
    return a if a.ndim == 2 and a.shape[0] >= 1 and a.shape[1] >= 2 else None


def _draw_plans(ax, problem: Problem, plans: list, labels, invalid) -> None:
    xs = [None if getattr(p, "x", None) is None else _drawable(p.x) for p in plans]
    n = sum(x is not None for x in xs)
    step = min(1.0, _LW_SPAN / (n - 1)) if n > 1 else 0.0
    i = 0  # index among the plans drawn
    for k, (plan, x) in enumerate(zip(plans, xs)):
        colour = _PLAN_COLOURS[k % len(_PLAN_COLOURS)]
        label = _plan_label(plan, k, labels)
        if x is None:
            status = getattr(plan, "status", None)
            why = "no trajectory" if getattr(plan, "x", None) is None else "trajectory not drawable"
            text = f"{label}: {status} ({why})" if status else f"{label} ({why})"
            ax.plot([], [], ls="none", marker="none", color=colour, label=text)
            continue
        bad = invalid[k] if invalid is not None else fails_check(problem, plan)
        under = n - 1 - i  # how many plans are drawn on top of this one
        ax.plot(
            x[:, 0],
            x[:, 1],
            ls="--" if bad else "-",
            marker=_PLAN_MARKERS[i % len(_PLAN_MARKERS)],
            ms=2.5 + 1.2 * step * under,
            lw=_LW_THIN + step * under,
            zorder=5 + 0.01 * i,
            color=colour,
            label=label + " INVALID" if bad else label,
        )
        i += 1


def _spread(anchors, verts, min_frac: float = 0.04) -> list[np.ndarray]:
    """Label positions: the anchors, each one that falls within ``min_frac`` of the world's
    extent of an earlier label moved down by that much until it is clear (regions sharing a
    centre, like the two bars of a cross, would print their numbers on top of each other)."""
    allv = np.vstack([v for v in verts if len(v)] or [np.zeros((1, 2))])
    gap = min_frac * float(max(np.ptp(allv, axis=0).max(), 1e-9))
    out: list[np.ndarray] = []
    for a in anchors:
        p = np.asarray(a, float).copy()
        for _ in range(len(anchors)):
            if all(np.linalg.norm(p - q) >= gap for q in out):
                break
            p[1] -= gap
        out.append(p)
    return out


#: above this many regions, region labels and the region graph are left out unless asked for
#: (a map of hundreds of boxes would be covered by them)
LABELS_UP_TO = 40
#: ... and above this many region-graph edges, the graph
EDGES_UP_TO = 60
#: a map figure shows its known cells and this many cells around them
GRID_MARGIN = 4
_GRID_COLOURS = {"occupied": "#3b3b3b", "unknown": "#b4b4b4", "margin": "#f2c4bf",
                 "free": "#ffffff"}


def _grid_image(problem: Problem):
    """The map grid a problem of :func:`jaxlns.maps.query` carries (``extra["map"]``) as an RGB
    image, rows from the top: occupied dark, unknown grey, the margin the robot radius erodes
    light red, free white; with its placement ``(resolution, origin)``; None without a grid."""
    mp = problem.extra.get("map") if isinstance(problem.extra, dict) else None
    grid = mp.get("grid") if isinstance(mp, dict) else None
    if not isinstance(grid, dict) or not grid.get("rows"):
        return None

    rows = grid["rows"]
    img = np.frombuffer("".join(rows).encode("ascii"), np.uint8).reshape(len(rows), -1)
    frame = mp.get("frame") or {}
    res = float(frame.get("resolution", 1.0))
    origin = [float(v) for v in frame.get("origin", [0.0, 0.0, 0.0])]
    free = img == ord(".")
    kept = erode(free, float(mp.get("robot_radius", 0.0)) / res)
    rgb = np.empty(img.shape + (3,))
    rgb[:] = to_rgb(_GRID_COLOURS["occupied"])
    rgb[img == ord("?")] = to_rgb(_GRID_COLOURS["unknown"])
    rgb[free] = to_rgb(_GRID_COLOURS["margin"])
    rgb[kept] = to_rgb(_GRID_COLOURS["free"])
    return rgb, res, origin


def _draw_grid(ax, problem: Problem) -> tuple[np.ndarray, np.ndarray] | None:
    """Draw the problem's map grid (:func:`_grid_image`) under everything; returns the world
    box to show, ``(lo, hi)``: the known cells' (a ROS map's unknown border left out) with a
    margin of :data:`GRID_MARGIN` cells, within the grid's; None without a grid."""
    got = _grid_image(problem)
    if got is None:
        return None

    rgb, res, (ox, oy, yaw) = got
    h, w = rgb.shape[:2]
    im = ax.imshow(rgb, origin="upper", extent=(ox, ox + w * res, oy, oy + h * res),
                   interpolation="nearest", zorder=0)
    known = np.argwhere(np.any(rgb != to_rgb(_GRID_COLOURS["unknown"]), axis=2))
    if len(known):  # cells (row from the top, column) -> the map frame's x, y
        r0, c0 = np.maximum(known.min(axis=0) - GRID_MARGIN, 0)
        r1, c1 = np.minimum(known.max(axis=0) + 1 + GRID_MARGIN, [h, w])
        x0, x1, y0, y1 = c0, c1, h - r1, h - r0
    else:
        x0, x1, y0, y1 = 0, w, 0, h
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]], float) * res
    if yaw:
        im.set_transform(Affine2D().rotate_around(ox, oy, yaw) + ax.transData)
        c, s = math.cos(yaw), math.sin(yaw)
        corners = corners @ np.array([[c, s], [-s, c]])
    corners += [ox, oy]
    return corners.min(axis=0), corners.max(axis=0)


def plot_problem(
    problem: Problem,
    plans: Sequence = (),
    ax=None,
    show_graph: bool | None = None,
    labels: Sequence[str] | None = None,
    invalid: Sequence[bool] | None = None,
    views: Sequence[tuple[float, float]] = ((22.0, -62.0), (40.0, 32.0)),
    show_labels: bool | None = None,
) -> Figure:
    """Draw the world of ``problem`` and the trajectories ``plan.x[:, :2]`` of ``plans``
    (objects with ``x`` (T, nx), ``method``, ``objective``). ``labels`` override the legend
    entries, one per plan. Returns the figure drawn on.

    - The obstacles: the polygons of ``obstacles``, or the map grid of a problem written by
      :func:`jaxlns.maps.query` (occupied cells dark, unknown grey, the robot radius's margin
      light red), drawn as an image, the view on its known cells (a ROS map's unknown border
      left out); nothing is drawn outside the map's extent.
    - ``show_labels`` (region indices) and ``show_graph`` (the region graph, dashed between
      region centres): None (the default) draws them up to :data:`LABELS_UP_TO` regions (the
      graph up to :data:`EDGES_UP_TO` edges too) and leaves them out above; True or False
      forces them.
    - A :class:`jaxlns.plan.Plan` with a trajectory that fails :func:`jaxlns.plan.check_plan`
      (or whose check raises) is drawn dashed, its legend entry ending in " INVALID". Other
      objects (notebooks' lightweight ones) are drawn unchecked. ``invalid`` (one flag per
      plan, :func:`fails_check`'s) skips the check for a caller that has made it already.
    - A plan without a trajectory (``x`` None: "no_solution", "infeasible", "error", ...) gets
      a legend entry "<label>: <status> (no trajectory)" with an invisible handle.
    - Plans are drawn in order, each on top of the previous, the first widest and the last
      thinnest (``lw`` 1.5), each with its own marker: coinciding plans all stay visible.
    - In waypoint safety mode the title says that only the waypoints must lie in the regions
      (segments between waypoints may cross obstacles).
    - A 3-D problem (``problem.dim == 3``) is drawn once per ``(elevation, azimuth)`` of
      ``views``, side by side, or into ``ax`` (a 3-D axes) from ``views[0]``."""
    few = problem.n_regions <= LABELS_UP_TO
    if show_graph is None:  # a dense graph (long corridors crossing many) would hide the map
        show_graph = few and graph.region_graph(problem).number_of_edges() <= EDGES_UP_TO
    show_labels = few if show_labels is None else bool(show_labels)
    if problem.dim == 3:
        return _plot_problem_3d(problem, list(plans), ax, show_graph, labels, invalid, views,
                                show_labels)
    fig, ax = _new_axes(ax)
    extent = _draw_grid(ax, problem)
    for poly in problem.obstacles:
        ax.add_patch(Polygon(poly, closed=True, fc=_OBSTACLE, ec="none", alpha=0.85, zorder=1))
    G = graph.region_graph(problem)
    verts = [graph.region_vertices(r) for r in problem.regions]
    # labels and graph edges at vertex centroids: Chebyshev centres of long corridors are
    # arbitrary points of a segment and crowd together
    anchors = [v.mean(axis=0) if len(v) else G.nodes[i]["centre"] for i, v in enumerate(verts)]
    label_at = _spread(anchors, verts) if show_labels else anchors
    for i, v in enumerate(verts):
        if len(v) >= 3 and few:
            ax.add_patch(
                Polygon(v, closed=True, fc=_REGION, ec=_REGION, alpha=0.18, lw=1.0, zorder=2)
            )
        elif len(v) >= 3:  # many overlapping regions: thin outlines, the map stays readable
            ax.add_patch(Polygon(v, closed=True, fill=False, ec=_REGION, alpha=0.35, lw=0.35,
                                 zorder=2))
        if show_labels:
            c = label_at[i]
            ax.text(c[0], c[1], str(i), ha="center", va="center", fontsize=8, color="navy",
                    zorder=6, clip_on=True)
    if show_graph:
        for i, j in G.edges():
            a, b = anchors[i], anchors[j]
            ax.plot([a[0], b[0]], [a[1], b[1]], ls="--", color="grey", lw=0.8 if few else 0.3,
                    zorder=3)
    _draw_plans(ax, problem, list(plans), labels, invalid)
    ax.plot(
        *problem.x0[:2],
        marker="o",
        ms=9,
        color="limegreen",
        mec="k",
        zorder=7,
        ls="none",
        label="start",
    )
    ax.plot(
        *problem.xf[:2], marker="*", ms=13, color="gold", mec="k", zorder=7, ls="none", label="goal"
    )
    if extent is not None:
        lo, hi = extent
        pad = 0.0
    else:
        allv = np.vstack([v for v in verts if len(v)])
        lo, hi = allv.min(axis=0), allv.max(axis=0)
        pad = 0.03 * float(np.max(hi - lo))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    title = problem.name or "problem"
    if not few:
        title += f" ({problem.n_regions} regions)"
    if getattr(problem, "safety", "segment") == "waypoint":
        title += "\n(waypoint safety: only the waypoints must lie in the regions)"
    ax.set_title(title)
    # below the axes: inside, the regions cover every "best" spot and the legend hides them
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.05), ncol=3, fontsize=7,
              framealpha=0.85)
    return fig


# ---------------------------------------------------------------------------------------------
# 3-D
# ---------------------------------------------------------------------------------------------
_OBSTACLE_3D = "#8c564b"


def _faces(vertices: np.ndarray) -> list[np.ndarray]:
    """The facets of the convex hull of ``vertices`` (V, 3) as polygons, vertices in order
    around each (the hull's triangles merged by plane, so a box has 6 faces, not 12)."""

    try:
        hull = ConvexHull(vertices)
    except (QhullError, ValueError):
        return []
    scale = 1e-7 * (1.0 + float(np.abs(vertices).max()))
    planes: dict[tuple, set] = {}
    for eq, simplex in zip(hull.equations, hull.simplices):
        key = tuple(np.round(eq / scale).astype(np.int64) // 1000)
        planes.setdefault(key, set()).update(int(i) for i in simplex)
    faces = []
    for idx in planes.values():
        pts = vertices[sorted(idx)]
        c = pts.mean(axis=0)
        n = np.cross(pts[1] - pts[0], pts[2] - pts[0]) if len(pts) >= 3 else np.zeros(3)
        if np.linalg.norm(n) == 0:
            continue
        e1 = (pts[0] - c) / max(np.linalg.norm(pts[0] - c), 1e-300)
        e2 = np.cross(n / np.linalg.norm(n), e1)
        order = np.argsort(np.arctan2((pts - c) @ e2, (pts - c) @ e1), kind="stable")
        faces.append(pts[order])
    return faces


def _box_vertices(b) -> np.ndarray:
    lo, hi = np.asarray(b[:3], float), np.asarray(b[3:], float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def _draw_3d(ax, problem: Problem, plans: list, labels, invalid, show_graph: bool,
             verts: list[np.ndarray], G, show_labels: bool = True) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.computed_zorder = False  # drawn in zorder: the paths stay on top of the faces
    boxes = problem.extra.get("obstacle_boxes") or []
    # floors faint, so that they hide nothing; posts and beams solid. A floor is a layer of
    # boxes of one z interval (a slab, in pieces around its holes) whose area is wide for its
    # thickness: sqrt(area) > 10 x thickness
    area: dict[tuple, float] = {}
    for b in boxes:
        area[(b[2], b[5])] = area.get((b[2], b[5]), 0.0) + (b[3] - b[0]) * (b[4] - b[1])
    for b in boxes:
        flat = np.sqrt(area[(b[2], b[5])]) > 10 * (b[5] - b[2])
        ax.add_collection3d(Poly3DCollection(
            _faces(_box_vertices(b)), facecolor=to_rgba(_OBSTACLE_3D, 0.08 if flat else 0.55),
            edgecolor="none", zorder=1))
    for i, v in enumerate(verts):
        faces = _faces(v)
        if faces:
            ax.add_collection3d(Poly3DCollection(
                faces, facecolor=to_rgba(_REGION, 0.035), edgecolor=to_rgba(_REGION, 0.4),
                linewidths=0.4, zorder=2))
        if show_labels:
            c = v.mean(axis=0) if len(v) else G.nodes[i]["centre"]
            ax.text(c[0], c[1], c[2], str(i), fontsize=6, color="navy", ha="center",
                    va="center", zorder=4)
    if show_graph:
        for i, j in G.edges():
            a, b = verts[i].mean(axis=0), verts[j].mean(axis=0)
            ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], ls=":", color="grey", lw=0.6,
                    zorder=3)
    xs = [None if getattr(p, "x", None) is None else _drawable(p.x) for p in plans]
    i = 0
    for k, (plan, x) in enumerate(zip(plans, xs)):
        colour = _PLAN_COLOURS[k % len(_PLAN_COLOURS)]
        label = _plan_label(plan, k, labels)
        if x is None or x.shape[1] < 3:
            status = getattr(plan, "status", None)
            text = f"{label}: {status} (no trajectory)" if status else f"{label} (no trajectory)"
            ax.plot([], [], [], ls="none", color=colour, label=text)
            continue
        bad = invalid[k] if invalid is not None else fails_check(problem, plan)
        ax.plot(x[:, 0], x[:, 1], x[:, 2], ls="--" if bad else "-", lw=2.0, color=colour,
                marker=_PLAN_MARKERS[i % len(_PLAN_MARKERS)], ms=2.8, zorder=5,
                label=label + " INVALID" if bad else label)
        i += 1
    ax.plot(*[[v] for v in problem.x0[:3]], marker="o", ms=9, color="limegreen", mec="k",
            ls="none", label="start", zorder=7)
    ax.plot(*[[v] for v in problem.xf[:3]], marker="*", ms=14, color="gold", mec="k",
            ls="none", label="goal", zorder=7)
    bounds = problem.extra.get("bounds")
    if bounds is not None and np.shape(bounds) == (2, 3):  # a map: its extent
        lo, hi = np.asarray(bounds, float)
    else:
        allv = np.vstack([v for v in verts if len(v)])
        lo, hi = allv.min(axis=0), allv.max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-9)))
    ax.set_xlabel("x", fontsize=8, labelpad=-6)
    ax.set_ylabel("y", fontsize=8, labelpad=-6)
    ax.set_zlabel("z", fontsize=8, labelpad=-6)
    ax.tick_params(labelsize=6, pad=-2)


def _plot_problem_3d(problem, plans, ax, show_graph, labels, invalid, views,
                     show_labels: bool = True) -> Figure:
    """:func:`plot_problem` of a 3-D problem: one panel per view, or ``ax`` alone."""
    G = graph.region_graph(problem)
    verts = [graph.region_vertices(r) for r in problem.regions]
    if invalid is None:  # checked once for every panel
        invalid = [fails_check(problem, p) for p in plans]
    if ax is not None:
        axes, fig = [ax], ax.figure
    else:
        fig = Figure(figsize=(6.2 * len(views), 6.2))
        axes = [fig.add_subplot(1, len(views), k + 1, projection="3d")
                for k in range(len(views))]
    for a, (elev, azim) in zip(axes, views):
        _draw_3d(a, problem, plans, labels, invalid, show_graph, verts, G, show_labels)
        a.view_init(elev=elev, azim=azim)
    title = problem.name or "problem"
    if getattr(problem, "safety", "segment") == "waypoint":
        title += " (waypoint safety: only the waypoints must lie in the regions)"
    handles, names = axes[0].get_legend_handles_labels()
    if ax is None:
        fig.suptitle(title, fontsize=11, y=0.97)
        fig.legend(handles, names, loc="lower center", ncol=min(len(names), 5), fontsize=8,
                   framealpha=0.85)
        fig.subplots_adjust(left=0.0, right=1.0, bottom=0.08, top=0.95, wspace=0.0)
    else:
        ax.set_title(title, fontsize=10)
        ax.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=3,
                  fontsize=7)
    return fig


def plot_graph(problem: Problem, ax=None) -> Figure:
    """The region graph as an abstract graph: a node per region (start regions green, goal
    regions gold), an edge per overlap; nodes placed by a seeded spring layout."""
    fig, ax = _new_axes(ax)
    G = graph.region_graph(problem)
    init = {i: G.nodes[i]["centre"][:2] for i in G.nodes}  # x, y (of 3-D centres too)
    pos = nx.spring_layout(G, pos=init, seed=0, iterations=50) if len(G) > 1 else init
    starts, goals = set(graph.start_regions(problem)), set(graph.goal_regions(problem))
    colours = [
        "limegreen" if i in starts else "gold" if i in goals else "lightsteelblue" for i in G.nodes
    ]
    nx.draw_networkx_edges(G, pos, ax=ax, edge_color="grey")
    nx.draw_networkx_nodes(G, pos, ax=ax, node_color=colours, edgecolors="k", node_size=320)
    nx.draw_networkx_labels(G, pos, ax=ax, font_size=8)
    ax.set_title("region graph")
    ax.set_axis_off()
    return fig


def plot_environment(problem: Problem) -> Figure:
    """Two panels: the world with its regions (Figure 2a; a 3-D world from one view) and the
    region graph (Figure 2b)."""
    fig = Figure(figsize=(12.0, 6.0))
    a = fig.add_subplot(1, 2, 1, projection="3d" if problem.dim == 3 else None)
    b = fig.add_subplot(1, 2, 2)
    plot_problem(problem, ax=a, show_graph=False)
    plot_graph(problem, ax=b)
    fig.tight_layout()
    return fig


def plot_trajectory(problem: Problem, plan, title: str | None = None) -> Figure:
    """One plan over time (the report's Figure 1): the path in the plane, the speed and the
    controls against time."""
    fig = Figure(figsize=(13.0, 3.8))
    a, b, c = (fig.add_subplot(1, 3, k + 1) for k in range(3))
    x, u = np.asarray(plan.x, float), np.asarray(plan.u, float)
    t = np.arange(problem.T) * problem.dt
    a.plot(x[:, 0], x[:, 1], "-o", ms=2.5, color=_PLAN_COLOURS[0])
    a.plot(*problem.x0[:2], "o", ms=9, color="limegreen", mec="k", label="start")
    a.plot(*problem.xf[:2], "*", ms=13, color="gold", mec="k", label="goal")
    a.set_aspect("equal")
    a.set_title("path", fontsize=10)
    a.legend(fontsize=7)
    d = problem.dim
    if problem.nx >= 2 * d:  # the velocity of the double integrator: entries d .. 2d-1
        b.plot(t, np.linalg.norm(x[:, d:2 * d], axis=1), color=_PLAN_COLOURS[1])
        if problem.v_max is not None:
            b.axhline(problem.v_max, ls="--", color="grey", lw=0.8, label="v_max")
            b.legend(fontsize=7)
    b.set_title("speed |v|", fontsize=10)
    b.set_xlabel("time (s)")
    for k in range(u.shape[1]):  # dashed after the first: equal components stay visible
        c.plot(t, u[:, k], ls="-" if k == 0 else "--", label=f"u{k}")
    c.set_title("controls", fontsize=10)
    c.set_xlabel("time (s)")
    c.legend(fontsize=7)
    for ax in (b, c):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


_REWARD_LINTHRESH = 1e-2


class _RewardLocator(Locator):
    """Major ticks of the symlog reward axis: ``1, 2, 5`` times powers of ten (only the powers
    of ten when those are more than ``max_ticks`` in view, every k-th power when those are more
    than ``max_decades``); when fewer than ``min_ticks`` of those lie in view (rewards within
    about one decade, or within the linear part near 0), evenly spaced round numbers instead."""

    def __init__(self, linthresh: float = _REWARD_LINTHRESH, min_ticks: int = 3,
                 max_ticks: int = 9, max_decades: int = 12):
        self.linthresh, self.min_ticks, self.max_ticks = linthresh, min_ticks, max_ticks
        self.max_decades = max_decades

    def __call__(self):
        vmin, vmax = self.axis.get_view_interval()
        return self.tick_values(vmin, vmax)

    def tick_values(self, vmin, vmax):
        vmin, vmax = sorted((float(vmin), float(vmax)))
        if not (math.isfinite(vmin) and math.isfinite(vmax)) or vmin == vmax:
            return np.array([vmin]) if math.isfinite(vmin) else np.array([])
        eps = 1e-9 * max(abs(vmin), abs(vmax), self.linthresh)

        def in_view(t):
            t = np.asarray(t, float)
            return np.sort(t[(t >= vmin - eps) & (t <= vmax + eps)])

        if not (-self.linthresh <= vmin and vmax <= self.linthresh):
            def log_ticks(subs):
                loc = SymmetricalLogLocator(linthresh=self.linthresh, base=10.0, subs=subs)
                loc.numticks = 10_000  # no striding there: thinned below
                return in_view(loc.tick_values(vmin, vmax))

            t = log_ticks((1.0, 2.0, 5.0))
            if len(t) > self.max_ticks:
                t1 = log_ticks((1.0,))
                if len(t1) >= self.min_ticks:
                    stride = math.ceil(len(t1) / self.max_decades)
                    t = np.asarray([v for j, v in enumerate(t1) if j % stride == 0 or v == 0])
            if len(t) >= self.min_ticks:
                return t
        return MaxNLocator(nbins=6, steps=[1, 2, 5, 10], min_n_ticks=4).tick_values(vmin, vmax)


def _plain_number(v: float, _pos=None) -> str:
    """A tick label as a plain number (-1000, -42.5, -0.02, 0): no 10^k, no float noise."""
    return "0" if v == 0 else f"{v:g}"


def _best_seeds(curves: dict, best) -> dict:
    """The seed drawn bold for each learner, from ``best`` (None, an int or {name: int})."""
    if best is None:
        best = 0
    if isinstance(best, Mapping):
        unknown = set(best) - set(curves)
        if unknown:
            raise ValueError(f"best: no curves for {', '.join(sorted(map(repr, unknown)))}")
        chosen = {name: best.get(name, 0) for name in curves}
    else:
        chosen = dict.fromkeys(curves, best)
    for name, b in chosen.items():
        n = len(curves[name])
        if isinstance(b, bool) or not isinstance(b, (int, np.integer)):
            raise ValueError(f"best: the seed index of {name!r} must be an int, got {b!r}")
        if n and not 0 <= b < n:
            raise ValueError(f"best: seed {b} of {name!r} is outside 0..{n - 1}")
    return {name: int(b) for name, b in chosen.items()}


def plot_learning_curves(curves: dict, x: str = "iteration", best=None) -> Figure:
    """``curves``: learner name -> list (one per seed) of lists of per-iteration rows with
    ``reward``, ``valid``, ``ratio_median`` (and ``iteration``, ``time_s``). ``x``:
    "iteration" or "time_s". ``best``: the seed drawn bold and named in the legend (the other
    seeds faint, unlabelled): an int (the same index for every learner), a dict {name: seed
    index} (learners left out: seed 0) or None (seed 0). When that seed has no rows, the first
    seed that has some is drawn bold instead. Raises ``ValueError`` for a bad ``best``.

    The reward panel is on a symlog scale (linear within +-0.01) labelled with plain numbers,
    at least 3 of them in view even when the rewards lie within one decade."""
    chosen = _best_seeds(curves, best)
    fig = Figure(figsize=(13.0, 3.8))
    axes = [fig.add_subplot(1, 3, k + 1) for k in range(3)]
    panels = [("reward", "mean episode reward (clipped to [-1000, 0])", "symlog"),
              ("valid", "valid-plan rate of sampled sequences", "linear"),
              ("ratio_median", "median objective / best known", "log")]
    for c, (name, seeds) in enumerate(curves.items()):
        colour = _PLAN_COLOURS[c % len(_PLAN_COLOURS)]
        bold = chosen[name]
        if bold < len(seeds) and not seeds[bold]:
            bold = next((s for s, rows in enumerate(seeds) if rows), bold)
        for s, rows in enumerate(seeds):
            if not rows:
                continue
            xs = [r[x] for r in rows]
            for ax, (key, _, _) in zip(axes, panels):
                ys = [r[key] for r in rows]
                if s == bold:
                    ax.plot(xs, ys, color=colour, lw=2.0, alpha=1.0, zorder=3, label=name)
                else:
                    ax.plot(xs, ys, color=colour, lw=0.9, alpha=0.4, zorder=2)
    for ax, (_, title, scale) in zip(axes, panels):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training iteration" if x == "iteration" else "training time (s)")
        if scale == "symlog":
            ax.set_yscale("symlog", linthresh=_REWARD_LINTHRESH)
            ax.yaxis.set_major_locator(_RewardLocator())
            ax.yaxis.set_major_formatter(FuncFormatter(_plain_number))
        elif scale == "log":
            ax.set_yscale("log")
            # plain numbers (1.2, 3, 10), not 3×10^0; the 2..9 ticks labelled too when the
            # panel spans little more than a decade (else they would crowd)
            lo, hi = ax.get_ylim()
            plain = FuncFormatter(_plain_number)
            ax.yaxis.set_major_formatter(plain)
            ax.yaxis.set_minor_formatter(plain if 0 < lo and hi / lo < 30 else NullFormatter())
        ax.xaxis.set_major_locator(MaxNLocator(nbins=5))  # a short run's times stay legible
        ax.grid(alpha=0.3)
    axes[1].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 120) -> None:
    """Write ``fig`` to ``path`` as a PNG, atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())

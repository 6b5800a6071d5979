"""Figures of problems and plans (matplotlib); nothing else in jaxlns imports this.

Figures are built as bare :class:`matplotlib.figure.Figure` objects, never through pyplot, so
importing this module changes no global backend and PNGs are rendered by Agg.

- :func:`plot_problem`: the world (obstacles red, safe regions blue with their indices, the
  region graph as grey dashed lines between centres, start and goal) and each plan's path.
- :func:`plot_graph`: the region graph drawn as an abstract graph (the report's Figure 2b).
- :func:`plot_environment`: both side by side (Figure 2a + 2b).
- :func:`plot_learning_curves`: reward, valid-plan rate and objective ratio per training
  iteration (the report's Figure 6), one colour per learner, one line per seed.
- :func:`save_figure`: a PNG, written atomically.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import networkx as nx
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from jaxlns import graph
from jaxlns.io import atomic_write_bytes
from jaxlns.problem import Problem

_OBSTACLE = "#d62728"
_REGION = "#1f77b4"
_PLAN_COLOURS = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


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


def plot_problem(
    problem: Problem,
    plans: Sequence = (),
    ax=None,
    show_graph: bool = True,
    labels: Sequence[str] | None = None,
) -> Figure:
    """Draw the world of ``problem`` and the trajectories ``plan.x[:, :2]`` of ``plans``
    (objects with ``x`` (T, nx), ``method``, ``objective``; those without ``x`` are skipped).
    ``labels`` override the legend entries, one per plan. Returns the figure drawn on."""
    fig, ax = _new_axes(ax)
    for poly in problem.obstacles:
        ax.add_patch(Polygon(poly, closed=True, fc=_OBSTACLE, ec="none", alpha=0.85, zorder=1))
    G = graph.region_graph(problem)
    verts = [graph.region_vertices(r) for r in problem.regions]
    # labels and graph edges at vertex centroids: Chebyshev centres of long corridors are
    # arbitrary points of a segment and crowd together
    anchors = [v.mean(axis=0) if len(v) else G.nodes[i]["centre"] for i, v in enumerate(verts)]
    for i, v in enumerate(verts):
        if len(v) >= 3:
            ax.add_patch(
                Polygon(v, closed=True, fc=_REGION, ec=_REGION, alpha=0.18, lw=1.0, zorder=2)
            )
        c = anchors[i]
        ax.text(c[0], c[1], str(i), ha="center", va="center", fontsize=8, color="navy", zorder=6)
    if show_graph:
        for i, j in G.edges():
            a, b = anchors[i], anchors[j]
            ax.plot([a[0], b[0]], [a[1], b[1]], ls="--", color="grey", lw=0.8, zorder=3)
    for k, plan in enumerate(plans):
        x = getattr(plan, "x", None)
        if x is None:
            continue
        x = np.asarray(x, float)
        ax.plot(
            x[:, 0],
            x[:, 1],
            "-o",
            ms=2.5,
            lw=1.5,
            zorder=5,
            color=_PLAN_COLOURS[k % len(_PLAN_COLOURS)],
            label=_plan_label(plan, k, labels),
        )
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
    allv = np.vstack([v for v in verts if len(v)])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    pad = 0.03 * float(np.max(hi - lo))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_title(problem.name or "problem")
    # below the axes: inside, the regions cover every "best" spot and the legend hides them
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.05), ncol=3, fontsize=7,
              framealpha=0.85)
    return fig


def plot_graph(problem: Problem, ax=None) -> Figure:
    """The region graph as an abstract graph: a node per region (start regions green, goal
    regions gold), an edge per overlap; nodes placed by a seeded spring layout."""
    fig, ax = _new_axes(ax)
    G = graph.region_graph(problem)
    init = {i: G.nodes[i]["centre"] for i in G.nodes}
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
    """Two panels: the world with its regions (Figure 2a) and the region graph (Figure 2b)."""
    fig = Figure(figsize=(12.0, 6.0))
    a, b = fig.subplots(1, 2)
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
    if problem.nx >= 4:
        b.plot(t, np.linalg.norm(x[:, 2:4], axis=1), color=_PLAN_COLOURS[1])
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


def plot_learning_curves(curves: dict, x: str = "iteration") -> Figure:
    """``curves``: learner name -> list (one per seed) of lists of per-iteration rows with
    ``reward``, ``valid``, ``ratio_median`` (and ``iteration``, ``time_s``). ``x``:
    "iteration" or "time_s"."""
    fig = Figure(figsize=(13.0, 3.8))
    axes = [fig.add_subplot(1, 3, k + 1) for k in range(3)]
    panels = [("reward", "mean episode reward (clipped to [-1000, 0])", "symlog"),
              ("valid", "valid-plan rate of sampled sequences", "linear"),
              ("ratio_median", "median objective / best known", "log")]
    for c, (name, seeds) in enumerate(curves.items()):
        colour = _PLAN_COLOURS[c % len(_PLAN_COLOURS)]
        for s, rows in enumerate(seeds):
            if not rows:
                continue
            xs = [r[x] for r in rows]
            for ax, (key, _, _) in zip(axes, panels):
                ys = [r[key] for r in rows]
                ax.plot(xs, ys, color=colour, lw=1.2, alpha=0.9 if s == 0 else 0.45,
                        label=name if s == 0 else None)
    for ax, (_, title, scale) in zip(axes, panels):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training iteration" if x == "iteration" else "training time (s)")
        if scale == "symlog":
            ax.set_yscale("symlog", linthresh=1e-2)
        elif scale == "log":
            ax.set_yscale("log")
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

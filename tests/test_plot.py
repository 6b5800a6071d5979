"""Figures: PNGs are written, non-empty, and plotting leaves global matplotlib state alone."""

from __future__ import annotations

import sys

import numpy as np

from jaxlns import envs, graph
from jaxlns.qp.reference import solve_fixed

PNG = b"\x89PNG\r\n\x1a\n"


def test_package_does_not_import_matplotlib():
    import subprocess

    code = "import jaxlns, jaxlns.envs, jaxlns.graph, sys; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_plot_problem_with_plan(tmp_path):
    from jaxlns import plot
    from jaxlns.plan import Plan

    p = envs.generate("average", 2, T=20)
    path = graph.simple_paths(p, max_paths=1)[0]
    s = graph.path_to_assignment(p, path)
    res = solve_fixed(p, s)
    plan = Plan(
        problem=p.label(),
        method="qp",
        status="feasible",
        objective=res.objective,
        lower_bound=None,
        regions=s,
        x=res.x,
        u=res.u,
        runtime_s=0.0,
        stats={},
    )
    fig = plot.plot_problem(p, plans=[plan, Plan(problem=p.label(), method="x", status="error")])
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(lbl.startswith("qp (") for lbl in labels) and "start" in labels
    out = tmp_path / "p.png"
    plot.save_figure(fig, out)
    data = out.read_bytes()
    assert data.startswith(PNG) and len(data) > 5000


def test_plot_environment_every_family(tmp_path):
    from jaxlns import plot

    for family in envs.FAMILIES:
        p = envs.generate(family, 0, T=20)
        fig = plot.plot_environment(p)
        assert len(fig.axes) == 2
        out = tmp_path / f"{family}.png"
        plot.save_figure(fig, out)
        assert out.read_bytes().startswith(PNG)
        fig2 = plot.plot_graph(p)
        assert len(fig2.axes) == 1


def test_plot_problem_without_graph_on_given_axes(tmp_path):
    from matplotlib.figure import Figure

    from jaxlns import plot

    p = envs.generate("simple", 1, T=20)
    fig = Figure()
    ax = fig.add_subplot()
    assert plot.plot_problem(p, ax=ax, show_graph=False, labels=["a"]) is fig
    assert np.isfinite(ax.get_xlim()).all()

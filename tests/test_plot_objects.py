"""Figures of edge cases: the best seed of a learning curve, readable reward ticks,
invalid and trajectory-less plans, coinciding plans, and the waypoint-safety title.

Every test checks the figure's objects (legend texts, line widths and styles, tick labels,
titles), never pixels."""

from __future__ import annotations

import types

import numpy as np
import pytest

from jaxlns import envs, graph
from jaxlns.plan import Plan, check_plan
from jaxlns.qp.reference import solve_fixed

OPT_REGIONS = [0] * 9 + [1] * 11 + [2] * 9  # simple4-T30, optimum 1.107381


# ---------------------------------------------------------------------------- helpers


def _rows(rewards, valid=0.5, ratio=1.5):
    return [
        dict(iteration=i, time_s=0.5 * i, reward=float(r), valid=valid, ratio_median=ratio)
        for i, r in enumerate(rewards)
    ]


def _legend_texts(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def _line(ax, label: str):
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(found) == 1, (label, [ln.get_label() for ln in ax.get_lines()])
    return found[0]


def _drawn(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()
    return fig


def _num(label: str) -> float:
    return float(label.replace("\N{MINUS SIGN}", "-"))


@pytest.fixture(scope="module")
def simple(instance):
    p = instance("simple4-T30")
    r = solve_fixed(p, OPT_REGIONS)
    plan = Plan(p.label(), "qp", "feasible", r.objective, None, np.array(OPT_REGIONS), r.x, r.u)
    assert check_plan(p, plan).valid
    return p, plan


# ------------------------------------------------------- 1. plot_learning_curves(best=)


def _three_seeds():
    # seed s has rewards -(s + 1) * 10 ... so each line is recognised by its data
    return {
        "ppo": [_rows(-(s + 1) * np.linspace(10, 5, 6)) for s in range(3)],
        "a2c": [_rows(-(s + 1) * np.linspace(20, 8, 6)) for s in range(3)],
    }


def _bold_seed(ax, name, seeds) -> int:
    line = _line(ax, name)
    others = [ln for ln in ax.get_lines() if ln.get_color() == line.get_color() and ln is not line]
    assert others and all(ln.get_linewidth() < line.get_linewidth() for ln in others)
    assert all(ln.get_alpha() < line.get_alpha() for ln in others)
    assert all(ln.get_label().startswith("_") for ln in others)  # unlabelled
    ys = np.asarray(line.get_ydata(), float)
    matches = [s for s, rows in enumerate(seeds) if np.allclose(ys, [r["reward"] for r in rows])]
    assert len(matches) == 1
    return matches[0]


def test_learning_curves_best_seed_per_learner_is_bold_and_labelled():
    from jaxlns import plot

    curves = _three_seeds()
    fig = plot.plot_learning_curves(curves, x="time_s", best={"ppo": 2, "a2c": 1})
    ax = fig.axes[0]
    assert sorted(_legend_texts(ax)) == ["a2c", "ppo"]
    assert _bold_seed(ax, "ppo", curves["ppo"]) == 2
    assert _bold_seed(ax, "a2c", curves["a2c"]) == 1


def test_learning_curves_best_seed_int_and_default():
    from jaxlns import plot

    curves = _three_seeds()
    ax = plot.plot_learning_curves(curves, best=1).axes[0]
    assert _bold_seed(ax, "ppo", curves["ppo"]) == 1 and _bold_seed(ax, "a2c", curves["a2c"]) == 1
    ax = plot.plot_learning_curves(curves).axes[0]
    assert _bold_seed(ax, "ppo", curves["ppo"]) == 0 and _bold_seed(ax, "a2c", curves["a2c"]) == 0
    # a dict naming only some learners: the others keep seed 0
    ax = plot.plot_learning_curves(curves, best={"a2c": 2}).axes[0]
    assert _bold_seed(ax, "ppo", curves["ppo"]) == 0 and _bold_seed(ax, "a2c", curves["a2c"]) == 2


def test_learning_curves_bad_best_is_refused():
    from jaxlns import plot

    curves = _three_seeds()
    for bad in (3, -1, {"ppo": 5}, {"sac": 0}, 1.0, True):
        with pytest.raises(ValueError):
            plot.plot_learning_curves(curves, best=bad)


def test_learning_curves_best_seed_without_rows_falls_back_to_a_drawn_seed():
    from jaxlns import plot

    curves = {"ppo": [[], _rows([-3, -2, -1])]}
    ax = plot.plot_learning_curves(curves, best=0).axes[0]
    assert _legend_texts(ax) == ["ppo"]


# -------------------------------------------------------- 2. reward panel tick labels


@pytest.mark.parametrize(
    "lo, hi",
    [(-43.0, -42.0), (-0.6, -0.3), (-2.2, -1.9), (-1000.0, -999.0), (-9.0, -1.5),
     (-0.004, -0.001), (-1000.0, -0.05), (-500.0, 0.0), (-0.5, 0.0)],
)
def test_reward_panel_has_three_readable_tick_labels_in_the_data_range(lo, hi, tmp_path):
    from jaxlns import plot

    curves = {"ppo": [_rows(np.linspace(lo, hi, 25)), _rows(np.linspace(lo, hi, 25)[::-1])]}
    fig = _drawn(plot.plot_learning_curves(curves))
    ax = fig.axes[0]
    assert ax.get_yscale() == "symlog"
    ticks = [
        (loc, t.get_text())
        for loc, t in zip(ax.yaxis.get_majorticklocs(), ax.yaxis.get_ticklabels())
        if lo - 1e-9 * abs(lo) <= loc <= hi + 1e-9 * abs(lo)
    ]
    assert len(ticks) >= 3, ticks
    texts = [t for _, t in ticks]
    assert len(set(texts)) == len(texts), texts  # tells the ticks apart
    for loc, text in ticks:
        assert "$" not in text and "e" not in text.lower(), text  # plain numbers, no 10^k
        assert _num(text) == pytest.approx(loc, rel=1e-9, abs=1e-12), (loc, text)
    plot.save_figure(fig, tmp_path / "curves.png")


def test_reward_tick_labels_are_plain_numbers():
    from jaxlns import plot

    ticks = [-1000, -200, -20, -2, -0.5, -0.02, 0.0, -0.30000000000000004, -0.0]
    labels = [plot._plain_number(v) for v in ticks]
    assert labels == ["-1000", "-200", "-20", "-2", "-0.5", "-0.02", "0", "-0.3", "0"]


# -------------------------------------------------------------- 3a. invalid plans


def test_invalid_plan_is_dashed_and_marked(simple):
    from jaxlns import plot

    p, good = simple
    x = good.x.copy()
    x[10, :2] += 0.3  # breaks the dynamics
    bad = good.replace(method="broken", x=x)
    assert not check_plan(p, bad).valid
    fig = plot.plot_problem(p, [good, bad])
    ax = fig.axes[0]
    texts = _legend_texts(ax)
    good_label = f"qp ({good.objective:.4g})"
    bad_label = f"broken ({good.objective:.4g}) INVALID"
    assert good_label in texts and bad_label in texts
    assert _line(ax, good_label).get_linestyle() == "-"
    assert _line(ax, bad_label).get_linestyle() == "--"


def test_plan_of_wrong_shape_or_raising_check_is_invalid(simple, monkeypatch):
    from jaxlns import plot

    p, good = simple
    short = good.replace(method="short", x=good.x[:-1])
    ax = plot.plot_problem(p, [short]).axes[0]
    assert any(t.startswith("short") and t.endswith(" INVALID") for t in _legend_texts(ax))

    def boom(problem, plan):
        raise RuntimeError("the check broke")

    monkeypatch.setattr(plot, "check_plan", boom)
    ax = plot.plot_problem(p, [good]).axes[0]
    label = f"qp ({good.objective:.4g}) INVALID"
    assert label in _legend_texts(ax)
    assert _line(ax, label).get_linestyle() == "--"


def test_lightweight_plan_objects_are_not_checked(simple):
    from jaxlns import plot

    p, good = simple
    light = types.SimpleNamespace(x=good.x + 0.5, method="sketch", objective=None)
    ax = plot.plot_problem(p, [light]).axes[0]
    assert "sketch" in _legend_texts(ax)
    assert _line(ax, "sketch").get_linestyle() == "-"


# ------------------------------------------------------- 3b. plans without trajectory


def test_plan_without_trajectory_gets_an_invisible_legend_entry(simple):
    from jaxlns import plot

    p, good = simple
    plans = [good, Plan(p.label(), "batched-lns", "no_solution"),
             Plan(p.label(), "miqp", "infeasible"),
             types.SimpleNamespace(x=None, method="sketch", objective=None)]
    ax = plot.plot_problem(p, plans).axes[0]
    texts = _legend_texts(ax)
    for entry in ("batched-lns: no_solution (no trajectory)", "miqp: infeasible (no trajectory)",
                  "sketch (no trajectory)"):
        assert entry in texts, texts
        line = _line(ax, entry)
        assert len(line.get_xdata()) == 0
        assert line.get_linestyle() in ("None", "none", "") and line.get_marker() in (
            "None", "none", "", None)


def test_labels_stay_aligned_with_plans_without_trajectory(simple):
    from jaxlns import plot

    p, good = simple
    plans = [Plan(p.label(), "x", "error"), good]
    texts = _legend_texts(plot.plot_problem(p, plans, labels=["A", "B"]).axes[0])
    assert "A: error (no trajectory)" in texts and "B" in texts


# ------------------------------------------------------------ 3c. coinciding plans


@pytest.mark.parametrize("n", [2, 3, 4, 7])
def test_coinciding_plans_all_stay_visible(simple, n):
    from jaxlns import plot

    p, good = simple
    plans = [good.replace(method=f"m{k}") for k in range(n)]
    ax = plot.plot_problem(p, plans).axes[0]
    lines = [_line(ax, f"m{k} ({good.objective:.4g})") for k in range(n)]
    widths = [ln.get_linewidth() for ln in lines]
    assert all(a > b for a, b in zip(widths, widths[1:])), widths  # earlier ones wider
    assert widths[-1] == pytest.approx(1.5) and widths[0] <= 1.5 + 4.0 + 1e-9
    assert len({ln.get_marker() for ln in lines}) == n  # and each with its own marker
    orders = [ln.get_zorder() for ln in lines]
    assert orders == sorted(orders)  # the thinner ones on top


# ---------------------------------------------------------- 3d. waypoint safety title


def test_title_states_waypoint_safety(instance, tmp_path):
    from jaxlns import plot

    wp = instance("cross6-T30-waypoint")
    assert wp.safety == "waypoint"
    title = plot.plot_problem(wp).axes[0].get_title()
    assert title.startswith(wp.name) and "waypoint safety" in title
    assert "only the waypoints must lie in the regions" in title

    seg = envs.generate("simple", 1, T=20)
    assert seg.safety == "segment"
    assert plot.plot_problem(seg).axes[0].get_title() == seg.name

    path = graph.simple_paths(wp, max_paths=1)[0]
    s = graph.path_to_assignment(wp, path)
    r = solve_fixed(wp, s)
    plan = Plan(wp.label(), "qp", "feasible", r.objective, None, np.asarray(s), r.x, r.u)
    assert check_plan(wp, plan).valid  # cuts across obstacles between waypoints, yet valid
    fig = plot.plot_problem(wp, [plan])
    assert "INVALID" not in " ".join(_legend_texts(fig.axes[0]))
    plot.save_figure(fig, tmp_path / "waypoint.png")


def test_region_labels_sharing_a_centre_do_not_overlap():
    """cross6: two bars of a cross share their centre; their numbers were printed on top of
    each other."""
    from pathlib import Path

    from jaxlns import plot
    from jaxlns.problem import load_problem

    p = load_problem(Path(__file__).parent / "data" / "cross6-T30.json")
    fig = plot.plot_problem(p, [])
    ax = fig.axes[0]
    pos = {t.get_text(): np.asarray(t.get_position()) for t in ax.texts}
    assert set(pos) == {str(i) for i in range(p.n_regions)}
    extent = float(np.ptp(np.vstack([graph.region_vertices(r) for r in p.regions]), 0).max())
    pts = list(pos.values())
    closest = min(np.linalg.norm(a - b) for i, a in enumerate(pts) for b in pts[i + 1:])
    assert closest >= 0.039 * extent, closest

"""Positions in R³ (SPEC §4.1): the problem reader, the plan check, the region graph, the
reference QP and the MIQP against brute force, a 2-D problem embedded in 3-D, bad 3-D input,
the batched QP against Clarabel, batched-lns and bnb against brute force, 2-D results
unchanged.

Kept fast: tiny problems (T <= 7), brute-force truths computed once per module, one batch
shape per safety mode (B = 64, batched-lns's batch, so the search reuses the compilation)."""

from __future__ import annotations

import hashlib
import itertools
import json
import os

import numpy as np
import pytest

import jaxlns
from jaxlns import graph
from jaxlns.cli import main
from jaxlns.miqp import solve_miqp
from jaxlns.plan import Plan, check_plan
from jaxlns.problem import (
    ProblemError,
    Region,
    box,
    double_integrator,
    make_problem,
    problem_from_dict,
)
from jaxlns.qp.reference import solve_fixed
from tests.conftest import DATA
from tests.test_miqp import tiny as tiny2d

SQ2 = np.sqrt(2.0)


def tiny3d(safety: str = "segment", T: int = 7):
    """3 regions of R³: a corridor along x, a shaft up at its far end, and a ramp rising along
    x = z between them (a rotated slab); routes corridor->shaft, ramp->shaft,
    corridor->ramp->shaft. The goal is up the shaft."""
    ramp = (np.array([[1.0, 0, -1], [-1, 0, 1], [1, 0, 1], [-1, 0, -1], [0, 1, 0], [0, -1, 0]])
            / np.array([SQ2, SQ2, SQ2, SQ2, 1, 1])[:, None],
            np.array([0.5 / SQ2, 0.5 / SQ2, 10 / SQ2, -1 / SQ2, 1.5, 0.0]))
    regs = [box(0, 0, 0, 6, 1.5, 1.5), box(4.5, 0, 0, 6, 1.5, 6), ramp]
    return make_problem(regs, [1, 0.75, 0.5, 0, 0, 0], [5.25, 0.75, 4.2, 0, 0, 0], T=T,
                        dt=6 / (T - 1), u_max=8.0, v_max=4.0, safety=safety,
                        name=f"tiny3d-{safety}")


def embedded(p2):
    """The 2-D problem ``p2`` in 3-D: each region a slab ``|z| <= h``, z fixed at 0 at the ends,
    the 3-D double integrator of the same drag."""
    h = 0.25
    z_rows = np.array([[0, 0, 1.0], [0, 0, -1]])
    regs = [(np.vstack([np.c_[r.A, np.zeros(len(r.b))], z_rows]), np.r_[r.b, h, h])
            for r in p2.regions]

    def lift(x):
        return [x[0], x[1], 0.0, x[2], x[3], 0.0]

    return make_problem(regs, lift(p2.x0), lift(p2.xf), T=p2.T, dt=p2.dt, u_max=p2.u_max,
                        v_max=p2.v_max, safety=p2.safety, name=f"{p2.name}-in-3d")


def brute_force(p):
    best = (np.inf, None)
    for s in itertools.product(range(p.n_regions), repeat=p.n_assign):
        r = solve_fixed(p, np.array(s))
        if r.objective < best[0]:
            best = (r.objective, np.array(s))
    return best


@pytest.fixture(scope="module")
def truth():
    out = {}
    for safety, T in (("segment", 7), ("waypoint", 6)):
        p = tiny3d(safety, T)
        out[safety] = (p, *brute_force(p))
    return out


# ---------------------------------------------------------------------------------------------
# the problem and its geometry
# ---------------------------------------------------------------------------------------------
def test_dimension_and_default_dynamics():
    p = tiny3d()
    assert p.dim == 3 and p.nx == 6 and p.nu == 3
    A, B = double_integrator(0.1, d=3)
    assert np.array_equal(p.A, A) and np.array_equal(p.B, B)
    assert np.array_equal(A[:3, 3:], np.eye(3)) and np.array_equal(A[3:, 3:], -0.1 * np.eye(3))
    assert "-0.0" not in p.to_json()
    # the 2-D default is the matrix of SPEC §1, entry for entry
    A2, B2 = double_integrator(0.1)
    assert A2.tolist() == [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -0.1, 0], [0, 0, 0, -0.1]]
    assert B2.tolist() == [[0, 0], [0, 0], [1, 0], [0, 1]]
    assert tiny2d().dim == 2


def test_box_and_vertices_in_3d():
    A, b = box(0, 0, 0, 1, 2, 3)
    assert A.tolist() == np.vstack([np.eye(3), -np.eye(3)]).tolist() and "-0.0" not in str(A)
    v = graph.region_vertices(Region(A, b))
    assert v.shape == (8, 3)
    assert {tuple(x) for x in v} == set(itertools.product((0, 1), (0, 2), (0, 3)))
    assert graph.region_measure(v) == pytest.approx(6.0)
    ramp = tiny3d().regions[2]
    vr = graph.region_vertices(ramp)
    assert vr.shape == (8, 3) and np.all(vr @ ramp.A.T - ramp.b <= 1e-9)
    # |x - z| <= 0.5, 1 <= x + z <= 10, 0 <= y <= 1.5: a box of sides 1, 9/sqrt2, 1.5 rotated
    assert graph.region_measure(vr) == pytest.approx((1 / SQ2) * (9 / SQ2) * 1.5)


def test_region_graph_in_3d():
    p = tiny3d()
    G = graph.region_graph(p)
    assert sorted(G.edges()) == [(0, 1), (0, 2), (1, 2)]
    assert G.nodes[0]["centre"].shape == (3,)
    assert G.nodes[1]["area"] == pytest.approx(1.5 * 1.5 * 6)
    assert graph.start_regions(p) == [0, 2] and graph.goal_regions(p) == [1]
    pts = graph.transition_points(p, [0, 2, 1])
    assert pts.shape == (4, 3)
    for (a, b_), q in zip([(0, 2), (2, 1)], pts[1:-1]):
        assert p.regions[a].contains(q, 1e-7) and p.regions[b_].contains(q, 1e-7)
    s = graph.path_to_assignment(p, [0, 1])
    assert s[0] == 0 and s[-1] == 1


# ---------------------------------------------------------------------------------------------
# bad 3-D input: exit 2, one line naming the field
# ---------------------------------------------------------------------------------------------
def _bad(**change):
    d = tiny3d().to_dict()
    for k, v in change.items():
        if callable(v):
            v(d)
        else:
            d[k] = v
    return d


def _set_region(i, A, b):
    def f(d):
        d["regions"][i] = {"A": A, "b": b}
    return f


BAD_3D = [
    # mixed dimensions
    (_bad(r=_set_region(1, [[1, 0], [0, 1], [-1, 0], [0, -1]], [6, 6, 0, 0])), "regions[1].A",
     "has 2 columns, regions[0] has 3"),
    # positions of 4 coordinates
    (_bad(r=lambda d: d.update(regions=[{"A": np.vstack([np.eye(4), -np.eye(4)]).tolist(),
                                         "b": [1.0] * 8}])), "regions[0].A", "2-D or 3-D"),
    # x0 of the 2-D state
    (_bad(x0=[1, 0.75, 0, 0]), "x0", "must have 6 entries"),
    # a state shorter than the position (custom dynamics nx = 2 < d = 3)
    (_bad(dynamics={"A": [[0, 0], [0, 0]], "B": [[1], [0]]}, R=[[1]], x0=[1, 0.75],
          xf=[5, 0.75]), "x0", "fewer than the 3 position coordinates"),
    # a start above every region (its z)
    (_bad(x0=[1, 0.75, 9, 0, 0, 0]), "x0", "position (1, 0.75, 9) lies outside every region"),
    (_bad(xf=[5.25, 0.75, 4.2, 0, 0, 9]), "xf", "velocity entries exceed v_max"),
    # an unbounded 3-D region (no upper z)
    (_bad(r=_set_region(1, [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, -1]],
                        [6, 1.5, -4.5, 0, 0])), "regions[1]", "unbounded"),
]


@pytest.mark.parametrize("doc,field,what", BAD_3D, ids=[f"{f}:{w[:20]}" for _, f, w in BAD_3D])
def test_bad_3d_input_names_the_field(doc, field, what, tmp_path, capsys):
    with pytest.raises(ProblemError) as e:
        problem_from_dict(doc, source="p.json")
    assert e.value.field == field and what in str(e.value), str(e.value)
    f = tmp_path / "p.json"
    f.write_text(json.dumps(doc))
    plan = tmp_path / "r.json"
    plan.write_text("{}")
    code = main(["check", str(f), str(plan)])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"{f}: {field}: " in lines[0], err


# ---------------------------------------------------------------------------------------------
# the plan check: a valid 3-D plan, then one hand-broken copy per rule
# ---------------------------------------------------------------------------------------------
def test_plan_check_in_3d(truth):
    p, best, s = truth["segment"]
    q = solve_fixed(p, s)
    good = Plan(p.label(), "qp", "feasible", q.objective, regions=s, x=q.x, u=q.u)
    assert check_plan(p, good).valid
    # positions are not velocities: a z above v_max is no v_max violation
    tall = p.replace(v_max=4.1, u_max=None)
    qt = solve_fixed(tall, s)
    assert np.max(qt.x[:, 2]) > 4.1 - 0.2 and check_plan(tall, Plan(
        "", "qp", "feasible", qt.objective, regions=s, x=qt.x, u=qt.u)).valid

    def broken(**kw):
        d = dict(objective=q.objective, regions=s, x=q.x.copy(), u=q.u.copy())
        d.update(kw)
        return check_plan(p, Plan(p.label(), "qp", "feasible", **d))

    x = q.x.copy()
    x[3, 2] += 0.5  # z off its trapezoid step
    rep = broken(x=x)
    assert not rep.valid and any("dynamics" in f for f in rep.failures)
    x = q.x.copy()
    x[-1, 2] += 1e-3
    assert any("boundary" in f for f in broken(x=x).failures)
    u = q.u.copy()
    u[2, 2] = 9.0
    assert any("u_max" in f for f in broken(u=u).failures)
    x = q.x.copy()
    x[3, 5] = 4.5  # vz
    assert any("x[k>=3]" in f for f in broken(x=x).failures)
    x = q.x.copy()
    x[1:-1, 2] = 7.0  # above the shaft
    assert any("region" in f for f in broken(x=x).failures)
    assert any("stated objective" in f for f in broken(objective=q.objective * 1.01).failures)


# ---------------------------------------------------------------------------------------------
# the MIQP against brute force; a 2-D problem embedded in 3-D
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("safety", ["segment", "waypoint"])
@pytest.mark.parametrize("formulation", ["hull", "bigm"])
def test_miqp_equals_brute_force_3d(truth, safety, formulation):
    p, best, _ = truth[safety]
    assert np.isfinite(best)
    r = solve_miqp(p, formulation=formulation, time_limit=60, isolate=False, mip_gap=1e-6)
    assert r.status == "optimal"
    assert r.objective == pytest.approx(best, rel=1e-5)
    assert r.lower_bound <= r.objective + 1e-9


def test_2d_problem_embedded_in_3d_has_the_2d_optimum():
    p2 = tiny2d("segment", 7)
    p3 = embedded(p2)
    assert p3.dim == 3 and p3.nx == 6
    r2 = solve_miqp(p2, time_limit=60, isolate=False, mip_gap=1e-6)
    r3 = solve_miqp(p3, time_limit=60, isolate=False, mip_gap=1e-6)
    assert r2.status == r3.status == "optimal"
    assert r3.objective == pytest.approx(r2.objective, rel=1e-5)
    q2, q3 = solve_fixed(p2, r2.regions), solve_fixed(p3, r2.regions)
    assert q3.objective == pytest.approx(q2.objective, rel=1e-6)
    assert np.max(np.abs(q3.x[:, 2])) < 1e-6 and np.max(np.abs(q3.u[:, 2])) < 1e-6


# ---------------------------------------------------------------------------------------------
# the batched QP, batched-lns and bnb in 3-D
# ---------------------------------------------------------------------------------------------
def _agree(p, S, r):
    for i, s in enumerate(S):
        q = solve_fixed(p, s)
        assert bool(r.feasible[i]) == (q.status == "optimal"), (i, q.status)
        if q.status == "optimal":
            assert r.objective[i] == pytest.approx(q.objective, rel=1e-5, abs=1e-7), i
            assert r.lower_bound[i] <= q.objective * (1 + 1e-7) + 1e-9
            plan = Plan(p.label(), "qp", "feasible", float(r.objective[i]), regions=s,
                        x=r.x[i], u=r.u[i])
            assert check_plan(p, plan).valid, i


@pytest.mark.numeric  # the SSE4.2 rerun keeps the segment case
@pytest.mark.parametrize("safety", ["segment", pytest.param("waypoint", marks=pytest.mark.slow)])
def test_batched_qp_agrees_with_clarabel_3d(truth, safety):
    from jaxlns.qp.batched import solve_fixed_batch

    p = truth[safety][0]
    S = graph.random_assignments(p, np.random.default_rng(3), 63)
    S = np.vstack([S, truth[safety][2]])  # B = 64, the brute-force optimum last
    r = solve_fixed_batch(p, S)
    assert 0 < r.feasible.sum() < len(S)
    _agree(p, S, r)
    assert r.objective[-1] == pytest.approx(truth[safety][1], rel=1e-6)


@pytest.mark.numeric
def test_reach_screen_in_3d(truth):
    """With |v| <= 2, a switch into the shaft at the first waypoint is out of reach (x from 1
    to 4.5 in one step of 1 s): screened, no iteration; a sequence that reaches it in time
    iterates."""
    from jaxlns.qp.batched import solve_fixed_batch

    p = truth["segment"][0].replace(v_max=2.0)  # the shapes of the other tests
    S = np.tile([0, 0, 0, 1, 1, 1], (64, 1))
    S[0] = [0, 1, 1, 1, 1, 1]
    r = solve_fixed_batch(p, S)
    assert not r.feasible[0] and r.iterations[0] == 0 and r.lower_bound[0] == np.inf
    assert solve_fixed(p, S[0]).status == "infeasible"
    assert r.iterations[1] > 0


@pytest.mark.numeric
@pytest.mark.slow  # once in CI (the QPs it rests on are rechecked under SSE4.2 above)
def test_batched_lns_and_bnb_prove_the_3d_optimum(truth):
    p, best, _ = truth["segment"]
    for method in ("bnb", "batched-lns"):
        plan = jaxlns.solve(p, method=method, time_limit=120, seed=0)
        assert plan.status == "optimal", method
        assert plan.objective == pytest.approx(best, rel=1e-6), method
        assert plan.lower_bound <= best * (1 + 1e-6) and check_plan(p, plan).valid


def test_bound_in_3d(truth):
    from jaxlns.bound import lower_bound

    p, best, _ = truth["segment"]
    b = lower_bound(p)
    assert b.status == "optimal" and 0 < b.lower_bound <= best * (1 + 1e-9)


@pytest.mark.parametrize("method", ["random-lns", "gar-lns"])
def test_lns_planners_in_3d(truth, method):
    p, best, _ = truth["segment"]
    plan = jaxlns.solve(p, method=method, time_limit=1.5, seed=0)
    assert plan.status in ("optimal", "feasible") and check_plan(p, plan).valid
    assert plan.objective >= best * (1 - 1e-6)


def test_policy_features_in_3d(truth):
    from jaxlns.rl.family_mdp import N_REGION_FEATURES, make_env, region_features

    p = truth["segment"][0]
    f = region_features(p)
    assert f.shape == (3, N_REGION_FEATURES) and np.all(np.isfinite(f))
    assert f[1, 2] > f[0, 2]  # the shaft's centre is above the corridor's
    assert np.allclose(f[1, 3:6], np.array([1.5, 1.5, 6.0]) / 6.0)
    cfg, params = make_env([p, tiny3d("segment", 7)], windows=3, solver_data=False)
    assert params.feats.shape == (2, 3, N_REGION_FEATURES) and params.glob.shape == (2, 4)


# ---------------------------------------------------------------------------------------------
# 2-D results are those of the 2-D code: stored numbers
# ---------------------------------------------------------------------------------------------
def _digest(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.asarray(a, float)).tobytes()).hexdigest()


def _isa() -> list:
    try:
        flags = open("/proc/cpuinfo").read().split("flags")[1].split("\n")[0].split()
    except (OSError, IndexError):
        flags = []
    return [f for f in ("avx512f", "avx2", "fma") if f in flags]


def _fingerprint() -> dict:
    import jax
    import scipy

    try:  # XLA tunes its code to the processor model; its thread pool follows the core count
        model = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                     if ln.startswith("model name"))
    except (OSError, StopIteration):
        model = ""
    return dict(jax=jax.__version__, scipy=scipy.__version__, isa=_isa(),
                xla_flags=os.environ.get("XLA_FLAGS", ""), cpu=model, cores=os.cpu_count())


@pytest.mark.numeric
def test_2d_results_unchanged():
    """``solve_fixed_batch`` and ``jaxlns.solve(..., "qp")`` on 2-D problems (segment and
    waypoint mode) give the numbers stored in tests/data/results_2d.json, which the 2-D code
    gave before positions had d dimensions: bit for bit where JAX, scipy, the processor
    model, its core count and instruction set are those that stored them (XLA's rounding
    depends on them), else to the certified
    duality gap (1e-6 relative)."""
    from jaxlns.problem import load_problem
    from jaxlns.qp.batched import solve_fixed_batch

    stored = json.loads((DATA / "results_2d.json").read_text())
    exact = stored["fingerprint"] == _fingerprint()
    for name in ("simple4-T30", "cross6-T30-waypoint"):
        want = stored["results"][name]
        p = load_problem(DATA / f"{name}.json")
        assert p.digest() == want["problem"]
        S = np.array(want["assignments"])
        r = solve_fixed_batch(p, S)
        q = jaxlns.solve(p, method="qp")
        assert r.feasible.tolist() == want["feasible"]
        assert list(map(int, q.regions)) == want["qp_regions"]
        if exact:
            assert [float(v) for v in r.objective] == want["objective"]
            assert [float(v) for v in r.lower_bound] == want["lower_bound"]
            assert r.iterations.tolist() == want["iterations"]
            assert (_digest(r.x), _digest(r.u)) == (want["x"], want["u"])
            assert q.objective == want["qp_objective"]
            assert (_digest(q.x), _digest(q.u)) == (want["qp_x"], want["qp_u"])
        else:  # another CPU or build: the same QP optima, to the solver's certified gap
            np.testing.assert_allclose(r.objective, want["objective"], rtol=1e-6)
            assert q.objective == pytest.approx(want["qp_objective"], rel=1e-6)


# ---------------------------------------------------------------------------------------------
# the 3-D families and their figures
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def families():
    """Each 3-D family at seed 0, T = 20 (tests/test_envs.py's copy), with a batched-lns plan
    (on Clarabel: the search does not wait for a compilation of these shapes; without
    certification it ends when it has converged, in seconds: the limit bounds a loaded
    machine's run)."""
    from jaxlns.envs3d import FAMILIES
    from tests.test_envs import gen

    mp = pytest.MonkeyPatch()
    mp.setenv("JAXLNS_COMPILE", "never")
    out = {}
    try:
        for fam in FAMILIES:
            p = gen(fam, 0)
            out[fam] = (p, jaxlns.solve(p, method="batched-lns", time_limit=20, seed=0,
                                        certify=False))
    finally:
        mp.undo()
    return out


def test_3d_families_plan(families):
    """batched-lns plans each 3-D family (its shapes, dynamics and boxes: tests/test_envs.py);
    the plan passes the check of SPEC §1."""
    for fam, (p, plan) in families.items():
        assert p.dim == 3 and p.nx == 6 and 12 <= p.n_regions <= 30, fam
        assert plan.status in ("optimal", "feasible"), (fam, plan.status)
        assert check_plan(p, plan).valid
        assert len(set(int(s) for s in plan.regions)) >= 3, fam  # start, goal and a way between


def test_plot_and_demo_in_3d(families, tmp_path, capsys):
    p, plan = families["building3d"]
    fp, fr, fig = tmp_path / "p.json", tmp_path / "r.json", tmp_path / "f.png"
    fp.write_text(p.to_json())
    plan.save(fr)
    assert main(["plot", str(fp), str(fr), "--out", str(fig)]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from matplotlib.image import imread

    img = imread(fig)
    assert img.shape[1] > 1.8 * img.shape[0]  # two views side by side
    capsys.readouterr()
    assert main(["demo", "--family", "tower", "--out", str(fig)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--family" in err[0] and "building3d" in err[0]

"""Batched fixed-assignment QPs (jaxlns.qp.batched) against the Clarabel reference.

Every comparison asserts: objective within 1e-4 relative where Clarabel is optimal,
``feasible=False`` / ``inf`` where Clarabel proves infeasibility, and every ``feasible=True``
trajectory passes :func:`jaxlns.plan.check_plan` (never a false "feasible")."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jaxlns.graph import region_vertices
from jaxlns.plan import Plan, check_plan
from jaxlns.problem import Region, box, make_problem
from jaxlns.qp.arrays import to_arrays
from jaxlns.qp.batched import solve_fixed_batch
from jaxlns.qp.reference import solve_fixed

REL = 1e-4
# every test here compares numbers XLA computed: CI reruns them under another instruction set
pytestmark = pytest.mark.numeric


def _compare(problem, S, **options):
    """Solve ``S`` (B, n_assign) both ways; returns (n_optimal, n_infeasible)."""
    S = np.asarray(S)
    res = solve_fixed_batch(problem, S, **options)
    assert res.objective.shape == (len(S),)
    assert res.x.shape == (len(S), problem.T, problem.nx)
    assert res.u.shape == (len(S), problem.T, problem.nu)
    n_opt = n_inf = 0
    for i, s in enumerate(S):
        ref = solve_fixed(problem, s)
        if res.feasible[i]:
            plan = Plan("p", "qp", "feasible", float(res.objective[i]), None, s, res.x[i], res.u[i])
            report = check_plan(problem, plan)
            assert report.valid, (i, report.failures)
        else:
            assert res.objective[i] == np.inf
        if ref.status == "optimal":
            n_opt += 1
            assert res.feasible[i], (i, ref.objective, res.violation[i])
            assert abs(res.objective[i] - ref.objective) <= REL * abs(ref.objective), (
                i, res.objective[i], ref.objective)
        elif ref.status == "infeasible":
            n_inf += 1
            assert not res.feasible[i], i
    return n_opt, n_inf


def _agree(a, b, ia=slice(None), ib=slice(None)):
    """Two solves of the same assignments along different iteration paths (chunks, blocks,
    compaction stages, slot tiers) round differently, and XLA's rounding depends on the CPU it
    compiled for; what the solver promises is accuracy, not bits. Where both runs converged,
    each objective is within its certified duality gap of the QP optimum (``gap <= GAP_TOL (1 +
    objective)``), so the two agree to the sum of the gaps plus a relative 1e-9 of rounding in
    the objective's own sum. Returns how many rows both runs settled."""
    fa, fb = a.feasible[ia], b.feasible[ib]
    ca, cb = a.converged[ia], b.converged[ib]
    both = ca & cb
    assert np.all(fa[both] & fb[both])
    oa, ob = a.objective[ia][both], b.objective[ib][both]
    allowed = a.gap[ia][both] + b.gap[ib][both] + 1e-9 * (1 + np.abs(oa))
    assert np.all(np.abs(oa - ob) <= allowed), np.max(np.abs(oa - ob) - allowed)
    # the paths settle the same rows, but for a rare nearly dependent active set
    assert np.sum(ca != cb) <= max(1, 0.02 * len(ca)), (ca.sum(), cb.sum())
    # and neither calls feasible what a screen proves infeasible (a bound of inf)
    assert not np.any(np.isinf(a.lower_bound[ia]) & fb)
    assert not np.any(np.isinf(b.lower_bound[ib]) & fa)
    return int(both.sum())


def _random_assignments(problem, rng, n):
    from jaxlns import graph

    return graph.random_assignments(problem, rng, n)


# -- host conversion ---------------------------------------------------------------------------
def test_polygon_vertices_box_and_triangle():
    A, b = box(0, 0, 2, 1)
    v = region_vertices(Region(A, b))
    assert v.shape == (4, 2)
    assert np.allclose(sorted(map(tuple, v)), [(0, 0), (0, 1), (2, 0), (2, 1)])
    # a triangle with one redundant facet
    A = np.array([[-1, 0], [0, -1], [1, 1], [1, 0]], float)
    b = np.array([0, 0, 1, 5], float)
    v = region_vertices(Region(A, b))
    assert len(v) == 3
    e0, e1 = v[1] - v[0], v[2] - v[1]
    cross = e0[0] * e1[1] - e0[1] * e1[0]
    assert cross > 0  # counter-clockwise


def test_to_arrays_padding(instance):
    p = instance("cross6-T30")
    pa = to_arrays(p)
    assert pa.facets_A.shape == (6, 4, 2) and pa.facets_b.shape == (6, 4)
    mixed = make_problem([box(0, 0, 2, 2), (np.array([[-1, 0], [0, -1], [1, 1.0]]), [0, 0, 3.0])],
                         [0.5, 0.5, 0, 0], [1, 1, 0, 0], T=10, dt=0.1)
    pa = to_arrays(mixed)
    assert pa.facets_A.shape == (2, 4, 2)
    assert np.all(pa.facets_A[1, 3] == 0) and pa.facets_b[1, 3] == 1.0
    assert np.isinf(pa.u_max) and np.isinf(pa.v_max)


# -- public instances --------------------------------------------------------------------------
def test_known_optimum(instance):
    p = instance("simple4-T30")
    s = np.array([[0] * 9 + [1] * 11 + [2] * 9])
    res = solve_fixed_batch(p, s)
    assert res.feasible[0] and res.converged[0]
    assert abs(res.objective[0] - 1.107381) <= 1e-6 * 1.107381 + 1e-6


@pytest.mark.parametrize("name", ["simple4-T30", "cross6-T30", "cross6-T30-waypoint"])
def test_public_instances(instance, name):
    p = instance(name)
    rng = np.random.default_rng(1)
    S = _random_assignments(p, rng, 16)
    n_opt, n_inf = _compare(p, S)
    assert n_opt >= 4


def test_infeasible_assignments(instance):
    p = instance("simple4-T30")
    S = np.array([
        [0] * 9 + [2] * 20,  # regions 0 and 2 do not overlap
        [0] * 9 + [1] * 11 + [3] * 9,  # 1 and 3 do not overlap
        [0] * 29,  # the goal lies outside region 0
    ])
    res = solve_fixed_batch(p, S)
    assert not res.feasible.any()
    assert np.all(res.objective == np.inf)
    for s in S:
        assert solve_fixed(p, s).status == "infeasible"


def test_bad_regions_shape(instance):
    p = instance("simple4-T30")
    with pytest.raises(ValueError):
        solve_fixed_batch(p, np.zeros((2, 5), int))
    with pytest.raises(ValueError):
        solve_fixed_batch(p, np.full((1, p.n_assign), 9))


# -- hand-made problems ------------------------------------------------------------------------
def _rotated_corridor(safety="segment", T=30, dt=0.2, R=None, thin=1.0):
    """An L-shaped route through two rotated rectangles and a triangle-ish polygon."""
    c, s = np.cos(0.4), np.sin(0.4)
    rot = np.array([[c, -s], [s, c]])

    def rect(x0, y0, x1, y1):
        A, b = box(x0, y0, x1, y1)
        # rotate the box about the origin: {p : A rot' p <= b}
        return A @ rot.T, b

    r0 = rect(0, -0.5 * thin, 4, 0.5 * thin)
    r1 = rect(3, -0.5 * thin, 4, 4)
    r2 = (np.array([[1.0, 0.3], [-1, 0.2], [0.1, -1], [0, 1]]) @ rot.T, np.array([6, -2.5, 1, 5]))
    x0 = np.r_[rot @ [0.5, 0.0], 0, 0]
    xf = np.r_[rot @ [3.5, 3.5], 0, 0]
    return make_problem([r0, r1, r2], x0, xf, T=T, dt=dt, R=R, safety=safety, u_max=30.0,
                        v_max=8.0)


@pytest.mark.parametrize("safety", ["segment", "waypoint"])
def test_rotated_regions(safety):
    p = _rotated_corridor(safety)
    n = p.n_assign
    S = [[0] * (n // 2) + [1] * (n - n // 2), [0] * (n // 3) + [1] * (n - n // 3),
         [0] * 3 + [1] * (n - 3), [0] * (n - 2) + [1] * 2, [0] * n, [1] * n,
         [0] * 10 + [2] * (n - 10)]
    n_opt, n_inf = _compare(p, S)
    assert n_opt >= 3 and n_inf >= 2


@pytest.mark.parametrize("case", ["diagonal_nu1", "constant_state", "unreachable_state"])
def test_uncontrollable_dynamics(case):
    """(A, B) not controllable: one control along the diagonal (nx=2), or a third state no
    control reaches. The terminal response is then singular (it raised LinAlgError): agree
    with Clarabel, and where that state cannot reach xf, every assignment is infeasible."""
    regions = [box(0, 0, 5, 5), box(4, 4, 10, 10)]
    if case == "diagonal_nu1":
        A, B, x0, xf = np.zeros((2, 2)), [[1.0], [1.0]], [1, 1], [9, 9]
    else:
        A, B = np.zeros((3, 3)), [[1.0, 0], [0, 1], [0, 0]]
        x0, xf = [1, 1, 5], [9, 9, 5 if case == "constant_state" else 6]
    p = make_problem(regions, x0, xf, T=20, dt=0.5, A=A, B=B, u_max=20.0, v_max=10.0)
    n = p.n_assign
    S = [[0] * 9 + [1] * (n - 9), [0] * 12 + [1] * (n - 12), [0] * n]
    n_opt, n_inf = _compare(p, S)
    assert (n_opt, n_inf) == ((2, 1) if case != "unreachable_state" else (0, 3))


def test_empty_batch(instance):
    p = instance("simple4-T30")
    res = solve_fixed_batch(p, np.zeros((0, p.n_assign), int))
    assert res.objective.shape == (0,) and res.x.shape == (0, p.T, p.nx)


def test_ill_conditioned():
    """Tiny dt, large R, thin regions: converge to Clarabel's answer or say not feasible."""
    for kw in (dict(dt=0.005, T=40), dict(R=np.diag([1e4, 1e-2])), dict(thin=0.02)):
        p = _rotated_corridor(**kw)
        n = p.n_assign
        S = [[0] * (n // 2) + [1] * (n - n // 2), [0] * 5 + [1] * (n - 5)]
        res = solve_fixed_batch(p, np.array(S))
        for i, s in enumerate(S):
            ref = solve_fixed(p, s)
            if res.feasible[i]:
                plan = Plan("p", "qp", "feasible", float(res.objective[i]), None, np.array(s),
                            res.x[i], res.u[i])
                assert check_plan(p, plan).valid
                if ref.status == "optimal" and res.converged[i]:
                    assert abs(res.objective[i] - ref.objective) <= REL * ref.objective
            if ref.status == "infeasible":
                assert not res.feasible[i]


@pytest.mark.slow  # once in CI, not in its SSE4.2 rerun (the single solves above are)
def test_chunking_matches_one_call(instance, monkeypatch):
    monkeypatch.setenv("JAXLNS_EXPORT", "0")  # the jitted solver's compilations are counted
    p = instance("cross6-T30")
    S = _random_assignments(p, np.random.default_rng(3), 10)
    a = solve_fixed_batch(p, S)
    b = solve_fixed_batch(p, S, chunk=4)
    assert _agree(a, b) >= 3
    # the chunk is the host's: a batch of 4 at chunk 4 and at the default chunk is one
    # compilation (batched-lns passes its batch as the chunk, a map policy's solver does not)
    from jaxlns.qp import compiled
    from jaxlns.qp.batched.solver import solve_jit

    compiled.wait_all()  # a search of an earlier test may still compile in the background
    n = solve_jit._cache_size()
    c = solve_fixed_batch(p, S[:4])
    assert solve_jit._cache_size() == n
    np.testing.assert_array_equal(c.objective, b.objective[:4])


@pytest.mark.numeric
def test_for_query_matches_a_fresh_problem(instance):
    """BatchSolver.for_query swaps the boundary states into the prepared data: its QPs are
    those of the problem with the new start and goal, as Clarabel solves them."""
    from jaxlns.qp.batched import BatchSolver

    p = instance("cross6-T30")
    S = _random_assignments(p, np.random.default_rng(5), 6)
    x0, xf = p.x0.copy(), p.xf.copy()
    x0[: p.dim] += 0.05
    xf[: p.dim] -= 0.05
    q = dataclasses.replace(p, x0=x0, xf=xf)
    res = BatchSolver(p, 8).for_query(x0, xf).solve(S)
    checked = 0
    for i, s in enumerate(S):
        ref = solve_fixed(q, s)
        assert bool(res.feasible[i]) == (ref.status == "optimal") or not res.converged[i]
        if ref.status == "optimal" and res.converged[i]:
            assert abs(res.objective[i] - ref.objective) <= REL * ref.objective
            checked += 1
    assert checked >= 2


# -- horizon buckets (BatchOptions.buckets) ---------------------------------------------------
def test_padded_horizon_ladder():
    """Every T pads to a bucket of at most a quarter more steps (at least MIN_BUCKET), a
    bucket is its own bucket, and few buckets cover a wide range of T."""
    from jaxlns.qp.arrays import MIN_BUCKET, padded_horizon

    buckets = set()
    for T in range(2, 1025):
        Tp = padded_horizon(T)
        assert Tp >= max(T, MIN_BUCKET) and padded_horizon(Tp) == Tp
        assert T <= MIN_BUCKET or Tp < 1.25 * T or Tp == T
        assert padded_horizon(T, False) == T
        buckets.add(Tp)
    assert len(buckets) == 1 + 4 * 6  # 16, then four per octave up to 1024


def _moving_goal(p, T):
    """``p`` with ``T`` steps, a goal reached at speed and a control bound."""
    xf = p.xf.copy()
    xf[p.dim:] = 0.3
    return dataclasses.replace(p, T=T, xf=xf, u_max=4.0)


@pytest.mark.parametrize("case", ["segment", "waypoint", "moving_goal"])
def test_buckets_solve_the_problems_own_qps(instance, case, monkeypatch):
    """Padded to its bucket (the steps past T held at xf, no constraint on them), a problem's
    QPs are its own: Clarabel's optima on the problem of T steps (and its infeasible ones
    infeasible), trajectories of T steps that pass the plan check. Another T of the same
    bucket reuses the compilation; the solver of another query of the map (for_query) solves
    that query's QPs."""
    from jaxlns.qp.batched import BatchSolver
    from jaxlns.qp.batched.solver import solve_jit

    monkeypatch.setenv("JAXLNS_EXPORT", "0")  # the jitted solver's compilations are counted
    p = instance("cross6-T30-waypoint" if case == "waypoint" else "cross6-T30")
    if case == "moving_goal":
        p = _moving_goal(p, 27)  # bucket 28
    S = _random_assignments(p, np.random.default_rng(3), 12)
    n_opt, n_inf = _compare(p, S, buckets=True)
    assert n_opt >= 3
    n = solve_jit._cache_size()
    q = dataclasses.replace(p, T=p.T - 1)  # the same bucket
    S = _random_assignments(q, np.random.default_rng(4), 12)
    n_opt, _ = _compare(q, S, buckets=True)
    assert solve_jit._cache_size() == n and n_opt >= 3
    if case == "moving_goal":
        x0 = q.x0.copy()
        x0[: q.dim] += 0.05
        res = BatchSolver(q, 12, buckets=True).for_query(x0, q.xf).solve(S)
        checked = 0
        for i, s in enumerate(S):
            ref = solve_fixed(dataclasses.replace(q, x0=x0), s)
            if ref.status == "optimal":
                assert res.feasible[i] and res.converged[i]
                assert abs(res.objective[i] - ref.objective) <= REL * ref.objective
                checked += 1
        assert checked >= 3 and res.x.shape == (12, q.T, q.nx)


def test_padded_base_pass_is_the_problems_own():
    """The pass of gains padded past T, with the problem's T traced, equals the T-step pass
    on the first T steps and holds (xf, 0) after them."""
    import jax.numpy as jnp

    from jaxlns.qp.batched import BatchOptions, base_pass, prepare

    p = _moving_goal(_rotated_corridor(T=23), 23)
    data, st = prepare(p)
    dp, sp = prepare(p, BatchOptions(buckets=True))
    assert (st.T, sp.T) == (23, 24) and int(dp.n_steps) == 23
    f = np.random.default_rng(0).standard_normal((23, st.nx + st.nu, 5))
    fp = np.concatenate([f, np.zeros((1,) + f.shape[1:])])
    x, u = base_pass(data.base, jnp.asarray(f))
    xp, up = base_pass(dp.base, jnp.asarray(fp), dp.n_steps)
    scale = 1 + np.abs(np.asarray(x)).max()
    assert np.abs(np.asarray(xp)[:23] - x).max() <= 1e-10 * scale
    assert np.abs(np.asarray(up)[:23] - u).max() <= 1e-10 * scale
    assert np.all(np.asarray(xp)[23:] == p.xf[None, :, None]) and not np.any(np.asarray(up)[23:])
    assert np.allclose(np.asarray(dp.vstar)[: 23 * (st.nx + st.nu)], np.asarray(data.vstar))


@pytest.mark.slow  # once in CI, not in its SSE4.2 rerun (the single solves above are)
def test_compaction_stages(instance):
    """B=64 runs the dual iterations in stages of 64 and 16 live sequences: the results
    match Clarabel and the one-at-a-time solve (stage size 1)."""
    from jaxlns.qp.batched import BatchOptions
    from jaxlns.qp.batched.stages import shrink_factor, stage_sizes

    assert stage_sizes(64, 2) == [64, 32, 16] and stage_sizes(1) == [1]
    assert stage_sizes(64, shrink_factor(BatchOptions(), 64)) == [64, 16]
    assert shrink_factor(BatchOptions(), 4096) == 2
    assert shrink_factor(BatchOptions(shrink=3), 64) == 3
    p = instance("cross6-T30")
    S = _random_assignments(p, np.random.default_rng(5), 64)
    n_opt, n_inf = _compare(p, S)
    assert n_opt >= 10 and n_inf >= 5
    a = solve_fixed_batch(p, S)
    b = solve_fixed_batch(p, S[:8], chunk=1)
    assert _agree(a, b, slice(0, 8)) >= 2


@pytest.mark.slow  # once in CI, not in its SSE4.2 rerun (the single solves above are)
def test_batch_evaluator(instance):
    import jax.numpy as jnp

    from jaxlns.qp.batched import make_batch_evaluator

    p = instance("simple4-T30")
    S = np.array([[0] * 9 + [1] * 11 + [2] * 9, [0] * 9 + [2] * 20])
    f = make_batch_evaluator(p)
    obj, feas = f(jnp.asarray(S))
    assert bool(feas[0]) and not bool(feas[1])
    assert abs(float(obj[0]) - 1.107381) < 1e-5 and np.isinf(float(obj[1]))


# -- generated families (>= 200 pairs with the public instances and hand-made ones) ------------
@pytest.mark.slow
@pytest.mark.parametrize("family", ["simple", "average", "hard"])
@pytest.mark.parametrize("safety", ["segment", "waypoint"])
def test_generated_families(family, safety):
    envs = pytest.importorskip("jaxlns.envs")
    n_opt_total = 0
    for seed in range(3):
        p = envs.generate(family, seed, T=30, safety=safety)
        S = _random_assignments(p, np.random.default_rng(seed), 12)
        n_opt, _ = _compare(p, S)
        n_opt_total += n_opt
    assert n_opt_total >= 10


# -- sharding over several host devices ----------------------------------------------------------
@pytest.mark.slow  # once in CI, not in its SSE4.2 rerun (the single solves above are)
def test_sharded_two_devices(tmp_path):
    code = textwrap.dedent("""
        import numpy as np, jax
        assert jax.local_device_count() == 2, jax.devices()
        from jaxlns.problem import load_problem
        from jaxlns.qp.batched import solve_fixed_batch
        p = load_problem(%r)
        S = np.array([[0] * 9 + [1] * 11 + [2] * 9] * 3 + [[0] * 9 + [2] * 20])
        r = solve_fixed_batch(p, S)
        assert r.feasible.tolist() == [True, True, True, False], r.feasible
        assert abs(r.objective[0] - 1.107381) < 1e-5
        print("OK", jax.local_device_count())
    """) % str(os.path.join(os.path.dirname(__file__), "data", "simple4-T30.json"))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK 2" in out.stdout


# -- internals ---------------------------------------------------------------------------------
@pytest.mark.parametrize("T", [3, 17, 30])
def test_base_pass_matches_riccati_pass(T):
    """The blocked LTI pass of the solver equals the general Riccati pass (and its numpy twin)."""
    import jax.numpy as jnp

    from jaxlns.qp.batched import base_pass, lq_pass, prepare
    from jaxlns.qp.batched.lq import np_lq_pass

    p = _rotated_corridor(T=T)
    data, st = prepare(p)
    hy = np.random.default_rng(T).standard_normal((T, st.nx + st.nu, 5))
    x0, u0 = lq_pass(data.base, jnp.asarray(hy))
    x1, u1 = base_pass(data.base, jnp.asarray(hy))
    g = type(data.base)(*(np.asarray(a) for a in data.base))
    x2, u2 = np_lq_pass(g, hy)
    scale = 1 + np.abs(x2).max()
    for a, b in ((x0, x1), (u0, u1), (x1, x2), (u1, u2)):
        assert np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-10 * scale


@pytest.mark.slow
def test_blocks_match_one_block(instance):
    """A batch larger than ``block`` iterates as independent blocks: same answers."""
    p = instance("cross6-T30")
    S = _random_assignments(p, np.random.default_rng(7), 64)
    a = solve_fixed_batch(p, S, block=0)
    b = solve_fixed_batch(p, S, block=16)
    assert _agree(a, b) >= 10


def test_window_max_matches_numpy():
    """The keyed one-pass window argmax equals numpy's first-maximum argmax per window, with
    ties, -inf rows and mixed signs (float64 keys)."""
    import jax.numpy as jnp

    from jaxlns.qp.batched.ops import window_max

    rng = np.random.default_rng(3)
    v = rng.standard_normal((37, 50)) * 10.0 ** rng.integers(-9, 4, (37, 50))
    v[rng.random(v.shape) < 0.2] = -np.inf
    v[5:9, :10] = 2.5  # a tie: the first row wins
    v[:, 10:13] = -np.inf  # nothing at all
    v[:, 13] = -0.0
    for W in (1, 3, 4):
        m, i = map(np.asarray, window_max(jnp.asarray(v), W))
        c = -(-v.shape[0] // W)
        for w in range(W):
            blk = v[w * c:(w + 1) * c]
            j = np.argmax(blk, axis=0)
            want = blk[j, np.arange(v.shape[1])]
            assert np.allclose(m[w], want, rtol=1e-12, atol=0) or np.array_equal(m[w], want)
            fin = np.isfinite(want)
            assert np.array_equal(i[w][fin], (j + w * c)[fin])
            assert np.all(np.isneginf(m[w][~fin]))


@pytest.mark.slow
def test_slot_tiers_match_all_slots():
    """Blocks of 256 lanes run their cheap iterations on the first third / two thirds of the
    slots while no sequence can outgrow them: the same answers as blocks of 128 (all slots
    always), and right against Clarabel, on a batch whose sequences go deep (up to ~90
    iterations, so they cross the tiers)."""
    from jaxlns import envs

    p = envs.generate("hard", 1, T=40)
    S = _random_assignments(p, np.random.default_rng(5), 256)
    a = solve_fixed_batch(p, S)  # one block of 256: tiers
    b = solve_fixed_batch(p, S, block=128)  # two blocks of 128: all slots
    assert a.iterations.max() >= 40
    # the same answers where both settle (an unsettled one, feasible but not converged, may
    # stop at a slightly different point: the tiers round differently)
    assert _agree(a, b) >= 100
    # every QP against Clarabel: a sequence can need more than k_active=48 constraints, or its
    # active set turns nearly dependent (it then stops unsettled: not feasible, or not
    # converged) but it never claims a wrong optimum; with the refactorization of the last
    # compaction stage (refactor=4) no fewer settle, and none claims a wrong optimum either
    c = solve_fixed_batch(p, S, refactor=4)
    assert c.converged.sum() >= a.converged.sum()
    n_opt = n_miss = 0
    for i, s in enumerate(S):
        ref = solve_fixed(p, s)
        if ref.status == "infeasible":
            assert not a.feasible[i]
        for r in (a, c):
            if r.converged[i]:
                assert r.gap[i] <= 1e-6 * (1 + r.objective[i])
                assert ref.status == "optimal"
                assert abs(r.objective[i] - ref.objective) <= REL * ref.objective, i
        if ref.status == "optimal":
            n_opt += 1
            n_miss += not a.converged[i]
    assert n_opt >= 100 and n_miss <= 0.02 * n_opt, (n_opt, n_miss)
    # sequence 69 alone with 96 slots: its active set turns nearly dependent and the rank-one
    # updates lose tightness; it ends 0.6% above Clarabel's optimum, so the duality gap must
    # withhold "converged" (it was claimed before the gap check)
    one = solve_fixed_batch(p, S[69:70], k_active=96, rounds=400)
    ref = solve_fixed(p, S[69])
    assert ref.status == "optimal"
    if one.feasible[0] and one.objective[0] > ref.objective * (1 + REL):
        assert not one.converged[0] and one.gap[0] >= one.objective[0] - ref.objective


@pytest.mark.parametrize("safety", ["segment", "waypoint"])
def test_reach_screen_is_sound(safety):
    """The reach screen (bounding boxes, bounded position steps) only ever rejects assignments
    Clarabel proves infeasible, and catches the switch times that leave no time to get there."""
    import jax
    import jax.numpy as jnp

    from jaxlns import envs
    from jaxlns.qp.batched import prepare
    from jaxlns.qp.batched.screen import reach_screen

    caught = 0
    for fam in ("simple", "average", "hard"):
        p = envs.generate(fam, 3, T=25, safety=safety)
        S = _random_assignments(p, np.random.default_rng(11), 96)
        data, st = prepare(p)
        assert st.reach
        screen = jax.jit(lambda s, data=data, st=st: reach_screen(data, st, s))
        bad = np.asarray(screen(jnp.asarray(S.T)))
        for i in np.nonzero(bad)[0]:
            assert solve_fixed(p, S[i]).status == "infeasible", (fam, i)
        caught += bad.sum()
    assert caught >= 30


def test_reach_screen_off_without_a_step_bound():
    """No v_max, or a position that drifts by itself (A couples positions): no step bound, so
    the screen is off and nothing is rejected by it."""
    from jaxlns.qp.batched import prepare

    p = _rotated_corridor(T=12)
    d = p.to_dict()
    d["v_max"] = None
    from jaxlns.problem import problem_from_dict

    assert not prepare(problem_from_dict(d))[1].reach
    d = p.to_dict()
    A = np.array(d["dynamics"]["A"], float)
    A[0, 0] = 0.1
    d["dynamics"]["A"] = A.tolist()
    assert not prepare(problem_from_dict(d))[1].reach
    assert prepare(p)[1].reach == (p.v_max is not None)


def test_sweep_inverse_matches_numpy():
    """The refactorization's pure-XLA inverse (pivoted sweep operator) of the tight submatrix,
    against numpy, on well and badly conditioned SPD matrices with holes in the mask."""
    import jax.numpy as jnp

    from jaxlns.qp.batched.refactor import _sweep_inverse

    rng = np.random.default_rng(0)
    k, nb = 12, 6
    Ms, Js = [], []
    for b in range(nb):
        A = rng.standard_normal((k, k - 3 * (b % 2)))  # odd lanes: rank-deficient + ridge
        M = A @ A.T + (1e-6 if b % 2 else 1.0) * np.eye(k)
        Ms.append(M)
        Js.append(rng.random(k) < 0.7)
    M = np.stack(Ms, -1)
    J = np.stack(Js, -1)
    H = np.asarray(_sweep_inverse(jnp.asarray(M), jnp.asarray(J)))
    for b in range(nb):
        j = J[:, b]
        ref = np.linalg.inv(M[np.ix_(j, j, [b])][..., 0])
        got = H[:, :, b]
        assert np.allclose(got[np.ix_(j, j)], ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
        assert np.all(got[~j] == 0) and np.all(got[:, ~j] == 0)

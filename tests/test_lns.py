"""LNS planners: valid plans, never below a proven optimum, time limits kept, seeds honoured."""

from __future__ import annotations

import time

import numpy as np
import pytest

import jaxlns
from tests.conftest import KNOWN_OPTIMA

METHODS = ["random-lns", "gar-lns", "batched-lns"]


@pytest.mark.parametrize("method", METHODS)
def test_valid_and_not_below_optimum(instance, method):
    p = instance("simple4-T30")
    t0 = time.perf_counter()
    plan = jaxlns.solve(p, method=method, time_limit=8.0, seed=1)
    wall = time.perf_counter() - t0
    assert plan.status in ("feasible", "optimal")
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective >= KNOWN_OPTIMA["simple4-T30"] * (1 - 1e-5)
    assert plan.runtime_s <= 8.0 * 1.1 + 1.0  # +1 s: first-call imports in this process
    assert wall <= 8.0 * 1.1 + 1.0
    if plan.lower_bound is not None:
        assert plan.lower_bound <= plan.objective


def test_batched_lns_finds_public_optimum(instance):
    p = instance("cross6-T30")
    plan = jaxlns.solve(p, method="batched-lns", time_limit=20.0, certify=False)
    assert plan.objective == pytest.approx(KNOWN_OPTIMA["cross6-T30"], rel=1e-3)
    assert plan.stats["search_converged"]


def test_batched_lns_seed_determinism(instance):
    """Same seed, same plan once the shape is compiled (a cold first run evaluates its first
    candidates with Clarabel while JAX compiles, which can steer the search elsewhere)."""
    p = instance("cross6-T30")
    from jaxlns.lns.batched import _Search

    search = _Search(p, 64, np.random.default_rng(0), {})
    assert search.ready.wait(300), "the batched solver did not compile"
    a = jaxlns.solve(p, method="batched-lns", time_limit=20.0, seed=3, certify=False)
    b = jaxlns.solve(p, method="batched-lns", time_limit=20.0, seed=3, certify=False)
    assert np.array_equal(a.regions, b.regions) and a.objective == b.objective


def test_batched_lns_certifies_with_bound(instance):
    p = instance("simple4-T30")
    plan = jaxlns.solve(p, method="batched-lns", time_limit=40.0)
    assert plan.lower_bound is not None and plan.lower_bound <= plan.objective * (1 + 1e-9)
    assert plan.lower_bound <= KNOWN_OPTIMA["simple4-T30"] * (1 + 1e-4)
    assert "miqp" in plan.stats


def test_waypoint_mode(instance):
    p = instance("cross6-T30-waypoint")
    plan = jaxlns.solve(p, method="batched-lns", time_limit=20.0, certify=False)
    assert jaxlns.check_plan(p, plan).valid
    assert plan.objective >= KNOWN_OPTIMA["cross6-T30-waypoint"] * (1 - 1e-5)


def test_given_regions_are_a_warm_start(instance):
    p = instance("simple4-T30")
    opt = np.array([0] * 9 + [1] * 11 + [2] * 9)
    plan = jaxlns.solve(p, method="gar-lns", time_limit=4.0, regions=opt)
    assert plan.objective == pytest.approx(KNOWN_OPTIMA["simple4-T30"], rel=1e-5)

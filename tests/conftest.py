"""Shared fixtures. Instances with proven optima come from ../shared/instances when present,
with copies in tests/data so a clone on its own still tests against them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# the CLI runs of the tests leave no compiling children behind (tests/test_compile_cache.py
# turns them on where it tests them)
os.environ.setdefault("JAXLNS_PRECOMPILE", "0")

DATA = Path(__file__).parent / "data"

#: proven MIQP optima of shared/instances (independent SCIP formulation, rel. tol ~1e-6)
KNOWN_OPTIMA = {
    "simple4-T30": 1.107381,
    "cross6-T30": 1.107381,
    "cross6-T30-waypoint": 0.618218,
}


@pytest.fixture(scope="session")
def instance():
    from jaxlns.problem import load_problem

    cache = {}

    def get(name: str):
        if name not in cache:
            cache[name] = load_problem(DATA / f"{name}.json")
        return cache[name]

    return get


#: the test files that take longest on 2 cores, in that order: they run first, so that the
#: two workers of ``pytest -n 2 --dist loadfile --no-loadscope-reorder`` (.ci/run) end
#: together rather than one of them running the longest file alone at the end
_LONGEST_FIRST = ("test_notebooks.py", "test_rl.py", "test_batched.py", "test_rl_map.py",
                  "test_experiment.py", "test_3d.py", "test_bound.py", "test_fuzz.py",
                  "test_training_inputs.py", "test_lns.py", "test_properties.py", "test_envs.py",
                  "test_miqp.py", "test_compile_cache.py", "test_batch.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's order kept

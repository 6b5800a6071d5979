"""Method options as frozen dataclasses: every field checked (a bad value is a ValueError
naming the method and the option), defaults as the methods document them, the names
``jaxlns.solve`` warns against taken from the fields, and the CLI's exit 2 for a bad one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxlns
from jaxlns.lns.batched import BatchedLNSOptions
from jaxlns.lns.gar_lns import GarLNSOptions
from jaxlns.lns.random_lns import RandomLNSOptions
from jaxlns.miqp import MIQPOptions
from jaxlns.options import OptionError
from jaxlns.solve import METHODS, _resolve
from tests._reliability import cli

#: a bad value of every field of every method's options
BAD = {
    BatchedLNSOptions: {"batch": 0, "paths": 2.5, "per_path": "8", "pool": -1,
                        "rescue_per_path": -1, "warm": [[0.5, 1]], "warm_first": 1,
                        "certify": "yes", "k_active": 0, "rounds": 1.0, "shard": "all",
                        "route": "0,1", "geometric": -1, "buckets": "yes", "box_ipm": "no",
                        "windows": "no"},
    GarLNSOptions: {"window": 0, "sub_time_limit": 0.0},
    RandomLNSOptions: {"subset_frac": 0.0, "sub_time_limit": float("nan")},
    MIQPOptions: {"solver": "", "formulation": "hulls", "transitions": "no", "time_limit": -1,
                  "mip_gap": -1e-4, "warm_start": [[0, 1]], "allowed": [0, 1], "isolate": None,
                  "threads": 0, "solver_params": [("limits/gap", 0.1)], "verbose": 1},
}


def _policy_options():
    from jaxlns.rl.policy import PolicyOptions

    return PolicyOptions


@pytest.mark.parametrize("cls", list(BAD))
def test_every_field_rejects_a_bad_value_naming_it(cls):
    assert set(BAD[cls]) == {f.name for f in dataclasses.fields(cls)}  # every field is tried
    for name, bad in BAD[cls].items():
        with pytest.raises(ValueError, match=rf"^{cls.METHOD}: {name} must be .*, got "):
            cls(**{name: bad})


def test_policy_options_reject_bad_values():
    cls = _policy_options()
    bad = {"samples": -1, "temperatures": (1.0, 0.0), "refine": "no", "warm": 0}
    assert set(bad) == {f.name for f in dataclasses.fields(cls)}
    for name, v in bad.items():
        with pytest.raises(OptionError, match=rf"^policy: {name} must be "):
            cls(**{name: v})
    assert cls(temperatures=2).temperatures == (2.0,)
    assert cls(samples=np.int64(8)).samples == 8


def test_defaults_are_the_methods_documented_ones():
    """The defaults each method applied to an option it was not given."""
    assert dataclasses.asdict(BatchedLNSOptions()) == {
        "batch": 64, "paths": 32, "per_path": 8, "pool": 4, "rescue_per_path": 256,
        "warm": (), "warm_first": False, "certify": True,
        "k_active": None, "rounds": None, "shard": None,  # None: BatchOptions' own default
        "route": None, "geometric": 4, "buckets": True, "box_ipm": True,
        "windows": True}
    assert BatchedLNSOptions().solver_options() == {"buckets": True}
    assert BatchedLNSOptions(k_active=96, shard=False, buckets=False).solver_options() == {
        "k_active": 96, "shard": False, "buckets": False}
    assert dataclasses.asdict(GarLNSOptions()) == {"window": None, "sub_time_limit": 10.0}
    assert GarLNSOptions().window_for(23) == 5 and GarLNSOptions().window_for(4) == 2
    assert GarLNSOptions(window=3).window_for(23) == 3
    assert dataclasses.asdict(RandomLNSOptions()) == {"subset_frac": 0.2, "sub_time_limit": 10.0}
    from jaxlns.rl.policy import TEMPERATURES

    assert dataclasses.asdict(_policy_options()()) == {
        "samples": 256, "temperatures": TEMPERATURES, "refine": True, "warm": None}


def test_declared_names_are_the_fields():
    names = {m: _resolve(m).options for m in METHODS}
    assert names["batched-lns"] == BatchedLNSOptions.names()
    assert names["gar-lns"] == GarLNSOptions.names()
    assert names["random-lns"] == RandomLNSOptions.names()
    assert names["miqp"] == MIQPOptions.names() - {"time_limit"}
    assert names["policy"] == _policy_options().names() | BatchedLNSOptions.names()
    assert names["qp"] == frozenset()


@pytest.mark.parametrize("method, option, bad", [
    ("batched-lns", "batch", 0), ("gar-lns", "window", -2), ("random-lns", "subset_frac", 1.5),
    ("miqp", "threads", 0)])
def test_solve_raises_for_a_bad_value_and_warns_for_an_unknown_name(method, option, bad):
    p = jaxlns.generate("simple", seed=1, T=12)
    with pytest.raises(ValueError, match=f"{method}: {option} must be"):
        jaxlns.solve(p, method, time_limit=5.0, **{option: bad})
    with pytest.warns(UserWarning, match="ignores option.*bogus"):
        jaxlns.solve(p, "qp", bogus=1)


def test_policy_checks_the_batched_lns_options_it_passes_on():
    """Before the checkpoint is read or a sequence sampled."""
    p = jaxlns.generate("simple", seed=1, T=12)
    with pytest.raises(ValueError, match="^batched-lns: pool must be an integer >= 1, got 0"):
        jaxlns.solve(p, "policy", policy="never-read.ckpt", pool=0)
    with pytest.raises(ValueError, match="^policy: warm must be "):
        jaxlns.solve(p, "policy", policy="never-read.ckpt", warm=0)


def test_the_cli_turns_a_bad_option_into_exit_2(tmp_path, monkeypatch):
    """``jaxlns solve`` passes no method options itself; a method that raises OptionError
    (here a registered one that builds its options with a bad value) is bad input: exit 2,
    one line on stderr, no plan written."""

    def strict(problem, req):
        RandomLNSOptions.from_options({"subset_frac": 0})
        raise AssertionError("unreachable")

    strict.options = RandomLNSOptions.names()
    monkeypatch.setitem(METHODS, "strict", strict)
    p, out = tmp_path / "p.json", tmp_path / "r.json"
    jaxlns.save_problem(jaxlns.generate("simple", seed=1, T=12), p)
    code, _, se = cli("solve", p, "--method", "strict", "--quiet", "--out", out)
    assert code == 2, se
    assert se.strip().splitlines() == [
        "jaxlns: error: random-lns: subset_frac must be a number in (0, 1], got 0"]
    assert not out.exists()

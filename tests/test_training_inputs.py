"""Inputs of train / policy / plot / demo / experiment that a newcomer gets wrong, and edge cases:
a checkpoint overwritten by its own learning curve, PPO on fewer episodes than minibatches,
odd --steps, the curve's time stamps, waypoint-safety policies, malformed checkpoint headers,
policy options, unwritable output directories, and plots of plans that are not valid."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxlns
from jaxlns.graph import goal_regions, start_regions
from jaxlns.rl import learning
from jaxlns.rl import train as TR
from jaxlns.rl.networks import NetConfig
from tests._reliability import cli

T, W = 20, 5
TINY = NetConfig(hidden=8, layers=1)


@pytest.fixture(scope="module")
def waypoint_ppo(tmp_path_factory):
    """PPO on one waypoint-safety problem, one episode per iteration (fewer episodes than PPO's
    4 minibatches), for 3 steps (not a multiple of the 2 iterations per compiled chunk)."""
    path = tmp_path_factory.mktemp("a8") / "way.ckpt"
    res = TR.train("average", learning.TrainConfig(algo="ppo", episodes=1, net=TINY), T=T,
                   safety="waypoint", windows=W, problems=1, steps=3, out=path)
    return res, path


def test_ppo_trains_on_fewer_episodes_than_minibatches_for_exactly_odd_steps(waypoint_ppo):
    res, path = waypoint_ppo
    assert res.meta["iterations"] == 3 and len(res.curves[0]) == 3
    assert all(np.isfinite(r["loss"]) for r in res.curves[0])
    _, meta = TR.load_checkpoint(path)
    assert meta["iterations"] == 3 and meta["safety"] == "waypoint"


def test_a_waypoint_policy_proposes_walks_for_waypoint_problems(waypoint_ppo):
    from jaxlns.rl.policy import sample_sequences

    _, path = waypoint_ppo
    p = jaxlns.generate("average", seed=4, T=T, safety="waypoint")
    seqs = sample_sequences(p, str(path), samples=6)
    assert seqs.shape == (7, p.n_assign) and p.n_assign == T
    assert set(seqs[:, 0]) <= set(start_regions(p)) and set(seqs[:, -1]) <= set(goal_regions(p))
    # and a segment-safety problem is refused, naming the field
    seg = jaxlns.generate("average", seed=4, T=T)
    with pytest.raises(TR.PolicyError, match="safety"):
        sample_sequences(seg, str(path), samples=2)


def test_curve_time_stamps_increase_within_a_compiled_chunk(waypoint_ppo):
    """The two iterations of one compiled call (the fixture's first) get their own time
    stamps: no vertical jumps in a learning curve."""
    res, _ = waypoint_ppo
    ts = [r["time_s"] for r in res.curves[0]]
    assert len(ts) == 3 and all(b > a for a, b in zip(ts, ts[1:])), ts


def test_train_out_named_png_is_refused_before_training(tmp_path):
    code, _, se = cli("train", "--family", "average", "--steps", 1, "--out", tmp_path / "p.png")
    assert code == 2 and "overwrite the checkpoint" in se and not (tmp_path / "p.png").exists()
    code, _, se = cli("train", "--family", "average", "--steps", 1, "--out", tmp_path / "a.ckpt",
                      "--curve", tmp_path / "a.ckpt")
    assert code == 2 and "--curve" in se


def test_xla_failure_in_training_is_internal_not_bad_input(tmp_path, monkeypatch):
    import jax

    def boom(*a, **k):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: out of memory")

    monkeypatch.setattr(TR, "train", boom)
    code, _, se = cli("train", "--family", "average", "--steps", 1, "--quiet", "--out",
                      tmp_path / "a.ckpt")
    assert code == 3 and "internal error" in se, se

    def no_sample(*a, **k):
        raise RuntimeError("no feasible sample found for training seeds [100000]")

    monkeypatch.setattr(TR, "train", no_sample)
    code, _, se = cli("train", "--family", "average", "--steps", 1, "--quiet", "--out",
                      tmp_path / "a.ckpt")
    assert code == 2 and "no feasible sample" in se, se


@pytest.mark.parametrize("field,value", [("windows", None), ("windows", "ten"),
                                         ("windows", 0), ("n_regions", "x"),
                                         ("n_regions", True)])
def test_malformed_checkpoint_header_fields_are_refused_by_name(waypoint_ppo, tmp_path, field,
                                                                value):
    from flax import serialization

    _, path = waypoint_ppo
    blob = serialization.msgpack_restore(path.read_bytes())
    meta = json.loads(blob["meta"])
    if value is None:
        del meta[field]
    else:
        meta[field] = value
    blob["meta"] = json.dumps(meta)
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(serialization.msgpack_serialize(blob))
    with pytest.raises(TR.PolicyError, match=field):
        TR.load_checkpoint(bad)
    p = tmp_path / "P.json"
    jaxlns.save_problem(jaxlns.generate("average", seed=4, T=T, safety="waypoint"), p)
    code, _, se = cli("solve", p, "--method", "policy", "--policy", bad, "--quiet", "--out",
                      tmp_path / "R.json")
    assert code == 2 and field in se and len(se.strip().splitlines()) == 1, se


def test_policy_samples_must_be_a_count(waypoint_ppo):
    _, path = waypoint_ppo
    p = jaxlns.generate("average", seed=4, T=T, safety="waypoint")
    for bad in (-1, 2.5, "8"):
        with pytest.raises(ValueError, match="samples"):
            jaxlns.solve(p, "policy", policy=str(path), samples=bad, time_limit=5)


def test_policy_given_to_another_method_is_reported(waypoint_ppo, tmp_path):
    _, path = waypoint_ppo
    p = tmp_path / "P.json"
    jaxlns.save_problem(jaxlns.generate("average", seed=4, T=T), p)
    code, _, se = cli("solve", p, "--method", "qp", "--policy", path, "--quiet", "--out",
                      tmp_path / "R.json")
    assert code == 0 and "--policy is ignored" in se, se


def test_experiment_into_an_unwritable_directory_is_bad_input(tmp_path, monkeypatch):
    import os

    from jaxlns import cli as c

    real = os.access
    monkeypatch.setattr(c.os, "access", lambda p, m: False if str(p) == str(tmp_path)
                        else real(p, m))
    code, _, se = cli("experiment", "report", "--quick", "--out", tmp_path / "rep")
    assert code == 2 and "not writable" in se, se


def test_output_in_a_directory_that_refuses_files_is_bad_input_before_training(tmp_path):
    """/proc refuses new files even to root, whom os.access always says yes to: the check
    must try, or a long training run fails at its end with exit 3."""
    import os

    if not os.path.isdir("/proc/self"):
        pytest.skip("no /proc")
    code, _, se = cli("train", "--family", "average", "--steps", 1, "--quiet", "--out",
                      "/proc/jaxlns-x.ckpt")
    assert code == 2 and "not writable" in se, se
    code, _, se = cli("experiment", "report", "--quick", "--out", "/proc/jaxlns-rep")
    assert code == 2 and "not writable" in se, se


def test_demo_figure_must_be_png(tmp_path):
    code, _, se = cli("demo", "--quiet", "--out", tmp_path / "demo.jpg")
    assert code == 2 and "PNG" in se and not (tmp_path / "demo.jpg").exists()


def test_plot_warns_about_plans_of_other_problems_and_invalid_plans(tmp_path):
    from jaxlns.plan import load_plan

    p, h = tmp_path / "P.json", tmp_path / "H.json"
    jaxlns.save_problem(jaxlns.generate("average", seed=3, T=T), p)
    jaxlns.save_problem(jaxlns.generate("average", seed=5, T=T), h)
    rp, rh, rb = tmp_path / "rp.json", tmp_path / "rh.json", tmp_path / "rb.json"
    assert cli("solve", p, "--method", "qp", "--quiet", "--out", rp)[0] == 0
    assert cli("solve", h, "--method", "qp", "--quiet", "--out", rh)[0] == 0
    broken = load_plan(rp)
    broken.x[:, :2] += 3.0  # off the start, out of the regions: `jaxlns check` rejects it
    broken.save(rb)
    assert cli("check", p, rb)[0] == 1
    code, so, se = cli("plot", p, rp, "--out", tmp_path / "ok.png")
    assert code == 0 and "warning" not in se, se
    code, so, se = cli("plot", p, rh, rb, "--out", tmp_path / "f.png")
    assert code == 0 and (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"
    lines = se.strip().splitlines()
    assert any("rh.json" in ln and "average-s5" in ln for ln in lines), se
    assert any("rb.json" in ln and "INVALID" in ln for ln in lines), se


def test_unknown_options_are_reported_not_silently_dropped():
    import dataclasses
    import warnings

    from jaxlns.miqp import MIQPOptions
    from jaxlns.solve import METHODS, _resolve

    for m in list(METHODS):
        assert isinstance(_resolve(m).options, frozenset), m
    assert _resolve("miqp").options == {f.name for f in dataclasses.fields(MIQPOptions)} - {
        "time_limit"}
    assert {"samples", "temperatures", "certify", "warm_first"} <= _resolve("policy").options
    p = jaxlns.generate("average", seed=4, T=T)
    with pytest.warns(UserWarning, match="ignores option.*temperatur"):
        plan = jaxlns.solve(p, "qp", temperatur=4)
    assert plan.status == "feasible"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert jaxlns.solve(p, "qp").status == "feasible"


@pytest.mark.slow
def test_demo_draws_its_first_plan_then_certifies_it(tmp_path):
    """`jaxlns demo` in a fresh process: the search's plan, checked and drawn, then the MIQP's
    certificate of it within the limit (a bound at most the objective)."""
    import re

    fig = tmp_path / "demo.png"
    code, so, se = cli("demo", "--T", 20, "--time-limit", 20, "--quiet", "--out", fig)
    assert code == 0, se
    first = re.search(r"first plan after ([\d.]+) s: batched-lns: feasible, objective ([\d.e+-]+)",
                      so)
    assert first, so
    assert "plan check (docs/spec.md §1): valid" in so and fig.stat().st_size > 10_000
    final = re.search(r"after [\d.]+ s: batched-lns: (optimal|feasible), objective ([\d.e+-]+)"
                      r", lower bound ([\d.e+-]+)", so)
    assert final, so
    assert float(final.group(3)) <= float(final.group(2)) * (1 + 1e-9)
    assert float(final.group(2)) <= float(first.group(2)) * (1 + 1e-9)

"""When a process that exits after its solve (the CLI) compiles the batched solver, and the
detached child that compiles a shape for the next run (jaxlns/qp/compile_cache.py)."""

from __future__ import annotations

import json
import time

import jaxlns
from jaxlns.qp import compile_cache as CC
from jaxlns.qp.compiled import shape_key
from tests._reliability import cli_subprocess


def test_worth_compiling_rules(monkeypatch, tmp_path):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    a = shape_key(jaxlns.generate("simple", seed=0, T=20), 64, {})
    b = shape_key(jaxlns.generate("simple", seed=0, T=21), 64, {})
    monkeypatch.setattr(CC, "EXITS_AFTER_SOLVE", False)  # a notebook, a benchmark: always
    assert CC.worth_compiling(a, 1.0) and CC.worth_compiling(a, None)
    monkeypatch.setattr(CC, "EXITS_AFTER_SOLVE", True)
    assert not CC.worth_compiling(a, 5.0) and not CC.worth_compiling(a, 10.0)
    assert CC.worth_compiling(a, CC.MIN_LIMIT_S)
    CC.mark_cached(a)
    assert CC.is_cached(a) and not CC.is_cached(b)
    assert CC.worth_compiling(a, CC.MIN_LIMIT_CACHED_S) and not CC.worth_compiling(b, 10.0)
    assert not CC.worth_compiling(a, CC.MIN_LIMIT_CACHED_S - 1)
    monkeypatch.setenv("JAXLNS_COMPILE", "always")
    assert CC.worth_compiling(b, 1.0)
    monkeypatch.setenv("JAXLNS_COMPILE", "never")
    monkeypatch.setattr(CC, "EXITS_AFTER_SOLVE", False)
    assert not CC.worth_compiling(a, None)
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    monkeypatch.setenv("JAXLNS_PRECOMPILE", "1")
    assert not CC.precompile_detached(b, None, 64, {})  # "never" starts no child either
    monkeypatch.delenv("JAXLNS_COMPILE")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")  # no persistent cache: nothing is cached
    assert not CC.is_cached(a) and not CC.precompile_detached(b, None, 64, {})


def test_a_short_cli_run_leaves_the_compilation_to_a_child(tmp_path):
    """A short ``jaxlns solve`` (half of MIN_LIMIT_S: 10 s) on a shape never compiled
    evaluates everything with Clarabel (no compilation competing with it), and a detached
    child then compiles the shape into the persistent cache and marks it, so the next run
    knows it is cached."""
    cache = tmp_path / "jax"
    # (an in-process CLI test may have set JAX_COMPILATION_CACHE_DIR, which would win)
    env = {"JAXLNS_CACHE_DIR": str(cache), "JAX_COMPILATION_CACHE_DIR": str(cache),
           "JAXLNS_PRECOMPILE": "1"}
    prob, out = tmp_path / "p.json", tmp_path / "r.json"
    jaxlns.save_problem(jaxlns.generate("simple", seed=3, T=23), prob)
    # short by the CLI's rule (below MIN_LIMIT_S, and the shape is not cached), yet long
    # enough for Clarabel to evaluate candidates on a loaded machine
    limit = CC.MIN_LIMIT_S / 2
    r = cli_subprocess("solve", prob, "--method", "batched-lns", "--time-limit", str(limit),
                       "--quiet", "--out", out, env=env)
    assert r.returncode == 0, r.stderr
    st = json.loads(out.read_text())["stats"]
    assert st["qps_evaluated"] > 0 and st["qps_by_clarabel_while_compiling"] == st["qps_evaluated"]
    marks = cache.parent / "jax-shapes"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        names = {p.name for p in marks.iterdir()} if marks.exists() else set()
        done = [n for n in names if len(n) == 40]
        if done and not any(n.startswith("problem-") for n in names):
            break
        time.sleep(0.5)
    assert len(done) == 1, names
    assert any(cache.iterdir())  # JAX's persistent cache holds the compilation


def test_the_compile_command_fills_the_cache_ahead(tmp_path):
    """``jaxlns compile`` compiles in the foreground and marks the shape; run again, it finds
    the shape in the cache; a missing file is bad input before anything compiles."""
    cache = tmp_path / "jax"
    env = {"JAXLNS_CACHE_DIR": str(cache), "JAX_COMPILATION_CACHE_DIR": str(cache),
           "JAXLNS_COMPILE": "never"}  # overridden: compiling is the command's purpose
    prob = tmp_path / "p.json"
    jaxlns.save_problem(jaxlns.generate("simple", seed=4, T=19), prob)
    r = cli_subprocess("compile", prob, env=env)
    assert r.returncode == 0 and "compiled in" in r.stdout, r.stderr
    marks = [p for p in (cache.parent / "jax-shapes").iterdir() if len(p.name) == 40]
    assert len(marks) == 1
    # the solver's exported module beside the cache (jaxlns.qp.batched.exported)
    exported = {p.name: p.stat().st_mtime_ns for p in (cache.parent / "jax-exported").iterdir()}
    assert len(exported) == 1 and all(n.endswith(".jaxexport") for n in exported)
    r = cli_subprocess("compile", prob, env=env)
    assert r.returncode == 0 and "in the cache, loaded" in r.stdout, r.stderr
    # a later process loads the module (and the executable); it exports nothing again
    r = cli_subprocess("solve", prob, "--method", "batched-lns", "--time-limit", "6",
                       "--quiet", "--out", tmp_path / "plan.json",
                       env=dict(env, JAXLNS_COMPILE="auto"))
    assert r.returncode == 0, r.stderr
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["status"] in ("feasible", "optimal") and plan["stats"]["evaluator"] == "batched"
    got = jaxlns.load_plan(tmp_path / "plan.json")
    assert jaxlns.check_plan(jaxlns.load_problem(prob), got).valid
    assert {p.name: p.stat().st_mtime_ns
            for p in (cache.parent / "jax-exported").iterdir()} == exported
    r = cli_subprocess("compile", prob, tmp_path / "missing.json", env=env)
    assert r.returncode == 2 and "missing.json" in r.stderr


def test_a_failed_compilation_ends_the_wait(monkeypatch):
    """A compilation that raises wakes its waiters with the error at once, not after the
    whole timeout (an hour for ``jaxlns compile``)."""
    import pytest

    from jaxlns.qp import compiled

    def broken(self, *a, **k):
        raise FloatingPointError("no compile today")

    monkeypatch.setattr(compiled, "solve_batch", broken)
    p = jaxlns.generate("simple", seed=3, T=13)  # a shape no other test compiles
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="no compile today"):
        compiled.wait_compiled(p, batch=8, timeout=120.0)
    assert time.perf_counter() - t0 < 30

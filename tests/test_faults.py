"""Faults (issue 5): a solver that raises, returns garbage, does not converge, runs out of time
or crashes; SIGINT / SIGTERM in the middle of a solve; atomic writes. Whatever happens the
answer is a status or a one-line exit, never a traceback, never a plan marked feasible that
fails the check, never a NaN in a file, never a truncated output file."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

import jaxlns
import jaxlns.io
import jaxlns.qp.reference as reference
from jaxlns.plan import Plan, check_plan
from jaxlns.problem import load_problem
from tests._reliability import (
    SIMPLE4,
    cli,
    plan_json_is_clean,
    popen_cli,
    report,
    small_doc,
    strict_json,
)

OPT = np.array([0] * 9 + [1] * 11 + [2] * 9)
PRIOR = '{"prior": "a complete earlier file"}\n'


@pytest.fixture(scope="module")
def simple4():
    return load_problem(SIMPLE4)


# -- a solver that raises ---------------------------------------------------------------------
@pytest.mark.parametrize("where", ["solve_fixed", "clarabel"])
def test_solver_that_raises(where, simple4, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("solver exploded\nsecond line of the message")

    if where == "solve_fixed":
        monkeypatch.setattr(reference, "solve_fixed", boom)
    else:
        monkeypatch.setattr(reference.clarabel, "DefaultSolver", boom)
    with pytest.raises(RuntimeError):  # the API lets the caller see the exception ...
        jaxlns.solve(simple4, method="qp")
    out = tmp_path / "r.json"
    out.write_text(PRIOR)
    code, so, err = cli("solve", SIMPLE4, "--method", "qp", "--quiet", "--out", out)
    # ... the CLI answers exit 3 with one line, and the earlier file is untouched
    assert code == 3, (code, err)
    assert err.count("\n") == 1 and "Traceback" not in err and "internal error" in err, err
    assert out.read_text() == PRIOR
    report(f"faults: {where} raises -> API exception, CLI exit 3 one line, prior file kept", 2)


# -- a solver that returns garbage ---------------------------------------------------------------
def _garbage(kind: str, good: reference.QPResult, p) -> reference.QPResult:
    x, u = good.x.copy(), good.u.copy()
    obj = good.objective
    if kind == "nan x":
        x[3, 1] = np.nan
    elif kind == "inf u":
        u[5, 0] = np.inf
    elif kind == "noise":
        x += np.random.default_rng(0).normal(size=x.shape)
    elif kind == "low objective":
        obj = 0.5 * obj
    elif kind == "nan objective":
        obj = float("nan")
    elif kind == "wrong shape":
        x = x[:-1]
    elif kind == "no trajectory":
        x = u = None
    elif kind == "zeros":
        x, u, obj = np.zeros_like(x), np.zeros_like(u), 0.0
    return reference.QPResult("optimal", obj, x, u, 0.0, "Solved")


GARBAGE = ["nan x", "inf u", "noise", "low objective", "nan objective", "wrong shape",
           "no trajectory", "zeros"]


@pytest.mark.parametrize("kind", GARBAGE)
def test_solver_that_returns_garbage(kind, simple4, tmp_path, monkeypatch):
    good = reference.solve_fixed(simple4, OPT)
    bad = _garbage(kind, good, simple4)
    monkeypatch.setattr(reference, "solve_fixed", lambda *a, **k: bad)
    plan = jaxlns.solve(simple4, method="qp", regions=OPT)
    assert plan.status == "error" and plan.x is None and plan.objective is None
    assert "failed the check" in plan.stats["error"]
    out = tmp_path / "r.json"
    code, so, err = cli("solve", SIMPLE4, "--method", "qp", "--regions",
                        ",".join(map(str, OPT)), "--quiet", "--out", out)
    assert code == 1, (code, err)
    d = plan_json_is_clean(out.read_text())
    assert d["status"] == "error"
    report(f"faults: Clarabel returns garbage ({kind}) -> status error, exit 1", 2)


def test_batched_solver_returning_garbage_is_never_feasible(simple4, monkeypatch):
    """batched-lns trusting a batch solver that calls garbage feasible: the dispatcher's check
    turns the plan into status "error" (or the search keeps a genuinely valid one)."""
    import jaxlns.qp.batched as batched

    def fake(problem, regions, **kw):
        regions = np.asarray(regions)
        n = len(regions)
        rng = np.random.default_rng(n)
        return batched.BatchResult(
            objective=np.full(n, 1e-3), feasible=np.ones(n, bool), violation=np.zeros(n),
            x=rng.normal(size=(n, problem.T, problem.nx)),
            u=rng.normal(size=(n, problem.T, problem.nu)),
            converged=np.ones(n, bool), iterations=np.ones(n, int))

    monkeypatch.setattr(batched, "solve_fixed_batch", fake)
    plan = jaxlns.solve(simple4, method="batched-lns", time_limit=5, certify=False, batch=32)
    assert plan.status in ("error", "feasible", "no_solution")
    if plan.status == "feasible":
        assert check_plan(simple4, plan).valid
    else:
        assert plan.x is None
    report(f"faults: batched solver returns garbage -> batched-lns {plan.status}", 1)


# -- non-convergence is a status -------------------------------------------------------------------
def test_clarabel_not_converging_is_a_status(simple4, tmp_path, monkeypatch):
    real = reference._settings

    def one_iteration(verbose=False):
        s = real(verbose)
        s.max_iter = 1
        return s

    monkeypatch.setattr(reference, "_settings", one_iteration)
    plan = jaxlns.solve(simple4, method="qp", regions=OPT)
    assert plan.status == "error" and plan.x is None
    assert plan.stats["solver_status"] in ("MaxIterations", "AlmostSolved", "InsufficientProgress")
    out = tmp_path / "r.json"
    code, _, err = cli("solve", SIMPLE4, "--method", "qp", "--quiet", "--out", out)
    assert code == 1, err
    assert plan_json_is_clean(out.read_text())["status"] == "error"
    report("faults: Clarabel stopped after 1 iteration -> status error, exit 1", 2)


# -- the MIQP: time limit, crash ------------------------------------------------------------------
def test_scip_time_limit():
    p = jaxlns.generate("hard", seed=0, T=80)
    limit = 1.0
    plan = jaxlns.solve(p, method="miqp", time_limit=limit)
    assert plan.status in ("feasible", "no_solution", "optimal"), plan.stats
    if plan.status != "no_solution":
        assert check_plan(p, plan).valid
    startup = 8.0  # child interpreter, cvxpy import and model build on a shared 2-core box
    assert plan.runtime_s <= 1.1 * limit + startup, plan.runtime_s
    report(f"faults: SCIP time limit 1 s on hard T=80 -> {plan.status} in "
           f"{plan.runtime_s:.1f} s", 1)


def test_solver_crash_is_status_error(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXLNS_TEST_SOLVER_CRASH", "1")
    out = tmp_path / "r.json"
    code, so, err = cli("solve", SIMPLE4, "--method", "miqp", "--time-limit", "10", "--quiet",
                        "--out", out)
    assert code == 1, (code, err)
    d = plan_json_is_clean(out.read_text())
    assert d["status"] == "error" and "died" in d["stats"]["error"]
    assert "Traceback" not in err
    report("faults: MIQP child aborts -> exit 1, plan status error", 1)


# -- SIGINT / SIGTERM mid-run ---------------------------------------------------------------------
def _handlers_installed(proc, timeout: float = 600.0) -> bool:
    """Wait until the child's ``main()`` has installed its SIGTERM handler (the bit of
    SIGTERM in ``/proc/PID/status``'s SigCgt mask; the interpreter catches SIGINT from its
    start, so that bit says nothing, and main installs both together): a signal before it
    lands in the imports (a traceback, or death by SIGTERM) on a loaded machine. False when
    the child exited first or never got there."""
    bit = 1 << (signal.SIGTERM - 1)
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        try:
            with open(f"/proc/{proc.pid}/status") as f:
                cgt = next((int(line.split()[1], 16) for line in f
                            if line.startswith("SigCgt:")), 0)
        except OSError:  # exited between poll() and open()
            return False
        if cgt & bit:
            return True
        time.sleep(0.05)
    return False


def _interrupt(method: str, sig: int, delay: float, out, results: dict, problem=SIMPLE4):
    """Run ``method`` by the CLI and send ``sig`` ``delay`` seconds after its main() is
    running (its handlers installed), not after its start: the interpreter's imports take
    seconds more on a loaded machine."""
    out.write_text(PRIOR)
    proc = popen_cli("solve", problem, "--method", method, "--time-limit", "60", "--quiet",
                     "--out", out)
    ready = _handlers_installed(proc)
    time.sleep(delay)
    sent = time.monotonic()
    proc.send_signal(sig)
    try:
        so, se = proc.communicate(timeout=45)
        hung = False
    except Exception:
        proc.kill()
        so, se = proc.communicate()
        hung = True
    results[(method, sig)] = (proc.returncode, time.monotonic() - sent, so, se, hung, ready)


def test_sigint_sigterm_mid_solve(tmp_path):
    """Four solves in parallel, each interrupted; exit 130 and the output is the complete
    earlier file or a complete plan that `jaxlns check` accepts when it says feasible."""
    # (the delays count from the moment each child's main() installed its handlers)
    runs = [("gar-lns", signal.SIGINT, 6.0), ("gar-lns", signal.SIGTERM, 6.5),
            ("batched-lns", signal.SIGINT, 13.0), ("batched-lns", signal.SIGTERM, 14.0)]
    results: dict = {}
    outs = {(m, s): tmp_path / f"{m}-{int(s)}.json" for m, s, _ in runs}
    # batched-lns solves simple4 and proves it optimal within seconds once JAX's compilation
    # is cached: it gets a problem whose certification outlasts the signal (SCIP does not
    # prove average T=80 in 60 s), so the signal lands mid-run, in the search or the MIQP
    big = tmp_path / "average-T80.json"
    jaxlns.save_problem(jaxlns.generate("average", seed=0, T=80), big)
    probs = {"gar-lns": SIMPLE4, "batched-lns": str(big)}
    threads = [threading.Thread(target=_interrupt, args=(m, s, d, outs[(m, s)], results,
                                                         probs[m]))
               for m, s, d in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seen = []
    for (method, sig), (code, after, _so, se, hung, ready) in sorted(results.items()):
        name = f"{method} {signal.Signals(sig).name}"
        assert ready, (name, "main() never installed its handlers", se[-500:])
        assert not hung, name
        assert "Traceback" not in se, (name, se)
        assert code == 130, (name, code, se[-500:])
        text = outs[(method, sig)].read_text()
        if text == PRIOR:
            seen.append(f"{name}: prior file kept")
            continue
        d = plan_json_is_clean(text)
        if d["status"] in ("feasible", "optimal"):
            c, o, e = cli("check", probs[method], outs[(method, sig)])
            assert c == 0, (name, o)
        seen.append(f"{name}: {d['status']} plan, stopped {after:.1f} s after the signal")
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    report("faults: SIGINT/SIGTERM mid-solve -> exit 130, complete file", len(results),
           "; ".join(seen))


class _Kills:
    """``os.kill`` replaced: what it was asked to send (``sent``) and an event set on each."""

    def __init__(self):
        self.sent: list = []
        self.done = threading.Event()

    def __call__(self, pid, sig):
        self.sent.append((pid, sig))
        self.done.set()


@pytest.fixture
def kills(monkeypatch):
    """The CLI's re-delivered signals caught instead of sent (and its record of raised
    interrupts emptied)."""
    from jaxlns import cli as c

    k = _Kills()
    monkeypatch.setattr(os, "kill", k)
    monkeypatch.setattr(c, "_raised", [])
    return k


def test_interrupt_inside_gc_callback_is_not_lost(kills):
    """Python ignores exceptions raised in gc callbacks (JAX registers one): a Ctrl-C landing
    there used to vanish and the solve ran on to its time limit. The CLI's handler must not
    raise there, and must send the signal again shortly after; outside, it raises at once.
    (Checked without real signals: their delivery timing made this test flaky in CI.)"""
    import gc
    import sys

    from jaxlns import cli as c

    sent, done, raised = kills.sent, kills.done, []

    def cb(phase, info):
        if phase == "start" and not raised and not sent:
            try:
                c._on_interrupt(signal.SIGINT, sys._getframe())  # must not raise in here
            except KeyboardInterrupt:
                raised.append(1)

    gc.callbacks.append(cb)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(cb)
    assert not raised
    assert done.wait(5.0), "the interrupt was not sent again"
    assert sent == [(os.getpid(), signal.SIGINT)]
    with pytest.raises(KeyboardInterrupt):
        c._on_interrupt(signal.SIGINT, sys._getframe())
    report("faults: interrupt inside a gc callback is re-delivered, not lost", 1)


def test_interrupt_inside_an_import_is_redelivered(kills, monkeypatch, tmp_path):
    """An interrupt that lands while a module is being imported is not raised there (an
    extension's initialisation calling Python from C++ would end the process with
    std::terminate): it is sent again 50 ms later, and raised once the import is done."""
    import importlib
    import sys

    from jaxlns import cli as c

    sent, done = kills.sent, kills.done
    (tmp_path / "jaxlns_probe_import.py").write_text(
        "import signal, sys\nfrom jaxlns import cli\n"
        "cli._on_interrupt(signal.SIGINT, sys._getframe())\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        importlib.import_module("jaxlns_probe_import")  # must not raise in the module's body
    finally:
        sys.modules.pop("jaxlns_probe_import", None)
    assert done.wait(5.0), "the interrupt was not sent again"
    assert sent == [(os.getpid(), signal.SIGINT)]
    import enum  # nor inside enum's machinery (nanobind's enums run it from C++)

    class Colour(enum.Enum):
        RED = 1

        @classmethod
        def _missing_(cls, value):
            c._on_interrupt(signal.SIGTERM, sys._getframe())
            return cls.RED

    done.clear()
    assert Colour(7) is Colour.RED and done.wait(5.0)
    assert sent[-1] == (os.getpid(), signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        c._on_interrupt(signal.SIGINT, sys._getframe())
    report("faults: interrupt inside an import is re-delivered, not raised there", 2)


def test_interrupt_swallowed_elsewhere_is_redelivered(kills, monkeypatch, capsys):
    """Where Python ignores an exception that _unraisable cannot see (here a weakref callback),
    the CLI's unraisable hook re-delivers the interrupt as its signal and prints nothing;
    other ignored exceptions still reach the previous hook."""
    import sys
    import weakref

    from jaxlns import cli as c

    sent, done, passed = kills.sent, kills.done, []
    monkeypatch.setattr(sys, "unraisablehook", c._lost_interrupts(passed.append))

    class Node:
        pass

    def dying(_ref):
        c._on_interrupt(signal.SIGTERM, None)  # raises: nothing on the stack says "ignored"

    node = Node()
    ref = weakref.ref(node, dying)
    del node
    assert ref() is None
    assert done.wait(5.0), "the interrupt was lost"
    assert sent == [(os.getpid(), signal.SIGTERM)]
    assert passed == [] and capsys.readouterr().err == ""

    def failing(_ref):
        raise ValueError("not an interrupt")

    node = Node()
    ref = weakref.ref(node, failing)
    del node
    assert [u.exc_type for u in passed] == [ValueError] and len(sent) == 1
    import subprocess  # the CLI's main() installs the hook

    code = ("import contextlib, io, sys; from jaxlns.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()): main(['--help'])\n"
            "print(getattr(sys.unraisablehook, 'jaxlns_lost_interrupts', False))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.stdout.strip() == "True", out.stderr[-500:]
    report("faults: interrupt swallowed in a weakref callback is re-delivered, not lost", 1)


def test_interrupted_plan_bound_is_quick(simple4, monkeypatch):
    """An interrupted run's bound gets at most INTERRUPTED_BOUND_S of the time left, and an
    interrupt during it keeps the plan (feasible, marked interrupted)."""
    import importlib

    import jaxlns.bound

    solve_mod = importlib.import_module("jaxlns.solve")  # (jaxlns.solve is the function)

    qp = reference.solve_fixed(simple4, OPT)

    def stopped(problem, req):
        return Plan.found("stopped", qp.objective, OPT, qp.x, qp.u, stats={"interrupted": True})

    monkeypatch.setitem(solve_mod.METHODS, "stopped", stopped)
    given = []

    def recording(problem, time_left):
        given.append(time_left)
        return jaxlns.bound.energy_bound(problem, sound=True), "energy"

    monkeypatch.setattr(jaxlns.bound, "plan_bound", recording)
    plan = jaxlns.solve(simple4, method="stopped", time_limit=300.0)
    assert plan.status == "feasible" and len(given) == 1
    assert 0 < given[0] <= solve_mod.INTERRUPTED_BOUND_S
    assert plan.lower_bound is not None and plan.lower_bound <= plan.objective

    def interrupting(problem, time_left):
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxlns.bound, "plan_bound", interrupting)
    plan = jaxlns.solve(simple4, method="stopped", time_limit=300.0)
    assert plan.status == "feasible" and plan.stats["interrupted"]
    assert check_plan(simple4, plan).valid
    report("faults: an interrupted plan's bound is quick, a second interrupt keeps the plan", 2)


# -- atomic writes -------------------------------------------------------------------------------
def test_bad_input_leaves_prior_output_intact(tmp_path):
    out = tmp_path / "r.json"
    bad = tmp_path / "bad.json"
    n = 0
    for text in ("{", json.dumps({**small_doc(), "T": 1}), json.dumps({**small_doc(),
                                                                       "xf": [99, 99, 0, 0]})):
        bad.write_text(text)
        out.write_text(PRIOR)
        code, _, err = cli("solve", bad, "--method", "qp", "--out", out)
        assert code == 2 and out.read_text() == PRIOR
        n += 1
    code, _, _ = cli("solve", SIMPLE4, "--method", "qp", "--time-limit", "-1", "--out", out)
    assert code == 2 and out.read_text() == PRIOR
    report("faults: bad input leaves an existing output file intact", n + 1)


@pytest.mark.parametrize("fail", ["fsync", "replace", "fchmod", "interrupt"])
def test_atomic_write_leaves_no_temp_files(fail, tmp_path, monkeypatch):
    target = tmp_path / "plan.json"
    target.write_text(PRIOR)
    exc = KeyboardInterrupt if fail == "interrupt" else OSError

    def broken(*a, **k):
        raise exc("injected")

    if fail in ("fsync", "interrupt"):
        monkeypatch.setattr(jaxlns.io.os, "fsync", broken)
    elif fail == "replace":
        monkeypatch.setattr(jaxlns.io.os, "replace", broken)
    else:
        monkeypatch.setattr(jaxlns.io.os, "fchmod", broken)
    with pytest.raises((OSError, KeyboardInterrupt)):
        jaxlns.io.atomic_write_text(target, '{"new": 1}\n')
    monkeypatch.undo()
    assert target.read_text() == PRIOR
    assert sorted(os.listdir(tmp_path)) == ["plan.json"]
    report(f"faults: atomic write failing at {fail} -> old file kept, no temp file", 1)


def test_unwritable_plan_leaves_prior_file(tmp_path):
    """A plan holding NaN is refused before the file is touched (no NaN token is written)."""
    target = tmp_path / "plan.json"
    target.write_text(PRIOR)
    x = np.zeros((3, 4))
    x[1, 1] = np.nan
    plan = Plan("p", "m", "feasible", 1.0, None, np.zeros(2, int), x, np.zeros((3, 2)))
    with pytest.raises(ValueError):
        plan.save(target)
    assert target.read_text() == PRIOR and sorted(os.listdir(tmp_path)) == ["plan.json"]
    # non-finite objective / bound / stats become null, never NaN tokens
    ok = Plan("p", "m", "no_solution", float("nan"), float("inf"),
              stats={"gap": float("nan"), "a": [np.float64("inf"), 1]})
    ok.save(target)
    d = strict_json(target.read_text())
    assert d["objective"] is None and d["lower_bound"] is None and d["stats"]["gap"] is None
    report("faults: NaN never reaches a plan file", 2)

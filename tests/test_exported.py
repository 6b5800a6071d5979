"""The batched solver through its exported module (jaxlns.qp.batched.exported): written once,
loaded without tracing by a later process, the same answers as the jitted solver and Clarabel;
a damaged file is replaced, no configured folder leaves no file."""

from __future__ import annotations

import numpy as np
import pytest

from jaxlns.plan import Plan, check_plan
from jaxlns.qp.batched import BatchSolver, exported
from jaxlns.qp.batched.solver import solve_jit
from jaxlns.qp.reference import solve_fixed

pytestmark = pytest.mark.numeric

#: known assignments of simple4-T30: its proven optimum and two infeasible jumps
ROWS = np.array([[0] * 9 + [1] * 11 + [2] * 9, [0] * 29, [0] * 14 + [2] * 15])


@pytest.fixture
def solver(instance):
    return BatchSolver(instance("simple4-T30"), batch=4)


def _answers(solver, rows):
    s = np.ascontiguousarray(np.vstack([rows, rows[:1]]).T)  # batch 4
    return exported.call(solver.data, solver.static, s), solve_jit(solver.data, solver.static, s)


@pytest.fixture(autouse=True)
def _export_on(monkeypatch):
    monkeypatch.setenv("JAXLNS_EXPORT", "1")


def test_exported_module_is_written_once_and_loaded_without_tracing(solver, tmp_path,
                                                                   monkeypatch):
    monkeypatch.setenv("JAXLNS_EXPORT_DIR", str(tmp_path))
    monkeypatch.setattr(exported, "_FNS", {})
    got, ref = _answers(solver, ROWS)
    files = list(tmp_path.glob("*.jaxexport"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(ref.valid))
    np.testing.assert_allclose(np.asarray(got.objective), np.asarray(ref.objective), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(got.x), np.asarray(ref.x), rtol=1e-9, atol=1e-9)
    # independent truth: Clarabel on the same QPs, the plan check on the feasible answer
    p = solver.problem
    for i, row in enumerate(ROWS):
        r = solve_fixed(p, row)
        if r.status == "optimal":
            assert bool(got.valid[i])
            assert abs(float(got.objective[i]) - r.objective) <= 1e-5 * (1 + r.objective)
            x, u = np.asarray(got.x)[..., i], np.asarray(got.u)[..., i]
            plan = Plan("p", "qp", "feasible", float(got.objective[i]), None, row, x, u)
            assert check_plan(p, plan).valid
        else:
            assert not bool(got.valid[i])
    assert abs(float(got.objective[0]) - 1.107381) <= 2e-6

    # a new process: nothing in memory; the file is read, never exported again
    monkeypatch.setattr(exported, "_FNS", {})

    def no_export(*a, **k):
        raise AssertionError("exported again although the file is there")

    monkeypatch.setattr("jax.export.export", no_export)
    again = exported.call(solver.data, solver.static,
                          np.ascontiguousarray(np.vstack([ROWS, ROWS[:1]]).T))
    np.testing.assert_array_equal(np.asarray(again.objective), np.asarray(got.objective))
    assert list(tmp_path.glob("*.jaxexport")) == files


def test_a_damaged_file_is_exported_again(solver, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXLNS_EXPORT_DIR", str(tmp_path))
    monkeypatch.setattr(exported, "_FNS", {})
    s = np.zeros((solver.problem.n_assign, 4), np.int32)
    path = tmp_path / exported.file_name(exported.signature(solver.data, solver.static, s))
    path.write_bytes(b"not a module")
    fn = exported.load(path, solver.data, solver.static, s)
    assert callable(fn) and path.stat().st_size > 1000  # replaced by a real module


def test_no_folder_no_file(solver, tmp_path, monkeypatch):
    monkeypatch.delenv("JAXLNS_EXPORT_DIR", raising=False)
    monkeypatch.setenv("JAXLNS_EXPORT", "0")
    assert exported.export_dir() is None
    monkeypatch.setenv("JAXLNS_EXPORT", "1")
    monkeypatch.setenv("JAXLNS_EXPORT_DIR", str(tmp_path / "x"))
    assert exported.export_dir() == tmp_path / "x"


def test_the_name_changes_with_what_the_module_depends_on(instance):
    a = BatchSolver(instance("simple4-T30"), batch=4)
    b = BatchSolver(instance("cross6-T30"), batch=4)

    def sig(sv, B):
        return exported.signature(sv.data, sv.static, np.zeros((sv.problem.n_assign, B), np.int32))

    names = {exported.file_name(sig(a, 4)), exported.file_name(sig(a, 8)),
             exported.file_name(sig(b, 4))}
    assert len(names) == 3
    assert exported.file_name(sig(a, 4)) == exported.file_name(sig(a, 4))


def test_an_unwritable_folder_still_solves(solver, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the folder should be: nothing can be written
    monkeypatch.setenv("JAXLNS_EXPORT_DIR", str(blocker / "sub"))
    monkeypatch.setattr(exported, "_FNS", {})
    got, ref = _answers(solver, ROWS)
    np.testing.assert_allclose(np.asarray(got.objective), np.asarray(ref.objective), rtol=1e-9)
    assert [f for f in exported._FNS.values() if f is not None]  # the module, kept in memory


def test_a_module_that_does_not_run_is_removed_and_the_jitted_solver_answers(
        solver, tmp_path, monkeypatch):
    """A file under a signature's name that loads but does not fit it (another batch size's
    module): the call falls back to the jitted solver, with its answers, and the file goes."""
    monkeypatch.setenv("JAXLNS_EXPORT_DIR", str(tmp_path))
    monkeypatch.setattr(exported, "_FNS", {})
    n = solver.problem.n_assign
    other = np.zeros((n, 2), np.int32)
    exported.load(tmp_path / "other.jaxexport", solver.data, solver.static, other)
    s = np.ascontiguousarray(np.vstack([ROWS, ROWS[:1]]).T)
    path = tmp_path / exported.file_name(exported.signature(solver.data, solver.static, s))
    (tmp_path / "other.jaxexport").rename(path)
    got = exported.call(solver.data, solver.static, s)
    ref = solve_jit(solver.data, solver.static, s)
    np.testing.assert_array_equal(np.asarray(got.objective), np.asarray(ref.objective))
    assert not path.exists() and list(exported._FNS.values()) == [None]

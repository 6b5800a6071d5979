"""Problem model: file format, validation (each error names file and field), dynamics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxlns.problem import (
    ProblemError,
    box,
    discrete_step,
    double_integrator,
    load_problem,
    make_problem,
    problem_from_dict,
    save_problem,
    trapezoid_residual,
)
from tests.conftest import DATA, KNOWN_OPTIMA


def _doc():
    return json.loads((DATA / "simple4-T30.json").read_text())


@pytest.mark.parametrize("name", sorted(KNOWN_OPTIMA))
def test_instances_load_and_round_trip(name, tmp_path):
    p = load_problem(DATA / f"{name}.json")
    assert p.T == 30 and p.nx == 4 and p.nu == 2
    assert p.n_assign == (29 if p.safety == "segment" else 30)
    save_problem(p, tmp_path / "p.json")
    q = load_problem(tmp_path / "p.json")
    assert q.to_json() == p.to_json()
    assert json.loads(p.to_json()) == json.loads(q.to_json())


def test_arrays_are_read_only(instance):
    p = instance("simple4-T30")
    with pytest.raises(ValueError):
        p.x0[0] = 3.0
    with pytest.raises(ValueError):
        p.regions[0].A[0, 0] = 3.0


def test_unknown_fields_are_kept():
    d = _doc()
    d["my_note"] = {"a": 1}
    p = problem_from_dict(d)
    assert json.loads(p.to_json())["my_note"] == {"a": 1}


BAD = [
    (lambda d: d.update(format="jaxlns.problem/2"), "format"),
    (lambda d: d.pop("dynamics"), "dynamics"),
    (lambda d: d["dynamics"].update(A=[[0, 1], [0, 0], [1, 1]]), "dynamics.A"),
    (lambda d: d["dynamics"].update(B=[[1, 0]]), "dynamics.B"),
    (lambda d: d.update(R=[[1, 2], [2, 1]]), "R"),
    (lambda d: d.update(R=[[1, 0], [1, 1]]), "R"),
    (lambda d: d.update(R=[[1]]), "R"),
    (lambda d: d.update(T=1), "T"),
    (lambda d: d.update(T=3.5), "T"),
    (lambda d: d.update(T="30"), "T"),
    (lambda d: d.update(dt=0), "dt"),
    (lambda d: d.update(dt=-0.1), "dt"),
    (lambda d: d.update(x0=[1, 1, 0]), "x0"),
    (lambda d: d.update(xf=[1, 1, 0, "a"]), "xf[3]"),
    (lambda d: d.update(x0=[-50, -50, 0, 0]), "x0"),
    (lambda d: d.update(xf=[50, 50, 0, 0]), "xf"),
    (lambda d: d.update(u_max=-1), "u_max"),
    (lambda d: d.update(v_max=0), "v_max"),
    (lambda d: d.update(safety="corner"), "safety"),
    (lambda d: d.update(regions=[]), "regions"),
    (lambda d: d["regions"][1].update(b=[1, 2, 3]), "regions[1].b"),
    (lambda d: d["regions"][1].update(A=[[1, 0, 0]]), "regions[1].A"),  # mixed dimensions
    (lambda d: d["regions"][1].update(A=[[1, 0], [1, 0, 0]]), "regions[1].A[1]"),
    # empty: x <= 0 and -x <= -1
    (lambda d: d["regions"].append({"A": [[1, 0], [-1, 0], [0, 1], [0, -1]], "b": [0, -1, 1, 0]}),
     "regions[4]"),
    # unbounded half-plane strip
    (lambda d: d["regions"].append({"A": [[1, 0], [-1, 0]], "b": [1, 0]}), "regions[4]"),
    # degenerate: a segment, no interior
    (lambda d: d["regions"].append({"A": [[1, 0], [-1, 0], [0, 1], [0, -1]], "b": [1, -1, 1, 0]}),
     "regions[4]"),
]


@pytest.mark.parametrize("mutate,field", BAD)
def test_bad_problem_names_field(mutate, field):
    d = _doc()
    mutate(d)
    with pytest.raises(ProblemError) as e:
        problem_from_dict(d, source="p.json")
    assert e.value.field == field, str(e.value)
    assert str(e.value).startswith(f"p.json: {field}:")


def test_bad_files(tmp_path):
    for content, what in [(b"", "not valid JSON"), (b"{", "not valid JSON"),
                          (b"\xff\xfe", "UTF-8"), (b"[1, 2]", "JSON object"),
                          (b'{"format": "jaxlns.problem/1", "T": NaN}', "not valid JSON")]:
        f = tmp_path / "bad.json"
        f.write_bytes(content)
        with pytest.raises(ProblemError, match=what):
            load_problem(f)
    with pytest.raises(ProblemError, match="no such problem file"):
        load_problem(tmp_path / "missing.json")


def test_trapezoid_step_matches_residual(instance):
    """x_{t+1} = M x_t + N (u_t + u_{t+1}) has zero trapezoid residual."""
    p = instance("simple4-T30")
    M, N = discrete_step(p)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(p.T, p.nu))
    x = np.zeros((p.T, p.nx))
    x[0] = p.x0
    for t in range(p.T - 1):
        x[t + 1] = M @ x[t] + N @ (u[t] + u[t + 1])
    assert np.abs(trapezoid_residual(p, x, u)).max() < 1e-12


def test_general_dynamics_accepted():
    """Any (A, B) with nx >= 2, e.g. a single integrator (nx = nu = 2)."""
    A, b = box(0, 0, 10, 10)
    p = make_problem([(A, b)], [1, 1], [9, 9], T=10, dt=0.5, A=np.zeros((2, 2)), B=np.eye(2))
    assert p.nx == 2 and p.nu == 2 and p.n_assign == 9
    Ad, Bd = double_integrator(0.3)
    assert Ad[2, 2] == -0.3 and Bd.shape == (4, 2)

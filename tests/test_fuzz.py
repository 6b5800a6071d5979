"""Fuzz of the problem-file reader and the command line (issue 5, "bad input, fuzzed").

Every case ends in :class:`jaxlns.ProblemError` (API) or exit 2 with exactly one stderr line
naming the file and the field (CLI) - never another exception, a traceback, a hang or a crash -
unless the input is in fact a valid problem, which then loads, round-trips and solves. Each test
prints how many cases it tried (``pytest -s``); the last one prints the total.
"""

from __future__ import annotations

import copy
import json
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxlns.problem import Problem, ProblemError, load_problem, problem_from_dict
from tests._reliability import (
    COUNTS,
    SIMPLE4,
    base_doc,
    cli,
    cli_subprocess,
    plan_json_is_clean,
    report,
    small_doc,
)

FUZZ = settings(max_examples=250, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

#: a mutated top-level field may be reported under these fields (shapes and checks that
#: depend on it: nx/nu from dynamics fix R, x0, xf; regions decide whether x0/xf are inside)
RELATED = {
    "dynamics": {"dynamics", "R", "dt", "x0", "xf"},
    "regions": {"regions", "x0", "xf"},
    "v_max": {"v_max", "x0", "xf"},
}

# -- value strategies ---------------------------------------------------------------------------
SPECIAL_NUMBERS = st.sampled_from([
    float("nan"), float("inf"), float("-inf"), 1e400, 10**400, -(10**400), 1e9, -1e9, 1e300,
    2**63, -(2**63) - 1, 0, -0.0, 1e-320, True, False,
])
SCALARS = (st.none() | st.booleans() | st.integers(-(10**6), 10**6) | SPECIAL_NUMBERS
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6))
JSON_VALUES = st.recursive(
    SCALARS,
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=4), c, max_size=4),
    max_leaves=12,
)


def _paths(v, prefix=()):
    """Every node of a JSON document, as a path of keys / indices."""
    out = [prefix]
    if isinstance(v, dict):
        for k, e in v.items():
            out += _paths(e, prefix + (k,))
    elif isinstance(v, list):
        for i, e in enumerate(v):
            out += _paths(e, prefix + (i,))
    return out


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _root(field: str) -> str:
    return re.split(r"[.\[]", field, maxsplit=1)[0]


def _holds_for_problem(p: Problem) -> None:
    """A document that validated: canonical JSON round-trips byte for byte."""
    text = p.to_json()
    again = problem_from_dict(json.loads(text), source="again")
    assert again.to_json() == text
    assert p.label()


def _api_outcome(doc, source="case.json"):
    """``problem_from_dict`` must return a Problem or raise ProblemError, nothing else."""
    try:
        p = problem_from_dict(doc, source=source)
    except ProblemError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith(source), msg
        if e.field:
            assert e.field in msg
        return e
    _holds_for_problem(p)
    return p


def _assert_rejected(doc, *fields: str) -> ProblemError:
    out = _api_outcome(doc)
    assert isinstance(out, ProblemError), f"accepted a bad document, expected error on {fields}"
    if fields:
        assert _root(out.field) in fields, (out.field, fields, str(out))
    return out


def _assert_file_rejected(doc) -> None:
    """``doc`` written as a file (NaN/Infinity as JSON tokens) is refused by the reader."""
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "doc.json"
        f.write_text(json.dumps(doc, allow_nan=True))
        with pytest.raises(ProblemError):
            load_problem(f)


# -- the reader (API) ---------------------------------------------------------------------------
def test_arbitrary_bytes_are_problem_errors():
    n = 0
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "case.json"

        @FUZZ
        @given(st.binary(max_size=300) | st.text(max_size=200).map(str.encode))
        def case(data):
            nonlocal n
            n += 1
            f.write_bytes(data)
            with pytest.raises(ProblemError) as ei:
                load_problem(f)
            assert str(ei.value).startswith(str(f)) and "\n" not in str(ei.value)

        case()
    report("reader: arbitrary bytes / text", n)


def test_arbitrary_json_values_are_problem_errors():
    n = 0

    @FUZZ
    @given(JSON_VALUES)
    def case(v):
        nonlocal n
        n += 1
        _assert_rejected(v)
        # the same document as a file, NaN/Infinity written as JSON tokens the reader refuses
        _assert_file_rejected(v)

    case()
    report("reader: arbitrary JSON values (wrong types, shapes)", n)


def test_object_with_wrong_types_per_field():
    """Each known field of the small valid document replaced by an arbitrary value."""
    n = 0
    doc0 = small_doc()
    fields = sorted(doc0)

    @FUZZ
    @given(st.sampled_from(fields), JSON_VALUES)
    def case(field, v):
        nonlocal n
        n += 1
        doc = copy.deepcopy(doc0)
        doc[field] = v
        out = _api_outcome(doc)
        if isinstance(out, ProblemError):
            assert _root(out.field) in RELATED.get(field, {field}), (field, v, str(out))

    case()
    report("reader: one field of a valid document replaced by any JSON value", n)


MUTATIONS = st.sampled_from(["replace", "special", "delete", "drop", "dup", "wrap", "neg"])


def test_mutate_valid_document_field_by_field():
    """tests/data/simple4-T30.json mutated at any node (leaf, row, matrix, field)."""
    doc0 = base_doc()
    paths = [p for p in _paths(doc0) if p]
    n = rejected = 0

    @settings(FUZZ, max_examples=400)
    @given(st.sampled_from(paths), MUTATIONS, JSON_VALUES, SPECIAL_NUMBERS)
    def case(path, how, value, special):
        nonlocal n, rejected
        n += 1
        doc = copy.deepcopy(doc0)
        parent, key = _get(doc, path[:-1]), path[-1]
        node = parent[key]
        if how == "replace":
            parent[key] = value
        elif how == "special":
            parent[key] = special
        elif how == "delete":
            del parent[key]
        elif how == "drop" and isinstance(node, list) and node:
            node.pop()
        elif how == "dup" and isinstance(node, list) and node:
            node.append(copy.deepcopy(node[-1]))
        elif how == "wrap":
            parent[key] = [node]
        elif how == "neg" and isinstance(node, (int, float)) and not isinstance(node, bool):
            parent[key] = -node
        else:
            parent[key] = value
        out = _api_outcome(doc)
        if isinstance(out, ProblemError):
            rejected += 1
            top = str(path[0])
            assert _root(out.field) in RELATED.get(top, {top}), (path, how, str(out))

    case()
    report("reader: simple4-T30.json mutated node by node", n,
           f"{rejected} rejected with the field named, the rest valid and round-tripped")


def test_non_finite_and_huge_numbers_anywhere():
    """NaN, +-inf, 1e400 (parsed as inf), 10**400 and > 1e8 at any numeric leaf: the dict
    is rejected, and the file written with NaN/Infinity tokens is rejected by the reader."""
    doc0 = base_doc()
    leaves = [p for p in _paths(doc0) if isinstance(_get(doc0, p), (int, float))
              and not isinstance(_get(doc0, p), bool) and p[0] not in ("seed",)]
    n = 0
    bad = st.sampled_from([float("nan"), float("inf"), float("-inf"), 10**400, -(10**400),
                           2e8, -3e9, 1e300])

    @FUZZ
    @given(st.sampled_from(leaves), bad)
    def case(path, v):
        nonlocal n
        n += 1
        doc = copy.deepcopy(doc0)
        _get(doc, path[:-1])[path[-1]] = v
        _assert_rejected(doc, *RELATED.get(path[0], {path[0]}))
        _assert_file_rejected(doc)

    case()
    report("reader: NaN / inf / huge numbers at every numeric leaf", n)


def test_json_number_tokens():
    """Python's json accepts NaN, Infinity, -Infinity and 1e400 (-> inf): the reader refuses
    each wherever it stands."""
    n = 0
    text0 = SIMPLE4.read_text()
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "t.json"
        for tok in ("NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1" + "0" * 400):
            for old in ('"T": 30', '"dt": 0.6896551724137931', '"u_max": 20.0'):
                key = old.split(":")[0]
                f.write_text(text0.replace(old, f"{key}: {tok}"))
                with pytest.raises(ProblemError) as ei:
                    load_problem(f)
                assert str(ei.value).startswith(str(f))
                n += 1
    report("reader: NaN/Infinity/1e400 tokens in the file", n)


# -- semantic bad input -------------------------------------------------------------------------
BOX_A = [[1, 0], [0, 1], [-1, 0], [0, -1]]


def _with_region(region: dict, at: int = 1) -> dict:
    doc = small_doc()
    doc["regions"].insert(at, region)
    return doc


finite = st.floats(-50, 50, allow_nan=False)


@st.composite
def empty_regions(draw):
    """x <= a and x >= a + gap (gap > 0) plus a y-slab: empty."""
    a, gap = draw(finite), draw(st.floats(1e-3, 10))
    y0, h = draw(finite), draw(st.floats(0.1, 10))
    return {"A": BOX_A, "b": [a, y0 + h, -(a + gap), -y0]}


@st.composite
def degenerate_regions(draw):
    """A zero-width box (a segment or a point): no interior."""
    a, y0, h = draw(finite), draw(finite), draw(st.floats(0, 10))
    return {"A": BOX_A, "b": [a, y0 + h, -a, -y0]}


@st.composite
def unbounded_regions(draw):
    """Half-planes, slabs, wedges: at most two facet directions, or all facing one side."""
    kind = draw(st.sampled_from(["half", "slab", "wedge", "allzero"]))
    th = draw(st.floats(0, 2 * np.pi))
    a = [float(np.cos(th)), float(np.sin(th))]
    if kind == "half":
        return {"A": [a], "b": [draw(finite)]}
    if kind == "slab":
        c = draw(finite)
        return {"A": [a, [-a[0], -a[1]]], "b": [c + 1, -c]}
    if kind == "wedge":
        th2 = th + draw(st.floats(0.1, 3.0))
        return {"A": [a, [float(np.cos(th2)), float(np.sin(th2))]], "b": [1.0, 1.0]}
    return {"A": [[0, 0], [0, 0], [0, 0]], "b": [1, 2, 3]}


def test_empty_degenerate_unbounded_regions():
    n = 0

    @FUZZ
    @given(st.sampled_from(["empty", "degenerate", "unbounded"]).flatmap(
        lambda k: st.tuples(st.just(k), {"empty": empty_regions(),
                                         "degenerate": degenerate_regions(),
                                         "unbounded": unbounded_regions()}[k])),
           st.integers(0, 2))
    def case(kr, at):
        nonlocal n
        n += 1
        kind, region = kr
        e = _assert_rejected(_with_region(region, at), "regions")
        assert e.field == f"regions[{at}]"
        assert ("unbounded" if kind == "unbounded" else "empty") in e.what

    case()
    report("reader: empty / degenerate / unbounded regions", n)


def test_duplicate_regions_are_legal_and_solve():
    """A region listed twice is a valid polytope: it loads, and the QP and the plan check do
    not trip over the duplicate."""
    import jaxlns

    n = 0
    for copies in (1, 2, 3):
        doc = small_doc()
        doc["regions"] += [copy.deepcopy(doc["regions"][0]) for _ in range(copies)]
        doc["regions"].append(copy.deepcopy(doc["regions"][1]))
        p = problem_from_dict(doc, "dup.json")
        _holds_for_problem(p)
        plan = jaxlns.solve(p, method="qp")
        assert plan.status == "feasible" and jaxlns.check_plan(p, plan).valid
        # the same trajectory with every segment moved to an identical copy stays valid
        twin = {0: 2, 1: p.n_regions - 1}  # regions: r0, r1, copies of r0, a copy of r1
        moved = plan.replace(regions=np.array([twin[int(r)] for r in plan.regions]))
        assert jaxlns.check_plan(p, moved).valid
        n += 1
    report("reader: duplicate regions (legal, solved with qp)", n)


def test_start_or_goal_outside_every_region():
    n = 0

    @FUZZ
    @given(st.sampled_from(["x0", "xf"]), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
    def case(which, px, py):
        nonlocal n
        doc = small_doc()
        inside = (0 <= px <= 6 and 0 <= py <= 4) or (4 <= px <= 10 and 0 <= py <= 10)
        near = (-1e-6 <= px <= 10 + 1e-6) and (-1e-6 <= py <= 10 + 1e-6)
        if near and not inside:
            # a hair outside: within INSIDE_TOL counts as inside; keep the strict cases only
            px = px - 20
        doc[which][:2] = [px, py]
        out = _api_outcome(doc)
        n += 1
        if inside:
            assert isinstance(out, Problem)
        else:
            assert isinstance(out, ProblemError) and out.field == which, str(out)
            assert "outside every region" in out.what

    case()
    report("reader: start or goal outside every region", n)


def test_bad_horizon_step_weights_format_shapes():
    n = 0
    cases = st.one_of(
        st.tuples(st.just("T"), st.integers(-(10**9), 1) | st.sampled_from([1.0, 0.0, -2.0])),
        st.tuples(st.just("T"), st.floats(2.01, 1e4).filter(lambda v: not float(v).is_integer())),
        st.tuples(st.just("T"), st.integers(100_001, 10**30)),
        st.tuples(st.just("dt"), st.floats(-1e6, 0.0) | st.just(-0.0) | st.just(0)),
        st.tuples(st.just("R"), st.floats(-10, 10).flatmap(
            lambda lam: st.tuples(st.floats(-10, 0.0), st.floats(-3.14, 3.14)).map(
                lambda t: _rotated(t[0], abs(lam), t[1])))),
        st.tuples(st.just("R"), st.tuples(st.floats(0.1, 5), st.floats(0.1, 5),
                                          st.floats(0.01, 5)).map(
            lambda t: [[t[0], t[2]], [t[2] + 0.5, t[1]]])),  # not symmetric
        st.tuples(st.just("format"), st.text(max_size=20).filter(
            lambda s: s != "jaxlns.problem/1") | st.sampled_from(
            ["jaxlns.problem/2", "jaxlns.result/1", "JAXLNS.PROBLEM/1", " jaxlns.problem/1"])),
        st.tuples(st.just("safety"), st.text(max_size=10).filter(
            lambda s: s not in ("segment", "waypoint"))),
        st.tuples(st.just("u_max"), st.floats(-1e6, 0.0)),
        st.tuples(st.just("v_max"), st.floats(-1e6, 0.0)),
        st.tuples(st.just("shape"), st.sampled_from([
            ("x0", [1, 1, 0]), ("xf", [9, 9, 0, 0, 0]), ("x0", [1]),
            ("R", [[1.0]]), ("R", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), ("R", [[1, 0], [0]]),
            ("dynamics", {"A": [[0, 1], [0, 0], [1, 1]], "B": [[0], [1], [1]]}),
            ("dynamics", {"A": [[0]], "B": [[1]]}),
            ("dynamics", {"A": [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]],
                          "B": [[0, 0], [0, 0], [1, 0], [0, 1]]}),
            ("dynamics", {"A": [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]],
                          "B": [[0, 0], [0, 0], [1, 0]]}),
            ("dynamics", {"A": [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]],
                          "B": [[0, 0], [0, 0], [1, 0], [0]]}),
            ("dynamics", {"A": [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]],
                          "B": [[], [], [], []]}),
            ("dynamics", {"A": [[4, 0, 0, 0], [0, 4, 0, 0], [0, 0, 4, 0], [0, 0, 0, 4]],
                          "B": [[0, 0], [0, 0], [1, 0], [0, 1]]}),  # I - dt/2 A singular
            ("regions", [{"A": [[1, 0, 0]], "b": [1]}]),
            ("regions", [{"A": BOX_A, "b": [1, 1, 1]}]),
            ("regions", [{"A": BOX_A}]),
            ("regions", []),
            ("regions", {"A": BOX_A, "b": [1, 1, 1, 1]}),
        ])),
    )

    @FUZZ
    @given(cases)
    def case(c):
        nonlocal n
        n += 1
        field, v = c
        doc = small_doc()
        if field == "shape":
            field, v = v
            fields = RELATED.get(field, {field})
        else:
            fields = {field}
        doc[field] = copy.deepcopy(v)
        _assert_rejected(doc, *fields)

    case()
    report("reader: T < 2 or > 100000, dt <= 0, R not SPD, format, safety, bounds, shapes", n)


def _rotated(lam_min: float, lam_other: float, th: float):
    c, s = np.cos(th), np.sin(th)
    Q = np.array([[c, -s], [s, c]])
    R = Q @ np.diag([lam_min, lam_other]) @ Q.T
    R = (R + R.T) / 2
    return R.tolist()


# -- the CLI, in process --------------------------------------------------------------------------
def _cli_case(tmp: Path, text: str | bytes) -> tuple[int, str, str]:
    """Write the case, run ``jaxlns solve CASE --method qp``, compare with the API."""
    f, out = tmp / "case.json", tmp / "out.json"
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text)
    out.unlink(missing_ok=True)
    try:
        api = load_problem(f)
    except ProblemError as e:
        api = e
    code, so, err = cli("solve", f, "--method", "qp", "--quiet", "--out", out)
    if isinstance(api, ProblemError):
        assert code == 2, (code, so, err)
        assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
        assert "Traceback" not in err and str(f) in err
        assert err == f"jaxlns: error: {api}\n"
        if api.field:
            assert api.field in err
        assert not out.exists()
    else:
        assert code in (0, 1), (code, err)
        plan_json_is_clean(out.read_text())
    return code, so, err


def test_cli_fuzz_in_process():
    n = 0
    codes: dict[int, int] = {}
    doc0 = base_doc()
    paths = [p for p in _paths(doc0) if p]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)

        @FUZZ
        @given(st.one_of(
            st.binary(max_size=200),
            JSON_VALUES.map(lambda v: json.dumps(v, allow_nan=True)),
            st.tuples(st.sampled_from(paths), JSON_VALUES | SPECIAL_NUMBERS).map(
                lambda t: _set(copy.deepcopy(doc0), *t)),
        ))
        def case(text):
            nonlocal n
            n += 1
            code, _, _ = _cli_case(tmp, text)
            codes[code] = codes.get(code, 0) + 1

        case()
    report("cli (in process): bytes, JSON values, mutated simple4 -> solve --method qp", n,
           f"exit codes {dict(sorted(codes.items()))}; every exit 2 one line naming the file")


def _set(doc, path, value) -> str:
    _get(doc, path[:-1])[path[-1]] = value
    return json.dumps(doc, allow_nan=True)


SPECIAL_ARGS = ["0", "-1", "1e400", "nan", "inf", "-inf", "1e-300", "0x10", "", " ", "1,2",
                "9" * 40, ",".join(["0"] * 29), ",".join(["0"] * 28 + ["9" * 30]),
                ",".join(["-1"] * 29), ",".join(["0.5"] * 29), "a\nb"]
ARG_TEXT = st.text(max_size=12) | st.sampled_from(SPECIAL_ARGS)


def test_cli_argument_fuzz():
    """Garbage option values on a valid problem: exit 2 with one line, or a quick qp solve."""
    n = 0
    codes: dict[int, int] = {}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "o.json"
        for opt in ("--time-limit", "--seed", "--regions"):  # every special value, every option
            for v in SPECIAL_ARGS:
                code, so, err = cli("solve", SIMPLE4, "--method", "qp", opt, v, "--out", out)
                n += 1
                codes[code] = codes.get(code, 0) + 1
                assert code in (0, 1, 2), (opt, v, code, err)
                if code == 2:
                    assert err.count("\n") == 1 and "Traceback" not in err, (opt, v, err)

        @FUZZ
        @given(st.lists(st.tuples(st.sampled_from(
            ["--time-limit", "--seed", "--regions", "--method", "--policy", "--bogus"]),
            ARG_TEXT), max_size=3), st.sampled_from(["solve", "check", "generate"]))
        def case(opts, command):
            nonlocal n
            n += 1
            argv = [command]
            if command in ("solve", "check"):
                argv.append(str(SIMPLE4))
            if command == "check":
                argv.append(str(out))
            for k, v in opts:
                if k == "--method" and v not in ("qp",):
                    v = v + "-nope" if v in ("miqp", "random-lns", "gar-lns", "batched-lns",
                                             "policy") else v
                argv += [k, v]
            if command == "solve":
                argv += ["--method", "qp"] if not any(k == "--method" for k, _ in opts) else []
            if command == "generate":
                argv += ["--family", "simple", "--seed", "0"]
            argv += ["--out", str(out)]
            code, so, err = cli(*argv)
            codes[code] = codes.get(code, 0) + 1
            assert code in (0, 1, 2), (argv, code, err)
            if code == 2:
                assert err.count("\n") == 1 and "Traceback" not in err, (argv, err)

        case()
    report("cli (in process): fuzzed option values for solve/check/generate", n,
           f"exit codes {dict(sorted(codes.items()))}")


# -- the CLI, as a process: no traceback ever ---------------------------------------------------
def test_cli_subprocess_bad_input(tmp_path):
    doc = base_doc()
    cases = {
        "bytes": b"\x00\xff\xfe garbage",
        "nan token": SIMPLE4.read_text().replace('"T": 30', '"T": NaN'),
        "huge number": SIMPLE4.read_text().replace('"u_max": 20.0', '"u_max": 1e400'),
        "unbounded": json.dumps(_with_region({"A": [[1, 0]], "b": [3]})),
        "goal outside": json.dumps({**doc, "xf": [50, 50, 0, 0]}),
        "R not SPD": json.dumps({**doc, "R": [[1, 2], [2, 1]]}),
    }
    n = 0
    for name, text in cases.items():
        f = tmp_path / "in.json"
        (f.write_bytes if isinstance(text, bytes) else f.write_text)(text)
        out = tmp_path / "out.json"
        r = cli_subprocess("solve", f, "--method", "qp", "--out", out, timeout=60)
        assert r.returncode == 2, (name, r.stderr)
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, (name, r.stderr)
        assert str(f) in r.stderr and not out.exists(), name
        n += 1
    r = cli_subprocess("solve", SIMPLE4, "--method", "qp", "--regions",
                       ",".join(["0"] * 28 + ["9" * 30]), "--out", tmp_path / "o.json")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    n += 1
    report("cli (python -m jaxlns): bad input, no traceback", n)


# -- an unreachable goal is a solve result, not bad input ---------------------------------------
def _unreachable_doc() -> dict:
    """One box; the goal is 8 m away, but T=4 waypoints at dt=0.1 with |u| <= 1 cover cm."""
    doc = small_doc(T=4)
    doc["regions"] = [{"A": BOX_A, "b": [10, 10, 0, 0]}]
    doc["dt"], doc["u_max"] = 0.1, 1.0
    doc["name"] = "unreachable"
    return doc


@pytest.mark.parametrize("method", ["qp", "miqp"])
def test_unreachable_goal_is_a_result(method, tmp_path):
    f, out = tmp_path / "u.json", tmp_path / "r.json"
    f.write_text(json.dumps(_unreachable_doc()))
    load_problem(f)  # valid input
    argv = ["solve", f, "--method", method, "--quiet", "--out", out]
    if method == "miqp":
        argv += ["--time-limit", "5"]
    code, so, err = cli(*argv)
    assert code == 1, (code, so, err)
    d = plan_json_is_clean(out.read_text())
    assert d["status"] in ("infeasible", "no_solution"), d
    report(f"cli: unreachable goal, --method {method} -> exit 1, {d['status']}", 1)


def test_zz_fuzz_totals():
    total = sum(v for k, v in COUNTS.items() if k.startswith(("reader", "cli")))
    print(f"\nreliability-results: fuzz total: {total} cases tried, all held")
    assert total > 0

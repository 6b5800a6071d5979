"""The jaxlns command (SPEC §4): the main flow and every kind of bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from jaxlns.cli import main
from tests.conftest import DATA

SIMPLE4 = str(DATA / "simple4-T30.json")
OPT = ",".join(map(str, [0] * 9 + [1] * 11 + [2] * 9))


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_generate_solve_check_plot(tmp_path, capsys):
    p, r, f = tmp_path / "P.json", tmp_path / "R.json", tmp_path / "F.png"
    code, out, _ = run(capsys, "generate", "--family", "average", "--seed", "0", "--T", "40",
                       "--out", str(p))
    assert code == 0 and p.exists()
    # the MIQP warm-started (--regions) from the QP of the shortest graph path: a plan from
    # its first incumbent on, however long SCIP would take to find one alone on a loaded
    # machine (its model's build counts against the limit)
    q = tmp_path / "Q.json"
    code, out, _ = run(capsys, "solve", str(p), "--method", "qp", "--quiet", "--out", str(q))
    assert code == 0, out
    warm = ",".join(map(str, json.loads(q.read_text())["regions"]))
    code, out, _ = run(capsys, "solve", str(p), "--method", "miqp", "--regions", warm,
                       "--time-limit", "20", "--quiet", "--out", str(r))
    assert code == 0, out
    plan = json.loads(r.read_text())
    assert plan["status"] in ("optimal", "feasible")
    assert plan["objective"] <= json.loads(q.read_text())["objective"] * (1 + 1e-6)  # kept
    assert plan["lower_bound"] is not None and plan["lower_bound"] <= plan["objective"]
    assert plan["problem"] == "average-s0" and plan["method"] == "miqp"
    assert plan["runtime_s"] <= 20 * 1.1 + 5
    code, out, _ = run(capsys, "check", str(p), str(r))
    assert code == 0 and out.startswith("valid")
    code, _, _ = run(capsys, "plot", str(p), str(r), "--out", str(f))
    assert code == 0 and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_qp_with_regions_and_infeasible_assignment(tmp_path, capsys):
    r = tmp_path / "R.json"
    code, out, _ = run(capsys, "solve", SIMPLE4, "--method", "qp", "--regions", OPT,
                       "--out", str(r))
    assert code == 0
    assert abs(json.loads(r.read_text())["objective"] - 1.107381) < 1e-5
    bad = ",".join(["0"] * 10 + ["2"] * 19)  # jumps between regions that do not overlap
    code, out, _ = run(capsys, "solve", SIMPLE4, "--method", "qp", "--regions", bad,
                       "--out", str(r))
    assert code == 1
    d = json.loads(r.read_text())
    assert d["status"] == "infeasible" and d["objective"] is None and d["x"] is None


def test_check_rejects_broken_plan(tmp_path, capsys):
    r = tmp_path / "R.json"
    code, _, _ = run(capsys, "solve", SIMPLE4, "--method", "qp", "--regions", OPT, "--out", str(r))
    assert code == 0
    d = json.loads(r.read_text())
    d["u"][4][0] += 0.5  # dynamics and objective now wrong
    r.write_text(json.dumps(d))
    code, out, _ = run(capsys, "check", SIMPLE4, str(r))
    assert code == 1 and out.startswith("invalid") and "dynamics" in out


def _write(tmp_path, name, doc):
    f = tmp_path / name
    f.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return str(f)


def _mutated(**kw):
    d = json.loads((DATA / "simple4-T30.json").read_text())
    for k, v in kw.items():
        if k == "add_region":
            d["regions"].append(v)
        else:
            d[k] = v
    return d


BAD_SOLVE = {
    "missing file": lambda t: ["solve", str(t / "nope.json")],
    "malformed json": lambda t: ["solve", _write(t, "m.json", '{"format": ')],
    "not an object": lambda t: ["solve", _write(t, "m.json", "[1, 2]")],
    "wrong shape": lambda t: ["solve", _write(t, "m.json", _mutated(x0=[1, 1, 0]))],
    "empty region": lambda t: ["solve", _write(t, "m.json", _mutated(add_region={
        "A": [[1, 0], [-1, 0], [0, 1], [0, -1]], "b": [0, -1, 1, 0]}))],
    "unbounded region": lambda t: ["solve", _write(t, "m.json", _mutated(add_region={
        "A": [[1, 0], [-1, 0]], "b": [1, 0]}))],
    "start outside": lambda t: ["solve", _write(t, "m.json", _mutated(x0=[-5, -5, 0, 0]))],
    "unknown format": lambda t: ["solve", _write(t, "m.json", _mutated(format="other/1"))],
    "unknown method": lambda t: ["solve", SIMPLE4, "--method", "simulated-annealing"],
    "regions length": lambda t: ["solve", SIMPLE4, "--method", "qp", "--regions", "0,1,2"],
    "regions index": lambda t: ["solve", SIMPLE4, "--method", "qp", "--regions",
                                ",".join(["9"] * 29)],
    "regions text": lambda t: ["solve", SIMPLE4, "--regions", "a,b"],
    "time limit": lambda t: ["solve", SIMPLE4, "--time-limit", "-3"],
    "out dir": lambda t: ["solve", SIMPLE4, "--method", "qp", "--out-dir-missing"],
    "no out": lambda t: ["solve", SIMPLE4, "--method", "qp"],
}


@pytest.mark.parametrize("case", sorted(BAD_SOLVE))
def test_bad_input_exit_2(case, tmp_path, capsys):
    argv = BAD_SOLVE[case](tmp_path)
    out = tmp_path / "out.json"
    if case == "out dir":
        argv = argv[:-1] + ["--out", str(tmp_path / "no" / "such" / "dir.json")]
    elif case != "no out":
        argv += ["--out", str(out)]
    code, so, err = run(capsys, *argv)
    assert code == 2, (case, so, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["generate", "--family", "medium", "--seed", "0"],
    ["generate", "--family", "simple", "--seed", "-1"],
    ["generate", "--family", "simple", "--seed", "0", "--T", "1"],
    ["check", SIMPLE4, "/no/such/plan.json"],
    ["plot", SIMPLE4, "--out", "figure.jpg"],
    ["frobnicate"],
    [],
])
def test_other_bad_input(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv and argv[0] == "generate":
        argv = argv + ["--out", str(tmp_path / "g.json")]
    code, _, err = run(capsys, *argv)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "g.json").exists() and not (tmp_path / "figure.jpg").exists()


def test_console_script_and_help():
    """The installed entry point runs, and every command explains itself."""
    for cmd in ([], ["generate"], ["solve"], ["check"], ["plot"], ["demo"]):
        r = subprocess.run([sys.executable, "-m", "jaxlns", *cmd, "--help"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage: jaxlns" in r.stdout
    r = subprocess.run([sys.executable, "-m", "jaxlns", "solve", "/no/file.json", "--out",
                        "x.json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such" in r.stderr


def test_train_family_and_train_map_are_train_apart():
    """`train-family FAMILY` and `train-map MAP.json` parse to what `train --family` and
    `train --map` do, each with its own options only."""
    from jaxlns.cli import build_parser
    from jaxlns.cli.common import BadInput

    parser = build_parser()

    def parsed(argv):
        ns = vars(parser.parse_args(argv))
        ns.pop("func")
        return {k: v for k, v in ns.items() if k != "command"}

    assert parsed(["train-map", "m.json", "--T", "30", "--queries", "9", "--out", "a.ckpt"]) \
        == parsed(["train", "--map", "m.json", "--T", "30", "--queries", "9", "--out", "a.ckpt"])
    assert parsed(["train-family", "hard", "--windows", "3", "--steps", "2", "--out", "a"]) \
        == parsed(["train", "--family", "hard", "--windows", "3", "--steps", "2", "--out", "a"])
    with pytest.raises(BadInput, match="--windows"):  # a family option is no map option
        parser.parse_args(["train-map", "m.json", "--windows", "3", "--out", "a"])
    with pytest.raises(BadInput, match="--queries"):
        parser.parse_args(["train-family", "hard", "--queries", "3", "--out", "a"])

"""``jaxlns batch`` and :mod:`jaxlns.batch`: a process pool of 2 workers and a local Ray
instance (2 CPUs) give the plans ``jaxlns solve`` gives; a worker killed mid-solve has its task
run again; a bad problem in the middle is recorded and the batch goes on; a second run skips
what is finished and redoes the rest; Ctrl-C keeps what is finished and exits 130; bad input
for the whole batch is one line and exit 2. Tiny problems and the ``qp`` method (Clarabel, no
JAX), and the test-only methods of tests/_batch_methods.py (a worker that kills itself, a
solve that sleeps), keep the file fast."""

from __future__ import annotations

import fcntl
import json
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import tests._batch_methods  # noqa: F401  (registers the test-only methods)
from jaxlns import batch
from jaxlns.cli import main
from jaxlns.envs import generate
from jaxlns.problem import load_problem, save_problem
from tests.conftest import DATA

ROOT = Path(__file__).resolve().parents[1]
FILES = [DATA / "simple4-T30.json", DATA / "cross6-T30.json", DATA / "cross6-T30-waypoint.json"]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def summary(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / batch.SUMMARY).read_text().splitlines()]


def untimed(path: Path) -> str:
    """A plan file without its timings (runtime_s and the stats' seconds, ``*_s``)."""
    d = json.loads(path.read_text())
    d.pop("runtime_s")
    d["stats"] = {k: v for k, v in d["stats"].items() if not k.endswith("_s")}
    return json.dumps(d, indent=1)


def manifest(path: Path, lines: list[dict]) -> Path:
    path.write_text("".join(json.dumps(d) + "\n" for d in lines))
    return path


@pytest.fixture(scope="module")
def problems(tmp_path_factory) -> list[Path]:
    """The three data problems and two generated ones (simple, T=20)."""
    d = tmp_path_factory.mktemp("problems")
    out = []
    for f in FILES:
        out.append(d / f.name)
        out[-1].write_bytes(f.read_bytes())
    for seed in (0, 1):
        out.append(d / f"simple-s{seed}-T20.json")
        save_problem(generate("simple", seed=seed, T=20), out[-1])
    return out


@pytest.fixture(scope="module")
def ray_local():
    """One local Ray instance of 2 CPUs for the module (its start-up takes seconds)."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    yield ray
    ray.shutdown()


def _no_partial_files(out: Path) -> None:
    assert not list(out.glob(".*.tmp")), "a half-written file is left"


# ---------------------------------------------------------------------------------------------
def test_result_names_are_safe_and_unique():
    sha = "ab" * 32
    names = batch.result_names(["average-s0", sha, "a/b c", "average-s0", "Average-s0",
                            "average-s0-2", ".hidden", "x" * 300])
    assert names[0] == "average-s0.result.json" and names[1] == f"{sha}.result.json"
    assert names[2].startswith("a_b_c-") and "/" not in names[2]
    assert names[3] == "average-s0-3.result.json"  # -2 is a label of its own
    assert names[5] == "average-s0-2.result.json"
    assert names[4].lower() != names[0].lower()
    assert not names[6].startswith(".") and len(names[7]) < 128
    assert len({n.lower() for n in names}) == len(names)
    assert batch.result_names(["a/b", "a_b"])[0] != batch.result_names(["a/b", "a_b"])[1]


def test_pool_gives_the_plans_of_solve_byte_for_byte(tmp_path, capsys, problems):
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "batch", *problems, "--method", "qp", "--workers", "2",
                            "--quiet", "--out", out)
    assert code == 0, err
    assert "5 problems: 5 solved" in stdout
    lines = summary(out)
    assert [d["input"] for d in lines] == [str(p) for p in problems]
    for p, d in zip(problems, lines):
        label = load_problem(p).label()
        assert d["problem"] == label and d["file"] == f"{label}.result.json"
        assert d["method"] == "qp" and d["status"] == "feasible" and d["error"] is None
        assert not d["skipped"] and d["runtime_s"] > 0 and d["lower_bound"] <= d["objective"]
        r = tmp_path / f"{label}.solve.json"
        assert run(capsys, "solve", p, "--method", "qp", "--quiet", "--out", r)[0] == 0
        assert untimed(out / d["file"]) == untimed(r), p
    _no_partial_files(out)
    # the library call the bench, the experiment and the labelling share: in order, alike
    ps = [load_problem(p) for p in problems[:3]]
    here, pool = batch.run_many(ps, "qp", workers=1), batch.run_many(ps, "qp", workers=2)
    for a, b in zip(here, pool):
        assert a.problem == b.problem and a.objective == b.objective
        assert (a.x == b.x).all() and (a.u == b.u).all()


def test_killed_worker_is_retried_and_a_bad_problem_recorded(tmp_path, capsys, problems):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "jaxlns.problem/1"')
    marks = str(tmp_path / "marks")
    m = manifest(tmp_path / "m.jsonl", [
        {"problem": str(problems[0])},
        {"problem": str(problems[1]), "method": "test-crash-once",
         "options": {"markers": marks}},
        {"problem": "bad.json"},  # relative to the manifest's folder
        {"problem": str(problems[2]), "method": "batched-lns", "options": {"batch": 0}},
        {"problem": str(problems[3]), "method": "test-crash", "options": {"markers": marks}},
        {"problem": str(problems[4])},
    ])
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "batch", "--manifest", m, "--method", "qp", "--workers", "2",
                            "--retries", "1", "--quiet", "--out", out)
    assert code == 1, err  # some problems have no plan
    lines = summary(out)
    assert [d["status"] for d in lines] == ["feasible", "feasible", "error", "error", "error",
                                            "feasible"]
    assert lines[1]["method"] == "test-crash-once"
    assert (tmp_path / "marks" / f"{lines[1]['problem']}.crashed").exists()  # it died once
    assert lines[2]["problem"] is None and lines[2]["file"] is None
    assert "bad.json" in lines[2]["error"] and "not valid JSON" in lines[2]["error"]
    assert "batch must be an integer" in lines[3]["error"]  # the solve raised
    # retried once alone (and once more if it first died beside another task), given up
    runs = (tmp_path / "marks" / f"{lines[4]['problem']}.runs").read_text().split()
    assert len(runs) in (2, 3) and len(set(runs)) == len(runs)  # a new worker each time
    assert f"died {len(runs)} time(s)" in lines[4]["error"]
    assert json.loads((out / lines[4]["file"]).read_text())["status"] == "error"
    assert "6 problems: 5 solved" in stdout and "3 errors" in stdout
    _no_partial_files(out)


def test_a_second_run_skips_the_finished_and_redoes_the_rest(tmp_path, capsys, problems):
    marks = str(tmp_path / "marks")
    bad = tmp_path / "later.json"
    bad.write_text("not yet a problem")
    lines = [{"problem": str(problems[0])},
             {"problem": str(bad)},
             {"problem": str(problems[1]), "method": "test-crash",
              "options": {"markers": marks}},
             {"problem": str(problems[2])},
             {"problem": str(problems[3])}]
    m = manifest(tmp_path / "m.jsonl", lines)
    out = tmp_path / "out"
    argv = ("batch", "--manifest", m, "--method", "qp", "--workers", "2", "--retries", "0",
            "--quiet", "--out", out)
    assert run(capsys, *argv)[0] == 1
    first = summary(out)
    assert [d["status"] for d in first] == ["feasible", "error", "error", "feasible",
                                            "feasible"]
    assert "time(s) while solving" in first[2]["error"]  # no retries: given up
    (tmp_path / "marks" / f"{first[2]['problem']}.stop").write_text("")  # it would solve now
    kept = out / first[0]["file"]
    stamp = kept.stat().st_mtime_ns
    (out / first[3]["file"]).write_text('{"format": "jaxlns.result/1", "stat')  # broken
    wrong = out / first[4]["file"]  # another method's plan: not this batch's answer
    wrong.write_text(wrong.read_text().replace('"method": "qp"', '"method": "gar-lns"'))
    (out / f".{first[0]['file']}.x1y2.tmp").write_text("{")  # left by a killed batch
    bad.write_bytes(FILES[0].read_bytes())
    bad.write_text(bad.read_text().replace('"simple4-T30"', '"later"'))

    code, stdout, err = run(capsys, *argv)
    assert code == 0, err
    second = summary(out)
    assert [d["skipped"] for d in second] == [True, False, False, False, False]
    assert all(d["status"] == "feasible" for d in second)
    assert second[1]["problem"] == "later" and (out / "later.result.json").exists()
    assert kept.stat().st_mtime_ns == stamp  # not written again
    assert json.loads(wrong.read_text())["method"] == "qp"
    assert "5 problems: 4 solved, 1 finished earlier" in stdout
    _no_partial_files(out)
    # and a third run has nothing left to do
    assert run(capsys, *argv)[0] == 0
    assert all(d["skipped"] for d in summary(out))


def test_an_interrupted_serial_batch_keeps_what_is_finished(tmp_path, capsys, problems):
    m = manifest(tmp_path / "m.jsonl", [{"problem": str(problems[0])},
                                        {"problem": str(problems[1]),
                                         "method": "test-interrupt"},
                                        {"problem": str(problems[2])}])
    out = tmp_path / "out"
    code, _, err = run(capsys, "batch", "--manifest", m, "--method", "qp", "--workers", "1",
                       "--quiet", "--out", out)
    assert code == 130 and "interrupted" in err
    lines = summary(out)
    assert [d["problem"] for d in lines] == ["simple4-T30"]
    assert sorted(f.name for f in out.glob("*.json")) == ["simple4-T30.result.json"]


def test_ctrl_c_stops_the_pool_keeps_the_finished_and_exits_130(tmp_path, problems):
    marks = tmp_path / "marks"
    m = manifest(tmp_path / "m.jsonl", [
        {"problem": str(problems[0]), "method": "test-sleep",
         "options": {"markers": str(marks), "seconds": 120}},
        {"problem": str(problems[1])}, {"problem": str(problems[2])}])
    out = tmp_path / "out"
    # Ctrl-C live in the child even when this runs in a background job (which ignores SIGINT)
    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "import tests._batch_methods; from jaxlns.cli import entry; entry()")
    proc = subprocess.Popen([sys.executable, "-c", code, "batch", "--manifest", str(m),
                             "--method", "qp", "--workers", "2", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pid_file = marks / "simple4-T30.pid"
        want = [out / "cross6-T30.result.json", out / "cross6-T30-waypoint.result.json"]
        end = time.monotonic() + 90
        while not (pid_file.exists() and all(f.exists() for f in want)):
            assert proc.poll() is None and time.monotonic() < end, proc.communicate()
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "summary.jsonl are kept" in stderr
    lines = summary(out)
    assert sorted(d["problem"] for d in lines) == ["cross6-T30", "cross6-T30-waypoint"]
    assert all(d["status"] == "feasible" for d in lines)
    assert not (out / "simple4-T30.result.json").exists()
    _no_partial_files(out)
    worker = int(pid_file.read_text())  # the sleeping worker is stopped, not left running
    end = time.monotonic() + 10
    while _running(worker) and time.monotonic() < end:
        time.sleep(0.1)
    assert not _running(worker)


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


@pytest.mark.parametrize("argv, says", [
    ([], "no problems"),
    (["P", "--manifest", "M"], "not both"),
    (["--manifest", "MISSING.jsonl"], "no such manifest"),
    (["--manifest", "M", "--options", "{"], "--options: not valid JSON"),
    (["--manifest", "M", "--options", "[1]"], "--options: must be a JSON object"),
    (["--manifest", "M", "--method", "nope"], "--method: 'nope' is not available"),
    (["--manifest", "M", "--gpus-per-task", "1"], "add --ray"),
    (["--manifest", "M", "--workers", "0"], "--workers must be >= 1"),
    (["--manifest", "M", "--policy", "none.ckpt"], "no such checkpoint"),
    (["P", "--method", "policy"], "needs --policy"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, problems, argv, says):
    m = manifest(tmp_path / "M", [{"problem": str(problems[0])}])
    argv = [str(m) if a == "M" else str(problems[0]) if a == "P" else a for a in argv]
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "batch", *argv, "--out", out)
    assert code == 2 and err.count("\n") == 1 and err.startswith("jaxlns: error:"), err
    assert says in err, err
    assert not out.exists()


@pytest.mark.parametrize("line, says", [
    ("{", ":2: is not valid JSON"),
    ('["P.json"]', ":2: must be a JSON object"),
    ('{"problem": "P.json", "time": 3}', ":2: time: unknown key"),
    ('{"method": "qp"}', ":2: problem: must be the path"),
    ('{"problem": "P.json", "method": "nope"}', ":2: method: 'nope' is not available"),
    ('{"problem": "P.json", "time_limit": 0}', ":2: time_limit: must be a positive"),
    ('{"problem": "P.json", "seed": -1}', ":2: seed: must be an integer >= 0"),
    ('{"problem": "P.json", "regions": "0,1"}', ":2: regions: must be a list"),
    ('{"problem": "P.json", "options": []}', ":2: options: must be a JSON object"),
])
def test_a_bad_manifest_line_is_bad_input(tmp_path, capsys, line, says):
    m = tmp_path / "M.jsonl"
    m.write_text('{"problem": "P.json"}\n' + line + "\n")
    out = tmp_path / "out"
    code, _, err = run(capsys, "batch", "--manifest", m, "--out", out)
    assert code == 2 and err.count("\n") == 1 and says in err, err
    assert not out.exists()


def test_unwritable_out_and_missing_ray_are_bad_input(tmp_path, capsys, problems, monkeypatch):
    (tmp_path / "file").write_text("")
    for out, says in ((tmp_path / "no" / "out", "does not exist"),
                      (tmp_path / "file", "exists and is not a directory"),
                      ("/proc/jaxlns-batch", "is not writable")):
        code, _, err = run(capsys, "batch", problems[0], "--out", out)
        assert code == 2 and err.count("\n") == 1 and says in err, err
    busy = tmp_path / "busy"
    busy.mkdir()
    with open(busy / ".batch.lock", "a") as held:  # another batch writes there
        fcntl.flock(held, fcntl.LOCK_EX)
        code, _, err = run(capsys, "batch", problems[0], "--out", busy)
    assert code == 2 and "another jaxlns batch is writing this folder" in err, err
    assert sorted(f.name for f in busy.iterdir()) == [".batch.lock"]
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    code, _, err = run(capsys, "batch", problems[0], "--ray", "--out", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1 and "pip install -e '.[ray]'" in err, err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------
def test_ray_gives_the_plans_of_the_pool(tmp_path, capsys, problems, ray_local):
    pool, ray_out = tmp_path / "pool", tmp_path / "ray"
    assert run(capsys, "batch", *problems[:3], "--method", "qp", "--workers", "2", "--quiet",
               "--out", pool)[0] == 0
    code, stdout, err = run(capsys, "batch", *problems[:3], "--method", "qp", "--ray",
                            "--quiet", "--out", ray_out)
    assert code == 0, err
    assert ray_local.is_initialized()  # the running instance was used, and left running
    for d in summary(ray_out):
        assert d["status"] == "feasible"
        assert untimed(ray_out / d["file"]) == untimed(pool / d["file"])
    code, _, err = run(capsys, "batch", problems[0], "--ray", "--gpus-per-task", "1",
                       "--quiet", "--out", tmp_path / "gpu")
    assert code == 2 and "the Ray cluster has 0 GPU(s)" in err, err


def test_ray_retries_a_killed_worker(tmp_path, capsys, problems, ray_local):
    marks = str(tmp_path / "marks")
    m = manifest(tmp_path / "m.jsonl", [
        {"problem": str(problems[0])},
        {"problem": str(problems[1]), "method": "test-crash-once",
         "options": {"markers": marks}},
        {"problem": str(tmp_path / "missing.json")},
        {"problem": str(problems[3]), "method": "test-crash", "options": {"markers": marks}},
        {"problem": str(problems[4])}])
    out = tmp_path / "out"
    code, _, err = run(capsys, "batch", "--manifest", m, "--method", "qp", "--ray",
                       "--retries", "1", "--quiet", "--out", out)
    assert code == 1, err
    lines = summary(out)
    assert [d["status"] for d in lines] == ["feasible", "feasible", "error", "error",
                                            "feasible"]
    assert "no such problem file" in lines[2]["error"]
    assert "died 2 time(s)" in lines[3]["error"]
    runs = (tmp_path / "marks" / f"{lines[3]['problem']}.runs").read_text().split()
    assert len(runs) == 2  # Ray ran it again once (max_retries=1)
    _no_partial_files(out)

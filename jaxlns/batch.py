"""Many solves at once: on a local process pool or on a Ray cluster (``jaxlns batch``).

:func:`run_tasks` runs :class:`Task` s (each one :func:`jaxlns.solve`) and returns one
:class:`~jaxlns.plan.Plan` per task, in order; :func:`run_many` is the same for one method on
many problems. ``workers=1`` (and no Ray) solves in this process, one after another; ``workers
> 1`` uses a pool of that many worker processes (``concurrent.futures.ProcessPoolExecutor``,
started by "spawn": JAX is not fork-safe once imported); ``ray`` runs every solve as a Ray task
(``num_cpus=1``) on a running cluster, or on a local one it starts.

A solve that raises gives a plan of status ``"error"`` whose ``stats["error"]`` says why, and
the others go on. A worker process that dies mid-solve (killed, out of memory) has its task
run again, at most ``retries`` times. Ray knows which task its dead worker ran and retries it
(``max_retries``). A pool does not: it breaks, is rebuilt, and the tasks that were running
then run again one at a time; a death while a task runs alone is that task's, and a task whose
own deaths exceed ``retries`` gives an ``"error"`` plan (so a task that kills its worker runs
at most ``retries + 2`` times, and the tasks beside it finish). Ctrl-C
(KeyboardInterrupt) stops the workers and is raised again; ``on_result`` has seen every plan
finished by then.

Workers share JAX's persistent compilation cache (:func:`compilation_cache_env`): a shape one
worker compiled is loaded, not compiled again, by the others. A worker keeps the shapes it
compiled for its later tasks (the pool does not recycle workers: ``max_tasks_per_child`` would
trade that for a cache load per task). The pool's workers are stopped as soon as the last task
is done: a compilation still running in one then is dropped (the next run compiles that shape
again), as a ``jaxlns solve`` that exits drops it.

:func:`run_directory` is ``jaxlns batch``: problem files in, one ``jaxlns.result/1`` file per
problem and ``summary.jsonl`` out, resumable; :func:`read_manifest` reads its manifest. JAX
is imported only where a solve needs it (in the worker).

One module beyond 500 lines: the process pool and Ray share the task, the result files, the
manifest and the handling of Ctrl-C and of workers that die.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import logging
import math
import multiprocessing
import os
import re
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from jaxlns.io import atomic_write_text
from jaxlns.plan import Plan, check_plan, load_plan
from jaxlns.problem import Problem, ProblemError, load_problem
from jaxlns.solve import METHODS, default_method, solve

#: re-runs of a task whose worker died, by default
RETRIES = 2
#: the summary is rewritten at most this often while a batch runs (and always at its end)
SUMMARY_EVERY_S = 1.0
SUMMARY = "summary.jsonl"
RESULT_SUFFIX = ".result.json"


class BatchInputError(ValueError):
    """Bad input for a whole batch (a manifest line, the output folder, Ray missing): one line
    naming the file and the field."""


@dataclasses.dataclass(frozen=True)
class Task:
    """One solve: ``jaxlns.solve(problem, method, time_limit, seed, regions, policy,
    **options)``. :func:`run_tasks` takes a :class:`~jaxlns.problem.Problem`; a batch's task
    (:func:`read_manifest`, :func:`run_directory`) names the problem's file, read when the
    batch runs."""

    problem: Problem | str
    method: str
    time_limit: float = 60.0
    seed: int = 0
    regions: tuple[int, ...] | None = None
    policy: str | None = None
    options: dict = dataclasses.field(default_factory=dict)


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def compilation_cache_env() -> dict[str, str]:
    """JAX's persistent compilation cache as the ``jaxlns`` command configures it: its folder
    (``JAXLNS_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxlns/jax`` or ``~/.cache/jaxlns/jax``) and
    the shortest compilation it keeps (0.5 s); values already in the environment win."""
    cache = os.environ.get("JAXLNS_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "jaxlns", "jax")
    return {"JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR", cache),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS":
                os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")}


def error_plan(task: Task, error: str) -> Plan:
    """The plan of a task that gave no answer: status ``"error"``, ``stats["error"]``."""
    return Plan.empty(task.method, "error", stats={"error": error}, problem=task.problem.label())


# ---------------------------------------------------------------------------------------------
# one task, in whatever process runs it
# ---------------------------------------------------------------------------------------------
def _custom_methods(tasks: Sequence[Task]) -> dict[str, str]:
    """``{name: "module:function"}`` of the methods the tasks use that a fresh process does not
    have (registered with :func:`jaxlns.solve.register` outside jaxlns): a worker imports
    their module."""

    out = {}
    for name in {t.method for t in tasks}:
        fn = METHODS.get(name)
        if callable(fn) and not getattr(fn, "__module__", "").startswith("jaxlns"):
            out[name] = f"{fn.__module__}:{fn.__name__}"
    return out


def _solve(task: Task) -> Plan:
    """``jaxlns.solve`` of one task; an exception becomes an ``"error"`` plan."""

    try:
        return solve(task.problem, task.method, time_limit=task.time_limit,
                            seed=task.seed, regions=task.regions, policy=task.policy,
                            **task.options)
    except Exception as e:
        return error_plan(task, f"{type(e).__name__}: {e}")


def _solve_in_worker(task: Task, env: dict[str, str] | None, methods: dict[str, str]) -> Plan:
    """A task in a worker process (the pool's or Ray's): the compilation cache set up before
    JAX is imported (``env``; None: this machine's own default), the custom methods known."""
    for k, v in (env if env is not None else compilation_cache_env()).items():
        os.environ.setdefault(k, v)

    for name, spec in methods.items():
        METHODS.setdefault(name, spec)
    return _solve(task)


def _init_pool_worker() -> None:
    """A pool worker: its own process group (so that stopping it stops what it started: the
    MIQP's solver process), deaf to the terminal's Ctrl-C (the main process stops it)."""
    os.setpgrp()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------------------------------------
# running many
# ---------------------------------------------------------------------------------------------
def run_tasks(tasks: Sequence[Task], *, workers: int | None = 1,
              ray: str | bool | None = None, retries: int = RETRIES,
              gpus_per_task: float = 0.0, progress: bool = False,
              on_result: Callable[[int, Plan], None] | None = None) -> list[Plan]:
    """One plan per task, in the tasks' order.

    ``workers``: 1 solves here, in order; N > 1 on a pool of N processes; None: one per core.
    ``ray``: None or False: no Ray; True or ``""``: a local Ray instance (started with
    ``workers`` CPUs unless one is running in this process already); an address
    (``"auto"``, ``"HOST:6379"``, ``"ray://HOST:10001"``): that cluster. ``retries``: re-runs
    of a task whose worker died. ``gpus_per_task``: Ray only, GPUs each task asks for.
    ``progress``: a tqdm bar on stderr. ``on_result(i, plan)`` is called in this process as
    each task finishes (in any order). KeyboardInterrupt stops the workers and is raised
    again."""
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    plans: list[Plan | None] = [None] * len(tasks)
    if not tasks:
        return []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="batch", unit="problem", file=sys.stderr,
                   leave=False)

    def emit(i: int, plan: Plan) -> None:
        plans[i] = plan
        if on_result is not None:
            on_result(i, plan)
        if bar is not None:
            bar.update(1)

    try:
        if ray is not None and ray is not False:
            _run_ray(tasks, ray, workers, retries, gpus_per_task, emit)
        else:
            if gpus_per_task:
                raise ValueError("gpus_per_task needs ray")
            n = min(workers or default_workers(), len(tasks))
            if n <= 1:
                _run_here(tasks, emit)
            else:
                _run_pool(tasks, n, retries, emit)
    finally:
        if bar is not None:
            bar.close()
    return plans  # type: ignore[return-value]


def run_many(problems: Sequence[Problem], method: str | None = None, *,
             time_limit: float = 60.0, seed: int = 0, options: dict | None = None,
             workers: int | None = 1, ray: str | bool | None = None,
             retries: int = RETRIES, progress: bool = False) -> list[Plan]:
    """``[jaxlns.solve(p, method, time_limit=, seed=, **options) for p in problems]`` on
    ``workers`` processes or Ray (see :func:`run_tasks`); a solve that raises gives an
    ``"error"`` plan."""

    method = method or default_method()
    tasks = [Task(p, method, float(time_limit), int(seed), options=dict(options or {}))
             for p in problems]
    return run_tasks(tasks, workers=workers, ray=ray, retries=retries, progress=progress)


def _run_here(tasks: Sequence[Task], emit: Callable[[int, Plan], None]) -> None:
    for i, task in enumerate(tasks):
        plan = _solve(task)
        if plan.stats.get("interrupted"):  # Ctrl-C inside the solve: an incumbent, unfinished
            raise KeyboardInterrupt
        emit(i, plan)


def _died(times: int) -> str:
    return f"the worker process died {times} time(s) while solving (killed, or out of memory)"


def _run_pool(tasks: Sequence[Task], n: int, retries: int,
              emit: Callable[[int, Plan], None]) -> None:
    ctx = multiprocessing.get_context("spawn")
    env, methods = compilation_cache_env(), _custom_methods(tasks)

    def new_pool():
        return ProcessPoolExecutor(n, mp_context=ctx, initializer=_init_pool_worker)

    pending, suspects = deque(range(len(tasks))), set()
    alone = [0] * len(tasks)  # deaths of a task's worker while it ran alone: its own
    deaths = [0] * len(tasks)
    running: dict = {}  # future -> task index
    pool = new_pool()
    try:
        while pending or running:
            # after a worker died beside others, the tasks it may have run go one at a time
            limit = 1 if suspects else n
            broken = False
            try:
                while pending and len(running) < limit:
                    running[pool.submit(_solve_in_worker, tasks[pending[0]], env,
                                        methods)] = pending[0]
                    pending.popleft()
            except BrokenProcessPool:  # it broke since the last wait
                broken = True
            done, _ = wait(running, timeout=1.0, return_when=FIRST_COMPLETED)
            lost = []
            for fut in done:
                i = running.pop(fut)
                try:
                    plan = fut.result()
                except BrokenProcessPool:
                    lost.append(i)
                    continue
                except Exception as e:  # e.g. a task or plan that does not pickle
                    plan = error_plan(tasks[i], f"{type(e).__name__}: {e}")
                suspects.discard(i)
                emit(i, plan)
            if not lost and not broken:
                continue
            for fut, i in running.items():  # a worker died: the running tasks are lost
                if fut.done() and not fut.cancelled() and fut.exception() is None:
                    suspects.discard(i)  # but for one that finished just then
                    emit(i, fut.result())
                else:
                    lost.append(i)
            running.clear()
            pool.shutdown(wait=True, cancel_futures=True)
            pool = new_pool()
            for i in sorted(lost, reverse=True):
                deaths[i] += 1
                alone[i] += len(lost) == 1
                if alone[i] > retries:
                    suspects.discard(i)
                    emit(i, error_plan(tasks[i], _died(deaths[i])))
                else:
                    suspects.add(i)
                    pending.appendleft(i)
    finally:
        # every task is done (or Ctrl-C, or on_result failed): stop the workers now. A worker
        # left to exit by itself would wait for a compilation still running in it (minutes
        # on a loaded machine); it is dropped, as ``jaxlns solve`` drops one when it exits
        _kill_workers(pool)
        pool.shutdown(wait=True, cancel_futures=True)


def _kill_workers(pool) -> None:
    """SIGKILL each worker's process group (the worker and what it started)."""
    for proc in list(getattr(pool, "_processes", {}).values()):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        except OSError:  # not a group leader yet (still starting)
            try:
                proc.kill()
            except OSError:
                pass


def ray_available() -> bool:
    """Whether Ray can be imported (``pip install -e '.[ray]'``)."""

    try:
        return importlib.util.find_spec("ray") is not None
    except ValueError:
        return False


def _run_ray(tasks: Sequence[Task], address: str | bool, workers: int | None, retries: int,
             gpus: float, emit: Callable[[int, Plan], None]) -> None:
    try:
        import ray
    except ImportError:
        raise BatchInputError("--ray: Ray is not installed: pip install -e '.[ray]'") from None
    started = False
    if not ray.is_initialized():
        try:
            if address is True or address == "":
                ray.init(num_cpus=workers, include_dashboard=False,
                         logging_level=logging.WARNING)
            else:
                ray.init(address=address, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise BatchInputError(f"--ray: cannot connect to the Ray cluster at "
                                  f"{address or 'a new local instance'}: {e}") from None
        started = True
    try:
        if gpus and ray.cluster_resources().get("GPU", 0) < gpus:
            raise BatchInputError(f"--gpus-per-task: the Ray cluster has "
                                  f"{ray.cluster_resources().get('GPU', 0):g} GPU(s)")
        # the cache folder travels only when one is given (JAXLNS_CACHE_DIR: a path every
        # machine sees, e.g. NFS); otherwise each machine uses its own default
        env = compilation_cache_env() if os.environ.get("JAXLNS_CACHE_DIR") else None
        remote = ray.remote(_solve_in_worker).options(
            num_cpus=1, num_gpus=gpus, max_retries=retries, retry_exceptions=False)
        methods = _custom_methods(tasks)
        x = ray.exceptions
        lost = tuple(getattr(x, n) for n in ("WorkerCrashedError", "NodeDiedError",
                                             "OutOfMemoryError") if hasattr(x, n))
        refs = {remote.remote(task, env, methods): i for i, task in enumerate(tasks)}
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0.5)
                for ref in ready:
                    i = refs.pop(ref)
                    try:
                        plan = ray.get(ref)
                    except lost as e:  # its worker or node died, retries + 1 times
                        plan = error_plan(tasks[i], f"{_died(retries + 1)} "
                                                    f"({type(e).__name__})")
                    except ray.exceptions.RayError as e:
                        first = (str(e).strip().splitlines() or [""])[0][:300]
                        plan = error_plan(tasks[i], f"{type(e).__name__}: {first}")
                    emit(i, plan)
        except BaseException:
            for ref in refs:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # already finished or lost
                    pass
            raise
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------
# jaxlns batch: a folder of results
# ---------------------------------------------------------------------------------------------
#: what a manifest line may hold besides "problem"
LINE_KEYS = ("method", "time_limit", "seed", "regions", "policy", "options")


def read_manifest(path: str | Path, defaults: Task) -> list[Task]:
    """The tasks of a manifest, each naming its problem file. One JSON object per line (blank
    lines skipped) with ``"problem"`` (a path, relative to the manifest's folder) and
    optionally ``"method"``, ``"time_limit"``, ``"seed"``, ``"regions"``, ``"policy"`` (a path,
    relative likewise) and ``"options"`` (merged over ``defaults.options``); what a line leaves
    out comes from ``defaults``. A bad line raises :class:`BatchInputError` naming it."""

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BatchInputError(f"{path}: no such manifest") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BatchInputError(f"{path}: the manifest cannot be read ({e})") from None
    here = path.parent
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue

        def bad(field: str, what: str, n=n) -> BatchInputError:
            return BatchInputError(f"{path}:{n}: {field + ': ' if field else ''}{what}")

        try:
            d = json.loads(line)
        except ValueError as e:
            raise bad("", f"is not valid JSON ({e})") from None
        if not isinstance(d, dict):
            raise bad("", 'must be a JSON object such as {"problem": "P.json"}')
        unknown = sorted(set(d) - {"problem", *LINE_KEYS})
        if unknown:
            raise bad(unknown[0], f"unknown key (a line may hold problem, "
                                  f"{', '.join(LINE_KEYS)})")
        if not isinstance(d.get("problem"), str) or not d["problem"]:
            raise bad("problem", "must be the path of a problem file")
        method = d.get("method", defaults.method)
        if not isinstance(method, str) or method not in METHODS:
            raise bad("method", f"{method!r} is not available (available: "
                                f"{', '.join(sorted(METHODS))})")
        limit = d.get("time_limit", defaults.time_limit)
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) \
                or not math.isfinite(limit) or limit <= 0:
            raise bad("time_limit", f"must be a positive number, got {limit!r}")
        seed = d.get("seed", defaults.seed)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise bad("seed", f"must be an integer >= 0, got {seed!r}")
        regions = d.get("regions", defaults.regions)
        if regions is not None:
            if not isinstance(regions, (list, tuple)) or not all(
                    isinstance(r, int) and not isinstance(r, bool) for r in regions):
                raise bad("regions", "must be a list of region indices")
            regions = tuple(regions)
        policy = d.get("policy", defaults.policy)
        if policy is not None and not isinstance(policy, str):
            raise bad("policy", "must be the path of a checkpoint")
        options = d.get("options", {})
        if not isinstance(options, dict):
            raise bad("options", "must be a JSON object of the method's options")
        if "policy" in d:
            policy = str(here / policy)
        out.append(Task(str(here / d["problem"]), method, float(limit), seed, regions, policy,
                         {**defaults.options, **options}))
    return out


def result_names(labels: Sequence[str]) -> list[str]:
    """A file name in the output folder for each problem label, unique (case aside): the label
    where it is a plain file name (letters, digits, ``. _ -``, not starting with a dot, at most
    100 characters), else a cleaned label with 8 hex digits of its sha256; a label met again
    gets ``-2``, ``-3``, … in the order given."""
    def safe(label: str) -> str:
        s = re.sub(r"[^A-Za-z0-9._-]", "_", label)[:100].lstrip(".")
        if s == label:
            return s
        return f"{s or 'problem'}-{hashlib.sha256(label.encode()).hexdigest()[:8]}"

    stems = [safe(label) for label in labels]
    firsts: dict[str, int] = {}
    for k, s in enumerate(stems):
        firsts.setdefault(s.lower(), k)
    used, out = set(firsts), []
    for k, s in enumerate(stems):
        if firsts[s.lower()] != k:  # a label met again
            j = 2
            while f"{s}-{j}".lower() in used:
                j += 1
            s = f"{s}-{j}"
            used.add(s.lower())
        out.append(s + RESULT_SUFFIX)
    return out


def _finished(path: Path, label: str, method: str, problem: Problem) -> Plan | None:
    """The plan in ``path`` when it is a complete answer: a valid ``jaxlns.result/1`` of this
    problem and method, not ``"error"``, a trajectory that passes the plan check."""

    if not path.is_file():
        return None
    try:
        plan = load_plan(path)
    except ProblemError:
        return None
    if plan.problem != label or plan.method != method or plan.status == "error":
        return None
    if plan.status in ("optimal", "feasible"):
        try:
            if not check_plan(problem, plan).valid:
                return None
        except (ValueError, IndexError):  # shapes of another problem
            return None
    return plan


def summary_line(entry: Task, label: str | None, file: str | None, plan: Plan | None,
                 error: str | None = None, skipped: bool = False) -> dict:
    """One line of ``summary.jsonl``."""
    if plan is not None and plan.status == "error":
        error = error or str(plan.stats.get("error") or "") or None
    return {"problem": label, "input": entry.problem, "file": file, "method": entry.method,
            "status": "error" if plan is None else plan.status,
            "objective": None if plan is None else plan.objective,
            "lower_bound": None if plan is None else plan.lower_bound,
            "runtime_s": None if plan is None else round(float(plan.runtime_s), 4),
            "error": error, "skipped": skipped}


@dataclasses.dataclass(frozen=True)
class BatchReport:
    """What :func:`run_directory` did: the summary's lines (one per problem, in the entries'
    order), the problems solved in this run, those skipped (finished by an earlier run) and
    those with status ``"error"`` (bad input, a solve that raised, a worker that died)."""

    lines: list[dict]
    solved: int
    skipped: int
    failed: int

    @property
    def all_valid(self) -> bool:
        """Every problem of the batch has a valid plan (``optimal`` or ``feasible``)."""
        return all(d["status"] in ("optimal", "feasible") for d in self.lines)


def _lock(out: Path):
    """An exclusive lock on ``out`` (one batch writes a folder at a time)."""
    import fcntl  # POSIX only

    f = open(out / ".batch.lock", "a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise BatchInputError(f"{out}: --out: another jaxlns batch is writing this "
                              f"folder") from None
    return f


def _remove_partial(out: Path) -> None:
    """Temporary files that an atomic write of an earlier batch left when its process was
    killed (``.NAME.XXXX.tmp``, NAME a result file or the summary)."""
    for f in out.glob(".*.tmp"):
        name = f.name[1:].rsplit(".", 2)[0]
        if name == SUMMARY or name.endswith(RESULT_SUFFIX):
            try:
                f.unlink()
            except OSError:
                pass


def run_directory(entries: Sequence[Task], out: str | Path, *, workers: int | None = None,
                  ray: str | bool | None = None, retries: int = RETRIES,
                  gpus_per_task: float = 0.0, progress: bool = False) -> BatchReport:
    """``jaxlns batch``: solve every task (its problem a file) into ``out`` (created if
    missing): one ``<label>.result.json`` per problem (:func:`result_names`) and
    ``summary.jsonl``, both written atomically. A task whose result file holds a complete
    answer for the same method is skipped (resumed); missing, ``"error"`` or unreadable ones
    are solved again. A task whose problem file is bad input, or whose solve raises, is
    recorded with its error and the batch goes on. On KeyboardInterrupt the summary of what is
    finished is written, then it is raised again."""

    out = Path(out)
    out.mkdir(exist_ok=True)
    lock = _lock(out)
    try:
        _remove_partial(out)
        lines: dict[int, dict] = {}
        problems: dict[int, Problem] = {}
        for k, e in enumerate(entries):
            try:
                problems[k] = load_problem(e.problem)
            except ProblemError as err:
                lines[k] = summary_line(e, None, None, None, error=str(err))
                continue
            if e.policy is not None and not Path(e.policy).exists():
                lines[k] = summary_line(e, problems.pop(k).label(), None, None,
                                        error=f"{e.policy}: policy: no such checkpoint")
        ks = sorted(problems)
        labels = {k: problems[k].label() for k in ks}
        names = dict(zip(ks, result_names([labels[k] for k in ks])))
        todo, skipped = [], 0
        for k in ks:
            plan = _finished(out / names[k], labels[k], entries[k].method, problems[k])
            if plan is None:
                todo.append(k)
            else:
                lines[k] = summary_line(entries[k], labels[k], names[k], plan, skipped=True)
                skipped += 1
        last = [0.0]

        def write_summary(force: bool = False) -> None:
            if force or time.monotonic() - last[0] >= SUMMARY_EVERY_S:
                text = "".join(json.dumps(lines[k], allow_nan=False) + "\n"
                               for k in sorted(lines))
                atomic_write_text(out / SUMMARY, text)
                last[0] = time.monotonic()

        def finished(j: int, plan: Plan) -> None:
            k = todo[j]
            plan.save(out / names[k])
            lines[k] = summary_line(entries[k], labels[k], names[k], plan)
            write_summary()

        tasks = [dataclasses.replace(entries[k], problem=problems[k]) for k in todo]
        try:
            run_tasks(tasks, workers=workers, ray=ray, retries=retries,
                      gpus_per_task=gpus_per_task, progress=progress, on_result=finished)
        except BatchInputError:  # before any solve (Ray): bad input, nothing more written
            raise
        except BaseException:  # Ctrl-C: what is finished is kept, and said
            write_summary(force=True)
            raise
        write_summary(force=True)
        done = [lines[k] for k in sorted(lines)]
        return BatchReport(done, solved=len(todo), skipped=skipped,
                           failed=sum(d["status"] == "error" for d in done))
    finally:
        lock.close()

"""The ``jaxlns`` command (SPEC §4). The only module that prints or exits.

Exit codes: 0 success; 1 no valid plan found (for ``check``: the plan is invalid); 2 bad input
(one line on stderr naming the file and the field, nothing written); 3 an internal error (one
line; set JAXLNS_DEBUG=1 for the traceback); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_NO_PLAN, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class BadInput(Exception):
    """Raised for bad command-line input; printed as one line, exit 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line and exit code 2."""

    def error(self, message: str):
        raise BadInput(f"{self.prog}: {message} (see {self.prog} --help)")


def _positive_float(name: str):
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number, got {s!r}")
        return v

    return parse


def _int(name: str, minimum: int | None = None):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
        if minimum is not None and v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {v}")
        return v

    return parse


def _regions(s: str) -> list[int]:
    try:
        out = [int(t) for t in s.replace(" ", "").split(",") if t != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--regions must be comma-separated integers like 0,0,1,2, got {s[:40]!r}"
        ) from None
    big = [v for v in out if abs(v) >= 2**31]  # numpy would make an object array of them
    if big:
        raise argparse.ArgumentTypeError(f"{str(big[0])[:20]} is not a region index")
    return out


def _route(s: str) -> list[int]:
    try:
        out = [int(t) for t in s.replace(" ", "").split(",") if t != ""]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--route must be comma-separated region indices like 3,7,12, got {s[:40]!r}"
        ) from None
    if not out:
        raise argparse.ArgumentTypeError("--route: no region given")
    if any(abs(v) >= 2**31 for v in out):
        raise argparse.ArgumentTypeError("--route: a region index is out of range")
    return out


def _out_path(path: str, flag: str = "--out") -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise BadInput(f"{path}: {flag}: is a directory, expected a file name")
    if not parent.is_dir():
        raise BadInput(f"{path}: {flag}: directory {str(parent)!r} does not exist")
    if not _writable(parent):
        raise BadInput(f"{path}: {flag}: directory {str(parent)!r} is not writable")
    return p


def _writable(directory: Path) -> bool:
    """Whether a file can be created in ``directory``: tried, not asked (``os.access`` says
    yes to root everywhere, even in /proc, and the write would fail after a long run)."""
    import tempfile

    if not os.access(directory, os.W_OK):
        return False
    try:
        with tempfile.TemporaryFile(dir=directory):
            return True
    except OSError:
        return False


def _progress_enabled(args) -> bool:
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def _say(args, msg: str) -> None:
    """A progress message: on stderr only when progress output is on (SPEC §4: off with
    --quiet and whenever stderr is not a terminal)."""
    if _progress_enabled(args):
        print(msg, file=sys.stderr)


def _add_pool_options(parser: argparse.ArgumentParser, what: str, workers: int | None,
                      note: str = "") -> None:
    """--workers and --ray: where ``what`` runs (:func:`jaxlns.batch.run_tasks`)."""
    default = "one per core" if workers is None else workers
    parser.add_argument("--workers", type=_int("--workers", 1), default=workers,
                        help=f"worker processes for {what} (default {default}; 1: in this "
                        f"process{note}); with --ray alone, the CPUs of the local Ray instance")
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help=f"run {what} as Ray tasks (one CPU each) on the cluster at ADDRESS "
                        "(e.g. auto, or HEAD:6379); --ray alone starts a local instance; "
                        "needs pip install -e '.[ray]'")


def _ray(args) -> str | bool | None:
    """The ``ray`` argument of :func:`jaxlns.batch.run_tasks` from --ray; bad input when Ray
    is not installed."""
    from jaxlns.batch import ray_available

    if args.ray is None:
        return None
    if not ray_available():
        raise BadInput("--ray: Ray is not installed: pip install -e '.[ray]'")
    return args.ray or True


# ---------------------------------------------------------------------------------------------
# commands
# ---------------------------------------------------------------------------------------------
def cmd_generate(args) -> int:
    from jaxlns.envs import FAMILIES, generate
    from jaxlns.problem import save_problem

    if args.family not in FAMILIES:
        raise BadInput(f"--family: must be one of {', '.join(FAMILIES)}, got {args.family!r}")
    out = _out_path(args.out)
    try:
        problem = generate(args.family, seed=args.seed, T=args.T, safety=args.safety)
    except (ValueError, RuntimeError) as e:  # RuntimeError: no feasible world was drawn
        raise BadInput(f"generate: {e}") from None
    save_problem(problem, out)
    print(
        f"wrote {out}: {problem.name}, {problem.n_regions} regions, T={problem.T}, "
        f"dt={problem.dt:.4g}, safety={problem.safety}"
    )
    return EXIT_OK


def _summary(plan) -> str:
    parts = [f"{plan.method}: {plan.status}"]
    if plan.objective is not None:
        parts.append(f"objective {plan.objective:.6g}")
    if plan.lower_bound is not None:
        parts.append(f"lower bound {plan.lower_bound:.6g}")
        if plan.gap is not None:
            parts.append(f"gap {100 * plan.gap:.2f}%")
    parts.append(f"{plan.runtime_s:.2f} s")
    if plan.status == "error" and plan.stats.get("error"):
        parts.append(f"({plan.stats['error']})")
    return ", ".join(parts)


def cmd_solve(args) -> int:
    import jaxlns
    from jaxlns.problem import load_problem
    from jaxlns.solve import METHODS, check_regions, default_method

    method = args.method or default_method()
    if method not in METHODS:
        raise BadInput(
            f"--method: {method!r} is not available in this build "
            f"(available: {', '.join(sorted(METHODS))})"
        )
    out = _out_path(args.out)
    problem = load_problem(args.problem)
    regions = None
    if args.regions is not None:
        try:
            regions = check_regions(problem, args.regions)
        except ValueError as e:
            raise BadInput(f"{args.problem}: --{e}") from None
    options = {}
    if args.route is not None:
        if method != "batched-lns":
            raise BadInput(f"--route: plans along a route with batched-lns only (the method is "
                           f"{method!r})")
        options["route"] = args.route
    if method == "policy" and not args.policy:
        raise BadInput("--policy: method 'policy' needs --policy CHECKPOINT")
    if args.policy and not Path(args.policy).exists():
        raise BadInput(f"{args.policy}: --policy: no such checkpoint")
    if args.policy and method != "policy":  # after every bad-input check: one line each
        print(f"jaxlns: warning: --policy is ignored: only method 'policy' uses a checkpoint "
              f"(the method is {method!r})", file=sys.stderr)
    _say(args, f"solving {args.problem} with {method} (time limit {args.time_limit:g} s)")
    plan = jaxlns.solve(
        problem, method=method, time_limit=args.time_limit, seed=args.seed, regions=regions,
        policy=args.policy, progress=_progress_enabled(args), **options,
    )
    plan.save(out)
    print(_summary(plan) + f" -> {out}")
    if plan.stats.get("interrupted"):
        print("jaxlns: interrupted: the plan written is the incumbent at that moment",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if plan.status in ("optimal", "feasible") else EXIT_NO_PLAN


def cmd_check(args) -> int:
    from jaxlns.plan import check_plan, load_plan
    from jaxlns.problem import load_problem

    problem = load_problem(args.problem)
    plan = load_plan(args.result)
    report = check_plan(problem, plan)
    if report.valid:
        print(f"valid: {plan.method} plan, objective {plan.objective:.9g} (status {plan.status})")
        return EXIT_OK
    print(f"invalid: {args.result} ({plan.method}, status {plan.status})")
    for f in report.failures:
        print(f"  - {f}")
    return EXIT_NO_PLAN


def cmd_bound(args) -> int:
    from jaxlns.bound import lower_bound
    from jaxlns.io import atomic_write_text
    from jaxlns.problem import load_problem

    out = _out_path(args.out) if args.out else None
    problem = load_problem(args.problem)
    _say(args, f"bounding {args.problem}: the hull relaxation on the time-expanded region graph")
    res = lower_bound(problem, time_limit=args.time_limit)
    d = res.to_dict()
    if out is not None:
        atomic_write_text(out, json.dumps(d, indent=1) + "\n")
    lb = "none" if d["lower_bound"] is None else f"{d['lower_bound']:.6g}"
    if res.status == "too large":
        print(f"jaxlns: warning: the relaxation ({res.vertices} vertices) would take longer "
              f"than --time-limit {args.time_limit:g} s: the bound is the minimum energy alone",
              file=sys.stderr)
    print(f"lower bound {lb} ({res.status}), {res.vertices} vertices, {res.edges} edges, "
          f"{res.runtime_s:.2f} s" + (f" -> {out}" if out is not None else ""))
    return EXIT_OK


def cmd_compile(args) -> int:
    import time

    from jaxlns.problem import load_problem
    from jaxlns.qp import compile_cache, compiled

    problems = [load_problem(f) for f in args.problems]  # all read before any compiles
    for f, problem in zip(args.problems, problems):
        key = compiled.shape_key(problem, args.batch, {})
        was = compile_cache.is_cached(key)
        t0 = time.perf_counter()
        if not compiled.wait_compiled(problem, args.batch, timeout=3600.0):
            raise RuntimeError(f"{f}: the compilation did not finish in an hour")
        print(f"{f}: T={problem.T}, {problem.n_regions} regions, {problem.safety} safety: "
              f"{'in the cache, loaded' if was else 'compiled'} in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    return EXIT_OK


def cmd_plot(args) -> int:
    from jaxlns.plan import load_plan
    from jaxlns.plot import fails_check, plot_problem, save_figure
    from jaxlns.problem import load_problem

    out = _out_path(args.out)
    if out.suffix.lower() != ".png":
        raise BadInput(f"{args.out}: --out: the figure is written as PNG; name it *.png")
    problem = load_problem(args.problem)
    plans = [load_plan(r) for r in args.results]
    for r, plan in zip(args.results, plans):
        if plan.x is not None and plan.x.shape != (problem.T, problem.nx):
            raise BadInput(
                f"{r}: x: shape {plan.x.shape} does not fit the problem ({problem.T}, {problem.nx})"
            )
    invalid = [fails_check(problem, plan) for plan in plans]  # checked once, drawn and said
    for r, plan, bad in zip(args.results, plans, invalid):
        # drawn anyway (the figure is how one looks at a broken plan), but never silently
        if plan.problem and plan.problem != problem.label():
            print(f"jaxlns: warning: {r}: problem: the plan is for {plan.problem!r}, not "
                  f"{problem.label()!r}", file=sys.stderr)
        if bad:
            print(f"jaxlns: warning: {r}: the plan fails `jaxlns check` (drawn dashed, "
                  f"marked INVALID)", file=sys.stderr)
    fig = plot_problem(problem, plans, show_graph=args.graph, invalid=invalid,
                       show_labels=args.labels)
    save_figure(fig, out)
    print(f"wrote {out}")
    return EXIT_OK


def cmd_demo(args) -> int:
    import jaxlns
    from jaxlns.envs import FAMILIES, generate
    from jaxlns.plot import plot_problem, save_figure
    from jaxlns.solve import default_method

    out = _out_path(args.out)
    if out.suffix.lower() != ".png":
        raise BadInput(f"{args.out}: --out: the figure is written as PNG; name it *.png")
    if args.family not in FAMILIES:
        raise BadInput(f"--family: must be one of {', '.join(FAMILIES)}, got {args.family!r}")
    try:
        problem = generate(args.family, seed=args.seed, T=args.T)
    except (ValueError, RuntimeError) as e:
        raise BadInput(f"demo: {e}") from None
    method = default_method()
    print(
        f"demo problem {problem.name}: {problem.n_regions} convex safe regions, T={problem.T} "
        f"waypoints, {problem.dim}-D double integrator with drag"
    )
    print(f"planning with {method}, time limit {args.time_limit:g} s ...")
    plan = jaxlns.solve(problem, method=method, time_limit=args.time_limit, seed=args.seed,
                        progress=_progress_enabled(args))
    print(_summary(plan))
    if plan.regions is not None and plan.status in ("optimal", "feasible"):
        seq = [int(plan.regions[0])]
        for r in plan.regions[1:]:
            if int(r) != seq[-1]:
                seq.append(int(r))
        print(f"region sequence: {' -> '.join(map(str, seq))}")
        report = jaxlns.check_plan(problem, plan)
        print(f"plan check (SPEC §1): {'valid' if report.valid else 'INVALID'}")
    fig = plot_problem(problem, [plan])
    save_figure(fig, out)
    print(f"figure: {out}")
    return EXIT_OK if plan.status in ("optimal", "feasible") else EXIT_NO_PLAN


#: the family-only options of ``jaxlns train`` and their defaults
_FAMILY_TRAIN = {"T": 50, "safety": "segment", "windows": 10, "problems": 16,
                 "expert_time": 2.0}


def _train_outputs(args) -> tuple[Path, Path]:
    """``jaxlns train``'s checkpoint and learning-curve paths, checked (and ``--init``'s)."""
    out = _out_path(args.out)
    curve = _out_path(args.curve, "--curve") if args.curve else out.with_suffix(".png")
    if curve.suffix.lower() != ".png":
        raise BadInput(f"{curve}: --curve: the learning curve is written as PNG; name it *.png")
    if curve.resolve() == out.resolve():
        raise BadInput(f"{args.out}: --out: the learning curve would overwrite the checkpoint "
                       f"(--curve defaults to --out with .png): name the checkpoint *.ckpt or "
                       f"give --curve")
    if args.init and not Path(args.init).exists():
        raise BadInput(f"{args.init}: --init: no such checkpoint")
    return out, curve


def cmd_train(args) -> int:
    from jaxlns.envs import FAMILIES

    if args.map is not None:
        return _train_map(args)
    if args.horizon is not None:
        raise BadInput("--horizon: applies to --map with a map file (jaxlns.map/1)")
    for k, v in _FAMILY_TRAIN.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.episodes is None:
        args.episodes = 32
    if args.family not in FAMILIES:
        raise BadInput(f"--family: must be one of {', '.join(FAMILIES)}, got {args.family!r}")
    if args.steps is None and args.time_limit is None:
        args.time_limit = 600.0
    out, curve = _train_outputs(args)
    if args.windows > args.T - 1:
        raise BadInput(f"--windows: at most T-1 = {args.T - 1} windows, got {args.windows}")
    ray = _ray(args)
    from jaxlns.plot import plot_learning_curves, save_figure
    from jaxlns.rl.common import TrainConfig
    from jaxlns.rl.networks import NetConfig
    from jaxlns.rl.train import train

    try:
        cfg = TrainConfig(algo=args.algo, episodes=args.episodes, lr=args.lr,
                          net=NetConfig(kind=args.net, hidden=args.hidden, layers=args.layers))
    except ValueError as e:
        raise BadInput(f"train: {e}") from None
    limit = (f"{args.steps} iterations" if args.steps is not None else "") + (
        " or " if args.steps is not None and args.time_limit is not None else "") + (
        f"{args.time_limit:g} s" if args.time_limit is not None else "")
    _say(args, f"training {args.algo} on {args.problems} {args.family} problems (T={args.T}, "
         f"{args.safety} safety, {args.windows} windows, {args.episodes} episodes each per "
         f"iteration, {args.seeds} seed(s)) for {limit}; checkpoint {out}")
    res = None
    try:
        res = train(args.family, cfg, T=args.T, safety=args.safety, windows=args.windows,
                    problems=args.problems,
                    steps=args.steps, time_limit=args.time_limit, seed=args.seed,
                    seeds=args.seeds, out=out, init_from=args.init,
                    expert_time=args.expert_time, progress=_progress_enabled(args),
                    checkpoint_every_s=args.checkpoint_every,
                    log=lambda m: _say(args, m), workers=args.workers, ray=ray)
    except KeyboardInterrupt as e:
        kept = out.exists()
        part = getattr(e, "result", None)
        if part is not None:  # the curve so far, beside the checkpoint kept
            save_figure(plot_learning_curves({args.algo: part.curves}, x="time_s",
                                             best=part.best_seed), curve)
        print("jaxlns: interrupted: " + (f"the last checkpoint is kept in {out}" if kept
              else "no checkpoint was written yet")
              + (f", the learning curve so far in {curve}" if part is not None else ""),
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except RuntimeError as e:
        import jax

        if isinstance(e, jax.errors.JaxRuntimeError):  # XLA failed (memory, ...): internal
            raise
        raise BadInput(f"train: {e}") from None
    curves = res.curves
    save_figure(plot_learning_curves({args.algo: curves}, x="time_s", best=res.best_seed),
                curve)
    last = curves[res.best_seed][-5:]
    mean = lambda k: sum(r[k] for r in last) / len(last)  # noqa: E731
    print(f"trained {args.algo}: {res.meta['iterations']} iterations in "
          f"{res.meta['train_time_s']:.0f} s; last iterations (best seed {res.best_seed}): "
          f"reward {mean('reward'):.4g}, valid {mean('valid'):.2f}, median ratio "
          f"{mean('ratio_median'):.3f} -> {out}, learning curve {curve}")
    return EXIT_OK


def _train_map(args) -> int:
    """``jaxlns train --map P.json``: a policy for the queries of one map."""
    from jaxlns.problem import load_problem, read_json

    doc = read_json(args.map, "map or problem file")
    is_map = isinstance(doc, dict) and doc.get("format") == "jaxlns.map/1"
    map_only = ("T",) if is_map else ()  # a map file's T (and horizon) are the policy's own
    for k in (*_FAMILY_TRAIN, "steps"):
        if getattr(args, k) is not None and k not in map_only:
            flag = "--" + k.replace("_", "-")
            raise BadInput(f"{flag}: applies to --family training (a map has its own T, safety "
                           f"mode and queries; --map trains for --time-limit seconds)")
    if args.horizon is not None and not is_map:
        raise BadInput("--horizon: applies to --map with a map file (jaxlns.map/1); a problem "
                       "file has its own dt")
    if args.seeds != 1:
        raise BadInput("--seeds: --map trains one seed")
    limit = 600.0 if args.time_limit is None else args.time_limit
    out, curve = _train_outputs(args)
    if is_map:
        from jaxlns.maps import load_map
        from jaxlns.maps.query import template

        problem = template(load_map(args.map), T=args.T, horizon=args.horizon)
        h = args.horizon if args.horizon is not None else float(
            f"{problem.dt * (problem.T - 1):.4g}")
        _say(args, f"the map's queries: T={problem.T}, horizon {h:g} s (jaxlns map query or "
             f"scen with --T {problem.T} --horizon {h:g} writes queries the policy answers)")
    else:
        problem = load_problem(args.map)
    ray = _ray(args)
    from jaxlns.plot import plot_learning_curves, save_figure
    from jaxlns.rl.common import TrainConfig
    from jaxlns.rl.map_train import train_map
    from jaxlns.rl.networks import NetConfig

    try:
        cfg = TrainConfig(algo=args.algo, episodes=args.episodes or 8, lr=args.lr,
                          net=NetConfig(kind=args.net, hidden=args.hidden, layers=args.layers))
    except ValueError as e:
        raise BadInput(f"train: {e}") from None
    init = None
    if args.init:
        from jaxlns.rl.map_policy import load_map_checkpoint

        pol = load_map_checkpoint(args.init)
        pol.check(problem)
        if pol.cfg.net != cfg.net:
            raise BadInput(f"{args.init}: --init: network {pol.cfg.net} does not match "
                           f"--net/--hidden/--layers ({cfg.net})")
        init = {"params": pol.params, "norm": pol.norm}
    _say(args, f"training {args.algo} on the map of {args.map} ({problem.n_regions} regions, "
         f"T={problem.T}) for {limit:g} s, labelling included; checkpoint {out}")
    try:
        res = train_map(problem, cfg, time_limit=limit, queries=args.queries,
                        label_time=args.label_time, seed=args.seed, out=out, init=init,
                        workers=args.workers, ray=ray, progress=_progress_enabled(args),
                        checkpoint_every_s=args.checkpoint_every, log=lambda m: _say(args, m))
    except KeyboardInterrupt as e:
        part = getattr(e, "result", None)
        if part is not None and part.curves:
            save_figure(plot_learning_curves({args.algo: [part.curves]}, x="time_s"), curve)
        print("jaxlns: interrupted: " + (f"the last checkpoint is kept in {out}" if out.exists()
              else "no checkpoint was written yet")
              + (f", the learning curve so far in {curve}" if part is not None and part.curves
                 else ""), file=sys.stderr)
        return EXIT_INTERRUPTED
    except RuntimeError as e:
        import jax

        if isinstance(e, jax.errors.JaxRuntimeError):  # XLA failed (memory, ...): internal
            raise
        raise BadInput(f"train: {e}") from None
    save_figure(plot_learning_curves({args.algo: [res.curves]}, x="time_s"), curve)
    last = res.curves[-1]
    if is_map:
        h = args.horizon if args.horizon is not None else float(
            f"{problem.dt * (problem.T - 1):.4g}")
        print(f"the policy answers the map's queries of --T {problem.T} --horizon {h:g} "
              f"(jaxlns map query / scen)")
    print(f"trained {args.algo} on the map: {res.meta['labels']} labelled queries "
          f"({res.meta['label_time_s']:.0f} s), {res.meta['iterations']} iterations in "
          f"{res.meta['train_time_s']:.0f} s; last: sampled valid {last['valid']:.2f}, median "
          f"ratio to the labels {last['ratio_median']:.3f} -> {out}, learning curve {curve}")
    return EXIT_OK


def _out_dir(path: str) -> Path:
    """An output directory: an existing one, or one that can be created, writable."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise BadInput(f"{path}: --out: exists and is not a directory")
    if not out.parent.is_dir():
        raise BadInput(f"{path}: --out: directory {str(out.parent)!r} does not exist")
    where = out if out.is_dir() else out.parent
    if not _writable(where):
        raise BadInput(f"{path}: --out: directory {str(where)!r} is not writable")
    return out


def cmd_experiment(args) -> int:
    from jaxlns.experiment import run_report

    out = _out_dir(args.out)
    doc = run_report(out, quick=args.quick, progress=_progress_enabled(args),
                     log=lambda m: _say(args, m), workers=args.workers, ray=_ray(args))
    print(f"wrote {out / 'report.md'} ({len(doc['tables'])} tables, {len(doc['figures'])} "
          f"figures) in {doc['seconds']:.0f} s")
    return EXIT_OK


def cmd_batch(args) -> int:
    import dataclasses

    from jaxlns import batch
    from jaxlns.solve import METHODS, default_method

    method = args.method or default_method()
    if method not in METHODS:
        raise BadInput(f"--method: {method!r} is not available in this build "
                       f"(available: {', '.join(sorted(METHODS))})")
    if args.problems and args.manifest:
        raise BadInput("give problem files or --manifest M.jsonl, not both")
    if not args.problems and not args.manifest:
        raise BadInput("no problems: give problem files or --manifest M.jsonl")
    try:
        options = json.loads(args.options) if args.options else {}
    except ValueError as e:
        raise BadInput(f"--options: not valid JSON ({e})") from None
    if not isinstance(options, dict):
        raise BadInput('--options: must be a JSON object, e.g. \'{"certify": false}\'')
    ray = _ray(args)
    if args.gpus_per_task and ray is None:
        raise BadInput("--gpus-per-task: GPUs are given to Ray tasks; add --ray")
    if args.policy and not Path(args.policy).exists():
        raise BadInput(f"{args.policy}: --policy: no such checkpoint")
    if method == "policy" and not args.policy and not args.manifest:
        raise BadInput("--policy: method 'policy' needs --policy CHECKPOINT")
    out = _out_dir(args.out)
    defaults = batch.Task("", method, args.time_limit, args.seed, None, args.policy, options)
    try:
        entries = batch.read_manifest(args.manifest, defaults) if args.manifest else \
            [dataclasses.replace(defaults, problem=f) for f in args.problems]
    except batch.BatchInputError as e:
        raise BadInput(str(e)) from None
    if not entries:
        raise BadInput(f"{args.manifest}: no problems: the manifest has no lines")
    where = ("a local Ray instance" if args.ray == "" else f"the Ray cluster at {args.ray}") \
        if args.ray is not None else f"{args.workers or 'one per core'} worker process(es)"
    _say(args, f"batch: {len(entries)} problems on {where} -> {out}")
    try:
        rep = batch.run_directory(entries, out, workers=args.workers, ray=ray,
                              retries=args.retries, gpus_per_task=args.gpus_per_task,
                              progress=_progress_enabled(args))
    except batch.BatchInputError as e:
        raise BadInput(str(e)) from None
    except KeyboardInterrupt:
        print(f"jaxlns: interrupted: the finished problems' plans and {batch.SUMMARY} are kept in "
              f"{out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    valid = sum(d["status"] in ("optimal", "feasible") for d in rep.lines)
    print(f"batch: {len(rep.lines)} problems: {rep.solved} solved, {rep.skipped} finished "
          f"earlier, {valid} with a valid plan, {rep.failed} errors -> {out / batch.SUMMARY}")
    return EXIT_OK if rep.all_valid else EXIT_NO_PLAN


def cmd_map(args) -> int:
    return args.map_func(args)


def _floats(flag: str, n: tuple[int, ...]):
    def parse(values: list[str]) -> list[float]:
        try:
            v = [float(s) for s in values]
        except ValueError:
            raise BadInput(f"{flag}: expected numbers, got {' '.join(values)!r}") from None
        if len(v) not in n or not all(math.isfinite(x) for x in v):
            want = " or ".join(str(k) for k in n)
            raise BadInput(f"{flag}: expected {want} finite numbers, got {' '.join(values)!r}")
        return v

    return parse


def cmd_map_import(args) -> int:
    from jaxlns.maps import import_map, save_map

    out = _out_path(args.out)
    origin = _floats("--origin", (2, 3))(args.origin) if args.origin is not None else None
    _say(args, f"importing {args.source} (robot radius {args.robot_radius:g})")
    m = import_map(args.source, robot_radius=args.robot_radius, resolution=args.resolution,
                   origin=origin, coverage=args.coverage, seed=args.seed)
    save_map(m, out)
    s = m.stats
    what = (f"{s['eroded_cells']} of {s['free_cells']} free cells kept" if "eroded_cells" in s
            else f"{100 * s['covered']:.1f}% of the free area covered" if "covered" in s
            else f"{s.get('free_cells', 0)} free cells")
    print(f"wrote {out}: {m.name}, {m.n_regions} regions ({s['method']}), {what}, "
          f"{s['seconds']:.2f} s")
    return EXIT_OK


def cmd_map_query(args) -> int:
    from jaxlns.maps import load_map, query
    from jaxlns.problem import save_problem

    out = _out_path(args.out)
    m = load_map(args.map)
    start = _floats("--start", (m.dim,))(args.start)
    goal = _floats("--goal", (m.dim,))(args.goal)
    p = query(m, start, goal, T=args.T, horizon=args.horizon, v_max=args.v_max,
              u_max=args.u_max, safety=args.safety, name=args.name)
    save_problem(p, out)
    print(f"wrote {out}: {p.name}, {p.n_regions} regions, T={p.T}, horizon "
          f"{p.dt * (p.T - 1):.4g} s, shortest route {p.extra['route']['regions']} regions, "
          f"length {p.extra['route']['length']:.4g}")
    return EXIT_OK


def cmd_map_scen(args) -> int:
    from jaxlns.maps import load_map, read_scen, scen_problems
    from jaxlns.problem import save_problem

    out = _out_dir(args.out)
    m = load_map(args.map)
    scen = read_scen(args.scen)
    out.mkdir(exist_ok=True)
    written, skipped = 0, 0
    # every problem is built (and checked) before any is written: bad input writes nothing
    problems = list(scen_problems(m, scen, count=args.count, T=args.T,
                                  skip_blocked=args.skip_blocked, horizon=args.horizon,
                                  v_max=args.v_max, u_max=args.u_max))
    for _, p in problems:
        if p is None:
            skipped += 1
            continue
        save_problem(p, out / f"{p.name}.json")
        written += 1
    print(f"wrote {written} problems to {out}" + (f" ({skipped} scenarios skipped: start or "
          f"goal outside the free space)" if skipped else ""))
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="jaxlns",
        description="Plan robot trajectories through a union of convex safe regions (MIQP), "
        "fast: batched fixed-assignment QPs in JAX, large neighbourhood search, MIQP "
        "certification. Files follow jaxlns.problem/1 and jaxlns.result/1.",
        epilog="Exit codes: 0 success, 1 no valid plan (check: invalid plan), 2 bad input, "
        "3 internal error, 130 interrupted.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    g = sub.add_parser("generate", help="write a seeded random problem",
                       description="Write a seeded problem of one family (same family, seed "
                       "and T give the same file, byte for byte).")
    g.add_argument("--family", required=True, help="simple (3-4 regions, one route), average "
                   "(6-10 regions, several routes), hard (12-30 regions, narrow passages), or "
                   "3-D: building3d (storeys, rooms, doors, shafts) or forest3d (trunks and "
                   "branches), 12-30 box regions each")
    g.add_argument("--seed", required=True, type=_int("--seed", 0), help="random seed (>= 0)")
    g.add_argument("--T", type=_int("--T", 2), default=100, help="number of waypoints "
                   "(default 100; the generated families need T >= 5)")
    g.add_argument("--safety", choices=("segment", "waypoint"), default="segment",
                   help="segment: every segment in one region (default); waypoint: the "
                   "report's eq. 7, waypoints only")
    g.add_argument("--out", required=True, help="problem file to write (JSON)")
    g.set_defaults(func=cmd_generate)

    s = sub.add_parser("solve", help="plan on a problem file",
                       description="Solve a problem file and write a jaxlns.result/1 plan. "
                       "Exit 0 with a valid plan, 1 when none was found, 2 on bad input, 130 "
                       "when interrupted (the incumbent is written).")
    s.add_argument("problem", help="problem file (jaxlns.problem/1)")
    s.add_argument("--method", default=None, help="planning method: batched-lns (the default: "
                   "batched JAX QPs, neighbourhood search, then MIQP certification), miqp "
                   "(full MIQP, SCIP or Gurobi, with a proven lower bound), qp (the QP of one "
                   "fixed assignment, --regions or the shortest graph path), random-lns and "
                   "gar-lns (the report's Algorithms 1-2), policy (a trained policy's "
                   "proposals refined by batched-lns; needs --policy), bnb (branch-and-bound "
                   "over the regions of each entry, nodes bounded by batched QPs: a proof of "
                   "optimality, or the gap)")
    s.add_argument("--time-limit", type=_positive_float("--time-limit"), default=60.0,
                   help="wall-clock limit in seconds (default 60)")
    s.add_argument("--seed", type=_int("--seed", 0), default=0, help="random seed (default 0)")
    s.add_argument("--regions", type=_regions, default=None, help="an assignment, comma "
                   "separated region indices (T-1 for segment safety, T for waypoint): the QP's "
                   "assignment, or a warm start for the other methods")
    s.add_argument("--route", type=_route, default=None, metavar="R0,R1,...",
                   help="batched-lns: plan along this region route only, comma-separated "
                   "region indices from a region holding the start to one holding the goal "
                   "(each overlapping the next); only the switch times are searched")
    s.add_argument("--policy", default=None, help="policy checkpoint written by `jaxlns "
                   "train` (method policy: the policy proposes region sequences, batched-lns "
                   "refines and certifies the best)")
    s.add_argument("--quiet", action="store_true", help="no progress output")
    s.add_argument("--out", required=True, help="plan file to write (JSON)")
    s.set_defaults(func=cmd_solve)

    c = sub.add_parser("check", help="check a plan against SPEC §1",
                       description="Exit 0 when the plan is valid (dynamics, boundary states, "
                       "bounds, regions, stated objective, within SPEC §1 tolerances), else 1.")
    c.add_argument("problem", help="problem file")
    c.add_argument("result", help="plan file")
    c.set_defaults(func=cmd_check)

    b = sub.add_parser("bound", help="a sound lower bound on a problem's optimum",
                       description="A lower bound on the MIQP optimum that is sound whatever "
                       "the solver's accuracy: the convex relaxation on the time-expanded region "
                       "graph (each entry's regions convexified, joined by flows), solved by "
                       "Clarabel and evaluated as its exact Lagrangian dual, never below the "
                       "closed-form minimum energy. Writes jaxlns.bound/1 with --out. Exit 0, "
                       "2 on bad input.")
    b.add_argument("problem", help="problem file (jaxlns.problem/1)")
    b.add_argument("--time-limit", type=_positive_float("--time-limit"), default=300.0,
                   help="seconds for the relaxation (default 300); a relaxation expected to "
                   "take longer is not started and the bound is the minimum energy alone "
                   "(status 'too large')")
    b.add_argument("--out", default=None, help="bound file to write (JSON, jaxlns.bound/1)")
    b.add_argument("--quiet", action="store_true", help="no progress output")
    b.set_defaults(func=cmd_bound)

    k = sub.add_parser("compile", help="compile the batched solver for problems' shapes",
                       description="Compile the batched QP solver for each problem's shape "
                       "into the persistent cache, in the foreground. A later `jaxlns solve` "
                       "of that shape (or of any problem with the same T, region count, most "
                       "facets per region and safety mode) then runs on it from 7 s of time "
                       "limit up; without this, a solve under 20 s on a new shape evaluates "
                       "with Clarabel and leaves the compilation to a background process. Exit 0 "
                       "when every shape is compiled, 2 on bad input.")
    k.add_argument("problems", nargs="+", help="problem files")
    k.add_argument("--batch", type=_int("--batch", 1), default=64,
                   help="candidates per batched call (default 64, batched-lns's)")
    k.set_defaults(func=cmd_compile)

    pl = sub.add_parser("plot", help="draw a problem and plans as PNG",
                        description="Draw the regions, obstacles (polygons, or a map's grid), "
                        "region graph, start/goal and any number of plans; above 40 regions the "
                        "region numbers and the graph are left out unless asked for. A plan that "
                        "fails `jaxlns check` is drawn dashed and marked INVALID, with a warning "
                        "on stderr; a plan of another problem gets a warning too. Exit 0 when "
                        "the figure is written, 2 on bad input.")
    pl.add_argument("problem", help="problem file")
    pl.add_argument("results", nargs="*", help="plan files to draw")
    pl.add_argument("--graph", dest="graph", action="store_true", default=None,
                    help="draw the region graph (default: up to 40 regions and 60 edges)")
    pl.add_argument("--no-graph", dest="graph", action="store_false",
                    help="leave out the region graph")
    pl.add_argument("--labels", dest="labels", action="store_true", default=None,
                    help="number the regions (default: up to 40 regions)")
    pl.add_argument("--no-labels", dest="labels", action="store_false",
                    help="leave out the region numbers")
    pl.add_argument("--out", required=True, help="figure to write (.png)")
    pl.set_defaults(func=cmd_plot)

    t = sub.add_parser("train", help="train a region-sequence policy (REINFORCE, PPO, TRPO, "
                       "imitation)",
                       description="Train a policy that proposes region sequences for problems "
                       "of one family (the report's §3.5-3.7) on generated training problems "
                       "(seeds from 100000 on, so smaller seeds stay unseen), or (--map) for "
                       "the start/goal queries of one map (labelled by batched-lns). Writes a "
                       "checkpoint (for `jaxlns solve --method policy --policy CKPT`) every "
                       "--checkpoint-every seconds and at the end, and a learning-curve PNG. "
                       "Training stops after --steps iterations or --time-limit seconds, "
                       "whichever comes first; set-up (generating the problems, imitation's "
                       "experts, compilation) counts towards the limit, and the first "
                       "compiled chunk of iterations always runs, so a limit shorter than the "
                       "set-up is overrun. Exit 0 with a checkpoint, 2 on bad input, 130 on "
                       "Ctrl-C (the last checkpoint and the curve so far are kept).")
    what = t.add_mutually_exclusive_group(required=True)
    what.add_argument("--family", help="a generate family (simple, average, hard, building3d, "
                      "forest3d): a policy for the problems of "
                      "one family (the window MDP)")
    what.add_argument("--map", metavar="MAP.json", help="a policy for one map: a map file "
                      "(jaxlns.map/1, from jaxlns map import; T and the horizon from its long "
                      "queries unless --T/--horizon give them), or a problem file whose x0/xf "
                      "are ignored (regions, dynamics, T, bounds, safety); it answers new "
                      "start/goal queries of that map of its T and dt (the route MDP)")
    t.add_argument("--algo", default="ppo", choices=("reinforce", "ppo", "trpo", "imitation"),
                   help="learner (default ppo); imitation clones batched-lns plans of the "
                   "training problems; with --map the other learners start from imitation "
                   "(half the training time)")
    t.add_argument("--steps", type=_int("--steps", 1), default=None,
                   help="training iterations (each: every problem x --episodes episodes; "
                   "--family only)")
    t.add_argument("--time-limit", type=_positive_float("--time-limit"), default=None,
                   help="seconds of training, set-up included (default 600 when --steps is "
                   "not given; with --map labelling included)")
    t.add_argument("--T", type=_int("--T", 5), default=None, help="waypoints of the training "
                   "problems (default 50; the generated families need T >= 5); with --map "
                   "MAP.json the queries' T")
    t.add_argument("--horizon", type=_positive_float("--horizon"), default=None,
                   help="--map MAP.json: the queries' horizon in seconds (default: 3 x the "
                   "95th percentile route length / v_max)")
    t.add_argument("--safety", choices=("segment", "waypoint"), default=None,
                   help="safety mode of the training problems (SPEC §1; default segment): a "
                   "policy plans problems of its own mode only (--family only)")
    t.add_argument("--windows", type=_int("--windows", 1), default=None,
                   help="windows (decisions) per episode (default 10; --family only)")
    t.add_argument("--problems", type=_int("--problems", 1), default=None,
                   help="training problems (default 16; --family only)")
    t.add_argument("--queries", type=_int("--queries", 1), default=4000,
                   help="--map: at most this many training queries (rest-to-rest start/goal "
                   "pairs drawn uniformly over the regions) are labelled by batched-lns, for "
                   "at most 60%% of the time limit (default 4000)")
    t.add_argument("--label-time", type=_positive_float("--label-time"), default=None,
                   help="--map: batched-lns seconds per training query at most (default: the "
                   "first 8 queries at 2 s, the rest at 4 times their median time to their "
                   "final objective, at least 0.25 s)")
    t.add_argument("--episodes", type=_int("--episodes", 1), default=None,
                   help="episodes per problem (query) and iteration (default 32; 8 with --map)")
    t.add_argument("--net", choices=("gnn", "mlp"), default="gnn", help="gnn: message "
                   "passing over the region graph, any region count (default); mlp: flat")
    t.add_argument("--hidden", type=_int("--hidden", 1), default=32, help="hidden width "
                   "(default 32)")
    t.add_argument("--layers", type=_int("--layers", 1), default=2, help="layers (default 2)")
    t.add_argument("--lr", type=_positive_float("--lr"), default=3e-4,
                   help="learning rate (default 3e-4)")
    t.add_argument("--seed", type=_int("--seed", 0), default=0, help="random seed (default 0)")
    t.add_argument("--seeds", type=_int("--seeds", 1), default=1, help="train this many seeds "
                   "at once (vmapped); the checkpoint keeps the best (default 1)")
    t.add_argument("--init", default=None, help="start from this checkpoint's parameters "
                   "(e.g. an imitation policy, then PPO)")
    t.add_argument("--expert-time", type=_positive_float("--expert-time"), default=None,
                   help="imitation: batched-lns seconds per training problem (default 2; "
                   "--family only)")
    _add_pool_options(t, "imitation's batched-lns experts (--map: the labels)", 1)
    t.add_argument("--checkpoint-every", type=_positive_float("--checkpoint-every"),
                   default=30.0, help="seconds between checkpoints (default 30)")
    t.add_argument("--curve", default=None, help="learning-curve PNG (default: --out with .png)")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.add_argument("--out", required=True, help="checkpoint file to write")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("experiment", help="rerun the report's experiments (tables, figures)",
                       description="Rerun the report's §4 experiments: Tables 1-2 (GAR LNS, "
                       "MIQP, TRPO, PPO on the average and simple environments) with "
                       "random-lns, batched-lns and the policy method beside them, and Figures "
                       "1, 2, 4-6, into a directory (report.md, report.json, PNGs). The full "
                       "run (T=100, MIQP 300 s, TRPO(300), PPO(500), PPO(1000)) states its "
                       "expected time first; --quick shrinks every budget (<= 5 min). Exit 0 when "
                       "the report is written, 2 on bad input, 130 when interrupted.")
    e.add_argument("name", choices=("report",), help="which experiment (report)")
    e.add_argument("--quick", action="store_true", help="small budgets (T=30, short limits)")
    _add_pool_options(e, "the four method solves of each environment", 1,
                      note=", one after another; side by side they share the cores their "
                      "runtimes are measured on")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.add_argument("--out", required=True, help="directory to write (created if missing)")
    e.set_defaults(func=cmd_experiment)

    bt = sub.add_parser("batch", help="solve many problems, on a process pool or a Ray "
                        "cluster",
                        description="Solve many problems into a folder: DIR/<problem "
                        "label>.result.json per problem (jaxlns.result/1) and DIR/summary.jsonl "
                        "(one line per problem: problem, input, file, method, status, "
                        "objective, lower_bound, runtime_s, error, skipped). Each solve runs "
                        "in a worker process (--workers) or as a Ray task (--ray). Running the "
                        "same command again skips the problems with a complete plan for the "
                        "same method and solves the others; a worker that dies has its task "
                        "run again; a problem that is bad input or whose solve raises is "
                        "recorded with its error and the batch goes on. Exit 0 when every "
                        "problem has a valid plan, 1 when some has none, 2 on bad input for "
                        "the whole batch, 130 when interrupted (what is finished is kept).")
    bt.add_argument("problems", nargs="*", help="problem files (or --manifest)")
    bt.add_argument("--manifest", default=None, help="a JSON-lines file, one problem per line: "
                    '{"problem": "P.json", "method": ..., "time_limit": ..., "seed": ..., '
                    '"regions": [...], "policy": ..., "options": {...}} (paths relative to '
                    "the manifest's folder; what a line leaves out comes from the options "
                    "here)")
    bt.add_argument("--method", default=None, help="planning method (default batched-lns; "
                    "see `jaxlns solve --help`)")
    bt.add_argument("--time-limit", type=_positive_float("--time-limit"), default=60.0,
                    help="seconds per problem (default 60)")
    bt.add_argument("--seed", type=_int("--seed", 0), default=0, help="random seed of every "
                    "solve (default 0)")
    bt.add_argument("--policy", default=None, help="policy checkpoint for --method policy")
    bt.add_argument("--options", default=None, help="the method's options as a JSON object, "
                    "for every problem, e.g. '{\"certify\": false}'")
    _add_pool_options(bt, "the solves", None)
    bt.add_argument("--gpus-per-task", type=_positive_float("--gpus-per-task"), default=0.0,
                    help="with --ray: GPUs each task asks for (a fraction shares one)")
    bt.add_argument("--retries", type=_int("--retries", 0), default=2,
                    help="re-runs of a task whose worker process died (default 2)")
    bt.add_argument("--quiet", action="store_true", help="no progress output")
    bt.add_argument("--out", required=True, help="directory to write (created if missing)")
    bt.set_defaults(func=cmd_batch)

    mp = sub.add_parser("map", help="import a map (ROS, Moving AI, image, obstacles) and write "
                        "start/goal problems on it",
                        description="Maps: `jaxlns map import` decomposes a map's free space "
                        "into safe regions (jaxlns.map/1); `jaxlns map query` and `jaxlns map "
                        "scen` write problems (jaxlns.problem/1) on it. Exit 0 on success, 2 on "
                        "bad input (one line naming the file and the field; nothing written).")
    msub = mp.add_subparsers(dest="map_command", metavar="SUBCOMMAND", parser_class=_Parser)
    msub.required = True
    mi = msub.add_parser("import", help="decompose a map into safe regions",
                         description="Read a map and cover its free space, eroded by the "
                         "robot radius, with overlapping convex safe regions: axis-aligned "
                         "boxes for grids (every free cell in a box, boxes overlapping where "
                         "the cells allow) and 3-D obstacle boxes, IRIS regions for 2-D "
                         "obstacle polygons. SOURCE: a ROS map_server YAML (its image beside "
                         "it; resolution, origin and yaw, negate, thresholds and mode as nav2 "
                         "reads them; unknown cells are not free), a Moving AI .map, a "
                         ".png/.pgm image, a .npy occupancy array (True or 1 = occupied), or a "
                         "JSON obstacle list {\"format\": \"jaxlns.obstacles/1\", \"bounds\": "
                         "[[lo...], [hi...]], \"polygons\": [...] or \"boxes\": [...]}.")
    mi.add_argument("source", help="map file (.yaml, .map, .png, .pgm, .npy, .json)")
    mi.add_argument("--robot-radius", type=float, default=0.0, help="erode the free space by "
                    "a disk (ball) of this radius, in map units (default 0): the robot's "
                    "centre anywhere in a region keeps it clear of every obstacle")
    mi.add_argument("--resolution", type=_positive_float("--resolution"), default=None,
                    help="images and .npy: map units per cell (default 1)")
    mi.add_argument("--origin", nargs="+", default=None, metavar="X Y [YAW]",
                    help="images and .npy: world position of the lower-left cell's corner and "
                    "the map's yaw (default 0 0 0)")
    mi.add_argument("--coverage", type=_positive_float("--coverage"), default=0.99,
                    help="polygon maps: share of the free area (sampled) the IRIS regions "
                    "must cover (default 0.99)")
    mi.add_argument("--seed", type=_int("--seed", 0), default=0, help="polygon maps: seed of "
                    "the sample points (default 0)")
    mi.add_argument("--quiet", action="store_true", help="no progress output")
    mi.add_argument("--out", required=True, help="map file to write (jaxlns.map/1)")
    mi.set_defaults(func=cmd_map, map_func=cmd_map_import)

    def _query_options(q, horizon: str):
        q.add_argument("--horizon", type=_positive_float("--horizon"), default=None,
                       help=f"seconds from start to goal{horizon} (default: 3 x the shortest "
                       "route's length / v_max)")
        q.add_argument("--T", type=_int("--T", 2), default=None, help="waypoints (default: "
                       "3 per region of the shortest route + 10, rounded up to one of 20, 32, "
                       "48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)")
        q.add_argument("--v-max", type=_positive_float("--v-max"), default=1.0,
                       help="speed bound, map units per second (default 1)")
        q.add_argument("--u-max", type=_positive_float("--u-max"), default=None,
                       help="control bound (default none)")

    mq = msub.add_parser("query", help="write the problem of one start/goal query",
                         description="Write the jaxlns.problem/1 problem of moving from START "
                         "to GOAL at rest on the map: its regions, the double integrator with "
                         "drag 0.1 of its dimension, the horizon 3 x route length / v_max and "
                         "T from the shortest route unless given, and the map's grid or "
                         "obstacles for figures. A start or goal in an obstacle (or within the "
                         "robot radius of one) is bad input.")
    mq.add_argument("map", help="map file (jaxlns.map/1)")
    mq.add_argument("--start", nargs="+", required=True, metavar="X", help="start point "
                    "(2 or 3 coordinates)")
    mq.add_argument("--goal", nargs="+", required=True, metavar="X", help="goal point")
    mq.add_argument("--safety", choices=("segment", "waypoint"), default="segment",
                    help="safety mode (default segment)")
    mq.add_argument("--name", default=None, help="problem name (default <map>-query)")
    _query_options(mq, "")
    mq.add_argument("--out", required=True, help="problem file to write")
    mq.set_defaults(func=cmd_map, map_func=cmd_map_query)

    ms = msub.add_parser("scen", help="write one problem per Moving AI scenario",
                         description="Write DIR/<map>-<line>.json, one jaxlns.problem/1 per "
                         "scenario of a Moving AI .scen file (line: 1 for the first scenario), "
                         "from the centre of its start cell to the centre of its goal cell; "
                         "each problem keeps the scenario (and its optimal octile length) in "
                         "its field 'scen'.")
    ms.add_argument("map", help="map file (jaxlns.map/1) of the scenarios' map")
    ms.add_argument("scen", help="Moving AI scenario file (.scen)")
    ms.add_argument("--count", type=_int("--count", 1), default=None,
                    help="the first N scenarios only")
    ms.add_argument("--skip-blocked", action="store_true", help="skip scenarios whose start "
                    "or goal lies outside the eroded free space (default: bad input)")
    _query_options(ms, " of every problem")
    ms.add_argument("--out", required=True, help="directory to write (created if missing)")
    ms.set_defaults(func=cmd_map, map_func=cmd_map_scen)

    d = sub.add_parser("demo", help="plan on a built-in problem and draw it",
                       description="Generate the built-in demo problem (average family, or "
                       "--family), plan on it with the default method, print the result and "
                       "write a figure (a 3-D family: two views side by side). Exit 0 with a "
                       "valid plan, 1 when none was found, 2 on bad input.")
    d.add_argument("--family", default="average", help="family of the problem (default "
                   "average; any of generate's, e.g. building3d)")
    d.add_argument("--seed", type=_int("--seed", 0), default=0, help="problem seed (default 0)")
    d.add_argument("--T", type=_int("--T", 5), default=50, help="waypoints (default 50, at "
                   "least 5)")
    d.add_argument("--time-limit", type=_positive_float("--time-limit"), default=30.0,
                   help="seconds (default 30)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.add_argument("--out", default="jaxlns-demo.png", help="figure (default jaxlns-demo.png)")
    d.set_defaults(func=cmd_demo)
    return p


def _unraisable(frame) -> bool:
    """True when ``frame`` runs where Python ignores exceptions ("Exception ignored in"): a gc
    callback (JAX registers one) or a ``__del__``. A KeyboardInterrupt raised there is lost."""
    import gc

    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _on_interrupt(signum, frame):
    """SIGINT/SIGTERM end a run like Ctrl-C: KeyboardInterrupt, which the solvers turn into
    their incumbent. Never raised inside a gc callback or ``__del__`` (it would be swallowed
    and the run would go on to its time limit): re-delivered 50 ms later instead."""
    if _unraisable(frame):
        import threading

        # a real signal again, 50 ms later (it also wakes a blocking sleep)
        threading.Timer(0.05, os.kill, args=(os.getpid(), signum)).start()
        return
    raise KeyboardInterrupt


#: set by :func:`entry` (the ``jaxlns`` command): the process ends with its command
_EXITS_AFTER_COMMAND = False


def _compilation_cache() -> None:
    """JAX's persistent compilation cache: a second run of the same shape does not compile
    (``jaxlns batch``'s workers share it)."""
    from jaxlns.batch import compilation_cache_env

    for k, v in compilation_cache_env().items():
        os.environ.setdefault(k, v)


def _one_line(msg: str) -> str:
    """A message as exactly one line: a file name or argument may hold a line break."""
    return msg.replace("\r", "\\r").replace("\n", "\\n")


def main(argv: list[str] | None = None) -> int:
    import signal

    from jaxlns.options import OptionError
    from jaxlns.problem import ProblemError

    _compilation_cache()
    try:
        signal.signal(signal.SIGTERM, _on_interrupt)  # SIGTERM ends a run like Ctrl-C
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _on_interrupt)
    except ValueError:  # not the main thread (e.g. called from a worker)
        pass
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if _EXITS_AFTER_COMMAND and args.func in (cmd_solve, cmd_demo):
            from jaxlns.qp import compile_cache

            # one solve, then the process ends: a compilation it cannot finish is lost
            # (train and experiment solve many times in one process and compile as the API)
            compile_cache.EXITS_AFTER_SOLVE = True
        return args.func(args)
    except (BadInput, ProblemError, OptionError) as e:  # OptionError: a method's bad option
        print(f"jaxlns: error: {_one_line(str(e))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("jaxlns: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as e:  # --help
        return int(e.code or 0)
    except Exception as e:
        if os.environ.get("JAXLNS_DEBUG"):
            raise
        print(f"jaxlns: internal error: {type(e).__name__}: {_one_line(str(e))[:300]}",
              file=sys.stderr)
        return EXIT_INTERNAL


def entry() -> None:
    global _EXITS_AFTER_COMMAND
    _EXITS_AFTER_COMMAND = True
    code = main()
    # leave at once: a background JAX compilation (batched-lns starts one) must not hold the
    # process after the plan is written
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()

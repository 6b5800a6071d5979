"""``jaxlns train``: a policy for a problem family (``--family``) or for one map (``--map``)."""

from __future__ import annotations

import sys
from pathlib import Path

from jaxlns.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_OK,
    BadInput,
    add_pool_options,
    integer,
    out_path,
    positive_float,
    progress_enabled,
    ray_arg,
    say,
)
from jaxlns.maps import load_map
from jaxlns.maps.query import template
from jaxlns.problem import load_problem, read_json

#: the family-only options of ``jaxlns train`` and their defaults
_FAMILY_TRAIN = {"T": 50, "safety": "segment", "windows": 10, "problems": 16,
                 "expert_time": 2.0}


def _train_outputs(args) -> tuple[Path, Path]:
    """``jaxlns train``'s checkpoint and learning-curve paths, checked (and ``--init``'s)."""
    out = out_path(args.out)
    curve = out_path(args.curve, "--curve") if args.curve else out.with_suffix(".png")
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
    ray = ray_arg(args)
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
    say(args, f"training {args.algo} on {args.problems} {args.family} problems (T={args.T}, "
         f"{args.safety} safety, {args.windows} windows, {args.episodes} episodes each per "
         f"iteration, {args.seeds} seed(s)) for {limit}; checkpoint {out}")
    res = None
    try:
        res = train(args.family, cfg, T=args.T, safety=args.safety, windows=args.windows,
                    problems=args.problems,
                    steps=args.steps, time_limit=args.time_limit, seed=args.seed,
                    seeds=args.seeds, out=out, init_from=args.init,
                    expert_time=args.expert_time, progress=progress_enabled(args),
                    checkpoint_every_s=args.checkpoint_every,
                    log=lambda m: say(args, m), workers=args.workers, ray=ray)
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
        problem = template(load_map(args.map), T=args.T, horizon=args.horizon)
        h = args.horizon if args.horizon is not None else float(
            f"{problem.dt * (problem.T - 1):.4g}")
        say(args, f"the map's queries: T={problem.T}, horizon {h:g} s (jaxlns map query or "
             f"scen with --T {problem.T} --horizon {h:g} writes queries the policy answers)")
    else:
        problem = load_problem(args.map)
    ray = ray_arg(args)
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
        from jaxlns.rl.map_checkpoint import load_map_checkpoint

        pol = load_map_checkpoint(args.init)
        pol.check(problem)
        if pol.cfg.net != cfg.net:
            raise BadInput(f"{args.init}: --init: network {pol.cfg.net} does not match "
                           f"--net/--hidden/--layers ({cfg.net})")
        init = {"params": pol.params, "norm": pol.norm}
    say(args, f"training {args.algo} on the map of {args.map} ({problem.n_regions} regions, "
         f"T={problem.T}) for {limit:g} s, labelling included; checkpoint {out}")
    try:
        res = train_map(problem, cfg, time_limit=limit, queries=args.queries,
                        label_time=args.label_time, seed=args.seed, out=out, init=init,
                        workers=args.workers, ray=ray, progress=progress_enabled(args),
                        checkpoint_every_s=args.checkpoint_every, log=lambda m: say(args, m))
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


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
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
    t.add_argument("--steps", type=integer("--steps", 1), default=None,
                   help="training iterations (each: every problem x --episodes episodes; "
                   "--family only)")
    t.add_argument("--time-limit", type=positive_float("--time-limit"), default=None,
                   help="seconds of training, set-up included (default 600 when --steps is "
                   "not given; with --map labelling included)")
    t.add_argument("--T", type=integer("--T", 5), default=None, help="waypoints of the training "
                   "problems (default 50; the generated families need T >= 5); with --map "
                   "MAP.json the queries' T")
    t.add_argument("--horizon", type=positive_float("--horizon"), default=None,
                   help="--map MAP.json: the queries' horizon in seconds (default: 3 x the "
                   "95th percentile route length / v_max)")
    t.add_argument("--safety", choices=("segment", "waypoint"), default=None,
                   help="safety mode of the training problems (SPEC §1; default segment): a "
                   "policy plans problems of its own mode only (--family only)")
    t.add_argument("--windows", type=integer("--windows", 1), default=None,
                   help="windows (decisions) per episode (default 10; --family only)")
    t.add_argument("--problems", type=integer("--problems", 1), default=None,
                   help="training problems (default 16; --family only)")
    t.add_argument("--queries", type=integer("--queries", 1), default=4000,
                   help="--map: at most this many training queries (rest-to-rest start/goal "
                   "pairs drawn uniformly over the regions) are labelled by batched-lns, for "
                   "at most 60%% of the time limit (default 4000)")
    t.add_argument("--label-time", type=positive_float("--label-time"), default=None,
                   help="--map: batched-lns seconds per training query at most (default: the "
                   "first 8 queries at 2 s, the rest at 4 times their median time to their "
                   "final objective, at least 0.25 s)")
    t.add_argument("--episodes", type=integer("--episodes", 1), default=None,
                   help="episodes per problem (query) and iteration (default 32; 8 with --map)")
    t.add_argument("--net", choices=("gnn", "mlp"), default="gnn", help="gnn: message "
                   "passing over the region graph, any region count (default); mlp: flat")
    t.add_argument("--hidden", type=integer("--hidden", 1), default=32, help="hidden width "
                   "(default 32)")
    t.add_argument("--layers", type=integer("--layers", 1), default=2, help="layers (default 2)")
    t.add_argument("--lr", type=positive_float("--lr"), default=3e-4,
                   help="learning rate (default 3e-4)")
    t.add_argument("--seed", type=integer("--seed", 0), default=0, help="random seed (default 0)")
    t.add_argument("--seeds", type=integer("--seeds", 1), default=1, help="train this many seeds "
                   "at once (vmapped); the checkpoint keeps the best (default 1)")
    t.add_argument("--init", default=None, help="start from this checkpoint's parameters "
                   "(e.g. an imitation policy, then PPO)")
    t.add_argument("--expert-time", type=positive_float("--expert-time"), default=None,
                   help="imitation: batched-lns seconds per training problem (default 2; "
                   "--family only)")
    add_pool_options(t, "imitation's batched-lns experts (--map: the labels)", 1)
    t.add_argument("--checkpoint-every", type=positive_float("--checkpoint-every"),
                   default=30.0, help="seconds between checkpoints (default 30)")
    t.add_argument("--curve", default=None, help="learning-curve PNG (default: --out with .png)")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.add_argument("--out", required=True, help="checkpoint file to write")
    t.set_defaults(func=cmd_train)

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
    from jaxlns.rl.learning import TrainConfig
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
    from jaxlns.rl.learning import TrainConfig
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
    """The commands' parsers, their options beside their handler: ``train`` (``--family`` or
    ``--map``, as the contract has it) and its two kinds apart, ``train-family FAMILY`` and
    ``train-map MAP.json``, each with its own options."""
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
    _options(t, None)
    t.set_defaults(func=cmd_train)
    f = sub.add_parser("train-family", help="train a policy for a problem family (jaxlns train "
                       "--family)", description="Train a policy that proposes region sequences "
                       "for problems of one generated family (the report's §3.5-3.7, the window "
                       "MDP), as `jaxlns train --family FAMILY` does, with its options alone. "
                       + _TAIL)
    f.add_argument("family", metavar="FAMILY", help="a generate family (simple, average, hard, "
                   "building3d, forest3d)")
    _options(f, "family")
    f.set_defaults(func=cmd_train, map=None)
    m = sub.add_parser("train-map", help="train a policy for one map's start/goal queries "
                       "(jaxlns train --map)", description="Train a policy that answers new "
                       "start/goal queries of one map (the route MDP, labelled by batched-lns), "
                       "as `jaxlns train --map MAP.json` does, with its options alone. " + _TAIL)
    m.add_argument("map", metavar="MAP.json", help="a map file (jaxlns.map/1, from jaxlns map "
                   "import; T and the horizon from its long queries unless --T/--horizon give "
                   "them), or a problem file whose x0/xf are ignored (regions, dynamics, T, "
                   "bounds, safety)")
    _options(m, "map")
    m.set_defaults(func=cmd_train, family=None)


#: what both kinds' descriptions end with
_TAIL = ("Writes a checkpoint (for `jaxlns solve --method policy --policy CKPT`) every "
         "--checkpoint-every seconds and at the end, and a learning-curve PNG. Exit 0 with a "
         "checkpoint, 2 on bad input, 130 on Ctrl-C (the last checkpoint and the curve so far "
         "are kept).")
#: the options of one kind of policy only (the others are both kinds')
_SCOPE = {"--steps": "family", "--horizon": "map", "--safety": "family",
          "--windows": "family", "--problems": "family", "--queries": "map",
          "--label-time": "map", "--expert-time": "family"}
def _options(t, kind: str | None) -> None:
    """The options of ``jaxlns train`` (``kind`` None: all of them, with the notes that say
    which kind each is for) or of ``train-family`` / ``train-map`` (``kind``: theirs alone,
    with their own help text where ``train``'s speaks of both)."""

    def add(name, family=None, map=None, **kw):  # noqa: A002 (the kinds' own help texts)
        if kind is not None:
            if _SCOPE.get(name, kind) != kind:  # the other kind's: its default, for cmd_train
                t.set_defaults(**{name.lstrip("-").replace("-", "_"): kw.get("default")})
                return
            kw["help"] = {"family": family, "map": map}[kind] or kw["help"]
        t.add_argument(name, **kw)

    add("--algo", default="ppo", choices=("reinforce", "ppo", "trpo", "imitation"),
        help="learner (default ppo); imitation clones batched-lns plans of the "
        "training problems; with --map the other learners start from imitation "
        "(half the training time)",
        family="learner (default ppo); imitation clones batched-lns plans of the training problems",
        map="learner (default ppo); imitation clones the batched-lns labels, the others start from"
            " imitation (half the training time)")
    add("--steps", type=integer("--steps", 1), default=None,
        help="training iterations (each: every problem x --episodes episodes; "
        "--family only)",
        family="training iterations (each: every problem x --episodes episodes)")
    add("--time-limit", type=positive_float("--time-limit"), default=None,
        help="seconds of training, set-up included (default 600 when --steps is "
        "not given; with --map labelling included)",
        family="seconds of training, set-up included (default 600 when --steps is not given)",
        map="seconds of training, set-up and labelling included (default 600)")
    add("--T", type=integer("--T", 5), default=None, help="waypoints of the training "
        "problems (default 50; the generated families need T >= 5); with --map "
        "MAP.json the queries' T",
        family="waypoints of the training problems (default 50; the generated families need T >= "
               "5)",
        map="waypoints of the queries (default: a map file's from its long queries, a problem "
            "file's own)")
    add("--horizon", type=positive_float("--horizon"), default=None,
        help="--map MAP.json: the queries' horizon in seconds (default: 3 x the "
        "95th percentile route length / v_max)",
        map="the queries' horizon in seconds (default: 3 x the 95th percentile route length / "
            "v_max)")
    add("--safety", choices=("segment", "waypoint"), default=None,
        help="safety mode of the training problems (SPEC §1; default segment): a "
        "policy plans problems of its own mode only (--family only)",
        family="safety mode of the training problems (SPEC §1; default segment): a policy plans "
               "problems of its own mode only")
    add("--windows", type=integer("--windows", 1), default=None,
        help="windows (decisions) per episode (default 10; --family only)",
        family="windows (decisions) per episode (default 10)")
    add("--problems", type=integer("--problems", 1), default=None,
        help="training problems (default 16; --family only)",
        family="training problems (default 16)")
    add("--queries", type=integer("--queries", 1), default=4000,
        help="--map: at most this many training queries (rest-to-rest start/goal "
        "pairs drawn uniformly over the regions) are labelled by batched-lns, for "
        "at most 60%% of the time limit (default 4000)",
        map="at most this many training queries (rest-to-rest start/goal pairs drawn uniformly "
            "over the regions) are labelled by batched-lns, for at most 60%% of the time limit "
            "(default 4000)")
    add("--label-time", type=positive_float("--label-time"), default=None,
        help="--map: batched-lns seconds per training query at most (default: the "
        "first 8 queries at 2 s, the rest at 4 times their median time to their "
        "final objective, at least 0.25 s)",
        map="batched-lns seconds per training query at most (default: the first 8 queries at 2 s, "
            "the rest at 4 times their median time to their final objective, at least 0.25 s)")
    add("--episodes", type=integer("--episodes", 1), default=None,
        help="episodes per problem (query) and iteration (default 32; 8 with --map)",
        family="episodes per problem and iteration (default 32)",
        map="episodes per query and iteration (default 8)")
    add("--net", choices=("gnn", "mlp"), default="gnn", help="gnn: message "
        "passing over the region graph, any region count (default); mlp: flat")
    add("--hidden", type=integer("--hidden", 1), default=32, help="hidden width "
        "(default 32)")
    add("--layers", type=integer("--layers", 1), default=2, help="layers (default 2)")
    add("--lr", type=positive_float("--lr"), default=3e-4,
        help="learning rate (default 3e-4)")
    add("--seed", type=integer("--seed", 0), default=0, help="random seed (default 0)")
    add("--seeds", type=integer("--seeds", 1), default=1, help="train this many seeds "
        "at once (vmapped); the checkpoint keeps the best (default 1)")
    add("--init", default=None, help="start from this checkpoint's parameters "
        "(e.g. an imitation policy, then PPO)")
    add("--expert-time", type=positive_float("--expert-time"), default=None,
        help="imitation: batched-lns seconds per training problem (default 2; "
        "--family only)",
        family="imitation: batched-lns seconds per training problem (default 2)")
    add_pool_options(t, {None: "imitation's batched-lns experts (--map: the labels)",
                         "family": "imitation's batched-lns experts",
                         "map": "the batched-lns labels"}[kind], 1)
    add("--checkpoint-every", type=positive_float("--checkpoint-every"),
        default=30.0, help="seconds between checkpoints (default 30)")
    add("--curve", default=None, help="learning-curve PNG (default: --out with .png)")
    add("--quiet", action="store_true", help="no progress output")
    add("--out", required=True, help="checkpoint file to write")

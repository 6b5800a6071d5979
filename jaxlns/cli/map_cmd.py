"""``jaxlns map import | query | scen``: maps in, problems on them out."""

from __future__ import annotations

from jaxlns.cli.common import (
    EXIT_OK,
    Parser,
    floats,
    integer,
    out_dir,
    out_path,
    positive_float,
    say,
)
from jaxlns.maps import import_map, load_map, query, read_scen, save_map, scen_problems
from jaxlns.problem import save_problem


def cmd_map(args) -> int:
    return args.map_func(args)


def cmd_map_import(args) -> int:
    out = out_path(args.out)
    origin = floats("--origin", (2, 3))(args.origin) if args.origin is not None else None
    say(args, f"importing {args.source} (robot radius {args.robot_radius:g})")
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
    out = out_path(args.out)
    m = load_map(args.map)
    start = floats("--start", (m.dim,))(args.start)
    goal = floats("--goal", (m.dim,))(args.goal)
    p = query(m, start, goal, T=args.T, horizon=args.horizon, v_max=args.v_max,
              u_max=args.u_max, safety=args.safety, name=args.name)
    save_problem(p, out)
    print(f"wrote {out}: {p.name}, {p.n_regions} regions, T={p.T}, horizon "
          f"{p.dt * (p.T - 1):.4g} s, shortest route {p.extra['route']['regions']} regions, "
          f"length {p.extra['route']['length']:.4g}")
    return EXIT_OK


def cmd_map_scen(args) -> int:
    out = out_dir(args.out)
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


def add_parser(sub) -> None:
    """The command's parser, its options beside its handler."""
    mp = sub.add_parser("map", help="import a map (ROS, Moving AI, image, obstacles) and write "
                        "start/goal problems on it",
                        description="Maps: `jaxlns map import` decomposes a map's free space "
                        "into safe regions (jaxlns.map/1); `jaxlns map query` and `jaxlns map "
                        "scen` write problems (jaxlns.problem/1) on it. Exit 0 on success, 2 on "
                        "bad input (one line naming the file and the field; nothing written).")
    msub = mp.add_subparsers(dest="map_command", metavar="SUBCOMMAND", parser_class=Parser)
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
    mi.add_argument("--resolution", type=positive_float("--resolution"), default=None,
                    help="images and .npy: map units per cell (default 1)")
    mi.add_argument("--origin", nargs="+", default=None, metavar="X Y [YAW]",
                    help="images and .npy: world position of the lower-left cell's corner and "
                    "the map's yaw (default 0 0 0)")
    mi.add_argument("--coverage", type=positive_float("--coverage"), default=0.99,
                    help="polygon maps: share of the free area (sampled) the IRIS regions "
                    "must cover (default 0.99)")
    mi.add_argument("--seed", type=integer("--seed", 0), default=0, help="polygon maps: seed of "
                    "the sample points (default 0)")
    mi.add_argument("--quiet", action="store_true", help="no progress output")
    mi.add_argument("--out", required=True, help="map file to write (jaxlns.map/1)")
    mi.set_defaults(func=cmd_map, map_func=cmd_map_import)

    def _query_options(q, horizon: str):
        q.add_argument("--horizon", type=positive_float("--horizon"), default=None,
                       help=f"seconds from start to goal{horizon} (default: 3 x the shortest "
                       "route's length / v_max)")
        q.add_argument("--T", type=integer("--T", 2), default=None, help="waypoints (default: "
                       "3 per region of the shortest route + 10, rounded up to one of 20, 32, "
                       "48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)")
        q.add_argument("--v-max", type=positive_float("--v-max"), default=1.0,
                       help="speed bound, map units per second (default 1)")
        q.add_argument("--u-max", type=positive_float("--u-max"), default=None,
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
    ms.add_argument("--count", type=integer("--count", 1), default=None,
                    help="the first N scenarios only")
    ms.add_argument("--skip-blocked", action="store_true", help="skip scenarios whose start "
                    "or goal lies outside the eroded free space (default: bad input)")
    _query_options(ms, " of every problem")
    ms.add_argument("--out", required=True, help="directory to write (created if missing)")
    ms.set_defaults(func=cmd_map, map_func=cmd_map_scen)

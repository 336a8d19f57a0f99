"""The ``sinroute`` command line.

Every subcommand prints its result (JSON or a table) on stdout and writes files atomically.
Bad input ends with one line ``sinroute: error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from maps.errors import InputError, SinrouteError

from . import __version__


def _cell(text: str) -> tuple[int, int]:
    try:
        ix, iy = (int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected IX,IY (two integers, e.g. 6,19)") from None
    return ix, iy


def _out_suffix(path: str, allowed: tuple[str, ...], option: str) -> Path:
    out = Path(path)
    if out.suffix.lower() not in allowed:
        raise InputError(f"the file type must be one of {', '.join(allowed)}", source=path, key=option)
    return out


# ---- subcommands --------------------------------------------------------------------------


def _floats(count: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(part) for part in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
        return values

    return parse


def cmd_city(args) -> int:
    from maps.city import CITY_SUFFIXES

    out = _out_suffix(args.out, CITY_SUFFIXES, "--out")
    if args.sources:
        from maps.geo import Window, check_crs
        from maps.sources import SourceOptions, city_from_sources

        if args.bbox and args.center:
            raise InputError("give --bbox or --center with --size-m, not both", key="--bbox")
        window = None
        if args.bbox or args.center:
            window = Window(bbox=args.bbox, center=args.center, size_m=args.size_m)
        options = SourceOptions(
            window=window,
            default_height_m=args.default_height_m,
            height_property=args.height_property,
            crs=check_crs(args.crs) if args.crs else None,
            origin=args.origin,
            material=args.default_material,
        )
        city = city_from_sources(args.sources, options)
    else:
        from maps.procedural import procedural_city

        city = procedural_city(args.preset, seed=args.seed)
    city.save(out)
    print(json.dumps({"out": str(out), **city.summary()}, indent=2))
    return 0


def cmd_info(args) -> int:
    path = Path(args.file)
    if path.suffix.lower() == ".npz":
        from raytrace.channelmap import ChannelMap

        summary = ChannelMap.load(path).summary()
    else:
        from maps.city import load_city

        summary = load_city(path).summary()
    print(json.dumps({"file": str(path), **summary}, indent=2))
    return 0


def cmd_scenario(args) -> int:
    from maps.fileio import write_text_atomic
    from raytrace.scenario import default_scenario, load_scenario, scenario_to_toml

    scenario = load_scenario(args.check) if args.check else default_scenario()
    text = scenario_to_toml(scenario)
    if args.out:
        write_text_atomic(args.out, text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _load_scenario_arg(path: str | None):
    from raytrace.scenario import default_scenario, load_scenario

    return load_scenario(path) if path else default_scenario()


def cmd_trace(args) -> int:
    from raytrace.tracer import resolve_city, trace

    out = _out_suffix(args.out, (".npz",), "--out")
    if args.max_reflections is not None and not 0 <= args.max_reflections <= 3:
        raise InputError(f"must be an integer from 0 to 3, got {args.max_reflections}", key="--max-reflections")
    project = None
    if args.insite_project:
        from raytrace.insite_project import load_insite_project

        if args.city or args.scenario:
            raise InputError("give either --insite-project or --city/--scenario, not both", key="--insite-project")
        city, scenario, project = load_insite_project(args.insite_project, rx_set=args.rx_set,
                                                      max_reflections=args.max_reflections)
    else:
        if args.rx_set is not None:
            raise InputError("only with --insite-project", key="--rx-set")
        scenario = _load_scenario_arg(args.scenario)
        if args.max_reflections is not None:
            scenario = replace(scenario, tracer=replace(scenario.tracer, max_reflections=args.max_reflections))
        city = resolve_city(args.city or "pisa-like", scenario, seed=args.seed)
    scenario.check_supported()
    started = time.perf_counter()
    if args.p2m_dir:
        channel_map, paths = trace(city, scenario, return_paths=True)
    else:
        channel_map, paths = trace(city, scenario), None
    seconds = time.perf_counter() - started
    if project is not None:
        channel_map.meta["insite_project"] = project
    channel_map.save(out)
    extra = {"insite_project_notes": project["notes"]} if project is not None else {}
    if args.p2m_dir:
        from raytrace.insite import write_insite_outputs

        extra["p2m_files"] = len(write_insite_outputs(channel_map, args.p2m_dir, project=out.stem, paths=paths))
        extra["paths"] = paths.num_paths
    print(json.dumps({"out": str(out), "trace_seconds": round(seconds, 3), **extra, **channel_map.summary()}, indent=2))
    return 0


def _weights_from_args(args):
    from planner.graph import CostWeights

    return CostWeights(
        speed_mps=args.speed_mps,
        w_handover_s=args.w_handover_s,
        w_sinr_s_per_db=args.w_sinr_s_per_db,
        sinr_target_db=args.sinr_target_db,
        sinr_floor_db=args.sinr_floor_db,
    )


def cmd_plan(args) -> int:
    from planner import PLANNERS, GridGraph, default_start_goal, make_plan
    from raytrace.channelmap import ChannelMap

    json_out = _out_suffix(args.json, (".json",), "--json") if args.json else None
    png_out = _out_suffix(args.png, (".png",), "--png") if args.png else None
    channel_map = ChannelMap.load(args.channels)
    graph = GridGraph(channel_map, _weights_from_args(args))
    extra = {}
    if args.method == "policy":
        if not args.policy:
            raise InputError("--method policy needs --policy RUN (a folder written by 'sinroute train')", key="--policy")
        from planner.learning import greedy_rollout, load_policy

        algo, env_config, act, obs_dim = load_policy(args.policy)
        start = graph.check_cell(args.start or env_config.start or default_start_goal(graph.nx, graph.ny)[0], "--start")
        goal = graph.check_cell(args.goal or env_config.goal or default_start_goal(graph.nx, graph.ny)[1], "--goal")
        env_config.start, env_config.goal, env_config.weights = start, goal, graph.weights.to_dict()
        env = env_config.make(channel_map)
        if env.observation_space.shape[0] != obs_dim:
            raise InputError("the policy's observation does not fit this map", source=args.policy)
        path = greedy_rollout(env, act, env_config.max_episode_steps)
        extra = {"policy": str(args.policy), "algo": algo}
        method = f"policy:{algo}"
    else:
        default_start, default_goal = default_start_goal(graph.nx, graph.ny)
        start = graph.check_cell(args.start or default_start, "--start")
        goal = graph.check_cell(args.goal or default_goal, "--goal")
        method = args.method
        if args.method == "vi":
            from planner.exact import rollout_policy, value_iteration
            from planner.learning import EnvConfig

            env = EnvConfig(channel_map=str(args.channels), start=start, goal=goal, reward=args.reward,
                            goal_bonus=args.goal_bonus, weights=graph.weights.to_dict()).make(channel_map)
            _, _, policy = value_iteration(env, gamma=args.gamma)
            path = rollout_policy(env, policy, args.max_steps)
            extra = {"reward": args.reward, "gamma": args.gamma, "goal_bonus": args.goal_bonus,
                     "max_steps": args.max_steps}
        else:
            path = PLANNERS[args.method](graph, start, goal)
    plan = make_plan(
        graph, method, start, goal, path,
        outage_threshold_db=args.outage_threshold_db,
        provenance={"channel_map": str(args.channels), "source": channel_map.meta.get("source"),
                    "sinroute_version": __version__, **extra},
    )
    if args.method in ("policy", "vi"):
        from planner.exact import optimal_path

        best = graph.path_cost_s([graph.index(*c) for c in optimal_path(graph, start, goal)])
        plan.metrics["optimal_cost"] = best
        plan.metrics["optimality_gap"] = plan.cost / best - 1.0 if plan.metrics["reached"] and best > 0 else None
    if json_out:
        plan.save_json(json_out)
    if png_out:
        from planner.plots import plot_sinr_paths

        plot_sinr_paths(channel_map, {method: plan.path}, png_out, start=start, goal=goal)
    print(json.dumps(plan.to_dict(), indent=2))
    return 0


def cmd_train(args) -> int:
    from dataclasses import replace

    from planner import ac, ddqn
    from planner.learning import EnvConfig, config_from_json

    modules = {"ac": (ac, ac.ACConfig), "ddqn": (ddqn, ddqn.DDQNConfig)}
    if args.resume:
        run = Path(args.resume)
        config_file = run / "config.json"
        if not (config_file.is_file() and (run / "checkpoint.pt").is_file()):
            raise InputError("not a training run with a checkpoint (config.json, checkpoint.pt)", source=str(run))
        data = json.loads(config_file.read_text())
        algo = "ac" if "actor_learning_rate" in data else "ddqn"
        module, config_cls = modules[algo]
        config = config_from_json(config_cls, data)
        if args.episodes:
            if args.episodes < len(open(run / "metrics.csv").readlines()) - 1:
                raise InputError(f"the run already has more than {args.episodes} episodes", key="--episodes")
            config = replace(config, episodes=args.episodes)
    else:
        if not args.channels or not args.out:
            raise InputError("give CHANNELS and --out RUN (or --resume RUN)", key="train")
        from raytrace.channelmap import ChannelMap

        channel_map = ChannelMap.load(args.channels)  # validates the file before any work
        from planner import GridGraph

        graph = GridGraph(channel_map, _weights_from_args(args))
        for cell, what in ((args.start, "--start"), (args.goal, "--goal")):
            if cell is not None:
                graph.check_cell(cell, what)
        module, config_cls = modules[args.algo]
        env = EnvConfig(channel_map=str(Path(args.channels).resolve()), start=args.start, goal=args.goal,
                        reward=args.reward, goal_bonus=args.goal_bonus, weights=graph.weights.to_dict())
        config = config_cls.paper(env=env, seed=args.seed) if args.preset == "paper" else config_cls(env=env, seed=args.seed)
        if args.episodes:
            config = replace(config, episodes=args.episodes)
        run = Path(args.out)
    if config.episodes < 1:
        raise InputError(f"must be >= 1, got {config.episodes}", key="--episodes")
    evaluation = module.train(config, run, resume=bool(args.resume))
    m = evaluation["metrics"]
    summary = {"run": str(run), "algo": evaluation["algo"], "seed": config.seed, "episodes": evaluation["episodes"],
               "train_seconds": evaluation["train_seconds"], "first_reach_episode": evaluation["first_reach_episode"],
               "reached": m["reached"], "cost": m["cost"], "optimal_cost": m["optimal_cost"],
               "optimality_gap": m["optimality_gap"], "avg_sinr_db": m["avg_sinr_db"], "handovers": m["handovers"],
               "distance_km": m["distance_km"]}
    print(json.dumps(summary, indent=2))
    return 0


def cmd_pareto(args) -> int:
    from planner import GridGraph, default_start_goal
    from planner.pareto import pareto_sweep, write_pareto
    from raytrace.channelmap import ChannelMap

    channel_map = ChannelMap.load(args.channels)
    weights = _weights_from_args(args)
    graph = GridGraph(channel_map, weights)
    default_start, default_goal = default_start_goal(graph.nx, graph.ny)
    start = graph.check_cell(args.start or default_start, "--start")
    goal = graph.check_cell(args.goal or default_goal, "--goal")
    rows = pareto_sweep(channel_map, start, goal, weights)
    write_pareto(rows, Path(args.out), {"channel_map": str(args.channels), "start": list(start), "goal": list(goal),
                                        "base_weights": weights.to_dict()})
    front = [{k: r[k] for k in ("w_handover_s", "w_sinr_s_per_db", "distance_km", "handovers", "avg_sinr_db")}
             for r in rows if r["pareto"]]
    print(json.dumps({"out": str(args.out), "settings": len(rows), "distinct_paths": len({r["path_id"] for r in rows}),
                      "pareto": front}, indent=2))
    return 0


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected integers separated by commas, e.g. 1,2,3") from None


def cmd_import_insite(args) -> int:
    from raytrace.insite import import_insite

    out = _out_suffix(args.out, (".npz",), "--out")
    channel_map = import_insite(args.folder, rx_set=args.rx_set, tx_sets=args.tx_sets, tx_power_dbm=args.tx_power_dbm,
                                noise_figure_db=args.noise_figure_db)
    channel_map.save(out)
    print(json.dumps({"out": str(out), **channel_map.summary(), "power_from": channel_map.meta["power_from"],
                      "rx_set": channel_map.meta["rx_set"], "tx_sets": channel_map.meta["tx_sets"]}, indent=2))
    return 0


def cmd_compare_channels(args) -> int:
    from raytrace.channelmap import ChannelMap
    from raytrace.compare import write_comparison

    a, b = ChannelMap.load(args.a), ChannelMap.load(args.b)
    metrics = write_comparison(a, b, Path(args.out), labels=(Path(args.a).stem, Path(args.b).stem))
    print(json.dumps({"out": args.out, "common_cells": metrics["common_cells"], "rx_power": metrics["rx_power"],
                      "sinr": metrics["sinr"], "serving_agreement": metrics["serving_agreement"]}, indent=2))
    return 0


def cmd_compare(args) -> int:
    from planner import GridGraph, default_start_goal
    from planner.compare_plans import align, compare_plans, parse_pairs_file, random_pairs, write_report
    from raytrace.channelmap import ChannelMap

    a, b = align(ChannelMap.load(args.a), ChannelMap.load(args.b))
    given = sum(bool(x) for x in (args.pairs, args.random_pairs, args.start or args.goal))
    if given > 1:
        raise InputError("give --start/--goal, --pairs FILE or --random-pairs N, not several", key="--pairs")
    if args.pairs:
        pairs = parse_pairs_file(args.pairs)
    elif args.random_pairs:
        pairs = random_pairs(a.nx, a.ny, args.random_pairs, args.seed)
    else:
        start, goal = default_start_goal(a.nx, a.ny)
        pairs = [(args.start or start, args.goal or goal)]
    graph = GridGraph(a)
    for start, goal in pairs:
        graph.check_cell(start, "--start")
        graph.check_cell(goal, "--goal")
    result = compare_plans(a, b, pairs, weights=_weights_from_args(args), policies=args.policy or [])
    write_report(result, Path(args.out), labels=(Path(args.a).stem, Path(args.b).stem))
    print(json.dumps({"out": args.out, "pairs": len(pairs), "grid": result["grid"], "summary": result["summary"]},
                     indent=2))
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    if args.episodes is not None and args.episodes < 1:
        raise InputError(f"must be a positive integer, got {args.episodes}", key="--episodes")
    run_demo(Path(args.out), scenario_path=args.scenario, seed=args.seed, city=args.city, train=not args.no_train,
             episodes=args.episodes)
    return 0


# ---- parser -------------------------------------------------------------------------------


def _add_weight_options(parser: argparse.ArgumentParser) -> None:
    from planner.graph import CostWeights
    from planner.metrics import DEFAULT_OUTAGE_THRESHOLD_DB

    defaults = CostWeights()
    group = parser.add_argument_group("cost of a move [s] (recorded in every plan)")
    group.add_argument("--speed-mps", type=float, default=defaults.speed_mps, help="UAV speed [m/s]")
    group.add_argument("--w-handover-s", type=float, default=defaults.w_handover_s, help="cost of a handover [s]")
    group.add_argument("--w-sinr-s-per-db", type=float, default=defaults.w_sinr_s_per_db,
                       help="cost per dB of SINR below the target in the cell entered [s/dB]")
    group.add_argument("--sinr-target-db", type=float, default=defaults.sinr_target_db, help="SINR target [dB]")
    group.add_argument("--sinr-floor-db", type=float, default=defaults.sinr_floor_db,
                       help="SINR counted for cells without coverage [dB]")
    group.add_argument("--outage-threshold-db", type=float, default=DEFAULT_OUTAGE_THRESHOLD_DB,
                       help="SINR below which a cell counts as outage in the metrics [dB]")


def build_parser() -> argparse.ArgumentParser:
    from maps.procedural import PRESETS

    parser = argparse.ArgumentParser(prog="sinroute", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"sinroute {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("city", help="generate a procedural city, or read a real one, into a mesh")
    p.add_argument("--preset", default="pisa-like", choices=sorted(PRESETS), help="procedural city preset")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same file)")
    p.add_argument("--from", dest="sources", action="append", metavar="FILE",
                   help="read a city instead: .osm/.osm.gz/.osm.pbf, .geojson, Mitsuba .xml or sionna:NAME, "
                        "InSite .city/.ter (repeat --from for a project's .city and .ter), or any mesh")
    p.add_argument("--bbox", type=_floats(4, "lon_min,lat_min,lon_max,lat_max"), help="window (OSM, GeoJSON)")
    p.add_argument("--center", type=_floats(2, "lon,lat"), help="window centre (with --size-m)")
    p.add_argument("--size-m", type=float, help="window side [m] (with --center)")
    p.add_argument("--default-height-m", type=float, default=10.0,
                   help="height of buildings without height or levels [m] (OSM, GeoJSON)")
    p.add_argument("--height-property", default="height", help="GeoJSON property holding the height [m]")
    p.add_argument("--crs", help="CRS of GeoJSON coordinates when the file does not say (default lon/lat)")
    p.add_argument("--origin", type=_floats(2, "easting,northing"),
                   help="local origin in the projected CRS [m] (default: the window's centre)")
    p.add_argument("--default-material", default="concrete", help="material of faces the source gives none")
    p.add_argument("--out", required=True, help="output mesh: .glb, .ply or .obj")
    p.set_defaults(func=cmd_city)

    p = sub.add_parser("info", help="summarise a city mesh or a channel map (.npz) as JSON")
    p.add_argument("file")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("scenario", help="write the default scenario TOML, or check one")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--default", action="store_true", help="the paper's scenario")
    group.add_argument("--check", metavar="TOML", help="validate a scenario file and print it normalised")
    p.add_argument("--out", help="write to this file instead of stdout")
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("trace", help="trace a scenario through a city into a channel map")
    p.add_argument("--city", help="mesh file, preset name (pisa-like, the default), 'flat' (ground only), "
                                  "'empty' (free space), or any source 'city --from' reads")
    p.add_argument("--seed", type=int, default=0, help="seed of a preset city")
    p.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    p.add_argument("--insite-project", metavar="DIR",
                   help="trace what a Wireless InSite project traced: its .city/.ter geometry and materials, "
                        "transmitters, receiver grid, frequency and max_reflections (instead of --city/--scenario)")
    p.add_argument("--rx-set", type=int, help="with --insite-project: the receiver grid set (default: the largest)")
    p.add_argument("--max-reflections", type=int, help="override tracer.max_reflections (0 to 3)")
    p.add_argument("--out", required=True, help="output channel map (.npz)")
    p.add_argument("--p2m-dir", help="also write InSite-style outputs (power/pl/paths p2m, .txrx, .setup) here")
    p.set_defaults(func=cmd_trace)

    p = sub.add_parser("plan", help="plan a path on a channel map")
    p.add_argument("channels", help="channel map (.npz)")
    p.add_argument("--method", choices=["optimal", "shortest", "policy", "vi"], default="optimal",
                   help="optimal: least total cost (Dijkstra); shortest: fewest moves, ties by SINR; "
                        "policy: greedy roll-out of a trained run (--policy); vi: value iteration on --reward")
    p.add_argument("--policy", metavar="RUN", help="training run folder, for --method policy")
    p.add_argument("--reward", choices=["cost", "paper"], default="paper", help="reward of --method vi")
    p.add_argument("--gamma", type=float, default=0.96, help="discount of --method vi (the paper's 0.96)")
    p.add_argument("--goal-bonus", type=float, default=0.0, help="paper reward where d + rho = 0 (--method vi)")
    p.add_argument("--max-steps", type=int, default=400, help="roll-out limit of --method vi")
    p.add_argument("--start", type=_cell, help="IX,IY of the start cell (default: the paper's A)")
    p.add_argument("--goal", type=_cell, help="IX,IY of the goal cell (default: the paper's B)")
    p.add_argument("--json", help="write the plan to this JSON file")
    p.add_argument("--png", help="write a SINR map with the path to this PNG")
    _add_weight_options(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("import-insite", help="turn a Wireless InSite export folder into a channel map")
    p.add_argument("folder", help="folder with the p2m outputs (and the project's .txrx and .setup)")
    p.add_argument("--out", required=True, help="output channel map (.npz)")
    p.add_argument("--rx-set", type=int, help="receiver set id (default: the one with most receivers)")
    p.add_argument("--tx-sets", type=_int_list, help="transmitter set ids, e.g. 1,2,3 (default: all)")
    p.add_argument("--tx-power-dbm", type=float, help="transmit power when only pl/pg files exist and no .txrx says")
    p.add_argument("--noise-figure-db", type=float, help="receiver noise figure (default: the .txrx's, else 0)")
    p.set_defaults(func=cmd_import_insite)

    p = sub.add_parser("compare-channels", help="compare two channel maps on their common cells")
    p.add_argument("a", help="channel map A (.npz)")
    p.add_argument("b", help="channel map B (.npz)")
    p.add_argument("--out", required=True, help="output folder (metrics.json and PNGs)")
    p.set_defaults(func=cmd_compare_channels)

    p = sub.add_parser("compare", help="plan on two maps of one scene and fly each plan on the other map")
    p.add_argument("a", help="channel map A (.npz), e.g. sinroute's traced channels")
    p.add_argument("b", help="channel map B (.npz), e.g. an imported InSite run")
    p.add_argument("--start", type=_cell)
    p.add_argument("--goal", type=_cell)
    p.add_argument("--pairs", help="file of (start, goal) pairs: JSON [[[sx,sy],[gx,gy]],...] or lines sx,sy,gx,gy")
    p.add_argument("--random-pairs", type=int, help="this many random (start, goal) pairs")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-pairs")
    p.add_argument("--policy", action="append", metavar="RUN", help="also a trained policy (repeatable)")
    p.add_argument("--out", required=True, help="output folder (report.md, metrics.json, PNGs)")
    _add_weight_options(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("train", help="train the paper's actor-critic or double DQN on a channel map")
    p.add_argument("channels", nargs="?", help="channel map (.npz); not needed with --resume")
    p.add_argument("--algo", choices=["ac", "ddqn"], default="ac")
    p.add_argument("--reward", choices=["cost", "paper"], default="cost",
                   help="cost: minus the planner's move cost; paper: SINR / (d + rho)")
    p.add_argument("--goal-bonus", type=float, default=0.0, help="paper reward where d + rho = 0")
    p.add_argument("--preset", choices=["default", "paper"], default="default",
                   help="paper: the paper's hyperparameters taken literally (see planner/ac.py)")
    p.add_argument("--start", type=_cell, help="IX,IY (default: the paper's A)")
    p.add_argument("--goal", type=_cell, help="IX,IY (default: the paper's B)")
    p.add_argument("--episodes", type=int, help="training episodes (default: the algorithm's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", metavar="RUN", help="run folder to write")
    p.add_argument("--resume", metavar="RUN", help="continue a run from its checkpoint")
    _add_weight_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("pareto", help="sweep the cost weights: distance against handovers and average SINR")
    p.add_argument("channels", help="channel map (.npz)")
    p.add_argument("--start", type=_cell)
    p.add_argument("--goal", type=_cell)
    p.add_argument("--out", required=True, help="output folder (pareto.json, pareto.png)")
    _add_weight_options(p)
    p.set_defaults(func=cmd_pareto)

    p = sub.add_parser("demo", help="city -> channels -> optimal, shortest, actor-critic and double DQN paths -> "
                                     "pictures, Table II and report.md")
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--no-train", action="store_true", help="skip the two agents (exact planners only, a few seconds)")
    p.add_argument("--episodes", type=int, help="training episodes of each agent (default: each agent's default)")
    p.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    p.add_argument("--city", default="pisa-like", help="as for 'trace'")
    p.add_argument("--seed", type=int, default=0, help="seed of the procedural city")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except SinrouteError as exc:
        print(f"sinroute: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sinroute: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""The ``sinroute`` command line.

Every subcommand prints its result (JSON or a table) on stdout and writes files atomically.
Bad input ends with one line ``sinroute: error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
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
    scenario = _load_scenario_arg(args.scenario)
    scenario.check_supported()
    city = resolve_city(args.city, scenario, seed=args.seed)
    started = time.perf_counter()
    channel_map = trace(city, scenario)
    seconds = time.perf_counter() - started
    channel_map.save(out)
    print(json.dumps({"out": str(out), "trace_seconds": round(seconds, 3), **channel_map.summary()}, indent=2))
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
    default_start, default_goal = default_start_goal(graph.nx, graph.ny)
    start = graph.check_cell(args.start or default_start, "--start")
    goal = graph.check_cell(args.goal or default_goal, "--goal")
    path = PLANNERS[args.method](graph, start, goal)
    plan = make_plan(
        graph, args.method, start, goal, path,
        outage_threshold_db=args.outage_threshold_db,
        provenance={"channel_map": str(args.channels), "source": channel_map.meta.get("source"),
                    "sinroute_version": __version__},
    )
    if json_out:
        plan.save_json(json_out)
    if png_out:
        from planner.plots import plot_sinr_paths

        plot_sinr_paths(channel_map, {args.method: plan.path}, png_out, start=start, goal=goal)
    print(json.dumps(plan.to_dict(), indent=2))
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(Path(args.out), scenario_path=args.scenario, seed=args.seed, city=args.city)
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
    p.add_argument("--city", default="pisa-like",
                   help="mesh file, preset name (pisa-like), 'flat' (ground only) or 'empty' (free space)")
    p.add_argument("--seed", type=int, default=0, help="seed of a preset city")
    p.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    p.add_argument("--out", required=True, help="output channel map (.npz)")
    p.set_defaults(func=cmd_trace)

    p = sub.add_parser("plan", help="plan a path on a channel map")
    p.add_argument("channels", help="channel map (.npz)")
    p.add_argument("--method", choices=["optimal", "shortest"], default="optimal",
                   help="optimal: least total cost (Dijkstra); shortest: fewest moves, ties by SINR")
    p.add_argument("--start", type=_cell, help="IX,IY of the start cell (default: the paper's A)")
    p.add_argument("--goal", type=_cell, help="IX,IY of the goal cell (default: the paper's B)")
    p.add_argument("--json", help="write the plan to this JSON file")
    p.add_argument("--png", help="write a SINR map with the path to this PNG")
    _add_weight_options(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("demo", help="city -> channels -> optimal and shortest paths -> picture and table")
    p.add_argument("--out", default="runs/demo", help="output folder")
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

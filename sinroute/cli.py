"""The ``sinroute`` command line.

Every subcommand prints its result (JSON or a table) on stdout and writes its files all
together at its end (or none, when it fails). Bad input ends with one line
``sinroute: error: ...`` on stderr naming the file, key, flag or value and what is allowed, and
exit status 2. Outputs may be ``-`` (standard output) where one file is written; symlinks and
special files are written through; no output ever replaces an input of the command, and folders
that hold files sinroute did not write are only written into with ``--force``.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import signal
import sys
import time
from dataclasses import replace
from pathlib import Path

from infra.errors import InputError, SinrouteError
from infra.fileio import STDOUT, json_text, output_policy, output_transaction, protect_inputs
from infra.notes import collecting, note, say

from . import __version__

# ---- argument types -------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line error of every other sinroute error, and a help or version text
    that nobody received (a closed or full stdout) an error too, not exit 0. Options are taken
    only as written in full: a prefix is refused, never taken for the option it begins (``plan
    --out`` is not ``--outage-threshold-db``)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"sinroute: error: {message} (see '{self.prog} --help')\n")

    def _print_message(self, message, file=None):
        if not message:
            return
        file = file if file is not None else sys.stdout
        if file is None:
            raise OSError(errno.EBADF, "is closed; sinroute prints there", "standard output")
        try:
            file.write(message)
            file.flush()
        except OSError as exc:
            if exc.filename is None and file is sys.stdout:
                exc.filename = "standard output"
            raise


def _cell(text: str) -> tuple[int, ...]:
    try:
        cell = tuple(int(part) for part in text.split(","))
    except ValueError:
        cell = ()
    if len(cell) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r}: expected IX,IY or IX,IY,IZ (integers, e.g. 6,19 or 6,19,2)")
    return cell


def _int_range(low: int, high: int):
    def integer(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text!r}: expected an integer from {low} to {high}")
        return value

    return integer


def _float_range(low: float, high: float, *, low_open: bool = False, high_open: bool = False):
    def number(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        ok = math.isfinite(value) and (value > low if low_open else value >= low) and \
            (value < high if high_open else value <= high)
        if not ok:
            left, right = "(" if low_open else "[", ")" if high_open else "]"
            raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number in {left}{low:g}, {high:g}{right}")
        return value

    return number


def _floats(count: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(part) for part in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what} (finite numbers)")
        return values

    return parse


def _lonlat(text: str) -> tuple[float, float]:
    values = _floats(2, "LON,LAT in degrees")(text)
    if not (-180.0 <= values[0] <= 180.0 and -80.0 <= values[1] <= 84.0):
        raise argparse.ArgumentTypeError(f"{text!r}: longitude -180..180 and latitude -80..84 (the UTM range)")
    return values


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: expected non-negative integers separated by commas, e.g. 1,2,3")
    return values


def _out_suffix(path: str, allowed: tuple[str, ...], option: str, *, stdout: bool = False) -> str:
    """``path`` if its suffix is allowed; ``-`` (where ``stdout``) and special files such as a
    FIFO or ``/dev/null`` take the format the option names whatever their name. Call it after
    :func:`protect_inputs`: an output over an input is refused here, before any work."""
    from infra.fileio import check_output, is_special

    if path == STDOUT:
        if stdout:
            return path
        raise InputError("cannot be standard output ('-') here", key=option)
    if Path(path).is_dir():
        raise InputError("is a folder; give a file name", source=path, key=option)
    if not (stdout and is_special(path)) and Path(path).suffix.lower() not in allowed:
        raise InputError(f"the file type must be one of {', '.join(allowed)}", source=path, key=option)
    check_output(path)
    return path


SEED = _int_range(0, 2 ** 32 - 1)

# ---- what a command prints --------------------------------------------------------------------

_RESULTS: list[str] = []


def _emit(value) -> None:
    """Queue the command's result (JSON of a dict, or text) for printing once its files are in place."""
    _RESULTS.append(value if isinstance(value, str) else json_text(value))


def _given(args, *names) -> list[str]:
    """The flags among ``names`` (attribute names) that the user gave (their default is None,
    or False for switches)."""
    return [f"--{n.replace('_', '-')}" if n != "channels" else "CHANNELS" for n in names
            if getattr(args, n, None) is not None and getattr(args, n, None) is not False]


def _refuse(args, names, why: str) -> None:
    given = _given(args, *names)
    if given:
        raise InputError(f"{why}; remove {', '.join(given)}", key=given[0])


def _stdout_outputs(*paths) -> None:
    if sum(1 for p in paths if p == STDOUT) > 1:
        raise InputError("only one output can go to standard output ('-')", key="-")


# ---- subcommands --------------------------------------------------------------------------


def cmd_city(args) -> int:
    from maps.city import CITY_SUFFIXES

    if args.sources:
        protect_inputs(files=[s for s in args.sources if not s.startswith("sionna:")])
    out = _out_suffix(args.out, CITY_SUFFIXES, "--out", stdout=True)
    if args.sources:
        from maps.geo import Window, check_crs
        from maps.sources import SourceOptions, city_from_sources, source_kind

        _refuse(args, ("preset", "seed"), "--preset and --seed make a procedural city; with --from they do nothing")
        if args.size_m is not None and args.center is None:
            raise InputError("only with --center (the window's centre)", key="--size-m")
        if args.bbox and args.center:
            raise InputError("give --bbox or --center with --size-m, not both", key="--bbox")
        kinds = {source_kind(s) for s in args.sources}
        footprint_sources = kinds <= {"osm", "geojson"}
        if not footprint_sources:
            _refuse(args, ("bbox", "center", "size_m", "default_height_m", "origin"),
                    "windows, default heights and origins apply to OSM and GeoJSON sources only")
        if kinds != {"geojson"}:
            _refuse(args, ("height_property", "crs"), "--height-property and --crs apply to GeoJSON sources only")
        if not kinds <= {"osm", "geojson", "mesh"}:
            _refuse(args, ("default_material",), "--default-material applies to OSM, GeoJSON and mesh sources only")
        window = None
        if args.bbox or args.center:
            window = Window(bbox=args.bbox, center=args.center, size_m=args.size_m)
        options = SourceOptions(
            window=window,
            default_height_m=10.0 if args.default_height_m is None else args.default_height_m,
            height_property=args.height_property or "height",
            crs=check_crs(args.crs) if args.crs else None,
            origin=args.origin,
            material=args.default_material or "concrete",
        )
        city = city_from_sources(args.sources, options)
        _note_default_heights(city.report, options.default_height_m)
    else:
        from maps.procedural import procedural_city

        _refuse(args, ("bbox", "center", "size_m", "default_height_m", "height_property", "crs", "origin",
                       "default_material"), "these options read a city with --from; a procedural city takes none")
        city = procedural_city(args.preset or "pisa-like", seed=args.seed or 0)
    if args.origin_lonlat:
        city = _placed(city, args.origin_lonlat)
    city.save(out)
    _emit({"out": str(out), **city.summary()})
    return 0


def _note_default_heights(report: dict, default_height_m: float) -> None:
    """One line on stderr saying how many buildings took the default height, and how many of them
    had a height that could not be used (negative, NaN, text), so that it is never silent."""
    reports = report.get("sources", [report]) if isinstance(report.get("sources"), list) else [report]
    for part in reports:
        if not isinstance(part, dict):
            continue
        rules = (part.get("footprints") or {}).get("height_rule") or {}
        defaulted, total = int(rules.get("default", 0)), int(sum(rules.values()))
        unusable = int(part.get("heights_unusable", 0))
        if defaulted:
            given = f", {unusable} of them with a height that is not usable (negative, NaN, too large or not a " \
                    f"length)" if unusable else ""
            note(f"sinroute: note: {part.get('file', 'the source')}: {defaulted} of {total} buildings have no usable "
                 f"height or levels{given} and take the default {default_height_m:g} m (--default-height-m)")


def cmd_info(args) -> int:
    path = Path(args.file)
    if path.suffix.lower() in (".npz", ".npy"):  # a .npy is refused by the map reader with the reason
        from raytrace.channelmap import ChannelMap

        summary = ChannelMap.load(path).summary()
    else:
        from maps.city import city_summary

        summary = city_summary(path)
    _emit({"file": str(path), **summary})
    return 0


CITY_SCENARIO_FLAGS = ("sites", "layout", "isd_m", "area", "cell_m", "altitudes_m", "seed", "downtilt_deg",
                       "site_power_dbm", "mast_m")


def cmd_scenario(args) -> int:
    from infra.fileio import write_text_atomic
    from raytrace.scenario import default_scenario, load_scenario, scenario_to_toml

    protect_inputs(files=[args.check, args.city, args.sites if args.sites != "auto" else None,
                          args.area if args.area and Path(args.area).exists() else None])
    if args.out and args.out != STDOUT:
        _out_suffix(args.out, (".toml",), "--out", stdout=True)
    if not args.city:
        _refuse(args, CITY_SCENARIO_FLAGS, "these options make a scenario for a city; give --city")
        scenario = load_scenario(args.check) if args.check else default_scenario()
        text = scenario_to_toml(scenario)
    else:
        text = _city_scenario_toml(args)
    if args.out and args.out != STDOUT:
        write_text_atomic(args.out, text)
        note(f"wrote {args.out}")
    else:
        _emit(text.rstrip("\n"))
    return 0


def _city_scenario_toml(args) -> str:
    """``scenario --city``: the scenario's TOML, headed by what it assumes (the rule, the sites)."""
    from raytrace.scenario import UAV_BAND_ALTITUDES_M, scenario_to_toml
    from raytrace.sites import city_scenario, parse_altitudes
    from raytrace.tracer import resolve_city

    sites = args.sites or "auto"
    if sites != "auto" and args.seed is not None:
        raise InputError("the seed draws the lattice of auto sites; a list brings its own", key="--seed")
    city = resolve_city(args.city, None)
    options = {k: getattr(args, k) for k in ("isd_m", "downtilt_deg", "site_power_dbm", "mast_m")
               if getattr(args, k) is not None}
    scenario, assumed = city_scenario(
        city, sites=sites, layout=args.layout or "uma", area=args.area, cell_m=args.cell_m or 50.0,
        altitudes_m=parse_altitudes(args.altitudes_m) if args.altitudes_m else UAV_BAND_ALTITUDES_M,
        seed=args.seed or 0, **options)
    note(f"sinroute: {assumed['num_sites']} sites ({assumed['sites_on']['roof']} on roofs, "
         f"{assumed['sites_on']['ground']} on the ground, {assumed['sites_on']['given']} as given), "
         f"{assumed['num_transmitters']} sectors; grid {scenario.grid.nx} x {scenario.grid.ny} x {scenario.grid.nz} "
         f"over {assumed['area']}")
    header = ["# sinroute scenario for a city: " + json_text(assumed, indent=None)]
    return "\n".join(header) + "\n" + scenario_to_toml(scenario)


def _placed(city, origin_lonlat):
    """``city`` with its local (0, 0) at ``--origin-lonlat``; refused for a city that has a place."""
    from dataclasses import replace as replace_fields

    from maps.geo import frame_for_lonlat

    if city.crs is not None and city.report.get("source") not in ("procedural", None):
        raise InputError(f"the city already lies at a place of its own ({city.crs}); --origin-lonlat places "
                         f"cities without one (procedural, flat, empty, a mesh)", key="--origin-lonlat")
    frame = frame_for_lonlat(*origin_lonlat)
    return replace_fields(city, crs=frame.crs, origin=frame.origin,
                          report={**city.report, "placed": f"at --origin-lonlat {origin_lonlat[0]},{origin_lonlat[1]}"})


def _load_scenario_arg(path: str | None):
    from raytrace.scenario import default_scenario, load_scenario

    return load_scenario(path) if path else default_scenario()


def cmd_trace(args) -> int:
    from maps.procedural import PRESETS
    from raytrace.tracer import check_trace_fits, resolve_city, trace

    protect_inputs(files=[args.scenario, args.city, args.receivers_from], dirs=[args.insite_project])
    out = _out_suffix(args.out, (".npz",), "--out", stdout=True)
    project = None
    if args.insite_project:
        from raytrace.insite_project import load_insite_project

        if args.city or args.scenario:
            raise InputError("give either --insite-project or --city/--scenario, not both", key="--insite-project")
        _refuse(args, ("seed",), "--seed picks a procedural city; an InSite project brings its own")
        city, scenario, project = load_insite_project(args.insite_project, rx_set=args.rx_set,
                                                      max_reflections=args.max_reflections)
    else:
        if args.rx_set is not None:
            raise InputError("only with --insite-project", key="--rx-set")
        if args.seed is not None and (args.city or "pisa-like") not in PRESETS:
            raise InputError(f"only with a procedural --city ({', '.join(sorted(PRESETS))})", key="--seed")
        scenario = _load_scenario_arg(args.scenario)
        if args.max_reflections is not None:
            scenario = replace(scenario, tracer=replace(scenario.tracer, max_reflections=args.max_reflections))
        city = resolve_city(args.city or "pisa-like", scenario, seed=args.seed or 0)
    if args.origin_lonlat:
        city = _placed(city, args.origin_lonlat)
    receivers = None
    if args.receivers_from:
        from raytrace.receiver_points import at_receivers, receivers_from

        if args.tile_cells is not None:
            raise InputError("tiles cut a grid; receiver points are traced in one pass", key="--receivers-from")
        receivers = receivers_from(args.receivers_from)
        scenario = at_receivers(scenario, city, receivers)
    scenario.check_supported()
    if args.tile_cells is None:
        for flag, value in (("--tile-margin-m", args.tile_margin_m), ("--address", args.address),
                            ("--num-cpus", args.num_cpus), ("--serial", args.serial or None)):
            if value is not None:
                raise InputError("only with --tile-cells (the tiles run on the executor)", key=flag)
        check_trace_fits(scenario)
    elif args.p2m_dir:
        raise InputError("a tiled trace keeps no paths; trace without --tile-cells to write p2m files",
                         key="--p2m-dir")
    p2m_dir = None
    if args.p2m_dir:
        from infra.fileio import prepare_output_dir

        p2m_dir = prepare_output_dir(args.p2m_dir, what="--p2m-dir folder")
    started = time.perf_counter()
    if args.tile_cells is not None:
        from infra.executor import executor_from_options
        from raytrace.tiles import DEFAULT_MARGIN_M, trace_tiled

        margin = DEFAULT_MARGIN_M if args.tile_margin_m is None else args.tile_margin_m
        with executor_from_options(args.serial, args.num_cpus, args.address) as executor:
            channel_map, paths = trace_tiled(city, scenario, args.tile_cells, margin_m=margin, executor=executor), None
    elif p2m_dir:
        channel_map, paths = trace(city, scenario, return_paths=True)
    else:
        channel_map, paths = trace(city, scenario), None
    seconds = time.perf_counter() - started
    if project is not None:
        channel_map.meta["insite_project"] = project
    if receivers is not None:  # the ids of the file's receivers, so that results compare receiver by receiver
        channel_map.meta["receivers_from"] = {"file": receivers.source, "notes": list(receivers.notes)}
        channel_map.meta["receiver_ids"] = receivers.ids.tolist()
    channel_map.save(out)
    extra = {"insite_project_notes": project["notes"]} if project is not None else {}
    if p2m_dir:
        from raytrace.insite import write_insite_outputs

        extra["p2m_files"] = len(write_insite_outputs(channel_map, p2m_dir, project=Path(out).stem if out != STDOUT
                                                      else "sinroute", paths=paths))
        extra["paths"] = paths.num_paths
    _emit({"out": str(out), "trace_seconds": round(seconds, 3), **extra, **channel_map.summary()})
    return 0


def _weights_from_args(args):
    from planner.graph import CostWeights

    given = {name: getattr(args, name) for name in WEIGHT_FLAGS if getattr(args, name) is not None}
    return CostWeights(**given)


WEIGHT_FLAGS = ("speed_mps", "w_handover_s", "w_sinr_s_per_db", "sinr_target_db", "sinr_floor_db", "climb_mps",
                "descent_mps")


def _outage_threshold(args) -> float:
    from planner.metrics import DEFAULT_OUTAGE_THRESHOLD_DB

    return DEFAULT_OUTAGE_THRESHOLD_DB if args.outage_threshold_db is None else args.outage_threshold_db


def _map_at_altitude(channel_map, altitude_m, source):
    """The map, or its one layer at ``altitude_m`` (``--altitude-m``) above the ground."""
    if altitude_m is None:
        return channel_map
    if not channel_map.is_layered:
        raise InputError("the map has a single altitude; --altitude-m picks one layer of a layered map",
                         source=str(source), key="--altitude-m")
    return channel_map.layer(channel_map.layer_at(altitude_m))


def _grid_of(channel_map, weights=None, handover=None):
    from planner.graph import GridGraph

    return GridGraph(channel_map, weights, handover)


HANDOVER_FLAGS = ("a3_offset_db", "time_to_trigger_s", "ping_pong_s")


def _handover_from_args(args, default: str = "a3"):
    """The HandoverModel of ``--handover`` and its settings (``default`` when not given)."""
    from planner.settings import BEST_SINR, HandoverModel

    kind = args.handover or default
    given = {name: getattr(args, name) for name in HANDOVER_FLAGS if getattr(args, name, None) is not None}
    if kind == "best-sinr":
        if any(name != "ping_pong_s" for name in given):
            _refuse(args, [n for n in given if n != "ping_pong_s"], "the A3 settings apply to --handover a3")
        return HandoverModel(**{**BEST_SINR.to_dict(), **given})
    return HandoverModel(kind="a3", **given)


def _without_loop_guard(env, act, max_steps: int, guarded: list, graph, goal) -> dict:
    """What the policy flies by its argmax alone (the plan's path has the loop guard): whether it
    reaches the goal, its moves and cost [s] (None where it does not reach it), and whether it is
    the plan's path."""
    from planner.training import greedy_rollout

    path = greedy_rollout(env, act, max_steps, loop_guard=False)
    reached = tuple(path[-1]) == tuple(goal)
    return {"reached": reached, "moves": len(path) - 1, "same_path": path == guarded,
            "cost": graph.path_cost_s([graph.index(*c) for c in path]) if reached else None}


def _plan_with_policy(args, channel_map, graph):
    """(start, goal, path, extra, method) of ``plan --method policy``: a sinroute run folder, or a
    Stable-Baselines3 model .zip (read without unpickling, :mod:`planner.sb3`)."""
    if not args.policy:
        raise InputError("--method policy needs --policy RUN (a folder written by 'sinroute train', or a "
                         "Stable-Baselines3 model .zip)", key="--policy")
    from planner.env_config import EnvConfig, check_trained_map
    from planner.run_files import load_policy
    from planner.sb3 import is_sb3_zip, load_sb3_policy, observation_options
    from planner.training import greedy_rollout

    if is_sb3_zip(args.policy):
        family, obs_dim, num_actions, act = load_sb3_policy(args.policy)
        if num_actions != graph.num_actions:
            raise InputError(f"the model has {num_actions} actions; this map's env has {graph.num_actions}",
                             source=args.policy)
        options = observation_options(obs_dim, graph.layered)
        start = graph.check_cell(args.start or graph.default_cells()[0], "--start")
        goal = graph.check_cell(args.goal or graph.default_cells()[1], "--goal")
        from planner.env import UavGridEnv

        env = UavGridEnv(channel_map, start=start, goal=goal, weights=graph.weights, **options)
        path = greedy_rollout(env, act, EnvConfig().max_episode_steps)
        unguarded = _without_loop_guard(env, act, EnvConfig().max_episode_steps, path, graph, goal)
        assumption = (f"a Stable-Baselines3 model records no map; it is taken to have been trained on this one "
                      f"({channel_map.nx} x {channel_map.ny} cells{f' x {channel_map.nz} altitudes' if graph.layered else ''}"
                      f", {channel_map.num_tx} stations), which cannot be checked")
        note(f"sinroute: note: {args.policy}: {assumption}")
        extra = {"policy": str(args.policy), "algo": f"sb3-{family}", "observation": options,
                 "assumes": assumption, "without_loop_guard": unguarded}
        return start, goal, path, extra, f"policy:sb3-{family}"
    algo, env_config, act, obs_dim = load_policy(args.policy)
    check_trained_map(env_config, channel_map, source=args.policy, map_name=args.channels)
    start = graph.check_cell(args.start or env_config.start or graph.default_cells()[0], "--start")
    goal = graph.check_cell(args.goal or env_config.goal or graph.default_cells()[1], "--goal")
    trained_goal = graph.check_cell(env_config.goal or graph.default_cells()[1], "goal")
    if not (env_config.include_goal or getattr(act, "goal_conditioned", False)) and goal != trained_goal:
        raise InputError(f"the policy was trained to fly to {trained_goal} and does not see its goal; it cannot fly "
                         f"to {goal}: train a goal-conditioned policy for other goals", source=args.policy,
                         key="--goal")
    env_config = replace(env_config, start=start, goal=goal, weights=graph.weights.to_dict())
    env = env_config.make(channel_map)
    if env.observation_space.shape[0] != obs_dim:
        raise InputError("the policy's observation does not fit this map (another grid or number of "
                         "stations)", source=args.policy)
    path = greedy_rollout(env, act, env_config.max_episode_steps)
    extra = {"policy": str(args.policy), "algo": algo, "policy_trained_on": env_config.channel_map,
             "without_loop_guard": _without_loop_guard(env, act, env_config.max_episode_steps, path, graph, goal)}
    if env_config.trained_map is not None:  # the same grid (checked above); the same channels?
        extra["policy_map_unchanged"] = env_config.trained_map["sha256"] == channel_map.channels_sha256()
    return start, goal, path, extra, f"policy:{algo}"


def cmd_plan(args) -> int:
    from planner.exact import PLANNERS
    from planner.metrics import make_plan
    from raytrace.channelmap import ChannelMap

    if args.method != "policy" and args.policy:
        raise InputError("only with --method policy", key="--policy")
    if args.method != "vi":
        _refuse(args, ("reward", "gamma", "goal_bonus", "max_steps"), "these options set up --method vi")
    policy_file = None if not args.policy else (Path(args.policy) if Path(args.policy).is_file()
                                                else Path(args.policy) / "policy.pt")
    protect_inputs(files=[args.channels, policy_file])
    json_out = _out_suffix(args.json, (".json",), "--json", stdout=True) if args.json else None
    png_out = _out_suffix(args.png, (".png",), "--png", stdout=True) if args.png else None
    _stdout_outputs(json_out, png_out)
    constrained = args.max_time_ratio is not None or args.max_outage_s is not None
    if constrained and args.method != "optimal":
        raise InputError("--max-time-ratio and --max-outage-s plan the exact constrained optimum; leave --method "
                         "out", key="--max-time-ratio" if args.max_time_ratio is not None else "--max-outage-s")
    if args.max_time_ratio is not None and args.max_outage_s is not None:
        raise InputError("give --max-time-ratio (least outage within a time budget) or --max-outage-s (fastest "
                         "within an outage budget), not both", key="--max-outage-s")
    channel_map = _map_at_altitude(ChannelMap.load(args.channels), args.altitude_m, args.channels)
    # the learned planners and value iteration fly the best-SINR model they were made on, unless told
    handover = _handover_from_args(args, "best-sinr" if args.method in ("policy", "vi") else "a3")
    graph = _grid_of(channel_map, _weights_from_args(args), handover)
    extra = {}
    if args.method == "policy":
        start, goal, path, extra, method = _plan_with_policy(args, channel_map, graph)
    elif constrained:
        from planner.constrained import (
            fastest_within_outage,
            least_outage_within,
            shortest_route_time_s,
        )

        default_start, default_goal = graph.default_cells()
        start = graph.check_cell(args.start or default_start, "--start")
        goal = graph.check_cell(args.goal or default_goal, "--goal")
        threshold = _outage_threshold(args)
        if args.max_time_ratio is not None:
            path = least_outage_within(graph, start, goal, args.max_time_ratio, threshold)
            method = "least-outage"
            extra = {"max_time_ratio": args.max_time_ratio, "max_time_s": args.max_time_ratio *
                     shortest_route_time_s(graph, start, goal)}
        else:
            path = fastest_within_outage(graph, start, goal, args.max_outage_s, threshold)
            method = "fastest-within-outage"
            extra = {"max_outage_s": args.max_outage_s}
    else:
        default_start, default_goal = graph.default_cells()
        start = graph.check_cell(args.start or default_start, "--start")
        goal = graph.check_cell(args.goal or default_goal, "--goal")
        method = args.method
        if args.method == "vi":
            from planner.env_config import EnvConfig
            from planner.exact import rollout_policy, value_iteration

            reward = args.reward or "paper"
            gamma = 0.96 if args.gamma is None else args.gamma
            goal_bonus = 0.0 if args.goal_bonus is None else args.goal_bonus
            max_steps = 400 if args.max_steps is None else args.max_steps
            env = EnvConfig(channel_map=str(args.channels), start=start, goal=goal, reward=reward,
                            goal_bonus=goal_bonus, weights=graph.weights.to_dict()).make(channel_map)
            _, _, policy = value_iteration(env, gamma=gamma)
            path = rollout_policy(env, policy, max_steps)
            extra = {"reward": reward, "gamma": gamma, "goal_bonus": goal_bonus, "max_steps": max_steps}
        else:
            path = PLANNERS[args.method](graph, start, goal)
    plan = make_plan(
        graph, method, start, goal, path,
        outage_threshold_db=_outage_threshold(args),
        provenance={"channel_map": str(args.channels), "source": channel_map.meta.get("source"),
                    "sinroute_version": __version__, **extra},
    )
    if args.method in ("policy", "vi"):
        from planner.exact import optimal_path

        best = graph.path_cost_s([graph.index(*c) for c in optimal_path(graph, start, goal)])
        plan.metrics["optimal_cost"] = best
        plan.metrics["optimality_gap"] = plan.cost / best - 1.0 if plan.metrics["reached"] and best > 0 else None
        unguarded = (plan.provenance or {}).get("without_loop_guard")
        if unguarded is not None:
            unguarded["optimality_gap"] = unguarded["cost"] / best - 1.0 if unguarded["reached"] and best > 0 else None
    if json_out:
        plan.save_json(json_out)
    if png_out:
        from planner.plots import plot_sinr_paths

        plot_sinr_paths(channel_map, {method: plan.path}, png_out, start=start, goal=goal)
    if json_out != STDOUT:
        _emit(plan.to_dict())
    return 0


def _check_training_cells(graph, start, goal) -> None:
    if graph.num_cells < 2:
        raise InputError(f"the map has a single cell ({graph.nx} x {graph.ny}); training needs a start and a "
                         f"different goal")
    default_start, default_goal = graph.default_cells()
    start = graph.check_cell(start or default_start, "--start")
    goal = graph.check_cell(goal or default_goal, "--goal")
    if start == goal:
        raise InputError(f"the start and the goal are the same cell {start}; give different --start and --goal",
                         key="--goal")


def cmd_train(args) -> int:
    from planner import ac, ddqn
    from planner.env_config import EnvConfig, check_trained_map
    from planner.run_files import read_run_config

    modules = {"ac": (ac, ac.ACConfig), "ddqn": (ddqn, ddqn.DDQNConfig)}
    if args.resume:
        _refuse(args, ("channels", "algo", "reward", "goal_bonus", "preset", "critic", "network", "learners", "start",
                       "goal", "seed", "out",
                       "force", "every", *WEIGHT_FLAGS),
                "--resume continues a run with the settings it was started with (only --episodes may grow)")
        run = Path(args.resume)
        if not run.is_dir():
            raise InputError("not a training run (no such folder)", source=str(run))
        algo, config = read_run_config(run, {k: cls for k, (_, cls) in modules.items()})
        module = modules[algo][0]
        if args.episodes is not None:
            config = replace(config, episodes=args.episodes)
        from raytrace.channelmap import ChannelMap

        # the map the run trains on must still be readable, and the one it started on
        check_trained_map(config.env, ChannelMap.load(config.env.channel_map), same_channels=True, source=str(run),
                          map_name=config.env.channel_map)
    else:
        if not args.channels or not args.out:
            raise InputError("give CHANNELS and --out RUN (or --resume RUN)", key="train")
        from raytrace.channelmap import ChannelMap

        protect_inputs(files=[args.channels])
        channel_map = ChannelMap.load(args.channels)  # validates the file before any work
        channels = Path(args.channels).resolve()
        if args.every is not None and args.every > 1:
            channel_map = channel_map.subsample(args.every)  # the run trains on its own coarser copy
        graph = _grid_of(channel_map, _weights_from_args(args))
        _check_training_cells(graph, args.start, args.goal)
        algo = args.algo or "ac"
        if args.preset == "paper" and algo != "ac":
            raise InputError("the paper states hyperparameters for its actor-critic only (gamma, learning rates, "
                             "network); use --preset paper with --algo ac, or leave --preset out", key="--preset")
        if args.critic and algo != "ac":
            raise InputError("--critic chooses the actor-critic's critic; use it with --algo ac", key="--critic")
        if args.critic == "replay" and args.preset == "paper":
            raise InputError("the paper's actor-critic has the online critic; use --critic replay without "
                             "--preset paper", key="--critic")
        module, config_cls = modules[algo]
        if args.every is not None and args.every > 1:
            from infra.fileio import prepare_output_dir

            if (Path(args.out) / "config.json").exists() and not args.force:
                raise InputError(f"holds a training run; continue it with --resume {args.out}, or pass --force to "
                                 f"replace it", source=str(args.out))
            channels = prepare_output_dir(args.out, what="run folder", keep=True).resolve() / "channels.npz"
            channel_map.save(channels, immediate=True)
        env = EnvConfig(channel_map=str(channels), start=args.start, goal=args.goal,
                        reward=args.reward or "cost", goal_bonus=args.goal_bonus or 0.0,
                        weights=graph.weights.to_dict())
        seed = args.seed or 0
        config = config_cls.paper(env=env, seed=seed) if args.preset == "paper" else config_cls(env=env, seed=seed)
        if args.learners is not None and algo != "ac":
            raise InputError("several learners, the best flight kept, are the actor-critic's; use it with --algo ac",
                             key="--learners")
        if args.critic:
            config = replace(config, critic=args.critic)
        if args.network:
            if args.preset == "paper":
                raise InputError("the paper's networks are perceptrons; use --network without --preset paper",
                                 key="--network")
            if args.network == "vin" and args.critic == "online":
                raise InputError("the value-iteration network learns from replay: use --network vin without "
                                 "--critic online", key="--network")
            config = replace(config, network=args.network)
        if args.learners is not None:
            config = replace(config, learners=args.learners)
        if args.episodes is not None:
            config = replace(config, episodes=args.episodes)
        run = Path(args.out)
    # the progress bar with its ETA on stderr, also when stderr is not a terminal
    evaluation = module.train(config, run, resume=bool(args.resume), replace=bool(args.force), progress=True)
    m = evaluation["metrics"]
    _emit({"run": str(run), "algo": evaluation["algo"], "seed": config.seed, "episodes": evaluation["episodes"],
           "network": evaluation.get("network"),
           "train_seconds": evaluation["train_seconds"], "first_reach_episode": evaluation["first_reach_episode"],
           "reached": m["reached"], "cost": m["cost"], "optimal_cost": m["optimal_cost"],
           "optimality_gap": m["optimality_gap"], "without_loop_guard": m["without_loop_guard"],
           "avg_sinr_db": m["avg_sinr_db"], "handovers": m["handovers"],
           "distance_km": m["distance_km"], "select_policy": evaluation["select_policy"],
           "policy_episode": evaluation["policy_episode"], "last_policy": evaluation["last_policy"],
           **({"learner": evaluation["learner"], "learners": evaluation["learners"]} if "learners" in evaluation
              else {})})
    return 0


def cmd_pareto(args) -> int:
    from infra.fileio import prepare_output_dir
    from planner.pareto import pareto_front, write_pareto
    from raytrace.channelmap import ChannelMap

    protect_inputs(files=[args.channels])
    channel_map = ChannelMap.load(args.channels)
    weights = _weights_from_args(args)
    graph = _grid_of(channel_map, weights, _handover_from_args(args))
    default_start, default_goal = graph.default_cells()
    start = graph.check_cell(args.start or default_start, "--start")
    goal = graph.check_cell(args.goal or default_goal, "--goal")
    out = prepare_output_dir(args.out)
    threshold = _outage_threshold(args)
    result = pareto_front(graph, start, goal, threshold)
    write_pareto(result, out, {"channel_map": str(args.channels), "start": list(start), "goal": list(goal),
                               "outage_threshold_db": threshold, "handover": graph.handover.to_dict(),
                               "speed_mps": weights.speed_mps, "climb_mps": weights.climb_mps,
                               "descent_mps": weights.descent_mps, "sinroute_version": __version__})
    front = [{k: p[k] for k in ("flight_time_s", "outage_time_s", "handovers")} for p in result["points"]]
    _emit({"out": str(args.out), "points": len(front), "knee": result["knee"], "front": front})
    return 0


def cmd_import_insite(args) -> int:
    from raytrace.insite import import_insite

    protect_inputs(dirs=[args.folder])
    out = _out_suffix(args.out, (".npz",), "--out", stdout=True)
    channel_map = import_insite(args.folder, rx_set=args.rx_set, rx_sets=args.rx_sets, tx_sets=args.tx_sets,
                                tx_power_dbm=args.tx_power_dbm,
                                noise_figure_db=args.noise_figure_db, frequency_hz=args.frequency_hz,
                                bandwidth_hz=args.bandwidth_hz)
    if args.every is not None and args.every > 1:
        channel_map = channel_map.subsample(args.every)  # recorded in meta["subsampled"]
    channel_map.save(out)
    _emit({"out": str(out), **channel_map.summary(), "power_from": channel_map.meta["power_from"],
           "rx_set": channel_map.meta["rx_set"], "rx_sets": channel_map.meta.get("rx_sets"),
           "tx_sets": channel_map.meta["tx_sets"]})
    return 0


def cmd_compare_channels(args) -> int:
    from infra.fileio import prepare_output_dir
    from raytrace.channelmap import ChannelMap
    from raytrace.compare import write_comparison

    protect_inputs(files=[args.a, args.b])
    a, b = ChannelMap.load(args.a), ChannelMap.load(args.b)
    out = prepare_output_dir(args.out)
    metrics = write_comparison(a, b, out, labels=(Path(args.a).stem, Path(args.b).stem))
    _emit({"out": args.out, "common_cells": metrics["common_cells"], "rx_power": metrics["rx_power"],
           "sinr": metrics["sinr"], "serving_agreement": metrics["serving_agreement"]})
    return 0


def cmd_compare(args) -> int:
    from infra.fileio import prepare_output_dir
    from planner.compare_plans import (
        align,
        compare_plans,
        parse_pairs_file,
        random_pairs,
        write_report,
    )
    from raytrace.channelmap import ChannelMap

    given = sum(bool(x) for x in (args.pairs, args.random_pairs, args.start or args.goal))
    if given > 1:
        raise InputError("give --start/--goal, --pairs FILE or --random-pairs N, not several", key="--pairs")
    if args.seed is not None and not args.random_pairs:
        raise InputError("only with --random-pairs", key="--seed")
    protect_inputs(files=[args.a, args.b, args.pairs, *[Path(r) / "policy.pt" for r in args.policy or []]])
    a, b = align(ChannelMap.load(args.a), ChannelMap.load(args.b))
    graph = _grid_of(a)
    if args.pairs:
        pairs = parse_pairs_file(args.pairs, a.nx, a.ny)
    elif args.random_pairs:
        pairs = random_pairs(a.nx, a.ny, args.random_pairs, args.seed or 0,
                             open_cells=~a.blocked_layers[0] & ~b.blocked_layers[0])
    else:
        start, goal = graph.default_cells()
        pairs = [(graph.check_cell(args.start or start, "--start"), graph.check_cell(args.goal or goal, "--goal"))]
    out = prepare_output_dir(args.out)
    result = compare_plans(a, b, pairs, weights=_weights_from_args(args), policies=args.policy or [],
                           handover=_handover_from_args(args))
    write_report(result, out, labels=(Path(args.a).stem, Path(args.b).stem))
    _emit({"out": args.out, "pairs": len(pairs), "grid": result["grid"], "summary": result["summary"]})
    return 0


def cmd_export(args) -> int:
    from raytrace.channelmap import ChannelMap

    from . import exports

    outputs = {"geotiff": (".tif", ".tiff"), "geojson": (".geojson", ".json"), "kml": (".kml",), "qgc": (".plan",),
               "waypoints": (".waypoints", ".txt")}
    given = {name: getattr(args, name) for name in outputs if getattr(args, name)}
    if not given:
        raise InputError("give at least one of --geotiff, --geojson, --kml, --qgc, --waypoints", key="export")
    is_map = Path(args.input).suffix.lower() == ".npz"
    protect_inputs(files=[args.input, args.map])
    ceiling_m = exports.DEFAULT_CEILING_M if args.ceiling_m is None else args.ceiling_m
    extra = {}
    if is_map:
        _refuse(args, ("map", "geojson", "kml", "qgc", "waypoints", "ceiling_m"),
                "a channel map exports to --geotiff; plans export with the map they were made on (PLAN.json --map MAP)")
    elif not args.map:
        raise InputError("a plan exports with the map it was made on: give --map MAP", key="--map")
    for name, path in given.items():
        given[name] = _out_suffix(path, outputs[name], f"--{name}", stdout=name != "geotiff")
    _stdout_outputs(*given.values())
    channel_map = ChannelMap.load(args.input if is_map else args.map)
    channel_map.place("an export")
    written = []
    if "geotiff" in given:
        from infra.fileio import check_output

        for _, path in exports.geotiff_layers(channel_map, given["geotiff"]):
            check_output(path)
        written += exports.write_geotiff(channel_map, given["geotiff"])
    if not is_map:
        plan = exports.load_plan(args.input)
        name = plan.get("method") or Path(args.input).stem
        for key, writer in (("geojson", exports.write_geojson), ("kml", exports.write_kml)):
            if key in given:
                writer({name: plan}, channel_map, given[key], ceiling_m=ceiling_m)
                written.append(given[key])
        if "qgc" in given:
            exports.write_qgc_plan(plan, channel_map, given["qgc"], source=args.input, ceiling_m=ceiling_m)
            written.append(given["qgc"])
        if "waypoints" in given:
            exports.write_waypoints(plan, channel_map, given["waypoints"], source=args.input, ceiling_m=ceiling_m)
            written.append(given["waypoints"])
        extra = {"ceiling": exports.ceiling_report(plan, channel_map, ceiling_m, args.input)}
    _emit({"input": str(args.input), "crs": channel_map.crs, "written": written, **extra})
    return 0


def cmd_sweep(args) -> int:
    from infra.executor import executor_from_options

    from .sweep import run_sweep

    protect_inputs(files=[args.sweep])
    with executor_from_options(args.serial, args.num_cpus, args.address) as executor:
        rows, failed = run_sweep(args.sweep, args.out, executor)
    _emit({"out": str(args.out), "tasks": len(rows), "failed": failed,
           "resumed": sum(r["status"] == "ok (resumed)" for r in rows),
           "run_again": sum(r["status"] == "ok (run again)" for r in rows), "index": str(Path(args.out) / "index.csv")})
    if failed:
        first = next(r for r in rows if r["status"] == "failed")
        print(f"sinroute: {failed} of {len(rows)} tasks failed (see index.csv); the first, {first['task']}: "
              f"{first['error']}", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    if args.no_train and args.episodes is not None:
        raise InputError("sets the agents' training episodes; with --no-train no agent trains", key="--episodes")

    protect_inputs(files=[args.scenario, args.city])
    table = run_demo(Path(args.out), scenario_path=args.scenario, seed=args.seed or 0, city=args.city or "pisa-like",
                     train=not args.no_train, episodes=args.episodes, real_city=not args.no_real_city)
    _emit(table)
    return 0


# ---- parser -------------------------------------------------------------------------------


def _add_handover_options(parser: argparse.ArgumentParser) -> None:
    from planner.settings import HANDOVER_RANGES, HandoverModel

    defaults = HandoverModel()
    group = parser.add_argument_group("which station serves along the flight (recorded in every plan)")
    group.add_argument("--handover", choices=["a3", "best-sinr"],
                       help="a3: the serving station follows received power with an A3 offset and time to trigger, "
                            "as networks hand over (the default; best-sinr for --method policy and vi); best-sinr: "
                            "the station of best SINR in every cell, the paper's")
    for name, unit, what in (("a3_offset_db", "dB", "A3 offset plus hysteresis"),
                             ("time_to_trigger_s", "s", "time the A3 condition must hold"),
                             ("ping_pong_s", "s", "a handover back within this much flight time is a ping-pong")):
        low, high = HANDOVER_RANGES[name]
        group.add_argument(f"--{name.replace('_', '-')}", type=_float_range(low, high),
                           help=f"{what} [{unit}] (default {getattr(defaults, name):g})")


def _add_weight_options(parser: argparse.ArgumentParser) -> None:
    from planner.settings import DEFAULT_OUTAGE_THRESHOLD_DB, WEIGHT_RANGES, CostWeights

    defaults = CostWeights()

    def kind(name):
        low, high, low_open = WEIGHT_RANGES[name]
        return _float_range(low, high, low_open=low_open)

    group = parser.add_argument_group("cost of a move [s] (recorded in every plan)")
    group.add_argument("--speed-mps", type=kind("speed_mps"), help=f"UAV speed [m/s] (default {defaults.speed_mps:g})")
    group.add_argument("--w-handover-s", type=kind("w_handover_s"),
                       help=f"cost of a handover [s] (default {defaults.w_handover_s:g})")
    group.add_argument("--w-sinr-s-per-db", type=kind("w_sinr_s_per_db"),
                       help=f"cost per dB of SINR below the target in the cell entered [s/dB] "
                            f"(default {defaults.w_sinr_s_per_db:g})")
    group.add_argument("--sinr-target-db", type=kind("sinr_target_db"),
                       help=f"SINR target [dB] (default {defaults.sinr_target_db:g})")
    group.add_argument("--sinr-floor-db", type=kind("sinr_floor_db"),
                       help=f"SINR counted for cells without coverage [dB] (default {defaults.sinr_floor_db:g})")
    group.add_argument("--climb-mps", type=kind("climb_mps"),
                       help=f"climb speed between altitude layers [m/s] (default {defaults.climb_mps:g})")
    group.add_argument("--descent-mps", type=kind("descent_mps"),
                       help=f"descent speed between altitude layers [m/s] (default {defaults.descent_mps:g})")
    group.add_argument("--outage-threshold-db", type=_float_range(-100.0, 100.0),
                       help=f"SINR below which a cell counts as outage in the metrics [dB] "
                            f"(default {DEFAULT_OUTAGE_THRESHOLD_DB:g})")


def _add_force(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--force", action="store_true",
                        help=f"write into {what} even if it holds files sinroute did not write (inputs are never "
                             f"overwritten)")


def _add_executor_options(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--address", help=f"run the {what} on an existing Ray cluster (ray start --head prints its "
                                          f"address)")
    parser.add_argument("--num-cpus", type=_int_range(1, 4096), help="cores of the local Ray (default: all)")
    parser.add_argument("--serial", action="store_true",
                        help=f"no Ray: every one of the {what} in this process, one after another")


def build_parser() -> argparse.ArgumentParser:
    from maps.presets import PRESETS
    from planner.settings import (
        MAX_EPISODES,
        MAX_LEARNERS,
        MAX_PAIRS,
        MAX_ROLLOUT_STEPS,
        ONLINE_CRITIC_MAX_CELLS,
        VIN_MIN_CELLS,
    )

    parser = _Parser(prog="sinroute", description="sinroute: plan UAV flights through cellular coverage "
                     "(city -> channel map -> SINR- and handover-aware paths).")
    parser.add_argument("--version", action="version", version=f"sinroute {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("city", help="generate a procedural city, or read a real one, into a mesh")
    p.add_argument("--preset", choices=sorted(PRESETS), help="procedural city preset (default pisa-like)")
    p.add_argument("--seed", type=SEED, help="random seed (same seed, same file; default 0)")
    p.add_argument("--from", dest="sources", action="append", metavar="FILE",
                   help="read a city instead: .osm/.osm.gz/.osm.pbf, .geojson, Mitsuba .xml or sionna:NAME, "
                        "InSite .city/.ter (repeat --from for a project's .city and .ter), or any mesh")
    p.add_argument("--bbox", type=_floats(4, "lon_min,lat_min,lon_max,lat_max"), help="window (OSM, GeoJSON)")
    p.add_argument("--center", type=_floats(2, "lon,lat"), help="window centre (with --size-m)")
    p.add_argument("--size-m", type=_float_range(0.0, 1e6, low_open=True), help="window side [m] (with --center)")
    p.add_argument("--default-height-m", type=_float_range(0.0, 1000.0, low_open=True),
                   help="height of buildings without height or levels [m] (OSM, GeoJSON; default 10)")
    p.add_argument("--height-property", help="GeoJSON property holding the height [m] (default height)")
    p.add_argument("--crs", help="CRS of GeoJSON coordinates when the file does not say (default lon/lat)")
    p.add_argument("--origin", type=_floats(2, "easting,northing"),
                   help="local origin in the projected CRS [m] (default: the window's centre)")
    p.add_argument("--default-material", help="material of faces the source gives none (default concrete)")
    p.add_argument("--origin-lonlat", type=_lonlat, help="put the local (0, 0) of a city without a place of its own "
                                                          "(procedural, a mesh) at LON,LAT [deg] (the pisa-like "
                                                          "preset lies at Pisa by default)")
    p.add_argument("--out", required=True, help="output mesh: .glb, .ply or .obj ('-': GLB on stdout)")
    p.set_defaults(func=cmd_city)

    p = sub.add_parser("info", help="summarise a city mesh or a channel map (.npz) as JSON")
    p.add_argument("file")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("scenario", help="write the paper's scenario, one for any city (grid over its buildings, sites "
                                         "as operators place them), or check one")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--default", action="store_true", help="the paper's scenario")
    group.add_argument("--check", metavar="TOML", help="validate a scenario file and print it normalised")
    group.add_argument("--city", help="a scenario for this city (mesh, or any source 'city --from' reads): the grid "
                                      "over its built area in the altitude band, sites from --sites")
    p.add_argument("--sites", help="with --city: 'auto' (TR 38.901 hexagonal layout, each site on the tallest roof "
                                   "near it; the default), an OpenCelliD CSV, or GeoJSON points")
    p.add_argument("--layout", choices=["uma", "umi"], help="with --city: TR 38.901 urban macro (500 m apart, 25 m) "
                                                           "or micro (200 m, 10 m) (default uma)")
    p.add_argument("--isd-m", type=_float_range(10.0, 1e5), help="with --sites auto: inter-site distance [m] "
                                                                 "(default the layout's)")
    p.add_argument("--area", help="with --city: X0,Y0,X1,Y1 [m] in the city's projected CRS (its local frame if it has "
                                  "none), or a GeoJSON polygon (lon/lat) (default: the buildings' footprints)")
    p.add_argument("--cell-m", type=_float_range(0.5, 1e4), help="with --city: cell side [m] (default 50)")
    p.add_argument("--altitudes-m", help="with --city: LOW:HIGH:STEP or A,B,C above the ground [m] (default 30:120:15)")
    p.add_argument("--seed", type=SEED, help="with --sites auto: seed of the lattice's origin and rotation (default 0)")
    p.add_argument("--downtilt-deg", type=_float_range(-90.0, 90.0), help="with --city: sectors' downtilt [deg] "
                                                                         "(default 12, TR 38.901's)")
    p.add_argument("--site-power-dbm", type=_float_range(-100.0, 100.0),
                   help="with --city: power of a site, split between its sectors [dBm] (default 35)")
    p.add_argument("--mast-m", type=_float_range(0.0, 100.0), help="with --city: antennas above the roof [m] (default 3)")
    p.add_argument("--out", help="write to this file instead of stdout ('-': stdout)")
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("trace", help="trace a scenario through a city into a channel map")
    p.add_argument("--city", help="mesh file, preset name (pisa-like, the default), 'flat' (ground only), "
                                  "'empty' (free space), or any source 'city --from' reads")
    p.add_argument("--seed", type=SEED, help="seed of a preset city (default 0)")
    p.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    p.add_argument("--insite-project", metavar="DIR",
                   help="trace what a Wireless InSite project traced: its .city/.ter geometry and materials, "
                        "transmitters, receiver grid, frequency and max_reflections (instead of --city/--scenario)")
    p.add_argument("--rx-set", type=_int_range(0, 10**6),
                   help="with --insite-project: the receiver grid set (default: the largest)")
    p.add_argument("--max-reflections", type=_int_range(0, 3), help="override tracer.max_reflections (0 to 3)")
    p.add_argument("--origin-lonlat", type=_lonlat, help="put the local (0, 0) of a city without a place of its own "
                                                          "at LON,LAT [deg], so that the map can be exported")
    p.add_argument("--out", required=True, help="output channel map (.npz, or '-' for stdout)")
    p.add_argument("--receivers-from", metavar="FILE",
                   help="trace at the receivers of an InSite p2m file (power, pl, pg or paths; any generation) or of a "
                        "channel map, keeping their ids (meta receiver_ids), instead of the scenario's grid")
    p.add_argument("--p2m-dir", help="also write InSite-style outputs (power/pl/paths p2m, .txrx, .setup) into this "
                                     "new or sinroute-written folder")
    _add_force(p, "--p2m-dir")
    p.add_argument("--tile-cells", type=_int_range(2, 100_000),
                   help="trace in tiles of N x N cells, each with the transmitters and geometry within its reach, "
                        "in parallel, stitched into one map (for grids too large for one pass)")
    p.add_argument("--tile-margin-m", type=_float_range(0.0, 1e5),
                   help="geometry kept around each tile and its transmitters [m] (default 300)")
    _add_executor_options(p, "tiles")
    p.set_defaults(func=cmd_trace)

    p = sub.add_parser("plan", help="plan a path on a channel map")
    p.add_argument("channels", help="channel map (.npz)")
    p.add_argument("--method", choices=["optimal", "shortest", "fixed-altitude", "best-altitude", "policy", "vi"],
                   default="optimal",
                   help="optimal: least total cost (Dijkstra, in 3D on a layered map); shortest: fewest moves at the "
                        "start's altitude, ties by SINR; fixed-altitude: least cost with every horizontal move at the "
                        "start's altitude; best-altitude: the best such single altitude; policy: greedy roll-out of a "
                        "trained run (--policy); vi: value iteration on --reward")
    p.add_argument("--policy", metavar="RUN", help="training run folder or a Stable-Baselines3 model .zip (DQN, "
                   "PPO, A2C on observation xy or fourier), for --method policy")
    p.add_argument("--reward", choices=["cost", "paper"], help="reward of --method vi (default paper)")
    p.add_argument("--gamma", type=_float_range(0.0, 1.0, low_open=True),
                   help="discount of --method vi, in (0, 1] (default the paper's 0.96)")
    p.add_argument("--goal-bonus", type=_float_range(-1e9, 1e9),
                   help="paper reward where d + rho = 0 (--method vi; default 0)")
    p.add_argument("--max-steps", type=_int_range(1, MAX_ROLLOUT_STEPS), help="roll-out limit of --method vi (default 400)")
    p.add_argument("--start", type=_cell, help="IX,IY[,IZ] of the start cell (default: the paper's A; on a layered "
                                               "map IZ defaults to 0, the lowest layer, where a flight takes off)")
    p.add_argument("--goal", type=_cell, help="IX,IY[,IZ] of the goal cell (default: the paper's B, lowest layer)")
    p.add_argument("--altitude-m", type=_float_range(0.0, 2e4, low_open=True),
                   help="plan on the one layer of a layered map at this altitude above the ground [m]")
    p.add_argument("--json", help="write the plan to this JSON file ('-': stdout)")
    p.add_argument("--png", help="write a SINR map with the path to this PNG ('-': stdout)")
    p.add_argument("--max-time-ratio", type=_float_range(1.0, 100.0),
                   help="the exact flight of least outage time, then fewest handovers, within this many times the "
                        "shortest route's flight time (e.g. 1.2)")
    p.add_argument("--max-outage-s", type=_float_range(0.0, 1e7),
                   help="the exact fastest flight (then fewest handovers) with at most this many seconds of outage")
    _add_weight_options(p)
    _add_handover_options(p)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("import-insite", help="turn a Wireless InSite export folder into a channel map")
    p.add_argument("folder", help="folder with the p2m outputs (and the project's .txrx and .setup)")
    p.add_argument("--out", required=True, help="output channel map (.npz, or '-' for stdout)")
    p.add_argument("--rx-set", type=_int_range(0, 10**6), help="receiver set id (default: the one with most receivers)")
    p.add_argument("--rx-sets", type=_int_list, help="receiver grid sets sharing one x-y grid at different heights, "
                                                     "e.g. 23,9,10,11: stacked into altitude layers")
    p.add_argument("--tx-sets", type=_int_list, help="transmitter set ids, e.g. 1,2,3 (default: all)")
    p.add_argument("--tx-power-dbm", type=_float_range(-100.0, 100.0),
                   help="transmit power [dBm] when only pl/pg files exist and no .txrx says")
    p.add_argument("--noise-figure-db", type=_float_range(0.0, 50.0),
                   help="receiver noise figure [dB] (default: the .txrx's, else 0)")
    p.add_argument("--frequency-hz", type=_float_range(1e6, 1e12),
                   help="carrier frequency [Hz], for exports without the project's .setup (overrides it)")
    p.add_argument("--bandwidth-hz", type=_float_range(0.0, 1e12, low_open=True),
                   help="receiver bandwidth [Hz], for exports without the project's .setup (overrides it)")
    p.add_argument("--every", type=_int_range(1, 1000), help="keep every K-th receiver along x and y: a coarser grid "
                                                             "for a quick run (recorded in the map's meta)")
    p.set_defaults(func=cmd_import_insite)

    p = sub.add_parser("compare-channels", help="compare two channel maps on their common cells")
    p.add_argument("a", help="channel map A (.npz)")
    p.add_argument("b", help="channel map B (.npz)")
    p.add_argument("--out", required=True, help="output folder (metrics.json and PNGs)")
    _add_force(p, "--out")
    p.set_defaults(func=cmd_compare_channels)

    p = sub.add_parser("compare", help="plan on two maps of one scene and fly each plan on the other map")
    p.add_argument("a", help="channel map A (.npz), e.g. sinroute's traced channels")
    p.add_argument("b", help="channel map B (.npz), e.g. an imported InSite run")
    p.add_argument("--start", type=_cell)
    p.add_argument("--goal", type=_cell)
    p.add_argument("--pairs", help="file of (start, goal) pairs: JSON [[[sx,sy],[gx,gy]],...] or lines sx,sy,gx,gy")
    p.add_argument("--random-pairs", type=_int_range(1, MAX_PAIRS), help="this many random (start, goal) pairs")
    p.add_argument("--seed", type=SEED, help="seed of --random-pairs (default 0)")
    p.add_argument("--policy", action="append", metavar="RUN", help="also a trained policy (repeatable)")
    p.add_argument("--out", required=True, help="output folder (report.md, metrics.json, PNGs)")
    _add_force(p, "--out")
    _add_weight_options(p)
    _add_handover_options(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("train", help="train the paper's actor-critic or double DQN on a channel map")
    p.add_argument("channels", nargs="?", help="channel map (.npz); not needed with --resume")
    p.add_argument("--algo", choices=["ac", "ddqn"], help="algorithm (default ac)")
    p.add_argument("--reward", choices=["cost", "paper"],
                   help="cost: minus the planner's move cost (default); paper: SINR / (d + rho)")
    p.add_argument("--goal-bonus", type=_float_range(-1e9, 1e9), help="paper reward where d + rho = 0 (default 0)")
    p.add_argument("--preset", choices=["default", "paper"],
                   help="paper: the paper's hyperparameters taken literally (actor-critic only; see planner/ac.py)")
    p.add_argument("--critic", choices=["online", "replay"],
                   help="the actor-critic's critic: online (the paper's, the default on one altitude up to "
                        f"{ONLINE_CRITIC_MAX_CELLS} cells) "
                        "or replay (from a replay buffer, the default on larger grids and on a layered map; see "
                        "planner/ac.py)")
    p.add_argument("--network", choices=["mlp", "vin"],
                   help="the agents' networks: mlp (the paper's perceptrons) or vin (value-iteration networks that "
                        "learn a move's cost and plan with it; their policy plans any start and goal on the map); "
                        f"default: vin on grids of {VIN_MIN_CELLS} cells and more (see planner/vin.py)")
    p.add_argument("--learners", type=_int_range(1, MAX_LEARNERS),
                   help="independent learners, trained at once, the best flight kept (actor-critic only; default: "
                        "2 with the online critic on one altitude and with replay on larger grids, else 1; see "
                        "planner/ac.py)")
    p.add_argument("--start", type=_cell, help="IX,IY (default: the paper's A)")
    p.add_argument("--goal", type=_cell, help="IX,IY (default: the paper's B)")
    p.add_argument("--episodes", type=_int_range(1, MAX_EPISODES),
                   help="training episodes (default: the algorithm's for the map, MAP_DEFAULTS in planner/ac.py "
                        "and planner/ddqn.py)")
    p.add_argument("--seed", type=SEED, help="seed (default 0)")
    p.add_argument("--every", type=_int_range(1, 1000), help="train on every K-th cell along x and y (a coarser copy "
                                                             "of the map, kept in RUN/channels.npz): a quick run")
    p.add_argument("--out", metavar="RUN", help="new run folder to write")
    p.add_argument("--resume", metavar="RUN", help="continue a run from its checkpoint")
    p.add_argument("--force", action="store_true", help="replace a run already in --out (or write into a folder "
                                                        "that holds other files)")
    _add_weight_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("pareto", help="the exact Pareto front of flight time against outage time (with handovers), "
                                       "its knee marked")
    p.add_argument("channels", help="channel map (.npz)")
    p.add_argument("--start", type=_cell)
    p.add_argument("--goal", type=_cell)
    p.add_argument("--out", required=True, help="output folder (pareto.json, pareto.png)")
    _add_force(p, "--out")
    _add_weight_options(p)
    _add_handover_options(p)
    p.set_defaults(func=cmd_pareto)

    p = sub.add_parser("export", help="maps and plans for GIS and flight software: GeoTIFF, GeoJSON, KML, "
                                       "QGroundControl .plan, QGC WPL 110 waypoints")
    p.add_argument("input", help="a channel map (.npz), or a plan (.json) with --map")
    p.add_argument("--map", help="the channel map the plan was made on")
    p.add_argument("--geotiff", help="GeoTIFF of the map: SINR, serving station, power per station (one file per "
                                     "layer of a layered map: NAME_<altitude>m.tif)")
    p.add_argument("--geojson", help="the plan as a GeoJSON LineString in WGS 84 with its metrics ('-': stdout)")
    p.add_argument("--kml", help="the plan as KML for Google Earth ('-': stdout)")
    p.add_argument("--qgc", help="a QGroundControl mission (.plan): take off, corners, land ('-': stdout)")
    p.add_argument("--waypoints", help="the mission as a QGC WPL 110 file for ArduPilot ('-': stdout)")
    p.add_argument("--ceiling-m", type=_float_range(0.0, 1e5, low_open=True),
                   help="flight ceiling above the ground [m] a plan is checked against: a warning on stderr and in "
                        "the files' metadata where it flies higher (default 120, the EU open category's and "
                        "Part 107's)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("sweep", help="many scenes in one command: the product of a sweep file's axes, each map and "
                                      "its jobs a task, on a local Ray, a Ray cluster or serially")
    p.add_argument("sweep", help="sweep file (TOML; see scripts/sweeps/small.toml)")
    p.add_argument("--out", required=True, help="output folder (tasks/, index.csv); re-running resumes")
    _add_executor_options(p, "tasks")
    _add_force(p, "--out")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("demo", help="city -> channels -> optimal, shortest, actor-critic and double DQN paths -> "
                                     "pictures, Table II and report.md")
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--no-train", action="store_true", help="skip the two agents (exact planners only, a few seconds)")
    p.add_argument("--no-real-city", action="store_true",
                   help="skip part 3 (Sionna RT's Florence with sites placed as operators do, A3 handovers)")
    p.add_argument("--episodes", type=_int_range(1, MAX_EPISODES),
                   help="training episodes of each agent (default: each agent's default)")
    p.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    p.add_argument("--city", help="as for 'trace' (default pisa-like)")
    p.add_argument("--seed", type=SEED, help="seed of the procedural city (default 0)")
    _add_force(p, "--out")
    p.set_defaults(func=cmd_demo)
    for name, command in sub.choices.items():
        command.set_defaults(_command_parser=command)
    return parser


def _refuse_empty(args) -> None:
    """An empty string is never a value: ``--out ""`` or ``--crs ""`` is refused, not taken
    for an option left out (which would then write into the current folder, or assume a CRS)."""
    command = getattr(args, "_command_parser", None)
    for action in command._actions if command is not None else ():
        value = getattr(args, action.dest, None)
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, str) and not v.strip() for v in values):
            flag = action.option_strings[-1] if action.option_strings else action.metavar or action.dest.upper()
            raise InputError("an empty string is not a value; give one, or leave the option out", key=flag)


# ---- running a command ----------------------------------------------------------------------


_TERMINATED: list[bool] = []


def _on_sigterm(signum, frame):
    """SIGTERM, turned into the KeyboardInterrupt every library unwinds from (Ray's waits included,
    where another exception would be lost), so that temporary files are removed on the way out;
    :func:`main` then says "terminated"."""
    _TERMINATED.append(True)
    raise KeyboardInterrupt


def _os_error_line(exc: OSError) -> str:
    """``<file>: <what the system said>`` (e.g. Permission denied, No space left on device)."""
    reason = exc.strerror or str(exc)
    return f"{exc.filename}: {reason}" if exc.filename is not None else reason


def _print_results(stdout_taken: bool) -> None:
    """Print the command's results on stdout (on stderr when a file went to stdout); a closed or
    full stdout is an OSError naming it, so that a result nobody received never exits 0."""
    stream, name = (sys.stderr, "standard error") if stdout_taken else (sys.stdout, "standard output")
    if stream is None:
        raise OSError(errno.EBADF, "is closed; sinroute prints its result there", name)
    try:
        for text in _RESULTS:
            print(text, file=stream)
        stream.flush()
    except OSError as exc:
        if exc.filename is None and not isinstance(exc, BrokenPipeError):
            exc.filename = name
        raise


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a bad flag (its one line is printed)
        return int(exc.code or 0)
    except BrokenPipeError:
        return 141
    except OSError as exc:  # the help or version text could not be printed
        if sys.stderr is not None:
            print(f"sinroute: error: {_os_error_line(exc)}", file=sys.stderr)
        return 2
    _RESULTS.clear()
    _TERMINATED.clear()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if _in_main_thread() else None
    previous_unraisable, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    previous_stderr = sys.stderr
    if sys.stderr is not None:
        sys.stderr = _LineTracking(sys.stderr)
    try:
        with collecting() as notes, output_policy(force=bool(getattr(args, "force", False))):
            with output_transaction() as transaction:
                _refuse_empty(args)
                code = args.func(args)
                stdout_taken = any(target == STDOUT for _, target, _ in transaction.pending)
            say(notes)  # the command succeeded: its notes and warnings, then its result
        _print_results(stdout_taken)
        return code
    except SinrouteError as exc:
        _say(f"sinroute: error: {' '.join(str(exc).split())}")  # one line, whatever it quotes
        return 2
    except RecursionError:
        _say("sinroute: error: an input is nested too deeply to read")
        return 2
    except BrokenPipeError:
        # the reader went away (``| head``): nothing left to say, and nobody to say it to
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as exc:
        _say(f"sinroute: error: {_os_error_line(exc)}")
        return 2
    except MemoryError:
        _say("sinroute: error: out of memory; try a smaller grid, fewer rays (tracer.rays_per_tx) or fewer "
             "reflections")
        return 2
    except KeyboardInterrupt:
        if _TERMINATED:
            _say("sinroute: terminated")
            return 143
        _say("sinroute: interrupted")
        return 130
    finally:
        sys.stderr = previous_stderr
        sys.unraisablehook = previous_unraisable
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _end_progress_bars() -> None:
    """Close the progress bars a failed or interrupted command left open, so that its last line
    starts a line of its own (a bar ends with a carriage return, not a newline)."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", None) or ()):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 - a bar that cannot close is no reason to lose the error line
            pass


class _LineTracking:
    """Standard error as it is, remembering whether what was last written to it ended a line."""

    def __init__(self, stream):
        self._stream = stream
        self.at_line_start = True

    def write(self, text):
        written = self._stream.write(text)
        if text:
            self.at_line_start = text.endswith("\n")
        return written

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _say(line: str) -> None:
    """The one line of a failed, interrupted or terminated command, on stderr, on a line of its
    own (after a progress bar, which ends with a carriage return)."""
    _end_progress_bars()
    if sys.stderr is None:
        return
    if not getattr(sys.stderr, "at_line_start", True):
        sys.stderr.write("\n")
    print(line, file=sys.stderr)


def _unraisable(hook, deliver=None):
    """sys.unraisablehook for an interrupt raised inside a finaliser (Ctrl-C or SIGTERM while a
    library's object is collected), which Python would print as a traceback and then drop, so
    that the command would run on: the signal is delivered again (``deliver``, default
    :func:`signal.raise_signal`), to be raised where the command runs. Other unraisable errors
    go to ``hook``."""

    def unraisable(info):
        if isinstance(info.exc_value, KeyboardInterrupt):
            (deliver or signal.raise_signal)(signal.SIGTERM if _TERMINATED else signal.SIGINT)
            return
        hook(info)

    return unraisable


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())

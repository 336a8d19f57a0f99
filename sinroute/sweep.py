"""`sinroute sweep`: many scenes in one command, on one machine or a Ray cluster.

A sweep file (TOML) names the axes; their product is the set of maps, and each map can carry jobs:

    [sweep]      name (optional)
    [[city]]     preset + seeds = [0, 1], or source = "file" / "sionna:NAME" (with, for OSM and
                 GeoJSON, center_lonlat = [lon, lat] and size_m); one table per city entry
    [scenario]   file = "s.toml" (optional: the paper's scenario)
    [[variant]]  name and any of: altitude_m, altitudes_m, antenna ("isotropic" or "sectors"),
                 downtilt_deg (of the sectors), max_reflections, rays_per_tx; none: the scenario as it is
    [plans]      planners = ["optimal", "shortest", ...], pairs = [[[sx, sy], [gx, gy]], ...]
                 (optional; default the paper's A and B)
    [train]      algos = ["ac", "ddqn"], seeds = [0, 1], episodes (optional)
    [compare]    real = "real.npz" (optional: plans on each map flown on that map)

Every key is checked before anything runs: unknown keys and empty axes are errors naming the key.
Each map is one task (city, trace, plans, compare); each (map, algo, seed) training another, run
once its map exists. Tasks run on :mod:`infra.executor` (a local Ray, an existing cluster, or
serially); the results do not depend on how: maps and plans are byte-identical.

The output folder gets ``tasks/<task>/`` per task (its spec, map, plans, runs, ``task.json``)
and ``index.csv``, one row per task (axis values, status, seconds, peak memory, median SINR,
coverage, plan costs, training gap, error). Re-running the same command skips the tasks that
finished with the same content; a failed task is recorded with its error and the others go on.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import shutil
import sys
import tomllib
from pathlib import Path

from infra.errors import InputError, SinrouteError, is_finite_number, short_repr
from infra.fileio import (LOCK_NAME, TMP_MARK, json_text, prepare_output_dir, protect_inputs, read_bytes,
                         require_file, write_text_atomic)
from maps.sionna import SIONNA_PREFIX, sionna_scene_path
from maps.sources import source_kind
from planner.runs import DEFAULTS_REVISION

from . import __version__

TABLES = {"sweep": {"name"}, "city": {"preset", "seeds", "source", "center_lonlat", "size_m"},
          "scenario": {"file"}, "variant": {"name", "altitude_m", "altitudes_m", "antenna", "downtilt_deg",
                                              "max_reflections", "rays_per_tx"},
          "plans": {"planners", "pairs"}, "train": {"algos", "seeds", "episodes"}, "compare": {"real"}}
INDEX_COLUMNS = ("task", "kind", "city", "city_seed", "variant", "algo", "train_seed", "status", "seconds",
                 "peak_mb", "median_sinr_db", "coverage", "optimal_cost_s", "shortest_cost_s", "train_reached",
                 "train_gap", "error")
MAX_TASKS = 10_000


# ---- reading a sweep ---------------------------------------------------------------------------


def _fail(message: str, source: str, key: str):
    raise InputError(message, source=source, key=key)


def _list(value, source: str, key: str, kind, *, allow_empty: bool = False) -> list:
    if not isinstance(value, list) or (not value and not allow_empty):
        _fail("must be a non-empty list" if not allow_empty else "must be a list", source, key)
    if not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
        _fail(f"must hold {kind.__name__ if isinstance(kind, type) else 'values'} only, got {value!r}", source, key)
    return value


def read_sweep(path: str | Path) -> dict:
    """The sweep file, checked: every table and key known, every axis non-empty, every value of
    its kind; relative file names resolved against the sweep file's folder."""
    from raytrace.scenario import load_scenario
    from raytrace.tracer import check_trace_fits

    source = str(path)
    try:
        data = tomllib.loads(read_bytes(path).decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid TOML: {exc}", source=source) from None
    except RecursionError:
        raise InputError("not a sweep: tables nested too deeply", source=source) from None
    base = Path(path).resolve().parent
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        _fail(f"unknown table; allowed: {', '.join(TABLES)}", source, unknown[0])
    for table, keys in TABLES.items():
        many = table in ("city", "variant")
        entries = data.get(table, [] if many else {})
        if many and not isinstance(entries, list):
            _fail(f"must be an array of tables ([[{table}]]), one per entry", source, table)
        if not many and not isinstance(entries, dict):
            _fail(f"must be one table ([{table}]), not {'an array of tables' if isinstance(entries, list) else 'a value'}",
                  source, table)
        for k, entry in enumerate(entries if isinstance(entries, list) else [entries]):
            where = f"{table}[{k}]" if isinstance(entries, list) else table
            if not isinstance(entry, dict):
                _fail("must be a table", source, where)
            extra = sorted(set(entry) - keys)
            if extra:
                _fail(f"unknown key; allowed: {', '.join(sorted(keys))}", source, f"{where}.{extra[0]}")
    name = (data.get("sweep") or {}).get("name", Path(path).stem)
    if not (isinstance(name, str) and 0 < len(name) <= 200 and name.isprintable()):
        _fail(f"must be a printable name of up to 200 characters, got {short_repr(name)}", source, "sweep.name")
    cities = data.get("city")
    if not isinstance(cities, list) or not cities:
        _fail("at least one [[city]] table is needed", source, "city")
    city_entries = []
    for k, entry in enumerate(cities):
        where = f"city[{k}]"
        if ("preset" in entry) == ("source" in entry):
            _fail("give preset (with seeds) or source, one of them", source, where)
        if "preset" in entry:
            from maps.procedural import PRESETS

            if not isinstance(entry["preset"], str) or entry["preset"] not in PRESETS:
                _fail(f"unknown preset; known: {', '.join(sorted(PRESETS))}", source, f"{where}.preset")
            for key in ("center_lonlat", "size_m"):
                if key in entry:
                    _fail("a window cuts an OSM or GeoJSON source; a procedural city has none", source,
                          f"{where}.{key}")
            seeds = _seeds(entry.get("seeds", [0]), source, f"{where}.seeds")
            city_entries += [{"preset": entry["preset"], "seed": s} for s in seeds]
        else:
            if "seeds" in entry:
                _fail("seeds pick procedural cities; a source is one city", source, f"{where}.seeds")
            text = entry["source"]
            if not isinstance(text, str) or not text.strip():
                _fail(f"must be a file name or sionna:NAME, got {short_repr(text)}", source, f"{where}.source")
            resolved = text if text.startswith(SIONNA_PREFIX) else str((base / text).resolve())
            try:  # the file is there, and a regular one, before anything runs
                if text.startswith(SIONNA_PREFIX):
                    sionna_scene_path(text[len(SIONNA_PREFIX):])
                else:
                    require_file(resolved, label=text)
            except InputError as exc:
                raise InputError(str(exc), source=source, key=f"{where}.source") from None
            city = {"source": resolved}
            if "center_lonlat" in entry or "size_m" in entry:
                if source_kind(resolved) not in ("osm", "geojson"):
                    _fail(f"a window cuts an OSM or GeoJSON source; {text} is not one", source,
                          f"{where}.center_lonlat")
                center = entry.get("center_lonlat")
                size = entry.get("size_m")
                if not (isinstance(center, list) and len(center) == 2 and all(is_finite_number(v) for v in center)
                        and -180 <= center[0] <= 180 and -80 <= center[1] <= 84):
                    _fail(f"must be [lon, lat] in degrees, lon -180..180 and lat -80..84 (the UTM range), got "
                          f"{short_repr(center)}", source, f"{where}.center_lonlat")
                if not (is_finite_number(size) and 0 < size <= 1e6):
                    _fail(f"must be a window side in metres above 0 and at most 1e6, given with center_lonlat, "
                          f"got {short_repr(size)}", source, f"{where}.size_m")
                city.update(center_lonlat=[float(v) for v in center], size_m=float(size))
            city_entries.append(city)
    scenario_file = (data.get("scenario") or {}).get("file")
    if scenario_file is not None:
        if not isinstance(scenario_file, str):
            _fail("must be a file name", source, "scenario.file")
        scenario_file = str((base / scenario_file).resolve())
        load_scenario(scenario_file)  # checked now, before anything runs
    variants = data.get("variant") or [{"name": "base"}]
    names, variant_scenarios = [], []
    for k, variant in enumerate(variants):
        where = f"variant[{k}]"
        name = variant.get("name")
        if not isinstance(name, str) or not name or not all(c.isalnum() or c in "-_." for c in name):
            _fail("every variant needs a name of letters, digits, - _ .", source, f"{where}.name")
        names.append(name)
        if variant.get("antenna", "isotropic") not in ("isotropic", "sectors"):
            _fail("must be 'isotropic' or 'sectors'", source, f"{where}.antenna")
        # every value checked before anything runs, with what 'trace' checks
        variant_scenarios.append(_variant_scenario(variant, scenario_file, source, where))
        try:
            variant_scenarios[-1].check_supported()
            check_trace_fits(variant_scenarios[-1])
        except SinrouteError as exc:
            raise InputError(" ".join(str(exc).split()), source=source, key=where) from None
    if len(set(names)) != len(names):
        _fail("variant names must be distinct", source, "variant.name")
    plans = data.get("plans") or {}
    planners = _list(plans.get("planners", ["optimal", "shortest"]), source, "plans.planners", str)
    from planner.exact import PLANNERS

    for name in planners:
        if name not in PLANNERS:
            _fail(f"unknown planner {name!r}; known: {', '.join(PLANNERS)}", source, "plans.planners")
    if len(set(planners)) != len(planners):
        _fail(f"the planners must be distinct, got {planners!r}", source, "plans.planners")
    pairs = plans.get("pairs")
    if pairs is not None:
        _list(pairs, source, "plans.pairs", list)
        for k, pair in enumerate(pairs):
            if not (len(pair) == 2 and all(isinstance(c, list) and len(c) in (2, 3) and all(
                    isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in c) for c in pair)):
                _fail(f"pair {k}: each pair is [[sx, sy], [gx, gy]] (or with iz), got {short_repr(pair)}", source,
                      "plans.pairs")
            for scenario, variant in zip(variant_scenarios, variants):
                grid = scenario.grid
                top = (grid.nx, grid.ny, grid.nz)
                for cell in pair:
                    if len(cell) == 3 and grid.nz == 1 and cell[2] != 0:
                        _fail(f"pair {k}: {cell} has a layer, and variant {variant['name']!r} flies one altitude",
                              source, "plans.pairs")
                    if any(v >= t for v, t in zip(cell, top)):
                        _fail(f"pair {k}: cell {cell} is outside the {' x '.join(map(str, top[:len(cell)]))} grid "
                              f"of variant {variant['name']!r}", source, "plans.pairs")
                if pair[0] == pair[1]:
                    _fail(f"pair {k}: the start and the goal are the same cell", source, "plans.pairs")
    train = data.get("train")
    if train is not None:
        algos = _list(train.get("algos", ["ac"]), source, "train.algos", str)
        if any(a not in ("ac", "ddqn") for a in algos):
            _fail("algos are 'ac' and 'ddqn'", source, "train.algos")
        if len(set(algos)) != len(algos):
            _fail(f"the algos must be distinct, got {algos!r}", source, "train.algos")
        seeds = _seeds(train.get("seeds", [0]), source, "train.seeds")
        episodes = train.get("episodes")
        if episodes is not None and not (isinstance(episodes, int) and not isinstance(episodes, bool)
                                         and 1 <= episodes <= 10_000_000):
            _fail("must be an integer from 1 to 10000000", source, "train.episodes")
        train = {"algos": algos, "seeds": seeds, "episodes": episodes}
    compare = data.get("compare")
    if compare is not None:
        real = compare.get("real")
        if not isinstance(real, str):
            _fail("must be a channel map file", source, "compare.real")
        compare = {"real": str((base / real).resolve())}
        from raytrace.channelmap import ChannelMap

        try:
            real_map = ChannelMap.load(compare["real"])
        except InputError as exc:
            raise InputError(str(exc), source=source, key="compare.real") from None
        for scenario, variant in zip(variant_scenarios, variants):
            why = _shares_cells(real_map, scenario.grid)
            if why:
                _fail(f"{real}: {why} with variant {variant['name']!r}'s grid; its plans could not be flown on it",
                      source, "compare.real")
    count = len(city_entries) * len(variants) * (1 + (len(train["algos"]) * len(train["seeds"]) if train else 0))
    if count > MAX_TASKS:
        _fail(f"the sweep has {count} tasks; at most {MAX_TASKS}", source, "sweep")
    return {"name": name, "cities": city_entries,
            "scenario_file": scenario_file, "variants": variants,
            "plans": {"planners": planners, "pairs": pairs}, "train": train, "compare": compare}


def _seeds(value, source: str, key: str) -> list[int]:
    seeds = _list(value, source, key, int)
    if any(not 0 <= s < 2 ** 32 for s in seeds) or len(set(seeds)) != len(seeds):
        _fail(f"seeds must be distinct integers from 0 to 2**32 - 1, got {short_repr(seeds)}", source, key)
    return seeds


def _shares_cells(real, grid) -> str | None:
    """Why the map ``real`` shares no cell with the scenario's ``grid`` (None when it does): its
    cells must have the grid's size and centres on the grid's within 1 % of a cell."""
    import numpy as np

    if not real.is_grid:
        return "it holds receiver points, not a grid"
    if real.nx > 1 or real.ny > 1:
        if not np.isclose(real.cell_m, grid.cell_m, rtol=1e-3):
            return f"its cells are {real.cell_m:g} m, not {grid.cell_m:g} m"
    tolerance = 0.01 * grid.cell_m
    common = [np.any(np.abs(np.subtract.outer(axis, own)) <= tolerance) for axis, own in
              ((real.x_m, grid.x_m), (real.y_m, grid.y_m))]
    return None if all(common) else "it shares no cell"


def _variant_scenario(variant: dict, scenario_file: str | None, source: str, where: str):
    """The scenario of a variant: the base scenario with the variant's keys applied and checked."""
    from raytrace.scenario import default_scenario, load_scenario, scenario_from_dict, sectorised

    scenario = load_scenario(scenario_file) if scenario_file else default_scenario()
    data = scenario.to_dict()
    grid, tracer = data["grid"], data["tracer"]
    if "altitude_m" in variant:
        grid.pop("altitudes_m", None)
        grid["altitude_m"] = variant["altitude_m"]
    if "altitudes_m" in variant:
        grid.pop("altitude_m", None)
        grid["altitudes_m"] = variant["altitudes_m"]
    for key in ("max_reflections", "rays_per_tx"):
        if key in variant:
            tracer[key] = variant[key]
    try:
        scenario = scenario_from_dict(data, source=f"{source} {where}")
    except InputError as exc:
        raise InputError(str(exc)) from None
    if variant.get("antenna", "isotropic") == "sectors":
        downtilt = variant.get("downtilt_deg", 10.0)
        if isinstance(downtilt, bool) or not isinstance(downtilt, (int, float)) or not -90 <= downtilt <= 90:
            _fail("must be a number of degrees from -90 to 90", source, f"{where}.downtilt_deg")
        scenario = sectorised(scenario, downtilt_deg=float(downtilt))
    return scenario


# ---- tasks ----------------------------------------------------------------------------------------


def _city_label(city: dict) -> str:
    if "preset" in city:
        return f"{city['preset']}-{city['seed']}"
    return Path(city["source"].replace("sionna:", "sionna_")).stem


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:12]


def plan_tasks(sweep: dict, source: str) -> tuple[list[dict], list[dict]]:
    """(map tasks, training tasks): every spec holds everything its task needs and a ``digest``
    of its content (with the sinroute version), which names its folder and decides resumes."""
    maps, trainings = [], []
    for city in sweep["cities"]:
        for k, variant in enumerate(sweep["variants"]):
            scenario = _variant_scenario(variant, sweep["scenario_file"], source, f"variant[{k}]")
            spec = {"kind": "map", "city": city, "variant": variant["name"], "scenario": scenario.to_dict(),
                    "plans": sweep["plans"], "compare": sweep["compare"], "version": __version__}
            spec["digest"] = _digest(spec)
            spec["task"] = f"map-{_city_label(city)}-{variant['name']}-{spec['digest']}"
            maps.append(spec)
            for algo in (sweep["train"] or {}).get("algos", []):
                for seed in sweep["train"]["seeds"]:
                    train = {"kind": "train", "map_task": spec["task"], "algo": algo, "seed": seed,
                             "episodes": sweep["train"]["episodes"], "version": __version__,
                             "defaults": DEFAULTS_REVISION}
                    train["digest"] = _digest(train)
                    train["task"] = f"train-{_city_label(city)}-{variant['name']}-{algo}-{seed}-{train['digest']}"
                    train.update(city=city, variant=variant["name"])
                    trainings.append(train)
    return maps, trainings


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _outputs_of(folder: Path) -> dict[str, str]:
    """``{path relative to the task folder: SHA-256}`` of every file a task wrote (not its
    ``task.json``, written after, nor temporaries)."""
    return {str(p.relative_to(folder)): _file_sha256(p) for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.is_symlink() and p.name != "task.json" and TMP_MARK not in p.name
            and p.name != LOCK_NAME}


def _finished(folder: Path, digest: str) -> tuple[dict | None, str | None]:
    """(the record of a task that finished with this content and whose outputs are all there as
    it wrote them, None) or (None, why it must run again); (None, None) for a task never finished."""
    record = folder / "task.json"
    if not record.exists():
        return None, None
    try:
        data = json.loads(read_bytes(record, max_bytes=64 * 2 ** 20).decode("utf-8"))
    except (InputError, UnicodeDecodeError, ValueError, RecursionError):
        return None, "its task.json is not valid JSON"
    if not isinstance(data, dict) or not isinstance(data.get("metrics"), dict) or not isinstance(
            data.get("outputs"), dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                  for k, v in data["outputs"].items()):
        return None, "its task.json is not a record sinroute wrote (status, digest, metrics, outputs)"
    if data.get("status") != "ok" or data.get("digest") != digest:
        return None, "it was run with other settings" if data.get("digest") != digest else "it did not finish"
    for name, sha in data["outputs"].items():
        path = folder / name
        if folder.resolve() not in path.resolve().parents:
            return None, f"its task.json names a file outside its folder ({name!r})"
        if not path.is_file():
            return None, f"{name} is missing"
        if _file_sha256(path) != sha:
            return None, f"{name} is not the file the task wrote (its content changed)"
    return data, None


def run_map_task(spec: dict, folder: str) -> dict:
    """One map: the city, the trace, the plans (and the comparison) into ``folder``; returns the
    row's metrics. A pure function of ``spec``: the same spec gives the same files."""
    import numpy as np

    from maps.procedural import procedural_city
    from maps.sources import SourceOptions, city_from_sources
    from planner.exact import PLANNERS
    from planner.graph import GridGraph
    from planner.metrics import make_plan
    from raytrace.scenario import scenario_from_dict
    from raytrace.tracer import trace

    folder = Path(folder)
    city_spec = spec["city"]
    if "preset" in city_spec:
        city = procedural_city(city_spec["preset"], seed=city_spec["seed"])
    else:
        window = None
        if "center_lonlat" in city_spec:
            from maps.geo import Window

            window = Window(center=tuple(city_spec["center_lonlat"]), size_m=city_spec["size_m"])
        city = city_from_sources([city_spec["source"]], SourceOptions(window=window))
    scenario = scenario_from_dict(spec["scenario"], source=spec["task"])
    channel_map = trace(city, scenario, progress=False)
    channel_map.save(folder / "channels.npz", immediate=True)
    sinr = channel_map.sinr_db[np.isfinite(channel_map.sinr_db)]
    metrics = {"median_sinr_db": float(np.median(sinr)) if sinr.size else None,
               "coverage": float(np.mean(channel_map.serving >= 0))}
    graph = GridGraph(channel_map)
    pairs = spec["plans"]["pairs"] or [graph.default_cells()]
    for name in spec["plans"]["planners"]:
        costs = []
        for k, (start, goal) in enumerate(pairs):
            start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
            plan = make_plan(graph, name, start, goal, PLANNERS[name](graph, start, goal),
                             provenance={"task": spec["task"], "sinroute_version": __version__})
            plan.save_json(folder / f"plan_{name}_{k}.json")
            costs.append(plan.cost)
        metrics[f"{name}_cost_s"] = float(np.mean(costs))
    if spec["compare"]:
        from planner.compare_plans import compare_plans, write_report
        from raytrace.channelmap import ChannelMap

        real = ChannelMap.load(spec["compare"]["real"])
        result = compare_plans(channel_map, real, [(graph.check_cell(s, "start"), graph.check_cell(g, "goal"))
                                                    for s, g in pairs])
        write_report(result, folder / "compare", labels=("traced", "real"))
        metrics["compare_median_regret"] = result["summary"]["optimal"]["median_regret_on_B"]
    return metrics


def run_train_task(spec: dict, folder: str, channels: str) -> dict:
    """One training on a map task's channels into ``folder/run``; returns its greedy metrics."""
    from planner.runs import _train
    from planner.runs import TrainingTask

    _, evaluation = _train(TrainingTask(spec["algo"], channels, str(Path(folder) / "run"), spec["seed"],
                                        spec["episodes"]))
    m = evaluation["metrics"]
    return {"train_reached": m["reached"], "train_gap": m["optimality_gap"]}


def _task_call(kind: str, spec: dict, folder: str, channels: str | None = None) -> dict:
    """What a worker runs: the task, then its ``task.json`` (status and metrics)."""
    folder_path = Path(folder)
    folder_path.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder_path / "spec.json", json_text(spec) + "\n", immediate=True)
    metrics = run_map_task(spec, folder) if kind == "map" else run_train_task(spec, folder, channels)
    write_text_atomic(folder_path / "task.json", json_text({"status": "ok", "digest": spec["digest"],
                                                              "metrics": metrics,
                                                              "outputs": _outputs_of(folder_path)}) + "\n",
                      immediate=True)
    return metrics


# ---- running a sweep -------------------------------------------------------------------------------


def run_sweep(path: str | Path, out: str | Path, executor) -> tuple[list[dict], int]:
    """Read, check and run the sweep ``path`` into ``out``; returns the index rows and the number
    of failed tasks."""
    source = str(path)
    sweep = read_sweep(path)
    map_specs, train_specs = plan_tasks(sweep, source)
    # the sweep's own inputs are never written over, nor is a folder that holds one an output
    protect_inputs(files=[sweep["scenario_file"], (sweep["compare"] or {}).get("real"),
                          *[c["source"] for c in sweep["cities"] if "source" in c and
                            not c["source"].startswith(SIONNA_PREFIX)]])
    executor.start()  # a cluster that cannot be joined is refused before the folder is made
    out = prepare_output_dir(out, what="sweep folder", keep=True)
    tasks_dir = prepare_output_dir(out / "tasks", what="sweep folder", keep=True)
    rows, rerun = {}, set()

    def run_stage(specs: list[dict], kind: str, channels_of=None):
        todo = []
        for spec in specs:
            folder = tasks_dir / spec["task"]
            done, damaged = _finished(folder, spec["digest"])
            if damaged is not None:
                print(f"sinroute: note: task {spec['task']}: {damaged}; running it again", file=sys.stderr)
                shutil.rmtree(folder)  # a task's folder holds what it wrote, nothing else
                rerun.add(spec["task"])
            if done is not None:  # the seconds and memory of the run that did it
                cost = [v if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0
                        for v in (done.get("seconds", 0.0), done.get("peak_mb", 0.0))]
                rows[spec["task"]] = _row(spec, "ok (resumed)", done.get("metrics", {}), *cost, None)
            elif channels_of is not None and channels_of(spec) is None:
                rows[spec["task"]] = _row(spec, "skipped", {}, 0.0, 0.0, "its map task failed")
            else:
                todo.append(spec)
        calls = [(kind, spec, str(tasks_dir / spec["task"]), channels_of(spec) if channels_of else None)
                 for spec in todo]
        for spec, result in zip(todo, executor.map(_task_call, calls, desc=f"{kind} tasks")):
            record = tasks_dir / spec["task"] / "task.json"
            if not result.ok:
                # a failed task leaves no task.json, so a re-run tries it again
                record.unlink(missing_ok=True)
            elif record.is_file():  # what the run cost, for the index of a resumed sweep
                done = json.loads(record.read_text())
                write_text_atomic(record, json_text({**done, "seconds": round(result.seconds, 3),
                                                     "peak_mb": round(result.peak_mb, 1)}) + "\n")
            status = ("ok (run again)" if spec["task"] in rerun else "ok") if result.ok else "failed"
            rows[spec["task"]] = _row(spec, status, result.value or {}, result.seconds, result.peak_mb, result.error)

    run_stage(map_specs, "map")
    map_ok = {spec["task"]: str(tasks_dir / spec["task"] / "channels.npz") for spec in map_specs
              if rows[spec["task"]]["status"].startswith("ok")}
    if train_specs:
        run_stage(train_specs, "train", channels_of=lambda spec: map_ok.get(spec["map_task"]))
    ordered = [rows[spec["task"]] for spec in (*map_specs, *train_specs)]
    write_text_atomic(out / "index.csv", _csv(ordered))
    write_text_atomic(out / "sweep.json", json_text({"sweep": source, "name": sweep["name"], "tasks": len(ordered),
                                                      "failed": sum(r["status"] == "failed" for r in ordered),
                                                      "backend": executor.backend,
                                                      "sinroute_version": __version__}) + "\n")
    return ordered, sum(r["status"] == "failed" for r in ordered)


def _row(spec: dict, status: str, metrics: dict, seconds: float, peak_mb: float, error: str | None) -> dict:
    city = spec["city"]
    row = {"task": spec["task"], "kind": spec["kind"], "city": city.get("preset") or city.get("source"),
           "city_seed": city.get("seed"), "variant": spec["variant"], "algo": spec.get("algo"),
           "train_seed": spec.get("seed") if spec["kind"] == "train" else None, "status": status,
           "seconds": round(seconds, 3), "peak_mb": round(peak_mb, 1), "error": error}
    for key in INDEX_COLUMNS:
        if key not in row:
            value = metrics.get(key)
            row[key] = round(value, 6) if isinstance(value, float) else value
    return row


def _csv(rows: list[dict]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=INDEX_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in INDEX_COLUMNS})
    return buffer.getvalue()

#!/usr/bin/env python
"""Tiled traces on the executor: throughput, scaling, memory, and a city-scale map end to end.

Cases:

- **throughput**: the default city (pisa-like) on a 40 x 40 grid of 25 m cells at 150 m, depth 2,
  in 16 tiles of 10 x 10 cells, on a local Ray with 1 and with 2 workers: wall time, tasks per
  second, cells per second, scaling efficiency (t1 / (2 t2)) and peak memory per worker; beside
  the untiled trace of the same grid in one process.
- **city-5km**: the ``city-5km`` preset (5 km x 5 km, 25 sites) with
  ``scripts/scenarios/city_5km.toml`` (200 x 200 cells of 25 m): the city's generation (first and
  cached), the tiled trace (tiles of ``--tile-cells``, 2 workers), exact planning across it
  (corner to corner and the default cells) and, with ``--untiled``, the untiled trace in one
  process and the largest difference between the two.
- **monaco**: the whole Monaco OSM extract (``../shared/data/osm/monaco.osm.gz``) with the
  paper's radio and a site every 800 m on open ground, 25 m cells over the city, tiled.

Timings are wall clock on this machine (2 cores); run it alone.

    python scripts/bench_tiles.py [--cases throughput,city-5km,monaco] [--tile-cells 50] [--untiled]
                                  [--out runs/bench_tiles]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MONACO = ROOT.parent / "shared" / "data" / "osm" / "monaco.osm.gz"


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def throughput(args) -> dict:
    from infra.executor import Executor
    from maps.procedural import procedural_city
    from raytrace.scenario import default_scenario
    from raytrace.tiles import trace_tiled
    from raytrace.tracer import trace

    city = procedural_city("pisa-like", seed=0)
    scenario = default_scenario()
    scenario = replace(scenario, grid=replace(scenario.grid, nx=40, ny=40, cell_m=25.0, x0_m=12.5, y0_m=12.5))
    started = time.perf_counter()
    whole = trace(city, scenario, progress=False)
    untiled_s = time.perf_counter() - started
    out = {"cells": scenario.num_rx, "tiles": 16, "untiled_s": round(untiled_s, 2), "untiled_peak_mb": round(_peak_mb())}
    for workers in (1, 2):
        with Executor("ray", num_cpus=workers) as executor:
            executor.map(abs, [(-1,)] * workers, progress=False)  # start Ray and its workers first
            started = time.perf_counter()
            tiled = trace_tiled(city, scenario, 10, executor=executor, progress=False)
            seconds = time.perf_counter() - started
        both = np.isfinite(whole.rx_power_dbm) & np.isfinite(tiled.rx_power_dbm)
        out[f"workers_{workers}"] = {
            "seconds": round(seconds, 2), "tasks_per_s": round(16 / seconds, 2),
            "cells_per_s": round(scenario.num_rx / seconds, 1),
            "peak_mb_per_worker": tiled.meta["tiles"]["peak_mb_per_worker"],
            "seconds_per_tile": tiled.meta["tiles"]["seconds_per_tile"],
            "max_diff_db": float(np.abs(whole.rx_power_dbm[both] - tiled.rx_power_dbm[both]).max()),
        }
    out["scaling_efficiency"] = round(out["workers_1"]["seconds"] / (2 * out["workers_2"]["seconds"]), 2)
    return out


def _plan_times(channel_map) -> dict:
    from planner.exact import optimal_path
    from planner.graph import GridGraph

    started = time.perf_counter()
    graph = GridGraph(channel_map)
    out = {"graph_s": round(time.perf_counter() - started, 2)}
    corners = [(0, 0), (graph.nx - 1, graph.ny - 1)]
    for name, (start, goal) in (("corner_to_corner", corners), ("default_cells", graph.default_cells())):
        started = time.perf_counter()
        path = optimal_path(graph, start, goal)
        out[name] = {"seconds": round(time.perf_counter() - started, 2), "moves": len(path) - 1}
    return out


def _tiled(city, scenario, args, out: dict, name: str):
    """The tiled trace on a local Ray with 2 workers, timed into ``out`` and saved as ``name``."""
    from infra.executor import Executor
    from raytrace.tiles import trace_tiled

    with Executor("ray", num_cpus=2) as executor:
        started = time.perf_counter()
        tiled = trace_tiled(city, scenario, args.tile_cells, executor=executor, progress=True)
        out["tiled_s"] = round(time.perf_counter() - started, 2)
    out["tiles"] = tiled.meta["tiles"]
    tiled.save(args.out / name)
    return tiled


def city_5km(args) -> dict:
    from maps.procedural import procedural_city
    from raytrace.scenario import load_scenario
    from raytrace.tracer import trace

    out = {}
    started = time.perf_counter()
    city = procedural_city("city-5km", seed=0)
    out["city_s"] = round(time.perf_counter() - started, 2)
    started = time.perf_counter()
    procedural_city("city-5km", seed=0)
    out["city_cached_s"] = round(time.perf_counter() - started, 2)
    out["triangles"], out["buildings"] = city.num_faces, city.num_buildings
    scenario = load_scenario(ROOT / "scripts" / "scenarios" / "city_5km.toml")
    tiled = _tiled(city, scenario, args, out, "city_5km.npz")
    sinr = tiled.sinr_db[np.isfinite(tiled.sinr_db)]
    out["median_sinr_db"] = round(float(np.median(sinr)), 2)
    out["planning"] = _plan_times(tiled)
    if args.untiled:
        started = time.perf_counter()
        whole = trace(city, scenario, progress=True)
        out["untiled_s"] = round(time.perf_counter() - started, 2)
        out["untiled_peak_mb"] = round(_peak_mb())
        both = np.isfinite(whole.rx_power_dbm) & np.isfinite(tiled.rx_power_dbm)
        difference = np.abs(whole.rx_power_dbm[both] - tiled.rx_power_dbm[both])
        out["tiled_vs_untiled"] = {"max_db": round(float(difference.max()), 4),
                                   "p99_db": round(float(np.percentile(difference, 99)), 4),
                                   "one_sided": int((np.isfinite(whole.rx_power_dbm)
                                                     != np.isfinite(tiled.rx_power_dbm)).sum()),
                                   "sinr_max_db": round(float(np.nanmax(np.abs(whole.sinr_db - tiled.sinr_db))), 4)}
    return out


def monaco(args) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    from crosscheck_sionna import open_ground_sites

    from maps.osm import city_from_osm
    from raytrace.scenario import Transmitter, default_scenario

    started = time.perf_counter()
    city = city_from_osm(MONACO)
    out = {"city_s": round(time.perf_counter() - started, 2), "triangles": city.num_faces,
           "buildings": city.num_buildings}
    (x0, y0, _), (x1, y1, _) = city.bounds_m
    targets = [(x, y) for x in np.arange(x0 + 400.0, x1, 800.0) for y in np.arange(y0 + 400.0, y1, 800.0)]
    sites = []
    for target in targets:  # open ground near each target, where there is any
        try:
            sites.append(open_ground_sites(city, [target])[0])
        except SystemExit:
            continue
    base = default_scenario()
    cell = 25.0
    nx, ny = int((x1 - x0) // cell), int((y1 - y0) // cell)
    scenario = replace(base, tx=tuple(Transmitter(f"m{k + 1}", float(x), float(y)) for k, (x, y) in enumerate(sites)),
                       grid=replace(base.grid, nx=nx, ny=ny, cell_m=cell, x0_m=float(x0 + cell / 2),
                                    y0_m=float(y0 + cell / 2)))
    out.update({"sites": len(sites), "grid": [nx, ny], "extent_m": [round(x1 - x0), round(y1 - y0)]})
    tiled = _tiled(city, scenario, args, out, "monaco_whole.npz")
    out["coverage"] = round(float(np.isfinite(tiled.sinr_db).mean()), 3)
    out["planning"] = _plan_times(tiled)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="throughput,city-5km,monaco")
    parser.add_argument("--tile-cells", type=int, default=50)
    parser.add_argument("--untiled", action="store_true", help="also trace city-5km untiled and compare")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_tiles")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cases = {"throughput": throughput, "city-5km": city_5km, "monaco": monaco}
    results = {}
    for name in args.cases.split(","):
        results[name] = cases[name](args)
        print(name, json.dumps(results[name]), flush=True)
    (args.out / "bench_tiles.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

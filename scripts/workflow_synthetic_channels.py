#!/usr/bin/env python
"""Workflow 1: generate synthetic city channels.

A procedural city (one per seed) or a real one (any source ``sinroute city --from`` reads: an OSM
or GeoJSON file, ``sionna:NAME``, InSite .city/.ter, a mesh) -> traced channel maps at several
flight altitudes, with the scenario of your choice (default: the paper's). For every (city,
altitude) it writes ``<city>_<altitude>m.npz`` and a SINR heatmap PNG, and ``index.json`` listing
them with their SINR range, coverage and trace time; it prints where everything went. Each map is
a task on the executor of ``sinroute sweep`` (a local Ray on every core, ``--address`` for a
cluster, ``--serial`` for none).

    python scripts/workflow_synthetic_channels.py --seeds 0,1,2 --altitudes 100,150 --out runs/synthetic
    python scripts/workflow_synthetic_channels.py --city sionna:munich --scenario s.toml --altitudes 150
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _numbers(text: str, kind, option: str) -> list:
    from infra.errors import InputError

    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"expected comma-separated numbers, got {text!r}", key=option) from None
    if not values:
        raise InputError("give at least one value", key=option)
    return values


def trace_one(city_spec: str, seed: int, scenario, label: str, out: str) -> dict:
    """One (city, altitude) map: traced, saved with its SINR picture; its index entry."""
    from planner.plots import plot_sinr_paths
    from raytrace.tracer import resolve_city, trace

    city = resolve_city(city_spec, scenario, seed=seed)
    altitude = scenario.grid.altitude_m
    started = time.perf_counter()
    channel_map = trace(city, scenario, progress=False)
    seconds = time.perf_counter() - started
    stem = f"{label}_{altitude:g}m"
    channel_map.save(Path(out) / f"{stem}.npz")
    plot_sinr_paths(channel_map, {}, Path(out) / f"{stem}.png", title=f"{label}, {altitude:g} m")
    sinr = channel_map.sinr_db
    return {"city": label, "seed": seed, "altitude_m": altitude, "channels": f"{stem}.npz", "picture": f"{stem}.png",
            "trace_seconds": round(seconds, 3), "coverage": float(np.mean(channel_map.serving >= 0)),
            "sinr_db_range": [float(np.nanmin(sinr)), float(np.nanmax(sinr))]}


def run(args) -> dict:
    from infra.errors import InputError
    from maps.procedural import PRESETS
    from raytrace.scenario import default_scenario, load_scenario

    scenario = load_scenario(args.scenario) if args.scenario else default_scenario()
    if args.max_reflections is not None:
        scenario = replace(scenario, tracer=replace(scenario.tracer, max_reflections=args.max_reflections))
    if args.grid:
        values = _numbers(args.grid, float, "--grid")
        if len(values) != 3 or values[0] < 1 or values[1] < 1 or values[2] <= 0:
            raise InputError(f"expected nx,ny,cell_m (two counts >= 1 and a size > 0), got {args.grid!r}", key="--grid")
        nx, ny, cell = values
        scenario = replace(scenario, grid=replace(scenario.grid, nx=int(nx), ny=int(ny), cell_m=cell))
    altitudes = _numbers(args.altitudes, float, "--altitudes")
    if any(a <= 0 for a in altitudes):
        raise InputError("altitudes must be > 0 m", key="--altitudes")
    seeds = _numbers(args.seeds, int, "--seeds") if args.city in PRESETS else [0]
    out = Path(args.out)
    from infra.executor import executor_from_options, first_error
    from infra.fileio import prepare_output_dir, write_json_atomic

    out = prepare_output_dir(out)
    tasks = []
    for seed in seeds:
        label = f"{args.city}-seed{seed}" if args.city in PRESETS else Path(args.city.replace(":", "_")).stem
        for altitude in altitudes:
            s = replace(scenario, grid=replace(scenario.grid, altitude_m=altitude))
            s.check_supported()
            tasks.append({"city_spec": args.city, "seed": seed, "scenario": s, "label": label, "out": str(out)})
    # one task per (city, altitude) on the executor of ``sinroute sweep`` (local Ray, --address, --serial)
    with executor_from_options(args.serial, args.num_cpus, args.address) as executor:
        results = executor.map(trace_one, tasks, desc="maps")
    error = first_error(results)
    if error is not None:
        raise InputError(f"a map failed: {error}")
    entries = [r.value for r in results]
    for entry in entries:
        print(f"{Path(entry['channels']).stem}: traced in {entry['trace_seconds']:.2f} s, SINR "
              f"{entry['sinr_db_range'][0]:.1f} .. {entry['sinr_db_range'][1]:.1f} dB, coverage "
              f"{100 * entry['coverage']:.0f} %", flush=True)
    index = {"city": args.city, "scenario": scenario.to_dict(), "maps": entries}
    write_json_atomic(out / "index.json", index)
    print(f"channel maps, pictures and index.json in {out}/")
    return index


def main(argv=None) -> int:
    from infra.errors import SinrouteError

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", default="pisa-like", help="preset name (one city per seed) or a city source")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds of a preset city (default 0)")
    parser.add_argument("--altitudes", default="150", help="comma-separated flight altitudes [m] (default 150)")
    parser.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    parser.add_argument("--grid", help="nx,ny,cell_m overriding the scenario's grid")
    parser.add_argument("--max-reflections", type=int, help="override tracer.max_reflections (0 to 3)")
    parser.add_argument("--out", default="runs/synthetic")
    parser.add_argument("--address", help="run the maps on an existing Ray cluster")
    parser.add_argument("--num-cpus", type=int, help="cores of the local Ray (default: all)")
    parser.add_argument("--serial", action="store_true", help="no Ray: one map after another in this process")
    args = parser.parse_args(argv)
    try:
        run(args)
    except SinrouteError as exc:
        print(f"workflow_synthetic_channels: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

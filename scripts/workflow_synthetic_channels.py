#!/usr/bin/env python
"""Workflow 1: generate synthetic city channels.

A procedural city (one per seed) or a real one (any source ``sinroute city --from`` reads: an OSM
or GeoJSON file, ``sionna:NAME``, InSite .city/.ter, a mesh) -> traced channel maps at several
flight altitudes, with the scenario of your choice (default: the paper's). For every (city,
altitude) it writes ``<city>_<altitude>m.npz`` and a SINR heatmap PNG, and ``index.json`` listing
them with their SINR range, coverage and trace time; it prints where everything went.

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
    from maps.errors import InputError

    try:
        values = [kind(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"expected comma-separated numbers, got {text!r}", key=option) from None
    if not values:
        raise InputError("give at least one value", key=option)
    return values


def run(args) -> dict:
    from maps.errors import InputError
    from maps.procedural import PRESETS
    from planner.plots import plot_sinr_paths
    from raytrace.scenario import default_scenario, load_scenario
    from raytrace.tracer import resolve_city, trace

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
    from maps.fileio import prepare_output_dir, write_json_atomic

    out = prepare_output_dir(out)
    entries = []
    for seed in seeds:
        city = resolve_city(args.city, scenario, seed=seed)
        label = f"{args.city}-seed{seed}" if args.city in PRESETS else Path(args.city.replace(":", "_")).stem
        for altitude in altitudes:
            s = replace(scenario, grid=replace(scenario.grid, altitude_m=altitude))
            s.check_supported()
            started = time.perf_counter()
            channel_map = trace(city, s, progress=False)
            seconds = time.perf_counter() - started
            stem = f"{label}_{altitude:g}m"
            channel_map.save(out / f"{stem}.npz")
            plot_sinr_paths(channel_map, {}, out / f"{stem}.png", title=f"{label}, {altitude:g} m")
            sinr = channel_map.sinr_db
            entries.append({"city": label, "seed": seed, "altitude_m": altitude, "channels": f"{stem}.npz",
                            "picture": f"{stem}.png", "trace_seconds": round(seconds, 3),
                            "coverage": float(np.mean(channel_map.serving >= 0)),
                            "sinr_db_range": [float(np.nanmin(sinr)), float(np.nanmax(sinr))]})
            print(f"{stem}: traced in {seconds:.2f} s, SINR {entries[-1]['sinr_db_range'][0]:.1f} .. "
                  f"{entries[-1]['sinr_db_range'][1]:.1f} dB, coverage {100 * entries[-1]['coverage']:.0f} %", flush=True)
    index = {"city": args.city, "scenario": scenario.to_dict(), "maps": entries}
    write_json_atomic(out / "index.json", index)
    print(f"channel maps, pictures and index.json in {out}/")
    return index


def main(argv=None) -> int:
    from maps.errors import SinrouteError

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--city", default="pisa-like", help="preset name (one city per seed) or a city source")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds of a preset city (default 0)")
    parser.add_argument("--altitudes", default="150", help="comma-separated flight altitudes [m] (default 150)")
    parser.add_argument("--scenario", help="scenario TOML (default: the paper's)")
    parser.add_argument("--grid", help="nx,ny,cell_m overriding the scenario's grid")
    parser.add_argument("--max-reflections", type=int, help="override tracer.max_reflections (0 to 3)")
    parser.add_argument("--out", default="runs/synthetic")
    args = parser.parse_args(argv)
    try:
        run(args)
    except SinrouteError as exc:
        print(f"workflow_synthetic_channels: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

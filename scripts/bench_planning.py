#!/usr/bin/env python
"""Benchmark the exact planners on large grids, single-altitude and layered.

Maps are synthetic (a ChannelMap built from smooth random received powers of five stations, so
that SINR varies as on a traced map), plus a map of uniform SINR on which every monotone path
ties (the tie-break's worst case). Timed: building the grid graph and its move costs, and
``optimal`` (Dijkstra in 3D) and ``shortest`` from one corner to the other. Target (altitude
issue): exact 3D planning on 200 x 200 x 10 cells in under 5 s.

    python scripts/bench_planning.py [--out runs/bench_planning]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

CASES = [
    {"nx": 200, "ny": 200, "nz": 1, "kind": "varied"},
    {"nx": 200, "ny": 200, "nz": 10, "kind": "varied"},
    {"nx": 1000, "ny": 1000, "nz": 1, "kind": "varied"},
    {"nx": 1000, "ny": 1000, "nz": 1, "kind": "uniform"},
]


def synthetic_map(nx: int, ny: int, nz: int, kind: str, seed: int = 0):
    """Five stations over an nx x ny grid of 10 m cells, ``nz`` layers 15 m apart from 30 m."""
    from raytrace.channelmap import ChannelMap
    from raytrace.physics import thermal_noise_dbm

    rng = np.random.default_rng(seed)
    x, y = 5.0 + 10.0 * np.arange(nx), 5.0 + 10.0 * np.arange(ny)
    altitude = 30.0 + 15.0 * np.arange(nz)
    sites = rng.uniform([0, 0], [x[-1], y[-1]], size=(5, 2))
    gx, gy = np.meshgrid(x, y)
    power = np.empty((5, nz, ny, nx))
    for t, (sx, sy) in enumerate(sites):
        for iz, h in enumerate(altitude):
            distance = np.sqrt((gx - sx) ** 2 + (gy - sy) ** 2 + (h - 25.0) ** 2)
            power[t, iz] = 23.0 - 61.4 - 20.0 * np.log10(distance) + 3.0 * np.sin(gx / 37.0 + t) * np.cos(gy / 53.0)
    if kind == "uniform":
        power[:] = -80.0
        power[1:] = -np.inf
    layered = nz > 1
    return ChannelMap(x_m=x, y_m=y, z_m=altitude if layered else altitude[0],
                      rx_power_dbm=power if layered else power[:, 0], tx_names=[f"t{i}" for i in range(5)],
                      tx_xyz_m=np.column_stack([sites, np.full(5, 25.0)]), tx_power_dbm=np.full(5, 23.0),
                      frequency_hz=28e9, bandwidth_hz=400e6, noise_figure_db=3.0,
                      noise_dbm=thermal_noise_dbm(400e6, 3.0), altitude_m=altitude if layered else None,
                      meta={"source": "synthetic"})


def run_case(case: dict) -> dict:
    from planner.exact import optimal_path, shortest_path
    from planner.graph import GridGraph

    channel_map = synthetic_map(**case)
    started = time.perf_counter()
    graph = GridGraph(channel_map)
    u, v = graph.edges
    graph.move_cost_s(u, v)
    built = time.perf_counter() - started
    start = (0, 0, 0) if graph.layered else (0, 0)
    goal = (graph.nx - 1, graph.ny - 1, graph.nz - 1) if graph.layered else (graph.nx - 1, graph.ny - 1)
    started = time.perf_counter()
    optimal = optimal_path(graph, start, goal)
    optimal_s = time.perf_counter() - started
    started = time.perf_counter()
    shortest = shortest_path(graph, start, goal)
    shortest_s = time.perf_counter() - started
    return {**case, "cells": graph.num_cells, "edges": int(len(u)), "graph_s": built, "optimal_s": optimal_s,
            "shortest_s": shortest_s, "optimal_moves": len(optimal) - 1, "shortest_moves": len(shortest) - 1}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench_planning"))
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from infra.fileio import prepare_output_dir, write_json_atomic

    print(f"{'grid':>16} {'kind':>8} {'cells':>9} {'edges':>9} {'graph s':>8} {'optimal s':>9} {'shortest s':>10}")
    rows = []
    for case in CASES:
        row = run_case(case)
        rows.append(row)
        print(f"{row['nx']:>5} x {row['ny']:>4} x {row['nz']:>2} {row['kind']:>8} {row['cells']:>9} {row['edges']:>9} "
              f"{row['graph_s']:>8.2f} {row['optimal_s']:>9.2f} {row['shortest_s']:>10.2f}", flush=True)
    out = prepare_output_dir(args.out)
    write_json_atomic(out / "bench_planning.json", {"cases": rows})
    print(f"wrote {out / 'bench_planning.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

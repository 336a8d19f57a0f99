#!/usr/bin/env python
"""Benchmark the tracer: how its time, paths and memory grow with depth, scene and receivers.

Cases (each in its own process, so peak memory (ru_maxrss) is the case's own; the first trace of
the process is timed, after ``gc.collect()``, so that a collection of the garbage the imports
left does not fall inside it):

- the default scenario (pisa-like city, 5 gNBs, 20 x 20 receivers at 150 m) at depth 0, 1, 2, 3;
- Sionna's ``florence`` scene, five transmitters 25 m above open ground, the same grid, depth 2;
- the default city and gNBs with a 100 x 100 receiver grid (10 m cells), depth 2;
- the default scenario with seven altitude layers (30, 45, ..., 120 m) traced in one run, depth 2,
  against the same grid at one altitude: the per-transmitter work (candidate face sequences
  from the rays) is shared by all layers, so 7 layers cost well under 7 single traces;
- with edge diffraction (``[tracer] diffraction = true``: D, and R-D, D-R from depth 1): the
  default scenario at depth 0, 1 and 2, ``florence`` at depth 2, the 100 x 100 grid at depth 2.

Printed per case: scene, triangles, planar faces, transmitters, receivers, depth, diffraction,
seconds (the trace alone; kernels are compiled at install and cached), paths, peak MB; and a
JSON summary. Where Sionna RT is installed (``--sionna auto``, the default), the cases on a Sionna
scene are also traced by Sionna RT's PathSolver in the same run, on the same transmitters and
receivers (``scripts/crosscheck_sionna.py``'s set-up: isotropic V antennas, LoS and specular
reflection, diffraction where the case has it, ``samples_per_src`` 1e6), each in its own process
after sinroute's: the Sionna column is its warm call (the second; the first compiles), and the
ratio is Sionna's time over sinroute's. Targets: the default demo at depth 2 stays under 5 s (issue "ray tracer"), with
diffraction too (issue 13).

    python scripts/bench_trace.py [--rays 100000] [--sionna auto|no] [--out runs/bench_trace]
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

CASES = [
    {"scene": "pisa-like", "depth": 0}, {"scene": "pisa-like", "depth": 1}, {"scene": "pisa-like", "depth": 2},
    {"scene": "pisa-like", "depth": 3}, {"scene": "sionna:florence", "depth": 2},
    {"scene": "pisa-like", "depth": 2, "grid": 100},
    {"scene": "pisa-like", "depth": 2, "layers": [120.0]},
    {"scene": "pisa-like", "depth": 2, "layers": [30.0, 45.0, 60.0, 75.0, 90.0, 105.0, 120.0]},
    {"scene": "pisa-like", "depth": 0, "diffraction": True}, {"scene": "pisa-like", "depth": 1, "diffraction": True},
    {"scene": "pisa-like", "depth": 2, "diffraction": True}, {"scene": "sionna:florence", "depth": 2, "diffraction": True},
    {"scene": "pisa-like", "depth": 2, "grid": 100, "diffraction": True},
]
LAYER_CASES = (6, 7)  # the one-altitude and seven-layer rows compared at the end


def run_case(case: dict, rays: int) -> dict:
    from maps.procedural import procedural_city
    from maps.sources import city_from_sources
    from raytrace.faces import planar_faces
    from raytrace.scenario import Grid, Transmitter, default_scenario
    from raytrace.tracer import warm_up
    from raytrace.tracer import trace

    warm_up()
    scenario = default_scenario()
    if case["scene"] == "pisa-like":
        city = procedural_city("pisa-like", seed=0)
    else:
        sys.path.insert(0, str(Path(__file__).parent))
        from crosscheck_sionna import TARGETS, open_ground_sites

        city = city_from_sources([case["scene"]])
        sites = open_ground_sites(city, TARGETS)
        scenario = replace(scenario, grid=Grid(x0_m=-475.0, y0_m=-475.0),
                           tx=tuple(Transmitter(f"t{i}", float(x), float(y)) for i, (x, y) in enumerate(sites)))
    if "grid" in case:
        n = case["grid"]
        scenario = replace(scenario, grid=replace(scenario.grid, nx=n, ny=n, cell_m=1000.0 / n,
                                                  x0_m=500.0 / n, y0_m=500.0 / n))
    if "layers" in case:
        scenario = replace(scenario, grid=replace(scenario.grid, altitudes_m=tuple(case["layers"])))
    scenario = replace(scenario, tracer=replace(scenario.tracer, max_reflections=case["depth"], rays_per_tx=rays,
                                                diffraction=bool(case.get("diffraction", False))))
    gc.collect()  # the garbage the imports left is collected now, not in the middle of the timed trace
    started = time.perf_counter()
    _, paths = trace(city, scenario, progress=False, return_paths=True)
    seconds = time.perf_counter() - started
    return {"scene": case["scene"], "triangles": city.num_faces, "planar_faces": planar_faces(city).num_faces,
            "transmitters": scenario.num_tx, "receivers": scenario.num_rx, "layers": scenario.grid.nz,
            "depth": case["depth"], "diffraction": scenario.tracer.diffraction, "seconds": seconds,
            "paths": paths.num_paths,
            "diffracted_paths": int((np.char.find(paths.interactions.astype(str), "D") >= 0).sum()),
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def run_sionna_case(case: dict, samples: int) -> dict:
    """Sionna RT's PathSolver on the transmitters and receivers of a Sionna-scene case."""
    sys.path.insert(0, str(Path(__file__).parent))
    from crosscheck_sionna import TARGETS, open_ground_sites, worker_sionna

    from maps.sources import city_from_sources

    sites = open_ground_sites(city_from_sources([case["scene"]]), TARGETS)
    result = worker_sionna(case["scene"].split(":", 1)[1], sites, case["depth"], samples,
                           diffraction=bool(case.get("diffraction", False)))
    return {"seconds": result["seconds"], "seconds_cold": result["seconds_cold"], "paths": result["num_paths"],
            "peak_mb": result["peak_mb"]}


def sionna_available() -> bool:
    """Whether Sionna RT imports here (in a child process: Mitsuba and Dr.Jit stay out of this one)."""
    done = subprocess.run([sys.executable, "-c", "import sionna.rt"], capture_output=True)
    return done.returncode == 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rays", type=int, default=100_000, help="rays_per_tx (default 100000, the tracer's default)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_trace"))
    parser.add_argument("--sionna", choices=("auto", "no"), default="auto",
                        help="also trace the Sionna-scene cases with Sionna RT where it is installed (default)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="Sionna's samples_per_src (default 1e6)")
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--sionna-case", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case is not None:
        print(json.dumps(run_case(json.loads(args.case), args.rays)))
        return 0
    if args.sionna_case is not None:
        print(json.dumps(run_sionna_case(json.loads(args.sionna_case), args.samples)))
        return 0
    with_sionna = args.sionna == "auto" and sionna_available()
    header = (f"{'scene':<17} {'triangles':>9} {'faces':>6} {'tx':>3} {'rx':>6} {'layers':>6} {'depth':>5} "
              f"{'diffr.':>6} {'seconds':>8} {'paths':>8} {'peak MB':>8}"
              + (f" {'Sionna s':>9} {'ratio':>6} {'Sionna MB':>9}" if with_sionna else ""))
    print(header)
    rows = []
    for case in CASES:
        done = subprocess.run([sys.executable, __file__, "--case", json.dumps(case), "--rays", str(args.rays)],
                              check=True, capture_output=True, text=True)
        row = json.loads(done.stdout.strip().splitlines()[-1])
        sionna_text = ""
        if with_sionna and case["scene"].startswith("sionna:"):
            done = subprocess.run([sys.executable, __file__, "--sionna-case", json.dumps(case),
                                   "--samples", str(args.samples)], check=True, capture_output=True, text=True)
            row["sionna"] = json.loads(done.stdout.strip().splitlines()[-1])
            row["sionna_over_sinroute"] = row["sionna"]["seconds"] / row["seconds"]
            sionna_text = (f" {row['sionna']['seconds']:>9.1f} {row['sionna_over_sinroute']:>5.0f}x "
                           f"{row['sionna']['peak_mb']:>9.0f}")
        rows.append(row)
        print(f"{row['scene']:<17} {row['triangles']:>9} {row['planar_faces']:>6} {row['transmitters']:>3} "
              f"{row['receivers']:>6} {row['layers']:>6} {row['depth']:>5} {'yes' if row['diffraction'] else 'no':>6} "
              f"{row['seconds']:>8.2f} {row['paths']:>8} {row['peak_mb']:>8.0f}{sionna_text}", flush=True)
    one, seven = rows[LAYER_CASES[0]], rows[LAYER_CASES[1]]
    ratio = seven["seconds"] / one["seconds"]
    print(f"7 layers in one trace: {ratio:.2f} x the time of one layer (7 separate traces: 7 x)")
    from infra.fileio import prepare_output_dir, write_json_atomic

    out = prepare_output_dir(args.out)
    write_json_atomic(out / "bench_trace.json", {"rays_per_tx": args.rays, "cases": rows,
                                                 "seven_layers_over_one": ratio, "sionna": with_sionna,
                                                 "sionna_samples_per_src": args.samples if with_sionna else None})
    print(f"wrote {args.out / 'bench_trace.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

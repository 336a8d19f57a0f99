#!/usr/bin/env python
"""Workflow 3: compare synthetic and real planner outputs on one scene.

For one Wireless InSite project: trace the project's own geometry with sinroute
(``trace --insite-project``: its .city/.ter, materials, stations, receiver grid, frequency and
reflections), import InSite's results (``import-insite``), compare the channels cell by cell
(``compare-channels``), then plan on both maps and fly each plan through the other's channels
(``compare``), over random (start, goal) pairs. Optionally every k-th receiver only (``--every``).

Writes ``synth.npz``, ``real.npz``, ``channels/`` (metrics.json and the SINR, difference and CDF
pictures), ``plans/`` (report.md, metrics.json, both maps with both paths, the regret CDF) and
``summary.json``, and prints where they went.

    python scripts/workflow_compare_synthetic_real.py la_3p5ghz/ --every 2 --pairs 50 --out runs/synth_vs_real
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def run(args) -> dict:
    from infra.errors import InputError
    from planner.compare_plans import align, compare_plans, random_pairs, write_report
    from raytrace.compare import write_comparison
    from raytrace.insite import import_insite
    from raytrace.insite_project import load_insite_project
    from raytrace.tracer import trace

    if args.every < 1 or args.pairs < 1:
        raise InputError("--every and --pairs must be positive integers", key="--every" if args.every < 1 else "--pairs")
    out = Path(args.out)
    from infra.fileio import prepare_output_dir, write_json_atomic

    out = prepare_output_dir(out)
    city, scenario, project = load_insite_project(args.project, rx_set=args.rx_set, max_reflections=args.max_reflections)
    for note in project["notes"]:
        print(f"note: {note}", flush=True)
    started = time.perf_counter()
    synthetic = trace(city, scenario)
    seconds = time.perf_counter() - started
    synthetic.meta["insite_project"] = project
    real = import_insite(args.project, rx_set=project["rx_set"])
    if args.every > 1 and synthetic.is_grid:
        synthetic, real = synthetic.subsample(args.every), real.subsample(args.every)
    synthetic.save(out / "synth.npz")
    real.save(out / "real.npz")
    print(f"traced {scenario.num_tx} stations x {scenario.num_rx} receivers at up to "
          f"{scenario.tracer.max_reflections} reflections in {seconds:.1f} s; imported InSite's results", flush=True)

    channels = write_comparison(synthetic, real, out / "channels", labels=("sinroute", "InSite"))
    if synthetic.is_grid:
        a, b = align(synthetic, real)
        pairs = random_pairs(a.nx, a.ny, args.pairs, args.seed, open_cells=~a.blocked_layers[0] & ~b.blocked_layers[0])
        plans = compare_plans(a, b, pairs, policies=args.policy or [])
        write_report(plans, out / "plans", labels=("sinroute", "InSite"))
    else:  # receiver points (a route): channels only, there is no grid to plan on
        pairs, plans = [], {"summary": "not planned: the receivers are points, not a grid"}
        print("the project's receivers are points: channels compared, no plans (the planner needs a grid)")
    power = channels["rx_power"]
    summary = {"project": str(args.project), "every": args.every, "pairs": len(pairs), "seed": args.seed,
               "trace_seconds": seconds, "notes": project["notes"], "channels": channels,
               "plans": plans["summary"]}
    write_json_atomic(out / "summary.json", summary)
    print(f"channels: median |difference| {power['median_abs_db']:.2f} dB, 90th percentile {power['p90_abs_db']:.2f} dB, "
          f"bias {power['bias_db']:+.2f} dB over {power['n']} links; only one reaches {100 * power['only_one_reaches']:.1f} %")
    print(f"plans: {json.dumps(plans['summary'], default=str)[:400]}")
    written = "synth.npz, real.npz, channels/, " + ("plans/ (report.md) " if synthetic.is_grid else "")
    print(f"{written}and summary.json in {out}/")
    return summary


def main(argv=None) -> int:
    from infra.errors import SinrouteError

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("project", help="folder of an InSite project with its results (.setup, .txrx, .city/.ter, p2m)")
    parser.add_argument("--rx-set", type=int, help="receiver grid set (default: the largest)")
    parser.add_argument("--max-reflections", type=int, help="override the project's max_reflections (0 to 3)")
    parser.add_argument("--every", type=int, default=1, help="compare and plan on every k-th receiver (default 1)")
    parser.add_argument("--pairs", type=int, default=20, help="random (start, goal) pairs to plan (default 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", action="append", metavar="RUN", help="also compare a trained policy (repeatable)")
    parser.add_argument("--out", default="runs/synth_vs_real")
    args = parser.parse_args(argv)
    try:
        run(args)
    except SinrouteError as exc:
        print(f"workflow_compare_synthetic_real: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Goal-conditioned planner: train on many (start, goal) pairs over several procedural cities,
then report the success rate and the optimality gap on pairs it never trained on, on the
training cities, on cities it never saw, on an unseen city traced on a grid of another size
(30 x 24 cells of 8 m) and on a real InSite export of another shape and station count (the
DeepMIMO LA ground grid at every 4th receiver, 21 x 15 cells, 3 stations, 54 % of it without
coverage). The policy's observation (goal offset, SINR patch, move features) does not depend on
the grid's size or the stations.

    python scripts/bench_generalisation.py [--train-seeds 0,1,2,3] [--test-seeds 10,11] [--episodes 20000]
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-seeds", default="0,1,2,3")
    parser.add_argument("--test-seeds", default="10,11")
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--pairs", type=int, default=200, help="held-out pairs per map")
    parser.add_argument("--street-level", type=float, metavar="M",
                        help="also train on the training cities traced at M m above the ground (cells inside "
                             "buildings and without coverage, as on an InSite ground grid)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench_generalisation")
    parser.add_argument("--insite", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "insite"
                                                / "jmoraispk__DeepMIMO" / "la_3p5ghz"),
                        help="an InSite export to evaluate on ('' for none)")
    args = parser.parse_args(argv)
    if args.street_level is not None and not (np.isfinite(args.street_level) and 0.5 <= args.street_level <= 100.0):
        raise SystemExit(f"--street-level: must be a number from 0.5 to 100 m, got {args.street_level}")

    from maps.procedural import procedural_city
    from planner.generalise import GeneraliseConfig, evaluate_pairs, held_out_pairs, train_goal_conditioned
    from raytrace.scenario import default_scenario
    from raytrace.tracer import trace

    out = Path(args.out)
    scenario = default_scenario()

    def city_map(seed):
        return trace(procedural_city("pisa-like", seed=seed), scenario, progress=False)

    train_maps = {int(s): city_map(int(s)) for s in args.train_seeds.split(",")}
    street_maps = {}
    if args.street_level is not None:
        street = replace(scenario, grid=replace(scenario.grid, altitude_m=float(args.street_level)))
        street_maps = {s: trace(procedural_city("pisa-like", seed=s), street, progress=False) for s in train_maps}
    test_maps = {int(s): city_map(int(s)) for s in args.test_seeds.split(",")}
    other_maps = {}
    unseen = int(args.test_seeds.split(",")[0])
    grid = replace(scenario.grid, nx=30, ny=24, cell_m=8.0)
    other_maps[f"unseen city seed {unseen}, 30 x 24 cells of 8 m"] = trace(
        procedural_city("pisa-like", seed=unseen), replace(scenario, grid=grid), progress=False)
    if args.insite:
        from raytrace.insite import import_insite

        la = import_insite(args.insite).subsample(4)
        other_maps[f"InSite {Path(args.insite).name} every 4, {la.nx} x {la.ny}, {la.num_tx} stations"] = la
    config = GeneraliseConfig()
    config = replace(config, agent=replace(config.agent, episodes=args.episodes, seed=args.seed))
    summary = train_goal_conditioned(config, list(train_maps.values()) + list(street_maps.values()), out, progress=True)
    print(f"trained {summary['episodes']} episodes in {summary['train_seconds']} s "
          f"(training success {100 * summary['training_success_rate']:.1f} %)")
    rng = np.random.default_rng(1234)
    results = {}
    named = {f"training city seed {k}": cm for k, cm in train_maps.items()}
    named.update({f"training city seed {k} at {args.street_level:g} m": cm for k, cm in street_maps.items()})
    named.update({f"unseen city seed {k}": cm for k, cm in test_maps.items()})
    named.update(other_maps)
    print(f"{'map':52} {'pairs':>5} {'success':>8} {'median gap':>10} {'p90 gap':>8} {'success, no guard':>17}")
    for label, cm in named.items():
        open_cells = None if cm.blocked is None else ~np.asarray(cm.blocked).reshape(cm.ny, cm.nx)
        pairs = held_out_pairs(cm.nx, cm.ny, args.pairs, rng, open_cells=open_cells)
        r = evaluate_pairs(out, cm, pairs)
        r["without_loop_guard"] = evaluate_pairs(out, cm, pairs, loop_guard=False)
        results[label] = r
        gap = "-" if r["median_gap"] is None else f"{100 * r['median_gap']:.2f} %"
        p90 = "-" if r["p90_gap"] is None else f"{100 * r['p90_gap']:.1f} %"
        raw = 100 * r["without_loop_guard"]["success_rate"]
        print(f"{label:52} {r['pairs']:5d} {100 * r['success_rate']:7.1f}% {gap:>10} {p90:>8} {raw:16.1f}%", flush=True)
    (out / "bench_generalisation.json").write_text(json.dumps({"training": summary, "evaluation": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Goal-conditioned planner: train on many (start, goal) pairs over several procedural cities,
then report the success rate and the optimality gap on pairs it never trained on, on the
training cities and on cities it never saw.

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
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench_generalisation")
    args = parser.parse_args(argv)

    from maps.procedural import procedural_city
    from planner.generalise import GeneraliseConfig, evaluate_pairs, held_out_pairs, train_goal_conditioned
    from raytrace.scenario import default_scenario
    from raytrace.tracer import trace

    out = Path(args.out)
    scenario = default_scenario()

    def city_map(seed):
        return trace(procedural_city("pisa-like", seed=seed), scenario, progress=False)

    train_maps = {int(s): city_map(int(s)) for s in args.train_seeds.split(",")}
    test_maps = {int(s): city_map(int(s)) for s in args.test_seeds.split(",")}
    config = GeneraliseConfig()
    config = replace(config, agent=replace(config.agent, episodes=args.episodes, seed=args.seed))
    summary = train_goal_conditioned(config, list(train_maps.values()), out, progress=True)
    print(f"trained {summary['episodes']} episodes in {summary['train_seconds']} s "
          f"(training success {100 * summary['training_success_rate']:.1f} %)")
    rng = np.random.default_rng(1234)
    results = {}
    print(f"{'map':28} {'pairs':>5} {'success':>8} {'median gap':>10} {'p90 gap':>8}")
    for label, maps in (("training city", train_maps), ("unseen city", test_maps)):
        for seed, cm in maps.items():
            pairs = held_out_pairs(cm.nx, cm.ny, args.pairs, rng)
            r = evaluate_pairs(out, cm, pairs)
            results[f"{label} seed {seed}"] = r
            gap = "-" if r["median_gap"] is None else f"{100 * r['median_gap']:.2f} %"
            p90 = "-" if r["p90_gap"] is None else f"{100 * r['p90_gap']:.1f} %"
            print(f"{label + ' seed ' + str(seed):28} {r['pairs']:5d} {100 * r['success_rate']:7.1f}% {gap:>10} {p90:>8}")
    print("No imported InSite map is evaluated: the policy's observation is tied to one grid size.")
    (out / "bench_generalisation.json").write_text(json.dumps({"training": summary, "evaluation": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Benchmark the learned planners against the exact optimum on the default scenario.

For each agent (actor-critic, double DQN) and seed: train with the default hyperparameters on
the cost reward, then print seconds, episodes to the first training episode that flew from A to
B, whether the greedy policy reaches B and its optimality gap (cost over Dijkstra's minus 1).
Then the paper-style table (average SINR, handovers, distance) for each agent's median seed
beside the exact optimum and the shortest path, and a JSON summary in --out.

Targets (issue "learning planners"): both agents reach the goal in 10 of 10 seeds, median gap
<= 2 %, each training under 60 s on 2 cores.

    python scripts/bench_learning.py [--seeds 10] [--algos ac,ddqn] [--jobs 2] [--out runs/bench_learning]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _train_one(task):
    algo, seed, channels, out = task
    from planner import ac, ddqn
    from planner.learning import EnvConfig

    module, config_cls = {"ac": (ac, ac.ACConfig), "ddqn": (ddqn, ddqn.DDQNConfig)}[algo]
    started = time.perf_counter()
    evaluation = module.train(config_cls(env=EnvConfig(channel_map=channels), seed=seed), Path(out) / f"{algo}_seed{seed}",
                              progress=False)
    evaluation["wall_seconds"] = time.perf_counter() - started
    return algo, seed, evaluation


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--algos", default="ac,ddqn")
    parser.add_argument("--jobs", type=int, default=2, help="trainings run at once (each single-threaded)")
    parser.add_argument("--out", default="runs/bench_learning")
    args = parser.parse_args(argv)

    from maps.procedural import procedural_city
    from planner import GridGraph, default_start_goal, make_plan, optimal_path, shortest_path
    from raytrace.scenario import default_scenario
    from raytrace.tracer import trace

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    channels = out / "channels.npz"
    channel_map = trace(procedural_city("pisa-like", seed=0), default_scenario(), progress=False)
    channel_map.save(channels)

    tasks = [(algo, seed, str(channels.resolve()), str(out)) for algo in args.algos.split(",") for seed in range(args.seeds)]
    results = {}
    print(f"{'agent':6} {'seed':>4} {'train s':>8} {'first reach':>11} {'reached':>8} {'gap':>8}")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for algo, seed, evaluation in pool.map(_train_one, tasks):
            results.setdefault(algo, []).append(evaluation)
            m = evaluation["metrics"]
            gap = "-" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
            print(f"{algo:6} {seed:4d} {evaluation['train_seconds']:8.1f} {str(evaluation['first_reach_episode']):>11} "
                  f"{str(m['reached']):>8} {gap:>8}", flush=True)

    graph = GridGraph(channel_map)
    start, goal = default_start_goal(graph.nx, graph.ny)
    table = {name: make_plan(graph, name, start, goal, planner(graph, start, goal)).metrics
             for name, planner in (("optimal", optimal_path), ("shortest", shortest_path))}
    summary = {}
    for algo, evaluations in results.items():
        gaps = [e["metrics"]["optimality_gap"] for e in evaluations]
        reached = [g for g in gaps if g is not None]
        median_gap = statistics.median(reached) if len(reached) == len(gaps) else None
        summary[algo] = {
            "reached": f"{len(reached)}/{len(gaps)}",
            "median_gap": median_gap,
            "max_gap": max(reached) if reached else None,
            "max_train_seconds": max(e["train_seconds"] for e in evaluations),
            "median_train_seconds": statistics.median(e["train_seconds"] for e in evaluations),
            "targets_met": bool(median_gap is not None and median_gap <= 0.02
                                and max(e["train_seconds"] for e in evaluations) < 60),
        }
        ordered = sorted((e for e in evaluations if e["metrics"]["reached"]), key=lambda e: e["metrics"]["optimality_gap"])
        if ordered:
            table[f"{algo} (median seed {ordered[len(ordered) // 2]['seed']})"] = ordered[len(ordered) // 2]["metrics"]

    print("\nsummary:")
    for algo, s in summary.items():
        median = "-" if s["median_gap"] is None else f"{100 * s['median_gap']:.2f} %"
        print(f"  {algo}: reached {s['reached']}, median gap {median}, train time median "
              f"{s['median_train_seconds']:.1f} s, max {s['max_train_seconds']:.1f} s, targets met: {s['targets_met']}")
    print("\n| Model | Average SINR (dB) | Handovers | Distance (km) | Cost (s) |")
    print("|---|---:|---:|---:|---:|")
    for name, m in table.items():
        print(f"| {name} | {m['avg_sinr_db']:.3f} | {m['handovers']} | {m['distance_km']:.2f} | {m['cost']:.1f} |")
    print("| AC (paper) | 2.626 | 7 | 5.7 | |\n| DDQN (paper) | 2.220 | 7 | 5.6 | |")
    (out / "bench_learning.json").write_text(json.dumps({"summary": summary, "table": table, "runs": results},
                                                        indent=2, default=str) + "\n")
    print(f"\nruns and bench_learning.json in {out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

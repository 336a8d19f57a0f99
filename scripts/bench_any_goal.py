#!/usr/bin/env python
"""Benchmark one training per agent as a planner of any start and goal on its map.

Trains each agent (``--algos``, the defaults: on grids of 3,000 cells and more a value-iteration
network, :mod:`planner.vin`) once on the map from its A to its B, then flies its greedy policy
between ``--pairs`` random (start, goal) pairs of open cells at least ``--min-moves`` moves apart
(seeded), with and without the loop guard, against Dijkstra's optimum of each pair. Prints and
writes (``--out``: ``any_goal.json``, ``any_goal.png``) the share that reaches the goal, the
median, 90th percentile and worst gap, the training time and the planning time per pair.

Maps: ``la1`` (the DeepMIMO LA export at full resolution, 81 x 57 cells of 2.5 m) or a ChannelMap
file. Target (issue 36): on LA at full resolution, at least 95 % reach the goal without the loop
guard, median gap <= 5 %.

    python scripts/bench_any_goal.py [--map la1] [--pairs 100] [--algos ddqn,ac] [--seed 0]
                                     [--out runs/any_goal]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LA = ROOT.parent / "shared" / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


def random_pairs(graph, count: int, seed: int, min_moves: int) -> list[tuple]:
    """``count`` (start, goal) pairs of distinct open cells at least ``min_moves`` moves apart
    (Manhattan), drawn with ``seed``; at most 1,000 draws per pair."""
    import numpy as np

    rng = np.random.default_rng(seed)
    open_cells = np.flatnonzero(~graph.blocked)
    pairs = []
    for _ in range(1000 * count):
        a, b = (graph.cell(int(c)) for c in rng.choice(open_cells, 2, replace=False))
        if sum(abs(x - y) for x, y in zip(a, b)) >= min_moves:
            pairs.append((a, b))
            if len(pairs) == count:
                return pairs
    raise SystemExit(f"found only {len(pairs)} pairs {min_moves} moves apart")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="la1", help="la1 or a ChannelMap .npz")
    parser.add_argument("--pairs", type=int, default=100)
    parser.add_argument("--min-moves", type=int, default=10)
    parser.add_argument("--algos", default="ddqn,ac")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/any_goal")
    args = parser.parse_args(argv)
    if not 1 <= args.pairs <= 10_000 or args.min_moves < 1:
        raise SystemExit("--pairs must be 1 to 10000 and --min-moves at least 1")
    from dataclasses import replace

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from infra.fileio import prepare_output_dir, write_json_atomic
    from planner import ac, ddqn
    from planner.env_config import EnvConfig
    from planner.exact import optimal_path
    from planner.graph import GridGraph
    from planner.run_files import load_policy
    from planner.training import greedy_rollout
    from raytrace.channelmap import ChannelMap
    from raytrace.insite import import_insite

    out = prepare_output_dir(args.out)
    if args.map == "la1":
        channels = import_insite(LA).save(out / "la1.npz")
    else:
        channels = Path(args.map)
    channel_map = ChannelMap.load(channels)
    graph = GridGraph(channel_map)
    pairs = random_pairs(graph, args.pairs, args.seed, args.min_moves)
    optimum = [graph.path_cost_s([graph.index(*c) for c in optimal_path(graph, s, g)]) for s, g in pairs]
    modules = {"ddqn": (ddqn, ddqn.DDQNConfig), "ac": (ac, ac.ACConfig)}
    results = {}
    for algo in args.algos.split(","):
        if algo not in modules:
            raise SystemExit(f"--algos: unknown agent {algo!r}; known: ddqn, ac")
        module, config_cls = modules[algo]
        run = out / algo
        evaluation = module.train(config_cls(env=EnvConfig(channel_map=str(channels)), seed=args.seed), run,
                                  replace=True, progress=True)
        _, env_config, act, _ = load_policy(run)
        import json

        network = json.loads((run / "config.json").read_text())["network"]
        row = {"train_seconds": evaluation["train_seconds"], "network": network}
        for guard in (False, True):
            gaps, started = [], time.perf_counter()
            for (start, goal), best in zip(pairs, optimum):
                env = replace(env_config, start=start, goal=goal).make(channel_map)
                path = greedy_rollout(env, act, 4 * graph.num_cells, loop_guard=guard)
                cost = graph.path_cost_s([graph.index(*c) for c in path])
                gaps.append(cost / best - 1.0 if path[-1] == goal else None)
            reached = [g for g in gaps if g is not None]
            if reached and min(reached) < -1e-9:
                raise AssertionError("a policy's path costs less than the exact optimum")
            row["with_loop_guard" if guard else "without_loop_guard"] = {
                "reached": len(reached) / len(gaps), "gaps": gaps,
                "median_gap": statistics.median(reached) if reached else None,
                "p90_gap": float(np.quantile(reached, 0.9)) if reached else None,
                "max_gap": max(reached) if reached else None,
                "seconds_per_pair": (time.perf_counter() - started) / len(pairs)}
        results[algo] = row
        for key in ("without_loop_guard", "with_loop_guard"):
            r = row[key]
            print(f"{algo:5} {key:19}: reached {100 * r['reached']:.1f} %, median gap {100 * r['median_gap']:.2f} %, "
                  f"90th percentile {100 * r['p90_gap']:.2f} %, worst {100 * r['max_gap']:.2f} %, "
                  f"{r['seconds_per_pair']:.2f} s per pair; trained in {row['train_seconds']:.1f} s", flush=True)
    figure, axis = plt.subplots(figsize=(7, 4.5))
    for algo, row in results.items():
        gaps = sorted(100 * g for g in row["without_loop_guard"]["gaps"] if g is not None)
        axis.step(gaps, np.arange(1, len(gaps) + 1) / len(pairs), where="post", label=f"{algo}, without the loop guard")
    axis.set_xlabel("gap to the exact optimum [%]")
    axis.set_ylabel("share of pairs reached within the gap")
    axis.set_title(f"One training, {len(pairs)} random pairs on {Path(channels).name}")
    axis.set_ylim(0, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(loc="lower right")
    figure.tight_layout()
    figure.savefig(out / "any_goal.png", dpi=120)
    write_json_atomic(out / "any_goal.json", {"map": str(channels), "pairs": [[list(s), list(g)] for s, g in pairs],
                                              "optimal_cost_s": optimum, "seed": args.seed,
                                              "min_moves": args.min_moves, "results": results})
    print(f"any_goal.json and any_goal.png in {out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

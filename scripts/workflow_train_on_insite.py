#!/usr/bin/env python
"""Workflow 2: train on a real Wireless InSite export.

Import the export (``sinroute import-insite``), optionally plan on every k-th receiver
(``--every``: InSite grids are often 1-5 m, finer than a UAV needs), then train the actor-critic
and the double DQN side by side (one per core) from a start to a goal, and evaluate each greedy
policy against the exact optimum (Dijkstra on the same cost). Writes ``real.npz``, the two run
folders (config, metrics.csv, learning_curve.png, policy, evaluation), ``plans.png`` (SINR map
with the optimal, shortest and both learned paths), ``summary.json``, and prints where they went.

    python scripts/workflow_train_on_insite.py la_3p5ghz/ --every 4 --out runs/insite_training
    python scripts/workflow_train_on_insite.py la_3p5ghz/ --start 2,12 --goal 18,1 --episodes 3000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _cell(text: str | None, option: str):
    from infra.errors import InputError

    if text is None:
        return None
    try:
        ix, iy = (int(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"expected IX,IY, got {text!r}", key=option) from None
    return ix, iy


def run(args) -> dict:
    from infra.errors import InputError
    from planner import GridGraph, make_plan
    from planner.exact import planners_for
    from planner.plots import plot_sinr_paths
    from planner.runs import AGENT_NAMES, train_agents
    from raytrace.insite import import_insite

    out = Path(args.out)
    from infra.fileio import prepare_output_dir, write_json_atomic

    out = prepare_output_dir(out)
    channel_map = import_insite(args.export, rx_set=args.rx_set)
    if args.every > 1:
        channel_map = channel_map.subsample(args.every)
    channels = channel_map.save(out / "real.npz")
    graph = GridGraph(channel_map)
    default_start, default_goal = graph.default_cells()
    start, goal = _cell(args.start, "--start") or default_start, _cell(args.goal, "--goal") or default_goal
    for cell, option in ((start, "--start"), (goal, "--goal")):
        if not (0 <= cell[0] < graph.nx and 0 <= cell[1] < graph.ny):
            raise InputError(f"{cell} is outside the {graph.nx} x {graph.ny} grid", key=option)
    print(f"imported {args.export}: {channel_map.num_tx} stations, {graph.nx} x {graph.ny} cells of "
          f"{channel_map.cell_m:g} m; from {start} to {goal}", flush=True)
    plans = {m: make_plan(graph, m, start, goal, planner(graph, start, goal)) for m, planner in planners_for(graph).items()}
    evaluations = train_agents(channels, out, seed=args.seed, episodes=args.episodes, start=start, goal=goal)
    for algo, evaluation in evaluations.items():
        plans[AGENT_NAMES[algo]] = make_plan(graph, AGENT_NAMES[algo], start, goal,
                                             [tuple(c) for c in evaluation["path"]])
    plot_sinr_paths(channel_map, {name: p.path for name, p in plans.items()}, out / "plans.png", start=start, goal=goal,
                    title=f"InSite export {Path(args.export).name}: exact and learned paths")
    summary = {
        "export": str(args.export), "every": args.every, "start": list(start), "goal": list(goal), "seed": args.seed,
        "plans": {name: p.metrics for name, p in plans.items()},
        "runs": {algo: {"folder": str(out / algo), "episodes": e["episodes"], "train_seconds": e["train_seconds"],
                        "reached": e["metrics"]["reached"], "optimality_gap": e["metrics"]["optimality_gap"],
                        "without_loop_guard": e["metrics"]["without_loop_guard"]}
                 for algo, e in evaluations.items()},
    }
    write_json_atomic(out / "summary.json", summary)
    print(f"{'plan':<14} {'reached':>7} {'cost s':>8} {'gap':>8} {'handovers':>9} {'avg SINR dB':>11} "
          f"{'without the loop guard':>22}")
    optimum = plans["optimal"].metrics["cost"]
    alone = {AGENT_NAMES[algo]: e["metrics"]["without_loop_guard"] for algo, e in evaluations.items()}
    for name, p in plans.items():
        m = p.metrics
        gap = "-" if not m["reached"] else f"{100 * (m['cost'] / optimum - 1):.2f} %"
        sinr = "-" if m["avg_sinr_db"] is None else f"{m['avg_sinr_db']:.2f}"
        raw = alone.get(name)
        raw_text = "-" if raw is None else ("no" if not raw["reached"] else
                                            f"reached, {100 * raw['optimality_gap']:.2f} %")
        print(f"{name:<14} {str(m['reached']):>7} {m['cost']:>8.1f} {gap:>8} {m['handovers']:>9} {sinr:>11} "
              f"{raw_text:>22}")
    print(f"real.npz, ac/, ddqn/, plans.png and summary.json in {out}/")
    return summary


def main(argv=None) -> int:
    from infra.errors import SinrouteError

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("export", help="folder of an InSite export (p2m files, .txrx, .setup)")
    parser.add_argument("--rx-set", type=int, help="receiver set (default: the largest)")
    parser.add_argument("--every", type=int, default=1, help="plan on every k-th receiver along x and y (default 1)")
    parser.add_argument("--start", help="IX,IY (default: the paper's A, scaled to the grid)")
    parser.add_argument("--goal", help="IX,IY (default: the paper's B, scaled to the grid)")
    parser.add_argument("--episodes", type=int, help="training episodes of each agent (default: the agents' own)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/insite_training")
    args = parser.parse_args(argv)
    try:
        run(args)
    except SinrouteError as exc:
        print(f"workflow_train_on_insite: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Train the two agents of the paper side by side, one per core, on one channel map.

Used by ``sinroute demo`` and the workflow scripts. Each agent trains in its own (spawned)
process with a single thread, so the two runs are as reproducible as one run alone and take
about the time of the slower one.
"""

from __future__ import annotations

import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

AGENT_NAMES = {"ac": "actor-critic", "ddqn": "double DQN"}


def _train_agent(task):
    algo, channels, run, seed, episodes, start, goal = task
    from . import ac, ddqn
    from .learning import EnvConfig

    module, config_cls = {"ac": (ac, ac.ACConfig), "ddqn": (ddqn, ddqn.DDQNConfig)}[algo]
    config = config_cls(env=EnvConfig(channel_map=channels, start=start, goal=goal), seed=seed)
    if episodes:
        config = replace(config, episodes=episodes)
    return algo, module.train(config, run, replace=True, progress=False)  # the caller owns ``out``


def train_agents(channels: str | Path, out: str | Path, *, seed: int = 0, episodes: int | None = None,
                 start: tuple[int, int] | None = None, goal: tuple[int, int] | None = None,
                 algos: tuple[str, ...] = ("ac", "ddqn")) -> dict:
    """Train ``algos`` on the map ``channels`` into ``out/<algo>``, at the same time; returns each
    run's evaluation (greedy path, metrics with the optimality gap) by algorithm."""
    out = Path(out)
    tasks = [(algo, str(Path(channels).resolve()), str(out / algo), seed, episodes,
              None if start is None else tuple(start), None if goal is None else tuple(goal)) for algo in algos]
    results = {}
    with ProcessPoolExecutor(max_workers=min(2, len(tasks)), mp_context=multiprocessing.get_context("spawn")) as pool:
        for algo, evaluation in pool.map(_train_agent, tasks):
            m = evaluation["metrics"]
            gap = "n/a" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
            print(f"trained {AGENT_NAMES[algo]} in {evaluation['train_seconds']:.0f} s: reached B {m['reached']}, "
                  f"gap to the optimum {gap}", file=sys.stderr)
            results[algo] = evaluation
    return results

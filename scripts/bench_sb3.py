#!/usr/bin/env python
"""Stable-Baselines3 DQN and PPO on sinroute's environment, beside sinroute's own agents.

For each map (``--maps``: the names of ``scripts/bench_learning.py``) and seed: sinroute's
actor-critic and double DQN with their defaults (timed), then SB3's DQN and PPO given the same
wall time as the slower of the two, on ``sinroute/UavGrid-v0`` as an SB3 user takes it:

    make_vec_env("sinroute/UavGrid-v0", n_envs=4, seed=seed, env_kwargs=dict(channel_map=...,
        start=A, goal=B, exploring_starts=0.9, observation="fourier", reward_scale=speed/cell,
        max_episode_steps=100))

(the options the environment offers for what sinroute's agents do inside). Each run is then
flown greedily from A (at most 400 moves) and scored against Dijkstra: reached, optimality gap,
seconds, environment steps per second. A JSON summary in ``--out``. Run it alone: the
wall-time budget is the point.

    python scripts/bench_sb3.py [--maps default] [--seeds 3] [--out runs/bench_sb3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))


class _Budget:
    """An SB3 callback that stops learning after ``seconds`` of wall time."""

    def __new__(cls, seconds: float):
        from stable_baselines3.common.callbacks import BaseCallback

        class Budget(BaseCallback):
            def _on_training_start(self):
                self.started = time.perf_counter()

            def _on_step(self):
                return time.perf_counter() - self.started < seconds

        return Budget()


def fly(model, env, start, max_moves: int = 400) -> list:
    """Greedy path of an SB3 model from ``start`` on ``env`` (a UavGridEnv with the model's options)."""
    obs, info = env.reset(options={"start": start})
    path = [tuple(info["cell"])]
    for _ in range(max_moves):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, _, info = env.step(int(action))
        path.append(tuple(info["cell"]))
        if terminated:
            break
    return path


def score(graph, path, goal, optimum_s: float) -> dict:
    reached = path[-1] == tuple(goal)
    cost = sum(graph.move_cost_s(graph.index(*u), graph.index(*v)) for u, v in zip(path, path[1:]))
    return {"reached": bool(reached), "moves": len(path) - 1,
            "gap": round(cost / optimum_s - 1.0, 4) if reached else None}


def sb3_run(algo: str, channels: Path, start, goal, seed: int, seconds: float) -> dict:
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.env_util import make_vec_env

    import planner  # noqa: F401 - registers sinroute/UavGrid-v0 when Gymnasium loads
    from planner.env import UavGridEnv
    from planner.exact import optimal_path
    from raytrace.channelmap import ChannelMap

    channel_map = ChannelMap.load(channels)
    options = {"start": start, "goal": goal, "exploring_starts": 0.9, "observation": "fourier",
               "reward_scale": 10.0 / channel_map.cell_m}
    vec = make_vec_env("sinroute/UavGrid-v0", n_envs=4, seed=seed,
                       env_kwargs={"channel_map": channel_map, **options, "max_episode_steps": 100})
    model = (DQN("MlpPolicy", vec, seed=seed, learning_starts=1000, exploration_fraction=0.3, verbose=0)
             if algo == "dqn" else PPO("MlpPolicy", vec, seed=seed, verbose=0))
    started = time.perf_counter()
    model.learn(total_timesteps=10**8, callback=_Budget(seconds))
    elapsed = time.perf_counter() - started
    env = UavGridEnv(channel_map, **{**options, "exploring_starts": 0.0})
    graph = env.graph
    optimum = optimal_path(graph, env.start, env.goal)
    optimum_s = sum(graph.move_cost_s(graph.index(*u), graph.index(*v)) for u, v in zip(optimum, optimum[1:]))
    result = score(graph, fly(model, env, env.start), env.goal, optimum_s)
    result.update({"seconds": round(elapsed, 1), "env_steps": int(model.num_timesteps),
                   "env_steps_per_s": round(model.num_timesteps / elapsed)})
    return result


def sinroute_run(algo: str, channels: Path, start, goal, seed: int, out: Path) -> dict:
    from planner.runs import TrainingTask, _train

    started = time.perf_counter()
    # one learner on one core, as each SB3 model (the actor-critic's default trains two at once, on two cores)
    overrides = (("learners", 1),) if algo == "ac" else ()
    _, evaluation = _train(TrainingTask(algo, str(channels), str(out / f"{algo}_{seed}"), seed,
                                        start=tuple(start), goal=tuple(goal), overrides=overrides))
    elapsed = time.perf_counter() - started
    metrics, steps = evaluation["metrics"], evaluation["env_steps"]
    return {"reached": bool(metrics["reached"]), "moves": int(metrics["num_moves"]),
            "gap": None if metrics["optimality_gap"] is None else round(metrics["optimality_gap"], 4),
            "seconds": round(elapsed, 1), "env_steps": int(steps), "env_steps_per_s": round(steps / elapsed)}


def main(argv=None) -> int:
    from bench_learning import build_map

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default="default")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_sb3")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in args.maps.split(","):
        channels, start, goal = build_map(name, args.out)
        rows = []
        for seed in range(args.seeds):
            row = {"seed": seed}
            for algo in ("ac", "ddqn"):
                row[algo] = sinroute_run(algo, channels, start, goal, seed, args.out / name)
            budget = max(row["ac"]["seconds"], row["ddqn"]["seconds"])
            for algo in ("dqn", "ppo"):
                row[f"sb3_{algo}"] = sb3_run(algo, channels, start, goal, seed, budget)
            rows.append(row)
            print(name, json.dumps(row), flush=True)
        summary = {}
        for algo in ("ac", "ddqn", "sb3_dqn", "sb3_ppo"):
            runs = [r[algo] for r in rows]
            gaps = [r["gap"] for r in runs if r["gap"] is not None]
            summary[algo] = {"reached": f"{sum(r['reached'] for r in runs)}/{len(runs)}",
                             "median_gap": None if not gaps else round(float(np.median(gaps)), 4),
                             "worst_gap": None if not gaps else round(float(max(gaps)), 4),
                             "median_seconds": round(float(np.median([r["seconds"] for r in runs])), 1),
                             "env_steps_per_s": [r["env_steps_per_s"] for r in runs]}
        results[name] = {"runs": rows, "summary": summary}
        print(name, json.dumps(summary), flush=True)
    (args.out / "bench_sb3.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Train several agents side by side, one per core, on channel maps.

Used by ``sinroute demo``, the sweeps, the benchmarks and the workflow scripts, through the one
executor of :mod:`infra.executor` (a local Ray by default). Each training runs in its own worker
process with a single thread, so every run is as reproducible as one run alone and the batch
takes about the time of its slowest share.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from infra.errors import InputError

AGENT_NAMES = {"ac": "actor-critic", "ddqn": "double DQN"}
#: Revision of the agents' defaults (``MAP_DEFAULTS`` and the configs' fields): part of a sweep's
#: training digests, so that a sweep run again retrains what other defaults would train
#: differently. Raise it with every change of a default.
DEFAULTS_REVISION = 5


@dataclass(frozen=True)
class TrainingTask:
    """One training: ``algo`` (``ac``, ``ddqn``) on the map ``channels`` into the folder ``run``,
    with the environment's start, goal, reward and goal bonus, the run's seed and episodes
    (None: the algorithm's default) and ``overrides`` of other hyperparameters (name, value)."""

    algo: str
    channels: str
    run: str
    seed: int = 0
    episodes: int | None = None
    start: tuple[int, ...] | None = None
    goal: tuple[int, ...] | None = None
    reward: str = "cost"
    goal_bonus: float = 0.0
    overrides: tuple[tuple[str, object], ...] = ()


def _train(task: TrainingTask):
    """Run ``task``. An actor-critic of several learners trains them where
    :func:`planner.training.train_learners` puts them (on the Ray this runs in, as tasks of the
    same batch's cluster; else in local processes)."""
    from . import ac, ddqn
    from .env_config import EnvConfig

    module, config_cls = {"ac": (ac, ac.ACConfig), "ddqn": (ddqn, ddqn.DDQNConfig)}[task.algo]
    env = EnvConfig(channel_map=task.channels, start=task.start, goal=task.goal, reward=task.reward,
                    goal_bonus=task.goal_bonus)
    config = replace(config_cls(env=env, seed=task.seed), **dict(task.overrides))
    if task.episodes:
        config = replace(config, episodes=task.episodes)
    return task, module.train(config, task.run, replace=True, progress=False)  # the caller owns the folders


def run_trainings(tasks: list[TrainingTask], *, executor=None) -> list[dict]:
    """Run ``tasks`` on ``executor`` (default: a local Ray on every core, shut down afterwards);
    returns each run's evaluation (greedy path, metrics with the optimality gap), in the order of
    ``tasks``. A training that fails raises its error after the others have finished."""
    from infra.executor import Executor

    own = executor is None
    executor = executor or Executor("ray")
    try:
        return start_trainings(tasks, executor)()
    finally:
        if own:
            executor.close()


def start_trainings(tasks: list[TrainingTask], executor) -> Callable[[], list[dict]]:
    """Submit ``tasks`` to ``executor`` and return at once; calling the returned function waits
    for them and returns what :func:`run_trainings` returns (on Ray the trainings run meanwhile:
    the caller can plan and draw what does not need them). Workers are reused, so the imports of
    torch happen once per worker (see :meth:`infra.executor.Executor.warm_up`)."""
    batch = executor.submit(_train, [(task,) for task in tasks], desc="training", progress=False,
                            fresh_process=False)

    def results() -> list[dict]:
        evaluations = []
        for task, result in zip(tasks, batch.results()):
            if not result.ok:
                raise InputError(f"training {task.algo} into {task.run} failed: {result.error}")
            _, evaluation = result.value
            m = evaluation["metrics"]
            gap = "n/a" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
            print(f"trained {AGENT_NAMES[task.algo]} ({task.reward} reward) into {task.run} in "
                  f"{evaluation['train_seconds']:.0f} s: reached B {m['reached']}, gap to the optimum {gap}",
                  file=sys.stderr)
            evaluations.append(evaluation)
        return evaluations

    return results


def train_agents(channels: str | Path, out: str | Path, *, seed: int = 0, episodes: int | None = None,
                 start: tuple[int, ...] | None = None, goal: tuple[int, ...] | None = None,
                 algos: tuple[str, ...] = ("ac", "ddqn"), executor=None) -> dict:
    """Train ``algos`` on the map ``channels`` into ``out/<algo>``, at the same time; returns each
    run's evaluation by algorithm."""
    out = Path(out)
    tasks = [TrainingTask(algo, str(Path(channels).resolve()), str(out / algo), seed, episodes,
                          None if start is None else tuple(start), None if goal is None else tuple(goal))
             for algo in algos]
    return dict(zip(algos, run_trainings(tasks, executor=executor)))

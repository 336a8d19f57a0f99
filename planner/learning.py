"""What the learned planners share: a vectorised copy of the environment, networks, seeding,
run folders (config, metrics, checkpoints, learning curve, policy) and greedy roll-outs.

The agents (:mod:`planner.ac`, :mod:`planner.ddqn`) step many copies of ``UavGrid-v0`` at once
through :class:`VectorGrid`, which is built from the environment's own transition model
(``env.P``) and observations, so that training sees exactly the environment's dynamics and
rewards, only batched.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from maps.errors import InputError
from maps.fileio import atomic_path, write_text_atomic
from raytrace.channelmap import ChannelMap

from .env import UavGridEnv
from .graph import CostWeights

METRICS_COLUMNS = ("episode", "return", "length", "reached", "handovers", "avg_sinr_db", "from_start", "env_steps")


@dataclass
class EnvConfig:
    """How the environment of a run is made (recorded in ``config.json``).

    channel_map : path of the ChannelMap (.npz); start, goal : (ix, iy), None for the paper's
    A and B; reward : ``cost`` or ``paper``; goal_bonus : paper reward at d + rho = 0;
    max_episode_steps : truncation; include_goal, sinr_patch, include_serving : observation
    extras (see :class:`planner.env.UavGridEnv`); weights : the CostWeights as a dict.
    """

    channel_map: str = ""
    start: tuple[int, int] | None = None
    goal: tuple[int, int] | None = None
    reward: str = "cost"
    goal_bonus: float = 0.0
    max_episode_steps: int = 400
    include_goal: bool = False
    sinr_patch: int = 0
    include_serving: bool = False
    weights: dict | None = None

    def make(self, channel_map: ChannelMap | None = None) -> UavGridEnv:
        return UavGridEnv(
            channel_map if channel_map is not None else self.channel_map,
            start=self.start,
            goal=self.goal,
            reward=self.reward,
            weights=CostWeights(**self.weights) if self.weights else None,
            include_goal=self.include_goal,
            sinr_patch=self.sinr_patch,
            include_serving=self.include_serving,
            goal_bonus=self.goal_bonus,
        )


class VectorGrid:
    """``num_envs`` copies of a UavGridEnv stepped together, with automatic reset.

    Arrays come from the environment: ``next_cell[s, a]``, ``reward[s, a]``, ``terminal[s, a]``
    from ``env.P``, and ``obs_table[s]`` from its observation of cell ``s``.

    Exploring starts: a share ``exploring_starts`` of the episodes begins in a uniformly random
    cell other than the goal (drawn with ``rng``) instead of the env's start, so that the goal is
    found early; every episode says whether it began at the start (``from_start``).
    """

    def __init__(self, env: UavGridEnv, num_envs: int, max_episode_steps: int,
                 exploring_starts: float = 0.0, rng: np.random.Generator | None = None):
        n, num_actions = env.graph.num_cells, env.action_space.n
        self.env = env
        self.next_cell = np.zeros((n, num_actions), dtype=np.int64)
        self.reward = np.zeros((n, num_actions))
        self.terminal = np.zeros((n, num_actions), dtype=bool)
        for s in range(n):
            for a in range(num_actions):
                ((_, t, r, done),) = env.P[s][a]
                self.next_cell[s, a], self.reward[s, a], self.terminal[s, a] = t, r, done
        self.obs_table = np.stack([self._obs_of(env, s) for s in range(n)]).astype(np.float32)
        self.serving = env.graph.serving
        self.sinr_db = env.graph.sinr_db
        self.start = env.graph.index(*env.start)
        self.goal = env.graph.index(*env.goal)
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.exploring_starts, self.rng = exploring_starts, rng or np.random.default_rng(0)
        self.cell = np.full(num_envs, self.start)
        self.from_start = np.ones(num_envs, dtype=bool)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.returns = np.zeros(num_envs)
        self.handovers = np.zeros(num_envs, dtype=np.int64)
        self.sinr_sum = np.array([self.sinr_db[self.start]] * num_envs)

    @staticmethod
    def _obs_of(env: UavGridEnv, cell: int) -> np.ndarray:
        env._cell = cell
        return env._get_obs()

    def state(self) -> dict:
        """Episode state of every copy, for checkpoints."""
        return {k: getattr(self, k).copy() for k in ("cell", "steps", "returns", "handovers", "sinr_sum", "from_start")}

    def load_state(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, np.asarray(value).copy())

    @property
    def obs_dim(self) -> int:
        return int(self.obs_table.shape[1])

    def observe(self) -> np.ndarray:
        return self.obs_table[self.cell]

    def step(self, actions: np.ndarray):
        """Step every copy; returns (next_obs, reward, terminated, truncated, finished_episodes).

        ``next_obs`` is the observation after the move (before any reset), so that a learner
        can bootstrap from it; finished copies are reset to the start afterwards.
        ``finished_episodes`` lists dicts (return, length, reached, handovers, avg_sinr_db).
        """
        u = self.cell
        v = self.next_cell[u, actions]
        reward = self.reward[u, actions]
        terminated = self.terminal[u, actions]
        self.steps += 1
        truncated = (self.steps >= self.max_episode_steps) & ~terminated
        self.returns += reward
        self.handovers += self.serving[u] != self.serving[v]
        self.sinr_sum += self.sinr_db[v]
        next_obs = self.obs_table[v]
        finished = []
        for i in np.flatnonzero(terminated | truncated):
            finished.append({
                "return": float(self.returns[i]),
                "length": int(self.steps[i]),
                "reached": bool(terminated[i]),
                "handovers": int(self.handovers[i]),
                "avg_sinr_db": float(self.sinr_sum[i] / (self.steps[i] + 1)),
                "from_start": bool(self.from_start[i]),
            })
        reset = terminated | truncated
        self.cell = v.copy()
        for i in np.flatnonzero(reset):
            self._reset_copy(i)
        self.steps[reset] = 0
        self.returns[reset] = 0.0
        self.handovers[reset] = 0
        self.sinr_sum[reset] = self.sinr_db[self.cell[reset]]
        return next_obs, reward, terminated, truncated, finished

    def _reset_copy(self, i: int) -> None:
        random_start = self.exploring_starts > 0 and self.rng.random() < self.exploring_starts
        cell = self.start
        if random_start:
            cell = int(self.rng.integers(0, len(self.obs_table) - 1))
            cell += cell >= self.goal  # any cell but the goal
        self.cell[i], self.from_start[i] = cell, not random_start


class FourierFeatures(nn.Module):
    """[sin(k pi x), cos(k pi x)] for k = 1..num_frequencies of every input, plus the inputs.

    A fixed encoding of the normalised coordinates: plain MLPs on (x, y) fit smooth functions
    first (spectral bias) and blur the sharp value changes a grid has near the goal.
    """

    def __init__(self, num_frequencies: int):
        super().__init__()
        self.register_buffer("k_pi", torch.pi * torch.arange(1, num_frequencies + 1, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x[..., :, None] * self.k_pi  # [..., in_dim, num_frequencies]
        features = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)
        return torch.cat([x, features], dim=-1)


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (64, 64, 64), fourier: int = 0) -> nn.Sequential:
    """Fully connected network with ReLU between layers (the paper's 3 x 64), optionally on
    :class:`FourierFeatures` of its inputs (``fourier`` frequencies; 0 = the raw inputs)."""
    layers, width = [], in_dim
    if fourier:
        layers.append(FourierFeatures(fourier))
        width = in_dim * (1 + 2 * fourier)
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch and return the numpy generator of a run; single-threaded for determinism
    (and speed: the networks are tiny)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    return np.random.default_rng(seed)


class VectorAgent:
    """What both agents set up the same way: the seeded generator, the batch of environments
    (``vec``: a :class:`VectorGrid` made from ``config.env``, or any object with its interface,
    e.g. :class:`planner.generalise.TaskGrid`, whose generator is then shared), the reward scale
    and the network sizes; and their random state, for checkpoints."""

    name = "agent"

    def __init__(self, config, channel_map=None, vec=None):
        self.config = config
        self.rng = seed_everything(config.seed)
        if vec is None:
            vec = VectorGrid(config.env.make(channel_map), config.num_envs, config.episode_steps,
                             config.exploring_starts, self.rng)
        else:
            self.rng = vec.rng
        self.vec = vec
        self.scale = reward_scale_of(vec.env, config.reward_scale)
        self.obs_dim, self.num_actions = vec.obs_dim, vec.env.action_space.n

    def random_state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}

    def load_random_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])


# ---- run folders ----------------------------------------------------------------------------


def config_to_json(config) -> dict:
    return asdict(config)


def config_from_json(cls, data: dict):
    """Rebuild a (nested) config dataclass from its ``asdict`` form; unknown keys are errors."""
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r} in the run's config", key="config.json")
    values = dict(data)
    if "env" in values and isinstance(values["env"], dict):
        env = dict(values["env"])
        for key in ("start", "goal"):
            if env.get(key) is not None:
                env[key] = tuple(env[key])
        values["env"] = EnvConfig(**env)
    return cls(**values)


class MetricsLog:
    """``metrics.csv``: one row per finished training episode."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = list(rows or [])

    @classmethod
    def read(cls, path: Path) -> "MetricsLog":
        with open(path, newline="") as handle:
            rows = [
                {k: (int(v) if k in ("episode", "length", "handovers", "env_steps") else
                     v == "True" if k in ("reached", "from_start") else float(v)) for k, v in row.items()}
                for row in csv.DictReader(handle)
            ]
        return cls(path, rows)

    def add(self, episode: dict) -> None:
        self.rows.append(episode)

    def write(self) -> None:
        with atomic_path(self.path) as tmp:
            with open(tmp, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=METRICS_COLUMNS)
                writer.writeheader()
                for row in self.rows:
                    writer.writerow({k: row[k] for k in METRICS_COLUMNS})


def save_torch(path: Path, payload: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def plot_learning_curve(rows: list[dict], out_png: Path, *, title: str, optimum_return: float | None = None) -> None:
    """Return of the episodes flown from the start A (and its moving average) against the
    episode, beside the exact optimum; episodes from exploring starts are faint grey dots,
    since their returns belong to other starts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = np.array([r["episode"] for r in rows])
    returns = np.array([r["return"] for r in rows])
    reached = np.array([r["reached"] for r in rows], dtype=bool)
    from_start = np.array([r.get("from_start", True) for r in rows], dtype=bool)
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    if (~from_start).any():
        ax.scatter(episodes[~from_start], returns[~from_start], s=2, color="0.85", label="exploring starts")
    if from_start.any():
        e, r = episodes[from_start], returns[from_start]
        ax.plot(e, r, color="0.55", linewidth=0.8, label="episode return from A")
        window = max(1, min(50, len(r) // 10))
        smooth = np.convolve(r, np.ones(window) / window, mode="valid")
        ax.plot(e[window - 1 :], smooth, color="tab:blue", linewidth=2, label=f"moving average ({window})")
        hit = reached[from_start]
        ax.scatter(e[hit], r[hit], s=8, color="tab:green", label="reached B", zorder=3)
    if optimum_return is not None:
        ax.axhline(optimum_return, color="black", linestyle="--", label="exact optimum (Dijkstra)")
    ax.set_xlabel("training episode")
    ax.set_ylabel("return [s of cost]" if optimum_return is not None else "return")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def write_config(run: Path, config) -> None:
    write_text_atomic(run / "config.json", json.dumps(config_to_json(config), indent=2) + "\n")


# ---- policies -------------------------------------------------------------------------------


def greedy_rollout(env: UavGridEnv, act, max_steps: int) -> list[tuple[int, int]]:
    """Cells visited by the greedy policy ``act(obs) -> action`` from the env's start."""
    obs, info = env.reset(seed=0)
    path = [info["cell"]]
    for _ in range(max_steps):
        obs, _, terminated, _, info = env.step(act(obs))
        path.append(info["cell"])
        if terminated:
            break
    return path


def load_policy(run: str | os.PathLike):
    """(algo, EnvConfig, greedy act function, observation size) of a run folder's ``policy.pt``."""
    path = Path(run) / "policy.pt"
    if not path.is_file():
        raise InputError("no policy.pt: not a finished training run", source=str(run))
    payload = torch.load(path, weights_only=False)
    env_config = config_from_json(EnvConfig, payload["env"])
    network = mlp(payload["obs_dim"], payload["num_actions"], tuple(payload["hidden"]), payload["fourier"])
    network.load_state_dict(payload["state_dict"])
    network.eval()

    def act(obs) -> int:
        with torch.no_grad():
            return int(torch.argmax(network(torch.as_tensor(obs, dtype=torch.float32))).item())

    return payload["algo"], env_config, act, int(payload["obs_dim"])


def save_policy(run: Path, algo: str, config, network: nn.Sequential, obs_dim: int, num_actions: int) -> None:
    """``policy.pt``: the network whose argmax is the greedy action (actor logits or Q-values),
    with what rebuilds it (``config.hidden``, ``config.fourier``) and the run's EnvConfig."""
    save_torch(run / "policy.pt", {
        "algo": algo, "env": asdict(config.env), "obs_dim": obs_dim, "num_actions": num_actions,
        "hidden": list(config.hidden), "fourier": config.fourier, "state_dict": network.state_dict(),
    })


# ---- the training loop both agents share ------------------------------------------------------


def reward_scale_of(env: UavGridEnv, scale: float | None) -> float:
    """Factor applied to rewards before learning: by default 1 / (flight time of one move), so a
    plain move costs about -1 (the logged returns stay in the environment's units)."""
    if scale is not None:
        return float(scale)
    if env.reward_kind == "cost":
        return env.graph.weights.speed_mps / env.graph.cell_m
    return 1.0


def optimum_of(env: UavGridEnv) -> tuple[list[tuple[int, int]], float]:
    """The Dijkstra path and its cost [s] on the env's map, start and goal."""
    from .exact import optimal_path

    path = optimal_path(env.graph, env.start, env.goal)
    return path, env.graph.path_cost_s([env.graph.index(*c) for c in path])


def evaluate(env: UavGridEnv, act, max_steps: int) -> dict:
    """Greedy roll-out of ``act`` with the exact planners' metrics and ``optimality_gap``."""
    from .metrics import path_metrics

    path = greedy_rollout(env, act, max_steps)
    metrics = path_metrics(env.graph, path, env.goal)
    _, best = optimum_of(env)
    metrics["optimal_cost"] = best
    metrics["optimality_gap"] = (metrics["cost"] / best - 1.0) if metrics["reached"] and best > 0 else None
    return {"path": [list(c) for c in path], "metrics": metrics}


def run_training(agent, config, run: Path, *, resume: bool = False, progress: bool | None = None) -> dict:
    """Train ``agent`` (an object of :mod:`planner.ac` or :mod:`planner.ddqn`) into ``run``.

    Writes ``config.json``, ``metrics.csv``, ``checkpoint.pt`` every
    ``config.checkpoint_every`` episodes and at the end, ``policy.pt``, ``evaluation.json`` and
    ``learning_curve.png``. With ``resume``, continues from ``checkpoint.pt`` up to
    ``config.episodes``; the result is the same as an uninterrupted run.
    """
    import time

    from tqdm.auto import tqdm

    run = Path(run)
    run.mkdir(parents=True, exist_ok=True)
    checkpoint_path = run / "checkpoint.pt"
    log = MetricsLog(run / "metrics.csv")
    if resume:
        state = torch.load(checkpoint_path, weights_only=False)
        agent.load_state_dict(state["agent"])
        agent.vec.load_state(state["vec"])
        log.rows = state["metrics"]
        counters = state["counters"]
    else:
        counters = {"episodes": 0, "env_steps": 0, "seconds": 0.0}
    write_config(run, config)

    def checkpoint():
        save_torch(checkpoint_path, {"agent": agent.state_dict(), "vec": agent.vec.state(),
                                     "metrics": log.rows, "counters": counters})
        log.write()

    started = time.perf_counter() - counters["seconds"]
    bar = tqdm(total=config.episodes, initial=counters["episodes"], desc=f"training {agent.name}", unit="ep",
               disable=None if progress is None else not progress)
    next_checkpoint = (counters["episodes"] // config.checkpoint_every + 1) * config.checkpoint_every
    while counters["episodes"] < config.episodes:
        finished = agent.step(counters["episodes"])
        counters["env_steps"] += agent.vec.num_envs
        for episode in finished:
            if counters["episodes"] >= config.episodes:
                break
            counters["episodes"] += 1
            log.add({"episode": counters["episodes"], **episode, "env_steps": counters["env_steps"]})
            bar.update(1)
        if counters["episodes"] >= next_checkpoint and counters["episodes"] < config.episodes:
            counters["seconds"] = time.perf_counter() - started
            checkpoint()
            next_checkpoint += config.checkpoint_every
    bar.close()
    counters["seconds"] = time.perf_counter() - started
    checkpoint()

    env = agent.vec.env
    save_policy(run, agent.name, config, agent.policy_network, agent.vec.obs_dim, env.action_space.n)
    _, _, act, _ = load_policy(run)
    evaluation = evaluate(config.env.make(env.graph.channel_map), act, config.env.max_episode_steps)
    first_reach = next((row["episode"] for row in log.rows if row["reached"] and row["from_start"]), None)
    evaluation.update({"algo": agent.name, "seed": config.seed, "episodes": counters["episodes"],
                       "env_steps": counters["env_steps"], "train_seconds": round(counters["seconds"], 3),
                       "first_reach_episode": first_reach})
    write_text_atomic(run / "evaluation.json", json.dumps(evaluation, indent=2, allow_nan=False) + "\n")
    optimum = -evaluation["metrics"]["optimal_cost"] if env.reward_kind == "cost" else None
    plot_learning_curve(log.rows, run / "learning_curve.png", optimum_return=optimum,
                        title=f"{agent.name} on {Path(config.env.channel_map).name}, reward {env.reward_kind}, seed {config.seed}")
    return evaluation

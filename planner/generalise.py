"""A goal-conditioned planner: one policy for many (start, goal) pairs and many maps.

The observation carries the goal as an offset from the UAV, a local SINR patch and, per move,
whether it hands over or stays (``include_goal`` with ``relative_goal``, ``sinr_patch``,
``move_features`` of :class:`planner.env.UavGridEnv`): nothing in it depends on the grid's
size or on the number of stations, so one policy trained on several cities plans on maps and
goals it has not seen, an InSite grid of another shape included. Training draws, for every
episode, a map, a goal and a start at random (:class:`TaskGrid`) and runs the double-DQN
agent of :mod:`planner.ddqn` on them, on the cost reward. Evaluation flies the greedy policy
through ``UavGridEnv`` itself on held-out pairs and maps, against Dijkstra.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from infra.errors import InputError
from infra.fileio import json_text, prepare_output_dir, write_text_atomic
from raytrace.channelmap import ChannelMap

from .ddqn import DDQNAgent, DDQNConfig
from .env import UavGridEnv, valid_moves
from .env_config import EnvConfig
from .exact import optimal_path
from .metrics import path_metrics
from .networks import seed_everything
from .run_files import load_policy, save_policy
from .training import greedy_rollout

#: One (start, goal) pair in HOLDOUT is never drawn for training, so evaluation can use unseen pairs.
HOLDOUT = 5


def is_held_out(start: int, goal: int, num_cells: int, holdout: int = HOLDOUT) -> bool:
    """Whether the pair of cell indices is reserved for evaluation."""
    return holdout > 0 and (start * num_cells + goal) % holdout == 0


class TaskGrid:
    """``num_envs`` copies of UavGridEnv over several maps, each episode with its own map, goal
    and start drawn by ``rng``; the interface of :class:`planner.vector_env.VectorGrid`.

    The maps may differ in size and in their stations when the observation does not depend on
    them (``relative_goal`` and ``move_features`` instead of ``include_serving``): every map's
    cells are numbered one after the other in one index space (``offsets``). Moves and rewards
    come from each map's environment (``next_cell``, ``reward_of``, the cost reward, which does
    not depend on the goal); an episode terminates when it enters its goal.
    """

    def __init__(self, envs: list[UavGridEnv], num_envs: int, max_episode_steps: int, rng: np.random.Generator,
                 holdout: int = HOLDOUT):
        if len({e.observation_space.shape for e in envs}) != 1:
            raise InputError("the maps of a goal-conditioned run need observations of one size: with the "
                             "absolute position or the serving station's one-hot, the same grid and stations; "
                             "with relative_goal and move_features, the same kind of map (layered or not)")
        if any(e.reward_kind != "cost" or not e.include_goal for e in envs):
            raise InputError("goal-conditioned training uses reward='cost' and include_goal=True")
        if len({e.action_space.n for e in envs}) != 1:
            raise InputError("the maps of a goal-conditioned run must all be layered or all single-altitude")
        self.env, self.envs = envs[0], envs
        sizes = [e.graph.num_cells for e in envs]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        total, num_actions = int(self.offsets[-1]), self.env.action_space.n
        self.next_cell = np.zeros((total, num_actions), dtype=np.int64)
        self.reward = np.zeros((total, num_actions))
        self.obs_table = np.zeros((total, self.env.observation_space.shape[0]), dtype=np.float32)
        open_cells = []
        for m, env in enumerate(envs):
            base = int(self.offsets[m])
            rows = slice(base, base + env.graph.num_cells)  # every cell's moves, the env's goal included
            self.next_cell[rows], self.reward[rows] = base + env.graph.next_cells, env.move_rewards()
            for s in range(env.graph.num_cells):
                env._cell = s
                self.obs_table[base + s] = env._get_obs()  # the goal slots (env.goal_slice) are set per copy
            cells = np.flatnonzero(~env.graph.blocked)  # a flight starts and ends outside buildings
            if len(cells) < 2:
                raise InputError(f"map {m} has fewer than two open cells")
            open_cells.append(cells)
        self.open_cells = open_cells  # per map, local indices
        self.valid = valid_moves(self.next_cell)
        self.serving = np.concatenate([e.graph.serving for e in envs])
        self.sinr_db = np.concatenate([e.graph.sinr_db for e in envs])
        self.map_of = np.repeat(np.arange(len(envs)), sizes)
        self.goal_slice = self.env.goal_slice
        self.num_envs, self.max_episode_steps, self.rng, self.holdout = num_envs, max_episode_steps, rng, holdout
        self.trajectories = [[] for _ in range(num_envs)]  # (cell, action, reward, next_cell) per copy
        self.finished_trajectories = []  # (map, trajectory) of episodes that ended in the last step
        self.map = np.zeros(num_envs, dtype=np.int64)
        self.goal = np.zeros(num_envs, dtype=np.int64)  # global indices, as cell
        self.cell = np.zeros(num_envs, dtype=np.int64)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.returns = np.zeros(num_envs)
        self.handovers = np.zeros(num_envs, dtype=np.int64)
        self.sinr_sum = np.zeros(num_envs)
        for i in range(num_envs):
            self._reset_copy(i)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_table.shape[1])

    def _obs(self, maps, cells, goals) -> np.ndarray:
        """Observations of global ``cells`` with global ``goals`` on ``maps``."""
        obs = self.obs_table[cells].copy()
        maps, cells, goals = np.broadcast_arrays(np.asarray(maps), np.asarray(cells), np.asarray(goals))
        for m in np.unique(maps):
            rows = maps == m
            base = self.offsets[m]
            obs[rows, self.goal_slice] = self.envs[m].goal_features(cells[rows] - base, goals[rows] - base)
        return obs

    def observe(self) -> np.ndarray:
        return self._obs(self.map, self.cell, self.goal)

    def action_masks(self) -> np.ndarray:
        return self.valid[self.cell]

    def _reset_copy(self, i: int) -> None:
        m = int(self.rng.integers(len(self.envs)))
        cells, n = self.open_cells[m], self.envs[m].graph.num_cells
        # Pairs that are_held_out() are kept for evaluation; about one pair in ``holdout`` is, so
        # a draw is kept with probability >= 1 - 1/holdout; the bound only stops a degenerate grid.
        for _ in range(10_000):
            g = int(self.rng.integers(len(cells)))
            k = int(self.rng.integers(len(cells) - 1))
            goal, start = int(cells[g]), int(cells[k + (k >= g)])  # any open cell but the goal
            if not is_held_out(start, goal, n, self.holdout):
                break
        else:
            raise InputError("no training pair is left outside the held-out pairs on this grid")
        base = int(self.offsets[m])
        self.map[i], self.goal[i], self.cell[i] = m, base + goal, base + start
        self.steps[i] = self.handovers[i] = 0
        self.returns[i] = 0.0
        self.sinr_sum[i] = self.sinr_db[self.cell[i]]

    def step(self, actions: np.ndarray):
        m, u = self.map, self.cell
        v = self.next_cell[u, actions]
        reward = self.reward[u, actions]
        terminated = v == self.goal
        self.steps += 1
        truncated = (self.steps >= self.max_episode_steps) & ~terminated
        self.returns += reward
        self.handovers += self.serving[u] != self.serving[v]
        self.sinr_sum += self.sinr_db[v]
        next_obs = self._obs(m, v, self.goal)
        self.next_masks = self.valid[v]
        for i in range(self.num_envs):
            self.trajectories[i].append((int(u[i]), int(actions[i]), float(reward[i]), int(v[i])))
        self.cell = v
        finished = []
        self.finished_trajectories = []
        for i in np.flatnonzero(terminated | truncated):
            self.finished_trajectories.append((int(m[i]), self.trajectories[i]))
            self.trajectories[i] = []
            finished.append({"return": float(self.returns[i]), "length": int(self.steps[i]),
                             "reached": bool(terminated[i]), "handovers": int(self.handovers[i]),
                             "avg_sinr_db": float(self.sinr_sum[i] / (self.steps[i] + 1)), "from_start": False})
            self._reset_copy(i)
        return next_obs, reward, terminated, truncated, finished


class HindsightDDQN(DDQNAgent):
    """Double DQN with hindsight experience replay (Andrychowicz et al., 2017), "future"
    strategy: every finished episode is stored again ``relabel`` times per transition with the
    goal replaced by a cell the UAV reached later in that episode. The cost reward does not
    depend on the goal, so a relabelled transition is exactly one the environment would give
    for that goal; it terminates when it enters the new goal."""

    name = "ddqn-goal"
    #: The double DQN's, but no curriculum: a TaskGrid draws its own starts and goals.
    MAP_DEFAULTS = {**DDQNAgent.MAP_DEFAULTS, "curriculum": (0.0, 0.0)}

    def __init__(self, config: DDQNConfig, vec: TaskGrid, relabel: int = 4):
        if config.curriculum:
            raise InputError("a goal-conditioned run draws its own starts and goals; it has no curriculum",
                             key="curriculum")
        super().__init__(config, vec=vec)
        self.relabel = relabel

    def step(self, episodes_done: int) -> list[dict]:
        finished = super().step(episodes_done)
        vec = self.vec
        for m, trajectory in vec.finished_trajectories:
            cells = np.array([t[0] for t in trajectory])
            actions = np.array([t[1] for t in trajectory])
            rewards = np.array([t[2] for t in trajectory]) * self.scale
            next_cells = np.array([t[3] for t in trajectory])
            length = len(trajectory)
            for _ in range(self.relabel):
                future = self.rng.integers(np.arange(length), length)  # an index j >= t for every t
                goals = next_cells[future]
                maps = np.full(length, m)
                self._store(vec._obs(maps, cells, goals), actions, rewards, vec._obs(maps, next_cells, goals),
                            (next_cells == goals).astype(np.float32), vec.valid[next_cells])
        return finished


@dataclass
class GeneraliseConfig:
    """A goal-conditioned run: the DDQN hyperparameters (``agent``), the observation extras and
    the truncation of training episodes; ``agent.env`` only carries the observation flags.
    ``relative_goal`` and ``move_features`` (default) make the observation independent of the
    grid and of the stations; ``include_serving`` (the station's one-hot) ties it to maps with
    as many stations, and ``relative_goal=False`` (the absolute cell) to one grid size."""

    agent: DDQNConfig = field(default_factory=lambda: DDQNConfig(episodes=20_000, episode_steps=80, num_envs=16,
                                                                exploration_fraction=0.3, buffer_size=100_000))
    sinr_patch: int = 1
    include_serving: bool = False
    relative_goal: bool = True
    move_features: bool = True
    relabel: int = 4

    def env_config(self) -> EnvConfig:
        return EnvConfig(include_goal=True, sinr_patch=self.sinr_patch, include_serving=self.include_serving,
                         relative_goal=self.relative_goal, move_features=self.move_features)


def _envs(maps: list[ChannelMap], config: GeneraliseConfig) -> list[UavGridEnv]:
    return [config.env_config().make(cm) for cm in maps]


def train_goal_conditioned(config: GeneraliseConfig, maps: list[ChannelMap], run: str | Path,
                           *, progress: bool | None = None) -> dict:
    """Train one policy over ``maps`` and random (start, goal) pairs; writes ``run/policy.pt``,
    ``run/config.json`` and ``run/training.json``; returns the training summary."""
    from tqdm.auto import tqdm

    run = prepare_output_dir(run, what="run folder")
    agent_config = replace(config.agent, env=config.env_config())
    rng = seed_everything(agent_config.seed)
    vec = TaskGrid(_envs(maps, config), agent_config.num_envs, agent_config.episode_steps, rng)
    agent = HindsightDDQN(agent_config, vec, relabel=config.relabel)  # shares vec's generator
    agent_config = agent.config  # with the settings left to the map decided
    started = time.perf_counter()
    done, reached = 0, 0
    with tqdm(total=agent_config.episodes, desc="training goal-conditioned ddqn", unit="ep",
              disable=None if progress is None else not progress) as bar:
        # Several copies can finish in one step; only the first episodes up to the budget count,
        # so exactly agent_config.episodes are trained on whatever the floating point does.
        while done < agent_config.episodes:
            finished = agent.step(done)[: agent_config.episodes - done]
            done += len(finished)
            reached += sum(e["reached"] for e in finished)
            bar.update(len(finished))
    seconds = time.perf_counter() - started
    save_policy(run, "ddqn-goal", agent_config, agent.q, vec.obs_dim, vec.env.action_space.n)
    decided = replace(config, agent=replace(agent_config, env=config.agent.env))  # what the map decided included
    write_text_atomic(run / "config.json", json_text(asdict(decided)) + "\n")
    summary = {"episodes": done, "train_seconds": round(seconds, 2), "training_success_rate": reached / max(done, 1),
               "maps": [cm.meta_value("city", "name", kind=str) for cm in maps]}
    write_text_atomic(run / "training.json", json_text(summary) + "\n")
    return summary


def evaluate_pairs(run: str | Path, channel_map: ChannelMap, pairs: list[tuple], max_steps: int = 200,
                   *, loop_guard: bool = True) -> dict:
    """Success rate and optimality gaps of a goal-conditioned policy on (start, goal) pairs of
    ``channel_map`` (of any size when the policy's observation is relative), flown with or
    without the loop guard of :func:`planner.training.greedy_rollout`."""
    _, flags, act, obs_dim = load_policy(run)

    gaps, reached = [], 0
    for start, goal in pairs:
        env = replace(flags, start=start, goal=goal).make(channel_map)
        if env.observation_space.shape[0] != obs_dim:
            raise InputError("the policy's observation does not fit this map: it was trained with the absolute "
                             "position or the stations' one-hot, on another grid or number of stations")
        path = greedy_rollout(env, act, max_steps, loop_guard=loop_guard)
        metrics = path_metrics(env.graph, path, goal)
        best = env.graph.path_cost_s([env.graph.index(*c) for c in optimal_path(env.graph, start, goal)])
        if metrics["reached"]:
            reached += 1
            gaps.append(metrics["cost"] / best - 1.0)
    return {"pairs": len(pairs), "success_rate": reached / max(len(pairs), 1),
            "median_gap": statistics.median(gaps) if gaps else None,
            "p90_gap": float(np.quantile(gaps, 0.9)) if gaps else None}


def held_out_pairs(nx: int, ny: int, count: int, rng: np.random.Generator, min_moves: int = 5,
                   open_cells: np.ndarray | None = None) -> list[tuple]:
    """``count`` (start, goal) pairs, at least ``min_moves`` apart, that training never draws,
    both in ``open_cells`` ((ny, nx) bool; default: every cell)."""
    pairs = []
    for _ in range(1000 * count):  # about one draw in 5 * 2 is kept on a 20 x 20 grid
        if len(pairs) == count:
            break
        a = (int(rng.integers(nx)), int(rng.integers(ny)))
        b = (int(rng.integers(nx)), int(rng.integers(ny)))
        if open_cells is not None and not (open_cells[a[1], a[0]] and open_cells[b[1], b[0]]):
            continue
        index_a, index_b = a[1] * nx + a[0], b[1] * nx + b[0]
        if abs(a[0] - b[0]) + abs(a[1] - b[1]) >= min_moves and is_held_out(index_a, index_b, nx * ny):
            pairs.append((a, b))
    if len(pairs) < count:
        raise InputError(f"found only {len(pairs)} of {count} held-out pairs {min_moves} moves apart on a {nx} x {ny} grid")
    return pairs

"""A vectorised copy of the environment: many copies of ``UavGrid-v0`` stepped at once, built from the
environment's own transition model (``env.P``) and observations, so that training sees exactly the
environment's dynamics and rewards, only batched.
"""

from __future__ import annotations

import numpy as np
import torch

from .env import UavGridEnv
from .env_config import moves_to_goal


class VectorGrid:
    """``num_envs`` copies of a UavGridEnv stepped together, with automatic reset.

    Arrays come from the environment: ``next_cell[s, a]``, ``reward[s, a]``, ``terminal[s, a]``
    from its model (``env.next_cells``, ``env.rewards``, ``env.terminals``, the tables of
    ``env.P``), and ``obs_table[s]`` from its observation of cell ``s``.

    Exploring starts: the env's own option (``env.exploring_starts``, :class:`planner.env.UavGridEnv`),
    applied as the env applies it: that share of the episodes begins in a uniformly random open
    cell other than the goal (drawn with ``rng``, the run's generator, where the env would draw
    with its ``np_random``) instead of the env's start, so that the goal is found early; every
    episode says whether it began at the start (``from_start``). Rewards are the env's unscaled
    ones (its tables); a learner multiplies them by ``env.reward_scale``.
    With ``curriculum`` > 0 (a reverse curriculum, Florensa et al. 2017) those cells are drawn
    among the ones at most r moves from the goal, r growing linearly from 1 to the farthest
    cell over the first ``curriculum`` share of training (``progress``, set by the training
    loop): on large or layered grids a random walk from a random cell seldom finds the one goal
    cell, starts near it do, and the values spread back from there.
    """

    def __init__(self, env: UavGridEnv, num_envs: int, max_episode_steps: int, *,
                 rng: np.random.Generator | None = None, curriculum: float = 0.0):
        n, num_actions = env.graph.num_cells, env.action_space.n
        self.env = env
        self.next_cell, self.reward, self.terminal = env.next_cells, env.rewards, env.terminals
        self.obs_table = np.stack([self._obs_of(env, s) for s in range(n)]).astype(np.float32)
        if env.observation == "fourier":  # the whole table at once (the same bits as cell by cell)
            self.obs_table = env.encode(self.obs_table)
        self.valid = env.valid_moves
        self.serving = env.graph.serving
        self.sinr_db = env.graph.sinr_db
        self.start = env.graph.index(*env.start)
        self.goal = env.graph.index(*env.goal)
        self.open_cells = env.open_cells  # the env's exploring starts draw from the same cells
        self.curriculum, self.progress = float(curriculum), 0.0
        if self.curriculum > 0:
            moves = moves_to_goal(env)
            reachable = self.open_cells[np.isfinite(moves[self.open_cells])]
            order = np.argsort(moves[reachable], kind="stable")
            self.by_distance = reachable[order]  # open cells, nearest to the goal first
            self.sorted_moves = moves[reachable][order]
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.rng = rng or np.random.default_rng(0)
        self.cell = np.full(num_envs, self.start)
        self.from_start = np.ones(num_envs, dtype=bool)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.returns = np.zeros(num_envs)
        self.handovers = np.zeros(num_envs, dtype=np.int64)
        self.sinr_sum = np.array([self.sinr_db[self.start]] * num_envs)

    @property
    def exploring_starts(self) -> float:
        """Share of episodes that begin in a random open cell: the env's option."""
        return self.env.exploring_starts

    @staticmethod
    def _obs_of(env: UavGridEnv, cell: int) -> np.ndarray:
        env._cell = cell
        return env._get_obs(raw=True)

    def state(self) -> dict:
        """Episode state of every copy, for checkpoints (tensors, which ``torch.load`` reads
        with ``weights_only=True``)."""
        return {k: torch.from_numpy(getattr(self, k).copy())
                for k in ("cell", "steps", "returns", "handovers", "sinr_sum", "from_start")}

    def load_state(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value).copy())

    @property
    def obs_dim(self) -> int:
        return int(self.obs_table.shape[1])

    def observe(self) -> np.ndarray:
        return self.obs_table[self.cell]

    def action_masks(self) -> np.ndarray:
        """(num_envs, num_actions) bool: the moves that leave each copy's cell (see :func:`valid_moves`)."""
        return self.valid[self.cell]

    def step(self, actions: np.ndarray):
        """Step every copy; returns (next_obs, reward, terminated, truncated, finished_episodes).

        ``next_obs`` is the observation after the move (before any reset), so that a learner
        can bootstrap from it; finished copies are reset to the start afterwards.
        ``finished_episodes`` lists dicts (return, length, reached, handovers, avg_sinr_db).
        """
        u = self.cell
        v = self.next_cell[u, actions]
        self.stepped_cells = (u, v)  # observations are obs_table rows: a learner may keep these instead
        reward = self.reward[u, actions]
        terminated = self.terminal[u, actions]
        self.steps += 1
        truncated = (self.steps >= self.max_episode_steps) & ~terminated
        self.returns += reward
        self.handovers += self.serving[u] != self.serving[v]
        self.sinr_sum += self.sinr_db[v]
        next_obs = self.obs_table[v]
        self.next_masks = self.valid[v]  # the moves out of the cells entered, for bootstrapping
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
        if random_start and self.curriculum > 0:
            radius = 1.0 + min(1.0, self.progress / self.curriculum) * (self.sorted_moves[-1] - 1.0)
            count = max(1, int(np.searchsorted(self.sorted_moves, radius, side="right")))
            cell = int(self.by_distance[self.rng.integers(0, count)])
        elif random_start:
            cell = self.env.random_open_cell(self.rng)  # any open cell but the goal, as the env's own resets
        self.cell[i], self.from_start[i] = cell, not random_start

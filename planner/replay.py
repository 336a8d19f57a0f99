"""Replay memory of transitions: uniform or prioritised sampling, the settings both agents share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .vector_env import VectorGrid


@dataclass
class ReplaySettings:
    """The fields of a config whose agent learns from replay (:class:`ReplayMemory`): the double
    DQN's and the actor-critic's with ``critic="replay"``.

    buffer_size : replay capacity [transitions]; batch_size : transitions per update;
    learning_starts : transitions collected before the first update; target_update_interval :
    gradient steps between hard copies of the learning network into its target; epsilon_start,
    epsilon_end, exploration_fraction : the share of moves replaced by uniformly random allowed
    ones decays linearly from ``epsilon_start`` to ``epsilon_end`` over that fraction of the
    episodes (None: from the map).
    """

    buffer_size: int = 50_000
    batch_size: int = 128
    learning_starts: int = 1_000
    target_update_interval: int = 250
    epsilon_start: float = 1.0
    epsilon_end: float = 0.02
    exploration_fraction: float | None = None

#: Allowed values of :class:`ReplaySettings` (see :func:`check_fields`).
REPLAY_RANGES = {
    "buffer_size": ("int", 1, 10_000_000), "batch_size": ("int", 1, 65_536), "learning_starts": ("int", 0, 10**9),
    "target_update_interval": ("int", 1, 10**9), "epsilon_start": ("float", 0.0, 1.0),
    "epsilon_end": ("float", 0.0, 1.0), "exploration_fraction": ("open_or_none", 0.0, 1.0),
}


class ReplayMemory:
    """A ring buffer of transitions and epsilon-greedy moves, as the double DQN uses them and the
    actor-critic with ``critic="replay"``: a mixin of :class:`VectorAgent` (its ``rng``, ``vec``,
    ``config.buffer_size``, ``config.batch_size``, ``num_actions``).

    On a :class:`VectorGrid` every observation is a row of its ``obs_table``: the buffer keeps the
    cells (an encoded observation is 34 to 323 values) and looks the rows up when it samples
    (``by_cell``); on other batches of environments (:class:`planner.generalise.TaskGrid`) it keeps
    the observations. ``keep_masks``: keep each transition's allowed moves in its first state too
    (an actor updated on the buffer's states needs them; from cells they are looked up instead).
    """

    def init_buffer(self, *, keep_masks: bool = False) -> None:
        size, obs_dim = self.config.buffer_size, self.obs_dim
        self.by_cell = isinstance(self.vec, VectorGrid)
        shape = (size,) if self.by_cell else (size, obs_dim)
        kind = np.int64 if self.by_cell else np.float32
        self.buffer = {
            "obs": np.zeros(shape, kind), "next_obs": np.zeros(shape, kind),
            "action": np.zeros(size, np.int64), "reward": np.zeros(size, np.float32),
            "terminated": np.zeros(size, np.float32), "next_mask": np.ones((size, self.num_actions), bool),
        }
        if keep_masks and not self.by_cell:
            self.buffer["mask"] = np.ones((size, self.num_actions), bool)
        self.position = self.filled = self.gradient_steps = 0

    def _store(self, obs, actions, reward, next_obs, terminated, next_mask, mask=None) -> None:
        """Append transitions to the ring buffer (the oldest are overwritten once it is full)."""
        size = self.config.buffer_size
        count = len(actions)
        slots = (self.position + np.arange(count)) % size
        if count > size:  # more at once than the buffer holds: the last ``size`` win, as one by one
            slots, keep = slots[-size:], slice(count - size, count)
        else:
            keep = slice(0, count)
        values = [("obs", obs), ("next_obs", next_obs), ("action", actions), ("reward", reward),
                  ("terminated", terminated), ("next_mask", next_mask)]
        if "mask" in self.buffer:
            values.append(("mask", np.ones((count, self.num_actions), bool) if mask is None else mask))
        for name, value in values:
            self.buffer[name][slots] = np.asarray(value)[keep]
        self.position = int((self.position + count) % size)
        self.filled = min(self.filled + count, size)

    def sample_batch(self, *, with_mask: bool = False) -> dict:
        """``config.batch_size`` transitions drawn uniformly (with replacement) from the buffer:
        tensors ``obs``, ``next_obs``, ``action``, ``reward``, ``terminated`` and the numpy
        ``next_mask``; with ``with_mask`` also ``mask``, the moves allowed in ``obs`` (kept, or
        looked up from the cells)."""
        index = self.rng.integers(0, self.filled, size=self.config.batch_size)
        b = self.buffer
        if self.by_cell:
            obs, next_obs = (torch.from_numpy(self.vec.obs_table[b[k][index]]) for k in ("obs", "next_obs"))
        else:
            obs, next_obs = (torch.from_numpy(b[k][index]) for k in ("obs", "next_obs"))
        batch = {"obs": obs, "next_obs": next_obs, "action": torch.from_numpy(b["action"][index]),
                 "reward": torch.from_numpy(b["reward"][index]), "terminated": torch.from_numpy(b["terminated"][index]),
                 "next_mask": b["next_mask"][index]}
        if with_mask:
            batch["mask"] = self.vec.valid[b["obs"][index]] if self.by_cell else b["mask"][index]
        return batch

    def epsilon(self, episodes_done: int) -> float:
        """Epsilon of the epsilon-greedy moves: from ``epsilon_start`` to ``epsilon_end``, linearly
        over ``exploration_fraction`` of the episodes, then constant."""
        c = self.config
        fraction = min(1.0, episodes_done / max(1.0, c.exploration_fraction * c.episodes))
        return c.epsilon_start + fraction * (c.epsilon_end - c.epsilon_start)

    def explore(self, actions: np.ndarray, mask, episodes_done: int) -> np.ndarray:
        """``actions`` with each replaced, with probability :meth:`epsilon`, by a move drawn
        uniformly among the allowed ones (``mask``; all of them when None)."""
        explore = self.rng.random(len(actions)) < self.epsilon(episodes_done)
        if mask is None:
            random_actions = self.rng.integers(0, self.num_actions, len(actions))
        else:  # uniform among the allowed moves: the k-th allowed one for k drawn below their count
            k = (self.rng.random(len(actions)) * mask.sum(axis=1)).astype(np.int64)
            random_actions = np.argmax(np.cumsum(mask, axis=1) > k[:, None], axis=1)
        return np.where(explore, random_actions, actions)

    def store_step(self, obs, actions, reward, next_obs, terminated, mask=None) -> None:
        """Store the transitions of one step of ``vec`` (its cells when ``by_cell``), with the env's
        rewards multiplied by the run's reward scale (``self.scale``: what the networks learn)."""
        if self.by_cell:
            obs, next_obs = self.vec.stepped_cells
        self._store(obs, actions, reward * self.scale, next_obs, terminated, self.vec.next_masks, mask)

    def buffer_state(self) -> dict:
        return {"buffer": {k: torch.from_numpy(v.copy()) for k, v in self.buffer.items()}, "position": self.position,
                "filled": self.filled, "gradient_steps": self.gradient_steps}

    def load_buffer_state(self, state: dict) -> None:
        self.buffer = {k: np.asarray(v.numpy()) for k, v in state["buffer"].items()}
        self.position, self.filled, self.gradient_steps = state["position"], state["filled"], state["gradient_steps"]

"""What the learned planners share: a vectorised copy of the environment, networks, seeding,
run folders (config, metrics, checkpoints, learning curve, policy) and greedy roll-outs.

The agents (:mod:`planner.ac`, :mod:`planner.ddqn`) step many copies of ``UavGrid-v0`` at once
through :class:`VectorGrid`, which is built from the environment's own transition model
(``env.P``) and observations, so that training sees exactly the environment's dynamics and
rewards, only batched.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import sys
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from infra.errors import InputError, is_finite_number
from infra.fileio import FOLDER_MARKER, LOCK_NAME, atomic_path, json_text, write_text_atomic
from raytrace.channelmap import ChannelMap

from .env import OBSERVATIONS, REWARDS, UavGridEnv, valid_moves
from .fourier import FourierFeatures
from .exact import MAX_ROLLOUT_STEPS
from .graph import CostWeights, GridGraph
from .settings import MAX_EPISODES, MAX_LEARNERS

METRICS_COLUMNS = ("episode", "return", "length", "reached", "handovers", "avg_sinr_db", "from_start", "env_steps")


@dataclass
class EnvConfig:
    """How the environment of a run is made (recorded in ``config.json``).

    channel_map : path of the ChannelMap (.npz); start, goal : (ix, iy) or (ix, iy, iz), None
    for the paper's A and B (in the lowest layer of a layered map); reward : ``cost`` or ``paper``; goal_bonus : paper reward at d + rho = 0;
    max_episode_steps : truncation; include_goal, sinr_patch, include_serving, relative_goal,
    move_features : observation extras (see :class:`planner.env.UavGridEnv`); ``sinr_patch``
    and ``move_features`` None adapt to the map (:meth:`resolved`); weights : the CostWeights
    as a dict; observation, fourier_frequencies : the env's ``xy`` or ``fourier`` observation
    (sinroute's agents set them from their ``fourier`` setting: the encoding is the env's);
    trained_map : the map the run trains on, as ``{"signature": ChannelMap.grid_signature(),
    "sha256": ChannelMap.channels_sha256()}``, set by ``sinroute train``; its policy then plans
    only on maps of that signature (:func:`check_trained_map`). None for runs that are not tied
    to one map (the goal-conditioned planner of :mod:`planner.generalise` checks its own).
    """

    channel_map: str = ""
    start: tuple[int, int] | None = None
    goal: tuple[int, int] | None = None
    reward: str = "cost"
    goal_bonus: float = 0.0
    max_episode_steps: int = 400
    include_goal: bool = False
    sinr_patch: int | None = None
    include_serving: bool = False
    relative_goal: bool = False
    move_features: bool | None = None
    weights: dict | None = None
    observation: str = "xy"
    fourier_frequencies: int = 8
    trained_map: dict | None = None

    def __post_init__(self):
        if not isinstance(self.channel_map, str):
            raise InputError(f"must be a file name, got {self.channel_map!r}", key="channel_map")
        for key in ("start", "goal"):
            cell = getattr(self, key)
            if cell is not None and not (isinstance(cell, (tuple, list)) and len(cell) in (2, 3) and all(
                    isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 0 for v in cell)):
                raise InputError(f"must be two or three non-negative integers (ix, iy[, iz]), got {cell!r}", key=key)
        check_choices(self, {"reward": REWARDS})
        for key in ("include_goal", "include_serving", "relative_goal", "move_features"):
            if not (isinstance(getattr(self, key), bool) or (key == "move_features" and self.move_features is None)):
                raise InputError(f"must be true or false, got {getattr(self, key)!r}", key=key)
        check_fields(self, {"goal_bonus": ("float", -1e9, 1e9), "max_episode_steps": ("int", 1, MAX_ROLLOUT_STEPS),
                            "sinr_patch": ("int_or_none", 0, 10), "fourier_frequencies": ("int", 1, 64)})
        check_choices(self, {"observation": OBSERVATIONS})
        if self.weights is not None:
            CostWeights.from_dict(self.weights)
        if self.trained_map is not None:
            _check_trained_map_record(self.trained_map)

    def resolved(self, channel_map: ChannelMap | None = None) -> "EnvConfig":
        """This config with the settings left to the map (None) decided from it.

        On a map where at least ``LOCAL_FEATURES_SHARE`` of the cells lie inside buildings or are
        reached by no station (a ground grid with holes, such as an InSite export at street
        level) the cost of the next move differs sharply from cell to cell: a cell without
        coverage costs ``w_sinr_s_per_db`` times ``sinr_target_db - sinr_floor_db`` more than
        its neighbour, 20 moves' time by default. A network that sees only (x, y) must carve those
        cliffs out of a smooth function; there the observation adds the SINR around the UAV
        (``sinr_patch`` 1) and, per move, whether it hands over or stays (``move_features``).
        On smooth maps (the paper's aerial grid) the observation stays the paper's (x, y)."""
        if self.sinr_patch is not None and self.move_features is not None:
            return self
        channel_map = channel_map if channel_map is not None else ChannelMap.load(self.channel_map)
        rough = is_rough(GridGraph(channel_map, CostWeights(**self.weights) if self.weights else None))
        return replace(self, sinr_patch=(1 if rough else 0) if self.sinr_patch is None else self.sinr_patch,
                       move_features=rough if self.move_features is None else self.move_features)

    def make(self, channel_map: ChannelMap | None = None, **options) -> UavGridEnv:
        """The env of this config; ``options`` are the env's training options that a run sets
        rather than the map (``exploring_starts``, ``reward_scale``: :class:`VectorAgent`)."""
        unknown = sorted(set(options) - {"exploring_starts", "reward_scale"})
        if unknown:
            raise InputError(f"unknown env option {unknown[0]!r}; known: exploring_starts, reward_scale", key="options")
        if self.trained_map is not None and isinstance(channel_map, ChannelMap):
            check_trained_map(self, channel_map)
        if self.sinr_patch is None or self.move_features is None:
            channel_map = channel_map if channel_map is not None else ChannelMap.load(self.channel_map)
            return self.resolved(channel_map).make(channel_map, **options)
        return UavGridEnv(
            channel_map if channel_map is not None else self.channel_map,
            start=self.start,
            goal=self.goal,
            reward=self.reward,
            weights=CostWeights(**self.weights) if self.weights else None,
            include_goal=self.include_goal,
            sinr_patch=self.sinr_patch,
            include_serving=self.include_serving,
            relative_goal=self.relative_goal,
            move_features=self.move_features,
            goal_bonus=self.goal_bonus,
            observation=self.observation,
            fourier_frequencies=self.fourier_frequencies,
            **options,
        )


def describe_signature(signature: dict) -> str:
    """``81 x 57 cells of 10 m, 1 altitude, 5 stations`` (:meth:`ChannelMap.grid_signature`)."""
    altitudes = signature.get("altitude_m")
    layers = "altitude unknown" if altitudes is None else (
        f"{len(altitudes)} altitude{'s' if len(altitudes) > 1 else ''} "
        f"({', '.join(f'{a:g}' for a in altitudes)} m)")
    return (f"{signature['nx']} x {signature['ny']} cells of {signature['cell_m']:g} m, {layers}, "
            f"{signature['num_tx']} station{'s' if signature['num_tx'] != 1 else ''}")


def map_record(channel_map: ChannelMap) -> dict:
    """What ``EnvConfig.trained_map`` records of the map a run trains on."""
    return {"signature": channel_map.grid_signature(), "sha256": channel_map.channels_sha256()}


def _check_trained_map_record(record) -> None:
    signature = record.get("signature") if isinstance(record, dict) else None
    ok = isinstance(signature, dict) and isinstance(record.get("sha256"), str) and set(signature) == {
        "nx", "ny", "cell_m", "altitude_m", "num_tx"} and all(
        isinstance(signature[k], int) and not isinstance(signature[k], bool) and 0 < signature[k] <= 10 ** 7
        for k in ("nx", "ny", "num_tx")) and is_finite_number(signature["cell_m"]) and (
        signature["altitude_m"] is None or (isinstance(signature["altitude_m"], list) and 0 < len(
            signature["altitude_m"]) <= 10 ** 4 and all(is_finite_number(a) for a in signature["altitude_m"])))
    if not ok:
        raise InputError("must be {signature: {nx, ny, cell_m, altitude_m, num_tx}, sha256} as sinroute "
                         "writes it", key="trained_map")


def check_trained_map(env: EnvConfig, channel_map: ChannelMap, *, same_channels: bool = False,
                      source: str | None = None, map_name: str = "this map") -> None:
    """Refuse ``channel_map`` for a policy (or a run, ``source``) trained on another grid:
    another shape, cell size, altitude layers or number of stations
    (:meth:`ChannelMap.grid_signature`); with ``same_channels`` (resuming a run) also a map
    whose channels changed since the run started."""
    if env.trained_map is None:
        return
    trained, here = env.trained_map["signature"], channel_map.grid_signature()
    same = {k: trained[k] for k in trained if k != "cell_m"} == {k: here[k] for k in here if k != "cell_m"} and \
        math.isclose(trained["cell_m"], here["cell_m"], rel_tol=1e-3)
    if not same:
        raise InputError(f"trained on {describe_signature(trained)} ({env.channel_map}), but {map_name} has "
                         f"{describe_signature(here)}; a policy plans only on the grid it was trained on "
                         f"(train one on this map)", source=source)
    if same_channels and env.trained_map["sha256"] != channel_map.channels_sha256():
        raise InputError(f"the channel map {env.channel_map} changed since the run started (its channels' "
                         f"SHA-256 differs from the one the run recorded); resuming would train on another "
                         f"map: start a new run on it", source=source)


#: Share of a map's cells inside buildings or without coverage from which the agents see what
#: lies around them (:meth:`EnvConfig.resolved`); the paper's map has none, the DeepMIMO LA ground
#: grid 54 %, the layered realistic demo map 0.8 %.
LOCAL_FEATURES_SHARE = 0.02
#: Training episodes are cut after this many times the most moves any open cell needs to the
#: goal, and never before 100 steps (:func:`auto_episode_steps`).
EPISODE_STEPS_PER_MOVE = 2.5
MIN_EPISODE_STEPS = 100


def is_rough(graph: GridGraph) -> bool:
    """Whether at least ``LOCAL_FEATURES_SHARE`` of the map's cells are inside buildings or reached
    by no station: where the defaults that adapt to the map change (:meth:`EnvConfig.resolved`,
    the actor-critic's ``max_grad_norm``)."""
    return float(np.mean(graph.blocked | (graph.serving < 0))) >= LOCAL_FEATURES_SHARE


def auto_episode_steps(env: UavGridEnv) -> int:
    """Truncation of training episodes on ``env``'s map: ``EPISODE_STEPS_PER_MOVE`` times the
    fewest moves to the goal from the farthest open cell (an exploring start can begin there,
    and a policy still learning needs slack), at least ``MIN_EPISODE_STEPS`` (the paper's
    20 x 20 grid: its farthest cell is 31 moves away, so 100 as before), at most the rollout limit."""
    moves = moves_to_goal(env)[env.open_cells]
    farthest = float(moves[np.isfinite(moves)].max()) if np.isfinite(moves).any() else 0.0
    return int(min(MAX_ROLLOUT_STEPS, max(MIN_EPISODE_STEPS, np.ceil(EPISODE_STEPS_PER_MOVE * farthest))))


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


def masked(values, mask):
    """``values`` (logits or Q-values, a tensor) where ``mask`` (numpy bool, :func:`planner.env.valid_moves`)
    allows, -1e9 elsewhere
    (a finite number, so that softmax, log-softmax and entropies stay free of NaN)."""
    if mask is None:
        return values
    return torch.where(torch.from_numpy(np.asarray(mask)), values, torch.tensor(-1e9, dtype=values.dtype))


#: The actor-critic's step budget left to the map (``step_budget``, the online critic on one
#: altitude): this many times the mean fewest moves to the goal from the open cells
#: (:func:`auto_step_budget`).
STEP_BUDGET_PER_MOVE = 2.0


def auto_step_budget(env: UavGridEnv) -> float:
    """Mean steps per episode a run on ``env``'s map may take (``step_budget``):
    :data:`STEP_BUDGET_PER_MOVE` times the mean fewest moves to the goal from the open cells,
    where nearly every episode begins (exploring starts). A policy that has learned the map flies
    each of them in about that mean; twice it leaves room for the episodes of a policy still
    learning, and cuts the runs that keep wandering, as on a map where half the cells have no
    coverage (LA: 3.9 times the mean in one run of 10,000 episodes, 140 s)."""
    moves = moves_to_goal(env)[env.open_cells]
    finite = moves[np.isfinite(moves)]
    return round(STEP_BUDGET_PER_MOVE * max(float(finite.mean()) if finite.size else 1.0, 1.0), 3)


def moves_to_goal(env: UavGridEnv) -> np.ndarray:
    """(num_cells,) fewest moves from each cell to the env's goal (inf where buildings cut it off)."""
    import scipy.sparse
    import scipy.sparse.csgraph

    graph = env.graph
    u, v = graph.edges
    matrix = scipy.sparse.csr_matrix((np.ones(len(u)), (v, u)), shape=(graph.num_cells, graph.num_cells))
    return scipy.sparse.csgraph.shortest_path(matrix, unweighted=True, indices=graph.index(*env.goal))


class MLP(nn.Sequential):
    """An ``nn.Sequential`` of [FourierFeatures], (Linear, ReLU) x n, Linear (the state-dict keys
    of the policy files), run as ``head(encode(x))`` with the layers' functions called directly:
    no module call per layer, and an agent whose networks share one encoding computes it once per
    batch (together these were a third of a training step on these tiny networks)."""

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The network's input features of ``x`` (its Fourier features, or ``x`` itself)."""
        return self[0](x) if isinstance(self[0], FourierFeatures) else x

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """The network's output from ``encode(x)``."""
        for weight_bias in self._layers():
            features = torch.relu(features) if weight_bias is None else F.linear(features, *weight_bias)
        return features

    def _layers(self) -> tuple:
        """(weight, bias) of each Linear and None for each ReLU, in order: looked up once (the
        parameters stay the same tensors: ``load_state_dict`` copies into them), as a module
        attribute lookup per layer and call was a tenth of a training step."""
        layers = self.__dict__.get("_layer_weights")
        if layers is None:
            layers = tuple((layer.weight, layer.bias) if isinstance(layer, nn.Linear) else None
                           for layer in self if isinstance(layer, (nn.Linear, nn.ReLU)))
            self.__dict__["_layer_weights"] = layers
        return layers

    def _apply(self, fn, *args, **kwargs):  # .to(), .double(), ...: the parameters may be replaced
        self.__dict__.pop("_layer_weights", None)
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args, **kwargs):  # every load, also from a parent: assign=True replaces
        self.__dict__.pop("_layer_weights", None)  # the parameters (assigning one directly is not followed)
        return super()._load_from_state_dict(*args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encode(x))


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (64, 64, 64), fourier: int = 0) -> MLP:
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
    return MLP(*layers)


class FusedAdam:
    """``torch.optim.Adam(params, lr, fused=True)`` with a lean ``step`` and ``zero_grad``.

    Once the state exists (after the first step, done by torch's own ``step``), a step calls
    the same fused kernel on the same tensors as torch's Adam does (``torch._foreach_add_`` on
    the step counts, then ``torch._fused_adam_``): the same bits (tests/test_learning.py), without
    the Python around it (parameter grouping, profiler records, hooks), about 0.3 ms per step, a
    tenth to a fifth of a training step on these tiny networks. ``state_dict`` and
    ``load_state_dict`` are torch's, so checkpoints are unchanged; the state is looked up at every
    step, so a loaded state is used at once.
    """

    def __init__(self, params, lr: float):
        self.adam = torch.optim.Adam(params, lr=lr, fused=True)

    def zero_grad(self) -> None:
        for p in self.adam.param_groups[0]["params"]:
            p.grad = None

    def step(self) -> None:
        # the group is read at every step: load_state_dict replaces torch's group dictionaries
        (group,), state = self.adam.param_groups, self.adam.state
        params = group["params"]
        states = [state.get(p) for p in params]
        if not all(states) or any(p.grad is None for p in params):
            self.adam.step()  # the first step creates the state
            return
        beta1, beta2 = group["betas"]
        steps = [s["step"] for s in states]
        with torch.no_grad():
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(params, [p.grad for p in params], [s["exp_avg"] for s in states],
                               [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False, lr=group["lr"],
                               beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                               maximize=False, grad_scale=None, found_inf=None)

    def state_dict(self) -> dict:
        return self.adam.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.adam.load_state_dict(state)


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch and return the numpy generator of a run; single-threaded for determinism
    (and speed: the networks are tiny)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    return np.random.default_rng(seed)


def encoded_env(env: EnvConfig, fourier: int) -> EnvConfig:
    """The EnvConfig of an agent whose ``fourier`` setting asks for that many frequencies of the
    Fourier encoding (0: the observation as ``env`` has it): the env's ``fourier`` observation, so
    that the encoding is computed once per cell by the env (:meth:`planner.env.UavGridEnv.encode`)
    and the networks take it as it is. An env that already encodes must agree."""
    if not fourier:
        return env
    if env.observation == "fourier" and env.fourier_frequencies != fourier:
        raise InputError(f"the env's Fourier observation has {env.fourier_frequencies} frequencies, the agent's "
                         f"fourier setting {fourier}; set one of them", key="env.fourier_frequencies")
    return replace(env, observation="fourier", fourier_frequencies=int(fourier))


class VectorAgent:
    """What both agents set up the same way: the seeded generator, the batch of environments
    (``vec``: a :class:`VectorGrid` made from ``config.env``, or any object with its interface,
    e.g. :class:`planner.generalise.TaskGrid`, whose generator is then shared), the reward scale
    and the network sizes; and their random state, for checkpoints."""

    name = "agent"
    #: The settings an agent leaves to the map when they are None: ``{field: (value on one
    #: altitude, value on a layered map)}`` (:meth:`adapt`).
    MAP_DEFAULTS: dict = {}

    def __init__(self, config, channel_map=None, vec=None):
        self.rng = seed_everything(config.seed)
        if vec is None:
            # settings left to the map (None) are decided here and recorded in the run's config
            if channel_map is None:
                channel_map = ChannelMap.load(config.env.channel_map)
            env_config = encoded_env(config.env, config.fourier).resolved(channel_map)
            if env_config.trained_map is None:  # every run records the map it trains on (check_trained_map)
                env_config = replace(env_config, trained_map=map_record(channel_map))
            config = replace(config, env=env_config)
            # the run's exploring starts and reward scale are options of its env, as an SB3 user sets them
            # (exploring starts left to the map are set on the env once decided)
            env = config.env.make(channel_map, exploring_starts=config.exploring_starts or 0.0,
                                  reward_scale=default_reward_scale(config.env, channel_map, config.reward_scale))
            if config.episode_steps is None:
                config = replace(config, episode_steps=auto_episode_steps(env))
            config = self.adapt(config, env)
            env.exploring_starts = float(config.exploring_starts)
            vec = VectorGrid(env, config.num_envs, config.episode_steps, rng=self.rng, curriculum=config.curriculum)
            self.scale = env.reward_scale
        else:
            self.rng = vec.rng
            config = self.adapt(config, vec.env)
            self.scale = reward_scale_of(vec.env, config.reward_scale)
        # the networks encode only what the env does not (the goal-conditioned TaskGrid composes each
        # copy's goal features into raw observations: its networks keep their own Fourier layer)
        self.network_fourier = 0 if vec.env.observation == "fourier" else config.fourier
        self.config = config
        self.vec = vec
        self.obs_dim, self.num_actions = vec.obs_dim, vec.env.action_space.n

    def adapt(self, config, env: UavGridEnv):
        """``config`` with the settings left to the map (None) decided from ``MAP_DEFAULTS``, by
        whether the map has several altitudes (:attr:`planner.graph.GridGraph.layered`)."""
        return self.left_to_map(config, self.MAP_DEFAULTS, env)

    @staticmethod
    def left_to_map(config, defaults: dict, env: UavGridEnv, instead: dict | None = None):
        """``config`` with each field of ``defaults`` ({field: (on one altitude, on a layered map)})
        that is None set to its value for ``env``'s map, or to ``instead[field]`` where given."""
        layered = bool(env.graph.layered)
        values = {name: pair[layered] for name, pair in defaults.items()} | (instead or {})
        return replace(config, **{name: value for name, value in values.items() if getattr(config, name) is None})

    def random_state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()}

    def load_random_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])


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


# ---- checking configs -----------------------------------------------------------------------

#: Seeds are unsigned 32-bit integers (numpy's and torch's generators accept them all).
MAX_SEED = 2 ** 32 - 1


def check_fields(config, ranges: dict) -> None:
    """Raise the InputError naming the field when a field of the dataclass ``config`` is out of
    ``ranges[field] = (kind, low, high)``: kind ``int`` (an integer in [low, high]), ``float`` (a
    finite number in [low, high]), ``open`` (a finite number in (low, high]), or ``float_or_none``,
    ``int_or_none``, ``open_or_none`` (None, or as the kind named; None leaves the value to the
    map, :meth:`VectorAgent.adapt`). A config read back from ``config.json`` is thereby as safe as one
    built from checked command-line flags."""
    for name, (kind, low, high) in ranges.items():
        value = getattr(config, name)
        if kind.endswith("_or_none"):
            if value is None:
                continue
            kind = kind[: -len("_or_none")]
        is_int = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
        is_number = is_int or (isinstance(value, (float, np.floating)) and bool(np.isfinite(value)))
        if kind == "int":
            ok = is_int and low <= value <= high
        elif kind == "open":
            ok = is_number and low < value <= high
        else:
            ok = is_number and low <= value <= high
        if not ok:
            what = "an integer" if kind == "int" else "a number"
            low_text = f"> {low:g}" if kind == "open" else f">= {low:g}"
            raise InputError(f"must be {what} {low_text} and <= {high:g}, got {value!r}", key=name)


def check_choices(config, choices: dict) -> None:
    """Raise the InputError naming the field when a field of ``config`` is none of
    ``choices[field]`` (a tuple of names; None among them where the field may be left to the map)."""
    for name, allowed in choices.items():
        value = getattr(config, name)
        # by identity (None) or as strings: ``in`` would compare a numpy array given as a value elementwise
        if not any(value is option or (isinstance(value, str) and value == option) for option in allowed):
            names = ", ".join(option for option in allowed if option is not None)
            left = " (or null: from the map)" if None in allowed else ""
            raise InputError(f"must be one of {names}{left}, got {value!r}", key=name)


def check_hidden(hidden) -> tuple[int, ...]:
    """Hidden layer widths: 1 to 16 integers from 1 to 4096."""
    if isinstance(hidden, (list, tuple)) and 1 <= len(hidden) <= 16 and all(
            isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 4096 for h in hidden):
        return tuple(hidden)
    raise InputError(f"must be 1 to 16 layer widths from 1 to 4096, got {hidden!r}", key="hidden")


# ---- run folders ----------------------------------------------------------------------------

#: Version of the files of a training run (config.json, checkpoint.pt, policy.pt); runs of
#: other versions are refused with the reason instead of being misread. It grows whenever what
#: those files hold changes; format 8 records the map a run and its policy are tied to
#: (``EnvConfig.trained_map``).
RUN_FORMAT = 8
#: Formats of ``policy.pt`` that :func:`load_policy` reads: only those that record the map they
#: were trained on, so that no policy plans on a map it was not made for.
POLICY_FORMATS = (8,)
#: Files a training run consists of; ``--force`` removes exactly these before starting again.
RUN_FILES = ("config.json", "checkpoint.pt", "metrics.csv", "policy.pt", "evaluation.json", "learning_curve.png")


def config_to_json(config) -> dict:
    return asdict(config)


def config_from_json(cls, data: dict, *, source: str | None = None):
    """Rebuild a (nested) config dataclass from its ``asdict`` form; unknown keys and values of
    the wrong type or range are InputErrors naming ``source`` and the key."""
    if not isinstance(data, dict):
        raise InputError("must be a JSON object", source=source)
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r}", source=source)
    values = dict(data)
    try:
        if "env" in values:
            env = values["env"]
            if not isinstance(env, dict):
                raise InputError("must be an object", key="env")
            env = dict(env)
            env_unknown = sorted(set(env) - {f.name for f in fields(EnvConfig)})
            if env_unknown:
                raise InputError(f"unknown key {env_unknown[0]!r}", key="env")
            for key in ("start", "goal"):
                if env.get(key) is not None:
                    cell = env[key]
                    if not (isinstance(cell, (list, tuple)) and len(cell) in (2, 3)
                            and all(isinstance(v, int) and not isinstance(v, bool) for v in cell)):
                        raise InputError(f"must be two or three integers [ix, iy(, iz)], got {cell!r}",
                                         key=f"env.{key}")
                    env[key] = tuple(cell)
            values["env"] = EnvConfig(**env)
        if "hidden" in values:
            values["hidden"] = check_hidden(values["hidden"])
        return cls(**values)
    except InputError as exc:
        raise InputError(str(exc), source=source) from None
    except TypeError as exc:  # a field of the wrong kind that a constructor could not take
        raise InputError(f"malformed ({exc})", source=source) from None


def run_config_json(algo: str, config) -> dict:
    """What ``config.json`` holds: the algorithm, the run format and every hyperparameter."""
    return {"algo": algo, "run_format": RUN_FORMAT, **config_to_json(config)}


def read_run_config(run: Path, config_classes: dict):
    """(algo, config) of the run folder ``run`` from its ``config.json``."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise InputError("is not a training run (no config.json)", source=str(run))
    data = _read_json(path)
    if not isinstance(data, dict) or "algo" not in data:
        raise InputError("not a sinroute run config (no 'algo')", source=str(path))
    if data.get("run_format") != RUN_FORMAT:
        raise InputError(f"run format {data.get('run_format')!r}; this sinroute reads runs of format {RUN_FORMAT} "
                         f"(train again into a new folder)", source=str(path))
    algo = data.pop("algo")
    data.pop("run_format")
    if algo not in config_classes:
        raise InputError(f"unknown algo {algo!r}; known: {', '.join(config_classes)}", source=str(path))
    return algo, config_from_json(config_classes[algo], data, source=str(path))


def _read_json(path: Path):
    from infra.fileio import read_bytes

    try:
        return json.loads(read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"not valid JSON ({exc})", source=str(path)) from None
    except RecursionError:
        raise InputError("JSON nested too deeply to be a sinroute run", source=str(path)) from None


def begin_run(run: Path, *, replace: bool = False) -> Path:
    """Make ``run`` ready for a new training: a new or empty folder, or one holding an earlier
    run that ``replace`` allows to remove (its :data:`RUN_FILES` only)."""
    from infra.fileio import prepare_output_dir

    run = prepare_output_dir(run, what="run folder", keep=True)
    existing = [name for name in RUN_FILES if (run / name).exists()]
    if existing and not replace:
        raise InputError(f"holds a training run ({', '.join(existing)}); continue it with --resume {run}, "
                         f"or pass --force to replace it", source=str(run))
    for name in existing:
        (run / name).unlink()
    if existing:
        _remove_learners(run)
    return run


def _remove_learners(run: Path) -> None:
    """Remove the run files of the learners of the run being replaced (``<run>/learners/<k>``),
    and their folders once empty; nothing through a link, nothing sinroute did not write."""
    learners = run / LEARNERS_DIR
    if not learners.is_dir() or learners.is_symlink():
        return
    folders = [f for f in sorted(learners.iterdir()) if f.is_dir() and not f.is_symlink() and f.name.isdigit()]
    for folder in folders:
        for name in (*RUN_FILES, LOCK_NAME, FOLDER_MARKER):
            if (folder / name).is_file():
                (folder / name).unlink()
        if not any(folder.iterdir()):
            folder.rmdir()
    if not any(learners.iterdir()):
        learners.rmdir()


def load_checkpoint(path: Path) -> dict:
    """A run's ``checkpoint.pt``, read with ``weights_only=True``."""
    return safe_torch_load(path, "checkpoint")


def _either(values) -> str:
    """'3', '3 or 4', '3, 4 or 5'."""
    text = [str(v) for v in values]
    return text[0] if len(text) == 1 else f"{', '.join(text[:-1])} or {text[-1]}"


def safe_torch_load(path: Path, what: str, formats: tuple[int, ...] = (RUN_FORMAT,)) -> dict:
    """``torch.load(path, weights_only=True)``: tensors and plain data only, never code; every
    failure is an InputError naming the file."""
    import pickle

    from infra.fileio import require_file

    require_file(path)
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:
        text = " ".join(str(exc).split())
        found = text.split("WeightsUnpickler error:", 1)
        reason = found[1].split(". ")[0].strip() if len(found) == 2 else "an object torch does not load safely"
        raise InputError(f"refused: the {what} holds more than tensors and plain data, and sinroute never runs "
                         f"code from a file ({reason[:200]})", source=str(path)) from None
    except Exception as exc:  # torch.load fails on damaged files with any type it meets
        raise InputError(f"not a readable {what} (truncated or not written by sinroute: "
                         f"{type(exc).__name__})", source=str(path)) from None
    if not isinstance(payload, dict):
        raise InputError(f"not a sinroute {what} (not a dictionary)", source=str(path))
    if payload.get("run_format") not in formats:
        raise InputError(f"{what} of run format {payload.get('run_format')!r}; this sinroute reads format "
                         f"{_either(formats)} (train again)", source=str(path))
    return payload


class MetricsLog:
    """``metrics.csv``: one row per finished training episode."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = list(rows or [])

    def add(self, episode: dict) -> None:
        self.rows.append(episode)

    def write(self) -> None:
        with atomic_path(self.path, immediate=True) as tmp:
            with open(tmp, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=METRICS_COLUMNS)
                writer.writeheader()
                for row in self.rows:
                    writer.writerow({k: row[k] for k in METRICS_COLUMNS})


def _plain(value):
    """``value`` with numpy scalars as Python numbers and numpy arrays as tensors, which is all
    ``torch.load(weights_only=True)`` reads back besides tensors and plain containers."""
    if isinstance(value, dict):
        return type(value)((k, _plain(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_torch(path: Path, payload: dict) -> None:
    """``payload`` with the run format, written at once (checkpoints must survive a kill)."""
    with atomic_path(path, immediate=True) as tmp:
        torch.save(_plain({"run_format": RUN_FORMAT, **payload}), tmp)


def plot_learning_curve(rows: list[dict], out_png: Path, *, title: str, optimum_return: float | None = None,
                        flights=(), selected_episode: int | None = None) -> None:
    """Return of the episodes flown from the start A (and its moving average) against the
    episode, beside the exact optimum; episodes from exploring starts are faint grey dots,
    since their returns belong to other starts. ``flights``: (episode, return, reached) of the
    greedy policy's flights from A, drawn as a line; ``selected_episode`` marks the policy saved."""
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
    if len(flights):
        f = np.array([(e, r) for e, r, _ in flights], dtype=float)
        ax.plot(f[:, 0], f[:, 1], color="tab:orange", linewidth=1.2, marker=".", markersize=3,
                label="greedy policy from A", zorder=4)
    if selected_episode is not None:
        ax.axvline(selected_episode, color="tab:orange", linestyle=":", label=f"policy saved (episode {selected_episode})")
    _finish_curve(fig, ax, out_png, title=title, optimum_return=optimum_return, ylabel="return")


def _finish_curve(fig, ax, out_png: Path, *, title: str, optimum_return: float | None, ylabel: str) -> None:
    """The exact optimum's line (when there is one), labels and legend; the PNG written atomically."""
    import matplotlib.pyplot as plt

    if optimum_return is not None:
        ax.axhline(optimum_return, color="black", linestyle="--", label="exact optimum (Dijkstra)")
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel + (" [s of cost]" if optimum_return is not None else ""))
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png, immediate=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def write_config(run: Path, algo: str, config) -> None:
    write_text_atomic(run / "config.json", json_text(run_config_json(algo, config)) + "\n", immediate=True)


# ---- policies -------------------------------------------------------------------------------


def greedy_rollout(env: UavGridEnv, act, max_steps: int, *, loop_guard: bool = True) -> list[tuple[int, int]]:
    """Cells visited by the greedy policy ``act(obs, mask) -> action`` from the env's start.

    The policy chooses among the moves that leave the cell (:meth:`UavGridEnv.action_masks`).
    With ``loop_guard`` it also chooses among the moves into cells this flight has not visited
    yet while there are any: every move costs time, so no optimal plan enters a cell twice, and
    a greedy policy whose values are off by more than a move's cost between two neighbours
    would otherwise fly between them until ``max_steps`` (the policy's own preference among the
    remaining moves is kept). :func:`evaluate` reports the flight without the guard as well."""
    obs, info = env.reset(seed=0, options={"start": env.start})  # never an exploring start
    path = [info["cell"]]
    visited = {env.graph.index(*info["cell"])}
    for _ in range(max_steps):
        mask = env.action_masks()
        if loop_guard:
            here = env.graph.index(*path[-1])
            fresh = mask & np.array([env.next_cell(here, a) not in visited for a in range(len(mask))])
            mask = fresh if fresh.any() else mask
        obs, _, terminated, _, info = env.step(act(obs, mask))
        path.append(info["cell"])
        visited.add(env.graph.index(*info["cell"]))
        if terminated:
            break
    return path


def load_policy(run: str | os.PathLike):
    """(algo, EnvConfig, greedy act function, observation size) of a run folder's ``policy.pt``,
    read with ``weights_only=True``; a malformed or foreign file is an InputError."""
    path = Path(run) / "policy.pt"
    if not Path(run).is_dir():
        raise InputError("no such run folder", source=str(run))
    if not path.is_file():
        raise InputError("no policy.pt: not a finished training run", source=str(run))
    payload = safe_torch_load(path, "policy", POLICY_FORMATS)
    try:
        algo, obs_dim, num_actions = payload["algo"], payload["obs_dim"], payload["num_actions"]
        hidden, fourier, state_dict = payload["hidden"], payload["fourier"], payload["state_dict"]
        if not (isinstance(algo, str) and all(isinstance(v, int) and 0 < v <= 100_000 for v in (obs_dim, num_actions))
                and isinstance(fourier, int) and 0 <= fourier <= 64 and isinstance(state_dict, dict)):
            raise TypeError("fields of the wrong type")
        env_config = config_from_json(EnvConfig, payload["env"], source=str(path))
        network = mlp(obs_dim, num_actions, check_hidden(hidden), fourier)
        if not all(isinstance(v, torch.Tensor) and v.layout == torch.strided and not v.is_meta
                   for v in state_dict.values()):
            raise TypeError("weights that are not dense tensors with data (sparse or meta)")
        network.load_state_dict(state_dict)
    except InputError as exc:
        raise InputError(str(exc), source=str(path)) from None
    except (KeyError, TypeError, RuntimeError, ValueError, NotImplementedError) as exc:
        raise InputError(f"not a sinroute policy ({type(exc).__name__}: {str(exc)[:160]})", source=str(path)) from None
    if not all(torch.isfinite(v).all() for v in network.state_dict().values()):
        raise InputError("not a usable policy (NaN or infinite weights)", source=str(path))
    network.eval()
    return algo, env_config, greedy_act(network), int(obs_dim)


def greedy_act(network: nn.Module):
    """``act(obs, mask=None) -> action``: the argmax of ``network`` (actor logits or Q-values)
    among the moves ``mask`` allows (all when None)."""

    def act(obs, mask=None) -> int:
        with torch.no_grad():
            return int(torch.argmax(masked(network(torch.as_tensor(obs, dtype=torch.float32)), mask)).item())

    return act


def save_policy(run: Path, algo: str, config, network: nn.Sequential, obs_dim: int, num_actions: int) -> None:
    """``policy.pt``: the network whose argmax is the greedy action (actor logits or Q-values),
    with what rebuilds it (``config.hidden``, the frequencies of its own Fourier layer: 0 since
    format 4, the env encodes) and the run's EnvConfig."""
    own = network[0].k_pi.numel() if isinstance(network[0], FourierFeatures) else 0
    save_torch(run / "policy.pt", {
        "algo": algo, "env": asdict(config.env), "obs_dim": obs_dim, "num_actions": num_actions,
        "hidden": list(config.hidden), "fourier": int(own), "state_dict": network.state_dict(),
    })


# ---- the training loop both agents share ------------------------------------------------------


def _reward_scale(reward: str, speed_mps: float, cell_m: float, scale: float | None) -> float:
    if scale is not None:
        return float(scale)
    return speed_mps / cell_m if reward == "cost" else 1.0


def default_reward_scale(env: EnvConfig, channel_map: ChannelMap, scale: float | None) -> float:
    """:func:`reward_scale_of` the env that ``env`` makes on ``channel_map``, before it is made."""
    weights = CostWeights(**env.weights) if env.weights else CostWeights()
    return _reward_scale(env.reward, weights.speed_mps, channel_map.cell_m, scale)


def reward_scale_of(env: UavGridEnv, scale: float | None) -> float:
    """Factor applied to rewards before learning: by default 1 / (flight time of one move), so a
    plain move costs about -1 (the logged returns stay in the environment's units). A run on a
    VectorGrid sets it as its env's ``reward_scale``; the goal-conditioned TaskGrid's envs keep
    1 and its learner applies this factor itself."""
    return _reward_scale(env.reward_kind, env.graph.weights.speed_mps, env.graph.cell_m, scale)


def optimum_of(env: UavGridEnv) -> tuple[list[tuple[int, int]], float]:
    """The Dijkstra path and its cost [s] on the env's map, start and goal."""
    from .exact import optimal_path

    path = optimal_path(env.graph, env.start, env.goal)
    return path, env.graph.path_cost_s([env.graph.index(*c) for c in path])


def evaluate(env: UavGridEnv, act, max_steps: int, *, optimal_cost: float | None = None) -> dict:
    """Greedy roll-out of ``act`` (with the loop guard of :func:`greedy_rollout`) with the exact
    planners' metrics and ``optimality_gap``; ``without_loop_guard`` says whether the policy
    alone reaches the goal, with its gap and moves. ``optimal_cost``: the Dijkstra optimum's cost
    [s] on this env when the caller has it (else it is computed)."""
    from .metrics import path_metrics

    best = optimum_of(env)[1] if optimal_cost is None else float(optimal_cost)

    def flight(loop_guard: bool):
        path = greedy_rollout(env, act, max_steps, loop_guard=loop_guard)
        metrics = path_metrics(env.graph, path, env.goal)
        metrics["optimal_cost"] = best
        metrics["optimality_gap"] = (metrics["cost"] / best - 1.0) if metrics["reached"] and best > 0 else None
        return path, metrics

    path, metrics = flight(True)
    raw_path, raw = flight(False)
    metrics["loop_guard"] = True
    metrics["without_loop_guard"] = {"reached": raw["reached"], "optimality_gap": raw["optimality_gap"],
                                     "moves": len(raw_path) - 1, "same_path": raw_path == path}
    return {"path": [list(c) for c in path], "metrics": metrics}


#: How the policy a run saves is chosen (``select_policy``): ``best``, the greedy policy flown
#: from the start every ``eval_every`` episodes and at the end that reached the goal with the
#: highest return (of highest return if none reached it; later ones win ties); ``last``, the
#: network as training left it.
SELECT_POLICIES = ("best", "last")


def _flight(episode, value, reached, episodes: int) -> tuple[int, float, bool]:
    """A greedy flight read back from a checkpoint, checked: (episode, return, reached)."""
    if not (isinstance(episode, int) and not isinstance(episode, bool) and 0 <= episode <= episodes):
        raise ValueError(f"flight episode {episode!r}")
    if not (isinstance(value, (int, float)) and np.isfinite(value)) or not isinstance(reached, bool):
        raise ValueError(f"flight return {value!r}")
    return episode, float(value), reached


def greedy_return(env: UavGridEnv, path: list) -> float:
    """The env's (unscaled) return of a flight along ``path`` (cells from its start)."""
    index = np.array([env.graph.index(*c) for c in path], dtype=np.int64)
    return float(np.sum(env.rewards_of(index[:-1], index[1:]))) if len(index) > 1 else 0.0


def run_training(agent, config, run: Path, *, resume: bool = False, replace: bool = False,
                 progress: bool | None = None) -> dict:
    """Train ``agent`` (an object of :mod:`planner.ac` or :mod:`planner.ddqn`) into ``run``.

    Writes ``config.json``, ``metrics.csv``, ``checkpoint.pt`` every
    ``config.checkpoint_every`` episodes and at the end, ``policy.pt``, ``evaluation.json`` and
    ``learning_curve.png``. A new run needs a new or empty folder, or ``replace`` to remove an
    earlier run in it. With ``resume``, continues from ``checkpoint.pt`` up to
    ``config.episodes`` (the checkpoint must come from the same algorithm and settings); the
    result is the same as an uninterrupted run. The folder is locked while the run writes it.
    Exactly ``config.episodes`` episodes are counted, whatever the copies finish in one step,
    unless the config's ``step_budget`` (mean steps per episode, the actor-critic's) ends the run
    first, at the step of the copies that reaches ``step_budget * episodes`` steps
    (``ended_by`` in the evaluation).

    Policy selection: every ``config.eval_every`` episodes and at the end, the greedy policy is
    flown from the start (as ``plan --method policy`` flies it, loop guard included) and its
    return in the env's reward recorded; with ``select_policy="best"`` policy.pt holds the
    network of the highest such return among the flights that reached the goal (among all if
    none did): the env's own termination and reward, the optimum is never looked at; as an
    evaluation callback keeps its best model. Training is not affected by it.
    ``evaluation.json`` reports the saved policy, the last one (``last_policy``) and every
    greedy flight (``greedy_flights``).
    """
    import time

    from tqdm.auto import tqdm

    from infra.fileio import locked_dir

    run = Path(run)
    if not resume:
        begin_run(run, replace=replace)
    with locked_dir(run, what="run folder"):
        checkpoint_path = run / "checkpoint.pt"
        log = MetricsLog(run / "metrics.csv")
        if resume:
            if not checkpoint_path.is_file():
                raise InputError(f"has no checkpoint.pt: the run stopped before its first checkpoint (every "
                                 f"{config.checkpoint_every} episodes); start it again with --force", source=str(run))
            state = load_checkpoint(checkpoint_path)
            saved = state.get("config")
            if state.get("algo") != agent.name or not isinstance(saved, dict):
                raise InputError(f"checkpoint.pt belongs to a {state.get('algo')!r} run, config.json to "
                                 f"{agent.name!r}; the folder mixes two runs", source=str(run))
            current = {k: v for k, v in json.loads(json_text(config_to_json(config))).items() if k != "episodes"}
            if {k: v for k, v in saved.items() if k != "episodes"} != current:
                raise InputError("checkpoint.pt was written with other settings than config.json says; "
                                 "the folder mixes two runs (start again with --force)", source=str(run))
            try:
                agent.load_state_dict(state["agent"])
                agent.vec.load_state(state["vec"])
                log.rows = list(state["metrics"])
                counters = dict(state["counters"])
                flights = [_flight(*f, counters["episodes"]) for f in state["greedy_flights"]]
                best = dict(state["best_policy"]) if state["best_policy"] is not None else None
                if best is not None:  # one of the flights, and a network that fits this run's
                    copy.deepcopy(agent.policy_network).load_state_dict(best["state_dict"])
                    best["episode"], best["return"], best["reached"] = _flight(
                        best["episode"], best["return"], best["reached"], counters["episodes"])
                    if (best["episode"], best["return"], best["reached"]) not in flights:
                        raise ValueError("the best policy is none of the flights")
            except (KeyError, TypeError, RuntimeError, ValueError) as exc:
                raise InputError(f"checkpoint.pt does not fit this run ({type(exc).__name__})",
                                 source=str(run)) from None
            if counters.get("episodes", 0) > config.episodes:
                raise InputError(f"the run already has {counters['episodes']} episodes, more than the "
                                 f"{config.episodes} asked for", key="--episodes")
        else:
            counters = {"episodes": 0, "env_steps": 0, "seconds": 0.0}
            flights, best = [], None  # (episode, return, reached) of each greedy flight; the best one's network
        write_config(run, agent.name, config)
        saved_config = json.loads(json_text(config_to_json(config)))
        env = agent.vec.env
        # the copies step their own tables (VectorGrid): the env itself is free for the greedy flights
        act = greedy_act(agent.policy_network)

        def fly_greedy():
            nonlocal best
            path = greedy_rollout(env, act, config.env.max_episode_steps)
            value = greedy_return(env, path)
            reached = path[-1] == env.goal
            flights.append((counters["episodes"], value, reached))
            # a flight that reaches the goal beats one that does not, then the higher return; later ones win ties
            if best is None or (reached, value) >= (best["reached"], best["return"]):
                best = {"episode": counters["episodes"], "return": value, "reached": reached,
                        "state_dict": {k: v.clone() for k, v in agent.policy_network.state_dict().items()}}

        def checkpoint():
            save_torch(checkpoint_path, {"algo": agent.name, "config": saved_config, "agent": agent.state_dict(),
                                         "vec": agent.vec.state(), "metrics": log.rows, "counters": counters,
                                         "greedy_flights": [list(f) for f in flights], "best_policy": best})
            log.write()

        started = time.perf_counter() - counters["seconds"]
        bar = tqdm(total=config.episodes, initial=counters["episodes"], desc=f"training {agent.name}", unit="ep",
                   disable=None if progress is None else not progress)
        next_checkpoint = (counters["episodes"] // config.checkpoint_every + 1) * config.checkpoint_every
        next_flight = (counters["episodes"] // config.eval_every + 1) * config.eval_every
        budget = getattr(config, "step_budget", None) or 0.0  # mean steps per episode; 0: none
        max_env_steps = budget * config.episodes if budget > 0 else float("inf")
        # every step of the copies finishes an episode at least every episode_steps steps, so this
        # loop ends after at most episodes * episode_steps steps
        while counters["episodes"] < config.episodes and counters["env_steps"] < max_env_steps:
            agent.vec.progress = counters["episodes"] / config.episodes
            finished = agent.step(counters["episodes"])
            counters["env_steps"] += agent.vec.num_envs
            for episode in finished[: config.episodes - counters["episodes"]]:
                counters["episodes"] += 1
                log.add({"episode": counters["episodes"], **episode, "env_steps": counters["env_steps"]})
                bar.update(1)
            if counters["episodes"] >= next_flight and counters["episodes"] < config.episodes:
                fly_greedy()
                next_flight = (counters["episodes"] // config.eval_every + 1) * config.eval_every
            if counters["episodes"] >= next_checkpoint and counters["episodes"] < config.episodes:
                counters["seconds"] = time.perf_counter() - started
                checkpoint()
                next_checkpoint += config.checkpoint_every
        bar.close()
        if not flights or flights[-1][0] != counters["episodes"]:
            fly_greedy()  # the last policy
        counters["seconds"] = time.perf_counter() - started
        checkpoint()

        selected = best if config.select_policy == "best" else None
        if selected is not None and selected["episode"] != counters["episodes"]:
            network = copy.deepcopy(agent.policy_network)
            network.load_state_dict(selected["state_dict"])
        else:
            network, selected = agent.policy_network, {"episode": counters["episodes"]}
        save_policy(run, agent.name, config, network, agent.vec.obs_dim, env.action_space.n)
        _, _, saved_act, _ = load_policy(run)
        evaluation = evaluate(env, saved_act, config.env.max_episode_steps)
        last = evaluation if network is agent.policy_network else evaluate(
            env, act, config.env.max_episode_steps, optimal_cost=evaluation["metrics"]["optimal_cost"])
        first_reach = next((row["episode"] for row in log.rows if row["reached"] and row["from_start"]), None)
        lm = last["metrics"]
        evaluation.update({
            "algo": agent.name, "seed": config.seed, "episodes": counters["episodes"],
            "env_steps": counters["env_steps"], "train_seconds": round(counters["seconds"], 3),
            "first_reach_episode": first_reach, "select_policy": config.select_policy,
            "ended_by": "episodes" if counters["episodes"] >= config.episodes else "step budget",
            "policy_episode": selected["episode"],
            "last_policy": {"episode": counters["episodes"], "reached": lm["reached"],
                            "optimality_gap": lm["optimality_gap"], "cost": lm["cost"],
                            "same_path": last["path"] == evaluation["path"]},
            "greedy_flights": [{"episode": e, "return": r, "reached": bool(hit)} for e, r, hit in flights]})
        write_text_atomic(run / "evaluation.json", json_text(evaluation) + "\n", immediate=True)
        optimum = -evaluation["metrics"]["optimal_cost"] if env.reward_kind == "cost" else None
        plot_learning_curve(log.rows, run / "learning_curve.png", optimum_return=optimum, flights=flights,
                            selected_episode=selected["episode"] if config.select_policy == "best" else None,
                            title=f"{agent.name} on {Path(config.env.channel_map).name}, reward {env.reward_kind}, "
                                  f"seed {config.seed}")
    return evaluation


# ---- several independent learners in one run ---------------------------------------------------

#: Where a run of several learners keeps each one's own run folder: ``<run>/learners/<k>``.
LEARNERS_DIR = "learners"


def learner_seed(seed: int, k: int) -> int:
    """Seed of learner ``k`` of a run seeded ``seed``: the run's own seed for learner 0 (so that a
    run's first learner trains exactly as a run of one learner does), for the others the k-th
    child of numpy's ``SeedSequence(seed)``: streams independent of each other and of the run's."""
    if k == 0:
        return int(seed)
    return int(np.random.SeedSequence(int(seed), spawn_key=(int(k),)).generate_state(1, np.uint32)[0])


def learner_run(run: Path, k: int) -> Path:
    """The run folder of learner ``k`` of the run ``run`` (made by the learner's own training)."""
    return Path(run) / LEARNERS_DIR / str(k)


def _train_learner(algo: str, config, run: str, resume: bool) -> dict:
    """One learner of a run (in a worker): resumed from its checkpoint if asked and it has one,
    else trained from the start into its own folder (which only the run writes)."""
    from importlib import import_module

    module = import_module(f"planner.{algo}")
    if resume and (Path(run) / "checkpoint.pt").is_file():
        return module.train(config, run, resume=True, progress=False)
    return module.train(config, run, replace=True, progress=False)


def _learners_executor(executor, learners: int):
    """The executor the learners run on: ``executor`` if given; the Ray this process is already
    part of (a worker of a batch of trainings: its learners are scheduled with the other tasks,
    on the cores Ray holds); else a pool of local processes, up to one per core and learner
    (starting a Ray for one command's learners would cost about 9 s), or one after the other on
    a single core."""
    from contextlib import nullcontext

    from infra.executor import Executor, available_cpus

    if executor is not None:
        return nullcontext(executor)
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return Executor("ray")  # not shut down afterwards: it did not start this Ray
    cpus = available_cpus()
    return Executor("processes", num_cpus=min(learners, cpus)) if cpus > 1 else Executor("serial")


def learners_return(evaluation: dict) -> tuple[bool, float]:
    """(reached, return) of the flight of a run's saved policy, as the run recorded it among its
    greedy flights (the env's reward: the optimum is not looked at)."""
    for flight in evaluation["greedy_flights"]:
        if flight["episode"] == evaluation["policy_episode"]:
            return bool(flight["reached"]), float(flight["return"])
    raise ValueError(f"the saved policy (episode {evaluation['policy_episode']}) is none of the run's flights")


def train_learners(algo: str, config, run: str | os.PathLike, *, resume: bool = False, replace: bool = False,
                   progress: bool | None = None, executor=None) -> dict:
    """Train ``config.learners`` independent learners of ``algo`` with ``config``, learner k from
    :func:`learner_seed` into ``<run>/learners/<k>``, at the same time on the cores there are;
    the run's ``policy.pt`` is the saved policy of the learner whose flight reached the goal with
    the highest return (the same rule as the policy selection within a learner, across
    learners: the env's reward, never the optimum; the lower k on a tie).

    Writes ``config.json`` (the run's settings, its seed and the number of learners),
    ``policy.pt`` and ``metrics.csv`` (copies of the chosen learner's), ``evaluation.json`` (the chosen learner's
    evaluation with ``learner``, ``learners``: each learner's seed, flight and time, and
    ``train_seconds``, the run's time from the first learner's start to the last one's end) and
    ``learning_curve.png`` (every learner's greedy flights). With ``resume``, each learner
    continues from its checkpoint (one stopped before its first checkpoint starts again); the
    result is that of an uninterrupted run."""
    import time
    from dataclasses import replace as dataclass_replace

    from infra.executor import first_error
    from infra.fileio import locked_dir, read_bytes, write_bytes_atomic

    run = Path(run)
    if not resume:
        begin_run(run, replace=replace)
    with locked_dir(run, what="run folder"):
        if (run / LEARNERS_DIR).is_symlink() or (run / LEARNERS_DIR).exists() and not (run / LEARNERS_DIR).is_dir():
            raise InputError(f"{LEARNERS_DIR} is not a folder this run wrote (a link or a file); remove it",
                             source=str(run))
        write_config(run, algo, config)
        subs = [(algo, dataclass_replace(config, seed=learner_seed(config.seed, k), learners=1),
                 str(learner_run(run, k)), resume) for k in range(config.learners)]
        started = time.perf_counter()
        with _learners_executor(executor, config.learners) as ex:
            results = ex.map(_train_learner, subs, desc=f"training {config.learners} learners", progress=progress,
                             fresh_process=False)
        error = first_error(results)
        if error is not None:
            raise InputError(f"a learner failed: {error}", source=str(run))
        seconds = time.perf_counter() - started
        evaluations = [r.value for r in results]
        ranks = [learners_return(e) for e in evaluations]
        chosen = max(range(len(evaluations)), key=lambda k: (*ranks[k], -k))
        evaluation = dict(evaluations[chosen])
        for name in ("policy.pt", "metrics.csv"):  # the chosen learner's, where a run of one learner has them
            write_bytes_atomic(run / name, read_bytes(learner_run(run, chosen) / name), immediate=True)
        evaluation.update({
            "seed": config.seed, "learner": chosen, "train_seconds": round(seconds, 3),
            "learners": [{"learner": k, "seed": sub[1].seed, "run": f"{LEARNERS_DIR}/{k}", "reached": ranks[k][0],
                          "return": ranks[k][1], "optimality_gap": e["metrics"]["optimality_gap"],
                          "policy_episode": e["policy_episode"], "episodes": e["episodes"],
                          "env_steps": e["env_steps"], "train_seconds": e["train_seconds"]}
                         for k, (sub, e) in enumerate(zip(subs, evaluations))]})
        write_text_atomic(run / "evaluation.json", json_text(evaluation) + "\n", immediate=True)
        optimal = evaluation["metrics"]["optimal_cost"]
        plot_learners(evaluations, chosen, run / "learning_curve.png",
                      optimum_return=-optimal if config.env.reward == "cost" else None,
                      title=f"{algo}: {len(evaluations)} learners on {Path(config.env.channel_map).name}, "
                            f"seed {config.seed}")
    return evaluation


def plot_learners(evaluations: list[dict], chosen: int, out_png: Path, *, title: str,
                  optimum_return: float | None = None) -> None:
    """The greedy flights from A of every learner of a run against the episode, the chosen
    learner's bold with its saved policy marked, beside the exact optimum (each learner's own
    ``learning_curve.png`` has its episodes' returns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    for k, evaluation in enumerate(evaluations):
        flights = evaluation["greedy_flights"]
        e = [f["episode"] for f in flights]
        r = [f["return"] for f in flights]
        mine = k == chosen
        ax.plot(e, r, linewidth=2.0 if mine else 1.0, alpha=1.0 if mine else 0.6, marker=".", markersize=3,
                label=f"learner {k} (seed {evaluation['seed']})" + (": chosen" if mine else ""), zorder=4 if mine else 3)
    mine = evaluations[chosen]
    ax.axvline(mine["policy_episode"], color="tab:orange", linestyle=":",
               label=f"policy saved (learner {chosen}, episode {mine['policy_episode']})")
    _finish_curve(fig, ax, out_png, title=title, optimum_return=optimum_return, ylabel="greedy return from A")

"""`UavGrid-v0`: the paper's flight grid as a Gymnasium environment.

Description
    A UAV flies over the cells of a ChannelMap from a start to a goal cell, one move per step,
    and is served by the station of highest SINR in each cell. On a layered map (several
    flight altitudes) it also climbs and descends one layer at a time.

Action Space
    ``Discrete(4)`` on a single-altitude map: 0 E (+x), 1 W (-x), 2 N (+y), 3 S (-y);
    ``Discrete(6)`` on a layered map: also 4 up (+z) and 5 down (-z). A move off the grid or
    into a cell inside a building leaves the UAV in place and still costs a step.

Observation Space
    ``Box(0, 1, (d + extras,), float32)``: the normalised cell (ix / (nx - 1), iy / (ny - 1)),
    as the paper, and iz / (nz - 1) on a layered map (d = 2 or 3). Extras by flag:
    ``include_goal`` (normalised goal cell, d values), ``sinr_patch`` (radius r: the (2r + 1)^2
    SINR values around the UAV in its layer, mapped from [-20, 30] dB to [0, 1], 0 outside the
    grid), ``include_serving`` (one-hot serving station, num_tx + 1 values, the last for "none").
    ``relative_goal`` (with ``include_goal``): instead of the absolute cell and goal, the goal's
    offset from the UAV, d moves along each axis mapped to d / (|d| + 16) in (-1, 1), so that
    the observation does not depend on the grid's size (a goal-conditioned policy then plans on
    maps of any shape). ``move_features``: for every action, 1 if that move hands over to another
    station and 1 if it leaves the UAV in place (the grid's edge or a building), 2 x actions
    values that do not depend on the number of stations.
    With ``observation="fourier"`` those values are followed, for each value v in turn, by
    sin(k pi v) for k = 1..``fourier_frequencies``, then cos(k pi v) (the encoding sinroute's
    agents train on, :class:`planner.fourier.FourierFeatures`), in ``Box(-1, 1)``.

Starting State
    ``start`` (default: the paper's A, in the lowest layer of a layered map), or
    ``options={"start": cell}`` in ``reset``. With ``exploring_starts`` = p > 0, every reset
    without a start in its options (the automatic resets of vector envs and of Stable-Baselines3
    included) begins, with probability p, in a uniformly random open cell other than the goal,
    drawn from the env's ``np_random`` (so ``reset(seed=...)`` makes the draws reproducible);
    ``info["from_start"]`` says which.

Reward
    ``reward="cost"``: minus the planner's move cost [s] (:meth:`GridGraph.move_cost_s`, the
    same code Dijkstra uses), so the exact optimum bounds every learned return; staying in
    place costs the stay cost of the cell. ``reward="paper"``: r = SINR / (d + rho) literally,
    SINR of the cell entered (``sinr_unit`` ``db`` or ``linear``), d its distance to the goal
    (``distance_unit`` ``cells`` (of ``cell_m``) or ``km``; vertically by the layers' altitudes),
    rho 1 if the move handed over. d + rho = 0
    (reaching the goal without a handover) is undefined in the paper; there r = ``goal_bonus``.
    Cells without coverage count as ``sinr_floor_db``. ``reward_scale`` multiplies every reward
    (default 1; sinroute's agents learn on cost rewards times speed / cell size, so that a plain
    move costs about -1: :func:`planner.env_config.reward_scale_of`); ``info["reward_s"]`` keeps
    the unscaled reward.

Episode End
    Termination at the goal; truncation by the ``TimeLimit`` wrapper that ``register`` adds
    (``max_episode_steps``, default 400).

Rendering
    ``render_mode="rgb_array"``: ``render()`` returns the SINR map of the UAV's layer (uint8,
    (ny * ``render_cell_px``, nx * ``render_cell_px``, 3), north up) with the goal (white
    square), the cells flown since the reset (grey) and the UAV (black). ``"human"`` shows the
    same frame in a matplotlib window after every step.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from infra.errors import InputError, is_finite_number
from raytrace.channelmap import ChannelMap

from . import ENV_ID, MAX_EPISODE_STEPS, _register  # noqa: F401 (ENV_ID, MAX_EPISODE_STEPS: re-exported)
from .graph import MOVE_NAMES, CostWeights, GridGraph

#: Most cells an environment models: its transition model ``P`` is a table (about 8 us and a few
#: hundred bytes per cell to build), and the learned planners need far fewer cells to be useful.
MAX_ENV_CELLS = 100_000
REWARDS = ("cost", "paper")
OBSERVATIONS = ("xy", "fourier")
_PATCH_RANGE_DB = (-20.0, 30.0)
#: Moves at which the goal's offset feature d / (|d| + scale) is 1/2 (relative_goal).
GOAL_OFFSET_SCALE = 16.0


def valid_moves(next_cell: np.ndarray) -> np.ndarray:
    """(cells, actions) bool from a table of next cells (indices): True for the moves that leave
    the cell.

    A move off the grid or into a building leaves the UAV in place at a cost and is never part
    of an optimal plan, so the agents (``mask_stays``) and every greedy rollout choose among the
    others (invalid-action masking, Huang and Ontanon 2022); a cell walled in on every side keeps
    all its moves so that a choice is always left."""
    valid = next_cell != np.arange(len(next_cell))[:, None]
    valid[~valid.any(axis=1)] = True
    return valid


class UavGridEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(
        self,
        channel_map: ChannelMap | str | os.PathLike,
        start: tuple[int, ...] | None = None,
        goal: tuple[int, ...] | None = None,
        reward: str = "cost",
        weights: CostWeights | None = None,
        include_goal: bool = False,
        sinr_patch: int = 0,
        include_serving: bool = False,
        sinr_unit: str = "db",
        distance_unit: str = "cells",
        goal_bonus: float = 0.0,
        exploring_starts: float = 0.0,
        observation: str = "xy",
        fourier_frequencies: int = 8,
        reward_scale: float = 1.0,
        relative_goal: bool = False,
        move_features: bool = False,
        render_mode: str | None = None,
        render_cell_px: int = 8,
    ):
        if not isinstance(channel_map, ChannelMap):
            channel_map = ChannelMap.load(channel_map)
        if reward not in REWARDS:
            raise InputError(f"must be one of {', '.join(REWARDS)}, got {reward!r}", key="reward")
        if sinr_unit not in ("db", "linear"):
            raise InputError(f"must be 'db' or 'linear', got {sinr_unit!r}", key="sinr_unit")
        if distance_unit not in ("cells", "km"):
            raise InputError(f"must be 'cells' or 'km', got {distance_unit!r}", key="distance_unit")
        if not (isinstance(sinr_patch, (int, np.integer)) and 0 <= sinr_patch <= 10):
            raise InputError(f"must be an integer from 0 to 10, got {sinr_patch!r}", key="sinr_patch")
        if not (is_finite_number(goal_bonus) and abs(goal_bonus) <= 1e9):
            raise InputError(f"must be a finite number within +-1e9, got {goal_bonus!r}", key="goal_bonus")
        if not (is_finite_number(exploring_starts) and 0.0 <= exploring_starts <= 1.0):
            raise InputError(f"must be a number from 0 to 1, got {exploring_starts!r}", key="exploring_starts")
        if observation not in OBSERVATIONS:
            raise InputError(f"must be one of {', '.join(OBSERVATIONS)}, got {observation!r}", key="observation")
        if not (isinstance(fourier_frequencies, (int, np.integer)) and not isinstance(fourier_frequencies, bool)
                and 1 <= fourier_frequencies <= 64):
            raise InputError(f"must be an integer from 1 to 64, got {fourier_frequencies!r}", key="fourier_frequencies")
        if not (is_finite_number(reward_scale) and 1e-9 <= reward_scale <= 1e9):
            raise InputError(f"must be a number from 1e-9 to 1e9, got {reward_scale!r}", key="reward_scale")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InputError(f"must be None or one of {', '.join(self.metadata['render_modes'])}, got {render_mode!r}",
                             key="render_mode")
        if not (isinstance(render_cell_px, (int, np.integer)) and 1 <= render_cell_px <= 64):
            raise InputError(f"must be an integer from 1 to 64, got {render_cell_px!r}", key="render_cell_px")
        for key, value in (("include_goal", include_goal), ("include_serving", include_serving),
                           ("relative_goal", relative_goal), ("move_features", move_features)):
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"must be true or false, got {value!r}", key=key)
        if relative_goal and not include_goal:
            raise InputError("needs include_goal=True (the goal's offset replaces the absolute position)",
                             key="relative_goal")
        cells = channel_map.nx * channel_map.ny * channel_map.nz
        if cells > MAX_ENV_CELLS:
            raise InputError(f"the map has {cells} cells; the environment (and every learned planner) models at most "
                             f"{MAX_ENV_CELLS}: plan it exactly (plan --method optimal), or subsample it or pick one "
                             f"layer (plan --altitude-m) first", key="channel_map")
        self.graph = GridGraph(channel_map, weights)
        default_start, default_goal = self.graph.default_cells()
        self.start = self.graph.check_cell(start if start is not None else default_start, "start")
        self.goal = self.graph.check_cell(goal if goal is not None else default_goal, "goal")
        self.reward_kind, self.sinr_unit, self.distance_unit = reward, sinr_unit, distance_unit
        self.goal_bonus = float(goal_bonus)
        self.include_goal, self.sinr_patch, self.include_serving = bool(include_goal), int(sinr_patch), bool(include_serving)
        self.relative_goal, self.move_features = bool(relative_goal), bool(move_features)
        self.exploring_starts, self.observation = float(exploring_starts), observation
        self.fourier_frequencies, self.reward_scale = int(fourier_frequencies), float(reward_scale)
        self.render_mode, self.render_cell_px = render_mode, int(render_cell_px)

        if self.start == self.goal and self.graph.num_cells > 1:
            raise InputError(f"the start and the goal are the same cell {self.start}", key="goal")
        self.position_dim = 3 if self.graph.layered else 2
        positions = 1 if self.relative_goal else 1 + self.include_goal
        size = self.position_dim * positions + (2 * self.sinr_patch + 1) ** 2 * (self.sinr_patch > 0)
        size += (channel_map.num_tx + 1) * self.include_serving + 2 * self.graph.num_actions * self.move_features
        self.base_observation_dim = size
        if observation == "fourier":
            size *= 1 + 2 * self.fourier_frequencies
        low = -1.0 if observation == "fourier" or self.relative_goal else 0.0
        self.observation_space = spaces.Box(low, 1.0, shape=(size,), dtype=np.float32)
        self.action_space = spaces.Discrete(self.graph.num_actions)
        self._patch_db = self._padded_sinr()
        #: (num_cells, num_actions) tables of the model: next cell, reward (unscaled) and
        #: terminated (the goal keeps the UAV in place, terminated, at reward 0)
        self.next_cells, self.rewards, self.terminals = self._tables()
        self.P = self._transition_model()
        # the cells the moves reach, the goal's included (P keeps the UAV at its goal, terminated)
        next_cells = self.graph.next_cells
        #: (num_cells, num_actions) bool: the moves that leave each cell (:func:`valid_moves`)
        self.valid_moves = valid_moves(next_cells)
        self._move_table = self._moves(next_cells) if self.move_features else None
        self._cell = self.graph.index(*self.start)
        goal_index = self.graph.index(*self.goal)
        #: Cells an exploring start may begin in: open (not inside a building), not the goal.
        self.open_cells = np.flatnonzero(~self.graph.blocked & (np.arange(self.graph.num_cells) != goal_index))
        self._trail: list[int] = [self._cell]
        self._figure = None

    # ---- model ---------------------------------------------------------------------------

    def next_cell(self, index: int, action: int) -> int:
        """Cell index after ``action`` from ``index`` (the same cell for a move off the grid)."""
        return int(self.graph.next_cells[index, action])

    def reward_of(self, u: int, v: int) -> float:
        """Reward of the move u -> v (indices)."""
        return float(self.rewards_of(np.array([u]), np.array([v]))[0])

    def rewards_of(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Rewards of the moves u -> v (index arrays of one shape), float64, unscaled: minus the
        move's cost [s] (``cost``), or SINR (dB or linear) over distance to the goal plus the
        handover (``paper``)."""
        graph = self.graph
        u, v = np.asarray(u, dtype=np.int64), np.asarray(v, dtype=np.int64)
        if self.reward_kind == "cost":
            return -np.asarray(graph.move_cost_s(u, v), dtype=float)
        sinr_db = graph.sinr_for_cost_db[v]
        if self.sinr_unit == "db":
            sinr = sinr_db
        else:  # Python's power, value by value, as the model always computed it
            sinr = np.array([10.0 ** (x / 10.0) for x in sinr_db.ravel().tolist()]).reshape(sinr_db.shape)
        (vx, vy, vz), (gx, gy, gz) = graph.xyz(v), (int(a[()]) for a in graph.xyz(graph.index(*self.goal)))
        rise_m = graph.altitude_m[vz] - graph.altitude_m[gz] if graph.layered else np.zeros(v.shape)
        distance_m = np.sqrt(((vx - gx) ** 2 + (vy - gy) ** 2) * graph.cell_m ** 2 + rise_m * rise_m)
        distance = distance_m / (1000.0 if self.distance_unit == "km" else graph.cell_m)
        rho = (graph.serving[u] != graph.serving[v]).astype(float)
        denominator = distance + rho
        at_goal = denominator == 0.0
        return np.where(at_goal, self.goal_bonus, sinr / np.where(at_goal, 1.0, denominator))

    def _transition_model(self) -> dict:
        """``P[s][a] = [(1.0, s', r, terminated)]``, as Gymnasium's toy-text environments, from
        the tables ``next_cells``, ``rewards`` and ``terminals`` (:meth:`_tables`)."""
        model = {}
        for s, (targets, rewards, ends) in enumerate(zip(self.next_cells.tolist(), self.rewards.tolist(),
                                                          self.terminals.tolist())):
            model[s] = {a: [(1.0, t, r, done)] for a, (t, r, done) in enumerate(zip(targets, rewards, ends))}
        return model

    def move_rewards(self) -> np.ndarray:
        """(num_cells, num_actions) float64: the reward of every move of the grid
        (``GridGraph.next_cells``), the goal's own moves included (the model's goal row is not)."""
        here = np.repeat(np.arange(self.graph.num_cells)[:, None], self.graph.num_actions, axis=1)
        return self.rewards_of(here, self.graph.next_cells)

    def _tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(num_cells, num_actions) next cells, rewards and terminated flags of the model: the
        goal keeps the UAV in place, terminated, at reward 0."""
        goal = self.graph.index(*self.goal)
        next_cells, rewards = self.graph.next_cells.copy(), self.move_rewards()
        next_cells[goal], rewards[goal] = goal, 0.0
        terminals = next_cells == goal
        for table in (next_cells, rewards, terminals):
            table.flags.writeable = False
        return next_cells, rewards, terminals

    # ---- observations ----------------------------------------------------------------------

    def _padded_sinr(self) -> np.ndarray:
        r = self.sinr_patch
        low, high = _PATCH_RANGE_DB
        scaled = (np.clip(self.graph.channel_map.sinr_db_layers, low, high) - low) / (high - low)
        return np.pad(scaled, ((0, 0), (r, r), (r, r)), constant_values=0.0)  # [nz, ny + 2r, nx + 2r]

    def _scaled(self, cells) -> np.ndarray:
        """(..., position_dim) float64: the cells' (indices) coordinates in [0, 1], ix / (nx - 1),
        iy / (ny - 1), and iz / (nz - 1) on a layered map."""
        graph = self.graph
        xyz = graph.xyz(np.asarray(cells))
        scaled = [v / max(n - 1, 1) for v, n in zip(xyz, (graph.nx, graph.ny, graph.nz))]
        return np.stack(scaled[: self.position_dim], axis=-1)

    @property
    def goal_slice(self) -> slice:
        """Where the goal sits in the observation (with ``include_goal``); with ``relative_goal``
        the goal's offset from the UAV (:meth:`goal_features`)."""
        if self.relative_goal:
            return slice(0, self.position_dim)
        return slice(self.position_dim, 2 * self.position_dim)

    def goal_features(self, cells: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(..., position_dim) float32: what the goal slice holds for UAV cells ``cells`` and goal
        cells ``goals`` (indices, broadcast): the normalised goal, or with ``relative_goal`` each
        axis' offset d [moves] as d / (|d| + 16)."""
        cells, goals = np.broadcast_arrays(np.asarray(cells), np.asarray(goals))
        if not self.relative_goal:
            return self._scaled(goals).astype(np.float32)
        offsets = [g - u for g, u in zip(self.graph.xyz(goals), self.graph.xyz(cells))]
        out = [d / (np.abs(d) + GOAL_OFFSET_SCALE) for d in offsets[: self.position_dim]]
        return np.stack(out, axis=-1).astype(np.float32)

    def _moves(self, next_cells: np.ndarray) -> np.ndarray:
        """(num_cells, 2 * num_actions) float32 from the (num_cells, num_actions) next cells: per
        action, whether it hands over, then whether it stays."""
        serving = self.graph.serving
        here = np.arange(len(next_cells))[:, None]
        return np.concatenate([serving[next_cells] != serving[here], next_cells == here], axis=1).astype(np.float32)

    def _get_obs(self, raw: bool = False) -> np.ndarray:
        """The observation of the UAV's cell (``raw``: before the Fourier encoding)."""
        ix, iy, iz = (int(a[()]) for a in self.graph.xyz(self._cell))
        parts = [] if self.relative_goal else self._scaled(self._cell).tolist()
        if self.include_goal:
            parts += self.goal_features(self._cell, self.graph.index(*self.goal)).tolist()
        if self.sinr_patch:
            r = self.sinr_patch
            parts += self._patch_db[iz, iy : iy + 2 * r + 1, ix : ix + 2 * r + 1].ravel().tolist()
        if self.include_serving:
            one_hot = [0.0] * (self.graph.channel_map.num_tx + 1)
            one_hot[int(self.graph.serving[self._cell])] = 1.0  # -1 (none) is the last entry
            parts += one_hot
        if self.move_features:
            parts += self._move_table[self._cell].tolist()
        base = np.asarray(parts, dtype=np.float32)
        return base if raw else self.encode(base) if self.observation == "fourier" else base

    def encode(self, values: np.ndarray) -> np.ndarray:
        """The Fourier encoding of base observations ``values`` (..., d): the d values, then per value
        sin(k pi v) and cos(k pi v) for k = 1..n (the sines, then the cosines), by :class:`planner.fourier.FourierFeatures` itself,
        in float32 (torch is imported the first time)."""
        from .fourier import FourierFeatures, fourier_encode

        if getattr(self, "_fourier", None) is None:
            self._fourier = FourierFeatures(self.fourier_frequencies)  # built once: a step encodes one row
        return fourier_encode(values, self._fourier)

    def action_masks(self) -> np.ndarray:
        """(num_actions,) bool: True for the moves that leave the UAV's cell (:func:`valid_moves`).
        The method sb3-contrib's MaskablePPO looks for; sinroute's agents and greedy rollouts use
        the same table."""
        return self.valid_moves[self._cell].copy()

    def random_open_cell(self, rng: np.random.Generator) -> int:
        """A uniformly random open cell other than the goal (an exploring start), drawn with ``rng``."""
        return int(self.open_cells[rng.integers(0, len(self.open_cells))])

    def _get_info(self) -> dict:
        return {
            "cell": self.graph.cell(self._cell),
            "serving": int(self.graph.serving[self._cell]),
            "sinr_db": float(self.graph.sinr_db[self._cell]),
        }

    # ---- Gymnasium API ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if not isinstance(options, dict) or set(options) - {"start"}:
            raise InputError(f"reset options may hold only 'start', got {options!r}", key="options")
        from_start = True
        if "start" in options:
            self._cell = self.graph.index(*self.graph.check_cell(options["start"], "start"))
        elif self.exploring_starts > 0 and len(self.open_cells) and self.np_random.random() < self.exploring_starts:
            self._cell, from_start = self.random_open_cell(self.np_random), False
        else:
            self._cell = self.graph.index(*self.start)
        self._trail = [self._cell]
        info = self._get_info()
        info["from_start"] = from_start
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), info

    def step(self, action):
        action = int(action)
        if not self.action_space.contains(action):
            names = ", ".join(MOVE_NAMES[: self.graph.num_actions])
            raise InputError(f"must be 0..{self.graph.num_actions - 1} ({names}), got {action}", key="action")
        ((_, target, reward, terminated),) = self.P[self._cell][action]
        handover = bool(self.graph.serving[self._cell] != self.graph.serving[target])
        self._cell = target
        self._trail.append(target)
        info = self._get_info()
        info["handover"] = handover
        info["reward_s"] = float(reward)
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), float(reward) * self.reward_scale, bool(terminated), False, info

    # ---- rendering -------------------------------------------------------------------------

    def _frame(self) -> np.ndarray:
        """(ny * px, nx * px, 3) uint8: the SINR of the UAV's layer, north up, with trail, goal and UAV."""
        from matplotlib import colormaps

        graph, px = self.graph, self.render_cell_px
        iz = int(graph.xyz(self._cell)[2][()])
        low, high = _PATCH_RANGE_DB
        sinr = np.clip(graph.channel_map.sinr_db_layers[iz], low, high)  # [ny, nx]
        rgb = colormaps["viridis"]((sinr - low) / (high - low))[..., :3]
        blocked = graph.blocked.reshape(graph.nz, graph.ny, graph.nx)[iz]
        rgb[blocked] = 0.55
        for cell in self._trail[:-1]:
            x, y, z = (int(a[()]) for a in graph.xyz(cell))
            if z == iz:
                rgb[y, x] = 0.8 * rgb[y, x] + 0.2
        gx, gy = self.goal[0], self.goal[1]
        rgb[gy, gx] = 1.0
        x, y = (int(a[()]) for a in graph.xyz(self._cell)[:2])
        rgb[y, x] = 0.0
        image = np.repeat(np.repeat(rgb[::-1], px, axis=0), px, axis=1)  # row 0 at the top: north up
        return (255 * image).round().astype(np.uint8)

    def render(self):
        if self.render_mode == "rgb_array":
            return self._frame()
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            if self._figure is None:
                self._figure = plt.figure("sinroute UavGrid")
                self._image = self._figure.gca().imshow(self._frame())
                self._figure.gca().set_axis_off()
            else:
                self._image.set_data(self._frame())
            plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self):
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None


def register_env() -> None:
    """Register ``sinroute/UavGrid-v0`` (idempotent); done on ``import planner``."""
    _register(gym)

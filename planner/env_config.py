"""How the environment of a training run is made (:class:`EnvConfig`, recorded in ``config.json``), the
map a run is tied to (:func:`check_trained_map`), and what a run decides from its map: whether the
agents see around them (:func:`is_rough`), episode lengths, step budgets and reward scales.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from infra.errors import InputError, is_finite_number
from raytrace.channelmap import ChannelMap

from .configs import check_choices, check_fields
from .env import OBSERVATIONS, REWARDS, UavGridEnv
from .exact import MAX_ROLLOUT_STEPS
from .graph import CostWeights, GridGraph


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

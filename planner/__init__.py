"""Paths: the grid graph over a ChannelMap, exact planners, metrics. Sees only ChannelMaps."""

from .env import ENV_ID, UavGridEnv, register_env
from .exact import PLANNERS, optimal_path, shortest_path
from .graph import MOVE_NAMES, MOVES, CostWeights, GridGraph
from .metrics import DEFAULT_OUTAGE_THRESHOLD_DB, Plan, default_start_goal, make_plan, path_metrics

register_env()

__all__ = [
    "ENV_ID",
    "UavGridEnv",
    "CostWeights",
    "GridGraph",
    "MOVES",
    "MOVE_NAMES",
    "PLANNERS",
    "optimal_path",
    "shortest_path",
    "Plan",
    "make_plan",
    "path_metrics",
    "default_start_goal",
    "DEFAULT_OUTAGE_THRESHOLD_DB",
]

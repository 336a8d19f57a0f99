"""Paths: the grid graph over a ChannelMap, exact planners, metrics. Sees only ChannelMaps.

``import planner`` registers the Gymnasium environment ``sinroute/UavGrid-v0``; the other
names below are imported on first use, so that the planner's command-line options do not load
the agents (torch) or the environment.
"""

from importlib import import_module

_EXPORTS = {
    "ENV_ID": "env", "UavGridEnv": "env", "register_env": "env",
    "PLANNERS": "exact", "optimal_path": "exact", "shortest_path": "exact",
    "MOVE_NAMES": "graph", "MOVES": "graph", "CostWeights": "graph", "GridGraph": "graph",
    "DEFAULT_OUTAGE_THRESHOLD_DB": "metrics", "Plan": "metrics", "default_start_goal": "metrics",
    "make_plan": "metrics", "path_metrics": "metrics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register() -> None:
    """Register the environment when Gymnasium is importable (it always is when installed)."""
    from .env import register_env

    register_env()


_register()

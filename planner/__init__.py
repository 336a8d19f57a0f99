"""Paths: the grid graph over a ChannelMap, exact planners, metrics. Sees only ChannelMaps.

``import planner`` registers the Gymnasium environment ``sinroute/UavGrid-v0`` (when Gymnasium
is imported, before or after: ``import planner`` itself stays light); the other names below are
imported on first use, so that the planner's command-line options do not load the agents (torch),
the environment or numpy.
"""

import importlib.abc
import importlib.util
import sys
from importlib import import_module

#: The environment's Gymnasium id, and the TimeLimit its registration adds.
ENV_ID = "sinroute/UavGrid-v0"
MAX_EPISODE_STEPS = 400

_EXPORTS = {
    "UavGridEnv": "env", "register_env": "env",
    "PLANNERS": "exact", "optimal_path": "exact", "shortest_path": "exact",
    "MOVE_NAMES": "graph", "MOVES": "graph", "CostWeights": "graph", "GridGraph": "graph",
    "DEFAULT_OUTAGE_THRESHOLD_DB": "metrics", "Plan": "metrics", "default_start_goal": "metrics",
    "make_plan": "metrics", "path_metrics": "metrics",
}

__all__ = sorted([*_EXPORTS, "ENV_ID"])


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _register(gym) -> None:
    """Register the environment with the Gymnasium module ``gym`` (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="planner.env:UavGridEnv", max_episode_steps=MAX_EPISODE_STEPS)


class _RegisterWhenGymnasiumLoads(importlib.abc.MetaPathFinder):
    """Registers the environment the moment Gymnasium is imported (by the user, Stable-Baselines3
    or :mod:`planner.env`), so that ``import planner`` itself imports neither Gymnasium nor numpy."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once; then find Gymnasium as if we were not here
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_and_register(module):
            exec_module(module)
            _register(module)

        spec.loader.exec_module = exec_and_register
        return spec


if "gymnasium" in sys.modules:
    _register(sys.modules["gymnasium"])
elif not any(isinstance(finder, _RegisterWhenGymnasiumLoads) for finder in sys.meta_path):
    sys.meta_path.insert(0, _RegisterWhenGymnasiumLoads())

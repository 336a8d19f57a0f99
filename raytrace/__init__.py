"""Channels: scenarios, the tracer, and the ChannelMap it returns. Knows nothing of planning.

The names below are imported on first use, so that reading a ChannelMap does not load the
tracer (trimesh, numba).
"""

from importlib import import_module

_EXPORTS = {
    "ChannelMap": "channelmap", "SCHEMA_VERSION": "channelmap",
    "Scenario": "scenario", "default_scenario": "scenario", "load_scenario": "scenario",
    "scenario_from_dict": "scenario", "scenario_to_toml": "scenario",
    "trace": "tracer", "resolve_city": "tracer",
    "free_space_path_loss_db": "physics", "thermal_noise_dbm": "physics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

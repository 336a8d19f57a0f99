"""Channels: scenarios, the tracer, and the ChannelMap it returns. Knows nothing of planning."""

from .channelmap import SCHEMA_VERSION, ChannelMap
from .physics import free_space_path_loss_db, thermal_noise_dbm
from .scenario import Scenario, default_scenario, load_scenario, scenario_from_dict, scenario_to_toml
from .tracer import resolve_city, trace

__all__ = [
    "ChannelMap",
    "SCHEMA_VERSION",
    "Scenario",
    "default_scenario",
    "load_scenario",
    "scenario_from_dict",
    "scenario_to_toml",
    "trace",
    "resolve_city",
    "free_space_path_loss_db",
    "thermal_noise_dbm",
]

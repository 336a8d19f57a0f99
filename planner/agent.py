"""What both agents set up the same way (:class:`VectorAgent`): the seeded generator, the batch of
environments, the reward scale and the network sizes, and their random state for checkpoints.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from raytrace.channelmap import ChannelMap

from .env import UavGridEnv
from .env_config import (
    auto_episode_steps,
    default_reward_scale,
    encoded_env,
    map_record,
    reward_scale_of,
)
from .networks import seed_everything
from .vector_env import VectorGrid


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

    def greedy_policy(self):
        """``act(obs, mask) -> action`` of the policy network's argmax (or an object with ``bind(env)``
        that gives one, :class:`planner.vin.VinPolicy`)."""
        from .networks import greedy_act

        return greedy_act(self.policy_network)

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

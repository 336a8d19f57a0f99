"""Double DQN (van Hasselt et al., 2016) on ``UavGrid-v0``, the paper's comparison agent.

Read top to bottom: the config, the agent (replay buffer, epsilon-greedy schedule, the
double-Q target), and ``train``. The online network chooses the next action, the target
network scores it:

    y = r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))

Truncated episodes bootstrap (time limits are not terminal states).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from infra.errors import InputError

from .agent import VectorAgent
from .configs import MAX_SEED, check_choices, check_fields, check_hidden
from .env_config import EnvConfig
from .exact import MAX_ROLLOUT_STEPS
from .networks import FusedAdam, masked, mlp
from .replay import REPLAY_RANGES, ReplayMemory, ReplaySettings
from .settings import MAX_EPISODES
from .training import SELECT_POLICIES, run_training

#: Allowed values of the numeric hyperparameters (see :func:`planner.configs.check_fields`).
DDQN_RANGES = {
    "seed": ("int", 0, MAX_SEED), "episodes": ("int_or_none", 1, MAX_EPISODES),
    "episode_steps": ("int_or_none", 1, MAX_ROLLOUT_STEPS),
    "num_envs": ("int", 1, 4096), "gamma": ("open", 0.0, 0.9999), "learning_rate": ("open", 0.0, 1.0),
    "updates_per_step": ("int", 1, 100), **REPLAY_RANGES,
    "exploring_starts": ("float", 0.0, 1.0), "fourier": ("int", 0, 64), "reward_scale": ("float_or_none", 1e-9, 1e9),
    "checkpoint_every": ("int", 1, MAX_EPISODES), "eval_every": ("int", 1, MAX_EPISODES),
    "curriculum": ("float_or_none", 0.0, 1.0), "gamma": ("open_or_none", 0.0, 0.9999),
}
#: The Q networks (``network``): ``mlp``, the paper's perceptron over the observation; ``vin``, a
#: value-iteration network that learns each move's cost and plans with it (:mod:`planner.vin`).
NETWORKS = ("mlp", "vin")


#: What ``episodes``, ``curriculum`` and ``exploration_fraction`` left None become: (on one
#: altitude, on a layered map). On one altitude 3,000 episodes with epsilon decaying over half of
#: them and exploring starts uniform over the grid reach B within 0.4 % in 10 of 10 seeds (the
#: paper's map, the LA ground grid at every 4th receiver, Monaco; at every 2nd, within 1.43 % in 10 of 10).
#: On the layered map (30-120 m in 7 layers, 2,800 cells) those never once flew from A to B: a
#: random walk from a random cell seldom finds the one goal cell among 2,800. There the exploring
#: starts move out from the goal over 70 % of training (a reverse curriculum,
#: :class:`planner.vector_env.VectorGrid`), epsilon decays over 30 % and the budget is 6,000
#: episodes (README, "Learned planners").
MAP_DEFAULTS = {"episodes": (3000, 6000), "curriculum": (0.0, 0.7), "exploration_fraction": (0.5, 0.3)}

#: What the settings left None become with the value-iteration network (``network="vin"``, the
#: default on grids of at least :data:`planner.settings.VIN_MIN_CELLS` cells): it learns a move's
#: cost, not the values, so it needs far fewer episodes (on LA at full resolution, 4,617 cells, its
#: greedy path was the optimum after 500 gradient steps in a first trial); no curriculum (the
#: values spread by its own value iteration, not from the goal outwards); gamma 0.9999, so that
#: its plan is the undiscounted optimum of the cost it learnt (docs/learning.md).
VIN_DEFAULTS = {"episodes": 1000, "curriculum": 0.0, "exploration_fraction": 0.5, "gamma": 0.9999}
#: gamma left None with the perceptron: the paper's agents' 0.99.
MLP_GAMMA = 0.99

@dataclass
class DDQNConfig(ReplaySettings):
    """Hyperparameters of a double-DQN run; every field is saved with the run.

    ``episodes``, ``exploration_fraction`` and ``curriculum`` left None are decided by the map
    (:data:`MAP_DEFAULTS`) and recorded so in the run's config.json.

    env : the environment; seed : seeds torch and numpy; episodes : training episodes;
    episode_steps : truncation of training episodes (None: from the map,
    :func:`planner.env_config.auto_episode_steps`; the greedy evaluation uses the env's);
    num_envs : environment copies stepped together; gamma : discount (None: 0.99 with the
    perceptron, 0.9999 with the value-iteration network); learning_rate : Adam;
    the replay buffer's and epsilon's settings (:class:`planner.replay.ReplaySettings`);
    updates_per_step : gradient steps per vector step;
    exploring_starts : share of training episodes that begin in a random cell (the greedy
    policy is always evaluated from the start); hidden : hidden layer widths; fourier : frequencies of the
    input encoding, the env's ``observation="fourier"`` (0: the env's observation as it is); reward_scale : factor on rewards (None: 1 / time of a move);
    curriculum : share of training over which exploring starts move out from the goal to the
    whole grid (0: uniform from the start; see :class:`planner.vector_env.VectorGrid`);
    mask_stays : never choose (nor bootstrap from) a move that leaves the UAV in place
    (:func:`planner.env.valid_moves`); checkpoint_every : episodes between checkpoints;
    eval_every, select_policy : the greedy policy is flown from the start every ``eval_every``
    episodes and policy.pt keeps the one of highest return (``best``) or the last (``last``;
    :func:`planner.training.run_training`); network : the Q network, ``mlp`` (the paper's
    perceptron over the observation) or ``vin`` (a value-iteration network, :mod:`planner.vin`;
    its perceptron of widths ``hidden`` learns a move's cost; ``fourier`` does not apply to it);
    None: ``vin`` on grids of at least :data:`planner.settings.VIN_MIN_CELLS` cells, ``mlp``
    below (:data:`VIN_DEFAULTS` then decides the settings left None).
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    seed: int = 0
    episodes: int | None = None
    episode_steps: int | None = None
    num_envs: int = 8
    gamma: float | None = None
    learning_rate: float = 1e-3
    updates_per_step: int = 1
    exploring_starts: float = 0.75
    hidden: tuple[int, ...] = (64, 64, 64)
    fourier: int = 8
    reward_scale: float | None = None
    curriculum: float | None = None
    mask_stays: bool = True
    checkpoint_every: int = 500
    eval_every: int = 100
    select_policy: str = "best"
    network: str | None = None

    def __post_init__(self):
        if not isinstance(self.env, EnvConfig):
            raise InputError("must be an environment config", key="env")
        check_fields(self, DDQN_RANGES)
        self.hidden = check_hidden(self.hidden)
        if not isinstance(self.mask_stays, bool):
            raise InputError(f"must be true or false, got {self.mask_stays!r}", key="mask_stays")
        check_choices(self, {"select_policy": SELECT_POLICIES, "network": NETWORKS + (None,)})


class DDQNAgent(ReplayMemory, VectorAgent):
    name = "ddqn"
    MAP_DEFAULTS = MAP_DEFAULTS

    def __init__(self, config: DDQNConfig, channel_map=None, vec=None):
        super().__init__(config, channel_map, vec)
        config = self.config  # with the settings left to the map decided
        obs_dim, num_actions = self.obs_dim, self.num_actions
        self.vin = config.network == "vin"
        if self.vin:
            from .vin import MoveTables, ValueIterationNetwork

            self.tables = MoveTables(self.vec.env)
            self.q = ValueIterationNetwork(config.hidden).bind(self.tables)
            self.q_target = ValueIterationNetwork(config.hidden).bind(self.tables)
        else:
            self.q = mlp(obs_dim, num_actions, config.hidden, self.network_fourier)
            self.q_target = mlp(obs_dim, num_actions, config.hidden, self.network_fourier)
        self.q_target.load_state_dict(self.q.state_dict())
        self.optimizer = FusedAdam(self.q.parameters(), lr=config.learning_rate)
        self.init_buffer()
        if self.vin:  # the value map of the target network, refreshed at every copy
            self.values = self.q_target.solve(self.tables.goal, config.gamma)

    def adapt(self, config: DDQNConfig, env) -> DDQNConfig:
        from dataclasses import replace

        from .settings import VIN_MIN_CELLS

        if config.network is None:
            config = replace(config, network="vin" if env.graph.num_cells >= VIN_MIN_CELLS else "mlp")
        if config.network == "vin":
            config = replace(config, **{k: v for k, v in VIN_DEFAULTS.items() if getattr(config, k) is None})
        elif config.gamma is None:
            config = replace(config, gamma=MLP_GAMMA)
        return super().adapt(config, env)

    @property
    def policy_network(self):
        return self.q

    def greedy_policy(self):
        if self.vin:
            from .vin import VinPolicy

            return VinPolicy(self.q, self.config.gamma)
        return super().greedy_policy()

    def _q(self, network, cells: np.ndarray) -> torch.Tensor:
        """Q of ``network`` at ``cells`` (the value-iteration network, under the target's value map)."""
        return network.q_values(torch.from_numpy(cells), self.values, self.config.gamma)

    def _update(self) -> float:
        c = self.config
        if self.vin:
            index = self.rng.integers(0, self.filled, size=c.batch_size)
            b = self.buffer
            cells, next_cells = b["obs"][index], b["next_obs"][index]
            action, reward = torch.from_numpy(b["action"][index]), torch.from_numpy(b["reward"][index])
            terminated, next_mask = torch.from_numpy(b["terminated"][index]), b["next_mask"][index]
            with torch.no_grad():
                next_action = masked(self._q(self.q, next_cells), next_mask).argmax(dim=1, keepdim=True)
                next_value = self._q(self.q_target, next_cells).gather(1, next_action).squeeze(1)
                target = reward + c.gamma * (1.0 - terminated) * next_value
            value = self._q(self.q, cells).gather(1, action[:, None]).squeeze(1)
        else:
            batch = self.sample_batch()
            obs, next_obs, action = batch["obs"], batch["next_obs"], batch["action"]
            reward, terminated = batch["reward"], batch["terminated"]
            next_mask = batch["next_mask"] if c.mask_stays else None
            with torch.no_grad():
                next_features = self.q.encode(next_obs)  # both networks' input encoding, computed once
                next_action = masked(self.q.head(next_features), next_mask).argmax(dim=1, keepdim=True)  # online chooses
                next_value = self.q_target.head(next_features).gather(1, next_action).squeeze(1)  # the target scores
                target = reward + c.gamma * (1.0 - terminated) * next_value
            value = self.q(obs).gather(1, action[:, None]).squeeze(1)
        loss = F.smooth_l1_loss(value, target)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.gradient_steps += 1
        if self.gradient_steps % c.target_update_interval == 0:
            self.q_target.load_state_dict(self.q.state_dict())
            if self.vin:
                self.values = self.q_target.solve(self.tables.goal, c.gamma, self.values)
        return loss.item()

    def step(self, episodes_done: int) -> list[dict]:
        """One step of every environment copy, then the updates; returns finished episodes."""
        mask = self.vec.action_masks() if self.config.mask_stays else None
        obs = None if self.vin else self.vec.observe()  # the value-iteration network reads the cells
        with torch.no_grad():
            q = self._q(self.q, self.vec.cell) if self.vin else self.q(torch.from_numpy(obs))
            greedy = masked(q, mask).argmax(dim=1).numpy()
        actions = self.explore(greedy, mask, episodes_done)
        next_obs, reward, terminated, _, finished = self.vec.step(actions)
        self.store_step(obs, actions, reward, next_obs, terminated)
        if self.filled >= self.config.learning_starts:
            for _ in range(self.config.updates_per_step):
                self._update()
        return finished

    def state_dict(self) -> dict:
        extra = {"values": self.values.clone()} if self.vin else {}
        return {"q": self.q.state_dict(), "q_target": self.q_target.state_dict(),
                "optimizer": self.optimizer.state_dict(), **self.buffer_state(), **self.random_state(), **extra}

    def load_state_dict(self, state: dict) -> None:
        self.q.load_state_dict(state["q"])
        self.q_target.load_state_dict(state["q_target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.load_buffer_state(state)
        self.load_random_state(state)
        if self.vin:
            values = state["values"]
            if not (isinstance(values, torch.Tensor) and values.shape == self.values.shape
                    and bool(torch.isfinite(values).all())):
                raise ValueError("values must be the value map of this grid, finite")
            self.values = values.clone().float()


def train(config: DDQNConfig, run: str | Path, *, resume: bool = False, replace: bool = False,
          progress: bool | None = None, channel_map=None) -> dict:
    """Train double DQN into the folder ``run``; returns the greedy policy's evaluation."""
    agent = DDQNAgent(config, channel_map)  # settings left to the map are decided in agent.config
    return run_training(agent, agent.config, Path(run), resume=resume, replace=replace, progress=progress)

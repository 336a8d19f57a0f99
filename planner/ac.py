"""Double actor-critic, the paper's agent, on ``UavGrid-v0``.

Read top to bottom: the config (with the ``paper`` preset), the agent and ``train``.

The actor pi(a|s) and the critic Q(s, a) are MLPs; a target critic Q' gives the bootstrap.
For a transition (s, a, r, s') and a' drawn from pi(.|s') (the paper's; the default a' is the
critic's best move, see "The bootstrap" below), the TD error is

    eta = r + gamma * (1 - terminated) * Q'(s', a') - Q(s, a)

and the losses are ``-eta * log pi(a|s)`` for the actor (eta held fixed) and ``eta ** 2`` for
the critic, each with its own Adam (the paper's lambda = 0.001 and beta = 0.003 are the
learning rates). Updates are online, on the transitions of the ``num_envs`` copies stepped
together.

The target critic follows the critic by a soft update. Conventionally (the default)
``theta' <- (1 - tau) theta' + tau theta`` with a small tau. The paper writes
``theta' <- beta theta' + (1 - beta) theta`` with beta the critic's learning rate, 0.003:
taken literally, the target is 99.7 % the critic at every step, i.e. almost no target
network. ``target_update="paper"`` does exactly that; ``ACConfig.paper()`` is the whole
preset (also the paper's gamma 0.96 and no input encoding).

The actor's signal. With a Q critic, the paper's eta has expectation zero given (s, a) once the
critic fits (E[r + gamma Q(s', a')] = Q(s, a)), so its actor learns only from the critic's
errors. The default (``actor_signal="advantage"``) keeps the critic's loss eta ** 2 as written
but gives the actor the advantage r + gamma Q'(s', a') - V(s), with V(s) = sum_a pi(a|s) Q(s, a):
the same target against the state's value instead of the action's. ``actor_signal="td"`` is the
paper's eta, literally.

The bootstrap. The paper's a' is drawn from pi, so the critic learns the values of the current,
still stochastic, policy; the default (``bootstrap="greedy"``) takes a' as the online critic's
best allowed move, scored by the target critic (the double-Q estimate of the double DQN), so
the critic learns the values of the best plan and the actor follows them. Measured on 10 seeds
each, with the policy selection of :func:`planner.training.run_training`: with ``policy`` one
default-map seed held a path of 3 handovers (23.9 %) from its first episodes and five of ten LA
seeds one 2 moves longer (4.65 %), median 2.3 %; with ``greedy`` the default map's worst seed is
1.9 % and LA's median 0.00 %.

The critic from replay (``critic="replay"``, the default on a layered map and on a grid of one
altitude larger than :data:`ONLINE_CRITIC_MAX_CELLS` cells). The online critic
learns from the 16 transitions of the current step only, mostly the moves of a nearly
deterministic actor; on the layered map it never valued giving up height enough for the actor
to try it (README, "Learned planners"). With ``critic="replay"`` the critic is trained as the
double DQN's Q network is: from a ring buffer of past transitions (``buffer_size``, batches of
``batch_size``, from ``learning_starts`` on), with the double-Q target (the bootstrap
``greedy``) and the Huber loss, its target network a copy made every ``target_update_interval``
gradient steps. The moves flown are the actor's draws, each replaced with probability epsilon
(from ``epsilon_start`` to ``epsilon_end`` over ``exploration_fraction`` of the episodes) by a
uniformly random allowed move, so that the buffer holds the moves the actor does not take too.
The actor is updated on the same batch's states, towards the critic's advantages over every
allowed move, ``-sum_a pi(a|s) (Q(s, a) - V(s))`` with the entropy bonus (the expected
policy gradient of a discrete soft actor-critic, Christodoulou 2019, without its learned
temperature): it learns where the critic sends it from states it did not itself visit.

Why the other defaults differ from the paper: at gamma 0.96 the discounted optimum of the cost
reward is not the cheapest path (on the default map it costs 4.4 % more than Dijkstra's), so
the default gamma is 0.99; the Fourier input encoding and exploring starts are what make a
3 x 64 network find and fit the goal on a 20 x 20 grid within the time budget.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from infra.errors import InputError

from .agent import VectorAgent
from .configs import MAX_SEED, check_choices, check_fields, check_hidden
from .env_config import EnvConfig, auto_step_budget, is_rough
from .exact import MAX_ROLLOUT_STEPS
from .networks import FusedAdam, masked, mlp
from .replay import REPLAY_RANGES, ReplayMemory, ReplaySettings
from .settings import MAX_EPISODES, MAX_LEARNERS, ONLINE_CRITIC_MAX_CELLS
from .training import SELECT_POLICIES, run_training, train_learners

TARGET_UPDATES = ("tau", "paper")
#: How the critic learns: ``online``, from each step's transitions (the paper's); ``replay``, from
#: a replay buffer as the double DQN's Q network (see the module docstring).
CRITICS = ("online", "replay")
ACTOR_SIGNALS = ("advantage", "td")
#: What the critic's target bootstraps from: ``policy``, the target critic at an action drawn
#: from the actor (the paper's Q'(s', a'), a' ~ pi); ``greedy``, the target critic at the online
#: critic's best allowed action (the double-Q estimate of the double DQN's target).
BOOTSTRAPS = ("policy", "greedy")
#: Allowed values of the numeric hyperparameters (see :func:`planner.configs.check_fields`).
AC_RANGES = {
    "seed": ("int", 0, MAX_SEED), "episodes": ("int_or_none", 1, MAX_EPISODES),
    "episode_steps": ("int_or_none", 1, MAX_ROLLOUT_STEPS),
    "num_envs": ("int_or_none", 1, 4096), "gamma": ("open_or_none", 0.0, 0.9999), "actor_learning_rate": ("open", 0.0, 1.0),
    "critic_learning_rate": ("open_or_none", 0.0, 1.0), "tau": ("open", 0.0, 1.0), "entropy_coef": ("float", 0.0, 10.0),
    "entropy_coef_end": ("float_or_none", 0.0, 10.0), "exploring_starts": ("float_or_none", 0.0, 1.0), "fourier": ("int", 0, 64),
    "reward_scale": ("float_or_none", 1e-9, 1e9), "checkpoint_every": ("int", 1, MAX_EPISODES),
    "eval_every": ("int", 1, MAX_EPISODES), "curriculum": ("float_or_none", 0.0, 1.0),
    "max_grad_norm": ("float_or_none", 1e-6, 1e6),  # or "auto"
    "learners": ("int_or_none", 1, MAX_LEARNERS), "step_budget": ("float_or_none", 0.0, 1e6),
    **REPLAY_RANGES,
}


#: What ``critic`` left None becomes: (on one altitude, on a layered map), the one-altitude
#: value on a grid of at most :data:`ONLINE_CRITIC_MAX_CELLS` cells. The online critic, the
#: paper's, on one altitude (from replay, 10 seeds each: Monaco within 1.5 %, but on the
#: default map one seed never found B and on LA at every 4th receiver the median was 4.65 %,
#: where the online critic meets the targets). On the layered map (2,800 cells) it never learned to give up
#: height (10 seeds: 9 reach B, median 14.9 %, worst 565 %); the critic from replay reached B in
#: 10 of 10, median 0.28 %, worst 2.55 %, 106 s median (README, "Learned planners").
MAP_DEFAULTS = {"critic": ("online", "replay")}

#: What the other settings left None become, by critic: {critic: {field: (on one altitude, on a
#: layered map)}}. Online: 10,000 episodes on one altitude (most of them short once B is found)
#: with the greedy bootstrap; on the layered map the exploring starts move out from the goal over
#: half of training (a reverse curriculum, :class:`planner.vector_env.VectorGrid`), the critic
#: bootstraps from the actor (the greedy bootstrap on 4 seeds: 13.8-67.5 %) and 8,000 episodes.
#: From replay: the double DQN's schedule (its :data:`planner.ddqn.MAP_DEFAULTS`), 3,000 episodes
#: on one altitude with epsilon decaying over half (on a large grid :data:`LARGE_GRID_DEFAULTS`),
#: 6,000 on a layered map with the curriculum over 70 % and epsilon decaying over 30 %; the
#: double-Q bootstrap and the double DQN's rate.
#: The online critic has no epsilon: its ``exploration_fraction`` stays None (null in config.json).
#: Learners: the online critic on one altitude trains two (``learners``). One learner's worst
#: seed of 10 is where it settles early on a path it never leaves (Monaco: 23.0 %, 3 handovers
#: instead of 2), a different seed on each map; two learners from independent seeds, the better
#: flight kept, meet the targets on the default map, LA at every 4th receiver and Monaco (10 seeds
#: each, worst 0.36 %, 4.65 % and 0.02 %), not on LA at every 2nd (README, "Learned planners"),
#: where the critic from replay is the default (:data:`ONLINE_CRITIC_MAX_CELLS`) with two learners.
CRITIC_DEFAULTS = {
    "online": {"episodes": (10_000, 8000), "curriculum": (0.0, 0.5), "bootstrap": ("greedy", "policy"),
               "critic_learning_rate": (0.003, 0.003), "num_envs": (16, 16), "exploring_starts": (0.9, 0.9),
               "entropy_coef_end": (0.01, 0.01), "learners": (2, 1)},
    "replay": {"episodes": (3000, 6000), "curriculum": (0.0, 0.7), "bootstrap": ("greedy", "greedy"),
               "critic_learning_rate": (0.001, 0.001), "exploration_fraction": (0.5, 0.3), "num_envs": (8, 8),
               "exploring_starts": (0.75, 0.75), "entropy_coef_end": (0.001, 0.001), "learners": (1, 1)},
}

#: What replaces a critic's one-altitude values of :data:`CRITIC_DEFAULTS` on a grid of one altitude
#: larger than :data:`ONLINE_CRITIC_MAX_CELLS` cells: {critic: {field: value}}. From replay, 2,000
#: episodes of 16 copies and two learners: on LA at every 2nd receiver (1,189 cells, 40 moves from A
#: to B, episodes of about 100 steps) 10 of 10 seeds within 2.86 %, 69 s median; 8 copies took
#: 143 s median, and 3,000 episodes of one learner of 8 copies left a seed circling. On the default
#: map (400 cells, episodes of about 15 steps: a sixth of the updates) the same settings left
#: 10 of 10 seeds above 4.8 % (median 34 %), hence a grid's size decides them.
LARGE_GRID_DEFAULTS = {"replay": {"episodes": 2000, "num_envs": 16, "learners": 2}}

#: The networks of actor and critic (``network``): ``mlp``, the paper's perceptrons over the
#: observation; ``vin``, value-iteration networks (:mod:`planner.vin`): the critic's learns a move's
#: cost and plans with it, the actor's logits are a value-iteration network's own Q of its own
#: learnt costs over the entropy bonus's current weight alpha (the policy that maximises the
#: critic's advantage with that bonus is softmax(Q / alpha), so the actor's network represents it on
#: any grid with the critic's costs; its greedy move does not depend on alpha). None: ``vin`` on grids of at least
#: :data:`planner.settings.VIN_MIN_CELLS` cells, with the critic from replay.
NETWORKS = ("mlp", "vin")
#: What the settings left None become with ``network="vin"``: one learner of 8 copies, 1,000
#: episodes with epsilon decaying over half, no curriculum, gamma 0.9999 (its plan is then the
#: undiscounted optimum of its costs); the other replay settings as :data:`CRITIC_DEFAULTS`.
VIN_DEFAULTS = {"episodes": 1000, "curriculum": 0.0, "exploration_fraction": 0.5, "gamma": 0.9999,
                "num_envs": 8, "learners": 1}


@dataclass
class ACConfig(ReplaySettings):
    """Hyperparameters of a double actor-critic run; every field is saved with the run.

    ``critic`` left None is decided by the map (:data:`MAP_DEFAULTS`,
    :data:`ONLINE_CRITIC_MAX_CELLS`); ``episodes``,
    ``curriculum``, ``bootstrap``, ``critic_learning_rate``, ``exploration_fraction``,
    ``num_envs``, ``exploring_starts`` and ``entropy_coef_end`` left None by the critic and the map
    (:data:`CRITIC_DEFAULTS`, :data:`LARGE_GRID_DEFAULTS`), ``max_grad_norm="auto"`` by the map's
    roughness; the run's
    config.json records what they became.

    env : the environment; seed : seeds torch and numpy; episodes : training episodes;
    episode_steps : truncation of training episodes (None: from the map,
    :func:`planner.env_config.auto_episode_steps`); num_envs : copies stepped together;
    gamma : discount; actor_learning_rate, critic_learning_rate : Adam (the paper's lambda and
    beta); target_update : ``tau`` (conventional) or ``paper`` (the paper's formula, literally);
    tau : mixing factor of the conventional soft update; actor_signal : ``advantage`` (default)
    or ``td`` (the paper's eta, literally); bootstrap : what the critic's target takes at the
    next state (:data:`BOOTSTRAPS`); normalize_signal : standardise the advantage over
    the batch of copies (keeps its scale, hence the actor's steps, independent of the
    reward's); entropy_coef : weight of an entropy bonus on the actor (0 = the paper's loss),
    annealed linearly to entropy_coef_end over the episodes (without it the policy collapses
    onto hovering before it has found the goal; with the online critic annealed to 0 instead of
    0.01, or with 75 % exploring starts instead of 90 %, 1 seed in 10 on the default map with
    reflections ended pressed against the grid's edge; with the critic from replay, ending at
    0.01 instead of 0.001 left 5 of 10 layered seeds 2.3-4.8 % above the optimum, all five within
    0.5 % at 0.001); exploring_starts : share of training episodes that begin in a random cell
    (the replay critic's 0.75, the double DQN's: at 0.9 one of two layered seeds tried ended 10.6 %
    above the optimum); hidden : hidden layer widths (the paper's 3 x 64); fourier :
    frequencies of the input encoding, the env's ``observation="fourier"`` (0 = the env's
    observation as it is: raw (x, y)); reward_scale : factor on rewards
    (None: 1 / time of a move); curriculum : share of training over which exploring starts move
    out from the goal to the whole grid (0: uniform from the start; see
    :class:`planner.vector_env.VectorGrid`); max_grad_norm : clip each network's gradient to this
    norm before its Adam step (None: no clipping, as the paper; ``"auto"``: 1 on a rough map,
    :func:`planner.env_config.is_rough`, none elsewhere. On the LA ground grid, whose cells differ
    by 20 moves' cost, the critic's squared TD errors without clipping blew the actor into
    wandering in 3 seeds of 10; on the smooth paper map clipping at 1 slowed the critic so much
    that 1 seed of 10 never found B); mask_stays : never choose (nor bootstrap from) a
    move that leaves the UAV in place (:func:`planner.env.valid_moves`); checkpoint_every :
    episodes between checkpoints; eval_every, select_policy : the greedy policy is flown from the
    start every ``eval_every`` episodes and policy.pt keeps the one of highest return (``best``)
    or the last (``last``; :func:`planner.training.run_training`);
    critic : ``online`` (the paper's) or ``replay`` (:data:`CRITICS`, the module docstring);
    with ``replay`` only, :class:`planner.replay.ReplaySettings` (one update per step; the
    critic's target is copied every ``target_update_interval`` gradient steps: ``target_update``
    and ``tau`` are the online critic's). The online critic's actor_signal and normalize_signal do
    not apply: the actor follows the critic's advantages over every move;
    learners : independent learners the run trains, each with all these settings and its own
    seed (:func:`planner.training.learner_seed`; the first one's is ``seed``), at the same time on
    the cores there are; the run keeps the saved policy of the one whose flight from A reached B
    with the highest return (:func:`planner.training.train_learners`). None: 2 for the online
    critic on one altitude and for the critic from replay on a large grid, 1 otherwise
    (:data:`CRITIC_DEFAULTS`, :data:`LARGE_GRID_DEFAULTS`); step_budget : mean steps of
    the copies per episode: training ends after ``episodes`` episodes or ``step_budget *
    episodes`` steps, whichever comes first (None: with the online critic on one altitude
    :func:`planner.env_config.auto_step_budget`, twice the mean fewest moves to B from the open
    cells, when ``episodes`` is left to the map too; 0 otherwise: no budget, every episode asked
    for is trained).
    """

    env: EnvConfig = field(default_factory=EnvConfig)
    seed: int = 0
    episodes: int | None = None
    episode_steps: int | None = None
    num_envs: int | None = None
    gamma: float | None = None
    actor_learning_rate: float = 0.001
    critic_learning_rate: float | None = None
    target_update: str = "tau"
    tau: float = 0.05
    actor_signal: str = "advantage"
    bootstrap: str | None = None
    normalize_signal: bool = False
    entropy_coef: float = 0.1
    entropy_coef_end: float | None = None
    exploring_starts: float | None = None
    hidden: tuple[int, ...] = (64, 64, 64)
    fourier: int = 8
    reward_scale: float | None = None
    curriculum: float | None = None
    mask_stays: bool = True
    max_grad_norm: float | str | None = "auto"
    checkpoint_every: int = 1000
    eval_every: int = 100
    select_policy: str = "best"
    critic: str | None = None
    learners: int | None = None
    step_budget: float | None = None
    network: str | None = None

    def __post_init__(self):
        if not isinstance(self.env, EnvConfig):
            raise InputError("must be an environment config", key="env")
        if self.max_grad_norm == "auto":
            check_fields(self, {k: v for k, v in AC_RANGES.items() if k != "max_grad_norm"})
        else:
            check_fields(self, AC_RANGES)
        self.hidden = check_hidden(self.hidden)
        check_choices(self, {"target_update": TARGET_UPDATES, "actor_signal": ACTOR_SIGNALS,
                             "bootstrap": BOOTSTRAPS + (None,), "select_policy": SELECT_POLICIES,
                             "critic": CRITICS + (None,), "network": NETWORKS + (None,)})
        if self.network == "vin" and self.critic == "online":
            raise InputError("the value-iteration network learns from replay: with network 'vin' the critic is "
                             "'replay'", key="critic")
        for key in ("normalize_signal", "mask_stays"):
            if not isinstance(getattr(self, key), bool):
                raise InputError(f"must be true or false, got {getattr(self, key)!r}", key=key)
        if self.critic == "replay":  # what only the online critic has
            for key, value, default in (("actor_signal", self.actor_signal, "advantage"),
                                        ("target_update", self.target_update, "tau"),
                                        ("normalize_signal", self.normalize_signal, False)):
                if value != default:
                    raise InputError(f"{value!r} is the online critic's; with critic 'replay' the actor follows the "
                                     "critic's advantages over every move and its target is a copy made every "
                                     "target_update_interval steps", key=key)

    @classmethod
    def paper(cls, **overrides) -> "ACConfig":
        """The paper's settings taken literally: the online critic, gamma 0.96, its soft-update formula, its TD error
        for the actor with a' drawn from the actor, raw (x, y), no entropy bonus, no curriculum,
        the last policy kept; the rest as the defaults (the episodes from the map)."""
        return replace(cls(gamma=0.96, target_update="paper", actor_signal="td", bootstrap="policy", critic="online",
                           normalize_signal=False, fourier=0, entropy_coef=0.0, max_grad_norm=None,
                           entropy_coef_end=0.0, select_policy="last", curriculum=0.0, learners=1,
                           step_budget=0.0),
                       **overrides)


class ACAgent(ReplayMemory, VectorAgent):
    name = "ac"
    MAP_DEFAULTS = MAP_DEFAULTS

    def __init__(self, config: ACConfig, channel_map=None, vec=None):
        super().__init__(config, channel_map, vec)
        config = self.config  # with the settings left to the map decided
        obs_dim, num_actions = self.obs_dim, self.num_actions
        self.vin = config.network == "vin"
        if self.vin:
            from .vin import MoveTables, ValueIterationNetwork

            self.tables = MoveTables(self.vec.env)
            self.actor, self.critic, self.critic_target = (ValueIterationNetwork(config.hidden).bind(self.tables)
                                                           for _ in range(3))
        else:
            self.actor = mlp(obs_dim, num_actions, config.hidden, self.network_fourier)
            self.critic = mlp(obs_dim, num_actions, config.hidden, self.network_fourier)
            self.critic_target = mlp(obs_dim, num_actions, config.hidden, self.network_fourier)
        self.critic_target.load_state_dict(self.critic.state_dict())
        # the soft update's tensors (load_state_dict copies into them, so the lists stay valid)
        self._target_parameters = list(self.critic_target.parameters())
        self._critic_parameters = list(self.critic.parameters())
        # fused: one kernel per update instead of one per tensor and operation (the networks are tiny),
        # called without torch's Python around it (FusedAdam)
        self.actor_optimizer = FusedAdam(self.actor.parameters(), lr=config.actor_learning_rate)
        self.critic_optimizer = FusedAdam(self.critic.parameters(), lr=config.critic_learning_rate)
        self.replay = config.critic == "replay"
        if self.replay:
            self.init_buffer(keep_masks=True)
        if self.vin:  # the value maps of the target critic and of the actor, refreshed at every copy
            self._refresh_values()

    def _refresh_values(self) -> None:
        goal, gamma = self.tables.goal, self.config.gamma
        previous = getattr(self, "values", None), getattr(self, "actor_values", None)
        self.values = self.critic_target.solve(goal, gamma, previous[0])
        self.actor_values = self.actor.solve(goal, gamma, previous[1])

    def greedy_policy(self):
        if self.vin:
            from .vin import VinPolicy

            return VinPolicy(self.actor, self.config.gamma)
        return super().greedy_policy()

    def _vin_q(self, network, cells: np.ndarray) -> torch.Tensor:
        values = self.actor_values if network is self.actor else self.values
        return network.q_values(torch.from_numpy(np.asarray(cells)), values, self.config.gamma)

    def _vin_replay_step(self, episodes_done: int) -> list[dict]:
        """:meth:`_replay_step` with value-iteration networks: the same losses, on the cells."""
        c = self.config
        cells = self.vec.cell.copy()
        mask = self.vec.action_masks()
        alpha = max(self._entropy_coef(episodes_done), 1e-6)  # the actor's logits are its Q over alpha
        with torch.no_grad():
            actions = self._sample(masked(self._vin_q(self.actor, cells) / alpha, mask))
        actions = self.explore(actions, mask, episodes_done)
        next_obs, reward, terminated, _, finished = self.vec.step(actions)
        self.store_step(None, actions, reward, next_obs, terminated, mask)
        if self.filled < c.learning_starts:
            return finished
        index = self.rng.integers(0, self.filled, size=c.batch_size)
        b = self.buffer
        here, there = b["obs"][index], b["next_obs"][index]
        action = torch.from_numpy(b["action"][index])
        batch_mask, next_mask = self.vec.valid[here], b["next_mask"][index]
        with torch.no_grad():
            next_action = masked(self._vin_q(self.critic, there), next_mask).argmax(dim=1, keepdim=True)
            next_value = self._vin_q(self.critic_target, there).gather(1, next_action).squeeze(1)
            target = torch.from_numpy(b["reward"][index]) + c.gamma * (
                1.0 - torch.from_numpy(b["terminated"][index])) * next_value
        q_all = self._vin_q(self.critic, here)
        critic_loss = F.smooth_l1_loss(q_all.gather(1, action[:, None]).squeeze(1), target)
        log_pi = torch.log_softmax(masked(self._vin_q(self.actor, here) / alpha, batch_mask), dim=-1)
        pi = log_pi.exp()
        with torch.no_grad():
            q = q_all.detach()
            advantage = q - (pi * q).sum(dim=1, keepdim=True)
            advantage = torch.where(torch.from_numpy(batch_mask), advantage, torch.zeros_like(advantage))
        entropy = -(pi * log_pi).sum(dim=1)
        actor_loss = -(pi * advantage).sum(dim=1).mean() - alpha * entropy.mean()
        self._descend(critic_loss, actor_loss)
        self.gradient_steps += 1
        if self.gradient_steps % c.target_update_interval == 0:
            self.critic_target.load_state_dict(self.critic.state_dict())
            self._refresh_values()
        return finished

    def adapt(self, config: ACConfig, env) -> ACConfig:
        from .settings import VIN_MIN_CELLS

        episodes_from_map = config.episodes is None
        large = not env.graph.layered and env.graph.num_cells > ONLINE_CRITIC_MAX_CELLS
        if config.network is None:
            config = replace(config, network="vin" if env.graph.num_cells >= VIN_MIN_CELLS else "mlp")
        if config.network == "vin":
            config = replace(config, critic=config.critic or "replay",
                             **{k: v for k, v in VIN_DEFAULTS.items() if getattr(config, k) is None})
        elif config.gamma is None:
            config = replace(config, gamma=0.99)
        if config.critic is None and large:
            config = replace(config, critic="replay")
        config = super().adapt(config, env)  # the critic
        # (replace checks the config again: what the critic chosen by the map allows)
        config = self.left_to_map(config, CRITIC_DEFAULTS[config.critic], env,
                                  LARGE_GRID_DEFAULTS.get(config.critic) if large else None)
        if config.step_budget is None:  # with the episodes of the map's budget; episodes given are trained in full
            online = config.critic == "online" and not env.graph.layered
            config = replace(config, step_budget=auto_step_budget(env) if online and episodes_from_map else 0.0)
        if config.max_grad_norm == "auto":
            return replace(config, max_grad_norm=1.0 if is_rough(env.graph) else None)
        return config

    @property
    def policy_network(self):
        return self.actor  # greedy action = argmax of the logits

    def _sample(self, logits: torch.Tensor) -> np.ndarray:
        """Actions drawn from softmax(logits) with the run's numpy generator (reproducible)."""
        probabilities = torch.softmax(logits, dim=-1).numpy().astype(np.float64)
        cumulative = probabilities.cumsum(axis=1)
        draws = self.rng.random((len(probabilities), 1)) * cumulative[:, -1:]
        return np.minimum((draws > cumulative).sum(axis=1), probabilities.shape[1] - 1)

    def _bootstrap(self, next_features: torch.Tensor, next_mask) -> torch.Tensor:
        """Q'(s', a') of the critic's target: a' drawn from the actor (``policy``) or the online
        critic's best allowed move (``greedy``), scored by the target critic."""
        if self.config.bootstrap == "policy":
            next_actions = torch.from_numpy(self._sample(masked(self.actor.head(next_features), next_mask)))
        else:
            next_actions = masked(self.critic.head(next_features), next_mask).argmax(dim=1)
        return self.critic_target.head(next_features).gather(1, next_actions[:, None]).squeeze(1)

    def _soft_update(self) -> None:
        c = self.config
        keep = (1.0 - c.tau) if c.target_update == "tau" else c.critic_learning_rate  # paper: beta * old
        with torch.no_grad():
            torch._foreach_lerp_(self._target_parameters, self._critic_parameters, 1.0 - keep)  # keep old + (1-keep) new

    def step(self, episodes_done: int) -> list[dict]:
        """One step of every copy and one update of actor and critic (online, or from replay)."""
        if self.vin:
            return self._vin_replay_step(episodes_done)
        if self.replay:
            return self._replay_step(episodes_done)
        c = self.config
        # the three networks share one input encoding: computed once per batch of observations
        features = self.actor.encode(torch.from_numpy(self.vec.observe()))
        mask = self.vec.action_masks() if c.mask_stays else None
        logits = masked(self.actor.head(features), mask)
        with torch.no_grad():
            actions = self._sample(logits)
        next_obs, reward, terminated, _, finished = self.vec.step(actions)
        action_t = torch.from_numpy(actions)
        with torch.no_grad():
            next_features = self.actor.encode(torch.from_numpy(next_obs))
            next_q = self._bootstrap(next_features, self.vec.next_masks if c.mask_stays else None)
            target = (torch.from_numpy(reward * self.scale).float()
                      + c.gamma * (1.0 - torch.from_numpy(terminated).float()) * next_q)
        q_all = self.critic.head(features)
        q = q_all.gather(1, action_t[:, None]).squeeze(1)
        eta = target - q  # the TD error
        critic_loss = (eta ** 2).mean()

        log_pi = torch.log_softmax(logits, dim=-1)
        pi = log_pi.exp()
        entropy = -(pi * log_pi).sum(dim=1)
        with torch.no_grad():  # the actor's signal is held fixed
            if c.actor_signal == "td":
                signal = eta.detach()  # computed with the graph, above
            else:
                signal = target - (pi * q_all).sum(dim=1)  # target - V(s)
                if c.normalize_signal:
                    signal = (signal - signal.mean()) / (signal.std() + 1e-8)
        actor_loss = -(signal * log_pi.gather(1, action_t[:, None]).squeeze(1)).mean()
        actor_loss = actor_loss - self._entropy_coef(episodes_done) * entropy.mean()
        self._descend(critic_loss, actor_loss)
        self._soft_update()
        return finished

    def _entropy_coef(self, episodes_done: int) -> float:
        """The entropy bonus's weight, annealed linearly from ``entropy_coef`` to ``entropy_coef_end``."""
        c = self.config
        progress = min(1.0, episodes_done / max(1, c.episodes))
        return c.entropy_coef + progress * (c.entropy_coef_end - c.entropy_coef)

    def _descend(self, critic_loss: torch.Tensor, actor_loss: torch.Tensor) -> None:
        """One Adam step of each network on its own loss (clipped to ``max_grad_norm``). One
        backward pass serves both: the critic's loss does not depend on the actor's parameters nor
        the actor's (through its detached signal) on the critic's, so each network gets exactly
        the gradient of its own loss."""
        c = self.config
        self.critic_optimizer.zero_grad()
        self.actor_optimizer.zero_grad()
        (critic_loss + actor_loss).backward()
        for network, optimizer in ((self.critic, self.critic_optimizer), (self.actor, self.actor_optimizer)):
            if c.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(network.parameters(), c.max_grad_norm, foreach=True)
            optimizer.step()

    def _replay_step(self, episodes_done: int) -> list[dict]:
        """One step of every copy (the actor's draws, some replaced by random moves), stored;
        then, once ``learning_starts`` transitions are in, one update of critic and actor on a
        batch drawn from the buffer (see the module docstring)."""
        c = self.config
        obs = self.vec.observe()
        mask = self.vec.action_masks() if c.mask_stays else None
        with torch.no_grad():
            actions = self._sample(masked(self.actor(torch.from_numpy(obs)), mask))
        actions = self.explore(actions, mask, episodes_done)
        next_obs, reward, terminated, _, finished = self.vec.step(actions)
        self.store_step(obs, actions, reward, next_obs, terminated, mask)
        if self.filled < c.learning_starts:
            return finished
        batch = self.sample_batch(with_mask=True)
        batch_mask = batch["mask"] if c.mask_stays else None
        with torch.no_grad():
            next_value = self._bootstrap(self.critic.encode(batch["next_obs"]),
                                         batch["next_mask"] if c.mask_stays else None)
            target = batch["reward"] + c.gamma * (1.0 - batch["terminated"]) * next_value
        features = self.critic.encode(batch["obs"])  # the three networks share one input encoding
        q_all = self.critic.head(features)
        critic_loss = F.smooth_l1_loss(q_all.gather(1, batch["action"][:, None]).squeeze(1), target)
        log_pi = torch.log_softmax(masked(self.actor.head(features), batch_mask), dim=-1)
        pi = log_pi.exp()
        with torch.no_grad():  # the critic's advantages over every allowed move, held fixed
            q = q_all.detach()
            advantage = q - (pi * q).sum(dim=1, keepdim=True)
            if batch_mask is not None:
                advantage = torch.where(torch.from_numpy(batch_mask), advantage, torch.zeros_like(advantage))
        entropy = -(pi * log_pi).sum(dim=1)
        actor_loss = -(pi * advantage).sum(dim=1).mean() - self._entropy_coef(episodes_done) * entropy.mean()
        self._descend(critic_loss, actor_loss)
        self.gradient_steps += 1
        if self.gradient_steps % c.target_update_interval == 0:
            self.critic_target.load_state_dict(self.critic.state_dict())
        return finished

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                **(self.buffer_state() if self.replay else {}), **self.random_state(),
                **({"values": self.values.clone(), "actor_values": self.actor_values.clone()} if self.vin else {})}

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "critic_target", "actor_optimizer", "critic_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        if self.replay:
            self.load_buffer_state(state)
        self.load_random_state(state)
        if self.vin:
            for name in ("values", "actor_values"):
                values = state[name]
                if not (isinstance(values, torch.Tensor) and values.shape == self.values.shape
                        and bool(torch.isfinite(values).all())):
                    raise ValueError(f"{name} must be the value map of this grid, finite")
                setattr(self, name, values.clone().float())


def train(config: ACConfig, run: str | Path, *, resume: bool = False, replace: bool = False,
          progress: bool | None = None, channel_map=None, executor=None) -> dict:
    """Train the double actor-critic into the folder ``run``; returns the greedy policy's evaluation.
    With several ``learners`` (the default of the online critic on one altitude and of the critic
    from replay on a grid larger than :data:`ONLINE_CRITIC_MAX_CELLS`), each trains into
    its own folder under ``run`` on ``executor`` (default: the cores there are) and the run keeps
    the best flight's (:func:`planner.training.train_learners`)."""
    agent = ACAgent(config, channel_map)  # settings left to the map are decided in agent.config
    if agent.config.learners > 1:
        return train_learners("ac", agent.config, run, resume=resume, replace=replace, progress=progress,
                              executor=executor)
    return run_training(agent, agent.config, Path(run), resume=resume, replace=replace, progress=progress)

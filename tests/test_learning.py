"""The learned planners: dynamics, determinism, resume, the paper's formulas, the CLI.

Small maps and few episodes here; the targets on the default scenario are measured by
scripts/bench_learning.py.
"""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from infra.errors import InputError
from planner import ac, ddqn
from planner.env import UavGridEnv
from planner.env_config import EnvConfig
from planner.exact import optimal_path, rollout_policy, value_iteration
from planner.graph import CostWeights
from planner.vector_env import VectorGrid
from raytrace.channelmap import ChannelMap
from sinroute.cli import main

from .conftest import make_channel_map


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    rng = np.random.default_rng(11)
    path = tmp_path_factory.mktemp("maps") / "small.npz"
    make_channel_map(rng.uniform(-100, -60, size=(3, 5, 6))).save(path)
    return str(path)


def _env_config(small_map, **kwargs):
    return EnvConfig(channel_map=small_map, start=(0, 4), goal=(5, 0), **kwargs)


def test_vector_copies_follow_the_environment(small_map):
    env = UavGridEnv(small_map, start=(0, 4), goal=(5, 0))
    vec = VectorGrid(env, 1, 1000)
    reference = UavGridEnv(small_map, start=(0, 4), goal=(5, 0))
    obs, _ = reference.reset()
    rng = np.random.default_rng(0)
    for _ in range(300):
        np.testing.assert_array_equal(vec.observe()[0], obs)
        action = int(rng.integers(4))
        next_obs, reward, terminated, _, finished = vec.step(np.array([action]))
        obs, ref_reward, ref_terminated, _, _ = reference.step(action)
        np.testing.assert_array_equal(next_obs[0], obs)
        assert reward[0] == ref_reward and terminated[0] == ref_terminated
        if ref_terminated:
            assert finished and finished[0]["reached"]
            obs, _ = reference.reset()


@pytest.mark.parametrize("algo, episodes, seeds", [("ac", 4000, (0, 1, 2)), ("ddqn", 1500, (0,))])
def test_agents_learn_a_small_map(tmp_path, traced_map, algo, episodes, seeds):
    """Every seed reaches B, and the median seed flies within one handover's cost of the exact
    optimum (about 6 % of it on this 12-move route). The actor-critic is asked on three seeds:
    which seed of it lands in a detour depends on the float path, hence on the CPU."""
    module, config_cls = (ac, ac.ACConfig) if algo == "ac" else (ddqn, ddqn.DDQNConfig)
    excess = []
    for seed in seeds:
        config = config_cls(env=EnvConfig(channel_map=traced_map, start=(0, 5), goal=(7, 0)), seed=seed,
                            episodes=episodes, episode_steps=40, **({"learners": 1} if algo == "ac" else {}))
        evaluation = module.train(config, tmp_path / f"{algo}{seed}", progress=False)
        metrics = evaluation["metrics"]
        assert metrics["reached"] and metrics["optimality_gap"] >= 0.0, seed
        excess.append(metrics["cost"] - metrics["optimal_cost"])
    assert float(np.median(excess)) <= CostWeights().w_handover_s, excess
    run = tmp_path / f"{algo}{seeds[0]}"
    for name in ("config.json", "metrics.csv", "checkpoint.pt", "policy.pt", "evaluation.json", "learning_curve.png"):
        assert (run / name).is_file(), name
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == episodes and json.loads((run / "evaluation.json").read_text())["ended_by"] == "episodes"
    assert set(rows[0]) >= {"episode", "return", "length", "reached", "handovers", "avg_sinr_db"}


@pytest.mark.parametrize("agent_cls, config_cls", [(ac.ACAgent, ac.ACConfig), (ddqn.DDQNAgent, ddqn.DDQNConfig)])
def test_the_agents_take_exploring_starts_and_reward_scale_from_their_env(small_map, agent_cls, config_cls):
    """The run's exploring starts and reward scale are options of the env it trains on (as an SB3
    user sets them): the copies draw exploring starts at the env's share, the learner scales by
    the env's reward_scale (1 / time of a move by default) and logs the env's unscaled rewards;
    greedy flights start at the env's start whatever its exploring starts."""
    from planner.training import greedy_rollout

    agent = agent_cls(config_cls(env=_env_config(small_map), seed=0, exploring_starts=0.6))
    env = agent.vec.env
    assert env.exploring_starts == agent.vec.exploring_starts == 0.6
    assert env.reward_scale == agent.scale == pytest.approx(env.graph.weights.speed_mps / env.graph.cell_m)
    assert agent_cls(config_cls(env=_env_config(small_map), reward_scale=0.5)).vec.env.reward_scale == 0.5
    starts = []
    for _ in range(400):
        agent.vec._reset_copy(0)
        starts.append(bool(agent.vec.from_start[0]))
    assert 0.3 < 1 - np.mean(starts) < 0.9  # about 60 % exploring
    _, reward, _, _, _ = agent.vec.step(np.zeros(agent.vec.num_envs, dtype=np.int64))
    cells = agent.vec.stepped_cells[0]
    assert np.array_equal(reward, env.rewards[cells, 0])  # unscaled, in the env's units
    always = _env_config(small_map).make(exploring_starts=1.0)
    assert always.reset(seed=0)[1]["cell"] != always.start  # its own resets always explore
    path = greedy_rollout(always, lambda obs, mask: int(np.flatnonzero(mask)[0]), 5)
    assert path[0] == always.start
    with pytest.raises(InputError, match="unknown env option 'start'"):
        _env_config(small_map).make(start=(0, 0))


def test_the_actor_critic_learns_from_replay_on_a_large_grid_of_one_altitude(tmp_path):
    """The critic left to the map is the online one on a grid of one altitude up to
    ONLINE_CRITIC_MAX_CELLS cells and the critic from replay above, with that critic's
    one-altitude defaults, on the larger grid those of LARGE_GRID_DEFAULTS (two learners of 16
    copies); a critic given is kept, and the other settings follow the critic and the grid."""
    from planner.settings import ONLINE_CRITIC_MAX_CELLS

    def defaults(critic, large):  # what the settings left None become on one altitude
        values = {n: v[0] for n, v in ac.CRITIC_DEFAULTS[critic].items()}
        return values | (ac.LARGE_GRID_DEFAULTS.get(critic, {}) if large else {})

    rng = np.random.default_rng(3)
    for ny, nx in ((20, ONLINE_CRITIC_MAX_CELLS // 20), (3, ONLINE_CRITIC_MAX_CELLS // 3 + 1)):
        large = ny * nx > ONLINE_CRITIC_MAX_CELLS
        path = tmp_path / f"{ny}x{nx}.npz"
        make_channel_map(rng.uniform(-100, -60, size=(2, ny, nx))).save(path)
        env = EnvConfig(channel_map=str(path), start=(0, ny - 1), goal=(nx - 1, 0))
        for given, critic in ((None, "replay" if large else "online"), ("online", "online"), ("replay", "replay")):
            config = ac.ACAgent(ac.ACConfig(env=env, seed=0, critic=given)).config
            assert config.critic == critic
            assert {n: getattr(config, n) for n in defaults(critic, large)} == defaults(critic, large)
            assert (config.step_budget > 0) == (critic == "online")  # the online critic's budget
        assert ac.ACAgent(ac.ACConfig(env=env, seed=0)).config.learners == 2
    # on a smaller grid the critic from replay keeps the double DQN's schedule and one learner
    assert all(defaults("replay", False)[n] == v[0] for n, v in ddqn.MAP_DEFAULTS.items())
    assert (defaults("replay", False)["num_envs"], defaults("replay", False)["learners"]) == (8, 1)
    assert defaults("replay", True) != defaults("replay", False)
    assert ac.ACAgent(ac.ACConfig(env=env, seed=0, critic="replay", num_envs=4)).config.num_envs == 4


@pytest.mark.parametrize("module, agent_cls, config_cls",
                         [(ac, ac.ACAgent, ac.ACConfig), (ddqn, ddqn.DDQNAgent, ddqn.DDQNConfig)])
def test_settings_left_to_the_map_follow_its_layers(tmp_path, small_map, module, agent_cls, config_cls):
    """Settings left None become MAP_DEFAULTS' one-altitude value on a single layer and its layered
    value on a map of several altitudes (the curriculum reaching the vector of copies); a value
    given is kept; config.json records what they became, and a run read back resolves the same."""
    from planner.run_files import read_run_config

    layered_path = tmp_path / "layered.npz"
    altitudes = np.array([30.0, 60.0, 90.0])
    make_channel_map(np.random.default_rng(5).uniform(-100, -60, size=(2, 3, 4, 5)), z_m=altitudes,
                     altitude_m=altitudes).save(layered_path)
    layered_env = EnvConfig(channel_map=str(layered_path), start=(0, 3, 2), goal=(4, 0, 2))

    def expected(layered):  # the actor-critic's other defaults follow the critic the map chose
        chosen = {n: v[layered] for n, v in module.MAP_DEFAULTS.items()}
        if module is ac:
            chosen.update({n: v[layered] for n, v in ac.CRITIC_DEFAULTS[chosen["critic"]].items()})
        return chosen

    names = sorted(expected(1))
    assert all(getattr(config_cls(), name) is None for name in names)
    for env, layered in ((_env_config(small_map), 0), (layered_env, 1)):
        agent = agent_cls(config_cls(env=env, seed=0))
        assert {n: getattr(agent.config, n) for n in expected(layered)} == expected(layered)
        assert set(names) - set(expected(layered)) <= {"exploration_fraction"}  # the online critic has no epsilon
        assert all(getattr(agent.config, n) is None for n in set(names) - set(expected(layered)))
        assert agent.vec.curriculum == agent.config.curriculum
        assert agent.vec.num_envs == agent.config.num_envs
        assert agent.vec.env.exploring_starts == agent.config.exploring_starts
    assert expected(1)["curriculum"] > 0 and expected(1)["episodes"] > 0
    given = agent_cls(config_cls(env=layered_env, seed=0, episodes=7, curriculum=0.25))
    assert (given.config.episodes, given.config.curriculum, given.vec.curriculum) == (7, 0.25, 0.25)
    run = tmp_path / "run"
    module.train(config_cls(env=layered_env, seed=0, episodes=3, episode_steps=5, eval_every=1), run, progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["episodes"] == 3 and all(saved[n] == v for n, v in expected(1).items() if n != "episodes")
    _, read_back = read_run_config(run, {module.__name__.split(".")[-1]: config_cls})
    assert agent_cls(read_back).config == read_back
    with pytest.raises(InputError, match="episodes"):
        config_cls(episodes=0)


@pytest.mark.parametrize("agent_cls, config_cls", [(ac.ACAgent, ac.ACConfig), (ddqn.DDQNAgent, ddqn.DDQNConfig)])
def test_the_agents_take_the_fourier_encoding_from_the_env(small_map, agent_cls, config_cls):
    """The agents' ``fourier`` setting becomes the env's observation (recorded in the config):
    the networks have no encoding layer of their own and see exactly the env's observations."""
    from planner.fourier import FourierFeatures

    agent = agent_cls(config_cls(env=_env_config(small_map), seed=0, fourier=3))
    env = agent.config.env
    assert (env.observation, env.fourier_frequencies) == ("fourier", 3)
    assert agent.obs_dim == 2 * (1 + 2 * 3)
    networks = [agent.actor, agent.critic] if agent_cls is ac.ACAgent else [agent.q, agent.q_target]
    assert not any(isinstance(layer, FourierFeatures) for n in networks for layer in n)
    single = env.make()
    obs, _ = single.reset(seed=0)
    np.testing.assert_array_equal(agent.vec.obs_table[single.graph.index(*env.start)], obs)
    # the env's encoding is, to the bit, the layer the networks had in front before
    raw = np.array([[0.25, 0.6], [1.0, 0.0]], dtype=np.float32)
    assert np.array_equal(single.encode(raw), FourierFeatures(3)(torch.from_numpy(raw)).numpy())
    k = np.arange(1, 4)
    np.testing.assert_allclose(single.encode(raw)[0], np.r_[0.25, 0.6, np.sin(0.25 * k * np.pi), np.cos(0.25 * k * np.pi),
                                                             np.sin(0.6 * k * np.pi), np.cos(0.6 * k * np.pi)], atol=1e-6)
    # no encoding: the paper's (x, y) as the env gives it
    plain = agent_cls(config_cls(env=_env_config(small_map), seed=0, fourier=0))
    assert plain.config.env.observation == "xy" and plain.obs_dim == 2
    with pytest.raises(InputError, match="fourier_frequencies"):
        agent_cls(config_cls(env=_env_config(small_map, observation="fourier", fourier_frequencies=5), fourier=3))


def test_a_policy_that_does_not_record_its_map_is_refused(tmp_path, small_map):
    """Policies of the formats before 8 do not say which map they were trained on, so nothing
    could stop them planning on another: they are refused with the format and what to do."""
    from dataclasses import asdict

    from planner.networks import mlp
    from planner.run_files import load_policy

    network = mlp(2, 4, (16,))
    run = tmp_path / "old"
    run.mkdir()
    for old_format in (3, 7):
        torch.save({"run_format": old_format, "algo": "ddqn", "env": asdict(_env_config(small_map)), "obs_dim": 2,
                    "num_actions": 4, "hidden": [16], "fourier": 0, "state_dict": network.state_dict()},
                   run / "policy.pt")
        with pytest.raises(InputError, match=f"run format {old_format}; this sinroute reads format 8 .train again"):
            load_policy(run)


@pytest.mark.parametrize("module, config_cls, agent_cls, extra", [
    (ac, ac.ACConfig, ac.ACAgent, {"learners": 1}),
    (ac, ac.ACConfig, ac.ACAgent, {"critic": "replay", "learning_starts": 200, "learners": 1}),
    (ddqn, ddqn.DDQNConfig, ddqn.DDQNAgent, {"learning_starts": 200}),
    (ddqn, ddqn.DDQNConfig, ddqn.DDQNAgent, {"learning_starts": 200, "network": "vin", "target_update_interval": 20}),
    (ac, ac.ACConfig, ac.ACAgent, {"learning_starts": 200, "network": "vin", "target_update_interval": 20})],
    ids=["ac", "ac-replay", "ddqn", "ddqn-vin", "ac-vin"])
def test_same_seed_same_run_and_resume_continues_exactly(tmp_path, small_map, monkeypatch, module, config_cls, agent_cls,
                                                         extra):
    """Two runs of one seed are the same to the bit, and so is a run interrupted and resumed
    (the replay critic's buffer and step count travel in the checkpoint)."""
    config = config_cls(env=_env_config(small_map), seed=3, episodes=80, episode_steps=40, checkpoint_every=30,
                        eval_every=20, **extra)
    module.train(config, tmp_path / "a", progress=False)
    module.train(config, tmp_path / "b", progress=False)
    reference = (tmp_path / "a" / "metrics.csv").read_text()
    assert (tmp_path / "b" / "metrics.csv").read_text() == reference

    step = agent_cls.step

    def interrupted(self, episodes_done):
        if episodes_done >= 45:
            raise KeyboardInterrupt
        return step(self, episodes_done)

    monkeypatch.setattr(agent_cls, "step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        module.train(config, tmp_path / "c", progress=False)
    monkeypatch.setattr(agent_cls, "step", step)
    module.train(config, tmp_path / "c", resume=True, progress=False)
    assert (tmp_path / "c" / "metrics.csv").read_text() == reference
    a = json.loads((tmp_path / "a" / "evaluation.json").read_text())
    c = json.loads((tmp_path / "c" / "evaluation.json").read_text())
    assert a["path"] == c["path"] and a["greedy_flights"] == c["greedy_flights"]
    assert len(a["greedy_flights"]) >= 4 and a["policy_episode"] == c["policy_episode"]
    policies = [torch.load(tmp_path / r / "policy.pt", weights_only=True)["state_dict"] for r in ("a", "c")]
    assert all(torch.equal(policies[0][k], policies[1][k]) for k in policies[0])


def _check_flight_episodes(episodes, every, total, num_envs):
    """A greedy flight after the step that crosses each multiple of ``every`` (a step finishes
    at most ``num_envs`` episodes; ``total`` lies more than that beyond the last multiple), and
    one at the end."""
    multiples = list(range(every, total, every))
    assert len(episodes) == len(multiples) + 1 and episodes[-1] == total
    assert all(m <= e < m + num_envs for m, e in zip(multiples, episodes))


def test_the_saved_policy_is_the_greedy_flight_of_highest_return(tmp_path, small_map, monkeypatch):
    """Every eval_every episodes and at the end the greedy policy flies from A; policy.pt holds
    the network of the flight of highest return among those that reach the goal, later flights
    winning ties. Flights and returns are scripted here, so the choice is known; the network
    saved is the one that flew then."""
    from planner import training
    from planner.run_files import POLICY_FORMATS, safe_torch_load

    returns = [-5.0, -1.0, -3.0, -2.0, -9.0, -7.0]
    reaches = [True, False, True, True, True, False]  # the best: -2 at the fourth flight (-1 misses B)
    networks, agents = [], []
    real_rollout = training.greedy_rollout

    def scripted_rollout(env, act, max_steps, loop_guard=True):
        path = real_rollout(env, act, max_steps, loop_guard=loop_guard)
        if len(networks) < len(returns):  # the flights during training; the evaluations after are real
            networks.append({k: v.clone() for k, v in agents[0].actor.state_dict().items()})
            k = len(networks) - 1
            path = [env.start, env.goal] if reaches[k] else [env.start]
        return path

    def scripted_return(env, path):
        return returns[len(networks) - 1]

    real_init = ac.ACAgent.__init__

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        agents.append(self)

    monkeypatch.setattr(ac.ACAgent, "__init__", init)
    monkeypatch.setattr(training, "greedy_rollout", scripted_rollout)
    monkeypatch.setattr(training, "greedy_return", scripted_return)
    config = ac.ACConfig(env=_env_config(small_map), seed=2, episodes=120, episode_steps=40, eval_every=20, learners=1)
    evaluation = ac.train(config, tmp_path / "run", progress=False)
    flights = evaluation["greedy_flights"]
    episodes = [f["episode"] for f in flights]
    _check_flight_episodes(episodes, 20, 120, agents[0].config.num_envs)  # None in config: from the map
    assert [f["return"] for f in flights] == returns and [f["reached"] for f in flights] == reaches
    assert evaluation["policy_episode"] == episodes[3] and evaluation["last_policy"]["episode"] == 120
    saved = safe_torch_load(tmp_path / "run" / "policy.pt", "policy", POLICY_FORMATS)["state_dict"]
    assert all(torch.equal(saved[k], networks[3][k]) for k in saved)  # the fourth flight's network
    assert not all(torch.equal(saved[k], networks[5][k]) for k in saved)  # not the last one
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 0


def test_select_policy_last_keeps_the_last_network(tmp_path, small_map):
    from planner.training import greedy_return

    config = ac.ACConfig(env=_env_config(small_map), seed=2, episodes=75, episode_steps=40, eval_every=25,
                         select_policy="last", learners=1)
    evaluation = ac.train(config, tmp_path / "run", progress=False)
    flights = evaluation["greedy_flights"]
    _check_flight_episodes([f["episode"] for f in flights], 25, 75,
                           json.loads((tmp_path / "run" / "config.json").read_text())["num_envs"])
    assert evaluation["policy_episode"] == 75
    env = UavGridEnv(small_map, start=(0, 4), goal=(5, 0))
    assert greedy_return(env, [tuple(c) for c in evaluation["path"]]) == pytest.approx(flights[-1]["return"])
    assert evaluation["last_policy"]["same_path"]
    with pytest.raises(InputError, match="select_policy"):
        ddqn.DDQNConfig(env=_env_config(small_map), select_policy="first")


@pytest.mark.parametrize("config, keep", [(ac.ACConfig.paper, 0.003), (ac.ACConfig, 0.95)])
def test_soft_update(small_map, config, keep):
    # paper: theta' <- beta theta' + (1 - beta) theta, beta = the critic's learning rate 0.003;
    # default: theta' <- (1 - tau) theta' + tau theta, tau = 0.05
    agent = ac.ACAgent(config(env=_env_config(small_map)))
    if config is ac.ACConfig.paper:
        assert agent.config.gamma == 0.96 and agent.config.actor_signal == "td"
    old = [p.detach().clone() for p in agent.critic_target.parameters()]
    with torch.no_grad():
        for p in agent.critic.parameters():
            p.add_(1.0)
    agent._soft_update()
    for target, before, online in zip(agent.critic_target.parameters(), old, agent.critic.parameters()):
        torch.testing.assert_close(target, keep * before + (1 - keep) * online)


@pytest.mark.parametrize("bootstrap", ["policy", "greedy"])
def test_actor_critic_bootstrap(small_map, bootstrap):
    """The critic's target at s': the target critic at a' drawn from the actor (the paper's), or
    at the online critic's best allowed move (the default, the double-Q estimate)."""
    agent = ac.ACAgent(ac.ACConfig(env=_env_config(small_map), bootstrap=bootstrap))
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.mul_(2.0)  # make the two critics differ
        x = torch.from_numpy(agent.vec.obs_table[:8])
        mask = agent.vec.valid[:8]
        agent.rng = np.random.default_rng(5)
        got = agent._bootstrap(x, mask)
        if bootstrap == "greedy":
            q = agent.critic(x).masked_fill(~torch.from_numpy(mask), -torch.inf)
            chosen = q.argmax(1)
            assert all(mask[i, a] for i, a in enumerate(chosen.tolist()))
        else:
            agent.rng = np.random.default_rng(5)
            chosen = torch.from_numpy(agent._sample(agent.actor(x).masked_fill(~torch.from_numpy(mask), -torch.inf)))
        assert torch.equal(got, agent.critic_target(x).gather(1, chosen[:, None]).squeeze(1))
    assert ac.ACConfig.paper().bootstrap == "policy" and ac.ACConfig().bootstrap is None  # None: from the map
    assert ac.ACAgent(ac.ACConfig(env=_env_config(small_map))).config.bootstrap == "greedy"  # one altitude


def test_double_q_target_uses_online_choice_and_target_score(small_map):
    agent = ddqn.DDQNAgent(ddqn.DDQNConfig(env=_env_config(small_map), batch_size=4, learning_starts=1))
    cells = np.arange(4)  # on a VectorGrid the buffer keeps cells: their observations are obs_table rows
    assert agent.by_cell and agent.buffer["obs"].shape == (agent.config.buffer_size,)
    obs = agent.vec.obs_table[cells]
    agent._store(cells, np.zeros(4, dtype=np.int64), -np.ones(4), cells, np.zeros(4), np.ones((4, 4), bool))
    with torch.no_grad():
        for p in agent.q_target.parameters():
            p.mul_(2.0)  # make the two networks differ
        x = torch.from_numpy(obs)
        expected = -1 + 0.99 * agent.q_target(x).gather(1, agent.q(x).argmax(1, keepdim=True)).squeeze(1)
    captured = {}
    original = torch.nn.functional.smooth_l1_loss

    def spy(value, target):
        captured["target"] = target
        return original(value, target)

    ddqn.F.smooth_l1_loss = spy
    try:
        agent.rng = np.random.default_rng(0)
        index = np.random.default_rng(0).integers(0, agent.filled, size=4)
        agent._update()
    finally:
        ddqn.F.smooth_l1_loss = original
    torch.testing.assert_close(captured["target"], expected[index])


def test_the_replay_critic_takes_the_double_q_target_and_the_actor_follows_its_advantages(small_map, monkeypatch):
    """critic="replay": the moves flown are stored (allowed ones only), the critic's target is the
    double-Q estimate on a batch from the buffer, and the actor, updated on the batch's states
    towards the critic's advantages over every move, comes to choose the critic's best move there."""
    with pytest.raises(InputError, match="actor_signal"):
        ac.ACConfig(critic="replay", actor_signal="td")
    with pytest.raises(InputError, match="target_update"):
        ac.ACConfig(critic="replay", target_update="paper")
    assert ac.ACConfig.paper().critic == "online"
    config = ac.ACConfig(env=_env_config(small_map), seed=0, critic="replay", batch_size=32, learning_starts=32,
                         critic_learning_rate=1e-9, actor_learning_rate=0.01, entropy_coef=0.0, entropy_coef_end=0.0,
                         episodes=1000, num_envs=8)
    agent = ac.ACAgent(config)
    assert agent.replay and agent.by_cell and agent.config.bootstrap == "greedy"
    with torch.no_grad():
        agent.critic[-1].weight.mul_(50.0)  # advantages of a few units, as the scaled rewards give
        agent.critic_target.load_state_dict(agent.critic.state_dict())
        for p in agent.critic_target.parameters():
            p.mul_(1.5)  # make the two critics differ
    captured = {}
    sample = agent.sample_batch

    def recording(**kwargs):
        captured["batch"] = sample(**kwargs)
        return captured["batch"]

    original = torch.nn.functional.smooth_l1_loss

    def spy(value, target):
        b = captured["batch"]
        with torch.no_grad():
            choice = agent.critic(b["next_obs"]).masked_fill(~torch.from_numpy(b["next_mask"]), -torch.inf).argmax(1)
            best = agent.critic_target(b["next_obs"]).gather(1, choice[:, None]).squeeze(1)
            captured["expected"] = b["reward"] + 0.99 * (1.0 - b["terminated"]) * best
        captured["target"] = target
        return original(value, target)

    monkeypatch.setattr(agent, "sample_batch", recording)
    monkeypatch.setattr(ac.F, "smooth_l1_loss", spy)
    for _ in range(4):  # 8 copies: 32 transitions, then the first update
        agent.step(0)
    assert agent.filled == 32 and agent.gradient_steps == 1
    torch.testing.assert_close(captured["target"], captured["expected"])
    filled = slice(0, agent.filled)
    assert agent.vec.valid[agent.buffer["obs"][filled], agent.buffer["action"][filled]].all()
    for _ in range(400):
        agent.step(0)
    assert agent.gradient_steps == 401
    states = np.unique(agent.buffer["obs"][: agent.filled])
    with torch.no_grad():
        x = torch.from_numpy(agent.vec.obs_table[states])
        allowed = torch.from_numpy(agent.vec.valid[states])
        q = agent.critic(x).masked_fill(~allowed, -torch.inf)
        pi = agent.actor(x).masked_fill(~allowed, -torch.inf)
        top2 = q.topk(2, dim=1).values
        clear = (top2[:, 0] - top2[:, 1]) > 0.5  # states where one move is clearly best
    assert clear.sum() >= 5
    assert (pi.argmax(1) == q.argmax(1))[clear].float().mean() >= 0.9


def test_value_iteration_shows_what_the_papers_reward_asks_for(small_map, tmp_path):
    from maps.procedural import procedural_city
    from raytrace.scenario import default_scenario
    from raytrace.tracer import trace

    channels = tmp_path / "default.npz"
    trace(procedural_city("pisa-like", seed=0), default_scenario(), progress=False).save(channels)
    circling = EnvConfig(channel_map=str(channels), reward="paper").make()
    _, _, policy = value_iteration(circling, gamma=0.96)
    path = rollout_policy(circling, policy, 200)
    assert path[-1] != circling.goal and len(path) == 201  # no goal bonus: it never lands at B
    assert len(set(path[-20:])) < 20  # ... and circles
    with_bonus = EnvConfig(channel_map=str(channels), reward="paper", goal_bonus=100.0).make()
    _, _, policy = value_iteration(with_bonus, gamma=0.96)
    assert rollout_policy(with_bonus, policy, 200)[-1] == with_bonus.goal


def test_value_iteration_on_the_cost_reward_is_dijkstra(small_map):
    env = _env_config(small_map).make()
    _, _, policy = value_iteration(env, gamma=1.0)
    path = rollout_policy(env, policy, 100)
    best = optimal_path(env.graph, env.start, env.goal)
    cost = env.graph.path_cost_s
    assert cost([env.graph.index(*c) for c in path]) == pytest.approx(cost([env.graph.index(*c) for c in best]))


def test_train_plan_policy_and_resume_from_the_cli(tmp_path, small_map, capsys):
    run = tmp_path / "run"
    code = main(["train", small_map, "--algo", "ddqn", "--start", "0,4", "--goal", "5,0", "--episodes", "40",
                 "--seed", "1", "--out", str(run)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 40 and summary["algo"] == "ddqn"
    code = main(["train", "--resume", str(run), "--episodes", "60"])
    assert code == 0 and json.loads(capsys.readouterr().out)["episodes"] == 60
    assert len((run / "metrics.csv").read_text().splitlines()) == 61
    plan_json = tmp_path / "plan.json"
    code = main(["plan", small_map, "--method", "policy", "--policy", str(run), "--json", str(plan_json)])
    assert code == 0
    plan = json.loads(plan_json.read_text())
    assert plan["method"] == "policy:ddqn" and plan["start"] == [0, 4] and plan["goal"] == [5, 0]
    assert "optimality_gap" in plan["metrics"] and "reached" in plan["metrics"]
    if plan["metrics"]["reached"]:
        assert plan["metrics"]["optimality_gap"] >= -1e-9


def test_plan_vi_from_the_cli(small_map, capsys):
    code = main(["plan", small_map, "--method", "vi", "--reward", "cost", "--gamma", "1.0", "--start", "0,4",
                 "--goal", "5,0"])
    plan = json.loads(capsys.readouterr().out)
    assert code == 0 and plan["metrics"]["reached"] and plan["metrics"]["optimality_gap"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train", "--algo", "ac"], "give CHANNELS and --out RUN"),
        (["train", "--resume", "/nonexistent/run"], "not a training run"),
        (["plan", "{map}", "--method", "policy"], "--method policy needs --policy RUN"),
        (["plan", "{map}", "--method", "policy", "--policy", "/nonexistent/run"], "no such run folder"),
        (["train", "{map}", "--start", "9,9", "--out", "{tmp}/r"], "--start: 9,9 is outside the grid"),
        (["train", "{map}", "--network", "vin", "--preset", "paper", "--out", "{tmp}/r"], "--network: the paper's"),
        (["train", "{map}", "--algo", "ac", "--network", "vin", "--critic", "online", "--out", "{tmp}/r"],
         "learns from replay"),
        (["train", "--resume", "{tmp}", "--network", "vin"], "--resume continues a run"),
    ],
)
def test_learning_cli_errors(tmp_path, small_map, capsys, argv, needle):
    argv = [a.replace("{map}", small_map).replace("{tmp}", str(tmp_path)) for a in argv]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0]
    assert not (tmp_path / "r").exists()


def test_fused_adam_takes_torchs_fused_adam_steps_to_the_bit():
    """FusedAdam calls torch's fused kernel itself once the state exists: parameters and state
    equal torch.optim.Adam(fused=True)'s to the bit, through a state saved and loaded midway."""
    from planner.networks import FusedAdam, mlp

    torch.manual_seed(0)
    ours, theirs = mlp(6, 4, (16, 16)), mlp(6, 4, (16, 16))
    theirs.load_state_dict(ours.state_dict())
    fast, reference = FusedAdam(ours.parameters(), lr=3e-3), torch.optim.Adam(theirs.parameters(), lr=3e-3, fused=True)
    x = torch.randn(32, 6)
    for step in range(12):
        for network, optimizer in ((ours, fast), (theirs, reference)):
            optimizer.zero_grad()
            ((network(x) - step) ** 2).mean().backward()
            optimizer.step()
        if step == 5:  # a checkpoint's round trip, into a fresh optimizer as a resume does
            import io

            buffer = io.BytesIO()
            torch.save(fast.state_dict(), buffer)
            buffer.seek(0)
            fast = FusedAdam(ours.parameters(), lr=1.0)  # the loaded state's lr (3e-3) must win
            fast.load_state_dict(torch.load(buffer, weights_only=True))
    assert all(p.grad is not None for p in ours.parameters())
    fast.zero_grad()
    assert all(p.grad is None for p in ours.parameters())
    for a, b in zip(ours.parameters(), theirs.parameters()):
        assert torch.equal(a, b)
    mine, torchs = fast.state_dict()["state"], reference.state_dict()["state"]
    for key in mine:
        assert all(torch.equal(mine[key][k], torchs[key][k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    assert float(mine[0]["step"]) == 12.0


def test_the_networks_follow_replaced_parameters():
    """MLP.head looks its layers' weights up once; a conversion or an assigning load replaces
    them, and the network then computes with the new ones."""
    from planner.networks import mlp

    torch.manual_seed(1)
    network, other = mlp(3, 2, (8,)), mlp(3, 2, (8,))
    x = torch.randn(5, 3)
    network(x)  # the weights are looked up
    network.load_state_dict(other.state_dict(), assign=True)
    assert torch.equal(network(x), other(x))
    parent, third = torch.nn.ModuleDict({"net": network}), mlp(3, 2, (8,))
    parent.load_state_dict({f"net.{k}": v for k, v in third.state_dict().items()}, assign=True)  # a recursive load
    assert torch.equal(network(x), third(x))
    assert network.double()(x.double()).dtype == torch.float64


def test_several_learners_keep_the_best_flight_and_resume_exactly(tmp_path, small_map, monkeypatch):
    """A run of two learners trains learner 0 exactly as a run of one learner with the run's
    seed, learner 1 from an independent seed; the run's policy.pt is the saved policy of the
    learner whose flight reached B with the higher return (the optimum is not looked at); a
    run interrupted in its second learner and resumed is the uninterrupted run."""
    from infra.executor import Executor
    from planner.training import learner_seed, learners_return

    config = ac.ACConfig(env=_env_config(small_map), seed=3, episodes=80, episode_steps=40, checkpoint_every=30,
                         eval_every=20, learners=2)
    assert ac.ACAgent(ac.ACConfig(env=_env_config(small_map))).config.learners == 2  # the map's default here
    seeds = [learner_seed(3, k) for k in range(3)]
    assert seeds[0] == 3 and len(set(seeds)) == 3 and seeds == [learner_seed(3, k) for k in range(3)]
    run = tmp_path / "run"
    evaluation = ac.train(config, run, progress=False, executor=Executor("serial"))
    ac.train(replace(config, learners=1), tmp_path / "one", progress=False)
    learners = [run / "learners" / str(k) for k in range(2)]
    assert (learners[0] / "metrics.csv").read_text() == (tmp_path / "one" / "metrics.csv").read_text()
    assert (learners[1] / "metrics.csv").read_text() != (tmp_path / "one" / "metrics.csv").read_text()
    own = [json.loads((folder / "evaluation.json").read_text()) for folder in learners]
    assert [e["seed"] for e in own] == seeds[:2]
    ranks = [learners_return(e) for e in own]
    chosen = max(range(2), key=lambda k: (*ranks[k], -k))
    assert evaluation["learner"] == chosen and evaluation["path"] == own[chosen]["path"]
    assert [(r["seed"], r["reached"], r["return"]) for r in evaluation["learners"]] == \
        [(s, *rank) for s, rank in zip(seeds, ranks)]
    for name in ("policy.pt", "metrics.csv"):
        assert (run / name).read_bytes() == (learners[chosen] / name).read_bytes()
    saved = json.loads((run / "config.json").read_text())
    assert saved["learners"] == 2 and saved["seed"] == 3
    assert json.loads((learners[1] / "config.json").read_text())["seed"] == seeds[1]
    assert (run / "learning_curve.png").stat().st_size > 0
    assert json.loads((run / "evaluation.json").read_text())["learner"] == chosen

    step = ac.ACAgent.step

    def interrupted(self, episodes_done):
        if self.config.seed == seeds[1] and episodes_done >= 45:
            raise KeyboardInterrupt
        return step(self, episodes_done)

    monkeypatch.setattr(ac.ACAgent, "step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ac.train(config, tmp_path / "c", progress=False, executor=Executor("serial"))
    monkeypatch.setattr(ac.ACAgent, "step", step)
    resumed = ac.train(config, tmp_path / "c", resume=True, progress=False, executor=Executor("serial"))
    for k in range(2):
        assert (tmp_path / "c" / "learners" / str(k) / "metrics.csv").read_text() == \
            (learners[k] / "metrics.csv").read_text()
    assert resumed["learner"] == chosen and resumed["path"] == evaluation["path"]
    # replaced by a run of one learner: the learners' folders go with the run they belonged to
    ac.train(replace(config, learners=1), run, replace=True, progress=False)
    assert not (run / "learners").exists()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (run / "learners").symlink_to(elsewhere)  # never written through
    with pytest.raises(InputError, match="learners is not a folder this run wrote"):
        ac.train(config, run, replace=True, progress=False, executor=Executor("serial"))
    assert not any(elsewhere.iterdir())


def test_several_learners_from_the_cli_on_the_cores(tmp_path, small_map, capsys):
    """``sinroute train --learners 2`` runs its learners in local processes and plans with the one kept."""
    run = tmp_path / "run"
    code = main(["train", small_map, "--start", "0,4", "--goal", "5,0", "--episodes", "60", "--learners", "2",
                 "--out", str(run)])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["learner"] in (0, 1) and [r["learner"] for r in summary["learners"]] == [0, 1]
    assert all(r["episodes"] == 60 for r in summary["learners"])  # the episodes given, in full
    code = main(["plan", small_map, "--method", "policy", "--policy", str(run), "--json", "-"])
    assert code == 0 and json.loads(capsys.readouterr().out)["method"] == "policy:ac"


def test_the_step_budget_ends_a_run_and_grows_with_its_episodes(tmp_path, small_map):
    """With the online critic on one altitude and the map's episodes, the map sets a budget of
    steps per episode (twice the mean fewest moves to B from the open cells; none when the
    episodes are given); the run ends at the step of the copies that reaches budget x episodes
    steps, says so, and a resume with more episodes has more budget."""
    from planner.env_config import auto_step_budget, moves_to_goal

    agent = ac.ACAgent(ac.ACConfig(env=_env_config(small_map), learners=1))
    env = agent.vec.env
    moves = moves_to_goal(env)[env.open_cells]
    assert agent.config.step_budget == pytest.approx(2.0 * moves[np.isfinite(moves)].mean(), abs=1e-3)
    assert agent.config.step_budget == auto_step_budget(env) > 0
    assert ac.ACAgent(ac.ACConfig(env=_env_config(small_map), critic="replay")).config.step_budget == 0.0
    assert ac.ACAgent(ac.ACConfig.paper(env=_env_config(small_map))).config.step_budget == 0.0
    assert ac.ACAgent(ac.ACConfig(env=_env_config(small_map), episodes=50)).config.step_budget == 0.0
    config = ac.ACConfig(env=_env_config(small_map), seed=1, episodes=2000, episode_steps=40, learners=1,
                         step_budget=3.0)
    run = tmp_path / "run"
    evaluation = ac.train(config, run, progress=False)
    copies = agent.config.num_envs
    assert evaluation["ended_by"] == "step budget" and evaluation["episodes"] < 2000
    assert 3.0 * 2000 <= evaluation["env_steps"] < 3.0 * 2000 + copies
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert len(rows) == evaluation["episodes"] and evaluation["greedy_flights"][-1]["episode"] == len(rows)
    resumed = ac.train(replace(config, episodes=3000), run, resume=True, progress=False)
    assert 3.0 * 3000 <= resumed["env_steps"] < 3.0 * 3000 + copies and resumed["episodes"] > evaluation["episodes"]
    with pytest.raises(InputError, match="step_budget"):
        ac.ACConfig(step_budget=-1.0)


def test_a_policy_plans_only_on_the_grid_it_was_trained_on(tmp_path, capsys):
    """plan, compare and train --resume refuse a map of another grid or other stations with one
    line naming both; a map of the same grid with other channels plans, and the plan says so."""
    rng = np.random.default_rng(5)
    trained = tmp_path / "trained.npz"
    make_channel_map(rng.uniform(-100, -60, size=(3, 5, 6))).save(trained)
    run = tmp_path / "run"
    assert main(["train", str(trained), "--algo", "ddqn", "--start", "0,4", "--goal", "5,0", "--episodes", "30",
                 "--out", str(run)]) == 0
    capsys.readouterr()
    others = {"grid": make_channel_map(rng.uniform(-100, -60, size=(3, 20, 20))),
              "cells": make_channel_map(rng.uniform(-100, -60, size=(3, 5, 6)), cell_m=25.0),
              "stations": make_channel_map(rng.uniform(-100, -60, size=(4, 5, 6))),
              "layers": make_channel_map(rng.uniform(-100, -60, size=(3, 2, 5, 6)), altitude_m=[60.0, 90.0])}
    for name, other in others.items():
        path = other.save(tmp_path / f"{name}.npz")
        for argv in (["plan", path, "--method", "policy", "--policy", run, "--start", "0,4", "--goal", "5,0"],
                     ["compare", path, path, "--policy", run, "--out", tmp_path / f"cmp_{name}"]):
            code = main([str(a) for a in argv])
            line = capsys.readouterr().err.strip()
            assert code == 2 and len(line.splitlines()) == 1, (name, line)
            assert f"{run}: trained on 6 x 5 cells of 50 m" in line and "trained.npz" in line, line
            if argv[0] == "plan":
                assert str(path) in line, line
        assert not (tmp_path / f"cmp_{name}").exists()
    same_grid = make_channel_map(rng.uniform(-100, -60, size=(3, 5, 6))).save(tmp_path / "same_grid.npz")
    code = main(["plan", str(same_grid), "--method", "policy", "--policy", str(run)])
    plan = json.loads(capsys.readouterr().out)
    assert code == 0 and plan["provenance"]["policy_map_unchanged"] is False
    assert plan["provenance"]["policy_trained_on"] == str(trained.resolve())
    # the run's map replaced: by another grid, or by other channels on the same grid
    for replacement, why in ((others["grid"], "trained on 6 x 5 cells"), (others["stations"], "3 stations"),
                             (make_channel_map(rng.uniform(-100, -60, size=(3, 5, 6))), "changed since the run started")):
        replacement.save(trained)
        code = main(["train", "--resume", str(run), "--episodes", "40"])
        line = capsys.readouterr().err.strip()
        assert code == 2 and len(line.splitlines()) == 1 and why in line, line


def test_a_single_goal_policy_is_refused_for_other_goals_and_every_k_coarsens(tmp_path, capsys):
    """A policy that does not see its goal flies only to the goal it was trained for: plan and
    compare refuse other goals in one line; train --every K trains on its own coarser copy."""
    rng = np.random.default_rng(9)
    channels = make_channel_map(rng.uniform(-100, -60, size=(3, 10, 12))).save(tmp_path / "m.npz")
    run = tmp_path / "run"
    assert main(["train", str(channels), "--algo", "ddqn", "--every", "2", "--start", "0,4", "--goal", "5,0",
                 "--episodes", "20", "--out", str(run)]) == 0
    capsys.readouterr()
    coarse = ChannelMap.load(run / "channels.npz")
    assert (coarse.nx, coarse.ny, coarse.cell_m) == (6, 5, 100.0) and coarse.meta["subsampled"]["step"] == 2
    config = json.loads((run / "config.json").read_text())
    assert config["env"]["channel_map"] == str((run / "channels.npz").resolve())
    code = main(["plan", str(run / "channels.npz"), "--method", "policy", "--policy", str(run), "--goal", "2,2"])
    line = capsys.readouterr().err.strip()
    assert code == 2 and "trained to fly to (5, 0) and does not see its goal" in line and len(line.splitlines()) == 1
    code = main(["compare", str(run / "channels.npz"), str(run / "channels.npz"), "--policy", str(run),
                 "--random-pairs", "3", "--out", str(tmp_path / "cmp")])
    line = capsys.readouterr().err.strip()
    assert code == 2 and "does not see its goal" in line and not (tmp_path / "cmp").exists()
    assert main(["compare", str(run / "channels.npz"), str(run / "channels.npz"), "--policy", str(run),
                 "--start", "0,4", "--goal", "5,0", "--out", str(tmp_path / "cmp")]) == 0

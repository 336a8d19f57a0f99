"""The goal-conditioned planner: its batched environment and hindsight relabelling follow
UavGridEnv; a short run on a small map learns unseen pairs. The measurement on the default
cities is scripts/bench_generalisation.py."""

import numpy as np
import pytest

from planner.env import UavGridEnv
from planner.generalise import (GeneraliseConfig, HindsightDDQN, TaskGrid, evaluate_pairs, held_out_pairs,
                                is_held_out, train_goal_conditioned)
from planner.ddqn import DDQNConfig
from planner.learning import EnvConfig
from raytrace.channelmap import ChannelMap


def _envs(path, **flags):
    return [UavGridEnv(path, include_goal=True, sinr_patch=1, include_serving=True, **flags)]


def test_task_grid_follows_the_environment(traced_map):
    vec = TaskGrid(_envs(traced_map), 4, 1000, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(200):
        before = vec.cell.copy(), vec.goal.copy(), vec.observe()
        actions = rng.integers(4, size=4)
        next_obs, reward, terminated, _, _ = vec.step(actions)
        for i in range(4):
            cell, goal = before[0][i], before[1][i]
            env = UavGridEnv(traced_map, start=vec.env.graph.cell(cell), goal=vec.env.graph.cell(goal),
                             include_goal=True, sinr_patch=1, include_serving=True)
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs, before[2][i])
            obs, r, done, _, _ = env.step(int(actions[i]))
            np.testing.assert_array_equal(obs, next_obs[i])
            assert r == reward[i] and done == terminated[i]


def test_training_never_draws_held_out_pairs(traced_map):
    vec = TaskGrid(_envs(traced_map), 64, 1, np.random.default_rng(0))  # every step ends every episode
    n = vec.obs_table.shape[0]
    for _ in range(50):
        assert not any(is_held_out(c, g, n) for c, g in zip(vec.cell, vec.goal))
        vec.step(np.zeros(64, dtype=np.int64))


def test_hindsight_transitions_are_real_transitions(traced_map):
    rng = np.random.default_rng(0)
    vec = TaskGrid(_envs(traced_map), 4, 10, rng)
    agent = HindsightDDQN(DDQNConfig(env=EnvConfig(include_goal=True, sinr_patch=1, include_serving=True),
                                     learning_starts=10**9, buffer_size=5000), vec)
    for k in range(40):
        agent.step(k)
    b, filled = agent.buffer, agent.filled
    lookup = {}
    for s in range(vec.obs_table.shape[0]):
        lookup[tuple(np.delete(vec.obs_table[s], [2, 3]))] = s
    n = vec.obs_table.shape[0]
    goal_of = {tuple(xy): g for g, xy in enumerate(vec.env.goal_features(np.zeros(n, dtype=np.int64), np.arange(n)))}
    relabelled_terminals = 0
    for i in range(filled):
        s, t = lookup[tuple(np.delete(b["obs"][i], [2, 3]))], lookup[tuple(np.delete(b["next_obs"][i], [2, 3]))]
        goal = goal_of[tuple(b["obs"][i][2:4])]
        assert vec.next_cell[s, b["action"][i]] == t
        assert b["reward"][i] == pytest.approx(vec.reward[s, b["action"][i]] * agent.scale)
        assert bool(b["terminated"][i]) == (t == goal)
        np.testing.assert_array_equal(b["next_mask"][i], vec.valid[t])
        relabelled_terminals += bool(b["terminated"][i])
    assert relabelled_terminals > 40  # hindsight gives many goal-reaching transitions


def test_a_short_run_learns_unseen_pairs(tmp_path, traced_map):
    config = GeneraliseConfig(agent=DDQNConfig(episodes=3000, episode_steps=30, num_envs=16, buffer_size=50_000,
                                               exploration_fraction=0.3))
    cm = ChannelMap.load(traced_map)
    summary = train_goal_conditioned(config, [cm], tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "policy.pt").is_file() and summary["episodes"] == 3000
    result = evaluate_pairs(tmp_path / "run", cm, held_out_pairs(cm.nx, cm.ny, 40, np.random.default_rng(5), 3))
    assert result["pairs"] == 40 and result["success_rate"] >= 0.6
    assert result["median_gap"] is not None and 0.0 <= result["median_gap"] <= 0.2

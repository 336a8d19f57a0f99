"""The goal-conditioned planner: its batched environment and hindsight relabelling follow
UavGridEnv; a short run on a small map learns unseen pairs. The measurement on the default
cities is scripts/bench_generalisation.py."""

import numpy as np
import pytest

from planner.ddqn import DDQNConfig
from planner.env import UavGridEnv
from planner.env_config import EnvConfig
from planner.generalise import (
    GeneraliseConfig,
    HindsightDDQN,
    TaskGrid,
    evaluate_pairs,
    held_out_pairs,
    is_held_out,
    train_goal_conditioned,
)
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


def _crop(cm: ChannelMap, nx: int, ny: int, stations: int) -> ChannelMap:
    """A smaller map of another shape and fewer stations, from the same channels."""
    from dataclasses import replace

    return replace(cm, x_m=cm.x_m[:nx], y_m=cm.y_m[:ny], z_m=cm.z_m if cm.z_m.ndim < 2 else cm.z_m[..., :ny, :nx],
                   rx_power_dbm=cm.rx_power_dbm[:stations, :ny, :nx], tx_names=cm.tx_names[:stations],
                   tx_xyz_m=cm.tx_xyz_m[:stations], tx_power_dbm=cm.tx_power_dbm[:stations],
                   blocked=None if cm.blocked is None else cm.blocked[:ny, :nx])


def test_relative_observation_does_not_depend_on_the_grid_or_the_stations(traced_map):
    cm = ChannelMap.load(traced_map)
    small = _crop(cm, 5, 4, 3)
    flags = dict(include_goal=True, relative_goal=True, sinr_patch=1, move_features=True)
    big_env, small_env = UavGridEnv(cm, start=(1, 1), goal=(3, 2), **flags), UavGridEnv(small, start=(1, 1), goal=(3, 2), **flags)
    assert big_env.observation_space == small_env.observation_space
    big, _ = big_env.reset()
    tiny, _ = small_env.reset()
    # the goal's offset (2, 1) moves: 2 / 18 and 1 / 17, the same on both maps
    np.testing.assert_allclose(big[:2], [2 / 18, 1 / 17], rtol=1e-6)
    np.testing.assert_array_equal(big[:2], tiny[:2])
    assert big_env.observation_space.contains(big) and small_env.observation_space.contains(tiny)
    # at the grid's corner the moves W and S stay; the move features say so
    corner, _ = big_env.reset(options={"start": (0, 0)})
    stays = corner[-4:]
    np.testing.assert_array_equal(stays, [0, 1, 0, 1])  # E, W, N, S
    with pytest.raises(Exception, match="relative_goal"):
        UavGridEnv(cm, relative_goal=True)


def test_task_grid_over_maps_of_different_shapes_follows_each_environment(traced_map):
    cm = ChannelMap.load(traced_map)
    maps = [cm, _crop(cm, 5, 4, 3)]
    config = GeneraliseConfig()
    from planner.generalise import _envs as envs_of

    vec = TaskGrid(envs_of(maps, config), 6, 1000, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    seen_maps = set()
    for _ in range(150):
        m, cell, goal, obs = vec.map.copy(), vec.cell.copy(), vec.goal.copy(), vec.observe()
        actions = rng.integers(4, size=6)
        next_obs, reward, terminated, _, _ = vec.step(actions)
        for i in range(6):
            base = vec.offsets[m[i]]
            graph_env = vec.envs[m[i]]
            env = UavGridEnv(maps[m[i]], start=graph_env.graph.cell(cell[i] - base),
                             goal=graph_env.graph.cell(goal[i] - base), include_goal=True, relative_goal=True,
                             sinr_patch=1, move_features=True)
            first, _ = env.reset()
            np.testing.assert_array_equal(first, obs[i])
            after, r, done, _, _ = env.step(int(actions[i]))
            np.testing.assert_array_equal(after, next_obs[i])
            assert r == reward[i] and done == terminated[i]
            seen_maps.add(int(m[i]))
    assert seen_maps == {0, 1}


def test_a_policy_plans_on_a_map_of_another_shape_only_with_the_relative_observation(tmp_path, traced_map):
    cm = ChannelMap.load(traced_map)
    other = _crop(cm, 6, 5, 2)
    short = DDQNConfig(episodes=300, episode_steps=20, num_envs=8, buffer_size=5000, learning_starts=200)
    train_goal_conditioned(GeneraliseConfig(agent=short), [cm], tmp_path / "relative", progress=False)
    pairs = held_out_pairs(other.nx, other.ny, 10, np.random.default_rng(3), 3)
    result = evaluate_pairs(tmp_path / "relative", other, pairs)
    assert result["pairs"] == 10 and 0.0 <= result["success_rate"] <= 1.0
    train_goal_conditioned(GeneraliseConfig(agent=short, relative_goal=False, move_features=False, include_serving=True),
                           [cm], tmp_path / "absolute", progress=False)
    with pytest.raises(Exception, match="does not fit this map"):
        evaluate_pairs(tmp_path / "absolute", other, pairs)

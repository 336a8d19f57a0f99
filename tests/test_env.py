import gymnasium as gym
import numpy as np
import pytest

import planner  # noqa: F401 - registers the environment
from maps.errors import InputError
from planner.env import ENV_ID, UavGridEnv
from planner.exact import optimal_path

from .conftest import make_channel_map


@pytest.fixture
def channel_map():
    rng = np.random.default_rng(7)
    return make_channel_map(rng.uniform(-110, -60, size=(3, 5, 6)))


@pytest.mark.parametrize("kwargs", [{}, {"include_goal": True, "sinr_patch": 1, "include_serving": True},
                                    {"reward": "paper"}])
def test_gymnasium_check_env(channel_map, kwargs):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, channel_map=channel_map, start=(0, 4), goal=(5, 0), **kwargs)
    check_env(env.unwrapped, skip_render_check=True)


def test_stable_baselines3_check_env(channel_map):
    from stable_baselines3.common.env_checker import check_env

    check_env(UavGridEnv(channel_map, start=(0, 4), goal=(5, 0), include_goal=True, sinr_patch=1), warn=True)


def test_make_from_a_file_with_the_papers_defaults(tmp_path):
    path = make_channel_map(np.full((1, 20, 20), -70.0)).save(tmp_path / "m.npz")
    env = gym.make(ENV_ID, channel_map=str(path))
    obs, info = env.reset(seed=0)
    assert info["cell"] == (6, 19) and env.unwrapped.goal == (12, 0)
    np.testing.assert_allclose(obs, [6 / 19, 1.0])
    assert env.spec.max_episode_steps == 400


def test_cost_reward_is_the_planners_cost_and_value_iteration_finds_dijkstra(channel_map):
    env = UavGridEnv(channel_map, start=(0, 4), goal=(5, 0))
    graph = env.graph
    value = np.zeros(graph.num_cells)
    for _ in range(200):  # undiscounted value iteration on the exposed model
        value = np.array([max(r + (0.0 if done else value[t]) for a in range(4) for (_, t, r, done) in [env.P[s][a][0]])
                          if s != graph.index(5, 0) else 0.0 for s in range(graph.num_cells)])
    best = optimal_path(graph, (0, 4), (5, 0))
    assert -value[graph.index(0, 4)] == pytest.approx(graph.path_cost_s([graph.index(*c) for c in best]))
    # stepping the path collects exactly minus its cost, and terminates at the goal
    env.reset()
    total = 0.0
    for a, b in zip(best, best[1:]):
        action = {(1, 0): 0, (-1, 0): 1, (0, 1): 2, (0, -1): 3}[(b[0] - a[0], b[1] - a[1])]
        _, reward, terminated, truncated, info = env.step(action)
        total += reward
    assert terminated and not truncated and info["cell"] == (5, 0)
    assert total == pytest.approx(-graph.path_cost_s([graph.index(*c) for c in best]))


def test_off_grid_move_stays_and_costs_a_step(channel_map):
    env = UavGridEnv(channel_map, start=(0, 4), goal=(5, 0))
    env.reset()
    _, reward, terminated, _, info = env.step(1)  # west from the west edge
    assert info["cell"] == (0, 4) and not terminated and not info["handover"]
    stay = env.graph.index(0, 4)
    assert reward == pytest.approx(-env.graph.move_cost_s(stay, stay)) and reward < 0


def test_paper_reward_literally(channel_map):
    env = UavGridEnv(channel_map, start=(4, 0), goal=(5, 0), reward="paper", goal_bonus=3.0)
    graph = env.graph
    u, v = graph.index(3, 0), graph.index(4, 0)
    rho = float(graph.serving[u] != graph.serving[v])
    assert env.reward_of(u, v) == pytest.approx(graph.sinr_db[v] / (1.0 + rho))
    goal = graph.index(5, 0)
    if graph.serving[v] == graph.serving[goal]:
        assert env.reward_of(v, goal) == 3.0  # d + rho = 0: the documented goal bonus


def test_bad_arguments(channel_map):
    with pytest.raises(InputError, match="reward"):
        UavGridEnv(channel_map, reward="fun")
    with pytest.raises(InputError, match="start: 9,9 is outside the grid"):
        UavGridEnv(channel_map, start=(9, 9))

import gymnasium as gym
import numpy as np
import pytest

import planner  # noqa: F401 - registers the environment
from infra.errors import InputError
from planner.env import ENV_ID, UavGridEnv
from planner.exact import optimal_path

from .conftest import make_channel_map


@pytest.fixture
def channel_map():
    rng = np.random.default_rng(7)
    return make_channel_map(rng.uniform(-110, -60, size=(3, 5, 6)))


OPTIONS = [{}, {"include_goal": True, "sinr_patch": 1, "include_serving": True}, {"reward": "paper"},
           {"exploring_starts": 0.5, "observation": "fourier", "fourier_frequencies": 4, "reward_scale": 0.2,
            "render_mode": "rgb_array"},
           {"include_goal": True, "relative_goal": True, "sinr_patch": 1, "move_features": True,
            "observation": "fourier", "fourier_frequencies": 2}]


@pytest.mark.parametrize("kwargs", OPTIONS)
def test_gymnasium_check_env(channel_map, kwargs):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, channel_map=channel_map, start=(0, 4), goal=(5, 0), **kwargs)
    check_env(env.unwrapped, skip_render_check="render_mode" not in kwargs)


@pytest.mark.parametrize("kwargs", OPTIONS)
def test_stable_baselines3_check_env(channel_map, kwargs):
    import warnings

    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # check_env warns with UserWarnings: none here
        check_env(UavGridEnv(channel_map, start=(0, 4), goal=(5, 0), **kwargs), warn=True)


def test_exploring_starts_apply_to_automatic_resets_and_follow_the_seed(channel_map):
    from stable_baselines3.common.env_util import make_vec_env

    def starts(seed):
        vec = make_vec_env(ENV_ID, n_envs=2, seed=seed, env_kwargs={"channel_map": channel_map, "start": (0, 4),
                                                                     "goal": (5, 0), "exploring_starts": 0.5})
        vec.reset()
        cells = []
        for _ in range(300):  # TimeLimit 400 never ends these; random actions reach the goal and reset
            _, _, done, infos = vec.step(np.array([vec.action_space.sample(), vec.action_space.sample()]))
            cells += [tuple(info["cell"]) for info, d in zip(infos, done) if d]
        return vec, cells

    vec, _ = starts(1)
    env = vec.envs[0].unwrapped
    firsts = []
    for _ in range(200):
        _, info = env.reset()
        firsts.append((info["cell"], info["from_start"]))
    random_share = np.mean([not f for _, f in firsts])
    assert 0.35 < random_share < 0.65  # p = 0.5 over 200 resets without options
    assert all(cell == (0, 4) for cell, f in firsts if f)
    assert all(cell != (5, 0) for cell, _ in firsts)  # never the goal
    assert len({cell for cell, f in firsts if not f}) > 10  # spread over the grid
    _, info = env.reset(options={"start": (2, 2)})
    assert info["cell"] == (2, 2) and info["from_start"]
    a = UavGridEnv(channel_map, exploring_starts=1.0)
    b = UavGridEnv(channel_map, exploring_starts=1.0)
    assert [a.reset(seed=3 + k)[1]["cell"] for k in range(20)] == [b.reset(seed=3 + k)[1]["cell"] for k in range(20)]


def test_fourier_observation_is_the_agents_encoding(channel_map):
    import torch

    from planner.fourier import FourierFeatures

    xy = UavGridEnv(channel_map, include_goal=True)
    fourier = UavGridEnv(channel_map, include_goal=True, observation="fourier", fourier_frequencies=8)
    for cell in [(0, 0), (3, 2), (5, 4)]:
        base = xy.reset(options={"start": cell})[0]
        encoded = fourier.reset(options={"start": cell})[0]
        assert encoded.shape == fourier.observation_space.shape == (4 * 17,)
        assert np.array_equal(encoded, FourierFeatures(8)(torch.from_numpy(base)).numpy())  # the same bits
        # and in closed form: the values, then per value sin(k pi v) for k = 1..8 and cos(k pi v)
        angles = base.astype(float)[:, None] * np.pi * np.arange(1, 9)
        closed = np.concatenate([base, np.concatenate([np.sin(angles), np.cos(angles)], axis=1).ravel()])
        np.testing.assert_allclose(encoded, closed, atol=1e-5)  # float32 against float64
        assert fourier.observation_space.contains(encoded)


def test_reward_scale_scales_the_reward_and_info_keeps_seconds(channel_map):
    plain = UavGridEnv(channel_map, start=(0, 4), goal=(5, 0))
    scaled = UavGridEnv(channel_map, start=(0, 4), goal=(5, 0), reward_scale=0.2)
    plain.reset(), scaled.reset()
    for action in (0, 3, 0, 3):
        _, r, *_ = plain.step(action)
        _, r_scaled, _, _, info = scaled.step(action)
        assert r_scaled == pytest.approx(0.2 * r) and info["reward_s"] == pytest.approx(r)


def test_rgb_array_shows_the_map_the_trail_and_the_uav(channel_map):
    env = UavGridEnv(channel_map, start=(0, 4), goal=(5, 0), render_mode="rgb_array", render_cell_px=4)
    env.reset()
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (5 * 4, 6 * 4, 3)
    # north up: the start (0, 4) is the top-left cell, black; the goal (5, 0) the bottom-right, white
    assert (frame[:4, :4] == 0).all() and (frame[-4:, -4:] == 255).all()
    env.step(0)
    after = env.render()
    assert (after[:4, 4:8] == 0).all() and not (after[:4, :4] == 0).all()  # moved east, the trail left behind
    with pytest.raises(InputError, match="render_mode"):
        UavGridEnv(channel_map, render_mode="movie")


def test_human_render_draws_a_window_without_failing(channel_map, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "pause", lambda seconds: None)  # no event loop in a test
    env = UavGridEnv(channel_map, render_mode="human")
    env.reset()
    env.step(0)
    assert env._figure is not None
    env.close()
    assert env._figure is None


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
    for key, value in [("exploring_starts", 1.5), ("exploring_starts", float("nan")), ("observation", "pixels"),
                       ("fourier_frequencies", 0), ("reward_scale", 0.0), ("reward_scale", float("inf")),
                       ("render_cell_px", 0)]:
        with pytest.raises(InputError, match=key):
            UavGridEnv(channel_map, **{key: value})
    with pytest.raises(InputError, match="reset options may hold only 'start'"):
        UavGridEnv(channel_map).reset(options={"begin": (0, 0)})
    with pytest.raises(InputError, match="start: 9,9 is outside the grid"):
        UavGridEnv(channel_map, start=(9, 9))


def test_a_short_stable_baselines3_ppo_run_through_make_vec_env_warns_nothing(tmp_path, channel_map):
    import warnings

    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    channel_map.save(tmp_path / "c.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        vec = make_vec_env(ENV_ID, n_envs=2, seed=0, env_kwargs={
            "channel_map": str(tmp_path / "c.npz"), "start": (0, 4), "goal": (5, 0), "exploring_starts": 0.9,
            "observation": "fourier", "reward_scale": 0.2, "render_mode": "rgb_array", "max_episode_steps": 50})
        model = PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
        model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    frames = vec.get_images()
    assert len(frames) == 2 and frames[0].shape == (5 * 8, 6 * 8, 3)
    vec.close()


@pytest.mark.parametrize("reward", [{"reward": "cost"}, {"reward": "paper", "goal_bonus": 2.0},
                                    {"reward": "paper", "sinr_unit": "linear", "distance_unit": "km"}])
def test_the_model_tables_are_the_move_by_move_definition(reward):
    """env.P and its tables, computed for all cells at once, against the definition written out
    move by move: the cell a move reaches (GridGraph.step), the planner's cost or the paper's
    formula, and the goal kept in place, terminated, at reward 0; on a layered map with buildings."""
    rng = np.random.default_rng(3)
    altitudes = np.array([30.0, 45.0, 75.0])
    blocked = np.zeros((3, 4, 5), dtype=bool)
    blocked[0, 1, 2] = blocked[0, 2, 2] = blocked[1, 1, 2] = True
    power = rng.uniform(-120, -60, size=(2, 3, 4, 5))
    power[:, 2, 0, 4] = -np.inf  # a cell no station reaches
    m = make_channel_map(power, z_m=altitudes, altitude_m=altitudes, blocked=blocked)
    env = UavGridEnv(m, start=(0, 3, 0), goal=(4, 0, 2), **reward)
    graph, goal = env.graph, env.graph.index(4, 0, 2)
    gx, gy, gz = 4, 0, 2
    for s in range(graph.num_cells):
        for a in range(6):
            ((p, t, r, done),) = env.P[s][a]
            assert (t, r, done) == (env.next_cells[s, a], env.rewards[s, a], env.terminals[s, a]) and p == 1.0
            if s == goal:
                assert (t, r, done) == (goal, 0.0, True)
                continue
            step = graph.step(s, a)
            assert t == (s if step is None else step) and done == (t == goal)
            if reward["reward"] == "cost":
                assert r == -float(graph.move_cost_s(s, t))
                continue
            sinr_db = float(graph.sinr_for_cost_db[t])
            sinr = sinr_db if reward.get("sinr_unit", "db") == "db" else 10.0 ** (sinr_db / 10.0)
            vx, vy, vz = (int(v[()]) for v in graph.xyz(t))
            rise = altitudes[vz] - altitudes[gz]
            d = np.sqrt(((vx - gx) ** 2 + (vy - gy) ** 2) * 50.0 ** 2 + rise ** 2)
            d /= 1000.0 if reward.get("distance_unit") == "km" else 50.0
            rho = float(graph.serving[s] != graph.serving[t])
            assert r == pytest.approx(reward["goal_bonus"] if d + rho == 0 else sinr / (d + rho), rel=1e-12)
    assert env.reward_of(graph.index(0, 3, 0), graph.index(1, 3, 0)) == env.rewards[graph.index(0, 3, 0), 0]

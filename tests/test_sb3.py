"""Planning with a Stable-Baselines3 model file: the network is rebuilt from policy.pth (read with
weights_only=True) and the readable parts of ``data``, never unpickled, and acts as SB3's own."""

import json
import warnings
import zipfile

import numpy as np
import pytest

import planner  # noqa: F401 - registers the environment
from planner.env import ENV_ID, UavGridEnv
from planner.sb3 import load_sb3_policy, observation_options
from sinroute.cli import main

from .conftest import make_channel_map


@pytest.fixture(scope="module")
def grid_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("sb3") / "m.npz"
    make_channel_map(np.random.default_rng(3).uniform(-110, -60, size=(3, 5, 6))).save(path)
    return path


def _model(algo, grid_map, path, **env_kwargs):
    import gymnasium as gym
    from stable_baselines3 import DQN, PPO

    env = gym.make(ENV_ID, channel_map=str(grid_map), start=(0, 4), goal=(5, 0), max_episode_steps=50, **env_kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if algo == "dqn":
            model = DQN("MlpPolicy", env, seed=0, learning_starts=20)
            model.learn(120)
        else:
            model = PPO("MlpPolicy", env, seed=0, n_steps=32, batch_size=16, n_epochs=1)
            model.learn(64)
    model.save(path)
    return model


@pytest.mark.parametrize("algo,env_kwargs", [("dqn", {}), ("ppo", {"observation": "fourier", "fourier_frequencies": 3})])
def test_the_rebuilt_network_acts_as_stable_baselines3(tmp_path, grid_map, algo, env_kwargs):
    model = _model(algo, grid_map, tmp_path / "m.zip", **env_kwargs)
    family, obs_dim, num_actions, act = load_sb3_policy(tmp_path / "m.zip")
    assert family == ("dqn" if algo == "dqn" else "actor-critic") and num_actions == 4
    assert observation_options(obs_dim, layered=False) == ({"observation": "xy"} if not env_kwargs else env_kwargs)
    env = UavGridEnv(str(grid_map), **env_kwargs)
    for cell in range(env.graph.num_cells):
        env.reset(options={"start": env.graph.cell(cell)})
        obs = env._get_obs()
        expected, _ = model.predict(obs, deterministic=True)
        assert act(obs) == int(expected)


def test_plan_reads_an_sb3_zip(tmp_path, grid_map, capsys):
    _model("dqn", grid_map, tmp_path / "m.zip")
    out = tmp_path / "plan.json"
    code = main(["plan", str(grid_map), "--method", "policy", "--policy", str(tmp_path / "m.zip"),
                 "--start", "0,4", "--goal", "5,0", "--json", str(out)])
    assert code == 0
    # an SB3 file records no map: the plan says what it assumes, and so does stderr
    assert "records no map" in capsys.readouterr().err and "records no map" in out.read_text()
    plan = json.loads(out.read_text())
    assert plan["method"] == "policy:sb3-dqn" and plan["path"][0] == [0, 4]
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(plan["path"], plan["path"][1:]))


def _rewrite(source, target, **entries):
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for name in old.namelist():
            new.writestr(name, entries.get(name, old.read(name)))


def _saved(obj) -> bytes:
    import io

    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def test_models_that_would_need_unpickling_are_refused_in_one_line(tmp_path, grid_map, capsys):
    from fractions import Fraction

    _model("dqn", grid_map, tmp_path / "m.zip")
    data = json.loads(zipfile.ZipFile(tmp_path / "m.zip").read("data"))
    cases = {
        "activation.zip": {"data": json.dumps({**data, "policy_kwargs": {":type:": "<class 'dict'>",
                                                                        ":serialized:": "gAR9lC4="}})},
        "pickled.zip": {"policy.pth": _saved({"q_net.q_net.0.weight": Fraction(1, 2)})},  # not allowed by weights_only
        "foreign.zip": {"data": json.dumps({**data, "policy_class": {"__module__": "evil.policies"}})},
    }
    for name, entries in cases.items():
        _rewrite(tmp_path / "m.zip", tmp_path / name, **entries)
        capsys.readouterr()
        code = main(["plan", str(grid_map), "--method", "policy", "--policy", str(tmp_path / name),
                     "--json", str(tmp_path / "p.json")])
        err = capsys.readouterr().err
        assert code == 2 and name in err and len(err.strip().splitlines()) == 1, (name, err)
        assert not (tmp_path / "p.json").exists()


def test_damaged_models_are_refused_in_one_line(tmp_path, grid_map, capsys):
    """A broken central directory, sparse, meta, integer or NaN weights: one line, exit 2."""
    import torch

    _model("dqn", grid_map, tmp_path / "m.zip")
    state = torch.load(__import__("io").BytesIO(zipfile.ZipFile(tmp_path / "m.zip").read("policy.pth")),
                       weights_only=True)
    first = "q_net.q_net.0.weight"
    cases = {
        "sparse.zip": {"policy.pth": _saved({**state, first: state[first].to_sparse()})},
        "meta.zip": {"policy.pth": _saved({**state, first: torch.empty(state[first].shape, device="meta")})},
        "integer.zip": {"policy.pth": _saved({**state, first: state[first].to(torch.int64)})},
        "nan.zip": {"policy.pth": _saved({**state, first: state[first] * float("nan")})},
    }
    for name, entries in cases.items():
        _rewrite(tmp_path / "m.zip", tmp_path / name, **entries)
    raw = (tmp_path / "m.zip").read_bytes()
    directory = raw.rfind(b"PK\x01\x02")  # the central directory's last entry, its signature broken
    (tmp_path / "directory.zip").write_bytes(raw[:directory] + b"PK\x01\x09" + raw[directory + 4:])
    (tmp_path / "truncated.zip").write_bytes(raw[: len(raw) // 2] + raw[-22:])
    for name in [*cases, "directory.zip", "truncated.zip"]:
        capsys.readouterr()
        code = main(["plan", str(grid_map), "--method", "policy", "--policy", str(tmp_path / name),
                     "--json", str(tmp_path / "p.json")])
        err = capsys.readouterr().err
        assert code == 2 and name in err and len(err.strip().splitlines()) == 1, (name, err)
        assert "Traceback" not in err and not (tmp_path / "p.json").exists()

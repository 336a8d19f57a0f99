"""The three workflow scripts, run as a user runs them, on small inputs."""

import json
import subprocess
import sys

import numpy as np

from raytrace.channelmap import ChannelMap

from .conftest import ROOT, SHARED

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


def _script(name: str, *argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *map(str, argv)], capture_output=True,
                          text=True, cwd=ROOT, timeout=600)


def test_workflow_synthetic_channels(tmp_path):
    out = tmp_path / "synthetic"
    done = _script("workflow_synthetic_channels.py", "--seeds", "0,1", "--altitudes", "100,150", "--grid", "5,4,200",
                   "--max-reflections", "1", "--out", out)
    assert done.returncode == 0, done.stderr
    assert f"in {out}/" in done.stdout
    index = json.loads((out / "index.json").read_text())
    assert [(m["seed"], m["altitude_m"]) for m in index["maps"]] == [(0, 100.0), (0, 150.0), (1, 100.0), (1, 150.0)]
    maps = {(m["seed"], m["altitude_m"]): ChannelMap.load(out / m["channels"]) for m in index["maps"]}
    assert all((out / m["picture"]).read_bytes()[:4] == b"\x89PNG" for m in index["maps"])
    assert float(maps[(0, 150.0)].z_m) == 150.0 and maps[(0, 100.0)].rx_power_dbm.shape == (5, 4, 5)
    assert not np.array_equal(maps[(0, 150.0)].rx_power_dbm, maps[(1, 150.0)].rx_power_dbm)  # another city
    assert maps[(0, 100.0)].meta["scenario"]["tracer"]["max_reflections"] == 1


def test_workflow_synthetic_channels_bad_input(tmp_path):
    done = _script("workflow_synthetic_channels.py", "--altitudes", "100,abc", "--out", tmp_path / "x")
    assert done.returncode == 2 and "--altitudes" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "x" / "index.json").exists()


def test_workflow_train_on_insite(tmp_path):
    out = tmp_path / "train"
    done = _script("workflow_train_on_insite.py", LA, "--every", "8", "--episodes", "120", "--out", out)
    assert done.returncode == 0, done.stderr
    assert f"in {out}/" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["plans"]) == {"optimal", "shortest", "actor-critic", "double DQN"}
    real = ChannelMap.load(out / "real.npz")
    assert (real.nx, real.ny, real.cell_m) == (11, 8, 20.0) and real.meta["source"] == "insite"
    for algo in ("ac", "ddqn"):
        assert summary["runs"][algo]["episodes"] == 120
        assert len((out / algo / "metrics.csv").read_text().splitlines()) == 121
        assert (out / algo / "learning_curve.png").is_file()
        config = json.loads((out / algo / "config.json").read_text())
        # the map is rough (cells without coverage): the agents see around them, decided from the map
        assert config["env"]["sinr_patch"] == 1 and config["env"]["move_features"] is True
        assert config["episode_steps"] >= 100
    optimal = summary["plans"]["optimal"]
    assert optimal["reached"] and all(p["cost"] is None or p["cost"] >= optimal["cost"] - 1e-9
                                      for p in summary["plans"].values())
    bad = _script("workflow_train_on_insite.py", LA, "--every", "8", "--start", "50,50", "--out", tmp_path / "bad")
    assert bad.returncode == 2 and "--start" in bad.stderr and "outside" in bad.stderr


def test_workflow_compare_synthetic_real(tmp_path):
    out = tmp_path / "cmp"
    done = _script("workflow_compare_synthetic_real.py", LA, "--every", "4", "--max-reflections", "1",
                   "--pairs", "3", "--out", out)
    assert done.returncode == 0, done.stderr
    assert f"in {out}/" in done.stdout and "note:" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 3 and summary["channels"]["rx_power"]["median_abs_db"] < 3.0
    for name in ("synth.npz", "real.npz", "channels/metrics.json", "plans/report.md", "plans/metrics.json"):
        assert (out / name).is_file(), name
    assert ChannelMap.load(out / "synth.npz").nx == ChannelMap.load(out / "real.npz").nx == 21

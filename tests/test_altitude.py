"""Altitude as a planning dimension: layered channel maps, layered traces and 3D planning."""

import itertools
import json
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from planner.exact import best_altitude_path, fixed_altitude_path, optimal_path, shortest_path
from planner.graph import CostWeights, GridGraph
from planner.metrics import path_metrics
from raytrace.channelmap import ChannelMap
from sinroute.cli import main

from .conftest import SHARED, make_channel_map

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


def layered_map(power, altitudes=None, cell_m=50.0, **kwargs) -> ChannelMap:
    """A layered map from a (num_tx, nz, ny, nx) power array [dBm]."""
    power = np.asarray(power, dtype=float)
    nz = power.shape[1]
    altitudes = np.asarray(altitudes if altitudes is not None else 30.0 + 15.0 * np.arange(nz), dtype=float)
    return make_channel_map(power, cell_m=cell_m, **{"z_m": altitudes, "altitude_m": altitudes, **kwargs})


# ---- maps --------------------------------------------------------------------------------------


def test_a_layered_map_round_trips_and_derives_per_layer(tmp_path):
    rng = np.random.default_rng(0)
    power = rng.uniform(-100, -60, (3, 4, 5, 6))
    power[:, 2, 1, 1] = -np.inf
    blocked = np.zeros((4, 5, 6), dtype=bool)
    blocked[0, 2, 3] = True
    m = layered_map(power, blocked=blocked)
    assert m.nz == 4 and m.is_layered and m.sinr_db.shape == (4, 5, 6) and m.serving.shape == (4, 5, 6)
    for iz in range(4):
        single = m.layer(iz)
        assert not single.is_layered and single.altitude_m.tolist() == [m.altitude_m[iz]]
        np.testing.assert_allclose(single.sinr_db, m.sinr_db[iz])
        np.testing.assert_array_equal(single.serving, m.serving[iz])
    back = ChannelMap.load(m.save(tmp_path / "layers.npz"))
    np.testing.assert_array_equal(back.rx_power_dbm, m.rx_power_dbm)
    np.testing.assert_array_equal(back.altitude_m, m.altitude_m)
    np.testing.assert_array_equal(back.blocked, blocked)
    summary = back.summary()
    assert summary["grid"]["nz"] == 4 and [layer["altitude_m"] for layer in summary["layers"]] == [30, 45, 60, 75]
    assert summary["cells_inside_buildings"] == 1
    stacked = ChannelMap.stack_layers([m.layer(iz) for iz in (2, 0, 3, 1)])
    np.testing.assert_array_equal(stacked.rx_power_dbm, m.rx_power_dbm)
    np.testing.assert_array_equal(stacked.blocked, blocked)


def test_channel_maps_written_before_layers_still_load(tmp_path):
    """A schema 1 file, as every sinroute before layers wrote it (no altitude_m)."""
    m = make_channel_map(np.full((2, 3, 4), -70.0))
    arrays = {name: getattr(m, name) for name in ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_names", "tx_xyz_m",
                                                  "tx_power_dbm")}
    arrays.update({name: np.float64(getattr(m, name)) for name in ("frequency_hz", "bandwidth_hz", "noise_figure_db",
                                                                   "noise_dbm")})
    path = tmp_path / "v1.npz"
    np.savez_compressed(path, schema_version=np.int64(1), meta=np.array('{"source": "raytrace"}'), **arrays)
    old = ChannelMap.load(path)
    assert not old.is_layered and old.nz == 1 and old.altitude_m is None
    np.testing.assert_array_equal(old.rx_power_dbm, m.rx_power_dbm)
    assert main(["plan", str(path), "--start", "0,2", "--goal", "3,0"]) == 0


@pytest.mark.parametrize("change, key", [
    (dict(altitude_m=None), "altitude_m"),
    (dict(altitude_m=[60.0, 30.0]), "altitude_m"),
    (dict(altitude_m=[30.0, np.nan]), "altitude_m"),
    (dict(altitude_m=[0.0, 30.0]), "altitude_m"),
    (dict(z_m=np.zeros((3, 3))), "z_m"),
    (dict(blocked=np.zeros((3, 4), bool)), "blocked"),
])
def test_bad_layers_are_refused(change, key):
    with pytest.raises(InputError, match=key):
        kwargs = dict(z_m=[30.0, 45.0], altitude_m=[30.0, 45.0])
        kwargs.update(change)
        make_channel_map(np.full((1, 2, 3, 4), -70.0), **kwargs)


# ---- scenario and tracer --------------------------------------------------------------------


def test_altitude_layers_in_a_scenario(tmp_path):
    from raytrace.scenario import load_scenario, scenario_to_toml

    path = tmp_path / "s.toml"
    path.write_text('[grid]\naltitudes_m = [30, 45.0, 60]\n[[tx]]\nname = "a"\nx_m = 0\ny_m = 0\n')
    scenario = load_scenario(path)
    assert scenario.grid.layer_altitudes_m == (30.0, 45.0, 60.0) and scenario.num_rx == 3 * 400
    again = tmp_path / "again.toml"
    again.write_text(scenario_to_toml(scenario))
    assert load_scenario(again) == scenario
    for text, needle in (("altitudes_m = [30, 30]", "strictly increasing"), ("altitudes_m = []", "1 to 64"),
                         ("altitudes_m = [30, -5]", r"grid\.altitudes_m\[1\]"), ("altitudes_m = 30", "a list"),
                         ("altitude_m = 50\naltitudes_m = [30]", "not both")):
        path.write_text(f'[grid]\n{text}\n[[tx]]\nname = "a"\nx_m = 0\ny_m = 0\n')
        with pytest.raises(InputError, match=needle):
            load_scenario(path)


def test_a_layered_trace_equals_one_trace_per_altitude():
    from maps.procedural import procedural_city
    from raytrace.scenario import Grid, Scenario, Transmitter
    from raytrace.tracer import trace

    city = procedural_city("pisa-like", seed=0)
    tx = (Transmitter("a", 170, 210), Transmitter("b", 810, 160), Transmitter("c", 520, 480))
    base = Scenario(grid=Grid(x0_m=75, y0_m=75, nx=6, ny=5, cell_m=150), tx=tx)
    layers = (20.0, 60.0, 150.0)
    from dataclasses import replace

    layered = trace(city, replace(base, grid=replace(base.grid, altitudes_m=layers)), progress=False)
    assert layered.rx_power_dbm.shape == (3, 3, 5, 6) and layered.altitude_m.tolist() == list(layers)
    for iz, altitude in enumerate(layers):
        single = trace(city, replace(base, grid=replace(base.grid, altitude_m=altitude)), progress=False)
        np.testing.assert_array_equal(layered.rx_power_dbm[:, iz], single.rx_power_dbm)
        np.testing.assert_array_equal(layered.blocked[iz], single.blocked)
    # low layers have receivers inside buildings, the top one none (the tallest building is 56 m)
    assert layered.blocked[0].sum() > 0 and layered.blocked[2].sum() == 0


def test_receivers_under_a_roof_are_blocked():
    from maps.buildings import extrude_footprint, ground_plane
    from maps.city import city_from_parts
    from raytrace.scenario import Grid, Scenario, Transmitter
    from raytrace.tracer import trace
    from shapely.geometry import box

    house = extrude_footprint(box(40, 40, 60, 60), 30.0)
    city = city_from_parts([(ground_plane(-100, -100, 200, 200), "concrete", -1), (house, "concrete", 0)], [30.0])
    scenario = Scenario(grid=Grid(x0_m=10, y0_m=10, nx=5, ny=5, cell_m=20, altitudes_m=(10.0, 40.0)),
                        tx=(Transmitter("t", 150, 150, 20.0),))
    m = trace(city, scenario, progress=False)
    assert np.argwhere(m.blocked[0]).tolist() == [[2, 2]]
    assert not m.blocked[1].any()
    graph = GridGraph(m)
    with pytest.raises(InputError, match="inside a building at 10 m"):
        graph.check_cell((2, 2, 0), "--start")
    path = optimal_path(graph, (0, 2, 0), (4, 2, 0))
    assert (2, 2, 0) not in path


# ---- planning in 3D -------------------------------------------------------------------------


def _all_simple_paths(graph, start, goal):
    s, g = graph.index(*start), graph.index(*goal)
    stack = [(s, [s])]
    while stack:
        u, path = stack.pop()
        if u == g:
            yield path
            continue
        for action in range(graph.num_actions):
            v = graph.step(u, action)
            if v is not None and v not in path:
                stack.append((v, path + [v]))


@st.composite
def small_layered_problems(draw):
    nx, ny, nz = draw(st.sampled_from([(2, 2, 2), (3, 2, 2), (2, 2, 3), (3, 1, 3), (2, 3, 2)]))
    num_tx = draw(st.integers(1, 2))
    power = draw(st.lists(st.one_of(st.floats(-110, -50), st.just(-np.inf)), min_size=num_tx * nx * ny * nz,
                          max_size=num_tx * nx * ny * nz))
    spacing = draw(st.lists(st.sampled_from([10.0, 15.0, 40.0]), min_size=nz - 1, max_size=nz - 1))
    altitudes = np.cumsum([30.0, *spacing])
    weights = CostWeights(w_handover_s=draw(st.sampled_from([0.0, 10.0, 50.0])),
                          w_sinr_s_per_db=draw(st.sampled_from([0.0, 1.0, 5.0])),
                          climb_mps=draw(st.sampled_from([1.0, 5.0])), descent_mps=draw(st.sampled_from([1.0, 3.0])))
    cells = list(itertools.product(range(nx), range(ny), range(nz)))
    start, goal = draw(st.sampled_from(cells)), draw(st.sampled_from(cells))
    return np.reshape(power, (num_tx, nz, ny, nx)), altitudes, weights, start, goal


@settings(max_examples=60, deadline=None)
@given(small_layered_problems())
def test_3d_dijkstra_is_the_exhaustive_optimum(problem):
    power, altitudes, weights, start, goal = problem
    graph = GridGraph(layered_map(power, altitudes), weights)
    path = optimal_path(graph, start, goal)
    cost = graph.path_cost_s([graph.index(*c) for c in path])
    best = min(graph.path_cost_s(p) for p in _all_simple_paths(graph, start, goal))
    assert cost == pytest.approx(best, rel=1e-9, abs=1e-9)
    assert path[0] == start and path[-1] == goal
    for a, b in zip(path, path[1:]):
        assert sum(abs(i - j) for i, j in zip(a, b)) == 1
    for other in (shortest_path, fixed_altitude_path, best_altitude_path):
        alternative = other(graph, start, goal)
        assert alternative[0] == start and alternative[-1] == goal
        assert graph.path_cost_s([graph.index(*c) for c in alternative]) >= cost - 1e-9


def test_identical_layers_plan_like_the_single_layer():
    rng = np.random.default_rng(4)
    single = make_channel_map(rng.uniform(-95, -60, (3, 6, 7)))
    layered = layered_map(np.repeat(single.rx_power_dbm[:, None], 4, axis=1))
    flat, deep = GridGraph(single), GridGraph(layered)
    for start, goal in (((0, 5), (6, 0)), ((3, 0), (3, 5)), ((6, 2), (0, 3))):
        path_2d = optimal_path(flat, start, goal)
        path_3d = optimal_path(deep, (*start, 1), (*goal, 1))
        assert [c[:2] for c in path_3d] == path_2d and {c[2] for c in path_3d} == {1}
        assert deep.path_cost_s([deep.index(*c) for c in path_3d]) == pytest.approx(
            flat.path_cost_s([flat.index(*c) for c in path_2d]))


def test_a_map_without_coverage_above_keeps_the_path_low():
    power = np.full((2, 5, 4, 8), -np.inf)
    power[0, :2] = -75.0  # only the two lowest layers are covered
    power[1, :2, :, 4:] = -72.0
    graph = GridGraph(layered_map(power))
    path = optimal_path(graph, (0, 1, 1), (7, 2, 1))
    assert max(c[2] for c in path) <= 1
    metrics = path_metrics(graph, path, (7, 2, 1))
    assert metrics["uncovered_cells"] == 0 and metrics["reached"]


def test_climbing_pays_when_the_top_is_better_and_metrics_count_it():
    power = np.full((1, 3, 1, 12), -100.0)
    power[0, 2] = -60.0  # the top layer is far better
    weights = CostWeights(w_sinr_s_per_db=5.0, sinr_target_db=20.0, climb_mps=5.0, descent_mps=3.0)
    graph = GridGraph(layered_map(power, [30.0, 45.0, 60.0]), weights)
    path = optimal_path(graph, (0, 0, 0), (11, 0, 0))
    assert max(c[2] for c in path) == 2
    m = path_metrics(graph, path, (11, 0, 0))
    assert m["climb_m"] == 30.0 and m["descent_m"] == 30.0
    assert m["flight_time_s"] == pytest.approx(11 * 5.0 + 30.0 / 5.0 + 30.0 / 3.0)
    assert m["time_per_altitude_s"]["60"] == pytest.approx(55.0) and m["time_per_altitude_s"]["climb"] == 6.0
    assert m["distance_km"] == pytest.approx(0.55 + 0.06)
    shortest = shortest_path(graph, (0, 0, 0), (11, 0, 0))
    assert {c[2] for c in shortest} == {0}


def test_shortest_keeps_the_start_layer_then_changes_layer_above_the_goal():
    graph = GridGraph(layered_map(np.random.default_rng(1).uniform(-90, -60, (2, 3, 4, 5))))
    path = shortest_path(graph, (0, 3, 2), (4, 0, 0))
    horizontal = [c for c, d in zip(path, path[1:]) if c[2] == d[2]]
    assert {c[2] for c in horizontal} == {2} and path[-3:] == [(4, 0, 2), (4, 0, 1), (4, 0, 0)]
    assert len(path) - 1 == 4 + 3 + 2


# ---- environment ------------------------------------------------------------------------------


def test_the_environment_on_a_layered_map():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from planner.env import UavGridEnv
    from planner.exact import value_iteration

    m = layered_map(np.random.default_rng(2).uniform(-95, -60, (2, 3, 4, 5)))
    env = UavGridEnv(m, start=(0, 3, 2), goal=(4, 0, 0))
    assert env.action_space.n == 6 and env.observation_space.shape == (3,)
    check_env(env, skip_render_check=True)
    sb3_check_env(UavGridEnv(m, start=(0, 3, 2), goal=(4, 0, 0), include_goal=True, sinr_patch=1), warn=True)
    _, obs_info = env.reset()
    _, _, _, _, info = env.step(4)  # up from the top layer: stays
    assert info["cell"] == (0, 3, 2)
    _, _, _, _, info = env.step(5)
    assert info["cell"] == (0, 3, 1)
    _, _, policy = value_iteration(env, gamma=1.0)
    from planner.exact import rollout_policy

    path = rollout_policy(env, policy, 100)
    best = optimal_path(env.graph, env.start, env.goal)
    cost = env.graph.path_cost_s
    assert cost([env.graph.index(*c) for c in path]) == pytest.approx(cost([env.graph.index(*c) for c in best]))
    flat = UavGridEnv(make_channel_map(np.full((1, 3, 3), -70.0)), start=(0, 2), goal=(2, 0))
    assert flat.action_space.n == 4


# ---- command line, InSite layers -------------------------------------------------------------------


def test_plan_on_a_layered_map_from_the_cli(tmp_path, capsys):
    m = layered_map(np.random.default_rng(5).uniform(-95, -60, (2, 3, 4, 5)))
    path = m.save(tmp_path / "m.npz")
    assert main(["plan", str(path), "--start", "0,3,2", "--goal", "4,0", "--json", str(tmp_path / "p.json"),
                 "--png", str(tmp_path / "p.png")]) == 0
    plan = json.loads((tmp_path / "p.json").read_text())
    assert plan["start"] == [0, 3, 2] and plan["goal"] == [4, 0, 0] and len(plan["path"][0]) == 3
    assert {"climb_m", "descent_m", "time_per_altitude_s", "path_altitude_m"} <= set(plan["metrics"])
    assert plan["cost_weights"]["climb_mps"] == 5.0 and plan["cost_weights"]["descent_mps"] == 3.0
    capsys.readouterr()
    assert main(["plan", str(path), "--altitude-m", "45", "--start", "0,3", "--goal", "4,0"]) == 0
    assert all(len(c) == 2 for c in json.loads(capsys.readouterr().out)["path"])
    assert main(["plan", str(path), "--altitude-m", "50"]) == 2
    assert "no layer at 50 m" in capsys.readouterr().err
    assert main(["plan", str(path), "--start", "0,3,7"]) == 2
    assert "iz 0..2" in capsys.readouterr().err
    assert main(["info", str(path)]) == 0
    assert len(json.loads(capsys.readouterr().out)["layers"]) == 3


def _second_receiver_set(project, set_id: int, z_m: float, shift_x_m: float = 0.0) -> None:
    """Add a copy of the LA receiver grid (set 4) as set ``set_id`` at another height: its .txrx
    block and p2m files, the rows' z (and optionally x) changed. Only the copy in tmp_path."""
    import re

    txrx = next(project.rglob("*.txrx"))
    text = txrx.read_text(encoding="latin-1")
    block = re.search(r"begin_<grid>.*?end_<grid>", text, re.S).group(0)
    new = re.sub(r"project_id \d+", f"project_id {set_id}", block)
    lines = new.splitlines()
    for i, line in enumerate(lines):
        if line.strip() == "nVertices 1":
            x, y, z = lines[i + 1].split()
            lines[i + 1] = f"{float(x) + shift_x_m:.9f} {y} {z_m:.9f}"
    txrx.write_text(text + "\n" + "\n".join(lines) + "\n", encoding="latin-1")
    for p2m in list(project.rglob("*.r004.p2m")):
        rows = []
        for line in p2m.read_text(encoding="latin-1").splitlines():
            parts = line.split()
            if line.startswith("#") or len(parts) < 6:
                rows.append(line)
                continue
            parts[1] = f"{float(parts[1]) + shift_x_m:.6f}"
            parts[3] = f"{z_m:.6f}"
            rows.append(" ".join(parts))
        (p2m.parent / p2m.name.replace(".r004.", f".r{set_id:03d}.")).write_text("\n".join(rows) + "\n")


def test_stacked_insite_import_of_receiver_sets(tmp_path, capsys):
    """The DeepMIMO LA export (real), its ground grid given a twin set at 40 m: two layers."""
    project = tmp_path / "la"
    shutil.copytree(LA, project)
    _second_receiver_set(project, 9, 40.0)
    out = tmp_path / "layers.npz"
    assert main(["import-insite", str(project), "--rx-sets", "9,4", "--out", str(out)]) == 0
    layered = ChannelMap.load(out)
    assert layered.nz == 2 and layered.altitude_m.tolist() == [2.0, 40.0]
    assert layered.meta["rx_sets"] == [4, 9]
    capsys.readouterr()
    assert main(["import-insite", str(project), "--rx-set", "4", "--out", str(tmp_path / "four.npz")]) == 0
    four = ChannelMap.load(tmp_path / "four.npz")
    np.testing.assert_array_equal(layered.rx_power_dbm[:, 0], four.rx_power_dbm)


def test_stacking_refuses_sets_on_other_grids(tmp_path, capsys):
    project = tmp_path / "la"
    shutil.copytree(LA, project)
    _second_receiver_set(project, 9, 40.0, shift_x_m=1.0)
    assert main(["import-insite", str(project), "--rx-sets", "4,9", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "receiver sets 4 and 9 do not share one x-y grid" in err and not (tmp_path / "x.npz").exists()
    assert main(["import-insite", str(project), "--rx-sets", "4,1", "--out", str(tmp_path / "x.npz")]) == 2
    assert "receiver set 1 is not a grid" in capsys.readouterr().err


def test_learners_and_comparisons_run_on_layered_maps(tmp_path, capsys):
    """The actor-critic, double DQN, goal-conditioned policy, pareto, compare and compare-channels
    all take a layered map (short runs: they must work, not converge)."""
    from planner.generalise import GeneraliseConfig, evaluate_pairs, train_goal_conditioned
    from planner.ddqn import DDQNConfig

    rng = np.random.default_rng(7)
    m = layered_map(rng.uniform(-95, -60, (2, 3, 4, 5)))
    other = layered_map(m.rx_power_dbm + rng.normal(0, 2, m.rx_power_dbm.shape))
    a, b = m.save(tmp_path / "a.npz"), other.save(tmp_path / "b.npz")
    for algo, flags, critic in (("ac", [], "replay"), ("ac", ["--critic", "online"], "online"), ("ddqn", [], None)):
        run = tmp_path / f"{algo}{critic or ''}"
        assert main(["train", str(a), "--algo", algo, "--start", "0,3,2", "--goal", "4,0,0", "--episodes", "30",
                     *flags, "--out", str(run)]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["episodes"] == 30
        assert json.loads((run / "config.json").read_text()).get("critic") == critic  # replay: the layered default
        assert main(["plan", str(a), "--method", "policy", "--policy", str(run)]) == 0
        plan = json.loads(capsys.readouterr().out)
        assert len(plan["path"][0]) == 3 and plan["start"] == [0, 3, 2]
    config = GeneraliseConfig(agent=DDQNConfig(episodes=60, episode_steps=20, num_envs=4, learning_starts=50))
    training = train_goal_conditioned(config, [m, other], tmp_path / "goal", progress=False)
    assert training["episodes"] == 60
    result = evaluate_pairs(tmp_path / "goal", m, [((0, 3, 2), (4, 0, 0)), ((1, 1, 0), (3, 2, 1))], max_steps=30)
    assert result["pairs"] == 2 and 0.0 <= result["success_rate"] <= 1.0
    assert main(["pareto", str(a), "--start", "0,3,2", "--goal", "4,0,0", "--out", str(tmp_path / "pareto")]) == 0
    capsys.readouterr()
    assert main(["compare", str(a), str(b), "--random-pairs", "3", "--out", str(tmp_path / "cmp")]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert set(summary) == {"optimal", "shortest", "fixed-altitude", "best-altitude"}
    assert main(["compare-channels", str(a), str(b), "--out", str(tmp_path / "cc")]) == 0
    metrics = json.loads((tmp_path / "cc" / "metrics.json").read_text())
    assert [layer["altitude_m"] for layer in metrics["per_layer"]] == [30.0, 45.0, 60.0]
    assert (tmp_path / "cc" / "per_layer.png").is_file()

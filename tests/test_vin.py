"""The value-iteration network (planner/vin.py): its planning against Dijkstra, both agents with it on a
real export at its own resolution without the loop guard, its policies for any start and goal.

The targets at full resolution (LA, 4,617 cells; a layered map of 42,000 cells) are measured by
scripts/bench_learning.py; here a real export at every 2nd receiver (1,189 cells) and a short
training, with bounds, never exact float paths.
"""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from planner import ac, ddqn
from planner.env_config import EnvConfig
from planner.exact import optimal_path
from planner.graph import GridGraph
from planner.run_files import load_policy
from planner.settings import VIN_MIN_CELLS
from planner.training import greedy_rollout
from planner.vin import MOVE_FEATURES, MoveTables, ValueIterationNetwork, move_features
from raytrace.channelmap import ChannelMap
from sinroute.cli import main

from .conftest import SHARED, make_channel_map

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


@pytest.fixture(scope="module")
def la2(tmp_path_factory):
    """The DeepMIMO LA export at every 2nd receiver: 41 x 29 cells of 5 m, 58 % without coverage."""
    from raytrace.insite import import_insite

    path = tmp_path_factory.mktemp("la") / "la2.npz"
    import_insite(LA).subsample(2).save(path)
    return str(path)


def _pairs(graph, count, seed, min_moves=10):
    rng = np.random.default_rng(seed)
    open_cells = np.flatnonzero(~graph.blocked)
    pairs = []
    for _ in range(100 * count):  # bounded draws
        a, b = (graph.cell(int(c)) for c in rng.choice(open_cells, 2, replace=False))
        if sum(abs(x - y) for x, y in zip(a, b)) >= min_moves:
            pairs.append((a, b))
        if len(pairs) == count:
            break
    return pairs


def test_value_iteration_on_the_true_costs_is_dijkstra(tmp_path):
    """Given the planner's own move costs, the network's value iteration gives minus Dijkstra's cost
    to the goal from every cell (gamma 1: the closed form of a shortest-path problem), on a layered
    map with a building."""
    rng = np.random.default_rng(5)
    power = rng.uniform(-100, -60, size=(3, 3, 6, 7))  # tx, layers, ny, nx
    path = tmp_path / "layered.npz"
    blocked = np.zeros((3, 6, 7), bool)
    blocked[:2, 2:4, 3] = True
    make_channel_map(power, altitude_m=[30.0, 45.0, 60.0], blocked=blocked).save(path)
    env = EnvConfig(channel_map=str(path), start=(0, 5, 0), goal=(6, 0, 2)).make()
    graph = env.graph
    tables = MoveTables(env)
    u = np.repeat(np.arange(graph.num_cells)[:, None], graph.num_actions, axis=1)
    true_cost = torch.from_numpy(np.asarray(graph.move_cost_s(u, graph.next_cells), dtype=np.float32))
    network = ValueIterationNetwork((4,)).bind(tables)
    network.costs = lambda features: true_cost if features.shape[0] == graph.num_cells else None
    values = network.solve(tables.goal, 1.0).numpy()
    for cell in np.flatnonzero(~graph.blocked)[::5]:
        best = optimal_path(graph, graph.cell(int(cell)), env.goal)
        cost = graph.path_cost_s([graph.index(*c) for c in best])
        assert values[cell] == pytest.approx(-cost, rel=1e-5, abs=1e-4)
    assert move_features(graph, graph.next_cells).shape == (graph.num_cells, graph.num_actions, MOVE_FEATURES)


def test_the_value_iteration_network_is_the_default_on_large_grids(tmp_path):
    rng = np.random.default_rng(0)
    for nx, network in ((VIN_MIN_CELLS // 30, "vin"), (VIN_MIN_CELLS // 30 - 1, "mlp")):
        path = tmp_path / f"{nx}.npz"
        make_channel_map(rng.uniform(-100, -60, size=(2, 30, nx))).save(path)
        env = EnvConfig(channel_map=str(path), start=(0, 29), goal=(nx - 1, 0))
        for module, agent in ((ddqn, ddqn.DDQNAgent), (ac, ac.ACAgent)):
            config_cls = ddqn.DDQNConfig if module is ddqn else ac.ACConfig
            config = agent(config_cls(env=env, seed=0)).config
            assert config.network == network
            assert config.gamma == (0.9999 if network == "vin" else 0.99)
            if module is ac:
                assert config.critic == ("replay" if network == "vin" else config.critic)
    with pytest.raises(Exception, match="critic"):
        ac.ACConfig(network="vin", critic="online")


@pytest.mark.parametrize("module, config_cls", [(ddqn, ddqn.DDQNConfig), (ac, ac.ACConfig)], ids=["ddqn", "ac"])
def test_both_agents_reach_b_on_a_real_export_without_the_loop_guard(tmp_path, la2, module, config_cls):
    """On LA at every 2nd receiver (1,189 cells, 58 % without coverage, about 40 moves from A to B)
    a short training's greedy policy reaches B by itself within 5 % of the exact optimum."""
    config = config_cls(env=EnvConfig(channel_map=la2), seed=1, episodes=300, network="vin")
    evaluation = module.train(config, tmp_path / "run", progress=False)
    metrics = evaluation["metrics"]
    alone = metrics["without_loop_guard"]
    assert alone["reached"] and alone["optimality_gap"] <= 0.05
    assert metrics["reached"] and 0.0 <= metrics["optimality_gap"] <= 0.05
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["network"] == "vin" and saved["gamma"] == 0.9999


def test_a_value_iteration_policy_plans_any_start_and_goal(tmp_path, la2, capsys):
    """One training, then plans between random pairs of the map: at least 95 % reach the goal without
    the loop guard, median gap <= 5 %, never below the exact optimum; `plan --method policy` takes
    another goal and `compare --policy` random pairs, where a single-goal policy is refused."""
    run = tmp_path / "run"
    ddqn.train(ddqn.DDQNConfig(env=EnvConfig(channel_map=la2), seed=2, episodes=300, network="vin"), run,
               progress=False)
    algo, env_config, act, _ = load_policy(run)
    assert getattr(act, "goal_conditioned", False)
    channel_map = ChannelMap.load(la2)
    graph = GridGraph(channel_map)
    gaps, reached = [], 0
    pairs = _pairs(graph, 20, seed=7)
    for start, goal in pairs:
        env = replace(env_config, start=start, goal=goal).make(channel_map)
        path = greedy_rollout(env, act, 4 * graph.num_cells, loop_guard=False)
        best = graph.path_cost_s([graph.index(*c) for c in optimal_path(graph, start, goal)])
        if path[-1] == goal:
            reached += 1
            gaps.append(graph.path_cost_s([graph.index(*c) for c in path]) / best - 1.0)
    assert reached >= 0.95 * len(pairs)
    assert np.median(gaps) <= 0.05 and min(gaps) >= -1e-9
    start, goal = pairs[0]
    assert main(["plan", la2, "--method", "policy", "--policy", str(run), "--start", ",".join(map(str, start)),
                 "--goal", ",".join(map(str, goal)), "--json", str(tmp_path / "plan.json")]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["metrics"]["optimality_gap"] >= -1e-9 and plan["path"][-1] == list(goal)
    unguarded = plan["provenance"]["without_loop_guard"]  # the plan says what the policy flies alone
    assert set(unguarded) == {"reached", "moves", "same_path", "cost", "optimality_gap"}
    assert not unguarded["reached"] or unguarded["optimality_gap"] >= -1e-9
    capsys.readouterr()
    assert main(["compare", la2, la2, "--random-pairs", "5", "--seed", "3", "--policy", str(run),
                 "--out", str(tmp_path / "cmp")]) == 0
    # a single-goal policy of the perceptron for random pairs: one line
    mlp_run = tmp_path / "mlp"
    ddqn.train(ddqn.DDQNConfig(env=EnvConfig(channel_map=la2), seed=0, episodes=5, network="mlp"), mlp_run,
               progress=False)
    capsys.readouterr()
    assert main(["compare", la2, la2, "--random-pairs", "5", "--seed", "3", "--policy", str(mlp_run),
                 "--out", str(tmp_path / "cmp2")]) == 2
    err = capsys.readouterr().err
    assert "does not see its goal" in err and len(err.strip().splitlines()) == 1

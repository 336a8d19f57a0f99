import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from planner.exact import optimal_path, shortest_path
from planner.graph import CostWeights, GridGraph
from planner.metrics import default_start_goal, make_plan, path_metrics

from .conftest import make_channel_map


def _all_simple_paths(graph, start, goal):
    """Every simple path from start to goal (exhaustive depth-first search)."""
    s, g = graph.index(*start), graph.index(*goal)
    stack = [(s, [s])]
    while stack:
        u, path = stack.pop()
        if u == g:
            yield path
            continue
        for action in range(4):
            v = graph.step(u, action)
            if v is not None and v not in path:
                stack.append((v, path + [v]))


@st.composite
def small_problems(draw):
    nx = draw(st.integers(1, 4))
    ny = draw(st.integers(1, 3 if nx == 4 else 4))
    num_tx = draw(st.integers(1, 3))
    power = draw(
        st.lists(
            st.one_of(st.floats(-110, -50), st.just(-np.inf)), min_size=num_tx * nx * ny, max_size=num_tx * nx * ny
        )
    )
    weights = CostWeights(
        speed_mps=draw(st.floats(1, 30)),
        w_handover_s=draw(st.floats(0, 30)),
        w_sinr_s_per_db=draw(st.floats(0, 3)),
        sinr_target_db=draw(st.floats(-10, 10)),
    )
    cells = list(itertools.product(range(nx), range(ny)))
    start = draw(st.sampled_from(cells))
    goal = draw(st.sampled_from(cells))
    cm = make_channel_map(np.reshape(power, (num_tx, ny, nx)))
    return GridGraph(cm, weights), start, goal


@settings(max_examples=150, deadline=None)
@given(small_problems())
def test_dijkstra_equals_exhaustive_search(problem):
    graph, start, goal = problem
    best = min(graph.path_cost_s(p) for p in _all_simple_paths(graph, start, goal))
    path = optimal_path(graph, start, goal)
    assert path[0] == start and path[-1] == goal
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(path, path[1:]))
    cost = graph.path_cost_s([graph.index(*c) for c in path])
    assert cost == pytest.approx(best, rel=1e-9, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(small_problems())
def test_optimal_ties_go_to_the_highest_sinr(problem):
    graph, start, goal = problem
    paths = list(_all_simple_paths(graph, start, goal))
    costs = np.array([graph.path_cost_s(p) for p in paths])
    tied = [p for p, c in zip(paths, costs) if c <= costs.min() * (1 + 1e-9) + 1e-9]
    best_sinr = max(graph.sinr_for_cost_db[p].sum() for p in tied)
    path = [graph.index(*c) for c in optimal_path(graph, start, goal)]
    assert graph.sinr_for_cost_db[path].sum() == pytest.approx(best_sinr, rel=1e-9, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(small_problems())
def test_shortest_equals_exhaustive_search(problem):
    graph, start, goal = problem
    paths = list(_all_simple_paths(graph, start, goal))
    fewest = min(len(p) for p in paths)
    best_sinr = max(graph.sinr_for_cost_db[p].sum() for p in paths if len(p) == fewest)
    path = [graph.index(*c) for c in shortest_path(graph, start, goal)]
    assert len(path) == fewest
    assert graph.sinr_for_cost_db[path].sum() == pytest.approx(best_sinr, rel=1e-9, abs=1e-9)


def test_optimal_detours_around_a_bad_column():
    # 5 x 3 grid, one station; the middle row is in deep shortfall except at its ends
    power = np.full((1, 3, 5), -60.0)
    power[0, 1, 1:4] = -140.0
    graph = GridGraph(make_channel_map(power), CostWeights(w_sinr_s_per_db=5.0))
    path = optimal_path(graph, (1, 0), (3, 0))
    assert path == [(1, 0), (2, 0), (3, 0)]
    path = optimal_path(graph, (1, 2), (1, 0))  # straight through costs 5 s + 5 s/dB x shortfall
    assert (1, 1) not in path and path[0] == (1, 2) and path[-1] == (1, 0)


def test_handover_counts_and_metrics():
    power = np.array([[[-60.0, -60.0, -90.0, -90.0]], [[-90.0, -90.0, -60.0, -60.0]]])
    graph = GridGraph(make_channel_map(power), CostWeights(w_handover_s=7.0, w_sinr_s_per_db=0.0))
    path = [(0, 0), (1, 0), (2, 0), (3, 0)]
    m = path_metrics(graph, path, goal=(3, 0), outage_threshold_db=100.0)
    assert m["handovers"] == 1
    assert m["distance_km"] == pytest.approx(0.15)
    assert m["flight_time_s"] == pytest.approx(15.0)
    assert m["cost"] == pytest.approx(15.0 + 7.0)
    assert m["reached"] is True and m["outage_fraction"] == 1.0 and m["num_moves"] == 3
    assert m["avg_sinr_db"] == pytest.approx(np.mean(graph.sinr_db))
    plan = make_plan(graph, "optimal", (0, 0), (3, 0), path)
    assert plan.to_dict()["cost_weights"]["w_handover_s"] == 7.0


def test_defaults_are_the_papers_a_and_b():
    assert default_start_goal(20, 20) == ((6, 19), (12, 0))
    start, goal = default_start_goal(6, 5)
    assert start[1] == 4 and goal[1] == 0


def test_start_outside_grid_is_an_input_error():
    graph = GridGraph(make_channel_map(np.zeros((1, 3, 3))))
    with pytest.raises(InputError, match=r"--start: 5,0 is outside the grid \(ix 0..2, iy 0..2\)"):
        graph.check_cell((5, 0), "--start")


def test_bad_weights():
    with pytest.raises(InputError, match="speed_mps"):
        CostWeights(speed_mps=0.0)
    with pytest.raises(InputError, match="w_handover_s"):
        CostWeights(w_handover_s=-1.0)


class _TimeLimit:
    """Fail the test, instead of hanging it, when the block runs longer than ``seconds``."""

    def __init__(self, seconds: int):
        self.seconds = seconds

    def _expired(self, signum, frame):
        raise TimeoutError(f"a planner ran longer than {self.seconds} s")

    def __enter__(self):
        import signal

        self.previous = signal.signal(signal.SIGALRM, self._expired)
        signal.alarm(self.seconds)

    def __exit__(self, *exc):
        import signal

        signal.alarm(0)
        signal.signal(signal.SIGALRM, self.previous)


ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([1e308, -1e308, 1e-308, 0.0, 0.01, 1000.0, 1e6, -100.0, 100.0]))


@settings(max_examples=150, deadline=None)
@given(
    weights=st.fixed_dictionaries({name: ANY_FLOAT for name in ("speed_mps", "w_handover_s", "w_sinr_s_per_db",
                                                                 "sinr_target_db", "sinr_floor_db")}),
    power=st.lists(st.one_of(ANY_FLOAT, st.floats(-120, -40)), min_size=12, max_size=12),
    noise_dbm=ANY_FLOAT,
)
def test_no_weights_or_map_make_the_exact_planners_hang(weights, power, noise_dbm):
    """Any numbers at all: the map and the weights are refused (InputError) or both planners and
    value iteration end, with a path from the start to the goal, within a time limit."""
    from planner.env import UavGridEnv
    from planner.exact import rollout_policy, value_iteration

    with _TimeLimit(20):
        try:
            channel_map = make_channel_map(np.reshape(power, (1, 3, 4)), noise_dbm=noise_dbm)
            graph = GridGraph(channel_map, CostWeights(**weights))
        except InputError:
            return
        for planner in (optimal_path, shortest_path):
            path = planner(graph, (0, 2), (3, 0))
            assert path[0] == (0, 2) and path[-1] == (3, 0)
            assert np.isfinite(graph.path_cost_s([graph.index(*c) for c in path]))
        env = UavGridEnv(channel_map, start=(0, 2), goal=(3, 0), weights=graph.weights)
        _, _, policy = value_iteration(env, gamma=0.99)
        assert rollout_policy(env, policy, 50)[-1] == (3, 0)

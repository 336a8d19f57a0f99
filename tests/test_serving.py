"""Handovers as a network makes them, and the operator's constrained plans, against hand-worked
sequences and exhaustive search on small grids."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from planner.constrained import fastest_within_outage, least_outage_within, time_outage_front
from planner.exact import fixed_altitude_path, optimal_path
from planner.graph import GridGraph
from planner.metrics import path_metrics
from planner.settings import BEST_SINR, HandoverModel
from sinroute.cli import main

from .conftest import make_channel_map


def _row_map(power_dbm_per_cell):
    """A 1 x n map whose stations' received powers [dBm] are given cell by cell (n, num_tx)."""
    power = np.asarray(power_dbm_per_cell, dtype=float).T[:, None, :]  # [num_tx, 1, n]
    return make_channel_map(power)


def test_a3_counts_handovers_as_worked_by_hand():
    """Stations a and b along a row: a3 with 3 dB hands over only once b is more than 3 dB
    stronger, and does not hand back while a stays within 3 dB; best SINR follows every change."""
    power = [[-60, -70], [-64, -62], [-66, -62], [-70, -60], [-61, -63], [-60, -65], [-59, -70]]
    # cell:   0 a       1 a (b +2)  2 a (b +4): -> b  3 b          4 b (a +2)  5 b (a +5): -> a  6 a
    channel_map = _row_map(power)
    path = [(x, 0) for x in range(7)]
    a3 = GridGraph(channel_map, handover=HandoverModel(a3_offset_db=3.0, time_to_trigger_s=0.0))
    m = path_metrics(a3, path, (6, 0))
    flight = a3.serving_graph.replay(a3.path_indices(path))
    assert flight["serving"].tolist() == [0, 0, 1, 1, 1, 0, 0]
    assert m["handovers"] == 2 and m["ping_pongs"] == 0
    best = GridGraph(channel_map, handover=BEST_SINR)
    assert best.serving_graph.replay(best.path_indices(path))["serving"].tolist() == [0, 1, 1, 1, 0, 0, 0]
    assert path_metrics(best, path, (6, 0))["handovers"] == 2
    # the serving station's SINR, not the best one's: cell 1 is served by a although b is stronger
    expected = 10 * np.log10(10 ** (-6.4) / (10 ** (-6.2) + 10 ** (channel_map.noise_dbm / 10)))  # [mW]
    assert flight["sinr_db"][1] == pytest.approx(expected, abs=1e-9)


def test_time_to_trigger_counts_cells_and_ping_pongs_are_returns_within_the_window():
    power = [[-60, -70], [-70, -60], [-60, -70], [-70, -60], [-70, -60], [-70, -60], [-60, -70]]
    channel_map = _row_map(power)
    path = [(x, 0) for x in range(7)]
    # 50 m at 10 m/s: 5 s a move; a time to trigger of 8 s needs the condition in 2 cells in a row
    slow = GridGraph(channel_map, handover=HandoverModel(a3_offset_db=3.0, time_to_trigger_s=8.0))
    assert slow.serving_graph.trigger_cells == 2
    assert slow.serving_graph.replay(slow.path_indices(path))["serving"].tolist() == [0, 0, 0, 0, 1, 1, 1]
    quick = GridGraph(channel_map, handover=HandoverModel(a3_offset_db=3.0, time_to_trigger_s=0.1, ping_pong_s=10.0))
    flight = quick.serving_graph.replay(quick.path_indices(path))
    assert flight["serving"].tolist() == [0, 1, 0, 1, 1, 1, 0]
    assert flight["ping_pong"].tolist() == [False, True, True, False, False, False]  # back to a at 10 s, to b at 15 s
    late = GridGraph(channel_map, handover=HandoverModel(a3_offset_db=3.0, time_to_trigger_s=0.1, ping_pong_s=4.0))
    assert path_metrics(late, path, (6, 0))["ping_pongs"] == 0


def test_losing_every_station_and_coming_back_are_changes_of_the_serving_station():
    power = [[-60, -70], [-np.inf, -np.inf], [-70, -60]]
    graph = GridGraph(_row_map(power), handover=HandoverModel())
    flight = graph.serving_graph.replay(graph.path_indices([(0, 0), (1, 0), (2, 0)]))
    assert flight["serving"].tolist() == [0, -1, 1] and flight["handover"].tolist() == [True, True]


# ---- exhaustive search on small grids -------------------------------------------------------


def _small_graph(seed, layered, model):
    rng = np.random.default_rng(seed)
    shape = (2, 2, 3) if layered else (3, 4)
    power = rng.uniform(-95, -60, size=(3, *shape))
    power[rng.random(power.shape) < 0.1] = -np.inf
    blocked = rng.random(shape) < 0.15
    kwargs = {"altitude_m": [30.0, 45.0]} if layered else {}
    channel_map = make_channel_map(power, blocked=blocked, **kwargs)
    return GridGraph(channel_map, handover=model)


def _all_flights(graph, start, goal):
    """Every flight from start to goal that enters no (cell, serving, count) state twice, with
    its totals under the graph's model: what an optimal flight can be (a loop only adds time)."""
    serving = graph.serving_graph
    s0 = serving.start_state(graph.index(*start))
    g = graph.index(*goal)
    e = serving.edges
    out = {}
    for k, (a, b) in enumerate(zip(e["u"], e["v"])):
        out.setdefault(int(a), []).append((int(b), k))
    flights = []

    def walk(state, seen, edges):
        if serving.state_cell[state] == g:
            flights.append(list(edges))
            return
        for nxt, k in out.get(state, []):
            if nxt not in seen:
                seen.add(nxt)
                edges.append(k)
                walk(nxt, seen, edges)
                edges.pop()
                seen.discard(nxt)

    walk(s0, {s0}, [])
    return flights, e


def _totals(graph, edges, e, threshold):
    seconds = e["seconds"][edges].sum()
    outage = np.where(e["sinr_db"][edges] < threshold, e["seconds"][edges], 0.0).sum()
    return float(seconds), float(outage), int(e["handover"][edges].sum())


def _pair(graph, rng):
    cells = np.flatnonzero(~graph.blocked.reshape(graph.nz, -1)[0])
    if len(cells) < 2:
        return None
    a, b = rng.choice(cells, size=2, replace=False)
    return graph.cell(a), graph.cell(b)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10 ** 6), layered=st.booleans(), a3=st.booleans(), threshold=st.sampled_from([-8.0, -3.0, 2.0]))
def test_exact_planners_equal_exhaustive_search(seed, layered, a3, threshold):
    """On random small maps (closed cells, cells no station reaches): the (cell, serving) optimum
    of the move cost, the least-outage flight within 1.2 x the shortest route's time, the fastest
    flight within an outage budget and the whole time-outage front, each equal to the best of
    every flight."""
    model = HandoverModel(a3_offset_db=2.0, time_to_trigger_s=6.0) if a3 else BEST_SINR
    graph = _small_graph(seed, layered, model)
    pair = _pair(graph, np.random.default_rng(seed))
    if pair is None:
        return
    start, goal = pair
    flights, e = _all_flights(graph, start, goal)
    if not flights:
        with pytest.raises(InputError):
            optimal_path(graph, start, goal)
        return
    cost = graph.serving_graph.edge_cost_s()
    best_cost = min(cost[f].sum() for f in flights)
    path = optimal_path(graph, start, goal)
    assert path_metrics(graph, path, goal)["cost"] == pytest.approx(best_cost, rel=1e-9)
    totals = [_totals(graph, f, e, threshold) for f in flights]
    from planner.constrained import shortest_route_time_s

    try:
        budget = 1.2 * shortest_route_time_s(graph, start, goal)
    except InputError:  # buildings close the start's altitude: there is no shortest route to compare with
        with pytest.raises(InputError):
            least_outage_within(graph, start, goal, 1.2, threshold)
    else:
        feasible = [t for t in totals if t[0] <= budget + 1e-9]
        want = min((o, h, s) for s, o, h in feasible)
        got = path_metrics(graph, least_outage_within(graph, start, goal, 1.2, threshold), goal, threshold)
        assert (got["outage_time_s"], got["handovers"], got["flight_time_s"]) == pytest.approx(want)
    least_outage = min(o for _, o, _ in totals)
    for allowed in (least_outage, least_outage + 5.0):
        want = min((s, h) for s, o, h in totals if o <= allowed + 1e-9)
        got = path_metrics(graph, fastest_within_outage(graph, start, goal, allowed, threshold), goal, threshold)
        assert (got["flight_time_s"], got["handovers"]) == pytest.approx(want) and got["outage_time_s"] <= allowed + 1e-9
    front = time_outage_front(graph, start, goal, threshold)
    points = {(round(s, 6), round(o, 6)) for s, o, _ in totals}
    pareto = sorted(p for p in points if not any(q[0] <= p[0] and q[1] <= p[1] and q != p for q in points))
    assert [(round(p["flight_time_s"], 6), round(p["outage_time_s"], 6)) for p in front] == pareto
    for p in front:  # each point with the fewest handovers for its two values
        assert p["handovers"] == min(h for s, o, h in totals if round(s, 6) == round(p["flight_time_s"], 6)
                                     and round(o, 6) == round(p["outage_time_s"], 6))


def test_a_fixed_altitude_flight_under_a3_flies_every_horizontal_move_in_its_layer():
    power = np.random.default_rng(4).uniform(-95, -60, size=(3, 2, 3, 3))
    graph = GridGraph(make_channel_map(power, altitude_m=[30.0, 45.0]), handover=HandoverModel())
    start, goal = (0, 0, 0), (2, 2, 0)
    path = fixed_altitude_path(graph, start, goal, 1)
    horizontal = [a for a, b in zip(path, path[1:]) if a[2] == b[2]]
    assert all(c[2] == 1 for c in horizontal) and path[0] == start and path[-1] == goal


def test_plan_constrained_and_pareto_from_the_cli(tmp_path, capsys):
    import json

    rng = np.random.default_rng(7)
    channel_map = make_channel_map(rng.uniform(-95, -60, size=(3, 6, 7))).save(tmp_path / "m.npz")
    argv = ["plan", str(channel_map), "--start", "0,5", "--goal", "6,0", "--outage-threshold-db", "0"]
    assert main(argv) == 0
    optimal = json.loads(capsys.readouterr().out)
    assert optimal["metrics"]["handover_model"]["kind"] == "a3"
    assert main([*argv, "--max-time-ratio", "1.5"]) == 0
    constrained = json.loads(capsys.readouterr().out)
    assert constrained["method"] == "least-outage"
    assert constrained["metrics"]["flight_time_s"] <= 1.5 * 11 * 5.0 + 1e-9
    assert main([*argv, "--max-time-ratio", "1.5", "--method", "shortest"]) == 2
    assert "leave --method out" in capsys.readouterr().err
    assert main(["pareto", str(channel_map), "--start", "0,5", "--goal", "6,0", "--outage-threshold-db", "0",
                 "--out", str(tmp_path / "p")]) == 0
    result = json.loads(capsys.readouterr().out)
    front = [(p["flight_time_s"], p["outage_time_s"]) for p in result["front"]]
    assert front == sorted(front) and all(b[1] < a[1] for a, b in zip(front, front[1:]))  # each trades time for outage
    assert (tmp_path / "p" / "pareto.png").is_file() and 0 <= result["knee"] < len(front)
    assert main([*argv, "--handover", "best-sinr", "--a3-offset-db", "2"]) == 2
    assert "--a3-offset-db" in capsys.readouterr().err

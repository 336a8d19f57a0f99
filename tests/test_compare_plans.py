import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from planner.compare_plans import compare_plans, discrete_frechet_m, parse_pairs_file, random_pairs
from sinroute.cli import main

from .conftest import make_channel_map


@pytest.fixture
def maps():
    rng = np.random.default_rng(2)
    power = rng.uniform(-100, -60, size=(3, 6, 7))
    a = make_channel_map(power)
    b = make_channel_map(power + rng.normal(0, 6, size=power.shape))
    return a, b


def test_same_map_has_no_regret(maps):
    a, _ = maps
    result = compare_plans(a, a, random_pairs(a.nx, a.ny, 10, seed=0))
    for name, s in result["summary"].items():
        assert s["share_path_changes"] == 0.0 and s["median_overlap"] == 1.0 and s["median_frechet_m"] == 0.0
        assert s["median_regret_on_B"] == pytest.approx(s["median_own_gap_on_B"])  # nothing lost by planning on A
    assert result["summary"]["optimal"]["median_regret_on_B"] == 0.0


def test_regret_is_never_negative_and_zero_for_the_own_optimum(maps):
    a, b = maps
    result = compare_plans(a, b, random_pairs(a.nx, a.ny, 25, seed=1))
    rows = result["results"]["optimal"]
    assert all(r["regret_on_B"] >= -1e-12 and r["regret_on_A"] >= -1e-12 for r in rows)
    assert any(r["regret_on_B"] > 0 for r in rows) and any(r["path_changes"] for r in rows)
    for r in rows:  # a path flown on its own map is that map's optimum
        assert r["on_B_planned_on_B"]["cost"] <= r["on_B_planned_on_A"]["cost"] + 1e-9


def test_maps_are_aligned_on_common_cells(maps):
    a, b = maps
    shifted = make_channel_map(b.rx_power_dbm[:, 1:, 2:], x_m=a.x_m[2:], y_m=a.y_m[1:])
    result = compare_plans(a, shifted, [((0, 0), (4, 4))])
    assert (result["grid"]["nx"], result["grid"]["ny"]) == (5, 5)
    assert result["grid"]["x_range_m"][0] == a.x_m[2]


def test_frechet_of_parallel_lines():
    p = np.array([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])
    assert discrete_frechet_m(p, p + [0.0, 30.0]) == pytest.approx(30.0)
    assert discrete_frechet_m(p, p[::-1]) == pytest.approx(100.0)


def test_refusals(maps):
    a, _ = maps
    with pytest.raises(InputError, match="disagree on the cell size"):
        compare_plans(a, make_channel_map(a.rx_power_dbm, cell_m=25.0), [((0, 0), (1, 1))])
    with pytest.raises(InputError, match="share no cell"):
        compare_plans(a, make_channel_map(a.rx_power_dbm, x_m=a.x_m + 10_000), [((0, 0), (1, 1))])
    points = make_channel_map(np.zeros((1, 1, 3)) - 70, points_xyz_m=np.zeros((3, 3)), x_m=[0.0, 1.0, 2.0], y_m=[0.0])
    with pytest.raises(InputError, match="receiver points, not a grid"):
        compare_plans(a, points, [((0, 0), (1, 1))])


def test_pairs_file(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("# start, goal\n0,0,3,4\n1,2,5,0\n")
    assert parse_pairs_file(path) == [((0, 0), (3, 4)), ((1, 2), (5, 0))]
    path.write_text(json.dumps([[[0, 0], [3, 4]]]))
    assert parse_pairs_file(path) == [((0, 0), (3, 4))]
    path.write_text("0,0,3\n")
    with pytest.raises(InputError, match="line 1: expected sx,sy,gx,gy"):
        parse_pairs_file(path)


def test_compare_from_the_cli(tmp_path, maps, capsys):
    a, b = maps
    pa, pb = a.save(tmp_path / "synth.npz"), b.save(tmp_path / "real.npz")
    code = main(["compare", str(pa), str(pb), "--random-pairs", "6", "--seed", "3", "--out", str(tmp_path / "out")])
    assert code == 0
    for name in ("report.md", "metrics.json", "paths_on_A.png", "paths_on_B.png", "regret_cdf.png",
                 "channels/sinr_difference.png"):
        assert (tmp_path / "out" / name).is_file(), name
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["summary"]["optimal"]["pairs"] == 6 and "rx_power" in metrics["channels"]
    assert "| optimal | 6 |" in (tmp_path / "out" / "report.md").read_text()
    capsys.readouterr()
    code = main(["compare", str(pa), str(pb), "--start", "9,9", "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--start: 9,9 is outside the grid" in err[0]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), layered=st.booleans(), share=st.floats(0.0, 0.35))
def test_no_regret_is_negative_and_no_flown_path_passes_a_closed_cell(seed, layered, share):
    """Two maps of one grid with different closed cells (inside buildings on one, open on the
    other): a plan flown on the map where it enters a closed cell is infeasible there (not
    reached, no cost, no regret, counted), and every regret reported is >= 0."""
    rng = np.random.default_rng(seed)
    shape = (2, 6, 7) if layered else (6, 7)
    power = rng.uniform(-100, -60, size=(3, *shape))
    blocked = [rng.random(shape) < share for _ in range(2)]
    kwargs = {"altitude_m": [30.0, 60.0]} if layered else {}
    a = make_channel_map(power, blocked=blocked[0], **kwargs)
    b = make_channel_map(power + rng.normal(0, 8, size=power.shape), blocked=blocked[1], **kwargs)
    both_open = ~(blocked[0] | blocked[1])
    ground_open = both_open[0] if layered else both_open
    if ground_open.sum() < 2:
        return
    pairs = random_pairs(a.nx, a.ny, 8, seed=seed % 1000, open_cells=ground_open)
    result = compare_plans(a, b, pairs)
    for name, rows in result["results"].items():
        for row in rows:
            for own, other, closed in (("A", "B", blocked[1]), ("B", "A", blocked[0])):
                flown = row[f"on_{other}_planned_on_{own}"]
                cells = np.asarray(row[f"path_{own}"])
                enters = closed[tuple(cells[:, ::-1].T)] if layered else closed[cells[:, 1], cells[:, 0]]
                assert flown["feasible"] == (not enters.any()) and flown["closed_cells"] == int(enters.sum())
                if not flown["feasible"]:
                    assert not flown["reached"] and flown["cost"] is None and row[f"regret_on_{other}"] is None
                regret = row[f"regret_on_{other}"]
                assert regret is None or regret >= 0.0, (name, row)
                assert row[f"own_gap_on_{own}"] is None or row[f"own_gap_on_{own}"] >= 0.0
                own_closed = blocked[0] if own == "A" else blocked[1]
                assert not (own_closed[tuple(cells[:, ::-1].T)] if layered else own_closed[cells[:, 1], cells[:, 0]]).any()
        summary = result["summary"][name]
        assert summary["infeasible_on_B"] == sum(not r["on_B_planned_on_A"]["feasible"] for r in rows)
        assert summary["infeasible_on_A"] == sum(not r["on_A_planned_on_B"]["feasible"] for r in rows)


def test_a_plan_through_a_building_of_the_other_map_is_reported_infeasible(tmp_path, capsys):
    """The case of the DeepMIMO LA export: the plan made on B crosses cells closed on A. It is
    flown nowhere, has no regret, and the report counts it."""
    power = np.full((1, 3, 5), -70.0)
    power[0, 2, :] = -60.0  # the top row is better on B: its plans go there
    a_blocked = np.zeros((3, 5), bool)
    a_blocked[2, 1:4] = True
    a = make_channel_map(np.full((1, 3, 5), -70.0), blocked=a_blocked)
    b = make_channel_map(power)
    result = compare_plans(a, b, [((0, 2), (4, 2))], weights=None)
    row = result["results"]["optimal"][0]
    assert row["path_B"] == [[0, 2], [1, 2], [2, 2], [3, 2], [4, 2]]
    assert row["on_A_planned_on_B"]["closed_cells"] == 3 and row["regret_on_A"] is None
    assert result["summary"]["optimal"]["infeasible_on_A"] == 1
    pa, pb = a.save(tmp_path / "a.npz"), b.save(tmp_path / "b.npz")
    assert main(["compare", str(pa), str(pb), "--start", "0,2", "--goal", "4,2", "--out", str(tmp_path / "c")]) == 0
    assert "| 0 / 1 |" in (tmp_path / "c" / "report.md").read_text()

import json

import numpy as np
import pytest

from maps.errors import InputError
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

from dataclasses import replace

import numpy as np
import pytest

from infra.errors import InputError, NotSupportedError
from raytrace.scenario import default_scenario, load_scenario, scenario_to_toml


def test_default_is_the_papers():
    s = default_scenario()
    assert (s.radio.frequency_hz, s.radio.bandwidth_hz, s.radio.noise_figure_db, s.radio.temperature_k) == (
        28e9, 400e6, 3.0, 290.0)
    g = s.grid
    assert (g.nx, g.ny, g.cell_m, g.altitude_m) == (20, 20, 50.0, 150.0)
    np.testing.assert_allclose(g.x_m[[0, -1]], [25.0, 975.0])
    assert s.num_tx == 5
    assert all(t.height_m == 25.0 and t.power_dbm == 23.0 and t.antenna == "isotropic" for t in s.tx)
    xy = np.array([[t.x_m, t.y_m] for t in s.tx])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert 400.0 <= d.min(axis=1).mean() <= 500.0  # "about 450 m between neighbours"


def test_default_sites_are_open_squares_of_the_preset():
    from shapely.geometry import Point

    from maps.procedural import PISA_LIKE

    squares = [Point(sq.x_m, sq.y_m).buffer(sq.radius_m) for sq in PISA_LIKE.squares]
    for tx in default_scenario().tx:
        assert any(sq.contains(Point(tx.x_m, tx.y_m)) for sq in squares), tx.name


def test_toml_round_trip(tmp_path):
    s = default_scenario()
    path = tmp_path / "s.toml"
    path.write_text(scenario_to_toml(s))
    assert load_scenario(path) == s


def test_partial_file_takes_defaults(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[grid]\nnx = 4\n[[tx]]\nname = "a"\nx_m = 1.0\ny_m = 2\n')
    s = load_scenario(path)
    assert s.grid.nx == 4 and s.grid.ny == 20
    assert s.tx[0].y_m == 2.0 and isinstance(s.tx[0].y_m, float)


@pytest.mark.parametrize(
    "text, message",
    [
        ('[radio]\nfrequncy_hz = 1e9\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"radio\.frequncy_hz: unknown key"),
        ('[grid]\nnx = 0\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"grid\.nx: must be an integer from 1 to 4096, got 0"),
        ('[grid]\nnx = 2.5\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"grid\.nx: must be an integer"),
        ('[grid]\ncell_m = -1\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"grid\.cell_m: must be > 0"),
        ('[radio]\nfrequency_hz = "28e9"\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"radio\.frequency_hz: must be"),
        ('[[tx]]\nname="a"\nx_m=0\ny_m=0\npower_dbm=500', r"tx\[0\]\.power_dbm: must be between -100 and 100"),
        ('[[tx]]\nname="a"\nx_m=0', r"tx\[0\]: missing required key\(s\): y_m"),
        ('[[tx]]\nx_m=0\ny_m=0', r"tx\[0\]: missing required key 'name'"),
        ('[[tx]]\nname="a"\nx_m=0\ny_m=0\nantenna="yagi"', r"tx\[0\]\.antenna: antenna 'yagi' is not available"),
        ('[[tx]]\nname="a"\nx_m=0\ny_m=0\n[[tx]]\nname="a"\nx_m=1\ny_m=0', "duplicate transmitter name 'a'"),
        ('[grid]\nnx = 3\n', r"tx: at least one \[\[tx\]\] table"),
        ('[tracer]\ncombine = "loud"\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"tracer\.combine: must be one of"),
        ('[tracer]\nmax_reflections = 4\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"tracer\.max_reflections: must be an integer from 0 to 3"),
        ('[tracer]\ndiffraction = 1\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"tracer\.diffraction: must be true or false"),
        ('[tracer]\nmax_diffractions = 2\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"tracer\.max_diffractions: must be an integer from 0 to 1"),
        ('[tracer]\ndiffraction = true\nmax_diffractions = 0\n[[tx]]\nname="a"\nx_m=0\ny_m=0',
         r"tracer\.max_diffractions: diffraction = true with max_diffractions = 0"),
        ('[tracer]\ndifraction = true\n[[tx]]\nname="a"\nx_m=0\ny_m=0', r"tracer\.difraction: unknown key"),
        ('[extra]\na = 1\n', r"extra: unknown table"),
        ("[grid\nnx = 3", "not valid TOML"),
    ],
)
def test_bad_files_name_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        load_scenario(path)
    assert str(info.value).startswith(str(path))


def test_up_to_three_reflections_are_supported(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[tracer]\nmax_reflections = 3\n[[tx]]\nname="a"\nx_m=0\ny_m=0\n')
    scenario = load_scenario(path)
    scenario.check_supported()
    assert scenario.tracer.max_reflections == 3
    assert default_scenario().tracer.max_reflections == 2 and default_scenario().tracer.ground_reflection
    too_deep = replace(scenario, tracer=replace(scenario.tracer, max_reflections=4))  # only through the API
    with pytest.raises(NotSupportedError, match="up to 3"):
        too_deep.check_supported()


def test_missing_file():
    with pytest.raises(InputError, match="no such file"):
        load_scenario("/nonexistent/s.toml")


def test_receiver_points_round_trip_and_validation(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('[[tx]]\nname="a"\nx_m=0\ny_m=0\n[[rx]]\nx_m=10\ny_m=20\nheight_m=1.5\n[[rx]]\nx_m=-5\ny_m=3\n')
    scenario = load_scenario(path)
    assert [(p.x_m, p.y_m, p.height_m) for p in scenario.rx] == [(10.0, 20.0, 1.5), (-5.0, 3.0, 1.5)]
    assert scenario.num_rx == 2 and scenario.to_dict()["rx"][0] == {"x_m": 10.0, "y_m": 20.0, "height_m": 1.5}
    again = tmp_path / "again.toml"
    again.write_text(scenario_to_toml(scenario))
    assert load_scenario(again) == scenario
    assert "rx" not in default_scenario().to_dict()
    for text, message in (('[[rx]]\nx_m=1\ny_m=1\nheight_m=0\n', r"rx\[0\]\.height_m: must be > 0"),
                          ('[[rx]]\nx_m=1\ny_m=1\nz=3\n', r"rx\[0\]\.z: unknown key"),
                          ('rx = 3\n', r"rx: must be an array of tables")):
        tx = '[[tx]]\nname="a"\nx_m=0\ny_m=0\n'
        path.write_text(text + tx if text.startswith("rx =") else tx + text)
        with pytest.raises(InputError, match=message):
            load_scenario(path)

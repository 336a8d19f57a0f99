"""InSite exports into ChannelMaps (real files in ../shared/data/insite), and compare-channels."""

import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from raytrace.channelmap import ChannelMap
from raytrace.compare import compare_channels
from raytrace.insite import import_insite, parse_p2m_name, read_p2m_table, read_setup, read_txrx
from sinroute.cli import main

from .conftest import SHARED, make_channel_map

INSITE = SHARED / "data" / "insite"
LA = INSITE / "jmoraispk__DeepMIMO" / "la_3p5ghz"
ROSSLYN = INSITE / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"
TABLE_KINDS = ("power", "pl", "pg", "txloss", "spread", "dspower")


def _data_lines(path):
    return [l for l in path.read_bytes().decode("latin-1").splitlines() if l.strip() and not l.lstrip().startswith("#")]


@pytest.mark.parametrize("path", sorted(p for p in INSITE.rglob("*.p2m") if (parse_p2m_name(p) or ("", ""))[1] in TABLE_KINDS),
                         ids=lambda p: p.name)
def test_every_real_table_parses(path):
    table = read_p2m_table(path)
    assert len(table.rx) == len(_data_lines(path))
    np.testing.assert_array_equal(table.rx, np.arange(1, len(table.rx) + 1))


def test_real_tables_exist():
    assert len([p for p in INSITE.rglob("*.p2m") if (parse_p2m_name(p) or ("", ""))[1] in TABLE_KINDS]) >= 29


@pytest.mark.parametrize("name, parsed", [
    ("model.power.t001_01.r002.p2m", ("model", "power", 1, 1, 2)),
    ("x.noise.t1_1.r2.p2m", ("x", "noise", 1, 1, 2)),
    ("a.b.pl.t003_12.r1002.p2m", ("a.b", "pl", 3, 12, 1002)),
    ("model.inputpower.t01.p2m", None),
])
def test_p2m_names(name, parsed):
    from pathlib import Path

    assert parse_p2m_name(Path(name)) == parsed


def test_deepmimo_la_grid():
    cm = import_insite(LA)
    assert (cm.nx, cm.ny) == (81, 57) and cm.num_tx == 3  # 4617 receivers, x fastest
    assert cm.tx_names.tolist() == ["BS1", "BS2", "BS3"]
    assert cm.frequency_hz == 3.5e9 and cm.bandwidth_hz == 10e6
    assert cm.meta["power_from"] == ["pg + tx power"] and cm.meta["header_generation"] == "3.4+"
    assert cm.meta["max_reflections"] == 3 and cm.cell_m == pytest.approx(2.5)
    assert cm.noise_dbm == pytest.approx(-174.0 + 70.0 + 3.0, abs=0.05)  # kTB for 10 MHz plus NF 3 dB
    table = read_p2m_table(LA / "insite" / "study_area" / "insite.pg.t001_01.r004.p2m")
    reached = table.value > -250
    np.testing.assert_allclose(cm.rx_power_dbm[0].ravel()[reached], 0.0 + table.value[reached])
    assert np.all(np.isneginf(cm.rx_power_dbm[0].ravel()[~reached]))
    np.testing.assert_allclose(cm.tx_xyz_m[0], [42.682474834960885, 5.727145023178309, 6.0])


def test_pl_and_pg_agree():
    from pathlib import Path

    pl = read_p2m_table(LA / "insite" / "study_area" / "insite.pl.t001_02.r004.p2m")
    pg = read_p2m_table(LA / "insite" / "study_area" / "insite.pg.t001_02.r004.p2m")
    np.testing.assert_allclose(pl.value, -pg.value, atol=1e-3)
    assert Path(pl.path).name.startswith("insite.pl")


def test_rosslyn_points_and_power_files(tmp_path):
    cm = import_insite(ROSSLYN)
    assert not cm.is_grid and cm.nx == 10 and cm.meta["power_from"] == ["power"]
    assert cm.meta["header_generation"] == "3.2" and cm.frequency_hz == 60e9
    assert cm.rx_power_dbm[0, 0, 0] == pytest.approx(-143.281)
    path = cm.save(tmp_path / "r.npz")
    back = ChannelMap.load(path)
    np.testing.assert_array_equal(back.points_xyz_m, cm.points_xyz_m)
    code = main(["plan", str(path)])
    assert code == 2  # the planner is told they are not a grid


def test_self_pairs_are_left_out():
    cm = import_insite(LA, rx_set=1)  # BS1 as receiver: BS2 and BS3 only
    assert cm.tx_names.tolist() == ["BS2", "BS3"] and not cm.is_grid


def test_txrx_and_setup():
    sets = read_txrx(LA / "insite" / "insite.txrx")
    grid = sets[4]
    assert grid.kind == "grid" and grid.grid_shape == (81, 57) and grid.spacing_m == 2.5
    assert sets[1].tx_power_dbm == 0.0 and sets[4].noise_figure_db == 3.0 and grid.terrain_relative
    setup = read_setup(ROSSLYN.parent / "Rosslyn_60GHz" / "model.setup")  # CRLF
    assert setup["frequency_hz"] == 60e9 and setup["bandwidth_hz"] == 1e6


# the value column is a received power: -250 (no path) to 100 dBm are accepted
_number = st.floats(-250, 100, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(generation=st.sampled_from(["3.0", "3.2", "3.4"]), values=st.lists(_number, min_size=1, max_size=12),
       notation=st.sampled_from(["{:.7E}", "{:g}", "{:.3f}", "{!r}"]), crlf=st.booleans(), blanks=st.booleans())
def test_generated_p2m_text_parses(tmp_path_factory, generation, values, notation, crlf, blanks):
    header = {"3.0": ["# Receiver Set: grid", "#   Rx#      X(m)  Y(m)  Z(m)  Distance (m) Power (dBm)  Phase (Deg.)"],
              "3.2": ["#Rx", "# X(m), Y(m), Z(m), Distance(m), Power (dBm) Phase (deg)"],
              "3.4": ["# <Transmitter Set: Tx: 1 BS1 - Point 1> ", "# <Receiver Set: Rx: 2 R> ",
                      "# <X(m)> <Y(m)> <Z(m)> <Distance(m)> <Power(dBm)>"]}[generation]
    rows = [f"{i + 1} " + " ".join(notation.format(v) for v in (v, -v, abs(v), abs(v) + 1, v)) + " 0.0"
            for i, v in enumerate(values)]
    lines = header + sum(([r, ""] if blanks else [r] for r in rows), [])
    path = tmp_path_factory.mktemp("p2m") / "gen.power.t001_01.r002.p2m"
    path.write_bytes(("\r\n" if crlf else "\n").join(lines).encode())
    table = read_p2m_table(path)
    np.testing.assert_allclose(table.value, [float(notation.format(v)) for v in values])
    np.testing.assert_allclose(table.xyz_m[:, 0], [float(notation.format(v)) for v in values])


@pytest.mark.parametrize("text, needle", [
    ("#Rx\n1 2 3\n", "line 2: expected rx x y z distance value"),
    ("#Rx\n1 2 3 4 5 six\n", "line 2: not a number"),
    ("#Rx\n# header only\n", "no receiver rows"),
])
def test_corrupt_tables(tmp_path, text, needle):
    path = tmp_path / "bad.power.t001_01.r002.p2m"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as info:
        read_p2m_table(path)
    assert str(path) in str(info.value)


def test_folder_without_power_files(tmp_path, capsys):
    export = tmp_path / "export"
    export.mkdir()
    (export / "x.doa.t001_01.r002.p2m").write_text("# doa\n1 0\n")
    code = main(["import-insite", str(export), "--out", str(tmp_path / "o.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no power, pl or pg p2m files; found: doa" in err[0]
    assert not (tmp_path / "o.npz").exists()


def test_import_plan_and_compare_from_the_cli(tmp_path, capsys):
    real = tmp_path / "real.npz"
    assert main(["import-insite", str(LA), "--out", str(real), "--tx-sets", "1,2"]) == 0
    assert json.loads(capsys.readouterr().out)["num_tx"] == 2
    assert main(["plan", str(real), "--start", "5,50", "--goal", "70,3", "--json", str(tmp_path / "p.json")]) == 0
    plan = json.loads((tmp_path / "p.json").read_text())
    assert plan["metrics"]["reached"] and plan["provenance"]["source"] == "insite"
    capsys.readouterr()
    assert main(["compare-channels", str(real), str(real), "--out", str(tmp_path / "cmp")]) == 0
    metrics = json.loads((tmp_path / "cmp" / "metrics.json").read_text())
    assert metrics["rx_power"]["rms_db"] == 0.0 and metrics["serving_agreement"] == 1.0
    for name in ("sinr_side_by_side.png", "sinr_difference.png", "error_cdf.png"):
        assert (tmp_path / "cmp" / name).is_file()


def test_compare_known_offset_and_partial_overlap():
    rng = np.random.default_rng(0)
    power = rng.uniform(-100, -60, size=(2, 6, 8))
    a = make_channel_map(power)
    shifted = make_channel_map(power[:, 2:, 3:] + 1.5, x_m=a.x_m[3:], y_m=a.y_m[2:])
    m = compare_channels(a, shifted)
    assert m["common_cells"] == 4 * 5
    assert m["rx_power"]["bias_db"] == pytest.approx(-1.5) and m["rx_power"]["median_abs_db"] == pytest.approx(1.5)
    assert m["serving_agreement"] == 1.0 and m["rx_power"]["pearson"] == pytest.approx(1.0)


def test_compare_needs_common_cells():
    a = make_channel_map(np.zeros((1, 2, 2)) - 70)
    b = make_channel_map(np.zeros((1, 2, 2)) - 70, x_m=[1000.0, 1050.0])
    with pytest.raises(InputError, match="share no cell"):
        compare_channels(a, b)


PATHS_FILES = sorted(p for p in INSITE.rglob("*.p2m") if (parse_p2m_name(p) or ("", ""))[1] == "paths")


@pytest.mark.parametrize("path", PATHS_FILES, ids=lambda p: p.parent.name + "/" + p.name)
def test_every_real_paths_file_parses(path):
    from raytrace.paths import read_paths_p2m

    paths = read_paths_p2m(path)
    lines = _data_lines(path)
    assert paths.num_paths == sum(1 for l in lines if l.strip().startswith("Tx"))
    per_rx = [l.split() for l in lines[1:] if len(l.split()) == 2]
    assert int(lines[0]) == len({int(r) for r, _ in per_rx})  # number of receivers
    assert np.all(paths.num_interactions == [0 if s == "" else len(s.split("-")) for s in paths.interactions])
    assert np.all(paths.length_m > 0)


def test_paths_generations():
    from raytrace.paths import read_paths_p2m

    new = read_paths_p2m(ROSSLYN / "outputFilesExample" / "model.paths.t001_01.r002.p2m")  # 3.2: 8 fields
    assert new.num_paths == 250 and np.all(np.isnan(new.phase_deg))
    assert new.interactions[0] == "DS" and new.power_dbm[0] == pytest.approx(-142.549)
    np.testing.assert_allclose(new.vertices(0)[[0, -1]], [[746, 560, 42.5236], [839.232, 365.689, 32.2129]])
    la = read_paths_p2m(LA / "insite" / "study_area" / "insite.paths.t001_02.r003.p2m")  # 3.4: 9 fields
    assert np.isfinite(la.phase_deg).all()
    assert len(PATHS_FILES) >= 14


def test_truncated_paths_file(tmp_path):
    from raytrace.paths import read_paths_p2m

    lines = (ROSSLYN / "outputFilesExample" / "model.paths.t001_01.r002.p2m").read_text().splitlines()
    bad = tmp_path / "cut.paths.t001_01.r002.p2m"
    bad.write_text("\n".join(lines[:40]))
    with pytest.raises(InputError, match="truncated"):
        read_paths_p2m(bad)


@pytest.mark.parametrize("path", sorted(INSITE.rglob("*.p2m")), ids=lambda p: p.parent.name + "/" + p.name)
def test_every_real_p2m_file_parses(path):
    from raytrace.insite import PerPathTable, read_p2m

    result = read_p2m(path)
    if isinstance(result, PerPathTable):
        lines = _data_lines(path)
        heads = [l.split() for l in lines[1:] if len(l.split()) == 2]
        assert result.num_rx == int(lines[0]) == len(heads)
        assert len(result.rx) == sum(int(n) for _, n in heads)


def test_per_path_tables():
    from raytrace.insite import read_per_path_p2m

    old = read_per_path_p2m(INSITE / "lasseufpa__5gm-rwi-parsing" / "example" / "iter0.doa.t001_05.r006.p2m")
    assert old.num_rx == 15 and len(old.rx) == 15 * 25 and old.columns == ("phi_deg", "theta_deg", "power_dbm")
    np.testing.assert_allclose(old.values[0], [356.856, 85.985, -94.587])
    assert len(list(INSITE.rglob("*.p2m"))) >= 80


def _roundtrip(cm, folder):
    from raytrace.insite import write_insite_outputs

    write_insite_outputs(cm, folder)
    return import_insite(folder)


def test_round_trip_of_a_traced_map(tmp_path):
    from maps.procedural import procedural_city
    from raytrace.scenario import Grid, Scenario, Transmitter
    from raytrace.tracer import trace

    scenario = Scenario(grid=Grid(x0_m=100, y0_m=100, nx=9, ny=7, cell_m=100, altitude_m=20),
                        tx=(Transmitter("a", 170, 210, 5.0, 30.0), Transmitter("b", 810, 160, 5.0, 10.0)))
    cm = trace(procedural_city("pisa-like", seed=0), scenario, progress=False)
    assert np.isneginf(cm.rx_power_dbm).any()  # some links blocked: the round trip keeps them blocked
    back = _roundtrip(cm, tmp_path / "p2m")
    assert back.tx_names.tolist() == ["a", "b"] and (back.nx, back.ny) == (9, 7)
    np.testing.assert_array_equal(np.isfinite(back.rx_power_dbm), np.isfinite(cm.rx_power_dbm))
    reached = np.isfinite(cm.rx_power_dbm)
    np.testing.assert_allclose(back.rx_power_dbm[reached], cm.rx_power_dbm[reached], atol=1e-6)
    np.testing.assert_allclose(back.x_m, cm.x_m, atol=1e-6)
    np.testing.assert_allclose(back.tx_xyz_m, cm.tx_xyz_m, atol=1e-6)
    np.testing.assert_allclose(back.tx_power_dbm, cm.tx_power_dbm)
    assert back.frequency_hz == cm.frequency_hz and back.bandwidth_hz == cm.bandwidth_hz
    assert back.noise_dbm == pytest.approx(cm.noise_dbm) and float(back.z_m) == float(cm.z_m)
    np.testing.assert_allclose(back.sinr_db[np.isfinite(cm.sinr_db)], cm.sinr_db[np.isfinite(cm.sinr_db)], atol=1e-5)


def test_round_trip_of_points(tmp_path):
    cm = import_insite(ROSSLYN)
    back = _roundtrip(cm, tmp_path / "p2m")
    assert not back.is_grid
    np.testing.assert_allclose(back.points_xyz_m, cm.points_xyz_m, atol=1e-6)
    np.testing.assert_allclose(back.rx_power_dbm, cm.rx_power_dbm, atol=1e-6)


def test_trace_writes_p2m_from_the_cli(tmp_path, capsys, small_scenario_toml):
    code = main(["trace", "--city", "empty", "--scenario", str(small_scenario_toml), "--out", str(tmp_path / "c.npz"),
                 "--p2m-dir", str(tmp_path / "p2m")])
    assert code == 0 and json.loads(capsys.readouterr().out)["p2m_files"] == 3 * 3 + 2
    assert (tmp_path / "p2m" / "c.power.t001_01.r004.p2m").read_text().startswith("# <Transmitter Set: Tx: 1 a - Point 1>")


def test_paths_files_of_a_trace_read_back_into_the_same_paths(tmp_path):
    from maps.buildings import ground_plane
    from maps.city import city_from_parts
    from raytrace.insite import write_insite_outputs
    from raytrace.paths import read_paths_p2m
    from raytrace.scenario import Grid, Scenario, TracerSettings, Transmitter
    from raytrace.tracer import trace

    box = trimesh.creation.box([20.0, 60.0, 40.0])
    box.apply_translation([60.0, 0.0, 20.0])
    city = city_from_parts([(ground_plane(-300, -300, 300, 300), "concrete", -1), (box, "concrete", 0)], [40.0])
    scenario = Scenario(grid=Grid(x0_m=-100, y0_m=-100, nx=5, ny=4, cell_m=50, altitude_m=30),
                        tx=(Transmitter("a", 0.0, 0.0, 10.0, 20.0), Transmitter("b", 20.0, 90.0, 15.0, 10.0)),
                        tracer=TracerSettings(max_reflections=2))
    cm, paths = trace(city, scenario, progress=False, return_paths=True)
    written = write_insite_outputs(cm, tmp_path / "p2m", project="town", paths=paths)
    assert sum(".paths." in p.name for p in written) == 2
    for t in range(2):
        back = read_paths_p2m(tmp_path / "p2m" / f"town.paths.t001_{t + 1:02d}.r003.p2m", tx=t)
        mine = np.flatnonzero(paths.tx == t)
        assert back.num_paths == len(mine) and set(back.interactions) == {"", "R", "R-R"}
        key = lambda p, idx: np.array(sorted((int(p.rx[i]), float(p.delay_s[i])) for i in idx))  # noqa: E731
        a, b = key(back, range(back.num_paths)), key(paths, mine)
        np.testing.assert_array_equal(a[:, 0], b[:, 0])
        np.testing.assert_allclose(a[:, 1], b[:, 1], rtol=1e-6)
        # total power per receiver equals the map's (incoherent)
        total = np.full(20, -np.inf)
        for r in range(20):
            here = back.power_dbm[back.rx == r]
            total[r] = 10 * np.log10(np.sum(10 ** (here / 10))) if len(here) else -np.inf
        np.testing.assert_allclose(total, cm.rx_power_dbm[t].ravel(), atol=1e-3)
        np.testing.assert_allclose(np.sort(back.length_m), np.sort(paths.length_m[mine]), atol=1e-5)


def test_import_every_kth_receiver_from_the_cli(tmp_path, capsys):
    from sinroute.cli import main

    out = tmp_path / "la.npz"
    assert main(["import-insite", str(LA / "insite"), "--rx-set", "4", "--every", "4", "--out", str(out)]) == 0
    channel_map = ChannelMap.load(out)
    assert (channel_map.nx, channel_map.ny) == (21, 15) and channel_map.meta["subsampled"] == {"step": 4, "from": [81, 57]}

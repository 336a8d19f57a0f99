"""Trace what InSite traced: the DeepMIMO Los Angeles project, against its own exports."""

import json
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from infra.errors import InputError
from maps.buildings import ground_plane
from maps.city import city_from_parts, clip_city, drop_duplicate_faces
from raytrace.compare import compare_channels
from raytrace.insite import import_insite
from raytrace.insite_project import load_insite_project
from raytrace.paths import read_paths_p2m
from raytrace.tracer import trace
from sinroute.cli import main

from .conftest import SHARED

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


@pytest.fixture(scope="module")
def la_project():
    return load_insite_project(LA)


def test_the_project_becomes_a_scenario(la_project):
    city, scenario, info = la_project
    assert [t.name for t in scenario.tx] == ["BS1", "BS2", "BS3"]
    assert all(t.height_m == 6.0 and t.power_dbm == 0.0 and t.antenna == "isotropic" for t in scenario.tx)
    g = scenario.grid
    assert (g.nx, g.ny, g.cell_m, g.altitude_m) == (81, 57, 2.5, 2.0)
    assert scenario.radio.frequency_hz == 3.5e9 and scenario.radio.bandwidth_hz == 10e6
    assert scenario.radio.noise_figure_db == 3.0 and scenario.tracer.max_reflections == 3
    assert info["rx_set"] == 4 and len(info["features"]) == 3
    # roads.city repeats the walls of buildings.city: the copies go, the buildings' concrete stays
    assert any("repeat" in n for n in info["notes"]) and any("clipped" in n for n in info["notes"])
    assert "insite_itu_concrete_3_5_ghz" in city.materials and city.custom_materials["insite_itu_concrete_3_5_ghz"].thickness_m == 0.3
    # the study area is x -130..130, y -101..101: nothing of the city is left outside
    assert city.bounds_m[0, 0] >= -130.4 and city.bounds_m[1, 0] <= 129.9


def test_synthetic_against_real_on_a_subsampled_grid(la_project):
    """Every 4th receiver of the 81 x 57 grid (21 x 15), all three stations, up to 3 reflections."""
    city, scenario, _ = la_project
    grid = replace(scenario.grid, nx=21, ny=15, cell_m=10.0)
    synthetic, paths = trace(city, replace(scenario, grid=grid), progress=False, return_paths=True)
    real = import_insite(LA)
    metrics = compare_channels(synthetic, real)
    power = metrics["rx_power"]
    assert metrics["common_cells"] == 21 * 15
    assert power["median_abs_db"] < 3.0  # the goal, met on the full grid too (1.3 dB)
    assert power["pearson"] > 0.85
    # The line of sight is the same link by link: InSite's paths files against ours.
    index = (np.arange(15)[:, None] * 4 * 81 + np.arange(21)[None, :] * 4).ravel()  # subsampled -> full grid
    for t in range(3):
        insite = read_paths_p2m(next((LA / "insite" / "study_area").glob(f"insite.paths.t001_0{t + 1}.r004.p2m")))
        theirs = set(np.flatnonzero(np.isin(index, insite.rx[insite.interactions == ""])))
        ours = set(paths.rx[(paths.tx == t) & (paths.interactions == "")].tolist())
        assert len(theirs ^ ours) <= 0.03 * len(index), (t, len(theirs), len(ours))
    # Links only one tracer reaches: the receivers InSite reports no path for but sinroute reaches
    # by wall reflections (see the README); measured 14 % of the full grid's links.
    assert power["only_one_reaches"] < 0.2


def test_trace_insite_project_from_the_cli(tmp_path, capsys):
    out = tmp_path / "synth.npz"
    assert main(["trace", "--insite-project", str(LA), "--max-reflections", "1", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["num_tx"] == 3 and summary["grid"]["nx"] == 81 and out.is_file()
    assert any("repeat" in n for n in summary["insite_project_notes"])


@pytest.mark.parametrize("argv, needle", [
    (["--insite-project", "LA", "--city", "flat"], "either --insite-project or --city"),
    (["--insite-project", "/nonexistent"], "no such folder"),
    (["--rx-set", "2"], "--rx-set: only with --insite-project"),
    (["--max-reflections", "5"], "argument --max-reflections: '5': expected an integer from 0 to 3"),
])
def test_trace_insite_project_errors(tmp_path, capsys, argv, needle):
    argv = [str(LA) if a == "LA" else a for a in argv]
    out = tmp_path / "x.npz"
    assert main(["trace", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and not out.exists()


def test_a_folder_without_a_setup_is_refused(tmp_path):
    (tmp_path / "x.txrx").write_text("Format type:keyword version: 1.1.0\n")
    with pytest.raises(InputError, match=r"no \*\.setup file"):
        load_insite_project(tmp_path)


def test_drop_duplicate_faces_keeps_the_first_building():
    box = trimesh.creation.box([10.0, 10.0, 10.0])
    city = city_from_parts([(box, "concrete", 0), (box.copy(), "brick", 1),
                            (ground_plane(-50, -50, 50, 50), "concrete", -1)], [10.0, 10.0])
    clean, dropped = drop_duplicate_faces(city)
    assert dropped == 12 and clean.num_faces == 14
    assert set(clean.face_building.tolist()) == {0, -1}
    assert drop_duplicate_faces(clean)[1] == 0


def test_clip_city_cuts_faces_at_the_boundary():
    city = city_from_parts([(ground_plane(-100, -100, 100, 100), "concrete", -1)], [])
    clipped = clip_city(city, [[-50, -20], [50, -20], [50, 20], [-50, 20]])
    np.testing.assert_allclose(clipped.bounds_m[:, :2], [[-50, -20], [50, 20]])
    assert clipped.mesh.area == pytest.approx(100 * 40)
    with pytest.raises(InputError, match="convex"):
        clip_city(city, [[0, 0], [10, 0], [1, 1], [0, 10]])


def test_terrain_relative_heights_match_insite_on_rosslyn():
    """Rosslyn's .txrx gives heights against the terrain (Tx 5 m, Rx 1.59 m); InSite's own paths
    file puts the points at those heights above the .ter, which is what sinroute's ground is."""
    from maps.sources import city_from_sources
    from raytrace.tracer import ground_elevation_m

    project = SHARED / "data" / "insite" / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"
    city = city_from_sources([str(project / "Rosslyn.city"), str(project / "Rosslyn_DTED.ter")])
    paths = read_paths_p2m(project / "outputFilesExample" / "model.paths.t001_01.r002.p2m")
    tx = paths.vertices(0)[0]
    assert tx[2] - ground_elevation_m(city, tx[None, :2])[0] == pytest.approx(5.0, abs=0.01)
    receivers = np.unique(np.array([paths.vertices(i)[-1] for i in range(paths.num_paths)]).round(3), axis=0)
    above = receivers[:, 2] - ground_elevation_m(city, receivers[:, :2])
    assert np.sum(np.abs(above - 1.59) < 0.01) >= 9 and len(receivers) == 10


ROSSLYN_PROJECT = SHARED / "data" / "insite" / "lasseufpa__5gm-rwi-simulation" / "example" / "2018_02_04_insiteproject_ita"


def test_a_points_receiver_set_is_traced_as_points(tmp_path):
    from raytrace.insite import write_insite_outputs

    city, scenario, info = load_insite_project(ROSSLYN_PROJECT)
    assert len(scenario.rx) == 10 and scenario.rx[0].height_m == pytest.approx(1.59)
    assert scenario.tx[0].height_m == 5.0 and scenario.radio.frequency_hz == 60e9
    assert scenario.grid.antenna == "dipole" and scenario.tx[0].antenna == "dipole"
    assert any("points" in n for n in info["notes"]) and any("diffuse" in n for n in info["notes"])
    cm = trace(city, scenario, progress=False)
    assert not cm.is_grid and cm.rx_power_dbm.shape == (1, 1, 10)
    np.testing.assert_allclose(cm.points_xyz_m[:, 2] - np.array([p.height_m for p in scenario.rx]),
                               [37.57, 37.14, 36.74, 35.31, 38.32, 38.38, 38.31, 40.58, 38.17, 37.73], atol=0.01)
    # written as InSite outputs and read back: the same points and powers; compared point by point
    write_insite_outputs(cm, tmp_path / "p2m")
    back = import_insite(tmp_path / "p2m")
    np.testing.assert_allclose(back.points_xyz_m, cm.points_xyz_m, atol=1e-6)
    metrics = compare_channels(cm, back)
    assert metrics["common_cells"] == 10 and metrics["rx_power"]["median_abs_db"] < 1e-5
    grid_map = trace(city, replace(scenario, rx=()), progress=False)
    with pytest.raises(InputError, match="points and the other a grid"):
        compare_channels(cm, grid_map)


def test_points_trace_equals_one_cell_grids_at_the_same_places(la_project):
    from raytrace.scenario import Grid, RxPoint

    city, scenario, _ = la_project
    points = (RxPoint(-20.0, 5.0, 2.0), RxPoint(30.0, -40.0, 3.5), RxPoint(60.0, 20.0, 1.5))
    base = replace(scenario, tracer=replace(scenario.tracer, max_reflections=2))
    cm = trace(city, replace(base, rx=points), progress=False)
    for k, p in enumerate(points):
        one = trace(city, replace(base, grid=Grid(x0_m=p.x_m, y0_m=p.y_m, nx=1, ny=1, cell_m=1.0,
                                                  altitude_m=p.height_m)), progress=False)
        np.testing.assert_allclose(cm.rx_power_dbm[:, 0, k], one.rx_power_dbm[:, 0, 0], atol=1e-9)


def test_trace_at_the_receivers_of_an_export_keeps_their_ids(tmp_path, capsys):
    """``trace --receivers-from``: the receivers of a paths file (where its paths end) and of a
    power file (its rows) are the same ten points with the file's own numbers; a ChannelMap's
    cells are receivers too; a file in another frame is refused with the receiver named."""

    from raytrace.channelmap import ChannelMap
    from raytrace.receiver_points import receivers_from
    from sinroute.cli import main

    rosslyn = ROSSLYN_PROJECT
    outputs = rosslyn / "outputFilesExample"
    from_paths = receivers_from(outputs / "model.paths.t001_01.r002.p2m")
    from_power = receivers_from(outputs / "model.power.t001_01.r002.p2m")
    assert from_paths.ids.tolist() == from_power.ids.tolist() == list(range(1, 11))
    np.testing.assert_allclose(from_paths.xyz_m, from_power.xyz_m, atol=1e-3)
    out = tmp_path / "at.npz"
    assert main(["trace", "--insite-project", str(rosslyn), "--receivers-from",
                 str(outputs / "model.power.t001_01.r002.p2m"), "--out", str(out)]) == 0
    capsys.readouterr()
    traced = ChannelMap.load(out)
    assert traced.meta["receiver_ids"] == list(range(1, 11)) and not traced.is_grid
    np.testing.assert_allclose(traced.points_xyz_m, from_power.xyz_m, atol=1e-6)
    grid = tmp_path / "grid.npz"
    assert main(["trace", "--city", "flat", "--out", str(grid)]) == 0
    capsys.readouterr()
    cells = receivers_from(grid)
    assert len(cells.ids) == 400 and cells.xyz_m[0].tolist() == [25.0, 25.0, 150.0]
    low = tmp_path / "low.npz"  # the paper's grid at 2 m: below Rosslyn's ground, which lies higher
    assert main(["trace", "--city", "flat", "--scenario", str(_low_scenario(tmp_path)), "--out", str(low)]) == 0
    capsys.readouterr()
    code = main(["trace", "--insite-project", str(rosslyn), "--receivers-from", str(low), "--out",
                 str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "lies at or below the city's ground" in err and "is the file in this city's frame?" in err
    assert not (tmp_path / "x.npz").exists()


def _low_scenario(tmp_path):
    path = tmp_path / "low.toml"
    path.write_text('[grid]\nx0_m = 700.0\ny0_m = 400.0\nnx = 2\nny = 2\ncell_m = 50.0\naltitude_m = 1.0\n'
                    '[[tx]]\nname = "a"\nx_m = 0.0\ny_m = 0.0\n')
    return path

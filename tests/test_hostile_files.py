"""Files made to break a reader: damaged zips, numbers past every limit, fields of the wrong type,
checkpoints and configs that were edited, outputs that are one file under two names. Each gets
exit status 2 and one line ``sinroute: error: ...`` naming the file or key; valid but odd text
just works. Every input is made here, in tmp_path."""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.conftest import ROOT, make_channel_map
from tests.test_cli_bad_inputs import one_error_line, run, snapshot


@pytest.fixture
def good(tmp_path):
    rng = np.random.default_rng(0)
    place = {"source": "test", "crs": "EPSG:32632", "origin": [612000.0, 4840000.0]}
    return make_channel_map(rng.uniform(-90, -60, (2, 5, 6)), meta=place).save(tmp_path / "good.npz")


def _rewrite_meta(src, dst, edit):
    fields = dict(np.load(src))
    meta = json.loads(str(fields["meta"]))
    edit(meta)
    fields["meta"] = np.array(json.dumps(meta))
    np.savez(dst, **fields)
    return dst


def test_a_damaged_zip_directory_is_one_line(tmp_path, capsys, good):
    data = bytearray(good.read_bytes())
    at = data.rfind(b"PK\x01\x02")
    data[at + 4:at + 46] = b"\xff" * 42
    broken = tmp_path / "broken.npz"
    broken.write_bytes(bytes(data))
    for argv in (["info", broken], ["plan", broken, "--start", "0,0", "--goal", "5,4"]):
        code, _, err = run(capsys, argv)
        assert code == 2 and str(broken) in one_error_line(err)


def test_integers_past_pythons_digit_limit_are_one_line(tmp_path, capsys, good):
    huge = _rewrite_meta(good, tmp_path / "huge.npz", lambda m: m.update(note=0))
    text = huge.read_bytes()
    fields = dict(np.load(huge))
    fields["meta"] = np.array(str(fields["meta"]).replace('"note": 0', '"note": ' + "9" * 5000))
    np.savez(huge, **fields)
    assert text != huge.read_bytes()
    code, _, err = run(capsys, ["info", huge])
    assert code == 2 and "meta" in one_error_line(err)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("9" * 5000 + ",2,3,4\n")
    code, _, err = run(capsys, ["compare", good, good, "--pairs", pairs, "--out", tmp_path / "o"])
    assert code == 2 and "pairs.txt" in one_error_line(err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("tracer", ["x", [1], {"mechanisms": 5}])
def test_meta_fields_of_the_wrong_type_never_reach_the_code(tmp_path, capsys, good, tracer):
    odd = _rewrite_meta(good, tmp_path / "odd.npz", lambda m: m.update(tracer=tracer))
    code, out, err = run(capsys, ["compare-channels", odd, good, "--out", tmp_path / "o"])
    assert "Traceback" not in err
    if code != 0:
        assert code == 2 and "meta.tracer" in one_error_line(err)


def test_plan_cells_past_any_grid_are_refused_by_export(tmp_path, capsys, good):
    plan = tmp_path / "q.json"
    plan.write_text('{"method": "x", "path": [[18446744073709551616, 0], [1, 0]]}')
    code, _, err = run(capsys, ["export", plan, "--map", good, "--geojson", tmp_path / "o.geojson"])
    assert code == 2 and "q.json" in one_error_line(err)
    assert not (tmp_path / "o.geojson").exists()


def test_a_pairs_file_in_latin1_is_read(tmp_path, capsys, good):
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes("# départ et arrivée\r\n0,0,5,4\r\n".encode("latin-1"))
    code, out, err = run(capsys, ["compare", good, good, "--pairs", pairs, "--out", tmp_path / "o"])
    assert code == 0, err


def test_two_outputs_that_are_one_file_are_refused(tmp_path, capsys, good):
    plan = tmp_path / "p.json"
    code, out, _ = run(capsys, ["plan", good, "--start", "0,0", "--goal", "5,4"])
    assert code == 0
    plan.write_text(out)
    (tmp_path / "a.geojson").write_text("x")
    (tmp_path / "b.kml").symlink_to(tmp_path / "a.geojson")
    before = snapshot(tmp_path)
    code, _, err = run(capsys, ["export", plan, "--map", good, "--geojson", tmp_path / "a.geojson",
                                "--kml", tmp_path / "b.kml"])
    assert code == 2 and "a.geojson" in one_error_line(err)
    assert snapshot(tmp_path) == before and (tmp_path / "a.geojson").read_text() == "x"


def test_geojson_with_nan_coordinates_is_one_line(tmp_path, capsys):
    area = tmp_path / "city.geojson"
    area.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"height": 10},
        "geometry": {"type": "Polygon", "coordinates": [[[0, 0], ["NaN", 0], [0.001, 0.001], [0, 0]]]}}]})
        .replace('"NaN"', "NaN"))
    code, _, err = run(capsys, ["city", "--from", area, "--out", tmp_path / "c.glb"])
    assert code == 2 and "city.geojson" in one_error_line(err)
    assert not (tmp_path / "c.glb").exists()


def test_a_mesh_beyond_any_city_is_refused_before_it_is_written(tmp_path, capsys):
    mesh = tmp_path / "far.obj"
    mesh.write_text("v 1e300 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n")
    code, _, err = run(capsys, ["city", "--from", mesh, "--out", tmp_path / "o.glb"])
    assert code == 2 and "far.obj" in one_error_line(err) and "1e+07" in err
    assert not (tmp_path / "o.glb").exists()


@pytest.mark.parametrize("text, needle", [
    ("[[plans]]\nmethod = 'exact'\n", "plans"),
    ("preset = 5\n", "preset"),
])
def test_sweep_files_of_the_wrong_shape_are_one_line(tmp_path, capsys, text, needle):
    sweep = tmp_path / "s.toml"
    sweep.write_text(text)
    code, _, err = run(capsys, ["sweep", sweep, "--out", tmp_path / "o"])
    assert code == 2 and needle in one_error_line(err)
    assert not (tmp_path / "o").exists()


def test_an_option_that_would_do_nothing_is_refused(tmp_path, capsys):
    code, _, err = run(capsys, ["demo", "--no-train", "--episodes", "3", "--out", tmp_path / "d"])
    assert code == 2 and "--episodes" in one_error_line(err)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("flag", ["--version", "--help"])
def test_help_nobody_received_is_not_exit_0(flag):
    with open(os.devnull if not os.path.exists("/dev/full") else "/dev/full", "w") as full:
        result = subprocess.run([sys.executable, "-m", "sinroute", flag], cwd=ROOT, stdout=full,
                                stderr=subprocess.PIPE, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert one_error_line(result.stderr)


def test_a_refused_command_says_its_error_and_nothing_else(tmp_path):
    result = subprocess.run([sys.executable, "-m", "sinroute", "scenario", "--default", "--out", "/dev/full"],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2 and "wrote" not in result.stderr
    assert "/dev/full" in one_error_line(result.stderr)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A short ddqn run on a 6 x 5 map, to edit its files."""
    from sinroute.cli import main

    tmp = tmp_path_factory.mktemp("trained")
    channels = make_channel_map(np.random.default_rng(1).uniform(-90, -60, (2, 5, 6))).save(tmp / "m.npz")
    assert main([str(a) for a in ["train", channels, "--start", "0,4", "--goal", "5,0", "--episodes", "6",
                                  "--algo", "ddqn", "--out", tmp / "run"]]) == 0
    return tmp / "run"


def _edited_run(trained, tmp_path, edit_state=None, edit_config=None):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    if edit_state:
        state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
        edit_state(state)
        torch.save(state, run_dir / "checkpoint.pt")
    if edit_config:
        config = json.loads((run_dir / "config.json").read_text())
        edit_config(config)
        (run_dir / "config.json").write_text(json.dumps(config))
    return run_dir


@pytest.mark.parametrize("edit", [
    lambda s: s["agent"].update(position=-5),
    lambda s: s["agent"].update(buffer="x"),
    lambda s: s["vec"].update(cell=torch.full_like(torch.as_tensor(s["vec"]["cell"]), 10 ** 6)),
    lambda s: s["counters"].update(episodes=-1),
    lambda s: s.update(metrics="rows"),
])
def test_an_edited_checkpoint_is_refused_and_the_run_left_as_it_was(trained, tmp_path, capsys, edit):
    run_dir = _edited_run(trained, tmp_path, edit_state=edit)
    before = {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}
    code, _, err = run(capsys, ["train", "--resume", run_dir, "--episodes", "8"])
    assert code == 2 and "checkpoint.pt" in one_error_line(err)
    assert {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()} == before


@pytest.mark.parametrize("key, value", [("algo", ["ddqn"]), ("algo", {"a": 1}), ("algo", 5),
                                        ("run_format", 8.0), ("run_format", "8")])
def test_a_config_of_the_wrong_type_is_one_line(trained, tmp_path, capsys, key, value):
    run_dir = _edited_run(trained, tmp_path, edit_config=lambda c: c.update({key: value}))
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "config.json" in one_error_line(err)
    code, _, err = run(capsys, ["plan", trained.parent / "m.npz", "--method", "policy", "--policy", run_dir])
    assert "Traceback" not in err  # plan reads policy.pt, which still holds the run's own settings


def test_pareto_between_cells_buildings_separate_is_one_line(tmp_path, capsys):
    blocked = np.zeros((5, 6), dtype=bool)
    blocked[:, 3] = True  # a wall from edge to edge
    walled = make_channel_map(np.random.default_rng(2).uniform(-90, -60, (2, 5, 6)), blocked=blocked)
    walled = walled.save(tmp_path / "walled.npz")
    code, _, err = run(capsys, ["pareto", walled, "--start", "0,0", "--goal", "5,4", "--out", tmp_path / "o"])
    assert code == 2 and "cannot be reached" in one_error_line(err)
    assert not (tmp_path / "o").exists()


def test_a_glb_whose_header_lies_about_its_length_is_one_line(tmp_path, capsys):
    import struct

    from sinroute.cli import main

    glb = tmp_path / "c.glb"
    assert main(["city", "--preset", "pisa-like", "--out", str(glb)]) == 0
    data = bytearray(glb.read_bytes())
    data[8:12] = struct.pack("<I", 2 ** 32 - 16)
    glb.write_bytes(bytes(data))
    for argv in (["info", glb], ["city", "--from", glb, "--out", tmp_path / "o.glb"]):
        code, _, err = run(capsys, argv)
        assert code == 2 and "c.glb" in one_error_line(err) and "length" in err
    assert not (tmp_path / "o.glb").exists()


def test_osm_xml_that_inflates_past_the_bound_is_refused_before_it_is_kept(tmp_path, capsys, monkeypatch):
    import gzip

    import maps.osm

    monkeypatch.setattr(maps.osm, "MAX_OSM_XML_BYTES", 1 << 16)
    bomb = tmp_path / "x.osm.gz"
    with gzip.open(bomb, "wb") as handle:
        handle.write(b"<osm version='0.6'>" + b" " * (1 << 20) + b"</osm>")
    assert bomb.stat().st_size < 1 << 16
    code, _, err = run(capsys, ["city", "--from", bomb, "--out", tmp_path / "o.glb"])
    assert code == 2 and "x.osm.gz" in one_error_line(err) and ".osm.pbf" in err


def test_an_error_after_a_progress_bar_starts_a_line_of_its_own(capsys, monkeypatch):
    from tqdm.auto import tqdm

    from sinroute.cli import _say, _unraisable

    bar = tqdm(total=10, desc="work")
    bar.update(3)
    _say("sinroute: interrupted")
    err = capsys.readouterr().err
    assert "\nsinroute: interrupted\n" in err.replace("\r", "\n")
    assert err.splitlines()[-1] == "sinroute: interrupted"
    # a bar closed, but not to the end of its line (interrupted inside its own close)
    import sinroute.cli as cli

    tracking = cli._LineTracking(sys.stderr)
    monkeypatch.setattr(sys, "stderr", tracking)
    tracking.write("\rwork:  30%|###       | 3/10")
    _say("sinroute: interrupted")
    assert capsys.readouterr().err.endswith("3/10\nsinroute: interrupted\n")
    seen, delivered = [], []
    hook = _unraisable(seen.append, delivered.append)

    class Info:
        exc_value = KeyboardInterrupt()

    hook(Info)  # an interrupt inside a finaliser is not dropped: the signal comes again
    assert seen == [] and delivered == [signal.SIGINT]
    Info.exc_value = ValueError("x")
    hook(Info)
    assert seen == [Info] and delivered == [signal.SIGINT]


def test_an_option_is_taken_only_as_written_in_full(tmp_path, capsys, good):
    code, _, err = run(capsys, ["plan", good, "--start", "0,0", "--goal", "5,4", "--out", tmp_path / "p.json"])
    assert code == 2 and "unrecognized arguments: --out" in one_error_line(err)  # not --outage-threshold-db
    assert not (tmp_path / "p.json").exists()

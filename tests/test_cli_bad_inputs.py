"""Bad input, command by command: exit status 2, one line ``sinroute: error: ...`` naming the
file or flag, no traceback, and no file left behind. Every input is made here, in tmp_path."""

import json
import os
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from raytrace.channelmap import ChannelMap
from sinroute.cli import main
from tests.conftest import ROOT, SHARED, make_channel_map

LA = SHARED / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"


def run(capsys, argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("sinroute: error: ") and "Traceback" not in err, err
    return lines[0]


def snapshot(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _save_raw(path, **fields):
    """An .npz with the fields of a good map, some replaced or removed (value None)."""
    good = make_channel_map(np.full((2, 3, 4), -70.0))
    arrays = {name: getattr(good, name) for name in ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_names", "tx_xyz_m",
                                                     "tx_power_dbm")}
    arrays.update({name: np.float64(getattr(good, name)) for name in ("frequency_hz", "bandwidth_hz",
                                                                      "noise_figure_db", "noise_dbm")})
    arrays["schema_version"] = np.int64(1)
    arrays["meta"] = np.array(json.dumps({"source": "test"}))
    for name, value in fields.items():
        if value is None:
            arrays.pop(name)
        else:
            arrays[name] = value
    np.savez(path, **arrays)
    return path


BAD_MAPS = {
    "noise_nan": (dict(noise_dbm=np.float64(np.nan)), "noise_dbm"),
    "noise_inf": (dict(noise_dbm=np.float64(np.inf)), "noise_dbm"),
    "frequency_nan": (dict(frequency_hz=np.float64(np.nan)), "frequency_hz"),
    "frequency_negative": (dict(frequency_hz=np.float64(-28e9)), "frequency_hz"),
    "frequency_array": (dict(frequency_hz=np.array([28e9, 3e9])), "frequency_hz"),
    "bandwidth_zero": (dict(bandwidth_hz=np.float64(0.0)), "bandwidth_hz"),
    "power_huge": (dict(rx_power_dbm=np.full((2, 3, 4), 1e300)), "rx_power_dbm"),
    "power_nan": (dict(rx_power_dbm=np.full((2, 3, 4), np.nan)), "rx_power_dbm"),
    "x_nan": (dict(x_m=np.array([25.0, np.nan, 125.0, 175.0])), "x_m"),
    "schema_text": (dict(schema_version=np.array("one")), "schema_version"),
    "schema_2": (dict(schema_version=np.int64(99)), "schema_version 99"),
    "meta_list": (dict(meta=np.array("[1, 2]")), "meta"),
    "meta_broken": (dict(meta=np.array("{not json")), "meta is not JSON"),
    "no_tx": (dict(rx_power_dbm=np.zeros((0, 3, 4)), tx_names=np.zeros(0, dtype=str), tx_xyz_m=np.zeros((0, 3)),
                   tx_power_dbm=np.zeros(0)), "at least one transmitter"),
    "missing_field": (dict(noise_dbm=None), "missing field"),
}


@pytest.fixture
def maps(tmp_path):
    good = make_channel_map(np.random.default_rng(0).uniform(-90, -60, (2, 5, 6))).save(tmp_path / "good.npz")
    one = make_channel_map(np.full((1, 1, 1), -70.0)).save(tmp_path / "one.npz")
    paths = {"good": good, "one": one}
    for name, (fields, _) in BAD_MAPS.items():
        paths[name] = _save_raw(tmp_path / f"{name}.npz", **fields)
    (tmp_path / "truncated.npz").write_bytes(good.read_bytes()[:300])
    paths["truncated"] = tmp_path / "truncated.npz"
    return paths


@pytest.mark.parametrize("name", sorted(BAD_MAPS))
def test_bad_channel_maps_are_refused_by_every_reader(tmp_path, capsys, maps, name):
    before = snapshot(tmp_path)
    for argv in (["info", maps[name]], ["plan", maps[name], "--json", tmp_path / "p.json"],
                 ["pareto", maps[name], "--out", tmp_path / "pareto"],
                 ["train", maps[name], "--out", tmp_path / "run", "--episodes", "1"]):
        code, _, err = run(capsys, argv)
        line = one_error_line(err)
        assert code == 2 and str(maps[name]) in line and BAD_MAPS[name][1] in line, line
    assert snapshot(tmp_path) == before


ARGV_CASES = [
    # (argv, needle); {good}, {one}, {tmp} are replaced
    (["plan", "{good}", "--w-handover-s", "1e308"], "argument --w-handover-s"),
    (["plan", "{good}", "--speed-mps", "1e-308"], "argument --speed-mps"),
    (["plan", "{good}", "--speed-mps", "nan"], "argument --speed-mps"),
    (["plan", "{good}", "--sinr-floor-db", "-inf"], "argument --sinr-floor-db"),
    (["plan", "{good}", "--method", "vi", "--gamma", "2"], "argument --gamma"),
    (["plan", "{good}", "--method", "vi", "--gamma", "nan"], "argument --gamma"),
    (["plan", "{good}", "--method", "vi", "--gamma", "-0.5"], "argument --gamma"),
    (["plan", "{good}", "--method", "vi", "--max-steps", "-1"], "argument --max-steps"),
    (["plan", "{good}", "--method", "vi", "--max-steps", "1000000000000"], "argument --max-steps"),
    (["plan", "{good}", "--method", "vi", "--goal-bonus", "nan"], "argument --goal-bonus"),
    (["plan", "{good}", "--gamma", "0.5"], "--gamma: these options set up --method vi"),
    (["plan", "{good}", "--policy", "{tmp}"], "--policy: only with --method policy"),
    (["plan", "{good}", "--start", "9,0"], "--start: 9,0 is outside the grid"),
    (["plan", "{good}", "--start", "1,2,3,4"], "argument --start"),
    (["plan", "{good}", "--json", "{tmp}/p.txt"], "--json: the file type must be one of .json"),
    (["plan", "{good}", "--json", "{tmp}"], "is a folder"),
    (["plan", "{good}", "--json", "{tmp}/good.npz/p.json"], "is a file, not a folder"),
    (["plan", "{good}", "--json", "-", "--png", "-"], "only one output can go to standard output"),
    (["plan", "{good}", "--json", "{tmp}/ok.json", "--png", "{tmp}/good.npz/p.png"], "is a file, not a folder"),
    (["plan", "{tmp}/nothing.npz"], "no such file"),
    (["plan", "{tmp}"], "is a folder"),
    (["train", "{good}", "--out", "{tmp}/run", "--episodes", "0"], "argument --episodes"),
    (["train", "{good}", "--out", "{tmp}/run", "--seed", "-1"], "argument --seed"),
    (["train", "{one}", "--out", "{tmp}/run"], "single cell"),
    (["train", "{good}", "--out", "{tmp}/run", "--algo", "ddqn", "--preset", "paper"], "--preset: the paper states"),
    (["train", "{good}", "--out", "{tmp}/run", "--algo", "ddqn", "--critic", "replay"], "use it with --algo ac"),
    (["train", "{good}", "--out", "{tmp}/run", "--critic", "replay", "--preset", "paper"], "--critic: the paper's"),
    (["train", "{good}", "--out", "{tmp}/run", "--critic", "offline"], "argument --critic"),
    (["train", "--resume", "{tmp}/run", "--critic", "online"], "--resume continues a run"),
    (["train", "{good}", "--out", "{tmp}/run", "--start", "1,0", "--goal", "1,0"], "the start and the goal are the same"),
    (["train", "--resume", "{tmp}/run", "--seed", "3"], "--resume continues a run"),
    (["train", "--resume", "{tmp}/run", "--learners", "2"], "--resume continues a run"),
    (["train", "{good}", "--out", "{tmp}/run", "--learners", "0"], "argument --learners"),
    (["train", "{good}", "--out", "{tmp}/run", "--learners", "9"], "argument --learners"),
    (["train", "{good}", "--out", "{tmp}/run", "--algo", "ddqn", "--learners", "2"], "the actor-critic's; use it with --algo ac"),
    (["train", "--resume", "{tmp}/good.npz"], "not a training run"),
    (["compare", "{good}", "{good}", "--random-pairs", "0", "--out", "{tmp}/c"], "argument --random-pairs"),
    (["compare", "{good}", "{good}", "--random-pairs", "-5", "--out", "{tmp}/c"], "argument --random-pairs"),
    (["compare", "{good}", "{good}", "--random-pairs", "100000000", "--out", "{tmp}/c"], "argument --random-pairs"),
    (["compare", "{one}", "{one}", "--random-pairs", "3", "--out", "{tmp}/c"], "single cell"),
    (["compare", "{good}", "{good}", "--seed", "3", "--out", "{tmp}/c"], "--seed: only with --random-pairs"),
    (["compare", "{good}", "{good}", "--pairs", "{tmp}/pairs.txt", "--out", "{tmp}/c"], "pairs.txt: line 3: goal 9,0"),
    (["pareto", "{good}", "--out", "{tmp}/good.npz"], "is a file"),
    (["city", "--from", "x.geojson", "--size-m", "100", "--out", "{tmp}/c.glb"], "--size-m: only with --center"),
    (["city", "--from", "x.geojson", "--preset", "pisa-like", "--out", "{tmp}/c.glb"], "remove --preset"),
    (["city", "--bbox", "7,43,8,44", "--out", "{tmp}/c.glb"], "read a city with --from"),
    (["city", "--from", "x.osm", "--crs", "EPSG:32632", "--out", "{tmp}/c.glb"], "GeoJSON sources only"),
    (["trace", "--city", "flat", "--seed", "3", "--out", "{tmp}/t.npz"], "--seed: only with a procedural --city"),
    (["trace", "--city", "empty", "--scenario", "{tmp}/huge.toml", "--out", "{tmp}/t.npz"], "GB of memory"),
    (["trace", "--city", "empty", "--scenario", "{tmp}/rays.toml", "--out", "{tmp}/t.npz"], "GB of memory"),
    (["trace", "--city", "empty", "--scenario", "{tmp}/s.toml", "--out", "{tmp}/t.npz", "--p2m-dir", "{tmp}/foreign"],
     "holds files sinroute did not write"),
    (["trace", "--city", "empty", "--scenario", "{tmp}/s.toml", "--out", "{tmp}/s.toml"], "--out: the file type"),
    (["scenario", "--check", "{tmp}/s.toml", "--out", "{tmp}/s.toml"], "is an input of this command"),
    (["scenario", "--check", "{tmp}/bom.toml"], "bom.toml: not valid TOML"),
    (["demo", "--city", "atlantis", "--out", "{tmp}/demo"], "--city: not a file and not a known city"),
    (["demo", "--no-train", "--scenario", "{tmp}/s.toml", "--out", "{tmp}/foreign"], "holds files sinroute did not write"),
    (["import-insite", "{tmp}/foreign", "--out", "{tmp}/foreign/x.npz"], "inside the input folder"),
]


@pytest.fixture
def inputs(tmp_path, maps):
    (tmp_path / "pairs.txt").write_text("# start, goal\n0,0,3,4\n1,1,9,0\n")
    scenario = '[grid]\nnx = 3\nny = 2\ncell_m = 100.0\n[[tx]]\nname = "a"\nx_m = 10.0\ny_m = 20.0\n'
    (tmp_path / "s.toml").write_text(scenario)
    (tmp_path / "huge.toml").write_text(scenario.replace("nx = 3\nny = 2", "nx = 4096\nny = 4096"))
    (tmp_path / "rays.toml").write_text(scenario + "[tracer]\nrays_per_tx = 100000000\n")
    (tmp_path / "bom.toml").write_bytes(b"\xff\xfe" + scenario.encode("utf-16-le"))
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "insite.pl.t001_01.r004.p2m").write_text("# real data\n1 0 0 0 1 100\n")
    return maps


@pytest.mark.parametrize("argv, needle", ARGV_CASES, ids=[" ".join(a[:3]) + f" [{i}]" for i, (a, _) in
                                                          enumerate(ARGV_CASES)])
def test_bad_arguments_get_one_line_and_leave_nothing(tmp_path, capsys, monkeypatch, inputs, argv, needle):
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("{good}", str(inputs["good"])).replace("{one}", str(inputs["one"])).replace("{tmp}", str(tmp_path))
            for a in argv]
    before = snapshot(tmp_path)
    code, _, err = run(capsys, argv)
    line = one_error_line(err)
    assert code == 2 and needle in line, line
    assert snapshot(tmp_path) == before


def test_an_existing_run_is_refused_without_resume_or_force(tmp_path, capsys, small_scenario_toml):
    channels = tmp_path / "m.npz"
    assert run(capsys, ["trace", "--city", "empty", "--scenario", small_scenario_toml, "--out", channels])[0] == 0
    run_dir = tmp_path / "run"
    base = ["train", channels, "--start", "0,4", "--goal", "5,0", "--episodes", "20", "--out", run_dir]
    assert run(capsys, [*base, "--algo", "ddqn"])[0] == 0
    config = (run_dir / "config.json").read_text()
    code, _, err = run(capsys, [*base, "--algo", "ac", "--seed", "5"])
    assert code == 2 and "holds a training run" in one_error_line(err) and "--resume" in err
    assert (run_dir / "config.json").read_text() == config  # untouched
    code, out, _ = run(capsys, [*base, "--algo", "ac", "--learners", "1", "--force"])
    assert code == 0 and json.loads(out)["algo"] == "ac"
    # a run killed before its first checkpoint: config.json only
    (run_dir / "checkpoint.pt").unlink()
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "has no checkpoint.pt" in one_error_line(err) and "--force" in err
    # a checkpoint of another algorithm beside this config
    other = tmp_path / "other"
    assert run(capsys, ["train", channels, "--start", "0,4", "--goal", "5,0", "--episodes", "20", "--algo", "ddqn",
                        "--out", other])[0] == 0
    shutil.copy(other / "checkpoint.pt", run_dir / "checkpoint.pt")
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "mixes two runs" in one_error_line(err)
    # broken files
    (run_dir / "checkpoint.pt").write_bytes(b"PK\x03\x04 truncated")
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "not a readable checkpoint" in one_error_line(err)
    (run_dir / "config.json").write_text('{"algo": "ac", "run_format": 2, "episodes": "many"}')
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "config.json" in one_error_line(err)
    (run_dir / "config.json").write_text("{truncated")
    code, _, err = run(capsys, ["train", "--resume", run_dir])
    assert code == 2 and "not valid JSON" in one_error_line(err)


class _Crafted:
    """Runs a shell command when unpickled."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _policy_payload(channels, **weights):
    """What sinroute's policy.pt holds, for a 2-input MLP, with some weights replaced."""
    from dataclasses import asdict

    from planner.env_config import EnvConfig
    from planner.networks import mlp
    from planner.run_files import RUN_FORMAT

    state = {**mlp(2, 4, (16,)).state_dict(), **weights}
    return {"run_format": RUN_FORMAT, "algo": "ddqn", "env": asdict(EnvConfig(channel_map=str(channels))),
            "obs_dim": 2, "num_actions": 4, "hidden": [16], "fourier": 0, "state_dict": state}


@pytest.mark.parametrize("payload", ["crafted", "garbage", "truncated", "wrong_fields", "sparse", "meta", "nan"])
def test_policies_are_loaded_without_running_code(tmp_path, capsys, maps, payload):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    marker = tmp_path / "pwned"
    policy = run_dir / "policy.pt"
    if payload in ("sparse", "meta", "nan"):
        weight = {"sparse": torch.eye(16, 2).to_sparse(), "meta": torch.empty(16, 2, device="meta"),
                  "nan": torch.full((16, 2), float("nan"))}[payload]
        torch.save(_policy_payload(maps["good"], **{"0.weight": weight}), policy)
    elif payload == "crafted":
        torch.save({"run_format": 2, "algo": "ac", "state_dict": _Crafted(marker)}, policy)
    elif payload == "garbage":
        policy.write_bytes(np.random.default_rng(0).bytes(2000))
    elif payload == "truncated":
        torch.save({"run_format": 2, "algo": "ac", "weights": torch.zeros(1000)}, policy)
        policy.write_bytes(policy.read_bytes()[:500])
    else:
        torch.save({"run_format": 2, "algo": "ac", "obs_dim": "two"}, policy)
    code, _, err = run(capsys, ["plan", maps["good"], "--method", "policy", "--policy", run_dir])
    line = one_error_line(err)
    assert code == 2 and str(policy) in line
    assert not marker.exists(), "the crafted pickle ran its command"
    if payload == "crafted":
        assert "refused" in line and "never runs code" in line


def test_an_insite_project_is_never_written_into(tmp_path, capsys):
    project = tmp_path / "la"
    shutil.copytree(LA, project)
    before = snapshot(project)
    study_area = next(p.parent for p in project.rglob("*.p2m"))
    code, _, err = run(capsys, ["trace", "--insite-project", project, "--max-reflections", "0",
                                "--out", tmp_path / "synth.npz", "--p2m-dir", study_area, "--force"])
    assert code == 2 and "inside the input folder" in one_error_line(err)
    assert snapshot(project) == before and not (tmp_path / "synth.npz").exists()


def test_import_without_setup_names_the_flags(tmp_path, capsys):
    export = tmp_path / "export"
    shutil.copytree(LA, export)
    for setup in export.rglob("*.setup"):
        setup.unlink()
    code, _, err = run(capsys, ["import-insite", export, "--out", tmp_path / "x.npz"])
    line = one_error_line(err)
    assert code == 2 and "--frequency-hz" in line and "--bandwidth-hz" in line
    code, out, _ = run(capsys, ["import-insite", export, "--out", tmp_path / "x.npz", "--frequency-hz", "3.5e9",
                                "--bandwidth-hz", "10e6"])
    assert code == 0 and json.loads(out)["frequency_hz"] == 3.5e9


def test_a_broken_pipe_is_not_a_traceback(tmp_path):
    result = subprocess.run(f"{sys.executable} -m sinroute scenario --default | head -1", shell=True, cwd=ROOT,
                            capture_output=True, text=True)
    assert result.stdout.strip() == "# sinroute scenario" and "Traceback" not in result.stderr


def test_sigterm_removes_temporary_files(tmp_path, small_scenario_toml):
    """A training stopped by SIGTERM exits 143 and leaves no temporary file in its run, nor any of
    the processes its two learners (the default here) train in."""
    channels = tmp_path / "m.npz"
    assert main(["trace", "--city", "empty", "--scenario", str(small_scenario_toml), "--out", str(channels)]) == 0
    process = subprocess.Popen([sys.executable, "-m", "sinroute", "train", str(channels), "--out", str(tmp_path / "r"),
                                "--episodes", "1000000", "--start", "0,4", "--goal", "5,0"], cwd=ROOT,
                               stderr=subprocess.PIPE, text=True)
    deadline = 600  # a liveness bound only: the loop ends as soon as the learners have started
    import time

    started = time.time()
    while not (tmp_path / "r" / "learners" / "1" / "config.json").exists() and time.time() - started < deadline:
        time.sleep(0.2)
    children = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout.split()
    assert len(children) >= 2  # the learners' processes
    process.terminate()
    _, err = process.communicate(timeout=600)  # a liveness bound: SIGTERM ends it at once
    assert process.returncode == 143 and "terminated" in err and "Traceback" not in err
    assert not [p for p in (tmp_path / "r").rglob("*") if "sinroute-tmp" in p.name]
    for _ in range(600):  # the pool's processes end with the command (a liveness bound of 60 s)
        if not any(os.path.exists(f"/proc/{pid}") for pid in children):
            break
        time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{pid}") for pid in children)


def test_commands_start_without_a_writable_cache(tmp_path):
    """A read-only install with no home: numba cannot cache beside the code; sinroute still runs."""
    copy = tmp_path / "install"
    for package in ("infra", "maps", "raytrace", "planner", "sinroute"):
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    (copy / "raytrace" / "__pycache__").write_text("a file where numba wants a folder")
    home_file = tmp_path / "home"
    home_file.write_text("")
    env = {**os.environ, "PYTHONPATH": str(copy), "HOME": str(home_file), "TMPDIR": str(home_file),
           "PYTHONDONTWRITEBYTECODE": "1", "XDG_CACHE_HOME": str(home_file)}
    env.pop("NUMBA_CACHE_DIR", None)
    for argv in (["--help"], ["scenario", "--default"]):
        result = subprocess.run([sys.executable, "-m", "sinroute", *argv], cwd=tmp_path, env=env, capture_output=True,
                                text=True)
        assert result.returncode == 0, result.stderr
    # a kernel compiled as the tracer's are, in a package where numba finds no cache it can write
    # (the tracer's own take minutes to compile without one: compile_kernel is what they share)
    (copy / "raytrace" / "probe_kernel.py").write_text(
        "from infra.jit import compile_kernel\n\n\n@compile_kernel()\ndef twice(x):\n    return 2 * x\n")
    result = subprocess.run([sys.executable, "-c", "from raytrace.probe_kernel import twice; print(twice(21))"],
                            cwd=tmp_path, env=env, capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "42", result.stderr


def test_npz_of_another_kind_is_not_a_traceback(tmp_path, capsys):
    odd = tmp_path / "odd.npz"
    with zipfile.ZipFile(odd, "w") as archive:
        archive.writestr("schema_version.npy", b"\x93NUMPY garbage")
    code, _, err = run(capsys, ["info", odd])
    assert code == 2 and str(odd) in one_error_line(err)
    assert ChannelMap  # the reader under test


def _npz_with_header(path, name, shape, dtype="<f8", data=b""):
    """An .npz whose member ``name`` declares ``shape`` in its .npy header but holds ``data``."""
    good = make_channel_map(np.full((2, 3, 4), -70.0)).save(path.with_name("good_source.npz"))
    with zipfile.ZipFile(good) as source, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for info in source.infolist():
            if info.filename != f"{name}.npy":
                archive.writestr(info.filename, source.read(info))
        header = {"descr": dtype, "fortran_order": False, "shape": shape}
        member = zipfile.ZipInfo(f"{name}.npy")
        with archive.open(member, "w", force_zip64=True) as out:
            np.lib.format.write_array_header_1_0(out, header)
            out.write(data)
    return path


def test_npz_headers_are_checked_before_any_data_is_read(tmp_path, capsys):
    """A member whose header declares gigabytes, a zip bomb of consistent shapes, objects, a
    plain .npy: each refused from the headers, in one line, without reading the data."""
    import resource

    cases = {
        "declared": (_npz_with_header(tmp_path / "declared.npz", "rx_power_dbm", (2, 10000, 10000)),
                     "declares (2, 10000, 10000) of float64 (1600000000 bytes) but holds"),
        "inconsistent": (_npz_with_header(tmp_path / "inconsistent.npz", "rx_power_dbm", (2, 30, 40), data=b"\0" * 19200),
                         "declares shape (2, 30, 40); the map's axes and stations need (2, 3, 4)"),
        "lying": (_npz_with_header(tmp_path / "lying.npz", "rx_power_dbm", (2, 3, 4), data=b"\0" * 10),
                  "declares (2, 3, 4) of float64 (192 bytes) but holds"),
        "objects": (_npz_with_header(tmp_path / "objects.npz", "tx_names", (2,), dtype="|O"), "holds object data"),
    }
    bomb = tmp_path / "bomb.npz"  # 144 MB of zeros in 140 kB, with axes that agree with it
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, value in (("x_m", np.arange(3000.0)), ("y_m", np.arange(3000.0)), ("tx_names", np.array(["a", "b"]))):
            with archive.open(f"{name}.npy", "w") as out:
                np.lib.format.write_array(out, value)
        with archive.open("rx_power_dbm.npy", "w", force_zip64=True) as out:
            np.lib.format.write_array_header_1_0(out, {"descr": "<f8", "fortran_order": False, "shape": (2, 3000, 3000)})
            for _ in range(2 * 3000):
                out.write(bytes(3000 * 8))
    cases["bomb"] = (bomb, "declares a 3000 x 3000 grid")
    plain = tmp_path / "plain.npy"
    np.save(plain, np.zeros(3))
    cases["plain"] = (plain, "not a zip archive")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for name, (path, needle) in cases.items():
        for argv in (["info", path], ["plan", path], ["compare-channels", path, path, "--out", tmp_path / "cc"]):
            code, _, err = run(capsys, argv)
            line = one_error_line(err)
            assert code == 2 and str(path) in line and needle in line, (name, line)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # kB: never the declared arrays
    assert not (tmp_path / "cc").exists()


def test_special_files_are_refused_as_inputs_at_once(tmp_path, capsys, maps):
    """A FIFO would wait for a writer forever and /dev/zero never ends: inputs are regular files."""
    fifo = tmp_path / "city.geojson"
    os.mkfifo(fifo)
    before = snapshot(tmp_path)
    for argv in (["city", "--from", fifo, "--out", tmp_path / "c.glb"], ["plan", "/dev/zero"],
                 ["export", "/dev/zero", "--map", maps["good"], "--geojson", tmp_path / "x.geojson"],
                 ["scenario", "--check", fifo], ["info", fifo], ["compare", maps["good"], maps["good"], "--pairs",
                                                                   fifo, "--out", tmp_path / "c"]):
        code, _, err = run(capsys, argv)
        line = one_error_line(err)
        assert code == 2 and ("FIFO" in line or "device" in line), (argv, line)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("argv", [
    ["plan", ""], ["plan", "{good}", "--json", ""], ["trace", "--scenario", "", "--out", "{tmp}/t.npz"],
    ["trace", "--out", ""], ["city", "--from", "", "--out", "{tmp}/c.glb"],
    ["city", "--from", "x.geojson", "--crs", "", "--out", "{tmp}/c.glb"], ["demo", "--scenario", "", "--no-train"],
    ["compare", "{good}", "{good}", "--out", ""], ["sweep", "", "--out", "{tmp}/s"], ["train", "{good}", "--out", ""],
    ["export", "{good}", "--geotiff", ""], ["import-insite", "", "--out", "{tmp}/x.npz"],
])
def test_an_empty_string_is_never_taken_for_an_option_left_out(tmp_path, capsys, monkeypatch, maps, argv):
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("{good}", str(maps["good"])).replace("{tmp}", str(tmp_path)) for a in argv]
    before = snapshot(tmp_path)
    code, _, err = run(capsys, argv)
    line = one_error_line(err)
    assert code == 2 and "an empty string is not a value" in line, line
    assert snapshot(tmp_path) == before


def test_a_result_nobody_received_is_not_exit_0(tmp_path, maps):
    """A closed stdout, or /dev/full as stdout: one line naming standard output, exit 2."""
    command = [sys.executable, "-m", "sinroute", "info", str(maps["good"])]
    with open("/dev/full", "w") as full:
        result = subprocess.run(command, cwd=ROOT, stdout=full, stderr=subprocess.PIPE, text=True)
    assert result.returncode == 2 and "standard output: No space left on device" in result.stderr
    result = subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: os.close(1))
    assert result.returncode == 2 and "standard output: is closed" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_killed_command_leaves_no_ray_process_behind(tmp_path):
    """SIGKILL of a tiled trace (a local Ray): no handler runs, yet every process of its Ray is
    gone a few seconds later (the reaper, infra.executor)."""
    import signal
    import time

    import psutil

    scenario = tmp_path / "s.toml"
    scenario.write_text('[grid]\nnx = 40\nny = 40\ncell_m = 25.0\n[[tx]]\nname = "a"\nx_m = 500.0\ny_m = 500.0\n'
                        '[tracer]\nmax_reflections = 3\nrays_per_tx = 2000000\n')
    process = subprocess.Popen([sys.executable, "-m", "sinroute", "trace", "--scenario", str(scenario), "--tile-cells",
                                "10", "--out", str(tmp_path / "t.npz")], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    parent, seen = psutil.Process(process.pid), {}
    for _ in range(600):  # until its Ray has workers tracing tiles (a minute at most)
        for child in parent.children(recursive=True):
            seen.setdefault(child.pid, child)
        if any("ray::" in " ".join(c.cmdline()) for c in seen.values() if c.is_running()) or process.poll() is not None:
            break
        time.sleep(0.1)
    for child in psutil.process_iter(["cmdline"]):  # Ray's own processes, started in a session of their own
        if any(f"_{process.pid}" in a and "session_" in a for a in child.info["cmdline"] or ()):
            seen.setdefault(child.pid, child)
    assert process.poll() is None and len(seen) >= 3, "the trace ended before its Ray started"
    process.send_signal(signal.SIGKILL)
    process.wait()
    _, alive = psutil.wait_procs([p for p in seen.values() if p.is_running()], timeout=30)
    assert not [p for p in alive if p.status() != psutil.STATUS_ZOMBIE], [p.cmdline()[:2] for p in alive]

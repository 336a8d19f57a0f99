"""Sweeps on the one executor: Ray (local, and a two-node cluster on this machine) equals serial,
resumes skip finished tasks, failures are recorded, dead workers are retried."""

import csv
import json
import os
import shutil
from pathlib import Path

import cloudpickle
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from infra.errors import InputError
from infra.executor import Executor
from sinroute.cli import main
from sinroute.sweep import read_sweep

SWEEP = """
[sweep]
name = "test"

[[city]]
preset = "pisa-like"
seeds = [0, 1]

[[variant]]
name = "low"
altitude_m = 60.0

[[variant]]
name = "high"
altitude_m = 150.0

[scenario]
file = "small.toml"

[plans]
planners = ["optimal", "shortest"]
pairs = [[[0, 4], [5, 0]], [[1, 1], [4, 3]]]
"""


@pytest.fixture
def sweep_file(tmp_path, small_scenario_toml):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    return path


def index(folder):
    with open(folder / "index.csv") as handle:
        return list(csv.DictReader(handle))


def outputs(folder):
    """Every map and plan of a sweep, by task and file name."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted((folder / "tasks").rglob("*"))
            if p.suffix in (".npz", ".json") and p.name.startswith(("channels", "plan_"))}


def without_timing(rows):
    return [{k: v for k, v in row.items() if k not in ("seconds", "peak_mb")} for row in rows]


def test_ray_equals_serial_and_resume_skips_finished_tasks(tmp_path, sweep_file, capsys):
    serial, ray = tmp_path / "serial", tmp_path / "ray"
    assert main(["sweep", str(sweep_file), "--out", str(serial), "--serial"]) == 0
    assert main(["sweep", str(sweep_file), "--out", str(ray), "--num-cpus", "2"]) == 0
    assert outputs(serial) == outputs(ray) and len(outputs(serial)) == 4 * (1 + 4)
    assert without_timing(index(serial)) == without_timing(index(ray))
    rows = index(serial)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"ok"}
    assert {(r["city_seed"], r["variant"]) for r in rows} == {("0", "low"), ("0", "high"), ("1", "low"), ("1", "high")}
    assert all(float(r["optimal_cost_s"]) <= float(r["shortest_cost_s"]) + 1e-9 for r in rows)
    capsys.readouterr()
    assert main(["sweep", str(sweep_file), "--out", str(serial), "--serial"]) == 0
    assert json.loads(capsys.readouterr().out)["resumed"] == 4
    resumed = index(serial)
    assert {r["status"] for r in resumed} == {"ok (resumed)"}
    # a resumed row keeps what the run that did the task cost (rounded as task.json keeps it)
    assert [round(float(r["seconds"]), 2) for r in resumed] == [round(float(r["seconds"]), 2) for r in rows]
    assert all(float(r["seconds"]) > 0 for r in resumed)


def test_a_failing_task_is_recorded_and_the_others_complete(tmp_path, sweep_file, capsys):
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"glTF not really")
    sweep_file.write_text(SWEEP.replace('[[variant]]\nname = "low"', f'[[city]]\nsource = "{broken.name}"\n\n'
                                                                         '[[variant]]\nname = "low"', 1))
    out = tmp_path / "out"
    assert main(["sweep", str(sweep_file), "--out", str(out), "--serial"]) == 1
    err = capsys.readouterr().err
    assert "2 of 6 tasks failed" in err and "broken.glb" in err
    rows = index(out)
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 2 and all("broken.glb" in r["error"] for r in failed)
    assert sum(r["status"] == "ok" for r in rows) == 4


@pytest.mark.parametrize("text, needle", [
    ('[[city]]\npreset = "pisa-like"\nseeds = []\n', "city[0].seeds: must be a non-empty list"),
    ('[[city]]\npreset = "pisa-like"\ncolour = 3\n', "city[0].colour: unknown key"),
    ('[[city]]\npreset = "atlantis"\n', "city[0].preset: unknown preset"),
    ("[sweep]\nname = 'x'\n", "at least one [[city]]"),
    ('[[city]]\npreset = "pisa-like"\n[[variant]]\nname = "a"\naltitude_m = -5\n', "grid.altitude_m"),
    ('[[city]]\npreset = "pisa-like"\n[plans]\nplanners = ["fastest"]\n', "unknown planner 'fastest'"),
    ('[[city]]\npreset = "pisa-like"\n[train]\nalgos = ["ppo"]\n', "train.algos"),
    ('[[city]]\npreset = "pisa-like"\n[jobs]\n', "jobs: unknown table"),
    ('[sweep]\nname = {a = 1}\n[[city]]\npreset = "pisa-like"\n', "sweep.name: must be a printable name"),
    ('[[city]]\npreset = "pisa-like"\nseeds = [-1]\n', "city[0].seeds: seeds must be distinct integers"),
    ('[[city]]\npreset = "pisa-like"\nseeds = [1, 1]\n', "city[0].seeds: seeds must be distinct"),
    ('[[city]]\npreset = "pisa-like"\n[train]\nseeds = [1099511627776]\n', "train.seeds: seeds must be distinct"),
    ('[[city]]\npreset = "pisa-like"\n[train]\nseeds = [-3]\n', "train.seeds: seeds must be distinct"),
    ('[[city]]\npreset = "pisa-like"\n[train]\nseeds = [2, 2]\n', "train.seeds: seeds must be distinct"),
    ('[[city]]\npreset = "pisa-like"\n[train]\nalgos = ["ac", "ac"]\n', "train.algos: the algos must be distinct"),
    ('[[city]]\npreset = "pisa-like"\n[plans]\npairs = [[[0, 0], [20, 3]]]\n',
     "plans.pairs: pair 0: cell [20, 3] is outside the 20 x 20 grid of variant 'base'"),
    ('[[city]]\npreset = "pisa-like"\n[plans]\npairs = [[[0, 0, 1], [2, 3]]]\n', "flies one altitude"),
    ('[[city]]\npreset = "pisa-like"\n[plans]\npairs = [[[2, 3], [2, 3]]]\n', "the start and the goal are the same"),
    ('[[city]]\npreset = "pisa-like"\ncenter_lonlat = [10.4, 43.7]\nsize_m = 500\n',
     "city[0].center_lonlat: a window cuts an OSM or GeoJSON source; a procedural city has none"),
    ('[[city]]\nsource = "nowhere.osm"\n', "city[0].source: nowhere.osm: no such file"),
    ('[[city]]\nsource = "city.glb"\ncenter_lonlat = [10.4, 43.7]\nsize_m = 500\n',
     "city[0].center_lonlat: a window cuts an OSM or GeoJSON source; city.glb is not one"),
    ('[[city]]\nsource = "city.osm"\ncenter_lonlat = [nan, 43.7]\nsize_m = 500\n', "city[0].center_lonlat: must be [lon, lat]"),
    ('[[city]]\nsource = "city.osm"\ncenter_lonlat = [10.4, 100]\nsize_m = 500\n', "lat -80..84"),
    ('[[city]]\nsource = "city.osm"\ncenter_lonlat = [10.4, 43.7]\nsize_m = inf\n', "city[0].size_m: must be a window side"),
    ('[[city]]\npreset = "pisa-like"\n[[variant]]\nname = "big"\naltitudes_m = [' + ", ".join(str(30 + a) for a in range(64))
     + ']\n[scenario]\nfile = "huge.toml"\n', "variant[0]: scenario: this trace would need about"),
    ('[[city]]\npreset = "pisa-like"\n[compare]\nreal = "far.npz"\n', "compare.real: far.npz: it shares no cell"),
])
def test_bad_sweeps_are_refused_before_anything_runs(tmp_path, capsys, text, needle):
    from tests.conftest import make_channel_map

    (tmp_path / "city.glb").write_bytes(b"glTF")
    (tmp_path / "city.osm").write_text("<osm/>")
    (tmp_path / "huge.toml").write_text('[grid]\nnx = 4096\nny = 4096\n[[tx]]\nname = "a"\nx_m = 10.0\ny_m = 20.0\n')
    make_channel_map(__import__("numpy").full((1, 3, 3), -70.0), x_m=[5e4, 5.005e4, 5.01e4]).save(tmp_path / "far.npz")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--serial"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError):
        read_sweep(path)


def _dies_once(marker: str) -> str:
    """Kill the worker the first time (as the kernel's OOM killer would), succeed on the retry."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return "second attempt"


def _raises() -> None:
    raise ValueError("a task's own error")


def test_a_dead_worker_is_retried_and_an_error_is_not(tmp_path):
    import sys

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers need not import the tests
    with Executor("ray", num_cpus=2, retries=2) as executor:
        dead, error = executor.map(_dies_once, [(str(tmp_path / "marker"),)]), executor.map(_raises, [()])
    assert dead[0].ok and dead[0].value == "second attempt"
    assert not error[0].ok and error[0].error == "ValueError: a task's own error"


def _worker_state(name: str) -> tuple[int, bool]:
    import sys

    return os.getpid(), name in sys.modules


def _wait_for(path: str) -> str:
    import time

    for _ in range(600):  # at most a minute
        if os.path.exists(path):
            return "saw it"
        time.sleep(0.1)
    return "gave up"


def test_submit_runs_while_the_caller_goes_on_and_warm_workers_keep_their_imports(tmp_path):
    import sys

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "written after submit"
    with Executor("ray", num_cpus=2) as executor:
        executor.warm_up("colorsys")  # a module nothing else here imports
        batch = executor.submit(_wait_for, [(str(marker),)], fresh_process=False)
        marker.touch()  # the task can only see this if submit returned before it finished
        assert [r.value for r in batch.results()] == ["saw it"]
        states = executor.map(_worker_state, [("colorsys",)] * 4, fresh_process=False)
    assert all(r.ok and r.value[1] for r in states)
    serial = Executor("serial").submit(_worker_state, [("colorsys",)])
    assert serial.results()[0].value[0] == os.getpid()


def test_a_two_node_cluster_gives_the_same_index(tmp_path, sweep_file):
    from ray.cluster_utils import Cluster

    serial = tmp_path / "serial"
    assert main(["sweep", str(sweep_file), "--out", str(serial), "--serial"]) == 0
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        assert main(["sweep", str(sweep_file), "--out", str(tmp_path / "cluster"), "--address",
                     cluster.address]) == 0
    finally:
        import ray

        ray.shutdown()
        cluster.shutdown()
    assert without_timing(index(serial)) == without_timing(index(tmp_path / "cluster"))
    assert outputs(serial) == outputs(tmp_path / "cluster")
    shutil.rmtree(tmp_path / "cluster")


@pytest.mark.parametrize("address, needle", [("127.0.0.1:1", "no Ray head answers at 127.0.0.1:1"),
                                             ("nonsense", "must be HOST:PORT"), ("localhost:99999", "must be HOST:PORT")])
def test_an_address_no_ray_answers_at_is_one_line_at_once(tmp_path, sweep_file, capsys, address, needle):
    import ray

    assert main(["sweep", str(sweep_file), "--out", str(tmp_path / "out"), "--address", address]) == 2
    assert not ray.is_initialized()  # refused before Ray was asked: its own connection retries take minutes
    err = capsys.readouterr().err.strip()
    assert err.startswith("sinroute: error: --address: ") and needle in err and "\n" not in err
    assert not (tmp_path / "out" / "index.csv").exists()


def test_a_pool_of_processes_gives_the_serial_results_and_a_dead_worker_fails_its_task():
    """The ``processes`` backend (the learners of one ``sinroute train``): results in the order of
    the tasks, as serial's; a task's error is its result; a worker that dies fails its task in one
    line instead of hanging the batch."""
    import math

    tasks = [(n,) for n in range(6)]
    with Executor("processes", num_cpus=2) as executor:
        pooled = executor.map(math.factorial, tasks)
        failed = executor.map(math.sqrt, [(4.0,), (-1.0,)])
        dead = executor.map(os._exit, [(3,)])
    assert [r.value for r in pooled] == [r.value for r in Executor("serial").map(math.factorial, tasks)]
    assert all(r.ok and r.value[0] != os.getpid() for r in Executor("processes").map(_worker_state, [("os",)]))
    assert failed[0].ok and failed[0].value == 2.0
    assert not failed[1].ok and failed[1].error == "ValueError: math domain error"
    assert not dead[0].ok and "died" in dead[0].error and "\n" not in dead[0].error
    with pytest.raises(InputError, match="joins no cluster"):
        Executor("processes", address="127.0.0.1:6379")


FLAT_SWEEP = """
[[city]]
preset = "pisa-like"

[[variant]]
name = "low"
altitude_m = 60.0

[[variant]]
name = "high"
altitude_m = 150.0

[scenario]
file = "small.toml"

[plans]
planners = ["optimal", "shortest"]
pairs = [[[0, 4], [5, 0]]]

[train]
algos = ["ddqn"]
episodes = 5
"""


@pytest.fixture(scope="module")
def fresh_sweep(tmp_path_factory):
    """A finished sweep of two maps and their trainings, to damage and resume."""
    folder = tmp_path_factory.mktemp("fresh")
    (folder / "small.toml").write_text('[grid]\nx0_m = 100.0\ny0_m = 100.0\nnx = 6\nny = 5\ncell_m = 150.0\n'
                                       '[[tx]]\nname = "a"\nx_m = 170.0\ny_m = 210.0\n'
                                       '[[tx]]\nname = "b"\nx_m = 810.0\ny_m = 160.0\n')
    (folder / "sweep.toml").write_text(FLAT_SWEEP)
    assert main(["sweep", str(folder / "sweep.toml"), "--out", str(folder / "out"), "--serial"]) == 0
    return folder


def _task_files(out):
    return sorted(p for p in (out / "tasks").rglob("*") if p.is_file() and p.name not in ("task.json", ".sinroute", ".sinroute.lock"))


def _rows_without_status(folder):
    return [{k: v for k, v in row.items() if k != "status"} for row in without_timing(index(folder))]


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_resumed_sweep_equals_a_fresh_one_after_its_outputs_are_damaged(tmp_path, fresh_sweep, data, capsys):
    """Delete or truncate any of the tasks' outputs, or break a task.json: the resume says which
    tasks it runs again, and its index and maps equal the fresh sweep's."""
    import tempfile

    work = Path(tempfile.mkdtemp(dir=tmp_path)) / "w"
    shutil.copytree(fresh_sweep, work)
    out = work / "out"
    files = [str(p.relative_to(out)) for p in _task_files(out)]
    damaged = data.draw(st.lists(st.sampled_from(files), min_size=1, max_size=4, unique=True))
    for name in damaged:
        path = out / name
        if data.draw(st.booleans()):
            path.unlink()
        else:
            path.write_bytes(path.read_bytes()[: data.draw(st.integers(0, max(0, path.stat().st_size - 1)))])
    capsys.readouterr()
    assert main(["sweep", str(work / "sweep.toml"), "--out", str(out), "--serial"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["run_again"] >= 1 and summary["failed"] == 0
    assert outputs(out) == outputs(fresh_sweep / "out")
    assert _rows_without_status(out) == _rows_without_status(fresh_sweep / "out")
    assert {r["status"] for r in index(out)} <= {"ok (resumed)", "ok (run again)"}


@pytest.mark.parametrize("record", ["[1]", '{"status": "ok", "metrics": "x"}', "{not json", ""])
def test_a_malformed_task_record_runs_the_task_again(tmp_path, fresh_sweep, capsys, record):
    work = tmp_path / "w"
    shutil.copytree(fresh_sweep, work)
    task = sorted((work / "out" / "tasks").glob("map-*"))[0]
    (task / "task.json").write_text(record)
    capsys.readouterr()
    assert main(["sweep", str(work / "sweep.toml"), "--out", str(work / "out"), "--serial"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["run_again"] == 1 and f"task {task.name}: its task.json" in err and "Traceback" not in err
    assert outputs(work / "out") == outputs(fresh_sweep / "out")


def test_an_output_folder_that_holds_an_input_is_refused(tmp_path, fresh_sweep, capsys):
    """The scenario inside --out, or a [compare] map that an earlier sweep wrote into --out."""
    work = tmp_path / "w"
    shutil.copytree(fresh_sweep, work)
    out = work / "out"
    shutil.move(work / "small.toml", out / "small.toml")
    (work / "sweep.toml").write_text(FLAT_SWEEP.replace('file = "small.toml"', 'file = "out/small.toml"'))
    before = sorted(p.name for p in out.rglob("*"))
    for text in (FLAT_SWEEP.replace('file = "small.toml"', 'file = "out/small.toml"'),
                 FLAT_SWEEP.replace('file = "small.toml"', 'file = "out/small.toml"') + "[compare]\nreal = \""
                 + str(next((out / "tasks").glob("map-*")) / "channels.npz") + '"\n'):
        (work / "sweep.toml").write_text(text)
        assert main(["sweep", str(work / "sweep.toml"), "--out", str(out), "--serial"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "an input of this command" in err[0], err
        assert sorted(p.name for p in out.rglob("*")) == before


def test_a_local_ray_that_cannot_start_says_so_in_one_line(tmp_path, fresh_sweep):
    import resource
    import subprocess
    import sys

    from tests.conftest import ROOT

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (6_000_000 * 1024, resource.RLIM_INFINITY))

    result = subprocess.run([sys.executable, "-m", "sinroute", "sweep", str(fresh_sweep / "sweep.toml"), "--out",
                             str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, preexec_fn=limit)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "the local Ray cannot start under this address-space limit" in result.stderr and "--serial" in result.stderr

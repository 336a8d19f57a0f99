"""Sweeps on the one executor: Ray (local, and a two-node cluster on this machine) equals serial,
resumes skip finished tasks, failures are recorded, dead workers are retried."""

import csv
import json
import os
import shutil

import cloudpickle
import pytest

from maps.errors import InputError
from maps.executor import Executor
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
])
def test_bad_sweeps_are_refused_before_anything_runs(tmp_path, capsys, text, needle):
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

import json
import subprocess
import sys

import pytest

from sinroute.cli import main


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_demo_on_a_small_grid(tmp_path, capsys, small_scenario_toml, monkeypatch):
    import sinroute.demo

    from maps.procedural import procedural_city

    # part 3 on a small real-city stand-in (Florence takes a minute): a saved city, 150 m cells, 3 flights
    procedural_city("pisa-like", seed=1).save(tmp_path / "real.glb")
    monkeypatch.setattr(sinroute.demo, "REAL_CITY", str(tmp_path / "real.glb"))
    monkeypatch.setattr(sinroute.demo, "REAL_CELL_M", 150.0)
    monkeypatch.setattr(sinroute.demo, "REAL_PAIRS", 3)
    out = tmp_path / "demo"
    code, stdout, _ = run(capsys, "demo", "--out", out, "--scenario", small_scenario_toml, "--episodes", "150")
    assert code == 0
    for name in ("scenario_real.toml", "channels_real.npz", "real_city_paths.png", "table_real.md"):
        assert (out / name).is_file(), name
    assert "## Part 3: pisa-like seed 1, a real city as an operator covers it" in (out / "report.md").read_text()
    assert "channel-aware 3D planning within 1.2 x the shortest route's flight time saves" in stdout
    for name in ("city.glb", "scenario.toml", "scenario_3d.toml", "channels.npz", "channels_3d.npz",
                 "plan_optimal.json", "plan_shortest.json", "plan_vi_paper.json", "plan_vi_paper_bonus.json",
                 "plan_ac.json", "plan_ddqn.json", "plan_ac_paper.json", "plan_ddqn_paper.json",
                 "sinr_paths.png", "fig7_residual_distance.png", "fig8_sinr_along_path.png", "sinr_layers.png",
                 "sinr_paths_3d.png", "altitude_profile.png", "table.md", "table_3d.md", "report.md", "demo.json",
                 "ac/learning_curve.png", "ddqn/metrics.csv", "ac_3d/policy.pt", "ddqn_3d/evaluation.json",
                 "ac_paper/config.json", "ddqn_paper/config.json", "plans_3d/optimum_in_3d.json"):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    for needle in ("## Table II", "| actor-critic |", "| double DQN |", "| AC (paper) | 2.626 | 7 | 5.7",
                   "| DDQN (paper) | 2.220 | 7 | 5.6", "![Fig. 7](fig7_residual_distance.png)",
                   "(ac/learning_curve.png)", "What differs from the paper", "| VI, paper reward |",
                   "paper reward + goal bonus 100 |", "| shortest at 120 m | 120 |", "| best single altitude |",
                   "| optimum in 2D at 120 m | 120 |", "| optimum in 3D |", "| actor-critic in 3D |",
                   "| double DQN in 3D |", "Choosing altitude and turns", "![SINR per layer](sinr_layers.png)"):
        assert needle in report, needle
    table_3d = (out / "table_3d.md").read_text()
    costs = {line.split("|")[1].strip(): float(line.split("|")[8]) for line in table_3d.splitlines()
             if line.startswith("| ") and not line.startswith("| Plan")}
    # the 3D optimum bounds every other plan of part 2, the learned ones included
    assert all(costs["optimum in 3D"] <= cost + 1e-6 for cost in costs.values())
    assert costs["best single altitude"] <= costs["optimum in 2D at 120 m"] + 1e-6
    assert len((out / "ddqn" / "metrics.csv").read_text().splitlines()) == 151
    assert (out / "sinr_paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| optimal |" in stdout and "| shortest |" in stdout and "Average SINR (dB)" in stdout
    plan = json.loads((out / "plan_optimal.json").read_text())
    for key in ("method", "start", "goal", "path", "cost", "cost_weights", "metrics"):
        assert key in plan
    for key in ("avg_sinr_db", "min_sinr_db", "handovers", "distance_km", "flight_time_s", "outage_fraction",
                "outage_threshold_db", "reached"):
        assert key in plan["metrics"]
    assert plan["metrics"]["reached"] and plan["path"][0] == plan["start"] and plan["path"][-1] == plan["goal"]
    shortest = json.loads((out / "plan_shortest.json").read_text())
    assert plan["cost"] <= shortest["cost"] + 1e-9
    assert len(shortest["path"]) <= len(plan["path"])
    assert not list(out.glob(".*tmp*")), "temporary files left behind"


def test_demo_without_training(tmp_path, small_scenario_toml):
    """The demo's own process plans, runs value iteration and draws without torch (1.6 s of
    imports: only its training workers need it, issue 12)."""
    import subprocess
    import sys

    out = tmp_path / "demo"
    code = (f"import sys; from sinroute.cli import main; code = main(['demo', '--out', {str(out)!r}, '--scenario', "
            f"{str(small_scenario_toml)!r}, '--no-train', '--no-real-city']); print('torch' in sys.modules, file=sys.stderr); "
            "sys.exit(code)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    stdout = result.stdout
    assert result.returncode == 0 and result.stderr.strip().endswith("False")
    assert "| optimal |" in stdout and "actor-critic" not in stdout
    assert "not trained" in (out / "report.md").read_text() and not (out / "ac").exists()
    assert "| optimum in 3D |" in stdout and (out / "sinr_layers.png").is_file()


def test_city_info_scenario_trace_plan_chain(tmp_path, capsys, small_scenario_toml):
    city = tmp_path / "city.ply"
    code, stdout, _ = run(capsys, "city", "--preset", "pisa-like", "--seed", "2", "--out", city)
    assert code == 0 and city.is_file()
    code, stdout, _ = run(capsys, "info", city)
    info = json.loads(stdout)
    assert code == 0 and info["kind"] == "city" and info["num_buildings"] > 300
    assert set(info) >= {"num_buildings", "num_faces", "bounds_m", "height_m", "crs"}
    assert info["height_m"]["max"] == 56.0

    scenario = tmp_path / "s.toml"
    assert run(capsys, "scenario", "--default", "--out", scenario)[0] == 0
    code, stdout, _ = run(capsys, "scenario", "--check", scenario)
    assert code == 0 and "frequency_hz = 28000000000.0" in stdout

    channels = tmp_path / "ch.npz"
    code, stdout, _ = run(capsys, "trace", "--city", city, "--scenario", small_scenario_toml, "--out", channels)
    assert code == 0 and channels.is_file()
    code, stdout, _ = run(capsys, "info", channels)
    info = json.loads(stdout)
    assert info["kind"] == "channel_map" and info["num_tx"] == 3 and info["grid"]["nx"] == 6
    assert info["frequency_hz"] == 28e9 and info["source"] == "raytrace" and info["sinr_db"]["min"] < info["sinr_db"]["max"]

    plan_json, png = tmp_path / "p.json", tmp_path / "p.png"
    code, stdout, _ = run(capsys, "plan", channels, "--start", "0,4", "--goal", "5,0", "--method", "shortest",
                          "--json", plan_json, "--png", png)
    assert code == 0 and png.is_file()
    plan = json.loads(plan_json.read_text())
    assert plan["metrics"]["distance_km"] == pytest.approx(9 * 0.15)


@pytest.mark.parametrize("city", ["flat", "empty"])
def test_trace_keywords(tmp_path, capsys, small_scenario_toml, city):
    out = tmp_path / "c.npz"
    code, stdout, _ = run(capsys, "trace", "--city", city, "--scenario", small_scenario_toml, "--out", out)
    assert code == 0 and json.loads(stdout)["cells_without_coverage"] == 0


def _one_clean_error_line(err: str):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("sinroute: error: ") and "Traceback" not in err
    return lines[0]


def test_start_outside_grid_exits_2_and_writes_nothing(tmp_path, capsys, small_scenario_toml):
    channels = tmp_path / "ch.npz"
    assert run(capsys, "trace", "--city", "empty", "--scenario", small_scenario_toml, "--out", channels)[0] == 0
    plan_json = tmp_path / "p.json"
    code, _, err = run(capsys, "plan", channels, "--start", "6,0", "--json", plan_json)
    assert code == 2
    assert "--start: 6,0 is outside the grid (ix 0..5, iy 0..4)" in _one_clean_error_line(err)
    assert not plan_json.exists()


def test_bad_scenario_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[grid]\naltitude_m = -3\n[[tx]]\nname="a"\nx_m=0\ny_m=0\n')
    out = tmp_path / "c.npz"
    code, _, err = run(capsys, "trace", "--city", "empty", "--scenario", bad, "--out", out)
    assert code == 2
    line = _one_clean_error_line(err)
    assert str(bad) in line and "grid.altitude_m" in line and "> 0" in line
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


def test_unknown_antenna_exits_2(tmp_path, capsys):
    s = tmp_path / "r.toml"
    s.write_text('[[tx]]\nname="a"\nx_m=0\ny_m=0\nantenna="yagi"\n')
    code, _, err = run(capsys, "trace", "--city", "empty", "--scenario", s, "--out", tmp_path / "c.npz")
    line = _one_clean_error_line(err)
    assert code == 2 and "tx[0].antenna" in line and "tr38901" in line and str(s) in line


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["info", "/nonexistent/x.npz"], "no such file"),
        (["trace", "--city", "atlantis", "--out", "x.npz"], "--city: not a file and not a known city"),
        (["city", "--out", "city.stl"], "the file type must be one of .glb, .ply, .obj"),
    ],
)
def test_other_bad_inputs(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert code == 2 and needle in _one_clean_error_line(err)
    assert list(tmp_path.iterdir()) == []


def test_bad_cell_syntax_is_an_argparse_error(capsys):
    assert main(["plan", "x.npz", "--start", "six,0"]) == 2
    assert "expected IX,IY" in _one_clean_error_line(capsys.readouterr().err)


def test_console_entry_point_runs(tmp_path):
    result = subprocess.run([sys.executable, "-m", "sinroute", "scenario", "--default"], capture_output=True, text=True)
    assert result.returncode == 0 and "[[tx]]" in result.stdout


def test_help_and_import_planner_load_no_heavy_module():
    """``sinroute --help`` builds every option without numpy, Gymnasium, torch, trimesh or
    matplotlib, and ``import planner`` (which registers the environment once Gymnasium loads)
    imports none of them either: the command line answers at once (issue 17)."""
    import subprocess
    import sys

    code = ("import sys, planner, sinroute.cli as cli; cli.build_parser(); "
            "print(sorted(m for m in ('numpy', 'gymnasium', 'torch', 'trimesh', 'matplotlib', 'numba') "
            "if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "[]"
    code = "import planner, gymnasium; print(planner.ENV_ID in gymnasium.registry)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "True"


def test_info_of_a_city_sinroute_wrote_needs_no_trimesh_and_says_what_the_full_reader_says(tmp_path):
    """``sinroute info city.glb`` reads sinroute's own GLB layout without trimesh (about a second
    of imports); the summary equals the full reader's, and a file the fast path does not take
    (foreign, damaged) gets the full reader's answer or error (issue 17)."""
    import subprocess
    import sys

    from dataclasses import replace

    from maps.city import city_summary, load_city
    from maps.materials import MATERIALS
    from maps.procedural import procedural_city

    city = procedural_city("pisa-like", seed=3)
    city.save(tmp_path / "a.glb")
    custom = replace(city, custom_materials={"glass_x": replace(MATERIALS["glass"], name="glass_x")},
                     materials=tuple("glass_x" if m == city.materials[-1] else m for m in city.materials))
    custom.save(tmp_path / "b.glb")
    for name in ("a.glb", "b.glb"):
        assert city_summary(tmp_path / name) == load_city(tmp_path / name).summary()
    code = (f"import sys; from sinroute.cli import main; main(['info', {str(tmp_path / 'a.glb')!r}]); "
            "print('trimesh' in sys.modules or 'pyproj' in sys.modules, file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stderr.strip().endswith("False") and '"num_faces"' in result.stdout
    # damaged: the fast path declines and the full reader names the file
    data = (tmp_path / "a.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[: len(data) // 2])
    with pytest.raises(Exception) as fast:
        city_summary(tmp_path / "cut.glb")
    with pytest.raises(Exception) as full:
        load_city(tmp_path / "cut.glb")
    assert str(fast.value) == str(full.value) and "cut.glb" in str(fast.value)

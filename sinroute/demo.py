"""`sinroute demo`: the whole chain on the built-in default, into one folder, and the paper reproduced.

city.glb -> scenario.toml -> channels.npz -> plan_optimal.json, plan_shortest.json; then the
actor-critic and the double DQN trained on the same map (one per core, at the same time), their
plans, sinr_paths.png with all four paths, the paper's Figures 7 and 8 (residual distance and
SINR along each path), table.md (Table II) and report.md, which holds it all together.
``train=False`` skips the agents (a few seconds instead of about forty).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from maps.fileio import json_text, prepare_output_dir, write_text_atomic
from planner import PLANNERS, GridGraph, default_start_goal, make_plan
from planner.plots import plot_along_paths, plot_sinr_paths
from planner.runs import AGENT_NAMES, train_agents
from raytrace.scenario import default_scenario, load_scenario, scenario_to_toml
from raytrace.tracer import check_trace_fits, resolve_city, trace

from . import __version__

#: The paper's Table II, for reference beside ours (its map is a Wireless InSite trace of real Pisa).
PAPER_TABLE_II = {"AC (paper)": (2.626, 7, 5.7), "DDQN (paper)": (2.220, 7, 5.6)}


PAPER_NOTE = (
    "The paper's rows come from its own channels (Wireless InSite over real Pisa, with reflections and "
    "diffraction) and its reward (SINR over residual distance); ours from sinroute's trace of the procedural "
    "pisa-like city (line of sight and up to two specular reflections) and the cost reward (flight time, "
    "handovers, SINR shortfall), whose exact optimum bounds every learned path.")


def format_table(plans: dict) -> str:
    """Markdown table of plan metrics, the paper's Table II columns first."""
    header = "| Model | Average SINR (dB) | Handovers | Distance (km) | Min SINR (dB) | Flight time (s) | Outage | Cost (s) |"
    lines = [header, "|---|---:|---:|---:|---:|---:|---:|---:|"]

    def number(value, digits):
        return "n/a" if value is None else f"{value:.{digits}f}"

    for name, plan in plans.items():
        m = plan.metrics
        lines.append(
            f"| {name} | {number(m['avg_sinr_db'], 3)} | {m['handovers']} | {m['distance_km']:.2f} | "
            f"{number(m['min_sinr_db'], 3)} | {m['flight_time_s']:.0f} | {m['outage_fraction']:.2f} | {m['cost']:.1f} |"
        )
    return "\n".join(lines)


def run_demo(out: Path, *, scenario_path: str | None = None, seed: int = 0, city: str = "pisa-like",
             train: bool = True, episodes: int | None = None) -> dict:
    """Run the chain into ``out``; returns Table II as markdown. Prints progress on stderr.

    The scenario and the city are read and checked before ``out`` is made, so that bad input
    leaves nothing behind; ``out`` must be new, empty or an earlier demo's folder.
    """
    started = time.perf_counter()
    scenario = load_scenario(scenario_path) if scenario_path else default_scenario()
    scenario.check_supported()
    check_trace_fits(scenario)
    city_obj = resolve_city(city, scenario, seed=seed)
    out = prepare_output_dir(out)
    written = []
    if city_obj.num_faces:
        city_obj.save(out / "city.glb")
        written.append("city.glb")
    write_text_atomic(out / "scenario.toml", scenario_to_toml(scenario))
    print(f"city: {city_obj.name}, {city_obj.num_buildings} buildings, {city_obj.num_faces} faces", file=sys.stderr)

    channel_map = trace(city_obj, scenario)
    channels_file = out / "channels.npz"
    channel_map.save(channels_file, immediate=True)  # the trainings read it from their own processes
    written += ["scenario.toml", "channels.npz"]

    graph = GridGraph(channel_map)
    start, goal = default_start_goal(graph.nx, graph.ny)
    plans = {}
    for method, planner in PLANNERS.items():
        path = planner(graph, start, goal)
        plans[method] = make_plan(
            graph, method, start, goal, path,
            provenance={"channel_map": str(channels_file), "source": "raytrace", "sinroute_version": __version__},
        )
        plans[method].save_json(out / f"plan_{method}.json")
        written.append(f"plan_{method}.json")

    evaluations = train_agents(channels_file, out, seed=seed, episodes=episodes) if train else {}
    for algo, evaluation in evaluations.items():
        plans[AGENT_NAMES[algo]] = make_plan(
            graph, AGENT_NAMES[algo], start, goal, [tuple(c) for c in evaluation["path"]],
            provenance={"run": str(out / algo), "seed": seed, "episodes": evaluation["episodes"],
                        "sinroute_version": __version__})
        plans[AGENT_NAMES[algo]].save_json(out / f"plan_{algo}.json")
        written += [f"plan_{algo}.json", f"{algo}/"]

    paths = {name: plan.path for name, plan in plans.items()}
    plot_sinr_paths(channel_map, paths, out / "sinr_paths.png", start=start, goal=goal,
                    title=f"sinroute demo: {city_obj.name}, {len(paths)} plans from A to B")
    plot_along_paths(channel_map, paths, goal, out / "fig7_residual_distance.png", out / "fig8_sinr_along_path.png")
    table = format_table(plans)
    paper = "\n".join(
        f"| {name} | {sinr:.3f} | {handovers} | {km:.1f} | | | | |" for name, (sinr, handovers, km) in PAPER_TABLE_II.items()
    )
    write_text_atomic(out / "table.md", "# Plans from A to B (cf. the paper's Table II)\n\n" + table + "\n" + paper
                      + "\n\n" + PAPER_NOTE + "\n")
    write_text_atomic(out / "report.md", _report(scenario, city_obj, channel_map, start, goal, table + "\n" + paper,
                                                 evaluations, plans))
    summary = {
        "sinroute_version": __version__,
        "city": city_obj.name,
        "seed": seed,
        "start": list(start),
        "goal": list(goal),
        "files": sorted([*written, "sinr_paths.png", "fig7_residual_distance.png", "fig8_sinr_along_path.png",
                         "table.md", "report.md", "demo.json"]),
        "seconds": round(time.perf_counter() - started, 2),
    }
    write_text_atomic(out / "demo.json", json_text(summary) + "\n")
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    print(f"wrote {', '.join(summary['files'])} to {out}/ in {summary['seconds']} s", file=sys.stderr)
    return table


def _range(values, unit: str) -> str:
    low, high = min(values), max(values)
    return f"{low:g} {unit}" if low == high else f"{low:g}-{high:g} {unit}"


def _report(scenario, city, channel_map, start, goal, table: str, evaluations: dict, plans: dict) -> str:
    """runs/demo/report.md: the paper's scenario, the map with the four paths, learning curves,
    Figures 7 and 8 and Table II, readable on its own."""
    radio, grid, tracer = scenario.radio, scenario.grid, scenario.tracer
    sites = ", ".join(f"{t.name} ({t.x_m:g}, {t.y_m:g})" for t in scenario.tx)
    lines = [
        "# sinroute demo: the paper's scenario reproduced", "",
        "## Scenario", "",
        f"- City: {city.name} ({city.num_buildings} buildings, {city.num_faces} triangles), a procedural stand-in "
        "for the paper's Pisa.",
        f"- {scenario.num_tx} gNBs {scenario.tx[0].height_m:g} m above the ground at {sites} m, "
        f"{scenario.tx[0].power_dbm:g} dBm, {scenario.tx[0].antenna} antennas.",
        f"- {radio.frequency_hz / 1e9:g} GHz, {radio.bandwidth_hz / 1e6:g} MHz, noise figure {radio.noise_figure_db:g} dB "
        f"(noise {channel_map.noise_dbm:.2f} dBm).",
        f"- Flight grid {grid.nx} x {grid.ny} cells of {grid.cell_m:g} m at {grid.altitude_m:g} m; "
        f"from A {tuple(start)} to B {tuple(goal)}.",
        f"- Tracer: line of sight and up to {tracer.max_reflections} specular reflections "
        f"(ground {'included' if tracer.ground_reflection else 'excluded'}), {tracer.combine} sum of paths.",
        "",
        "## SINR map and paths", "", "![SINR and paths](sinr_paths.png)", "",
    ]
    if evaluations:
        lines += ["## Learning curves", ""]
        for algo, evaluation in evaluations.items():
            m = evaluation["metrics"]
            gap = "n/a" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
            lines += [f"{AGENT_NAMES[algo]}: {evaluation['episodes']} episodes in {evaluation['train_seconds']:.0f} s "
                      f"(seed {evaluation['seed']}); the greedy policy reaches B: {m['reached']}, cost gap to the "
                      f"exact optimum {gap}. Run folder: `{algo}/`.", "", f"![{algo} learning curve]({algo}/learning_curve.png)", ""]
    else:
        lines += ["The agents were not trained in this run (`--no-train`).", ""]
    lines += [
        "## Residual distance to the destination (cf. Fig. 7)", "", "![Fig. 7](fig7_residual_distance.png)", "",
        "## SINR along each path (cf. Fig. 8)", "", "![Fig. 8](fig8_sinr_along_path.png)", "",
        "## Table II", "", table, "", PAPER_NOTE, "",
        "What differs from the paper: the city is procedural, not Pisa; the channels are traced by sinroute "
        "(no diffraction), so the map is smoother and interference-limited at 150 m; the agents optimise the cost "
        "reward, which makes the shortest route with few handovers optimal here, where the paper's reward "
        "favours long detours through high SINR (7 handovers, 5.6-5.7 km against our "
        + _range([p.metrics["distance_km"] for p in plans.values()], "km") + " and "
        + _range([p.metrics["handovers"] for p in plans.values()], "handovers") + ").", "",
    ]
    return "\n".join(lines)

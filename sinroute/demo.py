"""`sinroute demo`: the whole chain on the built-in default, into one folder.

city.glb -> scenario.toml -> channels.npz -> plan_optimal.json, plan_shortest.json ->
sinr_paths.png, and a table of both plans like the paper's Table II (also table.md).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from maps.fileio import write_text_atomic
from planner import PLANNERS, GridGraph, default_start_goal, make_plan
from planner.plots import plot_sinr_paths
from raytrace.scenario import default_scenario, load_scenario, scenario_to_toml
from raytrace.tracer import resolve_city, trace

from . import __version__

#: The paper's Table II, for reference beside ours (its map is a Wireless InSite trace of real Pisa).
PAPER_TABLE_II = {"AC (paper)": (2.626, 7, 5.7), "DDQN (paper)": (2.220, 7, 5.6)}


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


def run_demo(out: Path, *, scenario_path: str | None = None, seed: int = 0, city: str = "pisa-like") -> dict:
    """Run the chain into ``out``; returns the plans by method. Prints progress and the table."""
    started = time.perf_counter()
    scenario = load_scenario(scenario_path) if scenario_path else default_scenario()
    scenario.check_supported()
    out.mkdir(parents=True, exist_ok=True)

    city_obj = resolve_city(city, scenario, seed=seed)
    city_file = out / "city.glb"
    if city_obj.num_faces:
        city_obj.save(city_file)
    write_text_atomic(out / "scenario.toml", scenario_to_toml(scenario))
    print(f"city: {city_obj.name}, {city_obj.num_buildings} buildings, {city_obj.num_faces} faces", file=sys.stderr)

    channel_map = trace(city_obj, scenario)
    channels_file = out / "channels.npz"
    channel_map.save(channels_file)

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

    plot_sinr_paths(
        channel_map,
        {name: plan.path for name, plan in plans.items()},
        out / "sinr_paths.png",
        start=start,
        goal=goal,
        title=f"sinroute demo: {city_obj.name}, optimal and shortest paths",
    )
    table = format_table(plans)
    paper = "\n".join(
        f"| {name} | {sinr:.3f} | {handovers} | {km:.1f} | | | | |" for name, (sinr, handovers, km) in PAPER_TABLE_II.items()
    )
    write_text_atomic(
        out / "table.md",
        "# Plans from A to B (cf. the paper's Table II)\n\n"
        + table + "\n" + paper + "\n\n"
        "The paper's rows come from its own channel data (Wireless InSite over real Pisa, with reflections and "
        "diffraction) and its learned agents; ours from sinroute's line-of-sight trace of the pisa-like city "
        "and the exact planners.\n",
    )
    summary = {
        "sinroute_version": __version__,
        "city": city_obj.name,
        "seed": seed,
        "start": list(start),
        "goal": list(goal),
        "files": sorted(p.name for p in out.iterdir() if not p.name.startswith(".")),
        "seconds": round(time.perf_counter() - started, 2),
    }
    write_text_atomic(out / "demo.json", json.dumps(summary, indent=2) + "\n")
    print(table)
    print(f"\nwrote {', '.join(summary['files'])} to {out}/ in {summary['seconds']} s", file=sys.stderr)
    return plans

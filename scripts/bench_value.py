#!/usr/bin/env python
"""What channel-aware 3D planning buys, city after city, in the terms an operator judges a flight by.

For every city and TR 38.901 layout (UMa, UMi): sites placed by ``sinroute scenario --city``
(``auto``: hexagonal layout snapped to rooftops, three downtilted sectors), the grid over the
city's built area (at most ``--max-area-m`` on a side, centred) in the 30-120 m band, traced;
then, for ``--pairs`` random start/goal pairs at 120 m at least ``--min-distance-m`` apart,
under A3 handovers, three flights:

- the shortest route at 120 m (fewest moves, the baseline a fixed-altitude autopilot flies);
- (a) the 3D optimum within 1.2 x its flight time: least outage time, then fewest handovers
  (:func:`planner.constrained.least_outage_within`);
- (b) the best single altitude within the same budget: the same, every horizontal move in one
  layer, the best layer.

Per city: median and 90th percentile of the reduction in outage time and in handovers of (a)
and (b) against the shortest route, the flight time each costs, and how often planning buys
nothing (neither less outage nor fewer handovers). Each (city, layout) is one task on the
executor (a local Ray by default, ``--serial`` in this process); its result is kept in
``tasks/<city>-<layout>.json`` and a run again skips the tasks that finished with the same
settings. Writes ``value.json``, ``value.md`` (the table) and ``value.png``.

    python scripts/bench_value.py --out runs/value
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
CITIES = {
    "florence": "sionna:florence",
    "munich": "sionna:munich",
    "etoile": "sionna:etoile",
    "san_francisco": "sionna:san_francisco",
    "helsinki": str(SHARED / "osm" / "Helsinki.osm.pbf"),
    "monaco": str(SHARED / "osm" / "monaco.osm.gz"),
    "los_angeles": str(SHARED / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz" / "insite" / "buildings.city"),
}
VERSION = 1


def _central_area(city, max_side_m: float) -> str:
    """``--area`` text of the built area's bounding box cut to ``max_side_m`` per side, centred."""
    from raytrace.sites import built_area

    x0, y0, x1, y1 = built_area(city).box_m
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_x, half_y = min(x1 - x0, max_side_m) / 2, min(y1 - y0, max_side_m) / 2
    shift = np.asarray(city.origin) if city.crs is not None and city.origin is not None else np.zeros(2)
    return ",".join(f"{v:.3f}" for v in (cx - half_x + shift[0], cy - half_y + shift[1], cx + half_x + shift[0],
                                         cy + half_y + shift[1]))


def _flight(graph, path, goal) -> dict:
    from planner.metrics import path_metrics

    m = path_metrics(graph, path, goal)
    return {k: m[k] for k in ("flight_time_s", "outage_time_s", "handovers", "ping_pongs", "avg_sinr_db",
                              "min_sinr_db")} | {"altitudes_m": sorted({a for a in m["path_altitude_m"] if a})}


def run_city(name: str, source: str, layout: str, settings: dict) -> dict:
    """One (city, layout): place, trace, plan every pair; the task's result (JSON-ready)."""
    from maps.sources import city_from_sources
    from planner.constrained import distant_pairs, least_outage_within
    from planner.exact import shortest_path
    from planner.graph import GridGraph
    from planner.settings import HandoverModel
    from raytrace.scenario import Scenario, TracerSettings
    from raytrace.sites import city_scenario
    from raytrace.tracer import trace

    started = time.perf_counter()
    city = city_from_sources([source])
    base = Scenario(tracer=TracerSettings(max_reflections=settings["max_reflections"]))
    scenario, assumed = city_scenario(city, layout=layout, area=_central_area(city, settings["max_area_m"]),
                                      cell_m=settings["cell_m"], seed=settings["seed"], base=base)
    channel_map = trace(city, scenario, progress=False)
    traced = time.perf_counter()
    graph = GridGraph(channel_map, handover=HandoverModel())
    pairs, min_distance = distant_pairs(graph, settings["pairs"], settings["min_distance_m"], settings["seed"])
    rows = []
    for start, goal in pairs:
        shortest = _flight(graph, shortest_path(graph, start, goal), goal)
        best3d = _flight(graph, least_outage_within(graph, start, goal, settings["max_time_ratio"]), goal)
        single = None
        for iz in range(graph.nz):
            path = least_outage_within(graph, start, goal, settings["max_time_ratio"], layer=iz)
            if path is not None:
                flight = _flight(graph, path, goal)
                key = (flight["outage_time_s"], flight["handovers"], flight["flight_time_s"])
                if single is None or key < (single["outage_time_s"], single["handovers"], single["flight_time_s"]):
                    single = flight
        rows.append({"start": list(start), "goal": list(goal), "shortest": shortest, "optimum_3d": best3d,
                     "best_altitude": single})
    sinr = channel_map.sinr_db_layers
    return {"city": name, "layout": layout, "scenario": assumed, "pairs": rows, "min_distance_m": min_distance,
            "median_sinr_db_per_layer": [float(np.median(s[np.isfinite(s)])) for s in sinr],
            "trace_seconds": round(traced - started, 1), "seconds": round(time.perf_counter() - started, 1),
            "settings": settings, "version": VERSION}


def summarise(result: dict) -> dict:
    """Median and 90th percentile of the reductions of (a) and (b) against the shortest route."""
    out = {"city": result["city"], "layout": result["layout"], "sites": result["scenario"]["num_sites"],
           "sectors": result["scenario"]["num_transmitters"], "pairs": len(result["pairs"]),
           "grid": result["scenario"]["grid"]}
    base = result["pairs"]
    out["shortest_median_outage_s"] = float(np.median([r["shortest"]["outage_time_s"] for r in base]))
    out["shortest_median_handovers"] = float(np.median([r["shortest"]["handovers"] for r in base]))
    for plan in ("optimum_3d", "best_altitude"):
        outage = np.array([r["shortest"]["outage_time_s"] - r[plan]["outage_time_s"] for r in base])
        handovers = np.array([r["shortest"]["handovers"] - r[plan]["handovers"] for r in base])
        extra = np.array([r[plan]["flight_time_s"] - r["shortest"]["flight_time_s"] for r in base])
        extra_share = extra / np.array([r["shortest"]["flight_time_s"] for r in base])
        out[plan] = {"outage_reduction_s": {"median": float(np.median(outage)), "p90": float(np.percentile(outage, 90))},
                     "handover_reduction": {"median": float(np.median(handovers)),
                                            "p90": float(np.percentile(handovers, 90))},
                     "extra_time_s": {"median": float(np.median(extra)), "p90": float(np.percentile(extra, 90))},
                     "extra_time_share": {"median": float(np.median(extra_share))},
                     "buys_nothing": float(np.mean((outage <= 1e-9) & (handovers <= 0)))}
    return out


def _task_key(name: str, layout: str, settings: dict) -> str:
    return hashlib.sha256(json.dumps([name, layout, settings, VERSION], sort_keys=True).encode()).hexdigest()[:12]


def _task(name: str, source: str, layout: str, settings: dict, path: str) -> dict:
    """What a worker runs: the task, its result written where a resume finds it."""
    from infra.fileio import json_text, write_text_atomic

    result = run_city(name, source, layout, settings)
    result["key"] = _task_key(name, layout, settings)
    write_text_atomic(path, json_text(result) + "\n", immediate=True)
    return summarise(result)


def _finished(path: Path, key: str):
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("key") == key and isinstance(data.get("pairs"), list) else None


def table(rows: list[dict]) -> str:
    def r(value):
        return f"{value:.0f}" if abs(value - round(value)) < 1e-9 else f"{value:.1f}"

    lines = ["| city | layout | sites (sectors) | grid | pairs | shortest route: median outage (s) / handovers | "
             "3D optimum: outage saved (s), median / p90 | handovers saved, median / p90 | extra time (s), median | "
             "best altitude: outage saved / handovers saved (median) | extra time (s) | nothing gained (3D / altitude) |",
             "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        a, b = row["optimum_3d"], row["best_altitude"]
        grid = row["grid"]
        lines.append(
            f"| {row['city']} | {row['layout']} | {row['sites']} ({row['sectors']}) | {grid['nx']} x {grid['ny']} x "
            f"{len(grid['altitudes_m'])} | {row['pairs']} | {r(row['shortest_median_outage_s'])} / "
            f"{r(row['shortest_median_handovers'])} | {r(a['outage_reduction_s']['median'])} / "
            f"{r(a['outage_reduction_s']['p90'])} | {r(a['handover_reduction']['median'])} / "
            f"{r(a['handover_reduction']['p90'])} | {r(a['extra_time_s']['median'])} | "
            f"{r(b['outage_reduction_s']['median'])} / {r(b['handover_reduction']['median'])} | "
            f"{r(b['extra_time_s']['median'])} | {100 * a['buys_nothing']:.0f} % / {100 * b['buys_nothing']:.0f} % |")
    return "\n".join(lines)


def picture(results: list[dict], out: Path) -> None:
    """Per city and layout: the distribution of the outage and handovers the 3D optimum saves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['city']}\n{r['layout']}" for r in results]
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 0.9 * len(results) + 3), 4.6), dpi=110, constrained_layout=True)
    for axis, key, unit in ((axes[0], "outage_time_s", "outage time saved [s]"), (axes[1], "handovers", "handovers saved")):
        data = [[p["shortest"][key] - p["optimum_3d"][key] for p in r["pairs"]] for r in results]
        axis.boxplot(data, showfliers=True)
        axis.set_xticks(range(1, len(labels) + 1), labels, rotation=60, fontsize=7)
        axis.axhline(0.0, color="grey", lw=0.8)
        axis.set_ylabel(unit)
        axis.grid(alpha=0.3, axis="y")
    fig.suptitle("3D optimum within 1.2 x the shortest route's time, against the shortest route at 120 m (A3)")
    fig.savefig(out, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/value")
    parser.add_argument("--cities", default=",".join(CITIES), help=f"comma-separated, of {', '.join(CITIES)}")
    parser.add_argument("--layouts", default="uma,umi")
    parser.add_argument("--pairs", type=int, default=50)
    parser.add_argument("--min-distance-m", type=float, default=500.0)
    parser.add_argument("--max-time-ratio", type=float, default=1.2)
    parser.add_argument("--cell-m", type=float, default=50.0)
    parser.add_argument("--max-area-m", type=float, default=1500.0, help="largest side of the grid's area [m]")
    parser.add_argument("--max-reflections", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--serial", action="store_true")
    parser.add_argument("--num-cpus", type=int)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from infra.executor import executor_from_options
    from infra.fileio import json_text, prepare_output_dir, write_text_atomic

    names = args.cities.split(",")
    unknown = [n for n in names if n not in CITIES]
    layouts = args.layouts.split(",")
    if unknown or any(layout not in ("uma", "umi") for layout in layouts) or not 1 <= args.pairs <= 10_000:
        parser.error(f"cities of {', '.join(CITIES)}, layouts uma and umi, 1 to 10000 pairs")
    settings = {k: getattr(args, k) for k in ("pairs", "min_distance_m", "max_time_ratio", "cell_m", "max_area_m",
                                               "max_reflections", "seed")}
    out = prepare_output_dir(args.out, keep=True)
    tasks_dir = prepare_output_dir(out / "tasks", keep=True)
    todo, done = [], {}
    for name in names:
        for layout in layouts:
            path = tasks_dir / f"{name}-{layout}.json"
            finished = _finished(path, _task_key(name, layout, settings))
            if finished is not None:
                done[(name, layout)] = finished
            else:
                todo.append((name, CITIES[name], layout, settings, str(path)))
    print(f"{len(done)} tasks finished before, {len(todo)} to run", file=sys.stderr)
    started = time.perf_counter()
    with executor_from_options(args.serial, args.num_cpus, None) as executor:
        results = executor.map(_task, todo, desc="cities")
    failed = [(task[0], task[2], r.error) for task, r in zip(todo, results) if not r.ok]
    for name, layout, error in failed:
        print(f"{name} {layout}: {error}", file=sys.stderr)
    for name in names:
        for layout in layouts:
            if (name, layout) not in done:
                finished = _finished(tasks_dir / f"{name}-{layout}.json", _task_key(name, layout, settings))
                if finished is not None:
                    done[(name, layout)] = finished
    ordered = [done[(n, lay)] for n in names for lay in layouts if (n, lay) in done]
    rows = [summarise(r) for r in ordered]
    text = table(rows)
    write_text_atomic(out / "value.md", text + "\n")
    write_text_atomic(out / "value.json", json_text({"settings": settings, "rows": rows,
                                                      "task_seconds": {f"{r['city']}-{r['layout']}": r["seconds"]
                                                                       for r in ordered},
                                                      "wall_seconds": round(time.perf_counter() - started, 1)}) + "\n")
    if ordered:
        picture(ordered, out / "value.png")
    print(text)
    print(f"in {out}/ (value.md, value.json, value.png; {time.perf_counter() - started:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

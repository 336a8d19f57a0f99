"""`sinroute demo`: the whole chain on the built-in default, into one folder: the paper
reproduced, and what planning in altitude buys.

Part 1, the paper's scenario (Pisa-like city, five isotropic gNBs, 20 x 20 cells at 150 m):
city.glb -> scenario.toml -> channels.npz -> the optimal and shortest plans; the paper's own
reward, faithfully, by value iteration (with and without a goal bonus); the actor-critic and the
double DQN trained on the cost reward and on the paper's reward; sinr_paths.png, the paper's
Figures 7 and 8, and Table II (table.md).

Part 2, a realistic scenario (the same sites as an operator builds them: three TR 38.901
sectors each with 10 degree downtilt, and the 30-120 m band in seven layers), from A to B at
120 m: the shortest route at 120 m, the best single altitude, the optimum in 2D at 120 m, the
optimum in 3D, and both agents trained in 3D, with the SINR per layer, the paths coloured by
altitude and their altitude profiles (table_3d.md).

Part 3, a real city as an operator covers it: Sionna RT's Florence scene (the closest real match
to the paper's Pisa), sites placed by ``scenario --city`` (TR 38.901 UMa: 500 m apart, each on the
tallest roof in reach, three downtilted sectors), A3 handovers, and the operator's objective: on
random flights at least 500 m apart at 120 m, the 3D flight of least outage time, then fewest
handovers, within 1.2 x the shortest route's flight time, against the shortest route; what it
buys there is said from its numbers (table_real.md). It needs Sionna RT's scenes
(``pip install sinroute[sionna]``) and is left out, with a note, without them.

report.md holds it all together; demo.json lists what ran. The trainings run two at a time,
one per core. ``train=False`` skips the agents (a few seconds instead of about a minute and a half).
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

from infra.errors import InputError
from infra.executor import Executor
from infra.fileio import json_text, prepare_output_dir, write_text_atomic
from planner.env import UavGridEnv
from planner.exact import (
    best_altitude_path,
    fixed_altitude_path,
    optimal_path,
    rollout_policy,
    shortest_path,
    value_iteration,
)
from planner.graph import GridGraph
from planner.metrics import make_plan
from planner.plots import plot_along_paths, plot_altitude_profile, plot_sinr_layers, plot_sinr_paths
from planner.runs import AGENT_NAMES, TrainingTask, start_trainings
from raytrace.scenario import (
    UAV_BAND_ALTITUDES_M,
    default_scenario,
    load_scenario,
    scenario_to_toml,
    sectorised,
)
from raytrace.tracer import check_trace_fits, resolve_city, trace

from . import __version__

#: The paper's Table II, for reference beside ours (its map is a Wireless InSite trace of real Pisa).
PAPER_TABLE_II = {"AC (paper)": (2.626, 7, 5.7), "DDQN (paper)": (2.220, 7, 5.6)}
#: The goal bonus the demo gives the paper's reward (undefined at the goal in the paper).
PAPER_GOAL_BONUS = 100.0
#: Roll-out limit of value iteration's policy [moves] (the environment's episode limit).
VI_MAX_STEPS = 400
#: Training episodes of the actor-critic in 3D, with the online critic (:data:`AC_3D_OVERRIDES`):
#: on a layered map its default is the critic from replay, 6,000 episodes (:data:`planner.ac.MAP_DEFAULTS`),
#: about 100 s, and the online critic's 8,000, both more than the demo's two minutes leave it.
#: Every other training, in 3D included, takes its defaults from the map
#: (:meth:`planner.agent.VectorAgent.adapt`).
AC_3D_EPISODES = 5000
AC_3D_OVERRIDES = (("critic", "online"),)
#: The actor-critics on one altitude train one learner each, for time: their default is two at
#: once (:data:`planner.ac.CRITIC_DEFAULTS`), which on the demo's two workers would add about a
#: minute of CPU beside the other trainings (seed 0 of one learner flies the optimum here).
AC_OVERRIDES = (("learners", 1),)
AC_3D_NOTE = (" It trains with the online critic, cut short for the demo; the layered map's default, the critic "
              "from replay, reached B in 10 of 10 seeds, the worst 2.55 % above the optimum, in about 106 s each (README, "
              "\"Learned planners\").")
AC_NOTE = (" One learner, for the demo's time; the default on one altitude trains two at once and keeps the better "
           "flight (README, \"Learned planners\").")
#: The order the demo's trainings start in on the two workers, so that both finish together.
#: Measured on 2 cores (each with its set-up and evaluation): double DQN in 3D 71.6 s, double DQN
#: 34.6 s, actor-critic 30.3 s, actor-critic on the paper's reward 23.9 s, double DQN on the paper's
#: reward 22.7 s, actor-critic in 3D 20.7 s; in this order one worker runs 71.6 + 30.3 s and the
#: other 34.6 + 23.9 + 22.7 + 20.7 s (101.9 s each, the best split of these six).
TRAINING_ORDER = ("ddqn_3d", "ddqn", "ac_paper", "ddqn_paper", "ac", "ac_3d")
#: What the training workers import while the channels are traced (:meth:`Executor.warm_up`).
WORKER_MODULES = ("planner.ac", "planner.ddqn", "planner.plots")
#: Training episodes of the runs on the paper's reward: illustrations of what that reward
#: teaches, kept short so that the demo stays under two minutes.
PAPER_REWARD_EPISODES = {"ac": 3000, "ddqn": 1500}

GUARD_NOTE = ("'yes (loop guard)': the learned policy reaches B only because its greedy rollout never enters "
              "a cell twice while another move is left (every move costs time, so no optimal plan does); "
              "flown by its argmax alone it goes back and forth short of B (evaluation.json: without_loop_guard).")

PAPER_NOTE = (
    "The paper's rows come from its own channels (Wireless InSite over real Pisa, with reflections and "
    "diffraction) and its reward (SINR over residual distance); ours from sinroute's trace of the procedural "
    "pisa-like city (line of sight and up to two specular reflections). The cost reward (flight time, "
    "handovers, SINR shortfall) has an exact optimum that bounds every learned path; the paper's reward is "
    "also run as written (rows 'paper reward'), with a goal bonus of 100 where the paper leaves it undefined.")


def _number(value, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _reaches(plan) -> str:
    """'yes', 'no', or 'yes (loop guard)' for a learned policy that reaches B only because its
    greedy rollout never re-enters a cell (:func:`planner.training.greedy_rollout`)."""
    if not plan.metrics["reached"]:
        return "no"
    return "yes (loop guard)" if (plan.provenance or {}).get("needs_loop_guard") else "yes"


def _needs_guard(evaluation: dict) -> bool:
    """Whether the policy reaches B only with the loop guard."""
    return bool(evaluation["metrics"]["reached"]
                and not evaluation["metrics"].get("without_loop_guard", {}).get("reached", True))


def format_table(plans: dict) -> str:
    """Markdown table of plan metrics, the paper's Table II columns first."""
    lines = ["| Model | Average SINR (dB) | Handovers | Distance (km) | Min SINR (dB) | Flight time (s) | Outage "
             "| Cost (s) | Reaches B |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for name, plan in plans.items():
        m = plan.metrics
        lines.append(f"| {name} | {_number(m['avg_sinr_db'], 3)} | {m['handovers']} | {m['distance_km']:.2f} | "
                     f"{_number(m['min_sinr_db'], 3)} | {m['flight_time_s']:.0f} | {m['outage_fraction']:.2f} | "
                     f"{m['cost']:.1f} | {_reaches(plan)} |")
    return "\n".join(lines)


def _altitudes_text(plan) -> str:
    altitudes = [a for a in plan.metrics["path_altitude_m"] if a is not None]
    low, high = min(altitudes), max(altitudes)
    return f"{low:g}" if low == high else f"{low:g}-{high:g}"


def format_table_3d(plans: dict) -> str:
    """Markdown table of the realistic scenario's plans."""
    lines = ["| Plan | Altitudes (m) | Outage | Min SINR (dB) | Average SINR (dB) | Handovers | Flight time (s) "
             "| Cost (s) | Reaches B |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for name, plan in plans.items():
        m = plan.metrics
        lines.append(f"| {name} | {_altitudes_text(plan)} | {100 * m['outage_fraction']:.0f} % | "
                     f"{_number(m['min_sinr_db'], 2)} | {_number(m['avg_sinr_db'], 2)} | {m['handovers']} | "
                     f"{m['flight_time_s']:.0f} | {m['cost']:.1f} | {_reaches(plan)} |")
    return "\n".join(lines)


def what_planning_buys(plans: dict, baseline: str, best: str) -> str:
    """One sentence, from the numbers: what the 3D optimum buys over the baseline route."""
    b, o = plans[baseline].metrics, plans[best].metrics
    if not b["num_moves"]:
        return "A and B are the same cell of this grid: there is no flight to plan."
    saving = 100.0 * (1.0 - o["cost"] / b["cost"])
    return (f"Choosing altitude and turns ({best}) instead of flying the {baseline} route cuts the cost by "
            f"{saving:.0f} % ({b['cost']:.0f} s to {o['cost']:.0f} s): outage falls from "
            f"{100 * b['outage_fraction']:.0f} % to {100 * o['outage_fraction']:.0f} % of the cells flown, the worst "
            f"SINR rises from {_number(b['min_sinr_db'], 1)} to {_number(o['min_sinr_db'], 1)} dB and handovers go "
            f"from {b['handovers']} to {o['handovers']}, for {o['flight_time_s'] - b['flight_time_s']:+.0f} s of "
            f"flight time ({b['flight_time_s']:.0f} s to {o['flight_time_s']:.0f} s).")


def uav_band_of(scenario):
    """The realistic variant of a scenario: its sites as three TR 38.901 sectors with 10 degree
    downtilt, its grid in the layers of :data:`UAV_BAND_ALTITUDES_M`."""
    realistic = sectorised(scenario, downtilt_deg=10.0)
    return replace(realistic, grid=replace(realistic.grid, altitudes_m=UAV_BAND_ALTITUDES_M))


def run_demo(out: Path, *, scenario_path: str | None = None, seed: int = 0, city: str = "pisa-like",
             train: bool = True, episodes: int | None = None, real_city: bool = True) -> str:
    """Run both parts into ``out``; returns Table II and the realistic table as markdown.
    Prints progress on stderr.

    The scenario and the city are read and checked before ``out`` is made, so that bad input
    leaves nothing behind; ``out`` must be new, empty or an earlier demo's folder.
    """
    started = time.perf_counter()
    scenario = load_scenario(scenario_path) if scenario_path else default_scenario()
    if scenario.rx or scenario.grid.altitudes_m is not None:
        raise InputError("the demo's scenario needs a grid at one altitude (no [[rx]] points, no altitudes_m): "
                         "it derives the layers itself", source=scenario_path)
    scenario.check_supported()
    realistic = uav_band_of(scenario)
    check_trace_fits(scenario)
    check_trace_fits(realistic)
    city_obj = resolve_city(city, scenario, seed=seed)
    out = prepare_output_dir(out)
    written = []

    def save_plan(plan, name):
        plan.save_json(out / name)
        written.append(name)

    if city_obj.num_faces:
        city_obj.save(out / "city.glb")
        written.append("city.glb")
    write_text_atomic(out / "scenario.toml", scenario_to_toml(scenario))
    write_text_atomic(out / "scenario_3d.toml", scenario_to_toml(realistic))
    written += ["scenario.toml", "scenario_3d.toml"]
    print(f"city: {city_obj.name}, {city_obj.num_buildings} buildings, {city_obj.num_faces} faces", file=sys.stderr)

    executor = Executor("ray") if train else None
    try:
        if executor is not None:
            executor.warm_up(*WORKER_MODULES)  # the workers import torch while this process traces
        # ---- the channel maps: the paper's scenario, and the realistic one in layers ---------------
        channel_map = trace(city_obj, scenario)
        channels_file = out / "channels.npz"
        channel_map.save(channels_file, immediate=True)  # the trainings read it from their own processes
        layered = trace(city_obj, realistic)
        layered_file = out / "channels_3d.npz"
        layered.save(layered_file, immediate=True)
        graph, graph_3d = GridGraph(channel_map), GridGraph(layered)
        start, goal = graph.default_cells()
        top = graph_3d.nz - 1
        start_3d, goal_3d = (*start, top), (*goal, top)
        trained = _start_trainings(executor, out, channels_file, layered_file, seed, episodes, start, goal,
                                   start_3d, goal_3d) if train else dict

        # ---- part 1: the paper's scenario (while the agents train) ---------------------------------
        provenance = {"channel_map": str(channels_file), "source": "raytrace", "sinroute_version": __version__}
        plans = {}
        for method, planner in (("optimal", optimal_path), ("shortest", shortest_path)):
            plans[method] = make_plan(graph, method, start, goal, planner(graph, start, goal), provenance=provenance)
            save_plan(plans[method], f"plan_{method}.json")
        for name, bonus, file in (("VI, paper reward", 0.0, "plan_vi_paper.json"),
                                  (f"VI, paper reward + goal bonus {PAPER_GOAL_BONUS:g}", PAPER_GOAL_BONUS,
                                   "plan_vi_paper_bonus.json")):
            env = UavGridEnv(channel_map, start=start, goal=goal, reward="paper", goal_bonus=bonus)  # no torch here
            _, _, policy = value_iteration(env, gamma=0.96)
            path = rollout_policy(env, policy, VI_MAX_STEPS)
            plans[name] = make_plan(graph, "vi", start, goal, path,
                                    provenance={**provenance, "reward": "paper", "gamma": 0.96, "goal_bonus": bonus,
                                                "max_steps": VI_MAX_STEPS})
            save_plan(plans[name], file)

        # ---- part 2: the realistic scenario in layers ----------------------------------------------
        provenance_3d = {**provenance, "channel_map": str(layered_file)}
        top_m = f"{layered.altitude_m[top]:g} m"
        plans_3d = {}
        for name, planner in ((f"shortest at {top_m}", shortest_path), ("best single altitude", best_altitude_path),
                              (f"optimum in 2D at {top_m}", fixed_altitude_path), ("optimum in 3D", optimal_path)):
            plans_3d[name] = make_plan(graph_3d, name, start_3d, goal_3d, planner(graph_3d, start_3d, goal_3d),
                                       provenance=provenance_3d)
        written.append("plans_3d/")
        plot_sinr_layers(layered, out / "sinr_layers.png",
                         title=f"SINR per altitude, {layered.num_tx // scenario.num_tx} sectors per site")

        # ---- part 3: a real city, as an operator covers it -----------------------------------------
        real = real_city_part(out, seed) if real_city else None
        if real is not None:
            written += real["files"]

        # ---- the agents ----------------------------------------------------------------------------
        evaluations = trained()  # waits for the trainings ({} without them)
    finally:
        if executor is not None:
            executor.close()
    if train:
        labels = {"ac": AGENT_NAMES["ac"], "ddqn": AGENT_NAMES["ddqn"],
                  "ac_paper": f"{AGENT_NAMES['ac']}, paper reward + goal bonus {PAPER_GOAL_BONUS:g}",
                  "ddqn_paper": f"{AGENT_NAMES['ddqn']}, paper reward + goal bonus {PAPER_GOAL_BONUS:g}"}
        for key, label in labels.items():
            plans[label] = make_plan(graph, label, start, goal, [tuple(c) for c in evaluations[key]["path"]],
                                     provenance={"run": str(out / key), "seed": seed,
                                                 "episodes": evaluations[key]["episodes"],
                                                 "needs_loop_guard": _needs_guard(evaluations[key]),
                                                 "sinroute_version": __version__})
            save_plan(plans[label], f"plan_{key}.json")
            written.append(f"{key}/")
        for key in ("ac_3d", "ddqn_3d"):
            label = f"{AGENT_NAMES[key[:-3]]} in 3D"
            plans_3d[label] = make_plan(graph_3d, label, start_3d, goal_3d,
                                        [tuple(c) for c in evaluations[key]["path"]],
                                        provenance={"run": str(out / key), "seed": seed,
                                                    "episodes": evaluations[key]["episodes"],
                                                    "needs_loop_guard": _needs_guard(evaluations[key]),
                                                    "sinroute_version": __version__})
            written.append(f"{key}/")
    for name, plan in plans_3d.items():
        plan.save_json(out / "plans_3d" / f"{_slug(name)}.json")

    # ---- pictures, tables, report ----------------------------------------------------------------
    paths = {name: plan.path for name, plan in plans.items() if not name.startswith("VI, paper reward") or
             plan.metrics["reached"]}
    plot_sinr_paths(channel_map, paths, out / "sinr_paths.png", start=start, goal=goal,
                    title=f"sinroute demo: {city_obj.name}, plans from A to B")
    plot_along_paths(channel_map, paths, goal, out / "fig7_residual_distance.png", out / "fig8_sinr_along_path.png")
    paths_3d = {name: plan.path for name, plan in plans_3d.items()}
    plot_sinr_paths(layered, paths_3d, out / "sinr_paths_3d.png", start=start_3d, goal=goal_3d,
                    title="Plans in 3D from A to B (at the top layer), coloured by altitude")
    plot_altitude_profile(layered, paths_3d, out / "altitude_profile.png")
    written += ["sinr_paths.png", "fig7_residual_distance.png", "fig8_sinr_along_path.png", "sinr_layers.png",
                "sinr_paths_3d.png", "altitude_profile.png", "table.md", "table_3d.md", "report.md", "demo.json"]
    exported = _export(out, channel_map, layered, plans, plans_3d)
    written += exported

    table = format_table(plans)
    paper = "\n".join(f"| {name} | {sinr:.3f} | {handovers} | {km:.1f} | | | | | |"
                      for name, (sinr, handovers, km) in PAPER_TABLE_II.items())
    table_3d = format_table_3d(plans_3d)
    sentence = what_planning_buys(plans_3d, f"shortest at {top_m}", "optimum in 3D")
    write_text_atomic(out / "table.md", "# Plans from A to B (cf. the paper's Table II)\n\n" + table + "\n" + paper
                      + "\n\n" + PAPER_NOTE + "\n")
    write_text_atomic(out / "table_3d.md", f"# Plans in the {_band(layered)} band from A to B\n\n" + table_3d
                      + "\n\n" + sentence + "\n")
    report = _report(scenario, realistic, city_obj, channel_map, layered, start, goal, table + "\n" + paper, table_3d,
                     sentence, evaluations, plans)
    if real is not None:
        report += "\n".join([
            "", f"## Part 3: {real['city']}, a real city as an operator covers it", "",
            f"- Sites: `sinroute scenario --city {REAL_CITY} --layout {REAL_LAYOUT}`: {real['assumed']['num_sites']} "
            f"sites on a TR 38.901 hexagonal layout 500 m apart ({real['assumed']['sites_on']['roof']} on the tallest "
            f"roof in reach, {real['assumed']['sites_on']['ground']} on ground masts), three sectors each tilted "
            f"{real['assumed']['downtilt_deg']:g} degrees down, {real['assumed']['site_power_dbm']:g} dBm a site.",
            f"- The grid over the city's buildings, {real['assumed']['grid']['nx']} x {real['assumed']['grid']['ny']} "
            f"cells of {real['assumed']['grid']['cell_m']:g} m in the 30-120 m band; A3 handovers (3 dB, 160 ms); "
            "outage below -6.7 dB, NR's lowest CQI.",
            f"- {real['pairs']} random flights at 120 m; each flown as the shortest route and as the exact flight "
            f"of least outage time, then fewest handovers, within {REAL_TIME_RATIO:g} x the shortest route's time.",
            "", real["table"], "", real["sentence"], "", "![The first flight](real_city_paths.png)", ""])
    write_text_atomic(out / "report.md", report)
    summary = {"sinroute_version": __version__, "city": city_obj.name, "real_city": None if real is None else real["city"],
               "seed": seed, "start": list(start),
               "goal": list(goal), "start_3d": list(start_3d), "goal_3d": list(goal_3d), "trained": bool(train),
               "episodes": episodes, "files": sorted(written), "seconds": round(time.perf_counter() - started, 2)}
    write_text_atomic(out / "demo.json", json_text(summary) + "\n")
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    print(f"wrote {len(written)} files and folders to {out}/ in {summary['seconds']} s", file=sys.stderr)
    return (table + "\n" + paper + "\n\n" + table_3d + "\n\n" + sentence
            + ("" if real is None else "\n\n" + real["table"] + "\n\n" + real["sentence"]))


#: Part 3's city, the TR 38.901 layout of its sites, and its flights (count, least distance [m],
#: flight-time budget against the shortest route).
REAL_CITY, REAL_LAYOUT, REAL_PAIRS, REAL_MIN_DISTANCE_M, REAL_TIME_RATIO = "sionna:florence", "uma", 20, 500.0, 1.2
#: Part 3's cell side [m] (the paper's).
REAL_CELL_M = 50.0


def real_city_part(out: Path, seed: int) -> dict | None:
    """Part 3 (module docstring) into ``out``: its files, table and sentence; None, with a note on
    stderr, where Sionna RT's scenes are not installed."""
    from maps.sources import city_from_sources
    from planner.constrained import distant_pairs, least_outage_within
    from planner.settings import HandoverModel
    from raytrace.sites import city_scenario

    try:
        city = city_from_sources([REAL_CITY])
    except (InputError, ImportError) as exc:
        print(f"part 3 left out: {REAL_CITY} is not available ({' '.join(str(exc).split())[:160]}); "
              f"pip install 'sinroute[sionna]' brings Sionna RT's scenes", file=sys.stderr)
        return None
    scenario, assumed = city_scenario(city, layout=REAL_LAYOUT, seed=seed, cell_m=REAL_CELL_M)
    write_text_atomic(out / "scenario_real.toml", "# sinroute scenario for a city: " + json_text(assumed, indent=None)
                      + "\n" + scenario_to_toml(scenario))
    channel_map = trace(city, scenario)
    channel_map.save(out / "channels_real.npz", immediate=True)
    graph = GridGraph(channel_map, handover=HandoverModel())
    pairs, distance_m = distant_pairs(graph, REAL_PAIRS, REAL_MIN_DISTANCE_M, seed)
    provenance = {"channel_map": str(out / "channels_real.npz"), "source": "raytrace", "sinroute_version": __version__}
    rows = []
    for start, goal in pairs:
        shortest = make_plan(graph, "shortest at 120 m", start, goal, shortest_path(graph, start, goal),
                             provenance=provenance)
        best = make_plan(graph, "least outage in 3D", start, goal,
                         least_outage_within(graph, start, goal, REAL_TIME_RATIO), provenance=provenance)
        rows.append((shortest.metrics, best.metrics, shortest, best))
    first = rows[0]
    plot_sinr_paths(channel_map, {"shortest at 120 m": first[2].path, "least outage in 3D, 1.2 x time": first[3].path},
                    out / "real_city_paths.png", start=pairs[0][0], goal=pairs[0][1],
                    title=f"{city.name}: {assumed['num_sites']} UMa sites, A3 handovers, the first flight")
    first[3].save_json(out / "plan_real_least_outage.json")
    first[2].save_json(out / "plan_real_shortest.json")
    table, sentence = _real_city_text(rows, assumed, distance_m)
    write_text_atomic(out / "table_real.md", f"# {city.name}: the operator's objective\n\n{table}\n\n{sentence}\n")
    return {"files": ["scenario_real.toml", "channels_real.npz", "real_city_paths.png", "table_real.md",
                      "plan_real_least_outage.json", "plan_real_shortest.json"], "table": table, "sentence": sentence,
            "assumed": assumed, "pairs": len(pairs), "city": city.name}


def _real_city_text(rows, assumed: dict, distance_m: float) -> tuple[str, str]:
    """The table of part 3 (median and 90th percentile over its flights) and what it buys, from its numbers."""
    import numpy as np

    def stats(key, which):
        values = np.array([row[which][key] for row in rows], dtype=float)
        return float(np.median(values)), float(np.percentile(values, 90))

    lines = ["| Flight | Outage time (s), median / p90 | Handovers, median / p90 | Ping-pongs, median | Flight time (s), "
             "median | Min SINR (dB), median |", "|---|---:|---:|---:|---:|---:|"]
    for which, name in ((0, "shortest route at 120 m"), (1, f"least outage in 3D within {REAL_TIME_RATIO:g} x time")):
        outage, handovers = stats("outage_time_s", which), stats("handovers", which)
        lines.append(f"| {name} | {outage[0]:.0f} / {outage[1]:.0f} | {handovers[0]:.0f} / {handovers[1]:.0f} | "
                     f"{stats('ping_pongs', which)[0]:.0f} | {stats('flight_time_s', which)[0]:.0f} | "
                     f"{np.median([r[which]['min_sinr_db'] for r in rows if r[which]['min_sinr_db'] is not None]):.1f} |")
    saved_outage = np.array([a["outage_time_s"] - b["outage_time_s"] for a, b, *_ in rows])
    saved_handovers = np.array([a["handovers"] - b["handovers"] for a, b, *_ in rows])
    extra = np.array([b["flight_time_s"] - a["flight_time_s"] for a, b, *_ in rows])
    nothing = int(np.sum((saved_outage <= 1e-9) & (saved_handovers <= 0)))
    sentence = (
        f"Over {len(rows)} flights at least {distance_m:.0f} m apart at 120 m, with {assumed['num_sites']} UMa sites "
        f"({assumed['num_transmitters']} sectors) and A3 handovers, channel-aware 3D planning within "
        f"{REAL_TIME_RATIO:g} x the shortest route's flight time saves a median {np.median(saved_handovers):.0f} "
        f"handover{'' if np.median(saved_handovers) == 1 else 's'} (90th percentile {np.percentile(saved_handovers, 90):.0f}) and {np.median(saved_outage):.0f} s of "
        f"outage (90th percentile {np.percentile(saved_outage, 90):.0f} s) per flight, for a median "
        f"{np.median(extra):+.0f} s of flight time; on {nothing} of the {len(rows)} flights it buys nothing.")
    return "\n".join(lines), sentence


def _start_trainings(executor, out: Path, channels_file: Path, layered_file: Path, seed: int, episodes, start, goal,
                     start_3d, goal_3d):
    """Submit the demo's six trainings; returns the function that waits for them and returns their
    evaluations by key (``ac``, ``ddqn_3d``, ...; :func:`planner.runs.start_trainings`)."""
    channels, channels_3d = str(channels_file.resolve()), str(layered_file.resolve())
    tasks = {
        "ac_3d": TrainingTask("ac", channels_3d, str(out / "ac_3d"), seed, episodes or AC_3D_EPISODES,
                              start_3d, goal_3d, overrides=AC_3D_OVERRIDES),
        "ddqn_3d": TrainingTask("ddqn", channels_3d, str(out / "ddqn_3d"), seed, episodes, start_3d, goal_3d),
        "ac": TrainingTask("ac", channels, str(out / "ac"), seed, episodes, start, goal, overrides=AC_OVERRIDES),
        "ddqn": TrainingTask("ddqn", channels, str(out / "ddqn"), seed, episodes, start, goal),
        "ac_paper": TrainingTask("ac", channels, str(out / "ac_paper"), seed, episodes or PAPER_REWARD_EPISODES["ac"],
                                 start, goal, "paper", PAPER_GOAL_BONUS, overrides=AC_OVERRIDES),
        "ddqn_paper": TrainingTask("ddqn", channels, str(out / "ddqn_paper"), seed,
                                   episodes or PAPER_REWARD_EPISODES["ddqn"], start, goal, "paper", PAPER_GOAL_BONUS),
    }
    for folder in tasks:
        prepare_output_dir(out / folder, what="run folder", keep=True)
    keys = sorted(tasks, key=TRAINING_ORDER.index)
    wait = start_trainings([tasks[k] for k in keys], executor)
    return lambda: dict(zip(keys, wait()))


def _export(out: Path, channel_map, layered, plans: dict, plans_3d: dict) -> list[str]:
    """sinr.tif, plans.geojson (every plan of both parts), plan_optimal.plan and gis_view.png, when
    the city lies somewhere on Earth (the pisa-like preset lies at Pisa); none otherwise."""
    from .exports import plans_geojson, plot_gis_view, write_geotiff, write_qgc_plan

    if channel_map.crs is None or channel_map.origin is None:
        print("the city has no place on Earth: no GeoTIFF, GeoJSON or mission (give --origin-lonlat to trace)",
              file=sys.stderr)
        return []
    write_geotiff(channel_map, out / "sinr.tif", immediate=True)  # read back for gis_view.png
    flat = {name: plan.to_dict() for name, plan in plans.items() if plan.metrics["reached"]}
    collection = plans_geojson(flat, channel_map)
    for feature in plans_geojson({name: plan.to_dict() for name, plan in plans_3d.items()}, layered)["features"]:
        if feature["geometry"]["type"] == "LineString":
            feature["properties"]["name"] = f"{feature['properties']['name']} (3D, sectorised sites)"
            collection["features"].append(feature)
    write_text_atomic(out / "plans.geojson", json_text(collection) + "\n")
    write_qgc_plan(plans["optimal"].to_dict(), channel_map, out / "plan_optimal.plan")
    plot_gis_view(out / "sinr.tif", flat, channel_map, out / "gis_view.png")
    return ["sinr.tif", "plans.geojson", "plan_optimal.plan", "gis_view.png"]


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_").replace("__", "_")


def _band(channel_map) -> str:
    return f"{channel_map.altitude_m[0]:g}-{channel_map.altitude_m[-1]:g} m"


def _range(values, unit: str) -> str:
    low, high = min(values), max(values)
    return f"{low:g} {unit}" if low == high else f"{low:g}-{high:g} {unit}"


def _report(scenario, realistic, city, channel_map, layered, start, goal, table: str, table_3d: str, sentence: str,
            evaluations: dict, plans: dict) -> str:
    """runs/demo/report.md: both parts, readable on its own."""
    radio, grid, tracer = scenario.radio, scenario.grid, scenario.tracer
    sites = ", ".join(f"{t.name} ({t.x_m:g}, {t.y_m:g})" for t in scenario.tx)
    lines = [
        "# sinroute demo: the paper's scenario reproduced, and what altitude buys", "",
        "## Part 1: the paper's scenario", "",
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
        "", "### SINR map and paths", "", "![SINR and paths](sinr_paths.png)", "",
    ]
    if evaluations:
        lines += ["### Learning curves", ""]
        for key, evaluation in evaluations.items():
            m = evaluation["metrics"]
            gap = "n/a" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
            raw = m.get("without_loop_guard") or {}
            alone = ("reaches B, gap " + f"{100 * raw['optimality_gap']:.2f} %" if raw.get("reached")
                     and raw.get("optimality_gap") is not None else "does not reach B")
            lines += [f"`{key}/` ({AGENT_NAMES[evaluation['algo']]}): {evaluation['episodes']} episodes in "
                      f"{evaluation['train_seconds']:.0f} s (seed {evaluation['seed']}); the greedy policy reaches B: "
                      f"{m['reached']}{' (only with the loop guard)' if _needs_guard(evaluation) else ''}, "
                      f"cost gap to the exact optimum {gap}; by its argmax alone, without the loop guard, it "
                      f"{alone}."
                      + {"ac_3d": AC_3D_NOTE, "ac": AC_NOTE, "ac_paper": AC_NOTE}.get(key, ""), "",
                      f"![{key} learning curve]({key}/learning_curve.png)", ""]
    else:
        lines += ["The agents were not trained in this run (`--no-train`).", ""]
    vi = [name for name in plans if name.startswith("VI, paper reward")]
    lines += [
        "### Residual distance to the destination (cf. Fig. 7)", "", "![Fig. 7](fig7_residual_distance.png)", "",
        "### SINR along each path (cf. Fig. 8)", "", "![Fig. 8](fig8_sinr_along_path.png)", "",
        "### Table II", "", table, "", PAPER_NOTE, "", GUARD_NOTE, "",
        "The paper's reward as written: value iteration finds its true optimum. "
        + " ".join(f"{name}: {'reaches B' if plans[name].metrics['reached'] else 'does not reach B'} "
                   f"({plans[name].metrics['num_moves']} moves, {plans[name].metrics['distance_km']:.2f} km)."
                   for name in vi)
        + " Without a goal bonus the reward pays for hovering near high SINR close to B, so its optimum circles "
          "instead of landing (the pictures leave such paths out).", "",
        "What differs from the paper: the city is procedural, not Pisa; the channels are traced by sinroute "
        "(no diffraction), so the map is smoother and interference-limited at 150 m; under the cost reward the "
        "shortest route with few handovers is optimal here, where the paper's reward favours long detours through "
        "high SINR (7 handovers, 5.6-5.7 km against our "
        + _range([p.metrics["distance_km"] for p in plans.values() if p.metrics["reached"]], "km") + ").", "",
        f"## Part 2: the {_band(layered)} band with sectorised sites", "",
        f"- The same sites as {realistic.num_tx} sectors: three TR 38.901 sectors per site (azimuths 30, 150 and "
        f"270 degrees, 10 degree downtilt, {realistic.tx[0].power_dbm:.2f} dBm each, so each site radiates "
        f"{scenario.tx[0].power_dbm:g} dBm).",
        f"- The flight grid in {layered.nz} layers at {', '.join(f'{a:g}' for a in layered.altitude_m)} m above "
        f"the ground; moves up and down one layer at {GridGraph(layered).weights.climb_mps:g} and "
        f"{GridGraph(layered).weights.descent_mps:g} m/s. Cells inside buildings (roofs above the layer) are "
        f"closed: {int(layered.blocked_layers.sum())} of {layered.nz * layered.nx * layered.ny}.",
        f"- A and B are the cells of part 1 at the top layer ({layered.altitude_m[-1]:g} m, the usual regulatory "
        "ceiling), where a fixed-altitude flight would cruise.", "",
        "![SINR per layer](sinr_layers.png)", "", "![Plans in 3D](sinr_paths_3d.png)", "",
        "![Altitude, SINR and serving station along each plan](altitude_profile.png)", "",
        table_3d, "", sentence, "",
        "## For GIS and flight software", "",
        "Where the city lies on Earth (the pisa-like preset: its tower on the Leaning Tower of Pisa), `sinr.tif` "
        "is part 1's map as a GeoTIFF (SINR, serving station, power per station), `plans.geojson` every plan of "
        "both parts in WGS 84, and `plan_optimal.plan` the optimal plan as a QGroundControl mission. "
        "`gis_view.png` is the GeoTIFF and the GeoJSON read back and drawn on longitude and latitude, as a GIS "
        "shows them:", "", "![GIS view](gis_view.png)", "",
        "The shortest route flies the fewest cells at the top layer; the best single altitude descends above A "
        "to the one layer whose exact optimum costs least and climbs back above B; the 2D optimum keeps the top "
        "layer but turns; the 3D optimum chooses altitude and turns together, so it bounds all of them and every "
        "learned plan.", "",
    ]
    return "\n".join(lines)

#!/usr/bin/env python
"""Benchmark the learned planners against the exact optimum, seed by seed, map by map.

For each map, agent (actor-critic, double DQN) and seed: train with the default hyperparameters
on the cost reward, then print seconds, the first training episode that flew from A to B,
whether the greedy policy reaches B and its optimality gap (cost over Dijkstra's minus 1). Then,
per map and agent, reached, median and worst gap and training time, and for the default map the
paper-style table (average SINR, handovers, distance) of each agent's median seed beside the
exact optimum, the shortest path and the paper's rows; a JSON summary in --out.

Maps (``--maps``): ``default`` (the paper's scenario traced over the pisa-like city), ``la4`` and
``la2`` (the DeepMIMO Los Angeles InSite export, every 4th and every 2nd receiver of its 2.5 m
ground grid), ``la1`` (all of it: 81 x 57 cells), ``monaco`` (the Monaco OSM extract, 1 km around
the Casino, traced), ``layered`` (the demo's realistic map: three TR 38.901 sectors per site,
30-120 m in seven layers, A and B at 120 m), ``monaco-layered`` (Monaco as ``monaco``, 100 x 60
cells of 10 m in the seven layers of the UAV band with three sectors per site: 42,000 cells, A
and B at 120 m). Trainings run two at a time on the one executor (``--serial`` for no Ray); a run
of several learners (the actor-critic's default on one altitude, ``learners``) runs alone, its
learners at once on the cores, so that its time is that of the run alone on the machine.

Targets: both agents reach B in 10 of 10 seeds and without the loop guard in at least 9, median
gap <= 2 %, no seed above 5 %, each training under 2 minutes on 2 cores (under 5 minutes on
``la1``, LA at full resolution, 4,617 cells; under 15 on ``monaco-layered``, 42,000 cells).

    python scripts/bench_learning.py [--maps default] [--seeds 10] [--algos ac,ddqn] [--set KEY=VALUE]
                                     [--out runs/bench_learning]

Each run's saved policy is the greedy policy of highest return flown during training (the
default ``select_policy``); the last policy's reach and gap are printed beside it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LA = ROOT.parent / "shared" / "data" / "insite" / "jmoraispk__DeepMIMO" / "la_3p5ghz"
MONACO = ROOT.parent / "shared" / "data" / "osm" / "monaco.osm.gz"
MONACO_CENTER = (7.4277, 43.7393)  # the Casino square


#: Longest training the targets allow [s] per map (120 s on the others): the full-resolution maps
#: of issue 36, LA's 4,617 cells and the 42,000 cells of the layered Monaco map.
TIME_TARGET_S = {"la1": 300, "monaco-layered": 900}


def build_map(name: str, out: Path):
    """(channels file, start, goal) of a benchmark map, written into ``out``."""
    from dataclasses import replace

    from maps.procedural import procedural_city
    from planner.graph import GridGraph
    from raytrace.insite import import_insite
    from raytrace.scenario import default_scenario
    from raytrace.tracer import resolve_city, trace
    from sinroute.demo import uav_band_of

    path = out / f"{name}.npz"
    if name == "default":
        channel_map = trace(procedural_city("pisa-like", seed=0), default_scenario(), progress=False)
    elif name in ("la4", "la2", "la1"):
        channel_map = import_insite(LA).subsample(int(name[2:]))
    elif name in ("monaco", "monaco-layered"):
        from maps.geo import Window
        from maps.osm import city_from_osm

        sys.path.insert(0, str(Path(__file__).parent))
        from crosscheck_sionna import open_ground_sites

        city = city_from_osm(MONACO, window=Window(center=MONACO_CENTER, size_m=1000.0))
        scenario = default_scenario()
        # the paper's five sites moved onto the nearest open ground of Monaco (its streets are narrow)
        sites = open_ground_sites(city, [(t.x_m - 500.0, t.y_m - 500.0) for t in scenario.tx])
        scenario = replace(scenario, grid=replace(scenario.grid, x0_m=-475.0, y0_m=-475.0),
                           tx=tuple(replace(t, x_m=float(x), y_m=float(y)) for t, (x, y) in zip(scenario.tx, sites)))
        if name == "monaco-layered":  # 100 x 60 cells of 10 m in the seven layers of the UAV band: 42,000 cells
            scenario = uav_band_of(scenario)
            scenario = replace(scenario, grid=replace(scenario.grid, nx=100, ny=60, cell_m=10.0, x0_m=-495.0,
                                                      y0_m=-295.0))
        channel_map = trace(city, scenario, progress=False)
    elif name == "layered":
        channel_map = trace(resolve_city("pisa-like", default_scenario()), uav_band_of(default_scenario()),
                            progress=False)
    else:
        raise SystemExit(f"unknown map {name!r}; known: default, la4, la2, la1, monaco, layered, monaco-layered")
    channel_map.save(path)
    graph = GridGraph(channel_map)
    start, goal = graph.default_cells()
    if name in ("layered", "monaco-layered"):
        start, goal = (*start[:2], graph.nz - 1), (*goal[:2], graph.nz - 1)
    return path, start, goal


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.2f} %"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default="default",
                        help="comma-separated: default, la4, la2, la1, monaco, layered, monaco-layered")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--algos", default="ac,ddqn")
    parser.add_argument("--serial", action="store_true", help="no Ray: one training after another")
    parser.add_argument("--num-cpus", type=int, help="cores of the local Ray (default: all)")
    parser.add_argument("--address", help="an existing Ray cluster")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a hyperparameter of every training (JSON value), e.g. --set normalize_signal=true")
    parser.add_argument("--out", default="runs/bench_learning")
    args = parser.parse_args(argv)
    import json

    overrides = []
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides.append((key, json.loads(value)))
        except json.JSONDecodeError:
            raise SystemExit(f"--set {item!r}: the value must be JSON (true, 0.5, \"best\")") from None

    sys.path.insert(0, str(ROOT))
    from dataclasses import fields, replace

    from planner.ac import ACAgent, ACConfig
    from planner.ddqn import DDQNConfig

    for algo in args.algos.split(","):
        config_cls = {"ac": ACConfig, "ddqn": DDQNConfig}.get(algo)
        if config_cls is None:
            raise SystemExit(f"--algos: unknown agent {algo!r}; known: ac, ddqn")
        unknown = [key for key, _ in overrides if key not in {f.name for f in fields(config_cls)}]
        if unknown:
            raise SystemExit(f"--set {unknown[0]}: not a hyperparameter of {algo} (give --algos to train only the "
                             f"agents it belongs to)")

    from infra.executor import executor_from_options
    from infra.fileio import prepare_output_dir, write_json_atomic
    from planner.exact import optimal_path, shortest_path
    from planner.graph import GridGraph
    from planner.metrics import make_plan
    from planner.runs import TrainingTask, run_trainings
    from raytrace.channelmap import ChannelMap
    from sinroute.demo import PAPER_TABLE_II

    def learners_of(task) -> int:
        if task.algo != "ac":
            return 1
        from planner.env_config import EnvConfig

        env = EnvConfig(channel_map=task.channels, start=task.start, goal=task.goal)
        return ACAgent(replace(ACConfig(env=env, seed=task.seed), **dict(task.overrides))).config.learners

    out = prepare_output_dir(args.out)
    summary, tables, runs = {}, {}, {}
    print(f"{'map':8} {'agent':6} {'seed':>4} {'train s':>8} {'first reach':>11} {'reached':>8} {'gap':>8} "
          f"{'policy of':>9} {'last: reached':>13} {'gap':>8} {'no guard: reached':>17} {'gap':>8}")
    with executor_from_options(args.serial, args.num_cpus, args.address) as executor:
        for name in args.maps.split(","):
            channels, start, goal = build_map(name, out)
            tasks = [TrainingTask(algo, str(channels.resolve()), str(out / name / f"{algo}_seed{seed}"), seed,
                                  start=start, goal=goal, overrides=tuple(overrides))
                     for algo in args.algos.split(",") for seed in range(args.seeds)]
            prepare_output_dir(out / name)
            # a run of several learners takes the cores itself: alone, so that its time is its own
            alone = [i for i, task in enumerate(tasks) if learners_of(task) > 1]
            together = [i for i in range(len(tasks)) if i not in alone]
            done = dict(zip(together, run_trainings([tasks[i] for i in together], executor=executor)))
            for i in alone:
                done[i] = run_trainings([tasks[i]], executor=executor)[0]
            evaluations = [done[i] for i in range(len(tasks))]
            for task, evaluation in zip(tasks, evaluations):
                m = evaluation["metrics"]
                gap = "-" if m["optimality_gap"] is None else f"{100 * m['optimality_gap']:.2f} %"
                last = evaluation["last_policy"]
                last_gap = "-" if last["optimality_gap"] is None else f"{100 * last['optimality_gap']:.2f} %"
                alone = m["without_loop_guard"]
                alone_gap = "-" if alone["optimality_gap"] is None else f"{100 * alone['optimality_gap']:.2f} %"
                print(f"{name:8} {task.algo:6} {task.seed:4d} {evaluation['train_seconds']:8.1f} "
                      f"{str(evaluation['first_reach_episode']):>11} {str(m['reached']):>8} {gap:>8} "
                      f"{evaluation['policy_episode']:>9} {str(last['reached']):>13} {last_gap:>8} "
                      f"{str(alone['reached']):>17} {alone_gap:>8}", flush=True)
                for learner in evaluation.get("learners", []):
                    own = "-" if learner["optimality_gap"] is None else f"{100 * learner['optimality_gap']:.2f} %"
                    print(f"{'':8}   learner {learner['learner']} (seed {learner['seed']}): {learner['train_seconds']:.1f} s, "
                          f"reached {learner['reached']}, gap {own}"
                          + (" <- kept" if learner["learner"] == evaluation["learner"] else ""), flush=True)
                runs.setdefault(name, {}).setdefault(task.algo, []).append(evaluation)
            channel_map = ChannelMap.load(channels)
            graph = GridGraph(channel_map)
            table = {planner: make_plan(graph, planner, start, goal, function(graph, start, goal)).metrics
                     for planner, function in (("optimal", optimal_path), ("shortest", shortest_path))}
            for algo, results in runs[name].items():
                gaps = [e["metrics"]["optimality_gap"] for e in results]
                reached = [g for g in gaps if g is not None]
                median_gap = statistics.median(reached) if len(reached) == len(gaps) else None
                seconds = [e["train_seconds"] for e in results]
                last_gaps = [e["last_policy"]["optimality_gap"] for e in results]
                alone_gaps = [e["metrics"]["without_loop_guard"]["optimality_gap"] for e in results]
                alone_reached = [g for g in alone_gaps if g is not None]
                last_reached = [g for g in last_gaps if g is not None]
                summary.setdefault(name, {})[algo] = {
                    "reached": f"{len(reached)}/{len(gaps)}", "median_gap": median_gap,
                    "max_gap": max(reached) if reached else None,
                    "last_policy": {"reached": f"{len(last_reached)}/{len(last_gaps)}",
                                    "median_gap": statistics.median(last_reached)
                                    if len(last_reached) == len(last_gaps) else None,
                                    "max_gap": max(last_reached) if last_reached else None},
                    "without_loop_guard": {"reached": f"{len(alone_reached)}/{len(alone_gaps)}",
                                           "median_gap": statistics.median(alone_reached) if alone_reached else None,
                                           "max_gap": max(alone_reached) if alone_reached else None},
                    "median_train_seconds": statistics.median(seconds),
                    "max_train_seconds": max(seconds),
                    "targets_met": bool(median_gap is not None and median_gap <= 0.02 and max(reached) <= 0.05
                                        and len(alone_reached) >= 0.9 * len(alone_gaps)
                                        and max(seconds) < TIME_TARGET_S.get(name, 120))}
                ordered = sorted((e for e in results if e["metrics"]["reached"]),
                                 key=lambda e: e["metrics"]["optimality_gap"])
                if ordered:
                    table[f"{algo} (median seed {ordered[len(ordered) // 2]['seed']})"] = \
                        ordered[len(ordered) // 2]["metrics"]
            tables[name] = table

    print("\nsummary:")
    for name, agents in summary.items():
        for algo, s in agents.items():
            median = "-" if s["median_gap"] is None else f"{100 * s['median_gap']:.2f} %"
            worst = "-" if s["max_gap"] is None else f"{100 * s['max_gap']:.2f} %"
            last = s["last_policy"]
            last_median = "-" if last["median_gap"] is None else f"{100 * last['median_gap']:.2f} %"
            last_worst = "-" if last["max_gap"] is None else f"{100 * last['max_gap']:.2f} %"
            print(f"  {name} {algo}: reached {s['reached']}, median gap {median}, worst {worst}, train time median "
                  f"{s['median_train_seconds']:.1f} s, max {s['max_train_seconds']:.1f} s, targets met: "
                  f"{s['targets_met']}; the last policies: reached {last['reached']}, median gap {last_median}, "
                  f"worst {last_worst}; without the loop guard: reached {s['without_loop_guard']['reached']}, "
                  f"median gap {_percent(s['without_loop_guard']['median_gap'])}, "
                  f"worst {_percent(s['without_loop_guard']['max_gap'])}")
    if "default" in tables:
        print("\n| Model | Average SINR (dB) | Handovers | Distance (km) | Cost (s) |")
        print("|---|---:|---:|---:|---:|")
        for name, m in tables["default"].items():
            sinr = "-" if m["avg_sinr_db"] is None else f"{m['avg_sinr_db']:.3f}"
            print(f"| {name} | {sinr} | {m['handovers']} | {m['distance_km']:.2f} | {m['cost']:.1f} |")
        for name, (sinr, handovers, km) in PAPER_TABLE_II.items():
            print(f"| {name} | {sinr:.3f} | {handovers} | {km:.1f} | |")
    write_json_atomic(out / "bench_learning.json", {"summary": summary, "tables": tables, "runs": runs,
                                                    "overrides": dict(overrides)})
    print(f"\nruns and bench_learning.json in {out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

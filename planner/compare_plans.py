"""Plans on two channel maps of one scene, each flown through the other's channels.

The question it answers: if I plan on map A (say sinroute's traced channels) instead of map B
(a real InSite run), how much worse does the UAV fly on B? For every planner and (start, goal)
pair: both paths, their overlap (shared cells over the union) and discrete Frechet distance
[m], each path's metrics on its own map, and each path flown on the other map with its regret
against that map's own optimum (cost there over the optimum there, minus 1).

A path planned on one map may enter a cell that is closed on the other (inside a building
there). It cannot be flown there: its metrics on that map say ``feasible: false`` and
``reached: false``, it has no cost and no regret, and the summary counts such plans
(``infeasible_on_A``, ``infeasible_on_B``). Every regret reported is therefore >= 0.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from infra.errors import InputError
from infra.fileio import atomic_path, prepare_output_dir, write_json_atomic, write_text_atomic
from raytrace.channelmap import ChannelMap
from raytrace.compare import common_cells, common_layers, write_comparison

from .exact import optimal_path, planners_for
from .graph import CostWeights, GridGraph
from .metrics import path_metrics
from .settings import MAX_PAIRS


def crop(channel_map: ChannelMap, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray | None = None) -> ChannelMap:
    """The map on the cells ``ix`` x ``iy`` (and, on a layered map, the layers ``iz``) only."""
    m = channel_map
    if m.is_layered:
        iz = np.arange(m.nz) if iz is None else np.asarray(iz)
        z = m.z_m if m.z_m.ndim == 0 else m.z_m[iz] if m.z_m.ndim == 1 else m.z_m[iz][:, iy][:, :, ix]
        return replace(m, x_m=m.x_m[ix], y_m=m.y_m[iy], z_m=z, altitude_m=m.altitude_m[iz],
                       rx_power_dbm=m.rx_power_dbm[:, iz][:, :, iy][:, :, :, ix],
                       blocked=None if m.blocked is None else m.blocked[iz][:, iy][:, :, ix])
    z = m.z_m if m.z_m.ndim == 0 else m.z_m[np.ix_(iy, ix)]
    return replace(m, x_m=m.x_m[ix], y_m=m.y_m[iy], z_m=z, rx_power_dbm=m.rx_power_dbm[:, iy][:, :, ix],
                   blocked=None if m.blocked is None else m.blocked[np.ix_(iy, ix)])


def align(a: ChannelMap, b: ChannelMap) -> tuple[ChannelMap, ChannelMap]:
    """Both maps cropped to their common cells (a rectangle of the same cells) and, when
    layered, their common altitude layers."""
    for name, m in (("A", a), ("B", b)):
        if not m.is_grid:
            raise InputError(f"map {name} holds {m.nx} receiver points, not a grid: plans need a grid of cells")
    if not np.isclose(a.cell_m, b.cell_m, rtol=1e-3):
        raise InputError(f"the maps disagree on the cell size: A {a.cell_m:g} m, B {b.cell_m:g} m")
    ax, bx, ay, by = common_cells(a, b)
    for idx in (ax, bx, ay, by):
        if np.any(np.diff(idx) != 1):
            raise InputError("the common cells of the two maps do not form one rectangle")
    la, lb = common_layers(a, b)
    if a.is_layered != b.is_layered:
        raise InputError("one map is layered and the other is not; plan on maps with the same altitude layers "
                         "(plan --altitude-m picks one layer)")
    return crop(a, ax, ay, la), crop(b, bx, by, lb)


def discrete_frechet_m(p: np.ndarray, q: np.ndarray) -> float:
    """Discrete Frechet distance between two polylines (n, 2) and (m, 2) [m] (Eiter and Mannila)."""
    d = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=2)
    ca = np.full(d.shape, np.inf)
    ca[0, 0] = d[0, 0]
    for i in range(1, len(p)):
        ca[i, 0] = max(ca[i - 1, 0], d[i, 0])
    for j in range(1, len(q)):
        ca[0, j] = max(ca[0, j - 1], d[0, j])
    for i in range(1, len(p)):
        for j in range(1, len(q)):
            ca[i, j] = max(min(ca[i - 1, j], ca[i - 1, j - 1], ca[i, j - 1]), d[i, j])
    return float(ca[-1, -1])


def _xy(channel_map: ChannelMap, path) -> np.ndarray:
    """(n, 2) x, y [m] of a path's cells; (n, 3) with the altitude on a layered map."""
    cells = np.asarray(path)
    columns = [channel_map.x_m[cells[:, 0]], channel_map.y_m[cells[:, 1]]]
    if channel_map.is_layered:
        columns.append(channel_map.altitude_m[cells[:, 2]])
    return np.column_stack(columns)


def _policy_planner(run: str, maps: dict):
    from .env_config import check_trained_map
    from .run_files import load_policy
    from .training import greedy_rollout

    algo, env_config, act, obs_dim = load_policy(run)
    for label, channel_map in maps.items():
        check_trained_map(env_config, channel_map, source=run, map_name=f"the common grid of the two maps ({label})")

    def plan(graph: GridGraph, start, goal):
        trained_goal = env_config.goal if env_config.goal is not None else graph.default_cells()[1]
        if not (env_config.include_goal or getattr(act, "goal_conditioned", False)) and \
                tuple(goal) != graph.check_cell(trained_goal, "goal"):
            raise InputError(f"the policy was trained to fly to {tuple(trained_goal)} and does not see its goal, so "
                             f"it cannot be compared on the pair {tuple(start)} -> {tuple(goal)}: compare it on its own "
                             f"start and goal (--start, --goal), or give a goal-conditioned policy", source=run)
        config = replace(env_config, start=start, goal=goal, weights=graph.weights.to_dict())
        env = config.make(graph.channel_map)
        if env.observation_space.shape[0] != obs_dim:
            raise InputError("the policy's observation does not fit this map", source=run)
        return greedy_rollout(env, act, config.max_episode_steps)

    return f"policy:{algo}:{Path(run).name}", plan


def regret(metrics: dict, optimum_cost_s: float) -> float | None:
    """Cost of a flown path over the exact optimum of the same map, minus 1 (>= 0); None where
    the path is infeasible there or does not reach the goal, or the optimum costs nothing."""
    if not metrics["reached"] or optimum_cost_s <= 0:
        return None
    value = metrics["cost"] / optimum_cost_s - 1.0
    # the optimum is exact: a feasible path can only tie it, up to the rounding of two float sums
    if value < -1e-9:
        raise AssertionError(f"a feasible path costs {metrics['cost']} s, below the exact optimum {optimum_cost_s} s")
    return max(value, 0.0)


def compare_plans(a: ChannelMap, b: ChannelMap, pairs: list[tuple], *, weights: CostWeights | None = None,
                  policies: list[str] = (), handover=None) -> dict:
    """Per planner and pair: both paths, their overlap and Frechet distance, and the cross regrets,
    every path flown under the one ``handover`` model (the paper's best SINR by default)."""
    a, b = align(a, b)
    graphs = {"A": GridGraph(a, weights, handover), "B": GridGraph(b, weights, handover)}
    pairs = [(graphs["A"].check_cell(start, "start"), graphs["A"].check_cell(goal, "goal")) for start, goal in pairs]
    for start, goal in pairs:
        graphs["B"].check_cell(start, "start")  # open on both maps
        graphs["B"].check_cell(goal, "goal")
    planners = planners_for(graphs["A"])
    for run in policies:
        name, planner = _policy_planner(run, {"A": a, "B": b})
        planners[name] = planner
    optimum = {k: {} for k in graphs}
    results = {name: [] for name in planners}
    for start, goal in pairs:
        for k, g in graphs.items():
            optimum[k][(start, goal)] = g.path_cost_s([g.index(*c) for c in optimal_path(g, start, goal)])
        for name, planner in planners.items():
            paths = {k: planner(g, start, goal) for k, g in graphs.items()}
            row = {"start": list(start), "goal": list(goal)}
            for own, other in (("A", "B"), ("B", "A")):
                path = paths[own]
                on_own = path_metrics(graphs[own], path, goal)
                on_other = path_metrics(graphs[other], path, goal)
                best = optimum[other][(start, goal)]
                row[f"path_{own}"] = [list(c) for c in path]
                row[f"on_{own}_planned_on_{own}"] = on_own
                row[f"on_{other}_planned_on_{own}"] = on_other
                row[f"regret_on_{other}"] = regret(on_other, best)
                row[f"own_gap_on_{own}"] = regret(on_own, optimum[own][(start, goal)])
            cells_a, cells_b = set(map(tuple, paths["A"])), set(map(tuple, paths["B"]))
            row["overlap"] = len(cells_a & cells_b) / len(cells_a | cells_b)
            row["frechet_m"] = discrete_frechet_m(_xy(a, paths["A"]), _xy(b, paths["B"]))
            row["path_changes"] = paths["A"] != paths["B"]
            results[name].append(row)

    def quantile(values, q):
        values = [v for v in values if v is not None]
        return float(np.quantile(values, q)) if values else None

    summary = {}
    for name, rows in results.items():
        regrets = [r["regret_on_B"] for r in rows]
        summary[name] = {
            "pairs": len(rows),
            "median_regret_on_B": quantile(regrets, 0.5),
            "p90_regret_on_B": quantile(regrets, 0.9),
            "median_regret_on_A": quantile([r["regret_on_A"] for r in rows], 0.5),
            "median_own_gap_on_B": quantile([r["own_gap_on_B"] for r in rows], 0.5),
            "share_path_changes": float(np.mean([r["path_changes"] for r in rows])),
            "median_overlap": quantile([r["overlap"] for r in rows], 0.5),
            "median_frechet_m": quantile([r["frechet_m"] for r in rows], 0.5),
            "reached_on_B": float(np.mean([r["on_B_planned_on_A"]["reached"] for r in rows])),
            # plans that enter a cell closed on the other map (inside a building there): not flown, no regret
            "infeasible_on_B": sum(not r["on_B_planned_on_A"]["feasible"] for r in rows),
            "infeasible_on_A": sum(not r["on_A_planned_on_B"]["feasible"] for r in rows),
        }
    return {"grid": {"nx": a.nx, "ny": a.ny, "cell_m": a.cell_m,
                     "x_range_m": [float(a.x_m[0]), float(a.x_m[-1])], "y_range_m": [float(a.y_m[0]), float(a.y_m[-1])]},
            "cost_weights": graphs["A"].weights.to_dict(), "handover_model": graphs["A"].handover.to_dict(),
            "summary": summary, "results": results,
            "aligned": (a, b)}


def parse_pairs_file(path: str | Path, nx: int | None = None, ny: int | None = None) -> list[tuple]:
    """(start, goal) pairs from JSON ``[[[sx, sy], [gx, gy]], ...]`` or lines ``sx,sy,gx,gy``;
    with ``nx``, ``ny`` every cell is checked against the grid (the error names the pair's line)."""
    from infra.fileio import read_bytes

    path = Path(path)
    raw = read_bytes(path)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")  # an older editor's file: its comments may be Latin-1, its numbers are ASCII
    if "\x00" in text:
        raise InputError("is not a text file (it holds NUL bytes)", source=str(path))
    pairs, where = [], []
    try:
        data = json.loads(text)
    except ValueError:  # not JSON (or integers too long to read): lines of numbers, then
        data = None
    except RecursionError:
        raise InputError("JSON nested too deeply to be a list of pairs", source=str(path)) from None
    if data is not None:
        if not isinstance(data, list):
            raise InputError("JSON pairs must be a list [[[sx, sy], [gx, gy]], ...]", source=str(path))
        for number, item in enumerate(data, start=1):
            try:
                (sx, sy), (gx, gy) = item
                cells = [int(v) if isinstance(v, int) and not isinstance(v, bool) else None for v in (sx, sy, gx, gy)]
            except (TypeError, ValueError):
                cells = [None]
            if None in cells:
                raise InputError(f"pair {number}: expected [[sx, sy], [gx, gy]] with integer cells, got {item!r}",
                                 source=str(path))
            pairs.append(((cells[0], cells[1]), (cells[2], cells[3])))
            where.append(f"pair {number}")
    else:
        for number, line in enumerate(text.splitlines(), start=1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                sx, sy, gx, gy = (int(v) for v in line.replace(";", ",").split(","))
            except ValueError:
                raise InputError(f"line {number}: expected sx,sy,gx,gy (four integers), got {line.strip()!r}",
                                 source=str(path)) from None
            pairs.append(((sx, sy), (gx, gy)))
            where.append(f"line {number}")
    if not pairs:
        raise InputError("no pairs", source=str(path))
    if len(pairs) > MAX_PAIRS:
        raise InputError(f"{len(pairs)} pairs; at most {MAX_PAIRS}", source=str(path))
    if nx is not None and ny is not None:
        for (start, goal), place in zip(pairs, where):
            for (ix, iy), what in ((start, "start"), (goal, "goal")):
                if not (0 <= ix < nx and 0 <= iy < ny):
                    raise InputError(f"{place}: {what} {ix},{iy} is outside the common grid of the two maps "
                                     f"(ix 0..{nx - 1}, iy 0..{ny - 1})", source=str(path))
    return pairs


def random_pairs(nx: int, ny: int, count: int, seed: int, min_moves: int = 4,
                 open_cells: np.ndarray | None = None) -> list[tuple]:
    """``count`` reproducible (start, goal) pairs at least ``min_moves`` apart (fewer on grids too
    small for that: then as far apart as the grid allows, and at least one move), among the cells
    where ``open_cells`` ((ny, nx) bool; default all) is true: not inside a building. The goal is
    always connected to the start through open cells (moves E, W, N, S), so that a flight exists.

    Each pair is drawn by choosing the start uniformly and then the goal uniformly among the cells
    of its connected part far enough from it, so the loop makes exactly ``count`` draws.
    """
    import scipy.ndimage

    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 1 <= count <= MAX_PAIRS:
        raise InputError(f"must be an integer from 1 to {MAX_PAIRS}, got {count!r}", key="--random-pairs")
    if nx * ny < 2:
        raise InputError(f"the map has a single cell ({nx} x {ny}); a start and a different goal need two",
                         key="--random-pairs")
    open_2d = np.ones((ny, nx), bool) if open_cells is None else np.asarray(open_cells, bool).reshape(ny, nx)
    labels, _ = scipy.ndimage.label(open_2d)  # 4-connected parts of the open cells
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
    allowed = open_2d.ravel()
    gx, gy, part = gx.ravel()[allowed], gy.ravel()[allowed], labels.ravel()[allowed]
    # the farthest any open cell of its own part lies from each (Manhattan distance, from the
    # extremes of x + y and x - y over the part)
    plus, minus = gx + gy, gx - gy
    reach = np.zeros(len(gx), np.int64)
    for label in np.unique(part):
        own = part == label
        p, m = plus[own], minus[own]
        reach[own] = np.maximum.reduce([p.max() - p, p - p.min(), m.max() - m, m - m.min()])
    if len(gx) < 2 or reach.max() < 1:
        raise InputError(f"no two cells of the {nx} x {ny} grid outside buildings are connected by open cells",
                         key="--random-pairs")
    min_moves = max(1, min(min_moves, int(reach.max())))
    rng = np.random.default_rng(seed)
    starts = np.flatnonzero(reach >= min_moves)  # never empty: the two farthest cells of a part are in it
    pairs = []
    for _ in range(int(count)):
        s = int(starts[rng.integers(len(starts))])
        far = np.flatnonzero((part == part[s]) & (np.abs(gx - gx[s]) + np.abs(gy - gy[s]) >= min_moves))
        g = int(far[rng.integers(len(far))])
        pairs.append(((int(gx[s]), int(gy[s])), (int(gx[g]), int(gy[g]))))
    return pairs


def write_report(result: dict, out: Path, labels=("A", "B")) -> None:
    """``metrics.json``, ``report.md`` and PNGs (both SINR maps with both paths of the first
    pair, the channel comparison, the regret distribution)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import plot_sinr_paths

    out = prepare_output_dir(out)
    a, b = result["aligned"]
    channel_metrics = write_comparison(a, b, out / "channels", labels=labels)
    first = {name: rows[0] for name, rows in result["results"].items()}
    for key, m, label in (("A", a, labels[0]), ("B", b, labels[1])):
        paths = {}
        for name, row in first.items():
            paths[f"{name} on {labels[0]}"] = row["path_A"]
            paths[f"{name} on {labels[1]}"] = row["path_B"]
        row0 = next(iter(first.values()))
        plot_sinr_paths(m, paths, out / f"paths_on_{key}.png", start=tuple(row0["start"]), goal=tuple(row0["goal"]),
                        title=f"SINR of {label} with the paths planned on both maps")
    fig, axis = plt.subplots(figsize=(6.4, 4.2), dpi=110, constrained_layout=True)
    for name, rows in result["results"].items():
        regrets = sorted(100 * r["regret_on_B"] for r in rows if r["regret_on_B"] is not None)
        if regrets:
            axis.plot(regrets, np.arange(1, len(regrets) + 1) / len(regrets), label=name)
    axis.set_xlabel(f"regret on {labels[1]} of the plan made on {labels[0]} [%]")
    axis.set_ylabel("CDF over (start, goal) pairs")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    with atomic_path(out / "regret_cdf.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

    serialisable = {k: v for k, v in result.items() if k != "aligned"}
    serialisable["labels"] = list(labels)
    serialisable["channels"] = {k: channel_metrics[k] for k in ("common_cells", "rx_power", "sinr", "serving_agreement")}
    write_json_atomic(out / "metrics.json", serialisable)

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.2f} %"

    def db(v):
        return "n/a (no link both reach)" if v is None else f"{v:.2f} dB"

    lines = [f"# Plans on {labels[0]} flown on {labels[1]}", "",
             f"Common grid: {a.nx} x {a.ny} cells of {a.cell_m:g} m; cost weights {result['cost_weights']}.", "",
             "## Channels", "",
             f"Received power {labels[0]} - {labels[1]} over links both reach: median |error| "
             f"{db(channel_metrics['rx_power']['median_abs_db'])}, 90th percentile "
             f"{db(channel_metrics['rx_power']['p90_abs_db'])}, bias {db(channel_metrics['rx_power']['bias_db'])}; "
             f"links only one reaches {100 * channel_metrics['rx_power']['only_one_reaches']:.1f} %; serving station "
             f"agrees on {100 * channel_metrics['serving_agreement']:.1f} % of cells.", "",
             "![SINR side by side](channels/sinr_side_by_side.png)", "![SINR difference](channels/sinr_difference.png)", "",
             "## Plans", "",
             f"| planner | pairs | median regret on {labels[1]} | 90th pct | its own gap planning on {labels[1]} "
             f"| median regret on {labels[0]} | paths that change | median overlap | median Frechet (m) "
             f"| reached on {labels[1]} | infeasible on {labels[1]} / on {labels[0]} |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s in result["summary"].items():
        lines.append(f"| {name} | {s['pairs']} | {pct(s['median_regret_on_B'])} | {pct(s['p90_regret_on_B'])} | "
                     f"{pct(s['median_own_gap_on_B'])} | {pct(s['median_regret_on_A'])} | {100 * s['share_path_changes']:.0f} % | "
                     f"{s['median_overlap']:.2f} | {s['median_frechet_m']:.0f} | {100 * s['reached_on_B']:.0f} % | "
                     f"{s['infeasible_on_B']} / {s['infeasible_on_A']} |")
    lines += ["", f"Regret on {labels[1]}: cost on {labels[1]} of the path planned on {labels[0]}, over the optimum "
              f"of {labels[1]}, minus 1. Its own gap: the same for the path the planner makes on {labels[1]} itself, "
              f"so the difference is what planning on {labels[0]} costs. Infeasible: plans that enter a cell inside a "
              f"building of the other map; they are not flown there and have no regret.", "", f"![paths on {labels[0]}](paths_on_A.png) ![paths on {labels[1]}](paths_on_B.png)",
              "", "![regret distribution](regret_cdf.png)", ""]
    write_text_atomic(out / "report.md", "\n".join(lines))

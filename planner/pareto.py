"""Pareto sweep over the cost weights: what each trade-off between distance, handovers and
SINR costs, from the exact optimum of every weight setting."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from maps.fileio import atomic_path, prepare_output_dir, write_json_atomic
from raytrace.channelmap import ChannelMap

from .exact import optimal_path
from .graph import CostWeights, GridGraph
from .metrics import path_metrics

HANDOVER_WEIGHTS_S = (0.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
SINR_WEIGHTS_S_PER_DB = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def pareto_sweep(channel_map: ChannelMap, start, goal, base: CostWeights | None = None,
                 handover_weights=HANDOVER_WEIGHTS_S, sinr_weights=SINR_WEIGHTS_S_PER_DB) -> list[dict]:
    """Optimal path for every (w_handover_s, w_sinr_s_per_db); each row flags whether it is
    Pareto-optimal in (distance_km down, handovers down, avg_sinr_db up)."""
    base = base or CostWeights()
    rows, seen = [], {}
    for w_handover in handover_weights:
        for w_sinr in sinr_weights:
            weights = replace(base, w_handover_s=w_handover, w_sinr_s_per_db=w_sinr)
            graph = GridGraph(channel_map, weights)
            path = optimal_path(graph, start, goal)
            m = path_metrics(graph, path, goal)
            key = tuple(map(tuple, path))
            rows.append({"w_handover_s": w_handover, "w_sinr_s_per_db": w_sinr, "distance_km": m["distance_km"],
                         "handovers": m["handovers"], "avg_sinr_db": m["avg_sinr_db"], "min_sinr_db": m["min_sinr_db"],
                         "path_id": seen.setdefault(key, len(seen)), "path": [list(c) for c in path]})
    sinr = np.array([-np.inf if r["avg_sinr_db"] is None else r["avg_sinr_db"] for r in rows])
    objectives = np.column_stack([[r["distance_km"] for r in rows], [r["handovers"] for r in rows], -sinr])
    for i, row in enumerate(rows):
        dominated = np.any(np.all(objectives <= objectives[i], axis=1) & np.any(objectives < objectives[i], axis=1))
        row["pareto"] = bool(not dominated)
    return rows


def write_pareto(rows: list[dict], out: Path, settings: dict) -> None:
    """``pareto.json`` and ``pareto.png`` (distance against handovers and against average SINR)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = prepare_output_dir(out)
    write_json_atomic(out / "pareto.json", {"settings": settings, "rows": rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), dpi=120)
    distance = np.array([r["distance_km"] for r in rows])
    pareto = np.array([r["pareto"] for r in rows])
    for ax, key, label in ((axes[0], "handovers", "handovers"), (axes[1], "avg_sinr_db", "average SINR [dB]")):
        values = np.array([np.nan if r[key] is None else r[key] for r in rows], dtype=float)
        colour = np.log10(1 + np.array([r["w_handover_s"] for r in rows]))
        points = ax.scatter(distance[~pareto], values[~pareto], c=colour[~pareto], cmap="viridis", s=25,
                            alpha=0.5, vmin=colour.min(), vmax=colour.max(), label="dominated")
        ax.scatter(distance[pareto], values[pareto], c=colour[pareto], cmap="viridis", s=70, marker="D",
                   edgecolors="black", vmin=colour.min(), vmax=colour.max(), label="Pareto-optimal")
        ax.set_xlabel("distance [km]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.colorbar(points, ax=axes, label="log10(1 + w_handover_s)")
    fig.suptitle("Optimal paths over the cost weights (w_handover_s x w_sinr_s_per_db)")
    with atomic_path(out / "pareto.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

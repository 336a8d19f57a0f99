"""``sinroute pareto``: the exact trade-off between flight time and outage time of one flight.

The front is :func:`planner.constrained.time_outage_front`: every flight on it is the fastest
with at most its outage time and has the least outage for its flight time; each point also
carries its handovers (the fewest for its two values) and its path. The knee (the point farthest
from the line through the two ends, both axes scaled to their ranges) is the flight an operator
would likely pick: beyond it, each second of outage saved costs more flight time.
"""

from __future__ import annotations

from pathlib import Path

from infra.errors import InputError
from infra.fileio import atomic_path, prepare_output_dir, write_json_atomic

from .constrained import knee, time_outage_front
from .metrics import path_metrics


def pareto_front(graph, start, goal, outage_threshold_db: float) -> dict:
    """The front with the metrics of each point's path and the knee's index."""
    front = time_outage_front(graph, start, goal, outage_threshold_db)
    if not front:
        raise InputError(f"the goal {tuple(goal)} cannot be reached from the start {tuple(start)} (buildings close "
                         f"every way): there is no flight to trade off")
    points = []
    for point in front:
        m = path_metrics(graph, point["path"], goal, outage_threshold_db)
        points.append({"flight_time_s": m["flight_time_s"], "outage_time_s": m["outage_time_s"],
                       "handovers": m["handovers"], "ping_pongs": m["ping_pongs"], "avg_sinr_db": m["avg_sinr_db"],
                       "min_sinr_db": m["min_sinr_db"], "distance_km": m["distance_km"],
                       "path": [list(c) for c in point["path"]]})
    return {"points": points, "knee": knee(front)}


def write_pareto(result: dict, out: Path, settings: dict) -> None:
    """``pareto.json`` and ``pareto.png``: flight time against outage time, the knee marked,
    each point labelled with its handovers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = prepare_output_dir(out)
    write_json_atomic(out / "pareto.json", {"settings": settings, **result})
    points = result["points"]
    time = [p["flight_time_s"] for p in points]
    outage = [p["outage_time_s"] for p in points]
    fig, axis = plt.subplots(figsize=(6.4, 4.4), dpi=120, constrained_layout=True)
    axis.step(time, outage, where="post", color="tab:blue", alpha=0.4)
    axis.plot(time, outage, "o", color="tab:blue", label="Pareto-optimal flights")
    k = result["knee"]
    axis.plot([time[k]], [outage[k]], "*", color="tab:red", markersize=16, label="knee")
    for t, o, p in zip(time, outage, points):
        axis.annotate(f"{p['handovers']} HO", (t, o), textcoords="offset points", xytext=(5, 5), fontsize=8)
    axis.set_xlabel("flight time [s]")
    axis.set_ylabel(f"outage time [s] (SINR below {settings['outage_threshold_db']:g} dB)")
    axis.set_title(f"Flight time against outage, {settings['handover']['kind']} handovers")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    with atomic_path(out / "pareto.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

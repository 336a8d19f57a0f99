"""Metrics of a flight path on a channel map, and the Plan that carries them."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from infra.fileio import write_json_atomic

from .graph import GridGraph, default_start_goal
from .settings import DEFAULT_OUTAGE_THRESHOLD_DB


def path_metrics(
    graph: GridGraph,
    path: list[tuple[int, ...]],
    goal: tuple[int, ...],
    outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB,
) -> dict:
    """Metrics of ``path`` (cells, start and end included) on ``graph``'s channel map.

    Returns a dict: ``avg_sinr_db`` (mean of the SINR in dB over the visited cells some station
    covers, both ends included; null if none is covered), ``min_sinr_db`` (over the same
    cells), ``uncovered_cells`` (visited cells no station reaches, counted in neither average
    nor minimum but in the outage and the cost), ``handovers`` (changes of the serving station
    under ``graph.handover``), ``ping_pongs`` (handovers back within ``ping_pong_s``),
    ``distance_km`` (along the path,
    vertical moves included), ``horizontal_km``, ``climb_m``, ``descent_m``, ``flight_time_s``
    (horizontal moves at ``speed_mps``, vertical ones at ``climb_mps`` / ``descent_mps``),
    ``time_per_altitude_s`` (flight time of the horizontal moves at each altitude above the
    ground [m]; vertical moves under ``"climb"`` and ``"descent"``), ``outage_fraction`` (share
    of visited cells with SINR below ``outage_threshold_db``, uncovered cells included),
    ``outage_time_s`` (flight time of the moves into such cells [s]), ``handover_model``,
    ``outage_threshold_db``, ``num_moves``, ``closed_cells`` (visited cells that are closed on
    this map: inside a building), ``invalid_moves`` (consecutive cells more than one move
    apart), ``feasible`` (neither: the path can be flown on this map), ``reached`` (feasible and
    ends at ``goal``) and ``cost`` [s] (None where the path is not feasible: a flight through a
    building has no cost to compare).
    """
    indices = graph.path_indices(path)
    closed_cells = int(np.sum(graph.blocked[indices]))
    invalid_moves = graph.invalid_moves(indices)
    feasible = closed_cells == 0 and invalid_moves == 0
    flight = graph.serving_graph.replay(indices)  # the serving station along the flight, under graph.handover
    if graph.follows_stations:
        sinr, serving = flight["sinr_db"], flight["serving"]
    else:  # the cell's own, the very arrays the environment and Dijkstra use
        sinr, serving = graph.sinr_db[indices], graph.serving[indices]
    covered = np.isfinite(sinr)
    u, v = indices[:-1], indices[1:]
    layer = graph.nx * graph.ny
    zu, zv = u // layer, v // layer
    horizontal = zu == zv
    seconds = np.asarray(graph.flight_time_s(u, v), dtype=float) if len(u) else np.zeros(0)
    seconds = np.broadcast_to(seconds, u.shape)
    rise_m = graph.altitude_m[zv] - graph.altitude_m[zu] if graph.layered else np.zeros(len(u))
    horizontal_m = float(np.sum(horizontal)) * graph.cell_m
    climb_m, descent_m = float(np.sum(rise_m[rise_m > 0])), float(np.sum(-rise_m[rise_m < 0]))
    per_altitude = {}
    for iz in np.unique(zu[horizontal]):
        altitude = graph.altitude_m[iz]
        key = f"{altitude:g}" if np.isfinite(altitude) else f"layer {iz}"
        per_altitude[key] = float(np.sum(seconds[horizontal & (zu == iz)]))
    if graph.layered:
        per_altitude["climb"] = float(np.sum(seconds[rise_m > 0]))
        per_altitude["descent"] = float(np.sum(seconds[rise_m < 0]))
    return {
        "avg_sinr_db": float(np.mean(sinr[covered])) if covered.any() else None,
        "min_sinr_db": float(np.min(sinr[covered])) if covered.any() else None,
        "uncovered_cells": int(np.sum(~covered)),
        "handovers": int(np.sum(serving[1:] != serving[:-1])),
        "distance_km": (horizontal_m + climb_m + descent_m) / 1000.0,
        "horizontal_km": horizontal_m / 1000.0,
        "climb_m": climb_m,
        "descent_m": descent_m,
        "flight_time_s": float(np.sum(seconds)),
        "time_per_altitude_s": per_altitude,
        "ping_pongs": int(np.sum(flight["ping_pong"])),
        "outage_fraction": float(np.mean(sinr < outage_threshold_db)),
        "outage_time_s": float(np.sum(seconds[sinr[1:] < outage_threshold_db])),
        "outage_threshold_db": float(outage_threshold_db),
        "handover_model": graph.handover.to_dict(),
        "num_moves": int(len(path) - 1),
        "closed_cells": closed_cells,
        "invalid_moves": invalid_moves,
        "feasible": feasible,
        "reached": bool(feasible and indices[-1] == graph.index(*goal)),
        "cost": graph.path_cost_s(indices) if feasible else None,
        "path_altitude_m": [float(a) if np.isfinite(a) else None for a in graph.altitude_m[indices // layer]],
    }


@dataclass(frozen=True)
class Plan:
    """A planned path with what made it and how it flies.

    method : planner name; start, goal : (ix, iy) or (ix, iy, iz); path : list of cells; cost : total move
    cost [s]; cost_weights : the CostWeights as a dict; metrics : :func:`path_metrics`;
    provenance : channel map file, its source and the sinroute version.
    """

    method: str
    start: tuple[int, ...]
    goal: tuple[int, ...]
    path: list[tuple[int, ...]]
    cost: float
    cost_weights: dict
    metrics: dict
    provenance: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "start": list(self.start),
            "goal": list(self.goal),
            "path": [list(c) for c in self.path],
            "cost": self.cost,
            "cost_weights": self.cost_weights,
            "metrics": self.metrics,
            "provenance": self.provenance,
        }

    def save_json(self, path: str | os.PathLike) -> None:
        write_json_atomic(path, self.to_dict())


def make_plan(graph: GridGraph, method: str, start, goal, path, *, outage_threshold_db=DEFAULT_OUTAGE_THRESHOLD_DB, provenance=None) -> Plan:
    """Wrap a path into a :class:`Plan` with its metrics."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    metrics = path_metrics(graph, path, goal, outage_threshold_db)
    if not metrics["feasible"]:  # a planner's path on its own map: anything else is a bug, not an input
        raise AssertionError(f"{method}: the path enters {metrics['closed_cells']} closed cells and makes "
                             f"{metrics['invalid_moves']} invalid moves on the map it was planned on")
    return Plan(
        method=method,
        start=start,
        goal=goal,
        path=[tuple(int(v) for v in c) for c in path],
        cost=metrics["cost"],
        cost_weights=graph.weights.to_dict(),
        metrics=metrics,
        provenance=provenance or {},
    )

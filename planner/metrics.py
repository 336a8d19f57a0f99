"""Metrics of a flight path on a channel map, and the Plan that carries them."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from maps.fileio import write_json_atomic

from .graph import GridGraph

#: SINR below which a cell counts as an outage [dB]: around -5 dB NR's control channels
#: (PDCCH at its highest aggregation level) stop decoding reliably.
DEFAULT_OUTAGE_THRESHOLD_DB = -5.0


def path_metrics(
    graph: GridGraph,
    path: list[tuple[int, int]],
    goal: tuple[int, int],
    outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB,
) -> dict:
    """Metrics of ``path`` (cells, start and end included) on ``graph``'s channel map.

    Returns a dict: ``avg_sinr_db`` (mean of the SINR in dB over the visited cells some station
    covers, both ends included; null if none is covered), ``min_sinr_db`` (over the same
    cells), ``uncovered_cells`` (visited cells no station reaches, counted in neither average
    nor minimum but in the outage and the cost), ``handovers``, ``distance_km``,
    ``flight_time_s``, ``outage_fraction`` (share of visited cells with SINR below
    ``outage_threshold_db``, uncovered cells included), ``outage_threshold_db``, ``num_moves``,
    ``reached`` (path ends at ``goal``) and ``cost`` [s].
    """
    indices = np.array([graph.index(*c) for c in path], dtype=np.int64)
    sinr = graph.sinr_db[indices]
    serving = graph.serving[indices]
    covered = np.isfinite(sinr)
    num_moves = len(path) - 1
    distance_m = num_moves * graph.cell_m
    return {
        "avg_sinr_db": float(np.mean(sinr[covered])) if covered.any() else None,
        "min_sinr_db": float(np.min(sinr[covered])) if covered.any() else None,
        "uncovered_cells": int(np.sum(~covered)),
        "handovers": int(np.sum(serving[1:] != serving[:-1])),
        "distance_km": distance_m / 1000.0,
        "flight_time_s": distance_m / graph.weights.speed_mps,
        "outage_fraction": float(np.mean(sinr < outage_threshold_db)),
        "outage_threshold_db": float(outage_threshold_db),
        "num_moves": int(num_moves),
        "reached": bool(tuple(path[-1]) == tuple(goal)),
        "cost": graph.path_cost_s(indices),
    }


@dataclass(frozen=True)
class Plan:
    """A planned path with what made it and how it flies.

    method : planner name; start, goal : (ix, iy); path : list of (ix, iy); cost : total move
    cost [s]; cost_weights : the CostWeights as a dict; metrics : :func:`path_metrics`;
    provenance : channel map file, its source and the sinroute version.
    """

    method: str
    start: tuple[int, int]
    goal: tuple[int, int]
    path: list[tuple[int, int]]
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
    metrics = path_metrics(graph, path, goal, outage_threshold_db)
    return Plan(
        method=method,
        start=tuple(start),
        goal=tuple(goal),
        path=[tuple(int(v) for v in c) for c in path],
        cost=metrics["cost"],
        cost_weights=graph.weights.to_dict(),
        metrics=metrics,
        provenance=provenance or {},
    )


def default_start_goal(nx: int, ny: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The paper's A and B: (6, 19) and (12, 0) on its 20 x 20 grid, B - A = +300 m east,
    -950 m north. On another grid, the same relative places: A in the top row at 6/19 of the
    width, B in the bottom row at 12/19."""
    if nx < 1 or ny < 1:
        raise ValueError("empty grid")
    scale = (nx - 1) / 19.0
    return (int(round(6 * scale)), ny - 1), (int(round(12 * scale)), 0)

"""Exact planners on the grid graph: Dijkstra on the move cost, and the shortest path.

A path is a list of cells ``[(ix, iy), ...]`` from start to goal, both included.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse.csgraph

from .graph import MOVES, GridGraph


def _walk_back(predecessors: np.ndarray, start: int, goal: int) -> list[int]:
    path = [goal]
    while path[-1] != start:
        previous = int(predecessors[path[-1]])
        if previous < 0:
            raise RuntimeError("goal not reachable")  # cannot happen on a grid: every cell is connected
        path.append(previous)
    return path[::-1]


def optimal_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The path of least total move cost (Dijkstra; exact since every cost is > 0)."""
    s, g = graph.index(*start), graph.index(*goal)
    _, predecessors = scipy.sparse.csgraph.dijkstra(
        graph.cost_matrix(), directed=True, indices=s, return_predecessors=True
    )
    return [graph.cell(i) for i in _walk_back(predecessors, s, g)]


def _bfs_moves(graph: GridGraph, source: int) -> np.ndarray:
    """(num_cells,) fewest moves from ``source`` to every cell."""
    moves = np.full(graph.num_cells, -1, dtype=np.int64)
    moves[source] = 0
    queue = deque([source])
    while queue:
        u = queue.popleft()
        for action in range(len(MOVES)):
            v = graph.step(u, action)
            if v is not None and moves[v] < 0:
                moves[v] = moves[u] + 1
                queue.append(v)
    return moves


def shortest_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Among the paths with the fewest moves, the one of highest summed SINR over its cells.

    Cells without coverage count as ``weights.sinr_floor_db``. With equal length, the highest
    sum is the highest average SINR. Exact: dynamic programming over the layers of the
    breadth-first search.
    """
    s, g = graph.index(*start), graph.index(*goal)
    from_start, to_goal = _bfs_moves(graph, s), _bfs_moves(graph, g)
    length = from_start[g]
    on_a_shortest = (from_start + to_goal) == length
    score = graph.sinr_for_cost_db
    best = np.full(graph.num_cells, -np.inf)
    parent = np.full(graph.num_cells, -1, dtype=np.int64)
    best[s] = score[s]
    layers = sorted(np.flatnonzero(on_a_shortest), key=lambda i: (from_start[i], i))
    for v in layers:
        if v == s:
            continue
        for action in range(len(MOVES)):
            u = graph.step(v, action)
            if u is not None and on_a_shortest[u] and from_start[u] == from_start[v] - 1:
                candidate = best[u] + score[v]
                if candidate > best[v]:
                    best[v], parent[v] = candidate, u
    return [graph.cell(i) for i in _walk_back(parent, s, g)]


PLANNERS = {"optimal": optimal_path, "shortest": shortest_path}

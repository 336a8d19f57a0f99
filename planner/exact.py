"""Exact planners on the grid graph: the optimal path (Dijkstra on the move cost) and the
shortest path (fewest moves).

Both break ties the same way: among the paths of least cost (or fewest moves), the one whose
cells have the highest summed SINR (cells without coverage count as ``sinr_floor_db``). The
path of least cost is found with Dijkstra from the start and from the goal; the ties are
resolved by dynamic programming over the edges that lie on some least-cost path, which form a
directed acyclic graph because every move cost is positive.

A path is a list of cells ``[(ix, iy), ...]`` from start to goal, both included.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from .graph import GridGraph


def _least_cost_then_best_sinr(graph: GridGraph, start, goal, edge_cost: np.ndarray) -> list[tuple[int, int]]:
    """Among the paths of least summed ``edge_cost`` (one per edge of ``graph.edges``), the one
    of highest summed SINR over its cells."""
    s, g = graph.index(*start), graph.index(*goal)
    u, v = graph.edges
    n = graph.num_cells
    matrix = scipy.sparse.csr_matrix((edge_cost, (u, v)), shape=(n, n))
    from_start = scipy.sparse.csgraph.dijkstra(matrix, directed=True, indices=s)
    to_goal = scipy.sparse.csgraph.dijkstra(matrix.T.tocsr(), directed=True, indices=g)
    least = from_start[g]
    tolerance = 1e-9 * max(1.0, least)
    on_a_least_path = np.abs(from_start[u] + edge_cost + to_goal[v] - least) <= tolerance
    du, dv = u[on_a_least_path], v[on_a_least_path]

    score = graph.sinr_for_cost_db
    best = np.full(n, -np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    best[s] = score[s]
    # Edges in order of their tail's distance from the start: every edge into a node is
    # relaxed before that node's own edges, since costs are positive.
    for k in np.lexsort((dv, du, from_start[du])):
        a, b = du[k], dv[k]
        candidate = best[a] + score[b]
        if candidate > best[b]:
            best[b], parent[b] = candidate, a
    path = [g]
    while path[-1] != s:
        path.append(int(parent[path[-1]]))
    return [graph.cell(i) for i in path[::-1]]


def optimal_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The path of least total move cost (exact), ties broken by the highest summed SINR."""
    u, v = graph.edges
    return _least_cost_then_best_sinr(graph, start, goal, graph.move_cost_s(u, v))


def shortest_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The path of fewest moves, ties broken by the highest summed (hence average) SINR."""
    return _least_cost_then_best_sinr(graph, start, goal, np.ones(len(graph.edges[0])))


PLANNERS = {"optimal": optimal_path, "shortest": shortest_path}


def value_iteration(env, gamma: float = 0.96, tol: float = 1e-9, max_iterations: int = 100_000):
    """Exact discounted values and a greedy optimal policy of a UavGridEnv's model ``env.P``.

    Returns ``(value, q, policy)``: (num_cells,), (num_cells, 4), (num_cells,) action indices.
    This is the true optimum of whatever reward the env has, the paper's included.
    """
    num_cells, num_actions = env.graph.num_cells, env.action_space.n
    next_cell = np.zeros((num_cells, num_actions), dtype=np.int64)
    reward = np.zeros((num_cells, num_actions))
    terminal = np.zeros((num_cells, num_actions), dtype=bool)
    for s in range(num_cells):
        for a in range(num_actions):
            ((_, t, r, done),) = env.P[s][a]
            next_cell[s, a], reward[s, a], terminal[s, a] = t, r, done
    goal = env.graph.index(*env.goal)
    value = np.zeros(num_cells)
    for _ in range(max_iterations):
        q = reward + gamma * np.where(terminal, 0.0, value[next_cell])
        new = q.max(axis=1)
        new[goal] = 0.0
        if np.max(np.abs(new - value)) < tol:
            value = new
            break
        value = new
    return value, q, q.argmax(axis=1)


def rollout_policy(env, policy: np.ndarray, max_steps: int) -> list[tuple[int, int]]:
    """Cells visited from the env's start following ``policy`` (action per cell)."""
    graph = env.graph
    cell, goal = graph.index(*env.start), graph.index(*env.goal)
    path = [graph.cell(cell)]
    for _ in range(max_steps):
        cell = env.next_cell(cell, int(policy[cell]))
        path.append(graph.cell(cell))
        if cell == goal:
            break
    return path

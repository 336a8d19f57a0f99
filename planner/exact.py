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

from maps.errors import InputError

from .graph import GridGraph

#: Value iteration stops after this many sweeps whatever the tolerance (each sweep is O(cells)).
MAX_VALUE_ITERATIONS = 100_000
#: Longest roll-out of a policy [moves].
MAX_ROLLOUT_STEPS = 1_000_000


def _least_cost_then_best_sinr(graph: GridGraph, start, goal, edge_cost: np.ndarray) -> list[tuple[int, int]]:
    """Among the paths of least summed ``edge_cost`` (one per edge of ``graph.edges``), the one
    of highest summed SINR over its cells."""
    s, g = graph.index(*start), graph.index(*goal)
    u, v = graph.edges
    n = graph.num_cells
    if s == g:
        return [graph.cell(s)]
    if not (np.all(np.isfinite(edge_cost)) and np.all(edge_cost > 0)):
        # CostWeights and ChannelMap bound every input, so this is a bug, not bad input
        raise ValueError("move costs must be finite and positive for Dijkstra")
    matrix = scipy.sparse.csr_matrix((edge_cost, (u, v)), shape=(n, n))
    from_start = scipy.sparse.csgraph.dijkstra(matrix, directed=True, indices=s)
    to_goal = scipy.sparse.csgraph.dijkstra(matrix.T.tocsr(), directed=True, indices=g)
    least = from_start[g]
    if not np.isfinite(least):
        raise InputError(f"the goal {tuple(goal)} cannot be reached from the start {tuple(start)}")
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
    # Walk the parents back; a simple path has at most n cells, so the walk is bounded.
    path = [g]
    for _ in range(n):
        if path[-1] == s:
            return [graph.cell(i) for i in path[::-1]]
        if parent[path[-1]] < 0:
            break
        path.append(int(parent[path[-1]]))
    raise ValueError("no parent chain from the goal back to the start (inconsistent least-cost edges)")


def optimal_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The path of least total move cost (exact), ties broken by the highest summed SINR."""
    u, v = graph.edges
    return _least_cost_then_best_sinr(graph, start, goal, graph.move_cost_s(u, v))


def shortest_path(graph: GridGraph, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """The path of fewest moves, ties broken by the highest summed (hence average) SINR."""
    return _least_cost_then_best_sinr(graph, start, goal, np.ones(len(graph.edges[0])))


PLANNERS = {"optimal": optimal_path, "shortest": shortest_path}


def check_gamma(gamma, key: str = "gamma") -> float:
    """The discount as a float in (0, 1], or the InputError naming ``key``. 1 (no discount) is
    exact for the cost reward, whose every episode ends at the goal; on the paper's reward the
    sweeps then stop at ``max_iterations``."""
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.floating)) or not (0.0 < gamma <= 1.0):
        raise InputError(f"must be a number greater than 0 and at most 1, got {gamma!r}", key=key)
    return float(gamma)


def check_max_steps(max_steps, key: str = "max_steps") -> int:
    """A roll-out length from 1 to :data:`MAX_ROLLOUT_STEPS`, or the InputError naming ``key``."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) \
            or not 1 <= max_steps <= MAX_ROLLOUT_STEPS:
        raise InputError(f"must be an integer from 1 to {MAX_ROLLOUT_STEPS}, got {max_steps!r}", key=key)
    return int(max_steps)


def value_iteration(env, gamma: float = 0.96, tol: float = 1e-9, max_iterations: int = MAX_VALUE_ITERATIONS):
    """Exact discounted values and a greedy optimal policy of a UavGridEnv's model ``env.P``.

    Returns ``(value, q, policy)``: (num_cells,), (num_cells, 4), (num_cells,) action indices.
    This is the true optimum of whatever reward the env has, the paper's included. The sweeps
    contract by ``gamma`` < 1, so they converge; ``max_iterations`` bounds them regardless.
    """
    gamma = check_gamma(gamma)
    max_iterations = min(int(max_iterations), MAX_VALUE_ITERATIONS)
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
    """Cells visited from the env's start following ``policy`` (action per cell), at most
    ``max_steps`` moves."""
    max_steps = check_max_steps(max_steps)
    graph = env.graph
    cell, goal = graph.index(*env.start), graph.index(*env.goal)
    path = [graph.cell(cell)]
    for _ in range(max_steps):
        cell = env.next_cell(cell, int(policy[cell]))
        path.append(graph.cell(cell))
        if cell == goal:
            break
    return path

"""Exact planners on the grid graph: the optimal path (Dijkstra on the move cost, in 3D on a
layered map) and the shortest path (fewest moves at the start's altitude: the fixed-altitude
baseline).

Both break ties the same way: among the paths of least cost (or fewest moves), the one whose
cells have the highest summed SINR (cells without coverage count as ``sinr_floor_db``). The
path of least cost is found with Dijkstra from the start and from the goal; the ties are
resolved by dynamic programming over the edges that lie on some least-cost path, which form a
directed acyclic graph because every move cost is positive.

A path is a list of cells ``[(ix, iy), ...]`` (``(ix, iy, iz)`` on a layered map) from start to
goal, both included.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from infra.errors import InputError

from .graph import GridGraph
from .settings import MAX_ROLLOUT_STEPS

#: Value iteration stops after this many sweeps whatever the tolerance (each sweep is O(cells)).
MAX_VALUE_ITERATIONS = 100_000


def _least_cost_then_best_sinr(graph: GridGraph, start, goal, edge_cost: np.ndarray,
                               edges: tuple[np.ndarray, np.ndarray] | None = None) -> list[tuple[int, ...]]:
    """Among the paths of least summed ``edge_cost`` (one per edge of ``edges``, by default
    ``graph.edges``), the one of highest summed SINR over its cells."""
    s, g = graph.index(*start), graph.index(*goal)
    u, v = graph.edges if edges is None else edges
    try:
        nodes = least_cost_then_best_score(graph.num_cells, u, v, edge_cost, graph.sinr_for_cost_db, s, np.array([g]))
    except InputError:
        raise InputError(f"the goal {tuple(goal)} cannot be reached from the start {tuple(start)} (buildings "
                         f"close every way)") from None
    return [graph.cell(i) for i in nodes]


def least_cost_then_best_score(num_nodes: int, u: np.ndarray, v: np.ndarray, edge_cost: np.ndarray,
                               node_score: np.ndarray, start: int, goals: np.ndarray) -> list[int]:
    """The nodes of a path from ``start`` to one of ``goals`` of least summed ``edge_cost`` (edges
    ``u`` -> ``v``), and among those of the highest summed ``node_score``: Dijkstra from the start
    and back from the goals (scipy), then dynamic programming over the edges that lie on some
    least-cost path. An InputError when no goal can be reached."""
    goals = np.asarray(goals, dtype=np.int64)
    if start in goals:
        return [int(start)]
    if not (np.all(np.isfinite(edge_cost)) and np.all(edge_cost > 0)):
        # CostWeights and ChannelMap bound every input, so this is a bug, not bad input
        raise ValueError("move costs must be finite and positive for Dijkstra")
    n = num_nodes
    matrix = scipy.sparse.csr_matrix((edge_cost, (u, v)), shape=(n, n))
    from_start = scipy.sparse.csgraph.dijkstra(matrix, directed=True, indices=start)
    to_goal = scipy.sparse.csgraph.dijkstra(matrix.T.tocsr(), directed=True, indices=goals, min_only=True)
    least = float(np.min(from_start[goals])) if len(goals) else np.inf
    if not np.isfinite(least):
        raise InputError("the goal cannot be reached from the start")
    tolerance = 1e-9 * max(1.0, least)
    on_a_least_path = np.abs(from_start[u] + edge_cost + to_goal[v] - least) <= tolerance
    du, dv = u[on_a_least_path], v[on_a_least_path]

    # Edges in order of their tail's distance from the start: every edge into a node is
    # relaxed before that node's own edges, since costs are positive.
    order = np.lexsort((dv, du, from_start[du]))
    parent, best = _best_sinr_parents()(du[order], dv[order], np.asarray(node_score, dtype=float), start, n)
    tied = goals[np.abs(from_start[goals] - least) <= tolerance]
    end = int(tied[np.argmax(best[tied])])
    # Walk the parents back; a simple path has at most n nodes, so the walk is bounded.
    path = [end]
    for _ in range(n):
        if path[-1] == start:
            return path[::-1]
        if parent[path[-1]] < 0:
            break
        path.append(int(parent[path[-1]]))
    raise ValueError("no parent chain from the goal back to the start (inconsistent least-cost edges)")


_KERNEL = []


def _best_sinr_parents():
    """The compiled tie-break: over edges (a, b) in topological order, keep for every node the
    parent of highest summed score (a map of a million cells whose SINR ties everywhere has
    two million such edges; a Python loop over them took 5 s)."""
    if not _KERNEL:
        from infra.jit import compile_kernel

        @compile_kernel()
        def parents(tails, heads, score, start, num_nodes):
            best = np.full(num_nodes, -np.inf)
            parent = np.full(num_nodes, -1, dtype=np.int64)
            best[start] = score[start]
            for k in range(len(tails)):
                a, b = tails[k], heads[k]
                candidate = best[a] + score[b]
                if candidate > best[b]:
                    best[b] = candidate
                    parent[b] = a
            return parent, best

        _KERNEL.append(parents)
    return _KERNEL[0]


def optimal_path(graph: GridGraph, start: tuple, goal: tuple) -> list[tuple[int, ...]]:
    """The path of least total move cost (exact, in 3D on a layered map), ties broken by the
    highest summed SINR."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    if graph.follows_stations:
        return graph.serving_graph.least_cost_path(start, goal)
    u, v = graph.edges
    return _least_cost_then_best_sinr(graph, start, goal, graph.move_cost_s(u, v))


def shortest_path(graph: GridGraph, start: tuple, goal: tuple) -> list[tuple[int, ...]]:
    """The path of fewest horizontal moves at the start's altitude, ties broken by the highest
    summed (hence average) SINR; on a layered map it then climbs or descends to the goal's layer
    above the goal: the fixed-altitude flight every planner is compared with."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    u, v = graph.edges
    if not graph.layered:
        return _least_cost_then_best_sinr(graph, start, goal, np.ones(len(u)))
    iz = start[2]
    layer = graph.nx * graph.ny
    same = (u // layer == iz) & (v // layer == iz)
    above_goal = (goal[0], goal[1], iz)
    if graph.blocked[graph.index(*above_goal)]:
        raise InputError(f"the goal's column is inside a building at the start's altitude "
                         f"({graph.altitude_m[iz]:g} m); the fixed-altitude path cannot reach it", key="goal")
    path = _least_cost_then_best_sinr(graph, start, above_goal, np.ones(int(same.sum())), (u[same], v[same]))
    step = 1 if goal[2] > iz else -1
    for jz in range(iz + step, goal[2] + step, step):
        if graph.blocked[graph.index(goal[0], goal[1], jz)]:
            raise InputError(f"the column above the goal is inside a building at {graph.altitude_m[jz]:g} m",
                             key="goal")
        path.append((goal[0], goal[1], jz))
    return path


def _vertical(graph: GridGraph, ix: int, iy: int, from_iz: int, to_iz: int, what: str) -> list[tuple[int, ...]]:
    """The cells above (ix, iy) from layer ``from_iz`` (excluded) to ``to_iz`` (included)."""
    step = 1 if to_iz > from_iz else -1
    cells = []
    for jz in range(from_iz + step, to_iz + step, step):
        if graph.blocked[graph.index(ix, iy, jz)]:
            raise InputError(f"the column above {ix},{iy} is inside a building at {graph.altitude_m[jz]:g} m", key=what)
        cells.append((ix, iy, jz))
    return cells


def fixed_altitude_path(graph: GridGraph, start: tuple, goal: tuple, iz: int | None = None) -> list[tuple[int, ...]]:
    """The least-cost path that flies every horizontal move in one layer (``iz``, default the
    start's): up or down to it above the start, across it (Dijkstra within the layer), and up
    or down to the goal's layer above the goal. On a single-altitude map: :func:`optimal_path`."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    if not graph.layered:
        return optimal_path(graph, start, goal)
    iz = start[2] if iz is None else int(iz)
    u, v = graph.edges
    layer = graph.nx * graph.ny
    same = (u // layer == iz) & (v // layer == iz)
    first = [start] + _vertical(graph, start[0], start[1], start[2], iz, "start")
    across_start, across_goal = first[-1], (goal[0], goal[1], iz)
    if graph.blocked[graph.index(*across_goal)]:
        raise InputError(f"the goal's column is inside a building at {graph.altitude_m[iz]:g} m", key="goal")
    last = _vertical(graph, goal[0], goal[1], iz, goal[2], "goal")
    if graph.follows_stations:  # the same flight in the (cell, serving station) states
        return graph.serving_graph.least_cost_path(start, goal, edge_mask=fixed_altitude_mask(graph, start, goal, iz))
    across = _least_cost_then_best_sinr(graph, across_start, across_goal, graph.move_cost_s(u[same], v[same]),
                                        (u[same], v[same]))
    return first[:-1] + across + last


def fixed_altitude_mask(graph: GridGraph, start: tuple, goal: tuple, iz: int) -> np.ndarray:
    """(num_edges,) bool over ``graph.serving_graph.edges``: the moves of a flight that flies every
    horizontal move in layer ``iz``: up or down the start's and the goal's columns, across ``iz``."""
    serving = graph.serving_graph
    layer = graph.nx * graph.ny
    cells_u, cells_v = serving.state_cell[serving.edges["u"]], serving.state_cell[serving.edges["v"]]
    columns = [graph.index(start[0], start[1], jz) for jz in range(graph.nz)] + \
        [graph.index(goal[0], goal[1], jz) for jz in range(graph.nz)]
    low, high = min(start[2], goal[2], iz), max(start[2], goal[2], iz)
    columns = [c for c in columns if low <= c // layer <= high]
    layer_u, layer_v = cells_u // layer, cells_v // layer
    vertical = np.isin(cells_u, columns) & np.isin(cells_v, columns) & (layer_u != layer_v)
    return ((layer_u == iz) & (layer_v == iz)) | vertical


def best_altitude_path(graph: GridGraph, start: tuple, goal: tuple) -> list[tuple[int, ...]]:
    """The cheapest of the :func:`fixed_altitude_path` of every layer: the best single altitude
    (the optimum of a flight that changes altitude only above the start and the goal)."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    if not graph.layered:
        return optimal_path(graph, start, goal)
    best, best_cost = None, np.inf
    for iz in range(graph.nz):
        try:
            path = fixed_altitude_path(graph, start, goal, iz)
        except InputError:  # that altitude is closed by buildings on the way
            continue
        cost = graph.path_cost_s([graph.index(*c) for c in path])
        if cost < best_cost - 1e-9:
            best, best_cost = path, cost
    if best is None:
        raise InputError(f"no single altitude leads from {start} to {goal}", key="goal")
    return best


PLANNERS = {"optimal": optimal_path, "shortest": shortest_path, "fixed-altitude": fixed_altitude_path,
            "best-altitude": best_altitude_path}


def planners_for(graph: GridGraph) -> dict:
    """The exact planners that differ on ``graph``: optimal and shortest, and on a layered map also
    the fixed- and best-altitude ones (on a single altitude they are the optimal path)."""
    names = ("optimal", "shortest", "fixed-altitude", "best-altitude") if graph.layered else ("optimal", "shortest")
    return {name: PLANNERS[name] for name in names}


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

    Returns ``(value, q, policy)``: (num_cells,), (num_cells, num_actions), (num_cells,) action
    indices.
    This is the true optimum of whatever reward the env has, the paper's included. The sweeps
    contract by ``gamma`` < 1, so they converge; ``max_iterations`` bounds them regardless.
    """
    gamma = check_gamma(gamma)
    max_iterations = min(int(max_iterations), MAX_VALUE_ITERATIONS)
    num_cells = env.graph.num_cells
    next_cell, reward, terminal = env.next_cells, env.rewards, env.terminals  # the tables of env.P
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

"""Plans in the terms an operator states: flight time, outage time and handovers.

Outage time is the flight time of the moves into cells where the serving station's SINR is
below the outage threshold (:data:`planner.settings.DEFAULT_OUTAGE_THRESHOLD_DB`); handovers
follow the graph's handover model. Both run on the (cell, serving station) states of
:mod:`planner.serving`, so they are exact under either model.

Two constrained plans, each exact:

- :func:`least_outage_within` (``plan --max-time-ratio R``): the least outage time, then the
  fewest handovers, then the least flight time, among flights of at most R times the shortest
  route's flight time;
- :func:`fastest_within_outage` (``plan --max-outage-s T``): the least flight time, then the
  fewest handovers, among flights with at most T seconds of outage;

and :func:`time_outage_front`, the exact Pareto front of flight time against outage time (each
point the fewest handovers for its two values), by the epsilon-constraint method: the fastest
flight, then the fastest with strictly less outage than the last, until no outage is left or
no flight has less.

The method (label setting for a resource-constrained shortest path): a label is a partial flight
with its objective vector P (compared lexicographically, and never smaller after a move, since
every term is non-negative) and its resource R (time or outage). Labels leave a priority queue
in the order of P; a label is kept at its state only if its R is below every R kept there before
(those have a P at most its own, so any other label is dominated), and one whose R plus the least
R still needed to reach the goal (Dijkstra backwards) exceeds the budget is dropped. The first
label kept at a goal state is then the optimum: every feasible flight of smaller P would have
left the queue first. A state keeps a label only when its R decreases strictly, and R takes
finitely many values over simple flights, so the queue empties.
"""

from __future__ import annotations

import heapq
import itertools

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from infra.errors import InputError, is_finite_number

from .settings import DEFAULT_OUTAGE_THRESHOLD_DB

#: Most points of one Pareto front (each a constrained search).
MAX_FRONT_POINTS = 1000
#: Most labels one search may keep; beyond, the grid is too large for an exact answer here.
MAX_LABELS = 20_000_000


def _edge_terms(graph, outage_threshold_db: float) -> dict:
    """Per edge of the state graph: seconds, outage seconds, handovers (0 or 1)."""
    serving = graph.serving_graph
    e = serving.edges
    outage = np.where(e["sinr_db"] < outage_threshold_db, e["seconds"], 0.0)
    return {"u": e["u"], "v": e["v"], "seconds": e["seconds"], "outage_s": outage,
            "handovers": e["handover"].astype(float)}


def _to_goal(num_states: int, u, v, weight, goals) -> np.ndarray:
    """The least summed ``weight`` from every state to a goal state (inf where none is reached)."""
    keep = weight > 0
    # zero-weight edges: a sparse matrix drops them, so they are given the smallest positive weight
    # and the result rounded back (exact for the sums of move times these are)
    tiny = np.where(keep, weight, 1e-12)
    matrix = scipy.sparse.csr_matrix((tiny, (v, u)), shape=(num_states, num_states))
    distance = scipy.sparse.csgraph.dijkstra(matrix, directed=True, indices=goals, min_only=True)
    return np.where(np.isfinite(distance), np.maximum(0.0, distance - 1e-12 * num_states), np.inf)


def _search(graph, start: tuple, goal: tuple, primary: tuple[str, ...], resource: str, budget: float,
            outage_threshold_db: float, edge_mask: np.ndarray | None = None):
    """The label-setting search of the module docstring: the least ``primary`` (names of edge
    terms, compared lexicographically) with summed ``resource`` at most ``budget``, over the
    edges of ``edge_mask`` (all by default). Returns the cell path and its totals, or None when no
    flight meets the budget."""
    serving = graph.serving_graph
    terms = _edge_terms(graph, outage_threshold_db)
    if edge_mask is not None:
        terms = {k: a[edge_mask] for k, a in terms.items()}
    u, v = terms["u"], terms["v"]
    n = serving.num_states
    s = serving.start_state(graph.index(*start))
    goals = np.flatnonzero(serving.state_cell == graph.index(*goal))
    still_needed = _to_goal(n, u, v, terms[resource], goals)
    if still_needed[s] > budget + 1e-9:
        return None
    order = np.argsort(u, kind="stable")
    first = np.searchsorted(u[order], np.arange(n + 1))
    out_v = v[order]
    out_terms = np.column_stack([terms[name][order] for name in primary])
    out_resource = terms[resource][order]
    is_goal = np.zeros(n, bool)
    is_goal[goals] = True
    kept_resource = np.full(n, np.inf)
    tick = itertools.count()
    labels = [(-1, s)]  # (parent label, state) of every label pushed
    queue = [(tuple(0.0 for _ in primary), 0.0, next(tick), 0)]
    while queue:
        if len(labels) > MAX_LABELS:
            raise InputError(f"the search needs more than {MAX_LABELS:,} labels on this grid; give a coarser grid "
                             f"or a looser budget")
        p, r, _, label = heapq.heappop(queue)
        x = labels[label][1]
        if r >= kept_resource[x] - 1e-9:
            continue  # dominated by a label kept before (smaller or equal P, smaller or equal R)
        kept_resource[x] = r
        if is_goal[x]:
            path = []
            while label >= 0:
                parent, state = labels[label]
                path.append(int(serving.state_cell[state]))
                label = parent
            cells = path[::-1]
            return [graph.cell(c) for c in cells], {**{k: float(a) for k, a in zip(primary, p)}, resource: float(r)}
        for k in range(first[x], first[x + 1]):
            y = out_v[k]
            r2 = r + out_resource[k]
            if r2 >= kept_resource[y] - 1e-9 or r2 + still_needed[y] > budget + 1e-9:
                continue
            labels.append((label, y))
            heapq.heappush(queue, (tuple(a + b for a, b in zip(p, out_terms[k])), r2, next(tick), len(labels) - 1))
    return None


def shortest_route_time_s(graph, start: tuple, goal: tuple) -> float:
    """Flight time of the shortest route (:func:`planner.exact.shortest_path`) [s]."""
    from .exact import shortest_path

    path = shortest_path(graph, start, goal)
    indices = graph.path_indices(path)
    return float(np.sum(graph.flight_time_s(indices[:-1], indices[1:]))) if len(indices) > 1 else 0.0


def least_outage_within(graph, start: tuple, goal: tuple, max_time_ratio: float,
                        outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB, *,
                        layer: int | None = None) -> list[tuple] | None:
    """The flight of least outage time, then fewest handovers, then least flight time, within
    ``max_time_ratio`` times the shortest route's flight time (exact). With ``layer``, only
    flights that fly every horizontal move in that layer (:func:`planner.exact.fixed_altitude_mask`),
    None when none of them meets the budget."""
    from .exact import fixed_altitude_mask

    if not (is_finite_number(max_time_ratio) and 1.0 <= max_time_ratio <= 100.0):
        raise InputError(f"must be a number from 1 to 100, got {max_time_ratio!r}", key="--max-time-ratio")
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    budget = max_time_ratio * shortest_route_time_s(graph, start, goal)
    mask = None if layer is None else fixed_altitude_mask(graph, start, goal, layer)
    found = _search(graph, start, goal, ("outage_s", "handovers", "seconds"), "seconds", budget, outage_threshold_db,
                    mask)
    if found is None:
        if layer is not None:
            return None
        raise ValueError("no flight within the time budget, though the shortest route is one")  # a bug, not input
    return found[0]


def fastest_within_outage(graph, start: tuple, goal: tuple, max_outage_s: float,
                          outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB) -> list[tuple]:
    """The flight of least flight time, then fewest handovers, with at most ``max_outage_s``
    seconds of outage (exact); an InputError when no flight has so little outage."""
    if not (is_finite_number(max_outage_s) and 0.0 <= max_outage_s <= 1e7):
        raise InputError(f"must be a number of seconds from 0 to 1e7, got {max_outage_s!r}", key="--max-outage-s")
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    found = _search(graph, start, goal, ("seconds", "handovers", "outage_s"), "outage_s", max_outage_s,
                    outage_threshold_db)
    if found is None:
        raise InputError(f"no flight from {start} to {goal} has at most {max_outage_s:g} s of outage (SINR below "
                         f"{outage_threshold_db:g} dB); the least possible is "
                         f"{least_outage_s(graph, start, goal, outage_threshold_db):g} s", key="--max-outage-s")
    return found[0]


def least_outage_s(graph, start: tuple, goal: tuple, outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB) -> float:
    """The least outage time of any flight from ``start`` to ``goal`` [s] (Dijkstra on outage time)."""
    serving = graph.serving_graph
    terms = _edge_terms(graph, outage_threshold_db)
    goals = np.flatnonzero(serving.state_cell == graph.index(*goal))
    return float(_to_goal(serving.num_states, terms["u"], terms["v"], terms["outage_s"], goals)[
        serving.start_state(graph.index(*start))])


def time_outage_front(graph, start: tuple, goal: tuple,
                      outage_threshold_db: float = DEFAULT_OUTAGE_THRESHOLD_DB) -> list[dict]:
    """The exact Pareto front of flight time against outage time, fastest first: for each point
    its path and its flight time, outage time and handovers (the fewest for those two). Each point
    is the fastest flight with less outage than the one before, the least outage among the
    fastest, so no point is dominated in (time, outage)."""
    start, goal = graph.check_cell(start, "start"), graph.check_cell(goal, "goal")
    front, budget = [], np.inf
    for _ in range(MAX_FRONT_POINTS):
        found = _search(graph, start, goal, ("seconds", "outage_s", "handovers"), "outage_s", budget,
                        outage_threshold_db)
        if found is None:
            break
        path, totals = found
        front.append({"path": path, "flight_time_s": totals["seconds"], "outage_time_s": totals["outage_s"],
                      "handovers": int(round(totals["handovers"]))})
        if totals["outage_s"] <= 1e-9:
            break
        budget = totals["outage_s"] - 1e-6  # strictly less outage than the last point
    return front


def knee(front: list[dict]) -> int:
    """Index of the knee of a time-outage front: the point farthest from the line through its two
    ends, both axes scaled to their ranges (0 for a front of one or two points)."""
    if len(front) < 3:
        return 0
    t = np.array([p["flight_time_s"] for p in front], dtype=float)
    o = np.array([p["outage_time_s"] for p in front], dtype=float)
    t = (t - t.min()) / max(np.ptp(t), 1e-12)
    o = (o - o.min()) / max(np.ptp(o), 1e-12)
    a, b = np.array([t[0], o[0]]), np.array([t[-1], o[-1]])
    direction = (b - a) / max(np.linalg.norm(b - a), 1e-12)
    offsets = np.column_stack([t, o]) - a
    distance = np.abs(offsets[:, 0] * direction[1] - offsets[:, 1] * direction[0])
    return int(np.argmax(distance))


def distant_pairs(graph, count: int, min_distance_m: float, seed: int, layer: int | None = None) -> tuple[list, float]:
    """``count`` seeded (start, goal) pairs of open cells of ``layer`` (default the top one),
    connected through open cells of that layer and at least ``min_distance_m`` apart in a straight
    line (or as far apart as the grid allows); returns them and the distance used [m]."""
    import scipy.ndimage

    if not (isinstance(count, int) and 1 <= count <= 100_000):
        raise InputError(f"must be an integer from 1 to 100000, got {count!r}", key="pairs")
    iz = graph.nz - 1 if layer is None else int(layer)
    open_cells = ~graph.blocked.reshape(graph.nz, graph.ny, graph.nx)[iz]
    labels, _ = scipy.ndimage.label(open_cells)
    iy, ix = np.nonzero(open_cells)
    if len(ix) < 2:
        raise InputError(f"fewer than two open cells in layer {iz}", key="pairs")
    part = labels[iy, ix]
    xy = np.column_stack([ix, iy]) * graph.cell_m
    distance = np.linalg.norm(xy[:, None] - xy[None], axis=2)  # [cells, cells]
    same = part[:, None] == part[None]
    wanted = min(float(min_distance_m), float(np.where(same, distance, 0.0).max()))
    ok = same & (distance >= wanted - 1e-9) & (distance > 0)
    starts = np.flatnonzero(ok.any(axis=1))
    if len(starts) == 0:
        raise InputError(f"no two open cells of layer {iz} are connected", key="pairs")
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(count):
        s = int(starts[rng.integers(len(starts))])
        g = int(rng.choice(np.flatnonzero(ok[s])))
        cell = (lambda k: (int(ix[k]), int(iy[k]), iz)) if graph.layered else (lambda k: (int(ix[k]), int(iy[k])))
        pairs.append((cell(s), cell(g)))
    return pairs, wanted

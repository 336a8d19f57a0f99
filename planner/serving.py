"""Handovers as a network makes them: the (cell, serving station) graph of a flight.

With the ``a3`` model (:class:`planner.settings.HandoverModel`) the station that serves the UAV
depends on where it came from, not only on the cell: it stays until another station's received
power (RSRP) exceeds it by more than the A3 offset for the time to trigger (3GPP TS 38.331, event
A3), then the UAV hands over to the strongest one. The planner's state is therefore (cell,
serving station, cells the A3 condition has held), a product of the grid graph
(docs/DESIGN.md), and every exact planner runs on it, so that the optimum stays exact.

One step of the model, entering cell ``v`` served by ``s`` (:meth:`ServingGraph.step`):

- no station reaches ``v``: no serving station (-1); losing it counts as a handover;
- ``s`` is -1, or ``s`` does not reach ``v`` (radio link failure): the strongest station of ``v``
  serves (re-establishment, counted as a handover);
- another station is stronger than ``s`` by more than the offset in ``v``: the condition holds
  one more cell; after ``trigger_cells`` consecutive cells the UAV hands over to the strongest
  station of ``v``; otherwise the count restarts at 0.

The flight starts served by the strongest station of its first cell. ``best-sinr`` (the paper's
model) is the step that always picks the station of best SINR of ``v`` (equivalently the
strongest; ties to the lower index), so its states are the cells themselves.

SINR along a flight is the serving station's: P_serving / (noise + sum of the others), in watts.
"""

from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from infra.errors import InputError

from .settings import HandoverModel


class ServingGraph:
    """The (cell, serving station, count) states of a GridGraph under a handover model, and
    every move between them with its flight time, handover and SINR.

    Parameters
    ----------
    graph : GridGraph
    model : HandoverModel
    """

    def __init__(self, graph, model: HandoverModel):
        self.graph, self.model = graph, model
        channel_map = graph.channel_map
        power_w = np.moveaxis(channel_map.rx_power_w.reshape(channel_map.num_tx, -1), 0, 1)  # [num_cells, num_tx]
        self.num_tx = channel_map.num_tx
        with np.errstate(divide="ignore"):
            self.rsrp_db = 10.0 * np.log10(power_w)  # [num_cells, num_tx], -inf where no path
        self.power_w = power_w
        self.noise_w = 10.0 ** ((channel_map.noise_dbm - 30.0) / 10.0)
        self.total_w = power_w.sum(axis=1)  # [num_cells]
        order = np.argsort(-power_w, axis=1, kind="stable")
        self.best = np.where(power_w.max(axis=1) > 0, order[:, 0], -1)  # [num_cells]
        self.second_db = self.rsrp_db[np.arange(len(power_w)), order[:, 1]] if self.num_tx > 1 else \
            np.full(len(power_w), -np.inf)
        self.best_db = self.rsrp_db[np.arange(len(power_w)), order[:, 0]]
        self.a3 = model.kind == "a3"
        self.offset_db = model.a3_offset_db if self.a3 else 0.0
        move_s = graph.horizontal_move_s if graph.horizontal_move_s > 0 else 1.0
        self.trigger_cells = max(1, math.ceil(model.time_to_trigger_s / move_s - 1e-9)) if self.a3 else 1

    # ---- the model -------------------------------------------------------------------------

    def step(self, serving, count, cells):
        """(serving, count, handover) after entering ``cells`` from ``serving`` with the A3
        condition held ``count`` cells; arrays of one shape (see the module docstring)."""
        serving, count, cells = np.asarray(serving), np.asarray(count), np.asarray(cells)
        best = self.best[cells]
        covered = best >= 0
        if not self.a3:
            new = best
            return new, np.zeros_like(count), new != serving
        own_db = np.where(serving >= 0, self.rsrp_db[cells, np.maximum(serving, 0)], -np.inf)
        other_db = np.where(best == serving, self.second_db[cells], self.best_db[cells])
        lost = (serving < 0) | ~np.isfinite(own_db)
        condition = other_db > own_db + self.offset_db
        held = np.where(condition & ~lost, count + 1, 0)
        switch = lost | (held >= self.trigger_cells)
        new = np.where(~covered, -1, np.where(switch, best, serving))
        new_count = np.where(switch | ~covered, 0, held)
        return new, new_count, new != serving

    def sinr_db(self, cells, serving) -> np.ndarray:
        """SINR of ``serving`` in ``cells`` [dB] (-inf where it is -1 or does not reach)."""
        cells, serving = np.asarray(cells), np.asarray(serving)
        own = np.where(serving >= 0, self.power_w[cells, np.maximum(serving, 0)], 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = own / (self.noise_w + self.total_w[cells] - own)
            return np.where(own > 0, 10.0 * np.log10(ratio), -np.inf)

    def replay(self, path_indices) -> dict:
        """The model along a path of cell indices: ``serving`` (n,), ``handover`` (n - 1,) bool,
        ``sinr_db`` (n,) of the serving station, and ``ping_pong`` (n - 1,) bool: handovers back
        to the station served before the previous handover, within ``ping_pong_s`` of flight."""
        cells = np.asarray(path_indices, dtype=np.int64)
        serving = np.empty(len(cells), np.int64)
        handover = np.zeros(max(len(cells) - 1, 0), bool)
        s, c = int(self.best[cells[0]]), 0
        serving[0] = s
        for k in range(1, len(cells)):  # one step per move of the path
            s_new, c_new, ho = self.step(np.array([s]), np.array([c]), cells[k:k + 1])
            s, c = int(s_new[0]), int(c_new[0])
            serving[k], handover[k - 1] = s, bool(ho[0])
        seconds = np.asarray(self.graph.flight_time_s(cells[:-1], cells[1:]), dtype=float) if len(cells) > 1 \
            else np.zeros(0)
        seconds = np.broadcast_to(seconds, handover.shape)
        ping_pong = np.zeros_like(handover)
        elapsed = np.concatenate([[0.0], np.cumsum(seconds)])  # flight time at each cell [s]
        previous = None  # (station before, station after, time) of the last handover
        for k in np.flatnonzero(handover):
            before, after, at = int(serving[k]), int(serving[k + 1]), elapsed[k + 1]
            if previous is not None and after == previous[0] and before == previous[1] and \
                    at - previous[2] <= self.model.ping_pong_s + 1e-9 and after >= 0:
                ping_pong[k] = True
            previous = (before, after, at)
        return {"serving": serving, "handover": handover, "sinr_db": self.sinr_db(cells, serving),
                "ping_pong": ping_pong, "seconds": seconds}

    # ---- the state graph -------------------------------------------------------------------

    def _key(self, cells, serving, count):
        return (np.asarray(cells, np.int64) * (self.num_tx + 1) + (np.asarray(serving, np.int64) + 1)) \
            * self.trigger_cells + np.asarray(count, np.int64)

    def _unkey(self, keys):
        count = keys % self.trigger_cells
        rest = keys // self.trigger_cells
        return rest // (self.num_tx + 1), rest % (self.num_tx + 1) - 1, count

    @cached_property
    def states(self) -> np.ndarray:
        """(num_states,) sorted keys of every state a flight can be in: from the first state of
        every open cell, the closure under every move (it grows at each pass and the keys are
        finitely many, so the loop ends)."""
        graph = self.graph
        open_cells = np.flatnonzero(~graph.blocked)
        keys = np.unique(self._key(open_cells, self.best[open_cells], 0))
        frontier = keys
        limit = graph.num_cells * (self.num_tx + 1) * self.trigger_cells
        for _ in range(limit):
            if len(frontier) == 0:
                break
            cells, serving, count = self._unkey(frontier)
            targets = graph.next_cells[cells]  # [n, num_actions]
            moves = (targets != cells[:, None]).ravel()
            new = self.step(np.repeat(serving, graph.num_actions)[moves], np.repeat(count, graph.num_actions)[moves],
                            targets.ravel()[moves])
            found = np.unique(self._key(targets.ravel()[moves], new[0], new[1]))
            frontier = np.setdiff1d(found, keys, assume_unique=True)
            keys = np.union1d(keys, frontier)
        return keys

    @property
    def num_states(self) -> int:
        return len(self.states)

    @cached_property
    def state_cell(self) -> np.ndarray:
        """(num_states,) cell index of every state."""
        return self._unkey(self.states)[0]

    @cached_property
    def state_serving(self) -> np.ndarray:
        """(num_states,) serving station of every state (-1: none)."""
        return self._unkey(self.states)[1]

    @cached_property
    def state_sinr_db(self) -> np.ndarray:
        """(num_states,) SINR of the serving station in the state's cell [dB]."""
        return self.sinr_db(self.state_cell, self.state_serving)

    def state_of(self, cells, serving, count=0) -> np.ndarray:
        """State indices of (cell, serving, count) triples that exist (an InputError otherwise)."""
        keys = self._key(cells, serving, count)
        index = np.searchsorted(self.states, keys)
        if np.any(index >= len(self.states)) or np.any(self.states[np.minimum(index, len(self.states) - 1)] != keys):
            raise ValueError("no such state")
        return index

    def start_state(self, cell_index: int) -> int:
        """The state a flight starts in: its cell, served by the strongest station there."""
        return int(self.state_of([cell_index], [self.best[cell_index]])[0])

    @cached_property
    def edges(self) -> dict:
        """Every move between states: ``u``, ``v`` (state indices), ``seconds`` (flight time),
        ``handover`` (bool) and ``sinr_db`` (the serving station's in the cell entered)."""
        graph = self.graph
        cells, serving, count = self._unkey(self.states)
        targets = graph.next_cells[cells]
        moves = (targets != cells[:, None]).ravel()
        u = np.repeat(np.arange(self.num_states), graph.num_actions)[moves]
        v_cells = targets.ravel()[moves]
        new_serving, new_count, handover = self.step(serving[u], count[u], v_cells)
        v = np.searchsorted(self.states, self._key(v_cells, new_serving, new_count))
        seconds = np.broadcast_to(np.asarray(graph.flight_time_s(cells[u], v_cells), dtype=float), u.shape)
        return {"u": u, "v": v, "seconds": np.array(seconds), "handover": np.asarray(handover, bool),
                "sinr_db": self.state_sinr_db[v]}

    def edge_cost_s(self, weights=None) -> np.ndarray:
        """The move cost of every edge [s] (:mod:`planner.graph`'s formula, with the serving
        station of the state entered)."""
        w = weights or self.graph.weights
        e = self.edges
        shortfall = np.maximum(0.0, w.sinr_target_db - np.maximum(e["sinr_db"], w.sinr_floor_db))
        return e["seconds"] + w.w_handover_s * e["handover"] + w.w_sinr_s_per_db * shortfall

    def path_cost_s(self, path_indices) -> float:
        """Cost of a path of cell indices under the model [s]."""
        cells = np.asarray(path_indices, dtype=np.int64)
        if len(cells) < 2:
            return 0.0
        replay = self.replay(cells)
        w = self.graph.weights
        shortfall = np.maximum(0.0, w.sinr_target_db - np.maximum(replay["sinr_db"][1:], w.sinr_floor_db))
        return float(np.sum(replay["seconds"] + w.w_handover_s * replay["handover"] + w.w_sinr_s_per_db * shortfall))

    def least_cost_path(self, start: tuple, goal: tuple, edge_mask: np.ndarray | None = None) -> list[tuple]:
        """The path of least cost from ``start`` to ``goal`` (cells) over the states, ties broken
        by the highest summed SINR; ``edge_mask`` keeps only some edges (a fixed altitude)."""
        from .exact import least_cost_then_best_score

        graph = self.graph
        e = self.edges
        cost = self.edge_cost_s()
        u, v = e["u"], e["v"]
        if edge_mask is not None:
            u, v, cost = u[edge_mask], v[edge_mask], cost[edge_mask]
        s = self.start_state(graph.index(*start))
        goals = np.flatnonzero(self.state_cell == graph.index(*goal))
        score = np.maximum(self.state_sinr_db, graph.weights.sinr_floor_db)
        try:
            states = least_cost_then_best_score(self.num_states, u, v, cost, score, s, goals)
        except InputError:
            raise InputError(f"the goal {tuple(goal)} cannot be reached from the start {tuple(start)} (buildings "
                             f"close every way)") from None
        return [graph.cell(c) for c in self.state_cell[states]]

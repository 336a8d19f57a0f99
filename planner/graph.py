"""The grid graph of a ChannelMap: cells, moves, handovers and the cost of every move.

A cell is (ix, iy) on a single-altitude map and (ix, iy, iz) on a layered one; its index is
``(iz * ny + iy) * nx + ix`` (``iy * nx + ix`` with one layer, iz = 0). Moves are E, W, N, S
(+x, -x, +y, -y) and, on a layered map, up and down one layer (+z, -z); a move off the grid or
into a cell inside a building (``ChannelMap.blocked``) is not an edge. A handover is a change
of serving station between two consecutive cells (to or from "no station", -1, counts too).

The cost of the move u -> v, in seconds::

    cell_m / speed_mps                   (horizontal), or
    dz / climb_mps  |  dz / descent_mps  (up | down; dz the spacing of the two layers)
    + w_handover_s * [serving(u) != serving(v)]
    + w_sinr_s_per_db * max(0, sinr_target_db - max(sinr_db(v), sinr_floor_db))

All terms are non-negative, so Dijkstra finds the exact optimum and the learned agents, whose
reward is the negative of this cost, are bounded by it. A single-altitude map is the nz = 1
case of the same graph, with the four horizontal moves only.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from infra.errors import InputError
from raytrace.channelmap import ChannelMap

from .settings import BEST_SINR, WEIGHT_RANGES, CostWeights, HandoverModel  # noqa: F401 (re-exported)

#: Action order of the grid and of the environment: (dx, dy, dz) of E, W, N, S, up, down. A
#: single-altitude map uses the first four.
MOVES = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))
MOVE_NAMES = ("E", "W", "N", "S", "U", "D")


def default_start_goal(nx: int, ny: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The paper's A and B: (6, 19) and (12, 0) on its 20 x 20 grid, B - A = +300 m east,
    -950 m north. On another grid, the same relative places: A in the top row at 6/19 of the
    width, B in the bottom row at 12/19."""
    if nx < 1 or ny < 1:
        raise ValueError("empty grid")
    scale = (nx - 1) / 19.0
    return (int(round(6 * scale)), ny - 1), (int(round(12 * scale)), 0)


class GridGraph:
    """Cells and moves of a ChannelMap (one altitude or several layers) with the cost of every move.

    Parameters
    ----------
    channel_map : ChannelMap
        Must be a regular grid with equal spacing along x and y.
    weights : CostWeights
    handover : HandoverModel
        Which station serves along a flight (default the paper's best SINR of every cell); with
        ``a3`` the costs of paths and the exact planners use :attr:`serving_graph`.
    """

    def __init__(self, channel_map: ChannelMap, weights: CostWeights | None = None,
                 handover: HandoverModel | None = None):
        if not channel_map.is_grid:
            raise InputError(f"the channel map holds {channel_map.nx} receiver points (a route or scattered points), "
                             "not a grid; the planner needs a grid of cells")
        if not channel_map.is_square_grid:
            raise InputError("the planner needs a regular grid with the same spacing along x and y")
        self.channel_map = channel_map
        self.weights = weights or CostWeights()
        # which station serves along a flight; the cell-level arrays below (serving, move costs)
        # are the best-SINR model's, which the environment and the learned planners use
        self.handover = handover or BEST_SINR
        self.nx, self.ny, self.nz = channel_map.nx, channel_map.ny, channel_map.nz
        self.layered = self.nz > 1
        self.num_cells = self.nx * self.ny * self.nz
        self.num_actions = 6 if self.layered else 4
        self.cell_m = channel_map.cell_m
        self.serving = channel_map.serving_layers.ravel()  # [num_cells]
        self.sinr_db = channel_map.sinr_db_layers.ravel()  # [num_cells], -inf where no coverage
        self.blocked = channel_map.blocked_layers.ravel()  # [num_cells]
        altitude = channel_map.altitude_m
        self.altitude_m = np.asarray(altitude if altitude is not None else [np.nan], dtype=float)  # [nz]

    # ---- cells ---------------------------------------------------------------------------

    def index(self, ix: int, iy: int, iz: int = 0) -> int:
        return (int(iz) * self.ny + int(iy)) * self.nx + int(ix)

    def cell(self, index: int) -> tuple[int, ...]:
        """(ix, iy), or (ix, iy, iz) on a layered map."""
        index = int(index)
        ix, rest = index % self.nx, index // self.nx
        iy, iz = rest % self.ny, rest // self.ny
        return (ix, iy, iz) if self.layered else (ix, iy)

    def xyz(self, index) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ix, iy, iz) index arrays of cell indices (iz = 0 on a single-altitude map)."""
        index = np.asarray(index, dtype=np.int64)
        return index % self.nx, (index // self.nx) % self.ny, index // (self.nx * self.ny)

    def check_cell(self, cell, what: str = "cell") -> tuple[int, ...]:
        """Validate an (ix, iy) or (ix, iy, iz) cell; returns the graph's form of it. On a layered
        map a cell without iz is in the lowest layer (where a flight takes off and lands)."""
        values = tuple(int(v) for v in cell)
        if len(values) not in (2, 3):
            raise InputError(f"{','.join(map(str, values))}: expected IX,IY or IX,IY,IZ", key=what)
        ix, iy = values[:2]
        iz = values[2] if len(values) == 3 else 0
        if len(values) == 3 and not self.layered and iz != 0:
            raise InputError(f"{ix},{iy},{iz}: the map has a single altitude (iz 0 only); give IX,IY", key=what)
        if not (0 <= ix < self.nx and 0 <= iy < self.ny and 0 <= iz < self.nz):
            z_range = f", iz 0..{self.nz - 1}" if self.layered else ""
            raise InputError(f"{','.join(map(str, values))} is outside the grid (ix 0..{self.nx - 1}, "
                             f"iy 0..{self.ny - 1}{z_range})", key=what)
        if self.blocked[self.index(ix, iy, iz)]:
            where = f" at {self.altitude_m[iz]:g} m" if np.isfinite(self.altitude_m[iz]) else ""
            raise InputError(f"{','.join(map(str, values))} lies inside a building{where}; choose an open cell",
                             key=what)
        return (ix, iy, iz) if self.layered else (ix, iy)

    def nearest_open(self, cell) -> tuple[int, ...]:
        """``cell`` if it is open, else the open cell of its layer nearest to it (ties: lowest
        index), so that default cells never lie inside a building."""
        values = tuple(int(v) for v in cell)
        ix, iy = values[:2]
        iz = values[2] if len(values) > 2 else 0
        layer_blocked = self.blocked.reshape(self.nz, self.ny, self.nx)[iz]
        if not layer_blocked[iy, ix]:
            return (ix, iy, iz) if self.layered else (ix, iy)
        oy, ox = np.nonzero(~layer_blocked)
        if len(ox) == 0:
            raise InputError(f"every cell of layer {iz} lies inside a building")
        k = int(np.argmin((ox - ix) ** 2 + (oy - iy) ** 2))
        return (int(ox[k]), int(oy[k]), iz) if self.layered else (int(ox[k]), int(oy[k]))

    def default_cells(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The paper's A and B on this grid (:func:`default_start_goal`), in the lowest layer,
        moved to the nearest open cell where a building stands."""
        start, goal = default_start_goal(self.nx, self.ny)
        return self.nearest_open(start), self.nearest_open(goal)

    def step(self, index: int, action: int) -> int | None:
        """The cell reached from ``index`` by ``action`` (see :data:`MOVES`), None off the grid
        or inside a building."""
        ix, iy, iz = (int(v[()]) for v in self.xyz(index))
        dx, dy, dz = MOVES[action]
        jx, jy, jz = ix + dx, iy + dy, iz + dz
        if 0 <= jx < self.nx and 0 <= jy < self.ny and 0 <= jz < self.nz:
            target = self.index(jx, jy, jz)
            return None if self.blocked[target] else target
        return None

    @cached_property
    def next_cells(self) -> np.ndarray:
        """(num_cells, num_actions) int64: the cell each move reaches, as :meth:`step`, and the
        cell itself where the move leaves the grid or enters a building."""
        index = np.arange(self.num_cells, dtype=np.int64)
        ix, iy, iz = self.xyz(index)
        out = np.repeat(index[:, None], self.num_actions, axis=1)
        for a, (dx, dy, dz) in enumerate(MOVES[: self.num_actions]):
            jx, jy, jz = ix + dx, iy + dy, iz + dz
            inside = (jx >= 0) & (jx < self.nx) & (jy >= 0) & (jy < self.ny) & (jz >= 0) & (jz < self.nz)
            target = (jz * self.ny + jy) * self.nx + jx
            ok = inside.copy()
            ok[inside] = ~self.blocked[target[inside]]
            out[ok, a] = target[ok]
        out.flags.writeable = False
        return out

    # ---- costs ---------------------------------------------------------------------------

    @cached_property
    def sinr_for_cost_db(self) -> np.ndarray:
        """(num_cells,) SINR with no-coverage cells at ``sinr_floor_db`` [dB]."""
        return np.maximum(self.sinr_db, self.weights.sinr_floor_db)

    @cached_property
    def shortfall_cost_s(self) -> np.ndarray:
        """(num_cells,) the SINR part of the cost of entering each cell [s]."""
        w = self.weights
        return w.w_sinr_s_per_db * np.maximum(0.0, w.sinr_target_db - self.sinr_for_cost_db)

    @property
    def horizontal_move_s(self) -> float:
        """Flight time of one horizontal move [s]."""
        return self.cell_m / self.weights.speed_mps

    @cached_property
    def layer_spacing_m(self) -> np.ndarray:
        """(nz - 1,) height from each layer to the next [m]."""
        return np.diff(self.altitude_m)

    def flight_time_s(self, u, v):
        """Flight time of the moves u -> v [s] (indices; scalars or arrays)."""
        u, v = np.asarray(u), np.asarray(v)
        if not self.layered:
            return np.full(np.shape(v), self.horizontal_move_s) if np.ndim(v) else self.horizontal_move_s
        zu, zv = u // (self.nx * self.ny), v // (self.nx * self.ny)
        dz_m = np.abs(self.altitude_m[zv] - self.altitude_m[zu])
        speed = np.where(zv > zu, self.weights.climb_mps, self.weights.descent_mps)
        return np.where(zu == zv, self.horizontal_move_s, dz_m / speed)

    def move_cost_s(self, u, v):
        """Cost of the moves u -> v [s] (indices; scalars or arrays)."""
        u, v = np.asarray(u), np.asarray(v)
        handover = self.serving[u] != self.serving[v]
        return self.flight_time_s(u, v) + self.shortfall_cost_s[v] + self.weights.w_handover_s * handover

    @cached_property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) index arrays of every move inside the grid and outside buildings, move by move
        (:data:`MOVES`), each in the order of the cells."""
        cells = np.arange(self.num_cells, dtype=np.int64)
        us, vs = [], []
        for a in range(self.num_actions):
            targets = self.next_cells[:, a]
            moves = (targets != cells) & ~self.blocked
            us.append(cells[moves])
            vs.append(targets[moves])
        return np.concatenate(us), np.concatenate(vs)

    def path_indices(self, path) -> np.ndarray:
        """(n,) int64 cell indices of a path given as (ix, iy[, iz]) cells; a cell off the grid
        raises InputError (a path read from a file, or planned on another grid)."""
        cells = np.asarray(path, dtype=np.int64).reshape(len(path), -1) if len(path) else np.zeros((0, 2), np.int64)
        if cells.shape[1] not in (2, 3) or len(cells) == 0:
            raise InputError("a path is a non-empty list of (ix, iy) or (ix, iy, iz) cells")
        iz = cells[:, 2] if cells.shape[1] == 3 else np.zeros(len(cells), np.int64)
        outside = (cells[:, 0] < 0) | (cells[:, 0] >= self.nx) | (cells[:, 1] < 0) | (cells[:, 1] >= self.ny) | \
            (iz < 0) | (iz >= self.nz)
        if outside.any():
            k = int(np.argmax(outside))
            raise InputError(f"cell {k} of the path, {','.join(map(str, cells[k]))}, is outside the "
                             f"{self.nx} x {self.ny} x {self.nz} grid")
        return (iz * self.ny + cells[:, 1]) * self.nx + cells[:, 0]

    def invalid_moves(self, path_indices) -> int:
        """How many consecutive cells of a path (indices) are more than one move (:data:`MOVES`)
        apart (a jump; staying in a cell, as a roll-out that bumps into the grid's edge does, is a move of 0)."""
        ix, iy, iz = self.xyz(path_indices)
        steps = np.abs(np.diff(ix)) + np.abs(np.diff(iy)) + np.abs(np.diff(iz))
        return int(np.sum(steps > 1))

    @cached_property
    def serving_graph(self):
        """The (cell, serving station) states of a flight under :attr:`handover`
        (:class:`planner.serving.ServingGraph`)."""
        from .serving import ServingGraph

        return ServingGraph(self, self.handover)

    @property
    def follows_stations(self) -> bool:
        """Whether the serving station depends on the flight, not only on the cell (``a3``)."""
        return self.handover.kind == "a3"

    def path_cost_s(self, path_indices) -> float:
        """Total cost of a path given as cell indices [s], under :attr:`handover`."""
        if self.follows_stations:
            return self.serving_graph.path_cost_s(path_indices)
        path_indices = np.asarray(path_indices)
        if len(path_indices) < 2:
            return 0.0
        return float(np.sum(self.move_cost_s(path_indices[:-1], path_indices[1:])))

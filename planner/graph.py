"""The grid graph of a ChannelMap: cells, moves, handovers and the cost of every move.

A cell (ix, iy) is a state; its index is ``iy * nx + ix``. Moves are E, W, N, S (+x, -x, +y,
-y); a move off the grid is not an edge. A handover is a change of serving station between
two consecutive cells (to or from "no station", -1, counts too).

The cost of the move u -> v, in seconds::

    cell_m / speed_mps
    + w_handover_s * [serving(u) != serving(v)]
    + w_sinr_s_per_db * max(0, sinr_target_db - max(sinr_db(v), sinr_floor_db))

All terms are non-negative, so Dijkstra finds the exact optimum and the learned agents, whose
reward is the negative of this cost, are bounded by it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np

from maps.errors import InputError
from raytrace.channelmap import ChannelMap

#: Action order of the grid and of the environment: (dx, dy) of E, W, N, S.
MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1))
MOVE_NAMES = ("E", "W", "N", "S")


#: Allowed range of every weight: (low, high, whether low itself is excluded). The bounds keep
#: every move cost finite and positive on any grid sinroute can hold, so Dijkstra stays exact.
WEIGHT_RANGES = {
    "speed_mps": (0.01, 1000.0, False),
    "w_handover_s": (0.0, 1e6, False),
    "w_sinr_s_per_db": (0.0, 1e6, False),
    "sinr_target_db": (-100.0, 100.0, False),
    "sinr_floor_db": (-100.0, 100.0, False),
}


@dataclass(frozen=True)
class CostWeights:
    """Weights of the move cost; every plan records them.

    Attributes
    ----------
    speed_mps : float
        UAV ground speed [m/s]; the paper's 10 m/s makes a 50 m move last 5 s.
    w_handover_s : float
        Cost of one handover [s]. 10 s, two 50 m moves: a detour of up to two extra moves
        is worth it to avoid one handover (each costs signalling and, in NR, tens of ms of
        interruption with a risk of failure that grows for aerial users).
    w_sinr_s_per_db : float
        Cost per dB of SINR shortfall below ``sinr_target_db`` in the cell entered [s/dB].
        1 s/dB: crossing a cell 5 dB below target costs as much as one extra move.
    sinr_target_db : float
        SINR above which a cell costs only its flight time [dB]. 0 dB: where NR control
        channels decode with margin and a 400 MHz carrier still gives ~400 Mbit/s.
    sinr_floor_db : float
        SINR counted for cells no station reaches (SINR -inf) [dB], so that the cost stays
        finite and such cells can still be crossed at a price.
    """

    speed_mps: float = 10.0
    w_handover_s: float = 10.0
    w_sinr_s_per_db: float = 1.0
    sinr_target_db: float = 0.0
    sinr_floor_db: float = -20.0

    def __post_init__(self):
        for name, (low, high, low_open) in WEIGHT_RANGES.items():
            value = getattr(self, name)
            ok = (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
                  and np.isfinite(value) and (value > low if low_open else value >= low) and value <= high)
            if not ok:
                relation = ">" if low_open else ">="
                raise InputError(f"must be a number {relation} {low:g} and <= {high:g}, got {value!r}", key=name)

    @classmethod
    def from_dict(cls, data, *, source: str | None = None) -> "CostWeights":
        """CostWeights from a plan's or a run's ``cost_weights``; unknown keys are errors."""
        if not isinstance(data, dict):
            raise InputError("cost_weights must be an object", source=source)
        unknown = sorted(set(data) - set(WEIGHT_RANGES))
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r}; allowed: {', '.join(WEIGHT_RANGES)}", source=source,
                             key="cost_weights")
        try:
            return cls(**data)
        except InputError as exc:
            raise InputError(str(exc), source=source) from None

    def to_dict(self) -> dict:
        return asdict(self)


class GridGraph:
    """Cells and moves of a ChannelMap with the cost of every move.

    Parameters
    ----------
    channel_map : ChannelMap
        Must be a regular grid with equal spacing along x and y.
    weights : CostWeights
    """

    def __init__(self, channel_map: ChannelMap, weights: CostWeights | None = None):
        if not channel_map.is_grid:
            raise InputError(f"the channel map holds {channel_map.nx} receiver points (a route or scattered points), "
                             "not a grid; the planner needs a grid of cells")
        if not channel_map.is_square_grid:
            raise InputError("the planner needs a regular grid with the same spacing along x and y")
        self.channel_map = channel_map
        self.weights = weights or CostWeights()
        self.nx, self.ny = channel_map.nx, channel_map.ny
        self.num_cells = self.nx * self.ny
        self.cell_m = channel_map.cell_m
        self.serving = channel_map.serving.ravel()  # [num_cells]
        self.sinr_db = channel_map.sinr_db.ravel()  # [num_cells], -inf where no coverage

    # ---- cells ---------------------------------------------------------------------------

    def index(self, ix: int, iy: int) -> int:
        return int(iy) * self.nx + int(ix)

    def cell(self, index: int) -> tuple[int, int]:
        return int(index % self.nx), int(index // self.nx)

    def check_cell(self, cell, what: str = "cell") -> tuple[int, int]:
        """Validate an (ix, iy) pair against the grid; returns it as ints."""
        ix, iy = (int(v) for v in cell)
        if not (0 <= ix < self.nx and 0 <= iy < self.ny):
            raise InputError(
                f"{ix},{iy} is outside the grid (ix 0..{self.nx - 1}, iy 0..{self.ny - 1})", key=what
            )
        return ix, iy

    def step(self, index: int, action: int) -> int | None:
        """The cell reached from ``index`` by ``action`` (0..3 = E, W, N, S), None off the grid."""
        ix, iy = self.cell(index)
        dx, dy = MOVES[action]
        jx, jy = ix + dx, iy + dy
        if 0 <= jx < self.nx and 0 <= jy < self.ny:
            return self.index(jx, jy)
        return None

    # ---- costs ---------------------------------------------------------------------------

    @cached_property
    def sinr_for_cost_db(self) -> np.ndarray:
        """(num_cells,) SINR with no-coverage cells at ``sinr_floor_db`` [dB]."""
        return np.maximum(self.sinr_db, self.weights.sinr_floor_db)

    @cached_property
    def entry_cost_s(self) -> np.ndarray:
        """(num_cells,) the part of a move's cost that depends only on the cell entered [s]."""
        w = self.weights
        shortfall_db = np.maximum(0.0, w.sinr_target_db - self.sinr_for_cost_db)
        return self.cell_m / w.speed_mps + w.w_sinr_s_per_db * shortfall_db

    def move_cost_s(self, u, v):
        """Cost of the moves u -> v [s] (indices; scalars or arrays)."""
        u, v = np.asarray(u), np.asarray(v)
        handover = self.serving[u] != self.serving[v]
        return self.entry_cost_s[v] + self.weights.w_handover_s * handover

    @cached_property
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) index arrays of every move inside the grid."""
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        ix, iy = ix.ravel(), iy.ravel()
        us, vs = [], []
        for dx, dy in MOVES:
            jx, jy = ix + dx, iy + dy
            ok = (jx >= 0) & (jx < self.nx) & (jy >= 0) & (jy < self.ny)
            us.append(iy[ok] * self.nx + ix[ok])
            vs.append(jy[ok] * self.nx + jx[ok])
        return np.concatenate(us), np.concatenate(vs)

    def path_cost_s(self, path_indices) -> float:
        """Total cost of a path given as cell indices [s]."""
        path_indices = np.asarray(path_indices)
        if len(path_indices) < 2:
            return 0.0
        return float(np.sum(self.move_cost_s(path_indices[:-1], path_indices[1:])))

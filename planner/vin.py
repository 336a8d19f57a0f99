"""A value-iteration network (Tamar et al., "Value Iteration Networks", NeurIPS 2016) as the Q network
of the agents on large grids: it learns what a move costs and plans with it.

Why. On a grid of thousands of cells the values a policy must tell apart are a move's cost (a
quarter of a second on the DeepMIMO LA export's 2.5 m cells) within returns of hundreds of
seconds, and they change sharply from a street to the cell beside it that no station covers. A
multilayer perceptron over the cell's coordinates does not resolve that (on LA at full
resolution the double DQN flew 611 % above the optimum, and reached B only through the loop
guard); exact value iteration needs 127 sweeps over the grid before its greedy path from A is
the optimum, so values learnt move by move from replay spread that far only slowly.

What. The network's parameters are a small perceptron ``c_theta`` that maps what the agent sees
of a move u -> v (:func:`move_features`: the SINR of the cell entered, whether no station covers
it, whether the move hands over, and the move's geometry: horizontal, or its rise or fall in
cell sizes) to the move's cost, ``c = c_min + softplus(c_theta(x))`` (positive, as the planner's
cost). Its output for the map and a goal is

    Q(s, a) = -c(s, a) + gamma * (1 - terminal(s, a)) * V(next(s, a))

with V the fixed point of value iteration on c over the whole grid (:func:`solve`: V(goal) = 0,
V(s) = max over the allowed moves of Q(s, a)), which the network computes itself. The moves'
structure (which cell a move reaches, :attr:`planner.env.UavGridEnv.next_cells`) is the grid's,
fixed, as a VIN's transition kernel on a grid world; what is learnt is the cost, from the rewards
of the moves the agent flies. V is held fixed between refreshes (every target-network copy), so
the gradient of the temporal-difference loss reaches ``c_theta`` through the move's own cost:
the target network's role, for a value map. Nothing in the network depends on the grid's size,
the number of stations or the goal, so one trained network plans any start and goal
(:class:`VinPolicy`): a goal-conditioned policy by construction.

What it costs: each refresh of V is value iteration over all cells (warm-started, so tens to a
few hundred sweeps of a (cells x moves) gather), and a policy plans by value iteration once per
goal. Its greedy path is the exact optimum of the cost it learnt, so its gap measures how well it
learnt the cost.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

#: Values of :func:`move_features` per move.
MOVE_FEATURES = 6
#: SINR range of the features [dB] (clipped), and their scale.
_SINR_CLIP_DB, _SINR_SCALE_DB = (-60.0, 60.0), 10.0
#: Smallest cost of a move the network gives (in the run's reward units, where a horizontal move
#: costs about 1): keeps every cost positive, so value iteration ends.
MIN_MOVE_COST = 1e-2
#: Value iteration stops when no value changes by more than this (reward units) in a sweep.
SOLVE_TOLERANCE = 1e-5


def move_features(graph, next_cells: np.ndarray) -> np.ndarray:
    """(num_cells, num_actions, MOVE_FEATURES) float32: per move u -> v = next_cells[u, a], the SINR
    of v (clipped to +-60 dB, over 10 dB; 0 where no station covers it), whether no station covers
    v, whether the move changes the serving station, whether it is horizontal, and its rise and fall
    in cell sizes (0 for a horizontal move)."""
    u = np.repeat(np.arange(graph.num_cells)[:, None], next_cells.shape[1], axis=1)
    v = next_cells
    sinr = graph.sinr_db[v]
    covered = np.isfinite(sinr)
    sinr = np.where(covered, np.clip(np.nan_to_num(sinr, neginf=0.0), *_SINR_CLIP_DB), 0.0) / _SINR_SCALE_DB
    handover = graph.serving[u] != graph.serving[v]
    if graph.layered:
        rise = graph.altitude_m[v // (graph.nx * graph.ny)] - graph.altitude_m[u // (graph.nx * graph.ny)]
    else:
        rise = np.zeros(v.shape)
    horizontal = rise == 0.0
    out = np.stack([sinr, ~covered, handover, horizontal, np.maximum(rise, 0.0) / graph.cell_m,
                    np.maximum(-rise, 0.0) / graph.cell_m], axis=-1)
    return out.astype(np.float32)


class ValueIterationNetwork(nn.Module):
    """The learnt cost of a move (see the module docstring); ``hidden``: widths of its perceptron.
    :meth:`bind` gives it a map (its move tables); :meth:`solve` plans to a goal on it."""

    def __init__(self, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        layers, width = [], MOVE_FEATURES
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, 1))
        self.cost_net = nn.Sequential(*layers)
        self.tables = None

    def costs(self, features: torch.Tensor) -> torch.Tensor:
        """The cost of the moves whose features are ``features`` (..., MOVE_FEATURES) -> (...)."""
        return MIN_MOVE_COST + F.softplus(self.cost_net(features).squeeze(-1))

    def bind(self, tables: "MoveTables") -> "ValueIterationNetwork":
        self.tables = tables
        return self

    def q_values(self, cells: torch.Tensor, values: torch.Tensor, gamma: float,
                 tables: "MoveTables | None" = None) -> torch.Tensor:
        """(len(cells), num_actions) Q of the cells of the bound map (or of ``tables``) under the value
        map ``values`` (held fixed), not masked."""
        t = tables or self.tables
        cost = self.costs(t.features[cells])
        return -cost + gamma * (~t.terminal[cells]).float() * values[t.next_cells[cells]]

    def solve(self, goal: int, gamma: float, values: torch.Tensor | None = None,
              tables: "MoveTables | None" = None) -> torch.Tensor:
        """(num_cells,) the values of value iteration on the learnt costs to ``goal`` (V(goal) = 0),
        warm-started from ``values``. At most as many sweeps as the grid has cells plus one: with
        every cost positive, each sweep settles at least the cells whose best path has one move
        more, and no best path enters a cell twice (every loop is finite). ``tables``: another map's
        (default: the bound one)."""
        t = tables or self.tables
        with torch.no_grad():
            cost = self.costs(t.features)
            values = torch.zeros(t.num_cells) if values is None else values.clone()
            not_allowed = torch.tensor(-1e18)
            for _ in range(t.num_cells + 1):
                q = torch.where(t.valid, -cost + gamma * values[t.next_cells], not_allowed)
                new = q.max(dim=1).values
                new[goal] = 0.0
                change = float(torch.max(torch.abs(new - values)))
                values = new
                if change <= SOLVE_TOLERANCE:
                    break
        return values


class MoveTables:
    """What a ValueIterationNetwork reads of one map and goal: each move's features, the cell it
    reaches, whether it is allowed (:attr:`planner.env.UavGridEnv.valid_moves`) and whether it ends
    the flight (it enters the goal), as tensors."""

    def __init__(self, env, goal: int | None = None):
        graph = env.graph
        goal = graph.index(*env.goal) if goal is None else int(goal)
        next_cells = graph.next_cells
        self.num_cells, self.goal = graph.num_cells, goal
        self.features = torch.from_numpy(move_features(graph, next_cells))
        self.next_cells = torch.from_numpy(np.array(next_cells, dtype=np.int64))
        self.valid = torch.from_numpy(np.array(env.valid_moves, dtype=bool))
        self.terminal = self.next_cells == goal


class VinPolicy:
    """The greedy policy of a ValueIterationNetwork: :meth:`bind` plans (value iteration on its learnt
    costs) to an env's goal on the env's map and returns ``act(obs, mask) -> action`` for the env's
    current cell, as :func:`planner.networks.greedy_act` does for the other networks."""

    goal_conditioned = True

    def __init__(self, network: ValueIterationNetwork, gamma: float):
        self.network, self.gamma = network, float(gamma)

    def bind(self, env):
        tables = MoveTables(env)
        values = self.network.solve(tables.goal, self.gamma, tables=tables)
        with torch.no_grad():
            q = self.network.q_values(torch.arange(tables.num_cells), values, self.gamma, tables).numpy()

        def act(obs, mask=None) -> int:
            row = q[env._cell]
            return int(np.argmax(row if mask is None else np.where(mask, row, -np.inf)))

        return act

    def __call__(self, obs, mask=None):
        raise TypeError("a value-iteration policy plans on a map: bind it to an env first (VinPolicy.bind)")

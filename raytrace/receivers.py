"""Receivers in a tree of boxes, and the count-then-fill pattern of the compiled path kernels.

The solvers test each candidate (a face sequence, a wedge) against every receiver; the tree lets
a kernel skip whole boxes of receivers at once (:func:`receiver_tree`), and
:func:`count_then_fill` runs a kernel twice, first counting what each candidate yields, then
filling arrays of exactly that size, both on every core.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import numba
import numpy as np

from infra.jit import compile_kernel

_compile = compile_kernel


#: Receivers per leaf of the receiver tree (:func:`receiver_tree`).
RX_PER_LEAF = 16


class ReceiverTree(NamedTuple):
    """A bounding-box tree over n receivers with N nodes, node 0 the root (passed to the kernels
    as its seven arrays, in this order)."""

    order: np.ndarray  # (n,) receiver indices, leaf by leaf
    lo_m: np.ndarray  # (N, 3) each node's box, lowest corner [m]
    hi_m: np.ndarray  # (N, 3) highest corner [m]
    first: np.ndarray  # (N,) each node's receivers: order[first:end]
    end: np.ndarray  # (N,)
    left: np.ndarray  # (N,) children, -1 at leaves
    right: np.ndarray  # (N,)


class ReceiverLattice(NamedTuple):
    """Receivers that lie on a regular lattice of horizontal layers: receiver ``table[k, j, i]``
    (-1 where there is none) sits at (x0 + i dx, y0 + j dy, z[k]); passed to the kernels as its
    three arrays. A flight grid at one or several altitudes over flat ground is one."""

    origin_step: np.ndarray  # (4,) x0, dx, y0, dy [m]
    z_m: np.ndarray  # (nz,) the layers' heights [m]
    table: np.ndarray  # (nz, ny, nx) int64 receiver indices, -1 for none


#: Most layers, and most lattice points per receiver, of a :class:`ReceiverLattice`.
MAX_LATTICE_LAYERS, MAX_LATTICE_POINTS_PER_RX = 64, 4.0


def receiver_lattice(rx_xyz_m: np.ndarray) -> ReceiverLattice | None:
    """The :class:`ReceiverLattice` of the receivers ``rx_xyz_m`` (n, 3) [m], or None when they do
    not form one (fewer than 2 x 2 per layer, heights that vary within a layer, points off a regular
    x-y spacing, two receivers at one point, more than :data:`MAX_LATTICE_LAYERS` layers, or a
    lattice more than :data:`MAX_LATTICE_POINTS_PER_RX` times larger than the receivers)."""
    rx = np.asarray(rx_xyz_m, dtype=float)
    if rx.ndim != 2 or len(rx) < 4 or not np.isfinite(rx).all():
        return None
    z, layer = np.unique(rx[:, 2], return_inverse=True)
    if len(z) > MAX_LATTICE_LAYERS:
        return None
    index = []
    steps = []
    for axis in (0, 1):
        values = np.unique(rx[:, axis])
        if len(values) < 2:
            return None
        step = float(np.min(np.diff(values)))
        k = np.rint((rx[:, axis] - values[0]) / step)
        if step <= 0 or np.max(np.abs(values[0] + k * step - rx[:, axis])) > 1e-6 * max(step, 1.0):
            return None
        index.append(k.astype(np.int64))
        steps.append((float(values[0]), step))
    nx, ny = int(index[0].max()) + 1, int(index[1].max()) + 1
    if len(z) * ny * nx > MAX_LATTICE_POINTS_PER_RX * len(rx) + 1024:
        return None
    table = np.full((len(z), ny, nx), -1, dtype=np.int64)
    table[layer, index[1], index[0]] = np.arange(len(rx))
    if int(np.count_nonzero(table >= 0)) != len(rx):
        return None  # two receivers at one lattice point
    return ReceiverLattice(np.array([steps[0][0], steps[0][1], steps[1][0], steps[1][1]]), z, table)


def receivers_by_leaf(rx_xyz_m: np.ndarray, tree: ReceiverTree) -> np.ndarray:
    """(3, n) C-contiguous: the coordinates [m] of the receivers ``rx_xyz_m`` (n, 3) in the order of
    ``tree`` (leaf by leaf), one row per axis, as the kernels' vector pre-tests of a leaf read them."""
    return np.ascontiguousarray(rx_xyz_m[tree.order].T)


def receiver_tree(rx_xyz_m: np.ndarray, leaf: int = RX_PER_LEAF) -> ReceiverTree:
    """The :class:`ReceiverTree` of the receivers ``rx_xyz_m`` (n, 3) [m], split at the median of
    the widest axis down to ``leaf`` receivers per leaf. Depth <= log2(n / leaf) + 1."""
    n = len(rx_xyz_m)
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return ReceiverTree(empty, np.zeros((0, 3)), np.zeros((0, 3)), empty, empty, empty, empty)
    order = np.arange(n)
    nodes = []  # [first, end, left, right]
    stack = [(0, n, -1, 0)]  # (first, end, parent, side)
    while stack:  # every node splits its range in two non-empty halves: at most 2 n nodes
        first, end, parent, side = stack.pop()
        index = len(nodes)
        nodes.append([first, end, -1, -1])
        if parent >= 0:
            nodes[parent][2 + side] = index
        if end - first > leaf:
            points = rx_xyz_m[order[first:end]]
            axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
            order[first:end] = order[first:end][np.argsort(points[:, axis], kind="stable")]
            middle = (first + end) // 2
            stack += [(middle, end, index, 1), (first, middle, index, 0)]
    nodes = np.array(nodes, dtype=np.int64).reshape(-1, 4)
    ordered = np.concatenate([rx_xyz_m[order], rx_xyz_m[order[-1:]]])  # a last row so that every end indexes
    bounds = nodes[:, :2].ravel()  # reduceat over [first, end) of every node: the even results
    lo = np.minimum.reduceat(ordered, bounds, axis=0)[::2]
    hi = np.maximum.reduceat(ordered, bounds, axis=0)[::2]
    return ReceiverTree(order, np.ascontiguousarray(lo), np.ascontiguousarray(hi), nodes[:, 0].copy(),
                        nodes[:, 1].copy(), nodes[:, 2].copy(), nodes[:, 3].copy())


def lazy_receiver_tree(rx_xyz_m: np.ndarray):
    """A callable that returns :func:`receiver_tree` of ``rx_xyz_m``, built at its first call (one
    build however many threads ask): for the traces on a lattice, where a tree is needed only for
    the sequences the lattice cannot take."""
    lock = threading.Lock()
    built: list[ReceiverTree] = []

    def get() -> ReceiverTree:
        with lock:
            if not built:
                built.append(receiver_tree(rx_xyz_m))
            return built[0]

    return get


#: Sequences a compiled thread takes at a time (each block allocates its working arrays once).
KERNEL_BLOCK = 64


def count_then_fill(count, fill, args: tuple, m: int, k: int):
    """Run a pair of compiled kernels: ``count(*args)`` paths per candidate (m,), then
    ``fill(*args, starts, counts, out_rx, out_points)`` into arrays of that size; returns
    (candidate index (p,), receiver index (p,), points (p, k, 3)), ordered by candidate, then
    receiver (the kernels find a candidate's receivers leaf by leaf of the tree)."""
    return count_then_fill_parts([(None, count, fill, args)], m, k)


def count_then_fill_parts(parts: list, m: int, k: int):
    """:func:`count_then_fill` of candidates split among kernel pairs: ``parts`` is a list of
    (``index``, ``count``, ``fill``, ``args``), the candidates ``index`` (ascending; None for all m)
    handled by that pair, ``args`` holding only theirs. Each part's fill writes its rows where the
    common counts put them, so the result is ordered by candidate as with one pair."""
    counts = np.zeros(m, dtype=np.int64)
    for index, count, _, args in parts:
        if index is None:
            counts[:] = count(*args)
        else:
            counts[index] = count(*args)
    starts = np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64)
    total = int(counts.sum())
    out_rx = np.empty(total, dtype=np.int64)
    out_points = np.empty((total, k, 3))
    for index, _, fill, args in parts:
        if index is None:
            fill(*args, starts, counts, out_rx, out_points)
        else:
            fill(*args, np.ascontiguousarray(starts[index]), np.ascontiguousarray(counts[index]), out_rx, out_points)
    order_by_receiver(starts, counts, out_rx, out_points)
    return np.repeat(np.arange(m), counts), out_rx, out_points


@_compile(parallel=True)
def order_by_receiver(starts, counts, out_rx, out_points):
    """Each candidate's rows (from ``starts``, ``counts`` of them) sorted by receiver, in place
    (a candidate reaches a receiver once, so the order is unique); rows already in order, as the
    lattice kernels' raster often leaves them, are only checked."""
    for s in numba.prange(len(starts)):
        a, b = starts[s], starts[s] + counts[s]
        if b - a < 2:
            continue
        ordered = True
        for i in range(a + 1, b):
            if out_rx[i] < out_rx[i - 1]:
                ordered = False
                break
        if ordered:
            continue
        order = np.argsort(out_rx[a:b])
        out_rx[a:b] = out_rx[a:b][order]
        out_points[a:b] = out_points[a:b][order]

"""Channel map against channel map: received power and SINR on the cells both grids share.

Grids are aligned by coordinates (cell centres equal within 1 % of a cell); transmitters are
matched by name, or by order when the names differ but the counts agree. Differences are A - B.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maps.errors import InputError
from maps.fileio import atomic_path, prepare_output_dir, write_json_atomic

from .channelmap import ChannelMap


def common_points(a: ChannelMap, b: ChannelMap, tolerance_m: float = 0.01):
    """Index arrays (ia, ib) of the receiver points two points maps share (within ``tolerance_m``)."""
    from scipy.spatial import cKDTree

    distance, nearest = cKDTree(b.points_xyz_m).query(a.points_xyz_m, distance_upper_bound=tolerance_m)
    ia = np.flatnonzero(np.isfinite(distance))
    if len(ia) == 0:
        raise InputError(f"the two maps share no receiver point (none within {tolerance_m} m of another)")
    return ia, nearest[ia]


def common_cells(a: ChannelMap, b: ChannelMap):
    """Index arrays (ax, bx, ay, by) of the x and y cell centres the two grids share; for two
    maps of receiver points, the points they share (ay = by = [0])."""
    if not a.is_grid and not b.is_grid:
        ia, ib = common_points(a, b)
        return ia, ib, np.zeros(1, dtype=int), np.zeros(1, dtype=int)
    for name, m in (("A", a), ("B", b)):
        if not m.is_grid:
            raise InputError(f"map {name} holds receiver points and the other a grid; compare two grids or two "
                             f"maps of the same points")
    tol = 0.01 * min(a.cell_m or np.inf, b.cell_m or np.inf)
    tol = 1e-3 if not np.isfinite(tol) else tol

    def match(u, v):
        j = np.searchsorted(v, u)
        out_u, out_v = [], []
        for i, k in enumerate(j):
            for candidate in (k - 1, k):
                if 0 <= candidate < len(v) and abs(v[candidate] - u[i]) <= tol:
                    out_u.append(i)
                    out_v.append(candidate)
                    break
        return np.array(out_u, dtype=int), np.array(out_v, dtype=int)

    ax, bx = match(a.x_m, b.x_m)
    ay, by = match(a.y_m, b.y_m)
    if len(ax) == 0 or len(ay) == 0:
        raise InputError("the two maps share no cell (their cell centres never coincide)")
    return ax, bx, ay, by


def match_transmitters(a: ChannelMap, b: ChannelMap) -> list[tuple[int, int]]:
    names_b = {n: j for j, n in enumerate(b.tx_names)}
    pairs = [(i, names_b[n]) for i, n in enumerate(a.tx_names) if n in names_b]
    if pairs:
        return pairs
    if a.num_tx == b.num_tx:
        return [(i, i) for i in range(a.num_tx)]
    raise InputError(f"cannot match transmitters: no common names and {a.num_tx} against {b.num_tx} stations")


def _stats(diff: np.ndarray) -> dict:
    if diff.size == 0:
        return {"n": 0, "bias_db": None, "median_abs_db": None, "p90_abs_db": None, "rms_db": None}
    return {"n": int(diff.size), "bias_db": float(diff.mean()), "median_abs_db": float(np.median(np.abs(diff))),
            "p90_abs_db": float(np.quantile(np.abs(diff), 0.9)), "rms_db": float(np.sqrt(np.mean(diff ** 2)))}


def _difference(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u - v where both are finite, NaN elsewhere (no -inf - -inf warnings)."""
    both = np.isfinite(u) & np.isfinite(v)
    return np.where(both, np.where(both, u, 0.0) - np.where(both, v, 0.0), np.nan)


def compare_channels(a: ChannelMap, b: ChannelMap) -> dict:
    """Metrics of received power (per transmitter and over all) and of SINR and serving station."""
    ax, bx, ay, by = common_cells(a, b)
    pairs = match_transmitters(a, b)
    pa = a.rx_power_dbm[:, ay][:, :, ax]  # [num_tx_a, ny_common, nx_common]
    pb = b.rx_power_dbm[:, by][:, :, bx]
    per_tx, all_diff, all_a, all_b, only_one, links = {}, [], [], [], 0, 0
    for i, j in pairs:
        u, v = pa[i], pb[j]
        both = np.isfinite(u) & np.isfinite(v)
        one = np.isfinite(u) ^ np.isfinite(v)
        diff = _difference(u, v)[both]
        per_tx[f"{a.tx_names[i]}~{b.tx_names[j]}"] = {
            **_stats(diff), "only_one_reaches": float(one.mean()),
            "pearson": float(np.corrcoef(u[both], v[both])[0, 1]) if both.sum() > 2 else None}
        all_diff.append(diff)
        all_a.append(u[both])
        all_b.append(v[both])
        only_one += int(one.sum())
        links += one.size
    diff = np.concatenate(all_diff)
    ua, ub = np.concatenate(all_a), np.concatenate(all_b)
    sa, sb = a.sinr_db[np.ix_(ay, ax)], b.sinr_db[np.ix_(by, bx)]
    both = np.isfinite(sa) & np.isfinite(sb)
    to_b = {i: j for i, j in pairs}
    serving_a = np.vectorize(lambda s: to_b.get(int(s), -2) if s >= 0 else -1)(a.serving[np.ix_(ay, ax)])
    serving_b = b.serving[np.ix_(by, bx)]
    return {
        "common_cells": int(len(ax) * len(ay)),
        "cells_a": a.nx * a.ny, "cells_b": b.nx * b.ny,
        "transmitters": [[str(a.tx_names[i]), str(b.tx_names[j])] for i, j in pairs],
        "rx_power": {**_stats(diff), "only_one_reaches": only_one / max(links, 1),
                     "pearson": float(np.corrcoef(ua, ub)[0, 1]) if ua.size > 2 else None},
        "rx_power_per_tx": per_tx,
        "sinr": _stats(_difference(sa, sb)[both]),
        "serving_agreement": float(np.mean(serving_a == serving_b)),
    }


def write_comparison(a: ChannelMap, b: ChannelMap, out: Path, labels=("A", "B")) -> dict:
    """``metrics.json`` and PNGs (both SINR maps, the SINR difference map, the CDF of errors)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = compare_channels(a, b)
    metrics["labels"] = list(labels)
    out = prepare_output_dir(out)
    ax, bx, ay, by = common_cells(a, b)
    sa, sb = a.sinr_db[np.ix_(ay, ax)], b.sinr_db[np.ix_(by, bx)]
    finite = np.concatenate([sa[np.isfinite(sa)], sb[np.isfinite(sb)]])
    vmin, vmax = (np.quantile(finite, [0.02, 0.98]) if finite.size else (0, 1))

    def draw(axis, values, **style):
        """A grid as an image; receiver points as dots at their positions (grey: no coverage)."""
        if a.is_grid:
            x, y = a.x_m[ax], a.y_m[ay]
            return axis.imshow(np.ma.masked_invalid(values), origin="lower", extent=[x[0], x[-1], y[0], y[-1]],
                               aspect="equal", **style)
        xy = a.points_xyz_m[ax, :2]
        flat = values.ravel()
        axis.scatter(xy[~np.isfinite(flat), 0], xy[~np.isfinite(flat), 1], s=14, c="0.7")
        image = axis.scatter(xy[np.isfinite(flat), 0], xy[np.isfinite(flat), 1], s=18, c=flat[np.isfinite(flat)],
                             **style)
        axis.set_aspect("equal")
        return image

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), dpi=110, constrained_layout=True)
    for axis, s, label in zip(axes, (sa, sb), labels):
        image = draw(axis, s, vmin=vmin, vmax=vmax, cmap="viridis")
        axis.set_title(f"SINR, {label}")
        axis.set_xlabel("x [m]")
        axis.set_ylabel("y [m]")
    fig.colorbar(image, ax=axes, label="SINR [dB]")
    with atomic_path(out / "sinr_side_by_side.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(6.4, 5), dpi=110, constrained_layout=True)
    d = _difference(sa, sb)
    limit = np.nanquantile(np.abs(d), 0.98) if np.isfinite(d).any() else 1.0
    image = draw(axis, d, cmap="RdBu_r", vmin=-limit, vmax=limit)
    fig.colorbar(image, ax=axis, label=f"SINR {labels[0]} - {labels[1]} [dB]")
    axis.set_title("SINR difference (grey: no coverage in one map)")
    axis.set_xlabel("x [m]")
    axis.set_ylabel("y [m]")
    with atomic_path(out / "sinr_difference.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(6.4, 4.2), dpi=110, constrained_layout=True)
    pa, pb = a.rx_power_dbm[:, ay][:, :, ax], b.rx_power_dbm[:, by][:, :, bx]
    for i, j in match_transmitters(a, b):
        both = np.isfinite(pa[i]) & np.isfinite(pb[j])
        err = np.sort(np.abs(_difference(pa[i], pb[j])[both]))
        if err.size:
            axis.plot(err, np.arange(1, err.size + 1) / err.size, label=f"{a.tx_names[i]}")
    axis.set_xlabel(f"|received power {labels[0]} - {labels[1]}| [dB], links both reach")
    axis.set_ylabel("CDF")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    with atomic_path(out / "error_cdf.png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    write_json_atomic(out / "metrics.json", metrics)
    return metrics

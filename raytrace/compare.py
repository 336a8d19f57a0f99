"""Channel map against channel map: received power and SINR on the cells both grids share.

Grids are aligned by coordinates (cell centres equal within 1 % of a cell) and, on layered
maps, by altitude (layers within 1 cm; a map whose altitude is unknown is one layer that
matches any); transmitters are matched by name, or by order when the names differ but the
counts agree. Differences are A - B; layered maps are also compared layer by layer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from infra.errors import InputError
from infra.fileio import atomic_path, prepare_output_dir, write_json_atomic

from .channelmap import ChannelMap


def _pearson(u: np.ndarray, v: np.ndarray) -> float | None:
    """Pearson's correlation of two samples; None with fewer than three values or where either
    is constant (the correlation is undefined there, not NaN with a warning)."""
    if u.size < 3 or np.ptp(u) == 0 or np.ptp(v) == 0:
        return None
    return float(np.corrcoef(u, v)[0, 1])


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


def common_layers(a: ChannelMap, b: ChannelMap) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (la, lb) of the altitude layers two maps share (within 1 cm)."""
    if a.altitude_m is None or b.altitude_m is None:
        if a.nz != 1 or b.nz != 1:
            raise InputError("a layered map can only be compared with a map whose altitudes are known")
        return np.zeros(1, dtype=int), np.zeros(1, dtype=int)
    la, lb = [], []
    for i, altitude in enumerate(a.altitude_m):
        close = np.flatnonzero(np.abs(b.altitude_m - altitude) <= 0.01)
        if len(close):
            la.append(i)
            lb.append(int(close[0]))
    if not la:
        raise InputError(f"the maps share no altitude (A: {', '.join(f'{v:g}' for v in a.altitude_m)} m; "
                         f"B: {', '.join(f'{v:g}' for v in b.altitude_m)} m)")
    return np.array(la), np.array(lb)


def _cube(m: ChannelMap, power: bool, layers, iy, ix) -> np.ndarray:
    """The common cells of a map: powers (num_tx, nz, ny, nx) or SINR (nz, ny, nx)."""
    if power:
        return m.power_layers_dbm[:, layers][:, :, iy][:, :, :, ix]
    return m.sinr_db_layers[layers][:, iy][:, :, ix]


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


def _channel_metrics(pa: np.ndarray, pb: np.ndarray, sa: np.ndarray, sb: np.ndarray, serving_a: np.ndarray,
                     serving_b: np.ndarray, pairs, names_a, names_b) -> dict:
    """Power (per transmitter and over all), SINR and serving-station metrics of aligned arrays."""
    per_tx, all_diff, all_a, all_b, only_one, links = {}, [], [], [], 0, 0
    for i, j in pairs:
        u, v = pa[i], pb[j]
        both = np.isfinite(u) & np.isfinite(v)
        one = np.isfinite(u) ^ np.isfinite(v)
        diff = _difference(u, v)[both]
        per_tx[f"{names_a[i]}~{names_b[j]}"] = {
            **_stats(diff), "only_one_reaches": float(one.mean()),
            "pearson": _pearson(u[both], v[both])}
        all_diff.append(diff)
        all_a.append(u[both])
        all_b.append(v[both])
        only_one += int(one.sum())
        links += one.size
    diff = np.concatenate(all_diff)
    ua, ub = np.concatenate(all_a), np.concatenate(all_b)
    both = np.isfinite(sa) & np.isfinite(sb)
    to_b = {i: j for i, j in pairs}
    mapped_a = np.vectorize(lambda s: to_b.get(int(s), -2) if s >= 0 else -1, otypes=[int])(serving_a)
    return {
        "rx_power": {**_stats(diff), "only_one_reaches": only_one / max(links, 1),
                     "pearson": _pearson(ua, ub)},
        "rx_power_per_tx": per_tx,
        "sinr": _stats(_difference(sa, sb)[both]),
        "serving_agreement": float(np.mean(mapped_a == serving_b)),
    }


def _mechanisms(m: ChannelMap) -> list[str] | None:
    """The propagation mechanisms a map holds: the tracer's list (line of sight, specular,
    diffraction), None for a map that does not say (an InSite import: what InSite traced)."""
    mechanisms = m.meta_value("tracer", "mechanisms", kind=list)
    return [str(v) for v in mechanisms] if mechanisms else None


def compare_channels(a: ChannelMap, b: ChannelMap) -> dict:
    """Metrics of received power (per transmitter and over all) and of SINR and serving station,
    over all common cells and, on layered maps, per common layer (``per_layer``); ``mechanisms``
    says which propagation mechanisms each map holds (diffraction or not)."""
    ax, bx, ay, by = common_cells(a, b)
    la, lb = common_layers(a, b)
    pairs = match_transmitters(a, b)
    pa, pb = _cube(a, True, la, ay, ax), _cube(b, True, lb, by, bx)  # [num_tx, nz, ny, nx] common
    sa, sb = _cube(a, False, la, ay, ax), _cube(b, False, lb, by, bx)
    serving_a = a.serving_layers[la][:, ay][:, :, ax]
    serving_b = b.serving_layers[lb][:, by][:, :, bx]
    out = {
        "common_cells": int(len(ax) * len(ay) * len(la)),
        "cells_a": a.nx * a.ny * a.nz, "cells_b": b.nx * b.ny * b.nz,
        "transmitters": [[str(a.tx_names[i]), str(b.tx_names[j])] for i, j in pairs],
        "mechanisms": [_mechanisms(a), _mechanisms(b)],
        **_channel_metrics(pa, pb, sa, sb, serving_a, serving_b, pairs, a.tx_names, b.tx_names),
    }
    if len(la) > 1 or a.is_layered or b.is_layered:
        out["per_layer"] = []
        for k in range(len(la)):
            layer = _channel_metrics(pa[:, k], pb[:, k], sa[k], sb[k], serving_a[k], serving_b[k], pairs,
                                     a.tx_names, b.tx_names)
            altitude = None if a.altitude_m is None else float(a.altitude_m[la[k]])
            out["per_layer"].append({"altitude_m": altitude, **{key: layer[key] for key in
                                                                  ("rx_power", "sinr", "serving_agreement")}})
    return out


def _plot_per_layer(rows: list[dict], out_png: Path, labels) -> None:
    import matplotlib.pyplot as plt

    altitude = [r["altitude_m"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110, constrained_layout=True)
    for key, label in (("median_abs_db", "median"), ("p90_abs_db", "90th percentile")):
        left.plot(altitude, [np.nan if r["rx_power"][key] is None else r["rx_power"][key] for r in rows], "o-",
                  label=f"{label} |power error|")
        left.plot(altitude, [np.nan if r["sinr"][key] is None else r["sinr"][key] for r in rows], "s--",
                  label=f"{label} |SINR error|")
    left.set_xlabel("altitude above the ground [m]")
    left.set_ylabel(f"|{labels[0]} - {labels[1]}| [dB]")
    left.grid(alpha=0.3)
    left.legend(fontsize=8)
    right.plot(altitude, [100 * r["serving_agreement"] for r in rows], "o-", color="tab:green")
    right.set_xlabel("altitude above the ground [m]")
    right.set_ylabel("serving station agrees [% of cells]")
    right.grid(alpha=0.3)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def write_comparison(a: ChannelMap, b: ChannelMap, out: Path, labels=("A", "B")) -> dict:
    """``metrics.json`` and PNGs (both SINR maps, the SINR difference map, the CDF of errors; on
    layered maps these show the lowest common layer, and ``per_layer.png`` the errors and the
    serving-station agreement at every common altitude)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = compare_channels(a, b)
    metrics["labels"] = list(labels)
    out = prepare_output_dir(out)
    if "per_layer" in metrics:
        _plot_per_layer(metrics["per_layer"], out / "per_layer.png", labels)
        la, lb = common_layers(a, b)
        a, b = a.layer(int(la[0])), b.layer(int(lb[0]))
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

"""Pictures people look at: SINR heatmaps with serving-station borders, stations and paths."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from maps.fileio import atomic_path  # noqa: E402
from raytrace.channelmap import ChannelMap  # noqa: E402

PATH_STYLES = {
    "optimal": {"color": "black", "linestyle": "-", "linewidth": 2.4},
    "shortest": {"color": "white", "linestyle": "--", "linewidth": 2.0},
}
_EXTRA_COLORS = ("tab:green", "magenta", "tab:orange", "cyan", "tab:red")


def _serving_borders(channel_map: ChannelMap):
    """Segments [(x0, x1), (y0, y1)] along cell edges where the serving station changes."""
    serving, x, y = channel_map.serving, channel_map.x_m, channel_map.y_m
    half = channel_map.cell_m / 2
    segments = []
    iy, ix = np.nonzero(serving[:, 1:] != serving[:, :-1])
    for j, i in zip(iy, ix):
        xe = (x[i] + x[i + 1]) / 2
        segments.append(((xe, xe), (y[j] - half, y[j] + half)))
    iy, ix = np.nonzero(serving[1:, :] != serving[:-1, :])
    for j, i in zip(iy, ix):
        ye = (y[j] + y[j + 1]) / 2
        segments.append(((x[i] - half, x[i] + half), (ye, ye)))
    return segments


def plot_sinr_paths(
    channel_map: ChannelMap,
    paths: dict[str, list[tuple[int, int]]],
    out_png: str | os.PathLike,
    *,
    start: tuple[int, int] | None = None,
    goal: tuple[int, int] | None = None,
    title: str = "SINR of the serving station",
) -> None:
    """Write a PNG: SINR heatmap [dB], serving-station borders, stations, start, goal, paths."""
    x, y, cell = channel_map.x_m, channel_map.y_m, channel_map.cell_m
    x_edges = np.r_[x - cell / 2, x[-1] + cell / 2]
    y_edges = np.r_[y - cell / 2, y[-1] + cell / 2]
    sinr = np.ma.masked_invalid(channel_map.sinr_db)

    fig, ax = plt.subplots(figsize=(7.6, 7.8), dpi=120)
    mesh = ax.pcolormesh(x_edges, y_edges, sinr, cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, label="SINR [dB]")
    for i, (xs, ys) in enumerate(_serving_borders(channel_map)):
        ax.plot(xs, ys, color="red", linewidth=1.0, alpha=0.8, label="serving-station border" if i == 0 else None)
    tx = channel_map.tx_xyz_m
    ax.scatter(tx[:, 0], tx[:, 1], marker="^", s=110, c="red", edgecolors="white", zorder=5, label="gNB")
    for name, (tx_x, tx_y, tx_z) in zip(channel_map.tx_names, tx):
        ax.annotate(f"{name} ({tx_z:.0f} m)", (tx_x, tx_y), textcoords="offset points", xytext=(6, 6), color="white",
                    fontsize=8, weight="bold")
    for k, (name, path) in enumerate(paths.items()):
        style = _base_style(name, k)
        cells = np.asarray(path)
        # paths that share cells are drawn side by side, a fraction of a cell apart
        offset = (k - (len(paths) - 1) / 2) * 0.12 * cell
        ax.plot(x[cells[:, 0]] + offset, y[cells[:, 1]] + offset, label=f"{name} path", zorder=4, **style)
    for cell_ix, marker, label in ((start, "o", "start A"), (goal, "*", "goal B")):
        if cell_ix is not None:
            ax.scatter([x[cell_ix[0]]], [y[cell_ix[1]]], marker=marker, s=180, c="orange", edgecolors="black",
                       zorder=6, label=label)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    altitude = channel_map.z_m
    altitude_text = f"{float(altitude):.0f} m" if altitude.ndim == 0 else "terrain-following"
    ax.set_title(f"{title}\n{channel_map.frequency_hz / 1e9:g} GHz, altitude {altitude_text}")
    ax.set_aspect("equal")
    ax.set_xlim(x_edges[0], x_edges[-1])
    ax.set_ylim(y_edges[0], y_edges[-1])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, facecolor="0.8", framealpha=1.0)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _base_style(name: str, index: int) -> dict:
    return PATH_STYLES.get(name, {"color": _EXTRA_COLORS[index % len(_EXTRA_COLORS)], "linewidth": 2.0})


def _style(name: str, index: int) -> dict:
    """As on the heatmap, but grey instead of white on a white background."""
    base = _base_style(name, index)
    return {**base, "color": "0.45" if base.get("color") == "white" else base["color"]}


def plot_along_paths(
    channel_map: ChannelMap,
    paths: dict[str, list[tuple[int, int]]],
    goal: tuple[int, int],
    out_residual_png: str | os.PathLike,
    out_sinr_png: str | os.PathLike,
) -> None:
    """The paper's Figures 7 and 8: for each path, the residual distance to the goal [m] and the
    SINR of the serving station [dB] at every step (cell) along it."""
    cell = channel_map.cell_m
    gx, gy = channel_map.x_m[goal[0]], channel_map.y_m[goal[1]]
    sinr = channel_map.sinr_db
    for out, what in ((out_residual_png, "residual"), (out_sinr_png, "sinr")):
        fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
        for i, (name, path) in enumerate(paths.items()):
            cells = np.asarray(path, dtype=int)
            steps = np.arange(len(cells))
            if what == "residual":
                values = np.hypot(channel_map.x_m[cells[:, 0]] - gx, channel_map.y_m[cells[:, 1]] - gy)
            else:
                values = sinr[cells[:, 1], cells[:, 0]]
            ax.plot(steps, values, label=name, drawstyle="steps-post" if what == "sinr" else "default", **_style(name, i))
        ax.set_xlabel(f"step (one cell, {cell:g} m)")
        ax.set_ylabel("residual distance to the destination [m]" if what == "residual" else "SINR [dB]")
        ax.set_title("Residual distance along each path (cf. the paper's Fig. 7)" if what == "residual"
                     else "SINR along each path (cf. the paper's Fig. 8)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)

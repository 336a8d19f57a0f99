"""Pictures people look at: SINR heatmaps with serving-station borders, stations and paths;
on layered maps the SINR of every layer, paths coloured by altitude, and altitude profiles."""

from __future__ import annotations

import os
from pathlib import Path
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from infra.fileio import atomic_path  # noqa: E402
from raytrace.channelmap import ChannelMap  # noqa: E402

PATH_STYLES = {
    "optimal": {"color": "black", "linestyle": "-", "linewidth": 2.4},
    "shortest": {"color": "white", "linestyle": "--", "linewidth": 2.0},
}
_EXTRA_COLORS = ("tab:green", "magenta", "tab:orange", "cyan", "tab:red", "tab:brown", "gold")
_LINESTYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 1)))


def _serving_borders(serving: np.ndarray, x: np.ndarray, y: np.ndarray, cell_m: float) -> np.ndarray:
    """(n, 2, 2) segments [[x0, y0], [x1, y1]] along cell edges where the serving station (ny, nx) changes."""
    half = cell_m / 2
    iy, ix = np.nonzero(serving[:, 1:] != serving[:, :-1])
    xe = (x[ix] + x[ix + 1]) / 2
    vertical = np.stack([np.stack([xe, y[iy] - half], -1), np.stack([xe, y[iy] + half], -1)], 1)
    iy, ix = np.nonzero(serving[1:, :] != serving[:-1, :])
    ye = (y[iy] + y[iy + 1]) / 2
    horizontal = np.stack([np.stack([x[ix] - half, ye], -1), np.stack([x[ix] + half, ye], -1)], 1)
    return np.concatenate([vertical, horizontal]).reshape(-1, 2, 2)


def _draw_serving_borders(ax, serving: np.ndarray, x: np.ndarray, y: np.ndarray, cell_m: float, *,
                          linewidth: float, alpha: float, label: str | None = None) -> None:
    """The serving-station borders as one line collection (one artist, however many edges)."""
    segments = _serving_borders(serving, x, y, cell_m)
    if len(segments):
        ax.add_collection(LineCollection(segments, colors="red", linewidths=linewidth, alpha=alpha, label=label),
                          autolim=False)


def transmitter_sites(channel_map: ChannelMap, tolerance_m: float = 1.0) -> list[dict]:
    """Stations grouped by site (positions within ``tolerance_m``): the sectors of one mast are
    one site. Each: ``xyz_m``, ``indices`` and a ``label`` (the name, or the names' common stem
    and the number of sectors)."""
    sites = []
    for index, (name, xyz) in enumerate(zip(channel_map.tx_names, channel_map.tx_xyz_m)):
        if not np.all(np.isfinite(xyz)):
            continue
        for site in sites:
            if np.linalg.norm(site["xyz_m"] - xyz) <= tolerance_m:
                site["indices"].append(index)
                site["names"].append(str(name))
                break
        else:
            sites.append({"xyz_m": np.asarray(xyz, dtype=float), "indices": [index], "names": [str(name)]})
    for site in sites:
        names = site.pop("names")
        if len(names) == 1:
            site["label"] = names[0]
        else:
            stem = os.path.commonprefix(names)
            stem = re.sub(r"[_\-. ]*[A-Za-z]?$", "", stem) if len(stem) < min(map(len, names)) else stem
            site["label"] = f"{stem or names[0]} ({len(names)} sectors)"
    return sites


def _draw_stations(ax, channel_map: ChannelMap) -> None:
    sites = transmitter_sites(channel_map)
    if not sites:
        return
    xyz = np.array([s["xyz_m"] for s in sites])
    ax.scatter(xyz[:, 0], xyz[:, 1], marker="^", s=110, c="red", edgecolors="white", zorder=5, label="gNB site")
    x_mid = float(np.mean(ax.get_xlim()))
    for site in sites:
        x, y, z = site["xyz_m"]
        right = x <= x_mid  # labels point inwards, so that none runs off the map
        ax.annotate(f"{site['label']} ({z:.0f} m)", (x, y), textcoords="offset points", xytext=(6 if right else -6, 6),
                    ha="left" if right else "right", color="white", fontsize=8, weight="bold")


def _path_xyz(channel_map: ChannelMap, path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y [m] and altitude [m] (NaN where unknown) of the cells of a path."""
    cells = np.asarray(path, dtype=int).reshape(len(path), -1)
    iz = cells[:, 2] if cells.shape[1] > 2 else np.zeros(len(cells), dtype=int)
    altitude = channel_map.altitude_m[iz] if channel_map.altitude_m is not None else np.full(len(cells), np.nan)
    return channel_map.x_m[cells[:, 0]], channel_map.y_m[cells[:, 1]], altitude


def plot_sinr_paths(
    channel_map: ChannelMap,
    paths: dict[str, list[tuple[int, ...]]],
    out_png: str | os.PathLike,
    *,
    start: tuple[int, ...] | None = None,
    goal: tuple[int, ...] | None = None,
    title: str = "SINR of the serving station",
    layer: int | None = None,
) -> None:
    """Write a PNG: SINR heatmap [dB], serving-station borders, stations, start, goal, paths.

    On a layered map the heatmap is the SINR of ``layer`` (default: the start's layer, else
    the lowest) and every path that changes altitude is drawn coloured by its altitude, its
    line style telling the paths apart. Cells inside buildings are grey.
    """
    x, y, cell = channel_map.x_m, channel_map.y_m, channel_map.cell_m
    x_edges = np.r_[x - cell / 2, x[-1] + cell / 2]
    y_edges = np.r_[y - cell / 2, y[-1] + cell / 2]
    if layer is None:
        layer = int(start[2]) if start is not None and len(start) > 2 else 0
    sinr = np.ma.masked_invalid(channel_map.sinr_db_layers[layer])
    blocked = channel_map.blocked_layers[layer]

    fig, ax = plt.subplots(figsize=(7.6, 7.8), dpi=120)
    mesh = ax.pcolormesh(x_edges, y_edges, sinr, cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, label="SINR [dB]", fraction=0.046, pad=0.02)
    if blocked.any():
        ax.pcolormesh(x_edges, y_edges, np.ma.masked_where(~blocked, np.ones(blocked.shape)), cmap="Greys",
                      vmin=0, vmax=1.6, shading="flat")
        ax.plot([], [], "s", color="0.6", label="inside a building")
    ax.set_xlim(x_edges[0], x_edges[-1])
    ax.set_ylim(y_edges[0], y_edges[-1])
    _draw_serving_borders(ax, channel_map.serving_layers[layer], x, y, cell, linewidth=1.0, alpha=0.8,
                          label="serving-station border")
    _draw_stations(ax, channel_map)
    altitudes = [a for p in paths.values() for a in _path_xyz(channel_map, p)[2]]
    climbing = channel_map.is_layered and len(set(np.round(altitudes, 6))) > 1
    norm = plt.Normalize(np.nanmin(channel_map.altitude_m), np.nanmax(channel_map.altitude_m)) if climbing else None
    for k, (name, path) in enumerate(paths.items()):
        style = _base_style(name, k)
        px, py, pz = _path_xyz(channel_map, path)
        # paths that share cells are drawn side by side, a fraction of a cell apart
        offset = (k - (len(paths) - 1) / 2) * 0.12 * cell
        if climbing:
            points = np.column_stack([px + offset, py + offset])
            segments = np.stack([points[:-1], points[1:]], axis=1)
            lines = LineCollection(segments, cmap="plasma", norm=norm, linewidths=style.get("linewidth", 2.0) + 0.6,
                                   linestyles=_LINESTYLES[k % len(_LINESTYLES)], zorder=4)
            lines.set_array(np.maximum(pz[:-1], pz[1:]))
            ax.add_collection(lines)
            ax.plot([], [], color="0.3", linestyle=_LINESTYLES[k % len(_LINESTYLES)], linewidth=2, label=f"{name} path")
        else:
            ax.plot(px + offset, py + offset, label=f"{name} path", zorder=4, **style)
    if climbing:
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="plasma"), ax=ax, label="path altitude [m]",
                     location="left", fraction=0.046, pad=0.17)
    for cell_ix, marker, label in ((start, "o", "start A"), (goal, "*", "goal B")):
        if cell_ix is not None:
            ax.scatter([x[cell_ix[0]]], [y[cell_ix[1]]], marker=marker, s=180, c="orange", edgecolors="black",
                       zorder=6, label=label)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if channel_map.altitude_m is not None:
        altitude_text = f"{channel_map.altitude_m[layer]:g} m above the ground"
        if channel_map.is_layered:
            altitude_text = f"SINR at {altitude_text} (layer {layer} of {channel_map.nz})"
    else:
        z = channel_map.z_m
        altitude_text = f"altitude {float(z):.0f} m" if z.ndim == 0 else "terrain-following"
    ax.set_title(f"{title}\n{channel_map.frequency_hz / 1e9:g} GHz, {altitude_text}")
    ax.set_aspect("equal")
    ax.set_xlim(x_edges[0], x_edges[-1])
    ax.set_ylim(y_edges[0], y_edges[-1])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, facecolor="0.8", framealpha=1.0)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_sinr_layers(channel_map: ChannelMap, out_png: str | os.PathLike, *, title: str = "SINR per altitude") -> None:
    """Small multiples: the SINR [dB] of every layer on one colour scale, with the serving-station
    borders, the sites, and the cells inside buildings in grey."""
    nz = channel_map.nz
    columns = min(4, nz)
    rows = int(np.ceil(nz / columns))
    x, y, cell = channel_map.x_m, channel_map.y_m, channel_map.cell_m
    x_edges = np.r_[x - cell / 2, x[-1] + cell / 2]
    y_edges = np.r_[y - cell / 2, y[-1] + cell / 2]
    finite = channel_map.sinr_db[np.isfinite(channel_map.sinr_db)]
    vmin, vmax = (np.quantile(finite, [0.01, 0.99]) if finite.size else (0.0, 1.0))
    fig, axes = plt.subplots(rows, columns, figsize=(3.4 * columns, 3.5 * rows + 0.6), dpi=110, squeeze=False,
                             constrained_layout=True)
    for iz in range(rows * columns):
        ax = axes.flat[iz]
        if iz >= nz:
            ax.axis("off")
            continue
        mesh = ax.pcolormesh(x_edges, y_edges, np.ma.masked_invalid(channel_map.sinr_db_layers[iz]), cmap="viridis",
                             vmin=vmin, vmax=vmax, shading="flat")
        blocked = channel_map.blocked_layers[iz]
        if blocked.any():
            ax.pcolormesh(x_edges, y_edges, np.ma.masked_where(~blocked, np.ones(blocked.shape)), cmap="Greys",
                          vmin=0, vmax=1.6, shading="flat")
        _draw_serving_borders(ax, channel_map.serving_layers[iz], x, y, cell, linewidth=0.6, alpha=0.7)
        sites = transmitter_sites(channel_map)
        if sites:
            xyz = np.array([s["xyz_m"] for s in sites])
            ax.scatter(xyz[:, 0], xyz[:, 1], marker="^", s=40, c="red", edgecolors="white", zorder=5)
        sinr = channel_map.sinr_db_layers[iz]
        median = np.median(sinr[np.isfinite(sinr)]) if np.isfinite(sinr).any() else np.nan
        altitude = "" if channel_map.altitude_m is None else f"{channel_map.altitude_m[iz]:g} m, "
        ax.set_title(f"{altitude}median {median:.1f} dB", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(mesh, ax=axes, label="SINR [dB]", shrink=0.8)
    fig.suptitle(title)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_altitude_profile(channel_map: ChannelMap, paths: dict[str, list[tuple[int, ...]]],
                          out_png: str | os.PathLike, *, title: str = "Altitude, SINR and serving station along "
                                                                      "each path") -> None:
    """For every path, against the flight time [s]: its altitude [m], the SINR of the serving
    station [dB] and the serving station, one row each (a handover is a change of row 3)."""
    from .graph import GridGraph

    graph = GridGraph(channel_map)
    fig, axes = plt.subplots(3, 1, figsize=(8.5, 7.2), dpi=120, sharex=True,
                             gridspec_kw={"height_ratios": [1.2, 1.2, 0.9]})
    names = list(channel_map.tx_names)
    for k, (name, path) in enumerate(paths.items()):
        indices = np.array([graph.index(*c) for c in path])
        seconds = np.r_[0.0, np.cumsum(np.broadcast_to(graph.flight_time_s(indices[:-1], indices[1:]),
                                                      (len(indices) - 1,)))]
        _, _, altitude = _path_xyz(channel_map, path)
        style = {**_style(name, k), "drawstyle": "steps-post"}
        axes[0].plot(seconds, altitude, label=name, **style)
        axes[1].plot(seconds, graph.sinr_db[indices], **style)
        axes[2].plot(seconds, graph.serving[indices], **style)
    axes[0].set_ylabel("altitude above\nthe ground [m]")
    axes[1].set_ylabel("SINR [dB]")
    axes[2].set_ylabel("serving station")
    axes[2].set_yticks(range(-1, channel_map.num_tx))
    axes[2].set_yticklabels(["none", *names], fontsize=7 if channel_map.num_tx > 6 else 9)
    axes[2].set_xlabel("flight time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    fig.suptitle(title)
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
    paths: dict[str, list[tuple[int, ...]]],
    goal: tuple[int, ...],
    out_residual_png: str | os.PathLike,
    out_sinr_png: str | os.PathLike,
) -> None:
    """The paper's Figures 7 and 8: for each path, the residual distance to the goal [m] and the
    SINR of the serving station [dB] at every step (cell) along it."""
    cell = channel_map.cell_m
    gx, gy = channel_map.x_m[goal[0]], channel_map.y_m[goal[1]]
    sinr = channel_map.sinr_db_layers
    for out, what in ((out_residual_png, "residual"), (out_sinr_png, "sinr")):
        fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
        for i, (name, path) in enumerate(paths.items()):
            cells = np.asarray(path, dtype=int).reshape(len(path), -1)
            iz = cells[:, 2] if cells.shape[1] > 2 else np.zeros(len(cells), dtype=int)
            steps = np.arange(len(cells))
            if what == "residual":
                values = np.hypot(channel_map.x_m[cells[:, 0]] - gx, channel_map.y_m[cells[:, 1]] - gy)
            else:
                values = sinr[iz, cells[:, 1], cells[:, 0]]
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


# ---- learning curves ----------------------------------------------------------------------


def plot_learning_curve(rows: list[dict], out_png: Path, *, title: str, optimum_return: float | None = None,
                        flights=(), selected_episode: int | None = None) -> None:
    """Return of the episodes flown from the start A (and its moving average) against the
    episode, beside the exact optimum; episodes from exploring starts are faint grey dots,
    since their returns belong to other starts. ``flights``: (episode, return, reached) of the
    greedy policy's flights from A, drawn as a line; ``selected_episode`` marks the policy saved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episodes = np.array([r["episode"] for r in rows])
    returns = np.array([r["return"] for r in rows])
    reached = np.array([r["reached"] for r in rows], dtype=bool)
    from_start = np.array([r.get("from_start", True) for r in rows], dtype=bool)
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    if (~from_start).any():
        ax.scatter(episodes[~from_start], returns[~from_start], s=2, color="0.85", label="exploring starts")
    if from_start.any():
        e, r = episodes[from_start], returns[from_start]
        ax.plot(e, r, color="0.55", linewidth=0.8, label="episode return from A")
        window = max(1, min(50, len(r) // 10))
        smooth = np.convolve(r, np.ones(window) / window, mode="valid")
        ax.plot(e[window - 1 :], smooth, color="tab:blue", linewidth=2, label=f"moving average ({window})")
        hit = reached[from_start]
        ax.scatter(e[hit], r[hit], s=8, color="tab:green", label="reached B", zorder=3)
    if len(flights):
        f = np.array([(e, r) for e, r, _ in flights], dtype=float)
        ax.plot(f[:, 0], f[:, 1], color="tab:orange", linewidth=1.2, marker=".", markersize=3,
                label="greedy policy from A", zorder=4)
    if selected_episode is not None:
        ax.axvline(selected_episode, color="tab:orange", linestyle=":", label=f"policy saved (episode {selected_episode})")
    _finish_curve(fig, ax, out_png, title=title, optimum_return=optimum_return, ylabel="return")

def _finish_curve(fig, ax, out_png: Path, *, title: str, optimum_return: float | None, ylabel: str) -> None:
    """The exact optimum's line (when there is one), labels and legend; the PNG written atomically."""
    import matplotlib.pyplot as plt

    if optimum_return is not None:
        ax.axhline(optimum_return, color="black", linestyle="--", label="exact optimum (Dijkstra)")
    ax.set_xlabel("training episode")
    ax.set_ylabel(ylabel + (" [s of cost]" if optimum_return is not None else ""))
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out_png, immediate=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

def plot_learners(evaluations: list[dict], chosen: int, out_png: Path, *, title: str,
                  optimum_return: float | None = None) -> None:
    """The greedy flights from A of every learner of a run against the episode, the chosen
    learner's bold with its saved policy marked, beside the exact optimum (each learner's own
    ``learning_curve.png`` has its episodes' returns)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    for k, evaluation in enumerate(evaluations):
        flights = evaluation["greedy_flights"]
        e = [f["episode"] for f in flights]
        r = [f["return"] for f in flights]
        mine = k == chosen
        ax.plot(e, r, linewidth=2.0 if mine else 1.0, alpha=1.0 if mine else 0.6, marker=".", markersize=3,
                label=f"learner {k} (seed {evaluation['seed']})" + (": chosen" if mine else ""), zorder=4 if mine else 3)
    mine = evaluations[chosen]
    ax.axvline(mine["policy_episode"], color="tab:orange", linestyle=":",
               label=f"policy saved (learner {chosen}, episode {mine['policy_episode']})")
    _finish_curve(fig, ax, out_png, title=title, optimum_return=optimum_return, ylabel="greedy return from A")

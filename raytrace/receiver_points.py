"""Receivers taken from another tool's results, so that a trace compares receiver by receiver.

:func:`receivers_from` reads the receiver points, with their ids, of

- an InSite power, pl or pg (or txloss, spread, dspower) p2m file, any header generation: every
  row is a receiver (id, x, y, z);
- an InSite paths p2m file: each receiver's position is the last vertex of its paths (a
  receiver no path reaches has none in that file and is left out, said in the notes);
- a ChannelMap (``.npz``): its receiver points, or every cell of its grid in every layer.

Positions are in the frame the file gives them (an InSite project's, a ChannelMap's); heights are
made relative to the city's ground under each point, which the tracer adds back.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from infra.errors import InputError

from .scenario import RxPoint, Scenario

#: Most receivers one trace takes from a file.
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class ReceiverPoints:
    """Receivers of a file: their ``ids`` (n,) int, positions ``xyz_m`` (n, 3) [m], what they came
    from and what was left out."""

    ids: np.ndarray
    xyz_m: np.ndarray
    source: str
    notes: tuple[str, ...] = ()


def receivers_from(path: str | Path) -> ReceiverPoints:
    """The receivers of an InSite p2m file or a ChannelMap (see the module docstring)."""
    from infra.fileio import require_file

    from .insite import parse_p2m_name, read_p2m_table

    path = require_file(path)
    source = str(path)
    if path.suffix.lower() == ".npz":
        from .channelmap import ChannelMap

        channel_map = ChannelMap.load(path)
        if not channel_map.is_grid:
            xyz = channel_map.points_xyz_m
            ids = channel_map.meta_value("receiver_ids", kind=list)
            if ids is None or len(ids) != len(xyz) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                              and abs(v) < 2 ** 62 for v in ids):
                ids = list(range(len(xyz)))  # the map's own numbering where its meta gives none (or a bad one)
            ids = np.asarray(ids, dtype=np.int64)
        else:
            z = channel_map.z_layers_m  # [nz, ny, nx]
            gx, gy = np.meshgrid(channel_map.x_m, channel_map.y_m)
            xyz = np.column_stack([np.tile(gx.ravel(), channel_map.nz), np.tile(gy.ravel(), channel_map.nz),
                                   z.reshape(-1)])
            ids = np.arange(len(xyz), dtype=np.int64)  # (iz * ny + iy) * nx + ix, the planner's cell index
        points = ReceiverPoints(ids, xyz, source)
    else:
        parsed = parse_p2m_name(path)
        if parsed is None:
            raise InputError("receivers come from an InSite p2m file (<project>.<type>.t<point>_<txset>.r<rxset>.p2m) "
                             "or a channel map (.npz)", source=source)
        if parsed[1] == "paths":
            from .paths import read_paths_p2m

            paths = read_paths_p2m(path)
            ids, xyz = [], []
            for rx in np.unique(paths.rx):
                first = int(np.flatnonzero(paths.rx == rx)[0])
                ids.append(int(rx) + 1)  # the file's own receiver numbers (the PathSet counts from 0)
                xyz.append(paths.vertices(first)[-1])
            header_count = int(paths.rx.max()) + 1 if paths.num_paths else 0
            missing = header_count - len(ids)
            notes = (f"{missing} receivers of the file have no path and no position there; left out",) if missing else ()
            points = ReceiverPoints(np.asarray(ids, dtype=np.int64), np.asarray(xyz, dtype=float).reshape(-1, 3),
                                    source, notes)
        else:
            table = read_p2m_table(path)
            points = ReceiverPoints(np.asarray(table.rx, dtype=np.int64), np.asarray(table.xyz_m, dtype=float), source)
    if len(points.ids) == 0:
        raise InputError("holds no receiver with a position", source=source)
    if len(points.ids) > MAX_POINTS:
        raise InputError(f"holds {len(points.ids)} receivers; at most {MAX_POINTS:,} are traced at once", source=source)
    if len(np.unique(points.ids)) != len(points.ids):
        raise InputError("names a receiver id twice", source=source)
    if not np.all(np.isfinite(points.xyz_m)) or np.any(np.abs(points.xyz_m) > 1e7):
        raise InputError("receiver positions must be finite and within +-1e7 m", source=source)
    return points


def at_receivers(scenario: Scenario, city, points: ReceiverPoints) -> Scenario:
    """``scenario`` tracing ``points`` instead of its grid: their heights above the city's ground
    (a point below the ground is refused with its id)."""
    from .tracer import ground_elevation_m

    ground = ground_elevation_m(city, points.xyz_m[:, :2])
    heights = points.xyz_m[:, 2] - ground
    low = heights <= 0
    if low.any():
        k = int(np.argmax(low))
        raise InputError(f"receiver {int(points.ids[k])} at z {points.xyz_m[k, 2]:g} m lies at or below the city's "
                         f"ground ({ground[k]:g} m there): is the file in this city's frame?", source=points.source)
    return replace(scenario, rx=tuple(RxPoint(float(x), float(y), float(h))
                                      for (x, y, _), h in zip(points.xyz_m, heights)))

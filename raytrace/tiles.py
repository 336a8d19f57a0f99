"""City-scale traces in tiles: a grid too large for one pass, split into tiles of N x N cells.

Each tile is traced as its own task on the executor (:mod:`infra.executor`: local Ray, a cluster,
or serially) with

- **the transmitters that can reach it**: those whose free-space power at the tile's nearest
  receiver, with the antennas' largest gains, is at least :data:`REACH_BELOW_NOISE_DB` below the
  noise floor. No path is stronger than free space over its length (tested), so a transmitter
  left out adds less than noise - 40 dB at every cell of the tile even with ten paths adding
  up, and changes no SINR by more than 0.005 dB; its power there is stored as -inf (no path);
- **the geometry within their reach**: every triangle that meets the box around the tile's
  cells and those transmitters, widened by ``margin_m`` on every side (and reaching down to the
  ground and up above the tallest building). Every segment of a path whose interaction points lie
  in that box lies in it too (the box is convex and holds both ends), so all of them are traced
  exactly as in the whole city: same candidates, images, obstruction tests and fields. What a tile
  can miss are paths that reflect or diffract more than ``margin_m`` outside the box: at least
  2 ``margin_m`` longer than the box is wide, so weaker than its line of sight by
  20 log10(1 + 2 margin / d) plus the reflection loss; the default 300 m puts the first such
  reflection of a 1 km link 5 dB plus a reflection below its direct path, and the README
  measures what tiles change on a 5 km city.

Each transmitter's candidate face sequences of depth 2 and more (the rays it shoots and bounces,
which do not depend on the receivers) are found once, in the whole city, and mapped onto each
tile's planar faces (:func:`shared_candidates`), so a tile costs what its cells cost, and every
tile tries the very candidates the untiled trace tries.

The tiles are stitched into one ChannelMap equal to the untiled trace (to 0.01 dB, tested) where
the margin holds the whole city. A tile's memory is its receivers' (the trace's cost grows with
receivers and rays, :func:`raytrace.tracer.trace_memory_bytes`), not the city's.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from infra.errors import InputError
from maps.city import City, city_subset

from .channelmap import ChannelMap
from .scenario import Scenario

#: A transmitter reaches a tile when its free-space power there, with the antennas' largest gains,
#: is at least the noise floor minus this [dB].
REACH_BELOW_NOISE_DB = 40.0
DEFAULT_MARGIN_M = 300.0
MAX_TILE_CELLS = 100_000


def crop_mask(city: City, lo_xy: np.ndarray, hi_xy: np.ndarray) -> np.ndarray:
    """(num_faces,) bool: the triangles whose x-y bounding boxes meet the box [``lo_xy``, ``hi_xy``]."""
    triangles = np.asarray(city.mesh.triangles)
    lo, hi = triangles[:, :, :2].min(axis=1), triangles[:, :, :2].max(axis=1)
    return ((hi >= lo_xy) & (lo <= hi_xy)).all(axis=1)


def crop_city(city: City, keep: np.ndarray) -> City:
    """The triangles ``keep`` ((num_faces,) bool, e.g. :func:`crop_mask`) of ``city`` (see
    :func:`maps.city.city_subset`); ``city`` itself when every one is kept."""
    return city if keep.all() else city_subset(city, keep)


def shared_candidates(city: City, scenario: Scenario, tx_xyz_m: np.ndarray, tolerance_m: float) -> tuple[list, object]:
    """Every transmitter's (``tx_xyz_m`` (num_tx, 3) [m]) candidate face sequences of depth 2 and
    more in the whole ``city`` (they do not depend on the receivers), shot once for all the tiles;
    and the city's planar faces."""
    from .faces import planar_faces
    from .specular import candidate_sequences
    from .tracer import candidate_depth

    tracer = scenario.tracer
    faces = planar_faces(city)
    reflective = ~faces.is_ground | bool(tracer.ground_reflection)
    depth = candidate_depth(tracer)
    out = []
    for xyz in tx_xyz_m:
        out.append(candidate_sequences(city, faces, xyz, depth, tracer.rays_per_tx, reflective, tolerance_m)[1:]
                   if depth >= 2 else [])
    return out, faces


def tile_tasks(city: City, scenario: Scenario, tile_cells: int, margin_m: float, tolerance_m: float,
               candidates: list | None = None, faces=None) -> list[dict]:
    """One task per tile: its cropped city, its scenario (the tile's grid, the transmitters that
    reach it), the transmitters' shared candidates (see :func:`shared_candidates`) and where it
    goes in the whole map."""
    from .physics import free_space_path_loss_db, thermal_noise_dbm

    grid, radio = scenario.grid, scenario.radio
    noise_dbm = thermal_noise_dbm(radio.bandwidth_hz, radio.noise_figure_db, radio.temperature_k)
    tx_xy = np.array([[t.x_m, t.y_m] for t in scenario.tx])
    best_dbm = np.array([t.power_dbm + t.tx_antenna.max_gain_dbi for t in scenario.tx]) + grid.rx_antenna.max_gain_dbi
    tasks = []
    for iy0 in range(0, grid.ny, tile_cells):
        for ix0 in range(0, grid.nx, tile_cells):
            nx, ny = min(tile_cells, grid.nx - ix0), min(tile_cells, grid.ny - iy0)
            xs, ys = grid.x_m[ix0:ix0 + nx], grid.y_m[iy0:iy0 + ny]
            cell_lo, cell_hi = np.array([xs[0], ys[0]]), np.array([xs[-1], ys[-1]])
            # horizontal distance to the tile's nearest receiver: a lower bound of every path's length
            distance = np.maximum(np.linalg.norm(np.clip(tx_xy, cell_lo, cell_hi) - tx_xy, axis=1), 1.0)
            reach = np.flatnonzero(best_dbm - free_space_path_loss_db(distance, radio.frequency_hz)
                                   >= noise_dbm - REACH_BELOW_NOISE_DB)
            if len(reach) == 0:
                reach = np.argmin(distance)[None]  # the tile is traced with the nearest; the others stay -inf
            lo = np.minimum(cell_lo - grid.cell_m / 2, tx_xy[reach].min(axis=0)) - margin_m
            hi = np.maximum(cell_hi + grid.cell_m / 2, tx_xy[reach].max(axis=0)) + margin_m
            tile_grid = replace(grid, nx=int(nx), ny=int(ny), x0_m=float(xs[0]), y0_m=float(ys[0]))
            keep = crop_mask(city, lo, hi)
            shared = None
            if candidates is not None:
                shared = {"tx": [candidates[i] for i in reach], "num_groups": faces.num_faces,
                          "group_of_triangle": faces.group_of_triangle[keep]}
            tasks.append({"city": crop_city(city, keep), "tolerance_m": tolerance_m,
                          "where": (int(ix0), int(iy0)), "shared": shared,
                          "scenario": replace(scenario, grid=tile_grid, tx=tuple(scenario.tx[i] for i in reach)),
                          "tx": reach.tolist()})
    return tasks


def trace_tile(city: City, scenario: Scenario, tolerance_m: float, where, tx, shared=None) -> dict:
    """Trace one tile (a task of :func:`trace_tiled`): its map and where it goes."""
    from .tracer import trace

    return {"where": where, "tx": tx, "faces": int(city.num_faces),
            "map": trace(city, scenario, progress=False, tolerance_m=tolerance_m, shared_candidates=shared)}


def trace_tiled(city: City, scenario: Scenario, tile_cells: int, *, margin_m: float = DEFAULT_MARGIN_M,
                executor=None, progress: bool | None = None) -> ChannelMap:
    """Trace ``scenario`` through ``city`` in tiles of ``tile_cells`` x ``tile_cells`` cells
    (see the module docstring) on ``executor`` (default: serial), stitched into one ChannelMap."""
    from infra.executor import Executor, first_error
    from maps.city import drop_duplicate_faces

    from .tracer import check_trace_fits, ground_elevation_m, tolerance_m

    if not (isinstance(tile_cells, (int, np.integer)) and not isinstance(tile_cells, bool)
            and 2 <= tile_cells <= MAX_TILE_CELLS):
        raise InputError(f"must be an integer from 2 to {MAX_TILE_CELLS}, got {tile_cells!r}", key="--tile-cells")
    if not (isinstance(margin_m, (int, float)) and np.isfinite(margin_m) and 0.0 <= margin_m <= 1e5):
        raise InputError(f"must be a number from 0 to 100000 [m], got {margin_m!r}", key="--tile-margin-m")
    if scenario.rx:
        raise InputError("tiles split a grid; a scenario of [[rx]] points is traced in one pass", key="--tile-cells")
    scenario.check_supported()
    grid = scenario.grid
    check_trace_fits(replace(scenario, grid=replace(grid, nx=min(grid.nx, tile_cells), ny=min(grid.ny, tile_cells))))
    city, _ = drop_duplicate_faces(city)
    tolerance = tolerance_m(city)
    tx_xy = np.array([[t.x_m, t.y_m] for t in scenario.tx])
    tx_xyz = np.column_stack([tx_xy, ground_elevation_m(city, tx_xy) + np.array([t.height_m for t in scenario.tx])])
    candidates, faces = shared_candidates(city, scenario, tx_xyz, tolerance)
    tasks = tile_tasks(city, scenario, int(tile_cells), float(margin_m), tolerance, candidates, faces)
    # workers are reused: a tile's imports and compiled kernels load once per worker, not per tile
    results = (executor or Executor("serial")).map(trace_tile, tasks, desc="tiles", progress=progress,
                                                   fresh_process=False)
    error = first_error(results)
    if error is not None:
        raise InputError(f"a tile failed: {error}")

    nz = len(grid.layer_altitudes_m)
    power = np.full((scenario.num_tx, nz, grid.ny, grid.nx), -np.inf)
    z = np.zeros((nz, grid.ny, grid.nx))
    blocked = np.zeros((nz, grid.ny, grid.nx), dtype=bool)
    for result in results:
        tile, (ix0, iy0) = result.value["map"], result.value["where"]
        rows, columns = slice(iy0, iy0 + tile.ny), slice(ix0, ix0 + tile.nx)
        tile_power = tile.rx_power_dbm if tile.rx_power_dbm.ndim == 4 else tile.rx_power_dbm[:, None]
        for k, t in enumerate(result.value["tx"]):
            power[t, :, rows, columns] = tile_power[k]
        tile_z = np.asarray(tile.z_m, dtype=float)
        z[:, rows, columns] = tile_z.reshape(nz, 1, 1) if tile_z.size == nz else tile_z.reshape(nz, tile.ny, tile.nx)
        if tile.blocked is not None:
            blocked[:, rows, columns] = tile.blocked.reshape(nz, tile.ny, tile.nx)
    flat = np.ptp(z, axis=(1, 2)).max() < 1e-9
    layered = grid.altitudes_m is not None
    z_m = z[:, 0, 0].copy() if flat else z
    if not layered:
        power, blocked, z_m = power[:, 0], blocked[0], (np.float64(z_m[0]) if flat else z_m[0])
    first = results[0].value["map"]
    meta = {key: value for key, value in first.meta.items()
            if key not in ("links_blocked", "paths_per_depth", "candidates_per_depth", "diffracted_paths",
                           "diffraction_candidates")}  # per tile, not per map
    meta.update({
        "scenario": scenario.to_dict(),
        "city": {"name": city.name, "num_faces": city.num_faces, "num_buildings": city.num_buildings},
        "tiles": {"tile_cells": int(tile_cells), "margin_m": float(margin_m), "count": len(results),
                  "reach_below_noise_db": REACH_BELOW_NOISE_DB,
                  "faces_per_tile": [min(r.value["faces"] for r in results), max(r.value["faces"] for r in results)],
                  "transmitters_per_tile": [min(len(r.value["tx"]) for r in results),
                                            max(len(r.value["tx"]) for r in results)],
                  "seconds_per_tile": [round(min(r.seconds for r in results), 3),
                                       round(max(r.seconds for r in results), 3)],
                  "peak_mb_per_worker": round(max(r.peak_mb for r in results), 1)},
    })
    return ChannelMap(x_m=grid.x_m, y_m=grid.y_m, z_m=z_m, rx_power_dbm=power, tx_names=[t.name for t in scenario.tx],
                      tx_xyz_m=tx_xyz, tx_power_dbm=[t.power_dbm for t in scenario.tx],
                      frequency_hz=first.frequency_hz, bandwidth_hz=first.bandwidth_hz,
                      noise_figure_db=first.noise_figure_db, noise_dbm=first.noise_dbm, meta=meta,
                      altitude_m=np.asarray(grid.layer_altitudes_m, dtype=float),
                      blocked=blocked if city.num_faces else None)

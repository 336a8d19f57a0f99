"""The tracer: a City and a Scenario in, a ChannelMap (and every path) out.

A link's paths are its line of sight (the segment from the transmitter to the receiver crosses
no face of the city), the specular paths of up to ``tracer.max_reflections`` bounces off
building faces and, with ``tracer.ground_reflection``, the ground (:mod:`raytrace.specular`:
exact image method over planar faces, candidates from ray shooting), and, with
``tracer.diffraction``, the paths diffracted once by a building edge, alone (D) or with one
reflection before or after it (R-D, D-R) when ``max_reflections`` allows one
(:mod:`raytrace.diffraction`: UTD on the wedges of :mod:`raytrace.edges`). Each path carries
the antennas' patterns and polarisation and the faces' reflection (and the edges' diffraction)
coefficients; a link's power is the sum of its path powers (``incoherent``) or of their complex
amplitudes (``coherent``). Ray queries go through trimesh, on Embree when ``embreex`` is installed.
"""

from __future__ import annotations

import collections
import contextvars
import functools
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from infra.cache import cached_arrays
from infra.errors import InputError
from infra.executor import available_cpus
from infra.fileio import available_memory_bytes
from maps.buildings import ground_plane, surface_elevation_m
from maps.city import City, city_from_parts, duplicate_faces, without_duplicates
from maps.citycache import content_key
from maps.procedural import PRESETS, procedural_city
from maps.sources import city_from_sources

from .antennas import Antenna
from .channelmap import ChannelMap
from .diffraction import candidate_wedges, diffraction_points
from .edges import Wedges, city_wedges
from .faces import PlanarFaces, planar_faces
from .paths import PathSet, concatenate_paths, empty_paths
from .physics import thermal_noise_dbm
from .rays import TOLERANCE_M, segments_blocked, tolerance_m
from .receivers import lazy_receiver_tree, receiver_lattice, receiver_tree
from .scenario import Scenario
from .specular import (
    DELAY_PER_M,
    PathBatch,
    angles_deg,
    candidate_sequences,
    image_paths,
    path_field,
)

TRACER_VERSION = "image-1"
# Paths weaker than this are dropped (a cross-polarised line of sight leaves ~1e-75 of rounding).
MIN_PATH_GAIN_DB = -300.0
RX_PER_DIFFRACTION_CHUNK = 2048


@dataclass(frozen=True)
class LinkGeometry:
    """Straight segments from one transmitter to every receiver.

    tx_xyz_m : (3,) [m]; rx_xyz_m : (num_rx, 3) [m]; distance_m : (num_rx,) [m];
    blocked : (num_rx,) bool, whether a face of the city cuts the segment.
    """

    tx_xyz_m: np.ndarray
    rx_xyz_m: np.ndarray
    distance_m: np.ndarray
    blocked: np.ndarray


def ray_engine_name() -> str:
    """``embree`` when trimesh's Embree backend is available, else ``triangle`` (pure numpy)."""
    return "embree" if trimesh.ray.has_embree else "triangle"


def ground_elevation_m(city: City, xy_m: np.ndarray) -> np.ndarray:
    """Elevation [m] of the city's ground (faces with building -1) under each (x, y) [m].

    (n, 2) in, (n,) out. Points with no ground below, or a city without ground, get 0 m.
    """
    xy_m = np.atleast_2d(np.asarray(xy_m, dtype=float))
    ground_faces = np.flatnonzero(city.face_building < 0)
    if len(ground_faces) == 0:
        return np.zeros(len(xy_m))
    ground = city.mesh.submesh([ground_faces], append=True, repair=False)
    return np.nan_to_num(surface_elevation_m(ground, xy_m), nan=0.0)


def line_of_sight(city: City, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray) -> LinkGeometry:
    """Which of the segments from ``tx_xyz_m`` (3,) to ``rx_xyz_m`` (n, 3) the city blocks."""
    tx_xyz_m = np.asarray(tx_xyz_m, dtype=float)
    rx_xyz_m = np.asarray(rx_xyz_m, dtype=float)
    distance_m = np.linalg.norm(rx_xyz_m - tx_xyz_m, axis=1)
    if np.any(distance_m <= 0):
        raise InputError("a receiver coincides with a transmitter; the free-space loss is undefined there")
    blocked = segments_blocked(city, np.broadcast_to(tx_xyz_m, rx_xyz_m.shape), rx_xyz_m)
    return LinkGeometry(tx_xyz_m, rx_xyz_m, distance_m, blocked)


def _significant(batch: PathBatch) -> PathBatch:
    """The paths of ``batch`` whose gain is above :data:`MIN_PATH_GAIN_DB`."""
    with np.errstate(divide="ignore"):
        keep = 20.0 * np.log10(np.abs(batch.amplitude)) > MIN_PATH_GAIN_DB
    if keep.all():
        return batch
    return PathBatch(batch.rx[keep], batch.faces[keep], batch.vertices_m[keep], batch.amplitude[keep], batch.length_m[keep],
                     batch.interactions)


def specular_paths(city: City, faces: PlanarFaces, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray,
                   sequences: np.ndarray, tolerance_m: float, rx_tree=None, rx_lattice=None):
    """The unobstructed specular paths of the face ``sequences`` (m, k) from one transmitter
    (``rx_tree``: :func:`raytrace.specular.receiver_tree` of the receivers, or a callable that
    returns it (:func:`raytrace.receivers.lazy_receiver_tree`), built when None;
    ``rx_lattice``: :func:`raytrace.receivers.receiver_lattice` of them when they form one).

    Returns (sequence index (p,), receiver index (p,), vertices (p, k + 2, 3) [m], number of
    geometrically valid paths before the obstruction test).
    """
    index, rx, points = image_paths(faces, tx_xyz_m, rx_xyz_m, sequences, tolerance_m, rx_tree, rx_lattice)
    vertices = np.concatenate([np.broadcast_to(tx_xyz_m, (len(rx), 1, 3)), points, rx_xyz_m[rx][:, None]], axis=1)
    clear = paths_clear(city, vertices)
    return index[clear], rx[clear], vertices[clear], len(rx)


def paths_clear(city: City, vertices_m: np.ndarray) -> np.ndarray:
    """(p,) bool: whether no segment of the paths ``vertices_m`` (p, k + 2, 3) is blocked
    (:func:`segments_blocked`). The segments are tested from the receiver's end back, each only
    for the paths still clear: the leg to the receiver is the one most often blocked, and a path
    blocked there needs no other test. The same answer as testing every segment."""
    clear = np.ones(len(vertices_m), dtype=bool)
    for j in range(vertices_m.shape[1] - 2, -1, -1):  # each segment once: k + 1 rounds
        still = np.flatnonzero(clear)
        if len(still) == 0:
            break
        clear[still] = ~segments_blocked(city, vertices_m[still, j], vertices_m[still, j + 1])
    return clear


def diffracted_paths(city: City, faces: PlanarFaces, wedges: Wedges, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray,
                     kind: str, wedge: np.ndarray, face: np.ndarray, tolerance_m: float, rx_tree=None):
    """The unobstructed diffracted paths of ``kind`` (D, R-D, D-R) of candidates (``wedge``,
    ``face``) (m,) from one transmitter (see :func:`raytrace.diffraction.diffraction_points`;
    ``rx_tree`` the receivers' tree, built when None).

    Returns (candidate index (p,), receiver index (p,), vertices (p, k + 2, 3) [m], number of
    geometrically valid paths before the obstruction test). The segments that meet an edge are
    tested to a point ``10 tolerance_m`` out of it, so that the edge's own faces never block them.
    """
    index, rx, points = diffraction_points(faces, wedges, tx_xyz_m, rx_xyz_m, kind, wedge, face, tolerance_m,
                                           rx_tree)
    vertices = np.concatenate([np.broadcast_to(tx_xyz_m, (len(rx), 1, 3)), points, rx_xyz_m[rx][:, None]], axis=1)
    tested = vertices.copy()
    edge_column = 2 if kind == "R-D" else 1  # Q follows the bounce in R-D
    tested[:, edge_column] += 10.0 * tolerance_m * wedges.bisector[wedge[index]]
    clear = paths_clear(city, tested)
    return index[clear], rx[clear], vertices[clear], len(rx)


def diffraction_chunk_trees(rx_xyz_m: np.ndarray, rx_tree=None) -> list:
    """The receiver trees of the chunks of :data:`RX_PER_DIFFRACTION_CHUNK` receivers the
    diffracted paths are traced in (``rx_tree``, the whole set's, when there is one chunk)."""
    chunks = range(0, len(rx_xyz_m), RX_PER_DIFFRACTION_CHUNK)
    if len(chunks) == 1 and rx_tree is not None:
        return [rx_tree]
    return [receiver_tree(rx_xyz_m[first:first + RX_PER_DIFFRACTION_CHUNK]) for first in chunks]


def candidate_depth(tracer) -> int:
    """How deep a transmitter's candidate rays bounce: ``max_reflections``, and at least 2 with
    diffraction and reflections (R-D candidates come from rays bounced once)."""
    diffraction = tracer.diffraction and tracer.max_diffractions >= 1
    return max(tracer.max_reflections, 2) if diffraction and tracer.max_reflections >= 1 else tracer.max_reflections


def transmitter_work(city: City, faces: PlanarFaces, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray,
                     scenario: Scenario, tx_antenna: Antenna, reflective: np.ndarray,
                     wedges: Wedges | None = None, deeper_candidates: list[np.ndarray] | None = None,
                     rx_tree=None, chunk_trees=None, rx_lattice=None) -> tuple[list[PathBatch], dict, list]:
    """Every path from one transmitter to every receiver: line of sight, up to
    ``scenario.tracer.max_reflections`` specular bounces and, with ``scenario.tracer.diffraction``,
    the diffracted paths D, R-D and D-R over ``wedges``. Returns the batches of line of sight and
    reflections (one per depth), their counts of candidates and paths per depth, and the
    diffracted paths still to trace as parts: callables, one per diffracted kind, each returning
    (kind, its batches, its counts), independent of each other (:func:`join_parts` adds them, in
    order; :func:`_per_transmitter` runs them in turn on one thread, or as tasks of their own).
    ``deeper_candidates``: the candidate face sequences of depth 2 and more, when they are known
    (the tiles of :mod:`raytrace.tiles` get the whole city's), instead of shooting rays.
    ``rx_tree``: :func:`raytrace.specular.receiver_tree` of the receivers (one per trace serves
    every transmitter; built here when None), or a callable that returns it (with ``rx_lattice``
    and no diffraction: built only if a sequence needs it). ``chunk_trees``: :func:`diffraction_chunk_trees` of
    the receivers (built here when None). ``rx_lattice``: :func:`raytrace.receivers.receiver_lattice`
    of the receivers when they form one (the specular kernels then rasterise on it)."""
    tracer, radio = scenario.tracer, scenario.radio
    rx_antennas = scenario.grid.rx_antennas
    tolerance = tolerance_m(city)
    links = line_of_sight(city, tx_xyz_m, rx_xyz_m)
    visible = np.flatnonzero(~links.blocked)
    vertices = np.stack([np.broadcast_to(tx_xyz_m, (len(visible), 3)), rx_xyz_m[visible]], axis=1)
    no_faces = np.zeros((len(visible), 0), dtype=np.int64)
    amplitude, length = path_field(city, faces, vertices, no_faces, radio.frequency_hz, tx_antenna, rx_antennas)
    batches = [_significant(PathBatch(visible, no_faces, vertices, amplitude, length))]
    stats = {"candidates": [0], "geometric": [len(visible)], "paths": [batches[0].num_paths]}
    diffraction = bool(tracer.diffraction and tracer.max_diffractions >= 1 and wedges is not None
                       and wedges.num_wedges)
    depth = candidate_depth(tracer) if diffraction else tracer.max_reflections
    if deeper_candidates is None:
        candidates = candidate_sequences(city, faces, tx_xyz_m, depth, tracer.rays_per_tx, reflective, tolerance)
    else:
        candidates = candidate_sequences(city, faces, tx_xyz_m, min(depth, 1), tracer.rays_per_tx, reflective,
                                         tolerance) + list(deeper_candidates[: max(depth - 1, 0)])
    if rx_tree is None and (tracer.max_reflections >= 1 or diffraction):
        rx_tree = receiver_tree(rx_xyz_m)
    for sequences in candidates[: tracer.max_reflections]:
        index, rx, vertices, geometric = specular_paths(city, faces, tx_xyz_m, rx_xyz_m, sequences, tolerance,
                                                        rx_tree, rx_lattice)
        groups = sequences[index]
        amplitude, length = path_field(city, faces, vertices, groups, radio.frequency_hz, tx_antenna, rx_antennas)
        batches.append(_significant(PathBatch(rx, groups, vertices, amplitude, length)))
        stats["candidates"].append(len(sequences))
        stats["geometric"].append(geometric)
        stats["paths"].append(batches[-1].num_paths)
    if not diffraction:
        return batches, stats, []
    d_wedges, rd_pairs, dr_pairs = candidate_wedges(city, faces, wedges, tx_xyz_m, reflective,
                                                    candidates[1] if len(candidates) > 1 else None,
                                                    tracer.max_reflections >= 1, tolerance)
    kinds = [("D", d_wedges, np.full(len(d_wedges), -1, dtype=np.int64)),
             ("R-D", rd_pairs[:, 1], rd_pairs[:, 0]), ("D-R", dr_pairs[:, 0], dr_pairs[:, 1])]
    trees = chunk_trees if chunk_trees is not None else diffraction_chunk_trees(rx_xyz_m, rx_tree)
    return batches, stats, [functools.partial(_diffracted_kind, city, faces, wedges, tx_xyz_m, rx_xyz_m, scenario,
                                              tx_antenna, kind, wedge, face, tolerance, trees)
                            for kind, wedge, face in kinds[: 1 + 2 * (tracer.max_reflections >= 1)]]


def _diffracted_kind(city: City, faces: PlanarFaces, wedges: Wedges, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray,
                     scenario: Scenario, tx_antenna: Antenna, kind: str, wedge: np.ndarray, face: np.ndarray,
                     tolerance: float, trees: list):
    """(kind, batches, counts) of one transmitter's diffracted paths of ``kind`` over the candidates
    (``wedge``, ``face``), the receivers in chunks of :data:`RX_PER_DIFFRACTION_CHUNK` (``trees``:
    :func:`diffraction_chunk_trees`), so that the memory stays bounded on large grids."""
    radio, rx_antennas = scenario.radio, scenario.grid.rx_antennas
    counts = {"candidates": len(wedge), "geometric": 0, "paths": 0}
    batches = []
    for first, tree in zip(range(0, len(rx_xyz_m), RX_PER_DIFFRACTION_CHUNK), trees):
        index, rx, vertices, geometric = diffracted_paths(city, faces, wedges, tx_xyz_m,
                                                          rx_xyz_m[first:first + RX_PER_DIFFRACTION_CHUNK], kind,
                                                          wedge, face, tolerance, tree)
        groups = {"D": wedge[index][:, None], "R-D": np.column_stack([face[index], wedge[index]]),
                  "D-R": np.column_stack([wedge[index], face[index]])}[kind]
        amplitude, length = path_field(city, faces, vertices, groups, radio.frequency_hz, tx_antenna, rx_antennas,
                                       interactions=kind, wedges=wedges)
        batches.append(_significant(PathBatch(rx + first, groups, vertices, amplitude, length, kind)))
        counts["geometric"] += geometric
        counts["paths"] += batches[-1].num_paths
    return kind, batches, counts


def join_parts(batches: list[PathBatch], stats: dict, done: list) -> tuple[list[PathBatch], dict]:
    """A transmitter's batches and counts with its diffracted ``done`` parts' ((kind, batches,
    counts), in the order of :func:`transmitter_work`'s parts) added after them."""
    for kind, kind_batches, counts in done:
        batches.extend(kind_batches)
        stats.setdefault("diffraction", {})[kind] = counts
    return batches, stats


def _paths_of(tx: int, batches: list[PathBatch], tx_power_dbm: float) -> PathSet:
    """The paths of transmitter ``tx``'s ``batches`` as one PathSet (receivers numbered x fastest),
    their powers [dBm] from ``tx_power_dbm`` [dBm] and the amplitudes (relative to it)."""
    parts = [b for b in batches if b.num_paths]
    if not parts:
        return empty_paths()
    sizes = np.concatenate([np.full(b.num_paths, b.depth + 2) for b in parts])
    amplitude = np.concatenate([b.amplitude for b in parts])
    with np.errstate(divide="ignore"):
        power = np.full(len(amplitude), tx_power_dbm) + 20 * np.log10(np.abs(amplitude))
    departure_theta, departure_phi = angles_deg(np.concatenate([b.departure() for b in parts]))
    arrival_theta, arrival_phi = angles_deg(np.concatenate([b.arrival() for b in parts]))
    return PathSet(
        tx=np.full(len(amplitude), tx, dtype=np.int64),
        rx=np.concatenate([b.rx for b in parts]).astype(np.int64),
        interactions=np.concatenate([np.full(b.num_paths, b.interaction, dtype=object) for b in parts]),
        vertices_m=np.concatenate([b.vertices_m.reshape(-1, 3) for b in parts]),
        vertex_offsets=np.r_[0, np.cumsum(sizes)].astype(np.int64),
        power_dbm=power, phase_deg=np.degrees(np.angle(amplitude)),
        delay_s=np.concatenate([b.length_m for b in parts]) * DELAY_PER_M,
        arrival_theta_deg=arrival_theta, arrival_phi_deg=arrival_phi,
        departure_theta_deg=departure_theta, departure_phi_deg=departure_phi,
    )


#: Peak memory of a trace, measured with ``ru_maxrss`` on the pisa-like city (1 km^2, 7,413
#: triangles, 5 transmitters): about 190 MB of libraries and city, 235 B per candidate ray, and
#: 0.7 kB (line of sight) to 2.1 kB (reflections) per receiver. The estimate rounds each up.
TRACE_BASE_BYTES = 250e6
TRACE_BYTES_PER_RAY = 300.0
TRACE_BYTES_PER_RX = (1000.0, 2500.0, 4000.0, 4000.0)  # by max_reflections 0..3
#: Diffraction (measured the same way, 400 and 10,000 receivers): up to 150 MB for the chunk of
#: receivers being traced, and about 6 kB per receiver and transmitter for the paths kept.
DIFFRACTION_BASE_BYTES = 150e6
DIFFRACTION_BYTES_PER_RX_TX = 6000.0


def trace_memory_bytes(scenario: Scenario) -> float:
    """Estimated peak memory of tracing ``scenario`` [bytes] (see :data:`TRACE_BYTES_PER_RX`)."""
    tracer = scenario.tracer
    depth = tracer.max_reflections
    diffraction = tracer.diffraction and tracer.max_diffractions >= 1
    rays = tracer.rays_per_tx if depth >= 2 or (diffraction and depth >= 1) else 0
    per_rx = TRACE_BYTES_PER_RX[min(depth, 3)] + 16.0 * scenario.num_tx
    if diffraction:
        per_rx += DIFFRACTION_BYTES_PER_RX_TX * scenario.num_tx
    at_once = tracing_threads(scenario.num_tx)  # transmitters traced at the same time, each with its rays
    return (TRACE_BASE_BYTES + at_once * ((DIFFRACTION_BASE_BYTES if diffraction else 0.0) + TRACE_BYTES_PER_RAY * rays)
            + per_rx * scenario.num_rx)


def check_transmitters_outside(city: City, scenario: Scenario, tx_xyz_m: np.ndarray, ground_m: np.ndarray) -> None:
    """Refuse a transmitter inside a building (a face of the city above it, other than the ground:
    its roof) or under the ground; it would radiate from within walls and serve nothing.

    tx_xyz_m : (num_tx, 3) positions [m]; ground_m : (num_tx,) ground elevation under each [m]."""
    below = tx_xyz_m[:, 2] < ground_m - 1e-6
    top_m = np.full(len(tx_xyz_m), -np.inf)
    if city.num_faces:
        top_m = np.nan_to_num(surface_elevation_m(city.mesh, tx_xyz_m[:, :2]), nan=-np.inf)
    inside = top_m > tx_xyz_m[:, 2] + 1e-6
    for k in np.flatnonzero(below | inside):
        tx = scenario.tx[k]
        where = ("under the ground" if below[k] else
                 f"inside a building (its roof is {top_m[k] - ground_m[k]:.1f} m above the ground there)")
        raise InputError(f"transmitter {tx.name!r} at x {tx.x_m:g} m, y {tx.y_m:g} m, {tx.height_m:g} m above the "
                         f"ground lies {where}; place it above the roof (height_m) or in the open", key="tx")


def check_trace_fits(scenario: Scenario) -> None:
    """Refuse, before any work, a trace that would need more memory than the machine has."""
    need, have = trace_memory_bytes(scenario), available_memory_bytes()
    if need > have:
        grid, tracer = scenario.grid, scenario.tracer
        raise InputError(
            f"this trace would need about {need / 1e9:.1f} GB of memory ({scenario.num_rx} receivers "
            f"({grid.nx} x {grid.ny} grid or [[rx]] points), {tracer.rays_per_tx} rays per transmitter, "
            f"{tracer.max_reflections} reflections{', diffraction' if tracer.diffraction else ''}) and "
            f"{have / 1e9:.1f} GB are available; trace it in tiles (--tile-cells), or use a coarser grid, fewer "
            f"tracer.rays_per_tx, fewer reflections"
            f"{' or no diffraction' if tracer.diffraction else ''}", key="scenario")


def trace(city: City, scenario: Scenario, *, progress: bool | None = None, return_paths: bool = False,
          tolerance_m: float | None = None, shared_candidates: dict | None = None):
    """Trace ``scenario`` through ``city`` and return the channel map (and, with
    ``return_paths``, every path as a :class:`~raytrace.paths.PathSet`).

    Parameters
    ----------
    city : City
        The geometry; a City with no faces is free space.
    scenario : Scenario
        Transmitters, receiver grid, radio and tracer settings.
    progress : bool or None
        Show a progress bar (None: only on a terminal).
    return_paths : bool
        Also return the paths; receivers are numbered x fastest (``iy * nx + ix``), or in the
        order of ``scenario.rx`` when the scenario has receiver points (then the map is a
        points map: ny = 1, ``points_xyz_m`` set).
    tolerance_m : float, optional
        The offset that keeps rays off the faces they start on (default: scaled with the city);
        the tiles of :mod:`raytrace.tiles` pass the whole city's, so that each traces as it.
    shared_candidates : dict, optional
        Candidate face sequences of depth 2 and more found in a larger city that holds this one
        (the tiles': ``{"tx": [per transmitter, a list of (m, k) arrays of that city's planar
        faces, k = 2, 3, ...], "num_groups": its number of planar faces, "group_of_triangle":
        (num_faces,) its planar face of each triangle of this one}``); they are mapped onto this city's planar faces, sequences through faces it
        lacks dropped, instead of shooting rays again.
    """
    both = scenario.grid.polarization == "VH"
    if both:
        _check_both_polarizations(scenario, return_paths)
    token = TOLERANCE_M.set(None if tolerance_m is None else float(tolerance_m))
    try:
        if not scenario.rx and scenario.grid.samples_per_cell > 1:
            if return_paths:
                raise InputError("paths and InSite outputs are per receiver point; a map of cell averages "
                                 "(grid.samples_per_cell > 1) keeps none: trace its points with samples_per_cell = 1",
                                 key="grid.samples_per_cell")
            result = _cell_averages(city, scenario, progress=progress, shared=shared_candidates)
        else:
            result = _trace(city, scenario, progress=progress, return_paths=return_paths, shared=shared_candidates)
    finally:
        TOLERANCE_M.reset(token)
    if both:
        result = replace(result, meta={**result.meta, "rx_polarization": "VH (the powers of V and H receivers added)"})
    return result


def _check_both_polarizations(scenario: Scenario, return_paths: bool) -> None:
    """``grid.polarization = "VH"``: the power of the whole arriving field, both polarisations (a
    dual-polarised receiver; what Sionna RT's RadioMapSolver counts): every path's field is taken
    by a V and an H receiver and their powers added (:func:`raytrace.specular.path_field`). Paths
    and coherent sums are per antenna, so they are refused."""
    if return_paths:
        raise InputError("paths are per receiving antenna; VH adds two antennas' powers: trace V and H apart for "
                         "their paths", key="grid.polarization")
    if scenario.tracer.combine == "coherent":
        raise InputError("VH adds the powers of two antennas, which have no common phase; use combine = "
                         "'incoherent', or V or H", key="grid.polarization")


def _cell_averages(city: City, scenario: Scenario, *, progress: bool | None, shared: dict | None) -> ChannelMap:
    """``scenario``'s map with each cell's power the linear mean over its k x k sub-points
    (``grid.samples_per_cell``): the trace of the k-times finer grid, averaged block by block
    over the sub-points outside buildings (over all of them where every one is inside). A cell
    is closed where its centre is inside a building, as on a map of centres."""
    grid = scenario.grid
    k = grid.samples_per_cell
    fine_grid = replace(grid, nx=grid.nx * k, ny=grid.ny * k, cell_m=grid.cell_m / k, samples_per_cell=1,
                        x0_m=grid.x0_m - grid.cell_m / 2 + grid.cell_m / (2 * k),
                        y0_m=grid.y0_m - grid.cell_m / 2 + grid.cell_m / (2 * k))
    fine = _trace(city, replace(scenario, grid=fine_grid), progress=progress, return_paths=False, shared=shared)
    nz, ny, nx = fine.nz, grid.ny, grid.nx
    power_w = fine.rx_power_w.reshape(fine.num_tx, nz, ny, k, nx, k)  # [num_tx, nz, ny, k, nx, k]
    open_sub = ~fine.blocked_layers.reshape(nz, ny, k, nx, k)
    weight = np.where(open_sub.any(axis=(2, 4), keepdims=True), open_sub, True).astype(float)
    mean_w = (power_w * weight).sum(axis=(3, 5)) / weight.sum(axis=(2, 4))[None]  # [num_tx, nz, ny, nx]
    with np.errstate(divide="ignore"):
        power_dbm = 10.0 * np.log10(mean_w) + 30.0
    layers = grid.layer_altitudes_m
    gx, gy = np.meshgrid(grid.x_m, grid.y_m)
    centres = np.tile(np.column_stack([gx.ravel(), gy.ravel()]), (nz, 1))
    centre_z = ground_elevation_m(city, centres) + np.repeat(np.asarray(layers, dtype=float), nx * ny)
    blocked = None
    if city.num_faces:
        top_m = np.nan_to_num(surface_elevation_m(city.mesh, centres), nan=-np.inf)
        blocked = (top_m > centre_z + 1e-6).reshape(nz, ny, nx)
    z_m = centre_z.reshape(nz, ny, nx)
    if np.ptp(z_m, axis=(1, 2)).max() < 1e-9:
        z_m = z_m[:, 0, 0].copy()
    meta = {**fine.meta, "scenario": scenario.to_dict(),
            "cell_average": {"samples_per_cell": k, "points_traced": int(fine.nx * fine.ny * nz),
                             "rule": "linear mean of the received power over k x k points evenly spread over the "
                                     "cell, those outside buildings (all where every one is inside)"}}
    if grid.altitudes_m is None:
        power_dbm, z_m = power_dbm[:, 0], (np.float64(z_m[0]) if np.ndim(z_m) == 1 else z_m[0])
        blocked = None if blocked is None else blocked[0]
    return replace(fine, x_m=grid.x_m, y_m=grid.y_m, z_m=z_m, rx_power_dbm=power_dbm, meta=meta, blocked=blocked)


def _mapped_candidates(shared: dict, faces: PlanarFaces) -> list[list[np.ndarray]]:
    """``shared["tx"]`` mapped from the larger city's planar faces onto ``faces`` (see :func:`trace`)."""
    theirs = np.asarray(shared["group_of_triangle"], dtype=np.int64)
    ours = faces.group_of_triangle
    both = (theirs >= 0) & (ours >= 0)
    mapping = np.full(int(shared["num_groups"]), -1, dtype=np.int64)
    mapping[theirs[both]] = ours[both]  # a planar face of theirs is one of ours: same plane, same material
    out = []
    for per_depth in shared["tx"]:
        mapped = []
        for sequences in per_depth:
            here = mapping[np.asarray(sequences, dtype=np.int64)]
            mapped.append(here[(here >= 0).all(axis=1)])  # sequences through faces this city lacks: dropped
        out.append(mapped)
    return out


#: Environment variable that sets how many transmitters are traced at once (default: the cores).
THREADS_VARIABLE = "SINROUTE_TRACE_THREADS"


def tracing_threads(num_tx: int) -> int:
    """Transmitters traced at once: ``$SINROUTE_TRACE_THREADS`` (1 to 256), else one per core this
    process may use; at most ``num_tx``."""
    value = os.environ.get(THREADS_VARIABLE)
    if value is not None:
        if not (value.strip().isdigit() and 1 <= int(value) <= 256):
            raise InputError(f"must be an integer from 1 to 256, got {value!r}", key=THREADS_VARIABLE)
        cores = int(value)
    else:
        cores = available_cpus()
    return max(1, min(cores, num_tx))


def _per_transmitter(one, num_tx: int, city: City, bar):
    """The batches and counts of every transmitter, in the order of the transmitters.

    ``one(index)`` does a transmitter's work up to its diffraction candidates and returns the rest
    as parts (:func:`transmitter_work`). On :func:`tracing_threads` threads, each transmitter is a
    task and each of its parts another one, queued as the transmitter's first task ends, so that a
    thread that would wait for the last transmitter takes its parts instead: Embree's ray queries
    and numpy's passes let go of the GIL, so one thread's kernels (which hold it: they are not
    compiled ``nogil``) run beside another's queries and the transmitters' work (candidates, image
    kernels, visibility, fields) keeps every core busy, not only inside the kernels. Each thread
    runs the kernels on one core of its own; every transmitter's result is the same as traced
    alone (nothing is shared but read-only data; its parts are joined in their order)."""
    threads = tracing_threads(num_tx)
    if threads == 1:
        for index in range(num_tx):
            batches, stats, parts = one(index)
            yield join_parts(batches, stats, [part() for part in parts])
            bar.update(1)
        bar.close()
        return
    from concurrent.futures import ThreadPoolExecutor

    import numba

    if city.num_faces:  # fill trimesh's caches (the Embree scene, triangles, normals) before the threads read them
        getattr(city.mesh.ray, "_scene", None)
        _ = city.mesh.triangles, city.mesh.face_normals

    def run(task, *args):
        numba.set_num_threads(1)  # per thread: the threads share the cores, not each kernel
        return task(*args)

    def first(index):
        """The transmitter's first task: its parts are queued before it ends (a task never waits
        for another, so the threads cannot all wait)."""
        batches, stats, parts = run(one, index)
        return batches, stats, [pool.submit(contextvars.copy_context().run, run, part) for part in parts]

    context = contextvars.copy_context()  # the tolerance override, in every thread
    with ThreadPoolExecutor(max_workers=threads) as pool:
        # at most ``threads`` transmitters ahead of the one handed back (their paths wait in memory),
        # one more queued so that a thread that finishes early finds work
        window = min(num_tx, threads + 1)
        pending = collections.deque(pool.submit(context.copy().run, first, index) for index in range(window))
        for index in range(num_tx):  # in order; a failure is raised as it comes
            batches, stats, parts = pending.popleft().result()
            result = join_parts(batches, stats, [part.result() for part in parts])
            if index + window < num_tx:
                pending.append(pool.submit(context.copy().run, first, index + window))
            yield result
            bar.update(1)
    bar.close()


#: What the tracer's cached arrays are computed with, besides :mod:`maps` (:func:`maps.citycache.content_key`):
#: the functions that compute them, and this module, which calls them with their tolerances.
_DERIVED_CODE = tuple(Path(__file__).with_name(name) for name in ("faces.py", "edges.py", "tracer.py"))
_FACE_FIELDS = tuple(f.name for f in fields(PlanarFaces))
_WEDGE_FIELDS = tuple(f.name for f in fields(Wedges))
_F, _I, _B = np.dtype(np.float64), np.dtype(np.int64), np.dtype(bool)


def _stored(city: City, what: str, names: tuple[str, ...], build, check) -> dict:
    """The arrays ``names`` that ``build()`` computes from ``city``'s content alone, from the disk
    cache when this content was traced before, in this process or another
    (:func:`infra.cache.cached_arrays`, folder ``traced``; keyed by the content, the code that
    computes them and the ray engine, whose queries find the edges inside buildings; what is read
    must pass ``check``)."""
    def key():
        return content_key(city, what, _DERIVED_CODE, ("embreex",), {"engine": ray_engine_name()})

    return cached_arrays("traced", key, names, build, check)[0]


def _shaped(arrays: dict, spec: dict) -> bool:
    """Whether every array of ``spec`` ({name: (dtype, shape)}) has exactly that dtype and shape."""
    return all(arrays[name].dtype == dtype and arrays[name].shape == shape for name, (dtype, shape) in spec.items())


def _within(values: np.ndarray, low: int, high: int) -> bool:
    return bool(values.size == 0 or (values.min() >= low and values.max() < high))


def _offsets(offsets: np.ndarray, total: int) -> bool:
    return bool(offsets[0] == 0 and offsets[-1] == total and (np.diff(offsets) >= 0).all())


def _faces_fit(arrays: dict, city: City) -> bool:
    """Whether stored planar faces (and duplicates) are what :func:`_traceable` computes for ``city``:
    dtypes, shapes, finite numbers, indices in range."""
    duplicate = arrays["duplicate"]
    if duplicate.dtype != _B or duplicate.shape != (city.num_faces,) or arrays["normal"].ndim != 2:
        return False
    groups, triangles = len(arrays["normal"]), len(arrays["tri_data"])
    spec = {"normal": (_F, (groups, 3)), "offset_m": (_F, (groups,)), "material": (_I, (groups,)),
            "is_ground": (_B, (groups,)), "lo_m": (_F, (groups, 3)), "hi_m": (_F, (groups, 3)),
            "tri_offsets": (_I, (groups + 1,)), "tri_data": (_F, (triangles, 13)),
            "group_of_triangle": (_I, (city.num_faces - int(duplicate.sum()),))}
    return (_shaped(arrays, spec) and triangles <= len(arrays["group_of_triangle"])
            and all(np.isfinite(arrays[name]).all() for name in ("normal", "offset_m", "lo_m", "hi_m", "tri_data"))
            and _within(arrays["material"], 0, len(city.materials))
            and _within(arrays["group_of_triangle"], -1, groups) and _offsets(arrays["tri_offsets"], triangles))


def _wedges_fit(arrays: dict, faces: PlanarFaces) -> bool:
    """Whether stored edges are what :func:`raytrace.edges.city_wedges` computes on ``faces``:
    dtypes, shapes, finite numbers, exterior angles in (1, 2], indices in range."""
    if arrays["n"].ndim != 1 or arrays["sample_wedge"].ndim != 1:
        return False
    count, samples = len(arrays["n"]), len(arrays["sample_wedge"])
    spec = {name: (_F, (count, 3)) for name in ("origin_m", "direction", "tangent_0", "normal_0", "normal_n")}
    spec.update({"length_m": (_F, (count,)), "n": (_F, (count,)), "face_0": (_I, (count,)), "face_n": (_I, (count,)),
                 "sample_m": (_F, (samples, 3)), "sample_wedge": (_I, (samples,)),
                 "face_wedge_offsets": (_I, (faces.num_faces + 1,)), "face_wedges": (_I, (2 * count,))})
    floats = [name for name, (dtype, _) in spec.items() if dtype == _F]
    return (_shaped(arrays, spec) and all(np.isfinite(arrays[name]).all() for name in floats)
            and bool(((arrays["n"] > 1.0) & (arrays["n"] <= 2.0)).all())
            and all(_within(arrays[name], 0, faces.num_faces) for name in ("face_0", "face_n"))
            and all(_within(arrays[name], 0, count) for name in ("sample_wedge", "face_wedges"))
            and _offsets(arrays["face_wedge_offsets"], 2 * count))


def _traceable(city: City):
    """(the city without duplicate triangles, how many were dropped, its planar faces)."""
    built = []  # the clean city of a build, not made twice

    def build():
        duplicate = duplicate_faces(city)
        built.append(without_duplicates(city, duplicate))
        faces = planar_faces(built[0][0])
        return {"duplicate": duplicate, **{name: getattr(faces, name) for name in _FACE_FIELDS}}

    arrays = _stored(city, "tracer.faces", ("duplicate",) + _FACE_FIELDS, build, lambda a: _faces_fit(a, city))
    clean, dropped = built[0] if built else without_duplicates(city, arrays["duplicate"])
    return clean, dropped, PlanarFaces(**{name: arrays[name] for name in _FACE_FIELDS})


def _city_wedges(city: City, faces: PlanarFaces) -> Wedges:
    """:func:`raytrace.edges.city_wedges` of ``city`` (without duplicates) and its ``faces``, from the disk cache."""
    def build():
        wedges = city_wedges(city, faces)
        return {name: getattr(wedges, name) for name in _WEDGE_FIELDS}

    return Wedges(**_stored(city, "tracer.wedges", _WEDGE_FIELDS, build, lambda a: _wedges_fit(a, faces)))


def _trace(city: City, scenario: Scenario, *, progress: bool | None, return_paths: bool, shared: dict | None = None):
    scenario.check_supported()
    check_trace_fits(scenario)
    grid, radio, tracer = scenario.grid, scenario.radio, scenario.tracer

    layers = grid.layer_altitudes_m
    if scenario.rx:  # receiver points: a map of points (ny = 1)
        rx_xy = np.array([[p.x_m, p.y_m] for p in scenario.rx])
        rx_height = np.array([p.height_m for p in scenario.rx])
        ny, nx, x_axis, y_axis = 1, len(rx_xy), np.arange(len(rx_xy), dtype=float), np.zeros(1)
        layers = ()
    else:
        gx, gy = np.meshgrid(grid.x_m, grid.y_m)  # [ny, nx]
        cells_xy = np.column_stack([gx.ravel(), gy.ravel()])
        # every layer's receivers in one list, layer by layer: the per-transmitter work
        # (candidate face sequences, images) is done once for all of them
        rx_xy = np.tile(cells_xy, (len(layers), 1))
        rx_height = np.repeat(np.asarray(layers, dtype=float), len(cells_xy))
        ny, nx, x_axis, y_axis = grid.ny, grid.nx, grid.x_m, grid.y_m
    nz = max(1, len(layers))
    tx_xy = np.array([[t.x_m, t.y_m] for t in scenario.tx])
    ground_m = ground_elevation_m(city, np.vstack([rx_xy, tx_xy]))  # one query for both
    rx_z = ground_m[: len(rx_xy)] + rx_height
    rx_xyz = np.column_stack([rx_xy, rx_z])
    tx_xyz = np.column_stack([tx_xy, ground_m[len(rx_xy) :] + [t.height_m for t in scenario.tx]])
    if np.any(np.linalg.norm(rx_xyz[None] - tx_xyz[:, None], axis=2) <= 0):
        raise InputError("a receiver coincides with a transmitter; the free-space loss is undefined there")
    check_transmitters_outside(city, scenario, tx_xyz, ground_m[len(rx_xy):])

    # The same triangle twice (two source files defining one wall) would reflect twice. What the
    # trace derives from the city alone is kept with it (City.derived): a second trace skips it.
    city, duplicates, faces = city.derived("tracer.faces", lambda: _traceable(city))
    reflective = ~faces.is_ground | bool(tracer.ground_reflection)
    deeper = _mapped_candidates(shared, faces) if shared is not None else [None] * scenario.num_tx
    wedges = (city.derived("tracer.wedges", lambda: _city_wedges(city, faces))
              if tracer.diffraction and tracer.max_diffractions >= 1 else None)
    rx_power_dbm = np.full((scenario.num_tx, nz, ny, nx), -np.inf)  # [num_tx, nz, ny, nx]
    rx_lattice = receiver_lattice(rx_xyz) if tracer.max_reflections >= 1 else None  # a flight grid over flat ground
    if rx_lattice is not None and wedges is None:  # the tree only for the sequences the lattice cannot take
        rx_tree = lazy_receiver_tree(rx_xyz)
    else:
        rx_tree = receiver_tree(rx_xyz) if tracer.max_reflections >= 1 or wedges is not None else None  # shared by all
    chunk_trees = diffraction_chunk_trees(rx_xyz, rx_tree) if wedges is not None else None
    stats, per_tx = {}, []
    bar = tqdm(total=scenario.num_tx, desc="tracing", unit="tx", disable=None if progress is None else not progress)

    def one(index):
        tx = scenario.tx[index]
        return transmitter_work(city, faces, tx_xyz[index], rx_xyz, scenario, tx.tx_antenna, reflective, wedges,
                                deeper[index], rx_tree, chunk_trees, rx_lattice)

    for index, (batches, tx_stats) in enumerate(_per_transmitter(one, scenario.num_tx, city, bar)):
        tx = scenario.tx[index]
        stats[tx.name] = tx_stats
        num_rx = len(rx_xyz)
        if tracer.combine == "coherent":
            total = sum(np.bincount(b.rx, weights=b.amplitude.real, minlength=num_rx)
                        + 1j * np.bincount(b.rx, weights=b.amplitude.imag, minlength=num_rx) for b in batches)
            gain = np.abs(total) ** 2
        else:
            gain = sum(np.bincount(b.rx, weights=np.abs(b.amplitude) ** 2, minlength=num_rx) for b in batches)
        with np.errstate(divide="ignore"):
            rx_power_dbm[index] = (tx.power_dbm + 10.0 * np.log10(gain)).reshape(nz, ny, nx)
        if return_paths:  # as the transmitter comes, while the threads trace the next ones
            per_tx.append(_paths_of(index, batches, tx.power_dbm))

    z_m = rx_z.reshape(nz, ny, nx)
    if np.ptp(z_m, axis=(1, 2)).max() < 1e-9:  # flat ground: one height per layer
        z_m = z_m[:, 0, 0].copy()
    # a receiver under a roof (the highest face above it is not the ground) is inside a building
    blocked = None
    if not scenario.rx and city.num_faces:
        top_m = np.nan_to_num(surface_elevation_m(city.mesh, rx_xy), nan=-np.inf)
        blocked = (top_m > rx_z + 1e-6).reshape(nz, ny, nx)
    layered = grid.altitudes_m is not None and not scenario.rx
    if not layered:  # one altitude: (num_tx, ny, nx), as every map before layers
        rx_power_dbm, z_m = rx_power_dbm[:, 0], (np.float64(z_m[0]) if z_m.ndim == 1 else z_m[0])
        blocked = None if blocked is None else blocked[0]
    meta = {
        "source": "raytrace",
        "tracer": {"version": TRACER_VERSION, "ray_engine": ray_engine_name(),
                   "mechanisms": (["los"] + ([f"specular x{tracer.max_reflections}"] if tracer.max_reflections else [])
                                  + ([f"diffraction x{tracer.max_diffractions} (UTD: D"
                                      + (", R-D, D-R" if tracer.max_reflections else "") + ")"] if wedges is not None else [])),
                   "ground_reflects": bool(tracer.ground_reflection), "combine": tracer.combine,
                   "planar_faces": faces.num_faces, "duplicate_faces_dropped": duplicates,
                   **({"wedges": wedges.num_wedges} if wedges is not None else {})},
        "scenario": scenario.to_dict(),
        "city": {"name": city.name, "num_faces": city.num_faces, "num_buildings": city.num_buildings},
        "crs": city.crs,
        "origin": None if city.origin is None else list(city.origin),
        "links_blocked": {name: len(rx_xyz) - s["geometric"][0] for name, s in stats.items()},
        "paths_per_depth": {name: s["paths"] for name, s in stats.items()},
        "candidates_per_depth": {name: s["candidates"] for name, s in stats.items()},
    }
    if wedges is not None:
        meta["diffracted_paths"] = {name: {k: v["paths"] for k, v in s.get("diffraction", {}).items()}
                                    for name, s in stats.items()}
        meta["diffraction_candidates"] = {name: {k: v["candidates"] for k, v in s.get("diffraction", {}).items()}
                                          for name, s in stats.items()}
    channel_map = ChannelMap(
        x_m=x_axis,
        y_m=y_axis,
        z_m=z_m,
        rx_power_dbm=rx_power_dbm,
        tx_names=[t.name for t in scenario.tx],
        tx_xyz_m=tx_xyz,
        tx_power_dbm=[t.power_dbm for t in scenario.tx],
        frequency_hz=radio.frequency_hz,
        bandwidth_hz=radio.bandwidth_hz,
        noise_figure_db=radio.noise_figure_db,
        noise_dbm=thermal_noise_dbm(radio.bandwidth_hz, radio.noise_figure_db, radio.temperature_k),
        meta=meta,
        points_xyz_m=rx_xyz if scenario.rx else None,
        altitude_m=None if scenario.rx else np.asarray(layers, dtype=float),
        blocked=blocked,
    )
    if return_paths:
        return channel_map, concatenate_paths(per_tx)
    return channel_map


# ---- choosing the city of a trace ---------------------------------------------------------

CITY_KEYWORDS = ("flat", "empty")


def empty_city() -> City:
    """Free space: no faces at all."""
    return city_from_parts([], [], name="empty", report={"source": "empty"})


def flat_city(scenario: Scenario, margin_m: float = 500.0) -> City:
    """A ground plane (z = 0) under the grid, the receiver points and the transmitters, ``margin_m`` beyond them."""
    grid = scenario.grid
    xs = np.concatenate([grid.x_m, [t.x_m for t in scenario.tx], [p.x_m for p in scenario.rx]])
    ys = np.concatenate([grid.y_m, [t.y_m for t in scenario.tx], [p.y_m for p in scenario.rx]])
    plane = ground_plane(xs.min() - margin_m, ys.min() - margin_m, xs.max() + margin_m, ys.max() + margin_m)
    return city_from_parts([(plane, "concrete", -1)], [], name="flat", report={"source": "flat"})


def resolve_city(spec: str, scenario: Scenario, *, seed: int = 0) -> City:
    """The City named by a ``--city`` argument: a preset name, ``flat``, ``empty``, or any
    source ``sinroute city --from`` reads (a mesh, an OSM or GeoJSON file, ``sionna:NAME``, ...)."""
    if spec == "empty":
        return empty_city()
    if spec == "flat":
        return flat_city(scenario)
    if spec in PRESETS:
        return procedural_city(spec, seed=seed)
    if spec.startswith("sionna:") or Path(spec).suffix:
        return city_from_sources([spec])
    known = ", ".join([*sorted(PRESETS), *CITY_KEYWORDS])
    raise InputError(f"not a file and not a known city ({known})", source=spec, key="--city")


def warm_up() -> None:
    """Compile every solver's kernels now (numba caches them beside their files), so that a first
    trace does not pay for it: ``make`` runs it once at installation."""
    from . import diffraction, specular

    specular.warm_up()
    diffraction.warm_up()

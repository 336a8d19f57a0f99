"""The tracer: a City and a Scenario in, a ChannelMap out.

This version traces the line of sight: a link has a path when the segment from the
transmitter to the receiver crosses no face of the city, and its power follows Friis with
isotropic antennas. Specular reflections (``tracer.max_reflections`` > 0, the ground bounce)
are accepted in the scenario and refused with a clear message until the reflection tracer
lands. Ray queries go through trimesh, on Embree when ``embreex`` is installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm.auto import tqdm

from maps.buildings import ground_plane, surface_elevation_m
from maps.city import City, city_from_parts
from maps.errors import InputError
from maps.procedural import PRESETS, procedural_city
from maps.sources import city_from_sources

from .channelmap import ChannelMap
from .physics import free_space_path_loss_db, thermal_noise_dbm
from .scenario import Scenario

TRACER_VERSION = "los-1"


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


def _tolerance_m(city: City) -> float:
    """Offset that keeps a ray from hitting the face it starts or ends on, scaled with the scene."""
    if city.num_faces == 0:
        return 1e-6
    extent = float(np.linalg.norm(np.ptp(city.bounds_m, axis=0)))
    return max(1e-4, 1e-6 * extent)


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
    delta = rx_xyz_m - tx_xyz_m
    distance_m = np.linalg.norm(delta, axis=1)
    if np.any(distance_m <= 0):
        raise InputError("a receiver coincides with a transmitter; the free-space loss is undefined there")
    blocked = np.zeros(len(rx_xyz_m), dtype=bool)
    if city.num_faces:
        eps = _tolerance_m(city)
        directions = delta / distance_m[:, None]
        origins = tx_xyz_m + eps * directions
        locations, index_ray, _ = city.mesh.ray.intersects_location(origins, directions, multiple_hits=False)
        hit_m = np.linalg.norm(locations - origins[index_ray], axis=1)
        blocked[index_ray] = hit_m < distance_m[index_ray] - 2 * eps
    return LinkGeometry(tx_xyz_m, rx_xyz_m, distance_m, blocked)


def trace(city: City, scenario: Scenario, *, progress: bool | None = None) -> ChannelMap:
    """Trace ``scenario`` through ``city`` and return the channel map.

    Parameters
    ----------
    city : City
        The geometry; a City with no faces is free space.
    scenario : Scenario
        Transmitters, receiver grid, radio and tracer settings.
    progress : bool or None
        Show a progress bar (None: only on a terminal).
    """
    scenario.check_supported()
    grid, radio = scenario.grid, scenario.radio

    gx, gy = np.meshgrid(grid.x_m, grid.y_m)  # [ny, nx]
    rx_xy = np.column_stack([gx.ravel(), gy.ravel()])
    tx_xy = np.array([[t.x_m, t.y_m] for t in scenario.tx])
    ground_m = ground_elevation_m(city, np.vstack([rx_xy, tx_xy]))  # one query for both
    rx_z = ground_m[: len(rx_xy)] + grid.altitude_m
    rx_xyz = np.column_stack([rx_xy, rx_z])
    tx_xyz = np.column_stack([tx_xy, ground_m[len(rx_xy) :] + [t.height_m for t in scenario.tx]])

    rx_power_dbm = np.full((scenario.num_tx, grid.ny, grid.nx), -np.inf)  # [num_tx, ny, nx]
    num_blocked = []
    for index in tqdm(range(scenario.num_tx), desc="tracing", unit="tx", disable=None if progress is None else not progress):
        tx = scenario.tx[index]
        links = line_of_sight(city, tx_xyz[index], rx_xyz)
        power_dbm = tx.power_dbm - free_space_path_loss_db(links.distance_m, radio.frequency_hz)
        power_dbm[links.blocked] = -np.inf
        rx_power_dbm[index] = power_dbm.reshape(grid.ny, grid.nx)
        num_blocked.append(int(links.blocked.sum()))

    z_m = rx_z.reshape(grid.ny, grid.nx)
    if np.ptp(z_m) < 1e-9:
        z_m = np.float64(z_m.flat[0])
    meta = {
        "source": "raytrace",
        "tracer": {"version": TRACER_VERSION, "mechanisms": ["los"], "ray_engine": ray_engine_name()},
        "scenario": scenario.to_dict(),
        "city": {"name": city.name, "num_faces": city.num_faces, "num_buildings": city.num_buildings},
        "crs": city.crs,
        "origin": None if city.origin is None else list(city.origin),
        "links_blocked": dict(zip([t.name for t in scenario.tx], num_blocked)),
    }
    channel_map = ChannelMap(
        x_m=grid.x_m,
        y_m=grid.y_m,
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
    )
    return channel_map


# ---- choosing the city of a trace ---------------------------------------------------------

CITY_KEYWORDS = ("flat", "empty")


def empty_city() -> City:
    """Free space: no faces at all."""
    return city_from_parts([], [], name="empty", report={"source": "empty"})


def flat_city(scenario: Scenario, margin_m: float = 500.0) -> City:
    """A ground plane (z = 0) under the grid and the transmitters, ``margin_m`` beyond them."""
    grid = scenario.grid
    xs = np.concatenate([grid.x_m, [t.x_m for t in scenario.tx]])
    ys = np.concatenate([grid.y_m, [t.y_m for t in scenario.tx]])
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

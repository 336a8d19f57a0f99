"""The tracer: a City and a Scenario in, a ChannelMap out.

This version traces the line of sight (a link has it when the segment from the transmitter
to the receiver crosses no face of the city) and, with ``tracer.ground_reflection``, the
specular bounce off the ground (exact image, TM coefficient of the ground face's material
for vertically polarised isotropic antennas), each with Friis free-space spreading, summed
in power (``incoherent``) or in complex amplitude (``coherent``). Reflections off buildings
(``tracer.max_reflections`` > 0) are accepted in the scenario and refused with a clear message
until the reflection tracer lands. Ray queries go through trimesh, on Embree when ``embreex`` is installed.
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
from .physics import thermal_noise_dbm, wavelength_m
from .scenario import Scenario

TRACER_VERSION = "los-ground-1"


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


def segments_blocked(city: City, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """(n,) bool: whether a face of the city cuts the segment from ``start_m[i]`` to ``end_m[i]``
    ((n, 3) each [m]); the end points themselves (a bounce on a face) do not count."""
    start_m, end_m = np.atleast_2d(start_m).astype(float), np.atleast_2d(end_m).astype(float)
    delta = end_m - start_m
    distance_m = np.linalg.norm(delta, axis=1)
    blocked = np.zeros(len(delta), dtype=bool)
    if city.num_faces == 0 or len(delta) == 0:
        return blocked
    eps = _tolerance_m(city)
    directions = delta / np.where(distance_m > 0, distance_m, 1.0)[:, None]
    origins = start_m + eps * directions
    locations, index_ray, _ = city.mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    hit_m = np.linalg.norm(locations - origins[index_ray], axis=1)
    blocked[index_ray] = hit_m < distance_m[index_ray] - 2 * eps
    return blocked


def line_of_sight(city: City, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray) -> LinkGeometry:
    """Which of the segments from ``tx_xyz_m`` (3,) to ``rx_xyz_m`` (n, 3) the city blocks."""
    tx_xyz_m = np.asarray(tx_xyz_m, dtype=float)
    rx_xyz_m = np.asarray(rx_xyz_m, dtype=float)
    distance_m = np.linalg.norm(rx_xyz_m - tx_xyz_m, axis=1)
    if np.any(distance_m <= 0):
        raise InputError("a receiver coincides with a transmitter; the free-space loss is undefined there")
    blocked = segments_blocked(city, np.broadcast_to(tx_xyz_m, rx_xyz_m.shape), rx_xyz_m)
    return LinkGeometry(tx_xyz_m, rx_xyz_m, distance_m, blocked)


@dataclass(frozen=True)
class GroundBounce:
    """The specular bounce off the ground of the links from one transmitter.

    reached : (n,) bool, a bounce point on a ground face with both segments clear;
    point_m : (n, 3) bounce points [m]; length_m : (n,) path length [m];
    theta_rad : (n,) angle of incidence from the ground's normal; coefficient : (n,) complex
    TM reflection coefficient (vertical polarisation) of the ground face's material.
    """

    reached: np.ndarray
    point_m: np.ndarray
    length_m: np.ndarray
    theta_rad: np.ndarray
    coefficient: np.ndarray


def ground_bounce(city: City, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray, frequency_hz: float) -> GroundBounce:
    """Exact image of the transmitter in the ground plane under it.

    The ground is taken level at the elevation under the transmitter; a bounce counts where
    the ground face under the bounce point is at that level (flat ground and flat patches of
    terrain), with the material of that face: a half-space, or an ITU-R P.2040 slab when the
    material has a thickness.
    """
    from .reflection import fresnel_half_space, slab_coefficients

    tx_xyz_m, rx_xyz_m = np.asarray(tx_xyz_m, dtype=float), np.asarray(rx_xyz_m, dtype=float)
    n = len(rx_xyz_m)
    ground_faces = np.flatnonzero(city.face_building < 0)
    empty = GroundBounce(np.zeros(n, bool), np.full((n, 3), np.nan), np.full(n, np.nan), np.full(n, np.nan),
                         np.zeros(n, complex))
    if len(ground_faces) == 0:
        return empty
    ground = city.mesh.submesh([ground_faces], append=True, repair=False)
    zg = surface_elevation_m(ground, tx_xyz_m[None, :2])[0]
    if not np.isfinite(zg) or tx_xyz_m[2] <= zg:
        return empty
    image = np.array([tx_xyz_m[0], tx_xyz_m[1], 2 * zg - tx_xyz_m[2]])
    above = rx_xyz_m[:, 2] > zg
    t = (zg - image[2]) / np.where(above, rx_xyz_m[:, 2] - image[2], 1.0)
    point = image + t[:, None] * (rx_xyz_m - image)
    point[:, 2] = zg
    # the ground face under each bounce point, and whether it is level with zg
    top = float(ground.bounds[1, 2]) + 10.0
    origins = np.column_stack([point[:, :2], np.full(n, top)])
    locations, index_ray, index_tri = ground.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (n, 1)),
                                                                     multiple_hits=False)
    on_ground = np.zeros(n, dtype=bool)
    face = np.full(n, -1)
    level = np.abs(locations[:, 2] - zg) < 1e-3
    on_ground[index_ray[level]] = True
    face[index_ray[level]] = ground_faces[index_tri[level]]
    length = np.linalg.norm(rx_xyz_m - image, axis=1)
    cos_theta = np.clip((tx_xyz_m[2] - zg + rx_xyz_m[:, 2] - zg) / length, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    coefficient = np.zeros(n, dtype=complex)
    for material_index in np.unique(city.face_material[face[on_ground]]) if on_ground.any() else []:
        material = city.material(city.materials[material_index])
        pick = on_ground & (city.face_material[np.maximum(face, 0)] == material_index)
        eta = material.complex_relative_permittivity(frequency_hz)
        if material.thickness_m:
            (_, r_tm), _ = slab_coefficients(eta, theta[pick], material.thickness_m, frequency_hz)
        else:
            _, r_tm = fresnel_half_space(eta, theta[pick])
        coefficient[pick] = r_tm
    candidates = np.flatnonzero(on_ground & above)
    clear = np.zeros(n, dtype=bool)
    if len(candidates):
        first = segments_blocked(city, np.broadcast_to(tx_xyz_m, (len(candidates), 3)), point[candidates])
        second = segments_blocked(city, point[candidates], rx_xyz_m[candidates])
        clear[candidates] = ~first & ~second
    return GroundBounce(clear, point, length, theta, np.where(clear, coefficient, 0.0))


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
    num_blocked, num_bounces = [], []
    for index in tqdm(range(scenario.num_tx), desc="tracing", unit="tx", disable=None if progress is None else not progress):
        tx = scenario.tx[index]
        links = line_of_sight(city, tx_xyz[index], rx_xyz)
        k = 2.0 * np.pi / wavelength_m(radio.frequency_hz)
        # complex amplitudes relative to isotropic antennas at 1 m: e^{-jkd} / d [1/m]
        los = np.where(links.blocked, 0.0, np.exp(-1j * k * links.distance_m) / links.distance_m)
        amplitudes = [los]
        if scenario.tracer.ground_reflection:
            bounce = ground_bounce(city, tx_xyz[index], rx_xyz, radio.frequency_hz)
            length = np.where(bounce.reached, bounce.length_m, 1.0)
            amplitudes.append(np.where(bounce.reached, bounce.coefficient * np.exp(-1j * k * length) / length, 0.0))
            num_bounces.append(int(bounce.reached.sum()))
        if scenario.tracer.combine == "coherent":
            gain = np.abs(sum(amplitudes)) ** 2
        else:
            gain = sum(np.abs(a) ** 2 for a in amplitudes)
        gain = gain * (wavelength_m(radio.frequency_hz) / (4.0 * np.pi)) ** 2  # Friis
        with np.errstate(divide="ignore"):
            power_dbm = tx.power_dbm + 10.0 * np.log10(gain)
        rx_power_dbm[index] = power_dbm.reshape(grid.ny, grid.nx)
        num_blocked.append(int(links.blocked.sum()))

    z_m = rx_z.reshape(grid.ny, grid.nx)
    if np.ptp(z_m) < 1e-9:
        z_m = np.float64(z_m.flat[0])
    meta = {
        "source": "raytrace",
        "tracer": {"version": TRACER_VERSION, "ray_engine": ray_engine_name(),
                   "mechanisms": ["los", "ground"] if scenario.tracer.ground_reflection else ["los"],
                   "combine": scenario.tracer.combine, "polarization": "V (TM at the ground)"},
        "scenario": scenario.to_dict(),
        "city": {"name": city.name, "num_faces": city.num_faces, "num_buildings": city.num_buildings},
        "crs": city.crs,
        "origin": None if city.origin is None else list(city.origin),
        "links_blocked": dict(zip([t.name for t in scenario.tx], num_blocked)),
        **({"ground_bounces": dict(zip([t.name for t in scenario.tx], num_bounces))} if num_bounces else {}),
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

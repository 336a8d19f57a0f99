"""Trace what InSite traced: a City and a Scenario built from a Wireless InSite project folder.

From the project's ``.setup``: the active geometry features (``.ter`` terrain and ``.city``
files, with their dielectric layers as materials), the carrier frequency and bandwidth, the
maximum number of reflections, and the antenna definitions. From its ``.txrx``: every active
transmitter point with its power and antenna, and the receiver grid (origin, side1, side2,
spacing, noise figure, antenna). Heights given against ``terrain`` stay heights above the ground;
other references are turned into heights above the City's ground under the point.

A receiver set of points or a route is traced as points (a points ChannelMap, which the
planner refuses but compare-channels compares). What sinroute cannot reproduce is refused or
reported: antenna types other than isotropic and half-wave dipole are refused, and
transmission and diffuse scattering requested in the ``.setup`` are listed in the returned notes.
Wedge diffraction is traced when the ``.setup`` asks for it (``max_wedge_diffractions`` >= 1),
with one diffraction and at most one reflection per diffracted path, which the notes say; a
``.setup`` that does not give the key traces none, and says so. The numbers of
the .setup and .txrx are checked as :mod:`raytrace.insite` checks them; a value the project does
not give (bandwidth, noise figure, transmit power, max_reflections) takes a default that the
notes state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from infra.errors import InputError, NotSupportedError
from maps.city import City, drop_duplicate_faces
from maps.insite import Block, is_number, parse_keyword_file
from maps.sources import city_from_sources

from .insite import (
    COORDINATE_LIMIT_M,
    MAX_INSITE_REFLECTIONS,
    keyword_entry,
    keyword_number,
    read_setup,
    read_txrx,
)
from .scenario import (
    MAX_REFLECTIONS_SUPPORTED,
    Grid,
    Radio,
    RxPoint,
    Scenario,
    TracerSettings,
    Transmitter,
)

#: Largest grid side traced [points], as a scenario's grid.nx and grid.ny allow.
GRID_POINTS_MAX = 4096

# InSite antenna ``type`` -> sinroute pattern
ANTENNA_TYPES = {"isotropic": "isotropic", "halfwavedipole": "dipole", "half_wave_dipole": "dipole",
                 "dipole": "dipole", "shortdipole": "dipole"}
POLARIZATIONS = {"vertical": "V", "horizontal": "H", "v": "V", "h": "H"}


def _one(folder: Path, pattern: str) -> Path:
    found = sorted(folder.rglob(pattern))
    if not found:
        raise InputError(f"no {pattern} file in the project", source=str(folder))
    if len(found) > 1:
        names = ", ".join(str(p.relative_to(folder)) for p in found)
        raise InputError(f"more than one {pattern} file ({names}); give the folder of one project", source=str(folder))
    return found[0]


def _features(setup: Path, top: Block) -> tuple[list[str], list[str]]:
    """(files, notes): the active terrain/city/object features of a .setup."""
    files, notes = [], []
    for block in _walk(top):
        if block.tag != "feature":
            continue
        flags = block.flags()
        filename = block.value("filename")
        if filename is None:
            continue
        path = (setup.parent / filename.replace("\\", "/")).resolve()
        if "inactive" in flags:
            notes.append(f"feature {filename} is inactive in the .setup and left out")
            continue
        if not path.is_file():
            raise InputError(f"the .setup names the feature {filename!r}, which does not exist", source=str(setup))
        if path.suffix.lower() not in (".city", ".ter", ".object"):
            raise NotSupportedError(f"feature {filename!r}: only .city, .ter and .object geometry is read "
                                    f"(foliage is not)")
        files.append(str(path))
    if not files:
        raise InputError("the .setup has no active .city, .ter or .object feature", source=str(setup))
    return files, notes


def _walk(block: Block):
    for child in block.children:
        yield child
        yield from _walk(child)


def _txrx_of(setup: Path, top: Block) -> Path | None:
    """The .txrx file the .setup names in its ``txrx_sets`` block, if it names one."""
    for block in _walk(top):
        if block.tag == "txrx_sets" and block.value("filename"):
            path = (setup.parent / block.value("filename").replace("\\", "/")).resolve()
            if not path.is_file():
                raise InputError(f"the .setup names the txrx file {block.value('filename')!r}, which does not exist",
                                 source=str(setup))
            return path
    return None


def _boundary(setup: Path, top: Block) -> np.ndarray | None:
    """(n, 2) x-y polygon [m] of the study area's ``boundary`` block, if the .setup has one."""
    for block in _walk(top):
        if block.tag == "boundary":
            points = []
            for number, text in block.lines:
                row = text.split()
                if len(row) != 3 or not is_number(row[0]):
                    continue  # a keyword line (zmin, zmax, nVertices)
                points.append([keyword_number(v, number, setup, "boundary", -COORDINATE_LIMIT_M, COORDINATE_LIMIT_M,
                                              f"a vertex 'x y z' within +-{COORDINATE_LIMIT_M:g} m")
                               for v in row[:2]])
            if len(points) >= 3:
                return np.asarray(points)
    return None


def _antenna_number(block: Block, path: Path) -> int | None:
    """The ``antenna`` id of an antenna or pattern block (a whole number >= 0), None if absent."""
    found = keyword_entry(block, "antenna")
    if found is None:
        return None
    return int(keyword_number(found[1], found[0], path, "antenna", 0, np.inf, "a whole number >= 0", whole=True))


def _antennas(setup: Path, top: Block) -> dict[int, tuple[str, str]]:
    """antenna id -> (sinroute pattern or None, polarisation or None, InSite type, line) of the
    .setup's antenna definitions; None where sinroute has no counterpart."""
    out = {}
    for block in _walk(top):
        number = _antenna_number(block, setup) if block.tag == "antenna" else None
        if number is None:
            continue
        kind = (block.value("type") or "").strip()
        pattern = ANTENNA_TYPES.get(kind.lower().replace(" ", "").replace("-", ""))
        polarization = POLARIZATIONS.get((block.value("polarization") or "vertical").strip().lower())
        out[number] = (pattern, polarization, kind, block.line)
    return out


def _antenna_of(role: Block | None, antennas: dict, txrx: Path, setup: Path, what: str) -> tuple[str, str]:
    pattern_block = (role.find_all("pattern") or [None])[0] if role is not None else None
    number = _antenna_number(pattern_block, txrx) if pattern_block is not None else None
    if number is None:
        return "isotropic", "V"
    if number not in antennas:
        raise InputError(f"{what} uses antenna {number}, which the .setup does not define", source=str(txrx))
    pattern, polarization, kind, line = antennas[number]
    if pattern is None:
        raise NotSupportedError(f"{setup}: line {line}: antenna {number} of type {kind!r} is not modelled; "
                                f"sinroute traces {', '.join(sorted(set(ANTENNA_TYPES)))} antennas")
    if polarization is None:
        raise NotSupportedError(f"{setup}: line {line}: antenna {number}: only vertical or horizontal polarisation")
    rotation = []
    for key in ("rotation_x", "rotation_y", "rotation_z"):
        found = keyword_entry(pattern_block, key)
        rotation.append(0.0 if found is None else keyword_number(found[1], found[0], txrx, key, -360.0, 360.0,
                                                                 "an angle from -360 to 360 degrees"))
    if pattern != "isotropic" and any(abs(r) > 1e-9 for r in rotation):
        raise NotSupportedError(f"{txrx}: {what}: rotated {pattern} antennas are not read yet (rotation {rotation})")
    return pattern, polarization


def load_insite_project(folder: str | Path, *, rx_set: int | None = None, max_reflections: int | None = None,
                        rays_per_tx: int | None = None,
                        max_diffractions: int | None = None) -> tuple[City, Scenario, dict]:
    """City, Scenario and notes of the InSite project in ``folder`` (see the module docstring);
    ``max_reflections`` and ``max_diffractions`` (0 or 1) replace the .setup's."""
    from .tracer import ground_elevation_m

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", source=str(folder))
    setup_path = _one(folder, "*.setup")
    setup_top = parse_keyword_file(setup_path)
    txrx_path = _txrx_of(setup_path, setup_top) or _one(folder, "*.txrx")
    setup = read_setup(setup_path)
    files, notes = _features(setup_path, setup_top)
    city = city_from_sources(files)
    if city.crs is None:  # the features' references are at 0, 0: the project's own place, if it has one
        from dataclasses import replace as _replace

        from .insite import export_place

        place = export_place(folder, setup_path)
        if place:
            city = _replace(city, crs=place["crs"], origin=tuple(place["origin"]))
            notes.append(f"placed on Earth by the {place['place_from']}")
    city, dropped = drop_duplicate_faces(city)
    if dropped:
        notes.append(f"{dropped} triangles repeat another feature's (the same wall in two files); the first "
                     f"file's copy and material are kept")
    boundary = _boundary(setup_path, setup_top)
    if boundary is not None:
        from maps.city import clip_city

        before = city.num_faces
        city = clip_city(city, boundary)
        notes.append(f"geometry clipped to the study area's boundary, as InSite traces it "
                     f"({before} triangles -> {city.num_faces})")
    antennas = _antennas(setup_path, setup_top)

    asked_diffractions = None
    for number, text in (line for b in _walk(setup_top) for line in b.lines):
        parts = text.split()
        if parts and parts[0] == "max_transmissions" and len(parts) > 1 and parts[1] not in ("0", "0.0"):
            notes.append(f"the .setup asks for {parts[1]} transmissions; sinroute does not trace transmission")
        if parts and parts[0] == "max_wedge_diffractions" and len(parts) > 1:
            asked_diffractions = int(keyword_number(parts[1], number, setup_path, "max_wedge_diffractions", 0,
                                                    MAX_INSITE_REFLECTIONS, f"a whole number from 0 to "
                                                    f"{MAX_INSITE_REFLECTIONS}", whole=True))
    for block in _walk(setup_top):
        if block.tag == "diffuse_scattering" and (block.value("enabled") or "").strip() == "yes":
            notes.append("the .setup enables diffuse scattering; sinroute does not trace it")

    sets = read_txrx(txrx_path)  # checks every number, so the project_ids below are whole numbers
    blocks = {int(b.value("project_id")): b for b in parse_keyword_file(txrx_path).children
              if b.value("project_id") is not None}
    tx_list = []
    for set_id, info in sorted(sets.items()):
        block = blocks[set_id]
        if not info.active or not info.transmitter:
            continue
        pattern, polarization = _antenna_of((block.find_all("transmitter") or [None])[0], antennas, txrx_path,
                                            setup_path, f"set {set_id} ({info.name})")
        power_dbm = info.tx_power_dbm
        if power_dbm is None:
            power_dbm = 0.0
            notes.append(f"set {set_id} ({info.name}) gives no transmit power; using {power_dbm:g} dBm")
        ground = ground_elevation_m(city, info.vertices_m[:, :2])
        for k, (x, y, z) in enumerate(info.vertices_m):
            height = z if info.terrain_relative else z - ground[k]
            if height <= 0:
                raise InputError(f"set {set_id} ({info.name}) point {k + 1} is {height:.2f} m above the ground; "
                                 f"transmitters must be above it", source=str(txrx_path))
            name = info.name if len(info.vertices_m) == 1 else f"{info.name}_{k + 1}"
            tx_list.append(Transmitter(name.replace(" ", "_"), float(x), float(y), float(height),
                                       power_dbm, antenna=pattern, polarization=polarization))
    if not tx_list:
        raise InputError("no active transmitter set", source=str(txrx_path))

    receivers = {s: i for s, i in sets.items() if i.active and i.receiver}
    if rx_set is None:
        if not receivers:
            raise InputError("no active receiver set", source=str(txrx_path))
        grids = [s for s, i in receivers.items() if i.grid_shape is not None]
        # the largest grid, else the receiver set with the most points
        rx_set = (max(grids, key=lambda s: np.prod(receivers[s].grid_shape)) if grids
                  else max(receivers, key=lambda s: len(receivers[s].vertices_m)))
    if rx_set not in receivers:
        raise InputError(f"no active receiver set {rx_set}; receiver sets: {sorted(receivers)}", key="--rx-set")
    rx = receivers[rx_set]
    rx_pattern, rx_polarization = _antenna_of((blocks[rx_set].find_all("receiver") or [None])[0], antennas,
                                              txrx_path, setup_path, f"set {rx_set} ({rx.name})")
    points = ()
    if rx.grid_shape is not None:
        nx, ny = rx.grid_shape
        if max(nx, ny) > GRID_POINTS_MAX:
            raise InputError(f"line {blocks[rx_set].line}: grid {rx.name!r} has {nx} x {ny} points (side1 {rx.side1_m:g}, "
                             f"side2 {rx.side2_m:g}, spacing {rx.spacing_m:g} m); sinroute traces grids of up to "
                             f"{GRID_POINTS_MAX} points a side", source=str(txrx_path))
        x0, y0, z0 = rx.vertices_m[0]
        altitude = z0 if rx.terrain_relative else z0 - float(ground_elevation_m(city, [[x0, y0]])[0])
        grid = Grid(x0_m=float(x0), y0_m=float(y0), nx=nx, ny=ny, cell_m=float(rx.spacing_m),
                    altitude_m=float(altitude), antenna=rx_pattern, polarization=rx_polarization)
    else:  # points or a route: every vertex is a receiver
        if len(rx.vertices_m) == 0:
            raise InputError(f"receiver set {rx_set} ({rx.name}) has no points", source=str(txrx_path))
        ground = ground_elevation_m(city, rx.vertices_m[:, :2])
        heights = rx.vertices_m[:, 2] if rx.terrain_relative else rx.vertices_m[:, 2] - ground
        if np.any(heights <= 0):
            raise InputError(f"receiver set {rx_set} ({rx.name}) has points at or below the ground", source=str(txrx_path))
        points = tuple(RxPoint(float(x), float(y), float(h)) for (x, y, _), h in zip(rx.vertices_m, heights))
        grid = Grid(antenna=rx_pattern, polarization=rx_polarization)
        notes.append(f"receiver set {rx_set} ({rx.name}) is a {rx.kind} set: its {len(points)} points are traced as points")

    if setup["frequency_hz"] is None:
        raise InputError("no CarrierFrequency in the .setup", source=str(setup_path))
    bandwidth = setup["bandwidth_hz"]
    if bandwidth is None:
        bandwidth = Radio().bandwidth_hz
        if bandwidth > setup["frequency_hz"]:
            raise InputError(f"no bandwidth in the .setup, and the default {bandwidth:g} Hz exceeds the carrier "
                             f"{setup['frequency_hz']:g} Hz: give the Waveform a bandwidth", source=str(setup_path))
        notes.append(f"the .setup gives no bandwidth; using {bandwidth:g} Hz")
    noise_figure = rx.noise_figure_db
    if noise_figure is None:
        noise_figure = 0.0
        notes.append(f"receiver set {rx_set} ({rx.name}) gives no NoiseFigure; using {noise_figure:g} dB")
    radio = Radio(frequency_hz=setup["frequency_hz"], bandwidth_hz=bandwidth, noise_figure_db=noise_figure)
    depth = max_reflections if max_reflections is not None else setup.get("max_reflections")
    if depth is None:
        depth = TracerSettings().max_reflections
        notes.append(f"the .setup gives no max_reflections; using {depth}")
    if depth > MAX_REFLECTIONS_SUPPORTED:
        raise NotSupportedError(f"{setup_path}: max_reflections {depth}: sinroute traces up to "
                                f"{MAX_REFLECTIONS_SUPPORTED}; pass --max-reflections to trace fewer")
    if max_diffractions is not None and max_diffractions not in (0, 1):
        raise InputError(f"must be 0 or 1, got {max_diffractions!r}", key="max_diffractions")
    diffractions = max_diffractions if max_diffractions is not None else asked_diffractions
    if diffractions is None:
        diffractions = 0
        notes.append("the .setup gives no max_wedge_diffractions; sinroute traces no diffraction")
    elif diffractions >= 1:
        if diffractions > 1:
            notes.append(f"the .setup asks for {diffractions} wedge diffractions per path; sinroute traces one")
        notes.append("diffraction traced: one edge per path, alone or with one reflection before or after it "
                     "(D, R-D, D-R); paths with a diffraction and more reflections are not traced")
    tracer = TracerSettings(max_reflections=int(depth), diffraction=diffractions >= 1,
                            max_diffractions=min(int(diffractions), 1),
                            **({"rays_per_tx": rays_per_tx} if rays_per_tx else {}))
    scenario = Scenario(radio=radio, grid=grid, tx=tuple(tx_list), tracer=tracer, rx=points)
    info = {"project": str(folder), "setup": str(setup_path), "txrx": str(txrx_path), "features": files,
            "rx_set": rx_set, "notes": notes}
    return city, scenario, info

"""A scenario for any city: a flight grid over its built area and sites placed as operators place them.

It reads a :class:`~maps.city.City` and writes a :class:`~raytrace.scenario.Scenario`
(docs/DESIGN.md: site placement sits beside the Scenario; ``maps`` gives the heights and the CRS).

The flight grid
---------------
The grid covers the area: by default the bounding box of the city's building footprints, or a
box or polygon the user gives (in the city's projected CRS when it has one, else in its local
frame [m]). Cells of ``cell_m`` [m] (the paper's 50 m by default) tile that box, and the flight
grid has one layer per altitude of the band (30 to 120 m above the ground every 15 m by
default: from clear of most roofs up to the 120 m ceiling of open-category drones).

Sites placed as operators place them (``auto``)
-----------------------------------------------
3GPP TR 38.901 (V16.1, clause 7.8, Table 7.8-1) lays macro sites on a hexagonal grid and gives
each three sectors; its two urban deployments are the presets:

====== ================== ================= ==================================
preset inter-site distance antenna height   used as
====== ================== ================= ==================================
uma    500 m              25 m              urban macro (rooftop sites)
umi    200 m              10 m              urban micro (street sites, denser)
====== ================== ================= ==================================

Each site of the lattice (its origin and rotation drawn from ``seed``, so that a placement is
reproducible and several seeds give several networks) is snapped to the tallest building whose
footprint comes within a quarter of the inter-site distance of the lattice point, as operators
put macro antennas on high roofs: the antennas stand ``mast_m`` above that roof, at the roof's
highest point. A lattice point with no building in reach gets a mast of the preset's antenna
height on the ground. Every site has three TR 38.901 sectors (boresights 30, 150 and 270 deg,
the pattern of :mod:`raytrace.antennas`), tilted down by ``downtilt_deg`` (TR 38.901's
calibration tilts 12 deg below the horizon), and the site's power (``site_power_dbm``, 35 dBm,
TR 38.901's calibration power at 30 GHz) split evenly between them. Sites are laid over the area
and half an inter-site distance around it, so that its edges are served from both sides.

Sites from a list
-----------------
A CSV in OpenCelliD's column layout (``radio,mcc,net,area,cell,unit,lon,lat,range,samples,
changeable,created,updated,averageSignal``; a header row is optional): the sites are the distinct
positions, each with three sectors, snapped to a roof at its own position as above. GeoJSON
points (RFC 7946, lon/lat) with optional properties ``height_m`` (above the ground), ``azimuth_deg``
(clockwise from north, as GIS tools give it: one sector pointing there instead of three),
``tilt_deg`` (down from the horizon) and ``power_dbm`` (the site's power). Both are projected with
pyproj into the city's frame, which needs a city that knows where it lies. A row or feature that
cannot be read is refused with its line or index named.

Every transmitter must stand in the open: one inside a building or under the ground is refused
with the site named (:func:`raytrace.tracer.check_transmitters_outside`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from infra.errors import InputError, is_finite_number, short_repr
from infra.fileio import read_bytes
from maps.city import City

from .scenario import SECTOR_AZIMUTHS_DEG, UAV_BAND_ALTITUDES_M, Grid, Scenario, Transmitter

#: The TR 38.901 urban deployments: inter-site distance [m] and antenna height above the ground [m].
LAYOUTS = {"uma": {"isd_m": 500.0, "height_m": 25.0}, "umi": {"isd_m": 200.0, "height_m": 10.0}}
#: TR 38.901's calibration: the antennas' downtilt below the horizon [deg] and a site's power at 30 GHz [dBm].
DEFAULT_DOWNTILT_DEG = 12.0
DEFAULT_SITE_POWER_DBM = 35.0
#: Height of a rooftop mast above the roof [m].
DEFAULT_MAST_M = 3.0
#: Most sites of one scenario (each has up to three sectors, each a transmitter to trace).
MAX_SITES = 2000
#: Most cells of one layer of the grid a scenario gets.
MAX_GRID_CELLS = 1_000_000
#: OpenCelliD's columns, in its order.
OPENCELLID_COLUMNS = ("radio", "mcc", "net", "area", "cell", "unit", "lon", "lat", "range", "samples",
                      "changeable", "created", "updated", "averageSignal")


@dataclass(frozen=True)
class Site:
    """A site: where it stands [m] (local frame), its antennas' height above the ground [m],
    what it stands on (``roof`` of a building or the ``ground``), its power [dBm], and its sectors'
    boresights [deg, counter-clockwise from +x] and downtilt [deg]."""

    name: str
    x_m: float
    y_m: float
    height_m: float
    on: str
    power_dbm: float
    azimuths_deg: tuple[float, ...]
    downtilt_deg: float

    def transmitters(self) -> list[Transmitter]:
        """The site's sectors, TR 38.901 patterns, the power split evenly between them."""
        split_db = 10.0 * math.log10(len(self.azimuths_deg))
        return [Transmitter(f"{self.name}_{int(round(a)) % 360}" if len(self.azimuths_deg) > 1 else self.name,
                            self.x_m, self.y_m, self.height_m, self.power_dbm - split_db, antenna="tr38901",
                            azimuth_deg=float(a), downtilt_deg=self.downtilt_deg)
                for a in self.azimuths_deg]


# ---- the city's buildings --------------------------------------------------------------------


@dataclass(frozen=True)
class Roofs:
    """Per building: the (x, y) of its highest point [m], its footprint's bounding box
    (x0, y0, x1, y1) [m], and its roof's height above the ground [m]."""

    top_xy_m: np.ndarray  # [num_buildings, 2]
    box_m: np.ndarray  # [num_buildings, 4]
    height_m: np.ndarray  # [num_buildings]

    @property
    def num_buildings(self) -> int:
        return len(self.height_m)


def city_roofs(city: City) -> Roofs:
    """The roofs of ``city``'s buildings (:class:`Roofs`), from its faces (``face_building``)."""
    from .tracer import ground_elevation_m

    faces = city.face_building >= 0
    building = city.face_building[faces]
    triangles = city.mesh.triangles[faces]  # [num_faces, 3, 3]
    num = int(building.max()) + 1 if len(building) else 0
    if num == 0:
        return Roofs(np.zeros((0, 2)), np.zeros((0, 4)), np.zeros(0))
    points = triangles.reshape(-1, 3)
    owner = np.repeat(building, 3)
    box = np.full((num, 4), np.nan)
    for column, (reduce, coordinate) in enumerate(((np.fmin, 0), (np.fmin, 1), (np.fmax, 0), (np.fmax, 1))):
        start = np.inf if reduce is np.fmin else -np.inf
        values = np.full(num, start)
        reduce.at(values, owner, points[:, coordinate])
        box[:, column] = values
    top_z = np.full(num, -np.inf)
    np.maximum.at(top_z, owner, points[:, 2])
    # the highest point: the centroid of the building's triangles that reach its top
    centroid = triangles.mean(axis=1)
    at_top = triangles[:, :, 2].max(axis=1) >= top_z[building] - 0.01
    sums = np.zeros((num, 2))
    counts = np.zeros(num)
    np.add.at(sums, building[at_top], centroid[at_top, :2])
    np.add.at(counts, building[at_top], 1.0)
    top_xy = sums / np.maximum(counts, 1.0)[:, None]
    present = np.isfinite(box).all(axis=1) & (counts > 0)
    ground = ground_elevation_m(city, top_xy[present])
    height = np.full(num, np.nan)
    height[present] = top_z[present] - ground
    keep = present & (height > 0)
    return Roofs(top_xy[keep], box[keep], height[keep])


# ---- the area and the grid -------------------------------------------------------------------


@dataclass(frozen=True)
class Area:
    """Where the flight grid lies: a polygon in the city's local frame [m] ((n, 2), closed or
    not) and what it came from."""

    polygon_m: np.ndarray
    source: str

    @property
    def box_m(self) -> tuple[float, float, float, float]:
        x, y = self.polygon_m[:, 0], self.polygon_m[:, 1]
        return float(x.min()), float(y.min()), float(x.max()), float(y.max())

    def contains(self, xy_m: np.ndarray) -> np.ndarray:
        """(n,) bool: which points (n, 2) [m] lie inside the polygon."""
        from matplotlib.path import Path as PolygonPath

        return PolygonPath(self.polygon_m).contains_points(np.atleast_2d(xy_m), radius=1e-9)


def built_area(city: City) -> Area:
    """The bounding box of the city's building footprints."""
    roofs = city_roofs(city)
    if roofs.num_buildings == 0:
        raise InputError(f"the city {city.name!r} has no buildings; give the area of the grid (--area)",
                         key="--area")
    x0, y0 = roofs.box_m[:, 0].min(), roofs.box_m[:, 1].min()
    x1, y1 = roofs.box_m[:, 2].max(), roofs.box_m[:, 3].max()
    return Area(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), "the buildings' footprints")


def area_from_text(text: str, city: City) -> Area:
    """``--area``: ``X0,Y0,X1,Y1`` (a box in the city's projected CRS when it has one, else in
    its local frame [m]) or a GeoJSON file holding a Polygon (lon/lat, RFC 7946)."""
    parts = text.split(",")
    if len(parts) == 4:
        try:
            x0, y0, x1, y1 = (float(v) for v in parts)
        except ValueError:
            x0 = y0 = x1 = y1 = math.nan
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            raise InputError(f"{text!r}: expected X0,Y0,X1,Y1 (finite numbers [m]) or a GeoJSON polygon file",
                             key="--area")
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"{text!r}: the box needs X1 > X0 and Y1 > Y0", key="--area")
        shift = np.asarray(city.origin, dtype=float) if city.crs is not None and city.origin is not None else 0.0
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - shift
        frame = f"in {city.crs}" if city.crs is not None else "in the city's local frame"
        return Area(corners, f"the box {text} [m] {frame}")
    return Area(_polygon_from_geojson(Path(text), city), f"the polygon of {text}")


def _polygon_from_geojson(path: Path, city: City) -> np.ndarray:
    source = str(path)
    try:
        data = json.loads(read_bytes(path, max_bytes=64 * 2 ** 20).decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"not a GeoJSON polygon (not valid JSON: {type(exc).__name__})", source=source) from None
    geometry = data
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        features = data.get("features")
        geometry = features[0].get("geometry") if isinstance(features, list) and features and isinstance(
            features[0], dict) else None
    elif isinstance(data, dict) and data.get("type") == "Feature":
        geometry = data.get("geometry")
    if not (isinstance(geometry, dict) and geometry.get("type") == "Polygon" and isinstance(
            geometry.get("coordinates"), list) and geometry["coordinates"]):
        raise InputError("must hold a Polygon (a geometry, a Feature or the first Feature of a collection)",
                         source=source)
    ring = geometry["coordinates"][0]
    if not (isinstance(ring, list) and len(ring) >= 3 and all(
            isinstance(p, list) and len(p) >= 2 and all(is_finite_number(v) for v in p[:2]) for p in ring)):
        raise InputError("the polygon's outer ring must be at least three [lon, lat] positions of finite numbers",
                         source=source)
    lonlat = np.array([p[:2] for p in ring], dtype=float)
    if np.any(np.abs(lonlat[:, 0]) > 180) or np.any(np.abs(lonlat[:, 1]) > 90):
        raise InputError("positions must be lon -180..180, lat -90..90 [deg] (RFC 7946)", source=source)
    return project_lonlat(lonlat, city, source)


def project_lonlat(lonlat: np.ndarray, city: City, source: str) -> np.ndarray:
    """(n, 2) lon/lat [deg] -> the city's local frame [m] (pyproj); refused for a city without a place."""
    from maps.geo import WGS84, transformer

    if city.crs is None or city.origin is None:
        raise InputError(f"positions in longitude and latitude need a city that knows where it lies; {city.name!r} "
                         f"has no CRS (build it from OSM or GeoJSON, or place it with --origin-lonlat)",
                         source=source)
    east, north = transformer(WGS84, city.crs).transform(lonlat[:, 0], lonlat[:, 1])
    xy = np.column_stack([east, north]) - np.asarray(city.origin, dtype=float)
    if not np.all(np.isfinite(xy)):
        raise InputError(f"some positions lie off the city's projection {city.crs}", source=source)
    return xy


def parse_altitudes(text: str) -> tuple[float, ...]:
    """``--altitudes-m``: ``LOW:HIGH:STEP`` [m] (30:120:15, the band's seven layers) or a list ``30,60,90``."""
    try:
        if ":" in text:
            low, high, step = (float(v) for v in text.split(":"))
            if not (0 < low <= high <= 2e4 and 0 < step and (high - low) / step <= 64):
                raise ValueError
            values = tuple(float(v) for v in np.round(np.arange(low, high + step / 2, step), 6))
        else:
            values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or not all(math.isfinite(v) and 0 < v <= 2e4 for v in values) or any(
            b <= a for a, b in zip(values, values[1:])) or len(values) > 64:
        raise InputError(f"{text!r}: expected LOW:HIGH:STEP or increasing altitudes A,B,C above the ground "
                         f"(> 0 and <= 2e4 m, at most 64 layers)", key="--altitudes-m")
    return values


def grid_over(area: Area, cell_m: float, altitudes_m: tuple[float, ...]) -> Grid:
    """The flight grid of ``cell_m`` cells tiling the area's bounding box, in the given layers."""
    if not (is_finite_number(cell_m) and 0.5 <= cell_m <= 1e4):
        raise InputError(f"must be a cell side from 0.5 to 1e4 m, got {cell_m!r}", key="--cell-m")
    x0, y0, x1, y1 = area.box_m
    nx, ny = max(1, math.ceil((x1 - x0) / cell_m)), max(1, math.ceil((y1 - y0) / cell_m))
    if nx * ny > MAX_GRID_CELLS:
        raise InputError(f"the area {x1 - x0:.0f} x {y1 - y0:.0f} m in cells of {cell_m:g} m makes {nx} x {ny} cells; "
                         f"at most {MAX_GRID_CELLS:,} per layer: choose larger cells", key="--cell-m")
    # centre the cells on the box: the grid overhangs it by less than a cell, equally on both sides
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    first_x, first_y = cx - (nx - 1) * cell_m / 2, cy - (ny - 1) * cell_m / 2
    layers = dict(altitude_m=altitudes_m[0]) if len(altitudes_m) == 1 else dict(altitudes_m=tuple(altitudes_m))
    return Grid(x0_m=round(first_x, 3), y0_m=round(first_y, 3), nx=nx, ny=ny, cell_m=float(cell_m), **layers)


# ---- sites -----------------------------------------------------------------------------------


def hex_lattice(box_m, isd_m: float, seed: int) -> np.ndarray:
    """(n, 2) points [m] of a hexagonal lattice of spacing ``isd_m`` over the box (x0, y0, x1, y1)
    and ``isd_m / 2`` around it; its origin and rotation (0 to 60 deg) drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = box_m
    margin = isd_m / 2
    rotation = rng.uniform(0.0, math.pi / 3)
    offset = rng.uniform(0.0, 1.0, size=2)
    a = np.array([isd_m, 0.0])
    b = np.array([isd_m / 2, isd_m * math.sqrt(3) / 2])
    turn = np.array([[math.cos(rotation), -math.sin(rotation)], [math.sin(rotation), math.cos(rotation)]])
    a, b = turn @ a, turn @ b
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + offset[0] * a + offset[1] * b
    reach = math.hypot(x1 - x0, y1 - y0) / 2 + margin
    count = int(math.ceil(reach / (isd_m * math.sqrt(3) / 2))) + 1  # lattice rows needed to cover the reach
    i, j = np.meshgrid(np.arange(-count, count + 1), np.arange(-count, count + 1))
    points = centre + i.reshape(-1, 1) * a + j.reshape(-1, 1) * b
    inside = (points[:, 0] >= x0 - margin) & (points[:, 0] <= x1 + margin) & \
             (points[:, 1] >= y0 - margin) & (points[:, 1] <= y1 + margin)
    points = points[inside]
    return points[np.lexsort((points[:, 0], points[:, 1]))]


def snap_to_roof(point_m, roofs: Roofs, reach_m: float) -> int | None:
    """The tallest building whose footprint's box comes within ``reach_m`` of ``point_m``, None
    when none does (ties: the nearest)."""
    if roofs.num_buildings == 0:
        return None
    px, py = point_m
    dx = np.maximum.reduce([roofs.box_m[:, 0] - px, np.zeros(roofs.num_buildings), px - roofs.box_m[:, 2]])
    dy = np.maximum.reduce([roofs.box_m[:, 1] - py, np.zeros(roofs.num_buildings), py - roofs.box_m[:, 3]])
    near = np.flatnonzero(np.hypot(dx, dy) <= reach_m)
    if len(near) == 0:
        return None
    distance = np.hypot(*(roofs.top_xy_m[near] - np.asarray(point_m)).T)
    return int(near[np.lexsort((distance, -roofs.height_m[near]))[0]])


def _sited(name: str, point_m, roofs: Roofs, reach_m: float, ground_height_m: float, mast_m: float,
           power_dbm: float, azimuths_deg, downtilt_deg: float, height_m: float | None = None) -> Site:
    """A site near ``point_m``: on the tallest roof in reach (``mast_m`` above it), else on the
    ground at ``ground_height_m``; ``height_m`` (a list's own height) overrides both."""
    building = snap_to_roof(point_m, roofs, reach_m) if height_m is None else None
    if building is not None:
        x, y = roofs.top_xy_m[building]
        return Site(name, round(float(x), 3), round(float(y), 3), round(float(roofs.height_m[building] + mast_m), 3),
                    "roof", float(power_dbm), tuple(azimuths_deg), float(downtilt_deg))
    return Site(name, round(float(point_m[0]), 3), round(float(point_m[1]), 3),
                float(ground_height_m if height_m is None else height_m), "ground" if height_m is None else "given",
                float(power_dbm), tuple(azimuths_deg), float(downtilt_deg))


def auto_sites(city: City, area: Area, *, layout: str = "uma", isd_m: float | None = None, seed: int = 0,
               downtilt_deg: float = DEFAULT_DOWNTILT_DEG, site_power_dbm: float = DEFAULT_SITE_POWER_DBM,
               mast_m: float = DEFAULT_MAST_M) -> list[Site]:
    """Sites on a hexagonal lattice over ``area``, each snapped to the tallest roof in reach (see
    the module docstring)."""
    if layout not in LAYOUTS:
        raise InputError(f"must be one of {', '.join(LAYOUTS)}, got {layout!r}", key="--layout")
    preset = LAYOUTS[layout]
    isd = preset["isd_m"] if isd_m is None else isd_m
    if not (is_finite_number(isd) and 10.0 <= isd <= 1e5):
        raise InputError(f"must be an inter-site distance from 10 to 1e5 m, got {isd!r}", key="--isd-m")
    points = hex_lattice(area.box_m, isd, seed)
    if len(points) > MAX_SITES:
        raise InputError(f"{len(points)} sites at {isd:g} m over this area; at most {MAX_SITES}: give a larger "
                         f"--isd-m or a smaller --area", key="--isd-m")
    roofs = city_roofs(city)
    return [_sited(f"s{k + 1}", p, roofs, isd / 4, preset["height_m"], mast_m, site_power_dbm, SECTOR_AZIMUTHS_DEG,
                   downtilt_deg) for k, p in enumerate(points)]


def sites_from_file(path: str | Path, city: City, *, layout: str = "uma",
                    downtilt_deg: float = DEFAULT_DOWNTILT_DEG, site_power_dbm: float = DEFAULT_SITE_POWER_DBM,
                    mast_m: float = DEFAULT_MAST_M) -> list[Site]:
    """The sites of an OpenCelliD CSV or a GeoJSON file of points (see the module docstring)."""
    path = Path(path)
    source = str(path)
    if layout not in LAYOUTS:
        raise InputError(f"must be one of {', '.join(LAYOUTS)}, got {layout!r}", key="--layout")
    raw = read_bytes(path, max_bytes=256 * 2 ** 20)
    text = raw.decode("utf-8-sig") if _is_utf8(raw) else raw.decode("latin-1")
    rows = _geojson_sites(text, source) if path.suffix.lower() in (".geojson", ".json") else _csv_sites(text, source)
    if not rows:
        raise InputError("holds no site", source=source)
    if len(rows) > MAX_SITES:
        raise InputError(f"holds {len(rows)} sites; at most {MAX_SITES}", source=source)
    xy = project_lonlat(np.array([[r["lon"], r["lat"]] for r in rows]), city, source)
    roofs = city_roofs(city)
    height = LAYOUTS[layout]["height_m"]
    sites = []
    for row, point in zip(rows, xy):
        azimuths = SECTOR_AZIMUTHS_DEG if row.get("azimuth_deg") is None else ((90.0 - row["azimuth_deg"]) % 360.0,)
        sites.append(_sited(row["name"], point, roofs, 15.0, height, mast_m, row.get("power_dbm", site_power_dbm),
                            azimuths, row.get("tilt_deg", downtilt_deg), row.get("height_m")))
    return sites


def _is_utf8(raw: bytes) -> bool:
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _csv_sites(text: str, source: str) -> list[dict]:
    """The distinct positions of an OpenCelliD CSV (CRLF and Latin-1 welcome), with the cells at each."""
    sites, seen = [], {}
    reader = csv.reader(io.StringIO(text))
    for number, row in enumerate(reader, start=1):
        if not row or all(not cell.strip() for cell in row) or row[0].lstrip().startswith("#"):
            continue
        if number == 1 and [c.strip().lower() for c in row[:8]] == [c.lower() for c in OPENCELLID_COLUMNS[:8]]:
            continue  # the header
        if len(row) < 8:
            raise InputError(f"line {number}: expected OpenCelliD's columns ({','.join(OPENCELLID_COLUMNS[:8])},...), "
                             f"got {len(row)} fields", source=source)
        try:
            lon, lat = float(row[6]), float(row[7])
        except ValueError:
            lon = lat = math.nan
        if not (math.isfinite(lon) and math.isfinite(lat) and -180 <= lon <= 180 and -90 <= lat <= 90):
            raise InputError(f"line {number}: lon, lat must be degrees (lon -180..180, lat -90..90), got "
                             f"{short_repr(row[6])}, {short_repr(row[7])}", source=source)
        key = (round(lon, 6), round(lat, 6))  # cells of one site share its position
        if key not in seen:
            seen[key] = len(sites)
            sites.append({"name": f"s{len(sites) + 1}", "lon": lon, "lat": lat, "cells": 0,
                          "radio": row[0].strip()})
        sites[seen[key]]["cells"] += 1
    return sites


def _geojson_sites(text: str, source: str) -> list[dict]:
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise InputError(f"not valid JSON ({type(exc).__name__})", source=source) from None
    features = data.get("features") if isinstance(data, dict) and data.get("type") == "FeatureCollection" else None
    if not isinstance(features, list):
        raise InputError("not a GeoJSON FeatureCollection of points", source=source)
    sites = []
    ranges = {"height_m": (0.5, 1000.0), "azimuth_deg": (-360.0, 360.0), "tilt_deg": (-90.0, 90.0),
              "power_dbm": (-100.0, 100.0)}
    for index, feature in enumerate(features):
        where = f"feature {index}"
        geometry = feature.get("geometry") if isinstance(feature, dict) else None
        if not (isinstance(geometry, dict) and geometry.get("type") == "Point"):
            raise InputError(f"{where}: must be a Feature with a Point geometry", source=source)
        position = geometry.get("coordinates")
        if not (isinstance(position, list) and len(position) >= 2 and all(is_finite_number(v) for v in position[:2])
                and abs(position[0]) <= 180 and abs(position[1]) <= 90):
            raise InputError(f"{where}: coordinates must be [lon, lat] in degrees, got {short_repr(position)}",
                             source=source)
        properties = feature.get("properties") or {}
        if not isinstance(properties, dict):
            raise InputError(f"{where}: properties must be an object or null", source=source)
        site = {"name": properties.get("name") or f"s{index + 1}", "lon": float(position[0]), "lat": float(position[1])}
        if not (isinstance(site["name"], str) and site["name"].isprintable() and not any(c.isspace() for c in site["name"])
                and len(site["name"]) <= 90):
            raise InputError(f"{where}: name must be printable, without spaces, up to 90 characters, got "
                             f"{short_repr(site['name'])}", source=source)
        for key, (low, high) in ranges.items():
            value = properties.get(key)
            if value is None:
                continue
            if not (is_finite_number(value) and low <= value <= high):
                raise InputError(f"{where}: {key} must be a number from {low:g} to {high:g}, got {short_repr(value)}",
                                 source=source)
            site[key] = float(value)
        sites.append(site)
    names = [s["name"] for s in sites]
    if len(set(names)) != len(names):
        raise InputError(f"site names must be distinct; {sorted(n for n in set(names) if names.count(n) > 1)[0]!r} "
                         f"appears twice", source=source)
    return sites


def check_sites_outside(city: City, sites: list[Site]) -> None:
    """Refuse a site inside a building or under the ground, naming it."""
    from .tracer import check_transmitters_outside, ground_elevation_m

    if not sites:
        return
    xy = np.array([[s.x_m, s.y_m] for s in sites])
    ground = ground_elevation_m(city, xy)
    scenario = Scenario(tx=tuple(Transmitter(s.name, s.x_m, s.y_m, s.height_m) for s in sites))
    try:
        check_transmitters_outside(city, scenario, np.column_stack([xy, ground + [s.height_m for s in sites]]), ground)
    except InputError as exc:
        raise InputError(str(exc).replace("transmitter", "site", 1).split(": ", 1)[-1], key="sites") from None


def city_scenario(city: City, *, sites: str = "auto", layout: str = "uma", isd_m: float | None = None,
                  area: str | None = None, cell_m: float = 50.0, altitudes_m=UAV_BAND_ALTITUDES_M, seed: int = 0,
                  downtilt_deg: float = DEFAULT_DOWNTILT_DEG, site_power_dbm: float = DEFAULT_SITE_POWER_DBM,
                  mast_m: float = DEFAULT_MAST_M, base: Scenario | None = None) -> tuple[Scenario, dict]:
    """(the scenario, what it assumes) for ``city``: the grid over its area (:func:`built_area`
    or ``area``), ``sites`` ``"auto"`` (:func:`auto_sites`) or a file (:func:`sites_from_file`);
    radio and tracer settings from ``base`` (the paper's by default)."""
    for key, value, low, high in (("--downtilt-deg", downtilt_deg, -90.0, 90.0),
                                  ("--site-power-dbm", site_power_dbm, -100.0, 100.0), ("--mast-m", mast_m, 0.0, 100.0)):
        if not (is_finite_number(value) and low <= value <= high):
            raise InputError(f"must be a number from {low:g} to {high:g}, got {value!r}", key=key)
    region = built_area(city) if area is None else area_from_text(area, city)
    grid = grid_over(region, cell_m, tuple(altitudes_m))
    if sites == "auto":
        placed = auto_sites(city, region, layout=layout, isd_m=isd_m, seed=seed, downtilt_deg=downtilt_deg,
                            site_power_dbm=site_power_dbm, mast_m=mast_m)
    else:
        if isd_m is not None:
            raise InputError("the inter-site distance lays out auto sites; a list brings its own", key="--isd-m")
        placed = sites_from_file(sites, city, layout=layout, downtilt_deg=downtilt_deg, site_power_dbm=site_power_dbm,
                                 mast_m=mast_m)
    check_sites_outside(city, placed)
    base = base or Scenario()
    scenario = replace(base, grid=replace(grid, antenna=base.grid.antenna, polarization=base.grid.polarization),
                       tx=tuple(t for s in placed for t in s.transmitters()))
    on = {kind: sum(s.on == kind for s in placed) for kind in ("roof", "ground", "given")}
    assumptions = {
        "city": city.name, "area": region.source, "grid": {"nx": grid.nx, "ny": grid.ny, "cell_m": grid.cell_m,
                                                           "altitudes_m": list(grid.layer_altitudes_m)},
        "sites": "auto" if sites == "auto" else str(sites), "layout": layout,
        "isd_m": (LAYOUTS[layout]["isd_m"] if isd_m is None else isd_m) if sites == "auto" else None,
        "seed": seed if sites == "auto" else None, "num_sites": len(placed), "num_transmitters": len(scenario.tx),
        "sites_on": on, "downtilt_deg": downtilt_deg, "site_power_dbm": site_power_dbm, "mast_m": mast_m,
        "rule": "TR 38.901 hexagonal layout, each site on the tallest roof within ISD/4 (mast_m above it) or a "
                "ground mast of the layout's height; three sectors (30, 150, 270 deg) with downtilt, power split",
    }
    return scenario, assumptions


def site_summary(scenario: Scenario) -> list[dict]:
    """One row per site of a scenario: name, position [m], height [m], sectors."""
    rows: dict[str, dict] = {}
    for tx in scenario.tx:
        name = tx.name.rsplit("_", 1)[0] if "_" in tx.name else tx.name
        row = rows.setdefault(name, {"site": name, "x_m": tx.x_m, "y_m": tx.y_m, "height_m": tx.height_m, "sectors": 0})
        row["sectors"] += 1
    return list(rows.values())

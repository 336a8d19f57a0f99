"""GeoJSON building footprints (Polygon, MultiPolygon) with a height property.

Coordinates are lon/lat (RFC 7946) unless the file's legacy ``crs`` member or the ``crs``
option names a projected CRS. Lon/lat footprints go to the UTM zone of the window's centre;
projected ones stay in their CRS. Either way the local frame's origin is the window's centre
(or ``origin``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import box, shape

from .city import City
from infra.errors import InputError, short_repr
from infra.fileio import read_bytes
from .footprints import Footprint, city_from_footprints, require_buildings
from .geo import WGS84, LocalFrame, Window, check_crs, frame_for_lonlat, transformer
from .materials import DEFAULT_MATERIAL
from .osm import MAX_HEIGHT_M, parse_length_m

#: Footprints wider than this are broken features (the largest buildings span about 1.5 km) [m].
MAX_FOOTPRINT_M = 5000.0


def city_from_geojson(
    path: str | Path,
    *,
    height_property: str = "height",
    default_height_m: float | None = None,
    crs: str | None = None,
    window: Window | None = None,
    material: str = DEFAULT_MATERIAL,
    origin: tuple[float, float] | None = None,
) -> City:
    """Footprints of a GeoJSON FeatureCollection extruded to ``properties[height_property]`` [m].

    Refused with an InputError naming the feature (a hole in the city must not pass unnoticed):
    ``features`` that is not a list, a ``crs`` member that is not ``{"type": "name",
    "properties": {"name": "<CRS>"}}``, a feature that is not an object, a ``geometry`` or
    ``properties`` that is neither an object nor null, coordinates that are not finite numbers
    (or outside lon -180..180 / lat -90..90 in a geographic CRS).

    Skipped and counted in the report's ``skipped``: features that are not footprints (no
    geometry, not a Polygon or MultiPolygon, empty: ``not_a_polygon``), and features without a
    usable height when ``default_height_m`` is None (``no_height``; with it they take it). A
    height is usable when it is a number or a length (``12 m``) above 0 and at most
    :data:`maps.osm.MAX_HEIGHT_M`; one given but unusable (NaN, infinite, 1e308, negative) is
    also counted in ``heights_unusable``. A footprint wider than :data:`MAX_FOOTPRINT_M` once
    projected (a polygon around half the globe) is a broken feature: skipped as ``too_large``.
    """
    source = str(path)
    if default_height_m is not None and not (isinstance(default_height_m, (int, float))
                                             and 0 < default_height_m <= MAX_HEIGHT_M):
        raise InputError(f"must be a number of metres above 0 and at most {MAX_HEIGHT_M:g}, got {default_height_m!r}",
                         key="--default-height-m")
    try:
        data = json.loads(read_bytes(path).decode("utf-8-sig"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON ({exc})", source=source) from None
    except RecursionError:
        raise InputError("JSON nested too deeply to read", source=source) from None
    features = data.get("features") if isinstance(data, dict) and data.get("type") == "FeatureCollection" else None
    if features is None:
        raise InputError("not a GeoJSON FeatureCollection", source=source)
    if not isinstance(features, list):
        raise InputError(f"must be a list of Feature objects, got {short_repr(features)}", source=source, key="features")
    if crs:
        source_crs = check_crs(crs, key="--crs")
    else:
        try:
            source_crs = check_crs(_file_crs(data, source) or WGS84, key="crs")
        except InputError as exc:
            raise InputError(str(exc), source=source) from None
    is_geographic = source_crs == WGS84 or pyproj_is_geographic(source_crs)

    geometries, heights, rules = [], [], []
    skipped = {"not_a_polygon": 0, "no_height": 0}
    heights_unusable = 0
    for index, feature in enumerate(features):
        if not isinstance(feature, dict):
            raise InputError(f"feature {index} must be a Feature object, got {short_repr(feature)}", source=source,
                             key="features")
        geometry, properties = feature.get("geometry"), feature.get("properties")
        for key, value in (("geometry", geometry), ("properties", properties)):
            if value is not None and not isinstance(value, dict):
                raise InputError(f"feature {index}: {key!r} must be an object or null, got {short_repr(value)}",
                                 source=source, key="features")
        if geometry is None or geometry.get("type") not in ("Polygon", "MultiPolygon"):
            skipped["not_a_polygon"] += 1
            continue
        try:
            with np.errstate(invalid="ignore"):  # NaN coordinates: refused below, with the feature's index
                polygon = shape(geometry)
        except (ValueError, TypeError, AttributeError, IndexError, KeyError, shapely.errors.GEOSException) as exc:
            why = "coordinates must be finite numbers" if "nan" in json.dumps(geometry).lower() else \
                f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
            raise InputError(f"feature {index}: bad geometry ({why})", source=source) from None
        except RecursionError:
            raise InputError(f"feature {index}: coordinates nested too deeply for a Polygon or MultiPolygon",
                             source=source) from None
        _check_coordinates(polygon, index, is_geographic, source)
        if polygon.is_empty:
            skipped["not_a_polygon"] += 1
            continue
        raw = (properties or {}).get(height_property)
        is_numeric = isinstance(raw, (int, float)) and not isinstance(raw, bool)
        height = raw if is_numeric else parse_length_m(raw if isinstance(raw, str) else None)
        usable = height is not None and 0 < height <= MAX_HEIGHT_M
        if raw is not None and not usable:
            heights_unusable += 1
        if not usable:
            if default_height_m is None:
                skipped["no_height"] += 1
                continue
            height, rule = default_height_m, "default"
        else:
            rule = height_property
        geometries.append(polygon)
        heights.append(float(height))
        rules.append(rule)
    if not geometries:
        raise InputError(f"no building footprints with a {height_property!r} height", source=source)

    if window is not None:
        centre = window.centre_lonlat()
    else:
        x0, y0, x1, y1 = shapely.union_all([box(*g.bounds) for g in geometries]).bounds
        centre = ((x0 + x1) / 2, (y0 + y1) / 2)
        if not is_geographic:
            centre = transformer(source_crs, WGS84).transform(*centre)
    try:
        if is_geographic:
            frame = frame_for_lonlat(*centre, origin=origin)
        else:
            if origin is None:
                origin = transformer(WGS84, source_crs).transform(*centre)
            frame = LocalFrame(source_crs, (float(origin[0]), float(origin[1])))
            if not all(map(math.isfinite, (*centre, *frame.origin))):
                raise InputError(f"({centre[0]}, {centre[1]}) is not a place on Earth")
    except InputError as exc:  # footprints near a pole, or outside the area of a projected CRS
        raise InputError(f"the footprints' centre {exc}", source=source) from None
    window_polygon = window.polygon_in(frame) if window is not None else None
    footprints = []
    skipped["too_large"] = 0
    for i, (g, h, r) in enumerate(zip(geometries, heights, rules)):
        polygon = frame.geometry_from_crs(source_crs, g)
        x0, y0, x1, y1 = polygon.bounds
        # a footprint beyond any building's size, or off the projection, is a broken feature
        if not all(map(math.isfinite, (x0, y0, x1, y1))) or max(x1 - x0, y1 - y0) > MAX_FOOTPRINT_M:
            skipped["too_large"] += 1
            continue
        footprints.append(Footprint(polygon, h, rule=r, source_id=f"feature/{i}", material=material))
    if not footprints:
        raise InputError(f"every footprint spans more than {MAX_FOOTPRINT_M:g} m (or lies off the map projection)",
                         source=source)
    if window_polygon is not None:
        footprints = [f for f in footprints if f.polygon.intersects(window_polygon)]
        if not footprints:
            raise InputError("no buildings in window", source=source)
    report = {"source": "geojson", "file": Path(path).name, "features": len(features), "source_crs": source_crs,
              "height_property": height_property, "skipped": skipped, "heights_unusable": heights_unusable}
    city = city_from_footprints(footprints, window=window_polygon, ground_margin_m=20.0, report=report,
                                crs=frame.crs, origin=frame.origin, name=Path(path).name)
    return require_buildings(city, source=source)


def _file_crs(data: dict, source: str) -> str | None:
    """The CRS the legacy ``crs`` member names, None without one."""
    member = data.get("crs")
    if member is None:
        return None
    properties = member.get("properties") if isinstance(member, dict) else None
    name = properties.get("name") if isinstance(properties, dict) else None
    if not isinstance(name, str):
        raise InputError(f'must be null or {{"type": "name", "properties": {{"name": "EPSG:32632"}}}}, got '
                         f"{short_repr(member)}", source=source, key="crs")
    return name


def _check_coordinates(polygon, index: int, is_geographic: bool, source: str) -> None:
    """InputError unless every coordinate of feature ``index`` is finite (and a lon/lat in range)."""
    xy = shapely.get_coordinates(polygon)
    bad = ~np.isfinite(xy).all(axis=1)
    allowed = "finite numbers"
    if is_geographic:
        with np.errstate(invalid="ignore"):
            bad |= (np.abs(xy[:, 0]) > 180) | (np.abs(xy[:, 1]) > 90)
        allowed = "finite lon -180..180, lat -90..90"
    if bad.any():
        raise InputError(f"feature {index}: coordinates must be {allowed}, got {xy[bad][0].tolist()}",
                         source=source, key="features")


def pyproj_is_geographic(crs: str) -> bool:
    import pyproj

    return pyproj.CRS.from_user_input(crs).is_geographic

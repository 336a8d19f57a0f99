"""GeoJSON building footprints (Polygon, MultiPolygon) with a height property.

Coordinates are lon/lat (RFC 7946) unless the file's legacy ``crs`` member or the ``crs``
option names a projected CRS. Lon/lat footprints go to the UTM zone of the window's centre;
projected ones stay in their CRS. Either way the local frame's origin is the window's centre
(or ``origin``).
"""

from __future__ import annotations

import json
from pathlib import Path

import shapely
from shapely.geometry import box, shape

from .city import City
from .errors import InputError
from .fileio import require_file
from .footprints import Footprint, city_from_footprints
from .geo import WGS84, LocalFrame, Window, check_crs, frame_for_lonlat, transformer
from .materials import DEFAULT_MATERIAL
from .osm import parse_length_m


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

    Features without a readable height take ``default_height_m``, or are dropped (and counted)
    when it is None.
    """
    path = require_file(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON ({exc})", source=str(path)) from None
    features = data.get("features") if isinstance(data, dict) and data.get("type") == "FeatureCollection" else None
    if features is None:
        raise InputError("not a GeoJSON FeatureCollection", source=str(path))
    file_crs = ((data.get("crs") or {}).get("properties") or {}).get("name")
    source_crs = check_crs(crs or file_crs or WGS84, key="--crs" if crs else "crs")

    geometries, heights, rules = [], [], []
    skipped = {"not_a_polygon": 0, "no_height": 0}
    for index, feature in enumerate(features):
        geometry = (feature or {}).get("geometry")
        if not geometry or geometry.get("type") not in ("Polygon", "MultiPolygon"):
            skipped["not_a_polygon"] += 1
            continue
        try:
            polygon = shape(geometry)
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            raise InputError(f"feature {index}: bad geometry ({exc})", source=str(path)) from None
        raw = (feature.get("properties") or {}).get(height_property)
        height = float(raw) if isinstance(raw, (int, float)) and not isinstance(raw, bool) else parse_length_m(raw if isinstance(raw, str) else None)
        if height is None or not height > 0:
            if default_height_m is None:
                skipped["no_height"] += 1
                continue
            height, rule = default_height_m, "default"
        else:
            rule = height_property
        geometries.append(polygon)
        heights.append(height)
        rules.append(rule)
    if not geometries:
        raise InputError(f"no building footprints with a {height_property!r} height", source=str(path))

    is_geographic = source_crs == WGS84 or pyproj_is_geographic(source_crs)
    if window is not None:
        centre = window.centre_lonlat()
    else:
        x0, y0, x1, y1 = shapely.union_all([box(*g.bounds) for g in geometries]).bounds
        centre = ((x0 + x1) / 2, (y0 + y1) / 2)
        if not is_geographic:
            centre = transformer(source_crs, WGS84).transform(*centre)
    if is_geographic:
        frame = frame_for_lonlat(*centre, origin=origin)
    else:
        if origin is None:
            origin = transformer(WGS84, source_crs).transform(*centre)
        frame = LocalFrame(source_crs, (float(origin[0]), float(origin[1])))
    window_polygon = window.polygon_in(frame) if window is not None else None
    footprints = [
        Footprint(frame.geometry_from_crs(source_crs, g), h, rule=r, source_id=f"feature/{i}", material=material)
        for i, (g, h, r) in enumerate(zip(geometries, heights, rules))
    ]
    if window_polygon is not None:
        footprints = [f for f in footprints if f.polygon.intersects(window_polygon)]
        if not footprints:
            raise InputError("no buildings in window", source=str(path))
    report = {"source": "geojson", "file": path.name, "features": len(features), "source_crs": source_crs,
              "height_property": height_property, "skipped": skipped}
    return city_from_footprints(footprints, window=window_polygon, ground_margin_m=20.0, report=report,
                                crs=frame.crs, origin=frame.origin, name=path.name)


def pyproj_is_geographic(crs: str) -> bool:
    import pyproj

    return pyproj.CRS.from_user_input(crs).is_geographic

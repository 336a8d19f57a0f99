"""From building footprints to a City: repair, drop slivers, extrude, add the ground.

Shared by every footprint source (OpenStreetMap, GeoJSON, the procedural generator), so that
the geometry hygiene is the same for all of them and each load reports what it did.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, box

from .buildings import extrude_footprint, ground_plane
from .city import City, city_from_parts
from infra.errors import InputError

#: Footprints smaller than this are slivers and are dropped [m^2].
MIN_FOOTPRINT_AREA_M2 = 1.0
#: Vertices closer than this are merged [m].
MERGE_DISTANCE_M = 0.01


@dataclass(frozen=True)
class Footprint:
    """One building (or building part) before extrusion.

    polygon : outline in the local frame [m] (Polygon or MultiPolygon, holes allowed);
    height_m : top above the ground [m]; min_height_m : bottom above the ground [m]
    (``building:part`` with ``min_height``); rule : how the height was found;
    source_id : identifier in the source (``way/123``); material : material name.
    """

    polygon: Polygon | MultiPolygon
    height_m: float
    min_height_m: float = 0.0
    rule: str = "given"
    source_id: str = ""
    material: str = "concrete"


def _repair(polygon) -> tuple[list[Polygon], str | None]:
    """Valid polygon parts of ``polygon`` with merged vertices, and why it changed (or None)."""
    reason = None
    if not polygon.is_valid:
        polygon = shapely.make_valid(polygon)
        reason = "repaired"
    polygon = shapely.set_precision(polygon, MERGE_DISTANCE_M)
    parts = [g for g in getattr(polygon, "geoms", [polygon]) if isinstance(g, Polygon) and not g.is_empty]
    nested = [g for g in getattr(polygon, "geoms", []) if isinstance(g, MultiPolygon)]
    for multi in nested:
        parts.extend(multi.geoms)
    return parts, reason


def city_from_footprints(
    footprints: list[Footprint],
    *,
    window: Polygon | None = None,
    ground_material: str = "concrete",
    add_ground: bool = True,
    ground_margin_m: float = 0.0,
    report: dict | None = None,
    **city_fields,
) -> City:
    """Extrude ``footprints`` into a City, clipped to ``window`` (local frame [m]) when given.

    Invalid outlines are repaired with ``make_valid`` (or dropped when nothing is left),
    parts under :data:`MIN_FOOTPRINT_AREA_M2` dropped, vertices within
    :data:`MERGE_DISTANCE_M` merged; a ground plane covers the window (or the buildings'
    bounds plus ``ground_margin_m``) unless ``add_ground`` is false. The counts land in
    ``City.report`` under ``footprints``.
    """
    counts = Counter()
    rules = Counter()
    parts, heights = [], []
    for footprint in footprints:
        polygon = footprint.polygon
        if window is not None:
            if not polygon.intersects(window):
                counts["outside_window"] += 1
                continue
            if not window.contains(polygon):
                polygon = polygon.intersection(window)
                counts["clipped_at_window"] += 1
        pieces, reason = _repair(polygon)
        if reason:
            counts[reason] += 1
        kept = [p for p in pieces if p.area >= MIN_FOOTPRINT_AREA_M2]
        if len(kept) < len(pieces):
            counts["sliver_parts_dropped"] += len(pieces) - len(kept)
        if not kept:
            counts["dropped_invalid_or_sliver"] += 1
            continue
        extent_m = footprint.height_m - footprint.min_height_m
        if not extent_m > 0:
            counts["dropped_zero_height"] += 1
            continue
        index = len(heights)
        for piece in kept:
            mesh = extrude_footprint(piece, extent_m, base_z_m=footprint.min_height_m)
            parts.append((mesh, footprint.material, index))
        heights.append(footprint.height_m)
        rules[footprint.rule] += 1
    if add_ground:
        if window is not None:
            x0, y0, x1, y1 = window.bounds
        elif parts:
            x0, y0, x1, y1 = shapely.union_all([box(*m.bounds[:, :2].ravel()) for m, _, _ in parts]).bounds
        else:
            x0 = y0 = x1 = y1 = 0.0
        m = 0.0 if window is not None else ground_margin_m
        if x1 > x0 and y1 > y0:
            parts.append((ground_plane(x0 - m, y0 - m, x1 + m, y1 + m), ground_material, -1))
    full_report = dict(report or {})
    full_report["footprints"] = {
        "read": len(footprints),
        "buildings": len(heights),
        "height_rule": dict(sorted(rules.items())),
        **dict(sorted(counts.items())),
    }
    city = city_from_parts(parts, np.asarray(heights, dtype=float), report=full_report, **city_fields)
    full_report["footprints"]["faces"] = city.num_faces
    return city


def require_buildings(city: City, *, source: str) -> City:
    """``city`` if a footprint of ``source`` survived :func:`city_from_footprints`; else the
    InputError saying what dropped them all."""
    if city.num_buildings:
        return city
    counts = city.report.get("footprints", {})
    why = "; ".join(f"{counts[key]} {reason}" for key, reason in _DROPPED.items() if counts.get(key))
    raise InputError(f"no buildings left: all {counts.get('read', 0)} footprints were dropped ({why})", source=source)


#: Why :func:`city_from_footprints` drops a footprint (its count's key -> the reason, for messages).
_DROPPED = {
    "dropped_invalid_or_sliver": f"invalid beyond repair or under {MIN_FOOTPRINT_AREA_M2:g} m^2",
    "dropped_zero_height": "with no height above their base",
}

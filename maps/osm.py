"""OpenStreetMap buildings (.osm XML, .osm.gz, .osm.pbf) through the ``osmium`` package.

Buildings are the areas (closed ways and multipolygon relations) tagged ``building=*``
(not ``building=no``) and ``building:part=*``. An outline that has parts inside it is replaced
by its parts (OSM's Simple 3D Buildings rule). Height, recorded per building:

1. ``height`` (units parsed: ``12``, ``12.5 m``, ``12,5``, ``40 ft``, ``40'6"``), else
2. ``building:height``, else
3. (``building:levels`` + ``roof:levels``) x 3 m, else
4. the default height (option, 10 m).

Parts start at ``min_height`` (or ``building:min_level`` x 3 m). Footprints are projected with
pyproj to the UTM zone of the window's centre, then shifted so that the centre is (0, 0).
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import shapely
import shapely.wkb
from shapely.geometry import Polygon, box

from .city import City
from .errors import InputError
from .fileio import require_file
from .footprints import Footprint, city_from_footprints
from .geo import WGS84, Window, frame_for_lonlat
from .materials import DEFAULT_MATERIAL

METRES_PER_LEVEL = 3.0
DEFAULT_HEIGHT_M = 10.0
OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.bz2", ".osm.pbf", ".pbf")
#: OSM ``building:material`` values with a radio material of their own.
OSM_MATERIALS = {"brick": "brick", "concrete": "concrete", "glass": "glass", "wood": "wood", "timber_framing": "wood",
                 "metal": "metal", "steel": "metal", "marble": "marble"}

_FEET_INCHES = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*'\s*(?:(\d+(?:\.\d+)?)\s*\")?\s*$")
_NUMBER_UNIT = re.compile(r"^\s*~?\s*(\d+(?:[.,]\d+)?)\s*(m|metres|meters|ft|feet)?\s*$", re.IGNORECASE)


def parse_length_m(text: str | None) -> float | None:
    """An OSM length (``12``, ``12.5 m``, ``12,5``, ``40 ft``, ``40'6"``) in metres, None if unreadable."""
    if text is None:
        return None
    match = _FEET_INCHES.match(text)
    if match:
        return float(match.group(1)) * 0.3048 + float(match.group(2) or 0.0) * 0.0254
    match = _NUMBER_UNIT.match(text)
    if not match:
        return None
    value = float(match.group(1).replace(",", "."))
    return value * 0.3048 if (match.group(2) or "").lower() in ("ft", "feet") else value


def _parse_levels(text: str | None) -> float | None:
    if text is None:
        return None
    for piece in re.split(r"[;,]", text):
        try:
            value = float(piece.strip())
        except ValueError:
            continue
        if value >= 0:
            return value
    return None


def building_height(tags: dict, default_height_m: float) -> tuple[float, float, str]:
    """(height_m, min_height_m, rule) of a building from its OSM tags."""
    height, rule = parse_length_m(tags.get("height")), "height"
    if height is None or height <= 0:
        height, rule = parse_length_m(tags.get("building:height")), "building:height"
    if height is None or height <= 0:
        levels = _parse_levels(tags.get("building:levels"))
        if levels is not None and levels > 0:
            roof = _parse_levels(tags.get("roof:levels")) or 0.0
            height, rule = (levels + roof) * METRES_PER_LEVEL, "levels"
        else:
            height, rule = default_height_m, "default"
    min_height = parse_length_m(tags.get("min_height"))
    if min_height is None:
        min_level = _parse_levels(tags.get("building:min_level"))
        min_height = min_level * METRES_PER_LEVEL if min_level is not None else 0.0
    return float(height), float(min(min_height, height)), rule


def _is_part(tags: dict) -> bool:
    """A ``building:part`` (any value but ``no``)."""
    return tags.get("building:part", "no") != "no"


def _osm_input(path: Path):
    """What osmium reads: the file itself, or for XML the text without Overpass's ``<count>``
    blocks (tags outside any object, which osmium's XML parser refuses)."""
    import bz2
    import gzip

    import osmium

    name = path.name.lower()
    if name.endswith(".pbf"):
        return str(path)
    opener = gzip.open if name.endswith(".gz") else bz2.open if name.endswith(".bz2") else open
    try:
        with opener(path, "rb") as handle:
            data = handle.read()
    except (OSError, EOFError) as exc:
        raise InputError(f"cannot read ({exc})", source=str(path)) from None
    if b"<count" in data:
        data = re.sub(rb"<count\b.*?</count>", b"", data, flags=re.S)
    return osmium.io.FileBuffer(data, "osm")


def read_osm_areas(path: Path) -> list[tuple[str, dict, object]]:
    """(source id, tags, shapely lon/lat geometry) of every building and building part."""
    import osmium

    require_file(path)
    factory = osmium.geom.WKBFactory()
    areas = []
    try:
        processor = osmium.FileProcessor(_osm_input(path)).with_locations().with_areas()
        for obj in processor:
            if not obj.is_area():
                continue
            tags = {tag.k: tag.v for tag in obj.tags}
            if not (_is_part(tags) or tags.get("building", "no") != "no"):
                continue
            try:
                geometry = shapely.wkb.loads(bytes.fromhex(factory.create_multipolygon(obj)))
            except RuntimeError:  # an incomplete ring (e.g. cut at the extract's edge)
                continue
            kind = "way" if obj.from_way() else "relation"
            areas.append((f"{kind}/{obj.orig_id()}", tags, geometry))
    except RuntimeError as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"not a readable OSM file ({text})", source=str(path)) from None
    return areas


def city_from_osm(
    path: str | Path,
    *,
    window: Window | None = None,
    default_height_m: float = DEFAULT_HEIGHT_M,
    material: str = DEFAULT_MATERIAL,
    origin: tuple[float, float] | None = None,
) -> City:
    """Buildings of an OSM file as a City in the UTM-based local frame of the window's centre.

    Parameters
    ----------
    window : Window, optional
        The study area; default: the bounds of all buildings in the file.
    default_height_m : float
        Height of buildings without height or level tags [m].
    material : str
        Material of buildings without a known ``building:material``.
    origin : (easting, northing), optional
        Local origin in the UTM CRS [m]; default: the window's centre.
    """
    path = Path(path)
    if not default_height_m > 0:
        raise InputError(f"must be > 0 m, got {default_height_m}", key="--default-height-m")
    areas = read_osm_areas(path)
    if window is None and areas:
        lon0, lat0, lon1, lat1 = shapely.union_all([box(*g.bounds) for _, _, g in areas]).bounds
        window_lonlat = None
        centre = ((lon0 + lon1) / 2, (lat0 + lat1) / 2)
    elif window is not None:
        window_lonlat = window
        centre = window.centre_lonlat()
    else:
        raise InputError("no buildings in window (the file has no building=* areas)", source=str(path))
    frame = frame_for_lonlat(*centre, origin=origin)
    window_polygon = window_lonlat.polygon_in(frame) if window_lonlat else None

    outlines, parts = [], []
    for source_id, tags, geometry in areas:
        local = frame.geometry_from_crs(WGS84, geometry)
        (parts if _is_part(tags) else outlines).append((source_id, tags, local))

    counts = Counter()
    footprints = []
    part_index = shapely.STRtree([g for _, _, g in parts]) if parts else None
    for source_id, tags, local in outlines:
        if part_index is not None:
            candidates = part_index.query(local)
            covered = sum(
                parts[i][2].intersection(local).area for i in candidates if parts[i][2].intersects(local)
            )
            if covered > 0.5 * local.area:
                counts["outlines_replaced_by_parts"] += 1
                continue
        footprints.append(_footprint(source_id, tags, local, default_height_m, material, counts))
    for source_id, tags, local in parts:
        footprints.append(_footprint(source_id, tags, local, default_height_m, material, counts))

    if window_polygon is not None:
        footprints = [f for f in footprints if f.polygon.intersects(window_polygon)]
    if not footprints:
        where = f"window {','.join(f'{v:g}' for v in window.bbox)}" if window and window.bbox else "window"
        raise InputError(f"no buildings in {where}", source=str(path))

    report = {
        "source": "osm",
        "file": path.name,
        "areas_read": len(areas),
        "building_parts": len(parts),
        "default_height_m": default_height_m,
        "window": None if window is None else {"bbox_lonlat": window.bbox, "center_lonlat": window.center,
                                                 "size_m": window.size_m},
        "center_lonlat": [float(centre[0]), float(centre[1])],
        **dict(sorted(counts.items())),
    }
    return city_from_footprints(
        footprints,
        window=window_polygon,
        ground_margin_m=20.0,
        report=report,
        crs=frame.crs,
        origin=frame.origin,
        name=path.name,
    )


def _footprint(source_id, tags, polygon: Polygon, default_height_m, material, counts) -> Footprint:
    height, min_height, rule = building_height(tags, default_height_m)
    osm_material = OSM_MATERIALS.get(tags.get("building:material", "").lower())
    if osm_material:
        counts["material_from_tags"] += 1
    return Footprint(
        polygon=polygon,
        height_m=height,
        min_height_m=min_height,
        rule=rule,
        source_id=source_id,
        material=osm_material or material,
    )

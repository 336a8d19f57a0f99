"""OpenStreetMap buildings (.osm XML, .osm.gz, .osm.pbf) through the ``osmium`` package.

Buildings are the areas (closed ways and multipolygon relations) tagged ``building=*``
(not ``building=no``) and ``building:part=*``. An outline that has parts inside it is replaced
by its parts (OSM's Simple 3D Buildings rule). Height, recorded per building:

1. ``height`` (units parsed: ``12``, ``12.5 m``, ``12,5``, ``40 ft``, ``40'6"``), else
2. ``building:height``, else
3. (``building:levels`` + ``roof:levels``) x 3 m, else
4. the default height (option, 10 m).

Parts start at ``min_height`` (or ``building:min_level`` x 3 m). A height tag that cannot be
read, is not above 0 or is implausible (above :data:`MAX_HEIGHT_M`, not finite) is passed over
for the next rule and counted in the report (``height_tags_ignored``).

A closed building way that osmium's area assembler refuses (a self-intersecting ring, a bow
tie) is built from its nodes and repaired like every footprint. A building with a node outside
lon -180..180 / lat -90..90 (or not a number) is dropped, one whose nodes are missing from the
extract too; the report counts both. Footprints are projected with pyproj to the UTM zone of
the window's centre, then shifted so that the centre is (0, 0).
"""

from __future__ import annotations

import math
import re
from collections import Counter
from pathlib import Path

import shapely
import shapely.wkb
from shapely.geometry import Polygon, box

from infra.errors import InputError
from infra.fileio import require_file

from .city import City
from .footprints import Footprint, city_from_footprints, require_buildings
from .geo import WGS84, Window, frame_for_lonlat
from .materials import DEFAULT_MATERIAL

METRES_PER_LEVEL = 3.0
DEFAULT_HEIGHT_M = 10.0
#: Heights above this (the tallest building stands 828 m) are taken for typing errors [m].
MAX_HEIGHT_M = 1000.0
OSM_SUFFIXES = (".osm", ".osm.gz", ".osm.bz2", ".osm.pbf", ".pbf")
#: Most OSM XML read at once [bytes]: a city's extract as XML is tens to hundreds of MiB; larger
#: areas come as .osm.pbf, which osmium reads as it goes
MAX_OSM_XML_BYTES = 1 << 30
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
    if not math.isfinite(value):  # hundreds of digits
        return None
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


def _tag_value(tags: dict, key: str, parse, plausible, ignored: Counter) -> float | None:
    """``parse(tags[key])`` if the tag is there and its value is ``plausible``; a tag that is there
    but unreadable or implausible is counted in ``ignored`` under its key."""
    if key not in tags:
        return None
    value = parse(tags[key])
    if value is None or not plausible(value):
        ignored[key] += 1
        return None
    return value


def building_height(tags: dict, default_height_m: float, ignored: Counter | None = None) -> tuple[float, float, str]:
    """(height_m, min_height_m, rule) of a building from its OSM tags.

    Heights must be above 0 and at most :data:`MAX_HEIGHT_M` (levels times 3 m too), bases from
    0 to :data:`MAX_HEIGHT_M`; a tag outside that (or unreadable) falls to the next rule and is
    counted in ``ignored``.
    """
    ignored = Counter() if ignored is None else ignored

    def height_ok(value_m):
        return 0 < value_m <= MAX_HEIGHT_M

    height, rule = _tag_value(tags, "height", parse_length_m, height_ok, ignored), "height"
    if height is None:
        height, rule = _tag_value(tags, "building:height", parse_length_m, height_ok, ignored), "building:height"
    if height is None:
        levels = _tag_value(tags, "building:levels", _parse_levels, lambda n: height_ok(n * METRES_PER_LEVEL), ignored)
        if levels is not None:
            roof = _tag_value(tags, "roof:levels", _parse_levels,
                              lambda n: height_ok((levels + n) * METRES_PER_LEVEL), ignored)
            height, rule = (levels + (roof or 0.0)) * METRES_PER_LEVEL, "levels"
        else:
            height, rule = default_height_m, "default"
    min_height = _tag_value(tags, "min_height", parse_length_m, lambda v: v <= MAX_HEIGHT_M, ignored)
    if min_height is None:
        min_level = _tag_value(tags, "building:min_level", _parse_levels,
                               lambda n: n * METRES_PER_LEVEL <= MAX_HEIGHT_M, ignored)
        min_height = min_level * METRES_PER_LEVEL if min_level is not None else 0.0
    return float(height), float(min(min_height, height)), rule


def _is_part(tags: dict) -> bool:
    """A ``building:part`` (any value but ``no``)."""
    return tags.get("building:part", "no") != "no"


def _is_building(tags: dict) -> bool:
    """A ``building`` (any value but ``no``) or a ``building:part``."""
    return _is_part(tags) or tags.get("building", "no") != "no"


#: A lat or lon attribute whose value is not a plain decimal below 200 in magnitude; such values
#: are looked at in Python (osmium's parser refuses some of them and then the whole file).
_UNUSUAL_COORDINATE = re.compile(rb"""\b(?:lat|lon)\s*=\s*(["'])(?!-?1?\d{1,2}(?:\.\d+)?\1)""")
_COORDINATE = re.compile(rb"""\b(lat|lon)(\s*=\s*)(["'])(.*?)\3""")
#: Written for a coordinate osmium cannot read: it stores 200 but marks the node's location invalid.
_OUT_OF_RANGE = b"200"


def _readable_coordinates(data: bytes) -> bytes:
    """OSM XML with every ``<node>`` lat/lon osmium's parser would refuse (NaN, 943, 1e400: it
    fails the whole file on them) replaced by an out-of-range value it does read, so that the
    buildings on such nodes are dropped and counted like those on nodes at, say, latitude 95."""

    def fix(match):
        try:
            value = float(match.group(4))
        except ValueError:
            value = math.nan
        text = f"{value:.7f}".encode() if math.isfinite(value) and abs(value) <= 180 else _OUT_OF_RANGE
        return match.group(1) + match.group(2) + match.group(3) + text + match.group(3)

    return re.sub(rb"<node\b[^>]*>", lambda node: _COORDINATE.sub(fix, node.group(0)), data)


def _osm_input(path: Path):
    """What osmium reads: the file itself, or for XML the text without Overpass's ``<count>``
    blocks (tags outside any object, which osmium's XML parser refuses) and with coordinates it
    could not parse made readable (:func:`_readable_coordinates`)."""
    import bz2
    import gzip

    import osmium

    name = path.name.lower()
    if name.endswith(".pbf"):
        return str(path)
    opener = gzip.open if name.endswith(".gz") else bz2.open if name.endswith(".bz2") else open
    try:
        if opener is not open:  # how much it inflates to, counted before any of it is kept
            with opener(path, "rb") as handle:
                size = 0
                while size <= MAX_OSM_XML_BYTES and (chunk := handle.read(1 << 22)):
                    size += len(chunk)
        elif path.stat().st_size <= MAX_OSM_XML_BYTES:
            size = 0
        else:
            size = MAX_OSM_XML_BYTES + 1
        if size > MAX_OSM_XML_BYTES:
            raise InputError(f"holds more than {MAX_OSM_XML_BYTES >> 20} MiB of OSM XML (once decompressed); "
                             f"give the extract as .osm.pbf, or a smaller area", source=str(path))
        with opener(path, "rb") as handle:
            data = handle.read()
    except (OSError, EOFError) as exc:
        raise InputError(f"cannot read ({exc})", source=str(path)) from None
    if b"<count" in data:
        data = re.sub(rb"<count\b.*?</count>", b"", data, flags=re.S)
    if _UNUSUAL_COORDINATE.search(data):
        data = _readable_coordinates(data)
    return osmium.io.FileBuffer(data, "osm")


#: Why :func:`read_osm_areas` drops a building (its count's key -> the reason, for messages).
_DROPPED = {
    "dropped_nodes_outside_lonlat_range": "nodes outside lon -180..180 / lat -90..90 (or not numbers)",
    "dropped_missing_nodes": "nodes missing from the file",
    "dropped_degenerate_rings": "fewer than 3 distinct nodes",
    "multipolygons_not_assembled": "multipolygons osmium could not assemble",
}
#: osmium's coordinate of a node the file does not hold (a way cut at the extract's edge).
_UNDEFINED_COORDINATE = 2147483647


def read_osm_areas(path: Path) -> tuple[list[tuple[str, dict, object]], Counter]:
    """(source id, tags, shapely lon/lat geometry) of every building and building part, and the
    counts of what was built from way nodes or dropped (see the module's docstring)."""
    import osmium

    require_file(path)
    factory = osmium.geom.WKBFactory()
    areas, counts = [], Counter()
    closed_ways = {}  # way id -> (tags, node locations: (lon, lat), or None where missing)
    way_areas, relations, relation_areas = set(), set(), set()
    try:
        processor = osmium.FileProcessor(_osm_input(path)).with_locations().with_areas()
        for obj in processor:
            if obj.is_way() or obj.is_relation():
                tags = {tag.k: tag.v for tag in obj.tags}
                if not _is_building(tags):
                    continue
                if obj.is_way() and obj.is_closed():
                    closed_ways[obj.id] = (tags, [
                        None if n.location.x == _UNDEFINED_COORDINATE
                        else (n.location.lon_without_check(), n.location.lat_without_check())
                        for n in obj.nodes
                    ])
                elif obj.is_relation() and tags.get("type") == "multipolygon":
                    relations.add(obj.id)
                continue
            if not obj.is_area():
                continue
            tags = {tag.k: tag.v for tag in obj.tags}
            if not _is_building(tags):
                continue
            try:
                geometry = shapely.wkb.loads(bytes.fromhex(factory.create_multipolygon(obj)))
            except RuntimeError:  # an invalid ring: a way's is built from its nodes below
                continue
            (way_areas if obj.from_way() else relation_areas).add(obj.orig_id())
            areas.append((f"{'way' if obj.from_way() else 'relation'}/{obj.orig_id()}", tags, geometry))
    except (RuntimeError, osmium.InvalidLocationError) as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"not a readable OSM file ({text})", source=str(path)) from None
    for way_id, (tags, nodes) in closed_ways.items():
        if way_id in way_areas:
            continue
        if None in nodes:
            counts["dropped_missing_nodes"] += 1
        elif not all(-180 <= lon <= 180 and -90 <= lat <= 90 for lon, lat in nodes):
            counts["dropped_nodes_outside_lonlat_range"] += 1
        elif len(set(nodes)) < 3:
            counts["dropped_degenerate_rings"] += 1
        else:
            areas.append((f"way/{way_id}", tags, Polygon(nodes)))
            counts["rings_built_from_way_nodes"] += 1
    if relations - relation_areas:
        counts["multipolygons_not_assembled"] += len(relations - relation_areas)
    return areas, counts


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
    if not (isinstance(default_height_m, (int, float)) and 0 < default_height_m <= MAX_HEIGHT_M):
        raise InputError(f"must be a number of metres above 0 and at most {MAX_HEIGHT_M:g}, got {default_height_m!r}",
                         key="--default-height-m")
    areas, counts = read_osm_areas(path)
    dropped = {key: n for key, n in counts.items() if key in _DROPPED}
    if not areas and dropped:
        raise InputError(f"no buildings left: {sum(dropped.values())} dropped, "
                         + "; ".join(f"{n} with {_DROPPED[key]}" for key, n in sorted(dropped.items())),
                         source=str(path))
    if window is None and areas:
        lon0, lat0, lon1, lat1 = shapely.union_all([box(*g.bounds) for _, _, g in areas]).bounds
        window_lonlat = None
        centre = ((lon0 + lon1) / 2, (lat0 + lat1) / 2)
    elif window is not None:
        window_lonlat = window
        centre = window.centre_lonlat()
    else:
        raise InputError("no buildings in window (the file has no building=* areas)", source=str(path))
    try:
        frame = frame_for_lonlat(*centre, origin=origin)
    except InputError as exc:  # buildings near a pole, outside every UTM zone
        raise InputError(f"the buildings' centre {exc}", source=str(path)) from None
    window_polygon = window_lonlat.polygon_in(frame) if window_lonlat else None

    outlines, parts = [], []
    for source_id, tags, geometry in areas:
        local = frame.geometry_from_crs(WGS84, geometry)
        (parts if _is_part(tags) else outlines).append((source_id, tags, local))

    ignored = Counter()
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
        footprints.append(_footprint(source_id, tags, local, default_height_m, material, counts, ignored))
    for source_id, tags, local in parts:
        footprints.append(_footprint(source_id, tags, local, default_height_m, material, counts, ignored))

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
    if ignored:
        report["height_tags_ignored"] = dict(sorted(ignored.items()))
    city = city_from_footprints(
        footprints,
        window=window_polygon,
        ground_margin_m=20.0,
        report=report,
        crs=frame.crs,
        origin=frame.origin,
        name=path.name,
    )
    return require_buildings(city, source=str(path))


def _footprint(source_id, tags, polygon: Polygon, default_height_m, material, counts, ignored) -> Footprint:
    height, min_height, rule = building_height(tags, default_height_m, ignored)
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

"""Maps and plans for the tools people fly and look with: GeoTIFF (QGIS and any GIS), GeoJSON and
KML (GIS, Google Earth), QGroundControl ``.plan`` and the QGC WPL 110 waypoint file (PX4,
ArduPilot, Mission Planner).

The outermost layer, beside the command line: it reads ChannelMaps and plans and never feeds
back into planning. A map knows where it lies from its ``meta`` (``crs``, the projected CRS of
its frame, and ``origin``, the frame's (0, 0) in it): a local (x, y) [m] is (x + e0, y + n0) in
the CRS, and WGS 84 longitude and latitude through pyproj. A map without a place is refused by
every export with one line saying how to give it one.

Altitudes: of each cell of a path, its layer's height above the ground on a layered map, else
the map's flight altitude (``altitude_m``, or its z when it has no altitude above the ground);
missions use them relative to the home point (the start, on the ground), as QGroundControl's
"relative" altitude mode does.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np

from infra.errors import InputError, is_finite_number, short_repr
from infra.fileio import atomic_path, json_text, read_bytes, write_text_atomic
from raytrace.channelmap import ChannelMap

#: GeoTIFF value where no station reaches (received power -inf, SINR -inf, no serving station).
NODATA = -9999.0

# MAVLink commands and frames of the missions (MAV_CMD_*, MAV_FRAME_*)
NAV_WAYPOINT, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED = 16, 21, 22, 178
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 2, 3


# ---- plans ---------------------------------------------------------------------------------------


#: Most bytes of a plan JSON (a path of a million cells with its metrics is about 30 MB).
MAX_PLAN_BYTES = 256 * 2 ** 20
#: Most cells of a plan's path.
MAX_PATH_CELLS = 1_000_000
#: Default flight ceiling of missions [m above the ground]: the 120 m of the EU's open category
#: (Regulation (EU) 2019/947, UAS.OPEN.010) and of the US Part 107 (400 ft).
DEFAULT_CEILING_M = 120.0


#: Deepest nesting of a plan's objects an export copies into its files.
MAX_FIELD_DEPTH = 8


def _depth(value, limit: int = MAX_FIELD_DEPTH + 1) -> int:
    """How deeply ``value`` nests lists and objects (counted up to ``limit``, iteratively)."""
    level, current = 0, [value]
    while current and level < limit:
        current = [v for item in current for v in (item.values() if isinstance(item, dict) else
                                                    item if isinstance(item, list) else ())]
        level += 1 if current else 0
    return level


def _check_plan_fields(plan: dict, source: str) -> None:
    """The fields an export reads, each of its type and range (a plan JSON is user input)."""
    method = plan.get("method")
    if method is not None and not (isinstance(method, str) and 0 < len(method) <= 200 and method.isprintable()):
        raise InputError(f"must be a printable name of up to 200 characters, got {short_repr(method)}",
                         source=source, key="method")
    if plan.get("cost") is not None and not is_finite_number(plan["cost"]):
        raise InputError(f"must be a finite number [s] or null, got {short_repr(plan['cost'])}", source=source,
                         key="cost")
    for key in ("metrics", "cost_weights", "provenance"):
        if plan.get(key) is not None and not isinstance(plan[key], dict):
            raise InputError(f"must be an object, got {short_repr(plan[key])}", source=source, key=key)
        if _depth(plan.get(key)) > MAX_FIELD_DEPTH:
            raise InputError(f"is nested more than {MAX_FIELD_DEPTH} levels deep; a plan's fields are flat",
                             source=source, key=key)
    metrics = plan.get("metrics") or {}
    for key in ("handovers", "avg_sinr_db", "min_sinr_db", "flight_time_s", "distance_km"):
        if metrics.get(key) is not None and not is_finite_number(metrics[key]):
            raise InputError(f"must be a finite number or null, got {short_repr(metrics[key])}", source=source,
                             key=f"metrics.{key}")
    speed = (plan.get("cost_weights") or {}).get("speed_mps", 10.0)
    if not (is_finite_number(speed) and 0 < speed <= 1000):
        raise InputError(f"must be a number > 0 and <= 1000 [m/s], got {short_repr(speed)}", source=source,
                         key="cost_weights.speed_mps")


def load_plan(path: str | os.PathLike) -> dict:
    """A plan JSON written by ``sinroute plan --json`` (or the demo), checked: a path of cells
    and the fields the exports read, each of its type."""
    try:
        plan = json.loads(read_bytes(path, max_bytes=MAX_PLAN_BYTES).decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"not a sinroute plan (not valid JSON: {type(exc).__name__})", source=str(path)) from None
    if not isinstance(plan, dict) or not isinstance(plan.get("path"), list) or not plan["path"]:
        raise InputError("not a sinroute plan (no 'path' of cells)", source=str(path))
    if len(plan["path"]) > MAX_PATH_CELLS:
        raise InputError(f"'path' has {len(plan['path'])} cells; at most {MAX_PATH_CELLS:,}", source=str(path))
    _check_plan_fields(plan, str(path))
    cells = plan["path"]
    width = len(cells[0]) if isinstance(cells[0], list) else 0
    if width not in (2, 3) or not all(isinstance(c, list) and len(c) == width and all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2 ** 31 for v in c) for c in cells):
        raise InputError("'path' must be a list of [ix, iy] or [ix, iy, iz] cells of integers from 0 to 2**31 - 1",
                         source=str(path))
    for a, b in zip(cells, cells[1:]):
        if sum(abs(i - j) for i, j in zip(a, b)) != 1:
            raise InputError(f"'path' jumps from {a} to {b}; consecutive cells must be neighbours", source=str(path))
    plan.setdefault("method", Path(path).stem)
    return plan


def _check_fits(plan: dict, channel_map: ChannelMap, source: str) -> np.ndarray:
    cells = np.asarray(plan["path"], dtype=int)
    if cells.shape[1] == 3 and not channel_map.is_layered:
        raise InputError("the plan is in layers (ix, iy, iz) and the map has one altitude", source=source)
    if cells.shape[1] == 2 and channel_map.is_layered:
        raise InputError("the plan has one altitude (ix, iy) and the map layers: give the map the plan was made on",
                         source=source)
    top = np.array([channel_map.nx, channel_map.ny, channel_map.nz][: cells.shape[1]])
    if np.any(cells >= top):
        raise InputError(f"the plan leaves the map's grid ({' x '.join(map(str, top))} cells): give the map the "
                         f"plan was made on", source=source)
    iz = cells[:, 2] if cells.shape[1] == 3 else np.zeros(len(cells), dtype=int)
    closed = channel_map.blocked_layers[iz, cells[:, 1], cells[:, 0]]
    if closed.any():
        raise InputError(f"the plan passes through {int(closed.sum())} cells inside buildings of this map (the first "
                         f"{cells[int(np.argmax(closed))].tolist()}): it cannot be flown there; give the map it was "
                         f"made on", source=source)
    return cells


def _cell_altitudes_m(channel_map: ChannelMap, cells: np.ndarray) -> np.ndarray:
    if channel_map.altitude_m is not None:
        iz = cells[:, 2] if cells.shape[1] == 3 else np.zeros(len(cells), dtype=int)
        return channel_map.altitude_m[iz]
    z = channel_map.z_layers_m[0]
    return z[cells[:, 1], cells[:, 0]]


def path_geometry(plan: dict, channel_map: ChannelMap, source: str = "plan") -> dict:
    """Per vertex of the plan's path: lon, lat [deg], easting, northing [m], altitude above the
    ground [m], SINR [dB] (None without coverage) and serving station name (None)."""
    cells = _check_fits(plan, channel_map, source)
    x, y = channel_map.x_m[cells[:, 0]], channel_map.y_m[cells[:, 1]]
    lon, lat = channel_map.lonlat(x, y)
    east, north = channel_map.projected_xy(x, y)
    iz = cells[:, 2] if cells.shape[1] == 3 else np.zeros(len(cells), dtype=int)
    sinr = channel_map.sinr_db_layers[iz, cells[:, 1], cells[:, 0]]
    serving = channel_map.serving_layers[iz, cells[:, 1], cells[:, 0]]
    return {"lon": lon, "lat": lat, "east": east, "north": north, "altitude_m": _cell_altitudes_m(channel_map, cells),
            "sinr_db": [float(v) if np.isfinite(v) else None for v in sinr],
            "serving": [str(channel_map.tx_names[s]) if s >= 0 else None for s in serving], "cells": cells}


def corners(cells: np.ndarray) -> list[int]:
    """Indices of the cells where a path turns (horizontally or vertically), and of its last cell:
    the waypoints of a mission, the collinear cells between them merged."""
    cells = np.asarray(cells)
    if len(cells) < 2:
        return [len(cells) - 1]
    steps = np.diff(cells, axis=0)
    turns = [k for k in range(1, len(cells) - 1) if not np.array_equal(steps[k - 1], steps[k])]
    return turns + [len(cells) - 1]


def plans_geojson(plans: dict[str, dict], channel_map: ChannelMap, ceiling_m: float = DEFAULT_CEILING_M) -> dict:
    """A FeatureCollection: one LineString (lon, lat, altitude above the ground) per plan, with its
    method, cost, metrics, per-vertex SINR and serving station and its ceiling report
    (:func:`ceiling_report`) as properties; plus the start and goal as Points."""
    features = []
    for name, plan in plans.items():
        _check_plan_fields(plan, name)
        g = path_geometry(plan, channel_map, name)
        coordinates = [[float(a), float(b), float(h)] for a, b, h in zip(g["lon"], g["lat"], g["altitude_m"])]
        metrics = {k: v for k, v in (plan.get("metrics") or {}).items() if k != "path_altitude_m"}
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coordinates},
                         "properties": {"name": name, "method": plan.get("method"), "cost_s": plan.get("cost"),
                                        "cost_weights": plan.get("cost_weights"), "metrics": metrics,
                                        "cells": g["cells"].tolist(), "sinr_db": g["sinr_db"],
                                        "serving": g["serving"], "altitude_reference": "above ground [m]",
                                        "ceiling": ceiling_report(plan, channel_map, ceiling_m, name)}})
    first = next(iter(plans.values()))
    g = path_geometry(first, channel_map)
    for label, k in (("start A", 0), ("goal B", -1)):
        features.append({"type": "Feature", "properties": {"name": label},
                         "geometry": {"type": "Point", "coordinates": [float(g["lon"][k]), float(g["lat"][k])]}})
    return {"type": "FeatureCollection", "name": "sinroute plans", "features": features,
            "crs_of_the_map": channel_map.crs}


def write_geojson(plans: dict[str, dict], channel_map: ChannelMap, out, ceiling_m: float = DEFAULT_CEILING_M) -> None:
    collection = plans_geojson(plans, channel_map, ceiling_m)
    for feature in collection["features"]:
        if "ceiling" in feature["properties"]:
            warn_ceiling(feature["properties"]["ceiling"], f"the plan {feature['properties']['name']} in {out}")
    write_text_atomic(out, json_text(collection) + "\n")


def _xml(text) -> str:
    return (str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;"))


def write_kml(plans: dict[str, dict], channel_map: ChannelMap, out, ceiling_m: float = DEFAULT_CEILING_M) -> None:
    """KML for Google Earth: each path as a LineString at its altitude above the ground
    (``relativeToGround``), the start and the goal as placemarks; a path above the ceiling says
    so in its description (and on stderr)."""
    colours = ("ff0000ff", "ff00ff00", "ffff0000", "ff00ffff", "ffff00ff", "ffffff00", "ff000000")
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<kml xmlns="http://www.opengis.net/kml/2.2">', "<Document>",
             "<name>sinroute plans</name>"]
    for k, (name, plan) in enumerate(plans.items()):
        _check_plan_fields(plan, name)
        g = path_geometry(plan, channel_map, name)
        coordinates = " ".join(f"{a:.8f},{b:.8f},{h:.2f}" for a, b, h in zip(g["lon"], g["lat"], g["altitude_m"]))
        m = plan.get("metrics") or {}
        ceiling = ceiling_report(plan, channel_map, ceiling_m, name)
        warn_ceiling(ceiling, f"the plan {name} in {out}")
        above = (f"; flies up to {ceiling['max_altitude_m']:g} m above the ground, above the {ceiling_m:g} m ceiling"
                 if ceiling["exceeds_ceiling"] else f"; within the {ceiling_m:g} m ceiling")
        lines += [f'<Style id="s{k}"><LineStyle><color>{colours[k % len(colours)]}</color><width>3</width></LineStyle>'
                  f"</Style>", "<Placemark>", f"<name>{_xml(name)}</name>",
                  f"<description>cost {_xml(plan.get('cost'))} s, handovers {_xml(m.get('handovers'))}, "
                  f"average SINR {_xml(m.get('avg_sinr_db'))} dB{_xml(above)}</description>", f"<styleUrl>#s{k}</styleUrl>",
                  "<LineString><altitudeMode>relativeToGround</altitudeMode>",
                  f"<coordinates>{coordinates}</coordinates></LineString>", "</Placemark>"]
    g = path_geometry(next(iter(plans.values())), channel_map)
    for label, k in (("start A", 0), ("goal B", -1)):
        lines += ["<Placemark>", f"<name>{label}</name>",
                  f"<Point><coordinates>{g['lon'][k]:.8f},{g['lat'][k]:.8f},0</coordinates></Point>", "</Placemark>"]
    lines += ["</Document>", "</kml>"]
    write_text_atomic(out, "\n".join(lines) + "\n")


def ceiling_report(plan: dict, channel_map: ChannelMap, ceiling_m: float = DEFAULT_CEILING_M,
                   source: str = "plan") -> dict:
    """What a mission assumes of the ceiling: ``{"ceiling_m", "max_altitude_m" (above the
    ground), "exceeds_ceiling", "cells_above_ceiling"}`` (altitudes unknown count as not above)."""
    altitude = np.asarray(path_geometry(plan, channel_map, source)["altitude_m"], dtype=float)
    above = np.isfinite(altitude) & (altitude > ceiling_m + 1e-9)
    top = float(np.nanmax(altitude)) if np.isfinite(altitude).any() else None
    return {"ceiling_m": float(ceiling_m), "max_altitude_m": top, "exceeds_ceiling": bool(above.any()),
            "cells_above_ceiling": int(above.sum()), "altitude_reference": "above ground [m]"}


def warn_ceiling(report: dict, what: str) -> None:
    """One line on stderr when a mission flies above its ceiling (:func:`ceiling_report`), once the
    command has succeeded (:mod:`infra.notes`)."""
    from infra.notes import note

    if report["exceeds_ceiling"]:
        note(f"sinroute: warning: {what} flies up to {report['max_altitude_m']:g} m above the ground, above the "
             f"{report['ceiling_m']:g} m ceiling ({report['cells_above_ceiling']} cells of its path); check the "
             f"airspace rules where it flies (the ceiling is --ceiling-m)")


def mission_items(plan: dict, channel_map: ChannelMap, source: str = "plan") -> list[dict]:
    """The mission of a plan: take off at the start to its altitude, set the plan's speed, fly to
    every corner (the goal last) at its altitude relative to the home point, land at the goal."""
    _check_plan_fields(plan, source)
    g = path_geometry(plan, channel_map, source)
    speed = float((plan.get("cost_weights") or {}).get("speed_mps", 10.0))
    lat, lon, alt = g["lat"], g["lon"], g["altitude_m"]
    items = [{"command": NAV_TAKEOFF, "frame": FRAME_GLOBAL_RELATIVE_ALT,
              "params": [0, 0, 0, None, float(lat[0]), float(lon[0]), float(alt[0])]},
             {"command": DO_CHANGE_SPEED, "frame": FRAME_MISSION, "params": [1, speed, -1, 0, 0, 0, 0]}]
    for k in corners(g["cells"]):
        items.append({"command": NAV_WAYPOINT, "frame": FRAME_GLOBAL_RELATIVE_ALT,
                      "params": [0, 0, 0, None, float(lat[k]), float(lon[k]), float(alt[k])]})
    items.append({"command": NAV_LAND, "frame": FRAME_GLOBAL_RELATIVE_ALT,
                  "params": [0, 0, 0, None, float(lat[-1]), float(lon[-1]), 0.0]})
    return items


def qgc_plan(plan: dict, channel_map: ChannelMap, source: str = "plan", ceiling_m: float = DEFAULT_CEILING_M) -> dict:
    """A QGroundControl ``.plan`` (fileType "Plan", version 1) of :func:`mission_items`, for a
    multirotor, home at the start on the ground; its ``sinroute`` entry (which QGroundControl
    ignores) records the ceiling it was checked against (:func:`ceiling_report`)."""
    items = mission_items(plan, channel_map, source)
    speed = items[1]["params"][1]
    simple = []
    for number, item in enumerate(items, start=1):
        entry = {"type": "SimpleItem", "autoContinue": True, "command": item["command"], "doJumpId": number,
                 "frame": item["frame"], "params": item["params"]}
        if item["frame"] == FRAME_GLOBAL_RELATIVE_ALT:
            entry.update({"Altitude": item["params"][6], "AltitudeMode": 1, "AMSLAltAboveTerrain": None})
        simple.append(entry)
    home = items[0]["params"]
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": speed, "hoverSpeed": speed,
                        "globalPlanAltitudeMode": 1, "plannedHomePosition": [home[4], home[5], 0],
                        "items": simple},
            "geoFence": {"version": 2, "circles": [], "polygons": []},
            "rallyPoints": {"version": 2, "points": []},
            "sinroute": {"method": plan.get("method"), **ceiling_report(plan, channel_map, ceiling_m, source)}}


def write_qgc_plan(plan: dict, channel_map: ChannelMap, out, source: str = "plan",
                   ceiling_m: float = DEFAULT_CEILING_M) -> dict:
    """Write :func:`qgc_plan`, warning on stderr above the ceiling; returns its ceiling report."""
    mission = qgc_plan(plan, channel_map, source, ceiling_m)
    warn_ceiling(mission["sinroute"], f"the mission {out}")
    write_text_atomic(out, json.dumps(mission, indent=2) + "\n")
    return mission["sinroute"]


def write_waypoints(plan: dict, channel_map: ChannelMap, out, source: str = "plan",
                    ceiling_m: float = DEFAULT_CEILING_M) -> dict:
    """The QGC WPL 110 text file ArduPilot and Mission Planner read: the home point (the start),
    then :func:`mission_items`, tab-separated (the format has no room for metadata: a flight
    above the ceiling is said on stderr). Returns the ceiling report."""
    report = ceiling_report(plan, channel_map, ceiling_m, source)
    warn_ceiling(report, f"the mission {out}")
    items = mission_items(plan, channel_map, source)
    home = items[0]["params"]
    rows = ["QGC WPL 110", "\t".join(map(str, [0, 1, FRAME_GLOBAL, NAV_WAYPOINT, 0, 0, 0, 0, f"{home[4]:.8f}",
                                                f"{home[5]:.8f}", 0, 1]))]
    for number, item in enumerate(items, start=1):
        p = [0 if v is None else v for v in item["params"]]
        coordinates = [f"{p[4]:.8f}", f"{p[5]:.8f}", f"{p[6]:.2f}"] if item["frame"] == FRAME_GLOBAL_RELATIVE_ALT \
            else [p[4], p[5], p[6]]
        rows.append("\t".join(map(str, [number, 0, item["frame"], item["command"], *p[:4], *coordinates, 1])))
    write_text_atomic(out, "\n".join(rows) + "\n")
    return report


# ---- maps ----------------------------------------------------------------------------------------


def geotiff_layers(channel_map: ChannelMap, out: str | os.PathLike) -> list[tuple[int, str]]:
    """(layer, file) of :func:`write_geotiff`: the file itself for one altitude, else one file per
    layer, ``<stem>_<altitude>m<suffix>``."""
    if channel_map.nz == 1:
        return [(0, str(out))]
    out = Path(out)
    altitudes = channel_map.altitude_m
    for digits in range(6, 18):  # as %g prints them, with as many digits as keep every layer's name its own
        labels = [f"{a:.{digits}g}" for a in altitudes]
        if len(set(labels)) == len(labels):
            break
    return [(iz, str(out.with_name(f"{out.stem}_{label}m{out.suffix}"))) for iz, label in enumerate(labels)]


def write_geotiff(channel_map: ChannelMap, out: str | os.PathLike, *, immediate: bool = False) -> list[str]:
    """GeoTIFF(s) of a grid map in its projected CRS, the transform on the cells' edges: band 1
    SINR [dB], band 2 serving station (index into the ``stations`` tag), then the received power
    of each station [dBm]; ``NODATA`` where no station reaches. A layered map gets one file per
    layer (:func:`geotiff_layers`). Returns the files. ``immediate``: in place at once even inside
    an output transaction (to be read back by the same command)."""
    import rasterio
    from affine import Affine

    if not channel_map.is_grid:
        raise InputError("a map of receiver points is not a raster; only grid maps export to GeoTIFF")
    crs, _ = channel_map.place("a GeoTIFF")
    cell = channel_map.cell_m
    if not cell > 0:
        raise InputError("a single-cell map that does not record its cell size has no raster extent; a GeoTIFF "
                         "needs the cell size (trace a grid of at least two cells)")
    west, north = channel_map.projected_xy(channel_map.x_m[0] - cell / 2, channel_map.y_m[-1] + cell / 2)
    transform = Affine.translation(float(west), float(north)) @ Affine.scale(cell, -cell)
    names = [str(n) for n in channel_map.tx_names]
    written = []
    for iz, path in geotiff_layers(channel_map, out):
        sinr = channel_map.sinr_db_layers[iz]
        serving = channel_map.serving_layers[iz].astype(float)
        power = channel_map.power_layers_dbm[:, iz]
        bands = np.concatenate([sinr[None], np.where(serving >= 0, serving, -np.inf)[None], power])
        bands = np.where(np.isfinite(bands), bands, NODATA)[:, ::-1, :].astype(np.float32)  # rows from the north
        profile = {"driver": "GTiff", "height": channel_map.ny, "width": channel_map.nx, "count": len(bands),
                   "dtype": "float32", "crs": crs, "transform": transform, "nodata": NODATA, "compress": "deflate"}
        with atomic_path(path, suffix=".tif", immediate=immediate) as tmp:
            with rasterio.open(tmp, "w", **profile) as dataset:
                dataset.write(bands)
                descriptions = ["sinr_db", "serving_station", *[f"rx_power_dbm {n}" for n in names]]
                units = ["dB", "index into the stations tag", *["dBm"] * len(names)]
                for band, (text, unit) in enumerate(zip(descriptions, units), start=1):
                    dataset.set_band_description(band, text)
                    dataset.set_band_unit(band, unit)
                altitude = None if channel_map.altitude_m is None else float(channel_map.altitude_m[iz])
                dataset.update_tags(stations=",".join(names), altitude_above_ground_m=str(altitude),
                                    frequency_hz=str(channel_map.frequency_hz), source="sinroute",
                                    nodata_means="no station reaches the cell")
        written.append(path)
    return written


def plot_gis_view(tif: str | os.PathLike, plans: dict[str, dict], channel_map: ChannelMap, out_png) -> None:
    """What a GIS shows: the exported GeoTIFF's SINR band read back with rasterio and drawn on
    longitude and latitude axes, the plans' GeoJSON lines on top (their lon/lat as exported)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import rasterio
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    from maps.geo import WGS84

    with rasterio.open(tif) as dataset:
        crs = dataset.crs.to_string()
        # reprojected to WGS 84 (nearest cell), as a GIS draws a UTM raster on a lon/lat map
        with warnings.catch_warnings():  # rasterio's own use of Affine's old operator
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            transform, width, height = calculate_default_transform(dataset.crs, WGS84, dataset.width,
                                                                   dataset.height, *dataset.bounds)
        sinr = np.full((height, width), NODATA, dtype=np.float32)
        reproject(dataset.read(1), sinr, src_transform=dataset.transform, src_crs=dataset.crs, dst_transform=transform,
                  dst_crs=WGS84, resampling=Resampling.nearest, src_nodata=NODATA, dst_nodata=NODATA)
    west, north = transform.c, transform.f
    east, south = west + transform.a * width, north + transform.e * height
    fig, ax = plt.subplots(figsize=(7.8, 7.2), dpi=120)
    image = ax.imshow(np.ma.masked_equal(sinr, NODATA), extent=[west, east, south, north], origin="upper",
                      cmap="viridis", aspect=1.0 / np.cos(np.radians((south + north) / 2)))
    fig.colorbar(image, ax=ax, label="SINR [dB] (GeoTIFF band 1)", fraction=0.046, pad=0.03)
    collection = plans_geojson(plans, channel_map)
    for feature in collection["features"]:
        coordinates = np.asarray(feature["geometry"]["coordinates"])
        if feature["geometry"]["type"] == "LineString":
            ax.plot(coordinates[:, 0], coordinates[:, 1], linewidth=2, label=feature["properties"]["name"])
        else:
            ax.scatter([coordinates[0]], [coordinates[1]], s=120, marker="o" if "start" in
                       feature["properties"]["name"] else "*", c="orange", edgecolors="black", zorder=5)
    ax.set_xlabel("longitude [deg E]")
    ax.set_ylabel("latitude [deg N]")
    ax.set_title(f"{Path(tif).name} ({crs}) with {len(plans)} plans from the GeoJSON, in WGS 84")
    ax.legend(fontsize=7, loc="lower left")
    ax.ticklabel_format(useOffset=False)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

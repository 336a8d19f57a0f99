"""Placing cities on Earth: UTM zones, local frames and windows, all through pyproj.

A local frame is a projected CRS (``"EPSG:326zz"`` for UTM north, ``"EPSG:327zz"`` south)
shifted so that ``origin`` (easting, northing [m]) is (0, 0). Cities keep the CRS and the
origin so that results can be mapped back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import re

import numpy as np

from infra.errors import InputError
from infra.lazy import LazyModule

pyproj = LazyModule("pyproj")
shapely = LazyModule("shapely")

WGS84 = "EPSG:4326"


def utm_crs_for(lon_deg: float, lat_deg: float) -> str:
    """The UTM zone CRS (WGS 84) containing (lon, lat), with the Norway and Svalbard exceptions."""
    if not (-180.0 <= lon_deg <= 180.0 and -80.0 <= lat_deg <= 84.0):
        raise InputError(f"({lon_deg}, {lat_deg}) is outside the UTM range (lat -80..84, lon -180..180)")
    zone = int((lon_deg + 180.0) // 6.0) % 60 + 1
    if 56.0 <= lat_deg < 64.0 and 3.0 <= lon_deg < 12.0:
        zone = 32
    if 72.0 <= lat_deg < 84.0 and 0.0 <= lon_deg < 42.0:  # Svalbard: zones 31, 33, 35, 37
        zone = 31 if lon_deg < 9 else 33 if lon_deg < 21 else 35 if lon_deg < 33 else 37
    return f"EPSG:{32600 + zone if lat_deg >= 0 else 32700 + zone}"


@lru_cache(maxsize=32)
def transformer(src: str, dst: str) -> pyproj.Transformer:
    """A cached ``Transformer.from_crs(src, dst, always_xy=True)``."""
    return pyproj.Transformer.from_crs(src, dst, always_xy=True)


_WGS84_UTM = re.compile(r"EPSG:32[67](0[1-9]|[1-5][0-9]|60)")


def check_crs(crs: str, *, key: str = "--crs") -> str:
    """Normalise a CRS string ("EPSG:32632", "urn:ogc:def:crs:EPSG::32632", ...) or fail clearly.

    The WGS 84 UTM zones sinroute places cities in (EPSG:32601-32660 north, 32701-32760 south)
    are known without asking pyproj."""
    if isinstance(crs, str) and _WGS84_UTM.fullmatch(crs):
        return crs
    try:
        parsed = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError:
        raise InputError(f"unknown CRS {crs!r}", key=key) from None
    authority = parsed.to_authority()
    return f"{authority[0]}:{authority[1]}" if authority else parsed.to_wkt()


def check_frame(crs: str, origin: tuple[float, float], corners_xy_m, *, key: str = "meta.crs") -> str:
    """The normalised ``crs`` of a local frame, or the InputError saying why it cannot be one: a
    frame's CRS must be projected, in metres, and the frame's ``corners_xy_m`` ((n, 2) local
    coordinates [m], e.g. a map's corners) plus ``origin`` must lie on Earth (finite WGS 84
    longitudes and latitudes that project back to within a metre)."""
    crs = check_crs(crs, key=key)
    if not _WGS84_UTM.fullmatch(crs):
        parsed = pyproj.CRS.from_user_input(crs)
        units = {axis.unit_name for axis in parsed.axis_info}
        if not parsed.is_projected or not units <= {"metre", "meter"}:
            raise InputError(f"{crs} is not a projected CRS in metres (it is {'geographic' if parsed.is_geographic else parsed.type_name}); "
                             f"a map's frame is metres east and north of its origin in a projected CRS such as a "
                             f"UTM zone", key=key)
    xy = np.asarray(corners_xy_m, dtype=float).reshape(-1, 2) + np.asarray(origin, dtype=float)
    if not np.all(np.isfinite(xy)) or np.any(np.abs(xy) > 1e8):
        raise InputError(f"the origin {tuple(origin)} [m] puts the map beyond any projected CRS's extent", key="meta.origin")
    with np.errstate(all="ignore"):
        lon, lat = transformer(crs, WGS84).transform(xy[:, 0], xy[:, 1])
        back_e, back_n = transformer(WGS84, crs).transform(lon, lat)
    ok = np.all(np.isfinite(lon)) and np.all(np.isfinite(lat)) and np.all(np.abs(lat) <= 90) and \
        np.all(np.abs(lon) <= 180) and np.all(np.hypot(back_e - xy[:, 0], back_n - xy[:, 1]) < 1.0)
    if not ok:
        raise InputError(f"the origin {tuple(origin)} [m] puts the map off the Earth in {crs} (its corners have no "
                         f"longitude and latitude)", key="meta.origin")
    return crs


@dataclass(frozen=True)
class LocalFrame:
    """A projected CRS and the origin [m] in it that becomes (0, 0)."""

    crs: str
    origin: tuple[float, float]

    def from_crs(self, src: str, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates in ``src`` -> local frame [m]."""
        if src == self.crs:
            e, n = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        else:
            e, n = transformer(src, self.crs).transform(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return np.asarray(e) - self.origin[0], np.asarray(n) - self.origin[1]

    def geometry_from_crs(self, src: str, geometry):
        """A shapely geometry in ``src`` -> local frame [m]."""

        def convert(coords):
            e, n = self.from_crs(src, coords[:, 0], coords[:, 1])
            return np.column_stack([e, n])

        return shapely.transform(geometry, convert)


def frame_for_lonlat(lon_deg: float, lat_deg: float, origin=None) -> LocalFrame:
    """UTM frame of (lon, lat), origin there unless ``origin`` (easting, northing) is given."""
    crs = utm_crs_for(lon_deg, lat_deg)
    if origin is None:
        e, n = transformer(WGS84, crs).transform(lon_deg, lat_deg)
        origin = (float(e), float(n))
    return LocalFrame(crs, (float(origin[0]), float(origin[1])))


@dataclass(frozen=True)
class Window:
    """A study window: a lon/lat box, or a centre and a side in metres."""

    bbox: tuple[float, float, float, float] | None = None  # lon_min, lat_min, lon_max, lat_max
    center: tuple[float, float] | None = None  # lon, lat
    size_m: float | None = None

    def __post_init__(self):
        if self.bbox is not None:
            lon0, lat0, lon1, lat1 = self.bbox
            if not (-180 <= lon0 < lon1 <= 180 and -90 <= lat0 < lat1 <= 90):
                raise InputError(
                    f"{','.join(map(str, self.bbox))}: needs lon_min < lon_max in -180..180 and "
                    "lat_min < lat_max in -90..90",
                    key="--bbox",
                )
        if self.center is not None:
            lon, lat = self.center
            if not (-180 <= lon <= 180 and -90 <= lat <= 90):
                raise InputError(f"{lon},{lat}: lon must be in -180..180, lat in -90..90", key="--center")
            if self.size_m is None or not (math.isfinite(self.size_m) and self.size_m > 0):
                raise InputError(f"must be a positive number of metres with --center, got {self.size_m}", key="--size-m")

    def centre_lonlat(self) -> tuple[float, float]:
        if self.center is not None:
            return self.center
        lon0, lat0, lon1, lat1 = self.bbox
        return ((lon0 + lon1) / 2, (lat0 + lat1) / 2)

    def polygon_in(self, frame: LocalFrame) -> "shapely.Polygon":
        """The window as a polygon in the local frame [m]."""
        from shapely.geometry import box

        if self.center is not None:
            cx, cy = frame.from_crs(WGS84, [self.center[0]], [self.center[1]])
            half = self.size_m / 2
            return box(cx[0] - half, cy[0] - half, cx[0] + half, cy[0] + half)
        lon0, lat0, lon1, lat1 = self.bbox
        ring = box(lon0, lat0, lon1, lat1).segmentize(max(lon1 - lon0, lat1 - lat0) / 16)
        return frame.geometry_from_crs(WGS84, ring)

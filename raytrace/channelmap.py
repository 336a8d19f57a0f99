"""`ChannelMap`: received power from every base station over a flight grid.

The one contract between channel sources (the tracer, InSite imports) and the planner.
Stored: powers, geometry, radio settings and ``meta``; derived on demand and never stored:
``sinr_db`` and ``serving``, computed in linear watts:

    SINR = P_serving / (noise + sum of the other stations' powers)
    serving = the station of highest SINR (= of highest received power), -1 where none reaches.

A map holds one flight altitude (``rx_power_dbm`` of shape (num_tx, ny, nx)) or several
altitude layers ((num_tx, nz, ny, nx), with ``altitude_m`` (nz,) the layers' heights above the
ground, increasing). The derived arrays have the power's shape without the transmitter axis;
``sinr_db_layers`` and ``serving_layers`` are always (nz, ny, nx), so that code for layered
maps serves single-altitude maps as the nz = 1 case.

Files: schema version 2 adds ``altitude_m``; files of version 1 (single altitude, no
``altitude_m``) still load.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from infra.errors import InputError, is_finite_number
from infra.fileio import atomic_path, json_safe, read_npz, require_file

from .physics import dbm_to_w, w_to_dbm

SCHEMA_VERSION = 2
#: Schema versions this sinroute reads (1: before altitude layers).
READABLE_SCHEMA_VERSIONS = (1, 2)
#: Most altitude layers of one map.
MAX_LAYERS = 64
_ARRAY_FIELDS = ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_names", "tx_xyz_m", "tx_power_dbm")
_SCALAR_FIELDS = ("frequency_hz", "bandwidth_hz", "noise_figure_db", "noise_dbm")

#: What a channel map may hold (a NaN or an absurd power makes costs, hence planning, meaningless).
LIMITS = {
    "coordinate_m": 1e7,
    "rx_power_dbm": 100.0,
    "tx_power_dbm": (-100.0, 100.0),
    "frequency_hz": (1e6, 1e12),
    "bandwidth_hz": (0.0, 1e12),
    "noise_figure_db": (0.0, 50.0),
    "noise_dbm": (-300.0, 100.0),
}


#: Most cells of one layer of a channel map (a 2,000 x 2,000 grid; a 25 km² city at 2.5 m).
MAX_CELLS = 4_000_000
#: Most transmitters of one map.
MAX_TX = 10_000
#: Most bytes of one map's received powers (64 M values: a 1,000 x 1,000 grid of 64 sectors, or
#: 200 x 200 cells in 7 layers of 200 sectors), and most cells of all its layers together: the
#: most a planner's graph of a map can hold.
MAX_POWER_BYTES = 512 * 2 ** 20
MAX_MAP_CELLS = 16_000_000
#: The members a channel map file may hold.
_FILE_FIELDS = frozenset(("x_m", "y_m", "z_m", "rx_power_dbm", "tx_names", "tx_xyz_m", "tx_power_dbm", "frequency_hz",
                          "bandwidth_hz", "noise_figure_db", "noise_dbm", "schema_version", "meta", "points_xyz_m",
                          "altitude_m", "blocked"))


def _check_headers(headers: dict) -> None:
    """Refuse, from the ``.npy`` headers alone (``{name: (shape, dtype)}``), a file whose arrays
    disagree with each other, hold members that are no field of a channel map, or exceed
    :data:`MAX_CELLS`, :data:`MAX_LAYERS`, :data:`MAX_TX` or :data:`MAX_POWER_BYTES`, before any of
    its data is read (a header may declare gigabytes that a few bytes of a zip hold)."""
    unknown = sorted(set(headers) - _FILE_FIELDS)
    if unknown:
        raise InputError(f"member {unknown[0]!r} is no field of a channel map (fields: {', '.join(sorted(_FILE_FIELDS))})",
                         key=unknown[0])

    def shape(name):
        return headers[name][0] if name in headers else None

    for name in ("x_m", "y_m", "tx_names"):
        if shape(name) is not None and len(shape(name)) != 1:
            raise InputError(f"must be one-dimensional, its header declares shape {shape(name)}", key=name)
    nx, ny = (shape(n)[0] if shape(n) else 0 for n in ("x_m", "y_m"))
    num_tx = shape("tx_names")[0] if shape("tx_names") else 0
    if nx * ny > MAX_CELLS:
        raise InputError(f"declares a {nx} x {ny} grid; a channel map holds at most {MAX_CELLS:,} cells per layer",
                         key="x_m")
    if num_tx > MAX_TX:
        raise InputError(f"declares {num_tx} transmitters; at most {MAX_TX:,}", key="tx_names")
    power = shape("rx_power_dbm")
    if power is not None:
        nz = power[1] if len(power) == 4 else 1
        if len(power) not in (3, 4) or power[0] != num_tx or power[-2:] != (ny, nx) or nz > MAX_LAYERS:
            raise InputError(f"declares shape {power}; the map's axes and stations need ({num_tx}, {ny}, {nx}) or "
                             f"({num_tx}, nz, {ny}, {nx}) with nz at most {MAX_LAYERS}", key="rx_power_dbm")
        cells = nz * ny * nx
        if cells > MAX_MAP_CELLS:
            raise InputError(f"declares {nz} layers of {ny} x {nx} cells ({cells:,}); a channel map holds at most "
                             f"{MAX_MAP_CELLS:,} cells in all its layers", key="rx_power_dbm")
        power_bytes = _size(power) * headers["rx_power_dbm"][1].itemsize
        if power_bytes > MAX_POWER_BYTES:
            raise InputError(f"declares {power_bytes / 2 ** 20:.0f} MiB of received powers {power}; a channel map "
                             f"holds at most {MAX_POWER_BYTES / 2 ** 20:g} MiB of them", key="rx_power_dbm")
        for name, allowed in (("blocked", (power[1:],)), ("z_m", ((), (ny, nx), (nz,), (nz, ny, nx))),
                              ("altitude_m", ((nz,),)), ("tx_xyz_m", ((num_tx, 3),)), ("tx_power_dbm", ((num_tx,),)),
                              ("points_xyz_m", ((nx, 3),))):
            if shape(name) is not None and shape(name) not in allowed and (
                    name != "z_m" or _size(shape(name)) > cells):
                raise InputError(f"declares shape {shape(name)}; this map's axes allow {' or '.join(map(str, allowed))}",
                                 key=name)
    for name in (*_SCALAR_FIELDS, "schema_version", "meta"):
        if shape(name) not in (None, ()):
            raise InputError(f"must be a single value, its header declares shape {shape(name)}", key=name)
    if "meta" in headers and headers["meta"][1].itemsize > 64 * 2 ** 20:
        raise InputError("is larger than 64 MiB of JSON", key="meta")


def _size(shape) -> int:
    count = 1
    for n in shape:
        count *= int(n)
    return count


def _write_npz(path: Path, arrays: dict) -> None:
    """``numpy.savez_compressed``, but with every member dated 1980-01-01 (numpy stamps the time
    of writing), so that the same map always gives the same bytes, whichever process wrote it."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as archive:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def _float_array(value, name: str) -> np.ndarray:
    """``value`` as a float array; an InputError naming ``name`` if it is not real numbers (complex
    numbers, dates, text and objects are refused, not cast)."""
    raw = np.asarray(value) if not isinstance(value, np.ndarray) else value
    if raw.dtype.kind == "b":
        raise InputError("must be an array of real numbers, got true/false values", key=name)
    if raw.dtype.kind not in "iuf" and not (raw.dtype.kind == "O" and raw.size == 0):
        raise InputError(f"must be an array of real numbers, got {raw.dtype}", key=name)
    try:
        array = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise InputError("must be an array of numbers", key=name) from None
    return array


def _float_scalar(value, name: str) -> float:
    """``value`` (a number or a 0-d array) as a float; an InputError naming ``name`` otherwise."""
    array = np.asarray(value)
    if array.ndim != 0 or array.dtype.kind not in "biuf":
        raise InputError(f"must be a single number, got {array.dtype} of shape {array.shape}", key=name)
    return float(array)


@dataclass(frozen=True, eq=False)
class ChannelMap:
    """Received power of every transmitter over a regular grid of receivers.

    Attributes
    ----------
    x_m : (nx,) float
        Cell-centre x coordinates [m], increasing and evenly spaced.
    y_m : (ny,) float
        Cell-centre y coordinates [m], increasing and evenly spaced.
    z_m : float, (ny, nx), (nz,) or (nz, ny, nx) float
        Receiver height [m] in the map's frame: one value, or per cell where receivers follow
        the terrain; on a layered map one value per layer, or per layer and cell.
    rx_power_dbm : (num_tx, ny, nx) or (num_tx, nz, ny, nx) float
        Received power [dBm]; ``-inf`` where no path reaches.
    tx_names : (num_tx,) str
    tx_xyz_m : (num_tx, 3) float
        Transmitter positions [m].
    tx_power_dbm : (num_tx,) float
        Transmit powers [dBm].
    frequency_hz, bandwidth_hz : float
        Carrier and receiver bandwidth [Hz].
    noise_figure_db : float
        Receiver noise figure [dB].
    noise_dbm : float
        Receiver noise power [dBm] (k T B plus the noise figure).
    meta : dict
        Source (``raytrace`` or ``insite``), settings, CRS, origin, provenance.
    points_xyz_m : (num_points, 3) float or None
        Receivers that do not form a grid (an InSite route or scattered points) [m]. Then the
        map has ny = 1, nx = num_points, ``x_m`` is the receiver index 0..num_points-1 and
        ``y_m`` is [0]; :attr:`is_grid` is False and the planner refuses the map.
    altitude_m : (nz,) float or None
        Heights of the altitude layers above the ground [m], increasing; required on a layered
        map, optional (one value) on a single-altitude one, None where unknown (an InSite grid
        given in absolute heights).
    blocked : bool array shaped as :attr:`sinr_db`, or None
        Cells a UAV cannot fly through: the receiver lies inside or under a building (the
        tracer's roofs above it). None: every cell is open (sources that do not know).
    """

    x_m: np.ndarray
    y_m: np.ndarray
    z_m: np.ndarray
    rx_power_dbm: np.ndarray
    tx_names: np.ndarray
    tx_xyz_m: np.ndarray
    tx_power_dbm: np.ndarray
    frequency_hz: float
    bandwidth_hz: float
    noise_figure_db: float
    noise_dbm: float
    meta: dict = field(default_factory=dict)
    points_xyz_m: np.ndarray | None = None
    altitude_m: np.ndarray | None = None
    blocked: np.ndarray | None = None

    def __post_init__(self):
        set_ = object.__setattr__
        for name in ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_xyz_m", "tx_power_dbm"):
            set_(self, name, _float_array(getattr(self, name), name))
        set_(self, "tx_xyz_m", self.tx_xyz_m.reshape(-1, 3) if self.tx_xyz_m.size % 3 == 0 else self.tx_xyz_m)
        set_(self, "tx_names", np.asarray(self.tx_names, dtype=str).reshape(-1))
        for name in _SCALAR_FIELDS:
            set_(self, name, _float_scalar(getattr(self, name), name))
        if self.altitude_m is not None:
            set_(self, "altitude_m", _float_array(self.altitude_m, "altitude_m").reshape(-1))
        if self.blocked is not None:
            blocked = np.asarray(self.blocked)
            if blocked.dtype.kind not in "bui":
                raise InputError("must be true/false per cell", key="blocked")
            set_(self, "blocked", blocked.astype(bool))
        if not isinstance(self.meta, dict):
            raise InputError(f"must be a JSON object, got {type(self.meta).__name__}", key="meta")
        self._check()

    def _check(self) -> None:
        """Shapes agree and every number is finite and in range (see :data:`LIMITS`)."""
        num_tx, ny, nx = self.num_tx, len(self.y_m), len(self.x_m)
        if num_tx < 1:
            raise InputError("a channel map needs at least one transmitter", key="tx_names")
        names = self.tx_names.tolist()
        if len(set(names)) != len(names) or any(not n.strip() or not n.isprintable() for n in names):
            raise InputError("transmitter names must be non-empty, printable and distinct", key="tx_names")
        layered = self.rx_power_dbm.ndim == 4
        nz = self.rx_power_dbm.shape[1] if layered else 1
        if self.rx_power_dbm.shape not in ((num_tx, ny, nx), (num_tx, nz, ny, nx)):
            raise InputError(
                f"has shape {self.rx_power_dbm.shape}, expected (num_tx, ny, nx) = {(num_tx, ny, nx)} or, with "
                f"altitude layers, (num_tx, nz, ny, nx)", key="rx_power_dbm")
        if layered and not 1 <= nz <= MAX_LAYERS:
            raise InputError(f"a map holds 1 to {MAX_LAYERS} altitude layers, got {nz}", key="rx_power_dbm")
        if layered and self.altitude_m is None:
            raise InputError("a layered map needs the layers' heights above the ground", key="altitude_m")
        if self.altitude_m is not None:
            alt = self.altitude_m
            if alt.shape != (nz,) or not np.all(np.isfinite(alt)) or np.any(alt <= 0) or np.any(np.diff(alt) <= 0) \
                    or np.any(alt > LIMITS["coordinate_m"]):
                raise InputError(f"must be {nz} increasing heights above the ground, > 0 m, one per layer; got "
                                 f"{np.round(alt, 3).tolist()}", key="altitude_m")
        if self.tx_xyz_m.shape != (num_tx, 3) or self.tx_power_dbm.shape != (num_tx,):
            raise InputError("tx_names, tx_xyz_m and tx_power_dbm disagree on the number of transmitters",
                             key="tx_xyz_m")
        allowed_z = ((), (nz,), (nz, ny, nx)) if layered else ((), (ny, nx))
        if self.z_m.shape not in allowed_z:
            raise InputError(f"must have one of the shapes {allowed_z}, got {self.z_m.shape}", key="z_m")
        for name, axis in (("x_m", self.x_m), ("y_m", self.y_m)):
            if axis.ndim != 1 or len(axis) == 0 or not np.all(np.isfinite(axis)) or np.any(np.diff(axis) <= 0):
                raise InputError("must be a non-empty increasing 1-D array of finite coordinates [m]", key=name)
            if np.any(np.abs(axis) > LIMITS["coordinate_m"]):
                raise InputError(f"coordinates must lie within +-{LIMITS['coordinate_m']:g} m", key=name)
        if not np.all(np.isfinite(self.z_m)) or np.any(np.abs(self.z_m) > LIMITS["coordinate_m"]):
            raise InputError(f"must be finite and within +-{LIMITS['coordinate_m']:g} m", key="z_m")
        if self.points_xyz_m is not None:
            set_ = object.__setattr__
            points = _float_array(self.points_xyz_m, "points_xyz_m")
            if points.size % 3:
                raise InputError("must have three coordinates per receiver point", key="points_xyz_m")
            set_(self, "points_xyz_m", points.reshape(-1, 3))
            if ny != 1 or len(self.points_xyz_m) != nx or layered:
                raise InputError("a points map has one layer, ny = 1 and one points_xyz_m row per receiver",
                                 key="points_xyz_m")
            if not np.all(np.isfinite(self.points_xyz_m)):
                raise InputError("receiver points must have finite coordinates [m]", key="points_xyz_m")
        if self.blocked is not None and self.blocked.shape != self.rx_power_dbm.shape[1:]:
            raise InputError(f"must have the shape {self.rx_power_dbm.shape[1:]} of one layer set of cells, got "
                             f"{self.blocked.shape}", key="blocked")
        power = self.rx_power_dbm
        if np.any(np.isnan(power)) or np.any(power == np.inf):
            raise InputError("holds NaN or +inf; use -inf for 'no path'", key="rx_power_dbm")
        top = float(np.max(power, initial=-np.inf))
        if top > LIMITS["rx_power_dbm"]:
            raise InputError(f"holds {top:g} dBm; received powers must be at most {LIMITS['rx_power_dbm']:g} dBm "
                             f"(-inf for 'no path')", key="rx_power_dbm")
        # unknown transmitter positions and powers (an InSite export without its .txrx) are NaN
        if np.any(np.isinf(self.tx_xyz_m)) or np.any(np.abs(np.nan_to_num(self.tx_xyz_m)) > LIMITS["coordinate_m"]):
            raise InputError(f"must be finite (NaN where unknown) and within +-{LIMITS['coordinate_m']:g} m",
                             key="tx_xyz_m")
        low, high = LIMITS["tx_power_dbm"]
        known = self.tx_power_dbm[~np.isnan(self.tx_power_dbm)]
        if np.any((known < low) | (known > high)) or np.any(np.isinf(known)):
            raise InputError(f"must be between {low:g} and {high:g} dBm (NaN where unknown)", key="tx_power_dbm")
        for name in _SCALAR_FIELDS:
            low, high = LIMITS[name]
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise InputError(f"must be a finite number from {low:g} to {high:g}, got {value!r}", key=name)
        if self.bandwidth_hz <= 0 or self.bandwidth_hz > self.frequency_hz:
            raise InputError(f"must be > 0 and at most the carrier frequency, got {self.bandwidth_hz!r}",
                             key="bandwidth_hz")

    # ---- shape ---------------------------------------------------------------------------

    @property
    def num_tx(self) -> int:
        return int(len(self.tx_names))

    @property
    def nx(self) -> int:
        return int(len(self.x_m))

    @property
    def ny(self) -> int:
        return int(len(self.y_m))

    # ---- where on Earth --------------------------------------------------------------------

    def meta_value(self, *keys: str, kind=None, default=None):
        """``meta[keys[0]][keys[1]]...`` where every level is an object and the value is of
        ``kind`` (a type or tuple of types, any when None); ``default`` otherwise. ``meta`` is
        free-form JSON a file brings, so every reader of it goes through here."""
        value = self.meta
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                return default
            value = value[key]
        if kind is not None and (not isinstance(value, kind) or isinstance(value, bool) and bool not in (
                kind if isinstance(kind, tuple) else (kind,))):
            return default
        return value

    @property
    def crs(self) -> str | None:
        """The projected CRS of the map's frame (``"EPSG:32632"``), None where unknown."""
        return self.meta_value("crs", kind=str) or None

    @property
    def origin(self) -> tuple[float, float] | None:
        """The frame's (0, 0) in :attr:`crs` [m], None where unknown."""
        origin = self.meta_value("origin", kind=list)
        if not (isinstance(origin, list) and len(origin) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin)):
            return None
        return float(origin[0]), float(origin[1])

    def place(self, what: str = "this export") -> tuple[str, tuple[float, float]]:
        """(crs, origin) of the map, or the InputError saying that ``what`` needs a place."""
        if self.crs is None or self.origin is None:
            raise InputError(f"the map does not know where on Earth it lies (no CRS and origin in its meta), which "
                             f"{what} needs: trace a city with a place (OSM, GeoJSON, an InSite project with its "
                             f"longitude and latitude, the pisa-like preset) or trace it with --origin-lonlat LON,LAT")
        from maps.geo import check_frame

        corners = [[x, y] for x in (self.x_m[0], self.x_m[-1]) for y in (self.y_m[0], self.y_m[-1])]
        return check_frame(self.crs, self.origin, corners), self.origin

    def projected_xy(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """Local coordinates [m] -> easting, northing in :attr:`crs` [m]."""
        _, (e0, n0) = self.place()
        return np.asarray(x_m, dtype=float) + e0, np.asarray(y_m, dtype=float) + n0

    def lonlat(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """Local coordinates [m] -> WGS 84 longitude, latitude [deg] (pyproj)."""
        from maps.geo import WGS84, transformer

        crs, _ = self.place()
        east, north = self.projected_xy(x_m, y_m)
        lon, lat = transformer(crs, WGS84).transform(east, north)
        return np.asarray(lon), np.asarray(lat)

    @property
    def nz(self) -> int:
        """Number of altitude layers (1 for a single-altitude map)."""
        return int(self.rx_power_dbm.shape[1]) if self.rx_power_dbm.ndim == 4 else 1

    @property
    def is_layered(self) -> bool:
        """Whether the powers have a layer axis (even one of length 1)."""
        return self.rx_power_dbm.ndim == 4

    @property
    def power_layers_dbm(self) -> np.ndarray:
        """(num_tx, nz, ny, nx) received power [dBm] (a view; nz = 1 for a single altitude)."""
        return self.rx_power_dbm if self.is_layered else self.rx_power_dbm[:, None]

    @property
    def z_layers_m(self) -> np.ndarray:
        """(nz, ny, nx) receiver heights in the map's frame [m]."""
        z = self.z_m
        if self.is_layered:
            z = z if z.ndim != 1 else z[:, None, None]
            return np.broadcast_to(z, (self.nz, self.ny, self.nx))
        return np.broadcast_to(z, (self.ny, self.nx))[None]

    def layer(self, iz: int) -> ChannelMap:
        """The single-altitude map of layer ``iz``."""
        if not 0 <= iz < self.nz:
            raise InputError(f"layer {iz} does not exist (iz 0..{self.nz - 1})", key="iz")
        if not self.is_layered:
            return self
        z = self.z_m if self.z_m.ndim == 0 else self.z_m[iz]
        return replace(self, rx_power_dbm=self.rx_power_dbm[:, iz], z_m=z, altitude_m=self.altitude_m[iz:iz + 1],
                       blocked=None if self.blocked is None else self.blocked[iz],
                       meta={**self.meta, "layer": {"iz": int(iz), "altitude_m": float(self.altitude_m[iz])}})

    def layer_at(self, altitude_m: float) -> int:
        """Index of the layer ``altitude_m`` above the ground (within 1 cm), or an InputError
        listing the layers."""
        if self.altitude_m is None:
            raise InputError("this map does not know its altitude above the ground", key="--altitude-m")
        close = np.flatnonzero(np.abs(self.altitude_m - altitude_m) <= 0.01)
        if len(close) == 0:
            raise InputError(f"no layer at {altitude_m:g} m; the map's layers are at "
                             f"{', '.join(f'{a:g}' for a in self.altitude_m)} m", key="--altitude-m")
        return int(close[0])

    @classmethod
    def stack_layers(cls, maps: list[ChannelMap], meta: dict | None = None) -> ChannelMap:
        """One layered map from single-altitude maps of the same grid and stations, ordered by
        their ``altitude_m``."""
        if not maps:
            raise InputError("no layers to stack")
        first = maps[0]
        for m in maps:
            if m.is_layered or m.altitude_m is None or not m.is_grid:
                raise InputError("only single-altitude grid maps with a known altitude can be stacked")
            if m.nx != first.nx or m.ny != first.ny or not (np.allclose(m.x_m, first.x_m, atol=1e-3)
                                                          and np.allclose(m.y_m, first.y_m, atol=1e-3)):
                raise InputError("the layers do not share one x-y grid")
            if m.tx_names.tolist() != first.tx_names.tolist():
                raise InputError("the layers do not have the same transmitters")
        order = np.argsort([float(m.altitude_m[0]) for m in maps], kind="stable")
        maps = [maps[i] for i in order]
        z = np.stack([np.broadcast_to(m.z_m, (first.ny, first.nx)) for m in maps])
        z = z[:, 0, 0].copy() if np.ptp(z, axis=(1, 2)).max() < 1e-9 else z
        blocked = None
        if any(m.blocked is not None for m in maps):
            blocked = np.stack([np.zeros((first.ny, first.nx), bool) if m.blocked is None else m.blocked for m in maps])
        return replace(first, rx_power_dbm=np.stack([m.rx_power_dbm for m in maps], axis=1), z_m=z, blocked=blocked,
                       altitude_m=np.array([float(m.altitude_m[0]) for m in maps]),
                       meta=meta if meta is not None else first.meta)

    @property
    def cell_m(self) -> float:
        """Cell side [m] (spacing of ``x_m``; equal to that of ``y_m`` on a square grid). A
        single-cell map has no spacing: its scenario's ``grid.cell_m`` where the tracer recorded
        it, else 0."""
        for axis in (self.x_m, self.y_m):
            if len(axis) > 1:
                return float(axis[1] - axis[0])
        cell = self.meta_value("scenario", "grid", "cell_m", kind=(int, float))
        return float(cell) if is_finite_number(cell) and 0 < cell <= LIMITS["coordinate_m"] else 0.0

    def grid_signature(self) -> dict:
        """What a policy trained on this map depends on: the grid's cells (``nx``, ``ny``) and
        their size ``cell_m`` [m], the altitude layers (``altitude_m`` [m], None where unknown)
        and the number of stations ``num_tx``. Two maps with the same signature give
        observations of the same meaning (:func:`planner.env_config.check_trained_map`)."""
        return {"nx": self.nx, "ny": self.ny, "cell_m": round(self.cell_m, 6),
                "altitude_m": None if self.altitude_m is None else [round(float(a), 3) for a in self.altitude_m],
                "num_tx": self.num_tx}

    def channels_sha256(self) -> str:
        """SHA-256 of what planning sees: the grid, the received powers, the closed cells and the
        stations (not ``meta``), so that a map traced again with the same result has the same digest."""
        import hashlib

        digest = hashlib.sha256()
        for array in (self.x_m, self.y_m, self.rx_power_dbm, self.blocked_layers, self.tx_xyz_m, self.tx_power_dbm,
                      np.array([self.noise_dbm])):
            array = np.ascontiguousarray(array)
            digest.update(f"{array.dtype.str}{array.shape}".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()

    @property
    def is_grid(self) -> bool:
        """Whether the receivers form a grid (False for scattered points or a route)."""
        return self.points_xyz_m is None

    @property
    def is_square_grid(self) -> bool:
        """Whether both axes are evenly spaced with the same step (what the planner needs)."""
        if not self.is_grid:
            return False
        steps = np.concatenate([np.diff(self.x_m), np.diff(self.y_m)])
        # files print coordinates with a few significant digits (InSite: about 6), hence 0.1 % of a cell
        return bool(len(steps) == 0 or np.allclose(steps, steps[0], rtol=0.0, atol=1e-3 * abs(steps[0])))

    def subsample(self, step: int) -> "ChannelMap":
        """Every ``step``-th cell along x and y of a grid map (the first cell kept): a coarser
        flight grid over the same channels, e.g. for planning on a 2.5 m InSite grid."""
        if not self.is_grid:
            raise InputError("only a grid map can be subsampled (this one holds scattered points)")
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
            raise InputError(f"the step must be a positive integer, got {step!r}")
        z = self.z_m if self.z_m.ndim < 2 else self.z_m[..., ::step, ::step]
        return replace(self, x_m=self.x_m[::step], y_m=self.y_m[::step], z_m=z,
                       rx_power_dbm=self.rx_power_dbm[..., ::step, ::step],
                       blocked=None if self.blocked is None else self.blocked[..., ::step, ::step],
                       meta={**self.meta, "subsampled": {"step": int(step), "from": [self.nx, self.ny]}})

    # ---- derived -------------------------------------------------------------------------

    @cached_property
    def rx_power_w(self) -> np.ndarray:
        """Received power [W], shaped as ``rx_power_dbm``."""
        return dbm_to_w(self.rx_power_dbm)

    @cached_property
    def noise_w(self) -> float:
        """Noise power [W]."""
        return float(dbm_to_w(self.noise_dbm))

    @cached_property
    def serving(self) -> np.ndarray:
        """(ny, nx) or (nz, ny, nx) int: index of the serving station (highest SINR), -1 where
        none reaches."""
        power_w = self.rx_power_w
        best = np.argmax(power_w, axis=0)
        return np.where(power_w.max(axis=0) > 0, best, -1).astype(np.int64)

    @cached_property
    def sinr_db(self) -> np.ndarray:
        """(ny, nx) or (nz, ny, nx) SINR of the serving station [dB]; -inf where none reaches."""
        return w_to_dbm(self.sinr_linear) - 30.0

    @cached_property
    def sinr_linear(self) -> np.ndarray:
        """SINR of the serving station (linear ratio), shaped as :attr:`sinr_db`; 0 where none reaches."""
        power_w = self.rx_power_w
        best_w = power_w.max(axis=0)
        interference_w = power_w.sum(axis=0) - best_w
        return best_w / (self.noise_w + interference_w)

    @property
    def sinr_db_layers(self) -> np.ndarray:
        """(nz, ny, nx) SINR [dB] (nz = 1 for a single altitude)."""
        return self.sinr_db.reshape(self.nz, self.ny, self.nx)

    @property
    def serving_layers(self) -> np.ndarray:
        """(nz, ny, nx) serving station (nz = 1 for a single altitude)."""
        return self.serving.reshape(self.nz, self.ny, self.nx)

    @property
    def blocked_layers(self) -> np.ndarray:
        """(nz, ny, nx) bool: cells a UAV cannot fly through (all False when unknown)."""
        if self.blocked is None:
            return np.zeros((self.nz, self.ny, self.nx), dtype=bool)
        return self.blocked.reshape(self.nz, self.ny, self.nx)

    def summary(self) -> dict:
        """JSON-ready description, as ``sinroute info`` prints it; a layered map also lists its
        layers with their SINR and coverage."""
        sinr = self.sinr_db
        finite = sinr[np.isfinite(sinr)]
        out = {
            "kind": "channel_map",
            "source": self.meta_value("source"),
            "layout": "grid" if self.is_grid else f"{self.nx} points (not a grid)",
            "grid": {
                "nx": self.nx,
                "ny": self.ny,
                "cell_m": self.cell_m,
                "x_range_m": [float(self.x_m[0]), float(self.x_m[-1])],
                "y_range_m": [float(self.y_m[0]), float(self.y_m[-1])],
                "z_m": float(self.z_m) if self.z_m.ndim == 0 else [float(self.z_m.min()), float(self.z_m.max())],
                "nz": self.nz,
                "altitude_m": None if self.altitude_m is None else [float(a) for a in self.altitude_m],
            },
            "num_tx": self.num_tx,
            "tx_names": self.tx_names.tolist(),
            "frequency_hz": self.frequency_hz,
            "bandwidth_hz": self.bandwidth_hz,
            "noise_dbm": round(self.noise_dbm, 3),
            "sinr_db": (
                {
                    "min": round(float(finite.min()), 3),
                    "median": round(float(np.median(finite)), 3),
                    "max": round(float(finite.max()), 3),
                }
                if finite.size
                else None
            ),
            "cells_without_coverage": int(np.sum(self.serving < 0)),
            "cells_inside_buildings": int(self.blocked_layers.sum()),
            "serving_cells": {str(n): int(np.sum(self.serving == i)) for i, n in enumerate(self.tx_names)},
        }
        if self.is_layered:
            layers = []
            for iz in range(self.nz):
                s = self.sinr_db_layers[iz]
                f = s[np.isfinite(s)]
                layers.append({"iz": iz, "altitude_m": float(self.altitude_m[iz]),
                               "sinr_db_median": round(float(np.median(f)), 3) if f.size else None,
                               "sinr_db_p10": round(float(np.quantile(f, 0.1)), 3) if f.size else None,
                               "cells_without_coverage": int(np.sum(self.serving_layers[iz] < 0)),
                               "cells_inside_buildings": int(self.blocked_layers[iz].sum())})
            out["layers"] = layers
        return out

    # ---- files ---------------------------------------------------------------------------

    def save(self, path: str | os.PathLike, *, immediate: bool = False) -> Path:
        """Write to ``path`` (.npz, or ``-`` for standard output, or a special file such as
        ``/dev/null`` or a FIFO), atomically; ``immediate``: in place at once even inside an
        output transaction (another process is about to read it)."""
        from infra.fileio import is_special

        if str(path) != "-" and not is_special(path) and Path(path).suffix.lower() != ".npz":
            raise InputError("a channel map is saved as .npz", source=str(path))
        path = Path(path)
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        arrays.update({name: np.float64(getattr(self, name)) for name in _SCALAR_FIELDS})
        arrays["schema_version"] = np.int64(SCHEMA_VERSION)
        arrays["meta"] = np.array(json.dumps(json_safe(self.meta), sort_keys=True, allow_nan=False))
        if self.points_xyz_m is not None:
            arrays["points_xyz_m"] = self.points_xyz_m
        if self.altitude_m is not None:
            arrays["altitude_m"] = self.altitude_m
        if self.blocked is not None:
            arrays["blocked"] = self.blocked
        with atomic_path(path, immediate=immediate, suffix=".npz") as tmp:
            _write_npz(tmp, arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ChannelMap":
        """Read a channel map written by :meth:`save`; every field is checked as on construction."""
        path = require_file(path)
        contents = read_npz(path, _check_headers, what="channel map .npz")
        if "schema_version" not in contents:
            raise InputError("not a sinroute channel map (no schema_version)", source=str(path))
        version = contents["schema_version"]
        if version.ndim != 0 or version.dtype.kind not in "iu":
            raise InputError(f"schema_version must be one integer, got {version.dtype} of shape {version.shape}",
                             source=str(path))
        if int(version) not in READABLE_SCHEMA_VERSIONS:
            raise InputError(
                f"schema_version {int(version)} is not supported (this sinroute reads "
                f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))})", source=str(path))
        missing = [n for n in (*_ARRAY_FIELDS, *_SCALAR_FIELDS, "meta") if n not in contents]
        if missing:
            raise InputError(f"missing field(s): {', '.join(missing)}", source=str(path))
        kwargs = {name: contents[name] for name in (*_ARRAY_FIELDS, *_SCALAR_FIELDS)}
        kwargs["points_xyz_m"] = contents.get("points_xyz_m")
        if int(version) >= 2:
            kwargs["altitude_m"] = contents.get("altitude_m")
            kwargs["blocked"] = contents.get("blocked")
        elif kwargs["rx_power_dbm"].ndim != 3:
            raise InputError("a schema_version 1 map has rx_power_dbm of shape (num_tx, ny, nx)", source=str(path))
        meta = contents["meta"]
        if meta.ndim != 0 or meta.dtype.kind != "U":
            raise InputError("meta must be one JSON string", source=str(path))
        try:
            kwargs["meta"] = json.loads(str(meta))
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(str(exc), source=str(path)) from None
        except ValueError as exc:
            raise InputError(f"meta is not JSON ({exc})", source=str(path)) from None
        except RecursionError:
            raise InputError("meta is JSON nested too deeply to be sinroute's", source=str(path)) from None

"""`ChannelMap`: received power from every base station over a flight grid.

The one contract between channel sources (the tracer, InSite imports) and the planner.
Stored: powers, geometry, radio settings and ``meta``; derived on demand and never stored:
``sinr_db`` and ``serving``, computed in linear watts:

    SINR = P_serving / (noise + sum of the other stations' powers)
    serving = the station of highest SINR (= of highest received power), -1 where none reaches.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from maps.errors import InputError
from maps.fileio import atomic_path, json_safe, require_file

from .physics import dbm_to_w, w_to_dbm

SCHEMA_VERSION = 1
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


def _float_array(value, name: str) -> np.ndarray:
    """``value`` as a float array; an InputError naming ``name`` if it is not numeric."""
    try:
        array = np.asarray(value, dtype=float)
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
    z_m : float or (ny, nx) float
        Receiver altitude [m]; per cell where receivers follow the terrain.
    rx_power_dbm : (num_tx, ny, nx) float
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

    def __post_init__(self):
        set_ = object.__setattr__
        for name in ("x_m", "y_m", "z_m", "rx_power_dbm", "tx_xyz_m", "tx_power_dbm"):
            set_(self, name, _float_array(getattr(self, name), name))
        set_(self, "tx_xyz_m", self.tx_xyz_m.reshape(-1, 3) if self.tx_xyz_m.size % 3 == 0 else self.tx_xyz_m)
        set_(self, "tx_names", np.asarray(self.tx_names, dtype=str).reshape(-1))
        for name in _SCALAR_FIELDS:
            set_(self, name, _float_scalar(getattr(self, name), name))
        if not isinstance(self.meta, dict):
            raise InputError(f"must be a JSON object, got {type(self.meta).__name__}", key="meta")
        self._check()

    def _check(self) -> None:
        """Shapes agree and every number is finite and in range (see :data:`LIMITS`)."""
        num_tx, ny, nx = self.num_tx, len(self.y_m), len(self.x_m)
        if num_tx < 1:
            raise InputError("a channel map needs at least one transmitter", key="tx_names")
        names = self.tx_names.tolist()
        if len(set(names)) != len(names) or any(not n.strip() for n in names):
            raise InputError("transmitter names must be non-empty and distinct", key="tx_names")
        if self.rx_power_dbm.shape != (num_tx, ny, nx):
            raise InputError(
                f"has shape {self.rx_power_dbm.shape}, expected (num_tx, ny, nx) = {(num_tx, ny, nx)}",
                key="rx_power_dbm")
        if self.tx_xyz_m.shape != (num_tx, 3) or self.tx_power_dbm.shape != (num_tx,):
            raise InputError("tx_names, tx_xyz_m and tx_power_dbm disagree on the number of transmitters",
                             key="tx_xyz_m")
        if self.z_m.shape not in ((), (ny, nx)):
            raise InputError(f"must be a scalar or (ny, nx) = {(ny, nx)}, got shape {self.z_m.shape}", key="z_m")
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
            if ny != 1 or len(self.points_xyz_m) != nx:
                raise InputError("a points map has ny = 1 and one points_xyz_m row per receiver", key="points_xyz_m")
            if not np.all(np.isfinite(self.points_xyz_m)):
                raise InputError("receiver points must have finite coordinates [m]", key="points_xyz_m")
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

    @property
    def cell_m(self) -> float:
        """Cell side [m] (spacing of ``x_m``; equal to that of ``y_m`` on a square grid)."""
        for axis in (self.x_m, self.y_m):
            if len(axis) > 1:
                return float(axis[1] - axis[0])
        return 0.0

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
        z = self.z_m if self.z_m.ndim == 0 else self.z_m[::step, ::step]
        return replace(self, x_m=self.x_m[::step], y_m=self.y_m[::step], z_m=z,
                       rx_power_dbm=self.rx_power_dbm[:, ::step, ::step],
                       meta={**self.meta, "subsampled": {"step": int(step), "from": [self.nx, self.ny]}})

    # ---- derived -------------------------------------------------------------------------

    @cached_property
    def rx_power_w(self) -> np.ndarray:
        """(num_tx, ny, nx) received power [W]."""
        return dbm_to_w(self.rx_power_dbm)

    @cached_property
    def noise_w(self) -> float:
        """Noise power [W]."""
        return float(dbm_to_w(self.noise_dbm))

    @cached_property
    def serving(self) -> np.ndarray:
        """(ny, nx) int: index of the serving station (highest SINR), -1 where none reaches."""
        power_w = self.rx_power_w
        best = np.argmax(power_w, axis=0)
        return np.where(power_w.max(axis=0) > 0, best, -1).astype(np.int64)

    @cached_property
    def sinr_db(self) -> np.ndarray:
        """(ny, nx) SINR of the serving station [dB]; -inf where none reaches."""
        return w_to_dbm(self.sinr_linear) - 30.0

    @cached_property
    def sinr_linear(self) -> np.ndarray:
        """(ny, nx) SINR of the serving station (linear ratio); 0 where none reaches."""
        power_w = self.rx_power_w
        best_w = power_w.max(axis=0)
        interference_w = power_w.sum(axis=0) - best_w
        return best_w / (self.noise_w + interference_w)

    def summary(self) -> dict:
        """JSON-ready description, as ``sinroute info`` prints it."""
        sinr = self.sinr_db
        finite = sinr[np.isfinite(sinr)]
        return {
            "kind": "channel_map",
            "source": self.meta.get("source"),
            "layout": "grid" if self.is_grid else f"{self.nx} points (not a grid)",
            "grid": {
                "nx": self.nx,
                "ny": self.ny,
                "cell_m": self.cell_m,
                "x_range_m": [float(self.x_m[0]), float(self.x_m[-1])],
                "y_range_m": [float(self.y_m[0]), float(self.y_m[-1])],
                "z_m": float(self.z_m) if self.z_m.ndim == 0 else [float(self.z_m.min()), float(self.z_m.max())],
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
            "serving_cells": {str(n): int(np.sum(self.serving == i)) for i, n in enumerate(self.tx_names)},
        }

    # ---- files ---------------------------------------------------------------------------

    def save(self, path: str | os.PathLike, *, immediate: bool = False) -> Path:
        """Write to ``path`` (.npz, or ``-`` for standard output), atomically; ``immediate``: in
        place at once even inside an output transaction (another process is about to read it)."""
        if str(path) != "-" and Path(path).suffix.lower() != ".npz":
            raise InputError("a channel map is saved as .npz", source=str(path))
        path = Path(path)
        arrays = {name: getattr(self, name) for name in _ARRAY_FIELDS}
        arrays.update({name: np.float64(getattr(self, name)) for name in _SCALAR_FIELDS})
        arrays["schema_version"] = np.int64(SCHEMA_VERSION)
        arrays["meta"] = np.array(json.dumps(json_safe(self.meta), sort_keys=True, allow_nan=False))
        if self.points_xyz_m is not None:
            arrays["points_xyz_m"] = self.points_xyz_m
        with atomic_path(path, immediate=immediate, suffix=".npz") as tmp:
            np.savez_compressed(tmp, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ChannelMap":
        """Read a channel map written by :meth:`save`; every field is checked as on construction."""
        path = require_file(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                contents = {name: data[name] for name in data.files}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, zlib.error) as exc:
            raise InputError(f"not a channel map .npz ({exc})", source=str(path)) from None
        if "schema_version" not in contents:
            raise InputError("not a sinroute channel map (no schema_version)", source=str(path))
        version = contents["schema_version"]
        if version.ndim != 0 or version.dtype.kind not in "iu":
            raise InputError(f"schema_version must be one integer, got {version.dtype} of shape {version.shape}",
                             source=str(path))
        if int(version) != SCHEMA_VERSION:
            raise InputError(
                f"schema_version {int(version)} is not supported (this sinroute reads {SCHEMA_VERSION})",
                source=str(path))
        missing = [n for n in (*_ARRAY_FIELDS, *_SCALAR_FIELDS, "meta") if n not in contents]
        if missing:
            raise InputError(f"missing field(s): {', '.join(missing)}", source=str(path))
        kwargs = {name: contents[name] for name in (*_ARRAY_FIELDS, *_SCALAR_FIELDS)}
        kwargs["points_xyz_m"] = contents.get("points_xyz_m")
        meta = contents["meta"]
        if meta.ndim != 0 or meta.dtype.kind != "U":
            raise InputError("meta must be one JSON string", source=str(path))
        try:
            kwargs["meta"] = json.loads(str(meta))
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(str(exc), source=str(path)) from None
        except json.JSONDecodeError as exc:
            raise InputError(f"meta is not JSON ({exc})", source=str(path)) from None

"""`Scenario`: what to trace — radio settings, the receiver grid, the transmitters, the tracer.

Read from and written to TOML::

    [radio]   frequency_hz, bandwidth_hz, noise_figure_db, temperature_k
    [grid]    x0_m, y0_m (centre of the first cell), nx, ny, cell_m, altitude_m or
              altitudes_m (a list: altitude layers), antenna, polarization (of the receivers)
    [[tx]]    name, x_m, y_m, height_m (above ground), power_dbm, antenna, polarization,
              azimuth_deg, downtilt_deg
    [tracer]  max_reflections, ground_reflection, combine, rays_per_tx, diffraction, max_diffractions
    [[rx]]    x_m, y_m, height_m (above ground): receiver points (a route, scattered points)
              traced instead of the grid; the receivers' antenna is still [grid]'s

Every table and key is optional except ``[[tx]]``; missing ones take the paper's values
(:func:`default_scenario`). Unknown keys and values out of range raise :class:`InputError`
naming the file and the key.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import MISSING, asdict, dataclass, field, fields, replace

import numpy as np

from infra.errors import InputError, NotSupportedError
from infra.fileio import require_file

from .antennas import PATTERNS as ANTENNAS
from .antennas import POLARIZATIONS, Antenna

COMBINE_MODES = ("incoherent", "coherent")
MAX_REFLECTIONS_SUPPORTED = 3


@dataclass(frozen=True)
class Radio:
    """Radio settings.

    frequency_hz : carrier frequency [Hz]; bandwidth_hz : receiver bandwidth [Hz];
    noise_figure_db : receiver noise figure [dB]; temperature_k : noise temperature [K].
    """

    frequency_hz: float = 28e9
    bandwidth_hz: float = 400e6
    noise_figure_db: float = 3.0
    temperature_k: float = 290.0


@dataclass(frozen=True)
class Grid:
    """The flight grid: ``nx`` x ``ny`` cells of ``cell_m`` [m], first cell centred at
    (``x0_m``, ``y0_m``) [m], receivers at ``altitude_m`` [m] above the ground, or, with
    ``altitudes_m``, in one layer per altitude (increasing) [m], each receiver with an
    ``antenna`` pattern (unrotated: a dipole stands vertical) and ``polarization``. With
    ``samples_per_cell`` k > 1 each cell's power is the linear mean over k x k points spread
    evenly over it (the cell's average, as a coverage map gives it) instead of its centre's."""

    x0_m: float = 25.0
    y0_m: float = 25.0
    nx: int = 20
    ny: int = 20
    cell_m: float = 50.0
    altitude_m: float = 150.0
    antenna: str = "isotropic"
    polarization: str = "V"
    altitudes_m: tuple[float, ...] | None = None
    samples_per_cell: int = 1

    @property
    def layer_altitudes_m(self) -> tuple[float, ...]:
        """Heights of the receiver layers above the ground [m]: ``altitudes_m``, or ``altitude_m`` alone."""
        return tuple(self.altitudes_m) if self.altitudes_m is not None else (self.altitude_m,)

    @property
    def nz(self) -> int:
        return len(self.layer_altitudes_m)

    @property
    def rx_antennas(self) -> tuple[Antenna, ...]:
        """The receiving antennas whose powers a receiver adds: one, or V and H for ``polarization = "VH"``
        (:func:`raytrace.specular.path_field` takes each path's field with each)."""
        polarizations = ("V", "H") if self.polarization == "VH" else (self.polarization,)
        return tuple(Antenna(self.antenna, p) for p in polarizations)

    @property
    def rx_antenna(self) -> Antenna:
        """The receivers' antenna (its pattern and gain); with ``polarization = "VH"`` its V form."""
        return self.rx_antennas[0]

    @property
    def x_m(self) -> np.ndarray:
        """(nx,) cell-centre x coordinates [m]."""
        return self.x0_m + self.cell_m * np.arange(self.nx)

    @property
    def y_m(self) -> np.ndarray:
        """(ny,) cell-centre y coordinates [m]."""
        return self.y0_m + self.cell_m * np.arange(self.ny)


@dataclass(frozen=True)
class Transmitter:
    """A base station: position [m] (``height_m`` above the ground), power [dBm], and its antenna:
    pattern (``isotropic``, ``dipole``, ``tr38901``), polarisation (``V``/``H``), boresight
    ``azimuth_deg`` (counter-clockwise from +x) and mechanical ``downtilt_deg`` (positive down)."""

    name: str
    x_m: float
    y_m: float
    height_m: float = 25.0
    power_dbm: float = 23.0
    antenna: str = "isotropic"
    polarization: str = "V"
    azimuth_deg: float = 0.0
    downtilt_deg: float = 0.0

    @property
    def tx_antenna(self) -> Antenna:
        return Antenna(self.antenna, self.polarization, self.azimuth_deg, self.downtilt_deg)


@dataclass(frozen=True)
class RxPoint:
    """A receiver point (on a route or scattered): position [m], ``height_m`` above the ground."""

    x_m: float
    y_m: float
    height_m: float = 1.5


@dataclass(frozen=True)
class TracerSettings:
    """Which propagation mechanisms to trace and how to add the paths of one link.

    max_reflections : specular bounces per path, off buildings and ground (0 = line of sight only);
    ground_reflection : whether ground and terrain faces reflect (they always block);
    combine : ``incoherent`` (sum of path powers) or ``coherent`` (sum of complex amplitudes);
    rays_per_tx : rays shot from each transmitter to find candidate face sequences of depth 2
    and more (depth 1 tries every face);
    diffraction : whether building edges diffract (UTD; :mod:`raytrace.diffraction`): paths D and,
    when ``max_reflections`` >= 1, R-D and D-R (one reflection before or after the edge). Off by
    default: the paper's maps (150 m, line of sight nearly everywhere) stay as they were;
    max_diffractions : diffractions per path, 0 or 1 (1 is what the tracer does).
    """

    max_reflections: int = 2
    ground_reflection: bool = True
    combine: str = "incoherent"
    rays_per_tx: int = 100_000
    diffraction: bool = False
    max_diffractions: int = 1


@dataclass(frozen=True)
class Scenario:
    """Everything a trace needs besides the city."""

    radio: Radio = field(default_factory=Radio)
    grid: Grid = field(default_factory=Grid)
    tx: tuple[Transmitter, ...] = ()
    tracer: TracerSettings = field(default_factory=TracerSettings)
    rx: tuple[RxPoint, ...] = ()

    @property
    def num_tx(self) -> int:
        return len(self.tx)

    @property
    def num_rx(self) -> int:
        """Receivers traced: the points when there are any, else the grid's cells in every layer."""
        return len(self.rx) if self.rx else self.grid.nx * self.grid.ny * self.grid.nz * self.grid.samples_per_cell ** 2

    def to_dict(self) -> dict:
        """Plain dict (as in the TOML), for recording in outputs."""
        out = asdict(self)
        out["grid"].pop("altitudes_m" if self.grid.altitudes_m is None else "altitude_m")
        if self.grid.altitudes_m is not None:
            out["grid"]["altitudes_m"] = list(self.grid.altitudes_m)
        out["tx"] = [asdict(t) for t in self.tx]
        if self.rx:
            out["rx"] = [asdict(r) for r in self.rx]
        else:  # a grid scenario records no rx key, as before receiver points existed
            out.pop("rx")
        return out

    def check_supported(self) -> None:
        """Raise :class:`NotSupportedError` for settings this version's tracer cannot do."""
        if self.tracer.max_reflections > MAX_REFLECTIONS_SUPPORTED:
            raise NotSupportedError(
                f"tracer.max_reflections = {self.tracer.max_reflections}: the tracer goes up to "
                f"{MAX_REFLECTIONS_SUPPORTED} specular reflections")


# The paper's scenario: 5 gNBs at 25 m on open squares of the pisa-like city, about 450 m
# between nearest neighbours (mean 434 m), over a 20 x 20 grid of 50 m cells at 150 m.
DEFAULT_TX = (
    Transmitter("g1", 170.0, 210.0),
    Transmitter("g2", 810.0, 160.0),
    Transmitter("g3", 520.0, 480.0),
    Transmitter("g4", 200.0, 830.0),
    Transmitter("g5", 790.0, 790.0),
)


def default_scenario() -> Scenario:
    """The paper's scenario (Pisa, 28 GHz, 400 MHz, 23 dBm, 3 dB, 20 x 20 x 50 m at 150 m)."""
    return Scenario(tx=DEFAULT_TX)


#: Sector boresights of a three-sector site [deg, counter-clockwise from +x].
SECTOR_AZIMUTHS_DEG = (30.0, 150.0, 270.0)
#: The band a UAV may fly in, as layers: 30 m (clear of most roofs) to 120 m (the usual
#: regulatory ceiling for open-category drones), every 15 m.
UAV_BAND_ALTITUDES_M = (30.0, 45.0, 60.0, 75.0, 90.0, 105.0, 120.0)


def sectorised(scenario: Scenario, downtilt_deg: float = 10.0,
               azimuths_deg: tuple[float, ...] = SECTOR_AZIMUTHS_DEG) -> Scenario:
    """Every transmitter split into TR 38.901 sectors (``<name>_<azimuth>``) pointing at
    ``azimuths_deg`` with a mechanical ``downtilt_deg``; the power is split evenly, so that a
    site radiates the same total as before."""
    split_db = 10.0 * math.log10(len(azimuths_deg))
    sectors = tuple(
        Transmitter(f"{tx.name}_{int(azimuth)}", tx.x_m, tx.y_m, tx.height_m, tx.power_dbm - split_db,
                    antenna="tr38901", polarization=tx.polarization, azimuth_deg=azimuth, downtilt_deg=downtilt_deg)
        for tx in scenario.tx for azimuth in azimuths_deg)
    return replace(scenario, tx=sectors)


def uav_band_scenario() -> Scenario:
    """The paper's sites, grid and radio as a cellular operator deploys them: three TR 38.901
    sectors per site with 10 degree downtilt, and the flight grid in the layers of
    :data:`UAV_BAND_ALTITUDES_M`."""
    scenario = sectorised(default_scenario(), downtilt_deg=10.0)
    return replace(scenario, grid=replace(scenario.grid, altitudes_m=UAV_BAND_ALTITUDES_M))


# ---- validation ---------------------------------------------------------------------------

_RANGES = {
    # key: (low, high, low_inclusive, what)
    "radio.frequency_hz": (1e8, 3e11, True, "between 1e8 and 3e11 Hz"),
    "radio.bandwidth_hz": (0.0, 1e11, False, "> 0 and <= 1e11 Hz"),
    "radio.noise_figure_db": (0.0, 40.0, True, "between 0 and 40 dB"),
    "radio.temperature_k": (0.0, 5000.0, False, "> 0 and <= 5000 K"),
    "grid.x0_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "grid.y0_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "grid.nx": (1, 4096, True, "an integer from 1 to 4096"),
    "grid.ny": (1, 4096, True, "an integer from 1 to 4096"),
    "grid.cell_m": (0.0, 1e5, False, "> 0 and <= 1e5 m"),
    "grid.altitude_m": (0.0, 2e4, False, "> 0 and <= 2e4 m"),
    "grid.samples_per_cell": (1, 16, True, "an integer from 1 to 16 (k x k points averaged per cell)"),
    "tx.x_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "tx.y_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "tx.height_m": (0.0, 2e4, False, "> 0 and <= 2e4 m"),
    "tx.power_dbm": (-100.0, 100.0, True, "between -100 and 100 dBm"),
    "tx.azimuth_deg": (-360.0, 360.0, True, "between -360 and 360 degrees"),
    "rx.x_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "rx.y_m": (-1e7, 1e7, True, "a coordinate within +-1e7 m"),
    "rx.height_m": (0.0, 2e4, False, "> 0 and <= 2e4 m"),
    "tx.downtilt_deg": (-90.0, 90.0, True, "between -90 and 90 degrees"),
    "tracer.max_reflections": (0, 3, True, "an integer from 0 to 3"),
    "tracer.rays_per_tx": (1000, 100_000_000, True, "an integer from 1000 to 100000000"),
    "tracer.max_diffractions": (0, 1, True, "an integer from 0 to 1"),
}
_INTEGER_KEYS = {"grid.nx", "grid.ny", "grid.samples_per_cell", "tracer.max_reflections", "tracer.rays_per_tx", "tracer.max_diffractions"}


def _check_number(value, range_key: str, source: str | None, key: str):
    low, high, low_inclusive, what = _RANGES[range_key]
    integer = range_key in _INTEGER_KEYS
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise InputError(f"must be {what}, got {value!r}", source=source, key=key)
    if not math.isfinite(value) or value > high or value < low or (value == low and not low_inclusive):
        raise InputError(f"must be {what}, got {value!r}", source=source, key=key)
    return int(value) if integer else float(value)


def _build(cls, table: dict, prefix: str, source: str | None, defaults=None, range_prefix: str | None = None):
    if not isinstance(table, dict):
        raise InputError("must be a table", source=source, key=prefix)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise InputError(
            f"unknown key; allowed: {', '.join(sorted(names))}", source=source, key=f"{prefix}.{unknown[0]}"
        )
    values = {}
    for name, value in table.items():
        range_key = f"{range_prefix or prefix}.{name}"
        if range_key in _RANGES:
            values[name] = _check_number(value, range_key, source, key=f"{prefix}.{name}")
        else:
            values[name] = value
    try:
        return replace(defaults, **values) if defaults is not None else cls(**values)
    except TypeError:
        missing = sorted(
            f.name for f in fields(cls) if f.name not in values and f.default is MISSING and f.default_factory is MISSING
        )
        raise InputError(f"missing required key(s): {', '.join(missing)}", source=source, key=prefix) from None


MAX_LAYERS = 64


def _check_altitudes(values, source) -> tuple[float, ...]:
    """``[grid] altitudes_m``: 1 to :data:`MAX_LAYERS` increasing heights above the ground."""
    what = f"a list of 1 to {MAX_LAYERS} increasing altitudes, each > 0 and <= 2e4 m"
    if not isinstance(values, list) or not 1 <= len(values) <= MAX_LAYERS:
        raise InputError(f"must be {what}, got {values!r}", source=source, key="grid.altitudes_m")
    out = tuple(_check_number(v, "grid.altitude_m", source, key=f"grid.altitudes_m[{i}]") for i, v in enumerate(values))
    if any(b <= a for a, b in zip(out, out[1:])):
        raise InputError(f"must be {what} (strictly increasing), got {list(out)}", source=source,
                         key="grid.altitudes_m")
    return out


#: The receivers' polarisations: an antenna's (V, H), or ``VH``, the power of both, as a
#: dual-polarised receiver takes it (and as Sionna RT's RadioMapSolver's path gain counts it)
RX_POLARIZATIONS = (*POLARIZATIONS, "VH")


def _check_antenna(antenna, polarization, source, prefix):
    if antenna not in ANTENNAS:
        raise InputError(f"antenna {antenna!r} is not available; choose one of: {', '.join(ANTENNAS)}",
                         source=source, key=f"{prefix}.antenna")
    allowed = RX_POLARIZATIONS if prefix == "grid" else POLARIZATIONS
    if polarization not in allowed:
        raise InputError(f"must be one of {', '.join(allowed)}, got {polarization!r}",
                         source=source, key=f"{prefix}.polarization")


def scenario_from_dict(data: dict, *, source: str | None = None) -> Scenario:
    """Build and validate a Scenario from a TOML-shaped dict."""
    allowed = {"radio", "grid", "tx", "tracer", "rx"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(f"unknown table; allowed: {', '.join(sorted(allowed))}", source=source, key=unknown[0])
    radio = _build(Radio, data.get("radio", {}), "radio", source, Radio())
    grid = _build(Grid, data.get("grid", {}), "grid", source, Grid())
    tracer = _build(TracerSettings, data.get("tracer", {}), "tracer", source, TracerSettings())
    for flag in ("ground_reflection", "diffraction"):
        if not isinstance(getattr(tracer, flag), bool):
            raise InputError(f"must be true or false, got {getattr(tracer, flag)!r}", source=source, key=f"tracer.{flag}")
    if tracer.diffraction and tracer.max_diffractions == 0:
        raise InputError("diffraction = true with max_diffractions = 0 traces no diffraction; set max_diffractions "
                         "= 1, or diffraction = false", source=source, key="tracer.max_diffractions")
    if tracer.combine not in COMBINE_MODES:
        raise InputError(
            f"must be one of {', '.join(COMBINE_MODES)}, got {tracer.combine!r}", source=source, key="tracer.combine"
        )
    _check_antenna(grid.antenna, grid.polarization, source, "grid")
    grid_table = data.get("grid", {})
    if "altitudes_m" in grid_table:
        if "altitude_m" in grid_table:
            raise InputError("give altitude_m (one altitude) or altitudes_m (layers), not both", source=source,
                             key="grid.altitudes_m")
        grid = replace(grid, altitudes_m=_check_altitudes(grid_table["altitudes_m"], source))
    if radio.bandwidth_hz > radio.frequency_hz:
        raise InputError("must not exceed radio.frequency_hz", source=source, key="radio.bandwidth_hz")
    tx_tables = data.get("tx")
    if not isinstance(tx_tables, list) or not tx_tables:
        raise InputError("at least one [[tx]] table is needed", source=source, key="tx")
    txs = []
    for index, table in enumerate(tx_tables):
        if isinstance(table, dict) and "name" not in table:
            raise InputError("missing required key 'name'", source=source, key=f"tx[{index}]")
        tx = _build(Transmitter, table, f"tx[{index}]", source, range_prefix="tx")
        if not isinstance(tx.name, str) or not tx.name.strip() or any(c.isspace() for c in tx.name) \
                or not tx.name.isprintable() or len(tx.name) > 100:
            raise InputError(f"must be a name of 1 to 100 printable characters without spaces, got {tx.name!r}",
                             source=source, key=f"tx[{index}].name")
        _check_antenna(tx.antenna, tx.polarization, source, f"tx[{index}]")
        txs.append(tx)
    names = [t.name for t in txs]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputError(f"duplicate transmitter name {duplicates[0]!r}", source=source, key="tx.name")
    rx_tables = data.get("rx", [])
    if not isinstance(rx_tables, list):
        raise InputError("must be an array of tables ([[rx]])", source=source, key="rx")
    rx = tuple(_build(RxPoint, table, f"rx[{index}]", source, range_prefix="rx") for index, table in enumerate(rx_tables))
    if rx and grid.altitudes_m is not None:
        raise InputError("[[rx]] points carry their own heights; altitude layers apply to the grid only",
                         source=source, key="grid.altitudes_m")
    return Scenario(radio=radio, grid=grid, tx=tuple(txs), tracer=tracer, rx=rx)


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read and validate a scenario TOML file."""
    path = require_file(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid TOML: {exc}", source=str(path)) from None
    except RecursionError:
        raise InputError("not a scenario: arrays or tables nested too deeply to read", source=str(path)) from None
    return scenario_from_dict(data, source=str(path))


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        return repr(value)
    return str(value)


_COMMENTS = {
    "frequency_hz": "carrier [Hz]",
    "bandwidth_hz": "receiver bandwidth [Hz]",
    "noise_figure_db": "receiver noise figure [dB]",
    "temperature_k": "noise temperature [K]",
    "x0_m": "x of the first cell centre [m]",
    "y0_m": "y of the first cell centre [m]",
    "nx": "cells along x",
    "ny": "cells along y",
    "cell_m": "cell side [m]",
    "altitude_m": "flight altitude above the ground [m]",
    "altitudes_m": "altitude layers above the ground [m], increasing",
    "samples_per_cell": "k: each cell's power the linear mean over k x k points (1: its centre)",
    "antenna": "receiver antenna: isotropic, dipole or tr38901",
    "polarization": "receiver polarisation: V, H, or VH (the power of both: a dual-polarised receiver, as "
                    "Sionna RT's RadioMapSolver counts it)",
    "max_reflections": "specular bounces per path, 0 to 3 (0 = line of sight)",
    "ground_reflection": "ground and terrain reflect",
    "rays_per_tx": "rays shot per transmitter for candidates of depth >= 2",
    "combine": "incoherent (sum of powers) or coherent (sum of amplitudes)",
    "diffraction": "building edges diffract (UTD): paths D, and R-D, D-R with reflections",
    "max_diffractions": "diffractions per path, 0 or 1",
}


def scenario_to_toml(scenario: Scenario) -> str:
    """TOML text that :func:`load_scenario` reads back to the same Scenario."""
    lines = ["# sinroute scenario", ""]
    for table in ("radio", "grid", "tracer"):
        lines.append(f"[{table}]")
        for key, value in asdict(getattr(scenario, table)).items():
            if table == "grid" and key == ("altitude_m" if scenario.grid.altitudes_m is not None else "altitudes_m"):
                continue  # a grid has one of the two
            if isinstance(value, tuple):
                value = "[" + ", ".join(_toml_value(v) for v in value) + "]"
                lines.append(f"{key + ' = ' + value:<32} # {_COMMENTS.get(key, '')}")
                continue
            comment = _COMMENTS.get(key)
            text = f"{key} = {_toml_value(value)}"
            lines.append(f"{text:<32} # {comment}" if comment else text)
        lines.append("")
    for tx in scenario.tx:
        lines.append("[[tx]]  # height_m above the ground [m], power_dbm [dBm]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in asdict(tx).items()]
        lines.append("")
    for point in scenario.rx:
        lines.append("[[rx]]  # a receiver point, height_m above the ground [m]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in asdict(point).items()]
        lines.append("")
    return "\n".join(lines)

"""Wireless InSite exports: p2m output files, the .txrx and .setup of a project, into a ChannelMap.

p2m files are named ``<project>.<type>.t<TxPoint>_<TxSet>.r<RxSet>.p2m`` (3- or 4-digit, or
unpadded, set ids). Three header generations occur (3.0 fixed width with E-notation, 3.2, 3.4+);
every one is read by skipping ``#`` lines and splitting the rest on white space. Received power
comes from ``power`` files when present, otherwise from ``pg`` or ``pl`` plus the transmit
power of the ``.txrx`` (or ``--tx-power-dbm``); ``-250 dBm`` / ``PL 250`` / ``PG -250`` mean
no path. See ``shared/docs/INSITE_FORMATS.md``.

Every number read is checked where it is read, and refused with the file, the line (and the
key) and what is allowed: the ranges are the constants below.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from infra.errors import InputError
from maps.insite import COORDINATE_LIMIT_M, Block, is_number, parse_keyword_file

from .channelmap import ChannelMap
from .paths import parse_p2m_name, paths_p2m_text, read_p2m_text, read_paths_p2m
from .physics import thermal_noise_dbm

POWER_KINDS = ("power", "pg", "pl")
NO_PATH_DB = 250.0

#: Carrier frequencies accepted [Hz]: 1 MHz to 1 THz, beyond what InSite models at either end;
#: a value outside is a unit slip (MHz or GHz written where the .setup wants Hz).
FREQUENCY_RANGE_HZ = (1e6, 1e12)
#: Transmit powers [dBm] and receiver noise figures [dB] accepted, as for a scenario's stations.
TX_POWER_RANGE_DBM = (-100.0, 100.0)
NOISE_FIGURE_RANGE_DB = (0.0, 40.0)
#: Received power at most [dBm]: no receiver gets more than the strongest accepted transmitter sends.
RX_POWER_MAX_DBM = TX_POWER_RANGE_DBM[1]
#: Path gain at most [dB]: a passive channel loses power; the margin covers antenna gains counted
#: into the gain (two 25 dBi antennas) and near-field values at short range and low frequency.
PATH_GAIN_MAX_DB = 50.0
#: The value column of power, pg and pl files: (name, lowest, highest, unit); the no-path
#: sentinel is one end of the range.
P2M_VALUES = {"power": ("received power", -NO_PATH_DB, RX_POWER_MAX_DBM, "dBm"),
              "pg": ("path gain", -NO_PATH_DB, PATH_GAIN_MAX_DB, "dB"),
              "pl": ("path loss", -PATH_GAIN_MAX_DB, NO_PATH_DB, "dB")}
_P2M_COLUMNS = ("receiver number", "x", "y", "z", "distance")


@dataclass(frozen=True)
class P2mTable:
    """Rows of a power/pl/pg p2m file: rx index, x, y, z [m], distance [m], value (dBm or dB),
    and the line of the file each row is on."""

    path: Path
    kind: str
    tx_point: int
    tx_set: int
    rx_set: int
    rx: np.ndarray
    xyz_m: np.ndarray
    distance_m: np.ndarray
    value: np.ndarray
    line: np.ndarray
    header: list[str] = field(default_factory=list)

    @property
    def generation(self) -> str:
        text = " ".join(self.header)
        if "<Transmitter Set:" in text:
            return "3.4+"
        if "Receiver Set:" in text:
            return "3.0"
        return "3.2"


def _refuse_first(bad: np.ndarray, lines: np.ndarray, path: Path, message) -> None:
    """Raise, for the first row where ``bad``, the InputError ``message(row)`` with its line."""
    if bad.any():
        row = int(np.argmax(bad))
        raise InputError(f"line {lines[row]}: {message(row)}", source=str(path))


#: The largest receiver number a p2m row may carry (InSite numbers receivers from 1).
MAX_RECEIVER_NUMBER = 100_000_000


def _check_table(path: Path, kind: str, data: np.ndarray, lines: np.ndarray) -> None:
    """Every number of a table finite, receiver numbers whole, from 1 to :data:`MAX_RECEIVER_NUMBER` and distinct, points within
    :data:`COORDINATE_LIMIT_M`, distances >= 0 and power/pg/pl values in :data:`P2M_VALUES`."""
    names = (*_P2M_COLUMNS, P2M_VALUES[kind][0] if kind in P2M_VALUES else f"{kind} value")

    def first_not_finite(row):
        column = int(np.argmin(np.isfinite(data[row])))
        return f"{names[column]} is {data[row, column]}; every number must be finite"

    _refuse_first(~np.isfinite(data).all(axis=1), lines, path, first_not_finite)
    rx = data[:, 0]
    _refuse_first((rx < 1) | (rx > MAX_RECEIVER_NUMBER) | (rx != np.round(rx)), lines, path,
                  lambda row: f"receiver number must be a whole number from 1 to {MAX_RECEIVER_NUMBER}, got {rx[row]:g}")
    order = np.argsort(rx, kind="stable")
    repeated = np.zeros(len(rx), dtype=bool)
    repeated[order[1:]] = rx[order[1:]] == rx[order[:-1]]
    _refuse_first(repeated, lines, path,
                  lambda row: f"receiver {rx[row]:g} appears twice (first on line {lines[int(np.argmax(rx == rx[row]))]}); "
                              f"each receiver has one row")
    _refuse_first((np.abs(data[:, 1:4]) > COORDINATE_LIMIT_M).any(axis=1), lines, path,
                  lambda row: f"x y z must lie within +-{COORDINATE_LIMIT_M:g} m, got {' '.join(f'{v:g}' for v in data[row, 1:4])}")
    _refuse_first(data[:, 4] < 0, lines, path, lambda row: f"distance must be >= 0 m, got {data[row, 4]:g}")
    if kind in P2M_VALUES:
        name, low, high, unit = P2M_VALUES[kind]
        value = data[:, 5]
        sentinel = f"{-NO_PATH_DB:g}" if low == -NO_PATH_DB else f"{NO_PATH_DB:g}"
        _refuse_first((value < low) | (value > high), lines, path,
                      lambda row: f"{name} {value[row]:g} {unit} is out of range: allowed {low:g} to {high:g} {unit} "
                                  f"({sentinel}: no path)")


def read_p2m_table(path: str | Path) -> P2mTable:
    """A power, pl or pg (or txloss, spread, dspower) p2m file (any header generation, CRLF or LF).

    Every number is checked (see :func:`_check_table`); a bad one is refused with its line.
    """
    path = Path(path)
    parsed = parse_p2m_name(path)
    if parsed is None:
        raise InputError("not an InSite p2m file name (<project>.<type>.t<point>_<txset>.r<rxset>.p2m)", source=str(path))
    _, kind, tx_point, tx_set, rx_set = parsed
    header, rows, lines = [], [], []
    for number, line in enumerate(read_p2m_text(path).splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            header.append(stripped)
            continue
        parts = stripped.split()
        if len(parts) < 6:
            raise InputError(f"line {number}: expected rx x y z distance value, got {stripped!r}", source=str(path))
        try:
            rows.append([float(v) for v in parts[:6]])
        except ValueError:
            raise InputError(f"line {number}: not a number in {stripped!r}", source=str(path)) from None
        lines.append(number)
    if not rows:
        raise InputError("no receiver rows (truncated or empty file)", source=str(path))
    data, lines = np.asarray(rows), np.asarray(lines)
    _check_table(path, kind, data, lines)
    return P2mTable(path, kind, tx_point, tx_set, rx_set, data[:, 0].astype(int), data[:, 1:4], data[:, 4], data[:, 5],
                    lines, header)


# ---- project files ----------------------------------------------------------------------------


@dataclass(frozen=True)
class InsiteSet:
    """A transmitter or receiver set of a .txrx: kind (points, grid, route...), id, name, active,
    vertices [m], grid side1/side2/spacing [m], transmit power [dBm], noise figure [dB], and
    whether it transmits and receives (``is_transmitter``/``is_receiver yes``)."""

    kind: str
    set_id: int
    name: str
    active: bool
    vertices_m: np.ndarray
    side1_m: float | None = None
    side2_m: float | None = None
    spacing_m: float | None = None
    terrain_relative: bool = False
    tx_power_dbm: float | None = None
    noise_figure_db: float | None = None
    transmitter: bool = False
    receiver: bool = False

    @property
    def grid_shape(self) -> tuple[int, int] | None:
        """(nx, ny) of a grid set: floor(side / spacing) + 1 along each side (with a tolerance)."""
        if self.side1_m is None or not self.spacing_m:
            return None
        return (int(np.floor(self.side1_m / self.spacing_m + 1e-6)) + 1, int(np.floor(self.side2_m / self.spacing_m + 1e-6)) + 1)

    @property
    def num_points(self) -> int:
        """Points of the set: the grid's nx * ny, else one per vertex."""
        shape = self.grid_shape
        return shape[0] * shape[1] if shape else len(self.vertices_m)


def keyword_entry(block: Block, key: str) -> tuple[int, str] | None:
    """(line, value text) of the first ``key`` line of ``block`` itself, None if it has none."""
    return block.entry(key)


def _within(value: float, low: float, high: float, low_open: bool = False) -> bool:
    return math.isfinite(value) and (low < value if low_open else low <= value) and value <= high


def keyword_number(text: str, line: int, path: Path, key: str, low: float, high: float, allowed: str, *,
                   low_open: bool = False, whole: bool = False) -> float:
    """The number at the start of ``text``, ``key``'s value on ``line`` of ``path``.

    Refused, naming the file, the line, the key and ``allowed``, unless it is finite and from
    ``low`` (excluded if ``low_open``) to ``high``, and (if ``whole``) a whole number.
    """
    try:
        value = float(text.split()[0])
    except (ValueError, IndexError):
        value = math.nan
    if not _within(value, low, high, low_open) or (whole and not value.is_integer()):
        raise InputError(f"line {line}: must be {allowed}, got {text!r}", source=str(path), key=key)
    return value


def _float(block: Block | None, key: str, path: Path, low: float, high: float, allowed: str, *,
           low_open: bool = False) -> float | None:
    """``key``'s checked value in ``block``, None if the block or the key is absent."""
    found = None if block is None else keyword_entry(block, key)
    if found is None:
        return None
    return keyword_number(found[1], found[0], path, key, low, high, allowed, low_open=low_open)


def _yes_no(block: Block, key: str, path: Path) -> bool:
    found = keyword_entry(block, key)
    if found is None:
        return False
    if found[1] not in ("yes", "no"):
        raise InputError(f"line {found[0]}: must be yes or no, got {found[1]!r}", source=str(path), key=key)
    return found[1] == "yes"


def _vertices(location: Block, path: Path) -> np.ndarray:
    """(n, 3) vertices [m] of a ``location`` block: its lines that start with a number, as many
    as its ``nVertices`` says, each ``x y z`` finite and within :data:`COORDINATE_LIMIT_M`."""
    rows = [(number, text) for number, text in location.lines if is_number(text.split()[0])]
    count = keyword_entry(location, "nVertices")
    if count is not None:
        expected = keyword_number(count[1], count[0], path, "nVertices", 0, math.inf, "a whole number >= 0", whole=True)
        if len(rows) != expected:
            raise InputError(f"line {count[0]}: nVertices is {count[1]} but {len(rows)} vertex line(s) follow",
                             source=str(path), key="nVertices")
    vertices = []
    for number, text in rows:
        parts = text.split()
        xyz = [float(v) if is_number(v) else math.nan for v in parts[:3]]
        if len(xyz) < 3 or not all(_within(abs(v), 0.0, COORDINATE_LIMIT_M) for v in xyz):
            raise InputError(f"line {number}: a vertex must be 'x y z' [m], finite and within "
                             f"+-{COORDINATE_LIMIT_M:g} m, got {text!r}", source=str(path))
        vertices.append(xyz)
    return np.asarray(vertices, dtype=float).reshape(-1, 3)


def read_txrx(path: str | Path) -> dict[int, InsiteSet]:
    """The sets of a .txrx file by project_id.

    Checked: ``project_id`` a whole number >= 1 used once; vertices finite and within
    :data:`COORDINATE_LIMIT_M`; a grid's ``side1``, ``side2`` and ``spacing`` present, finite,
    > 0 and at most :data:`COORDINATE_LIMIT_M` [m]; ``power`` in :data:`TX_POWER_RANGE_DBM`;
    ``NoiseFigure`` in :data:`NOISE_FIGURE_RANGE_DB`; ``is_transmitter``/``is_receiver`` yes or
    no. A file without any set is refused.
    """
    path = Path(path)
    sets, lines = {}, {}
    length = f"a number > 0 and at most {COORDINATE_LIMIT_M:g} m"
    for block in parse_keyword_file(path).children:
        found = keyword_entry(block, "project_id")
        if found is None:
            continue
        set_id = int(keyword_number(found[1], found[0], path, "project_id", 1, math.inf, "a whole number >= 1", whole=True))
        if set_id in sets:
            raise InputError(f"line {found[0]}: project_id {set_id} is already the set on line {lines[set_id]}",
                             source=str(path), key="project_id")
        location = (block.find_all("location") or [None])[0]
        sides = {key: _float(location, key, path, 0.0, COORDINATE_LIMIT_M, length, low_open=True)
                 for key in ("side1", "side2", "spacing")}
        if block.tag == "grid" and None in sides.values():
            absent = ", ".join(key for key, value in sides.items() if value is None)
            raise InputError(f"line {block.line}: grid {block.name!r} has no {absent}; a grid needs side1, side2 and "
                             f"spacing [m]", source=str(path))
        reference = (location.find_all("reference") or [None])[0] if location is not None else None
        tx = (block.find_all("transmitter") or [None])[0]
        rx = (block.find_all("receiver") or [None])[0]
        sets[set_id] = InsiteSet(
            kind=block.tag, set_id=set_id, name=block.name, active="inactive" not in block.flags(),
            vertices_m=_vertices(location, path) if location is not None else np.zeros((0, 3)),
            side1_m=sides["side1"], side2_m=sides["side2"], spacing_m=sides["spacing"],
            terrain_relative=reference is not None and "terrain" in reference.flags(),
            tx_power_dbm=_float(tx, "power", path, *TX_POWER_RANGE_DBM,
                                f"a transmit power from {TX_POWER_RANGE_DBM[0]:g} to {TX_POWER_RANGE_DBM[1]:g} dBm"),
            noise_figure_db=_float(rx, "NoiseFigure", path, *NOISE_FIGURE_RANGE_DB,
                                   f"a noise figure from {NOISE_FIGURE_RANGE_DB[0]:g} to {NOISE_FIGURE_RANGE_DB[1]:g} dB"),
            transmitter=_yes_no(block, "is_transmitter", path), receiver=_yes_no(block, "is_receiver", path),
        )
        lines[set_id] = block.line
    if not sets:
        raise InputError("no transmitter or receiver set (a begin_<points>, <grid> or <route> block with a project_id)",
                         source=str(path))
    return sets


#: The most reflections per path Wireless InSite traces.
MAX_INSITE_REFLECTIONS = 30
FREQUENCY_ALLOWED = f"a carrier frequency from {FREQUENCY_RANGE_HZ[0]:g} to {FREQUENCY_RANGE_HZ[1]:g} Hz"
BANDWIDTH_ALLOWED = "a bandwidth > 0 Hz, at most the carrier frequency"
#: .setup key -> (result key, lowest, highest, lowest excluded, whole number, what is allowed)
_SETUP_KEYS = {
    "CarrierFrequency": ("frequency_hz", *FREQUENCY_RANGE_HZ, False, False, FREQUENCY_ALLOWED),
    "bandwidth": ("bandwidth_hz", 0.0, FREQUENCY_RANGE_HZ[1], True, False, BANDWIDTH_ALLOWED),
    "max_reflections": ("max_reflections", 0, MAX_INSITE_REFLECTIONS, False, True,
                        f"a whole number from 0 to {MAX_INSITE_REFLECTIONS} (InSite's own limit)"),
}


def read_setup(path: str | Path) -> dict:
    """Carrier frequency [Hz], bandwidth [Hz] and max_reflections of a .setup file (None if absent).

    Checked: the carrier in :data:`FREQUENCY_RANGE_HZ`, the bandwidth > 0 and at most the
    carrier, max_reflections a whole number from 0 to :data:`MAX_INSITE_REFLECTIONS`. A key given twice with different values (two
    waveforms, two study areas) is refused: a channel map has one carrier.
    """
    path = Path(path)
    found = {}
    for line, text in _keyword_lines(parse_keyword_file(path)):
        key, rest = (text.split(None, 1) + [""])[:2]
        if key not in _SETUP_KEYS:
            continue
        _, low, high, low_open, whole, allowed = _SETUP_KEYS[key]
        value = keyword_number(rest, line, path, key, low, high, allowed, low_open=low_open, whole=whole)
        if key in found and found[key][1] != value:
            raise InputError(f"line {line}: {value:g} differs from the {found[key][1]:g} on line {found[key][0]}; "
                             f"sinroute reads one {key}: keep one", source=str(path), key=key)
        found.setdefault(key, (line, value))
    if "CarrierFrequency" in found and "bandwidth" in found and found["bandwidth"][1] > found["CarrierFrequency"][1]:
        line, value = found["bandwidth"]
        raise InputError(f"line {line}: must be {BANDWIDTH_ALLOWED} ({found['CarrierFrequency'][1]:g} Hz on line "
                         f"{found['CarrierFrequency'][0]}), got {value:g}", source=str(path), key="bandwidth")
    out = {name: found[key][1] if key in found else None for key, (name, *_) in _SETUP_KEYS.items()}
    if out["max_reflections"] is not None:
        out["max_reflections"] = int(out["max_reflections"])
    return out


def _keyword_lines(block: Block):
    yield from block.lines
    for child in block.children:
        yield from _keyword_lines(child)


# ---- import -----------------------------------------------------------------------------------


def _option(value, flag: str, low: float, high: float, allowed: str, *, low_open: bool = False) -> float | None:
    """A number given as an argument (the command line's ``flag``), checked as the files' numbers are."""
    if value is None:
        return None
    number = value if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) else None
    if number is None or not _within(float(number), low, high, low_open):
        raise InputError(f"must be {allowed}, got {value!r}", key=flag)
    return float(number)


def _received_power_dbm(table: P2mTable, tx_power_dbm: float | None, tx_power_from: str) -> tuple[np.ndarray, str]:
    """Received power [dBm] (-inf: no path) of ``table`` and the rule it came by; ``tx_power_dbm``
    (from ``tx_power_from``) turns pg and pl into received power, which may not exceed
    :data:`RX_POWER_MAX_DBM`."""
    if table.kind == "power":
        return np.where(table.value <= -NO_PATH_DB, -np.inf, table.value), "power"
    if tx_power_dbm is None:
        raise InputError(f"{table.kind} files need the transmit power: give a .txrx with it or --tx-power-dbm",
                         source=str(table.path))
    if table.kind == "pg":
        power, rule = np.where(table.value <= -NO_PATH_DB, -np.inf, tx_power_dbm + table.value), "pg + tx power"
    else:
        power, rule = np.where(table.value >= NO_PATH_DB, -np.inf, tx_power_dbm - table.value), "pl + tx power"
    name = P2M_VALUES[table.kind][0]
    _refuse_first(power > RX_POWER_MAX_DBM, table.line, table.path,
                  lambda row: f"{name} {table.value[row]:g} dB with the transmit power {tx_power_dbm:g} dBm "
                              f"({tx_power_from}) gives {power[row]:g} dBm; received powers are at most "
                              f"{RX_POWER_MAX_DBM:g} dBm")
    return power, rule


def _as_grid(xyz: np.ndarray, shape_hint) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """(x_m, y_m, nx, ny) when the receivers, x fastest, form a regular grid."""
    n = len(xyz)
    candidates = []
    if shape_hint and shape_hint[0] * shape_hint[1] == n:
        candidates.append(shape_hint)
    x_changes = np.flatnonzero(np.abs(np.diff(xyz[:, 1])) > 1e-6)
    if len(x_changes):
        nx = int(x_changes[0]) + 1
        if n % nx == 0:
            candidates.append((nx, n // nx))
    for nx, ny in candidates:
        grid = xyz[:, :2].reshape(ny, nx, 2)
        x, y = grid[0, :, 0], grid[:, 0, 1]
        if nx > 1 and ny > 1 and np.allclose(grid[:, :, 0], x[None, :], atol=1e-3) \
                and np.allclose(grid[:, :, 1], y[:, None], atol=1e-3) and np.all(np.diff(x) > 0) and np.all(np.diff(y) > 0):
            return x, y, nx, ny
    return None


def _listing(numbers: list[int], limit: int = 5) -> str:
    """'1, 2, 3' or, for long lists, '1, 2, 3, 4, 5, ... (40 in all)'."""
    shown = ", ".join(map(str, numbers[:limit]))
    return shown if len(numbers) <= limit else f"{shown}, ... ({len(numbers)} in all)"


def _check_every_point_has_a_file(tables: list[P2mTable], sets: dict[int, InsiteSet], rx_set: int,
                                  tx_sets: list[int] | None, kind: str, txrx: Path | None, folder: Path) -> None:
    """Refuse to leave out, without a word, transmitter points that have no ``kind`` file to ``rx_set``.

    The points expected are every point of ``tx_sets``, or (when the caller chose none) of every
    active transmitter set of the .txrx other than ``rx_set``.
    """
    chosen = tx_sets if tx_sets is not None else [s for s, info in sets.items()
                                                  if info.active and info.transmitter and s != rx_set]
    have = {(t.tx_set, t.tx_point) for t in tables}
    missing = {}
    for set_id in sorted(chosen):
        if set_id in sets:
            points = [k for k in range(1, sets[set_id].num_points + 1) if (set_id, k) not in have]
            if points:
                missing[set_id] = points
    if not missing:
        return
    set_id, points = next(iter(missing.items()))
    info = sets[set_id]
    project = parse_p2m_name(tables[0].path)[0] if tables else "<project>"
    example = f"{project}.{kind}.t{points[0]:03d}_{set_id:02d}.r{rx_set:03d}.p2m"
    what = f"transmitter set {set_id} ({info.name})"
    if info.num_points > 1:
        what += f" point{'s' if len(points) > 1 else ''} {_listing(points)} of {info.num_points}"
    if len(missing) > 1:
        what += f" (and set{'s' if len(missing) > 2 else ''} {_listing(sorted(missing)[1:])})"
    if tx_sets is not None:
        raise InputError(f"{what} has no {kind} file to receiver set {rx_set} (such as {example}); whole sets are "
                         f"imported: leave set {set_id} out", key="--tx-sets")
    complete = sorted({t.tx_set for t in tables} - set(missing))
    how = (f"to import only the transmitters that have files, give --tx-sets {','.join(map(str, complete))}"
           if complete else "no transmitter set has a file for every point")
    raise InputError(f"{what} sends to receiver set {rx_set} (an active transmitter in {txrx.name}) but has no {kind} "
                     f"file such as {example}; {how}", source=str(folder))


def _tx_names(tables: list[P2mTable], sets: dict[int, InsiteSet]) -> list[str]:
    """Station names: the set's name (spaces as _), with the set id where two sets share a name
    and the point where a set has several files."""
    base = {}
    for set_id in sorted({t.tx_set for t in tables}):
        info = sets.get(set_id)
        base[set_id] = info.name.strip().replace(" ", "_") if info and info.name.strip() else f"tx{set_id}"
    shared = {name for name in base.values() if list(base.values()).count(name) > 1}
    base = {s: f"{name}_set{s}" if name in shared else name for s, name in base.items()}
    per_set = {s: sum(1 for t in tables if t.tx_set == s) for s in base}
    return [base[t.tx_set] if per_set[t.tx_set] == 1 else f"{base[t.tx_set]}_{t.tx_point}" for t in tables]


def _radio(setup: dict, setup_path: Path | None, frequency_hz: float | None, bandwidth_hz: float | None,
           folder: Path) -> tuple[dict, dict]:
    """({frequency_hz, bandwidth_hz} [Hz], where each came from): the arguments, else the .setup's."""
    given = {"frequency_hz": frequency_hz, "bandwidth_hz": bandwidth_hz}
    radio, origin, absent = {}, {}, []
    for name, flag, key in (("frequency_hz", "--frequency-hz", "CarrierFrequency"),
                            ("bandwidth_hz", "--bandwidth-hz", "bandwidth")):
        from_setup = setup.get(name)
        if given[name] is not None:
            radio[name] = given[name]
            origin[name] = flag if from_setup is None else f"{flag} (instead of {from_setup:g} Hz in {setup_path.name})"
        elif from_setup is not None:
            radio[name], origin[name] = from_setup, f"{key} in {setup_path.name}"
        else:
            absent.append((flag, key))
    if absent:
        flags = " and ".join(flag for flag, _ in absent)
        if setup_path is None:
            raise InputError(f"the carrier frequency and bandwidth are needed: put the project's .setup in the folder, "
                             f"or give {flags}", source=str(folder))
        raise InputError(f"{setup_path.name} has no {' and no '.join(key for _, key in absent)}: give {flags}",
                         source=str(folder))
    if radio["bandwidth_hz"] > radio["frequency_hz"]:
        raise InputError(f"must be {BANDWIDTH_ALLOWED}: {radio['bandwidth_hz']:g} Hz ({origin['bandwidth_hz']}) exceeds "
                         f"{radio['frequency_hz']:g} Hz ({origin['frequency_hz']})",
                         key="--bandwidth-hz" if bandwidth_hz is not None else "--frequency-hz")
    return radio, origin


def export_place(folder: Path, setup_path: Path | None) -> dict:
    """``crs``, ``origin`` and ``place_from`` of an export's cartesian frame, or {} where unknown.

    InSite puts a project at the longitude and latitude of the ``.setup``'s ``<globals>``
    (0, 0 when the user set none); DeepMIMO's exports keep theirs in ``osm_gps_origin.txt``
    (latitude, then longitude) beside or above the project. InSite's frame is a local tangent
    plane there; the UTM zone of that point, with the point as origin, places it within
    centimetres over a few kilometres.
    """
    from maps.geo import frame_for_lonlat

    lonlat, where = None, None
    if setup_path is not None:
        globals_ = [b for b in _blocks(parse_keyword_file(setup_path)) if b.tag == "globals"]
        if globals_:
            try:
                lon = float(globals_[0].value("longitude") or 0.0)
                lat = float(globals_[0].value("latitude") or 0.0)
            except ValueError:
                raise InputError(f"line {globals_[0].line}: <globals> longitude and latitude must be numbers",
                                 source=str(setup_path)) from None
            if (lon, lat) != (0.0, 0.0):
                lonlat, where = (lon, lat), f"<globals> of {setup_path.name}"
    if lonlat is None:
        for candidate in (folder / "osm_gps_origin.txt", folder.parent / "osm_gps_origin.txt"):
            if candidate.is_file():
                try:
                    lat, lon = (float(v) for v in candidate.read_text().split()[:2])
                except ValueError:
                    raise InputError("expected the latitude and the longitude [deg], one per line",
                                     source=str(candidate)) from None
                lonlat, where = (lon, lat), f"{candidate.name} (DeepMIMO)"
                break
    if lonlat is None:
        return {}
    if not (math.isfinite(lonlat[0]) and math.isfinite(lonlat[1])):
        raise InputError(f"the project's longitude and latitude {lonlat} are not finite", source=where)
    frame = frame_for_lonlat(*lonlat)
    return {"crs": frame.crs, "origin": list(frame.origin), "place_from": where}


def _one_file(folder: Path, pattern: str) -> Path | None:
    found = sorted(p for p in folder.rglob(pattern) if p.is_file())
    return found[0] if found else None


def _txrx_file(folder: Path, setup_path: Path | None) -> Path | None:
    """The .txrx the .setup names in its ``txrx_sets`` block when it is in the folder (a project
    folder may hold several, e.g. a base and a per-run one), else the first one found.

    The name is joined and normalised as text, not resolved: a project reached through a symbolic
    link keeps the folder's own spelling, so the path stays inside ``folder``; a name leading out
    of the folder is not followed."""
    if setup_path is not None:
        inside = Path(os.path.normpath(folder))
        for block in _blocks(parse_keyword_file(setup_path)):
            name = block.value("filename") if block.tag == "txrx_sets" else None
            if name:
                candidate = Path(os.path.normpath(setup_path.parent / name.replace("\\", "/")))
                if candidate.is_relative_to(inside) and candidate.is_file():
                    return candidate
    return _one_file(folder, "*.txrx")


def _blocks(block):
    for child in block.children:
        yield child
        yield from _blocks(child)


def import_insite(folder: str | Path, *, rx_set: int | None = None, rx_sets: list[int] | None = None,
                  tx_sets: list[int] | None = None, tx_power_dbm: float | None = None,
                  noise_figure_db: float | None = None, frequency_hz: float | None = None,
                  bandwidth_hz: float | None = None, temperature_k: float = 290.0) -> ChannelMap:
    """Received power of every transmitter point of ``tx_sets`` at the receivers of ``rx_set``,
    or, with ``rx_sets``, at several receiver sets stacked into altitude layers.

    Parameters
    ----------
    folder : str or Path
        The export: p2m files and, anywhere below, the project's .txrx and .setup.
    rx_set : int, optional
        Receiver set; default the set with the most receivers.
    rx_sets : list of int, optional
        Receiver grid sets that share one x-y grid at different heights (a UAV study exports one
        set per altitude): one layered map, layers ordered by their height above the ground
        (``--rx-sets``). Sets whose x-y grids differ are refused, naming them.
    tx_sets : list of int, optional
        Transmitter sets; default every set that sent to ``rx_set`` (its own set excluded: a
        station is not its own receiver). Without it, an active transmitter of the .txrx with
        no file to ``rx_set`` is refused rather than left out.
    tx_power_dbm : float, optional
        Transmit power [dBm] of every station (``--tx-power-dbm``), instead of the .txrx's.
    noise_figure_db : float, optional
        Receiver noise figure [dB] (``--noise-figure-db``); default the .txrx's, else 0 dB.
    frequency_hz, bandwidth_hz : float, optional
        Carrier frequency and bandwidth [Hz] (``--frequency-hz``, ``--bandwidth-hz``), instead
        of the .setup's or for an export that comes without it.
    temperature_k : float
        Noise temperature [K].

    The map's ``meta`` says where the frequency, bandwidth and noise figure came from, and, for
    each layer, where its height came from: the .txrx's height above the terrain for a
    terrain-referenced set, else the receivers' z in the files (then the ground is taken at
    z = 0, which the meta says).
    """
    options = dict(tx_sets=tx_sets, tx_power_dbm=tx_power_dbm, noise_figure_db=noise_figure_db,
                   frequency_hz=frequency_hz, bandwidth_hz=bandwidth_hz, temperature_k=temperature_k)
    if rx_sets is None:
        return _import_set(folder, rx_set, **options)
    if rx_set is not None:
        raise InputError("give --rx-set (one set) or --rx-sets (layers), not both", key="--rx-sets")
    if not rx_sets or len(set(rx_sets)) != len(rx_sets):
        raise InputError(f"give distinct receiver set ids, got {rx_sets}", key="--rx-sets")
    layers = [_import_set(folder, s, **options) for s in rx_sets]
    reference = layers[0]
    for set_id, layer in zip(rx_sets, layers):
        if not layer.is_grid:
            raise InputError(f"receiver set {set_id} is not a grid ({layer.nx} receiver points); only grids stack "
                             f"into layers", key="--rx-sets")
        if layer.altitude_m is None:
            z = np.asarray(layer.z_m)
            if z.ndim != 0:
                raise InputError(f"receiver set {set_id} follows the terrain in absolute heights, so its height above "
                                 f"the ground is unknown; it cannot be ordered into a layer", key="--rx-sets")
            object.__setattr__(layer, "altitude_m", np.array([float(z)]))
            layer.meta["altitude_from"] = "the receivers' z in the p2m files (ground taken at z = 0)"
        same = (layer.nx, layer.ny) == (reference.nx, reference.ny) and np.allclose(layer.x_m, reference.x_m, atol=1e-3) \
            and np.allclose(layer.y_m, reference.y_m, atol=1e-3)
        if not same:
            raise InputError(
                f"receiver sets {rx_sets[0]} and {set_id} do not share one x-y grid (set {rx_sets[0]}: "
                f"{reference.nx} x {reference.ny} cells from ({reference.x_m[0]:g}, {reference.y_m[0]:g}) m; set "
                f"{set_id}: {layer.nx} x {layer.ny} from ({layer.x_m[0]:g}, {layer.y_m[0]:g}) m); layers need the "
                f"same cells", key="--rx-sets")
        if layer.tx_names.tolist() != reference.tx_names.tolist():
            raise InputError(f"receiver sets {rx_sets[0]} and {set_id} are reached by different transmitters",
                             key="--rx-sets")
    altitudes = [float(m.altitude_m[0]) for m in layers]
    if len(set(np.round(altitudes, 2))) != len(altitudes):
        raise InputError(f"receiver sets {rx_sets} are not at distinct heights ({altitudes} m)", key="--rx-sets")
    order = np.argsort(altitudes)
    meta = {**reference.meta, "rx_sets": [int(rx_sets[i]) for i in order],
            "layers": [{"rx_set": int(rx_sets[i]), "altitude_m": altitudes[i],
                        "altitude_from": layers[i].meta.get("altitude_from"), "files": layers[i].meta["files"]}
                       for i in order]}
    meta.pop("files", None)
    meta["rx_set"] = None
    meta.pop("altitude_from", None)
    return ChannelMap.stack_layers(layers, meta=meta)


def _import_set(folder: str | Path, rx_set: int | None, *, tx_sets: list[int] | None, tx_power_dbm: float | None,
                noise_figure_db: float | None, frequency_hz: float | None, bandwidth_hz: float | None,
                temperature_k: float) -> ChannelMap:
    """One receiver set of :func:`import_insite`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", source=str(folder))
    frequency_hz = _option(frequency_hz, "--frequency-hz", *FREQUENCY_RANGE_HZ, FREQUENCY_ALLOWED)
    bandwidth_hz = _option(bandwidth_hz, "--bandwidth-hz", 0.0, FREQUENCY_RANGE_HZ[1], BANDWIDTH_ALLOWED, low_open=True)
    tx_power_dbm = _option(tx_power_dbm, "--tx-power-dbm", *TX_POWER_RANGE_DBM,
                           f"a transmit power from {TX_POWER_RANGE_DBM[0]:g} to {TX_POWER_RANGE_DBM[1]:g} dBm")
    noise_figure_db = _option(noise_figure_db, "--noise-figure-db", *NOISE_FIGURE_RANGE_DB,
                              f"a noise figure from {NOISE_FIGURE_RANGE_DB[0]:g} to {NOISE_FIGURE_RANGE_DB[1]:g} dB")
    files = [p for p in sorted(folder.rglob("*.p2m")) if parse_p2m_name(p) and p.is_file()]
    kinds_found = sorted({parse_p2m_name(p)[1] for p in files})
    tables_by_kind = {k: [p for p in files if parse_p2m_name(p)[1] == k] for k in POWER_KINDS}
    kind = next((k for k in POWER_KINDS if tables_by_kind[k]), None)
    if kind is None:
        found = ", ".join(kinds_found) if kinds_found else "no p2m files at all"
        raise InputError(f"no power, pl or pg p2m files; found: {found}", source=str(folder))
    chosen = tables_by_kind[kind]
    setup_path = _one_file(folder, "*.setup")
    txrx_path = _txrx_file(folder, setup_path)
    sets = read_txrx(txrx_path) if txrx_path else {}
    setup = read_setup(setup_path) if setup_path else {}
    radio, radio_from = _radio(setup, setup_path, frequency_hz, bandwidth_hz, folder)

    tables = [read_p2m_table(p) for p in chosen]
    rx_sets = sorted({t.rx_set for t in tables})
    if rx_set is None:
        rx_set = max(rx_sets, key=lambda r: (max(len(t.rx) for t in tables if t.rx_set == r), -r))
    if rx_set not in rx_sets:
        raise InputError(f"receiver set {rx_set} has no {kind} files; sets with files: {rx_sets}", key="--rx-set")
    tables = [t for t in tables if t.rx_set == rx_set and t.tx_set != rx_set]
    available = sorted({t.tx_set for t in tables})
    if tx_sets is not None:
        missing = sorted(set(tx_sets) - set(available))
        if missing:
            raise InputError(f"no {kind} files from transmitter set(s) {missing} to receiver set {rx_set}; "
                             f"available: {available}", key="--tx-sets")
        tables = [t for t in tables if t.tx_set in tx_sets]
    if not tables:
        raise InputError(f"no transmitter other than receiver set {rx_set} itself sends to it", source=str(folder))
    _check_every_point_has_a_file(tables, sets, rx_set, tx_sets, kind, txrx_path, folder)
    tables.sort(key=lambda t: (t.tx_set, t.tx_point))
    reference = tables[0]
    for t in tables[1:]:
        if len(t.rx) != len(reference.rx) or not np.allclose(t.xyz_m, reference.xyz_m, atol=1e-3):
            raise InputError(f"receivers differ from those of {reference.path.name}", source=str(t.path))

    powers, xyz_tx, p_tx, how = [], [], [], set()
    for t in tables:
        info = sets.get(t.tx_set)
        power_tx, power_from = tx_power_dbm, "--tx-power-dbm"
        if power_tx is None and info is not None:
            power_tx, power_from = info.tx_power_dbm, f"set {t.tx_set} in {txrx_path.name}"
        power, rule = _received_power_dbm(t, power_tx, power_from)
        powers.append(power)
        how.add(rule)
        if info is not None and len(info.vertices_m) >= t.tx_point:
            xyz_tx.append(info.vertices_m[t.tx_point - 1])
        else:
            xyz_tx.append([np.nan, np.nan, np.nan])
        p_tx.append(np.nan if power_tx is None else power_tx)

    rx_info = sets.get(rx_set)
    grid = _as_grid(reference.xyz_m, rx_info.grid_shape if rx_info else None)
    if noise_figure_db is not None:
        nf, nf_from = noise_figure_db, "--noise-figure-db"
    elif rx_info is not None and rx_info.noise_figure_db is not None:
        nf, nf_from = rx_info.noise_figure_db, f"set {rx_set} in {txrx_path.name}"
    else:
        nf, nf_from = 0.0, "default 0 dB (no --noise-figure-db, no NoiseFigure in a .txrx)"
    power = np.stack(powers)  # [num_tx, num_rx]
    meta = {
        "source": "insite",
        "folder": str(folder),
        "txrx": str(txrx_path.relative_to(folder)) if txrx_path else None,
        "setup": str(setup_path.relative_to(folder)) if setup_path else None,
        "rx_set": rx_set,
        "rx_set_name": rx_info.name if rx_info else None,
        "tx_sets": sorted({t.tx_set for t in tables}),
        "power_from": sorted(how),
        "files": [t.path.name for t in tables],
        "header_generation": reference.generation,
        "max_reflections": setup.get("max_reflections"),
        "frequency_from": radio_from["frequency_hz"],
        "bandwidth_from": radio_from["bandwidth_hz"],
        "noise_figure_from": nf_from,
        "noise": f"kTB at {temperature_k} K plus noise figure {nf} dB",
        "layout": "grid" if grid else "points",
        **export_place(folder, setup_path),
    }
    common = dict(tx_names=_tx_names(tables, sets), tx_xyz_m=np.asarray(xyz_tx, dtype=float),
                  tx_power_dbm=np.asarray(p_tx), frequency_hz=radio["frequency_hz"], bandwidth_hz=radio["bandwidth_hz"],
                  noise_figure_db=nf, noise_dbm=thermal_noise_dbm(radio["bandwidth_hz"], nf, temperature_k), meta=meta)
    if grid:
        x, y, nx, ny = grid
        z = reference.xyz_m[:, 2].reshape(ny, nx)
        altitude = None
        if rx_info is not None and rx_info.terrain_relative and len(rx_info.vertices_m):
            altitude = np.array([float(rx_info.vertices_m[0][2])])
            meta["altitude_from"] = f"the height above the terrain of set {rx_set} in {txrx_path.name}"
        return ChannelMap(x_m=x, y_m=y, z_m=z if np.ptp(z) > 1e-9 else float(z.flat[0]),
                          rx_power_dbm=power.reshape(len(tables), ny, nx), altitude_m=altitude, **common)
    n = len(reference.rx)
    return ChannelMap(x_m=np.arange(n, dtype=float), y_m=[0.0], z_m=0.0, rx_power_dbm=power.reshape(len(tables), 1, n),
                      points_xyz_m=reference.xyz_m, **common)


# ---- the other output types -------------------------------------------------------------------

TABLE_KINDS = ("power", "pl", "pg", "txloss", "spread", "dspower")
#: Per-path tables: the meaning of the three values after the path number.
PER_PATH_COLUMNS = {"doa": ("phi_deg", "theta_deg", "power_dbm"), "dod": ("phi_deg", "theta_deg", "power_dbm"),
                    "cir": ("phase_deg", "toa_s", "power_dbm")}


@dataclass(frozen=True)
class PerPathTable:
    """A doa, dod or cir p2m file: per receiver, one row per path.

    rx, path : (num_rows,) int (1-based, as in the file); values : (num_rows, 3) in ``columns``;
    num_rx : receivers listed (receivers with no path have no rows).
    """

    path: Path
    kind: str
    num_rx: int
    rx: np.ndarray
    path_number: np.ndarray
    values: np.ndarray
    columns: tuple[str, ...]


def read_per_path_p2m(path: str | Path) -> PerPathTable:
    """A doa, dod or cir p2m file (3.0 fixed width or newer); counts are whole numbers, values finite."""
    path = Path(path)
    parsed = parse_p2m_name(path)
    if parsed is None or parsed[1] not in PER_PATH_COLUMNS:
        raise InputError(f"not a {'/'.join(PER_PATH_COLUMNS)} p2m file name", source=str(path))
    columns = PER_PATH_COLUMNS[parsed[1]]
    lines = [(n, l.split()) for n, l in enumerate(read_p2m_text(path).splitlines(), start=1)
             if l.strip() and not l.lstrip().startswith("#")]
    cursor = 0

    def take(fields: int, layout: str) -> tuple[int, list[str]]:
        nonlocal cursor
        if cursor >= len(lines):
            raise InputError("truncated: fewer rows than the receiver counts announce", source=str(path))
        number, current = lines[cursor]
        cursor += 1
        if len(current) < fields:
            raise InputError(f"line {number}: expected '{layout}', got {' '.join(current)!r}", source=str(path))
        return number, current

    def whole(text: str, number: int, what: str, low: int = 0) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise InputError(f"line {number}: {what} must be a whole number >= {low}, got {text!r}", source=str(path))
        return value

    number, current = take(1, "<number of receivers>")
    num_rx = whole(current[0], number, "the number of receivers")
    rows = []
    for _ in range(num_rx):
        number, current = take(2, "<receiver> <number of paths>")
        rx, count = whole(current[0], number, "the receiver number", 1), whole(current[1], number, "the number of paths")
        for _ in range(count):
            number, current = take(4, f"<path> {' '.join(columns)}")
            try:
                values = [float(v) for v in current[1:4]]
            except ValueError:
                raise InputError(f"line {number}: not a number in {' '.join(current)!r}", source=str(path)) from None
            if not all(math.isfinite(v) for v in values):
                raise InputError(f"line {number}: every number must be finite, got {' '.join(current)!r}",
                                 source=str(path))
            rows.append([rx, whole(current[0], number, "the path number", 1), *values])
    if cursor != len(lines):
        raise InputError(f"line {lines[cursor][0]}: unexpected data after the last receiver", source=str(path))
    data = np.asarray(rows, dtype=float).reshape(-1, 5)
    return PerPathTable(path, parsed[1], num_rx, data[:, 0].astype(int), data[:, 1].astype(int), data[:, 2:], columns)


def read_inputpower(path: str | Path) -> dict[int, float]:
    """``<project>.inputpower.t<set>.p2m``: transmitter point -> input power [W] (finite, >= 0).

    Points are numbered from 0 in the one real file (not from 1 as in the file names).
    """
    path = Path(path)
    out = {}
    for number, line in enumerate(read_p2m_text(path).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            point, watts = line.split()[:2]
            point, watts = int(point), float(watts)
        except ValueError:
            point, watts = -1, math.nan
        if point < 0 or not _within(watts, 0.0, math.inf):
            raise InputError(f"line {number}: expected '<point> <power W>', a whole number >= 0 and a finite power "
                             f">= 0 W, got {line.strip()!r}", source=str(path))
        out[point] = watts
    return out


def read_p2m(path: str | Path):
    """Any InSite p2m output this module knows, by its type in the file name."""
    path = Path(path)
    if ".inputpower." in path.name:
        return read_inputpower(path)
    parsed = parse_p2m_name(path)
    kind = parsed[1] if parsed else None
    if kind in TABLE_KINDS:
        return read_p2m_table(path)
    if kind in PER_PATH_COLUMNS:
        return read_per_path_p2m(path)
    if kind == "paths":
        return read_paths_p2m(path)
    raise InputError(f"unknown p2m type {kind!r}; known: {', '.join((*TABLE_KINDS, *PER_PATH_COLUMNS, 'paths', 'inputpower'))}",
                     source=str(path))


# ---- writing InSite-style outputs -------------------------------------------------------------


def _p2m_header(tx_set: int, tx_name: str, rx_set: int, rx_name: str, column: str) -> str:
    return (f"# <Transmitter Set: Tx: {tx_set} {tx_name} - Point 1> \n# <Receiver Set: Rx: {rx_set} {rx_name}> \n"
            f"# <X(m)> <Y(m)> <Z(m)> <Distance(m)> <{column}>\n")


def write_insite_outputs(channel_map: ChannelMap, folder: str | Path, project: str = "sinroute",
                         paths=None) -> list[Path]:
    """Write ``channel_map`` as an InSite project's outputs (3.4 header style) into ``folder``.

    Per transmitter ``i`` (set ``i + 1``): ``<project>.power.t001_<i+1>.r<R>.p2m`` and ``.pl.``,
    with the receivers as set ``R = num_tx + 1``, and ``.paths.`` (interaction strings and
    points) when ``paths`` (the tracer's :class:`~raytrace.paths.PathSet`) is given; plus ``<project>.txrx`` (positions, powers,
    the grid's side1/side2/spacing or the points, the noise figure) and ``<project>.setup``
    (carrier, bandwidth, max_reflections). Every file is written atomically into a folder that is
    new, empty or sinroute's (:func:`infra.fileio.prepare_output_dir`), never among InSite's own
    files. Returns the paths.
    """
    from infra.fileio import prepare_output_dir, write_text_atomic

    m = channel_map
    unknown = np.isnan(m.tx_xyz_m).any(axis=1) | np.isnan(m.tx_power_dbm)
    if unknown.any():
        raise InputError(f"transmitter {m.tx_names[np.flatnonzero(unknown)[0]]!r} has no known position or power "
                         f"(an export imported without its .txrx), which an InSite .txrx needs")
    folder = prepare_output_dir(folder)
    rx_set = m.num_tx + 1
    if m.is_grid:
        gx, gy = np.meshgrid(m.x_m, m.y_m)  # x fastest, as InSite
        z = np.broadcast_to(m.z_m, gx.shape)
        rx_xyz = np.column_stack([gx.ravel(), gy.ravel(), z.ravel()])
    else:
        rx_xyz = m.points_xyz_m
    written = []
    for i, name in enumerate(m.tx_names):
        distance = np.linalg.norm(rx_xyz - m.tx_xyz_m[i], axis=1)
        power = m.rx_power_dbm[i].ravel()
        reached = np.isfinite(power)
        loss = np.where(reached, m.tx_power_dbm[i] - np.where(reached, power, 0.0), NO_PATH_DB)
        columns = {"power": ("Power(dBm)", np.where(reached, power, -NO_PATH_DB)), "pl": ("PathLoss(dB)", loss)}
        for kind, (column, values) in columns.items():
            rows = [f"{k + 1} {x:.6f} {y:.6f} {zz:.6f} {d:.6f} {v:.6f}"
                    for k, ((x, y, zz), d, v) in enumerate(zip(rx_xyz, distance, values))]
            path = folder / f"{project}.{kind}.t001_{i + 1:02d}.r{rx_set:03d}.p2m"
            write_text_atomic(path, _p2m_header(i + 1, name, rx_set, "receivers", column) + "\n".join(rows) + "\n")
            written.append(path)
        if paths is not None:
            path = folder / f"{project}.paths.t001_{i + 1:02d}.r{rx_set:03d}.p2m"
            write_text_atomic(path, paths_p2m_text(paths, i, len(rx_xyz), tx_set=i + 1, tx_name=name, rx_set=rx_set,
                                                   rx_name="receivers"))
            written.append(path)

    def location(vertices, extra=""):
        lines = ["begin_<location> ", "begin_<reference> ", "cartesian", "longitude 0.000000000000000",
                 "latitude 0.000000000000000", "visible no", "sealevel", "end_<reference>"]
        lines += [extra] if extra else []
        lines += [f"nVertices {len(vertices)}"] + [f"{x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
        return lines + ["end_<location> "]

    txrx = []
    for i, name in enumerate(m.tx_names):
        txrx += [f"begin_<points> {name}", f"project_id {i + 1}", "active"] + location([m.tx_xyz_m[i]])
        txrx += ["is_transmitter yes", "is_receiver no", "begin_<transmitter> ", f"power {m.tx_power_dbm[i]:.5f}",
                 "end_<transmitter> ", "end_<points>"]
    if m.is_grid:
        origin = rx_xyz[0]
        sides = f"side1 {(m.nx - 1) * m.cell_m:.5f}\nside2 {(m.ny - 1) * m.cell_m:.5f}\nspacing {m.cell_m:.5f}"
        txrx += ["begin_<grid> receivers", f"project_id {rx_set}", "active"] + location([origin], sides)
        closing = "end_<grid>"
    else:
        txrx += ["begin_<points> receivers", f"project_id {rx_set}", "active"] + location(rx_xyz)
        closing = "end_<points>"
    txrx += ["is_transmitter no", "is_receiver yes", "begin_<receiver> ", f"NoiseFigure {m.noise_figure_db:.5f}",
             "end_<receiver> ", closing]
    path = folder / f"{project}.txrx"
    write_text_atomic(path, "Format type:keyword version: 1.1.0\n" + "\n".join(txrx) + "\n")
    written.append(path)

    max_reflections = m.meta_value("scenario", "tracer", "max_reflections", kind=int, default=0)
    max_diffractions = m.meta_value("scenario", "tracer", "max_diffractions", kind=int, default=0) \
        if m.meta_value("scenario", "tracer", "diffraction", kind=bool, default=False) else 0
    setup = ["Format type:keyword version: 1.1.0", f"begin_<project> {project}", "begin_<studyarea> sinroute",
             f"max_reflections {max_reflections}", f"max_wedge_diffractions {max_diffractions}", "end_<studyarea>",
             "begin_<Waveform> carrier",
             f"CarrierFrequency {m.frequency_hz:.3f}", f"bandwidth {m.bandwidth_hz:.3f}", "end_<Waveform>",
             "begin_<OutputRequests> ", "ReceivedPower yes", "Pathloss yes", "end_<OutputRequests>",
             "end_<project>"]
    path = folder / f"{project}.setup"
    write_text_atomic(path, "\n".join(setup) + "\n")
    written.append(path)
    return written

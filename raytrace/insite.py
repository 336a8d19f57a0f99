"""Wireless InSite exports: p2m output files, the .txrx and .setup of a project, into a ChannelMap.

p2m files are named ``<project>.<type>.t<TxPoint>_<TxSet>.r<RxSet>.p2m`` (3- or 4-digit, or
unpadded, set ids). Three header generations occur (3.0 fixed width with E-notation, 3.2, 3.4+);
every one is read by skipping ``#`` lines and splitting the rest on white space. Received power
comes from ``power`` files when present, otherwise from ``pg`` or ``pl`` plus the transmit
power of the ``.txrx`` (or ``--tx-power-dbm``); ``-250 dBm`` / ``PL 250`` / ``PG -250`` mean
no path. See ``shared/docs/INSITE_FORMATS.md``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from maps.errors import InputError
from maps.insite import Block, parse_keyword_file

from .channelmap import ChannelMap
from .physics import thermal_noise_dbm

P2M_NAME = re.compile(r"^(?P<project>.+)\.(?P<kind>[A-Za-z_]+)\.t(?P<tx_point>\d+)_(?P<tx_set>\d+)\.r(?P<rx_set>\d+)\.p2m$",
                      re.IGNORECASE)
POWER_KINDS = ("power", "pg", "pl")
NO_PATH_DB = 250.0


@dataclass(frozen=True)
class P2mTable:
    """Rows of a power/pl/pg p2m file: rx index, x, y, z [m], distance [m], value (dBm or dB)."""

    path: Path
    kind: str
    tx_point: int
    tx_set: int
    rx_set: int
    rx: np.ndarray
    xyz_m: np.ndarray
    distance_m: np.ndarray
    value: np.ndarray
    header: list[str] = field(default_factory=list)

    @property
    def generation(self) -> str:
        text = " ".join(self.header)
        if "<Transmitter Set:" in text:
            return "3.4+"
        if "Receiver Set:" in text:
            return "3.0"
        return "3.2"


def parse_p2m_name(path: Path):
    match = P2M_NAME.match(path.name)
    if not match:
        return None
    return (match["project"], match["kind"].lower(), int(match["tx_point"]), int(match["tx_set"]), int(match["rx_set"]))


def _text(path: Path) -> str:
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def read_p2m_table(path: str | Path) -> P2mTable:
    """A power, pl or pg p2m file (any header generation, CRLF or LF)."""
    path = Path(path)
    parsed = parse_p2m_name(path)
    if parsed is None:
        raise InputError("not an InSite p2m file name (<project>.<type>.t<point>_<txset>.r<rxset>.p2m)", source=str(path))
    _, kind, tx_point, tx_set, rx_set = parsed
    header, rows = [], []
    for number, line in enumerate(_text(path).splitlines(), start=1):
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
    if not rows:
        raise InputError("no receiver rows (truncated or empty file)", source=str(path))
    data = np.asarray(rows)
    return P2mTable(path, kind, tx_point, tx_set, rx_set, data[:, 0].astype(int), data[:, 1:4], data[:, 4], data[:, 5],
                    header)


# ---- project files ----------------------------------------------------------------------------


@dataclass(frozen=True)
class InsiteSet:
    """A transmitter or receiver set of a .txrx: kind (points, grid, route...), id, name, active,
    vertices [m], grid side1/side2/spacing [m], transmit power [dBm], noise figure [dB]."""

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

    @property
    def grid_shape(self) -> tuple[int, int] | None:
        """(nx, ny) of a grid set: floor(side / spacing) + 1 along each side (with a tolerance)."""
        if self.side1_m is None or not self.spacing_m:
            return None
        return (int(np.floor(self.side1_m / self.spacing_m + 1e-6)) + 1, int(np.floor(self.side2_m / self.spacing_m + 1e-6)) + 1)


def _float(block: Block, key: str, path: Path):
    value = block.value(key)
    if value is None:
        return None
    try:
        return float(value.split()[0])
    except (ValueError, IndexError):
        raise InputError(f"line {block.line}: {key} is not a number ({value!r})", source=str(path)) from None


def read_txrx(path: str | Path) -> dict[int, InsiteSet]:
    """The sets of a .txrx file by project_id."""
    path = Path(path)
    sets = {}
    for block in parse_keyword_file(path).children:
        project_id = block.value("project_id")
        if project_id is None:
            continue
        location = (block.find_all("location") or [None])[0]
        vertices, side1 = np.zeros((0, 3)), None
        terrain_relative = False
        if location is not None:
            numbers = [text for _, text in location.lines if text.split()[0].lstrip("-").replace(".", "", 1).isdigit()]
            vertices = np.array([[float(v) for v in t.split()[:3]] for t in numbers]) if numbers else vertices
            side1 = _float(location, "side1", path)
            reference = (location.find_all("reference") or [None])[0]
            terrain_relative = reference is not None and "terrain" in reference.flags()
        tx = (block.find_all("transmitter") or [None])[0]
        rx = (block.find_all("receiver") or [None])[0]
        sets[int(project_id)] = InsiteSet(
            kind=block.tag, set_id=int(project_id), name=block.name, active="inactive" not in block.flags(),
            vertices_m=vertices, side1_m=side1,
            side2_m=_float(location, "side2", path) if location is not None else None,
            spacing_m=_float(location, "spacing", path) if location is not None else None,
            terrain_relative=terrain_relative,
            tx_power_dbm=_float(tx, "power", path) if tx is not None else None,
            noise_figure_db=_float(rx, "NoiseFigure", path) if rx is not None else None,
        )
    return sets


def read_setup(path: str | Path) -> dict:
    """Carrier frequency [Hz], bandwidth [Hz] and max_reflections from a .setup file."""
    path = Path(path)
    out = {}
    for _, line in _keyword_lines(parse_keyword_file(path)):
        parts = line.split()
        if len(parts) >= 2 and parts[0] in ("CarrierFrequency", "bandwidth", "max_reflections") and parts[0] not in out:
            try:
                out[parts[0]] = float(parts[1])
            except ValueError:
                raise InputError(f"{parts[0]} is not a number ({parts[1]!r})", source=str(path)) from None
    return {"frequency_hz": out.get("CarrierFrequency"), "bandwidth_hz": out.get("bandwidth"),
            "max_reflections": None if "max_reflections" not in out else int(out["max_reflections"])}


def _keyword_lines(block: Block):
    yield from block.lines
    for child in block.children:
        yield from _keyword_lines(child)


# ---- import -----------------------------------------------------------------------------------


def _received_power_dbm(table: P2mTable, tx_power_dbm: float | None) -> tuple[np.ndarray, str]:
    if table.kind == "power":
        return np.where(table.value <= -NO_PATH_DB, -np.inf, table.value), "power"
    if tx_power_dbm is None:
        raise InputError(f"{table.kind} files need the transmit power: give a .txrx with it or --tx-power-dbm",
                         source=str(table.path))
    if table.kind == "pg":
        return np.where(table.value <= -NO_PATH_DB, -np.inf, tx_power_dbm + table.value), "pg + tx power"
    return np.where(table.value >= NO_PATH_DB, -np.inf, tx_power_dbm - table.value), "pl + tx power"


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


def import_insite(folder: str | Path, *, rx_set: int | None = None, tx_sets: list[int] | None = None,
                  tx_power_dbm: float | None = None, noise_figure_db: float | None = None,
                  temperature_k: float = 290.0) -> ChannelMap:
    """Received power of every transmitter point of ``tx_sets`` at the receivers of ``rx_set``.

    ``rx_set`` defaults to the set with the most receivers; ``tx_sets`` to every set that sent
    to it (its own set excluded: a station is not its own receiver).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", source=str(folder))
    files = [p for p in sorted(folder.rglob("*.p2m")) if parse_p2m_name(p)]
    kinds_found = sorted({parse_p2m_name(p)[1] for p in files})
    tables_by_kind = {k: [p for p in files if parse_p2m_name(p)[1] == k] for k in POWER_KINDS}
    kind = next((k for k in POWER_KINDS if tables_by_kind[k]), None)
    if kind is None:
        found = ", ".join(kinds_found) if kinds_found else "no p2m files at all"
        raise InputError(f"no power, pl or pg p2m files; found: {found}", source=str(folder))
    chosen = tables_by_kind[kind]
    txrx_files = sorted(folder.rglob("*.txrx"))
    setup_files = sorted(folder.rglob("*.setup"))
    sets = read_txrx(txrx_files[0]) if txrx_files else {}
    setup = read_setup(setup_files[0]) if setup_files else {}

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
    tables.sort(key=lambda t: (t.tx_set, t.tx_point))
    reference = tables[0]
    for t in tables[1:]:
        if len(t.rx) != len(reference.rx) or not np.allclose(t.xyz_m, reference.xyz_m, atol=1e-3):
            raise InputError(f"receivers differ from those of {reference.path.name}", source=str(t.path))

    powers, names, xyz_tx, p_tx, how = [], [], [], [], set()
    for t in tables:
        info = sets.get(t.tx_set)
        power_tx = tx_power_dbm if tx_power_dbm is not None else (info.tx_power_dbm if info else None)
        power, rule = _received_power_dbm(t, power_tx)
        powers.append(power)
        how.add(rule)
        base = info.name.replace(" ", "_") if info else f"tx{t.tx_set}"
        names.append(base if sum(1 for u in tables if u.tx_set == t.tx_set) == 1 else f"{base}_{t.tx_point}")
        if info is not None and len(info.vertices_m) >= t.tx_point:
            xyz_tx.append(info.vertices_m[t.tx_point - 1])
        else:
            xyz_tx.append([np.nan, np.nan, np.nan])
        p_tx.append(np.nan if power_tx is None else power_tx)

    rx_info = sets.get(rx_set)
    grid = _as_grid(reference.xyz_m, rx_info.grid_shape if rx_info else None)
    frequency = setup.get("frequency_hz")
    bandwidth = setup.get("bandwidth_hz")
    if not frequency or not bandwidth:
        raise InputError("carrier frequency and bandwidth are needed: put the project's .setup in the folder",
                         source=str(folder))
    nf = noise_figure_db if noise_figure_db is not None else (rx_info.noise_figure_db if rx_info and rx_info.noise_figure_db is not None else 0.0)
    power = np.stack(powers)  # [num_tx, num_rx]
    meta = {
        "source": "insite",
        "folder": str(folder),
        "rx_set": rx_set,
        "rx_set_name": rx_info.name if rx_info else None,
        "tx_sets": sorted({t.tx_set for t in tables}),
        "power_from": sorted(how),
        "files": [t.path.name for t in tables],
        "header_generation": reference.generation,
        "max_reflections": setup.get("max_reflections"),
        "noise": f"kTB at {temperature_k} K plus noise figure {nf} dB",
        "layout": "grid" if grid else "points",
    }
    common = dict(tx_names=names, tx_xyz_m=np.asarray(xyz_tx, dtype=float), tx_power_dbm=np.asarray(p_tx),
                  frequency_hz=frequency, bandwidth_hz=bandwidth, noise_figure_db=nf,
                  noise_dbm=thermal_noise_dbm(bandwidth, nf, temperature_k), meta=meta)
    if grid:
        x, y, nx, ny = grid
        z = reference.xyz_m[:, 2].reshape(ny, nx)
        return ChannelMap(x_m=x, y_m=y, z_m=z if np.ptp(z) > 1e-9 else float(z.flat[0]),
                          rx_power_dbm=power.reshape(len(tables), ny, nx), **common)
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
    """A doa, dod or cir p2m file (3.0 fixed width or newer)."""
    path = Path(path)
    parsed = parse_p2m_name(path)
    if parsed is None or parsed[1] not in PER_PATH_COLUMNS:
        raise InputError(f"not a {'/'.join(PER_PATH_COLUMNS)} p2m file name", source=str(path))
    lines = [(n, l.split()) for n, l in enumerate(_text(path).splitlines(), start=1)
             if l.strip() and not l.lstrip().startswith("#")]
    cursor, rows, number, current = 0, [], 0, []
    try:
        number, current = lines[0]
        num_rx = int(current[0])
        cursor = 1
        for _ in range(num_rx):
            number, current = lines[cursor]
            rx, count = int(current[0]), int(current[1])
            cursor += 1
            for _ in range(count):
                number, current = lines[cursor]
                rows.append([rx, int(current[0]), *(float(v) for v in current[1:4])])
                cursor += 1
    except IndexError:
        raise InputError("truncated: fewer rows than the receiver counts announce", source=str(path)) from None
    except ValueError:
        raise InputError(f"line {number}: not a number in {' '.join(current)!r}", source=str(path)) from None
    if cursor != len(lines):
        raise InputError(f"line {lines[cursor][0]}: unexpected data after the last receiver", source=str(path))
    data = np.asarray(rows, dtype=float).reshape(-1, 5)
    return PerPathTable(path, parsed[1], num_rx, data[:, 0].astype(int), data[:, 1].astype(int), data[:, 2:],
                        PER_PATH_COLUMNS[parsed[1]])


def read_inputpower(path: str | Path) -> dict[int, float]:
    """``<project>.inputpower.t<set>.p2m``: transmitter point -> input power [W]."""
    path = Path(path)
    out = {}
    for number, line in enumerate(_text(path).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            point, watts = line.split()[:2]
            out[int(point)] = float(watts)
        except ValueError:
            raise InputError(f"line {number}: expected '<point> <power W>', got {line.strip()!r}", source=str(path)) from None
    return out


def read_p2m(path: str | Path):
    """Any InSite p2m output this module knows, by its type in the file name."""
    from .paths import read_paths_p2m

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
    (carrier, bandwidth, max_reflections). Every file is written atomically. Returns the paths.
    """
    from maps.fileio import write_text_atomic

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    m = channel_map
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
            from .paths import paths_p2m_text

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

    max_reflections = ((m.meta.get("scenario") or {}).get("tracer") or {}).get("max_reflections", 0)
    setup = ["Format type:keyword version: 1.1.0", f"begin_<project> {project}", "begin_<studyarea> sinroute",
             f"max_reflections {max_reflections}", "end_<studyarea>", "begin_<Waveform> carrier",
             f"CarrierFrequency {m.frequency_hz:.3f}", f"bandwidth {m.bandwidth_hz:.3f}", "end_<Waveform>",
             "begin_<OutputRequests> ", "ReceivedPower yes", "Pathloss yes", "end_<OutputRequests>",
             "end_<project>"]
    path = folder / f"{project}.setup"
    write_text_atomic(path, "\n".join(setup) + "\n")
    written.append(path)
    return written

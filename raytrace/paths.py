"""Propagation paths: one record per ray from a transmitter to a receiver.

:class:`PathSet` is the per-path structure of sinroute, a struct of arrays (as Sionna's
``Paths``): the tracer returns it, and InSite ``paths`` p2m files load into it
(:func:`read_paths_p2m`, both the 8-field generation of 3.2 and older and the 9-field one of
3.3+, which adds the phase). The p2m basics every InSite reader shares (file names, text) live
here too, so that :mod:`raytrace.insite` builds on this module and not the other way round.
"""

from __future__ import annotations

import codecs
import math
import re
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from infra.errors import InputError

P2M_NAME = re.compile(r"^(?P<project>.+)\.(?P<kind>[A-Za-z_]+)\.t(?P<tx_point>\d+)_(?P<tx_set>\d+)\.r(?P<rx_set>\d+)\.p2m$",
                      re.IGNORECASE)


def parse_p2m_name(path: Path) -> tuple[str, str, int, int, int] | None:
    """(project, type in lower case, Tx point, Tx set, Rx set) of a p2m file name, None if not one."""
    match = P2M_NAME.match(path.name)
    if not match:
        return None
    return (match["project"], match["kind"].lower(), int(match["tx_point"]), int(match["tx_set"]), int(match["rx_set"]))


def read_p2m_text(path: Path) -> str:
    """The text of an InSite output file: UTF-8 (a byte-order mark dropped), else Latin-1.

    Headers of some exports are in 8-bit encodings; only their numbers matter, so Latin-1
    (which decodes any byte) is the fallback.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the file ({exc.strerror or exc})", source=str(path)) from None
    raw = raw.removeprefix(codecs.BOM_UTF8)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


@dataclass(frozen=True, eq=False)
class PathSet:
    """Paths of one or more links, path i being ``vertices_m[vertex_offsets[i]:vertex_offsets[i+1]]``.

    Attributes
    ----------
    tx, rx : (num_paths,) int
        Transmitter and receiver index of each path.
    interactions : (num_paths,) str
        Interaction sequence between Tx and Rx, e.g. ``"R-D"`` ("" for line of sight); R
        reflection, D diffraction, DS diffuse scattering, T transmission.
    vertices_m : (num_vertices, 3) float
        Tx, interaction points, Rx of every path, one after another [m].
    vertex_offsets : (num_paths + 1,) int
    power_dbm : (num_paths,) float
        Received power of the path [dBm].
    phase_deg : (num_paths,) float
        Phase [deg]; NaN where the source does not give it.
    delay_s : (num_paths,) float
        Time of arrival [s].
    arrival_theta_deg, arrival_phi_deg, departure_theta_deg, departure_phi_deg : (num_paths,) float
        Angles of arrival and departure, theta from zenith [deg].
    """

    tx: np.ndarray
    rx: np.ndarray
    interactions: np.ndarray
    vertices_m: np.ndarray
    vertex_offsets: np.ndarray
    power_dbm: np.ndarray
    phase_deg: np.ndarray
    delay_s: np.ndarray
    arrival_theta_deg: np.ndarray
    arrival_phi_deg: np.ndarray
    departure_theta_deg: np.ndarray
    departure_phi_deg: np.ndarray

    @property
    def num_paths(self) -> int:
        return len(self.tx)

    def vertices(self, i: int) -> np.ndarray:
        """(num_interactions + 2, 3) points of path ``i`` [m], Tx first, Rx last."""
        return self.vertices_m[self.vertex_offsets[i] : self.vertex_offsets[i + 1]]

    @property
    def num_interactions(self) -> np.ndarray:
        return np.diff(self.vertex_offsets) - 2

    @property
    def length_m(self) -> np.ndarray:
        """(num_paths,) geometric length of every path [m]."""
        segments = np.linalg.norm(np.diff(self.vertices_m, axis=0), axis=1)
        ends = self.vertex_offsets
        cumulative = np.r_[0.0, np.cumsum(segments)]
        return cumulative[ends[1:] - 1] - cumulative[ends[:-1]]


def empty_paths() -> PathSet:
    """A PathSet with no path."""
    empty = np.zeros(0)
    return PathSet(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, object), np.zeros((0, 3)),
                   np.zeros(1, np.int64), *([empty] * 7))


def concatenate_paths(sets: list[PathSet]) -> PathSet:
    """The paths of ``sets``, one set after another, as one PathSet (each set's vertex offsets
    shifted by the vertices before it); :func:`empty_paths` for none."""
    if not sets:
        return empty_paths()
    if len(sets) == 1:
        return sets[0]
    starts = np.cumsum([0] + [s.vertex_offsets[-1] for s in sets[:-1]])
    columns = {f.name: np.concatenate([getattr(s, f.name) for s in sets]) for f in fields(PathSet)
               if f.name != "vertex_offsets"}
    offsets = np.concatenate([[0]] + [s.vertex_offsets[1:] + start for s, start in zip(sets, starts)])
    return PathSet(**columns, vertex_offsets=offsets.astype(np.int64))


def read_paths_p2m(path: str | Path, tx: int = 0) -> PathSet:
    """An InSite ``paths`` p2m file (8- or 9-field path lines, any comment block length)."""
    path = Path(path)
    if parse_p2m_name(path) is None or parse_p2m_name(path)[1] != "paths":
        raise InputError("not an InSite paths p2m file name (<project>.paths.t<point>_<txset>.r<rxset>.p2m)",
                         source=str(path))
    lines = [(n, l.strip()) for n, l in enumerate(read_p2m_text(path).splitlines(), start=1)
             if l.strip() and not l.lstrip().startswith("#")]
    cursor = 0

    def take():
        nonlocal cursor
        if cursor >= len(lines):
            raise InputError("truncated: the file ends inside a receiver's paths", source=str(path))
        cursor += 1
        return lines[cursor - 1]

    def numbers(expected: tuple[int, ...]):
        number, text = take()
        try:
            values = [float(v) for v in text.split()]
        except ValueError:
            raise InputError(f"line {number}: expected numbers, got {text!r}", source=str(path)) from None
        if len(values) not in expected:
            raise InputError(f"line {number}: expected {' or '.join(map(str, expected))} numbers, got {len(values)}",
                             source=str(path))
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"line {number}: every number must be finite, got {text!r}", source=str(path))
        return number, values

    def count(value: float, number: int, what: str, low: int = 0, high: float = math.inf) -> int:
        if not value.is_integer() or not low <= value <= high:
            allowed = f"from {low} to {int(high)}" if math.isfinite(high) else f">= {low}"
            raise InputError(f"line {number}: {what} must be a whole number {allowed}, got {value:g}", source=str(path))
        return int(value)

    number, (num_rx,) = numbers((1,))
    num_rx = count(num_rx, number, "the number of receivers")
    records, interactions, vertices, offsets, rx_of = [], [], [], [0], []
    for _ in range(num_rx):
        number, (rx_number, num_paths) = numbers((2,))
        rx_number = count(rx_number, number, "the receiver number", 1, num_rx)
        num_paths = count(num_paths, number, "the number of paths")
        if num_paths > 0:
            numbers((3,))  # receiver summary: total power, mean time of arrival, delay spread
        for _ in range(num_paths):
            number, fields = numbers((8, 9))
            num_inter = count(fields[1], number, "the number of interactions")
            if len(fields) == 8:  # 3.2 and older: no phase
                fields = fields[:3] + [np.nan] + fields[3:]
            line, description = take()
            tokens = description.split("-")
            if tokens[0] != "Tx" or tokens[-1] != "Rx" or len(tokens) - 2 != num_inter:
                raise InputError(f"line {line}: interaction string {description!r} does not match "
                                 f"{num_inter} interaction(s)", source=str(path))
            for _ in range(num_inter + 2):
                _, xyz = numbers((3,))
                vertices.append(xyz)
            records.append(fields[2:])
            interactions.append("-".join(tokens[1:-1]))
            offsets.append(len(vertices))
            rx_of.append(rx_number - 1)
    if cursor != len(lines):
        raise InputError(f"line {lines[cursor][0]}: unexpected data after the last receiver", source=str(path))
    data = np.asarray(records, dtype=float).reshape(-1, 7)
    return PathSet(
        tx=np.full(len(records), tx, dtype=np.int64), rx=np.asarray(rx_of, dtype=np.int64),
        interactions=np.asarray(interactions, dtype=object), vertices_m=np.asarray(vertices, dtype=float).reshape(-1, 3),
        vertex_offsets=np.asarray(offsets, dtype=np.int64), power_dbm=data[:, 0], phase_deg=data[:, 1],
        delay_s=data[:, 2], arrival_theta_deg=data[:, 3], arrival_phi_deg=data[:, 4],
        departure_theta_deg=data[:, 5], departure_phi_deg=data[:, 6],
    )


PATHS_HEADER = """# <Transmitter Set: Tx: {tx_set} {tx_name} - Point 1> 
# <Receiver Set: Rx: {rx_set} {rx_name} > 
# <number of receiver points>
# <receiver point number> <number of paths for this point>
#	rx pt summary:
#	<received power (dBm)>
#	<mean time of arrival (sec)>
#	<delay spread (sec)>
#		path summary:
#		<path number>
#		<total interactions for path> (not including Tx and Rx)
#		<received power(dBm)>
#		<phase(deg)>
#		<time of arrival(sec)>
#		<arrival theta(deg)>
#		<arrival phi(deg)>
#		<departure theta(deg)>
#		<departure phi(deg)>
#			interactions summary:
#			<interaction description> (Tx:transmitter, Rx:receiver, T:transmission, R:reflection, D:diffraction)
#			<cartesian locations of interactions> (including Tx and Rx)
"""


def paths_p2m_text(paths: PathSet, tx: int, num_rx: int, *, tx_set: int, tx_name: str, rx_set: int,
                   rx_name: str) -> str:
    """The InSite ``paths`` p2m text (3.4 style, 9 fields) of transmitter ``tx``'s paths to receivers 0..num_rx-1.

    Per receiver, paths are numbered from the strongest; the summary line gives the total power
    (sum of the path powers), the power-weighted mean time of arrival and the RMS delay spread.
    """
    pick = np.flatnonzero(paths.tx == tx)
    order = pick[np.lexsort((-paths.power_dbm[pick], paths.rx[pick]))]
    starts = np.searchsorted(paths.rx[order], np.arange(num_rx + 1))
    lines = [PATHS_HEADER.format(tx_set=tx_set, tx_name=tx_name, rx_set=rx_set, rx_name=rx_name).rstrip("\n"),
             str(num_rx)]
    for r in range(num_rx):
        mine = order[starts[r]:starts[r + 1]]
        lines.append(f"{r + 1} {len(mine)}")
        if not len(mine):
            continue
        weight = 10.0 ** (paths.power_dbm[mine] / 10.0)
        total = weight.sum()
        mean = float((weight * paths.delay_s[mine]).sum() / total)
        spread = float(np.sqrt(max(0.0, (weight * (paths.delay_s[mine] - mean) ** 2).sum() / total)))
        lines.append(f"{10 * np.log10(total):.4f} {mean:.6e} {spread:.6e}")
        for number, i in enumerate(mine, start=1):
            lines.append(f"{number} {paths.num_interactions[i]} {paths.power_dbm[i]:.4f} {paths.phase_deg[i]:.4f} "
                         f"{paths.delay_s[i]:.6e} {paths.arrival_theta_deg[i]:.4f} {paths.arrival_phi_deg[i]:.4f} "
                         f"{paths.departure_theta_deg[i]:.4f} {paths.departure_phi_deg[i]:.4f}")
            lines.append("-".join(["Tx", *([paths.interactions[i]] if paths.interactions[i] else []), "Rx"]) + " ")
            lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in paths.vertices(i)]
    return "\n".join(lines) + "\n"

"""Wireless InSite geometry: ``.city`` (buildings) and ``.ter`` (terrain) keyword files.

The keyword format nests ``begin_<tag> name`` ... ``end_<tag>`` blocks. Materials are
``begin_<Material>`` blocks with a ``Material N`` id, a type (``LayeredDielectric``,
``DielectricHalfspace``, ``PerfectConductor``, ...) and ``DielectricLayer`` blocks
(``conductivity`` [S/m], ``permittivity``, ``roughness``, ``thickness`` [m]); geometry is
``structure_group`` > ``structure`` > ``sub_structure`` > ``face``, each face with a
``Material`` id, ``nVertices`` and that many ``x y z`` lines. Each ``structure`` of a .city
is one building; every face of a .ter is terrain.

A .city whose reference is ``terrain`` gives heights above the terrain: loaded with a .ter,
each structure is lifted onto the lowest terrain point under its base.
"""

from __future__ import annotations

import codecs
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import mapbox_earcut
import numpy as np
import trimesh

from .buildings import ground_plane, surface_elevation_m
from .city import City, city_from_parts
from infra.errors import InputError
from infra.fileio import read_bytes
from .geo import frame_for_lonlat
from .materials import MATERIALS, fixed_material

INSITE_GEOMETRY_SUFFIXES = (".city", ".ter", ".object")
#: Largest |x|, |y|, |z| of a point [m]: InSite's frame is local around its reference point.
COORDINATE_LIMIT_M = 1e7


@dataclass
class Block:
    """One ``begin_<tag> name`` ... ``end_<tag>`` block: its own lines and nested blocks."""

    tag: str
    name: str
    line: int
    lines: list[tuple[int, str]] = field(default_factory=list)
    children: list["Block"] = field(default_factory=list)

    def find_all(self, tag: str) -> list["Block"]:
        return [c for c in self.children if c.tag == tag]

    def value(self, key: str) -> str | None:
        entry = self.entry(key)
        return None if entry is None else entry[1]

    def entry(self, key: str) -> tuple[int, str] | None:
        """(line number, value) of the first ``key value`` line of the block, None without one."""
        for number, text in self.lines:
            parts = text.split(None, 1)
            if parts and parts[0] == key:
                return number, parts[1].strip() if len(parts) > 1 else ""
        return None

    def flags(self) -> set[str]:
        return {text.strip() for _, text in self.lines if len(text.split()) == 1}


_BEGIN = re.compile(r"^begin_<([^>]+)>\s*(.*)$")
_END = re.compile(r"^end_<([^>]+)>\s*$")


def _keyword_text(raw: bytes, path: Path) -> str:
    """The text of a keyword file: UTF-16 or UTF-8 after a byte-order mark (Windows editors write
    one), else ASCII or any 8-bit encoding (read as Latin-1, which never fails)."""
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError as exc:
            raise InputError(f"starts with a UTF-16 byte-order mark but is not UTF-16 text ({exc.reason})",
                             source=str(path)) from None
    if raw.startswith(codecs.BOM_UTF8):
        raw = raw[len(codecs.BOM_UTF8):]
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            pass
    return raw.decode("ascii") if raw.isascii() else raw.decode("latin-1")


def parse_keyword_file(path: Path) -> Block:
    """The nested blocks of an InSite keyword file (any line ending; UTF-8 or UTF-16 with a
    byte-order mark, or any 8-bit encoding)."""
    text = _keyword_text(read_bytes(path), path)
    if not text.strip():
        raise InputError("the file is empty", source=str(path))
    root = Block("file", path.name, 0)
    stack = [root]
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        begin = _BEGIN.match(stripped)
        if begin:
            block = Block(begin.group(1), begin.group(2).strip(), number)
            stack[-1].children.append(block)
            stack.append(block)
            continue
        end = _END.match(stripped)
        if end:
            if len(stack) == 1 or stack[-1].tag != end.group(1):
                expected = stack[-1].tag if len(stack) > 1 else "nothing"
                raise InputError(f"line {number}: end_<{end.group(1)}> closes <{expected}>", source=str(path))
            stack.pop()
            continue
        stack[-1].lines.append((number, stripped))
    if len(stack) > 1:
        raise InputError(f"truncated: begin_<{stack[-1].tag}> at line {stack[-1].line} is never closed",
                         source=str(path))
    return root


def _slug(name: str) -> str:
    return "insite_" + (re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "material")


def _materials(top: Block, path: Path) -> tuple[dict[int, str], dict]:
    """InSite material id -> City material name, and the custom Materials."""
    ids, custom = {}, {}
    for block in top.find_all("Material"):
        try:
            material_id = int(block.value("Material"))
        except (TypeError, ValueError):
            raise InputError(f"line {block.line}: material {block.name!r} has no 'Material N' id", source=str(path)) from None
        name = _slug(block.name)
        kinds = block.flags()
        layers = block.find_all("DielectricLayer")
        if "PerfectConductor" in kinds or "PEC" in kinds:
            custom[name] = replace(MATERIALS["metal"], name=name, source=f"InSite {path.name}: {block.name} (PEC)")
        elif layers:
            layer = layers[0]
            eps = _number(layer, "permittivity", path, "a finite number >= 1", lambda v: v >= 1)
            sigma = _number(layer, "conductivity", path, "a finite number >= 0 [S/m]", lambda v: v >= 0)
            thickness = _number(layer, "thickness", path, "a finite number >= 0 [m]", lambda v: v >= 0, default=0.0)
            half_space = "DielectricHalfspace" in kinds or thickness <= 0
            custom[name] = fixed_material(
                name, eps, sigma, thickness_m=None if half_space else thickness,
                source=f"InSite {path.name}: {block.name} ({'half-space' if half_space else f'{len(layers)} layer(s)'})",
            )
        else:
            raise InputError(f"line {block.line}: material {block.name!r} has no DielectricLayer", source=str(path))
        ids[material_id] = name
    return ids, custom


def _number(block: Block, key: str, path: Path, allowed: str, ok, default: float | None = None) -> float:
    """The number on the ``key`` line of ``block``: finite and ``ok``, else an InputError naming the
    line and what is ``allowed``; ``default`` when there is no such line (an error if None)."""
    entry = block.entry(key)
    if entry is None:
        if default is None:
            raise InputError(f"line {block.line}: begin_<{block.tag}> needs a {key!r} line ({allowed})",
                             source=str(path))
        return default
    number, text = entry
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not math.isfinite(value) or not ok(value):
        raise InputError(f"line {number}: {key} must be {allowed}, got {text!r}", source=str(path))
    return value


def _triangulate(vertices: np.ndarray) -> np.ndarray:
    """(k, 3) planar polygon -> (k - 2, 3) triangles (indices), by ear clipping in its plane."""
    if len(vertices) == 3:
        return np.array([[0, 1, 2]])
    normal = np.zeros(3)
    for a, b in zip(vertices, np.roll(vertices, -1, axis=0)):  # Newell's method
        normal += np.cross(a, b)
    norm = np.linalg.norm(normal)
    if norm == 0:
        return np.zeros((0, 3), dtype=np.int64)
    normal /= norm
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    flat = np.column_stack([vertices @ u, vertices @ v])
    triangles = mapbox_earcut.triangulate_float64(flat, np.array([len(flat)], dtype=np.uint32))
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    # keep the winding of the InSite face (its normal)
    if len(triangles):
        a, b, c = vertices[triangles[0]]
        if np.dot(np.cross(b - a, c - a), normal) < 0:
            triangles = triangles[:, ::-1]
    return triangles


def is_number(text: str) -> bool:
    """Whether ``text`` reads as a float (nan and inf too: callers refuse those as values)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _faces(structure: Block, path: Path, ids: dict[int, str]):
    """(vertices (n, 3), triangles (m, 3), material name per triangle, number of InSite faces)
    of all faces below ``structure``."""
    vertices, triangles, materials = [], [], []
    offset = 0
    stack = [structure]
    while stack:
        block = stack.pop()
        stack.extend(reversed(block.children))
        if block.tag != "face":
            continue
        try:
            material_id = int(block.value("Material"))
            count = int(block.value("nVertices"))
        except (TypeError, ValueError):
            raise InputError(f"line {block.line}: face needs 'Material' and 'nVertices' lines with integers",
                             source=str(path)) from None
        if count < 3:
            raise InputError(f"line {block.line}: face has nVertices {count}; a face needs at least 3",
                             source=str(path))
        xyz = []
        for number, text in block.lines:
            values = text.split()
            if is_number(values[0]):  # vertex lines start with a number, keyword lines with a name
                if len(values) < 3 or not all(is_number(v) and abs(float(v)) <= COORDINATE_LIMIT_M for v in values[:3]):
                    raise InputError(f"line {number}: a vertex must be x y z, finite numbers within "
                                     f"+-{COORDINATE_LIMIT_M:g} m, got {text!r}", source=str(path))
                xyz.append([float(v) for v in values[:3]])
        xyz = np.array(xyz, dtype=float).reshape(-1, 3)
        if len(xyz) != count:
            raise InputError(f"line {block.line}: face has nVertices {count} but {len(xyz)} vertex lines",
                             source=str(path))
        if material_id not in ids:
            raise InputError(f"line {block.line}: face uses Material {material_id}, not defined in the file",
                             source=str(path))
        if count > 3 and np.allclose(xyz[0], xyz[-1]):
            xyz = xyz[:-1]
        tri = _triangulate(xyz)
        vertices.append(xyz)
        triangles.append(tri + offset)
        materials.extend([ids[material_id]] * len(tri))
        offset += len(xyz)
    if not vertices:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), [], 0
    return np.concatenate(vertices), np.concatenate(triangles), materials, len(vertices)


def city_from_insite(paths: list[str | Path]) -> City:
    """Buildings (.city) and terrain (.ter) of an InSite project as one City."""
    paths = [Path(p) for p in paths]
    buildings, terrain, custom = [], [], {}
    reference_lonlat, city_on_terrain = None, False
    face_counts = {}
    for path in paths:
        if path.suffix.lower() not in INSITE_GEOMETRY_SUFFIXES:
            raise InputError(f"not an InSite geometry file (allowed: {', '.join(INSITE_GEOMETRY_SUFFIXES)})",
                             source=str(path))
        root = parse_keyword_file(path)
        tops = [b for b in root.children if b.tag in ("city", "terrain", "object")]
        if not tops:
            raise InputError("no begin_<city>, begin_<terrain> or begin_<object> block", source=str(path))
        for top in tops:
            ids, materials = _materials(top, path)
            custom.update(materials)
            reference = (top.find_all("reference") or [None])[0]
            if reference is not None:
                lon = _number(reference, "longitude", path, "a finite number from -180 to 180 [deg]",
                              lambda v: -180 <= v <= 180, default=0.0)
                lat = _number(reference, "latitude", path, "a finite number from -90 to 90 [deg]",
                              lambda v: -90 <= v <= 90, default=0.0)
                if (lon, lat) != (0.0, 0.0):
                    reference_lonlat = (lon, lat)
                if top.tag in ("city", "object") and "terrain" in reference.flags():
                    city_on_terrain = True
            num_faces = 0
            for group in top.find_all("structure_group"):
                for structure in group.find_all("structure"):
                    v, t, m, count = _faces(structure, path, ids)
                    num_faces += count
                    if len(t):
                        (terrain if top.tag == "terrain" else buildings).append((v, t, m))
            face_counts[path.name] = num_faces

    terrain_mesh = None
    if terrain:
        terrain_mesh = trimesh.util.concatenate([trimesh.Trimesh(v, t, process=False) for v, t, _ in terrain])
    parts, heights, lifted = [], [], 0
    for v, t, m in _buildings_of_structures(buildings):
        base_z = float(v[:, 2].min())
        if city_on_terrain and terrain_mesh is not None:
            under = surface_elevation_m(terrain_mesh, v[np.isclose(v[:, 2], base_z)][:, :2])
            lift = float(np.nanmin(under)) if np.isfinite(under).any() else None
            if lift is not None:
                v = v + [0.0, 0.0, lift]
                base_z += lift
                lifted += 1
        parts.extend(_split_by_material(v, t, m, len(heights)))
        heights.append(float(v[:, 2].max()) - base_z)
    for v, t, m in terrain:
        parts.extend(_split_by_material(v, t, m, -1))
    if not parts:
        raise InputError("no faces", source=",".join(str(p) for p in paths))
    if not terrain:
        all_v = np.concatenate([v for v, _, _ in buildings])
        (x0, y0), (x1, y1) = all_v[:, :2].min(axis=0), all_v[:, :2].max(axis=0)
        parts.append((ground_plane(x0, y0, x1, y1, float(all_v[:, 2].min())), "concrete", -1))
    crs = origin = None
    if reference_lonlat is not None:
        try:
            frame = frame_for_lonlat(*reference_lonlat)
        except InputError as exc:  # a reference near a pole, outside every UTM zone
            raise InputError(f"the reference {exc}", source=",".join(str(p) for p in paths)) from None
        crs, origin = frame.crs, frame.origin
    report = {
        "source": "insite",
        "files": [p.name for p in paths],
        "faces_per_file": face_counts,
        "buildings": len(heights),
        "terrain": bool(terrain),
        "ground_plane_added": not terrain,
        "buildings_lifted_onto_terrain": lifted,
        "reference_lonlat": list(reference_lonlat) if reference_lonlat else None,
        "note": "InSite's cartesian frame is a local tangent plane; crs/origin place it in UTM approximately",
    }
    return city_from_parts(parts, heights, crs=crs, origin=origin, custom_materials=custom, report=report,
                           name="+".join(p.name for p in paths))


def _buildings_of_structures(structures):
    """Each structure is a building; a file with a single structure (DeepMIMO's exports put a
    whole city into one) is split into the connected pieces of its surface."""
    if len(structures) != 1:
        yield from structures
        return
    for v, t, m in structures:
        mesh = trimesh.Trimesh(v, t, process=False)
        mesh.merge_vertices()
        labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
        m = np.asarray(m)
        for label in np.unique(labels):
            faces = np.flatnonzero(labels == label)
            used, inverse = np.unique(mesh.faces[faces], return_inverse=True)
            yield mesh.vertices[used].copy(), inverse.reshape(-1, 3), m[faces].tolist()


def _split_by_material(vertices, triangles, materials, building):
    materials = np.asarray(materials)
    for name in sorted(set(materials.tolist())):
        mesh = trimesh.Trimesh(vertices, triangles[materials == name], process=False)
        mesh.remove_unreferenced_vertices()
        yield mesh, str(name), building

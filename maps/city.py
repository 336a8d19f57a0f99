"""`City`: one triangle mesh of buildings and ground, a material per face, and its place on Earth.

Files
-----
A City is saved as GLB (the default), PLY or OBJ, and each keeps what the tracer needs:

- GLB: one mesh node per material (the node is named after the material); the City's own
  fields (CRS, origin, building of each face, building heights, load report) sit in the
  scene's ``extras`` under ``sinroute_city``.
- PLY (binary little-endian): per-face ``material`` and ``building`` integer properties,
  material names and the City fields in ``comment sinroute ...`` header lines.
- OBJ: ``usemtl <material>`` groups, the City fields in a ``# sinroute-city`` comment line.

PLY and OBJ fields also count the vertices and faces, so that a cut file is told from a whole
one (files written before the counts still load). A mesh file written by another tool loads
too (:func:`load_city`), with every face given ``default_material`` and buildings found as
connected components above the ground. Whatever the format, a City has finite vertices, faces
that index them and materials that are known (:data:`maps.materials.MATERIALS` or the city's
``custom_materials``); a file that breaks one of these is an InputError naming it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from infra.errors import InputError, short_repr
from infra.fileio import atomic_path, read_bytes, require_file, write_bytes_atomic
from infra.lazy import LazyModule

from .materials import DEFAULT_MATERIAL, MATERIALS, Material, material_from_dict, material_to_dict

trimesh = LazyModule("trimesh")  # imported on first use: city_summary needs none of it

CITY_FORMAT_VERSION = 1
CITY_SUFFIXES = (".glb", ".ply", ".obj")


def _summary(name, heights, num_faces, bounds_m, material_faces: dict, crs, origin, custom_materials,
             report) -> dict:
    """What :meth:`City.summary` says, from the parts of a city (shared with :func:`city_summary`)."""
    heights = np.asarray(heights, dtype=float)
    out = {
        "kind": "city",
        "name": name,
        "num_buildings": int(len(heights)),
        "num_faces": int(num_faces),
        "bounds_m": np.round(np.asarray(bounds_m, dtype=float), 3).tolist(),
        "height_m": (
            {
                "min": round(float(heights.min()), 3),
                "median": round(float(np.median(heights)), 3),
                "max": round(float(heights.max()), 3),
            }
            if len(heights)
            else None
        ),
        "crs": crs,
        "origin": None if origin is None else [float(v) for v in origin],
        "materials": {str(n): int(c) for n, c in sorted(material_faces.items())},
    }
    if custom_materials:
        out["custom_materials"] = {n: material_to_dict(m) for n, m in sorted(custom_materials.items())}
    if report:
        out["report"] = report
    return out


@dataclass(frozen=True, eq=False)
class City:
    """Buildings and ground as one mesh, with a material for every face.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        All faces, in a local frame [m]: x east, y north, z up, ground near z = 0.
    face_material : (num_faces,) int32
        Index into ``materials`` for every face.
    materials : tuple of str
        Material names (keys of :data:`maps.materials.MATERIALS`).
    face_building : (num_faces,) int32
        Building index of every face, -1 for ground and terrain.
    building_height_m : (num_buildings,) float
        Height of each building above its base [m].
    crs : str or None
        CRS of the local frame's parent (``"EPSG:32632"``), ``None`` for a synthetic city.
    origin : (2,) float or None
        Coordinates in ``crs`` of the local frame's (0, 0) [m].
    name : str
        Where the city came from (``pisa-like seed 0``, a file name, ...).
    report : dict
        What building the city did: counts read, dropped and why, rules applied.
    custom_materials : dict of str to Material
        Materials of this city that are not in :data:`maps.materials.MATERIALS` (InSite
        dielectric layers, Sionna slabs with their thickness); they take precedence.
    """

    mesh: trimesh.Trimesh
    face_material: np.ndarray
    materials: tuple[str, ...]
    face_building: np.ndarray
    building_height_m: np.ndarray
    crs: str | None = None
    origin: tuple[float, float] | None = None
    name: str = ""
    report: dict = field(default_factory=dict)
    custom_materials: dict = field(default_factory=dict)

    def __post_init__(self):
        # ValueErrors: the loaders of files turn them into InputErrors naming the file.
        num_faces = len(self.mesh.faces)
        if self.face_material.shape != (num_faces,) or self.face_building.shape != (num_faces,):
            raise ValueError("face_material and face_building need one entry per face")
        if num_faces and (self.face_material.min() < 0 or self.face_material.max() >= len(self.materials)):
            raise ValueError("face_material indexes outside materials")
        check_mesh(self.mesh.vertices, self.mesh.faces)
        unknown = [name for name in self.materials if name not in self.custom_materials and name not in MATERIALS]
        if unknown:
            raise ValueError(f"unknown material {unknown[0]!r}: neither one of the city's custom_materials "
                             f"({', '.join(sorted(self.custom_materials)) or 'none'}) nor a known material "
                             f"({', '.join(sorted(MATERIALS))})")
        heights = np.asarray(self.building_height_m)
        if heights.ndim != 1 or not np.isfinite(heights).all():
            raise ValueError("building_height_m must be a list of finite numbers [m]")

    def derived(self, name: str, build):
        """``build()``, computed once per content of this city and kept with it (the tracer's
        duplicate-free mesh, planar faces and edges, which cost a fifth of a trace of a large
        scene: a second trace of the same city, as a sweep or the demo makes, skips them). The
        value is kept under ``name`` with a fingerprint of the mesh (trimesh's hash, which follows
        changes made through the mesh: assigning its vertices or faces, editing them in place,
        its transforms; as trimesh's own caches, not an edit through a plain numpy view of them)
        and of the faces' materials and buildings: a city changed since is given a new value.
        Not pickled (a copy sent to another process computes its own)."""
        stamp = (hash(self.mesh), hashlib.blake2b(np.ascontiguousarray(self.face_material).tobytes()
                                                  + np.ascontiguousarray(self.face_building).tobytes(),
                                                  digest_size=16).digest())
        kept = self.__dict__.setdefault("_derived", {})
        if name in kept and kept[name][0] == stamp:
            return kept[name][1]
        value = build()
        kept[name] = (stamp, value)
        return value

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_derived"}

    @property
    def num_faces(self) -> int:
        return int(len(self.mesh.faces))

    @property
    def num_buildings(self) -> int:
        return int(len(self.building_height_m))

    @property
    def bounds_m(self) -> np.ndarray:
        """(2, 3) array: min and max corner of the mesh [m]."""
        return np.asarray(self.mesh.bounds, dtype=float)

    def material(self, name: str) -> Material:
        """The Material of a name used by this city (its own first, then the global table)."""
        if name in self.custom_materials:
            return self.custom_materials[name]
        if name in MATERIALS:
            return MATERIALS[name]
        raise KeyError(f"material {name!r} is neither in the city nor in the material table")

    def face_material_names(self) -> np.ndarray:
        """(num_faces,) array of material names."""
        return np.asarray(self.materials, dtype=object)[self.face_material]

    def summary(self) -> dict:
        """JSON-ready description, as ``sinroute info`` prints it."""
        names, counts = np.unique(self.face_material_names(), return_counts=True) if self.num_faces else ([], [])
        return _summary(self.name, self.building_height_m, self.num_faces, self.bounds_m, dict(zip(names, counts)),
                        self.crs, self.origin, self.custom_materials, self.report)

    # ---- saving -------------------------------------------------------------------------

    def _fields_json(self, *, with_counts: bool = False) -> dict:
        """The City's own fields as saved; ``with_counts`` adds ``num_vertices`` and ``num_faces``,
        by which the PLY and OBJ readers tell a truncated file (GLB's ``face_building`` runs count
        the faces of every node)."""
        counts = {"num_vertices": len(self.mesh.vertices), "num_faces": self.num_faces} if with_counts else {}
        return {
            **counts,
            "version": CITY_FORMAT_VERSION,
            "name": self.name,
            "crs": self.crs,
            "origin": None if self.origin is None else [float(v) for v in self.origin],
            "building_height_m": [float(h) for h in self.building_height_m],
            "report": self.report,
            "custom_materials": {n: material_to_dict(m) for n, m in sorted(self.custom_materials.items())},
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the city to ``path`` (.glb, .ply or .obj; ``-`` (standard output) and special files
        such as a FIFO get GLB), atomically. Returns the path."""
        from infra.fileio import is_special

        suffix = ".glb" if str(path) == "-" or is_special(path) else Path(path).suffix.lower()
        path = Path(path)
        if suffix == ".glb":
            data = self._glb_bytes()
        elif suffix == ".ply":
            data = self._ply_bytes()
        elif suffix == ".obj":
            data = self._obj_bytes()
        else:
            raise InputError(
                f"unknown city file type {suffix!r}; allowed: {', '.join(CITY_SUFFIXES)}", source=str(path)
            )
        write_bytes_atomic(path, data)
        return path

    def _glb_bytes(self) -> bytes:
        scene = trimesh.Scene()
        face_building = {}
        for index, material in enumerate(self.materials):
            faces = np.flatnonzero(self.face_material == index)
            if len(faces) == 0:
                continue
            part = self.mesh.submesh([faces], append=True, repair=False)
            scene.add_geometry(part, geom_name=material, node_name=material)
            face_building[material] = _run_length(self.face_building[faces])
        fields = self._fields_json()
        fields["face_building"] = face_building
        scene.metadata["sinroute_city"] = json.dumps(fields, sort_keys=True)
        return scene.export(file_type="glb")

    def _ply_bytes(self) -> bytes:
        vertices = np.asarray(self.mesh.vertices, dtype=_PLY_VERTEX)
        faces = np.asarray(self.mesh.faces)
        header = ["ply", "format binary_little_endian 1.0"]
        header += [f"comment sinroute material {i} {name}" for i, name in enumerate(self.materials)]
        header.append("comment sinroute city " + json.dumps(self._fields_json(with_counts=True), sort_keys=True))
        header += [
            f"element vertex {len(vertices)}",
            "property double x",
            "property double y",
            "property double z",
            f"element face {len(faces)}",
            "property list uchar int vertex_indices",
            "property int material",
            "property int building",
            "end_header",
        ]
        record = np.zeros(len(faces), dtype=_PLY_FACE)
        record["n"] = 3
        record["v"] = faces
        record["m"] = self.face_material
        record["b"] = self.face_building
        return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes() + record.tobytes()

    def _obj_bytes(self) -> bytes:
        lines = ["# sinroute-city " + json.dumps(self._fields_json(with_counts=True), sort_keys=True)]
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(self.mesh.vertices)]
        order = np.lexsort((np.arange(self.num_faces), self.face_material))
        current = None
        for face_index in order:
            material = int(self.face_material[face_index])
            if material != current:
                lines.append(f"usemtl {self.materials[material]}")
                current = material
            a, b, c = self.mesh.faces[face_index] + 1
            lines.append(f"f {a} {b} {c} # b{int(self.face_building[face_index])}")
        return ("\n".join(lines) + "\n").encode("ascii")


#: Farthest a vertex may lie from a city's local origin [m] (a city spans kilometres; a frame's
#: origin takes the projected coordinates).
MAX_COORDINATE_M = 1e7


def check_mesh(vertices, faces) -> None:
    """ValueError unless every vertex is finite and within +-:data:`MAX_COORDINATE_M` (a city's
    files store them as 32-bit floats) and every face indexes the vertices."""
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(vertices).all(axis=1) & (np.abs(vertices) <= MAX_COORDINATE_M).all(axis=1)
    if not finite.all():
        bad = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{int((~finite).sum())} vertices are not finite or lie beyond +-{MAX_COORDINATE_M:g} m "
                         f"(vertex {bad} is {vertices[bad].tolist()}); coordinates must be finite numbers [m] of a "
                         f"local frame")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces use vertex indices {int(faces.min())} to {int(faces.max())}, "
                         f"but the mesh has {len(vertices)} vertices")


def _run_length(values: np.ndarray) -> list[list[int]]:
    """[[value, count], ...] of consecutive runs in a 1-D integer array."""
    if len(values) == 0:
        return []
    starts = np.flatnonzero(np.r_[True, values[1:] != values[:-1]])
    counts = np.diff(np.r_[starts, len(values)])
    return [[int(values[s]), int(c)] for s, c in zip(starts, counts)]


def _run_length_decode(runs) -> np.ndarray:
    if not runs:
        return np.zeros(0, dtype=np.int32)
    values, counts = zip(*runs)
    return np.repeat(np.asarray(values, dtype=np.int32), np.asarray(counts))


def city_from_parts(
    parts: list[tuple[trimesh.Trimesh, str, int | np.ndarray]],
    building_height_m,
    **fields,
) -> City:
    """Join ``(mesh, material, building)`` parts into one City, faces grouped by material.

    ``building`` is the building index of every face of the part (-1 for ground), as one
    integer or an array with one entry per face.
    """
    materials = tuple(sorted({material for _, material, _ in parts}))
    lookup = {name: i for i, name in enumerate(materials)}
    meshes = [mesh for mesh, _, _ in parts]
    mesh = trimesh.util.concatenate(meshes) if meshes else trimesh.Trimesh()
    face_material = np.concatenate(
        [np.full(len(m.faces), lookup[mat], dtype=np.int32) for m, mat, _ in parts] or [np.zeros(0, np.int32)]
    )
    face_building = np.concatenate(
        [np.broadcast_to(np.asarray(b, dtype=np.int32), (len(m.faces),)) for m, _, b in parts]
        or [np.zeros(0, np.int32)]
    )
    # Faces sorted by material (stably), so that every file format, which groups faces by
    # material, gives back the same face order.
    order = np.argsort(face_material, kind="stable")
    if np.any(order != np.arange(len(order))):
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[order], process=False)
        face_material, face_building = face_material[order], face_building[order]
    return City(
        mesh=mesh,
        face_material=face_material,
        materials=materials,
        face_building=face_building,
        building_height_m=np.asarray(building_height_m, dtype=float),
        **fields,
    )


def row_groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, inverse) of the distinct rows of the integer array ``keys`` (n, k), as
    ``np.unique(keys, axis=0, return_index=True, return_inverse=True)`` gives them (groups in the
    rows' lexicographic order, ``first`` the lowest index of each group's rows), through one
    stable lexsort of the columns instead of a sort of the rows as opaque bytes (5 to 10 times
    faster on a city's triangles)."""
    keys = np.asarray(keys)
    n = len(keys)
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.lexsort(keys.T[::-1])  # the first column the primary key; stable among equal rows
    ordered = keys[order]
    new = np.ones(n, dtype=bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


def duplicate_faces(city: City, tolerance_m: float = 1e-3) -> np.ndarray:
    """(num_faces,) bool: the triangles of ``city`` that repeat another one (same three corners
    within ``tolerance_m``). Of each set of copies the one of the lowest building index is not
    marked, ground (-1) last: when two InSite features define the same wall, the first file's
    (and its material) stays."""
    if city.num_faces == 0:
        return np.zeros(0, dtype=bool)
    corners = np.round(city.mesh.triangles / tolerance_m).astype(np.int64)
    corners = np.sort(corners.view([("x", np.int64), ("y", np.int64), ("z", np.int64)]).reshape(len(corners), 3), axis=1)
    key = corners.view(np.int64).reshape(len(corners), 9)
    rank = np.where(city.face_building < 0, np.iinfo(np.int32).max, city.face_building)
    order = np.lexsort((np.arange(city.num_faces), rank))
    first, _ = row_groups(key[order])
    duplicate = np.ones(city.num_faces, dtype=bool)
    duplicate[order[first]] = False
    return duplicate


def drop_duplicate_faces(city: City, tolerance_m: float = 1e-3) -> tuple[City, int]:
    """``city`` without triangles that repeat another one (:func:`duplicate_faces`). Returns the
    city and the number of triangles dropped."""
    return without_duplicates(city, duplicate_faces(city, tolerance_m))


def without_duplicates(city: City, duplicate: np.ndarray) -> tuple[City, int]:
    """(``city`` without the triangles ``duplicate`` ((num_faces,) bool, :func:`duplicate_faces`;
    ``city`` itself when there are none), how many were dropped, which its report records)."""
    dropped = int(np.count_nonzero(duplicate))
    if dropped == 0:
        return city, 0
    return city_subset(city, ~duplicate, report={**city.report, "duplicate_faces_dropped": dropped}), dropped


def city_subset(city: City, keep: np.ndarray, *, report: dict | None = None) -> City:
    """The triangles ``keep`` ((num_faces,) bool) of ``city`` with their materials and buildings,
    the city's buildings, materials and place (the vertex array is shared, unused ones included),
    and ``report`` (default the city's)."""
    mesh = trimesh.Trimesh(city.mesh.vertices, city.mesh.faces[keep], process=False)
    return City(mesh=mesh, face_material=city.face_material[keep], materials=city.materials,
                face_building=city.face_building[keep], building_height_m=city.building_height_m, crs=city.crs,
                origin=city.origin, name=city.name, report=city.report if report is None else report,
                custom_materials=city.custom_materials)


def clip_city(city: City, polygon_xy) -> City:
    """The part of ``city`` inside the vertical prism over the convex ``polygon_xy`` ((n, 2) [m]).

    Triangles crossing its sides are cut (trimesh plane slices); materials and buildings are
    kept. InSite traces only the geometry inside a study area's boundary, so a comparison with
    it must too. Raises InputError for a polygon that is not convex.
    """
    polygon = np.asarray(polygon_xy, dtype=float)
    if len(polygon) >= 2 and np.allclose(polygon[0], polygon[-1]):
        polygon = polygon[:-1]
    edges = np.roll(polygon, -1, axis=0) - polygon
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    if len(polygon) < 3 or not (np.all(cross >= -1e-9) or np.all(cross <= 1e-9)):
        raise InputError("the clipping boundary must be a convex polygon of at least 3 vertices")
    orientation = 1.0 if cross.sum() > 0 else -1.0
    inward = orientation * np.column_stack([-edges[:, 1], edges[:, 0], np.zeros(len(edges))])
    origins = np.column_stack([polygon, np.zeros(len(polygon))])
    parts = []
    keys = np.column_stack([city.face_material, city.face_building])
    for material, building in np.unique(keys, axis=0):
        pick = np.flatnonzero((city.face_material == material) & (city.face_building == building))
        vertices, faces = city.mesh.vertices, city.mesh.faces[pick]
        for normal, origin in zip(inward, origins):
            if len(faces) == 0:
                break
            vertices, faces = trimesh.intersections.slice_faces_plane(vertices, faces, normal, origin)[:2]
        if len(faces):
            parts.append((trimesh.Trimesh(vertices, faces, process=False), city.materials[material], int(building)))
    report = {**city.report, "clipped_to": polygon.tolist(), "faces_before_clip": city.num_faces}
    return city_from_parts(parts, city.building_height_m, crs=city.crs, origin=city.origin, name=city.name,
                           report=report, custom_materials=city.custom_materials)


# ---- loading ------------------------------------------------------------------------------


def load_city(path: str | os.PathLike, *, default_material: str = DEFAULT_MATERIAL) -> City:
    """Read a City from a mesh file (.glb/.gltf, .ply, .obj, .stl, ...).

    Files written by :meth:`City.save` come back with their materials, buildings and fields;
    any other mesh gets ``default_material`` on every face. A file that is truncated, has
    vertices that are not finite, faces that point past the vertices, materials that are
    neither known nor defined in the file, broken sinroute fields or no triangle at all is
    an InputError naming it.
    """
    path = require_file(path)
    suffix = path.suffix.lower()
    city = None
    if suffix in (".ply", ".obj"):
        data = read_bytes(path)
        city = _load_sinroute_ply(path, data) if suffix == ".ply" else _load_sinroute_obj(path, data)
        if city is None and suffix == ".obj":
            _check_foreign_obj(path, data)
    if suffix == ".glb":
        _check_glb_header(path)
    if city is None:
        try:
            scene = trimesh.load(str(path), force="scene", process=False)
        except Exception as exc:  # trimesh raises many types for broken files
            raise InputError(f"cannot read as a mesh ({type(exc).__name__}: {exc})", source=str(path)) from None
        fields = scene.metadata.get("sinroute_city") if isinstance(scene.metadata, dict) else None
        if fields is not None:
            city = _city_from_glb_scene(scene, fields, path)
        else:
            city = _city_from_foreign_scene(scene, path, default_material)
    if city.num_faces == 0:
        raise InputError("the file holds no triangle faces", source=str(path))
    return city


def _check_glb_header(path: Path) -> None:
    """InputError unless the GLB's 12-byte header says glTF and gives the file's own length."""
    import struct

    with open(path, "rb") as handle:
        header = handle.read(12)
    size = path.stat().st_size
    if len(header) < 12 or header[:4] != b"glTF":
        raise InputError("is not a GLB (no glTF header)", source=str(path))
    length = struct.unpack_from("<I", header, 8)[0]
    if length != size:
        raise InputError(f"a GLB whose header gives its length as {length:,} bytes, but the file has {size:,} "
                         f"(truncated or damaged)", source=str(path))


def _checked_city(path: Path, build, *args, **kwargs) -> City:
    """``build(*args, **kwargs)`` (:class:`City` or :func:`city_from_parts`) for the file ``path``:
    what City refuses becomes an InputError naming the file, and every face's building must be
    one of ``building_height_m`` (or -1, the ground)."""
    try:
        city = build(*args, **kwargs)
    except ValueError as exc:
        raise InputError(str(exc), source=str(path)) from None
    if city.num_faces and (city.face_building.min() < -1 or city.face_building.max() >= city.num_buildings):
        raise InputError(
            f"faces name buildings {int(city.face_building.min())} to {int(city.face_building.max())}; allowed: "
            f"-1 (ground) to {city.num_buildings - 1} (one per entry of building_height_m)",
            source=str(path),
        )
    return city


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_run(pair) -> bool:
    """A run of GLB ``face_building``: [building >= -1, count >= 0]."""
    return (isinstance(pair, list) and len(pair) == 2 and isinstance(pair[0], int) and not isinstance(pair[0], bool)
            and pair[0] >= -1 and _is_count(pair[1]))


def _city_fields(raw, path: Path, where: str) -> tuple[dict, dict]:
    """The City keyword arguments in a file's sinroute fields (``raw``: JSON text or an object),
    every field checked, and the fields themselves. ``where`` names the place in the file."""
    source = str(path)
    fields = raw
    if isinstance(raw, (str, bytes)):
        try:
            fields = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            raise InputError(f"the {where} is not valid JSON ({exc})", source=source) from None
        except RecursionError:
            raise InputError(f"the {where} is nested too deeply to be sinroute's", source=source) from None
    if not isinstance(fields, dict):
        raise InputError(f"the {where} must be a JSON object, got {type(fields).__name__} {short_repr(fields)}",
                         source=source)
    version = fields.get("version")
    if isinstance(version, bool) or version != CITY_FORMAT_VERSION:
        raise InputError(
            f"city format version {version!r} is not supported (this sinroute reads {CITY_FORMAT_VERSION})",
            source=source,
        )

    def refuse(key: str, allowed: str):
        raise InputError(f"must be {allowed}, got {short_repr(fields.get(key))}", source=source, key=key)

    heights = fields.get("building_height_m")
    if not isinstance(heights, list):
        refuse("building_height_m", "a list of finite numbers >= 0 [m]")
    for index, height in enumerate(heights):
        if not (_is_number(height) and height >= 0):
            raise InputError(f"entry {index} must be a finite number >= 0 [m], got {short_repr(height)}",
                             source=source, key="building_height_m")
    origin = fields.get("origin")
    if origin is not None and not (isinstance(origin, list) and len(origin) == 2 and all(map(_is_number, origin))):
        refuse("origin", "null or two finite numbers [m]")
    for key in ("name", "crs"):
        if fields.get(key) is not None and not isinstance(fields[key], str):
            refuse(key, "null or a string")
    if fields.get("crs") is not None:
        from .geo import check_crs

        try:
            check_crs(fields["crs"], key="crs")
        except InputError:
            refuse("crs", "null or a CRS pyproj knows (such as \"EPSG:32632\")")
    if not isinstance(fields.get("report", {}), dict):
        refuse("report", "an object")
    custom = fields.get("custom_materials", {})
    if not isinstance(custom, dict):
        refuse("custom_materials", "an object of material name -> material")
    for key in ("num_vertices", "num_faces"):
        if key in fields and not _is_count(fields[key]):
            refuse(key, "an integer >= 0")
    kwargs = {
        "building_height_m": np.asarray(heights, dtype=float),
        "crs": fields.get("crs"),
        "origin": None if origin is None else (float(origin[0]), float(origin[1])),
        "name": path.name if fields.get("name") is None else fields["name"],
        "report": fields.get("report", {}),
        "custom_materials": {
            name: material_from_dict(data, source=source, key=f"custom_materials.{name}") for name, data in custom.items()
        },
    }
    return kwargs, fields


def _check_counts(fields: dict, num_vertices: int, num_faces: int, path: Path, where: str) -> None:
    """A file whose sinroute fields count other vertices or faces than it holds was cut (or edited)."""
    said = (fields.get("num_vertices", num_vertices), fields.get("num_faces", num_faces))
    if said != (num_vertices, num_faces):
        raise InputError(
            f"truncated or edited: the {where} says {said[0]} vertices and {said[1]} faces, the file holds "
            f"{num_vertices} vertices and {num_faces} faces",
            source=str(path),
        )


def _city_from_glb_scene(scene: trimesh.Scene, raw_fields, path: Path) -> City:
    kwargs, fields = _city_fields(raw_fields, path, "sinroute_city entry of the extras")
    runs = fields.get("face_building", {})
    if not isinstance(runs, dict):
        raise InputError(f"must be an object of material -> [[building, count], ...], got {short_repr(runs)}",
                         source=str(path), key="face_building")
    meshes = {name: g for name, g in scene.geometry.items() if isinstance(g, trimesh.Trimesh) and len(g.faces)}
    parts = []
    for material in sorted(set(meshes) | set(runs)):
        pairs = runs.get(material, [])
        if not (isinstance(pairs, list) and all(map(_is_run, pairs))):
            raise InputError(f"runs of {material!r} must be [[building >= -1, count >= 0], ...], got {short_repr(pairs)}",
                             source=str(path), key="face_building")
        num_faces = len(meshes[material].faces) if material in meshes else 0
        if sum(count for _, count in pairs) != num_faces:
            raise InputError(
                f"sinroute_city extras do not match the mesh: the runs of {material!r} count "
                f"{sum(count for _, count in pairs)} faces, its mesh has {num_faces}",
                source=str(path), key="face_building",
            )
        if material in meshes:
            parts.append((meshes[material], material, _run_length_decode(pairs)))
    heights = kwargs.pop("building_height_m")
    return _checked_city(path, city_from_parts, parts, heights, **kwargs)


def city_summary(path: str | os.PathLike) -> dict:
    """``load_city(path).summary()``, read without trimesh when ``path`` is a GLB file that
    sinroute wrote (``sinroute info`` answers in a fraction of a second): the summary needs the
    faces per material, the vertices' bounds and the sinroute fields, which the GLB's JSON and
    binary chunks hold directly. Every check the full reader makes is made; a file this reader
    does not recognise as sinroute's plain layout, or that fails a check, goes to the full
    reader (:func:`load_city`), so that the answer and any error message are the same."""
    path = require_file(path)
    if path.suffix.lower() == ".glb":
        try:
            summary = _glb_summary(path, read_bytes(path))
        except (InputError, ValueError, KeyError, TypeError, IndexError, OverflowError, RecursionError):
            summary = None
        if summary is not None:
            return summary
    return load_city(path).summary()


_GLB_COMPONENTS = {5125: np.dtype("<u4"), 5126: np.dtype("<f4")}


def _glb_summary(path: Path, data: bytes) -> dict | None:
    """The summary of a GLB in the layout :meth:`City.save` writes (one triangle mesh per
    material, POSITION float32 and uint32 indices, nodes without transforms); None otherwise."""
    import struct

    if len(data) < 28 or data[:4] != b"glTF":
        return None
    version, length = struct.unpack_from("<II", data, 4)
    json_length, json_type = struct.unpack_from("<I4s", data, 12)
    if version != 2 or length != len(data) or json_type != b"JSON" or 20 + json_length + 8 > len(data):
        return None  # the full reader says what is wrong
    gltf = json.loads(data[20:20 + json_length])
    bin_length, bin_type = struct.unpack_from("<I4s", data, 20 + json_length)
    binary = data[28 + json_length:28 + json_length + bin_length]
    if bin_type != b"BIN\x00" or len(binary) != bin_length:
        return None
    scenes = gltf.get("scenes")
    raw_fields = (scenes[gltf.get("scene", 0)].get("extras") or {}).get("sinroute_city") if scenes else None
    if raw_fields is None:
        return None
    kwargs, fields = _city_fields(raw_fields, path, "sinroute_city entry of the extras")
    runs = fields.get("face_building", {})
    if not isinstance(runs, dict):
        return None

    def array(index: int, kind: str) -> np.ndarray:
        accessor = gltf["accessors"][index]
        view = gltf["bufferViews"][accessor["bufferView"]]
        dtype = _GLB_COMPONENTS[accessor["componentType"]]
        width = {"SCALAR": 1, "VEC3": 3}[accessor["type"]]
        if accessor["type"] != kind or view.get("buffer", 0) != 0 or view.get("byteStride") not in (None, width * dtype.itemsize):
            raise ValueError("not sinroute's layout")
        start = view.get("byteOffset", 0) + accessor.get("byteOffset", 0)
        count = accessor["count"]
        if start + count * width * dtype.itemsize > view.get("byteOffset", 0) + view["byteLength"] or \
                view.get("byteOffset", 0) + view["byteLength"] > len(binary):
            raise ValueError("accessor outside the buffer")
        return np.frombuffer(binary, dtype=dtype, count=count * width, offset=start).reshape(count, width)

    nodes = gltf.get("nodes", [])
    if any(set(node) - {"name", "mesh"} for node in nodes) or len({n.get("mesh") for n in nodes}) != len(nodes):
        return None  # transforms, children or a mesh used twice: the full reader decides
    faces_of, lows, highs = {}, [], []
    for node in nodes:
        mesh = gltf["meshes"][node["mesh"]]
        (primitive,) = mesh["primitives"]
        if primitive.get("mode", 4) != 4 or set(primitive["attributes"]) != {"POSITION"}:
            return None
        vertices = array(primitive["attributes"]["POSITION"], "VEC3").astype(float)
        indices = array(primitive["indices"], "SCALAR").ravel()
        if len(indices) % 3 or mesh.get("name") != node.get("name") or node.get("name") in faces_of:
            return None
        check_mesh(vertices, indices.reshape(-1, 3).astype(np.int64))
        if len(indices):
            faces_of[node["name"]] = len(indices) // 3
            used = vertices[np.unique(indices)]
            lows.append(used.min(axis=0))
            highs.append(used.max(axis=0))
    if any(m not in kwargs["custom_materials"] and m not in MATERIALS for m in faces_of):
        return None
    heights = kwargs["building_height_m"]
    for material in set(faces_of) | set(runs):  # runs of a material without faces must count none
        count, pairs = faces_of.get(material, 0), runs.get(material, [])
        if not (isinstance(pairs, list) and all(map(_is_run, pairs))) or sum(c for _, c in pairs) != count:
            return None
        if max((b for b, c in pairs if c), default=-1) >= len(heights):
            return None
    num_faces = sum(faces_of.values())
    if num_faces == 0:
        return None
    bounds = np.array([np.min(lows, axis=0), np.max(highs, axis=0)])
    return _summary(kwargs["name"], heights, num_faces, bounds, faces_of, kwargs["crs"], kwargs["origin"],
                    kwargs["custom_materials"], kwargs["report"])


#: The layout of sinroute's PLY files, after the ``comment`` lines (vertex and face counts).
_PLY_LAYOUT = re.compile(
    r"format binary_little_endian 1\.0\nelement vertex (\d+)\nproperty double x\nproperty double y\n"
    r"property double z\nelement face (\d+)\nproperty list uchar int vertex_indices\nproperty int material\n"
    r"property int building"
)
_PLY_VERTEX = np.dtype("<f8")
_PLY_FACE = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("m", "<i4"), ("b", "<i4")])


def _load_sinroute_ply(path: Path, data: bytes) -> City | None:
    """The City of a PLY file written by :meth:`City.save`; None for any other PLY."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file (no 'ply' magic or 'end_header')", source=str(path))
    header = data[:end].decode("ascii", errors="replace").splitlines()
    materials, raw_fields = {}, None
    for line in header:
        if line.startswith("comment sinroute material "):
            index, _, name = line[len("comment sinroute material "):].partition(" ")
            if not index.isdigit() or not name.strip():
                raise InputError(f"header line {line!r} must be 'comment sinroute material <index> <name>'",
                                 source=str(path))
            materials[int(index)] = name.strip()
        elif line.startswith("comment sinroute city "):
            raw_fields = line[len("comment sinroute city "):]
    if raw_fields is None:
        return None
    kwargs, fields = _city_fields(raw_fields, path, "'comment sinroute city' header line")
    if sorted(materials) != list(range(len(materials))):
        raise InputError(f"the 'comment sinroute material' lines number {sorted(materials)}; allowed: 0 to n - 1, "
                         f"each once", source=str(path))
    layout = _PLY_LAYOUT.fullmatch("\n".join(line for line in header[1:] if not line.startswith("comment")))
    if layout is None or data[end + len(b"end_header"):end + len(b"end_header\n")] != b"\n":
        raise InputError("the PLY header is not the layout sinroute writes (binary little-endian, x y z doubles, "
                         "triangles with int material and building); was the file saved again by another tool?",
                         source=str(path))
    num_vertices, num_faces = int(layout.group(1)), int(layout.group(2))
    _check_counts(fields, num_vertices, num_faces, path, "'comment sinroute city' header line")
    body = memoryview(data)[end + len(b"end_header\n"):]
    needed = num_vertices * 3 * _PLY_VERTEX.itemsize + num_faces * _PLY_FACE.itemsize
    if len(body) != needed:
        raise InputError(
            f"{'truncated' if len(body) < needed else 'trailing data'}: the header's {num_vertices} vertices and "
            f"{num_faces} faces take {needed} bytes, the file has {len(body)} after the header",
            source=str(path),
        )
    vertices = np.frombuffer(body, dtype=_PLY_VERTEX, count=num_vertices * 3).reshape(num_vertices, 3)
    record = np.frombuffer(body, dtype=_PLY_FACE, offset=num_vertices * 3 * _PLY_VERTEX.itemsize)
    if np.any(record["n"] != 3):
        raise InputError("every face must be a triangle (3 vertex indices)", source=str(path))
    return _checked_city(
        path, City,
        mesh=trimesh.Trimesh(vertices.copy(), record["v"].astype(np.int64), process=False),
        face_material=record["m"].astype(np.int32),
        materials=tuple(materials[i] for i in range(len(materials))),
        face_building=record["b"].astype(np.int32),
        **kwargs,
    )


def _load_sinroute_obj(path: Path, data: bytes) -> City | None:
    """The City of an OBJ file written by :meth:`City.save`; None for any other OBJ."""
    if not data.startswith(b"# sinroute-city "):
        return None
    lines = data.decode("utf-8", errors="replace").splitlines()
    kwargs, fields = _city_fields(lines[0][len("# sinroute-city "):], path, "'# sinroute-city' header line")
    # sinroute ends every line with a newline: a file without one was cut in its last line (older
    # files, without the counts of the header, are told only so).
    if not data.endswith(b"\n"):
        raise InputError(f"truncated: line {len(lines)} ends without a newline", source=str(path))
    vertices, faces, face_lines, face_material, face_building, materials = [], [], [], [], [], []
    current = None
    for number, line in enumerate(lines[1:], start=2):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "v":
            xyz = _numbers(parts[1:], float)
            if xyz is None or len(xyz) != 3:
                raise InputError(f"line {number}: a vertex is 'v x y z', got {line.strip()!r}", source=str(path))
            if not all(map(math.isfinite, xyz)):
                raise InputError(f"line {number}: vertex coordinates must be finite numbers [m], got "
                                 f"{line.strip()!r}", source=str(path))
            vertices.append(xyz)
        elif parts[0] == "usemtl":
            if len(parts) != 2:
                raise InputError(f"line {number}: must be 'usemtl <material>', got {line.strip()!r}", source=str(path))
            if parts[1] not in materials:
                materials.append(parts[1])
            current = materials.index(parts[1])
        elif parts[0] == "f":
            indices = _numbers([p.split("/")[0] for p in parts[1:4]], int)
            tag = parts[4:]
            building = _numbers([tag[1][1:]], int) if len(tag) == 2 and tag[0] == "#" and tag[1][:1] == "b" else None
            if indices is None or len(indices) != 3 or not (tag == [] or building is not None):
                raise InputError(f"line {number}: a face is 'f a b c # b<building>', got {line.strip()!r}",
                                 source=str(path))
            if current is None:
                raise InputError(f"line {number}: a face before any 'usemtl' line (every face needs a material)",
                                 source=str(path))
            faces.append([i - 1 for i in indices])
            face_lines.append(number)
            face_material.append(current)
            face_building.append(building[0] if building else -1)
    _check_counts(fields, len(vertices), len(faces), path, "'# sinroute-city' header line")
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    outside = np.flatnonzero((faces < 0).any(axis=1) | (faces >= len(vertices)).any(axis=1))
    if len(outside):
        raise InputError(f"line {face_lines[outside[0]]}: face vertex indices must be 1 to {len(vertices)} (the "
                         f"vertices of the file), got {(faces[outside[0]] + 1).tolist()}", source=str(path))
    order = sorted(range(len(materials)), key=lambda i: materials[i])
    remap = np.empty(len(materials), dtype=np.int32)
    remap[order] = np.arange(len(materials))
    return _checked_city(
        path, City,
        mesh=trimesh.Trimesh(np.asarray(vertices, dtype=float).reshape(-1, 3), faces, process=False),
        face_material=remap[np.asarray(face_material, dtype=np.int32)],
        materials=tuple(materials[i] for i in order),
        face_building=np.asarray(face_building, dtype=np.int32),
        **kwargs,
    )


def _numbers(texts: list[str], kind) -> list | None:
    """``[kind(t) for t in texts]``, or None if one of them is not a number of that kind."""
    try:
        return [kind(t) for t in texts]
    except ValueError:
        return None


def _check_foreign_obj(path: Path, data: bytes) -> None:
    """Refuse an OBJ file that trimesh would load wrongly or fail on without saying where: a vertex
    that is not three finite numbers, a face of fewer than three vertices, or a face index outside
    the file's vertices (a truncated file)."""
    num_vertices, highest = 0, (0, 0)  # (the highest positive face index, its line)
    for number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            xyz = _numbers(parts[1:4], float)
            if xyz is None or len(xyz) < 3 or not all(map(math.isfinite, xyz)):
                raise InputError(f"line {number}: a vertex must be 'v x y z' with finite numbers, got "
                                 f"{line.strip()!r}", source=str(path))
            num_vertices += 1
        elif parts[0] == "f":
            indices = _numbers([p.split("/")[0] for p in parts[1:]], int)
            if indices is None or len(indices) < 3:
                raise InputError(f"line {number}: a face must be 'f' and at least 3 vertex indices, got "
                                 f"{line.strip()!r}", source=str(path))
            # negative indices count back from the last vertex read so far
            if any(i == 0 or i < -num_vertices for i in indices):
                raise InputError(f"line {number}: face vertex indices must be 1 to N or -1 to -{num_vertices} "
                                 f"(the vertices so far), got {line.strip()!r}", source=str(path))
            highest = max(highest, (max(indices), number))
    if highest[0] > num_vertices:
        raise InputError(f"line {highest[1]}: face vertex index {highest[0]} is past the {num_vertices} vertices "
                         f"of the file (truncated?)", source=str(path))


def _city_from_foreign_scene(scene: trimesh.Scene, path: Path, default_material: str) -> City:
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        raise InputError("the file holds no triangle faces", source=str(path))
    for mesh in meshes:
        try:
            check_mesh(mesh.vertices, mesh.faces)
        except ValueError as exc:
            raise InputError(str(exc), source=str(path)) from None
    mesh = trimesh.util.concatenate(meshes)
    mesh.merge_vertices()
    area = mesh.area_faces
    if not (area > 0).any():
        raise InputError(f"no triangle of the {len(mesh.faces)} has an area (every one has repeated or collinear "
                         f"corners); a city needs faces that can block and reflect", source=str(path))
    if not (area > 0).all():  # zero-area triangles block and reflect nothing: drop them
        mesh.update_faces(area > 0)
        mesh.remove_unreferenced_vertices()
    ground_z = float(mesh.bounds[0, 2])
    # Buildings: connected components that rise above the lowest level of the mesh.
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    face_building = np.full(len(mesh.faces), -1, dtype=np.int32)
    heights = []
    for label in np.unique(labels):
        faces = np.flatnonzero(labels == label)
        z = mesh.vertices[mesh.faces[faces]].reshape(-1, 3)[:, 2]
        if z.max() - z.min() > 0.5:
            face_building[faces] = len(heights)
            heights.append(float(z.max() - ground_z))
    return _checked_city(
        path, City,
        mesh=mesh,
        face_material=np.zeros(len(mesh.faces), dtype=np.int32),
        materials=(default_material,),
        face_building=face_building,
        building_height_m=np.asarray(heights, dtype=float),
        name=path.name,
        report={"source": "mesh", "default_material": default_material, "faces": int(len(mesh.faces))},
    )


__all__ = ["City", "city_from_parts", "check_mesh", "load_city", "CITY_SUFFIXES", "atomic_path"]

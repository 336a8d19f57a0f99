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

A mesh file written by another tool loads too (:func:`load_city`), with every face given
``default_material`` and buildings found as connected components above the ground.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from .errors import InputError
from .fileio import atomic_path, require_file, write_bytes_atomic
from .materials import DEFAULT_MATERIAL, MATERIALS, Material, material_from_dict, material_to_dict

CITY_FORMAT_VERSION = 1
CITY_SUFFIXES = (".glb", ".ply", ".obj")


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
        num_faces = len(self.mesh.faces)
        if self.face_material.shape != (num_faces,) or self.face_building.shape != (num_faces,):
            raise ValueError("face_material and face_building need one entry per face")
        if num_faces and (self.face_material.min() < 0 or self.face_material.max() >= len(self.materials)):
            raise ValueError("face_material indexes outside materials")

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
        heights = self.building_height_m
        names, counts = np.unique(self.face_material_names(), return_counts=True) if self.num_faces else ([], [])
        out = {
            "kind": "city",
            "name": self.name,
            "num_buildings": self.num_buildings,
            "num_faces": self.num_faces,
            "bounds_m": np.round(self.bounds_m, 3).tolist(),
            "height_m": (
                {
                    "min": round(float(heights.min()), 3),
                    "median": round(float(np.median(heights)), 3),
                    "max": round(float(heights.max()), 3),
                }
                if len(heights)
                else None
            ),
            "crs": self.crs,
            "origin": None if self.origin is None else [float(v) for v in self.origin],
            "materials": {str(n): int(c) for n, c in zip(names, counts)},
        }
        if self.custom_materials:
            out["custom_materials"] = {n: material_to_dict(m) for n, m in sorted(self.custom_materials.items())}
        if self.report:
            out["report"] = self.report
        return out

    # ---- saving -------------------------------------------------------------------------

    def _fields_json(self) -> dict:
        return {
            "version": CITY_FORMAT_VERSION,
            "name": self.name,
            "crs": self.crs,
            "origin": None if self.origin is None else [float(v) for v in self.origin],
            "building_height_m": [float(h) for h in self.building_height_m],
            "report": self.report,
            "custom_materials": {n: material_to_dict(m) for n, m in sorted(self.custom_materials.items())},
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the city to ``path`` (.glb, .ply or .obj), atomically. Returns the path."""
        path = Path(path)
        suffix = path.suffix.lower()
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
        vertices = np.asarray(self.mesh.vertices, dtype="<f8")
        faces = np.asarray(self.mesh.faces)
        header = ["ply", "format binary_little_endian 1.0"]
        header += [f"comment sinroute material {i} {name}" for i, name in enumerate(self.materials)]
        header.append("comment sinroute city " + json.dumps(self._fields_json(), sort_keys=True))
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
        record = np.zeros(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,)), ("m", "<i4"), ("b", "<i4")])
        record["n"] = 3
        record["v"] = faces
        record["m"] = self.face_material
        record["b"] = self.face_building
        return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes() + record.tobytes()

    def _obj_bytes(self) -> bytes:
        lines = ["# sinroute-city " + json.dumps(self._fields_json(), sort_keys=True)]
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


def drop_duplicate_faces(city: City, tolerance_m: float = 1e-3) -> tuple[City, int]:
    """``city`` without triangles that repeat another one (same three corners within ``tolerance_m``).

    Of each set of copies the one of the lowest building index is kept, ground (-1) last: when two
    InSite features define the same wall, the first file's (and its material) stays. Returns the
    city and the number of triangles dropped.
    """
    if city.num_faces == 0:
        return city, 0
    corners = np.round(city.mesh.triangles / tolerance_m).astype(np.int64)
    corners = np.sort(corners.view([("x", np.int64), ("y", np.int64), ("z", np.int64)]).reshape(len(corners), 3), axis=1)
    key = corners.view(np.int64).reshape(len(corners), 9)
    rank = np.where(city.face_building < 0, np.iinfo(np.int32).max, city.face_building)
    order = np.lexsort((np.arange(city.num_faces), rank))
    _, first = np.unique(key[order], axis=0, return_index=True)
    keep = np.zeros(city.num_faces, dtype=bool)
    keep[order[first]] = True
    dropped = int((~keep).sum())
    if dropped == 0:
        return city, 0
    mesh = trimesh.Trimesh(city.mesh.vertices, city.mesh.faces[keep], process=False)
    return City(mesh=mesh, face_material=city.face_material[keep], materials=city.materials,
                face_building=city.face_building[keep], building_height_m=city.building_height_m, crs=city.crs,
                origin=city.origin, name=city.name, report={**city.report, "duplicate_faces_dropped": dropped},
                custom_materials=city.custom_materials), dropped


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
    any other mesh gets ``default_material`` on every face.
    """
    path = require_file(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            city = _load_sinroute_ply(path)
        elif suffix == ".obj":
            city = _load_sinroute_obj(path)
        else:
            city = None
        if city is not None:
            return city
        loaded = trimesh.load(str(path), force="scene", process=False)
    except InputError:
        raise
    except Exception as exc:  # trimesh raises many types for broken files
        raise InputError(f"cannot read as a mesh ({type(exc).__name__}: {exc})", source=str(path)) from None
    fields_text = loaded.metadata.get("sinroute_city") if isinstance(loaded.metadata, dict) else None
    if fields_text:
        return _city_from_glb_scene(loaded, json.loads(fields_text), path)
    return _city_from_foreign_scene(loaded, path, default_material)


def _city_from_glb_scene(scene: trimesh.Scene, fields: dict, path: Path) -> City:
    runs = fields.get("face_building", {})
    parts = [
        (scene.geometry[material], material, _run_length_decode(runs.get(material, [])))
        for material in sorted(scene.geometry)
    ]
    try:
        return city_from_parts(parts, fields["building_height_m"], **_common_fields(fields, path))
    except ValueError:
        raise InputError("sinroute_city extras do not match the mesh (face count)", source=str(path)) from None


def _common_fields(fields: dict, path: Path) -> dict:
    if fields.get("version") != CITY_FORMAT_VERSION:
        raise InputError(
            f"city format version {fields.get('version')!r} is not supported (this sinroute reads "
            f"{CITY_FORMAT_VERSION})",
            source=str(path),
        )
    origin = fields.get("origin")
    return {
        "crs": fields.get("crs"),
        "origin": None if origin is None else (float(origin[0]), float(origin[1])),
        "name": fields.get("name", path.name),
        "report": fields.get("report", {}),
        "custom_materials": {n: material_from_dict(m) for n, m in fields.get("custom_materials", {}).items()},
    }


def _read_ply_header(path: Path) -> list[str]:
    with open(path, "rb") as handle:
        head = handle.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file (no 'ply' magic or 'end_header')", source=str(path))
    return head[:end].decode("ascii", errors="replace").splitlines()


def _load_sinroute_ply(path: Path) -> City | None:
    header = _read_ply_header(path)
    materials, fields = {}, None
    for line in header:
        if line.startswith("comment sinroute material "):
            _, _, _, index, name = line.split(" ", 4)
            materials[int(index)] = name
        elif line.startswith("comment sinroute city "):
            fields = json.loads(line[len("comment sinroute city ") :])
    if fields is None:
        return None
    mesh = trimesh.load(str(path), process=False)
    face_data = mesh.metadata["_ply_raw"]["face"]["data"]
    return City(
        mesh=trimesh.Trimesh(mesh.vertices, mesh.faces, process=False),
        face_material=np.asarray(face_data["material"], dtype=np.int32),
        materials=tuple(materials[i] for i in range(len(materials))),
        face_building=np.asarray(face_data["building"], dtype=np.int32),
        building_height_m=np.asarray(fields["building_height_m"], dtype=float),
        **_common_fields(fields, path),
    )


def _load_sinroute_obj(path: Path) -> City | None:
    with open(path, encoding="utf-8", errors="replace") as handle:
        first = handle.readline()
        if not first.startswith("# sinroute-city "):
            return None
        fields = json.loads(first[len("# sinroute-city ") :])
        vertices, faces, face_material, face_building, materials = [], [], [], [], []
        current = None
        for number, line in enumerate(handle, start=2):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    vertices.append([float(p) for p in parts[1:4]])
                elif parts[0] == "usemtl":
                    if parts[1] not in materials:
                        materials.append(parts[1])
                    current = materials.index(parts[1])
                elif parts[0] == "f":
                    faces.append([int(p.split("/")[0]) - 1 for p in parts[1:4]])
                    face_material.append(current)
                    face_building.append(int(parts[5][1:]) if len(parts) > 5 else -1)
            except (ValueError, IndexError):
                raise InputError(f"line {number}: cannot parse {line.strip()!r}", source=str(path)) from None
    order = sorted(range(len(materials)), key=lambda i: materials[i])
    remap = np.empty(len(materials), dtype=np.int32)
    remap[order] = np.arange(len(materials))
    return City(
        mesh=trimesh.Trimesh(np.asarray(vertices), np.asarray(faces), process=False),
        face_material=remap[np.asarray(face_material, dtype=np.int32)],
        materials=tuple(materials[i] for i in order),
        face_building=np.asarray(face_building, dtype=np.int32),
        building_height_m=np.asarray(fields["building_height_m"], dtype=float),
        **_common_fields(fields, path),
    )


def _city_from_foreign_scene(scene: trimesh.Scene, path: Path, default_material: str) -> City:
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        raise InputError("the file holds no triangle faces", source=str(path))
    mesh = trimesh.util.concatenate(meshes)
    mesh.merge_vertices()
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
    return City(
        mesh=mesh,
        face_material=np.zeros(len(mesh.faces), dtype=np.int32),
        materials=(default_material,),
        face_building=face_building,
        building_height_m=np.asarray(heights, dtype=float),
        name=path.name,
        report={"source": "mesh", "default_material": default_material, "faces": int(len(mesh.faces))},
    )


__all__ = ["City", "city_from_parts", "load_city", "CITY_SUFFIXES", "atomic_path"]

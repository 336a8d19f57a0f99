"""Sionna RT / Mitsuba XML scenes: every ``<shape type="ply">`` (or ``obj``) with its radio material.

Reads the XML with ElementTree and the meshes with trimesh; Mitsuba is never imported.
``sionna:NAME`` names a scene shipped with the installed ``sionna-rt`` package (``florence``,
``munich``, ``etoile``, ...), found through ``importlib`` without importing the package.

Materials: ``itu-radio-material`` BSDFs become the ITU-R P.2040 entry of their ``type`` with
the BSDF's ``thickness`` (Sionna's slabs are 0.1 m thick, not half-spaces); ``radio-material``
BSDFs with ``eta_r``/``relative_permittivity`` and ``sigma``/``conductivity`` become fixed
materials. A shape whose id contains ``ground`` (or ``terrain``) is ground; shapes named
``mesh-<building>-wall`` and ``mesh-<building>-roof`` are one building.
"""

from __future__ import annotations

import importlib.util
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from .city import City, check_mesh, city_from_parts
from infra.errors import InputError
from infra.fileio import read_bytes, require_file
from .materials import MATERIALS, fixed_material

SIONNA_PREFIX = "sionna:"


def sionna_scene_path(name: str) -> Path:
    """Path of the XML of a scene shipped with the installed sionna-rt package."""
    spec = importlib.util.find_spec("sionna")
    if spec is None or not spec.submodule_search_locations:
        raise InputError("sionna-rt is not installed; install the extra: pip install 'sinroute[sionna]'",
                         source=f"{SIONNA_PREFIX}{name}")
    scenes = Path(list(spec.submodule_search_locations)[0]) / "rt" / "scenes"
    path = scenes / name / f"{name}.xml"
    if not path.is_file():
        known = sorted(p.name for p in scenes.iterdir() if (p / f"{p.name}.xml").is_file()) if scenes.is_dir() else []
        raise InputError(f"no such Sionna scene; installed: {', '.join(known)}", source=f"{SIONNA_PREFIX}{name}")
    return path


def _values(element) -> dict:
    """name -> value of the typed children (<string>, <float>, <rgb>, ...) of an element."""
    return {child.get("name"): child.get("value") for child in element if child.get("name") is not None}


def _number(values: dict, names: tuple[str, ...], bsdf, path: Path, allowed: str, ok) -> float | None:
    """The value of the first of ``names`` a <bsdf> has, as a finite number that is ``ok`` (else
    an InputError saying what is ``allowed``); None if it has none of them."""
    for name in names:
        if name in values:
            try:
                value = float(values[name])
            except (TypeError, ValueError):
                value = None
            if value is None or not math.isfinite(value) or not ok(value):
                raise InputError(f"bsdf {bsdf.get('id')!r}: {name} must be {allowed}, got {values[name]!r}",
                                 source=str(path))
            return value
    return None


def _material_of(bsdf, path: Path, materials: dict) -> str:
    """Register the material of a <bsdf> in ``materials``; return its name."""
    kind = bsdf.get("type")
    if kind == "twosided":
        inner = bsdf.find("bsdf")
        if inner is None:
            raise InputError(f"twosided bsdf {bsdf.get('id')!r} has no inner bsdf", source=str(path))
        return _material_of(inner, path, materials)
    values = _values(bsdf)
    thickness = _number(values, ("thickness",), bsdf, path, "a finite number > 0 [m]", lambda v: v > 0)
    if kind == "itu-radio-material":
        itu_type = values.get("type")
        if itu_type not in MATERIALS:
            raise InputError(f"bsdf {bsdf.get('id')!r}: unknown ITU material type {itu_type!r}", source=str(path))
        name = itu_type
        materials.setdefault(name, replace(MATERIALS[itu_type], thickness_m=thickness,
                                           source=f"ITU-R P.2040-3 via Sionna scene {path.name}"))
        return name
    if kind == "radio-material":
        eps = _number(values, ("relative_permittivity", "eta_r"), bsdf, path, "a finite number >= 1", lambda v: v >= 1)
        sigma = _number(values, ("conductivity", "sigma"), bsdf, path, "a finite number >= 0 [S/m]", lambda v: v >= 0)
        if eps is None or sigma is None:
            raise InputError(f"radio-material {bsdf.get('id')!r} needs a permittivity and a conductivity",
                             source=str(path))
        name = bsdf.get("id") or f"material_{len(materials)}"
        materials.setdefault(name, fixed_material(name, eps, sigma, thickness_m=thickness,
                                                  source=f"Sionna scene {path.name}"))
        return name
    raise InputError(f"bsdf {bsdf.get('id')!r} of type {kind!r} is not a radio material", source=str(path))


def city_from_sionna_xml(path: str | Path) -> City:
    """Every mesh shape of a Mitsuba XML scene, with its radio material."""
    label = str(path)
    path = sionna_scene_path(label[len(SIONNA_PREFIX):]) if label.startswith(SIONNA_PREFIX) else Path(path)
    data = read_bytes(path, label=label)
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise InputError(f"broken XML ({exc})", source=str(path)) from None
    if root.tag != "scene":
        raise InputError(f"not a Mitsuba scene (root element <{root.tag}>)", source=str(path))

    materials: dict = {}
    bsdf_names = {}
    for bsdf in root.iter("bsdf"):
        if bsdf.get("id") and bsdf.get("id") not in bsdf_names:
            bsdf_names[bsdf.get("id")] = bsdf
    parts, heights, building_of = [], [], {}
    counts = {"shapes": 0, "transforms_ignored": 0, "shapes_without_faces": 0}
    meshes = []
    for shape in root.findall("shape"):
        if shape.get("type") not in ("ply", "obj"):
            continue
        counts["shapes"] += 1
        values = _values(shape)
        filename = values.get("filename")
        if filename is None:
            raise InputError(f"shape {shape.get('id')!r} has no filename", source=str(path))
        ref = shape.find("ref")
        inline = shape.find("bsdf")
        if inline is not None:
            material = _material_of(inline, path, materials)
        elif ref is not None and ref.get("id") in bsdf_names:
            material = _material_of(bsdf_names[ref.get("id")], path, materials)
        else:
            raise InputError(f"shape {shape.get('id')!r} has no radio material", source=str(path))
        if shape.find("transform") is not None:
            counts["transforms_ignored"] += 1
        mesh_path = path.parent / filename
        shape_id = shape.get("id") or Path(filename).stem
        try:
            require_file(mesh_path)
        except InputError as exc:
            raise InputError(f"shape {shape_id!r}: {exc}", source=str(path)) from None
        try:
            mesh = trimesh.load(str(mesh_path), force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for broken files
            raise InputError(f"cannot read mesh ({type(exc).__name__}: {exc})", source=str(mesh_path)) from None
        if len(getattr(mesh, "faces", ())) == 0:
            counts["shapes_without_faces"] += 1
            continue
        try:
            check_mesh(mesh.vertices, mesh.faces)
        except ValueError as exc:
            raise InputError(f"shape {shape_id!r}: {exc}", source=str(mesh_path)) from None
        meshes.append((shape_id, trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), material))

    ground_z = min((float(m.bounds[0, 2]) for sid, m, _ in meshes if _is_ground(sid)), default=None)
    if ground_z is None and meshes:
        ground_z = min(float(m.bounds[0, 2]) for _, m, _ in meshes)
    for shape_id, mesh, material in meshes:
        if _is_ground(shape_id):
            parts.append((mesh, material, -1))
            continue
        building = re.sub(r"-(wall|walls|roof|roofs)$", "", re.sub(r"^mesh-", "", shape_id))
        if building not in building_of:
            building_of[building] = len(heights)
            heights.append(0.0)
        index = building_of[building]
        heights[index] = max(heights[index], float(mesh.bounds[1, 2]) - ground_z)
        parts.append((mesh, material, index))
    if not parts:
        what = (f"none of its {counts['shapes']} mesh shapes has a triangle face" if counts["shapes"]
                else 'no <shape type="ply"> or <shape type="obj"> element')
        raise InputError(f"the scene has no mesh to read: {what}", source=str(path))
    report = {"source": "sionna", "file": path.name, **counts, "buildings": len(heights)}
    return city_from_parts(parts, np.asarray(heights), custom_materials=materials, report=report,
                           name=label if label.startswith(SIONNA_PREFIX) else path.name)


def _is_ground(shape_id: str) -> bool:
    lowered = shape_id.lower()
    return "ground" in lowered or "terrain" in lowered

"""Turning footprints into meshes: extruded buildings and ground planes."""

from __future__ import annotations

import numpy as np
import shapely
import trimesh
from shapely.geometry import Polygon


def extrude_footprint(footprint: Polygon, height_m: float, base_z_m: float = 0.0) -> trimesh.Trimesh:
    """Walls and flat roof of a building: ``footprint`` extruded from ``base_z_m`` up by ``height_m``.

    The floor is left out: it lies on the ground, no ray can reach it, and it would be
    coplanar with the ground plane.

    Parameters
    ----------
    footprint : shapely Polygon
        Outline in the local frame [m]; holes (courtyards) are kept.
    height_m : float
        Height above the base [m], > 0.
    base_z_m : float
        Elevation of the base [m].
    """
    footprint = shapely.geometry.polygon.orient(footprint, sign=1.0)
    mesh = trimesh.creation.extrude_polygon(footprint, height=float(height_m))
    normals = mesh.face_normals
    centroid_z = mesh.triangles_center[:, 2]
    keep = ~((normals[:, 2] < -0.99) & (centroid_z < 1e-9))
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    if base_z_m:
        mesh.apply_translation([0.0, 0.0, float(base_z_m)])
    return mesh


def ground_plane(x_min_m: float, y_min_m: float, x_max_m: float, y_max_m: float, z_m: float = 0.0) -> trimesh.Trimesh:
    """A flat rectangle of two triangles facing up (+z)."""
    vertices = np.array(
        [[x_min_m, y_min_m, z_m], [x_max_m, y_min_m, z_m], [x_max_m, y_max_m, z_m], [x_min_m, y_max_m, z_m]],
        dtype=float,
    )
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return trimesh.Trimesh(vertices, faces, process=False)


def surface_elevation_m(mesh: trimesh.Trimesh, xy_m) -> np.ndarray:
    """Elevation [m] of the highest face of ``mesh`` above each (x, y) [m]: (n, 2) in, (n,) out.

    NaN where no face lies above or below the point.
    """
    xy_m = np.atleast_2d(np.asarray(xy_m, dtype=float))
    elevation = np.full(len(xy_m), np.nan)
    if len(mesh.faces) == 0 or len(xy_m) == 0:
        return elevation
    top = float(mesh.bounds[1, 2]) + 10.0
    origins = np.column_stack([xy_m, np.full(len(xy_m), top)])
    directions = np.tile([0.0, 0.0, -1.0], (len(xy_m), 1))
    locations, index_ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    elevation[index_ray] = locations[:, 2]
    return elevation

"""Planar faces: the city's coplanar triangles grouped into the faces the image method mirrors in.

A wall of two triangles, a roof of twenty, a flat ground of two: each is one planar face (one
plane, one material), so an image is computed once per face and a bounce point on the diagonal
between two triangles counts once. Triangles are grouped by material and by their plane
(normal up to sign, within ``normal_tol``, and offset within ``offset_tol_m``); coplanar pieces
of different buildings (a row of facades) share one face, which is what the image method needs.

:class:`PlanarFaces` is a struct of arrays handed to the compiled kernels of
:mod:`raytrace.specular`: for each face its plane, material, whether it is ground, its axis-aligned
box, and its triangles with precomputed barycentric terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from infra.jit import compile_kernel
from maps.city import City, row_groups


@dataclass(frozen=True, eq=False)
class PlanarFaces:
    """Planar faces of a city.

    Attributes
    ----------
    normal : (num_faces, 3) float
        Unit normal of each face's plane (sign canonical, not outward).
    offset_m : (num_faces,) float
        The plane is ``normal . x = offset_m`` [m].
    material : (num_faces,) int
        Index into ``City.materials``.
    is_ground : (num_faces,) bool
        The face is ground or terrain (``City.face_building`` -1).
    lo_m, hi_m : (num_faces, 3) float
        Axis-aligned bounding box of each face [m].
    tri_offsets : (num_faces + 1,) int
        Face f owns triangles ``tri_offsets[f]:tri_offsets[f+1]`` of ``tri_data``.
    tri_data : (num_triangles, 13) float
        Per triangle: vertex a (3), edges b - a and c - a (3 + 3), and the terms d00, d01, d11,
        1 / (d00 d11 - d01^2) of the barycentric test.
    group_of_triangle : (num_city_faces,) int
        The planar face of every triangle of the city (-1 for a degenerate triangle).
    """

    normal: np.ndarray
    offset_m: np.ndarray
    material: np.ndarray
    is_ground: np.ndarray
    lo_m: np.ndarray
    hi_m: np.ndarray
    tri_offsets: np.ndarray
    tri_data: np.ndarray
    group_of_triangle: np.ndarray

    @property
    def num_faces(self) -> int:
        return int(len(self.normal))


def _canonical_sign(normal: np.ndarray) -> np.ndarray:
    """+1 or -1 per row so that the largest component of ``normal * sign`` is positive."""
    pick = np.argmax(np.abs(normal), axis=1)
    return np.where(normal[np.arange(len(normal)), pick] < 0, -1.0, 1.0)


def planar_faces(city: City, normal_tol: float = 1e-4, offset_tol_m: float = 1e-3) -> PlanarFaces:
    """Group the triangles of ``city`` into planar faces (see the module docstring)."""
    triangles = np.asarray(city.mesh.triangles, dtype=float)  # (F, 3, 3)
    num = len(triangles)
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    good = double_area > 1e-9
    normal = np.zeros((num, 3))
    normal[good] = cross[good] / double_area[good, None]
    normal *= _canonical_sign(normal)[:, None]
    offset = np.einsum("ij,ij->i", normal, triangles.mean(axis=1))
    keys = np.column_stack([
        np.asarray(city.face_material, dtype=np.int64),
        (city.face_building < 0).astype(np.int64),
        np.round(normal / normal_tol).astype(np.int64),
        np.round(offset / offset_tol_m).astype(np.int64),
    ])
    group_of_triangle = np.full(num, -1, dtype=np.int64)
    if good.any():
        _, inverse = row_groups(keys[good])
        group_of_triangle[good] = inverse
    num_groups = int(group_of_triangle.max()) + 1 if good.any() else 0

    order = np.argsort(group_of_triangle[good], kind="stable")
    members = np.flatnonzero(good)[order]
    groups = group_of_triangle[members]
    counts = np.bincount(groups, minlength=num_groups)
    tri_offsets = np.r_[0, np.cumsum(counts)].astype(np.int64)

    # plane of each group: area-weighted mean normal and offset
    weight = double_area[members]
    weighted = normal[members] * weight[:, None]
    mean_normal = np.column_stack([np.bincount(groups, weights=weighted[:, j], minlength=num_groups)
                                   for j in range(3)]).reshape(num_groups, 3).astype(float)
    mean_normal /= np.linalg.norm(mean_normal, axis=1, keepdims=True)
    mean_offset = np.bincount(groups, weights=offset[members] * weight, minlength=num_groups) / np.bincount(
        groups, weights=weight, minlength=num_groups)

    tri = triangles[members]
    a, v0, v1 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    tri_data = np.column_stack([a, v0, v1, d00, d01, d11, 1.0 / (d00 * d11 - d01 ** 2)])

    if num_groups:  # members are ordered by group: each group's triangles are one run
        lo = np.minimum.reduceat(tri.min(axis=1), tri_offsets[:-1], axis=0)
        hi = np.maximum.reduceat(tri.max(axis=1), tri_offsets[:-1], axis=0)
    else:
        lo, hi = np.zeros((0, 3)), np.zeros((0, 3))
    first = members[tri_offsets[:-1]] if num_groups else np.zeros(0, dtype=np.int64)
    return PlanarFaces(
        normal=mean_normal, offset_m=mean_offset,
        material=np.asarray(city.face_material, dtype=np.int64)[first],
        is_ground=np.asarray(city.face_building)[first] < 0,
        lo_m=lo, hi_m=hi, tri_offsets=tri_offsets, tri_data=np.ascontiguousarray(tri_data),
        group_of_triangle=group_of_triangle,
    )


# ---- points on faces (compiled) ----------------------------------------------------------


@compile_kernel(inline="always")
def first_triangle(px, py, pz, g, tri_offsets, tri_data):
    """The first triangle of face ``g`` whose barycentric test the point passes (its projection onto
    the triangle's plane lies inside, to 1e-9), -1 for none."""
    for t in range(tri_offsets[g], tri_offsets[g + 1]):
        row = tri_data[t]
        x, y, z = px - row[0], py - row[1], pz - row[2]
        d20 = x * row[3] + y * row[4] + z * row[5]
        d21 = x * row[6] + y * row[7] + z * row[8]
        v = (row[11] * d20 - row[10] * d21) * row[12]
        w = (row[9] * d21 - row[10] * d20) * row[12]
        if v >= -1e-9 and w >= -1e-9 and v + w <= 1.0 + 1e-9:
            return t
    return -1


@compile_kernel(inline="always")
def inside_face(px, py, pz, g, lo, hi, tri_offsets, tri_data, tol):
    if (px < lo[g, 0] - tol or px > hi[g, 0] + tol or py < lo[g, 1] - tol or py > hi[g, 1] + tol
            or pz < lo[g, 2] - tol or pz > hi[g, 2] + tol):
        return False
    return first_triangle(px, py, pz, g, tri_offsets, tri_data) >= 0

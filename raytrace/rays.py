"""Ray queries against a city: the first face each ray hits, and whether segments are blocked.

Shared by the solvers (:mod:`raytrace.specular`, :mod:`raytrace.diffraction`) and the tracer. On
Embree the queries go to trimesh's Embree scene directly, with the rays made and the hits sorted in
compiled passes, and give the hits trimesh gives to the bit; without Embree, trimesh's own ray
queries. Offsets that keep a ray off the face it starts or ends on scale with the scene
(:func:`tolerance_m`).
"""

from __future__ import annotations

import contextvars

import numpy as np
from trimesh.util import diagonal_dot, unitize

from infra.jit import compile_kernel
from maps.city import City

_compile = compile_kernel


#: Segments handed to one ray query, and receivers to one pass of the diffraction kernels
#: (both bound the memory of large traces; the results do not depend on them).
RAYS_PER_QUERY = 1 << 18


#: Set by ``trace(tolerance_m=...)`` for the duration of a trace (a tile traces with the whole city's).
TOLERANCE_M = contextvars.ContextVar("tolerance_m", default=None)


def tolerance_m(city: City) -> float:
    """Offset that keeps a ray from hitting the face it starts or ends on, scaled with the scene."""
    if TOLERANCE_M.get() is not None:
        return TOLERANCE_M.get()
    if city.num_faces == 0:
        return 1e-6
    extent = float(np.linalg.norm(np.ptp(city.bounds_m, axis=0)))
    return max(1e-4, 1e-6 * extent)


def _embree_hits(city: City, wrap, origins: np.ndarray, directions: np.ndarray):
    """First hits on trimesh's Embree wrapper ``wrap``, as trimesh finds them: (ray index, triangle
    index, unit directions (p, 3), origins (p, 3), face normals (p, 3), direction . normal (p,)) of
    the rays whose first face is not within 1e-5 of parallel to them."""
    origins = np.asarray(origins, dtype=np.float64)
    directions = unitize(np.asarray(directions, dtype=np.float64))  # as trimesh: the same hits to the bit
    tri = np.asarray(wrap.run(origins, directions), dtype=np.int64)
    ray = np.flatnonzero(tri != -1)
    tri = tri[ray]
    normals = city.mesh.face_normals[tri]
    d, o = directions[ray], origins[ray]
    along = diagonal_dot(d, normals)
    valid = np.abs(along) > 1e-5
    return ray[valid], tri[valid], d[valid], o[valid], normals[valid], along[valid]


def first_faces(city: City, origins: np.ndarray, directions: np.ndarray):
    """(ray index, triangle index) of the first face each ray hits (``directions`` unit): the hits
    of :func:`first_hits` without their locations (on Embree, the rays made and the hits sorted
    in compiled passes: :func:`_embree_rays`, :func:`front_hits`)."""
    wrap = embree_scene(city)
    if wrap is None or len(origins) == 0:
        ray, tri, _ = first_hits(city, origins, directions)
        return ray, tri
    origins, directions, tri = embree_first(wrap, origins, directions)
    return front_hits(tri, directions, city.mesh.face_normals)


def first_hits(city: City, origins: np.ndarray, directions: np.ndarray):
    """(ray index, triangle index, location) of the first face each ray hits (``directions`` unit).

    On Embree the query goes to trimesh's Embree scene directly and the hit point is computed as
    trimesh computes it (the ray's crossing of the triangle's plane, in float64, dropping rays
    within 1e-5 of parallel to it), without trimesh's per-call copies: the same hits, faster.
    """
    if len(origins) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    wrap = embree_scene(city)
    if wrap is not None:
        ray, tri, d, o, normals, along = _embree_hits(city, wrap, origins, directions)
        distance = diagonal_dot(city.mesh.triangles[tri, 0] - o, normals) / along
        return ray, tri, d * distance[:, None] + o
    index_tri, index_ray, locations = city.mesh.ray.intersects_id(
        origins, directions, multiple_hits=False, return_locations=True)
    return np.asarray(index_ray, dtype=np.int64), np.asarray(index_tri, dtype=np.int64), np.asarray(locations, dtype=float)


def embree_scene(city: City):
    """trimesh's Embree wrapper of the city's mesh (its ``scene``, ``origin`` and ``scale``), or
    None without Embree."""
    scene = getattr(city.mesh.ray, "_scene", None)
    return scene if scene is not None and hasattr(scene, "run") and hasattr(scene, "scale") else None


_UNIT_ZERO = 1e-13  # trimesh.util.TOL_ZERO (float64 resolution x 100): rows shorter than it are not unitized


@_compile(inline="always")
def unit_xyz(dx, dy, dz):
    """(dx, dy, dz) unitized as ``trimesh.util.unitize`` does (squares summed in order, times the reciprocal)."""
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    scale = 1.0 / norm if norm > _UNIT_ZERO else norm
    return dx * scale, dy * scale, dz * scale


@_compile(inline="always")
def in_scene_frame(x, y, z, shift, scale):
    """Point (x, y, z) [m] shifted and scaled into the frame of trimesh's Embree scene."""
    return (x - shift[0]) * scale, (y - shift[1]) * scale, (z - shift[2]) * scale


@_compile()
def _embree_rays(origins, directions, shift, scale):
    """The float32 rays trimesh's Embree wrapper queries: origins shifted and scaled into the
    scene's frame, directions unitized; (n, 3) each."""
    n = len(origins)
    o32 = np.empty((n, 3), dtype=np.float32)
    d32 = np.empty((n, 3), dtype=np.float32)
    for i in range(n):
        o32[i, 0], o32[i, 1], o32[i, 2] = in_scene_frame(origins[i, 0], origins[i, 1], origins[i, 2], shift, scale)
        d32[i, 0], d32[i, 1], d32[i, 2] = unit_xyz(directions[i, 0], directions[i, 1], directions[i, 2])
    return o32, d32


@_compile()
def front_hits(tri, directions, face_normals):
    """(ray index (m,), triangle (m,)) of the rays whose first triangle ``tri[i]`` (-1: none) is
    not within 1e-5 of parallel to them (as trimesh drops them)."""
    n = len(tri)
    ray = np.empty(n, dtype=np.int64)
    hit = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        t = tri[i]
        if t < 0:
            continue
        ux, uy, uz = unit_xyz(directions[i, 0], directions[i, 1], directions[i, 2])
        if abs(ux * face_normals[t, 0] + uy * face_normals[t, 1] + uz * face_normals[t, 2]) <= 1e-5:
            continue
        ray[m], hit[m] = i, t
        m += 1
    return ray[:m], hit[:m]


def embree_first_triangles(wrap, origins32: np.ndarray, directions32: np.ndarray) -> np.ndarray:
    """(n,) int64: the first triangle of each ray (-1: none) on trimesh's Embree wrapper ``wrap``,
    the rays already in the scene's float32 frame (:func:`_embree_rays`)."""
    return np.asarray(wrap.scene.run(origins32, directions32), dtype=np.int64)


def embree_frame(wrap) -> tuple[np.ndarray, float]:
    """(shift (3,) [m], scale) of the float32 frame trimesh's Embree wrapper ``wrap`` builds its scene in."""
    return np.asarray(wrap.origin, dtype=np.float64), float(wrap.scale)


def embree_first(wrap, origins: np.ndarray, directions: np.ndarray):
    """(origins, directions, triangle (n,)): the rays as C-contiguous float64 arrays (n, 3) [m] and
    the first triangle each hits on ``wrap`` (-1: none), asked as trimesh would ask them."""
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    return origins, directions, embree_first_triangles(wrap, *_embree_rays(origins, directions, *embree_frame(wrap)))


@_compile()
def _segment_rays(start, end, eps, shift, scale):
    """The occlusion queries of the segments ``start[i]`` -> ``end[i]`` ((n, 3) each [m]) in the
    float32 frame of trimesh's Embree scene: from ``eps`` past the start towards the end, to
    ``eps`` before it: (index (m,), origins (m, 3), unit directions (m, 3), lengths (m,)) of the
    segments longer than ``2 eps``, the origins and lengths in the scene's frame ((x - shift) x
    scale and metres x scale); the others cannot be blocked."""
    n = len(start)
    index = np.empty(n, dtype=np.int64)
    o32 = np.empty((n, 3), dtype=np.float32)
    d32 = np.empty((n, 3), dtype=np.float32)
    far = np.empty(n, dtype=np.float32)
    m = 0
    for i in range(n):
        dx, dy, dz = end[i, 0] - start[i, 0], end[i, 1] - start[i, 1], end[i, 2] - start[i, 2]
        distance = np.sqrt(dx * dx + dy * dy + dz * dz)
        reach = distance - 2.0 * eps
        if not reach > 0.0:
            continue
        ux, uy, uz = dx / distance, dy / distance, dz / distance
        index[m] = i
        o32[m, 0] = (start[i, 0] + eps * ux - shift[0]) * scale
        o32[m, 1] = (start[i, 1] + eps * uy - shift[1]) * scale
        o32[m, 2] = (start[i, 2] + eps * uz - shift[2]) * scale
        d32[m, 0], d32[m, 1], d32[m, 2] = ux, uy, uz
        far[m] = reach * scale
        m += 1
    return index[:m], o32[:m], d32[:m], far[:m]


def occluded_segments(city: City, start_m: np.ndarray, end_m: np.ndarray, eps: float) -> np.ndarray | None:
    """(n,) bool: whether a face of the city cuts the segment from ``start_m[i]`` to ``end_m[i]``
    ((n, 3) each [m]) more than ``eps`` from either end, or None without Embree: Embree's occlusion
    query, which stops at the first face it finds and never looks past the segment's end, its rays
    made in one compiled pass (:func:`_segment_rays`)."""
    wrap = embree_scene(city)
    if wrap is None:
        return None
    start_m = np.ascontiguousarray(start_m, dtype=np.float64)
    end_m = np.ascontiguousarray(end_m, dtype=np.float64)
    index, o32, d32, far = _segment_rays(start_m, end_m, float(eps), *embree_frame(wrap))
    blocked = np.zeros(len(start_m), dtype=bool)
    if len(index):
        blocked[index] = np.asarray(wrap.scene.run(o32, d32, dists=far, query="OCCLUDED")) >= 0
    return blocked


def segments_blocked(city: City, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """(n,) bool: whether a face of the city cuts the segment from ``start_m[i]`` to ``end_m[i]``
    ((n, 3) each [m]); the end points themselves (a bounce on a face) do not count."""
    start_m, end_m = np.atleast_2d(start_m).astype(float), np.atleast_2d(end_m).astype(float)
    blocked = np.zeros(len(start_m), dtype=bool)
    if city.num_faces == 0 or len(start_m) == 0:
        return blocked
    eps = tolerance_m(city)
    # in chunks: a ray query holds about 1 kB per ray, and diffraction tests millions of segments
    for first in range(0, len(start_m), RAYS_PER_QUERY):
        part = slice(first, first + RAYS_PER_QUERY)
        hit = occluded_segments(city, start_m[part], end_m[part], eps)
        if hit is not None:  # Embree: an occlusion query up to the end of the segment
            blocked[part] = hit
            continue
        delta = end_m[part] - start_m[part]
        distance_m = np.linalg.norm(delta, axis=1)
        directions = delta / np.where(distance_m > 0, distance_m, 1.0)[:, None]
        origins = start_m[part] + eps * directions
        index_ray, _, locations = first_hits(city, origins, directions)
        hit_m = np.linalg.norm(locations - origins[index_ray], axis=1)
        blocked[first + index_ray] = hit_m < distance_m[index_ray] - 2 * eps
    return blocked

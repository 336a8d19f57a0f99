"""Wedges: the edges of a city that diffract, found once per city like its planar faces.

An edge diffracts where two planar faces (:mod:`raytrace.faces`) meet at an exterior angle above
180 degrees: building corners, roof edges, gable ridges. Concave joints (an inner corner of an
L-shaped building, a wall standing on the ground) and the edges of the ground and terrain are
left out, and so are joints flatter than :data:`MIN_EXTERIOR_ANGLE_DEG` (facets of a curved
roof, which diffract almost nothing and would multiply the edges).

1. Vertices closer than ``weld_m`` are welded, so faces that repeat their corners still share
   their edges (InSite and OSM meshes often do).
2. A triangle edge shared by exactly two triangles of different planar faces is a wedge piece;
   the two triangles' windings give the faces' outward normals (city meshes are wound outward;
   a pair wound inconsistently is skipped, it has no defined outside).
3. The piece is convex when each face lies behind the other's outward normal; its exterior angle
   is n pi with n = 1 + arccos(n_0 . n_n) / pi (2 for a knife edge, 1.5 for a right angle).
4. Pieces of the same pair of faces that continue each other along their line are merged into one
   wedge, so that a diffraction point never falls between two pieces.
5. Where a face of the wedge is covered by another building (two buildings sharing a wall: each
   mesh has its own corner there, but the air is on neither side of the shared wall), the wedge is
   not an edge of the outside: a point just in front of each face, near the edge, is tested for
   lying inside a building (parity of an upward ray's crossings of building faces), every
   :data:`SAMPLE_SPACING_M` along the edge, and only the stretches where both are in the air are kept.

Conventions (those of Kouyoumjian and Pathak): the 0-face is the face of the lower planar-face
index, ``tangent_0`` the unit vector in it, perpendicular to the edge and pointing into it
(phi = 0), ``normal_0`` its outward normal (phi = pi / 2), and the edge direction
e = tangent_0 x normal_0; angles phi around the edge run from the 0-face (0) through the outside
to the n-face (n pi).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from maps.city import City

from .faces import PlanarFaces

#: Joints flatter than this exterior angle are not diffracting edges [deg].
MIN_EXTERIOR_ANGLE_DEG = 190.0
#: Spacing of the points on each edge at which a transmitter's view of the edge, and the air in
#: front of its faces, are tested [m].
SAMPLE_SPACING_M = 3.0
MAX_SAMPLES_PER_EDGE = 64
#: How far in front of a face, and along it from the edge, the air is probed [m].
COVER_PROBE_M = 0.02


@dataclass(frozen=True, eq=False)
class Wedges:
    """Diffracting edges of a city (a struct of arrays, one row per wedge).

    Attributes
    ----------
    origin_m : (num_wedges, 3) float
        The end of the edge from which ``direction`` points [m].
    direction : (num_wedges, 3) float
        Unit vector e along the edge, e = tangent_0 x normal_0.
    length_m : (num_wedges,) float
    tangent_0, normal_0 : (num_wedges, 3) float
        In-face unit vector of the 0-face (phi = 0) and its outward normal (phi = pi / 2).
    normal_n : (num_wedges, 3) float
        Outward normal of the n-face.
    n : (num_wedges,) float
        Exterior angle / pi, in (1, 2].
    face_0, face_n : (num_wedges,) int
        Planar faces (:class:`~raytrace.faces.PlanarFaces` rows) of the two faces.
    sample_m : (num_samples, 3) float
        Points along every edge, just outside it (on the bisector of the exterior), at the middle
        of stretches at most :data:`SAMPLE_SPACING_M` long [m]: where a transmitter's view of the
        edge is tested.
    sample_wedge : (num_samples,) int
        The wedge of each sample.
    face_wedge_offsets : (num_faces + 1,) int
        Planar face f borders the wedges ``face_wedges[face_wedge_offsets[f]:face_wedge_offsets[f + 1]]``.
    face_wedges : (2 num_wedges,) int
    """

    origin_m: np.ndarray
    direction: np.ndarray
    length_m: np.ndarray
    tangent_0: np.ndarray
    normal_0: np.ndarray
    normal_n: np.ndarray
    n: np.ndarray
    face_0: np.ndarray
    face_n: np.ndarray
    sample_m: np.ndarray
    sample_wedge: np.ndarray
    face_wedge_offsets: np.ndarray
    face_wedges: np.ndarray

    @property
    def num_wedges(self) -> int:
        return int(len(self.n))

    @functools.cached_property
    def bisector(self) -> np.ndarray:
        """(num_wedges, 3) unit vectors at phi = n pi / 2: straight out of the wedge (computed once
        per Wedges; every diffracted kind of every transmitter offsets its edge points along it)."""
        half = 0.5 * np.pi * self.n
        return np.cos(half)[:, None] * self.tangent_0 + np.sin(half)[:, None] * self.normal_0

    def wedges_of_faces(self, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index into ``faces`` (q,), wedge (q,)): every wedge bordering each planar face of ``faces`` (m,)."""
        faces = np.asarray(faces, dtype=np.int64)
        starts, ends = self.face_wedge_offsets[faces], self.face_wedge_offsets[faces + 1]
        counts = ends - starts
        owner = np.repeat(np.arange(len(faces)), counts)
        position = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        return owner, self.face_wedges[np.repeat(starts, counts) + position]


def unit_xyz(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _stretches(length_m: np.ndarray):
    """Each edge of ``length_m`` (w,) cut into equal stretches at most :data:`SAMPLE_SPACING_M`
    long: (edge of each stretch (s,), its start and end along the edge (s,) [m])."""
    per_edge = np.clip(np.ceil(length_m / SAMPLE_SPACING_M), 1, MAX_SAMPLES_PER_EDGE).astype(np.int64)
    edge = np.repeat(np.arange(len(length_m)), per_edge)
    k = np.arange(int(per_edge.sum())) - np.repeat(np.cumsum(per_edge) - per_edge, per_edge)
    step = length_m[edge] / per_edge[edge]
    return edge, k * step, (k + 1) * step


def inside_buildings(city: City, points_m: np.ndarray) -> np.ndarray:
    """(p,) bool: whether each point (p, 3) [m] is inside a building: an odd number of building
    faces above it (the parity of an upward ray's crossings; buildings need no floor)."""
    points_m = np.atleast_2d(np.asarray(points_m, dtype=float))
    if len(points_m) == 0:
        return np.zeros(0, dtype=bool)
    up = np.broadcast_to([0.0, 0.0, 1.0], points_m.shape)
    inside = np.zeros(len(points_m), dtype=bool)
    # most points have nothing above them: one first-hit query finds them, the rest count crossings
    first = city.mesh.ray.intersects_first(points_m, up)
    covered = np.flatnonzero(first >= 0)
    if len(covered) == 0:
        return inside
    triangle, ray = city.mesh.ray.intersects_id(points_m[covered], up[covered], multiple_hits=True,
                                                return_locations=False)[:2]
    building = np.asarray(city.face_building)[np.asarray(triangle, dtype=np.int64)] >= 0
    crossings = np.bincount(np.asarray(ray, dtype=np.int64)[building], minlength=len(covered))
    inside[covered] = crossings % 2 == 1
    return inside


def _empty(num_faces: int) -> Wedges:
    zero3, zero = np.zeros((0, 3)), np.zeros(0)
    none = np.zeros(0, dtype=np.int64)
    return Wedges(zero3, zero3, zero, zero3, zero3, zero3, zero, none, none, zero3, none,
                  np.zeros(num_faces + 1, dtype=np.int64), none)


def city_wedges(city: City, faces: PlanarFaces, *, weld_m: float = 1e-3,
                min_exterior_angle_deg: float = MIN_EXTERIOR_ANGLE_DEG) -> Wedges:
    """The diffracting edges of ``city`` (see the module docstring); ``faces`` = ``planar_faces(city)``."""
    if city.num_faces == 0 or faces.num_faces == 0:
        return _empty(faces.num_faces)
    vertices = np.asarray(city.mesh.vertices, dtype=float)
    _, welded = np.unique(np.round(vertices / weld_m).astype(np.int64), axis=0, return_inverse=True)
    welded = welded.ravel()
    corners = welded[np.asarray(city.mesh.faces)]  # (F, 3) welded vertex ids
    group = faces.group_of_triangle
    usable = group >= 0
    usable[usable] = ~faces.is_ground[group[usable]]

    # half-edges (a -> b) of every usable triangle, with the triangle and its third corner
    triangle = np.tile(np.flatnonzero(usable), 3)
    local = np.repeat(np.arange(3), usable.sum())
    a = corners[triangle, local]
    b = corners[triangle, (local + 1) % 3]
    c = (local + 2) % 3
    low, high = np.minimum(a, b), np.maximum(a, b)
    key = low.astype(np.int64) * (int(welded.max()) + 1) + high
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(key_sorted)])
    pair = starts[counts == 2]  # manifold edges: exactly two triangles
    first, second = order[pair], order[pair + 1]
    keep = (group[triangle[first]] != group[triangle[second]]) & (a[first] == b[second])  # wound consistently
    first, second = first[keep], second[keep]
    if len(first) == 0:
        return _empty(faces.num_faces)
    # the 0-face: the lower planar-face index, so that pieces of one wedge agree on it
    swap = group[triangle[first]] > group[triangle[second]]
    first, second = np.where(swap, second, first), np.where(swap, first, second)

    tri = np.asarray(city.mesh.triangles, dtype=float)
    winding = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    def face_frame(h):
        t = triangle[h]
        start = tri[t, local[h]]
        end = tri[t, (local[h] + 1) % 3]
        third = tri[t, c[h]]
        along = unit_xyz(end - start)
        inward = third - start
        inward = unit_xyz(inward - np.einsum("ij,ij->i", inward, along)[:, None] * along)
        return start, end, inward, unit_xyz(winding[t])

    start, end, tangent_0, normal_0 = face_frame(first)
    _, _, tangent_n, normal_n = face_frame(second)
    cos_normals = np.clip(np.einsum("ij,ij->i", normal_0, normal_n), -1.0, 1.0)
    n = 1.0 + np.arccos(cos_normals) / np.pi
    convex = (np.einsum("ij,ij->i", normal_0, tangent_n) < 0) & (np.einsum("ij,ij->i", normal_n, tangent_0) < 0)
    convex &= n >= 1.0 + (min_exterior_angle_deg - 180.0) / 180.0
    start, end, tangent_0, normal_0, normal_n, n = (v[convex] for v in (start, end, tangent_0, normal_0, normal_n, n))
    face_0 = group[triangle[first[convex]]]
    face_n = group[triangle[second[convex]]]
    if len(n) == 0:
        return _empty(faces.num_faces)
    direction = unit_xyz(np.cross(tangent_0, normal_0))
    # from the end the direction points away from; then merge pieces that continue each other
    forward = np.einsum("ij,ij->i", end - start, direction) > 0
    origin = np.where(forward[:, None], start, end)
    length = np.linalg.norm(end - start, axis=1)
    position = np.einsum("ij,ij->i", origin, direction)
    order = np.lexsort((position, face_n, face_0))
    origin, direction, length, position = origin[order], direction[order], length[order], position[order]
    tangent_0, normal_0, normal_n, n, face_0, face_n = (v[order] for v in (tangent_0, normal_0, normal_n, n, face_0,
                                                                           face_n))
    same_pair = (face_0[1:] == face_0[:-1]) & (face_n[1:] == face_n[:-1])
    continues = same_pair & (np.abs(position[1:] - (position[:-1] + length[:-1])) < weld_m) & (
        np.linalg.norm(origin[1:] - (origin[:-1] + length[:-1, None] * direction[:-1]), axis=1) < weld_m)
    run = np.cumsum(np.r_[True, ~continues]) - 1
    heads = np.flatnonzero(np.r_[True, ~continues])
    length = np.bincount(run, weights=length)
    origin, direction, tangent_0, normal_0, normal_n, n, face_0, face_n = (
        v[heads] for v in (origin, direction, tangent_0, normal_0, normal_n, n, face_0, face_n))

    # 5. keep the stretches of each wedge where both faces have air in front of them
    sample_wedge, start, stop = _stretches(length)
    tangent_n = np.cos(np.pi * n)[:, None] * tangent_0 + np.sin(np.pi * n)[:, None] * normal_0
    middle = origin[sample_wedge] + (0.5 * (start + stop))[:, None] * direction[sample_wedge]
    in_air = np.ones(len(sample_wedge), dtype=bool)
    for tangent, normal in ((tangent_0, normal_0), (tangent_n, normal_n)):
        probe = middle + COVER_PROBE_M * (tangent[sample_wedge] + normal[sample_wedge])
        in_air &= ~inside_buildings(city, probe)
    if not in_air.all():
        keep = np.flatnonzero(in_air)
        # consecutive kept stretches of one wedge become one wedge
        run = np.cumsum(np.r_[True, (np.diff(keep) != 1) | (np.diff(sample_wedge[keep]) != 0)]) - 1
        heads, tails = np.flatnonzero(np.r_[True, np.diff(run) != 0]), np.flatnonzero(np.r_[np.diff(run) != 0, True])
        owner = sample_wedge[keep[heads]]
        begin, end = start[keep[heads]], stop[keep[tails]]
        origin = origin[owner] + begin[:, None] * direction[owner]
        length = end - begin
        direction, tangent_0, normal_0, normal_n, n, face_0, face_n = (
            v[owner] for v in (direction, tangent_0, normal_0, normal_n, n, face_0, face_n))
        if len(n) == 0:
            return _empty(faces.num_faces)
        sample_wedge, start, stop = _stretches(length)

    half = 0.5 * np.pi * n
    bisector = np.cos(half)[:, None] * tangent_0 + np.sin(half)[:, None] * normal_0
    outside_m = np.minimum(0.05, 0.1 * length[sample_wedge])  # off the edge, so that the faces do not block
    sample = (origin[sample_wedge] + (0.5 * (start + stop))[:, None] * direction[sample_wedge]
              + outside_m[:, None] * bisector[sample_wedge])

    owner = np.r_[face_0, face_n]
    wedge_of = np.r_[np.arange(len(n)), np.arange(len(n))]
    by_face = np.argsort(owner, kind="stable")
    offsets = np.r_[0, np.cumsum(np.bincount(owner, minlength=faces.num_faces))].astype(np.int64)
    return Wedges(origin_m=origin, direction=direction, length_m=length, tangent_0=tangent_0, normal_0=normal_0,
                  normal_n=normal_n, n=n, face_0=face_0.astype(np.int64), face_n=face_n.astype(np.int64),
                  sample_m=sample, sample_wedge=sample_wedge, face_wedge_offsets=offsets,
                  face_wedges=wedge_of[by_face].astype(np.int64))

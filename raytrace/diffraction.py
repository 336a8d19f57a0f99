"""Edge diffraction by the uniform theory of diffraction: paths D, R-D and D-R.

For one transmitter, over the wedges of the city (:mod:`raytrace.edges`, found once per city):

1. **Candidates** (ray queries, Embree when installed).

   - D: the wedges the transmitter sees: a wedge is a candidate when one of its sample points
     (at most 3 m apart, just outside the edge) is in its line of sight.
   - D-R: from every sample the transmitter sees, :data:`CONE_RAYS` rays on the Keller cone of
     the incident ray (the directions a diffracted ray can take), spread over the wedge's
     exterior, each sample's turned by its own fraction of a step; every reflecting face one of
     them hits first makes a pair (wedge, face). A sampling: below the rooftops it misses some
     pairs (on munich at 30 m, 74 % of the D-R paths 768 rays a sample find).
   - R-D: rays shot from the transmitter and bounced once (the specular candidates of depth 2):
     a wedge bordering the face a ray hits after its bounce on face f makes a pair (f, wedge).

2. **Exact diffraction points** (compiled with numba, both cores), per candidate and receiver.
   The diffraction point Q makes the path stationary (Fermat, hence Keller's law: the incident and
   diffracted rays make equal angles beta0 with the edge). For a source S and an observation
   point O at positions t_s, t_o along the edge line and distances d_s, d_o from it, unfolding the
   cone into a plane gives Q in closed form: t = t_s + (t_o - t_s) d_s / (d_s + d_o). With a
   reflection before the edge (R-D), S is the transmitter's image in the face's plane; after it
   (D-R), O is the receiver's image; the reflection point is where the straight line from the
   image crosses the plane, and must lie inside the face, strictly between its neighbours. A path
   is kept when Q is strictly inside the edge and both rays at Q are outside the wedge
   (0 < phi', phi < n pi, angles around the edge from the 0-face). The receivers are visited
   through their tree: a box where no receiver can have a point is skipped whole; in a leaf, the
   tests up to the face's triangles run without branches over all its receivers (vector
   instructions), and only those that pass are tested in full. What every receiver's test of a
   candidate shares is computed once per candidate.

3. **Visibility**: every segment is checked for obstruction as for reflections
   (:func:`raytrace.tracer.diffracted_paths`), from points just outside the edge.

4. **Field** (:func:`raytrace.specular.path_field`, compiled): the field vector that reaches Q (antenna pattern and
   polarisation, carried through a reflection as in :mod:`raytrace.specular`) is split in the
   edge-fixed basis of the incident ray and leaves as E_d = -D_s (E . beta0') beta0 - D_h (E . phi') phi,
   with the UTD coefficients of :func:`raytrace.reflection.utd_wedge_coefficients` (Kouyoumjian
   and Pathak's four-term coefficient; Luebbers' reflection-coefficient form for lossy wedges).
   With s' and s the lengths before and after the edge (a plane reflection keeps the spherical wave
   of the image, so they are unfolded lengths), the distance parameter is
   L = s s' sin^2 beta0 / (s + s') and the spreading factor sqrt(s' / (s (s + s'))); relative to
   free space over the whole length the amplitude gains sqrt((s + s') / (s s')):
   a = (E . F_rx) lambda / (4 pi (s + s')) e^{-jk (s + s')} sqrt((s + s') / (s s')).

Conventions (Kouyoumjian and Pathak): s' and s are the unit propagation directions into and out
of Q, e the edge direction; phi' = -(e x s') / |e x s'|, beta0' = s' x phi', phi = (e x s) / |e x s|,
beta0 = s x phi. Soft (E along the edge) takes the faces' TE coefficients, hard the TM ones.

The faces' coefficients R_0 and R_n (half-space Fresnel or ITU-R P.2040 slab, as for reflections)
follow Luebbers (IEEE Trans. AP 32(1), 1984), the form ITU-R P.526-15 section 4.3 gives: R_0 at
the grazing angle phi' of the incident ray on the 0-face, R_n at n pi - phi of the diffracted ray on
the n-face, incidence cos theta = sin beta0 |sin psi| for a grazing angle psi. That form is not
reciprocal (swapping transmitter and receiver changes a lossy wedge's coefficient by a few dB in
the shadow), so each face's coefficient here is the mean of Luebbers' for the path and for the
reverse path: R_0 = (R_0(phi') + R_0(phi)) / 2, R_n = (R_n(n pi - phi) + R_n(n pi - phi')) / 2. On
the reflection boundaries, where the coefficients make the field continuous, both angles are the
same and this is Luebbers' form exactly; a perfect conductor gives Kouyoumjian and Pathak's
coefficient, which matches the exact wedge solutions (Sommerfeld's half-plane, the eigenfunction
series of a right-angled wedge) to 0.1 dB (tests). Sionna RT 2.2 (``RadioMaterial._diffraction_matrix``)
uses another form: around its ``simple_wedge`` scene its diffracted gains fit
|R_0 (T_1 - T_4) + (T_2 - T_3)| to 1e-5 dB (T_i the four terms of
:func:`~raytrace.reflection.utd_wedge_coefficients` in order, R_0 at the incident ray's angle),
and made nearly perfectly conducting (1e7 S/m) they depart from Kouyoumjian and Pathak by 10 to
30 dB away from the shadow and reflection boundaries; on the boundaries the two agree to 0.2 dB
(``scripts/crosscheck_sionna.py`` measures both).
Incoherent sums (the tracer's default) add |E_d|^2 to the line of sight's power in the lit
region, so they are not continuous across the shadow boundary (about +1 dB on the lit side,
-6 dB on the other); coherent sums are.
"""

from __future__ import annotations

import numba
import numpy as np

from infra.jit import compile_kernel
from maps.city import City

from .edges import Wedges
from .faces import PlanarFaces, inside_face
from .rays import (
    embree_first_triangles,
    embree_frame,
    embree_scene,
    first_faces,
    front_hits,
    in_scene_frame,
    segments_blocked,
    unit_xyz,
)
from .receivers import KERNEL_BLOCK, ReceiverTree, count_then_fill, receiver_tree, receivers_by_leaf

_compile = compile_kernel

#: Rays shot on each visible sample's Keller cone for D-R candidates.
CONE_RAYS = 24
#: Rays at phi closer than this to a face of the wedge are not shot (they graze it) [rad].
_CONE_MARGIN_RAD = 0.02
#: (sqrt(5) - 1) / 2: its multiples modulo 1 spread the most evenly of any step's.
_GOLDEN_FRACTION = (5 ** 0.5 - 1) / 2


# ---- 1. candidates --------------------------------------------------------------------------


def visible_samples(city: City, wedges: Wedges, tx_xyz_m: np.ndarray) -> np.ndarray:
    """(q,) indices of the wedge samples in line of sight of ``tx_xyz_m`` (3,)."""
    if len(wedges.sample_m) == 0:
        return np.zeros(0, dtype=np.int64)
    tx = np.broadcast_to(np.asarray(tx_xyz_m, dtype=float), wedges.sample_m.shape)
    return np.flatnonzero(~segments_blocked(city, tx, wedges.sample_m))


def keller_cone_directions(wedges: Wedges, wedge: np.ndarray, incident: np.ndarray, num: int,
                           offset: np.ndarray | float = 0.5) -> np.ndarray:
    """(q, num, 3) unit directions on the Keller cones of ``incident`` rays (q, 3) at ``wedge`` (q,),
    at phi = (i + ``offset``) / num of the exterior (``offset`` in [0, 1), one or (q,)), leaving
    :data:`_CONE_MARGIN_RAD` to either face."""
    wedge = np.ascontiguousarray(wedge, dtype=np.int64)
    offset = np.ascontiguousarray(np.broadcast_to(np.asarray(offset, dtype=float), (len(wedge),)))
    out = np.empty((len(wedge), num, 3))
    _cone_all(np.ascontiguousarray(incident, dtype=float), wedge, offset, wedges.direction, wedges.tangent_0,
              wedges.normal_0, wedges.n, out.reshape(-1, 3))
    return out


@_compile(inline="always")
def _cone_direction(incident, i, w, k, num, offset, direction, tangent, normal, n):
    """The ``k``-th of ``num`` directions on the Keller cone of ray ``incident[i]`` at wedge ``w``:
    cos(beta) e + sin(beta) (cos(phi) t + sin(phi) n), phi = margin + span (k + offset) / num (the
    expressions of numpy's broadcast formula, to the bit)."""
    cos_beta = incident[i, 0] * direction[w, 0] + incident[i, 1] * direction[w, 1] + incident[i, 2] * direction[w, 2]
    sin_beta = np.sqrt(max(0.0, 1.0 - cos_beta ** 2))
    span = np.pi * n[w] - 2.0 * _CONE_MARGIN_RAD
    phi = _CONE_MARGIN_RAD + span * (k + offset) / num
    cos_phi, sin_phi = np.cos(phi), np.sin(phi)
    x = cos_beta * direction[w, 0] + sin_beta * (cos_phi * tangent[w, 0] + sin_phi * normal[w, 0])
    y = cos_beta * direction[w, 1] + sin_beta * (cos_phi * tangent[w, 1] + sin_phi * normal[w, 1])
    z = cos_beta * direction[w, 2] + sin_beta * (cos_phi * tangent[w, 2] + sin_phi * normal[w, 2])
    return x, y, z


@_compile()
def _cone_all(incident, wedge, offset, direction, tangent, normal, n, out):
    """:func:`_cone_direction` of every ray into ``out`` (q num, 3)."""
    q, num = len(wedge), out.shape[0] // max(len(wedge), 1)
    for i in range(q):
        for k in range(num):
            out[i * num + k, 0], out[i * num + k, 1], out[i * num + k, 2] = _cone_direction(
                incident, i, wedge[i], k, num, offset[i], direction, tangent, normal, n)


@_compile()
def _cone_rays(origin, incident, wedge, offset, num, direction, tangent, normal, n, shift, scale):
    """The ``num`` Keller-cone rays of every sample at ``origin`` (q, 3), as :func:`first_faces`
    asks them of Embree: (float32 origins, float32 unit directions, the directions (q num, 3))."""
    q = len(wedge)
    o32 = np.empty((q * num, 3), dtype=np.float32)
    d32 = np.empty((q * num, 3), dtype=np.float32)
    d64 = np.empty((q * num, 3))
    for i in range(q):
        ox, oy, oz = in_scene_frame(origin[i, 0], origin[i, 1], origin[i, 2], shift, scale)
        for k in range(num):
            j = i * num + k
            x, y, z = _cone_direction(incident, i, wedge[i], k, num, offset[i], direction, tangent, normal, n)
            d64[j, 0], d64[j, 1], d64[j, 2] = x, y, z
            o32[j, 0], o32[j, 1], o32[j, 2] = ox, oy, oz
            d32[j, 0], d32[j, 1], d32[j, 2] = unit_xyz(x, y, z)
    return o32, d32, d64


def cone_first_faces(city: City, wedges: Wedges, origin: np.ndarray, wedge: np.ndarray, incident: np.ndarray,
                     offset: np.ndarray, num: int):
    """(ray index, triangle index) of the first face each of the ``num`` Keller-cone rays
    (:func:`keller_cone_directions`) of every sample at ``origin`` (q, 3) hits; ray ``i num + k`` is
    sample i's k-th. On Embree the rays are made in the scene's frame in one compiled pass
    (:func:`first_faces`' hits, without the arrays in between)."""
    wrap = embree_scene(city)
    if wrap is None or len(wedge) == 0:
        directions = keller_cone_directions(wedges, wedge, incident, num, offset).reshape(-1, 3)
        return first_faces(city, np.repeat(origin, num, axis=0), directions)
    o32, d32, d64 = _cone_rays(np.ascontiguousarray(origin, dtype=float), np.ascontiguousarray(incident, dtype=float),
                               np.ascontiguousarray(wedge, dtype=np.int64), np.ascontiguousarray(offset, dtype=float),
                               num, wedges.direction, wedges.tangent_0, wedges.normal_0, wedges.n, *embree_frame(wrap))
    return front_hits(embree_first_triangles(wrap, o32, d32), d64, city.mesh.face_normals)


def candidate_wedges(city: City, faces: PlanarFaces, wedges: Wedges, tx_xyz_m: np.ndarray, reflective: np.ndarray,
                     face_pairs: np.ndarray | None, with_reflection: bool, tolerance_m: float):
    """Candidates of one transmitter: (wedges for D (m0,), (face, wedge) pairs for R-D (m1, 2),
    (wedge, face) pairs for D-R (m2, 2)). ``face_pairs`` (m, 2): the planar faces hit by the rays
    shot from the transmitter, first and after one bounce (specular candidates of depth 2)."""
    none = np.zeros((0, 2), dtype=np.int64)
    seen = visible_samples(city, wedges, tx_xyz_m)
    d_wedges = np.unique(wedges.sample_wedge[seen])
    if not with_reflection or len(seen) == 0:
        return d_wedges, none, none
    # D-R: what the diffracted rays on the Keller cones hit first
    wedge = wedges.sample_wedge[seen]
    incident = wedges.sample_m[seen] - tx_xyz_m
    incident /= np.linalg.norm(incident, axis=1, keepdims=True)
    # each sample's rays turned by its own fraction of a step (the golden ratio's multiples of its
    # index, as samples of one wedge are numbered in a row): a wedge's samples together cover the
    # cone num_samples times more finely than one sample's CONE_RAYS, for the same rays
    offset = np.mod(seen * _GOLDEN_FRACTION, 1.0)
    ray, tri = cone_first_faces(city, wedges, wedges.sample_m[seen], wedge, incident, offset, CONE_RAYS)
    hit = faces.group_of_triangle[tri]
    wedge_of_ray = wedge[ray // CONE_RAYS]
    ok = hit >= 0
    ok[ok] = reflective[hit[ok]]
    ok &= (hit != wedges.face_0[wedge_of_ray]) & (hit != wedges.face_n[wedge_of_ray])
    dr_pairs = _unique_pairs(wedge_of_ray[ok], hit[ok], faces.num_faces)
    # R-D: wedges bordering the face a once-bounced ray hits
    rd_pairs = none
    if face_pairs is not None and len(face_pairs):
        owner, wedge_index = wedges.wedges_of_faces(face_pairs[:, 1])
        first = face_pairs[owner, 0]
        ok = (first != wedges.face_0[wedge_index]) & (first != wedges.face_n[wedge_index]) & reflective[first]
        rd_pairs = _unique_pairs(first[ok], wedge_index[ok], wedges.num_wedges)
    return d_wedges, rd_pairs, dr_pairs


def _unique_pairs(a: np.ndarray, b: np.ndarray, num_b: int) -> np.ndarray:
    """(m, 2) distinct rows (a, b), sorted, of non-negative ints with b < ``num_b``."""
    key = np.unique(a.astype(np.int64) * num_b + b)
    return np.column_stack([key // num_b, key % num_b])


# ---- 2. exact diffraction points ------------------------------------------------------------


@_compile(inline="always")
def _outside(vx, vy, vz, w, normal_0, normal_n):
    """Whether vector v leaves wedge w into its outside (0 < phi < n pi): a convex wedge is the
    intersection of the half-spaces behind its two faces, so v is outside when it is in front of one."""
    front_0 = vx * normal_0[w, 0] + vy * normal_0[w, 1] + vz * normal_0[w, 2]
    front_n = vx * normal_n[w, 0] + vy * normal_n[w, 1] + vz * normal_n[w, 2]
    scale = 1e-9 * np.sqrt(vx * vx + vy * vy + vz * vz)
    return front_0 > scale or front_n > scale


#: What :func:`_candidate_frame` keeps of a candidate, by position in its array: the edge's origin
#: a (0-2), direction e (3-5) and length (6); the source (7-9), its position along the edge line
#: and distance from it (10, 11); the edge's frame u = normal_0 x e (12-14) and v = normal_0
#: (15-17), and the three axes a receiver's (D-R: its image's) coordinates are taken along (18-26);
#: the face reflected on before or after the edge: normal, offset, the edge's side of it (27-31),
#: its box (34-39); how far the planes of the wedge's faces through a point of the edge lie
#: behind those through a (32, 33).
_FRAME_SIZE = 40


@_compile(inline="always")
def _candidate_frame(s, pair_wedge, pair_before, pair_after, sources, origin, direction, length, tx_distance, normal_0,
                     normal_n, normal, offset, lo, hi, frame):
    """Fill ``frame`` (:data:`_FRAME_SIZE`,) with what every receiver's test of candidate ``s`` shares."""
    w, after = pair_wedge[s], pair_after[s]
    ax, ay, az = origin[w, 0], origin[w, 1], origin[w, 2]
    ex, ey, ez = direction[w, 0], direction[w, 1], direction[w, 2]
    sx, sy, sz = sources[s, 0], sources[s, 1], sources[s, 2]
    ts = (sx - ax) * ex + (sy - ay) * ey + (sz - az) * ez
    px, py, pz = sx - ax - ts * ex, sy - ay - ts * ey, sz - az - ts * ez
    vx, vy, vz = normal_0[w, 0], normal_0[w, 1], normal_0[w, 2]
    ux, uy, uz = vy * ez - vz * ey, vz * ex - vx * ez, vx * ey - vy * ex
    fx, fy, fz, gx, gy, gz, kx, ky, kz = ex, ey, ez, ux, uy, uz, vx, vy, vz
    bounce = max(pair_before[s], after)  # the face reflected on (-1: none)
    nx, ny, nz, plane = 0.0, 0.0, 0.0, 0.0
    box = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    side = 0.0  # the side of the face's plane the whole edge lies on (+1, -1; 0 where the plane cuts it)
    if bounce >= 0:
        nx, ny, nz, plane = normal[bounce, 0], normal[bounce, 1], normal[bounce, 2], offset[bounce]
        box = (lo[bounce, 0], lo[bounce, 1], lo[bounce, 2], hi[bounce, 0], hi[bounce, 1], hi[bounce, 2])
        bx, by, bz = ax + length[w] * ex, ay + length[w] * ey, az + length[w] * ez
        side_a = nx * ax + ny * ay + nz * az - plane
        side_b = nx * bx + ny * by + nz * bz - plane
        side = (1.0 if side_a > 0 else -1.0) if side_a * side_b > 0 else 0.0
    if after >= 0:  # the axes mirrored in the face after the edge
        dot = nx * ex + ny * ey + nz * ez
        fx, fy, fz = ex - 2.0 * dot * nx, ey - 2.0 * dot * ny, ez - 2.0 * dot * nz
        dot = nx * ux + ny * uy + nz * uz
        gx, gy, gz = ux - 2.0 * dot * nx, uy - 2.0 * dot * ny, uz - 2.0 * dot * nz
        dot = nx * vx + ny * vy + nz * vz
        kx, ky, kz = vx - 2.0 * dot * nx, vy - 2.0 * dot * ny, vz - 2.0 * dot * nz
    values = (ax, ay, az, ex, ey, ez, length[w], sx, sy, sz, ts, np.sqrt(px * px + py * py + pz * pz),
              ux, uy, uz, vx, vy, vz, fx, fy, fz, gx, gy, gz, kx, ky, kz, nx, ny, nz, plane, side,
              length[w] * max(0.0, -(vx * ex + vy * ey + vz * ez)),
              length[w] * max(0.0, -(normal_n[w, 0] * ex + normal_n[w, 1] * ey + normal_n[w, 2] * ez))) + box
    for i in range(_FRAME_SIZE):
        frame[i] = values[i]


@_compile(inline="always")
def _diffraction_point(frame, r, w, before, after, rx, normal_0, normal_n, normal, offset, lo, hi, tri_offsets,
                       tri_data, tol, points):
    """Points of the candidate of ``frame`` (:func:`_candidate_frame`; wedge ``w``, faces ``before``
    and ``after`` it, -1 for none) to receiver ``r`` into ``points`` (k, 3); False if there is no
    path. The source is the transmitter, or its image in the face before the edge (R-D)."""
    ax, ay, az, ex, ey, ez, length = frame[0], frame[1], frame[2], frame[3], frame[4], frame[5], frame[6]
    sx, sy, sz, ts, ds = frame[7], frame[8], frame[9], frame[10], frame[11]
    ox, oy, oz = rx[r, 0], rx[r, 1], rx[r, 2]
    if after >= 0:  # D-R: the receiver's image, when the receiver is on the edge's side of the face
        distance = normal[after, 0] * ox + normal[after, 1] * oy + normal[after, 2] * oz - offset[after]
        if distance * frame[31] < 0.0 or distance == 0.0:  # the receiver is behind the face, seen from the edge
            return False
        ox -= 2.0 * distance * normal[after, 0]
        oy -= 2.0 * distance * normal[after, 1]
        oz -= 2.0 * distance * normal[after, 2]
    # positions along and distances from the edge line, then Keller's point
    to = (ox - ax) * ex + (oy - ay) * ey + (oz - az) * ez
    if (ts <= tol and to <= tol) or (ts >= length - tol and to >= length - tol):
        return False  # Q lies between the two projections: beyond the same end of the edge
    px, py, pz = ox - ax - to * ex, oy - ay - to * ey, oz - az - to * ez
    do = np.sqrt(px * px + py * py + pz * pz)
    if do <= tol:  # a receiver on the edge line (the source is not: see _diffracted_of)
        return False
    t = ts + (to - ts) * ds / (ds + do)
    if t <= tol or t >= length - tol:
        return False
    qx, qy, qz = ax + t * ex, ay + t * ey, az + t * ez
    # incoming from (ix, iy, iz), outgoing towards (gx, gy, gz)
    ix, iy, iz = sx, sy, sz
    gx, gy, gz = ox, oy, oz
    if before >= 0 or after >= 0:
        # the segment image -> Q (R-D) or Q -> image (D-R) crosses the face's plane at the bounce
        f = before
        ux, uy, uz, bx, by, bz = qx - sx, qy - sy, qz - sz, sx, sy, sz
        if before < 0:
            f = after
            ux, uy, uz, bx, by, bz = ox - qx, oy - qy, oz - qz, qx, qy, qz
        denominator = normal[f, 0] * ux + normal[f, 1] * uy + normal[f, 2] * uz
        if abs(denominator) < 1e-12:
            return False
        u = (offset[f] - (normal[f, 0] * bx + normal[f, 1] * by + normal[f, 2] * bz)) / denominator
        if u <= 1e-9 or u >= 1.0 - 1e-9:
            return False
        fx, fy, fz = bx + u * ux, by + u * uy, bz + u * uz
        if not inside_face(fx, fy, fz, f, lo, hi, tri_offsets, tri_data, tol):
            return False
        if before >= 0:
            ix, iy, iz = fx, fy, fz
            points[0, 0], points[0, 1], points[0, 2] = fx, fy, fz
            points[1, 0], points[1, 1], points[1, 2] = qx, qy, qz
        else:
            gx, gy, gz = fx, fy, fz
            points[0, 0], points[0, 1], points[0, 2] = qx, qy, qz
            points[1, 0], points[1, 1], points[1, 2] = fx, fy, fz
    else:
        points[0, 0], points[0, 1], points[0, 2] = qx, qy, qz
    return (_outside(ix - qx, iy - qy, iz - qz, w, normal_0, normal_n)
            and _outside(gx - qx, gy - qy, gz - qz, w, normal_0, normal_n))


@_compile(inline="always")
def _keller_within(ox, oy, oz, ax, ay, az, ex, ey, ez, length, ts, ds, low, high, tol):
    """(t, ok): Keller's point a + t e towards (ox, oy, oz) and whether the tests of
    :func:`_diffraction_point` on it pass (not beyond the same end of the edge as the source, off
    the edge line, strictly inside the edge), the same expressions, without branches."""
    to = (ox - ax) * ex + (oy - ay) * ey + (oz - az) * ez
    px, py, pz = ox - ax - to * ex, oy - ay - to * ey, oz - az - to * ez
    do = np.sqrt(px * px + py * py + pz * pz)
    t = ts + (to - ts) * ds / (ds + do)
    ok = ~((low & (to <= tol)) | (high & (to >= length - tol))) & (do > tol) & (t > tol) & (t < length - tol)
    return t, ok


@_compile(inline="always")
def _crosses_in_box(bx, by, bz, ux, uy, uz, nx, ny, nz, plane, lx, ly, lz, hx, hy, hz):
    """Whether the segment from (bx, by, bz) along (ux, uy, uz) crosses the plane n . p = ``plane``
    strictly between its ends and inside the box [l, h], as :func:`_diffraction_point` tests it."""
    denominator = nx * ux + ny * uy + nz * uz
    u = (plane - (nx * bx + ny * by + nz * bz)) / denominator
    fx, fy, fz = bx + u * ux, by + u * uy, bz + u * uz
    return ((abs(denominator) >= 1e-12) & (u > 1e-9) & (u < 1.0 - 1e-9)
            & (fx >= lx) & (fx <= hx) & (fy >= ly) & (fy <= hy) & (fz >= lz) & (fz <= hz))


@_compile(inline="always", error_model="numpy")
def _leaf_may_reach(frame, before, after, by_leaf, first, end, tol, maybe):
    """``maybe[i - first]`` (1 or 0) for the receivers ``first`` to ``end`` of the tree's order
    (their coordinates ``by_leaf`` (3, n) in that order): whether the receiver passes the tests of
    :func:`_diffraction_point` up to the face's triangles (on the edge's side of the face after the
    edge, Keller's point strictly inside the edge, the bounce strictly between the image and Q and
    inside the face's box), the same expressions, without branches, so that they run as vector
    instructions (numpy's error model: a division by zero gives inf or nan, which these tests
    reject, instead of raising); only the receivers that pass are tested in full."""
    ax, ay, az, ex, ey, ez, length = frame[0], frame[1], frame[2], frame[3], frame[4], frame[5], frame[6]
    sx, sy, sz, ts, ds = frame[7], frame[8], frame[9], frame[10], frame[11]
    nx, ny, nz, plane, side = frame[27], frame[28], frame[29], frame[30], frame[31]
    lx, ly, lz, hx, hy, hz = frame[34] - tol, frame[35] - tol, frame[36] - tol, frame[37] + tol, frame[38] + tol, frame[39] + tol
    xs, ys, zs = by_leaf[0, first:end], by_leaf[1, first:end], by_leaf[2, first:end]
    low, high = ts <= tol, ts >= length - tol  # the source's projection beyond an end of the edge
    if after >= 0:  # D-R: the receiver's image in the face after the edge; the bounce on Q -> image
        for i in range(end - first):
            distance = nx * xs[i] + ny * ys[i] + nz * zs[i] - plane
            ox, oy, oz = xs[i] - 2.0 * distance * nx, ys[i] - 2.0 * distance * ny, zs[i] - 2.0 * distance * nz
            t, ok = _keller_within(ox, oy, oz, ax, ay, az, ex, ey, ez, length, ts, ds, low, high, tol)
            qx, qy, qz = ax + t * ex, ay + t * ey, az + t * ez
            ok &= _crosses_in_box(qx, qy, qz, ox - qx, oy - qy, oz - qz, nx, ny, nz, plane, lx, ly, lz, hx, hy, hz)
            maybe[i] = np.uint8(ok & (distance * side >= 0.0) & (distance != 0.0))
    elif before >= 0:  # R-D: the bounce on the source's image -> Q
        for i in range(end - first):
            t, ok = _keller_within(xs[i], ys[i], zs[i], ax, ay, az, ex, ey, ez, length, ts, ds, low, high, tol)
            qx, qy, qz = ax + t * ex, ay + t * ey, az + t * ez
            ok &= _crosses_in_box(sx, sy, sz, qx - sx, qy - sy, qz - sz, nx, ny, nz, plane, lx, ly, lz, hx, hy, hz)
            maybe[i] = np.uint8(ok)
    else:
        for i in range(end - first):
            maybe[i] = np.uint8(_keller_within(xs[i], ys[i], zs[i], ax, ay, az, ex, ey, ez, length, ts, ds, low, high,
                                               tol)[1])


@_compile(inline="always")
def _box_has_no_path(frame, w, before, after, normal_0, normal_n, tol, blo, bhi):
    """True when no receiver in the box [blo, bhi] can have a path of the candidate of ``frame``
    (:func:`_candidate_frame`; wedge ``w``, faces ``before`` and ``after`` it or -1): Keller's point
    of every one of them lies beyond the same end of the edge, or (D-R) they are all behind the face
    after the edge, or (D, R-D) all inside the wedge, or (R-D, D-R) every reflection falls outside
    the face's box (:func:`_bounces_off_face`). Bounds every receiver's position along the edge line
    and distance from it by the box's; False whenever in doubt."""
    ax, ay, az, length = frame[0], frame[1], frame[2], frame[6]
    cx, cy, cz = (blo[0] + bhi[0]) / 2, (blo[1] + bhi[1]) / 2, (blo[2] + bhi[2]) / 2
    hx, hy, hz = (bhi[0] - blo[0]) / 2, (bhi[1] - blo[1]) / 2, (bhi[2] - blo[2]) / 2
    box_x, box_y, box_z = cx, cy, cz
    margin = 1e-7 * (1.0 + length + abs(cx - ax) + abs(cy - ay) + abs(cz - az) + hx + hy + hz)
    if after >= 0:
        nx, ny, nz = frame[27], frame[28], frame[29]
        distance = nx * cx + ny * cy + nz * cz - frame[30]
        extent = abs(nx) * hx + abs(ny) * hy + abs(nz) * hz
        if frame[31] > 0 and distance + extent < -margin or frame[31] < 0 and distance - extent > margin:
            return True  # every receiver behind the face, seen from the edge
        cx, cy, cz = cx - 2.0 * distance * nx, cy - 2.0 * distance * ny, cz - 2.0 * distance * nz  # the image's
    else:
        # the largest signed distance of the box in front of each face's plane through any point of
        # the edge (a face's normal is perpendicular to the edge only to the welding of its
        # vertices, so the plane through the diffraction point can lie up to length |e . n| further
        # back): the receiver ends the diffracted ray, which must leave the wedge
        front_0 = (normal_0[w, 0] * (cx - ax) + normal_0[w, 1] * (cy - ay) + normal_0[w, 2] * (cz - az)
                   + abs(normal_0[w, 0]) * hx + abs(normal_0[w, 1]) * hy + abs(normal_0[w, 2]) * hz + frame[32])
        front_n = (normal_n[w, 0] * (cx - ax) + normal_n[w, 1] * (cy - ay) + normal_n[w, 2] * (cz - az)
                   + abs(normal_n[w, 0]) * hx + abs(normal_n[w, 1]) * hy + abs(normal_n[w, 2]) * hz + frame[33])
        if front_0 < -margin and front_n < -margin:
            return True  # all inside the wedge
    ex, ey, ez, ts, ds = frame[3], frame[4], frame[5], frame[10], frame[11]
    if ds <= tol + margin:
        return False
    # a receiver's (its image's, D-R) coordinate along e, u and v is p . f + constant (f, g, k the axes, mirrored)
    to_center = (cx - ax) * ex + (cy - ay) * ey + (cz - az) * ez
    to_extent = abs(frame[18]) * hx + abs(frame[19]) * hy + abs(frame[20]) * hz
    to_lo, to_hi = to_center - to_extent, to_center + to_extent
    if ts <= tol and to_hi <= tol - margin or ts >= length - tol and to_lo >= length - tol + margin:
        return True
    # t = ts + (to - ts) g with g = ds / (ds + do) decreasing in the distance do from the edge line,
    # which lies within that of the rectangle the box's coordinates along u and v span; (to - ts) g
    # is bilinear, so its extremes over the rectangle of (to, g) are at its corners
    u_center = (cx - ax) * frame[12] + (cy - ay) * frame[13] + (cz - az) * frame[14]
    u_extent = abs(frame[21]) * hx + abs(frame[22]) * hy + abs(frame[23]) * hz
    v_center = (cx - ax) * frame[15] + (cy - ay) * frame[16] + (cz - az) * frame[17]
    v_extent = abs(frame[24]) * hx + abs(frame[25]) * hy + abs(frame[26]) * hz
    u_near, v_near = max(0.0, abs(u_center) - u_extent), max(0.0, abs(v_center) - v_extent)
    u_far, v_far = abs(u_center) + u_extent, abs(v_center) + v_extent
    g_hi = ds / (ds + np.sqrt(u_near * u_near + v_near * v_near))
    g_lo = ds / (ds + np.sqrt(u_far * u_far + v_far * v_far))
    a, b = to_lo - ts, to_hi - ts
    t_lo = ts + min(min(a * g_lo, a * g_hi), min(b * g_lo, b * g_hi))
    t_hi = ts + max(max(a * g_lo, a * g_hi), max(b * g_lo, b * g_hi))
    if t_hi <= tol - margin or t_lo >= length - tol + margin:
        return True
    if frame[31] == 0.0 or before < 0 and after < 0:
        return False
    return _bounces_off_face(frame, after >= 0, max(t_lo, 0.0), min(t_hi, length), box_x, box_y, box_z, hx, hy, hz,
                             tol + margin + 1e-9 * (abs(frame[34]) + abs(frame[35]) + abs(frame[36])
                                                    + abs(frame[37]) + abs(frame[38]) + abs(frame[39])))


@_compile(inline="always")
def _bounds_of_bounce(near, far, q_lo, q_hi, r_lo, r_hi):
    """Bounds of one coordinate of (1 - u) q + u r over q in [q_lo, q_hi], r in [r_lo, r_hi] and u in
    [near, far] (within [0, 1]): for each u the weights are not negative, so the extremes are at the
    ends of q and r, and the expression is linear in u."""
    return (min((1.0 - near) * q_lo + near * r_lo, (1.0 - far) * q_lo + far * r_lo),
            max((1.0 - near) * q_hi + near * r_hi, (1.0 - far) * q_hi + far * r_hi))


@_compile(inline="always")
def _bounces_off_face(frame, mirrored, t_lo, t_hi, cx, cy, cz, hx, hy, hz, slack):
    """True when, for every receiver in the box of centre c and half-sizes h, the reflection of the
    candidate of ``frame`` falls outside the face's box widened by ``slack``, whatever the
    diffraction point Q = a + t e with t in [t_lo, t_hi] (the box's bounds of Keller's point).

    With a and b the distances from the face's plane of the two ends of the straight leg that crosses
    it (both on the edge's side: Q and the receiver (D-R, the leg Q -> the receiver's image), or Q and
    the transmitter (R-D, the leg from its image)), the crossing is (1 - u) Q_p + u P_p with Q_p and
    P_p their projections on the plane and u = a / (a + b) for D-R, b / (a + b) for R-D: bounded by
    the ends of each term's range. ``mirrored``: D-R."""
    ax, ay, az, ex, ey, ez = frame[0], frame[1], frame[2], frame[3], frame[4], frame[5]
    nx, ny, nz, plane, side = frame[27], frame[28], frame[29], frame[30], frame[31]
    if t_lo > t_hi:
        return True
    # Q's projections at the ends of its range, and its distances from the plane there
    q0x, q0y, q0z = ax + t_lo * ex, ay + t_lo * ey, az + t_lo * ez
    q1x, q1y, q1z = ax + t_hi * ex, ay + t_hi * ey, az + t_hi * ez
    d0 = nx * q0x + ny * q0y + nz * q0z - plane
    d1 = nx * q1x + ny * q1y + nz * q1z - plane
    q0x, q0y, q0z = q0x - d0 * nx, q0y - d0 * ny, q0z - d0 * nz
    q1x, q1y, q1z = q1x - d1 * nx, q1y - d1 * ny, q1z - d1 * nz
    # (not negative: the whole edge is on the face's ``side``, so only rounding could make them so;
    # and a receiver behind the plane is rejected anyway), so that 0 <= u_near <= u_far <= 1
    a_near, a_far = max(min(side * d0, side * d1), 0.0), max(side * d0, side * d1, 0.0)
    if mirrored:  # the receivers' box: its distance from the plane and its projection's bounds
        distance = nx * cx + ny * cy + nz * cz - plane
        extent = abs(nx) * hx + abs(ny) * hy + abs(nz) * hz
        b_near, b_far = max(side * distance - extent, 0.0), max(side * distance + extent, 0.0)
        px, py, pz = cx - distance * nx, cy - distance * ny, cz - distance * nz
        # p - (n . p) n: row i of (I - n n^T) times the half-sizes, in absolute value
        wx = abs(1.0 - nx * nx) * hx + abs(nx * ny) * hy + abs(nx * nz) * hz
        wy = abs(ny * nx) * hx + abs(1.0 - ny * ny) * hy + abs(ny * nz) * hz
        wz = abs(nz * nx) * hx + abs(nz * ny) * hy + abs(1.0 - nz * nz) * hz
        if a_near + b_far <= 0.0 or a_far + b_near <= 0.0:
            return False
        u_near, u_far = a_near / (a_near + b_far), a_far / (a_far + b_near)
    else:  # the transmitter's image, one point
        sx, sy, sz = frame[7], frame[8], frame[9]
        distance = nx * sx + ny * sy + nz * sz - plane
        b = abs(distance)
        px, py, pz = sx - distance * nx, sy - distance * ny, sz - distance * nz
        wx, wy, wz = 0.0, 0.0, 0.0
        if b + a_near <= 0.0:
            return False
        u_near, u_far = a_near / (a_near + b), a_far / (a_far + b)  # the weight of the image's projection
    fx_lo, fx_hi = _bounds_of_bounce(u_near, u_far, min(q0x, q1x), max(q0x, q1x), px - wx, px + wx)
    fy_lo, fy_hi = _bounds_of_bounce(u_near, u_far, min(q0y, q1y), max(q0y, q1y), py - wy, py + wy)
    fz_lo, fz_hi = _bounds_of_bounce(u_near, u_far, min(q0z, q1z), max(q0z, q1z), pz - wz, pz + wz)
    return (fx_hi < frame[34] - slack or fy_hi < frame[35] - slack or fz_hi < frame[36] - slack
            or fx_lo > frame[37] + slack or fy_lo > frame[38] + slack or fz_lo > frame[39] + slack)


#: How many of a candidate's leaves with paths the count pass keeps, so that the fill pass visits
#: them alone (a candidate with more walks the tree again).
LEAVES_KEPT = 4


@_compile(inline="always")
def _leaf_paths(frame, w, before, after, node, tree, by_leaf, rx, normal_0, normal_n, normal, offset, lo, hi,
                tri_offsets, tri_data, tol, points, maybe, out_rx, out_points, position):
    """How many receivers of leaf ``node`` the candidate of ``frame`` reaches, written from
    ``position`` into ``out_rx``/``out_points`` when ``out_rx`` has room: the leaf's vector
    pre-test, then the full test of those that pass."""
    order, _, _, first, end, _, _ = tree
    _leaf_may_reach(frame, before, after, by_leaf, first[node], end[node], tol, maybe)
    count = 0
    for i in range(first[node], end[node]):
        if not maybe[i - first[node]]:
            continue
        r = order[i]
        if _diffraction_point(frame, r, w, before, after, rx, normal_0, normal_n, normal, offset, lo, hi, tri_offsets,
                              tri_data, tol, points):
            if len(out_rx) > 0:
                out_rx[position + count] = r
                out_points[position + count] = points
            count += 1
    return count


@_compile(inline="always")
def _diffracted_of(s, pair_wedge, pair_before, pair_after, sources, rx, origin, direction, length, tx_distance, normal_0,
                   normal_n, normal, offset, lo, hi, tri_offsets, tri_data, tol, tree, by_leaf, frame, points, stack,
                   maybe, kept, out_rx, out_points, position):
    """The receivers candidate ``s`` reaches, through the receiver tree: boxes where it can have no
    path (:func:`_box_has_no_path`) are skipped whole. Writes them from ``position`` into
    ``out_rx``/``out_points`` when ``out_rx`` has room (the fill pass); returns how many there
    are. The count pass (``kept`` of :data:`LEAVES_KEPT` + 1 entries) keeps in ``kept`` the leaves
    where it found paths, in the order visited, and their number at the end
    (:data:`LEAVES_KEPT` + 1 when there were more). ``tree``: the arrays of the
    :class:`~raytrace.specular.ReceiverTree` as one tuple (a call of more than 30 arguments would
    not compile inline); ``frame``, ``points`` and ``stack``: room for :func:`_candidate_frame`, the
    points of a path and the nodes to visit."""
    _, box_lo, box_hi, _, _, left, right = tree
    w, before, after = pair_wedge[s], pair_before[s], pair_after[s]
    _candidate_frame(s, pair_wedge, pair_before, pair_after, sources, origin, direction, length, tx_distance, normal_0,
                     normal_n, normal, offset, lo, hi, frame)
    if frame[11] <= tol:  # the source on the edge line: no diffraction point
        return 0
    if tx_distance[s] * frame[31] < 0:  # R-D: the transmitter behind the face, seen from the edge
        return 0
    count = 0
    leaves = 0
    top = 1
    stack[0] = 0
    while top > 0:  # each node is pushed at most once: at most (number of nodes) rounds
        top -= 1
        node = stack[top]
        if _box_has_no_path(frame, w, before, after, normal_0, normal_n, tol, box_lo[node], box_hi[node]):
            continue
        if left[node] < 0:
            found = _leaf_paths(frame, w, before, after, node, tree, by_leaf, rx, normal_0, normal_n, normal, offset,
                                lo, hi, tri_offsets, tri_data, tol, points, maybe, out_rx, out_points, position + count)
            if found > 0 and len(kept) > 0:
                if leaves < LEAVES_KEPT:
                    kept[leaves] = node
                leaves = min(leaves + 1, LEAVES_KEPT + 1)
            count += found
        else:
            stack[top] = right[node]
            stack[top + 1] = left[node]
            top += 2
    if len(kept) > 0:
        kept[LEAVES_KEPT] = leaves
    return count


@_compile(parallel=True, error_model="numpy")
def _count_diffracted(pair_wedge, pair_before, pair_after, sources, rx, by_leaf, origin, direction, length, tx_distance,
                      normal_0, normal_n, normal, offset, lo, hi, tri_offsets, tri_data, tol, k, kept, order, box_lo,
                      box_hi, first, end, left, right):
    m = pair_wedge.shape[0]
    counts = np.zeros(m, dtype=np.int64)
    no_rx = np.zeros(0, dtype=np.int64)
    no_points = np.zeros((0, k, 3))
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        frame, points, stack = np.empty(_FRAME_SIZE), np.empty((k, 3)), np.empty(len(first) + 1, dtype=np.int64)
        maybe = np.empty(max(end - first), dtype=np.uint8)
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            counts[s] = _diffracted_of(s, pair_wedge, pair_before, pair_after, sources, rx, origin, direction, length,
                                       tx_distance, normal_0, normal_n, normal, offset, lo, hi, tri_offsets, tri_data,
                                       tol, (order, box_lo, box_hi, first, end, left, right), by_leaf, frame, points,
                                       stack, maybe, kept[s], no_rx, no_points, 0)
    return counts


@_compile(parallel=True, error_model="numpy")
def _fill_diffracted(pair_wedge, pair_before, pair_after, sources, rx, by_leaf, origin, direction, length, tx_distance,
                     normal_0, normal_n, normal, offset, lo, hi, tri_offsets, tri_data, tol, k, kept, order, box_lo,
                     box_hi, first, end, left, right, starts, counts, out_rx, out_points):
    """The count pass's paths written out: a candidate's kept leaves (see :func:`_diffracted_of`)
    visited alone, in their order, the same tests giving the same paths; the tree walked again
    for a candidate with more leaves than :data:`LEAVES_KEPT`."""
    m = pair_wedge.shape[0]
    tree = (order, box_lo, box_hi, first, end, left, right)
    no_kept = np.zeros(0, dtype=np.int64)
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        frame, points, stack = np.empty(_FRAME_SIZE), np.empty((k, 3)), np.empty(len(first) + 1, dtype=np.int64)
        maybe = np.empty(max(end - first), dtype=np.uint8)
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            if counts[s] == 0:
                continue
            leaves = kept[s, LEAVES_KEPT]
            if leaves > LEAVES_KEPT:
                _diffracted_of(s, pair_wedge, pair_before, pair_after, sources, rx, origin, direction, length, tx_distance,
                               normal_0, normal_n, normal, offset, lo, hi, tri_offsets, tri_data, tol, tree, by_leaf,
                               frame, points, stack, maybe, no_kept, out_rx, out_points, starts[s])
                continue
            _candidate_frame(s, pair_wedge, pair_before, pair_after, sources, origin, direction, length, tx_distance,
                             normal_0, normal_n, normal, offset, lo, hi, frame)
            position = starts[s]
            for j in range(leaves):
                position += _leaf_paths(frame, pair_wedge[s], pair_before[s], pair_after[s], kept[s, j], tree, by_leaf,
                                        rx, normal_0, normal_n, normal, offset, lo, hi, tri_offsets, tri_data, tol,
                                        points, maybe, out_rx, out_points, position)


KINDS = ("D", "R-D", "D-R")


def diffraction_points(faces: PlanarFaces, wedges: Wedges, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray, kind: str,
                       wedge: np.ndarray, face: np.ndarray, tolerance_m: float, tree: ReceiverTree | None = None):
    """Exact diffracted paths of ``kind`` (one of :data:`KINDS`) of candidates (``wedge`` (m,) and,
    for R-D and D-R, the planar ``face`` (m,) reflected on before or after it) from one
    transmitter to every receiver.

    Returns (candidate index (p,), receiver index (p,), interaction points (p, k, 3) [m]: Q, or the
    reflection point and Q in path order), ordered by candidate, then receiver; obstruction is not
    checked here. ``tree``: :func:`~raytrace.specular.receiver_tree` of ``rx_xyz_m`` (built when None).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown diffracted path kind {kind!r}; known: {', '.join(KINDS)}")
    wedge = np.ascontiguousarray(wedge, dtype=np.int64)
    none = np.full(len(wedge), -1, dtype=np.int64)
    face = none if kind == "D" else np.ascontiguousarray(face, dtype=np.int64)
    before, after = (face, none) if kind == "R-D" else (none, face) if kind == "D-R" else (none, none)
    k = 1 if kind == "D" else 2
    m = len(wedge)
    if m == 0 or len(rx_xyz_m) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, k, 3))
    tx = np.asarray(tx_xyz_m, dtype=float)
    sources = np.tile(tx, (m, 1))
    tx_distance = np.zeros(m)  # R-D: the transmitter's signed distance to the face before the edge
    mirrored = before >= 0
    if mirrored.any():  # the transmitter's image in that face
        n = faces.normal[before[mirrored]]
        tx_distance[mirrored] = n @ tx - faces.offset_m[before[mirrored]]
        sources[mirrored] = tx - 2.0 * tx_distance[mirrored, None] * n
    rx = np.ascontiguousarray(rx_xyz_m, dtype=float)
    tree = receiver_tree(rx) if tree is None else tree
    by_leaf = receivers_by_leaf(rx, tree)
    kept = np.empty((m, LEAVES_KEPT + 1), dtype=np.int64)  # the count pass's leaves with paths (see _diffracted_of)
    args = (wedge, before, after, sources, rx, by_leaf, wedges.origin_m, wedges.direction, wedges.length_m, tx_distance,
            wedges.normal_0, wedges.normal_n, faces.normal, faces.offset_m, faces.lo_m, faces.hi_m, faces.tri_offsets,
            faces.tri_data, float(tolerance_m), k, kept, *tree)
    return count_then_fill(_count_diffracted, _fill_diffracted, args, m, k)


def warm_up() -> None:
    """Compile the diffraction kernels now (numba caches them beside this file)."""
    import trimesh

    from maps.city import city_from_parts

    from .edges import city_wedges
    from .faces import planar_faces

    city = city_from_parts([(trimesh.creation.box([2.0, 2.0, 2.0]), "concrete", 0)], [2.0])
    faces = planar_faces(city)
    wedges = city_wedges(city, faces)
    one = np.zeros(1, dtype=np.int64)
    diffraction_points(faces, wedges, np.array([5.0, 0.3, 0.2]), np.array([[-5.0, -0.2, 0.1]]), "D-R", one, one, 1e-6)
    keller_cone_directions(wedges, one, np.array([[0.6, 0.0, 0.8]]), CONE_RAYS)
    cone_first_faces(city, wedges, wedges.sample_m[:1], one, np.array([[0.6, 0.0, 0.8]]), np.zeros(1), CONE_RAYS)

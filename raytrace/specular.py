"""Specular paths by the exact image method, with candidate face sequences from ray shooting.

For one transmitter:

1. **Candidates.** Every reflecting planar face is a depth-1 candidate (exhaustive). Deeper
   sequences come from shooting ``rays_per_tx`` rays on a Fibonacci sphere and bouncing them
   specularly (trimesh ray queries, Embree when installed); every distinct sequence of planar faces
   a ray hits, up to ``max_reflections``, is a candidate (as Sionna RT's PathSolver and InSite's
   X3D do). A sequence is tested against every receiver, so a candidate found by one ray serves
   all receivers its faces can connect.
2. **Exact refinement** (compiled with numba, both cores): mirror the transmitter in the planes
   of the sequence, walk back from the receiver to each image, and keep the path only if every
   bounce point lies inside its face (the union of the face's triangles) and strictly between the
   points it joins.
3. **Visibility**: every segment of every surviving path is checked for obstruction (ray queries).
4. **Field**: the transmitter antenna's field vector (pattern and polarisation) is carried through
   each bounce, split into its TE and TM parts in the plane of incidence and multiplied by the
   face material's coefficients (half-space Fresnel, or the ITU-R P.2040 slab when the material
   has a thickness), and projected on the receiver antenna's field vector. Amplitude
   a = (E . F_rx) lambda / (4 pi L) e^{-j k L} for a path of length L.

Convention: s = d_in x n / |d_in x n| (TE), p = s x d (TM) before and after the bounce, so the
TM coefficient r_TM = (eta cos t - sqrt(eta - sin^2 t)) / (eta cos t + ...) applies as it stands;
at grazing incidence both tend to -1 (the two-ray model's deep fades).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

from infra.jit import compile_kernel
from maps.city import City

from .antennas import Antenna, spherical_angles
from .faces import PlanarFaces, first_triangle, inside_face
from .physics import SPEED_OF_LIGHT_MPS, wavelength_m
from .rays import (
    embree_first,
    embree_scene,
    first_faces,
    first_hits,
    front_hits,
    occluded_segments,
    unit_xyz,
)
from .receivers import (
    KERNEL_BLOCK,
    ReceiverLattice,
    ReceiverTree,
    count_then_fill,
    count_then_fill_parts,
    receiver_tree,
    receivers_by_leaf,
)
from .reflection import face_coefficients, lossy_wedge

_compile = compile_kernel


@functools.lru_cache(maxsize=4)
def fibonacci_directions(num: int) -> np.ndarray:
    """(num, 3) unit vectors spread evenly over the sphere (Fibonacci lattice); read-only, cached
    (every transmitter shoots the same directions)."""
    directions = _fibonacci(num)
    directions.flags.writeable = False
    return directions


def unique_rows(rows: np.ndarray, base: int) -> np.ndarray:
    """``np.unique(rows, axis=0)`` of non-negative ints below ``base``, through one int64 key per
    row (the same rows in the same lexicographic order, several times faster)."""
    m, k = rows.shape
    if k == 0 or m == 0 or base ** k >= 2 ** 62:
        return np.unique(rows, axis=0)
    key = np.zeros(m, dtype=np.int64)
    for j in range(k):
        key = key * base + rows[:, j]
    key = np.unique(key)
    out = np.empty((len(key), k), dtype=np.int64)
    for j in range(k - 1, -1, -1):
        key, out[:, j] = np.divmod(key, base)
    return out


def _fibonacci(num: int) -> np.ndarray:
    i = np.arange(num) + 0.5
    z = 1.0 - 2.0 * i / num
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


@_compile()
def _bounce(tri, origins, directions, last, face_normals, first_vertex, group_of_triangle, reflective, normal,
            tolerance):
    """One bounce of the candidate rays, from the triangles ``tri`` (n,) Embree found first (-1: none):
    the rays that hit a reflecting planar face, not within 1e-5 of parallel to its triangle (as
    trimesh drops them), and not the face ``last[i]`` the ray left; their (ray index (m,), face (m,),
    next origins (m, 3), next directions (m, 3)): the hit point (the ray's crossing of the
    triangle's plane), ``tolerance`` along the mirrored direction."""
    ray, hit = front_hits(tri, directions, face_normals)
    keep = np.empty(len(ray), dtype=np.int64)
    group = np.empty(len(ray), dtype=np.int64)
    m = 0
    for j in range(len(ray)):
        i, g = ray[j], group_of_triangle[hit[j]]
        if g < 0 or not reflective[g] or g == last[i]:
            continue
        keep[m], group[m] = i, g
        m += 1
    next_origins = np.empty((m, 3))
    next_directions = np.empty((m, 3))
    for k in range(m):
        i, g = keep[k], group[k]
        t = tri[i]
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        ux, uy, uz = unit_xyz(dx, dy, dz)
        fx, fy, fz = face_normals[t, 0], face_normals[t, 1], face_normals[t, 2]
        along = ux * fx + uy * fy + uz * fz
        distance = ((first_vertex[t, 0] - ox) * fx + (first_vertex[t, 1] - oy) * fy
                    + (first_vertex[t, 2] - oz) * fz) / along
        nx, ny, nz = normal[g, 0], normal[g, 1], normal[g, 2]
        twice = 2.0 * (dx * nx + dy * ny + dz * nz)
        rx, ry, rz = dx - twice * nx, dy - twice * ny, dz - twice * nz
        next_directions[k, 0], next_directions[k, 1], next_directions[k, 2] = rx, ry, rz
        next_origins[k, 0] = ux * distance + ox + tolerance * rx
        next_origins[k, 1] = uy * distance + oy + tolerance * ry
        next_origins[k, 2] = uz * distance + oz + tolerance * rz
    return keep[:m], group[:m], next_origins, next_directions


def _shoot_embree(city: City, wrap, faces: PlanarFaces, reflective: np.ndarray, origins: np.ndarray,
                  directions: np.ndarray, last: np.ndarray, tolerance_m: float):
    """One bounce of the candidate rays on Embree (:func:`_bounce`): (ray index (m,), face (m,),
    next origins (m, 3), next directions (m, 3)) of the rays that hit a reflecting planar face
    other than ``last[i]``, the one they left. The rays Embree is asked are trimesh's to the bit."""
    origins, directions, tri = embree_first(wrap, origins, directions)
    return _bounce(tri, origins, directions, last, city.mesh.face_normals, city.mesh.triangles[:, 0],
                   faces.group_of_triangle, reflective, faces.normal, tolerance_m)


def _shoot_trimesh(city: City, wrap, faces: PlanarFaces, reflective: np.ndarray, origins: np.ndarray,
                   directions: np.ndarray, last: np.ndarray, tolerance_m: float):
    """:func:`_shoot_embree` through trimesh's ray queries (no Embree), in numpy."""
    ray, tri, location = first_hits(city, origins, directions)
    group = faces.group_of_triangle[tri]
    keep = group >= 0
    keep[keep] = reflective[group[keep]]
    keep &= group != last[ray]
    ray, group, location = ray[keep], group[keep], location[keep]
    d = directions[ray]
    n = faces.normal[group]
    directions = d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n
    return ray, group, location + tolerance_m * directions, directions


def candidate_sequences(city: City, faces: PlanarFaces, tx_xyz_m: np.ndarray, max_depth: int, num_rays: int,
                        reflective: np.ndarray, tolerance_m: float) -> list[np.ndarray]:
    """Candidate sequences of planar faces for one transmitter, one (m_k, k) int array per depth k.

    Depth 1 is every reflecting face; deeper ones are the distinct face sequences of rays shot
    from the transmitter and bounced specularly (a sequence never repeats a face twice in a row).
    """
    if max_depth < 1 or faces.num_faces == 0:
        return []
    out = [np.flatnonzero(reflective).reshape(-1, 1)]
    if max_depth == 1:
        return out
    directions = fibonacci_directions(num_rays)
    origins = np.broadcast_to(np.asarray(tx_xyz_m, dtype=float), directions.shape)
    wrap = embree_scene(city)
    bounce = _shoot_embree if wrap is not None else _shoot_trimesh
    sequences = np.zeros((num_rays, 0), dtype=np.int64)
    last = np.full(num_rays, -1, dtype=np.int64)  # the face each ray left (none at the transmitter)
    for depth in range(1, max_depth + 1):
        ray, group, origins, directions = bounce(city, wrap, faces, reflective, origins, directions, last,
                                                 tolerance_m)
        sequences = np.column_stack([sequences[ray], group])
        if depth > 1:
            out.append(unique_rows(sequences, faces.num_faces))
        if len(ray) == 0:
            break
        last = group
    while len(out) < max_depth:
        out.append(np.zeros((0, len(out) + 1), dtype=np.int64))
    return out


def mirror_images(faces: PlanarFaces, tx_xyz_m: np.ndarray, sequences: np.ndarray) -> np.ndarray:
    """(m, k, 3): the transmitter mirrored successively in the planes of each sequence (m, k)."""
    m, k = sequences.shape
    images = np.empty((m, k, 3))
    point = np.broadcast_to(np.asarray(tx_xyz_m, dtype=float), (m, 3))
    for j in range(k):
        n = faces.normal[sequences[:, j]]
        distance = np.einsum("ij,ij->i", n, point) - faces.offset_m[sequences[:, j]]
        point = point - 2.0 * distance[:, None] * n
        images[:, j] = point
    return images


@_compile(inline="always")
def _walk_back(s, r, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol, points):
    """Bounce points of sequence ``s`` to receiver ``r`` into ``points`` (k, 3); False if invalid."""
    k = sequences.shape[1]
    qx, qy, qz = rx[r, 0], rx[r, 1], rx[r, 2]
    for jj in range(k):
        j = k - 1 - jj
        g = sequences[s, j]
        nx, ny, nz = normal[g, 0], normal[g, 1], normal[g, 2]
        ix, iy, iz = images[s, j, 0], images[s, j, 1], images[s, j, 2]
        dx, dy, dz = qx - ix, qy - iy, qz - iz
        denominator = nx * dx + ny * dy + nz * dz
        if abs(denominator) < 1e-12:
            return False
        t = (offset[g] - (nx * ix + ny * iy + nz * iz)) / denominator
        if t <= 1e-9 or t >= 1.0 - 1e-9:
            return False
        px, py, pz = ix + t * dx, iy + t * dy, iz + t * dz
        if not inside_face(px, py, pz, g, lo, hi, tri_offsets, tri_data, tol):
            return False
        points[j, 0], points[j, 1], points[j, 2] = px, py, pz
        qx, qy, qz = px, py, pz
    return True


@_compile(inline="always")
def _box_misses(ix, iy, iz, nx, ny, nz, offset, glo, ghi, tol, blo, bhi):
    """True when no receiver in the box [blo, bhi] can see the image (ix, iy, iz) through face g's
    box [glo, ghi] (+- tol) in its plane (n . p = offset): the box lies wholly on the image's side
    of the plane, or wholly beyond it with the central projection of its corners from the image
    onto the plane (which bounds that of every point of the box) clear of the face's box. False
    whenever in doubt (the box straddles the plane): its receivers are then tested one by one."""
    s_image = nx * ix + ny * iy + nz * iz - offset
    if abs(s_image) < 1e-9:
        return False
    # the signed distances of the box's corners lie in s_center +- extent
    s_center = (nx * (blo[0] + bhi[0]) + ny * (blo[1] + bhi[1]) + nz * (blo[2] + bhi[2])) / 2 - offset
    extent = (abs(nx) * (bhi[0] - blo[0]) + abs(ny) * (bhi[1] - blo[1]) + abs(nz) * (bhi[2] - blo[2])) / 2
    if s_image > 0:
        if s_center - extent > 1e-9:
            return True  # the box on the image's side: no segment from the image to it crosses the plane
        if s_center + extent > -1e-9:
            return False  # the box straddles the plane
    else:
        if s_center + extent < -1e-9:
            return True
        if s_center - extent < 1e-9:
            return False
    lx, ly, lz = np.inf, np.inf, np.inf
    ux, uy, uz = -np.inf, -np.inf, -np.inf
    corners = 8 if bhi[2] > blo[2] else 4  # a flat box (a grid at one height) has four
    for corner in range(corners):
        cx = bhi[0] if corner & 1 else blo[0]
        cy = bhi[1] if corner & 2 else blo[1]
        cz = bhi[2] if corner & 4 else blo[2]
        s_corner = nx * cx + ny * cy + nz * cz - offset
        t = s_image / (s_image - s_corner)
        px, py, pz = ix + t * (cx - ix), iy + t * (cy - iy), iz + t * (cz - iz)
        lx, ly, lz = min(lx, px), min(ly, py), min(lz, pz)
        ux, uy, uz = max(ux, px), max(uy, py), max(uz, pz)
    margin = tol + 1e-6
    return (ux < glo[0] - margin or lx > ghi[0] + margin or uy < glo[1] - margin or ly > ghi[1] + margin
            or uz < glo[2] - margin or lz > ghi[2] + margin)


@_compile(inline="always", error_model="numpy")
def _leaf_may_meet(ix, iy, iz, nx, ny, nz, offset, glo, ghi, tol, by_leaf, first, end, maybe):
    """``maybe[i - first]`` (1 or 0) for the receivers ``first`` to ``end`` of the tree's order (their
    coordinates ``by_leaf`` (3, n) in that order): whether the segment from the image (ix, iy, iz)
    to the receiver crosses the plane of the last face (normal n, ``offset``) strictly between its
    ends and inside the face's box [glo, ghi] +- ``tol``: the first tests of :func:`_walk_back`,
    the same expressions, without branches, so that they run as vector instructions (numpy's
    error model: a division by zero gives inf or nan, which these tests reject); only the
    receivers that pass are tested in full."""
    xs, ys, zs = by_leaf[0, first:end], by_leaf[1, first:end], by_leaf[2, first:end]
    plane = offset - (nx * ix + ny * iy + nz * iz)
    lx, ly, lz, hx, hy, hz = glo[0] - tol, glo[1] - tol, glo[2] - tol, ghi[0] + tol, ghi[1] + tol, ghi[2] + tol
    for i in range(end - first):
        dx, dy, dz = xs[i] - ix, ys[i] - iy, zs[i] - iz
        denominator = nx * dx + ny * dy + nz * dz
        t = plane / denominator
        px, py, pz = ix + t * dx, iy + t * dy, iz + t * dz
        maybe[i] = np.uint8((abs(denominator) >= 1e-12) & (t > 1e-9) & (t < 1.0 - 1e-9)
                            & (px >= lx) & (px <= hx) & (py >= ly) & (py <= hy) & (pz >= lz) & (pz <= hz))


@_compile(inline="always")
def _paths_of(s, images, sequences, rx, by_leaf, normal, offset, lo, hi, tri_offsets, tri_data, tol, order, box_lo,
              box_hi, first, end, left, right, points, stack, maybe, out_rx, out_points, position):
    """The receivers sequence ``s`` reaches, through the receiver tree: boxes whose receivers
    cannot meet the last face of the sequence (:func:`_box_misses`) are skipped whole. Writes
    them from ``position`` into ``out_rx``/``out_points`` when ``out_rx`` has room (the fill
    pass); returns how many there are."""
    k = sequences.shape[1]
    g = sequences[s, k - 1]
    nx, ny, nz = normal[g, 0], normal[g, 1], normal[g, 2]
    ix, iy, iz = images[s, k - 1, 0], images[s, k - 1, 1], images[s, k - 1, 2]
    count = 0
    top = 1
    stack[0] = 0
    while top > 0:  # each node is pushed at most once: at most (number of nodes) rounds
        top -= 1
        node = stack[top]
        if _box_misses(ix, iy, iz, nx, ny, nz, offset[g], lo[g], hi[g], tol, box_lo[node], box_hi[node]):
            continue
        if left[node] < 0:
            _leaf_may_meet(ix, iy, iz, nx, ny, nz, offset[g], lo[g], hi[g], tol, by_leaf, first[node], end[node], maybe)
            for i in range(first[node], end[node]):
                if not maybe[i - first[node]]:
                    continue
                r = order[i]
                if _walk_back(s, r, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol,
                              points):
                    if len(out_rx) > 0:
                        out_rx[position + count] = r
                        out_points[position + count] = points
                    count += 1
        else:
            stack[top] = right[node]
            stack[top + 1] = left[node]
            top += 2
    return count


@_compile(parallel=True, error_model="numpy")
def _count_paths(images, sequences, rx, by_leaf, normal, offset, lo, hi, tri_offsets, tri_data, tol, order, box_lo,
                 box_hi, first, end, left, right):
    m, k = sequences.shape
    counts = np.zeros(m, dtype=np.int64)
    no_rx = np.zeros(0, dtype=np.int64)
    no_points = np.zeros((0, k, 3))
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        points, stack = np.empty((k, 3)), np.empty(len(first) + 1, dtype=np.int64)
        maybe = np.empty(max(end - first), dtype=np.uint8)
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            counts[s] = _paths_of(s, images, sequences, rx, by_leaf, normal, offset, lo, hi, tri_offsets, tri_data,
                                  tol, order, box_lo, box_hi, first, end, left, right, points, stack, maybe, no_rx,
                                  no_points, 0)
    return counts


@_compile(parallel=True, error_model="numpy")
def _fill_paths(images, sequences, rx, by_leaf, normal, offset, lo, hi, tri_offsets, tri_data, tol, order, box_lo,
                box_hi, first, end, left, right, starts, counts, out_rx, out_points):
    m, k = sequences.shape
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        points, stack = np.empty((k, 3)), np.empty(len(first) + 1, dtype=np.int64)
        maybe = np.empty(max(end - first), dtype=np.uint8)
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            if counts[s] > 0:
                _paths_of(s, images, sequences, rx, by_leaf, normal, offset, lo, hi, tri_offsets, tri_data, tol, order,
                          box_lo, box_hi, first, end, left, right, points, stack, maybe, out_rx, out_points, starts[s])


@_compile(inline="always")
def _mean_plane_triangle(g, t, normal, offset, tri_data, corners):
    """Triangle ``t`` of face ``g`` moved along its own normal onto the face's mean plane, into
    ``corners`` (3, 3): the points of that plane whose barycentric test against ``t`` passes
    (:func:`raytrace.faces.inside_face` projects onto the triangle's own plane). False when the
    triangle is degenerate or stands across the mean plane."""
    row = tri_data[t]
    ax, ay, az = row[3], row[4], row[5]
    bx, by, bz = row[6], row[7], row[8]
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    norm = np.sqrt(cx * cx + cy * cy + cz * cz)
    if norm < 1e-12:
        return False
    cx, cy, cz = cx / norm, cy / norm, cz / norm
    nx, ny, nz = normal[g, 0], normal[g, 1], normal[g, 2]
    along = nx * cx + ny * cy + nz * cz
    if abs(along) < 1e-6:
        return False
    for v in range(3):
        px, py, pz = row[0], row[1], row[2]
        if v == 1:
            px, py, pz = px + ax, py + ay, pz + az
        elif v == 2:
            px, py, pz = px + bx, py + by, pz + bz
        shift = (offset[g] - (nx * px + ny * py + nz * pz)) / along
        corners[v, 0], corners[v, 1], corners[v, 2] = px + shift * cx, py + shift * cy, pz + shift * cz
    return True


@_compile(inline="always")
def _near_cut(corners, n, iz, rise, nearest, distance_max):
    """The fraction w_min of the way from the last image to a layer's plane (``rise`` above the
    image) below which no point of the convex polygon ``corners`` (n, 3) projects onto a lattice point: 0 when
    the lowest w of its corners is positive (nothing to cut); else ``nearest`` (the triangle's
    x-y distance from the image) over ``distance_max`` (the farthest lattice point's), since a point
    seen at w projects |P - I|_xy / w away. -1 when the triangle projects onto no point of the
    plane (all of it at w <= 0 or w >= 1); -2 when it cannot be cut (it reaches w = 0 right above
    or below the image)."""
    w_lo, w_hi = np.inf, -np.inf
    for v in range(n):
        w = (corners[v, 2] - iz) / rise
        w_lo, w_hi = min(w_lo, w), max(w_hi, w)
    if w_hi <= 0.0 or w_lo >= 1.0:
        return -1.0
    if w_lo > 0.0:
        return 0.0  # nothing to cut
    if nearest <= 1e-9 * distance_max:
        return -2.0
    cut = nearest / distance_max
    return -1.0 if cut >= 1.0 else cut


@_compile(inline="always")
def _lattice_distance(ix, iy, origin_step, rows, columns):
    """The x-y distance from (ix, iy) to the farthest corner of the lattice widened by one cell."""
    x0, dx, y0, dy = origin_step[0], origin_step[1], origin_step[2], origin_step[3]
    far_x = max(abs(ix - (x0 - dx)), abs(ix - (x0 + columns * dx)))
    far_y = max(abs(iy - (y0 - dy)), abs(iy - (y0 + rows * dy)))
    return np.sqrt(far_x * far_x + far_y * far_y)


@_compile(inline="always")
def _lattice_eligible(s, images, sequences, normal, offset, tri_offsets, tri_data, origin_step, lattice_z, table,
                      corners):
    """Whether sequence ``s`` can be traced on the lattice (:func:`_lattice_paths_of`): no layer at
    the last image's height, and every triangle of the last face on its mean plane and, in every
    layer, cut off where it would project without bound (:func:`_near_cut`)."""
    k = sequences.shape[1]
    g = sequences[s, k - 1]
    ix, iy, iz = images[s, k - 1, 0], images[s, k - 1, 1], images[s, k - 1, 2]
    layers, rows, columns = table.shape
    for layer in range(layers):
        if abs(lattice_z[layer] - iz) < 1e-6:
            return False
    distance_max = _lattice_distance(ix, iy, origin_step, rows, columns)
    for t in range(tri_offsets[g], tri_offsets[g + 1]):
        if not _mean_plane_triangle(g, t, normal, offset, tri_data, corners):
            return False
        nearest = _distance_in_plane(ix, iy, iz, corners, 3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
        for layer in range(layers):
            if _near_cut(corners, 3, iz, lattice_z[layer] - iz, nearest, distance_max) == -2.0:
                return False
    return True


@_compile(inline="always")
def _distance_in_plane(px, py, pz, polygon, n, ux, uy, uz, vx, vy, vz):
    """Distance from the point to the convex ``polygon`` (n, 3), both seen along the normal of the
    plane of the orthonormal (u, v) (0 inside)."""
    x, y = px * ux + py * uy + pz * uz, px * vx + py * vy + pz * vz
    sign = 0.0
    inside = True
    for e in range(n):
        a, b = polygon[e], polygon[(e + 1) % n]
        ax, ay = a[0] * ux + a[1] * uy + a[2] * uz, a[0] * vx + a[1] * vy + a[2] * vz
        bx, by = b[0] * ux + b[1] * uy + b[2] * uz, b[0] * vx + b[1] * vy + b[2] * vz
        side = (bx - ax) * (y - ay) - (by - ay) * (x - ax)
        if side != 0.0:
            if sign == 0.0:
                sign = side
            elif side * sign < 0.0:
                inside = False
    if inside:
        return 0.0
    best = np.inf
    for e in range(n):
        a, b = polygon[e], polygon[(e + 1) % n]
        ax, ay = a[0] * ux + a[1] * uy + a[2] * uz, a[0] * vx + a[1] * vy + a[2] * vz
        bx, by = b[0] * ux + b[1] * uy + b[2] * uz, b[0] * vx + b[1] * vy + b[2] * vz
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        f = 0.0 if length2 <= 0.0 else min(1.0, max(0.0, ((x - ax) * ex + (y - ay) * ey) / length2))
        qx, qy = ax + f * ex - x, ay + f * ey - y
        best = min(best, np.sqrt(qx * qx + qy * qy))
    return best


@_compile(inline="always")
def _clip_halfspace(polygon, count, ax, ay, az, b, out):
    """Sutherland-Hodgman: the convex ``polygon`` (count, 3) clipped to a . X + b >= 0, into ``out``;
    returns its vertex count (<= count + 1)."""
    n = 0
    for v in range(count):
        p, q = polygon[v], polygon[(v + 1) % count]
        fp = ax * p[0] + ay * p[1] + az * p[2] + b
        fq = ax * q[0] + ay * q[1] + az * q[2] + b
        if fp >= 0.0:
            out[n, 0], out[n, 1], out[n, 2] = p[0], p[1], p[2]
            n += 1
        if (fp >= 0.0) != (fq >= 0.0) and fq != fp:
            f = fp / (fp - fq)
            out[n, 0], out[n, 1], out[n, 2] = p[0] + f * (q[0] - p[0]), p[1] + f * (q[1] - p[1]), p[2] + f * (q[2] - p[2])
            n += 1
    return n


@_compile()
def _beam_on_face(jx, jy, jz, g2, before, corners2, normal, offset, work, out):
    """The part of triangle ``corners2`` (3, 3, on face ``g2``'s mean plane) that the previous
    image (jx, jy, jz) sees through the triangle ``before`` (3, 3, on the previous face): the
    central projection of ``before`` from the image onto the plane, clipped to the triangle, into
    ``out`` (at most 9 vertices, ``work`` as large). Every bounce point on ``g2`` whose segment from
    the previous image crosses ``before`` strictly between them lies inside it. Returns its vertex
    count: 0 when there is none; -1 when it cannot be bounded (``before`` reaches the plane
    through the image parallel to the face right in front of the image): take the whole triangle."""
    nx, ny, nz = normal[g2, 0], normal[g2, 1], normal[g2, 2]
    s_image = nx * jx + ny * jy + nz * jz - offset[g2]
    if abs(s_image) < 1e-12:
        return -1
    w_lo, w_hi = np.inf, -np.inf
    for v in range(3):  # w: the fraction of the way from the image to the plane
        w = 1.0 - (nx * before[v, 0] + ny * before[v, 1] + nz * before[v, 2] - offset[g2]) / s_image
        w_lo, w_hi = min(w_lo, w), max(w_hi, w)
    if w_hi <= 0.0 or w_lo >= 1.0:
        return 0
    # an orthonormal basis of the plane
    if abs(nx) < 0.9:
        ux, uy, uz = 0.0, nz, -ny
    else:
        ux, uy, uz = -nz, 0.0, nx
    norm = np.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / norm, uy / norm, uz / norm
    vx, vy, vz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
    w_min = 0.0
    if w_lo <= 0.0:  # cut off what would project beyond the triangle
        nearest = _distance_in_plane(jx, jy, jz, before, 3, ux, uy, uz, vx, vy, vz)
        reach = 0.0
        for v in range(3):
            dx, dy, dz = corners2[v, 0] - jx, corners2[v, 1] - jy, corners2[v, 2] - jz
            du, dv = dx * ux + dy * uy + dz * uz, dx * vx + dy * vy + dz * vz
            reach = max(reach, np.sqrt(du * du + dv * dv))
        reach = reach * (1.0 + 1e-6) + 1e-6
        if nearest <= 1e-9 * reach:
            return -1
        w_min = nearest / reach
        if w_min >= 1.0:
            return 0
    sign = 1.0 if s_image > 0.0 else -1.0
    for v in range(3):
        work[v, 0], work[v, 1], work[v, 2] = before[v, 0], before[v, 1], before[v, 2]
    # keep 0 <= sign * s(X) <= |s_image| (1 - w_min), i.e. w_min <= w <= 1
    n = _clip_halfspace(work, 3, sign * nx, sign * ny, sign * nz, -sign * offset[g2], out)
    if n == 0:
        return 0
    n = _clip_halfspace(out, n, -sign * nx, -sign * ny, -sign * nz, sign * offset[g2] + abs(s_image) * (1.0 - w_min),
                        work)
    if n == 0:
        return 0
    for v in range(n):  # the central projection onto the plane
        w = 1.0 - (nx * work[v, 0] + ny * work[v, 1] + nz * work[v, 2] - offset[g2]) / s_image
        if w <= 0.0:
            return -1
        work[v, 0] = jx + (work[v, 0] - jx) / w
        work[v, 1] = jy + (work[v, 1] - jy) / w
        work[v, 2] = jz + (work[v, 2] - jz) / w
    # clipped to the triangle: inside each edge a -> b of its own winding m
    ex0, ey0, ez0 = corners2[1, 0] - corners2[0, 0], corners2[1, 1] - corners2[0, 1], corners2[1, 2] - corners2[0, 2]
    ex1, ey1, ez1 = corners2[2, 0] - corners2[0, 0], corners2[2, 1] - corners2[0, 1], corners2[2, 2] - corners2[0, 2]
    mx, my, mz = ey0 * ez1 - ez0 * ey1, ez0 * ex1 - ex0 * ez1, ex0 * ey1 - ey0 * ex1
    for e in range(3):
        a, b = corners2[e], corners2[(e + 1) % 3]
        dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        cx, cy, cz = my * dz - mz * dy, mz * dx - mx * dz, mx * dy - my * dx  # m x (b - a)
        source, target = (work, out) if e % 2 == 0 else (out, work)
        n = _clip_halfspace(source, n, cx, cy, cz, -(cx * a[0] + cy * a[1] + cz * a[2]), target)
        if n == 0:
            return 0
    for v in range(n):  # three clips: the result is in out
        work[v, 0], work[v, 1], work[v, 2] = out[v, 0], out[v, 1], out[v, 2]
    return n


@_compile()
def _lattice_paths_of(s, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol, origin_step,
                      lattice_z, table, points, corners, polygon, clipped, out_rx, out_points, position):
    """The receivers sequence ``s`` reaches, found on a :class:`raytrace.receivers.ReceiverLattice`
    (the caller checked :func:`_lattice_eligible`): for each triangle of the last face (and, with
    two faces or more, for each triangle of the face before it, through which the image before
    sees only part of the last one: :func:`_beam_on_face`) and each layer, the receivers whose
    segment from the last image can cross that part are those inside its central projection from
    the image onto the layer's plane; that region is rasterised on the lattice with a margin of
    one cell on every side, and each receiver in it is tested in full (:func:`_walk_back`, the test
    of the tree's kernel: the same paths). Parts whose projection lies farther from the image than
    any lattice point are cut off first (a point P seen at a fraction w of the way to the plane
    projects to a distance |P - I|_xy / w). A receiver is kept for the first triangle of each face
    that holds its bounce points, so once. Writes as :func:`_paths_of`; returns how many there are."""
    k = sequences.shape[1]
    g = sequences[s, k - 1]
    ix, iy, iz = images[s, k - 1, 0], images[s, k - 1, 1], images[s, k - 1, 2]
    g1 = sequences[s, k - 2] if k >= 2 else -1
    jx, jy, jz = (images[s, k - 2, 0], images[s, k - 2, 1], images[s, k - 2, 2]) if k >= 2 else (0.0, 0.0, 0.0)
    nx_, ny_, nz_ = normal[g, 0], normal[g, 1], normal[g, 2]
    plane = offset[g] - (nx_ * ix + ny_ * iy + nz_ * iz)
    layers, rows, columns = table.shape
    x0, dx, y0, dy = origin_step[0], origin_step[1], origin_step[2], origin_step[3]
    distance_max = _lattice_distance(ix, iy, origin_step, rows, columns)
    before, source, work = np.empty((3, 3)), np.empty((16, 3)), np.empty((16, 3))
    count = 0
    for t in range(tri_offsets[g], tri_offsets[g + 1]):
        _mean_plane_triangle(g, t, normal, offset, tri_data, corners)
        t1_first, t1_end = (tri_offsets[g1], tri_offsets[g1 + 1]) if g1 >= 0 else (-1, 0)
        for t1 in range(t1_first, t1_end):
            n_source = -1
            if t1 >= 0:
                if _mean_plane_triangle(g1, t1, normal, offset, tri_data, before):
                    n_source = _beam_on_face(jx, jy, jz, g, before, corners, normal, offset, work, source)
                    if n_source > 0:
                        for v in range(n_source):
                            source[v, 0], source[v, 1], source[v, 2] = work[v, 0], work[v, 1], work[v, 2]
                if n_source == 0:
                    continue
            if n_source < 0:  # the whole triangle
                n_source = 3
                for v in range(3):
                    source[v, 0], source[v, 1], source[v, 2] = corners[v, 0], corners[v, 1], corners[v, 2]
            nearest = _distance_in_plane(ix, iy, iz, source, n_source, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
            for layer in range(layers):
                h = lattice_z[layer]
                rise = h - iz
                w_min = _near_cut(source, n_source, iz, rise, nearest, distance_max)
                if w_min == -2.0:  # (a part of an eligible triangle is eligible too: not reached)
                    w_min = _near_cut(corners, 3, iz, rise, _distance_in_plane(
                        ix, iy, iz, corners, 3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0), distance_max)
                if w_min < 0.0:
                    continue
                up = 1.0 if rise > 0.0 else -1.0  # z increases from the image towards the layer
                # cut off the part seen too close to the image's height (w < w_min: a no-op at w_min = 0)
                # and what lies beyond the layer's plane
                n = _clip_halfspace(source, n_source, 0.0, 0.0, up, -up * (iz + w_min * rise), clipped)
                if n == 0:
                    continue
                n = _clip_halfspace(clipped, n, 0.0, 0.0, -up, up * h, polygon)
                if n == 0:
                    continue
                y_lo, y_hi = np.inf, -np.inf
                for v in range(n):  # the central projection onto the layer's plane, in x-y
                    w = (polygon[v, 2] - iz) / rise
                    polygon[v, 0] = ix + (polygon[v, 0] - ix) / w
                    polygon[v, 1] = iy + (polygon[v, 1] - iy) / w
                    y_lo, y_hi = min(y_lo, polygon[v, 1]), max(y_hi, polygon[v, 1])
                j_lo = max(0, int(np.floor((y_lo - y0) / dy)) - 1)
                j_hi = min(rows - 1, int(np.ceil((y_hi - y0) / dy)) + 1)
                for j in range(j_lo, j_hi + 1):
                    band_lo, band_hi = y0 + (j - 1) * dy, y0 + (j + 1) * dy
                    x_lo, x_hi = np.inf, -np.inf
                    for v in range(n):  # the polygon's x-extent within the band (it is convex)
                        ax, ay = polygon[v, 0], polygon[v, 1]
                        bx, by = polygon[(v + 1) % n, 0], polygon[(v + 1) % n, 1]
                        if band_lo <= ay <= band_hi:
                            x_lo, x_hi = min(x_lo, ax), max(x_hi, ax)
                        if by != ay:
                            for edge_y in (band_lo, band_hi):
                                f = (edge_y - ay) / (by - ay)
                                if 0.0 <= f <= 1.0:
                                    x = ax + f * (bx - ax)
                                    x_lo, x_hi = min(x_lo, x), max(x_hi, x)
                    if x_lo > x_hi:
                        continue
                    i_lo = max(0, int(np.floor((x_lo - x0) / dx)) - 1)
                    i_hi = min(columns - 1, int(np.ceil((x_hi - x0) / dx)) + 1)
                    for i in range(i_lo, i_hi + 1):
                        r = table[layer, j, i]
                        if r < 0:
                            continue
                        ddx, ddy, ddz = rx[r, 0] - ix, rx[r, 1] - iy, rx[r, 2] - iz
                        denominator = nx_ * ddx + ny_ * ddy + nz_ * ddz
                        if abs(denominator) < 1e-12:
                            continue
                        f = plane / denominator
                        if f <= 1e-9 or f >= 1.0 - 1e-9:
                            continue
                        px, py, pz = ix + f * ddx, iy + f * ddy, iz + f * ddz
                        if first_triangle(px, py, pz, g, tri_offsets, tri_data) != t:
                            continue  # not this triangle's: another one of the face keeps it, or none
                        if t1 >= 0:  # and the bounce before on t1's face, by the first of its triangles
                            ex, ey, ez = px - jx, py - jy, pz - jz
                            d1 = normal[g1, 0] * ex + normal[g1, 1] * ey + normal[g1, 2] * ez
                            if abs(d1) < 1e-12:
                                continue
                            f1 = (offset[g1] - (normal[g1, 0] * jx + normal[g1, 1] * jy + normal[g1, 2] * jz)) / d1
                            if first_triangle(jx + f1 * ex, jy + f1 * ey, jz + f1 * ez, g1, tri_offsets,
                                               tri_data) != t1:
                                continue
                        if _walk_back(s, r, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol,
                                      points):
                            if len(out_rx) > 0:
                                out_rx[position + count] = r
                                out_points[position + count] = points
                            count += 1
    return count


@_compile(parallel=True, error_model="numpy")
def _lattice_eligibility(images, sequences, normal, offset, tri_offsets, tri_data, origin_step, lattice_z, table):
    """(m,) bool: :func:`_lattice_eligible` of every sequence."""
    m = sequences.shape[0]
    eligible = np.zeros(m, dtype=np.bool_)
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        corners = np.empty((3, 3))
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            eligible[s] = _lattice_eligible(s, images, sequences, normal, offset, tri_offsets, tri_data, origin_step,
                                            lattice_z, table, corners)
    return eligible


@_compile(parallel=True, error_model="numpy")
def _count_lattice_paths(images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol, origin_step,
                         lattice_z, table):
    """Paths per sequence (m,) of sequences all :func:`_lattice_eligible`."""
    m, k = sequences.shape
    counts = np.zeros(m, dtype=np.int64)
    no_rx = np.zeros(0, dtype=np.int64)
    no_points = np.zeros((0, k, 3))
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        points, corners, polygon, clipped = np.empty((k, 3)), np.empty((3, 3)), np.empty((16, 3)), np.empty((16, 3))
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            counts[s] = _lattice_paths_of(s, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol,
                                          origin_step, lattice_z, table, points, corners, polygon, clipped, no_rx,
                                          no_points, 0)
    return counts


@_compile(parallel=True, error_model="numpy")
def _fill_lattice_paths(images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol, origin_step,
                        lattice_z, table, starts, counts, out_rx, out_points):
    """The paths :func:`_count_lattice_paths` counted, sequence ``s``'s from row ``starts[s]``."""
    m, k = sequences.shape
    for block in numba.prange((m + KERNEL_BLOCK - 1) // KERNEL_BLOCK):
        points, corners, polygon, clipped = np.empty((k, 3)), np.empty((3, 3)), np.empty((16, 3)), np.empty((16, 3))
        for s in range(block * KERNEL_BLOCK, min(m, (block + 1) * KERNEL_BLOCK)):
            if counts[s] > 0:
                _lattice_paths_of(s, images, sequences, rx, normal, offset, lo, hi, tri_offsets, tri_data, tol,
                                  origin_step, lattice_z, table, points, corners, polygon, clipped, out_rx, out_points,
                                  starts[s])


def image_paths(faces: PlanarFaces, tx_xyz_m: np.ndarray, rx_xyz_m: np.ndarray, sequences: np.ndarray,
                tolerance_m: float, tree=None, lattice: ReceiverLattice | None = None):
    """Exact specular paths of the candidate ``sequences`` (m, k) from one transmitter to every receiver.

    Returns (sequence index (p,), receiver index (p,), bounce points (p, k, 3) [m]) of the paths
    whose bounce points all lie on their faces (obstruction is not checked here), ordered by
    sequence, then receiver. ``tree``: :func:`receiver_tree` of ``rx_xyz_m``, or a callable that
    returns it (asked only when a sequence needs it), or None (built when needed).
    ``lattice``: :func:`raytrace.receivers.receiver_lattice` of ``rx_xyz_m`` when the receivers form
    one (a flight grid over flat ground): the sequences it can take (:func:`_lattice_eligible`) find
    their receivers by rasterising their last face's projection on the lattice
    (:func:`_lattice_paths_of`), the others through the tree; the same paths.
    """
    m, k = sequences.shape
    if m == 0 or len(rx_xyz_m) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, k, 3))
    sequences = np.ascontiguousarray(sequences, dtype=np.int64)
    images = mirror_images(faces, tx_xyz_m, sequences)
    rx = np.ascontiguousarray(rx_xyz_m, dtype=float)

    def tree_args():
        found = tree() if callable(tree) else tree
        found = receiver_tree(rx) if found is None else found
        return (receivers_by_leaf(rx, found), faces.normal, faces.offset_m, faces.lo_m, faces.hi_m,
                faces.tri_offsets, faces.tri_data, float(tolerance_m), *found)

    if lattice is None:
        return count_then_fill(_count_paths, _fill_paths, (images, sequences, rx, *tree_args()), m, k)
    on_lattice = _lattice_eligibility(images, sequences, faces.normal, faces.offset_m, faces.tri_offsets,
                                      faces.tri_data, *lattice)
    parts = []
    for index, count, fill, arguments in (
            (np.flatnonzero(on_lattice), _count_lattice_paths, _fill_lattice_paths,
             lambda: (faces.normal, faces.offset_m, faces.lo_m, faces.hi_m, faces.tri_offsets, faces.tri_data,
                      float(tolerance_m), *lattice)),
            (np.flatnonzero(~on_lattice), _count_paths, _fill_paths, tree_args)):
        if len(index):  # the tree only when some sequence needs it
            parts.append((index, count, fill, (np.ascontiguousarray(images[index]),
                                               np.ascontiguousarray(sequences[index]), rx, *arguments())))
    return count_then_fill_parts(parts, m, k)


def material_table(city: City, frequency_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(eta (M,) complex, thickness [m] (M,), 0 for a half-space) of the city's materials, in the
    order of ``city.materials`` (the rows :attr:`PlanarFaces.material` indexes)."""
    specs = [city.material(name) for name in city.materials]
    eta = np.array([spec.complex_relative_permittivity(frequency_hz) for spec in specs], dtype=complex).reshape(-1)
    return eta, np.array([spec.thickness_m or 0.0 for spec in specs], dtype=float)


@_compile(inline="always")
def _unit_cross(ax, ay, az, bx, by, bz):
    """a x b / |a x b| and |a x b|."""
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    size = np.sqrt(cx * cx + cy * cy + cz * cz)
    return cx / size, cy / size, cz / size, size


@_compile(parallel=True, error_model="numpy")
def _chain_amplitudes(directions, lengths, groups, diffracts, tx_field, rx_field, normal, material, eta, thickness_m,
                      wavelength, edge, tangent_0, normal_0, n, material_0, material_n, amplitude):
    """Complex amplitudes (p,) into ``amplitude`` of paths with unit ``directions`` (p, k + 1, 3) and
    ``lengths`` (p, k + 1) of their legs, interacting on ``groups`` (p, k): a planar face (rows of
    ``normal``, ``material``) where ``diffracts[j]`` is False, else a wedge (rows of ``edge``,
    ``tangent_0``, ``normal_0``, ``n`` and its faces' ``material_0``, ``material_n``); the field
    vectors ``tx_field`` and ``rx_field`` (p, 3) of the antennas along the first and the reversed
    last leg. See :func:`path_field` (the formulas) and :mod:`raytrace.diffraction`."""
    k = groups.shape[1]
    for i in numba.prange(directions.shape[0]):
        fx, fy, fz = complex(tx_field[i, 0]), complex(tx_field[i, 1]), complex(tx_field[i, 2])
        total = 0.0
        for j in range(k + 1):
            total += lengths[i, j]
        spreading = 1.0
        for j in range(k):
            g = groups[i, j]
            ix, iy, iz = directions[i, j, 0], directions[i, j, 1], directions[i, j, 2]
            ox, oy, oz = directions[i, j + 1, 0], directions[i, j + 1, 1], directions[i, j + 1, 2]
            if diffracts[j]:
                before = 0.0
                for m in range(j + 1):
                    before += lengths[i, m]
                after = 0.0
                for m in range(j + 1, k + 1):
                    after += lengths[i, m]
                ex, ey, ez = edge[g, 0], edge[g, 1], edge[g, 2]
                cos_beta = min(max(abs(ix * ex + iy * ey + iz * ez), 0.0), 1.0)
                tx_, ty_, tz_ = tangent_0[g, 0], tangent_0[g, 1], tangent_0[g, 2]
                nx_, ny_, nz_ = normal_0[g, 0], normal_0[g, 1], normal_0[g, 2]
                phi_prime = np.mod(np.arctan2(-ix * nx_ - iy * ny_ - iz * nz_, -ix * tx_ - iy * ty_ - iz * tz_),
                                   2.0 * np.pi)
                phi = np.mod(np.arctan2(ox * nx_ + oy * ny_ + oz * nz_, ox * tx_ + oy * ty_ + oz * tz_), 2.0 * np.pi)
                sin_beta = np.sqrt(1.0 - cos_beta * cos_beta)
                distance = before * after * (sin_beta * sin_beta) / (before + after)
                a, b = material_0[g], material_n[g]
                soft, hard = lossy_wedge(phi, phi_prime, n[g], cos_beta, distance, eta[a], thickness_m[a], eta[b],
                                         thickness_m[b], wavelength)
                # the edge-fixed bases: phi' = -(e x s') / |e x s'|, beta0' = s' x phi'; phi = (e x s) / |e x s|
                px, py, pz, _ = _unit_cross(ex, ey, ez, ix, iy, iz)
                px, py, pz = -px, -py, -pz
                bx, by, bz = iy * pz - iz * py, iz * px - ix * pz, ix * py - iy * px
                qx, qy, qz, _ = _unit_cross(ex, ey, ez, ox, oy, oz)
                cx, cy, cz = oy * qz - oz * qy, oz * qx - ox * qz, ox * qy - oy * qx
                along_beta = soft * (fx * bx + fy * by + fz * bz)
                along_phi = hard * (fx * px + fy * py + fz * pz)
                fx, fy, fz = (-along_beta * cx - along_phi * qx, -along_beta * cy - along_phi * qy,
                              -along_beta * cz - along_phi * qz)
                spreading *= np.sqrt(total / (before * after))
            else:
                nx_, ny_, nz_ = normal[g, 0], normal[g, 1], normal[g, 2]
                cos_t = min(max(abs(ix * nx_ + iy * ny_ + iz * nz_), 0.0), 1.0)
                r_te, r_tm = face_coefficients(eta[material[g]], thickness_m[material[g]], cos_t, wavelength)
                # TE along s = d_in x n / |d_in x n| (any direction across the ray at normal incidence)
                sx, sy, sz, size = _unit_cross(ix, iy, iz, nx_, ny_, nz_)
                if size < 1e-9:
                    hx, hy = (1.0, 0.0) if abs(ix) < 0.9 else (0.0, 1.0)
                    sx, sy, sz, size = _unit_cross(ix, iy, iz, hx, hy, 0.0)
                px, py, pz = sy * iz - sz * iy, sz * ix - sx * iz, sx * iy - sy * ix
                qx, qy, qz = sy * oz - sz * oy, sz * ox - sx * oz, sx * oy - sy * ox
                e_s = r_te * (fx * sx + fy * sy + fz * sz)
                e_p = r_tm * (fx * px + fy * py + fz * pz)
                fx, fy, fz = e_s * sx + e_p * qx, e_s * sy + e_p * qy, e_s * sz + e_p * qz
        received = fx * rx_field[i, 0] + fy * rx_field[i, 1] + fz * rx_field[i, 2]
        amplitude[i] = (received * spreading * wavelength / (4.0 * np.pi * total)
                        * np.exp(-2j * np.pi * total / wavelength))


@dataclass(frozen=True, eq=False)
class PathBatch:
    """Paths of one transmitter with the same k interactions.

    rx : (p,) receiver index; faces : (p, k) planar face of each reflection, or wedge
    (:class:`~raytrace.edges.Wedges` row) of a diffraction; vertices_m : (p, k + 2, 3);
    amplitude : (p,) complex, relative to the transmitted power (|a|^2 is the path gain);
    length_m : (p,) [m]; interactions : the k interaction codes joined by "-" (``"R-D"``), ""
    meaning k reflections.
    """

    rx: np.ndarray
    faces: np.ndarray
    vertices_m: np.ndarray
    amplitude: np.ndarray
    length_m: np.ndarray
    interactions: str = ""

    @property
    def depth(self) -> int:
        return int(self.faces.shape[1])

    @property
    def interaction(self) -> str:
        """The interaction string of every path of the batch (``""`` for line of sight, ``"R-R"``, ``"D-R"``)."""
        return self.interactions or "-".join(["R"] * self.depth)

    @property
    def num_paths(self) -> int:
        return len(self.rx)

    def departure(self) -> np.ndarray:
        """(p, 3) unit vectors leaving the transmitter."""
        d = self.vertices_m[:, 1] - self.vertices_m[:, 0]
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def arrival(self) -> np.ndarray:
        """(p, 3) unit vectors from the receiver towards the last vertex (direction of arrival)."""
        d = self.vertices_m[:, -2] - self.vertices_m[:, -1]
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def path_field(city: City, faces: PlanarFaces, vertices_m: np.ndarray, groups: np.ndarray, frequency_hz: float,
               tx_antenna: Antenna, rx_antennas: Antenna | tuple[Antenna, ...], interactions: str = "", wedges=None):
    """Complex amplitudes (p,) and lengths (p,) of paths with ``vertices_m`` (p, k + 2, 3) and
    ``interactions`` (see :class:`PathBatch`) on ``groups`` (p, k): planar faces where they
    reflect, ``wedges`` rows where they diffract (:mod:`raytrace.diffraction`).

    The transmitter's field vector along the first leg is carried through the interactions in
    one compiled pass (:func:`_chain_amplitudes`): at a bounce, split into TE (along s) and TM
    (along p = s x d) and multiplied by the face's coefficients at the angle of incidence; at an
    edge, split in the edge-fixed bases and multiplied by the wedge's UTD coefficients, the
    amplitude gaining the spreading factor sqrt((s + s') / (s s')) (:mod:`raytrace.diffraction`).

    ``rx_antennas``: the receiving antenna, or a tuple of antennas whose powers the receiver adds
    (:attr:`raytrace.scenario.Grid.rx_antennas`; V and H: a dual-polarised receiver): with two or
    more the amplitude's magnitude is the root of the sum of their squared magnitudes and its phase
    the first's, so it serves incoherent sums only.
    """
    segments = np.diff(vertices_m, axis=1)
    lengths = np.linalg.norm(segments, axis=2)
    directions = segments / lengths[..., None]
    kinds = interactions.split("-") if interactions else ["R"] * groups.shape[1]
    diffracts = np.array([kind == "D" for kind in kinds], dtype=bool)
    eta, thickness = material_table(city, frequency_hz)
    if wedges is not None:
        edge = (wedges.direction, wedges.tangent_0, wedges.normal_0, wedges.n,
                np.ascontiguousarray(faces.material[wedges.face_0]), np.ascontiguousarray(faces.material[wedges.face_n]))
    else:
        if diffracts.any():
            raise ValueError("diffracted paths need their wedges")
        none = np.zeros((0, 3))
        edge = (none, none, none, np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    antennas = rx_antennas if isinstance(rx_antennas, tuple) else (rx_antennas,)
    tx_field = tx_antenna.field(directions[:, 0])
    groups = np.ascontiguousarray(groups, dtype=np.int64)
    amplitudes = []
    for antenna in antennas:
        amplitude = np.empty(len(vertices_m), dtype=complex)
        _chain_amplitudes(directions, lengths, groups, diffracts, tx_field, antenna.field(-directions[:, -1]),
                          faces.normal, faces.material, eta, thickness, float(wavelength_m(frequency_hz)), *edge,
                          amplitude)
        amplitudes.append(amplitude)
    amplitude = amplitudes[0]
    if len(amplitudes) > 1:
        magnitude = np.sqrt(sum(np.abs(a) ** 2 for a in amplitudes))
        amplitude = magnitude * np.exp(1j * np.angle(amplitude))
    return amplitude, lengths.sum(axis=1)


def angles_deg(unit: np.ndarray):
    """(theta, phi) [deg] of unit vectors (p, 3); theta from zenith, phi from +x counter-clockwise."""
    theta, phi = spherical_angles(unit)
    return np.degrees(theta), np.degrees(phi)


DELAY_PER_M = 1.0 / SPEED_OF_LIGHT_MPS


def warm_up() -> None:
    """Compile this solver's kernels now (numba caches them beside this file); the tracer's
    :func:`raytrace.tracer.warm_up` compiles every solver's."""
    from maps.buildings import ground_plane
    from maps.city import city_from_parts

    from .faces import planar_faces

    city = city_from_parts([(ground_plane(-10, -10, 10, 10), "concrete", -1)], [])
    faces = planar_faces(city)
    path_field(city, faces, np.array([[[0.0, 0.0, 5.0], [0.5, 0.5, 0.0], [1.0, 1.0, 5.0]]]), np.zeros((1, 1), dtype=np.int64),
               28e9, Antenna(), Antenna())
    image_paths(faces, np.array([0.0, 0.0, 5.0]), np.array([[1.0, 1.0, 5.0]]), np.zeros((1, 1), dtype=np.int64), 1e-6)
    from .receivers import receiver_lattice

    grid = np.array([[x, y, 5.0] for x in (1.0, 2.0) for y in (1.0, 2.0)])  # the lattice's kernels
    image_paths(faces, np.array([0.0, 0.0, 5.0]), grid, np.zeros((1, 1), dtype=np.int64), 1e-6, None,
                receiver_lattice(grid))
    candidate_sequences(city, faces, np.array([0.0, 0.0, 5.0]), 2, 64, np.ones(faces.num_faces, dtype=bool), 1e-6)
    occluded_segments(city, np.zeros((1, 3)), np.ones((1, 3)), 1e-6)
    first_faces(city, np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]))

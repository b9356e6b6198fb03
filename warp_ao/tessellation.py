"""Tessellations of analytic surfaces (sphere, plane, box, surfaces of revolution) as numpy arrays.

The implicit UsdGeom prims (:mod:`warp_ao.usd.implicit`) occlude as these tessellations, and the sample scenes
(:mod:`warp_ao.scenes.primitives`) build their meshes from them. Every generator returns ``(points,
face_vertex_counts, face_vertex_indices)``: points float32 shape [P, 3] in scene units, counts int32 shape [F],
indices int32 shape [sum(counts)]. Windings are right-handed: seen from the side the normal points to, a face's
vertices run counter-clockwise. Closed meshes share their vertices along seams, poles, edges and corners, so every
edge belongs to exactly two faces (watertight).

They are written here rather than taken from ``trimesh.creation``: the disk method puts one element on every vertex, so
an occluder needs vertices spread over its whole surface. ``trimesh.creation.box`` has only the 8 corners, ``cylinder``,
``cone`` and ``capsule`` put no vertex between the rims of their full-length side triangles, and the first two none
inside their caps (a fan from the centre); these generators give a cube quads along each edge and the round shapes rings
along the side and on the caps. trimesh's ``icosphere`` and ``uv_sphere`` would do for a sphere, but are no more
accurate per vertex under a sphere's closed-form shadow and would change every bake with an implicit sphere.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MeshArrays = tuple[np.ndarray, np.ndarray, np.ndarray]


def revolve(
    axial: np.ndarray,
    radial: np.ndarray,
    segments: int,
    *,
    bottom: float,
    top: float,
    scale_x: float = 1.0,
    scale_z: float = 1.0,
) -> MeshArrays:
    """Closed surface of revolution about +Y, with a pole vertex at each end.

    Ring ``i`` is the circle of radius ``radial[i]`` at height ``axial[i]`` (``x = radial * scale_x * cos(phi)``,
    ``z = radial * scale_z * sin(phi)``, so the scales give elliptical sections). Rings join with quads, the poles
    with triangle fans. Rings must run from ``bottom`` to ``top``; the normals then point away from the axis.

    Args:
        axial: Ring heights, increasing, shape [R] (R >= 1), strictly between ``bottom`` and ``top``.
        radial: Ring radii, > 0, shape [R].
        segments: Vertices per ring, >= 3.
        bottom: Height of the bottom pole vertex.
        top: Height of the top pole vertex.
        scale_x: Section scale along X.
        scale_z: Section scale along Z.

    Returns:
        ``(points, face_vertex_counts, face_vertex_indices)``; points float32 shape [R * segments + 2, 3], the
        bottom pole first and the top pole last.
    """
    axial = np.asarray(axial, dtype=np.float64)
    radial = np.asarray(radial, dtype=np.float64)
    rings = len(axial)
    if segments < 3 or rings < 1 or len(radial) != rings:
        raise ValueError(f"revolve needs >= 3 segments and >= 1 ring (got {segments}, {rings})")
    phi = 2.0 * np.pi * np.arange(segments) / segments
    ring_pts = np.empty((rings, segments, 3))
    ring_pts[:, :, 0] = radial[:, None] * scale_x * np.cos(phi)[None, :]
    ring_pts[:, :, 1] = axial[:, None]
    ring_pts[:, :, 2] = radial[:, None] * scale_z * np.sin(phi)[None, :]
    points = np.concatenate([[[0.0, bottom, 0.0]], ring_pts.reshape(-1, 3), [[0.0, top, 0.0]]])

    bottom_idx, top_idx = 0, rings * segments + 1
    j = np.arange(segments)
    jn = (j + 1) % segments
    ring = 1 + np.arange(rings)[:, None] * segments  # first vertex of each ring
    # Bottom fan (pole, ring0[j], ring0[j+1]): +Y along the edge to the ring, then +phi: outward.
    bottom_tris = np.stack([np.full(segments, bottom_idx), ring[0] + j, ring[0] + jn], axis=1)
    quads = np.stack([ring[:-1] + j, ring[1:] + j, ring[1:] + jn, ring[:-1] + jn], axis=-1).reshape(-1, 4)
    top_tris = np.stack([ring[-1] + j, np.full(segments, top_idx), ring[-1] + jn], axis=1)
    counts = np.concatenate([np.full(segments, 3), np.full(len(quads), 4), np.full(segments, 3)])
    indices = np.concatenate([bottom_tris.ravel(), quads.ravel(), top_tris.ravel()])
    return points.astype(np.float32), counts.astype(np.int32), indices.astype(np.int32)


def uv_sphere(
    radius: float = 1.0, center: Sequence[float] = (0.0, 0.0, 0.0), segments: int = 32, rings: int = 16
) -> MeshArrays:
    """Closed UV sphere with outward normals: quads between latitude rings, triangle fans at the poles.

    Args:
        radius: Sphere radius (vertices lie on it; faces lie inside by the tessellation error).
        center: Sphere centre, shape [3].
        segments: Vertices per latitude ring (longitudes), >= 3.
        rings: Latitude bands from pole to pole, >= 2 (``rings - 1`` vertex rings plus 2 shared pole vertices).

    Returns:
        ``(points, counts, indices)`` with ``segments * (rings - 1) + 2`` points.
    """
    if rings < 2:
        raise ValueError(f"uv_sphere needs rings >= 2 (got {rings})")
    theta = np.pi * np.arange(1, rings) / rings
    points, counts, indices = revolve(
        -radius * np.cos(theta), radius * np.sin(theta), segments, bottom=-radius, top=radius
    )
    points += np.asarray(center, dtype=np.float32)
    return points, counts, indices


def grid_plane(
    size: float | Sequence[float] = 1.0, resolution: int | Sequence[int] = 10, height: float = 0.0
) -> MeshArrays:
    """Open quad grid in the XZ plane at ``y = height``, centred on the Y axis, normal +Y (Y-up).

    Args:
        size: Edge length, or ``(size_x, size_z)``.
        resolution: Quads per side, or ``(quads_x, quads_z)``; each >= 1.
        height: Y of the plane.

    Returns:
        ``(points, counts, indices)`` with ``(nx + 1) * (nz + 1)`` points and ``nx * nz`` quads.
    """
    sx, sz = np.broadcast_to(np.asarray(size, dtype=np.float64), (2,))
    nx, nz = (int(v) for v in np.broadcast_to(np.asarray(resolution), (2,)))
    if nx < 1 or nz < 1:
        raise ValueError(f"grid_plane needs resolution >= 1 (got {nx}, {nz})")
    xs = np.linspace(-0.5 * sx, 0.5 * sx, nx + 1)
    zs = np.linspace(-0.5 * sz, 0.5 * sz, nz + 1)
    gz, gx = np.meshgrid(zs, xs, indexing="ij")  # vertex (i along x, k along z) is k * (nx + 1) + i
    points = np.stack([gx.ravel(), np.full(gx.size, height), gz.ravel()], axis=1)
    i, k = np.meshgrid(np.arange(nx), np.arange(nz), indexing="xy")
    v = (k * (nx + 1) + i).ravel()
    # (i,k) -> (i,k+1) -> (i+1,k+1) -> (i+1,k): +Z then +X, and Z x X = +Y.
    quads = np.stack([v, v + nx + 1, v + nx + 2, v + 1], axis=1)
    counts = np.full(len(quads), 4, dtype=np.int32)
    return points.astype(np.float32), counts, quads.ravel().astype(np.int32)


# For each face (axis, sign): tangent axes (u, v) with u x v = sign * e_axis, so (u, v) quads face outward.
_BOX_FACES = (
    (0, +1, 1, 2),
    (0, -1, 2, 1),
    (1, +1, 2, 0),
    (1, -1, 0, 2),
    (2, +1, 0, 1),
    (2, -1, 1, 0),
)


def box(
    size: float | Sequence[float] = 1.0,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    subdivisions: int | Sequence[int] = 1,
    inward: bool = False,
) -> MeshArrays:
    """Closed axis-aligned box of quads, watertight (vertices shared along edges and corners).

    Args:
        size: Edge length, or ``(size_x, size_y, size_z)``.
        center: Box centre, shape [3].
        subdivisions: Quads per edge, or one count per axis; each >= 1.
        inward: Flip every face so the normals point into the box (a room seen from inside).

    Returns:
        ``(points, counts, indices)``; the lattice points on the box surface and ``2 * (nx*ny + ny*nz + nz*nx)``
        quads.
    """
    size3 = np.broadcast_to(np.asarray(size, dtype=np.float64), (3,))
    n = np.broadcast_to(np.asarray(subdivisions, dtype=np.int64), (3,))
    if n.min() < 1:
        raise ValueError(f"box needs subdivisions >= 1 (got {tuple(n)})")
    # Number the lattice points that lie on the surface of the (n+1)^3 lattice.
    grid = np.stack(np.meshgrid(*(np.arange(m + 1) for m in n), indexing="ij"), axis=-1)
    on_surface = ((grid == 0) | (grid == n)).any(axis=-1)
    index = np.full(on_surface.shape, -1, dtype=np.int64)
    index[on_surface] = np.arange(int(on_surface.sum()))
    lattice = grid[on_surface].astype(np.float64)
    points = (lattice / n - 0.5) * size3 + np.asarray(center, dtype=np.float64)

    faces = []
    for axis, sign, u, v in _BOX_FACES:
        a, b = np.meshgrid(np.arange(n[u]), np.arange(n[v]), indexing="ij")
        a, b = a.ravel(), b.ravel()

        def lookup(du, dv, a=a, b=b, axis=axis, sign=sign, u=u, v=v):
            coord = np.zeros((len(a), 3), dtype=np.int64)
            coord[:, axis] = n[axis] if sign > 0 else 0
            coord[:, u] = a + du
            coord[:, v] = b + dv
            return index[coord[:, 0], coord[:, 1], coord[:, 2]]

        faces.append(np.stack([lookup(0, 0), lookup(1, 0), lookup(1, 1), lookup(0, 1)], axis=1))
    quads = np.concatenate(faces)
    if inward:
        quads = quads[:, ::-1]
    counts = np.full(len(quads), 4, dtype=np.int32)
    return points.astype(np.float32), counts, quads.ravel().astype(np.int32)

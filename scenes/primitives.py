"""Analytic test meshes (sphere, plane, box) as numpy arrays, and a writer of static USD stages.

Every generator returns ``(points, face_vertex_counts, face_vertex_indices)``: points float32 shape [P, 3] in
scene units, counts int32 shape [F], indices int32 shape [sum(counts)]. Windings are right-handed: seen from the
side the normal points to, a face's vertices run counter-clockwise. Closed meshes share their vertices along
seams, poles, edges and corners, so every edge belongs to exactly two faces (watertight).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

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


def signed_volume(points: np.ndarray, face_vertex_counts: np.ndarray, face_vertex_indices: np.ndarray) -> float:
    """Signed enclosed volume (divergence theorem over fan triangles); > 0 for closed meshes with outward normals.

    Args:
        points: Vertex positions, shape [P, 3].
        face_vertex_counts: Vertices per face, shape [F].
        face_vertex_indices: Flattened face vertex indices, shape [sum(counts)].

    Returns:
        Volume in cubic scene units (meaningful only for closed meshes).
    """
    from warp_ao.scene import triangulate

    tris = triangulate(face_vertex_counts, face_vertex_indices)
    p = np.asarray(points, dtype=np.float64)[tris]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def write_static_stage(
    path: str | Path,
    meshes: Mapping[str, MeshArrays],
    *,
    meters_per_unit: float = 1.0,
) -> Path:
    """Write static meshes as ``/World/<name>`` Mesh prims under a ``/World`` Xform (the default prim).

    The stage is Y-up with start and end time code 1; the format follows the extension (.usda, .usdc or .usd).

    Args:
        path: Output file.
        meshes: Prim name (a valid USD identifier) to ``(points, face_vertex_counts, face_vertex_indices)``.
        meters_per_unit: Stage ``metersPerUnit``.

    Returns:
        The written path.
    """
    from pxr import Sdf, Usd, UsdGeom

    path = Path(path)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    for name, (points, counts, indices) in meshes.items():
        if not Sdf.Path.IsValidIdentifier(name):
            raise ValueError(f"mesh name {name!r} is not a valid USD prim name")
        define_mesh(stage, f"/World/{name}", points, counts, indices)
    return export_stage(stage, path)


def animated_stage(frames: int, fps: float):
    """An in-memory Y-up stage (metersPerUnit 1) with time codes 1..``frames`` at ``fps`` and ``/World`` (an Xform,
    the default prim), as the generated scenes start.

    Returns:
        ``(stage, world)``: the ``Usd.Stage`` and the ``/World`` ``UsdGeom.Xform``.
    """
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage, world


def define_mesh(stage, prim_path: str, points: np.ndarray, counts: np.ndarray, indices: np.ndarray):
    """Define a polygonal (``subdivisionScheme = none``), right-handed Mesh prim with points, topology and extent.

    Args:
        stage: A ``Usd.Stage``.
        prim_path: Prim path of the new Mesh.
        points: Points, shape [P, 3].
        counts: Face vertex counts, shape [F].
        indices: Face vertex indices, shape [sum(counts)].

    Returns:
        The ``UsdGeom.Mesh``.
    """
    from pxr import UsdGeom, Vt

    points = np.ascontiguousarray(points, dtype=np.float32)
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(counts, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(indices, dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = points.min(axis=0), points.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32)))
    return mesh


def export_stage(stage, path: str | Path) -> Path:
    """Export a stage's root layer to ``path`` (format by extension), creating parent folders.

    Exporting an in-memory layer works whether or not the file exists or is open elsewhere in this process.

    Args:
        stage: A ``Usd.Stage``.
        path: Output file ending in .usda, .usdc or .usd.

    Returns:
        The path.
    """
    path = Path(path)
    if path.suffix not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"{path}: the extension must be .usda, .usdc or .usd")
    path.parent.mkdir(parents=True, exist_ok=True)
    from pxr import Sdf

    if not stage.GetRootLayer().Export(str(path)):
        raise OSError(f"could not write {path}")
    # A layer of that file already open in this process would otherwise keep serving the old contents.
    existing = Sdf.Layer.Find(str(path))
    if existing is not None:
        existing.Reload(force=True)
    return path

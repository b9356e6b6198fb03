"""Analytic test meshes (sphere, plane, box) as numpy arrays, and a writer of static USD stages.

The generators are the library's (:mod:`warp_ao.tessellation`, where the implicit prims' tessellations come from),
re-exported here beside the writers the scenes and tests use.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from warp_ao.tessellation import MeshArrays, box, grid_plane, revolve, uv_sphere

__all__ = [
    "MeshArrays",
    "animated_stage",
    "box",
    "define_mesh",
    "export_stage",
    "grid_plane",
    "revolve",
    "signed_volume",
    "uv_sphere",
    "write_static_stage",
]


def signed_volume(points: np.ndarray, face_vertex_counts: np.ndarray, face_vertex_indices: np.ndarray) -> float:
    """Signed enclosed volume (trimesh's, over fan triangles); > 0 for closed meshes with outward normals.

    Args:
        points: Vertex positions, shape [P, 3].
        face_vertex_counts: Vertices per face, shape [F].
        face_vertex_indices: Flattened face vertex indices, shape [sum(counts)].

    Returns:
        Volume in cubic scene units (meaningful only for closed meshes).
    """
    import trimesh

    from warp_ao.scene import triangulate

    tris = triangulate(face_vertex_counts, face_vertex_indices)
    return float(trimesh.Trimesh(np.asarray(points, dtype=np.float64), tris, process=False).volume)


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

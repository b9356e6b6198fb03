"""Reading per-vertex diffuse albedo of meshes from a stage: ``primvars:displayColor`` or a bound
``UsdPreviewSurface``'s ``inputs:diffuseColor``, as plain arrays for the lighting solvers."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

from warp_ao.lights import DEFAULT_ALBEDO
from warp_ao.scene import InputError


def _display_color(prim: Usd.Prim, mesh, point_count: int) -> np.ndarray | None:
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    if not primvar or not primvar.HasAuthoredValue():
        return None
    values = primvar.ComputeFlattened(Usd.TimeCode.EarliestTime())
    if values is None or len(values) == 0:
        return None
    values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    interpolation = primvar.GetInterpolation()
    if interpolation == UsdGeom.Tokens.constant or len(values) == 1:
        return np.broadcast_to(values[0], (point_count, 3)).copy()
    if mesh is None:  # an implicit surface: no vertices or faces for the values to follow
        return np.broadcast_to(values.mean(axis=0), (point_count, 3)).copy()
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == point_count:
        return values
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
    if interpolation == UsdGeom.Tokens.uniform and len(values) == len(counts):
        per_corner = np.repeat(values, counts, axis=0)
    elif interpolation == UsdGeom.Tokens.faceVarying and len(values) == len(indices):
        per_corner = values
    else:
        raise InputError(
            f"mesh {prim.GetPath()}: primvars:displayColor has {len(values)} values for {interpolation} interpolation"
        )
    # A point takes the mean over the face corners that use it.
    total = np.zeros((point_count, 3))
    np.add.at(total, indices, per_corner)
    used = np.bincount(indices, minlength=point_count)[:, None]
    return np.where(used > 0, total / np.maximum(used, 1), DEFAULT_ALBEDO)


def _preview_surface_color(prim: Usd.Prim) -> np.ndarray | None:
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    if not material:
        return None
    shader = material.ComputeSurfaceSource()[0]
    if not shader or shader.GetIdAttr().Get() != "UsdPreviewSurface":
        return None
    diffuse = shader.GetInput("diffuseColor")
    if not diffuse:
        return None
    value = None
    if diffuse.HasConnectedSource():
        # A texture: its fallback is the one colour the stage itself states.
        source = diffuse.GetConnectedSources()[0]
        if source:
            fallback = UsdShade.Shader(source[0].source.GetPrim()).GetInput("fallback")
            value = fallback.Get() if fallback else None
            value = value[:3] if value is not None else None
    else:
        value = diffuse.Get()
    return None if value is None else np.asarray(value, dtype=np.float64)[:3]


def read_albedo(
    stage: Usd.Stage,
    mesh_paths: list[str],
    *,
    point_counts: list[int] | None = None,
    default: float = DEFAULT_ALBEDO,
) -> list[np.ndarray]:
    """Diffuse albedo per vertex of each mesh.

    Order: the mesh's ``primvars:displayColor`` (constant, uniform, vertex or faceVarying; uniform and faceVarying
    are averaged onto points), else the ``inputs:diffuseColor`` value of a bound ``UsdPreviewSurface`` (or the
    fallback of the texture it is connected to), else ``default``. An implicit surface (a ``Sphere``, a ``Cube``)
    takes its constant displayColor (the mean of any other), its material's or ``default`` at every point of its
    tessellation.

    Args:
        stage: The stage.
        mesh_paths: Mesh prim paths (the scene's mesh order; a path may repeat, as PointInstancer instances do).
        point_counts: Points of each mesh as the scene has them; default each Mesh's own points. Needed for the
            tessellations of implicit surfaces.
        default: Albedo of meshes with neither.

    Returns:
        Per mesh, albedo in [0, 1] per point, float32, shape [point_count, 3] (one array for each repeated path).
    """
    out, read = [], {}
    for k, path in enumerate(mesh_paths):
        count = None if point_counts is None else int(point_counts[k])
        if (path, count) not in read:
            read[path, count] = _albedo(stage.GetPrimAtPath(path), count, default)
        out.append(read[path, count])
    return out


def _albedo(prim: Usd.Prim, count: int | None, default: float) -> np.ndarray:
    mesh = UsdGeom.Mesh(prim) if prim.IsA(UsdGeom.Mesh) else None
    if count is None:
        count = len(mesh.GetPointsAttr().Get(Usd.TimeCode.EarliestTime()) or []) if mesh else 0
    albedo = _display_color(prim, mesh, count)
    if albedo is None:
        color = _preview_surface_color(prim)
        albedo = np.broadcast_to(color if color is not None else default, (count, 3))
    return np.clip(np.asarray(albedo, dtype=np.float32), 0.0, 1.0).copy()

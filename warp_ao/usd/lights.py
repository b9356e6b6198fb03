"""Reading UsdLux lights and per-mesh albedo from a stage, as plain arrays (:class:`warp_ao.lighting.Light`).

Lights are read per time code in world space and shifted by the same float64 ``origin`` that
:class:`warp_ao.geometry.SceneGeometry` subtracts from every point, so that lights and points share one frame.
Positions and sizes stay in stage units: ``metersPerUnit`` never rescales light (UsdLux defines intensity without
reference to it), so a SphereLight's inverse-square falloff uses stage-unit distances.

What each light becomes (``L = intensity * 2^exposure * color``, times the blackbody colour when
``enableColorTemperature`` is on):

* ``DistantLight``: travels along -Z of its transform; a surface facing it receives irradiance ``L``;
  ``inputs:angle`` (degrees, the angular diameter) gives soft shadows.
* ``SphereLight`` with ``treatAsPoint`` or radius 0: a point; irradiance ``L cos / d^2``.
* ``SphereLight`` with a radius, ``RectLight`` (width along X, height along Y, emitting towards -Z) and
  ``DiskLight`` (radius in its XY plane, emitting towards -Z): Lambertian emitters of radiance ``L`` (divided by
  their world-space area when ``inputs:normalize`` is on). Sizes follow the transform's scale.
* ``DomeLight``: constant radiance ``L``, or a lat-long ``inputs:texture:file`` scaled by ``L`` and oriented by the
  dome's transform (the OpenEXR lat-long convention, +Y pole).

Lights that are invisible are skipped; other light types (CylinderLight, GeometryLight, portals) are listed in
:attr:`LightReader.unsupported` and ignored.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom, UsdLux, UsdShade

from warp_ao.lights import DEFAULT_ALBEDO, Light, load_latlong
from warp_ao.scene import InputError

_SUPPORTED = ("DistantLight", "SphereLight", "RectLight", "DiskLight", "DomeLight")


def _get(attr, time, default):
    if not attr:
        return default
    value = attr.Get(time)
    return default if value is None else value


def _emission(prim: Usd.Prim, time: Usd.TimeCode) -> np.ndarray:
    """``intensity * 2^exposure * color * blackbody`` of a light prim, float64, shape [3]."""
    light = UsdLux.LightAPI(prim)
    intensity = float(_get(light.GetIntensityAttr(), time, 1.0))
    exposure = float(_get(light.GetExposureAttr(), time, 0.0))
    color = np.array(_get(light.GetColorAttr(), time, (1.0, 1.0, 1.0)), dtype=np.float64)
    value = intensity * 2.0**exposure * color
    if bool(_get(light.GetEnableColorTemperatureAttr(), time, False)):
        kelvin = float(_get(light.GetColorTemperatureAttr(), time, 6500.0))
        value = value * np.array(UsdLux.BlackbodyTemperatureAsRgb(kelvin), dtype=np.float64)
    if not np.isfinite(value).all():
        raise InputError(f"light {prim.GetPath()} has a non-finite intensity, exposure or color at {time}")
    return value


def _normalize(prim: Usd.Prim, time: Usd.TimeCode) -> bool:
    return bool(_get(UsdLux.LightAPI(prim).GetNormalizeAttr(), time, False))


class LightReader:
    """The UsdLux lights of a stage, read per time code.

    Args:
        stage: An open ``Usd.Stage``.
        base_path: Folder that relative dome texture paths resolve against when the layer cannot resolve them
            (default the root layer's folder).
    """

    def __init__(self, stage: Usd.Stage, *, base_path: str | os.PathLike | None = None):
        self.stage = stage
        self._prims: list[Usd.Prim] = []
        self.unsupported: list[str] = []
        root = stage.GetRootLayer().realPath
        self._base = Path(base_path) if base_path else (Path(root).parent if root else Path.cwd())
        self._textures: dict[str, np.ndarray] = {}
        for prim in stage.Traverse():
            if not prim.HasAPI(UsdLux.LightAPI):
                continue
            if prim.GetTypeName() in _SUPPORTED:
                self._prims.append(prim)
            else:
                self.unsupported.append(str(prim.GetPath()))

    @property
    def paths(self) -> list[str]:
        """Prim paths of the supported lights."""
        return [str(p.GetPath()) for p in self._prims]

    def might_vary(self) -> bool:
        """True when any supported light's attributes or transform (its own or an ancestor's) may change over
        time."""
        from warp_ao.usd.transforms import transform_might_vary

        return any(
            transform_might_vary(prim) or any(attr.ValueMightBeTimeVarying() for attr in prim.GetAttributes())
            for prim in self._prims
        )

    def lights(self, time: float | None = None, origin: np.ndarray | None = None) -> list[Light]:
        """Every visible supported light at ``time``, in world space minus ``origin``.

        Args:
            time: Time code; None for the default time.
            origin: World position subtracted from light positions (float64, shape [3]; the
                :attr:`warp_ao.geometry.SceneGeometry.origin` of the frame loop); None for none.

        Returns:
            The lights, in stage traversal order.

        Raises:
            InputError: A light with non-finite values, a negative size or an unreadable dome texture.
        """
        code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
        shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        cache = UsdGeom.XformCache(code)
        out = []
        for prim in self._prims:
            if UsdGeom.Imageable(prim).ComputeVisibility(code) == UsdGeom.Tokens.invisible:
                continue
            m = np.array(cache.GetLocalToWorldTransform(prim), dtype=np.float64).reshape(4, 4)
            if not np.isfinite(m).all():
                raise InputError(f"light {prim.GetPath()} has a non-finite transform at time {time}")
            out.append(self._light(prim, code, m, shift))
        return out

    def _light(self, prim: Usd.Prim, code: Usd.TimeCode, m: np.ndarray, shift: np.ndarray) -> Light:
        kind = prim.GetTypeName()
        path = str(prim.GetPath())
        value = _emission(prim, code)
        x_axis, y_axis, z_axis = m[0, :3], m[1, :3], m[2, :3]
        position = m[3, :3] - shift
        z_length = np.linalg.norm(z_axis)
        direction = -z_axis / z_length if z_length > 0 else np.array([0.0, 0.0, -1.0])
        if kind == "DistantLight":
            angle = float(_get(UsdLux.DistantLight(prim).GetAngleAttr(), code, 0.53))
            if not 0.0 <= angle < 180.0:
                raise InputError(f"light {path}: angle must lie in [0, 180) degrees, got {angle}")
            return Light("distant", path, value, position=position, direction=direction, angle=angle)
        if kind == "SphereLight":
            sphere = UsdLux.SphereLight(prim)
            radius = float(_get(sphere.GetRadiusAttr(), code, 0.5))
            scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3]))))
            radius *= scale
            if radius < 0.0:
                raise InputError(f"light {path}: radius must be >= 0, got {radius}")
            if bool(_get(sphere.GetTreatAsPointAttr(), code, False)) or radius == 0.0:
                return Light("point", path, value, position=position, direction=direction)
            if _normalize(prim, code):
                value = value / (4.0 * math.pi * radius * radius)
            return Light("sphere", path, value, position=position, direction=direction, radius=radius)
        if kind == "RectLight":
            rect = UsdLux.RectLight(prim)
            width = float(_get(rect.GetWidthAttr(), code, 1.0))
            height = float(_get(rect.GetHeightAttr(), code, 1.0))
            if width < 0.0 or height < 0.0:
                raise InputError(f"light {path}: width and height must be >= 0, got {width} x {height}")
            axis_u, axis_v = 0.5 * width * x_axis, 0.5 * height * y_axis
            if _normalize(prim, code):
                value = value / max(4.0 * np.linalg.norm(np.cross(axis_u, axis_v)), 1e-30)
            return Light("rect", path, value, position=position, direction=direction, axis_u=axis_u, axis_v=axis_v)
        if kind == "DiskLight":
            radius = float(_get(UsdLux.DiskLight(prim).GetRadiusAttr(), code, 0.5))
            if radius < 0.0:
                raise InputError(f"light {path}: radius must be >= 0, got {radius}")
            axis_u, axis_v = radius * x_axis, radius * y_axis
            if _normalize(prim, code):
                value = value / max(math.pi * np.linalg.norm(np.cross(axis_u, axis_v)), 1e-30)
            return Light(
                "disk",
                path,
                value,
                position=position,
                direction=direction,
                axis_u=axis_u,
                axis_v=axis_v,
                radius=float(np.sqrt(np.linalg.norm(np.cross(axis_u, axis_v)))),
            )
        # DomeLight: the texture's frame is the dome's rotation (scale removed).
        rotation = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=1, keepdims=True)
        texture = self._texture(prim, code)
        return Light("dome", path, value, position=position, rotation=rotation, texture=texture)

    def _texture(self, prim: Usd.Prim, code: Usd.TimeCode) -> np.ndarray | None:
        asset = _get(UsdLux.DomeLight(prim).GetTextureFileAttr(), code, None)
        if asset is None or not asset.path:
            return None
        resolved = asset.resolvedPath or str(self._base / asset.path)
        if resolved not in self._textures:
            self._textures[resolved] = load_latlong(resolved)
        return self._textures[resolved]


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

"""Reading UsdLux lights from a stage, as plain arrays (:class:`warp_ao.lights.Light`).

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
from pxr import Usd, UsdGeom, UsdLux

from warp_ao.lights import Light, load_latlong
from warp_ao.scene import InputError
from warp_ao.usd.xform import transform_might_vary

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
    # Negative light would subtract: no renderer means that, and the bounces would turn it into negative radiosity.
    if intensity < 0.0:
        raise InputError(f"light {prim.GetPath()}: intensity must be >= 0, got {intensity} at {time}")
    if (color < 0.0).any():
        raise InputError(f"light {prim.GetPath()}: color must be >= 0 in every channel, got {tuple(color)} at {time}")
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
        self._textures: dict[str, tuple[np.ndarray | None, str | None]] = {}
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
            InputError: A light with non-finite values, a negative intensity or color, a negative size, or a
                RectLight or DiskLight of zero area (an unreadable dome texture is :attr:`Light.texture_error`).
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
            axis_u, axis_v = 0.5 * width * x_axis, 0.5 * height * y_axis
            if not (width > 0.0 and height > 0.0 and np.linalg.norm(np.cross(axis_u, axis_v)) > 0.0):
                raise InputError(
                    f"light {path}: a RectLight needs width and height > 0 (after its transform): {width} x {height}"
                )
            if _normalize(prim, code):
                value = value / max(4.0 * np.linalg.norm(np.cross(axis_u, axis_v)), 1e-30)
            return Light("rect", path, value, position=position, direction=direction, axis_u=axis_u, axis_v=axis_v)
        if kind == "DiskLight":
            radius = float(_get(UsdLux.DiskLight(prim).GetRadiusAttr(), code, 0.5))
            axis_u, axis_v = radius * x_axis, radius * y_axis
            if not (radius > 0.0 and np.linalg.norm(np.cross(axis_u, axis_v)) > 0.0):
                raise InputError(f"light {path}: a DiskLight needs a radius > 0 (after its transform), got {radius}")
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
        texture, error = self._texture(prim, code)
        return Light("dome", path, value, position=position, rotation=rotation, texture=texture, texture_error=error)

    def _texture(self, prim: Usd.Prim, code: Usd.TimeCode) -> tuple[np.ndarray | None, str | None]:
        """The dome's lat-long texture, or (None, why not): only lighting needs it, and raises then."""
        asset = _get(UsdLux.DomeLight(prim).GetTextureFileAttr(), code, None)
        if asset is None or not asset.path:
            return None, None
        resolved = asset.resolvedPath or str(self._base / asset.path)
        if resolved not in self._textures:
            try:
                self._textures[resolved] = (load_latlong(resolved), None)
            except InputError as error:
                self._textures[resolved] = (None, str(error))
        return self._textures[resolved]

"""Reading a baked output for inspection: recorded settings, what was baked, primvars by interpolation, cameras.

Used by the preview renderer, the report and ``warp-ao info``. Everything that leaves this module is plain Python
or numpy; functions take a path or a ``Usd.Stage`` that :class:`warp_ao.usd.reader.StageReader` already opened.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from warp_ao.usd.reader import open_stage

#: Key of the bake settings (a JSON string) in the output layer's ``customLayerData``.
SETTINGS_KEY = "warp_ao"


def bake_settings(stage_or_path) -> dict | None:
    """The settings a bake recorded in its output layer's ``customLayerData["warp_ao"]``.

    Args:
        stage_or_path: A ``Usd.Stage`` or a path; the root layer is read.

    Returns:
        The decoded settings, or None when the root layer is not a warp-ao output.
    """
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    text = stage.GetRootLayer().customLayerData.get(SETTINGS_KEY)
    if text is None:
        return None
    try:
        value = json.loads(text) if isinstance(text, str) else dict(text)
    except (ValueError, TypeError):
        return {"unparsed": str(text)}
    return value if isinstance(value, dict) else {"value": value}


@dataclass
class BakedPrimvar:
    """One primvar authored by the root layer (the bake) on one mesh.

    Attributes:
        mesh: Mesh prim path.
        name: Primvar name without ``primvars:``.
        type_name: Composed value type (``float[]``, ``normal3f[]``, ...).
        interpolation: Composed interpolation.
        element_size: Composed element size.
        times: Time codes sampled in the root layer, sorted (empty when only a default value is authored).
        indexed: True when the primvar has indices.
    """

    mesh: str
    name: str
    type_name: str
    interpolation: str
    element_size: int
    times: list[float] = field(default_factory=list)
    indexed: bool = False


def baked_primvars(stage_or_path) -> list[BakedPrimvar]:
    """Every primvar that the root layer authors on a mesh (what a bake wrote), in prim order.

    Args:
        stage_or_path: A ``Usd.Stage`` or a path.
    """
    stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else open_stage(stage_or_path)
    layer = stage.GetRootLayer()
    found: list[BakedPrimvar] = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        spec = layer.GetPrimAtPath(prim.GetPath())
        if spec is None:
            continue
        api = UsdGeom.PrimvarsAPI(prim)
        names = sorted({_primvar_base(n) for n in spec.properties.keys() if n.startswith("primvars:")})
        for attr_name in names:
            primvar = api.GetPrimvar(attr_name[len("primvars:") :])
            if not primvar:
                continue
            path = prim.GetPath().AppendProperty(attr_name)
            times = set(layer.ListTimeSamplesForPath(path))
            times |= set(layer.ListTimeSamplesForPath(prim.GetPath().AppendProperty(attr_name + ":indices")))
            found.append(
                BakedPrimvar(
                    mesh=str(prim.GetPath()),
                    name=str(primvar.GetPrimvarName()),
                    type_name=str(primvar.GetTypeName()),
                    interpolation=str(primvar.GetInterpolation()),
                    element_size=int(primvar.GetElementSize()),
                    times=sorted(float(t) for t in times),
                    indexed=primvar.IsIndexed(),
                )
            )
    return found


def _primvar_base(property_name: str) -> str:
    """``primvars:ao:indices`` -> ``primvars:ao``."""
    return property_name[: -len(":indices")] if property_name.endswith(":indices") else property_name


def describe_bake(path: str | os.PathLike) -> list[str] | None:
    """Lines for ``warp-ao info`` on a baked output: the recorded settings, the primvars and frames, the file size.

    Args:
        path: A stage; a warp-ao output is recognised by its ``customLayerData["warp_ao"]``.

    Returns:
        Indented lines, or None when the file is not a warp-ao output.
    """
    stage = open_stage(path)
    settings = bake_settings(stage)
    if settings is None:
        return None
    primvars = baked_primvars(stage)
    lines = []
    version = settings.get("warp_ao_version", "?")
    method = settings.get("method", "?")
    lines.append(f"  baked by warp-ao {version}, method {method}, frames {settings.get('frames', '?')}")
    lines.append(f"  settings {json.dumps(settings, sort_keys=True)}")
    lines.extend(describe_audit(settings))
    all_times = sorted({t for p in primvars for t in p.times})
    if all_times:
        lines.append(f"  time samples {all_times[0]:g}..{all_times[-1]:g} ({len(all_times)} frames)")
    by_name: dict[str, list[BakedPrimvar]] = {}
    for p in primvars:
        by_name.setdefault(p.name, []).append(p)
    for name, items in by_name.items():
        first = items[0]
        samples = sorted({len(p.times) for p in items})
        count = "/".join(str(s) for s in samples)
        lines.append(
            f"  primvars:{name} ({first.type_name}, {first.interpolation}"
            f"{', indexed' if first.indexed else ''}) on {len(items)} mesh{'' if len(items) == 1 else 'es'}, "
            f"{count} time samples each"
        )
    size = Path(path).stat().st_size
    per_frame = f", {_bytes(size / len(all_times))} per frame" if all_times else ""
    lines.append(f"  layer {Path(path).name}: {_bytes(size)}{per_frame} (the input is sublayered, not copied)")
    return lines


def describe_audit(stage_or_settings) -> list[str]:
    """Lines for a bake's recorded target error and audit of its own error (:mod:`warp_ao.audit`), indented.

    Args:
        stage_or_settings: A stage, a path, or the settings :func:`bake_settings` read; empty when none recorded.
    """
    from warp_ao.audit import Choice, describe

    settings = stage_or_settings if isinstance(stage_or_settings, dict) else bake_settings(stage_or_settings)
    lines = []
    if settings and isinstance(settings.get("target_error"), dict):
        lines.append(f"  {Choice(None, 0, settings['target_error']).line()}")
    if settings and isinstance(settings.get("audit"), dict):
        audit = settings["audit"]
        lines.append(f"  {describe(audit)}")
        for mesh, figures in (audit.get("meshes") or {}).items():
            lines.append(
                f"    {mesh}: mean error {figures['mae']:.4f}, P95 {figures['p95']:.4f}, bias {figures['bias']:+.4f} "
                f"({figures['vertices']} vertices)"
            )
    return lines


def _bytes(count: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if count < 1024 or unit == "GB":
            return f"{count:.0f} {unit}" if unit == "B" else f"{count:.1f} {unit}"
        count /= 1024
    return f"{count:.1f} GB"


def read_primvar(stage: Usd.Stage, mesh_path: str, name: str, time: float) -> tuple[np.ndarray, str] | None:
    """A mesh primvar's flattened value (indices applied) at ``time``.

    Args:
        stage: The stage.
        mesh_path: Mesh prim path.
        name: Primvar name without ``primvars:``.
        time: Time code (the default value when the primvar has no samples).

    Returns:
        ``(values, interpolation)``: float32 values of shape [element_count, components] (components is the tuple
        size times the element size; 1 for scalars), and the interpolation; None when the mesh has no such primvar
        or its value is not numeric.
    """
    prim = stage.GetPrimAtPath(mesh_path)
    if not prim:
        return None
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not primvar or not primvar.HasValue():
        return None
    value = primvar.ComputeFlattened(Usd.TimeCode(time))
    if value is None:
        return None
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        return None
    if not primvar.GetTypeName().isArray:  # a constant primvar may hold a single (non-array) value
        return array.reshape(1, -1), str(primvar.GetInterpolation())
    array = array.reshape(len(array), -1)
    element = max(1, int(primvar.GetElementSize()))
    if element > 1 and len(array) % element == 0:
        array = array.reshape(len(array) // element, -1)
    return array, str(primvar.GetInterpolation())


@dataclass
class CameraSample:
    """A ``UsdGeom.Camera`` at one time, in USD's conventions.

    Attributes:
        path: Camera prim path.
        transform: Camera to world, float64, shape [4, 4], row-vector convention (the camera looks along -Z, +Y up).
        focal_length: Focal length (tenths of a scene unit, as the aperture).
        horizontal_aperture: Horizontal aperture (tenths of a scene unit).
        vertical_aperture: Vertical aperture (tenths of a scene unit).
        horizontal_offset: Horizontal aperture offset (same units).
        vertical_offset: Vertical aperture offset (same units).
        orthographic: True for an orthographic projection.
        clipping_range: Near and far clipping distances (scene units).
    """

    path: str
    transform: np.ndarray
    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    horizontal_offset: float = 0.0
    vertical_offset: float = 0.0
    orthographic: bool = False
    clipping_range: tuple[float, float] = (0.0, math.inf)


def camera_paths(stage: Usd.Stage) -> list[str]:
    """Prim paths of every active ``UsdGeom.Camera`` on the stage, in traversal order."""
    return [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]


def read_camera(stage: Usd.Stage, path: str, time: float) -> CameraSample | None:
    """The camera at ``path`` evaluated at ``time``, or None when there is no camera there."""
    prim = stage.GetPrimAtPath(Sdf.Path(path)) if Sdf.Path.IsValidPathString(path) else None
    if not prim or not prim.IsA(UsdGeom.Camera):
        return None
    camera = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode(time))
    clip = camera.clippingRange
    return CameraSample(
        path=str(prim.GetPath()),
        transform=np.array(camera.transform, dtype=np.float64).reshape(4, 4),
        focal_length=float(camera.focalLength),
        horizontal_aperture=float(camera.horizontalAperture),
        vertical_aperture=float(camera.verticalAperture),
        horizontal_offset=float(camera.horizontalApertureOffset),
        vertical_offset=float(camera.verticalApertureOffset),
        orthographic=camera.projection == camera.Orthographic,
        clipping_range=(float(clip.min), float(clip.max)),
    )

"""Implicit surfaces (``UsdGeom.Sphere``, ``Cube``, ``Cylinder``, ``Cone``, ``Capsule``, ``Plane``) as occluding meshes.

A lookdev floor or a blocked-out set is often a ``Cube`` or a ``Plane``, not a mesh. These prims have no vertices to
bake, but they shadow the meshes around them, so each becomes a fixed tessellation of its own surface in its own
space (the schema's attributes: sizes, radii, ``axis``) that takes part as an occluder only. A time-sampled size or
radius re-tessellates every frame; the topology never changes.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from warp_ao.tessellation import MeshArrays, box, grid_plane, revolve, uv_sphere

IMPLICIT_TYPES = ("Sphere", "Cube", "Cylinder", "Cone", "Capsule", "Plane")
"""Schema type names read as occluders."""

SEGMENTS = 32
"""Vertices around a round surface (a sphere's latitude rings, a cylinder's sections)."""

CUBE_SUBDIVISIONS = 6
"""Quads along each edge of a cube."""

PLANE_SUBDIVISIONS = 8
"""Quads along each side of a plane."""

_SIZES = {
    "Sphere": ("radius",),
    "Cube": ("size",),
    "Cylinder": ("radius", "height"),
    "Cone": ("radius", "height"),
    "Capsule": ("radius", "height"),
    "Plane": ("width", "length"),
}
"""The attributes that size each type (the round ones and the plane also have an ``axis``)."""

# Proper rotations (determinant +1, so outward windings stay outward) from the generators' +Y axis to each axis,
# as row-vector matrices (p @ R).
_FROM_Y = {
    "X": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    "Y": np.eye(3),
    "Z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def implicit_type(prim: Usd.Prim) -> str | None:
    """The prim's type name when it is one of :data:`IMPLICIT_TYPES`, else None."""
    name = prim.GetTypeName()
    return name if name in IMPLICIT_TYPES and prim.IsA(UsdGeom.Gprim) else None


def _attributes(prim: Usd.Prim) -> list[Usd.Attribute]:
    schema = getattr(UsdGeom, prim.GetTypeName())
    return [prim.GetAttribute(name) for name in schema.GetSchemaAttributeNames(False) if name != "extent"]


def shape_might_vary(prim: Usd.Prim) -> bool:
    """True when any attribute that shapes the surface (a size, a radius, the axis) has time samples."""
    return any(attribute.ValueMightBeTimeVarying() for attribute in _attributes(prim))


def _value(prim: Usd.Prim, name: str, time):
    value = prim.GetAttribute(name).Get(time)
    if value is None:
        raise ValueError(name)
    return value


def _along_axis(arrays: MeshArrays, axis: str) -> MeshArrays:
    points, counts, indices = arrays
    return (points.astype(np.float64) @ _FROM_Y[axis]).astype(np.float32), counts, indices


def tessellate(prim: Usd.Prim, time=None) -> MeshArrays:
    """The surface of an implicit prim at ``time`` in its own space, as ``(points, face_vertex_counts,
    face_vertex_indices)`` with outward windings (float32 points [P, 3], int32 counts and indices).

    Raises:
        InputError: A size or radius that is not finite and positive (a Capsule's height may be 0), or an unknown
            axis.
    """
    from warp_ao.scene import InputError

    time = Usd.TimeCode.EarliestTime() if time is None else time
    kind = implicit_type(prim)
    path = prim.GetPath()
    try:
        values = {name: float(_value(prim, name, time)) for name in _SIZES[kind]}
        axis = str(_value(prim, "axis", time)) if kind not in ("Sphere", "Cube") else "Y"
    except ValueError as error:
        raise InputError(f"{kind} {path} has no {error}") from None
    if axis not in _FROM_Y:
        raise InputError(f"{kind} {path} has axis {axis!r}; expected X, Y or Z")
    # (A capsule of height 0 is a sphere.)
    zero_allowed = {("Capsule", "height")}
    bad = [
        k for k, v in values.items() if not v >= 0.0 or not np.isfinite(v) or (v == 0 and (kind, k) not in zero_allowed)
    ]
    if bad:
        raise InputError(f"{kind} {path} has {bad[0]} {values[bad[0]]:g}; it must be finite and positive")
    n = SEGMENTS
    if kind == "Sphere":
        return uv_sphere(values["radius"], segments=n, rings=n // 2)
    if kind == "Cube":
        return box(values["size"], subdivisions=CUBE_SUBDIVISIONS)
    if kind == "Plane":
        # Width along x (along z for axis X), length along y (along z for axis Y), the normal along +axis.
        width, length = values["width"], values["length"]
        if axis == "X":
            return _along_axis(grid_plane((length, width), PLANE_SUBDIVISIONS), "X")
        return _along_axis(grid_plane((width, length), PLANE_SUBDIVISIONS), axis)
    r, h = values["radius"], values["height"]
    if kind == "Cylinder":
        side = np.linspace(-0.5 * h, 0.5 * h, 5)
        axial = np.concatenate([[-0.5 * h], side, [0.5 * h]])
        radial = np.concatenate([[0.5 * r], np.full(len(side), r), [0.5 * r]])
        return _along_axis(revolve(axial, radial, n, bottom=-0.5 * h, top=0.5 * h), axis)
    if kind == "Cone":
        k = np.arange(5)
        axial = np.concatenate([[-0.5 * h], -0.5 * h + h * k / 5])
        radial = np.concatenate([[0.5 * r], r * (1.0 - k / 5)])
        return _along_axis(revolve(axial, radial, n, bottom=-0.5 * h, top=0.5 * h), axis)
    # Capsule: a cylinder of the given height between two hemispheres of the radius.
    theta = 0.5 * np.pi * np.arange(1, n // 4 + 1) / (n // 4)
    low = -0.5 * h - r * np.cos(theta)
    high = (0.5 * h + r * np.cos(theta))[::-1]
    axial = np.concatenate([low, high])
    radial = np.concatenate([r * np.sin(theta), (r * np.sin(theta))[::-1]])
    return _along_axis(revolve(axial, radial, n, bottom=-0.5 * h - r, top=0.5 * h + r), axis)

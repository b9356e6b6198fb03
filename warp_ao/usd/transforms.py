"""Whether prims' transforms change over time (the stage reader and the light reader both ask)."""

from __future__ import annotations

from pxr import Usd, UsdGeom


def transform_might_vary(prim: Usd.Prim, *, below: Usd.Prim | None = None) -> bool:
    """True when the local-to-world transform of ``prim`` (its own or an ancestor's) may change over time; with
    ``below``, only the transforms of ``prim`` and its ancestors below that one count."""
    while prim and prim != below and not prim.IsPseudoRoot():
        xformable = UsdGeom.Xformable(prim)
        if xformable and xformable.TransformMightBeTimeVarying():
            return True
        prim = prim.GetParent()
    return False

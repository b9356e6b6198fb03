"""Reading a baked ``primvars:shTransfer`` and writing ``primvars:environmentIrradiance`` over it (``warp-ao relight``).

The relit layer sublayers the baked one (which sublayers the input), authors one time sample per frame of the
transfer, and is written under a temporary name and renamed when complete, as a bake's layer is
(:class:`warp_ao.usd.writer.OutputLayer`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from warp_ao.scene import InputError, Scene
from warp_ao.usd.reader import open_stage
from warp_ao.usd.writer import OutputLayer

TRANSFER_NAME = "shTransfer"
IRRADIANCE_NAME = "primvars:environmentIrradiance"

#: Frames authored between saves of the relit layer (saved samples become file-backed: memory stays flat).
_SAVE_EVERY = 48


@dataclass
class TransferMesh:
    """One mesh's baked transfer.

    Attributes:
        path: Mesh prim path.
        coefficients: Coefficients per vertex (the primvar's elementSize: 9 or 16).
        times: Its time samples, sorted (empty: a default value only, a static bake).
    """

    path: str
    coefficients: int
    times: list[float]


class BakedTransfer:
    """The transfer primvars of a baked stage.

    Args:
        path: The baked layer (a warp-ao output written with ``--transfer``), or any stage over one.

    Raises:
        InputError: The file cannot be opened, or no mesh has a ``primvars:shTransfer``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = str(path)
        self.stage = stage = open_stage(path)
        self.meshes: list[TransferMesh] = []
        self._attributes = {}
        for prim in stage.Traverse():
            if not prim.IsA(UsdGeom.Mesh):
                continue
            primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(TRANSFER_NAME)
            if not primvar or not primvar.HasValue():
                continue
            size = int(primvar.GetElementSize())
            if size not in (9, 16):
                raise InputError(f"{prim.GetPath()}: primvars:{TRANSFER_NAME} has elementSize {size}, not 9 or 16")
            attribute = primvar.GetAttr()
            times = sorted(float(t) for t in attribute.GetTimeSamples())
            self.meshes.append(TransferMesh(str(prim.GetPath()), size, times))
            self._attributes[str(prim.GetPath())] = attribute
        if not self.meshes:
            raise InputError(f"{path} has no primvars:{TRANSFER_NAME}; bake it with --transfer sh2 (or sh3)")
        default_prim = stage.GetDefaultPrim()
        self.scene = Scene(
            meshes=[],
            up_axis=str(UsdGeom.GetStageUpAxis(stage)),
            meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
            time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
            start_time_code=float(stage.GetStartTimeCode()),
            end_time_code=float(stage.GetEndTimeCode()),
            default_prim=default_prim.GetName() if default_prim else None,
        )
        """The stage metadata the relit layer copies (no meshes)."""

    @property
    def up_axis(self) -> str:
        """The stage's up axis, ``"Y"`` or ``"Z"``."""
        return self.scene.up_axis

    @property
    def coefficients(self) -> int:
        """The most coefficients per vertex of any mesh (9 or 16)."""
        return max(m.coefficients for m in self.meshes)

    def transfer(self, mesh: TransferMesh, time: float | None) -> np.ndarray:
        """One mesh's transfer at ``time`` (None: the default value), float32, shape [point_count, coefficients].

        Raises:
            InputError: The value's length is not a whole number of vertices.
        """
        code = Usd.TimeCode.Default() if time is None else Usd.TimeCode(time)
        value = np.asarray(self._attributes[mesh.path].Get(code), dtype=np.float32)
        if value.size % mesh.coefficients:
            raise InputError(f"{mesh.path}: primvars:{TRANSFER_NAME} has {value.size} values, not a multiple of "
                             f"{mesh.coefficients}")  # fmt: skip
        return value.reshape(-1, mesh.coefficients)


def write_relit(
    baked: BakedTransfer,
    output_path: str | os.PathLike,
    light: Callable[[np.ndarray], np.ndarray],
    *,
    settings: dict,
) -> tuple[str, int]:
    """Author ``primvars:environmentIrradiance`` (color3f[], vertex) per mesh and frame of the transfer.

    Args:
        baked: The baked transfer.
        output_path: The relit layer (``.usda``/``.usdc``/``.usd``); it sublayers ``baked.path``.
        light: Irradiance from a transfer: [point_count, coefficients] -> RGB [point_count, 3].
        settings: Recorded in the layer's ``customLayerData["warp_ao"]``.

    Returns:
        ``(written path, samples authored)``. Nothing is left behind on an error.
    """
    layer = OutputLayer(output_path, baked.path, baked.scene, settings=settings)
    written = 0
    try:
        for mesh in baked.meshes:
            for time in mesh.times or [None]:
                values = light(baked.transfer(mesh, time))
                layer.set_primvar(mesh.path, IRRADIANCE_NAME, "color3f[]", "vertex", time, values)
                written += 1
                if written % _SAVE_EVERY == 0:
                    layer.save()
        path = layer.commit()
    except BaseException:
        layer.discard()
        raise
    return str(path), written

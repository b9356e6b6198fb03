"""Relighting a baked transfer under a distant environment, without baking again (``warp-ao relight``).

Each vertex and frame of a bake written with ``--transfer`` gets ``primvars:environmentIrradiance = pi * sum_i l_i
T_i`` (:func:`warp_ao.transfer.irradiance`) for the environment's SH radiance ``l``: a lat-long image projected by
:func:`warp_ao.transfer.latlong_sh`, a constant colour, or coefficients given directly; turned about the stage's up
axis by ``rotate`` degrees.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warp_ao.scene import InputError
from warp_ao.transfer import CONVENTION, constant_sh, irradiance, latlong_sh, parse_sh_values, rotate_sh


@dataclass
class RelightSummary:
    """What a relight did.

    Attributes:
        output_path: The written layer.
        mesh_count: Meshes relit.
        sample_count: Time samples authored (meshes times frames).
        seconds: Wall time, reading and writing included.
    """

    output_path: str
    mesh_count: int
    sample_count: int
    seconds: float

    def line(self) -> str:
        """One-line summary for the CLI."""
        return (
            f"relit {self.mesh_count} meshes ({self.sample_count} samples) to {self.output_path} "
            f"in {self.seconds:.2f} s"
        )


def environment_sh(
    *,
    dome: str | os.PathLike | None = None,
    dome_color=None,
    dome_sh=None,
    rotate: float = 0.0,
    up_axis: str = "Y",
    count: int = 9,
) -> tuple[np.ndarray, dict]:
    """The SH radiance of one environment option, turned ``rotate`` degrees about ``up_axis``.

    Args:
        dome: A lat-long radiance image (:func:`warp_ao.lights.load_latlong` reads it).
        dome_color: A constant RGB radiance (three numbers, or one for grey).
        dome_sh: SH radiance coefficients, 9 or 16 numbers (grey) or an array [count, 3].
        rotate: Degrees about the up axis (right-handed).
        up_axis: ``"Y"`` or ``"Z"``.
        count: Coefficients to project a dome onto (9 or 16).

    Returns:
        ``(coefficients float64 [count or len(dome_sh), 3], what to record)``.

    Raises:
        InputError: None or several of the options, a missing or unreadable dome file, bad numbers.
    """
    given = [name for name, value in (("dome", dome), ("dome_color", dome_color), ("dome_sh", dome_sh)) if value
             is not None]  # fmt: skip
    if len(given) != 1:
        raise InputError("give exactly one environment: --dome FILE, --dome-color R,G,B or --dome-sh l0,...,l8")
    if not np.isfinite(rotate):
        raise InputError(f"--rotate must be a finite angle in degrees, got {rotate}")
    if dome is not None:
        if not Path(dome).is_file():
            raise InputError(f"dome file not found: {dome}")
        from warp_ao.lights import load_latlong

        sh = latlong_sh(load_latlong(str(dome)), up_axis, count)
        record = {"dome": str(Path(dome).resolve()), "quadrature": "texel centres weighted by exact solid angle"}
    elif dome_color is not None:
        color = np.asarray(dome_color, dtype=np.float64).reshape(-1)
        if color.size not in (1, 3) or not np.isfinite(color).all():
            raise InputError(f"--dome-color needs R,G,B (three finite numbers), got {color.size}")
        sh = constant_sh(np.broadcast_to(color, 3), count)
        record = {"dome_color": np.broadcast_to(color, 3).tolist()}
    else:
        sh = parse_sh_values(dome_sh) if isinstance(dome_sh, str) else np.asarray(dome_sh, dtype=np.float64)
        if sh.ndim == 1:
            sh = np.repeat(sh[:, None], 3, axis=1)
        if sh.shape not in ((9, 3), (16, 3)) or not np.isfinite(sh).all():
            raise InputError(f"--dome-sh needs 9 (or 16) finite SH coefficients, got shape {sh.shape}")
        record = {"dome_sh": sh.tolist()}
    if rotate:
        sh = rotate_sh(sh, float(rotate), up_axis)
    record["rotate_degrees"] = float(rotate)
    return sh, record


def relight(
    baked_path: str | os.PathLike,
    output_path: str | os.PathLike,
    *,
    dome: str | os.PathLike | None = None,
    dome_color=None,
    dome_sh=None,
    rotate: float = 0.0,
) -> RelightSummary:
    """Write ``primvars:environmentIrradiance`` for every vertex and frame of a baked transfer.

    Args:
        baked_path: A bake written with ``transfer="sh2"`` or ``"sh3"``.
        output_path: The new layer; it sublayers ``baked_path``, which is never modified.
        dome, dome_color, dome_sh, rotate: The environment (exactly one of the first three; see
            :func:`environment_sh`).

    Returns:
        A :class:`RelightSummary`.

    Raises:
        InputError: Bad options, a missing dome file, a bake without a transfer; no output is left behind.
    """
    from warp_ao.usd.relit import BakedTransfer, write_relit
    from warp_ao.usd.writer import check_output_path

    started = time.perf_counter()
    check_output_path(output_path, baked_path)
    # The options are checked before the stage is read, so that a typo fails fast (a dome is read once, below).
    if dome is None:
        environment_sh(dome_color=dome_color, dome_sh=dome_sh, rotate=rotate)
    elif dome_color is not None or dome_sh is not None:
        environment_sh(dome=dome, dome_color=dome_color, dome_sh=dome_sh)
    elif not Path(dome).is_file():
        raise InputError(f"dome file not found: {dome}")
    baked = BakedTransfer(baked_path)
    sh, record = environment_sh(
        dome=dome, dome_color=dome_color, dome_sh=dome_sh, rotate=rotate, up_axis=baked.up_axis,
        count=baked.coefficients,
    )  # fmt: skip
    environment = sh.astype(np.float32)
    settings = {"relight": {**record, "coefficients": environment.tolist(), **CONVENTION}}
    path, samples = write_relit(
        baked, output_path, lambda transfer: irradiance(transfer, environment), settings=settings
    )
    return RelightSummary(path, len(baked.meshes), samples, time.perf_counter() - started)

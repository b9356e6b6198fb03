"""Per-vertex spherical-harmonic radiance transfer, and relighting from it (host side, numpy).

The transfer of a receiver with unit normal ``n`` is

    ``T_i = (1/pi) * integral over the sphere of V(w) max(0, n.w) Y_i(w) dw``

with the visibility ``V`` of the accessibility (unbounded rays, any face occludes) and the real SH basis ``Y_i`` of
:mod:`warp_ao.kernels.sh` (orders 0-2, 9 coefficients, or 0-3, 16), in the stage's world axes. Then the
accessibility is ``2 sqrt(pi) T_0``, and a distant radiance ``L(w) = sum_i l_i Y_i(w)`` gives the irradiance from the
unoccluded directions ``E = pi * sum_i l_i T_i``: relighting is a dot product per vertex and frame.

Environments (:func:`latlong_sh`, :func:`constant_sh`, :func:`rotate_sh`) are given as SH radiance coefficients,
float64, shape [coefficients, 3] (RGB).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from warp_ao.kernels.sh import basis_values as sh_basis
from warp_ao.scene import InputError

ORDERS = {"sh2": 9, "sh3": 16}
"""``--transfer`` choices and their coefficients per vertex."""

PRIMVAR = "primvars:shTransfer"
"""The transfer's primvar: float[] with elementSize 9 or 16, vertex interpolation, one time sample per frame."""

CONVENTION = {
    "primvar": "primvars:shTransfer (float[], elementSize = coefficients, vertex)",
    "basis": (
        "real spherical harmonics without the Condon-Shortley phase, in the stage's world axes: Y00 = 0.282095; "
        "Y1-1 = 0.488603 y, Y10 = 0.488603 z, Y11 = 0.488603 x; Y2-2 = 1.092548 xy, Y2-1 = 1.092548 yz, "
        "Y20 = 0.315392 (3z^2 - 1), Y21 = 1.092548 xz, Y22 = 0.546274 (x^2 - y^2); order 3: Y3-3 = 0.590044 "
        "y (3x^2 - y^2), Y3-2 = 2.890611 xyz, Y3-1 = 0.457046 y (5z^2 - 1), Y30 = 0.373176 z (5z^2 - 3), "
        "Y31 = 0.457046 x (5z^2 - 1), Y32 = 1.445306 z (x^2 - y^2), Y33 = 0.590044 x (x^2 - 3y^2)"
    ),
    "ordering": "by band l, then m = -l..l: (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1), (2,0), (2,1), (2,2), ...",
    "formula": (
        "T_i = (1/pi) * integral over the sphere of V(w) max(0, n.w) Y_i(w) dw, V = 1 where a ray from the vertex "
        "escapes (unbounded, any face occludes); ao = 2 sqrt(pi) T_0; a distant radiance L(w) = sum_i l_i Y_i(w) "
        "gives the irradiance E = pi * sum_i l_i T_i"
    ),
}
"""The convention written into ``customLayerData`` of every layer that holds or uses a transfer."""

_Y0 = 0.282095
_CLAMPED_COSINE = (math.sqrt(math.pi) / 2.0, math.sqrt(math.pi / 3.0), math.sqrt(5.0 * math.pi) / 8.0, 0.0)
"""Zonal SH coefficients of ``max(0, cos theta)`` for bands 0-3 (Ramamoorthi & Hanrahan 2001)."""


def coefficient_count(order: str) -> int:
    """Coefficients per vertex of a ``--transfer`` choice (see :data:`ORDERS`).

    Raises:
        InputError: Not one of :data:`ORDERS`.
    """
    if order not in ORDERS:
        raise InputError(f"unknown transfer {order!r}; choose from {', '.join(ORDERS)}")
    return ORDERS[order]


def open_transfer(receiver_count: int, coefficients: int, normals: np.ndarray | None = None) -> np.ndarray:
    """Transfer of receivers that nothing occludes: the clamped cosine about each normal,
    ``T_lm = (1/pi) * c_l * sqrt(4 pi / (2l + 1)) * Y_lm(n)`` with its zonal coefficients ``c_l``.

    Args:
        receiver_count: Receivers.
        coefficients: 0, 9 or 16.
        normals: Unit normals, shape [receiver_count, 3]; None or a zero row gives the constant term alone
            (``1 / (2 sqrt(pi))``: accessibility 1 with no direction).

    Returns:
        Float32, shape [receiver_count, coefficients].
    """
    out = np.zeros((receiver_count, coefficients), dtype=np.float64)
    if coefficients == 0 or receiver_count == 0:
        return out.astype(np.float32)
    out[:, 0] = _Y0 * _CLAMPED_COSINE[0] * 2.0 * math.sqrt(math.pi) / math.pi
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64).reshape(receiver_count, 3)
        lengths = np.linalg.norm(normals, axis=1)
        has = lengths > 0.0
        basis = sh_basis(normals[has] / lengths[has, None], coefficients)
        bands = np.repeat(np.arange(4), [1, 3, 5, 7])[:coefficients]
        scale = np.array([_CLAMPED_COSINE[b] * math.sqrt(4.0 * math.pi / (2 * b + 1)) / math.pi for b in bands])
        out[has] = basis * scale
    return out.astype(np.float32)


@functools.lru_cache(maxsize=4)
def rotation_table(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed directions and the inverse basis matrix that :func:`warp_ao.kernels.sh.sh_rotate` rotates with.

    The directions are the best conditioned of 64 seeded random sets (condition number of ``A[k, j] = Y_j(u_k)``
    about 10 for 9 coefficients, 20 for 16), so the float32 rotation keeps about six digits.

    Returns:
        ``(directions [count, 3], inverse [count, count])``, float32.
    """
    rng = np.random.default_rng(20240537)
    best = None
    for _ in range(64):
        u = rng.normal(size=(count, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        a = sh_basis(u, count)
        condition = np.linalg.cond(a)
        if best is None or condition < best[0]:
            best = (condition, u, a)
    _, u, a = best
    return u.astype(np.float32), np.linalg.inv(a).astype(np.float32)


def rotation_matrix(rotation: np.ndarray, count: int) -> np.ndarray:
    """The SH rotation of ``count`` coefficients for a rotation of directions ``w -> rotation @ w``: coefficients
    ``c`` of ``f`` map to ``D @ c``, those of ``g(w) = f(rotation^T w)``.

    Args:
        rotation: Orthonormal 3x3 matrix.
        count: 9 or 16.

    Returns:
        ``D``, float64, shape [count, count].
    """
    directions, inverse = rotation_table(count)
    u = directions.astype(np.float64)
    # Rows u_k^T R are the directions R^T u_k at which f is evaluated.
    return np.linalg.inv(sh_basis(u, count)) @ sh_basis(u @ np.asarray(rotation, dtype=np.float64), count)


def up_rotation(degrees: float, up_axis: str) -> np.ndarray:
    """Rotation by ``degrees`` about the stage's up axis (``"Y"`` or ``"Z"``), right-handed, float64 [3, 3]."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    if up_axis == "Z":
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotate_sh(environment: np.ndarray, degrees: float, up_axis: str) -> np.ndarray:
    """An environment's SH coefficients [count, 3] turned ``degrees`` about the up axis."""
    environment = np.asarray(environment, dtype=np.float64)
    return rotation_matrix(up_rotation(degrees, up_axis), len(environment)) @ environment


def constant_sh(color, count: int = 9) -> np.ndarray:
    """SH coefficients of a constant radiance ``color`` (RGB): ``l_0 = 2 sqrt(pi) * color``, float64 [count, 3]."""
    out = np.zeros((count, 3))
    out[0] = 2.0 * math.sqrt(math.pi) * np.broadcast_to(np.asarray(color, dtype=np.float64), 3)
    return out


def latlong_sh(texture: np.ndarray, up_axis: str = "Y", count: int = 9) -> np.ndarray:
    """Project a lat-long radiance image onto SH.

    Quadrature: every texel is one sample at its centre direction, weighted by its exact solid angle
    ``(2 pi / width) * (sin(top latitude) - sin(bottom latitude))`` (the weights sum to ``4 pi``):
    ``l_i = sum over texels of L(texel) Y_i(centre) * solid angle``. The image's layout is OpenEXR's
    (:func:`warp_ao.lights.latlong_directions`: top row up, longitude 0 along the map's +Z, +pi at the left); its up
    is the stage's up axis (on a Z-up stage the map's +Y is world +Z and its +Z is world -Y).

    Args:
        texture: Linear RGB radiance, shape [height, width, 3].
        up_axis: The stage's up axis, ``"Y"`` or ``"Z"``.
        count: Coefficients, 9 or 16.

    Returns:
        Float64, shape [count, 3].
    """
    from warp_ao.lights import latlong_directions

    texture = np.asarray(texture, dtype=np.float64)
    height, width = texture.shape[:2]
    local, _ = latlong_directions(height, width)
    edges = 0.5 * math.pi - math.pi * np.arange(height + 1) / height
    solid = (2.0 * math.pi / width) * (np.sin(edges[:-1]) - np.sin(edges[1:]))
    world = local if up_axis == "Y" else np.stack([local[..., 0], -local[..., 2], local[..., 1]], axis=-1)
    basis = sh_basis(world, count) * solid[:, None, None]
    return np.einsum("hwk,hwc->kc", basis, texture)


def parse_sh_values(text: str) -> np.ndarray:
    """``--dome-sh l0,...,l8`` (9 or 16 comma-separated numbers, the same for R, G and B) as float64 [count, 3].

    Raises:
        InputError: Not numbers, or not 9 or 16 of them.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--dome-sh must be comma-separated numbers, got {text!r}") from None
    if len(values) not in (9, 16) or not all(math.isfinite(v) for v in values):
        raise InputError(f"--dome-sh needs 9 (or 16) finite SH coefficients l0,...,l8, got {len(values)}")
    return np.repeat(np.asarray(values)[:, None], 3, axis=1)


def irradiance(transfer: np.ndarray, environment: np.ndarray) -> np.ndarray:
    """Irradiance from unoccluded directions, ``E = pi * sum_i l_i T_i``, per receiver.

    Args:
        transfer: Per-receiver transfer, shape [receiver_count, coefficients].
        environment: SH radiance, shape [count, 3]; the common leading coefficients are used (a 16-coefficient
            environment relights a 9-coefficient transfer with its first 9, and the other way round).

    Returns:
        RGB irradiance, float32, shape [receiver_count, 3].
    """
    transfer = np.asarray(transfer, dtype=np.float32)
    n = min(transfer.shape[1], len(environment))
    return (transfer[:, :n] @ (math.pi * np.asarray(environment[:n], dtype=np.float64)).astype(np.float32)).astype(
        np.float32
    )

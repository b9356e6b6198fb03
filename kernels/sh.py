"""Real spherical harmonics for the radiance transfer: the basis at a direction, and rotation of coefficients.

Convention (the one ``primvars:shTransfer`` is written in): real SH without the Condon-Shortley phase, in the
stage's world axes, ordered by band ``l`` and then ``m = -l..l``:

- ``Y_0^0 = 0.282095``
- ``Y_1^-1 = 0.488603 y``, ``Y_1^0 = 0.488603 z``, ``Y_1^1 = 0.488603 x``
- ``Y_2^-2 = 1.092548 xy``, ``Y_2^-1 = 1.092548 yz``, ``Y_2^0 = 0.315392 (3z^2 - 1)``, ``Y_2^1 = 1.092548 xz``,
  ``Y_2^2 = 0.546274 (x^2 - y^2)``
- ``Y_3^-3 = 0.590044 y (3x^2 - y^2)``, ``Y_3^-2 = 2.890611 xyz``, ``Y_3^-1 = 0.457046 y (5z^2 - 1)``,
  ``Y_3^0 = 0.373176 z (5z^2 - 3)``, ``Y_3^1 = 0.457046 x (5z^2 - 1)``, ``Y_3^2 = 1.445306 z (x^2 - y^2)``,
  ``Y_3^3 = 0.590044 x (x^2 - 3y^2)``

Rotation (:func:`sh_rotate`): rotations keep each band to itself, so a function of bands 0..L is fixed by its values
at ``(L + 1)^2`` directions in general position. Coefficients given in a receiver's tangent frame are turned into
world ones by evaluating the function at fixed world directions ``u_k`` (taken into the frame) and applying the
inverse of the matrix ``A[k, j] = Y_j(u_k)`` (:func:`warp_ao.transfer.rotation_table`, computed on the host).
"""

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

MAX_COEFFICIENTS = 16
"""Coefficients of the largest basis (order 3)."""

sh_vector_t = wp.types.vector(length=MAX_COEFFICIENTS, dtype=wp.float32)
"""Up to 16 SH coefficients (unused ones 0)."""


def basis_values(d: np.ndarray, count: int = 16) -> np.ndarray:
    """The first ``count`` (9 or 16) basis functions at unit directions ``d`` [..., 3] on the host, float64
    [..., count]: :func:`sh_basis` in numpy."""
    d = np.asarray(d, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    values = [
        np.full_like(x, 0.282095),
        0.488603 * y,
        0.488603 * z,
        0.488603 * x,
        1.092548 * x * y,
        1.092548 * y * z,
        0.315392 * (3.0 * z * z - 1.0),
        1.092548 * x * z,
        0.546274 * (x * x - y * y),
        0.590044 * y * (3.0 * x * x - y * y),
        2.890611 * x * y * z,
        0.457046 * y * (5.0 * z * z - 1.0),
        0.373176 * z * (5.0 * z * z - 3.0),
        0.457046 * x * (5.0 * z * z - 1.0),
        1.445306 * z * (x * x - y * y),
        0.590044 * x * (x * x - 3.0 * y * y),
    ]
    return np.stack(values[:count], axis=-1)


@wp.func
def sh_basis(d: wp.vec3) -> sh_vector_t:
    """The 16 real SH basis functions of orders 0-3 at unit direction ``d`` (see the module's convention)."""
    x = d[0]
    y = d[1]
    z = d[2]
    out = sh_vector_t()
    out[0] = 0.282095
    out[1] = 0.488603 * y
    out[2] = 0.488603 * z
    out[3] = 0.488603 * x
    out[4] = 1.092548 * x * y
    out[5] = 1.092548 * y * z
    out[6] = 0.315392 * (3.0 * z * z - 1.0)
    out[7] = 1.092548 * x * z
    out[8] = 0.546274 * (x * x - y * y)
    out[9] = 0.590044 * y * (3.0 * x * x - y * y)
    out[10] = 2.890611 * x * y * z
    out[11] = 0.457046 * y * (5.0 * z * z - 1.0)
    out[12] = 0.373176 * z * (5.0 * z * z - 3.0)
    out[13] = 0.457046 * x * (5.0 * z * z - 1.0)
    out[14] = 1.445306 * z * (x * x - y * y)
    out[15] = 0.590044 * x * (x * x - 3.0 * y * y)
    return out


@wp.func
def sh_rotate(
    local: sh_vector_t,
    tx: wp.vec3,
    ty: wp.vec3,
    tz: wp.vec3,
    directions: wp.array(dtype=wp.vec3),
    inverse: wp.array2d(dtype=wp.float32),
) -> sh_vector_t:
    """World coefficients of a function given by its coefficients ``local`` in the frame ``(tx, ty, tz)``.

    Args:
        local: Coefficients in the frame whose x, y, z axes are the world vectors ``tx``, ``ty``, ``tz``.
        tx, ty, tz: Orthonormal frame axes in world space.
        directions: Fixed world directions ``u_k``, shape [count] (count = 9 or 16: the coefficients used).
        inverse: Inverse of ``A[k, j] = Y_j(u_k)``, shape [count, count].

    Returns:
        The world coefficients (entries from ``count`` on are 0).
    """
    count = directions.shape[0]
    values = sh_vector_t()
    for k in range(count):
        u = directions[k]
        y = sh_basis(wp.vec3(wp.dot(u, tx), wp.dot(u, ty), wp.dot(u, tz)))
        s = float(0.0)
        for j in range(count):
            s += local[j] * y[j]
        values[k] = s
    out = sh_vector_t()
    for j in range(count):
        s = float(0.0)
        for k in range(count):
            s += inverse[j, k] * values[k]
        out[j] = s
    return out

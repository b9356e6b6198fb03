"""Skinning: rest points of one mesh to world-space points, per frame, exactly as UsdSkel computes them.

Order of operations (the same as ``UsdSkel.BakeSkinning``):

1. blend shapes, in mesh space: ``p += w[s] * offset`` for every sub-shape ``s`` that moves the point
   (``UsdSkelBlendShapeQuery::ComputeDeformedPoints``; sub-shape weights with ``|w| < 1e-6`` are skipped);
2. joint skinning to skeleton space (``UsdSkelSkinPoints``): ``classicLinear`` (linear blend skinning) or
   ``dualQuaternion`` (dual quaternion skinning, with USD's split of each joint matrix into a dual quaternion
   and a 3x3 scale/shear that is blended linearly first);
3. the skeleton's local-to-world transform.

Meshes bound to a skeleton only for blend shapes (no joint influences) are not skinned: UsdSkel leaves their
points in mesh space, so step 2 is skipped and step 3 uses the mesh's own local-to-world transform.

Host matrices follow USD's row-vector convention (``p' = p @ M``, float64); the kernels receive float32
matrices transposed to Warp's column convention. Per-joint data are combined on the host in float64 once per
frame (``geomBind @ skinning @ skelToWorld`` for linear blend skinning), so the kernels only do float32 sums.

This module holds the kernels and the launchers of rigid transforms: :func:`transform_mesh_points` (a rigid 4x4 per
mesh, many meshes in one launch; :func:`transform_points` for one). The host side of skinning, which prepares the
joints and launches the skinning kernels, is :mod:`warp_ao.skinning` (:class:`warp_ao.skinning.SkinningData`, uploaded
once, ``skin()`` per frame).
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


# GfDualQuatd::Normalize default eps (GF_MIN_VECTOR_LENGTH): shorter blended rotations become the identity.
DUAL_QUAT_NORMALIZE_EPS = 1e-10


# ---------------------------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------------------------


@wp.func
def blend_shape_point(
    i: int,
    rest_points: wp.array(dtype=wp.vec3),
    bs_point_start: wp.array(dtype=wp.int32),
    bs_subshape: wp.array(dtype=wp.int32),
    bs_offset: wp.array(dtype=wp.vec3),
    subshape_weights: wp.array(dtype=wp.float32),
):
    """Rest point ``i`` plus its weighted sub-shape offsets, in mesh space (point-major CSR, sub-shape order)."""
    p = rest_points[i]
    for k in range(bs_point_start[i], bs_point_start[i + 1]):
        p = p + subshape_weights[bs_subshape[k]] * bs_offset[k]
    return p


@wp.func
def quat_rotate_xyzw(q: wp.vec4, v: wp.vec3):
    """Rotate ``v`` by the unit quaternion ``q`` stored as (x, y, z, w) (GfQuatd::Transform)."""
    u = wp.vec3(q[0], q[1], q[2])
    t = 2.0 * wp.cross(u, v)
    return v + q[3] * t + wp.cross(u, t)


@wp.kernel
def transform_mesh_points_kernel(
    points: wp.array(dtype=wp.vec3),
    point_mesh: wp.array(dtype=wp.int32),
    point_target: wp.array(dtype=wp.int32),
    matrices: wp.array(dtype=wp.mat44),
    out: wp.array(dtype=wp.vec3),
):
    """``out[point_target[i]] = points[i]`` transformed by its mesh's affine ``matrices[point_mesh[i]]`` (column
    convention): the rigid meshes of a scene in one launch, whatever their number."""
    i = wp.tid()
    out[point_target[i]] = wp.transform_point(matrices[point_mesh[i]], points[i])


@wp.kernel
def first_non_finite_kernel(points: wp.array(dtype=wp.vec3), first: wp.array(dtype=wp.int32)):
    """Lowers ``first[0]`` to the index of every point with a NaN or infinite coordinate: the frame's finite-value
    check on the device, read back as one int instead of every point."""
    i = wp.tid()
    p = points[i]
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        wp.atomic_min(first, 0, i)


@wp.kernel
def blend_shape_transform_kernel(
    rest_points: wp.array(dtype=wp.vec3),
    bs_point_start: wp.array(dtype=wp.int32),
    bs_subshape: wp.array(dtype=wp.int32),
    bs_offset: wp.array(dtype=wp.vec3),
    subshape_weights: wp.array(dtype=wp.float32),
    matrix: wp.mat44,
    out: wp.array(dtype=wp.vec3),
):
    """Blend shapes only (no joint influences), then the mesh's local-to-world ``matrix``."""
    i = wp.tid()
    p = blend_shape_point(i, rest_points, bs_point_start, bs_subshape, bs_offset, subshape_weights)
    out[i] = wp.transform_point(matrix, p)


@wp.kernel
def skin_lbs_kernel(
    rest_points: wp.array(dtype=wp.vec3),
    bs_point_start: wp.array(dtype=wp.int32),
    bs_subshape: wp.array(dtype=wp.int32),
    bs_offset: wp.array(dtype=wp.vec3),
    subshape_weights: wp.array(dtype=wp.float32),
    joint_indices: wp.array2d(dtype=wp.int32),
    joint_weights: wp.array2d(dtype=wp.float32),
    joint_matrices: wp.array(dtype=wp.mat44),
    world_translation: wp.vec3,
    out: wp.array(dtype=wp.vec3),
):
    """Linear blend skinning to world space.

    ``joint_matrices[j]`` = geomBind @ skinning[j] @ (skelToWorld without its translation), column convention;
    the translation is added once after the weighted sum, so un-normalised weights scale the skeleton-space
    result exactly as UsdSkel does before the skeleton's transform is applied.
    """
    i = wp.tid()
    p = blend_shape_point(i, rest_points, bs_point_start, bs_subshape, bs_offset, subshape_weights)
    acc = wp.vec3(0.0)
    for k in range(joint_indices.shape[1]):
        w = joint_weights[i, k]
        if w != 0.0:
            acc = acc + w * wp.transform_point(joint_matrices[joint_indices[i, k]], p)
    out[i] = acc + world_translation


@wp.kernel
def skin_dqs_kernel(
    rest_points: wp.array(dtype=wp.vec3),
    bs_point_start: wp.array(dtype=wp.int32),
    bs_subshape: wp.array(dtype=wp.int32),
    bs_offset: wp.array(dtype=wp.vec3),
    subshape_weights: wp.array(dtype=wp.float32),
    joint_indices: wp.array2d(dtype=wp.int32),
    joint_weights: wp.array2d(dtype=wp.float32),
    geom_bind: wp.mat44,
    joint_real: wp.array(dtype=wp.vec4),
    joint_dual: wp.array(dtype=wp.vec4),
    joint_scale: wp.array(dtype=wp.mat33),
    has_joint_scale: int,
    skel_to_world: wp.mat44,
    out: wp.array(dtype=wp.vec3),
):
    """Dual quaternion skinning to world space, following OpenUSD's ``_SkinPointsDQS`` step by step.

    Quaternions are (x, y, z, w). ``joint_scale`` is each joint's scale/shear 3x3 in column convention; it is
    blended linearly (like LBS) only when ``has_joint_scale`` is nonzero, as USD does.
    """
    i = wp.tid()
    p = blend_shape_point(i, rest_points, bs_point_start, bs_subshape, bs_offset, subshape_weights)
    initial = wp.transform_point(geom_bind, p)
    k_count = joint_indices.shape[1]

    # Pivot: the first influence with the largest weight; all joints are flipped onto its hemisphere.
    pivot = wp.vec4(0.0)
    maxw = wp.float32(-1.0)  # a dynamic variable: it changes inside the loop
    for k in range(k_count):
        w = joint_weights[i, k]
        if k == 0 or maxw < w:
            maxw = w
            pivot = joint_real[joint_indices[i, k]]

    scaled = wp.vec3(0.0)
    real = wp.vec4(0.0)
    dual = wp.vec4(0.0)
    for k in range(k_count):
        w = joint_weights[i, k]
        if w != 0.0:
            j = joint_indices[i, k]
            if has_joint_scale != 0:
                scaled = scaled + w * (joint_scale[j] * initial)
            rj = joint_real[j]
            if wp.dot(rj, pivot) < 0.0:
                w = -w
            real = real + w * rj
            dual = dual + w * joint_dual[j]
    if has_joint_scale == 0:
        scaled = initial

    # GfDualQuatd::Normalize.
    length = wp.length(real)
    if length < 1.0e-10:
        real = wp.vec4(0.0, 0.0, 0.0, 1.0)
        dual = wp.vec4(0.0)
    else:
        inv = 1.0 / length
        real = real * inv
        dual = dual * inv
        dual = dual - wp.dot(real, dual) * real

    # GfDualQuatd::Transform: rotate by the real part, then add the translation -2 (r1 i2 - r2 i1 + i1 x i2),
    # where (r1, i1) is the dual part and (r2, i2) the real part.
    i1 = wp.vec3(dual[0], dual[1], dual[2])
    i2 = wp.vec3(real[0], real[1], real[2])
    translation = -2.0 * (dual[3] * i2 - real[3] * i1 + wp.cross(i1, i2))
    skel_point = quat_rotate_xyzw(real, scaled) + translation
    out[i] = wp.transform_point(skel_to_world, skel_point)


# ---------------------------------------------------------------------------------------------------------------
# Host launchers
# ---------------------------------------------------------------------------------------------------------------


def as_matrices(m, name: str, count: int | None = None) -> np.ndarray:
    """``m`` as float64 4x4 matrices, shape [count, 4, 4] (one [4, 4] matrix becomes [1, 4, 4]).

    Raises:
        ValueError: Another shape (``name`` says which argument).
    """
    arr = np.asarray(m, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or (count is not None and arr.shape[0] != count):
        want = f"[{count}, 4, 4]" if count is not None else "[J, 4, 4]"
        raise ValueError(f"{name} must have shape {want}, got {np.shape(m)}")
    return arr


def warp_mat44(m: np.ndarray):
    """A row-convention 4x4 (float64) as a column-convention ``wp.mat44``."""
    return wp.mat44(*np.asarray(m, dtype=np.float64).T.astype(np.float32).ravel())


def points_array(points, device) -> wp.array:
    """Points as a ``wp.array(dtype=wp.vec3)`` on ``device``: a vec3 array as it is, numpy [point_count, 3] copied.

    Raises:
        ValueError: Another dtype or shape.
    """
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3 or points.ndim != 1:
            raise ValueError(f"points must be a 1-d wp.array of wp.vec3, got {points.dtype} with {points.ndim} dims")
        return points
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape [point_count, 3], got {arr.shape}")
    return wp.array(np.ascontiguousarray(arr), dtype=wp.vec3, device=device)


def output_array(out, count: int, device) -> wp.array:
    """``out`` checked to be ``count`` vec3 entries, or a new uninitialised array of them when None.

    Raises:
        ValueError: ``out`` is not a vec3 ``wp.array`` of ``count`` entries.
    """
    if out is None:
        return wp.empty(count, dtype=wp.vec3, device=device)
    if not isinstance(out, wp.array) or out.dtype != wp.vec3 or out.shape != (count,):
        raise ValueError(f"out must be a wp.array of {count} wp.vec3")
    return out


def transform_points(points, matrix, *, out=None, device="cpu") -> wp.array:
    """Transform points by one affine 4x4: :func:`transform_mesh_points` for a single mesh.

    Args:
        points: Points, shape [point_count, 3] (numpy, float32) or a ``wp.array(dtype=wp.vec3)`` on ``device``.
        matrix: Affine transform, float64, shape [4, 4], row convention (``p' = p @ M``).
        out: Optional output ``wp.array(dtype=wp.vec3)`` of point_count entries, overwritten.
        device: Warp device.

    Returns:
        Transformed points, ``wp.array(dtype=wp.vec3)``, shape [point_count].
    """
    pts = points_array(points, device)
    m = as_matrices(matrix, "matrix", 1)
    count = pts.shape[0]
    dst = output_array(out, count, device)
    with wp.ScopedDevice(device):
        point_mesh = wp.zeros(count, dtype=wp.int32)
        point_target = wp.array(np.arange(count, dtype=np.int32), dtype=wp.int32)
    transform_mesh_points(pts, point_mesh, point_target, m, out=dst, device=device)
    return dst


def transform_mesh_points(points, point_mesh, point_target, matrices, *, out, matrix_buffer=None, device="cpu") -> None:
    """Transform the points of many meshes, each by its own affine 4x4, in one launch (rigid and time-sampled meshes).

    Args:
        points: Every mesh's points, concatenated, ``wp.array(dtype=wp.vec3)`` of point_count on ``device``.
        point_mesh: Which of ``matrices`` transforms each point, ``wp.array(dtype=wp.int32)`` of point_count.
        point_target: Where each transformed point goes in ``out``, ``wp.array(dtype=wp.int32)`` of point_count.
        matrices: Affine transforms, float64, shape [mesh_count, 4, 4], row convention (``p' = p @ M``).
        out: Output ``wp.array(dtype=wp.vec3)``; only the targets are written.
        matrix_buffer: ``wp.array(dtype=wp.mat44)`` of mesh_count on ``device`` that the matrices are uploaded into
            (a baker's, reused every frame), or None to allocate one.
        device: Warp device.
    """
    m = as_matrices(matrices, "matrices")
    if not points.shape[0]:
        return
    # Float32 in Warp's column convention, as warp_mat44 gives one matrix.
    columns = np.ascontiguousarray(np.transpose(m, (0, 2, 1)).astype(np.float32))
    if matrix_buffer is None:
        matrix_buffer = wp.array(columns, dtype=wp.mat44, device=device)
    else:
        matrix_buffer.assign(columns)
    wp.launch(
        transform_mesh_points_kernel,
        dim=points.shape[0],
        inputs=[points, point_mesh, point_target, matrix_buffer],
        outputs=[out],
        device=device,
    )


def first_non_finite(points, first, *, device="cpu") -> None:
    """Find a point with a NaN or infinite coordinate on the device.

    Args:
        points: Points, ``wp.array(dtype=wp.vec3)`` of point_count on ``device``.
        first: ``wp.array(dtype=wp.int32)`` of 1 on ``device``; set to the lowest index of a non-finite point, or to
            point_count when every point is finite.
        device: Warp device.
    """
    first.fill_(points.shape[0])
    wp.launch(first_non_finite_kernel, dim=points.shape[0], inputs=[points], outputs=[first], device=device)

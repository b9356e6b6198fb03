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

Main entry points: :class:`SkinningData` (static arrays of one mesh, uploaded once; ``skin()`` per frame),
:func:`skin_points` (one-shot convenience), :func:`transform_mesh_points` (a rigid 4x4 per mesh, many meshes in
one launch; :func:`transform_points` for one), :func:`dual_quaternion_joints` and
:func:`linear_blend_joint_matrices` (host-side per-joint preparation).
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

SKINNING_METHODS = ("classicLinear", "dualQuaternion")

# UsdSkelApplyBlendShape skips sub-shapes whose weight is within this of zero (GfIsClose(weight, 0, 1e-6)).
BLEND_SHAPE_WEIGHT_EPS = 1e-6
# GfMatrix4d::Factor's default eps: joints whose 3x3 determinant is below it are treated as not decomposable.
FACTOR_EPS = 1e-10
# _ConvertToDualQuaternions: the scale/shear part counts as identity when every entry is within this.
JOINT_SCALE_IDENTITY_TOL = 1e-6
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
# Host-side per-joint preparation (float64)
# ---------------------------------------------------------------------------------------------------------------


def _as_matrices(m, name: str, count: int | None = None) -> np.ndarray:
    arr = np.asarray(m, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or (count is not None and arr.shape[0] != count):
        want = f"[{count}, 4, 4]" if count is not None else "[J, 4, 4]"
        raise ValueError(f"{name} must have shape {want}, got {np.shape(m)}")
    return arr


def _to_warp_mat44(m: np.ndarray):
    """A row-convention 4x4 (float64) as a column-convention ``wp.mat44``."""
    return wp.mat44(*np.asarray(m, dtype=np.float64).T.astype(np.float32).ravel())


def _rotation_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) of row-convention rotation matrices [N, 3, 3] (``p @ R == q.Transform(p)``).

    A port of ``GfMatrix3d::ExtractRotationQuaternion`` (branches and sign included): where the pivot joint of a
    dual quaternion blend is degenerate, USD does not align hemispheres, so each joint's quaternion sign matters.
    """
    q = np.empty((len(rot), 4), dtype=np.float64)
    for n, m in enumerate(np.asarray(rot, dtype=np.float64)):
        if m[0, 0] > m[1, 1]:
            i = 0 if m[0, 0] > m[2, 2] else 2
        else:
            i = 1 if m[1, 1] > m[2, 2] else 2
        im = np.zeros(3)
        if m[0, 0] + m[1, 1] + m[2, 2] > m[i, i]:
            r = 0.5 * np.sqrt(m[0, 0] + m[1, 1] + m[2, 2] + 1.0)
            im[:] = [(m[1, 2] - m[2, 1]) / (4.0 * r), (m[2, 0] - m[0, 2]) / (4.0 * r), (m[0, 1] - m[1, 0]) / (4.0 * r)]
        else:
            j, k = (i + 1) % 3, (i + 2) % 3
            t = 0.5 * np.sqrt(m[i, i] - m[j, j] - m[k, k] + 1.0)
            im[i] = t
            im[j] = (m[i, j] + m[j, i]) / (4.0 * t)
            im[k] = (m[k, i] + m[i, k]) / (4.0 * t)
            r = (m[j, k] - m[k, j]) / (4.0 * t)
        q[n, :3] = im
        q[n, 3] = min(max(r, -1.0), 1.0)
    return q


def _quat_mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of quaternions (x, y, z, w), shape [N, 4]."""
    av, aw = a[:, :3], a[:, 3:]
    bv, bw = b[:, :3], b[:, 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw[:, 0] * bw[:, 0] - np.sum(av * bv, axis=1)
    return np.concatenate([v, w[:, None]], axis=1)


def dual_quaternion_joints(skinning_transforms) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Split joint matrices into dual quaternions and scale/shear matrices, as OpenUSD's _ConvertToDualQuaternions.

    Each affine joint matrix ``M`` (row convention) factors as ``M = S @ R @ T(t)`` with ``R`` a proper rotation,
    ``S`` symmetric (the scale/shear, negative determinant for mirroring) and ``t`` the translation
    (``GfMatrix4d::Factor`` then ``Orthonormalize``). Joints whose 3x3 determinant is below 1e-10 get a zero dual
    quaternion and an identity scale, as in USD.

    Args:
        skinning_transforms: Joint skinning transforms, float64, shape [joint_count, 4, 4], row convention.

    Returns:
        ``(real, dual, scale, has_scale)``: real and dual parts as quaternions (x, y, z, w), float64, shape
        [joint_count, 4]; scale/shear matrices, row convention, float32 (as USD stores them), shape
        [joint_count, 3, 3]; and whether any scale differs from the identity by at least 1e-6 in some entry.
    """
    m = _as_matrices(skinning_transforms, "skinning_transforms")
    n = len(m)
    real = np.zeros((n, 4), dtype=np.float64)
    dual = np.zeros((n, 4), dtype=np.float64)
    scale = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
    if n == 0:
        return real, dual, scale, False
    a = m[:, :3, :3]
    translation = m[:, 3, :3]
    det = np.linalg.det(a)
    ok = np.abs(det) >= FACTOR_EPS
    if np.any(ok):
        a_ok = a[ok]
        sign = np.where(det[ok] < 0.0, -1.0, 1.0)
        # Polar decomposition a = P @ U (P symmetric positive, U orthogonal) via SVD a = W diag(s) V^T.
        w_, s_, vt = np.linalg.svd(a_ok)
        rot = sign[:, None, None] * (w_ @ vt)  # proper rotation, as Factor()'s u with its det-signed scale
        sym = sign[:, None, None] * (w_ * s_[:, None, :]) @ np.transpose(w_, (0, 2, 1))
        q = _rotation_to_quat_xyzw(rot)
        t_quat = np.concatenate([0.5 * translation[ok], np.zeros((len(q), 1))], axis=1)
        real[ok] = q
        dual[ok] = _quat_mul_xyzw(t_quat, q)  # GfDualQuatd(q, t): dual = (0, t/2) * q
        scale[ok] = sym.astype(np.float32)
    has_scale = bool(np.any(np.abs(scale.astype(np.float64) - np.eye(3)) >= JOINT_SCALE_IDENTITY_TOL))
    return real, dual, scale, has_scale


def linear_blend_joint_matrices(skinning_transforms, geom_bind_transform, skeleton_to_world):
    """Per-joint matrices for :data:`skin_lbs_kernel`, combined in float64.

    Args:
        skinning_transforms: Joint skinning transforms, shape [joint_count, 4, 4], row convention.
        geom_bind_transform: Mesh space to bind space, shape [4, 4].
        skeleton_to_world: Skeleton local-to-world transform, shape [4, 4].

    Returns:
        ``(matrices, translation)``: ``geomBind @ skinning[j] @ L`` with ``L`` the skeleton-to-world matrix without
        its translation, transposed to column convention, float32, shape [joint_count, 4, 4]; and the
        skeleton-to-world translation, float32, shape [3].
    """
    m = _as_matrices(skinning_transforms, "skinning_transforms")
    g = _as_matrices(geom_bind_transform, "geom_bind_transform", 1)[0]
    w = _as_matrices(skeleton_to_world, "skeleton_to_world", 1)[0]
    linear = w.copy()
    linear[3, :3] = 0.0
    combined = g[None] @ m @ linear[None]
    return np.ascontiguousarray(np.transpose(combined, (0, 2, 1)), dtype=np.float32), w[3, :3].astype(np.float32)


def blend_shapes_point_major(point_indices, offsets, subshape_start, point_count: int):
    """Re-sort sparse sub-shape offsets by point, so each kernel thread sums its own offsets without atomics.

    Args:
        point_indices: Point index per offset, shape [offset_count].
        offsets: Offsets in mesh space, shape [offset_count, 3].
        subshape_start: Start of each sub-shape's offsets, shape [subshape_count + 1].
        point_count: Number of points of the mesh.

    Returns:
        ``(point_start, subshape, offsets)``: CSR start per point, int32, shape [point_count + 1]; the sub-shape of
        each offset, int32, shape [offset_count]; offsets, float32, shape [offset_count, 3]. Within a point, offsets
        stay in sub-shape order (the order UsdSkel adds them in).
    """
    idx = np.asarray(point_indices, dtype=np.int64).ravel()
    off = np.asarray(offsets, dtype=np.float32).reshape(-1, 3)
    start = np.asarray(subshape_start, dtype=np.int64).ravel()
    if len(idx) != len(off) or len(start) == 0 or start[0] != 0 or start[-1] != len(idx) or np.any(np.diff(start) < 0):
        raise ValueError("blend shapes: point_indices, offsets and subshape_start do not describe one CSR layout")
    if len(idx) and (idx.min() < 0 or idx.max() >= point_count):
        raise ValueError(f"blend shapes: point index out of range [0, {point_count})")
    subshape = np.repeat(np.arange(len(start) - 1, dtype=np.int64), np.diff(start))
    order = np.argsort(idx, kind="stable")
    counts = np.bincount(idx, minlength=point_count)
    point_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    return point_start, subshape[order].astype(np.int32), np.ascontiguousarray(off[order])


# ---------------------------------------------------------------------------------------------------------------
# Host launchers
# ---------------------------------------------------------------------------------------------------------------


def _points_array(points, device) -> wp.array:
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3 or points.ndim != 1:
            raise ValueError(f"points must be a 1-d wp.array of wp.vec3, got {points.dtype} with {points.ndim} dims")
        return points
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape [point_count, 3], got {arr.shape}")
    return wp.array(np.ascontiguousarray(arr), dtype=wp.vec3, device=device)


def _output_array(out, count: int, device) -> wp.array:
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
    pts = _points_array(points, device)
    m = _as_matrices(matrix, "matrix", 1)
    count = pts.shape[0]
    dst = _output_array(out, count, device)
    with wp.ScopedDevice(device):
        point_mesh = wp.zeros(count, dtype=wp.int32)
        point_target = wp.array(np.arange(count, dtype=np.int32), dtype=wp.int32)
    transform_mesh_points(pts, point_mesh, point_target, m, out=dst, device=device)
    return dst


def transform_mesh_points(points, point_mesh, point_target, matrices, *, out, device="cpu") -> None:
    """Transform the points of many meshes, each by its own affine 4x4, in one launch (rigid and time-sampled meshes).

    Args:
        points: Every mesh's points, concatenated, ``wp.array(dtype=wp.vec3)`` of point_count on ``device``.
        point_mesh: Which of ``matrices`` transforms each point, ``wp.array(dtype=wp.int32)`` of point_count.
        point_target: Where each transformed point goes in ``out``, ``wp.array(dtype=wp.int32)`` of point_count.
        matrices: Affine transforms, float64, shape [mesh_count, 4, 4], row convention (``p' = p @ M``).
        out: Output ``wp.array(dtype=wp.vec3)``; only the targets are written.
        device: Warp device.
    """
    m = _as_matrices(matrices, "matrices")
    if not points.shape[0]:
        return
    # Float32 in Warp's column convention, as _to_warp_mat44 gives one matrix.
    columns = np.ascontiguousarray(np.transpose(m, (0, 2, 1)).astype(np.float32))
    wp.launch(
        transform_mesh_points_kernel,
        dim=points.shape[0],
        inputs=[points, point_mesh, point_target, wp.array(columns, dtype=wp.mat44, device=device)],
        outputs=[out],
        device=device,
    )


class SkinningData:
    """Static skinning arrays of one mesh, uploaded once; :meth:`skin` computes world points per frame.

    Args:
        rest_points: Rest points in mesh space, shape [point_count, 3] float32, or a ``wp.array(dtype=wp.vec3)``
            already on ``device`` (used without copying).
        joint_indices: Joint per point and slot in the skeleton's joint order, int32, shape
            [point_count, influence_count] (numpy or ``wp.array2d(dtype=wp.int32)``). influence_count may be 0:
            the mesh then has blend shapes only and is not skinned by joints.
        joint_weights: Weight per point and slot, float32, same shape (numpy or ``wp.array2d(dtype=wp.float32)``).
            Used as given (UsdSkel does not normalise them when skinning).
        geom_bind_transform: Mesh space to bind space, float64, shape [4, 4], row convention.
        method: ``"classicLinear"`` or ``"dualQuaternion"``.
        blend_shapes: Optional :class:`warp_ao.scene.BlendShapes` (or any object with ``point_indices``,
            ``offsets`` and ``subshape_start``) of this mesh.
        device: Warp device.
    """

    def __init__(
        self,
        rest_points,
        joint_indices,
        joint_weights,
        geom_bind_transform,
        *,
        method="classicLinear",
        blend_shapes=None,
        device="cpu",
    ):
        if method not in SKINNING_METHODS:
            raise ValueError(f"unknown skinning method {method!r}; expected one of {SKINNING_METHODS}")
        self.device = device
        self.method = method
        self.rest_points = _points_array(rest_points, device)
        self.point_count = self.rest_points.shape[0]
        self.geom_bind_transform = _as_matrices(geom_bind_transform, "geom_bind_transform", 1)[0].copy()

        if isinstance(joint_indices, wp.array) and isinstance(joint_weights, wp.array):
            if joint_indices.shape != joint_weights.shape or joint_indices.ndim != 2:
                raise ValueError("joint_indices and joint_weights must be 2-d arrays of the same shape")
            self.joint_indices, self.joint_weights = joint_indices, joint_weights
            idx_host = joint_indices.numpy()
        else:
            idx_host = np.asarray(joint_indices, dtype=np.int32)
            w_host = np.asarray(joint_weights, dtype=np.float32)
            if idx_host.ndim == 1 and idx_host.size == 0:
                idx_host = idx_host.reshape(self.point_count, 0)
                w_host = w_host.reshape(self.point_count, 0)
            if idx_host.ndim != 2 or idx_host.shape != w_host.shape:
                raise ValueError(
                    f"joint_indices {idx_host.shape} and joint_weights {w_host.shape} must both have "
                    "shape [point_count, influence_count]"
                )
            self.joint_indices = wp.array(np.ascontiguousarray(idx_host), dtype=wp.int32, device=device)
            self.joint_weights = wp.array(np.ascontiguousarray(w_host), dtype=wp.float32, device=device)
        if self.joint_indices.shape[0] != self.point_count:
            raise ValueError(
                f"joint influences cover {self.joint_indices.shape[0]} points, mesh has {self.point_count}"
            )
        self.influence_count = self.joint_indices.shape[1]
        if idx_host.size and idx_host.min() < 0:
            raise ValueError("joint_indices must be >= 0")
        # Smallest skeleton that the indices fit; checked against every frame's transforms.
        self.min_joint_count = int(idx_host.max()) + 1 if idx_host.size else 0

        if blend_shapes is not None and len(blend_shapes.subshape_start) > 1:
            start, sub, off = blend_shapes_point_major(
                blend_shapes.point_indices, blend_shapes.offsets, blend_shapes.subshape_start, self.point_count
            )
            self.subshape_count = len(blend_shapes.subshape_start) - 1
        else:
            start = np.zeros(self.point_count + 1, dtype=np.int32)
            sub = np.zeros(1, dtype=np.int32)
            off = np.zeros((1, 3), dtype=np.float32)
            self.subshape_count = 0
        self._bs_point_start = wp.array(start, dtype=wp.int32, device=device)
        self._bs_subshape = wp.array(sub, dtype=wp.int32, device=device)
        self._bs_offset = wp.array(off, dtype=wp.vec3, device=device)
        self._weights = wp.zeros(max(self.subshape_count, 1), dtype=wp.float32, device=device)
        self._joint_buffers: dict[str, wp.array] = {}
        # The last launch, packed: (key of its arrays, wp.Launch, the arrays themselves, kept referenced so that
        # their memory, and so the key, is not reused by others while the launch may replay).
        self._recorded: tuple[tuple, wp.Launch, list[wp.array]] | None = None

    def _launch(self, kernel, inputs: list, dst: wp.array) -> None:
        """Launch ``kernel`` over the points, replaying the packed launch of the last call when it read the same
        arrays (a baker's frames): only the by-value arguments are set again (packing every argument costs about
        30 us of Python, a few per cent of a small mesh's frame)."""
        arrays = [x for x in (*inputs, dst) if isinstance(x, wp.array)]
        key = (kernel.key, tuple((x.ptr, x.shape, x.strides) for x in arrays))
        if self._recorded is not None and self._recorded[0] == key:
            command = self._recorded[1]
            for index, value in enumerate(inputs):
                if not isinstance(value, wp.array):
                    command.set_param_at_index(index, value)
        else:
            command = wp.launch(
                kernel, dim=self.point_count, inputs=inputs, outputs=[dst], device=self.device, record_cmd=True
            )
            self._recorded = (key, command, arrays)
        command.launch()

    @classmethod
    def from_binding(cls, rest_points, binding, *, device="cpu") -> SkinningData:
        """Build from a :class:`warp_ao.scene.SkinBinding` and the mesh's rest points."""
        return cls(
            rest_points,
            binding.joint_indices,
            binding.joint_weights,
            binding.geom_bind_transform,
            method=binding.method,
            blend_shapes=binding.blend_shapes,
            device=device,
        )

    @property
    def has_joints(self) -> bool:
        """False for meshes bound for blend shapes only (their points stay in mesh space)."""
        return self.influence_count > 0

    def _buffer(self, name: str, count: int, dtype) -> wp.array:
        buf = self._joint_buffers.get(name)
        if buf is None or buf.shape[0] != count:
            buf = wp.empty(max(count, 1), dtype=dtype, device=self.device)
            self._joint_buffers[name] = buf
        return buf

    def _upload_weights(self, blend_shape_weights) -> None:
        if self.subshape_count == 0:
            return
        if blend_shape_weights is None:
            w = np.zeros(self.subshape_count, dtype=np.float32)
        else:
            w = np.asarray(blend_shape_weights, dtype=np.float32).ravel()
            if w.shape != (self.subshape_count,):
                raise ValueError(
                    f"blend_shape_weights must have {self.subshape_count} sub-shape weights, got {w.shape}"
                )
            w = np.where(np.abs(w) < BLEND_SHAPE_WEIGHT_EPS, np.float32(0.0), w)
        self._weights.assign(w)

    def skin(
        self, skinning_transforms, skeleton_to_world, blend_shape_weights=None, *, mesh_to_world=None, out=None
    ) -> wp.array:
        """World-space points of this mesh for one frame.

        Args:
            skinning_transforms: Joint skinning transforms in the skeleton's joint order
                (``UsdSkel.SkeletonQuery.ComputeSkinningTransforms``), float64, shape [joint_count, 4, 4], row
                convention. Ignored (may be None) for meshes without joint influences.
            skeleton_to_world: Skeleton local-to-world transform, float64, shape [4, 4]. Ignored (may be None) for
                meshes without joint influences.
            blend_shape_weights: Sub-shape weights, float32, shape [subshape_count], or None for none.
            mesh_to_world: The mesh's local-to-world transform, shape [4, 4]; required (and only used) when the mesh
                has no joint influences, since UsdSkel then leaves its points in mesh space.
            out: Optional ``wp.array(dtype=wp.vec3)`` of point_count entries, overwritten.

        Returns:
            World-space points, ``wp.array(dtype=wp.vec3)``, shape [point_count].
        """
        dst = _output_array(out, self.point_count, self.device)
        self._upload_weights(blend_shape_weights)
        bs = [self.rest_points, self._bs_point_start, self._bs_subshape, self._bs_offset, self._weights]
        if not self.has_joints:
            if mesh_to_world is None:
                raise ValueError("mesh_to_world is required for a mesh without joint influences")
            m = _as_matrices(mesh_to_world, "mesh_to_world", 1)[0]
            if self.point_count:
                self._launch(blend_shape_transform_kernel, [*bs, _to_warp_mat44(m)], dst)
            return dst

        xforms = _as_matrices(skinning_transforms, "skinning_transforms")
        if len(xforms) < self.min_joint_count:
            raise ValueError(
                f"joint indices reach joint {self.min_joint_count - 1} but only {len(xforms)} "
                "skinning transforms were given"
            )
        world = _as_matrices(skeleton_to_world, "skeleton_to_world", 1)[0]
        joint_count = len(xforms)
        if self.method == "classicLinear":
            mats, translation = linear_blend_joint_matrices(xforms, self.geom_bind_transform, world)
            buf = self._buffer("lbs", joint_count, wp.mat44)
            if joint_count:
                buf.assign(mats)
            inputs = [*bs, self.joint_indices, self.joint_weights, buf, wp.vec3(*translation)]
            kernel = skin_lbs_kernel
        else:
            real, dual, scale, has_scale = dual_quaternion_joints(xforms)
            real_buf = self._buffer("dq_real", joint_count, wp.vec4)
            dual_buf = self._buffer("dq_dual", joint_count, wp.vec4)
            scale_buf = self._buffer("dq_scale", joint_count, wp.mat33)
            if joint_count:
                real_buf.assign(real.astype(np.float32))
                dual_buf.assign(dual.astype(np.float32))
                scale_buf.assign(np.ascontiguousarray(np.transpose(scale, (0, 2, 1))))
            inputs = [
                *bs,
                self.joint_indices,
                self.joint_weights,
                _to_warp_mat44(self.geom_bind_transform),
                real_buf,
                dual_buf,
                scale_buf,
                int(has_scale),
                _to_warp_mat44(world),
            ]
            kernel = skin_dqs_kernel
        if self.point_count:
            self._launch(kernel, inputs, dst)
        return dst


def skin_points(
    rest_points,
    joint_indices,
    joint_weights,
    geom_bind_transform,
    skinning_transforms,
    skeleton_to_world,
    *,
    blend_shapes=None,
    blend_shape_weights=None,
    method="classicLinear",
    mesh_to_world=None,
    out=None,
    device="cpu",
) -> wp.array:
    """One-shot skinning of one mesh to world space (see :class:`SkinningData` for the arguments).

    For per-frame use, build a :class:`SkinningData` once and call its ``skin()``; passing ``wp.array`` inputs
    here also avoids re-uploading them.

    Returns:
        World-space points, ``wp.array(dtype=wp.vec3)``, shape [point_count].
    """
    data = SkinningData(
        rest_points,
        joint_indices,
        joint_weights,
        geom_bind_transform,
        method=method,
        blend_shapes=blend_shapes,
        device=device,
    )
    return data.skin(skinning_transforms, skeleton_to_world, blend_shape_weights, mesh_to_world=mesh_to_world, out=out)

"""Skinning on the host: one mesh's static skinning arrays (:class:`SkinningData`, uploaded once; ``skin()`` per
frame) and the per-joint preparation in float64 (:func:`dual_quaternion_joints`, :func:`linear_blend_joint_matrices`)
that the kernels of :mod:`warp_ao.kernels.skinning` read; the order of operations and conventions are UsdSkel's
(see that module).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_ao.kernels.skinning import (
    as_matrices,
    blend_shape_transform_kernel,
    output_array,
    points_array,
    skin_dqs_kernel,
    skin_lbs_kernel,
    warp_mat44,
)

SKINNING_METHODS = ("classicLinear", "dualQuaternion")
# UsdSkelApplyBlendShape skips sub-shapes whose weight is within this of zero (GfIsClose(weight, 0, 1e-6)).
BLEND_SHAPE_WEIGHT_EPS = 1e-6
# GfMatrix4d::Factor's default eps: joints whose 3x3 determinant is below it are treated as not decomposable.
FACTOR_EPS = 1e-10
# _ConvertToDualQuaternions: the scale/shear part counts as identity when every entry is within this.
JOINT_SCALE_IDENTITY_TOL = 1e-6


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
    m = as_matrices(skinning_transforms, "skinning_transforms")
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
    m = as_matrices(skinning_transforms, "skinning_transforms")
    g = as_matrices(geom_bind_transform, "geom_bind_transform", 1)[0]
    w = as_matrices(skeleton_to_world, "skeleton_to_world", 1)[0]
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
        self.rest_points = points_array(rest_points, device)
        self.point_count = self.rest_points.shape[0]
        self.geom_bind_transform = as_matrices(geom_bind_transform, "geom_bind_transform", 1)[0].copy()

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
        dst = output_array(out, self.point_count, self.device)
        self._upload_weights(blend_shape_weights)
        bs = [self.rest_points, self._bs_point_start, self._bs_subshape, self._bs_offset, self._weights]
        if not self.has_joints:
            if mesh_to_world is None:
                raise ValueError("mesh_to_world is required for a mesh without joint influences")
            m = as_matrices(mesh_to_world, "mesh_to_world", 1)[0]
            if self.point_count:
                self._launch(blend_shape_transform_kernel, [*bs, warp_mat44(m)], dst)
            return dst

        xforms = as_matrices(skinning_transforms, "skinning_transforms")
        if len(xforms) < self.min_joint_count:
            raise ValueError(
                f"joint indices reach joint {self.min_joint_count - 1} but only {len(xforms)} "
                "skinning transforms were given"
            )
        world = as_matrices(skeleton_to_world, "skeleton_to_world", 1)[0]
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
                warp_mat44(self.geom_bind_transform),
                real_buf,
                dual_buf,
                scale_buf,
                int(has_scale),
                warp_mat44(world),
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

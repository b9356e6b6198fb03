"""Python API for arrays: accessibility of one mesh, and a skinned mesh driven by joint transforms.

These feed numpy arrays straight into the same per-frame pipeline the USD baker uses, for people who have no
USD file.
"""

from __future__ import annotations

import sys

import numpy as np

from warp_ao.frames import FrameBaker
from warp_ao.occlusion import DiskSettings
from warp_ao.scene import FramePose, InputError, Mesh, Scene, Skeleton, SkinBinding


def _numbers(array, name: str, dtype) -> np.ndarray:
    """``array`` as a numpy array of ``dtype``; strings, None entries and ragged lists are an InputError."""
    try:
        values = np.asarray(array)
        if values.dtype.kind not in "biuf":
            raise TypeError(f"dtype {values.dtype}")
        return values if dtype is None else values.astype(dtype)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be an array of numbers ({error})") from None


def _whole_numbers(array, name: str) -> np.ndarray:
    """``array`` as int64 (its shape kept).

    Integer arrays pass; so do float arrays whose values are all whole (``1.0``, as ``np.loadtxt`` or JSON give
    them). A float that is not whole (``0.5``), NaN or inf, and booleans, are an InputError rather than truncated.
    """
    values = _numbers(array, name, None)
    if values.dtype.kind == "b":
        raise InputError(f"{name} must be whole numbers, got booleans")
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values) | (values != np.round(values))
        if bad.any():
            first = int(np.flatnonzero(bad.reshape(-1))[0])
            raise InputError(f"{name} must be whole numbers, got {float(values.reshape(-1)[first])!r} at entry {first}")
        values = np.clip(values, -(2.0**62), 2.0**62)  # still out of any index range, and castable
    return values.astype(np.int64)


def _points(array, name: str) -> np.ndarray:
    points = _numbers(array, name, np.float32)
    if points.ndim == 2 and points.shape[1] == 3 and len(points) == 0:
        raise InputError(f"{name} is empty: a mesh needs at least one point")
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{name} must have shape [point_count, 3], got {points.shape}")
    if not np.isfinite(points).all():
        raise InputError(f"{name} contain NaN or inf")
    return points


def _topology(face_vertex_counts, face_vertex_indices, point_count: int) -> tuple[np.ndarray, np.ndarray]:
    counts = _whole_numbers(face_vertex_counts, "face_vertex_counts").reshape(-1)
    indices = _whole_numbers(face_vertex_indices, "face_vertex_indices").reshape(-1)
    if len(counts) and counts.min() < 0:
        raise InputError(f"face_vertex_counts must not be negative; face {int(np.argmin(counts))} has {counts.min()}")
    if counts.sum() != len(indices):
        raise InputError(f"face_vertex_counts sum to {counts.sum()} but face_vertex_indices has {len(indices)} entries")
    if len(indices) and (indices.min() < 0 or indices.max() >= point_count):
        bad = indices.min() if indices.min() < 0 else indices.max()
        raise InputError(f"face_vertex_indices must lie in [0, {point_count}), got {bad}")
    return counts.astype(np.int32), indices.astype(np.int32)


def _mesh_operand(points, face_vertex_counts, face_vertex_indices) -> tuple:
    """``(points, face_vertex_counts, face_vertex_indices)`` from arrays, or from a ``trimesh.Trimesh`` alone."""
    # A Trimesh can only come from a process that imported trimesh: no import here for array callers.
    trimesh = sys.modules.get("trimesh")
    if trimesh is not None and isinstance(points, trimesh.Trimesh):
        if face_vertex_counts is not None or face_vertex_indices is not None:
            raise InputError("a trimesh.Trimesh carries its own faces: pass no face_vertex_counts or indices with it")
        faces = np.asarray(points.faces, dtype=np.int64).reshape(-1, 3)
        return points.vertices, np.full(len(faces), 3), faces.reshape(-1)
    if face_vertex_counts is None or face_vertex_indices is None:
        raise InputError("pass face_vertex_counts and face_vertex_indices with points (or one trimesh.Trimesh)")
    return points, face_vertex_counts, face_vertex_indices


def _matrix(array, name: str) -> np.ndarray:
    matrix = _numbers(array, name, np.float64)
    if matrix.shape != (4, 4):
        raise InputError(f"{name} must have shape [4, 4], got {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise InputError(f"{name} contains NaN or inf")
    return matrix


def ambient_occlusion(
    points,
    face_vertex_counts=None,
    face_vertex_indices=None,
    *,
    left_handed: bool = False,
    method: str = "disk",
    settings: DiskSettings | None = None,
    passes: int | None = None,
    shadow_term: str | None = None,
    refine: float | None = None,
    max_solid_angle: float | None = None,
    near_field: float | None = None,
    near_field_other: float | None = None,
    emitter_side: str | None = None,
    samples: int = 256,
    seed: int = 0,
    workers: int | None = None,
    device: str = "cpu",
) -> np.ndarray:
    """Accessibility of every vertex of one mesh (which occludes itself).

    Args:
        points: Vertex positions, shape [point_count, 3]; or a ``trimesh.Trimesh``, whose vertices and
            (counter-clockwise) triangles are the mesh, given alone.
        face_vertex_counts: Vertices per face (polygons of any size), shape [face_count]; None with a Trimesh.
        face_vertex_indices: Flattened face vertex indices, shape [sum(face_vertex_counts)]; None with a Trimesh.
            Counts and indices are whole numbers: integer arrays, or float arrays whose values are all whole
            (``1.0``); ``0.5`` is an :class:`InputError`, never truncated.
        left_handed: The faces wind clockwise (USD ``orientation = "leftHanded"``).
        method: ``"disk"`` or ``"raytrace"``.
        settings: Every setting of the disk method (default :class:`DiskSettings()`); the options below, when
            given, override single fields of it.
        passes: Occlusion passes of the disk method.
        shadow_term: ``"form-factor"`` or ``"listing-14-1"``.
        refine: Descend into groups closer than this many bounding radii (``math.inf``: brute force).
        max_solid_angle: Also descend into groups whose area over squared distance exceeds this (steradians).
        near_field: Use exact triangle form factors for elements closer than this many disk radii.
        near_field_other: Microbuffer: the same for elements of other parts than the receiver's.
        emitter_side: ``"auto"``, ``"back"``, ``"front"`` or ``"both"``.
        samples: Rays per vertex for ``method="raytrace"``.
        seed: Random seed for ``method="raytrace"``.
        workers: Threads per launch; default every core.
        device: Warp device.

    Returns:
        Per-vertex accessibility in [0, 1] (1 open, 0 fully occluded), float32, shape [point_count].

    Raises:
        InputError: An array of the wrong shape, with NaN or inf, non-whole indices, indices out of range, or no
            points.
    """
    points, face_vertex_counts, face_vertex_indices = _mesh_operand(points, face_vertex_counts, face_vertex_indices)
    points = _points(points, "points")
    counts, indices = _topology(face_vertex_counts, face_vertex_indices, len(points))
    mesh = Mesh("/Mesh", points, counts, indices, left_handed=left_handed)
    baker = FrameBaker(
        Scene([mesh]),
        method=method,
        settings=(settings or DiskSettings()).updated(
            passes=passes,
            shadow_term=shadow_term,
            refine=refine,
            max_solid_angle=max_solid_angle,
            near_field=near_field,
            near_field_other=near_field_other,
            emitter_side=emitter_side,
        ),
        samples=samples,
        seed=seed,
        workers=workers,
        device=device,
    )
    try:
        pose = FramePose(mesh_to_world=[np.eye(4)], blend_shape_weights=[None], points=[None])
        [(_, accessibility, _)] = baker.frame(pose)
    finally:
        baker.close()
    return accessibility


class SkinnedMesh:
    """A linear-blend or dual-quaternion skinned mesh whose accessibility is computed per pose.

    Args:
        rest_points: Rest (bind) pose points in mesh space, shape [point_count, 3].
        face_vertex_counts: Vertices per face, shape [face_count].
        face_vertex_indices: Flattened face vertex indices, shape [sum(face_vertex_counts)].
        joint_indices: Influencing joint per point and slot, shape [point_count, influence_count]; whole numbers,
            like the face indices.
        joint_weights: Weight per point and slot (normalised here), shape [point_count, influence_count].
        joint_count: Number of joints; default ``joint_indices.max() + 1``.
        geom_bind_transform: Mesh space to bind space, shape [4, 4], row-vector convention; default identity.
        skinning_method: ``"classicLinear"`` or ``"dualQuaternion"``.
        left_handed: The faces wind clockwise.
        method, settings, samples, seed, workers, device: As in :func:`ambient_occlusion`.
        transfer: ``"sh2"`` or ``"sh3"``: :meth:`occlusion` also returns the per-vertex SH radiance transfer
            (:mod:`warp_ao.transfer`: 9 or 16 coefficients, world axes); None (default) computes none.

    Joint transforms passed per pose are skinning transforms as ``UsdSkel.SkeletonQuery.ComputeSkinningTransforms``
    returns them (inverse bind transform times the joint's posed transform), shape [joint_count, 4, 4], row-vector
    convention (``p' = p @ M``).
    """

    def __init__(
        self,
        rest_points,
        face_vertex_counts,
        face_vertex_indices,
        joint_indices,
        joint_weights,
        *,
        joint_count: int | None = None,
        geom_bind_transform=None,
        skinning_method: str = "classicLinear",
        left_handed: bool = False,
        method: str = "disk",
        settings: DiskSettings | None = None,
        samples: int = 256,
        seed: int = 0,
        workers: int | None = None,
        device: str = "cpu",
        transfer: str | None = None,
    ):
        points = _points(rest_points, "rest_points")
        counts, indices = _topology(face_vertex_counts, face_vertex_indices, len(points))
        joint_indices = _whole_numbers(joint_indices, "joint_indices")
        joint_weights = _numbers(joint_weights, "joint_weights", np.float64)
        if joint_indices.ndim != 2 or joint_indices.shape[0] != len(points) or joint_indices.shape[1] == 0:
            shape = joint_indices.shape
            raise InputError(f"joint_indices must have shape [{len(points)}, influence_count], got {shape}")
        if joint_weights.shape != joint_indices.shape:
            raise InputError(f"joint_weights must have the shape of joint_indices {joint_indices.shape}")
        if not np.isfinite(joint_weights).all():
            raise InputError("joint_weights contain NaN or inf")
        if skinning_method not in ("classicLinear", "dualQuaternion"):
            raise InputError(f"unknown skinning method {skinning_method!r}; use classicLinear or dualQuaternion")
        if joint_count is not None:
            joint_count = _whole_numbers(joint_count, "joint_count")
            if joint_count.ndim != 0 or joint_count < 1:
                raise InputError(f"joint_count must be one whole number of at least 1, got {joint_count.tolist()}")
        self.joint_count = int(joint_count if joint_count is not None else joint_indices.max() + 1)
        if joint_indices.min() < 0 or joint_indices.max() >= self.joint_count:
            raise InputError(f"joint_indices must lie in [0, {self.joint_count})")
        total = joint_weights.sum(axis=1, keepdims=True)
        weights = np.divide(joint_weights, total, out=np.zeros_like(joint_weights), where=total > 0)
        bind = np.eye(4) if geom_bind_transform is None else _matrix(geom_bind_transform, "geom_bind_transform")
        skin = SkinBinding(
            skeleton_index=0,
            joint_indices=joint_indices.astype(np.int32),
            joint_weights=weights.astype(np.float32),
            geom_bind_transform=bind,
            method=skinning_method,
        )
        self.mesh = Mesh("/Mesh", points, counts, indices, left_handed=left_handed, skin=skin)
        scene = Scene([self.mesh], skeletons=[Skeleton("/Skeleton", self.joint_count)])
        self._baker = FrameBaker(
            scene,
            method=method,
            settings=settings,
            samples=samples,
            seed=seed,
            workers=workers,
            device=device,
            transfer=transfer,
        )

    def _pose(self, joint_transforms) -> FramePose:
        transforms = _numbers(joint_transforms, "joint_transforms", np.float64)
        if transforms.shape != (self.joint_count, 4, 4):
            raise InputError(f"joint_transforms must have shape [{self.joint_count}, 4, 4], got {transforms.shape}")
        if not np.isfinite(transforms).all():
            raise InputError("joint_transforms contain NaN or inf")
        return FramePose(
            skinning_transforms=[transforms],
            skeleton_to_world=[np.eye(4)],
            mesh_to_world=[np.eye(4)],
            blend_shape_weights=[None],
            points=[None],
        )

    def points(self, joint_transforms) -> np.ndarray:
        """Skinned points for a pose, float32, shape [point_count, 3]."""
        return self._baker.geometry.update(self._pose(joint_transforms)).numpy().copy()

    def occlusion(self, joint_transforms) -> tuple[np.ndarray, ...]:
        """Accessibility and bent normals for a pose, and the transfer when the mesh was made with one.

        Returns:
            ``(accessibility, bent_normal)``: float32 shapes [point_count] in [0, 1] and [point_count, 3] unit;
            with ``transfer``, ``(accessibility, bent_normal, transfer)``, the transfer float32 of shape
            [point_count, 9 or 16] (``2 sqrt(pi) * transfer[:, 0]`` is the accessibility).
        """
        [(_, accessibility, bent)] = self._baker.frame(self._pose(joint_transforms))
        if self._baker.transfer_coefficients:
            return accessibility, bent, self._baker.last_transfer
        return accessibility, bent

    def ambient_occlusion(self, joint_transforms) -> np.ndarray:
        """Per-vertex accessibility in [0, 1] for a pose, float32, shape [point_count]."""
        return self.occlusion(joint_transforms)[0]

    def close(self) -> None:
        """Release worker threads."""
        self._baker.close()

"""Scene assembly: every mesh's world-space points for a frame, in one concatenated Warp array.

Skinned meshes run the skinning kernels on the frame's joint transforms; transform-animated and
time-sampled meshes are transformed by a kernel; static meshes are computed on the first frame only.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_ao.kernels import skinning as skinning_kernels
from warp_ao.parallel import checked_device
from warp_ao.scene import FramePose, InputError, Scene
from warp_ao.skinning import SkinningData


class SceneGeometry:
    """The fixed topology of a scene and its per-frame world points.

    Args:
        scene: The scene (from :class:`warp_ao.usd.reader.StageReader` or built by hand).
        device: Warp device.

    Attributes:
        mesh_vertex_start: First vertex of each mesh in the concatenation plus the end, shape [mesh_count + 1].
        triangles: Triangles of all meshes in concatenated vertex indices, int32, shape [triangle_count, 3].
        rest_points: Rest-pose points used for grouping (bind space for skinned meshes, mesh space otherwise),
            float32, shape [vertex_count, 3].
        points: This frame's world-space points minus :attr:`origin`, vec3, shape [vertex_count].
        origin: World position subtracted from every point (float64, shape [3]), fixed on the first frame.
    """

    def __init__(self, scene: Scene, *, device: str = "cpu"):
        self.scene = scene
        self.device = checked_device(device)
        counts = [m.point_count for m in scene.meshes]
        self.mesh_vertex_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        triangles, rest = [], []
        for mesh, start in zip(scene.meshes, self.mesh_vertex_start[:-1], strict=True):
            tris = mesh.triangles()
            triangles.append(tris + np.int32(start))
            points = mesh.rest_points.astype(np.float64)
            if mesh.skin is not None and mesh.skin.joint_indices.shape[1] > 0:
                points = _apply(points, mesh.skin.geom_bind_transform)
            rest.append(points.astype(np.float32))
        self.triangles = np.concatenate(triangles) if triangles else np.zeros((0, 3), dtype=np.int32)
        self.rest_points = np.concatenate(rest) if rest else np.zeros((0, 3), dtype=np.float32)
        self.vertex_count = int(self.mesh_vertex_start[-1])
        with wp.ScopedDevice(device):
            self.points = wp.zeros(self.vertex_count, dtype=wp.vec3)
            # The finite-value check's answer: the first non-finite point's index, read back as one int per frame.
            self._first_non_finite = wp.zeros(1, dtype=wp.int32)
            # PointInstancer copies of a skinned prototype share its binding: one upload of its influences serves
            # them all (each skin() call fills its own slice of the points).
            shared: dict[tuple[int, int], SkinningData] = {}
            self._skinning = []
            for m in scene.meshes:
                key = (id(m.skin), id(m.rest_points))
                if m.skin is not None and key not in shared:
                    shared[key] = SkinningData.from_binding(m.rest_points, m.skin, device=device)
                self._skinning.append(shared[key] if m.skin is not None else None)
        # Rigid and time-sampled meshes (no skinning) move by one launch for all of them: a PointInstancer's
        # thousands of instances cost one launch, not one each. The first frame places them all; later frames only
        # those that move.
        rigid = [i for i, m in enumerate(scene.meshes) if m.skin is None]
        self._rigid_all = _RigidBatch(scene, rigid, self.mesh_vertex_start, device)
        self._rigid_moving = _RigidBatch(
            scene, [i for i in rigid if not scene.meshes[i].is_static], self.mesh_vertex_start, device
        )
        self._done_static = False
        self.origin: np.ndarray | None = None

    def update(self, pose: FramePose) -> wp.array:
        """Compute this frame's world points of every mesh.

        Args:
            pose: The frame's skinning transforms, skeleton and mesh transforms, weights and sampled points.

        Returns:
            World-space points of all meshes minus :attr:`origin`, vec3, shape [vertex_count] (:attr:`points`).

        Raises:
            InputError: The deformed points contain NaN or inf.
        """
        if self.origin is None:
            self.origin = _scene_origin(self.scene, pose)
        # Accessibility is translation invariant: shift the world so that float32 keeps its precision far from
        # the origin (a character 10 km out), composing the shift into the float64 transforms.
        shift = np.eye(4)
        shift[3, :3] = -self.origin
        for index, mesh in enumerate(self.scene.meshes):
            if mesh.skin is None or (mesh.is_static and self._done_static):
                continue
            start = int(self.mesh_vertex_start[index])
            skeleton = mesh.skin.skeleton_index
            hidden = _hidden(pose, index)
            self._skinning[index].skin(
                pose.skinning_transforms[skeleton],
                _collapsed(pose.mesh_skeleton_to_world(index, skeleton) @ shift, hidden),
                blend_shape_weights=pose.blend_shape_weights[index],
                mesh_to_world=_collapsed(pose.mesh_to_world[index] @ shift, hidden),
                out=self.points[start : start + mesh.point_count],
            )
        (self._rigid_moving if self._done_static else self._rigid_all).update(pose, shift, self.points)
        self._done_static = True
        return self.points

    def verify_finite(self) -> None:
        """Check this frame's points on the device: one int comes back, not the points.

        Raises:
            InputError: Naming the first mesh whose current points are not finite.
        """
        skinning_kernels.first_non_finite(self.points, self._first_non_finite, device=self.device)
        first = int(self._first_non_finite.numpy()[0])
        if first < self.vertex_count:
            mesh = int(np.searchsorted(self.mesh_vertex_start, first, side="right") - 1)
            raise InputError(f"mesh {self.scene.meshes[mesh].path} has NaN or inf in its deformed points")

    def host_points(self) -> np.ndarray:
        """A host copy of this frame's points, float32, shape [vertex_count, 3]. A copy, not the view ``.numpy()``
        gives on the CPU: the next :meth:`update` overwrites that memory."""
        return self.points.numpy().copy()

    def check_finite(self) -> np.ndarray:
        """:meth:`verify_finite`, then :meth:`host_points`.

        Returns:
            A host copy of the points, float32, shape [vertex_count, 3].

        Raises:
            InputError: Naming the first mesh whose current points are not finite.
        """
        self.verify_finite()
        return self.host_points()


class _RigidBatch:
    """Meshes without skinning that one launch transforms: their points concatenated (rest points, replaced by a
    frame's sampled points where a mesh has them), the mesh of each point and where it goes in the scene's points."""

    def __init__(self, scene: Scene, meshes: list[int], mesh_vertex_start: np.ndarray, device: str):
        self.meshes = meshes
        self.device = device
        counts = [scene.meshes[i].point_count for i in meshes]
        self.start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.rest = [scene.meshes[i].rest_points for i in meshes]
        self.host = np.concatenate(self.rest).astype(np.float32) if meshes else np.zeros((0, 3), np.float32)
        self.sampled = [k for k, i in enumerate(meshes) if scene.meshes[i].animated_points]
        target = [np.arange(mesh_vertex_start[i], mesh_vertex_start[i + 1]) for i in meshes]
        with wp.ScopedDevice(device):
            self.points = wp.array(self.host, dtype=wp.vec3)
            self.point_mesh = wp.array(np.repeat(np.arange(len(meshes)), counts).astype(np.int32), dtype=wp.int32)
            self.point_target = wp.array(
                np.concatenate(target).astype(np.int32) if meshes else np.zeros(0, np.int32), dtype=wp.int32
            )
            # Each frame's matrices are uploaded into this one array.
            self.matrices = wp.empty(len(meshes), dtype=wp.mat44)

    def update(self, pose: FramePose, shift: np.ndarray, out: wp.array) -> None:
        """Write this frame's world points (minus the scene origin: ``shift``) of the batch's meshes into ``out``."""
        if not self.meshes:
            return
        if self.sampled:
            for k in self.sampled:
                sampled = pose.points[self.meshes[k]]
                self.host[self.start[k] : self.start[k + 1]] = self.rest[k] if sampled is None else sampled
            self.points.assign(self.host)
        matrices = np.stack([_collapsed(pose.mesh_to_world[i] @ shift, _hidden(pose, i)) for i in self.meshes])
        skinning_kernels.transform_mesh_points(
            self.points,
            self.point_mesh,
            self.point_target,
            matrices,
            out=out,
            matrix_buffer=self.matrices,
            device=self.device,
        )


def _hidden(pose: FramePose, mesh: int) -> bool:
    return bool(pose.hidden) and pose.hidden[mesh]


def _collapsed(matrix: np.ndarray, hidden: bool) -> np.ndarray:
    """``matrix``, or for a hidden mesh its translation alone with no extent: every point on one spot, where its
    zero-area elements occlude nothing (and keep the hierarchy's bounds where the mesh is)."""
    if not hidden:
        return matrix
    collapsed = np.zeros((4, 4))
    collapsed[3] = matrix[3]
    return collapsed


def _scene_origin(scene: Scene, pose: FramePose) -> np.ndarray:
    """A world point near the scene: the mean translation of the first frame's skeleton and mesh transforms.

    A skeleton that only skinned PointInstancer copies use stands where its prototype is defined, often far from
    the copies: the copies' own skeleton transforms stand in for it.
    """
    skeletons = list(pose.skeleton_to_world)
    if pose.copy_skeleton_to_world:
        skinned = [
            (m.skin.skeleton_index, c)
            for m, c in zip(scene.meshes, pose.copy_skeleton_to_world, strict=True)
            if m.skin is not None
        ]
        copies_only = {s for s, c in skinned if c is not None} - {s for s, c in skinned if c is None}
        skeletons = [c for _, c in skinned if c is not None] + [
            m for s, m in enumerate(skeletons) if s not in copies_only
        ]
    translations = [m[3, :3] for m in [*skeletons, *pose.mesh_to_world]]
    return np.mean(translations, axis=0) if translations else np.zeros(3)


def _apply(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Row-vector affine transform of points [N, 3] by a 4x4."""
    return points @ matrix[:3, :3] + matrix[3, :3]

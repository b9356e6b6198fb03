"""Scene assembly: every mesh's world-space points for a frame, in one concatenated Warp array.

Skinned meshes run the skinning kernels on the frame's joint transforms; transform-animated and
time-sampled meshes are transformed by a kernel; static meshes are computed on the first frame only.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_ao.kernels import skinning as skinning_kernels
from warp_ao.parallel import checked_device
from warp_ao.scene import FramePose, InputError, Scene, triangulate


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
            tris = triangulate(mesh.face_vertex_counts, mesh.face_vertex_indices, left_handed=mesh.left_handed)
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
            skinning = skinning_kernels.SkinningData.from_binding
            self._skinning = [
                skinning(m.rest_points, m.skin, device=device) if m.skin is not None else None for m in scene.meshes
            ]
            self._rest = [wp.array(m.rest_points, dtype=wp.vec3) if m.skin is None else None for m in scene.meshes]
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
            self.origin = _scene_origin(pose)
        # Accessibility is translation invariant: shift the world so that float32 keeps its precision far from
        # the origin (a character 10 km out), composing the shift into the float64 transforms.
        shift = np.eye(4)
        shift[3, :3] = -self.origin
        for index, mesh in enumerate(self.scene.meshes):
            if mesh.is_static and self._done_static:
                continue
            start = int(self.mesh_vertex_start[index])
            out = self.points[start : start + mesh.point_count]
            if mesh.skin is not None:
                skeleton = mesh.skin.skeleton_index
                self._skinning[index].skin(
                    pose.skinning_transforms[skeleton],
                    pose.skeleton_to_world[skeleton] @ shift,
                    blend_shape_weights=pose.blend_shape_weights[index],
                    mesh_to_world=pose.mesh_to_world[index] @ shift,
                    out=out,
                )
            else:
                source = self._rest[index]
                if pose.points[index] is not None:
                    source = wp.array(pose.points[index], dtype=wp.vec3, device=self.device)
                transform = pose.mesh_to_world[index] @ shift
                skinning_kernels.transform_points(source, transform, out=out, device=self.device)
        self._done_static = True
        return self.points

    def check_finite(self) -> np.ndarray:
        """Copy this frame's points to the host and check them.

        Returns:
            A host copy of the points, float32, shape [vertex_count, 3]. A copy, not the view ``.numpy()`` gives on
            the CPU: the next :meth:`update` overwrites that memory.

        Raises:
            InputError: Naming the first mesh whose current points are not finite.
        """
        host = self.points.numpy().copy()
        bad = ~np.isfinite(host).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            mesh = int(np.searchsorted(self.mesh_vertex_start, first, side="right") - 1)
            raise InputError(f"mesh {self.scene.meshes[mesh].path} has NaN or inf in its deformed points")
        return host


def _scene_origin(pose: FramePose) -> np.ndarray:
    """A world point near the scene: the mean translation of the first frame's skeleton and mesh transforms."""
    translations = [m[3, :3] for m in [*pose.skeleton_to_world, *pose.mesh_to_world]]
    return np.mean(translations, axis=0) if translations else np.zeros(3)


def _apply(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Row-vector affine transform of points [N, 3] by a 4x4."""
    return points @ matrix[:3, :3] + matrix[3, :3]

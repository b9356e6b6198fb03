"""Plain-array description of a scene: what the USD reader produces and the per-frame pipeline consumes.

Nothing here imports ``pxr``. Matrices follow USD's row-vector convention (``p' = p @ M``, translation in the
last row), float64, so that values read from a stage can be stored without reinterpretation; the kernels
receive them transposed to Warp's column convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class InputError(ValueError):
    """Invalid user input (file, frame spec, mesh path, arrays). The CLI prints its message as one line."""


class InputWarning(UserWarning):
    """Input a run goes on with, less what could not be read (a dome texture ambient occlusion does not need,
    references that could not be opened). The CLI prints its message as one line on stderr."""


@dataclass
class BlendShapes:
    """Sparse blend-shape sub-shapes of one mesh, as ``UsdSkel.BlendShapeQuery`` describes them.

    Attributes:
        point_indices: Point index per offset, int32, shape [offset_count].
        offsets: Point offsets in the mesh's rest space, float32, shape [offset_count, 3].
        subshape_start: Start of each sub-shape in ``point_indices``/``offsets``, int32, shape [subshape_count + 1].
    """

    point_indices: np.ndarray
    offsets: np.ndarray
    subshape_start: np.ndarray

    @property
    def subshape_count(self) -> int:
        return len(self.subshape_start) - 1


@dataclass
class SkinBinding:
    """How one mesh is skinned to a skeleton.

    Attributes:
        skeleton_index: Index into :attr:`Scene.skeletons`.
        joint_indices: Influencing joint per point and slot, already mapped to the skeleton's joint order,
            int32, shape [point_count, influence_count].
        joint_weights: Weight per point and slot as authored (UsdSkel does not normalise when skinning), float32,
            shape [point_count, influence_count].
        geom_bind_transform: Mesh space to bind space, float64, shape [4, 4] (row-vector convention).
        method: ``"classicLinear"`` or ``"dualQuaternion"``.
        blend_shapes: Sparse sub-shapes, or None when the mesh has no blend shapes.
    """

    skeleton_index: int
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    geom_bind_transform: np.ndarray
    method: str = "classicLinear"
    blend_shapes: BlendShapes | None = None


@dataclass
class Skeleton:
    """A skeleton instance (a UsdSkel binding's skeleton query) with its joint count and prim path."""

    path: str
    joint_count: int


@dataclass
class Mesh:
    """One mesh that takes part (occludes, and is baked unless not a target).

    Attributes:
        path: USD prim path.
        rest_points: Points at the rest/default pose in mesh space, float32, shape [point_count, 3].
        face_vertex_counts: Vertices per face, int32, shape [face_count].
        face_vertex_indices: Flattened face vertex indices, int32, shape [sum(face_vertex_counts)].
        left_handed: True for ``orientation = "leftHanded"``.
        skin: Skinning binding, or None for unskinned meshes.
        animated_points: True when ``points`` has time samples (read per frame).
        animated_transform: True when the local-to-world transform may change over time.
        target: True when the mesh's primvars are baked.
        has_display_color: True when the input authors the mesh's own ``primvars:displayColor`` (never replaced).
        albedo: Diffuse albedo per point in [0, 1] (its displayColor, else a bound UsdPreviewSurface's
            diffuseColor, else 0.5), float32, shape [point_count, 3]; None when not read.
        instance: For a mesh inside a native USD instance (an instance proxy), the path of the instanceable prim
            it belongs to; None otherwise. It occludes like any mesh, but is baked only when the bake de-instances
            it (primvars cannot be authored inside an instance).
        point_instance: For one instance of a PointInstancer's prototype mesh, ``(instancer path, instance index)``
            (``path`` is then the prototype mesh's); it occludes where the instancer places it and is never baked.
        implicit: For a tessellated implicit surface (``UsdGeom.Sphere``, ``Cube``, ...), its type name; it occludes
            and is never baked.
        animated_visibility: True when its visibility (or an ancestor's) has time samples: on a frame where it is
            hidden it occludes nothing (:attr:`FramePose.hidden`).
        hole_indices: Faces that are holes (USD's ``holeIndices``), int32, shape [hole_count]: no surface there.
    """

    path: str
    rest_points: np.ndarray
    face_vertex_counts: np.ndarray
    face_vertex_indices: np.ndarray
    left_handed: bool = False
    skin: SkinBinding | None = None
    animated_points: bool = False
    animated_transform: bool = False
    target: bool = True
    has_display_color: bool = False
    albedo: np.ndarray | None = None
    instance: str | None = None
    point_instance: tuple[str, int] | None = None
    implicit: str | None = None
    animated_visibility: bool = False
    hole_indices: np.ndarray | None = None

    @property
    def point_count(self) -> int:
        return len(self.rest_points)

    def triangles(self) -> np.ndarray:
        """The mesh's fan triangulation (:func:`triangulate`), holes left out, int32, shape [triangle_count, 3]."""
        return triangulate(
            self.face_vertex_counts,
            self.face_vertex_indices,
            left_handed=self.left_handed,
            hole_indices=self.hole_indices,
        )

    @property
    def is_static(self) -> bool:
        return self.skin is None and not (self.animated_points or self.animated_transform or self.animated_visibility)


@dataclass
class FramePose:
    """Everything that changes per frame, as plain arrays.

    Attributes:
        skinning_transforms: Per skeleton, joint skinning transforms (``ComputeSkinningTransforms``), float64,
            shape [joint_count, 4, 4], row-vector convention.
        skeleton_to_world: Per skeleton, its local-to-world transform, float64, shape [4, 4].
        mesh_to_world: Per mesh, its local-to-world transform, float64, shape [4, 4] (skinned points are in
            skeleton space, so it is used for a skinned mesh only when it is bound for blend shapes alone).
        blend_shape_weights: Per mesh, sub-shape weights float32 shape [subshape_count], or None.
        points: Per mesh, time-sampled points in mesh space float32 shape [point_count, 3], or None to use
            ``rest_points``.
        lights: The stage's UsdLux lights at this time, in world space (:class:`warp_ao.lights.Light`).
        hidden: Per mesh, True when it is invisible at this time (it then collapses to a point, which occludes
            nothing); empty when no mesh is.
        copy_skeleton_to_world: Per mesh, for a skinned PointInstancer copy of a prototype mesh, where this copy
            places its skeleton's points (float64 [4, 4]; the copies share the skeleton's pose); None for every
            other mesh, which ``skeleton_to_world`` places. Empty when the scene has no such copy.
    """

    skinning_transforms: list[np.ndarray] = field(default_factory=list)
    skeleton_to_world: list[np.ndarray] = field(default_factory=list)
    mesh_to_world: list[np.ndarray] = field(default_factory=list)
    blend_shape_weights: list[np.ndarray | None] = field(default_factory=list)
    points: list[np.ndarray | None] = field(default_factory=list)
    lights: list = field(default_factory=list)
    hidden: list[bool] = field(default_factory=list)
    copy_skeleton_to_world: list[np.ndarray | None] = field(default_factory=list)

    def mesh_skeleton_to_world(self, mesh_index: int, skeleton_index: int) -> np.ndarray:
        """The transform that places a skinned mesh's skeleton-space points in the world, shape [4, 4]."""
        if self.copy_skeleton_to_world and self.copy_skeleton_to_world[mesh_index] is not None:
            return self.copy_skeleton_to_world[mesh_index]
        return self.skeleton_to_world[skeleton_index]


@dataclass
class Scene:
    """All meshes of a stage and its skeletons, plus stage metadata copied to the output layer.

    ``light_paths`` lists the supported UsdLux lights (their values arrive per frame in
    :attr:`FramePose.lights`); ``lights_animated`` is True when any of them may change over time.
    """

    meshes: list[Mesh]
    skeletons: list[Skeleton] = field(default_factory=list)
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    time_codes_per_second: float = 24.0
    start_time_code: float = 0.0
    end_time_code: float = 0.0
    default_prim: str | None = None
    light_paths: list[str] = field(default_factory=list)
    lights_animated: bool = False

    @property
    def vertex_count(self) -> int:
        return sum(m.point_count for m in self.meshes)


def triangulate(
    face_vertex_counts: np.ndarray,
    face_vertex_indices: np.ndarray,
    *,
    left_handed: bool = False,
    hole_indices: np.ndarray | None = None,
):
    """Fan-triangulate polygons of any size, with right-handed winding.

    Args:
        face_vertex_counts: Vertices per face, shape [face_count]. Faces with fewer than 3 vertices are dropped.
        face_vertex_indices: Flattened vertex indices, shape [sum(face_vertex_counts)].
        left_handed: Reverse each triangle so that the right-hand rule gives the face normal USD means.
        hole_indices: Faces that are holes (USD's ``holeIndices``): dropped, as renderers draw nothing there.

    Returns:
        Triangle vertex indices, int32, shape [triangle_count, 3].
    """
    counts = np.asarray(face_vertex_counts, dtype=np.int64)
    indices = np.asarray(face_vertex_indices, dtype=np.int64)
    if counts.size == 0:
        return np.zeros((0, 3), dtype=np.int32)
    if counts.min() < 0 or counts.sum() != len(indices):
        raise InputError(
            f"faceVertexCounts sum to {int(counts.sum())} but faceVertexIndices has {len(indices)} entries"
        )
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri_per_face = np.maximum(counts - 2, 0)
    if hole_indices is not None and len(hole_indices):
        tri_per_face[np.asarray(hole_indices, dtype=np.int64)] = 0
    face_of_tri = np.repeat(np.arange(len(counts)), tri_per_face)
    # k-th triangle of a face fans from its first vertex: (0, k+1, k+2).
    k = np.arange(len(face_of_tri)) - np.repeat(np.cumsum(tri_per_face) - tri_per_face, tri_per_face)
    base = starts[face_of_tri]
    tris = np.stack([indices[base], indices[base + k + 1], indices[base + k + 2]], axis=1)
    if left_handed:
        tris = tris[:, [0, 2, 1]]
    return np.ascontiguousarray(tris, dtype=np.int32)

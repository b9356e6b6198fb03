"""Generated scenes where the disk method is known to struggle (issue 4), one per failure mode, plus a registry.

Every generator writes a small Y-up stage (metersPerUnit 1, time codes 1..frames) with one skinned, animated
figure (a ``UsdSkel.Root`` at ``/World/Figure`` with its Skeleton and SkelAnimation) and, where the failure mode
needs it, static meshes under ``/World``. Skinned points are authored in skeleton (bind) space with an identity
``geomBindTransform``. The scenes stay small (about 1.5k to 5k vertices at ``detail = 1``) so that a 1024-ray
reference takes seconds; ``detail`` scales the tessellation (vertex count about ``detail ** 2``).

* :func:`write_open_surfaces` (mode 1): one-sided emitters. A figure standing on an open ground grid, wearing an
  open, single-sided skirt and a cape (open sheet); its torso and legs are closed bodies whose vertices are split
  at UV-like seams, as glTF-converted meshes are, so they are only found closed after welding.
* :func:`write_near_contact` (mode 2): an arm that swings into the torso (pressing about 1 cm into it at the peak),
  an elbow that folds tight, and four fingers, closer to each other than their own radius, that curl into a fist.
* :func:`write_coarse_tessellation` (mode 3): big triangles next to tiny ones: a one-quad-per-face box, a ground
  graded from millimetre cells to metre cells, a 6-sided bending cylinder with sliver cap fans, and a finely
  tessellated ball that rolls against the box.
* :func:`write_pass_oscillation` (mode 4): deep multi-bounce occlusion where passes swing: a stack of thin plates
  that close to a few millimetres and open again, and a ball that sinks into an open bowl.
* :func:`write_temporal_stability` (mode 5): poses far from the rest pose: two straight tentacles (rest) coil into
  spirals, one around a static post, so groups built from the rest pose spread; the motion is smooth so any pop
  between frames shows in the temporal error.
* :func:`write_props`: many small separate parts, a field of 144 crates with six small ones moving among them,
  where far footprints of crates stand behind the exact triangles of nearer ones.

:data:`SCENES` maps a scene name to its generator, covering these, the shells figure of issue 8
(:func:`warp_ao.scenes.shells.write_shells`), the demo, the crowd, the props and the mechanical assembly of issue 33
(:func:`warp_ao.scenes.assembly.write_assembly`, 35k vertices: the one large scene), with one signature:
``generator(path, *, frames=None, detail=1.0) -> Path``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from warp_ao.scenes.demo import (
    _matrix,
    _partition_weights,
    _quat_from_matrix,
    _rot3,
    _top_influences,
    _tube,
    write_demo,
)
from warp_ao.scenes.primitives import (
    animated_stage,
    box,
    define_mesh,
    export_stage,
    grid_plane,
    revolve,
    uv_sphere,
)

FIGURE_PATH = "/World/Figure"
SKELETON_PATH = "/World/Figure/Skel"
ANIMATION_PATH = "/World/Figure/Skel/Anim"

MeshArrays = tuple[np.ndarray, np.ndarray, np.ndarray]


# --- Mesh helpers ----------------------------------------------------------------------------------------------


def merge(*meshes: MeshArrays) -> MeshArrays:
    """Concatenate meshes into one (separate shells of one prim), offsetting indices."""
    points, counts, indices, offset = [], [], [], 0
    for p, c, i in meshes:
        points.append(np.asarray(p, dtype=np.float32))
        counts.append(np.asarray(c, dtype=np.int32))
        indices.append(np.asarray(i, dtype=np.int64) + offset)
        offset += len(p)
    return np.concatenate(points), np.concatenate(counts), np.concatenate(indices).astype(np.int32)


def flipped(mesh: MeshArrays) -> MeshArrays:
    """The same surface with every face's winding reversed (normals point the other way)."""
    points, counts, indices = mesh
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.empty_like(indices)
    for s, n in zip(starts, counts, strict=True):
        out[s : s + n] = indices[s : s + n][::-1]
    return points, counts, out


def placed(mesh: MeshArrays, rotation: np.ndarray | None = None, translation: Sequence[float] = (0.0, 0.0, 0.0)):
    """``points @ rotation + translation`` (row vectors), topology unchanged."""
    points, counts, indices = mesh
    p = np.asarray(points, dtype=np.float64)
    if rotation is not None:
        p = p @ rotation
    return (p + np.asarray(translation)).astype(np.float32), counts, indices


def along(start: Sequence[float], end: Sequence[float]) -> np.ndarray:
    """Row-vector rotation that takes +Y onto the direction from ``start`` to ``end``."""
    d = np.asarray(end, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    d /= np.linalg.norm(d)
    y = np.array([0.0, 1.0, 0.0])
    axis = np.cross(y, d)
    if np.linalg.norm(axis) < 1e-9:
        return np.eye(3) if d[1] > 0 else _rot3((1.0, 0.0, 0.0), 180.0)
    return _rot3(axis, np.degrees(np.arccos(np.clip(y @ d, -1.0, 1.0))))


def capsule(start, end, radius: float, *, segments: int, spacing: float, cap_rings: int = 4, end_radius=None):
    """Closed tapered tube with round caps from ``start`` to ``end``; also each point's coordinate along it.

    Returns:
        ``((points, counts, indices), along)``: ``along`` in scene units from ``start``, shape [P].
    """
    length = float(np.linalg.norm(np.asarray(end, dtype=np.float64) - np.asarray(start, dtype=np.float64)))
    profile = np.array([[0.0, radius], [length, radius if end_radius is None else end_radius]])
    points, counts, indices, s = _tube(profile, segments, spacing, cap_rings)
    return placed((points, counts, indices), along(start, end), start), s


def open_tube(start, end, radius: float, *, segments: int, rings: int, end_radius=None) -> MeshArrays:
    """Open (uncapped), single-sided tube from ``start`` to ``end``, normals away from the axis."""
    r1 = radius if end_radius is None else end_radius
    phi = 2.0 * np.pi * np.arange(segments) / segments
    t = np.linspace(0.0, 1.0, rings + 1)
    length = float(np.linalg.norm(np.asarray(end, dtype=np.float64) - np.asarray(start, dtype=np.float64)))
    r = radius + (r1 - radius) * t
    pts = np.stack(
        [
            r[:, None] * np.cos(phi)[None, :],
            np.broadcast_to(t[:, None] * length, (rings + 1, segments)),
            r[:, None] * np.sin(phi)[None, :],
        ],
        axis=-1,
    ).reshape(-1, 3)
    j = np.arange(segments)
    jn = (j + 1) % segments
    row = np.arange(rings)[:, None] * segments
    quads = np.stack([row + j, row + segments + j, row + segments + jn, row + jn], axis=-1).reshape(-1, 4)
    mesh = (pts.astype(np.float32), np.full(len(quads), 4, dtype=np.int32), quads.ravel().astype(np.int32))
    return placed(mesh, along(start, end), start)


def open_cap(radius: float, *, segments: int, rings: int, opening: float = 90.0) -> MeshArrays:
    """Open spherical cap about +Y (a dome; ``opening`` degrees from the pole to the rim), normals outward."""
    theta = np.radians(opening) * np.arange(1, rings + 1) / rings
    heights = radius * np.cos(theta)[::-1]
    radii = radius * np.sin(theta)[::-1]
    # revolve() needs both poles; build it closed and drop the bottom fan to leave the rim open.
    points, counts, indices = revolve(heights, radii, segments, bottom=heights[0] - 1e-3, top=radius)
    keep_faces = np.ones(len(counts), dtype=bool)
    keep_faces[:segments] = False  # the bottom fan comes first
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    indices = np.concatenate([indices[s : s + n] for s, n, k in zip(starts, counts, keep_faces, strict=True) if k])
    counts = counts[keep_faces]
    used = np.zeros(len(points), dtype=bool)
    used[indices] = True
    remap = np.cumsum(used) - 1
    return points[used], counts, remap[indices].astype(np.int32)


def split_seams(mesh: MeshArrays, charts: np.ndarray) -> tuple[MeshArrays, np.ndarray]:
    """Duplicate vertices where faces of different charts meet, as UV seams do in glTF-converted meshes.

    Args:
        mesh: ``(points, counts, indices)``.
        charts: Chart id per face, shape [face_count].

    Returns:
        ``(mesh, source)``: the mesh with one vertex per (vertex, chart) pair (positions are exact copies), and the
        original vertex of each new one, int64 shape [new_point_count] (to carry per-vertex data over).
    """
    points, counts, indices = mesh
    chart_count = int(charts.max()) + 1
    face_of_corner = np.repeat(np.arange(len(counts)), counts)
    key = indices.astype(np.int64) * chart_count + charts[face_of_corner]
    unique, inverse = np.unique(key, return_inverse=True)
    source = unique // chart_count
    return (points[source].astype(np.float32), counts, inverse.reshape(-1).astype(np.int32)), source


def face_centroids(mesh: MeshArrays) -> np.ndarray:
    points, counts, indices = mesh
    face = np.repeat(np.arange(len(counts)), counts)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, face, points[indices])
    return sums / counts[:, None]


def seam_charts(mesh: MeshArrays, center: Sequence[float], pieces: int = 3) -> np.ndarray:
    """Chart per face by its angle about the vertical axis through ``center`` (``pieces`` UV islands)."""
    c = face_centroids(mesh) - np.asarray(center)
    angle = np.arctan2(c[:, 2], c[:, 0]) + np.pi
    return np.minimum((angle / (2.0 * np.pi) * pieces).astype(np.int64), pieces - 1)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def bump(u: float, rise0: float, rise1: float, fall0: float, fall1: float) -> float:
    """0 before ``rise0``, eases to 1 at ``rise1``, holds, eases back to 0 from ``fall0`` to ``fall1``."""
    return float(_smoothstep((u - rise0) / (rise1 - rise0)) * (1.0 - _smoothstep((u - fall0) / (fall1 - fall0))))


def blend_weights(s: np.ndarray, joints: Sequence[int], centres: Sequence[float], half: float):
    """Two-influence weights along a coordinate: joint ``k`` between ``centres[k-1]`` and ``centres[k]``.

    Args:
        s: Coordinate per point, shape [P].
        joints: Joint per zone, ``len(centres) + 1`` of them.
        centres: Zone boundaries, increasing.
        half: Half width of each blend.

    Returns:
        ``(joint_indices int32 [P, 2], joint_weights float32 [P, 2])``.
    """
    dense = _partition_weights(np.asarray(s, dtype=np.float64), [(c, half) for c in centres])
    ji, jw = _top_influences(dense, list(joints), 2)
    return ji.reshape(-1, 2), jw.reshape(-1, 2)


def rigid(mesh: MeshArrays, joint: int) -> dict:
    """A mesh bound rigidly (weight 1) to one joint."""
    n = len(mesh[0])
    return dict(mesh=mesh, joint_indices=np.full((n, 1), joint, np.int32), joint_weights=np.ones((n, 1), np.float32))


def merge_skinned(*parts: dict) -> dict:
    """One skinned mesh of several (each ``dict(mesh=..., joint_indices=..., joint_weights=...)``, as :func:`rigid`
    makes), their points and influences concatenated in order."""
    return dict(
        mesh=merge(*(p["mesh"] for p in parts)),
        joint_indices=np.concatenate([p["joint_indices"] for p in parts]),
        joint_weights=np.concatenate([p["joint_weights"] for p in parts]),
    )


# --- Rig and stage ---------------------------------------------------------------------------------------------


@dataclass
class Rig:
    """A skeleton whose bind transforms are pure translations to each joint's pivot (skeleton space).

    Attributes:
        names: Joint names.
        parents: Parent index per joint (-1 for the root), parents before children.
        pivots: Joint positions in the bind pose, float64 shape [J, 3].
    """

    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    pivots: list = field(default_factory=list)

    def add(self, name: str, parent: str | None, pivot: Sequence[float]) -> int:
        self.names.append(name)
        self.parents.append(-1 if parent is None else self.names.index(parent))
        self.pivots.append(np.asarray(pivot, dtype=np.float64))
        return len(self.names) - 1

    def index(self, name: str) -> int:
        return self.names.index(name)

    def paths(self) -> list[str]:
        out = []
        for name, parent in zip(self.names, self.parents, strict=True):
            out.append(name if parent < 0 else f"{out[parent]}/{name}")
        return out

    def locals(self, rotations: dict[str, np.ndarray], root_offset: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
        """Joint-local transforms (row-vector 4x4) for rotations about each joint's pivot, in its parent's frame.

        Args:
            rotations: Joint name to 3x3 row-vector rotation; joints not named stay at rest.
            root_offset: Extra translation of the root joint.

        Returns:
            float64 shape [J, 4, 4].
        """
        out = np.tile(np.eye(4), (len(self.names), 1, 1))
        for j, (name, parent) in enumerate(zip(self.names, self.parents, strict=True)):
            if name in rotations:
                out[j, :3, :3] = rotations[name]
            if parent < 0:
                out[j, 3, :3] = self.pivots[j] + np.asarray(root_offset, dtype=np.float64)
            else:
                out[j, 3, :3] = self.pivots[j] - self.pivots[parent]
        return out


def write_skinned_stage(
    path: str | Path,
    rig: Rig,
    frame_locals: np.ndarray,
    skinned: dict[str, dict],
    *,
    static: dict[str, MeshArrays] | None = None,
    fps: float = 24.0,
) -> Path:
    """Write a stage with one skinned figure and optional static meshes.

    Args:
        path: Output file (.usda, .usdc or .usd).
        rig: The skeleton.
        frame_locals: Joint-local transforms per frame, float64 shape [F, J, 4, 4] (time codes 1..F).
        skinned: Mesh name to ``dict(mesh=(points, counts, indices), joint_indices=[P, k], joint_weights=[P, k])``,
            points in skeleton space; the prims are ``/World/Figure/<name>``.
        static: Mesh name to arrays, prims ``/World/<name>``.
        fps: Time codes per second.

    Returns:
        The written path.
    """
    from pxr import Gf, Sdf, Usd, UsdSkel, Vt

    frames = len(frame_locals)
    stage, world = animated_stage(frames, fps)
    for name, mesh in (static or {}).items():
        define_mesh(stage, f"/World/{name}", *mesh)

    root = UsdSkel.Root.Define(stage, FIGURE_PATH)
    UsdSkel.BindingAPI.Apply(root.GetPrim()).CreateSkeletonRel().SetTargets([Sdf.Path(SKELETON_PATH)])
    joints = rig.paths()
    bind = np.tile(np.eye(4), (len(joints), 1, 1))
    bind[:, 3, :3] = np.asarray(rig.pivots)
    rest_local = rig.locals({})
    skel = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
    skel.CreateJointsAttr(Vt.TokenArray(joints))
    skel.CreateJointNamesAttr(Vt.TokenArray(list(rig.names)))
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_matrix(m) for m in bind]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_matrix(m) for m in rest_local]))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([Sdf.Path(ANIMATION_PATH)])
    anim = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
    anim.CreateJointsAttr(Vt.TokenArray(joints))
    trans_attr, rot_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * len(joints)))
    for f in range(frames):
        time = Usd.TimeCode(f + 1)
        trans_attr.Set(Vt.Vec3fArray.FromNumpy(frame_locals[f, :, 3, :3].astype(np.float32)), time)
        rot_attr.Set(Vt.QuatfArray([Gf.Quatf(*_quat_from_matrix(m).tolist()) for m in frame_locals[f]]), time)

    for name, m in skinned.items():
        prim_path = f"{FIGURE_PATH}/{name}"
        if not Sdf.Path.IsValidIdentifier(name):
            raise ValueError(f"mesh name {name!r} is not a valid USD prim name")
        mesh = define_mesh(stage, prim_path, *m["mesh"])
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        ji = np.asarray(m["joint_indices"], dtype=np.int32)
        jw = np.asarray(m["joint_weights"], dtype=np.float32)
        binding.CreateJointIndicesPrimvar(False, ji.shape[1]).Set(Vt.IntArray.FromNumpy(ji.ravel()))
        binding.CreateJointWeightsPrimvar(False, jw.shape[1]).Set(Vt.FloatArray.FromNumpy(jw.ravel()))
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    return export_stage(stage, path)


def _check(frames: int, detail: float) -> None:
    if frames < 2:
        raise ValueError(f"frames must be >= 2 (got {frames})")
    if not detail > 0:
        raise ValueError(f"detail must be > 0 (got {detail})")


def _n(value: float, detail: float, least: int = 3) -> int:
    return max(least, int(round(value * detail)))


# --- Mode 1: one-sided emitters --------------------------------------------------------------------------------


def write_open_surfaces(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Failure mode 1: a figure on an open floor, with an open skirt and cape and seam-split closed bodies."""
    frames = frames or 16
    _check(frames, detail)
    rig = Rig()
    rig.add("root", None, (0.0, 0.92, 0.0))
    rig.add("spine", "root", (0.0, 1.12, 0.0))
    rig.add("chest", "spine", (0.0, 1.36, 0.0))
    rig.add("cape", "chest", (0.0, 1.5, -0.17))
    rig.add("skirt", "root", (0.0, 0.98, 0.0))
    for side, x in (("L", 0.09), ("R", -0.09)):
        rig.add(f"hip_{side}", "root", (x, 0.9, 0.0))
        rig.add(f"knee_{side}", f"hip_{side}", (x, 0.48, 0.0))
    seg, spacing = _n(20, detail, 8), 0.035 / detail

    torso, s = capsule((0.0, 0.95, 0.0), (0.0, 1.5, 0.0), 0.15, segments=seg, spacing=spacing, end_radius=0.13)
    torso, source = split_seams(torso, seam_charts(torso, (0.0, 0.0, 0.0), 3))
    ji, jw = blend_weights(s[source], [rig.index("root"), rig.index("spine"), rig.index("chest")], (0.2, 0.45), 0.06)
    skinned = {"Torso": dict(mesh=torso, joint_indices=ji, joint_weights=jw)}
    for side, x in (("L", 0.09), ("R", -0.09)):
        leg, s = capsule((x, 0.92, 0.0), (x, 0.075, 0.0), 0.065, segments=seg, spacing=spacing, end_radius=0.05)
        leg_split, source = split_seams(leg, seam_charts(leg, (x, 0.0, 0.0), 2))
        ji, jw = blend_weights(s[source], [rig.index(f"hip_{side}"), rig.index(f"knee_{side}")], (0.44,), 0.06)
        skinned[f"Leg{side}"] = dict(mesh=leg_split, joint_indices=ji, joint_weights=jw)
    skirt = open_tube(
        (0.0, 0.98, 0.0), (0.0, 0.58, 0.0), 0.17, segments=_n(28, detail, 8), rings=_n(10, detail, 2), end_radius=0.3
    )
    skinned["Skirt"] = rigid(skirt, rig.index("skirt"))
    rows, cols = _n(14, detail, 3), _n(10, detail, 3)
    cape = grid_plane((0.34, 0.62), (cols, rows), 0.0)
    cp = cape[0].astype(np.float64)
    # Stand the grid up behind the back (normal -Z, away from the body), curved around it.
    x, depth = cp[:, 0], cp[:, 2]
    y = 1.5 - (depth + 0.31)
    z = -0.17 - 0.12 * (1.0 - np.cos(x / 0.34 * np.pi)) * 0.5
    cape = (np.stack([x, y, z], axis=1).astype(np.float32), cape[1], cape[2])
    cape = flipped(cape) if _normal_z(cape) > 0 else cape
    hang = np.clip((1.5 - y) / 0.62, 0.0, 1.0)
    ji = np.stack([np.full(len(y), rig.index("chest")), np.full(len(y), rig.index("cape"))], axis=1).astype(np.int32)
    jw = np.stack([1.0 - hang, hang], axis=1).astype(np.float32)
    skinned["Cape"] = dict(mesh=cape, joint_indices=ji, joint_weights=jw)
    ground = grid_plane(3.0, _n(24, detail, 4), 0.0)

    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        wave = np.sin(2.0 * np.pi * u)
        knee = 35.0 * bump(u, 0.1, 0.4, 0.6, 0.9)
        rotations = {
            "spine": _rot3((1, 0, 0), 10.0 * wave),
            "skirt": _rot3((0, 0, 1), 12.0 * wave) @ _rot3((1, 0, 0), 8.0 * np.cos(2 * np.pi * u)),
            "cape": _rot3((1, 0, 0), 35.0 * bump(u, 0.0, 0.5, 0.5, 1.0)),
            "hip_L": _rot3((1, 0, 0), -0.5 * knee),
            "knee_L": _rot3((1, 0, 0), knee),
        }
        frame_locals.append(rig.locals(rotations))
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static={"Ground": ground})


def _normal_z(mesh: MeshArrays) -> float:
    points, counts, indices = mesh
    tri = points[indices[:3]].astype(np.float64)
    return float(np.cross(tri[1] - tri[0], tri[2] - tri[0])[2])


# --- Mode 2: near contact and interpenetration -----------------------------------------------------------------


def write_near_contact(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Failure mode 2: an arm pressing into the torso, a tight elbow fold, fingers closer than their radius."""
    frames = frames or 16
    _check(frames, detail)
    rig = Rig()
    rig.add("root", None, (0.0, 1.0, 0.0))
    rig.add("chest", "root", (0.0, 1.3, 0.0))
    rig.add("shoulder", "chest", (0.24, 1.42, 0.0))
    rig.add("elbow", "shoulder", (0.24, 1.14, 0.0))
    rig.add("wrist", "elbow", (0.24, 0.88, 0.0))
    finger_x = (-0.027, -0.009, 0.009, 0.027)  # 18 mm apart, radius 9.5 mm: 1 mm gaps
    for k, dx in enumerate(finger_x):
        rig.add(f"knuckle{k}", "wrist", (0.24 + dx, 0.8, 0.0))
        rig.add(f"joint{k}", f"knuckle{k}", (0.24 + dx, 0.765, 0.0))
    seg, spacing = _n(20, detail, 8), 0.03 / detail

    torso, s = capsule((0.0, 0.8, 0.0), (0.0, 1.55, 0.0), 0.17, segments=_n(28, detail, 8), spacing=spacing)
    ji, jw = blend_weights(s, [rig.index("root"), rig.index("chest")], (0.4,), 0.08)
    skinned = {"Torso": dict(mesh=torso, joint_indices=ji, joint_weights=jw)}
    arm, s = capsule((0.24, 1.44, 0.0), (0.24, 0.9, 0.0), 0.05, segments=seg, spacing=spacing, end_radius=0.04)
    ji, jw = blend_weights(s, [rig.index("shoulder"), rig.index("elbow"), rig.index("wrist")], (0.3, 0.54), 0.035)
    skinned["Arm"] = dict(mesh=arm, joint_indices=ji, joint_weights=jw)
    palm = uv_sphere(1.0, (0.0, 0.0, 0.0), _n(16, detail, 6), _n(10, detail, 4))
    palm = (palm[0] * np.array([0.042, 0.04, 0.018], np.float32) + np.array([0.24, 0.84, 0.0], np.float32),) + palm[1:]
    skinned["Palm"] = rigid(palm, rig.index("wrist"))
    fingers, fji, fjw = [], [], []
    for k, dx in enumerate(finger_x):
        finger, s = capsule(
            (0.24 + dx, 0.81, 0.0),
            (0.24 + dx, 0.725, 0.0),
            0.0095,
            segments=_n(10, detail, 6),
            spacing=0.006 / detail,
            cap_rings=3,
        )
        ji, jw = blend_weights(s, [rig.index(f"knuckle{k}"), rig.index(f"joint{k}")], (0.045,), 0.008)
        fingers.append(finger)
        fji.append(ji)
        fjw.append(jw)
    skinned["Fingers"] = dict(
        mesh=merge(*fingers), joint_indices=np.concatenate(fji), joint_weights=np.concatenate(fjw)
    )

    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        # Swing the arm in to the torso (2 cm between the surfaces at rest: the elbow touches at about 4 degrees
        # and is about 1.6 cm inside at the peak), fold the elbow tight, curl the fingers (1 mm apart) forward.
        press = bump(u, 0.05, 0.45, 0.75, 1.0)
        fold = bump(u, 0.15, 0.55, 0.8, 1.0)
        curl = bump(u, 0.2, 0.6, 0.85, 1.0)
        rotations = {
            "shoulder": _rot3((0, 0, 1), -7.5 * press),
            "elbow": _rot3((1, 0, 0), -150.0 * fold),
            "wrist": _rot3((1, 0, 0), -20.0 * fold),
        }
        for k in range(len(finger_x)):
            rotations[f"knuckle{k}"] = _rot3((1, 0, 0), -80.0 * curl)
            rotations[f"joint{k}"] = _rot3((1, 0, 0), -95.0 * curl)
        frame_locals.append(rig.locals(rotations))
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned)


# --- Mode 3: coarse and non-uniform tessellation ---------------------------------------------------------------


def graded_ground(size: float, cells: int, *, power: float = 3.0) -> MeshArrays:
    """Open ground grid at ``y = 0`` whose cells grow from the centre outwards as ``|t| ** power``."""
    points, counts, indices = grid_plane(2.0, cells, 0.0)
    p = points.astype(np.float64)
    for axis in (0, 2):
        p[:, axis] = np.sign(p[:, axis]) * np.abs(p[:, axis]) ** power * 0.5 * size
    return p.astype(np.float32), counts, indices


def write_coarse_tessellation(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Failure mode 3: one-quad-per-face box, graded ground, a coarse bending cylinder, a fine rolling ball."""
    frames = frames or 16
    _check(frames, detail)
    rig = Rig()
    rig.add("root", None, (0.0, 0.0, 0.0))
    rig.add("ball", "root", (0.9, 0.2, 0.0))
    rig.add("base", "root", (-0.6, 0.09, 0.45))
    rig.add("bend", "base", (-0.6, 0.44, 0.45))
    # A dense ball (tiny triangles) on the ground that rolls up against a box of huge ones.
    ball = uv_sphere(0.2, (0.9, 0.2, 0.0), _n(44, detail, 8), _n(22, detail, 4))
    skinned = {"Ball": rigid(ball, rig.index("ball"))}
    # A 6-sided cylinder: long thin quads, sliver cap fans; bent in the middle by a second joint.
    column, s = capsule((-0.6, 0.09, 0.45), (-0.6, 0.79, 0.45), 0.09, segments=6, spacing=0.35, cap_rings=1)
    ji, jw = blend_weights(s, [rig.index("base"), rig.index("bend")], (0.35,), 0.05)
    skinned["Column"] = dict(mesh=column, joint_indices=ji, joint_weights=jw)
    # A finely tessellated open cloth lying 1 mm above the box's two huge top triangles.
    sheet = grid_plane((0.3, 0.3), _n(24, detail, 3), 0.0)
    sheet = placed(sheet, None, (0.0, 0.401, -0.05))
    skinned["Sheet"] = rigid(sheet, rig.index("root"))
    static = {
        "Ground": graded_ground(3.0, _n(30, detail, 4)),
        "Block": box((0.8, 0.4, 0.5), (0.0, 0.2, 0.0), subdivisions=1),
        "Slab": box((0.5, 0.06, 0.5), (-0.35, 0.03, -0.6), subdivisions=(_n(20, detail, 2), 1, _n(20, detail, 2))),
    }
    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        roll = bump(u, 0.0, 0.5, 0.5, 1.0)
        travel = -0.295 * roll  # the ball's surface comes within 5 mm of the block's big face (x = 0.4)
        locals_ = rig.locals(
            {"ball": _rot3((0, 0, 1), -np.degrees(travel / 0.2)), "bend": _rot3((1, 0, 0), -70.0 * roll)}
        )
        locals_[rig.index("ball"), 3, 0] += travel
        frame_locals.append(locals_)
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static=static)


# --- Mode 4: pass oscillation ----------------------------------------------------------------------------------


def write_pass_oscillation(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Failure mode 4: a stack of thin plates that closes to 3 mm gaps and a ball sinking into an open bowl."""
    frames = frames or 16
    _check(frames, detail)
    plate_count = 5
    rig = Rig()
    rig.add("root", None, (0.0, 0.0, 0.0))
    for k in range(plate_count):
        rig.add(f"plate{k}", "root", (-0.5, 0.1 + 0.12 * k, 0.0))
    rig.add("ball", "root", (0.55, 0.55, 0.0))
    n = _n(10, detail, 2)
    skinned = {}
    plates = []
    for k in range(plate_count):
        plates.append(rigid(box((0.6, 0.03, 0.6), (-0.5, 0.1 + 0.12 * k, 0.0), subdivisions=(n, 1, n)), k + 1))
    skinned["Plates"] = merge_skinned(*plates)
    ball = uv_sphere(0.14, (0.55, 0.55, 0.0), _n(24, detail, 6), _n(12, detail, 4))
    skinned["Ball"] = rigid(ball, rig.index("ball"))
    # An open bowl: a dome turned upside down, its normals flipped to face the inside (up, into the cavity).
    dome = open_cap(0.3, segments=_n(32, detail, 8), rings=_n(12, detail, 3), opening=80.0)
    bowl = placed(dome, _rot3((1, 0, 0), 180.0), (0.55, 0.32, 0.0))
    bowl = flipped(bowl)
    static = {"Bowl": bowl, "Ground": grid_plane(2.4, _n(16, detail, 2), 0.0)}
    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        close = bump(u, 0.0, 0.45, 0.55, 1.0)
        locals_ = rig.locals({})
        for k in range(plate_count):
            # Gaps between the 3 cm plates shrink from 9 cm to 3 mm, then open again.
            locals_[k + 1, 3, 1] -= 0.087 * k * close
        sink = bump(u, 0.1, 0.5, 0.6, 1.0)
        locals_[rig.index("ball"), 3, 1] -= 0.37 * sink  # comes to 2 cm above the bowl's bottom (y = 0.02)
        frame_locals.append(locals_)
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static=static)


# --- Mode 5: temporal stability far from the rest pose ---------------------------------------------------------


def write_temporal_stability(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Failure mode 5: two tentacles, straight at rest, coil into spirals (one around a post) and back."""
    frames = frames or 24
    _check(frames, detail)
    links = 12
    length = 1.2
    rig = Rig()
    rig.add("root", None, (0.0, 0.0, 0.0))
    tentacles = {"TentacleA": (np.array([-0.6, 0.25, -0.25]), 1.0), "TentacleB": (np.array([-0.6, 0.25, 0.25]), -1.0)}
    skinned = {}
    for name, (base, _) in tentacles.items():
        parent = "root"
        for k in range(links):
            rig.add(f"{name}_{k}", parent, base + np.array([k * length / links, 0.0, 0.0]))
            parent = f"{name}_{k}"
        tube, s = capsule(
            base,
            base + np.array([length, 0.0, 0.0]),
            0.05,
            segments=_n(16, detail, 6),
            spacing=0.025 / detail,
            end_radius=0.02,
        )
        joints = [rig.index(f"{name}_{k}") for k in range(links)]
        centres = [(k + 0.5) * length / links for k in range(links - 1)]
        ji, jw = blend_weights(s, joints, centres, 0.04)
        skinned[name] = dict(mesh=tube, joint_indices=ji, joint_weights=jw)
    static = {
        "Post": capsule((-0.35, 0.065, 0.4), (-0.35, 0.765, 0.4), 0.065, segments=_n(20, detail, 6), spacing=0.05)[0],
        "Ground": grid_plane(2.4, _n(16, detail, 2), 0.0),
    }
    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        coil = bump(u, 0.0, 0.55, 0.7, 1.0)
        rotations = {}
        for name, (_, sign) in tentacles.items():
            for k in range(links):
                # Curl grows towards the tip: a spiral whose tip ends near the base (far from the rest grouping).
                angle = sign * coil * (18.0 + 2.2 * k)
                twist = _rot3((1, 0, 0), 6.0 * coil * np.sin(3.0 * np.pi * u + k))
                rotations[f"{name}_{k}"] = _rot3((0, 1, 0), angle) @ twist if k else _rot3((0, 1, 0), -sign * 40 * coil)
        frame_locals.append(rig.locals(rotations))
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static=static)


# --- Many separate parts: a field of crates ------------------------------------------------------------------


def write_props(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Many small separate closed parts: a field of 144 crates on a ground, six small ones moving among them.

    A set dressed with props: crates of random sizes and yaw on a 12 x 12 grid, 0.6 apart (seeded); four small
    crates slide along the lanes between the rows and two lift and tip over where lanes cross. A crate's top edges
    see the nearest crates as exact triangles and those behind them, beyond the near field, as far footprints in the
    same cells of their hemisphere, so how nested footprints combine decides their occlusion.
    """
    frames = frames or 16
    _check(frames, detail)
    rng = np.random.default_rng(20261224)
    rows = 12
    spacing = 0.6
    sub = _n(2, detail, 1)
    rig = Rig()
    rig.add("root", None, (0.0, 0.0, 0.0))
    crates = []
    for i in range(rows):
        for k in range(rows):
            width = rng.uniform(0.3, 0.42, 2)
            height = rng.uniform(0.2, 0.6)
            centre = ((i - (rows - 1) / 2) * spacing, 0.0, (k - (rows - 1) / 2) * spacing)
            crate = box((width[0], height, width[1]), (0.0, height / 2, 0.0), subdivisions=sub)
            crates.append(placed(crate, _rot3((0, 1, 0), rng.uniform(-8.0, 8.0)), centre))
    # Lanes run between the rows, at multiples of the spacing: sliders along z = -3, -1, 1, 3 spacings, lifters
    # where the lane z = 0 crosses x = -2 and 2 spacings.
    pivots = [(-(rows / 2) * spacing, 0.0, z * spacing) for z in (-3, -1, 1, 3)]
    pivots += [(x * spacing, 0.0, 0.0) for x in (-2, 2)]
    movers = []
    for m, pivot in enumerate(pivots):
        rig.add(f"crate{m}", "root", pivot)
        crate = box((0.1, 0.15, 0.1), (pivot[0], 0.075, pivot[2]), subdivisions=sub)
        movers.append(rigid(crate, m + 1))
    skinned = {"Movers": merge_skinned(*movers)}
    static = {"Crates": merge(*crates), "Ground": grid_plane(rows * spacing + 1.0, _n(16, detail, 2), 0.0)}
    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        lift = bump(u, 0.1, 0.5, 0.6, 0.9)
        tips = {f"crate{m}": _rot3((1, 0, 0), 60.0 * lift * (1.0 if m == 4 else -1.0)) for m in (4, 5)}
        locals_ = rig.locals(tips)
        for m in range(4):
            # Across the field along its lane, neighbouring lanes in opposite directions.
            locals_[m + 1, 3, 0] += rows * spacing * (u if m % 2 == 0 else 1.0 - u)
        for m in (4, 5):
            locals_[m + 1, 3, 1] += 0.4 * lift
        frame_locals.append(locals_)
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static=static)


# --- Registry --------------------------------------------------------------------------------------------------


def write_demo_scene(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """The built-in demo (:func:`warp_ao.scenes.demo.write_demo`), 24 frames unless told."""
    return write_demo(path, frames=frames or 24, detail=detail)


def _write_shells(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    from warp_ao.scenes.shells import write_shells

    return write_shells(path, frames=frames, detail=detail)


def write_crowd_scene(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Sixteen skinned figures on one ground (:func:`warp_ao.scenes.crowd.write_crowd`, figures at 0.4 of the demo's
    tessellation), 24 frames unless told: most of what a receiver sees are other figures' closed limbs far enough
    away to be drawn as groups, so their projected areas carry the error."""
    from warp_ao.scenes.crowd import write_crowd

    return write_crowd(path, characters=16, frames=frames or 24, detail=0.4 * detail)


def _write_assembly(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    from warp_ao.scenes.assembly import write_assembly

    return write_assembly(path, frames=frames, detail=detail)


Generator = Callable[..., Path]

FAILURE_SCENES: dict[str, Generator] = {
    "open_surfaces": write_open_surfaces,
    "near_contact": write_near_contact,
    "coarse_tessellation": write_coarse_tessellation,
    "pass_oscillation": write_pass_oscillation,
    "temporal_stability": write_temporal_stability,
}
"""Failure mode scenes of issue 4 (modes 1 to 5), by name."""

SCENES: dict[str, Generator] = {
    **FAILURE_SCENES,
    "shells": _write_shells,
    "demo": write_demo_scene,
    "crowd": write_crowd_scene,
    "props": write_props,
    "assembly": _write_assembly,
}
"""Every generated scene, by name: ``generator(path, *, frames=None, detail=1.0) -> Path``."""


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.failures OUT_DIR [--scenes a,b] [--frames N] [--detail 1.0]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.failures", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output folder; one <name>.usda per scene")
    parser.add_argument("--scenes", help=f"comma list of {', '.join(SCENES)} (default all)")
    parser.add_argument("--frames", type=int, help="frames per scene (default each scene's own)")
    parser.add_argument("--detail", type=float, default=1.0, help="tessellation scale (default 1.0)")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.scenes.split(",")] if args.scenes else list(SCENES)
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        parser.exit(2, f"error: unknown scene {unknown[0]!r}; choose from {', '.join(SCENES)}\n")
    try:
        for name in names:
            SCENES[name](args.out / f"{name}.usda", frames=args.frames, detail=args.detail)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

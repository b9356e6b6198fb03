"""The built-in demo: a skinned figure whose limbs bend into contact with its body, on a ground plane.

Needs no download. ``write_demo`` writes a Y-up stage (metersPerUnit 1, the figure about 1.8 units tall) with:

* ``/World`` (Xform, the default prim) holding ``/World/Ground``, a static open quad grid at ``y = 0``, and
  ``/World/Figure``, a SkelRoot (with a small rotate/translate of its own) bound to one Skeleton
  ``/World/Figure/Skel`` and its SkelAnimation ``/World/Figure/Skel/Anim``;
* six skinned meshes under ``/World/Figure/Body`` (Xform): ``Torso`` (ellipsoid, quads and pole triangles,
  weights on root/spine/chest), ``Head`` (sphere of triangles, rigidly bound with constant-interpolation
  influences through its own ``skel:joints``), ``ArmL``/``ArmR`` (closed tapered tubes, quads, 4 influences)
  and ``LegL``/``LegR`` (closed tapered tubes, triangles, 3 influences).

Every mesh's points are authored in its own space with a non-identity ``geomBindTransform`` (also authored as
the mesh's own transform, which UsdSkel ignores, so tools that do not skin show the bind pose); the limb joints
have oriented rest frames. Frame 1 is the bind pose (A-pose). The arms swing down and in while the elbows and
wrists bend, until the forearms and hands lie against the waist (hands on hips), hold, and swing back out by the
last frame; meanwhile first the left, then the right knee comes up until the thigh lies against the lower belly,
with the spine leaning forward and the head nodding. Each limb comes within a few millimetres of the torso
without passing into it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from warp_ao.scenes.primitives import animated_stage, define_mesh, export_stage, grid_plane, revolve, uv_sphere

FIGURE_PATH = "/World/Figure"
SKELETON_PATH = "/World/Figure/Skel"
ANIMATION_PATH = "/World/Figure/Skel/Anim"
GROUND_PATH = "/World/Ground"
TORSO_PATH = "/World/Figure/Body/Torso"
HEAD_PATH = "/World/Figure/Body/Head"
LIMB_PATHS = {
    "ArmL": "/World/Figure/Body/ArmL",
    "ArmR": "/World/Figure/Body/ArmR",
    "LegL": "/World/Figure/Body/LegL",
    "LegR": "/World/Figure/Body/LegR",
}

# --- Figure layout (bind pose, skeleton space; the figure faces +Z, its left is +X) -------------------------

_TORSO_CENTER = np.array([0.0, 1.24, 0.035])
_TORSO_AXES = np.array([0.17, 0.31, 0.135])  # ellipsoid semi-axes x, y, z
_HEAD_CENTER = np.array([0.0, 1.685, 0.0])
_HEAD_RADIUS = 0.115

_ARM_DOWN_DEG = 35.0  # A-pose: the arms point this far below horizontal in the bind pose
_SHOULDER = np.array([0.17, 1.43, 0.0])
_HIP = np.array([0.10, 0.90, 0.0])
# Along-bone profiles (distance from the limb's root joint, radius); joints sit at the listed distances.
_ARM_PROFILE = np.array(
    [[0.0, 0.050], [0.12, 0.046], [0.29, 0.038], [0.40, 0.036], [0.54, 0.028], [0.60, 0.033], [0.68, 0.028]]
)
_ARM_JOINTS = (0.0, 0.29, 0.54)  # shoulder, elbow, wrist
_LEG_PROFILE = np.array([[0.0, 0.058], [0.12, 0.066], [0.42, 0.050], [0.54, 0.052], [0.82, 0.036], [0.855, 0.037]])
_LEG_JOINTS = (0.0, 0.42, 0.82)  # hip, knee, ankle
# Weight blend zones (centre along the bone, half width): parent|root joint, then each interior joint.
_ARM_BLEND = ((-0.02, 0.04), (0.29, 0.06), (0.54, 0.04))
_LEG_BLEND = ((-0.03, 0.05), (0.42, 0.07), (0.82, 0.04))
_TORSO_BLEND = ((1.06, 0.07), (1.28, 0.08))  # root|spine, spine|chest, by height

# Peak pose of the left limbs: target directions of their segments in skeleton space (the right side mirrors
# X). Upper arm down, out and back, forearm and hand in and forward around the waist; thigh level, shin hanging.
# Tuned by bisection (the forearm's inward component, the thigh's elevation) to a ~3 mm gap to the torso at
# detail 1.0 with no limb surface inside it at any frame.
_ARM_TARGETS = ((0.19, -0.21, -0.06), (-0.1385, -0.10, 0.10), (-0.30, -0.10, 0.50))  # upper arm, forearm, hand
_LEG_TARGETS = ((0.0, 0.047, 0.999), (0.0, -1.0, 0.10))  # thigh, shin
_ANKLE_FLEX = 20.0  # degrees, foot pointing while the knee is up
_SPINE_BEND = 12.0  # degrees forward while a knee is up
_HEAD_NOD = 12.0  # degrees forward while a knee is up
_HEAD_BOB = 0.004  # head joint translation (neck stretch), scene units, with the nod

_JOINTS = (
    "root",
    "root/spine",
    "root/spine/chest",
    "root/spine/chest/neck",
    "root/spine/chest/neck/head",
    "root/spine/chest/shoulder_L",
    "root/spine/chest/shoulder_L/elbow_L",
    "root/spine/chest/shoulder_L/elbow_L/wrist_L",
    "root/spine/chest/shoulder_R",
    "root/spine/chest/shoulder_R/elbow_R",
    "root/spine/chest/shoulder_R/elbow_R/wrist_R",
    "root/hip_L",
    "root/hip_L/knee_L",
    "root/hip_L/knee_L/ankle_L",
    "root/hip_R",
    "root/hip_R/knee_R",
    "root/hip_R/knee_R/ankle_R",
)


def _joint(name: str) -> int:
    for i, path in enumerate(_JOINTS):
        if path.rsplit("/", 1)[-1] == name:
            return i
    raise KeyError(name)


# --- Small row-vector (USD convention) matrix helpers, float64 -----------------------------------------------


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rot3(axis, degrees: float) -> np.ndarray:
    """3x3 rotation about ``axis`` by ``degrees`` (right-hand rule) for row vectors ``p' = p @ R``."""
    x, y, z = _unit(axis)
    a = np.radians(degrees)
    c, s, t = np.cos(a), np.sin(a), 1.0 - np.cos(a)
    column = np.array(
        [
            [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
        ]
    )
    return column.T  # the row-vector matrix is the transpose of the column-vector one


def _axis_angle(r: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis and angle (degrees, in [0, 180)) of a 3x3 row-vector rotation."""
    c = r.T
    angle = np.degrees(np.arccos(np.clip((np.trace(c) - 1.0) / 2.0, -1.0, 1.0)))
    axis = np.array([c[2, 1] - c[1, 2], c[0, 2] - c[2, 0], c[1, 0] - c[0, 1]])
    if np.linalg.norm(axis) < 1e-12:
        return np.array([1.0, 0.0, 0.0]), 0.0
    return _unit(axis), float(angle)


def _rotation(axis, degrees: float) -> np.ndarray:
    """4x4 row-vector rotation about ``axis`` by ``degrees``."""
    m = np.eye(4)
    m[:3, :3] = _rot3(axis, degrees)
    return m


def _translation(v) -> np.ndarray:
    m = np.eye(4)
    m[3, :3] = v
    return m


def _quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the rotation part of a row-vector 4x4 matrix."""
    r = m[:3, :3].T  # column convention
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2.0
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


# --- Skeleton ------------------------------------------------------------------------------------------------


def _arm_direction(side: float) -> np.ndarray:
    a = np.radians(_ARM_DOWN_DEG)
    return np.array([side * np.cos(a), -np.sin(a), 0.0])


def _bind_pose() -> tuple[np.ndarray, np.ndarray]:
    """Joint world (skeleton-space) bind transforms and joint rest orientations.

    Returns:
        ``(bind, orient)``: bind transforms float64 shape [J, 4, 4] and their rotation parts shape [J, 4, 4].
        Limb joints are oriented with local +Y along the bone (toward the limb's end); trunk joints are
        axis-aligned.
    """
    count = len(_JOINTS)
    position = np.zeros((count, 3))
    orient = np.tile(np.eye(4), (count, 1, 1))
    position[_joint("root")] = (0.0, 0.96, 0.0)
    position[_joint("spine")] = (0.0, 1.12, 0.0)
    position[_joint("chest")] = (0.0, 1.32, 0.0)
    position[_joint("neck")] = (0.0, 1.53, 0.0)
    position[_joint("head")] = (0.0, 1.60, 0.0)
    for suffix, side in (("L", 1.0), ("R", -1.0)):
        d = _arm_direction(side)
        start = _SHOULDER * (side, 1.0, 1.0)
        # +Y onto the arm direction, about Z.
        arm_orient = _rotation((0.0, 0.0, 1.0), np.degrees(np.arctan2(-d[0], d[1])))
        for name, s in zip(("shoulder", "elbow", "wrist"), _ARM_JOINTS, strict=True):
            position[_joint(f"{name}_{suffix}")] = start + s * d
            orient[_joint(f"{name}_{suffix}")] = arm_orient
        # +Y onto -Y (down the leg), about Z: the leg frames have +X toward the figure's right.
        leg_orient = _rotation((0.0, 0.0, 1.0), 180.0)
        hip = _HIP * (side, 1.0, 1.0)
        for name, s in zip(("hip", "knee", "ankle"), _LEG_JOINTS, strict=True):
            position[_joint(f"{name}_{suffix}")] = hip + s * np.array([0.0, -1.0, 0.0])
            orient[_joint(f"{name}_{suffix}")] = leg_orient
    bind = orient.copy()
    bind[:, 3, :3] = position
    return bind, orient


def _parents() -> np.ndarray:
    index = {path: i for i, path in enumerate(_JOINTS)}
    return np.array([index.get(path.rsplit("/", 1)[0], -1) if "/" in path else -1 for path in _JOINTS])


def _local_from_world(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    local = world.copy()
    for j, p in enumerate(parents):
        if p >= 0:
            local[j] = world[j] @ np.linalg.inv(world[p])
    return local


# --- Animation -----------------------------------------------------------------------------------------------


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _bump(u: float, rise0: float, rise1: float, fall0: float, fall1: float) -> float:
    """0 before ``rise0``, eases to 1 at ``rise1``, holds, eases back to 0 from ``fall0`` to ``fall1``."""
    return float(_smoothstep((u - rise0) / (rise1 - rise0)) * (1.0 - _smoothstep((u - fall0) / (fall1 - fall0))))


def _envelopes(u: float) -> dict[str, float]:
    """Pose weights in [0, 1] at normalised time ``u`` in [0, 1] (0 = first frame = bind pose)."""
    return {
        "arms": _bump(u, 0.0, 0.32, 0.80, 1.0),
        "knee_L": _bump(u, 0.08, 0.30, 0.46, 0.60),
        "knee_R": _bump(u, 0.52, 0.68, 0.80, 0.94),
    }


def _frame(d: np.ndarray, h: np.ndarray) -> np.ndarray:
    return np.stack([d, h, np.cross(d, h)])


def _limb_peak(d: np.ndarray, hinge: np.ndarray, upper, lower, end=None) -> list[np.ndarray]:
    """Peak rotations of a straight three-joint limb, as rotations about the rest pose's (skeleton) axes.

    The root joint turns the limb's rest direction ``d`` onto ``upper`` and its hinge onto the normal of the
    ``upper``/``lower`` plane; the middle joint bends about the hinge (a positive angle bends it the natural way)
    until the lower segment points along ``lower``; the end joint swings the last segment onto ``end``.

    Returns:
        Three 3x3 row-vector rotations (root, middle, end joint), each about axes of the rest pose.
    """
    upper, lower = _unit(upper), _unit(lower)
    normal = _unit(np.cross(upper, lower))
    root = _frame(d, hinge).T @ _frame(upper, normal)
    middle = _rot3(hinge, np.degrees(np.arccos(np.clip(upper @ lower, -1.0, 1.0))))
    last = np.eye(3)
    if end is not None:
        end = _unit(end)
        carried = middle @ root  # rest-pose directions -> peak directions, for the end joint's parent chain
        swing_axis = _unit(np.cross(lower, end)) @ carried.T
        last = _rot3(swing_axis, np.degrees(np.arccos(np.clip(lower @ end, -1.0, 1.0))))
    return [root, middle, last]


def _pose_rotations(u: float, orient: np.ndarray) -> np.ndarray:
    """Per-joint rotations, in each joint's own rest frame, at normalised time ``u``; float64 shape [J, 4, 4].

    Each joint turns about a fixed axis by its peak angle times its envelope, so frame 1 is the bind pose.
    """
    env = _envelopes(u)
    forward = np.array([0.0, 0.0, 1.0])
    mirror = np.array([-1.0, 1.0, 1.0])
    peak: dict[str, tuple[np.ndarray, float]] = {}  # joint -> (rotation about rest-pose axes, envelope)
    for suffix, side in (("L", 1.0), ("R", -1.0)):
        flip = np.ones(3) if side > 0 else mirror
        d = _arm_direction(side)
        arm = _limb_peak(d, _unit(np.cross(d, forward)), *(np.asarray(t) * flip for t in _ARM_TARGETS))
        for name, r in zip(("shoulder", "elbow", "wrist"), arm, strict=True):
            peak[f"{name}_{suffix}"] = (r, env["arms"])
        d = np.array([0.0, -1.0, 0.0])
        hinge = _unit(np.cross(forward, d))  # a knee bends the shin backwards
        leg = _limb_peak(d, hinge, *(np.asarray(t) * flip for t in _LEG_TARGETS))
        leg[2] = _rot3(hinge, -_ANKLE_FLEX)
        for name, r in zip(("hip", "knee", "ankle"), leg, strict=True):
            peak[f"{name}_{suffix}"] = (r, env[f"knee_{suffix}"])
    lean = max(env["knee_L"], env["knee_R"])
    peak["spine"] = (_rot3((1.0, 0.0, 0.0), _SPINE_BEND), lean)
    peak["head"] = (_rot3((1.0, 0.0, 0.0), _HEAD_NOD), lean)

    delta = np.tile(np.eye(4), (len(_JOINTS), 1, 1))
    for name, (r, weight) in peak.items():
        j = _joint(name)
        axis, angle = _axis_angle(r)
        o = orient[j][:3, :3]
        # A rotation about a rest-pose axis, seen in the joint's own frame: O R O^T.
        delta[j][:3, :3] = o @ _rot3(axis, angle * weight) @ o.T
    return delta


def _animation(frames: int, bind: np.ndarray, orient: np.ndarray, parents: np.ndarray):
    """Joint-local translations, rotations (w, x, y, z) and scales per frame, and the local transforms.

    Returns:
        ``(translations [F, J, 3], rotations [F, J, 4], scales [J, 3], locals [F, J, 4, 4])``, float64.
    """
    rest_local = _local_from_world(bind, parents)
    count = len(_JOINTS)
    translations = np.zeros((frames, count, 3))
    rotations = np.zeros((frames, count, 4))
    locals_ = np.zeros((frames, count, 4, 4))
    head = _joint("head")
    for f in range(frames):
        u = f / (frames - 1)
        delta = _pose_rotations(u, orient)
        env = _envelopes(u)
        for j in range(count):
            m = delta[j] @ rest_local[j]  # rotate in the joint's frame, then its rest local transform
            if j == head:
                m[3, 1] += _HEAD_BOB * max(env["knee_L"], env["knee_R"])
            locals_[f, j] = m
            translations[f, j] = m[3, :3]
            rotations[f, j] = _quat_from_matrix(m)
    return translations, rotations, np.ones((count, 3)), locals_


# --- Meshes and weights ----------------------------------------------------------------------------------------


def _partition_weights(coord: np.ndarray, blends) -> np.ndarray:
    """Smooth partition of unity along one coordinate: weight per zone, float64 shape [P, len(blends) + 1].

    Zone 0 lies below the first blend centre, zone k between blend centres k-1 and k; each crossing eases
    over ``centre +- half_width``.
    """
    steps = [np.ones_like(coord)]
    for centre, half in blends:
        steps.append(_smoothstep((coord - centre + half) / (2.0 * half)))
    steps.append(np.zeros_like(coord))
    steps = np.stack(steps, axis=1)
    return steps[:, :-1] - steps[:, 1:]


def _top_influences(weights: np.ndarray, joints: list[int], element_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep each point's ``element_size`` strongest influences, renormalised.

    Args:
        weights: Dense weights per point and candidate joint, shape [P, C].
        joints: Skeleton joint index per candidate, length C.
        element_size: Influences kept per point.

    Returns:
        ``(joint_indices int32 [P * element_size], joint_weights float32 [P * element_size])``.
    """
    order = np.argsort(-weights, axis=1, kind="stable")[:, :element_size]
    kept = np.take_along_axis(weights, order, axis=1)
    kept /= kept.sum(axis=1, keepdims=True)
    indices = np.asarray(joints)[order]
    return indices.astype(np.int32).ravel(), kept.astype(np.float32).ravel()


def _tube(profile: np.ndarray, segments: int, spacing: float, cap_rings: int):
    """Closed tapered tube along +Y from 0 to the profile's end, hemispherical caps at both ends.

    Returns:
        ``(points, counts, indices, along)``: mesh arrays and each point's coordinate along the bone.
    """
    length = profile[-1, 0]
    body = np.linspace(0.0, length, max(2, int(round(length / spacing)) + 1))
    r_start, r_end = profile[0, 1], profile[-1, 1]
    phi = 0.5 * np.pi * np.arange(1, cap_rings) / cap_rings
    start_s, start_r = -r_start * np.cos(phi), r_start * np.sin(phi)
    end_s, end_r = length + r_end * np.sin(phi[::-1])[::-1], r_end * np.cos(phi)
    axial = np.concatenate([start_s, body, end_s])
    radial = np.concatenate([start_r, np.interp(body, profile[:, 0], profile[:, 1]), end_r])
    points, counts, indices = revolve(axial, radial, segments, bottom=-r_start, top=length + r_end)
    return points, counts, indices, points[:, 1].astype(np.float64)


def _split_quads(counts: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from warp_ao.scene import triangulate

    tris = triangulate(counts, indices)
    return np.full(len(tris), 3, dtype=np.int32), tris.ravel()


def _figure_meshes(detail: float, bind: np.ndarray) -> dict:
    """Mesh arrays, skin influences and geomBindTransform of every figure mesh, keyed by prim path."""
    meshes = {}
    segments = max(8, int(round(24 * detail)))
    spacing = 0.028 / detail
    cap_rings = max(2, int(round(4 * detail)))

    # Torso: ellipsoid authored about its centre; root/spine/chest weights by height (2 influences).
    torso_rings = max(6, int(round(30 * detail)))
    theta = np.pi * np.arange(1, torso_rings) / torso_rings
    a, b, c = _TORSO_AXES
    points, counts, indices = revolve(
        -b * np.cos(theta), np.sin(theta), max(8, int(round(40 * detail))), bottom=-b, top=b, scale_x=a, scale_z=c
    )
    height = points[:, 1].astype(np.float64) + _TORSO_CENTER[1]
    dense = _partition_weights(height, _TORSO_BLEND)
    ji, jw = _top_influences(dense, [_joint("root"), _joint("spine"), _joint("chest")], 2)
    meshes[TORSO_PATH] = dict(
        points=points,
        counts=counts,
        indices=indices,
        joint_indices=ji,
        joint_weights=jw,
        element_size=2,
        constant=False,
        geom_bind=_translation(_TORSO_CENTER),
    )

    # Head: sphere of triangles about its centre, rigid on the head joint (constant influence, local joints).
    points, counts, indices = uv_sphere(_HEAD_RADIUS, (0.0, 0.0, 0.0), segments, max(6, int(round(16 * detail))))
    counts, indices = _split_quads(counts, indices)
    meshes[HEAD_PATH] = dict(
        points=points,
        counts=counts,
        indices=indices,
        joint_indices=np.array([0], dtype=np.int32),
        joint_weights=np.array([1.0], dtype=np.float32),
        element_size=1,
        constant=True,
        geom_bind=_translation(_HEAD_CENTER),
        local_joints=[_JOINTS[_joint("head")]],
    )

    # Limbs: tubes along +Y of the root joint's frame (= the mesh space), so geomBindTransform is that joint's.
    for suffix in ("L", "R"):
        points, counts, indices, along = _tube(_ARM_PROFILE, segments, spacing, cap_rings)
        dense = _partition_weights(along, _ARM_BLEND)
        joints = [_joint("chest"), _joint(f"shoulder_{suffix}"), _joint(f"elbow_{suffix}"), _joint(f"wrist_{suffix}")]
        ji, jw = _top_influences(dense, joints, 4)
        meshes[LIMB_PATHS[f"Arm{suffix}"]] = dict(
            points=points,
            counts=counts,
            indices=indices,
            joint_indices=ji,
            joint_weights=jw,
            element_size=4,
            constant=False,
            geom_bind=bind[_joint(f"shoulder_{suffix}")],
        )
        points, counts, indices, along = _tube(_LEG_PROFILE, segments, spacing, cap_rings)
        counts, indices = _split_quads(counts, indices)
        dense = _partition_weights(along, _LEG_BLEND)
        joints = [_joint("root"), _joint(f"hip_{suffix}"), _joint(f"knee_{suffix}"), _joint(f"ankle_{suffix}")]
        ji, jw = _top_influences(dense, joints, 3)
        meshes[LIMB_PATHS[f"Leg{suffix}"]] = dict(
            points=points,
            counts=counts,
            indices=indices,
            joint_indices=ji,
            joint_weights=jw,
            element_size=3,
            constant=False,
            geom_bind=bind[_joint(f"hip_{suffix}")],
        )
    return meshes


# --- Stage -----------------------------------------------------------------------------------------------------


def _matrix(m: np.ndarray):
    from pxr import Gf

    return Gf.Matrix4d(*np.asarray(m, dtype=np.float64).ravel().tolist())


def write_demo(path: str | Path, *, frames: int = 48, detail: float = 1.0, fps: float = 24.0) -> Path:
    """Write the demo stage (see the module docstring) to ``path``; .usda, .usdc or .usd by the extension.

    Args:
        path: Output file; parent folders are created.
        frames: Number of frames (time codes 1..frames), >= 2. The contacts need about 24 or more to be sampled
            near their peaks.
        detail: Tessellation scale, > 0. The vertex count grows about as ``detail ** 2``: 1.0 gives 5133 vertices
            in all, 2.5 gives 32433 and 2.6 gives 34731.
        fps: ``timeCodesPerSecond`` (and ``framesPerSecond``).

    Returns:
        The written path.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    if frames < 2:
        raise ValueError(f"frames must be >= 2 (got {frames})")
    if not detail > 0:
        raise ValueError(f"detail must be > 0 (got {detail})")
    if not fps > 0:
        raise ValueError(f"fps must be > 0 (got {fps})")

    bind, orient = _bind_pose()
    parents = _parents()
    rest_local = _local_from_world(bind, parents)
    translations, rotations, scales, _ = _animation(frames, bind, orient, parents)

    stage, world = animated_stage(frames, fps)

    ground_size = 4.0
    define_mesh(stage, GROUND_PATH, *grid_plane(ground_size, max(2, int(round(16 * detail))), 0.0))

    root = UsdSkel.Root.Define(stage, FIGURE_PATH)
    root.AddTranslateOp().Set(Gf.Vec3d(0.1, 0.0, -0.05))
    root.AddRotateYOp().Set(20.0)
    root_binding = UsdSkel.BindingAPI.Apply(root.GetPrim())
    root_binding.CreateSkeletonRel().SetTargets([Sdf.Path(SKELETON_PATH)])

    skel = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
    skel.CreateJointsAttr(Vt.TokenArray(list(_JOINTS)))
    skel.CreateJointNamesAttr(Vt.TokenArray([p.rsplit("/", 1)[-1] for p in _JOINTS]))
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_matrix(m) for m in bind]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_matrix(m) for m in rest_local]))
    skel_binding = UsdSkel.BindingAPI.Apply(skel.GetPrim())
    skel_binding.CreateAnimationSourceRel().SetTargets([Sdf.Path(ANIMATION_PATH)])

    anim = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
    anim.CreateJointsAttr(Vt.TokenArray(list(_JOINTS)))
    trans_attr = anim.CreateTranslationsAttr()
    rot_attr = anim.CreateRotationsAttr()
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(*s) for s in scales]))
    for f in range(frames):
        time = Usd.TimeCode(f + 1)
        trans_attr.Set(Vt.Vec3fArray.FromNumpy(translations[f].astype(np.float32)), time)
        rot_attr.Set(Vt.QuatfArray([Gf.Quatf(*q) for q in rotations[f].tolist()]), time)

    UsdGeom.Xform.Define(stage, "/World/Figure/Body")
    for prim_path, m in _figure_meshes(detail, bind).items():
        mesh = define_mesh(stage, prim_path, m["points"], m["counts"], m["indices"])
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateJointIndicesPrimvar(m["constant"], m["element_size"]).Set(
            Vt.IntArray.FromNumpy(m["joint_indices"])
        )
        binding.CreateJointWeightsPrimvar(m["constant"], m["element_size"]).Set(
            Vt.FloatArray.FromNumpy(m["joint_weights"])
        )
        binding.CreateGeomBindTransformAttr(_matrix(m["geom_bind"]))
        # UsdSkel ignores a skinned prim's own transform; authoring the bind-time one as well (as exporters do)
        # places the unskinned mesh correctly in tools that do not skin.
        mesh.AddTransformOp().Set(_matrix(m["geom_bind"]))
        if "local_joints" in m:
            binding.CreateJointsAttr(Vt.TokenArray(m["local_joints"]))
    return export_stage(stage, path)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.demo OUT.usda [--frames 48] [--detail 1.0] [--fps 24]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.demo", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output stage (.usda, .usdc or .usd)")
    parser.add_argument("--frames", type=int, default=48, help="frames, time codes 1..N (default 48)")
    parser.add_argument("--detail", type=float, default=1.0, help="tessellation scale (1.0: ~5.1k vertices, 2.6: ~35k)")
    parser.add_argument("--fps", type=float, default=24.0, help="time codes per second (default 24)")
    args = parser.parse_args(argv)
    try:
        write_demo(args.out, frames=args.frames, detail=args.detail, fps=args.fps)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""A mechanical assembly of many small parts, like a CAD-exported robot (issue 33).

:func:`write_assembly` builds a standing figure of thirteen limb segments on a static, bolted base. Each segment
carries the parts a machine drawing would: side plates (thin closed boxes whose rims are single long, thin quads, as
a CAD export triangulates them), open cover sheets, open brackets, hex bolts whose shanks pass through the plates
(interpenetrating), open washers under their heads, a closed motor buried inside a closed housing, thin open cables
with long segments, and an open hose. Plates, bolts, washers, brackets and housings are rigid (weight 1 to the
segment's joint); hoses and cables are skinned across the joints they cross. At ``detail = 1``: about 35k vertices
in about 60 meshes and about 500 shells, two-thirds of them open; ``detail`` scales the tessellation and the number
of bolts, cables and brackets per segment (``detail = 0.3`` is a few thousand vertices, for tests).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warp_ao.scenes.demo import _rot3
from warp_ao.scenes.failures import (
    MeshArrays,
    Rig,
    _check,
    _n,
    along,
    blend_weights,
    bump,
    merge,
    merge_skinned,
    open_tube,
    placed,
    rigid,
    write_skinned_stage,
)
from warp_ao.scenes.primitives import box, grid_plane, revolve

SEGMENTS = (
    # name, joint, start, end (bind pose, metres), half-width of the segment's frame
    ("Pelvis", "pelvis", (0.0, 0.9, 0.0), (0.0, 1.12, 0.0), 0.16),
    ("Torso", "spine", (0.0, 1.12, 0.0), (0.0, 1.42, 0.0), 0.18),
    ("Head", "neck", (0.0, 1.48, 0.0), (0.0, 1.72, 0.0), 0.1),
    ("UpperArmL", "shoulderL", (0.27, 1.42, 0.0), (0.27, 1.14, 0.0), 0.06),
    ("ForearmL", "elbowL", (0.27, 1.12, 0.0), (0.27, 0.88, 0.0), 0.05),
    ("UpperArmR", "shoulderR", (-0.27, 1.42, 0.0), (-0.27, 1.14, 0.0), 0.06),
    ("ForearmR", "elbowR", (-0.27, 1.12, 0.0), (-0.27, 0.88, 0.0), 0.05),
    ("ThighL", "hipL", (0.11, 0.88, 0.0), (0.11, 0.5, 0.0), 0.07),
    ("ShinL", "kneeL", (0.11, 0.48, 0.0), (0.11, 0.1, 0.0), 0.06),
    ("FootL", "ankleL", (0.11, 0.09, 0.04), (0.11, 0.03, 0.16), 0.05),
    ("ThighR", "hipR", (-0.11, 0.88, 0.0), (-0.11, 0.5, 0.0), 0.07),
    ("ShinR", "kneeR", (-0.11, 0.48, 0.0), (-0.11, 0.1, 0.0), 0.06),
    ("FootR", "ankleR", (-0.11, 0.09, 0.04), (-0.11, 0.03, 0.16), 0.05),
)
"""The figure's segments: mesh name prefix, joint, bone from start to end, frame half-width."""


def _rig() -> Rig:
    rig = Rig()
    rig.add("root", None, (0.0, 0.0, 0.0))
    rig.add("pelvis", "root", (0.0, 0.9, 0.0))
    rig.add("spine", "pelvis", (0.0, 1.12, 0.0))
    rig.add("neck", "spine", (0.0, 1.45, 0.0))
    for side, x in (("L", 0.27), ("R", -0.27)):
        rig.add(f"shoulder{side}", "spine", (x, 1.42, 0.0))
        rig.add(f"elbow{side}", f"shoulder{side}", (x, 1.13, 0.0))
    for side, x in (("L", 0.11), ("R", -0.11)):
        rig.add(f"hip{side}", "pelvis", (x, 0.88, 0.0))
        rig.add(f"knee{side}", f"hip{side}", (x, 0.49, 0.0))
        rig.add(f"ankle{side}", f"knee{side}", (x, 0.09, 0.0))
    return rig


def _compact(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, keep: np.ndarray) -> MeshArrays:
    """The faces ``keep`` of a mesh, with the points they use."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    corners = np.concatenate([indices[s : s + n] for s, n, k in zip(starts, counts, keep, strict=True) if k])
    used = np.zeros(len(points), dtype=bool)
    used[corners] = True
    remap = np.cumsum(used) - 1
    return points[used], counts[keep], remap[corners].astype(np.int32)


def open_box(size, center, subdivisions, *, missing: int = 1) -> MeshArrays:
    """A box with its face of +axis ``missing`` removed (an open bracket or tray)."""
    points, counts, indices = box(size, center, subdivisions)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    centroids = np.array([points[indices[s : s + n]].mean(axis=0) for s, n in zip(starts, counts, strict=True)])
    top = np.asarray(center)[missing] + 0.5 * np.broadcast_to(np.asarray(size, dtype=np.float64), (3,))[missing]
    keep = np.abs(centroids[:, missing] - top) > 1e-6
    return _compact(points, counts, indices, keep)


def hex_bolt(length: float, head: float) -> MeshArrays:
    """A closed bolt along -Y from the origin (head above, 0 to ``head / 2``): hexagonal head, round shank."""
    shank = 0.35 * head
    axial = np.array([-length + 0.1 * shank, -0.6 * length, 0.0, 0.05 * head, 0.45 * head])
    radial = np.array([shank, shank, shank, head, head])
    return revolve(axial, radial, 6, bottom=-length, top=0.5 * head)


def washer(inner: float, outer: float, segments: int) -> MeshArrays:
    """An open flat annulus in the XZ plane, normal +Y."""
    phi = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(phi), np.zeros(segments), np.sin(phi)], axis=1)
    points = np.concatenate([ring * inner, ring * outer]).astype(np.float32)
    j = np.arange(segments)
    jn = (j + 1) % segments
    quads = np.stack([j, jn, segments + jn, segments + j], axis=1)
    return points, np.full(segments, 4, np.int32), quads.ravel().astype(np.int32)


def sheet(width: float, length: float, nx: int, nz: int) -> MeshArrays:
    """An open rectangular sheet in the XZ plane about the origin, normal +Y."""
    return grid_plane((width, length), (nx, nz), 0.0)


def _frame_of(start, end) -> tuple[np.ndarray, np.ndarray]:
    """Rotation taking +Y along the bone and the bone's midpoint."""
    return along(start, end), 0.5 * (np.asarray(start, dtype=np.float64) + np.asarray(end, dtype=np.float64))


def _segment_parts(name, start, end, half, joint: int, detail: float, rng) -> dict[str, dict]:
    """The rigid parts of one segment, one mesh per kind, in the bind pose."""
    rotation, mid = _frame_of(start, end)
    length = float(np.linalg.norm(np.asarray(end) - np.asarray(start)))
    thick = 0.008
    # One quad along the whole plate, in strips across it, as a CAD export triangulates a flat face: long, thin.
    subdivisions = (1, 1, _n(20, detail, 2))
    plates, covers, bolts, washers, brackets, rods = [], [], [], [], [], []
    for side in (-1.0, 1.0):
        # Side plates: thin closed boxes left and right of the bone (in its frame, x across, y along, z depth).
        plate = box((thick, length * 0.95, 1.6 * half), (side * half, 0.0, 0.0), subdivisions)
        plates.append(plate)
        # Open cover sheets front and back, overlapping the plates' edges.
        cover = placed(sheet(2.0 * half, length * 0.9, _n(14, detail, 1), _n(24, detail, 2)), _rot3((1, 0, 0), 90.0))
        cover = placed(cover, _rot3((0, 1, 0), 0.0 if side > 0 else 180.0), (0.0, 0.0, side * 0.85 * half))
        covers.append(cover)
    bolt_count = _n(4, detail, 1)
    for k in range(bolt_count):
        for side in (-1.0, 1.0):
            # Bolts through the plates (shank inside the plate and the frame), head outside, a washer under it.
            y = length * (-0.42 + 0.84 * (k + 0.5) / bolt_count)
            z = 0.55 * half * (1.0 if k % 2 else -1.0)
            spin = _rot3((0, 1, 0), rng.uniform(0.0, 60.0))
            outward = _rot3((0, 0, 1), -90.0 * side)  # +Y of the bolt along +-x
            at = (side * (half + 0.5 * thick + 0.0015), y, z)
            bolts.append(placed(placed(hex_bolt(0.03, 0.014), spin @ outward), None, at))
            # A washer under the head and one where the shank leaves the plate on the inside (the shank through it).
            for depth in (half + 0.5 * thick + 0.001, half - 0.5 * thick - 0.001):
                ring = washer(0.005, 0.011, _n(12, detail, 6))
                washers.append(placed(ring, outward, (side * depth, y, z)))
    for k in range(_n(2, detail, 1)):
        # Tie rods along the segment: four-sided open tubes of one segment (long, thin triangles).
        rod_z = 0.3 * half * (1.0 if k % 2 else -1.0)
        rods.append(open_tube((0.0, -0.45 * length, rod_z), (0.0, 0.45 * length, rod_z), 0.004, segments=4, rings=1))
    for k in range(_n(3, detail, 1)):
        # Open brackets (trays) standing off the front cover.
        y = length * (-0.3 + 0.6 * k / max(1, _n(3, detail, 1) - 1)) if _n(3, detail, 1) > 1 else 0.0
        brackets.append(
            open_box((0.6 * half, 0.04, 0.03), (0.0, y, 0.85 * half + 0.016), (_n(3, detail, 1), 1, 1), missing=2)
        )
    # A closed motor buried in a closed housing at the segment's middle.
    housing = box((1.4 * half, 0.35 * length, 1.2 * half), (0.0, 0.0, 0.0), (_n(6, detail, 1), _n(5, detail, 1), 3))
    axial = np.linspace(-0.12 * length, 0.12 * length, _n(5, detail, 2))
    motor = revolve(
        axial, np.full(len(axial), 0.45 * half), _n(20, detail, 6), bottom=-0.14 * length, top=0.14 * length
    )
    parts = {
        "Frame": merge(*plates, housing, motor),
        "Covers": merge(*covers, *brackets, *rods),
        "Fasteners": merge(*bolts, *washers),
    }
    out = {}
    for kind, mesh in parts.items():
        out[f"{name}{kind}"] = rigid(placed(mesh, rotation, mid), joint)
    return out


def _strand(path: np.ndarray, radius: float, segments: int, rings: int) -> tuple[MeshArrays, np.ndarray]:
    """An open tube along a polyline (``path`` [K, 3]); also each point's arc length from the start."""
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.linspace(0.0, lengths[-1], rings + 1)
    centres = np.stack([np.interp(s, lengths, path[:, k]) for k in range(3)], axis=1)
    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0])
    phi = 2.0 * np.pi * np.arange(segments) / segments
    points = []
    for c, t in zip(centres, tangents, strict=True):
        u = np.cross(t, ref)
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(t, np.array([1.0, 0.0, 0.0]))
        u /= np.linalg.norm(u)
        w = np.cross(t, u)
        points.append(c + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w))
    points = np.concatenate(points).astype(np.float32)
    j = np.arange(segments)
    jn = (j + 1) % segments
    row = np.arange(rings)[:, None] * segments
    quads = np.stack([row + j, row + jn, row + segments + jn, row + segments + j], axis=-1).reshape(-1, 4)
    return (points, np.full(len(quads), 4, np.int32), quads.ravel().astype(np.int32)), np.repeat(s, segments)


def _crossing(rig: Rig, parts: list[tuple[str, str, str, np.ndarray, float, float]], detail: float, rng):
    """Skinned hoses and cables that cross a joint, weighted from the first joint to the second along their length."""
    out = {}
    for name, first, second, path, radius, cables in parts:
        hose, s = _strand(path, radius, _n(16, detail, 4), _n(50, detail, 4))
        centre = 0.5 * s.max()
        ji, jw = blend_weights(s, [rig.index(first), rig.index(second)], (centre,), 0.2 * s.max())
        pieces = [dict(mesh=hose, joint_indices=ji, joint_weights=jw)]
        strands = []
        for k in range(_n(cables, detail, 1)):
            # Thin cables beside the hose, four sides and long segments: long, thin triangles.
            offset = rng.normal(0.0, 1.0, 3)
            offset *= (2.2 * radius + 0.004 * k) / np.linalg.norm(offset)
            cable, cs = _strand(path + offset, 0.004, 4, _n(2, detail, 1))
            cji, cjw = blend_weights(cs, [rig.index(first), rig.index(second)], (0.5 * cs.max(),), 0.2 * cs.max())
            strands.append(dict(mesh=cable, joint_indices=cji, joint_weights=cjw))
        out[f"{name}Hose"] = merge_skinned(*pieces)
        out[f"{name}Cables"] = merge_skinned(*strands)
    return out


def _base(detail: float, rng) -> dict[str, MeshArrays]:
    """The static set: an open floor, a closed pedestal with a bolted open top plate, and a rack of open rails."""
    floor = grid_plane(3.0, _n(64, detail, 2), 0.0)
    pedestal = box((0.6, 0.02, 0.5), (0.0, 0.01, 0.02), (_n(6, detail, 1), 1, _n(5, detail, 1)))
    bolts, washers = [], []
    for x in np.linspace(-0.26, 0.26, _n(6, detail, 2)):
        for z in (-0.2, 0.24):
            bolts.append(placed(hex_bolt(0.025, 0.016), _rot3((0, 1, 0), rng.uniform(0, 60)), (x, 0.021, z)))
            washers.append(placed(washer(0.006, 0.013, _n(12, detail, 6)), None, (x, 0.0205, z)))
    rails = []
    for k in range(_n(6, detail, 2)):
        x = -0.9 + 0.12 * k
        rails.append(open_box((0.04, 1.2, 0.04), (x, 0.6, -0.5), (1, _n(6, detail, 1), 1), missing=2))
    return {
        "Floor": floor,
        "Pedestal": pedestal,
        "PedestalBolts": merge(*bolts),
        "PedestalWashers": merge(*washers),
        "Rack": merge(*rails),
    }


def write_assembly(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """The assembly: a bolted mechanical figure of many small open and closed parts on a static base.

    Over its frames the figure turns its torso and head, swings both arms and bends an elbow and a knee, so rigid
    parts move past each other while the hoses and cables across the joints bend; the base stays still.
    """
    frames = frames or 12
    _check(frames, detail)
    rng = np.random.default_rng(20261225)
    rig = _rig()
    skinned: dict[str, dict] = {}
    for name, joint, start, end, half in SEGMENTS:
        skinned.update(_segment_parts(name, start, end, half, rig.index(joint), detail, rng))
    y = np.linspace(0.0, 1.0, 9)[:, None]
    crossings = []
    for side, x in (("L", 1.0), ("R", -1.0)):
        shoulder = np.array([0.12 * x, 1.36, 0.12]) + y * np.array([0.15 * x, -0.05, -0.05])
        shoulder = np.concatenate([shoulder, shoulder[-1] + y[1:] * np.array([0.0, -0.2, 0.0])])
        crossings.append((f"Shoulder{side}", "spine", f"shoulder{side}", shoulder, 0.014, 6))
        elbow = np.array([0.27 * x + 0.0, 1.25, 0.07]) + y * np.array([0.0, -0.25, 0.0])
        crossings.append((f"Elbow{side}", f"shoulder{side}", f"elbow{side}", elbow, 0.01, 4))
        knee = np.array([0.11 * x, 0.7, 0.09]) + y * np.array([0.0, -0.4, 0.0])
        crossings.append((f"Knee{side}", f"hip{side}", f"knee{side}", knee, 0.012, 4))
    neck = np.array([0.0, 1.3, -0.08]) + y * np.array([0.0, 0.3, 0.0])
    crossings.append(("Neck", "spine", "neck", neck, 0.016, 6))
    skinned.update(_crossing(rig, crossings, detail, rng))
    static = _base(detail, rng)

    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        wave = np.sin(2.0 * np.pi * u)
        lift = bump(u, 0.1, 0.5, 0.6, 0.95)
        rotations = {
            "spine": _rot3((0, 1, 0), 25.0 * wave),
            "neck": _rot3((0, 1, 0), -30.0 * wave) @ _rot3((1, 0, 0), 10.0 * lift),
            "shoulderL": _rot3((1, 0, 0), -70.0 * lift) @ _rot3((0, 0, 1), 10.0 * lift),
            "elbowL": _rot3((1, 0, 0), -100.0 * lift),
            "shoulderR": _rot3((1, 0, 0), 30.0 * wave),
            "elbowR": _rot3((1, 0, 0), -30.0 * lift),
            "hipL": _rot3((1, 0, 0), -35.0 * lift),
            "kneeL": _rot3((1, 0, 0), 60.0 * lift),
        }
        frame_locals.append(rig.locals(rotations))
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static=static)

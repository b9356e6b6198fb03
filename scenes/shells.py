"""A generated robot of many interpenetrating shells (issue 8): open, flipped and nested parts, skinned, walking.

``write_shells`` writes a Y-up stage (metersPerUnit 1, about 1.7 units tall) with one ``UsdSkel.Root`` at
``/World/Figure`` (13 joints) standing on an open ground grid ``/World/Ground``. The figure is built from
separate shells the way game and CAD assets are: each is a closed or open surface of its own, several shells
share one mesh prim, and they overlap instead of joining:

* closed, outward: pelvis, torso core, neck, head, thighs, shins, feet, forearms, elbow and knee bolts, chest bolts;
* open: chest plate (a curved sheet), visor (a partial cylinder), shoulder pads and knee caps (domes), a hose
  (an uncapped tube skinned across two joints);
* flipped (inward-facing windings): the back plate and the right upper arm; the left upper arm mesh also holds a
  flipped inner sleeve, so that mesh's orientation is mixed;
* nested inside other closed shells (buried): a reactor core inside the torso, a brain box inside the head, a
  piston inside each shin;
* interpenetrating: bolts through the elbows and knees and through the chest plate, the neck into head and torso,
  the thighs into the pelvis.

Every shell is bound rigidly to one joint except the hose (two joints). The animation is a walk cycle: hips and
knees swing, the arms swing opposite with the elbows bending to about 100 degrees, the torso twists and the head
turns. :data:`SHELL_COUNT` is the number of connected shells.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from warp_ao.scenes.demo import _rot3
from warp_ao.scenes.failures import (
    Rig,
    blend_weights,
    bump,
    capsule,
    flipped,
    merge,
    open_cap,
    open_tube,
    placed,
    rigid,
    write_skinned_stage,
)
from warp_ao.scenes.primitives import box, grid_plane, uv_sphere

SHELL_COUNT = 35
"""Connected shells of the figure (the ground not counted)."""

FLIPPED_MESHES = ("BackPlate", "UpperArmR")
"""Meshes whose every shell winds inward."""

NESTED_MESHES = ("Reactor", "Brain", "PistonL", "PistonR")
"""Meshes that lie wholly inside another closed shell."""


def _n(value: float, detail: float, least: int = 3) -> int:
    return max(least, int(round(value * detail)))


def write_shells(path: str | Path, *, frames: int | None = None, detail: float = 1.0) -> Path:
    """Write the shells robot (see the module docstring).

    Args:
        path: Output file (.usda, .usdc or .usd).
        frames: Frames (time codes 1..frames), default 24, >= 2.
        detail: Tessellation scale, > 0 (about 4.6k vertices at 1.0).

    Returns:
        The written path.
    """
    frames = frames or 24
    if frames < 2:
        raise ValueError(f"frames must be >= 2 (got {frames})")
    if not detail > 0:
        raise ValueError(f"detail must be > 0 (got {detail})")
    rig = Rig()
    rig.add("pelvis", None, (0.0, 0.95, 0.0))
    rig.add("spine", "pelvis", (0.0, 1.05, 0.0))
    rig.add("chest", "spine", (0.0, 1.25, 0.0))
    rig.add("head", "chest", (0.0, 1.5, 0.0))
    for side, x in (("L", 1.0), ("R", -1.0)):
        rig.add(f"shoulder_{side}", "chest", (0.25 * x, 1.42, 0.0))
        rig.add(f"elbow_{side}", f"shoulder_{side}", (0.27 * x, 1.14, 0.0))
        rig.add(f"hip_{side}", "pelvis", (0.1 * x, 0.9, 0.0))
        rig.add(f"knee_{side}", f"hip_{side}", (0.1 * x, 0.5, 0.0))
    j = rig.index
    seg, sub = _n(16, detail, 6), _n(4, detail, 1)
    spacing = 0.05 / detail
    skinned: dict[str, dict] = {}

    def rigid_mesh(name: str, mesh, joint: str) -> None:
        skinned[name] = rigid(mesh, j(joint))

    rigid_mesh("Pelvis", box((0.3, 0.16, 0.2), (0.0, 0.93, 0.0), subdivisions=(sub * 2, sub, sub)), "pelvis")
    rigid_mesh("TorsoCore", box((0.36, 0.42, 0.22), (0.0, 1.24, 0.0), subdivisions=(sub * 2, sub * 2, sub)), "chest")
    rigid_mesh("Reactor", uv_sphere(0.06, (0.0, 1.25, 0.02), _n(12, detail, 6), _n(6, detail, 3)), "chest")
    chest = _curved_plate(0.34, 0.3, 0.16, _n(12, detail, 3), _n(10, detail, 3))
    chest = placed(chest, None, (0.0, 1.28, 0.125))
    rigid_mesh("ChestPlate", chest, "chest")
    bolts = [
        uv_sphere(0.018, (x, y, 0.14), _n(8, detail, 5), _n(4, detail, 3)) for x in (-0.1, 0.1) for y in (1.18, 1.38)
    ]
    rigid_mesh("ChestBolts", merge(*bolts), "chest")
    rigid_mesh(
        "BackPlate", flipped(box((0.32, 0.34, 0.04), (0.0, 1.27, -0.12), subdivisions=(sub * 2, sub * 2, 1))), "chest"
    )
    neck, _ = capsule((0.0, 1.4, 0.0), (0.0, 1.56, 0.0), 0.05, segments=seg, spacing=spacing, cap_rings=2)
    rigid_mesh("Neck", neck, "head")
    rigid_mesh("Head", uv_sphere(0.12, (0.0, 1.62, 0.0), _n(20, detail, 6), _n(12, detail, 4)), "head")
    rigid_mesh("Brain", box(0.1, (0.0, 1.63, -0.01), subdivisions=sub), "head")
    visor = open_tube((0.0, 1.6, 0.0), (0.0, 1.68, 0.0), 0.125, segments=_n(24, detail, 8), rings=_n(3, detail, 1))
    # Keep the front third of the tube: an open partial cylinder in front of the face.
    rigid_mesh("Visor", _keep_faces(visor, lambda c: c[:, 2] > 0.06), "head")
    # The hose runs through the back plate, its axis 5 mm behind the plate's back face (z = -0.14): on the face
    # itself its side seams would lie exactly in that plane, where accessibility is ill-posed (float32 rounding of
    # the skinned points decides which side a vertex is on; the references flipped 0.46 <-> 0.09 between frames).
    hose = open_tube(
        (0.08, 1.35, -0.145), (0.1, 0.95, -0.145), 0.02, segments=_n(8, detail, 5), rings=_n(12, detail, 3)
    )
    ji, jw = blend_weights(1.35 - hose[0][:, 1], [j("chest"), j("spine"), j("pelvis")], (0.12, 0.3), 0.05)
    skinned["Hose"] = dict(mesh=hose, joint_indices=ji, joint_weights=jw)
    for side, x in (("L", 1.0), ("R", -1.0)):
        pad = placed(open_cap(0.09, segments=seg, rings=_n(5, detail, 2), opening=75.0), None, (0.25 * x, 1.42, 0.0))
        rigid_mesh(f"ShoulderPad{side}", pad, f"shoulder_{side}")
        upper, _ = capsule((0.25 * x, 1.43, 0.0), (0.27 * x, 1.15, 0.0), 0.05, segments=seg, spacing=spacing)
        if side == "R":
            upper = flipped(upper)
        else:
            # A flipped inner sleeve inside the left upper arm: one mesh, one outward and one inward shell.
            sleeve, _ = capsule((0.25 * x, 1.4, 0.0), (0.265 * x, 1.2, 0.0), 0.04, segments=seg, spacing=spacing)
            upper = merge(upper, flipped(sleeve))
        rigid_mesh(f"UpperArm{side}", upper, f"shoulder_{side}")
        rigid_mesh(f"ElbowBolt{side}", _bolt((0.27 * x, 1.14, 0.0), 0.14, 0.025, seg, spacing), f"elbow_{side}")
        rigid_mesh(
            f"Forearm{side}",
            box((0.08, 0.26, 0.08), (0.27 * x, 1.0, 0.0), subdivisions=(sub, sub * 2, sub)),
            f"elbow_{side}",
        )
        thigh, _ = capsule((0.1 * x, 0.95, 0.0), (0.1 * x, 0.52, 0.0), 0.065, segments=seg, spacing=spacing)
        rigid_mesh(f"Thigh{side}", thigh, f"hip_{side}")
        rigid_mesh(f"KneeBolt{side}", _bolt((0.1 * x, 0.5, 0.0), 0.17, 0.03, seg, spacing), f"knee_{side}")
        cap = placed(
            open_cap(0.06, segments=seg, rings=_n(4, detail, 2), opening=70.0),
            _rot3((1, 0, 0), 90.0),
            (0.1 * x, 0.5, 0.03),
        )
        rigid_mesh(f"KneeCap{side}", cap, f"knee_{side}")
        rigid_mesh(
            f"Shin{side}", box((0.1, 0.4, 0.11), (0.1 * x, 0.28, 0.0), subdivisions=(sub, sub * 3, sub)), f"knee_{side}"
        )
        rigid_mesh(
            f"Piston{side}", box((0.04, 0.25, 0.04), (0.1 * x, 0.3, 0.0), subdivisions=(1, sub, 1)), f"knee_{side}"
        )
        rigid_mesh(
            f"Foot{side}",
            box((0.11, 0.07, 0.22), (0.1 * x, 0.045, 0.04), subdivisions=(sub, 1, sub * 2)),
            f"knee_{side}",
        )

    frame_locals = []
    for f in range(frames):
        u = f / (frames - 1)
        phase = 2.0 * np.pi * u
        swing = np.sin(phase)
        rotations = {
            "spine": _rot3((0, 1, 0), 12.0 * swing),
            "head": _rot3((0, 1, 0), -25.0 * swing),
            "hip_L": _rot3((1, 0, 0), -25.0 * swing),
            "hip_R": _rot3((1, 0, 0), 25.0 * swing),
            "knee_L": _rot3((1, 0, 0), 40.0 * max(0.0, swing)),
            "knee_R": _rot3((1, 0, 0), 40.0 * max(0.0, -swing)),
            "shoulder_L": _rot3((1, 0, 0), 30.0 * swing) @ _rot3((0, 0, 1), 6.0),
            "shoulder_R": _rot3((1, 0, 0), -30.0 * swing) @ _rot3((0, 0, 1), -6.0),
            "elbow_L": _rot3((1, 0, 0), -100.0 * bump(u, 0.1, 0.35, 0.6, 0.9)),
            "elbow_R": _rot3((1, 0, 0), -100.0 * bump(u, 0.3, 0.55, 0.75, 1.0)),
        }
        frame_locals.append(rig.locals(rotations, root_offset=(0.0, -0.02 * abs(swing), 0.0)))
    ground = grid_plane(2.4, _n(16, detail, 2), 0.0)
    return write_skinned_stage(path, rig, np.asarray(frame_locals), skinned, static={"Ground": ground})


def _bolt(center, length: float, radius: float, segments: int, spacing: float):
    """Closed capsule along X through ``center`` (a bolt through a joint)."""
    c = np.asarray(center, dtype=np.float64)
    half = np.array([0.5 * length, 0.0, 0.0])
    return capsule(c - half, c + half, radius, segments=segments, spacing=spacing, cap_rings=2)[0]


def _curved_plate(width: float, height: float, radius: float, nx: int, ny: int):
    """Open sheet curved about Y (part of a cylinder of ``radius``), centred on the origin, normals toward +Z."""
    points, counts, indices = grid_plane((width, height), (nx, ny), 0.0)
    p = points.astype(np.float64)
    x, y = p[:, 0], -p[:, 2]
    angle = x / radius
    out = np.stack([radius * np.sin(angle), y, radius * (np.cos(angle) - 1.0)], axis=1)
    mesh = (out.astype(np.float32), counts, indices)
    # grid_plane's normal is +Y; after the mapping the windings face -Z or +Z: make them face +Z (outward).
    tri = out[indices[:3]]
    if np.cross(tri[1] - tri[0], tri[2] - tri[0])[2] < 0:
        mesh = flipped(mesh)
    return mesh


def _keep_faces(mesh, keep):
    """The faces whose centroid passes ``keep(centroids [F, 3]) -> bool [F]``, unused points dropped."""
    points, counts, indices = mesh
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face = np.repeat(np.arange(len(counts)), counts)
    centroid = np.zeros((len(counts), 3))
    np.add.at(centroid, face, points[indices])
    mask = keep(centroid / counts[:, None])
    kept = np.concatenate([indices[s : s + n] for s, n, k in zip(starts, counts, mask, strict=True) if k])
    used = np.zeros(len(points), dtype=bool)
    used[kept] = True
    remap = np.cumsum(used) - 1
    return points[used], counts[mask], remap[kept].astype(np.int32)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.shells OUT.usda [--frames 24] [--detail 1.0]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.shells", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output stage (.usda, .usdc or .usd)")
    parser.add_argument("--frames", type=int, default=24, help="frames, time codes 1..N (default 24)")
    parser.add_argument("--detail", type=float, default=1.0, help="tessellation scale (default 1.0)")
    args = parser.parse_args(argv)
    try:
        write_shells(args.out, frames=args.frames, detail=args.detail)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

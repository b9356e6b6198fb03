"""Rooms whose surfaces meet at edges: separate open quad grids with vertices lying on the next surface.

``junction_room`` is a floor and three walls, each a separate open, inward-facing quad grid, meeting exactly at
their edges: the floor's edge vertices lie on the walls' bottom edges and each wall's side vertices on the next
wall, with no overlap and no inset (unlike :mod:`warp_ao.scenes.room`, whose sheets stop short of each other). The
left wall (-X) is red, the right wall (+X) green, the floor and back wall (-Z) light grey; the front (+Z) and the
top are open. Two open tubes bend in the middle above the floor (one in a vertical plane, one in a horizontal one).
A DistantLight comes over the right wall from +X, so that wall's shadow falls on the floor and on the back wall
along their seams with it; a point SphereLight hangs inside the room.

With ``standing_wall`` a free wall also stands on the floor (its bottom row of vertices lies on the floor, between
the floor's grid lines), facing -X, away from the DistantLight: its front lies in its own shadow, as does the
floor on that side of it.

``write_junction_room`` writes either room as a static Y-up stage (metersPerUnit 1), the meshes under
``/World/Room`` with constant ``primvars:displayColor``, the lights under ``/World/Lights``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from warp_ao.scenes.primitives import define_mesh, export_stage

ROOM_PATH = "/World/Room"
SUN_PATH = "/World/Lights/Sun"
BULB_PATH = "/World/Lights/Bulb"
#: Room extent: x and z in [-HALF, HALF], y in [0, HEIGHT] (scene units).
HALF = 1.0
HEIGHT = 1.5
#: Where the DistantLight travels: down and towards -X, over the right wall.
SUN_DIRECTION = np.array([-0.6, -1.0, -0.25]) / np.linalg.norm([-0.6, -1.0, -0.25])
SUN_IRRADIANCE = 3.0
SUN_ANGLE = 1.0
BULB_POSITION = np.array([-0.3, 1.2, 0.3])
BULB_INTENSITY = 4.0
#: The standing wall: x (between floor grid lines), z range, height.
STANDING_Z = (-0.6, 0.5)
STANDING_HEIGHT = 0.8
TUBE_RADIUS = 0.1
COLORS = {
    "Floor": (0.7, 0.7, 0.7),
    "BackWall": (0.7, 0.7, 0.7),
    "LeftWall": (0.75, 0.1, 0.1),
    "RightWall": (0.1, 0.65, 0.1),
    "TubeA": (0.6, 0.6, 0.6),
    "TubeB": (0.6, 0.6, 0.6),
    "StandingWall": (0.7, 0.7, 0.7),
}


def _sheet(corner, edge_u, edge_v, nu: int, nv: int):
    """A quad grid ``corner + s edge_u + t edge_v`` (``s, t`` in [0, 1]) facing ``edge_u x edge_v``."""
    corner, edge_u, edge_v = (np.asarray(a, dtype=np.float64) for a in (corner, edge_u, edge_v))
    s, t = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    points = corner + s.reshape(-1, 1) * edge_u + t.reshape(-1, 1) * edge_v
    i, k = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    v = (i * (nv + 1) + k).ravel()
    quads = np.stack([v, v + nv + 1, v + nv + 2, v + 1], axis=1)
    return points.astype(np.float32), np.full(len(quads), 4, dtype=np.int32), quads.ravel().astype(np.int32)


def _bent_tube(start, axis, bend_axis, length: float, bend_degrees: float, *, segments: int, rings: int):
    """Open tube of :data:`TUBE_RADIUS` from ``start`` along unit ``axis``, its axis turning smoothly by
    ``bend_degrees`` about unit ``bend_axis`` (perpendicular to ``axis``) around the middle; normals outward."""
    axis = np.asarray(axis, dtype=np.float64)
    bend_axis = np.asarray(bend_axis, dtype=np.float64)
    side = np.cross(axis, bend_axis)
    t = np.linspace(0.0, 1.0, rings + 1)
    # Turning angle: 0 over the first third, the whole bend over the last third, smooth in between.
    u = np.clip(3.0 * t - 1.0, 0.0, 1.0)
    angle = np.radians(bend_degrees) * (u * u * (3.0 - 2.0 * u) - 0.5)
    tangent = np.cos(angle)[:, None] * axis + np.sin(angle)[:, None] * side
    steps = 0.5 * (tangent[1:] + tangent[:-1]) * (length / rings)
    centre = np.asarray(start, dtype=np.float64) + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    phi = 2.0 * np.pi * np.arange(segments) / segments
    # (tangent, bend_axis, tangent x bend_axis) is right-handed, as (y, z, x) are in the uncapped tube's layout.
    across = np.cross(tangent, bend_axis)
    ring = TUBE_RADIUS * (
        np.cos(phi)[None, :, None] * across[:, None, :] + np.sin(phi)[None, :, None] * bend_axis[None, None, :]
    )
    points = (centre[:, None, :] + ring).reshape(-1, 3)
    j = np.arange(segments)
    jn = (j + 1) % segments
    row = np.arange(rings)[:, None] * segments
    quads = np.stack([row + j, row + segments + j, row + segments + jn, row + jn], axis=-1).reshape(-1, 4)
    # Make the windings face away from the axis whichever way the frame turned out.
    a, b, c = (points[quads[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centre[quads[:, 0] // segments]).sum()
    if outward < 0:
        quads = quads[:, ::-1]
    return points.astype(np.float32), np.full(len(quads), 4, dtype=np.int32), quads.ravel().astype(np.int32)


def junction_room(cells_per_unit: float = 5.0, *, standing_wall: bool = False) -> dict:
    """The room's meshes (see the module docstring) as ``{name: (points, counts, indices)}``.

    Args:
        cells_per_unit: Quads per scene unit along each sheet (at least 2 across any sheet).
        standing_wall: Add the free wall standing on the floor.

    Returns:
        Name to ``(points float32 [P, 3], face vertex counts int32 [F], face vertex indices int32)``.
    """
    if not cells_per_unit > 0:
        raise ValueError(f"cells_per_unit must be > 0 (got {cells_per_unit})")
    h, y = HALF, HEIGHT
    n = max(2, int(round(2 * h * cells_per_unit)))
    ny = max(2, int(round(y * cells_per_unit)))
    meshes = {
        "Floor": _sheet((-h, 0, -h), (0, 0, 2 * h), (2 * h, 0, 0), n, n),
        "BackWall": _sheet((-h, 0, -h), (2 * h, 0, 0), (0, y, 0), n, ny),
        "LeftWall": _sheet((-h, 0, -h), (0, y, 0), (0, 0, 2 * h), ny, n),
        "RightWall": _sheet((h, 0, -h), (0, 0, 2 * h), (0, y, 0), n, ny),
    }
    segments = max(6, int(round(2 * np.pi * TUBE_RADIUS * cells_per_unit * 2)))
    rings = max(4, int(round(1.2 * cells_per_unit * 2)))
    meshes["TubeA"] = _bent_tube((-0.75, 0.3, -0.35), (1, 0, 0), (0, 0, 1), 1.2, 50.0, segments=segments, rings=rings)
    meshes["TubeB"] = _bent_tube((-0.2, 0.5, 0.65), (0, 0, -1), (0, 1, 0), 1.1, 70.0, segments=segments, rings=rings)
    if standing_wall:
        cell = 2 * h / n
        x = -h + cell * (np.floor((0.35 + h) / cell) + 0.5)  # half a floor cell off its grid lines
        z0, z1 = STANDING_Z
        nz = max(2, int(round((z1 - z0) * cells_per_unit)))
        nh = max(2, int(round(STANDING_HEIGHT * cells_per_unit)))
        meshes["StandingWall"] = _sheet((x, 0, z0), (0, 0, z1 - z0), (0, STANDING_HEIGHT, 0), nz, nh)  # faces -X
    return meshes


def _look_along(direction: np.ndarray) -> np.ndarray:
    """Row-vector rotation whose -Z axis is ``direction``."""
    z = -np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = x, np.cross(z, x), z
    return m


def write_junction_room(path: str | Path, *, cells_per_unit: float = 5.0, standing_wall: bool = False) -> Path:
    """Write :func:`junction_room` with its lights as a static stage; .usda, .usdc or .usd by the extension.

    Returns:
        The written path.
    """
    from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Xform.Define(stage, ROOM_PATH)
    for name, (points, counts, indices) in junction_room(cells_per_unit, standing_wall=standing_wall).items():
        mesh = define_mesh(stage, f"{ROOM_PATH}/{name}", points, counts, indices)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*COLORS[name])]))
    UsdGeom.Xform.Define(stage, "/World/Lights")
    sun = UsdLux.DistantLight.Define(stage, SUN_PATH)
    sun.CreateIntensityAttr(SUN_IRRADIANCE)
    sun.CreateAngleAttr(SUN_ANGLE)
    sun.AddTransformOp().Set(Gf.Matrix4d(*_look_along(SUN_DIRECTION).ravel().tolist()))
    bulb = UsdLux.SphereLight.Define(stage, BULB_PATH)
    bulb.CreateRadiusAttr(0.0)
    bulb.CreateTreatAsPointAttr(True)
    bulb.CreateIntensityAttr(BULB_INTENSITY)
    bulb.CreateColorAttr(Gf.Vec3f(1.0, 0.9, 0.75))
    bulb.AddTranslateOp().Set(Gf.Vec3d(*BULB_POSITION.tolist()))
    return export_stage(stage, path)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.junctions OUT.usda [--cells-per-unit 5] [--standing-wall]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.junctions", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output stage (.usda, .usdc or .usd)")
    parser.add_argument("--cells-per-unit", type=float, default=5.0, help="quads per scene unit (default 5)")
    parser.add_argument("--standing-wall", action="store_true", help="add a wall standing on the floor")
    args = parser.parse_args(argv)
    try:
        write_junction_room(args.out, cells_per_unit=args.cells_per_unit, standing_wall=args.standing_wall)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

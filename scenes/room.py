"""The lighting demo: the skinned demo figure standing in a box room lit through a skylight and by a small bulb.

``write_room`` writes a Y-up stage (metersPerUnit 1) with the animated figure of :mod:`warp_ao.scenes.demo` (its
ground removed) inside a room of open, inward-facing quad sheets under ``/World/Room``: ``Floor`` and ``Ceiling``
(light grey), ``BackWall`` and ``FrontWall`` (light grey), ``LeftWall`` (red, at -X) and ``RightWall`` (green, at
+X), each with a constant ``primvars:displayColor``. The ceiling has an opening through which ``/World/Lights/Sun``
(a DistantLight with a small angle) lights a patch of the floor and the foot of the red wall; ``/World/Lights/Bulb``
(a small SphereLight) hangs near the green wall. Light bounced off the coloured walls tints the figure.
``/World/Camera`` looks at the figure from inside the room, by the front wall.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from warp_ao.scenes.demo import GROUND_PATH, write_demo
from warp_ao.scenes.primitives import define_mesh, export_stage

ROOM_PATH = "/World/Room"
SUN_PATH = "/World/Lights/Sun"
BULB_PATH = "/World/Lights/Bulb"
#: Room extent: x and z in [-HALF, HALF], y in [0, HEIGHT] (scene units).
HALF = 2.0
HEIGHT = 3.0
#: Overlap and inset at the room's seams (scene units).
EPS = 0.01
#: Skylight opening in the ceiling: (x0, x1, z0, z1).
OPENING = (-1.2, 0.0, -0.6, 0.6)
SUN_DIRECTION = np.array([-0.5, -1.0, 0.12]) / np.linalg.norm([-0.5, -1.0, 0.12])
SUN_IRRADIANCE = 3.0
SUN_ANGLE = 1.0
BULB_POSITION = np.array([1.4, 1.6, 0.6])
BULB_RADIUS = 0.05
BULB_RADIANCE = 300.0
CAMERA_PATH = "/World/Camera"
CAMERA_POSITION = (0.3, 1.5, 1.9)
CAMERA_TARGET = (-0.2, 0.9, -0.4)
COLORS = {
    "Floor": (0.7, 0.7, 0.7),
    "Ceiling": (0.7, 0.7, 0.7),
    "BackWall": (0.7, 0.7, 0.7),
    "FrontWall": (0.7, 0.7, 0.7),
    "LeftWall": (0.75, 0.1, 0.1),
    "RightWall": (0.1, 0.65, 0.1),
}


def _sheet(corner, edge_u, edge_v, nu: int, nv: int, keep=None):
    """A quad grid ``corner + s edge_u + t edge_v`` facing ``edge_u x edge_v``; ``keep(centre)`` drops quads."""
    corner, edge_u, edge_v = (np.asarray(a, dtype=np.float64) for a in (corner, edge_u, edge_v))
    s, t = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    points = corner + s.reshape(-1, 1) * edge_u + t.reshape(-1, 1) * edge_v
    i, k = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    v = (i * (nv + 1) + k).ravel()
    quads = np.stack([v, v + nv + 1, v + nv + 2, v + 1], axis=1)  # +u, then +v: faces edge_u x edge_v
    if keep is not None:
        centres = points[quads].mean(axis=1)
        quads = quads[np.array([keep(c) for c in centres], dtype=bool)]
    used = np.unique(quads)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    counts = np.full(len(quads), 4, dtype=np.int32)
    return points[used].astype(np.float32), counts, remap[quads].ravel().astype(np.int32)


def room_sheets(cells_per_unit: float = 5.0, *, opening: bool = True) -> dict:
    """The room's six inward-facing sheets as ``{name: (points, counts, indices)}``; without the ceiling's
    ``opening`` they close the room (every ray from inside meets a sheet)."""
    h, y = HALF, HEIGHT
    n = max(2, int(round(2 * h * cells_per_unit)))
    ny = max(2, int(round(y * cells_per_unit)))
    x0, x1, z0, z1 = OPENING

    def outside_opening(c):
        return not (opening and x0 < c[0] < x1 and z0 < c[2] < z1)

    # No vertex lies on another sheet: the floor and ceiling stop EPS short of the walls, the walls reach EPS past
    # the floor and ceiling, and the side walls stop EPS short of the back and front walls, which reach past them.
    # (A vertex exactly on a wall's plane has rays that start on the wall, and light leaks in along the seams.)
    e = EPS
    return {
        "Floor": _sheet((-h + e, 0, -h + e), (0, 0, 2 * (h - e)), (2 * (h - e), 0, 0), n, n),
        "Ceiling": _sheet((-h + e, y, -h + e), (2 * (h - e), 0, 0), (0, 0, 2 * (h - e)), n, n, keep=outside_opening),
        "BackWall": _sheet((-h - e, -e, -h), (2 * (h + e), 0, 0), (0, y + 2 * e, 0), n, ny),
        "FrontWall": _sheet((-h - e, -e, h), (0, y + 2 * e, 0), (2 * (h + e), 0, 0), ny, n),
        "LeftWall": _sheet((-h, -e, -h + e), (0, y + 2 * e, 0), (0, 0, 2 * (h - e)), ny, n),
        "RightWall": _sheet((h, -e, -h + e), (0, 0, 2 * (h - e)), (0, y + 2 * e, 0), n, ny),
    }


def _look_along(direction: np.ndarray, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Row-vector transform whose -Z axis is ``direction``."""
    z = -np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3], m[3, :3] = x, np.cross(z, x), z, position
    return m


def write_room(
    path: str | Path, *, frames: int = 48, detail: float = 1.0, room_detail: float = 1.0, fps: float = 24.0
) -> Path:
    """Write the room stage (see the module docstring) to ``path``; .usda, .usdc or .usd by the extension.

    Args:
        path: Output file; parent folders are created.
        frames: Frames of the figure's animation (time codes 1..frames), >= 2.
        detail: The figure's tessellation scale (see :func:`warp_ao.scenes.demo.write_demo`).
        room_detail: The room's tessellation: ``5 * room_detail`` quads per scene unit.
        fps: ``timeCodesPerSecond``.

    Returns:
        The written path.
    """
    from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

    if not room_detail > 0:
        raise ValueError(f"room_detail must be > 0 (got {room_detail})")
    with tempfile.TemporaryDirectory() as folder:
        figure = write_demo(Path(folder) / "figure.usda", frames=frames, detail=detail, fps=fps)
        stage = Usd.Stage.Open(str(figure))
        stage.RemovePrim(GROUND_PATH)
        UsdGeom.Xform.Define(stage, ROOM_PATH)
        for name, (points, counts, indices) in room_sheets(5.0 * room_detail).items():
            mesh = define_mesh(stage, f"{ROOM_PATH}/{name}", points, counts, indices)
            mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*COLORS[name])]))
        UsdGeom.Xform.Define(stage, "/World/Lights")
        sun = UsdLux.DistantLight.Define(stage, SUN_PATH)
        sun.CreateIntensityAttr(SUN_IRRADIANCE)
        sun.CreateAngleAttr(SUN_ANGLE)
        sun.AddTransformOp().Set(Gf.Matrix4d(*_look_along(SUN_DIRECTION).ravel().tolist()))
        bulb = UsdLux.SphereLight.Define(stage, BULB_PATH)
        bulb.CreateRadiusAttr(BULB_RADIUS)
        bulb.CreateIntensityAttr(BULB_RADIANCE)
        bulb.CreateColorAttr(Gf.Vec3f(1.0, 0.9, 0.75))
        bulb.AddTranslateOp().Set(Gf.Vec3d(*BULB_POSITION.tolist()))
        # A wide camera inside the room, by the front wall, looking at the figure (previews use it).
        camera = UsdGeom.Camera.Define(stage, CAMERA_PATH)
        camera.CreateFocalLengthAttr(14.0)
        camera.CreateHorizontalApertureAttr(36.0)
        camera.CreateVerticalApertureAttr(27.0)
        eye = np.array(CAMERA_POSITION)
        camera.AddTransformOp().Set(Gf.Matrix4d(*_look_along(np.array(CAMERA_TARGET) - eye, eye).ravel().tolist()))
        return export_stage(stage, path)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.room OUT.usda [--frames 48] [--detail 1.0] [--room-detail 1.0]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.room", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output stage (.usda, .usdc or .usd)")
    parser.add_argument("--frames", type=int, default=48, help="frames, time codes 1..N (default 48)")
    parser.add_argument("--detail", type=float, default=1.0, help="figure tessellation scale (default 1.0)")
    parser.add_argument("--room-detail", type=float, default=1.0, help="room tessellation: 5x quads per unit")
    parser.add_argument("--fps", type=float, default=24.0, help="time codes per second (default 24)")
    args = parser.parse_args(argv)
    try:
        write_room(args.out, frames=args.frames, detail=args.detail, room_detail=args.room_detail, fps=args.fps)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

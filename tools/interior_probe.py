"""The accessibility of a closed room of six separate open sheets against rays: where far footprints leave gaps.

Usage: ``python tools/interior_probe.py [--cells-per-unit 2.5] [--rays 512] [--near-field-other 7]``.

The room of :func:`warp_ao.scenes.room.room_sheets` without its skylight: every ray from inside meets a sheet, so
the accessibility of the vertices well inside is 0 (the sheets' rims, which reach past the next sheet, see out).
Prints the disk method's mean error and bias against a ray-traced estimate, over every vertex and over those the
rays find closed (accessibility under 0.02), per sheet.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp

from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.raytrace import RayTracer
from warp_ao.scene import triangulate
from warp_ao.scenes.room import room_sheets


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells-per-unit", type=float, default=2.5, help="quads per scene unit of the sheets")
    parser.add_argument("--rays", type=int, default=512, help="rays per vertex of the reference")
    parser.add_argument("--near-field", type=float, default=DiskSettings.near_field)
    parser.add_argument("--near-field-other", type=float, default=DiskSettings.near_field_other)
    parser.add_argument("--max-solid-angle", type=float, default=DiskSettings.max_solid_angle)
    args = parser.parse_args(argv)
    wp.config.quiet = True
    sheets = room_sheets(args.cells_per_unit, opening=False)
    points, triangles, starts = [], [], [0]
    for mesh_points, counts, indices in sheets.values():
        triangles.append(triangulate(counts, indices).reshape(-1, 3) + starts[-1])
        points.append(mesh_points)
        starts.append(starts[-1] + len(mesh_points))
    points = np.concatenate(points).astype(np.float32)
    triangles = np.concatenate(triangles)
    settings = DiskSettings(
        near_field=args.near_field, near_field_other=args.near_field_other, max_solid_angle=args.max_solid_angle
    )
    disk = DiskOcclusion(triangles, points, np.array(starts), settings=settings)
    accessibility, _ = disk.compute(points)
    position, normal, _ = disk.elements()
    rays, _ = RayTracer(points, triangles).accessibility(
        position, normal, samples=args.rays, seed=1, ray_offset=disk.ray_offset, receiver_steps=disk.surface_steps()
    )
    disk.close()
    error = accessibility - rays
    closed = rays < 0.02
    print(f"{len(points)} vertices, {int(closed.sum())} closed by the rays (accessibility under 0.02)")
    print(
        f"all: mean error {np.abs(error).mean():.4f}, bias {error.mean():+.4f}; "
        f"the closed ones read {accessibility[closed].mean():.4f}"
    )
    for k, name in enumerate(sheets):
        part = slice(starts[k], starts[k + 1])
        print(f"  {name}: mean error {np.abs(error[part]).mean():.4f}, bias {error[part].mean():+.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

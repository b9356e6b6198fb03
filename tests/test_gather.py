"""The microbuffer's gather of light (:meth:`warp_ao.occlusion.DiskOcclusion.gather`) against closed forms.

A receiver at the centre of a small floor patch looks up at flat disks of uniform radiosity. A down-facing disk of
radius R at height h covers ``F = R^2 / (R^2 + h^2)`` of the cosine-weighted hemisphere, so it brings ``B F``; an
up-facing one shows its back and brings nothing; of two disks one behind the other only what the nearer leaves
uncovered of the farther one shows. The gather's error there is its accessibility's (about 0.01 of the hemisphere).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from tests.test_lighting import _centre, _disk_mesh, _plane
from warp_ao.occlusion import DiskOcclusion
from warp_ao.scene import InputError

wp.config.log_level = wp.LOG_WARNING


def _form_factor(radius: float, height: float) -> float:
    return radius * radius / (radius * radius + height * height)


def _gather(disks):
    """Gathered irradiance and accessibility at the floor patch's centre under ``disks``: (radius, height, down,
    radiosity) each."""
    floor, floor_tris = _plane(0.2, 4, 0.0)
    points, tris, values, starts = [floor], [floor_tris], [np.zeros((len(floor), 3))], [0, len(floor)]
    for radius, height, down, radiosity in disks:
        p, t = _disk_mesh(radius, height, down=down)
        tris.append(t + starts[-1])
        points.append(p)
        values.append(np.tile(radiosity, (len(p), 1)))
        starts.append(starts[-1] + len(p))
    points = np.concatenate(points).astype(np.float32)
    tris = np.concatenate(tris)
    disk = DiskOcclusion(tris, points, np.array(starts), workers=1)
    disk.update(points)
    accessibility, _ = disk.compute()
    out = wp.zeros(len(points), dtype=wp.vec3)
    disk.gather(wp.array(np.concatenate(values).astype(np.float32), dtype=wp.vec3), out)
    disk.close()
    i = _centre(floor)
    return out.numpy()[i], float(accessibility[i])


WHITE = (1.0, 1.0, 1.0)
BLACK = (0.0, 0.0, 0.0)
CASES = [
    # (name, disks, expected share of the radiosity (1, 1, 1) that reaches the receiver)
    ("down-facing disk", [(0.6, 0.8, True, (1.0, 0.5, 0.25))], _form_factor(0.6, 0.8)),
    ("up-facing disk shows its back", [(0.6, 0.8, False, WHITE)], 0.0),
    # The dark disk covers the cone of radius 1 at height 1: the bright one shows its ring outside it.
    (
        "dark disk before a bright one",
        [(0.5, 0.5, True, BLACK), (1.5, 1.0, True, WHITE)],
        _form_factor(1.5, 1.0) - _form_factor(0.5, 0.5),
    ),
    ("bright disk before a dark one", [(0.5, 0.5, True, WHITE), (1.5, 1.0, True, BLACK)], _form_factor(0.5, 0.5)),
]


@pytest.mark.parametrize("name, disks, expected", CASES, ids=[case[0] for case in CASES])
def test_gather_matches_closed_form(name, disks, expected):
    gathered, accessibility = _gather(disks)
    colour = np.asarray(disks[0][3] if name == "down-facing disk" else WHITE)
    np.testing.assert_allclose(gathered, expected * colour, atol=0.02, err_msg=name)
    if name == "down-facing disk":
        # Everything covered is the lit disk: the gathered light is the covered share times its radiosity.
        np.testing.assert_allclose(gathered, (1.0 - accessibility) * colour, rtol=1e-4, err_msg="(1 - A) B")


def test_gather_rejects_arrays_of_the_wrong_shape():
    points, tris = _plane(0.5, 2, 0.0)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    with pytest.raises(InputError, match="irradiance must be a wp.array of 9 wp.vec3"):
        disk.gather(wp.zeros(3, dtype=wp.vec3), wp.zeros(len(points), dtype=wp.vec3))
    with pytest.raises(InputError, match="out must be"):
        disk.gather(wp.zeros(len(points), dtype=wp.vec3), wp.zeros(len(points), dtype=wp.float32))
    disk.close()


@pytest.mark.parametrize("bounces", [1, 2])
def test_gathering_in_the_accessibility_walk_changes_nothing(tmp_path, bounces):
    """One walk for the accessibility and the first bounce gives the values of the two walks one after another, bit
    for bit: accessibility, bent normals, SH transfer and every lighting output (the standing-wall room, 3 quads a
    unit)."""
    from warp_ao.geometry import SceneGeometry
    from warp_ao.irradiance import LightingSolver
    from warp_ao.lights import LightingSettings
    from warp_ao.scenes import junctions
    from warp_ao.usd.lux import LightReader
    from warp_ao.usd.materials import read_albedo
    from warp_ao.usd.reader import StageReader

    path = junctions.write_junction_room(tmp_path / "room.usda", cells_per_unit=3.0, standing_wall=True)
    reader = StageReader(path)
    geometry = SceneGeometry(reader.scene)
    points = geometry.update(reader.pose(1.0))
    host = geometry.check_finite()
    lights = LightReader(reader.stage).lights(1.0, geometry.origin)
    albedo = read_albedo(reader.stage, [m.path for m in reader.scene.meshes])
    disk = DiskOcclusion(geometry.triangles, host, geometry.mesh_vertex_start, transfer_coefficients=9)
    disk.update(points)
    solver = LightingSolver(geometry.triangles, disk, albedo, settings=LightingSettings(bounces=bounces))
    assert solver.gathers_with_occlusion
    accessibility, bent = disk.compute()
    transfer = disk.transfer()
    lit = solver.solve(host, accessibility, bent, lights)
    assert lit["indirectIrradiance"].max() > 0.1, "the room's walls light each other"
    for _ in range(2):  # the second time through the packed launches
        walked, walked_bent, walked_lit = solver.solve_with_occlusion(host, lights)
        np.testing.assert_array_equal(walked, accessibility)
        np.testing.assert_array_equal(walked_bent, bent)
        np.testing.assert_array_equal(disk.transfer(), transfer)
        assert walked_lit.keys() == lit.keys()
        for name, values in lit.items():
            np.testing.assert_array_equal(walked_lit[name], values, err_msg=name)
    solver.close()
    disk.close()

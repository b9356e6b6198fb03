"""Lighting where surfaces meet: the junction rooms of :mod:`warp_ao.scenes.junctions` against the path tracer.

A vertex that lies on another surface (the floor's edge under a wall, a wall's foot on the floor) takes the limit
of its lighting and accessibility from inside its own triangles. Errors are normalised mean absolute errors
``sum |disk - reference| / sum |reference|`` (:func:`warp_ao.irradiance.relative_error`), per mesh or over a set of
vertices; references are 512 paths per vertex with seed 0, the rooms 5 quads per unit (574 and 609 vertices).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warp_ao.geometry import SceneGeometry
from warp_ao.irradiance import LightingSolver, PathTracedLighting, relative_error
from warp_ao.lights import LightingSettings
from warp_ao.occlusion import DiskOcclusion
from warp_ao.raytrace import RayTracer
from warp_ao.scenes import junctions
from warp_ao.usd.lux import LightReader
from warp_ao.usd.materials import read_albedo
from warp_ao.usd.reader import StageReader

wp.config.log_level = wp.LOG_WARNING

REFERENCE_PATHS = 512


def _on_other_mesh(host: np.ndarray, starts: np.ndarray, names: list[str]) -> np.ndarray:
    """Vertices lying (within 1e-5) on another mesh that is a flat sheet (the floor and the walls)."""
    sheets = {"Floor", "BackWall", "LeftWall", "RightWall", "StandingWall"}
    mask = np.zeros(len(host), dtype=bool)
    for j, name in enumerate(names):
        if name not in sheets:
            continue
        q = host[starts[j] : starts[j + 1]]
        lo, hi = q.min(axis=0) - 1e-5, q.max(axis=0) + 1e-5
        inside = ((host >= lo) & (host <= hi)).all(axis=1)
        inside[starts[j] : starts[j + 1]] = False
        mask |= inside
    return mask


def _junction_case(folder, *, standing_wall: bool):
    path = junctions.write_junction_room(folder / "room.usda", standing_wall=standing_wall)
    reader = StageReader(path)
    scene = reader.scene
    geometry = SceneGeometry(scene)
    points = geometry.update(reader.pose(1.0))
    host = geometry.check_finite()
    lights = LightReader(reader.stage).lights(1.0, geometry.origin)
    albedo = read_albedo(reader.stage, [m.path for m in scene.meshes])
    disk = DiskOcclusion(geometry.triangles, geometry.rest_points, geometry.mesh_vertex_start)
    disk.update(points)
    accessibility, bent = disk.compute()
    names = [m.path.rsplit("/", 1)[-1] for m in scene.meshes]
    starts = np.asarray(geometry.mesh_vertex_start)
    out = {"host": host, "lights": lights, "names": names, "starts": starts, "accessibility": accessibility}
    out["junction"] = _on_other_mesh(host, starts, names)
    for indirect in ("microbuffer", "sum"):
        for bounces in (1, 2):
            settings = LightingSettings(bounces=bounces, indirect=indirect)
            solver = LightingSolver(geometry.triangles, disk, albedo, settings=settings)
            out[indirect, bounces] = solver.solve(host, accessibility, bent, lights)
            solver.close()
    out["disk1"], out["disk2"] = out["microbuffer", 1], out["microbuffer", 2]
    position, normal, _ = disk.elements()
    steps = disk.surface_steps()
    tracer = RayTracer(host, geometry.triangles)
    out["ray_ao"], _ = tracer.accessibility(
        position, normal, samples=1024, seed=1, ray_offset=disk.ray_offset, receiver_steps=steps
    )
    # Points a hundredth of a cell inside each vertex's own triangles, traced with no step: the limit itself.
    out["inside_ao"], _ = tracer.accessibility(
        position + 0.002 * steps, normal, samples=1024, seed=1, ray_offset=disk.ray_offset
    )
    disk.close()
    reference = PathTracedLighting(
        geometry.triangles, albedo, settings=LightingSettings(bounces=2, samples=REFERENCE_PATHS)
    )
    out["reference"] = reference.solve(host, lights=lights)
    out["bounce1"], out["bounce2"] = reference.bounces
    return out


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return _junction_case(tmp_path_factory.mktemp("junctions"), standing_wall=False)


@pytest.fixture(scope="module")
def standing(tmp_path_factory):
    return _junction_case(tmp_path_factory.mktemp("standing"), standing_wall=True)


def _mesh_mask(case, name: str) -> np.ndarray:
    k = case["names"].index(name)
    mask = np.zeros(len(case["host"]), dtype=bool)
    mask[case["starts"][k] : case["starts"][k + 1]] = True
    return mask


@pytest.mark.parametrize("which", ["room", "standing"])
def test_direct_matches_path_tracer_on_every_mesh(which, request):
    """Direct light within 2% on every mesh and on the junction vertices."""
    case = request.getfixturevalue(which)
    assert case["junction"].sum() >= 90, "the floor's and walls' edges lie on the next surface"
    direct, reference = case["disk1"]["directIrradiance"], case["reference"]["directIrradiance"]
    for name in case["names"]:
        error = relative_error(direct, reference, _mesh_mask(case, name))
        assert error <= 0.02, f"{name}: direct error {error:.4f}"
    error = relative_error(direct, reference, case["junction"])
    assert error <= 0.02, f"junction vertices: direct error {error:.4f}"


def test_seam_under_the_right_wall_lies_in_its_shadow(room):
    """The floor's and the back wall's vertices on the right wall's line take the value from inside their own
    triangles: the DistantLight (coming over the right wall from +X) is blocked, leaving the point light's closed
    form ``L cos / d^2``. (The back wall's top corner, level with the right wall's top edge, lies in the
    penumbra from inside its triangles and is left out.)"""
    host = room["host"]
    seam = (np.abs(host[:, 0] - junctions.HALF) < 1e-5) & (host[:, 1] < junctions.HEIGHT - 1e-5)
    seam &= _mesh_mask(room, "Floor") | _mesh_mask(room, "BackWall")
    assert seam.sum() >= 10 + 7
    (bulb,) = [light for light in room["lights"] if light.kind == "point"]
    normal = np.where(_mesh_mask(room, "Floor")[seam, None], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    d = bulb.position[None, :] - host[seam]
    distance = np.linalg.norm(d, axis=1, keepdims=True)
    expected = bulb.color[None, :] * (np.einsum("ij,ij->i", normal, d)[:, None] / distance**3)
    for direct in (room["disk1"]["directIrradiance"], room["reference"]["directIrradiance"]):
        np.testing.assert_allclose(direct[seam], expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("which", ["room", "standing"])
def test_accessibility_at_junctions_is_the_limit_from_inside(which, request):
    """At junction vertices the disk's accessibility agrees with rays, and rays from the stepped origin agree with
    rays from a point just inside the vertex's triangles (1024 rays: standard error about 0.015)."""
    case = request.getfixturevalue(which)
    j = case["junction"]
    assert np.abs(case["accessibility"] - case["ray_ao"])[j].mean() <= 0.01
    assert np.abs(case["ray_ao"] - case["inside_ao"])[j].mean() <= 0.005


# (one bounce, two bounces, one bounce at the junction vertices): the 8% and 12%. Measured (5 quads per unit,
# 512-path reference): the first bounce through the microbuffer room 6.8% / 6.2% / 9.2%, standing wall 7.5% / 6.3% /
# 11.1%; Bunnell's sum room 7.4% / 6.6% / 12.0%, standing wall 9.4% / 8.4% / 14.3% (its floor reads 20% / 14%: light
# between the standing wall's back and the right wall is shadowed twice by Bunnell's passes).
BOUNCE_BOUNDS = {
    ("room", "microbuffer"): (0.08, 0.12, 0.12),
    ("standing", "microbuffer"): (0.08, 0.12, 0.13),
    ("room", "sum"): (0.08, 0.12, 0.14),
    ("standing", "sum"): (0.10, 0.12, 0.16),
}


@pytest.mark.parametrize("indirect", ["microbuffer", "sum"])
@pytest.mark.parametrize("which", ["room", "standing"])
def test_bounces_match_path_tracer(which, indirect, request):
    case = request.getfixturevalue(which)
    one = relative_error(case[indirect, 1]["indirectIrradiance"], case["bounce1"])
    two = relative_error(case[indirect, 2]["indirectIrradiance"], case["bounce1"] + case["bounce2"])
    one_bound, two_bound, junction_bound = BOUNCE_BOUNDS[which, indirect]
    assert one <= one_bound, f"one-bounce error {one:.3f}"
    assert two <= two_bound, f"two-bounce error {two:.3f}"
    junction = relative_error(case[indirect, 1]["indirectIrradiance"], case["bounce1"], case["junction"])
    assert junction <= junction_bound, f"one-bounce error at junction vertices {junction:.3f}"


def test_tubes_face_outward_and_clear_the_floor():
    meshes = junctions.junction_room(5.0, standing_wall=True)
    assert set(meshes) == set(junctions.COLORS)
    for name in ("TubeA", "TubeB"):
        points, counts, indices = meshes[name]
        assert (counts == 4).all() and points[:, 1].min() > 0.05, f"{name} is quads clear of the floor"
        quads = indices.reshape(-1, 4)
        segments = int(quads[0, 1])  # the first quad runs from ring 0 to ring 1
        centres = points.reshape(-1, segments, 3).mean(axis=1)
        a, b, c = (points[quads[:, k]].astype(np.float64) for k in range(3))
        outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centres[quads[:, 0] // segments])
        assert (outward > 0).all(), f"{name} faces away from its axis"


def test_cli_writes_the_standing_wall_room(tmp_path):
    from pxr import Usd, UsdLux

    out = tmp_path / "standing.usda"
    assert junctions.main([str(out), "--cells-per-unit", "3", "--standing-wall"]) == 0
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath(f"{junctions.ROOM_PATH}/StandingWall").IsValid()
    assert UsdLux.DistantLight(stage.GetPrimAtPath(junctions.SUN_PATH)).GetAngleAttr().Get() == junctions.SUN_ANGLE
    assert UsdLux.SphereLight(stage.GetPrimAtPath(junctions.BULB_PATH)).GetTreatAsPointAttr().Get()

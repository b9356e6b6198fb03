"""The disk-method lighting against the path-traced reference on the generated room (fixed seed, low vertex counts).

Errors are mean relative errors ``sum |disk - reference| / sum |reference|`` over every vertex and channel
(:func:`warp_ao.irradiance.relative_error`).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warp_ao.geometry import SceneGeometry
from warp_ao.irradiance import LightingSettings, LightingSolver, PathTracedLighting, relative_error
from warp_ao.occlusion import DiskOcclusion
from warp_ao.scenes.room import write_room
from warp_ao.usd.lux import LightReader
from warp_ao.usd.materials import read_albedo
from warp_ao.usd.reader import StageReader

wp.config.log_level = wp.LOG_WARNING


def _room_case(folder, *, detail: float, room_detail: float, samples: int, frame: float = 12.0):
    path = write_room(folder / "room.usda", frames=24, detail=detail, room_detail=room_detail)
    reader = StageReader(path)
    scene = reader.scene
    geometry = SceneGeometry(scene)
    points = geometry.update(reader.pose(frame))
    host = geometry.check_finite()
    lights = LightReader(reader.stage).lights(frame, geometry.origin)
    albedo = read_albedo(reader.stage, [m.path for m in scene.meshes])
    disk = DiskOcclusion(geometry.triangles, geometry.rest_points, geometry.mesh_vertex_start)
    disk.update(points)
    accessibility, bent = disk.compute()
    out = {"geometry": geometry, "scene": scene, "lights": lights, "host": host}
    for bounces in (1, 2):
        solver = LightingSolver(geometry.triangles, disk, albedo, settings=LightingSettings(bounces=bounces))
        out[f"disk{bounces}"] = solver.solve(host, accessibility, bent, lights)
        solver.close()
    disk.close()
    reference = PathTracedLighting(geometry.triangles, albedo, settings=LightingSettings(bounces=2, samples=samples))
    out["reference"] = reference.solve(host, lights=lights)
    out["bounce1"], out["bounce2"] = reference.bounces
    # Unshadowed direct light per light (no occluder near the scene) tells where each vertex is fully lit or dark.
    far = np.array([[1e6, 1e6, 1e6], [1e6 + 1, 1e6, 1e6], [1e6, 1e6 + 1, 1e6]], dtype=np.float32)
    open_points = np.concatenate([host, far])
    tris = np.array([[len(host), len(host) + 1, len(host) + 2]], dtype=np.int32)
    unshadowed = PathTracedLighting(
        tris, receivers=np.arange(len(host)), settings=LightingSettings(bounces=0), vertex_count=len(open_points)
    )
    fractions = []
    for light in lights:
        lit = unshadowed.solve(open_points, lights=[light])["directIrradiance"][:, 0]
        single = PathTracedLighting(geometry.triangles, settings=LightingSettings(bounces=0), vertex_count=len(host))
        reference_direct = single.solve(host, lights=[light])["directIrradiance"][:, 0]
        fractions.append(np.divide(reference_direct, lit, out=np.zeros_like(lit), where=lit > 0))
    fractions = np.stack(fractions)
    out["away_from_edges"] = ((fractions <= 0.005) | (fractions >= 0.995)).all(axis=0)
    return out


@pytest.fixture(scope="module")
def coarse_room(tmp_path_factory):
    return _room_case(tmp_path_factory.mktemp("room"), detail=0.4, room_detail=0.6, samples=256)


def test_room_reads_lights_and_colours(coarse_room):
    kinds = sorted(light.kind for light in coarse_room["lights"])
    assert kinds == ["distant", "sphere"]
    e = coarse_room["disk1"]["directIrradiance"]
    assert np.isfinite(e).all() and (e >= 0).all()


def test_room_direct_matches_reference_away_from_shadow_edges(coarse_room):
    mask = coarse_room["away_from_edges"]
    assert mask.mean() > 0.7, "most vertices are fully lit or fully dark for each light"
    error = relative_error(coarse_room["disk1"]["directIrradiance"], coarse_room["reference"]["directIrradiance"], mask)
    assert error <= 0.01, f"direct irradiance error {error:.4f} away from shadow edges"


def test_room_bounces_coarse(coarse_room):
    """Coarse room (0.33-unit cells) and a 256-path reference: looser bounds than the acceptance case."""
    one = relative_error(coarse_room["disk1"]["indirectIrradiance"], coarse_room["bounce1"])
    two = relative_error(coarse_room["disk2"]["indirectIrradiance"], coarse_room["bounce1"] + coarse_room["bounce2"])
    assert one <= 0.22, f"one-bounce error {one:.3f}"
    assert two <= 0.22, f"two-bounce error {two:.3f}"


def test_colour_bleeding_on_figure(coarse_room):
    """The figure's side towards the red wall (-X) is redder than its side towards the green wall (+X)."""
    geometry = coarse_room["geometry"]
    scene = coarse_room["scene"]
    figure = np.concatenate(
        [
            np.arange(geometry.mesh_vertex_start[i], geometry.mesh_vertex_start[i + 1])
            for i, m in enumerate(scene.meshes)
            if m.path.startswith("/World/Figure")
        ]
    )
    indirect = coarse_room["disk1"]["indirectIrradiance"][figure]
    x = coarse_room["host"][figure, 0]
    left, right = indirect[x < np.median(x)], indirect[x >= np.median(x)]
    red_left = left[:, 0].sum() / left[:, 1].sum()
    red_right = right[:, 0].sum() / right[:, 1].sum()
    assert red_left > red_right * 1.05, f"red/green {red_left:.3f} (left) vs {red_right:.3f} (right)"


@pytest.mark.slow
def test_room_acceptance(tmp_path):
    """The acceptance case: 1024 paths, the room at 0.125-unit cells; one bounce <= 8%, two <= 12% (measured against
    2,048 paths: 4.6% and 5.9%; Bunnell's sum for the first bounce 6.4% and 7.1%)."""
    case = _room_case(tmp_path, detail=0.4, room_detail=1.6, samples=1024)
    one = relative_error(case["disk1"]["indirectIrradiance"], case["bounce1"])
    two = relative_error(case["disk2"]["indirectIrradiance"], case["bounce1"] + case["bounce2"])
    direct = relative_error(
        case["disk1"]["directIrradiance"], case["reference"]["directIrradiance"], case["away_from_edges"]
    )
    assert one <= 0.08, f"one-bounce error {one:.3f}"
    assert two <= 0.12, f"two-bounce error {two:.3f}"
    assert direct <= 0.01, f"direct error {direct:.4f} away from shadow edges"

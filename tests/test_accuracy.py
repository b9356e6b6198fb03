"""The disk method against a ray-traced estimate of the same accessibility, on analytic scenes and CesiumMan."""

import numpy as np
import pytest

import warp_ao
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.raytrace import RayTracer
from warp_ao.scene import triangulate
from warp_ao.scenes import failures, primitives

from .conftest import shared_path


def combine(*meshes):
    """Concatenate (points, counts, indices) meshes into points, triangles and per-mesh vertex starts."""
    points, triangles, start = [], [], [0]
    for p, c, i in meshes:
        triangles.append(triangulate(c, i) + start[-1])
        points.append(p)
        start.append(start[-1] + len(p))
    return np.concatenate(points), np.concatenate(triangles), np.array(start)


def compare(points, triangles, start, *, samples=1024, seed=3, **settings):
    disk = DiskOcclusion(triangles, points, start, settings=DiskSettings(**settings))
    accessibility, _ = disk.compute(points)
    position, normal, _ = disk.elements()
    reference, _ = RayTracer(points, triangles).accessibility(position, normal, samples=samples, seed=seed)
    return accessibility, reference


def test_sphere_over_plane():
    """A closed sphere hovering over an open ground plane (both cast shadows on each other)."""
    sphere = primitives.uv_sphere(0.5, (0.0, 0.6, 0.0), segments=32, rings=16)
    ground = primitives.grid_plane(4.0, 32)
    points, triangles, start = combine(sphere, ground)
    disk, ray = compare(points, triangles, start)
    error = np.abs(disk - ray)
    assert error.mean() < 0.03, f"mean abs error {error.mean():.4f}"
    assert np.percentile(error, 95) < 0.12, f"P95 {np.percentile(error, 95):.4f}"
    ground_ids = np.arange(start[1], start[2])
    under = ground_ids[np.hypot(points[ground_ids, 0], points[ground_ids, 2]) < 0.2]
    assert ray[under].max() < 0.45 and disk[under].max() < 0.6, "the ground under the sphere is dark in both"
    # Pass 2 under-occludes right under the sphere (the sphere's lower band is itself shadowed by the ground).
    np.testing.assert_allclose(disk[under], ray[under], atol=0.2, err_msg="ground under the sphere")


def test_inside_closed_box_is_dark():
    """A small sphere inside a closed box sees only the box's inner (back) faces: accessibility near 0."""
    inner = primitives.uv_sphere(0.3, (0.0, 0.0, 0.0), segments=16, rings=8)
    shell = primitives.box(2.0, (0.0, 0.0, 0.0), subdivisions=8)
    points, triangles, start = combine(inner, shell)
    disk, ray = compare(points, triangles, start, samples=256)
    sphere_ids = np.arange(start[0], start[1])
    np.testing.assert_allclose(ray[sphere_ids], 0.0, atol=1e-6, err_msg="every ray from inside a closed box hits")
    np.testing.assert_allclose(disk[sphere_ids], 0.0, atol=0.02, err_msg="disk accessibility inside a closed box")


def test_lone_plane_is_open():
    points, counts, indices = primitives.grid_plane(2.0, 12)
    disk = warp_ao.ambient_occlusion(points, counts, indices)
    ray = warp_ao.ambient_occlusion(points, counts, indices, method="raytrace", samples=64)
    np.testing.assert_allclose(disk, 1.0, atol=1e-6, err_msg="a lone plane occludes nothing of itself")
    np.testing.assert_allclose(ray, 1.0, atol=1e-6)


def test_lone_convex_sphere_is_open():
    points, counts, indices = primitives.uv_sphere(1.0, segments=24, rings=12)
    disk = warp_ao.ambient_occlusion(points, counts, indices)
    np.testing.assert_allclose(disk, 1.0, atol=1e-6, err_msg="a convex body does not occlude itself")


# Mean-error bounds per character on every checked frame, default settings, 1024-ray reference. RiggedFigure is a
# 370-vertex low-poly figure with self-intersecting parts that all rays find enclosed; the disks do not (issue 4).
CHARACTERS = [
    ("CesiumMan", (1.0, 16.0, 32.0, 48.0), 0.015, 0.06),
    ("RiggedSimple", (1.0, 25.0, 50.0), 0.005, 0.02),
    ("RiggedFigure", (0.0, 15.0, 30.0), 0.08, 0.35),
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "frames", "mean_bound", "p95_bound"), CHARACTERS)
def test_characters_against_1024_rays(name, frames, mean_bound, p95_bound):
    """The shared characters with default settings against a 1024-ray reference (issue 2 asks <= 0.03 for CesiumMan)."""
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    reader = StageReader(shared_path("assets", "characters", f"{name}.usdz"))
    disk = FrameBaker(reader.scene)
    ray = FrameBaker(reader.scene, method="raytrace", samples=1024, seed=11)
    for t in frames:
        pose = reader.pose(t)
        [(_, got, _)] = disk.frame(pose)
        [(_, expected, _)] = ray.frame(pose)
        error = np.abs(got - expected)
        assert error.mean() <= mean_bound, f"{name} frame {t:g}: mean abs error {error.mean():.4f}"
        assert np.percentile(error, 95) <= p95_bound, f"{name} frame {t:g}: P95 {np.percentile(error, 95):.4f}"
    disk.close()
    ray.close()


def test_buried_vertices_are_dark():
    """Where one closed sphere pushes into another, its buried vertices are dark, as every ray finds them."""
    a = primitives.uv_sphere(0.5, (0.0, 0.0, 0.0), segments=32, rings=16)
    b = primitives.uv_sphere(0.5, (0.6, 0.0, 0.0), segments=32, rings=16)
    points, triangles, start = combine(a, b)
    disk, ray = compare(points, triangles, start, samples=256)
    plain, _ = compare(points, triangles, start, samples=16, buried=False)
    ids = np.arange(start[0], start[1])
    deep = ids[np.linalg.norm(points[ids] - [0.6, 0.0, 0.0], axis=1) < 0.4]
    assert len(deep) > 20
    np.testing.assert_allclose(ray[deep], 0.0, atol=1e-6, err_msg="rays from inside the other sphere all hit")
    np.testing.assert_allclose(disk[deep], 0.0, atol=0.02, err_msg="buried vertices fade to 0")
    # (Without it the walk alone leaves them 0.015 open on average: 0.024 with round group footprints, 0.051 at
    # max_solid_angle 0.1.)
    assert plain[deep].mean() > disk[deep].mean() + 0.01, "without the winding test buried vertices stay lighter"
    error = np.abs(disk - ray)
    assert error.mean() < np.abs(plain - ray).mean(), "fading buried vertices lowers the mean error"


def test_part_folded_into_itself_is_dark():
    """A closed sausage folded back on itself (165 degrees, one welded part) has vertices inside its own volume: every
    ray from them hits, and they read 0 as rays find them, while the rest reads as without the burial test."""
    points, counts, indices = primitives.uv_sphere(1.0, (0.0, 0.0, 0.0), segments=48, rings=24)
    points = points * np.array([0.8, 0.12, 0.12], np.float32)
    t = np.clip((points[:, 0] + 0.04) / 0.08, 0.0, 1.0)
    angle = np.radians(165.0) * t * t * (3.0 - 2.0 * t)  # a smooth fold about the z axis, as skinning bends
    folded = points.copy()
    folded[:, 0] = np.cos(angle) * points[:, 0] - np.sin(angle) * points[:, 1]
    folded[:, 1] = np.sin(angle) * points[:, 0] + np.cos(angle) * points[:, 1]
    points, triangles, start = combine((folded.astype(np.float32), counts, indices))
    disk, ray = compare(points, triangles, start, samples=256)
    plain, _ = compare(points, triangles, start, samples=4, buried=False)
    inside = ray == 0.0
    assert inside.sum() > 100, "a third of the vertices lie inside the fold"
    np.testing.assert_allclose(disk[inside], 0.0, atol=0.02, err_msg="vertices inside their own part are dark")
    # Without the fold test the walk leaves some of them open (0.020 at most with 24 x 24 cells; 0.028 with 16 x 16,
    # 0.037 at max_solid_angle 0.1 with far footprints in their elements' shapes, 0.06 before those, over 0.1 before
    # the near field reached 1.5 element reaches).
    assert plain[inside].max() > 0.015, "the walk alone leaves them partly open"
    np.testing.assert_allclose(disk[~inside], plain[~inside], atol=1e-6, err_msg="outside the fold nothing changes")
    # Measured: mean error 0.0013 with the fold test, 0.0028 without (0.0013 and 0.0034 with 16 x 16 cells).
    assert np.abs(disk - ray).mean() < 0.002
    assert np.abs(plain - ray).mean() > 1.8 * np.abs(disk - ray).mean(), "the fold test halves the mean error"


def test_arm_beside_a_torso_is_not_shadowed_twice():
    """An arm 2 cm from a torso, both closed: a ray from the arm's inner side that meets the torso's near front face
    goes on to its far side, whose far footprints block the same directions. Counted once, as nested shares of a
    cell and not as a union, the facing strip reads as rays find it (it read 0.013 darker, at most 0.033)."""
    torso, _ = failures.capsule((0.0, 0.8, 0.0), (0.0, 1.55, 0.0), 0.17, segments=28, spacing=0.03)
    arm, _ = failures.capsule((0.24, 0.9, 0.0), (0.24, 1.44, 0.0), 0.05, segments=20, spacing=0.03)
    points, triangles, start = combine(torso, arm)
    disk, ray = compare(points, triangles, start)
    elements = DiskOcclusion(triangles, points, start)
    elements.update(points)
    _, normal, _ = elements.elements()
    ids = np.arange(start[1], start[2])
    facing = ids[(normal[ids, 0] < -0.7) & (points[ids, 1] > 1.0) & (points[ids, 1] < 1.35)]
    assert len(facing) > 40 and ray[facing].mean() < 0.3, "the strip faces the torso across the gap"
    error = disk[facing] - ray[facing]
    # Measured: mean -0.006, mean abs 0.0058, at most 0.013 (the rays' own noise here is about 0.004); 0.0079 before
    # the near field reached 1.5 element reaches and rim cells got 996 rays, 0.0074 before groups took their
    # projected area from the second moment of their normals.
    assert np.abs(error).mean() < 0.010, f"mean abs error {np.abs(error).mean():.4f} on the facing strip"
    assert np.abs(error).max() < 0.025, f"max abs error {np.abs(error).max():.4f} on the facing strip"


def test_inward_box_is_a_dark_room():
    """A closed box with inward normals (a room): receivers on its walls see only walls, shadowing from the front."""
    room = primitives.box(2.0, (0.0, 0.0, 0.0), subdivisions=8, inward=True)
    points, triangles, start = combine(room)
    disk, ray = compare(points, triangles, start, samples=256)
    np.testing.assert_allclose(ray, 0.0, atol=1e-6)
    # Walls are dark. The microbuffer's far footprints (equal-area ellipses that cannot tile a wall) leave a few
    # per cent of the cells between them uncovered; the receivers' own part is never "buried".
    assert np.median(disk) < 0.06 and np.percentile(disk, 90) < 0.08, np.percentile(disk, [50, 90])
    # Bunnell's sum needs the orientation: treated as an outward shell, the room would be wide open.
    summed, _ = compare(points, triangles, start, samples=4, visibility="sum")
    assert np.median(summed) < 0.02 and np.percentile(summed, 90) < 0.25, np.percentile(summed, [50, 90])
    back_only, _ = compare(points, triangles, start, samples=4, visibility="sum", emitter_side="back")
    assert back_only.mean() > 0.99, "treated as an outward shell, the room would be wide open"


def _corner_scene(rotation, translation):
    """A floor (z = 0, x in [0, 1]) meeting a closed box that stands on x < 0: the floor vertex at (0, 0.5, 0) lies
    on the foot of the box's x = 0 wall, so its normal (+z) lies in the wall's plane."""
    cells = 4
    u = np.linspace(0.0, 1.0, cells + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    floor = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    ids = np.arange(floor.shape[0]).reshape(cells + 1, cells + 1)
    quads = np.stack([ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]], axis=-1).reshape(-1, 4)
    floor_mesh = (floor, np.full(len(quads), 4), quads.ravel())
    box = primitives.box(1.0, (-0.5, 0.5, 0.5), subdivisions=4)
    points, triangles, start = combine(floor_mesh, box)
    points = (points @ rotation.T + translation).astype(np.float32)
    corner = int(np.flatnonzero((floor[:, 0] == 0.0) & (floor[:, 1] == 0.5))[0])
    return points, triangles, start, corner


@pytest.mark.parametrize("seed", range(6))
def test_receiver_on_the_foot_of_a_wall_reads_the_open_side(seed):
    """A receiver whose normal lies in the plane of a wall rising beside it (a box's inner corner) reads what the
    points of its own face next to it read: half the hemisphere is behind the wall, 0.5. Straight above the vertex
    the ray origin sits on the wall within float rounding, so either side could win from pose to pose; origins
    also step along the surface towards the receiver's own triangles (both the disk method and the ray tracer).
    Each seed turns and moves the scene, which changes the rounding."""
    rng = np.random.default_rng(seed)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    points, triangles, start, corner = _corner_scene(rotation, rng.uniform(-50.0, 50.0, size=3))
    disk = DiskOcclusion(triangles, points, start)
    accessibility, _ = disk.compute(points)
    position, normal, _ = disk.elements()
    steps = disk.surface_steps()
    np.testing.assert_allclose(np.linalg.norm(steps[corner]), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.sum(steps * normal, axis=1), 0.0, atol=1e-5, err_msg="steps lie along the surface")
    assert np.dot(steps[corner], rotation[:, 0]) > 0.8, "the step points into the floor, away from the wall"
    traced, _ = RayTracer(points, triangles).accessibility(
        position[[corner]], normal[[corner]], samples=1024, seed=seed, receiver_steps=steps[[corner]]
    )
    np.testing.assert_allclose(traced[0], 0.5, atol=0.04, err_msg="ray traced")
    np.testing.assert_allclose(accessibility[corner], 0.5, atol=0.04, err_msg="disk method")
    # The bake's ray-traced method takes the same steps (and the disk method's offset) by itself.
    baked = warp_ao.ambient_occlusion(
        points, np.full(len(triangles), 3), triangles.ravel(), method="raytrace", samples=1024, seed=seed
    )
    np.testing.assert_allclose(baked[corner], 0.5, atol=0.04, err_msg="ray-traced bake")

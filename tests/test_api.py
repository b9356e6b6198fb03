"""The array API: SkinnedMesh against UsdSkel's own skinning and the USD baker, and input validation."""

import numpy as np
import pytest

import warp_ao
from warp_ao.scenes import primitives

from .conftest import shared_path


def test_skinned_mesh_matches_usdskel_and_baker():
    """A SkinnedMesh built from CesiumMan's arrays skins like UsdSkel and bakes like the USD path."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    path = shared_path("assets", "characters", "CesiumMan.usdz")
    reader = StageReader(path)
    [mesh] = reader.scene.meshes
    skinned = warp_ao.SkinnedMesh(
        mesh.rest_points,
        mesh.face_vertex_counts,
        mesh.face_vertex_indices,
        mesh.skin.joint_indices,
        mesh.skin.joint_weights,
        joint_count=reader.scene.skeletons[0].joint_count,
        geom_bind_transform=mesh.skin.geom_bind_transform,
    )
    baker = FrameBaker(reader.scene)
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(mesh.path).GetParent())
    cache.Populate(root, Usd.PrimDefaultPredicate)
    [binding] = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    skel_query = cache.GetSkelQuery(binding.GetSkeleton())
    [query] = binding.GetSkinningTargets()
    for t in (1.0, 30.0):
        pose = reader.pose(t)
        # SkinnedMesh returns skeleton space (no skeleton transform): compare there.
        skinned_points = Vt.Vec3fArray.FromNumpy(mesh.rest_points)
        assert query.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(t), skinned_points, t)
        expected = np.array(skinned_points, dtype=np.float64)
        transforms = pose.skinning_transforms[0]
        got = skinned.points(transforms)
        size = np.linalg.norm(expected.max(axis=0) - expected.min(axis=0))
        np.testing.assert_allclose(got, expected, atol=1e-5 * size, err_msg=f"skinned points at frame {t:g}")
        accessibility, bent = skinned.occlusion(transforms)
        [(_, baked, _)] = baker.frame(pose)
        # Accessibility does not depend on a rigid placement; float32 rounding differs, nothing else. Rounding can
        # flip a hard choice (a leaf just at the near field's edge) at a handful of vertices, by one cell or so.
        diff = np.abs(accessibility - baked)
        assert np.mean(diff > 2e-3) < 2e-3 and diff.max() < 0.01, (f"AO at frame {t:g}", diff.max())
        np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-4)
    skinned.close()
    baker.close()
    assert UsdGeom.Mesh(stage.GetPrimAtPath(mesh.path))


def test_skinned_mesh_bends_into_contact():
    """A two-joint tube folded onto itself darkens where it folds (closed-form skinning transforms)."""
    points, counts, indices = primitives.uv_sphere(0.2, segments=16, rings=24)
    points = points * np.float32([1.0, 6.0, 1.0])  # a capsule-like rod along Y, from -1.2 to 1.2
    weights = np.clip((points[:, 1:2] + 0.3) / 0.6, 0.0, 1.0)
    joint_weights = np.concatenate([1.0 - weights, weights], axis=1)
    joint_indices = np.tile([0, 1], (len(points), 1))
    rod = warp_ao.SkinnedMesh(points, counts, indices, joint_indices, joint_weights, workers=1)

    def bend(degrees):
        a = np.radians(degrees)
        rotate = np.array([[1, 0, 0, 0], [0, np.cos(a), np.sin(a), 0], [0, -np.sin(a), np.cos(a), 0], [0, 0, 0, 1]])
        return np.stack([np.eye(4), rotate])

    straight = rod.ambient_occlusion(bend(0.0))
    folded = rod.ambient_occlusion(bend(170.0))
    rod.close()
    np.testing.assert_allclose(straight.min(), 1.0, atol=0.05, err_msg="a straight convex rod is nearly open")
    assert folded.min() < 0.5, "folding the rod onto itself must occlude"


@pytest.mark.parametrize(
    ("points", "counts", "indices", "message"),
    [
        (np.zeros((3, 2)), [3], [0, 1, 2], "shape"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [3], [0, 1, 2], "NaN"),
        (np.eye(3), [3], [0, 1, 5], "face_vertex_indices"),
        (np.eye(3), [4], [0, 1, 2], "sum"),
    ],
)
def test_ambient_occlusion_rejects_bad_arrays(points, counts, indices, message):
    with pytest.raises(warp_ao.InputError, match=message):
        warp_ao.ambient_occlusion(points, counts, indices)


@pytest.mark.parametrize("height", [1.0, 2.0])
def test_ambient_occlusion_takes_a_trimesh(height):
    """A trimesh.Trimesh is the same operand as its arrays, and under a sphere of radius R whose centre is h overhead
    a ground point's accessibility is the closed form 1 - (R/h)^2 (within the tessellations' 0.01)."""
    import trimesh

    from warp_ao.scene import triangulate

    ground_points, ground_counts, ground_indices = primitives.grid_plane(8.0, 16)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    points = np.concatenate([ground_points, ball.vertices + [0.0, height, 0.0]])
    faces = np.concatenate([triangulate(ground_counts, ground_indices), ball.faces + len(ground_points)])
    operand = trimesh.Trimesh(points, faces, process=False)
    got = warp_ao.ambient_occlusion(operand)
    expected = warp_ao.ambient_occlusion(points, np.full(len(faces), 3), faces.reshape(-1))
    np.testing.assert_array_equal(got, expected)
    centre = 8 * 17 + 8
    np.testing.assert_allclose(got[centre], 1.0 - (0.5 / height) ** 2, atol=0.01)
    with pytest.raises(warp_ao.InputError, match="carries its own faces"):
        warp_ao.ambient_occlusion(operand, np.full(len(faces), 3), faces.reshape(-1))
    with pytest.raises(warp_ao.InputError, match="pass face_vertex_counts"):
        warp_ao.ambient_occlusion(points)


def test_a_missing_device_is_an_input_error():
    """A device this process lacks (CI has no GPU) is named in a clear error, not Warp's internal one."""
    points, counts, indices = primitives.grid_plane(1.0, 3)
    with pytest.raises(warp_ao.InputError, match="device 'cuda:7' is not available here.*devices: cpu"):
        warp_ao.ambient_occlusion(points, counts, indices, device="cuda:7")
    n = len(points)
    with pytest.raises(warp_ao.InputError, match="device 'gpu7'"):
        warp_ao.SkinnedMesh(points, counts, indices, np.zeros((n, 1)), np.ones((n, 1)), device="gpu7")


def test_skinned_mesh_rejects_bad_influences():
    points, counts, indices = primitives.grid_plane(1.0, 3)
    n = len(points)
    with pytest.raises(warp_ao.InputError, match="joint_indices"):
        warp_ao.SkinnedMesh(points, counts, indices, np.zeros((n - 1, 1)), np.ones((n - 1, 1)))
    with pytest.raises(warp_ao.InputError, match="joint_weights"):
        warp_ao.SkinnedMesh(points, counts, indices, np.zeros((n, 2)), np.ones((n, 1)))
    mesh = warp_ao.SkinnedMesh(points, counts, indices, np.zeros((n, 1)), np.ones((n, 1)))
    with pytest.raises(warp_ao.InputError, match="NaN"):
        mesh.ambient_occlusion(np.full((1, 4, 4), np.nan))
    with pytest.raises(warp_ao.InputError, match="shape"):
        mesh.ambient_occlusion(np.eye(4)[None].repeat(3, axis=0))
    mesh.close()


def test_package_import_does_not_import_pxr():
    import subprocess
    import sys

    code = "import sys, warp_ao; assert not [m for m in sys.modules if m.startswith('pxr')], 'pxr imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)

"""Warp skinning (kernels/skinning.py) and the UsdSkel reader (warp_ao/usd/skel.py) against USD's own skinning.

References: ``UsdSkel.SkinPoints`` on random data; OpenUSD's baked baselines (``UsdSkel.BakeSkinning`` output);
``UsdSkel.SkinningQuery.ComputeSkinnedPoints`` (plus ``BlendShapeQuery.ComputeDeformedPoints``) on the test scenes
and the characters. Every comparison is in world space with a tolerance of 1e-5 of the mesh's bounding-box diagonal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import warp as wp
from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

from warp_ao import skinning
from warp_ao.kernels import skinning as skinning_kernels
from warp_ao.scene import BlendShapes, InputError
from warp_ao.usd.skel import SkelReader, read_joint_influences, read_skin_bindings

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
TESTENV = SHARED / "assets" / "usdskel-testenv"
CHARACTERS = SHARED / "assets" / "characters"

REL_TOL = 1e-5  # of the bounding-box diagonal


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not available (../shared is absent)")
    return path


def _size(points) -> float:
    p = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) if len(p) else 1.0


def _apply(points, matrix) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ m[:3, :3] + m[3, :3]


def _assert_world_close(actual, expected, size, what):
    np.testing.assert_allclose(
        np.asarray(actual, np.float64),
        np.asarray(expected, np.float64),
        rtol=0,
        atol=REL_TOL * size,
        err_msg=f"{what}: skinned points differ (size {size:.4g})",
    )


def _mesh_to_world(stage, path, time) -> np.ndarray:
    return np.array(UsdGeom.Xformable(stage.GetPrimAtPath(path)).ComputeLocalToWorldTransform(time))


def _skin_with_reader(stage, reader, data, path, time) -> np.ndarray:
    binding = reader.bindings[path]
    pose = reader.pose(time)
    out = data[path].skin(
        pose.skinning_transforms[binding.skeleton_index],
        pose.skeleton_to_world[binding.skeleton_index],
        pose.blend_shape_weights[path],
        mesh_to_world=_mesh_to_world(stage, path, time),
    )
    return out.numpy()


def _rest_points(stage, path) -> np.ndarray:
    pts = UsdGeom.PointBased(stage.GetPrimAtPath(path)).GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    return np.array(pts, dtype=np.float32).reshape(-1, 3)


def _skinning_data(stage, reader) -> dict[str, skinning.SkinningData]:
    return {
        path: skinning.SkinningData.from_binding(_rest_points(stage, path), b) for path, b in reader.bindings.items()
    }


def _usd_reference(stage, path, time) -> np.ndarray:
    """World points as UsdSkel computes them: blend shapes, ComputeSkinnedPoints, then the skeleton's transform."""
    prim = stage.GetPrimAtPath(path)
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root.Find(prim), Usd.TraverseInstanceProxies())
    query = cache.GetSkinningQuery(prim)
    skel = UsdSkel.BindingAPI(prim).GetInheritedSkeleton()
    skel_query = cache.GetSkelQuery(skel)
    points = UsdGeom.PointBased(prim).GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    anim = skel_query.GetAnimQuery()
    if query.HasBlendShapes() and anim and len(anim.ComputeBlendShapeWeights(time)):
        bsq = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(prim))
        weights = query.GetBlendShapeMapper().Remap(anim.ComputeBlendShapeWeights(time))
        sub_w, bs_idx, sub_idx = bsq.ComputeSubShapeWeights(weights)
        assert bsq.ComputeDeformedPoints(
            sub_w, bs_idx, sub_idx, bsq.ComputeBlendShapePointIndices(), bsq.ComputeSubShapePointOffsets(), points
        )
    if not query.HasJointInfluences():
        return _apply(np.array(points), _mesh_to_world(stage, path, time))
    assert query.ComputeSkinnedPoints(skel_query.ComputeSkinningTransforms(time), points, time)
    return _apply(np.array(points), skel.ComputeLocalToWorldTransform(time))


# ---------------------------------------------------------------------------------------------------------------
# Kernels against UsdSkel.SkinPoints on random data
# ---------------------------------------------------------------------------------------------------------------


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return np.array(Gf.Matrix3d().SetRotate(Gf.Quatd(q[0], Gf.Vec3d(*q[1:]))))


def _random_joints(rng, count, kind) -> np.ndarray:
    xf = np.zeros((count, 4, 4))
    for j in range(count):
        a = _random_rotation(rng)
        if kind == "uniform_scale":
            a = a * rng.uniform(0.5, 2.0)
        elif kind == "nonuniform_scale":
            a = np.diag(rng.uniform(0.5, 2.0, 3)) @ a
        elif kind == "shear":
            a = (np.eye(3) + 0.3 * rng.normal(size=(3, 3))) @ a
        elif kind == "mirrored" and j % 2:
            a = np.diag([-1.0, 1.0, 1.0]) @ a
        elif kind == "singular" and j == 0:
            a = np.diag([0.0, 1.0, 1.0]) @ a
        xf[j, :3, :3] = a
        xf[j, 3, :3] = rng.normal(size=3) * 2.0
        xf[j, 3, 3] = 1.0
    return xf


JOINT_KINDS = ["rigid", "uniform_scale", "nonuniform_scale", "shear", "mirrored", "singular"]


@pytest.mark.parametrize("method", skinning.SKINNING_METHODS)
@pytest.mark.parametrize("kind", JOINT_KINDS)
@pytest.mark.parametrize("normalized", [True, False], ids=["normalized", "raw_weights"])
def test_skin_points_match_usdskel_skinpoints(method, kind, normalized):
    rng = np.random.default_rng(7)
    joint_count, point_count, k = 6, 257, 4
    xforms = _random_joints(rng, joint_count, kind)
    geom_bind = np.eye(4)
    geom_bind[:3, :3] = _random_rotation(rng) * 1.3
    geom_bind[3, :3] = [0.5, -1.0, 2.0]
    to_world = np.eye(4)
    to_world[:3, :3] = _random_rotation(rng) * 0.7
    to_world[3, :3] = [10.0, -3.0, 4.0]
    points = rng.normal(size=(point_count, 3)).astype(np.float32)
    indices = rng.integers(0, joint_count, size=(point_count, k)).astype(np.int32)
    weights = rng.uniform(0.0, 1.0, size=(point_count, k)).astype(np.float32)
    weights[:, -1] = 0.0  # unused slots are common
    if normalized:
        weights /= weights.sum(axis=1, keepdims=True)

    ref = Vt.Vec3fArray.FromNumpy(points)
    assert UsdSkel.SkinPoints(
        method,
        Gf.Matrix4d(*geom_bind.ravel()),
        Vt.Matrix4dArray.FromNumpy(xforms),
        Vt.IntArray.FromNumpy(indices.ravel()),
        Vt.FloatArray.FromNumpy(weights.ravel()),
        k,
        ref,
    )
    expected = _apply(np.array(ref), to_world)
    out = skinning.skin_points(points, indices, weights, geom_bind, xforms, to_world, method=method).numpy()
    _assert_world_close(out, expected, _size(expected), f"{method}/{kind}")


@pytest.mark.parametrize("kind", JOINT_KINDS[:-1])
def test_dual_quaternion_joints_reconstruct_matrices(kind):
    rng = np.random.default_rng(3)
    xforms = _random_joints(rng, 8, kind)
    real, dual, scale, has_scale = skinning.dual_quaternion_joints(xforms)
    assert has_scale == (kind != "rigid"), f"{kind}: has_scale flag"
    for j, m in enumerate(xforms):
        q = Gf.Quatd(real[j, 3], Gf.Vec3d(*real[j, :3]))
        rot = np.array(Gf.Matrix3d().SetRotate(q))
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12, err_msg=f"{kind}: rotation is proper")
        np.testing.assert_allclose(
            scale[j].astype(np.float64) @ rot,
            m[:3, :3],
            atol=1e-6,
            err_msg=f"{kind}: scale @ rotation reproduces joint {j}",
        )
        np.testing.assert_allclose(scale[j], scale[j].T, atol=1e-6, err_msg=f"{kind}: scale/shear is symmetric")
        dq = Gf.DualQuatd(q, Gf.Vec3d(*m[3, :3]))
        np.testing.assert_allclose(
            [*dq.GetDual().GetImaginary(), dq.GetDual().GetReal()],
            dual[j],
            atol=1e-12,
            err_msg=f"{kind}: dual part of joint {j} equals GfDualQuatd(q, t)",
        )


def test_blend_shapes_match_sequential_sum():
    rng = np.random.default_rng(11)
    point_count, subshape_count = 50, 5
    rest = rng.normal(size=(point_count, 3)).astype(np.float32)
    sizes = [0, 20, 35, 50, 7]  # a null shape, sparse shapes with repeated points, a dense one
    idx = [rng.integers(0, point_count, n) if n != point_count else np.arange(point_count) for n in sizes]
    off = [rng.normal(size=(n, 3)).astype(np.float32) for n in sizes]
    shapes = BlendShapes(
        np.concatenate(idx).astype(np.int32),
        np.concatenate(off),
        np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32),
    )
    weights = np.array([0.3, -0.7, 1.2, 0.5, 5e-7], dtype=np.float32)  # the last is below UsdSkel's 1e-6 cut-off
    expected = rest.copy()
    for s in range(subshape_count):
        if abs(weights[s]) >= 1e-6:
            for i, o in zip(idx[s], off[s], strict=True):
                expected[i] += weights[s] * o
    mesh_to_world = np.diag([2.0, 2.0, 2.0, 1.0])
    mesh_to_world[3, :3] = [1.0, 2.0, 3.0]
    data = skinning.SkinningData(
        rest,
        np.zeros((point_count, 0), np.int32),
        np.zeros((point_count, 0), np.float32),
        np.eye(4),
        blend_shapes=shapes,
    )
    assert not data.has_joints
    out = data.skin(None, None, weights, mesh_to_world=mesh_to_world).numpy()
    _assert_world_close(out, _apply(expected, mesh_to_world), _size(expected), "blend shapes only")
    # The same offsets applied before joint skinning (one joint, identity), world transform applied after.
    data = skinning.SkinningData(
        rest,
        np.zeros((point_count, 1), np.int32),
        np.ones((point_count, 1), np.float32),
        np.eye(4),
        blend_shapes=shapes,
    )
    out = data.skin(np.eye(4)[None], mesh_to_world, weights).numpy()
    _assert_world_close(out, _apply(expected, mesh_to_world), _size(expected), "blend shapes then LBS")


def test_transform_points_and_reused_output():
    rng = np.random.default_rng(5)
    points = rng.normal(size=(100, 3)).astype(np.float32)
    m = np.eye(4)
    m[:3, :3] = _random_rotation(rng) * 1.5
    m[3, :3] = [4.0, 5.0, -6.0]
    out = wp.empty(100, dtype=wp.vec3)
    result = skinning_kernels.transform_points(wp.array(points, dtype=wp.vec3), m, out=out)
    assert result is out
    _assert_world_close(out.numpy(), _apply(points, m), _size(points), "transform_points")


def test_transform_mesh_points_gives_each_mesh_its_own_matrix():
    """Three meshes' points, each by its own affine matrix, land where their targets say (here in reverse order)."""
    rng = np.random.default_rng(6)
    counts = [7, 1, 12]
    points = rng.normal(size=(sum(counts), 3)).astype(np.float32)
    matrices = np.tile(np.eye(4), (3, 1, 1))
    for m in matrices:
        m[:3, :3] = _random_rotation(rng) * rng.uniform(0.5, 2.0)
        m[3, :3] = rng.normal(size=3) * 10.0
    mesh = np.repeat(np.arange(3), counts).astype(np.int32)
    target = np.arange(len(points))[::-1].astype(np.int32)
    out = wp.zeros(len(points), dtype=wp.vec3)
    skinning_kernels.transform_mesh_points(
        wp.array(points, dtype=wp.vec3), wp.array(mesh, dtype=wp.int32), wp.array(target, dtype=wp.int32), matrices,
        out=out,
    )  # fmt: skip
    expected = np.empty_like(points, dtype=np.float64)
    for k in range(3):
        expected[target[mesh == k]] = _apply(points[mesh == k], matrices[k])
    _assert_world_close(out.numpy(), expected, _size(points), "transform_mesh_points")


@pytest.mark.parametrize("method", skinning.SKINNING_METHODS)
def test_replayed_skinning_launch_sees_each_frame(method):
    """A SkinningData packs its launch on the first frame and replays it while the arrays are the same (a baker's
    output slice): each later frame, with new transforms, equals a fresh instance's result bit for bit, also when the
    output slice object is new each frame."""
    rng = np.random.default_rng(23)
    count, joints = 200, 5
    rest = rng.normal(size=(count, 3)).astype(np.float32)
    indices = rng.integers(0, joints, size=(count, 2)).astype(np.int32)
    weights = rng.uniform(0.1, 1.0, size=(count, 2)).astype(np.float32)
    weights /= weights.sum(axis=1, keepdims=True)
    data = skinning.SkinningData(rest, indices, weights, np.eye(4), method=method)
    points = wp.zeros(count + 10, dtype=wp.vec3)
    for frame in range(3):
        xforms = _random_joints(rng, joints, "rigid")
        world = np.eye(4)
        world[3, :3] = rng.normal(size=3)
        got = data.skin(xforms, world, out=points[5 : 5 + count]).numpy()
        fresh = skinning.SkinningData(rest, indices, weights, np.eye(4), method=method).skin(xforms, world).numpy()
        np.testing.assert_array_equal(got, fresh, err_msg=f"frame {frame}")


def test_skin_rejects_too_few_transforms():
    data = skinning.SkinningData(
        np.zeros((2, 3), np.float32), np.array([[0], [3]], np.int32), np.ones((2, 1), np.float32), np.eye(4)
    )
    with pytest.raises(ValueError, match="joint 3"):
        data.skin(np.tile(np.eye(4), (2, 1, 1)), np.eye(4))


# ---------------------------------------------------------------------------------------------------------------
# Reader on small in-memory stages
# ---------------------------------------------------------------------------------------------------------------


def _make_stage(
    *,
    indices,
    weights,
    element_size,
    interpolation="vertex",
    joints=None,
    method="classicLinear",
    typeless_parent=False,
    nan_rotation=False,
    skel_root=True,
):
    """SkelRoot (translated) with a 3-joint animated skeleton and a 4-point mesh bound to it."""
    stage = Usd.Stage.CreateInMemory()
    root = UsdSkel.Root.Define(stage, "/Root") if skel_root else UsdGeom.Xform.Define(stage, "/Root")
    UsdGeom.Xformable(root).AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 10.0))
    skel = UsdSkel.Skeleton.Define(stage, "/Root/Skel")
    skel.GetJointsAttr().Set(["a", "a/b", "a/b/c"])
    bind = [Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(x, 0, 0)) for x in (0.0, 1.0, 2.0)]
    skel.GetBindTransformsAttr().Set(Vt.Matrix4dArray(bind))
    local = [Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(x, 0, 0)) for x in (0.0, 1.0, 1.0)]
    skel.GetRestTransformsAttr().Set(Vt.Matrix4dArray(local))
    anim = UsdSkel.Animation.Define(stage, "/Root/Skel/Anim")
    anim.GetJointsAttr().Set(["a", "a/b", "a/b/c"])
    anim.GetTranslationsAttr().Set(Vt.Vec3fArray([(0, 2, 0), (1, 0, 0), (1, 0, 0)]))
    bend = Gf.Quatf(float("nan"), 0, 0, 0) if nan_rotation else Gf.Quatf(0.9238795, 0, 0, 0.3826834)
    anim.GetRotationsAttr().Set(Vt.QuatfArray([Gf.Quatf(1), bend, bend]), 1.0)
    anim.GetScalesAttr().Set(Vt.Vec3hArray([(1, 1, 1), (1, 1.5, 1), (1, 1, 1)]))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    UsdSkel.BindingAPI.Apply(root.GetPrim()).CreateSkeletonRel().SetTargets([skel.GetPath()])
    parent = "/Root"
    if typeless_parent:
        stage.DefinePrim("/Root/Group")  # no type: UsdSkel does not look below it
        parent = "/Root/Group"
    mesh = UsdGeom.Mesh.Define(stage, f"{parent}/Mesh")
    mesh.AddTranslateOp().Set(Gf.Vec3d(5.0, 0.0, 0.0))  # ignored by skinning: skinned points are in skel space
    mesh.GetPointsAttr().Set(Vt.Vec3fArray([(0, 0, 0), (1, 0, 0), (2, 0.5, 0), (2.5, -0.5, 0.2)]))
    mesh.GetFaceVertexCountsAttr().Set([4])
    mesh.GetFaceVertexIndicesAttr().Set([0, 1, 2, 3])
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateJointIndicesPrimvar(interpolation == "constant", element_size).Set(indices)
    binding.CreateJointWeightsPrimvar(interpolation == "constant", element_size).Set(weights)
    binding.CreateSkinningMethodAttr().Set(method)
    if joints is not None:
        binding.CreateJointsAttr().Set(joints)
    return stage, str(mesh.GetPath())


SYNTHETIC_VALID = [
    # (id, indices, weights, element size, interpolation, skel:joints)
    ("vertex", [0, 1, 1, 2, 2, 1, 2, 0], [1, 0, 0.5, 0.5, 0.75, 0.25, 1, 0], 2, "vertex", None),
    ("raw_weights", [0, 1, 1, 2, 2, 1, 2, 0], [2, 1, 0.5, 0.25, 3, 0, 0.1, 0.2], 2, "vertex", None),
    ("skel_joints", [1, 0, 0, 1, 1, 1, 0, 0], [0.6, 0.4, 1, 0, 0.5, 0.5, 0.3, 0.7], 2, "vertex", ["a/b/c", "a/b"]),
    ("rigid", [0, 2], [0.25, 0.75], 2, "constant", None),
    ("rigid_skel_joints", [0], [1], 1, "constant", ["a/b/c"]),
]


@pytest.mark.parametrize("method", skinning.SKINNING_METHODS)
@pytest.mark.parametrize(
    ("case", "indices", "weights", "k", "interp", "joints"), SYNTHETIC_VALID, ids=[c[0] for c in SYNTHETIC_VALID]
)
def test_reader_matches_compute_skinned_points(method, case, indices, weights, k, interp, joints):
    stage, path = _make_stage(
        indices=indices, weights=weights, element_size=k, interpolation=interp, joints=joints, method=method
    )
    reader = SkelReader(stage)
    assert list(reader.bindings) == [path] and not reader.skipped, case
    binding = reader.bindings[path]
    assert binding.joint_indices.shape == (4, k) and binding.method == method, case
    data = _skinning_data(stage, reader)
    for time in (1.0, 2.0):
        expected = _usd_reference(stage, path, time)
        _assert_world_close(
            _skin_with_reader(stage, reader, data, path, time), expected, _size(expected), f"{case}/{method} t={time}"
        )


def test_reader_normalize_weights_option():
    stage, path = _make_stage(indices=[0, 1] * 4, weights=[2, 2, 1, 3, 0, 0, 5, 0], element_size=2)
    weights = SkelReader(stage, normalize_weights=True).bindings[path].joint_weights
    np.testing.assert_allclose(
        weights,
        [[0.5, 0.5], [0.25, 0.75], [0, 0], [1, 0]],
        atol=1e-7,
        err_msg="normalised weights (zero rows stay zero)",
    )
    raw = SkelReader(stage).bindings[path].joint_weights
    np.testing.assert_array_equal(raw[0], [2, 2], err_msg="weights are kept as authored by default")


@pytest.mark.parametrize(
    ("case", "kwargs", "reason"),
    [
        ("typeless_parent", dict(typeless_parent=True), "below a typeless prim"),
        ("no_skel_root", dict(skel_root=False), "no SkelRoot ancestor"),
    ],
)
def test_meshes_usdskel_does_not_skin(case, kwargs, reason):
    stage, path = _make_stage(indices=[0] * 4, weights=[1] * 4, element_size=1, **kwargs)
    if kwargs.get("skel_root", True):
        cache = UsdSkel.Cache()
        cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/Root")), Usd.TraverseInstanceProxies())
        assert not cache.GetSkinningQuery(stage.GetPrimAtPath(path)), f"{case}: UsdSkel itself ignores the mesh"
    reader = SkelReader(stage)
    assert path not in reader.bindings and not reader.skeletons, case
    assert reason in reader.skipped[path], reader.skipped


BAD_INPUTS = [
    ("size", dict(indices=[0, 1, 2], weights=[1, 1, 1], element_size=1), "expected point count 4"),
    ("index", dict(indices=[0, 1, 3, 0], weights=[1, 1, 1, 1], element_size=1), "joint index 3 out of range"),
    ("negative", dict(indices=[0, -1, 0, 0], weights=[1, 1, 1, 1], element_size=1), "joint index -1"),
    ("nan_weight", dict(indices=[0, 1, 2, 0], weights=[1, float("nan"), 1, 1], element_size=1), "NaN"),
    ("unknown_joint", dict(indices=[0, 0, 0, 0], weights=[1, 1, 1, 1], element_size=1, joints=["nope"]), "'nope'"),
    ("method", dict(indices=[0, 0, 0, 0], weights=[1, 1, 1, 1], element_size=1, method="spline"), "spline"),
]


@pytest.mark.parametrize(("case", "kwargs", "message"), BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_reader_rejects_bad_influences(case, kwargs, message):
    stage, path = _make_stage(**kwargs)
    with pytest.raises(InputError, match=message) as info:
        SkelReader(stage)
    assert path in str(info.value) and "\n" not in str(info.value), case


def test_pose_rejects_non_finite_transforms():
    stage, _ = _make_stage(indices=[0] * 4, weights=[1] * 4, element_size=1, nan_rotation=True)
    reader = SkelReader(stage)
    with pytest.raises(InputError, match="/Root/Skel"):
        reader.pose(1.0)


# ---------------------------------------------------------------------------------------------------------------
# OpenUSD's usdSkel test scenes
# ---------------------------------------------------------------------------------------------------------------

BASELINE_FRAMES = {
    "lbs": [1, 5, 10, 15, 20, 30],
    "dqs": [1, 5, 10, 15, 20, 30],
    "blendshapes": [1, 10, 33, 66, 100, 131],
}
BASELINE_EXTRA = {"lbs": ["/Root/Curves"], "dqs": ["/Root/Curves"], "blendshapes": []}


@pytest.mark.parametrize("scene", sorted(BASELINE_FRAMES))
def test_against_baked_baseline(scene):
    stage = Usd.Stage.Open(str(_require(TESTENV / f"{scene}.usda")))
    baseline = Usd.Stage.Open(str(_require(TESTENV / f"baseline_{scene}.baked.usda")))
    meshes = [
        str(p.GetPath())
        for p in stage.Traverse()
        if p.IsA(UsdGeom.Mesh) and not str(p.GetPath()).startswith("/GroundTruth")
    ]
    reader = SkelReader(stage, meshes + BASELINE_EXTRA[scene])
    assert sorted(reader.bindings) == sorted(meshes + BASELINE_EXTRA[scene]), reader.skipped
    data = _skinning_data(stage, reader)
    for path in reader.bindings:
        baked = UsdGeom.PointBased(baseline.GetPrimAtPath(path))
        for time in BASELINE_FRAMES[scene]:
            expected = _apply(np.array(baked.GetPointsAttr().Get(time)), _mesh_to_world(baseline, path, time))
            _assert_world_close(
                _skin_with_reader(stage, reader, data, path, time),
                expected,
                _size(expected),
                f"{scene} {path} t={time}",
            )


@pytest.mark.parametrize("scene", ["lbs", "dqs"])
def test_rigid_prims_against_baked_transforms(scene):
    """Sphere/Cube/Cylinder use constant influences (one with skel:joints); BakeSkinning writes their xform."""
    stage = Usd.Stage.Open(str(_require(TESTENV / f"{scene}.usda")))
    baseline = Usd.Stage.Open(str(_require(TESTENV / f"baseline_{scene}.baked.usda")))
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float32)
    paths = ["/Root/Sphere", "/Root/Cube", "/Root/Cylinder"]
    reader = SkelReader(stage, paths, point_counts={p: len(corners) for p in paths})
    for path in paths:
        binding = reader.bindings[path]
        data = skinning.SkinningData.from_binding(corners, binding)
        for time in (1, 12, 30):
            pose = reader.pose(time)
            out = data.skin(pose.skinning_transforms[0], pose.skeleton_to_world[0]).numpy()
            expected = _apply(corners, _mesh_to_world(baseline, path, time))
            _assert_world_close(out, expected, _size(expected), f"{scene} {path} t={time}")


@pytest.mark.parametrize("scene", ["lbs", "dqs", "blendshapes", "blendshapesWithNormals"])
def test_against_compute_skinned_points(scene):
    stage = Usd.Stage.Open(str(_require(TESTENV / f"{scene}.usda")))
    reader = SkelReader(stage)
    assert reader.bindings and not reader.skipped, reader.skipped
    data = _skinning_data(stage, reader)
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    for path in reader.bindings:
        for time in np.linspace(start, end, 5):
            expected = _usd_reference(stage, path, time)
            _assert_world_close(
                _skin_with_reader(stage, reader, data, path, time),
                expected,
                _size(expected),
                f"{scene} {path} t={time}",
            )


def test_blendshapes_sub_shapes_and_weights():
    stage = Usd.Stage.Open(str(_require(TESTENV / "blendshapes.usda")))
    reader = SkelReader(stage)
    binding = reader.bindings["/TestPlane/Mesh"]
    assert binding.joint_indices.shape[1] == 0, "blend shapes only: no joint influences"
    # 6 shapes: primary + null each, plus the inbetweens of targetC (2), targetD, targetE and targetF.
    assert binding.blend_shapes.subshape_count == 17
    weights = reader.pose(10).blend_shape_weights["/TestPlane/Mesh"]
    assert weights.shape == (17,) and np.count_nonzero(weights) == 2, "targetC at 0.9 lies between 2 sub-shapes"


def test_blendshapes_against_ground_truth_mesh():
    """blendshapes.usda carries an independently authored /GroundTruth/Mesh with the expected points per frame."""
    stage = Usd.Stage.Open(str(_require(TESTENV / "blendshapes.usda")))
    reader = SkelReader(stage)
    data = _skinning_data(stage, reader)
    truth = UsdGeom.Mesh(stage.GetPrimAtPath("/GroundTruth/Mesh")).GetPointsAttr()
    for time in (1, 9, 40, 77, 131):
        expected = np.array(truth.Get(time), dtype=np.float64)
        _assert_world_close(
            _skin_with_reader(stage, reader, data, "/TestPlane/Mesh", time),
            expected,
            _size(expected),
            f"GroundTruth t={time}",
        )


JOINT_INFLUENCE_ERRORS = [
    # (prim, what UsdSkel does, message) -- "skip": UsdSkel's skinning query drops the influences (no skinning);
    # "error": the query keeps them but UsdSkel cannot compute them, so skinning fails.
    ("MismatchedInterpolation", "skip", "interpolation 'constant' != jointWeights 'vertex'"),
    ("InvalidInterpolation1", "skip", "'uniform' is neither"),
    ("InvalidInterpolation2", "skip", "'varying' is neither"),
    ("MismatchedElementSize", "skip", "elementSize 3 != jointWeights elementSize 4"),
    ("InvalidElementSize", "skip", "elementSize -1"),
    ("MismatchedArraySize", "error", "jointIndices has 3 entries but jointWeights has 1"),
    ("InvalidArraySize1", "error", "not a multiple of elementSize 2"),
    ("InvalidArraySize2", "error", "exactly elementSize = 2 entries, found 4"),
]


@pytest.mark.parametrize(
    ("name", "outcome", "message"), JOINT_INFLUENCE_ERRORS, ids=[c[0] for c in JOINT_INFLUENCE_ERRORS]
)
def test_joint_influence_error_cases(name, outcome, message):
    stage = Usd.Stage.Open(str(_require(TESTENV / "jointInfluences.usda")))
    path = f"/JointInfluences/ErrorCases/{name}"
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/JointInfluences")), Usd.TraverseInstanceProxies())
    query = cache.GetSkinningQuery(stage.GetPrimAtPath(path))
    if outcome == "skip":
        assert not query.HasJointInfluences(), f"{name}: UsdSkel drops the influences"
        reader = SkelReader(stage, [path])
        assert path not in reader.bindings and message in reader.skipped[path], reader.skipped
    else:
        assert query.HasJointInfluences() and query.ComputeJointInfluences() is None, f"{name}: UsdSkel fails"
        with pytest.raises(InputError, match=message) as info:
            SkelReader(stage, [path])
        assert str(info.value).startswith(path), name


@pytest.mark.parametrize(
    ("name", "point_count"), [("RigidWeights", 3), ("NonRigidWeights", 2), ("NonRigidWeightsDQ", 2)]
)
def test_joint_influence_valid_cases(name, point_count):
    stage = Usd.Stage.Open(str(_require(TESTENV / "jointInfluences.usda")))
    path = f"/JointInfluences/{name}"
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(stage.GetPrimAtPath("/JointInfluences")), Usd.TraverseInstanceProxies())
    query = cache.GetSkinningQuery(stage.GetPrimAtPath(path))
    expected_i, expected_w = query.ComputeVaryingJointInfluences(point_count)
    indices, weights = read_joint_influences(query, point_count, path)
    np.testing.assert_array_equal(indices.ravel(), np.array(expected_i), err_msg=f"{name} indices")
    np.testing.assert_array_equal(weights.ravel(), np.array(expected_w), err_msg=f"{name} weights (not normalised)")
    # The meshes have no points and /Skel1 has no joints: as a whole scene they cannot be skinned.
    with pytest.raises(InputError, match=path):
        SkelReader(stage, [path])


# ---------------------------------------------------------------------------------------------------------------
# Characters
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["CesiumMan", "RiggedFigure", "RiggedSimple"])
def test_characters_against_compute_skinned_points(name):
    stage = Usd.Stage.Open(str(_require(CHARACTERS / f"{name}.usdz")))
    skeletons, bindings = read_skin_bindings(stage)
    assert len(skeletons) == 1 and len(bindings) == 1
    reader = SkelReader(stage)
    data = _skinning_data(stage, reader)
    (path,) = reader.bindings
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    for time in np.linspace(start, end, 4):
        expected = _usd_reference(stage, path, time)
        _assert_world_close(
            _skin_with_reader(stage, reader, data, path, time), expected, _size(expected), f"{name} t={time}"
        )


@pytest.mark.parametrize("name", ["CesiumMan", "RiggedSimple"])
def test_characters_dual_quaternion_against_skinpoints(name):
    """The characters' real joint transforms, skinned with DQS, against UsdSkel.SkinPoints."""
    stage = Usd.Stage.Open(str(_require(CHARACTERS / f"{name}.usdz")))
    reader = SkelReader(stage)
    ((path, binding),) = reader.bindings.items()
    rest = _rest_points(stage, path)
    data = skinning.SkinningData(
        rest, binding.joint_indices, binding.joint_weights, binding.geom_bind_transform, method="dualQuaternion"
    )
    k = binding.joint_indices.shape[1]
    for time in np.linspace(stage.GetStartTimeCode(), stage.GetEndTimeCode(), 3):
        pose = reader.pose(time)
        ref = Vt.Vec3fArray.FromNumpy(rest)
        assert UsdSkel.SkinPoints(
            "dualQuaternion",
            Gf.Matrix4d(*binding.geom_bind_transform.ravel()),
            Vt.Matrix4dArray.FromNumpy(pose.skinning_transforms[0]),
            Vt.IntArray.FromNumpy(binding.joint_indices.ravel()),
            Vt.FloatArray.FromNumpy(binding.joint_weights.ravel()),
            k,
            ref,
        )
        expected = _apply(np.array(ref), pose.skeleton_to_world[0])
        out = data.skin(pose.skinning_transforms[0], pose.skeleton_to_world[0]).numpy()
        _assert_world_close(out, expected, _size(expected), f"{name} DQS t={time}")

"""Scene generators: the skinned demo (skinning, contact, stage layout) and the analytic primitives."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdSkel, Vt  # noqa: E402

from warp_ao.scene import triangulate  # noqa: E402
from warp_ao.scenes import demo, primitives  # noqa: E402

# --- Geometry helpers (numpy only) -------------------------------------------------------------------------


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact distance from points to triangles, pairwise over broadcast shapes [..., 3] (Ericson, RTCD 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def on_segment(x, y):
        t = np.clip(((p - x) * (y - x)).sum(-1) / np.maximum(((y - x) ** 2).sum(-1), 1e-30), 0.0, 1.0)
        return np.linalg.norm(x + (y - x) * t[..., None] - p, axis=-1)

    edges = np.minimum(np.minimum(on_segment(a, b), on_segment(a, c)), on_segment(b, c))
    denom = va + vb + vc
    inside = (va >= 0) & (vb >= 0) & (vc >= 0) & (denom > 0)
    safe = np.where(denom > 0, denom, 1.0)
    foot = a + ab * (vb / safe)[..., None] + ac * (vc / safe)[..., None]
    return np.where(inside, np.linalg.norm(foot - p, axis=-1), edges)


def distance_to_mesh(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to a triangle soup, float64 shape [N].

    Bounding-sphere pruning: a triangle whose centroid lies ``r`` away and whose vertices lie within ``R`` of the
    centroid is at least ``r - R`` and at most ``r + R`` away, so only triangles whose lower bound beats the best
    upper bound are evaluated exactly.

    Args:
        points: Query points, shape [N, 3].
        tris: Triangle corners, shape [T, 3, 3].
    """
    points = np.asarray(points, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.float64)
    chunk = max(1, 2_000_000 // max(len(tris), 1))  # bound the [points, triangles] temporaries
    if len(points) > chunk:
        return np.concatenate([distance_to_mesh(points[i : i + chunk], tris) for i in range(0, len(points), chunk)])
    centroid = tris.mean(axis=1)
    radius = np.linalg.norm(tris - centroid[:, None], axis=-1).max(axis=1)
    d2 = (points**2).sum(1)[:, None] + (centroid**2).sum(1)[None, :] - 2.0 * points @ centroid.T
    dc = np.sqrt(np.maximum(d2, 0.0))
    upper = (dc + radius).min(axis=1)
    pi, ti = np.nonzero(dc - radius <= upper[:, None])
    d = point_triangle_distance(points[pi], tris[ti, 0], tris[ti, 1], tris[ti, 2])
    out = np.full(len(points), np.inf)
    np.minimum.at(out, pi, d)
    return out


def winding_number(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed, outward triangle mesh at each point (1 inside, 0 outside)."""
    chunk = max(1, 1_000_000 // max(len(tris), 1))
    if len(points) > chunk:
        return np.concatenate([winding_number(points[i : i + chunk], tris) for i in range(0, len(points), chunk)])
    a = tris[None, :, 0] - points[:, None]
    b = tris[None, :, 1] - points[:, None]
    c = tris[None, :, 2] - points[:, None]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = (a * np.cross(b, c)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (a * c).sum(-1) * lb + (b * c).sum(-1) * la
    return (2.0 * np.arctan2(det, den)).sum(axis=1) / (4.0 * np.pi)


def edge_use_counts(counts: np.ndarray, indices: np.ndarray) -> Counter:
    """How many faces use each undirected edge."""
    uses: Counter = Counter()
    start = 0
    for n in counts:
        face = indices[start : start + n]
        for k in range(n):
            uses[tuple(sorted((int(face[k]), int(face[(k + 1) % n]))))] += 1
        start += n
    return uses


def directed_edges_unique(counts: np.ndarray, indices: np.ndarray) -> bool:
    """True when no directed edge repeats: every shared edge is walked once each way (consistent winding)."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    nxt = np.arange(len(indices)) + 1
    ends = starts + counts
    nxt[ends - 1] = starts
    pairs = np.stack([indices, indices[nxt]], axis=1)
    return len(np.unique(pairs, axis=0)) == len(pairs)


# --- Demo: stage fixture -----------------------------------------------------------------------------------


class SkinnedDemo:
    """The demo stage opened with UsdSkel: rest topology and skinned points per mesh and frame."""

    def __init__(self, path):
        self.stage = Usd.Stage.Open(str(path))
        self.cache = UsdSkel.Cache()
        root = UsdSkel.Root(self.stage.GetPrimAtPath(demo.FIGURE_PATH))
        self.cache.Populate(root, Usd.TraverseInstanceProxies())
        self.bindings = self.cache.ComputeSkelBindings(root, Usd.TraverseInstanceProxies())
        self.skel_query = self.cache.GetSkelQuery(self.bindings[0].GetSkeleton())
        self.targets = {str(q.GetPrim().GetPath()): q for b in self.bindings for q in b.GetSkinningTargets()}
        self.rest = {}
        self.tris = {}
        for path in self.targets:
            mesh = UsdGeom.Mesh(self.stage.GetPrimAtPath(path))
            self.rest[path] = np.array(mesh.GetPointsAttr().Get(), dtype=np.float32)
            counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
            self.tris[path] = triangulate(counts, np.array(mesh.GetFaceVertexIndicesAttr().Get()))
        self._skinned = {}

    @property
    def frames(self) -> list[int]:
        return list(range(int(self.stage.GetStartTimeCode()), int(self.stage.GetEndTimeCode()) + 1))

    def skinned(self, path: str, frame: int) -> np.ndarray:
        """Skinned points in skeleton space, float64 shape [P, 3]."""
        key = (path, frame)
        if key not in self._skinned:
            xforms = self.skel_query.ComputeSkinningTransforms(frame)
            points = Vt.Vec3fArray.FromNumpy(self.rest[path])
            assert self.targets[path].ComputeSkinnedPoints(xforms, points, frame), f"{path} did not skin at {frame}"
            self._skinned[key] = np.array(points, dtype=np.float64)
        return self._skinned[key]

    def triangles(self, path: str, frame: int) -> np.ndarray:
        return self.skinned(path, frame)[self.tris[path]]


@pytest.fixture(scope="module")
def demo_path(tmp_path_factory):
    return demo.write_demo(tmp_path_factory.mktemp("demo") / "demo.usda", frames=48, detail=1.0)


@pytest.fixture(scope="module")
def skinned_demo(demo_path):
    return SkinnedDemo(demo_path)


# --- Demo: stage layout ------------------------------------------------------------------------------------


def test_demo_stage_metadata_and_layout(demo_path):
    stage = Usd.Stage.Open(str(demo_path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (1.0, 48.0, 24.0)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert {str(p.GetPath()) for p in meshes} == {
        demo.GROUND_PATH,
        demo.TORSO_PATH,
        demo.HEAD_PATH,
        *demo.LIMB_PATHS.values(),
    }
    for prim in meshes:  # every ancestor below the pseudo-root is typed (UsdSkel skips typeless parents)
        parent = prim.GetParent()
        while not parent.IsPseudoRoot():
            assert parent.GetTypeName(), f"{parent.GetPath()} is typeless"
            parent = parent.GetParent()
    ground = stage.GetPrimAtPath(demo.GROUND_PATH)
    ancestor = ground.GetParent()
    while not ancestor.IsPseudoRoot():
        assert not ancestor.IsA(UsdSkel.Root), "the ground must not be under the SkelRoot"
        ancestor = ancestor.GetParent()
    assert not UsdSkel.BindingAPI(ground).GetJointIndicesPrimvar().HasAuthoredValue()
    # Figure height about 1.8 units.
    bbox = UsdGeom.BBoxCache(1, [UsdGeom.Tokens.default_]).ComputeWorldBound(stage.GetPrimAtPath("/World/Figure/Body"))
    size = bbox.ComputeAlignedRange().GetSize()
    assert 1.7 < size[1] < 1.9, f"figure height {size[1]}"


def test_demo_skeleton_and_animation(skinned_demo):
    skel = skinned_demo.skel_query.GetSkeleton()
    joints = list(skel.GetJointsAttr().Get())
    for name in ("root", "spine", "chest", "neck", "head", "shoulder_L", "elbow_L", "wrist_L", "hip_R", "knee_R"):
        assert any(j.rsplit("/", 1)[-1] == name for j in joints), name
    anim = UsdSkel.Animation(skinned_demo.stage.GetPrimAtPath(demo.ANIMATION_PATH))
    assert len(anim.GetRotationsAttr().GetTimeSamples()) == 48
    assert len(anim.GetTranslationsAttr().GetTimeSamples()) == 48
    assert anim.GetScalesAttr().HasAuthoredValue()
    # Frame 1 is the bind pose: skeleton-space joint transforms equal the bind transforms.
    bind = np.array(skel.GetBindTransformsAttr().Get())
    at_start = np.array(skinned_demo.skel_query.ComputeJointSkelTransforms(1))
    np.testing.assert_allclose(at_start, bind, atol=1e-5, err_msg="frame 1 differs from the bind pose")
    rest = np.array(skel.GetRestTransformsAttr().Get())
    np.testing.assert_allclose(
        np.array(skinned_demo.skel_query.ComputeJointLocalTransforms(1)),
        rest,
        atol=1e-5,
        err_msg="frame 1 joint-local transforms differ from restTransforms",
    )
    moved = np.array(skinned_demo.skel_query.ComputeJointSkelTransforms(20))
    assert np.abs(moved - bind).max() > 0.1, "the animation does not move the skeleton"


def test_demo_all_meshes_but_ground_skinned(skinned_demo):
    figure_meshes = {demo.TORSO_PATH, demo.HEAD_PATH, *demo.LIMB_PATHS.values()}
    assert set(skinned_demo.targets) == figure_meshes
    for path, query in skinned_demo.targets.items():
        binding = UsdSkel.BindingAPI(skinned_demo.stage.GetPrimAtPath(path))
        indices = binding.GetJointIndicesPrimvar()
        weights = np.array(binding.GetJointWeightsPrimvar().Get()).reshape(-1, query.GetNumInfluencesPerComponent())
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-6, err_msg=f"{path}: weights not normalised")
        assert (weights >= 0).all()
        assert not np.allclose(np.array(binding.GetGeomBindTransformAttr().Get()), np.eye(4))
        if path == demo.HEAD_PATH:
            assert query.IsRigidlyDeformed() and indices.GetInterpolation() == UsdGeom.Tokens.constant
        else:
            assert indices.GetInterpolation() == UsdGeom.Tokens.vertex
            assert 2 <= indices.GetElementSize() <= 4
            assert len(weights) == len(skinned_demo.rest[path])


@pytest.mark.parametrize("detail, low, high", [(1.0, 5000, 8000), (2.5, 30000, 40000)])
def test_demo_vertex_count(tmp_path, detail, low, high):
    stage = Usd.Stage.Open(str(demo.write_demo(tmp_path / "d.usdc", frames=24, detail=detail)))
    total = sum(len(UsdGeom.Mesh(p).GetPointsAttr().Get()) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    assert low <= total <= high, f"detail {detail}: {total} vertices"
    assert stage.GetEndTimeCode() == 24


def test_demo_closed_meshes_outward(skinned_demo):
    for path in skinned_demo.targets:
        tris = skinned_demo.tris[path]
        uses = edge_use_counts(np.full(len(tris), 3), tris.ravel())
        assert set(uses.values()) == {2}, f"{path} is not watertight"
        p = skinned_demo.skinned(path, 1)[tris]
        volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0
        assert volume > 0, f"{path} has inward normals"


def test_demo_skinned_points_finite_and_bounded(skinned_demo):
    for path in skinned_demo.targets:
        rest_edges = None
        for frame in skinned_demo.frames:
            points = skinned_demo.skinned(path, frame)
            assert np.isfinite(points).all(), f"{path} frame {frame}"
            assert np.abs(points).max() < 2.5, f"{path} frame {frame} left the figure's space"
            tris = points[skinned_demo.tris[path]]
            edges = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=-1)
            if rest_edges is None:
                rest_edges = edges
            assert (edges <= 3.0 * rest_edges + 1e-4).all(), f"{path} frame {frame}: an edge stretched > 3x"


def test_demo_limbs_come_into_contact(skinned_demo):
    """Limb surface that is clear of the torso in the bind pose comes within 2 cm of it, without passing into it."""
    sd = skinned_demo
    torso = demo.TORSO_PATH
    torso_vertices = {f: sd.skinned(torso, f) for f in sd.frames}
    for limb in demo.LIMB_PATHS.values():
        start = sd.skinned(limb, 1)
        start_tris = sd.triangles(torso, 1)
        # The limb surface that starts clear of the torso: outside it and more than 5 cm from its surface.
        clear = (distance_to_mesh(start, start_tris) > 0.05) & (winding_number(start, start_tris) < 0.5)
        assert clear.mean() > 0.75, f"{limb}: only {clear.mean():.0%} of the limb starts clear of the torso"
        # Nearest-vertex distance bounds the surface distance from above: find the closest frame cheaply.
        nearest = []
        for f in sd.frames:
            q, v = sd.skinned(limb, f)[clear], torso_vertices[f]
            d2 = (q**2).sum(1)[:, None] + (v**2).sum(1)[None, :] - 2.0 * q @ v.T
            nearest.append(np.sqrt(max(d2.min(), 0.0)))
        frame = sd.frames[int(np.argmin(nearest))]
        points = sd.skinned(limb, frame)[clear]
        tris = sd.triangles(torso, frame)
        gap = distance_to_mesh(points, tris).min()
        assert frame != 1
        assert gap < 0.02, f"{limb}: closest approach {gap * 100:.2f} cm at frame {frame}"
        inside = winding_number(points, tris) > 0.5
        depth = distance_to_mesh(points[inside], tris).max() if inside.any() else 0.0
        assert depth < 0.01, f"{limb}: passes {depth * 100:.2f} cm into the torso at frame {frame}"


def test_demo_cli_and_formats(tmp_path):
    out = tmp_path / "cli.usda"
    assert demo.main([str(out), "--frames", "24", "--detail", "0.5"]) == 0
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() == 24
    assert out.read_text().startswith("#usda")
    crate = demo.write_demo(tmp_path / "d.usdc", frames=24, detail=0.5)
    assert crate.read_bytes()[:8] == b"PXR-USDC"
    result = subprocess.run(
        [sys.executable, "-m", "warp_ao.scenes.demo", str(tmp_path / "m.usda"), "--frames", "24", "--detail", "0.3"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert result.stdout == "" and (tmp_path / "m.usda").exists()
    with pytest.raises(ValueError):
        demo.write_demo(tmp_path / "d.obj")


# --- Primitives ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, mesh, volume, rel_tol",
    [
        # Inscribed UV sphere: volume deficit ~ (pi/segments)^2 -> a few percent at 32 x 16.
        ("sphere", primitives.uv_sphere(0.5, (1.0, -2.0, 0.5), 32, 16), 4.0 / 3.0 * np.pi * 0.125, 0.03),
        ("fine_sphere", primitives.uv_sphere(2.0, (0.0, 0.0, 0.0), 128, 64), 4.0 / 3.0 * np.pi * 8.0, 0.002),
        ("box", primitives.box((1.0, 2.0, 3.0), (0.5, 0.5, 0.5), (2, 3, 4)), 6.0, 1e-9),
        ("cube", primitives.box(2.0, (0.0, 0.0, 0.0), 5), 8.0, 1e-9),
        ("inward_box", primitives.box(1.0, (0.0, 0.0, 0.0), 3, inward=True), -1.0, 1e-9),
    ],
)
def test_closed_primitives_watertight_and_oriented(name, mesh, volume, rel_tol):
    points, counts, indices = mesh
    assert points.dtype == np.float32 and counts.dtype == np.int32 and indices.dtype == np.int32
    uses = edge_use_counts(counts, indices)
    assert set(uses.values()) == {2}, f"{name}: an edge is not shared by exactly 2 faces"
    assert directed_edges_unique(counts, indices), f"{name}: inconsistent winding"
    got = primitives.signed_volume(points, counts, indices)
    np.testing.assert_allclose(got, volume, rtol=rel_tol, err_msg=f"{name}: signed volume")
    if name.endswith("sphere"):
        assert got < volume  # inscribed


def test_uv_sphere_structure():
    points, counts, indices = primitives.uv_sphere(1.5, (0.0, 1.0, 0.0), 12, 6)
    assert len(points) == 12 * 5 + 2
    assert (counts == 3).sum() == 24 and (counts == 4).sum() == 12 * 4
    np.testing.assert_allclose(np.linalg.norm(points - (0.0, 1.0, 0.0), axis=1), 1.5, rtol=1e-6)
    # Outward: each face normal points away from the centre.
    tris = triangulate(counts, indices)
    p = points[tris].astype(np.float64)
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert ((normal * (p.mean(axis=1) - (0.0, 1.0, 0.0))).sum(1) > 0).all()


@pytest.mark.parametrize("size, resolution, height", [(2.0, 4, 0.0), ((3.0, 1.0), (6, 2), -0.25)])
def test_grid_plane(size, resolution, height):
    points, counts, indices = primitives.grid_plane(size, resolution, height)
    sx, sz = np.broadcast_to(size, (2,))
    nx, nz = np.broadcast_to(resolution, (2,))
    assert len(points) == (nx + 1) * (nz + 1) and len(counts) == nx * nz and (counts == 4).all()
    np.testing.assert_allclose(points[:, 1], height, err_msg="plane height")
    tris = triangulate(counts, indices)
    p = points[tris].astype(np.float64)
    area_vectors = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    np.testing.assert_allclose(area_vectors.sum(axis=0), (0.0, sx * sz, 0.0), atol=1e-6, err_msg="area, +Y normal")
    assert (area_vectors[:, 1] > 0).all()
    uses = edge_use_counts(counts, indices)
    boundary = sum(1 for n in uses.values() if n == 1)
    assert boundary == 2 * (nx + nz) and set(uses.values()) <= {1, 2}, "open grid with one boundary loop"


def test_write_static_stage(tmp_path):
    meshes = {
        "Sphere": primitives.uv_sphere(0.5, (0.0, 0.5, 0.0), 16, 8),
        "Ground": primitives.grid_plane(4.0, 8),
        "Room": primitives.box(6.0, (0.0, 3.0, 0.0), 2, inward=True),
    }
    path = primitives.write_static_stage(tmp_path / "static.usdc", meshes)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 1.0)
    assert stage.GetDefaultPrim().GetPath() == "/World" and stage.GetDefaultPrim().IsA(UsdGeom.Xform)
    for name, (points, counts, indices) in meshes.items():
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/{name}"))
        np.testing.assert_array_equal(np.array(mesh.GetPointsAttr().Get()), points, err_msg=name)
        np.testing.assert_array_equal(np.array(mesh.GetFaceVertexCountsAttr().Get()), counts, err_msg=name)
        np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()), indices, err_msg=name)
        assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    # Rewriting the same path while the layer is open refreshes it.
    primitives.write_static_stage(path, {"Only": meshes["Sphere"]})
    assert Usd.Stage.Open(str(path)).GetPrimAtPath("/World/Only").IsValid()
    with pytest.raises(ValueError):
        primitives.write_static_stage(tmp_path / "bad.usda", {"not a name": meshes["Sphere"]})

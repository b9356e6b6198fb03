"""SH radiance transfer: closed forms, consistency with the accessibility, rotation, relighting, bad input."""

import math

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import warp_ao
import warp_ao.usd.baked
from warp_ao import cli
from warp_ao.raytrace import RayTracer
from warp_ao.scenes import primitives
from warp_ao.transfer import (
    constant_sh,
    irradiance,
    latlong_sh,
    open_transfer,
    rotate_sh,
    rotation_matrix,
    sh_basis,
    up_rotation,
)

Y00, Y10, Y20, Y30 = 0.282095, 0.488603, 0.315392, 0.373176


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _sphere_directions(count: int, rng) -> np.ndarray:
    d = rng.normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_basis_is_orthonormal(rng):
    """The 16 functions integrate to the identity over the sphere (Monte Carlo, 400k directions: 0.01)."""
    y = sh_basis(_sphere_directions(400_000, rng), 16)
    np.testing.assert_allclose(y.T @ y * (4.0 * math.pi / len(y)), np.eye(16), atol=0.01)


@pytest.mark.parametrize("count", [9, 16])
def test_rotation_matrix_rotates_functions(rng, count):
    """D(R) c holds the coefficients of f(R^T w): both agree at random directions to float32 rounding."""
    rotation = _random_rotation(rng)
    c = rng.normal(size=count)
    w = _sphere_directions(50, rng)
    rotated = sh_basis(w, count) @ (rotation_matrix(rotation, count) @ c)
    np.testing.assert_allclose(rotated, sh_basis(w @ rotation, count) @ c, atol=1e-5)


def _plane(normal) -> tuple[np.ndarray, np.ndarray]:
    """A 200 x 200 square through the origin with the given normal."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    u = np.cross(n, [0.3, 0.5, 0.8])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    corners = np.array([-u - v, u - v, u + v, -u + v]) * 100.0
    return corners.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def _cap(alpha: float, radius: float = 1.0, segments: int = 128, rings: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """The spherical cap of the given radius about the origin within polar angle ``alpha`` of +z."""
    theta = alpha * np.arange(1, rings + 1) / rings
    phi = 2.0 * math.pi * np.arange(segments) / segments
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)
    points = np.concatenate([[[0.0, 0.0, 1.0]], ring]) * radius
    triangles = [[0, 1 + j, 1 + (j + 1) % segments] for j in range(segments)]
    for i in range(rings - 1):
        for j in range(segments):
            a, b = 1 + i * segments + j, 1 + i * segments + (j + 1) % segments
            triangles += [[a, a + segments, b], [b, a + segments, b + segments]]
    return points.astype(np.float32), np.array(triangles, dtype=np.int32)


def _cap_transfer(alpha: float) -> np.ndarray:
    """Closed form for a receiver at the cap's centre, normal +z: directions within alpha of the normal are blocked,
    so ``T_l0 = 2 * integral from 0 to cos(alpha) of mu Y_l0(mu) dmu`` and the other coefficients vanish."""
    c = math.cos(alpha)
    t = np.zeros(16)
    t[0] = Y00 * c**2
    t[2] = 2.0 * Y10 * c**3 / 3.0
    t[6] = 2.0 * Y20 * (0.75 * c**4 - 0.5 * c**2)
    t[12] = 2.0 * Y30 * (c**5 - c**3)
    return t


RAYS = 4096


@pytest.mark.parametrize("normal", [(0, 0, 1), (0, 1, 0), (1, -2, 0.5)])
def test_open_plane_is_the_clamped_cosine(normal):
    """A receiver on a plane sees the whole hemisphere: T is the clamped cosine's projection (to 0.01, 4096 rays)."""
    points, triangles = _plane(normal)
    n = np.asarray([normal], dtype=np.float32) / np.linalg.norm(normal)
    accessibility, _, transfer = RayTracer(points, triangles).transfer(
        np.zeros((1, 3), np.float32), n, coefficients=16, samples=RAYS
    )
    np.testing.assert_allclose(transfer, open_transfer(1, 16, n), atol=0.01)
    np.testing.assert_allclose(accessibility, 1.0)


@pytest.mark.parametrize("alpha_degrees", [20.0, 45.0, 70.0])
def test_receiver_under_a_cap(alpha_degrees):
    """A cap over the receiver blocks the cone about its normal (closed form per band; 4096 rays: 0.01)."""
    alpha = math.radians(alpha_degrees)
    points, triangles = _cap(alpha)
    accessibility, _, transfer = RayTracer(points, triangles).transfer(
        np.zeros((1, 3), np.float32), np.float32([[0, 0, 1]]), coefficients=16, samples=RAYS, ray_offset=0.0
    )
    np.testing.assert_allclose(transfer[0], _cap_transfer(alpha), atol=0.01)
    # The same rays: equal but for Y_0's six digits (2 sqrt(pi) 0.282095 = 1.0000235).
    np.testing.assert_allclose(2.0 * math.sqrt(math.pi) * transfer[:, 0], accessibility, rtol=3e-5)


def test_ray_traced_transfer_turns_with_the_scene(rng):
    """Rotating the scene and the normal by R turns the transfer by D(R) (4096 rays each: 0.012)."""
    points, triangles = _cap(math.radians(50.0))
    rotation = _random_rotation(rng)
    receiver = np.zeros((1, 3), np.float32)
    _, _, transfer = RayTracer(points, triangles).transfer(
        receiver, np.float32([[0, 0, 1]]), coefficients=16, samples=RAYS, ray_offset=0.0
    )
    _, _, turned = RayTracer(points @ rotation.T.astype(np.float32), triangles).transfer(
        receiver, (np.float32([[0, 0, 1]]) @ rotation.T).astype(np.float32), coefficients=16, samples=RAYS,
        ray_offset=0.0, seed=5,
    )  # fmt: skip
    np.testing.assert_allclose(turned[0], rotation_matrix(rotation, 16) @ transfer[0], atol=0.012)


def test_environment_rotation_and_projections(rng):
    """Turning the environment and the transfer together leaves the irradiance; a constant image projects to the
    constant colour's coefficients; a dome image turned by 90 degrees is the rotated projection."""
    transfer = rng.normal(size=(5, 9)).astype(np.float32)
    environment = rng.uniform(-0.35, 0.35, size=(9, 3))
    environment[0] = 1.0
    for up in ("Y", "Z"):
        d = rotation_matrix(up_rotation(33.0, up), 9)
        np.testing.assert_allclose(
            irradiance(transfer @ d.T.astype(np.float32), rotate_sh(environment, 33.0, up)),
            irradiance(transfer, environment),
            rtol=1e-4,
            atol=1e-4,
        )
        # A constant map: exact solid angles integrate the constant exactly; the midpoint rule in latitude leaves
        # band 2 an error of order 1/height^2 (3e-4 of l_0 at 64 rows).
        np.testing.assert_allclose(latlong_sh(np.full((64, 128, 3), 0.7), up), constant_sh(0.7), atol=1e-3)
    # A map with one bright column, turned a quarter of the way round (16 of 64 columns), against rotate_sh.
    image = np.ones((32, 64, 3))
    image[:, 10] = 5.0
    for up in ("Y", "Z"):
        turned = latlong_sh(np.roll(image, -16, axis=1), up)
        np.testing.assert_allclose(turned, rotate_sh(latlong_sh(image, up), 90.0, up), atol=1e-6)


def _write_ball_stage(path):
    """A ball that sinks towards a ground grid over 3 frames (Y-up), 650 vertices."""
    from pxr import Gf

    stage, _ = primitives.animated_stage(3, 24.0)
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(3.0, 16))
    xform = UsdGeom.Xform.Define(stage, "/World/Mover")
    primitives.define_mesh(stage, "/World/Mover/Ball", *primitives.uv_sphere(0.5, segments=20, rings=10))
    op = xform.AddTranslateOp()
    for t in (1, 2, 3):
        op.Set(Gf.Vec3d(0.0, 1.0 - 0.2 * t, 0.0), t)
    primitives.export_stage(stage, path)
    return path


@pytest.fixture(scope="module")
def ball_bakes(tmp_path_factory):
    """The ball stage baked with an order-2 transfer by rays and by the microbuffer."""
    folder = tmp_path_factory.mktemp("transfer")
    src = _write_ball_stage(folder / "ball.usda")
    traced = folder / "traced.usda"
    argv = ["bake", str(src), "-o", str(traced), "--method", "raytrace", "--samples", "256", "--transfer", "sh2"]
    assert cli.main([*argv, "--workers", "1", "--quiet"]) == 0
    return src, traced


def _primvar(stage, path, name):
    return UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(path)).GetPrimvar(name)


def test_bake_writes_the_transfer_primvar(ball_bakes):
    """float[] with elementSize 9, vertex interpolation, a sample per frame; 2 sqrt(pi) T_0 is the baked ao; the
    convention is in customLayerData."""
    _, traced = ball_bakes
    stage = Usd.Stage.Open(str(traced))
    for mesh in ("/World/Ground", "/World/Mover/Ball"):
        primvar = _primvar(stage, mesh, "shTransfer")
        assert str(primvar.GetTypeName()) == "float[]"
        assert primvar.GetElementSize() == 9 and primvar.GetInterpolation() == "vertex"
        assert primvar.GetAttr().GetTimeSamples() == [1.0, 2.0, 3.0]
        for t in (1.0, 3.0):
            transfer = np.asarray(primvar.Get(t)).reshape(-1, 9)
            ao = np.asarray(_primvar(stage, mesh, "ao").Get(t))
            np.testing.assert_allclose(2.0 * math.sqrt(math.pi) * transfer[:, 0], ao, rtol=3e-5, atol=1e-6)
    from warp_ao.usd.validate import check_primvar_lengths

    assert check_primvar_lengths(str(traced)) == []
    recorded = warp_ao.usd.baked.bake_settings(stage)["transfer"]
    assert recorded["order"] == "sh2" and recorded["coefficients"] == 9
    assert "0.282095" in recorded["basis"] and "(1,-1)" in recorded["ordering"] and "E = pi" in recorded["formula"]


def test_relight_constant_dome_is_pi_ao(ball_bakes, tmp_path):
    """Under a constant radiance c the irradiance from open directions is pi c ao; the relit layer sublayers the
    bake and has a sample per frame."""
    _, traced = ball_bakes
    out = tmp_path / "relit.usda"
    assert cli.main(["relight", str(traced), "-o", str(out), "--dome-color", "0.5,1,2", "--quiet"]) == 0
    stage = Usd.Stage.Open(str(out))
    assert stage.GetRootLayer().subLayerPaths[0].endswith("traced.usda")
    for t in (1.0, 2.0, 3.0):
        e = np.asarray(_primvar(stage, "/World/Ground", "environmentIrradiance").Get(t))
        ao = np.asarray(_primvar(stage, "/World/Ground", "ao").Get(t))
        np.testing.assert_allclose(e, math.pi * ao[:, None] * [0.5, 1.0, 2.0], rtol=1e-4, atol=1e-5)
    assert "relight" in warp_ao.usd.baked.bake_settings(stage)
    assert not list(tmp_path.glob(".*tmp*")), "the temporary layer is renamed into place"


def test_relight_dome_image_rotation_and_preview(ball_bakes, tmp_path):
    """A lat-long image relights as its documented projection (--dome-sh with the same numbers); --rotate turns it;
    preview renders the result."""
    import imageio.v3 as iio

    from warp_ao.lights import load_latlong

    _, traced = ball_bakes
    image = np.full((16, 32, 3), 60, dtype=np.uint8)
    image[:4] = 255  # a bright sky over a dim ground
    image[:, :8, 0] = 200
    dome = tmp_path / "sky.png"
    iio.imwrite(dome, image)
    sh = latlong_sh(load_latlong(str(dome)), "Y", 9)
    grey = np.repeat(sh[:, :1], 3, axis=1)  # --dome-sh is grey: compare the red channel
    relit, listed, turned = tmp_path / "dome.usda", tmp_path / "listed.usda", tmp_path / "turned.usda"
    assert cli.main(["relight", str(traced), "-o", str(relit), "--dome", str(dome), "--quiet"]) == 0
    values = ",".join(f"{v:.9g}" for v in grey[:, 0])
    assert cli.main(["relight", str(traced), "-o", str(listed), "--dome-sh", values, "--quiet"]) == 0
    assert cli.main(["relight", str(traced), "-o", str(turned), "--dome", str(dome), "--rotate", "90",
                     "--quiet"]) == 0  # fmt: skip
    a, b, c = (Usd.Stage.Open(str(p)) for p in (relit, listed, turned))
    mesh = "/World/Mover/Ball"
    transfer = np.asarray(_primvar(a, mesh, "shTransfer").Get(2.0)).reshape(-1, 9)
    e = np.asarray(_primvar(a, mesh, "environmentIrradiance").Get(2.0))
    np.testing.assert_allclose(e[:, 0], np.asarray(_primvar(b, mesh, "environmentIrradiance").Get(2.0))[:, 0],
                               rtol=1e-4, atol=1e-4)  # fmt: skip
    np.testing.assert_allclose(e, irradiance(transfer, sh), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        np.asarray(_primvar(c, mesh, "environmentIrradiance").Get(2.0)),
        irradiance(transfer, rotate_sh(sh, 90.0, "Y")),
        rtol=1e-4,
        atol=1e-4,
    )
    picture = tmp_path / "relit.png"
    assert cli.main(["preview", str(relit), "-o", str(picture), "--primvar", "environmentIrradiance",
                     "--exposure", "-2", "--width", "64", "--height", "48", "--antialias", "1"]) == 0  # fmt: skip
    pixels = iio.imread(picture)
    assert pixels.shape[:2] == (48, 64) and pixels.std() > 1.0


def test_bad_input_is_one_line(ball_bakes, tmp_path, capsys):
    """A missing dome file, the wrong number of SH values, a bake without a transfer, a method without one."""
    src, traced = ball_bakes
    plain = tmp_path / "plain.usda"
    assert cli.main(["bake", str(src), "-o", str(plain), "--frames", "1", "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "out.usda"
    cases = [
        (["relight", str(traced), "-o", str(out), "--dome", str(tmp_path / "nope.exr")], "dome file not found"),
        (["relight", str(traced), "-o", str(out), "--dome-sh", "1,0,0"], "9 (or 16)"),
        (["relight", str(traced), "-o", str(out), "--dome-sh", "1,a,0"], "comma-separated numbers"),
        (["relight", str(traced), "-o", str(out), "--dome-color", "1,1"], "R,G,B"),
        (["relight", str(plain), "-o", str(out), "--dome-color", "1,1,1"], "no primvars:shTransfer"),
        (["bake", str(src), "-o", str(out), "--method", "embree", "--transfer", "sh2"], "--transfer needs"),
        (["bake", str(src), "-o", str(out), "--visibility", "sum", "--transfer", "sh2"], "--transfer needs"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 1, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, (argv, err)
        assert not out.exists() and not list(tmp_path.glob(".out*"))


def _under_cap(alpha: float, rotation=None):
    """A small flat patch (the receiver at its centre, normal +z) under the cap of :func:`_cap`, as one scene."""
    from warp_ao.scene import triangulate

    gp, gc, gi = primitives.grid_plane(0.04, 2)
    patch = gp[:, [0, 2, 1]] * np.float32([1, -1, 1])  # the XZ grid turned to face +z
    cap, cap_triangles = _cap(alpha, segments=96, rings=24)
    points = np.concatenate([patch, cap]).astype(np.float64)
    triangles = np.concatenate([triangulate(gc, gi)[0].reshape(-1, 3), cap_triangles + len(patch)])
    if rotation is not None:
        points = points @ rotation.T
    centre = int(np.argmin(np.linalg.norm(patch, axis=1)))
    return points.astype(np.float32), triangles, np.array([0, len(patch), len(points)]), centre


def _microbuffer_transfer(points, triangles, start, receiver, coefficients=16):
    from warp_ao.occlusion import DiskOcclusion

    disk = DiskOcclusion(triangles, points, start, receivers=[receiver], transfer_coefficients=coefficients)
    accessibility, _ = disk.compute(points)
    transfer = disk.transfer()
    disk.close()
    return accessibility, transfer


@pytest.mark.parametrize("alpha_degrees", [30.0, 60.0])
def test_microbuffer_under_a_cap(alpha_degrees):
    """The microbuffer's transfer under a cap against the closed form (16 x 16 cells: 0.02) and its own accessibility
    (2 sqrt(pi) T_0 = ao to Y_0's rounding)."""
    alpha = math.radians(alpha_degrees)
    points, triangles, start, centre = _under_cap(alpha)
    accessibility, transfer = _microbuffer_transfer(points, triangles, start, centre)
    np.testing.assert_allclose(transfer[0], _cap_transfer(alpha), atol=0.02)
    np.testing.assert_allclose(2.0 * math.sqrt(math.pi) * transfer[:, 0], accessibility, rtol=3e-5)


def test_microbuffer_transfer_turns_with_the_scene(rng):
    """The buffer's cells follow the surface, so turning the scene by R turns its transfer by D(R). Measured within
    5e-4: the hierarchy groups along world axes, so the turned scene's far footprints differ a little (its
    accessibility by 4e-4)."""
    rotation = _random_rotation(rng)
    points, triangles, start, centre = _under_cap(math.radians(45.0))
    turned_points, *_ = _under_cap(math.radians(45.0), rotation)
    _, transfer = _microbuffer_transfer(points, triangles, start, centre)
    _, turned = _microbuffer_transfer(turned_points, triangles, start, centre)
    np.testing.assert_allclose(turned[0], rotation_matrix(rotation, 16) @ transfer[0], atol=1e-3)


def test_microbuffer_open_plane_and_skinned_mesh_api():
    """SkinnedMesh(transfer="sh2").occlusion returns the transfer: on a lone plane the clamped cosine."""
    gp, gc, gi = primitives.grid_plane(2.0, 6)
    mesh = warp_ao.SkinnedMesh(gp, gc, gi, np.zeros((len(gp), 1), int), np.ones((len(gp), 1)), transfer="sh2")
    accessibility, _, transfer = mesh.occlusion(np.eye(4)[None])
    mesh.close()
    assert transfer.shape == (len(gp), 9)
    np.testing.assert_allclose(transfer, open_transfer(len(gp), 9, np.tile([0.0, 1.0, 0.0], (len(gp), 1))), atol=2e-3)
    np.testing.assert_allclose(accessibility, 1.0, atol=1e-4)


def test_microbuffer_bake_matches_rays(ball_bakes, tmp_path):
    """The default bake with --transfer on the ball stage: primvar as the rays', irradiance under random smooth
    environments within 2.5% (normalised mean abs error against 256 rays, most of it their noise: measured 0.9-1.6%
    against 256 rays and 0.4-0.7% against 1024), 2 sqrt(pi) T_0 = ao."""
    src, traced = ball_bakes
    out = tmp_path / "disk.usdc"
    # In chunks of two frames, merged into the output as a farm's are (elementSize is carried over).
    warp_ao.bake(src, out, transfer="sh2", workers=1, chunk_output=tmp_path / "chunks", chunk_size=2)
    disk, rays = Usd.Stage.Open(str(out)), Usd.Stage.Open(str(traced))
    rng = np.random.default_rng(3)
    for mesh in ("/World/Ground", "/World/Mover/Ball"):
        primvar = _primvar(disk, mesh, "shTransfer")
        assert primvar.GetElementSize() == 9 and primvar.GetAttr().GetTimeSamples() == [1.0, 2.0, 3.0]
        for t in (1.0, 3.0):
            ours = np.asarray(primvar.Get(t)).reshape(-1, 9)
            reference = np.asarray(_primvar(rays, mesh, "shTransfer").Get(t)).reshape(-1, 9)
            ao = np.asarray(_primvar(disk, mesh, "ao").Get(t))
            np.testing.assert_allclose(2.0 * math.sqrt(math.pi) * ours[:, 0], ao, rtol=3e-5, atol=1e-6)
            for _ in range(4):
                env = rng.uniform(-0.35, 0.35, size=(9, 3))
                env[0] = 1.0
                e, e_ref = irradiance(ours, env), irradiance(reference, env)
                assert np.abs(e - e_ref).mean() / np.abs(e_ref).mean() < 0.025


def test_characters_against_a_ray_traced_projection():
    """CesiumMan, one frame: the microbuffer's transfer against 512 rays on 300 sampled vertices, irradiance under
    random smooth environments (the issue's target is 3% against 2048 rays: tools/transfer.py)."""
    from tests.conftest import shared_path
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    reader = StageReader(shared_path("assets", "characters", "CesiumMan.usdz"))
    baker = FrameBaker(reader.scene, grouping_pose=reader.grouping_pose(), transfer="sh2")
    [(_, ao, _)] = baker.frame(reader.pose(reader.frames()[10]))
    transfer = baker.last_transfer
    rng = np.random.default_rng(7)
    pick = np.sort(rng.choice(len(ao), size=300, replace=False))
    position, normal, _ = baker.disk.elements()
    receivers = baker.disk.receivers[pick]
    ray_ao, _, reference = RayTracer(baker.geometry.check_finite(), baker.geometry.triangles).transfer(
        position[receivers], normal[receivers], coefficients=9, samples=512, seed=1, ray_offset=baker.disk.ray_offset,
        receiver_steps=baker.disk.surface_steps()[receivers],
    )  # fmt: skip
    baker.close()
    errors = []
    for _ in range(8):
        env = rng.uniform(-0.35, 0.35, size=(9, 3))
        env[0] = 1.0
        e, e_ref = irradiance(transfer[pick], env), irradiance(reference, env)
        errors.append(np.abs(e - e_ref).mean() / np.abs(e_ref).mean())
    assert np.mean(errors) < 0.04, errors
    assert np.abs(2.0 * math.sqrt(math.pi) * transfer[pick, 0] - ray_ao).mean() < 0.02

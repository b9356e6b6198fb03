"""Closed-form checks of the lighting solvers: direct light of each UsdLux kind, one disk-transfer bounce, domes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from warp_ao.irradiance import (
    Light,
    LightingSettings,
    LightingSolver,
    PathTracedLighting,
    dome_sh,
    latlong_directions,
    relative_error,
    sh_basis,
)
from warp_ao.occlusion import DiskOcclusion
from warp_ao.scene import triangulate
from warp_ao.scenes.primitives import grid_plane

wp.config.log_level = wp.LOG_WARNING


def _plane(size=2.0, resolution=8, height=0.0):
    points, counts, indices = grid_plane(size, resolution, height)
    return points.astype(np.float32), triangulate(counts, indices)


def _disk_mesh(radius: float, height: float, rings: int = 8, segments: int = 48, *, down: bool = True):
    """A flat polar-grid disk at ``y = height``, facing -Y (down) or +Y."""
    points = [[0.0, height, 0.0]]
    for ring in range(1, rings + 1):
        r = radius * ring / rings
        for s in range(segments):
            a = 2.0 * math.pi * s / segments
            points.append([r * math.cos(a), height, r * math.sin(a)])
    tris = []
    for s in range(segments):
        tris.append([0, 1 + s, 1 + (s + 1) % segments])
    for ring in range(1, rings):
        base0 = 1 + (ring - 1) * segments
        base1 = 1 + ring * segments
        for s in range(segments):
            a, b = base0 + s, base0 + (s + 1) % segments
            c, d = base1 + s, base1 + (s + 1) % segments
            tris += [[a, c, d], [a, d, b]]
    tris = np.array(tris, dtype=np.int32)
    # Winding (0, +angle, +angle) around +Y gives normal -Y... check with the cross product and flip to the wanted side.
    p = np.array(points, dtype=np.float32)
    normal_y = np.cross(p[tris[0, 1]] - p[tris[0, 0]], p[tris[0, 2]] - p[tris[0, 0]])[1]
    if (normal_y > 0) == down:
        tris = tris[:, [0, 2, 1]]
    return p, tris


def _solve(points, tris, lights, *, starts=None, albedo=None, **settings):
    disk = DiskOcclusion(tris, points, starts, workers=1)
    disk.update(points)
    solver = LightingSolver(tris, disk, albedo, settings=LightingSettings(**settings), workers=1)
    access, bent = disk.compute()
    result = solver.solve(points, access, bent, lights)
    solver.close()
    disk.close()
    return result, access, bent


def _centre(points):
    return int(np.argmin(np.linalg.norm(points[:, [0, 2]], axis=1) + np.abs(points[:, 1])))


@pytest.mark.parametrize("degrees", [0.0, 30.0, 60.0, 85.0])
def test_distant_light_on_plane(degrees):
    points, tris = _plane()
    t = math.radians(degrees)
    # Travels down and along +X, theta off the plane's normal.
    light = Light("distant", "/Sun", np.array([3.0, 2.0, 1.0]), direction=np.array([math.sin(t), -math.cos(t), 0.0]))
    result, _, _ = _solve(points, tris, [light], bounces=0)
    expected = np.array([3.0, 2.0, 1.0]) * math.cos(t)
    np.testing.assert_allclose(
        result["directIrradiance"],
        np.broadcast_to(expected, (len(points), 3)),
        rtol=1e-5,
        atol=1e-6,
        err_msg=f"DistantLight at {degrees} degrees",
    )


@pytest.mark.parametrize("angle", [2.0, 10.0])
def test_distant_light_with_angle_unshadowed(angle):
    points, tris = _plane()
    light = Light("distant", "/Sun", np.ones(3), direction=np.array([0.5, -1.0, 0.0]) / math.sqrt(1.25), angle=angle)
    result, _, _ = _solve(points, tris, [light], bounces=0)
    np.testing.assert_allclose(result["directIrradiance"][:, 0], 1.0 / math.sqrt(1.25), rtol=1e-5, err_msg="cone sun")


@pytest.mark.parametrize("height,offset", [(0.5, 0.0), (1.0, 0.6), (2.0, 0.9)])
def test_point_light_inverse_square(height, offset):
    points, tris = _plane(resolution=10)
    light = Light("point", "/Bulb", np.array([5.0, 5.0, 5.0]), position=np.array([offset, height, 0.0]))
    result, _, _ = _solve(points, tris, [light], bounces=0)
    d = np.array([offset, height, 0.0]) - points
    r = np.linalg.norm(d, axis=1)
    expected = 5.0 * (d[:, 1] / r) / r**2
    np.testing.assert_allclose(
        result["directIrradiance"][:, 1], expected, rtol=1e-4, err_msg="point light E = I cos/d^2"
    )


@pytest.mark.parametrize("height", [0.25, 0.5, 1.0])
def test_disk_light_on_axis(height):
    points, tris = _plane(resolution=10)
    radius = 0.3
    light = Light(
        "disk",
        "/Disk",
        np.array([2.0, 2.0, 2.0]),
        position=np.array([0.0, height, 0.0]),
        direction=np.array([0.0, -1.0, 0.0]),
        axis_u=np.array([radius, 0.0, 0.0]),
        axis_v=np.array([0.0, 0.0, radius]),
        radius=radius,
    )
    result, _, _ = _solve(points, tris, [light], bounces=0)
    i = _centre(points)
    expected = 2.0 * math.pi * radius**2 / (radius**2 + height**2)
    np.testing.assert_allclose(result["directIrradiance"][i], expected, rtol=2e-3, err_msg="E = L pi R^2/(R^2+h^2)")


@pytest.mark.parametrize("height", [0.5, 1.5])
def test_sphere_and_rect_lights(height):
    points, tris = _plane(resolution=10)
    i = _centre(points)
    sphere = Light("sphere", "/Ball", np.ones(3), position=np.array([0.0, height, 0.0]), radius=0.2)
    result, _, _ = _solve(points, tris, [sphere], bounces=0)
    np.testing.assert_allclose(
        result["directIrradiance"][i, 0], math.pi * (0.2 / height) ** 2, rtol=1e-4, err_msg="sphere E = pi L (R/d)^2"
    )
    a, b = 0.3, 0.2  # half extents; the on-axis form factor of a rectangle (Howell's catalogue, C-11)
    rect = Light(
        "rect",
        "/Panel",
        np.ones(3),
        position=np.array([0.0, height, 0.0]),
        direction=np.array([0.0, -1.0, 0.0]),
        axis_u=np.array([a, 0.0, 0.0]),
        axis_v=np.array([0.0, 0.0, b]),
    )
    result, _, _ = _solve(points, tris, [rect], bounces=0)
    x, y = a / height, b / height
    quarter = (x / math.sqrt(1 + x * x) * math.atan(y / math.sqrt(1 + x * x))) + (
        y / math.sqrt(1 + y * y) * math.atan(x / math.sqrt(1 + y * y))
    )
    expected = 4.0 * quarter / (2.0 * math.pi) * math.pi
    np.testing.assert_allclose(result["directIrradiance"][i, 0], expected, rtol=1e-4, err_msg="rect light")


def test_point_light_shadow_and_back_faces():
    """A blocker casts a hard shadow; light from behind a receiver gives nothing."""
    floor, floor_tris = _plane(2.0, 10, 0.0)
    blocker, blocker_tris = _plane(0.4, 2, 0.5)
    points = np.concatenate([floor, blocker])
    tris = np.concatenate([floor_tris, blocker_tris + len(floor)])
    starts = np.array([0, len(floor), len(points)])
    light = Light("point", "/Bulb", np.ones(3), position=np.array([0.0, 1.0, 0.0]))
    result, _, _ = _solve(points, tris, [light], starts=starts, bounces=0)
    e = result["directIrradiance"][:, 0]
    under = np.nonzero((np.abs(floor[:, 0]) < 0.35) & (np.abs(floor[:, 2]) < 0.35))[0]
    assert len(under) > 0
    np.testing.assert_allclose(e[under], 0.0, atol=1e-7, err_msg="floor under the blocker is in shadow")
    # The blocker's up-facing top is lit (distance 0.5: 1/0.25 at its centre); nothing is negative.
    top = len(floor) + _centre(blocker - np.array([0.0, 0.5, 0.0], dtype=np.float32))
    np.testing.assert_allclose(e[top], 4.0, rtol=1e-4, err_msg="blocker top")
    light_below = Light("point", "/Under", np.ones(3), position=np.array([0.0, -1.0, 0.0]))
    result, _, _ = _solve(floor, floor_tris, [light_below], bounces=0)
    np.testing.assert_allclose(result["directIrradiance"], 0.0, atol=0.0, err_msg="light behind a receiver")


# The microbuffer's gather sees what its accessibility sees: its error here is that of the covered share (1 - A),
# +4.6% of the 0.20 at h = 1.2 (A 0.791 against 0.800), which the identity below pins to the accessibility.
DISK_BOUNCE_RTOL = {"sum": 0.02, "microbuffer": 0.05}


@pytest.mark.parametrize("indirect", ["sum", "microbuffer"])
@pytest.mark.parametrize("height", [0.6, 1.2, 2.4])
def test_one_bounce_from_lit_disk(height, indirect):
    """A down-facing disk of albedo rho lit from below by a sun of irradiance I at 60 degrees (so that the receiver's
    shadow misses it) reflects radiance rho I cos / pi; at the centre of a receiver plane below it
    E = rho I cos R^2 / (R^2 + h^2). Through the microbuffer, where everything covered is the uniformly lit disk,
    the gathered light is exactly the covered share times the disk's radiosity: ``rho I cos (1 - A)``."""
    radius = 0.6
    emitter, emitter_tris = _disk_mesh(radius, height, down=True)
    floor, floor_tris = _plane(0.5, 4, 0.0)
    points = np.concatenate([floor, emitter]).astype(np.float32)
    tris = np.concatenate([floor_tris, emitter_tris + len(floor)])
    starts = np.array([0, len(floor), len(points)])
    rho = 0.8
    albedo = np.full((len(points), 3), rho, dtype=np.float32)
    t = math.radians(60.0)
    sun = Light("distant", "/Sun", np.array([1.0, 1.0, 1.0]), direction=np.array([math.sin(t), math.cos(t), 0.0]))
    result, access, _ = _solve(points, tris, [sun], starts=starts, albedo=albedo, bounces=1, indirect=indirect)
    # The polygonal disk is a little smaller than the circle: use the radius of its actual area.
    p = emitter.astype(np.float64)
    area = (
        0.5
        * np.linalg.norm(
            np.cross(p[emitter_tris[:, 1]] - p[emitter_tris[:, 0]], p[emitter_tris[:, 2]] - p[emitter_tris[:, 0]]),
            axis=1,
        ).sum()
    )
    r2 = area / math.pi
    expected = rho * math.cos(t) * r2 / (r2 + height**2)
    i = _centre(floor)
    np.testing.assert_allclose(
        result["indirectIrradiance"][i],
        np.full(3, expected),
        rtol=DISK_BOUNCE_RTOL[indirect],
        err_msg=f"disk emitter at h={height}",
    )
    if indirect == "microbuffer":
        np.testing.assert_allclose(
            result["indirectIrradiance"][i],
            np.full(3, rho * math.cos(t) * (1.0 - access[i])),
            rtol=1e-4,
            err_msg="covered share times radiosity",
        )
    # The path tracer agrees (its noise at 4096 paths is ~1%).
    tracer = PathTracedLighting(
        tris, albedo, receivers=np.array([i]), settings=LightingSettings(samples=4096, bounces=1)
    )
    reference = tracer.solve(points, lights=[sun])
    np.testing.assert_allclose(
        reference["indirectIrradiance"][0], np.full(3, expected), rtol=0.03, err_msg="path tracer"
    )


def test_constant_dome_is_pi_l_accessibility():
    points, tris = _plane()
    dome = Light("dome", "/Sky", np.array([0.5, 1.0, 2.0]))
    result, access, _ = _solve(points, tris, [dome], bounces=0)
    np.testing.assert_allclose(
        result["environmentIrradiance"], math.pi * np.outer(access, [0.5, 1.0, 2.0]), rtol=1e-5, err_msg="pi L a"
    )
    tracer = PathTracedLighting(tris, settings=LightingSettings(samples=16, bounces=0), vertex_count=len(points))
    reference = tracer.solve(points, lights=[dome])
    np.testing.assert_allclose(
        reference["environmentIrradiance"],
        math.pi * np.array([[0.5, 1.0, 2.0]]).repeat(len(points), 0),
        rtol=1e-5,
        err_msg="open plane sees the whole sky",
    )


def test_textured_dome_sh_matches_brute_force():
    """The SH irradiance of a lat-long sky (bright upper half, a warm patch) is within a few percent of the exact
    cosine convolution, and of the path tracer on an open plane."""
    height, width = 32, 64
    directions, solid = latlong_directions(height, width)
    texture = np.where(directions[..., 1:2] > 0.0, 1.0, 0.2) * np.ones(3)
    texture[4:10, 20:30] = [4.0, 2.0, 1.0]
    rotation = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # turned 90 degrees about Y
    dome = Light("dome", "/Sky", np.ones(3), rotation=rotation, texture=texture.astype(np.float32))
    sh = dome_sh(dome).astype(np.float64)
    world = directions @ rotation
    for normal in ([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]):
        n = np.array(normal)
        cos = np.clip(world @ n, 0.0, None)
        exact = np.einsum("hw,hwc->c", cos * solid, texture)
        a = np.array([math.pi, *[2.0 * math.pi / 3.0] * 3, *[math.pi / 4.0] * 5])
        approx = (sh_basis(n) * a) @ sh
        np.testing.assert_allclose(approx, exact, rtol=0.08, err_msg=f"SH irradiance for normal {normal}")
    points, tris = _plane()
    result, access, _ = _solve(points, tris, [dome], bounces=0)
    tracer = PathTracedLighting(tris, settings=LightingSettings(samples=1024, bounces=0), vertex_count=len(points))
    reference = tracer.solve(points, lights=[dome])
    assert relative_error(result["environmentIrradiance"], reference["environmentIrradiance"]) < 0.05


def test_settings_validation():
    from warp_ao.scene import InputError

    for bad in ({"bounces": 3}, {"light_samples": 0}, {"albedo": 1.5}, {"refine": 0.5}):
        with pytest.raises(InputError):
            LightingSettings().updated(**bad)


def test_reading_lights_and_albedo(tmp_path):
    """UsdLux prims become lights in world space minus the origin; albedo follows displayColor, then the material."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

    from warp_ao.scenes.primitives import define_mesh
    from warp_ao.usd.lux import LightReader
    from warp_ao.usd.materials import read_albedo

    stage = Usd.Stage.CreateInMemory()
    points, counts, indices = grid_plane(1.0, 2, 0.0)
    painted = define_mesh(stage, "/World/Painted", points, counts, indices)
    painted.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform).Set([(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1)])
    shaded = define_mesh(stage, "/World/Shaded", points, counts, indices)
    material = UsdShade.Material.Define(stage, "/World/Looks/Blue")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Blue/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.1, 0.2, 0.9))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(shaded.GetPrim()).Bind(material)
    define_mesh(stage, "/World/Plain", points, counts, indices)
    rect = UsdLux.RectLight.Define(stage, "/World/Panel")
    rect.CreateWidthAttr(2.0)
    rect.CreateHeightAttr(1.0)
    rect.CreateIntensityAttr(4.0)
    rect.CreateExposureAttr(1.0)
    rect.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    rect.AddRotateXOp().Set(90.0)  # -Z turns to +Y... emitting up
    disk = UsdLux.DiskLight.Define(stage, "/World/Disk")
    disk.CreateRadiusAttr(0.5)
    disk.CreateNormalizeAttr(True)
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateEnableColorTemperatureAttr(True)
    dome.CreateColorTemperatureAttr(3000.0)
    bulb = UsdLux.SphereLight.Define(stage, "/World/Bulb")
    bulb.CreateTreatAsPointAttr(True)
    path = tmp_path / "lights.usda"
    stage.GetRootLayer().Export(str(path))

    stage = Usd.Stage.Open(str(path))
    lights = {light.path: light for light in LightReader(stage).lights(None, origin=np.array([1.0, 0.0, 0.0]))}
    panel = lights["/World/Panel"]
    assert panel.kind == "rect"
    np.testing.assert_allclose(panel.color, [8.0, 8.0, 8.0], err_msg="intensity * 2^exposure")
    np.testing.assert_allclose(panel.position, [0.0, 2.0, 3.0], atol=1e-12, err_msg="minus the origin")
    np.testing.assert_allclose(panel.direction, [0.0, 1.0, 0.0], atol=1e-12, err_msg="-Z after rotateX 90")
    np.testing.assert_allclose(np.linalg.norm(panel.axis_u), 1.0, err_msg="half width")
    np.testing.assert_allclose(lights["/World/Disk"].color, np.full(3, 1.0 / (math.pi * 0.25)), rtol=1e-6)
    from pxr import UsdLux as lux

    warm = np.array(lux.BlackbodyTemperatureAsRgb(3000.0))
    np.testing.assert_allclose(lights["/World/Sky"].color, warm, rtol=1e-6, err_msg="blackbody tint")
    assert lights["/World/Bulb"].kind == "point"
    albedo = read_albedo(stage, ["/World/Painted", "/World/Shaded", "/World/Plain"])
    corner = 0  # the first point belongs to the first (red) quad only
    np.testing.assert_allclose(albedo[0][corner], [1.0, 0.0, 0.0], err_msg="uniform displayColor")
    np.testing.assert_allclose(albedo[1], np.broadcast_to([0.1, 0.2, 0.9], (9, 3)), rtol=1e-6, err_msg="material")
    np.testing.assert_allclose(albedo[2], 0.5, err_msg="default albedo")

"""Implicit surfaces (UsdGeom Sphere, Cube, Cylinder, Cone, Capsule, Plane) occlude as tessellations of themselves."""

import math

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

import warp_ao
from warp_ao.cli import main
from warp_ao.scenes import primitives
from warp_ao.usd.implicit import tessellate

CAPSULE_VOLUME = math.pi * 0.3**2 * 1.0 + 4 / 3 * math.pi * 0.3**3

# type, attributes, axis, analytic volume, analytic extent (half sizes along x, y, z), relative volume tolerance
SHAPES = [
    ("Sphere", {"radius": 0.7}, None, 4 / 3 * math.pi * 0.7**3, (0.7, 0.7, 0.7), 0.02),
    ("Cube", {"size": 1.3}, None, 1.3**3, (0.65, 0.65, 0.65), 1e-6),
    ("Cylinder", {"radius": 0.4, "height": 2.0}, "Z", math.pi * 0.16 * 2.0, (0.4, 0.4, 1.0), 0.01),
    ("Cylinder", {"radius": 0.4, "height": 2.0}, "X", math.pi * 0.16 * 2.0, (1.0, 0.4, 0.4), 0.01),
    ("Cone", {"radius": 0.5, "height": 1.5}, "Y", math.pi * 0.25 * 1.5 / 3, (0.5, 0.75, 0.5), 0.01),
    (
        "Capsule",
        {"radius": 0.3, "height": 1.0},
        "Z",
        CAPSULE_VOLUME,
        (0.3, 0.3, 0.8),
        0.02,
    ),
]


def define(stage, kind, path, attributes, axis):
    prim = getattr(UsdGeom, kind).Define(stage, path).GetPrim()
    for name, value in attributes.items():
        prim.GetAttribute(name).Set(value)
    if axis is not None:
        prim.GetAttribute("axis").Set(axis)
    return prim


@pytest.mark.parametrize("kind, attributes, axis, volume, half, tolerance", SHAPES)
def test_tessellations_are_closed_outward_and_true_to_size(kind, attributes, axis, volume, half, tolerance):
    """Each closed tessellation bounds the schema's extent exactly (vertices lie on the surface), is watertight and
    outward (positive signed volume), and holds the analytic volume within its tessellation error."""
    stage = Usd.Stage.CreateInMemory()
    points, counts, indices = tessellate(define(stage, kind, "/S", attributes, axis))
    np.testing.assert_allclose(points.max(axis=0), half, atol=1e-6)
    np.testing.assert_allclose(points.min(axis=0), -np.asarray(half), atol=1e-6)
    edges = {}
    start = 0
    for count in counts:
        face = indices[start : start + count]
        start += count
        for a, b in zip(face, np.roll(face, -1), strict=True):
            edges[(int(a), int(b))] = edges.get((int(a), int(b)), 0) + 1
    assert all(n == 1 and (b, a) in edges for (a, b), n in edges.items()), "every edge once each way: watertight"
    measured = primitives.signed_volume(points, counts, indices)
    assert measured > 0.0
    np.testing.assert_allclose(measured, volume, rtol=tolerance)


def test_a_cone_points_along_its_axis_and_a_plane_faces_along_it():
    stage = Usd.Stage.CreateInMemory()
    points, _, _ = tessellate(define(stage, "Cone", "/C", {"radius": 0.5, "height": 1.0}, "X"))
    assert np.isclose(points[:, 0].max(), 0.5) and np.count_nonzero(np.isclose(points[:, 0], 0.5)) == 1, "one apex"
    for axis, normal in [("X", 0), ("Y", 1), ("Z", 2)]:
        points, counts, indices = tessellate(define(stage, "Plane", f"/P{axis}", {"width": 2.0, "length": 3.0}, axis))
        assert np.ptp(points[:, normal]) == 0.0
        a, b, c = points[indices[:3]]
        assert np.cross(b - a, c - a)[normal] > 0.0, f"the plane's normal is +{axis}"
        width_axis, length_axis = {"X": (2, 1), "Y": (0, 2), "Z": (0, 1)}[axis]
        assert np.ptp(points[:, width_axis]) == 2.0 and np.ptp(points[:, length_axis]) == 3.0


def sphere_over_ground(path, heights, *, radius=0.5):
    """A ground mesh and a Sphere prim (one time sample per frame of its height, or one static height)."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(len(heights))
    UsdGeom.Xform.Define(stage, "/World")
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(8.0, 16))
    sphere = UsdGeom.Sphere.Define(stage, "/World/Ball")
    if isinstance(radius, dict):
        for t, r in radius.items():
            sphere.GetRadiusAttr().Set(r, t)
    else:
        sphere.GetRadiusAttr().Set(radius)
    translate = sphere.AddTranslateOp()
    for t, h in enumerate(heights, start=1):
        translate.Set(Gf.Vec3d(0.0, h, 0.0), t) if len(heights) > 1 else translate.Set(Gf.Vec3d(0.0, h, 0.0))
    stage.GetRootLayer().Save()
    return path


def centre_ao(path):
    """``primvars:ao`` of the ground's centre vertex, by time."""
    stage = Usd.Stage.Open(str(path))
    attribute = stage.GetPrimAtPath("/World/Ground").GetAttribute("primvars:ao")
    centre = 8 * 17 + 8
    return {float(t): float(attribute.Get(t)[centre]) for t in attribute.GetTimeSamples()} or {
        -1.0: float(attribute.Get()[centre])
    }


@pytest.mark.parametrize("height", [1.0, 2.0])
def test_a_sphere_prim_shadows_the_ground_as_the_closed_form(tmp_path, height):
    """Below a sphere of radius R whose centre is h overhead, accessibility is 1 - (R/h)^2 (the cosine-weighted
    share of the cap it hides). The 32-sided tessellation's silhouette holds 0.6% less area."""
    out = tmp_path / "ao.usda"
    summary = warp_ao.bake(sphere_over_ground(tmp_path / "s.usda", [height]), out, workers=1)
    assert summary.mesh_count == 1, "the implicit sphere is not baked"
    expected = 1.0 - (0.5 / height) ** 2
    np.testing.assert_allclose(centre_ao(out)[-1.0], expected, atol=0.01)


def test_an_animated_radius_retessellates_every_frame(tmp_path):
    """A time-sampled radius grows the sphere's shadow frame by frame, each frame as the closed form."""
    radii = {1: 0.3, 2: 0.5, 3: 0.7}
    out = tmp_path / "ao.usdc"
    warp_ao.bake(sphere_over_ground(tmp_path / "s.usda", [1.5, 1.5, 1.5], radius=radii), out, workers=1)
    got = centre_ao(out)
    for t, r in radii.items():
        np.testing.assert_allclose(got[float(t)], 1.0 - (r / 1.5) ** 2, atol=0.01, err_msg=f"frame {t}")


def test_a_cube_floor_matches_the_same_box_as_a_mesh(tmp_path):
    """A scaled Cube floor shadows a ball exactly as the mesh of the same box under the same transform."""
    values = []
    for floor in ("implicit", "mesh"):
        stage = Usd.Stage.CreateNew(str(tmp_path / f"{floor}.usda"))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.Xform.Define(stage, "/World")
        primitives.define_mesh(stage, "/World/Ball", *primitives.uv_sphere(0.3, (0.0, 0.33, 0.0), 24, 12))
        if floor == "implicit":
            gprim = UsdGeom.Cube.Define(stage, "/World/Floor")
            gprim.GetSizeAttr().Set(1.0)
        else:
            unit = UsdGeom.Cube.Define(stage, "/Unit")
            unit.GetSizeAttr().Set(1.0)
            arrays = tessellate(unit.GetPrim())
            stage.RemovePrim("/Unit")
            gprim = UsdGeom.Mesh(primitives.define_mesh(stage, "/World/Floor", *arrays))
        gprim.AddScaleOp().Set(Gf.Vec3f(3.0, 0.1, 3.0))
        stage.GetRootLayer().Save()
        out = tmp_path / f"{floor}_ao.usda"
        warp_ao.bake(tmp_path / f"{floor}.usda", out, workers=1)
        baked = Usd.Stage.Open(str(out))
        values.append(np.asarray(baked.GetPrimAtPath("/World/Ball").GetAttribute("primvars:ao").Get()))
    np.testing.assert_array_equal(values[0], values[1])
    assert values[0].min() < 0.5, "the floor shadows the ball's underside"


def test_naming_an_implicit_surface_says_it_has_no_vertices(tmp_path, capsys):
    src = sphere_over_ground(tmp_path / "s.usda", [1.0])
    assert main(["bake", str(src), "-o", str(tmp_path / "ao.usda"), "--mesh", "/World/Ball"]) == 1
    assert "/World/Ball is an implicit Sphere: it occludes, but has no vertices to bake" in capsys.readouterr().err


def test_a_bad_radius_is_one_line(tmp_path, capsys):
    src = sphere_over_ground(tmp_path / "s.usda", [1.0], radius=-0.5)
    out = tmp_path / "ao.usda"
    assert main(["bake", str(src), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "Sphere /World/Ball has radius -0.5; it must be finite and positive" in err and err.count("\n") == 1
    assert not out.exists()


def test_an_implicit_floor_bounces_its_own_colour(tmp_path):
    """A red Cube floor's albedo is its constant displayColor at every point of its tessellation, and under a
    distant light it bounces red light onto the underside of a white ball above it."""
    from pxr import UsdLux

    from warp_ao.usd.materials import read_albedo
    from warp_ao.usd.reader import read_baked_primvar

    stage = Usd.Stage.CreateNew(str(tmp_path / "lit.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.Xform.Define(stage, "/World")
    ball = UsdGeom.Mesh(primitives.define_mesh(stage, "/World/Ball", *primitives.uv_sphere(0.3, (0, 0.45, 0), 24, 12)))
    ball.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([(0.9, 0.9, 0.9)])
    floor = UsdGeom.Cube.Define(stage, "/World/Floor")
    floor.GetSizeAttr().Set(1.0)
    floor.AddScaleOp().Set(Gf.Vec3f(4.0, 0.1, 4.0))
    floor.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([(0.8, 0.1, 0.1)])
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(2.0)
    UsdGeom.XformCommonAPI(sun).SetRotate(Gf.Vec3f(-60.0, 0.0, 0.0))
    stage.GetRootLayer().Save()
    count = len(tessellate(floor.GetPrim())[0])
    albedo = read_albedo(stage, ["/World/Floor", "/World/Floor"], point_counts=[count, count])
    assert albedo[0] is albedo[1], "read once for a repeated path"
    np.testing.assert_allclose(albedo[0], np.broadcast_to([0.8, 0.1, 0.1], (count, 3)), rtol=1e-6)
    out = tmp_path / "lit_ao.usda"
    warp_ao.bake(tmp_path / "lit.usda", out, workers=1)
    indirect = read_baked_primvar(out, "indirectIrradiance")["/World/Ball"]
    underside = indirect[next(iter(indirect))][0]  # the bottom pole faces the floor
    assert underside[0] > 3.0 * underside[1] > 0.0, underside

"""Bad lights and colours through the command line: one line on stderr, exit status 1, no output file."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux, Vt

from warp_ao.cli import main
from warp_ao.irradiance import pack_lights
from warp_ao.lights import Light
from warp_ao.scene import InputError
from warp_ao.scenes import primitives


def _sphere(stage, **attrs):
    light = UsdLux.SphereLight.Define(stage, "/World/Light")
    light.AddTranslateOp().Set(Gf.Vec3d(0.0, 2.0, 0.0))
    light.CreateRadiusAttr(attrs.get("radius", 0.1))
    light.CreateIntensityAttr(attrs.get("intensity", 10.0))
    light.CreateColorAttr(Gf.Vec3f(*attrs.get("color", (1.0, 1.0, 1.0))))


def _rect(stage, width, height, scale=1.0):
    light = UsdLux.RectLight.Define(stage, "/World/Light")
    light.AddTranslateOp().Set(Gf.Vec3d(0.0, 2.0, 0.0))
    light.AddRotateXOp().Set(-90.0)  # emit downwards
    light.AddScaleOp().Set(Gf.Vec3f(scale, scale, scale))
    light.CreateWidthAttr(width)
    light.CreateHeightAttr(height)
    light.CreateIntensityAttr(5.0)


def _disk(stage, radius):
    light = UsdLux.DiskLight.Define(stage, "/World/Light")
    light.AddTranslateOp().Set(Gf.Vec3d(0.0, 2.0, 0.0))
    light.AddRotateXOp().Set(-90.0)
    light.CreateRadiusAttr(radius)
    light.CreateIntensityAttr(5.0)


def _distant(stage, **attrs):
    light = UsdLux.DistantLight.Define(stage, "/World/Light")
    light.CreateIntensityAttr(attrs.get("intensity", 1.0))
    light.CreateColorAttr(Gf.Vec3f(*attrs.get("color", (1.0, 1.0, 1.0))))


def _nan_display_color(stage):
    _distant(stage)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Plane"))
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(float("nan"), 0.5, 0.5)]))


NAN = float("nan")
CASES = [
    ("negative sphere intensity", lambda s: _sphere(s, intensity=-3.0), "intensity must be >= 0, got -3.0"),
    ("negative distant intensity", lambda s: _distant(s, intensity=-1.0), "intensity must be >= 0, got -1.0"),
    ("negative colour channel", lambda s: _sphere(s, color=(1.0, -0.5, 1.0)), "color must be >= 0 in every channel"),
    ("NaN light colour", lambda s: _sphere(s, color=(NAN, 1.0, 1.0)), "non-finite intensity, exposure or color"),
    ("NaN intensity", lambda s: _distant(s, intensity=NAN), "non-finite intensity, exposure or color"),
    ("NaN displayColor", _nan_display_color, "albedo of mesh 0 is not finite (a NaN displayColor"),
    ("rect of zero width", lambda s: _rect(s, 0.0, 1.0), "a RectLight needs width and height > 0"),
    ("rect of zero height", lambda s: _rect(s, 1.0, 0.0), "a RectLight needs width and height > 0"),
    ("rect scaled to nothing", lambda s: _rect(s, 1.0, 1.0, scale=0.0), "a RectLight needs width and height > 0"),
    ("disk of zero radius", lambda s: _disk(s, 0.0), "a DiskLight needs a radius > 0 (after its transform), got 0.0"),
    ("negative sphere radius", lambda s: _sphere(s, radius=-0.5), "radius must be >= 0, got -0.5"),
]


@pytest.mark.parametrize("name, author, message", CASES, ids=[c[0] for c in CASES])
def test_bad_light_is_one_line_and_leaves_no_file(tmp_path, capsys, name, author, message):
    src = primitives.write_static_stage(tmp_path / "src.usda", {"Plane": primitives.grid_plane(1.0, 3)})
    stage = Usd.Stage.Open(str(src))
    author(stage)
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usdc"
    status = main(["bake", str(src), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status == 1, err
    assert err.startswith("warp-ao: error:") and "\n" not in err, err
    assert "Traceback" not in err
    assert message in err, err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name not in ("src.usda",)], "no other file may remain"


def test_good_lights_bake(tmp_path, capsys):
    """The same stage with sound lights bakes (the cases above fail for their light alone)."""
    src = primitives.write_static_stage(tmp_path / "src.usda", {"Plane": primitives.grid_plane(1.0, 3)})
    stage = Usd.Stage.Open(str(src))
    _rect(stage, 1.0, 1.0)
    stage.GetRootLayer().Save()
    out = tmp_path / "out.usdc"
    assert main(["bake", str(src), "-o", str(out), "--quiet"]) == 0, capsys.readouterr().err
    baked = Usd.Stage.Open(str(out))
    direct = np.asarray(baked.GetPrimAtPath("/World/Plane").GetAttribute("primvars:directIrradiance").Get(1.0))
    assert np.isfinite(direct).all() and (direct > 0).any()


@pytest.mark.parametrize(
    "light, message",
    [
        (Light("point", "/P", np.array([1.0, -1.0, 1.0])), "color must be finite and >= 0"),
        (Light("distant", "/D", np.array([np.nan, 1.0, 1.0])), "color must be finite and >= 0"),
        (Light("sphere", "/S", np.ones(3), radius=0.0), "a sphere light needs a radius > 0"),
        (Light("rect", "/R", np.ones(3), axis_u=np.array([1.0, 0, 0]), axis_v=np.zeros(3)), "needs an area > 0"),
        (Light("disk", "/K", np.ones(3)), "a disk light needs an area > 0"),
        (Light("point", "/P", np.ones(3), position=np.array([np.inf, 0, 0])), "position and direction must be"),
    ],
)
def test_light_descriptions_are_validated(light, message):
    """Lights built through the API (not read from a stage) are checked when the solvers pack them."""
    with pytest.raises(InputError, match=message):
        pack_lights([light])

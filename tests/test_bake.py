"""End to end: the CLI and API bake real stages; the output layer follows the conventions; bad input fails cleanly."""

import hashlib
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

import warp_ao
from warp_ao.cli import main
from warp_ao.scenes import primitives
from warp_ao.scenes.demo import write_demo


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """The README's demo at its default settings, written once for this module."""
    return write_demo(tmp_path_factory.mktemp("demo") / "demo.usda")


@pytest.fixture(scope="module")
def demo_baked(demo, tmp_path_factory):
    """The demo baked by the CLI, plus the input's digest before the bake."""
    before = digest(demo)
    out = tmp_path_factory.mktemp("baked") / "demo_ao.usdc"
    assert main(["bake", str(demo), "-o", str(out), "--quiet"]) == 0
    return out, before


def test_cli_bakes_demo(demo, demo_baked):
    out, before = demo_baked
    assert digest(demo) == before, "the input file must not change"
    stage = Usd.Stage.Open(str(out))
    source = Usd.Stage.Open(str(demo))
    frames = np.arange(source.GetStartTimeCode(), source.GetEndTimeCode() + 1)
    assert len(frames) >= 24
    meshes = [p for p in source.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) >= 5
    for src in meshes:
        prim = stage.GetPrimAtPath(src.GetPath())
        point_count = len(UsdGeom.Mesh(src).GetPointsAttr().Get())
        ao = UsdGeom.PrimvarsAPI(prim).GetPrimvar("ao")
        assert ao and ao.GetInterpolation() == UsdGeom.Tokens.vertex
        assert ao.GetTypeName() == Sdf.ValueTypeNames.FloatArray
        np.testing.assert_array_equal(ao.GetAttr().GetTimeSamples(), frames, err_msg=f"{src.GetPath()} samples")
        for t in frames[[0, len(frames) // 2, -1]]:
            value = np.asarray(ao.Get(t))
            assert value.shape == (point_count,)
            assert np.isfinite(value).all() and value.min() >= 0.0 and value.max() <= 1.0
        bent = np.asarray(UsdGeom.PrimvarsAPI(prim).GetPrimvar("bentNormal").Get(frames[0]))
        np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-4)
    # The figure really is occluded somewhere (armpits, contact), and open elsewhere.
    all_ao = np.concatenate(
        [UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(m.GetPath())).GetPrimvar("ao").Get(frames[-1]) for m in meshes]
    )
    assert all_ao.min() < 0.3 and all_ao.max() > 0.95


def test_output_layer_conventions(demo, demo_baked):
    out, _ = demo_baked
    layer = Sdf.Layer.FindOrOpen(str(out))
    source = Usd.Stage.Open(str(demo))
    assert len(layer.subLayerPaths) == 1
    assert (out.parent / layer.subLayerPaths[0]).resolve() == demo.resolve()
    assert layer.timeCodesPerSecond == source.GetTimeCodesPerSecond()
    assert layer.startTimeCode == source.GetStartTimeCode() and layer.endTimeCode == source.GetEndTimeCode()
    assert layer.pseudoRoot.GetInfo("upAxis") == UsdGeom.GetStageUpAxis(source)
    assert layer.pseudoRoot.GetInfo("metersPerUnit") == UsdGeom.GetStageMetersPerUnit(source)
    assert layer.defaultPrim == source.GetDefaultPrim().GetName()
    for spec in layer.rootPrims:
        assert spec.specifier == Sdf.SpecifierOver, "the output only authors overs"
    assert "warp_ao" in layer.customLayerData
    assert not list(out.parent.glob(".*tmp*")), "no temporary file may remain"


def test_frame_spec_and_mesh_selection(demo, tmp_path):
    out = tmp_path / "part.usda"
    arm = "/World/Figure/Body/ArmL"
    assert main(["bake", str(demo), "-o", str(out), "--frames", "2:10x4", "--mesh", arm, "--quiet"]) == 0
    stage = Usd.Stage.Open(str(out))
    ao = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(arm)).GetPrimvar("ao")
    assert ao.GetAttr().GetTimeSamples() == [2.0, 6.0, 10.0]
    torso = stage.GetPrimAtPath("/World/Figure/Body/Torso")
    assert not UsdGeom.PrimvarsAPI(torso).HasPrimvar("ao"), "only the selected mesh is baked"


def test_subprocess_run(demo, tmp_path):
    out = tmp_path / "sub.usdc"
    result = subprocess.run(
        [sys.executable, "-m", "warp_ao.cli", "bake", str(demo), "-o", str(out), "--frames", "1:2"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "baked 2 frames" in result.stdout
    assert out.exists()


def test_bake_without_lights_does_not_import_the_lighting_kernels(demo, tmp_path):
    """Importing the lighting and path-tracing kernel modules parses their source (about 0.05 s of start-up): a
    stage without UsdLux lights bakes without them."""
    out = tmp_path / "unlit.usdc"
    code = (
        "import sys, warp_ao; "
        f"warp_ao.bake({str(demo)!r}, {str(out)!r}, frames='1:2', workers=1); "
        "keys = ('light', 'lux', 'irradiance', 'pathtrace'); "
        "print(sorted(m for m in sys.modules if m.startswith('warp_ao') and any(k in m for k in keys)))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "['warp_ao.lights', 'warp_ao.usd.lux']"


def write_moving_stage(path: Path, *, time_codes_per_second=30.0, end=5.5, mode="transform"):
    """A sphere that moves down towards a plane over the frames, by transform or by time-sampled points."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(end)
    stage.SetTimeCodesPerSecond(time_codes_per_second)
    UsdGeom.Xform.Define(stage, "/World")
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(4.0, 24))
    points, counts, indices = primitives.uv_sphere(0.5, segments=24, rings=12)
    heights = {t: 1.6 - 0.2 * t for t in range(1, 7)}
    if mode == "transform":
        xform = UsdGeom.Xform.Define(stage, "/World/Mover")
        primitives.define_mesh(stage, "/World/Mover/Ball", points, counts, indices)
        op = xform.AddTranslateOp()
        for t, h in heights.items():
            op.Set(Gf.Vec3d(0, h, 0), t)
    else:
        ball = primitives.define_mesh(stage, "/World/Ball", points, counts, indices)
        for t, h in heights.items():
            ball.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points + np.float32([0, h, 0])), t)
    primitives.export_stage(stage, path)
    return heights


@pytest.mark.parametrize("mode", ["transform", "points"])
def test_animated_meshes_follow_the_frames(tmp_path, mode):
    """Transform-animated and time-sampled meshes move; odd frame rates and a fractional end time work."""
    src = tmp_path / f"moving_{mode}.usda"
    write_moving_stage(src, mode=mode)
    out = tmp_path / "moving_ao.usda"
    summary = warp_ao.bake(src, out, workers=1)
    assert summary.frame_count == 5, "end time 5.5 from 1 in steps of 1 gives frames 1..5"
    stage = Usd.Stage.Open(str(out))
    assert stage.GetTimeCodesPerSecond() == 30.0
    ground = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Ground")).GetPrimvar("ao")
    below = [float(np.min(ground.Get(t))) for t in range(1, 6)]
    # The sphere comes closer every frame, so the ground under it darkens monotonically.
    assert all(a > b for a, b in zip(below, below[1:], strict=False)), below
    assert below[-1] < 0.6 and below[0] > 0.6


def test_static_scene_samples(tmp_path):
    src = primitives.write_static_stage(tmp_path / "static.usda", {"Plane": primitives.grid_plane(2.0, 8)})
    out = tmp_path / "static_ao.usda"
    warp_ao.bake(src, out)
    stage = Usd.Stage.Open(str(out))  # keep the stage alive while its prims are used
    ao = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Plane")).GetPrimvar("ao")
    np.testing.assert_allclose(ao.Get(1), 1.0, err_msg="a lone plane is fully open")
    assert ao.GetAttr().GetNumTimeSamples() == 0, "a fully static scene writes a default value, not samples"


def _write_broken(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.usda"
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, "/World")
    if kind == "no_meshes":
        UsdGeom.Sphere.Define(stage, "/World/Sphere")
    elif kind == "nan_points":
        points, counts, indices = primitives.grid_plane(1.0, 3)
        points[4, 1] = np.nan
        primitives.define_mesh(stage, "/World/Plane", points, counts, indices)
    elif kind == "bad_holes":
        plane = primitives.define_mesh(stage, "/World/Plane", *primitives.grid_plane(1.0, 3))
        plane.CreateHoleIndicesAttr([2, 9])  # 9 faces: 0..8
    elif kind == "nan_transform":
        xform = UsdGeom.Xform.Define(stage, "/World/Mover")
        xform.AddTranslateOp().Set(Gf.Vec3d(0.0, float("nan"), 0.0))
        primitives.define_mesh(stage, "/World/Mover/Plane", *primitives.grid_plane(1.0, 3))
    elif kind == "bad_influences":
        root = UsdSkel.Root.Define(stage, "/World/Rig")
        skel = UsdSkel.Skeleton.Define(stage, "/World/Rig/Skel")
        skel.CreateJointsAttr(["a"])
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1)]))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1)]))
        mesh = primitives.define_mesh(stage, "/World/Rig/Plane", *primitives.grid_plane(1.0, 3))
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateJointIndicesPrimvar(False, 1).Set(Vt.IntArray([0] * 5))  # 9 points, 5 influences
        binding.CreateJointWeightsPrimvar(False, 1).Set(Vt.FloatArray([1.0] * 5))
        UsdSkel.BindingAPI.Apply(root.GetPrim())
    primitives.export_stage(stage, path)
    return path


@pytest.mark.parametrize(
    ("case", "extra", "message"),
    [
        ("missing", [], "not found"),
        ("no_meshes", [], "no visible meshes"),
        ("nan_points", [], "NaN"),
        ("nan_transform", [], "NaN"),
        ("bad_holes", [], "mesh /World/Plane has hole indices outside its 9 faces"),
        ("bad_influences", [], "/World/Rig/Plane"),
        ("good", ["--frames", "3:1:x"], "frame spec"),
        ("good", ["--mesh", "/World/Nothing"], "/World/Nothing; its meshes are /World/Plane ('warp-ao info' lists"),
        ("good", ["--mesh", "/World/Plan"], "no visible mesh at or below /World/Plan; did you mean /World/Plane?"),
        ("good", ["--mesh", "/Wrld"], "did you mean /World?"),
        ("good", ["--mesh", "not a path"], "mesh path"),
        ("good", ["--resolution", "25"], "resolution"),
        ("good", ["--device", "gpu7"], "device 'gpu7' is not available"),
    ],
)
def test_bad_input_is_one_line_and_leaves_no_file(tmp_path, capsys, case, extra, message):
    if case == "missing":
        src = tmp_path / "missing.usda"
    elif case == "good":
        src = primitives.write_static_stage(tmp_path / "good.usda", {"Plane": primitives.grid_plane(1.0, 3)})
    else:
        src = _write_broken(tmp_path, case)
    out = tmp_path / "out.usdc"
    status = main(["bake", str(src), "-o", str(out), "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert status == 1
    assert err.startswith("warp-ao: error:") and "\n" not in err, err
    assert "Traceback" not in err
    assert message in err, err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if "tmp" in p.name], "no temporary file may remain"


@pytest.mark.parametrize(
    "text, cause",
    [
        ("this is not usd", "garbage.usda> is not a valid usda layer"),
        ('#usda 1.0\ndef Xform "A" {\n  float x =\n}\n', "garbage.usda:3:3: Expected }"),  # the parser's line
    ],
)
def test_unreadable_file(tmp_path, capsys, text, cause):
    """A file USD cannot read is one line that gives USD's cause, not its C++ function and source file."""
    src = tmp_path / "garbage.usda"
    src.write_text(text)
    assert main(["bake", str(src), "-o", str(tmp_path / "o.usdc")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"warp-ao: error: cannot open {src} as USD: ") and "\n" not in err, err
    assert cause in err and "stage.cpp" not in err and "pxrInternal" not in err, err


def test_info_lists_meshes(demo, capsys):
    assert main(["info", str(demo)]) == 0
    out = capsys.readouterr().out
    assert "skeleton /World/Figure/Skel" in out
    assert "mesh /World/Ground" in out and "static" in out
    assert "skinned (classicLinear" in out
    assert "frames 1..48 (48)" in out


def test_compare_against_reference(demo, demo_baked, tmp_path, capsys):
    """`compare` reports zero error against itself and the true error against a ray-traced reference."""
    import json

    from warp_ao.compare import compare_bakes

    out, _ = demo_baked
    same = compare_bakes(out, out)
    assert same.overall.mean_abs == 0.0 and same.overall.max == 0.0 and same.overall.temporal == 0.0
    reference = tmp_path / "ref.usdc"
    assert (
        main(
            [
                "bake",
                str(demo),
                "-o",
                str(reference),
                "--method",
                "raytrace",
                "--samples",
                "16",
                "--frames",
                "1:3",
                "--quiet",
            ]
        )
        == 0
    )
    assert main(["compare", str(out), str(reference), "--json", "--sample", "500"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["frames"]) == {"1", "2", "3"}
    overall = report["overall"]
    assert overall["count"] == 1500
    assert 0.0 < overall["mean_abs"] < 0.2 and overall["p95"] >= overall["mean_abs"]
    assert overall["temporal"] is not None
    # Recompute one frame's mean error by hand from the two layers.
    from warp_ao.usd.reader import read_baked_primvar

    baked, ref = read_baked_primvar(out), read_baked_primvar(reference)
    full = compare_bakes(out, reference)
    by_hand = np.mean(np.abs(np.concatenate([baked[m][2.0] - ref[m][2.0] for m in sorted(ref)])))
    np.testing.assert_allclose(full.frames[2.0].mean_abs, by_hand, rtol=1e-6)


def test_display_color_and_recorded_settings(demo, demo_baked):
    """displayColor mirrors the accessibility as grey; the settings used are in customLayerData."""
    import json

    out, _ = demo_baked
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath("/World/Figure/Body/Torso")
    primvars = UsdGeom.PrimvarsAPI(prim)
    ao = np.asarray(primvars.GetPrimvar("ao").Get(12))
    color = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
    assert color.GetInterpolation() == UsdGeom.Tokens.vertex
    # Indexed: 256 greys and an index per vertex, the AO quantised to within half a level.
    assert color.IsIndexed() and len(color.Get(12)) == 256
    np.testing.assert_allclose(
        np.asarray(color.ComputeFlattened(12)), np.repeat(ao[:, None], 3, axis=1), atol=0.5 / 255 + 1e-6
    )
    settings = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
    assert settings["method"] == "disk" and settings["passes"] == 2 and settings["shadow_term"] == "form-factor"


def test_display_color_never_replaces_the_assets_own(tmp_path):
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, "/World")
    mesh = primitives.define_mesh(stage, "/World/Plane", *primitives.grid_plane(1.0, 3))
    mesh.CreateDisplayColorPrimvar().Set(Vt.Vec3fArray([Gf.Vec3f(1, 0, 0)]))
    src = primitives.export_stage(stage, tmp_path / "red.usda")
    out = tmp_path / "red_ao.usda"
    warp_ao.bake(src, out)
    composed = Usd.Stage.Open(str(out))
    color = UsdGeom.Mesh(composed.GetPrimAtPath("/World/Plane")).GetDisplayColorPrimvar().Get()
    assert list(color) == [Gf.Vec3f(1, 0, 0)], "the asset's own displayColor stays"


def test_host_points_outlive_the_next_frame(demo):
    """Each frame's host points are a copy: keeping them (a ray tracer's build pose, an animation's frames) must not
    see the next frame's points, as a view of Warp's CPU memory would."""
    from warp_ao.geometry import SceneGeometry
    from warp_ao.usd.reader import StageReader

    reader = StageReader(demo)
    geometry = SceneGeometry(reader.scene)
    geometry.update(reader.pose(1.0))
    first = geometry.check_finite()
    kept = first.copy()
    geometry.update(reader.pose(24.0))
    later = geometry.check_finite()
    np.testing.assert_array_equal(first, kept, err_msg="frame 1's points changed when frame 24 was computed")
    assert np.abs(later - first).max() > 0.05, "the figure moves between frames 1 and 24"


@pytest.mark.parametrize("visibility", ["microbuffer", "sum"])
def test_visibility_flag_is_recorded(tmp_path, visibility):
    """``--visibility`` picks the disk method's occluder combination; it is recorded with the output."""
    import json

    src = write_demo(tmp_path / "demo.usda", frames=2, detail=0.3)
    out = tmp_path / f"{visibility}.usdc"
    assert main(["bake", str(src), "-o", str(out), "--visibility", visibility, "--quiet"]) == 0
    recorded = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
    assert recorded["visibility"] == visibility and recorded["resolution"] == 24
    ao = warp_ao.usd.reader.read_baked_primvar(out, "ao")
    torso = ao["/World/Figure/Body/Torso"][1.0]
    assert np.isfinite(torso).all() and 0.0 <= torso.min() and torso.max() <= 1.0


def test_elevation_step_flag_is_recorded_and_used(tmp_path):
    """``--elevation-step inf`` gives every microbuffer cell one near-field ray; it is recorded with the output and
    changes only what the rim cells' extra rays see (a few thousandths)."""
    import json

    src = write_demo(tmp_path / "demo.usda", frames=2, detail=0.3)
    results = {}
    for step in ("inf", "0.2"):
        out = tmp_path / f"step_{step}.usdc"
        assert main(["bake", str(src), "-o", str(out), "--elevation-step", step, "--quiet"]) == 0
        recorded = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
        assert float(recorded["elevation_step"]) == float(step)  # infinite values are recorded as "inf"
        ao = warp_ao.usd.reader.read_baked_primvar(out, "ao")
        results[step] = np.concatenate([ao[path][1.0] for path in sorted(ao)])
    difference = np.abs(results["inf"] - results["0.2"])
    assert difference.max() > 1e-3, "the rim cells' rays must change some vertex"
    assert difference.mean() < 5e-3, difference.mean()


@pytest.mark.parametrize("value", ["0", "-1", "nan", "wide"])
def test_elevation_step_must_be_positive(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as stop:
        main(["bake", str(tmp_path / "in.usda"), "-o", str(tmp_path / "out.usdc"), "--elevation-step", value])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("warp-ao bake: error: argument --elevation-step:"), err
    assert not (tmp_path / "out.usdc").exists()


@pytest.mark.parametrize("command", ["bake", "stitch", "info", "compare", "preview", "report", "demo"])
def test_help_shows_each_default_once(capsys, command):
    """Every option's help names its default at most once, and never a bare None or False."""
    with pytest.raises(SystemExit) as stop:
        main([command, "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    text = " ".join(out.split())  # argparse wraps at the terminal width
    assert "(default: None)" not in text and "(default: False)" not in text
    for option in re.split(r"\n(?=  \S)", out):  # one block per option or positional
        assert option.count("(default:") <= 1, option
    if command == "bake":
        assert "(default: stage range)" in text and "(default: 24)" in text


def test_frames_outside_the_stage_range_are_reported(tmp_path, capsys):
    """A frame spec that runs past the stage's range still bakes (time samples hold there), and the summary says
    how many frames lie outside it; a spec inside the range says nothing."""
    src = write_demo(tmp_path / "demo.usda", frames=3, detail=0.3)
    out = tmp_path / "ao.usdc"
    assert main(["bake", str(src), "-o", str(out), "--frames", "2:5", "--workers", "1"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("baked 4 frames") and line.endswith(
        "; 2 of the frames lie outside the stage's time range 1..3, where its animation holds still"
    ), line
    ao = warp_ao.usd.reader.read_baked_primvar(out, "ao")
    for samples in ao.values():
        np.testing.assert_array_equal(samples[5.0], samples[3.0])  # held at the last pose
    summary = warp_ao.bake(src, out, frames="1:3", workers=1)
    assert summary.frames_outside == 0 and "time range" not in summary.line()


def test_compare_a_static_bake_with_an_animated_one(tmp_path, capsys):
    """A static bake writes default values; compared with a time-sampled bake they stand for every frame, and the
    table calls them 'default' when both sides are static."""
    import json

    from warp_ao.compare import compare_bakes

    pillar = primitives.box((0.3, 1.0, 0.3), (0.0, 0.5, 0.0), subdivisions=2)
    static = primitives.write_static_stage(
        tmp_path / "static.usda", {"Ground": primitives.grid_plane(2.0, 8), "Pillar": pillar}
    )
    moving = tmp_path / "moving.usda"
    stage = Usd.Stage.Open(str(static))
    stage.GetRootLayer().Export(str(moving))
    stage = Usd.Stage.Open(str(moving))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    lift = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Pillar")).AddTranslateOp()
    for t in (1, 2, 3):
        lift.Set(Gf.Vec3d(0.0, 0.4 * (t - 1), 0.0), t)
    stage.Save()
    baked = {}
    for name, src in (("static", static), ("moving", moving)):
        baked[name] = tmp_path / f"{name}_ao.usdc"
        warp_ao.bake(src, baked[name], workers=1)
    result = compare_bakes(baked["static"], baked["moving"])
    assert sorted(result.frames) == [1.0, 2.0, 3.0]
    assert result.frames[1.0].max == 0.0, "the same pose on frame 1"
    assert 0.0 < result.frames[2.0].mean_abs < result.frames[3.0].mean_abs, "the pillar lifts further away"
    assert main(["compare", str(baked["static"]), str(baked["static"]), "--json"]) == 0
    assert list(json.loads(capsys.readouterr().out)["frames"]) == ["default"]

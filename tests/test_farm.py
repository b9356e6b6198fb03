"""What a render farm and a pipeline script expect of the library and the command line: a quiet library, exact
array inputs, negative frame specs, dome textures read by the base install, and broken references named."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import numpy as np
import pytest

import warp_ao
from warp_ao.scenes import primitives

# A tetrahedron, the smallest closed mesh: its accessibility (printed on stderr) is 1 everywhere.
_TINY_BAKE = """
import sys
import numpy as np
import warp_ao
points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
ao = warp_ao.ambient_occlusion(points, [3, 3, 3, 3], [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3], workers=1)
print("ao", ao.tolist(), file=sys.stderr)
"""


@pytest.mark.parametrize(
    ("verbose", "before", "after", "expected"),
    [
        (None, "", "", None),  # nothing on stdout
        ("0", "", "", None),
        ("1", "", "", "Warp "),  # asked for: the banner and the module loads
        (None, "", "wp.config.log_level = wp.LOG_INFO", "load on device 'cpu'"),  # asked for after the import
        (None, "wp.config.log_level = wp.LOG_ERROR", "assert wp.config.log_level == wp.LOG_ERROR", None),  # kept
    ],
)
def test_the_library_prints_nothing_on_stdout(verbose, before, after, expected):
    """A fresh interpreter that imports warp_ao and bakes a tiny mesh leaves stdout empty unless Warp's messages
    were asked for (WARP_AO_VERBOSE=1 or a log level the user set)."""
    env = {k: v for k, v in os.environ.items() if k != "WARP_AO_VERBOSE"}
    if verbose is not None:
        env["WARP_AO_VERBOSE"] = verbose
    code = f"import warp as wp\n{before}\nimport warp_ao\n{after}\n{_TINY_BAKE}"
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "ao [1.0, 1.0, 1.0, 1.0]" in run.stderr, run.stderr
    if expected is None:
        assert run.stdout == "", run.stdout
    else:
        assert expected in run.stdout, run.stdout


_TRIANGLE = np.eye(3)


@pytest.mark.parametrize(
    ("points", "counts", "indices", "message"),
    [
        (_TRIANGLE, [3], [0, 0.5, 2], "face_vertex_indices must be whole numbers, got 0.5 at entry 1"),
        (_TRIANGLE, [3], [0, 1, np.nan], "face_vertex_indices must be whole numbers, got nan at entry 2"),
        (_TRIANGLE, [3], [0, 1, np.inf], "face_vertex_indices must be whole numbers, got inf at entry 2"),
        (_TRIANGLE, [3], [True, False, True], "face_vertex_indices must be whole numbers, got booleans"),
        (_TRIANGLE, [3], ["a", "b", "c"], "face_vertex_indices must be an array of numbers"),
        (_TRIANGLE, [3], [0, 1, 1e300], r"face_vertex_indices must lie in \[0, 3\), got 4611686018427387904"),
        (_TRIANGLE, [2.5], [0, 1, 2], "face_vertex_counts must be whole numbers, got 2.5 at entry 0"),
        (_TRIANGLE, [-1, 4], [0, 1, 2], "face_vertex_counts must not be negative; face 0 has -1"),
        (_TRIANGLE, [3], [0, 1, 7], r"face_vertex_indices must lie in \[0, 3\), got 7"),
        (np.zeros((0, 3)), [], [], "points is empty: a mesh needs at least one point"),
        (np.zeros((3, 2)), [3], [0, 1, 2], r"points must have shape \[point_count, 3\], got \(3, 2\)"),
        ([["a", "b", "c"]], [3], [0, 0, 0], "points must be an array of numbers"),
        (None, [3], [0, 0, 0], "points must be an array of numbers"),
    ],
)
def test_ambient_occlusion_rejects_inexact_arrays(points, counts, indices, message):
    """Arrays that would be truncated or misread are an InputError that says what is wrong."""
    with pytest.raises(warp_ao.InputError, match=f"^{message}"):
        warp_ao.ambient_occlusion(points, counts, indices, workers=1)


def test_whole_float_indices_bake_like_integers():
    """Float index arrays whose values are whole (np.loadtxt, JSON) are accepted and give the integers' result."""
    points, counts, indices = primitives.uv_sphere(0.5, segments=8, rings=6)
    points = np.concatenate([points, points + np.float32([0.8, 0.0, 0.0])])  # two overlapping balls occlude
    counts = np.concatenate([counts, counts])
    indices = np.concatenate([indices, indices + len(points) // 2])
    exact = warp_ao.ambient_occlusion(points, counts, indices, workers=1)
    floats = warp_ao.ambient_occlusion(points, counts.astype(float), indices.astype(np.float32), workers=1)
    assert exact.min() < 0.9, "the balls must occlude each other for the comparison to mean something"
    np.testing.assert_allclose(floats, exact, rtol=0, atol=0)


def _skinned_arguments(**change):
    points, counts, indices = primitives.grid_plane(1.0, 3)
    n = len(points)
    arguments = dict(
        rest_points=points,
        face_vertex_counts=counts,
        face_vertex_indices=indices,
        joint_indices=np.zeros((n, 1)),
        joint_weights=np.ones((n, 1)),
    )
    options = {k: change.pop(k) for k in list(change) if k in ("joint_count",)}
    arguments.update(change)
    return arguments, options


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rest_points": np.zeros((0, 3))}, "rest_points is empty: a mesh needs at least one point"),
        ({"face_vertex_indices": np.full(64, 0.5)}, "face_vertex_indices must be whole numbers, got 0.5 at entry 0"),
        ({"joint_indices": np.full((16, 1), 0.5)}, "joint_indices must be whole numbers, got 0.5 at entry 0"),
        ({"joint_indices": np.zeros((16, 0))}, r"joint_indices must have shape \[16, influence_count\]"),
        ({"joint_weights": np.full((16, 1), "x")}, "joint_weights must be an array of numbers"),
        ({"joint_count": 1.5}, "joint_count must be whole numbers, got 1.5 at entry 0"),
        ({"joint_count": 0}, r"joint_count must be one whole number of at least 1, got 0"),
    ],
)
def test_skinned_mesh_rejects_inexact_arrays(change, message):
    arguments, options = _skinned_arguments(**change)
    with pytest.raises(warp_ao.InputError, match=f"^{message}"):
        warp_ao.SkinnedMesh(*arguments.values(), **options, workers=1)


def test_skinned_mesh_rejects_inexact_joint_transforms():
    arguments, options = _skinned_arguments()
    mesh = warp_ao.SkinnedMesh(*arguments.values(), **options, workers=1)
    try:
        with pytest.raises(warp_ao.InputError, match="^joint_transforms must be an array of numbers"):
            mesh.ambient_occlusion([[["a"] * 4] * 4])
        np.testing.assert_allclose(mesh.ambient_occlusion(np.eye(4)[None]), 1.0, atol=1e-6)  # a lone plane
    finally:
        mesh.close()


def _write_negative_shot(path):
    """A ball that moves over a plane on time codes -6 to -1 (a pre-roll before frame 0)."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    stage.SetStartTimeCode(-6)
    stage.SetEndTimeCode(-1)
    UsdGeom.Xform.Define(stage, "/World")
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(2.0, 4))
    mover = UsdGeom.Xform.Define(stage, "/World/Mover")
    primitives.define_mesh(stage, "/World/Mover/Ball", *primitives.uv_sphere(0.3, segments=8, rings=4))
    op = mover.AddTranslateOp()
    for t in range(-6, 0):
        op.Set(Gf.Vec3d(0.1 * t, 0.5, 0.0), t)
    return primitives.export_stage(stage, path)


@pytest.mark.parametrize(
    ("frames", "expected"),
    [
        (["--frames", "-5:-1"], [-5, -4, -3, -2, -1]),
        (["--frames", "-3"], [-3]),
        (["--frames", "-5:-1x2"], [-5, -3, -1]),
        (["--frames", "-1:-5x-2"], [-5, -3, -1]),
        (["--frames", "-2.5"], [-2.5]),
        (["--frames", "-6:0x3"], [-6, -3, 0]),
        (["--frames=-2:-1"], [-2, -1]),
        (["--frames", "-2:-1", "--mesh", "/World/Ground"], [-2, -1]),  # the flags after it still parse
    ],
)
def test_negative_frame_specs_as_users_type_them(tmp_path, capsys, frames, expected):
    from warp_ao.cli import main
    from warp_ao.usd.reader import read_baked_primvar

    src = _write_negative_shot(tmp_path / "shot.usda")
    out = tmp_path / "ao.usda"
    assert main(["bake", str(src), "-o", str(out), *frames, "--workers", "1", "--quiet"]) == 0, capsys.readouterr()
    baked = read_baked_primvar(out, "ao")
    assert sorted(baked["/World/Ground"]) == expected
    if "--mesh" in frames:
        assert list(baked) == ["/World/Ground"]


def test_a_missing_frame_spec_is_still_an_argparse_error(tmp_path, capsys):
    from warp_ao.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["bake", str(tmp_path / "in.usda"), "-o", str(tmp_path / "out.usda"), "--frames", "--quiet"])
    assert exit_.value.code == 2
    assert "--frames: expected one argument" in capsys.readouterr().err


def _srgb_to_linear(encoded):
    """The sRGB transfer function, inverted (IEC 61966-2-1)."""
    c = np.asarray(encoded, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@pytest.fixture
def base_install(monkeypatch):
    """Only the base dependencies' image library: imageio and OpenImageIO cannot be imported."""
    for name in ("imageio", "imageio.v3", "OpenImageIO"):
        monkeypatch.setitem(sys.modules, name, None)


def test_dome_images_read_with_the_base_install(tmp_path, base_install):
    """8-bit RGB and 16-bit grey PNGs and a JPEG read through Pillow alone, linearised from sRGB."""
    from PIL import Image

    from warp_ao.lights import load_latlong

    rgb = np.random.default_rng(38).integers(0, 256, size=(8, 16, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "dome.png")
    np.testing.assert_allclose(load_latlong(str(tmp_path / "dome.png")), _srgb_to_linear(rgb / 255.0), rtol=1e-6)
    grey = np.linspace(0, 65535, 8 * 16).astype(np.uint16).reshape(8, 16)
    Image.fromarray(grey).save(tmp_path / "grey16.png")
    expected = np.repeat(_srgb_to_linear(grey / 65535.0)[:, :, None], 3, axis=2)
    np.testing.assert_allclose(load_latlong(str(tmp_path / "grey16.png")), expected, rtol=1e-6, atol=1e-9)
    Image.fromarray(np.full((8, 16, 3), 200, np.uint8)).save(tmp_path / "dome.jpg")
    np.testing.assert_allclose(load_latlong(str(tmp_path / "dome.jpg")), _srgb_to_linear(200 / 255.0), atol=0.01)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("sky.hdr", b"#?RADIANCE\n", r"sky.hdr: .hdr images need OpenImageIO \(pip install 'warp-ao\[hdr\]'\)$"),
        ("sky.exr", b"v/1\x01", r"sky.exr: .exr images need OpenImageIO \(pip install 'warp-ao\[hdr\]'\)$"),
        ("sky.png", b"not a png", r"cannot read dome texture .*sky.png \(.+\)$"),
        ("missing.png", None, r"dome texture .*missing.png not found$"),
    ],
)
def test_unreadable_dome_images_say_why(tmp_path, base_install, name, content, message):
    from warp_ao.lights import load_latlong

    if content is not None:
        (tmp_path / name).write_bytes(content)
    with pytest.raises(warp_ao.InputError, match=message):
        load_latlong(str(tmp_path / name))


def _write_dome_set(folder, texture: str):
    """A plane under a DomeLight whose texture is ``texture`` (a file name beside the stage)."""
    from pxr import Sdf, Usd, UsdGeom, UsdLux

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.Xform.Define(stage, "/World")
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(2.0, 4))
    dome = UsdLux.DomeLight.Define(stage, "/World/Dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(texture))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    return primitives.export_stage(stage, folder / "set.usda")


def test_a_textured_dome_bakes_on_the_base_install(tmp_path, capsys, base_install):
    """A uniform lat-long PNG of sRGB value 200 lights an open, upward plane with pi times its linear radiance (to
    the lat-long quadrature's error over 64 rows)."""
    from PIL import Image

    from warp_ao.cli import main
    from warp_ao.usd.reader import read_baked_primvar

    Image.fromarray(np.full((64, 128, 3), 200, np.uint8)).save(tmp_path / "_domelight.png")
    src = _write_dome_set(tmp_path, "_domelight.png")
    assert main(["info", str(src)]) == 0
    assert capsys.readouterr().err == ""
    out = tmp_path / "lit.usda"
    assert main(["bake", str(src), "-o", str(out), "--workers", "1", "--quiet"]) == 0, capsys.readouterr().err
    [environment] = read_baked_primvar(out, "environmentIrradiance")["/World/Ground"].values()
    np.testing.assert_allclose(environment, np.pi * _srgb_to_linear(200 / 255.0), rtol=1e-3)  # 2.3e-4 measured


@pytest.mark.parametrize(
    ("texture", "content", "cause"),
    [
        ("_domelight.png", b"not a png", "cannot read dome texture"),
        ("_domelight.exr", b"v/1\x01", "pip install 'warp-ao[hdr]'"),
    ],
)
def test_an_unreadable_dome_stops_only_lighting(tmp_path, capsys, base_install, texture, content, cause):
    """``info`` and an ambient-occlusion bake go on (info with one warning line); a lighting bake is a one-line
    error that says why and how to bake without it, and leaves no file."""
    from warp_ao.cli import main

    (tmp_path / texture).write_bytes(content)
    src = _write_dome_set(tmp_path, texture)
    assert main(["info", str(src)]) == 0
    err = capsys.readouterr().err
    assert err.startswith("warp-ao: warning: light /World/Dome: ") and err.count("\n") == 1, err
    assert cause in err and "ambient occlusion does not need it" in err, err
    ao = tmp_path / "ao.usda"
    assert main(["bake", str(src), "-o", str(ao), "--lighting", "off", "--workers", "1", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    assert ao.exists()
    lit = tmp_path / "lit.usda"
    assert main(["bake", str(src), "-o", str(lit), "--workers", "1", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("warp-ao: error: light /World/Dome: ") and err.count("\n") == 1, err
    assert cause in err and "--lighting off" in err, err
    assert not lit.exists() and not [p for p in tmp_path.iterdir() if "tmp" in p.name]


def _ours(stderr: str) -> str:
    """stderr without Warp's own start-up warning (no CUDA driver on a CPU-only machine)."""
    return "".join(line for line in stderr.splitlines(keepends=True) if not line.startswith("Warp CUDA warning"))


def _write_layout(folder, arcs: list[tuple[str, str]], *, sublayer: str | None = None):
    """A layout of teapots, each ``(kind, asset)``: a reference or payload to ``asset`` (a file beside it, written
    when its name starts with "teapot", garbage when with "garbage", absent otherwise); and maybe a sublayer."""
    from pxr import Usd, UsdGeom

    asset = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(asset, "/Teapot")
    primitives.define_mesh(asset, "/Teapot/Body", *primitives.uv_sphere(0.3, segments=8, rings=4))
    asset.SetDefaultPrim(asset.GetPrimAtPath("/Teapot"))
    for _, name in arcs:
        if name.startswith("teapot"):
            primitives.export_stage(asset, folder / name)
        elif name.startswith("garbage"):
            (folder / name).write_text("this is not usd")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, "/World")
    for k, (kind, name) in enumerate(arcs):
        prim = UsdGeom.Xform.Define(stage, f"/World/Teapot{k}")
        prim.AddTranslateOp().Set((float(k), 0.0, 0.0))
        arc = prim.GetPrim().GetPayloads() if kind == "payload" else prim.GetPrim().GetReferences()
        arc.AddPayload(name) if kind == "payload" else arc.AddReference(name)
    if sublayer is not None:
        stage.GetRootLayer().subLayerPaths.append(sublayer)
    return primitives.export_stage(stage, folder / "layout.usda")


def test_a_layout_whose_references_are_all_missing_says_so(tmp_path, capfd):
    """Nothing left to bake: the one-line error counts the references that could not be opened and names the
    first, and USD's own warnings (a line each, with its C++ source) do not reach stderr."""
    from warp_ao.cli import main

    src = _write_layout(tmp_path, [("reference", "missing_teapot.usd")] * 3)
    capfd.readouterr()  # USD's warnings while the layout was written
    out = tmp_path / "ao.usdc"
    assert main(["bake", str(src), "-o", str(out), "--workers", "1", "--quiet"]) == 1
    err = _ours(capfd.readouterr().err)
    assert err == (
        f"warp-ao: error: no visible meshes in {src}; 3 references could not be opened, the first missing_teapot.usd "
        "(reference at /World/Teapot0)\n"
    ), err
    assert not out.exists()


@pytest.mark.parametrize(
    ("arcs", "sublayer", "expected", "baked"),
    [
        (
            [("reference", "teapot.usda"), ("reference", "teapot.usda"), ("reference", "gone.usda")],
            None,
            "1 reference could not be opened, the first gone.usda (reference at /World/Teapot2)",
            ["/World/Teapot0/Body", "/World/Teapot1/Body"],
        ),
        (
            [("reference", "teapot.usda"), ("payload", "gone.usda"), ("reference", "gone2.usda")],
            None,
            "1 reference and 1 payload could not be opened (2 files), the first",
            ["/World/Teapot0/Body"],
        ),
        (
            [("reference", "teapot.usda")],
            "gone_sublayer.usda",
            "1 sublayer could not be opened, the first gone_sublayer.usda (sublayer of ",
            ["/World/Teapot0/Body"],
        ),
        (
            [("reference", "teapot.usda"), ("reference", "garbage.usda")],
            None,
            "garbage.usda (reference at /World/Teapot1: ",
            ["/World/Teapot0/Body"],
        ),
    ],
)
def test_references_that_cannot_be_opened_are_one_warning(tmp_path, capfd, arcs, sublayer, expected, baked):
    """What resolves is baked; what could not be opened is one warning line on stderr, from bake and from info."""
    from warp_ao.cli import main
    from warp_ao.usd.reader import read_baked_primvar

    src = _write_layout(tmp_path, arcs, sublayer=sublayer)
    capfd.readouterr()  # USD's warnings while the layout was written
    out = tmp_path / "ao.usda"
    for command in (["bake", str(src), "-o", str(out), "--workers", "1", "--quiet"], ["info", str(src)]):
        assert main(command) == 0
        err = _ours(capfd.readouterr().err)
        assert err.startswith(f"warp-ao: warning: {src}: ") and err.count("\n") == 1, err
        assert expected in err and err.endswith("; what they hold is left out\n"), err
    with pytest.warns(warp_ao.InputWarning, match=re.escape(expected)):
        assert sorted(read_baked_primvar(out, "ao")) == baked  # the output sublayers the layout


def test_the_api_warns_of_references_that_cannot_be_opened(tmp_path):
    src = _write_layout(tmp_path, [("reference", "teapot.usda"), ("reference", "gone.usda")])
    with pytest.warns(warp_ao.InputWarning, match="1 reference could not be opened, the first gone.usda"):
        warp_ao.bake(src, tmp_path / "ao.usda", workers=1)


@pytest.mark.parametrize(
    ("argv", "option", "expected"),
    [
        (["relight", "in.usdc", "-o", "out.usdc", "--dome-sh", "-0.2,0.1,0,0,0,0,0,0,0"], "dome_sh",
         "-0.2,0.1,0,0,0,0,0,0,0"),
        (["relight", "in.usdc", "-o", "out.usdc", "--dome-color", "-1,0,0"], "dome_color", "-1,0,0"),
        (["relight", "in.usdc", "-o", "out.usdc", "--dome-color", "1,1,1", "--rotate", "-90"], "rotate", -90.0),
        (["bake", "in.usdc", "-o", "out.usdc", "--frames", "-5:-1x2", "--quiet"], "frames", "-5:-1x2"),
    ],
)  # fmt: skip
def test_values_that_start_with_a_minus_sign_parse_as_typed(argv, option, expected):
    """argparse would take ``-0.2,0.1,...`` after ``--dome-sh`` for an option; the CLI attaches it instead."""
    from warp_ao import cli

    args = cli.build_parser().parse_args(cli._attach_negative_values(argv))
    assert getattr(args, option) == expected

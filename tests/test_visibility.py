"""Animated visibility: a mesh occludes on the frames it is visible, and nothing on the frames it is hidden."""

import numpy as np
import pytest
from pxr import Usd, UsdGeom

import warp_ao
from warp_ao.scenes import primitives


def write_ball_over_ground(path, *, visibility=None, ancestor=False, ball=True):
    """A ground plane and a ball just above it over frames 1..3; ``visibility`` maps frames to ``"inherited"`` or
    ``"invisible"`` on the ball (or on an Xform above it)."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    UsdGeom.Xform.Define(stage, "/World")
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(3.0, 16))
    # A second, always visible occluder, so that the ground never sees a static scene.
    primitives.define_mesh(stage, "/World/Post", *primitives.box((0.2, 1.0, 0.2), (1.0, 0.5, 0.0), 2))
    if ball:
        UsdGeom.Xform.Define(stage, "/World/Group")
        mesh = primitives.define_mesh(stage, "/World/Group/Ball", *primitives.uv_sphere(0.4, (0.0, 0.45, 0.0), 24, 12))
        if visibility:
            target = UsdGeom.Imageable(stage.GetPrimAtPath("/World/Group")) if ancestor else UsdGeom.Imageable(mesh)
            for t, value in visibility.items():
                target.GetVisibilityAttr().Set(value, t)
    stage.GetRootLayer().Save()
    return path


def ground(path) -> dict[float, np.ndarray]:
    stage = Usd.Stage.Open(str(path))
    attribute = stage.GetPrimAtPath("/World/Ground").GetAttribute("primvars:ao")
    times = attribute.GetTimeSamples()
    return {float(t): np.asarray(attribute.Get(t)) for t in times} or {
        t: np.asarray(attribute.Get()) for t in (1, 2, 3)
    }


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """The ground with the ball always there, and with no ball at all."""
    folder = tmp_path_factory.mktemp("visibility")
    out = {}
    for name, ball in [("with", True), ("without", False)]:
        warp_ao.bake(write_ball_over_ground(folder / f"{name}.usda", ball=ball), folder / f"{name}_ao.usda", workers=1)
        out[name] = ground(folder / f"{name}_ao.usda")[1.0 if name == "with" else 1]
    centre = 8 * 17 + 8
    assert out["with"][centre] < 0.5 < 0.9 < out["without"][centre], "the ball shadows the ground under it"
    return out


@pytest.mark.parametrize("ancestor", [False, True])
@pytest.mark.parametrize(
    "visibility",
    [
        {1: "inherited", 2: "invisible", 3: "inherited"},
        {1: "invisible", 2: "inherited", 3: "invisible"},  # hidden at the start: it still takes part later
    ],
)
def test_hidden_frames_occlude_nothing(tmp_path, references, visibility, ancestor):
    src = write_ball_over_ground(tmp_path / "ball.usda", visibility=visibility, ancestor=ancestor)
    out = tmp_path / "ao.usda"
    summary = warp_ao.bake(src, out, workers=1)
    assert summary.mesh_count == 3
    baked = ground(out)
    for t, value in visibility.items():
        expected = references["with" if value == "inherited" else "without"]
        # Visible: the same scene to the bit. Hidden: the ball's zero-area elements where it stood change the
        # upper groups' sums only by rounding.
        np.testing.assert_allclose(baked[float(t)], expected, atol=1e-5, rtol=0, err_msg=f"frame {t}")
    stage = Usd.Stage.Open(str(out))
    ball = stage.GetPrimAtPath("/World/Group/Ball").GetAttribute("primvars:ao")
    assert all(np.isfinite(np.asarray(ball.Get(t))).all() for t in (1, 2, 3)), "hidden frames too are finite"


def test_hole_faces_occlude_nothing(tmp_path):
    """A roof whose faces are all holes (``holeIndices``) leaves the ground as open as no roof; one with a hole in
    the middle shadows it exactly as the same roof with those faces removed."""
    points, counts, indices = primitives.grid_plane(3.0, 12, height=0.6)
    middle = [k * 12 + i for k in range(4, 8) for i in range(4, 8)]
    values = {}
    for name, holes, kept in [
        ("all holes", np.arange(len(counts)), None),
        ("middle holes", middle, None),
        ("middle removed", None, np.setdiff1d(np.arange(len(counts)), middle)),
        ("no roof", None, np.zeros(0, dtype=np.int64)),
    ]:
        stage = Usd.Stage.CreateNew(str(tmp_path / f"{name}.usda"))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.Xform.Define(stage, "/World")
        primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(3.0, 16))
        faces = indices.reshape(-1, 4)
        if kept is None:
            roof = primitives.define_mesh(stage, "/World/Roof", points, counts, indices)
            roof.CreateHoleIndicesAttr(np.asarray(holes, dtype=np.int32).tolist())
        elif len(kept):
            primitives.define_mesh(stage, "/World/Roof", points, counts[kept], faces[kept].ravel())
        stage.GetRootLayer().Save()
        out = tmp_path / f"{name}_ao.usda"
        warp_ao.bake(tmp_path / f"{name}.usda", out, workers=1)
        values[name] = ground(out)[1]
    np.testing.assert_array_equal(values["middle holes"], values["middle removed"])
    assert values["middle holes"].min() < 0.9, "the rest of the roof shadows the ground"
    np.testing.assert_allclose(values["all holes"], values["no roof"], atol=1e-6)


def test_farm_chunks_of_a_visibility_change_match_the_serial_bake(tmp_path):
    """Frame chunks baked apart (each reading the stage again) and stitched give the serial bake's values."""
    from warp_ao.cli import main

    src = write_ball_over_ground(tmp_path / "ball.usda", visibility={1: "invisible", 2: "inherited", 3: "invisible"})
    serial = tmp_path / "serial.usda"
    warp_ao.bake(src, serial, workers=1)
    chunks = tmp_path / "chunks"
    for frames in ("1:2", "3"):
        assert main(["bake", str(src), "--frames", frames, "--chunk-output", str(chunks), "--quiet"]) == 0
    stitched = tmp_path / "stitched.usda"
    assert main(["stitch", str(chunks), "-o", str(stitched), "--quiet"]) == 0
    expected, got = ground(serial), ground(stitched)
    assert sorted(got) == sorted(expected) == [1.0, 2.0, 3.0]
    for t in expected:
        np.testing.assert_array_equal(got[t], expected[t], err_msg=f"frame {t}")


def test_info_reports_a_mesh_hidden_on_the_first_frame_as_it_is(tmp_path, capsys):
    """``warp-ao info`` finds shells where a bake finds them, with every mesh shown: a ball hidden on frame 1 is still
    one closed, outward shell of 266 vertices (hidden, it is collapsed to one point, which read as an empty mesh)."""
    from warp_ao.cli import main

    lines = {}
    for name, visibility in [("shown", None), ("hidden", {1: "invisible", 2: "inherited", 3: "inherited"})]:
        src = write_ball_over_ground(tmp_path / f"{name}.usda", visibility=visibility)
        assert main(["info", str(src)]) == 0
        out = capsys.readouterr().out.splitlines()
        lines[name] = [line.strip() for line in out if line.strip().startswith(("/World/Group/Ball:", "hygiene:"))]
    assert lines["hidden"] == lines["shown"]
    assert lines["shown"][0] == (
        "/World/Group/Ball: 266 vertices (266 welded), 1 shell closed (1 closed, 0 open), orientation outward, "
        "buried 0.0%"
    )

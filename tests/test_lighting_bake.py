"""Lighting through the baker: primvars authored per frame, options, and agreement with the solver run directly."""

import numpy as np
import pytest
from pxr import Sdf, Usd

import warp_ao
from warp_ao.cli import main
from warp_ao.frames import FrameBaker
from warp_ao.irradiance import LightingSettings, LightingSolver
from warp_ao.scenes.room import write_room
from warp_ao.usd.reader import StageReader, read_baked_primvar

LIT = ("directIrradiance", "indirectIrradiance")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return write_room(tmp_path_factory.mktemp("room") / "room.usda", frames=3, detail=0.3, room_detail=0.6)


def _authored(path) -> set[str]:
    stage = Usd.Stage.Open(str(path))
    names = set()
    for prim in stage.Traverse():
        for attr in prim.GetAuthoredAttributes():
            if attr.GetName().startswith("primvars:") and attr.GetNumTimeSamples() > 0:
                names.add(attr.GetName().split(":", 1)[1])
    return names


def test_room_bake_authors_lighting_like_the_solver(room, tmp_path):
    out = tmp_path / "room_ao.usdc"
    summary = warp_ao.bake(room, out, display_color="lighting", parallel="threads")
    assert summary.frame_count == 3
    assert {"ao", "bentNormal", "directIrradiance", "indirectIrradiance", "displayColor"} <= _authored(out)
    direct = read_baked_primvar(out, "directIrradiance")
    indirect = read_baked_primvar(out, "indirectIrradiance")
    display = read_baked_primvar(out, "displayColor")
    # The same frame through the solver directly.
    reader = StageReader(room)
    # Grouped by the stage's first frame, as the baker does.
    baker = FrameBaker(reader.scene, workers=1, grouping_pose=reader.grouping_pose())
    pose = reader.pose(2.0)
    baker.frame(pose)
    _, accessibility, bent = baker._last
    host_points = baker.geometry.host_points()
    origin = baker.geometry.origin
    lights = [light for light in pose.lights]
    for light in lights:
        light.position = light.position - origin
    albedo = [m.albedo for m in reader.scene.meshes]
    solver = LightingSolver(baker.geometry.triangles, baker.disk, albedo, settings=LightingSettings(), workers=1)
    expected = solver.solve(host_points, accessibility, bent, lights)
    offset = 0
    for mesh in reader.scene.meshes:
        n = mesh.point_count
        got_direct = direct[mesh.path][2.0]
        assert got_direct.shape == (n, 3) and np.isfinite(got_direct).all()
        np.testing.assert_allclose(got_direct, expected["directIrradiance"][offset : offset + n], atol=1e-4)
        np.testing.assert_allclose(
            indirect[mesh.path][2.0], expected["indirectIrradiance"][offset : offset + n], atol=1e-4
        )
        if not mesh.has_display_color:
            total = got_direct + indirect[mesh.path][2.0]
            np.testing.assert_allclose(
                display[mesh.path][2.0], np.clip(mesh.albedo * total / np.pi, 0, 1), atol=1e-5, err_msg=mesh.path
            )
        offset += n
    solver.close()
    baker.close()
    # Light reaches the figure, and some of it is indirect.
    torso = "/World/Figure/Body/Torso"
    assert direct[torso][2.0].max() > 0.0 and indirect[torso][2.0].mean() > 0.0


@pytest.mark.parametrize(
    ("options", "present", "absent"),
    [
        ({"bounces": 0}, {"directIrradiance"}, {"indirectIrradiance"}),
        ({"direct": False}, {"indirectIrradiance"}, {"directIrradiance"}),
        ({"lighting": "off"}, set(), set(LIT)),
    ],
)
def test_lighting_options(room, tmp_path, options, present, absent):
    out = tmp_path / "out.usdc"
    warp_ao.bake(room, out, parallel="threads", **options)
    names = _authored(out)
    assert present <= names and not (absent & names), names


def test_frame_processes_match_threads_with_lighting(room, tmp_path):
    threads = tmp_path / "threads.usdc"
    frames = tmp_path / "frames.usdc"
    warp_ao.bake(room, threads, parallel="threads", workers=2)
    warp_ao.bake(room, frames, parallel="frames", workers=2)
    for name in LIT:
        a, b = read_baked_primvar(threads, name), read_baked_primvar(frames, name)
        for path in a:
            for t in a[path]:
                np.testing.assert_array_equal(a[path][t], b[path][t], err_msg=f"{name} {path} {t}")


def test_display_lighting_needs_lights(tmp_path, capsys):
    from warp_ao.scenes.demo import write_demo

    demo = write_demo(tmp_path / "demo.usda", frames=2, detail=0.3)
    out = tmp_path / "out.usdc"
    assert main(["bake", str(demo), "-o", str(out), "--display-color", "lighting", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) >= 1 and "needs UsdLux lights" in err[-1]
    assert not out.exists()


def test_indirect_option_is_recorded_and_changes_the_first_bounce(room, tmp_path, capsys):
    """``--indirect sum`` gathers the first bounce by Bunnell's passes: the direct light is the same bit for bit, the
    indirect light differs, and the layer records which way it was gathered."""
    import json

    outs = {}
    for indirect in ("microbuffer", "sum"):
        out = outs[indirect] = tmp_path / f"{indirect}.usdc"
        assert main(["bake", str(room), "-o", str(out), "--frames", "2", "--indirect", indirect, "--quiet"]) == 0
        recorded = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
        assert recorded["lighting"]["indirect"] == indirect, recorded
    for name, same in (("directIrradiance", True), ("indirectIrradiance", False)):
        a, b = read_baked_primvar(outs["microbuffer"], name), read_baked_primvar(outs["sum"], name)
        torso = "/World/Figure/Body/Torso"
        assert np.array_equal(a[torso][2.0], b[torso][2.0]) == same, name
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main(["bake", str(room), "-o", str(tmp_path / "bad.usdc"), "--indirect", "rays"])
    assert exit_info.value.code == 2
    assert "argument --indirect: invalid choice: 'rays'" in capsys.readouterr().err
    assert not (tmp_path / "bad.usdc").exists()

"""``warp-ao report``: the plots are written and are valid PNG files."""

import json
import struct
from pathlib import Path

import numpy as np
import pytest

import warp_ao
from warp_ao.report import pick_frames, recorded_timing, write_report
from warp_ao.scene import InputError
from warp_ao.scenes.demo import write_demo

pytest.importorskip("matplotlib", reason="plots need matplotlib (warp-ao[chart])")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk, after checking the signature and the chunk type."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def bakes(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("report")
    demo = write_demo(folder / "demo.usda", frames=3, detail=0.5)
    warp_ao.bake(demo, folder / "disk.usdc")
    warp_ao.bake(demo, folder / "ray.usdc", method="raytrace", samples=16)
    return {"folder": folder, "disk": folder / "disk.usdc", "reference": folder / "ray.usdc"}


def test_report_without_reference(bakes, tmp_path):
    written = write_report(bakes["disk"], tmp_path / "plots")
    assert [p.name for p in written] == ["ao_histogram.png", "ao_per_mesh.png"], "no timing recorded: no timing plot"
    for path in written:
        width, height = png_size(path)
        assert width >= 400 and height >= 300, f"{path.name} is {width}x{height}"


def test_report_with_reference_and_timing(bakes, tmp_path):
    from pxr import Sdf

    timed = bakes["folder"] / "timed.usda"
    layer = Sdf.Layer.FindOrOpen(str(bakes["disk"]))
    copy = Sdf.Layer.CreateNew(str(timed))
    copy.TransferContent(layer)
    settings = json.loads(copy.customLayerData["warp_ao"])
    settings.update(frame_seconds=[0.02, 0.015, 0.017], frame_times=[1, 2, 3], stage_seconds={"occlusion": 0.03})
    copy.customLayerData = {"warp_ao": json.dumps(settings)}
    copy.Save()
    written = write_report(timed, tmp_path / "plots", reference=bakes["reference"])
    assert [p.name for p in written] == ["ao_histogram.png", "ao_per_mesh.png", "ao_error.png", "timing.png"]
    for path in written:
        png_size(path)


def test_report_needs_a_scalar_primvar(bakes, tmp_path):
    with pytest.raises(InputError, match="not a scalar"):
        write_report(bakes["disk"], tmp_path / "plots", primvar="bentNormal")
    with pytest.raises(InputError, match="no primvars:missing"):
        write_report(bakes["disk"], tmp_path / "plots", primvar="missing")


@pytest.mark.parametrize(
    ("times", "count", "expected"),
    [([1.0, 2.0, 3.0], 4, [1.0, 2.0, 3.0]), (list(range(1, 49)), 4, [1, 17, 32, 48]), ([5.0, 1.0], 1, [1.0])],
)
def test_pick_frames(times, count, expected):
    np.testing.assert_array_equal(pick_frames([float(t) for t in times], count), expected)


@pytest.mark.parametrize(
    ("settings", "frames", "stages"),
    [
        (None, {}, {}),
        ({"method": "disk"}, {}, {}),
        ({"frame_seconds": {"1": 0.5, "2": 0.25}}, {1.0: 0.5, 2.0: 0.25}, {}),
        ({"frame_seconds": [0.5, 0.25], "frame_times": [10, 12]}, {10.0: 0.5, 12.0: 0.25}, {}),
        ({"frame_seconds": [0.5], "stage_seconds": {"pose": 0.1}}, {0.0: 0.5}, {"pose": 0.1}),
    ],
)
def test_recorded_timing(settings, frames, stages):
    assert recorded_timing(settings) == (frames, stages)

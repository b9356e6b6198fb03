"""The speed-against-accuracy tool: its pure helpers on hand-made numbers, and a reduced sweep on a tiny scene.

Timings are measured but never asserted (the machine is shared); errors are, against a 256-ray reference.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "speed_accuracy.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("speed_accuracy", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _row(tool, family, seconds, error, **kw):
    return tool.Row(family=family, label=f"{family} {seconds}", seconds=seconds, mean_abs=error, p95=2 * error, **kw)


def test_pareto_front_on_a_hand_made_table(tool):
    rows = [
        _row(tool, "disk", 1.0, 0.10),  # fastest: on the front
        _row(tool, "disk", 2.0, 0.12),  # slower and worse than the first: off
        _row(tool, "warp", 2.0, 0.05),  # on
        _row(tool, "warp", 3.0, 0.05),  # as accurate as a faster row: off
        _row(tool, "embree", 2.5, 0.08),  # slower than a more accurate row: off
        _row(tool, "disk", 4.0, 0.01),  # on
        _row(tool, "embree", 8.0, 0.02),  # off
    ]
    front = tool.pareto_front(rows)
    assert [(r.seconds, r.mean_abs) for r in front] == [(1.0, 0.10), (2.0, 0.05), (4.0, 0.01)]
    tool.mark_pareto(rows)
    assert [r.pareto for r in rows] == [True, False, True, False, False, True, False]


@pytest.mark.parametrize(
    ("disk_error", "expected_seconds", "status"),
    [
        (0.02 * math.sqrt(2.0), 8.0, "interpolated"),  # error ~ t^-1/2: halfway (in log) between 4 and 16
        (0.04, 4.0, "interpolated"),  # on a point
        (0.01, 64.0, "interpolated"),  # the last point
        (0.005, 64.0, "beyond"),  # more accurate than every ray count: a lower bound
        (0.1, 1.0, "above"),  # less accurate than the cheapest: an upper bound
    ],
)
def test_speedup_at_equal_error_on_hand_made_numbers(tool, disk_error, expected_seconds, status):
    # Listed out of order: the curve is taken by increasing time.
    curve = [
        _row(tool, "warp", t, e, samples=s)
        for t, e, s in [(16.0, 0.02, 64), (1.0, 0.08, 4), (64.0, 0.01, 256), (4.0, 0.04, 16)]
    ]
    disk = _row(tool, "disk", 0.5, disk_error, default=True)
    result = tool.speedup_at_equal_error(disk, curve)
    assert result.status == status and result.family == "warp" and result.metric == "mean_abs"
    np.testing.assert_allclose(result.seconds, expected_seconds, rtol=1e-12, err_msg="interpolated time")
    np.testing.assert_allclose(result.speedup, expected_seconds / 0.5, rtol=1e-12, err_msg="speed-up")
    assert f"{result.speedup:.2f}x" in result.line()
    assert all(r.seconds in (4.0, 16.0, 1.0, 64.0) for r in result.rows) and 1 <= len(result.rows) <= 2
    # The same curve read in P95 (twice the mean here): the disk's P95 is twice its mean error too.
    p95 = tool.speedup_at_equal_error(disk, curve, "p95")
    np.testing.assert_allclose(p95.seconds, expected_seconds, rtol=1e-12, err_msg="P95 reading")


def test_time_at_error_takes_the_first_crossing(tool):
    # A noisy floor: the error rises again after the crossing; the first crossing counts.
    seconds, status = tool.time_at_error([1.0, 2.0, 4.0, 8.0], [0.1, 0.05, 0.02, 0.03], 0.05)
    assert (seconds, status) == (2.0, "interpolated")
    with pytest.raises(ValueError):
        tool.time_at_error([1.0], [0.1, 0.2], 0.1)


def test_machine_usage(tool):
    # (wall, own CPU, machine busy CPU, steal) snapshots, 10 s apart: we used 12 CPU-s of 16 busy ones.
    usage = tool.machine_usage((100.0, 5.0, 1000.0, 1.0), (110.0, 17.0, 1016.0, 1.5))
    assert usage["wall_s"] == 10.0 and usage["own_cpu_s"] == 12.0 and usage["other_cpu_s"] == 4.0
    np.testing.assert_allclose(usage["other_share"], 4.0 / (10.0 * (os.cpu_count() or 1)))
    assert usage["steal_s"] == 0.5 and tool.machine_usage(None, None) == {}
    snapshot = tool._cpu_snapshot()
    assert snapshot is None or len(snapshot) == 4


def test_parse_list(tool):
    assert tool.parse_list("1.5,2, inf") == [1.5, 2.0, math.inf]
    assert tool.parse_list("4,8,", int) == [4, 8]
    assert tool.parse_list("") == []


def test_default_grid_covers_both_visibility_modes(tool):
    from warp_ao.occlusion import DiskSettings

    grid = tool.disk_grid()
    microbuffer = [s for s in grid if s.visibility == "microbuffer"]
    sums = [s for s in grid if s.visibility == "sum"]
    assert len(grid) == len(set(grid)) == 3 * 4 + 3 + 1 + 2 * 2 * 2, "12 res x msa, 3 more near fields, brute, 8 sum"
    assert [tool.is_default(s) for s in grid].count(True) == 1 and DiskSettings() in grid
    assert {(s.resolution, s.max_solid_angle) for s in microbuffer if s.near_field == 4.0 and s.refine == 3.0} == {
        (r, m) for r in (8, 16, 24) for m in (0.05, 0.1, 0.2, math.inf)
    }
    assert {s.near_field for s in microbuffer if (s.resolution, s.max_solid_angle) == (24, 0.05)} == {
        0.0,
        2.0,
        4.0,
        6.0,
    }
    assert DiskSettings(refine=math.inf, max_solid_angle=math.inf) in grid, "the brute-force microbuffer"
    assert all(math.isinf(s.max_solid_angle) for s in sums), "sum rows refine by distance only, as before"
    assert {(s.passes, s.refine, s.shadow_term) for s in sums} == {
        (n, r, t) for n in (1, 2) for r in (2.0, 3.0) for t in ("form-factor", "listing-14-1")
    }
    # An emptied axis drops its part; the default is still added for the speed-ups.
    only = tool.disk_grid(visibilities=("sum",), sum_passes=(1,), sum_refines=(2.0,), shadow_terms=("form-factor",))
    assert only == [DiskSettings(visibility="sum", passes=1, refine=2.0, max_solid_angle=math.inf), DiskSettings()]
    from warp_ao.scene import InputError

    with pytest.raises(InputError):
        tool.disk_grid(resolutions=(40,))
    with pytest.raises(InputError):
        tool.disk_grid(visibilities=("microbuffer", "rays"))


def test_settings_a_mode_ignores_are_not_told_apart(tool):
    from warp_ao.occlusion import DiskSettings

    # The microbuffer reads no passes or shadow term, the sum no resolution.
    a, b = DiskSettings(passes=1, shadow_term="listing-14-1"), DiskSettings(resolution=8, visibility="sum")
    assert tool.is_default(a) and not tool.is_default(b)
    assert tool.unique_settings([DiskSettings(), a, b, DiskSettings(visibility="sum")]) == [DiskSettings(), b]
    row = tool.Row("disk", tool.disk_label(a), 1.0, 0.1, 0.2, settings=a)
    assert row.setting("passes") is None and row.setting("resolution") == 24 and row.visibility == "microbuffer"
    assert (
        row.method == "disk microbuffer"
        and tool.Row("warp", "4 rays", 1.0, 0.1, 0.2, samples=4).setting("refine") is None
    )
    # The legacy lists (tools/failures.py): DiskSettings() with those fields replaced.
    variants = tool.default_variants(passes=(1,), refines=(2.0, math.inf))
    assert variants == [DiskSettings(passes=1, refine=2.0), DiskSettings(passes=1, refine=math.inf)]


@pytest.mark.parametrize(
    ("options", "label"),
    [
        ({}, "microbuffer 24, refine 3, msa 0.05, near 4, other 7"),
        (
            {"resolution": 8, "max_solid_angle": math.inf, "near_field": 0.0},
            "microbuffer 8, refine 3, msa inf, near 0, other 7",
        ),
        ({"refine": math.inf, "max_solid_angle": math.inf}, "microbuffer 24, brute force, near 4, other 7"),
        ({"near_field": 8.0}, "microbuffer 24, refine 3, msa 0.05, near 8, other 8"),
        ({"near_field_other": 4.0}, "microbuffer 24, refine 3, msa 0.05, near 4, other 4"),
        ({"visibility": "sum", "refine": 2.0, "max_solid_angle": math.inf}, "sum, 2 passes, form-factor, refine 2"),
        (
            {"visibility": "sum", "passes": 1, "shadow_term": "listing-14-1", "refine": math.inf},
            "sum, 1 pass, listing-14-1, brute force",
        ),
        (
            {"visibility": "sum", "max_solid_angle": 0.2, "near_field": 0.0},
            "sum, 2 passes, form-factor, refine 3, msa 0.2, near 0",
        ),
        ({"leaf_size": 8, "passes": 3}, "microbuffer 24, refine 3, msa 0.05, near 4, other 7, leaf size 8"),
    ],
)
def test_disk_label(tool, options, label):
    from warp_ao.occlusion import DiskSettings

    assert tool.disk_label(DiskSettings(**options)) == label


@pytest.fixture(scope="module")
def reduced_sweep(tool, tmp_path_factory):
    from warp_ao.scenes.demo import write_demo

    folder = tmp_path_factory.mktemp("speed_accuracy")
    from warp_ao.occlusion import DiskSettings

    path = write_demo(folder / "tiny.usdc", frames=3, detail=0.4)
    coarse_sum = DiskSettings(visibility="sum", refine=1.5, max_solid_angle=math.inf)
    disk = [
        DiskSettings(resolution=8, max_solid_angle=0.4, refine=1.5),  # the coarsest microbuffer
        DiskSettings(refine=math.inf, max_solid_angle=math.inf),  # brute-force microbuffer
        coarse_sum,
        replace(coarse_sum, refine=math.inf),  # brute-force sum
    ]  # the default settings are added
    result = tool.sweep(
        path,
        "1,2,3",
        reference_samples=256,
        disk=disk,
        samples=(4, 32, 256),
        repeats=1,
        throughput_samples=8,
    )
    return result, folder


def test_reduced_sweep_errors(tool, reduced_sweep):
    result, _ = reduced_sweep
    rows = result.rows
    assert result.frames == [1.0, 2.0, 3.0] and result.receiver_count > 0
    assert all(r.seconds > 0 and math.isfinite(r.seconds) for r in rows), "every configuration was timed"
    from warp_ao.occlusion import DiskSettings

    assert len([r for r in rows if r.family == "disk"]) == 5, "four settings and the default"
    for visibility in ("microbuffer", "sum"):
        disk = {r.settings.refine: r for r in rows if r.visibility == visibility}  # one row per refine
        # Brute force takes every element exactly; the hierarchy's coarsest setting approximates groups.
        brute, coarse = disk[math.inf].mean_abs, disk[1.5].mean_abs
        assert brute <= coarse + 0.005, (visibility, brute, coarse)
    defaults = [r for r in rows if r.default]
    assert len(defaults) == 1, "the default settings are swept exactly once"
    assert defaults[0].settings == DiskSettings() and defaults[0].label == tool.disk_label(DiskSettings())
    # The default microbuffer is far more accurate than 4 rays on this scene.
    assert defaults[0].mean_abs < next(r for r in rows if r.samples == 4).mean_abs
    for family in {r.family for r in rows} - {"disk"}:
        curve = {r.samples: r for r in rows if r.family == family}
        assert curve[256].mean_abs < curve[32].mean_abs < curve[4].mean_abs, f"{family} error must fall with rays"
        # 256 rays against a 256-ray reference of another seed: both noises, about sqrt(2) of one.
        assert curve[256].mean_abs < 2.0 * math.sqrt(2.0) * result.reference_noise + 0.01
    assert {r.pareto for r in rows} == {True, False}
    assert {id(r) for r in rows if r.pareto} == {id(r) for r in tool.pareto_front(rows)}
    # Speed-ups of the default settings, re-timed: one per ray family and metric, each read off its own family.
    families = {r.family for r in rows} - {"disk"}
    assert result.retime_rounds == 1
    assert sorted((e.family, e.metric) for e in result.equal_error) == sorted(
        (f, m) for f in families for m in tool.METRICS
    )
    for e in result.equal_error:
        assert e.disk_seconds > 0 and e.seconds > 0 and all(r.family == e.family for r in e.rows)
        np.testing.assert_allclose(e.error, getattr(defaults[0], e.metric), rtol=0, atol=0, err_msg="disk's error")
    # With several threads the speed-ups are re-timed both ways; the sweep's own timing (bake) gives the headline.
    if result.workers > 1:
        assert result.timing == "bake" and list(result.equal_error_by_timing) == ["bake", "frame"]
    else:
        assert result.timing == "frame" and list(result.equal_error_by_timing) == ["frame"]
    assert result.equal_error == result.equal_error_by_timing[result.timing]
    for lines in result.equal_error_by_timing.values():
        assert [(e.family, e.metric, e.error) for e in lines] == [
            (e.family, e.metric, e.error) for e in result.equal_error
        ]
    # The host calibration around the sweep: with several threads, both reference kernels timed before and after.
    if result.workers > 1:
        assert set(result.thread_scaling) == {"before", "after"}
        for side in result.thread_scaling.values():
            assert set(side) == {"dependent", "independent"}
            assert all(math.isfinite(k["speedup"]) and k["speedup"] > 0 for k in side.values())
        assert "Host calibration" in tool.markdown(result)
    else:
        assert result.thread_scaling == {}


@pytest.mark.parametrize("threads, pose_count", [(2, 3), (3, 1), (2, 4)])
def test_bake_timing_runs_every_pose_once_per_thread(tool, threads, pose_count):
    """A bake-timing batch hands out every pose once per thread, each thread on its own computation."""
    import threading
    from collections import Counter
    from concurrent.futures import ThreadPoolExecutor

    seen = Counter()
    busy = [False] * threads
    clashes = []
    lock = threading.Lock()

    def make(k):
        def compute(pose):
            with lock:
                seen[pose] += 1
                clashes.append(busy[k])
                busy[k] = True
            time.sleep(0.002)  # long enough for another thread to reach a shared computation
            busy[k] = False
            return np.zeros(1)

        return compute

    runner = object.__new__(tool._Runner)
    runner.bakers = []
    runner.computes = [make(k) for k in range(threads)]
    runner._pool = ThreadPoolExecutor(threads)
    try:
        seconds = runner.seconds_per_frame(list(range(pose_count)), 2)
    finally:
        runner.close()
    assert seconds > 0 and math.isfinite(seconds)
    assert seen == Counter({pose: 2 * threads for pose in range(pose_count)}), "two batches, each pose once a thread"
    assert not any(clashes), "a computation (a baker) is never used by two threads at once"


def test_embree_rows_repeat_the_warp_rows(reduced_sweep):
    pytest.importorskip("embreex")
    result, _ = reduced_sweep
    warp = {r.samples: r for r in result.rows if r.family == "warp"}
    embree = {r.samples: r for r in result.rows if r.family == "embree"}
    assert sorted(embree) == sorted(warp)
    for n in warp:
        # Same seed, same rays: the errors agree up to rays grazing an edge.
        np.testing.assert_allclose(embree[n].mean_abs, warp[n].mean_abs, atol=1e-3, err_msg=f"{n} rays")
    assert {t["tracer"] for t in result.throughput} == {"warp", "embree"}
    assert all(t["mrays_per_s"] > 0 for t in result.throughput)


def test_outputs_are_written(tool, reduced_sweep):
    result, folder = reduced_sweep
    out = folder / "out"
    written = tool.write_outputs(result, out, chart=False)
    with open(written["csv"]) as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(result.rows)
    seconds = [float(r["seconds_per_frame"]) for r in table]
    assert seconds == sorted(seconds), "CSV sorted by time"
    assert {"1.5", "inf", "3"} == {r["refine"] for r in table if r["family"] == "disk"}
    for line in table:
        if line["visibility"] == "microbuffer":
            assert line["passes"] == line["shadow_term"] == "" and line["resolution"] in ("8", "24"), line
            assert line["method"] == "disk microbuffer" and line["max_solid_angle"] in ("0.4", "0.05", "inf"), line
        elif line["visibility"] == "sum":
            assert line["resolution"] == "" and line["passes"] == "2" and line["max_solid_angle"] == "inf", line
        else:
            assert line["family"] in ("warp", "embree") and line["near_field"] == "" and int(line["samples"]) > 0
    assert sum(line["default"] == "True" for line in table) == 1
    text = written["md"].read_text()
    assert "| method | settings | s/frame | mean abs | P95 |" in text
    assert text.count("**yes**") == sum(r.pareto for r in result.rows)
    assert "(default)" in text and "Speed-up at equal error" in text and "Mrays/s" in text


def test_chart_is_a_png(tool, reduced_sweep):
    pytest.importorskip("matplotlib")
    result, folder = reduced_sweep
    path = tool.write_chart(result, folder / "chart.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    assert 5_000 < len(data) < 300_000, f"chart is {len(data)} bytes"


def test_cli_on_the_tiny_demo(tool, tmp_path, capsys):
    out = tmp_path / "cli"
    code = tool.main(
        [
            "--demo",
            "--detail",
            "0.4",
            "--demo-frames",
            "3",
            "--frames",
            "1,3",
            "--reference-samples",
            "64",
            "--visibilities",
            "microbuffer",
            "--resolutions",
            "8",
            "--max-solid-angles",
            "0.4",
            "--near-fields",
            "",
            "--no-brute-force",
            "--samples",
            "4,16",
            "--repeats",
            "1",
            "--no-embree",
            "--no-chart",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert (out / "speed_accuracy.csv").exists() and (out / "speed_accuracy.md").exists()
    assert "Warp rays" in capsys.readouterr().out
    # The grid (one microbuffer 8) misses the default settings; they are added for the speed-ups.
    text = (out / "speed_accuracy.md").read_text()
    assert "microbuffer 24, refine 3, msa 0.05, near 4, other 7 (default)" in text
    assert "microbuffer 8, refine 3, msa 0.4" in text
    assert "disk sum" not in text


def test_cli_rejects_a_bad_grid(tool, capsys):
    with pytest.raises(SystemExit) as exc:
        tool.main(["--demo", "--resolutions", "40", "--out", "/nonexistent"])
    assert exc.value.code == 2 and "resolution" in capsys.readouterr().err


def test_sweep_runners_compute_what_a_bake_writes(tool, tmp_path):
    """The sweep's disk and ray runners group elements as a bake does (the stage's first frame), so its figures are
    a bake's: on a crowd, whose skinned copies of one figure all rest in one place, rest-point grouping stacks them
    into one hierarchy (3.3x the nodes a receiver visits here; the 16-figure crowd scene's frames took 10x the time)."""
    from pxr import Usd, UsdGeom

    import warp_ao
    from warp_ao.occlusion import DiskSettings
    from warp_ao.scenes.crowd import write_crowd
    from warp_ao.usd.reader import StageReader

    path = write_crowd(tmp_path / "crowd.usda", characters=3, frames=2, detail=0.2)
    out = tmp_path / "baked.usda"
    warp_ao.bake(path, out, workers=1, bent_normals=False)
    stage = Usd.Stage.Open(str(out))
    reader = StageReader(path)
    meshes = [reader.scene.meshes[i] for i, m in enumerate(reader.scene.meshes) if m.target]
    pose = reader.pose(2.0)
    row = tool.Row("disk", "default", math.nan, math.nan, math.nan, settings=DiskSettings(), default=True)
    runner = tool._Runner(reader.scene, row, 0, 1, "frame", reader.grouping_pose())
    try:
        swept = runner.computes[0](pose)
        visited = runner.bakers[0].disk.walk_counts()[:, 0].mean()
    finally:
        runner.close()
    baked = np.concatenate(
        [np.asarray(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath(m.path)).GetPrimvar("ao").Get(2.0)) for m in meshes]
    )
    np.testing.assert_allclose(swept, baked, rtol=0, atol=0, err_msg="the sweep's default is the bake's, bit for bit")
    stacked = tool._Runner(reader.scene, row, 0, 1, "frame")  # rest points: the copies overlap
    try:
        stacked.computes[0](pose)
        assert stacked.bakers[0].disk.walk_counts()[:, 0].mean() > 2.0 * visited, "the test tells the groupings apart"
    finally:
        stacked.close()

"""The speed-against-accuracy tool: its pure helpers on hand-made numbers, and a reduced sweep on a tiny scene.

Timings are measured but never asserted (the machine is shared); errors are, against a 256-ray reference.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import os
import sys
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


@pytest.fixture(scope="module")
def reduced_sweep(tool, tmp_path_factory):
    from warp_ao.scenes.demo import write_demo

    folder = tmp_path_factory.mktemp("speed_accuracy")
    path = write_demo(folder / "tiny.usdc", frames=3, detail=0.4)
    result = tool.sweep(
        path,
        "1,2,3",
        reference_samples=256,
        passes=(2,),
        refines=(1.5, 2.0, math.inf),
        shadow_terms=("form-factor",),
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

    default = DiskSettings()
    disk = {r.refine: r for r in rows if r.family == "disk" and r.passes == 2 and r.shadow_term == "form-factor"}
    assert {1.5, 2.0, math.inf} <= set(disk)
    # Brute force sums every element exactly; the hierarchy's coarsest setting approximates groups.
    assert disk[math.inf].mean_abs <= disk[1.5].mean_abs + 0.005, (disk[math.inf].mean_abs, disk[1.5].mean_abs)
    defaults = [r for r in rows if r.default]
    assert len(defaults) == 1, "the default settings are swept exactly once"
    assert (defaults[0].passes, defaults[0].shadow_term, defaults[0].refine) == (
        default.passes,
        default.shadow_term,
        default.refine,
    )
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
    assert {"1.5", "2", "inf"} <= {r["refine"] for r in table if r["family"] == "disk"}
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
            "--passes",
            "1",
            "--refine",
            "2",
            "--shadow-terms",
            "form-factor",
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
    # The grid (1 pass, refine 2) misses the default settings; they are added for the speed-ups.
    assert "(default)" in (out / "speed_accuracy.md").read_text()

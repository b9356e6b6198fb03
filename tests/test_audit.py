"""The bake's audit of its own error and the target error (warp_ao.audit).

Statistics against closed forms and seeded synthetic errors; the audit of real bakes against a full comparison of
every vertex and frame with a 1024-ray reference (small scenes, fixed seeds; tools/failures.py --audit runs the
full-size table); serial and chunked bakes audit the same frames and vertices; target errors pick presets and ray
counts that the audit of the result confirms; bad options are one line.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.conftest import shared_path
from warp_ao.audit import (
    AUDIT_MIN_VERTICES,
    AUDIT_RAYS,
    AUDIT_VERTICES,
    PRESETS,
    ReferenceTracer,
    audited_frames,
    check_audit,
    check_target_error,
    default_vertices,
    sample_receivers,
    summarize,
)
from warp_ao.bake import bake
from warp_ao.cli import main
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.scene import InputError
from warp_ao.scenes.failures import SCENES
from warp_ao.usd.baked import bake_settings
from warp_ao.usd.reader import StageReader, read_baked_primvar

THREADS = {"parallel": "threads"}
FRAMES = 4
DETAIL = 0.4
AUDIT = 64  # vertices per audited frame in these tests: a harder sample than the default 96


@pytest.mark.parametrize(
    ("count", "length", "expected"),
    [(3, 1, [0]), (3, 2, [0, 1]), (3, 3, [0, 1, 2]), (3, 4, [0, 2, 3]), (3, 48, [0, 24, 47]), (1, 10, [0])],
)
def test_audited_frames_spread_over_the_whole_bake(count, length, expected):
    assert audited_frames(list(range(101, 101 + length)), count) == expected


@pytest.mark.parametrize(
    ("frames", "receivers", "expected"),
    [(1, 49, AUDIT_MIN_VERTICES), (48, 3273, AUDIT_VERTICES), (48, 5133, AUDIT_VERTICES), (24, 2600, 48)],
)
def test_default_audit_scales_with_the_bake(frames, receivers, expected):
    assert default_vertices(frames, receivers) == expected


def test_sample_is_seeded_by_frame_position():
    a = sample_receivers(1000, 50, 3)
    np.testing.assert_array_equal(a, sample_receivers(1000, 50, 3))
    assert len(np.unique(a)) == 50 and np.all(np.diff(a) > 0)
    assert not np.array_equal(a, sample_receivers(1000, 50, 4))
    np.testing.assert_array_equal(sample_receivers(20, 50, 0), np.arange(20))


# baked - reference offsets and reference half-trace spreads -> closed-form statistics.
@pytest.mark.parametrize(
    ("offset", "spread"),
    [(0.0, 0.0), (0.01, 0.0), (-0.02, 0.0), (0.01, 0.004), (0.0, 0.003)],
)
def test_summary_closed_forms(offset, spread):
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.2, 0.9, 400)
    baked = truth + offset
    signs = np.where(np.arange(400) % 2 == 0, 1.0, -1.0)
    a, b = truth + spread * signs, truth - spread * signs  # their mean is the truth; |a - b| / 2 = spread
    s = summarize(baked, a, b)
    np.testing.assert_allclose(s["mae"], abs(offset), atol=1e-12)
    np.testing.assert_allclose(s["p95"], abs(offset), atol=1e-12)
    np.testing.assert_allclose(s["bias"], offset, atol=1e-12)
    np.testing.assert_allclose(s["reference_noise"], spread, atol=1e-12)
    np.testing.assert_allclose(s["mae_sampling_interval"], [abs(offset)] * 2, atol=1e-12)
    np.testing.assert_allclose(s["mae_interval"], [max(0.0, abs(offset) - spread), abs(offset)], atol=1e-12)
    assert s["vertices"] == 400


def test_summary_per_mesh_and_frame():
    baked = np.array([0.5, 0.6, 0.7, 0.8])
    ref = np.array([0.5, 0.5, 0.5, 0.5])
    s = summarize(
        baked, ref, ref, groups=np.array([0, 0, 1, 1]), group_names=["/A", "/B"], frame_of=np.array([0, 1, 0, 1]),
        frame_times=[1.0, 2.0],
    )  # fmt: skip
    np.testing.assert_allclose([s["meshes"]["/A"]["mae"], s["meshes"]["/B"]["mae"]], [0.05, 0.25], atol=1e-12)
    np.testing.assert_allclose([v for _, v in s["per_frame"]], [0.1, 0.2], atol=1e-12)


def test_intervals_cover_the_true_mean_error():
    """Seeded synthetic bakes: heavy-tailed errors against an exact accessibility, references with binomial noise.
    The noise-aware interval covers the exact mean error and the sampling interval the mean error against a
    same-noise reference of every vertex, each in at least 90% of 60 trials (95% nominal)."""
    rng = np.random.default_rng(11)
    vertices, pool = 192, 20_000
    truth = rng.uniform(0.3, 1.0, pool)
    error = rng.standard_t(3, pool) * 0.003  # heavy tails, as the disk method's errors have
    rays = 512

    def trace(t):
        return rng.binomial(rays, t) / rays

    full = np.mean(np.abs(truth + error - 0.5 * (trace(truth) + trace(truth))))
    exact = np.mean(np.abs(error))
    covered_exact = covered_full = 0
    for _ in range(60):
        pick = rng.choice(pool, vertices, replace=False)
        s = summarize(truth[pick] + error[pick], trace(truth[pick]), trace(truth[pick]), seed=int(rng.integers(1e9)))
        covered_exact += s["mae_interval"][0] <= exact <= s["mae_interval"][1]
        covered_full += s["mae_sampling_interval"][0] <= full <= s["mae_sampling_interval"][1]
    assert covered_exact >= 54, covered_exact
    assert covered_full >= 54, covered_full


def test_sampled_receivers_bake_as_all_receivers(tmp_path):
    """A target error bakes each preset at the sampled vertices only, sharing the tracer's grouping (whatever the
    preset's other settings): their values are a bake of every vertex's, bit for bit."""
    src = SCENES["near_contact"](tmp_path / "s.usda", frames=2, detail=DETAIL)
    reader = StageReader(src)
    tracer = ReferenceTracer(reader.scene, grouping_pose=reader.grouping_pose(), workers=1)
    points = tracer.pose(reader.pose(2.0))
    sample = sample_receivers(tracer.receiver_count, 40, 0)
    g = tracer.baker.geometry
    for settings in (DiskSettings(), DiskSettings(visibility="sum", refine=2.0, max_solid_angle=math.inf)):
        values = []
        for receivers, template in ((None, None), (tracer.baker.disk.receivers[sample], tracer.baker.disk)):
            disk = DiskOcclusion(
                g.triangles, tracer.grouping_points, g.mesh_vertex_start, receivers=receivers, settings=settings,
                workers=1, template=template,
            )  # fmt: skip
            disk.update(points)
            values.append(disk.compute()[0])
            disk.close()
        np.testing.assert_array_equal(values[1], values[0][sample])
    tracer.close()


def _flat(path, times):
    data = read_baked_primvar(path, "ao")
    return {t: np.concatenate([data[m][t] for m in sorted(data)]).astype(np.float64) for t in times}


def _honesty(src, folder, frames: str | None = None):
    """(audit, full mean error over every vertex and frame against a 1024-ray reference of another seed)."""
    summary = bake(src, folder / "disk.usdc", frames=frames, audit=AUDIT, bent_normals=False, **THREADS)
    bake(src, folder / "ref.usdc", frames=frames, method="raytrace", samples=AUDIT_RAYS, seed=17, audit="off",
         bent_normals=False, **THREADS)  # fmt: skip
    times = StageReader(src).frames(frames)
    disk, ref = _flat(folder / "disk.usdc", times), _flat(folder / "ref.usdc", times)
    full = float(np.mean(np.concatenate([np.abs(disk[t] - ref[t]) for t in times])))
    return summary.audit, full


@pytest.fixture(scope="module")
def honesty(tmp_path_factory):
    found = {}
    for name in ("open_surfaces", "near_contact", "pass_oscillation", "props"):
        folder = tmp_path_factory.mktemp(name)
        found[name] = _honesty(SCENES[name](folder / "s.usda", frames=FRAMES, detail=DETAIL), folder)
    return found


@pytest.mark.parametrize("name", ["open_surfaces", "near_contact", "pass_oscillation", "props"])
def test_audit_estimate_is_near_the_full_comparison(honesty, name):
    audit, full = honesty[name]
    assert abs(audit["mae"] - full) <= max(0.3 * full, 0.0015), (audit["mae"], full)


def test_full_comparison_lies_in_the_audit_interval_in_most_scenes(honesty):
    inside = {name: a["mae_interval"][0] <= full <= a["mae_interval"][1] for name, (a, full) in honesty.items()}
    assert sum(inside.values()) >= len(inside) - 1, {n: (honesty[n][0]["mae_interval"], honesty[n][1]) for n in inside}


@pytest.mark.parametrize("name", ["RiggedFigure", "RiggedSimple"])
def test_audit_is_honest_on_characters(tmp_path, name):
    src = shared_path("assets", "characters", f"{name}.usdz")
    audit, full = _honesty(src, tmp_path, frames="1:8")
    assert abs(audit["mae"] - full) <= max(0.3 * full, 0.0015), (audit["mae"], full)
    low, high = audit["mae_interval"]
    assert low - 0.0005 <= full <= high + 0.0005, (audit["mae_interval"], full)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    return SCENES["near_contact"](folder / "s.usda", frames=FRAMES, detail=DETAIL)


def test_audit_is_recorded_and_shown(small, tmp_path, capsys):
    out = tmp_path / "o.usda"
    assert main(["bake", str(small), "-o", str(out), "--audit", "32", "--parallel", "threads"]) == 0
    line = capsys.readouterr().out
    assert (
        "; audit: mean error " in line and "32 vertices" not in line and "96 vertices x 1024 rays at 3 frames" in line
    )
    audit = bake_settings(out)["audit"]
    for key in ("mae", "p95", "mae_interval", "bias", "vertices", "rays", "frames", "reference_noise", "meshes"):
        assert key in audit, key
    assert audit["vertices"] == 96 and audit["rays"] == AUDIT_RAYS and audit["frames"] == [1.0, 3.0, 4.0]
    assert audit["mae_interval"][0] <= audit["mae"] <= audit["mae_interval"][1]
    assert sum(m["vertices"] for m in audit["meshes"].values()) == 96
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert f"  audit: mean error {audit['mae']:.4f}" in info and "/World/Figure/Torso: mean error" in info
    assert main(["report", str(out), "-o", str(tmp_path / "report")]) == 0
    assert f"audit: mean error {audit['mae']:.4f}" in capsys.readouterr().out


def test_audit_off(small, tmp_path):
    summary = bake(small, tmp_path / "o.usdc", audit="off", **THREADS)
    assert summary.audit is None and "audit" not in bake_settings(tmp_path / "o.usdc")
    assert "; audit:" not in summary.line()


def test_chunked_and_resumed_bakes_audit_as_the_serial_one(small, tmp_path):
    serial = bake(small, tmp_path / "a.usdc", audit=AUDIT, **THREADS).audit
    chunked = bake(small, tmp_path / "b.usdc", audit=AUDIT, chunk_output=tmp_path / "c", chunk_size=1, **THREADS)
    resumed = bake(small, tmp_path / "d.usdc", audit=AUDIT, chunk_output=tmp_path / "c", resume=True, **THREADS)
    assert resumed.resumed_frames == FRAMES
    for other in (chunked.audit, resumed.audit):
        assert {k: v for k, v in other.items() if k != "seconds"} == {k: v for k, v in serial.items() if k != "seconds"}


def test_static_scene_audits_its_one_evaluation(tmp_path):
    from scenes import primitives

    src = primitives.write_static_stage(tmp_path / "s.usda", {"Plane": primitives.grid_plane(1.0, 6)})
    audit = bake(src, tmp_path / "o.usdc", **THREADS).audit
    assert audit["frames"] == [None] and audit["vertices"] == AUDIT_MIN_VERTICES  # one evaluation: the fewest
    np.testing.assert_allclose(audit["mae"], 0.0, atol=1e-6)  # an open plane: both read 1


def test_target_error_picks_a_cheaper_preset_and_meets_it(small, tmp_path):
    summary = bake(small, tmp_path / "o.usdc", target_error=0.01, audit=AUDIT, **THREADS)
    chosen = summary.target["chosen"]
    names = [name for name, _ in PRESETS]
    assert summary.target["met"] and names.index(chosen) < names.index("default"), summary.target
    recorded = bake_settings(tmp_path / "o.usdc")
    assert recorded["target_error"]["chosen"] == chosen
    for key, value in dict(PRESETS)[chosen].items():
        assert recorded[key] == ("inf" if value == math.inf else value), key
    assert f"target error 0.01: chose {chosen}" in summary.line()
    assert max(v for _, v in summary.audit["per_frame"]) <= 0.01


def test_target_error_out_of_reach_uses_the_most_accurate(small, tmp_path):
    summary = bake(small, tmp_path / "o.usdc", target_error=1e-5, audit="off", **THREADS)
    candidates = summary.target["candidates"]
    assert [c["name"] for c in candidates] == [name for name, _ in PRESETS] and not summary.target["met"]
    best = min(candidates, key=lambda c: c["mae"])["name"]
    assert summary.target["chosen"] == best, candidates
    assert f"nothing tried meets it; using the most accurate, {best}" in summary.line()
    json.dumps(bake_settings(tmp_path / "o.usdc"), allow_nan=False)  # recorded as strict JSON


def test_target_error_picks_a_ray_count(small, tmp_path):
    summary = bake(small, tmp_path / "o.usdc", method="raytrace", target_error=0.01, audit=AUDIT, **THREADS)
    samples = summary.target["samples"]
    assert 16 <= samples <= 1024 and bake_settings(tmp_path / "o.usdc")["samples"] == samples
    candidates = summary.target["candidates"]
    assert [c["samples"] for c in candidates] == [16 * 2**k for k in range(len(candidates))]
    assert candidates[-1]["mae_high"] <= 0.01 and candidates[-1]["worst"] <= 0.01
    assert all(c["mae_high"] > 0.01 or c["worst"] > 0.01 for c in candidates[:-1])
    # The audit of the result (its own rays, the same reference) meets it too, within its sampling interval.
    assert summary.audit["mae_sampling_interval"][0] <= 0.01, summary.audit


def test_target_error_audit_repeats_the_check(small, tmp_path):
    """A disk preset bakes the checked vertices as the bake does: the audit of the result reads the same figures."""
    summary = bake(small, tmp_path / "o.usdc", target_error=0.01, audit=AUDIT, **THREADS)
    best = summary.target["candidates"][-1]
    np.testing.assert_allclose(summary.audit["mae"], best["mae"], rtol=1e-6)
    np.testing.assert_allclose(max(v for _, v in summary.audit["per_frame"]), best["worst"], rtol=1e-6)


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--target-error", "0", "target error must be"),
        ("--target-error", "-0.01", "target error must be"),
        ("--target-error", "nan", "target error must be"),
        ("--target-error", "1.5", "target error must be"),
        ("--target-error", "lots", "target error must be a number"),
        ("--audit", "0", "audit must be at least 1"),
        ("--audit", "-5", "audit must be at least 1"),
        ("--audit", "some", "audit must be a number of vertices, 'auto' or 'off'"),
    ],
)
def test_bad_audit_and_target_options_are_one_line(small, tmp_path, capsys, flag, value, message):
    out = tmp_path / "o.usdc"
    assert main(["bake", str(small), "-o", str(out), "--quiet", flag, value]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("warp-ao: error:") and "\n" not in err and message in err, err
    assert not out.exists()


@pytest.mark.parametrize("value", [0, -1, 2.5, True, "0"])
def test_api_audit_checks(value):
    with pytest.raises(InputError):
        check_audit(value)


def test_api_option_values():
    assert check_audit("off") is None and check_audit(None) is None and check_audit("12") == 12
    assert check_audit("auto") == "auto"
    assert check_target_error(None) is None and check_target_error("0.004") == 0.004
    for bad in (0.0, -1.0, math.nan, math.inf, 1.01):
        with pytest.raises(InputError):
            check_target_error(bad)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"resolution": 16, "near_field_other": 4.0, "max_solid_angle": 0.1},
        {"visibility": "sum"},
        {"near_field_other": 10.0, "max_solid_angle": 0.025},
    ],
    ids=["default", "coarse", "sum", "fine"],
)
def test_a_preset_adopting_the_frame_walks_as_after_its_own_update(tmp_path, options):
    """The target error's check shares one frame's elements, groups and burial among its presets
    (``DiskOcclusion.adopt_frame``): each preset's accessibility is then what its own update gives, bit for bit (the
    assembly at 0.3 detail: closed parts that bury each other, other walk settings and near radii)."""
    from warp_ao.geometry import SceneGeometry

    reader = StageReader(SCENES["assembly"](tmp_path / "a.usda", frames=3, detail=0.3))
    geometry = SceneGeometry(reader.scene)
    geometry.update(reader.grouping_pose())
    grouping = geometry.check_finite()
    geometry.update(reader.pose(2.0))
    host = geometry.check_finite()
    source = DiskOcclusion(geometry.triangles, grouping, geometry.mesh_vertex_start)
    source.update(host)
    settings = DiskSettings().updated(**options)
    own = DiskOcclusion(geometry.triangles, grouping, geometry.mesh_vertex_start, settings=settings, template=source)
    adopted = DiskOcclusion(
        geometry.triangles, grouping, geometry.mesh_vertex_start, settings=settings, template=source
    )
    own.update(host)
    adopted.adopt_frame(source.frame_state())
    expected, _ = own.compute()
    assert 0.05 < expected.mean() < 0.95 and (expected < 0.5).sum() > 10, "the parts occlude each other"
    np.testing.assert_array_equal(adopted.compute()[0], expected)
    for disk in (source, own, adopted):
        disk.close()

"""Stability of the disk method on every generated failure scene (issue 4) and the shells figure (issue 8).

Each scene is generated small (``DETAIL``, ``FRAMES`` frames over its whole animation), baked with the default
settings and with 1 pass, and compared with a ray-traced bake at ``SAMPLES`` rays (fixed seed) over every frame.
The bounds are what the current default achieves plus a small margin; the issue's target stands beside each one
(issue 4: MAE <= 0.02, P95 <= 0.08 on every frame against 1024 rays, temporal error below the reference's noise;
issue 8: MAE <= 0.05, P95 <= 0.20): tighten them as the algorithm improves. tools/failures.py measures the same at
full size against 1024 rays.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from dataclasses import replace as dataclasses_replace

import numpy as np
import pytest

from warp_ao.bake import bake
from warp_ao.occlusion import DiskSettings
from warp_ao.scenes.failures import SCENES
from warp_ao.usd.reader import read_baked_primvar

DETAIL = 0.5
FRAMES = 6
SAMPLES = 256
SEED = 5
# Scenes too large for DETAIL / FRAMES in a fast suite: their own reduced size (detail, frames).
REDUCED = {"assembly": (0.15, 4)}
# Threads, not frame chunks in worker processes: these bakes are too small to pay for starting processes.
THREADS = {"parallel": "threads"} if "parallel" in inspect.signature(bake).parameters else {}


@dataclass
class Measured:
    """Per frame, all meshes concatenated (sorted by path): the reference, the default bake, the 1-pass bake."""

    reference: dict[float, np.ndarray]
    disk: dict[float, np.ndarray]
    pass1: dict[float, np.ndarray]
    meshes: dict[str, slice]

    def mae(self, which: str = "disk") -> list[float]:
        got = getattr(self, which)
        return [float(np.mean(np.abs(got[t] - self.reference[t]))) for t in sorted(self.reference)]

    def p95(self, which: str = "disk") -> list[float]:
        got = getattr(self, which)
        return [float(np.percentile(np.abs(got[t] - self.reference[t]), 95)) for t in sorted(self.reference)]

    def temporal(self) -> float:
        times = sorted(self.reference)
        d, r = self.disk, self.reference
        return float(
            np.mean([np.mean(np.abs((d[t] - d[s]) - (r[t] - r[s]))) for s, t in zip(times, times[1:], strict=False)])
        )

    def noise_temporal(self, samples: int = SAMPLES) -> float:
        """Temporal error an exact method would score against this reference (binomial bound of its noise)."""
        times = sorted(self.reference)
        var = {t: self.reference[t] * (1.0 - self.reference[t]) / samples for t in times}
        return float(
            np.mean(
                [np.mean(np.sqrt(2.0 / math.pi * (var[s] + var[t]))) for s, t in zip(times, times[1:], strict=False)]
            )
        )


def _flat(path) -> tuple[dict[float, np.ndarray], dict[str, slice]]:
    data = read_baked_primvar(path, "ao")
    meshes = sorted(data)
    first = data[meshes[0]]
    sizes = np.cumsum([0] + [len(next(iter(data[m].values()))) for m in meshes])
    where = {m: slice(int(a), int(b)) for m, a, b in zip(meshes, sizes[:-1], sizes[1:], strict=True)}
    return {t: np.concatenate([data[m][t] for m in meshes]).astype(np.float64) for t in first}, where


def measure(
    name: str, folder, *, detail: float = DETAIL, frames: int | None = FRAMES, spec: str | None = None, samples=SAMPLES
) -> Measured:
    """Generate ``name``, bake the reference, the default disk settings and 1 pass on the frames of ``spec``."""
    scene = SCENES[name](folder / f"{name}.usda", frames=frames, detail=detail)
    common = dict(frames=spec or f"1:{FRAMES}", bent_normals=False, display_color="none", **THREADS)
    bake(scene, folder / "ray.usdc", method="raytrace", samples=samples, seed=SEED, **common)
    bake(scene, folder / "disk.usdc", method="disk", **common)
    bake(scene, folder / "pass1.usdc", method="disk", settings=DiskSettings().updated(passes=1), **common)
    (ray, where), (disk, _), (pass1, _) = (_flat(folder / f"{k}.usdc") for k in ("ray", "disk", "pass1"))
    return Measured(ray, disk, pass1, where)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    cache: dict[str, Measured] = {}

    def get(name: str) -> Measured:
        if name not in cache:
            detail, frames = REDUCED.get(name, (DETAIL, FRAMES))
            folder = tmp_path_factory.mktemp(name)
            cache[name] = measure(name, folder, detail=detail, frames=frames, spec=f"1:{frames}")
        return cache[name]

    return get


# scene: (MAE bound, P95 bound, temporal bound, pass-2-over-pass-1 allowance), every frame, default settings,
# DETAIL/FRAMES/SAMPLES above (the 256-ray reference's own noise is in these errors); each about 25% above what the
# defaults measured on 2026-12-13 (microbuffer, near field 4, one tree grouped by the first frame; comments).
# Issue 4 targets for every scene: MAE <= 0.02 and P95 <= 0.08 on every frame (against 1024 rays), temporal error
# below the reference's own noise, allowance 0 (issue 8: passes never raise pass 1's error); issue 8 for the shells:
# MAE <= 0.05, P95 <= 0.20.
BOUNDS = {
    "open_surfaces": (0.012, 0.036, 0.009, 0.002),  # measured MAE 0.0095, P95 0.0282, temporal 0.0071
    "near_contact": (0.016, 0.053, 0.011, 0.002),  # 0.0124, 0.0424, 0.0085
    "coarse_tessellation": (0.011, 0.034, 0.006, 0.002),  # 0.0081, 0.0264, 0.0043
    "pass_oscillation": (0.031, 0.110, 0.015, 0.002),  # 0.0245, 0.0867, 0.0117: the worst scene at this size
    "temporal_stability": (0.014, 0.036, 0.012, 0.002),  # 0.0109, 0.0283, 0.0092
    "shells": (0.017, 0.058, 0.011, 0.002),  # 0.0133, 0.0462, 0.0082
    "demo": (0.014, 0.038, 0.011, 0.002),  # 0.0109, 0.0298, 0.0088
    # 2026-12-18, groups' projected area to fourth order (a fixed share of its bound measured 0.0180, 0.0476):
    "crowd": (0.0155, 0.040, 0.012, 0.002),  # 0.0126, 0.0323, 0.0097
    # 2026-12-24, far footprints read where they lie behind exact triangles: the worst scene for its size.
    "props": (0.0145, 0.036, 0.002, 0.002),  # 0.0114, 0.0291, 0.0005
    # 2026-12-25, at its reduced size (REDUCED): plates, bolts, hoses and cables, many small open parts.
    "assembly": (0.0075, 0.0255, 0.0067, 0.002),  # 0.0060, 0.0204, 0.0053
}


def test_every_registry_scene_has_bounds():
    assert set(BOUNDS) == set(SCENES), "add bounds for new scenes"


@pytest.mark.parametrize("name", list(SCENES))
def test_error_against_rays(measured, name):
    """Per frame MAE and P95 against the ray-traced reference, and no NaN (issue 4 target: 0.02 / 0.08)."""
    m = measured(name)
    mae_bound, p95_bound, _, _ = BOUNDS[name]
    for t, mae, p95 in zip(sorted(m.reference), m.mae(), m.p95(), strict=True):
        assert np.isfinite(m.disk[t]).all(), f"{name} frame {t:g}: NaN or inf"
        assert ((m.disk[t] >= 0.0) & (m.disk[t] <= 1.0)).all(), f"{name} frame {t:g}: outside [0, 1]"
        assert mae <= mae_bound, f"{name} frame {t:g}: MAE {mae:.4f} > {mae_bound} (target 0.02)"
        assert p95 <= p95_bound, f"{name} frame {t:g}: P95 {p95:.4f} > {p95_bound} (target 0.08)"


@pytest.mark.parametrize("name", list(SCENES))
def test_temporal_error(measured, name):
    """Frame-to-frame changes follow the reference's (target: below the reference's own sampling noise)."""
    m = measured(name)
    temporal, noise = m.temporal(), m.noise_temporal()
    assert temporal <= BOUNDS[name][2], f"{name}: temporal error {temporal:.4f} > {BOUNDS[name][2]}"
    # The target, against this test's 256-ray reference (whose noise is twice a 1024-ray one's).
    assert temporal < noise, (
        f"{name}: temporal error {temporal:.4f} above the {SAMPLES}-ray reference's noise {noise:.4f}"
    )


@pytest.mark.parametrize("name", list(SCENES))
def test_passes_do_not_raise_the_error_of_pass_1(measured, name):
    """Issue 8: on every frame the default passes are no worse than 1 pass (allowance now, target 0)."""
    m = measured(name)
    allowance = BOUNDS[name][3]
    for t, final, first in zip(sorted(m.reference), m.mae(), m.mae("pass1"), strict=True):
        assert final <= first + allowance, (
            f"{name} frame {t:g}: MAE {final:.4f} after the passes, {first:.4f} after pass 1 (allowance {allowance})"
        )


def test_crowd_ground_is_not_under_occluded(measured):
    """Other figures' closed limbs seen as groups project their true area: the ground among sixteen figures is
    within 0.006 of the rays on average, every frame (mean signed error, which the reference's noise averages out
    of; a fixed share of the Cauchy-Schwarz bound drew every closed group 24% small and left it 0.021 too light)."""
    m = measured("crowd")
    where = m.meshes["/World/Ground"]
    for t in sorted(m.reference):
        bias = float(np.mean(m.disk[t][where] - m.reference[t][where]))
        assert abs(bias) <= 0.006, f"frame {t:g}: the ground's mean signed error is {bias:+.4f}"
    figures = [np.mean(m.disk[t] - m.reference[t]) for t in sorted(m.reference)]
    np.testing.assert_allclose(figures, 0.0, atol=0.006, err_msg="every mesh together")


def test_shells_buried_parts_are_dark(measured):
    """Issue 8: parts nested inside closed shells are as dark as every ray from there finds them."""
    from warp_ao.scenes.shells import NESTED_MESHES

    m = measured("shells")
    for mesh in NESTED_MESHES:
        where = m.meshes[f"/World/Figure/{mesh}"]
        for t in sorted(m.reference):
            np.testing.assert_allclose(m.reference[t][where], 0.0, atol=0.02, err_msg=f"rays from inside {mesh}")
            np.testing.assert_allclose(m.disk[t][where], 0.0, atol=0.05, err_msg=f"{mesh} frame {t:g}")


def test_scenes_are_small_skinned_and_animated(tmp_path):
    """Every generated scene at full detail: ~1.5k-5k vertices, skinned, 12-24 frames; seams weld closed in mode 1."""
    from warp_ao.hygiene import mesh_hygiene
    from warp_ao.scenes.shells import FLIPPED_MESHES, SHELL_COUNT
    from warp_ao.usd.reader import StageReader

    for name, generate in SCENES.items():
        reader = StageReader(generate(tmp_path / f"{name}.usda"))
        scene = reader.scene
        frames = reader.frames()
        most = {"crowd": 20000, "assembly": 40000}.get(name, 6000)
        assert 1500 <= scene.vertex_count <= most, f"{name}: {scene.vertex_count} vertices"
        assert 12 <= len(frames) <= 48 and any(mesh.skin is not None for mesh in scene.meshes), name
        if name == "open_surfaces":
            reports = {r.path.rsplit("/", 1)[-1]: r for r in mesh_hygiene(scene)}
            assert reports["Torso"].welded_vertex_count < reports["Torso"].vertex_count, "seams split the torso"
            assert reports["Torso"].closure == "closed" and reports["Skirt"].closure == "open"
            assert reports["Ground"].closure == "open" and reports["Cape"].closure == "open"
        if name == "shells":
            reports = mesh_hygiene(scene)
            figure = [r for r in reports if r.path.startswith("/World/Figure/")]
            assert sum(len(r.shells) for r in figure) == SHELL_COUNT >= 20
            kinds = {r.path.rsplit("/", 1)[-1]: r for r in figure}
            assert all(kinds[mesh].orientation == "inverted" for mesh in FLIPPED_MESHES), FLIPPED_MESHES
            assert kinds["UpperArmL"].orientation == "mixed"
            assert kinds["ChestPlate"].closure == "open" and kinds["Reactor"].buried_share == 1.0
            assert len(frames) >= 24


# Full size against 1024 rays on 4 frames (tools/failures.py checks every frame): issue 4's target, 0.02 / 0.08, on
# every scene; worst frames measured by tools/failures.py with the defaults on 2026-12-13 in the comments.
FULL_BOUNDS = {
    "open_surfaces": (0.02, 0.08),  # worst frame MAE 0.0092, P95 0.0296
    "near_contact": (0.02, 0.08),  # 0.0077, 0.0293
    "coarse_tessellation": (0.02, 0.08),  # 0.0068, 0.0296
    "pass_oscillation": (0.0205, 0.08),  # 0.0199, 0.0756: at the target (frame 1, checked here)
    "temporal_stability": (0.02, 0.08),  # 0.0065, 0.0184
    "shells": (0.02, 0.08),  # 0.0134, 0.0431
    "demo": (0.02, 0.08),  # 0.0067, 0.0174
    "crowd": (0.02, 0.08),  # 2026-12-18: tools/failures.py below
    "props": (0.02, 0.08),  # 2026-12-24: 0.0070, 0.0230
    "assembly": (0.02, 0.08),  # 2026-12-25: issue 33's scene (35k vertices: slow)
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENES))
def test_full_size_against_1024_rays(tmp_path, name):
    spec = "1:24x7" if name in ("temporal_stability", "shells", "demo", "crowd") else "1:16x5"
    if name == "assembly":
        spec = "6"  # its middle frame only: 35k vertices at 1,024 rays take about 50 s a frame here
    m = measure(name, tmp_path, detail=1.0, frames=None, spec=spec, samples=1024)
    mae_bound, p95_bound = FULL_BOUNDS[name]
    for t, mae, p95 in zip(sorted(m.reference), m.mae(), m.p95(), strict=True):
        assert np.isfinite(m.disk[t]).all(), f"{name} frame {t:g}: NaN or inf"
        assert mae <= mae_bound, f"{name} frame {t:g}: MAE {mae:.4f} > {mae_bound} (target 0.02)"
        assert p95 <= p95_bound, f"{name} frame {t:g}: P95 {p95:.4f} > {p95_bound} (target 0.08)"


@pytest.fixture(scope="module")
def tool():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "failures.py"
    spec = importlib.util.spec_from_file_location("failures_tool", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_reference_noise_of_a_binomial_estimator(tool):
    """Two seeds of an N-sample estimator: their difference gives the noise the binomial formula predicts."""
    rng = np.random.default_rng(7)
    truth = {float(t): rng.uniform(0.1, 0.9, 4000) for t in range(4)}
    samples = 256

    def estimate():
        return {t: rng.binomial(samples, p) / samples for t, p in truth.items()}

    noise = tool.reference_noise(estimate(), estimate(), samples)
    np.testing.assert_allclose(noise["seed_mae"], noise["binomial_mae"], rtol=0.05, err_msg="per-frame noise")
    np.testing.assert_allclose(noise["seed_temporal"], noise["binomial_temporal"], rtol=0.05, err_msg="temporal noise")
    exact = np.mean([np.mean(np.sqrt(2 / np.pi * p * (1 - p) / samples)) for p in truth.values()])
    np.testing.assert_allclose(noise["binomial_mae"], exact, rtol=0.05)


@pytest.mark.parametrize(
    ("temporal", "noise", "own_rms", "noise_rms", "expected"),
    [
        # An exact method scores one reference's noise in the raw error, and about 0 against the true change.
        (0.0016, 0.0016, 0.0002, 0.0020, True),
        (0.0016, 0.0012, 0.0019, 0.0020, True),
        (0.0020, 0.0012, 0.0030, 0.0020, False),
        (0.0010, 0.0012, 0.0021, 0.0020, False),
        # Without a second seed only the raw error against the noise estimate is there.
        (0.0010, 0.0012, math.nan, math.nan, True),
        (0.0016, 0.0012, math.nan, math.nan, False),
    ],
)
def test_target_reads_the_temporal_error_against_the_truth(tool, temporal, noise, own_rms, noise_rms, expected):
    row = tool.Row(
        scene="s",
        method="default",
        vertices=10,
        frames=4,
        mae_worst=0.01,
        mae_mean=0.01,
        p95_worst=0.05,
        temporal=temporal,
        temporal_worst=temporal,
        reference_change=0.01,
        noise_temporal=noise,
        nan_count=0,
        seconds_per_frame=0.1,
        loop_seconds_per_frame=0.1,
        pass1_mae_worst=0.01,
        pass1_p95_worst=0.05,
        worst_frame=1.0,
        temporal_truth_rms=own_rms,
        noise_temporal_rms=noise_rms,
    )
    assert row.temporal_below_noise is expected and row.meets_target is expected
    assert not dataclasses_replace(row, mae_worst=0.03).meets_target


def test_parse_methods(tool):
    methods = tool.parse_methods("default; bf=refine:inf,passes:1 ;nb=buried:false")
    assert [m.name for m in methods] == ["default", "bf", "nb"]
    assert methods[1].options == {"refine": math.inf, "passes": 1} and methods[2].options == {"buried": False}
    assert methods[1].settings().refine == math.inf
    with pytest.raises(SystemExit):
        tool.parse_methods("x=no_such_field:1")


def test_tool_on_a_tiny_scene(tool, tmp_path, capsys):
    code = tool.main(
        [
            "--scenes",
            "near_contact",
            "--no-characters",
            "--detail",
            "0.3",
            "--frames",
            "3",
            "--reference-samples",
            "16",
            "--methods",
            "default;p1=passes:1",
            "--cache",
            str(tmp_path / "cache"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert code == 0
    text = (tmp_path / "out" / "failures.md").read_text()
    assert "| near_contact | default |" in text and "| near_contact | p1 |" in text
    import json

    rows = json.loads((tmp_path / "out" / "failures.json").read_text())
    assert len(rows) == 2 and all(r["frames"] == 3 and r["nan_count"] == 0 for r in rows)
    assert all(0.0 <= r["mae_worst"] <= 1.0 and r["seconds_per_frame"] > 0 for r in rows)
    # The references are cached: a second run bakes no reference.
    capsys.readouterr()
    tool.main(
        [
            "--scenes",
            "near_contact",
            "--no-characters",
            "--detail",
            "0.3",
            "--frames",
            "3",
            "--reference-samples",
            "16",
            "--cache",
            str(tmp_path / "cache"),
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert "reference 16 rays" not in capsys.readouterr().err

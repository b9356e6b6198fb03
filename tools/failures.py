"""Failure-mode harness (issues 4 and 8): disk-method error on every generated scene and shared character.

For every scene of :data:`warp_ao.scenes.failures.SCENES` (the failure-mode scenes, the shells figure, the demo)
and every character in ``../shared/assets/characters``:

1. generate the scene into the cache (``--cache``, default ``.cache/warp-ao/failures``), keyed by the generator
   sources, frames and detail;
2. bake a ray-traced reference once (``--reference-samples`` rays, default 1024, seed :data:`REFERENCE_SEED`) and,
   unless ``--no-second-reference``, a second one with another seed; both are cached by the scene file's hash,
   samples, seed and frames, so reruns only bake the disk method;
3. bake each disk configuration of ``--methods`` (and the same configuration with 1 pass, for the pass-1 error)
   with :func:`warp_ao.bake.bake`, and compare it with :func:`warp_ao.compare.compare_bakes`.

The table (printed, and written to ``--out``/failures.md and failures.json) has one row per scene and method:
worst-frame and mean per-frame mean absolute error, worst-frame P95, NaN count, temporal error (mean over frame
pairs of the mean |disk change - reference change|, and its worst pair) next to the reference's own mean change and
the temporal error the reference's sampling noise alone gives (what an exact method would score: from the two
seeds, the mean |change of A - change of B| / sqrt(2); and the binomial bound ``sqrt(2/pi (s_t^2 + s_t-1^2))``,
``s^2 = a (1 - a) / N``), the same in RMS with reference A's noise removed in quadrature, wall seconds per frame of
the bake's loop (USD reading and authoring included; the thread-seconds of points + elements + occlusion next to
it), and the pass-1 worst-frame MAE and P95 beside the final ones. Rows that miss the issue 4 target (MAE <= 0.02
and P95 <= 0.08 on every frame, temporal error below the reference's noise: the RMS estimate against the true
change below one reference's RMS noise where a second seed is baked) are flagged.

``--chart`` also runs :func:`speed_accuracy.sweep` (from tools/speed_accuracy.py, imported) on a few frames of each
scene and writes its speed-accuracy chart, table and equal-error speed-ups to ``--charts``/<scene>/ (default
docs/figures/failures).

Method specs are ``;``-separated, each ``name=key:value,key:value`` over :class:`warp_ao.occlusion.DiskSettings`
fields, or ``default``:

    python tools/failures.py
    python tools/failures.py --scenes near_contact,shells --methods "default;p3=passes:3;bf=refine:inf"
    python tools/failures.py --no-characters --chart
    python tools/failures.py --audit --targets 0.01,0.003      # the audit's honesty and the target errors

``--audit`` writes a different table (``--out``/failures_audit.md and .json) instead: per scene, the default bake's
audit (:mod:`warp_ao.audit`: mean error, its interval, reference noise, its own seconds against the bake's) next to
the full comparison of every vertex and frame against the 1024-ray reference A, whether the full figure lies in the
interval and within 30% (or 0.0015) of the estimate, and for each ``--targets`` error the preset it chose, the worst
frame's mean error against reference A and the bake's wall seconds against the default's.

Timings on a shared machine are noisy; the report states the load average and other processes' CPU share.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CHARACTERS = REPO.parent / "shared" / "assets" / "characters"
DEFAULT_CACHE = REPO / ".cache" / "warp-ao" / "failures"
DEFAULT_OUT = REPO / "docs" / "figures" / "failures"
REFERENCE_SEED = 20240601
SECOND_SEED = 977
TARGET_MAE = 0.02
TARGET_P95 = 0.08
MAX_CHARACTER_FRAMES = 24
SCENE_SOURCES = ("failures.py", "shells.py", "demo.py", "primitives.py", "assembly.py")

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _bake_options() -> dict:
    """Each launch sharded across threads (not frame chunks in processes): per-frame compute times that compare."""
    import inspect

    from warp_ao.bake import bake

    return {"parallel": "threads"} if "parallel" in inspect.signature(bake).parameters else {}


@dataclass
class Method:
    """A named disk configuration: :class:`DiskSettings` field overrides."""

    name: str
    options: dict = field(default_factory=dict)

    def settings(self):
        from warp_ao.occlusion import DiskSettings

        return DiskSettings().updated(**self.options)


def parse_methods(text: str) -> list[Method]:
    """``"default;p3=passes:3,refine:inf"`` -> methods; values are parsed as int, float, bool or kept as text."""
    from warp_ao.occlusion import DiskSettings

    fields = {f.name: f for f in dataclasses.fields(DiskSettings)}
    methods = []
    for item in text.split(";"):
        item = item.strip()
        if not item:
            continue
        if item == "default":
            methods.append(Method("default"))
            continue
        name, _, spec = item.partition("=")
        options = {}
        for pair in spec.split(","):
            key, _, value = pair.partition(":")
            key = key.strip().replace("-", "_")
            if key not in fields:
                raise SystemExit(f"error: unknown DiskSettings field {key!r} in {item!r}")
            kind = type(getattr(DiskSettings(), key))
            if kind is bool:
                options[key] = value.strip().lower() in ("1", "true", "yes", "on")
            elif kind in (int, float):
                options[key] = kind(float(value)) if kind is int else float(value)
            else:
                options[key] = value.strip()
        methods.append(Method(name.strip(), options))
    return methods


def _hash_files(paths) -> str:
    h = hashlib.sha1()
    for p in paths:
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:12]


@dataclass
class SceneInput:
    name: str
    path: Path
    frames: str  # USD frame spec passed to bake()
    kind: str  # "generated" or "character"


def generated_scene(name: str, cache: Path, *, frames: int | None, detail: float) -> SceneInput:
    """Generate (or reuse from the cache) one registry scene."""
    from warp_ao.scenes import failures

    sources = [REPO / "scenes" / s for s in SCENE_SOURCES]
    key = _hash_files(sources) + f"_f{frames or 0}_d{detail:g}"
    path = cache / "scenes" / f"{name}_{key}.usda"
    if not path.exists():
        tmp = path.with_name(path.stem + ".tmp.usda")
        failures.SCENES[name](tmp, frames=frames, detail=detail)
        os.replace(tmp, path)
    from warp_ao.usd.reader import StageReader

    times = StageReader(path).frames()
    return SceneInput(name, path, f"{times[0]:g}:{times[-1]:g}", "generated")


def character_scene(path: Path, max_frames: int = MAX_CHARACTER_FRAMES) -> SceneInput:
    """A shared character with a frame spec of at most ``max_frames`` evenly strided frames."""
    from warp_ao.usd.reader import StageReader

    times = StageReader(path).frames()
    stride = max(1, math.ceil(len(times) / max_frames))
    last = times[0] + stride * ((len(times) - 1) // stride)
    return SceneInput(path.stem, path, f"{times[0]:g}:{last:g}x{stride}", "character")


def reference(scene: SceneInput, cache: Path, samples: int, seed: int, say) -> Path:
    """Bake (or reuse) a ray-traced reference of ``scene``."""
    from warp_ao.bake import bake

    key = _hash_files([scene.path]) + f"_{samples}_{seed}_{scene.frames.replace(':', '-')}"
    out = cache / "references" / f"{scene.name}_{key}.usdc"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    bake(
        scene.path,
        out,
        method="raytrace",
        samples=samples,
        seed=seed,
        frames=scene.frames,
        bent_normals=False,
        display_color="none",
        **_bake_options(),
    )
    say(f"{scene.name}: reference {samples} rays seed {seed} in {time.perf_counter() - started:.1f} s")
    return out


def _flat(path: Path) -> dict[float, np.ndarray]:
    from warp_ao.usd.reader import read_baked_primvar

    data = read_baked_primvar(path, "ao")
    meshes = sorted(data)
    times = sorted(set.intersection(*(set(data[m]) for m in meshes)))
    return {t: np.concatenate([data[m][t].reshape(-1) for m in meshes]).astype(np.float64) for t in times}


def temporal_rms(
    baked: dict[float, np.ndarray], a: dict[float, np.ndarray], b: dict[float, np.ndarray] | None
) -> tuple[float, float]:
    """Frame-to-frame error in RMS terms, with the reference's own noise taken out.

    The raw temporal error compares the bake's change with reference A's, whose sampling noise it contains: an exact
    method scores that noise, so it cannot come out below it. Noise adds in quadrature, so with a second reference B
    (independent noise of the same size) ``rms(dO - dA)^2 - rms(dA - dB)^2 / 2`` estimates the bake's own squared
    error against the true change.

    Returns:
        ``(estimate against the truth, one reference's noise)``: RMS over vertices and frame pairs, or NaN without B.
    """
    if b is None:
        return math.nan, math.nan
    times = sorted(set(baked) & set(a) & set(b))
    pairs = list(zip(times, times[1:], strict=False))
    if not pairs:
        return math.nan, math.nan
    own = np.mean([np.mean(((baked[t] - baked[s]) - (a[t] - a[s])) ** 2) for s, t in pairs])
    noise = np.mean([np.mean(((a[t] - a[s]) - (b[t] - b[s])) ** 2) for s, t in pairs]) / 2.0
    return float(math.sqrt(max(own - noise, 0.0))), float(math.sqrt(noise))


def reference_noise(a: dict[float, np.ndarray], b: dict[float, np.ndarray] | None, samples: int) -> dict:
    """Sampling noise of a reference: per-frame MAE and temporal error an exact method would score against it.

    Args:
        a: Reference (seed A) per frame.
        b: Reference with another seed, or None.
        samples: Rays per vertex.

    Returns:
        ``binomial_mae`` (mean sqrt(2/pi a(1-a)/N), an upper bound: stratified rays do better),
        ``binomial_temporal`` (mean sqrt(2/pi (s_t^2 + s_t-1^2))), and with ``b``: ``seed_mae`` (mean |A - B| /
        sqrt 2) and ``seed_temporal`` (mean |change A - change B| / sqrt 2).
    """
    times = sorted(a)
    var = {t: np.clip(a[t], 0.0, 1.0) * (1.0 - np.clip(a[t], 0.0, 1.0)) / samples for t in times}
    out = {
        "binomial_mae": float(np.mean([np.mean(np.sqrt(2.0 / math.pi * var[t])) for t in times])),
        "binomial_temporal": float(
            np.mean(
                [np.mean(np.sqrt(2.0 / math.pi * (var[t] + var[s]))) for s, t in zip(times, times[1:], strict=False)]
            )
        )
        if len(times) > 1
        else math.nan,
    }
    if b is not None:
        out["seed_mae"] = float(np.mean([np.mean(np.abs(a[t] - b[t])) for t in times]) / math.sqrt(2.0))
        if len(times) > 1:
            out["seed_temporal"] = float(
                np.mean(
                    [np.mean(np.abs((a[t] - a[s]) - (b[t] - b[s]))) for s, t in zip(times, times[1:], strict=False)]
                )
                / math.sqrt(2.0)
            )
    return out


@dataclass
class Row:
    scene: str
    method: str
    vertices: int
    frames: int
    mae_worst: float
    mae_mean: float
    p95_worst: float
    temporal: float
    temporal_worst: float
    reference_change: float
    noise_temporal: float
    nan_count: int
    seconds_per_frame: float
    loop_seconds_per_frame: float
    pass1_mae_worst: float
    pass1_p95_worst: float
    worst_frame: float
    noise: dict = field(default_factory=dict)
    temporal_truth_rms: float = math.nan
    noise_temporal_rms: float = math.nan

    @property
    def temporal_below_noise(self) -> bool:
        """The bake's own frame-to-frame error is below one reference's sampling noise.

        The raw temporal error holds reference A's noise, so an exact method scores the noise itself there and
        cannot come out below it: with a second seed the test is the RMS estimate against the true change (A's noise
        taken out) against one reference's noise in RMS; without one, the raw error against the noise estimate.
        """
        if math.isfinite(self.temporal_truth_rms) and math.isfinite(self.noise_temporal_rms):
            return self.temporal_truth_rms < self.noise_temporal_rms
        return not self.temporal > self.noise_temporal

    @property
    def meets_target(self) -> bool:
        return (
            self.mae_worst <= TARGET_MAE
            and self.p95_worst <= TARGET_P95
            and self.nan_count == 0
            and self.temporal_below_noise
        )


def bake_disk(scene: SceneInput, cache: Path, method: Method, passes: int | None = None):
    """Bake the disk method; returns ``(output path, summary)``."""
    from warp_ao.bake import bake

    settings = method.settings()
    if passes is not None:
        settings = settings.updated(passes=passes)
    out = cache / "disk" / f"{scene.name}_{method.name}{'_p1' if passes == 1 else ''}.usdc"
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = bake(
        scene.path,
        out,
        method="disk",
        settings=settings,
        frames=scene.frames,
        bent_normals=False,
        display_color="none",
        **_bake_options(),
    )
    return out, summary


def _stats(baked: Path, ref: Path):
    from warp_ao.compare import compare_bakes

    comparison = compare_bakes(baked, ref)
    frames = comparison.frames
    worst = max(frames, key=lambda t: frames[t].mean_abs)
    temporal = [s.temporal for s in frames.values() if s.temporal is not None]
    return comparison, worst, temporal


def measure(scene: SceneInput, methods: list[Method], cache: Path, *, samples: int, second: bool, say) -> list[Row]:
    """Every method's row for one scene (references from the cache or baked now)."""
    ref_a = reference(scene, cache, samples, REFERENCE_SEED, say)
    ref_b = reference(scene, cache, samples, SECOND_SEED, say) if second else None
    a = _flat(ref_a)
    b = _flat(ref_b) if ref_b else None
    noise = reference_noise(a, b, samples)
    noise_temporal = noise.get("seed_temporal", noise["binomial_temporal"])
    rows = []
    for method in methods:
        out, summary = bake_disk(scene, cache, method)
        baked = _flat(out)
        nan_count = int(sum(np.count_nonzero(~np.isfinite(v)) for v in baked.values()))
        comparison, worst, temporal = _stats(out, ref_a)
        frames = comparison.frames
        if method.settings().passes == 1:
            p1 = comparison
        else:
            p1 = _stats(bake_disk(scene, cache, method, passes=1)[0], ref_a)[0]
        stage = summary.stage_seconds
        compute = (stage.get("points", 0.0) + stage.get("elements", 0.0) + stage.get("occlusion", 0.0)) / max(
            1, summary.frame_count
        )
        row = Row(
            scene=scene.name,
            method=method.name,
            vertices=summary.element_count,
            frames=len(frames),
            mae_worst=frames[worst].mean_abs,
            mae_mean=float(np.mean([s.mean_abs for s in frames.values()])),
            p95_worst=max(s.p95 for s in frames.values()),
            temporal=float(np.mean(temporal)) if temporal else math.nan,
            temporal_worst=max(temporal) if temporal else math.nan,
            reference_change=comparison.overall.reference_change or math.nan,
            noise_temporal=noise_temporal,
            nan_count=nan_count,
            seconds_per_frame=compute,
            loop_seconds_per_frame=summary.seconds_per_frame,
            pass1_mae_worst=max(s.mean_abs for s in p1.frames.values()),
            pass1_p95_worst=max(s.p95 for s in p1.frames.values()),
            worst_frame=worst,
            noise=noise,
        )
        row.temporal_truth_rms, row.noise_temporal_rms = temporal_rms(baked, a, b)
        rows.append(row)
        say(
            f"{scene.name} {method.name}: MAE worst {row.mae_worst:.4f} (frame {worst:g}), P95 worst "
            f"{row.p95_worst:.4f}, temporal {row.temporal:.4f} / noise {row.noise_temporal:.4f}, "
            f"{row.seconds_per_frame:.3f} s/frame"
        )
    return rows


def markdown(rows: list[Row], methods: list[Method], *, samples: int, load: tuple, usage: dict) -> str:
    lines = [
        "# Disk method on the failure scenes",
        "",
        f"Reference: Warp ray tracing, {samples} rays per vertex (seed {REFERENCE_SEED}); noise from a second seed "
        f"({SECOND_SEED}) where baked. Target (issue 4): MAE <= {TARGET_MAE} and P95 <= {TARGET_P95} on every frame, "
        "no NaN, temporal error below the reference's own noise. The raw temporal error holds reference A's noise "
        "(an exact method scores the 'ref noise' column), so the RMS column also estimates the bake's own temporal "
        "error against the true change (A's noise removed in quadrature, from the second seed) next to one "
        "reference's noise in RMS; the target column compares those two where the second seed is baked. "
        "s/frame: wall seconds per frame of the bake loop (every core, USD reading and "
        "authoring included); in brackets the thread-seconds per frame of points + elements + occlusion. Load average "
        "before "
        f"{load[0][0]:.2f}/{load[0][1]:.2f}/{load[0][2]:.2f}, after {load[1][0]:.2f}/{load[1][1]:.2f}/"
        f"{load[1][2]:.2f} on {os.cpu_count()} cores"
        + (
            f"; other processes used {100 * usage['other_share']:.0f}% of the machine over {usage['wall_s']:.0f} s."
            if usage
            else "."
        ),
        "",
        "Methods: " + "; ".join(f"`{m.name}` = {m.options or 'DiskSettings()'}" for m in methods),
        "",
        "| scene | method | verts | frames | MAE worst (frame) | MAE mean | P95 worst | pass-1 MAE / P95 worst "
        "| temporal (worst) | ref change | ref noise (temporal / MAE) | temporal RMS: own (est.) / ref noise "
        "| NaN | s/frame | target |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---:|",
    ]
    for r in rows:
        noise_mae = r.noise.get("seed_mae", r.noise.get("binomial_mae", math.nan))
        lines.append(
            f"| {r.scene} | {r.method} | {r.vertices:,} | {r.frames} | {r.mae_worst:.4f} ({r.worst_frame:g}) "
            f"| {r.mae_mean:.4f} | {r.p95_worst:.4f} | {r.pass1_mae_worst:.4f} / {r.pass1_p95_worst:.4f} "
            f"| {r.temporal:.4f} ({r.temporal_worst:.4f}) | {r.reference_change:.4f} "
            f"| {r.noise_temporal:.4f} / {noise_mae:.4f} | {r.temporal_truth_rms:.4f} / {r.noise_temporal_rms:.4f} "
            f"| {r.nan_count} "
            f"| {r.loop_seconds_per_frame:.3f} ({r.seconds_per_frame:.3f}) | {'yes' if r.meets_target else '**no**'} |"
        )
    return "\n".join(lines) + "\n"


def chart(scene: SceneInput, out: Path, *, samples: int, say) -> list[str]:
    """Speed-accuracy sweep and chart of one scene (tools/speed_accuracy.py), on its first, middle and last frame."""
    import speed_accuracy

    from warp_ao.occlusion import DiskSettings

    # The default's passes only (a microbuffer needs one; a sum's other pass counts are in the table's pass-1 column).
    result = speed_accuracy.sweep(
        scene.path,
        None,
        reference_samples=samples,
        passes=(DiskSettings().passes,),
        refines=(1.5, 2.0, 3.0, 4.0, math.inf),
        shadow_terms=("form-factor",),
        # Up to the reference's own count: near it, rays' error is two references' noise, what the disk must beat.
        samples=(4, 16, 64, 256, 1024),
        embree=False,
        repeats=3,
        throughput_samples=None,
        progress=say,
    )
    result.scene_name = scene.name
    folder = out / scene.name
    speed_accuracy.write_outputs(result, folder, chart=True)
    by_timing = speed_accuracy.equal_error_by_timing(result)
    return [f"{scene.name}, {how} timing: {s.line()}" for how, lines in by_timing.items() for s in lines]


def audit_rows(scene: SceneInput, cache: Path, *, samples: int, targets: list[float], say) -> dict:
    """The default bake's audit against the full comparison, and the target errors, for one scene."""
    from warp_ao.bake import bake

    ref = _flat(reference(scene, cache, samples, REFERENCE_SEED, say))
    out = cache / "audit" / f"{scene.name}_default.usdc"
    out.parent.mkdir(parents=True, exist_ok=True)
    common = dict(frames=scene.frames, bent_normals=False, display_color="none", **_bake_options())
    summary = bake(scene.path, out, **common)
    baked = _flat(out)
    full = float(np.mean([np.mean(np.abs(baked[t] - ref[t])) for t in ref]))
    audit = summary.audit
    low, high = audit["mae_interval"]
    row = {
        "scene": scene.name,
        "vertices": summary.element_count,
        "frames": summary.frame_count,
        "full_mae": full,
        "audit": audit,
        "inside": bool(low <= full <= high),
        "within": bool(abs(audit["mae"] - full) <= max(0.3 * full, 0.0015)),
        "audit_share": audit["seconds"] / max(1e-9, summary.seconds - audit["seconds"]),
        "default_seconds": summary.seconds,
        "targets": [],
    }
    say(
        f"{scene.name}: full {full:.4f}, audit {audit['mae']:.4f} [{low:.4f}, {high:.4f}] noise "
        f"{audit['reference_noise']:.4f}; audit {audit['seconds']:.2f} s of {summary.seconds:.1f} s"
    )
    for target in targets:
        chosen = bake(scene.path, cache / "audit" / f"{scene.name}_{target:g}.usdc", target_error=target, **common)
        values = _flat(cache / "audit" / f"{scene.name}_{target:g}.usdc")
        worst = max(float(np.mean(np.abs(values[t] - ref[t]))) for t in ref)
        row["targets"].append(
            {
                "target": target,
                "chosen": chosen.target["chosen"],
                "met_on_check": chosen.target["met"],
                "worst_frame_mae": worst,
                "meets": worst <= target,
                "seconds": chosen.seconds,
                "time_ratio": chosen.seconds / summary.seconds,
            }
        )
        say(f"{scene.name} target {target:g}: {chosen.target['chosen']}, worst frame {worst:.4f}")
    return row


def audit_markdown(rows: list[dict], targets: list[float], *, samples: int, load: tuple) -> str:
    """The ``--audit`` table."""
    head = (
        "| scene | vertices | frames | full MAE | audit MAE [interval] | ref. noise | in interval | within 30% "
        "(0.0015) | audit cost |"
    )
    for target in targets:
        head += f" target {target:g}: chosen, worst frame, time vs default |"
    lines = [
        "# The audit against the full comparison",
        "",
        f"Full MAE: every vertex and frame against a {samples}-ray reference (seed {REFERENCE_SEED}); audit: the "
        "default bake's own estimate (warp_ao.audit). Audit cost: its seconds over the rest of the bake's wall time "
        f"(threads, not processes; load average {load[0][0]:.1f} before, {load[1][0]:.1f} after). Target columns: "
        "the preset --target-error chose, its worst frame's mean error against the same reference, and the bake's "
        "wall time (check and audit included) over the default bake's.",
        "",
        head,
        "|---|---:|---:|---:|---:|---:|---|---|---:|" + "---|" * len(targets),
    ]
    for r in rows:
        a = r["audit"]
        low, high = a["mae_interval"]
        line = (
            f"| {r['scene']} | {r['vertices']:,} | {r['frames']} | {r['full_mae']:.4f} | {a['mae']:.4f} "
            f"[{low:.4f}, {high:.4f}] | {a['reference_noise']:.4f} | {'yes' if r['inside'] else '**no**'} | "
            f"{'yes' if r['within'] else '**no**'} | {100 * r['audit_share']:.1f}% |"
        )
        for t in r["targets"]:
            mark = "" if t["meets"] else " **(missed)**"
            line += f" {t['chosen']}, {t['worst_frame_mae']:.4f}{mark}, {t['time_ratio']:.2f}x |"
        lines.append(line)
    inside = sum(r["inside"] for r in rows)
    within = sum(r["within"] for r in rows)
    lines += ["", f"In the interval: {inside} of {len(rows)}; within 30% (or 0.0015): {within} of {len(rows)}.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from warp_ao.scenes.failures import SCENES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", help=f"comma list of {', '.join(SCENES)} (default all), or none")
    parser.add_argument("--no-characters", action="store_true", help="skip ../shared/assets/characters")
    parser.add_argument("--characters", help="comma list of character names (default all)")
    parser.add_argument("--methods", default="default", help="';'-separated method specs (default: default)")
    parser.add_argument("--frames", type=int, help="frames of the generated scenes (default each scene's own)")
    parser.add_argument("--detail", type=float, default=1.0, help="tessellation of the generated scenes")
    parser.add_argument("--reference-samples", type=int, default=1024)
    parser.add_argument("--no-second-reference", action="store_true", help="noise from the binomial bound only")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder of failures.md / failures.json")
    parser.add_argument("--chart", action="store_true", help="also the speed-accuracy chart per scene")
    parser.add_argument("--charts", type=Path, default=None, help="folder of the charts (default --out)")
    parser.add_argument("--audit", action="store_true", help="the audit's honesty and the target errors instead")
    parser.add_argument("--targets", default="0.01,0.003", help="target errors for --audit (comma list, or none)")
    args = parser.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    import speed_accuracy

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    names = list(SCENES) if args.scenes is None else [n.strip() for n in args.scenes.split(",") if n.strip()]
    if names == ["none"]:
        names = []
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        parser.error(f"unknown scene {unknown[0]!r}; choose from {', '.join(SCENES)}")
    methods = parse_methods(args.methods)
    load_before = os.getloadavg()
    snapshot = speed_accuracy._cpu_snapshot()
    scenes = [generated_scene(n, args.cache, frames=args.frames, detail=args.detail) for n in names]
    if not args.no_characters and CHARACTERS.is_dir():
        wanted = None if not args.characters else {c.strip() for c in args.characters.split(",")}
        for path in sorted(CHARACTERS.glob("*.usd*")):
            if wanted is None or path.stem in wanted:
                scenes.append(character_scene(path))
    if args.audit:
        targets = [float(t) for t in args.targets.split(",") if t.strip() and t.strip() != "none"]
        found = [
            audit_rows(scene, args.cache, samples=args.reference_samples, targets=targets, say=say) for scene in scenes
        ]
        text = audit_markdown(found, targets, samples=args.reference_samples, load=(load_before, os.getloadavg()))
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "failures_audit.md").write_text(text)
        (args.out / "failures_audit.json").write_text(json.dumps(found, indent=2))
        print(text)
        return 0
    rows: list[Row] = []
    speedups: list[str] = []
    for scene in scenes:
        rows += measure(
            scene, methods, args.cache, samples=args.reference_samples, second=not args.no_second_reference, say=say
        )
        if args.chart:
            speedups += chart(scene, args.charts or args.out, samples=args.reference_samples, say=say)
    usage = speed_accuracy.machine_usage(snapshot, speed_accuracy._cpu_snapshot())
    text = markdown(rows, methods, samples=args.reference_samples, load=(load_before, os.getloadavg()), usage=usage)
    if speedups:
        text += (
            "\nSpeed-up of the default settings at equal error (tools/speed_accuracy.py sweeps; *bake* timing: "
            "frames in flight, one baker per thread, as warp-ao bake runs an animation; *frame*: one frame at a time, "
            "each launch shared across the threads):\n\n"
        )
        text += "\n".join(f"- {line}" for line in speedups) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "failures.md").write_text(text)
    (args.out / "failures.json").write_text(
        json.dumps(
            [
                dataclasses.asdict(r) | {"meets_target": r.meets_target, "temporal_below_noise": r.temporal_below_noise}
                for r in rows
            ],
            indent=2,
        )
    )
    print(text)
    print(f"wrote {args.out / 'failures.md'}, {args.out / 'failures.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

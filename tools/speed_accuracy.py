"""Speed against accuracy: warm seconds per frame and error against a high-sample reference, for every method.

For a scene and a few frames, computes a reference with Warp ray tracing at ``--reference-samples`` rays per
vertex (fixed seed), then sweeps

* the disk method (any :class:`warp_ao.occlusion.DiskSettings`; by default the grid of :func:`disk_grid`):

  - ``visibility="microbuffer"`` over resolutions 8, 16, 24 x ``max_solid_angle`` 0.05, 0.1, 0.2, inf at
    refine 3; near fields 0, 3, 6 disk radii at resolution 24 and ``max_solid_angle`` 0.05; brute force
    (refine and ``max_solid_angle`` inf);
  - ``visibility="sum"`` (Bunnell's summed shadow terms) over 1 and 2 passes x refine 2 and 3 x both shadow
    terms, with ``max_solid_angle`` inf (distance refinement only);
  - the default settings (``DiskSettings()``) always, added when the grid misses them;

* Warp ray tracing at 4, 8, ... 512 rays per vertex (another seed);
* Embree ray tracing (``warp_ao.embree``, the optional ``embreex`` package) at the same sample counts, when
  embreex is importable;

and measures for each configuration the warm seconds per frame of the per-frame compute (points, elements and
hierarchy refit, then the method: :meth:`warp_ao.frames.FrameBaker.frame` for the disk method and Warp rays; the same
steps with an :class:`warp_ao.embree.EmbreeTracer` on the same receivers for Embree), with every core, plus the mean
absolute error, P95, RMSE and maximum against the reference, pooled over the frames. Each configuration first runs
every frame once untimed (compiles kernels, builds trees; its results are the ones scored), then is timed
``--repeats`` times (3 for slow ones), by default the way ``warp-ao bake`` runs an animation: frames in flight, one
baker per thread, each batch every frame once per thread, the time the median batch's seconds per frame
(``--timing frame``: one frame at a time with each launch shared across the threads, each frame's time the median of
its repeats, the reported time the mean over frames). The speed-ups at equal error are re-timed both ways.

Writes ``speed_accuracy.csv`` (one column per disk setting, blank where the row's visibility ignores it),
``speed_accuracy.md`` (table sorted by time, Pareto-front rows marked) and ``speed_accuracy.png`` (error against
seconds per frame, needs matplotlib: ``pip install warp-ao[chart]``) to ``--out``, and prints the speed-up at equal
error: the time the ray tracers need (interpolated along their samples curves, log error against log time) to
reach the error of the default disk settings, over the disk's time.

    python tools/speed_accuracy.py SCENE.usd --frames 1,24,48 --out docs/figures/scene
    python tools/speed_accuracy.py --demo --out docs/figures/demo
    python tools/speed_accuracy.py --demo --visibilities microbuffer --resolutions 24 --near-fields "" --out DIR
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from warp_ao.occlusion import DiskSettings

FAMILIES = ("disk", "warp", "embree")
"""Method families: the disk method, Warp ray tracing, Embree ray tracing."""

FAMILY_NAMES = {"disk": "disk", "warp": "Warp rays", "embree": "Embree rays"}

VISIBILITY_NAMES = {"microbuffer": "disk microbuffer", "sum": "disk sum"}
"""Method column of the disk rows, per :attr:`DiskSettings.visibility`."""

DEFAULT_VISIBILITIES = ("microbuffer", "sum")
DEFAULT_RESOLUTIONS = (8, 16, 24)
DEFAULT_MAX_SOLID_ANGLES = (0.05, 0.1, 0.2, math.inf)
DEFAULT_MICROBUFFER_REFINE = 3.0
DEFAULT_NEAR_FIELDS = (0.0, 2.0, 4.0, 6.0)
DEFAULT_SUM_PASSES = (1, 2)
DEFAULT_SUM_REFINES = (2.0, 3.0)
DEFAULT_SHADOW_TERMS = ("form-factor", "listing-14-1")
DEFAULT_SAMPLES = (4, 8, 16, 32, 64, 128, 256, 512)
REFERENCE_SEED = 20240601
SLOW_SECONDS = 0.25
"""Configurations slower than this per frame (warm-up) are timed with at most 3 repeats."""
SWEEP_SEED = 7

SETTING_FIELDS = (
    "visibility",
    "resolution",
    "passes",
    "shadow_term",
    "refine",
    "max_solid_angle",
    "near_field",
    "near_field_other",
    "emitter_side",
    "leaf_size",
    "branching",
    "buried",
    "combine",
    "elevation_step",
)
"""Every :class:`DiskSettings` field, in the order of the CSV columns."""

IGNORED_FIELDS = {
    "microbuffer": ("passes", "shadow_term", "combine"),
    "sum": ("resolution", "elevation_step", "near_field_other"),
}
"""Settings a visibility mode does not read: blank in the CSV, left out of labels, not told apart when deduplicating."""


@dataclass
class Row:
    """One configuration's speed and error.

    Attributes:
        family: One of :data:`FAMILIES`.
        label: Human-readable settings (:func:`disk_label` for disk rows).
        seconds: Warm seconds per frame (mean over frames of the median over repeats).
        mean_abs: Mean absolute error against the reference, pooled over frames and vertices.
        p95: 95th percentile of the absolute error.
        rmse: Root mean square error.
        max: Largest absolute error.
        bias: Mean of result minus reference.
        settings: The disk settings (disk rows); None for ray rows.
        samples: Rays per vertex (ray rows).
        default: The default disk settings (``DiskSettings()``).
        pareto: On the Pareto front of all rows (no other row is both faster and more accurate).
    """

    family: str
    label: str
    seconds: float
    mean_abs: float
    p95: float
    rmse: float = math.nan
    max: float = math.nan
    bias: float = math.nan
    settings: DiskSettings | None = None
    samples: int | None = None
    default: bool = False
    pareto: bool = False

    def setting(self, name: str):
        """The disk setting ``name`` (a :data:`SETTING_FIELDS` entry), or None for ray rows and for settings the
        row's visibility mode ignores (see :data:`IGNORED_FIELDS`)."""
        if self.settings is None or name in IGNORED_FIELDS.get(self.settings.visibility, ()):
            return None
        return getattr(self.settings, name)

    @property
    def visibility(self) -> str | None:
        """``"microbuffer"`` or ``"sum"`` for disk rows, None for ray rows."""
        return self.setting("visibility")

    @property
    def method(self) -> str:
        """The table's method column: ``"disk microbuffer"``, ``"disk sum"``, ``"Warp rays"``, ``"Embree rays"``."""
        if self.settings is not None:
            return VISIBILITY_NAMES.get(self.settings.visibility, f"disk {self.settings.visibility}")
        return FAMILY_NAMES[self.family]


@dataclass
class Sweep:
    """What :func:`sweep` measured, with what it needs to describe it."""

    rows: list[Row]
    scene_name: str
    frames: list[float]
    receiver_count: int
    triangle_count: int
    reference_samples: int
    reference_seed: int
    seed: int
    workers: int
    repeats: int
    reference_noise: float
    """Expected mean absolute error of the reference itself, upper bound ``mean sqrt(2/pi a(1-a)/N)``."""
    load_before: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    load_after: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    throughput: list[dict] = field(default_factory=list)
    equal_error: list[EqualError] = field(default_factory=list)
    """Speed-ups of the default disk settings at equal error, from the interleaved re-timing with ``timing``."""
    equal_error_by_timing: dict[str, list[EqualError]] = field(default_factory=dict)
    """The same for each of :data:`TIMINGS` re-timed (one with a single thread, where both are the same)."""
    timing: str = "frame"
    """How the rows were timed (a key of :data:`TIMINGS`)."""
    retime_rounds: int = 0
    machine: dict = field(default_factory=dict)
    """How busy the machine was during the sweep (see :func:`machine_usage`); empty where unknown."""
    thread_scaling: dict = field(default_factory=dict)
    """``{"before": ..., "after": ...}``: :func:`warp_ao.kernels.calibration.thread_scaling` with ``workers``
    threads around the sweep; empty with one thread or when not measured."""


METRICS = {"mean_abs": "mean error", "p95": "P95 error"}
"""Error metrics the speed-up at equal error is computed for."""


@dataclass
class EqualError:
    """The time a family needs to reach the disk method's error, and the speed-up of the disk method.

    Attributes:
        family: The ray-tracing family compared.
        metric: ``"mean_abs"`` or ``"p95"`` (see :data:`METRICS`).
        error: The disk configuration's error in that metric.
        disk_seconds: The disk configuration's seconds per frame.
        seconds: The family's interpolated seconds per frame at ``error``; when ``status`` is ``"beyond"`` the time
            of its most accurate configuration (a lower bound), when ``"above"`` its cheapest (an upper bound).
        speedup: ``seconds / disk_seconds``: a lower bound when ``"beyond"``, an upper bound when ``"above"``.
        status: ``"interpolated"``; ``"beyond"`` (the disk is more accurate than every configuration of the
            family); ``"above"`` (every configuration of the family is more accurate than the disk).
        rows: The family's rows the result was read from (the bracketing pair, or the end point).
    """

    family: str
    metric: str
    error: float
    disk_seconds: float
    seconds: float
    speedup: float
    status: str
    rows: tuple = ()

    def line(self) -> str:
        """One sentence for the console and the report."""
        name = FAMILY_NAMES.get(self.family, self.family)
        what = f"the disk's {METRICS[self.metric]} {self.error:.4f}"
        used = " and ".join(r.label for r in self.rows)
        if self.status == "interpolated":
            return (
                f"{name} reach {what} in {self.seconds:.4f} s per frame (between {used}): the disk "
                f"({self.disk_seconds:.4f} s) is {self.speedup:.2f}x as fast at equal {METRICS[self.metric]}"
            )
        if self.status == "beyond":
            return (
                f"{name} do not reach {what} within the sweep; at their most accurate ({used}, {self.seconds:.4f} s "
                f"per frame) the disk ({self.disk_seconds:.4f} s) is already {self.speedup:.2f}x as fast: at least "
                f"that at equal {METRICS[self.metric]}"
            )
        return (
            f"{name} beat {what} even at their cheapest ({used}, {self.seconds:.4f} s per frame): the disk "
            f"({self.disk_seconds:.4f} s) is at most {self.speedup:.2f}x as fast at equal {METRICS[self.metric]}"
        )


# --- Pure helpers (tested on hand-made numbers) -------------------------------------------------------------


def pareto_front(rows: Sequence[Row]) -> list[Row]:
    """Rows that no other row beats on both time and mean error (ties broken by the other key), sorted by time.

    A row is on the front when every faster-or-equal row has a larger error, and it is not an exact duplicate
    of an earlier row in both keys.
    """
    ordered = sorted(rows, key=lambda r: (r.seconds, r.mean_abs))
    front = []
    best = math.inf
    for row in ordered:
        if row.mean_abs < best:
            front.append(row)
            best = row.mean_abs
    return front


def mark_pareto(rows: Sequence[Row]) -> None:
    """Set ``pareto`` on every row (in place)."""
    front = {id(r) for r in pareto_front(rows)}
    for row in rows:
        row.pareto = id(row) in front


def time_at_error(seconds: Sequence[float], errors: Sequence[float], target: float) -> tuple[float, str]:
    """Seconds at which a cost/error curve reaches ``target`` error, interpolating log error against log time.

    The curve's points are taken in order of increasing time (a ray tracer's samples), and the first segment
    whose error falls from at least ``target`` to at most ``target`` is interpolated (ray-tracing error falls as
    a power of the rays, so it is a straight line in log-log).

    Returns:
        ``(seconds, status)``: ``status`` is ``"interpolated"``, ``"beyond"`` (the target is below every error:
        the time of the most accurate point is returned) or ``"above"`` (the target is above every error: the
        time of the cheapest point).
    """
    seconds_at, status, _ = _time_at_error(seconds, errors, target)
    return seconds_at, status


def _time_at_error(seconds, errors, target) -> tuple[float, str, list[int]]:
    """:func:`time_at_error`, plus the indices of the points used."""
    if len(seconds) != len(errors) or not seconds:
        raise ValueError("time_at_error needs as many errors as times, at least one")
    order = sorted(range(len(seconds)), key=lambda i: seconds[i])
    t = [float(seconds[i]) for i in order]
    e = [float(errors[i]) for i in order]
    if target >= e[0]:
        return t[0], ("interpolated" if target == e[0] else "above"), [order[0]]
    for i in range(len(t) - 1):
        if e[i] >= target >= e[i + 1]:
            if e[i] == e[i + 1]:
                return t[i], "interpolated", [order[i]]
            f = (math.log(e[i]) - math.log(target)) / (math.log(e[i]) - math.log(e[i + 1]))
            at = math.exp(math.log(t[i]) + f * (math.log(t[i + 1]) - math.log(t[i])))
            return at, "interpolated", [order[i], order[i + 1]]
    best = min(range(len(e)), key=lambda i: e[i])
    return t[best], "beyond", [order[best]]


def speedup_at_equal_error(disk: Row, curve: Sequence[Row], metric: str = "mean_abs") -> EqualError:
    """Speed-up of a disk configuration over a ray-tracing family at the disk's error.

    Args:
        disk: The disk configuration (usually the default settings).
        curve: The family's rows (one per sample count).
        metric: ``"mean_abs"`` or ``"p95"``.
    """
    target = getattr(disk, metric)
    seconds, status, used = _time_at_error([r.seconds for r in curve], [getattr(r, metric) for r in curve], target)
    return EqualError(
        family=curve[0].family,
        metric=metric,
        error=target,
        disk_seconds=disk.seconds,
        seconds=seconds,
        speedup=seconds / disk.seconds,
        status=status,
        rows=tuple(curve[i] for i in used),
    )


def parse_list(text: str, kind: Callable = float) -> list:
    """``"1,2,inf"`` -> ``[1.0, 2.0, inf]`` (``kind`` converts each item); ``""`` -> ``[]``."""
    return [kind(item) for item in text.split(",") if item.strip()]


def _number(value: float) -> str:
    return "inf" if math.isinf(value) else f"{value:g}"


def canonical(settings: DiskSettings) -> DiskSettings:
    """``settings`` with the fields its visibility mode ignores set to their defaults: equal when they compute alike."""
    from warp_ao.occlusion import DiskSettings

    base = DiskSettings()
    return replace(settings, **{name: getattr(base, name) for name in IGNORED_FIELDS.get(settings.visibility, ())})


def is_default(settings: DiskSettings) -> bool:
    """Whether ``settings`` compute what ``DiskSettings()`` computes."""
    from warp_ao.occlusion import DiskSettings

    return canonical(settings) == canonical(DiskSettings())


def disk_label(settings: DiskSettings) -> str:
    """Short settings text, e.g. ``"microbuffer 16, refine 3, msa 0.05, near 3, other 7"``, ``"sum, 2 passes,
    form-factor, refine 2"``.

    The microbuffer always names its resolution, ``max_solid_angle`` (msa, steradians) and near fields (disk radii,
    "other" for other parts than the receiver's);
    the sum names ``max_solid_angle`` only when finite and the near field only when not the default. Refine ``inf``
    is "brute force" (every element, so msa no longer matters). Other fields are named where not the default.
    """
    from warp_ao.occlusion import DiskSettings

    base = DiskSettings()
    if settings.visibility == "microbuffer":
        parts = [f"microbuffer {settings.resolution}"]
    else:
        parts = [settings.visibility, f"{settings.passes} pass{'es' if settings.passes > 1 else ''}"]
        parts.append(settings.shadow_term)
    if math.isinf(settings.refine):
        parts.append("brute force")
    else:
        parts.append(f"refine {settings.refine:g}")
        if settings.visibility == "microbuffer" or not math.isinf(settings.max_solid_angle):
            parts.append(f"msa {_number(settings.max_solid_angle)}")
    if settings.visibility == "microbuffer" or settings.near_field != base.near_field:
        parts.append(f"near {settings.near_field:g}")
    if settings.visibility == "microbuffer":
        parts.append(f"other {max(settings.near_field, settings.near_field_other):g}")
    ignored = IGNORED_FIELDS.get(settings.visibility, ())
    for name in ("emitter_side", "leaf_size", "branching", "buried", "combine", "elevation_step"):
        value = getattr(settings, name)
        if name not in ignored and value != getattr(base, name):
            parts.append(f"{name.replace('_', ' ')} {value}")
    return ", ".join(parts)


def disk_grid(
    *,
    visibilities: Sequence[str] = DEFAULT_VISIBILITIES,
    resolutions: Sequence[int] = DEFAULT_RESOLUTIONS,
    max_solid_angles: Sequence[float] = DEFAULT_MAX_SOLID_ANGLES,
    microbuffer_refine: float = DEFAULT_MICROBUFFER_REFINE,
    near_fields: Sequence[float] = DEFAULT_NEAR_FIELDS,
    brute_force: bool = True,
    sum_passes: Sequence[int] = DEFAULT_SUM_PASSES,
    sum_refines: Sequence[float] = DEFAULT_SUM_REFINES,
    shadow_terms: Sequence[str] = DEFAULT_SHADOW_TERMS,
    sum_max_solid_angle: float = math.inf,
    include_default: bool = True,
) -> list[DiskSettings]:
    """The disk settings the sweep measures by default, validated and without duplicates (in order).

    Every setting not named here keeps its ``DiskSettings()`` default.

    Args:
        visibilities: Modes to sweep, of ``"microbuffer"`` and ``"sum"``.
        resolutions: Microbuffer cells per side; crossed with ``max_solid_angles`` at ``microbuffer_refine``.
        max_solid_angles: Microbuffer ``max_solid_angle`` values (steradians; ``math.inf`` turns it off).
        microbuffer_refine: The microbuffer grid's refine threshold (bounding radii).
        near_fields: Microbuffer near fields (disk radii) at the default resolution and ``max_solid_angle``.
        brute_force: Also the microbuffer with refine and ``max_solid_angle`` inf (every element).
        sum_passes: Passes of the sum; crossed with ``sum_refines`` and ``shadow_terms``.
        sum_refines: Refine thresholds of the sum (``math.inf`` is brute force).
        shadow_terms: Shadow terms of the sum.
        sum_max_solid_angle: ``max_solid_angle`` of every sum row (``math.inf``: distance refinement only, as
            before the criterion existed).
        include_default: Append ``DiskSettings()`` when the grid misses it (the speed-ups need it).

    Raises:
        warp_ao.scene.InputError: A setting out of range.
    """
    from warp_ao.occlusion import DiskSettings

    base = DiskSettings()
    grid = []
    if "microbuffer" in visibilities:
        mb = base.updated(visibility="microbuffer")
        grid += [
            mb.updated(resolution=r, max_solid_angle=m, refine=microbuffer_refine)
            for r in resolutions
            for m in max_solid_angles
        ]
        grid += [mb.updated(refine=microbuffer_refine, near_field=n) for n in near_fields]
        if brute_force:
            grid.append(mb.updated(refine=math.inf, max_solid_angle=math.inf))
    if "sum" in visibilities:
        grid += [
            base.updated(visibility="sum", passes=n, shadow_term=term, refine=r, max_solid_angle=sum_max_solid_angle)
            for term in shadow_terms
            for n in sum_passes
            for r in sum_refines
        ]
    unknown = [v for v in visibilities if v not in DEFAULT_VISIBILITIES]
    if unknown:
        base.updated(visibility=unknown[0])  # raises the library's message
    if include_default:
        grid.append(base)
    return unique_settings(grid)


def default_variants(
    *,
    passes: Sequence[int] | None = None,
    refines: Sequence[float] | None = None,
    shadow_terms: Sequence[str] | None = None,
) -> list[DiskSettings]:
    """The grid of ``DiskSettings()`` with ``passes``, ``refine`` and ``shadow_term`` replaced (None keeps the
    default's value), validated; what :func:`sweep` measures when given those lists and no ``disk``."""
    from warp_ao.occlusion import DiskSettings

    base = DiskSettings()
    return [
        base.updated(passes=n, refine=r, shadow_term=term)
        for term in shadow_terms or (base.shadow_term,)
        for r in refines or (base.refine,)
        for n in passes or (base.passes,)
    ]


def unique_settings(settings: Sequence[DiskSettings]) -> list[DiskSettings]:
    """``settings`` without those that compute like an earlier one (see :func:`canonical`), in order."""
    seen, out = set(), []
    for s in settings:
        key = canonical(s)
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out


# --- Measuring ----------------------------------------------------------------------------------------------


def _workers(workers: int | None) -> int:
    return workers or len(os.sched_getaffinity(0))


def _cpu_snapshot() -> tuple[float, float, float, float] | None:
    """``(wall, this process's CPU seconds, whole machine's busy CPU seconds, steal seconds)``; None off Linux."""
    try:
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        tick = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, AttributeError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq = values[:7]
    steal = values[7] if len(values) > 7 else 0
    own = os.times()
    return time.perf_counter(), own.user + own.system, (user + nice + system + irq + softirq) / tick, steal / tick


def machine_usage(before, after) -> dict:
    """What else ran while this process measured, from two :func:`_cpu_snapshot` calls.

    Returns:
        ``wall_s``, ``own_cpu_s`` (this process), ``other_cpu_s`` (every other process, busy CPU time of the whole
        machine minus ours), ``other_share`` (``other_cpu_s`` over wall time times cores) and ``steal_s`` (time the
        hypervisor gave to other guests); empty when unknown.
    """
    if before is None or after is None:
        return {}
    wall = after[0] - before[0]
    own = after[1] - before[1]
    other = max(0.0, (after[2] - before[2]) - own)
    cores = os.cpu_count() or 1
    return {
        "wall_s": wall,
        "own_cpu_s": own,
        "other_cpu_s": other,
        "other_share": other / (wall * cores) if wall > 0 else math.nan,
        "steal_s": after[3] - before[3],
    }


def _timed(runner: _Runner, poses: Sequence, repeats: int) -> tuple[float, list[np.ndarray], int]:
    """Warm seconds per frame of ``runner`` (see :class:`_Runner`), its results (from the untimed warm-up run), and
    the repeats.

    The runner is timed ``repeats`` times, or 3 times for configurations slower than :data:`SLOW_SECONDS` per frame
    (their median is steady and they dominate the tool's run time).
    """
    started = time.perf_counter()
    results = runner.warm_up(poses)  # kernels compiled, trees built
    if (time.perf_counter() - started) / len(poses) > SLOW_SECONDS:
        repeats = min(repeats, 3)
    return runner.seconds_per_frame(poses, repeats), results, repeats


def _baker_compute(baker) -> Callable:
    def compute(pose) -> np.ndarray:
        return np.concatenate([accessibility for _, accessibility, _ in baker.frame(pose)])

    return compute


def _embree_compute(baker, samples: int, seed: int, workers: int) -> Callable:
    """The per-frame steps of ``FrameBaker.frame`` with ``method="raytrace"``, tracing with Embree."""
    from warp_ao.embree import EmbreeTracer

    state = {"tracer": None}

    def compute(pose) -> np.ndarray:
        points = baker.geometry.update(pose)
        baker.geometry.check_finite()
        baker.disk.update(points)
        host_points = points.numpy()
        if state["tracer"] is None:
            state["tracer"] = EmbreeTracer(host_points, baker.geometry.triangles)
        else:
            state["tracer"].update(host_points)
        position, normal, _ = baker.disk.elements()
        receivers = baker.disk.receivers
        accessibility, _ = state["tracer"].accessibility(
            position[receivers], normal[receivers], samples=samples, seed=seed, workers=workers
        )
        return accessibility

    return compute


def _score(family: str, label: str, seconds: float, results: list[np.ndarray], reference: list[np.ndarray], **kw):
    from warp_ao.compare import error_stats

    stats = error_stats(np.concatenate(results), np.concatenate(reference))
    return Row(
        family=family,
        label=label,
        seconds=seconds,
        mean_abs=stats.mean_abs,
        p95=stats.p95,
        rmse=stats.rmse,
        max=stats.max,
        bias=stats.bias,
        **kw,
    )


TIMINGS = {
    "bake": "frames in flight, one baker per thread, as warp-ao bake runs an animation",
    "frame": "one frame at a time, each launch shared out across the threads",
}
"""How :func:`sweep` times a configuration with several threads. ``warp-ao bake`` runs an animation of at least two
frames per thread as ``"bake"`` does (:func:`warp_ao.bake.bake`'s threads): each thread bakes whole frames with a baker
of its own, so its serial steps (skinning, elements, refit, Python) overlap the other threads' work. ``"frame"`` is
the latency of one frame, as the API's :meth:`~warp_ao.frames.FrameBaker.frame` and the preview see it."""


def _timing_used(timing: str, workers: int) -> str:
    """``timing`` checked against :data:`TIMINGS`; with one thread both ways are the same, and called ``"frame"``."""
    if timing not in TIMINGS:
        raise ValueError(f"timing must be one of {', '.join(TIMINGS)}, not {timing!r}")
    return timing if workers > 1 else "frame"


class _Runner:
    """One configuration's per-frame compute (points, elements and refit, then the method), timed per :data:`TIMINGS`.

    ``"bake"`` with several threads holds one single-threaded computation per thread and times batches in which
    every thread takes frames as it frees up, each pose once per thread; ``"frame"`` holds one computation whose
    launches use every thread and times each pose in turn. Results are bitwise the same either way (the baker's
    values do not depend on its thread count).
    """

    def __init__(self, scene, row: Row, seed: int, workers: int, timing: str = "bake", grouping_pose=None):
        bake = _timing_used(timing, workers) == "bake"
        threads = workers if bake else 1
        each = 1 if bake else workers
        self.bakers: list = []
        self.computes: list[Callable] = []
        try:
            for _ in range(threads):
                compute, baker = _make_compute(scene, row, seed, each, grouping_pose)
                self.bakers.append(baker)
                self.computes.append(compute)
        except BaseException:
            self.close()
            raise
        self._pool = None
        if threads > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(threads)

    def warm_up(self, poses: Sequence) -> list[np.ndarray]:
        """Every pose once on every computation (untimed); the first computation's results."""
        results = [self.computes[0](pose) for pose in poses]
        for compute in self.computes[1:]:
            for pose in poses:
                compute(pose)
        return results

    def _batch(self, poses: Sequence) -> float:
        """Wall seconds per frame of every pose once per thread, frames in flight."""
        import queue

        frames: queue.SimpleQueue = queue.SimpleQueue()
        for pose in list(poses) * len(self.computes):
            frames.put(pose)

        def work(compute: Callable) -> None:
            # The pool has a thread per computation, so each runs on one thread, taking frames as it frees up.
            while True:
                try:
                    pose = frames.get_nowait()
                except queue.Empty:
                    return
                compute(pose)

        start = time.perf_counter()
        jobs = [self._pool.submit(work, compute) for compute in self.computes]
        for job in jobs:
            job.result()
        return (time.perf_counter() - start) / (len(poses) * len(self.computes))

    def seconds_per_frame(self, poses: Sequence, repeats: int) -> float:
        """``"bake"``: median over ``repeats`` batches of their seconds per frame. ``"frame"``: the mean over poses of
        each pose's median over ``repeats`` runs."""
        if self._pool is not None:
            return float(statistics.median(self._batch(poses) for _ in range(repeats)))
        return float(np.mean([self.frame_seconds(pose, repeats) for pose in poses]))

    def frame_seconds(self, pose, repeats: int) -> float:
        """Median over ``repeats`` runs of one pose (``"frame"`` timing)."""
        runs = []
        for _ in range(repeats):
            start = time.perf_counter()
            self.computes[0](pose)
            runs.append(time.perf_counter() - start)
        return float(statistics.median(runs))

    def close(self) -> None:
        if getattr(self, "_pool", None) is not None:
            self._pool.shutdown()
        for baker in self.bakers:
            baker.close()


def _make_compute(scene, row: Row, seed: int, workers: int, grouping_pose=None) -> tuple[Callable, object]:
    """``(compute, baker)`` for the configuration of ``row``, grouped by ``grouping_pose`` as a bake groups (the
    stage's first frame); close the baker when done."""
    from warp_ao.frames import FrameBaker

    if row.family == "disk":
        baker = FrameBaker(scene, method="disk", settings=row.settings, workers=workers, grouping_pose=grouping_pose)
        return _baker_compute(baker), baker
    if row.family == "warp":
        baker = FrameBaker(
            scene, method="raytrace", samples=row.samples, seed=seed, workers=workers, grouping_pose=grouping_pose
        )
        return _baker_compute(baker), baker
    baker = FrameBaker(scene, method="disk", workers=workers, grouping_pose=grouping_pose)
    return _embree_compute(baker, row.samples, seed, workers), baker


def _interleaved_seconds(runners: dict, poses: Sequence, rounds: int) -> dict:
    """Warm seconds per frame of several runners timed in turn, round after round (drift hits all alike).

    Returns:
        Per key: the median over rounds of the runner's seconds per frame (one batch, or each pose once, a round).
    """
    for runner in runners.values():
        runner.warm_up(poses)
    runs = {key: [] for key in runners}
    for _ in range(rounds):
        for key, runner in runners.items():
            runs[key].append(runner.seconds_per_frame(poses, 1))
    return {key: float(statistics.median(r)) for key, r in runs.items()}


def equal_error(rows: Sequence[Row]) -> list[EqualError]:
    """Speed-ups of the default disk row over each ray-tracing family in ``rows``, for every metric."""
    default = [r for r in rows if r.default]
    if not default:
        return []
    out = []
    for family in FAMILIES[1:]:
        curve = sorted((r for r in rows if r.family == family), key=lambda r: r.samples)
        if curve:
            out.extend(speedup_at_equal_error(default[0], curve, metric) for metric in METRICS)
    return out


def frame_times(reader, spec: str | None) -> list[float]:
    """Time codes from a comma list of USD frame specs (``"1,24,48"``, ``"1:48x12"``); default start, middle, end."""
    if spec:
        times = []
        for part in spec.split(","):
            if part.strip():
                times.extend(reader.frames(part.strip()))
        return sorted(set(times))
    all_times = reader.frames()
    return sorted({all_times[0], all_times[len(all_times) // 2], all_times[-1]})


def sweep(
    scene_path: str | os.PathLike,
    frames: str | None = None,
    *,
    reference_samples: int = 1024,
    reference_seed: int = REFERENCE_SEED,
    seed: int = SWEEP_SEED,
    disk: Sequence[DiskSettings] | None = None,
    passes: Sequence[int] | None = None,
    refines: Sequence[float] | None = None,
    shadow_terms: Sequence[str] | None = None,
    samples: Sequence[int] = DEFAULT_SAMPLES,
    embree: bool | None = None,
    repeats: int = 5,
    workers: int | None = None,
    throughput_samples: int | None = 64,
    retime: bool = True,
    calibrate: bool = True,
    timing: str = "bake",
    progress: Callable[[str], None] | None = None,
) -> Sweep:
    """Measure every configuration on a scene (see the module docstring).

    Args:
        scene_path: Input USD file.
        frames: Comma list of frame specs; default the stage's first, middle and last frame.
        reference_samples: Rays per vertex of the Warp reference.
        reference_seed: Seed of the reference (the sweep's ray tracers use ``seed``).
        seed: Seed of the swept ray tracers (Warp and Embree draw the same rays for the same seed).
        disk: Disk settings to sweep; None for :func:`disk_grid`'s default grid. ``DiskSettings()`` is added
            when missing (the speed-ups need it), and settings that compute alike are measured once.
        passes: With ``refines`` and ``shadow_terms``, and ``disk`` None: sweep instead the grid of
            ``DiskSettings()`` with these fields replaced (each None keeps the default's value).
        refines: See ``passes`` (bounding radii; ``math.inf`` is brute force).
        shadow_terms: See ``passes``.
        samples: Rays per vertex for the ray-tracing families.
        embree: Sweep Embree too; None for whenever embreex is importable.
        repeats: Timed runs per frame and configuration (at most 3 for configurations slower than
            :data:`SLOW_SECONDS` per frame).
        workers: Threads; default every core.
        throughput_samples: Also measure tracing throughput (Mrays/s, rays only) of both tracers with 1 thread
            and with ``workers`` threads at this many rays per vertex on the first frame; None to skip.
        retime: Re-time the default disk configuration and the ray configurations its speed-ups at equal error
            are read from, interleaved, ``repeats`` rounds (the speed-ups then use those times), with each of
            :data:`TIMINGS` when there are several threads.
        calibrate: With more than one thread, time the host's reference kernels on one thread and on ``workers``
            before and after the sweep (:func:`warp_ao.kernels.calibration.thread_scaling`, about 2 s each): how
            much a second thread gives arithmetic-bound work such as the disk method's, against latency-bound work
            such as ray tracing, when the sweep ran.
        timing: How the rows are timed with several threads, one of :data:`TIMINGS` (with one thread both are
            the same).
        progress: Called with a line after each configuration.

    Returns:
        A :class:`Sweep` whose rows have ``pareto`` and ``default`` set.
    """
    from warp_ao.embree import embree_available
    from warp_ao.frames import FrameBaker
    from warp_ao.occlusion import DiskSettings
    from warp_ao.usd.reader import StageReader

    say = progress or (lambda line: None)
    if disk is None and (passes, refines, shadow_terms) != (None, None, None):
        disk = default_variants(passes=passes, refines=refines, shadow_terms=shadow_terms)
    settings = disk_grid() if disk is None else unique_settings([*disk, DiskSettings()])
    workers = _workers(workers)
    if embree is None:
        embree = embree_available()
    timing = _timing_used(timing, workers)
    calibrated = calibrate and workers > 1
    if calibrated:
        from warp_ao.kernels.calibration import thread_scaling

        scaling_before = thread_scaling(workers, target_seconds=0.15, rounds=2)
    load_before = os.getloadavg()
    snapshot = _cpu_snapshot()
    reader = StageReader(scene_path)
    scene = reader.scene
    times = frame_times(reader, frames)
    poses = [reader.pose(t) for t in times]  # read once: USD reading is not part of the per-frame compute
    # Grouped as a bake groups, by the stage's first frame: rest points stack the skinned copies of one character.
    grouping = reader.grouping_pose()

    reference_baker = FrameBaker(
        scene,
        method="raytrace",
        samples=reference_samples,
        seed=reference_seed,
        workers=workers,
        grouping_pose=grouping,
    )
    started = time.perf_counter()
    reference = [_baker_compute(reference_baker)(pose) for pose in poses]
    reference_baker.close()
    say(f"reference: {reference_samples} rays per vertex, {len(times)} frames in {time.perf_counter() - started:.1f} s")
    pooled = np.concatenate(reference).astype(np.float64)
    reference_noise = float(np.mean(np.sqrt(2.0 / math.pi * pooled * (1.0 - pooled) / reference_samples)))

    rows: list[Row] = []
    configs = [
        Row("disk", disk_label(s), math.nan, math.nan, math.nan, settings=s, default=is_default(s)) for s in settings
    ]
    for family in ["warp"] + (["embree"] if embree else []):
        configs += [Row(family, f"{n} rays", math.nan, math.nan, math.nan, samples=n) for n in samples]
    for config in configs:
        runner = _Runner(scene, config, seed, workers, timing, grouping)
        try:
            seconds, results, _ = _timed(runner, poses, repeats)
        finally:
            runner.close()
        kw = {k: getattr(config, k) for k in ("settings", "samples", "default")}
        row = _score(config.family, config.label, seconds, results, reference, **kw)
        rows.append(row)
        say(f"{row.method} {row.label}: {row.seconds:.4f} s/frame, mean abs {row.mean_abs:.4f}")

    mark_pareto(rows)

    # The headline numbers compare a few configurations only: re-time those in turn, so that drifts of a shared
    # machine over the sweep do not land on one of them; with several threads both ways (TIMINGS), the sweep's own
    # first.
    speedups = equal_error(rows)
    by_timing: dict[str, list[EqualError]] = {}
    rounds = repeats if retime else 0
    if speedups and rounds:
        needed = {id(s.rows[i]): s.rows[i] for s in speedups for i in range(len(s.rows))}
        disk_row = next(r for r in rows if r.default)
        needed[id(disk_row)] = disk_row
        timings = [timing, *(t for t in TIMINGS if t != timing)] if workers > 1 else [timing]
        for how in timings:
            runners = {}
            try:
                for key, row in needed.items():
                    runners[key] = _Runner(scene, row, seed, workers, how, grouping)
                seconds = _interleaved_seconds(runners, poses, rounds)
            finally:
                for runner in runners.values():
                    runner.close()
            retimed = [replace(r, seconds=seconds[id(r)]) if id(r) in needed else r for r in rows]
            by_timing[how] = equal_error(retimed)
            for s in by_timing[how]:
                say(f"{how} timing: {s.line()}")
        speedups = by_timing[timings[0]]

    baker = FrameBaker(scene, method="disk", workers=workers, grouping_pose=grouping)
    receiver_count = len(baker.disk.receivers)
    triangle_count = len(baker.geometry.triangles)
    throughput = []
    if throughput_samples:
        throughput = measure_throughput(baker, poses[0], throughput_samples, workers, embree=embree)
    baker.close()
    machine = machine_usage(snapshot, _cpu_snapshot())
    load_after = os.getloadavg()
    scaling = {}
    if calibrated:
        scaling = {"before": scaling_before, "after": thread_scaling(workers, target_seconds=0.15, rounds=2)}
    return Sweep(
        rows=rows,
        scene_name=Path(scene_path).name,
        frames=list(times),
        receiver_count=receiver_count,
        triangle_count=triangle_count,
        reference_samples=reference_samples,
        reference_seed=reference_seed,
        seed=seed,
        workers=workers,
        repeats=repeats,
        reference_noise=reference_noise,
        load_before=load_before,
        load_after=load_after,
        throughput=throughput,
        equal_error=speedups,
        equal_error_by_timing=by_timing,
        timing=timing,
        retime_rounds=rounds,
        machine=machine,
        thread_scaling=scaling,
    )


def measure_throughput(baker, pose, samples: int, workers: int, *, embree: bool, repeats: int = 3) -> list[dict]:
    """Rays per second of the tracers alone (tree already built) on one frame's receivers, 1 and ``workers`` threads.

    Returns:
        One dict per (tracer, threads): ``tracer``, ``threads``, ``rays``, ``seconds`` (median), ``mrays_per_s``.
    """
    from warp_ao.raytrace import RayTracer

    points = baker.geometry.update(pose)
    baker.disk.update(points)
    host_points = points.numpy()
    position, normal, _ = baker.disk.elements()
    receivers = baker.disk.receivers
    position, normal = position[receivers], normal[receivers]
    tracers = {"warp": RayTracer(host_points, baker.geometry.triangles)}
    if embree:
        from warp_ao.embree import EmbreeTracer

        tracers["embree"] = EmbreeTracer(host_points, baker.geometry.triangles)
    out = []
    for name, tracer in tracers.items():
        for threads in sorted({1, workers}):
            tracer.accessibility(position, normal, samples=samples, seed=SWEEP_SEED, workers=threads)
            runs = []
            for _ in range(repeats):
                start = time.perf_counter()
                tracer.accessibility(position, normal, samples=samples, seed=SWEEP_SEED, workers=threads)
                runs.append(time.perf_counter() - start)
            seconds = statistics.median(runs)
            rays = len(position) * samples
            out.append(
                {
                    "tracer": name,
                    "threads": threads,
                    "rays": rays,
                    "seconds": seconds,
                    "mrays_per_s": rays / seconds / 1e6,
                }
            )
    return out


# --- Reporting ----------------------------------------------------------------------------------------------

CSV_FIELDS = [
    "family",
    "method",
    "label",
    *SETTING_FIELDS,
    "samples",
    "seconds_per_frame",
    "mean_abs",
    "p95",
    "rmse",
    "max",
    "bias",
    "default",
    "pareto",
]
"""Columns of ``speed_accuracy.csv``: a disk setting is blank for ray rows and where the row's visibility ignores it;
infinite thresholds are written ``inf``."""


def write_csv(rows: Sequence[Row], path: Path) -> Path:
    """One line per row, sorted by time (columns: :data:`CSV_FIELDS`)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        for row in sorted(rows, key=lambda r: r.seconds):
            settings = {k: row.setting(k) for k in SETTING_FIELDS}
            writer.writerow(
                {
                    "family": row.family,
                    "method": row.method,
                    "label": row.label,
                    **{k: "" if v is None else _number(v) if isinstance(v, float) else v for k, v in settings.items()},
                    "samples": "" if row.samples is None else row.samples,
                    "seconds_per_frame": row.seconds,
                    **{k: getattr(row, k) for k in ("mean_abs", "p95", "rmse", "max", "bias", "default", "pareto")},
                }
            )
    return path


def equal_error_lines(result: Sweep) -> list[EqualError]:
    """Speed-ups of the default disk settings: the re-timed ones when the sweep made them, else from the table."""
    return result.equal_error or equal_error(result.rows)


def equal_error_by_timing(result: Sweep) -> dict[str, list[EqualError]]:
    """:func:`equal_error_lines` for each timing the sweep re-timed, else under the rows' own timing."""
    return result.equal_error_by_timing or {result.timing: equal_error_lines(result)}


def _machine_sentence(machine: dict) -> str:
    if not machine:
        return ""
    return (
        f" Other processes used {machine['other_cpu_s']:.1f} CPU-seconds during the {machine['wall_s']:.0f} s sweep "
        f"({100 * machine['other_share']:.1f}% of the machine; this one {machine['own_cpu_s']:.0f} s); hypervisor "
        f"steal {machine['steal_s']:.1f} s."
    )


def _scaling_sentence(scaling: dict, workers: int) -> str:
    """The host calibration around the sweep, as a sentence (empty when not measured)."""
    if not scaling:
        return ""
    b, a = scaling["before"], scaling["after"]
    return (
        f" Host calibration (warp_ao.kernels.calibration) before / after the sweep: {workers} threads ran a "
        f"throughput-bound reference kernel {b['independent']['speedup']:.2f}x / {a['independent']['speedup']:.2f}x "
        f"and a latency-bound one {b['dependent']['speedup']:.2f}x / {a['dependent']['speedup']:.2f}x as fast as one "
        "thread (the disk method is arithmetic-bound, ray tracing nearer latency-bound: where the first figure is "
        "low, the second thread adds less to the disk method's times than to the ray tracers')."
    )


def _timing_sentence(result: Sweep) -> str:
    if result.timing == "bake":
        return (
            f"frames in flight as warp-ao bake runs them (one baker per thread, each pose once per thread per batch): "
            f"median of {result.repeats} batches (3 above {SLOW_SECONDS:g} s a frame)."
        )
    return f"median of {result.repeats} repeats (3 above {SLOW_SECONDS:g} s), mean over frames."


def markdown(result: Sweep) -> str:
    """The report: setup, the table sorted by time with the Pareto front marked, equal-error speed-ups."""
    frames = ", ".join(f"{t:g}" for t in result.frames)
    lb, la = result.load_before, result.load_after
    lines = [
        f"# Speed against accuracy: {result.scene_name}",
        "",
        f"{result.receiver_count:,} receivers (vertices), {result.triangle_count:,} triangles; frames {frames}. "
        f"Reference: Warp ray tracing, {result.reference_samples} rays per vertex, seed {result.reference_seed}; "
        f"swept ray tracers use seed {result.seed} (Warp and Embree draw the same rays). Time: warm seconds per "
        f"frame of points + elements + method with {result.workers} threads, "
        + _timing_sentence(result)
        + " Error: against the reference, pooled over frames. The reference's own noise adds "
        f"about {result.reference_noise:.4f} to a mean absolute error (bound mean sqrt(2/pi a(1-a)/N)). "
        f"Load average (1/5/15 min) before {lb[0]:.2f}/{lb[1]:.2f}/{lb[2]:.2f}, after "
        f"{la[0]:.2f}/{la[1]:.2f}/{la[2]:.2f} on {os.cpu_count()} cores."
        + _machine_sentence(result.machine)
        + _scaling_sentence(result.thread_scaling, result.workers),
        "",
        "Disk settings: *microbuffer N* rasterises occluders into N x N cells per receiver, *sum* adds Bunnell's "
        "shadow terms over passes; *refine* descends into groups closer than that many bounding radii (*brute "
        "force*: every element), *msa* (max_solid_angle) also into groups subtending more steradians, *near* "
        "shadows with exact triangles within that many disk radii (*other*: those of other parts than the "
        "receiver's). Unnamed settings are DiskSettings() defaults; "
        "the sum rows use msa inf unless named.",
        "",
        "| method | settings | s/frame | mean abs | P95 | RMSE | max | Pareto |",
        "|---|---|---:|---:|---:|---:|---:|:---:|",
    ]
    for row in sorted(result.rows, key=lambda r: r.seconds):
        label = row.label + (" (default)" if row.default else "")
        lines.append(
            f"| {row.method} | {label} | {row.seconds:.4f} | {row.mean_abs:.4f} | {row.p95:.4f} "
            f"| {row.rmse:.4f} | {row.max:.4f} | {'**yes**' if row.pareto else ''} |"
        )
    if result.equal_error_by_timing and result.retime_rounds:
        lines += [
            "",
            "Speed-up at equal error of the default disk settings (the disk and the ray configurations read re-timed "
            f"in turn, {result.retime_rounds} rounds; the table keeps the sweep's times):",
        ]
        for how, speedups in result.equal_error_by_timing.items():
            lines += ["", f"*{how}* timing ({TIMINGS[how]}):", ""]
            lines += [f"- {s.line()}" for s in speedups]
    elif equal_error_lines(result):
        lines += ["", "Speed-up at equal error of the default disk settings (times from the table):", ""]
        lines += [f"- {s.line()}" for s in equal_error_lines(result)]
    if result.throughput:
        lines += [
            "",
            "Tracing throughput (rays only, tree already built, first frame's receivers):",
            "",
            "| tracer | threads | rays | seconds | Mrays/s |",
            "|---|---:|---:|---:|---:|",
        ]
        for t in result.throughput:
            lines.append(
                f"| {FAMILY_NAMES[t['tracer']]} | {t['threads']} | {t['rays']:,} | {t['seconds']:.3f} "
                f"| {t['mrays_per_s']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def _minor_label(value: float, _position=None) -> str:
    """Label the 2s and 5s between decades of a log axis (plain numbers, no powers of ten)."""
    if not value > 0:
        return ""
    mantissa = value / 10 ** math.floor(math.log10(value) + 1e-9)
    return f"{value:g}" if round(mantissa, 6) in (2.0, 5.0) else ""


SUM_COLORS = {"form-factor": "tab:green", "listing-14-1": "tab:olive"}
SUM_MARKERS = {1: "v", 2: "^", 3: "<", 4: ">"}


def _disk_groups(rows: Sequence[Row]) -> list[tuple[str, dict, list[Row]]]:
    """Chart series of the disk rows: ``(legend label, scatter style, rows)``.

    Microbuffer rows are circles in shades of blue, one shade per resolution; sum rows are triangles in greens,
    one colour per shadow term and one marker per pass count.
    """
    from matplotlib import colormaps

    microbuffer = sorted({r.settings.resolution for r in rows if r.settings.visibility == "microbuffer"})
    blues = colormaps["Blues"]
    groups = []
    for i, resolution in enumerate(microbuffer):
        shade = 0.95 if len(microbuffer) == 1 else 0.45 + 0.5 * i / (len(microbuffer) - 1)
        group = [r for r in rows if r.settings.visibility == "microbuffer" and r.settings.resolution == resolution]
        groups.append((f"microbuffer {resolution}", dict(marker="o", color=blues(shade)), group))
    keys = sorted({(r.settings.shadow_term, r.settings.passes) for r in rows if r.settings.visibility != "microbuffer"})
    for term, passes in keys:
        group = [
            r
            for r in rows
            if r.settings.visibility != "microbuffer" and (r.settings.shadow_term, r.settings.passes) == (term, passes)
        ]
        style = dict(marker=SUM_MARKERS.get(passes, "d"), color=SUM_COLORS.get(term, "tab:cyan"))
        groups.append((f"sum, {passes} pass{'es' if passes > 1 else ''}, {term}", style, group))
    return groups


def _tag(settings: DiskSettings) -> str:
    """A disk point's tag on the chart: what its series (resolution, or passes and shadow term) does not say."""
    from warp_ao.occlusion import DiskSettings

    base = DiskSettings()
    if math.isinf(settings.refine):
        tag = "brute"
    elif settings.visibility == "microbuffer":
        tag = _number(settings.max_solid_angle)
        if settings.refine != DEFAULT_MICROBUFFER_REFINE:
            tag += f" r{settings.refine:g}"
    else:
        tag = f"r{settings.refine:g}"
        if not math.isinf(settings.max_solid_angle):
            tag += f" msa {settings.max_solid_angle:g}"
    if settings.near_field != base.near_field:
        tag += f" near {settings.near_field:g}"
    return tag


def write_chart(result: Sweep, path: Path) -> Path:
    """Mean error and P95 against seconds per frame (log-log), one series per family, Pareto front drawn.

    Raises:
        ImportError: matplotlib is missing (with the extra to install).
    """
    try:
        import matplotlib
    except ImportError as exc:
        raise ImportError(f"the chart needs matplotlib ({exc}); install it with: pip install warp-ao[chart]") from None
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter

    rows = result.rows
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), dpi=90)
    groups = _disk_groups([r for r in rows if r.settings is not None])
    for ax, key, name in ((axes[0], "mean_abs", "mean absolute error"), (axes[1], "p95", "P95 absolute error")):
        for label, style, group in groups:
            brute = [r for r in group if math.isinf(r.settings.refine)]
            rest = [r for r in group if not math.isinf(r.settings.refine)]
            ax.scatter(
                [r.seconds for r in rest], [getattr(r, key) for r in rest], s=20, alpha=0.8, label=label, **style
            )
            ax.scatter(
                [r.seconds for r in brute],
                [getattr(r, key) for r in brute],
                s=34,
                facecolors="none",
                edgecolors=style["color"],
                marker=style["marker"],
                label=None if rest else label,
            )
            for r in group:
                ax.annotate(
                    _tag(r.settings),
                    (r.seconds, getattr(r, key)),
                    textcoords="offset points",
                    xytext=(3, -7),
                    fontsize=5.5,
                    color=style["color"],
                    alpha=0.9,
                )
        for family, color, marker in (("warp", "tab:orange", "s"), ("embree", "tab:red", "D")):
            curve = sorted((r for r in rows if r.family == family), key=lambda r: r.samples)
            if not curve:
                continue
            ax.plot(
                [r.seconds for r in curve],
                [getattr(r, key) for r in curve],
                marker=marker,
                ms=4,
                color=color,
                label=FAMILY_NAMES[family],
            )
            for r in curve[:: 2 if len(curve) > 5 else 1]:
                ax.annotate(
                    str(r.samples),
                    (r.seconds, getattr(r, key)),
                    textcoords="offset points",
                    xytext=(3, 3),
                    fontsize=7,
                    color=color,
                )
        front = sorted((r for r in rows if r.pareto), key=lambda r: r.seconds)
        if key == "mean_abs" and front:
            ax.step(
                [r.seconds for r in front],
                [r.mean_abs for r in front],
                where="post",
                color="black",
                lw=0.9,
                ls="--",
                label="Pareto front",
            )
            ax.scatter(
                [r.seconds for r in front],
                [r.mean_abs for r in front],
                s=70,
                facecolors="none",
                edgecolors="black",
                lw=0.8,
            )
        default = [r for r in rows if r.default]
        if default:
            ax.scatter(
                [default[0].seconds],
                [getattr(default[0], key)],
                marker="*",
                s=160,
                color="gold",
                edgecolors="black",
                lw=0.6,
                zorder=5,
                label=f"default: {default[0].label}",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
            axis.set_minor_formatter(FuncFormatter(_minor_label))
        how = "frames in flight" if result.timing == "bake" else "one frame at a time"
        ax.set_xlabel(f"seconds per frame ({result.workers} threads, {how}, warm)")
        ax.set_ylabel(name)
        ax.grid(True, which="both", alpha=0.25)
    handles, labels = axes[0].get_legend_handles_labels()
    if any(math.isinf(r.settings.refine) for r in rows if r.settings is not None):
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="grey", label="hollow: brute force"))
        labels.append("hollow: brute force")
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=5, frameon=False)
    fig.text(
        0.99,
        0.005,
        "point tags: microbuffer msa (steradians), sum refine r (bounding radii); near = near field (disk radii)",
        fontsize=6,
        ha="right",
        color="grey",
    )
    fig.suptitle(
        f"{result.scene_name}: {result.receiver_count:,} vertices, error against {result.reference_samples}-ray "
        f"reference",
        fontsize=10,
    )
    legend_rows = math.ceil(len(labels) / 5)
    fig.tight_layout(rect=(0, 0.035 * legend_rows + 0.02, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_outputs(result: Sweep, out: Path, *, chart: bool = True) -> dict[str, Path]:
    """Write the CSV, the markdown and (when matplotlib is present and ``chart``) the PNG into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    written = {
        "csv": write_csv(result.rows, out / "speed_accuracy.csv"),
        "md": out / "speed_accuracy.md",
    }
    written["md"].write_text(markdown(result))
    if chart:
        written["png"] = write_chart(result, out / "speed_accuracy.png")
    return written


def main(argv: list[str] | None = None) -> int:
    from warp_ao.occlusion import MAX_RESOLUTION

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", nargs="?", type=Path, help="input USD file")
    parser.add_argument("--demo", action="store_true", help="generate the demo scene and use it")
    parser.add_argument("--detail", type=float, default=1.0, help="demo tessellation scale (default %(default)s)")
    parser.add_argument("--demo-frames", type=int, default=48, help="frames of the generated demo")
    parser.add_argument("--frames", help="comma list of frame specs, e.g. 1,24,48; default first, middle, last")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--reference-samples", type=int, default=1024)
    parser.add_argument("--reference-seed", type=int, default=REFERENCE_SEED)
    parser.add_argument("--seed", type=int, default=SWEEP_SEED, help="seed of the swept ray tracers")
    grid = parser.add_argument_group(
        "disk grid", 'comma lists; an empty list ("") drops that part of the grid; DiskSettings() is always swept'
    )
    grid.add_argument(
        "--visibilities",
        default=",".join(DEFAULT_VISIBILITIES),
        help="disk visibility modes to sweep (default %(default)s)",
    )
    grid.add_argument(
        "--resolutions",
        default=",".join(map(str, DEFAULT_RESOLUTIONS)),
        help=f"microbuffer cells per side, 2 to {MAX_RESOLUTION}, crossed with --max-solid-angles "
        "(default %(default)s)",
    )
    grid.add_argument(
        "--max-solid-angles",
        default=",".join(map(_number, DEFAULT_MAX_SOLID_ANGLES)),
        help="microbuffer max_solid_angle values in steradians, inf turns it off (default %(default)s)",
    )
    grid.add_argument(
        "--microbuffer-refine",
        type=float,
        default=DEFAULT_MICROBUFFER_REFINE,
        help="refine threshold (bounding radii) of the microbuffer rows (default %(default)s)",
    )
    grid.add_argument(
        "--near-fields",
        default=",".join(map(_number, DEFAULT_NEAR_FIELDS)),
        help="microbuffer near fields in disk radii, at the default resolution and max_solid_angle "
        "(default %(default)s)",
    )
    grid.add_argument(
        "--brute-force",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also the brute-force microbuffer: refine and max_solid_angle inf (default on)",
    )
    grid.add_argument(
        "--sum-passes",
        default=",".join(map(str, DEFAULT_SUM_PASSES)),
        help="passes of the sum, crossed with --sum-refines and --shadow-terms (default %(default)s)",
    )
    grid.add_argument(
        "--sum-refines",
        default=",".join(map(_number, DEFAULT_SUM_REFINES)),
        help="refine thresholds of the sum in bounding radii, inf is brute force (default %(default)s)",
    )
    grid.add_argument(
        "--shadow-terms",
        default=",".join(DEFAULT_SHADOW_TERMS),
        help="shadow terms of the sum (default %(default)s)",
    )
    grid.add_argument(
        "--sum-max-solid-angle",
        type=float,
        default=math.inf,
        help="max_solid_angle of every sum row; inf (default) refines by distance only",
    )
    parser.add_argument("--samples", default=",".join(map(str, DEFAULT_SAMPLES)), help="rays per vertex")
    parser.add_argument("--no-embree", action="store_true", help="skip Embree even when embreex is installed")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per frame and configuration")
    parser.add_argument("--workers", type=int, help="threads; default every core")
    parser.add_argument(
        "--timing",
        choices=sorted(TIMINGS),
        default="bake",
        help="with several threads: 'bake' times frames in flight, one baker per thread, as warp-ao bake runs an "
        "animation; 'frame' one frame at a time, each launch shared across the threads; the speed-ups at equal error "
        "are re-timed both ways (default %(default)s)",
    )
    parser.add_argument("--no-chart", action="store_true")
    args = parser.parse_args(argv)
    if (args.scene is None) == (not args.demo):
        parser.error("give a scene or --demo (not both)")
    from warp_ao.scene import InputError

    try:
        disk = disk_grid(
            visibilities=[v.strip() for v in args.visibilities.split(",") if v.strip()],
            resolutions=parse_list(args.resolutions, int),
            max_solid_angles=parse_list(args.max_solid_angles),
            microbuffer_refine=args.microbuffer_refine,
            near_fields=parse_list(args.near_fields),
            brute_force=args.brute_force,
            sum_passes=parse_list(args.sum_passes, int),
            sum_refines=parse_list(args.sum_refines),
            shadow_terms=[s.strip() for s in args.shadow_terms.split(",") if s.strip()],
            sum_max_solid_angle=args.sum_max_solid_angle,
        )
    except (InputError, ValueError) as exc:
        parser.error(str(exc))

    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as folder:
        scene_path = args.scene
        if args.demo:
            from warp_ao.scenes.demo import write_demo

            scene_path = write_demo(Path(folder) / "demo.usdc", frames=args.demo_frames, detail=args.detail)
        result = sweep(
            scene_path,
            args.frames,
            reference_samples=args.reference_samples,
            reference_seed=args.reference_seed,
            seed=args.seed,
            disk=disk,
            samples=parse_list(args.samples, int),
            embree=False if args.no_embree else None,
            repeats=args.repeats,
            workers=args.workers,
            timing=args.timing,
            progress=say,
        )
        if args.demo:
            result.scene_name = f"demo (detail {args.detail:g})"
    chart = not args.no_chart
    if chart:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            say("matplotlib is missing (pip install warp-ao[chart]): no chart")
            chart = False
    written = write_outputs(result, args.out, chart=chart)
    print(markdown(result))
    for how, speedups in equal_error_by_timing(result).items():
        for s in speedups:
            print(f"{how} timing: {s.line()}")
    print("wrote " + ", ".join(str(p) for p in written.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

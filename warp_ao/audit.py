"""A bake's estimate of its own error, and the settings that meet an error a user asks for.

**The audit.** After the frame loop, at :data:`AUDIT_FRAMES` frames spread over the bake's range
(:func:`audited_frames`: first, middle and last of the whole bake's frames, so a chunked, resumed or farmed bake
audits the same frames as a serial one), a seeded sample of the baked vertices (:func:`sample_receivers`, seeded by
the frame's position in the bake) is ray-traced with the estimator of ``--method raytrace`` (the same ray origins,
stratified cosine-weighted any-hit rays, unbounded) and compared with the values the bake wrote into the output
layer (read back from it, so the audit judges exactly what was written, whichever runner baked it).

The reference at each audited vertex is the mean of two independent traces of ``rays / 2`` rays (seeds
:data:`AUDIT_SEED` and the next), so the reference's own noise is measured, not assumed: ``reference_noise`` is
``mean |a - b| / 2``, which for Gaussian noise equals the mean abs error of the reference itself. The statistics
(:func:`summarize`):

- ``mae``, ``p95``, ``bias``: mean abs, 95th percentile of abs and mean signed difference, baked minus reference;
- ``mae_sampling_interval`` / ``p95_interval``: 95% bootstrap percentile intervals over the audited vertices
  (:data:`BOOTSTRAP` resamples, seeded): what a comparison of every vertex at the audited frames against a
  ray-traced reference of the same ray count would read;
- ``mae_interval``: the sampling interval with its lower end lowered by ``reference_noise``.
  Why: zero-mean reference noise independent of the bake's error can only raise the expected abs difference
  (Jensen), and by at most the reference's own mean abs error (triangle inequality), so the interval covers the
  bake's mean error against the exact accessibility as well as against a ray-traced reference of the same ray
  count (what ``warp-ao compare`` against a ``--samples 1024`` bake reads);
- ``bias_interval``: a normal interval (1.96 standard errors; the reference noise is zero-mean, so no correction);
- per mesh (``meshes``) when the bake has several: the same point estimates over that mesh's audited vertices,
  so a small mesh is not hidden by a dominant one; per frame (``per_frame``) the mean abs error.

**A target error** (:func:`choose_settings`): before the frame loop, the audit's references are traced at its
frames and vertices, and each preset of :data:`PRESETS`, cheapest first, is baked at those vertices only (a
receiver's value does not depend on which others are baked, so these are the values the bake will write); the
first that meets the target as the audit measures it (the upper end of its sampling interval and every checked
frame's mean error at most the target) is chosen, else the most accurate of them as measured there (on the crowd
``fine`` reads worse than the default). With ``method="raytrace"`` the ray count
is chosen the same way from :data:`RAY_COUNTS`. The audit of the result reuses the references, so it costs no
more rays. The measure is the audit's, against a 1024-ray reference, whose own noise is part of it: targets under
about twice ``reference_noise`` are out of reach of every candidate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.scene import InputError

AUDIT_VERTICES = 96
"""Most audited vertices per audited frame by default (``--audit auto``; ``--audit N`` sets it). With
:data:`AUDIT_FRAMES` and :data:`AUDIT_RAYS` that is 295k rays, which ``tools/audit_cost.py`` measured at 2-5% of a
default 48-frame bake of CesiumMan and the demo on a heavily shared two-core host (docs/audit.md), with a mean-error
sampling interval about +-12% wide; 128 read up to 5.5% on CesiumMan."""

AUDIT_MIN_VERTICES = 16
"""Fewest audited vertices per audited frame by default, however short the bake (its interval widens to match)."""

AUDIT_WORK = 1300
"""Receiver-frames of a bake per audited vertex and frame by default: 3 x 1024 rays at one vertex cost about what
the disk method spends on 63 receiver-frames (CesiumMan: 157k receiver-frames in 3.5 s on two threads, 295k rays in
0.13 s), so one audited vertex per 1300 receiver-frames keeps the audit near 5% of the bake; CesiumMan's and the
demo's 48 frames (157k and 246k) reach :data:`AUDIT_VERTICES`."""


def default_vertices(frame_count: int, receiver_count: int) -> int:
    """Audited vertices per audited frame for ``audit="auto"``: one per :data:`AUDIT_WORK` receiver-frames, within
    :data:`AUDIT_MIN_VERTICES` and :data:`AUDIT_VERTICES`."""
    return int(min(AUDIT_VERTICES, max(AUDIT_MIN_VERTICES, round(frame_count * receiver_count / AUDIT_WORK))))


AUDIT_FRAMES = 3
"""Frames audited: the first, middle and last of the bake (fewer when it has fewer)."""

AUDIT_RAYS = 1024
"""Rays per audited vertex, traced as two independent halves (the reference noise is measured from their
difference). 1024 is the project's reference count: the audit then estimates what a full comparison against a
1024-ray bake reads, with the reference's own noise (about 0.3-0.6 of the default's error) reported beside it."""

AUDIT_SEED = 7_310_421
"""Seed of the audit's vertex sample, rays and bootstrap (far from the seeds a raytrace bake uses)."""

BOOTSTRAP = 2000
"""Bootstrap resamples of the audited vertices for the intervals."""

PRESETS: tuple[tuple[str, dict], ...] = (
    ("draft", dict(visibility="sum", refine=2.0, max_solid_angle=math.inf)),
    ("coarse", dict(resolution=16, near_field_other=4.0, max_solid_angle=0.1)),
    ("resolution16", dict(resolution=16)),
    ("near-field-other4", dict(near_field_other=4.0)),
    ("max-solid-angle0.1", dict(max_solid_angle=0.1)),
    ("default", dict()),
    ("fine", dict(near_field_other=10.0, max_solid_angle=0.025)),
)
"""Disk-method presets for a target error, cheapest first: the README's trade table (time a frame against the
default's, medians over the failure scenes: Bunnell's sum 0.2-0.44x; ``coarse``, the next three together,
0.52-0.74x for 1.1-1.5x the mean error; ``--resolution 16`` 0.74-1.0x, ``--near-field-other 4`` 0.67-0.95x,
``--max-solid-angle 0.1`` 0.74-0.95x), the default, and ``fine``, a wider near field for other parts and a tighter
solid angle (slower than the default; props 0.0070 -> 0.0062 at 10 radii). Each overrides fields of
:class:`DiskSettings()`."""

RAY_COUNTS = (16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
"""Ray counts :func:`choose_settings` tries for ``method="raytrace"``, fewest first."""


def audited_frames(times: list[float], count: int = AUDIT_FRAMES) -> list[int]:
    """Positions in ``times`` (the whole bake's frames) of the frames to audit: spread evenly, first and last
    included, distinct, sorted."""
    if not times:
        return []
    count = max(1, min(count, len(times)))
    return sorted({int(round(x)) for x in np.linspace(0, len(times) - 1, count)})


def sample_receivers(receiver_count: int, count: int, position: int, seed: int = AUDIT_SEED) -> np.ndarray:
    """A seeded sample of ``count`` receivers (all when there are fewer) for the frame at ``position`` in the bake:
    sorted indices into the receivers, int64."""
    if count >= receiver_count:
        return np.arange(receiver_count, dtype=np.int64)
    rng = np.random.default_rng([seed, position])
    return np.sort(rng.choice(receiver_count, size=count, replace=False)).astype(np.int64)


def _bootstrap(values: np.ndarray, statistic, seed: int) -> tuple[float, float]:
    """95% percentile interval of ``statistic`` (over axis 1) over :data:`BOOTSTRAP` resamples of ``values``."""
    rng = np.random.default_rng([seed, len(values)])
    picks = values[rng.integers(0, len(values), size=(BOOTSTRAP, len(values)))]
    stats = statistic(picks)
    low, high = np.percentile(stats, [2.5, 97.5])
    return float(low), float(high)


def summarize(
    baked: np.ndarray,
    reference_a: np.ndarray,
    reference_b: np.ndarray,
    *,
    groups: np.ndarray | None = None,
    group_names: list[str] | None = None,
    frame_of: np.ndarray | None = None,
    frame_times: list | None = None,
    seed: int = AUDIT_SEED,
) -> dict:
    """The audit's statistics (see the module docstring) from audited vertices.

    Args:
        baked: Baked accessibility at the audited vertices, shape [n].
        reference_a: The first half-trace's accessibility at the same vertices, shape [n].
        reference_b: The second, independent half-trace, shape [n].
        groups: Mesh index (into ``group_names``) of each audited vertex, shape [n]; per-mesh figures when given
            with more than one name.
        group_names: Mesh prim paths.
        frame_of: Position (into ``frame_times``) of each audited vertex's frame, shape [n]; per-frame figures.
        frame_times: Time codes of the audited frames (None entries for a static bake's default values).
        seed: Bootstrap seed.

    Returns:
        JSON-ready dict: ``mae``, ``mae_interval``, ``p95``, ``p95_interval``, ``bias``, ``bias_interval``,
        ``reference_noise``, ``vertices``, and ``meshes`` / ``per_frame`` where given.
    """
    baked = np.asarray(baked, dtype=np.float64)
    a = np.asarray(reference_a, dtype=np.float64)
    b = np.asarray(reference_b, dtype=np.float64)
    if not (baked.shape == a.shape == b.shape) or baked.ndim != 1 or len(baked) == 0:
        raise InputError("the audit needs equal, non-empty arrays of baked and reference values")
    signed = baked - 0.5 * (a + b)
    error = np.abs(signed)
    noise = float(np.mean(np.abs(a - b)) / 2.0)
    mae_low, mae_high = _bootstrap(error, lambda x: x.mean(axis=1), seed)
    p95_low, p95_high = _bootstrap(error, lambda x: np.percentile(x, 95, axis=1), seed + 1)
    bias = float(signed.mean())
    half = 1.96 * float(signed.std(ddof=1)) / math.sqrt(len(signed)) if len(signed) > 1 else 0.0
    out = {
        "mae": float(error.mean()),
        "mae_interval": [max(0.0, mae_low - noise), mae_high],
        "mae_sampling_interval": [mae_low, mae_high],
        "p95": float(np.percentile(error, 95)),
        "p95_interval": [p95_low, p95_high],
        "bias": bias,
        "bias_interval": [bias - half, bias + half],
        "reference_noise": noise,
        "vertices": int(len(error)),
    }
    if groups is not None and group_names is not None and len(group_names) > 1:
        meshes = {}
        for index, name in enumerate(group_names):
            mine = groups == index
            if mine.any():
                meshes[name] = {
                    "mae": float(error[mine].mean()),
                    "p95": float(np.percentile(error[mine], 95)),
                    "bias": float(signed[mine].mean()),
                    "vertices": int(mine.sum()),
                }
        out["meshes"] = meshes
    if frame_of is not None and frame_times is not None:
        out["per_frame"] = [
            [frame_times[k], float(error[frame_of == k].mean())]
            for k in range(len(frame_times))
            if (frame_of == k).any()
        ]
    return out


def receiver_meshes(scene) -> tuple[np.ndarray, list[str]]:
    """Per receiver (the target meshes' vertices in scene order, as a bake concatenates them) its mesh's position in
    the target list, and the target meshes' prim paths."""
    targets = [m for m in scene.meshes if m.target]
    counts = [m.point_count for m in targets]
    return np.repeat(np.arange(len(targets)), counts), [m.path for m in targets]


class ReferenceTracer:
    """Ray-traced accessibility at chosen receivers of a scene's frames, as ``--method raytrace`` traces it.

    Args:
        scene: The :class:`warp_ao.scene.Scene`.
        grouping_pose: The pose the bake grouped by (its ray offset comes from it), or None.
        workers: Threads the rays are traced on.
        device: Warp device.
        template: A :class:`warp_ao.frames.FrameBaker` of the bake (same scene and grouping pose) whose host-side
            grouping this one shares instead of building it again, or None.
    """

    def __init__(self, scene, *, grouping_pose=None, workers: int | None = None, device: str = "cpu", template=None):
        from warp_ao.frames import FrameBaker

        # A bake's own baker as the template shares its grouping (the elements do not depend on the settings).
        self.baker = FrameBaker(
            scene, method="raytrace", settings=template.disk.settings if template is not None else None,
            grouping_pose=grouping_pose, workers=workers, device=device, template=template,
        )  # fmt: skip
        g = self.baker.geometry
        if grouping_pose is None:
            self.grouping_points = g.rest_points
        else:
            g.update(grouping_pose)
            self.grouping_points = g.check_finite().copy()
        self._tracer = None
        self._frame = None

    @property
    def receiver_count(self) -> int:
        return len(self.baker.disk.receivers)

    def pose(self, pose) -> np.ndarray:
        """Pose the scene for a frame; returns the posed points of every vertex (the frame's occluders)."""
        from warp_ao.raytrace import RayTracer

        g = self.baker.geometry
        points = g.update(pose)
        host = g.check_finite()
        self.baker.disk.update(points)
        if self._tracer is None:
            self._tracer = RayTracer(host, g.triangles, device=self.baker.device)
        else:
            self._tracer.update(host)
        position, normal, _ = self.baker.disk.elements()
        self._frame = (position, normal, self.baker.disk.surface_steps())
        return points

    def trace(self, chosen: np.ndarray, *, samples: int, seed: int) -> np.ndarray:
        """Accessibility at receivers ``chosen`` (indices into the receivers) of the posed frame, shape [n]."""
        position, normal, steps = self._frame
        vertices = self.baker.disk.receivers[chosen]
        accessibility, _ = self._tracer.accessibility(
            position[vertices],
            normal[vertices],
            samples=samples,
            seed=seed,
            workers=self.baker.workers,
            ray_offset=self.baker.disk.ray_offset,
            receiver_steps=steps[vertices],
        )
        return accessibility.astype(np.float64)

    def close(self) -> None:
        self.baker.close()


def trace_reference(tracer: ReferenceTracer, position: int, vertices: int, rays: int = AUDIT_RAYS):
    """The audit's reference at the frame at ``position`` in the bake (the tracer posed for it): the sampled
    receivers and their two independent half-traces, ``(chosen, a, b)``."""
    chosen = sample_receivers(tracer.receiver_count, vertices, position)
    half = max(1, rays // 2)
    a = tracer.trace(chosen, samples=half, seed=AUDIT_SEED + 2 * position)
    b = tracer.trace(chosen, samples=half, seed=AUDIT_SEED + 2 * position + 1)
    return chosen, a, b


@dataclass
class Audit:
    """The audit of one bake: call it with the output layer after the frame loop, before the layer is finalized.

    Args:
        reader: The bake's :class:`warp_ao.usd.reader.StageReader`.
        times: The whole bake's frames (one for a static bake).
        static: True when the bake wrote default values (no time samples).
        vertices: Audited vertices per audited frame.
        grouping_pose: The bake's grouping pose.
        workers: Threads.
        device: Warp device.
        rays: Rays per audited vertex (two halves).
        frames: Frames to audit.
        references: References already traced (:attr:`Choice.references`), by ``(position, time, vertices, rays)``:
            a target error's check traced them at the same frames and vertices.

    Attributes:
        result: The recorded dict once run (see :func:`summarize`; plus ``rays``, ``frames``, ``seconds``).
    """

    reader: object
    times: list
    static: bool = False
    vertices: int = AUDIT_VERTICES
    grouping_pose: object = None
    workers: int | None = None
    device: str = "cpu"
    rays: int = AUDIT_RAYS
    frames: int = AUDIT_FRAMES
    references: dict = field(default_factory=dict)
    result: dict | None = field(default=None, init=False)

    def __call__(self, layer, template=None) -> dict:
        """Audit the values ``layer`` (a :class:`warp_ao.usd.writer.OutputLayer`) holds and record the result in its
        ``customLayerData["warp_ao"]["audit"]``; ``template``: a baker of the bake, whose grouping the audit's
        tracer shares (see :class:`ReferenceTracer`)."""
        started = time.perf_counter()
        tracer = None
        positions = audited_frames(self.times, 1 if self.static else self.frames)
        baked, ref_a, ref_b, groups, frame_of = [], [], [], [], []
        try:
            for k, position in enumerate(positions):
                t = self.times[position]
                key = (position, float(t), self.vertices, self.rays)
                if key not in self.references:
                    if tracer is None:
                        tracer = ReferenceTracer(
                            self.reader.scene, grouping_pose=self.grouping_pose, workers=self.workers,
                            device=self.device, template=template,
                        )  # fmt: skip
                    tracer.pose(self.reader.pose(t))
                    self.references[key] = trace_reference(tracer, position, self.vertices, self.rays)
                chosen, a, b = self.references[key]
                mesh_of, paths = receiver_meshes(self.reader.scene)
                written = np.concatenate(
                    [layer.read_values(path, "primvars:ao", None if self.static else t) for path in paths]
                )
                baked.append(written[chosen])
                ref_a.append(a)
                ref_b.append(b)
                groups.append(mesh_of[chosen])
                frame_of.append(np.full(len(chosen), k))
        finally:
            if tracer is not None:
                tracer.close()
        frame_times = [None if self.static else float(self.times[p]) for p in positions]
        result = summarize(
            np.concatenate(baked),
            np.concatenate(ref_a),
            np.concatenate(ref_b),
            groups=np.concatenate(groups),
            group_names=paths,
            frame_of=np.concatenate(frame_of),
            frame_times=frame_times,
        )
        result.update(rays=2 * max(1, self.rays // 2), frames=frame_times, seconds=time.perf_counter() - started)
        layer.record("audit", result)
        self.result = result
        return result


def describe(audit: dict) -> str:
    """One line for a recorded audit (the summary line, ``warp-ao info``, ``warp-ao report``)."""
    low, high = audit["mae_interval"]
    frames = audit.get("frames") or []
    text = (
        f"audit: mean error {audit['mae']:.4f} [{low:.4f}, {high:.4f}], P95 {audit['p95']:.4f}, "
        f"bias {audit['bias']:+.4f} (reference noise {audit.get('reference_noise', float('nan')):.4f}; "
        f"{audit['vertices']} vertices x {audit['rays']} rays at {len(frames)} frames)"
    )
    meshes = audit.get("meshes") or {}
    if meshes:
        worst = max(meshes.items(), key=lambda item: item[1]["mae"])
        text += f"; worst mesh {worst[0]} {worst[1]['mae']:.4f} ({worst[1]['vertices']} vertices)"
    return text


def check_audit(audit) -> int | str | None:
    """Validate an ``audit`` option: a whole number of vertices (at least 1), ``"auto"`` (:func:`default_vertices`),
    or None / ``"off"`` / False for none.

    Raises:
        InputError: Zero, negative or not a whole number.
    """
    if audit is None or audit is False:
        return None
    if isinstance(audit, str):
        text = audit.strip().lower()
        if text == "off":
            return None
        if text == "auto":
            return "auto"
        try:
            audit = int(text)
        except ValueError:
            raise InputError(f"audit must be a number of vertices, 'auto' or 'off', got {text!r}") from None
    if isinstance(audit, bool) or not isinstance(audit, (int, np.integer)):
        raise InputError(f"audit must be a whole number of vertices, 'auto' or 'off', got {audit!r}")
    if audit < 1:
        raise InputError(f"audit must be at least 1 vertex per audited frame (or 'off'), got {audit}")
    return int(audit)


def check_target_error(target) -> float | None:
    """Validate a ``target_error``: a mean abs error in (0, 1], or None.

    Raises:
        InputError: Zero, negative, NaN, infinite or over 1.
    """
    if target is None:
        return None
    try:
        value = float(target)
    except (TypeError, ValueError):
        raise InputError(f"target error must be a number, got {target!r}") from None
    if not (0.0 < value <= 1.0):
        raise InputError(f"target error must be a mean abs error more than 0 and at most 1, got {target!r}")
    return value


@dataclass
class Choice:
    """What :func:`choose_settings` picked.

    Attributes:
        settings: The disk settings to bake with.
        samples: Rays per vertex (``method="raytrace"``), or 0.
        record: JSON-ready: ``target``, ``chosen``, ``met``, ``frames``, ``vertices``, ``candidates`` (each its
            name, pooled mean error, the upper end of its sampling interval and its worst frame's mean error),
            ``seconds``.
        references: The references traced, for :attr:`Audit.references`.
    """

    settings: DiskSettings | None
    samples: int
    record: dict
    references: dict = field(default_factory=dict)

    def line(self) -> str:
        """What was chosen, for the summary line."""
        r = self.record
        best = next(c for c in r["candidates"] if c["name"] == r["chosen"])
        figures = f"mean error {best['mae']:.4f}, at most {best['mae_high']:.4f}, worst frame {best['worst']:.4f}"
        if r["met"]:
            return f"target error {r['target']:g}: chose {r['chosen']} ({figures})"
        return (
            f"target error {r['target']:g}: nothing tried meets it; using the most accurate, {r['chosen']} ({figures})"
        )


def _meets(stats: dict, target: float) -> bool:
    """The pooled sampling interval's upper end and every frame's mean error are within ``target``."""
    return stats["mae_sampling_interval"][1] <= target and all(v <= target for _, v in stats["per_frame"])


def choose_settings(
    reader,
    times: list,
    target: float,
    *,
    method: str = "disk",
    settings: DiskSettings | None = None,
    seed: int = 0,
    grouping_pose=None,
    workers: int | None = None,
    device: str = "cpu",
    vertices: int = AUDIT_VERTICES,
) -> Choice:
    """The cheapest preset (or ray count) that meets ``target`` as the audit measures it (see the module docstring).

    The candidates are compared at the audit's own frames and vertices (:func:`audited_frames`,
    :func:`sample_receivers`) against the audit's references, which the bake's audit then reuses; a disk preset's
    values there are exactly what the bake writes, so the audit of the result repeats its figures.

    Args:
        reader: The bake's :class:`warp_ao.usd.reader.StageReader`.
        times: The bake's frames.
        target: Mean abs error to meet.
        method: ``"disk"`` picks from :data:`PRESETS`; ``"raytrace"`` / ``"embree"`` from :data:`RAY_COUNTS`.
        settings: Disk settings the presets override (default :class:`DiskSettings()`).
        seed: The bake's ray seed (``method="raytrace"``).
        grouping_pose: The bake's grouping pose.
        workers: Threads.
        device: Warp device.
        vertices: Vertices per checked frame (the audit's).
    """
    started = time.perf_counter()
    base = settings or DiskSettings()
    scene = reader.scene
    tracer = ReferenceTracer(scene, grouping_pose=grouping_pose, workers=workers, device=device)
    positions = audited_frames(times)
    frames, references, states = [], {}, []
    candidates, chosen = [], None

    def judge(name: str, values: list[np.ndarray], extra: dict) -> bool:
        stats = summarize(
            np.concatenate(values),
            np.concatenate([f[3] for f in frames]),
            np.concatenate([f[4] for f in frames]),
            frame_of=np.concatenate([np.full(len(f[2]), k) for k, f in enumerate(frames)]),
            frame_times=[f[0] for f in frames],
        )
        worst = max(v for _, v in stats["per_frame"])
        candidates.append(
            {"name": name, "mae": stats["mae"], "mae_high": stats["mae_sampling_interval"][1], "worst": worst, **extra}
        )
        return _meets(stats, target)

    try:
        for position in positions:
            t = float(times[position])
            points = tracer.pose(reader.pose(t))
            chosen_receivers, a, b = trace_reference(tracer, position, vertices)
            references[(position, t, vertices, AUDIT_RAYS)] = (chosen_receivers, a, b)
            host = points.numpy().copy()
            frames.append((t, host, chosen_receivers, a, b))
            # The frame's elements, groups and burial, which every preset shares (they differ in the walks):
            # each preset adopts them instead of its own update (on the assembly, elements and burial walks are
            # most of a checked frame outside the walks).
            states.append(tracer.baker.disk.frame_state() if method == "disk" else None)
        if method == "disk":
            g = tracer.baker.geometry
            union = np.unique(np.concatenate([f[2] for f in frames]))
            for name, options in PRESETS:
                preset = base.updated(**options)
                # Receivers: the sampled vertices only, and the tracer's grouping shared: each preset costs its
                # device arrays and a few hundred walks.
                disk = DiskOcclusion(
                    g.triangles, tracer.grouping_points, g.mesh_vertex_start,
                    receivers=tracer.baker.disk.receivers[union], settings=preset, workers=tracer.baker.workers,
                    device=device, template=tracer.baker.disk,
                )  # fmt: skip
                values = []
                try:
                    for (_, host, picked, _, _), state in zip(frames, states, strict=True):
                        if preset.buried == tracer.baker.disk.settings.buried:
                            disk.adopt_frame(state)
                        else:  # burial is part of the frame: another setting of it needs its own update
                            disk.update(host)
                        values.append(disk.compute()[0][np.searchsorted(union, picked)].astype(np.float64))
                finally:
                    disk.close()
                # JSON has no infinity: written as the string "inf", as the recorded settings are.
                shown = {k: "inf" if v == math.inf else v for k, v in options.items()}
                if judge(name, values, {"settings": shown}):
                    chosen = (name, preset, 0)
                    break
            if chosen is None:  # the most accurate as measured here, not by the list's order
                name = min(candidates, key=lambda c: c["mae"])["name"]
                chosen = (name, base.updated(**dict(PRESETS)[name]), 0)
        else:
            for rays in RAY_COUNTS:
                values = []
                for t, _, picked, _, _ in frames:
                    tracer.pose(reader.pose(t))
                    values.append(tracer.trace(picked, samples=rays, seed=seed))
                if judge(f"{rays} rays", values, {"samples": rays}):
                    chosen = (f"{rays} rays", base, rays)
                    break
            if chosen is None:
                best = min(candidates, key=lambda c: c["mae"])
                chosen = (best["name"], base, best["samples"])
    finally:
        tracer.close()
    name, picked_settings, rays = chosen
    met = any(c["name"] == name and _meets_record(c, target) for c in candidates)
    record = {
        "target": float(target),
        "chosen": name,
        "met": met,
        "frames": [f[0] for f in frames],
        "vertices": int(sum(len(f[2]) for f in frames)),
        "candidates": candidates,
        "seconds": time.perf_counter() - started,
    }
    if method != "disk":
        record["samples"] = rays
    return Choice(settings=picked_settings, samples=rays, record=record, references=references)


def _meets_record(candidate: dict, target: float) -> bool:
    return candidate["mae_high"] <= target and candidate["worst"] <= target

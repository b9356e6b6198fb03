"""A bake: read a stage, run its frames (:mod:`warp_ao.frames`) here or in chunks (:mod:`warp_ao.distribute`), and
write the output layer.

``read -> per frame: pose -> world points -> elements -> refit -> passes -> primvars -> commit``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from warp_ao._version import __version__
from warp_ao.distribute import LocalPool, input_stamp, load_kernels, refuse_inside_worker, run_chunked
from warp_ao.frames import METHODS, Baked, BakeJob, FrameBaker, author, finished, run_frames, transfer_coefficient_count
from warp_ao.occlusion import DiskSettings
from warp_ao.parallel import checked_device, default_workers
from warp_ao.scene import InputError

DISPLAY_COLORS = ("ao", "lighting", "none")
"""What ``primvars:displayColor`` shows: the accessibility as grey, the baked lighting (albedo times irradiance over
pi, the outgoing radiance, clamped to [0, 1]), or nothing (not authored)."""

LIGHTING_MODES = ("auto", "off")
"""``auto`` bakes lighting when the stage has UsdLux lights; ``off`` never does."""

PARALLEL_MODES = ("auto", "frames", "threads")
"""How ``workers`` are used: frame chunks in worker processes, or each launch sharded across threads; ``auto``
picks frames for an animated scene on the CPU with at least two frames per worker and at least
:data:`MIN_FRAME_PARALLEL_WORK` element-frames, threads otherwise."""


@dataclass
class BakeSummary:
    """What a bake did.

    Attributes:
        output_path: The written layer.
        frame_count: Frames baked.
        mesh_count: Meshes baked (targets).
        element_count: Disk elements (vertices) of all meshes taking part.
        seconds: Wall time of the whole bake, reading and writing included.
        seconds_per_frame: Wall time of the frame loop divided by the frames.
        method: ``"disk"`` or ``"raytrace"``.
        stage_seconds: Accumulated seconds per stage: ``pose`` (reading USD), ``points`` (skinning and transforms),
            ``elements`` (elements and hierarchy refit), ``occlusion`` (passes or rays), ``author`` (time samples),
            ``save``; points, elements and occlusion are summed over the threads that bake frames (thread-seconds,
            up to ``workers`` times the wall time); a chunked bake adds ``bake`` (pose to primvars in the workers,
            all processes summed) and ``merge`` (chunks into the output).
        parallel: ``"threads"`` or ``"frames"``, or ``"dask"`` with a scheduler.
        workers: Per worker process started for this bake: its pid, its start-up seconds and any kernel module
            it compiled (none when the kernel cache is warm).
        resumed_frames: Frames taken from the chunks of an earlier run (``resume``).
        worker_restarts: Times the local worker pool broke (a worker died) and was replaced.
        occluding_only: Meshes inside native instances that occluded but were not baked (no ``deinstance``).
        frames_outside: Frames of an animated bake outside the stage's authored time range (``stage_range``), where
            its animation holds the first or last pose: a frame spec that misses the shot.
        stage_range: The stage's start and end time codes.
        held_frames: Frames whose pose equals the frame's before them bit for bit, which took that frame's values
            instead of being baked again (:func:`warp_ao.frames.run_frames`); still written as samples of their own.
        audit: The bake's audit of its own error (:mod:`warp_ao.audit`), as recorded; None when off.
        target: What a ``target_error`` chose (:attr:`warp_ao.audit.Choice.record`); None without one.
    """

    output_path: str
    frame_count: int
    mesh_count: int
    element_count: int
    seconds: float
    seconds_per_frame: float
    method: str
    stage_seconds: dict[str, float] = field(default_factory=dict)
    parallel: str = "threads"
    workers: list[dict] = field(default_factory=list)
    resumed_frames: int = 0
    worker_restarts: int = 0
    occluding_only: int = 0
    frames_outside: int = 0
    stage_range: tuple[float, float] = (0.0, 0.0)
    held_frames: int = 0
    audit: dict | None = None
    target: dict | None = None

    def line(self) -> str:
        """One-line summary for the CLI."""
        text = (
            f"baked {self.frame_count} frames of {self.mesh_count} meshes ({self.element_count:,} elements, "
            f"{self.method}) to {self.output_path} in {self.seconds:.1f} s: {self.seconds_per_frame:.3f} s per frame"
        )
        if self.target is not None or self.audit is not None:
            from warp_ao.audit import Choice, describe

            if self.target is not None:
                text += "; " + Choice(None, 0, self.target).line()
            if self.audit is not None:
                text += "; " + describe(self.audit)
        if self.occluding_only:
            text += f"; {self.occluding_only} meshes inside instances occluded only (--deinstance bakes them)"
        if self.held_frames:
            text += f"; {self.held_frames} held frames took the values of the frame before them"
        if self.resumed_frames:
            text += f"; {self.resumed_frames} of the {self.frame_count} frames from an earlier run's chunks"
        if self.frames_outside:
            start, end = self.stage_range
            text += (
                f"; {self.frames_outside} of the frames lie outside the stage's time range {start:g}..{end:g}, "
                "where its animation holds still"
            )
        return text


def default_chunk_size(frame_count: int, workers: int) -> int:
    """Frames per chunk: about eight chunks per worker (so the last chunks balance), at most 16 frames (bounding
    the memory of a chunk and the work a killed worker loses)."""
    return int(min(16, max(1, math.ceil(frame_count / (8 * max(1, workers))))))


MIN_FRAME_PARALLEL_WORK = 500_000
"""Element-frames (elements times frames) from which ``parallel="auto"`` bakes frame chunks in worker processes.

Measured with ``tools/workers.py`` on 2 cores (bake wall time, speed-up over one worker), threads baking whole
frames: the 5k-vertex demo at 48 frames (246k element-frames) 1.88x with threads, 1.63x with processes; CesiumMan
at 48 frames (157k) 1.76x and 1.49x; the demo at 240 frames (1.2M) about even (18.5-19.3 s against 18.4-19.4 s).
A worker process costs about 0.5 s to start (Python, Warp, its baker), which only a long bake pays back; below that,
threads are faster."""


def choose_parallel(
    parallel: str, *, workers: int, frame_count: int, static: bool, device: str, elements: int | None = None
) -> str:
    """``"frames"`` or ``"threads"`` for ``parallel="auto"`` (see :data:`PARALLEL_MODES`).

    Args:
        parallel: One of :data:`PARALLEL_MODES`.
        workers: Cores to use.
        frame_count: Frames to bake.
        static: True for a fully static scene (one evaluation).
        device: Warp device.
        elements: Element count; when given, bakes under :data:`MIN_FRAME_PARALLEL_WORK` keep to threads.
    """
    if parallel not in PARALLEL_MODES:
        raise InputError(f"unknown parallel mode {parallel!r}; choose from {', '.join(PARALLEL_MODES)}")
    if parallel != "auto":
        return parallel
    # Frame chunks need a CPU device (one GPU gains nothing from several processes), enough frames per worker, and
    # enough work to pay for starting the worker processes.
    cpu = str(device).startswith("cpu")
    big = elements is None or elements * frame_count >= MIN_FRAME_PARALLEL_WORK
    return "frames" if workers >= 2 and cpu and not static and frame_count >= 2 * workers and big else "threads"


def bake(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike | None,
    *,
    frames: str | None = None,
    meshes: list[str] | None = None,
    deinstance: bool = False,
    method: str = "disk",
    settings: DiskSettings | None = None,
    visibility: str | None = None,
    resolution: int | None = None,
    passes: int | None = None,
    shadow_term: str | None = None,
    refine: float | None = None,
    max_solid_angle: float | None = None,
    near_field: float | None = None,
    near_field_other: float | None = None,
    elevation_step: float | None = None,
    emitter_side: str | None = None,
    samples: int = 256,
    seed: int = 0,
    bent_normals: bool = True,
    display_color: str = "ao",
    lighting: str = "auto",
    bounces: int | None = None,
    indirect: str | None = None,
    direct: bool = True,
    albedo: float | None = None,
    light_samples: int | None = None,
    transfer: str | None = None,
    repair: bool = True,
    workers: int | None = None,
    parallel: str = "auto",
    chunk_size: int | None = None,
    chunk_output: str | os.PathLike | None = None,
    resume: bool = False,
    scheduler: str | None = None,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    audit: int | str | None = "auto",
    target_error: float | None = None,
) -> BakeSummary:
    """Bake accessibility (``primvars:ao``) and bent normals for an animated USD stage.

    The input is never modified: the output is a new layer that sublayers it and authors overs with one time
    sample per frame, written under a temporary name and renamed when complete. Frames are written as they finish
    (the layer is saved after every chunk), so memory stays flat however long the animation.

    Args:
        input_path: Input USD file (``.usd``, ``.usda``, ``.usdc``, ``.usdz``).
        output_path: Output layer; ``.usdc``/``.usd`` is binary, ``.usda`` text. May be None with ``chunk_output``
            (a farm job that only writes its chunks; ``warp-ao stitch`` combines them).
        frames: USD frame spec (``"1:48"``, ``"101:109x2"``); default the stage's start to end in steps of 1.
        meshes: Prim paths to bake (meshes or their ancestors); default all. Every mesh occludes regardless,
            meshes inside native instances (instance proxies) included.
        deinstance: Also bake the meshes inside native instances: the output layer makes the instances that hold
            them non-instanceable (``instanceable = false``), since an opinion inside an instance does not count.
            Without it such meshes only occlude (:attr:`BakeSummary.occluding_only` counts them).
        method: ``"disk"`` (the hierarchy of disk elements), ``"raytrace"`` (Warp rays) or ``"embree"`` (the same
            rays through Embree; needs ``pip install warp-ao[embree]``).
        settings: Every setting of the disk method (default :class:`DiskSettings()`); the options below, when
            given, override single fields of it.
        visibility: ``"microbuffer"`` (default) or ``"sum"`` (see :class:`warp_ao.occlusion.DiskSettings`).
        resolution: Microbuffer cells per side.
        passes: Occlusion passes of the disk method (``visibility="sum"``).
        shadow_term: ``"form-factor"`` or ``"listing-14-1"``.
        refine: Descend into a group closer than this many bounding radii.
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_field: Use exact triangle form factors for elements closer than this many disk radii.
        near_field_other: Microbuffer: the same for elements of other parts than the receiver's.
        elevation_step: Microbuffer near field: one ray per this span of sine of elevation in the cells by the rim,
            at least 6 in every cell (``math.inf``: one ray per cell); see :class:`warp_ao.occlusion.DiskSettings`.
        emitter_side: ``"auto"``, ``"back"``, ``"front"`` or ``"both"``.
        samples: Rays per vertex for ``method="raytrace"``.
        seed: Random seed for ``method="raytrace"``.
        bent_normals: Also author ``primvars:bentNormal``.
        display_color: ``"ao"`` also authors ``primvars:displayColor`` as grey levels of the accessibility (on
            meshes whose input has no displayColor of its own, which is never replaced); ``"lighting"`` as the baked
            lighting (albedo times irradiance over pi, clamped; needs lights); ``"none"`` does not.
        lighting: ``"auto"`` also bakes direct, indirect and environment irradiance when the stage has UsdLux lights
            (:mod:`warp_ao.irradiance`: the disk transfer, or the path tracer with ``method="raytrace"``); ``"off"``.
        bounces: Indirect bounces, 0, 1 or 2 (default 1).
        indirect: How the disk method's first bounce sees what it gathers: ``"microbuffer"`` (default: through
            each vertex's microbuffer, in the accessibility's own walk) or ``"sum"`` (Bunnell's gather and shadow
            passes: faster, less accurate where surfaces meet); the second bounce is Bunnell's either way
            (:attr:`warp_ao.lights.LightingSettings.indirect`).
        direct: Author ``primvars:directIrradiance``.
        albedo: Override every mesh's albedo with this grey level.
        light_samples: Shadow rays per vertex for each area light (default 16).
        transfer: ``"sh2"`` (9 coefficients) or ``"sh3"`` (16) also authors ``primvars:shTransfer``, the
            per-vertex SH radiance transfer that ``warp-ao relight`` lights under any environment
            (:mod:`warp_ao.transfer`); None (default) does not.
        repair: Repair the asset's validation errors that a stronger layer can fix (a primvar reader's ``varname``
            authored as a token: the reader is replaced by a corrected sibling in the output layer).
        workers: Cores to use; default every core. With a Dask scheduler: the LocalCluster's worker count.
        parallel: ``"frames"`` (chunks of frames in worker processes), ``"threads"`` (each launch sharded across
            threads) or ``"auto"`` (see :data:`PARALLEL_MODES`). Both give bitwise-identical values.
        chunk_size: Frames per chunk; default :func:`default_chunk_size`.
        chunk_output: Keep the chunk layers in this folder (default: a hidden folder beside the output, removed
            when the bake succeeds).
        resume: Reuse the complete, verified chunks of an interrupted bake with the same settings and input.
        scheduler: Run chunks as tasks on a Dask cluster: a scheduler address, or ``"local"`` for a LocalCluster
            of ``workers`` processes on this machine (needs ``pip install warp-ao[distributed]``).
        device: Warp device (``"cpu"``, ``"cuda:0"``).
        progress: Called as ``progress(frames_done, frame_count)`` as frames are written.
        audit: Vertices per audited frame of the bake's audit of its own error (:mod:`warp_ao.audit`: a ray-traced
            sample at the first, middle and last frames, recorded in ``customLayerData["warp_ao"]["audit"]`` and
            :attr:`BakeSummary.audit`); ``"auto"``: :func:`warp_ao.audit.default_vertices` (96 for a bake of 125k
            receiver-frames or more, fewer for shorter bakes, so the audit stays near 5% of the bake); None or
            ``"off"`` for none. Needs an output layer (a chunk-only farm job is
            not audited).
        target_error: A mean abs error to meet: the cheapest preset of :data:`warp_ao.audit.PRESETS` (or, with
            ``method="raytrace"``, ray count) that meets it at the audit's frames replaces the disk settings (or
            ``samples``); recorded as ``customLayerData["warp_ao"]["target_error"]``. In (0, 1].

    Returns:
        A :class:`BakeSummary`.

    Raises:
        InputError: Bad input (file, frames, mesh paths, influences, NaN/inf, scheduler, chunk folder), or worker
            processes that re-ran a script calling this outside ``if __name__ == "__main__":``; no output is left
            behind.
    """
    refuse_inside_worker()  # a spawned worker re-running an unguarded script: stop before it reads anything
    from warp_ao.usd.reader import StageReader
    from warp_ao.usd.writer import OutputLayer, check_output_path

    started = time.perf_counter()
    if output_path is None and chunk_output is None:
        raise InputError("give an output layer, a chunk folder, or both")
    if output_path is not None:
        check_output_path(output_path, input_path)
    if chunk_output is not None and Path(chunk_output).exists() and not Path(chunk_output).is_dir():
        raise InputError(f"chunk output {chunk_output} exists and is not a folder")
    if chunk_size is not None and chunk_size < 1:
        raise InputError(f"chunk size must be at least 1, got {chunk_size}")
    checked_device(device)
    from warp_ao.audit import check_audit, check_target_error

    audit = check_audit(audit)
    target_error = check_target_error(target_error)
    settings = (settings or DiskSettings()).updated(
        visibility=visibility,
        resolution=resolution,
        passes=passes,
        shadow_term=shadow_term,
        refine=refine,
        max_solid_angle=max_solid_angle,
        near_field=near_field,
        near_field_other=near_field_other,
        elevation_step=elevation_step,
        emitter_side=emitter_side,
    )
    if display_color not in DISPLAY_COLORS:
        raise InputError(f"unknown display color {display_color!r}; choose from {', '.join(DISPLAY_COLORS)}")
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if lighting not in LIGHTING_MODES:
        raise InputError(f"unknown lighting mode {lighting!r}; choose from {', '.join(LIGHTING_MODES)}")
    from warp_ao.lights import LightingSettings

    lighting_settings = LightingSettings().updated(
        bounces=bounces,
        indirect=indirect,
        direct=direct,
        albedo=albedo,
        light_samples=light_samples,
        samples=samples,
        seed=seed,
    )
    transfer_coefficient_count(transfer, method, settings)
    workers = workers or default_workers()
    job = BakeJob(
        input_path=str(Path(input_path).resolve()),
        meshes=tuple(meshes) if meshes else None,
        deinstance=deinstance,
        method=method,
        settings=settings,
        samples=samples,
        seed=seed,
        bent_normals=bent_normals,
        display_color=display_color,
        device=device,
        threads=workers,
        repair=repair,
        transfer=transfer,
    )
    pool = None
    try:
        reader = StageReader(input_path, mesh_paths=meshes, deinstance=deinstance)
        times = reader.frames(frames)
        scene = reader.scene
        lit = lighting == "auto" and bool(scene.light_paths)
        if display_color == "lighting" and not lit:
            raise InputError("--display-color lighting needs UsdLux lights in the stage (and lighting not off)")
        grouping_pose = reader.grouping_pose()
        choice = None
        if audit == "auto":
            from warp_ao.audit import default_vertices

            receivers = sum(m.point_count for m in scene.meshes if m.target)
            evaluations = 1 if all(m.is_static for m in scene.meshes) and not scene.lights_animated else len(times)
            audit = default_vertices(evaluations, receivers)
        if target_error is not None:
            from warp_ao.audit import AUDIT_VERTICES, choose_settings

            choice = choose_settings(
                reader, times, target_error, method=method, settings=settings, seed=seed,
                grouping_pose=grouping_pose, workers=workers, device=device, vertices=audit or AUDIT_VERTICES,
            )  # fmt: skip
            settings, samples = choice.settings, choice.samples or samples
            lighting_settings = lighting_settings.updated(samples=samples)
            job = dataclasses.replace(job, settings=settings, samples=samples)
        recorded = {
            "warp_ao_version": __version__,
            "method": method,
            "frames": frames or f"{times[0]:g}:{times[-1]:g}",
            "bent_normals": bent_normals,
            "display_color": display_color,
            "deinstance": deinstance,
        }
        if method == "disk":
            # JSON has no infinity: write it as the string "inf".
            recorded.update(
                {k: (v if not isinstance(v, float) or np.isfinite(v) else "inf") for k, v in asdict(settings).items()}
            )
        else:
            recorded.update(samples=samples, seed=seed)
        if transfer is not None:
            from warp_ao.transfer import CONVENTION, coefficient_count

            recorded["transfer"] = dict(order=transfer, coefficients=coefficient_count(transfer), **CONVENTION)
        if lit:
            recorded["lighting"] = {
                k: v for k, v in asdict(lighting_settings).items() if k not in ("samples", "seed", "ray_offset")
            }
            recorded["lights"] = scene.light_paths
        # Nothing moves in a fully static scene: one evaluation, written as the default value (no time samples).
        static = all(m.is_static for m in scene.meshes) and not (lit and scene.lights_animated)
        recorded["static"] = static
        if static:
            times = times[:1]
        if choice is not None:
            recorded["target_error"] = choice.record
        # Group by the stage's first frame, whatever frames this bake covers, so that farm chunks of one shot group
        # alike and combine into exactly what one serial bake writes.
        job = dataclasses.replace(
            job,
            lighting=lighting_settings if lit else None,
            grouping_pose=grouping_pose,
            static=static,
            input_stamp=input_stamp(input_path),
            recorded={k: v for k, v in recorded.items() if k not in ("frames", "target_error")},
        )
        auditor = None
        if audit is not None and output_path is not None:
            from warp_ao.audit import Audit

            auditor = Audit(
                reader, times, static=static, vertices=audit, grouping_pose=job.grouping_pose, workers=workers,
                device=device, references=choice.references if choice is not None else {},
            )  # fmt: skip
        mode = choose_parallel(
            parallel,
            workers=workers,
            frame_count=len(times),
            static=static,
            device=device,
            elements=scene.vertex_count,
        )
        if mode == "frames" and scheduler is None and workers >= 2:
            # Kernels are compiled (or loaded) here, once; then the worker processes start, each building its baker
            # from the kernel cache while this process builds its own.
            load_kernels(method, device=device, lighting=job.lighting is not None)
            pool = LocalPool(workers - 1, dataclasses.replace(job, threads=1), scene)
        size = chunk_size or default_chunk_size(len(times), workers if mode == "frames" or scheduler else 1)
        chunked = mode == "frames" or chunk_output is not None or resume or scheduler is not None
        if not chunked:
            layer = OutputLayer(output_path, input_path, scene, settings=recorded)
            try:
                fields = _bake_serial(job, reader, layer, times, chunk_size=size, progress=progress, audit=auditor)
            except BaseException:  # also a stop signal that lands before the frame loop's own clean-up is armed
                layer.discard()
                raise
        else:
            fields = run_chunked(
                dataclasses.replace(job, threads=1) if mode == "frames" or scheduler else job,
                reader,
                times,
                output_path=output_path,
                output_settings=recorded,
                chunk_output=chunk_output,
                chunk_size=size,
                resume=resume,
                scheduler=scheduler,
                workers=workers,
                pool=pool,
                progress=progress,
                audit=auditor,
            )
            pool = None  # run_chunked owns and stops it
            fields["parallel"] = "dask" if scheduler else mode
    finally:
        if pool is not None:
            pool.shutdown(terminate=True)
    frame_count = len(times)
    return BakeSummary(
        frame_count=frame_count,
        mesh_count=sum(1 for m in scene.meshes if m.target),
        element_count=scene.vertex_count,
        seconds=time.perf_counter() - started,
        method=method,
        occluding_only=sum(1 for m in scene.meshes if m.instance is not None and not m.target),
        frames_outside=0 if static else reader.frames_outside(times),
        stage_range=(scene.start_time_code, scene.end_time_code),
        audit=auditor.result if auditor is not None else None,
        target=choice.record if choice is not None else None,
        **fields,
    )


def _bake_serial(job: BakeJob, reader, layer, times, *, chunk_size: int, progress, audit=None) -> dict:
    """Every frame in this process (:func:`warp_ao.frames.run_frames`); the layer is saved every ``chunk_size``
    frames.

    With several threads (``job.threads``) on the CPU and at least two frames per thread, each thread bakes whole
    frames with a baker of its own (launches release the GIL), so skinning, elements and refit run in parallel too
    and no thread waits at the end of each frame's last launch; the frames are authored in order here. Otherwise
    one baker shards each launch across the threads. ``audit`` (a :class:`warp_ao.audit.Audit`) judges the written
    frames before the layer is finalized.

    Returns:
        The :class:`BakeSummary` fields of the frame loop: ``output_path``, ``seconds_per_frame``,
        ``stage_seconds``, ``held_frames``.
    """
    scene = reader.scene
    stage_seconds = {"pose": 0.0, "author": 0.0, "save": 0.0}
    workers = job.threads
    cpu = str(job.device).startswith("cpu")
    in_flight = workers if workers >= 2 and cpu and len(times) >= 2 * workers else 1
    if in_flight > 1:
        job = dataclasses.replace(job, threads=1)
    bakers: list[FrameBaker] = []
    try:
        # The first baker is built here; each further worker thread builds its own as it takes its first frame,
        # while the first thread's launches (which release the GIL) already run.
        bakers.append(job.baker(scene))
        prebuilt: queue.SimpleQueue[FrameBaker] = queue.SimpleQueue()
        prebuilt.put(bakers[0])
        own = threading.local()

        def bake_frame(pose) -> Baked:
            baker = getattr(own, "baker", None)
            if baker is None:
                try:
                    baker = prebuilt.get_nowait()
                except queue.Empty:
                    baker = job.baker(scene, template=bakers[0])
                    bakers.append(baker)
                own.baker = baker
            return job.bake(baker, pose)

        done = baked_since_save = 0

        def write(t: float, baked: Baked, held: bool, pose_seconds: float) -> None:
            nonlocal done, baked_since_save
            stage_seconds["pose"] += pose_seconds
            t0 = time.perf_counter()
            author(layer, baked.primvars, None if job.static else t)
            done += 1
            # Saved samples are file-backed: memory stays flat. Held frames share the arrays of the frame they hold
            # (no memory of their own) and do not count, so that a long hold is stored once, not once per save.
            baked_since_save += not held
            if baked_since_save == chunk_size and done < len(times):
                layer.save()
                baked_since_save = 0
            stage_seconds["author"] += time.perf_counter() - t0
            if progress is not None:
                progress(done, len(times))

        loop_start = time.perf_counter()
        pool = ThreadPoolExecutor(in_flight) if in_flight > 1 else None
        try:
            if pool is None:
                held_frames = run_frames(reader, times, lambda t, pose: finished(bake_frame(pose)), write)
            else:
                # One frame queued per thread beyond those running bounds the poses and results held here.
                submit = lambda t, pose: pool.submit(bake_frame, pose)  # noqa: E731
                held_frames = run_frames(reader, times, submit, write, window=2 * in_flight - 1)
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
        loop_seconds = time.perf_counter() - loop_start
        if audit is not None:
            audit(layer, template=bakers[0])  # judges what the layer holds; recorded before finalize
        t4 = time.perf_counter()
        layer.finalize(reader.path, repair=job.repair)
        written = layer.commit()
        stage_seconds["save"] = time.perf_counter() - t4
    except BaseException:
        layer.discard()
        raise
    finally:
        for baker in bakers:
            baker.close()
    for baker in bakers:
        for key, seconds in baker.stage_seconds.items():
            stage_seconds[key] = stage_seconds.get(key, 0.0) + seconds
    return {
        "output_path": str(written),
        "seconds_per_frame": loop_seconds / len(times),
        "stage_seconds": stage_seconds,
        "held_frames": held_frames,
    }

"""The frame loop: read a stage, compute accessibility per frame, write the output layer.

``read -> per frame: pose -> world points -> elements -> refit -> passes -> primvars -> commit``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from warp_ao._version import __version__
from warp_ao.geometry import SceneGeometry
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.parallel import default_workers
from warp_ao.scene import InputError, Scene

METHODS = ("disk", "raytrace", "embree")
"""Selectable methods: the disk hierarchy, ray tracing through a Warp BVH, or the same estimator through Embree
(the optional ``embreex`` package, for comparisons)."""

DISPLAY_COLORS = ("ao", "none")
"""What ``primvars:displayColor`` shows: the accessibility as grey, or nothing (not authored)."""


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
            ``save``.
    """

    output_path: str
    frame_count: int
    mesh_count: int
    element_count: int
    seconds: float
    seconds_per_frame: float
    method: str
    stage_seconds: dict[str, float] = field(default_factory=dict)

    def line(self) -> str:
        """One-line summary for the CLI."""
        return (
            f"baked {self.frame_count} frames of {self.mesh_count} meshes ({self.element_count:,} elements, "
            f"{self.method}) to {self.output_path} in {self.seconds:.1f} s: {self.seconds_per_frame:.3f} s per frame"
        )


class FrameBaker:
    """Per-frame accessibility for all target meshes of a scene.

    Args:
        scene: The scene.
        method: One of :data:`METHODS`.
        settings: Disk-method settings (``method="disk"``).
        samples: Rays per vertex (``method="raytrace"``).
        seed: Random seed of the ray tracer.
        workers: Threads each launch is sharded across; default every core.
        device: Warp device.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        method: str = "disk",
        settings: DiskSettings | None = None,
        samples: int = 256,
        seed: int = 0,
        workers: int | None = None,
        device: str = "cpu",
    ):
        if method not in METHODS:
            raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        if samples < 1:
            raise InputError(f"samples must be at least 1, got {samples}")
        self.scene = scene
        self.method = method
        self.samples = samples
        self.seed = seed
        self.device = device
        self.workers = workers or default_workers()
        self.geometry = SceneGeometry(scene, device=device)
        g = self.geometry
        target_ranges = [
            np.arange(g.mesh_vertex_start[i], g.mesh_vertex_start[i + 1])
            for i, m in enumerate(scene.meshes)
            if m.target
        ]
        self.target_meshes = [i for i, m in enumerate(scene.meshes) if m.target]
        receivers = np.concatenate(target_ranges) if target_ranges else np.zeros(0, dtype=np.int64)
        self.disk = DiskOcclusion(
            g.triangles,
            g.rest_points,
            g.mesh_vertex_start,
            receivers=receivers,
            settings=settings,
            workers=self.workers,
            device=device,
        )
        self._tracer = None
        self.stage_seconds = {"points": 0.0, "elements": 0.0, "occlusion": 0.0}

    def frame(self, pose) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Bake one frame.

        Args:
            pose: The frame's :class:`warp_ao.scene.FramePose`.

        Returns:
            Per target mesh: ``(mesh index, accessibility [point_count] in [0, 1], bent normal [point_count, 3])``.
        """
        t0 = time.perf_counter()
        points = self.geometry.update(pose)
        host_points = self.geometry.check_finite()
        t1 = time.perf_counter()
        self.disk.update(points)
        t2 = time.perf_counter()
        if self.method == "disk":
            accessibility, bent = self.disk.compute()
        else:
            accessibility, bent = self._raytrace(host_points)
        t3 = time.perf_counter()
        self.stage_seconds["points"] += t1 - t0
        self.stage_seconds["elements"] += t2 - t1
        self.stage_seconds["occlusion"] += t3 - t2
        out = []
        offset = 0
        for index in self.target_meshes:
            n = self.scene.meshes[index].point_count
            out.append((index, accessibility[offset : offset + n], bent[offset : offset + n]))
            offset += n
        return out

    def _raytrace(self, host_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._tracer is None:
            if self.method == "embree":
                from warp_ao.embree import EmbreeTracer

                self._tracer = EmbreeTracer(host_points, self.geometry.triangles)
            else:
                from warp_ao.raytrace import RayTracer

                self._tracer = RayTracer(host_points, self.geometry.triangles, device=self.device)
        else:
            self._tracer.update(host_points)
        position, normal, _ = self.disk.elements()
        receivers = self.disk.receivers
        return self._tracer.accessibility(
            position[receivers], normal[receivers], samples=self.samples, seed=self.seed, workers=self.workers
        )

    def close(self) -> None:
        """Release worker threads."""
        self.disk.close()


def bake(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike,
    *,
    frames: str | None = None,
    meshes: list[str] | None = None,
    method: str = "disk",
    settings: DiskSettings | None = None,
    passes: int | None = None,
    shadow_term: str | None = None,
    refine: float | None = None,
    max_solid_angle: float | None = None,
    near_field: float | None = None,
    emitter_side: str | None = None,
    samples: int = 256,
    seed: int = 0,
    bent_normals: bool = True,
    display_color: str = "ao",
    workers: int | None = None,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
) -> BakeSummary:
    """Bake accessibility (``primvars:ao``) and bent normals for an animated USD stage.

    The input is never modified: the output is a new layer that sublayers it and authors overs with one time
    sample per frame, written under a temporary name and renamed when complete.

    Args:
        input_path: Input USD file (``.usd``, ``.usda``, ``.usdc``, ``.usdz``).
        output_path: Output layer; ``.usdc``/``.usd`` is binary, ``.usda`` text.
        frames: USD frame spec (``"1:48"``, ``"101:109x2"``); default the stage's start to end in steps of 1.
        meshes: Prim paths to bake (meshes or their ancestors); default all. Every mesh occludes regardless.
        method: ``"disk"`` (the hierarchy of disk elements), ``"raytrace"`` (Warp rays) or ``"embree"`` (the same
            rays through Embree; needs ``pip install warp-ao[embree]``).
        settings: Every setting of the disk method (default :class:`DiskSettings()`); the options below, when
            given, override single fields of it.
        passes: Occlusion passes of the disk method.
        shadow_term: ``"form-factor"`` or ``"listing-14-1"``.
        refine: Descend into a group closer than this many bounding radii.
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_field: Use exact triangle form factors for elements closer than this many disk radii.
        emitter_side: ``"auto"``, ``"back"``, ``"front"`` or ``"both"``.
        samples: Rays per vertex for ``method="raytrace"``.
        seed: Random seed for ``method="raytrace"``.
        bent_normals: Also author ``primvars:bentNormal``.
        display_color: ``"ao"`` also authors ``primvars:displayColor`` as grey levels of the accessibility (on
            meshes whose input has no displayColor of its own, which is never replaced); ``"none"`` does not.
        workers: Threads per launch; default every core.
        device: Warp device (``"cpu"``, ``"cuda:0"``).
        progress: Called as ``progress(frames_done, frame_count)`` after each frame.

    Returns:
        A :class:`BakeSummary`.

    Raises:
        InputError: Bad input (file, frames, mesh paths, influences, NaN/inf); no output is left behind.
    """
    from warp_ao.usd.reader import StageReader
    from warp_ao.usd.writer import OutputLayer, check_output_path

    started = time.perf_counter()
    check_output_path(output_path, input_path)
    settings = (settings or DiskSettings()).updated(
        passes=passes,
        shadow_term=shadow_term,
        refine=refine,
        max_solid_angle=max_solid_angle,
        near_field=near_field,
        emitter_side=emitter_side,
    )
    if display_color not in DISPLAY_COLORS:
        raise InputError(f"unknown display color {display_color!r}; choose from {', '.join(DISPLAY_COLORS)}")
    reader = StageReader(input_path, mesh_paths=meshes)
    times = reader.frames(frames)
    scene = reader.scene
    baker = FrameBaker(
        scene, method=method, settings=settings, samples=samples, seed=seed, workers=workers, device=device
    )
    recorded = {
        "warp_ao_version": __version__,
        "method": method,
        "frames": frames or f"{times[0]:g}:{times[-1]:g}",
        "bent_normals": bent_normals,
        "display_color": display_color,
    }
    if method == "disk":
        # JSON has no infinity: write it as the string "inf".
        recorded.update(
            {k: (v if not isinstance(v, float) or np.isfinite(v) else "inf") for k, v in asdict(settings).items()}
        )
    else:
        recorded.update(samples=samples, seed=seed)
    # Nothing moves in a fully static scene: one evaluation, written as the default value (no time samples).
    static = all(m.is_static for m in scene.meshes)
    recorded["static"] = static
    layer = OutputLayer(output_path, input_path, scene, settings=recorded)
    stage_seconds = {"pose": 0.0, "author": 0.0, "save": 0.0}
    try:
        loop_start = time.perf_counter()
        for done, t in enumerate(times[:1] if static else times, start=1):
            t0 = time.perf_counter()
            pose = reader.pose(t)
            t1 = time.perf_counter()
            results = baker.frame(pose)
            t2 = time.perf_counter()
            when = None if static else t
            for index, accessibility, bent in results:
                path = scene.meshes[index].path
                layer.set_ao(path, when, accessibility)
                if bent_normals:
                    layer.set_bent_normal(path, when, bent)
                if display_color == "ao" and not scene.meshes[index].has_display_color:
                    layer.set_display_color(path, when, accessibility)
            t3 = time.perf_counter()
            stage_seconds["pose"] += t1 - t0
            stage_seconds["author"] += t3 - t2
            if progress is not None:
                progress(done, 1 if static else len(times))
        loop_seconds = time.perf_counter() - loop_start
        if static:
            times = times[:1]
        t4 = time.perf_counter()
        written = layer.commit()
        stage_seconds["save"] = time.perf_counter() - t4
    except BaseException:
        layer.discard()
        raise
    finally:
        baker.close()
    stage_seconds.update(baker.stage_seconds)
    return BakeSummary(
        output_path=str(written),
        frame_count=len(times),
        mesh_count=len(baker.target_meshes),
        element_count=scene.vertex_count,
        seconds=time.perf_counter() - started,
        seconds_per_frame=loop_seconds / len(times),
        method=method,
        stage_seconds=stage_seconds,
    )

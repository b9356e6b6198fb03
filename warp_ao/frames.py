"""The frame pipeline every runner shares: what a bake computes per frame, and the one loop over its frames.

``pose -> world points -> elements -> refit -> passes -> primvars -> author``:

* :class:`FrameBaker`: one frame's pose to the primvars to author.
* :class:`BakeJob`: what a bake computes (picklable, sent to worker processes and Dask tasks);
  :meth:`BakeJob.baker` builds its :class:`FrameBaker` and :meth:`BakeJob.bake` bakes one pose with it.
* :func:`run_frames`: the loop. It reads the poses in time order, hands each pose that moved to a bake function
  (this thread, worker threads, worker processes), gives a held frame (a pose equal bit for bit to the frame
  before it) that frame's values instead of baking it again, and writes the frames in time order. Serial bakes,
  farm jobs, Dask chunk tasks and the local worker processes' bakes all run it.

Held frames are written as time samples of their own, repeating the value of the frame they hold, rather than left
unauthored for USD to hold. A reader that asks USD for each frame's value (usdview, Hydra, Blender's importer) would
see the held value either way: USD holds the last sample past the end and, measured, interpolates two equal samples
to the same bits. But readers that take the authored samples as they are (``read_baked_primvar``, ``warp-ao info``,
``compare`` and ``report`` here; a script or exporter listing ``GetTimeSamples()``) would miss the held frames, and a
held bake would no longer have the samples of a bake without holding. Repeating keeps the output sample for sample
what baking every frame gives, and costs little: the writer hands the crate file the same array again, which it
stores once per save (:mod:`warp_ao.usd.writer`).

Nothing here imports ``pxr``: the local worker processes bake without USD.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field

import numpy as np

from warp_ao.geometry import SceneGeometry
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.parallel import default_workers
from warp_ao.scene import InputError, Scene

METHODS = ("disk", "raytrace", "embree")
"""Selectable methods: the disk hierarchy, ray tracing through a Warp BVH, or the same estimator through Embree
(the optional ``embreex`` package, for comparisons)."""

PRIMVARS = {
    "primvars:ao": ("float[]", "vertex"),
    "primvars:bentNormal": ("normal3f[]", "vertex"),
    "primvars:displayColor": ("color3f[]", "vertex"),
    "primvars:displayColor:indices": ("int[]", ""),
    "primvars:directIrradiance": ("color3f[]", "vertex"),
    "primvars:indirectIrradiance": ("color3f[]", "vertex"),
    "primvars:environmentIrradiance": ("color3f[]", "vertex"),
    "primvars:shTransfer": ("float[]", "vertex"),
}
"""Sdf value type name and interpolation of every primvar :meth:`FrameBaker.primvars` may return; a new output
adds its entry here and its array in :meth:`FrameBaker.primvars`."""

GREY_LEVELS = 256
"""The AO display colour is an indexed primvar: this many greys, authored once, and an index per vertex and frame
(which crate files compress to a byte or two, against 12 bytes for a colour)."""

GREY_PALETTE = np.repeat(np.linspace(0.0, 1.0, GREY_LEVELS, dtype=np.float32)[:, None], 3, axis=1)


class FrameBaker:
    """Per-frame accessibility for all target meshes of a scene.

    Args:
        scene: The scene.
        method: One of :data:`METHODS`.
        settings: Disk-method settings (``method="disk"``).
        samples: Rays per vertex (``method="raytrace"``).
        seed: Random seed of the ray tracer.
        lighting: Lighting settings; None bakes no lighting. Lighting needs lights in the scene
            (:attr:`Scene.light_paths`): the disk transfer for ``method="disk"``, the path tracer otherwise.
        grouping_pose: The :class:`warp_ao.scene.FramePose` whose world points the hierarchy groups and the
            welded parts are found in (the stage's first frame: :meth:`warp_ao.usd.reader.StageReader.grouping_pose`);
            None for the meshes' rest points. Posed points keep skinned copies of one character, which all rest in
            one place, apart.
        workers: Threads each launch is sharded across; default every core.
        device: Warp device.
        template: A baker of the same scene, method, settings and grouping pose whose host-side grouping this one
            shares instead of building it again (the further worker threads' bakers).
        transfer: ``"sh2"`` or ``"sh3"`` also computes the SH radiance transfer (:mod:`warp_ao.transfer`) from the
            microbuffer or the rays; None computes none.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        method: str = "disk",
        settings: DiskSettings | None = None,
        samples: int = 256,
        seed: int = 0,
        lighting=None,
        grouping_pose=None,
        workers: int | None = None,
        device: str = "cpu",
        template: FrameBaker | None = None,
        transfer: str | None = None,
    ):
        if method not in METHODS:
            raise InputError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        if samples < 1:
            raise InputError(f"samples must be at least 1, got {samples}")
        self.scene = scene
        self.method = method
        self.transfer_coefficients = transfer_coefficient_count(transfer, method, settings)
        self.last_transfer = None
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
        grouping_points = g.rest_points
        if grouping_pose is not None and template is None:
            g.update(grouping_pose)
            grouping_points = g.check_finite()
        self.disk = DiskOcclusion(
            g.triangles,
            grouping_points,
            g.mesh_vertex_start,
            receivers=receivers,
            settings=settings,
            workers=self.workers,
            device=device,
            template=template.disk if template is not None else None,
            transfer_coefficients=self.transfer_coefficients if method == "disk" else 0,
        )
        self._tracer = None
        self.stage_seconds = {"points": 0.0, "elements": 0.0, "occlusion": 0.0}
        self.lighting = None
        self._last = None
        if lighting is not None and scene.light_paths:
            from warp_ao.irradiance import LightingSolver, PathTracedLighting

            albedo = [m.albedo if m.albedo is not None else np.full((m.point_count, 3), 0.5) for m in scene.meshes]
            if method == "disk":
                self.lighting = LightingSolver(
                    g.triangles, self.disk, albedo, settings=lighting, workers=self.workers, device=device
                )
            else:
                self.lighting = PathTracedLighting(
                    g.triangles,
                    albedo,
                    receivers=receivers,
                    settings=lighting,
                    vertex_count=scene.vertex_count,
                    workers=self.workers,
                    device=device,
                )
            self.stage_seconds["lighting"] = 0.0
        # The disk method's lighting shares the accessibility's walk where it can (gathers_with_occlusion).
        self._lights_in_walk = method == "disk" and self.lighting is not None and self.lighting.gathers_with_occlusion
        self._lit = None

    def frame(self, pose) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Bake one frame.

        Args:
            pose: The frame's :class:`warp_ao.scene.FramePose`.

        Returns:
            Per target mesh: ``(mesh index, accessibility [point_count] in [0, 1], bent normal [point_count, 3])``.
        """
        t0 = time.perf_counter()
        points = self.geometry.update(pose)
        self.geometry.verify_finite()
        # The points stay on the device from skinning to the primvars; the tracers and the lighting take a host copy.
        needs_host = self.method != "disk" or self.lighting is not None
        host_points = self.geometry.host_points() if needs_host else None
        t1 = time.perf_counter()
        self.disk.update(points)
        t2 = time.perf_counter()
        self._lit = None
        if self.method == "disk":
            if self._lights_in_walk:
                # One walk for the accessibility and the first bounce (the same values as one after the other).
                accessibility, bent, self._lit = self.lighting.solve_with_occlusion(host_points, self._lights(pose))
                lighting_seconds = time.perf_counter() - t2 - self.lighting.stage_seconds["walk"]
                self.stage_seconds["lighting"] += lighting_seconds
                t2 += lighting_seconds  # the occlusion stage keeps the walk alone
            else:
                accessibility, bent = self.disk.compute()
            self.last_transfer = self.disk.transfer() if self.transfer_coefficients else None
        else:
            accessibility, bent = self._raytrace(host_points)
        t3 = time.perf_counter()
        self.stage_seconds["points"] += t1 - t0
        self.stage_seconds["elements"] += t2 - t1
        self.stage_seconds["occlusion"] += t3 - t2
        # The host points are None where nothing needs them (the disk method without lighting).
        self._last = (host_points, accessibility, bent)
        out = []
        offset = 0
        for index in self.target_meshes:
            n = self.scene.meshes[index].point_count
            out.append((index, accessibility[offset : offset + n], bent[offset : offset + n]))
            offset += n
        return out

    def primvars(
        self, pose, *, bent_normals: bool = True, display_color: str = "ao"
    ) -> dict[str, dict[str, np.ndarray]]:
        """Bake one frame into the primvars to author.

        Args:
            pose: The frame's :class:`warp_ao.scene.FramePose`.
            bent_normals: Include ``primvars:bentNormal``.
            display_color: ``"ao"`` includes ``primvars:displayColor`` (grey levels of the accessibility, [n, 3])
                on meshes without one of their own; ``"lighting"`` the baked lighting (albedo times the summed
                irradiance over pi, clamped to [0, 1]).

        Returns:
            Per target mesh prim path: {attribute name (a key of :data:`PRIMVARS`): float32 array, shape
            [point_count] or [point_count, 3]}. With lighting: ``primvars:directIrradiance`` (unless
            ``direct=False``), ``primvars:indirectIrradiance`` (with bounces) and ``primvars:environmentIrradiance``
            (with a DomeLight), colour per vertex in the stage's units of light.
        """
        per_mesh = self.frame(pose)
        lit = self._lighting(pose) if self.lighting is not None else None
        out = {}
        offset = 0
        for index, accessibility, bent in per_mesh:
            mesh = self.scene.meshes[index]
            n = mesh.point_count
            values = {"primvars:ao": accessibility}
            if self.last_transfer is not None:
                values["primvars:shTransfer"] = self.last_transfer[offset : offset + n]
            if bent_normals:
                values["primvars:bentNormal"] = bent
            total = None
            if lit is not None:
                settings = self.lighting.settings
                for name, array in lit.items():
                    if name == "directIrradiance" and not settings.direct:
                        continue
                    if name == "indirectIrradiance" and settings.bounces == 0:
                        continue
                    part = np.ascontiguousarray(array[offset : offset + n], dtype=np.float32)
                    total = part.copy() if total is None else total + part
                    values[f"primvars:{name}"] = part
            if not mesh.has_display_color:
                if display_color == "ao":
                    levels = np.rint(np.clip(accessibility, 0.0, 1.0) * (GREY_LEVELS - 1)).astype(np.int32)
                    values["primvars:displayColor"] = GREY_PALETTE
                    values["primvars:displayColor:indices"] = levels
                elif display_color == "lighting" and total is not None:
                    albedo = mesh.albedo if mesh.albedo is not None else np.full((n, 3), 0.5, dtype=np.float32)
                    values["primvars:displayColor"] = np.clip(albedo * total / np.pi, 0.0, 1.0).astype(np.float32)
            out[mesh.path] = values
            offset += n
        return out

    def _lights(self, pose) -> list:
        """The frame's lights, moved into the points' frame (world minus the origin)."""
        origin = self.geometry.origin
        return [dataclasses.replace(light, position=light.position - origin) for light in pose.lights]

    def _lighting(self, pose) -> dict[str, np.ndarray]:
        """This frame's lighting of the receivers (after :meth:`frame`)."""
        if self._lit is not None:
            lit, self._lit = self._lit, None
            return lit
        t0 = time.perf_counter()
        host_points, accessibility, bent = self._last
        lit = self.lighting.solve(host_points, accessibility, bent, self._lights(pose))
        self.stage_seconds["lighting"] += time.perf_counter() - t0
        return lit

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
        steps = self.disk.surface_steps()
        if self.transfer_coefficients:
            accessibility, bent, self.last_transfer = self._tracer.transfer(
                position[receivers],
                normal[receivers],
                coefficients=self.transfer_coefficients,
                samples=self.samples,
                seed=self.seed,
                workers=self.workers,
                ray_offset=self.disk.ray_offset,
                receiver_steps=steps[receivers],
            )
            return accessibility, bent
        return self._tracer.accessibility(
            position[receivers],
            normal[receivers],
            samples=self.samples,
            seed=self.seed,
            workers=self.workers,
            # The disk method's offset (from the grouping pose, the same every frame): both methods then start their
            # rays from the same points, so a receiver that touches another part finds itself on the same side.
            ray_offset=self.disk.ray_offset,
            receiver_steps=steps[receivers],
        )

    def close(self) -> None:
        """Release worker threads."""
        self.disk.close()
        if self.lighting is not None and hasattr(self.lighting, "close"):
            self.lighting.close()


def transfer_coefficient_count(transfer: str | None, method: str, settings: DiskSettings | None) -> int:
    """Coefficients per vertex of the transfer a baker computes (0 for none), or an InputError where its method
    cannot compute one (the Embree tracer, the disk method's sum of shadow terms)."""
    if transfer is None:
        return 0
    from warp_ao.transfer import coefficient_count

    count = coefficient_count(transfer)
    if method == "embree" or (method == "disk" and (settings or DiskSettings()).visibility != "microbuffer"):
        raise InputError("--transfer needs the microbuffer (the default) or --method raytrace")
    return count


def author(layer, primvars: dict[str, dict[str, np.ndarray]], time: float | None) -> None:
    """Author one frame's :meth:`FrameBaker.primvars` into an output layer at ``time`` (None: default values)."""
    for prim_path, values in primvars.items():
        indexed = {name[: -len(":indices")] for name in values if name.endswith(":indices")}
        for name, array in values.items():
            sdf_type, interpolation = PRIMVARS[name]
            # An indexed primvar's values (a fixed palette) are its default; its indices carry the frames (and a
            # default too, so that the primvar is complete at the default time as well).
            layer.set_primvar(prim_path, name, sdf_type, interpolation, None if name in indexed else time, array)
            if name.endswith(":indices") and time is not None:
                layer.set_primvar(prim_path, name, sdf_type, interpolation, None, array)


@dataclass(frozen=True)
class BakeJob:
    """What one bake computes, for every runner (picklable: sent to worker processes and with every Dask task).

    Attributes:
        input_path: Absolute path of the input stage (every worker must see it).
        meshes: Prim paths to bake, or None for all.
        deinstance: Also bake meshes inside native instances (see :func:`warp_ao.bake.bake`).
        method, settings, samples, seed, device, lighting, grouping_pose: As for :class:`FrameBaker`.
        bent_normals, display_color: As for :meth:`FrameBaker.primvars`.
        transfer: As for :class:`FrameBaker`.
        threads: Threads each launch is sharded across (:class:`FrameBaker`'s ``workers``).
        recorded: The recorded settings (without the frame range); their hash identifies the bake's chunks. Known
            only once the stage is read: a pool's warm-up job leaves it empty (the :attr:`key` ignores it).
        static: True for a fully static scene (one chunk of default values).
        input_stamp: The input's size and modification time (:func:`warp_ao.distribute.input_stamp`): a worker
            that kept a reader of an older version of the file reads it again.
    """

    input_path: str
    meshes: tuple[str, ...] | None
    method: str
    settings: DiskSettings
    samples: int
    seed: int
    bent_normals: bool
    display_color: str
    device: str
    threads: int
    deinstance: bool = False
    lighting: object = None
    grouping_pose: object = field(default=None, compare=False)
    repair: bool = True
    recorded: dict = field(default_factory=dict, compare=False)
    static: bool = False
    input_stamp: tuple[int, int] = (0, 0)
    transfer: str | None = None

    @property
    def key(self) -> str:
        """Identifies the reader and baker a worker may reuse across chunks."""
        text = json.dumps(
            [self.input_path, self.input_stamp, self.meshes, self.deinstance, self.method, asdict(self.settings),
             self.samples, self.seed, self.device, self.threads, str(self.lighting), self.transfer],
            sort_keys=True,
            default=str,
        )  # fmt: skip
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def baker(self, scene: Scene, *, template: FrameBaker | None = None) -> FrameBaker:
        """The job's :class:`FrameBaker` for ``scene`` (sharing ``template``'s grouping, see :class:`FrameBaker`)."""
        return FrameBaker(
            scene,
            method=self.method,
            settings=self.settings,
            samples=self.samples,
            seed=self.seed,
            lighting=self.lighting,
            grouping_pose=self.grouping_pose,
            workers=self.threads,
            device=self.device,
            template=template,
            transfer=self.transfer,
        )

    def bake(self, baker: FrameBaker, pose) -> Baked:
        """Bake one pose with the job's :meth:`baker`: the per-frame step of every runner."""
        t0 = time.perf_counter()
        primvars = baker.primvars(pose, bent_normals=self.bent_normals, display_color=self.display_color)
        return Baked(primvars, {"bake": time.perf_counter() - t0})


def same_pose(a, b) -> bool:
    """True when two frame poses (or any of their parts) are equal bit for bit: the same types, array shapes,
    dtypes and bytes (``-0.0`` differs from ``0.0``, and a NaN equals only the same NaN).

    Args:
        a, b: :class:`warp_ao.scene.FramePose` s, or the arrays, lights, lists and numbers they hold.
    """
    if a is b:
        return True
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if dataclasses.is_dataclass(a):
        return all(same_pose(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_pose(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_pose(a[k], b[k]) for k in a)
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, np.generic):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    return a == b


@dataclass
class Baked:
    """One baked frame, as a bake function returns it.

    Attributes:
        primvars: :meth:`FrameBaker.primvars`.
        seconds: Seconds it took, by stage (``{"bake": s}``).
        report: A worker process's start-up report, from the first frame it bakes; None otherwise.
    """

    primvars: dict
    seconds: dict = field(default_factory=dict)
    report: dict | None = None


def finished(baked: Baked) -> Future:
    """A future that already holds ``baked`` (a frame baked in the calling thread)."""
    future: Future = Future()
    future.set_result(baked)
    return future


def run_frames(
    reader,
    times: Iterable[float],
    submit: Callable[[float, object], Future],
    write: Callable[[float, Baked, bool, float], None],
    *,
    window: int = 1,
    wait: Callable[[Future], Baked] | None = None,
) -> int:
    """The frame loop: read each pose in time order, bake the frames that move, write every frame in time order.

    A frame whose pose equals the frame before it bit for bit (:func:`same_pose`: points, transforms, visibility,
    lights) is held: it gets that frame's values instead of being baked again. Held frames are written as their
    own time samples, like every other frame (see :func:`author`), so the output is the same as baking them.

    Args:
        reader: Gives ``reader.pose(t)`` (:class:`warp_ao.usd.reader.StageReader`).
        times: Time codes, in the order to write them.
        submit: Starts baking a pose: ``submit(t, pose)`` returns a future of its :class:`Baked`.
        write: Called as ``write(t, baked, held, pose_seconds)`` in the order of ``times``.
        window: Frames submitted ahead of the oldest frame not yet written (bounds the poses and results held).
        wait: Gets a future's :class:`Baked` (default ``future.result()``): a runner that re-submits the frames
            of a broken worker pool waits through it.

    Returns:
        The number of held frames.
    """
    wait = wait or (lambda future: future.result())
    pending: deque[tuple[float, Future, bool, float]] = deque()
    previous = source = None
    held_frames = 0
    try:
        for t in times:
            t0 = time.perf_counter()
            pose = reader.pose(t)
            pose_seconds = time.perf_counter() - t0
            held = source is not None and same_pose(pose, previous)
            if held:
                held_frames += 1
            else:
                source = submit(t, pose)
            previous = pose
            pending.append((t, source, held, pose_seconds))
            while len(pending) > window:
                t_old, future, was_held, seconds = pending.popleft()
                write(t_old, wait(future), was_held, seconds)
        while pending:
            t_old, future, was_held, seconds = pending.popleft()
            write(t_old, wait(future), was_held, seconds)
    except BaseException:
        for _, future, _, _ in pending:
            future.cancel()
        raise
    return held_frames

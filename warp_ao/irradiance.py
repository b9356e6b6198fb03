"""Direct, indirect and environment lighting from UsdLux lights, per frame, with the disk method or path tracing.

:class:`LightingSolver` is the disk method (Bunnell, GPU Gems 2 ch. 14): direct light from every light with shadow
rays through a ``wp.Mesh`` BVH, then per bounce a gather pass that distributes the reflected light over the element
hierarchy of a :class:`warp_ao.occlusion.DiskOcclusion` and a shadow pass that subtracts what back-facing elements
block; environment light is ``accessibility`` times the dome's cosine-convolved radiance in the bent normal's
direction. :class:`PathTracedLighting` is the reference: the same quantities from cosine-weighted paths. Both return
``{"directIrradiance", "indirectIrradiance"[, "environmentIrradiance"]}`` per receiver.

Units: irradiance in the stage's units of light (``intensity * 2^exposure``, W/m^2-like); positions and distances in
stage units, so a point light's ``1 / d^2`` uses stage-unit distances (``metersPerUnit`` does not rescale UsdLux
lights). Lights and points are both world space minus the frame loop's float64 ``origin``.

Dome light is not bounced: ``indirectIrradiance`` is the reflected light of the other lights.
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

from warp_ao.adjacency import vertex_triangle_table
from warp_ao.kernels import lighting as lighting_kernels
from warp_ao.kernels import pathtrace as pathtrace_kernels
from warp_ao.kernels import surface_steps as surface_steps_kernels
from warp_ao.lights import (  # noqa: F401 (re-exported: the lighting API in one module)
    DEFAULT_ALBEDO,
    Light,
    LightingSettings,
    dome_sh,
    latlong_directions,
    load_latlong,
    sh_basis,
)
from warp_ao.parallel import default_workers, run_sharded
from warp_ao.raytrace import DEFAULT_RELATIVE_RAY_OFFSET, RayTracer, stratification_rows
from warp_ao.scene import InputError

LIGHT_KINDS = {
    "distant": lighting_kernels.LIGHT_DISTANT,
    "point": lighting_kernels.LIGHT_POINT,
    "sphere": lighting_kernels.LIGHT_SPHERE,
    "rect": lighting_kernels.LIGHT_RECT,
    "disk": lighting_kernels.LIGHT_DISK,
}


def pack_lights(lights: list[Light], device: str = "cpu") -> lighting_kernels.Lights:
    """The non-dome lights as the kernels' :class:`warp_ao.kernels.lighting.Lights`, each field of shape
    [light_count]."""
    lights = [light for light in lights if light.kind != "dome"]
    for light in lights:
        if light.kind not in LIGHT_KINDS:
            raise InputError(f"light {light.path}: unknown kind {light.kind!r}")
        light.validate()

    def vec(name):
        values = [np.asarray(getattr(light, name), dtype=np.float32).reshape(3) for light in lights]
        return wp.array(np.array(values, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)

    def floats(values):
        return wp.array(np.array(values, dtype=np.float32), dtype=wp.float32, device=device)

    packed = lighting_kernels.Lights()
    kinds = np.array([int(LIGHT_KINDS[light.kind]) for light in lights], dtype=np.int32)
    packed.kind = wp.array(kinds, dtype=wp.int32, device=device)
    packed.position = vec("position")
    packed.direction = vec("direction")
    packed.axis_u = vec("axis_u")
    packed.axis_v = vec("axis_v")
    packed.radius = floats([light.radius for light in lights])
    packed.cos_half = floats(
        [math.cos(math.radians(0.5 * light.angle)) if light.kind == "distant" else 1.0 for light in lights]
    )
    packed.color = vec("color")
    return packed


def _albedo_array(albedo, vertex_count: int, settings: LightingSettings) -> np.ndarray:
    if settings.albedo is not None:
        value = np.broadcast_to(np.asarray(settings.albedo, dtype=np.float32), (3,))
        return np.ascontiguousarray(np.broadcast_to(value, (vertex_count, 3)), dtype=np.float32)
    if albedo is None:
        return np.full((vertex_count, 3), DEFAULT_ALBEDO, dtype=np.float32)
    if isinstance(albedo, (list, tuple)):
        for k, a in enumerate(albedo):
            if not np.isfinite(a).all():
                raise InputError(f"the albedo of mesh {k} is not finite (a NaN displayColor or diffuseColor)")
        albedo = np.concatenate([np.asarray(a, dtype=np.float32).reshape(-1, 3) for a in albedo])
    albedo = np.asarray(albedo, dtype=np.float32).reshape(-1, 3)
    if not np.isfinite(albedo).all():
        raise InputError("albedo is not finite (a NaN displayColor or diffuseColor)")
    if len(albedo) != vertex_count:
        raise InputError(f"albedo has {len(albedo)} rows for {vertex_count} vertices")
    return np.ascontiguousarray(albedo)


def _ray_offset(settings: LightingSettings, points: np.ndarray) -> float:
    if settings.ray_offset is not None:
        return float(settings.ray_offset)
    if len(points) == 0:
        return 0.0
    return DEFAULT_RELATIVE_RAY_OFFSET * float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def _dome(lights: list[Light]) -> Light | None:
    domes = [light for light in lights if light.kind == "dome"]
    for dome in domes:
        if dome.texture_error is not None:
            raise InputError(
                f"light {dome.path}: {dome.texture_error}; lighting needs it (--lighting off bakes ambient occlusion "
                "alone)"
            )
    if len(domes) > 1:
        # Several domes add up; a constant-colour sum is exact, textured ones are summed in SH.
        total = dataclasses.replace(domes[0])
        total.color = np.ones(3)
        total.texture = None
        total.sh = sum(dome_sh(d).astype(np.float64) for d in domes)
        return total
    return domes[0] if domes else None


class LightingSolver:
    """Disk-method lighting for one scene, per frame.

    Built once per scene from what the frame loop has; :meth:`solve` runs after the disk's
    :meth:`~warp_ao.occlusion.DiskOcclusion.update` for the frame (it reads the refitted hierarchy).

    Args:
        triangles: Triangles of all meshes in concatenated vertex indices, int32, shape [triangle_count, 3]
            (``SceneGeometry.triangles``).
        disk: The scene's :class:`warp_ao.occlusion.DiskOcclusion` (its hierarchy, elements and receivers).
        albedo: Per-vertex albedo, float32 [vertex_count, 3], or a list of per-mesh [point_count, 3] arrays (from
            :func:`warp_ao.usd.materials.read_albedo`); None for 0.5.
        settings: Lighting settings.
        tracer: A :class:`warp_ao.raytrace.RayTracer` over the same triangles to reuse for shadow rays; default
            one of its own, kept up to date by :meth:`solve`.
        workers: Threads a launch is sharded across; default every core.
        device: Warp device.
    """

    def __init__(
        self,
        triangles: np.ndarray,
        disk,
        albedo=None,
        *,
        settings: LightingSettings | None = None,
        tracer: RayTracer | None = None,
        workers: int | None = None,
        device: str = "cpu",
    ):
        self.settings = settings or LightingSettings()
        self.settings.validate()
        self.device = device
        self.workers = workers or default_workers()
        self.disk = disk
        self.triangles = np.ascontiguousarray(np.asarray(triangles, dtype=np.int32).reshape(-1, 3))
        h = disk.hierarchy
        n = disk.vertex_count
        self.vertex_count = n
        self.receivers = np.asarray(disk.receivers, dtype=np.int64)
        self._own_tracer = tracer is None
        self.tracer = tracer
        with wp.ScopedDevice(device):
            self._albedo = wp.array(_albedo_array(albedo, n, self.settings), dtype=wp.vec3)
            self._ones = wp.array(np.ones((n, 3), dtype=np.float32), dtype=wp.vec3)
            self._vertex_node = wp.array(h.vertex_node, dtype=wp.int32)
            self._node_skip = wp.array(h.node_skip, dtype=wp.int32)
            self._levels = [wp.array(level, dtype=wp.int32) for level in h.levels]
            self._node_value = wp.zeros(h.node_count, dtype=wp.vec3)
            self._positions = wp.zeros(n, dtype=wp.vec3)
            self._normals = wp.zeros(n, dtype=wp.vec3)
            self._direct = wp.zeros(n, dtype=wp.vec3)
            self._gathered = wp.zeros(n, dtype=wp.vec3)
            self._blocked = wp.zeros(n, dtype=wp.vec3)
            self._bounce = wp.zeros(n, dtype=wp.vec3)
        for module in (lighting_kernels,):
            wp.load_module(module, device=device)
        self._pool = ThreadPoolExecutor(self.workers) if self.workers > 1 else None
        #: Seconds of the last :meth:`solve` per stage (``direct``, ``bounces``, ``environment``).
        self.stage_seconds: dict[str, float] = {}

    def close(self) -> None:
        """Stop the worker threads."""
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown()
            self._pool = None

    def __del__(self):
        self.close()

    def _sharded(self, launch, count: int) -> None:
        run_sharded(launch, count, workers=self.workers, device=self.device, pool=self._pool)

    def _bounce_from(self, albedo: wp.array, source: wp.array, out: wp.array, *, first: bool) -> None:
        """One bounce: ``out`` = light reflected once by every element lit by ``source``. The ``first`` bounce (of
        the direct light) through the microbuffer's visibility with ``settings.indirect`` ``"microbuffer"``; with
        ``"sum"``, and for the second bounce either way, Bunnell's gather, then shadow passes. (The second bounce is
        a tenth of the light and smoother: through the microbuffer it measured no more accurate, at ten times the
        time; docs/measurements.md.)"""
        d = self.disk
        s = self.settings
        k = lighting_kernels
        if s.indirect == "microbuffer" and first:
            # What each vertex's microbuffer cells see of the direct light: visibility and light in one walk.
            d.gather(source, out, albedo=albedo)
            return

        def run(mode, value_source, multiplier, target):
            k.refit_values(
                self._levels,
                self._node_skip,
                self._vertex_node,
                d.node_area,
                multiplier,
                value_source,
                self._node_value,
                device=self.device,
            )

            nodes, surface = d.walk_arrays()

            def launch(first, count):
                k.gather(
                    nodes,
                    surface,
                    self._node_value,
                    target,
                    mode=mode,
                    refine=s.refine,
                    near_field=s.near_field,
                    first=first,
                    count=count,
                    device=self.device,
                )

            self._sharded(launch, self.vertex_count)

        run(k.GATHER_EMITTED, source, albedo, self._gathered)
        if s.shadow_passes == 0:
            wp.copy(out, self._gathered)
            return
        # The light a back-facing element blocks is what its front side gathers; refine it pass by pass.
        passing = self._gathered
        for _ in range(s.shadow_passes):
            run(k.GATHER_BLOCKED, passing, self._ones, self._blocked)
            k.subtract(self._gathered, self._blocked, out, device=self.device)
            passing = out

    def solve(self, points, accessibility, bent_normal, lights: list[Light]) -> dict[str, np.ndarray]:
        """Lighting of the receivers for one frame.

        Args:
            points: This frame's vertex positions (world minus origin, stage units), float32 [vertex_count, 3] or a
                vec3 ``wp.array``; the disk must already be updated to them.
            accessibility: Per-receiver accessibility in [0, 1], shape [receiver_count] (for the dome).
            bent_normal: Per-receiver unit bent normals, shape [receiver_count, 3] (for a textured dome).
            lights: This frame's lights (:meth:`warp_ao.usd.lux.LightReader.lights`, same origin as the points).

        Returns:
            ``{"directIrradiance", "indirectIrradiance"}`` and, with a DomeLight, ``"environmentIrradiance"``: per
            receiver, float32, shape [receiver_count, 3]. ``directIrradiance`` is absent when
            ``settings.direct`` is off; ``indirectIrradiance`` is zero for ``bounces=0``.
        """
        t0 = time.perf_counter()
        self._direct_light(points, lights)
        t1 = time.perf_counter()
        if self.settings.bounces >= 1:
            self._bounce_from(self._albedo, self._direct, self._bounce, first=True)
        return self._after_first_bounce(accessibility, bent_normal, lights, t1 - t0, t1)

    @property
    def gathers_with_occlusion(self) -> bool:
        """Whether :meth:`solve_with_occlusion` gathers the first bounce in the accessibility's own walk (the
        microbuffer gather with a bounce, on a disk that walks every vertex); else it runs them one after another."""
        return self.settings.indirect == "microbuffer" and self.settings.bounces >= 1 and self.disk.gathers_in_walk

    def solve_with_occlusion(self, points, lights: list[Light]) -> tuple[np.ndarray, np.ndarray, dict]:
        """The disk's accessibility and this frame's lighting together: direct light first, then one microbuffer
        walk that yields the accessibility and the first bounce at once (:attr:`gathers_with_occlusion`), then the
        rest. The values are those of ``disk.compute()`` followed by :meth:`solve`, bit for bit.

        Args:
            points: As for :meth:`solve`; the disk must already be updated to them.
            lights: As for :meth:`solve`.

        Returns:
            ``(accessibility, bent_normal, lighting)``: :meth:`warp_ao.occlusion.DiskOcclusion.compute`'s two
            arrays and :meth:`solve`'s dictionary. ``stage_seconds`` gains ``"walk"``, the shared walk's seconds.
        """
        if not self.gathers_with_occlusion:
            t0 = time.perf_counter()
            accessibility, bent = self.disk.compute()
            walk = time.perf_counter() - t0
            result = self.solve(points, accessibility, bent, lights)
            self.stage_seconds["walk"] = walk
            return accessibility, bent, result
        t0 = time.perf_counter()
        self._direct_light(points, lights)
        t1 = time.perf_counter()
        accessibility, bent = self.disk.compute(gather=(self._direct, self._bounce, self._albedo))
        t2 = time.perf_counter()
        result = self._after_first_bounce(accessibility, bent, lights, t1 - t0, t2)
        self.stage_seconds["walk"] = t2 - t1
        return accessibility, bent, result

    def _direct_light(self, points, lights: list[Light]) -> None:
        """This frame's direct irradiance at every vertex, into ``self._direct`` (BVH refit, shadow rays)."""
        host = points.numpy() if isinstance(points, wp.array) else np.asarray(points, dtype=np.float32)
        host = np.ascontiguousarray(host.reshape(-1, 3), dtype=np.float32)
        s = self.settings
        if self.tracer is None:
            self.tracer = RayTracer(host, self.triangles, device=self.device)
        elif self._own_tracer:
            self.tracer.update(host)
        d = self.disk
        # Element positions and normals in vertex order.
        self._positions.assign(d.node_position.numpy()[d.hierarchy.vertex_node])
        self._normals.assign(d.node_normal.numpy()[d.hierarchy.vertex_node])
        offset = _ray_offset(s, host)
        # The disk's own steps, on the device (this frame's update refilled them).
        steps = d.walk_arrays()[1].vertex_step
        packed = pack_lights(lights, self.device)
        rows = stratification_rows(s.light_samples)
        if packed.kind.shape[0] == 0 or self.tracer.mesh is None:
            self._direct.zero_()
            return
        mesh_id = self.tracer.mesh.id

        def launch(first, count):
            lighting_kernels.direct(
                mesh_id,
                self._positions,
                self._normals,
                packed,
                self._direct,
                samples=s.light_samples,
                rows=rows,
                seed=s.seed,
                ray_offset=offset,
                steps=steps,
                first=first,
                count=count,
                device=self.device,
            )

        self._sharded(launch, self.vertex_count)

    def _after_first_bounce(
        self, accessibility, bent_normal, lights, direct_seconds: float, bounce_start: float
    ) -> dict[str, np.ndarray]:
        """The result once ``self._direct`` and (with bounces) the first bounce in ``self._bounce`` are in: the
        second bounce, the dome, and ``stage_seconds`` (``"bounces"`` counted from the ``perf_counter`` time
        ``bounce_start``)."""
        s = self.settings
        receivers = self.receivers
        result: dict[str, np.ndarray] = {}
        if s.direct:
            result["directIrradiance"] = self._direct.numpy()[receivers].copy()
        indirect = np.zeros((len(receivers), 3), dtype=np.float32)
        if s.bounces >= 1:
            first = self._bounce.numpy().copy()
            indirect += first[receivers]
            if s.bounces >= 2:
                source = wp.array(first, dtype=wp.vec3, device=self.device)
                self._bounce_from(self._albedo, source, self._bounce, first=False)
                indirect += self._bounce.numpy()[receivers]
        result["indirectIrradiance"] = indirect
        t2 = time.perf_counter()
        dome = _dome(lights)
        if dome is not None:
            sh = getattr(dome, "sh", None)
            sh = dome_sh(dome) if sh is None else sh
            out = wp.zeros(len(receivers), dtype=wp.vec3, device=self.device)
            lighting_kernels.environment(
                wp.array(np.asarray(accessibility, dtype=np.float32).reshape(-1), dtype=wp.float32, device=self.device),
                wp.array(np.asarray(bent_normal, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=self.device),
                wp.array(np.asarray(sh, dtype=np.float32), dtype=wp.vec3, device=self.device),
                out,
                device=self.device,
            )
            result["environmentIrradiance"] = out.numpy().copy()
        self.stage_seconds = {
            "direct": direct_seconds,
            "bounces": t2 - bounce_start,
            "environment": time.perf_counter() - t2,
        }
        return result


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (zero where degenerate), as the disk elements define them, float32 [N, 3]."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    c = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, t[:, k], c)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0).astype(np.float32)


def surface_steps(points: np.ndarray, normals: np.ndarray, triangles: np.ndarray, device: str = "cpu") -> wp.array:
    """Every vertex's unit step along the surface into its own triangles, where ray origins also move
    (:func:`warp_ao.kernels.surface_steps.surface_step`, as :meth:`warp_ao.occlusion.DiskOcclusion.surface_steps`),
    vec3 ``wp.array`` of shape [vertex_count].

    Args:
        points: Vertex positions, float32 [vertex_count, 3].
        normals: Unit vertex normals, float32 [vertex_count, 3].
        triangles: Triangles, int32 [triangle_count, 3].
        device: Warp device.
    """
    count = len(points)
    start, ids = vertex_triangle_table(triangles, count)
    with wp.ScopedDevice(device):
        step = wp.zeros(count, dtype=wp.vec3)
        surface_steps_kernels.surface_steps(
            wp.array(np.arange(count, dtype=np.int32), dtype=wp.int32),
            wp.array(points, dtype=wp.vec3),
            wp.array(normals, dtype=wp.vec3),
            wp.array(np.ascontiguousarray(triangles, dtype=np.int32).reshape(-1), dtype=wp.int32),
            wp.array(start, dtype=wp.int32),
            wp.array(ids, dtype=wp.int32),
            step,
            device=device,
        )
    return step


class PathTracedLighting:
    """Path-traced reference lighting (also a method users may pick), with the solver's outputs.

    Args:
        triangles: Triangles in concatenated vertex indices, int32, shape [triangle_count, 3].
        albedo: Per-vertex albedo [vertex_count, 3] or a list of per-mesh arrays; None for 0.5.
        receivers: Vertices whose lighting is returned; default all.
        settings: Lighting settings (``samples``, ``reference_light_samples``, ``bounces``, ``seed``).
        vertex_count: Number of vertices (needed when ``albedo`` is None and ``receivers`` is given).
        workers: Threads; default every core.
        device: Warp device.
    """

    def __init__(
        self,
        triangles: np.ndarray,
        albedo=None,
        *,
        receivers: np.ndarray | None = None,
        settings: LightingSettings | None = None,
        vertex_count: int | None = None,
        workers: int | None = None,
        device: str = "cpu",
    ):
        self.settings = settings or LightingSettings()
        self.settings.validate()
        self.device = device
        self.workers = workers or default_workers()
        self.triangles = np.ascontiguousarray(np.asarray(triangles, dtype=np.int32).reshape(-1, 3))
        if vertex_count is None:
            vertex_count = int(self.triangles.max()) + 1 if self.triangles.size else 0
            if albedo is not None and not isinstance(albedo, (list, tuple)):
                vertex_count = len(np.asarray(albedo).reshape(-1, 3))
            elif isinstance(albedo, (list, tuple)):
                vertex_count = sum(len(np.asarray(a).reshape(-1, 3)) for a in albedo)
        self.vertex_count = vertex_count
        self.receivers = np.arange(vertex_count) if receivers is None else np.asarray(receivers, dtype=np.int64)
        self._albedo_host = _albedo_array(albedo, vertex_count, self.settings)
        with wp.ScopedDevice(device):
            self._albedo = wp.array(self._albedo_host, dtype=wp.vec3)
            self._triangles = wp.array(self.triangles.reshape(-1), dtype=wp.int32)
            self._receivers = wp.array(self.receivers.astype(np.int32), dtype=wp.int32)
        self.tracer: RayTracer | None = None
        wp.load_module(pathtrace_kernels, device=device)
        wp.load_module(lighting_kernels, device=device)
        self.stage_seconds: dict[str, float] = {}

    def solve(self, points, accessibility=None, bent_normal=None, lights: list[Light] = ()) -> dict[str, np.ndarray]:
        """Path-traced lighting of the receivers for one frame (``accessibility`` and ``bent_normal`` are unused:
        the paths find the dome themselves). Returns the same dictionary as :meth:`LightingSolver.solve`."""
        import time

        host = points.numpy() if isinstance(points, wp.array) else np.asarray(points, dtype=np.float32)
        host = np.ascontiguousarray(host.reshape(-1, 3), dtype=np.float32)
        if len(host) != self.vertex_count:
            raise InputError(f"expected {self.vertex_count} points, got {len(host)}")
        s = self.settings
        t0 = time.perf_counter()
        if self.tracer is None:
            self.tracer = RayTracer(host, self.triangles, device=self.device, rebuild=True)
        else:
            self.tracer.update(host)
        device = self.device
        normals = vertex_normals(host, self.triangles)
        steps = surface_steps(host, normals, self.triangles, device)
        offset = _ray_offset(s, host)
        packed = pack_lights(list(lights), device)
        count = len(self.receivers)
        with wp.ScopedDevice(device):
            points_wp = wp.array(host, dtype=wp.vec3)
            normals_wp = wp.array(normals, dtype=wp.vec3)
            positions = wp.array(host[self.receivers], dtype=wp.vec3)
            receiver_normals = wp.array(normals[self.receivers], dtype=wp.vec3)
            receiver_steps = wp.array(steps.numpy()[self.receivers], dtype=wp.vec3)
            direct = wp.zeros(count, dtype=wp.vec3)
            bounce1 = wp.zeros(count, dtype=wp.vec3)
            bounce2 = wp.zeros(count, dtype=wp.vec3)
            environment = wp.zeros(count, dtype=wp.vec3)
        mesh = self.tracer.mesh
        result: dict[str, np.ndarray] = {}
        if mesh is None:
            return result
        rows = stratification_rows(s.reference_light_samples)
        if packed.kind.shape[0] > 0:

            def launch_direct(first, n):
                lighting_kernels.direct(
                    mesh.id,
                    positions,
                    receiver_normals,
                    packed,
                    direct,
                    samples=s.reference_light_samples,
                    rows=rows,
                    seed=s.seed,
                    ray_offset=offset,
                    steps=receiver_steps,
                    first=first,
                    count=n,
                    device=device,
                )

            run_sharded(launch_direct, count, workers=self.workers, device=device, chunks_per_worker=16)
        t1 = time.perf_counter()
        dome = _dome(list(lights))
        dome_args = self._dome_args(dome)
        bounces = s.bounces if packed.kind.shape[0] > 0 else 0
        if bounces > 0 or dome is not None:
            path_rows = stratification_rows(s.samples)

            def launch(first, n):
                pathtrace_kernels.pathtrace(
                    mesh.id,
                    points_wp,
                    self._triangles,
                    normals_wp,
                    self._albedo,
                    self._receivers,
                    packed,
                    dome_args,
                    bounce1,
                    bounce2,
                    environment,
                    bounces=bounces,
                    samples=s.samples,
                    rows=path_rows,
                    seed=s.seed,
                    ray_offset=offset,
                    vertex_step=steps,
                    first=first,
                    count=n,
                    device=device,
                )

            run_sharded(launch, count, workers=self.workers, device=device, chunks_per_worker=16)
        if s.direct:
            result["directIrradiance"] = direct.numpy().copy()
        #: Separate bounces of the last solve, for comparisons, shape [receiver_count, 3] each.
        self.bounces = (bounce1.numpy().copy(), bounce2.numpy().copy())
        result["indirectIrradiance"] = self.bounces[0] + self.bounces[1]
        if dome is not None:
            result["environmentIrradiance"] = environment.numpy().copy()
        self.stage_seconds = {"direct": t1 - t0, "paths": time.perf_counter() - t1}
        return result

    def _dome_args(self, dome: Light | None) -> tuple:
        device = self.device
        if dome is None:
            return (0, wp.vec3(0.0), wp.mat33(np.eye(3)), wp.zeros((1, 1), dtype=wp.vec3, device=device), 0)
        if getattr(dome, "sh", None) is not None:
            raise InputError("the path tracer takes one DomeLight")
        rotation = wp.mat33(np.asarray(dome.rotation, dtype=np.float32))
        color = wp.vec3(*np.asarray(dome.color, dtype=np.float32))
        if dome.texture is None:
            return (1, color, rotation, wp.zeros((1, 1), dtype=wp.vec3, device=device), 0)
        texture = wp.array(np.ascontiguousarray(dome.texture, dtype=np.float32), dtype=wp.vec3, device=device)
        return (1, color, rotation, texture, 1)


def relative_error(estimate: np.ndarray, reference: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean relative error ``sum |estimate - reference| / sum |reference|`` over receivers and channels.

    Args:
        estimate: Irradiance, shape [receiver_count, 3].
        reference: Reference irradiance, same shape.
        mask: Receivers to include, bool shape [receiver_count]; default all.
    """
    e = np.asarray(estimate, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        e, r = e[mask], r[mask]
    denominator = np.abs(r).sum()
    return float(np.abs(e - r).sum() / denominator) if denominator > 0 else float(np.abs(e).sum())

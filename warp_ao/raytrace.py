"""Ray-traced accessibility: the accuracy reference of warp-ao, and a method users may pick.

:class:`RayTracer` owns a ``wp.Mesh`` BVH over the occluding triangles, keeps it in step with deforming points
(:meth:`RayTracer.update`, by refit or rebuild), and traces cosine-weighted any-hit rays from receivers
(:meth:`RayTracer.accessibility`). Warp runs a CPU launch on one thread and releases the GIL while it runs, so the
receivers are split into chunks traced by a pool of Python threads. Every receiver's random stream depends only on
the seed and its own index, so results are bit-identical whatever the number of threads.
"""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from warp_ao.kernels import raytrace as raytrace_kernels
from warp_ao.parallel import default_workers, run_sharded
from warp_ao.scene import InputError
from warp_ao.transfer import open_transfer

#: Default ray-origin offset along the receiver normal, as a fraction of the scene's bounding-box diagonal.
DEFAULT_RELATIVE_RAY_OFFSET = 1.0e-4

# rebuild="auto": rebuild when a point has moved more than this fraction of the build pose's bounding-box diagonal
# since the last build (common translation removed); refit otherwise. See RayTracer for the measurements behind it.
_AUTO_REBUILD_DRIFT = 0.05

# Receivers per launch are at least this many (launch overhead is ~tens of microseconds), and there are several
# chunks per worker so that unevenly occluded regions still balance across threads.
_MIN_CHUNK = 64
_CHUNKS_PER_WORKER = 32


def _as_points(array, name: str) -> np.ndarray:
    a = np.asarray(array)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape [N, 3], got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains non-finite values")
    return a


def _origin_steps(receiver_steps, positions: np.ndarray, ray_offset: float) -> np.ndarray:
    """``ray_offset`` times each receiver's step along the surface (``receiver_steps`` of the tracers), float32,
    shape of ``positions``: what the origins move besides ``ray_offset`` along the normal."""
    steps = _as_points(receiver_steps, "receiver_steps")
    if steps.shape != positions.shape:
        raise InputError(f"receiver_steps must have shape {positions.shape}, got {steps.shape}")
    return np.float32(ray_offset) * steps


def _as_triangles(array, point_count: int) -> np.ndarray:
    t = np.asarray(array)
    if t.size == 0:
        return np.zeros((0, 3), dtype=np.int32)
    if t.ndim != 2 or t.shape[1] != 3:
        raise InputError(f"triangles must have shape [T, 3], got {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"triangles must be integers, got {t.dtype}")
    if t.min() < 0 or t.max() >= point_count:
        raise InputError(f"triangle indices must lie in [0, {point_count}), got [{t.min()}, {t.max()}]")
    return np.ascontiguousarray(t, dtype=np.int32)


def _diagonal(points: np.ndarray) -> float:
    if len(points) == 0:
        return 0.0
    return float(np.linalg.norm(points.max(axis=0).astype(np.float64) - points.min(axis=0)))


def stratification_rows(samples: int) -> int:
    """Rows of the equal-area stratification of the unit square used for ``samples`` rays (``round(sqrt)``)."""
    return max(1, min(samples, int(round(math.sqrt(samples)))))


class RayTracer:
    """Occluder BVH plus a threaded any-hit accessibility estimator.

    Refit or rebuild: a refit (about 1 ms for 40k triangles on CPU) keeps the build pose's tree topology and only
    grows its boxes, so rays slow down as parts of the mesh move relative to each other; a rebuild (SAH on CPU,
    12-20 ms for 40-50k triangles) restores a fresh tree. Measured with 8 capsule limbs swinging about a common
    centre (37k triangles, 64 rays per vertex, 2 threads): refitted trees traced 0.98x / 1.2x / 1.9x / 2.6x / 3.6x
    as slow as rebuilt ones at 5% / 11% / 27% / 50% / 63% largest point drift (of the bounding diagonal, common
    translation removed); a smoothly bending tube (51k triangles) stayed within 1.05x even at 80% drift. Tracing
    (hundreds of milliseconds and up) dwarfs a rebuild, so ``rebuild="auto"`` refits while no point has drifted more
    than 5% of the build pose's diagonal since the last build, and rebuilds otherwise.

    Args:
        points: Occluder vertex positions, world units, float32, shape [point_count, 3].
        triangles: Triangle vertex indices, int32, shape [triangle_count, 3]. Both faces occlude.
        device: Warp device.
        rebuild: What :meth:`update` does: ``True`` rebuilds the BVH every time, ``False`` always refits it,
            ``"auto"`` refits until the points have drifted far from the last build pose, then rebuilds.
        bvh_constructor: Warp BVH builder (``"sah"``, ``"median"``; ``"lbvh"`` on CUDA), or None for Warp's default.
    """

    def __init__(
        self,
        points,
        triangles,
        *,
        device="cpu",
        rebuild: bool | str = "auto",
        bvh_constructor: str | None = None,
    ):
        if rebuild not in (True, False, "auto"):
            raise InputError(f'rebuild must be True, False or "auto", got {rebuild!r}')
        self.device = wp.get_device(device)
        self.rebuild = rebuild
        self.bvh_constructor = bvh_constructor
        points = _as_points(points, "points")
        self._triangles = _as_triangles(triangles, len(points))
        self._indices = wp.array(self._triangles.reshape(-1), dtype=wp.int32, device=self.device)
        self._mesh = None
        self._points_wp = None
        self._build_points = None
        self._build_diagonal = 0.0
        self._points = points
        # The trace's device arrays, (receiver count, coefficients) and the arrays, kept for the next frame's trace
        # of as many receivers: a frame allocates nothing.
        self._trace_arrays: tuple[tuple[int, int], tuple[wp.array, ...]] | None = None
        #: Counters and last timings (seconds) of BVH maintenance, for diagnostics and benchmarks.
        self.stats = {"builds": 0, "refits": 0, "last_build_s": 0.0, "last_refit_s": 0.0}
        self._build()
        wp.load_module(raytrace_kernels, device=self.device)

    @property
    def point_count(self) -> int:
        return len(self._points)

    @property
    def triangle_count(self) -> int:
        return len(self._triangles)

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal of the current points (world units)."""
        return _diagonal(self._points)

    @property
    def mesh(self) -> wp.Mesh | None:
        """The ``wp.Mesh`` over the current points, or None when there are no triangles."""
        return self._mesh

    def _build(self) -> None:
        start = time.perf_counter()
        self._build_points = self._points
        self._build_diagonal = _diagonal(self._points)
        if self.triangle_count == 0:
            self._mesh = None
            return
        # A rebuild builds a new tree over the same device points, refilled in place.
        if self._points_wp is None or self._points_wp.shape[0] != len(self._points):
            self._points_wp = wp.array(self._points, dtype=wp.vec3, device=self.device)
        else:
            self._points_wp.assign(self._points)
        self._mesh = wp.Mesh(points=self._points_wp, indices=self._indices, bvh_constructor=self.bvh_constructor)
        wp.synchronize_device(self.device)
        self.stats["builds"] += 1
        self.stats["last_build_s"] = time.perf_counter() - start

    def _refit(self) -> None:
        if self._mesh is None:
            return
        start = time.perf_counter()
        self._points_wp.assign(self._points)
        self._mesh.refit()
        wp.synchronize_device(self.device)
        self.stats["refits"] += 1
        self.stats["last_refit_s"] = time.perf_counter() - start

    def _wants_rebuild(self) -> bool:
        if self.rebuild is True:
            return True
        if self.rebuild is False:
            return False
        # A common translation keeps a refitted tree as good as new, so it does not count as drift.
        moved = self._points.astype(np.float64) - self._build_points
        moved -= moved.mean(axis=0)
        drift = math.sqrt(float(np.einsum("ij,ij->i", moved, moved).max(initial=0.0)))
        return drift > _AUTO_REBUILD_DRIFT * self._build_diagonal

    def update(self, points) -> None:
        """Move the occluder's vertices (same topology) and bring the BVH up to date (refit or rebuild).

        Args:
            points: New vertex positions, world units, float32, shape [point_count, 3].
        """
        points = _as_points(points, "points")
        if points.shape != self._points.shape:
            raise InputError(f"update() needs {self._points.shape[0]} points, got {points.shape[0]}")
        self._points = points
        if self._wants_rebuild():
            self._build()
        else:
            self._refit()

    def transfer(self, receiver_positions, receiver_normals, *, coefficients: int = 9, **options):
        """Ray-traced accessibility, bent normal and SH radiance transfer per receiver, from the same rays.

        Args:
            receiver_positions, receiver_normals: As in :meth:`accessibility`.
            coefficients: SH coefficients per receiver, 9 (order 2) or 16 (order 3); see
                :mod:`warp_ao.kernels.sh` for the basis and :mod:`warp_ao.transfer` for the definition.
            options: The keyword options of :meth:`accessibility`.

        Returns:
            ``(accessibility, bent_normal, transfer)``: as :meth:`accessibility`, plus the transfer in world axes,
            float32, shape [receiver_count, coefficients] (``2 sqrt(pi) T_0`` is the accessibility).
        """
        if coefficients not in (9, 16):
            raise InputError(f"coefficients must be 9 or 16, got {coefficients}")
        return self._trace(receiver_positions, receiver_normals, coefficients=coefficients, **options)

    def accessibility(
        self,
        receiver_positions,
        receiver_normals,
        *,
        samples: int = 256,
        seed: int = 0,
        workers: int | None = None,
        ray_offset: float | None = None,
        receiver_steps=None,
        max_distance: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray-traced accessibility and bent normal per receiver.

        Args:
            receiver_positions: Receiver positions, world units, shape [receiver_count, 3].
            receiver_normals: Receiver normals (need not be unit), shape [receiver_count, 3]. A zero normal gives
                accessibility 1 and bent normal (0, 0, 0).
            samples: Cosine-weighted rays per receiver; the standard error is about ``sqrt(a(1-a)/samples)``,
                smaller thanks to stratification.
            seed: Random seed (any integer); the same seed gives bit-identical results.
            workers: Python threads launching the CPU kernel on chunks of receivers; None for every core this process
                may use.
                Ignored (one launch) on CUDA devices.
            ray_offset: Ray origins are moved this far along the normal (world units) to avoid hitting the surface
                the receiver lies on; None for ``1e-4`` times the scene's bounding-box diagonal.
            max_distance: Occluders farther than this along a ray are ignored (world units); None for unbounded.
            receiver_steps: Unit directions along the surface per receiver, shape [receiver_count, 3], or None:
                origins also move ``ray_offset`` along them (:meth:`warp_ao.occlusion.DiskOcclusion.surface_steps`,
                off a wall that rises at a receiver's corner).

        Returns:
            ``(accessibility, bent_normal)``: per-receiver accessibility in [0, 1] (1 = open), float32, shape
            [receiver_count]; unit mean unoccluded direction (the normal when every ray is occluded), float32,
            shape [receiver_count, 3].
        """
        accessibility, bent, _ = self._trace(
            receiver_positions,
            receiver_normals,
            samples=samples,
            seed=seed,
            workers=workers,
            ray_offset=ray_offset,
            receiver_steps=receiver_steps,
            max_distance=max_distance,
        )
        return accessibility, bent

    def _trace(
        self,
        receiver_positions,
        receiver_normals,
        *,
        samples: int = 256,
        seed: int = 0,
        workers: int | None = None,
        ray_offset: float | None = None,
        receiver_steps=None,
        max_distance: float | None = None,
        coefficients: int = 0,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`accessibility` plus ``coefficients`` SH transfer coefficients per receiver (0: shape [n, 0])."""
        positions = _as_points(receiver_positions, "receiver_positions")
        normals = np.asarray(receiver_normals)
        if normals.shape != positions.shape:
            raise InputError(f"receiver_normals must have shape {positions.shape}, got {normals.shape}")
        normals = np.ascontiguousarray(normals, dtype=np.float32)
        samples = int(samples)
        if samples < 1:
            raise InputError(f"samples must be >= 1, got {samples}")
        count = len(positions)
        if count == 0:
            return np.zeros(0, dtype=np.float32), np.zeros((0, 3), dtype=np.float32), open_transfer(0, coefficients)

        if self._mesh is None:
            # Nothing to hit: open everywhere, bent normal = normal.
            lengths = np.linalg.norm(normals, axis=1, keepdims=True)
            bent = np.divide(normals, lengths, out=np.zeros_like(normals), where=lengths > 0)
            transfer = open_transfer(count, coefficients, np.divide(normals, np.maximum(lengths, 1e-30)))
            return np.ones(count, dtype=np.float32), bent.astype(np.float32), transfer

        if ray_offset is None:
            ray_offset = DEFAULT_RELATIVE_RAY_OFFSET * max(self.diagonal, _diagonal(positions))
        max_distance = math.inf if max_distance is None else float(max_distance)
        if receiver_steps is not None:
            positions = positions + _origin_steps(receiver_steps, positions, ray_offset)
        if workers is None:
            workers = default_workers()
        workers = max(1, int(workers))

        device = self.device
        shape = (count, coefficients)
        if self._trace_arrays is None or self._trace_arrays[0] != shape:
            self._trace_arrays = (
                shape,
                (
                    wp.empty(count, dtype=wp.vec3, device=device),
                    wp.empty(count, dtype=wp.vec3, device=device),
                    wp.empty(count, dtype=wp.float32, device=device),
                    wp.empty(count, dtype=wp.vec3, device=device),
                    wp.empty((count if coefficients else 0, coefficients), dtype=wp.float32, device=device),
                ),
            )
        positions_wp, normals_wp, access_wp, bent_wp, transfer_wp = self._trace_arrays[1]
        positions_wp.assign(positions)
        normals_wp.assign(normals)
        # Seeds are hashed into a 32-bit state in the kernel; wrap any Python int onto int32.
        seed32 = (int(seed) + 2**31) % 2**32 - 2**31
        rows = stratification_rows(samples)
        mesh_id = self._mesh.id

        def launch(first: int, n: int) -> None:
            wp.launch(
                raytrace_kernels.accessibility_kernel,
                dim=n,
                inputs=[
                    mesh_id,
                    positions_wp,
                    normals_wp,
                    first,
                    samples,
                    rows,
                    seed32,
                    float(ray_offset),
                    max_distance,
                ],
                outputs=[access_wp, bent_wp, transfer_wp],
                device=device,
            )

        run_sharded(
            launch, count, workers=workers, device=device, chunks_per_worker=_CHUNKS_PER_WORKER, min_chunk=_MIN_CHUNK
        )

        # Copies: the next trace refills these arrays (on the CPU ``.numpy()`` is a view of them).
        transfer = transfer_wp.numpy().copy() if coefficients else np.zeros((count, 0), dtype=np.float32)
        return access_wp.numpy().copy(), bent_wp.numpy().copy(), transfer


def raytrace_accessibility(
    points,
    triangles,
    receiver_positions,
    receiver_normals,
    *,
    samples: int = 256,
    seed: int = 0,
    workers: int | None = None,
    ray_offset: float | None = None,
    max_distance: float | None = None,
    device="cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """One-shot ray-traced accessibility: build a :class:`RayTracer` and call :meth:`RayTracer.accessibility`.

    Args:
        points: Occluder vertex positions, world units, shape [point_count, 3].
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        receiver_positions: Receiver positions, world units, shape [receiver_count, 3].
        receiver_normals: Receiver normals, shape [receiver_count, 3].
        samples: Rays per receiver.
        seed: Random seed.
        workers: CPU threads; None for every core this process may use.
        ray_offset: Origin offset along the normal (world units); None for 1e-4 of the bounding diagonal.
        max_distance: Ray length (world units); None for unbounded.
        device: Warp device.

    Returns:
        ``(accessibility [receiver_count] float32, bent_normal [receiver_count, 3] float32)``.
    """
    tracer = RayTracer(points, triangles, device=device)
    return tracer.accessibility(
        receiver_positions,
        receiver_normals,
        samples=samples,
        seed=seed,
        workers=workers,
        ray_offset=ray_offset,
        max_distance=max_distance,
    )

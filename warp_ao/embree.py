"""Ray-traced accessibility through Intel Embree (the optional ``embreex`` package): a peer of the Warp tracer.

:class:`EmbreeTracer` computes the same estimator as :class:`warp_ao.raytrace.RayTracer`, sample for sample: the
directions of receiver ``r`` come from the same hash of ``(seed, r)`` (Warp's PCG ``rand_init``/``randf``,
reproduced here in numpy ``uint32`` arithmetic), the same equal-area row stratification of the unit square, the
same per-receiver toroidal shift, concentric map and cosine lift, the same tangent frame and the same ray offset
along the normal; rays are any-hit, both faces occlude, unbounded. With the same seed the two tracers therefore
trace the same rays (up to float32 rounding of the transcendentals) and differ only where a ray grazes an edge, so
Embree and Warp can be compared on speed alone.

Directions are generated with numpy in chunks of receivers and traced with embreex's occlusion queries
(``EmbreeScene.run(..., query="OCCLUDED")``). embreex 4.4 traces a batch on the calling thread with the GIL
released, so chunks are spread over a pool of Python threads. embreex cannot move the vertices of a committed
scene, so :meth:`EmbreeTracer.update` builds a new scene (Embree's own builder, multithreaded through TBB).

``embreex`` is not a core dependency: it is imported when a tracer is made, and its absence is an
:class:`~warp_ao.scene.InputError` naming the extra to install.
"""

from __future__ import annotations

import inspect
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from warp_ao.raytrace import DEFAULT_RELATIVE_RAY_OFFSET, stratification_rows
from warp_ao.scene import InputError

# Receivers per chunk: enough rays that numpy's per-operation overhead is small (the random streams advance one
# sample at a time over a row of receivers, so rows of at least _MIN_CHUNK receivers), few enough that a chunk's
# arrays (about 50 bytes per ray) stay in the tens of megabytes, and at least _CHUNKS_PER_WORKER chunks per
# thread where there are enough receivers, for load balance.
_RAYS_PER_CHUNK = 1 << 19
_MIN_CHUNK = 512
_CHUNKS_PER_WORKER = 2


def _embreex():
    """The embreex modules ``(rtcore, rtcore_scene, mesh_construction)``, or an :class:`InputError`."""
    try:
        from embreex import mesh_construction, rtcore, rtcore_scene
    except ImportError as exc:
        raise InputError(
            f"the Embree tracer needs the embreex package ({exc}); install it with: pip install warp-ao[embree]"
        ) from None
    return rtcore, rtcore_scene, mesh_construction


def _as_points(array, name: str) -> np.ndarray:
    a = np.asarray(array)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name} must have shape [N, 3], got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains non-finite values")
    return a


def _diagonal(points: np.ndarray) -> float:
    if len(points) == 0:
        return 0.0
    return float(np.linalg.norm(points.max(axis=0).astype(np.float64) - points.min(axis=0)))


# --- Warp's random numbers and the kernel's sample pattern, in numpy ------------------------------------------


def pcg_hash(state: np.ndarray) -> np.ndarray:
    """Warp's ``rand_pcg`` (Jarzynski and Olano's PCG hash) on a ``uint32`` array (wrapping arithmetic)."""
    b = state * np.uint32(747796405) + np.uint32(2891336453)
    c = ((b >> ((b >> np.uint32(28)) + np.uint32(4))) ^ b) * np.uint32(277803737)
    return (c >> np.uint32(22)) ^ c


def rand_init(seed: int, offsets: np.ndarray) -> np.ndarray:
    """Warp's ``wp.rand_init(seed, offset)`` for an array of offsets: ``uint32`` states, same shape."""
    offsets = np.asarray(offsets).astype(np.int64).astype(np.uint32)
    return pcg_hash(np.uint32(int(seed) % 2**32) + pcg_hash(offsets))


def _pcg_step(state: np.ndarray, scratch: np.ndarray) -> None:
    """``state = pcg_hash(state)`` in place (no temporaries: this runs twice per sample)."""
    np.multiply(state, np.uint32(747796405), out=state)
    np.add(state, np.uint32(2891336453), out=state)
    np.right_shift(state, np.uint32(28), out=scratch)
    np.add(scratch, np.uint32(4), out=scratch)
    np.right_shift(state, scratch, out=scratch)
    np.bitwise_xor(scratch, state, out=scratch)
    np.multiply(scratch, np.uint32(277803737), out=scratch)
    np.right_shift(scratch, np.uint32(22), out=state)
    np.bitwise_xor(state, scratch, out=state)


def _unit_float(bits: np.ndarray) -> np.ndarray:
    """Warp's ``randf`` of already advanced states: float32 in [0, 1 - 2^-24]."""
    out = (bits >> np.uint32(8)).astype(np.float32)
    out *= np.float32(1.0 / 16777216.0)
    return out


def _strata(samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample ``i``: float32 ``(i - start, start, count)`` of its row (see the ray-tracing kernel)."""
    rows = stratification_rows(samples)
    i = np.arange(samples, dtype=np.int64)
    k = ((i + 1) * rows - 1) // samples
    start = (k * samples) // rows
    count = ((k + 1) * samples) // rows - start
    return (i - start).astype(np.float32), start.astype(np.float32), count.astype(np.float32)


def _tangent(n: np.ndarray) -> np.ndarray:
    """Duff et al.'s tangent of unit normals ``n`` [R, 3] (the kernel's ``frame_tangent``), float32."""
    one = np.float32(1.0)
    s = np.where(n[:, 2] >= 0.0, one, -one)
    with np.errstate(divide="ignore", invalid="ignore"):  # only for zero normals, whose rays are dropped
        a = -one / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    return np.stack([one + s * n[:, 0] * n[:, 0] * a, s * b, -s * n[:, 0]], axis=1)


def sample_directions(normals: np.ndarray, first: int, samples: int, seed: int) -> np.ndarray:
    """The ray directions of :class:`warp_ao.raytrace.RayTracer` for receivers ``first .. first + R - 1``.

    Computed sample-major, so that every numpy operation runs over a contiguous row of receivers, and turned into
    world space by one batched matrix product per receiver. The directions are those
    of the kernel up to float32 rounding of the transcendentals, and are not renormalised (the kernel renormalises
    a vector that is unit up to rounding; an occlusion query does not depend on the direction's length).

    Args:
        normals: Unit receiver normals, float32, shape [R, 3].
        first: Index of the first receiver (each receiver's random stream is keyed by its index).
        samples: Rays per receiver.
        seed: Random seed, already wrapped onto int32 as the tracer does.

    Returns:
        Directions, float32, shape [R, samples, 3]: ``[r, i]`` is ray ``i`` of receiver ``first + r``.
    """
    count = len(normals)
    state = rand_init(seed, np.arange(first, first + count))
    scratch = np.empty_like(state)
    # Each receiver's stream is sequential: the two shifts, then u and v of every sample in turn.
    bits = np.empty((2 * samples + 2, count), dtype=np.uint32)
    for k in range(2 * samples + 2):
        _pcg_step(state, scratch)
        bits[k] = state
    random = _unit_float(bits)
    shift_u, shift_v = random[0], random[1]
    jitter_u, jitter_v = random[2::2], random[3::2]

    offset, start, rows = _strata(samples)
    one = np.float32(1.0)
    u = jitter_u + offset[:, None]
    u /= rows[:, None]
    u += shift_u
    u -= u >= one  # toroidal wrap onto [0, 1)
    v = jitter_v * rows[:, None]
    v += start[:, None]
    v *= one / np.float32(samples)
    v += shift_v
    v -= v >= one

    # Shirley-Chiu concentric map onto the unit disk (a = b = 0 maps to the centre).
    a = u
    a *= np.float32(2.0)
    a -= one
    b = v
    b *= np.float32(2.0)
    b -= one
    wide = a * a > b * b
    radius = np.where(wide, a, b)
    ratio = np.where(wide, b, a)
    ratio /= np.where(radius == 0.0, one, radius)
    ratio *= np.float32(math.pi * 0.25)
    phi = np.where(wide, ratio, np.float32(math.pi * 0.5) - ratio)
    dx = np.cos(phi)
    dx *= radius
    dy = np.sin(phi, out=phi)
    dy *= radius
    z = dx * dx
    z += dy * dy
    np.subtract(one, z, out=z)
    np.maximum(z, np.float32(0.0), out=z)
    np.sqrt(z, out=z)

    n = normals
    t = _tangent(n)
    bt = np.cross(n, t).astype(np.float32)
    local = np.stack([dx, dy, z], axis=-1).transpose(1, 0, 2)  # [R, S, 3] (a view)
    frame = np.stack([t, bt, n], axis=1)  # [R, 3, 3], rows t, b, n
    return np.matmul(local, frame)


class EmbreeTracer:
    """Occluders in an Embree scene plus a threaded any-hit accessibility estimator.

    Args:
        points: Occluder vertex positions, world units, float32, shape [point_count, 3].
        triangles: Triangle vertex indices, integers, shape [triangle_count, 3]. Both faces occlude.

    Raises:
        InputError: embreex is not installed, or bad points or triangles.
    """

    def __init__(self, points, triangles):
        self._rtcore, self._rtcore_scene, self._mesh_construction = _embreex()
        points = _as_points(points, "points")
        tris = np.asarray(triangles)
        if tris.size == 0:
            tris = np.zeros((0, 3), dtype=np.int32)
        elif tris.ndim != 2 or tris.shape[1] != 3 or not np.issubdtype(tris.dtype, np.integer):
            raise InputError(f"triangles must be integers of shape [T, 3], got {tris.dtype} {tris.shape}")
        elif tris.min() < 0 or tris.max() >= len(points):
            raise InputError(f"triangle indices must lie in [0, {len(points)}), got [{tris.min()}, {tris.max()}]")
        self._triangles = np.ascontiguousarray(tris, dtype=np.int32)
        self._device = self._rtcore.EmbreeDevice()
        try:
            run_parameters = inspect.signature(self._rtcore_scene.EmbreeScene.run).parameters
        except (TypeError, ValueError):  # pragma: no cover - no introspectable signature
            run_parameters = {}
        # Newer embreex versions parallelise a batch themselves; our chunks are already spread over threads.
        self._run_options = {"threads": 1} if "threads" in run_parameters else {}
        self._scene = None
        self._points = points
        #: Counters and last timings (seconds) of scene builds, for diagnostics and benchmarks.
        self.stats = {"builds": 0, "last_build_s": 0.0}
        self._build()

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

    def _build(self) -> None:
        start = time.perf_counter()
        if self.triangle_count == 0:
            self._scene = None
            return
        scene = self._rtcore_scene.EmbreeScene(self._device, robust=True)
        self._mesh_construction.TriangleMesh(scene, self._points, self._triangles)
        # The first query commits (builds) the scene; do it now, on one thread, rather than racing in the pool.
        scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), query="OCCLUDED", **self._run_options)
        self._scene = scene
        self.stats["builds"] += 1
        self.stats["last_build_s"] = time.perf_counter() - start

    def update(self, points) -> None:
        """Move the occluder's vertices (same topology) and rebuild the Embree scene.

        Args:
            points: New vertex positions, world units, float32, shape [point_count, 3].
        """
        points = _as_points(points, "points")
        if points.shape != self._points.shape:
            raise InputError(f"update() needs {self._points.shape[0]} points, got {points.shape[0]}")
        self._points = points
        self._build()

    def accessibility(
        self,
        receiver_positions,
        receiver_normals,
        *,
        samples: int = 256,
        seed: int = 0,
        workers: int | None = None,
        ray_offset: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray-traced accessibility and bent normal per receiver (the estimator of ``RayTracer.accessibility``).

        Args:
            receiver_positions: Receiver positions, world units, shape [receiver_count, 3].
            receiver_normals: Receiver normals (need not be unit), shape [receiver_count, 3]. A zero or non-finite
                normal gives accessibility 1 and bent normal (0, 0, 0).
            samples: Cosine-weighted rays per receiver.
            seed: Random seed (any integer); the same seed draws the same rays as the Warp tracer.
            workers: Threads tracing chunks of receivers; None for every core this process may run on.
            ray_offset: Ray origins are moved this far along the normal (world units); None for ``1e-4`` times
                the larger bounding-box diagonal of the occluders and the receivers.

        Returns:
            ``(accessibility, bent_normal)``: per-receiver unoccluded fraction in [0, 1], float32, shape
            [receiver_count]; unit mean unoccluded direction (the normal when every ray is occluded), float32,
            shape [receiver_count, 3].
        """
        positions = _as_points(receiver_positions, "receiver_positions")
        normals = np.asarray(receiver_normals)
        if normals.shape != positions.shape:
            raise InputError(f"receiver_normals must have shape {positions.shape}, got {normals.shape}")
        normals = np.ascontiguousarray(normals, dtype=np.float32)
        samples = int(samples)
        if samples < 1:
            raise InputError(f"samples must be >= 1, got {samples}")
        count = len(positions)
        access = np.ones(count, dtype=np.float32)
        bent = np.zeros((count, 3), dtype=np.float32)
        if count == 0:
            return access, bent

        with np.errstate(invalid="ignore", over="ignore"):
            lengths = np.linalg.norm(normals, axis=1)
        valid = np.isfinite(lengths) & (lengths > 0.0)
        unit = np.zeros_like(normals)
        unit[valid] = normals[valid] / lengths[valid, None]
        if self._scene is None:
            # Nothing to hit: open everywhere, bent normal = normal.
            bent[valid] = unit[valid]
            return access, bent

        if ray_offset is None:
            ray_offset = DEFAULT_RELATIVE_RAY_OFFSET * max(self.diagonal, _diagonal(positions))
        if workers is None:
            workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = max(1, int(workers))
        seed32 = (int(seed) + 2**31) % 2**32 - 2**31  # as the Warp tracer wraps it
        origins = positions + unit * np.float32(ray_offset)
        inv_samples = np.float32(1.0) / np.float32(samples)

        chunk = max(_MIN_CHUNK, _RAYS_PER_CHUNK // samples)
        chunk = max(1, min(chunk, -(-count // (workers * _CHUNKS_PER_WORKER))))
        scene = self._scene

        def trace(first: int) -> None:
            stop = min(first + chunk, count)
            keep = valid[first:stop]
            if not keep.any():
                return
            # Every receiver keeps the stream of its own index; those with bad normals are then dropped.
            directions = sample_directions(unit[first:stop], first, samples, seed32)
            if not keep.all():
                directions = directions[keep]
            index = np.arange(first, stop)[keep]
            rays = directions.reshape(-1, 3)
            starts = np.repeat(origins[index], samples, axis=0)
            hit = scene.run(starts, rays, query="OCCLUDED", **self._run_options).reshape(len(index), samples) != -1
            unoccluded = (~hit).astype(np.float32)
            access[index] = unoccluded.sum(axis=1) * inv_samples
            total = np.matmul(unoccluded[:, None, :], directions)[:, 0, :]
            length = np.linalg.norm(total, axis=1, keepdims=True)
            bent[index] = np.where(length > 0.0, total / np.where(length > 0.0, length, 1.0), unit[index])

        starts = range(0, count, chunk)
        if workers > 1 and len(starts) > 1:
            errors: list[BaseException] = []
            lock = threading.Lock()

            def run(first: int) -> None:
                try:
                    trace(first)
                except BaseException as exc:  # re-raised on the calling thread
                    with lock:
                        errors.append(exc)

            with ThreadPoolExecutor(max_workers=workers) as pool:
                list(pool.map(run, starts))
            if errors:
                raise errors[0]
        else:
            for first in starts:
                trace(first)
        return access, bent


def embree_available() -> bool:
    """Whether embreex can be imported."""
    try:
        _embreex()
    except InputError:
        return False
    return True

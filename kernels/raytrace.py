"""Ray-traced accessibility (ambient occlusion reference) over receivers, on a ``wp.Mesh`` BVH.

Accessibility at a receiver with position ``p`` and unit normal ``n`` is
``1 - (1/pi) * integral over the hemisphere of n of V(w) cos(theta) dw``, where ``V(w) = 1`` when a ray from ``p``
in direction ``w`` hits any triangle, front or back face (1 = open, 0 = fully occluded). It is estimated with
cosine-weighted directions, so that it is simply the fraction of unoccluded rays.

Sampling: the unit square is cut into ``samples`` equal-area strata (``rows`` rows of nearly equal sample counts,
each row as tall as its share of samples, so that any ``samples``, square or not, is stratified), one jittered sample
per stratum, mapped to the disk by Shirley-Chiu's concentric map and lifted to the hemisphere (Malley's method).
Each receiver draws its own toroidal Cranley-Patterson shift of the pattern from a hash of ``(seed, receiver index)``,
so neighbouring receivers' errors are independent noise rather than a shared structured bias, and the result of a
receiver does not depend on how the receivers are split into launches.

Radiance transfer (:mod:`warp_ao.kernels.sh`): ``T_j = (1/pi) * integral of V(w) max(0, n.w) Y_j(w) dw`` is the
mean of ``Y_j(w)`` over the unoccluded cosine-weighted rays divided by all rays (the cosine over pi is their
density), so the same rays give it.
"""

import warp as wp

from warp_ao.kernels.sh import sh_basis, sh_vector_t

wp.set_module_options({"enable_backward": False})


@wp.func
def concentric_disk(u: float, v: float) -> wp.vec2:
    """Shirley-Chiu concentric map of the unit square onto the unit disk (area preserving, low distortion)."""
    a = 2.0 * u - 1.0
    b = 2.0 * v - 1.0
    if a == 0.0 and b == 0.0:
        return wp.vec2(0.0, 0.0)
    if a * a > b * b:
        phi = (wp.pi * 0.25) * (b / a)
        return wp.vec2(a * wp.cos(phi), a * wp.sin(phi))
    phi = wp.pi * 0.5 - (wp.pi * 0.25) * (a / b)
    return wp.vec2(b * wp.cos(phi), b * wp.sin(phi))


@wp.func
def frame_tangent(n: wp.vec3) -> wp.vec3:
    """A unit tangent perpendicular to unit ``n`` (Duff et al. 2017, branch-free and continuous except at z=0)."""
    s = wp.where(n[2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    return wp.vec3(1.0 + s * n[0] * n[0] * a, s * b, -s * n[0])


@wp.func
def wrap_unit(x: float) -> float:
    """``x`` in [0, 2) wrapped onto [0, 1) (toroidal shift)."""
    return wp.where(x >= 1.0, x - 1.0, x)


@wp.kernel
def accessibility_kernel(
    mesh: wp.uint64,
    positions: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    first: int,
    samples: int,
    rows: int,
    seed: int,
    ray_offset: float,
    max_distance: float,
    accessibility: wp.array(dtype=wp.float32),
    bent_normals: wp.array(dtype=wp.vec3),
    transfer: wp.array2d(dtype=wp.float32),
):
    """Trace ``samples`` cosine-weighted any-hit rays per receiver ``first + tid``.

    Args:
        mesh: ``wp.Mesh`` id of the occluders (world space).
        positions: Receiver positions, world units, shape [receiver_count].
        normals: Receiver normals (normalised here), shape [receiver_count]. A zero or non-finite normal gives
            accessibility 1 and bent normal (0, 0, 0).
        first: Index of the first receiver of this launch (launch dim = receivers traced).
        samples: Rays per receiver, >= 1.
        rows: Stratification rows of the unit square, in [1, samples].
        seed: Random seed; each receiver hashes ``(seed, receiver index)``.
        ray_offset: Ray origins are ``p + ray_offset * n`` (world units), against self-intersection.
        max_distance: Rays hit nothing beyond this distance (world units; ``inf`` for unbounded).
        accessibility: Output, unoccluded fraction in [0, 1], shape [receiver_count].
        bent_normals: Output, unit mean unoccluded direction (``n`` when every ray is occluded), shape
            [receiver_count].
        transfer: Output, SH radiance transfer in world axes (see the module docstring), shape [receiver_count,
            coefficients] with 9 or 16 coefficients; shape [0, 0] computes none.
    """
    r = first + wp.tid()
    coefficients = wp.where(transfer.shape[0] > r, transfer.shape[1], 0)
    n = normals[r]
    length = wp.length(n)
    if not (length > 0.0) or not wp.isfinite(length):
        accessibility[r] = 1.0
        bent_normals[r] = wp.vec3(0.0, 0.0, 0.0)
        # No hemisphere: an open receiver's constant term alone, so that 2 sqrt(pi) T_0 is still the accessibility.
        for j in range(coefficients):
            transfer[r, j] = wp.where(j == 0, 0.282095, 0.0)
        return
    n = n / length
    t = frame_tangent(n)
    b = wp.cross(n, t)
    origin = positions[r] + n * ray_offset

    state = wp.rand_init(seed, r)
    shift_u = wp.randf(state)
    shift_v = wp.randf(state)
    inv_samples = 1.0 / float(samples)

    unoccluded = wp.int32(0)  # typed: mutated in the loop
    bent = wp.vec3(0.0, 0.0, 0.0)
    sh = sh_vector_t()
    for i in range(samples):
        # Row k holds samples [start, start + count); it spans v in [start, start + count) / samples, so every
        # stratum (row height x 1/count) has area 1/samples.
        k = ((i + 1) * rows - 1) // samples
        start = (k * samples) // rows
        count = ((k + 1) * samples) // rows - start
        u = (float(i - start) + wp.randf(state)) / float(count)
        v = (float(start) + wp.randf(state) * float(count)) * inv_samples
        d = concentric_disk(wrap_unit(u + shift_u), wrap_unit(v + shift_v))
        z = wp.sqrt(wp.max(1.0 - wp.dot(d, d), 0.0))
        w = wp.normalize(t * d[0] + b * d[1] + n * z)
        if not wp.mesh_query_ray_anyhit(mesh, origin, w, max_distance):
            unoccluded += 1
            bent += w
            if coefficients > 0:
                sh += sh_basis(w)

    accessibility[r] = float(unoccluded) * inv_samples
    for j in range(coefficients):
        transfer[r, j] = sh[j] * inv_samples
    bent_length = wp.length(bent)
    if bent_length > 0.0:
        bent_normals[r] = bent / bent_length
    else:
        bent_normals[r] = n

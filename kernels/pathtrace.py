"""Path-traced reference for indirect and environment irradiance, with Warp rays.

From each receiver, ``samples`` cosine-weighted rays (stratified as in :mod:`warp_ao.kernels.raytrace`) find the
closest surface. A hit on a front face (the side a surface reflects from) adds that point's reflected light: its
albedo (interpolated from the vertices) times its direct irradiance, estimated there with one stratified shadow ray
per light (next-event estimation, :func:`warp_ao.kernels.lighting.direct_light`). For the second bounce the hit
point sends one cosine-weighted ray of its own around its interpolated normal and adds, times its albedo, what that
ray's hit reflects. Back faces block and reflect nothing. Because the rays are cosine-distributed, irradiance is
``pi`` times the mean radiance, which for a reflected ``albedo * E / pi`` is just the mean of ``albedo * E``.

A ray that leaves the scene sees the dome (when there is one): its constant radiance, or that times the lat-long
texel in the ray's direction. Dome light is not bounced (it is the separate environment term).
"""

import warp as wp

from warp_ao.kernels.lighting import Lights, all_lights, stratum
from warp_ao.kernels.raytrace import concentric_disk, frame_tangent

wp.set_module_options({"enable_backward": False})


@wp.func
def cosine_direction(n: wp.vec3, s: wp.vec2) -> wp.vec3:
    """Cosine-weighted direction about unit ``n`` (concentric map lifted to the hemisphere)."""
    t = frame_tangent(n)
    b = wp.cross(n, t)
    d = concentric_disk(s[0], s[1])
    z = wp.sqrt(wp.max(1.0 - wp.dot(d, d), 0.0))
    return wp.normalize(t * d[0] + b * d[1] + n * z)


@wp.struct
class Hit:
    found: wp.int32
    position: wp.vec3
    geometric: wp.vec3
    shading: wp.vec3
    albedo: wp.vec3


@wp.func
def closest_front_hit(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32),
    vertex_normal: wp.array(dtype=wp.vec3),
    vertex_albedo: wp.array(dtype=wp.vec3),
    origin: wp.vec3,
    w: wp.vec3,
) -> Hit:
    """The closest surface along a ray; ``found`` is 1 for a front face, 2 for a back face, 0 for a miss."""
    h = Hit()
    h.found = 0
    q = wp.mesh_query_ray(mesh, origin, w, 1.0e30)
    if not q.result:
        return h
    f = q.face
    ia = triangles[3 * f]
    ib = triangles[3 * f + 1]
    ic = triangles[3 * f + 2]
    pa = points[ia]
    pb = points[ib]
    pc = points[ic]
    cross = wp.cross(pb - pa, pc - pa)
    twice_area = wp.length(cross)
    if twice_area <= 0.0 or wp.dot(cross, w) >= 0.0:
        h.found = 2
        return h
    ng = cross / twice_area
    x = origin + w * q.t
    # Barycentric weights from the sub-triangle areas (independent of the query's own convention).
    ba = wp.dot(wp.cross(pb - x, pc - x), ng) / twice_area
    bb = wp.dot(wp.cross(pc - x, pa - x), ng) / twice_area
    bc = 1.0 - ba - bb
    ns = ba * vertex_normal[ia] + bb * vertex_normal[ib] + bc * vertex_normal[ic]
    length = wp.length(ns)
    if length > 0.0 and wp.dot(ns, ng) > 0.0:
        ns = ns / length
    else:
        ns = ng
    h.found = 1
    h.position = x
    h.geometric = ng
    h.shading = ns
    h.albedo = ba * vertex_albedo[ia] + bb * vertex_albedo[ib] + bc * vertex_albedo[ic]
    return h


@wp.func
def dome_radiance(
    w: wp.vec3,
    dome_color: wp.vec3,
    dome_rotation: wp.mat33,
    dome_texture: wp.array2d(dtype=wp.vec3),
    textured: int,
) -> wp.vec3:
    """Radiance of the dome in world direction ``w`` (OpenEXR lat-long, +Y pole, longitude 0 along +Z)."""
    if textured == 0:
        return dome_color
    d = dome_rotation * w
    height = dome_texture.shape[0]
    width = dome_texture.shape[1]
    longitude = wp.atan2(d[0], d[2])
    latitude = wp.asin(wp.clamp(d[1], -1.0, 1.0))
    x = wp.clamp(int((wp.pi - longitude) / (2.0 * wp.pi) * float(width)), 0, width - 1)
    y = wp.clamp(int((0.5 * wp.pi - latitude) / wp.pi * float(height)), 0, height - 1)
    return wp.cw_mul(dome_color, dome_texture[y, x])


@wp.kernel
def pathtrace_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32),
    vertex_normal: wp.array(dtype=wp.vec3),
    vertex_albedo: wp.array(dtype=wp.vec3),
    receivers: wp.array(dtype=wp.int32),
    vertex_step: wp.array(dtype=wp.vec3),
    lights: Lights,
    dome: int,
    dome_color: wp.vec3,
    dome_rotation: wp.mat33,
    dome_texture: wp.array2d(dtype=wp.vec3),
    textured: int,
    bounces: int,
    samples: int,
    rows: int,
    seed: int,
    ray_offset: float,
    first: int,
    bounce1: wp.array(dtype=wp.vec3),
    bounce2: wp.array(dtype=wp.vec3),
    environment: wp.array(dtype=wp.vec3),
):
    r = first + wp.tid()
    v = receivers[r]
    n = vertex_normal[v]
    e1 = wp.vec3(0.0)
    e2 = wp.vec3(0.0)
    env = wp.vec3(0.0)
    if wp.length(n) > 0.0:
        p = points[v]
        # Off the surface and into the vertex's own triangles, as the disk method's rays start.
        origin = p + (n + vertex_step[v]) * ray_offset
        state = wp.rand_init(seed, r)
        shift_u = wp.randf(state)
        shift_v = wp.randf(state)
        for i in range(samples):
            w = cosine_direction(n, stratum(i, samples, rows, wp.randf(state), wp.randf(state), shift_u, shift_v))
            h = closest_front_hit(mesh, points, triangles, vertex_normal, vertex_albedo, origin, w)
            if h.found == 0:
                if dome != 0:
                    env += dome_radiance(w, dome_color, dome_rotation, dome_texture, textured)
            elif h.found == 1 and bounces > 0:
                y_origin = h.position + h.geometric * ray_offset
                e_y = all_lights(
                    mesh,
                    h.position,
                    h.shading,
                    y_origin,
                    lights,
                    1,
                    1,
                    wp.randi(state),
                    0,
                )
                e1 += wp.cw_mul(h.albedo, e_y)
                if bounces > 1:
                    w2 = cosine_direction(h.shading, wp.vec2(wp.randf(state), wp.randf(state)))
                    if wp.dot(w2, h.geometric) > 0.0:
                        h2 = closest_front_hit(mesh, points, triangles, vertex_normal, vertex_albedo, y_origin, w2)
                        if h2.found == 1:
                            e_z = all_lights(
                                mesh,
                                h2.position,
                                h2.shading,
                                h2.position + h2.geometric * ray_offset,
                                lights,
                                1,
                                1,
                                wp.randi(state),
                                0,
                            )
                            e2 += wp.cw_mul(h.albedo, wp.cw_mul(h2.albedo, e_z))
    scale = 1.0 / float(samples)
    bounce1[r] = e1 * scale
    bounce2[r] = e2 * scale
    environment[r] = env * (wp.pi * scale)


def pathtrace(
    mesh_id,
    points,
    triangles,
    vertex_normal,
    vertex_albedo,
    receivers,
    lights,
    dome,
    bounce1,
    bounce2,
    environment,
    *,
    bounces: int,
    samples: int,
    rows: int,
    seed: int,
    ray_offset: float,
    vertex_step=None,
    first: int = 0,
    count: int | None = None,
    device: str = "cpu",
) -> None:
    """Path-trace a range of receivers.

    Args:
        mesh_id: ``wp.Mesh`` id over ``points`` and ``triangles``.
        points: Vertex positions (stage units), vec3, shape [vertex_count].
        triangles: Flattened triangle vertex indices (front faces wind counter-clockwise), int32.
        vertex_normal: Unit vertex normals, vec3, shape [vertex_count].
        vertex_albedo: Vertex albedo, vec3, shape [vertex_count].
        receivers: Receiver vertex indices, int32, shape [receiver_count].
        lights: The stage's non-dome lights, a :class:`warp_ao.kernels.lighting.Lights`.
        dome: ``(on, color vec3, rotation mat33, texture array2d vec3, textured)``.
        bounce1: Output first-bounce irradiance, vec3, shape [receiver_count].
        bounce2: Output second-bounce irradiance (zero unless ``bounces`` is 2), vec3, shape [receiver_count].
        environment: Output dome irradiance, vec3, shape [receiver_count].
        bounces: 0, 1 or 2.
        samples: Paths per receiver.
        rows: Stratification rows for ``samples``.
        seed: Random seed; a receiver's paths depend only on it and the receiver's index.
        ray_offset: Ray origins move this far off the surface (stage units).
        vertex_step: Unit steps along the surface into each vertex's own triangles (``surface_step``), vec3,
            shape [vertex_count]: receivers' origins also move ``ray_offset`` along them; None for none.
        first: First receiver of this launch.
        count: Receivers in this launch; default all from ``first``.
        device: Warp device.
    """
    count = receivers.shape[0] - first if count is None else count
    if count <= 0:
        return
    if vertex_step is None:
        vertex_step = wp.zeros(points.shape[0], dtype=wp.vec3, device=device)
    wp.launch(
        pathtrace_kernel,
        dim=count,
        inputs=[
            mesh_id,
            points,
            triangles,
            vertex_normal,
            vertex_albedo,
            receivers,
            vertex_step,
            lights,
            *dome,
            int(bounces),
            int(samples),
            int(rows),
            int(seed),
            float(ray_offset),
            int(first),
        ],
        outputs=[bounce1, bounce2, environment],
        device=device,
    )

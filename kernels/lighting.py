"""Lighting kernels: direct light with shadow rays, disk-transfer bounces over the element hierarchy, environment.

Units: irradiance in the stage's units of light (``intensity * 2^exposure``), positions in stage units.

Direct light (:func:`direct_light`): each light's unshadowed irradiance has a closed form (a DistantLight's
``L cos``, a point's ``L cos / d^2``, Snyder's horizon-clipped sphere, Lambert's polygon formula for a RectLight and
for a DiskLight as an area-preserving 32-gon), multiplied by the fraction of stratified shadow rays (weighted like
the integrand) that reach the light through the ``wp.Mesh`` BVH. That ratio is exact where nothing shadows and gives
soft shadows for area lights and for a DistantLight with an angle.

Bounces (Bunnell, GPU Gems 2 ch. 14): element ``j`` reflects ``B_j = albedo_j * E_j`` (``pi`` times its radiance)
from its front side. The gather pass sums ``B_j * F_ij`` over the front-facing elements (``F`` the disk form factor,
the same term as the occlusion passes'); the shadow pass sums ``X_j * F_ij`` over the back-facing ones, ``X_j`` being
the light that would reach the receiver through element ``j`` (the light ``j``'s front side gathers), and subtracts
it. Distant groups of the hierarchy stand in for their elements with area-weighted means of ``B``/``X`` and a
projected area from their summed area vectors.
"""

import warp as wp

from warp_ao.kernels.form_factors import clipped_triangle_form_factor
from warp_ao.kernels.hierarchy import HierarchyArrays, SurfaceArrays
from warp_ao.kernels.raytrace import concentric_disk, frame_tangent, wrap_unit
from warp_ao.kernels.tuning import GATHER_STEP

wp.set_module_options({"enable_backward": False})

LIGHT_DISTANT = wp.constant(0)
"""Light travelling along ``direction``; ``color`` is the irradiance of a surface facing it."""
LIGHT_POINT = wp.constant(1)
"""Point at ``position``; irradiance ``color cos / d^2``."""
LIGHT_SPHERE = wp.constant(2)
"""Lambertian sphere of ``radius`` and radiance ``color``."""
LIGHT_RECT = wp.constant(3)
"""Lambertian rectangle ``position +- axis_u +- axis_v`` of radiance ``color``, emitting towards ``direction``."""
LIGHT_DISK = wp.constant(4)
"""Lambertian ellipse ``position + axis_u cos + axis_v sin`` of radiance ``color``, emitting towards ``direction``."""

GATHER_EMITTED = wp.constant(0)
"""Gather pass: sum the light that front-facing elements reflect towards the receiver."""
GATHER_BLOCKED = wp.constant(1)
"""Shadow pass: sum the light that back-facing elements block."""

DISK_POLYGON_SIDES = 32


@wp.func
def stratum(i: int, samples: int, rows: int, ju: float, jv: float, shift_u: float, shift_v: float) -> wp.vec2:
    """Sample ``i`` of ``samples`` jittered equal-area strata of the unit square, toroidally shifted."""
    k = ((i + 1) * rows - 1) // samples
    start = (k * samples) // rows
    count = ((k + 1) * samples) // rows - start
    u = (float(i - start) + ju) / float(count)
    v = (float(start) + jv * float(count)) / float(samples)
    return wp.vec2(wrap_unit(u + shift_u), wrap_unit(v + shift_v))


@wp.func
def cone_direction(axis: wp.vec3, cos_max: float, s: wp.vec2) -> wp.vec3:
    """Direction uniform in solid angle within ``acos(cos_max)`` of unit ``axis``."""
    t = frame_tangent(axis)
    b = wp.cross(axis, t)
    c = 1.0 - s[0] * (1.0 - cos_max)
    r = wp.sqrt(wp.max(1.0 - c * c, 0.0))
    phi = 2.0 * wp.pi * s[1]
    return wp.normalize(t * (r * wp.cos(phi)) + b * (r * wp.sin(phi)) + axis * c)


@wp.func
def sphere_illuminance(cos_theta: float, h: float) -> float:
    """Irradiance from a Lambertian sphere of unit radiance seen at ``h`` radii, ``theta`` off the normal
    (Snyder 1996, exact with the horizon)."""
    if h <= 1.0:
        return 0.0
    sin2 = 1.0 / (h * h)
    if cos_theta * cos_theta > sin2:
        return wp.pi * sin2 * wp.max(cos_theta, 0.0)
    sin_theta = wp.sqrt(wp.max(1.0 - cos_theta * cos_theta, 1.0e-12))
    x = wp.sqrt(h * h - 1.0)
    y = wp.clamp(-x * cos_theta / sin_theta, -1.0, 1.0)
    s = sin_theta * wp.sqrt(wp.max(1.0 - y * y, 0.0))
    return wp.max((cos_theta * wp.acos(y) - x * s) * sin2 + wp.atan(s / x), 0.0)


@wp.func
def disk_polygon_form_factor(n: wp.vec3, c: wp.vec3, u: wp.vec3, v: wp.vec3) -> float:
    """Cosine form factor of the ellipse ``c + u cos + v sin`` (relative to the receiver), as an area-preserving
    polygon of :data:`DISK_POLYGON_SIDES` sides."""
    k = float(DISK_POLYGON_SIDES)
    scale = wp.sqrt(2.0 * wp.pi / (k * wp.sin(2.0 * wp.pi / k)))
    total = float(0.0)
    for i in range(DISK_POLYGON_SIDES):
        a0 = 2.0 * wp.pi * float(i) / k
        a1 = 2.0 * wp.pi * float(i + 1) / k
        p0 = c + scale * (u * wp.cos(a0) + v * wp.sin(a0))
        p1 = c + scale * (u * wp.cos(a1) + v * wp.sin(a1))
        total += clipped_triangle_form_factor(n, c, p0, p1)
    return total


@wp.func
def direct_light(
    mesh: wp.uint64,
    p: wp.vec3,
    n: wp.vec3,
    origin: wp.vec3,
    kind: int,
    position: wp.vec3,
    direction: wp.vec3,
    axis_u: wp.vec3,
    axis_v: wp.vec3,
    radius: float,
    cos_half: float,
    color: wp.vec3,
    samples: int,
    rows: int,
    seed: int,
    offset: int,
) -> wp.vec3:
    """Irradiance at ``p`` (unit normal ``n``) from one light, shadowed by ``samples`` rays from ``origin``.

    Point lights and DistantLights without an angle take one ray whatever ``samples`` is. The rays' random stream
    is ``wp.rand_init(seed, offset)`` (Warp functions take the generator state by value, so each call owns one).
    """
    state = wp.rand_init(seed, offset)
    # Rays start at ``origin`` itself, not further along themselves: that would carry a floor vertex's rays
    # through the foot of a wall standing on it. ``origin`` steps into the vertex's own triangles instead.
    shift_u = wp.randf(state)
    shift_v = wp.randf(state)
    if kind == LIGHT_DISTANT or kind == LIGHT_POINT:
        to_light = -direction
        distance = float(1.0e30)
        falloff = float(1.0)
        if kind == LIGHT_POINT:
            d = position - p
            distance = wp.length(d)
            if distance <= 0.0:
                return wp.vec3(0.0)
            to_light = d / distance
            falloff = 1.0 / (distance * distance)
        cos_r = wp.dot(n, to_light)
        if cos_r <= 0.0:
            return wp.vec3(0.0)
        if kind == LIGHT_POINT or cos_half >= 1.0:
            if wp.mesh_query_ray_anyhit(mesh, origin, to_light, distance):
                return wp.vec3(0.0)
            return color * (cos_r * falloff)
        # A sun of finite size: the shadowed fraction of its cone, weighted by the cosine.
        seen = float(0.0)
        total = float(0.0)
        for i in range(samples):
            w = cone_direction(
                to_light, cos_half, stratum(i, samples, rows, wp.randf(state), wp.randf(state), shift_u, shift_v)
            )
            c = wp.max(wp.dot(n, w), 0.0)
            if c > 0.0:
                total += c
                if not wp.mesh_query_ray_anyhit(mesh, origin, w, 1.0e30):
                    seen += c
        if total <= 0.0:
            return wp.vec3(0.0)
        return color * (cos_r * seen / total)

    unshadowed = float(0.0)
    if kind == LIGHT_SPHERE:
        d = position - p
        distance = wp.length(d)
        if distance <= radius:
            return wp.vec3(0.0)
        unshadowed = sphere_illuminance(wp.dot(n, d) / distance, distance / radius)
    else:
        if wp.dot(p - position, direction) <= 0.0:
            return wp.vec3(0.0)  # behind the emitting side
        if kind == LIGHT_RECT:
            c0 = position - axis_u - axis_v - p
            c1 = position + axis_u - axis_v - p
            c2 = position + axis_u + axis_v - p
            c3 = position - axis_u + axis_v - p
            unshadowed = wp.pi * (
                clipped_triangle_form_factor(n, c0, c1, c2) + clipped_triangle_form_factor(n, c0, c2, c3)
            )
        else:
            unshadowed = wp.pi * disk_polygon_form_factor(n, position - p, axis_u, axis_v)
    if unshadowed <= 0.0:
        return wp.vec3(0.0)
    seen = float(0.0)
    total = float(0.0)
    for i in range(samples):
        s = stratum(i, samples, rows, wp.randf(state), wp.randf(state), shift_u, shift_v)
        w = wp.vec3(0.0)
        length = float(0.0)
        weight = float(0.0)
        if kind == LIGHT_SPHERE:
            d = position - p
            distance = wp.length(d)
            axis = d / distance
            sin_max = radius / distance
            w = cone_direction(axis, wp.sqrt(wp.max(1.0 - sin_max * sin_max, 0.0)), s)
            along = wp.dot(w, d)
            length = along - wp.sqrt(wp.max(radius * radius - (distance * distance - along * along), 0.0))
            weight = wp.max(wp.dot(n, w), 0.0)
        else:
            q = wp.vec3(0.0)
            if kind == LIGHT_RECT:
                q = position + (2.0 * s[0] - 1.0) * axis_u + (2.0 * s[1] - 1.0) * axis_v
            else:
                disk = concentric_disk(s[0], s[1])
                q = position + disk[0] * axis_u + disk[1] * axis_v
            d = q - p
            length = wp.length(d)
            if length > 0.0:
                w = d / length
                weight = wp.max(wp.dot(n, w), 0.0) * wp.max(-wp.dot(direction, w), 0.0) / (length * length)
        if weight > 0.0:
            total += weight
            if not wp.mesh_query_ray_anyhit(mesh, origin, w, length):
                seen += weight
    if total <= 0.0:
        return wp.vec3(0.0)
    return color * (unshadowed * seen / total)


@wp.struct
class Lights:
    """The stage's non-dome lights (see :func:`warp_ao.irradiance.pack_lights`), each field of shape [light_count]."""

    kind: wp.array(dtype=wp.int32)
    """``LIGHT_*`` kind."""
    position: wp.array(dtype=wp.vec3)
    """Centre (stage units)."""
    direction: wp.array(dtype=wp.vec3)
    """Unit -Z axis of the light: where a distant light travels, where an area light emits."""
    axis_u: wp.array(dtype=wp.vec3)
    """Half-width vector of a rect, radius vector along X of a disk (stage units)."""
    axis_v: wp.array(dtype=wp.vec3)
    """Half-height vector of a rect, radius vector along Y of a disk (stage units)."""
    radius: wp.array(dtype=wp.float32)
    """Sphere radius (stage units)."""
    cos_half: wp.array(dtype=wp.float32)
    """Cosine of a distant light's angular radius (1 for the others)."""
    color: wp.array(dtype=wp.vec3)
    """Irradiance of distant and point lights, radiance of area lights, per channel."""


@wp.func
def all_lights(
    mesh: wp.uint64,
    p: wp.vec3,
    n: wp.vec3,
    origin: wp.vec3,
    lights: Lights,
    samples: int,
    rows: int,
    seed: int,
    offset: int,
) -> wp.vec3:
    """Sum of :func:`direct_light` over every light; light ``k`` draws from ``(seed, offset * light_count + k)``."""
    total = wp.vec3(0.0)
    count = lights.kind.shape[0]
    for k in range(count):
        total += direct_light(
            mesh,
            p,
            n,
            origin,
            lights.kind[k],
            lights.position[k],
            lights.direction[k],
            lights.axis_u[k],
            lights.axis_v[k],
            lights.radius[k],
            lights.cos_half[k],
            lights.color[k],
            samples,
            rows,
            seed,
            offset * count + k,
        )
    return total


@wp.kernel
def direct_kernel(
    mesh: wp.uint64,
    positions: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    lights: Lights,
    steps: wp.array(dtype=wp.vec3),
    samples: int,
    rows: int,
    seed: int,
    ray_offset: float,
    first: int,
    irradiance: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    n = normals[i]
    length = wp.length(n)
    if not (length > 0.0):
        irradiance[i] = wp.vec3(0.0)
        return
    n = n / length
    p = positions[i]
    # Shadow rays start off the surface and along it into the vertex's own triangles (``surface_step``), so a
    # vertex lying on another surface (a floor's edge under a wall) takes the limit from inside its triangles.
    irradiance[i] = all_lights(
        mesh,
        p,
        n,
        p + (n + steps[i]) * ray_offset,
        lights,
        samples,
        rows,
        seed,
        i,
    )


@wp.kernel
def leaf_values_kernel(
    vertex_node: wp.array(dtype=wp.int32),
    albedo: wp.array(dtype=wp.vec3),
    irradiance: wp.array(dtype=wp.vec3),
    node_value: wp.array(dtype=wp.vec3),
):
    """Leaf values ``albedo * irradiance`` (an all-ones albedo passes irradiance through)."""
    i = wp.tid()
    node_value[vertex_node[i]] = wp.cw_mul(albedo[i], irradiance[i])


@wp.kernel
def refit_values_kernel(
    level_nodes: wp.array(dtype=wp.int32),
    node_skip: wp.array(dtype=wp.int32),
    node_area: wp.array(dtype=wp.float32),
    node_value: wp.array(dtype=wp.vec3),
):
    """Inner node: area-weighted mean value of its children."""
    node = level_nodes[wp.tid()]
    end = node_skip[node]
    area = float(0.0)
    weighted = wp.vec3(0.0)
    plain = wp.vec3(0.0)
    count = float(0.0)
    child = node + 1
    while child < end:
        a = node_area[child]
        area += a
        weighted += a * node_value[child]
        plain += node_value[child]
        count += 1.0
        child = node_skip[child]
    if area > 0.0:
        node_value[node] = weighted / area
    else:
        node_value[node] = plain / count


@wp.kernel
def gather_kernel(
    nodes: HierarchyArrays,
    surface: SurfaceArrays,
    node_value: wp.array(dtype=wp.vec3),
    mode: int,
    refine_squared: float,
    near_squared: float,
    first: int,
    out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    me = surface.vertex_node[i]
    n = nodes.normal[me]
    if wp.length(n) <= 0.0:
        out[i] = wp.vec3(0.0)
        return
    # The limit from inside the vertex's own triangles (0 step for an inner vertex: the vertex itself).
    p = nodes.position[me] + surface.vertex_step[i] * (GATHER_STEP * nodes.radius[me])
    same_point = 1.0e-8 * nodes.radius[me] * nodes.radius[me]
    node_count = nodes.skip.shape[0]
    total = wp.vec3(0.0)
    node = int(0)
    while node < node_count:
        d = nodes.position[node] - p
        r2 = wp.dot(d, d)
        skip = nodes.skip[node]
        rad = nodes.radius[node]
        if skip > node + 1 and r2 < refine_squared * rad * rad:
            node = node + 1
        else:
            if skip == node + 1 and node != me and r2 < near_squared * rad * rad:
                # Near field: the exact, horizon-clipped form factor of the element's third of each triangle.
                emitter = nodes.vertex[node]
                for k in range(surface.vertex_triangle_start[emitter], surface.vertex_triangle_start[emitter + 1]):
                    t = surface.vertex_triangles[k]
                    ia = surface.triangles[3 * t]
                    ib = surface.triangles[3 * t + 1]
                    ic = surface.triangles[3 * t + 2]
                    if ia != i and ib != i and ic != i:
                        qa = nodes.position[surface.vertex_node[ia]] - p
                        qb = nodes.position[surface.vertex_node[ib]] - p
                        qc = nodes.position[surface.vertex_node[ic]] - p
                        closest = wp.min(wp.dot(qa, qa), wp.min(wp.dot(qb, qb), wp.dot(qc, qc)))
                        facing = wp.dot(wp.cross(qb - qa, qc - qa), (qa + qb + qc) / 3.0)
                        # facing < 0: the triangle's front faces the receiver (it reflects); > 0: its back does.
                        wanted = (mode == GATHER_EMITTED and facing < 0.0) or (mode == GATHER_BLOCKED and facing > 0.0)
                        if closest > same_point and wanted:
                            total += node_value[node] * (clipped_triangle_form_factor(n, qa, qb, qc) / 3.0)
            elif node != me and r2 > 0.0:
                if skip == node + 1:
                    # An element's disk sits at the centroid of the area it stands for.
                    d = d + nodes.centroid_offset[node]
                    r2 = wp.dot(d, d)
                r = wp.sqrt(r2)
                v = d / r
                cos_r = wp.dot(n, v)
                if cos_r > 0.0:
                    area = nodes.area[node]
                    projected = float(0.0)
                    if skip == node + 1:
                        facing = -wp.dot(nodes.normal[node], v)
                        if mode == GATHER_BLOCKED:
                            facing = -facing
                        projected = area * wp.max(facing, 0.0)
                    else:
                        # A group: its directed area plus a quarter of the area its normals cancel (a closed,
                        # sphere-like part shows a quarter of its area from any side).
                        s = nodes.flux[node]
                        facing = -wp.dot(s, v)
                        if mode == GATHER_BLOCKED:
                            facing = -facing
                        projected = wp.max(facing, 0.0) + 0.25 * wp.max(area - wp.length(s), 0.0)
                    if projected > 0.0:
                        total += node_value[node] * (projected * cos_r / (wp.pi * r2 + area))
            node = skip
    out[i] = total


@wp.kernel
def subtract_kernel(gathered: wp.array(dtype=wp.vec3), blocked: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    g = gathered[i] - blocked[i]
    out[i] = wp.vec3(wp.max(g[0], 0.0), wp.max(g[1], 0.0), wp.max(g[2], 0.0))


@wp.func
def sh_irradiance(sh: wp.array(dtype=wp.vec3), d: wp.vec3) -> wp.vec3:
    """Irradiance for unit normal ``d`` from 9 order-2 SH radiance coefficients (Ramamoorthi & Hanrahan 2001)."""
    x = d[0]
    y = d[1]
    z = d[2]
    c1 = 0.429043
    c2 = 0.511664
    c3 = 0.743125
    c4 = 0.886227
    c5 = 0.247708
    e = c4 * sh[0] + 2.0 * c2 * (sh[3] * x + sh[1] * y + sh[2] * z)
    e += c1 * sh[8] * (x * x - y * y) + c3 * sh[6] * (z * z) - c5 * sh[6]
    e += 2.0 * c1 * (sh[4] * (x * y) + sh[7] * (x * z) + sh[5] * (y * z))
    return wp.vec3(wp.max(e[0], 0.0), wp.max(e[1], 0.0), wp.max(e[2], 0.0))


@wp.kernel
def environment_kernel(
    accessibility: wp.array(dtype=wp.float32),
    bent_normal: wp.array(dtype=wp.vec3),
    sh: wp.array(dtype=wp.vec3),
    out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    b = bent_normal[i]
    length = wp.length(b)
    if length > 0.0:
        b = b / length
    out[i] = accessibility[i] * sh_irradiance(sh, b)


def direct(
    mesh_id,
    positions,
    normals,
    lights,
    irradiance,
    *,
    samples: int,
    rows: int,
    seed: int,
    ray_offset: float,
    steps=None,
    first: int = 0,
    count: int | None = None,
    device: str = "cpu",
) -> None:
    """Direct irradiance of every light, shadowed through the BVH, for a range of receivers.

    Args:
        mesh_id: ``wp.Mesh`` id of the occluders.
        positions: Receiver positions (stage units), vec3, shape [receiver_count].
        normals: Receiver normals (zero: no light), vec3, shape [receiver_count].
        lights: The stage's non-dome lights, a :class:`Lights`.
        irradiance: Output irradiance, vec3, shape [receiver_count].
        samples: Shadow rays per area light or angled DistantLight.
        rows: Stratification rows for ``samples``.
        seed: Random seed; a receiver's rays depend only on it and the receiver's index.
        ray_offset: Shadow-ray origins are moved this far along the normal (stage units).
        steps: Unit steps along the surface into each receiver's own triangles (``surface_step``), vec3, shape
            [receiver_count]: origins also move ``ray_offset`` along them; None for none.
        first: First receiver of this launch.
        count: Receivers in this launch; default all from ``first``.
        device: Warp device.
    """
    count = positions.shape[0] - first if count is None else count
    if steps is None:
        steps = wp.zeros(positions.shape[0], dtype=wp.vec3, device=device)
    wp.launch(
        direct_kernel,
        dim=count,
        inputs=[
            mesh_id,
            positions,
            normals,
            lights,
            steps,
            int(samples),
            int(rows),
            int(seed),
            float(ray_offset),
            int(first),
        ],
        outputs=[irradiance],
        device=device,
    )


def refit_values(
    levels,
    node_skip,
    vertex_node,
    node_area,
    albedo,
    irradiance,
    node_value,
    *,
    device="cpu",
) -> None:
    """Leaf values ``albedo * irradiance``, then every inner node's area-weighted mean of its children.

    Args:
        levels: Inner-node indices per depth, deepest first, int32 arrays.
        node_skip: Preorder skip index per node, shape [node_count].
        vertex_node: Leaf node per vertex, shape [vertex_count].
        node_area: Node areas (stage units squared), shape [node_count].
        albedo: Per-vertex multiplier, vec3, shape [vertex_count].
        irradiance: Per-vertex irradiance, vec3, shape [vertex_count].
        node_value: Output area-weighted mean values, vec3, shape [node_count].
        device: Warp device.
    """
    wp.launch(
        leaf_values_kernel,
        dim=vertex_node.shape[0],
        inputs=[vertex_node, albedo, irradiance],
        outputs=[node_value],
        device=device,
    )
    for level in levels:
        wp.launch(
            refit_values_kernel,
            dim=level.shape[0],
            inputs=[level, node_skip, node_area],
            outputs=[node_value],
            device=device,
        )


def gather(
    nodes: HierarchyArrays,
    surface: SurfaceArrays,
    node_value,
    out,
    *,
    mode: int,
    refine: float,
    near_field: float,
    first: int = 0,
    count: int | None = None,
    device: str = "cpu",
) -> None:
    """One disk-transfer pass over a range of receivers (every vertex is a receiver).

    Args:
        nodes: The disk's hierarchy (:class:`~warp_ao.kernels.hierarchy.HierarchyArrays`: skip, position, normal,
            area, radius, centroid offset, ``flux`` (the vector areas of elements and groups) and vertex are read).
        surface: Its triangles and per-vertex data (:class:`~warp_ao.kernels.hierarchy.SurfaceArrays`): receivers
            move :data:`GATHER_STEP` element radii along ``vertex_step``, into their own triangles.
        node_value: Reflected (``GATHER_EMITTED``) or blocked (``GATHER_BLOCKED``) light per node, ``pi`` times a
            radiance (irradiance units), vec3, shape [node_count].
        out: Output irradiance per vertex, vec3, shape [vertex_count].
        mode: ``GATHER_EMITTED`` or ``GATHER_BLOCKED``.
        refine: Descend into a group closer than this many bounding radii.
        near_field: Elements closer than this many disk radii use exact triangle form factors.
        first: First receiver of this launch.
        count: Receivers in this launch; default all from ``first``.
        device: Warp device.
    """
    count = surface.vertex_node.shape[0] - first if count is None else count
    if count <= 0:
        return
    wp.launch(
        gather_kernel,
        dim=count,
        inputs=[
            nodes,
            surface,
            node_value,
            int(mode),
            float(min(refine * refine, 3.0e38)),
            float(near_field * near_field),
            int(first),
        ],
        outputs=[out],
        device=device,
    )


def subtract(gathered, blocked, out, *, device: str = "cpu") -> None:
    """``out = max(gathered - blocked, 0)`` per component; vec3 arrays of one shape."""
    wp.launch(subtract_kernel, dim=gathered.shape[0], inputs=[gathered, blocked], outputs=[out], device=device)


def environment(accessibility, bent_normal, sh, out, *, device: str = "cpu") -> None:
    """Environment irradiance ``accessibility * E_sh(bent normal)``.

    Args:
        accessibility: Per-receiver accessibility in [0, 1], float32, shape [receiver_count].
        bent_normal: Per-receiver bent normal (world space), vec3, shape [receiver_count].
        sh: Nine order-2 SH coefficients of the dome's radiance in world space, vec3, shape [9].
        out: Output irradiance, vec3, shape [receiver_count].
        device: Warp device.
    """
    wp.launch(
        environment_kernel,
        dim=accessibility.shape[0],
        inputs=[accessibility, bent_normal, sh],
        outputs=[out],
        device=device,
    )

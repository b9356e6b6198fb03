"""Primary-ray casting for the preview renderer: one ray per (sub)pixel against a ``wp.Mesh`` BVH.

Each ray returns the hit triangle, the barycentric interpolation of per-corner values (any primvar, expanded on the
host to three values per triangle so that vertex, faceVarying, uniform and constant interpolation are handled
alike), the cosine between the view ray and the interpolated shading normal, and the hit distance. Shading and
colour mapping happen on the host.

Camera model (USD convention): the camera looks along its local -Z with +Y up. ``right`` and ``up`` are world
vectors already scaled to the half extent of the image plane: tangent of the half field of view for a perspective
camera (the plane at distance 1), half width and height in world units for an orthographic one.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def interpolate_corners(values: wp.array(dtype=wp.vec3), face: int, u: float, v: float) -> wp.vec3:
    """Barycentric interpolation of triangle ``face``'s three corner values, as ``wp.mesh_query_ray`` defines
    ``(u, v)``: ``u * c0 + v * c1 + (1 - u - v) * c2``."""
    c0 = values[face * 3 + 0]
    c1 = values[face * 3 + 1]
    c2 = values[face * 3 + 2]
    return c0 * u + c1 * v + c2 * (1.0 - u - v)


@wp.kernel
def primary_ray_kernel(
    mesh: wp.uint64,
    corner_values: wp.array(dtype=wp.vec3),
    corner_normals: wp.array(dtype=wp.vec3),
    eye: wp.vec3,
    forward: wp.vec3,
    right: wp.vec3,
    up: wp.vec3,
    orthographic: int,
    width: int,
    height: int,
    first_row: int,
    max_distance: float,
    face: wp.array2d(dtype=wp.int32),
    value: wp.array2d(dtype=wp.vec3),
    facing: wp.array2d(dtype=wp.float32),
    depth: wp.array2d(dtype=wp.float32),
):
    """Cast the primary ray of pixel ``(first_row + i, j)``; rows run top to bottom.

    Args:
        mesh: ``wp.Mesh`` id of every triangle in the scene (world units, shifted like the points).
        corner_values: Value at each triangle corner, shape [triangle_count * 3] (NaN where a mesh has none).
        corner_normals: Unit shading normal at each triangle corner, shape [triangle_count * 3].
        eye: Camera position (perspective) or the centre of the image plane (orthographic), world units.
        forward: Unit view direction (the camera's -Z).
        right: Camera +X scaled to the half width of the image plane (see the module docstring).
        up: Camera +Y scaled to the half height of the image plane.
        orthographic: 1 for parallel rays along ``forward``, 0 for a pinhole at ``eye``.
        width: Image width in pixels.
        height: Image height in pixels.
        first_row: Row of launch index 0 (launches may cover a band of rows).
        max_distance: Ignore hits farther than this along the ray (world units).
        face: Output, hit triangle or -1 for a miss, shape [height, width].
        value: Output, interpolated corner value (zero on a miss), shape [height, width].
        facing: Output, |cos| between the ray and the shading normal in [0, 1] (zero on a miss), shape [height, width].
        depth: Output, hit distance along the unit ray (``inf`` on a miss), world units, shape [height, width].
    """
    i, j = wp.tid()
    row = first_row + i
    # Pixel centres; x from -1 (left) to 1 (right), y from 1 (top) to -1 (bottom).
    x = (2.0 * (float(j) + 0.5) / float(width)) - 1.0
    y = 1.0 - (2.0 * (float(row) + 0.5) / float(height))
    origin = eye
    direction = forward
    if orthographic != 0:
        origin = eye + right * x + up * y
    else:
        direction = wp.normalize(forward + right * x + up * y)
    hit = wp.mesh_query_ray(mesh, origin, direction, max_distance)
    if hit.result:
        face[row, j] = hit.face
        value[row, j] = interpolate_corners(corner_values, hit.face, hit.u, hit.v)
        n = interpolate_corners(corner_normals, hit.face, hit.u, hit.v)
        length = wp.length(n)
        if length > 0.0:
            facing[row, j] = wp.abs(wp.dot(n, direction)) / length
        else:
            facing[row, j] = wp.abs(wp.dot(hit.normal, direction))
        depth[row, j] = hit.t
    else:
        face[row, j] = -1
        value[row, j] = wp.vec3(0.0, 0.0, 0.0)
        facing[row, j] = 0.0
        depth[row, j] = wp.inf

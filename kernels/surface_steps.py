"""Surface steps: each vertex's unit step along the surface, towards the middle of its own triangles, that ray origins
take beside their offset along the normal (the microbuffer's near-field rays, the burial walks, a ray tracer's).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def surface_step(
    p: wp.vec3,
    n: wp.vec3,
    vertex: wp.int32,
    node_position: wp.array(dtype=wp.vec3),
    vertex_node: wp.array(dtype=wp.int32),
    triangles: wp.array(dtype=wp.int32),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
):
    """Unit direction along the surface from a vertex towards the middle of its own triangles (0 where there is
    none). Ray origins (near-field rays, inside tests, a ray tracer's) start ``ray_offset`` above the vertex and as
    far again along this step.

    At a box's inner corner a split vertex's normal lies in the plane of the wall that rises there, so a point
    straight above the vertex sits on that wall within float rounding and either side can win (a receiver that reads
    0.22 reads 0 on the next frame). The step moves it off the wall to the side its own face is on.
    """
    toward = wp.vec3(0.0)
    scale = float(0.0)
    for k in range(vertex_triangle_start[vertex], vertex_triangle_start[vertex + 1]):
        tri = vertex_triangles[k]
        offset = (
            node_position[vertex_node[triangles[3 * tri]]]
            + node_position[vertex_node[triangles[3 * tri + 1]]]
            + node_position[vertex_node[triangles[3 * tri + 2]]]
        ) / 3.0 - p
        toward += offset
        scale += wp.length(offset)
    along = toward - wp.dot(toward, n) * n
    length = wp.length(along)
    if length <= 1.0e-3 * scale:
        # Triangles all round (an inner vertex of a regular mesh): no side to step to, and rounding would pick one.
        return wp.vec3(0.0)
    along = along / length
    # Once more, as the first projection cancels most of a nearly normal ``toward``.
    return wp.normalize(along - wp.dot(along, n) * n)


@wp.kernel
def surface_step_kernel(
    vertex_node: wp.array(dtype=wp.int32),
    node_position: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.vec3),
):
    v = wp.tid()
    me = vertex_node[v]
    step[v] = surface_step(
        node_position[me],
        node_normal[me],
        v,
        node_position,
        vertex_node,
        triangles,
        vertex_triangle_start,
        vertex_triangles,
    )


def surface_steps(
    vertex_node,
    node_position,
    node_normal,
    triangles,
    vertex_triangle_start,
    vertex_triangles,
    step,
    *,
    device="cpu",
    record_cmd: bool = False,
):
    """Every vertex's step along the surface that ray origins take (see ``surface_step``).

    Args:
        vertex_node, node_position, node_normal, triangles, vertex_triangle_start, vertex_triangles: As in
            :func:`warp_ao.kernels.microbuffer.microbuffer_pass`.
        step: Output unit directions perpendicular to the vertex normals (0 where a vertex has no triangle), vec3,
            shape [vertex_count].
        device: Warp device.
        record_cmd: As in :func:`warp_ao.kernels.microbuffer.microbuffer_pass`.

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    return wp.launch(
        surface_step_kernel,
        dim=vertex_node.shape[0],
        inputs=[vertex_node, node_position, node_normal, triangles, vertex_triangle_start, vertex_triangles],
        outputs=[step],
        device=device,
        record_cmd=record_cmd,
    )

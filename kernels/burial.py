"""Burial and folds: winding numbers of closed parts at each vertex, from a walk of the threaded hierarchy (exact
triangle solid angles near, dipoles far). A receiver inside another closed part, or inside its own part where it
folds into itself, sees only that part's inside.
"""

import warp as wp

from warp_ao.kernels.form_factors import triangle_winding, winding_term

wp.set_module_options({"enable_backward": False})

BURIAL_CLOSED = wp.constant(1)
"""Node flag: a closed part has elements below the node (open parts add no winding number)."""
BURIAL_WHOLE = wp.constant(2)
"""Node flag: every element of each part below the node is below it (it holds whole parts)."""


@wp.struct
class BurialTree:
    """What a winding-number walk reads (:func:`closed_winding`): the threaded hierarchy, each node's part and
    :func:`warp_ao.hierarchy.burial_flags`, the leaves' vertices, every vertex's orientation and surface step, and
    the triangles."""

    node_skip: wp.array(dtype=wp.int32)
    node_position: wp.array(dtype=wp.vec3)
    node_normal: wp.array(dtype=wp.vec3)
    node_area: wp.array(dtype=wp.float32)
    node_radius: wp.array(dtype=wp.float32)
    node_reach: wp.array(dtype=wp.float32)
    node_dipole: wp.array(dtype=wp.vec3)
    node_part: wp.array(dtype=wp.int32)
    node_burial_flags: wp.array(dtype=wp.int32)
    node_vertex: wp.array(dtype=wp.int32)
    vertex_node: wp.array(dtype=wp.int32)
    vertex_orientation: wp.array(dtype=wp.float32)
    vertex_step: wp.array(dtype=wp.vec3)
    triangles: wp.array(dtype=wp.int32)
    vertex_triangle_start: wp.array(dtype=wp.int32)
    vertex_triangles: wp.array(dtype=wp.int32)


@wp.func
def closed_winding(
    p: wp.vec3,
    origin: wp.vec3,
    my_part: wp.int32,
    own_only: bool,
    tree: BurialTree,
    refine_squared: float,
    near_squared: float,
):
    """Winding number at ``origin`` of the closed parts other than ``my_part`` or, with ``own_only``, of
    ``my_part`` alone (groups of several parts are then opened, not taken as dipoles)."""
    inside = float(0.0)
    node_count = tree.node_skip.shape[0]
    node = int(0)
    while node < node_count:
        skip = tree.node_skip[node]
        flags = tree.node_burial_flags[node]
        part = tree.node_part[node]
        same_part = part == my_part
        if (flags & BURIAL_CLOSED) == 0 or (own_only and not same_part and part >= 0) or (not own_only and same_part):
            # Open parts bound nothing; the walk of the other parts leaves the receiver's own out, and that of the
            # own part every other part.
            node = skip
            continue
        d = tree.node_position[node] - p
        r2 = wp.dot(d, d)
        rad = tree.node_radius[node]
        reach = wp.max(tree.node_reach[node], rad)
        if (flags & BURIAL_WHOLE) != 0 and r2 > reach * reach:
            # Whole closed parts seen from outside every triangle's reach: their winding number is exactly 0.
            node = skip
            continue
        leaf = skip == node + 1
        if not leaf and (r2 < refine_squared * rad * rad or r2 < reach * reach or (own_only and part < 0)):
            node = node + 1
            continue
        if leaf and (r2 < near_squared * rad * rad or r2 < reach * reach):
            # Near elements add their triangles' exact share (a dipole's, even softened, climbs to a half just
            # outside a surface): a third per corner, as the element dipoles hold a third of each triangle.
            emitter = tree.node_vertex[node]
            orientation = tree.vertex_orientation[emitter]
            for k in range(tree.vertex_triangle_start[emitter], tree.vertex_triangle_start[emitter + 1]):
                tri = tree.vertex_triangles[k]
                qa = tree.node_position[tree.vertex_node[tree.triangles[3 * tri]]] - origin
                qb = tree.node_position[tree.vertex_node[tree.triangles[3 * tri + 1]]] - origin
                qc = tree.node_position[tree.vertex_node[tree.triangles[3 * tri + 2]]] - origin
                inside += orientation * triangle_winding(qa, qb, qc) / 3.0
        elif r2 > 0.0:
            inside += winding_term(tree.node_dipole[node], d, r2, tree.node_area[node], leaf)
        node = skip
    return inside


@wp.kernel
def burial_kernel(
    tree: BurialTree,
    refine_squared: float,
    near_squared: float,
    ray_offset: float,
    vertex_offset: wp.int32,
    winding: wp.array(dtype=wp.float32),
):
    v = wp.tid() + vertex_offset
    me = tree.vertex_node[v]
    p = tree.node_position[me]
    # Measured where the microbuffer's near-field rays start, so that a receiver and its rays agree on the side.
    # The receiver's own part is left out: its winding number there is about 0 unless the part folds into itself,
    # which self_burial_kernel finds for the receivers that need it.
    origin = p + ray_offset * (tree.node_normal[me] + tree.vertex_step[v])
    winding[v] = closed_winding(p, origin, tree.node_part[me], False, tree, refine_squared, near_squared)


@wp.kernel
def self_burial_kernel(
    receiver_node: wp.array(dtype=wp.int32),
    tree: BurialTree,
    vertex_winding: wp.array(dtype=wp.float32),
    refine_squared: float,
    near_squared: float,
    ray_offset: float,
    buried_low: float,
    buried_high: float,
    gate: float,
    receiver_offset: wp.int32,
    accessibility: wp.array(dtype=wp.float32),
):
    i = wp.tid() + receiver_offset
    me = receiver_node[i]
    my_vertex = tree.node_vertex[me]
    if accessibility[i] >= gate or accessibility[i] <= 0.0 or tree.vertex_orientation[my_vertex] <= 0.0:
        # Inside a fold a receiver's walk finds little open (under a fifth on every scene measured): only those
        # need the test. Open parts enclose nothing and inward ones are 0 already.
        return
    p = tree.node_position[me]
    origin = p + ray_offset * (tree.node_normal[me] + tree.vertex_step[my_vertex])
    own = closed_winding(p, origin, tree.node_part[me], True, tree, refine_squared, near_squared)
    other = vertex_winding[my_vertex]
    faded = wp.smoothstep(buried_low, buried_high, other)
    total = wp.smoothstep(buried_low, buried_high, other + own)
    if total > faded:
        # The walk's result holds the other parts' fade already; add the rest.
        accessibility[i] = accessibility[i] * (1.0 - total) / (1.0 - faded)


def burial_tree(
    *,
    node_skip,
    node_position,
    node_normal,
    node_area,
    node_radius,
    node_reach,
    node_dipole,
    node_part,
    node_burial_flags,
    node_vertex,
    vertex_node,
    vertex_orientation,
    vertex_step,
    triangles,
    vertex_triangle_start,
    vertex_triangles,
) -> BurialTree:
    """The arrays of :func:`burial_pass` and :func:`self_burial_pass` in one :class:`BurialTree`.

    Args:
        node_skip, node_position, node_normal, node_area, node_radius, node_dipole, node_part, node_vertex,
            vertex_node, triangles, vertex_triangle_start, vertex_triangles: As in
            :func:`warp_ao.kernels.shadow_sum.occlusion_pass`.
        node_reach: As in :class:`warp_ao.kernels.hierarchy.HierarchyArrays`.
        vertex_orientation: As in :class:`warp_ao.kernels.hierarchy.SurfaceArrays`.
        node_burial_flags: :func:`warp_ao.hierarchy.burial_flags`, int32, shape [node_count].
        vertex_step: As in :class:`warp_ao.kernels.hierarchy.SurfaceArrays`: winding numbers are measured where
            the rays start.

    Returns:
        The struct; it holds the arrays themselves, so later contents (a new frame's refit) are what it reads.
    """
    tree = BurialTree()
    tree.node_skip = node_skip
    tree.node_position = node_position
    tree.node_normal = node_normal
    tree.node_area = node_area
    tree.node_radius = node_radius
    tree.node_reach = node_reach
    tree.node_dipole = node_dipole
    tree.node_part = node_part
    tree.node_burial_flags = node_burial_flags
    tree.node_vertex = node_vertex
    tree.vertex_node = vertex_node
    tree.vertex_orientation = vertex_orientation
    tree.vertex_step = vertex_step
    tree.triangles = triangles
    tree.vertex_triangle_start = vertex_triangle_start
    tree.vertex_triangles = vertex_triangles
    return tree


def burial_pass(
    tree: BurialTree,
    winding,
    *,
    refine: float,
    near_field: float,
    ray_offset: float,
    vertex_start: int = 0,
    vertex_count: int | None = None,
    device: str = "cpu",
) -> None:
    """Winding number of the other closed parts at every vertex: about 1 inside one of them, 0 outside.

    The walk accepts a group's dipole (its summed oriented area) beyond ``refine`` bounding radii and uses the
    exact solid angles of the triangles of elements within ``near_field`` disk radii. Nodes of the vertex's own
    part and of open parts are skipped, and so are whole closed parts whose triangles all lie farther than their
    reach: seen from outside, a closed surface's winding number is 0, so a vertex far from every other part walks
    almost nothing.

    Args:
        tree: The hierarchy, parts and triangles (:func:`burial_tree`).
        winding: Output winding number per vertex, float32, shape [vertex_count].
        refine: Accept a group's dipole beyond this many bounding radii.
        near_field: Sum the exact triangles of elements closer than this many disk radii.
        ray_offset: Measure from this far above the surface along the vertex normal (world units).
        vertex_start: First vertex of this launch.
        vertex_count: Vertices in this launch; default all from ``vertex_start``.
        device: Warp device.
    """
    if vertex_count is None:
        vertex_count = tree.vertex_node.shape[0] - vertex_start
    if vertex_count <= 0:
        return
    wp.launch(
        burial_kernel,
        dim=vertex_count,
        inputs=[
            tree,
            float(min(refine * refine, 3.0e38)),
            float(min(near_field * near_field, 3.0e38)),
            float(ray_offset),
            int(vertex_start),
        ],
        outputs=[winding],
        device=device,
    )


def self_burial_pass(
    receiver_node,
    tree: BurialTree,
    vertex_winding,
    accessibility,
    *,
    refine: float,
    near_field: float,
    ray_offset: float,
    buried: tuple[float, float],
    gate: float,
    receiver_start: int = 0,
    receiver_count: int | None = None,
    device: str = "cpu",
    record_cmd: bool = False,
):
    """Fade receivers that lie inside their own closed part (a part folded into itself, a tight elbow) to 0.

    Runs after :func:`warp_ao.kernels.microbuffer.microbuffer_pass`, on the receivers whose accessibility it found
    under ``gate``: the winding number of the receiver's own part at the point its near-field rays start (exact
    triangles near, dipoles far; about 0 on an unfolded surface) is added to that of the other parts
    (``vertex_winding``) and the fade over ``buried`` is applied to the rest.

    Args:
        receiver_node: As in :func:`warp_ao.kernels.microbuffer.microbuffer_pass`.
        tree: The hierarchy, parts and triangles (:func:`burial_tree`).
        vertex_winding: Winding number of the other closed parts per vertex (:func:`burial_pass`), float32,
            shape [vertex_count].
        accessibility: Per-receiver accessibility from :func:`warp_ao.kernels.microbuffer.microbuffer_pass`, updated in
            place, float32, shape [receiver_count].
        refine, near_field, ray_offset: As in :func:`burial_pass`.
        buried: Winding numbers over which a receiver fades to 0, as in
            :func:`warp_ao.kernels.microbuffer.microbuffer_settings`.
        gate: Receivers at or above this accessibility are left as they are.
        receiver_start, receiver_count, device, record_cmd: As in
            :func:`warp_ao.kernels.microbuffer.microbuffer_pass`.

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    if receiver_count is None:
        receiver_count = receiver_node.shape[0] - receiver_start
    if receiver_count <= 0:
        return
    return wp.launch(
        self_burial_kernel,
        dim=receiver_count,
        inputs=[
            receiver_node,
            tree,
            vertex_winding,
            float(min(refine * refine, 3.0e38)),
            float(min(near_field * near_field, 3.0e38)),
            float(ray_offset),
            float(buried[0]),
            float(buried[1]),
            float(gate),
            int(receiver_start),
        ],
        outputs=[accessibility],
        device=device,
        record_cmd=record_cmd,
    )

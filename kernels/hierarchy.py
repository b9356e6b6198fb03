"""Bottom-up refit of the element hierarchy, once per frame.

The hierarchy is stored in depth-first preorder, the threaded ("next"/"child") layout of the seed:
a node's first child is the next node in memory (``node + 1``) and ``node_skip[node]`` is the node that
follows its whole subtree (its ``next``). A node is a leaf exactly when ``node_skip[node] == node + 1``.
The children of an inner node are therefore ``node + 1``, then ``node_skip`` of that, and so on until the
parent's own skip index. Refit runs level by level, deepest first, so children are done before parents.
"""

import warp as wp

from warp_ao.kernels.elements import QUARTIC_ENTRIES, normal_moment_t, normal_quartic_t, packed_moment

wp.set_module_options({"enable_backward": False})


@wp.struct
class HierarchyArrays:
    """The threaded hierarchy's nodes (elements, then groups in preorder), as
    :func:`warp_ao.kernels.elements.compute_elements` and :func:`refit_nodes` fill them: what the walks of the
    microbuffer (:mod:`warp_ao.kernels.microbuffer`) and of Bunnell's sum (:mod:`warp_ao.kernels.shadow_sum`) read.

    Attributes:
        skip: Next node in preorder after a node's subtree (``node + 1`` for a leaf), int32, shape [node_count].
        position: Element position or group centre (world units), vec3, shape [node_count].
        normal: Unit normal (0 where degenerate), vec3, shape [node_count].
        area: Area (world units squared), float32, shape [node_count].
        radius: Disk or bounding radius (world units), float32, shape [node_count].
        flux: Vector area, vec3, shape [node_count].
        moment: Second moment of the normals, ``sum(a n n^T)`` over the node's triangle thirds, ``normal_moment_t``,
            shape [node_count]: with ``area`` and ``flux`` it bounds the area a curved or folded node projects in
            each direction.
        quartic: Fourth moment of the normals (:data:`warp_ao.kernels.elements.QUARTIC_ENTRIES`), float32, shape
            [node_count, 15]: a group's projected area between those bounds (:func:`node_projected_area`).
        reach: Radius about ``position`` that covers the node's triangles (world units), float32, shape [node_count]:
            a receiver within it opens the group, and rasterises a leaf's triangles exactly, however far its disk.
        near: Radius about a group's position within which an element below it may be in the near field of a
            receiver of the same part (x) or of another part (y), vec2, shape [node_count] (leaf entries unused).
        centroid_offset: From an element's position to the centroid of the area it stands for, vec3,
            shape [node_count]: a far element's footprint is that of a disk there.
        spread: Second moment of the node's area about its centroid, ``normal_moment_t``, shape [node_count]: a far
            footprint is the ellipse with those moments as seen from the receiver (seen edge-on it stays round).
        side: Which side shadows (a ``SIDE_*`` of :mod:`warp_ao.kernels.elements`), int32, shape [node_count].
        part: Connected part of the node's elements, or -1 for a group of several, int32, shape [node_count].
        dipole: Oriented area vector of the closed parts below each node (the burial walks' and Bunnell's sum's
            winding numbers), vec3, shape [node_count].
        vertex: Vertex of each element (-1 for groups), int32, shape [node_count].
    """

    skip: wp.array(dtype=wp.int32)
    position: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    area: wp.array(dtype=wp.float32)
    radius: wp.array(dtype=wp.float32)
    flux: wp.array(dtype=wp.vec3)
    moment: wp.array(dtype=normal_moment_t)
    quartic: wp.array2d(dtype=wp.float32)
    reach: wp.array(dtype=wp.float32)
    near: wp.array(dtype=wp.vec2)
    centroid_offset: wp.array(dtype=wp.vec3)
    spread: wp.array(dtype=normal_moment_t)
    side: wp.array(dtype=wp.int32)
    part: wp.array(dtype=wp.int32)
    dipole: wp.array(dtype=wp.vec3)
    vertex: wp.array(dtype=wp.int32)


@wp.struct
class SurfaceArrays:
    """Per-vertex data and the triangles the walks' near fields take exactly.

    Attributes:
        vertex_node: Leaf node of each vertex, int32, shape [vertex_count].
        vertex_orientation: +1 on closed outward parts, -1 on closed inward parts, 0 on open parts, float32,
            shape [vertex_count].
        vertex_winding: Winding number of the other closed parts at each vertex
            (:func:`warp_ao.kernels.burial.burial_pass`), float32, shape [vertex_count].
        vertex_step: Each vertex's step along the surface (:func:`warp_ao.kernels.surface_steps.surface_steps`):
            near-field rays start at ``p + ray_offset * (n + step)``, vec3, shape [vertex_count].
        triangles: Vertex indices, three per triangle, int32, shape [3 * triangle_count].
        vertex_triangle_start: CSR row starts of each vertex's triangles, int32, shape [vertex_count + 1].
        vertex_triangles: The triangles of each vertex, int32, shape [3 * triangle_count].
    """

    vertex_node: wp.array(dtype=wp.int32)
    vertex_orientation: wp.array(dtype=wp.float32)
    vertex_winding: wp.array(dtype=wp.float32)
    vertex_step: wp.array(dtype=wp.vec3)
    triangles: wp.array(dtype=wp.int32)
    vertex_triangle_start: wp.array(dtype=wp.int32)
    vertex_triangles: wp.array(dtype=wp.int32)


@wp.func
def near_field_squared(radius: float, reach: float, near_squared: float, near_reach_squared: float):
    """Squared distance within which an element of this disk radius and reach shadows with its exact triangles
    (``near_squared``: squared disk radii; ``near_reach_squared``: squared reaches). The microbuffer walk's rule
    (``in_near_field``) and the groups' near radii (:func:`refit_nodes`) share it."""
    return wp.max(near_squared * radius * radius, near_reach_squared * reach * reach)


def near_field_squares(near_field: float, near_field_other: float | None, near_reach: float) -> list[float]:
    """The squared near fields the kernels compare squared distances with: the receiver's own part's and other
    parts' (never less than its own; None is the same) in disk radii, and the one in reaches. The walk and the near
    radii that guarantee it must use the same three."""
    near_other = near_field if near_field_other is None else max(near_field, near_field_other)
    return [float(min(x * x, 3.0e38)) for x in (near_field, near_other, near_reach)]


@wp.kernel
def refit_nodes_kernel(
    level_nodes: wp.array(dtype=wp.int32),
    node_skip: wp.array(dtype=wp.int32),
    node_centroid_offset: wp.array(dtype=wp.vec3),
    near_squared: float,
    near_other_squared: float,
    near_reach_squared: float,
    node_position: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    node_area: wp.array(dtype=wp.float32),
    node_radius: wp.array(dtype=wp.float32),
    node_dipole: wp.array(dtype=wp.vec3),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=normal_moment_t),
    node_quartic: wp.array2d(dtype=wp.float32),
    node_reach: wp.array(dtype=wp.float32),
    node_spread: wp.array(dtype=normal_moment_t),
    node_near: wp.array(dtype=wp.vec2),
):
    node = level_nodes[wp.tid()]
    end = node_skip[node]
    area = float(0.0)
    dipole = wp.vec3(0.0)
    flux = wp.vec3(0.0)
    moment = normal_moment_t()
    quartic = normal_quartic_t()
    weighted_position = wp.vec3(0.0)
    mean_position = wp.vec3(0.0)
    normal_sum = wp.vec3(0.0)
    count = float(0.0)
    child = node + 1
    while child < end:
        a = node_area[child]
        area += a
        # A group sits at the centroid of its area: its leaves' element centroids, not their vertices.
        weighted_position += a * (node_position[child] + node_centroid_offset[child])
        mean_position += node_position[child]
        normal_sum += a * node_normal[child]
        dipole += node_dipole[child]
        flux += node_flux[child]
        moment += node_moment[child]
        for k in range(QUARTIC_ENTRIES):
            quartic[k] += node_quartic[child, k]
        count += 1.0
        child = node_skip[child]
    position = mean_position / count
    if area > 0.0:
        position = weighted_position / area
    # Bounding radius: a sphere about the new centre that covers every child's sphere.
    radius = float(0.0)
    reach = float(0.0)
    # Second moment of the area about the new centre (parallel axes): the shape of the group's far footprint.
    spread = normal_moment_t()
    # Near radii: how close a receiver of the same part (x) or of another part (y) must come for an element below
    # to be in its near field; a leaf child's from its own radius and reach, a group child's as refitted already.
    near = wp.vec2(0.0)
    child = node + 1
    while child < end:
        offset = wp.length(node_position[child] - position)
        radius = wp.max(radius, offset + node_radius[child])
        reach = wp.max(reach, offset + node_reach[child])
        shift = node_position[child] + node_centroid_offset[child] - position
        spread += node_spread[child] + packed_moment(node_area[child] * wp.outer(shift, shift))
        child_near = node_near[child]
        if node_skip[child] == child + 1:
            child_radius = node_radius[child]
            child_reach = node_reach[child]
            child_near = wp.vec2(
                wp.sqrt(near_field_squared(child_radius, child_reach, near_squared, near_reach_squared)),
                wp.sqrt(near_field_squared(child_radius, child_reach, near_other_squared, near_reach_squared)),
            )
        near = wp.vec2(wp.max(near[0], offset + child_near[0]), wp.max(near[1], offset + child_near[1]))
        child = node_skip[child]
    length = wp.length(normal_sum)
    if length > 0.0:
        node_normal[node] = normal_sum / length
    else:
        node_normal[node] = wp.vec3(0.0)
    node_position[node] = position
    node_area[node] = area
    node_radius[node] = radius
    node_dipole[node] = dipole
    node_flux[node] = flux
    node_moment[node] = moment
    for k in range(QUARTIC_ENTRIES):
        node_quartic[node, k] = quartic[k]
    node_reach[node] = reach
    node_spread[node] = spread
    node_near[node] = near


@wp.kernel
def refit_weights_kernel(
    level_nodes: wp.array(dtype=wp.int32),
    node_skip: wp.array(dtype=wp.int32),
    node_area: wp.array(dtype=wp.float32),
    node_weight: wp.array(dtype=wp.float32),
):
    node = level_nodes[wp.tid()]
    end = node_skip[node]
    area = float(0.0)
    weighted = float(0.0)
    plain = float(0.0)
    count = float(0.0)
    child = node + 1
    while child < end:
        a = node_area[child]
        area += a
        weighted += a * node_weight[child]
        plain += node_weight[child]
        count += 1.0
        child = node_skip[child]
    if area > 0.0:
        node_weight[node] = weighted / area
    else:
        node_weight[node] = plain / count


def refit_nodes(
    levels,
    node_skip,
    node_position,
    node_normal,
    node_area,
    node_radius,
    node_dipole,
    node_flux,
    node_moment,
    node_quartic,
    node_reach,
    node_centroid_offset,
    node_spread,
    node_near,
    *,
    near_field: float,
    near_field_other: float | None,
    near_reach: float,
    device="cpu",
    record_cmd: bool = False,
):
    """Recompute every inner node from its children, deepest level first.

    Args:
        levels: Inner-node indices per depth, deepest first, each an int32 ``wp.array``.
        node_skip: Preorder skip ("next") index per node, int32, shape [node_count].
        node_position: Vertex position of a leaf; area-weighted mean of its elements' centroids for a group (world
            units), vec3, shape [node_count]; inner entries written.
        node_normal: Normalised area-weighted normal, vec3, shape [node_count]; inner entries written.
        node_area: Summed area (world units squared), float32, shape [node_count]; inner entries written.
        node_radius: Radius that covers the children's spheres, float32, shape [node_count]; inner entries written.
        node_dipole: Summed oriented area vectors, vec3, shape [node_count]; inner entries written.
        node_flux: Summed vector area of every element below (shorter than the area where normals disagree),
            vec3, shape [node_count]; leaf entries (from the elements) are read, inner entries written.
        node_moment: Summed second moment of the normals (``sum(a n n^T)``), ``normal_moment_t``, shape
            [node_count]; leaf entries are read, inner entries written.
        node_quartic: Summed fourth moment of the normals (see
            :data:`warp_ao.kernels.elements.QUARTIC_ENTRIES`), float32, shape [node_count, 15]; leaf rows are read,
            inner rows written.
        node_reach: Radius about the node's position that covers every triangle of its elements (world units),
            float32, shape [node_count]; leaf entries are read, inner entries written.
        node_centroid_offset: Offset from each leaf's vertex to its element's centroid (see
            :func:`warp_ao.kernels.elements.compute_elements`), vec3, shape [node_count]; leaf entries are read.
            Groups are placed at the area-weighted mean of their elements' centroids.
        node_spread: Second moment of the area about each node's centroid, ``sum over its area of (x - c)(x -
            c)^T dA`` (world units to the fourth), ``normal_moment_t``, shape [node_count]; leaf entries are read,
            inner entries written.
        node_near: Near radii (world units) for a receiver of the same part (x) and of another part (y): within
            them an element below the group may be in the receiver's near field (``near_field`` disk radii,
            ``near_field_other`` for another part, or ``near_reach`` times the element's reach; the microbuffer walk
            opens a group so close), vec2, shape [node_count]; inner entries written.
        near_field, near_field_other, near_reach: As in :func:`warp_ao.kernels.microbuffer.microbuffer_settings`.
        device: Warp device.
        record_cmd: Pack the launches (one per level) without running them and return them, to be run in order.

    Returns:
        The recorded launches with ``record_cmd``, else None.
    """
    near_squares = near_field_squares(near_field, near_field_other, near_reach)
    recorded = []
    for level in levels:
        launch = wp.launch(
            refit_nodes_kernel,
            dim=level.shape[0],
            inputs=[level, node_skip, node_centroid_offset, *near_squares],
            outputs=[
                node_position,
                node_normal,
                node_area,
                node_radius,
                node_dipole,
                node_flux,
                node_moment,
                node_quartic,
                node_reach,
                node_spread,
                node_near,
            ],
            device=device,
            record_cmd=record_cmd,
        )
        if record_cmd:
            recorded.append(launch)
    return recorded if record_cmd else None


def refit_weights(levels, node_skip, node_area, node_weight, *, device="cpu") -> None:
    """Set every inner node's emitter weight to the area-weighted mean of its children's, deepest level first.

    Args:
        levels: Inner-node indices per depth, deepest first.
        node_skip: Preorder skip index per node, shape [node_count].
        node_area: Node areas, shape [node_count].
        node_weight: Emitter weights (accessibility of the previous pass) in [0, 1], shape [node_count];
            leaf entries are read, inner entries written.
        device: Warp device.
    """
    for level in levels:
        wp.launch(
            refit_weights_kernel,
            dim=level.shape[0],
            inputs=[level, node_skip, node_area],
            outputs=[node_weight],
            device=device,
        )


@wp.kernel
def bury_emitters_kernel(
    vertex_node: wp.array(dtype=wp.int32),
    winding: wp.array(dtype=wp.float32),
    buried_low: float,
    buried_high: float,
    node_area: wp.array(dtype=wp.float32),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=normal_moment_t),
    node_quartic: wp.array2d(dtype=wp.float32),
    node_spread: wp.array(dtype=normal_moment_t),
):
    v = wp.tid()
    leaf = vertex_node[v]
    # Seen from outside, an element buried in another closed part hides behind that part's surface, which already
    # shadows every direction it would: it casts nothing of its own.
    open_share = 1.0 - wp.smoothstep(buried_low, buried_high, winding[v])
    node_area[leaf] = node_area[leaf] * open_share
    node_flux[leaf] = node_flux[leaf] * open_share
    node_moment[leaf] = node_moment[leaf] * open_share
    for k in range(QUARTIC_ENTRIES):
        node_quartic[leaf, k] = node_quartic[leaf, k] * open_share
    node_spread[leaf] = node_spread[leaf] * open_share


def bury_emitters(
    vertex_node,
    winding,
    node_area,
    node_flux,
    node_moment,
    node_quartic,
    node_spread,
    *,
    buried: tuple[float, float],
    device="cpu",
) -> None:
    """Fade the emitted area of elements buried inside other closed parts to 0 (before :func:`refit_nodes`).

    Every ray from outside that meets a buried element crosses the enclosing part's surface first, so that surface
    already blocks what the element would; counting both over-occludes what stands outside (the ground around an
    assembly of interpenetrating shells). Receivers inside are buried themselves.

    Args:
        vertex_node: Leaf node of each vertex, int32, shape [vertex_count].
        winding: Winding number of the other closed parts at each vertex
            (:func:`warp_ao.kernels.burial.burial_pass`), float32, shape [vertex_count].
        node_area: Element areas, float32, shape [node_count]; leaf entries scaled in place.
        node_flux: Element vector areas, vec3, shape [node_count]; leaf entries scaled in place.
        node_moment: Element second moments of the normals, ``normal_moment_t``, shape [node_count]; leaf entries
            scaled in place.
        node_quartic: Element fourth moments of the normals, float32, shape [node_count, 15]; leaf rows scaled in
            place.
        node_spread: Element second moments of the area, ``normal_moment_t``, shape [node_count]; leaf entries
            scaled in place.
        buried: Winding numbers ``(low, high)`` over which an element fades from emitting in full to not at all.
        device: Warp device.
    """
    wp.launch(
        bury_emitters_kernel,
        dim=vertex_node.shape[0],
        inputs=[vertex_node, winding, float(buried[0]), float(buried[1])],
        outputs=[node_area, node_flux, node_moment, node_quartic, node_spread],
        device=device,
    )

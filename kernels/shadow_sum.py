"""Bunnell's sum: each receiver walks the threaded hierarchy and sums element shadow terms (GPU Gems 2, ch. 14);
passes after the first weight each emitter by its own accessibility from the pass before.
"""

import warp as wp

from warp_ao.kernels.elements import SIDE_BOTH, SIDE_INVERTED
from warp_ao.kernels.form_factors import (
    clipped_triangle_form_factor,
    emitter_cosine,
    shadow_term,
    winding_term,
)
from warp_ao.kernels.hierarchy import HierarchyArrays, SurfaceArrays

wp.set_module_options({"enable_backward": False})


@wp.kernel
def occlusion_pass_kernel(
    receiver_node: wp.array(dtype=wp.int32),
    nodes: HierarchyArrays,
    surface: SurfaceArrays,
    node_weight: wp.array(dtype=wp.float32),
    node_weight_back: wp.array(dtype=wp.float32),
    shadow: wp.int32,
    refine_squared: float,
    max_solid_angle: float,
    near_squared: float,
    normal_sign: float,
    buried_low: float,
    buried_high: float,
    receiver_offset: wp.int32,
    accessibility: wp.array(dtype=wp.float32),
    bent_normal: wp.array(dtype=wp.vec3),
    winding: wp.array(dtype=wp.float32),
):
    i = wp.tid() + receiver_offset
    me = receiver_node[i]
    p = nodes.position[me]
    n = normal_sign * nodes.normal[me]
    my_part = nodes.part[me]
    my_vertex = nodes.vertex[me]
    # A corner closer than this is the receiver itself (split vertices at seams sit at the same place).
    same_point = 1.0e-8 * nodes.radius[me] * nodes.radius[me]
    node_count = nodes.skip.shape[0]
    total = float(0.0)
    inside = float(0.0)
    bent = n
    node = int(0)
    while node < node_count:
        d = nodes.position[node] - p
        r2 = wp.dot(d, d)
        skip = nodes.skip[node]
        rad = nodes.radius[node]
        if skip > node + 1 and (r2 < refine_squared * rad * rad or nodes.area[node] > max_solid_angle * r2):
            # Too close for the group's single disk: descend into its children (the next node in preorder).
            node = node + 1
        else:
            # Winding number of the other closed parts: about 1 inside one of them, 0 outside. A group that
            # holds the receiver's own part always contains the receiver, so it is never accepted here.
            if nodes.part[node] != my_part and r2 > 0.0:
                inside += winding_term(nodes.dipole[node], d, r2, nodes.area[node], skip == node + 1)
            if skip == node + 1 and node != me and r2 < near_squared * rad * rad:
                # Near field: a disk closer than a few of its radii is a poor stand-in for the surface it
                # samples, so use the exact form factors of its third of each adjacent triangle.
                side = nodes.side[node]
                emitter = nodes.vertex[node]
                for k in range(surface.vertex_triangle_start[emitter], surface.vertex_triangle_start[emitter + 1]):
                    t = surface.vertex_triangles[k]
                    ia = surface.triangles[3 * t]
                    ib = surface.triangles[3 * t + 1]
                    ic = surface.triangles[3 * t + 2]
                    if ia != my_vertex and ib != my_vertex and ic != my_vertex:
                        qa = nodes.position[surface.vertex_node[ia]] - p
                        qb = nodes.position[surface.vertex_node[ib]] - p
                        qc = nodes.position[surface.vertex_node[ic]] - p
                        closest = wp.min(wp.dot(qa, qa), wp.min(wp.dot(qb, qb), wp.dot(qc, qc)))
                        centre = (qa + qb + qc) / 3.0
                        facing = wp.dot(wp.cross(qb - qa, qc - qa), centre)
                        if closest > same_point and emitter_cosine(side, facing) > 0.0:
                            weight = node_weight[node]
                            if (side == SIDE_BOTH or side == SIDE_INVERTED) and facing < 0.0:
                                weight = node_weight_back[node]
                            s = clipped_triangle_form_factor(n, qa, qb, qc) * weight / 3.0
                            total += s
                            bent -= s * wp.normalize(centre)
            elif node != me and r2 > 0.0:
                if skip == node + 1:
                    # An element's disk sits at the centroid of the area it stands for.
                    d = d + nodes.centroid_offset[node]
                    r2 = wp.dot(d, d)
                v = d / wp.sqrt(r2)
                side = nodes.side[node]
                facing = wp.dot(nodes.normal[node], v)
                cos_e = emitter_cosine(side, facing)
                cos_r = wp.dot(n, v)
                if cos_e > 0.0 and cos_r > 0.0:
                    # The light an emitter blocks comes from beyond it. Seen from the back, that is its normal
                    # side, whose accessibility is node_weight; a two-sided emitter seen from the front blocks
                    # light from its back side instead, measured by node_weight_back.
                    weight = node_weight[node]
                    if (side == SIDE_BOTH or side == SIDE_INVERTED) and facing < 0.0:
                        weight = node_weight_back[node]
                    s = shadow_term(shadow, r2, cos_e, cos_r, nodes.area[node]) * weight
                    total += s
                    bent -= s * v
            node = skip
    # A receiver buried inside another closed part sees only that part's inside: every ray is blocked. The
    # smooth step keeps receivers near the boundary from popping between frames.
    # (The receiver's own part is left out: on a coarse shell its disks' winding number strays far from the
    # half a smooth surface has, so a fold of the same shell cannot be told from its curvature.)
    buried = wp.smoothstep(buried_low, buried_high, inside)
    accessibility[i] = wp.clamp(1.0 - total, 0.0, 1.0) * (1.0 - buried)
    winding[i] = inside
    length = wp.length(bent)
    if length > 0.0:
        bent_normal[i] = bent / length
    else:
        bent_normal[i] = n


@wp.kernel
def scatter_weights_kernel(
    receiver_node: wp.array(dtype=wp.int32),
    accessibility: wp.array(dtype=wp.float32),
    node_weight: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    node_weight[receiver_node[i]] = accessibility[i]


def occlusion_pass(
    receiver_node,
    nodes: HierarchyArrays,
    surface: SurfaceArrays,
    node_weight,
    node_weight_back,
    accessibility,
    bent_normal,
    winding,
    *,
    shadow: int,
    refine: float,
    near_field: float,
    max_solid_angle: float,
    normal_sign: float = 1.0,
    buried: tuple[float, float] | None,
    receiver_start: int = 0,
    receiver_count: int | None = None,
    device: str = "cpu",
) -> None:
    """One occlusion pass over a range of receivers.

    Args:
        receiver_node: Leaf node of each receiver, int32, shape [receiver_count].
        nodes: The hierarchy (:class:`~warp_ao.kernels.hierarchy.HierarchyArrays`: skip, position, normal, area,
            radius, centroid offset, side, part, dipole and vertex are read).
        surface: The triangles and the vertices' leaf nodes (:class:`~warp_ao.kernels.hierarchy.SurfaceArrays`).
        node_weight: Emitter weight per node (previous pass accessibility of its normal side; 1 in pass 1),
            shape [node_count].
        node_weight_back: The same for the back side, used for two-sided emitters seen from the front.
        accessibility: Output per-receiver accessibility in [0, 1], float32, shape [receiver_count].
        bent_normal: Output per-receiver unit bent normal (world space), vec3, shape [receiver_count].
        winding: Output winding number of the other closed parts at each receiver (about 1 inside, 0 outside),
            float32, shape [receiver_count].
        shadow: :data:`warp_ao.kernels.form_factors.SHADOW_LISTING_14_1` or ``SHADOW_FORM_FACTOR``.
        refine: Descend into a group when the receiver is closer than ``refine`` times its bounding radius;
            ``inf`` always descends (the brute-force all-pairs sum).
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_field: Elements closer than this many of their disk radii shadow with the exact form factors of their
            triangles (a third of each) instead of their disk; 0 always uses disks.
        normal_sign: -1 computes the accessibility of the receivers' back hemispheres.
        buried: Winding numbers ``(low, high)`` over which a receiver fades from open to buried (accessibility
            0); None keeps buried receivers as the disks find them.
        receiver_start: First receiver of this launch (for sharding one pass across threads).
        receiver_count: Receivers in this launch; defaults to all from ``receiver_start``.
        device: Warp device.
    """
    if receiver_count is None:
        receiver_count = receiver_node.shape[0] - receiver_start
    if receiver_count <= 0:
        return
    refine_squared = float(min(refine * refine, 3.0e38))
    # A (low, high) beyond any winding number never buries.
    low, high = buried if buried is not None else (1.0e30, 2.0e30)
    wp.launch(
        occlusion_pass_kernel,
        dim=receiver_count,
        inputs=[
            receiver_node,
            nodes,
            surface,
            node_weight,
            node_weight_back,
            int(shadow),
            refine_squared,
            float(max_solid_angle),
            float(near_field * near_field),
            float(normal_sign),
            float(low),
            float(high),
            int(receiver_start),
        ],
        outputs=[accessibility, bent_normal, winding],
        device=device,
    )


def scatter_weights(receiver_node, accessibility, node_weight, *, device: str = "cpu") -> None:
    """Copy per-receiver accessibility into the emitter weights of their leaf nodes.

    Args:
        receiver_node: Leaf node of each receiver, int32, shape [receiver_count].
        accessibility: Accessibility per receiver, float32, shape [receiver_count].
        node_weight: Emitter weight per node, float32, shape [node_count]; leaf entries written.
        device: Warp device.
    """
    wp.launch(
        scatter_weights_kernel,
        dim=receiver_node.shape[0],
        inputs=[receiver_node, accessibility],
        outputs=[node_weight],
        device=device,
    )

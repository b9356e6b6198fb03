"""Occlusion passes: each receiver walks the threaded hierarchy and sums element shadow terms.

Conventions: ``v`` is the unit vector from the receiver to the emitter, ``r`` their distance, ``A`` the emitter
area, ``n_e``/``n_r`` the emitter/receiver normals. An emitter whose normal points away from the receiver
(``dot(n_e, v) > 0``) shows the receiver its back side, which is what casts shadows in Bunnell's method.
"""

import functools
import math

import numpy as np
import warp as wp

from warp_ao.kernels.elements import SIDE_BACK, SIDE_BOTH, SIDE_FRONT, SIDE_INVERTED
from warp_ao.kernels.microbuffer import MAX_CELL_SAMPLES
from warp_ao.kernels.sh import basis_values

wp.set_module_options({"enable_backward": False})

SHADOW_LISTING_14_1 = wp.constant(0)
"""GPU Gems 2 listing 14-1: ``(1 - 1/sqrt(1 + A/(pi r^2))) * sat(dot(n_e, v)) * sat(4 dot(n_r, v))``."""
SHADOW_FORM_FACTOR = wp.constant(1)
"""Cosine form factor of a disk: ``A cos_e cos_r / (pi r^2 + A)``."""

BURIAL_CLOSED = wp.constant(1)
"""Node flag: a closed part has elements below the node (open parts add no winding number)."""
BURIAL_WHOLE = wp.constant(2)
"""Node flag: every element of each part below the node is below it (it holds whole parts)."""


@wp.func
def emitter_cosine(side: wp.int32, cos_e: float):
    if side == SIDE_BACK:
        return wp.clamp(cos_e, 0.0, 1.0)
    if side == SIDE_FRONT or side == SIDE_INVERTED:
        return wp.clamp(-cos_e, 0.0, 1.0)
    return wp.min(wp.abs(cos_e), 1.0)


@wp.func
def winding_term(dipole: wp.vec3, d: wp.vec3, r2: float, area: float, is_leaf: bool):
    """Solid angle / 4 pi that an oriented area element subtends (its winding-number share), as a dipole.

    A leaf's distance is softened by its own disk radius so that a receiver touching it does not blow up.
    """
    soft = r2
    if is_leaf:
        soft = r2 + area / wp.pi
    return wp.dot(dipole, d) / (4.0 * wp.pi * soft * wp.sqrt(soft))


@wp.func
def shadow_term(shadow: wp.int32, r2: float, cos_e: float, cos_r: float, area: float):
    """Fraction of the receiver's cosine-weighted hemisphere that one emitter disk blocks (before weighting)."""
    if shadow == SHADOW_LISTING_14_1:
        return (1.0 - 1.0 / wp.sqrt(1.0 + area / (wp.pi * r2))) * cos_e * wp.clamp(4.0 * cos_r, 0.0, 1.0)
    return area * cos_e * wp.clamp(cos_r, 0.0, 1.0) / (wp.pi * r2 + area)


@wp.func
def edge_term(n: wp.vec3, a: wp.vec3, b: wp.vec3):
    """One edge's share of Lambert's polygon form factor (times 2 pi), seen from the origin with normal n."""
    la = wp.length(a)
    lb = wp.length(b)
    if la <= 0.0 or lb <= 0.0:
        return 0.0
    ua = a / la
    ub = b / lb
    c = wp.cross(ua, ub)
    lc = wp.length(c)
    if lc <= 1.0e-12:
        return 0.0
    # atan2 keeps the angle accurate when the edge is seen nearly end-on (acos loses it near 1 in float32).
    return wp.atan2(lc, wp.dot(ua, ub)) * wp.dot(n, c / lc)


@wp.func
def clipped_triangle_form_factor(n: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Exact cosine form factor of a triangle (corners relative to the receiver) clipped to the receiver's upper
    half-space: Lambert's formula over the clipped polygon, whose closing edge runs in the tangent plane."""
    total = float(0.0)
    exit_point = wp.vec3(0.0)
    entry_point = wp.vec3(0.0)
    crossings = int(0)
    for k in range(3):
        p0 = a
        p1 = b
        if k == 1:
            p0 = b
            p1 = c
        elif k == 2:
            p0 = c
            p1 = a
        h0 = wp.dot(p0, n)
        h1 = wp.dot(p1, n)
        if h0 >= 0.0 and h1 >= 0.0:
            total += edge_term(n, p0, p1)
        elif h0 >= 0.0:
            x = p0 + (p1 - p0) * (h0 / (h0 - h1))
            total += edge_term(n, p0, x)
            exit_point = x
            crossings += 1
        elif h1 >= 0.0:
            x = p0 + (p1 - p0) * (h0 / (h0 - h1))
            total += edge_term(n, x, p1)
            entry_point = x
            crossings += 1
    if crossings == 2:
        total += edge_term(n, exit_point, entry_point)
    return wp.abs(total) / (2.0 * wp.pi)


@wp.kernel
def occlusion_pass_kernel(
    receiver_node: wp.array(dtype=wp.int32),
    node_skip: wp.array(dtype=wp.int32),
    node_position: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    node_area: wp.array(dtype=wp.float32),
    node_radius: wp.array(dtype=wp.float32),
    node_centroid_offset: wp.array(dtype=wp.vec3),
    node_side: wp.array(dtype=wp.int32),
    node_weight: wp.array(dtype=wp.float32),
    node_weight_back: wp.array(dtype=wp.float32),
    node_part: wp.array(dtype=wp.int32),
    node_dipole: wp.array(dtype=wp.vec3),
    node_vertex: wp.array(dtype=wp.int32),
    vertex_node: wp.array(dtype=wp.int32),
    triangles: wp.array(dtype=wp.int32),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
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
    p = node_position[me]
    n = normal_sign * node_normal[me]
    my_part = node_part[me]
    my_vertex = node_vertex[me]
    # A corner closer than this is the receiver itself (split vertices at seams sit at the same place).
    same_point = 1.0e-8 * node_radius[me] * node_radius[me]
    node_count = node_skip.shape[0]
    total = float(0.0)
    inside = float(0.0)
    bent = n
    node = int(0)
    while node < node_count:
        d = node_position[node] - p
        r2 = wp.dot(d, d)
        skip = node_skip[node]
        rad = node_radius[node]
        if skip > node + 1 and (r2 < refine_squared * rad * rad or node_area[node] > max_solid_angle * r2):
            # Too close for the group's single disk: descend into its children (the next node in preorder).
            node = node + 1
        else:
            # Winding number of the other closed parts: about 1 inside one of them, 0 outside. A group that
            # holds the receiver's own part always contains the receiver, so it is never accepted here.
            if node_part[node] != my_part and r2 > 0.0:
                inside += winding_term(node_dipole[node], d, r2, node_area[node], skip == node + 1)
            if skip == node + 1 and node != me and r2 < near_squared * rad * rad:
                # Near field: a disk closer than a few of its radii is a poor stand-in for the surface it
                # samples, so use the exact form factors of its third of each adjacent triangle.
                side = node_side[node]
                emitter = node_vertex[node]
                for k in range(vertex_triangle_start[emitter], vertex_triangle_start[emitter + 1]):
                    t = vertex_triangles[k]
                    ia = triangles[3 * t]
                    ib = triangles[3 * t + 1]
                    ic = triangles[3 * t + 2]
                    if ia != my_vertex and ib != my_vertex and ic != my_vertex:
                        qa = node_position[vertex_node[ia]] - p
                        qb = node_position[vertex_node[ib]] - p
                        qc = node_position[vertex_node[ic]] - p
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
                    d = d + node_centroid_offset[node]
                    r2 = wp.dot(d, d)
                v = d / wp.sqrt(r2)
                side = node_side[node]
                facing = wp.dot(node_normal[node], v)
                cos_e = emitter_cosine(side, facing)
                cos_r = wp.dot(n, v)
                if cos_e > 0.0 and cos_r > 0.0:
                    # The light an emitter blocks comes from beyond it. Seen from the back, that is its normal
                    # side, whose accessibility is node_weight; a two-sided emitter seen from the front blocks
                    # light from its back side instead, measured by node_weight_back.
                    weight = node_weight[node]
                    if (side == SIDE_BOTH or side == SIDE_INVERTED) and facing < 0.0:
                        weight = node_weight_back[node]
                    s = shadow_term(shadow, r2, cos_e, cos_r, node_area[node]) * weight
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


@wp.func
def triangle_winding(qa: wp.vec3, qb: wp.vec3, qc: wp.vec3):
    """Solid angle / 4 pi of the triangle (qa, qb, qc) seen from the origin, signed by its winding: positive when
    its normal (qb - qa) x (qc - qa) points away from the origin (Van Oosterom and Strackee)."""
    la = wp.length(qa)
    lb = wp.length(qb)
    lc = wp.length(qc)
    numerator = wp.dot(qa, wp.cross(qb, qc))
    denominator = la * lb * lc + wp.dot(qa, qb) * lc + wp.dot(qa, qc) * lb + wp.dot(qb, qc) * la
    return wp.atan2(numerator, denominator) / (2.0 * wp.pi)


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


@wp.struct
class BurialTree:
    """What a winding-number walk reads (:func:`closed_winding`): the threaded hierarchy, each node's part and
    :func:`burial_flags`, the leaves' vertices, every vertex's orientation and surface step, and the triangles."""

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
    node_skip,
    node_position,
    node_normal,
    node_area,
    node_radius,
    node_centroid_offset,
    node_side,
    node_weight,
    node_weight_back,
    node_part,
    node_dipole,
    node_vertex,
    vertex_node,
    triangles,
    vertex_triangle_start,
    vertex_triangles,
    accessibility,
    bent_normal,
    winding,
    *,
    shadow: int,
    refine: float,
    near_field: float = 0.0,
    max_solid_angle: float = 1.0e30,
    normal_sign: float = 1.0,
    buried: tuple[float, float] | None = (0.3, 0.6),
    receiver_start: int = 0,
    receiver_count: int | None = None,
    device: str = "cpu",
) -> None:
    """One occlusion pass over a range of receivers.

    Args:
        receiver_node: Leaf node of each receiver, int32, shape [receiver_count].
        node_skip: Preorder skip index per node, int32, shape [node_count].
        node_position: Node positions (world units), vec3, shape [node_count].
        node_normal: Node unit normals, vec3, shape [node_count].
        node_area: Node areas (world units squared), float32, shape [node_count].
        node_radius: Node bounding radii (world units), float32, shape [node_count].
        node_centroid_offset: Offset from each leaf's vertex to its element's centroid, where the element's disk
            sits (see :func:`warp_ao.kernels.elements.compute_elements`; world units), vec3, shape [node_count].
        node_side: Which side of each node casts shadows (``SIDE_*``), int32, shape [node_count].
        node_weight: Emitter weight per node (previous pass accessibility of its normal side; 1 in pass 1),
            shape [node_count].
        node_weight_back: The same for the back side, used for two-sided emitters seen from the front.
        node_part: Connected part of each node's elements, -1 for several, int32, shape [node_count].
        node_dipole: Oriented area vector of the closed parts below each node, vec3, shape [node_count].
        node_vertex: Vertex of each leaf node (-1 for inner nodes), int32, shape [node_count].
        vertex_node: Leaf node of each vertex, int32, shape [vertex_count].
        triangles: Flattened triangle vertex indices, int32, shape [3 * triangle_count].
        vertex_triangle_start: Vertex-to-triangle CSR row starts, int32, shape [vertex_count + 1].
        vertex_triangles: Vertex-to-triangle CSR triangle ids, int32.
        accessibility: Output per-receiver accessibility in [0, 1], float32, shape [receiver_count].
        bent_normal: Output per-receiver unit bent normal (world space), vec3, shape [receiver_count].
        winding: Output winding number of the other closed parts at each receiver (about 1 inside, 0 outside),
            float32, shape [receiver_count].
        shadow: ``SHADOW_LISTING_14_1`` or ``SHADOW_FORM_FACTOR``.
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
            node_skip,
            node_position,
            node_normal,
            node_area,
            node_radius,
            node_centroid_offset,
            node_side,
            node_weight,
            node_weight_back,
            node_part,
            node_dipole,
            node_vertex,
            vertex_node,
            triangles,
            vertex_triangle_start,
            vertex_triangles,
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


def burial_flags(
    node_skip: np.ndarray, node_vertex: np.ndarray, node_part: np.ndarray, vertex_orientation
) -> np.ndarray:
    """``BURIAL_CLOSED | BURIAL_WHOLE`` flags of every node of a threaded hierarchy (see :func:`burial_pass`).

    Args:
        node_skip: Preorder skip index per node, shape [node_count].
        node_vertex: Vertex of each leaf, -1 for groups, shape [node_count].
        node_part: Part of every element below each node, -1 for several parts, shape [node_count].
        vertex_orientation: +1 / -1 on closed parts, 0 on open ones, shape [vertex_count].

    Returns:
        Int32 flags, shape [node_count].
    """
    node_skip = np.asarray(node_skip, dtype=np.int64)
    node_vertex = np.asarray(node_vertex, dtype=np.int64)
    node_part = np.asarray(node_part, dtype=np.int64)
    nodes = np.arange(len(node_skip))
    leaf = node_vertex >= 0
    closed_leaf = leaf & (np.asarray(vertex_orientation)[np.maximum(node_vertex, 0)] != 0)
    leaves_below = np.concatenate([[0], np.cumsum(leaf)])
    closed_below = np.concatenate([[0], np.cumsum(closed_leaf)])
    part_leaves = np.bincount(node_part[leaf], minlength=int(node_part.max(initial=0)) + 1)
    count = leaves_below[node_skip] - leaves_below[nodes]
    whole = (node_part < 0) | (count == part_leaves[np.maximum(node_part, 0)])
    flags = np.where(closed_below[node_skip] > closed_below[nodes], int(BURIAL_CLOSED), 0)
    flags |= np.where(whole, int(BURIAL_WHOLE), 0)
    return flags.astype(np.int32)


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
            vertex_node, triangles, vertex_triangle_start, vertex_triangles: As in :func:`occlusion_pass`.
        node_reach: As in :class:`warp_ao.kernels.microbuffer.HierarchyArrays`.
        vertex_orientation: As in :class:`warp_ao.kernels.microbuffer.SurfaceArrays`.
        node_burial_flags: :func:`burial_flags`, int32, shape [node_count].
        vertex_step: As in :class:`warp_ao.kernels.microbuffer.SurfaceArrays`: winding numbers are measured where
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


# Rook placements (one per row and per column) of n points with the largest least distance between two of them, for
# each n up to 6 (found by trying every permutation; tests/test_occlusion.py checks them).
ROOK_COLUMNS = {1: (0,), 2: (0, 1), 3: (0, 1, 2), 4: (1, 3, 0, 2), 5: (0, 2, 4, 1, 3), 6: (0, 2, 4, 1, 3, 5)}

MIN_CELL_RAYS = 6
"""Fewest near-field rays in a microbuffer cell (with a finite ``elevation_step``): a cell whose one ray an edge
crosses flips all its share of the hemisphere at once, from one frame to the next."""


def _split_bounds(count: int, parts: int) -> list[int]:
    """Where ``np.array_split`` of ``count`` items into ``parts`` cuts: ``parts + 1`` offsets from 0 to ``count``."""
    size, extra = divmod(count, parts)
    return [k * size + min(k, extra) for k in range(parts + 1)]


def _rook_columns(n: int) -> tuple[int, ...]:
    """Column of each row's point in a rook placement of ``n`` points: the table's, or a coprime stride beyond it."""
    if n in ROOK_COLUMNS:
        return ROOK_COLUMNS[n]
    stride = max(1, round(0.618 * n))
    while math.gcd(stride, n) != 1:
        stride += 1
    return tuple(i * stride % n for i in range(n))


@functools.lru_cache(maxsize=16)
def cell_samples(
    resolution: int, elevation_step: float, *, supersample: int = 16, min_rays: int = MIN_CELL_RAYS
) -> tuple[np.ndarray, np.ndarray]:
    """Near-field ray directions of every microbuffer cell.

    A cell is a square of the unit disk, so the directions it stands for span a range of elevations that grows
    towards the rim: an outermost cell reaches from the horizon to 26 degrees at 24 x 24 (sine 0.44; 29 degrees at
    16 x 16). One ray through its centroid misses occluders near the horizon (a surface that curves up just beside
    the receiver). Such cells get one ray per ``elevation_step`` of their span in sine of elevation, each through
    the centroid of an equal share of the cell's part of the disk (equal shares of the cosine-weighted hemisphere),
    split by distance from the centre.
    With a finite ``elevation_step`` every cell gets at least ``min_rays``: then each share (a band at one distance
    from the centre) is cut again into as many strips across the cell, and its ray passes through the centroid of
    one strip, the strips chosen in rook order (:data:`ROOK_COLUMNS`), so that no two rays share a band or a strip.
    One ray, or a column of rays along the radius, flips a cell's whole share at once when an edge sweeps across it
    sideways.

    Args:
        resolution: Cells per side.
        elevation_step: Largest span of sine of elevation one ray stands for; ``math.inf`` gives every cell the one
            ray through its :func:`cell_table` direction.
        supersample: Samples per cell side used to measure each cell's part of the disk.
        min_rays: Fewest rays in a cell that holds that many supersamples (with a finite ``elevation_step``).

    Returns:
        ``(sample_start, sample_point)``: where each cell's rays start (rays of cell c are ``sample_start[c]`` to
        ``sample_start[c + 1] - 1``; none for cells outside the disk), int32, shape [resolution^2 + 1]; and the unit
        ray directions in the tangent frame (x, y in the disk, z up), float32, shape [ray_count, 3]. Both are
        read-only: one table serves every baker of the same settings (building it takes about 60 ms at 24 x 24).
    """
    weight, point = cell_table(resolution, supersample=supersample)
    sample_x, sample_y, sample_inside = _cell_supersamples(resolution, supersample)
    sample_r = np.hypot(sample_x, sample_y)
    sample_z = np.sqrt(np.maximum(0.0, 1.0 - sample_r * sample_r))
    counts = np.zeros(resolution * resolution, dtype=np.int64)
    rays = []
    # Sums by np.add.reduce over 1-d arrays, as ndarray.mean takes them (one call less each): the table is the same
    # to the bit as the straightforward form's, in about half the time.
    for cell in np.flatnonzero(weight > 0.0):
        inside = sample_inside[cell]
        x, y = sample_x[cell][inside], sample_y[cell][inside]
        r, z = sample_r[cell][inside], sample_z[cell][inside]
        split = int(np.clip(np.ceil((z.max() - z.min()) / elevation_step), 1, MAX_CELL_SAMPLES)) if len(x) else 1
        # A rim cell holds only a few of its supersamples inside the disk: no more rays than those (an empty share
        # would give a NaN direction, which no triangle ever blocks).
        split = max(1, min(split, len(x)))
        rooks = math.isfinite(elevation_step) and split < min(min_rays, len(x))
        if rooks:
            split = min(min_rays, len(x))
        counts[cell] = split
        if split == 1:
            rays.append(point[cell])
            continue
        order = np.argsort(r)
        bands = _split_bounds(len(x), split)
        if rooks:
            # Bands by distance from the centre as below, each ray at one strip across the cell (the strips of the
            # bands in rook order): rays at distinct heights and distinct azimuths, so an edge that sweeps the cell
            # either way crosses them one at a time.
            centre_x, centre_y = np.add.reduce(x) / len(x), np.add.reduce(y) / len(y)
            across = np.array([-centre_y, centre_x])
            across /= max(np.linalg.norm(across), 1.0e-12)
            along_across = x * across[0] + y * across[1]
            column = _rook_columns(split)
        for band in range(split):
            share = order[bands[band] : bands[band + 1]]
            if rooks:
                strips = _split_bounds(len(share), split)
                first, last = strips[column[band]], strips[column[band] + 1]
                if last > first:
                    share = share[np.argsort(along_across[share])][first:last]
            px, py = np.add.reduce(x[share]) / len(share), np.add.reduce(y[share]) / len(share)
            rays.append([px, py, math.sqrt(max(0.0, 1.0 - px * px - py * py))])
    start = np.zeros(resolution * resolution + 1, dtype=np.int32)
    np.cumsum(counts, out=start[1:])
    rays = np.asarray(rays, dtype=np.float32).reshape(-1, 3)
    start.flags.writeable = False
    rays.flags.writeable = False
    return start, rays


@functools.lru_cache(maxsize=16)
def cell_cones(resolution: int, elevation_step: float) -> np.ndarray:
    """A cone that holds every near-field ray of each cell (:func:`cell_samples`).

    Args:
        resolution: Cells per side.
        elevation_step: As in :func:`cell_samples`.

    Returns:
        Per cell, the unit axis of the cone (the normalised mean of its rays; zero for cells outside the disk) and
        the sine of its half-angle (the widest angle from the axis to a ray, plus 1e-4 so that float32 rounding in
        the kernels cannot leave a ray outside), float32, shape [resolution^2, 4]; read-only.
    """
    start, rays = cell_samples(resolution, elevation_step)
    cones = np.zeros((resolution * resolution, 4), dtype=np.float64)
    for cell in range(resolution * resolution):
        own = rays[start[cell] : start[cell + 1]].astype(np.float64)
        if len(own) == 0:
            continue
        axis = own.sum(axis=0)
        axis /= np.linalg.norm(axis)
        cos_widest = float(np.clip((own @ axis).min(), -1.0, 1.0))
        cones[cell, :3] = axis
        cones[cell, 3] = math.sqrt(max(0.0, 1.0 - cos_widest * cos_widest)) + 1.0e-4
    cones = cones.astype(np.float32)
    cones.flags.writeable = False
    return cones


def _cell_supersamples(resolution: int, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``supersample x supersample`` grid of points in every cell (cells row by row, points row by row within a
    cell): x and y in the disk, float64, and whether each lies inside the unit disk, each shape
    [resolution^2, supersample^2]."""
    h = 2.0 / resolution
    s = (np.arange(supersample) + 0.5) / supersample
    along = -1.0 + (np.arange(resolution)[:, None] + s[None, :]) * h  # [cell column or row, sample]
    shape = (resolution, resolution, supersample, supersample)  # cell row, cell column, sample row, sample column
    x = np.broadcast_to(along[None, :, None, :], shape).reshape(resolution * resolution, -1)
    y = np.broadcast_to(along[:, None, :, None], shape).reshape(resolution * resolution, -1)
    return x, y, x * x + y * y < 1.0


def cell_table(resolution: int, *, supersample: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Cells of a microbuffer: a ``resolution x resolution`` grid over [-1, 1]^2 clipped to the unit disk.

    Args:
        resolution: Cells per side.
        supersample: Samples per cell side used to measure each cell's share of the disk.

    Returns:
        ``(cell_weight, cell_point)``: each cell's share of the cosine-weighted hemisphere (its area inside the unit
        disk over pi, normalised to sum 1), float32, shape [resolution^2]; and its representative unit direction
        (the centroid of its part of the disk lifted to the hemisphere; cells outside get a direction on the
        horizon), float32, shape [resolution^2, 3].
    """
    h = 2.0 / resolution
    x, y, inside = _cell_supersamples(resolution, supersample)
    count = inside.sum(axis=1)
    weight = count / float(supersample * supersample)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_x = np.where(inside, x, 0.0).sum(axis=1) / count
        mean_y = np.where(inside, y, 0.0).sum(axis=1) / count
    # Cells wholly outside the disk get their centre pulled onto the horizon.
    centre = -1.0 + (np.arange(resolution) + 0.5) * h
    centre_x = np.tile(centre, resolution)
    centre_y = np.repeat(centre, resolution)
    with np.errstate(divide="ignore", invalid="ignore"):
        # (An odd grid's centre cell lies at the origin; it is inside the disk, so its scale is never used.)
        scale = 0.999 / np.hypot(centre_x, centre_y)
        px = np.where(count > 0, mean_x, centre_x * scale)
        py = np.where(count > 0, mean_y, centre_y * scale)
    point = np.stack([px, py, np.sqrt(np.maximum(0.0, 1.0 - px * px - py * py))], axis=1)
    weight /= weight.sum()
    return weight.astype(np.float32), point.astype(np.float32)


def cell_sh_table(resolution: int, coefficients: int, *, supersample: int = 16) -> np.ndarray:
    """Each cell's mean of the SH basis (:func:`warp_ao.kernels.sh.basis_values`) over its part of the unit disk
    lifted to the hemisphere, in the tangent frame (x, y in the disk, z up): uniform in the disk is cosine-weighted
    on the hemisphere (Nusselt), so a cell's open share times these is its part of the transfer
    ``(1/pi) * integral of V max(0, n.w) Y_j dw``. Cells wholly outside the disk get 0.

    Args:
        resolution: Cells per side.
        coefficients: 9 or 16.
        supersample: Points per cell side averaged over (the cell table's).

    Returns:
        Float32, shape [resolution^2, coefficients].
    """
    x, y, inside = _cell_supersamples(resolution, supersample)
    z = np.sqrt(np.maximum(0.0, 1.0 - x * x - y * y))
    values = basis_values(np.stack([x, y, z], axis=-1), coefficients) * inside[..., None]
    count = inside.sum(axis=1)
    return (values.sum(axis=1) / np.maximum(count, 1)[:, None]).astype(np.float32)

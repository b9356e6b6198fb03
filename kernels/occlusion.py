"""Occlusion passes: each receiver walks the threaded hierarchy and sums element shadow terms.

Conventions: ``v`` is the unit vector from the receiver to the emitter, ``r`` their distance, ``A`` the emitter
area, ``n_e``/``n_r`` the emitter/receiver normals. An emitter whose normal points away from the receiver
(``dot(n_e, v) > 0``) shows the receiver its back side, which is what casts shadows in Bunnell's method.
"""

import functools
import math

import numpy as np
import warp as wp

from warp_ao.kernels.elements import moment_form, normal_moment_t, projected_moment, quartic_form
from warp_ao.kernels.hierarchy import near_field_squared, near_field_squares
from warp_ao.kernels.raytrace import frame_tangent

wp.set_module_options({"enable_backward": False})

MAX_CELLS = 576
"""Cells of the largest microbuffer (24 x 24)."""
_microbuffer_t = wp.types.vector(length=MAX_CELLS, dtype=wp.float32)
_cell_mask_t = wp.types.vector(length=MAX_CELLS, dtype=wp.int32)
MAX_CELL_SAMPLES = 16
"""Near-field rays per cell at most: one bit each of the cell's int32 mask of blocked rays."""

SPLAT_SIZE = wp.constant(0.1)
"""Footprints narrower than this (a disk of this diameter, in units of the buffer disk's radius; a cell's width up
to 20 x 20 cells, the cell's width on coarser grids) are shared bilinearly among the four nearest cells instead of
drawn as ellipses. A splat keeps its area exactly, and on a finer grid it is also the cheaper of the two: at 24 x 24
splats only below one cell's width (0.083, with a soft edge of 0.1) took 5-10% more time a frame on one thread, for
a mean error over every frame from 8% lower to 5% higher on the failure scenes (open surfaces 0.0048 against 0.0052,
the demo 0.0044 against 0.0042, the shells 0.0036 against 0.0034)."""

FOOTPRINT_EDGE = wp.constant(0.115)
"""Narrowest soft edge of a far footprint (an ellipse's coverage ramps from 1 to 0 across it), in units of the
buffer disk's radius; the cell's width on grids of 17 x 17 and coarser, where it is the anti-aliasing filter.
Neighbouring elements' ellipses do not tile their surface, and the ramps, overlapping across the seams, fill the gaps
the cap at 1 per cell would otherwise leave: with the splats of :data:`SPLAT_SIZE` at 24 x 24, the mean error over
every frame of the open surfaces scene (sheets seen through their far footprints) is 0.0054, 0.0052 and 0.0050 at
0.11, 0.115 and 0.12, and the shells' 0.0034, 0.0034 and 0.0035 (open surfaces 0.0062 at 0.1)."""

FAR_SPREAD = wp.constant(0.05)
"""Least spread, in cell widths, of where a cell's far footprints lie (see the final sum of
:func:`microbuffer_pass_kernel`). In a cell that exact triangles block in part, the footprints' share on the blocked
rays is read from rays weighted by a Gaussian about the footprints' centroid, of their variance plus this squared.
Measured on every scene of ``tools/failures.py``: 0.05 lowers the worst-frame mean error by 2-12% against the
independent rule (pass oscillation 0.0065 -> 0.0057, near contact 0.0024 -> 0.0022), 0.1 and 0.2 by less (0.0060,
0.0059), as does adding each footprint's own extent to the variance (0.0060)."""

NEST_SHARE = wp.constant(0.25)
"""Share of nesting in how different parts' far footprints combine in a cell (:func:`fold_layer`): the cover is
``(1 - NEST_SHARE)`` times that of independent occluders plus ``NEST_SHARE`` times the larger of the two. Parts that
stand on one ground all rise from the horizon, so near it the far ones hide behind the near ones, which independence
counts again. Measured on every scene of ``tools/failures.py`` (worst-frame mean error, 0 / 0.25 / 0.35 / 0.5):
props 0.0070 / 0.0064 / 0.0061 / 0.0057, the crowd 0.0063 / 0.0063 / 0.0069 / 0.0085, open surfaces 0.0046 /
0.0047 / 0.0047 / 0.0048, pass oscillation 0.0057 / 0.0057 / 0.0057 / 0.0058, the others within 0.0001 (P95 at 0 /
0.25: props 0.0230 / 0.0211, the crowd 0.0167 / 0.0165). Every part nested (1, the larger alone) left the scenes
light when it was tried at earlier settings (open surfaces 0.0057 against 0.0052)."""

SHADOW_LISTING_14_1 = wp.constant(0)
"""GPU Gems 2 listing 14-1: ``(1 - 1/sqrt(1 + A/(pi r^2))) * sat(dot(n_e, v)) * sat(4 dot(n_r, v))``."""
SHADOW_FORM_FACTOR = wp.constant(1)
"""Cosine form factor of a disk: ``A cos_e cos_r / (pi r^2 + A)``."""

BURIAL_CLOSED = wp.constant(1)
"""Node flag: a closed part has elements below the node (open parts add no winding number)."""
BURIAL_WHOLE = wp.constant(2)
"""Node flag: every element of each part below the node is below it (it holds whole parts)."""

SIDE_BACK = wp.constant(0)
"""The emitter shadows receivers that see its back (Bunnell; right for closed surfaces)."""
SIDE_FRONT = wp.constant(1)
"""The emitter shadows receivers that see its front (Hoberock & Jia)."""
SIDE_BOTH = wp.constant(2)
"""The emitter shadows from either side (right for open sheets: a ground plane, cloth)."""
SIDE_INVERTED = wp.constant(3)
"""A closed part whose normals point inward: it shadows from its front, and the light it blocks comes from its
back side."""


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
def axis_extremes(
    a: float, end: float, along: float, c: float, length_squared: float, axis_low: float, axis_high: float
):
    """Extend [low, high] by the range of dot(w, axis) over the great-circle arc w from u0 to u1.

    ``a`` and ``end`` are dot(u0, axis) and dot(u1, axis); ``along`` is dot(p, axis) for ``p = u1 - c u0`` (``c =
    dot(u0, u1)``, ``length_squared = |p|^2``). Along the arc ``dot(w, axis) = a cos f + b sin f`` with ``b =
    along / |p|``; it peaks at the angle of (a, b) and dips opposite, and each counts when that angle lies within
    the arc (cos span = c, sin span = |p|), which sign tests decide without a square root (the peak's value needs
    one, only when it counts).
    """
    low = wp.min(axis_low, wp.min(a, end))
    high = wp.max(axis_high, wp.max(a, end))
    if length_squared > 1.0e-18:
        if along >= 0.0 and a * length_squared - along * c >= 0.0:
            high = wp.max(high, wp.sqrt(a * a + along * along / length_squared))
        if along <= 0.0 and along * c - a * length_squared >= 0.0:
            low = wp.min(low, -wp.sqrt(a * a + along * along / length_squared))
    return wp.vec2(low, high)


@wp.func
def arc_bounds(u0: wp.vec3, u1: wp.vec3, tx: wp.vec3, ty: wp.vec3, bounds: wp.vec4):
    """Extend (xmin, xmax, ymin, ymax) by the great-circle arc from u0 to u1 (unit vectors)."""
    c = wp.dot(u0, u1)
    perpendicular = u1 - c * u0
    length_squared = wp.dot(perpendicular, perpendicular)
    x = axis_extremes(
        wp.dot(u0, tx), wp.dot(u1, tx), wp.dot(perpendicular, tx), c, length_squared, bounds[0], bounds[1]
    )
    y = axis_extremes(
        wp.dot(u0, ty), wp.dot(u1, ty), wp.dot(perpendicular, ty), c, length_squared, bounds[2], bounds[3]
    )
    return wp.vec4(x[0], x[1], y[0], y[1])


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


@wp.func
def node_projected_area(
    node_area: wp.array(dtype=wp.float32),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=normal_moment_t),
    node_quartic: wp.array2d(dtype=wp.float32),
    node: int,
    leaf: bool,
    side: wp.int32,
    v: wp.vec3,
    leaf_share: float,
):
    """Area of a node's ``side`` (a ``SIDE_*``) projected along the unit direction ``v`` from receiver to node."""
    area = node_area[node]
    flux_v = wp.dot(node_flux[node], v)
    # Both sides together project sum(a |n.v|), which lies between |flux.v| (all that is left where normals agree)
    # and its Cauchy-Schwarz bound sqrt(area * v.M.v), M the second moment of the normals (exact for a flat patch,
    # along a cylinder's axis and along a crease).
    both_v = wp.abs(flux_v)
    second = projected_moment(node_moment[node], v)
    bound = wp.max(wp.sqrt(wp.max(area * second, 0.0)), both_v)
    if leaf:
        # An element's few triangles fold over a crease at most: a share of the gap.
        both_v += leaf_share * (bound - both_v)
    else:
        # A group: |t| = P0(t) / 2 + 5 P2(t) / 8 - 3 P4(t) / 16 + ... in Legendre polynomials, summed over its area,
        # is (15 area + 210 v.M.v - 105 sum(a (n.v)^4)) / 128 to fourth order: exact for a sphere, 2% RMS over
        # directions for a cylinder or a capsule, 3-4% for a box (a fixed share of the gap drew every closed group
        # 24% small on average, whatever its shape).
        estimate = (15.0 * area + 210.0 * second - 105.0 * quartic_form(node_quartic, node, v)) / 128.0
        both_v = wp.clamp(estimate, both_v, bound)
    # One side is half of both sides plus or minus the directed part: max(n.v, 0) = (|n.v| + n.v) / 2.
    if side == SIDE_BACK:
        return 0.5 * (both_v + flux_v)
    if side == SIDE_FRONT or side == SIDE_INVERTED:
        return 0.5 * (both_v - flux_v)
    return both_v


@wp.func
def below_horizon(height: float, radius: float, reach: float, same_part: bool):
    """A node wholly below the receiver's horizon, triangles and all (or, on the receiver's own part, its disks):
    nothing in it can block the hemisphere."""
    return height < -wp.max(radius, reach) or (same_part and height < -radius)


@wp.func
def in_near_field(
    r2: float,
    radius: float,
    reach: float,
    same_part: bool,
    near_squared: float,
    near_other_squared: float,
    near_reach_squared: float,
):
    """An element close enough, in disk radii (those of another part from farther away) or in reach, to shadow with
    its exact triangles."""
    limit = near_squared
    if not same_part:
        limit = near_other_squared
    return r2 < near_field_squared(radius, reach, limit, near_reach_squared)


@wp.func
def fold_layer(union: float, layer: float):
    """Cover of a cell once a part's footprints (``layer``, summed) join those of the parts before it (``union``):
    occluders of different parts in one cell are counted as independent, with :data:`NEST_SHARE` of them nested."""
    c = wp.min(layer, 1.0)
    return (1.0 - NEST_SHARE) * (1.0 - (1.0 - union) * (1.0 - c)) + NEST_SHARE * wp.max(union, c)


@wp.kernel
def microbuffer_pass_kernel(
    receiver_node: wp.array(dtype=wp.int32),
    node_skip: wp.array(dtype=wp.int32),
    node_position: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    node_area: wp.array(dtype=wp.float32),
    node_radius: wp.array(dtype=wp.float32),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=normal_moment_t),
    node_quartic: wp.array2d(dtype=wp.float32),
    node_reach: wp.array(dtype=wp.float32),
    node_near: wp.array(dtype=wp.vec2),
    node_centroid_offset: wp.array(dtype=wp.vec3),
    node_spread: wp.array(dtype=normal_moment_t),
    node_side: wp.array(dtype=wp.int32),
    node_part: wp.array(dtype=wp.int32),
    node_vertex: wp.array(dtype=wp.int32),
    vertex_node: wp.array(dtype=wp.int32),
    vertex_orientation: wp.array(dtype=wp.float32),
    vertex_winding: wp.array(dtype=wp.float32),
    vertex_step: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    cell_weight: wp.array(dtype=wp.float32),
    cell_inverse_weight: wp.array(dtype=wp.float32),
    cell_point: wp.array(dtype=wp.vec3),
    cell_sample_start: wp.array(dtype=wp.int32),
    cell_sample: wp.array(dtype=wp.vec3),
    cell_cone: wp.array(dtype=wp.vec4),
    grid: wp.int32,
    refine_squared: float,
    max_solid_angle: float,
    near_squared: float,
    near_other_squared: float,
    near_reach_squared: float,
    leaf_share: float,
    ray_offset: float,
    buried_low: float,
    buried_high: float,
    disk_cells: wp.int32,
    receiver_offset: wp.int32,
    accessibility: wp.array(dtype=wp.float32),
    bent_normal: wp.array(dtype=wp.vec3),
    walk_count: wp.array(dtype=wp.vec3i),
):
    i = wp.tid() + receiver_offset
    me = receiver_node[i]
    p = node_position[me]
    n = node_normal[me]
    # What the walk did, for cost studies (an empty array records nothing): receivers that return before it none.
    if walk_count.shape[0] > i:
        walk_count[i] = wp.vec3i(0, 0, 0)
    if wp.length(n) == 0.0:
        # A degenerate element has no hemisphere: open, as the disk sum leaves it.
        accessibility[i] = 1.0
        bent_normal[i] = n
        return
    my_vertex = node_vertex[me]
    if vertex_orientation[my_vertex] < 0.0:
        # On a closed part that winds inward the hemisphere faces the enclosed volume: every ray from there meets
        # the part again, so nothing is open (far footprints would leave their few per cent of gaps).
        accessibility[i] = 0.0
        bent_normal[i] = n
        return
    # A receiver buried inside another closed part sees only that part's inside: every ray is blocked. The smooth
    # step (over the winding number of the other closed parts, see burial_kernel) keeps receivers near the boundary
    # from popping between frames; a receiver buried in full needs no walk.
    buried = wp.smoothstep(buried_low, buried_high, vertex_winding[my_vertex])
    if buried >= 1.0:
        accessibility[i] = 0.0
        bent_normal[i] = n
        return
    # The buffer's orientation follows the surface (an edge of the receiver's first triangle), so a rigid motion of
    # the mesh moves the cells with it and gives the same result.
    tx = frame_tangent(n)
    ty = wp.cross(n, tx)
    if vertex_triangle_start[my_vertex] < vertex_triangle_start[my_vertex + 1]:
        first_triangle = vertex_triangles[vertex_triangle_start[my_vertex]]
        neighbour = triangles[3 * first_triangle]
        if neighbour == my_vertex:
            neighbour = triangles[3 * first_triangle + 1]
        to_neighbour = node_position[vertex_node[neighbour]] - p
        along = to_neighbour - wp.dot(to_neighbour, n) * n
        if wp.length(along) > 1.0e-6 * wp.length(to_neighbour):
            tx = wp.normalize(along)
            ty = wp.cross(n, tx)
    h = 2.0 / float(grid)
    edge_width = wp.max(h, FOOTPRINT_EDGE)
    splat_width = wp.max(h, SPLAT_SIZE)
    splat_area = 0.25 * wp.pi * splat_width * splat_width
    # Near-field rays leave from just above the surface, as the ray tracer's do: the receiver's own triangles and
    # those of vertices split at seams then block what they block a ray.
    origin = p + ray_offset * (n + vertex_step[my_vertex])
    # Covered share of each cell of the receiver's hemisphere by the far footprints of one part (the part of
    # ``layer``), summed; and by those of the parts before it in the cell, as independent occluders. Footprints of
    # one part tile its surface side by side, so they add (capped at 1); those of different parts lie one behind
    # another as often as beside each other (seen from a finger, the next fingers' far sides lie 2.7 deep in the
    # directions they block), so a cell's parts combine as 1 - prod(1 - cover).
    cover = _microbuffer_t()
    union = _microbuffer_t()
    # Where in each cell the far footprints lie: the sum of what they added to the cell's cover, and its first and
    # second moments over their positions in the disk (for the final sum's cells that exact triangles block in part).
    far_weight = _microbuffer_t()
    far_x = _microbuffer_t()
    far_y = _microbuffer_t()
    far_squares = _microbuffer_t()
    # 0: no footprint yet; part + 1 for a node of one part; -(node + 1) for a group of several.
    layer = _cell_mask_t()
    # Near-field rays of each cell that some exact triangle blocks, one bit per ray: a union, so triangles that
    # share an edge or overlap (a closed part's front and back) block each ray once.
    blocked = _cell_mask_t()
    # The rays of ``blocked`` that only front faces of closed parts block. Such a ray goes on into the part and
    # leaves it through a back face, which far footprints may stand for as well: in a cell, those footprints and
    # these rays cover the same directions (nested), so the final sum takes the larger share, not their union
    # (footprints of other parts that fall beside them in the same cell are then under-counted: measured, the
    # double count was the larger error).
    front_blocked = _cell_mask_t()
    my_part = node_part[me]
    # Cells covered in full: once every cell of the disk is, nothing further changes the result (0).
    full = int(0)
    node_count = node_skip.shape[0]
    node = int(0)
    visited = int(0)
    footprints = int(0)
    near_triangles = int(0)
    while node < node_count and full < disk_cells:
        visited += 1
        d = node_position[node] - p
        r2 = wp.dot(d, d)
        skip = node_skip[node]
        rad = node_radius[node]
        leaf = skip == node + 1
        # Within a group's reach, its elements' triangles (a sliver's far corners included) may pass close by.
        reach = node_reach[node]
        height = wp.dot(d, n)
        below = height < -rad
        same_part = node_part[node] == my_part
        if below_horizon(height, rad, reach, same_part):
            node = skip
            continue
        if not leaf:
            # Within node_near an element below may be in the near field (see refit_nodes): the walk must reach it.
            near_open = node_near[node][1]
            if same_part:
                near_open = node_near[node][0]
            if (
                r2 < refine_squared * rad * rad
                or r2 < reach * reach
                or r2 < near_open * near_open
                or (not below and node_area[node] > max_solid_angle * r2)
            ):
                # Too close for the group's footprint: descend into its children (the next node in preorder).
                node = node + 1
                continue
        # Close in disk radii, or in reach: a long or bent element is a poor disk further out than a compact one.
        near = (
            leaf
            and node != me
            and in_near_field(r2, rad, reach, same_part, near_squared, near_other_squared, near_reach_squared)
        )
        if near:
            # Near field: the exact triangles of a close element, through each cell's rays (see cell_samples).
            emitter = node_vertex[node]
            for k in range(vertex_triangle_start[emitter], vertex_triangle_start[emitter + 1]):
                tri = vertex_triangles[k]
                ia = triangles[3 * tri]
                ib = triangles[3 * tri + 1]
                ic = triangles[3 * tri + 2]
                # Each triangle is met through each corner whose element is near: rasterise it once. Leave it to a
                # lower-numbered corner (not the receiver's own) whose element the walk is sure to reach as near:
                # it is in the near field, so every group above it holds the receiver within its node_near and is
                # opened, and it is not below the horizon, so no group above it is skipped as below. (Deferring
                # only to corners within their reach, as before, drew a third of the triangles twice or more.)
                deferred = bool(False)
                for c in range(3):
                    corner = triangles[3 * tri + c]
                    if corner < emitter:
                        corner_node = vertex_node[corner]
                        if corner_node != me:
                            to_corner = node_position[corner_node] - p
                            corner_radius = node_radius[corner_node]
                            corner_reach = node_reach[corner_node]
                            corner_same = node_part[corner_node] == my_part
                            if not below_horizon(
                                wp.dot(to_corner, n), corner_radius, corner_reach, corner_same
                            ) and in_near_field(
                                wp.dot(to_corner, to_corner),
                                corner_radius,
                                corner_reach,
                                corner_same,
                                near_squared,
                                near_other_squared,
                                near_reach_squared,
                            ):
                                deferred = True
                if deferred:
                    continue
                qa = node_position[vertex_node[ia]] - origin
                qb = node_position[vertex_node[ib]] - origin
                qc = node_position[vertex_node[ic]] - origin
                ha = wp.dot(qa, n)
                hb = wp.dot(qb, n)
                hc = wp.dot(qc, n)
                if ha <= 0.0 and hb <= 0.0 and hc <= 0.0:
                    continue
                near_triangles += 1
                # Bounds in disk coordinates of the triangle clipped to the upper half-space: its edges are
                # great-circle arcs between the clipped corners' directions.
                bounds = wp.vec4(1.0e9, -1.0e9, 1.0e9, -1.0e9)
                first = wp.vec3(0.0)
                previous = wp.vec3(0.0)
                count = int(0)
                for m in range(3):
                    q0 = qa
                    q1 = qb
                    h0 = ha
                    h1 = hb
                    if m == 1:
                        q0 = qb
                        q1 = qc
                        h0 = hb
                        h1 = hc
                    elif m == 2:
                        q0 = qc
                        q1 = qa
                        h0 = hc
                        h1 = ha
                    for j in range(2):
                        ok = h0 > 0.0
                        q = q0
                        if j == 1:
                            ok = (h0 > 0.0) != (h1 > 0.0)
                            if ok:
                                q = q0 + (q1 - q0) * (h0 / (h0 - h1))
                                q = q - wp.dot(q, n) * n
                        if ok:
                            length = wp.length(q)
                            if length > 0.0:
                                u = q / length
                                if count == 0:
                                    first = u
                                else:
                                    bounds = arc_bounds(previous, u, tx, ty, bounds)
                                previous = u
                                count += 1
                if count > 1:
                    bounds = arc_bounds(previous, first, tx, ty, bounds)
                lo = wp.vec2(bounds[0], bounds[2])
                hi = wp.vec2(bounds[1], bounds[3])
                # Every ray of a cell lies inside its square, so only the cells the bounds overlap can be hit (a
                # hundredth of a cell of slack keeps rounding from dropping a ray on a cell's edge).
                x0 = wp.clamp(int(wp.floor((lo[0] + 1.0) / h - 0.01)), 0, grid - 1)
                x1 = wp.clamp(int(wp.floor((hi[0] + 1.0) / h + 0.01)), 0, grid - 1)
                y0 = wp.clamp(int(wp.floor((lo[1] + 1.0) / h - 0.01)), 0, grid - 1)
                y1 = wp.clamp(int(wp.floor((hi[1] + 1.0) / h + 0.01)), 0, grid - 1)
                # A cell's ray hits the triangle when its direction lies in the cone of the three corners: on the
                # inner side of each edge's plane through the origin. The planes' normals, turned into the disk's
                # frame once, make each cell's test three dot products.
                det = wp.dot(qa, wp.cross(qb, qc))
                # Front face of a closed outward part: the receiver's ray origin lies on its outer side.
                front = vertex_orientation[emitter] > 0.0 and det < 0.0
                if det != 0.0:
                    side_sign = wp.sign(det)
                    nab = side_sign * wp.cross(qa, qb)
                    nbc = side_sign * wp.cross(qb, qc)
                    nca = side_sign * wp.cross(qc, qa)
                    lab = wp.vec3(wp.dot(nab, tx), wp.dot(nab, ty), wp.dot(nab, n))
                    lbc = wp.vec3(wp.dot(nbc, tx), wp.dot(nbc, ty), wp.dot(nbc, n))
                    lca = wp.vec3(wp.dot(nca, tx), wp.dot(nca, ty), wp.dot(nca, n))
                    # Unit plane normals for the cells' cones: a cell whose rays all lie on one side of a plane
                    # needs no test per ray.
                    plane_scale = wp.length(lab) * wp.length(lbc) * wp.length(lca)
                    uab = lab
                    ubc = lbc
                    uca = lca
                    if plane_scale > 0.0:
                        uab = wp.normalize(lab)
                        ubc = wp.normalize(lbc)
                        uca = wp.normalize(lca)
                    for cy in range(y0, y1 + 1):
                        for cx in range(x0, x1 + 1):
                            cell = cy * grid + cx
                            if cell_weight[cell] > 0.0 and cover[cell] < 1.0 and union[cell] < 1.0:
                                first_sample = cell_sample_start[cell]
                                count = cell_sample_start[cell + 1] - first_sample
                                mask = blocked[cell]
                                skip_mask = mask & ~front_blocked[cell]
                                if front:
                                    skip_mask = mask
                                hits = int(0)
                                test = bool(True)
                                if count > 1 and plane_scale > 0.0:
                                    cone = cell_cone[cell]
                                    axis = wp.vec3(cone[0], cone[1], cone[2])
                                    least = wp.min(wp.dot(axis, uab), wp.min(wp.dot(axis, ubc), wp.dot(axis, uca)))
                                    if least < -cone[3]:
                                        test = False
                                    elif least > cone[3]:
                                        hits = ((1 << count) - 1) & ~skip_mask
                                        test = False
                                if test:
                                    for k in range(count):
                                        bit = 1 << k
                                        if (skip_mask & bit) == 0:
                                            cp = cell_sample[first_sample + k]
                                            if (
                                                wp.dot(cp, lab) >= 0.0
                                                and wp.dot(cp, lbc) >= 0.0
                                                and wp.dot(cp, lca) >= 0.0
                                            ):
                                                hits = hits | bit
                                if hits != 0:
                                    if front:
                                        front_blocked[cell] = front_blocked[cell] | hits
                                    else:
                                        front_blocked[cell] = front_blocked[cell] & ~hits
                                    mask = mask | hits
                                    blocked[cell] = mask
                                    if mask == (1 << count) - 1:
                                        # Every ray blocked, front faces or not: the cell is shut either way.
                                        cover[cell] = 1.0
                                        union[cell] = 1.0
                                        full += 1
        elif node != me and r2 > 0.0:
            if leaf:
                # A disk sits at the centroid of the area it stands for (a boundary vertex's lies inside the sheet).
                d = d + node_centroid_offset[node]
                r2 = wp.dot(d, d)
            inverse_r = 1.0 / wp.sqrt(r2)
            v = d * inverse_r
            cos_r = wp.dot(n, v)
            sin_max = wp.min(rad * inverse_r, 1.0)
            if cos_r > -sin_max:
                footprints += 1
                layer_key = node_part[node] + 1
                if layer_key <= 0:
                    layer_key = -1 - node
                # Projected area of the side that can be seen from here. A closed part is seen once, through the
                # surface that shows the receiver its back (its front surface hides the same directions); an open
                # sheet shows either side.
                projected = node_projected_area(
                    node_area, node_flux, node_moment, node_quartic, node, leaf, node_side[node], v, leaf_share
                )
                # Footprint in the unit disk of the tangent plane (Nusselt's analogue): solid angle times cos_r, so
                # equal areas of the disk are equal shares of the cosine-weighted hemisphere.
                footprint = wp.min(projected * wp.max(cos_r, 0.0) * (inverse_r * inverse_r), wp.pi)
                cx_f = wp.dot(v, tx)
                cy_f = wp.dot(v, ty)
                if footprint < splat_area:
                    # Narrower than splat_width (a cell, or SPLAT_SIZE on finer grids): share it bilinearly among
                    # the four nearest cells (binning it into one would leave aliased holes between the cells that
                    # many small footprints happen to miss).
                    gx = (cx_f + 1.0) / h - 0.5
                    gy = (cy_f + 1.0) / h - 0.5
                    ix = int(wp.floor(gx))
                    iy = int(wp.floor(gy))
                    fx = gx - float(ix)
                    fy = gy - float(iy)
                    x0 = wp.clamp(ix, 0, grid - 1)
                    x1 = wp.clamp(ix + 1, 0, grid - 1)
                    y0 = wp.clamp(iy, 0, grid - 1) * grid
                    y1 = wp.clamp(iy + 1, 0, grid - 1) * grid
                    corners = wp.vec4i(y0 + x0, y0 + x1, y1 + x0, y1 + x1)
                    shares = wp.vec4((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy)
                    # Each cell's share of the disk, inverted once per buffer (0 outside the disk).
                    inverse = wp.vec4(
                        cell_inverse_weight[corners[0]],
                        cell_inverse_weight[corners[1]],
                        cell_inverse_weight[corners[2]],
                        cell_inverse_weight[corners[3]],
                    )
                    share_sum = float(0.0)
                    for corner in range(4):
                        if inverse[corner] > 0.0:
                            share_sum += shares[corner]
                    if share_sum > 0.0:
                        scale = footprint / share_sum
                        for corner in range(4):
                            if inverse[corner] > 0.0:
                                # Over the cell's own share of the disk: rim cells are only partly inside.
                                cell = corners[corner]
                                if layer[cell] != layer_key:
                                    union[cell] = fold_layer(union[cell], cover[cell])
                                    cover[cell] = 0.0
                                    layer[cell] = layer_key
                                before = cover[cell]
                                deposit = shares[corner] * scale * inverse[corner]
                                after = before + deposit
                                cover[cell] = after
                                far_weight[cell] = far_weight[cell] + deposit
                                far_x[cell] = far_x[cell] + deposit * cx_f
                                far_y[cell] = far_y[cell] + deposit * cy_f
                                far_squares[cell] = far_squares[cell] + deposit * (cx_f * cx_f + cy_f * cy_f)
                                if before < 1.0 and after >= 1.0 and union[cell] < 1.0:
                                    full += 1
                else:
                    # A small cap of directions maps to an ellipse in the disk: its radial axis shrinks by
                    # cos(theta), which keeps footprints near the horizon inside the disk.
                    radial_length = wp.sqrt(cx_f * cx_f + cy_f * cy_f)
                    ux = float(1.0)
                    uy = float(0.0)
                    if radial_length > 1.0e-6:
                        ux = cx_f / radial_length
                        uy = cy_f / radial_length
                    cos_t = wp.sqrt(wp.max(1.0 - radial_length * radial_length, 0.0))
                    cos_t = wp.max(cos_t, 0.05)
                    a_t = wp.sqrt(footprint / (wp.pi * cos_t))
                    a_r = a_t * cos_t
                    # The true footprint of a surface near the horizon lies inside the disk: move an ellipse that
                    # crosses the rim inward instead of losing the part outside.
                    if radial_length + a_r > 1.0:
                        inward = wp.max(1.0 - a_r, 0.0)
                        cx_f = ux * inward
                        cy_f = uy * inward
                    # An element's or a group's footprint takes its own shape: the ellipse with the second moments of
                    # its area about its centre as seen from here, scaled to the footprint's area. Round disks of long
                    # elements overlap along their short side and leave holes along the long one, which the cap at 1
                    # per cell turns into light gaps (a wall of 2:1 cells at 5 disk radii: 0.333 occluded against
                    # 0.364 exact; 0.353 with their shapes).
                    # In the unit disk a point (dx, dy) from the centre lies at (u1, u2) = inverse(M) (dx, dy) in
                    # the ellipse's own units, M's columns the seen axes.
                    m1x = float(0.0)
                    m1y = float(0.0)
                    m2x = float(0.0)
                    m2y = float(0.0)
                    shaped = bool(False)
                    if node_area[node] > 0.0:
                        # Across the view a displacement w moves the direction by (w - (w.v) v) / r, whose disk
                        # coordinates are its components along tx and ty. (Seen edge-on there is no shape left to
                        # draw: the round rule's soft edge stands.)
                        jx = (tx - wp.dot(tx, v) * v) * inverse_r
                        jy = (ty - wp.dot(ty, v) * v) * inverse_r
                        per_area = 4.0 / node_area[node]
                        spread = node_spread[node]
                        qxx = per_area * moment_form(spread, jx, jx)
                        qxy = per_area * moment_form(spread, jx, jy)
                        qyy = per_area * moment_form(spread, jy, jy)
                        seen_det = qxx * qyy - qxy * qxy
                        if qxx > 0.0 and seen_det > 0.0:
                            seen_area = wp.pi * wp.sqrt(seen_det)
                            if seen_area > 0.05 * footprint:
                                # Scaled to the footprint's area; the columns of the Cholesky factor of the scaled
                                # matrix are axes with that second moment.
                                fit = footprint / seen_area
                                l00 = wp.sqrt(qxx * fit)
                                m1x = l00
                                m1y = qxy * fit / l00
                                m2x = 0.0
                                m2y = wp.sqrt(seen_det / qxx * fit)
                                shaped = True
                    # (Round: radial semi-axis a_r along (ux, uy), tangential a_t across it, within a_t each way.)
                    inverse_det = float(0.0)
                    extent_x = a_t
                    extent_y = a_t
                    if shaped:
                        inverse_det = 1.0 / (m1x * m2y - m2x * m1y)
                        extent_x = wp.sqrt(m1x * m1x + m2x * m2x)
                        extent_y = wp.sqrt(m1y * m1y + m2y * m2y)
                    x0 = wp.clamp(int((cx_f - extent_x + 1.0) / h), 0, grid - 1)
                    x1 = wp.clamp(int((cx_f + extent_x + 1.0) / h), 0, grid - 1)
                    y0 = wp.clamp(int((cy_f - extent_y + 1.0) / h), 0, grid - 1)
                    y1 = wp.clamp(int((cy_f + extent_y + 1.0) / h), 0, grid - 1)
                    for cy in range(y0, y1 + 1):
                        for cx in range(x0, x1 + 1):
                            cell = cy * grid + cx
                            # Cells outside the disk count for nothing, and a cell shut by the parts before this
                            # one's, or by this part already, stays shut: the same result without the edge's sqrts
                            # (3.5-7% of a frame).
                            if cell_weight[cell] == 0.0 or union[cell] >= 1.0:
                                continue
                            if layer[cell] == layer_key and cover[cell] >= 1.0:
                                continue
                            cp = cell_point[cell]
                            dx = cp[0] - cx_f
                            dy = cp[1] - cy_f
                            u1 = float(0.0)
                            u2 = float(0.0)
                            if shaped:
                                u1 = (m2y * dx - m2x * dy) * inverse_det
                                u2 = (m1x * dy - m1y * dx) * inverse_det
                            else:
                                u1 = (dx * ux + dy * uy) / a_r
                                u2 = (dy * ux - dx * uy) / a_t
                            sq = wp.sqrt(u1 * u1 + u2 * u2)
                            offset = wp.sqrt(dx * dx + dy * dy)
                            edge = 1.0e9
                            if sq > 1.0e-6:
                                edge = (1.0 - sq) * offset / sq
                            coverage = wp.clamp(edge / edge_width + 0.5, 0.0, 1.0)
                            if coverage > 0.0 and layer[cell] != layer_key:
                                union[cell] = fold_layer(union[cell], cover[cell])
                                cover[cell] = 0.0
                                layer[cell] = layer_key
                            before = cover[cell]
                            cover[cell] = before + coverage
                            if coverage > 0.0:
                                # The covered part of a cell lies towards the ellipse's centre, by up to half a cell
                                # when only its soft edge reaches in.
                                lx = cx_f - cp[0]
                                ly = cy_f - cp[1]
                                ll = wp.sqrt(lx * lx + ly * ly)
                                shift = float(0.0)
                                if ll > 1.0e-9:
                                    shift = wp.min(ll, 0.5 * h) * (1.0 - wp.min(coverage, 1.0)) / ll
                                px = cp[0] + lx * shift
                                py = cp[1] + ly * shift
                                far_weight[cell] = far_weight[cell] + coverage
                                far_x[cell] = far_x[cell] + coverage * px
                                far_y[cell] = far_y[cell] + coverage * py
                                far_squares[cell] = far_squares[cell] + coverage * (px * px + py * py)
                            if before < 1.0 and cover[cell] >= 1.0 and union[cell] < 1.0:
                                full += 1
        node = skip
    visible = float(0.0)
    weight_sum = float(0.0)
    local_bent = wp.vec3(0.0)
    for cell in range(grid * grid):
        cover[cell] = fold_layer(union[cell], cover[cell])
        open_share = cell_weight[cell] * (1.0 - cover[cell])
        mask = blocked[cell]
        if mask != 0 and cover[cell] < 1.0:
            # Far footprints cover the rays that no exact triangle blocks as they cover the cell; the rays that only
            # front faces block count as nested in the footprints (the larger share of the two).
            count = cell_sample_start[cell + 1] - cell_sample_start[cell]
            hit = int(0)
            front_hit = int(0)
            fmask = front_blocked[cell]
            for k in range(count):
                if (mask & (1 << k)) != 0:
                    hit += 1
                    if (fmask & (1 << k)) != 0:
                        front_hit += 1
            exact_hit = hit - front_hit
            rest = float(count - exact_hit)
            far_share = wp.min(cover[cell], 1.0)
            if rest > 0.0 and exact_hit > 0 and far_weight[cell] > 0.0:
                # Far footprints lie behind the exact triangles (farther off), so the share of them that falls on
                # rays those block shadows nothing more. That share is read from where in the cell they lie: rays
                # near their centroid, within their spread (FAR_SPREAD at least), weigh more. Spread evenly it is
                # the blocked rays' share, and their cover of the other rays is the cell's: independent occluders,
                # the rule before, which over-darkened parts whose neighbours stand in front of more distant ones
                # (a field of 400 cubes: 0.0200 -> 0.0161 mean error).
                mx = far_x[cell] / far_weight[cell]
                my = far_y[cell] / far_weight[cell]
                variance = wp.max(far_squares[cell] / far_weight[cell] - mx * mx - my * my, 0.0)
                sigma2 = 0.5 * variance + (FAR_SPREAD * h) * (FAR_SPREAD * h)
                first_sample = cell_sample_start[cell]
                # Weights relative to the nearest ray's, so that none underflows to leave the cell's rule.
                nearest = float(1.0e9)
                for k in range(count):
                    sp = cell_sample[first_sample + k]
                    nearest = wp.min(nearest, (sp[0] - mx) * (sp[0] - mx) + (sp[1] - my) * (sp[1] - my))
                on_exact = float(0.0)
                on_all = float(0.0)
                for k in range(count):
                    sp = cell_sample[first_sample + k]
                    gx = sp[0] - mx
                    gy = sp[1] - my
                    g = wp.exp(-(gx * gx + gy * gy - nearest) / (2.0 * sigma2))
                    on_all += g
                    if (mask & (1 << k)) != 0 and (fmask & (1 << k)) == 0:
                        on_exact += g
                if on_all > 0.0:
                    far_share = wp.min(far_share * (1.0 - on_exact / on_all) * float(count) / rest, 1.0)
            if rest > 0.0:
                share = wp.max(far_share, float(front_hit) / rest)
                open_share = cell_weight[cell] * (rest / float(count)) * (1.0 - share)
            else:
                open_share = 0.0
        visible += open_share
        weight_sum += cell_weight[cell]
        # Summed in the disk's frame, turned into world space once.
        local_bent += open_share * cell_point[cell]
    # (Inside another closed part the buffer's far footprints would leave a few per cent of gaps: the fade closes them.)
    accessibility[i] = wp.clamp(visible / weight_sum, 0.0, 1.0) * (1.0 - buried)
    bent = local_bent[0] * tx + local_bent[1] * ty + local_bent[2] * n
    length = wp.length(bent)
    if length > 0.0:
        bent_normal[i] = bent / length
    else:
        bent_normal[i] = n
    if walk_count.shape[0] > i:
        walk_count[i] = wp.vec3i(visited, footprints, near_triangles)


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


def microbuffer_pass(
    receiver_node,
    node_skip,
    node_position,
    node_normal,
    node_area,
    node_radius,
    node_flux,
    node_moment,
    node_quartic,
    node_reach,
    node_near,
    node_centroid_offset,
    node_spread,
    node_side,
    node_part,
    node_vertex,
    vertex_node,
    vertex_orientation,
    vertex_winding,
    vertex_step,
    triangles,
    vertex_triangle_start,
    vertex_triangles,
    cell_weight,
    cell_inverse_weight,
    cell_point,
    cell_sample_start,
    cell_sample,
    cell_cone,
    accessibility,
    bent_normal,
    *,
    resolution: int,
    refine: float,
    near_field: float,
    ray_offset: float,
    near_field_other: float | None = None,
    near_reach: float = 1.0,
    max_solid_angle: float = 1.0e30,
    leaf_share: float = 0.5,
    buried: tuple[float, float] | None = (0.3, 0.6),
    disk_cells: int,
    receiver_start: int = 0,
    receiver_count: int | None = None,
    walk_count=None,
    device: str = "cpu",
    record_cmd: bool = False,
):
    """Accessibility by rasterising occluders into a per-receiver hemisphere buffer (Christensen's microbuffer).

    Each receiver walks the hierarchy as in :func:`occlusion_pass`, but instead of summing shadow terms it marks the
    cells of a ``resolution x resolution`` grid over the unit disk of its tangent plane (Nusselt's analogue: equal
    areas there are equal shares of the cosine-weighted hemisphere) that each occluder covers. Overlapping occluders
    then shadow once, which is what removes Bunnell's double shadowing without extra passes. Near elements are
    rasterised as their exact triangles, through each cell's rays (one, or more in the cells by the rim that span a
    wide range of elevations: :func:`cell_samples`); a cell's rays that a triangle blocks stay blocked (a union),
    and far footprints cover the rest of the cell as they cover it, except the rays that only front faces of closed
    parts block: such a ray goes on to a back face, which far footprints may already stand for, so those rays and
    the footprints count as nested shares of the cell (the larger one), not as a union. Distant elements and groups
    add the footprint of their visible projected area: one part's footprints in a cell add up (capped at 1), and
    the parts in a cell combine as independent occluders. Elements of other parts than the receiver's are exact
    out to ``near_field_other`` disk radii.
    A receiver on a closed part that winds inward (``vertex_orientation`` -1) faces the volume it encloses, where
    every ray meets the part again: it is 0 without a walk.

    Args:
        receiver_node: Leaf node of each receiver, int32, shape [receiver_count].
        node_skip, node_position, node_normal, node_area, node_radius, node_side, node_part, node_vertex,
            vertex_node, triangles, vertex_triangle_start, vertex_triangles: As in :func:`occlusion_pass`.
        vertex_orientation: +1 on closed outward parts, -1 on closed inward parts, 0 on open parts, float32,
            shape [vertex_count].
        vertex_winding: Winding number of the other closed parts at each vertex (:func:`burial_pass`), float32,
            shape [vertex_count].
        vertex_step: Each vertex's step along the surface (:func:`surface_steps`): near-field rays start at
            ``p + ray_offset * (n + step)``, vec3, shape [vertex_count].
        node_flux: Vector area of each element and group (see :func:`warp_ao.kernels.hierarchy.refit_nodes`), vec3,
            shape [node_count].
        node_moment: Second moment of each node's normals, ``sum(a n n^T)`` over its elements' triangle thirds
            (world units squared), ``normal_moment_t``, shape [node_count]: with ``node_area`` and ``node_flux`` it
            bounds the area that a curved or folded node projects in each direction, not only its net vector area.
        node_quartic: Fourth moment of each node's normals over the same area
            (:data:`warp_ao.kernels.elements.QUARTIC_ENTRIES`), float32, shape [node_count, 15]: a group's projected
            area between those bounds (see :func:`node_projected_area`).
        node_reach: Radius about each node's position that covers its elements' triangles (see
            :func:`warp_ao.kernels.hierarchy.refit_nodes`): a receiver within it opens the group, and rasterises a
            leaf's triangles exactly, however far its disk, float32, shape [node_count].
        node_near: Radius about each group's position within which an element below it may be in the near field
            of a receiver of the same part (x) or of another part (y), from
            :func:`warp_ao.kernels.hierarchy.refit_nodes` with the same near fields: a receiver within it opens the
            group, so the walk reaches every near element, float32 pairs, vec2, shape [node_count] (leaf entries
            unused).
        node_centroid_offset: As in :func:`occlusion_pass`: a far element's footprint is that of a disk at its
            centroid.
        node_spread: Second moment of each node's area about its centroid (elements': see
            :func:`warp_ao.kernels.elements.compute_elements`; groups': :func:`warp_ao.kernels.hierarchy.refit_nodes`),
            ``normal_moment_t``, shape [node_count]: a far element's or group's footprint is the ellipse with those
            moments as seen from the receiver (the moments' components across the view, in the disk's frame), with
            the area of its projected footprint (seen edge-on it stays round).
        cell_weight: Share of the cosine-weighted hemisphere per cell (sums to 1), float32, shape
            [resolution * resolution]; see :func:`cell_table`.
        cell_inverse_weight: ``1 / (pi * cell_weight)`` per cell, 0 outside the disk, float32, shape
            [resolution * resolution]: a footprint's area in the disk times it is the share of the cell it covers.
        cell_point: Representative unit direction per cell in the tangent frame (x, y in the disk, z up), vec3,
            shape [resolution * resolution].
        cell_sample_start, cell_sample: Near-field rays of each cell, from :func:`cell_samples`: int32, shape
            [resolution * resolution + 1], and vec3, shape [ray_count] (at most MAX_CELL_SAMPLES per cell).
        cell_cone: A cone about each cell's rays, from :func:`cell_cones`: unit axis and the sine of its half-angle,
            vec4, shape [resolution * resolution]. A near triangle whose three edge planes hold a cell's whole cone
            on one side blocks all or none of its rays without a test per ray.
        accessibility: Output per-receiver accessibility in [0, 1], float32, shape [receiver_count].
        bent_normal: Output per-receiver unit bent normal (mean open direction, world space), vec3,
            shape [receiver_count].
        resolution: Cells per side of the grid, at most ``isqrt(MAX_CELLS)`` (24).
        refine: Descend into a group closer than this many bounding radii.
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_field: Rasterise the exact triangles of elements closer than this many disk radii.
        ray_offset: Near-field rays start this far above the receiver (world units), like the ray tracer's.
        near_field_other: The same for elements of other parts than the receiver's; default ``near_field``, and
            never less.
        near_reach: Also rasterise them within this many times their ``node_reach``.
        leaf_share: Share of the gap between ``|flux . v|`` and ``sqrt(area * v . moment . v)`` that an element's
            two sides project beyond the first (its triangles folding over a crease).
        buried: Winding numbers of other closed parts over which a receiver fades to buried (accessibility 0);
            None turns it off.
        disk_cells: Cells with weight > 0 in ``cell_weight``. A receiver whose every cell is covered in full stops
            walking (its accessibility is 0 whatever else it would meet).
        receiver_start: First receiver of this launch.
        receiver_count: Receivers in this launch; defaults to all from ``receiver_start``.
        walk_count: Optional output per receiver: nodes the walk visited, far footprints it drew and near triangles
            it rasterised (0 for receivers that need no walk), vec3i, shape [receiver_count]; None records nothing.
        device: Warp device.
        record_cmd: Pack the launch without running it and return it (a ``wp.Launch``, run with its ``launch()``):
            every later call of it reads the same arrays, whatever they then hold.

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    if not 1 <= resolution * resolution <= MAX_CELLS:
        raise ValueError(f"microbuffer resolution must be 1 to {math.isqrt(MAX_CELLS)}, got {resolution}")
    if not near_reach >= 0.0:
        raise ValueError(f"near_reach must be >= 0, got {near_reach}")
    low, high = buried if buried is not None else (1.0e30, 2.0e30)
    if receiver_count is None:
        receiver_count = receiver_node.shape[0] - receiver_start
    if receiver_count <= 0:
        return
    if walk_count is None:
        walk_count = wp.empty(0, dtype=wp.vec3i, device=device)
    return wp.launch(
        microbuffer_pass_kernel,
        dim=receiver_count,
        inputs=[
            receiver_node,
            node_skip,
            node_position,
            node_normal,
            node_area,
            node_radius,
            node_flux,
            node_moment,
            node_quartic,
            node_reach,
            node_near,
            node_centroid_offset,
            node_spread,
            node_side,
            node_part,
            node_vertex,
            vertex_node,
            vertex_orientation,
            vertex_winding,
            vertex_step,
            triangles,
            vertex_triangle_start,
            vertex_triangles,
            cell_weight,
            cell_inverse_weight,
            cell_point,
            cell_sample_start,
            cell_sample,
            cell_cone,
            int(resolution),
            float(min(refine * refine, 3.0e38)),
            float(max_solid_angle),
            *near_field_squares(near_field, near_field_other, near_reach),
            float(leaf_share),
            float(ray_offset),
            float(low),
            float(high),
            int(disk_cells),
            int(receiver_start),
        ],
        outputs=[accessibility, bent_normal, walk_count],
        device=device,
        record_cmd=record_cmd,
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
        node_reach, vertex_orientation: As in :func:`microbuffer_pass`.
        node_burial_flags: :func:`burial_flags`, int32, shape [node_count].
        vertex_step: As in :func:`microbuffer_pass`: winding numbers are measured where the rays start.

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

    Runs after :func:`microbuffer_pass`, on the receivers whose accessibility it found under ``gate``: the winding
    number of the receiver's own part at the point its near-field rays start (exact triangles near, dipoles far;
    about 0 on an unfolded surface) is added to that of the other parts (``vertex_winding``) and the fade over
    ``buried`` is applied to the rest.

    Args:
        receiver_node: As in :func:`microbuffer_pass`.
        tree: The hierarchy, parts and triangles (:func:`burial_tree`).
        vertex_winding: Winding number of the other closed parts per vertex (:func:`burial_pass`), float32,
            shape [vertex_count].
        accessibility: Per-receiver accessibility from :func:`microbuffer_pass`, updated in place, float32,
            shape [receiver_count].
        refine, near_field, ray_offset: As in :func:`burial_pass`.
        buried: Winding numbers over which a receiver fades to 0, as in :func:`microbuffer_pass`.
        gate: Receivers at or above this accessibility are left as they are.
        receiver_start, receiver_count, device, record_cmd: As in :func:`microbuffer_pass`.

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
            :func:`microbuffer_pass`.
        step: Output unit directions perpendicular to the vertex normals (0 where a vertex has no triangle), vec3,
            shape [vertex_count].
        device: Warp device.
        record_cmd: As in :func:`microbuffer_pass`.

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

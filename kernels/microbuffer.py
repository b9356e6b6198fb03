"""The microbuffer: each receiver rasterises its occluders into a small grid over its cosine-weighted hemisphere.

Christensen's point-based occlusion over Bunnell's hierarchy. Every receiver walks the threaded hierarchy; near
elements block the rays of the cells their exact triangles cover (a union of rays), far elements and groups add the
footprint of the area they project (one part's footprints add up in a cell, different parts fold as mostly
independent occluders). Overlapping occluders thus shadow once, which is what removes Bunnell's double shadowing
without extra passes.

The kernel reads its arrays through four ``wp.struct``s, built once by the host (:class:`DiskOcclusion
<warp_ao.occlusion.DiskOcclusion>` refills the arrays in place every frame):
:class:`~warp_ao.kernels.hierarchy.HierarchyArrays` (the nodes), :class:`~warp_ao.kernels.hierarchy.SurfaceArrays`
(per-vertex data and the triangles, both shared with Bunnell's sum), :class:`CellArrays` (the buffer's cell tables) and
:class:`ReceiverOutputs`, with the scalar settings in :class:`MicrobufferSettings`. Adding an array is one field
and its use.
"""

import math

import warp as wp

from warp_ao.kernels.elements import (
    SIDE_BACK,
    SIDE_BOTH,
    SIDE_FRONT,
    SIDE_INVERTED,
    moment_form,
    normal_moment_t,
    projected_moment,
    quartic_form,
)
from warp_ao.kernels.hierarchy import HierarchyArrays, SurfaceArrays, near_field_squared, near_field_squares
from warp_ao.kernels.raytrace import frame_tangent
from warp_ao.kernels.sh import sh_rotate, sh_vector_t
from warp_ao.kernels.tuning import CLOSED_FAR_SIDE_LIGHT, FAR_SPREAD, FOOTPRINT_EDGE, NEST_SHARE, SPLAT_SIZE

wp.set_module_options({"enable_backward": False})

MAX_GRID = 24
"""Cells per side of the largest microbuffer: each row's live cells fit one int32 of bits."""
MAX_CELLS = MAX_GRID * MAX_GRID
"""Cells of the largest microbuffer (576)."""
_microbuffer_t = wp.types.vector(length=MAX_CELLS, dtype=wp.float32)
_cell_mask_t = wp.types.vector(length=MAX_CELLS, dtype=wp.int32)
_row_mask_t = wp.types.vector(length=MAX_GRID, dtype=wp.int32)
_cell_light_t = wp.types.matrix(shape=(MAX_CELLS, 4), dtype=wp.float32)
"""Per cell a row of light: radiosity times weight (three channels), and the weight."""
_cell_colour_t = wp.types.matrix(shape=(MAX_CELLS, 3), dtype=wp.float32)
MAX_CELL_SAMPLES = 16
"""Near-field rays per cell at most: one bit each of the cell's int32 mask of blocked rays."""


@wp.struct
class CellArrays:
    """The microbuffer's cells over the unit disk, row-major, ``resolution * resolution`` of them.

    Attributes:
        weight: Share of the cosine-weighted hemisphere per cell (sums to 1; 0 outside the disk), float32.
        inverse_weight: ``1 / (pi * weight)`` per cell, 0 outside the disk, float32: a footprint's area in the disk
            times it is the share of the cell it covers.
        row_inside: Per row of the grid, bit ``x`` set where cell ``x`` of the row lies inside the disk
            (:func:`warp_ao.microbuffer_cells.disk_row_masks`), int32, shape [resolution].
        point: Representative unit direction per cell in the tangent frame (x, y in the disk, z up), vec3.
        sample_start: First near-field ray of each cell plus the end, int32, shape [cell_count + 1].
        sample: Near-field ray directions in the tangent frame, vec3, shape [ray_count] (at most
            :data:`MAX_CELL_SAMPLES` per cell).
        cone: A cone about each cell's rays: unit axis and the sine of its half-angle, vec4. A near triangle whose
            three edge planes hold a cell's whole cone on one side blocks all or none of its rays without a test
            per ray.
        sh: Mean of each SH basis function (:mod:`warp_ao.kernels.sh`) over the cell's part of the disk lifted to
            the hemisphere, in the tangent frame (:func:`warp_ao.microbuffer_cells.cell_sh_table`), float32, shape
            [cell_count, coefficients] (9 or 16), or [0, 0] for no radiance transfer.
        sh_directions, sh_inverse: The rotation of SH coefficients from the tangent frame into world axes
            (:func:`warp_ao.transfer.rotation_table`), shapes [coefficients] vec3 and [coefficients, coefficients].
    """

    weight: wp.array(dtype=wp.float32)
    inverse_weight: wp.array(dtype=wp.float32)
    row_inside: wp.array(dtype=wp.int32)
    point: wp.array(dtype=wp.vec3)
    sample_start: wp.array(dtype=wp.int32)
    sample: wp.array(dtype=wp.vec3)
    cone: wp.array(dtype=wp.vec4)
    sh: wp.array2d(dtype=wp.float32)
    sh_directions: wp.array(dtype=wp.vec3)
    sh_inverse: wp.array2d(dtype=wp.float32)


@wp.struct
class MicrobufferSettings:
    """The walk's scalar settings, from :func:`microbuffer_settings`.

    Attributes:
        grid: Cells per side.
        refine_squared: Descend into a group closer than this many bounding radii, squared.
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_squared: Near field of elements of the receiver's own part, in disk radii, squared.
        near_other_squared: Near field of elements of other parts, in disk radii, squared.
        near_reach_squared: Near field in multiples of an element's reach, squared.
        leaf_share: Share of the gap between ``|flux . v|`` and ``sqrt(area * v . moment . v)`` that an element's two
            sides project beyond the first.
        ray_offset: Near-field rays start this far above the receiver (world units).
        buried_low: Winding number of other closed parts where a receiver starts to fade to buried.
        buried_high: Winding number where it is buried in full (accessibility 0).
        disk_cells: Cells inside the disk: a receiver whose every one is covered in full stops walking.
    """

    grid: wp.int32
    refine_squared: wp.float32
    max_solid_angle: wp.float32
    near_squared: wp.float32
    near_other_squared: wp.float32
    near_reach_squared: wp.float32
    leaf_share: wp.float32
    ray_offset: wp.float32
    buried_low: wp.float32
    buried_high: wp.float32
    disk_cells: wp.int32


@wp.struct
class ReceiverOutputs:
    """What the pass writes per receiver.

    Attributes:
        accessibility: Accessibility in [0, 1], float32, shape [receiver_count].
        bent_normal: Unit bent normal (mean open direction, world space), vec3, shape [receiver_count].
        walk_count: Nodes the walk visited, far footprints it drew and near triangles it rasterised (0 for
            receivers that need no walk), vec3i, shape [receiver_count], or shape [0] to record nothing.
        transfer: SH radiance transfer in world axes, ``(1/pi) * integral of V max(0, n.w) Y_j dw``
            (:mod:`warp_ao.transfer`), float32, shape [receiver_count, coefficients], or [0, 0] for none.
    """

    accessibility: wp.array(dtype=wp.float32)
    bent_normal: wp.array(dtype=wp.vec3)
    walk_count: wp.array(dtype=wp.vec3i)
    transfer: wp.array2d(dtype=wp.float32)


@wp.struct
class RadianceArrays:
    """The light that a gathering walk (:func:`microbuffer_pass` with ``radiance``) reads and writes.

    Attributes:
        node_value: Radiosity of each node's front side, ``pi`` times its radiance (``albedo * irradiance`` at an
            element, the area-weighted mean over a group's elements: :func:`warp_ao.kernels.lighting.refit_values`),
            vec3, shape [node_count].
        gathered: Irradiance that each receiver's covered cells bring, ``sum over cells of (covered share of the
            cosine-weighted hemisphere) * (radiosity of what covers it)``, vec3, shape [receiver_count] (written).
    """

    node_value: wp.array(dtype=wp.vec3)
    gathered: wp.array(dtype=wp.vec3)


@wp.func
def write_uniform_transfer(outputs: ReceiverOutputs, i: int, t0: float):
    """Receiver ``i``'s transfer where it needs no walk: ``t0`` in the constant term, 0 elsewhere (a degenerate
    element has no direction; a buried or inward one sees nothing)."""
    for j in range(wp.where(outputs.transfer.shape[0] > i, outputs.transfer.shape[1], 0)):
        outputs.transfer[i, j] = wp.where(j == 0, t0, 0.0)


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
    occluders of different parts in one cell are counted as independent, with
    :data:`warp_ao.kernels.tuning.NEST_SHARE` of them nested."""
    c = wp.min(layer, 1.0)
    return (1.0 - NEST_SHARE) * (1.0 - (1.0 - union) * (1.0 - c)) + NEST_SHARE * wp.max(union, c)


@wp.func
def ellipse_coverage(
    cp: wp.vec3,
    cx: float,
    cy: float,
    shaped: bool,
    m1x: float,
    m1y: float,
    m2x: float,
    m2y: float,
    inverse_det: float,
    ux: float,
    uy: float,
    a_r: float,
    a_t: float,
    edge_width: float,
):
    """Share of a cell (its direction ``cp``, disk coordinates in x and y) that a far footprint's ellipse centred at
    ``(cx, cy)`` covers, with a soft edge ``edge_width`` wide.

    A shaped ellipse has the axes ``(m1x, m1y)`` and ``(m2x, m2y)`` (``inverse_det`` the inverse of their
    determinant); a round one the radial semi-axis ``a_r`` along ``(ux, uy)`` and ``a_t`` across it.
    """
    dx = cp[0] - cx
    dy = cp[1] - cy
    u1 = float(0.0)
    u2 = float(0.0)
    if shaped:
        # In the ellipse's own units a point (dx, dy) from the centre lies at inverse(M) (dx, dy).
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
    return wp.clamp(edge / edge_width + 0.5, 0.0, 1.0)


@wp.func
def covered_point(cp: wp.vec3, cx: float, cy: float, coverage: float, h: float):
    """Where in a cell (direction ``cp``) the part an ellipse centred at ``(cx, cy)`` covers lies, in disk
    coordinates: towards the centre, by up to half a cell (width ``h``) when only its soft edge reaches in."""
    lx = cx - cp[0]
    ly = cy - cp[1]
    ll = wp.sqrt(lx * lx + ly * ly)
    shift = float(0.0)
    if ll > 1.0e-9:
        shift = wp.min(ll, 0.5 * h) * (1.0 - wp.min(coverage, 1.0)) / ll
    return wp.vec2(cp[0] + lx * shift, cp[1] + ly * shift)


@wp.func
def splat_corners(cx: float, cy: float, h: float, grid: int):
    """The four cells nearest the disk point ``(cx, cy)`` (cell size ``h``) and its bilinear shares among them.

    Returns:
        ``(cells, rows, columns, shares)``: the cells as indices (low row's two, then the high row's), their two
        rows and two columns, and the four weights (summing to 1).
    """
    gx = (cx + 1.0) / h - 0.5
    gy = (cy + 1.0) / h - 0.5
    ix = int(wp.floor(gx))
    iy = int(wp.floor(gy))
    fx = gx - float(ix)
    fy = gy - float(iy)
    x0 = wp.clamp(ix, 0, grid - 1)
    x1 = wp.clamp(ix + 1, 0, grid - 1)
    row0 = wp.clamp(iy, 0, grid - 1)
    row1 = wp.clamp(iy + 1, 0, grid - 1)
    y0 = row0 * grid
    y1 = row1 * grid
    corners = wp.vec4i(y0 + x0, y0 + x1, y1 + x0, y1 + x1)
    shares = wp.vec4((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy)
    return corners, wp.vec2i(row0, row1), wp.vec2i(x0, x1), shares


@wp.func
def corner_inverse_weights(inverse_weight: wp.array(dtype=wp.float32), corners: wp.vec4i):
    """:attr:`CellArrays.inverse_weight` of four cells (0 outside the disk)."""
    return wp.vec4(
        inverse_weight[corners[0]], inverse_weight[corners[1]], inverse_weight[corners[2]], inverse_weight[corners[3]]
    )


@wp.func
def inside_share(shares: wp.vec4, inverse: wp.vec4):
    """The bilinear shares of the corners that lie inside the disk, summed."""
    total = float(0.0)
    for corner in range(4):
        if inverse[corner] > 0.0:
            total += shares[corner]
    return total


@wp.func
def light_slot(
    key: int,
    depth: float,
    cover: float,
    weight: float,
    far_side: bool,
    value: wp.vec4,
    front_key: int,
    front_depth: float,
    front_cover: float,
    front: wp.vec4,
    rest: wp.vec4,
):
    """One far footprint's light in a cell of the gathering walk. The cell keeps its nearest part (its key, nearest
    depth, summed cover and light) apart from the parts behind it (their light); a light is a row of
    :data:`_cell_light_t`, radiosity times weight and the weight.

    Args:
        key: The footprint's part (``layer_key``).
        depth: Its distance from the receiver (world units).
        cover: What it adds to the cell's cover (0 for a closed part's element that faces the receiver, drawn for
            its light alone).
        weight: Its light's weight: its cover, or the facing element's own footprint.
        far_side: A closed part's element drawn from behind: its light counts
            :data:`warp_ao.kernels.tuning.CLOSED_FAR_SIDE_LIGHT` of its weight, a fallback where nothing else lights
            the slot.
        value: Its radiosity, and 1.
        front_key, front_depth, front_cover, front, rest: The cell's slots before it.

    Returns:
        The slots after it, in the same order.
    """
    light = value * wp.where(far_side, CLOSED_FAR_SIDE_LIGHT * weight, weight)
    if key == front_key:
        return front_key, wp.min(front_depth, depth), front_cover + cover, front + light, rest
    if front_key == 0 or depth < front_depth:
        # A nearer part: the one in front so far joins the rest.
        return key, depth, cover, light, rest + front
    return front_key, front_depth, front_cover, front, rest + light


@wp.func
def clipped_triangle_bounds(
    qa: wp.vec3, qb: wp.vec3, qc: wp.vec3, ha: float, hb: float, hc: float, n: wp.vec3, tx: wp.vec3, ty: wp.vec3
):
    """Bounds (xmin, xmax, ymin, ymax) in disk coordinates of the directions of a triangle clipped to the upper
    half-space: its edges are great-circle arcs between the clipped corners' directions.

    ``qa, qb, qc`` are the corners from the ray origin and ``ha, hb, hc`` their heights along the normal ``n``;
    ``tx, ty`` the disk's axes.
    """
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
    return bounds


@wp.func
def cell_ray_hits(
    sample: wp.array(dtype=wp.vec3),
    cone_table: wp.array(dtype=wp.vec4),
    cell: int,
    first_sample: int,
    count: int,
    skip_mask: int,
    lab: wp.vec3,
    lbc: wp.vec3,
    lca: wp.vec3,
    uab: wp.vec3,
    ubc: wp.vec3,
    uca: wp.vec3,
    unit_planes: bool,
):
    """The bits of a cell's near-field rays (``count`` of them from ``first_sample`` of :attr:`CellArrays.sample`)
    that a triangle's three edge planes (``lab, lbc, lca`` in the disk's frame, inner side positive; ``uab, ubc,
    uca`` the same made unit, where ``unit_planes``) all hold on their inner side, leaving out those of
    ``skip_mask``. The cell's cone decides all or none of its rays where it can."""
    hits = int(0)
    test = bool(True)
    # The one edge plane that crosses the cell's cone, where only one does (the other two
    # hold the cone on their inner side): its rays need only that plane's test.
    single = bool(False)
    crossing = lab
    if count > 1 and unit_planes:
        cone = cone_table[cell]
        axis = wp.vec3(cone[0], cone[1], cone[2])
        dab = wp.dot(axis, uab)
        dbc = wp.dot(axis, ubc)
        dca = wp.dot(axis, uca)
        least = wp.min(dab, wp.min(dbc, dca))
        if least < -cone[3]:
            test = False
        elif least > cone[3]:
            hits = ((1 << count) - 1) & ~skip_mask
            test = False
        else:
            inside_ab = dab > cone[3]
            inside_bc = dbc > cone[3]
            inside_ca = dca > cone[3]
            if inside_bc and inside_ca:
                single = True
            elif inside_ab and inside_ca:
                single = True
                crossing = lbc
            elif inside_ab and inside_bc:
                single = True
                crossing = lca
    if test and single:
        for k in range(count):
            bit = 1 << k
            if (skip_mask & bit) == 0:
                if wp.dot(sample[first_sample + k], crossing) >= 0.0:
                    hits = hits | bit
    elif test:
        for k in range(count):
            bit = 1 << k
            if (skip_mask & bit) == 0:
                cp = sample[first_sample + k]
                if wp.dot(cp, lab) >= 0.0 and wp.dot(cp, lbc) >= 0.0 and wp.dot(cp, lca) >= 0.0:
                    hits = hits | bit
    return hits


@wp.func
def part_blocked_open_share(
    weight: float,
    sample: wp.array(dtype=wp.vec3),
    first_sample: int,
    count: int,
    cover: float,
    mask: int,
    fmask: int,
    far_weight: float,
    far_x: float,
    far_y: float,
    far_squares: float,
    h: float,
):
    """Open share of the hemisphere in a cell whose near-field rays exact triangles block in part.

    Args:
        weight: The cell's share of the cosine-weighted hemisphere.
        sample, first_sample, count: The cell's rays in :attr:`CellArrays.sample`.
        cover: The cell's cover by far footprints, every part folded in (below 1).
        mask: The rays some exact triangle blocks (a bit each); ``fmask`` those only front faces block.
        far_weight, far_x, far_y, far_squares: What the far footprints added to the cell's cover, and its first
            and second moments over their positions in the disk.
        h: Cell width in disk units.
    """
    open_share = float(0.0)
    # Far footprints cover the rays that no exact triangle blocks as they cover the cell; the rays that only
    # front faces block count as nested in the footprints (the larger share of the two).
    hit = wp.bit_count(mask)
    front_hit = wp.bit_count(mask & fmask)
    exact_hit = hit - front_hit
    rest = float(count - exact_hit)
    far_share = wp.min(cover, 1.0)
    if rest > 0.0 and exact_hit > 0 and far_weight > 0.0:
        # Far footprints lie behind the exact triangles (farther off), so the share of them that falls on
        # rays those block shadows nothing more. That share is read from where in the cell they lie: rays
        # near their centroid, within their spread (FAR_SPREAD at least), weigh more. Spread evenly it is
        # the blocked rays' share, and their cover of the other rays is the cell's: independent occluders,
        # the rule before, which over-darkened parts whose neighbours stand in front of more distant ones
        # (a field of 400 cubes: 0.0200 -> 0.0161 mean error).
        mx = far_x / far_weight
        my = far_y / far_weight
        variance = wp.max(far_squares / far_weight - mx * mx - my * my, 0.0)
        sigma2 = 0.5 * variance + (FAR_SPREAD * h) * (FAR_SPREAD * h)
        # Weights relative to the nearest ray's, so that none underflows to leave the cell's rule.
        nearest = float(1.0e9)
        for k in range(count):
            sp = sample[first_sample + k]
            nearest = wp.min(nearest, (sp[0] - mx) * (sp[0] - mx) + (sp[1] - my) * (sp[1] - my))
        on_exact = float(0.0)
        on_all = float(0.0)
        for k in range(count):
            sp = sample[first_sample + k]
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
        open_share = weight * (rest / float(count)) * (1.0 - share)
    else:
        open_share = 0.0
    return open_share


def _pass_kernel(gather: bool) -> wp.Kernel:
    """The microbuffer walk as a kernel: accessibility alone (``gather`` False), or also the light that the
    covered cells see (``gather`` True; :func:`microbuffer_pass` with ``radiance``). One body, so both walk alike;
    ``wp.static`` drops the gather's buffers and sums from the accessibility kernel at code generation."""

    def microbuffer_pass_kernel(
        receiver_node: wp.array(dtype=wp.int32),
        nodes: HierarchyArrays,
        surface: SurfaceArrays,
        cells: CellArrays,
        settings: MicrobufferSettings,
        receiver_offset: wp.int32,
        radiance: RadianceArrays,
        outputs: ReceiverOutputs,
    ):
        i = wp.tid() + receiver_offset
        me = receiver_node[i]
        p = nodes.position[me]
        n = nodes.normal[me]
        # What the walk did, for cost studies (an empty array records nothing): receivers that return before it none.
        if outputs.walk_count.shape[0] > i:
            outputs.walk_count[i] = wp.vec3i(0, 0, 0)
        if wp.length(n) == 0.0:
            # A degenerate element has no hemisphere: open, as the disk sum leaves it.
            outputs.accessibility[i] = 1.0
            outputs.bent_normal[i] = n
            write_uniform_transfer(outputs, i, 0.282095)
            if wp.static(gather):
                radiance.gathered[i] = wp.vec3(0.0)
            return
        my_vertex = nodes.vertex[me]
        if surface.vertex_orientation[my_vertex] < 0.0:
            # On a closed part that winds inward the hemisphere faces the enclosed volume: every ray from there meets
            # the part again, so nothing is open (far footprints would leave their few per cent of gaps).
            outputs.accessibility[i] = 0.0
            outputs.bent_normal[i] = n
            write_uniform_transfer(outputs, i, 0.0)
            if wp.static(gather):
                # (Inside a closed part every ray meets its inside: back faces, which reflect nothing here.)
                radiance.gathered[i] = wp.vec3(0.0)
            return
        # A receiver buried inside another closed part sees only that part's inside: every ray is blocked. The smooth
        # step (over the winding number of the other closed parts, see burial_kernel) keeps receivers near the boundary
        # from popping between frames; a receiver buried in full needs no walk.
        buried = wp.smoothstep(settings.buried_low, settings.buried_high, surface.vertex_winding[my_vertex])
        if buried >= 1.0:
            outputs.accessibility[i] = 0.0
            outputs.bent_normal[i] = n
            write_uniform_transfer(outputs, i, 0.0)
            if wp.static(gather):
                # (Inside a closed part every ray meets its inside: back faces, which reflect nothing here.)
                radiance.gathered[i] = wp.vec3(0.0)
            return
        # The buffer's orientation follows the surface (an edge of the receiver's first triangle), so a rigid motion of
        # the mesh moves the cells with it and gives the same result.
        tx = frame_tangent(n)
        ty = wp.cross(n, tx)
        if surface.vertex_triangle_start[my_vertex] < surface.vertex_triangle_start[my_vertex + 1]:
            first_triangle = surface.vertex_triangles[surface.vertex_triangle_start[my_vertex]]
            neighbour = surface.triangles[3 * first_triangle]
            if neighbour == my_vertex:
                neighbour = surface.triangles[3 * first_triangle + 1]
            to_neighbour = nodes.position[surface.vertex_node[neighbour]] - p
            along = to_neighbour - wp.dot(to_neighbour, n) * n
            if wp.length(along) > 1.0e-6 * wp.length(to_neighbour):
                tx = wp.normalize(along)
                ty = wp.cross(n, tx)
        h = 2.0 / float(settings.grid)
        edge_width = wp.max(h, FOOTPRINT_EDGE)
        splat_width = wp.max(h, SPLAT_SIZE)
        splat_area = 0.25 * wp.pi * splat_width * splat_width
        # Near-field rays leave from just above the surface, as the ray tracer's do: the receiver's own triangles and
        # those of vertices split at seams then block what they block a ray.
        origin = p + settings.ray_offset * (n + surface.vertex_step[my_vertex])
        # Covered share of each cell of the receiver's hemisphere by the far footprints of one part (the part of
        # ``layer``), summed; and by those of the parts before it in the cell, as independent occluders. Footprints of
        # one part tile its surface side by side, so they add (capped at 1); those of different parts lie one behind
        # another as often as beside each other (seen from a finger, the next fingers' far sides lie 2.7 deep in the
        # directions they block), so a cell's parts combine as 1 - prod(1 - cover).
        cover = _microbuffer_t()
        union = _microbuffer_t()
        # Where in each cell the far footprints lie: the sum of what they added to the cell's cover, and its first and
        # second moments over their positions in the disk (for the final sum's cells that exact triangles block in
        # part).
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
        # Per row, one bit for each cell inside the disk that is not yet shut (covered in full: by exact triangles,
        # by one part's footprints, or by the parts before it). A shut cell stays shut whatever is drawn later, so the
        # near field and the far footprints visit only the set bits: on the assembly scene 57% of the cells that near
        # triangles' bounds hold were shut already.
        live = _row_mask_t()
        for cy in range(settings.grid):
            live[cy] = cells.row_inside[cy]
        if wp.static(gather):
            # The light of what covers each cell, summed. Near field: per cell, the radiosity of the front face that
            # claimed each blocked ray first, summed over its rays (``lit``: the rays a front face has claimed; a ray
            # only back faces block sees nothing lit). Far field: the footprints' radiosity weighted by what they
            # add to the cell; a closed part's far-side elements (drawn for its silhouette, seen from behind) go
            # apart, as the fallback of a cell that no front-facing footprint reaches.
            near_light = _cell_colour_t()
            lit = _cell_mask_t()
            front_key = _cell_mask_t()
            front_depth = _microbuffer_t()
            front_cover = _microbuffer_t()
            front_light = _cell_light_t()
            rest_light = _cell_light_t()
        my_part = nodes.part[me]
        # Cells covered in full: once every cell of the disk is, nothing further changes the result (0).
        full = int(0)
        node_count = nodes.skip.shape[0]
        node = int(0)
        visited = int(0)
        footprints = int(0)
        near_triangles = int(0)
        while node < node_count and full < settings.disk_cells:
            visited += 1
            d = nodes.position[node] - p
            r2 = wp.dot(d, d)
            skip = nodes.skip[node]
            rad = nodes.radius[node]
            leaf = skip == node + 1
            # Within a group's reach, its elements' triangles (a sliver's far corners included) may pass close by.
            reach = nodes.reach[node]
            height = wp.dot(d, n)
            below = height < -rad
            same_part = nodes.part[node] == my_part
            if below_horizon(height, rad, reach, same_part):
                node = skip
                continue
            if not leaf:
                # Within node_near an element below may be in the near field (see refit_nodes): the walk must reach it.
                near_open = nodes.near[node][1]
                if same_part:
                    near_open = nodes.near[node][0]
                if (
                    r2 < settings.refine_squared * rad * rad
                    or r2 < reach * reach
                    or r2 < near_open * near_open
                    or (not below and nodes.area[node] > settings.max_solid_angle * r2)
                ):
                    # Too close for the group's footprint: descend into its children (the next node in preorder).
                    node = node + 1
                    continue
            # Close in disk radii, or in reach: a long or bent element is a poor disk further out than a compact one.
            near = (
                leaf
                and node != me
                and in_near_field(
                    r2,
                    rad,
                    reach,
                    same_part,
                    settings.near_squared,
                    settings.near_other_squared,
                    settings.near_reach_squared,
                )
            )
            if near:
                # Near field: the exact triangles of a close element, through each cell's rays (see cell_samples).
                emitter = nodes.vertex[node]
                for k in range(surface.vertex_triangle_start[emitter], surface.vertex_triangle_start[emitter + 1]):
                    tri = surface.vertex_triangles[k]
                    ia = surface.triangles[3 * tri]
                    ib = surface.triangles[3 * tri + 1]
                    ic = surface.triangles[3 * tri + 2]
                    # Each triangle is met through each corner whose element is near: rasterise it once. Leave it to a
                    # lower-numbered corner (not the receiver's own) whose element the walk is sure to reach as near:
                    # it is in the near field, so every group above it holds the receiver within its node_near and is
                    # opened, and it is not below the horizon, so no group above it is skipped as below. (Deferring
                    # only to corners within their reach, as before, drew a third of the triangles twice or more.)
                    deferred = bool(False)
                    for c in range(3):
                        corner = surface.triangles[3 * tri + c]
                        if corner < emitter:
                            corner_node = surface.vertex_node[corner]
                            if corner_node != me:
                                to_corner = nodes.position[corner_node] - p
                                corner_radius = nodes.radius[corner_node]
                                corner_reach = nodes.reach[corner_node]
                                corner_same = nodes.part[corner_node] == my_part
                                if not below_horizon(
                                    wp.dot(to_corner, n), corner_radius, corner_reach, corner_same
                                ) and in_near_field(
                                    wp.dot(to_corner, to_corner),
                                    corner_radius,
                                    corner_reach,
                                    corner_same,
                                    settings.near_squared,
                                    settings.near_other_squared,
                                    settings.near_reach_squared,
                                ):
                                    deferred = True
                    if deferred:
                        continue
                    qa = nodes.position[surface.vertex_node[ia]] - origin
                    qb = nodes.position[surface.vertex_node[ib]] - origin
                    qc = nodes.position[surface.vertex_node[ic]] - origin
                    ha = wp.dot(qa, n)
                    hb = wp.dot(qb, n)
                    hc = wp.dot(qc, n)
                    if ha <= 0.0 and hb <= 0.0 and hc <= 0.0:
                        continue
                    near_triangles += 1
                    bounds = clipped_triangle_bounds(qa, qb, qc, ha, hb, hc, n, tx, ty)
                    lo = wp.vec2(bounds[0], bounds[2])
                    hi = wp.vec2(bounds[1], bounds[3])
                    # Every ray of a cell lies inside its square, so only the cells the bounds overlap can be hit (a
                    # hundredth of a cell of slack keeps rounding from dropping a ray on a cell's edge).
                    x0 = wp.clamp(int(wp.floor((lo[0] + 1.0) / h - 0.01)), 0, settings.grid - 1)
                    x1 = wp.clamp(int(wp.floor((hi[0] + 1.0) / h + 0.01)), 0, settings.grid - 1)
                    y0 = wp.clamp(int(wp.floor((lo[1] + 1.0) / h - 0.01)), 0, settings.grid - 1)
                    y1 = wp.clamp(int(wp.floor((hi[1] + 1.0) / h + 0.01)), 0, settings.grid - 1)
                    span = ((1 << (x1 - x0 + 1)) - 1) << x0
                    any_live = int(0)
                    for cy in range(y0, y1 + 1):
                        any_live = any_live | (live[cy] & span)
                    if any_live == 0:
                        # Every cell it could hit is shut already.
                        continue
                    # A cell's ray hits the triangle when its direction lies in the cone of the three corners: on the
                    # inner side of each edge's plane through the origin. The planes' normals, turned into the disk's
                    # frame once, make each cell's test three dot products.
                    det = wp.dot(qa, wp.cross(qb, qc))
                    # Front face of a closed outward part: the receiver's ray origin lies on its outer side.
                    front = surface.vertex_orientation[emitter] > 0.0 and det < 0.0
                    if wp.static(gather):
                        # What the triangle reflects towards the receiver: its corners' mean radiosity from its
                        # front side (det < 0: the ray origin lies on the side its winding faces), nothing from behind.
                        facing = det < 0.0
                        tri_value = (
                            radiance.node_value[surface.vertex_node[ia]]
                            + radiance.node_value[surface.vertex_node[ib]]
                            + radiance.node_value[surface.vertex_node[ic]]
                        ) / 3.0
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
                            bits = live[cy] & span
                            while bits != 0:
                                lowest = bits & (-bits)
                                bits = bits ^ lowest
                                cx = wp.bit_count(lowest - 1)
                                cell = cy * settings.grid + cx
                                first_sample = cells.sample_start[cell]
                                count = cells.sample_start[cell + 1] - first_sample
                                mask = blocked[cell]
                                skip_mask = mask & ~front_blocked[cell]
                                if front:
                                    skip_mask = mask
                                tested_mask = skip_mask
                                if wp.static(gather):
                                    # A front face claims the rays it hits that no front face has claimed yet, blocked
                                    # already or not: the rays the occlusion skips are tested again for it.
                                    if facing:
                                        tested_mask = skip_mask & lit[cell]
                                hits = cell_ray_hits(
                                    cells.sample,
                                    cells.cone,
                                    cell,
                                    first_sample,
                                    count,
                                    tested_mask,
                                    lab,
                                    lbc,
                                    lca,
                                    uab,
                                    ubc,
                                    uca,
                                    plane_scale > 0.0,
                                )
                                if wp.static(gather):
                                    if facing:
                                        claimed = hits & ~lit[cell]
                                        if claimed != 0:
                                            lit[cell] = lit[cell] | claimed
                                            rays = float(wp.bit_count(claimed))
                                            near_light[cell] = near_light[cell] + rays * tri_value
                                            if lit[cell] == (1 << count) - 1:
                                                # Every ray claimed by a front face: nothing drawn later changes
                                                # what the cell sees (the first claim holds; the far field lies
                                                # behind blocked rays), so it is shut for the gather too.
                                                cover[cell] = 1.0
                                                union[cell] = 1.0
                                                blocked[cell] = lit[cell]
                                                live[cy] = live[cy] & ~lowest
                                                full += 1
                                    # The occlusion's own hits: those of the rays it tests.
                                    hits = hits & ~skip_mask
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
                                        if not wp.static(gather):
                                            # (A gathering walk shuts no cell: a front face drawn later may still
                                            # claim its rays.)
                                            live[cy] = live[cy] & ~lowest
                                            full += 1
            elif node != me and r2 > 0.0:
                if leaf:
                    # A disk sits at the centroid of the area it stands for (a boundary vertex's lies inside the sheet).
                    d = d + nodes.centroid_offset[node]
                    r2 = wp.dot(d, d)
                inverse_r = 1.0 / wp.sqrt(r2)
                v = d * inverse_r
                cos_r = wp.dot(n, v)
                sin_max = wp.min(rad * inverse_r, 1.0)
                if cos_r > -sin_max:
                    footprints += 1
                    layer_key = nodes.part[node] + 1
                    if layer_key <= 0:
                        layer_key = -1 - node
                    # Projected area of the side that can be seen from here. A closed part is seen once, through the
                    # surface that shows the receiver its back (its front surface hides the same directions); an open
                    # sheet shows either side.
                    projected = node_projected_area(
                        nodes.area,
                        nodes.flux,
                        nodes.moment,
                        nodes.quartic,
                        node,
                        leaf,
                        nodes.side[node],
                        v,
                        settings.leaf_share,
                    )
                    # Footprint in the unit disk of the tangent plane (Nusselt's analogue): solid angle times cos_r, so
                    # equal areas of the disk are equal shares of the cosine-weighted hemisphere.
                    footprint = wp.min(projected * wp.max(cos_r, 0.0) * (inverse_r * inverse_r), wp.pi)
                    cx_f = wp.dot(v, tx)
                    cy_f = wp.dot(v, ty)
                    if wp.static(gather):
                        # What the footprint reflects towards the receiver: the node's radiosity times the share of its
                        # drawn area that faces the receiver (1 for a closed part, seen through its silhouette, and for
                        # a part drawn by its front side alone).
                        seen_value = radiance.node_value[node]
                        depth = r2 * inverse_r
                        node_side = nodes.side[node]
                        # One side projects half of both sides' area, plus or minus the directed part (as in
                        # node_projected_area): the side facing the receiver is the minus one.
                        flux_v = wp.dot(nodes.flux[node], v)
                        if node_side == SIDE_BOTH and projected > 0.0:
                            seen_value = seen_value * wp.clamp(0.5 - 0.5 * flux_v / projected, 0.0, 1.0)
                        # The light a unit of weight brings, and the weight (the slots' fourth column).
                        seen_light = wp.vec4(seen_value[0], seen_value[1], seen_value[2], 1.0)
                        # A closed part's element is drawn from behind, for the silhouette its far side closes: its
                        # own light is that of the wrong side. Facing the receiver it is drawn for its light alone
                        # (no cover), splatted like a small footprint.
                        far_side = leaf and node_side == SIDE_BACK
                        if far_side and flux_v < 0.0:
                            # Its facing side projects what its far side does less the directed part.
                            facing_area = projected - flux_v
                            lit_footprint = wp.min(facing_area * wp.max(cos_r, 0.0) * (inverse_r * inverse_r), wp.pi)
                            lit_corners, lit_rows, lit_columns, lit_shares = splat_corners(cx_f, cy_f, h, settings.grid)
                            lit_inverse = corner_inverse_weights(cells.inverse_weight, lit_corners)
                            lit_share_sum = inside_share(lit_shares, lit_inverse)
                            if lit_share_sum > 0.0 and lit_footprint > 0.0:
                                for corner in range(4):
                                    if lit_inverse[corner] > 0.0:
                                        cell = lit_corners[corner]
                                        w = lit_shares[corner] * lit_footprint / lit_share_sum * lit_inverse[corner]
                                        slot_key, slot_depth, slot_cover, slot_front, slot_rest = light_slot(
                                            layer_key,
                                            depth,
                                            0.0,
                                            w,
                                            False,
                                            seen_light,
                                            front_key[cell],
                                            front_depth[cell],
                                            front_cover[cell],
                                            front_light[cell],
                                            rest_light[cell],
                                        )
                                        front_key[cell] = slot_key
                                        front_depth[cell] = slot_depth
                                        front_cover[cell] = slot_cover
                                        front_light[cell] = slot_front
                                        rest_light[cell] = slot_rest
                    if footprint < splat_area:
                        # Narrower than splat_width (a cell, or SPLAT_SIZE on finer grids): share it bilinearly among
                        # the four nearest cells (binning it into one would leave aliased holes between the cells that
                        # many small footprints happen to miss).
                        corners, corner_rows, corner_columns, shares = splat_corners(cx_f, cy_f, h, settings.grid)
                        # Each cell's share of the disk, inverted once per buffer (0 outside the disk).
                        inverse = corner_inverse_weights(cells.inverse_weight, corners)
                        share_sum = inside_share(shares, inverse)
                        if share_sum > 0.0:
                            scale = footprint / share_sum
                            for corner in range(4):
                                corner_row = corner_rows[corner // 2]
                                corner_bit = 1 << corner_columns[corner % 2]
                                # (A shut cell stays shut: what it would add there changes nothing.)
                                if inverse[corner] > 0.0 and (live[corner_row] & corner_bit) != 0:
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
                                    if wp.static(gather):
                                        slot_key, slot_depth, slot_cover, slot_front, slot_rest = light_slot(
                                            layer_key,
                                            depth,
                                            deposit,
                                            deposit,
                                            far_side,
                                            seen_light,
                                            front_key[cell],
                                            front_depth[cell],
                                            front_cover[cell],
                                            front_light[cell],
                                            rest_light[cell],
                                        )
                                        front_key[cell] = slot_key
                                        front_depth[cell] = slot_depth
                                        front_cover[cell] = slot_cover
                                        front_light[cell] = slot_front
                                        rest_light[cell] = slot_rest
                                    far_y[cell] = far_y[cell] + deposit * cy_f
                                    far_squares[cell] = far_squares[cell] + deposit * (cx_f * cx_f + cy_f * cy_f)
                                    if before < 1.0 and after >= 1.0 and union[cell] < 1.0:
                                        if not wp.static(gather):
                                            live[corner_row] = live[corner_row] & ~corner_bit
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
                        # An element's or a group's footprint takes its own shape: the ellipse with the second moments
                        # of its area about its centre as seen from here, scaled to the footprint's area. Round disks of
                        # long elements overlap along their short side and leave holes along the long one, which the
                        # cap at 1 per cell turns into light gaps (a wall of 2:1 cells at 5 disk radii: 0.333 occluded
                        # against 0.364 exact; 0.353 with their shapes).
                        # In the unit disk a point (dx, dy) from the centre lies at (u1, u2) = inverse(M) (dx, dy) in
                        # the ellipse's own units, M's columns the seen axes.
                        m1x = float(0.0)
                        m1y = float(0.0)
                        m2x = float(0.0)
                        m2y = float(0.0)
                        shaped = bool(False)
                        if nodes.area[node] > 0.0:
                            # Across the view a displacement w moves the direction by (w - (w.v) v) / r, whose disk
                            # coordinates are its components along tx and ty. (Seen edge-on there is no shape left to
                            # draw: the round rule's soft edge stands.)
                            jx = (tx - wp.dot(tx, v) * v) * inverse_r
                            jy = (ty - wp.dot(ty, v) * v) * inverse_r
                            per_area = 4.0 / nodes.area[node]
                            spread = nodes.spread[node]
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
                        x0 = wp.clamp(int((cx_f - extent_x + 1.0) / h), 0, settings.grid - 1)
                        x1 = wp.clamp(int((cx_f + extent_x + 1.0) / h), 0, settings.grid - 1)
                        y0 = wp.clamp(int((cy_f - extent_y + 1.0) / h), 0, settings.grid - 1)
                        y1 = wp.clamp(int((cy_f + extent_y + 1.0) / h), 0, settings.grid - 1)
                        span = ((1 << (x1 - x0 + 1)) - 1) << x0
                        for cy in range(y0, y1 + 1):
                            # Cells outside the disk count for nothing, and a shut cell stays shut: only the live ones
                            # are drawn (the same result without the edge's sqrts).
                            bits = live[cy] & span
                            while bits != 0:
                                lowest = bits & (-bits)
                                bits = bits ^ lowest
                                cx = wp.bit_count(lowest - 1)
                                cell = cy * settings.grid + cx
                                cp = cells.point[cell]
                                coverage = ellipse_coverage(
                                    cp,
                                    cx_f,
                                    cy_f,
                                    shaped,
                                    m1x,
                                    m1y,
                                    m2x,
                                    m2y,
                                    inverse_det,
                                    ux,
                                    uy,
                                    a_r,
                                    a_t,
                                    edge_width,
                                )
                                if coverage > 0.0 and layer[cell] != layer_key:
                                    union[cell] = fold_layer(union[cell], cover[cell])
                                    cover[cell] = 0.0
                                    layer[cell] = layer_key
                                before = cover[cell]
                                cover[cell] = before + coverage
                                if coverage > 0.0:
                                    covered = covered_point(cp, cx_f, cy_f, coverage, h)
                                    px = covered[0]
                                    py = covered[1]
                                    far_weight[cell] = far_weight[cell] + coverage
                                    far_x[cell] = far_x[cell] + coverage * px
                                    if wp.static(gather):
                                        slot_key, slot_depth, slot_cover, slot_front, slot_rest = light_slot(
                                            layer_key,
                                            depth,
                                            coverage,
                                            coverage,
                                            far_side,
                                            seen_light,
                                            front_key[cell],
                                            front_depth[cell],
                                            front_cover[cell],
                                            front_light[cell],
                                            rest_light[cell],
                                        )
                                        front_key[cell] = slot_key
                                        front_depth[cell] = slot_depth
                                        front_cover[cell] = slot_cover
                                        front_light[cell] = slot_front
                                        rest_light[cell] = slot_rest
                                    far_y[cell] = far_y[cell] + coverage * py
                                    far_squares[cell] = far_squares[cell] + coverage * (px * px + py * py)
                                if before < 1.0 and cover[cell] >= 1.0 and union[cell] < 1.0:
                                    if not wp.static(gather):
                                        live[cy] = live[cy] & ~lowest
                                        full += 1
            node = skip
        visible = float(0.0)
        weight_sum = float(0.0)
        local_bent = wp.vec3(0.0)
        # Radiance transfer: each cell's open share times its SH means, in the disk's frame (rotated once, below).
        coefficients = wp.where(outputs.transfer.shape[0] > i, cells.sh.shape[1], 0)
        local_sh = sh_vector_t()
        if wp.static(gather):
            gathered = wp.vec3(0.0)
        for cell in range(settings.grid * settings.grid):
            cover[cell] = fold_layer(union[cell], cover[cell])
            open_share = cells.weight[cell] * (1.0 - cover[cell])
            mask = blocked[cell]
            if mask != 0 and cover[cell] < 1.0:
                open_share = part_blocked_open_share(
                    cells.weight[cell],
                    cells.sample,
                    cells.sample_start[cell],
                    cells.sample_start[cell + 1] - cells.sample_start[cell],
                    cover[cell],
                    mask,
                    front_blocked[cell],
                    far_weight[cell],
                    far_x[cell],
                    far_y[cell],
                    far_squares[cell],
                    h,
                )
            visible += open_share
            if wp.static(gather):
                # The cell's covered share sees what covers it: its exactly blocked rays their front faces' light,
                # the rest the far footprints' mean light (a closed part's far side where nothing else reached).
                blocked_share = cells.weight[cell] - open_share
                if blocked_share > 0.0:
                    near_share = float(0.0)
                    if mask != 0:
                        rays = float(wp.bit_count(mask))
                        samples = float(cells.sample_start[cell + 1] - cells.sample_start[cell])
                        near_share = wp.min(cells.weight[cell] * rays / samples, blocked_share)
                        gathered += (near_share / rays) * near_light[cell]
                    far_share = blocked_share - near_share
                    if far_share > 0.0:
                        # The nearest part in the cell shows as much as it covers; the rest of the far share sees
                        # the parts behind it, mixed by what they drew.
                        front_share = wp.min(wp.min(front_cover[cell], 1.0) * cells.weight[cell], far_share)
                        front_row = front_light[cell]
                        rest_row = rest_light[cell]
                        front_mean = wp.vec3(0.0)
                        rest_mean = wp.vec3(0.0)
                        if front_row[3] > 0.0:
                            front_mean = wp.vec3(front_row[0], front_row[1], front_row[2]) / front_row[3]
                        if rest_row[3] > 0.0:
                            rest_mean = wp.vec3(rest_row[0], rest_row[1], rest_row[2]) / rest_row[3]
                        else:
                            rest_mean = front_mean
                        if front_row[3] <= 0.0:
                            front_mean = rest_mean
                        gathered += front_share * front_mean + (far_share - front_share) * rest_mean
            weight_sum += cells.weight[cell]
            # Summed in the disk's frame, turned into world space once.
            local_bent += open_share * cells.point[cell]
            # (Loops of constant length, which Warp unrolls: one to ``coefficients`` added a fifth to the frame.)
            if coefficients == 9 and open_share > 0.0:
                for j in range(9):
                    local_sh[j] += open_share * cells.sh[cell, j]
            elif coefficients == 16 and open_share > 0.0:
                for j in range(16):
                    local_sh[j] += open_share * cells.sh[cell, j]
        # (Inside another closed part the buffer's far footprints would leave a few per cent of gaps: the fade closes
        # them.)
        outputs.accessibility[i] = wp.clamp(visible / weight_sum, 0.0, 1.0) * (1.0 - buried)
        bent = local_bent[0] * tx + local_bent[1] * ty + local_bent[2] * n
        length = wp.length(bent)
        if length > 0.0:
            outputs.bent_normal[i] = bent / length
        else:
            outputs.bent_normal[i] = n
        if coefficients > 0:
            # Normalised and faded as the accessibility is, so that 2 sqrt(pi) T_0 stays equal to it.
            world = sh_rotate(
                local_sh * ((1.0 - buried) / weight_sum), tx, ty, n, cells.sh_directions, cells.sh_inverse
            )
            for j in range(coefficients):
                outputs.transfer[i, j] = world[j]
        if outputs.walk_count.shape[0] > i:
            outputs.walk_count[i] = wp.vec3i(visited, footprints, near_triangles)
        if wp.static(gather):
            radiance.gathered[i] = gathered * ((1.0 - buried) / weight_sum)

    return wp.Kernel(
        microbuffer_pass_kernel,
        key="microbuffer_gather_kernel" if gather else "microbuffer_pass_kernel",
        module=wp.get_module(__name__),
    )


microbuffer_pass_kernel = _pass_kernel(False)
"""Accessibility, bent normals and transfer per receiver (:func:`microbuffer_pass`)."""
microbuffer_gather_kernel = _pass_kernel(True)
"""The same walk, also gathering the light of what covers each cell (:func:`microbuffer_pass` with ``radiance``)."""


def fill_struct(struct_type, **fields):
    """A ``struct_type`` instance with every field set from ``fields`` (each named once, none missing).

    Raises:
        TypeError: A field of the struct is missing from ``fields``, or ``fields`` names one it does not have.
    """
    names = set(struct_type.vars)
    missing = sorted(names - fields.keys())
    unknown = sorted(fields.keys() - names)
    if missing or unknown:
        raise TypeError(f"{struct_type.key}: missing fields {missing}, unknown fields {unknown}")
    instance = struct_type()
    for name, value in fields.items():
        setattr(instance, name, value)
    return instance


def microbuffer_settings(
    *,
    resolution: int,
    refine: float,
    max_solid_angle: float,
    near_field: float,
    near_field_other: float | None,
    near_reach: float,
    leaf_share: float,
    ray_offset: float,
    buried: tuple[float, float] | None,
    disk_cells: int,
) -> MicrobufferSettings:
    """The scalar settings of :func:`microbuffer_pass`.

    Args:
        resolution: Cells per side of the grid, at most ``isqrt(MAX_CELLS)`` (24).
        refine: Descend into a group closer than this many bounding radii.
        max_solid_angle: Also descend into a group whose area over squared distance exceeds this (steradians).
        near_field: Rasterise the exact triangles of elements closer than this many disk radii.
        near_field_other: The same for elements of other parts than the receiver's; None is ``near_field``, and
            never less.
        near_reach: Also rasterise them within this many times their ``reach``.
        leaf_share: Share of the gap between ``|flux . v|`` and ``sqrt(area * v . moment . v)`` that an element's
            two sides project beyond the first (its triangles folding over a crease).
        ray_offset: Near-field rays start this far above the receiver (world units), like the ray tracer's.
        buried: Winding numbers of other closed parts over which a receiver fades to buried (accessibility 0);
            None turns it off.
        disk_cells: Cells with weight > 0 in the cell table. A receiver whose every cell is covered in full stops
            walking (its accessibility is 0 whatever else it would meet).

    Raises:
        ValueError: ``resolution`` outside 1 to 24, or a negative ``near_reach``.
    """
    if not 1 <= resolution * resolution <= MAX_CELLS:
        raise ValueError(f"microbuffer resolution must be 1 to {math.isqrt(MAX_CELLS)}, got {resolution}")
    if not near_reach >= 0.0:
        raise ValueError(f"near_reach must be >= 0, got {near_reach}")
    low, high = buried if buried is not None else (1.0e30, 2.0e30)
    near_squared, near_other_squared, near_reach_squared = near_field_squares(near_field, near_field_other, near_reach)
    return fill_struct(
        MicrobufferSettings,
        grid=int(resolution),
        refine_squared=float(min(refine * refine, 3.0e38)),
        max_solid_angle=float(max_solid_angle),
        near_squared=near_squared,
        near_other_squared=near_other_squared,
        near_reach_squared=near_reach_squared,
        leaf_share=float(leaf_share),
        ray_offset=float(ray_offset),
        buried_low=float(low),
        buried_high=float(high),
        disk_cells=int(disk_cells),
    )


def receiver_outputs(accessibility, bent_normal, walk_count=None, transfer=None, *, device: str) -> ReceiverOutputs:
    """The outputs of :func:`microbuffer_pass`: see :class:`ReceiverOutputs` (``walk_count`` or ``transfer`` None
    records none)."""
    if walk_count is None:
        walk_count = wp.empty(0, dtype=wp.vec3i, device=device)
    if transfer is None:
        transfer = wp.empty((0, 0), dtype=wp.float32, device=device)
    return fill_struct(
        ReceiverOutputs, accessibility=accessibility, bent_normal=bent_normal, walk_count=walk_count, transfer=transfer
    )


def microbuffer_pass(
    receiver_node,
    nodes: HierarchyArrays,
    surface: SurfaceArrays,
    cells: CellArrays,
    outputs: ReceiverOutputs,
    *,
    settings: MicrobufferSettings,
    radiance: RadianceArrays = None,
    receiver_start: int = 0,
    receiver_count: int | None = None,
    device: str,
    record_cmd: bool = False,
):
    """Accessibility by rasterising occluders into a per-receiver hemisphere buffer (Christensen's microbuffer), and
    with ``radiance`` one bounce of light through the same visibility (his point-based colour bleeding).

    Each receiver walks the hierarchy as in :func:`warp_ao.kernels.shadow_sum.occlusion_pass`, but instead of summing
    shadow terms it marks the cells of a ``resolution x resolution`` grid over the unit disk of its tangent plane
    (Nusselt's analogue: equal areas there are equal shares of the cosine-weighted hemisphere) that each occluder
    covers. Overlapping occluders then shadow once, which is what removes Bunnell's double shadowing without extra
    passes. Near elements are rasterised as their exact triangles, through each cell's rays (one, or more in the
    cells by the rim that span a wide range of elevations: :func:`warp_ao.microbuffer_cells.cell_samples`); a cell's
    rays that a triangle blocks stay blocked (a union), and far footprints cover the rest of the cell as they cover
    it, except the rays that only front faces of closed parts block: such a ray goes on to a back face, which far
    footprints may already stand for, so those rays and the footprints count as nested shares of the cell (the
    larger one), not as a union. Distant elements and groups add the footprint of their visible projected area: one
    part's footprints in a cell add up (capped at 1), and the parts in a cell combine as independent occluders.
    Elements of other parts than the receiver's are exact out to ``near_field_other`` disk radii.
    A receiver on a closed part that winds inward (``vertex_orientation`` -1) faces the volume it encloses, where
    every ray meets the part again: it is 0 without a walk.

    With ``radiance`` the walk (:data:`microbuffer_gather_kernel`, whose ``outputs`` are the same bit for bit) also
    takes, in each covered cell, the light of what covers it: a near triangle's rays the corners' mean radiosity of
    the first front face that blocks them (back faces reflect nothing), far footprints their nodes' radiosity times
    the share of their drawn area that faces the receiver, the cell's nearest part first (:func:`light_slot`), a
    closed part's far-side elements standing in only where nothing else lights the cell. The cell's covered share
    (what the accessibility leaves out of it) times that light, summed over the cells, is the irradiance the receiver
    gathers, so overlapping occluders bring their light once, as they shadow once. A cell is shut early only once a
    front face has claimed every ray: a front face drawn later may still claim a blocked one.

    Args:
        receiver_node: Leaf node of each receiver, int32, shape [receiver_count].
        nodes: The hierarchy (:class:`HierarchyArrays`).
        surface: Per-vertex data and triangles (:class:`SurfaceArrays`).
        cells: The cell tables of a ``resolution x resolution`` buffer (:class:`CellArrays`).
        outputs: Per-receiver results, written (:class:`ReceiverOutputs`).
        settings: From :func:`microbuffer_settings`.
        radiance: The nodes' radiosity, and the gathered irradiance per receiver (written): :func:`radiance_arrays`;
            None gathers none.
        receiver_start: First receiver of this launch.
        receiver_count: Receivers in this launch; defaults to all from ``receiver_start``.
        device: Warp device.
        record_cmd: Pack the launch without running it and return it (a ``wp.Launch``, run with its ``launch()``):
            every later call of it reads the same arrays, whatever they then hold. Its ``receiver_offset``
            parameter is the first receiver.

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    if receiver_count is None:
        receiver_count = receiver_node.shape[0] - receiver_start
    if receiver_count <= 0:
        return None
    kernel = microbuffer_gather_kernel
    if radiance is None:
        kernel = microbuffer_pass_kernel
        radiance = radiance_arrays(wp.empty(0, dtype=wp.vec3, device=device), wp.empty(0, dtype=wp.vec3, device=device))
    return wp.launch(
        kernel,
        dim=receiver_count,
        inputs=[receiver_node, nodes, surface, cells, settings, int(receiver_start), radiance],
        outputs=[outputs],
        device=device,
        record_cmd=record_cmd,
    )


def radiance_arrays(node_value, gathered) -> RadianceArrays:
    """The light of a gathering :func:`microbuffer_pass`: see :class:`RadianceArrays` (both on the launch's device)."""
    return fill_struct(RadianceArrays, node_value=node_value, gathered=gathered)

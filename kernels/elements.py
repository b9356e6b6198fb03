"""Disk elements from deformed points: one oriented disk per vertex.

Each vertex becomes an element with
- position: the vertex itself,
- normal: the normalised, area-weighted sum of the adjacent triangle normals,
- area: one third of the adjacent triangles' areas,
- spread: the second moment of the vertex's share of its triangles (the region between its edges' midpoints and
  the triangles' centroids) about its centroid, so that far footprints of long elements take the shape of that share
  and tile as the triangles do instead of overlapping as round disks,
- vector area and the fourth moment of its triangles' normals, from which far footprints take the area it (or a
  group, summing them) projects in each direction.

The vertex-to-triangle adjacency is a CSR table built once from the topology, so every element is a
gather over its own triangles: no atomics, and the same sum order on every device.
"""

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

normal_moment_t = wp.types.vector(length=6, dtype=wp.float32)
"""A symmetric 3 x 3 second moment (of normals, ``sum(a n n^T)``, or of positions), as (xx, yy, zz, xy, xz, yz)."""


QUARTIC_ENTRIES = 15
"""Distinct entries of a fourth moment of normals, ``sum(a n_i n_j n_k n_l)`` over an area: the sums of
``a nx^p ny^q nz^r`` (p + q + r = 4) in the order xxxx, yyyy, zzzz, xxxy, xxxz, xyyy, yyyz, xzzz, yzzz, xxyy, xxzz,
yyzz, xxyz, xyyz, xyzz. Nodes keep them in a [node_count, 15] float32 array beside their second moments (the walk
reads them only for groups; a 15-wide vector in place of the second moment measured no faster); with the vector area
and the second moment they give the area a surface projects in every direction
(:func:`warp_ao.kernels.occlusion.node_projected_area`)."""

normal_quartic_t = wp.types.vector(length=QUARTIC_ENTRIES, dtype=wp.float32)
"""A fourth moment's entries (:data:`QUARTIC_ENTRIES`) as one vector, for sums within a kernel."""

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
def quartic_of(n: wp.vec3, area: float):
    """The fourth moment of one flat facet: ``area`` times the monomials of its unit normal ``n``."""
    x = n[0]
    y = n[1]
    z = n[2]
    return area * normal_quartic_t(
        x * x * x * x,
        y * y * y * y,
        z * z * z * z,
        x * x * x * y,
        x * x * x * z,
        x * y * y * y,
        y * y * y * z,
        x * z * z * z,
        y * z * z * z,
        x * x * y * y,
        x * x * z * z,
        y * y * z * z,
        x * x * y * z,
        x * y * y * z,
        x * y * z * z,
    )


@wp.func
def quartic_form(quartic: wp.array2d(dtype=wp.float32), node: int, v: wp.vec3):
    """``sum(a (n . v)^4)`` of a node's fourth moment (a row of ``quartic``)."""
    x = v[0]
    y = v[1]
    z = v[2]
    xx = x * x
    yy = y * y
    zz = z * z
    return (
        quartic[node, 0] * xx * xx
        + quartic[node, 1] * yy * yy
        + quartic[node, 2] * zz * zz
        + 4.0 * (quartic[node, 3] * xx * x * y + quartic[node, 4] * xx * x * z + quartic[node, 5] * x * yy * y)
        + 4.0 * (quartic[node, 6] * yy * y * z + quartic[node, 7] * x * zz * z + quartic[node, 8] * y * zz * z)
        + 6.0 * (quartic[node, 9] * xx * yy + quartic[node, 10] * xx * zz + quartic[node, 11] * yy * zz)
        + 12.0 * (quartic[node, 12] * xx * y * z + quartic[node, 13] * x * yy * z + quartic[node, 14] * x * y * zz)
    )


@wp.func
def packed_moment(m: wp.mat33):
    """The upper triangle of a symmetric 3 x 3 matrix as a :data:`normal_moment_t`."""
    return normal_moment_t(m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2])


@wp.func
def moment_form(moment: normal_moment_t, a: wp.vec3, b: wp.vec3):
    """``a . M . b`` of a packed symmetric second moment."""
    return (
        moment[0] * a[0] * b[0]
        + moment[1] * a[1] * b[1]
        + moment[2] * a[2] * b[2]
        + moment[3] * (a[0] * b[1] + a[1] * b[0])
        + moment[4] * (a[0] * b[2] + a[2] * b[0])
        + moment[5] * (a[1] * b[2] + a[2] * b[1])
    )


@wp.func
def projected_moment(moment: normal_moment_t, v: wp.vec3):
    """``v . M . v`` of a packed second moment: ``sum(a (n . v)^2)`` over the area it sums."""
    return moment_form(moment, v, v)


@wp.func
def sub_triangle_moment(a: wp.vec3, b: wp.vec3, c: wp.vec3, area: float):
    """``integral of x x^T`` over the triangle (a, b, c) of the given area: ``area / 12 (sum p p^T + s s^T)``, s the
    sum of its corners."""
    s = a + b + c
    return (area / 12.0) * (wp.outer(a, a) + wp.outer(b, b) + wp.outer(c, c) + wp.outer(s, s))


@wp.kernel
def compute_elements_kernel(
    points: wp.array(dtype=wp.vec3),
    triangles: wp.array(dtype=wp.int32),
    vertex_triangle_start: wp.array(dtype=wp.int32),
    vertex_triangles: wp.array(dtype=wp.int32),
    vertex_node: wp.array(dtype=wp.int32),
    vertex_orientation: wp.array(dtype=wp.float32),
    node_position: wp.array(dtype=wp.vec3),
    node_normal: wp.array(dtype=wp.vec3),
    node_area: wp.array(dtype=wp.float32),
    node_radius: wp.array(dtype=wp.float32),
    node_dipole: wp.array(dtype=wp.vec3),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=normal_moment_t),
    node_quartic: wp.array2d(dtype=wp.float32),
    node_reach: wp.array(dtype=wp.float32),
    node_centroid_offset: wp.array(dtype=wp.vec3),
    node_spread: wp.array(dtype=normal_moment_t),
):
    vertex = wp.tid()
    normal_sum = wp.vec3(0.0)
    area_sum = float(0.0)
    normal_moment = normal_moment_t()
    normal_quartic = normal_quartic_t()
    here = points[vertex]
    reach = float(0.0)
    moment = wp.vec3(0.0)
    # Second moment of the vertex's share of its triangles about the vertex: each share is two triangles (the
    # vertex, an edge's midpoint, the triangle's centroid), a sixth of the triangle's area each.
    second = wp.mat33(0.0)
    for k in range(vertex_triangle_start[vertex], vertex_triangle_start[vertex + 1]):
        t = vertex_triangles[k]
        p0 = points[triangles[3 * t + 0]]
        p1 = points[triangles[3 * t + 1]]
        p2 = points[triangles[3 * t + 2]]
        # The triangle's two other corners, relative to this vertex.
        qb = p1 - here
        qc = p2 - here
        if triangles[3 * t + 1] == vertex:
            qb = p2 - here
            qc = p0 - here
        elif triangles[3 * t + 2] == vertex:
            qb = p0 - here
            qc = p1 - here
        # |cross| is twice the triangle area, so the cross product itself is the area-weighted normal (x2).
        c = wp.cross(p1 - p0, p2 - p0)
        twice_area = wp.length(c)
        normal_sum += c
        area_sum += twice_area
        if twice_area > 0.0:
            # A third of the triangle's area (|c| / 6) times n n^T, with n = c / |c|.
            s = 1.0 / (6.0 * twice_area)
            normal_moment += normal_moment_t(
                s * c[0] * c[0], s * c[1] * c[1], s * c[2] * c[2], s * c[0] * c[1], s * c[0] * c[2], s * c[1] * c[2]
            )
            # And times the monomials of n of degree 4.
            normal_quartic += quartic_of(c / twice_area, twice_area / 6.0)
        # The vertex's third of a triangle has its centroid 7/36 of the way along both edges from the vertex.
        moment += twice_area * (7.0 / 36.0) * (p0 + p1 + p2 - 3.0 * here)
        centroid = (qb + qc) / 3.0
        sixth = twice_area / 12.0
        second += sub_triangle_moment(wp.vec3(0.0), 0.5 * qb, centroid, sixth)
        second += sub_triangle_moment(wp.vec3(0.0), centroid, 0.5 * qc, sixth)
        reach = wp.max(reach, wp.max(wp.length(p0 - here), wp.max(wp.length(p1 - here), wp.length(p2 - here))))
    node = vertex_node[vertex]
    node_position[node] = points[vertex]
    length = wp.length(normal_sum)
    if length > 0.0:
        node_normal[node] = normal_sum / length
    else:
        # Degenerate neighbourhood (zero area, or normals that cancel): no orientation, so no shadow either way.
        node_normal[node] = wp.vec3(0.0)
    area = area_sum / 6.0
    node_area[node] = area
    node_radius[node] = wp.sqrt(area / wp.pi)
    # How far the element's own triangles reach: a sliver's far corners lie well outside its disk.
    node_reach[node] = reach
    area_spread = normal_moment_t()
    if area_sum > 0.0:
        offset = moment / area_sum
        node_centroid_offset[node] = offset
        # The second moment about the centroid; the groups above sum these about their own (see refit_nodes_kernel).
        area_spread = packed_moment(second - area * wp.outer(offset, offset))
    else:
        node_centroid_offset[node] = wp.vec3(0.0)
    node_spread[node] = area_spread
    # Area-weighted outward normal (a third of each adjacent triangle's), oriented so that closed parts enclose
    # positively; open parts bound nothing and carry none. Summed up the tree it gives winding numbers.
    node_dipole[node] = vertex_orientation[vertex] * normal_sum / 6.0
    # The element's vector area (a third of each adjacent triangle's): shorter than its area where the triangles
    # fold over a crease, so that a box edge's element does not show both faces' area at once (its projected area is
    # the directed part plus a share of the folded rest). The groups above sum it.
    node_flux[node] = normal_sum / 6.0
    node_moment[node] = normal_moment
    for k in range(QUARTIC_ENTRIES):
        node_quartic[node, k] = normal_quartic[k]


def vertex_triangle_table(triangles: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR table of the triangles adjacent to each vertex.

    Args:
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        vertex_count: Number of vertices (unreferenced vertices get empty rows).

    Returns:
        ``(start, triangle_ids)``: int32 arrays of shape [vertex_count + 1] and [3 * triangle_count]; the triangles
        of vertex ``v`` are ``triangle_ids[start[v]:start[v + 1]]``. A triangle that names a vertex twice is listed
        once per corner, which is harmless: degenerate triangles have zero area.
    """
    flat = np.asarray(triangles, dtype=np.int64).reshape(-1)
    tri_ids = np.repeat(np.arange(len(flat) // 3, dtype=np.int64), 3)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=vertex_count)
    start = np.zeros(vertex_count + 1, dtype=np.int32)
    np.cumsum(counts, out=start[1:])
    return start, tri_ids[order].astype(np.int32)


def compute_elements(
    points: wp.array,
    triangles: wp.array,
    vertex_triangle_start: wp.array,
    vertex_triangles: wp.array,
    vertex_node: wp.array,
    vertex_orientation: wp.array,
    node_position: wp.array,
    node_normal: wp.array,
    node_area: wp.array,
    node_radius: wp.array,
    node_dipole: wp.array,
    node_flux: wp.array,
    node_moment: wp.array,
    node_quartic: wp.array,
    node_reach: wp.array,
    node_centroid_offset: wp.array,
    node_spread: wp.array,
    *,
    device: str = "cpu",
    record_cmd: bool = False,
):
    """Write every vertex's disk element into its leaf node of the hierarchy arrays.

    Args:
        points: World-space vertex positions, vec3, shape [vertex_count].
        triangles: Flattened triangle vertex indices, int32, shape [3 * triangle_count].
        vertex_triangle_start: CSR row starts from :func:`vertex_triangle_table`, shape [vertex_count + 1].
        vertex_triangles: CSR triangle ids, shape [3 * triangle_count].
        vertex_node: Leaf node index of each vertex, int32, shape [vertex_count].
        vertex_orientation: +1 on closed outward parts, -1 on closed inward parts, 0 on open parts, float32,
            shape [vertex_count].
        node_position: Output node positions (world units), vec3, shape [node_count].
        node_normal: Output unit normals (zero for a degenerate element), vec3, shape [node_count].
        node_area: Output disk areas (world units squared), float32, shape [node_count].
        node_radius: Output bounding radii, sqrt(area / pi) for a leaf, float32, shape [node_count].
        node_dipole: Output oriented area vector (orientation x area x normal) of closed parts, vec3,
            shape [node_count].
        node_flux: Output vector area (a third of each adjacent triangle's area times its normal; shorter than the
            area where the triangles fold over a crease), vec3, shape [node_count].
        node_moment: Output second moment of the normals, ``sum(a n n^T)`` over the vertex's thirds of its
            triangles (world units squared), :data:`normal_moment_t`, shape [node_count].
        node_quartic: Output fourth moment of the normals over the same area (:data:`QUARTIC_ENTRIES`; world units
            squared), float32, shape [node_count, 15]; inner rows are left as they are.
        node_reach: Output distance from each element to the farthest corner of its triangles (world units),
            float32, shape [node_count].
        node_centroid_offset: Output offset from each vertex to the centroid of its element's area (its third of
            every adjacent triangle; world units), vec3, shape [node_count]; inner entries are left as they are.
        node_spread: Output second moment of the element's area about its centroid, ``integral (x - c) (x - c)^T
            dA`` (world units to the fourth), :data:`normal_moment_t`, shape [node_count]; inner entries are left as
            they are.
        device: Warp device.
        record_cmd: Pack the launch without running it and return it (a ``wp.Launch``, run with its ``launch()``):
            every later call of it reads the same arrays, whatever they then hold.

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    return wp.launch(
        compute_elements_kernel,
        dim=points.shape[0],
        inputs=[points, triangles, vertex_triangle_start, vertex_triangles, vertex_node, vertex_orientation],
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
            node_centroid_offset,
            node_spread,
        ],
        device=device,
        record_cmd=record_cmd,
    )

"""The disk method: shadow terms against closed forms, elements, and the hierarchy against a brute-force sum."""

import itertools
import math

import numpy as np
import pytest
import warp as wp

from warp_ao import microbuffer_cells
from warp_ao.hierarchy import burial_flags
from warp_ao.kernels import burial as burial_kernels
from warp_ao.kernels import elements as elements_kernels
from warp_ao.kernels import form_factors as form_factor_kernels
from warp_ao.kernels import microbuffer as microbuffer_kernels
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.scene import InputError, triangulate
from warp_ao.scenes.failures import open_tube
from warp_ao.topology import open_vertex_mask, weld_vertices


@wp.kernel
def shadow_term_probe_kernel(
    shadow: wp.int32,
    r2: wp.array(dtype=float),
    area: wp.array(dtype=float),
    out: wp.array(dtype=float),
):
    i = wp.tid()
    out[i] = form_factor_kernels.shadow_term(shadow, r2[i], 1.0, 1.0, area[i])


COAXIAL = [(0.1, 1.0), (0.5, 1.0), (1.0, 1.0), (2.0, 0.5), (3.0, 0.1), (0.01, 10.0)]


@wp.kernel
def triangle_form_factor_probe_kernel(corners: wp.array(dtype=wp.vec3), normal: wp.vec3, out: wp.array(dtype=float)):
    t = wp.tid()
    out[t] = form_factor_kernels.clipped_triangle_form_factor(
        normal, corners[3 * t], corners[3 * t + 1], corners[3 * t + 2]
    )


@wp.kernel
def arc_bounds_probe_kernel(start: wp.array(dtype=wp.vec3), end: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec4)):
    t = wp.tid()
    out[t] = microbuffer_kernels.arc_bounds(
        start[t], end[t], wp.vec3(1.0, 0.0, 0.0), wp.vec3(0.0, 1.0, 0.0), wp.vec4(1.0e9, -1.0e9, 1.0e9, -1.0e9)
    )


def test_arc_bounds_hold_the_arc_tightly():
    """The near field's cell range: the x and y range of a great-circle arc (the shorter way from u0 to u1) against
    4,001 points along it, for 500 random arcs of the upper hemisphere and a few degenerate ones."""
    rng = np.random.default_rng(5)
    u = rng.normal(size=(1000, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u0, u1 = u[:500], u[500:]
    # A point arc, a horizon arc through a peak of x, and an arc a hair long.
    u0 = np.vstack([u0, [0.6, 0.0, 0.8], [0.6, -0.8, 0.0], [0.0, 0.0, 1.0]])
    u1 = np.vstack([u1, [0.6, 0.0, 0.8], [0.6, 0.8, 0.0], [1.0e-4, 0.0, 1.0]])
    u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
    out = wp.zeros(len(u0), dtype=wp.vec4)
    wp.launch(
        arc_bounds_probe_kernel,
        dim=len(u0),
        inputs=[wp.array(u0.astype(np.float32), dtype=wp.vec3), wp.array(u1.astype(np.float32), dtype=wp.vec3)],
        outputs=[out],
    )
    got = out.numpy()
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", u0, u1), -1.0, 1.0))
    f = np.linspace(0.0, 1.0, 4001)[None, :, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        sine = np.sin(angle)[:, None, None]
        w = np.where(
            sine > 1e-12,
            (np.sin((1.0 - f) * angle[:, None, None]) * u0[:, None] + np.sin(f * angle[:, None, None]) * u1[:, None])
            / np.where(sine > 1e-12, sine, 1.0),
            u0[:, None] + 0.0 * f,
        )
    expected = np.stack([w[..., 0].min(1), w[..., 0].max(1), w[..., 1].min(1), w[..., 1].max(1)], axis=1)
    np.testing.assert_allclose(got, expected, atol=2e-6, err_msg="the arc's x and y range")
    assert got[-2, 1] == pytest.approx(1.0, abs=1e-6), "a horizon arc through +x peaks at x = 1 between its ends"


def triangle_form_factors(corners, normal=(0.0, 0.0, 1.0)):
    corners = wp.array(np.asarray(corners, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3)
    out = wp.zeros(corners.shape[0] // 3, dtype=float)
    wp.launch(triangle_form_factor_probe_kernel, dim=out.shape[0], inputs=[corners, wp.vec3(normal)], outputs=[out])
    return out.numpy()


@pytest.mark.parametrize(("radius", "height"), COAXIAL[:5])
def test_triangle_form_factor_of_a_coaxial_disk(radius, height):
    """The exact triangle form factors of a 512-gon fan sum to the disk's R^2 / (R^2 + h^2) (polygon-corrected)."""
    segments = 512
    angle = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    rim = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.full_like(angle, height)], axis=1)
    centre = np.array([0.0, 0.0, height])
    corners = np.stack([np.broadcast_to(centre, (segments, 3)), rim[:-1], rim[1:]], axis=1)
    got = triangle_form_factors(corners).sum()
    polygon_area = 0.5 * segments * radius**2 * np.sin(2 * np.pi / segments)
    r2 = polygon_area / np.pi
    np.testing.assert_allclose(got, r2 / (r2 + height**2), rtol=2e-4, err_msg=f"R={radius}, h={height}")


@pytest.mark.parametrize(("distance", "height"), [(1.0, 1.0), (0.5, 2.0), (2.0, 0.5)])
def test_triangle_form_factor_clips_to_the_horizon(distance, height):
    """A wall perpendicular to the receiver's plane: F = (1 - d / sqrt(d^2 + H^2)) / 2 for a wide wall of height H,
    whether or not the wall also reaches below the horizon (the part below must be clipped away)."""
    width = 2000.0
    above = [[distance, -width, 0.0], [distance, width, 0.0], [distance, width, height], [distance, -width, height]]
    through = [
        [distance, -width, -height],
        [distance, width, -height],
        [distance, width, height],
        [distance, -width, height],
    ]
    expected = 0.5 * (1.0 - distance / math.hypot(distance, height))
    for quad in (above, through):
        q = np.asarray(quad)
        got = triangle_form_factors([q[[0, 1, 2]], q[[0, 2, 3]]]).sum()
        np.testing.assert_allclose(got, expected, rtol=2e-3, err_msg=f"d={distance}, H={height}")


def _probe(shadow, radius, height):
    r2 = wp.array(np.square(height), dtype=float)
    area = wp.array(np.pi * np.square(radius), dtype=float)
    out = wp.zeros(len(radius), dtype=float)
    wp.launch(shadow_term_probe_kernel, dim=len(radius), inputs=[int(shadow), r2, area], outputs=[out], device="cpu")
    return out.numpy()


@pytest.mark.parametrize(("radius", "height"), COAXIAL)
def test_form_factor_matches_coaxial_disk(radius, height):
    """The cosine form factor of a facing coaxial disk is R^2 / (R^2 + h^2)."""
    got = _probe(form_factor_kernels.SHADOW_FORM_FACTOR, np.array([radius]), np.array([height]))[0]
    expected = radius**2 / (radius**2 + height**2)
    np.testing.assert_allclose(got, expected, rtol=1e-5, err_msg=f"R={radius}, h={height}")


@pytest.mark.parametrize(("radius", "height"), COAXIAL)
def test_listing_14_1_is_solid_angle_fraction(radius, height):
    """Listing 14-1's first factor on axis is 1 - cos(alpha), the disk's solid angle over 2 pi."""
    got = _probe(form_factor_kernels.SHADOW_LISTING_14_1, np.array([radius]), np.array([height]))[0]
    expected = 1.0 - height / math.hypot(radius, height)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-7, err_msg=f"R={radius}, h={height}")


def grid(n, size=2.0, height=0.0):
    """An open quad grid in the XZ plane with normal +Y: points, counts, indices."""
    xs = np.linspace(-size / 2, size / 2, n)
    x, z = np.meshgrid(xs, xs, indexing="ij")
    points = np.stack([x.ravel(), np.full(n * n, height), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], axis=-1).reshape(-1, 4)
    return points.astype(np.float32), np.full(len(quads), 4, np.int32), quads.reshape(-1).astype(np.int32)


def sphere(radius=0.5, center=(0.0, 0.0, 0.0), segments=24, rings=12):
    """A closed UV sphere with outward, right-handed triangles: points, triangles."""
    import trimesh

    mesh = trimesh.creation.uv_sphere(radius=radius, count=[rings, segments])
    mesh.merge_vertices()
    return (np.asarray(mesh.vertices) + center).astype(np.float32), np.asarray(mesh.faces, dtype=np.int32)


def sphere_over_plane():
    sp, st = sphere(0.5, (0.0, 0.6, 0.0))
    gp, gc, gi = grid(24, size=3.0)
    gt = triangulate(gc, gi)
    points = np.concatenate([sp, gp])
    triangles = np.concatenate([st, gt + len(sp)])
    return points, triangles, np.array([0, len(sp), len(points)])


def test_elements_area_and_normal():
    """Element areas sum to the surface area; a flat grid's normals are its face normal."""
    points, counts, indices = grid(9, size=2.0)
    tris = triangulate(counts, indices)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    _, normal, area = disk.elements()
    np.testing.assert_allclose(area.sum(), 4.0, rtol=1e-5, err_msg="element areas must sum to the grid area")
    np.testing.assert_allclose(normal, np.tile([0.0, 1.0, 0.0], (len(points), 1)), atol=1e-6)
    # A corner vertex touches 1 or 2 triangles of one quad (area 1/16): a third of those.
    corner_area = area[0]
    assert corner_area in (pytest.approx(1 / 16 / 2 / 3, rel=1e-5), pytest.approx(1 / 16 / 3, rel=1e-5))


def test_element_disks_sit_at_area_centroids():
    """Each element's disk sits at the centroid of its vertex's share of the adjacent triangles (for each triangle
    the quadrilateral from the vertex through both edge midpoints and the triangle's centroid), and each group at the
    area-weighted mean of its elements' centroids; receivers stay at the vertices."""
    rng = np.random.default_rng(11)
    points, counts, indices = grid(6, size=2.0)
    points = points + rng.normal(scale=0.05, size=points.shape)
    tris = triangulate(counts, indices)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    p = points.astype(np.float64)
    moment = np.zeros_like(p)
    area = np.zeros(len(p))
    for tri in tris:
        for k in range(3):
            a, b, c = p[tri[k]], p[tri[(k + 1) % 3]], p[tri[(k + 2) % 3]]
            mid_ab, mid_ac, centre = (a + b) / 2, (a + c) / 2, (a + b + c) / 3
            for q0, q1, q2 in ((a, mid_ab, centre), (a, centre, mid_ac)):
                part = np.linalg.norm(np.cross(q1 - q0, q2 - q0)) / 2
                moment[tri[k]] += part * (q0 + q1 + q2) / 3
                area[tri[k]] += part
    centroid = moment / area[:, None]
    h = disk.hierarchy
    offset = disk.node_centroid_offset.numpy()[h.vertex_node]
    np.testing.assert_allclose(p + offset, centroid, atol=1e-5, err_msg="element disk != centroid of its area")
    np.testing.assert_allclose(disk.node_position.numpy()[h.vertex_node], p, atol=1e-6, err_msg="leaves are vertices")
    # The root holds every element: it sits at their area-weighted centroid.
    np.testing.assert_allclose(
        disk.node_position.numpy()[0], (centroid * area[:, None]).sum(axis=0) / area.sum(), atol=1e-5
    )
    assert np.abs(offset).max() > 0.05, "boundary elements' centroids lie well inside the sheet"


def _polygon_moments(polygon):
    """Area, first and second moments of a simple 2-D polygon (Green's theorem), shape [k, 2] in order."""
    x, y = polygon[:, 0], polygon[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    first = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / 6
    xx = ((x * x + x * xn + xn * xn) * cross).sum() / 12
    yy = ((y * y + y * yn + yn * yn) * cross).sum() / 12
    xy = ((x * yn + 2 * x * y + 2 * xn * yn + xn * y) * cross).sum() / 24
    return area, first, np.array([[xx, xy], [xy, yy]])


def test_element_spreads_are_their_shares_second_moments():
    """Each element's spread is the second moment of its vertex's share of the adjacent triangles about its centroid
    (its far footprint is the ellipse with those moments: semi-axes twice the square roots of the covariance's
    eigenvalues, as a uniform ellipse with semi-axes a, b has moments a^2 / 4, b^2 / 4): checked against
    Green's-theorem moments of the quadrilaterals (vertex, edge midpoint, centroid, edge midpoint) of a jittered,
    stretched grid, axes and all."""
    rng = np.random.default_rng(5)
    points, counts, indices = grid(7, size=2.0)
    points = points * np.array([2.0, 1.0, 1.0], np.float32)
    points[:, [0, 2]] += rng.normal(scale=0.06, size=(len(points), 2)).astype(np.float32)
    tris = triangulate(counts, indices)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    node = disk.hierarchy.vertex_node
    # The grid lies in the XZ plane: the packed (xx, yy, zz, xy, xz, yz) moment's x and z entries.
    packed = disk.node_spread.numpy()[node].astype(np.float64)
    spread = np.stack([np.stack([packed[:, 0], packed[:, 4]], -1), np.stack([packed[:, 4], packed[:, 2]], -1)], -2)
    elements_area = disk.node_area.numpy()[node].astype(np.float64)
    p = points[:, [0, 2]].astype(np.float64)  # the grid's plane (normal +Y)
    area = np.zeros(len(p))
    first = np.zeros((len(p), 2))
    second = np.zeros((len(p), 2, 2))
    for tri in tris:
        for k in range(3):
            a, b, c = p[tri[k]], p[tri[(k + 1) % 3]], p[tri[(k + 2) % 3]]
            quad = np.array([a, (a + b) / 2, (a + b + c) / 3, (a + c) / 2])
            if _polygon_moments(quad)[0] < 0:
                quad = quad[::-1]
            qa, qf, qs = _polygon_moments(quad)
            area[tri[k]] += qa
            first[tri[k]] += qf
            second[tri[k]] += qs
    mean = first / area[:, None]
    covariance = second / area[:, None, None] - np.einsum("vi,vj->vij", mean, mean)
    np.testing.assert_allclose(elements_area, area, rtol=1e-5)
    np.testing.assert_allclose(spread, second - area[:, None, None] * np.einsum("vi,vj->vij", mean, mean), atol=2e-7)
    np.testing.assert_allclose(np.abs(packed[:, [1, 3, 5]]), 0.0, atol=1e-9, err_msg="nothing out of the plane")
    # The ellipse of those moments: its semi-axes and its major axis, against the quads' own.
    values, vectors = np.linalg.eigh(covariance)
    own_values, own_vectors = np.linalg.eigh(spread / elements_area[:, None, None])
    np.testing.assert_allclose(2 * np.sqrt(own_values), 2 * np.sqrt(values), rtol=2e-3, atol=1e-6)
    # Directions where the two axes differ clearly (on a stretched grid: every vertex).
    distinct = values[:, 1] > 1.2 * values[:, 0]
    assert distinct.mean() > 0.9
    along = np.abs(np.einsum("vi,vi->v", own_vectors[:, :, 1], vectors[:, :, 1]))
    np.testing.assert_allclose(along[distinct], 1.0, atol=1e-3, err_msg="major axis along the larger moment")
    interior = np.ones((7, 7), bool)
    interior[[0, -1], :] = interior[:, [0, -1]] = False
    interior = interior.ravel()
    major = own_vectors[:, :, 1]
    assert np.all(np.abs(major[interior, 0]) > np.abs(major[interior, 1])), "stretched along x: so are its elements"


def _receiver_facing(occluder):
    """A receiver on a small floor patch (vertex 4, normal +Y) with an occluder's ``(points, triangles)`` added."""
    patch = np.array([[-0.01, 0, -0.01], [0.01, 0, -0.01], [0.01, 0, 0.01], [-0.01, 0, 0.01], [0, 0, 0]], np.float32)
    patch_faces = np.array([[0, 4, 1], [1, 4, 2], [2, 4, 3], [3, 4, 0]])
    points, faces = occluder
    return np.vstack([patch, points]), np.vstack([patch_faces, np.asarray(faces) + len(patch)])


def _wall_of_long_cells():
    """An open wall at x = 0.5, 4 wide and 2 high, of 16 x 16 cells twice as wide as high: points, triangles."""
    xs, ys = np.linspace(-2.0, 2.0, 17), np.linspace(0.0, 2.0, 17)
    wall = np.array([[0.5, y, x] for y in ys for x in xs], np.float32)
    faces = []
    for j in range(16):
        for i in range(16):
            a = j * 17 + i
            faces += [[a, a + 17, a + 1], [a + 1, a + 17, a + 18]]
    return wall, np.array(faces)


def test_far_footprints_of_long_elements_tile():
    """A receiver on a floor facing an open wall of 2:1 cells 5 disk radii away, every element a far footprint:
    drawn in their own shape the footprints tile the wall as the triangles do (round ones overlap along the short
    side and leave holes along the long one: 0.333 occluded against 0.364 exact, measured before the change)."""
    points, tris = _receiver_facing(_wall_of_long_cells())
    occluded = {}
    for label, near_field in (("far", 1.0), ("exact", 1000.0)):
        settings = DiskSettings(refine=math.inf, near_field=near_field)
        accessibility, _ = DiskOcclusion(tris, points, receivers=[4], settings=settings, workers=1).compute(points)
        occluded[label] = 1.0 - accessibility[0]
    np.testing.assert_allclose(occluded["exact"], 0.364, atol=0.003, err_msg="the exact buffer's view of the wall")
    np.testing.assert_allclose(occluded["far"], occluded["exact"], atol=0.015, err_msg="far footprints leave holes")


def test_element_vector_area_folds_at_creases():
    """An element's vector area is a third of each adjacent triangle's area times its normal: the area itself on a
    flat sheet, and shorter over a box's edges and corners (where the old disk showed both faces at once)."""
    from warp_ao.scenes.primitives import box

    bp, bc, bi = box(2.0, subdivisions=4)
    tris = triangulate(bc, bi)
    disk = DiskOcclusion(tris, bp, workers=1)
    disk.update(bp)
    p = bp.astype(np.float64)
    cross = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    expected = np.zeros_like(p)
    for k in range(3):
        np.add.at(expected, tris[:, k], cross / 6.0)
    h = disk.hierarchy
    flux = disk.node_flux.numpy()[h.vertex_node]
    area = disk.node_area.numpy()[h.vertex_node]
    np.testing.assert_allclose(flux, expected, atol=1e-6)
    ratio = np.linalg.norm(flux, axis=1) / area
    np.testing.assert_allclose(ratio.max(), 1.0, atol=1e-6, err_msg="face interiors are flat")
    assert ratio.min() < 0.75, "a cube corner's three faces fold: |vector area| / area = 1 / sqrt(3) or so"


def tube(radius=0.5, length=2.0, segments=64, rows=8):
    """An open cylinder about the z axis with outward triangles (the failure scenes' open tube): points, triangles."""
    points, counts, indices = open_tube(
        (0.0, 0.0, -length / 2), (0.0, 0.0, length / 2), radius, segments=segments, rings=rows
    )
    return points, triangulate(counts, indices)


def _triangle_normals(points, tris):
    """Per triangle: area and unit normal (float64)."""
    p = points.astype(np.float64)
    cross = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    length = np.linalg.norm(cross, axis=1)
    return length / 2.0, cross / length[:, None]


def _per_node_sums(disk, per_vertex):
    """Brute force: for every node, the sum of ``per_vertex`` over the vertices of the elements below it."""
    h = disk.hierarchy
    rows = []
    for node in range(h.node_count):
        inside = h.node_vertex[node : h.node_skip[node]]
        rows.append(per_vertex[inside[inside >= 0]].sum(axis=0))
    return np.stack(rows)


def test_group_normal_moments_sum_their_triangles():
    """Every node's second moment of normals is sum(a n n^T) over its elements' thirds of their triangles (brute
    force); a sphere's root holds a third of the area on each axis and nothing off it."""
    points, tris = sphere(0.5, segments=48, rings=24)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    area, normal = _triangle_normals(points, tris)
    per_vertex = np.zeros((len(points), 3, 3))
    for k in range(3):
        np.add.at(per_vertex, tris[:, k], (area / 3.0)[:, None, None] * normal[:, :, None] * normal[:, None, :])
    m = _per_node_sums(disk, per_vertex)
    expected = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]], axis=1)  # packed
    moment = disk.node_moment.numpy()
    np.testing.assert_allclose(moment, expected, atol=2e-6)
    total = area.sum()
    np.testing.assert_allclose(moment[0][:3], total / 3.0, rtol=0.01, err_msg="a sphere's normals spread evenly")
    np.testing.assert_allclose(moment[0][3:], 0.0, atol=1e-4 * total)


QUARTIC_POWERS = [
    # (p, q, r) of the entries nx^p ny^q nz^r of ``normal_quartic_t``, in its order
    (4, 0, 0), (0, 4, 0), (0, 0, 4), (3, 1, 0), (3, 0, 1), (1, 3, 0), (0, 3, 1), (1, 0, 3), (0, 1, 3),
    (2, 2, 0), (2, 0, 2), (0, 2, 2), (2, 1, 1), (1, 2, 1), (1, 1, 2),
]  # fmt: skip


def test_group_fourth_moments_sum_their_triangles():
    """Every node's fourth moment of normals is sum(a nx^p ny^q nz^r) over its elements' thirds of their triangles
    (brute force, float64); a sphere's root holds the isotropic moments (a fifth of the area in nx^4, a fifteenth in
    nx^2 ny^2) and nothing odd."""
    points, tris = sphere(0.5, segments=48, rings=24)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    area, normal = _triangle_normals(points, tris)
    monomials = np.stack([normal[:, 0] ** p * normal[:, 1] ** q * normal[:, 2] ** r for p, q, r in QUARTIC_POWERS], 1)
    per_vertex = np.zeros((len(points), len(QUARTIC_POWERS)))
    for k in range(3):
        np.add.at(per_vertex, tris[:, k], (area / 3.0)[:, None] * monomials)
    moment = disk.node_quartic.numpy()
    np.testing.assert_allclose(moment, _per_node_sums(disk, per_vertex), atol=2e-6)
    total = area.sum()
    np.testing.assert_allclose(moment[0][:3], total / 5.0, rtol=0.01, err_msg="a sphere's normals spread evenly")
    np.testing.assert_allclose(moment[0][9:12], total / 15.0, rtol=0.01)
    np.testing.assert_allclose(moment[0][3:9], 0.0, atol=1e-4 * total)
    np.testing.assert_allclose(moment[0][12:], 0.0, atol=1e-4 * total)


def _share_moments(points, tris):
    """Area, first and second moments about the origin of each vertex's share of its triangles (the quadrilateral
    vertex, edge midpoint, centroid, edge midpoint: two triangles of a sixth of the area each), float64."""
    p = points.astype(np.float64)
    area = np.zeros(len(p))
    first = np.zeros((len(p), 3))
    second = np.zeros((len(p), 3, 3))
    for tri in tris:
        corners = p[tri]
        centroid = corners.mean(axis=0)
        for k in range(3):
            a, b, c = corners[k], corners[(k + 1) % 3], corners[(k + 2) % 3]
            for piece in ((a, (a + b) / 2, centroid), (a, centroid, (a + c) / 2)):
                piece_area = np.linalg.norm(np.cross(piece[1] - piece[0], piece[2] - piece[0])) / 2
                total = piece[0] + piece[1] + piece[2]
                area[tri[k]] += piece_area
                first[tri[k]] += piece_area * total / 3
                second[tri[k]] += piece_area / 12 * (sum(np.outer(q, q) for q in piece) + np.outer(total, total))
    return area, first, second


def test_group_spreads_are_their_areas_second_moments():
    """Every node's spread is the second moment of its elements' area about its centroid (what its far footprint's
    ellipse is drawn from): exact moments of the vertices' shares of a sphere off the origin, summed per node (brute
    force, float64), against the refit's parallel-axis sums in float32."""
    points, tris = sphere(0.5, center=(1.0, 2.0, -3.0), segments=24, rings=12)
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    area, first, second = _share_moments(points, tris)
    h = disk.hierarchy
    spread = disk.node_spread.numpy()
    position = disk.node_position.numpy()
    for node in range(h.node_count):
        inside = h.node_vertex[node : h.node_skip[node]]
        inside = inside[inside >= 0]
        a = area[inside].sum()
        centre = first[inside].sum(axis=0) / a
        m = second[inside].sum(axis=0) - a * np.outer(centre, centre)
        expected = [m[0, 0], m[1, 1], m[2, 2], m[0, 1], m[0, 2], m[1, 2]]  # packed as (xx, yy, zz, xy, xz, yz)
        scale = np.abs(m).max()
        np.testing.assert_allclose(spread[node], expected, atol=2e-3 * scale + 1e-12, err_msg=f"node {node}")
        if h.node_skip[node] != node + 1:
            np.testing.assert_allclose(position[node], centre, atol=1e-5, err_msg="a group sits at its centroid")
    # A sphere's area spreads evenly: r^2 / 3 on each axis, nothing off it.
    total = area.sum()
    np.testing.assert_allclose(spread[0][:3], total * 0.25 / 3, rtol=0.02)
    np.testing.assert_allclose(spread[0][3:], 0.0, atol=1e-3 * total * 0.25)


def test_far_footprints_of_long_groups_tile():
    """A receiver on a floor facing an open wall of 2:1 cells half a unit away, opened only within 2 bounding radii
    (every group beyond a far footprint): groups drawn in their own shape read 0.342 occluded against 0.364 exact
    (round ones read 0.322, measured before the change)."""
    points, tris = _receiver_facing(_wall_of_long_cells())
    occluded = {}
    for label, settings in (
        ("groups", DiskSettings(refine=2.0, near_field=1.0, max_solid_angle=math.inf)),
        ("exact", DiskSettings(refine=math.inf, near_field=1000.0)),
    ):
        accessibility, _ = DiskOcclusion(tris, points, receivers=[4], settings=settings, workers=1).compute(points)
        occluded[label] = 1.0 - accessibility[0]
    np.testing.assert_allclose(occluded["exact"], 0.364, atol=0.003, err_msg="the exact buffer's view of the wall")
    np.testing.assert_allclose(occluded["groups"], occluded["exact"], atol=0.03, err_msg="group footprints' gaps")


@wp.kernel
def projected_area_probe_kernel(
    node_area: wp.array(dtype=wp.float32),
    node_flux: wp.array(dtype=wp.vec3),
    node_moment: wp.array(dtype=elements_kernels.normal_moment_t),
    node_quartic: wp.array2d(dtype=float),
    node: int,
    leaf: bool,
    side: wp.int32,
    directions: wp.array(dtype=wp.vec3),
    share: float,
    out: wp.array(dtype=float),
):
    i = wp.tid()
    # ``share`` is the element's share (a group has none).
    out[i] = microbuffer_kernels.node_projected_area(
        node_area, node_flux, node_moment, node_quartic, node, leaf, side, directions[i], share
    )


def _projected_area(points, tris, directions, side, share=0.0, *, vertex=None):
    """A node's projected area along each direction: the root (a group of every element), or ``vertex``'s element."""
    disk = DiskOcclusion(tris, points, workers=1)
    disk.update(points)
    node = 0 if vertex is None else int(disk.hierarchy.vertex_node[vertex])
    share = float(share)
    directions = wp.array(np.asarray(directions, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3)
    out = wp.zeros(directions.shape[0], dtype=float)
    wp.launch(
        projected_area_probe_kernel,
        dim=out.shape[0],
        inputs=[
            disk.node_area,
            disk.node_flux,
            disk.node_moment,
            disk.node_quartic,
            node,
            vertex is not None,
            side,
            directions,
            share,
        ],
        outputs=[out],
    )
    return out.numpy()


# The sides a node shows (SIDE_* of the kernels).
BACK, FRONT, BOTH = (
    int(elements_kernels.SIDE_BACK),
    int(elements_kernels.SIDE_FRONT),
    int(elements_kernels.SIDE_BOTH),
)


def _exact_projected_area(points, tris, directions, side):
    """sum(a max(n.v, 0)) (back), sum(a max(-n.v, 0)) (front) or sum(a |n.v|) (both) over the triangles."""
    area, normal = _triangle_normals(points, tris)
    cos = normal @ np.asarray(directions, dtype=np.float64).T
    shown = {BACK: np.maximum(cos, 0.0), FRONT: np.maximum(-cos, 0.0), BOTH: np.abs(cos)}[side]
    return (area[:, None] * shown).sum(axis=0)


PROJECTED_AREA_CASES = [
    # shape, direction, side, closed form of the ideal shape, rtol against the mesh's exact sum
    ("flat", (0.0, 1.0, 0.0), BOTH, 4.0, 1e-5),  # a 2 x 2 sheet seen face on
    ("flat", (0.6, 0.8, 0.0), BOTH, 3.2, 1e-5),  # flat: the bounds meet at |flux . v|
    ("flat", (0.6, 0.8, 0.0), BACK, 3.2, 1e-5),
    ("flat", (0.6, -0.8, 0.0), BACK, 0.0, 1e-5),
    ("sphere", (0.0, 0.0, 1.0), BOTH, 2.0 * math.pi * 0.25, 0.005),  # both sides: twice the silhouette
    ("sphere", (0.8, 0.0, 0.6), BACK, math.pi * 0.25, 0.005),
    ("sphere", (0.0, 1.0, 0.0), FRONT, math.pi * 0.25, 0.005),
    ("tube", (1.0, 0.0, 0.0), BOTH, 4.0 * 0.5 * 2.0, 0.03),  # an open tube from the side: 2 x 2 r L
    ("tube", (0.0, 0.0, 1.0), BOTH, 0.0, 1e-5),  # along its axis it shows nothing
    ("box", (1.0, 0.0, 0.0), BACK, 1.0, 0.2),  # a unit cube: a face along an axis (the expansion's worst)
    ("box", (1.0, 1.0, 1.0), BACK, math.sqrt(3.0), 0.02),  # three faces along a diagonal
]


def _unit_box():
    from warp_ao.scenes.primitives import box

    points, counts, indices = box((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), subdivisions=(2, 2, 2))
    return points, triangulate(counts, indices)


@pytest.mark.parametrize(("shape", "direction", "side", "closed_form", "rtol"), PROJECTED_AREA_CASES)
def test_group_projected_area_against_closed_forms(shape, direction, side, closed_form, rtol):
    """A group's projected area from its area, vector area and fourth moment of normals (the Legendre expansion of
    |n . v| to fourth order, clamped between |flux . v| and the Cauchy-Schwarz bound): exact for flat patches and
    along a tube's axis, within 0.5% for a sphere (its mesh), 3% for a tube from the side, 2% for a box along its
    diagonal and 20% along an axis (the fixed share of the bound before drew closed groups 24% small on average)."""
    if shape == "flat":
        points, counts, indices = grid(9, size=2.0)
        tris = triangulate(counts, indices)
    elif shape == "sphere":
        points, tris = sphere(0.5, segments=48, rings=24)
    elif shape == "box":
        points, tris = _unit_box()
    else:
        points, tris = tube()
    direction = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    got = _projected_area(points, tris, [direction], side)[0]
    exact = _exact_projected_area(points, tris, [direction], side)[0]
    np.testing.assert_allclose(exact, closed_form, rtol=0.01, atol=1e-6, err_msg="the mesh is close to its shape")
    np.testing.assert_allclose(got, exact, rtol=rtol, atol=1e-5, err_msg=f"{shape} along {direction}")


@pytest.mark.parametrize("shape", ["sphere", "box", "tube", "lumpy"])
def test_group_projected_area_is_unbiased_and_bounded(shape):
    """Over 256 seeded directions a group's two-sided projected area lies between |flux . v| and the Cauchy-Schwarz
    bound and its mean is within 1% of the exact sum(a |n . v|) (Cauchy: a closed surface shows half its area on
    average), for a sphere, a box, an open tube and a lumpy closed surface."""
    rng = np.random.default_rng(5)
    if shape == "box":
        points, tris = _unit_box()
    elif shape == "tube":
        points, tris = tube()
    else:
        points, tris = sphere(0.5, segments=32, rings=16)
        if shape == "lumpy":
            points = (points * (1.0 + 0.3 * rng.random((len(points), 1)))).astype(np.float32)
    directions = rng.normal(size=(256, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    exact = _exact_projected_area(points, tris, directions, BOTH)
    got = _projected_area(points, tris, directions, BOTH)
    area, normal = _triangle_normals(points, tris)
    cos = normal @ directions.T
    low = np.abs((area[:, None] * cos).sum(axis=0))
    high = np.sqrt(area.sum() * (area[:, None] * cos**2).sum(axis=0))
    assert np.all(low * (1 - 1e-4) - 1e-6 <= got) and np.all(got <= high * (1 + 1e-4) + 1e-6)
    np.testing.assert_allclose(got.mean(), exact.mean(), rtol=0.01)
    assert np.sqrt(np.mean((got / exact - 1.0) ** 2)) < 0.12, "close in every direction, not only on average"


CREASE_DIRECTIONS = [
    # along the crease, across it between the faces, into one face, skew
    (1.0, 0.0, 0.0),
    (0.0, math.sqrt(0.5), math.sqrt(0.5)),
    (0.0, math.sqrt(0.5), -math.sqrt(0.5)),
    (0.0, 1.0, 0.0),
    (0.48, 0.6, 0.64),
]


@pytest.mark.parametrize("side", [BACK, FRONT, BOTH])
@pytest.mark.parametrize("leaf_share", [0.0, 0.5, 1.0])
def test_leaf_projected_area_follows_its_crease(side, leaf_share):
    """An element folded over a right-angle crease: its two sides show |flux . v| plus ``leaf_share`` of the gap to
    sqrt(area v.M.v), from its own triangle thirds in float64 (0 seen along the crease, where the old isotropic
    quarter of the folded area showed the same from every direction)."""
    # Vertex 0 on the crease (the x axis) between a face in the plane z = 0 and one in the plane y = 0.
    points = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 0, 1], [-1, 0, 0]], dtype=np.float32)
    tris = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 4], [0, 4, 3]], dtype=np.int32)
    directions = np.asarray(CREASE_DIRECTIONS)
    got = _projected_area(points, tris, directions, side, float(leaf_share), vertex=0)
    p = points.astype(np.float64)
    cross = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    third = np.linalg.norm(cross, axis=1) / 6.0  # vertex 0's share of each triangle
    normal = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    cos = normal @ directions.T  # [triangles, directions]
    flux_v = (third[:, None] * cos).sum(axis=0)
    bound = np.sqrt(third.sum() * (third[:, None] * cos**2).sum(axis=0))
    both = np.abs(flux_v) + leaf_share * np.maximum(bound - np.abs(flux_v), 0.0)
    expected = {BACK: 0.5 * (both + flux_v), FRONT: 0.5 * (both - flux_v), BOTH: both}[side]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    assert got[0] == pytest.approx(0.0, abs=1e-7), "seen along its crease a fold shows nothing"


def test_near_radii_hold_every_near_element():
    """A group's near radius is at least the distance to each element below it plus that element's near field
    (disk radii, or 1.5 reaches): a receiver in an element's near field is within it, so the walk opens every group
    above the element and reaches it (the triangles the element draws for its corners depend on that)."""
    from warp_ao.kernels.tuning import NEAR_REACH

    points, triangles, start = small_scene()
    settings = DiskSettings(near_field=4.0, near_field_other=7.0)
    disk = DiskOcclusion(triangles, points, start, settings=settings, workers=1)
    disk.update(points)
    h = disk.hierarchy
    position = disk.node_position.numpy().astype(np.float64)
    radius = disk.node_radius.numpy()
    reach = disk.node_reach.numpy()
    near = disk.node_near.numpy()
    leaves = np.nonzero(h.node_vertex >= 0)[0]
    own = np.maximum(4.0 * radius[leaves], NEAR_REACH * reach[leaves])
    other = np.maximum(7.0 * radius[leaves], NEAR_REACH * reach[leaves])
    inner = np.nonzero(h.node_vertex < 0)[0]
    assert len(inner) > 10
    for node in inner:
        below = leaves[(leaves > node) & (leaves < h.node_skip[node])]
        index = np.searchsorted(leaves, below)
        offset = np.linalg.norm(position[below] - position[node], axis=1)
        np.testing.assert_array_less((offset + own[index]).max(), near[node, 0] * (1 + 1e-5) + 1e-6)
        np.testing.assert_array_less((offset + other[index]).max(), near[node, 1] * (1 + 1e-5) + 1e-6)
    assert np.all(near[inner, 1] >= near[inner, 0])


def _stacked_plates(count=3, gap=0.06):
    """Thin boxes stacked with gaps of about one element: separate parts one behind another near the horizon."""
    from warp_ao.scenes.primitives import box

    points, triangles, offset = [], [], 0
    for k in range(count):
        bp, bc, bi = box((1.2, 0.06, 1.2), (0.0, k * (0.06 + gap), 0.0), subdivisions=(8, 1, 8))
        points.append(bp)
        triangles.append(triangulate(bc, bi) + offset)
        offset += len(bp)
    points = np.concatenate(points).astype(np.float32)
    return points, np.concatenate(triangles), np.array([0, len(points)])


def test_other_parts_near_field_against_exact_cells():
    """Stacked plates: each plate's neighbours lie 1 to 7 disk radii away, one behind another near its horizon,
    where far footprints of other parts can only be combined as independent occluders. With the default near
    field for other parts (7 radii) the buffer is 0.0007 in mean from its exact cells (every triangle through the
    cells' rays, at 120 seeded receivers), at 4 radii (the near field of the receiver's own part) 0.0027."""
    points, triangles, start = _stacked_plates()
    receivers = np.random.default_rng(11).choice(len(points), 120, replace=False)
    errors = {}
    for near_field_other in (DiskSettings().near_field_other, 4.0):
        settings = DiskSettings(near_field_other=near_field_other, buried=False)
        disk = DiskOcclusion(triangles, points, start, settings=settings, workers=1)
        got, _ = disk.compute(points)
        if not errors:
            exact = exact_cells(disk, points, triangles, receivers=receivers)
        errors[near_field_other] = np.abs(got[receivers] - exact).mean()
    assert DiskSettings().near_field_other == 7.0
    assert errors[7.0] < 0.0015, errors
    assert errors[7.0] < 0.5 * errors[4.0], errors


def test_near_field_settings_are_checked():
    from warp_ao.scene import InputError

    with pytest.raises(InputError, match="near_field_other"):
        DiskSettings(near_field_other=-1.0).validate()
    assert DiskSettings().updated(near_field_other=2.0).near_field_other == 2.0


@pytest.mark.parametrize("name", ["resolution", "passes", "leaf_size", "branching"])
def test_whole_number_settings_are_checked(name):
    """A float where a count belongs is a one-line InputError, not a TypeError from deep inside a kernel's setup."""
    from warp_ao.scene import InputError

    with pytest.raises(InputError, match=f"{name} must be a whole number, got 8.0"):
        DiskSettings().updated(**{name: 8.0})
    assert getattr(DiskSettings().updated(**{name: np.int64(4)}), name) == 4
    with pytest.raises(InputError, match=name):
        DiskSettings().updated(**{name: 0})


def test_left_handed_flips_normals():
    points, counts, indices = grid(5)
    right = DiskOcclusion(triangulate(counts, indices), points, workers=1)
    left = DiskOcclusion(triangulate(counts, indices, left_handed=True), points, workers=1)
    right.update(points)
    left.update(points)
    np.testing.assert_allclose(left.elements()[1], -right.elements()[1], atol=1e-6)


def brute_force(points, triangles, *, passes, shadow, side):
    """All-pairs disk sum in float64 numpy, independent of the kernels (per-vertex elements at their area
    centroids, no hierarchy)."""
    p = points.astype(np.float64)
    tri = triangles
    cross = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    normal_sum = np.zeros_like(p)
    area = np.zeros(len(p))
    for k in range(3):
        np.add.at(normal_sum, tri[:, k], cross)
        np.add.at(area, tri[:, k], np.linalg.norm(cross, axis=1) / 6.0)
    normal = normal_sum / np.maximum(np.linalg.norm(normal_sum, axis=1, keepdims=True), 1e-300)
    # Each disk sits at the centroid of its vertex's third of every adjacent triangle, which lies 7/36 of the way
    # along both of the triangle's edges from that vertex; receivers stay at the vertices.
    twice_area = np.linalg.norm(cross, axis=1)
    moment = np.zeros_like(p)
    for k in range(3):
        others = p[tri[:, (k + 1) % 3]] + p[tri[:, (k + 2) % 3]] - 2.0 * p[tri[:, k]]
        np.add.at(moment, tri[:, k], twice_area[:, None] * (7.0 / 36.0) * others)
    weight = np.zeros(len(p))
    for k in range(3):
        np.add.at(weight, tri[:, k], twice_area)
    centroid = p + moment / np.maximum(weight, 1e-300)[:, None]
    d = centroid[None, :, :] - p[:, None, :]  # receiver i -> emitter j's disk
    r2 = np.einsum("ijk,ijk->ij", d, d)
    np.fill_diagonal(r2, np.inf)
    v = d / np.sqrt(r2)[..., None]
    facing = np.einsum("jk,ijk->ij", normal, v)
    cos_e = {"back": np.clip(facing, 0, 1), "front": np.clip(-facing, 0, 1), "both": np.abs(facing)}[side]
    a = area[None, :]

    def shadows(sign):
        cos_r = sign * np.einsum("ik,ijk->ij", normal, v)
        if shadow == "form-factor":
            s = a * cos_e * np.clip(cos_r, 0, 1) / (np.pi * r2 + a)
        else:
            s = (1 - 1 / np.sqrt(1 + a / (np.pi * r2))) * cos_e * np.clip(4 * cos_r, 0, 1)
        return np.where(cos_r > 0, s, 0.0)

    front, back = shadows(1.0), shadows(-1.0)
    weight = np.ones(len(p))
    weight_back = np.ones(len(p))
    for _ in range(passes):
        # A two-sided emitter seen from its front blocks light from its back side: weight by that side.
        w = np.where((side == "both") & (facing < 0), weight_back[None, :], weight[None, :])
        accessibility = np.clip(1 - (front * w).sum(axis=1), 0, 1)
        weight_back = np.clip(1 - (back * w).sum(axis=1), 0, 1)
        weight = accessibility
    return accessibility


@pytest.mark.parametrize("shadow", ["form-factor", "listing-14-1"])
@pytest.mark.parametrize(("passes", "side"), [(1, "back"), (2, "back"), (3, "both"), (2, "front")])
def test_always_descending_equals_brute_force(shadow, passes, side):
    """With a criterion that always descends, the walk is the all-pairs sum (float32 against float64)."""
    points, triangles, start = sphere_over_plane()
    settings = DiskSettings(
        visibility="sum",
        passes=passes,
        shadow_term=shadow,
        refine=math.inf,
        max_solid_angle=math.inf,
        emitter_side=side,
        near_field=0.0,
    )
    got, _ = DiskOcclusion(triangles, points, start, settings=settings).compute(points)
    expected = brute_force(points, triangles, passes=passes, shadow=shadow, side=side)
    np.testing.assert_allclose(got, expected, atol=2e-5, err_msg="hierarchy walk that always descends != brute force")
    assert expected.min() < 0.8, "the scene must contain strongly occluded receivers"


@pytest.mark.parametrize(("refine", "mean_tol", "max_tol"), [(2.0, 0.02, 0.10), (3.0, 0.008, 0.04)])
def test_default_criterion_close_to_brute_force(refine, mean_tol, max_tol):
    """The sum's refinement stays within stated bounds of its all-pairs sum."""
    points, triangles, start = sphere_over_plane()
    summed = DiskSettings(visibility="sum", max_solid_angle=math.inf)
    exact, _ = DiskOcclusion(triangles, points, start, settings=summed.updated(refine=math.inf)).compute(points)
    got, _ = DiskOcclusion(triangles, points, start, settings=summed.updated(refine=refine)).compute(points)
    error = np.abs(got - exact)
    assert error.mean() < mean_tol, f"mean |hierarchy - brute force| = {error.mean():.4f} at refine {refine}"
    assert error.max() < max_tol, f"max |hierarchy - brute force| = {error.max():.4f} at refine {refine}"


def test_threads_match_single_thread():
    points, triangles, start = sphere_over_plane()
    one, bent_one = DiskOcclusion(triangles, points, start, workers=1).compute(points)
    two, bent_two = DiskOcclusion(triangles, points, start, workers=2).compute(points)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(bent_one, bent_two)


def test_recut_ranges_match_single_thread_frame_after_frame():
    """Two threads re-cut their receiver ranges after every frame (by the last frame's times) and re-aim the recorded
    launches: every frame still equals one thread's result bit for bit, whatever the cut."""
    points, triangles, start = sphere_over_plane()
    one = DiskOcclusion(triangles, points, start, workers=1)
    two = DiskOcclusion(triangles, points, start, workers=2)
    cuts = set()
    for frame in range(5):
        moved = points.copy()
        moved[: start[1]] += np.array([0.04 * frame, -0.02 * frame, 0.01 * frame], dtype=np.float32)
        expected, expected_bent = one.compute(moved)
        got, bent = two.compute(moved)
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(bent, expected_bent)
        cuts.add(tuple(two._microbuffer_ranges.ranges()))
    ranges = two._microbuffer_ranges.ranges()
    assert len(ranges) == 4 and ranges[0][0] == 0 and sum(n for _, n in ranges) == len(two.receivers)
    assert len(cuts) > 1, "the sphere's receivers cost more than the ground's: the first even cut must move"


@pytest.mark.parametrize("workers", [1, 2])
def test_replayed_launches_see_each_new_pose(workers):
    """The microbuffer's launches are recorded on the first frame and replayed: a later frame's result equals that of
    an instance that computes only that frame."""
    points, triangles, start = sphere_over_plane()
    moved = points.copy()
    moved[: start[1]] += np.array([0.15, -0.05, 0.0], dtype=np.float32)
    disk = DiskOcclusion(triangles, points, start, workers=workers)
    before, _ = disk.compute(points)
    after, bent = disk.compute(moved)
    fresh, fresh_bent = DiskOcclusion(triangles, points, start, workers=workers).compute(moved)
    np.testing.assert_array_equal(after, fresh)
    np.testing.assert_array_equal(bent, fresh_bent)
    assert np.abs(after - before).max() > 0.01, "the move must change the result"


def test_template_shares_grouping_and_gives_the_same_values():
    """A second instance built from a template shares its hierarchy and matches it bit for bit on a moved pose."""
    points, triangles, start = sphere_over_plane()
    first = DiskOcclusion(triangles, points, start, workers=1)
    second = DiskOcclusion(triangles, points, start, workers=1, template=first)
    assert second.hierarchy is first.hierarchy
    moved = points.copy()
    moved[: start[1]] += np.array([0.1, -0.05, 0.0], dtype=np.float32)
    np.testing.assert_array_equal(first.compute(moved)[0], second.compute(moved)[0])
    with pytest.raises(ValueError, match="same grouping settings"):
        DiskOcclusion(triangles, points, start, settings=DiskSettings(leaf_size=2), template=first)
    # Settings the grouping does not depend on may differ: the same values as an instance built afresh.
    refined = DiskOcclusion(triangles, points, start, settings=DiskSettings(refine=2.0), workers=1, template=first)
    fresh = DiskOcclusion(triangles, points, start, settings=DiskSettings(refine=2.0), workers=1)
    np.testing.assert_array_equal(refined.compute(moved)[0], fresh.compute(moved)[0])


def test_bent_normal_points_away_from_occluder():
    """Under a sphere, the ground's bent normal tilts away from the sphere's centre."""
    points, triangles, start = sphere_over_plane()
    _, bent = DiskOcclusion(triangles, points, start).compute(points)
    ground = np.arange(start[1], start[2])
    p = points[ground]
    near = (np.hypot(p[:, 0], p[:, 2]) > 0.4) & (np.hypot(p[:, 0], p[:, 2]) < 0.9)
    radial = p[near] * np.array([1.0, 0.0, 1.0])
    outward = np.einsum("ij,ij->i", bent[ground][near], radial)
    assert (outward > 0).mean() > 0.95, "bent normals near the contact should lean away from the sphere"
    np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-5)


def test_open_parts_after_welding():
    """A sphere split at a seam is closed once welded; a plane is open."""
    points, triangles = sphere()
    # Split: duplicate every vertex of half the triangles, as a glTF export does at UV seams.
    half = len(triangles) // 2
    dup = points[triangles[:half].reshape(-1)]
    split_points = np.concatenate([points, dup])
    split_tris = triangles.copy()
    split_tris[:half] = len(points) + np.arange(3 * half).reshape(-1, 3)
    assert not open_vertex_mask(split_points, split_tris).any(), "a welded sphere is closed"
    assert len(np.unique(weld_vertices(split_points))) == len(points)
    gp, gc, gi = grid(6)
    assert open_vertex_mask(gp, triangulate(gc, gi)).all(), "a plane is open"


def test_triangulate_polygons():
    counts = np.array([3, 4, 5])
    indices = np.arange(12)
    tris = triangulate(counts, indices)
    np.testing.assert_array_equal(tris, [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]])
    np.testing.assert_array_equal(triangulate(counts, indices, left_handed=True)[:, [0, 2, 1]], tris)


def microbuffer_reference(points, triangles, *, resolution, ray_offset, elevation_step, receivers=None):
    """The microbuffer with every triangle exact, in float64 numpy: each cell's any-hit rays (:func:`cell_samples`)
    against all triangles, the cell open in the share of its rays that hit nothing.

    Elements and the buffer's orientation follow the kernels' definitions (area-weighted vertex normal; first
    tangent along the first edge of the vertex's first triangle), independently of the kernels.
    """
    p = points.astype(np.float64)
    tri = triangles
    cross = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    normal_sum = np.zeros_like(p)
    for k in range(3):
        np.add.at(normal_sum, tri[:, k], cross)
    normal = normal_sum / np.linalg.norm(normal_sum, axis=1, keepdims=True)
    weight, _ = microbuffer_cells.cell_table(resolution)
    weight = weight.astype(np.float64)
    start, point = microbuffer_cells.cell_samples(resolution, elevation_step)
    ray_cell = np.repeat(np.arange(len(weight)), np.diff(start))
    ray_weight = weight[ray_cell] / np.diff(start)[ray_cell]
    a, e1, e2 = p[tri[:, 0]], p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    receivers = np.arange(len(p)) if receivers is None else np.asarray(receivers)
    result = np.zeros(len(receivers))
    for slot, i in enumerate(receivers):
        n = normal[i]
        first = tri[np.nonzero((tri == i).any(axis=1))[0][0]]
        other = first[0] if first[0] != i else first[1]
        along = (p[other] - p[i]) - np.dot(p[other] - p[i], n) * n
        tx = along / np.linalg.norm(along)
        ty = np.cross(n, tx)
        w = point[:, :1] * tx + point[:, 1:2] * ty + point[:, 2:3] * n  # [rays, 3]
        origin = p[i] + ray_offset * n
        # Moller-Trumbore, every cell against every triangle.
        pvec = np.cross(w[:, None, :], e2[None, :, :])
        det = np.einsum("tk,ctk->ct", e1, pvec)
        ok = np.abs(det) > 1e-20
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = origin - a
        u = np.einsum("tk,ctk->ct", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = np.einsum("ck,tk->ct", w, qvec) * inv
        t = np.einsum("tk,tk->t", e2, qvec)[None, :] * inv
        hit = (ok & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t > 0)).any(axis=1)
        result[slot] = (ray_weight * ~hit).sum() / weight.sum()
    return result


def exact_cells(disk, points, triangles, receivers=None):
    """:func:`microbuffer_reference` with a :class:`DiskOcclusion`'s buffer and ray origins."""
    return microbuffer_reference(
        points,
        triangles,
        resolution=disk.settings.resolution,
        ray_offset=disk.ray_offset,
        elevation_step=disk.settings.elevation_step,
        receivers=receivers,
    )


def small_scene():
    """A coarse sphere resting close over a coarse ground: near contact, open and closed parts."""
    sp, st = sphere(0.5, (0.0, 0.55, 0.0), segments=10, rings=6)
    gp, gc, gi = grid(6, size=2.0)
    points = np.concatenate([sp, gp])
    triangles = np.concatenate([st, triangulate(gc, gi) + len(sp)])
    return points, triangles, np.array([0, len(sp), len(points)])


def test_microbuffer_without_hierarchy_equals_ray_casting():
    """Descending everywhere and rasterising every triangle exactly, the buffer is its cells' rays."""
    points, triangles, start = small_scene()
    settings = DiskSettings(refine=math.inf, max_solid_angle=math.inf, near_field=math.inf, buried=False)
    disk = DiskOcclusion(triangles, points, start, settings=settings)
    got, _ = disk.compute(points)
    expected = exact_cells(disk, points, triangles)
    # A ray that grazes an edge may round either way in float32: one cell is at most 0.7 per cent.
    np.testing.assert_allclose(got, expected, atol=0.015, err_msg="exact microbuffer != ray casting per cell")
    assert np.abs(got - expected).mean() < 1e-3
    assert expected.min() < 0.6, "the scene must contain strongly occluded receivers"


@pytest.mark.parametrize("height", [0.25, 0.5, 1.0, 2.0])
def test_microbuffer_under_a_disk(height):
    """A receiver facing a coaxial disk of radius R at height h: accessibility h^2 / (R^2 + h^2) (Nusselt)."""
    radius = 1.0
    segments, rings = 96, 24
    angle = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.linspace(0.0, radius, rings + 1)[1:]
    disk_points = [np.array([[0.0, height, 0.0]])]
    for r in ring:
        disk_points.append(np.stack([r * np.cos(angle), np.full(segments, height), r * np.sin(angle)], axis=1))
    disk_points = np.concatenate(disk_points)
    faces = [[0, 1 + (k + 1) % segments, 1 + k] for k in range(segments)]
    for j in range(rings - 1):
        a0, b0 = 1 + j * segments, 1 + (j + 1) * segments
        for k in range(segments):
            k1 = (k + 1) % segments
            faces += [[a0 + k, a0 + k1, b0 + k1], [a0 + k, b0 + k1, b0 + k]]
    receiver, rc, ri = grid(2, size=0.02)
    points = np.concatenate([receiver, disk_points])
    triangles = np.concatenate([triangulate(rc, ri), np.array(faces) + len(receiver)])
    start = np.array([0, len(receiver), len(points)])
    centre = np.argmin(np.linalg.norm(receiver, axis=1))
    expected = height**2 / (radius**2 + height**2)
    # Measured: within 0.036 at h = 0.25, where the open directions are a band within 14 degrees of the horizon,
    # narrower than a rim cell of the 16 x 16 buffer (the rim elements' disks sit at their centroids, inside the
    # rim); within 0.023 elsewhere. (The 96-gon is 0.07 % short.)
    got, _ = DiskOcclusion(triangles, points, start, receivers=[centre]).compute(points)
    np.testing.assert_allclose(got[0], expected, atol=0.04, err_msg=f"under a disk at h={height}")


def test_cell_samples_cover_their_cells():
    """Near-field rays: unit directions inside their own cell's part of the disk; split by elevation alone
    (``min_rays=1``), more of them only by the rim."""
    resolution = 16
    weight, point = microbuffer_cells.cell_table(resolution)
    start, rays = microbuffer_cells.cell_samples(resolution, math.inf)
    np.testing.assert_array_equal(np.diff(start), (weight > 0).astype(int))
    np.testing.assert_allclose(rays, point[weight > 0], atol=1e-7)
    start, rays = microbuffer_cells.cell_samples(resolution, 0.2, min_rays=1)
    counts = np.diff(start)
    h = 2.0 / resolution
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    for cell in np.flatnonzero(weight > 0):
        cy, cx = divmod(cell, resolution)
        mine = rays[start[cell] : start[cell + 1]]
        assert np.all((mine[:, 0] >= -1 + cx * h - 1e-6) & (mine[:, 0] <= -1 + (cx + 1) * h + 1e-6))
        assert np.all((mine[:, 1] >= -1 + cy * h - 1e-6) & (mine[:, 1] <= -1 + (cy + 1) * h + 1e-6))
        # Split by distance from the centre: each further ray is lower (closer to the horizon).
        assert np.all(np.diff(mine[:, 2]) < 0)
    radius = np.hypot(point[:, 0], point[:, 1])
    assert counts[(weight > 0) & (radius < 0.6)].max() == 1, "cells well inside the rim span little elevation"
    assert counts.max() == 3 and counts.sum() > (weight > 0).sum()


def test_cells_hold_their_fewest_rays_in_rook_order():
    """By default every cell holds at least MIN_CELL_RAYS rays, one per band of distance from the centre (each lower
    than the last), each band's at its own strip across the cell: in every cell wholly inside the disk they spread
    over at least 0.45 of its width across the radius, where rays split by elevation alone lie within 0.25 of it."""
    resolution = 16
    weight, point = microbuffer_cells.cell_table(resolution)
    h = 2.0 / resolution
    fewest = microbuffer_cells.MIN_CELL_RAYS
    whole = np.flatnonzero(weight >= 0.999 * weight.max())

    def spans(start, rays):
        out = []
        for cell in whole:
            mine = rays[start[cell] : start[cell + 1]].astype(np.float64)
            across = np.array([-point[cell, 1], point[cell, 0]])
            across /= max(np.linalg.norm(across), 1e-12)
            out.append(np.ptp(mine[:, :2] @ across) / h)
        return np.array(out)

    start, rays = microbuffer_cells.cell_samples(resolution, 0.1)
    counts = np.diff(start)
    assert counts[weight > 0].min() == fewest and counts.max() == fewest, "at 0.1 every cell has the fewest"
    for cell in np.flatnonzero(weight > 0):
        assert np.all(np.diff(rays[start[cell] : start[cell + 1], 2]) < 0), f"cell {cell}: one ray per band"
    assert spans(start, rays).min() > 0.45
    assert spans(*microbuffer_cells.cell_samples(resolution, 0.05, min_rays=1)).max() < 0.25
    start_fine, _ = microbuffer_cells.cell_samples(resolution, 0.05)
    assert np.diff(start_fine).max() > fewest, "finer steps still split the rim cells further"


def _least_rook_distance(columns):
    """Least distance between two of the points (row, column) of a rook placement; 1 for a single point."""
    pts = np.array(list(enumerate(columns)), float)
    return min(np.hypot(*(a - b)) for a, b in itertools.combinations(pts, 2)) if len(pts) > 1 else 1.0


def test_rook_columns_spread_their_points_most():
    """Each table entry is a permutation whose least distance between two of its points (row, column) is the
    largest any permutation of that size reaches (every permutation tried)."""
    least = _least_rook_distance
    for n, columns in microbuffer_cells.ROOK_COLUMNS.items():
        assert sorted(columns) == list(range(n))
        assert least(columns) >= max(least(p) for p in itertools.permutations(range(n))) - 1e-12, n


def test_rook_columns_beyond_the_table_stride_coprime():
    """Beyond the table (more rays per cell than 6, up to MAX_CELL_SAMPLES) the columns come from a stride coprime to
    n: a rook placement whose nearest two points are at least a knight's move apart (sqrt 5), and at least 0.79 of the
    best any permutation reaches where trying them all is cheap (n = 7: 2.24 against 2.83; 8: the best, 2.83)."""
    least = _least_rook_distance
    for n in range(max(microbuffer_cells.ROOK_COLUMNS) + 1, microbuffer_kernels.MAX_CELL_SAMPLES + 1):
        columns = microbuffer_cells._rook_columns(n)
        assert sorted(columns) == list(range(n)), n
        assert least(columns) >= math.sqrt(5.0) - 1e-12, n
    for n in (7, 8):
        best = max(least(p) for p in itertools.permutations(range(n)))
        assert least(microbuffer_cells._rook_columns(n)) >= 0.79 * best, n
    # A floor of 8 rays takes them: every cell of the buffer then holds 8, one per band.
    start, rays = microbuffer_cells.cell_samples(16, 0.1, min_rays=8)
    weight, _ = microbuffer_cells.cell_table(16)
    counts = np.diff(start)
    assert counts[weight > 0].min() == 8 and counts.max() <= microbuffer_kernels.MAX_CELL_SAMPLES


def _sheet_over_receiver(edge, height=1.0):
    """The floor receiver of :func:`_receiver_facing` under a wide sheet at ``height`` that covers x > ``edge``
    (normal down, 12 x 12 quads): the sheet blocks (1 - edge / sqrt(edge^2 + height^2)) / 2."""
    xs, zs = np.linspace(edge, edge + 40.0, 13), np.linspace(-20.0, 20.0, 13)
    sheet = np.array([[x, height, z] for z in zs for x in xs], np.float32)
    faces = [[j * 13 + i, j * 13 + i + 1, j * 13 + i + 13] for j in range(12) for i in range(12)]
    faces += [[j * 13 + i + 1, j * 13 + i + 14, j * 13 + i + 13] for j in range(12) for i in range(12)]
    return _receiver_facing((sheet, faces))


def test_an_edge_sweeping_overhead_crosses_the_rays_one_at_a_time():
    """A sheet's edge moved across the zenith in steps of 0.005 (every triangle exact): the result follows the closed
    form within 0.006 and changes by at most 0.007 a step (the true change is about 0.0025). With rays split by
    elevation alone (the rays in a column along the radius) an edge along the grid's columns flipped whole cells at
    once: 0.025 off, steps up to 0.046, measured before the change."""
    settings = DiskSettings(refine=math.inf, max_solid_angle=math.inf, near_field=math.inf)
    edges = np.linspace(-0.4, 0.4, 161)
    got = []
    for edge in edges:
        points, tris = _sheet_over_receiver(edge)
        accessibility, _ = DiskOcclusion(tris, points, receivers=[4], settings=settings, workers=1).compute(points)
        got.append(accessibility[0])
    got = np.array(got)
    expected = 1.0 - 0.5 * (1.0 - edges / np.sqrt(edges**2 + 1.0))
    np.testing.assert_allclose(got, expected, atol=0.006, err_msg="under a sheet's edge")
    assert np.abs(np.diff(got)).max() < 0.007, np.abs(np.diff(got)).max()
    assert np.sqrt(np.mean((np.diff(got) - np.diff(expected)) ** 2)) < 0.002, "the change follows the true change"


@pytest.mark.parametrize("resolution", [1, 3, 4, 8, 12, 16])
@pytest.mark.parametrize("elevation_step", [0.05, 0.01, 0.001])
def test_fine_elevation_steps_give_finite_rays(resolution, elevation_step):
    """Rim cells with only a few supersamples inside the disk get at most that many rays: every ray a finite unit
    direction above the horizon inside its cell, every cone finite (empty shares once gave 48 NaN rays at 16 x 16
    and steps of 0.01 or less, rays no triangle could block)."""
    start, rays = microbuffer_cells.cell_samples(resolution, elevation_step)
    cones = microbuffer_cells.cell_cones(resolution, elevation_step)
    assert np.isfinite(rays).all() and np.isfinite(cones[np.diff(start) > 0]).all()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    assert (rays[:, 2] >= 0.0).all() and np.diff(start).max() <= microbuffer_kernels.MAX_CELL_SAMPLES
    h = 2.0 / resolution
    cell = np.repeat(np.arange(resolution * resolution), np.diff(start))
    cy, cx = np.divmod(cell, resolution)
    assert np.all((rays[:, 0] >= -1 + cx * h - 1e-6) & (rays[:, 0] <= -1 + (cx + 1) * h + 1e-6))
    assert np.all((rays[:, 1] >= -1 + cy * h - 1e-6) & (rays[:, 1] <= -1 + (cy + 1) * h + 1e-6))


@pytest.mark.parametrize("elevation_step", [0.2, 0.05])
def test_cell_cones_classify_planes_as_their_rays_do(elevation_step):
    """A cell's cone holds all its rays, so a plane that leaves the cone on one side leaves every ray there: the
    kernel's shortcut agrees with the per-ray test for 2,000 random planes through the origin."""
    resolution = 16
    start, rays = microbuffer_cells.cell_samples(resolution, elevation_step)
    cones = microbuffer_cells.cell_cones(resolution, elevation_step)
    rng = np.random.default_rng(11)
    planes = rng.normal(size=(2000, 3))
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    decided = 0
    for cell in np.flatnonzero(np.diff(start) > 0):
        own = rays[start[cell] : start[cell + 1]]
        axis, sine = cones[cell, :3], cones[cell, 3]
        np.testing.assert_allclose(np.linalg.norm(axis), 1.0, atol=1e-6)
        # Every ray within the half-angle (its cosine at least that of the half-angle).
        assert np.all(own @ axis >= np.sqrt(1.0 - min(sine, 1.0) ** 2) - 1e-6)
        side = planes @ axis
        ray_in = (own @ planes.T) >= 0.0  # [ray, plane]
        assert np.all(ray_in[:, side > sine]), "a plane past the cone holds every ray"
        assert not np.any(ray_in[:, side < -sine]), "a plane short of the cone holds none"
        decided += np.count_nonzero(np.abs(side) > sine)
    assert decided > 0.8 * 2000 * np.count_nonzero(np.diff(start) > 0), "most planes miss most cones"


@pytest.mark.parametrize("resolution", [1, 7, 16, 24])
def test_disk_row_masks_mark_the_cells_inside_the_disk(resolution):
    """Each row's bits are the cells with a share of the hemisphere: the live cells a receiver's buffer starts
    from."""
    weight, _ = microbuffer_cells.cell_table(resolution)
    masks = microbuffer_cells.disk_row_masks(weight, resolution)
    assert masks.dtype == np.int32 and masks.shape == (resolution,)
    bits = (masks[:, None].astype(np.int64) >> np.arange(resolution)) & 1
    np.testing.assert_array_equal(bits.ravel() == 1, weight > 0.0)


def ring_wall(elevation, *, segments=64):
    """A receiver at the centre of a small ground patch inside an open ring wall of radius 1 whose top is seen at
    ``elevation`` (radians) above the horizon. Returns points, triangles, mesh starts and the receiver index."""
    height = math.tan(elevation)
    angle = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    bottom = np.stack([np.cos(angle), np.zeros(segments), np.sin(angle)], axis=1)
    top = bottom + np.array([0.0, height, 0.0])
    wall = np.concatenate([bottom, top])
    faces = []
    for k in range(segments):
        k1 = (k + 1) % segments
        faces += [[k, k1, segments + k1], [k, segments + k1, segments + k]]
    ground, gc, gi = grid(2, size=0.2)
    points = np.concatenate([ground, wall])
    triangles = np.concatenate([triangulate(gc, gi), np.array(faces) + len(ground)])
    start = np.array([0, len(ground), len(points)])
    return points, triangles, start, int(np.argmin(np.linalg.norm(ground, axis=1)))


@pytest.mark.parametrize("degrees", [5.0, 10.0, 15.0, 20.0, 30.0])
def test_microbuffer_near_field_sees_a_low_wall_all_around(degrees):
    """A ring wall whose top stands ``e`` above the horizon all around blocks sin^2(e) of the cosine-weighted
    hemisphere, a band by the horizon that the rim cells' rays must resolve (every triangle exact here).

    Measured: errors of 0.008, 0.010, 0.003, 0.002 and 0.004 at 5 to 30 degrees with rays split by elevation (the
    default 0.2); with one ray per cell (``elevation_step=inf``) 0.008, 0.025, 0.030, 0.010 and 0.016.
    """
    elevation = math.radians(degrees)
    points, triangles, start, centre = ring_wall(elevation)
    expected = 1.0 - math.sin(elevation) ** 2
    settings = DiskSettings(refine=math.inf, max_solid_angle=math.inf, near_field=math.inf)
    got, _ = DiskOcclusion(triangles, points, start, receivers=[centre], settings=settings).compute(points)
    np.testing.assert_allclose(got[0], expected, atol=0.012, err_msg=f"inside a wall {degrees} degrees high")


def test_microbuffer_default_close_to_exact():
    """The default hierarchy and near field stay close to the exact buffer, and a rigid motion changes nothing."""
    points, triangles, start = sphere_over_plane()
    exact_settings = DiskSettings(refine=math.inf, max_solid_angle=math.inf, near_field=math.inf)
    exact, _ = DiskOcclusion(triangles, points, start, settings=exact_settings).compute(points)
    got, _ = DiskOcclusion(triangles, points, start).compute(points)
    error = np.abs(got - exact)
    assert error.mean() < 0.01 and np.percentile(error, 95) < 0.04, (error.mean(), np.percentile(error, 95))
    angle = 0.7
    rotation = np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    moved = points @ rotation.T + np.array([3.0, -2.0, 5.0])
    # Same grouping (built from the rest pose), points moved: the buffer's cells follow the surface.
    again, _ = DiskOcclusion(triangles, points, start).compute(moved)
    np.testing.assert_allclose(again, got, atol=2e-3, err_msg="a rigid motion changed the microbuffer result")


def _patch_mean_error(*occluders) -> float:
    """Mean accessibility error of a 9-vertex ground patch (0.1 wide, facing up) among ``occluders`` (mesh arrays):
    the default disk method against 65,536 rays a vertex."""
    from warp_ao import ambient_occlusion
    from warp_ao.raytrace import raytrace_accessibility
    from warp_ao.scenes.failures import merge
    from warp_ao.scenes.primitives import grid_plane

    points, counts, indices = merge(grid_plane(0.1, 2, 0.0), *occluders)
    disk = ambient_occlusion(points, counts, indices)[:9]
    up = np.tile([0.0, 1.0, 0.0], (9, 1))
    reference, _ = raytrace_accessibility(points, triangulate(counts, indices), points[:9], up, samples=65536, seed=5)
    return float(disk.mean() - reference.mean())


def test_far_footprints_hidden_behind_exact_triangles_shadow_little():
    """A far wall hidden behind a near one (both as high as they are far from the receivers, so their top edges meet
    in every direction) darkens a patch of ground by what rays find: in the cells along the edge its footprints lie
    on the near wall's exact rays, not spread over the cell's open ones as independent occluders.

    Measured against 65,536 rays on the patch's 9 vertices: -0.0004 without the far wall; with it -0.0026 (-0.0051
    when the far footprints covered a cell's open rays as they cover the cell).
    """
    from warp_ao.scenes.primitives import box

    near_wall = box((0.05, 0.3, 2.0), (0.325, 0.15, 0.0), (1, 1, 4))  # coarse: its elements are exact here
    far_wall = box((0.2, 3.0, 6.0), (3.1, 1.5, 0.0), (2, 40, 40))  # fine: its elements are far footprints
    error = _patch_mean_error(near_wall, far_wall)
    assert abs(error) < 0.0038, error


def test_far_parts_hidden_behind_a_nearer_part_shadow_less_than_independent_ones():
    """Five separate boxes in a row on the ground, each 1.5x as far and as large as the one before, so each hides
    exactly behind the nearest from a patch of ground: their far footprints fall in the same cells, where the parts
    combine with NEST_SHARE of nesting rather than as independent occluders.

    Measured against 65,536 rays on the patch's 9 vertices: +0.0003 with the nearest box alone; with all five -0.0060
    (-0.0070 as independent occluders: most of what remains is the cells along the boxes' edges, where each part
    covers part of a cell).
    """
    from warp_ao.scenes.primitives import box

    boxes = [box((0.1 * d, 0.3 * d, 0.6 * d), (d, 0.15 * d, 0.0), (3, 6, 10)) for d in 1.5 ** np.arange(5)]
    error = _patch_mean_error(*boxes)
    assert abs(error) < 0.0065, error


@pytest.mark.parametrize(("gap", "expected"), [(0.02, 1.0), (-0.02, 0.0), (0.05, 1.0), (-0.05, 0.0)])
def test_patch_just_outside_a_closed_box_is_not_buried(gap, expected):
    """A small patch facing up a hair above (gap > 0) or below (gap < 0) a closed box's top face.

    Above, the box lies under the patch's horizon: every ray escapes (1). Below, the patch is inside: none does (0).
    The gap is a tenth of the box's disk radius or less, where a (softened) dipole winding number reads about a half
    on either side and half-buried the outside patch; the near elements' exact triangle solid angles do not.
    """
    from warp_ao.scenes.primitives import box, grid_plane

    bp, bc, bi = box(2.0, subdivisions=8)  # top face at y = 1, element spacing 0.25
    pp, pc, pi = grid_plane(0.2, 2, height=1.0 + gap)
    points = np.concatenate([pp, bp]).astype(np.float32)
    triangles = np.concatenate([triangulate(pc, pi), triangulate(bc, bi) + len(pp)])
    start = np.array([0, len(pp), len(points)])
    centre = int(np.argmin(np.linalg.norm(pp[:, [0, 2]], axis=1)))
    got, _ = DiskOcclusion(triangles, points, start, receivers=[centre]).compute(points)
    np.testing.assert_allclose(got[0], expected, atol=0.02, err_msg=f"patch at gap {gap}")


def test_inside_of_an_inward_closed_shell_is_shut():
    """A closed sphere wound inward (normals into its volume, like a flipped shell of a real asset): every ray
    from its surface stays inside and meets it again, so the microbuffer gives exactly 0 there; the far footprints
    alone leave a few per cent of gaps. The same sphere wound outward over a floor keeps its open values, and an
    open hemisphere wound inward (a bowl, which light enters) is not shut."""
    sp, st = sphere(0.5, (0.0, 0.6, 0.0))
    inward = st[:, ::-1]
    start = np.array([0, len(sp)])
    shut = DiskOcclusion(inward, sp, start)
    got, _ = shut.compute(sp)
    np.testing.assert_array_equal(got, 0.0)
    np.testing.assert_array_equal(shut.walk_counts(), 0, err_msg="a shut receiver needs no walk")
    outward, _ = DiskOcclusion(st, sp, start).compute(sp)
    np.testing.assert_allclose(outward, 1.0, atol=0.02, err_msg="a lone convex sphere is open")
    bowl = st[sp[st].mean(axis=1)[:, 1] < 0.6][:, ::-1]
    used = np.unique(bowl)
    got, _ = DiskOcclusion(bowl, sp, start, receivers=used).compute(sp)
    assert got.max() > 0.4, "the inside of an open bowl sees the sky"


def test_slivers_far_from_their_corners_still_shadow():
    """A patch facing down a hair above a strip of 20-unit-long slivers whose corners are all 10 units away.

    Every element's disk is small (the slivers are thin) and far, so only the triangles' reach tells that they pass
    right under the patch: the rays from it all hit (the strip is 2 units deep; the directions that escape past its
    long edges are within 0.6 degrees of the horizon).
    """
    from warp_ao.scenes.primitives import grid_plane

    sp, sc, si = grid_plane((20.0, 2.0), (1, 20))
    pp, pc, pi = grid_plane(0.02, 2, height=0.01)
    pi = pi.reshape(-1, 4)[:, ::-1].ravel()  # facing down
    points = np.concatenate([pp, sp]).astype(np.float32)
    triangles = np.concatenate([triangulate(pc, pi), triangulate(sc, si) + len(pp)])
    start = np.array([0, len(pp), len(points)])
    centre = int(np.argmin(np.linalg.norm(pp[:, [0, 2]], axis=1)))
    got, _ = DiskOcclusion(triangles, points, start, receivers=[centre]).compute(points)
    np.testing.assert_allclose(got[0], 0.0, atol=0.03, err_msg="slivers under the patch")


def nested_spheres_over_plane():
    """An outer sphere on a ground plane with a small sphere wholly inside it and one pushed halfway through it."""
    outer, ot = sphere(0.5, (0.0, 0.5, 0.0))
    inner, it = sphere(0.2, (0.05, 0.5, 0.0), segments=12, rings=6)
    through, tt = sphere(0.15, (0.5, 0.5, 0.0), segments=12, rings=6)
    gp, gc, gi = grid(16, size=3.0)
    gt = triangulate(gc, gi)
    parts = [(outer, ot), (inner, it), (through, tt), (gp, gt)]
    points, triangles, start = [], [], [0]
    for p, t in parts:
        triangles.append(t + start[-1])
        points.append(p)
        start.append(start[-1] + len(p))
    return np.concatenate(points).astype(np.float32), np.concatenate(triangles), np.array(start)


def test_burial_winding_numbers_match_brute_force():
    """The hierarchy's winding number of the other closed parts at every vertex, against the exact sum of every
    other closed part's triangle solid angles (warp_ao.hygiene.winding_numbers), with far whole parts culled.

    Measured where the near-field rays start (the ray offset above the vertex), as the kernel does. The burial walk
    leaves group dipoles 2 bounding radii and 2 disk radii from a coarse sphere's vertices inside it, which may be
    off by a tenth or so there; every vertex still falls on the right side of a half, which is what the fade needs."""
    from warp_ao.hygiene import winding_numbers

    points, triangles, start = nested_spheres_over_plane()
    disk = DiskOcclusion(triangles, points, start)
    disk.update(points)
    got = disk._vertex_winding.numpy()
    normal = disk.node_normal.numpy()[disk.hierarchy.vertex_node]
    queries = points.astype(np.float64) + disk.ray_offset * normal
    expected = np.zeros(len(points))
    for k in range(3):  # the closed spheres; the ground is open and adds nothing
        mine = np.arange(start[k], start[k + 1])
        tris = triangles[(triangles >= start[k]).all(axis=1) & (triangles < start[k + 1]).all(axis=1)]
        others = np.setdiff1d(np.arange(len(points)), mine)
        expected[others] += winding_numbers(points, tris, queries[others])
    error = np.abs(got - expected)
    assert error.mean() < 0.01 and error.max() < 0.15, (error.mean(), error.max())
    np.testing.assert_array_equal(got > 0.5, expected > 0.5)
    inner = slice(start[1], start[2])
    np.testing.assert_allclose(got[inner], 1.0, atol=0.02, err_msg="the inner sphere is inside the outer one")
    assert np.abs(got[start[3] :]).max() < 0.1, "the ground (the outer sphere touches it) stays below the fade"


def test_buried_elements_cast_no_shadow():
    """A sphere wholly inside another is buried (accessibility 0) and casts nothing: the ground and the outer sphere
    read the same with it and without it, while its own vertices read 0. The sphere pushed halfway through still
    shadows with its outer half."""
    points, triangles, start = nested_spheres_over_plane()
    got, _ = DiskOcclusion(triangles, points, start).compute(points)
    np.testing.assert_array_equal(got[start[1] : start[2]], 0.0)
    keep = np.r_[0 : start[1], start[2] : start[4]]
    remap = np.full(len(points), -1)
    remap[keep] = np.arange(len(keep))
    without_inner = remap[triangles[(remap[triangles] >= 0).all(axis=1)]]
    shift = start[2] - start[1]
    start_without = np.array([0, start[1], start[3] - shift, start[4] - shift])
    alone, _ = DiskOcclusion(without_inner, points[keep], start_without).compute(points[keep])
    ground = slice(start[3], start[4])
    np.testing.assert_allclose(got[ground], alone[start_without[2] :], atol=2e-3, err_msg="the buried sphere shadows")
    np.testing.assert_allclose(got[: start[1]], alone[: start[1]], atol=5e-3, err_msg="outer sphere changed")
    # The sphere pushed halfway through keeps emitting where it is outside.
    winding = DiskOcclusion(triangles, points, start)
    winding.update(points)
    area = winding.node_area.numpy()[winding.hierarchy.vertex_node]
    through = slice(start[2], start[3])
    outside = winding._vertex_winding.numpy()[through] < 0.3
    assert 0 < outside.sum() < start[3] - start[2], "the through sphere is partly outside"
    assert (area[through][outside] > 0).all() and (
        area[through][~outside & (winding._vertex_winding.numpy()[through] > 0.6)] == 0
    ).all()


def test_burial_flags_mark_whole_closed_parts():
    """BURIAL_WHOLE on nodes that hold whole parts (each part's root and every mixed group), BURIAL_CLOSED on nodes
    with closed elements below."""
    points, triangles, start = nested_spheres_over_plane()
    disk = DiskOcclusion(triangles, points, start)
    h = disk.hierarchy
    flags = burial_flags(h.node_skip, h.node_vertex, h.node_part, disk.vertex_orientation)
    closed = (flags & int(burial_kernels.BURIAL_CLOSED)) != 0
    whole = (flags & int(burial_kernels.BURIAL_WHOLE)) != 0
    leaves = h.node_vertex >= 0
    np.testing.assert_array_equal(closed[leaves], disk.vertex_orientation[h.node_vertex[leaves]] != 0)
    assert whole[0] and closed[0], "the root holds every part"
    for part in np.unique(h.node_part[leaves]):
        roots = np.flatnonzero(whole & (h.node_part == part))
        assert len(roots) == 1, f"part {part} has one root"
        below = np.arange(roots[0], h.node_skip[roots[0]])
        np.testing.assert_array_equal(
            np.sort(h.node_vertex[below][leaves[below]]), np.sort(h.node_vertex[leaves & (h.node_part == part)])
        )


def test_walk_draws_each_near_triangle_once():
    """With every element exact, each receiver's walk rasterises every triangle with a corner above its tangent
    plane once: the count is the number of such triangles, found in numpy (each triangle is met through each near
    corner, and left to one), and no far footprint is drawn."""
    points, triangles, start = small_scene()
    settings = DiskSettings(refine=math.inf, max_solid_angle=math.inf, near_field=math.inf, buried=False)
    disk = DiskOcclusion(triangles, points, start, settings=settings)
    accessibility, _ = disk.compute(points)
    counts = disk.walk_counts()
    position, normal, _ = (a.astype(np.float64) for a in disk.elements())
    origin = position + disk.ray_offset * (normal + disk.surface_steps())
    corner_height = (
        np.einsum("tcj,rj->rtc", position[triangles], normal) - np.einsum("rj,rj->r", origin, normal)[:, None, None]
    )
    expected = (corner_height > 0.0).any(axis=2).sum(axis=1)
    # A receiver whose every cell is shut stops early; the others see every triangle above their horizon.
    walked = accessibility > 0.0
    assert walked.sum() > 0.9 * len(points)
    np.testing.assert_array_equal(counts[walked, 2], expected[walked])
    np.testing.assert_array_equal(counts[:, 1], 0)
    assert (counts[walked, 0] <= disk.hierarchy.node_count).all()


def test_walk_cost_grows_with_the_log_of_the_element_count():
    """The hierarchy keeps distant work cheap: on ever larger grids of the same spacing, the nodes a receiver at the
    centre visits grow by about the same step each time the element count quadruples (log n), not fourfold."""
    visited = []
    for n in (17, 33, 65, 129):
        points, counts, indices = grid(n, size=0.05 * (n - 1))
        triangles = triangulate(counts, indices)
        centre = (n // 2) * n + n // 2
        disk = DiskOcclusion(triangles, points, receivers=[centre])
        disk.compute(points)
        visited.append(int(disk.walk_counts()[0, 0]))
    steps = np.diff(visited)
    assert visited[0] > 0 and (steps > 0).all(), visited
    # Quadrupling the elements adds a roughly constant number of visits (measured 244, 264, 220), and the grid of
    # 58x the elements costs each receiver 3.3x.
    assert steps.max() < 1.5 * steps.min(), visited
    assert visited[-1] < 0.1 * (129 / 17) ** 2 * visited[0], visited


def test_walk_counts_need_the_microbuffer():
    points, triangles, start = small_scene()
    disk = DiskOcclusion(triangles, points, start, settings=DiskSettings(visibility="sum"))
    with pytest.raises(ValueError, match="microbuffer"):
        disk.walk_counts()


# A tetrahedron: four vertices, four triangles.
TETRA_POINTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TETRA_TRIANGLES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])

BAD_DISK_INPUTS = [
    ("flat points", {"rest_points": TETRA_POINTS.reshape(-1)}, r"rest_points must have shape \[vertex_count, 3\]"),
    ("2-d points", {"rest_points": TETRA_POINTS[:, :2]}, r"rest_points must have shape \[vertex_count, 3\]"),
    ("NaN point", {"rest_points": np.where(np.eye(4, 3) > 0, np.nan, TETRA_POINTS)}, "NaN or infinite"),
    ("infinite point", {"rest_points": TETRA_POINTS + [[np.inf, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]}, "infinite"),
    ("text points", {"rest_points": [["a", "b", "c"]]}, "rest_points must be numbers"),
    (
        "fractional index",
        {"triangles": TETRA_TRIANGLES + np.array([[0.5, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])},
        "triangles must be whole numbers",
    ),
    ("bool indices", {"triangles": TETRA_TRIANGLES > 1}, "triangles must be whole numbers"),
    ("index past the end", {"triangles": np.vstack([TETRA_TRIANGLES, [[1, 2, 4]]])}, r"triangles must lie in \[0, 4\)"),
    ("negative index", {"triangles": np.vstack([TETRA_TRIANGLES, [[-1, 2, 3]]])}, r"triangles must lie in \[0, 4\)"),
    ("quads", {"triangles": np.array([[0, 1, 2, 3]])}, r"triangles must have shape \[triangle_count, 3\]"),
    ("mesh starts short", {"mesh_vertex_start": [0, 3]}, "mesh_vertex_start must rise from 0 to the vertex count 4"),
    ("mesh starts falling", {"mesh_vertex_start": [0, 3, 2, 4]}, "mesh_vertex_start must rise"),
    ("receiver past the end", {"receivers": [0, 4]}, r"receivers must lie in \[0, 4\)"),
    ("no workers", {"workers": 0}, "workers must be a whole number of at least 1"),
]


@pytest.mark.parametrize(("case", "change", "message"), BAD_DISK_INPUTS, ids=[c[0] for c in BAD_DISK_INPUTS])
def test_disk_occlusion_rejects_bad_arrays(case, change, message):
    """Each bad array is a one-line InputError at the constructor, before any launch reads it."""
    arguments = {"triangles": TETRA_TRIANGLES, "rest_points": TETRA_POINTS, "mesh_vertex_start": None} | change
    with pytest.raises(InputError, match=message) as caught:
        DiskOcclusion(
            arguments.pop("triangles"), arguments.pop("rest_points"), arguments.pop("mesh_vertex_start"), **arguments
        )
    assert "\n" not in str(caught.value), case


BAD_FRAME_POINTS = [
    ("too few points", TETRA_POINTS[:3], "points must hold 4 points, one per vertex, got 3"),
    ("too many points", np.vstack([TETRA_POINTS, TETRA_POINTS]), "points must hold 4 points, one per vertex, got 8"),
    ("NaN point", np.where(np.eye(4, 3) > 0, np.nan, TETRA_POINTS), "NaN or infinite"),
    ("short wp.array", wp.array(TETRA_POINTS[:3].astype(np.float32), dtype=wp.vec3), "wp.array of 4 wp.vec3"),
    ("float wp.array", wp.array(TETRA_POINTS.reshape(-1).astype(np.float32)), "wp.array of 4 wp.vec3"),
]


@pytest.mark.parametrize(("case", "points", "message"), BAD_FRAME_POINTS, ids=[c[0] for c in BAD_FRAME_POINTS])
def test_disk_occlusion_rejects_bad_frame_points(case, points, message):
    """A frame's points of the wrong length, dtype or values are a one-line InputError, not an out-of-bounds read;
    the instance then still computes a good frame (the tetrahedron's outside sees no occluder: accessibility 1)."""
    disk = DiskOcclusion(TETRA_TRIANGLES, TETRA_POINTS, workers=1)
    with pytest.raises(InputError, match=message) as caught:
        disk.compute(points)
    assert "\n" not in str(caught.value), case
    accessibility, _ = disk.compute(TETRA_POINTS)
    np.testing.assert_allclose(accessibility, 1.0, atol=1e-6, err_msg="a convex solid occludes none of itself")

"""Mesh hygiene (warp_ao.hygiene) on analytic cases: closed, inverted, open, nested and seam-split meshes."""

import numpy as np
import pytest

from warp_ao.hygiene import mesh_hygiene, report_lines, winding_numbers
from warp_ao.scene import Mesh, Scene, triangulate
from warp_ao.scenes import primitives
from warp_ao.scenes.failures import flipped, merge, seam_charts, split_seams


def scene_of(**meshes):
    return Scene([Mesh(f"/{name}", p, c, i) for name, (p, c, i) in meshes.items()])


SPHERE = primitives.uv_sphere(1.0, segments=24, rings=12)
BOX = primitives.box(3.0, subdivisions=4)


@pytest.mark.parametrize(
    ("mesh", "closure", "orientation", "shells"),
    [
        (SPHERE, "closed", "outward", 1),
        (flipped(SPHERE), "closed", "inverted", 1),
        (primitives.grid_plane(2.0, 8), "open", "none", 1),
        (primitives.box(2.0, subdivisions=3, inward=True), "closed", "inverted", 1),
        (merge(SPHERE, primitives.grid_plane(2.0, 4, height=-2.0)), "partly open", "outward", 2),
        (merge(SPHERE, flipped(primitives.uv_sphere(1.0, (3.0, 0.0, 0.0), 16, 8))), "closed", "mixed", 2),
    ],
    ids=["sphere", "inverted-sphere", "open-grid", "inward-box", "sphere-and-grid", "mixed-spheres"],
)
def test_closure_and_orientation(mesh, closure, orientation, shells):
    [report] = mesh_hygiene(scene_of(M=mesh))
    assert (report.closure, report.orientation, len(report.shells)) == (closure, orientation, shells), report.line()
    assert report.welded_vertex_count == report.vertex_count, "nothing to weld"
    assert report.buried_share == 0.0


def test_signed_volume_of_a_sphere():
    [report] = mesh_hygiene(scene_of(S=SPHERE))
    expected = primitives.signed_volume(*SPHERE)
    np.testing.assert_allclose(report.shells[0].signed_volume, expected, rtol=1e-9, err_msg="divergence theorem")
    np.testing.assert_allclose(expected, 4.0 / 3.0 * np.pi, rtol=0.05, err_msg="close to the true sphere")


def test_sphere_nested_in_a_box_is_buried():
    reports = mesh_hygiene(scene_of(Inner=primitives.uv_sphere(0.5, segments=16, rings=8), Box=BOX))
    inner, box = reports
    np.testing.assert_allclose(inner.buried_share, 1.0, err_msg="every vertex of the inner sphere is inside the box")
    np.testing.assert_allclose(box.buried_share, 0.0, err_msg="the box is outside the sphere")
    assert inner.shells[0].buried_share == 1.0


def test_inverted_box_still_buries():
    # Winding numbers of an inward box are -1 inside: |w| counts.
    inner, _ = mesh_hygiene(scene_of(Inner=primitives.uv_sphere(0.5, segments=16, rings=8), Box=flipped(BOX)))
    np.testing.assert_allclose(inner.buried_share, 1.0)


def test_overlapping_spheres_bury_their_overlap():
    a = primitives.uv_sphere(1.0, segments=32, rings=16)
    b = primitives.uv_sphere(1.0, (1.0, 0.0, 0.0), segments=32, rings=16)
    ra, rb = mesh_hygiene(scene_of(A=a, B=b))
    inside = (np.linalg.norm(a[0] - [1.0, 0.0, 0.0], axis=1) < 1.0).mean()
    # Vertices on the sphere cap inside the other: the cap from x = 0.5 is a quarter of the area, fewer vertices.
    np.testing.assert_allclose(ra.buried_share, inside, atol=0.02, err_msg="buried share = share inside the other")
    np.testing.assert_allclose(ra.buried_share, rb.buried_share, atol=1e-9, err_msg="symmetric")


def test_nested_shell_within_one_mesh():
    [report] = mesh_hygiene(scene_of(M=merge(BOX, primitives.uv_sphere(0.5, segments=12, rings=6))))
    assert len(report.shells) == 2
    small = min(report.shells, key=lambda s: s.vertex_count)
    big = max(report.shells, key=lambda s: s.vertex_count)
    assert (small.buried_share, big.buried_share) == (1.0, 0.0)


def test_uv_seam_split_mesh_welds_closed():
    split, source = split_seams(SPHERE, seam_charts(SPHERE, (0.0, 0.0, 0.0), 4))
    assert len(split[0]) > len(SPHERE[0]), "seams add vertices"
    tris = triangulate(split[1], split[2])
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert (uses == 1).any(), "unwelded, the split mesh has boundary edges"
    [report] = mesh_hygiene(scene_of(M=split))
    assert (report.closure, report.orientation, len(report.shells)) == ("closed", "outward", 1), report.line()
    assert report.welded_vertex_count == len(SPHERE[0])
    np.testing.assert_array_equal(split[0], SPHERE[0][source], err_msg="split copies exact positions")


@pytest.mark.parametrize(
    ("query", "expected"),
    [((0.0, 0.0, 0.0), 1.0), ((0.9, 0.0, 0.0), 1.0), ((1.5, 0.0, 0.0), 0.0), ((0.0, 5.0, 0.0), 0.0)],
)
def test_winding_number_of_a_closed_sphere(query, expected):
    tris = triangulate(SPHERE[1], SPHERE[2])
    w = winding_numbers(SPHERE[0], tris, np.array([query]))
    np.testing.assert_allclose(w, [expected], atol=1e-6, err_msg=f"winding number at {query}")


def test_winding_number_of_a_hemisphere_is_fractional():
    # An open plane seen from one side: a large square subtends almost a half sphere, w -> 1/2 in magnitude.
    p, c, i = primitives.grid_plane(1000.0, 2)
    w = winding_numbers(p, triangulate(c, i), np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))
    np.testing.assert_allclose(np.abs(w), 0.5, atol=1e-3)
    assert w[0] * w[1] < 0, "opposite sides, opposite signs"


def test_report_lines():
    reports = mesh_hygiene(scene_of(Inner=primitives.uv_sphere(0.5, segments=16, rings=8), Box=BOX))
    lines = report_lines(reports)
    assert len(lines) == 3
    assert lines[0].startswith("/Inner: ") and "buried 100.0%" in lines[0] and "closed" in lines[0]
    assert "2 meshes, 2 shells (0 open, 0 inverted)" in lines[-1]


def test_points_must_match_the_scene():
    with pytest.raises(ValueError, match="rows"):
        mesh_hygiene(scene_of(S=SPHERE), np.zeros((3, 3)))


def test_a_box_on_a_floor_does_not_bury_the_floor():
    # The floor's vertices under the box lie in its bottom face: winding number exactly 1/2, on, not inside.
    floor = primitives.grid_plane(4.0, 8)
    block = primitives.box(2.0, (0.0, 1.0, 0.0), subdivisions=2)
    reports = mesh_hygiene(scene_of(Floor=floor, Block=block))
    assert [r.buried_share for r in reports] == [0.0, 0.0]


def flip_face(mesh, face):
    """The mesh with one face's winding reversed."""
    points, counts, indices = mesh
    start = int(np.sum(counts[:face]))
    indices = indices.copy()
    indices[start : start + counts[face]] = indices[start : start + counts[face]][::-1]
    return points, counts, indices


@pytest.mark.parametrize(
    ("mesh", "consistent"),
    [
        (SPHERE, True),
        (flipped(SPHERE), True),
        (flip_face(SPHERE, 40), False),
        (primitives.grid_plane(2.0, 4), True),
        (flip_face(primitives.grid_plane(2.0, 4), 5), False),
        (primitives.box(2.0, subdivisions=3, inward=True), True),
    ],
    ids=["sphere", "inverted-sphere", "one-face-flipped", "grid", "grid-one-flipped", "inward-box"],
)
def test_winding_consistency_matches_trimesh(mesh, consistent):
    """A shell whose triangles share an edge running the same way is reported, as trimesh's own test finds it."""
    import trimesh

    [report] = mesh_hygiene(scene_of(M=mesh))
    reference = trimesh.Trimesh(mesh[0], triangulate(mesh[1], mesh[2]), process=False).is_winding_consistent
    assert report.shells[0].winding_consistent == reference == consistent
    assert ("winding inconsistent in 1" in report.line()) == (not consistent), report.line()


def test_meshes_weld_apart_each_at_its_own_scale():
    """Coincident vertices of two meshes stay apart; each mesh's tolerance follows its own box (1e-6 of its
    diagonal), so a small mesh beside a large one welds no more coarsely than alone."""
    from warp_ao.topology import weld_vertices

    small = primitives.uv_sphere(0.01, segments=8, rings=4)[0].astype(np.float64)
    large = primitives.box(1.0e5, subdivisions=2)[0].astype(np.float64)
    n, m = len(small), len(large)
    points = np.concatenate([small, small, large])
    both = weld_vertices(points[: 2 * n])
    apart = weld_vertices(points, mesh_start=[0, n, 2 * n, 2 * n + m])
    np.testing.assert_array_equal(both[n : 2 * n], np.arange(n), err_msg="one mesh: the copy welds onto the first")
    np.testing.assert_array_equal(apart[n : 2 * n], np.arange(n, 2 * n), err_msg="two meshes: apart")
    np.testing.assert_array_equal(apart[:n], weld_vertices(small), err_msg="the small mesh as alone")
    # Welded as one mesh with the large box, the small sphere falls within 1e-6 of the box's diagonal: one cell.
    assert len(np.unique(weld_vertices(np.concatenate([small, large]))[:n])) == 1

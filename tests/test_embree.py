"""The Embree tracer (optional ``embreex``) against closed forms and against the Warp tracer.

Accessibility is the unoccluded fraction of cosine-weighted rays; with ``N`` rays per receiver and ``K``
independent receivers, the mean's standard error is at most ``sqrt(a(1-a)/(N*K))``, so the closed-form tolerances
are 4 of those plus a bound on the error of the triangulated geometry. With the same seed the two tracers draw
the same rays, so they must agree receiver by receiver except for rays grazing an edge.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import trimesh

from warp_ao.scene import InputError

SAMPLES = 256
RECEIVERS = 512


@pytest.fixture(scope="module")
def embree():
    pytest.importorskip("embreex")
    from warp_ao import embree

    return embree


def _tolerance(a: float, samples: int, receivers: int) -> float:
    return 4.0 * math.sqrt(a * (1.0 - a) / (samples * receivers))


def _copies(position, normal, count=RECEIVERS):
    return np.tile(np.float32(position), (count, 1)), np.tile(np.float32(normal), (count, 1))


def _disk(radius, height, segments=256, flip=False):
    """Regular polygon inscribed in a circle of ``radius`` at z = ``height``, fanned from its centre."""
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    rim = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(segments, height)], axis=1)
    points = np.vstack([[0.0, 0.0, height], rim]).astype(np.float32)
    i = np.arange(segments)
    tris = np.stack([np.zeros(segments, int), (i + 1) % segments + 1, i + 1], axis=1)
    return points, (tris[:, [0, 2, 1]] if flip else tris).astype(np.int32)


def _sphere(radius=1.0, subdivisions=5, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    points = (np.asarray(s.vertices) + center).astype(np.float32)
    tris = np.asarray(s.faces, np.int32)
    a, b, c = (np.asarray(s.vertices)[tris[:, k]] for k in range(3))
    face_n = np.cross(b - a, c - a)
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    inradius = float(np.abs(np.einsum("ij,ij->i", face_n, a)).min())  # the faceted silhouette lies beyond it
    return points, tris, inradius, np.asarray(s.vertex_normals, np.float32)


def test_missing_embreex_is_an_input_error(monkeypatch):
    from warp_ao import embree

    monkeypatch.setitem(sys.modules, "embreex", None)  # makes "import embreex" raise ImportError
    with pytest.raises(InputError, match=r"pip install warp-ao\[embree\]"):
        embree.EmbreeTracer(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]))
    assert not embree.embree_available()


@pytest.mark.parametrize("offset", [0, 1, 12345, 2**31 - 1, 2**32 - 1])
def test_pcg_matches_warps_definition(offset):
    """``rand_init`` and the PCG step against Warp's C definition, in plain Python integers."""
    from warp_ao import embree

    def pcg(x):
        b = (x * 747796405 + 2891336453) % 2**32
        c = (((b >> ((b >> 28) + 4)) ^ b) * 277803737) % 2**32
        return (c >> 22) ^ c

    seed = -7  # the tracer wraps seeds onto int32; rand_init takes uint32(seed)
    state = embree.rand_init(seed, np.array([offset]))
    expected = pcg((seed % 2**32 + pcg(offset % 2**32)) % 2**32)
    assert int(state[0]) == expected
    np.testing.assert_array_equal(embree.pcg_hash(np.array([expected], np.uint32)), [pcg(expected)])


@pytest.mark.parametrize("radius_over_height", [0.5, 1.0, 2.0, 4.0])
@pytest.mark.parametrize("flip", [False, True])
def test_parallel_disk(embree, radius_over_height, flip):
    radius, height = radius_over_height, 1.0
    points, tris = _disk(radius, height, flip=flip)
    pos, nrm = _copies([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    acc, bent = embree.EmbreeTracer(points, tris).accessibility(pos, nrm, samples=SAMPLES, seed=3, ray_offset=0.0)
    expected = height**2 / (radius**2 + height**2)
    # The inscribed 256-gon hides a little less than the circle.
    geometric = height**2 / ((radius * math.cos(math.pi / 256)) ** 2 + height**2) - expected
    np.testing.assert_allclose(
        acc.mean(),
        expected,
        rtol=0,
        atol=_tolerance(expected, SAMPLES, RECEIVERS) + geometric,
        err_msg=f"disk R/h={radius_over_height} flip={flip}: h^2/(R^2+h^2)",
    )
    np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-5, err_msg="bent normals are unit")
    # By symmetry the open directions average to the normal.
    np.testing.assert_allclose(bent.mean(axis=0)[:2], 0.0, atol=4.0 * bent[:, :2].std() / math.sqrt(RECEIVERS))


@pytest.mark.parametrize("distance", [1.25, 2.0, 4.0, 10.0])
def test_sphere_facing(embree, distance):
    points, tris, inradius, _ = _sphere()
    pos, nrm = _copies([0.0, 0.0, -distance], [0.0, 0.0, 1.0])
    acc, _ = embree.EmbreeTracer(points, tris).accessibility(pos, nrm, samples=SAMPLES, seed=11, ray_offset=0.0)
    expected = 1.0 - 1.0 / distance**2
    geometric = (1.0 - inradius**2) / distance**2
    np.testing.assert_allclose(
        acc.mean(),
        expected,
        rtol=0,
        atol=_tolerance(expected, SAMPLES, RECEIVERS) + geometric,
        err_msg=f"sphere at d/R={distance}: 1 - R^2/d^2",
    )


@pytest.fixture(scope="module")
def small_scene():
    """A sphere resting just above a plane; receivers at every vertex with their vertex normals."""
    sphere, sphere_tris, _, sphere_normals = _sphere(0.5, subdivisions=3, center=(0.0, 0.0, 0.52))
    x = np.linspace(-1.5, 1.5, 25)
    gx, gy = np.meshgrid(x, x, indexing="ij")
    plane = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1).astype(np.float32)
    idx = np.arange(gx.size).reshape(gx.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    plane_tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    points = np.vstack([sphere, plane])
    tris = np.vstack([sphere_tris, plane_tris + len(sphere)]).astype(np.int32)
    normals = np.vstack([sphere_normals, np.tile(np.float32([0, 0, 1]), (len(plane), 1))])
    return points, tris, points.copy(), normals


@pytest.mark.parametrize("stepped", [False, True])
@pytest.mark.parametrize("samples", [1, 7, 64])
def test_same_rays_as_the_warp_tracer(embree, small_scene, samples, stepped):
    from warp_ao.raytrace import RayTracer

    points, tris, pos, nrm = small_scene
    # With steps, both move every origin the same way along them as well as along the normal.
    steps = np.random.default_rng(11).normal(size=pos.shape).astype(np.float32) if stepped else None
    options = dict(samples=samples, seed=5, workers=2, ray_offset=0.01, receiver_steps=steps)
    warp_acc, warp_bent = RayTracer(points, tris).accessibility(pos, nrm, **options)
    acc, bent = embree.EmbreeTracer(points, tris).accessibility(pos, nrm, **options)
    # Same seed, same rays: only rays grazing an edge may go the other way (rounding), one in a few hundred.
    differ = np.abs(acc - warp_acc) > 1e-6
    assert differ.mean() <= 0.01, f"{differ.sum()} of {len(acc)} receivers differ from the Warp tracer"
    same = ~differ
    np.testing.assert_allclose(
        bent[same], warp_bent[same], atol=2e-5, err_msg="bent normals of identical ray sets differ"
    )


def test_agrees_with_the_warp_tracer_statistically(embree, small_scene):
    from warp_ao.raytrace import RayTracer

    points, tris, pos, nrm = small_scene
    warp_acc, _ = RayTracer(points, tris).accessibility(pos, nrm, samples=SAMPLES, seed=1)
    acc, _ = embree.EmbreeTracer(points, tris).accessibility(pos, nrm, samples=SAMPLES, seed=2)
    # Independent seeds: the per-receiver differences have variance <= 2 a(1-a)/N each.
    mean_a = float(warp_acc.mean())
    tol = 4.0 * math.sqrt(2.0 * mean_a * (1.0 - mean_a) / (SAMPLES * len(acc)))
    np.testing.assert_allclose(acc.mean(), warp_acc.mean(), rtol=0, atol=tol, err_msg="mean accessibility")
    assert np.abs(acc - warp_acc).max() < 8.0 * math.sqrt(0.25 * 2.0 / SAMPLES), "a receiver is far off"
    assert 0.3 < mean_a < 0.95, "the scene should be partly occluded"


def test_workers_and_chunks_do_not_change_results(embree, small_scene, monkeypatch):
    points, tris, pos, nrm = small_scene
    tracer = embree.EmbreeTracer(points, tris)
    reference = tracer.accessibility(pos, nrm, samples=16, seed=9, workers=1)
    monkeypatch.setattr(embree, "_MIN_RAYS", 7)
    monkeypatch.setattr(embree, "_RAYS_PER_CHUNK", 100)
    for workers in (1, 3):
        got = tracer.accessibility(pos, nrm, samples=16, seed=9, workers=workers)
        np.testing.assert_array_equal(got[0], reference[0], err_msg=f"accessibility, workers={workers}")
        np.testing.assert_allclose(got[1], reference[1], atol=1e-6, err_msg=f"bent normals, workers={workers}")


def test_update_matches_a_fresh_tracer(embree, small_scene):
    points, tris, pos, nrm = small_scene
    moved = points.copy()
    moved[: len(points) // 3] += np.float32([0.1, -0.05, 0.2])
    tracer = embree.EmbreeTracer(points, tris)
    tracer.update(moved)
    assert tracer.stats["builds"] == 2
    got = tracer.accessibility(pos, nrm, samples=8, seed=4)
    fresh = embree.EmbreeTracer(moved, tris).accessibility(pos, nrm, samples=8, seed=4)
    np.testing.assert_array_equal(got[0], fresh[0], err_msg="update() left the old geometry")
    with pytest.raises(InputError, match="points"):
        tracer.update(moved[:-1])


def test_closed_box_is_fully_occluded(embree):
    box = trimesh.creation.box(extents=[2.0, 3.0, 1.5])
    rng = np.random.default_rng(0)
    pos = rng.uniform([-0.9, -1.4, -0.7], [0.9, 1.4, 0.7], size=(400, 3)).astype(np.float32)
    nrm = rng.normal(size=(400, 3)).astype(np.float32)
    acc, bent = embree.EmbreeTracer(box.vertices, box.faces).accessibility(pos, nrm, samples=SAMPLES, seed=29)
    np.testing.assert_array_equal(acc, 0.0, err_msg="a ray escaped a closed box")
    unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    np.testing.assert_allclose(bent, unit, atol=1e-6, err_msg="fully occluded: bent normal falls back to n")


def test_degenerate_inputs(embree):
    points, tris = _disk(1.0, 1.0)
    tracer = embree.EmbreeTracer(points, tris)
    pos = np.zeros((3, 3), np.float32)
    nrm = np.float32([[0, 0, 1], [0, 0, 0], [0, 0, 1]])
    acc, bent = tracer.accessibility(pos, nrm, samples=32, seed=0)
    assert acc[1] == 1.0 and np.all(bent[1] == 0.0), "a zero normal is open with a zero bent normal"
    from warp_ao.raytrace import RayTracer

    warp_acc, warp_bent = RayTracer(points, tris).accessibility(pos, nrm, samples=32, seed=0)
    # Receivers keep the streams of their own indices around a skipped one, as in the Warp tracer.
    np.testing.assert_array_equal(acc, warp_acc, err_msg="around a zero normal")
    np.testing.assert_allclose(bent, warp_bent, atol=1e-5, err_msg="bent normals around a zero normal")
    empty = tracer.accessibility(np.zeros((0, 3)), np.zeros((0, 3)), samples=4)
    assert empty[0].shape == (0,) and empty[1].shape == (0, 3)
    open_acc, open_bent = embree.EmbreeTracer(points, np.zeros((0, 3), np.int32)).accessibility(pos, nrm * 2)
    np.testing.assert_array_equal(open_acc, 1.0)
    np.testing.assert_allclose(open_bent, nrm, err_msg="no occluders: bent normal = unit normal")
    with pytest.raises(InputError, match="samples"):
        tracer.accessibility(pos, nrm, samples=0)
    with pytest.raises(InputError, match="receiver_normals"):
        tracer.accessibility(pos, nrm[:2])
    with pytest.raises(InputError, match="triangle indices"):
        embree.EmbreeTracer(points, tris + 1000)

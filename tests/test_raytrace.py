"""Ray-traced accessibility against closed forms.

Accessibility ``a = 1 - (1/pi) * integral of V(w) cos(theta) dw`` is the unoccluded fraction of cosine-weighted
rays. With ``N`` rays per receiver its standard error is at most ``sqrt(a(1-a)/N)`` (less with stratification);
the analytic cases average ``K`` independent receivers (distinct indices draw independent random shifts), so the
tolerance is ``4 * sqrt(a(1-a)/(N*K))`` plus a bound on the error of the triangulated geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from warp_ao.raytrace import RayTracer, raytrace_accessibility, stratification_rows

SAMPLES = 256
RECEIVERS = 512


def _statistical_tolerance(a: float, samples: int, receivers: int) -> float:
    return 4.0 * math.sqrt(a * (1.0 - a) / (samples * receivers))


def _copies(position, normal, count=RECEIVERS):
    p = np.tile(np.asarray(position, np.float32), (count, 1))
    n = np.tile(np.asarray(normal, np.float32), (count, 1))
    return p, n


def _assert_symmetric_bent_normals(bent, err_msg):
    """Bent normals of an occluder symmetric about the +z normal: unit, and their mean lies on +z.

    Each receiver's bent normal is noisy (few open rays near the horizon when occlusion is strong), so the mean's
    x and y are checked against 4 standard errors of the receivers' own spread.
    """
    np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-5, err_msg=f"{err_msg}: not unit")
    b = bent.astype(np.float64)
    standard_error = b.std(axis=0) / math.sqrt(len(b))
    np.testing.assert_array_less(np.abs(b.mean(axis=0)[:2]), 4.0 * standard_error[:2] + 1e-6, err_msg=err_msg)
    assert b[:, 2].mean() > 0.0, err_msg


def _disk(radius, height, segments=256, flip=False):
    """Regular polygon inscribed in a circle of ``radius`` at z = ``height``, fanned from its centre.

    Default winding faces -z (towards the origin); ``flip`` reverses it.
    """
    phi = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    rim = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(segments, height)], axis=1)
    points = np.vstack([[0.0, 0.0, height], rim]).astype(np.float32)
    i = np.arange(segments)
    tris = np.stack([np.zeros(segments, int), (i + 1) % segments + 1, i + 1], axis=1)
    if flip:
        tris = tris[:, [0, 2, 1]]
    return points, tris.astype(np.int32)


def _disk_accessibility(radius, height):
    return height**2 / (radius**2 + height**2)


def _sphere(radius, subdivisions=5):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    points = np.asarray(s.vertices, np.float32)
    tris = np.asarray(s.faces, np.int32)
    # Faceted sphere: its silhouette lies between the face-plane inradius and the circumradius.
    a, b, c = (points[tris[:, k]].astype(np.float64) for k in range(3))
    face_n = np.cross(b - a, c - a)
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    inradius = float(np.abs(np.einsum("ij,ij->i", face_n, a)).min())
    return points, tris, inradius


def _plane_grid(size=2.0, cells=16):
    x = np.linspace(-size, size, cells + 1)
    gx, gy = np.meshgrid(x, x, indexing="ij")
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1).astype(np.float32)
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return points, tris.astype(np.int32)


def _unit_vector(theta):
    """Unit vector in the xz plane at angle ``theta`` from +z towards +x."""
    return np.array([math.sin(theta), 0.0, math.cos(theta)])


def _sphere_occlusion_quadrature(alpha, beta, steps=200_000):
    """Cosine-weighted occluded fraction of a cone (half-angle ``alpha``) whose axis is ``beta`` from the normal.

    Semi-analytic: in the receiver frame (normal +z, cone axis c in the xz plane), along each azimuth ``phi`` the
    great half-circle theta in [0, pi/2] meets the cap in one interval, ``|theta - theta0| < delta``, and the
    cosine-weighted measure of ``theta`` in [t0, t1] at that azimuth is ``(sin^2 t1 - sin^2 t0) / 2 dphi / pi``.
    """
    c = _unit_vector(beta)
    phi = (np.arange(steps) + 0.5) * (2.0 * np.pi / steps)
    horizontal = c[0] * np.cos(phi)  # dot(c, (cos phi, sin phi, 0))
    k = np.hypot(horizontal, c[2])
    theta0 = np.arctan2(horizontal, c[2])
    delta = np.arccos(np.clip(math.cos(alpha) / k, -1.0, 1.0))
    lo = np.clip(theta0 - delta, 0.0, np.pi / 2)
    hi = np.clip(theta0 + delta, 0.0, np.pi / 2)
    return float(np.mean(np.sin(hi) ** 2 - np.sin(lo) ** 2))


@pytest.mark.parametrize("radius_over_height", [0.25, 0.5, 1.0, 2.0, 4.0, 10.0])
def test_parallel_disk(radius_over_height):
    height = 1.0
    radius = radius_over_height * height
    points, tris = _disk(radius, height)
    pos, nrm = _copies([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    acc, bent = raytrace_accessibility(points, tris, pos, nrm, samples=SAMPLES, seed=3, ray_offset=0.0)
    expected = _disk_accessibility(radius, height)
    # The inscribed 256-gon hides a little less than the circle.
    geometric = _disk_accessibility(radius * math.cos(math.pi / 256), height) - expected
    tol = _statistical_tolerance(expected, SAMPLES, RECEIVERS) + geometric
    np.testing.assert_allclose(
        acc.mean(), expected, rtol=0, atol=tol, err_msg=f"disk R/h={radius_over_height}: h^2/(R^2+h^2)"
    )
    # By symmetry the open directions average to the normal.
    _assert_symmetric_bent_normals(bent, "disk bent normal")


@pytest.mark.parametrize("radius_over_height", [0.5, 2.0])
def test_back_faces_occlude(radius_over_height):
    radius = radius_over_height
    front = _disk(radius, 1.0)
    back = _disk(radius, 1.0, flip=True)
    pos, nrm = _copies([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    acc_front, _ = raytrace_accessibility(*front, pos, nrm, samples=SAMPLES, seed=5, ray_offset=0.0)
    acc_back, _ = raytrace_accessibility(*back, pos, nrm, samples=SAMPLES, seed=5, ray_offset=0.0)
    # Same rays against the same triangles, only the winding differs: the same rays must be blocked (up to rays
    # grazing a shared edge, where rounding may differ; allow one ray in a thousand).
    np.testing.assert_allclose(acc_back.mean(), acc_front.mean(), rtol=0, atol=1e-3, err_msg="winding changed AO")
    expected = _disk_accessibility(radius, 1.0)
    tol = _statistical_tolerance(expected, SAMPLES, RECEIVERS) + 1e-4
    np.testing.assert_allclose(acc_back.mean(), expected, rtol=0, atol=tol, err_msg="back-facing disk")


@pytest.fixture(scope="module")
def unit_sphere():
    return _sphere(1.0)


@pytest.mark.parametrize("distance", [1.25, 2.0, 4.0, 10.0])
def test_sphere_facing(unit_sphere, distance):
    points, tris, inradius = unit_sphere
    pos, nrm = _copies([0.0, 0.0, -distance], [0.0, 0.0, 1.0])
    acc, bent = raytrace_accessibility(points, tris, pos, nrm, samples=SAMPLES, seed=11, ray_offset=0.0)
    expected = 1.0 - 1.0 / distance**2
    geometric = (1.0 - inradius**2) / distance**2
    tol = _statistical_tolerance(expected, SAMPLES, RECEIVERS) + geometric
    np.testing.assert_allclose(acc.mean(), expected, rtol=0, atol=tol, err_msg=f"sphere at d/R={distance}")
    _assert_symmetric_bent_normals(bent, "sphere bent normal")


@pytest.mark.parametrize(
    ("alpha", "beta"),
    [(0.3, 0.0), (0.3, 0.5), (0.3, 1.2), (0.6, 0.9), (0.6, 1.3), (0.6, 1.9), (1.0, 0.4), (1.0, 1.5)],
)
def test_sphere_quadrature_reference(alpha, beta):
    """The quadrature used for tilted receivers matches the closed forms where they exist."""
    got = _sphere_occlusion_quadrature(alpha, beta)
    if alpha + beta <= math.pi / 2:
        # Cap wholly above the horizon: sin^2(alpha) cos(beta).
        np.testing.assert_allclose(got, math.sin(alpha) ** 2 * math.cos(beta), atol=1e-8, err_msg="unclipped cap")
    if beta >= math.pi / 2 + alpha:
        np.testing.assert_allclose(got, 0.0, atol=1e-12, err_msg="cap below horizon")
    assert 0.0 <= got <= math.sin(alpha) ** 2 + 1e-12


@pytest.mark.parametrize("distance", [1.25, 2.0, 4.0])
@pytest.mark.parametrize("tilt_degrees", [20.0, 50.0, 80.0, 100.0])
def test_sphere_tilted(unit_sphere, distance, tilt_degrees):
    points, tris, inradius = unit_sphere
    alpha = math.asin(1.0 / distance)
    beta = math.radians(tilt_degrees)
    # Receiver on -z looking at the centre (+z), normal tilted by beta away from it.
    pos, nrm = _copies([0.0, 0.0, -distance], _unit_vector(beta))
    acc, _ = raytrace_accessibility(points, tris, pos, nrm, samples=SAMPLES, seed=13, ray_offset=0.0)
    expected = 1.0 - _sphere_occlusion_quadrature(alpha, beta)
    if alpha + beta <= math.pi / 2:
        np.testing.assert_allclose(expected, 1.0 - math.sin(alpha) ** 2 * math.cos(beta), atol=1e-8)
    geometric = (1.0 - inradius**2) / distance**2
    tol = _statistical_tolerance(expected, SAMPLES, RECEIVERS) + geometric
    np.testing.assert_allclose(
        acc.mean(), expected, rtol=0, atol=tol, err_msg=f"tilted sphere d/R={distance} tilt={tilt_degrees}"
    )


@pytest.mark.parametrize("samples", [1, 2, 7, 37, 200, 1000])
def test_any_sample_count_is_unbiased(unit_sphere, samples):
    points, tris, inradius = unit_sphere
    distance = 2.0
    receivers = 4096
    pos, nrm = _copies([0.0, 0.0, -distance], [0.0, 0.0, 1.0], count=receivers)
    acc, _ = raytrace_accessibility(points, tris, pos, nrm, samples=samples, seed=17, ray_offset=0.0)
    expected = 1.0 - 1.0 / distance**2
    tol = _statistical_tolerance(expected, samples, receivers) + (1.0 - inradius**2) / distance**2
    np.testing.assert_allclose(acc.mean(), expected, rtol=0, atol=tol, err_msg=f"samples={samples}")


def test_stratification_reduces_noise(unit_sphere):
    points, tris, _ = unit_sphere
    pos, nrm = _copies([0.0, 0.0, -2.0], [0.0, 0.0, 1.0])
    acc, _ = raytrace_accessibility(points, tris, pos, nrm, samples=SAMPLES, seed=19, ray_offset=0.0)
    independent = math.sqrt(0.75 * 0.25 / SAMPLES)
    assert acc.std() < 0.6 * independent, f"per-receiver std {acc.std():.4f} vs unstratified {independent:.4f}"
    assert stratification_rows(256) == 16 and stratification_rows(200) == 14 and stratification_rows(1) == 1


def test_half_space_wall_bent_normal():
    """A wall x = 0.01 hides every direction with w_x > 0: a = 1/2, bent normal normalise(-4/(3 pi), 0, 2/3)."""
    e = 100.0
    points = np.array([[0.01, -e, -e], [0.01, e, -e], [0.01, e, e], [0.01, -e, e]], np.float32)
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    pos, nrm = _copies([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    acc, bent = raytrace_accessibility(points, tris, pos, nrm, samples=SAMPLES, seed=23)
    np.testing.assert_allclose(
        acc.mean(), 0.5, rtol=0, atol=_statistical_tolerance(0.5, SAMPLES, RECEIVERS), err_msg="wall"
    )
    expected = np.array([-4.0 / (3.0 * math.pi), 0.0, 2.0 / 3.0])
    expected /= np.linalg.norm(expected)
    np.testing.assert_allclose(np.linalg.norm(bent, axis=1), 1.0, atol=1e-5, err_msg="bent normals are unit")
    # The mean open direction's per-receiver noise is ~0.3/sqrt(N/2); its mean over receivers is far tighter.
    np.testing.assert_allclose(bent.mean(axis=0), expected, atol=0.01, err_msg="wall bent normal")


def test_closed_box_is_fully_occluded():
    box = trimesh.creation.box(extents=[2.0, 3.0, 1.5])
    rng = np.random.default_rng(0)
    pos = rng.uniform([-0.9, -1.4, -0.7], [0.9, 1.4, 0.7], size=(400, 3)).astype(np.float32)
    nrm = rng.normal(size=(400, 3)).astype(np.float32)
    acc, bent = raytrace_accessibility(box.vertices, box.faces, pos, nrm, samples=SAMPLES, seed=29)
    np.testing.assert_array_equal(acc, 0.0, err_msg="a ray escaped a closed box")
    unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    np.testing.assert_allclose(bent, unit, atol=1e-6, err_msg="fully occluded: bent normal falls back to n")


def test_receivers_on_a_lone_plane_are_open():
    points, tris = _plane_grid()
    # Receivers at the grid's own vertices (shared by up to six triangles) and at random points on it, facing up
    # and down: the default origin offset must keep every ray clear of the plane.
    rng = np.random.default_rng(1)
    random_points = np.column_stack([rng.uniform(-1.9, 1.9, (300, 2)), np.zeros(300)]).astype(np.float32)
    pos = np.vstack([points, random_points])
    up = np.tile(np.float32([0.0, 0.0, 1.0]), (len(pos), 1))
    for normals in (up, -up):
        acc, bent = raytrace_accessibility(points, tris, pos, normals, samples=SAMPLES, seed=31)
        np.testing.assert_array_equal(acc, 1.0, err_msg="a ray hit the plane its receiver lies on")
        np.testing.assert_allclose(bent.mean(axis=0), normals[0], atol=1e-3, err_msg="open bent normal")


def test_degenerate_inputs():
    points, tris = _disk(1.0, 1.0)
    pos = np.zeros((3, 3), np.float32)
    nrm = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], np.float32)
    acc, bent = raytrace_accessibility(points, tris, pos, nrm, samples=64, ray_offset=0.0)
    assert acc[0] == 1.0 and np.all(bent[0] == 0.0), "zero normal: open, zero bent normal"
    assert acc[1] < 1.0 and acc[2] > 0.0
    empty = RayTracer(points, np.zeros((0, 3), np.int32))
    acc, bent = empty.accessibility(pos, nrm * 2.0)
    np.testing.assert_array_equal(acc, 1.0)
    np.testing.assert_allclose(bent[1:], nrm[1:], err_msg="no triangles: bent normal = n")
    acc, bent = RayTracer(points, tris).accessibility(np.zeros((0, 3)), np.zeros((0, 3)))
    assert acc.shape == (0,) and bent.shape == (0, 3)


@pytest.fixture(scope="module")
def occluded_scene():
    """Two interpenetrating spheres and a floor; receivers at their vertices with outward normals."""
    a = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    floor_points, floor_tris = _plane_grid(size=4.0, cells=8)
    floor_points[:, 2] -= 1.0
    points = np.vstack([a.vertices, b.vertices + [1.2, 0.3, -0.2], floor_points]).astype(np.float32)
    tris = np.vstack([a.faces, b.faces + len(a.vertices), floor_tris + len(a.vertices) + len(b.vertices)])
    sphere_count = len(a.vertices) + len(b.vertices)
    # Icosphere vertices lie on the sphere: the outward normal is the normalised position.
    normals = np.vstack([a.vertices / 1.0, b.vertices / 0.7]).astype(np.float32)
    return points, tris.astype(np.int32), points[:sphere_count], normals


def test_seed_determinism(occluded_scene):
    points, tris, pos, nrm = occluded_scene
    tracer = RayTracer(points, tris)
    a0, b0 = tracer.accessibility(pos, nrm, samples=64, seed=7)
    a1, b1 = tracer.accessibility(pos, nrm, samples=64, seed=7)
    np.testing.assert_array_equal(a0, a1, err_msg="same seed, different accessibility")
    np.testing.assert_array_equal(b0, b1, err_msg="same seed, different bent normals")
    a2, _ = tracer.accessibility(pos, nrm, samples=64, seed=8)
    assert not np.array_equal(a0, a2), "different seeds gave identical noise"
    assert 0.2 < a0.mean() < 0.95, "scene should be partly occluded"
    # Statistically equal: the mean over receivers agrees within the independent-ray bound.
    tol = 4.0 * math.sqrt(float(np.mean(a0 * (1 - a0))) / (64 * len(a0)) * 2.0)
    np.testing.assert_allclose(a2.mean(), a0.mean(), rtol=0, atol=tol, err_msg="seeds disagree on the mean")
    a_hi, _ = tracer.accessibility(pos, nrm, samples=1024, seed=9)
    per_receiver = 4.0 * np.sqrt(a_hi * (1 - a_hi) / 64 + 1.0 / 1024)
    assert np.mean(np.abs(a0 - a_hi) <= per_receiver) > 0.99, "64-ray estimate far from the 1024-ray one"


@pytest.mark.parametrize("workers", [2, 3])
def test_threads_match_single_thread(occluded_scene, workers):
    points, tris, pos, nrm = occluded_scene
    tracer = RayTracer(points, tris)
    a1, b1 = tracer.accessibility(pos, nrm, samples=64, seed=3, workers=1)
    an, bn = tracer.accessibility(pos, nrm, samples=64, seed=3, workers=workers)
    np.testing.assert_array_equal(an, a1, err_msg=f"workers={workers} changed accessibility")
    np.testing.assert_array_equal(bn, b1, err_msg=f"workers={workers} changed bent normals")


def test_update_refit_and_rebuild_agree(occluded_scene):
    points, tris, pos, nrm = occluded_scene
    rng = np.random.default_rng(2)
    refit = RayTracer(points, tris, rebuild=False)
    rebuild = RayTracer(points, tris, rebuild=True)
    auto = RayTracer(points, tris, rebuild="auto")
    shift = np.zeros_like(points)
    shift[: len(pos)] = [0.5, -0.4, 0.3]  # move the spheres relative to the floor (12% of the diagonal)
    for step, moved in enumerate([points + 1e-3 * rng.normal(size=points.shape), points + shift]):
        moved = moved.astype(np.float32)
        fresh = RayTracer(moved, tris)
        expected = fresh.accessibility(moved[: len(pos)], nrm, samples=32, seed=1)
        for tracer in (refit, rebuild, auto):
            tracer.update(moved)
            got = tracer.accessibility(moved[: len(pos)], nrm, samples=32, seed=1)
            np.testing.assert_array_equal(got[0], expected[0], err_msg=f"update step {step}, {tracer.rebuild=}")
        assert auto.stats["builds"] == 1 + step, "auto: refit small drift, rebuild large drift"
    assert refit.stats["builds"] == 1 and refit.stats["refits"] == 2
    assert rebuild.stats["builds"] == 3
    with pytest.raises(ValueError):
        refit.update(points[:-1])


def test_receiver_steps_move_the_origins(occluded_scene):
    """``receiver_steps`` moves each origin ``ray_offset`` along it: the same as tracing from positions moved there,
    and a shape that does not match the receivers is an input error."""
    from warp_ao.scene import InputError

    points, triangles, positions, normals = occluded_scene
    tracer = RayTracer(points, triangles)
    steps = np.random.default_rng(4).normal(size=positions.shape).astype(np.float32)
    offset = 0.05
    stepped, _ = tracer.accessibility(positions, normals, samples=64, seed=2, ray_offset=offset, receiver_steps=steps)
    moved, _ = tracer.accessibility(positions + offset * steps, normals, samples=64, seed=2, ray_offset=offset)
    np.testing.assert_array_equal(stepped, moved)
    with pytest.raises(InputError, match="receiver_steps"):
        tracer.accessibility(positions, normals, samples=4, receiver_steps=steps[:-1])

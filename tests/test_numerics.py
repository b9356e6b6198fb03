"""Numerical robustness: degenerate and unusual input never gives NaN, inf or a crash, and scale does not matter."""

import numpy as np
import pytest

import warp_ao
from warp_ao.scenes import primitives


def finite_unit_interval(values):
    values = np.asarray(values)
    return np.isfinite(values).all() and values.min() >= 0.0 and values.max() <= 1.0


def sphere_and_plane():
    sphere = primitives.uv_sphere(0.5, (0.0, 0.55, 0.0), segments=16, rings=8)
    plane = primitives.grid_plane(3.0, 12)
    offset = len(sphere[0])
    points = np.concatenate([sphere[0], plane[0]])
    counts = np.concatenate([sphere[1], plane[1]])
    indices = np.concatenate([sphere[2], plane[2] + offset])
    return points, counts, indices


CASES = {
    "one triangle": (np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), [3], [0, 1, 2]),
    "zero-area triangle": (np.float32([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), [3], [0, 1, 2]),
    "repeated vertex in a face": (np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), [4], [0, 1, 1, 2]),
    "all points coincident": (np.zeros((4, 3), np.float32), [3, 3], [0, 1, 2, 1, 2, 3]),
    "unreferenced points": (np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [9, 9, 9]]), [3], [0, 1, 2]),
    "duplicate points": (
        np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0]]),
        [3, 3],
        [0, 1, 2, 3, 5, 4],
    ),
    # Three triangles sharing one edge (non-manifold), plus a fin at right angles.
    "non-manifold edge": (
        np.float32([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1], [0.5, 0, -1]]),
        [3, 3, 3, 3],
        [0, 1, 2, 1, 0, 3, 0, 1, 4, 0, 5, 1],
    ),
    "degenerate polygons (1 and 2 vertices)": (
        np.float32([[0, 0, 0], [1, 0, 0], [0, 1, 0]]),
        [1, 2, 3],
        [0, 0, 1, 0, 1, 2],
    ),
}


@pytest.mark.parametrize("method", ["disk", "raytrace"])
@pytest.mark.parametrize("case", list(CASES))
def test_degenerate_meshes_stay_finite(case, method):
    points, counts, indices = CASES[case]
    accessibility = warp_ao.ambient_occlusion(points, counts, indices, method=method, samples=16, passes=3)
    assert accessibility.shape == (len(points),)
    assert finite_unit_interval(accessibility), accessibility


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1.0, 1e2, 1e3])
def test_scale_invariance(scale):
    """Accessibility has no units: scaling the scene (metersPerUnit 0.01 or 1000 in effect) changes nothing."""
    import math

    points, counts, indices = sphere_and_plane()
    # Brute force is exactly invariant; the hierarchy's median splits may break coordinate ties differently once
    # rounded at another scale, which moves results within the hierarchy's own tolerance.
    reference = warp_ao.ambient_occlusion(points, counts, indices, refine=math.inf)
    scaled = warp_ao.ambient_occlusion(points * np.float32(scale), counts, indices, refine=math.inf)
    np.testing.assert_allclose(scaled, reference, atol=2e-4, err_msg=f"brute force at scale {scale}")
    default = warp_ao.ambient_occlusion(points * np.float32(scale), counts, indices)
    np.testing.assert_allclose(default, reference, atol=0.05, err_msg=f"hierarchy at scale {scale}")


@pytest.mark.parametrize("meters_per_unit", [0.01, 1000.0])
def test_meters_per_unit_does_not_matter(tmp_path, meters_per_unit):
    from pxr import Usd, UsdGeom

    mesh = sphere_and_plane()
    src = primitives.write_static_stage(tmp_path / "unit.usda", {"Scene": mesh}, meters_per_unit=meters_per_unit)
    out = tmp_path / "unit_ao.usda"
    warp_ao.bake(src, out)
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageMetersPerUnit(stage) == meters_per_unit
    baked = np.asarray(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Scene")).GetPrimvar("ao").Get(1))
    np.testing.assert_allclose(baked, warp_ao.ambient_occlusion(*mesh), atol=1e-6)


def test_far_from_origin():
    """10 km from the origin (in metres) gives the same result as at the origin."""
    points, counts, indices = sphere_and_plane()
    near = warp_ao.ambient_occlusion(points, counts, indices)
    far_points = points.astype(np.float64) + [10_000.0, 0.0, -10_000.0]
    # float32 input holds 10 km to about a millimetre; the bake recentres, the array API gets what it is given.
    far = warp_ao.ambient_occlusion(far_points.astype(np.float32), counts, indices)
    assert finite_unit_interval(far)
    np.testing.assert_allclose(far, near, atol=0.02)

"""The frame loop keeps its arrays on the device: no allocation after the first frame, and the only read-backs are
the finite-value check's one int and the primvars that writing needs (docs/device.md)."""

import numpy as np
import pytest
import warp as wp
from pxr import Gf, UsdGeom, Vt

from warp_ao.frames import FrameBaker
from warp_ao.scene import InputError
from warp_ao.scenes import primitives
from warp_ao.scenes.demo import write_demo
from warp_ao.usd.reader import StageReader


def _write_rigid(path) -> None:
    """A static ground, a ball moved by its transform and a ball whose points are time-sampled (the rigid batch)."""
    stage, _ = primitives.animated_stage(3, 24.0)
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(4.0, 6))
    points, counts, indices = primitives.uv_sphere(0.5, segments=8, rings=4)
    xform = UsdGeom.Xform.Define(stage, "/World/Mover")
    primitives.define_mesh(stage, "/World/Mover/Ball", points, counts, indices)
    op = xform.AddTranslateOp()
    sampled = primitives.define_mesh(stage, "/World/Sampled", points, counts, indices)
    for t in (1, 2, 3):
        op.Set(Gf.Vec3d(0.0, 1.6 - 0.2 * t, 0.0), t)
        sampled.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points + np.float32([1.2, 1.0 - 0.1 * t, 0.0])), t)
    primitives.export_stage(stage, path)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("residency")
    _write_rigid(folder / "rigid.usda")
    return {"skinned": write_demo(folder / "demo.usda", frames=3, detail=0.4), "rigid": folder / "rigid.usda"}


class _Counter:
    """Counts the CPU device's allocations and the arrays read back with ``wp.array.numpy`` (a device-to-host copy
    on a GPU) while it is active."""

    def __init__(self, monkeypatch):
        self.allocations, self.allocated_bytes, self.reads, self.read_bytes = 0, 0, 0, 0
        allocator = wp.get_device("cpu").default_allocator
        allocate, numpy = allocator.allocate, wp.array.numpy

        def counted_allocate(size):
            self.allocations += 1
            self.allocated_bytes += size
            return allocate(size)

        def counted_numpy(array):
            self.reads += 1
            self.read_bytes += array.capacity
            return numpy(array)

        monkeypatch.setattr(allocator, "allocate", counted_allocate)
        monkeypatch.setattr(wp.array, "numpy", counted_numpy)


@pytest.mark.parametrize(("scene", "method"), [("skinned", "disk"), ("rigid", "disk"), ("skinned", "raytrace")])
def test_later_frames_allocate_nothing_and_read_back_the_primvars_only(scenes, scene, method, monkeypatch):
    reader = StageReader(scenes[scene])
    baker = FrameBaker(reader.scene, method=method, samples=4, workers=1, grouping_pose=reader.grouping_pose())
    baker.primvars(reader.pose(1.0))
    with monkeypatch.context() as patch:
        counter = _Counter(patch)
        for t in (2.0, 3.0):
            baker.primvars(reader.pose(t))
    baker.close()
    receivers = sum(m.point_count for m in reader.scene.meshes if m.target)
    assert counter.allocations == 0, (counter.allocations, counter.allocated_bytes)
    if method == "raytrace":
        # The ray tracer still takes its receivers from the host (docs/device.md): the finite check, the points,
        # the elements' positions, normals and areas, the surface steps, then accessibility and bent normals.
        assert counter.reads == 2 * 8
        return
    # Per frame: the finite check's int32, then accessibility (float32) and bent normals (vec3) of every receiver.
    assert counter.reads == 2 * 3
    assert counter.read_bytes == 2 * (4 + 16 * receivers)


def _spoil_point(pose) -> None:
    points = pose.points[2].copy()  # the reader's arrays are read-only
    points[5, 2] = np.inf
    pose.points[2] = points


NON_FINITE = [
    ("skinned", "a NaN joint", lambda pose: pose.skinning_transforms[0].__setitem__((0, 3, 1), np.nan)),
    ("rigid", "a NaN mesh transform", lambda pose: pose.mesh_to_world[1].__setitem__((3, 0), np.nan)),
    ("rigid", "an infinite sampled point", _spoil_point),
]


@pytest.mark.parametrize(("scene", "case", "spoil"), NON_FINITE, ids=[c[1] for c in NON_FINITE])
def test_device_finite_check_names_the_first_bad_mesh(scenes, scene, case, spoil):
    """A pose whose deformed points are not finite raises the one-line InputError naming the first mesh whose points
    went bad, found on the device (the readers reject most such poses first: this one is spoiled after reading)."""
    reader = StageReader(scenes[scene])
    baker = FrameBaker(reader.scene, workers=1, grouping_pose=reader.grouping_pose())
    baker.frame(reader.pose(1.0))
    pose = reader.pose(2.0)
    spoil(pose)
    points = None
    with pytest.raises(InputError) as info:
        try:
            baker.frame(pose)
        finally:
            points = baker.geometry.host_points()
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    assert bad.size, case
    first = int(np.searchsorted(baker.geometry.mesh_vertex_start, bad[0], side="right") - 1)
    expected = f"mesh {reader.scene.meshes[first].path} has NaN or inf in its deformed points"
    assert str(info.value) == expected, case
    # The baker goes on with the next good pose.
    assert len(baker.frame(reader.pose(3.0))) == len(baker.target_meshes)
    baker.close()

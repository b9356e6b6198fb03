"""Preview renderer: pixel statistics of the demo, cameras, interpolations, animation and comparison output."""

from pathlib import Path

import numpy as np
import pytest

import warp_ao
from warp_ao.preview import (
    Camera,
    PreviewRenderer,
    background,
    frame_points,
    inferno,
    nice_ceiling,
    render_animation,
    render_frame,
    shade,
    to_uint8,
)
from warp_ao.scene import InputError, triangulate
from warp_ao.scenes.demo import write_demo

pytest.importorskip("PIL", reason="the preview writes images with Pillow")

WIDTH, HEIGHT = 160, 120
FRAME = 2.0  # the middle frame of a 3-frame demo: hands on the hips, the knee up


@pytest.fixture(scope="module")
def bakes(tmp_path_factory) -> dict[str, Path]:
    """The demo (3 frames, detail 0.5) baked with the disk method and with a 32-ray reference."""
    folder = tmp_path_factory.mktemp("preview")
    demo = write_demo(folder / "demo.usda", frames=3, detail=0.5)
    disk = folder / "demo.disk.usdc"
    reference = folder / "demo.ray.usdc"
    warp_ao.bake(demo, disk)
    warp_ao.bake(demo, reference, method="raytrace", samples=32)
    return {"input": demo, "disk": disk, "reference": reference, "folder": folder}


@pytest.fixture(scope="module")
def rays(bakes):
    """The disk bake and the reference ray cast at FRAME with the automatic camera."""
    renderer = PreviewRenderer(bakes["disk"], workers=2)
    points = renderer.points(FRAME)
    camera = renderer.camera(None, FRAME, points, WIDTH / HEIGHT)
    values, components = renderer.corner_values("ao", FRAME)
    ref_values, _ = renderer.corner_values("ao", FRAME, source=bakes["reference"])
    disk = renderer.cast(points, values, camera, WIDTH, HEIGHT, components=components)
    reference = renderer.cast(points, ref_values, camera, WIDTH, HEIGHT, components=components)
    return renderer, camera, disk, reference


def _figure_mask(image: np.ndarray) -> np.ndarray:
    """Pixels that differ from the background gradient (hit colours are neutral grey, the background is blue)."""
    return ~(image == to_uint8(background(*image.shape[:2]))).all(axis=-1)


def test_render_frame_covers_a_plausible_region(bakes):
    image = render_frame(bakes["disk"], frame=FRAME, width=WIDTH, height=HEIGHT, output=bakes["folder"] / "f.png")
    assert image.shape == (HEIGHT, WIDTH, 3) and image.dtype == np.uint8
    assert (bakes["folder"] / "f.png").stat().st_size > 0
    mask = _figure_mask(image)
    coverage = mask.mean()
    assert 0.15 < coverage < 0.9, f"figure and ground cover {coverage:.2f} of the image"
    # The automatic camera frames the animated figure: it touches the top of the image but not the corners.
    rows = np.flatnonzero(mask.any(axis=1))
    assert rows[0] < HEIGHT * 0.15, f"the head starts at row {rows[0]}"
    assert not mask[0, 0] and not mask[0, -1], "top corners should show the background"
    hit_grey = image[mask].astype(float)
    np.testing.assert_allclose(hit_grey[:, 0], hit_grey[:, 2], atol=0, err_msg="a scalar primvar shades grey")


def test_darker_pixels_where_ao_is_low(rays):
    _, _, disk, _ = rays
    grey = to_uint8(shade(disk))[..., 0].astype(float)
    ao = disk.scalar
    low = disk.hit & (ao < 0.5)
    high = disk.hit & (ao > 0.9)
    assert low.sum() > 20 and high.sum() > 20, f"{low.sum()} low and {high.sum()} high pixels"
    assert grey[low].mean() < 0.6 * grey[high].mean(), f"{grey[low].mean():.1f} vs {grey[high].mean():.1f}"
    # Each pixel's grey is its AO times (1 - 0.25) + 0.25 |cos|: never brighter than the AO, never below 3/4 of it.
    hit = disk.hit
    np.testing.assert_array_less(grey[hit] / 255.0, ao[hit] + 1.0 / 255.0 + 1e-6)
    np.testing.assert_array_less(0.75 * ao[hit] - 1.0 / 255.0 - 1e-6, grey[hit] / 255.0)


def test_disk_image_correlates_with_reference_image(rays):
    _, _, disk, reference = rays
    figure = disk.hit & np.isfinite(disk.scalar) & np.isfinite(reference.scalar)
    np.testing.assert_array_equal(disk.face, reference.face, err_msg="same geometry and camera, same hits")
    a = to_uint8(shade(disk))[..., 0][figure].astype(float)
    b = to_uint8(shade(reference))[..., 0][figure].astype(float)
    correlation = np.corrcoef(a, b)[0, 1]
    assert correlation > 0.85, f"correlation of the disk and ray-traced images is {correlation:.3f}"


def test_interpolation_is_barycentric_within_each_triangle(rays):
    renderer, camera, disk, _ = rays
    values, _ = renderer.corner_values("ao", FRAME)
    corners = values[:, 0].reshape(-1, 3)
    faces = disk.face[disk.hit]
    shown = disk.scalar[disk.hit]
    finite = np.isfinite(corners[faces]).all(axis=1)
    lo, hi = corners[faces].min(axis=1), corners[faces].max(axis=1)
    assert np.all((shown[finite] >= lo[finite] - 1e-5) & (shown[finite] <= hi[finite] + 1e-5))


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
@pytest.mark.parametrize("aspect", [4.0 / 3.0, 0.5])
def test_frame_points_sees_every_point(rng, up_axis, aspect):
    points = rng.normal(size=(500, 3)) * np.array([0.3, 1.0, 0.2]) + np.array([5.0, -2.0, 40.0])
    camera = frame_points(points, up_axis=up_axis, aspect=aspect, margin=1.1)
    half_w, half_h = camera.half_width, camera.half_height
    rel = points - camera.position
    right, up, back = camera.axes
    depth = -(rel @ back)
    assert np.all(depth > 0), "every point in front of the camera"
    x, y = (rel @ right) / depth / half_w, (rel @ up) / depth / half_h
    assert np.abs(x).max() <= 1.0 / 1.1 + 1e-9 and np.abs(y).max() <= 1.0 / 1.1 + 1e-9
    # Tight: the points touch the margin on one of the two axes.
    np.testing.assert_allclose(max(np.abs(x).max(), np.abs(y).max()), 1.0 / 1.1, rtol=1e-6)
    world_up = np.array([0.0, 1.0, 0.0]) if up_axis == "Y" else np.array([0.0, 0.0, 1.0])
    assert up @ world_up > 0.9, "the image's up is the stage's up"


def _camera_layer(bakes, name: str, *, translate, rotate_y: float) -> Path:
    """A layer over the disk bake with one UsdGeom.Camera (35 mm focal length)."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    path = bakes["folder"] / f"{name}.usda"
    stage = Usd.Stage.CreateNew(str(path))
    stage.GetRootLayer().subLayerPaths.append(bakes["disk"].name)
    camera = UsdGeom.Camera.Define(stage, Sdf.Path("/Cameras/Preview"))
    camera.AddTranslateOp().Set(Gf.Vec3d(*translate))
    camera.AddRotateYOp().Set(rotate_y)
    camera.CreateFocalLengthAttr(35.0)
    stage.GetRootLayer().Save()
    return path


def test_stage_camera_is_used(bakes):
    facing = _camera_layer(bakes, "camera_front", translate=(0.1, 1.24, 4.0), rotate_y=0.0)
    away = _camera_layer(bakes, "camera_away", translate=(0.1, 1.24, 4.0), rotate_y=180.0)
    image = render_frame(facing, frame=FRAME, width=WIDTH, height=HEIGHT)
    mask = _figure_mask(image)
    assert mask[HEIGHT // 2, WIDTH // 2], "the camera looks straight at the torso"
    assert not mask[HEIGHT // 2, 0], "and the torso does not fill the width"
    assert not _figure_mask(render_frame(away, frame=FRAME, width=WIDTH, height=HEIGHT)).any(), "looking away"
    auto = render_frame(facing, frame=FRAME, width=WIDTH, height=HEIGHT, camera="auto")
    assert not np.array_equal(auto, image), "camera='auto' ignores the stage camera"
    with pytest.raises(InputError, match="no camera"):
        render_frame(facing, frame=FRAME, width=WIDTH, height=HEIGHT, camera="/Cameras/Missing")


def test_uniform_constant_and_face_varying_primvars(bakes, rays):
    """A layer over the bake authors the Ground's AO as faceVarying, a uniform face id and a constant."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    renderer, camera, _, _ = rays
    path = bakes["folder"] / "interpolations.usda"
    stage = Usd.Stage.CreateNew(str(path))
    stage.GetRootLayer().subLayerPaths.append(bakes["disk"].name)
    ground = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground"))
    counts = np.asarray(ground.GetFaceVertexCountsAttr().Get())
    indices = np.asarray(ground.GetFaceVertexIndicesAttr().Get())
    api = UsdGeom.PrimvarsAPI(ground)
    ao = np.asarray(api.GetPrimvar("ao").Get(FRAME), dtype=np.float32)
    face_ids = (np.arange(len(counts)) / len(counts)).astype(np.float32)
    api.CreatePrimvar("aoCorners", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.faceVarying).Set(
        Vt.FloatArray.FromNumpy(ao[indices])
    )
    api.CreatePrimvar("faceId", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.uniform).Set(
        Vt.FloatArray.FromNumpy(face_ids)
    )
    api.CreatePrimvar("half", Sdf.ValueTypeNames.Float, UsdGeom.Tokens.constant).Set(0.5)
    stage.GetRootLayer().Save()

    layered = PreviewRenderer(path, workers=2)
    points = layered.points(FRAME)
    assert layered.scene.meshes[0].path == "/World/Ground", "the ground comes first in the concatenation"
    ground_tris = len(triangulate(counts, indices))

    def cast(name):
        values, components = layered.corner_values(name, FRAME)
        return layered.cast(points, values, camera, WIDTH, HEIGHT, components=components)

    vertex, corners, uniform, constant = cast("ao"), cast("aoCorners"), cast("faceId"), cast("half")
    on_ground = vertex.hit & (vertex.face < ground_tris)
    assert on_ground.sum() > 100
    np.testing.assert_allclose(corners.scalar[on_ground], vertex.scalar[on_ground], atol=1e-6, err_msg="faceVarying")
    face_of_triangle = triangulate(counts, np.repeat(np.arange(len(counts)), counts))[:, 0]
    expected = face_ids[face_of_triangle[uniform.face[on_ground]]]
    np.testing.assert_allclose(uniform.scalar[on_ground], expected, atol=1e-6, err_msg="uniform: the face's value")
    np.testing.assert_allclose(constant.scalar[on_ground], 0.5, atol=1e-6, err_msg="constant")
    assert np.isnan(constant.scalar[vertex.hit & ~on_ground]).all(), "meshes without the primvar have no data"


def test_missing_primvar_is_an_input_error(bakes):
    with pytest.raises(InputError, match="no primvars:nonexistent"):
        render_frame(bakes["disk"], frame=FRAME, width=32, height=24, primvar="nonexistent")
    with pytest.raises(InputError, match="must end in"):
        render_frame(bakes["disk"], frame=FRAME, width=32, height=24, output=bakes["folder"] / "x.usd")


def test_vector_primvar_renders_in_colour(bakes):
    image = render_frame(bakes["disk"], frame=FRAME, width=WIDTH, height=HEIGHT, primvar="bentNormal")
    figure = image[_figure_mask(image)].astype(float)
    assert np.abs(figure[:, 0] - figure[:, 1]).mean() > 10, "bent normals are shown as colours"


def test_compare_is_three_panels_wide(bakes):
    out = bakes["folder"] / "compare.png"
    image = render_frame(
        bakes["disk"], frame=FRAME, width=WIDTH, height=HEIGHT, reference=bakes["reference"], output=out
    )
    assert image.shape == (HEIGHT, 3 * WIDTH, 3)
    from PIL import Image

    with Image.open(out) as picture:
        assert picture.size == (3 * WIDTH, HEIGHT)
    # The heat map panel is not grey where the figure is.
    heat = image[:, 2 * WIDTH :][HEIGHT // 3 : 2 * HEIGHT // 3].astype(float)
    assert np.abs(heat[..., 0] - heat[..., 2]).max() > 30


def test_self_comparison_has_zero_error(bakes):
    image = render_frame(
        bakes["disk"], frame=FRAME, width=WIDTH, height=HEIGHT, reference=bakes["disk"], error_scale=0.1, labels=False
    )
    heat = image[:, 2 * WIDTH :]
    figure = _figure_mask(heat)
    np.testing.assert_array_equal(heat[figure], np.broadcast_to(to_uint8(inferno(np.zeros(1)))[0], heat[figure].shape))


def test_animation_gif_has_every_frame(bakes):
    from PIL import Image

    out = render_animation(bakes["disk"], bakes["folder"] / "anim.gif", width=80, height=60, fps=12)
    with Image.open(out) as gif:
        assert gif.n_frames == 3 and gif.size == (80, 60)
        assert gif.info["duration"] == 80, "GIF delays are whole centiseconds: 1/12 s is 80 ms"
    with pytest.raises(InputError, match="must end in"):
        render_animation(bakes["disk"], bakes["folder"] / "anim.avi", width=80, height=60)


def test_animation_video(bakes):
    iio = pytest.importorskip("imageio.v3")
    pytest.importorskip("imageio_ffmpeg")
    out = render_animation(bakes["disk"], bakes["folder"] / "anim.mp4", width=81, height=61, frames="1:2")
    frames = iio.imread(out, plugin="FFMPEG")
    assert frames.shape[0] == 2 and frames.shape[1:3] == (62, 82), "padded to even dimensions"


@pytest.mark.parametrize(
    ("x", "expected"), [(0.013, 0.02), (0.02, 0.02), (0.021, 0.025), (0.3, 0.5), (0.7, 1.0), (1.0, 1.0), (3.1, 5.0)]
)
def test_nice_ceiling(x, expected):
    np.testing.assert_allclose(nice_ceiling(x), expected, rtol=1e-12, err_msg=f"nice_ceiling({x})")


def test_camera_window_fits_inside_the_image():
    camera = Camera(np.zeros(3), np.eye(3), 0.5, 0.5)
    np.testing.assert_allclose(camera.window(200, 100), (1.0, 0.5), err_msg="wide image widens the window")
    np.testing.assert_allclose(camera.window(100, 200), (0.5, 1.0), err_msg="tall image heightens the window")

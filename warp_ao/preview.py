"""Preview images of a baked stage: the deformed meshes at a frame, shaded by a baked primvar, by Warp ray casting.

usd-core ships no usdview, so ``warp-ao preview`` renders its own pictures. A baked output sublayers its input, so
the composed stage has the geometry: :class:`warp_ao.usd.reader.StageReader` and
:class:`warp_ao.geometry.SceneGeometry` pose it exactly as the baker did, a ``wp.Mesh`` BVH (kept by
:class:`warp_ao.raytrace.RayTracer`) holds every triangle, and one primary ray per (sub)pixel
(:mod:`warp_ao.kernels.render`) finds the hit triangle and interpolates the primvar there barycentrically.

Shading: a scalar primvar in [0, 1] (``ao``) is the grey level, times ``(1 - lambert) + lambert * |cos|`` of the
view ray and the smooth normal, so that shapes read without hiding the value; normals (``bentNormal``) are shown
as ``0.5 + 0.5 n`` colours, colours (``displayColor``) as they are. Misses show a blue-grey gradient; meshes
without the primvar are tinted purple. The comparison image puts baked | reference | ``|baked - reference|``
(inferno colour map with a scale bar) side by side.

Camera: a ``UsdGeom.Camera`` of the stage (the first one, or one named by path), or an automatic one framing the
animated meshes (all meshes when none is animated), seen from the front, a little above and to the side for the
stage's up axis. Image files are written with Pillow (PNG, GIF) and videos with imageio (``pip install
warp-ao[preview]``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from warp_ao.geometry import SceneGeometry
from warp_ao.kernels import render as render_kernels
from warp_ao.parallel import default_workers, run_sharded
from warp_ao.scene import InputError, triangulate

INSTALL_HINT = "pip install warp-ao[preview]"
"""What to install for image and video output."""

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
ANIMATION_EXTENSIONS = (".gif", ".png")
VIDEO_EXTENSIONS = (".mp4", ".mov", ".mkv")
"""Containers written as H.264 through imageio's FFMPEG plugin (imageio-ffmpeg bundles the ffmpeg binary)."""

BACKGROUND_TOP = np.array([0.33, 0.38, 0.47])
BACKGROUND_BOTTOM = np.array([0.17, 0.20, 0.26])
NO_DATA = np.array([0.55, 0.30, 0.55])
"""Colour of a hit on a mesh that has no value of the primvar."""

# Inferno (matplotlib's perceptually uniform map), sampled at 9 evenly spaced points; interpolated linearly.
_INFERNO = np.array(
    [
        [0.001, 0.000, 0.014],
        [0.110, 0.047, 0.288],
        [0.316, 0.071, 0.485],
        [0.513, 0.130, 0.480],
        [0.709, 0.212, 0.378],
        [0.878, 0.338, 0.243],
        [0.975, 0.538, 0.037],
        [0.977, 0.766, 0.161],
        [0.988, 0.998, 0.645],
    ]
)

# Primary rays per launch are at least this many rows; bands are traced by a pool of threads on CPU.
_MIN_BAND_ROWS = 8


def _pillow():
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError:
        raise InputError(f"image output needs Pillow: {INSTALL_HINT}") from None
    return Image, ImageDraw, ImageFont


@dataclass
class Camera:
    """A pinhole or orthographic camera in world units, USD conventions (looks along its -Z, +Y up).

    Attributes:
        position: Eye (perspective) or centre of the image plane (orthographic), world units, float64, shape [3].
        axes: Unit camera axes in world space as rows (+X right, +Y up, +Z back), float64, shape [3, 3].
        half_width: Half width of the window: the tangent of the horizontal half angle (perspective) or half the
            visible width in world units (orthographic).
        half_height: Half height of the window, likewise.
        orthographic: Parallel projection.
        offset: Window centre offset along +X and +Y, in the units of ``half_width``.
        path: The USD camera's prim path, or None for an automatic camera.
    """

    position: np.ndarray
    axes: np.ndarray
    half_width: float
    half_height: float
    orthographic: bool = False
    offset: tuple[float, float] = (0.0, 0.0)
    path: str | None = None

    def window(self, width: int, height: int) -> tuple[float, float]:
        """Half extents conformed to the image aspect ratio by fitting the window inside the image (as usdview's
        "fit" mode): the other extent grows."""
        aspect = width / height
        half_w, half_h = self.half_width, self.half_height
        if aspect > half_w / half_h:
            half_w = half_h * aspect
        else:
            half_h = half_w / aspect
        return half_w, half_h

    @classmethod
    def from_usd(cls, sample) -> Camera:
        """From a :class:`warp_ao.usd.baked.CameraSample` (aperture and focal length in tenths of a scene unit)."""
        matrix = np.asarray(sample.transform, dtype=np.float64)
        axes = matrix[:3, :3] / np.linalg.norm(matrix[:3, :3], axis=1, keepdims=True)
        if sample.orthographic:
            unit = 0.1  # Gf.Camera.APERTURE_UNIT: apertures are tenths of a scene unit
            half_w, half_h = 0.5 * sample.horizontal_aperture * unit, 0.5 * sample.vertical_aperture * unit
            offset = (sample.horizontal_offset * unit, sample.vertical_offset * unit)
        else:
            focal = sample.focal_length
            half_w, half_h = 0.5 * sample.horizontal_aperture / focal, 0.5 * sample.vertical_aperture / focal
            offset = (sample.horizontal_offset / focal, sample.vertical_offset / focal)
        return cls(matrix[3, :3].copy(), axes, half_w, half_h, sample.orthographic, offset, sample.path)


def view_direction(up_axis: str) -> tuple[np.ndarray, np.ndarray]:
    """The automatic camera's direction from the target to the eye, and the world up vector.

    Front is +Z for a Y-up stage and -Y for a Z-up stage; the eye sits to the front, a little above and right.
    """
    if up_axis.upper() == "Z":
        return np.array([0.45, -1.0, 0.3]), np.array([0.0, 0.0, 1.0])
    return np.array([0.45, 0.3, 1.0]), np.array([0.0, 1.0, 0.0])


def frame_points(
    points: np.ndarray,
    *,
    up_axis: str = "Y",
    aspect: float = 4.0 / 3.0,
    vertical_fov: float = 30.0,
    margin: float = 1.08,
) -> Camera:
    """A perspective camera that sees every point, looking at their bounding-box centre.

    Args:
        points: World points to frame, shape [N, 3].
        up_axis: The stage's up axis, ``"Y"`` or ``"Z"``.
        aspect: Image width over height.
        vertical_fov: Vertical field of view in degrees.
        margin: The points fill ``1 / margin`` of the window.

    Returns:
        The camera (world units).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        raise InputError("nothing to frame: no finite points")
    back, world_up = view_direction(up_axis)
    back = back / np.linalg.norm(back)
    right = np.cross(world_up, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    half_h = math.tan(math.radians(vertical_fov) / 2.0)
    half_w = half_h * aspect
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    rel = points - centre
    x, y, z = rel @ right, rel @ up, rel @ back
    # A point at camera-space depth (distance - z) is inside the window when |x| <= half_w * (distance - z).
    fit_w, fit_h = half_w / margin, half_h / margin
    distance = float(max(np.max(z + np.abs(x) / fit_w), np.max(z + np.abs(y) / fit_h)))
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    distance = max(distance, 1e-3 * max(extent, 1e-6))
    return Camera(centre + back * distance, np.stack([right, up, back]), half_w, half_h)


@dataclass
class RayImage:
    """What the primary rays found, per (sub)pixel; rows run top to bottom.

    Attributes:
        face: Hit triangle or -1 for a miss, int32, shape [height, width].
        value: Interpolated primvar (NaN where the mesh has none, 0 on a miss), float32, shape [height, width, 3].
        facing: |cos| of the view ray and the shading normal in [0, 1], float32, shape [height, width].
        depth: Hit distance (world units, ``inf`` on a miss), float32, shape [height, width].
        components: 1 for a scalar primvar (``value[..., 0]`` holds it), 3 for a vector or colour.
    """

    face: np.ndarray
    value: np.ndarray
    facing: np.ndarray
    depth: np.ndarray
    components: int = 1

    @property
    def hit(self) -> np.ndarray:
        """Pixels that hit a triangle, bool, shape [height, width]."""
        return self.face >= 0

    @property
    def scalar(self) -> np.ndarray:
        """The primvar as one value per pixel (the first component), float32, shape [height, width]."""
        return self.value[..., 0]


def cast_primary_rays(
    mesh_id: int,
    corner_values: wp.array,
    corner_normals: wp.array,
    camera: Camera,
    width: int,
    height: int,
    *,
    origin: np.ndarray | None = None,
    workers: int = 1,
    device: str = "cpu",
) -> RayImage:
    """Cast one primary ray per pixel through :func:`warp_ao.kernels.render.primary_ray_kernel`.

    Args:
        mesh_id: ``wp.Mesh.id`` of the scene's triangles (world points minus ``origin``).
        corner_values: Primvar value per triangle corner, vec3, shape [triangle_count * 3].
        corner_normals: Shading normal per triangle corner, vec3, shape [triangle_count * 3].
        camera: The camera, world units.
        width: Image width in pixels.
        height: Image height in pixels.
        origin: World position subtracted from the mesh points (``SceneGeometry.origin``), float64, shape [3].
        workers: Threads tracing bands of rows on CPU.
        device: Warp device.

    Returns:
        The :class:`RayImage` (its ``components`` is left at 1; the caller knows the primvar).
    """
    half_w, half_h = camera.window(width, height)
    right_unit, up_unit, back = camera.axes
    eye = np.asarray(camera.position, dtype=np.float64) - (np.zeros(3) if origin is None else origin)
    forward = -back
    ox, oy = camera.offset
    if camera.orthographic:
        eye = eye + right_unit * ox + up_unit * oy
    else:
        forward = forward + right_unit * ox + up_unit * oy
    # Compile or load the module once before threads launch from it.
    wp.load_module(render_kernels, device=device)
    with wp.ScopedDevice(device):
        face = wp.empty((height, width), dtype=wp.int32)
        value = wp.empty((height, width), dtype=wp.vec3)
        facing = wp.empty((height, width), dtype=wp.float32)
        depth = wp.empty((height, width), dtype=wp.float32)

    def launch(first_row: int, rows: int) -> None:
        wp.launch(
            render_kernels.primary_ray_kernel,
            dim=(rows, width),
            inputs=[
                wp.uint64(mesh_id),
                corner_values,
                corner_normals,
                wp.vec3(*eye.astype(np.float32)),
                wp.vec3(*forward.astype(np.float32)),
                wp.vec3(*(right_unit * half_w).astype(np.float32)),
                wp.vec3(*(up_unit * half_h).astype(np.float32)),
                int(camera.orthographic),
                width,
                height,
                first_row,
                float(np.finfo(np.float32).max),
            ],
            outputs=[face, value, facing, depth],
            device=device,
        )

    run_sharded(launch, height, workers=workers, device=device, min_chunk=_MIN_BAND_ROWS)
    return RayImage(face.numpy(), value.numpy(), facing.numpy(), depth.numpy())


def _vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero for unused vertices), float32, shape [vertex_count, 3]."""
    p = points.astype(np.float64)
    a, b, c = p[triangles[:, 0]], p[triangles[:, 1]], p[triangles[:, 2]]
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(p)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0).astype(np.float32)


class PreviewRenderer:
    """Renders frames of a (baked) stage; keeps the geometry, BVH and corner maps between frames.

    Args:
        path: The stage to render, usually a baked output.
        device: Warp device.
        workers: CPU threads tracing rows; default every core.

    Raises:
        InputError: The stage cannot be read.
    """

    def __init__(self, path: str | os.PathLike, *, device: str = "cpu", workers: int | None = None):
        from warp_ao.usd.reader import StageReader

        self.path = Path(path)
        self.reader = StageReader(path, deinstance=True)  # every mesh it draws, baked or not
        self.scene = self.reader.scene
        self.device = device
        self.workers = workers or default_workers()
        self.geometry = SceneGeometry(self.scene, device=device)
        self.triangles = self.geometry.triangles
        self._corner_maps: dict[tuple[int, str], np.ndarray] = {}
        self._tracer = None
        self._stages: dict[str, object] = {str(self.path): self.reader.stage}

    @property
    def frames(self) -> list[float]:
        """The stage's time codes, start to end."""
        return self.reader.frames()

    def parse_frames(self, spec: str | None) -> list[float]:
        """Time codes of a USD frame spec (see :func:`warp_ao.usd.reader.parse_frames`)."""
        return self.reader.frames(spec)

    def points(self, time: float) -> np.ndarray:
        """World points of every mesh at ``time`` minus :attr:`origin`, float32, shape [vertex_count, 3]."""
        self.geometry.update(self.reader.pose(time))
        return self.geometry.check_finite()

    @property
    def origin(self) -> np.ndarray:
        """World position subtracted from the points (fixed by the first :meth:`points` call), float64 [3]."""
        return np.zeros(3) if self.geometry.origin is None else self.geometry.origin

    def animated_vertices(self) -> np.ndarray:
        """Vertices of the meshes that move (skinned, time-sampled or transform-animated), or all vertices when
        none moves, int64, shape [K]."""
        starts = self.geometry.mesh_vertex_start
        moving = [np.arange(starts[i], starts[i + 1]) for i, m in enumerate(self.scene.meshes) if not m.is_static]
        return np.concatenate(moving) if moving else np.arange(self.geometry.vertex_count)

    def _corner_map(self, mesh_index: int, interpolation: str) -> np.ndarray:
        """Per triangle corner of one mesh, the index of its element for ``interpolation``, shape [tris * 3]."""
        key = (mesh_index, interpolation)
        if key not in self._corner_maps:
            mesh = self.scene.meshes[mesh_index]
            counts = mesh.face_vertex_counts
            if interpolation in ("vertex", "varying"):
                ids = mesh.face_vertex_indices
            elif interpolation == "faceVarying":
                ids = np.arange(len(mesh.face_vertex_indices), dtype=np.int32)
            elif interpolation == "uniform":
                ids = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
            else:  # constant
                ids = np.zeros(len(mesh.face_vertex_indices), dtype=np.int32)
            # Triangulating the element ids instead of the vertex ids keeps the fan order of SceneGeometry.
            self._corner_maps[key] = triangulate(
                counts, ids, left_handed=mesh.left_handed, hole_indices=mesh.hole_indices
            ).reshape(-1)
        return self._corner_maps[key]

    def _stage(self, path: str | os.PathLike | None):
        from warp_ao.usd.reader import open_stage

        key = str(self.path if path is None else Path(path))
        if key not in self._stages:
            self._stages[key] = open_stage(key)
        return self._stages[key]

    def corner_values(self, primvar: str, time: float, *, source: str | os.PathLike | None = None):
        """The primvar at every triangle corner of the scene.

        Args:
            primvar: Primvar name without ``primvars:``.
            time: Time code.
            source: Stage to read the primvar from (a reference bake of the same input); default this stage.

        Returns:
            ``(values, components)``: float32 shape [triangle_count * 3, 3] (a scalar repeated three times; NaN
            for meshes without the primvar), and 1 for a scalar or 3 for a vector primvar.

        Raises:
            InputError: No mesh has the primvar, or a mesh's value count does not match its interpolation.
        """
        if "+" in primvar:
            # A sum of primvars (such as directIrradiance+indirectIrradiance): each must exist somewhere.
            total, components = None, 1
            for name in primvar.split("+"):
                values, width = self.corner_values(name.strip(), time, source=source)
                values = np.where(np.isfinite(values), values, 0.0) if total is not None else values
                total = values if total is None else np.where(np.isfinite(total), total, 0.0) + values
                components = max(components, width)
            return total.astype(np.float32), components
        if "*" in primvar:
            # A product, such as displayColor*directIrradiance (albedo times irradiance: what the surface reflects).
            product, components = None, 1
            for name in primvar.split("*"):
                values, width = self.corner_values(name.strip(), time, source=source)
                product = values if product is None else product * values
                components = max(components, width)
            return product.astype(np.float32), components
        from warp_ao.usd.baked import read_primvar

        stage = self._stage(source)
        parts, components, found = [], 1, False
        for index, mesh in enumerate(self.scene.meshes):
            tri_count = len(mesh.triangles())
            values = np.full((tri_count * 3, 3), np.nan, dtype=np.float32)
            read = read_primvar(stage, mesh.path, primvar, time)
            if read is not None:
                data, interpolation = read
                corner = self._corner_map(index, interpolation)
                if len(corner) and corner.max() >= len(data):
                    raise InputError(
                        f"{mesh.path}: primvars:{primvar} has {len(data)} {interpolation} values, too few for the mesh"
                    )
                picked = data[corner]
                if picked.shape[1] == 1:
                    values[:] = picked[:, :1]
                else:
                    components = 3
                    width = min(3, picked.shape[1])
                    values[:, :width] = picked[:, :width]
                    values[:, width:] = 0.0
                found = True
            parts.append(values)
        if not found:
            raise InputError(f"{source or self.path} has no primvars:{primvar} on any rendered mesh")
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32), components

    def camera(self, camera, time: float, points: np.ndarray, aspect: float, *, fit: str = "animated") -> Camera:
        """Resolve a camera choice at ``time``.

        Args:
            camera: A :class:`Camera`; a camera prim path; ``"auto"`` (framed on the points); or None (the stage's
                first camera, else automatic).
            time: Time code (for a USD camera).
            points: This frame's points minus :attr:`origin` (for automatic framing), shape [vertex_count, 3].
            aspect: Image width over height.
            fit: Automatic framing on the ``"animated"`` meshes (all when none moves) or on ``"all"`` meshes.

        Raises:
            InputError: No camera at a given path, or an unknown ``fit``.
        """
        from warp_ao.usd.baked import camera_paths, read_camera

        if isinstance(camera, Camera):
            return camera
        if camera not in (None, "auto"):
            sample = read_camera(self.reader.stage, str(camera), time)
            if sample is None:
                raise InputError(f"no camera at {camera} in {self.path}")
            return Camera.from_usd(sample)
        if camera is None:
            paths = camera_paths(self.reader.stage)
            if paths:
                return Camera.from_usd(read_camera(self.reader.stage, paths[0], time))
        if fit not in ("animated", "all"):
            raise InputError(f"unknown fit {fit!r}; choose animated or all")
        chosen = points[self.animated_vertices()] if fit == "animated" else points
        return frame_points(chosen.astype(np.float64) + self.origin, up_axis=self.scene.up_axis, aspect=aspect)

    def cast(
        self,
        points: np.ndarray,
        corner_values: np.ndarray,
        camera: Camera,
        width: int,
        height: int,
        *,
        components: int = 1,
    ) -> RayImage:
        """Cast primary rays at this frame's points (shifted by :attr:`origin`).

        Args:
            points: Points minus :attr:`origin`, float32, shape [vertex_count, 3].
            corner_values: From :meth:`corner_values`, shape [triangle_count * 3, 3].
            camera: World-space camera.
            width: Image width in pixels.
            height: Image height in pixels.
            components: 1 for a scalar primvar, 3 for a vector.
        """
        from warp_ao.raytrace import RayTracer

        if len(self.triangles) == 0:
            raise InputError(f"{self.path} has no triangles to render")
        if self._tracer is None:
            self._tracer = RayTracer(points, self.triangles, device=self.device)
        else:
            self._tracer.update(points)
        normals = _vertex_normals(points, self.triangles)[self.triangles.reshape(-1)]
        with wp.ScopedDevice(self.device):
            values_wp = wp.array(np.ascontiguousarray(corner_values, dtype=np.float32), dtype=wp.vec3)
            normals_wp = wp.array(normals, dtype=wp.vec3)
        image = cast_primary_rays(
            self._tracer.mesh.id,
            values_wp,
            normals_wp,
            camera,
            width,
            height,
            origin=self.origin,
            workers=self.workers,
            device=self.device,
        )
        image.components = components
        return image


# --- Colours ------------------------------------------------------------------------------------------------


def background(height: int, width: int) -> np.ndarray:
    """The vertical gradient behind the meshes, float RGB in [0, 1], shape [height, width, 3]."""
    t = (np.arange(height) + 0.5) / height
    rows = BACKGROUND_TOP[None, :] * (1.0 - t[:, None]) + BACKGROUND_BOTTOM[None, :] * t[:, None]
    return np.broadcast_to(rows[:, None, :], (height, width, 3)).copy()


def inferno(x: np.ndarray) -> np.ndarray:
    """The inferno colour map at ``x`` in [0, 1] (clipped), float RGB, shape [*x.shape, 3]."""
    x = np.clip(np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0), 0.0, 1.0)
    position = x * (len(_INFERNO) - 1)
    low = np.minimum(position.astype(np.int64), len(_INFERNO) - 2)
    frac = (position - low)[..., None]
    return _INFERNO[low] * (1.0 - frac) + _INFERNO[low + 1] * frac


def shade(
    image: RayImage, *, primvar: str = "ao", lambert: float = 0.25, value_range=None, exposure: float = 0.0
) -> np.ndarray:
    """Colour a :class:`RayImage`: float RGB in [0, 1], shape [height, width, 3].

    Args:
        image: The ray-cast frame.
        primvar: Its name (names containing ``normal`` are shown as ``0.5 + 0.5 n``).
        lambert: Weight of the |cos| term; the primvar's grey level is scaled by ``(1 - lambert) + lambert |cos|``.
        value_range: ``(low, high)`` mapped to black and white for a scalar; None: (0, 1) when the values lie in
            it, else their range.
        exposure: Colours (such as irradiance) are scaled by ``2 ** exposure`` before they are clipped to [0, 1].
    """
    height, width = image.face.shape
    rgb = background(height, width)
    hit = image.hit
    values = image.value[hit].astype(np.float64)
    missing = ~np.isfinite(values).all(axis=1)
    if image.components == 1:
        v = values[:, 0]
        if value_range is None:
            finite = v[np.isfinite(v)]
            low, high = (0.0, 1.0)
            if finite.size and (finite.min() < -1e-3 or finite.max() > 1.0 + 1e-3):
                low, high = float(finite.min()), float(finite.max())
        else:
            low, high = value_range
        grey = np.clip((v - low) / max(high - low, 1e-12), 0.0, 1.0)
        colour = np.repeat(grey[:, None], 3, axis=1)
    elif "normal" in primvar.lower():
        colour = np.clip(0.5 + 0.5 * values, 0.0, 1.0)
    else:
        colour = np.clip(values * 2.0**exposure, 0.0, 1.0)
    colour[missing] = NO_DATA
    light = (1.0 - lambert) + lambert * image.facing[hit].astype(np.float64)
    rgb[hit] = colour * light[:, None]
    return rgb


def error_map(baked: RayImage, reference: RayImage, *, scale: float | None = None) -> tuple[np.ndarray, float]:
    """``|baked - reference|`` per pixel (the norm of the difference for vectors) in the inferno colour map.

    Args:
        baked: The baked frame.
        reference: The reference frame, cast with the same camera and geometry.
        scale: Error shown at the top of the map; None for a rounded 99.5th percentile of the figure's error
            (at least 0.01).

    Returns:
        ``(rgb float [height, width, 3], scale)``.
    """
    difference = baked.value.astype(np.float64) - reference.value.astype(np.float64)
    error = np.abs(difference[..., 0]) if baked.components == 1 else np.linalg.norm(difference, axis=-1)
    hit = baked.hit
    finite = hit & np.isfinite(error)
    if scale is None:
        top = float(np.percentile(error[finite], 99.5)) if finite.any() else 0.0
        scale = nice_ceiling(max(top, 0.01))
    rgb = background(*hit.shape)
    rgb[finite] = inferno(error[finite] / scale)
    rgb[hit & ~finite] = NO_DATA
    return rgb, scale


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= ``x`` (> 0)."""
    exponent = math.floor(math.log10(x))
    for step in (1.0, 2.0, 2.5, 5.0, 10.0):
        value = step * 10.0**exponent
        if value >= x * (1 - 1e-9):
            return value
    return 10.0 ** (exponent + 1)


def _downsample(rgb: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return rgb
    h, w = rgb.shape[0] // factor, rgb.shape[1] // factor
    return rgb[: h * factor, : w * factor].reshape(h, factor, w, factor, 3).mean(axis=(1, 3))


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Float RGB in [0, 1] to uint8 (rounded), same shape."""
    return np.clip(np.rint(np.asarray(rgb) * 255.0), 0, 255).astype(np.uint8)


# --- Labels --------------------------------------------------------------------------------------------------


def _font(size: int):
    _, _, font_module = _pillow()
    try:
        return font_module.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return font_module.load_default()


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` at the top left of a uint8 image (white on a dark box)."""
    pil, draw_module, _ = _pillow()
    picture = pil.fromarray(image)
    draw = draw_module.Draw(picture)
    size = max(10, image.shape[0] // 28)
    font = _font(size)
    box = draw.textbbox((0, 0), text, font=font)
    pad = max(2, size // 4)
    draw.rectangle((0, 0, box[2] + 2 * pad, box[3] + 2 * pad), fill=(20, 22, 28))
    draw.text((pad, pad), text, fill=(235, 235, 235), font=font)
    return np.asarray(picture)


def _scale_bar(image: np.ndarray, scale: float) -> np.ndarray:
    """Draw a vertical inferno colour bar labelled 0 and ``scale`` at the right edge of a uint8 image."""
    pil, draw_module, _ = _pillow()
    height, width = image.shape[:2]
    bar_w = max(6, width // 40)
    top, bottom = height // 8, height - height // 8
    x1 = width - max(4, width // 60)
    x0 = x1 - bar_w
    out = image.copy()
    t = 1.0 - (np.arange(bottom - top) + 0.5) / (bottom - top)
    out[top:bottom, x0:x1] = to_uint8(inferno(t))[:, None, :]
    picture = pil.fromarray(out)
    draw = draw_module.Draw(picture)
    draw.rectangle((x0 - 1, top - 1, x1, bottom), outline=(235, 235, 235))
    font = _font(max(9, height // 34))
    for text, y in ((f"{scale:g}", top), ("0", bottom)):
        box = draw.textbbox((0, 0), text, font=font)
        draw.text(
            (x0 - 4 - (box[2] - box[0]), y - (box[3] - box[1]) // 2 - box[1]), text, fill=(235, 235, 235), font=font
        )
    return np.asarray(picture)


# --- Frames and files ----------------------------------------------------------------------------------------


def _check_size(width: int, height: int, antialias: int) -> None:
    if width < 1 or height < 1:
        raise InputError(f"image size must be positive, got {width}x{height}")
    if antialias < 1:
        raise InputError(f"antialias must be at least 1, got {antialias}")


def _compose(
    renderer: PreviewRenderer,
    time: float,
    camera,
    *,
    primvar: str,
    width: int,
    height: int,
    reference=None,
    antialias: int = 1,
    lambert: float = 0.25,
    exposure: float = 0.0,
    error_scale: float | None = None,
    fit: str = "animated",
    labels: bool = True,
    points: np.ndarray | None = None,
) -> tuple[np.ndarray, Camera, float | None]:
    """One frame as uint8 RGB ([height, width, 3], or [height, 3 * width, 3] with a reference), the camera used
    and the error map's scale (None without a reference)."""
    if points is None:
        points = renderer.points(time)
    camera = renderer.camera(camera, time, points, width / height, fit=fit)
    sub_w, sub_h = width * antialias, height * antialias
    values, components = renderer.corner_values(primvar, time)
    baked = renderer.cast(points, values, camera, sub_w, sub_h, components=components)
    panel = to_uint8(_downsample(shade(baked, primvar=primvar, lambert=lambert, exposure=exposure), antialias))
    if reference is None:
        return panel, camera, None
    ref_values, ref_components = renderer.corner_values(primvar, time, source=reference)
    if ref_components != components:
        raise InputError(f"primvars:{primvar} has {components} components in the bake, {ref_components} in {reference}")
    ref = renderer.cast(points, ref_values, camera, sub_w, sub_h, components=components)
    ref_panel = to_uint8(_downsample(shade(ref, primvar=primvar, lambert=lambert, exposure=exposure), antialias))
    heat, scale = error_map(baked, ref, scale=error_scale)
    heat_panel = to_uint8(_downsample(heat, antialias))
    if labels:
        panel = _label(panel, f"baked {primvar}")
        ref_panel = _label(ref_panel, f"reference {primvar}")
        heat_panel = _scale_bar(_label(heat_panel, f"|error| (0 to {scale:g})"), scale)
    return np.concatenate([panel, ref_panel, heat_panel], axis=1), camera, scale


def save_image(image: np.ndarray, path: str | os.PathLike) -> Path:
    """Write a uint8 RGB image with Pillow (format by extension: PNG, JPEG, ...).

    Raises:
        InputError: Unsupported extension, missing folder, or Pillow is not installed.
    """
    out = Path(path)
    if out.suffix.lower() not in IMAGE_EXTENSIONS:
        raise InputError(f"image output must end in {', '.join(IMAGE_EXTENSIONS)}: {out}")
    if not out.parent.resolve().is_dir():
        raise InputError(f"output folder does not exist: {out.parent}")
    pil, _, _ = _pillow()
    options = {"optimize": True} if out.suffix.lower() == ".png" else {}
    pil.fromarray(np.ascontiguousarray(image)).save(out, **options)
    return out


def render_frame(
    baked_path: str | os.PathLike,
    *,
    frame: float | None = None,
    primvar: str = "ao",
    width: int = 640,
    height: int = 480,
    camera=None,
    output: str | os.PathLike | None = None,
    reference: str | os.PathLike | None = None,
    antialias: int = 1,
    lambert: float = 0.25,
    exposure: float = 0.0,
    error_scale: float | None = None,
    fit: str = "animated",
    labels: bool = True,
    device: str = "cpu",
    workers: int | None = None,
) -> np.ndarray:
    """Render one frame of a baked stage shaded by a primvar.

    Args:
        baked_path: The baked output (or any stage with the primvar).
        frame: Time code; default the stage's start time code.
        primvar: Primvar name without ``primvars:`` (``ao``, ``bentNormal``, ``displayColor``).
        width: Image width in pixels (per panel).
        height: Image height in pixels.
        camera: A :class:`Camera`, a camera prim path, ``"auto"``, or None (the stage's first camera, else auto).
        output: Write the image here (PNG, JPEG, ... by extension); None writes nothing.
        reference: A reference bake of the same input: the image becomes baked | reference | error map, 3x wide.
        antialias: Rays per pixel along each axis (a box filter over ``antialias ** 2`` rays).
        lambert: Weight of the view-facing term in the grey level.
        error_scale: Error at the top of the heat map; None chooses one from the data.
        fit: Automatic camera framing ``"animated"`` meshes (default) or ``"all"``.
        labels: Title the panels of a comparison.
        device: Warp device.
        workers: CPU threads; default every core.

    Returns:
        The image, uint8 RGB, shape [height, width, 3] ([height, 3 * width, 3] with a reference).

    Raises:
        InputError: Unreadable stage, missing primvar or camera, bad size or output path, Pillow missing.
    """
    _check_size(width, height, antialias)
    if output is not None:
        _check_output(output, IMAGE_EXTENSIONS)
    renderer = PreviewRenderer(baked_path, device=device, workers=workers)
    time = renderer.frames[0] if frame is None else float(frame)
    image, _, _ = _compose(
        renderer,
        time,
        camera,
        primvar=primvar,
        width=width,
        height=height,
        reference=reference,
        antialias=antialias,
        lambert=lambert,
        exposure=exposure,
        error_scale=error_scale,
        fit=fit,
        labels=labels,
    )
    if output is not None:
        save_image(image, output)
    return image


def _check_output(path: str | os.PathLike, extensions: tuple[str, ...]) -> Path:
    out = Path(path)
    if out.suffix.lower() not in extensions:
        raise InputError(f"output must end in {', '.join(extensions)}: {out}")
    if not out.parent.resolve().is_dir():
        raise InputError(f"output folder does not exist: {out.parent}")
    return out


def render_animation(
    baked_path: str | os.PathLike,
    output: str | os.PathLike,
    *,
    frames: str | None = None,
    primvar: str = "ao",
    width: int = 480,
    height: int = 360,
    camera=None,
    reference: str | os.PathLike | None = None,
    fps: float | None = None,
    antialias: int = 1,
    lambert: float = 0.25,
    exposure: float = 0.0,
    error_scale: float | None = None,
    fit: str = "animated",
    device: str = "cpu",
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render a frame range to an animated GIF or PNG (Pillow) or a video (``.mp4``, ... with imageio).

    An automatic camera is framed once on the points of every frame, so that it does not move. An error map's
    scale is fixed by the first frame unless ``error_scale`` is given.

    Args:
        baked_path: The baked output.
        output: ``.gif``, ``.png`` (APNG), or ``.mp4``/``.mov``/``.mkv`` (H.264).
        frames: USD frame spec; default the stage's start to end.
        primvar: Primvar name without ``primvars:``.
        width: Frame width in pixels (per panel).
        height: Frame height in pixels.
        camera: As :func:`render_frame`.
        reference: A reference bake: frames are baked | reference | error map.
        fps: Playback rate; default the stage's time codes per second.
        antialias: Rays per pixel along each axis.
        lambert: Weight of the view-facing term.
        error_scale: Error at the top of the heat map.
        fit: Automatic framing ``"animated"`` or ``"all"``.
        device: Warp device.
        workers: CPU threads.
        progress: Called as ``progress(frames_done, frame_count)``.

    Returns:
        The written path.

    Raises:
        InputError: Bad input, unsupported extension, or the image/video library is missing.
    """
    _check_size(width, height, antialias)
    out = _check_output(output, ANIMATION_EXTENSIONS + VIDEO_EXTENSIONS)
    video = out.suffix.lower() in VIDEO_EXTENSIONS
    writer = _video_module() if video else _pillow()[0]
    renderer = PreviewRenderer(baked_path, device=device, workers=workers)
    times = renderer.parse_frames(frames)
    fps = float(fps or renderer.scene.time_codes_per_second or 24.0)
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    if fit not in ("animated", "all"):
        raise InputError(f"unknown fit {fit!r}; choose animated or all")
    all_points = [renderer.points(t) for t in times]
    if camera in (None, "auto") and (camera == "auto" or not _has_camera(renderer)):
        chosen = [p[renderer.animated_vertices()] if fit == "animated" else p for p in all_points]
        union = np.concatenate(chosen).astype(np.float64) + renderer.origin
        camera = frame_points(union, up_axis=renderer.scene.up_axis, aspect=width / height)
    images = []
    for done, (t, points) in enumerate(zip(times, all_points, strict=True), start=1):
        image, _, scale = _compose(
            renderer,
            t,
            camera,
            primvar=primvar,
            width=width,
            height=height,
            reference=reference,
            antialias=antialias,
            lambert=lambert,
            exposure=exposure,
            error_scale=error_scale,
            fit=fit,
            points=points,
        )
        error_scale = scale if error_scale is None else error_scale  # the first frame's scale holds throughout
        images.append(image)
        if progress is not None:
            progress(done, len(times))
    if video:
        _write_video(writer, out, images, fps)
    else:
        pictures = [writer.fromarray(image) for image in images]
        pictures[0].save(out, save_all=True, append_images=pictures[1:], duration=_frame_milliseconds(out, fps), loop=0)
    return out


def _has_camera(renderer: PreviewRenderer) -> bool:
    from warp_ao.usd.baked import camera_paths

    return bool(camera_paths(renderer.reader.stage))


def _frame_milliseconds(out: Path, fps: float) -> int:
    """Frame delay in milliseconds; GIF stores whole centiseconds, so it is rounded to 10 ms there."""
    if out.suffix.lower() == ".gif":
        return max(10, 10 * round(100.0 / fps))
    return max(1, round(1000.0 / fps))


def _video_module():
    try:
        import imageio.v3 as iio
        import imageio_ffmpeg  # noqa: F401  (the FFMPEG plugin's binary)
    except ImportError:
        raise InputError(f"video output needs imageio and imageio-ffmpeg: {INSTALL_HINT}") from None
    return iio


def _write_video(iio, out: Path, images: list[np.ndarray], fps: float) -> None:
    # H.264 in yuv420p needs even dimensions: pad the last row/column with the edge pixels.
    h, w = images[0].shape[:2]
    pad = ((0, h % 2), (0, w % 2), (0, 0))
    stack = np.stack([np.pad(image, pad, mode="edge") for image in images])
    try:
        iio.imwrite(out, stack, plugin="FFMPEG", fps=fps, macro_block_size=2)
    except (ImportError, ValueError, OSError, RuntimeError) as error:
        message = str(error).strip().splitlines()
        raise InputError(
            f"cannot write {out.suffix} video ({message[0] if message else type(error).__name__}); "
            f"{INSTALL_HINT} installs imageio-ffmpeg"
        ) from None


# --- Command line --------------------------------------------------------------------------------------------


def add_preview_arguments(parser) -> None:
    """Add the ``warp-ao preview`` options to an ``argparse`` sub-parser."""
    parser.add_argument("baked", metavar="BAKED", help="baked output (or any stage with the primvar)")
    parser.add_argument("-o", "--output", metavar="IMAGE", help="write one frame (.png, .jpg)")
    parser.add_argument("--frame", type=float, default=None, help="time code of the frame (default: stage start)")
    parser.add_argument("--animation", metavar="FILE", help="write the frame range (.gif, .png, .mp4)")
    parser.add_argument("--frames", metavar="SPEC", help="frame spec for --animation (default: stage range)")
    parser.add_argument("--fps", type=float, default=None, help="playback rate of --animation (default: stage)")
    parser.add_argument(
        "--primvar",
        default="ao",
        help="primvar to show (ao, bentNormal, displayColor, directIrradiance, ...); A+B shows a sum, A*B a product",
    )
    parser.add_argument(
        "--exposure", type=float, default=0.0, help="scale colours such as irradiance by 2^EV before clipping"
    )
    parser.add_argument("--compare", metavar="REFERENCE", help="baked | reference | error heat map side by side")
    parser.add_argument("--error-scale", type=float, default=None, help="error at the top of the heat map")
    parser.add_argument("--width", type=int, default=640, help="image width in pixels (per panel)")
    parser.add_argument("--height", type=int, default=480, help="image height in pixels")
    parser.add_argument("--antialias", type=int, default=2, help="rays per pixel along each axis")
    parser.add_argument("--camera", default=None, help="camera prim path, or 'auto' (default: stage camera or auto)")
    parser.add_argument("--fit", choices=("animated", "all"), default="animated", help="what the auto camera frames")
    parser.add_argument("--device", default="cpu", help="Warp device")


def preview_command(args, *, progress: Callable[[int, int], None] | None = None) -> list[Path]:
    """Run ``warp-ao preview`` from parsed arguments; returns the files written.

    Raises:
        InputError: Neither ``--output`` nor ``--animation``, or any error of the renderer.
    """
    if not args.output and not args.animation:
        raise InputError("give -o IMAGE for a frame and/or --animation FILE for the frame range")
    options = dict(
        primvar=args.primvar,
        width=args.width,
        height=args.height,
        camera=args.camera,
        reference=args.compare,
        antialias=args.antialias,
        error_scale=args.error_scale,
        exposure=args.exposure,
        fit=args.fit,
        device=args.device,
    )
    written = []
    if args.output:
        render_frame(args.baked, frame=args.frame, output=args.output, **options)
        written.append(Path(args.output))
    if args.animation:
        written.append(
            render_animation(args.baked, args.animation, frames=args.frames, fps=args.fps, progress=progress, **options)
        )
    return written

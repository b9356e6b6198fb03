"""Lights and lighting settings as plain data: what reading a stage and parsing options need, without the lighting
kernels (importing those parses their source: about 0.05 s that a bake without lights need not pay).

:mod:`warp_ao.irradiance` (the lighting solvers) re-exports all of it.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import numpy as np

from warp_ao.scene import InputError

DEFAULT_ALBEDO = 0.5
"""Albedo of a mesh with neither a displayColor nor a UsdPreviewSurface diffuseColor."""


@dataclass
class Light:
    """One light in world space minus the scene origin (stage units).

    Attributes:
        kind: ``"distant"``, ``"point"``, ``"sphere"``, ``"rect"``, ``"disk"`` or ``"dome"``.
        path: Prim path.
        color: ``intensity * 2^exposure * color`` (times blackbody): irradiance for distant and point lights,
            radiance for area lights and domes; float64, shape [3].
        position: Centre, shape [3].
        direction: Unit -Z axis of the transform: where a DistantLight travels, where an area light emits.
        axis_u: Half-width vector (rect) or radius vector along X (disk), shape [3].
        axis_v: Half-height vector (rect) or radius vector along Y (disk), shape [3].
        radius: Sphere radius (and the disk's mean radius), stage units.
        angle: DistantLight angular diameter, degrees.
        rotation: Dome orientation (rows: the dome's X, Y, Z axes in world space), float64, shape [3, 3].
        texture: Dome lat-long radiance multipliers, float32, shape [height, width, 3], or None for constant.
        texture_error: Why the dome's ``inputs:texture:file`` could not be read (``texture`` is then None); lighting
            with this dome raises it as an InputError, ambient occlusion does not need it.
    """

    kind: str
    path: str
    color: np.ndarray
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    axis_u: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis_v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.0
    angle: float = 0.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    texture: np.ndarray | None = None
    texture_error: str | None = None

    def validate(self) -> None:
        """Raise :class:`InputError` for a light the solvers cannot use: a non-finite or negative colour, a
        non-finite position or direction, or an area light without an area (a sphere of radius 0 is a point)."""
        color = np.asarray(self.color, dtype=np.float64)
        if not np.isfinite(color).all() or (color < 0.0).any():
            raise InputError(f"light {self.path}: color must be finite and >= 0, got {tuple(color.ravel())}")
        if not (np.isfinite(self.position).all() and np.isfinite(self.direction).all()):
            raise InputError(f"light {self.path}: position and direction must be finite")
        if self.kind == "sphere" and not self.radius > 0.0:
            raise InputError(f"light {self.path}: a sphere light needs a radius > 0, got {self.radius}")
        if self.kind in ("rect", "disk"):
            area = np.linalg.norm(np.cross(np.asarray(self.axis_u, float), np.asarray(self.axis_v, float)))
            if not area > 0.0:
                raise InputError(f"light {self.path}: a {self.kind} light needs an area > 0")


HDR_EXTRA = "pip install 'warp-ao[hdr]'"
"""What installs OpenImageIO, which reads the dome images Pillow does not (Radiance .hdr, OpenEXR .exr, .tx)."""

_PILLOW_CANNOT = (".hdr", ".rgbe", ".pic", ".exr", ".tx", ".dpx", ".cin")
"""Image formats (by extension) that Pillow does not read; their error names :data:`HDR_EXTRA`."""


def _srgb_to_linear(values: np.ndarray) -> np.ndarray:
    return np.where(values <= 0.04045, values / 12.92, ((values + 0.055) / 1.055) ** 2.4)


def _read_with_pillow(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        if image.mode == "F":  # 32-bit float (a float TIFF): linear already
            return np.asarray(image, dtype=np.float32)
        if image.mode == "I" or image.mode.startswith("I;16"):  # 16-bit (Pillow's modes for 16-bit PNGs)
            return _srgb_to_linear(np.asarray(image, dtype=np.float64) / 65535.0).astype(np.float32)
        rgb = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    return _srgb_to_linear(rgb).astype(np.float32)


def _read_with_openimageio(path: str) -> np.ndarray:
    import OpenImageIO as oiio  # noqa: N813

    image = oiio.ImageInput.open(path)
    if image is None:
        raise InputError(f"cannot read dome texture {path} ({' '.join(oiio.geterror().split())})")
    try:
        integer = image.spec().format.basetype in (oiio.UINT8, oiio.UINT16)
        pixels = np.asarray(image.read_image(format="float"), dtype=np.float32)
    finally:
        image.close()
    # As from Pillow: integer images are sRGB-encoded, float ones (HDR, EXR) linear.
    return _srgb_to_linear(pixels).astype(np.float32) if integer else pixels


def load_latlong(path: str) -> np.ndarray:
    """Read a lat-long environment image as linear float RGB.

    Pillow (a base dependency) reads PNG, JPEG, TIFF, TGA, BMP and the other formats it knows; 8- and 16-bit images
    are taken as sRGB and linearised, 32-bit float ones as linear. OpenImageIO, when installed (``pip install
    'warp-ao[hdr]'``), reads the rest: Radiance ``.hdr``, OpenEXR ``.exr``, ``.tx``.

    Returns:
        Float32, shape [height, width, 3].

    Raises:
        InputError: The file is missing, or no installed library reads it (the message names what to install when
            a library would).
    """
    if not os.path.isfile(path):
        raise InputError(f"dome texture {path} not found")
    try:
        pixels = _read_with_pillow(path)
    except Exception as pillow_error:  # Pillow raises OSError, SyntaxError, ValueError... for what it cannot read
        try:
            pixels = _read_with_openimageio(path)
        except ImportError:
            if os.path.splitext(path)[1].lower() in _PILLOW_CANNOT:
                raise InputError(
                    f"cannot read dome texture {path}: {os.path.splitext(path)[1]} images need OpenImageIO "
                    f"({HDR_EXTRA})"
                ) from None
            raise InputError(f"cannot read dome texture {path} ({' '.join(str(pillow_error).split())})") from None
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.shape[2] == 1:
        pixels = np.repeat(pixels, 3, axis=2)
    return np.ascontiguousarray(pixels[:, :, :3], dtype=np.float32)


def latlong_directions(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre directions of a lat-long map (OpenEXR: top row +Y, longitude +pi at the left, 0 along +Z).

    Returns:
        ``(directions [height, width, 3], solid angle per texel [height, 1])``, float64.
    """
    latitude = 0.5 * math.pi - math.pi * (np.arange(height) + 0.5) / height
    longitude = math.pi - 2.0 * math.pi * (np.arange(width) + 0.5) / width
    lat, lon = np.meshgrid(latitude, longitude, indexing="ij")
    d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)
    solid = (2.0 * math.pi / width) * (math.pi / height) * np.cos(latitude)[:, None]
    return d, solid


def sh_basis(d: np.ndarray) -> np.ndarray:
    """The 9 real SH basis functions (order 2, Ramamoorthi & Hanrahan's order) at unit directions [..., 3], float64:
    :func:`warp_ao.kernels.sh.basis_values`, the one table of the basis."""
    # Imported here: the kernel module parses its source on import, which a bake without lights need not pay.
    from warp_ao.kernels.sh import basis_values

    return basis_values(d, 9)


def dome_sh(light: Light) -> np.ndarray:
    """Order-2 SH coefficients of a dome's radiance in world space, float32, shape [9, 3].

    A constant dome has only the constant term (``2 sqrt(pi) L``), for which the SH irradiance is exactly ``pi L``.
    """
    color = np.asarray(light.color, dtype=np.float64)
    sh = np.zeros((9, 3))
    if light.texture is None:
        sh[0] = 2.0 * math.sqrt(math.pi) * color
        return sh.astype(np.float32)
    texture = np.asarray(light.texture, dtype=np.float64)
    local, solid = latlong_directions(*texture.shape[:2])
    world = local @ np.asarray(light.rotation, dtype=np.float64)
    basis = sh_basis(world) * solid[..., None]
    sh = np.einsum("hwk,hwc->kc", basis, texture) * color
    return sh.astype(np.float32)


INDIRECT_METHODS = ("microbuffer", "sum")
"""How the disk method's bounces see what they gather (:attr:`LightingSettings.indirect`)."""


@dataclass(frozen=True)
class LightingSettings:
    """Settings of the lighting solvers.

    Attributes:
        bounces: Indirect bounces, 0, 1 or 2; ``indirectIrradiance`` is their sum.
        direct: Output ``directIrradiance`` (it is computed either way: it is what bounces).
        light_samples: Shadow rays per vertex for each area light and each DistantLight with an angle (point lights
            and sharp DistantLights take one).
        indirect: Disk method: how the first bounce sees what it gathers. ``"microbuffer"``: through each vertex's
            microbuffer, each covered cell bringing the light of what covers it (the accessibility's visibility,
            exact triangles in the near field, in the accessibility's own walk where it can); ``"sum"``: Bunnell's
            gather of every element's light, then shadow passes that subtract what back-facing elements block. The
            second bounce is Bunnell's either way.
        shadow_passes: Disk method, ``indirect="sum"``: shadow passes per bounce (0 ignores visibility; each
            further pass uses the previous pass's result as the light that back-facing elements block).
        refine: Disk method: descend into a group closer than this many bounding radii.
        near_field: Disk method: elements closer than this many disk radii transfer light with the exact form
            factors of their triangles.
        albedo: Override every mesh's albedo with this grey level or RGB triple; None keeps what the stage says.
        samples: Path tracer: paths per vertex.
        reference_light_samples: Path tracer: shadow rays per area light for ``directIrradiance``.
        seed: Random seed of every ray.
        ray_offset: Ray origins move this far off the surface (stage units); None for 1e-4 of the scene diagonal.
    """

    bounces: int = 1
    direct: bool = True
    light_samples: int = 16
    indirect: str = "microbuffer"
    shadow_passes: int = 1
    refine: float = 3.0
    near_field: float = 3.0
    albedo: float | tuple[float, float, float] | None = None
    samples: int = 256
    reference_light_samples: int = 256
    seed: int = 0
    ray_offset: float | None = None

    def updated(self, **options) -> LightingSettings:
        """A copy with the options that are not None replaced, validated."""
        settings = dataclasses.replace(self, **{k: v for k, v in options.items() if v is not None})
        settings.validate()
        return settings

    def validate(self) -> None:
        """Raise :class:`InputError` for out-of-range settings."""
        if self.bounces not in (0, 1, 2):
            raise InputError(f"bounces must be 0, 1 or 2, got {self.bounces}")
        for name in ("light_samples", "samples", "reference_light_samples"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.indirect not in INDIRECT_METHODS:
            raise InputError(f"unknown indirect method {self.indirect!r}; choose from {', '.join(INDIRECT_METHODS)}")
        if self.shadow_passes < 0:
            raise InputError(f"shadow_passes must be >= 0, got {self.shadow_passes}")
        if not self.refine >= 1.0:
            raise InputError(f"refine must be >= 1 bounding radius, got {self.refine}")
        if not self.near_field >= 0.0:
            raise InputError(f"near_field must be >= 0 disk radii, got {self.near_field}")
        if self.albedo is not None:
            a = np.broadcast_to(np.asarray(self.albedo, dtype=np.float64), (3,))
            if not ((a >= 0.0) & (a <= 1.0)).all():
                raise InputError(f"albedo must lie in [0, 1], got {self.albedo}")

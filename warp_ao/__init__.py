"""warp-ao: dynamic ambient occlusion for animated, skinned USD characters with NVIDIA Warp.

The public API:

- :func:`bake`: an animated USD file to a layer of baked ``primvars:ao`` / ``primvars:bentNormal``.
- :func:`ambient_occlusion`: accessibility of one mesh given as numpy arrays.
- :class:`SkinnedMesh`: a skinned mesh from numpy arrays, evaluated per pose of joint transforms.
- :class:`DiskOcclusion` / :class:`DiskSettings`: the disk method on concatenated triangle meshes.
- :class:`InputError`: raised for bad input; its message is one line.

Importing the package does not import ``pxr``; only the USD I/O in :mod:`warp_ao.usd` does.
"""

from warp_ao._version import __version__
from warp_ao.api import SkinnedMesh, ambient_occlusion
from warp_ao.bake import BakeSummary, bake
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.scene import InputError

__all__ = [
    "BakeSummary",
    "DiskOcclusion",
    "DiskSettings",
    "InputError",
    "SkinnedMesh",
    "__version__",
    "ambient_occlusion",
    "bake",
]

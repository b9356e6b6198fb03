"""warp-ao: dynamic ambient occlusion for animated, skinned USD characters with NVIDIA Warp.

The public API:

- :func:`bake`: an animated USD file to a layer of baked ``primvars:ao`` / ``primvars:bentNormal``.
- :func:`ambient_occlusion`: accessibility of one mesh given as numpy arrays or a ``trimesh.Trimesh``.
- :class:`SkinnedMesh`: a skinned mesh from numpy arrays, evaluated per pose of joint transforms.
- :class:`DiskOcclusion` / :class:`DiskSettings`: the disk method on concatenated triangle meshes.
- :class:`InputError`: raised for bad input; its message is one line.
- :class:`InputWarning`: warned (``warnings.warn``) for input a run goes on without; its message is one line.

Importing the package does not import ``pxr``; only the USD I/O in :mod:`warp_ao.usd` does.

The library prints nothing on stdout: importing it turns Warp's information messages (its start-up banner and the
"Module ... load on device" lines) off while Warp's log level is still its default. To see them, set
``WARP_AO_VERBOSE=1``, or set ``warp.config.log_level`` before or after importing warp_ao (a level set before is
kept).
"""

import os as _os

import warp as _wp

from warp_ao._version import __version__
from warp_ao.api import SkinnedMesh, ambient_occlusion
from warp_ao.bake import BakeSummary, bake
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.scene import InputError, InputWarning


def _quiet_warp() -> None:
    """Raise Warp's log level to warnings unless the user asked for Warp's messages (see the module docstring)."""
    if _os.environ.get("WARP_AO_VERBOSE", "").strip() not in ("", "0"):
        return
    config = _wp.config
    if hasattr(config, "log_level"):  # Warp 1.20 on
        if config.log_level == _wp.LOG_INFO:  # Warp's default: nobody chose it
            config.log_level = _wp.LOG_WARNING
    elif not config.quiet and not config.verbose:  # older Warp: quiet and verbose, both off by default
        config.quiet = True


_quiet_warp()

__all__ = [
    "BakeSummary",
    "DiskOcclusion",
    "DiskSettings",
    "InputError",
    "InputWarning",
    "SkinnedMesh",
    "__version__",
    "ambient_occlusion",
    "bake",
]

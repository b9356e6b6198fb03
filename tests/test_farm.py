"""What a render farm and a pipeline script expect of the library and the command line: a quiet library, exact
array inputs, negative frame specs, dome textures read by the base install, and broken references named."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# A tetrahedron, the smallest closed mesh: its accessibility (printed on stderr) is 1 everywhere.
_TINY_BAKE = """
import sys
import numpy as np
import warp_ao
points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
ao = warp_ao.ambient_occlusion(points, [3, 3, 3, 3], [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3], workers=1)
print("ao", ao.tolist(), file=sys.stderr)
"""


@pytest.mark.parametrize(
    ("verbose", "before", "after", "expected"),
    [
        (None, "", "", None),  # nothing on stdout
        ("0", "", "", None),
        ("1", "", "", "Warp "),  # asked for: the banner and the module loads
        (None, "", "wp.config.log_level = wp.LOG_INFO", "load on device 'cpu'"),  # asked for after the import
        (None, "wp.config.log_level = wp.LOG_ERROR", "assert wp.config.log_level == wp.LOG_ERROR", None),  # kept
    ],
)
def test_the_library_prints_nothing_on_stdout(verbose, before, after, expected):
    """A fresh interpreter that imports warp_ao and bakes a tiny mesh leaves stdout empty unless Warp's messages
    were asked for (WARP_AO_VERBOSE=1 or a log level the user set)."""
    env = {k: v for k, v in os.environ.items() if k != "WARP_AO_VERBOSE"}
    if verbose is not None:
        env["WARP_AO_VERBOSE"] = verbose
    code = f"import warp as wp\n{before}\nimport warp_ao\n{after}\n{_TINY_BAKE}"
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "ao [1.0, 1.0, 1.0, 1.0]" in run.stderr, run.stderr
    if expected is None:
        assert run.stdout == "", run.stdout
    else:
        assert expected in run.stdout, run.stdout

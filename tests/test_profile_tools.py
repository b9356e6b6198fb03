"""The profiling tools' bookkeeping (tools/profile_lines.py): the microbuffer kernel's phases are found in its
source, in order, and cover the kernel's body (the text markers must follow edits of kernels/microbuffer.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def profile_lines():
    pytest.importorskip("warp_ao.cli")
    spec = importlib.util.spec_from_file_location("profile_lines_tool", REPO / "tools" / "profile_lines.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_every_phase_is_found_in_kernel_order(profile_lines):
    text = (REPO / "kernels" / "microbuffer.py").read_text()
    ranges = profile_lines.phase_ranges(text)
    assert len(ranges) == len(profile_lines.PHASES), "a phase marker is missing from kernels/microbuffer.py"
    firsts = [first for first, _ in ranges]
    assert firsts == sorted(set(firsts)), "phases overlap"
    lines = text.splitlines()
    assert lines[firsts[0] - 1].lstrip().startswith("def microbuffer_pass_kernel(")
    names = [name for _, name in ranges]
    assert names[1:4] == ["walk (node tests, descend or skip)", "near field: exact triangles", "far footprints"]
    assert names[-2:] == ["resolve (fold layers, exact/far cells, sum)", "after the kernel"]
    # The kernel ends where its factory returns it, and every line before it belongs to a phase.
    end = lines[firsts[-1] - 1]
    assert end.strip().startswith("return wp.Kernel("), end

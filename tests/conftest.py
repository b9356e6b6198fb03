"""Shared fixtures: quiet Warp, paths to ../shared assets (tests skip when absent)."""

from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
CHARACTERS = SHARED / "assets" / "characters"
USDSKEL_TESTENV = SHARED / "assets" / "usdskel-testenv"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test when the folder is absent (a user's clone has none)."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent (../shared ships with CI only)")
    return path


@pytest.fixture
def rng():
    """Seeded random numbers."""
    import numpy as np

    return np.random.default_rng(20261213)

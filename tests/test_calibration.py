"""Host calibration kernels (warp_ao.kernels.calibration): closed forms, and their timing on threads."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warp_ao.kernels.calibration import chain_closed_form, chain_launch, thread_scaling


@pytest.mark.parametrize(
    "kind, start_shift",
    [
        ("dependent", 0.0),
        # The mean of eight chains from x, x + 1/8, ..., x + 7/8 is the chain from their mean start (affine steps).
        ("independent", 0.4375),
    ],
)
@pytest.mark.parametrize("steps", [0, 1, 37, 5000])
def test_chains_match_their_closed_form(kind, start_shift, steps):
    start = np.random.default_rng(11).uniform(-2.0, 2.0, 64).astype(np.float32)
    result = wp.zeros(64, dtype=wp.float32)
    chain_launch(kind, wp.array(start, dtype=wp.float32), result, steps=steps)
    # float32 steps: each rounds by at most half an ulp (1.2e-7 for |x| < 4), and the chain forgets old errors at
    # rate 0.999, so the error stays under 1.2e-7 times min(steps, 1 / (1 - 0.999)); the starts and the eight-term
    # mean add up to eight more roundings.
    tolerance = 1.2e-7 * (min(steps, 1000) + 8)
    np.testing.assert_allclose(result.numpy(), chain_closed_form(start + start_shift, steps), rtol=0, atol=tolerance)


def test_recorded_launch_repeats_the_result():
    start = wp.array(np.linspace(0.0, 1.0, 16, dtype=np.float32), dtype=wp.float32)
    result = wp.zeros(16, dtype=wp.float32)
    launch = chain_launch("dependent", start, result, steps=100, record_cmd=True)
    launch.launch()
    np.testing.assert_allclose(result.numpy(), chain_closed_form(start.numpy(), 100), rtol=0, atol=2e-6)


def test_unknown_kind_is_refused():
    start = wp.zeros(4, dtype=wp.float32)
    with pytest.raises(ValueError, match="unknown calibration kernel"):
        chain_launch("sideways", start, wp.zeros(4, dtype=wp.float32), steps=1)


def test_thread_scaling_reports_both_kernels():
    scaling = thread_scaling(2, target_seconds=0.02, rounds=1)
    assert set(scaling) == {"dependent", "independent"}
    for row in scaling.values():
        assert row["steps"] >= 1
        assert row["serial_s"] > 0 and row["concurrent_s"] > 0
        np.testing.assert_allclose(row["speedup"], row["serial_s"] / row["concurrent_s"], rtol=1e-12)

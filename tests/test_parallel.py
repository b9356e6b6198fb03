"""Ranges of work per thread (warp_ao.parallel): cover, boundaries, and re-cutting to equal measured cost."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from warp_ao.parallel import BalancedRanges, run_sharded


def _covers(ranges, count):
    firsts = [first for first, _ in ranges]
    ends = [first + n for first, n in ranges]
    return firsts[0] == 0 and ends[-1] == count and firsts[1:] == ends[:-1] and all(n > 0 for _, n in ranges)


@pytest.mark.parametrize(
    ("count", "workers", "pieces", "expected"),
    [
        (370, 2, 1, [(0, 184), (184, 186)]),
        (370, 2, 2, [(0, 96), (96, 88), (184, 96), (280, 90)]),
        (100, 3, 1, [(0, 32), (32, 32), (64, 36)]),
        (10, 4, 2, [(0, 10)]),  # under one quantum per range: one range
        (40, 4, 2, [(0, 8), (8, 8), (16, 16), (32, 8)]),  # room for two workers' two ranges only
        (0, 2, 2, [(0, 0)]),
    ],
)
def test_first_cut_is_even(count, workers, pieces, expected):
    assert BalancedRanges(count, workers, pieces=pieces, quantum=8).ranges() == expected


@pytest.mark.parametrize(
    ("count", "workers", "heavy_share", "heavy_cost"),
    [
        (370, 2, 0.4, 3.0),  # a crowded region at the start
        (3000, 2, 0.1, 10.0),
        (1000, 4, 0.25, 2.0),
        (5000, 8, 0.05, 50.0),
    ],
)
def test_recut_equalises_measured_cost(count, workers, heavy_share, heavy_cost):
    # Items cost heavy_cost each in the first heavy_share of the range, 1 after: after four runs every range is
    # within one quantum's cost of an equal share.
    heavy = int(count * heavy_share)
    cost = np.where(np.arange(count) < heavy, heavy_cost, 1.0)
    balancer = BalancedRanges(count, workers, pieces=2, quantum=8)
    for _ in range(4):
        balancer.update([cost[first : first + n].sum() for first, n in balancer.ranges()])
    ranges = balancer.ranges()
    assert _covers(ranges, count)
    assert all(first % 8 == 0 for first, _ in ranges)
    shares = np.array([cost[first : first + n].sum() for first, n in ranges])
    assert len(ranges) == 2 * workers
    np.testing.assert_allclose(shares, cost.sum() / len(ranges), rtol=0, atol=8 * heavy_cost)


def test_zero_times_keep_the_cut():
    balancer = BalancedRanges(400, 2)
    before = balancer.ranges()
    balancer.update([0.0] * len(before))
    assert balancer.ranges() == before


def test_one_range_takes_all_the_cost():
    # Everything measured in the second range: the cut moves into it, and every range keeps at least a quantum.
    balancer = BalancedRanges(400, 4, pieces=1, quantum=16)
    balancer.update([0.0, 0.0, 0.0, 1.0])
    ranges = balancer.ranges()
    assert _covers(ranges, 400) and all(n >= 16 for _, n in ranges)
    assert ranges[-1][0] > 300


def test_run_launches_every_item_once_and_recuts():
    count = 1000
    seen = np.zeros(count, dtype=np.int64)

    def launch(first, n):
        seen[first : first + n] += 1
        # Work (pure Python, so thread time measures it) grows along the range: the even first cut is uneven in time.
        sum(k * k for k in range(n * (1 + first // 50) * 50))

    balancer = BalancedRanges(count, 2)
    with ThreadPoolExecutor(2) as pool:
        balancer.run(launch, pool)
        np.testing.assert_array_equal(seen, 1)
        first_worker = balancer.ranges()[: balancer.pieces]
        assert sum(n for _, n in first_worker) > count // 2  # the cheap start now holds more items
        balancer.run(launch, None)  # no pool: one launch over everything
    np.testing.assert_array_equal(seen, 2)


def test_run_sharded_covers_every_item_once():
    seen = np.zeros(1000, dtype=np.int64)

    def launch(first, n):
        seen[first : first + n] += 1

    run_sharded(launch, 1000, workers=2)
    np.testing.assert_array_equal(seen, 1)

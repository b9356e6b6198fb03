"""Sharding one Warp launch across threads.

A Warp CPU launch runs on one thread and releases the GIL, so a launch over N items can be split into contiguous
ranges launched from several Python threads at once. Every caller here computes each item independently of the
others, so the result does not depend on the split.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor

import warp as wp


def default_workers() -> int:
    """Worker threads used when none is given: every core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def run_sharded(
    launch: Callable[[int, int], None],
    count: int,
    *,
    workers: int,
    device="cpu",
    chunks_per_worker: int = 8,
    min_chunk: int = 64,
    pool: Executor | None = None,
) -> None:
    """Call ``launch(first, n)`` over contiguous ranges that cover ``[0, count)``, on ``workers`` threads.

    Args:
        launch: Launches the kernel for items ``first .. first + n - 1``.
        count: Number of items.
        workers: Threads; 1 (or a non-CPU device) launches once over everything.
        device: Warp device; GPU launches are not split.
        chunks_per_worker: More ranges than threads, so that uneven regions balance out.
        min_chunk: Smallest range worth its own launch.
        pool: A thread pool to reuse; default a pool for this call.
    """
    if count <= 0:
        return
    if workers <= 1 or count <= min_chunk or not wp.get_device(device).is_cpu:
        launch(0, count)
        return
    chunk = max(min_chunk, -(-count // (workers * chunks_per_worker)))
    starts = range(0, count, chunk)

    def run(first: int) -> None:
        launch(first, min(chunk, count - first))

    if pool is not None:
        list(pool.map(run, starts))  # map re-raises a launch's exception here
    else:
        with ThreadPoolExecutor(max_workers=workers) as own:
            list(own.map(run, starts))

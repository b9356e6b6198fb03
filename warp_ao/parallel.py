"""Sharding one Warp launch across threads.

A Warp CPU launch runs on one thread and releases the GIL, so a launch over N items can be split into contiguous
ranges launched from several Python threads at once. Every caller here computes each item independently of the
others, so the result does not depend on the split.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor

import numpy as np
import warp as wp


def checked_device(device: str) -> str:
    """The Warp device name ``device`` after checking this process has it.

    Raises:
        InputError: No such device here (a CUDA device on a machine without a driver, a typo), naming those there are.
    """
    from warp_ao.scene import InputError

    try:
        wp.get_device(device)
    except (ValueError, RuntimeError) as error:
        available = ", ".join(d.alias for d in wp.get_devices())
        raise InputError(f"device {device!r} is not available here ({error}); devices: {available}") from None
    return device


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


class BalancedRanges:
    """Contiguous ranges of ``[0, count)``, a few per worker, re-cut after every run so that they take equal time.

    Items differ in cost (a receiver in an armpit walks far more of the hierarchy than one on an open back), but
    from one frame to the next each costs about the same. So each run times its ranges (thread CPU seconds), and
    the next run cuts ``[0, count)`` where the measured cost, spread evenly over each range, reaches equal shares.
    Each worker runs ``pieces`` consecutive ranges, so the workers finish together without the many small
    launches (each with its own overhead, and a tail where one thread waits) that balancing by small chunks takes;
    more than one range per worker lets a cut find a crowded region in a few runs instead of creeping up on it.
    """

    def __init__(self, count: int, workers: int, *, pieces: int = 2, quantum: int = 8):
        """
        Args:
            count: Number of items.
            workers: Threads.
            pieces: Ranges per thread.
            quantum: Boundaries fall on multiples of this many items, and every range holds at least this many.
        """
        self.count = int(count)
        self.quantum = max(1, int(quantum))
        self.pieces = max(1, int(pieces))
        self.workers = max(1, min(int(workers), self.count // (self.quantum * self.pieces)))
        if self.workers == 1:
            self.pieces = 1
        self.parts = self.workers * self.pieces
        self.bounds = self._cut(np.linspace(0.0, self.count, self.parts + 1)[1:-1])

    def _cut(self, inner: np.ndarray) -> np.ndarray:
        """Boundaries ``[0, b_1, ..., count]`` from inner cut points: on multiples of ``quantum``, increasing by at
        least ``quantum``."""
        q = self.quantum
        bounds = [0]
        for k, point in enumerate(inner):
            room = (self.parts - 1 - k) * q  # what the ranges after this boundary need at least
            snapped = int(round(point / q)) * q
            bounds.append(min(max(snapped, bounds[-1] + q), self.count - room))
        bounds.append(self.count)
        return np.asarray(bounds, dtype=np.int64)

    def ranges(self) -> list[tuple[int, int]]:
        """``(first, n)`` of each range, in order; worker ``k`` runs the ``pieces`` ranges from ``k * pieces``."""
        return [(int(a), int(b - a)) for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]

    def update(self, seconds) -> None:
        """Re-cut after a run whose ranges took ``seconds`` (one per range of :meth:`ranges`, same order)."""
        seconds = np.maximum(np.asarray(seconds, dtype=np.float64), 0.0)
        total = float(seconds.sum())
        if self.parts <= 1 or not total > 0.0:
            return
        cumulative = np.concatenate([[0.0], np.cumsum(seconds)])
        targets = total * np.arange(1, self.parts) / self.parts
        self.bounds = self._cut(np.interp(targets, cumulative, self.bounds.astype(np.float64)))

    def run(self, launch: Callable[[int, int], None], pool: Executor | None, *, device="cpu") -> None:
        """Call ``launch(first, n)`` once per range, each worker's ranges in turn on ``pool``, then re-cut by the
        ranges' thread times. One launch over everything without a pool, with one worker, or on a GPU (whose
        launches are not split, as in :func:`run_sharded`)."""
        if pool is None or self.workers <= 1 or not wp.get_device(device).is_cpu:
            launch(0, self.count)
            return
        ranges = self.ranges()

        def worker(k: int) -> list[float]:
            seconds = []
            for item in ranges[k * self.pieces : (k + 1) * self.pieces]:
                start = time.thread_time()
                launch(*item)
                seconds.append(time.thread_time() - start)
            return seconds

        self.update([s for seconds in pool.map(worker, range(self.workers)) for s in seconds])

"""Host calibration: two reference kernels that tell how much a second CPU thread can add on this machine.

A Warp CPU launch runs on one thread, so a baker's speed-up from ``--workers`` is bounded by what the cores give
two threads at once. On virtual machines two "cores" are often the two hardware threads of one physical core
(simultaneous multithreading): a kernel that waits on long dependency chains (latency-bound) then still runs
twice as fast on two threads, because the one thread leaves most of the core idle, while a kernel that keeps the
core's arithmetic units busy with independent work (throughput-bound) gains far less. The disk method's
microbuffer is of the second kind, ray tracing closer to the first.

* :func:`dependent_chain_kernel`: one serial chain ``x <- a x + b`` per item (each step waits for the last);
* :func:`independent_chains_kernel`: eight such chains per item, interleaved (the core overlaps them).

Both compute the closed form ``x_n = a^n x_0 + b (1 - a^n) / (1 - a)`` (float32 rounding aside), which the tests
check. :func:`chain_launch` runs either over a range of items; :func:`thread_scaling` times both on one thread and
on several at once.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

CHAIN_SCALE = wp.constant(0.999)
CHAIN_STEP = wp.constant(0.001)


@wp.kernel
def dependent_chain_kernel(start: wp.array(dtype=wp.float32), steps: wp.int32, result: wp.array(dtype=wp.float32)):
    i = wp.tid()
    x = start[i]
    for _ in range(steps):
        x = x * CHAIN_SCALE + CHAIN_STEP
    result[i] = x


@wp.kernel
def independent_chains_kernel(start: wp.array(dtype=wp.float32), steps: wp.int32, result: wp.array(dtype=wp.float32)):
    i = wp.tid()
    x = start[i]
    # Eight chains from x, x + 1/8, ..., x + 7/8: no step of one waits on another.
    x0 = x
    x1 = x + 0.125
    x2 = x + 0.25
    x3 = x + 0.375
    x4 = x + 0.5
    x5 = x + 0.625
    x6 = x + 0.75
    x7 = x + 0.875
    for _ in range(steps):
        x0 = x0 * CHAIN_SCALE + CHAIN_STEP
        x1 = x1 * CHAIN_SCALE + CHAIN_STEP
        x2 = x2 * CHAIN_SCALE + CHAIN_STEP
        x3 = x3 * CHAIN_SCALE + CHAIN_STEP
        x4 = x4 * CHAIN_SCALE + CHAIN_STEP
        x5 = x5 * CHAIN_SCALE + CHAIN_STEP
        x6 = x6 * CHAIN_SCALE + CHAIN_STEP
        x7 = x7 * CHAIN_SCALE + CHAIN_STEP
    # The mean of the eight chains: the chain from their mean start, since each step is affine.
    result[i] = (x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7) * 0.125


def chain_launch(kind: str, start, result, *, steps: int, device: str = "cpu", record_cmd: bool = False):
    """Launch one calibration kernel over every item of ``start``.

    Args:
        kind: ``"dependent"`` (:func:`dependent_chain_kernel`) or ``"independent"``
            (:func:`independent_chains_kernel`).
        start: Start value of each item's chain, float32, shape [item_count].
        result: Output value after ``steps`` steps (the mean of the eight chains for ``"independent"``), float32,
            shape [item_count].
        steps: Steps per chain.
        device: Warp device.
        record_cmd: Pack the launch without running it and return it (a ``wp.Launch``).

    Returns:
        The recorded launch with ``record_cmd``, else None.
    """
    kernels = {"dependent": dependent_chain_kernel, "independent": independent_chains_kernel}
    if kind not in kernels:
        raise ValueError(f"unknown calibration kernel {kind!r}; choose from {', '.join(kernels)}")
    return wp.launch(
        kernels[kind],
        dim=start.shape[0],
        inputs=[start, int(steps)],
        outputs=[result],
        device=device,
        record_cmd=record_cmd,
    )


def chain_closed_form(start, steps: int):
    """``a^n x_0 + b (1 - a^n) / (1 - a)`` for the calibration chains (float64 numpy), shape of ``start``."""
    # The kernels step with the float32 constants.
    a, b = float(np.float32(CHAIN_SCALE)), float(np.float32(CHAIN_STEP))
    power = a ** int(steps)
    return np.asarray(start, dtype=np.float64) * power + b * (1.0 - power) / (1.0 - a)


def thread_scaling(workers: int, *, target_seconds: float = 0.3, rounds: int = 3, device: str = "cpu") -> dict:
    """Speed-up that ``workers`` threads give each calibration kernel on this machine.

    ``workers`` launches (each over its own arrays, about ``target_seconds`` long) run once after another and once
    all at the same time from a thread pool, best of ``rounds``: the ratio is what the machine adds per thread to a
    latency-bound kernel (``"dependent"``) and to a throughput-bound one (``"independent"``). Where two "cores" are
    the hardware threads of one physical core, the first is near ``workers`` and the second far below it.

    Args:
        workers: Threads, at least 1.
        target_seconds: Length of one launch; steps are scaled to it after a short trial.
        rounds: Timed rounds (the fastest counts).
        device: Warp device (a CPU).

    Returns:
        Per kernel kind: ``{"serial_s", "concurrent_s", "speedup", "steps"}`` (seconds of all launches in turn and
        at once, their ratio, steps per chain).
    """
    items = 256
    out = {}
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for kind in ("dependent", "independent"):
            starts = [
                wp.array(np.linspace(0.0, 1.0, items, dtype=np.float32) + k, dtype=wp.float32, device=device)
                for k in range(workers)
            ]
            results = [wp.zeros(items, dtype=wp.float32, device=device) for _ in range(workers)]
            steps = 1000
            chain_launch(kind, starts[0], results[0], steps=steps, device=device)  # compiles or loads
            while True:
                start = time.perf_counter()
                chain_launch(kind, starts[0], results[0], steps=steps, device=device)
                elapsed = time.perf_counter() - start
                if elapsed >= target_seconds / 4 or steps > 1 << 30:
                    break
                steps *= 4
            steps = max(1, int(steps * target_seconds / max(elapsed, 1e-9)))
            launches = [
                chain_launch(kind, a, r, steps=steps, device=device, record_cmd=True)
                for a, r in zip(starts, results, strict=True)
            ]
            serial = concurrent = math.inf
            for _ in range(rounds):
                start = time.perf_counter()
                for launch in launches:
                    launch.launch()
                serial = min(serial, time.perf_counter() - start)
                start = time.perf_counter()
                list(pool.map(lambda launch: launch.launch(), launches))
                concurrent = min(concurrent, time.perf_counter() - start)
            out[kind] = {"serial_s": serial, "concurrent_s": concurrent, "speedup": serial / concurrent, "steps": steps}
    return out

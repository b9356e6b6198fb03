"""How the disk method's time per frame grows with the element count, with the growth exponent fitted.

The scene is fixed (a 4 x 4 grid of spheres over a ground plane) and only its tessellation grows, from about 1k to
about 1M elements, so the fit measures the cost per element and not a change of geometry. For each size it times
the per-frame work (elements, hierarchy refit, the passes) warm, reports the node visits per receiver, and fits
``time = c * n^k`` by least squares in log-log. Near ``n log n`` the exponent is a little above 1; all-pairs would
be 2.

    python tools/scaling.py --max-elements 1000000 --workers 2
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import warp as wp

from warp_ao.cli import HelpFormatter
from warp_ao.occlusion import DiskOcclusion, DiskSettings
from warp_ao.parallel import default_workers
from warp_ao.scene import triangulate
from warp_ao.scenes import primitives


def sphere_field(segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sixteen spheres over a plane at a tessellation of ``segments`` around each sphere."""
    parts = []
    rings = max(4, segments // 2)
    for i in range(4):
        for j in range(4):
            center = (1.5 * i - 2.25, 0.55, 1.5 * j - 2.25)
            parts.append(primitives.uv_sphere(0.5, center, segments=segments, rings=rings))
    parts.append(primitives.grid_plane(8.0, max(4, segments * 2)))
    points, triangles, start = [], [], [0]
    for p, c, idx in parts:
        triangles.append(triangulate(c, idx) + start[-1])
        points.append(p)
        start.append(start[-1] + len(p))
    return np.concatenate(points), np.concatenate(triangles), np.asarray(start)


def measure(segments: int, *, workers: int, repeats: int, settings: DiskSettings) -> tuple[int, float, float]:
    points, triangles, start = sphere_field(segments)
    built = time.perf_counter()
    disk = DiskOcclusion(triangles, points, start, settings=settings, workers=workers)
    build_seconds = time.perf_counter() - built
    disk.compute(points)  # warm: kernels loaded, caches filled
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        disk.compute(points)
        times.append(time.perf_counter() - t0)
    disk.close()
    return len(points), float(np.median(times)), build_seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--max-elements", type=int, default=1_000_000, help="largest scene to time")
    parser.add_argument("--workers", type=int, default=default_workers(), help="threads per pass")
    parser.add_argument("--repeats", type=int, default=3, help="timed repetitions per size (median)")
    parser.add_argument("--refine", type=float, default=DiskSettings().refine, help="refinement threshold")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    settings = DiskSettings(refine=args.refine)
    rows = []
    segments = 8
    print("| elements | seconds per frame | microseconds per element | one-time grouping s |")
    print("|---|---|---|---|")
    while True:
        count = len(sphere_field(segments)[0])
        if count > args.max_elements * 1.1:
            break
        n, seconds, build = measure(segments, workers=args.workers, repeats=args.repeats, settings=settings)
        rows.append((n, seconds))
        print(f"| {n:,} | {seconds:.4f} | {1e6 * seconds / n:.2f} | {build:.2f} |", flush=True)
        segments = int(math.ceil(segments * math.sqrt(2)))
    n = np.array([r[0] for r in rows], dtype=np.float64)
    t = np.array([r[1] for r in rows], dtype=np.float64)
    exponent, _ = np.polyfit(np.log(n), np.log(t), 1)
    # For reference: the exponent a pure n log n cost would show over the same sizes.
    nlogn, _ = np.polyfit(np.log(n), np.log(n * np.log(n)), 1)
    print(
        f"fitted growth exponent k (time ~ n^k) over {int(n[0]):,}..{int(n[-1]):,} elements: {exponent:.3f} "
        f"(n log n over the same range: {nlogn:.3f}; all pairs: 2)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Seconds per frame of a bake, by stage, on a generated multi-mesh skinned scene.

Generates the demo figure at a chosen tessellation (default about 35k vertices in 7 meshes), then bakes it through
the public API with 1 worker and with every core, after a 2-frame first bake that compiles the kernels (``--cold``:
into an empty kernel cache) or loads them from Warp's cache. Prints a
table of seconds per frame per stage: reading USD (pose), skinning (points), elements and hierarchy refit,
occlusion passes, authoring time samples, and saving.

    python tools/benchmark.py --detail 2.6 --frames 24
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

import warp_ao
from warp_ao.cli import HelpFormatter
from warp_ao.parallel import default_workers
from warp_ao.scenes.demo import write_demo

STAGES = ("pose", "points", "elements", "occlusion", "author", "save")


def run(input_path: Path, output_path: Path, *, workers: int, method: str, samples: int) -> warp_ao.BakeSummary:
    return warp_ao.bake(input_path, output_path, workers=workers, method=method, samples=samples, parallel="threads")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--detail", type=float, default=2.6, help="demo tessellation scale (2.6 is about 35k vertices)")
    parser.add_argument("--frames", type=int, default=24, help="frames to bake")
    parser.add_argument("--method", default="disk", choices=("disk", "raytrace"))
    parser.add_argument("--samples", type=int, default=64, help="rays per vertex for --method raytrace")
    parser.add_argument("--input", type=Path, help="bake this USD file instead of a generated demo")
    parser.add_argument("--cold", action="store_true", help="compile every kernel afresh (an empty kernel cache)")
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    cold_cache = tempfile.TemporaryDirectory() if args.cold else None
    if cold_cache is not None:
        # Before Warp initialises: the first launches then compile instead of loading cached binaries.
        wp.config.kernel_cache_dir = cold_cache.name

    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        source = args.input or write_demo(folder / "bench.usdc", frames=args.frames, detail=args.detail)
        started = time.perf_counter()
        warp_ao.bake(source, folder / "warmup.usdc", frames="1:2", method=args.method, samples=args.samples)
        kind = "cold: compiling every kernel" if args.cold else "kernel-cache load"
        print(f"first bake of 2 frames ({kind}): {time.perf_counter() - started:.2f} s")
        cores = default_workers()
        rows = []
        for workers in sorted({1, cores}):
            summary = run(
                source, folder / f"out{workers}.usdc", workers=workers, method=args.method, samples=args.samples
            )
            rows.append((workers, summary))
        first = rows[0][1]
        print(
            f"scene: {source.name if args.input else 'demo'}, {first.element_count:,} elements in "
            f"{first.mesh_count} meshes, {first.frame_count} frames, method {args.method}"
        )
        print("stages: seconds per frame, summed over the threads that bake frames; total: wall seconds per frame")
        print("| workers | " + " | ".join(STAGES) + " | total s/frame |")
        print("|---" * (len(STAGES) + 2) + "|")
        for workers, summary in rows:
            cells = [f"{summary.stage_seconds.get(s, 0.0) / summary.frame_count:.4f}" for s in STAGES]
            print(f"| {workers} | " + " | ".join(cells) + f" | {summary.seconds_per_frame:.4f} |")
        if len(rows) > 1:
            speedup = rows[0][1].seconds_per_frame / rows[-1][1].seconds_per_frame
            print(f"speed-up with {rows[-1][0]} workers: {speedup:.2f}x")
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        print(f"peak RSS: {peak:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

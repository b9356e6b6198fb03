"""Seconds per frame and peak memory of whole bakes of the crowd scene, from 10k to 1M elements.

For each target element count it writes the crowd (:mod:`warp_ao.scenes.crowd`: demo figures on a ground plane,
time-offset so they move out of step) and bakes ``--frames`` frames with ``warp_ao.bake`` in a fresh process, which
reports the bake's seconds per frame (reading poses, skinning, elements, hierarchy refit, passes, authoring) and
its peak resident memory (``ru_maxrss``; the largest worker process too, with ``--workers`` > 1). It then fits
``s/frame = c * n^k`` in log-log and compares each point with ``n log n`` scaled through the middle size. The chart
(log-log time per frame and peak RSS against elements) and a CSV go to ``docs/figures/scaling/``.

    python tools/crowd_scaling.py                       # 10k, 30k, 100k, 300k, 1M elements, 3 frames, 1 worker
    python tools/crowd_scaling.py --elements 10000 100000 --frames 5 --workers 2
    python tools/crowd_scaling.py --max-solid-angle 0.1 --out /tmp/crowd   # another group-opening threshold
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIGURES = REPO / "docs" / "figures" / "scaling"


def run_one(path: str, frames: int, workers: int, max_solid_angle: float | None = None) -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import warp_ao

    with tempfile.TemporaryDirectory() as tmp:
        summary = warp_ao.bake(
            path, Path(tmp) / "out.usdc", frames=f"1:{frames}", workers=workers, max_solid_angle=max_solid_angle
        )
        size = (Path(tmp) / "out.usdc").stat().st_size
    print(
        json.dumps(
            {
                "elements": summary.element_count,
                "meshes": summary.mesh_count,
                "seconds_per_frame": summary.seconds_per_frame,
                "seconds": summary.seconds,
                "parallel": summary.parallel,
                "stage_seconds": summary.stage_seconds,
                "output_bytes": size,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
            }
        )
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=4, metavar=("SCENE", "FRAMES", "WORKERS", "MSA"), help=argparse.SUPPRESS)
    parser.add_argument(
        "--elements", type=int, nargs="+", default=[10_000, 30_000, 100_000, 300_000, 1_000_000], help="targets"
    )
    parser.add_argument("--frames", type=int, default=3, help="frames baked per size")
    parser.add_argument("--workers", type=int, default=1, help="workers (1: one thread, a clean per-element cost)")
    parser.add_argument("--detail", type=float, default=1.0, help="figure tessellation")
    parser.add_argument(
        "--max-solid-angle", type=float, help="the disk method's max_solid_angle (default: the library's default)"
    )
    parser.add_argument("--out", type=Path, default=FIGURES, help="folder of the chart and CSV")
    args = parser.parse_args(argv)
    if args.one:
        run_one(
            args.one[0], int(args.one[1]), int(args.one[2]), None if args.one[3] == "default" else float(args.one[3])
        )
        return 0

    from warp_ao.scenes.crowd import characters_for, write_crowd

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for target in args.elements:
            characters = characters_for(target, args.detail)
            scene = write_crowd(
                Path(tmp) / f"crowd_{target}.usdc", characters=characters, frames=24, detail=args.detail
            )
            msa = "default" if args.max_solid_angle is None else repr(args.max_solid_angle)
            command = [sys.executable, __file__, "--one", str(scene), str(args.frames), str(args.workers), msa]
            t0 = time.perf_counter()
            result = subprocess.run(command, capture_output=True, text=True, timeout=7200)
            if result.returncode != 0:
                raise RuntimeError(f"bake of {scene} failed:\n{result.stderr}")
            row = json.loads(result.stdout.strip().splitlines()[-1])
            row.update(characters=characters, process_seconds=time.perf_counter() - t0, load=os.getloadavg()[0])
            rows.append(row)
            scene.unlink()
            worker = f" (largest worker {row['worker_peak_rss_mb']:.0f} MB)" if args.workers > 1 else ""
            print(
                f"{row['elements']:>10,} elements ({characters} figures): {row['seconds_per_frame']:.3f} s/frame, "
                f"peak RSS {row['peak_rss_mb']:.0f} MB{worker}, load {row['load']:.2f}",
                flush=True,
            )
    import numpy as np

    n = np.array([r["elements"] for r in rows], dtype=np.float64)
    t = np.array([r["seconds_per_frame"] for r in rows])
    k, log_c = np.polyfit(np.log(n), np.log(t), 1) if len(rows) > 1 else (float("nan"), 0.0)
    mid = len(rows) // 2
    nlogn = t[mid] * (n * np.log(n)) / (n[mid] * math.log(n[mid]))
    print(f"\nfit: s/frame = {math.exp(log_c):.3g} * n^{k:.3f}  (n log n over this range would fit near 1.05-1.1)")
    print(f"{'elements':>10} {'s/frame':>8} {'n log n':>8} {'ratio':>6} {'peak RSS MB':>11} {'bytes/elem':>10}")
    for r, ref in zip(rows, nlogn, strict=True):
        print(
            f"{r['elements']:>10,} {r['seconds_per_frame']:>8.3f} {ref:>8.3f} {r['seconds_per_frame'] / ref:>6.2f} "
            f"{r['peak_rss_mb']:>11.0f} {r['peak_rss_mb'] * 2**20 / r['elements']:>10.0f}"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "crowd_scaling.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["elements", "characters", "frames", "workers", "seconds_per_frame", "peak_rss_mb", "load"])
        for r in rows:
            writer.writerow(
                [r["elements"], r["characters"], args.frames, args.workers, f"{r['seconds_per_frame']:.4f}",
                 f"{r['peak_rss_mb']:.1f}", f"{r['load']:.2f}"]
            )  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax_t.loglog(n, t, "o-", label="measured")
    ax_t.loglog(n, nlogn, "--", color="grey", label="n log n (through the middle size)")
    ax_t.set_xlabel("elements (vertices)")
    ax_t.set_ylabel("seconds per frame")
    ax_t.set_title(f"Crowd bake: s/frame, fit n^{k:.2f} ({args.workers} worker{'s' if args.workers > 1 else ''})")
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend()
    ax_m.loglog(n, [r["peak_rss_mb"] for r in rows], "o-", color="C1", label="baking process")
    if args.workers > 1:
        ax_m.loglog(n, [r["worker_peak_rss_mb"] for r in rows], "s--", color="C2", label="largest worker")
    ax_m.set_xlabel("elements (vertices)")
    ax_m.set_ylabel("peak RSS (MB)")
    ax_m.set_title(f"Peak memory ({args.frames} frames)")
    ax_m.grid(True, which="both", alpha=0.3)
    ax_m.legend()
    fig.tight_layout()
    fig.savefig(args.out / "crowd_scaling.png", dpi=120)
    print(f"wrote {args.out / 'crowd_scaling.png'} and {args.out / 'crowd_scaling.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

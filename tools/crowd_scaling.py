"""Seconds per frame and peak memory of whole bakes of the crowd scene, from 10k to 1M elements.

For each target element count it writes the crowd (:mod:`warp_ao.scenes.crowd`: demo figures on a ground plane,
time-offset so they move out of step) and bakes ``--frames`` frames with ``warp_ao.bake`` in a fresh process, which
reports the bake's seconds per frame (reading poses, skinning, elements, hierarchy refit, passes, authoring) and
its peak resident memory (``ru_maxrss``; the largest worker process too, with ``--workers`` > 1). It then fits
``s/frame = c * n^k`` in log-log, and ``s/frame = n * (a + b ln n)`` (n log n with an offset: ``b n ln(n / n0)``),
and compares each point with ``n log n`` scaled through the middle size. The chart (log-log time per frame and peak
RSS against elements) and a CSV go to ``docs/figures/scaling/``.

``--sample-receivers K`` reaches further (4M elements and more) without baking every receiver: in a fresh process per
size it builds the bake's own scene, elements and hierarchy (every element occludes), but walks only K receivers
drawn at random (seed 7), on one thread. It reports the microseconds a receiver takes, what its walk did (nodes
visited, far footprints, near triangles: :meth:`warp_ao.DiskOcclusion.walk_counts`) and the seconds a frame they
project for every receiver: skinning, elements and refit as measured, plus receivers times the per-receiver time (the
best of ``--frames`` frames after the first). It writes ``crowd_sampled.csv`` and ``crowd_sampled.png``.

    python tools/crowd_scaling.py                       # 10k, 30k, 100k, 300k, 1M elements, 3 frames, 1 worker
    python tools/crowd_scaling.py --elements 10000 100000 --frames 5 --workers 2
    python tools/crowd_scaling.py --max-solid-angle 0.1 --out /tmp/crowd   # another group-opening threshold
    python tools/crowd_scaling.py --sample-receivers 4000 --elements 30000 300000 1000000 4000000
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


def run_sampled(path: str, frames: int, sample: int) -> None:
    """One size of ``--sample-receivers``: print a JSON line of the per-receiver cost and walk counts."""
    import numpy as np
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warp_ao.geometry import SceneGeometry
    from warp_ao.occlusion import DiskOcclusion
    from warp_ao.usd.reader import StageReader

    reader = StageReader(path)
    times = reader.frames()
    geometry = SceneGeometry(reader.scene)
    geometry.update(reader.grouping_pose())  # grouped by the first frame, as a bake groups
    grouping = geometry.check_finite()
    count = geometry.vertex_count
    receivers = np.sort(np.random.default_rng(7).choice(count, size=min(sample, count), replace=False))
    t0 = time.perf_counter()
    disk = DiskOcclusion(geometry.triangles, grouping, geometry.mesh_vertex_start, receivers=receivers, workers=1)
    build = time.perf_counter() - t0
    rows = []
    for t in times[: max(frames, 2)]:
        t0 = time.perf_counter()
        points = geometry.update(reader.pose(t))
        wp.synchronize()
        t1 = time.perf_counter()
        disk.update(points)
        wp.synchronize()
        t2 = time.perf_counter()
        disk.compute()
        rows.append((t1 - t0, t2 - t1, time.perf_counter() - t2))
    walk = disk.walk_counts().astype(np.float64)
    # The first frame packs the launches; the best later frame is the least disturbed by the host.
    points_s, update_s, walk_s = (min(r[k] for r in rows[1:]) for k in range(3))
    per_receiver = walk_s / len(receivers)
    print(
        json.dumps(
            {
                "elements": count,
                "receivers": len(receivers),
                "build_seconds": build,
                "points_seconds": points_s,
                "update_seconds": update_s,
                "us_per_receiver": per_receiver * 1e6,
                "projected_seconds_per_frame": points_s + update_s + per_receiver * count,
                "visited": float(walk[:, 0].mean()),
                "footprints": float(walk[:, 1].mean()),
                "near_triangles": float(walk[:, 2].mean()),
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }
        )
    )


def nlogn_fit(n, per_element):
    """Least-squares ``per_element = a + b ln n``: returns ``(a, b, n0)`` with ``n0 = exp(-a / b)``."""
    import numpy as np

    b, a = np.polyfit(np.log(n), per_element, 1)
    return a, b, math.exp(-a / b) if b > 0 else float("nan")


def crowd_rows(args, options, what: str):
    """Write each ``--elements`` crowd and run ``this script *options(scene)`` on it in a fresh process; yields each
    size's JSON row with ``characters``, ``process_seconds`` and ``load`` added."""
    from warp_ao.scenes.crowd import characters_for, write_crowd

    with tempfile.TemporaryDirectory() as tmp:
        for target in args.elements:
            characters = characters_for(target, args.detail)
            scene = write_crowd(
                Path(tmp) / f"crowd_{target}.usdc", characters=characters, frames=24, detail=args.detail
            )
            t0 = time.perf_counter()
            result = subprocess.run(
                [sys.executable, __file__, *options(scene)], capture_output=True, text=True, timeout=7200
            )
            if result.returncode != 0:
                raise RuntimeError(f"{what} of {scene} failed:\n{result.stderr}")
            row = json.loads(result.stdout.strip().splitlines()[-1])
            row.update(characters=characters, process_seconds=time.perf_counter() - t0, load=os.getloadavg()[0])
            scene.unlink()
            yield row


def sampled(args) -> int:
    """``--sample-receivers``: per-receiver cost and walk counts against element count (see the module docstring)."""
    import numpy as np

    rows = []
    options = lambda scene: ["--one-sampled", str(scene), str(args.frames), str(args.sample_receivers)]  # noqa: E731
    for row in crowd_rows(args, options, "sampled walk"):
        rows.append(row)
        print(
            f"{row['elements']:>10,} elements ({row['characters']} figures): {row['us_per_receiver']:.1f} us a "
            f"receiver, {row['visited']:.0f} nodes visited, {row['footprints']:.0f} footprints, "
            f"{row['near_triangles']:.1f} near triangles; projected {row['projected_seconds_per_frame']:.2f} "
            f"s/frame; peak RSS {row['peak_rss_mb']:.0f} MB, load {row['load']:.2f}",
            flush=True,
        )
    n = np.array([r["elements"] for r in rows], dtype=np.float64)
    us = np.array([r["us_per_receiver"] for r in rows])
    visited = np.array([r["visited"] for r in rows])
    if len(rows) > 1:
        for name, values in (("us per receiver", us), ("nodes visited", visited)):
            a, b, n0 = nlogn_fit(n, values)
            worst = np.abs((a + b * np.log(n)) / values - 1).max()
            print(f"{name} = {a:.4g} + {b:.4g} ln n  (= {b:.4g} ln(n / {n0:.0f})), worst residual {worst:.1%}")
    args.out.mkdir(parents=True, exist_ok=True)
    columns = ["elements", "characters", "receivers", "us_per_receiver", "visited", "footprints", "near_triangles",
               "points_seconds", "update_seconds", "projected_seconds_per_frame", "peak_rss_mb", "load"]  # fmt: skip
    with open(args.out / "crowd_sampled.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for r in rows:
            writer.writerow([r[c] if isinstance(r[c], int) else f"{r[c]:.4f}" for c in columns])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_v) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax_t.semilogx(n, us, "o-", label="measured")
    ax_v.semilogx(n, visited, "o-", color="C1", label="measured")
    if len(rows) > 1:
        for ax, values in ((ax_t, us), (ax_v, visited)):
            a, b, n0 = nlogn_fit(n, values)
            ax.semilogx(n, a + b * np.log(n), "--", color="grey", label=f"{b:.3g} ln(n / {n0:.0f})")
    ax_t.set_ylabel("microseconds per receiver")
    ax_t.set_title(f"Crowd: walk time per receiver ({rows[0]['receivers']:,} sampled, 1 thread)")
    ax_v.set_ylabel("nodes visited per receiver")
    ax_v.set_title("Crowd: nodes a receiver's walk visits")
    for ax in (ax_t, ax_v):
        ax.set_xlabel("elements (vertices), log scale")
        ax.set_ylim(bottom=0)
    save_chart(fig, (ax_t, ax_v), args.out, "crowd_sampled")
    return 0


def save_chart(fig, axes, out: Path, stem: str) -> None:
    """Grid and legend on every axis, then ``out/stem.png`` beside the ``out/stem.csv`` already written."""
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{stem}.png", dpi=120)
    print(f"wrote {out / (stem + '.png')} and {out / (stem + '.csv')}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=4, metavar=("SCENE", "FRAMES", "WORKERS", "MSA"), help=argparse.SUPPRESS)
    parser.add_argument("--one-sampled", nargs=3, metavar=("SCENE", "FRAMES", "SAMPLE"), help=argparse.SUPPRESS)
    parser.add_argument(
        "--elements", type=int, nargs="+", default=[10_000, 30_000, 100_000, 300_000, 1_000_000], help="targets"
    )
    parser.add_argument("--frames", type=int, default=3, help="frames baked per size")
    parser.add_argument("--workers", type=int, default=1, help="workers (1: one thread, a clean per-element cost)")
    parser.add_argument("--detail", type=float, default=1.0, help="figure tessellation")
    parser.add_argument(
        "--max-solid-angle", type=float, help="the disk method's max_solid_angle (default: the library's default)"
    )
    parser.add_argument(
        "--sample-receivers",
        type=int,
        default=0,
        help="walk only this many random receivers per size and project the frame (0: bake every receiver)",
    )
    parser.add_argument("--out", type=Path, default=FIGURES, help="folder of the chart and CSV")
    args = parser.parse_args(argv)
    if args.one_sampled:
        run_sampled(args.one_sampled[0], int(args.one_sampled[1]), int(args.one_sampled[2]))
        return 0
    if args.sample_receivers > 0:
        if args.max_solid_angle is not None or args.workers != 1:
            parser.error("--sample-receivers walks the defaults on one thread (no --max-solid-angle or --workers)")
        return sampled(args)
    if args.one:
        run_one(
            args.one[0], int(args.one[1]), int(args.one[2]), None if args.one[3] == "default" else float(args.one[3])
        )
        return 0

    rows = []
    msa = "default" if args.max_solid_angle is None else repr(args.max_solid_angle)
    options = lambda scene: ["--one", str(scene), str(args.frames), str(args.workers), msa]  # noqa: E731
    for row in crowd_rows(args, options, "bake"):
        rows.append(row)
        worker = f" (largest worker {row['worker_peak_rss_mb']:.0f} MB)" if args.workers > 1 else ""
        print(
            f"{row['elements']:>10,} elements ({row['characters']} figures): {row['seconds_per_frame']:.3f} "
            f"s/frame, peak RSS {row['peak_rss_mb']:.0f} MB{worker}, load {row['load']:.2f}",
            flush=True,
        )
    import numpy as np

    n = np.array([r["elements"] for r in rows], dtype=np.float64)
    t = np.array([r["seconds_per_frame"] for r in rows])
    k, log_c = np.polyfit(np.log(n), np.log(t), 1) if len(rows) > 1 else (float("nan"), 0.0)
    mid = len(rows) // 2
    nlogn = t[mid] * (n * np.log(n)) / (n[mid] * math.log(n[mid]))
    print(f"\nfit: s/frame = {math.exp(log_c):.3g} * n^{k:.3f}  (n log n through the origin would fit near 1.05-1.1)")
    if len(rows) > 2:
        a, b, n0 = nlogn_fit(n, t / n)
        worst = np.abs(n * (a + b * np.log(n)) / t - 1).max()
        print(f"fit: s/frame = {b:.4g} n ln(n / {n0:.0f}), worst residual {worst:.1%}")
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
    ax_m.loglog(n, [r["peak_rss_mb"] for r in rows], "o-", color="C1", label="baking process")
    if args.workers > 1:
        ax_m.loglog(n, [r["worker_peak_rss_mb"] for r in rows], "s--", color="C2", label="largest worker")
    ax_m.set_xlabel("elements (vertices)")
    ax_m.set_ylabel("peak RSS (MB)")
    ax_m.set_title(f"Peak memory ({args.frames} frames)")
    save_chart(fig, (ax_t, ax_m), args.out, "crowd_scaling")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

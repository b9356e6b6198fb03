"""Threads against processes: one worker against N on the demo and CesiumMan, with start-up cost per worker.

Every configuration runs as its own ``python tools/workers.py --one ...`` process (so imports and process start are
counted the way a user's ``warp-ao bake`` pays them) and prints one JSON line; the table reports the median of
``--repeat`` runs of

* ``bake s``: wall time of :func:`warp_ao.bake` (reading, worker start, frames, merging, saving),
* ``process s``: wall time of the whole process (Python start and imports included),

and the speed-up of each over ``--workers 1``; the repeats run in rounds of every configuration in turn. Every output
is compared bit for bit with the one-worker bake.
``cpu s`` is the CPU time of the run and its worker processes (what the work costs regardless of other load on
the machine). ``--cold`` runs each configuration with an empty Warp kernel cache (``WARP_CACHE_PATH``): the main
process then compiles every kernel once, and each worker's report shows it compiled nothing (``compiled`` column).

Before and after the bakes it also times two reference kernels (:mod:`warp_ao.kernels.calibration`) on one thread
and on N at once: a latency-bound one (dependent chains) and a throughput-bound one (independent chains). What they
gain from N threads bounds what a bake can gain here, and shows when the machine's cores share execution units.

``--memory`` instead bakes the demo for 10 and for 1,000 frames (1 worker, and N worker processes) and reports the
peak resident memory of the baking process and of its largest worker process.

Usage::

    python tools/workers.py                   # demo (5k vertices, 48 frames) and CesiumMan, 1 and 2 workers
    python tools/workers.py --workers 1 2 4 --repeat 5 --json workers.json
    python tools/workers.py --memory          # peak RSS for 10 and 1,000 frames
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CESIUM_MAN = REPO.parent / "shared" / "assets" / "characters" / "CesiumMan.usdz"


def run_one(args) -> None:
    """Bake once in this process and print a JSON line (the ``--one`` mode)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import warp_ao

    summary = warp_ao.bake(
        args.input, args.output, frames=args.frames, workers=args.workers_one, parallel=args.parallel
    )
    print(
        json.dumps(
            {
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
                "bake_seconds": summary.seconds,
                "seconds_per_frame": summary.seconds_per_frame,
                "parallel": summary.parallel,
                "workers": summary.workers,
            }
        )
    )


def measure(scene: Path, frames: str | None, workers: int, parallel: str, out: Path, env: dict) -> dict:
    command = [sys.executable, __file__, "--one", str(scene), str(out), "--workers-one", str(workers)]
    command += ["--parallel", parallel] + (["--frames", frames] if frames else [])
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=3600)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr}")
    row = json.loads(result.stdout.strip().splitlines()[-1])
    row["process_seconds"] = wall
    row["cpu_seconds"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return row


def memory(args) -> int:
    """Peak RSS of 10 and 1,000 frame bakes of the demo."""
    from warp_ao.scenes.demo import write_demo

    print(f"{'frames':>6} {'workers':>7} {'mode':>8} {'bake s':>7} {'peak RSS MB':>11} {'worker peak MB':>14}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for frames in (10, 1000):
            scene = write_demo(tmp / f"demo{frames}.usdc", frames=frames)
            for workers, mode in ((1, "threads"), (max(args.workers), "frames")):
                row = measure(scene, None, workers, mode, tmp / f"out{frames}_{mode}.usdc", dict(os.environ))
                print(
                    f"{frames:>6} {workers:>7} {mode:>8} {row['bake_seconds']:>7.1f} {row['peak_rss_mb']:>11.0f} "
                    f"{row['worker_peak_rss_mb'] if mode == 'frames' else 0:>14.0f}",
                    flush=True,
                )
    load = os.getloadavg()
    print(f"load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    return 0


def identical(a: Path, b: Path) -> bool:
    import numpy as np

    from warp_ao.usd.reader import read_baked_primvar

    for name in ("ao", "bentNormal", "displayColor"):
        x, y = read_baked_primvar(a, name), read_baked_primvar(b, name)
        if x.keys() != y.keys():
            return False
        for mesh in x:
            if x[mesh].keys() != y[mesh].keys():
                return False
            if not all(np.array_equal(x[mesh][t], y[mesh][t]) for t in x[mesh]):
                return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--one", nargs=2, metavar=("INPUT", "OUTPUT"), help=argparse.SUPPRESS)
    parser.add_argument("--workers-one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--parallel", default="auto", help=argparse.SUPPRESS)
    parser.add_argument("--frames", help=argparse.SUPPRESS)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare")
    parser.add_argument("--repeat", type=int, default=3, help="runs per configuration (median reported)")
    parser.add_argument("--cold", action="store_true", help="every run starts with an empty Warp kernel cache")
    parser.add_argument("--json", type=Path, help="also write every run as JSON here")
    parser.add_argument("--memory", action="store_true", help="peak RSS of 10 and 1,000 frame bakes instead")
    args = parser.parse_args(argv)
    if args.one:
        args.input, args.output = args.one
        args.workers_one = args.workers_one or 1
        run_one(args)
        return 0
    if args.memory:
        return memory(args)

    from warp_ao.kernels.calibration import thread_scaling
    from warp_ao.scenes.demo import write_demo

    calibration = {w: thread_scaling(w) for w in args.workers if w > 1}
    for w, kinds in calibration.items():
        print(
            f"host: {w} threads run a latency-bound kernel {kinds['dependent']['speedup']:.2f}x and a "
            f"throughput-bound kernel {kinds['independent']['speedup']:.2f}x as fast as one",
            flush=True,
        )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scenes = [("demo (5k vertices)", write_demo(tmp / "demo.usda", frames=48), "1:48")]
        if CESIUM_MAN.exists():
            scenes.append(("CesiumMan (3.3k vertices)", CESIUM_MAN, "1:48"))
        else:
            print(f"{CESIUM_MAN} is absent: demo only")
        configs = [(1, "threads")] + [(w, mode) for w in args.workers if w > 1 for mode in ("threads", "frames")]
        for label, scene, frames in scenes:
            reference = None
            # Rounds of every configuration in turn (one run each), so that a drift of the host's speed over the
            # minutes the runs take lands on all of them alike instead of on whichever ran last.
            runs_of = {config: [] for config in configs}
            for repeat in range(args.repeat):
                for workers, mode in configs:
                    env = dict(os.environ)
                    if args.cold:
                        env["WARP_CACHE_PATH"] = tempfile.mkdtemp(dir=tmp, prefix="cache-")
                    out = tmp / f"{scene.stem}_{workers}_{mode}_{repeat}.usdc"
                    runs_of[(workers, mode)].append(measure(scene, frames, workers, mode, out, env))
                    if reference is None:
                        reference = out
                    elif repeat == 0 and not identical(out, reference):
                        raise RuntimeError(f"{out} differs from {reference}")
            for (workers, mode), runs in runs_of.items():
                row = {
                    "scene": label,
                    "workers": workers,
                    "parallel": mode,
                    "bake_seconds": statistics.median(r["bake_seconds"] for r in runs),
                    "process_seconds": statistics.median(r["process_seconds"] for r in runs),
                    "seconds_per_frame": statistics.median(r["seconds_per_frame"] for r in runs),
                    "cpu_seconds": statistics.median(r["cpu_seconds"] for r in runs),
                    "worker_start_seconds": [w["since_start_seconds"] or 0.0 for r in runs for w in r["workers"]],
                    "worker_setup_seconds": [w["setup_seconds"] for r in runs for w in r["workers"]],
                    "compiled_in_workers": sorted(
                        {m for r in runs for w in r["workers"] for m in w["compiled_modules"]}
                    ),
                    "runs": runs,
                }
                rows.append(row)
                print(f"  {label}: {workers} workers, {mode}: bake {row['bake_seconds']:.2f} s", flush=True)
    load = os.getloadavg()
    print(f"\nload average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    header = (
        f"{'scene':28} {'workers':>7} {'mode':>8} {'bake s':>7} {'speed-up':>8} {'process s':>9} {'speed-up':>8} "
        f"{'cpu s':>6} {'worker start s':>14} {'compiled':>8}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        base = next(r for r in rows if r["scene"] == row["scene"] and r["workers"] == 1)
        starts = row["worker_start_seconds"]
        start = f"{statistics.median(starts):.2f}" if starts else "-"
        print(
            f"{row['scene']:28} {row['workers']:>7} {row['parallel']:>8} {row['bake_seconds']:>7.2f} "
            f"{base['bake_seconds'] / row['bake_seconds']:>7.2f}x {row['process_seconds']:>9.2f} "
            f"{base['process_seconds'] / row['process_seconds']:>7.2f}x {row['cpu_seconds']:>6.2f} {start:>14} "
            f"{len(row['compiled_in_workers']):>8}"
        )
    # Again after the bakes: the machine's share of a second thread can change while they run (a virtual machine's
    # two cores may land on one physical core for a while).
    calibration_after = {w: thread_scaling(w) for w in calibration}
    for w, kinds in calibration.items():
        after = calibration_after[w]
        print(
            f"\nHost calibration ({w} threads against 1, warp_ao.kernels.calibration), before / after the bakes: "
            f"latency-bound kernel {kinds['dependent']['speedup']:.2f}x / {after['dependent']['speedup']:.2f}x, "
            f"throughput-bound kernel {kinds['independent']['speedup']:.2f}x / {after['independent']['speedup']:.2f}x"
        )
    if args.json:
        out = {"host_calibration": {"before": calibration, "after": calibration_after}, "rows": rows}
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

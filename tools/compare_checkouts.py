"""Two or more checkouts' warm frames, timed interleaved, and whether they compute the same values bit for bit.

A change meant to leave the results as they are (a faster kernel, a refactor) is checked and timed here: each
interpreter (``--python``, one per checkout, each with its checkout installed) bakes the same frame of the same scene
in a fresh process, with the default settings, grouped as a bake groups; the processes are alternated ``--rounds``
times so that the host's drift falls on every checkout alike. Each process times ``--frames`` warm frames of
:meth:`warp_ao.frames.FrameBaker.frame` after one warm-up frame (CPU seconds of the process, every thread, and wall
seconds) and hashes the accessibility it returned. The report gives each checkout's median and fastest frame, the
ratio of medians to the first checkout's, and whether every checkout's values match the first's.

    python tools/compare_checkouts.py --python ../before/.venv/bin/python,.venv/bin/python --scenes demo,assembly
    python tools/compare_checkouts.py --python A,B ../shared/assets/characters/CesiumMan.usdz --workers 2

Generated scenes (``--scenes``) are written by this checkout's generators into ``--cache``, so every
checkout reads the same file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from warp_ao.cli import HelpFormatter


def run_child(args) -> None:
    """One checkout's process: warm frames of the middle frame, printed as one JSON line."""
    import numpy as np
    import warp as wp

    wp.config.quiet = True
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    reader = StageReader(args.inputs[0])
    times = reader.frames()
    pose = reader.pose(times[len(times) // 2])
    baker = FrameBaker(reader.scene, workers=args.workers, grouping_pose=reader.grouping_pose())
    result = baker.frame(pose)
    cpu, wall = [], []
    for _ in range(args.frames):
        c0, w0 = time.process_time(), time.perf_counter()
        result = baker.frame(pose)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    values = np.concatenate([np.asarray(mesh_values, dtype=np.float32).ravel() for _, mesh_values, _ in result])
    digest = hashlib.sha256(values.tobytes()).hexdigest()[:16]
    sys.stdout.write(json.dumps({"cpu": cpu, "wall": wall, "digest": digest, "mean": float(values.mean())}) + "\n")


def scene_paths(args) -> list[Path]:
    """The inputs, then the generated scenes written into the cache."""
    paths = [Path(p) for p in args.inputs]
    if args.scenes:
        from warp_ao.scenes.failures import SCENES

        args.cache.mkdir(parents=True, exist_ok=True)
        for name in args.scenes.split(","):
            if name not in SCENES:
                raise SystemExit(f"error: unknown scene {name!r}; choose from {', '.join(SCENES)}")
            path = args.cache / f"{name}_{args.detail:g}.usda"
            if not path.exists():
                SCENES[name](path, frames=3, detail=args.detail)
            paths.append(path)
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("inputs", nargs="*", help="USD files")
    parser.add_argument("--python", required=True, help="comma list of interpreters, one per checkout")
    parser.add_argument("--scenes", default="", help="comma list of generated scenes (warp_ao.scenes.failures.SCENES)")
    parser.add_argument("--detail", type=float, default=1.0, help="tessellation of the generated scenes")
    parser.add_argument("--frames", type=int, default=3, help="warm frames timed per process")
    parser.add_argument("--rounds", type=int, default=3, help="times each checkout's process runs, alternated")
    parser.add_argument("--workers", type=int, default=1, help="threads of the bake (1: CPU seconds are the kernel's)")
    parser.add_argument(
        "--cache", type=Path, default=Path(tempfile.gettempdir()) / "warp-ao-compare", help="generated scenes"
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        run_child(args)
        return 0
    pythons = [p for p in args.python.split(",") if p]
    if args.frames < 1 or args.rounds < 1 or args.workers < 1:
        parser.error("--frames, --rounds and --workers must be at least 1")
    rows = []
    for path in scene_paths(args):
        samples = {p: [] for p in pythons}
        digests = {p: set() for p in pythons}
        for _ in range(args.rounds):
            for python in pythons:
                command = [python, __file__, str(path), "--python", python, "--child"]
                command += ["--frames", str(args.frames), "--workers", str(args.workers)]
                done = subprocess.run(command, capture_output=True, text=True)
                if done.returncode != 0:
                    sys.stderr.write(f"error: {python} on {path}: {done.stderr.strip().splitlines()[-1:]}\n")
                    return 1
                record = json.loads(done.stdout.strip().splitlines()[-1])
                samples[python] += record["cpu"] if args.workers == 1 else record["wall"]
                digests[python].add(record["digest"])
        first = statistics.median(samples[pythons[0]])
        for python in pythons:
            median = statistics.median(samples[python])
            same = digests[python] == digests[pythons[0]] and len(digests[python]) == 1
            rows.append((path.name, python, median, min(samples[python]), median / first, same, len(samples[python])))
    unit = "CPU s" if args.workers == 1 else f"wall s ({args.workers} threads)"
    print(f"| scene | checkout | median {unit} | fastest | vs first | same values | frames |")
    print("|---|---|---:|---:|---:|---|---:|")
    for name, python, median, fastest, ratio, same, count in rows:
        mark = "yes" if same else "NO"
        print(f"| {name} | {python} | {median:.4f} | {fastest:.4f} | {ratio:.3f}x | {mark} | {count} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

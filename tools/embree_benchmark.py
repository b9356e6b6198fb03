"""The disk default against Embree at equal mean error (issue 33's table), per scene.

For each scene (a USD file, or a generated scene of :data:`warp_ao.scenes.failures.SCENES` by name):

1. **Bake time**: ``warp-ao bake`` with the default settings run as a user runs it (a fresh process; ``--python``
   picks the interpreter, so another checkout can be timed in the same run), on ``--frames`` frames and on 1 frame;
   the warm seconds per frame are ``(t_N - t_1) / (N - 1)`` (the issue: 9 frames minus 1). Each bake is run
   ``--repeat`` times, interleaved, and the fastest kept.
2. **Errors**: on ``--sample-frames`` of the baked frames, ``--sample-vertices`` receivers drawn at random (seeded),
   an independent reference of ``--reference-samples`` rays (the Warp tracer, seed :data:`REFERENCE_SEED`): the
   bake's mean absolute error against it, and that of Embree (:class:`warp_ao.embree.EmbreeTracer`, another seed)
   at every power of two up to the reference's count, from the same ray origins a ray bake uses.
3. **Embree at equal error**: the smallest power of two whose mean error is at most the bake's, timed as the bake is
   (``warp-ao bake --method embree --samples K``, N frames minus 1, both threads), and the speed-up
   ``Embree seconds / bake seconds``.

    python tools/embree_benchmark.py ../shared/assets/characters/CesiumMan.usdz --scenes assembly
    python tools/embree_benchmark.py --scenes assembly --frames 3 --python /other/checkout/.venv/bin/python

Timings on a shared machine are noisy: the report states the load average; compare runs made together.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

REFERENCE_SEED = 20240601
EMBREE_SEED = 977
SAMPLE_SEED = 33


@dataclass
class Result:
    scene: str
    vertices: int
    frames: int
    bake_seconds: float
    bake_cpu: float
    bake_error: float
    embree_errors: dict[int, float] = field(default_factory=dict)
    embree_samples: int | None = None
    embree_seconds: float = math.nan
    embree_cpu: float = math.nan
    bake_runs: list[float] = field(default_factory=list)
    embree_runs: list[float] = field(default_factory=list)

    @property
    def speedup(self) -> float:
        """Embree's CPU seconds a frame over the bake's (both on every thread: wall time under load is noise)."""
        return self.embree_cpu / self.bake_cpu if self.bake_cpu > 0 else math.nan

    @property
    def wall_speedup(self) -> float:
        return self.embree_seconds / self.bake_seconds if self.bake_seconds > 0 else math.nan


def bake_seconds(python: str, path: Path, out: Path, frames: list[float], options: list[str]) -> tuple[float, float]:
    """``(wall seconds, CPU seconds)`` of one ``warp-ao bake`` process over ``frames`` (consecutive time codes)."""
    spec = f"{frames[0]:g}:{frames[-1]:g}"
    command = [python, "-m", "warp_ao.cli", "bake", str(path), "-o", str(out), "--frames", spec, "--quiet", *options]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def warm_seconds(python: str, path: Path, folder: Path, frames: list[float], options: list[str], repeat: int):
    """Warm seconds per frame, ``(t_N - t_1) / (N - 1)`` with the fastest of ``repeat`` runs of each.

    Returns:
        ``(wall seconds, CPU seconds of every thread, the N-frame output, every run's (wall, CPU) of N then 1)``.
    """
    long_runs, short_runs = [], []
    out = folder / f"{path.stem}_{abs(hash(tuple(options))) % 10**8}.usdc"
    for _ in range(repeat):
        long_runs.append(bake_seconds(python, path, out, frames, options))
        short_runs.append(bake_seconds(python, path, folder / "one.usdc", frames[:1], options))
    wall = (min(r[0] for r in long_runs) - min(r[0] for r in short_runs)) / max(1, len(frames) - 1)
    cpu = (min(r[1] for r in long_runs) - min(r[1] for r in short_runs)) / max(1, len(frames) - 1)
    return wall, cpu, out, [(*a, *b) for a, b in zip(long_runs, short_runs, strict=True)]


def sampled_errors(path: Path, baked: Path, times: list[float], args) -> tuple[int, float, dict[int, float]]:
    """``(vertices, bake's mean error, {Embree rays: mean error})`` on the sampled receivers of ``times``."""
    from warp_ao.embree import EmbreeTracer
    from warp_ao.frames import FrameBaker
    from warp_ao.raytrace import RayTracer
    from warp_ao.usd.reader import StageReader, read_baked_primvar

    reader = StageReader(path)
    baker = FrameBaker(reader.scene, grouping_pose=reader.grouping_pose(), workers=args.workers)
    data = read_baked_primvar(baked, "ao")
    paths = [reader.scene.meshes[i].path for i in baker.target_meshes]
    rng = np.random.default_rng(SAMPLE_SEED)
    counts = [2**k for k in range(int(math.log2(args.reference_samples)) + 1)]
    bake_errors, embree_errors = [], {k: [] for k in counts}
    warp_tracer = embree_tracer = None
    for t in times:
        pose = reader.pose(t)
        points = baker.geometry.update(pose)
        host = baker.geometry.check_finite()
        baker.disk.update(points)
        position, normal, _ = baker.disk.elements()
        receivers = baker.disk.receivers
        steps = baker.disk.surface_steps()[receivers]
        position, normal = position[receivers], normal[receivers]
        pick = np.sort(rng.choice(len(receivers), min(args.sample_vertices, len(receivers)), replace=False))
        common = dict(ray_offset=baker.disk.ray_offset, receiver_steps=steps[pick], workers=args.workers)
        if warp_tracer is None:
            warp_tracer = RayTracer(host, baker.geometry.triangles)
            embree_tracer = EmbreeTracer(host, baker.geometry.triangles)
        else:
            warp_tracer.update(host)
            embree_tracer.update(host)
        reference, _ = warp_tracer.accessibility(
            position[pick], normal[pick], samples=args.reference_samples, seed=REFERENCE_SEED, **common
        )
        disk = np.concatenate([data[p][t] for p in paths])[pick]
        bake_errors.append(float(np.mean(np.abs(disk - reference))))
        for k in counts:
            values, _ = embree_tracer.accessibility(position[pick], normal[pick], samples=k, seed=EMBREE_SEED, **common)
            embree_errors[k].append(float(np.mean(np.abs(values - reference))))
    baker.close()
    return (
        reader.scene.vertex_count,
        float(np.mean(bake_errors)),
        {k: float(np.mean(v)) for k, v in embree_errors.items()},
    )


def run_scene(path: Path, name: str, folder: Path, args, say) -> Result:
    from warp_ao.usd.reader import StageReader

    times = StageReader(path).frames()
    frames = times[: args.frames]
    bake, bake_cpu, baked, runs = warm_seconds(args.python, path, folder, frames, [], args.repeat)
    say(f"{name}: bake {bake:.3f} s/frame warm, {bake_cpu:.3f} CPU s ({len(frames)} frames minus 1; runs {runs})")
    picks = [frames[round(k * (len(frames) - 1) / max(1, args.sample_frames - 1))] for k in range(args.sample_frames)]
    vertices, error, embree = sampled_errors(path, baked, sorted(set(picks)), args)
    say(f"{name}: bake mean error {error:.4f}; Embree " + ", ".join(f"{k}: {e:.4f}" for k, e in embree.items()))
    result = Result(name, vertices, len(frames), bake, bake_cpu, error, embree, bake_runs=runs)
    enough = [k for k, e in embree.items() if e <= error]
    result.embree_samples = min(enough) if enough else None
    if result.embree_samples is not None:
        options = ["--method", "embree", "--samples", str(result.embree_samples)]
        timed = warm_seconds(args.python, path, folder, frames, options, args.repeat)
        result.embree_seconds, result.embree_cpu, _, result.embree_runs = timed
        say(
            f"{name}: Embree {result.embree_samples} rays {result.embree_seconds:.3f} s/frame, "
            f"{result.embree_cpu:.3f} CPU s; {result.speedup:.2f}x ({result.wall_speedup:.2f}x by wall time)"
        )
    else:
        say(f"{name}: no Embree count up to {args.reference_samples} rays reaches the bake's error")
    return result


def markdown(results: list[Result], args, load) -> str:
    lines = [
        f"Warm seconds per frame of `warp-ao bake` with the defaults ({args.frames} frames minus 1, fastest of "
        f"{args.repeat}), mean error on {args.sample_vertices} sampled vertices of {args.sample_frames} frames against "
        f"{args.reference_samples} Warp rays (seed {REFERENCE_SEED}); Embree (seed {EMBREE_SEED}, `--method embree`, "
        f"{args.workers or os.cpu_count()} threads) at the smallest power of two with at most that error, timed the "
        f"same way. Load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on {os.cpu_count()} cores.",
        "",
        "Seconds are CPU seconds of every thread a frame (wall seconds in brackets): on a loaded machine the wall time "
        "of a process mostly measures the others; the speed-up is the ratio of CPU seconds (by wall time after it).",
        "",
        "| scene | vertices | bake s/frame | bake mean error | Embree at equal error | speed-up |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        embree = (
            f"{r.embree_samples} rays ({r.embree_errors[r.embree_samples]:.4f}), {r.embree_seconds:.3f} s"
            if r.embree_samples
            else f"> {args.reference_samples} rays"
        )
        speed = f"{r.speedup:.2f}x" if r.embree_samples else "-"
        lines.append(f"| {r.scene} | {r.vertices:,} | {r.bake_seconds:.3f} | {r.bake_error:.4f} | {embree} | {speed} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from warp_ao.scenes.failures import SCENES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="*", type=Path, help="USD files")
    parser.add_argument("--scenes", default="", help=f"comma list of generated scenes ({', '.join(SCENES)})")
    parser.add_argument("--frames", type=int, default=9, help="frames of the long bake (default 9)")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each bake, fastest kept (default 1)")
    parser.add_argument("--sample-frames", type=int, default=3, help="frames whose errors are measured (default 3)")
    parser.add_argument("--sample-vertices", type=int, default=1000, help="receivers per sampled frame")
    parser.add_argument("--reference-samples", type=int, default=2048, help="rays of the reference (default 2048)")
    parser.add_argument("--workers", type=int, help="threads of the error runs (default every core)")
    parser.add_argument("--python", default=sys.executable, help="interpreter that runs warp-ao bake")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error("--frames must be at least 2")
    import warp as wp

    wp.config.quiet = True

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    results = []
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        inputs = [(p, p.stem) for p in args.inputs]
        for name in filter(None, (n.strip() for n in args.scenes.split(","))):
            if name not in SCENES:
                parser.error(f"unknown scene {name!r}")
            inputs.append((SCENES[name](folder / f"{name}.usda"), name))
        for path, name in inputs:
            if not path.is_file():
                parser.error(f"input file not found: {path}")
            results.append(run_scene(path, name, folder, args, say))
    text = markdown(results, args, os.getloadavg())
    print(text)
    if args.json:
        rows = [asdict(r) | {"speedup": r.speedup, "wall_speedup": r.wall_speedup} for r in results]
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

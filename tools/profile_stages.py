"""Where a default disk bake's time goes, stage by stage, on warm frames (issue 33).

For each input: a :class:`warp_ao.frames.FrameBaker` with the default settings (grouped by the first frame, as a bake
groups), one warm-up frame, then ``--frames`` frames each timed stage by stage on the same baker:

* ``pose``: reading the frame's pose from USD (:meth:`StageReader.pose`);
* ``skinning``: skinning and transforms (:meth:`SceneGeometry.update`, finite check);
* ``elements``: disk elements and surface steps (the packed launches of :meth:`DiskOcclusion.update`);
* ``refit``: the hierarchy's groups from their children;
* ``burial``: winding numbers of the other closed parts, buried emitters faded, groups refit again (scenes with
  several closed parts);
* ``microbuffer``: :data:`microbuffer_pass_kernel` alone, and ``fold``: the self-burial pass after it (the
  difference of the pass with and without it, run back to back);
* ``lighting`` (scenes with lights) and ``write`` (authoring the primvars into a layer: :func:`warp_ao.frames.author`).

It also prints the walk's mean counts per receiver (nodes visited, far footprints drawn, near-field triangles
rasterised) and the microbuffer's CPU microseconds per walked receiver. Threads: ``--workers`` (default every core).
Stages are reported in process CPU seconds (every thread's), which other processes on a shared machine disturb far
less than wall time; wall seconds are kept beside them.

    python tools/profile_stages.py ../shared/assets/characters/CesiumMan.usdz --frames 3
    python tools/profile_stages.py --scenes demo,props,crowd,assembly --json stages.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

STAGES = ("pose", "skinning", "elements", "refit", "burial", "microbuffer", "fold", "lighting", "write")


def _primvars(baker, accessibility: np.ndarray, bent: np.ndarray) -> dict:
    """What a default bake authors per target mesh: accessibility, bent normals, grey display colours."""
    from warp_ao.frames import GREY_LEVELS, GREY_PALETTE

    out, offset = {}, 0
    for index in baker.target_meshes:
        mesh = baker.scene.meshes[index]
        a, b = accessibility[offset : offset + mesh.point_count], bent[offset : offset + mesh.point_count]
        values = {"primvars:ao": a, "primvars:bentNormal": b}
        if not mesh.has_display_color:
            values["primvars:displayColor"] = GREY_PALETTE
            levels = np.rint(np.clip(a, 0.0, 1.0) * (GREY_LEVELS - 1)).astype(np.int32)
            values["primvars:displayColor:indices"] = levels
        out[mesh.path] = values
        offset += mesh.point_count
    return out


def profile(path: Path, *, frames: int, workers: int | None, scratch: Path, say) -> dict:
    """Seconds per warm frame of each of :data:`STAGES`, and the walk's counts, for one stage file."""
    import warp as wp

    from warp_ao.frames import FrameBaker, author
    from warp_ao.lights import LightingSettings
    from warp_ao.usd.reader import StageReader
    from warp_ao.usd.writer import OutputLayer

    reader = StageReader(path)
    times = reader.frames()
    lighting = LightingSettings() if reader.scene.light_paths else None
    baker = FrameBaker(reader.scene, grouping_pose=reader.grouping_pose(), workers=workers, lighting=lighting)
    disk = baker.disk
    baker.frame(reader.pose(times[0]))
    picks = [times[round(k * (len(times) - 1) / max(1, frames))] for k in range(1, frames + 1)]
    spent = dict.fromkeys(STAGES, 0.0)
    cpu = dict.fromkeys(STAGES, 0.0)
    layer = OutputLayer(scratch / f"{path.stem}_out.usdc", path, reader.scene)

    def timed(stage: str, run):
        t0, c0 = time.perf_counter(), time.process_time()
        out = run()
        wp.synchronize_device(disk.device)
        spent[stage] += time.perf_counter() - t0
        cpu[stage] += time.process_time() - c0
        return out

    for t in picks:
        pose = timed("pose", lambda t=t: reader.pose(t))
        points = timed("skinning", lambda pose=pose: (baker.geometry.update(pose), baker.geometry.check_finite())[0])
        if disk._recorded_update is None or disk._recorded_update[0] is not points:
            disk._recorded_update = (points, disk._record_update(points))
        timed("elements", lambda: [command.launch() for command in disk._recorded_update[1]])
        timed("refit", disk._refit)
        if disk._burial:
            timed("burial", disk._bury)
        fold = disk._self_burial
        if fold:
            # The pass without the fold test, then with it: the fold's share is the difference.
            disk._self_burial, disk._recorded_microbuffer = False, {}
            timed("microbuffer", disk._microbuffer)
            disk._self_burial, disk._recorded_microbuffer = True, {}
            timed("fold", disk._microbuffer)
        else:
            timed("microbuffer", disk._microbuffer)
        accessibility = disk._accessibility.numpy().copy()
        bent = disk._bent.numpy().copy()
        if baker.lighting is not None:
            baker._last = (baker.geometry.check_finite(), accessibility, bent)
            timed("lighting", lambda pose=pose: baker._lighting(pose))
        timed("write", lambda t=t, a=accessibility, b=bent: author(layer, _primvars(baker, a, b), t))
    per_frame = {k: v / len(picks) for k, v in spent.items()}
    cpu_per_frame = {k: v / len(picks) for k, v in cpu.items()}
    if disk._self_burial:
        # "fold" was timed as the whole pass with the fold test: keep only what the test adds.
        per_frame["fold"] = max(per_frame["fold"] - per_frame["microbuffer"], 0.0)
        cpu_per_frame["fold"] = max(cpu_per_frame["fold"] - cpu_per_frame["microbuffer"], 0.0)
    counts = disk.walk_counts()
    walked = counts[counts[:, 0] > 0]
    result = {
        "input": str(path),
        "vertices": int(reader.scene.vertex_count),
        "receivers": int(len(counts)),
        "walked_share": float(len(walked) / max(1, len(counts))),
        "frames": len(picks),
        "workers": baker.workers,
        "wall_seconds": per_frame,
        "wall_total": float(sum(per_frame.values())),
        "seconds": cpu_per_frame,
        "total": float(sum(cpu_per_frame.values())),
        "mean_visited": float(walked[:, 0].mean()) if len(walked) else 0.0,
        "mean_footprints": float(walked[:, 1].mean()) if len(walked) else 0.0,
        "mean_near_triangles": float(walked[:, 2].mean()) if len(walked) else 0.0,
        "p99_near_triangles": float(np.percentile(walked[:, 2], 99)) if len(walked) else 0.0,
        "microbuffer_us_per_receiver": 1e6 * cpu_per_frame["microbuffer"] / max(1, len(walked)),
    }
    baker.close()
    say(line(result))
    return result


def line(r: dict) -> str:
    total = r["total"]
    parts = ", ".join(f"{k} {v:.3f} ({v / total:.0%})" for k, v in r["seconds"].items() if v > 0.0)
    return (
        f"{Path(r['input']).stem}: {r['vertices']:,} vertices, {total:.3f} CPU s/frame "
        f"({r['wall_total']:.3f} s wall on {r['workers']} threads): {parts}; "
        f"walk per receiver: {r['mean_visited']:.0f} nodes, {r['mean_footprints']:.0f} far footprints, "
        f"{r['mean_near_triangles']:.0f} near triangles (p99 {r['p99_near_triangles']:.0f}); "
        f"{r['microbuffer_us_per_receiver']:.0f} thread-us per walked receiver"
    )


def markdown(results: list[dict]) -> str:
    head = "| scene | vertices | CPU s/frame (wall) | " + " | ".join(STAGES)
    head += " | nodes | far | near tris | us/receiver |"
    lines = [head, "|---|---:|---:|" + "---:|" * len(STAGES) + "---:|---:|---:|---:|"]
    for r in results:
        cells = " | ".join(
            f"{r['seconds'][s]:.3f} ({r['seconds'][s] / r['total']:.0%})" if r["seconds"][s] > 0 else "-"
            for s in STAGES
        )
        lines.append(
            f"| {Path(r['input']).stem} | {r['vertices']:,} | {r['total']:.3f} ({r['wall_total']:.3f}) | {cells} "
            f"| {r['mean_visited']:.0f} "
            f"| {r['mean_footprints']:.0f} | {r['mean_near_triangles']:.0f} | {r['microbuffer_us_per_receiver']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from warp_ao.scenes.failures import SCENES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="*", type=Path, help="USD files to profile")
    parser.add_argument("--scenes", default="", help=f"comma list of generated scenes ({', '.join(SCENES)})")
    parser.add_argument("--frames", type=int, default=2, help="warm frames timed per input (default 2)")
    parser.add_argument("--workers", type=int, help="threads (default every core)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    import warp as wp

    wp.config.quiet = True

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    results = []
    with tempfile.TemporaryDirectory() as folder:
        paths = list(args.inputs)
        for name in filter(None, (n.strip() for n in args.scenes.split(","))):
            if name not in SCENES:
                parser.error(f"unknown scene {name!r}")
            paths.append(SCENES[name](Path(folder) / f"{name}.usda"))
        for path in paths:
            if not path.is_file():
                parser.error(f"input file not found: {path}")
            results.append(profile(path, frames=args.frames, workers=args.workers, scratch=Path(folder), say=say))
    print(markdown(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

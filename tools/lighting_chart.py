"""Speed and accuracy of the disk-method lighting against the path tracer on the generated room.

Usage: ``python tools/lighting_chart.py [--detail 0.4] [--room-detail 1.6] [--truth 2048] [--frame 12]
[--out docs/figures/lighting] [--scene room|junctions|standing-wall] [--indirect microbuffer sum]``.

A path-traced run with ``--truth`` paths per vertex (seed 1) is the reference. The disk method (bounces 1 and 2, each
``--indirect`` way of gathering the first bounce) and the path tracer at several path counts (seed 0, 16 shadow rays
per area light like the disk method) are timed per frame (warm: kernels compiled, BVH built) and compared with it by
mean relative error. The disk method's time is what the lighting adds to an AO bake's frame: a lit bake runs the
accessibility and the lighting together (``LightingSolver.solve_with_occlusion``, one walk for both where the first
bounce goes through the microbuffer), so its frame is timed against the accessibility alone, the two alternated
``--repeats`` times (fastest minus fastest); ``solve_seconds`` is the lighting solved on its own after the
accessibility (a walk of its own). The speed-up "at equal error" is the path tracer's time interpolated (log-log) at
the disk method's error, over the disk method's time. Every time is CPU seconds of the process (every thread: both
methods run on all cores), which this shared host's stolen time does not inflate as it does wall time. Writes
``speed_accuracy.png`` (with matplotlib) and ``speed_accuracy.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

from warp_ao.geometry import SceneGeometry
from warp_ao.irradiance import LightingSettings, LightingSolver, PathTracedLighting, relative_error
from warp_ao.lights import INDIRECT_METHODS
from warp_ao.occlusion import DiskOcclusion
from warp_ao.scenes.junctions import write_junction_room
from warp_ao.scenes.room import write_room
from warp_ao.usd.lux import LightReader
from warp_ao.usd.materials import read_albedo
from warp_ao.usd.reader import StageReader


def _timed(function, repeats: int = 2):
    function()  # warm
    best = float("inf")
    result = None
    for _ in range(repeats):
        start = time.process_time()
        result = function()
        best = min(best, time.process_time() - start)
    return best, result


def _added_seconds(together, accessibility, repeats: int):
    """Seconds that ``together()`` (accessibility and lighting) takes over ``accessibility()`` alone: the two run
    alternately ``repeats`` times after a warm-up, so that the host's drift falls on both alike, and the fastest of
    each is taken (noise only ever adds time; wall-time medians of a 0.4 s frame moved by 0.1 s between runs).

    Returns:
        ``(added, together, accessibility)``: the difference of the fastest runs (at least 1 ms) and the two.
    """
    together()
    accessibility()
    both, alone = [], []
    for _ in range(repeats):
        start = time.process_time()
        together()
        both.append(time.process_time() - start)
        start = time.process_time()
        accessibility()
        alone.append(time.process_time() - start)
    a, b = min(both), min(alone)
    return max(a - b, 1.0e-3), a, b


def _equal_error_time(errors, seconds, target):
    """Path-tracer seconds at ``target`` error, interpolated in log-log (errors fall as samples rise)."""
    e = np.log(np.asarray(errors))[::-1]
    s = np.log(np.asarray(seconds))[::-1]
    if target <= np.exp(e[0]) or target >= np.exp(e[-1]):
        return None
    return float(np.exp(np.interp(np.log(target), e, s)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--detail", type=float, default=0.4)
    parser.add_argument("--room-detail", type=float, default=1.6)
    parser.add_argument("--truth", type=int, default=2048)
    parser.add_argument("--samples", type=int, nargs="+", default=[16, 32, 64, 128, 256, 512])
    parser.add_argument("--frame", type=float, default=12.0)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/lighting"))
    parser.add_argument(
        "--scene",
        choices=("room", "junctions", "standing-wall"),
        default="room",
        help="the figure's room (scenes/room.py), or a junction room of scenes/junctions.py at 5 x --room-detail "
        "quads per unit (static: --frame is ignored)",
    )
    parser.add_argument(
        "--repeats", type=int, default=15, help="alternate runs of the lit and the unlit frame for the added time"
    )
    parser.add_argument(
        "--indirect",
        nargs="+",
        choices=INDIRECT_METHODS,
        default=list(INDIRECT_METHODS),
        help="the disk method's ways of gathering a bounce to chart",
    )
    args = parser.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING

    with tempfile.TemporaryDirectory() as folder:
        if args.scene == "room":
            path = write_room(Path(folder) / "room.usda", frames=24, detail=args.detail, room_detail=args.room_detail)
        else:
            path = write_junction_room(
                Path(folder) / "room.usda",
                cells_per_unit=5.0 * args.room_detail,
                standing_wall=args.scene == "standing-wall",
            )
            args.frame = 1.0
        reader = StageReader(path)
        scene = reader.scene
        geometry = SceneGeometry(scene)
        # Elements grouped as a bake groups them, by the stage's first frame.
        geometry.update(reader.grouping_pose())
        grouping = geometry.check_finite()
        points = geometry.update(reader.pose(args.frame))
        host = geometry.check_finite()
        lights = LightReader(reader.stage).lights(args.frame, geometry.origin)
        albedo = read_albedo(reader.stage, [m.path for m in scene.meshes])
    print(f"room: {scene.vertex_count} vertices, {len(geometry.triangles)} triangles, load {os.getloadavg()[0]:.2f}")

    truth_solver = PathTracedLighting(
        geometry.triangles, albedo, settings=LightingSettings(bounces=2, samples=args.truth, seed=1)
    )
    start = time.perf_counter()
    truth = truth_solver.solve(host, lights=lights)
    b1, b2 = truth_solver.bounces
    print(f"truth: {args.truth} paths in {time.perf_counter() - start:.1f} s")

    disk = DiskOcclusion(geometry.triangles, grouping, geometry.mesh_vertex_start)
    records = {"vertices": scene.vertex_count, "truth_samples": args.truth, "disk": {}, "pathtrace": []}
    # Elements and refit are the AO bake's, done once per frame whatever the lighting. A lit bake runs the
    # accessibility and the lighting together (LightingSolver.solve_with_occlusion: one walk for the accessibility
    # and the microbuffer's first bounce); the time the lighting adds to an AO bake is that minus the accessibility
    # alone, which is what is charted, like the path tracer's solve.
    disk.update(points)
    accessibility, bent = disk.compute()
    for method in args.indirect:
        records["disk"][method] = {}
        for bounces, reference in ((1, b1), (2, b1 + b2)):
            settings = LightingSettings(bounces=bounces, indirect=method)
            solver = LightingSolver(geometry.triangles, disk, albedo, settings=settings)

            def alone(solver=solver, accessibility=accessibility, bent=bent):
                return solver.solve(host, accessibility, bent, lights)

            def together(solver=solver):
                return solver.solve_with_occlusion(host, lights)[2]

            solve_seconds, result = _timed(alone)
            seconds, with_accessibility, accessibility_seconds = _added_seconds(together, disk.compute, args.repeats)
            names = [m.path.rsplit("/", 1)[-1] for m in scene.meshes]
            starts = geometry.mesh_vertex_start
            records["disk"][method][bounces] = {
                "seconds": seconds,
                "seconds_with_accessibility": with_accessibility,
                "accessibility_seconds": accessibility_seconds,
                "solve_seconds": solve_seconds,
                "indirect_error": relative_error(result["indirectIrradiance"], reference),
                "direct_error": relative_error(result["directIrradiance"], truth["directIrradiance"]),
                "indirect_error_per_mesh": {
                    name: relative_error(
                        result["indirectIrradiance"][starts[k] : starts[k + 1]], reference[starts[k] : starts[k + 1]]
                    )
                    for k, name in enumerate(names)
                },
            }
            solver.close()
            record = records["disk"][method][bounces]
            worst = max(record["indirect_error_per_mesh"].items(), key=lambda item: item[1])
            print(
                f"disk ({method}), {bounces} bounce(s): {seconds:.3f} s/frame over the accessibility's "
                f"{accessibility_seconds:.3f} s ({solve_seconds:.3f} s solved alone), "
                f"error {record['indirect_error']:.4f} "
                f"(worst mesh {worst[0]} {worst[1]:.4f})"
            )
    disk.close()

    for samples in args.samples:
        settings = LightingSettings(bounces=2, samples=samples, reference_light_samples=16, seed=0)
        tracer = PathTracedLighting(geometry.triangles, albedo, settings=settings)
        seconds, result = _timed(lambda tracer=tracer: tracer.solve(host, lights=lights), repeats=1)
        one, two = tracer.bounces
        records["pathtrace"].append(
            {
                "samples": samples,
                "seconds": seconds,
                "error_1": relative_error(one, b1),
                "error_2": relative_error(one + two, b1 + b2),
            }
        )
        print(
            f"path tracer {samples}: {seconds:.3f} s/frame, errors {records['pathtrace'][-1]['error_1']:.4f} / "
            f"{records['pathtrace'][-1]['error_2']:.4f}"
        )
    pt_seconds = [r["seconds"] for r in records["pathtrace"]]
    for method in args.indirect:
        for bounces in (1, 2):
            record = records["disk"][method][bounces]
            equal = _equal_error_time(
                [r[f"error_{bounces}"] for r in records["pathtrace"]], pt_seconds, record["indirect_error"]
            )
            record["pathtrace_seconds_at_equal_error"] = equal
            if equal is not None:
                record["speedup"] = equal / record["seconds"]
                print(
                    f"{method}, {bounces} bounce(s): path tracer at equal error {equal:.3f} s, {record['speedup']:.1f}x"
                )
    records["load_average"] = os.getloadavg()[0]

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed_accuracy.json").write_text(json.dumps(records, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib missing: chart skipped")
        return 0
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for bounces, marker in ((1, "o"), (2, "s")):
        ax.loglog(
            pt_seconds,
            [r[f"error_{bounces}"] for r in records["pathtrace"]],
            marker + "-",
            label=f"path tracer, {bounces} bounce(s)",
        )
        for k, method in enumerate(args.indirect):
            fill = ("full", "none")[k % 2]
            d = records["disk"][method][bounces]
            ax.loglog(
                [d["seconds"]],
                [d["indirect_error"]],
                marker,
                markersize=10,
                fillstyle=fill,
                label=f"disk method ({method}), {bounces} bounce(s)",
            )
    for r in records["pathtrace"]:
        ax.annotate(
            str(r["samples"]), (r["seconds"], r["error_1"]), fontsize=7, textcoords="offset points", xytext=(3, 3)
        )
    ax.set_xlabel("CPU seconds per frame added to an AO bake")
    ax.set_ylabel(f"mean relative error vs {args.truth}-path reference")
    ax.set_title(f"Indirect irradiance, {args.scene} ({scene.vertex_count} vertices)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "speed_accuracy.png", dpi=120)
    print(f"wrote {args.out / 'speed_accuracy.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

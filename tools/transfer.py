"""SH radiance transfer: accuracy against a ray-traced projection, its cost in a bake, and relighting time.

``accuracy``: per frame, the microbuffer's transfer of every receiver against
:meth:`warp_ao.raytrace.RayTracer.transfer` (``--rays`` cosine-weighted rays from the same origins) on
``--vertices`` sampled vertices; irradiance ``E = pi * sum_i l_i T_i`` under ``--environments`` random smooth
environments (``l_0 = 1``, the others uniform in [-0.35, 0.35]); prints the normalised mean absolute error
``mean |E - E_ref| / mean |E_ref|`` and the mean ``|2 sqrt(pi) T_0 - ao|`` against the bake's own accessibility and
against the rays'.

``cost``: a default bake of the demo with and without ``--transfer sh2``, interleaved ``--repeat`` times.

``relight``: ``warp-ao relight`` of a CesiumMan bake (48 frames) with a constant and a lat-long dome.

    python tools/transfer.py accuracy --scene cesiumman --frames 1,12,24,36
    python tools/transfer.py accuracy --scene contact
    python tools/transfer.py cost --repeat 3
    python tools/transfer.py relight
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import warp_ao
from warp_ao.cli import HelpFormatter

CESIUMMAN = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "characters" / "CesiumMan.usdz"


def _scene_path(name: str, folder: Path) -> Path:
    if name == "cesiumman":
        if not CESIUMMAN.exists():
            sys.exit(f"{CESIUMMAN} is absent")
        return CESIUMMAN
    from warp_ao.scenes import failures

    if name == "contact":
        return failures.write_near_contact(folder / "contact.usda")
    from warp_ao.scenes.demo import write_demo

    return write_demo(folder / "demo.usda")


def accuracy(args) -> None:
    from warp_ao.frames import FrameBaker
    from warp_ao.raytrace import RayTracer
    from warp_ao.transfer import irradiance
    from warp_ao.usd.reader import StageReader

    rng = np.random.default_rng(args.seed)
    environments = rng.uniform(-0.35, 0.35, size=(args.environments, 9))
    environments[:, 0] = 1.0
    with tempfile.TemporaryDirectory() as folder:
        reader = StageReader(_scene_path(args.scene, Path(folder)))
        baker = FrameBaker(reader.scene, grouping_pose=reader.grouping_pose(), transfer="sh2", workers=args.workers)
        times = reader.frames()
        frames = [times[int(i) % len(times)] for i in args.frames.split(",")] if args.frames else times[:: args.every]
        receivers = baker.disk.receivers
        pick = np.sort(rng.choice(len(receivers), size=min(args.vertices, len(receivers)), replace=False))
        rows = []
        for t in frames:
            pose = reader.pose(t)
            start = time.perf_counter()
            per_mesh = baker.frame(pose)
            bake_seconds = time.perf_counter() - start
            ao = np.concatenate([a for _, a, _ in per_mesh])
            transfer = baker.last_transfer
            host = baker.geometry.check_finite()
            tracer = RayTracer(host, baker.geometry.triangles)
            position, normal, _ = baker.disk.elements()
            steps = baker.disk.surface_steps()
            chosen = receivers[pick]
            ray_ao, _, reference = tracer.transfer(
                position[chosen], normal[chosen], coefficients=9, samples=args.rays, seed=args.seed,
                workers=args.workers, ray_offset=baker.disk.ray_offset, receiver_steps=steps[chosen],
            )  # fmt: skip
            ours = transfer[pick]
            errors = []
            for env in environments:
                sh = np.repeat(env[:, None], 3, axis=1)
                e, e_ref = irradiance(ours, sh)[:, 0], irradiance(reference, sh)[:, 0]
                errors.append(np.abs(e - e_ref).mean() / np.abs(e_ref).mean())
            t0_ao = 2.0 * math.sqrt(math.pi) * ours[:, 0]
            rows.append(
                (
                    t,
                    float(np.mean(errors)),
                    float(np.max(errors)),
                    float(np.abs(t0_ao - ao[pick]).mean()),
                    float(np.abs(t0_ao - ray_ao).mean()),
                    float(np.abs(ao[pick] - ray_ao).mean()),
                    bake_seconds,
                )
            )
        baker.close()
    print(f"{args.scene}: {len(receivers):,} receivers, {len(pick)} sampled, {args.rays} rays, "
          f"{args.environments} environments")  # fmt: skip
    print("frame  NMAE(E) mean  NMAE(E) worst env  |2sqrt(pi)T0-ao| own  vs rays  |ao-ao_rays|  frame s")
    for t, mean, worst, own, rays, ao_err, seconds in rows:
        print(f"{t:5g}  {mean:12.4f}  {worst:17.4f}  {own:19.2e}  {rays:7.4f}  {ao_err:11.4f}  {seconds:7.3f}")
    table = np.array([r[1:] for r in rows])
    print(f"all    {table[:, 0].mean():12.4f}  {table[:, 1].max():17.4f}  {table[:, 2].mean():19.2e}  "
          f"{table[:, 3].mean():7.4f}  {table[:, 4].mean():11.4f}")  # fmt: skip


def cost(args) -> None:
    with tempfile.TemporaryDirectory() as folder:
        src = _scene_path("demo", Path(folder))
        warp_ao.bake(src, Path(folder) / "warm.usdc", frames="1:2", transfer="sh2")  # compile / load kernels
        seconds = {None: [], "sh2": []}
        for _ in range(args.repeat):
            for transfer in (None, "sh2"):
                summary = warp_ao.bake(src, Path(folder) / "out.usdc", transfer=transfer, workers=args.workers)
                seconds[transfer].append(summary.seconds)
        base, with_transfer = np.median(seconds[None]), np.median(seconds["sh2"])
        print(f"demo, {summary.frame_count} frames, {summary.element_count:,} elements, workers {args.workers}")
        print(f"  without transfer {seconds[None]} s, median {base:.2f}")
        extra = 100.0 * (with_transfer / base - 1.0)
        print(f"  with sh2         {seconds['sh2']} s, median {with_transfer:.2f}: {extra:+.1f}%")


def relight(args) -> None:
    from warp_ao.relight import relight as relight_bake

    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        baked = folder / "baked.usdc"
        summary = warp_ao.bake(_scene_path("cesiumman", folder), baked, transfer="sh2", frames=args.frames)
        print(f"baked {summary.frame_count} frames of CesiumMan with sh2 in {summary.seconds:.1f} s")
        image = np.random.default_rng(0).uniform(0.0, 2.0, size=(256, 512, 3)).astype(np.float32)
        import imageio.v3 as iio

        dome = folder / "dome.png"
        iio.imwrite(dome, (np.clip(image / 2.0, 0, 1) * 255).astype(np.uint8))
        for label, options in (("--dome-color 1,1,1", dict(dome_color=[1, 1, 1])), ("--dome 512x256 png",
                               dict(dome=dome, rotate=30.0))):  # fmt: skip
            times = []
            for k in range(args.repeat):
                start = time.perf_counter()
                result = relight_bake(baked, folder / f"relit{k}.usdc", **options)
                times.append(time.perf_counter() - start)
            print(f"  relight {label}: {result.sample_count} samples, {min(times):.3f} s best of {args.repeat} "
                  f"(median {np.median(times):.3f})")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    a = commands.add_parser("accuracy", formatter_class=HelpFormatter)
    a.add_argument("--scene", choices=("cesiumman", "contact", "demo"), default="cesiumman")
    a.add_argument("--frames", default=None, help="comma-separated frame indices (default: every --every)")
    a.add_argument("--every", type=int, default=8, help="frame step when --frames is not given")
    a.add_argument("--vertices", type=int, default=600, help="sampled vertices")
    a.add_argument("--rays", type=int, default=2048, help="rays of the reference")
    a.add_argument("--environments", type=int, default=32, help="random SH environments")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--workers", type=int, default=None)
    c = commands.add_parser("cost", formatter_class=HelpFormatter)
    c.add_argument("--repeat", type=int, default=3)
    c.add_argument("--workers", type=int, default=None)
    r = commands.add_parser("relight", formatter_class=HelpFormatter)
    r.add_argument("--frames", default="1:48", help="frames of CesiumMan to bake")
    r.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    {"accuracy": accuracy, "cost": cost, "relight": relight}[args.command](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

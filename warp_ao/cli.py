"""The ``warp-ao`` command line: ``bake``, ``stitch``, ``info``, ``compare``, ``preview``, ``report``, ``relight`` and
``demo``.

Every failure of the input is one line on stderr and exit status 1; no traceback, no output file.
Set ``WARP_AO_TRACEBACK=1`` to see the traceback of an unexpected internal error.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import signal
import sys
import threading
import warnings

from warp_ao.scene import InputError, InputWarning


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value


def _at_least(minimum: float, what: str, *, strict: bool = False):
    """An argparse type: a float (or 'inf') that is at least ``minimum`` (more than it with ``strict``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number or 'inf', got {text!r}") from None
        if not (value > minimum if strict else value >= minimum):
            bound = "more than" if strict else "at least"
            raise argparse.ArgumentTypeError(f"expected {bound} {minimum:g} ({what}), got {text}")
        return value

    return parse


_non_negative = _at_least(0.0, "zero or more")


def _unit_interval(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to 1, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number from 0 to 1, got {text}")
    return value


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows an option's default in its help unless the help states it already or there is none to show.

    A description keeps its own line breaks (the tools' module docstrings hold example commands).
    argparse's own formatter appends ``(default: None)`` to options without a default and ``(default: False)`` to
    flags, and a second default to help that names its own ("stage range", "all").
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "(default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


_refine = _at_least(1.0, "bounding radii")

_elevation_step = _at_least(0.0, "sine of elevation per ray, or 'inf'", strict=True)


def build_parser() -> argparse.ArgumentParser:
    from warp_ao.bake import DISPLAY_COLORS, LIGHTING_MODES, METHODS, PARALLEL_MODES
    from warp_ao.lights import INDIRECT_METHODS
    from warp_ao.occlusion import EMITTER_SIDES, MAX_RESOLUTION, SHADOW_TERMS, VISIBILITIES, DiskSettings

    parser = argparse.ArgumentParser(
        prog="warp-ao",
        description=(
            "Bake dynamic ambient occlusion and indirect lighting for animated, skinned USD characters with NVIDIA "
            "Warp."
        ),
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    fmt = HelpFormatter

    bake = commands.add_parser(
        "bake", help="bake ao, bent normals and, with UsdLux lights, irradiance", formatter_class=fmt
    )
    bake.add_argument("input", metavar="INPUT", help="input USD file (never modified)")
    bake.add_argument(
        "-o", "--output", metavar="OUTPUT", help="output layer (.usdc, .usda, .usd); optional with --chunk-output"
    )
    bake.add_argument(
        "--frames", metavar="SPEC", help="USD frame spec such as 1:48, 101:109x2 or -5:-1 (default: stage range)"
    )
    bake.add_argument("--method", choices=METHODS, default="disk", help="disk hierarchy or ray tracing")
    disk = DiskSettings()
    bake.add_argument(
        "--visibility",
        choices=VISIBILITIES,
        default=disk.visibility,
        help="how occluders combine: a per-receiver hemisphere raster (microbuffer) or Bunnell's summed shadows",
    )
    bake.add_argument(
        "--resolution",
        type=_positive_int,
        default=disk.resolution,
        help=f"microbuffer cells per side (2 to {MAX_RESOLUTION})",
    )
    bake.add_argument("--passes", type=_positive_int, default=disk.passes, help="occlusion passes of --visibility sum")
    bake.add_argument("--shadow-term", choices=list(SHADOW_TERMS), default=disk.shadow_term, help="element shadow term")
    bake.add_argument(
        "--refine", type=_refine, default=disk.refine, help="descend into groups closer than this many bounding radii"
    )
    bake.add_argument(
        "--max-solid-angle",
        type=_non_negative,
        default=disk.max_solid_angle,
        help="also descend into groups whose area / distance^2 exceeds this (steradians; inf: off)",
    )
    bake.add_argument(
        "--near-field",
        type=_non_negative,
        default=disk.near_field,
        help="exact triangle form factors for disks closer than this many radii (0: disks only)",
    )
    bake.add_argument(
        "--near-field-other",
        type=_non_negative,
        default=disk.near_field_other,
        help="microbuffer: the near field for disks of other parts than the receiver's (never below --near-field)",
    )
    bake.add_argument(
        "--elevation-step",
        type=_elevation_step,
        default=disk.elevation_step,
        help="microbuffer near field: one ray per this much sine of elevation in the cells by the rim, at least 6 "
        "in every cell (inf: one ray per cell)",
    )
    bake.add_argument(
        "--emitter-side", choices=EMITTER_SIDES, default=disk.emitter_side, help="which side of a disk shadows"
    )
    bake.add_argument("--samples", type=_positive_int, default=256, help="rays per vertex for --method raytrace")
    bake.add_argument("--seed", type=int, default=0, help="random seed for --method raytrace")
    bake.add_argument(
        "--audit",
        default="auto",
        metavar="N|auto|off",
        help="vertices per audited frame of the bake's estimate of its own error (ray-traced at the first, middle "
        "and last frames; in the summary, 'warp-ao info' and the layer's customLayerData); auto: 96, fewer for "
        "short bakes; off",
    )
    bake.add_argument(
        "--target-error",
        metavar="E",
        help="mean abs error to meet: the cheapest trade preset (with --method raytrace, ray count) that meets it "
        "at the audit's frames and vertices replaces the disk settings; in (0, 1]",
    )
    bake.add_argument("--mesh", action="append", metavar="PRIM_PATH", help="bake only these meshes (repeatable)")
    bake.add_argument(
        "--deinstance",
        action="store_true",
        help="also bake meshes inside native instances, which the output makes non-instanceable (without it they "
        "only occlude: an opinion inside an instance does not count)",
    )
    bake.add_argument("--no-bent-normal", action="store_true", help="do not author primvars:bentNormal")
    bake.add_argument(
        "--display-color",
        choices=DISPLAY_COLORS,
        default="ao",
        help="author primvars:displayColor from the result (never over the asset's own displayColor)",
    )
    bake.add_argument(
        "--lighting",
        choices=LIGHTING_MODES,
        default="auto",
        help="bake direct, indirect and environment irradiance from the stage's UsdLux lights (auto: when it has any)",
    )
    bake.add_argument("--bounces", type=int, choices=(0, 1, 2), default=1, help="indirect bounces")
    bake.add_argument(
        "--indirect",
        choices=INDIRECT_METHODS,
        default="microbuffer",
        help="how the first bounce sees what it gathers: through each vertex's microbuffer, in the accessibility's "
        "own walk, or Bunnell's gather and shadow passes (sum: faster, less accurate where surfaces meet); the "
        "second bounce is Bunnell's either way",
    )
    bake.add_argument("--no-direct", action="store_true", help="do not author primvars:directIrradiance")
    bake.add_argument(
        "--albedo", type=_unit_interval, default=None, help="override every mesh's albedo (default: from the stage)"
    )
    bake.add_argument(
        "--no-repair",
        action="store_true",
        help="do not repair the asset's own validation errors (CesiumMan's token varname) in the output layer",
    )
    bake.add_argument(
        "--light-samples", type=_positive_int, default=16, help="shadow rays per vertex for each area light"
    )
    bake.add_argument(
        "--transfer",
        choices=("sh2", "sh3"),
        default=None,
        help="also author primvars:shTransfer, per-vertex SH radiance transfer (sh2: 9 coefficients, sh3: 16) "
        "that 'warp-ao relight' lights under any environment (default: off)",
    )
    bake.add_argument(
        "--workers", type=_positive_int, default=None, help="cores to use, or Dask LocalCluster workers (default: all)"
    )
    bake.add_argument(
        "--parallel",
        choices=PARALLEL_MODES,
        default="auto",
        help="frames: chunks of frames in worker processes; threads: each launch split across threads; "
        "auto: frames when every worker gets 2 or more frames of an animated scene",
    )
    bake.add_argument("--chunk-size", type=_positive_int, default=None, help="frames per chunk (default: automatic)")
    bake.add_argument(
        "--chunk-output", metavar="DIR", help="write (and keep) one layer per chunk here; combine with 'warp-ao stitch'"
    )
    bake.add_argument("--resume", action="store_true", help="reuse the verified chunks of an interrupted bake")
    bake.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run chunks on a Dask cluster (tcp://host:port), or 'local' for a LocalCluster of --workers processes",
    )
    bake.add_argument("--device", default="cpu", help="Warp device")
    bake.add_argument("--quiet", action="store_true", help="no progress bar and no summary")

    stitch = commands.add_parser(
        "stitch", help="combine the chunks of 'bake --chunk-output DIR' into one layer", formatter_class=fmt
    )
    stitch.add_argument("chunks", metavar="DIR", help="chunk folder")
    stitch.add_argument("-o", "--output", required=True, metavar="OUTPUT", help="output layer (.usdc, .usda, .usd)")
    stitch.add_argument(
        "--frames", metavar="SPEC", help="frames the chunks must cover (default: the input stage's range)"
    )
    stitch.add_argument("--quiet", action="store_true", help="no summary")

    info = commands.add_parser(
        "info", help="list meshes, skeletons and the frame range; what a baked output holds", formatter_class=fmt
    )
    info.add_argument("input", metavar="INPUT", help="USD file")
    info.add_argument(
        "--validate", action="store_true", help="run every UsdValidation validator and the primvar-length check"
    )

    compare = commands.add_parser(
        "compare", help="error of a baked primvars:ao against a reference bake", formatter_class=fmt
    )
    compare.add_argument("baked", metavar="BAKED", help="baked output to judge")
    compare.add_argument(
        "reference", metavar="REFERENCE", help="reference bake (e.g. --method raytrace --samples 1024)"
    )
    compare.add_argument("--primvar", default="ao", help="scalar primvar to compare")
    compare.add_argument("--sample", type=_positive_int, default=None, help="compare a seeded subset of N vertices")
    compare.add_argument("--seed", type=int, default=0, help="seed of the vertex subset")
    compare.add_argument("--json", action="store_true", help="print JSON instead of a table")

    from warp_ao.preview import add_preview_arguments
    from warp_ao.report import add_report_arguments

    preview = commands.add_parser(
        "preview", help="render a baked primvar: a frame, an animation, or a comparison", formatter_class=fmt
    )
    add_preview_arguments(preview)
    report = commands.add_parser(
        "report", help="plot AO histograms, per-mesh curves and errors against a reference", formatter_class=fmt
    )
    add_report_arguments(report)

    relight = commands.add_parser(
        "relight",
        help="environment irradiance of a bake made with --transfer, under any distant environment",
        formatter_class=fmt,
    )
    relight.add_argument("baked", metavar="BAKED", help="baked output with primvars:shTransfer")
    relight.add_argument("-o", "--output", required=True, metavar="OUTPUT", help="output layer over BAKED")
    environment = relight.add_mutually_exclusive_group(required=True)
    environment.add_argument(
        "--dome", metavar="FILE", help="lat-long radiance image (top row up, longitude 0 along +Z, as OpenEXR's)"
    )
    environment.add_argument("--dome-color", metavar="R,G,B", help="constant radiance")
    environment.add_argument("--dome-sh", metavar="L0,...,L8", help="SH radiance coefficients (9 or 16, grey)")
    relight.add_argument("--rotate", type=float, default=0.0, metavar="DEG", help="turn the environment about up")
    relight.add_argument("--quiet", action="store_true", help="no summary")

    demo = commands.add_parser("demo", help="write the demo scene (no download needed)", formatter_class=fmt)
    demo.add_argument("output", metavar="OUTPUT", help="output USD file for the demo scene")
    demo.add_argument("--frames", type=_positive_int, default=48, help="animation length")
    demo.add_argument("--detail", type=float, default=1.0, help="tessellation scale (1 is about 5k vertices)")
    return parser


def _progress_bar(enabled: bool):
    """``(progress callback, close)``. The callback also raises a stop signal that arrived where Python could not
    raise it (:func:`_raise_pending_stop`), so every command that reports progress stops at its next frame."""
    if not enabled:
        return (lambda done, total: _raise_pending_stop()), lambda: None
    from tqdm import tqdm

    bar = tqdm(total=None, unit="frame", file=sys.stderr, dynamic_ncols=True, leave=False)

    def update(done: int, total: int) -> None:
        _raise_pending_stop()
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    return update, bar.close


def _run_bake(args) -> int:
    from warp_ao.bake import bake

    if args.output is None and args.chunk_output is None:
        raise InputError("give -o OUTPUT, --chunk-output DIR (farm jobs, combined by 'warp-ao stitch'), or both")
    show_bar = not args.quiet and sys.stderr.isatty()
    progress, close = _progress_bar(show_bar)
    try:
        summary = bake(
            args.input,
            args.output,
            frames=args.frames,
            meshes=args.mesh,
            deinstance=args.deinstance,
            method=args.method,
            visibility=args.visibility,
            resolution=args.resolution,
            passes=args.passes,
            shadow_term=args.shadow_term,
            refine=args.refine,
            max_solid_angle=args.max_solid_angle,
            near_field=args.near_field,
            near_field_other=args.near_field_other,
            elevation_step=args.elevation_step,
            emitter_side=args.emitter_side,
            samples=args.samples,
            seed=args.seed,
            bent_normals=not args.no_bent_normal,
            display_color=args.display_color,
            lighting=args.lighting,
            bounces=args.bounces,
            indirect=args.indirect,
            direct=not args.no_direct,
            albedo=args.albedo,
            light_samples=args.light_samples,
            transfer=args.transfer,
            repair=not args.no_repair,
            workers=args.workers,
            parallel=args.parallel,
            chunk_size=args.chunk_size,
            chunk_output=args.chunk_output,
            resume=args.resume,
            scheduler=args.scheduler,
            device=args.device,
            progress=progress,
            audit=args.audit,
            target_error=args.target_error,
        )
    finally:
        close()
    if not args.quiet:
        print(summary.line())
    return 0


def _run_stitch(args) -> int:
    from warp_ao.usd.chunks import stitch

    written, frame_count, chunk_count = stitch(args.chunks, args.output, frames=args.frames)
    if not args.quiet:
        print(f"stitched {chunk_count} chunks ({frame_count} frames) to {written}")
    return 0


def _run_info(args) -> int:
    from warp_ao.usd.reader import StageReader

    reader = StageReader(args.input, deinstance=True)  # lists every mesh, whether a bake could author it or not
    scene = reader.scene
    frames = reader.frames()
    print(f"{args.input}")
    print(
        f"  frames {frames[0]:g}..{frames[-1]:g} ({len(frames)}) at {scene.time_codes_per_second:g} fps, "
        f"upAxis {scene.up_axis}, metersPerUnit {scene.meters_per_unit:g}"
    )
    for skeleton in scene.skeletons:
        print(f"  skeleton {skeleton.path}: {skeleton.joint_count} joints")
    placed: dict[str, list] = {}
    for mesh in scene.meshes:
        if mesh.point_instance is not None:
            placed.setdefault(mesh.point_instance[0], []).append(mesh)
            continue
        if mesh.skin is not None:
            kind = f"skinned ({mesh.skin.method}, {mesh.skin.joint_indices.shape[1]} influences"
            if mesh.skin.blend_shapes is not None:
                kind += f", {mesh.skin.blend_shapes.subshape_count} blend sub-shapes"
            kind += ")"
        elif mesh.animated_points:
            kind = "time-sampled points"
        elif mesh.animated_transform:
            kind = "animated transform"
        else:
            kind = "static"
        if mesh.instance is not None:
            kind += f", inside instance {mesh.instance} (occludes; baked with --deinstance)"
        if mesh.implicit is not None:
            kind = f"{mesh.implicit} tessellated, {kind}, occludes only"
        print(f"  mesh {mesh.path}: {mesh.point_count:,} points, {len(mesh.face_vertex_counts):,} faces, {kind}")
    for instancer, copies in placed.items():
        instances = len({m.point_instance[1] for m in copies})
        if any(m.skin is not None for m in copies):
            kind = "skinned"
        else:
            kind = "animated" if any(m.animated_transform or m.animated_points for m in copies) else "static"
        print(
            f"  PointInstancer {instancer}: {instances:,} instances of {len({m.path for m in copies})} prototype "
            f"meshes, {sum(m.point_count for m in copies):,} points, {kind}, occlude only"
        )
    print(f"  {len(scene.meshes)} meshes, {scene.vertex_count:,} elements")
    for path in scene.light_paths:
        print(f"  light {path}{' (animated)' if scene.lights_animated else ''}")
    from warp_ao.hygiene import report_lines, scene_hygiene

    # The pose a bake finds welded parts in: every mesh where it is, hidden on the first frame or not.
    pose = reader.grouping_pose()
    for light in pose.lights:
        if light.texture_error is not None:
            note = "ambient occlusion does not need it, lighting does"
            warnings.warn(f"light {light.path}: {light.texture_error}; {note}", InputWarning, stacklevel=1)
    print("  mesh hygiene (first frame, world space):")
    for line in report_lines(scene_hygiene(scene, pose)):
        print(f"    {line}")
    from warp_ao.usd.baked import describe_bake

    for line in describe_bake(args.input) or []:
        print(line)
    if args.validate:
        from warp_ao.usd.validate import check_primvar_lengths, validate_stage

        problems = validate_stage(args.input) + check_primvar_lengths(args.input)
        print(f"  validation: {len(problems)} error{'' if len(problems) == 1 else 's'}")
        for problem in problems:
            print(f"    {problem}")
        return 1 if problems else 0
    return 0


def _run_preview(args) -> int:
    from warp_ao.preview import preview_command

    progress, close = _progress_bar(bool(args.animation) and sys.stderr.isatty())
    try:
        written = preview_command(args, progress=progress)
    finally:
        close()
    for path in written:
        print(f"wrote {path}")
    return 0


def _run_report(args) -> int:
    from warp_ao.report import report_command

    for path in report_command(args):
        print(f"wrote {path}")
    from warp_ao.usd.baked import describe_audit

    for line in describe_audit(args.baked):
        print(line)
    return 0


def _run_compare(args) -> int:
    from warp_ao.compare import compare_bakes

    result = compare_bakes(args.baked, args.reference, primvar=args.primvar, sample=args.sample, seed=args.seed)
    if args.json:
        print(result.to_json())
    else:
        print(f"{args.baked} against {args.reference}: {len(result.meshes)} meshes, {result.overall.count:,} values")
        print(result.table())
    return 0


def _run_relight(args) -> int:
    from warp_ao.relight import relight

    color = None
    if args.dome_color is not None:
        try:
            color = [float(v) for v in args.dome_color.split(",")]
        except ValueError:
            raise InputError(f"--dome-color must be R,G,B numbers, got {args.dome_color!r}") from None
    summary = relight(
        args.baked, args.output, dome=args.dome, dome_color=color, dome_sh=args.dome_sh, rotate=args.rotate
    )
    if not args.quiet:
        print(summary.line())
    return 0


def _run_demo(args) -> int:
    from warp_ao.scenes.demo import write_demo

    if not math.isfinite(args.detail) or args.detail <= 0:
        raise InputError(f"--detail must be a positive number, got {args.detail}")
    path = write_demo(args.output, frames=args.frames, detail=args.detail)
    print(f"wrote demo scene {path}")
    return 0


NEGATIVE_VALUE_OPTIONS = ("--frames", "--dome-sh", "--dome-color", "--rotate")
"""Options whose value may start with a minus sign: a frame spec (``-5:-1x2``), a list of SH coefficients
(``-0.2,0.1,...``), a colour or an angle."""


def _attach_negative_values(argv: list[str]) -> list[str]:
    """``--frames -5:-1`` as ``--frames=-5:-1`` (and the same for each of :data:`NEGATIVE_VALUE_OPTIONS`).

    argparse takes a value after an option for an option of its own when it starts with "-" and is not a plain
    negative number (``-3`` passes, ``-5:-1``, ``-5:-1x2`` and ``-0.2,0.1`` do not). No option starts with "-" and a
    digit or a dot, so such a token after one of these options can only be its value.
    """
    out = []
    rest = iter(argv)
    for token in rest:
        if token == "--":
            out += [token, *rest]
            break
        if token in NEGATIVE_VALUE_OPTIONS:
            value = next(rest, None)
            if value is not None and re.match(r"-[\d.]", value):
                out.append(f"{token}={value}")
                continue
            out += [token] if value is None else [token, value]
            continue
        out.append(token)
    return out


STOP_SIGNALS = ("SIGTERM", "SIGHUP")
"""Signals that end a command the way Ctrl-C does (a farm scheduler stops a job with SIGTERM, a closed terminal
sends SIGHUP): no partial output, a bake's finished chunks kept for ``--resume``, one line on stderr, and exit
status 128 plus the signal's number (143, 129)."""


class Stopped(KeyboardInterrupt):
    """Raised in the main thread by a stop signal (:data:`STOP_SIGNALS`); a KeyboardInterrupt, so that every
    clean-up that Ctrl-C runs runs for it too."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def _stop_on_signals():
    """While open, a stop signal raises :class:`Stopped` in the main thread; a second one during the clean-up that
    follows is ignored, so that the clean-up finishes."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread
        return

    def stop(signum, frame):
        for sig in previous:
            signal.signal(sig, signal.SIG_IGN)
        _PENDING_STOP.append(signum)
        raise Stopped(signum)

    def unraisable(info) -> None:
        # A signal that lands in a finalizer (``__del__``) raises where Python only reports and drops it; the
        # next progress call raises it again (:func:`_raise_pending_stop`), so the report is noise.
        if not isinstance(info.exc_value, Stopped):
            hook(info)

    previous = {}
    for name in STOP_SIGNALS:
        sig = getattr(signal, name, None)  # Windows has no SIGHUP
        if sig is not None:
            previous[sig] = signal.getsignal(sig)
    hook = sys.unraisablehook
    sys.unraisablehook = unraisable
    for sig in previous:
        signal.signal(sig, stop)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sys.unraisablehook = hook
        _PENDING_STOP.clear()


_PENDING_STOP: list[int] = []
"""The stop signal this command received, if any (the command line's own state: one command runs at a time)."""


def _raise_pending_stop() -> None:
    """Raise :class:`Stopped` for a stop signal that arrived but did not end the command (it landed in a finalizer,
    where Python drops exceptions)."""
    if _PENDING_STOP:
        raise Stopped(_PENDING_STOP[0])


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(_attach_negative_values(sys.argv[1:] if argv is None else list(argv)))
    import warp as wp

    # Warp's start-up banner and compile notes would interleave with the progress bar and summary.
    wp.config.log_level = wp.LOG_WARNING
    with warnings.catch_warnings():
        show = warnings.showwarning

        def one_line(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, InputWarning):
                print(f"warp-ao: warning: {message}", file=sys.stderr)
            else:
                show(message, category, filename, lineno, file, line)

        warnings.showwarning = one_line
        if not sys.warnoptions:
            warnings.simplefilter("default", InputWarning)  # each distinct one once
        return _run(args)


def _run(args) -> int:
    try:
        with _stop_on_signals():
            return _run_command(args)
    except InputError as error:
        print(f"warp-ao: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as interrupt:
        kept = getattr(interrupt, "resumable", None)
        note = ""
        if kept is not None:
            folder, done, total = kept
            note = f"; {done} of {total} frames are kept in {folder}: run the same command with --resume to go on"
        if isinstance(interrupt, Stopped):
            print(f"warp-ao: stopped by {interrupt}; no output written{note}", file=sys.stderr)
            return 128 + interrupt.signum
        print(f"warp-ao: interrupted; no output written{note}", file=sys.stderr)
        return 130
    except Exception as error:  # an internal error: still one line unless asked for the traceback
        if os.environ.get("WARP_AO_TRACEBACK"):
            raise
        message = str(error).strip().splitlines()
        print(f"warp-ao: internal error: {type(error).__name__}: {message[0] if message else ''}", file=sys.stderr)
        return 2


def _run_command(args) -> int:
    if args.command == "bake":
        return _run_bake(args)
    if args.command == "stitch":
        return _run_stitch(args)
    if args.command == "info":
        return _run_info(args)
    if args.command == "compare":
        return _run_compare(args)
    if args.command == "preview":
        return _run_preview(args)
    if args.command == "report":
        return _run_report(args)
    if args.command == "relight":
        return _run_relight(args)
    return _run_demo(args)


if __name__ == "__main__":
    sys.exit(main())

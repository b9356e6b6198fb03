"""Plots of a bake with matplotlib (``pip install warp-ao[chart]``): what ``warp-ao report BAKED`` writes.

* ``<primvar>_histogram.png``: the distribution of the primvar over all vertices at a few frames;
* ``<primvar>_per_mesh.png``: per mesh, the minimum, mean and maximum over time;
* with a reference bake, ``<primvar>_error.png``: per-frame error curves (:func:`warp_ao.compare.compare_bakes`);
* ``timing.png``, when the output layer records timings in ``customLayerData["warp_ao"]`` (``frame_seconds``:
  a list per baked frame or a mapping of time code to seconds; ``stage_seconds``: seconds per stage); skipped
  otherwise.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from warp_ao.scene import InputError

INSTALL_HINT = "pip install warp-ao[chart]"


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise InputError(f"plots need matplotlib: {INSTALL_HINT}") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _short(path: str) -> str:
    return path.rsplit("/", 1)[-1] or path


def _scalar_samples(path, primvar: str) -> dict[str, dict[float, np.ndarray]]:
    from warp_ao.usd.reader import read_baked_primvar

    samples = read_baked_primvar(path, primvar)
    for mesh, frames in samples.items():
        for values in frames.values():
            if values.ndim != 1:
                raise InputError(f"primvars:{primvar} on {mesh} is not a scalar per vertex; report needs one (ao)")
    return samples


def pick_frames(times: list[float], count: int) -> list[float]:
    """Up to ``count`` time codes spread evenly over ``times`` (first and last included)."""
    times = sorted(times)
    if len(times) <= count:
        return times
    picks = np.linspace(0, len(times) - 1, count).round().astype(int)
    return [times[i] for i in dict.fromkeys(picks.tolist())]


def plot_histogram(samples, out: Path, *, primvar: str = "ao", frames: int = 4) -> Path:
    """Histogram of the primvar over every vertex of every mesh at up to ``frames`` frames.

    Args:
        samples: Mesh path to {time code: values [point_count]} (:func:`warp_ao.usd.reader.read_baked_primvar`).
        out: PNG to write.
        primvar: Name for the labels.
        frames: Frames drawn.
    """
    plt = _pyplot()
    times = sorted(set.intersection(*(set(f) for f in samples.values())))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    pooled = np.concatenate([v for f in samples.values() for v in f.values()])
    low, high = (0.0, 1.0) if pooled.min() >= 0.0 and pooled.max() <= 1.0 else (pooled.min(), pooled.max())
    bins = np.linspace(low, high, 51)
    for t in pick_frames(times, frames):
        values = np.concatenate([samples[m][t] for m in samples])
        label = "default" if np.isnan(t) else f"frame {t:g}"
        ax.hist(values, bins=bins, histtype="step", linewidth=1.5, label=f"{label} (mean {values.mean():.3f})")
    ax.set_xlabel(f"{primvar} per vertex")
    ax.set_ylabel("vertices")
    ax.set_title(f"{primvar} distribution, {len(pooled) // max(len(times), 1):,} vertices")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_per_mesh(samples, out: Path, *, primvar: str = "ao", max_meshes: int = 24) -> Path:
    """Small multiples, one panel per mesh: the mean of the primvar over time, and its minimum and maximum.

    Args:
        samples: Mesh path to {time code: values [point_count]}.
        out: PNG to write.
        primvar: Name for the labels.
        max_meshes: Panels drawn at most (the meshes with the most vertices).
    """
    plt = _pyplot()
    meshes = sorted(samples, key=lambda m: -len(next(iter(samples[m].values()))))[:max_meshes]
    meshes = [m for m in samples if m in meshes]  # keep the stage's order
    cols = min(4, len(meshes))
    rows = -(-len(meshes) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(2.6 * cols + 0.6, 2.2 * rows + 0.7), dpi=100, sharex=True, sharey=True, squeeze=False
    )
    for ax in axes.flat[len(meshes) :]:
        ax.set_visible(False)
    for ax, mesh in zip(axes.flat, meshes, strict=False):
        frames = samples[mesh]
        times = sorted(frames)
        x = np.array([0.0 if np.isnan(t) else t for t in times])
        stats = np.array([[frames[t].min(), frames[t].mean(), frames[t].max()] for t in times])
        marker = "o" if len(x) < 4 else None
        ax.fill_between(x, stats[:, 0], stats[:, 2], color="tab:blue", alpha=0.15, linewidth=0)
        ax.plot(x, stats[:, 2], color="tab:green", linewidth=1.0, label="max", marker=marker)
        ax.plot(x, stats[:, 1], color="tab:blue", linewidth=1.6, label="mean", marker=marker)
        ax.plot(x, stats[:, 0], color="tab:red", linewidth=1.0, label="min", marker=marker)
        ax.set_title(f"{_short(mesh)} ({len(frames[times[0]]):,} vertices)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time code", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel(primvar, fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="lower left")
    shown = "" if len(meshes) == len(samples) else f" ({len(meshes)} of {len(samples)} meshes)"
    fig.suptitle(f"{primvar} per mesh over time: min, mean, max{shown}", fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_error(baked_path, reference_path, out: Path, *, primvar: str = "ao") -> Path:
    """Per-frame error of the bake against a reference: MAE, RMSE, P95, max and bias; temporal error below."""
    from warp_ao.compare import compare_bakes

    plt = _pyplot()
    result = compare_bakes(baked_path, reference_path, primvar=primvar)
    times = list(result.frames)
    x = np.array([0.0 if np.isnan(t) else t for t in times])
    stats = list(result.frames.values())
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), dpi=100, sharex=True, height_ratios=(2, 1))
    marker = "o" if len(x) < 4 else None
    for name, label in (("mean_abs", "mean abs"), ("rmse", "RMSE"), ("p95", "P95"), ("max", "max"), ("bias", "bias")):
        top.plot(x, [getattr(s, name) for s in stats], label=label, marker=marker)
    top.axhline(0.0, color="black", linewidth=0.6)
    top.set_ylabel(f"{primvar} error")
    o = result.overall
    top.set_title(f"{Path(baked_path).name} vs {Path(reference_path).name}: MAE {o.mean_abs:.4f}, P95 {o.p95:.4f}")
    top.grid(alpha=0.3)
    top.legend(fontsize=8, ncol=5, loc="upper center")
    temporal = [(xi, s.temporal, s.reference_change) for xi, s in zip(x, stats, strict=True) if s.temporal is not None]
    if temporal:
        xt, tv, rc = (np.array(v) for v in zip(*temporal, strict=True))
        bottom.plot(xt, tv, label="temporal error |d baked - d reference|", marker=marker)
        bottom.plot(xt, rc, label="reference change |d reference|", linestyle="--", marker=marker)
        bottom.legend(fontsize=8)
    bottom.set_xlabel("time code")
    bottom.set_ylabel("per frame")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def recorded_timing(settings: dict | None) -> tuple[dict[float, float], dict[str, float]]:
    """Timings recorded in a bake's settings: (time code -> seconds of the frame, stage -> seconds); empty when
    the bake recorded none.

    ``frame_seconds`` may be a list (one entry per baked frame, in the order of the recorded ``frames`` spec) or a
    mapping from time code to seconds.
    """
    if not settings:
        return {}, {}
    per_frame: dict[float, float] = {}
    raw = settings.get("frame_seconds")
    if isinstance(raw, dict):
        per_frame = {float(k): float(v) for k, v in raw.items()}
    elif isinstance(raw, list):
        times = settings.get("frame_times")
        keys = [float(t) for t in times] if isinstance(times, list) and len(times) == len(raw) else range(len(raw))
        per_frame = {float(k): float(v) for k, v in zip(keys, raw, strict=True)}
    stages = settings.get("stage_seconds")
    stage_seconds = {str(k): float(v) for k, v in stages.items()} if isinstance(stages, dict) else {}
    return per_frame, stage_seconds


def plot_timing(runs: dict[str, tuple[dict[float, float], dict[str, float]]], out: Path) -> Path:
    """Seconds per frame over time and seconds per stage, for each labelled run that recorded them."""
    plt = _pyplot()
    with_stages = {k: v[1] for k, v in runs.items() if v[1]}
    rows = 2 if with_stages else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 3.2 * rows), dpi=100, squeeze=False)
    curve = axes[0][0]
    for label, (per_frame, _) in runs.items():
        if per_frame:
            keys = sorted(per_frame)
            curve.plot(keys, [per_frame[k] for k in keys], label=label, marker="o" if len(keys) < 4 else None)
    curve.set_xlabel("time code")
    curve.set_ylabel("seconds per frame")
    curve.set_ylim(bottom=0)
    curve.grid(alpha=0.3)
    if any(v[0] for v in runs.values()):
        curve.legend(fontsize=8)
    if with_stages:
        bars = axes[1][0]
        names = sorted({s for stages in with_stages.values() for s in stages})
        width = 0.8 / len(with_stages)
        for k, (label, stages) in enumerate(with_stages.items()):
            positions = np.arange(len(names)) + k * width
            bars.bar(positions, [stages.get(n, 0.0) for n in names], width=width, label=label)
        bars.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names)
        bars.set_ylabel("seconds (all frames)")
        bars.grid(alpha=0.3, axis="y")
        bars.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def write_report(
    baked_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    reference: str | os.PathLike | None = None,
    primvar: str = "ao",
    histogram_frames: int = 4,
) -> list[Path]:
    """Write the report's PNG plots into ``out_dir`` (created if missing).

    Args:
        baked_path: The baked output.
        out_dir: Folder for the plots.
        reference: A reference bake of the same input (usually ``--method raytrace``): adds the error curves.
        primvar: Scalar per-vertex primvar to plot, without ``primvars:``.
        histogram_frames: Frames shown in the histogram.

    Returns:
        The written files, in the order listed in the module docstring.

    Raises:
        InputError: Unreadable files, a missing or non-scalar primvar, or matplotlib is not installed.
    """
    from warp_ao.usd.baked import bake_settings

    _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    samples = _scalar_samples(baked_path, primvar)
    written = [
        plot_histogram(samples, out / f"{primvar}_histogram.png", primvar=primvar, frames=histogram_frames),
        plot_per_mesh(samples, out / f"{primvar}_per_mesh.png", primvar=primvar),
    ]
    if reference is not None:
        written.append(plot_error(baked_path, reference, out / f"{primvar}_error.png", primvar=primvar))
    runs = {Path(baked_path).name: recorded_timing(bake_settings(baked_path))}
    if reference is not None:
        runs[Path(reference).name] = recorded_timing(bake_settings(reference))
    if any(per_frame or stages for per_frame, stages in runs.values()):
        written.append(plot_timing(runs, out / "timing.png"))
    return written


def add_report_arguments(parser) -> None:
    """Add the ``warp-ao report`` options to an ``argparse`` sub-parser."""
    parser.add_argument("baked", metavar="BAKED", help="baked output")
    parser.add_argument("-o", "--output-dir", metavar="DIR", help="folder for the plots (default: BAKED_report)")
    parser.add_argument("--reference", metavar="REFERENCE", help="reference bake: adds per-frame error curves")
    parser.add_argument("--primvar", default="ao", help="scalar per-vertex primvar to plot")


def report_command(args) -> list[Path]:
    """Run ``warp-ao report`` from parsed arguments; returns the files written."""
    baked = Path(args.baked)
    out_dir = args.output_dir or baked.with_name(f"{baked.stem}_report")
    return write_report(baked, out_dir, reference=args.reference, primvar=args.primvar)

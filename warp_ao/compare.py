"""Error metrics of a baked accessibility against a reference bake (usually ``--method raytrace``).

Per frame and overall: mean absolute error, RMSE, 95th percentile and maximum of the absolute error, and the bias
(mean of baked minus reference). Temporal error compares frame-to-frame changes: the mean absolute difference
between the baked change and the reference change from one frame to the next, next to the reference's own mean
change, so that popping shows up even where per-frame error is small.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from warp_ao.scene import InputError


@dataclass
class ErrorStats:
    """Error of one frame or of all frames pooled.

    Attributes:
        mean_abs: Mean absolute error.
        rmse: Root mean square error.
        p95: 95th percentile of the absolute error.
        max: Largest absolute error.
        bias: Mean of baked minus reference (positive: baked is too open).
        temporal: Mean |(baked change) - (reference change)| to the previous frame, or None on the first frame.
        reference_change: Mean |reference change| to the previous frame, or None on the first frame.
        count: Vertices compared.
    """

    mean_abs: float
    rmse: float
    p95: float
    max: float
    bias: float
    temporal: float | None = None
    reference_change: float | None = None
    count: int = 0


def error_stats(baked: np.ndarray, reference: np.ndarray) -> ErrorStats:
    """Per-vertex error statistics of ``baked`` against ``reference`` (same shape, [vertex_count])."""
    difference = np.asarray(baked, dtype=np.float64) - np.asarray(reference, dtype=np.float64)
    absolute = np.abs(difference)
    return ErrorStats(
        mean_abs=float(absolute.mean()),
        rmse=float(np.sqrt(np.mean(difference**2))),
        p95=float(np.percentile(absolute, 95)),
        max=float(absolute.max()),
        bias=float(difference.mean()),
        count=int(difference.size),
    )


@dataclass
class Comparison:
    """Result of :func:`compare_bakes`: per-frame and overall statistics."""

    frames: dict[float, ErrorStats] = field(default_factory=dict)
    overall: ErrorStats | None = None
    meshes: list[str] = field(default_factory=list)

    def table(self) -> str:
        """A markdown table, one row per frame and a last row for all frames."""
        lines = [
            "| frame | mean abs | RMSE | P95 | max | bias | temporal | ref change |",
            "|---|---|---|---|---|---|---|---|",
        ]

        def row(label: str, s: ErrorStats) -> str:
            temporal = "-" if s.temporal is None else f"{s.temporal:.4f}"
            change = "-" if s.reference_change is None else f"{s.reference_change:.4f}"
            return (
                f"| {label} | {s.mean_abs:.4f} | {s.rmse:.4f} | {s.p95:.4f} | {s.max:.4f} | {s.bias:+.4f} "
                f"| {temporal} | {change} |"
            )

        for t, stats in self.frames.items():
            lines.append(row(_frame_label(t), stats))
        lines.append(row("all", self.overall))
        return "\n".join(lines)

    def to_json(self) -> str:
        """The comparison as JSON (frames keyed by time code)."""
        return json.dumps(
            {
                "meshes": self.meshes,
                "frames": {_frame_label(t): asdict(s) for t, s in self.frames.items()},
                "overall": asdict(self.overall),
            },
            indent=2,
        )


def compare_arrays(baked: dict[float, np.ndarray], reference: dict[float, np.ndarray]) -> Comparison:
    """Compare per-frame arrays keyed by time code (each shape [vertex_count]).

    Raises:
        InputError: No common frames, or arrays of different lengths.
    """
    times = sorted(set(baked) & set(reference), key=lambda t: (math.isnan(t), t))
    if not times:
        raise InputError("the baked output and the reference share no frame")
    result = Comparison()
    previous = None
    pooled_b, pooled_r, temporal, changes = [], [], [], []
    for t in times:
        b, r = np.asarray(baked[t], dtype=np.float64), np.asarray(reference[t], dtype=np.float64)
        if b.shape != r.shape:
            raise InputError(f"frame {t:g}: baked has {b.shape[0]} values, the reference {r.shape[0]}")
        stats = error_stats(b, r)
        if previous is not None:
            pb, pr = previous
            stats.temporal = float(np.mean(np.abs((b - pb) - (r - pr))))
            stats.reference_change = float(np.mean(np.abs(r - pr)))
            temporal.append(stats.temporal)
            changes.append(stats.reference_change)
        previous = (b, r)
        result.frames[t] = stats
        pooled_b.append(b)
        pooled_r.append(r)
    result.overall = error_stats(np.concatenate(pooled_b), np.concatenate(pooled_r))
    if temporal:
        result.overall.temporal = float(np.mean(temporal))
        result.overall.reference_change = float(np.mean(changes))
    return result


def _only_default(samples: dict[float, np.ndarray]) -> bool:
    """True when a primvar has a default value and no time samples (its time code is ``nan``)."""
    return len(samples) == 1 and math.isnan(next(iter(samples)))


def _frame_label(t: float) -> str:
    return "default" if math.isnan(t) else f"{t:g}"


def compare_bakes(
    baked_path: str | os.PathLike,
    reference_path: str | os.PathLike,
    *,
    primvar: str = "ao",
    sample: int | None = None,
    seed: int = 0,
) -> Comparison:
    """Compare ``primvars:ao`` (or another scalar primvar) of two baked layers over their common meshes and frames.

    Args:
        baked_path: The baked output to judge.
        reference_path: The reference bake (for example ``warp-ao bake --method raytrace --samples 1024``).
        primvar: Primvar name without ``primvars:``.
        sample: Compare a seeded random subset of this many vertices (over all meshes); None compares all.
        seed: Seed of the vertex subset.

    Raises:
        InputError: Unreadable files, no common mesh or frame, or mismatched lengths.
    """
    from warp_ao.usd.reader import read_baked_primvar

    baked = read_baked_primvar(baked_path, primvar)
    reference = read_baked_primvar(reference_path, primvar)
    meshes = sorted(set(baked) & set(reference))
    if not meshes:
        raise InputError(f"{baked_path} and {reference_path} share no mesh with primvars:{primvar}")
    for m in meshes:
        # A static bake's default value holds at every frame of a time-sampled one.
        if _only_default(baked[m]) and not _only_default(reference[m]):
            baked[m] = dict.fromkeys(reference[m], next(iter(baked[m].values())))
        elif _only_default(reference[m]) and not _only_default(baked[m]):
            reference[m] = dict.fromkeys(baked[m], next(iter(reference[m].values())))
    times = sorted(set.intersection(*(set(baked[m]) & set(reference[m]) for m in meshes)))
    for m in meshes:
        for t in times:
            if baked[m][t].shape != reference[m][t].shape:
                raise InputError(
                    f"{m} at {t:g}: {baked[m][t].shape[0]} baked values, {reference[m][t].shape[0]} in the reference"
                )
    flat_b = {t: np.concatenate([baked[m][t].reshape(-1) for m in meshes]) for t in times}
    flat_r = {t: np.concatenate([reference[m][t].reshape(-1) for m in meshes]) for t in times}
    if sample is not None and times:
        count = len(flat_b[times[0]])
        chosen = np.sort(np.random.default_rng(seed).choice(count, size=min(sample, count), replace=False))
        flat_b = {t: v[chosen] for t, v in flat_b.items()}
        flat_r = {t: v[chosen] for t, v in flat_r.items()}
    result = compare_arrays(flat_b, flat_r)
    result.meshes = meshes
    return result

"""The microbuffer's cell tables, built on the host once per resolution: each cell's share of the cosine-weighted
hemisphere and representative direction (:func:`cell_table`), its near-field rays (:func:`cell_samples`) and a
cone about them (:func:`cell_cones`). :mod:`warp_ao.kernels.microbuffer` reads them through its ``CellArrays``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from warp_ao.kernels.microbuffer import MAX_CELL_SAMPLES
from warp_ao.kernels.sh import basis_values
from warp_ao.kernels.tuning import CELL_SUPERSAMPLE, MIN_CELL_RAYS

# Rook placements (one per row and per column) of n points with the largest least distance between two of them, for
# each n up to 6 (found by trying every permutation; tests/test_occlusion.py checks them).
ROOK_COLUMNS = {1: (0,), 2: (0, 1), 3: (0, 1, 2), 4: (1, 3, 0, 2), 5: (0, 2, 4, 1, 3), 6: (0, 2, 4, 1, 3, 5)}


def _split_bounds(count: int, parts: int) -> list[int]:
    """Where ``np.array_split`` of ``count`` items into ``parts`` cuts: ``parts + 1`` offsets from 0 to ``count``."""
    size, extra = divmod(count, parts)
    return [k * size + min(k, extra) for k in range(parts + 1)]


def _rook_columns(n: int) -> tuple[int, ...]:
    """Column of each row's point in a rook placement of ``n`` points: the table's, or a coprime stride beyond it."""
    if n in ROOK_COLUMNS:
        return ROOK_COLUMNS[n]
    stride = max(1, round(0.618 * n))
    while math.gcd(stride, n) != 1:
        stride += 1
    return tuple(i * stride % n for i in range(n))


@functools.lru_cache(maxsize=16)
def cell_samples(
    resolution: int, elevation_step: float, *, supersample: int = CELL_SUPERSAMPLE, min_rays: int = MIN_CELL_RAYS
) -> tuple[np.ndarray, np.ndarray]:
    """Near-field ray directions of every microbuffer cell.

    A cell is a square of the unit disk, so the directions it stands for span a range of elevations that grows
    towards the rim: an outermost cell reaches from the horizon to 26 degrees at 24 x 24 (sine 0.44; 29 degrees at
    16 x 16). One ray through its centroid misses occluders near the horizon (a surface that curves up just beside
    the receiver). Such cells get one ray per ``elevation_step`` of their span in sine of elevation, each through
    the centroid of an equal share of the cell's part of the disk (equal shares of the cosine-weighted hemisphere),
    split by distance from the centre.
    With a finite ``elevation_step`` every cell gets at least ``min_rays``: then each share (a band at one distance
    from the centre) is cut again into as many strips across the cell, and its ray passes through the centroid of
    one strip, the strips chosen in rook order (:data:`ROOK_COLUMNS`), so that no two rays share a band or a strip.
    One ray, or a column of rays along the radius, flips a cell's whole share at once when an edge sweeps across it
    sideways.

    Args:
        resolution: Cells per side.
        elevation_step: Largest span of sine of elevation one ray stands for; ``math.inf`` gives every cell the one
            ray through its :func:`cell_table` direction.
        supersample: Samples per cell side used to measure each cell's part of the disk.
        min_rays: Fewest rays in a cell that holds that many supersamples (with a finite ``elevation_step``).

    Returns:
        ``(sample_start, sample_point)``: where each cell's rays start (rays of cell c are ``sample_start[c]`` to
        ``sample_start[c + 1] - 1``; none for cells outside the disk), int32, shape [resolution^2 + 1]; and the unit
        ray directions in the tangent frame (x, y in the disk, z up), float32, shape [ray_count, 3]. Both are
        read-only: one table serves every baker of the same settings (building it takes about 60 ms at 24 x 24).
    """
    weight, point = cell_table(resolution, supersample=supersample)
    sample_x, sample_y, sample_inside = _cell_supersamples(resolution, supersample)
    sample_r = np.hypot(sample_x, sample_y)
    sample_z = np.sqrt(np.maximum(0.0, 1.0 - sample_r * sample_r))
    counts = np.zeros(resolution * resolution, dtype=np.int64)
    rays = []
    # Sums by np.add.reduce over 1-d arrays, as ndarray.mean takes them (one call less each): the table is the same
    # to the bit as the straightforward form's, in about half the time.
    for cell in np.flatnonzero(weight > 0.0):
        inside = sample_inside[cell]
        x, y = sample_x[cell][inside], sample_y[cell][inside]
        r, z = sample_r[cell][inside], sample_z[cell][inside]
        split = int(np.clip(np.ceil((z.max() - z.min()) / elevation_step), 1, MAX_CELL_SAMPLES)) if len(x) else 1
        # A rim cell holds only a few of its supersamples inside the disk: no more rays than those (an empty share
        # would give a NaN direction, which no triangle ever blocks).
        split = max(1, min(split, len(x)))
        rooks = math.isfinite(elevation_step) and split < min(min_rays, len(x))
        if rooks:
            split = min(min_rays, len(x))
        counts[cell] = split
        if split == 1:
            rays.append(point[cell])
            continue
        order = np.argsort(r)
        bands = _split_bounds(len(x), split)
        if rooks:
            # Bands by distance from the centre as below, each ray at one strip across the cell (the strips of the
            # bands in rook order): rays at distinct heights and distinct azimuths, so an edge that sweeps the cell
            # either way crosses them one at a time.
            centre_x, centre_y = np.add.reduce(x) / len(x), np.add.reduce(y) / len(y)
            across = np.array([-centre_y, centre_x])
            across /= max(np.linalg.norm(across), 1.0e-12)
            along_across = x * across[0] + y * across[1]
            column = _rook_columns(split)
        for band in range(split):
            share = order[bands[band] : bands[band + 1]]
            if rooks:
                strips = _split_bounds(len(share), split)
                first, last = strips[column[band]], strips[column[band] + 1]
                if last > first:
                    share = share[np.argsort(along_across[share])][first:last]
            px, py = np.add.reduce(x[share]) / len(share), np.add.reduce(y[share]) / len(share)
            rays.append([px, py, math.sqrt(max(0.0, 1.0 - px * px - py * py))])
    start = np.zeros(resolution * resolution + 1, dtype=np.int32)
    np.cumsum(counts, out=start[1:])
    rays = np.asarray(rays, dtype=np.float32).reshape(-1, 3)
    start.flags.writeable = False
    rays.flags.writeable = False
    return start, rays


@functools.lru_cache(maxsize=16)
def cell_cones(resolution: int, elevation_step: float) -> np.ndarray:
    """A cone that holds every near-field ray of each cell (:func:`cell_samples`).

    Args:
        resolution: Cells per side.
        elevation_step: As in :func:`cell_samples`.

    Returns:
        Per cell, the unit axis of the cone (the normalised mean of its rays; zero for cells outside the disk) and
        the sine of its half-angle (the widest angle from the axis to a ray, plus 1e-4 so that float32 rounding in
        the kernels cannot leave a ray outside), float32, shape [resolution^2, 4]; read-only.
    """
    start, rays = cell_samples(resolution, elevation_step)
    cones = np.zeros((resolution * resolution, 4), dtype=np.float64)
    for cell in range(resolution * resolution):
        own = rays[start[cell] : start[cell + 1]].astype(np.float64)
        if len(own) == 0:
            continue
        axis = own.sum(axis=0)
        axis /= np.linalg.norm(axis)
        cos_widest = float(np.clip((own @ axis).min(), -1.0, 1.0))
        cones[cell, :3] = axis
        cones[cell, 3] = math.sqrt(max(0.0, 1.0 - cos_widest * cos_widest)) + 1.0e-4
    cones = cones.astype(np.float32)
    cones.flags.writeable = False
    return cones


def _cell_supersamples(resolution: int, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``supersample x supersample`` grid of points in every cell (cells row by row, points row by row within a
    cell): x and y in the disk, float64, and whether each lies inside the unit disk, each shape
    [resolution^2, supersample^2]."""
    h = 2.0 / resolution
    s = (np.arange(supersample) + 0.5) / supersample
    along = -1.0 + (np.arange(resolution)[:, None] + s[None, :]) * h  # [cell column or row, sample]
    shape = (resolution, resolution, supersample, supersample)  # cell row, cell column, sample row, sample column
    x = np.broadcast_to(along[None, :, None, :], shape).reshape(resolution * resolution, -1)
    y = np.broadcast_to(along[:, None, :, None], shape).reshape(resolution * resolution, -1)
    return x, y, x * x + y * y < 1.0


def cell_table(resolution: int, *, supersample: int = CELL_SUPERSAMPLE) -> tuple[np.ndarray, np.ndarray]:
    """Cells of a microbuffer: a ``resolution x resolution`` grid over [-1, 1]^2 clipped to the unit disk.

    Args:
        resolution: Cells per side.
        supersample: Samples per cell side used to measure each cell's share of the disk.

    Returns:
        ``(cell_weight, cell_point)``: each cell's share of the cosine-weighted hemisphere (its area inside the unit
        disk over pi, normalised to sum 1), float32, shape [resolution^2]; and its representative unit direction
        (the centroid of its part of the disk lifted to the hemisphere; cells outside get a direction on the
        horizon), float32, shape [resolution^2, 3].
    """
    h = 2.0 / resolution
    x, y, inside = _cell_supersamples(resolution, supersample)
    count = inside.sum(axis=1)
    weight = count / float(supersample * supersample)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_x = np.where(inside, x, 0.0).sum(axis=1) / count
        mean_y = np.where(inside, y, 0.0).sum(axis=1) / count
    # Cells wholly outside the disk get their centre pulled onto the horizon.
    centre = -1.0 + (np.arange(resolution) + 0.5) * h
    centre_x = np.tile(centre, resolution)
    centre_y = np.repeat(centre, resolution)
    with np.errstate(divide="ignore", invalid="ignore"):
        # (An odd grid's centre cell lies at the origin; it is inside the disk, so its scale is never used.)
        scale = 0.999 / np.hypot(centre_x, centre_y)
        px = np.where(count > 0, mean_x, centre_x * scale)
        py = np.where(count > 0, mean_y, centre_y * scale)
    point = np.stack([px, py, np.sqrt(np.maximum(0.0, 1.0 - px * px - py * py))], axis=1)
    weight /= weight.sum()
    return weight.astype(np.float32), point.astype(np.float32)


def disk_row_masks(cell_weight: np.ndarray, resolution: int) -> np.ndarray:
    """One int32 per row of the grid with bit ``x`` set where cell ``(x, row)`` lies inside the disk.

    The microbuffer starts each receiver's live cells from these (:class:`warp_ao.kernels.microbuffer.CellArrays`).

    Args:
        cell_weight: Each cell's share of the hemisphere (:func:`cell_table`), shape [resolution^2].
        resolution: Cells per side, at most 31.

    Returns:
        int32, shape [resolution].
    """
    if resolution > 31:
        raise ValueError(f"a row of {resolution} cells does not fit one int32 of bits")
    inside = np.asarray(cell_weight).reshape(resolution, resolution) > 0.0
    return (inside * (1 << np.arange(resolution, dtype=np.int64))).sum(axis=1).astype(np.int32)


def cell_sh_table(resolution: int, coefficients: int, *, supersample: int = CELL_SUPERSAMPLE) -> np.ndarray:
    """Each cell's mean of the SH basis (:func:`warp_ao.kernels.sh.basis_values`) over its part of the unit disk
    lifted to the hemisphere, in the tangent frame (x, y in the disk, z up): uniform in the disk is cosine-weighted
    on the hemisphere (Nusselt), so a cell's open share times these is its part of the transfer
    ``(1/pi) * integral of V max(0, n.w) Y_j dw``. Cells wholly outside the disk get 0.

    Args:
        resolution: Cells per side.
        coefficients: 9 or 16.
        supersample: Points per cell side averaged over (the cell table's).

    Returns:
        Float32, shape [resolution^2, coefficients].
    """
    x, y, inside = _cell_supersamples(resolution, supersample)
    z = np.sqrt(np.maximum(0.0, 1.0 - x * x - y * y))
    values = basis_values(np.stack([x, y, z], axis=-1), coefficients) * inside[..., None]
    count = inside.sum(axis=1)
    return (values.sum(axis=1) / np.maximum(count, 1)[:, None]).astype(np.float32)

"""A generated crowd: many skinned demo figures on one ground plane, for scaling measurements (10k to 1M+ elements).

``write_crowd`` writes a Y-up stage (metersPerUnit 1) with ``/World`` (the default prim) holding ``/World/Ground``,
an open quad grid under the whole crowd, and ``/World/Crowd/Figure_NNNN``: Xforms on a jittered grid (about 1.1
units apart, each turned by a random angle) whose child ``Figure`` is the demo's skinned figure
(:func:`warp_ao.scenes.demo.write_demo`: six skinned meshes, one Skeleton and SkelAnimation each), referenced
with a random time offset so that the figures move out of step. The stage is flattened into one file, so it
needs nothing beside it; time offsets are baked into the flattened animation samples.

Element count (vertices of all meshes): ``characters * figure vertices + ground vertices``; the figure has about
``5,000 * detail ** 2`` vertices. :func:`characters_for` picks the number of figures for a target element count.
"""

from __future__ import annotations

import argparse
import functools
import math
import tempfile
from pathlib import Path

import numpy as np

from warp_ao.scenes.demo import FIGURE_PATH, GROUND_PATH, write_demo
from warp_ao.scenes.primitives import animated_stage, define_mesh, export_stage, grid_plane

CROWD_PATH = "/World/Crowd"
SPACING = 1.1
"""Distance between neighbouring figures on the grid (scene units); arms reach about 0.7 from the body axis."""
GROUND_CELL = 0.1
"""Ground quad size (scene units)."""


def _layout(characters: int) -> tuple[int, float]:
    """Grid columns and the ground's edge length for ``characters`` figures."""
    columns = max(1, math.ceil(math.sqrt(characters)))
    rows = math.ceil(characters / columns)
    return columns, (max(columns, rows) + 1) * SPACING


def ground_vertices(characters: int) -> int:
    """Vertices of the ground under ``characters`` figures."""
    _, size = _layout(characters)
    n = max(2, round(size / GROUND_CELL))
    return (n + 1) ** 2


@functools.lru_cache(maxsize=8)
def figure_vertices(detail: float = 1.0) -> int:
    """Vertices of one figure at ``detail`` (written and counted, not estimated)."""
    from pxr import Usd, UsdGeom

    with tempfile.TemporaryDirectory() as tmp:
        path = write_demo(Path(tmp) / "figure.usdc", frames=2, detail=detail)
        stage = Usd.Stage.Open(str(path))
        count = sum(
            len(UsdGeom.Mesh(p).GetPointsAttr().Get())
            for p in stage.Traverse()
            if p.IsA(UsdGeom.Mesh) and str(p.GetPath()).startswith(FIGURE_PATH)
        )
        del stage
    return count


def characters_for(elements: int, detail: float = 1.0) -> int:
    """The number of figures whose crowd (figures and ground) comes closest to ``elements`` vertices."""
    per_figure = figure_vertices(detail)
    best = max(1, round(elements / per_figure))
    candidates = range(max(1, best - 3), best + 4)
    return min(candidates, key=lambda c: abs(c * per_figure + ground_vertices(c) - elements))


def write_crowd(
    path: str | Path,
    *,
    characters: int = 16,
    frames: int = 24,
    detail: float = 1.0,
    fps: float = 24.0,
    seed: int = 0,
) -> Path:
    """Write the crowd stage (see the module docstring) to ``path``; .usda, .usdc or .usd by the extension.

    Args:
        path: Output file; parent folders are created.
        characters: Number of figures, >= 1.
        frames: Number of frames (time codes 1..frames), >= 2.
        detail: Tessellation of each figure, > 0 (``write_demo``'s detail).
        fps: ``timeCodesPerSecond`` (and ``framesPerSecond``).
        seed: Seed of the positions, turns and time offsets.

    Returns:
        The written path.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom

    if characters < 1:
        raise ValueError(f"characters must be >= 1 (got {characters})")
    rng = np.random.default_rng(seed)
    columns, size = _layout(characters)
    with tempfile.TemporaryDirectory() as tmp:
        figure = write_demo(Path(tmp) / "figure.usdc", frames=frames, detail=detail, fps=fps)
        stage, world = animated_stage(frames, fps)
        define_mesh(stage, GROUND_PATH, *grid_plane(size, max(2, round(size / GROUND_CELL)), 0.0))
        UsdGeom.Xform.Define(stage, CROWD_PATH)
        origin = -0.5 * (columns - 1) * SPACING
        for i in range(characters):
            row, col = divmod(i, columns)
            jitter = rng.uniform(-0.1, 0.1, size=2) * SPACING
            place = UsdGeom.Xform.Define(stage, f"{CROWD_PATH}/Figure_{i:04d}")
            place.AddTranslateOp().Set(
                Gf.Vec3d(origin + col * SPACING + jitter[0], 0.0, origin + row * SPACING + jitter[1])
            )
            place.AddRotateYOp().Set(float(rng.uniform(0.0, 360.0)))
            child = stage.DefinePrim(place.GetPath().AppendChild("Figure"))
            offset = Sdf.LayerOffset(float(rng.integers(0, max(1, frames - 1))))
            child.GetReferences().AddReference(str(figure), Sdf.Path(FIGURE_PATH), offset)
        flat = stage.Flatten()
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        flat_stage = Usd.Stage.Open(flat)
        written = export_stage(flat_stage, out)
        del flat_stage, flat, stage
    return written


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m warp_ao.scenes.crowd OUT.usdc [--characters N | --elements N]``."""
    parser = argparse.ArgumentParser(prog="python -m warp_ao.scenes.crowd", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="output stage (.usda, .usdc or .usd)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--characters", type=int, default=16, help="number of figures")
    group.add_argument("--elements", type=int, help="target element (vertex) count instead of --characters")
    parser.add_argument("--frames", type=int, default=24, help="frames, time codes 1..N")
    parser.add_argument("--detail", type=float, default=1.0, help="figure tessellation (1.0: ~5k vertices each)")
    parser.add_argument("--seed", type=int, default=0, help="seed of placement and time offsets")
    args = parser.parse_args(argv)
    characters = characters_for(args.elements, args.detail) if args.elements else args.characters
    try:
        path = write_crowd(args.out, characters=characters, frames=args.frames, detail=args.detail, seed=args.seed)
    except (ValueError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    print(f"wrote {path}: {characters} figures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

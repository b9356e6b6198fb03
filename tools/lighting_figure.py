"""The README's lighting picture: the generated room baked with lighting, shown as direct, indirect and their sum.

    python tools/lighting_figure.py --out docs/figures/lighting/room_frame12.png

Bakes :func:`warp_ao.scenes.room.write_room` with the default disk method (one bounce) at one frame, then renders
``primvars:directIrradiance``, ``primvars:indirectIrradiance`` (two stops brighter) and their sum with
``warp-ao preview``'s renderer through the room's camera, side by side.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/figures/lighting/room_frame12.png"))
    parser.add_argument("--frame", type=float, default=12.0)
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args(argv)

    import warp as wp
    from PIL import Image

    wp.config.quiet = True
    import warp_ao
    from warp_ao.preview import render_frame
    from warp_ao.scenes.room import write_room

    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        room = write_room(folder / "room.usda", frames=24)
        baked = folder / "room_lit.usdc"
        summary = warp_ao.bake(room, baked, frames=f"{args.frame:g}")
        print(summary.line())
        panels = []
        for primvar, exposure in (
            ("directIrradiance", -1.0),
            ("indirectIrradiance", 1.0),
            ("directIrradiance+indirectIrradiance", -1.0),
        ):
            image = folder / f"{primvar.replace('+', '_')}.png"
            render_frame(
                baked,
                frame=args.frame,
                output=image,
                primvar=primvar,
                exposure=exposure,
                width=args.width,
                height=args.height,
            )
            panels.append(np.asarray(Image.open(image).convert("RGB")))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(panels, axis=1)).save(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What the audit (warp_ao.audit) adds to a default bake: CesiumMan and the demo, audit on and off, interleaved.

Each round bakes every scene with the defaults (``warp-ao bake`` as a user runs it: every core, ``parallel="auto"``)
once with ``audit="off"`` and once with the default audit, in alternating order, after a warm-up bake that loads
the kernels; it prints per scene the median wall seconds of each, their ratio, and the audit's own seconds (recorded
in the output) over the bake without it. On a shared host compare ratios, not seconds.

    python tools/audit_cost.py --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CESIUM_MAN = REPO.parent / "shared" / "assets" / "characters" / "CesiumMan.usdz"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3, help="bakes of each scene with and without the audit")
    parser.add_argument("--audit", type=int, default=None, help="vertices per audited frame (default the bake's)")
    parser.add_argument("--json", type=Path, help="also write the measurements here")
    args = parser.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    from warp_ao.audit import AUDIT_VERTICES
    from warp_ao.bake import bake
    from warp_ao.scenes.demo import write_demo

    vertices = args.audit or AUDIT_VERTICES
    folder = Path(tempfile.mkdtemp(prefix="audit-cost-"))
    scenes = {"demo": write_demo(folder / "demo.usda")}
    if CESIUM_MAN.exists():
        scenes["CesiumMan"] = CESIUM_MAN
    results = {}
    for name, path in scenes.items():
        bake(path, folder / "warm.usdc", frames="1:4")  # kernels loaded, stage cached by the OS
        off, on, own = [], [], []
        for k in range(args.rounds):
            order = ("off", "on") if k % 2 == 0 else ("on", "off")
            for which in order:
                summary = bake(path, folder / f"{name}_{which}.usdc", audit="off" if which == "off" else vertices)
                if which == "off":
                    off.append(summary.seconds)
                else:
                    on.append(summary.seconds)
                    own.append(summary.audit["seconds"])
        results[name] = {
            "frames": summary.frame_count,
            "vertices": summary.element_count,
            "audit_vertices": summary.audit["vertices"],
            "off_seconds": off,
            "on_seconds": on,
            "audit_seconds": own,
            "ratio": statistics.median(on) / statistics.median(off),
            "audit_share": statistics.median(own) / statistics.median(off),
        }
        r = results[name]
        print(
            f"{name}: {r['frames']} frames, {r['vertices']:,} vertices; bake {statistics.median(off):.2f} s without "
            f"the audit, {statistics.median(on):.2f} s with it ({r['ratio']:.3f}x); the audit's own "
            f"{statistics.median(own):.3f} s = {100 * r['audit_share']:.1f}% ({r['audit_vertices']} vertices, "
            f"load average {os.getloadavg()[0]:.1f})"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where a stage's kernels spend their time, line by line: perf samples of JIT code on one module of ``kernels/``.

Warp compiles CPU kernels in process, so ``perf`` sees only anonymous JIT addresses. This tool runs one stage of a
frame in a loop under ``perf record``, with one kernel module (``--kernels``, default ``warp_ao.kernels.microbuffer``,
the walk) compiled with line tables (module options
``cpu_compiler_flags`` ``-debug-info-kind=line-tables-only`` and ``lineinfo``; the code is otherwise the same
optimised build). It then finds where the module's object file (from Warp's kernel cache) was loaded, by the offset
that puts the most samples on its instruction boundaries, and maps each sample through ``addr2line`` to the innermost
line of that module's source in its chain of inlined calls (a ``@wp.func``'s signature lines stand for the
argument handling of its inlined calls). Samples outside the module (Python, other kernel modules) are counted but
not mapped.

Stages: ``occlusion`` (:meth:`warp_ao.occlusion.DiskOcclusion.compute`: the walk, the microbuffer and the fold test)
or ``update`` (elements, surface steps, refit and the burial walk). One thread, the middle frame.

Needs Linux ``perf``, ``objdump`` and ``addr2line`` (binutils).

    python tools/profile_lines.py                                   # the demo, occlusion, 10 s
    python tools/profile_lines.py --input ../shared/assets/characters/CesiumMan.usdz --top 30
    python tools/profile_lines.py --stage update --kernels burial --seconds 20
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from warp_ao.cli import HelpFormatter

REPO = Path(__file__).resolve().parents[1]
LINE_TABLES = {"cpu_compiler_flags": "-debug-info-kind=line-tables-only -dwarf-version=4", "lineinfo": True}
TOOLS = ("perf", "objdump", "addr2line")


def run_child(args) -> None:
    """The profiled process: compile with line tables, run the stage in a loop, print the object file as JSON."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    import importlib

    kernels = importlib.import_module(f"warp_ao.kernels.{args.kernels}")
    # Before the first launch, so that the module compiles (or loads from the cache) with line tables.
    wp.set_module_options(LINE_TABLES, module=kernels)
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    reader = StageReader(args.input)
    times = reader.frames()
    pose = reader.pose(times[len(times) // 2])
    baker = FrameBaker(reader.scene, workers=1, grouping_pose=reader.grouping_pose())
    list(baker.frame(pose))
    disk = baker.disk
    points = baker.geometry.update(pose)
    stage = (lambda: disk.compute()) if args.stage == "occlusion" else (lambda: disk.update(points))
    count = 0
    started = time.perf_counter()
    while time.perf_counter() - started < args.seconds:
        stage()
        count += 1
    module = wp.get_module(kernels.__name__)
    # The cache folder's hash depends on the block size the module was loaded with (the keys of its options).
    objects = [
        path
        for block_dim in module.resolved_options
        for path in sorted((Path(wp.config.kernel_cache_dir) / module.get_module_identifier(block_dim)).glob("*.o"))
    ]
    print(json.dumps({"object": str(objects[0]) if objects else None, "runs": count, "receivers": disk.vertex_count}))


def _instructions(obj: str) -> tuple[dict[int, str], list[tuple[int, str]]]:
    """Instruction offsets in the object's code section, each with its function; and the functions' starts."""
    listing = subprocess.run(
        ["objdump", "-d", "--no-show-raw-insn", "-j", ".ltext", obj], capture_output=True, text=True, check=True
    ).stdout
    instructions, functions, current = {}, [], None
    for line in listing.splitlines():
        head = re.match(r"^([0-9a-f]+) <(.*)>:", line)
        if head:
            current = head.group(2)
            functions.append((int(head.group(1), 16), current))
            continue
        body = re.match(r"\s+([0-9a-f]+):\s", line)
        if body and current is not None:
            instructions[int(body.group(1), 16)] = current
    return instructions, functions


def _load_offset(samples: collections.Counter, instructions: dict[int, str]) -> int:
    """The load address of the code section: the offset that puts the most hot samples on instruction boundaries."""
    hot = [(count, address) for address, count in samples.most_common(400)]
    first = hot[0][1]
    best, best_score = 0, -1
    for offset in instructions:
        base = first - offset
        score = sum(count for count, address in hot if (address - base) in instructions)
        if score > best_score:
            best, best_score = base, score
    return best


def _source_lines(
    obj: str, offsets: list[int], name: str, *, outermost: bool = False, within: tuple[int, int] = (0, 0)
) -> dict[int, int | None]:
    """Innermost line of ``kernels/<name>.py`` in each offset's inline chain (None where there is none); with
    ``outermost``, the chain's last line in ``within`` (first, end) lines: a kernel body's line that the inlined
    calls hang from (the chain also names wrapper lines outside the kernel)."""
    out: dict[int, int | None] = {}
    chains: dict[int, list[int]] = {}
    for chunk in range(0, len(offsets), 2000):
        part = offsets[chunk : chunk + 2000]
        text = subprocess.run(
            ["addr2line", "-a", "-i", "-j", ".ltext", "-e", obj, *[hex(o) for o in part]],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        current = None
        for line in text.splitlines():
            if line.startswith("0x"):
                current = int(line, 16)
                out[current] = None
                continue
            match = re.search(rf"\b{re.escape(name)}\.py:(\d+)", line)
            if match and current is not None:
                number = int(match.group(1))
                chains.setdefault(current, []).append(number)
                if out[current] is None:
                    out[current] = number
    if outermost and chains:
        # Every chain ends in the same few frames of the kernel's generated wrapper (lines Warp's codegen gives its
        # epilogue): drop the lines nearly every chain holds, then take the last line left in the kernel.
        tally = collections.Counter(number for chain in chains.values() for number in set(chain))
        wrapper = {number for number, count in tally.items() if count >= 0.9 * len(chains)}
        for address, chain in chains.items():
            inner = [number for number in chain if number not in wrapper and within[0] <= number < within[1]]
            if inner:
                out[address] = inner[-1]
    return out


PHASES = (
    # (phase, first line's text in microbuffer_pass_kernel): each phase runs to the next one's first line.
    ("setup (buffer frame, early returns)", "def microbuffer_pass_kernel("),
    ("walk (node tests, descend or skip)", "while node < node_count and full <"),
    ("near field: exact triangles", "if near:"),
    ("far footprints", "elif node != me and r2 > 0.0:"),
    ("walk (node tests, descend or skip)", "node = skip\n        visible = float(0.0)"),
    ("resolve (fold layers, exact/far cells, sum)", "visible = float(0.0)"),
    ("after the kernel", None),  # the factory's return of the kernel, or the next top-level statement
)
"""Phases of the microbuffer kernel, by the source lines that start them (found by text, so edits keep them)."""


FUNCTION_PHASES = {
    "node_projected_area": "far footprints",
    "arc_bounds": "near field: exact triangles",
    "closed_winding": "fold pass (self-burial walk)",
    "self_burial_kernel": "fold pass (self-burial walk)",
}
"""Phases of the functions the compiler keeps out of line (called from the kernel, not inlined)."""


def phase_ranges(text: str) -> list[tuple[int, str]]:
    """``(first line, phase)`` of each :data:`PHASES` entry found in ``text``, in line order."""
    kernel = text.index("def microbuffer_pass_kernel(")
    out = []
    for name, marker in PHASES:
        if marker is None:
            end = re.compile(r"\n(@|def |class |[A-Z_]+ = |    return wp\.Kernel\()").search(
                text, text.index("\n", kernel)
            )
            at = end.start() + 1 if end else len(text)
        else:
            at = text.find(marker, kernel) if name != "setup (buffer frame, early returns)" else kernel
        if at < 0:
            continue
        out.append((text.count("\n", 0, at) + 1, name))
    return sorted(out)


def phases(samples: collections.Counter, obj: str) -> list[tuple[str, float]]:
    """Share of the JIT samples per microbuffer phase (by each sample's outermost line in the kernel), per other
    kernel function of the module (by compiled function), and in other modules' kernels."""
    instructions, functions = _instructions(obj)
    base = _load_offset(samples, instructions)
    total = sum(samples.values())
    inside = {address - base: count for address, count in samples.items() if (address - base) in instructions}
    starts = [start for start, _ in functions]
    ranges = phase_ranges((REPO / "kernels" / "microbuffer.py").read_text())
    firsts = [first for first, _ in ranges]
    lines = _source_lines(obj, sorted(inside), "microbuffer", outermost=True, within=(firsts[0], firsts[-1]))
    shares = collections.Counter()
    for offset, count in inside.items():
        function = functions[bisect.bisect_right(starts, offset) - 1][1]
        line = lines.get(offset)
        if "microbuffer_pass_kernel" in function and line is not None and line >= firsts[0]:
            name = ranges[bisect.bisect_right(firsts, line) - 1][1]
            shares[name if name != "after the kernel" else "microbuffer: other lines"] += count
        elif "microbuffer_pass_kernel" in function:
            shares["microbuffer: other lines"] += count
        else:
            plain = re.sub(r"^_ZL\d+|_\d+N2wp.*$|_[0-9a-f]{6,}.*$", "", function)
            shares[FUNCTION_PHASES.get(plain, plain)] += count
    shares["other JIT code (other kernel modules)"] += total - sum(inside.values())
    return [(name, count / total) for name, count in shares.most_common()]


def report(samples: collections.Counter, obj: str, top: int, name: str) -> None:
    source_path = REPO / "kernels" / f"{name}.py"
    instructions, functions = _instructions(obj)
    base = _load_offset(samples, instructions)
    total = sum(samples.values())
    inside = {address - base: count for address, count in samples.items() if (address - base) in instructions}
    lines = _source_lines(obj, sorted(inside), name)
    starts = [start for start, _ in functions]
    by_function = collections.Counter()
    by_line = collections.Counter()
    # Which compiled function each line's samples fell in (a @wp.func may be inlined into several, or not at all).
    line_function = collections.defaultdict(collections.Counter)
    for offset, count in inside.items():
        function = functions[bisect.bisect_right(starts, offset) - 1][1]
        by_function[function] += count
        by_line[lines.get(offset)] += count
        line_function[lines.get(offset)][function] += count
    source = source_path.read_text().splitlines()
    mapped = sum(inside.values())
    print(f"{total} JIT samples, {mapped} ({mapped / total:.0%}) in warp_ao.kernels.{name}\n")
    print("share  function")
    for k, (name, count) in enumerate(by_function.most_common(8)):
        print(f"{count / total:5.1%}  f{k}  {name}")
    names = {name: f"f{k}" for k, (name, _) in enumerate(by_function.most_common())}
    print(f"\nshare  line  fn  ({source_path.relative_to(REPO)}; fn: the function most of the line's samples fell in)")
    for line, count in by_line.most_common(top):
        text = source[line - 1].strip() if line and 0 < line <= len(source) else "(no source line)"
        function = names[line_function[line].most_common(1)[0][0]]
        print(f"{count / total:5.1%}  {line or '-':>4}  {function:>3}  {text[:100]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--input", type=Path, help="USD file to profile (default: the generated demo)")
    parser.add_argument("--stage", choices=("occlusion", "update"), default="occlusion", help="what to loop over")
    parser.add_argument(
        "--kernels", default="microbuffer", help="module of kernels/ whose lines to map (microbuffer, burial, ...)"
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="how long to loop under perf")
    parser.add_argument("--top", type=int, default=25, help="source lines to list")
    parser.add_argument(
        "--phases", action="store_true", help="also the share of each microbuffer kernel phase (--kernels microbuffer)"
    )
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        run_child(args)
        return 0
    if args.input is not None and not args.input.is_file():
        print(f"error: input file not found: {args.input}", file=sys.stderr)
        return 1
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        print(f"error: {', '.join(missing)} not found (Linux perf and binutils are needed)", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        source = args.input
        if source is None:
            from warp_ao.scenes.demo import write_demo

            source = write_demo(folder / "demo.usdc")
        data = folder / "perf.data"
        command = [sys.executable, __file__, "--child", "--input", str(source), "--stage", args.stage]
        command += ["--kernels", args.kernels]
        # A first run without perf compiles the line-table build into Warp's cache, so that compiling does not
        # crowd the samples (and the hottest addresses, which locate the module, are the kernels').
        child = subprocess.run([*command, "--seconds", "0"], capture_output=True, text=True)
        if child.returncode == 0:
            command += ["--seconds", str(args.seconds)]
            child = subprocess.run(["perf", "record", "-q", "-o", str(data), *command], capture_output=True, text=True)
        if child.returncode != 0:
            last = (child.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"error: the profiled run failed: {last}", file=sys.stderr)
            return 1
        result = json.loads(child.stdout.strip().splitlines()[-1])
        if not result["object"]:
            print(f"error: no object file of warp_ao.kernels.{args.kernels} in Warp's kernel cache", file=sys.stderr)
            return 1
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip,dso"], capture_output=True, text=True)
        # JIT code only (perf names its map /tmp/perf-<pid>.map): the loop's setup (reading the stage, grouping)
        # runs in Python and would otherwise crowd the hottest addresses that locate the module.
        every = [line.split() for line in script.stdout.splitlines() if line.strip()]
        jit = [p for p in every if len(p) > 1 and ("perf-" in p[1] or "JIT" in p[1])]
        samples = collections.Counter(int(p[0], 16) for p in jit)
        print(f"{len(every)} samples in all, {len(jit)} in JIT-compiled kernels")
        print(f"{args.stage} of {source}: {result['runs']} runs, {result['receivers']} receivers, one thread")
        report(samples, result["object"], args.top, args.kernels)
        if args.phases and args.kernels == "microbuffer":
            print("\nshare  phase (microbuffer_pass_kernel by the kernel line a sample's inlined calls hang from)")
            for name, share in phases(samples, result["object"]):
                print(f"{share:5.1%}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

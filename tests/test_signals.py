"""Stop signals sent to a real ``warp-ao bake`` process: SIGTERM and SIGHUP end it the way Ctrl-C does.

No temporary file is left, a chunked bake keeps its finished chunks for ``--resume``, stderr has one line from
warp-ao, the exit status is 128 plus the signal's number, and no process the bake started outlives it.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from warp_ao.cli import main
from warp_ao.scenes.demo import write_demo

from .test_distribute import assert_identical, assert_one_clean_layer

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads processes from /proc")

TIMEOUT = 240.0
"""Seconds any step may take on a loaded machine before the test gives up."""


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """The demo at 24 frames, ~800 vertices: long enough to be stopped part-way."""
    return write_demo(tmp_path_factory.mktemp("demo") / "demo.usda", frames=24, detail=0.4)


def descendants(pid: int) -> set[int]:
    """Every living process below ``pid`` (its children, theirs, ...), from /proc."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        children = [p for p, pp in parents.items() if pp == parent and p not in found]
        found.update(children)
        todo.extend(children)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_for(condition, what: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + TIMEOUT
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"the bake ended before {what}: {process.returncode}\n{process.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def start_bake(args: list[str], cwd: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "warp_ao.cli", "bake", *args, "--quiet"]
    return subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def warp_ao_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warp-ao:")]


def test_sigterm_keeps_chunks_ends_workers_and_resumes(demo, tmp_path):
    """SIGTERM during a bake in two worker processes, once a chunk is finished: exit 143, no output and no
    temporary file, the finished chunks kept and named in one line, the worker processes and multiprocessing's
    resource tracker ended with it; ``--resume`` then finishes with the values of an uninterrupted bake."""
    out = tmp_path / "ao.usdc"
    chunks = tmp_path / ".ao.usdc.chunks"
    args = [str(demo), "-o", str(out), "--parallel", "frames", "--workers", "2", "--chunk-size", "1"]
    bake = start_bake(args, tmp_path)
    try:
        wait_for(lambda: len(descendants(bake.pid)) >= 2, "the worker process and resource tracker", bake)
        wait_for(lambda: any(chunks.glob("chunk_*.json")), "a finished chunk", bake)
        started = descendants(bake.pid)
        bake.send_signal(signal.SIGTERM)
        _, stderr = bake.communicate(timeout=TIMEOUT)
    finally:
        if bake.poll() is None:
            bake.kill()
    assert bake.returncode == 143, stderr[-2000:]
    assert "Traceback" not in stderr, stderr[-2000:]
    lines = warp_ao_lines(stderr)
    kept = len(list(chunks.glob("chunk_*.json")))
    assert lines == [
        f"warp-ao: stopped by SIGTERM; no output written; {kept} of 24 frames are kept in {chunks}: run the same "
        "command with --resume to go on"
    ], stderr[-2000:]
    assert not out.exists()
    assert not [p.name for p in tmp_path.rglob("*tmp*")], "no temporary file left"
    deadline = time.monotonic() + 30
    while any(alive(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in started if alive(p)], "no worker or resource tracker outlives the bake"

    reference = tmp_path / "reference.usdc"
    assert main(["bake", str(demo), "-o", str(reference), "--workers", "1", "--quiet"]) == 0
    assert main(["bake", *args, "--resume", "--quiet"]) == 0
    assert_identical(out, reference)
    assert_one_clean_layer(out, demo)


def test_sighup_ends_a_serial_bake_without_a_partial_file(demo, tmp_path):
    """SIGHUP (the terminal closed) while a one-process bake has saved frames to its temporary layer: exit 129,
    no output and no temporary file, one line."""
    out = tmp_path / "ao.usdc"
    bake = start_bake([str(demo), "-o", str(out), "--workers", "1", "--chunk-size", "1"], tmp_path)
    try:
        # Saved every frame (--chunk-size 1): the temporary layer is on disk, part-written.
        wait_for(lambda: any(p.stat().st_size > 0 for p in tmp_path.glob(".ao.tmp-*")), "a saved frame", bake)
        bake.send_signal(signal.SIGHUP)
        _, stderr = bake.communicate(timeout=TIMEOUT)
    finally:
        if bake.poll() is None:
            bake.kill()
    assert bake.returncode == 129, stderr[-2000:]
    assert "Traceback" not in stderr, stderr[-2000:]
    assert warp_ao_lines(stderr) == ["warp-ao: stopped by SIGHUP; no output written"], stderr[-2000:]
    assert not out.exists()
    assert not [p.name for p in tmp_path.iterdir()], "nothing left in the output folder"


def test_workers_end_with_a_killed_bake(demo, tmp_path):
    """A bake killed outright (SIGKILL: no clean-up runs) still takes its worker processes with it."""
    out = tmp_path / "ao.usdc"
    args = [str(demo), "-o", str(out), "--parallel", "frames", "--workers", "2", "--chunk-size", "1"]
    bake = start_bake(args, tmp_path)
    try:
        wait_for(lambda: any(tmp_path.glob(".ao.usdc.chunks/chunk_*.json")), "a finished chunk", bake)
        started = descendants(bake.pid)
        assert started, "the bake has a worker process"
        bake.send_signal(signal.SIGKILL)
        bake.communicate(timeout=TIMEOUT)
    finally:
        if bake.poll() is None:
            bake.kill()
    deadline = time.monotonic() + 30
    while any(alive(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in started if alive(p)], "no worker or resource tracker outlives the killed bake"
    assert os.path.exists(tmp_path / ".ao.usdc.chunks")

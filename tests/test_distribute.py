"""Scaling out: worker processes, Dask, farm chunks and stitch, killed workers, resume; all bitwise equal to serial.

Every address stays on loopback; every cluster is closed by the test that starts it.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf

import warp_ao
from warp_ao.bake import choose_parallel, default_chunk_size
from warp_ao.cli import main
from warp_ao.scenes.demo import write_demo
from warp_ao.usd.reader import read_baked_primvar

PRIMVARS = ("ao", "bentNormal", "displayColor")
FRAMES = 8


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """A small demo: ~800 vertices, 8 frames."""
    return write_demo(tmp_path_factory.mktemp("demo") / "demo.usda", frames=FRAMES, detail=0.4)


@pytest.fixture(scope="module")
def serial(demo, tmp_path_factory) -> Path:
    """The reference: one process, one thread, no chunks."""
    out = tmp_path_factory.mktemp("serial") / "serial.usdc"
    summary = warp_ao.bake(demo, out, workers=1)
    assert summary.parallel == "threads" and summary.frame_count == FRAMES
    return out


def assert_identical(got: Path, expected: Path) -> None:
    """Same meshes, same time samples and bitwise-equal values of every baked primvar."""
    for name in PRIMVARS:
        a, b = read_baked_primvar(got, name), read_baked_primvar(expected, name)
        assert a.keys() == b.keys(), f"{name}: meshes differ"
        for mesh in b:
            assert sorted(a[mesh]) == sorted(b[mesh]), f"{name} {mesh}: time samples differ"
            for t in b[mesh]:
                np.testing.assert_array_equal(a[mesh][t], b[mesh][t], err_msg=f"{name} {mesh} at {t}")


def assert_one_clean_layer(out: Path, demo: Path) -> None:
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert [str((out.parent / p).resolve()) for p in layer.subLayerPaths] == [str(demo.resolve())]
    assert all(spec.specifier == Sdf.SpecifierOver for spec in layer.rootPrims)
    leftovers = [p.name for p in out.parent.iterdir() if "tmp" in p.name or p.name.endswith(".chunks")]
    assert not leftovers, f"temporary files or chunk folders left: {leftovers}"


@pytest.mark.parametrize(
    ("parallel", "workers", "frames", "static", "device", "elements", "expected"),
    [
        ("auto", 2, 240, False, "cpu", 5133, "frames"),  # the demo, 240 frames
        ("auto", 2, 48, False, "cpu", 5133, "threads"),  # 48 frames: too little work to pay for starting processes
        ("auto", 2, 3, False, "cpu", 10**6, "threads"),  # fewer than 2 frames per worker
        ("auto", 2, 240, True, "cpu", 5133, "threads"),  # nothing moves
        ("auto", 1, 240, False, "cpu", 5133, "threads"),
        ("auto", 2, 240, False, "cuda:0", 5133, "threads"),
        ("frames", 2, 3, False, "cpu", 800, "frames"),
        ("threads", 2, 48, False, "cpu", 5133, "threads"),
    ],
)
def test_auto_parallel_choice(parallel, workers, frames, static, device, elements, expected):
    got = choose_parallel(
        parallel, workers=workers, frame_count=frames, static=static, device=device, elements=elements
    )
    assert got == expected


@pytest.mark.parametrize(("frames", "workers", "expected"), [(48, 2, 3), (1000, 2, 16), (5, 2, 1), (48, 1, 6)])
def test_default_chunk_size(frames, workers, expected):
    assert default_chunk_size(frames, workers) == expected


@pytest.mark.parametrize("parallel", ["frames", "threads"])
def test_workers_give_serial_values(demo, serial, tmp_path, parallel):
    """Frame chunks in two processes, and launches on two threads, both equal the one-thread bake bit for bit."""
    out = tmp_path / f"{parallel}.usdc"
    summary = warp_ao.bake(demo, out, workers=2, parallel=parallel, chunk_size=2)
    assert summary.parallel == parallel
    assert_identical(out, serial)
    assert_one_clean_layer(out, demo)
    if parallel == "frames":
        assert summary.workers, "a worker process baked chunks"
        for report in summary.workers:
            assert report["compiled_modules"] == [], "workers load kernels from the cache, they do not compile"


def test_sharded_launches_give_serial_values(demo, tmp_path):
    """Fewer than two frames per worker: one baker shards each launch across the threads, bit for bit serial."""
    one, two = tmp_path / "one.usdc", tmp_path / "two.usdc"
    warp_ao.bake(demo, one, workers=1, frames="1:3")
    warp_ao.bake(demo, two, workers=2, parallel="threads", frames="1:3")
    assert_identical(two, one)


def test_usda_output_and_progress(demo, serial, tmp_path):
    out = tmp_path / "frames.usda"
    seen = []
    warp_ao.bake(demo, out, workers=2, parallel="frames", chunk_size=3, progress=lambda d, n: seen.append((d, n)))
    assert_identical(out, serial)
    assert seen[-1] == (FRAMES, FRAMES) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    assert out.read_text().startswith("#usda")


def test_killed_worker_process_is_replaced(demo, serial, tmp_path):
    """SIGKILL a worker process mid-bake: its chunk runs again on a fresh pool; nothing lost or duplicated."""
    import multiprocessing

    killed = []

    def kill_one(done, total):
        if not killed:
            children = multiprocessing.active_children()
            assert children, "the pool has worker processes"
            for child in children:  # the pool's one worker (and any other child of this test process)
                os.kill(child.pid, signal.SIGKILL)
                killed.append(child.pid)

    out = tmp_path / "killed.usdc"
    summary = warp_ao.bake(demo, out, workers=2, parallel="frames", chunk_size=1, progress=kill_one)
    assert killed
    assert summary.worker_restarts >= 1, "the broken pool was replaced"
    assert_identical(out, serial)
    assert_one_clean_layer(out, demo)


def test_resume_skips_verified_chunks(demo, serial, tmp_path, capsys):
    out = tmp_path / "resumed.usdc"
    chunk_dir = tmp_path / ".resumed.usdc.chunks"

    def interrupt(done, total):
        if done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as stop:
        warp_ao.bake(demo, out, workers=1, chunk_size=2, resume=True, progress=interrupt)
    assert not out.exists(), "an interrupted bake leaves no output"
    assert stop.value.resumable == (chunk_dir, 4, FRAMES), "where the kept chunks are, for the command line"
    manifests = sorted(chunk_dir.glob("chunk_*.json"))
    assert len(manifests) == 2, "two complete chunks stay for --resume"
    for path in manifests:
        manifest = json.loads(path.read_text())
        assert len(manifest["sha256"]) == 64 and manifest["frames"]

    # Other settings: refused, nothing written, the chunks kept.
    status = main(["bake", str(demo), "-o", str(out), "--resume", "--passes", "1", "--workers", "1", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status == 1 and err.startswith("warp-ao: error:") and "\n" not in err and "settings" in err, err
    assert not out.exists() and len(list(chunk_dir.glob("chunk_*.json"))) == 2

    # A corrupt chunk is baked again; the good one is reused.
    corrupt = chunk_dir / json.loads(manifests[1].read_text())["layer"]
    corrupt.write_bytes(corrupt.read_bytes()[:100])
    summary = warp_ao.bake(demo, out, workers=2, chunk_size=2, resume=True)
    assert summary.resumed_frames == 2
    assert_identical(out, serial)
    assert_one_clean_layer(out, demo)


def test_interrupted_cli_bake_says_how_to_resume(demo, serial, tmp_path, capsys, monkeypatch):
    """Ctrl-C in a chunked bake: exit status 130, no output, and one line that says which frames are kept and how
    to go on; the rerun with --resume takes them and gives the serial values."""
    module = sys.modules["warp_ao.bake"]
    real = module.bake

    def interrupt(done, total):
        if done >= 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(module, "bake", lambda *args, **kwargs: real(*args, **{**kwargs, "progress": interrupt}))
    out = tmp_path / "ao.usdc"
    command = ["bake", str(demo), "-o", str(out), "--parallel", "frames", "--workers", "2", "--chunk-size", "2"]
    command.append("--quiet")
    assert main(command) == 130
    err = capsys.readouterr().err.strip()
    assert err == (
        f"warp-ao: interrupted; no output written; 4 of {FRAMES} frames are kept in {tmp_path / '.ao.usdc.chunks'}: "
        "run the same command with --resume to go on"
    ), err
    assert not out.exists()
    monkeypatch.setattr(module, "bake", real)
    assert main([*command[:-1], "--resume"]) == 0
    assert capsys.readouterr().out.strip().endswith(f"; 4 of the {FRAMES} frames from an earlier run's chunks")
    assert_identical(out, serial)
    assert_one_clean_layer(out, demo)


def test_farm_chunks_and_stitch(demo, serial, tmp_path, capsys):
    """Independent farm jobs write chunks of their frames; stitch checks and combines them."""
    chunk_dir = tmp_path / "chunks"
    for spec in ("1:3", "4:8"):
        assert main(["bake", str(demo), "--frames", spec, "--chunk-output", str(chunk_dir), "--quiet"]) == 0
    assert not list(chunk_dir.glob(".*tmp*")), "chunk files are renamed into place"
    layers = sorted(p.name for p in chunk_dir.glob("chunk_*.usdc"))
    assert layers and all((chunk_dir / name).with_suffix(".json").exists() for name in layers)
    # Missing frames: one line, no output.
    partial = tmp_path / "partial"
    partial.mkdir()
    for path in chunk_dir.glob("chunk_0001_*"):
        (partial / path.name).write_bytes(path.read_bytes())
    bad_out = tmp_path / "partial.usdc"
    assert main(["stitch", str(partial), "-o", str(bad_out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("warp-ao: error:") and "missing frames" in err and "\n" not in err, err
    assert not bad_out.exists()
    out = tmp_path / "stitched.usdc"
    assert main(["stitch", str(chunk_dir), "-o", str(out)]) == 0
    assert "stitched" in capsys.readouterr().out
    assert_identical(out, serial)
    assert_one_clean_layer(out, demo)


def test_bad_scheduler_is_one_line(demo, tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    import warp_ao.distribute

    monkeypatch.setattr(warp_ao.distribute, "DASK_CONNECT_TIMEOUT", "2s")
    out = tmp_path / "never.usdc"
    status = main(["bake", str(demo), "-o", str(out), "--scheduler", "tcp://127.0.0.1:9", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert status == 1 and err.startswith("warp-ao: error:") and "scheduler" in err and "\n" not in err, err
    assert not out.exists() and not [p for p in tmp_path.iterdir()], "nothing written"


@pytest.mark.slow
def test_dask_cluster_equals_serial_even_when_a_worker_dies(demo, serial, tmp_path):
    """Chunks as tasks on a loopback LocalCluster; then again while one worker process is killed mid-bake."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        with distributed.Client(cluster, set_as_default=False) as client:
            pids = list(client.run(os.getpid).values())
        out = tmp_path / "dask.usdc"
        summary = warp_ao.bake(demo, out, scheduler=cluster.scheduler_address, chunk_size=2)
        assert summary.parallel == "dask"
        assert_identical(out, serial)
        assert_one_clean_layer(out, demo)

        killed = []

        def kill_one(done, total):
            if not killed:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])

        out = tmp_path / "dask_killed.usdc"
        warp_ao.bake(demo, out, scheduler=cluster.scheduler_address, chunk_size=1, progress=kill_one)
        assert killed
        assert_identical(out, serial)
        assert_one_clean_layer(out, demo)


@pytest.mark.slow
def test_cli_local_cluster(demo, serial, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "local.usdc"
    assert main(["bake", str(demo), "-o", str(out), "--scheduler", "local", "--workers", "2", "--quiet"]) == 0
    assert_identical(out, serial)


UNGUARDED_SCRIPT = """
import warp_ao
warp_ao.bake({demo!r}, {out!r}, parallel="frames", workers=2, {extra})
print("baked")
"""


@pytest.mark.parametrize(
    "extra, alternative",
    [("", 'parallel="threads"'), ("scheduler='local'", "scheduler=None (a local bake)")],
    ids=["processes", "dask-local-cluster"],
)
def test_unguarded_script_is_one_clear_error(demo, tmp_path, extra, alternative):
    """A script that calls bake() outside ``if __name__ == "__main__":`` runs again in every spawned worker. The
    workers stop at that call, and the script gets one InputError that says how to fix it, instead of workers
    that die over and over; no output is left behind."""
    if extra:
        pytest.importorskip("distributed")
    out = tmp_path / "ao.usdc"
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED_SCRIPT.format(demo=str(demo), out=str(out), extra=extra))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 1, run.stderr[-2000:]
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("warp_ao.scene.InputError: worker processes ran the script that calls warp_ao.bake again")
    assert last.endswith(f'put the call under if __name__ == "__main__":, or pass {alternative}'), last
    assert "baked" not in run.stdout
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name not in ("unguarded.py",)]
    assert "An attempt has been made to start a new process" not in run.stderr
    assert "Exception in thread" not in run.stderr, "no stray traceback of the broken pool"


BESIDE_SCRIPT = """
import multiprocessing, threading, time
import warp_ao

def child_bake(i):
    return warp_ao.bake({demo!r}, f"child{{i}}.usdc", workers=1).frame_count

if __name__ == "__main__":
    done = {{}}
    main = threading.Thread(
        target=lambda: done.update(s=warp_ao.bake({demo!r}, "main.usdc", parallel="frames", workers=2))
    )
    main.start()
    time.sleep(0.5)  # the bake's worker pool is up, its marker in the environment
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        print("children", pool.map(child_bake, [0, 1]))
    main.join()
    print("main", done["s"].frame_count)
"""


def test_bakes_in_processes_spawned_beside_a_pool_run(demo, serial, tmp_path):
    """A guarded script may bake in processes of its own while a bake's worker pool runs: those processes inherit
    the pool's marker but bake as tasks, not while they start, and are left alone."""
    script = tmp_path / "beside.py"
    script.write_text(BESIDE_SCRIPT.format(demo=str(demo)))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split("\n")[-3:] == [f"children [{FRAMES}, {FRAMES}]", f"main {FRAMES}", ""], run.stdout
    for name in ("child0.usdc", "child1.usdc", "main.usdc"):
        assert_identical(tmp_path / name, serial)


@pytest.fixture(scope="module")
def held_demo(tmp_path_factory) -> Path:
    """The demo at 16 frames: its contacts hold still on frames 7 and 13 (each pose equals the one before it)."""
    return write_demo(tmp_path_factory.mktemp("held") / "held.usda", frames=16, detail=0.4)


HELD_SPEC = "-1:18"
"""Frames -1 and 0 lie before the stage's range (they hold frame 1's pose), 17 and 18 after it (frame 16's)."""

HELD = {0.0: -1.0, 1.0: -1.0, 7.0: 6.0, 13.0: 12.0, 17.0: 16.0, 18.0: 16.0}
"""Held frame -> the frame whose values it takes (the first of its run)."""


@pytest.mark.parametrize(
    ("a", "b", "same"),
    [
        (np.array([0.0, 1.0]), np.array([0.0, 1.0]), True),
        (np.array([0.0, 1.0]), np.array([-0.0, 1.0]), False),  # the sign bit differs
        (np.array([np.nan]), np.array([np.nan]), True),  # the same NaN
        (np.array([1.0]), np.array([1.0], dtype=np.float32), False),
        (np.zeros((2, 3)), np.zeros(6), False),
        ([np.eye(4), None], [np.eye(4), None], True),
        ([np.eye(4)], [np.eye(4), np.eye(4)], False),
        (1.5, 1.5, True),
        (0.0, -0.0, False),
        (True, False, False),
    ],
)
def test_same_pose_is_bit_for_bit(a, b, same):
    from warp_ao.frames import same_pose
    from warp_ao.lights import Light
    from warp_ao.scene import FramePose

    assert same_pose(a, b) is same
    light = Light(kind="point", path="/L", color=np.ones(3))
    moved = Light(kind="point", path="/L", color=np.ones(3), position=np.array([0.0, 0.0, 1e-12]))
    assert same_pose(FramePose(points=[a], lights=[light]), FramePose(points=[b], lights=[light])) is same
    assert not same_pose(FramePose(lights=[light]), FramePose(lights=[moved])), "a light that moved"
    assert not same_pose(FramePose(hidden=[True]), FramePose(hidden=[False])), "visibility"


def _attribute_paths(layer) -> list:
    found = []
    layer.Traverse("/", lambda p: found.append(p) if p.IsPropertyPath() else None)
    return found


def test_held_frames_take_the_values_of_the_frame_before(held_demo, tmp_path, monkeypatch):
    """Frames whose pose equals the frame's before them (still contacts, frames outside the stage's range) are not
    baked again: they are written as samples of their own with the values that frame got, which are the values a
    baker computes for them from scratch. Serial and frame-chunked bakes write the same."""
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    baked = []
    real_frame = FrameBaker.frame

    def counting_frame(self, pose):
        baked.append(pose)
        return real_frame(self, pose)

    monkeypatch.setattr(FrameBaker, "frame", counting_frame)
    out = tmp_path / "held.usdc"
    summary = warp_ao.bake(held_demo, out, frames=HELD_SPEC, workers=1)
    assert summary.frame_count == 20 and summary.held_frames == len(HELD)
    assert len(baked) == 20 - len(HELD), "held frames are not baked again"
    assert "6 held frames took the values of the frame before them" in summary.line()
    monkeypatch.setattr(FrameBaker, "frame", real_frame)

    times = [float(t) for t in range(-1, 19)]
    for name in PRIMVARS:
        values = read_baked_primvar(out, name)
        for mesh, samples in values.items():
            assert sorted(samples) == times, f"{name} {mesh}: every frame is a sample of its own"
            for t, source in HELD.items():
                np.testing.assert_array_equal(samples[t], samples[source], err_msg=f"{name} {mesh} at {t}")

    layer = Sdf.Layer.FindOrOpen(str(out))
    hints = [path for path in _attribute_paths(layer) if path.name == "extentsHint"]
    assert hints, "the demo's SkelRoot gets an extentsHint"
    for path in hints:
        assert sorted(layer.ListTimeSamplesForPath(path)) == times
        for t, source in HELD.items():
            held, first = layer.QueryTimeSample(path, t), layer.QueryTimeSample(path, source)
            np.testing.assert_array_equal(np.asarray(held), np.asarray(first), err_msg=f"extentsHint at {t}")

    # From scratch, a held frame's pose gives the values it was written with.
    reader = StageReader(held_demo)
    baker = FrameBaker(reader.scene, workers=1, grouping_pose=reader.grouping_pose())
    try:
        ao = read_baked_primvar(out, "ao")
        bent = read_baked_primvar(out, "bentNormal")
        for t in (0.0, 7.0, 18.0):
            for mesh, fresh in baker.primvars(reader.pose(t)).items():
                np.testing.assert_array_equal(ao[mesh][t], fresh["primvars:ao"], err_msg=f"ao {mesh} at {t}")
                np.testing.assert_array_equal(bent[mesh][t], fresh["primvars:bentNormal"], err_msg=f"{mesh} {t}")
    finally:
        baker.close()

    chunked = tmp_path / "held_chunked.usdc"
    summary = warp_ao.bake(held_demo, chunked, frames=HELD_SPEC, workers=2, parallel="frames", chunk_size=3)
    assert summary.parallel == "frames" and summary.held_frames == len(HELD)
    assert_identical(chunked, out)
    assert_one_clean_layer(chunked, held_demo)


def test_two_chunked_bakes_in_one_process_keep_their_bakers(demo, serial, tmp_path, monkeypatch):
    """A chunked bake run from another's progress callback (two chunked bakes in one process, with different
    settings) closes only its own bakers: the outer bake never bakes with a baker the inner one closed."""
    import weakref

    from warp_ao.frames import FrameBaker

    closed = weakref.WeakSet()
    real_close, real_frame = FrameBaker.close, FrameBaker.frame

    def close(self):
        closed.add(self)
        real_close(self)

    def frame(self, pose):
        assert self not in closed, "baked with a baker that was closed"
        return real_frame(self, pose)

    monkeypatch.setattr(FrameBaker, "close", close)
    monkeypatch.setattr(FrameBaker, "frame", frame)
    inner = tmp_path / "inner.usdc"

    def run_inner(done, total):
        if done == 2:
            warp_ao.bake(demo, inner, frames="1:2", workers=1, resolution=4, chunk_output=tmp_path / "inner")

    outer = tmp_path / "outer.usdc"
    warp_ao.bake(demo, outer, workers=1, chunk_size=2, chunk_output=tmp_path / "outer", progress=run_inner)
    assert inner.exists()
    assert_identical(outer, serial)


def test_worker_states_of_two_bakes_stay_open_while_in_use(demo, monkeypatch):
    """A worker process serving two bakes (a Dask worker with two threads) keeps each task's baker open while the
    task runs; a task of another bake closes only the idle ones."""
    from warp_ao.distribute import _KeptStates
    from warp_ao.frames import BakeJob, FrameBaker
    from warp_ao.occlusion import DiskSettings

    closed = []
    monkeypatch.setattr(FrameBaker, "close", lambda self: closed.append(self))

    def job(resolution):
        return BakeJob(
            input_path=str(demo), meshes=None, method="disk", settings=DiskSettings(resolution=resolution),
            samples=1, seed=0, bent_normals=False, display_color="none", device="cpu", threads=1,
        )  # fmt: skip

    kept = _KeptStates()
    with kept.use(job(4)) as first:
        with kept.use(job(6)) as second:
            pass
        assert closed == [], "a task of another bake leaves the running task's baker open"
        with kept.use(job(4)) as other:
            assert other is not first, "a baker bakes one task at a time: a second task of the job builds its own"
        assert closed == [second.baker], "the idle baker of the other bake is closed"
    with kept.use(job(4)) as again:
        assert again in (first, other), "an idle state of the job is reused"
    with kept.use(job(6)):
        assert sorted(map(id, closed)) == sorted(map(id, (second.baker, first.baker, other.baker)))


@pytest.mark.parametrize("parallel", ["threads", "frames"])
def test_a_long_hold_is_stored_once(held_demo, tmp_path, parallel):
    """Held samples share the value of the frame they hold, so a hold of 144 frames after the 16 of the stage adds
    little more than a sample index per frame and primvar to the file (saved every 16 frames it would hold a copy
    per save: 5.8x the bytes)."""
    short, long = tmp_path / "short.usdc", tmp_path / "long.usdc"
    warp_ao.bake(held_demo, short, frames="1:16", workers=2, parallel="threads", chunk_size=4)
    summary = warp_ao.bake(held_demo, long, frames="1:160", workers=2, parallel=parallel, chunk_size=4)
    assert summary.held_frames == 2 + 144
    assert long.stat().st_size < 1.5 * short.stat().st_size, (long.stat().st_size, short.stat().st_size)
    values = read_baked_primvar(long, "ao")
    for mesh, samples in values.items():
        assert len(samples) == 160
        np.testing.assert_array_equal(samples[160.0], samples[16.0], err_msg=mesh)

"""Scaling a bake out: frame chunks in local worker processes or as Dask tasks, resumable, written as they finish.

A bake is split into chunks: contiguous runs of frames. Each chunk is baked by one task, which writes its own small
layer and manifest (:mod:`warp_ao.usd.chunks`) and returns the manifest; this process verifies each finished chunk
and merges it into the output layer, which is saved after every chunk, so memory stays bounded by a chunk.

* Local processes (:func:`run_chunked` without a scheduler): ``workers - 1`` spawned processes (Warp is not safe
  to fork) plus this one. Each worker gets the scene once and builds its :class:`warp_ao.bake.FrameBaker` (one
  thread); then it gets a chunk's poses, read here, and returns the chunk's arrays, from which this process writes
  the chunk layer. Workers never import USD, which keeps their start short (Python, Warp, the baker: ~0.5 s).
  This process loads (compiles, if the cache is cold) every kernel before any worker starts, so workers load them
  from Warp's kernel cache instead of compiling again, and it bakes chunks itself between topping the workers up.
  When a worker dies the pool breaks (``BrokenProcessPool``): the chunks that had not come back run again on a
  fresh pool.
* Dask (``scheduler``): the chunks are tasks on a ``distributed`` cluster (an address, or a LocalCluster); Dask runs
  a task whose worker died again elsewhere. The input and the chunk folder must be on storage every worker sees.
* Farm jobs: ``warp-ao bake IN --frames A:B --chunk-output DIR`` writes the chunks only; ``warp-ao stitch DIR -o OUT``
  combines them (:func:`warp_ao.usd.chunks.stitch`).

A chunk is merged exactly once (by name), and a retried chunk overwrites its files atomically, so nothing is lost
or duplicated. ``resume`` reuses the verified chunks of an earlier run with the same settings and input.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

from warp_ao.occlusion import DiskSettings
from warp_ao.scene import InputError

MAX_POOL_RESTARTS = 3
"""A local bake gives up after its worker pool broke this many times (a worker killed, or out of memory)."""

DASK_RETRIES = 3
"""Times Dask runs a chunk again after it raised; a chunk whose worker died is rescheduled by Dask itself."""

DASK_CONNECT_TIMEOUT = "10s"

QUEUED_PER_WORKER = 2
"""Frames in flight per local worker process: one running and one waiting, so it never waits for the next."""

SPAWN_MARKER_ENV = "WARP_AO_SPAWN_MARKER"
"""Set while this process has spawned workers: its pid and the file a worker touches when its start ran a bake (see
:func:`refuse_inside_worker`)."""


def refuse_inside_worker() -> None:
    """End a spawned worker process whose start is running a bake: it re-ran the script that called
    :func:`warp_ao.bake` (spawn imports the main module in every worker, and the call was not under
    ``if __name__ == "__main__":``). The worker leaves a marker for the main process, which then stops with
    :func:`unguarded_script_error` instead of starting workers that die the same way."""
    watched = os.environ.get(SPAWN_MARKER_ENV)
    if not watched:
        return
    pid, _, marker = watched.partition(":")
    # A spawned process runs the main script while it is "inheriting" (multiprocessing's own test before it refuses
    # to start processes from there); later, a task that bakes in a process spawned beside our pool is no such
    # start. The pid keeps a bake that the watching process itself runs (in another thread) from being taken for one.
    import multiprocessing

    starting = getattr(multiprocessing.current_process(), "_inheriting", False)
    if starting and pid != str(os.getpid()):
        Path(marker).touch()
        os._exit(3)  # during the worker's start: no traceback, the main process explains


def unguarded_script_error(alternative: str) -> InputError:
    """The one-line error for workers that re-ran the calling script; ``alternative``: the option that avoids them."""
    return InputError(
        "worker processes ran the script that calls warp_ao.bake again (every spawned worker imports the main "
        f'module): put the call under if __name__ == "__main__":, or pass {alternative}'
    )


class SpawnWatch:
    """While open, spawned workers (and theirs) inherit :data:`SPAWN_MARKER_ENV`, pointing at a fresh marker."""

    def __init__(self):
        import tempfile

        handle, name = tempfile.mkstemp(prefix="warp-ao-spawn-")
        os.close(handle)
        self.marker = Path(name)
        self.marker.unlink()  # a worker that re-runs the bake creates it
        self._previous = os.environ.get(SPAWN_MARKER_ENV)
        os.environ[SPAWN_MARKER_ENV] = f"{os.getpid()}:{self.marker}"

    @property
    def tripped(self) -> bool:
        """True once a worker's start ran a bake."""
        return self.marker.exists()

    def close(self) -> None:
        if self._previous is None:
            os.environ.pop(SPAWN_MARKER_ENV, None)
        else:
            os.environ[SPAWN_MARKER_ENV] = self._previous
        self.marker.unlink(missing_ok=True)


@dataclass(frozen=True)
class BakeJob:
    """Everything a worker needs to bake chunks of one bake (picklable, sent with every task).

    Attributes:
        input_path: Absolute path of the input stage (every worker must see it).
        meshes: Prim paths to bake, or None for all.
        deinstance: Also bake meshes inside native instances (see :func:`warp_ao.bake.bake`).
        method, settings, samples, seed, device, lighting, grouping_pose: As for :class:`warp_ao.bake.FrameBaker`.
        bent_normals, display_color: As for :func:`warp_ao.bake.bake`.
        threads: Threads per launch inside each worker.
        recorded: The recorded settings (without the frame range); their hash identifies the bake's chunks. Known
            only once the stage is read: a pool's warm-up job leaves it empty (the :attr:`key` ignores it).
        static: True for a fully static scene (one chunk of default values).
        input_stamp: The input's size and modification time (:func:`input_stamp`): a worker that kept a reader of
            an older version of the file reads it again.
    """

    input_path: str
    meshes: tuple[str, ...] | None
    method: str
    settings: DiskSettings
    samples: int
    seed: int
    bent_normals: bool
    display_color: str
    device: str
    threads: int
    deinstance: bool = False
    lighting: object = None
    grouping_pose: object = field(default=None, compare=False)
    repair: bool = True
    recorded: dict = field(default_factory=dict, compare=False)
    static: bool = False
    input_stamp: tuple[int, int] = (0, 0)

    @property
    def key(self) -> str:
        """Identifies the reader and baker a worker may reuse across chunks."""
        text = json.dumps(
            [self.input_path, self.input_stamp, self.meshes, self.deinstance, self.method, asdict(self.settings),
             self.samples, self.seed, self.device, self.threads, str(self.lighting)],
            sort_keys=True,
            default=str,
        )  # fmt: skip
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def input_stamp(path) -> tuple[int, int]:
    """Size in bytes and modification time in nanoseconds of the input file."""
    st = os.stat(path)
    return (st.st_size, st.st_mtime_ns)


class _WorkerState:
    """A worker's reader and baker, built once per process and job.

    Args:
        job: The bake.
        reader: A reader to reuse; default one of its own (a Dask worker, a farm job).
        baker: A baker to reuse.
        scene: Build only the baker, for this scene (a local pool worker: no USD in that process at all).
    """

    def __init__(self, job: BakeJob, reader=None, baker=None, scene=None):
        from warp_ao.bake import FrameBaker

        t0 = time.perf_counter()
        cache = _kernel_cache_entries()
        if reader is None and scene is None:
            from warp_ao.usd.reader import StageReader

            reader = StageReader(
                job.input_path, mesh_paths=list(job.meshes) if job.meshes else None, deinstance=job.deinstance
            )
        if baker is None:
            baker = FrameBaker(
                scene if scene is not None else reader.scene,
                method=job.method,
                settings=job.settings,
                samples=job.samples,
                seed=job.seed,
                lighting=job.lighting,
                grouping_pose=job.grouping_pose,
                workers=job.threads,
                device=job.device,
            )
        load_kernels(job.method, device=job.device, lighting=job.lighting is not None)
        self.reader = reader
        self.baker = baker
        # Kernel cache folders this process created: every kernel it compiled instead of loading from the cache.
        self.report = {
            "pid": os.getpid(),
            "setup_seconds": time.perf_counter() - t0,
            "since_start_seconds": _process_age(),
            "compiled_modules": sorted(_kernel_cache_entries() - cache),
            "usd_imported": "pxr" in sys.modules,
        }
        self.reported = False


def _process_age() -> float | None:
    """Seconds since this process started (Linux ``/proc``; None elsewhere), 10 ms resolution."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


_STATES: dict[str, _WorkerState] = {}
_STATE_LOCK = threading.Lock()


def _kernel_cache_entries() -> set[str]:
    import warp as wp

    wp.init()
    try:
        return set(os.listdir(wp.config.kernel_cache_dir))
    except (OSError, TypeError):
        return set()


def load_kernels(method: str, *, device: str = "cpu", lighting: bool = False) -> None:
    """Load (compile if needed) every Warp module a bake with ``method`` (and ``lighting``) launches, so that later
    processes find them in the kernel cache."""
    import warp as wp

    from warp_ao.kernels import elements, hierarchy, occlusion, skinning

    modules = [skinning, elements, hierarchy, occlusion]
    if method == "raytrace" or lighting:
        from warp_ao.kernels import raytrace

        modules.append(raytrace)
    if lighting:
        from warp_ao.kernels import lighting as lighting_kernels
        from warp_ao.kernels import pathtrace

        modules += [lighting_kernels, pathtrace]
    for module in modules:
        wp.load_module(module, device=device)


def _state(job: BakeJob, scene=None) -> _WorkerState:
    """This process's reader and baker for ``job``, built on first use (only the baker when ``scene`` is given)."""
    with _STATE_LOCK:
        state = _STATES.get(job.key)
        if state is not None:
            return state
        for old in _STATES.values():
            old.baker.close()
        _STATES.clear()
        state = _STATES[job.key] = _WorkerState(job, scene=scene)
        return state


def adopt_worker_state(job: BakeJob, reader, baker) -> None:
    """Let this process bake chunks of ``job`` with a reader and baker it already has."""
    with _STATE_LOCK:
        _STATES[job.key] = _WorkerState(job, reader=reader, baker=baker)
        _STATES[job.key].reported = True  # not a worker process: nothing to report


def release_worker_state() -> None:
    """Close the bakers this process keeps for chunks."""
    with _STATE_LOCK:
        for state in _STATES.values():
            state.baker.close()
        _STATES.clear()


def bake_chunk(job: BakeJob, frames: list[float], chunk_dir: str, poll: Callable[[], None] | None = None) -> dict:
    """Bake one chunk and write its layer and manifest; the task every kind of worker runs.

    Args:
        job: The bake.
        frames: Time codes of the chunk, ascending.
        chunk_dir: Folder of the chunks.
        poll: Called after every frame (this process keeps its worker pool busy from there).

    Returns:
        The chunk's manifest (see :class:`warp_ao.usd.chunks.ChunkLayer`), plus ``"_dir"`` and, from the first
        chunk a process bakes, ``"worker"`` (its start-up cost and any kernel it compiled).
    """
    try:
        return _bake_chunk(job, frames, chunk_dir, poll)
    except Exception as error:
        if type(error).__module__.startswith("pxr"):
            # USD's exceptions do not pickle: a Dask worker could not report it.
            raise RuntimeError(f"{type(error).__name__}: {error}") from None
        raise


def _bake_chunk(job: BakeJob, frames: list[float], chunk_dir: str, poll) -> dict:
    from warp_ao.bake import author
    from warp_ao.usd.chunks import ChunkLayer

    state = _state(job)
    reader, baker = state.reader, state.baker
    layer = ChunkLayer(chunk_dir, frames, job.input_path, reader.scene, settings=job.recorded, static=job.static)
    seconds = {"pose": 0.0, "bake": 0.0, "author": 0.0}
    try:
        for t in frames:
            t0 = time.perf_counter()
            pose = reader.pose(t)
            t1 = time.perf_counter()
            primvars = baker.primvars(pose, bent_normals=job.bent_normals, display_color=job.display_color)
            t2 = time.perf_counter()
            author(layer, primvars, None if job.static else t)
            seconds["pose"] += t1 - t0
            seconds["bake"] += t2 - t1
            seconds["author"] += time.perf_counter() - t2
            if poll is not None:
                poll()
        t3 = time.perf_counter()
        manifest = layer.finish(stage_seconds=seconds)
        manifest["stage_seconds"]["save"] = time.perf_counter() - t3
    except BaseException:
        layer.discard()
        raise
    manifest["_dir"] = str(chunk_dir)
    if not state.reported:
        manifest["worker"] = state.report
        state.reported = True
    return manifest


def _warm_up(job: BakeJob | None, scene) -> int:
    """First task of a local worker: import Warp and build the baker for ``scene`` (kernels come from the cache:
    the main process loaded them before starting the pool) while the main process builds its own."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if job is not None:
        _state(job, scene)
    return os.getpid()


def bake_frames(job: BakeJob, poses: list, pose_seconds: float = 0.0) -> dict:
    """The task of a local pool worker: the primvars of the given poses (read by the main process).

    Returns:
        ``{"primvars": [per frame: FrameBaker.primvars(...)], "seconds": {"bake": s, "pose": pose_seconds}}`` and,
        from a process's first task, ``"worker"`` (its start-up report).
    """
    state = _state(job)
    t0 = time.perf_counter()
    primvars = [
        state.baker.primvars(pose, bent_normals=job.bent_normals, display_color=job.display_color) for pose in poses
    ]
    result = {"primvars": primvars, "seconds": {"bake": time.perf_counter() - t0, "pose": pose_seconds}}
    if not state.reported:
        result["worker"] = state.report
        state.reported = True
    return result


def write_chunk(job: BakeJob, scene, frames: list[float], primvars: list[dict], chunk_dir: str, seconds: dict) -> dict:
    """Write a chunk layer and manifest from baked arrays (a local pool worker's result); returns the manifest."""
    from warp_ao.bake import author
    from warp_ao.usd.chunks import ChunkLayer

    t0 = time.perf_counter()
    layer = ChunkLayer(chunk_dir, frames, job.input_path, scene, settings=job.recorded, static=job.static)
    try:
        for t, values in zip(frames, primvars, strict=True):
            author(layer, values, None if job.static else t)
        manifest = layer.finish(stage_seconds=dict(seconds, author=time.perf_counter() - t0))
    except BaseException:
        layer.discard()
        raise
    manifest["_dir"] = str(chunk_dir)
    return manifest


def _quiet_warp() -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


_quieted = False


def _quiet_cancelled_future_race() -> None:
    """Before CPython 3.12, a broken pool's manager thread dies on a future that was cancelled, with a traceback on
    stderr; :meth:`LocalPool._settle` finishes its work, so the traceback says nothing to the user."""
    global _quieted
    if _quieted or sys.version_info >= (3, 12):
        return
    _quieted = True
    from concurrent.futures import InvalidStateError

    previous = threading.excepthook

    def hook(args) -> None:
        if not (args.exc_type is InvalidStateError and type(args.thread).__name__ == "_ExecutorManagerThread"):
            previous(args)

    threading.excepthook = hook


class LocalPool:
    """Spawned worker processes that start at once (before any chunk is submitted).

    The workers never import USD: they get the :class:`warp_ao.scene.Scene` once and each chunk's poses, and
    return the baked arrays (:func:`bake_frames`); this process writes the chunk layers. That keeps a worker's
    start to Python, Warp and building its baker.

    Args:
        processes: Worker processes.
        job: The bake; each worker builds its baker for it while it waits for its first chunk (the kernels must be
            loaded in this process first, see :func:`load_kernels`). None only imports.
        scene: The scene of ``job``.
    """

    def __init__(self, processes: int, job: BakeJob | None = None, scene=None):
        self.processes = processes
        self.restarts = 0
        self.job = job
        self.scene = scene
        self.watch = SpawnWatch()
        self._start()

    def _start(self) -> None:
        import multiprocessing

        _quiet_cancelled_future_race()

        self.executor = ProcessPoolExecutor(
            max_workers=self.processes, mp_context=multiprocessing.get_context("spawn"), initializer=_quiet_warp
        )
        # One warm-up task per process makes the executor spawn every process now.
        self.warm = [self.executor.submit(_warm_up, self.job, self.scene) for _ in range(self.processes)]

    def restart(self) -> None:
        """Replace a broken pool by a fresh one.

        Raises:
            InputError: The workers died because each re-ran the calling script's bake.
        """
        self._settle()
        self.executor.shutdown(wait=False)  # a broken pool's futures have all failed: nothing to cancel
        if self.watch.tripped:
            raise unguarded_script_error('parallel="threads"') from None
        self.restarts += 1
        self._start()

    def _settle(self) -> None:
        """Let a broken executor's manager thread finish, and finish what it left undone if it died.

        The thread fails every pending future, then ends the workers and closes its queues. Before CPython 3.12 it
        dies instead when one of those futures was cancelled (``take_back`` cancels them; a worker may die at that
        moment), and the queue's feeder thread would then hold the interpreter's exit on a pipe no worker reads.
        """
        if not getattr(self.executor, "_broken", False):
            return
        thread = getattr(self.executor, "_executor_manager_thread", None)
        if thread is not None:
            thread.join(timeout=10)
            if thread.is_alive():
                return
        for process in list((getattr(self.executor, "_processes", None) or {}).values()):
            process.terminate()
        call_queue = getattr(self.executor, "_call_queue", None)
        if call_queue is not None:
            call_queue.cancel_join_thread()  # what it had not sent is lost with the pool anyway

    def pids(self) -> list[int]:
        """Process ids of the current workers."""
        return [p.pid for p in getattr(self.executor, "_processes", {}).values()]

    def shutdown(self, *, terminate: bool = False) -> None:
        """Stop the (idle) workers and wait for them, or end them at once with ``terminate`` (after a failure)."""
        if not terminate:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.watch.close()
            return
        self._settle()
        processes = list((getattr(self.executor, "_processes", None) or {}).values())
        self.executor.shutdown(wait=False, cancel_futures=not getattr(self.executor, "_broken", False))
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(timeout=5)
        self.watch.close()


def plan_chunks(times: list[float], chunk_size: int) -> list[list[float]]:
    """Contiguous runs of ``chunk_size`` frames (the last one shorter), in time order."""
    return [list(times[i : i + chunk_size]) for i in range(0, len(times), chunk_size)]


def run_chunked(
    job: BakeJob,
    reader,
    times: list[float],
    *,
    output_path,
    output_settings: dict,
    chunk_output,
    chunk_size: int,
    resume: bool,
    scheduler: str | None,
    workers: int,
    pool: LocalPool | None,
    progress: Callable[[int, int], None] | None,
    audit=None,
):
    """Bake ``times`` as chunks and merge them into the output layer (see the module docstring); ``audit``
    (a :class:`warp_ao.audit.Audit`) judges the merged output before it is finalized.

    Returns:
        A :class:`warp_ao.bake.BakeSummary` (its ``seconds`` is set by the caller).

    Raises:
        InputError: A chunk folder of another bake with ``resume``, a bad scheduler, or any error of a chunk.
    """
    from warp_ao.bake import BakeSummary, FrameBaker
    from warp_ao.usd import chunks as chunk_io
    from warp_ao.usd.writer import OutputLayer

    scene = reader.scene
    default_dir = chunk_output is None
    if default_dir:
        out = Path(output_path)
        chunk_dir = out.with_name(f".{out.name}.chunks")
    else:
        chunk_dir = Path(chunk_output)
    created_dir = not chunk_dir.exists()
    expected_hash = chunk_io.settings_hash(job.recorded)
    wanted = set(times)
    done_manifests = []
    if resume and chunk_dir.is_dir():
        for manifest in chunk_io.read_manifests(chunk_dir):
            problem = chunk_io.verify_chunk(manifest)
            if problem is None and manifest["settings_hash"] != expected_hash:
                raise InputError(
                    f"--resume: chunk folder {chunk_dir} holds chunks baked with different settings; "
                    "remove it or bake without --resume"
                )
            if problem is None and manifest["input"] != chunk_io.input_signature(job.input_path):
                raise InputError(
                    f"--resume: chunk folder {chunk_dir} holds chunks of a different or changed input; "
                    "remove it or bake without --resume"
                )
            frames = set(manifest.get("frames", []))
            if problem is None and frames <= wanted:
                done_manifests.append(manifest)
                wanted -= frames
            elif problem is not None:
                _remove_chunk(chunk_dir, manifest["name"])  # incomplete or corrupt: baked again
    todo = [t for t in times if t in wanted]
    chunk_dir.mkdir(parents=True, exist_ok=True)
    output = OutputLayer(output_path, job.input_path, scene, settings=output_settings) if output_path else None
    merged: set[str] = set()
    counts = {"frames": 0}
    stage_seconds = {"pose": 0.0, "bake": 0.0, "author": 0.0, "save": 0.0, "merge": 0.0}
    worker_reports = []

    def on_done(manifest: dict) -> None:
        if manifest["name"] in merged:
            return
        problem = chunk_io.verify_chunk(manifest, expected_hash=expected_hash)
        if problem is not None:
            raise InputError(f"chunk {manifest['name']} in {chunk_dir} is not usable: {problem}")
        t0 = time.perf_counter()
        if output is not None:
            chunk_io.merge_chunk(output, manifest)
        stage_seconds["merge"] += time.perf_counter() - t0
        for k, v in manifest.get("stage_seconds", {}).items():
            stage_seconds[k] = stage_seconds.get(k, 0.0) + v
        if "worker" in manifest:
            worker_reports.append(manifest["worker"])
        merged.add(manifest["name"])
        counts["frames"] += len(manifest["frames"])
        if progress is not None:
            progress(counts["frames"], len(times))

    succeeded = False
    loop_start = time.perf_counter()
    try:
        for manifest in done_manifests:
            on_done(manifest)
        chunks = plan_chunks(todo, chunk_size)
        if scheduler is not None:
            load_kernels(job.method, device=job.device, lighting=job.lighting is not None)
            _run_dask(job, chunks, str(chunk_dir), scheduler=scheduler, workers=workers, on_done=on_done)
        else:
            baker = FrameBaker(
                scene, method=job.method, settings=job.settings, samples=job.samples, seed=job.seed,
                lighting=job.lighting, grouping_pose=job.grouping_pose, workers=job.threads, device=job.device,
            )  # fmt: skip
            adopt_worker_state(job, reader, baker)
            try:
                _run_local(job, reader, chunks, str(chunk_dir), pool=pool if chunks else None, on_done=on_done)
            finally:
                release_worker_state()
        loop_seconds = time.perf_counter() - loop_start
        if output is not None and audit is not None:
            audit(output)
        if output is not None:
            output.finalize(job.input_path, repair=job.repair)
        written = output.commit() if output is not None else chunk_dir
        succeeded = True
    except BaseException as error:
        if output is not None:
            output.discard()
        if default_dir and created_dir and isinstance(error, InputError):
            shutil.rmtree(chunk_dir, ignore_errors=True)
        elif isinstance(error, KeyboardInterrupt) and merged:
            # The chunks finished so far stay for --resume; the command line says where they are.
            error.resumable = (chunk_dir, counts["frames"], len(times))
        raise
    finally:
        if pool is not None:
            pool.shutdown(terminate=not succeeded)
        for temp in chunk_dir.glob(".chunk_*.tmp-*"):
            temp.unlink(missing_ok=True)
        if succeeded and default_dir:
            shutil.rmtree(chunk_dir, ignore_errors=True)
    summary = BakeSummary(
        output_path=str(written),
        frame_count=len(times),
        mesh_count=sum(1 for m in scene.meshes if m.target),
        element_count=scene.vertex_count,
        seconds=0.0,
        seconds_per_frame=loop_seconds / len(times),
        method=job.method,
        stage_seconds=stage_seconds,
        workers=worker_reports,
        resumed_frames=sum(len(m["frames"]) for m in done_manifests),
        worker_restarts=pool.restarts if pool is not None else 0,
    )
    return summary


def _remove_chunk(chunk_dir: Path, name: str) -> None:
    for suffix in (".json", ".usdc"):
        (chunk_dir / f"{name}{suffix}").unlink(missing_ok=True)


def _run_local(
    job: BakeJob, reader, chunks: list[list[float]], chunk_dir: str, *, pool: LocalPool | None, on_done
) -> None:
    """This process and the pool's processes bake frames from one queue; each chunk is written once all its frames
    are back.

    Work is handed out a frame at a time (chunks only decide the files), so the processes finish together: each pool
    process has up to :data:`QUEUED_PER_WORKER` frames in flight (it never waits for the next one), this process
    takes frames from the other end of the queue and tops the workers up after each of its own frames, and at the
    end takes back (cancels) frames that a worker has not started. Only the chunks being baked are held in memory.
    """
    state = _state(job)  # this process's reader and baker (adopted by run_chunked)
    queue = deque((index, t) for index, frames in enumerate(chunks) for t in frames)
    results: dict[int, dict[float, dict]] = {}
    seconds: dict[int, dict[str, float]] = {}
    inflight: dict[Future, tuple[int, float]] = {}
    reports: dict[int, dict] = {}
    if pool is not None:
        load_kernels(job.method, device=job.device)  # before any worker builds its baker: they load, not compile

    def record(index: int, t: float, primvars: dict, bake_seconds: float, pose_seconds: float = 0.0) -> None:
        results.setdefault(index, {})[t] = primvars
        chunk_seconds = seconds.setdefault(index, {"pose": 0.0, "bake": 0.0})
        chunk_seconds["pose"] += pose_seconds
        chunk_seconds["bake"] += bake_seconds
        if len(results[index]) == len(chunks[index]):
            frames = chunks[index]
            done = results.pop(index)
            manifest = write_chunk(job, reader.scene, frames, [done[f] for f in frames], chunk_dir, seconds.pop(index))
            if index in reports:
                manifest["worker"] = reports.pop(index)
            on_done(manifest)

    def replace_pool() -> None:
        # Every frame in flight is lost with a broken pool; they run again on a fresh one.
        for item in inflight.values():
            queue.appendleft(item)
        inflight.clear()
        if pool.restarts >= MAX_POOL_RESTARTS:
            raise InputError(f"worker processes died {pool.restarts + 1} times; giving up") from None
        pool.restart()

    def harvest(block: bool) -> None:
        if not inflight:
            return
        if block:
            finished, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
        else:
            finished = [f for f in inflight if f.done()]
        for future in finished:
            if future not in inflight:
                continue  # dropped with a broken pool
            try:
                result = future.result()
            except BrokenProcessPool:
                replace_pool()
                return
            index, t = inflight.pop(future)
            if "worker" in result:
                reports[index] = result["worker"]
            record(index, t, result["primvars"][0], result["seconds"]["bake"], result["seconds"]["pose"])

    def refill() -> None:
        harvest(block=False)
        while pool is not None and queue and len(inflight) < QUEUED_PER_WORKER * pool.processes:
            index, t = queue.popleft()
            t0 = time.perf_counter()
            pose = reader.pose(t)
            pose_seconds = time.perf_counter() - t0
            try:
                future = pool.executor.submit(bake_frames, job, [pose], pose_seconds)
            except BrokenProcessPool:  # a worker died while idle
                queue.appendleft((index, t))
                replace_pool()
                continue
            inflight[future] = (index, t)

    def take_back() -> bool:
        """Cancel the last frame a worker has not started, for this process to bake; False if there is none."""
        for future in reversed(list(inflight)):
            if future.cancel():
                queue.append(inflight.pop(future))
                return True
        return False

    try:
        refill()
        while queue or inflight:
            if queue or take_back():
                index, t = queue.pop()  # this process takes from the back, the workers from the front
                t0 = time.perf_counter()
                pose = reader.pose(t)
                t1 = time.perf_counter()
                primvars = state.baker.primvars(pose, bent_normals=job.bent_normals, display_color=job.display_color)
                record(index, t, primvars, time.perf_counter() - t1, t1 - t0)
                refill()
            else:
                harvest(block=True)
                refill()
    except BaseException:
        for future in inflight:
            future.cancel()
        raise


def _run_dask(job: BakeJob, chunks: list[list[float]], chunk_dir: str, *, scheduler: str, workers: int, on_done):
    """Every chunk as a task on a Dask cluster; manifests are merged as tasks finish."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise InputError("--scheduler needs Dask: pip install 'warp-ao[distributed]'") from None
    cluster = None
    watch = None
    if scheduler == "local":
        watch = SpawnWatch()
        try:
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
            )
        except Exception:
            tripped = watch.tripped
            watch.close()
            if tripped:
                raise unguarded_script_error("scheduler=None (a local bake)") from None
            raise
        client = Client(cluster, set_as_default=False)
    else:
        try:
            client = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as error:
            first = str(error).strip().splitlines()
            raise InputError(
                f"cannot reach the Dask scheduler at {scheduler}: {first[0] if first else type(error).__name__}"
            ) from None
    try:
        futures = [
            client.submit(bake_chunk, job, frames, chunk_dir, pure=False, retries=DASK_RETRIES) for frames in chunks
        ]
        # Dask runs a task at least once: a chunk that comes back twice is merged once (by name), and a late
        # duplicate only rewrites the same chunk files atomically.
        for future in as_completed(futures, loop=client.loop):
            on_done(client.gather(future))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        if watch is not None:
            watch.close()

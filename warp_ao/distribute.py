"""Scaling a bake out: frame chunks in local worker processes or as Dask tasks, resumable, written as they finish.

A bake is split into chunks: contiguous runs of frames. Each chunk is baked by one task, which writes its own small
layer and manifest (:mod:`warp_ao.usd.chunks`) and returns the manifest; this process verifies each finished chunk
and merges it into the output layer, which is saved after every chunk, so memory stays bounded by a chunk.

* Local processes (:func:`run_chunked` without a scheduler): ``workers - 1`` spawned processes (Warp is not safe
  to fork) plus this one. Each worker gets the scene once and builds its :class:`warp_ao.frames.FrameBaker` (one
  thread); then it gets poses, read here, one frame at a time, and returns their arrays, from which this process
  writes the chunk layers in time order (the one frame loop, :func:`warp_ao.frames.run_frames`). Workers never
  import USD, which keeps their start short (Python, Warp, the baker: ~0.5 s). This process loads (compiles, if the
  cache is cold) every kernel before any worker starts, so workers load them from Warp's kernel cache instead of
  compiling again, and it bakes frames itself whenever the workers have enough in flight. When a worker dies the
  pool breaks (``BrokenProcessPool``): the frames that had not come back run again on a fresh pool.
* Dask (``scheduler``): the chunks are tasks on a ``distributed`` cluster (an address, or a LocalCluster); Dask runs
  a task whose worker died again elsewhere. The input and the chunk folder must be on storage every worker sees.
* Farm jobs: ``warp-ao bake IN --frames A:B --chunk-output DIR`` writes the chunks only; ``warp-ao stitch DIR -o OUT``
  combines them (:func:`warp_ao.usd.chunks.stitch`).

A chunk is merged exactly once (by name), and a retried chunk overwrites its files atomically, so nothing is lost
or duplicated. ``resume`` reuses the verified chunks of an earlier run with the same settings and input.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from warp_ao.frames import Baked, BakeJob, author, finished, run_frames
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


def input_stamp(path) -> tuple[int, int]:
    """Size in bytes and modification time in nanoseconds of the input file."""
    st = os.stat(path)
    return (st.st_size, st.st_mtime_ns)


class _WorkerState:
    """A worker process's reader and baker for one job, with its start-up report.

    Args:
        job: The bake.
        scene: Build only the baker, for this scene (a local pool worker: no USD in that process at all); default
            read the stage (a Dask worker).
    """

    def __init__(self, job: BakeJob, scene=None):
        t0 = time.perf_counter()
        cache = _kernel_cache_entries()
        self.reader = None
        if scene is None:
            from warp_ao.usd.reader import StageReader

            self.reader = StageReader(
                job.input_path, mesh_paths=list(job.meshes) if job.meshes else None, deinstance=job.deinstance
            )
            scene = self.reader.scene
        self.baker = job.baker(scene)
        load_kernels(job.method, device=job.device, lighting=job.lighting is not None)
        # Kernel cache folders this process created: every kernel it compiled instead of loading from the cache.
        self.report = {
            "pid": os.getpid(),
            "setup_seconds": time.perf_counter() - t0,
            "since_start_seconds": _process_age(),
            "compiled_modules": sorted(_kernel_cache_entries() - cache),
            "usd_imported": "pxr" in sys.modules,
        }
        self._reported = False

    def take_report(self) -> dict | None:
        """The start-up report, the first time it is asked for; None after."""
        if self._reported:
            return None
        self._reported = True
        return self.report


class _KeptStates:
    """The readers and bakers a worker process keeps between the tasks it runs, per job.

    A task takes a state for itself while it runs (a baker bakes one frame at a time) and gives it back after; a
    task of the same job that finds none idle builds another. When a task of another job starts, the idle states
    of older jobs are closed: those of a task still running never are, so two bakes served by one process (a Dask
    worker with several threads) never close each other's bakers.
    """

    def __init__(self):
        self._idle: dict[str, list[_WorkerState]] = {}
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def use(self, job: BakeJob, scene=None):
        """The state of ``job`` for the calling task (built on first use; only the baker when ``scene`` is given)."""
        with self._lock:
            mine = self._idle.pop(job.key, [])
            stale = [state for states in self._idle.values() for state in states]
            self._idle = {job.key: mine} if mine else {}
            state = mine.pop() if mine else None
        for old in stale:
            old.baker.close()
        if state is None:
            state = _WorkerState(job, scene=scene)
        try:
            yield state
        finally:
            with self._lock:
                self._idle.setdefault(job.key, []).append(state)


_KEPT = _KeptStates()
"""This worker process's states (a local pool worker serves one bake; a Dask worker may serve several)."""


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

    from warp_ao.kernels import burial, elements, hierarchy, microbuffer, shadow_sum, skinning, surface_steps

    modules = [skinning, elements, surface_steps, hierarchy, burial, microbuffer, shadow_sum]
    if method == "raytrace" or lighting:
        from warp_ao.kernels import raytrace

        modules.append(raytrace)
    if lighting:
        from warp_ao.kernels import lighting as lighting_kernels
        from warp_ao.kernels import pathtrace

        modules += [lighting_kernels, pathtrace]
    for module in modules:
        wp.load_module(module, device=device)


def bake_chunk(job: BakeJob, frames: list[float], chunk_dir: str) -> dict:
    """Bake one chunk and write its layer and manifest: the task of a Dask worker.

    Args:
        job: The bake.
        frames: Time codes of the chunk, ascending.
        chunk_dir: Folder of the chunks.

    Returns:
        The chunk's manifest (see :class:`warp_ao.usd.chunks.ChunkLayer`), plus ``"_dir"`` and, from the first
        chunk a process bakes, ``"worker"`` (its start-up cost and any kernel it compiled).
    """
    try:
        return _bake_chunk(job, frames, chunk_dir)
    except Exception as error:
        if type(error).__module__.startswith("pxr"):
            # USD's exceptions do not pickle: a Dask worker could not report it.
            raise RuntimeError(f"{type(error).__name__}: {error}") from None
        raise


def _bake_chunk(job: BakeJob, frames: list[float], chunk_dir: str) -> dict:
    with _KEPT.use(job) as state:
        writer = ChunkWriter(job, state.reader.scene, [frames], chunk_dir, on_done=lambda manifest: None)
        try:
            run_frames(state.reader, frames, lambda t, pose: finished(job.bake(state.baker, pose)), writer.write)
        except BaseException:
            writer.discard()
            raise
        manifest = writer.manifests[0]
        report = state.take_report()
    if report is not None:
        manifest["worker"] = report
    return manifest


def _warm_up(job: BakeJob | None, scene) -> int:
    """First task of a local worker: import Warp and build the baker for ``scene`` (kernels come from the cache:
    the main process loaded them before starting the pool) while the main process builds its own."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if job is not None:
        with _KEPT.use(job, scene):
            pass
    return os.getpid()


def bake_pose(job: BakeJob, pose) -> Baked:
    """The task of a local pool worker: one pose (read by the main process) baked with this process's baker.

    Returns:
        The :class:`warp_ao.frames.Baked` frame, with the process's start-up report from its first frame.
    """
    with _KEPT.use(job) as state:
        baked = job.bake(state.baker, pose)
        baked.report = state.take_report()
    return baked


class ChunkWriter:
    """Writes frames, which arrive in time order, into the layers of their chunks (:class:`ChunkLayer`); a chunk's
    layer is finished with its last frame: :func:`warp_ao.frames.run_frames`' ``write``.

    Args:
        job: The bake.
        scene: Its scene (stage metadata for the layers).
        chunks: The chunks' time codes, in the order their frames arrive.
        chunk_dir: Folder of the chunks.
        on_done: Called with each finished chunk's manifest (plus ``"_dir"``).
    """

    def __init__(self, job: BakeJob, scene, chunks: list[list[float]], chunk_dir: str, *, on_done):
        self.job = job
        self.scene = scene
        self.chunks = chunks
        self.chunk_dir = chunk_dir
        self.on_done = on_done
        self.manifests: list[dict] = []
        self._next = 0
        self._layer = None

    def write(self, t: float, baked: Baked, held: bool, pose_seconds: float) -> None:
        from warp_ao.usd.chunks import ChunkLayer

        if self._layer is None:
            frames = self.chunks[self._next]
            self._layer = ChunkLayer(
                self.chunk_dir, frames, self.job.input_path, self.scene, settings=self.job.recorded,
                static=self.job.static,
            )  # fmt: skip
            self._written = 0
            self._held = 0
            self._seconds = {"pose": 0.0, "bake": 0.0, "author": 0.0}
        frames = self.chunks[self._next]
        if t != frames[self._written]:
            raise RuntimeError(f"frame {t:g} arrived out of order (expected {frames[self._written]:g})")
        t0 = time.perf_counter()
        author(self._layer, baked.primvars, None if self.job.static else t)
        self._seconds["pose"] += pose_seconds
        if held:
            self._held += 1
        else:
            self._seconds["bake"] += baked.seconds.get("bake", 0.0)
        self._written += 1
        self._seconds["author"] += time.perf_counter() - t0
        if self._written == len(frames):
            layer, self._layer = self._layer, None
            self._next += 1
            try:
                t1 = time.perf_counter()
                manifest = layer.finish(stage_seconds=self._seconds, held_frames=self._held)
                manifest["stage_seconds"]["save"] = time.perf_counter() - t1
            except BaseException:
                layer.discard()
                raise
            manifest["_dir"] = str(self.chunk_dir)
            self.manifests.append(manifest)
            self.on_done(manifest)

    def discard(self) -> None:
        """Remove the layer of a chunk left unfinished."""
        if self._layer is not None:
            self._layer.discard()
            self._layer = None


PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when its parent ends (``<linux/prctl.h>``)."""


def _start_worker(parent: int) -> None:
    """Initializer of a local pool worker: end with the bake that started it, and keep Warp quiet.

    On Linux the worker asks the kernel for SIGTERM when the thread that spawned it ends (``PR_SET_PDEATHSIG``),
    so no worker outlives its bake, however the bake ended (even killed with SIGKILL); a worker whose bake had
    already ended by then exits at once. Ctrl-C in a terminal reaches every process of the group: the workers
    leave it to the bake, which ends them.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:
            os._exit(0)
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
    return the baked arrays (:func:`bake_pose`); this process writes the chunk layers. That keeps a worker's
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
            max_workers=self.processes,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
            initargs=(os.getpid(),),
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
        The :class:`warp_ao.bake.BakeSummary` fields of the frames: ``output_path``, ``seconds_per_frame``,
        ``stage_seconds``, ``workers``, ``resumed_frames``, ``worker_restarts``, ``held_frames``.

    Raises:
        InputError: A chunk folder of another bake with ``resume``, a bad scheduler, or any error of a chunk.
    """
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
    output: OutputLayer | None = None  # made inside the try below, so that a stop signal never leaves its file
    merged: set[str] = set()
    resumed = {m["name"] for m in done_manifests}
    counts = {"frames": 0, "held": 0}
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
        if manifest["name"] not in resumed:
            counts["held"] += manifest.get("held_frames", 0)
        if progress is not None:
            progress(counts["frames"], len(times))

    succeeded = False
    interrupted: KeyboardInterrupt | None = None
    loop_start = time.perf_counter()
    try:
        output = OutputLayer(output_path, job.input_path, scene, settings=output_settings) if output_path else None
        for manifest in done_manifests:
            on_done(manifest)
        chunks = plan_chunks(todo, chunk_size)
        if scheduler is not None:
            load_kernels(job.method, device=job.device, lighting=job.lighting is not None)
            _run_dask(job, chunks, str(chunk_dir), scheduler=scheduler, workers=workers, on_done=on_done)
        else:
            baker = job.baker(scene)  # this bake's own: no other bake in this process closes it
            try:
                _run_local(
                    job, reader, baker, chunks, str(chunk_dir), pool=pool if chunks else None, on_done=on_done,
                    reports=worker_reports,
                )  # fmt: skip
            finally:
                baker.close()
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
        elif isinstance(error, KeyboardInterrupt):
            interrupted = error
        raise
    finally:
        if pool is not None:
            pool.shutdown(terminate=not succeeded)
        for temp in chunk_dir.glob(".chunk_*.tmp-*"):
            temp.unlink(missing_ok=True)
        if interrupted is not None:
            # The chunks finished so far stay for --resume; the command line says where they are. Counted once the
            # workers have stopped: a worker may finish a chunk the main process had not taken in yet.
            kept = _kept_frames(chunk_dir)
            if kept:
                interrupted.resumable = (chunk_dir, kept, len(times))
        if succeeded and default_dir:
            shutil.rmtree(chunk_dir, ignore_errors=True)
    return {
        "output_path": str(written),
        "seconds_per_frame": loop_seconds / len(times),
        "stage_seconds": stage_seconds,
        "workers": worker_reports,
        "resumed_frames": sum(len(m["frames"]) for m in done_manifests),
        "worker_restarts": pool.restarts if pool is not None else 0,
        "held_frames": counts["held"],
    }


def _kept_frames(chunk_dir: Path) -> int:
    """Frames held by the finished chunks (those with a manifest) in ``chunk_dir``."""
    frames = 0
    for path in chunk_dir.glob("chunk_*.json"):
        try:
            frames += len(json.loads(path.read_text())["frames"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return frames


def _remove_chunk(chunk_dir: Path, name: str) -> None:
    for suffix in (".json", ".usdc"):
        (chunk_dir / f"{name}{suffix}").unlink(missing_ok=True)


class _LocalFrames:
    """Hands frames to the local pool's worker processes and to this process's baker: ``submit`` and ``wait`` of
    :func:`warp_ao.frames.run_frames`.

    A frame goes to a worker while one has room (up to :data:`QUEUED_PER_WORKER` frames in flight each, so it never
    waits for the next), and is baked here otherwise, so every process stays busy. Waiting for a worker's frame,
    this process takes back (cancels) the last frame a worker has not started and bakes it itself, so the processes
    finish together. When a worker dies the pool breaks: its frames in flight go to a fresh pool.

    Args:
        job: The bake.
        baker: This process's baker of the job.
        pool: The worker processes, or None to bake every frame here.
    """

    def __init__(self, job: BakeJob, baker, pool: LocalPool | None, reports: list):
        self.job = job
        self.baker = baker
        self.pool = pool
        self.reports = reports
        self.inflight: dict[Future, tuple[Future, float, object]] = {}  # pool future -> (handle, time, pose)

    def submit(self, t: float, pose) -> Future:
        self._harvest(block=False)
        if self.pool is not None and len(self.inflight) < QUEUED_PER_WORKER * self.pool.processes:
            handle: Future = Future()
            self._send(handle, t, pose)
            return handle
        return finished(self.job.bake(self.baker, pose))

    def wait(self, handle: Future) -> Baked:
        while not handle.done():
            if not self._take_back():
                self._harvest(block=True)
        return handle.result()

    def cancel(self) -> None:
        """Drop every frame in flight (after a failure)."""
        for future in self.inflight:
            future.cancel()
        self.inflight.clear()

    def _send(self, handle: Future, t: float, pose) -> None:
        while True:
            try:
                future = self.pool.executor.submit(bake_pose, self.job, pose)
                break
            except BrokenProcessPool:  # a worker died while idle
                self._replace_pool()
        self.inflight[future] = (handle, t, pose)

    def _replace_pool(self) -> None:
        # Every frame in flight is lost with a broken pool; they run again on a fresh one.
        lost = list(self.inflight.values())
        self.inflight.clear()
        if self.pool.restarts >= MAX_POOL_RESTARTS:
            raise InputError(f"worker processes died {self.pool.restarts + 1} times; giving up") from None
        self.pool.restart()
        for handle, t, pose in lost:
            self._send(handle, t, pose)

    def _harvest(self, *, block: bool) -> None:
        if not self.inflight:
            return
        if block:
            finished_futures, _ = wait(list(self.inflight), return_when=FIRST_COMPLETED)
        else:
            finished_futures = [f for f in self.inflight if f.done()]
        for future in finished_futures:
            if future not in self.inflight:
                continue  # re-sent with a broken pool
            try:
                baked = future.result()
            except BrokenProcessPool:
                self._replace_pool()
                return
            except BaseException as error:
                handle, _, _ = self.inflight.pop(future)
                handle.set_exception(error)
                continue
            handle, _, _ = self.inflight.pop(future)
            if baked.report is not None:
                self.reports.append(baked.report)
            handle.set_result(baked)

    def _take_back(self) -> bool:
        """Bake here the last frame a worker has not started; False if there is none."""
        for future in reversed(list(self.inflight)):
            if future.cancel():
                handle, _, pose = self.inflight.pop(future)
                handle.set_result(self.job.bake(self.baker, pose))
                return True
        return False


def _run_local(
    job: BakeJob, reader, baker, chunks: list[list[float]], chunk_dir: str, *, pool: LocalPool | None, on_done,
    reports: list,
) -> None:  # fmt: skip
    """This process and the pool's processes bake the chunks' frames (:class:`_LocalFrames`), which are written
    into their chunk layers in time order (:class:`ChunkWriter`); only the frames in flight are held in memory."""
    if pool is not None:
        load_kernels(job.method, device=job.device)  # before any worker builds its baker: they load, not compile
    frames = _LocalFrames(job, baker, pool, reports)
    writer = ChunkWriter(job, reader.scene, chunks, chunk_dir, on_done=on_done)
    window = 2 * QUEUED_PER_WORKER * pool.processes + 2 if pool is not None else 1
    try:
        run_frames(reader, [t for chunk in chunks for t in chunk], frames.submit, writer.write, window=window,
                   wait=frames.wait)  # fmt: skip
    except BaseException:
        frames.cancel()
        writer.discard()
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

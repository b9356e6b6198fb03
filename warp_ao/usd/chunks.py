"""Chunk layers of a distributed bake: writing, verifying, merging into one output layer, and stitching a folder.

A chunk is a contiguous range of frames baked by one task (a local worker process, a Dask task or a farm job).
It is written as ``DIR/chunk_<first>_<last>.usdc``: a complete small layer (it sublayers the input and authors the
same overs as a whole bake, for its frames only), written under a temporary name and renamed into place, followed by
its manifest ``DIR/chunk_<first>_<last>.json`` (also temporary name, then rename). The manifest records the frames,
a hash of every setting that changes values, the input's path, size and modification time, and the SHA-256 of the
chunk layer, so a later ``--resume`` or ``stitch`` can tell a complete chunk of the same bake from anything else.

The combined result is one layer (not value clips): every USD reader handles a plain layer of time samples, while
value clips need a reader that implements them and ship as many files. Merging keeps memory flat because the
output is a crate file saved after each chunk (see :mod:`warp_ao.usd.writer`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
from pxr import Sdf

from warp_ao.scene import InputError, Scene
from warp_ao.usd.writer import OutputLayer

MANIFEST_VERSION = 1


def chunk_name(frames: list[float]) -> str:
    """File stem of the chunk holding ``frames`` (time codes, ascending): ``chunk_0001_0012`` style."""

    def code(t: float) -> str:
        text = f"{t:04g}" if float(t).is_integer() and t >= 0 else f"{t:g}"
        return text.replace(".", "p").replace("-", "m")

    return f"chunk_{code(frames[0])}_{code(frames[-1])}"


def input_signature(path: str | os.PathLike) -> dict:
    """The input file as a chunk records it: absolute path, size in bytes, modification time in nanoseconds."""
    p = Path(path).resolve()
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def settings_hash(settings: dict) -> str:
    """SHA-256 of the JSON of every setting that changes the baked values (not the frame range)."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json_atomic(path: Path, data: dict) -> None:
    temp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    temp.write_text(json.dumps(data, sort_keys=True, indent=1))
    os.replace(temp, path)


class ChunkLayer(OutputLayer):
    """The layer of one chunk; :meth:`finish` commits it and then writes its manifest.

    Args:
        chunk_dir: Folder of the chunks.
        frames: Time codes of this chunk, ascending.
        input_path: The baked input (sublayered, like a whole bake's output).
        scene: Stage metadata to copy.
        settings: Recorded settings (also in ``customLayerData``).
        static: True for a fully static scene (one default value, no time samples).
    """

    def __init__(self, chunk_dir, frames: list[float], input_path, scene: Scene, *, settings: dict, static: bool):
        self.chunk_dir = Path(chunk_dir)
        self.frames = [float(t) for t in frames]
        self.name = chunk_name(self.frames)
        self.static = static
        self.settings = settings
        self.input_path = input_path
        super().__init__(self.chunk_dir / f"{self.name}.usdc", input_path, scene, settings=settings)

    def finish(self, *, stage_seconds: dict | None = None, held_frames: int = 0) -> dict:
        """Commit the layer, write the manifest, and return it.

        Args:
            stage_seconds: Seconds by stage, recorded in the manifest.
            held_frames: Frames of the chunk that held the pose of the frame before them (recorded).
        """
        path = self.commit()
        manifest = {
            "version": MANIFEST_VERSION,
            "name": self.name,
            "layer": path.name,
            "frames": self.frames,
            "static": self.static,
            "settings": self.settings,
            "settings_hash": settings_hash(self.settings),
            "input": input_signature(self.input_path),
            "bytes": path.stat().st_size,
            "sha256": file_sha256(path),
            "stage_seconds": stage_seconds or {},
            "held_frames": held_frames,
        }
        _write_json_atomic(self.chunk_dir / f"{self.name}.json", manifest)
        return manifest


def read_manifests(chunk_dir: str | os.PathLike) -> list[dict]:
    """Every chunk manifest in a folder (unreadable ones are returned as ``{"name": ..., "error": ...}``)."""
    out = []
    for path in sorted(Path(chunk_dir).glob("chunk_*.json")):
        try:
            manifest = json.loads(path.read_text())
            if manifest.get("version") != MANIFEST_VERSION or "frames" not in manifest:
                raise ValueError("not a warp-ao chunk manifest")
        except (OSError, ValueError) as error:
            manifest = {"name": path.stem, "error": str(error)}
        manifest["_dir"] = str(path.parent)
        out.append(manifest)
    return out


def verify_chunk(manifest: dict, *, expected_hash: str | None = None, input_path=None) -> str | None:
    """Why a chunk is not a complete chunk of this bake, or None when it is.

    Checks the manifest, the settings hash and the input signature (when given), and the layer's size and SHA-256.
    """
    if "error" in manifest:
        return manifest["error"]
    if expected_hash is not None and manifest["settings_hash"] != expected_hash:
        return "baked with different settings"
    if input_path is not None and manifest["input"] != input_signature(input_path):
        return "baked from a different input file (path, size or modification time differ)"
    layer = Path(manifest["_dir"]) / manifest["layer"]
    if not layer.is_file() or layer.stat().st_size != manifest["bytes"]:
        return "its layer is missing or has the wrong size"
    if file_sha256(layer) != manifest["sha256"]:
        return "its layer's checksum does not match"
    return None


def merge_chunk(output: OutputLayer, manifest: dict) -> int:
    """Copy every authored value of a chunk layer into ``output`` (same prim paths), then save ``output``.

    A time sample equal bit for bit to the one before it (a held frame) shares that sample's value, and a chunk
    that adds only such samples is not saved on its own: the crate file stores a held value once per save, so a
    long hold costs the output little more than a sample index per frame.

    Returns:
        The number of values (defaults and time samples) copied.
    """
    path = Path(manifest["_dir"]) / manifest["layer"]
    # Anonymous: a chunk rewritten under the same name (a retried task) is never served from the layer registry.
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    if layer is None:
        raise InputError(f"cannot open chunk layer {path}")
    attributes: list[Sdf.Path] = []
    layer.Traverse(Sdf.Path.absoluteRootPath, lambda p: attributes.append(p) if p.IsPropertyPath() else None)
    copied = 0
    repeated = output._merged
    for attr_path in attributes:
        spec = layer.GetAttributeAtPath(attr_path)
        if spec is None:
            continue
        prim_path = str(attr_path.GetPrimPath())
        interpolation = spec.GetInfo("interpolation") if spec.HasInfo("interpolation") else ""
        target = output._attribute(prim_path, spec.name, spec.typeName, interpolation)
        if spec.HasInfo("elementSize"):  # primvars:shTransfer's coefficients per vertex
            target.SetInfo("elementSize", spec.GetInfo("elementSize"))
        samples = [(None, spec.default)] if spec.HasDefaultValue() else []
        samples += [(t, layer.QueryTimeSample(attr_path, t)) for t in layer.ListTimeSamplesForPath(attr_path)]
        for t, value in samples:
            key = (target.path, t is None)  # the default and the time samples each repeat their own last value
            data = np.asarray(value).tobytes() if hasattr(value, "__len__") else None
            last = repeated.get(key)
            if data is not None and last is not None and last[0] == data:
                output._set(target, t, last[1], repeat=True)
            else:
                repeated[key] = (data, value)
                output._set(target, t, value)
            copied += 1
    if output.unsaved:
        output.save()
    return copied


def scene_metadata(manifest: dict) -> Scene:
    """The stage metadata a chunk layer carries, as a :class:`Scene` without meshes (for :class:`OutputLayer`)."""
    layer = Sdf.Layer.OpenAsAnonymous(str(Path(manifest["_dir"]) / manifest["layer"]))
    root = layer.pseudoRoot
    return Scene(
        meshes=[],
        up_axis=root.GetInfo("upAxis"),
        meters_per_unit=float(root.GetInfo("metersPerUnit")),
        time_codes_per_second=layer.timeCodesPerSecond,
        start_time_code=layer.startTimeCode,
        end_time_code=layer.endTimeCode,
        default_prim=layer.defaultPrim or None,
    )


def _frames_text(frames: list[float], limit: int = 6) -> str:
    shown = ", ".join(f"{t:g}" for t in frames[:limit])
    return shown + (f" and {len(frames) - limit} more" if len(frames) > limit else "")


def stitch(chunk_dir: str | os.PathLike, output_path: str | os.PathLike, *, frames: str | None = None, progress=None):
    """Combine the chunks of a folder (e.g. written by farm jobs) into one output layer.

    Args:
        chunk_dir: Folder written by ``warp-ao bake ... --chunk-output DIR``.
        output_path: The combined layer (``.usdc``, ``.usd``, ``.usda``); written only when every check passes.
        frames: Frames the chunks must cover exactly (USD frame spec); default the input stage's whole range.
        progress: Called as ``progress(chunks_done, chunk_count)``.

    Returns:
        ``(output path, frame count, chunk count)``.

    Raises:
        InputError: No chunks, an incomplete or corrupt chunk, chunks of different settings or inputs, overlapping
            chunks, or frames missing.
    """
    from warp_ao.usd.reader import open_stage, parse_frames

    folder = Path(chunk_dir)
    if not folder.is_dir():
        raise InputError(f"chunk folder not found: {folder}")
    manifests = read_manifests(folder)
    if not manifests:
        raise InputError(f"no chunks in {folder}")
    first = next((m for m in manifests if "error" not in m), None)
    if first is None:
        raise InputError(f"no readable chunk manifest in {folder}")
    input_path = first["input"]["path"]
    if not Path(input_path).is_file():
        raise InputError(f"the chunks' input {input_path} is missing")
    for manifest in manifests:
        problem = verify_chunk(manifest, expected_hash=first["settings_hash"], input_path=input_path)
        if problem is not None:
            raise InputError(f"chunk {manifest['name']} in {folder} is not usable: {problem}")
    static = first["static"]
    owner: dict[float, str] = {}
    for manifest in manifests:
        for t in manifest["frames"]:
            if t in owner:
                raise InputError(f"chunks {owner[t]} and {manifest['name']} overlap at frame {t:g}")
            owner[t] = manifest["name"]
    stage = open_stage(input_path)
    expected = parse_frames(stage, frames)
    del stage
    if static:
        expected = expected[:1]
    missing = [t for t in expected if t not in owner]
    if missing:
        raise InputError(f"chunks in {folder} are missing frames {_frames_text(missing)}")
    extra = sorted(set(owner) - set(expected))
    if extra:
        raise InputError(f"chunks in {folder} hold frames outside {frames or 'the stage range'}: {_frames_text(extra)}")
    settings = dict(first["settings"])
    settings["frames"] = frames or f"{expected[0]:g}:{expected[-1]:g}"
    output = OutputLayer(output_path, input_path, scene_metadata(first), settings=settings)
    try:
        for done, manifest in enumerate(sorted(manifests, key=lambda m: m["frames"][0]), start=1):
            merge_chunk(output, manifest)
            if progress is not None:
                progress(done, len(manifests))
        output.finalize(input_path)
        written = output.commit()
    except BaseException:
        output.discard()
        raise
    return written, len(expected), len(manifests)

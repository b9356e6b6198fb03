"""Writing baked primvars: a new layer that sublayers the input and authors overs at the same prim paths.

The layer is authored through Sdf (no second composition of the input) under a temporary name in the output's
folder and renamed over the output only when it is complete, so an interrupted bake leaves no partial file.

Memory stays flat however long the animation: the layer is always a crate (``.usdc``) file while it is written,
and :meth:`OutputLayer.save` writes the samples so far into it; USD's crate layers read saved values back from the
file on demand, so they no longer sit in memory (measured: 1,000 frames of 5k vertices grow the process by ~5 MB
when saved every 24 frames, by ~150 MB when saved once). A ``.usda`` output is exported from that crate file when
it is committed; the text writer holds every sample while it exports (measured: +137 MB for those 1,000 frames),
so long bakes should write ``.usdc``.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np
from pxr import Sdf, Vt

from warp_ao.scene import InputError, Scene

SUPPORTED_EXTENSIONS = (".usda", ".usdc", ".usd")


def check_output_path(output_path: str | os.PathLike, input_path: str | os.PathLike) -> Path:
    """Validate the output path before any work is done.

    Raises:
        InputError: Unsupported extension, missing folder, or the output would overwrite the input.
    """
    out = Path(output_path)
    if out.suffix.lower() not in SUPPORTED_EXTENSIONS:
        raise InputError(f"output must end in {', '.join(SUPPORTED_EXTENSIONS)}: {out}")
    if not out.parent.resolve().is_dir():
        raise InputError(f"output folder does not exist: {out.parent}")
    if out.resolve() == Path(input_path).resolve():
        raise InputError("output would overwrite the input; the input is never modified")
    return out


class OutputLayer:
    """An output layer being written; :meth:`commit` renames it into place, :meth:`discard` removes it.

    Args:
        output_path: Final path; the file format follows the extension (``.usdc``/``.usd`` crate, ``.usda`` text).
        input_path: The baked input, referenced as the layer's only sublayer (by a path relative to the output).
        scene: Stage metadata to copy (up axis, meters per unit, time codes, default prim).
        settings: Recorded in ``customLayerData["warp_ao"]`` (JSON-compatible values).
    """

    def __init__(self, output_path, input_path, scene: Scene, *, settings: dict | None = None):
        self.output_path = check_output_path(output_path, input_path)
        out = self.output_path
        # Always a crate file while writing (saved values become file-backed); .usda is exported on commit.
        self._text = out.suffix.lower() == ".usda"
        # Unique per layer, so that a retried chunk in the same process never meets a layer still in USD's registry.
        tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self._temp_path = out.with_name(f".{out.stem}.tmp-{tag}{out.suffix}")
        self._crate_path = out.with_name(f".{out.stem}.tmp-{tag}.usdc") if self._text else self._temp_path
        layer = Sdf.Layer.CreateNew(str(self._crate_path))
        if layer is None:
            raise InputError(f"cannot create output layer {out}")
        self.layer = layer
        try:
            input_abs = Path(input_path).resolve()
            try:
                sublayer = os.path.relpath(input_abs, out.parent.resolve())
            except ValueError:  # different drives on Windows
                sublayer = str(input_abs)
            layer.subLayerPaths.append(Path(sublayer).as_posix())
            # Copy the stage metadata; timeCodesPerSecond must match, or the sublayer's samples would be rescaled.
            layer.timeCodesPerSecond = scene.time_codes_per_second
            layer.framesPerSecond = scene.time_codes_per_second
            layer.startTimeCode = scene.start_time_code
            layer.endTimeCode = scene.end_time_code
            root = layer.pseudoRoot
            root.SetInfo("upAxis", scene.up_axis)
            root.SetInfo("metersPerUnit", float(scene.meters_per_unit))
            if scene.default_prim:
                layer.defaultPrim = scene.default_prim
            if settings is not None:
                layer.customLayerData = {"warp_ao": json.dumps(settings, sort_keys=True)}
        except BaseException:  # a stop signal too: CreateNew has already written the temporary file
            self.discard()
            raise
        self._attributes: dict[tuple[str, str], Sdf.AttributeSpec] = {}
        # Per attribute, the last array authored and its Vt value: a held frame authors the same array again, and
        # sharing the Vt value keeps memory flat and lets the crate writer store it once per save.
        self._last: dict[Sdf.Path, tuple[object, object]] = {}
        # The same for the values merged in from chunk layers (:func:`warp_ao.usd.chunks.merge_chunk`), by their
        # bytes, per attribute and default or time sample.
        self._merged: dict[tuple[Sdf.Path, bool], tuple[bytes | None, object]] = {}
        self.unsaved = 0
        """Values authored since the last :meth:`save` that are not a held frame's repeat of the sample before."""

    def _attribute(self, prim_path: str, name: str, type_name, interpolation: str) -> Sdf.AttributeSpec:
        key = (prim_path, name)
        spec = self._attributes.get(key)
        if spec is None:
            if isinstance(type_name, str):
                type_name = Sdf.ValueTypeNames.Find(type_name)
            prim = Sdf.CreatePrimInLayer(self.layer, Sdf.Path(prim_path))
            spec = prim.attributes.get(name) or Sdf.AttributeSpec(prim, name, type_name)
            if spec.typeName != type_name:
                raise InputError(f"{prim_path}.{name} is {spec.typeName}, not {type_name}")
            if interpolation:
                spec.SetInfo("interpolation", interpolation)
            self._attributes[key] = spec
        return spec

    def set_primvar(
        self, prim_path: str, name: str, sdf_type: str, interpolation: str, time: float | None, values
    ) -> None:
        """Author any array primvar at ``time`` (None: the default value).

        Args:
            prim_path: Mesh prim path.
            name: Attribute name with its namespace, e.g. ``"primvars:ao"``.
            sdf_type: Sdf value type name of an array type, e.g. ``"float[]"``, ``"color3f[]"``, ``"normal3f[]"``.
            interpolation: Primvar interpolation (``"vertex"``, ``"constant"``, ...).
            time: USD time code.
            values: Numpy array (converted to the type's float32 element type, shape [n] or [n, k]) or a Vt array.
                A 2-D array for a scalar array type (``float[]`` of shape [n, k]) is written flattened with
                ``elementSize`` k: k values per vertex.
        """
        spec = self._attribute(prim_path, name, sdf_type, interpolation)
        last = self._last.get(spec.path)
        if last is not None and last[0] is values:
            self._set(spec, time, last[1], repeat=True)  # a held frame: the very arrays of the frame before
            return
        source = values
        if isinstance(values, np.ndarray) and values.ndim == 2 and spec.typeName.type.pythonClass is Vt.FloatArray:
            spec.SetInfo("elementSize", int(values.shape[1]))
            values = values.reshape(-1)
        if isinstance(values, np.ndarray):
            vt_class = spec.typeName.type.pythonClass
            # Vt array classes name their element type: IntArray, DoubleArray, Vec3dArray, FloatArray, Vec3fArray...
            kind = vt_class.__name__
            double = "Double" in kind or kind.endswith("dArray")
            dtype = np.int32 if "Int" in kind else np.float64 if double else np.float32
            values = vt_class.FromNumpy(np.ascontiguousarray(values, dtype=dtype))
        self._last[spec.path] = (source, values)
        self._set(spec, time, values)

    def _set(self, spec: Sdf.AttributeSpec, time: float | None, value, *, repeat: bool = False) -> None:
        if not repeat:
            self.unsaved += 1
        if time is None:
            spec.default = value
        else:
            self.layer.SetTimeSample(spec.path, float(time), value)

    def save(self) -> None:
        """Write the samples so far to the temporary crate file, which makes them file-backed (memory stays flat)."""
        if not self.layer.Save():
            self.discard()
            raise InputError(f"could not save {self.output_path}")
        self.unsaved = 0

    def finalize(self, input_path, *, repair: bool = True) -> dict:
        """What a complete output adds over its frames: ``extentsHint`` time samples for skinned models and repairs
        of the asset's known validation errors (see :func:`finalize_output`). Call once, before :meth:`commit`.

        Returns:
            ``{"extents_hint": [prim paths], "repairs": [lines]}``.
        """
        done = finalize_output(self.layer, input_path, repair=repair)
        data = dict(self.layer.customLayerData)
        if "warp_ao" in data:
            recorded = json.loads(data["warp_ao"])
            recorded.update(done)
            data["warp_ao"] = json.dumps(recorded, sort_keys=True)
            self.layer.customLayerData = data
        return done

    def read_values(self, prim_path: str, name: str, time: float | None) -> np.ndarray:
        """A value this layer holds so far (what the bake wrote), as numpy: the sample at ``time`` (None: the default
        value). The audit (:mod:`warp_ao.audit`) judges these.

        Raises:
            InputError: Nothing authored there.
        """
        path = Sdf.Path(prim_path).AppendProperty(name)
        spec = self.layer.GetAttributeAtPath(path)
        value = None
        if spec is not None:
            value = spec.default if time is None else self.layer.QueryTimeSample(path, float(time))
        if value is None:
            raise InputError(f"the output holds no {name} on {prim_path} at time {time}")
        return np.asarray(value)

    def record(self, key: str, value) -> None:
        """Add ``key: value`` (JSON-compatible) to the settings in ``customLayerData["warp_ao"]``."""
        data = dict(self.layer.customLayerData)
        recorded = json.loads(data.get("warp_ao", "{}"))
        recorded[key] = value
        data["warp_ao"] = json.dumps(recorded, sort_keys=True)
        self.layer.customLayerData = data

    def commit(self) -> Path:
        """Save the layer and rename it over the output path."""
        self.save()
        if self._text and not self.layer.Export(str(self._temp_path)):
            self.discard()
            raise InputError(f"could not save {self.output_path}")
        os.replace(self._temp_path, self.output_path)
        self._remove(self._crate_path)
        return self.output_path

    def discard(self) -> None:
        """Remove the temporary files, leaving no output behind."""
        self._remove(self._temp_path)
        self._remove(self._crate_path)

    @staticmethod
    def _remove(path: Path) -> None:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def finalize_output(layer: Sdf.Layer, input_path, *, repair: bool = True) -> dict:
    """Author what viewers need beyond the baked primvars into an output layer.

    - ``extentsHint`` on every ``SkelRoot`` that has none authored, one sample per baked time code (the default
      value for a static bake): the bounds of its skinned points (UsdSkel's own skinning) in the root's space, so
      that viewers frame the deforming character. (UsdSkel's extent plugin pads joint positions instead, which
      can miss the skin: 1.15 instead of 1.45 high on CesiumMan's first frame.)
    - Repairs of the asset's own validation errors that a stronger layer can fix
      (:func:`warp_ao.usd.validate.repair_known_issues`); the asset's materials and bindings stay as they are.
    - ``instanceable = false`` on the native instances that hold baked meshes (a ``deinstance`` bake), without which
      their primvars would not count (:func:`deinstance_baked`).

    Args:
        layer: The output layer (it sublayers the input).
        input_path: The input stage.
        repair: Also repair the asset's known validation errors.

    Returns:
        ``{"extents_hint": [SkelRoot paths given one], "repairs": [one line per repair], "deinstanced": [instance
        paths]}``.
    """
    from pxr import Usd, UsdGeom, UsdSkel

    from warp_ao.usd.reader import enclosing_instances, open_stage
    from warp_ao.usd.validate import repair_known_issues

    stage = open_stage(input_path)  # (a warning the reader gave is not repeated)
    times = sorted(layer.ListAllTimeSamples())
    # Before the hints: a SkelRoot inside an instance this layer de-instances gets one too.
    deinstanced = deinstance_baked(layer, stage)
    opened = set(deinstanced)
    predicate = Usd.TraverseInstanceProxies()
    hinted = []
    for prim in Usd.PrimRange.Stage(stage, predicate):
        if not prim.IsA(UsdSkel.Root):
            continue
        if prim.IsInstanceProxy() and not set(enclosing_instances(prim)) <= opened:
            continue  # an opinion inside an instance would not count
        if UsdGeom.ModelAPI(prim).GetExtentsHintAttr().HasAuthoredValue():
            continue  # the asset's own hint is kept
        root = UsdSkel.Root(prim)
        cache = UsdSkel.Cache()
        cache.Populate(root, predicate)
        bindings = cache.ComputeSkelBindings(root, predicate)
        if not bindings:
            continue
        samples = {}
        # A time whose skinning inputs equal the time's before it bit for bit (a held frame) gets its extents.
        # Skinning reads the influences and the bind transform at each time too: only when they cannot vary.
        reuse = not any(
            attr.ValueMightBeTimeVarying()
            for binding in bindings
            for query in binding.GetSkinningTargets()
            for attr in (
                query.GetJointIndicesPrimvar().GetAttr(),
                query.GetJointWeightsPrimvar().GetAttr(),
                query.GetGeomBindTransformAttr(),
            )
            if attr
        )
        previous = None
        for t in times or [None]:
            code = Usd.TimeCode.Default() if t is None else Usd.TimeCode(t)
            xforms = UsdGeom.XformCache(code)
            to_root = np.linalg.inv(np.array(xforms.GetLocalToWorldTransform(prim), dtype=np.float64))
            inputs = []  # per binding: (skinning transforms, skeleton to root, [(query, points)])
            for binding in bindings:
                skel_query = cache.GetSkelQuery(binding.GetSkeleton())
                transforms = skel_query.ComputeSkinningTransforms(code)
                skel_to_root = (
                    np.array(xforms.GetLocalToWorldTransform(binding.GetSkeleton().GetPrim()), dtype=np.float64)
                    @ to_root
                )
                targets = [
                    (query, UsdGeom.PointBased(query.GetPrim()).GetPointsAttr().Get(code))
                    for query in binding.GetSkinningTargets()
                ]
                inputs.append((transforms, skel_to_root, targets))
            key = b"".join(
                np.asarray(transforms).tobytes() + skel_to_root.tobytes() + b"".join(
                    np.asarray(points).tobytes() if points else b"-" for _, points in targets
                )
                for transforms, skel_to_root, targets in inputs
            ) if reuse else None  # fmt: skip
            if key is not None and previous is not None and previous[0] == key:
                if previous[1] is not None:
                    samples[t] = previous[1]
                continue
            low, high = np.full(3, np.inf), np.full(3, -np.inf)
            for transforms, skel_to_root, targets in inputs:
                for query, points in targets:
                    if not points or not query.ComputeSkinnedPoints(transforms, points, code):
                        continue
                    p = np.asarray(points, dtype=np.float64) @ skel_to_root[:3, :3] + skel_to_root[3, :3]
                    low, high = np.minimum(low, p.min(axis=0)), np.maximum(high, p.max(axis=0))
            value = None
            if np.isfinite(low).all():
                value = samples[t] = Vt.Vec3fArray([tuple(map(float, low)), tuple(map(float, high))])
            previous = (key, value)
        if not samples:
            continue
        spec_prim = Sdf.CreatePrimInLayer(layer, prim.GetPath())
        spec = spec_prim.attributes.get("extentsHint") or Sdf.AttributeSpec(
            spec_prim, "extentsHint", Sdf.ValueTypeNames.Float3Array, Sdf.VariabilityVarying
        )
        for t, value in samples.items():
            if t is None:
                spec.default = value
            else:
                layer.SetTimeSample(spec.path, float(t), value)
        hinted.append(str(prim.GetPath()))
    repairs = repair_known_issues(layer, stage) if repair else []
    return {"extents_hint": hinted, "repairs": repairs, "deinstanced": deinstanced}


def deinstance_baked(layer: Sdf.Layer, stage) -> list[str]:
    """Make non-instanceable (``instanceable = false``, in ``layer``) every native instance of ``stage`` that holds a
    mesh ``layer`` bakes (authors ``primvars:ao`` on): opinions at paths inside an instance are ignored while it
    stays instanceable.

    Returns:
        The instances' paths, sorted.
    """
    from warp_ao.usd.reader import enclosing_instances

    prim_paths: list[Sdf.Path] = []

    def visit(path: Sdf.Path) -> None:
        if path.IsPropertyPath() and path.name == "primvars:ao":
            prim_paths.append(path.GetPrimPath())

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    instances = set()
    for path in prim_paths:
        prim = stage.GetPrimAtPath(path)
        if prim and prim.IsInstanceProxy():
            instances.update(enclosing_instances(prim))
    for path in sorted(instances):
        Sdf.CreatePrimInLayer(layer, path).instanceable = False
    return sorted(instances)

"""Checking baked outputs: every registered ``UsdValidation`` validator, primvar lengths, and known asset repairs.

* :func:`validate_stage` runs all validators that the installed USD registers (UsdGeom, UsdSkel, UsdShade,
  UsdUtils, ...) on the composed stage and returns their error-level messages.
* :func:`check_primvar_lengths` checks what the validators do not: that every primvar's value (or index) count
  matches its interpolation at every time sample.
* :func:`repair_known_issues` authors overs in an output layer for asset errors that a stronger layer can fix.
  The one it knows: a shader input that its Sdr definition declares ``string`` but the asset authors as ``token``
  (``UsdPrimvarReader_*.inputs:varname`` in usdzconvert exports such as CesiumMan). A stronger ``string``
  opinion on the same attribute does not fix it: the composed type becomes string, but the AttributeTypeMismatch
  validator then reports the weaker ``token`` spec. So the reader is deactivated and replaced by an equivalent
  sibling with the right type, and connections to it are redirected; the material and its bindings are untouched.
"""

from __future__ import annotations

import os

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdValidation

from warp_ao.usd.reader import open_stage

#: Interpolations whose element count is the mesh's point count.
_PER_POINT = (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying)


def validate_stage(path: str | os.PathLike, *, include_warnings: bool = False) -> list[str]:
    """Run every registered ``UsdValidation`` validator on the composed stage at ``path``.

    Args:
        path: A USD file (a baked output composes its input through its sublayer).
        include_warnings: Also return warning-level messages.

    Returns:
        One line per error, ``"<validator>: <message>"``, sorted; empty when the stage validates.

    Raises:
        InputError: The file cannot be opened.
    """
    stage = open_stage(path)
    return validate_opened_stage(stage, include_warnings=include_warnings)


def validate_opened_stage(stage: Usd.Stage, *, include_warnings: bool = False) -> list[str]:
    """:func:`validate_stage` on a stage that is already open."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    wanted = {UsdValidation.ValidationErrorType.Error}
    if include_warnings:
        wanted.add(UsdValidation.ValidationErrorType.Warn)
    lines = []
    for error in errors:
        if error.GetType() not in wanted:
            continue
        validator = error.GetValidator()
        name = validator.GetMetadata().name if validator is not None else error.GetName()
        lines.append(f"{name}: {error.GetMessage()}")
    return sorted(lines)


def _expected_elements(interpolation: str, points: int, faces: int, corners: int) -> int | None:
    if interpolation == UsdGeom.Tokens.constant:
        return 1
    if interpolation == UsdGeom.Tokens.uniform:
        return faces
    if interpolation in _PER_POINT:
        return points
    if interpolation == UsdGeom.Tokens.faceVarying:
        return corners
    return None


def check_primvar_lengths(path: str | os.PathLike, *, all_layers: bool = False) -> list[str]:
    """Check every mesh primvar's length against its interpolation at every time sample.

    Expected element counts: ``constant`` 1, ``uniform`` the face count, ``vertex``/``varying`` the point count,
    ``faceVarying`` ``sum(faceVertexCounts)``; a value array holds ``elements * elementSize`` entries, or for an
    indexed primvar the indices do and every index must address a whole element of the values.

    Args:
        path: A USD file.
        all_layers: Check every primvar of the composed stage; by default only those the root layer authors
            (what a bake wrote), at the root layer's time samples.

    Returns:
        One line per problem (mesh, primvar, time, counts); empty when all lengths match.

    Raises:
        InputError: The file cannot be opened.
    """
    stage = open_stage(path)
    layer = stage.GetRootLayer()
    problems: list[str] = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        for primvar in UsdGeom.PrimvarsAPI(prim).GetAuthoredPrimvars():
            attr = primvar.GetAttr()
            if all_layers:
                times = set(attr.GetTimeSamples())
                indices_attr = primvar.GetIndicesAttr()
                if indices_attr:
                    times |= set(indices_attr.GetTimeSamples())
                has_default = not times
            else:
                paths = [attr.GetPath(), attr.GetPath().ReplaceName(attr.GetName() + ":indices")]
                specs = [layer.GetAttributeAtPath(p) for p in paths]
                if not any(specs):
                    continue
                times = set()
                for p in paths:
                    times |= set(layer.ListTimeSamplesForPath(p))
                has_default = any(s is not None and s.HasDefaultValue() for s in specs) or not times
            codes = [Usd.TimeCode(t) for t in sorted(times)]
            if has_default:
                codes.insert(0, Usd.TimeCode.Default())
            for code in codes:
                problem = _check_primvar(mesh, primvar, code)
                if problem:
                    problems.append(problem)
    return problems


def _check_primvar(mesh: UsdGeom.Mesh, primvar: UsdGeom.Primvar, code: Usd.TimeCode) -> str | None:
    name = f"{mesh.GetPath()}.{primvar.GetAttr().GetName()}"
    when = "default" if code.IsDefault() else f"time {code.GetValue():g}"
    value = primvar.Get(code)
    if value is None:
        return None
    interpolation = str(primvar.GetInterpolation())
    element_size = max(1, int(primvar.GetElementSize()))
    points = mesh.GetPointsAttr().Get(code)
    counts = mesh.GetFaceVertexCountsAttr().Get(code)
    point_count = len(points) if points is not None else 0
    counts = np.asarray(counts if counts is not None else [], dtype=np.int64)
    expected = _expected_elements(interpolation, point_count, len(counts), int(counts.sum()))
    if expected is None:
        return f"{name} at {when}: unknown interpolation {interpolation!r}"
    if not primvar.GetTypeName().isArray:
        if interpolation == UsdGeom.Tokens.constant and element_size == 1:
            return None
        return f"{name} at {when}: a single value with {interpolation} interpolation, expected an array"
    size = len(value)
    indices = primvar.GetIndices(code) if primvar.IsIndexed() else None
    if indices is None:
        if size != expected * element_size:
            return (
                f"{name} at {when}: {size} values, expected {expected * element_size} "
                f"({interpolation}, {_what(interpolation, expected)}, elementSize {element_size})"
            )
        return None
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) != expected * element_size:
        return (
            f"{name} at {when}: {len(indices)} indices, expected {expected * element_size} "
            f"({interpolation}, {_what(interpolation, expected)}, elementSize {element_size})"
        )
    if len(indices) and (indices.min() < 0 or indices.max() >= size):
        return f"{name} at {when}: indices in [{indices.min()}, {indices.max()}] but there are {size} values"
    return None


def _what(interpolation: str, count: int) -> str:
    if interpolation == UsdGeom.Tokens.uniform:
        return f"{count} faces"
    if interpolation in _PER_POINT:
        return f"{count} points"
    if interpolation == UsdGeom.Tokens.faceVarying:
        return f"{count} face vertices"
    return "one element"


def _expected_input_type(shader: UsdShade.Shader, input_name: str):
    """The Sdf value type that the shader's Sdr definition declares for an input, or None when unknown."""
    from pxr import Sdr

    shader_id = shader.GetShaderId()
    if not shader_id:
        return None
    node = Sdr.Registry().GetShaderNodeByIdentifier(shader_id)
    if not node:
        return None
    prop = node.GetShaderInput(input_name)
    if not prop:
        return None
    return prop.GetTypeAsSdfType().GetSdfType()


def _string_token_mismatches(shader: UsdShade.Shader) -> list[tuple[UsdShade.Input, Sdf.ValueTypeName]]:
    """Inputs authored as token where the definition says string, or the other way round."""
    swaps = {Sdf.ValueTypeNames.Token: Sdf.ValueTypeNames.String, Sdf.ValueTypeNames.String: Sdf.ValueTypeNames.Token}
    found = []
    for shader_input in shader.GetInputs(onlyAuthored=True):
        authored = shader_input.GetTypeName()
        if authored not in swaps:
            continue
        expected = _expected_input_type(shader, str(shader_input.GetBaseName()))
        if expected is not None and expected == swaps[authored]:
            found.append((shader_input, expected))
    return found


def _unique_sibling(stage: Usd.Stage, path: Sdf.Path, suffix: str) -> Sdf.Path:
    candidate = path.ReplaceName(f"{path.name}_{suffix}")
    n = 1
    while stage.GetPrimAtPath(candidate):
        n += 1
        candidate = path.ReplaceName(f"{path.name}_{suffix}{n}")
    return candidate


def _copy_attribute(prim_spec: Sdf.PrimSpec, attr: Usd.Attribute, type_name: Sdf.ValueTypeName) -> None:
    """Author ``attr``'s composed default, time samples and connections on ``prim_spec`` as ``type_name``
    (token and string values are both Python ``str``, so they carry over unchanged)."""
    spec = Sdf.AttributeSpec(prim_spec, attr.GetName(), type_name, attr.GetVariability())
    default = attr.Get(Usd.TimeCode.Default())
    if default is not None:
        spec.default = default
    for t in attr.GetTimeSamples():
        prim_spec.layer.SetTimeSample(spec.path, t, attr.Get(Usd.TimeCode(t)))
    connections = attr.GetConnections()
    if connections:
        spec.connectionPathList.explicitItems = list(connections)


def repair_known_issues(layer: Sdf.Layer, stage: Usd.Stage, *, suffix: str = "warp_ao") -> list[str]:
    """Author overs in ``layer`` that fix validation errors of the asset that a stronger layer can fix.

    Shader inputs authored as ``token`` where the shader's Sdr definition says ``string`` (or the other way
    round): the shader is deactivated and an equivalent sibling ``<name>_<suffix>`` is defined with the corrected
    input types and the same values and connections, and every connection on the stage to the original shader's
    outputs is redirected to it. Shaders with children, instance proxies and shaders the layer cannot address are
    left alone.

    Args:
        layer: The output layer; it must sublayer (or reference at the same paths) the stage's content.
        stage: The composed stage whose shaders are inspected (the input, or the output being written).
        suffix: Name suffix of the replacement shaders.

    Returns:
        One line per repair made (empty when nothing needed repair).
    """
    repairs: list[str] = []
    replaced: dict[Sdf.Path, Sdf.Path] = {}
    for prim in stage.Traverse():
        if not prim.IsA(UsdShade.Shader) or prim.IsInstanceProxy() or prim.GetChildren():
            continue
        shader = UsdShade.Shader(prim)
        mismatches = _string_token_mismatches(shader)
        if not mismatches:
            continue
        fixed = {m[0].GetAttr().GetName(): m[1] for m in mismatches}
        new_path = _unique_sibling(stage, prim.GetPath(), suffix)
        parent = Sdf.CreatePrimInLayer(layer, new_path.GetParentPath())
        new_spec = Sdf.PrimSpec(parent, new_path.name, Sdf.SpecifierDef, prim.GetTypeName())
        schemas = prim.GetAppliedSchemas()
        if schemas:
            new_spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=list(schemas)))
        for attr in prim.GetAuthoredAttributes():
            _copy_attribute(new_spec, attr, fixed.get(attr.GetName(), attr.GetTypeName()))
        old_spec = Sdf.CreatePrimInLayer(layer, prim.GetPath())
        old_spec.active = False
        replaced[prim.GetPath()] = new_path
        names = ", ".join(f"{name} ({t})" for name, t in sorted((k, str(v)) for k, v in fixed.items()))
        repairs.append(f"{prim.GetPath()}: replaced by {new_path} with {names}")
    if replaced:
        _redirect_connections(layer, stage, replaced)
    return repairs


def _redirect_connections(layer: Sdf.Layer, stage: Usd.Stage, replaced: dict[Sdf.Path, Sdf.Path]) -> None:
    """Author explicit connection lists in ``layer`` wherever a connection targets a replaced shader."""
    for prim in stage.Traverse():
        if prim.GetPath() in replaced or prim.IsInstanceProxy():
            continue
        for attr in prim.GetAttributes():
            connections = attr.GetConnections()
            if not connections or not any(c.GetPrimPath() in replaced for c in connections):
                continue
            targets = [
                c.ReplacePrefix(c.GetPrimPath(), replaced[c.GetPrimPath()]) if c.GetPrimPath() in replaced else c
                for c in connections
            ]
            prim_spec = Sdf.CreatePrimInLayer(layer, prim.GetPath())
            spec = layer.GetAttributeAtPath(attr.GetPath())
            if spec is None:
                # Same type and variability as the composed attribute, or AttributeTypeMismatch would fire.
                spec = Sdf.AttributeSpec(prim_spec, attr.GetName(), attr.GetTypeName(), attr.GetVariability())
            spec.connectionPathList.explicitItems = targets

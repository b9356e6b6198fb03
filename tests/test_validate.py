"""Baked outputs validate: every registered UsdValidation validator, primvar lengths, and the asset repair."""

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdSkel, Vt

import warp_ao
from warp_ao.scenes.demo import write_demo
from warp_ao.usd.validate import check_primvar_lengths, repair_known_issues, validate_stage

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CHARACTERS = SHARED / "assets" / "characters"
CHARACTER_NAMES = ("CesiumMan", "RiggedFigure", "RiggedSimple")
#: The one error of CesiumMan.usdz itself (usdzconvert authors the primvar reader's varname as a token).
CESIUM_VARNAME_ERROR = (
    "usdShadeValidators:ShaderSdrCompliance: Incorrect type for "
    "/CesiumMan/Materials/Cesium_Man_effect/uvReader_st.inputs:varname. Expected 'string'; got 'token'."
)


@pytest.fixture(scope="module")
def demo_bake(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("validate")
    demo = write_demo(folder / "demo.usda", frames=3, detail=0.5)
    out = folder / "demo.baked.usda"
    warp_ao.bake(demo, out)
    return out


def test_demo_output_validates(demo_bake):
    assert validate_stage(demo_bake) == []
    assert check_primvar_lengths(demo_bake) == []
    assert check_primvar_lengths(demo_bake, all_layers=True) == []


def _character(name: str) -> Path:
    path = CHARACTERS / f"{name}.usdz"
    if not path.exists():
        pytest.skip(f"{path} is absent (../shared ships with CI only)")
    return path


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_character_output_validates(tmp_path, name):
    """The baker repairs the asset's own error (CesiumMan's token varname) in its layer: 0 errors, nothing added."""
    source = _character(name)
    out = tmp_path / f"{name}.baked.usdc"
    warp_ao.bake(source, out, frames="1:3")
    input_errors = validate_stage(source)
    assert input_errors == ([CESIUM_VARNAME_ERROR] if name == "CesiumMan" else [])
    assert validate_stage(out) == []
    assert check_primvar_lengths(out) == []
    recorded = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
    assert len(recorded["repairs"]) == len(input_errors)
    # Nothing left to repair on the output.
    assert repair_known_issues(Sdf.Layer.CreateAnonymous(), Usd.Stage.Open(str(out))) == []


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_skinned_extents_hint_bounds_the_deformed_points(tmp_path, name):
    """Each SkelRoot gets an extentsHint sample per frame that bounds the skinned points we baked."""
    from warp_ao.frames import FrameBaker
    from warp_ao.usd.reader import StageReader

    source = _character(name)
    out = tmp_path / f"{name}.baked.usdc"
    warp_ao.bake(source, out, frames="1:3")
    stage = Usd.Stage.Open(str(out))
    roots = [p for p in stage.Traverse() if p.IsA(UsdSkel.Root)]
    assert roots, "the characters are UsdSkel assets"
    reader = StageReader(source)
    baker = FrameBaker(reader.scene, workers=1)
    for t in (1.0, 2.0, 3.0):
        baker.frame(reader.pose(t))
        world = baker.geometry.host_points().astype(np.float64) + baker.geometry.origin
        cache = UsdGeom.XformCache(Usd.TimeCode(t))
        for root in roots:
            hint = UsdGeom.ModelAPI(root).GetExtentsHintAttr()
            assert hint.GetNumTimeSamples() == 3
            low, high = (np.array(v, dtype=np.float64) for v in hint.Get(Usd.TimeCode(t))[:2])
            to_local = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(root), dtype=np.float64))
            local = world @ to_local[:3, :3] + to_local[3, :3]
            size = np.linalg.norm(high - low)
            assert (local >= low - 1e-4 * size).all() and (local <= high + 1e-4 * size).all(), (name, t)
            # Tight: the box is the points' own bounds, within a few per cent.
            np.testing.assert_allclose(local.min(axis=0), low, atol=0.02 * size)
            np.testing.assert_allclose(local.max(axis=0), high, atol=0.02 * size)
    baker.close()


# --- The asset's token varname: what an over can and cannot fix --------------------------------------------------


def _shader_network(path: Path, *, varname_type=Sdf.ValueTypeNames.Token) -> Path:
    """A textured material whose UsdPrimvarReader_float2 authors ``inputs:varname`` with ``varname_type``."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/Root/Quad")
    mesh.CreatePointsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(1, 1, 0), Gf.Vec3f(0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    mesh.CreateExtentAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 1, 0)])
    material = UsdShade.Material.Define(stage, "/Root/Material")
    surface = UsdShade.Shader.Define(stage, "/Root/Material/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, "/Root/Material/Reader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", varname_type).Set("st")
    reader_out = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    texture = UsdShade.Shader.Define(stage, "/Root/Material/Texture")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader_out)
    rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return path


def _over_layer(path: Path, source: Path) -> Sdf.Layer:
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths.append(source.name)
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
    layer.defaultPrim = "Root"
    return layer


def test_token_varname_is_an_error_and_string_is_not(tmp_path):
    bad = validate_stage(_shader_network(tmp_path / "token.usda"))
    assert len(bad) == 1 and "ShaderSdrCompliance" in bad[0] and "inputs:varname" in bad[0]
    assert validate_stage(_shader_network(tmp_path / "string.usda", varname_type=Sdf.ValueTypeNames.String)) == []


def test_string_over_does_not_fix_the_token_varname(tmp_path):
    """A stronger ``string`` opinion makes the composed type string, but the weaker ``token`` spec then trips
    the AttributeTypeMismatch validator: an over on the same attribute cannot fix the asset."""
    source = _shader_network(tmp_path / "asset.usda")
    layer = _over_layer(tmp_path / "over.usda", source)
    prim = Sdf.CreatePrimInLayer(layer, "/Root/Material/Reader")
    Sdf.AttributeSpec(prim, "inputs:varname", Sdf.ValueTypeNames.String).default = "st"
    layer.Save()
    stage = Usd.Stage.Open(str(tmp_path / "over.usda"))
    assert stage.GetAttributeAtPath("/Root/Material/Reader.inputs:varname").GetTypeName() == Sdf.ValueTypeNames.String
    errors = validate_stage(tmp_path / "over.usda")
    assert len(errors) == 1 and errors[0].startswith("usdValidation:AttributeTypeMismatch"), errors


def test_repair_replaces_the_reader(tmp_path):
    source = _shader_network(tmp_path / "asset.usda")
    layer = _over_layer(tmp_path / "repaired.usda", source)
    repairs = repair_known_issues(layer, Usd.Stage.Open(str(source)))
    assert repairs == ["/Root/Material/Reader: replaced by /Root/Material/Reader_warp_ao with inputs:varname (string)"]
    layer.Save()
    assert validate_stage(tmp_path / "repaired.usda") == []
    stage = Usd.Stage.Open(str(tmp_path / "repaired.usda"))
    assert not stage.GetPrimAtPath("/Root/Material/Reader").IsActive()
    reader = UsdShade.Shader(stage.GetPrimAtPath("/Root/Material/Reader_warp_ao"))
    assert reader.GetShaderId() == "UsdPrimvarReader_float2"
    assert reader.GetInput("varname").Get() == "st"
    texture = UsdShade.Shader(stage.GetPrimAtPath("/Root/Material/Texture"))
    sources, invalid = texture.GetInput("st").GetConnectedSources()
    assert not invalid and [str(s.source.GetPath()) for s in sources] == ["/Root/Material/Reader_warp_ao"]
    # The material and its binding are untouched.
    mesh = stage.GetPrimAtPath("/Root/Quad")
    bound, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert str(bound.GetPath()) == "/Root/Material"
    # Nothing left to repair.
    assert repair_known_issues(Sdf.Layer.CreateAnonymous(), stage) == []


# --- Primvar lengths ------------------------------------------------------------------------------------------

# A 3x1 strip of quads: 8 points, 3 faces, 12 face vertices.
_POINTS = [Gf.Vec3f(x, y, 0) for y in (0, 1) for x in range(4)]
_COUNTS = [4, 4, 4]
_INDICES = [0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6]


def _strip(path: Path) -> Path:
    stage = Usd.Stage.CreateNew(str(path))
    mesh = UsdGeom.Mesh.Define(stage, "/Strip")
    mesh.CreatePointsAttr(_POINTS)
    mesh.CreateFaceVertexCountsAttr(_COUNTS)
    mesh.CreateFaceVertexIndicesAttr(_INDICES)
    stage.GetRootLayer().Save()
    return path


# (interpolation, element size, value count, indices or None, problem expected)
PRIMVAR_CASES = [
    ("vertex", 1, 8, None, False),
    ("vertex", 1, 7, None, True),
    ("varying", 1, 9, None, True),
    ("vertex", 2, 16, None, False),
    ("vertex", 2, 8, None, True),
    ("faceVarying", 1, 12, None, False),
    ("faceVarying", 1, 8, None, True),
    ("uniform", 1, 3, None, False),
    ("uniform", 1, 4, None, True),
    ("constant", 1, 1, None, False),
    ("constant", 1, 3, None, True),
    ("constant", 3, 3, None, False),
    ("vertex", 1, 2, [0, 1, 0, 1, 0, 1, 0, 1], False),
    ("vertex", 1, 2, [0, 1, 0, 1, 0, 1, 0], True),
    ("vertex", 1, 2, [0, 1, 0, 1, 0, 1, 0, 2], True),
    ("faceVarying", 1, 4, [0, 1, 2, 3] * 3, False),
    ("uniform", 1, 1, [0, 0], True),
]


@pytest.mark.parametrize(("interpolation", "element_size", "count", "indices", "problem"), PRIMVAR_CASES)
def test_primvar_lengths(tmp_path, interpolation, element_size, count, indices, problem):
    base = _strip(tmp_path / "strip.usda")
    stage = Usd.Stage.CreateNew(str(tmp_path / "baked.usda"))
    stage.GetRootLayer().subLayerPaths.append(base.name)
    api = UsdGeom.PrimvarsAPI(stage.OverridePrim("/Strip"))
    primvar = api.CreatePrimvar("test", Sdf.ValueTypeNames.FloatArray, interpolation, element_size)
    primvar.Set(Vt.FloatArray.FromNumpy(np.linspace(0, 1, count, dtype=np.float32)), Usd.TimeCode(1))
    if indices is not None:
        primvar.SetIndices(Vt.IntArray(indices), Usd.TimeCode(1))
    stage.GetRootLayer().Save()
    problems = check_primvar_lengths(tmp_path / "baked.usda")
    assert bool(problems) == problem, problems
    if problem:
        assert len(problems) == 1 and "/Strip.primvars:test at time 1" in problems[0]


def test_primvar_length_checked_at_every_time_sample(tmp_path):
    base = _strip(tmp_path / "strip.usda")
    stage = Usd.Stage.CreateNew(str(tmp_path / "baked.usda"))
    stage.GetRootLayer().subLayerPaths.append(base.name)
    primvar = UsdGeom.PrimvarsAPI(stage.OverridePrim("/Strip")).CreatePrimvar(
        "ao", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex
    )
    for t in (1, 2, 3, 4):
        primvar.Set(Vt.FloatArray([0.5] * (7 if t == 3 else 8)), Usd.TimeCode(t))
    stage.GetRootLayer().Save()
    problems = check_primvar_lengths(tmp_path / "baked.usda")
    assert problems == ["/Strip.primvars:ao at time 3: 7 values, expected 8 (vertex, 8 points, elementSize 1)"]


def test_primvar_lengths_of_the_input_only_with_all_layers(tmp_path):
    base = _strip(tmp_path / "strip.usda")
    stage = Usd.Stage.Open(str(base))
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/Strip")).CreatePrimvar(
        "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
    ).Set(Vt.Vec2fArray([Gf.Vec2f(0, 0)] * 11))
    stage.GetRootLayer().Save()
    over = Usd.Stage.CreateNew(str(tmp_path / "baked.usda"))
    over.GetRootLayer().subLayerPaths.append(base.name)
    over.GetRootLayer().Save()
    assert check_primvar_lengths(tmp_path / "baked.usda") == [], "the root layer authors no primvar"
    problems = check_primvar_lengths(tmp_path / "baked.usda", all_layers=True)
    assert problems == [
        "/Strip.primvars:st at default: 11 values, expected 12 (faceVarying, 12 face vertices, elementSize 1)"
    ]


def test_no_repair_leaves_the_asset_error(tmp_path):
    """``repair=False`` (``--no-repair``) leaves the asset's shaders alone: CesiumMan's own error remains."""
    source = _character("CesiumMan")
    out = tmp_path / "unrepaired.usdc"
    warp_ao.bake(source, out, frames="1:2", repair=False)
    assert validate_stage(out) == [CESIUM_VARNAME_ERROR]
    assert json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])["repairs"] == []

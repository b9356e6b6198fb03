"""Native USD instancing: meshes inside instances (instance proxies) occlude, and ``--deinstance`` bakes them.

Each case bakes one stage twice, once with some prims instanceable and once with none, and compares the composed
results: every mesh sees the same occluders at the same places, so the values must be the same to the bit.
"""

import json

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom

import warp_ao
from warp_ao.cli import main
from warp_ao.scenes import primitives
from warp_ao.scenes.failures import write_near_contact

PILLARS = [(0.5, 0.0), (-0.5, 0.0), (0.0, 0.5)]  # exact in float32, as PointInstancer positions are


def ground_stage(path, *, end: int = 1, cells: int = 12):
    """A new y-up stage (time codes 1..end) with /World, its default prim, and a 2 x 2 ground of cells x cells."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(end)
    UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    primitives.define_mesh(stage, "/World/Ground", *primitives.grid_plane(2.0, cells))
    return stage


def write_pillars(path, *, instanceable: bool = False, point_instancer: bool = False):
    """A ground plane and three pillars: copies of one class prim's box, native instances of it, or the instances of
    a PointInstancer whose prototype is that box."""
    stage = ground_stage(path)
    pillar = primitives.box((0.25, 1.5, 0.25), (0.0, 0.75, 0.0), subdivisions=2)
    if point_instancer:
        instancer = UsdGeom.PointInstancer.Define(stage, "/World/Pillars")
        UsdGeom.Xform.Define(stage, "/World/Pillars/Prototypes/Pillar")
        primitives.define_mesh(stage, "/World/Pillars/Prototypes/Pillar/Geom", *pillar)
        instancer.CreatePrototypesRel().SetTargets(["/World/Pillars/Prototypes/Pillar"])
        instancer.CreateProtoIndicesAttr([0] * len(PILLARS))
        instancer.CreatePositionsAttr([Gf.Vec3f(x, 0.0, z) for x, z in PILLARS])
    else:
        stage.CreateClassPrim("/_Pillar")  # abstract: only its instances take part
        primitives.define_mesh(stage, "/_Pillar/Geom", *pillar)
        for k, (x, z) in enumerate(PILLARS):
            placed = UsdGeom.Xform.Define(stage, f"/World/Pillar{k}")
            placed.GetPrim().GetInherits().AddInherit("/_Pillar")
            placed.AddTranslateOp().Set(Gf.Vec3d(x, 0.0, z))
            placed.GetPrim().SetInstanceable(instanceable)
    stage.GetRootLayer().Save()
    return path


def write_pair(path, source, *, instanceable: bool):
    """Two references to one skinned figure side by side; the second instanceable (or not)."""
    stage = Usd.Stage.CreateNew(str(path))
    reference = Usd.Stage.Open(str(source))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(reference))
    stage.SetStartTimeCode(reference.GetStartTimeCode())
    stage.SetEndTimeCode(reference.GetEndTimeCode())
    stage.SetTimeCodesPerSecond(reference.GetTimeCodesPerSecond())
    UsdGeom.Xform.Define(stage, "/Shot")
    for k, name in enumerate(["A", "B"]):
        figure = UsdGeom.Xform.Define(stage, f"/Shot/{name}")
        figure.GetPrim().GetReferences().AddReference(str(source))
        figure.AddTranslateOp().Set(Gf.Vec3d(0.6 * k, 0.0, 0.15 * k))
        figure.GetPrim().SetInstanceable(instanceable and k == 1)
    stage.GetRootLayer().Save()
    return path


def baked(path) -> dict[str, dict[float, np.ndarray]]:
    """``primvars:ao`` of every prim of the composed output that has it, by time."""
    stage = Usd.Stage.Open(str(path))
    values = {}
    for prim in stage.Traverse():
        attribute = prim.GetAttribute("primvars:ao")
        if attribute and attribute.HasValue():
            times = attribute.GetTimeSamples() or [Usd.TimeCode.Default()]
            values[str(prim.GetPath())] = {
                float(t) if not isinstance(t, Usd.TimeCode) else -1.0: np.asarray(attribute.Get(t)) for t in times
            }
    return values


def assert_same(got, expected, paths):
    assert sorted(got) == sorted(paths)
    for path in paths:
        assert sorted(got[path]) == sorted(expected[path]), path
        for t in expected[path]:
            np.testing.assert_array_equal(got[path][t], expected[path][t], err_msg=f"{path} at {t}")


@pytest.fixture(scope="module")
def pillars(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pillars")
    flat = write_pillars(folder / "flat.usda")
    out = folder / "flat_ao.usda"
    warp_ao.bake(flat, out, workers=1)
    return write_pillars(folder / "instanced.usda", instanceable=True), baked(out)


def test_instanced_meshes_occlude_without_being_baked(pillars, tmp_path):
    """Without ``deinstance`` the pillars' proxies shadow the ground exactly as real pillars do; they are not baked,
    and the output authors nothing inside an instance."""
    instanced, flat = pillars
    before = instanced.read_bytes()
    out = tmp_path / "ao.usda"
    summary = warp_ao.bake(instanced, out, workers=1)
    assert summary.mesh_count == 1 and summary.occluding_only == 3
    assert "3 meshes inside instances occluded only (--deinstance bakes them)" in summary.line()
    assert summary.element_count == sum(len(v[-1.0]) for v in flat.values()), "every mesh is an element source"
    assert_same(baked(out), flat, ["/World/Ground"])
    # The pillars do shadow: alone the ground would be open (1) everywhere; the vertices they stand on are shut.
    ground = flat["/World/Ground"][-1.0]
    assert ground.mean() < 0.93 and ground.min() < 0.05, (ground.mean(), ground.min())
    layer = Sdf.Layer.FindOrOpen(str(out))
    assert not layer.GetPrimAtPath("/World/Pillar0"), "no opinion inside (or on) an instance"
    assert json.loads(layer.customLayerData["warp_ao"])["deinstanced"] == []
    assert instanced.read_bytes() == before


def test_deinstance_bakes_the_instances(pillars, tmp_path, capsys):
    """With ``--deinstance`` every mesh is baked, to the same values as the scene without instancing, and the output
    makes the pillars non-instanceable so that their primvars count."""
    instanced, flat = pillars
    out = tmp_path / "ao.usdc"
    assert main(["bake", str(instanced), "-o", str(out), "--deinstance", "--workers", "1"]) == 0
    assert "occluded only" not in capsys.readouterr().out
    assert_same(baked(out), flat, sorted(flat))
    stage = Usd.Stage.Open(str(out))
    assert not any(stage.GetPrimAtPath(f"/World/Pillar{k}").IsInstance() for k in range(3))
    recorded = json.loads(Sdf.Layer.FindOrOpen(str(out)).customLayerData["warp_ao"])
    assert recorded["deinstance"] is True
    assert recorded["deinstanced"] == ["/World/Pillar0", "/World/Pillar1", "/World/Pillar2"]


def test_deinstance_through_farm_chunks(pillars, tmp_path):
    """Chunk layers stitched into one output de-instance as the serial bake does."""
    instanced, flat = pillars
    chunks = tmp_path / "chunks"
    assert main(["bake", str(instanced), "--chunk-output", str(chunks), "--deinstance", "--quiet"]) == 0
    out = tmp_path / "stitched.usda"
    assert main(["stitch", str(chunks), "-o", str(out), "--quiet"]) == 0
    assert_same(baked(out), flat, sorted(flat))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--mesh", "/World/Pillar1"], "the meshes at or below /World/Pillar1 are inside native instances"),
        (["--mesh", "/World/Pillar1/Geom"], "(/World/Pillar1), which cannot take primvars: pass --deinstance"),
    ],
)
def test_naming_an_instanced_mesh_needs_deinstance(pillars, tmp_path, capsys, extra, message):
    instanced, _ = pillars
    out = tmp_path / "ao.usda"
    assert main(["bake", str(instanced), "-o", str(out), *extra]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not list(tmp_path.iterdir()), "no file left behind"


def test_a_stage_of_instances_only_needs_deinstance(tmp_path, capsys):
    src = write_pillars(tmp_path / "instanced.usda", instanceable=True)
    stage = Usd.Stage.Open(str(src))
    stage.RemovePrim("/World/Ground")
    stage.Save()
    stage = None
    assert main(["bake", str(src), "-o", str(tmp_path / "ao.usda")]) == 1
    err = capsys.readouterr().err
    assert "are inside native instances (/World/Pillar0, /World/Pillar1, /World/Pillar2)" in err
    assert main(["bake", str(src), "-o", str(tmp_path / "ao.usda"), "--deinstance", "--quiet"]) == 0
    assert main(["info", str(src)]) == 0
    assert "inside instance /World/Pillar2 (occludes; baked with --deinstance)" in capsys.readouterr().out


@pytest.mark.parametrize("deinstance", [False, True])
def test_skinned_instances_are_skinned_in_place(tmp_path, deinstance):
    """A skinned figure inside an instance is posed by its own skeleton at the instance's place (UsdSkel's skeleton
    query is the prototype's, which sits nowhere): the same values as a figure that is not instanced."""
    figure = write_near_contact(tmp_path / "figure.usda", frames=3, detail=0.5)
    flat_out, out = tmp_path / "flat_ao.usdc", tmp_path / "ao.usdc"
    warp_ao.bake(write_pair(tmp_path / "flat.usda", figure, instanceable=False), flat_out, workers=1)
    summary = warp_ao.bake(
        write_pair(tmp_path / "pair.usda", figure, instanceable=True), out, deinstance=deinstance, workers=1
    )
    flat = baked(flat_out)
    paths = sorted(p for p in flat if deinstance or p.startswith("/Shot/A/"))
    assert len(paths) == (8 if deinstance else 4)
    assert summary.occluding_only == (0 if deinstance else 4)
    assert_same(baked(out), flat, paths)
    # The figures shadow each other: without the second, the first is more open.
    alone_out = tmp_path / "alone_ao.usdc"
    warp_ao.bake(figure, alone_out, workers=1)
    alone = baked(alone_out)["/World/Figure/Torso"]
    assert np.mean(flat["/Shot/A/Figure/Torso"][2.0]) < np.mean(alone[2.0]) - 0.005


def test_point_instancer_instances_occlude(pillars, tmp_path, capsys):
    """A PointInstancer's instances shadow the ground as the same boxes placed by hand do (to the bit), its prototype
    occludes nowhere else (not at its own place in the hierarchy), and nothing of it is baked."""
    _, flat = pillars
    src = write_pillars(tmp_path / "instancer.usda", point_instancer=True)
    out = tmp_path / "ao.usda"
    summary = warp_ao.bake(src, out, workers=1)
    assert summary.mesh_count == 1
    assert summary.element_count == sum(len(v[-1.0]) for v in flat.values())
    assert_same(baked(out), flat, ["/World/Ground"])
    assert not Sdf.Layer.FindOrOpen(str(out)).GetPrimAtPath("/World/Pillars")
    assert main(["preview", str(out), "-o", str(tmp_path / "frame.png")]) == 0, "the preview draws the instances"
    assert main(["info", str(src)]) == 0
    listed = capsys.readouterr().out
    assert main(["bake", str(src), "-o", str(tmp_path / "x.usda"), "--mesh", "/World/Pillars/Prototypes"]) == 1
    err = capsys.readouterr().err
    assert "is inside PointInstancer /World/Pillars, whose instances occlude but cannot be baked" in err
    assert "PointInstancer /World/Pillars: 3 instances of 1 prototype meshes, 78 points, static" in listed
    assert "(the first of 3 instances; buried 0.0-0.0%)" in listed, "one hygiene line for the instances"


def test_point_instancer_follows_its_animation(tmp_path):
    """Time-sampled positions move the instances every frame: the ground under a pillar that rises off it opens."""
    src = write_pillars(tmp_path / "instancer.usda", point_instancer=True)
    stage = Usd.Stage.Open(str(src))
    stage.SetEndTimeCode(3)
    positions = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Pillars")).GetPositionsAttr()
    for t in (1, 2, 3):
        positions.Set([Gf.Vec3f(x, 0.5 * (t - 1), z) for x, z in PILLARS], t)
    stage.Save()
    stage = None
    out = tmp_path / "ao.usdc"
    warp_ao.bake(src, out, workers=1)
    ground = baked(out)["/World/Ground"]
    means = [float(ground[t].mean()) for t in (1.0, 2.0, 3.0)]
    assert means[0] < means[1] < means[2], means
    flat_out = tmp_path / "flat_ao.usdc"
    warp_ao.bake(write_pillars(tmp_path / "flat.usda"), flat_out, workers=1)
    np.testing.assert_array_equal(ground[1.0], baked(flat_out)["/World/Ground"][-1.0])


def write_nested_pillars(path, *, cycle: bool = False):
    """The three pillars of :func:`write_pillars` as instances of PointInstancers nested in the prototypes of an
    outer one: its instance 0 (at x = 0.5) holds an instancer of two pillars (at x = 0 and x = -1 in it), its instance
    1 one pillar (at z = 0.5). With ``cycle``, the pair's instancer also instances its own group."""
    stage = ground_stage(path)
    pillar = primitives.box((0.25, 1.5, 0.25), (0.0, 0.75, 0.0), subdivisions=2)
    outer = UsdGeom.PointInstancer.Define(stage, "/World/Rows")
    groups = []
    for name, positions in [("Pair", [(0.0, 0.0, 0.0), (-1.0, 0.0, 0.0)]), ("Single", [(0.0, 0.0, 0.5)])]:
        group = f"/World/Rows/Prototypes/{name}"
        UsdGeom.Xform.Define(stage, group)
        inner = UsdGeom.PointInstancer.Define(stage, f"{group}/Pillars")
        UsdGeom.Xform.Define(stage, f"{group}/Pillars/Prototypes/Pillar")
        primitives.define_mesh(stage, f"{group}/Pillars/Prototypes/Pillar/Geom", *pillar)
        looped = cycle and name == "Pair"
        inner.CreatePrototypesRel().SetTargets([f"{group}/Pillars/Prototypes/Pillar"] + ([group] if looped else []))
        inner.CreateProtoIndicesAttr([0] * len(positions) + ([1] if looped else []))
        inner.CreatePositionsAttr([Gf.Vec3f(*p) for p in positions] + ([Gf.Vec3f(0.0, 2.0, 0.0)] if looped else []))
        groups.append(group)
    outer.CreatePrototypesRel().SetTargets(groups)
    outer.CreateProtoIndicesAttr([0, 1])
    outer.CreatePositionsAttr([Gf.Vec3f(0.5, 0.0, 0.0), Gf.Vec3f(0.0)])
    stage.GetRootLayer().Save()
    return path


def test_nested_point_instancers_are_expanded(pillars, tmp_path, capsys):
    """Instancers inside an instancer's prototypes place their instances through both levels: the ground is shadowed
    as by the boxes placed by hand, to the bit; a prototype that instances itself is a one-line error."""
    _, flat = pillars
    src = write_nested_pillars(tmp_path / "nested.usda")
    out = tmp_path / "ao.usda"
    summary = warp_ao.bake(src, out, workers=1)
    assert summary.element_count == sum(len(v[-1.0]) for v in flat.values())
    assert_same(baked(out), flat, ["/World/Ground"])
    assert main(["info", str(src)]) == 0
    listed = capsys.readouterr().out
    assert "PointInstancer /World/Rows: 2 instances of 2 prototype meshes, 78 points, static" in listed, listed
    looped = write_nested_pillars(tmp_path / "cycle.usda", cycle=True)
    assert main(["bake", str(looped), "-o", str(tmp_path / "x.usda")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith(
        "PointInstancer /World/Rows/Prototypes/Pair/Pillars is nested inside its own prototypes: "
        "/World/Rows -> /World/Rows/Prototypes/Pair/Pillars -> /World/Rows/Prototypes/Pair/Pillars"
    ), err
    assert not (tmp_path / "x.usda").exists()


def hide_the_instancer(instancer):
    """Its own visibility: hidden on frame 2 only."""
    visibility = UsdGeom.Imageable(instancer).GetVisibilityAttr()
    for t, value in [(1, UsdGeom.Tokens.inherited), (2, UsdGeom.Tokens.invisible), (3, UsdGeom.Tokens.inherited)]:
        visibility.Set(value, t)


def hide_by_invisible_ids(instancer):
    """Time-sampled ``invisibleIds``: none hidden, then all three, then one."""
    instancer.CreateIdsAttr([10, 11, 12])
    invisible = instancer.CreateInvisibleIdsAttr()
    for t, ids in [(1, []), (2, [10, 11, 12]), (3, [11])]:
        invisible.Set(ids, t)


@pytest.mark.parametrize(
    "hide, third_frame", [(hide_the_instancer, "all shown"), (hide_by_invisible_ids, "one hidden")]
)
def test_hidden_point_instances_occlude_nothing(pillars, tmp_path, hide, third_frame):
    """Instances hidden on a frame, by the instancer's visibility or by ``invisibleIds``, leave the ground as open
    as no pillars; shown, they shadow it as the boxes placed by hand."""
    _, flat = pillars
    src = write_pillars(tmp_path / "instancer.usda", point_instancer=True)
    stage = Usd.Stage.Open(str(src))
    stage.SetEndTimeCode(3)
    hide(UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Pillars")))
    stage.Save()
    stage = None
    out = tmp_path / "ao.usdc"
    warp_ao.bake(src, out, workers=1)
    ground = baked(out)["/World/Ground"]
    np.testing.assert_allclose(ground[1.0], flat["/World/Ground"][-1.0], atol=1e-6)
    np.testing.assert_allclose(ground[2.0], 1.0, atol=1e-5, err_msg="every instance hidden: an open plane")
    if third_frame == "all shown":
        np.testing.assert_allclose(ground[3.0], ground[1.0], atol=1e-6)
    else:
        assert ground[1.0].mean() < ground[3.0].mean() < ground[2.0].mean(), "one of three hidden: in between"


def bake_nested_lift(tmp_path, lift_by: str) -> dict:
    """The nested pillars with the pair lifted 0.5 off the ground from frame 2 (by its instances' positions or by
    its instancer's own transform inside the outer prototype) and the single pillar hidden by ``invisibleIds`` on
    frame 3; the ground's baked values by frame."""
    src = write_nested_pillars(tmp_path / f"nested_{lift_by}.usda")
    stage = Usd.Stage.Open(str(src))
    stage.SetEndTimeCode(3)
    pair = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Rows/Prototypes/Pair/Pillars"))
    lift_op = pair.AddTranslateOp() if lift_by == "instancer-transform" else None
    for t, lift in [(1, 0.0), (2, 0.5), (3, 0.5)]:
        if lift_op is None:
            pair.GetPositionsAttr().Set([Gf.Vec3f(0.0, lift, 0.0), Gf.Vec3f(-1.0, lift, 0.0)], t)
        else:
            lift_op.Set(Gf.Vec3d(0.0, lift, 0.0), t)
    single = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Rows/Prototypes/Single/Pillars"))
    single.CreateIdsAttr([7])
    for t, ids in [(1, []), (2, []), (3, [7])]:
        single.CreateInvisibleIdsAttr().Set(ids, t)
    stage.Save()
    stage = None
    out = tmp_path / f"ao_{lift_by}.usdc"
    warp_ao.bake(src, out, workers=1)
    return baked(out)["/World/Ground"]


def test_nested_point_instancers_follow_their_animation(pillars, tmp_path):
    """A nested instancer's time-sampled positions, its own transform inside the outer prototype, and
    ``invisibleIds`` move and hide its instances frame by frame: frame 1 is the boxes placed by hand, the pair lifted
    off the ground on frame 2 opens it, and the single pillar hidden as well on frame 3 opens it further. Lifting by
    the positions or by the instancer's transform gives the same values to the bit."""
    _, flat = pillars
    grounds = {lift_by: bake_nested_lift(tmp_path, lift_by) for lift_by in ("positions", "instancer-transform")}
    for ground in grounds.values():
        np.testing.assert_array_equal(ground[1.0], flat["/World/Ground"][-1.0])
        means = [float(ground[t].mean()) for t in (1.0, 2.0, 3.0)]
        assert means[0] < means[1] < means[2] < 1.0, means
    for t in (1.0, 2.0, 3.0):
        np.testing.assert_array_equal(grounds["positions"][t], grounds["instancer-transform"][t], err_msg=f"{t}")


ARMS = [(0.5, 0.0), (-0.375, 0.25)]  # exact in float32, as PointInstancer positions are


def write_bending_arm(path):
    """A skinned two-joint arm standing on the spot (skeleton space = its SkelRoot's space) that bends its elbow
    90 degrees over 3 frames, so a bound-pose copy would stand straight where a posed one leans over."""
    from warp_ao.scenes.demo import _rot3
    from warp_ao.scenes.failures import Rig, blend_weights, capsule, write_skinned_stage

    rig = Rig()
    rig.add("shoulder", None, (0.0, 0.0, 0.0))
    rig.add("elbow", "shoulder", (0.0, 0.6, 0.0))
    arm, s = capsule((0.0, 0.05, 0.0), (0.0, 1.2, 0.0), 0.08, segments=12, spacing=0.06)
    ji, jw = blend_weights(s, [0, 1], (0.6,), 0.05)
    frame_locals = np.asarray([rig.locals({"elbow": _rot3((0, 0, 1), 45.0 * f)}) for f in range(3)])
    return write_skinned_stage(path, rig, frame_locals, {"Arm": dict(mesh=arm, joint_indices=ji, joint_weights=jw)})


def write_arms(path, arm, *, point_instancer: bool, slide: bool = False):
    """A ground and two copies of the skinned arm: two references placed by hand under an Xform /World/Arms, or the
    two instances of PointInstancer /World/Arms whose prototype references it. With ``slide``, /World/Arms moves
    along x frame by frame."""
    stage = ground_stage(path, end=3, cells=16)
    if point_instancer:
        instancer = UsdGeom.PointInstancer.Define(stage, "/World/Arms")
        UsdGeom.Xform.Define(stage, "/World/Arms/Prototypes")
        prototype = stage.DefinePrim("/World/Arms/Prototypes/Arm")
        prototype.GetReferences().AddReference(str(arm), "/World/Figure")
        instancer.CreatePrototypesRel().SetTargets([prototype.GetPath()])
        instancer.CreateProtoIndicesAttr([0] * len(ARMS))
        instancer.CreatePositionsAttr([Gf.Vec3f(x, 0.0, z) for x, z in ARMS])
    else:
        UsdGeom.Xform.Define(stage, "/World/Arms")
        for k, (x, z) in enumerate(ARMS):
            placed = UsdGeom.Xform.Define(stage, f"/World/Arms/Arm{k}")
            placed.AddTranslateOp().Set(Gf.Vec3d(x, 0.0, z))
            stage.DefinePrim(f"/World/Arms/Arm{k}/Figure").GetReferences().AddReference(str(arm), "/World/Figure")
    if slide:
        op = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Arms")).AddTranslateOp()
        for t in (1, 2, 3):
            op.Set(Gf.Vec3d(0.25 * (t - 1), 0.0, 0.0), t)
    stage.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("slide", [False, True], ids=["still", "sliding-instancer"])
def test_skinned_point_instancer_prototypes_are_posed(tmp_path, capsys, slide):
    """A skinned prototype is skinned every frame and each instance places the posed arm: the ground sees what the
    same arms referenced by hand cast, to the bit, frame by frame as the elbows bend (and the instancer slides),
    and not the bound pose."""
    arm = write_bending_arm(tmp_path / "arm.usda")
    results = {}
    for instanced in (False, True):
        src = write_arms(tmp_path / f"arms_{instanced}.usda", arm, point_instancer=instanced, slide=slide)
        out = tmp_path / f"ao_{instanced}.usdc"
        warp_ao.bake(src, out, workers=1, meshes=["/World/Ground"])
        results[instanced] = baked(out)["/World/Ground"]
    for t in (1.0, 2.0, 3.0):
        np.testing.assert_array_equal(results[True][t], results[False][t], err_msg=f"frame {t}")
    moved = np.abs(results[True][3.0] - results[True][1.0])
    assert moved.max() > 0.05, "the bent arms shadow other ground than the straight ones"
    assert main(["info", str(tmp_path / "arms_True.usda")]) == 0
    assert (
        "PointInstancer /World/Arms: 2 instances of 1 prototype meshes, 628 points, skinned" in capsys.readouterr().out
    )


def write_bobbing(path, *, point_instancer: bool):
    """Three boxes that rise off the ground by a transform inside their prototype (a Lift Xform animated under it):
    instances of a PointInstancer, or three hand-placed prims that inherit one class prim."""
    stage = ground_stage(path, end=3)
    box = primitives.box((0.25, 0.5, 0.25), (0.0, 0.25, 0.0), subdivisions=2)
    root = "/World/Bobs/Prototypes/Bob" if point_instancer else "/_Bob"
    if point_instancer:
        instancer = UsdGeom.PointInstancer.Define(stage, "/World/Bobs")
        instancer.CreatePrototypesRel().SetTargets([root])
        instancer.CreateProtoIndicesAttr([0] * len(PILLARS))
        instancer.CreatePositionsAttr([Gf.Vec3f(x, 0.0, z) for x, z in PILLARS])
        UsdGeom.Xform.Define(stage, root)
    else:
        stage.CreateClassPrim(root)
    lift = UsdGeom.Xform.Define(stage, f"{root}/Lift")
    op = lift.AddTranslateOp()
    for t in (1, 2, 3):
        op.Set(Gf.Vec3d(0.0, 0.3 * (t - 1), 0.0), t)
    primitives.define_mesh(stage, f"{root}/Lift/Geom", *box)
    if not point_instancer:
        for k, (x, z) in enumerate(PILLARS):
            placed = UsdGeom.Xform.Define(stage, f"/World/Bob{k}")
            placed.GetPrim().GetInherits().AddInherit(root)
            placed.AddTranslateOp().Set(Gf.Vec3d(x, 0.0, z))
    stage.GetRootLayer().Save()
    return path


def test_animation_inside_a_point_instancer_prototype_is_followed(tmp_path):
    """A transform animated inside a prototype moves every instance's copy of what is below it, frame by frame, as
    it moves the same prims placed by hand: the ground's values agree to the bit and open as the boxes rise."""
    results = {}
    for instanced in (False, True):
        out = tmp_path / f"ao_{instanced}.usdc"
        warp_ao.bake(write_bobbing(tmp_path / f"bobs_{instanced}.usda", point_instancer=instanced), out, workers=1)
        results[instanced] = baked(out)["/World/Ground"]
    for t in (1.0, 2.0, 3.0):
        np.testing.assert_array_equal(results[True][t], results[False][t], err_msg=f"frame {t}")
    means = [float(results[True][t].mean()) for t in (1.0, 2.0, 3.0)]
    assert means[0] < means[1] < means[2], means

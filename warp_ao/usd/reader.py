"""Reading a stage into a :class:`warp_ao.scene.Scene` plus per-frame poses.

Every visible ``UsdGeom.Mesh`` (purpose default or render) takes part: skinned through UsdSkel, animated by
transforms or time-sampled points, or static. Meshes inside native instances take part too (baked only when
de-instanced), as do each PointInstancer instance of a prototype mesh (instancers nested in prototypes expanded) and
the implicit surfaces (:mod:`warp_ao.usd.implicit`), which only occlude. Everything that leaves this module is
plain numpy.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdUtils

from warp_ao.scene import FramePose, InputError, Mesh, Scene
from warp_ao.usd.implicit import implicit_type, shape_might_vary, tessellate
from warp_ao.usd.transforms import transform_might_vary


def open_stage(path: str | os.PathLike) -> Usd.Stage:
    """Open a stage read-only in spirit (nothing is ever saved to it).

    Raises:
        InputError: The file is missing, unreadable or not a USD layer.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"input file not found: {p}")
    if not p.is_file():
        raise InputError(f"input is not a file: {p}")
    if not os.access(p, os.R_OK):
        raise InputError(f"input file is not readable: {p}")
    try:
        stage = Usd.Stage.Open(str(p), Usd.Stage.LoadAll)
    except Tf.ErrorException as error:
        # The first error is the cause (a parse error with its line), the last only "Failed to open layer"; each
        # one's commentary leaves out the C++ function and source file that str() shows.
        causes = [" ".join(str(getattr(e, "commentary", e)).split()) for e in error.args]
        raise InputError(f"cannot open {p} as USD: {causes[0] if causes else 'unknown error'}") from None
    if stage is None:
        raise InputError(f"cannot open {p} as USD")
    return stage


def _matrix(m) -> np.ndarray:
    return np.array(m, dtype=np.float64).reshape(4, 4)


def visibility_might_vary(prim: Usd.Prim) -> bool:
    """True when the visibility of ``prim`` or of an ancestor has time samples."""
    while prim and not prim.IsPseudoRoot():
        imageable = UsdGeom.Imageable(prim)
        if imageable and imageable.GetVisibilityAttr().ValueMightBeTimeVarying():
            return True
        prim = prim.GetParent()
    return False


def _is_taking_part(prim: Usd.Prim) -> bool:
    """Purpose default or render, and visible at the earliest time or at some later time."""
    imageable = UsdGeom.Imageable(prim)
    if imageable.ComputePurpose() not in (UsdGeom.Tokens.default_, UsdGeom.Tokens.render):
        return False
    visible = imageable.ComputeVisibility(Usd.TimeCode.EarliestTime()) != UsdGeom.Tokens.invisible
    return visible or visibility_might_vary(prim)


def _is_hidden(prim: Usd.Prim, code) -> bool:
    return UsdGeom.Imageable(prim).ComputeVisibility(code) == UsdGeom.Tokens.invisible


def enclosing_instances(prim: Usd.Prim) -> list[str]:
    """Paths of the instanceable prims that hold ``prim`` (an instance proxy), innermost first; empty for a prim
    outside every instance. Nested instancing gives more than one: all must be made non-instanceable before an
    opinion at ``prim``'s path counts."""
    found = []
    if not prim.IsInstanceProxy():
        return found
    prim = prim.GetParent()
    while prim and not prim.IsPseudoRoot():
        if prim.IsInstance():
            found.append(str(prim.GetPath()))
        prim = prim.GetParent()
    return found


def _mesh_hint(text: str, paths: list[str]) -> str:
    """``did you mean ...?`` for a mistyped mesh path, else the first meshes of the stage."""
    import difflib

    # A mesh or any prim above one: --mesh takes either.
    candidates = sorted({"/".join(p.split("/")[:k]) for p in paths for k in range(2, p.count("/") + 2)})
    close = difflib.get_close_matches(text, candidates, n=1, cutoff=0.75)
    if close:
        return f"did you mean {close[0]}?"
    named = ", ".join(paths[:3]) + (f" and {len(paths) - 3} more" if len(paths) > 3 else "")
    return f"its meshes are {named} ('warp-ao info' lists them)"


class _RootTransforms:
    """Transforms of prims inside PointInstancer prototypes to their prototype roots at one time, each root's
    inverse world transform computed once for every prim below it.

    Args:
        cache: The time's transform cache.
    """

    def __init__(self, cache: UsdGeom.XformCache):
        self.cache = cache
        self._from_world: dict[str, np.ndarray] = {}

    def from_world(self, root: Usd.Prim) -> np.ndarray:
        """World-to-``root`` transform, row vectors, float64 [4, 4]."""
        key = str(root.GetPath())
        if key not in self._from_world:
            self._from_world[key] = np.linalg.inv(_matrix(self.cache.GetLocalToWorldTransform(root)))
        return self._from_world[key]

    def to_root(self, prim: Usd.Prim, root: Usd.Prim) -> np.ndarray:
        """``prim``-to-``root`` transform, row vectors, float64 [4, 4]."""
        return _matrix(self.cache.GetLocalToWorldTransform(prim)) @ self.from_world(root)


def _instances_might_vary(instancer: UsdGeom.PointInstancer) -> bool:
    """True when a PointInstancer's instances may move: its own transform or any attribute that places them."""
    attributes = (
        instancer.GetPositionsAttr(),
        instancer.GetOrientationsAttr(),
        instancer.GetOrientationsfAttr() if hasattr(instancer, "GetOrientationsfAttr") else None,
        instancer.GetScalesAttr(),
        instancer.GetVelocitiesAttr(),
        instancer.GetAngularVelocitiesAttr(),
        instancer.GetProtoIndicesAttr(),
    )
    varying = any(a is not None and a.ValueMightBeTimeVarying() for a in attributes)
    return varying or transform_might_vary(instancer.GetPrim())


def _mask_might_vary(instancer: UsdGeom.PointInstancer) -> bool:
    """True when the instances a PointInstancer hides (``invisibleIds``) may change over time."""
    return instancer.GetInvisibleIdsAttr().ValueMightBeTimeVarying()


def parse_frames(stage: Usd.Stage, spec: str | None = None) -> list[float]:
    """Time codes to bake.

    Args:
        stage: The input stage.
        spec: A USD frame spec (``"1:48"``, ``"101:109x2"``, ``"12"``); None means the stage's start to end
            time codes in steps of 1 (a non-integer end is not passed).

    Raises:
        InputError: The spec does not parse or selects no frame.
    """
    if spec is None:
        start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        if end < start:
            raise InputError(f"stage end time code {end} is before its start {start}")
        count = int(math.floor(end - start + 1e-9)) + 1
        return [float(start + i) for i in range(count)]
    try:
        time_range = UsdUtils.TimeCodeRange.CreateFromFrameSpec(spec)
    except Tf.ErrorException:
        time_range = None
    if time_range is None or not time_range.IsValid():
        raise InputError(f"bad frame spec {spec!r}; expected e.g. '1:48', '101:109x2' or '12'")
    frames = [float(t.GetValue()) for t in time_range]
    if not frames:
        raise InputError(f"frame spec {spec!r} selects no frame")
    return frames


class _Placed(NamedTuple):
    """A prim inside a PointInstancer prototype, as one instance (or chain of nested instances) places it.

    Attributes:
        levels: The ``(instancer, instance)`` pairs that place it, the innermost first.
        to_root: Its transform to its prototype's root at the earliest time, row vectors, float64 [4, 4].
        prim: The prototype mesh (or nested instancer) prim.
        root: Its prototype's root prim.
        moves: True when a transform between it and the root may change over time (then read every frame).
    """

    levels: tuple
    to_root: np.ndarray
    prim: Usd.Prim
    root: Usd.Prim
    moves: bool


class StageReader:
    """A stage read into a :class:`Scene`, with per-frame poses on demand.

    Args:
        path: Input USD file.
        mesh_paths: Prim paths to bake (meshes, or ancestors of meshes); None bakes every mesh. All meshes occlude.
        deinstance: Also bake meshes inside native instances (instance proxies), which the output then makes
            non-instanceable; otherwise they only occlude.

    Raises:
        InputError: Unreadable file, no meshes, nothing to bake (every mesh inside an instance, without
            ``deinstance``), a bad mesh path, or invalid topology or influences.
    """

    def __init__(self, path: str | os.PathLike, *, mesh_paths: list[str] | None = None, deinstance: bool = False):
        from warp_ao.usd.skel import SkelReader

        self.path = Path(path)
        self.stage = open_stage(self.path)
        stage = self.stage
        # Meshes inside native instances (instance proxies) occlude like the rest: a wall of instanced bricks
        # shadows the character beside it. A PointInstancer's prototypes are drawn only where it places them.
        # Implicit surfaces (a Cube floor) occlude as tessellations.
        prims, implicits, instancers = [], [], []
        walk = iter(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies()))
        for prim in walk:
            if prim.IsA(UsdGeom.PointInstancer):
                walk.PruneChildren()
                if _is_taking_part(prim):
                    instancers.append(prim)
            elif prim.IsA(UsdGeom.Mesh) and _is_taking_part(prim):
                prims.append(prim)
            elif implicit_type(prim) and _is_taking_part(prim):
                implicits.append(prim)
        if not prims:
            outside = " outside PointInstancers (whose instances only occlude)" if instancers else ""
            raise InputError(f"no visible meshes{outside} in {self.path}")
        targets = self._targets(prims, mesh_paths, deinstance)
        # Each PointInstancer instance of a prototype mesh (see _Placed); a mesh of a prototype that holds a
        # PointInstancer of its own sits in an instance of that one, inside the outer one's.
        self._instancers: list[UsdGeom.PointInstancer] = []
        self._instancer_parents: list[_Placed | None] = []  # a nested one: where it stands in the outer prototype
        self._instance_counts: list[int] = []
        self._placed: list[_Placed] = []
        for prim in instancers:
            self._placed.extend(self._point_instances(UsdGeom.PointInstancer(prim)))
        prototype_paths = list(dict.fromkeys(placed.prim.GetPath() for placed in self._placed))
        # A skinned prototype's joints are posed once a frame; each copy is skinned with them where it stands.
        self._skel = SkelReader(stage, [p.GetPath() for p in prims] + prototype_paths)
        meshes = []
        for prim in prims:
            mesh = self._read_mesh(prim, str(prim.GetPath()) in targets)
            mesh.animated_visibility = visibility_might_vary(prim)
            instances = enclosing_instances(prim)
            mesh.instance = instances[-1] if instances else None
            meshes.append(mesh)
        for prim in implicits:
            meshes.append(self._read_implicit(prim))
            meshes[-1].animated_visibility = visibility_might_vary(prim)
        self._prims = prims + implicits
        moving = [_instances_might_vary(instancer) for instancer in self._instancers]
        masked = [_mask_might_vary(instancer) for instancer in self._instancers]
        prototype_meshes: dict[str, Mesh] = {}  # read once, shared by every instance
        for placed in self._placed:
            levels, prim = placed.levels, placed.prim
            key = str(prim.GetPath())
            if key not in prototype_meshes:
                if implicit_type(prim):
                    prototype_meshes[key] = self._read_implicit(prim)
                else:
                    prototype_meshes[key] = self._read_mesh(prim, False)
                # (The prototype lies below the instancer: its visibility includes the instancer's.)
                prototype_meshes[key].animated_visibility = visibility_might_vary(prim)
            outer, instance = levels[-1]
            mesh = dataclasses.replace(
                prototype_meshes[key], point_instance=(str(self._instancers[outer].GetPath()), instance)
            )
            mesh.animated_transform = mesh.animated_transform or any(moving[k] for k, _ in levels)
            mesh.animated_visibility = mesh.animated_visibility or any(masked[k] for k, _ in levels)
            meshes.append(mesh)
        from warp_ao.usd.lights import LightReader, read_albedo

        albedos = read_albedo(stage, [m.path for m in meshes], point_counts=[m.point_count for m in meshes])
        for mesh, albedo in zip(meshes, albedos, strict=True):
            mesh.albedo = albedo
        self._lights = LightReader(stage, base_path=self.path.parent)
        default_prim = stage.GetDefaultPrim()
        self.scene = Scene(
            meshes=meshes,
            skeletons=self._skel.skeletons,
            up_axis=str(UsdGeom.GetStageUpAxis(stage)),
            meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
            time_codes_per_second=float(stage.GetTimeCodesPerSecond()),
            start_time_code=float(stage.GetStartTimeCode()),
            end_time_code=float(stage.GetEndTimeCode()),
            default_prim=default_prim.GetName() if default_prim else None,
            light_paths=self._lights.paths,
            lights_animated=self._lights.might_vary(),
        )

    def _targets(self, prims: list[Usd.Prim], mesh_paths: list[str] | None, deinstance: bool) -> set[str]:
        all_paths = [str(p.GetPath()) for p in prims]
        bakeable = {str(p.GetPath()) for p in prims if deinstance or not p.IsInstanceProxy()}

        def inside_instances(paths, where: str) -> InputError:
            instances = sorted({enclosing_instances(self.stage.GetPrimAtPath(p))[-1] for p in paths})
            named = ", ".join(instances[:3]) + (f" and {len(instances) - 3} more" if len(instances) > 3 else "")
            return InputError(
                f"the meshes {where} are inside native instances ({named}), which cannot take primvars: "
                "pass --deinstance to bake them (the output makes those instances non-instanceable)"
            )

        if not mesh_paths:
            if not bakeable:
                raise inside_instances(all_paths, f"of {self.path}")
            return bakeable
        targets: set[str] = set()
        for text in mesh_paths:
            if not Sdf.Path.IsValidPathString(text) or not Sdf.Path(text).IsAbsolutePath():
                raise InputError(f"bad mesh path {text!r}: expected an absolute prim path like /Root/Body")
            path = Sdf.Path(text)
            below = [p for p in all_paths if Sdf.Path(p).HasPrefix(path)]
            if not below:
                prim = self.stage.GetPrimAtPath(path)
                if prim and implicit_type(prim):
                    kind = prim.GetTypeName()
                    raise InputError(f"{text} is an implicit {kind}: it occludes, but has no vertices to bake")
                while prim and not prim.IsPseudoRoot() and not prim.IsA(UsdGeom.PointInstancer):
                    prim = prim.GetParent()
                if prim and prim.IsA(UsdGeom.PointInstancer):
                    raise InputError(
                        f"{text} is inside PointInstancer {prim.GetPath()}, whose instances occlude but cannot be baked"
                    )
                raise InputError(f"no visible mesh at or below {text}; {_mesh_hint(text, all_paths)}")
            if not bakeable.intersection(below):
                raise inside_instances(below, f"at or below {text}")
            targets.update(bakeable.intersection(below))
        return targets

    def _point_instances(
        self,
        instancer: UsdGeom.PointInstancer,
        parent: _Placed | None = None,
        outer_paths: tuple[str, ...] = (),
    ) -> list[_Placed]:
        """Every mesh of every instance that the instancer may show, its nested instancers' instances expanded. The
        mask at the earliest time is applied, unless ``invisibleIds`` has time samples (then every instance, hidden
        frame by frame in :meth:`pose`). Registers the instancer, and each nested one, in ``self._instancers``.

        Args:
            instancer: The PointInstancer to expand.
            parent: For a nested instancer, where it stands in the outer instancer's prototype; None at the top.
            outer_paths: The instancers this one is nested in, to refuse a prototype that instances itself.

        Raises:
            InputError: Instancers nested in a cycle.
        """
        path = str(instancer.GetPath())
        if path in outer_paths:
            chain = " -> ".join((*outer_paths, path))
            raise InputError(f"PointInstancer {path} is nested inside its own prototypes: {chain}")
        index = len(self._instancers)
        self._instancers.append(instancer)
        self._instancer_parents.append(parent)
        self._instance_counts.append(0)  # set below, after the nested instancers have registered
        time = Usd.TimeCode.EarliestTime()
        roots = _RootTransforms(UsdGeom.XformCache(time))
        prototypes = []
        for target in instancer.GetPrototypesRel().GetForwardedTargets():
            root = self.stage.GetPrimAtPath(target)
            found = []
            walk = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies())) if root else iter(())
            for prim in walk:
                is_instancer = prim.IsA(UsdGeom.PointInstancer)
                if not is_instancer and not (prim.IsA(UsdGeom.Mesh) or implicit_type(prim)):
                    continue
                if is_instancer:
                    walk.PruneChildren()  # its prototypes are drawn only where it places them
                if not _is_taking_part(prim):
                    continue
                # An animated part inside the prototype (the root's own transform comes with each instance's).
                moves = transform_might_vary(prim, below=root)
                where = _Placed((), roots.to_root(prim, root), prim, root, moves)
                if is_instancer:
                    inner = UsdGeom.PointInstancer(prim)
                    found.extend(self._point_instances(inner, where, (*outer_paths, path)))
                else:
                    found.append(where)
            prototypes.append(found)
        proto_indices = np.asarray(instancer.GetProtoIndicesAttr().Get(time) or [], dtype=np.int64)
        self._instance_counts[index] = len(proto_indices)
        mask = [] if _mask_might_vary(instancer) else instancer.ComputeMaskAtTime(time)
        placed = []
        for instance, proto in enumerate(proto_indices):
            if (len(mask) and not mask[instance]) or not 0 <= proto < len(prototypes):
                continue
            placed.extend(p._replace(levels=(*p.levels, (index, instance))) for p in prototypes[proto])
        return placed

    @staticmethod
    def _read_implicit(prim: Usd.Prim) -> Mesh:
        points, counts, indices = tessellate(prim)
        return Mesh(
            path=str(prim.GetPath()),
            rest_points=points,
            face_vertex_counts=counts,
            face_vertex_indices=indices,
            animated_points=shape_might_vary(prim),
            animated_transform=transform_might_vary(prim),
            target=False,
            implicit=str(prim.GetTypeName()),
        )

    def _read_mesh(self, prim: Usd.Prim, target: bool, *, skinned: bool = True) -> Mesh:
        mesh = UsdGeom.Mesh(prim)
        path = str(prim.GetPath())
        points_attr = mesh.GetPointsAttr()
        time = Usd.TimeCode.EarliestTime()
        points = points_attr.Get(time)
        counts = mesh.GetFaceVertexCountsAttr().Get(time)
        indices = mesh.GetFaceVertexIndicesAttr().Get(time)
        if points is None or len(points) == 0:
            raise InputError(f"mesh {path} has no points")
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        counts = np.asarray(counts if counts is not None else [], dtype=np.int32)
        indices = np.asarray(indices if indices is not None else [], dtype=np.int32)
        if not np.isfinite(points).all():
            raise InputError(f"mesh {path} has NaN or inf in its points")
        if len(indices) and (indices.min() < 0 or indices.max() >= len(points)):
            raise InputError(f"mesh {path} has face vertex indices outside its {len(points)} points")
        if counts.sum() != len(indices):
            raise InputError(
                f"mesh {path}: faceVertexCounts sum to {counts.sum()} but there are {len(indices)} indices"
            )
        holes = np.asarray(mesh.GetHoleIndicesAttr().Get(time) or [], dtype=np.int32)
        if len(holes) and (holes.min() < 0 or holes.max() >= len(counts)):
            raise InputError(f"mesh {path} has hole indices outside its {len(counts)} faces")
        skin = self._skel.binding_for(path) if skinned else None
        return Mesh(
            path=path,
            rest_points=points,
            face_vertex_counts=counts,
            face_vertex_indices=indices,
            left_handed=mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded,
            skin=skin,
            animated_points=skin is None and points_attr.ValueMightBeTimeVarying(),
            animated_transform=skin is None and transform_might_vary(prim),
            target=target,
            has_display_color=mesh.GetDisplayColorPrimvar().HasAuthoredValue(),
            hole_indices=holes if len(holes) else None,
        )

    def _instance_placements(self, code, cache, to_root) -> list[np.ndarray]:
        """Per PointInstancer, each instance's prototype-root-to-world transform at ``code``, shape
        [instance_count, 4, 4] (row vectors: the instance transform, then the instancer's own); for a nested
        instancer, to its outer instancer's prototype root instead of the world (``to_root``: a :class:`_Placed`'s
        transform to its prototype root at ``code``)."""
        placements = []
        for instancer, count, parent in zip(
            self._instancers, self._instance_counts, self._instancer_parents, strict=True
        ):
            transforms = instancer.ComputeInstanceTransformsAtTime(
                code, code, UsdGeom.PointInstancer.IncludeProtoXform, UsdGeom.PointInstancer.IgnoreMask
            )
            transforms = np.array(transforms or [], dtype=np.float64).reshape(-1, 4, 4)
            if len(transforms) != count:
                raise InputError(
                    f"PointInstancer {instancer.GetPath()} has {len(transforms)} instances at time "
                    f"{code.GetValue():g} and {count} at its earliest time; changing instance counts is not supported"
                )
            to_outer = (
                _matrix(cache.GetLocalToWorldTransform(instancer.GetPrim())) if parent is None else to_root(parent)
            )
            placements.append(transforms @ to_outer)
        return placements

    def frames(self, spec: str | None = None) -> list[float]:
        """Time codes to bake (see :func:`parse_frames`)."""
        return parse_frames(self.stage, spec)

    def frames_outside(self, times: list[float]) -> int:
        """How many of ``times`` lie outside the stage's authored start and end time codes (0 when it authors
        none), where time samples hold their first or last value."""
        if not self.stage.HasAuthoredTimeCodeRange():
            return 0
        start, end = self.stage.GetStartTimeCode(), self.stage.GetEndTimeCode()
        return sum(1 for t in times if not start - 1e-9 <= t <= end + 1e-9)

    def grouping_pose(self) -> FramePose:
        """The pose whose points a baker groups elements by (``FrameBaker(grouping_pose=...)``): the stage's first
        frame with every mesh where it is, whatever frames a bake covers, so that every chunk of one shot groups
        alike. Rest points would stack skinned copies of one character, which all rest in one place."""
        return self.pose(self.frames()[0], hide=False)

    def pose(self, time: float, *, hide: bool = True) -> FramePose:
        """Everything that changes per frame at ``time``, as plain arrays.

        Args:
            time: The time code.
            hide: Mark the meshes invisible at ``time`` (:attr:`FramePose.hidden`); False for a pose that groups
                elements, which wants every mesh where it is.

        Raises:
            InputError: NaN or inf in this frame's points or transforms.
        """
        code = Usd.TimeCode(time)
        cache = UsdGeom.XformCache(code)
        pose = FramePose()
        transforms, skeleton_to_world, weights = self._skel.pose(time)
        pose.skinning_transforms = transforms
        pose.skeleton_to_world = skeleton_to_world
        roots = _RootTransforms(cache)

        def to_root(placed: _Placed) -> np.ndarray:
            if not placed.moves:
                return placed.to_root  # nothing between it and its prototype root moves: as at the earliest time
            return roots.to_root(placed.prim, placed.root)

        placements = self._instance_placements(code, cache, to_root)
        # Per instancer, this frame's mask where invisibleIds has time samples (the others were applied once).
        masks = [
            instancer.ComputeMaskAtTime(code) if _mask_might_vary(instancer) else None for instancer in self._instancers
        ]
        hidden: dict[str, bool] = {}  # a prototype's visibility, once for all its instances

        def is_hidden(prim: Usd.Prim) -> bool:
            key = str(prim.GetPath())
            if key not in hidden:
                hidden[key] = _is_hidden(prim, code)
            return hidden[key]

        for k, mesh in enumerate(self.scene.meshes):
            masked = False
            if k < len(self._prims):
                prim = self._prims[k]
                # Skinned points are in skeleton space, but a mesh bound for blend shapes only stays in mesh space.
                matrix = _matrix(cache.GetLocalToWorldTransform(prim))
            else:
                placed = self._placed[k - len(self._prims)]
                prim, matrix = placed.prim, to_root(placed)
                # A skinned copy: the prototype's skeleton where it is defined this frame, taken to its prototype root.
                skeleton = None
                if mesh.skin is not None:
                    skeleton = skeleton_to_world[mesh.skin.skeleton_index] @ roots.from_world(placed.root)
                for instancer, instance in placed.levels:  # the innermost placement first
                    matrix = matrix @ placements[instancer][instance]
                    if skeleton is not None:
                        skeleton = skeleton @ placements[instancer][instance]
                    mask = masks[instancer]
                    masked = masked or (mask is not None and len(mask) > 0 and not mask[instance])
                if skeleton is not None:
                    if not pose.copy_skeleton_to_world:
                        pose.copy_skeleton_to_world = [None] * len(self.scene.meshes)
                    pose.copy_skeleton_to_world[k] = skeleton
            if not np.isfinite(matrix).all():
                raise InputError(f"mesh {mesh.path} has NaN or inf in its transform at time {time:g}")
            pose.mesh_to_world.append(matrix)
            pose.hidden.append(hide and mesh.animated_visibility and (masked or is_hidden(prim)))
            if mesh.skin is not None:
                pose.points.append(None)
                pose.blend_shape_weights.append(weights.get(mesh.path))
                continue
            pose.blend_shape_weights.append(None)
            if mesh.animated_points and mesh.implicit is not None:
                pose.points.append(tessellate(prim, code)[0])
            elif mesh.animated_points:
                points = UsdGeom.Mesh(prim).GetPointsAttr().Get(code)
                points = np.asarray(points, dtype=np.float32).reshape(-1, 3) if points is not None else None
                if points is not None and len(points) != mesh.point_count:
                    raise InputError(
                        f"mesh {mesh.path} has {len(points)} points at time {time:g}, {mesh.point_count} at rest; "
                        "changing topology is not supported"
                    )
                if points is not None and not np.isfinite(points).all():
                    raise InputError(f"mesh {mesh.path} has NaN or inf in its points at time {time:g}")
                pose.points.append(points)
            else:
                pose.points.append(None)
        if self.scene.light_paths:
            pose.lights = self._lights.lights(time)
        return pose


def read_baked_primvar(path: str | os.PathLike, name: str = "ao") -> dict[str, dict[float, np.ndarray]]:
    """Every time sample of a baked per-vertex primvar, per mesh.

    Args:
        path: A baked output layer (or any stage).
        name: Primvar name without the ``primvars:`` prefix.

    Returns:
        Mesh prim path to {time code: values, float32, shape [point_count] or [point_count, k]}; a primvar with only
        a default value is returned under the time code ``nan``.

    Raises:
        InputError: The file cannot be opened or holds no such primvar.
    """
    stage = open_stage(path)
    result: dict[str, dict[float, np.ndarray]] = {}
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
        if not primvar or not primvar.HasAuthoredValue():
            continue
        times = sorted(set(primvar.GetAttr().GetTimeSamples()) | set(primvar.GetIndicesAttr().GetTimeSamples()))
        samples = {}
        for t in times or [math.nan]:
            # Flattened: an indexed primvar (the baked AO display colour) comes back as one value per element.
            value = primvar.ComputeFlattened(Usd.TimeCode(t) if not math.isnan(t) else Usd.TimeCode.Default())
            samples[float(t)] = np.asarray(value, dtype=np.float32)
        result[str(prim.GetPath())] = samples
    if not result:
        raise InputError(f"{path} has no primvars:{name} on any mesh")
    return result

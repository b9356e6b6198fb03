"""Read a stage's UsdSkel skinning into :mod:`warp_ao.scene` objects, and its per-frame poses.

Public API::

    reader = SkelReader(stage, mesh_paths=None, *, point_counts=None, normalize_weights=False)
    reader.skeletons        # list[scene.Skeleton]; SkinBinding.skeleton_index indexes it
    reader.bindings         # dict[prim path str, scene.SkinBinding]
    reader.skipped          # dict[prim path str, str]: why UsdSkel does not skin (or joint-skin) that prim
    reader.binding_for(path) -> scene.SkinBinding | None
    reader.pose(time) -> SkelPose(skinning_transforms, skeleton_to_world, blend_shape_weights)
        skinning_transforms: list (per skeleton) of float64 [joint_count, 4, 4]
        skeleton_to_world:   list (per skeleton) of float64 [4, 4]
        blend_shape_weights: dict mesh path -> float32 [subshape_count], or None (no blend shapes / no animation)
    read_skin_bindings(stage, mesh_prims=None) -> (skeletons, bindings)
    read_joint_influences(skinning_query, point_count, path) -> (indices [P, K] int32, weights [P, K] float32)

All matrices use USD's row-vector convention. Feed a binding and a pose to
:class:`warp_ao.kernels.skinning.SkinningData`: ``skin(pose.skinning_transforms[b.skeleton_index],
pose.skeleton_to_world[b.skeleton_index], pose.blend_shape_weights[path], mesh_to_world=...)``. A binding whose
``joint_indices`` has zero columns carries blend shapes only: UsdSkel leaves those points in mesh space, so the
mesh's own local-to-world transform places them (``mesh_to_world``).

What is read, and how it follows UsdSkel:

- Bindings come from ``UsdSkel.Cache.Populate(skelRoot, Usd.TraverseInstanceProxies())`` and
  ``ComputeSkelBindings`` for every outermost SkelRoot. Only UsdSkel's skinning targets are skinned: a mesh under
  a SkelRoot that UsdSkel gives no skinning query (no ``skel:skeleton`` bound, or below a typeless prim, whose
  subtree UsdSkel does not visit) is not skinned and is listed in :attr:`SkelReader.skipped`.
- Joint influences: ``primvars:skel:jointIndices``/``jointWeights`` with ``vertex`` interpolation, or ``constant``
  (rigid deformation, expanded to every point); ``elementSize`` influences per point; ``skel:joints`` maps the
  binding's joint order to the skeleton's (through the joint names, as the skinning query's joint mapper does), so
  :attr:`scene.SkinBinding.joint_indices` is in skeleton order. Weights are used as authored: neither
  ``ComputeSkinnedPoints`` nor ``BakeSkinning`` normalises them (``UsdSkelNormalizeWeights`` is only an authoring
  helper); ``normalize_weights=True`` normalises each point's weights anyway.
- ``geomBindTransform``, joint influences and blend-shape offsets are read at the earliest time (time-varying
  values are not followed). ``skinningMethod`` is ``classicLinear`` or ``dualQuaternion`` (inherited primvar).
- Blend shapes via ``UsdSkel.BlendShapeQuery``: every sub-shape (primary, null, inbetweens, in the query's order)
  with its point indices (or all points); per frame the animation's ``blendShapeWeights`` go through the skinning
  query's blend-shape mapper and ``ComputeSubShapeWeights``.

Invalid input, the same split UsdSkel makes:

- Influence primvars that UsdSkel itself rejects when it builds the skinning query (interpolation other than
  ``constant``/``vertex``, different interpolations or element sizes of indices and weights, element size < 1):
  UsdSkel treats the prim as having no joint influences and does not skin it; so do we, and the reason goes to
  :attr:`SkelReader.skipped`.
- Problems UsdSkel only meets while skinning, where it gives up on the prim (array sizes that do not match
  ``point count * elementSize`` or, for constant interpolation, ``elementSize``; index and weight arrays of different
  length; joint indices out of range; an unknown skinning method; bad blend-shape offsets or point indices) and
  non-finite weights, bind transforms or joint transforms: :class:`warp_ao.scene.InputError` with a one-line
  message that names the prim.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from pxr import Usd, UsdGeom, UsdSkel, Vt

from warp_ao.scene import BlendShapes, InputError, Skeleton, SkinBinding

SKINNING_METHODS = ("classicLinear", "dualQuaternion")


class SkelPose(NamedTuple):
    """Per-frame skeleton state; see the module docstring."""

    skinning_transforms: list[np.ndarray]
    skeleton_to_world: list[np.ndarray]
    blend_shape_weights: dict[str, np.ndarray | None]


class _Target(NamedTuple):
    """pxr objects kept per bound prim to evaluate blend-shape weights per frame."""

    skeleton_index: int
    skinning_query: UsdSkel.SkinningQuery
    blend_shape_query: UsdSkel.BlendShapeQuery | None


def _influence_rejection(query: UsdSkel.SkinningQuery) -> str | None:
    """Why UsdSkel's skinning query dropped authored joint influences, or None when none are authored."""
    ind = query.GetJointIndicesPrimvar()
    wts = query.GetJointWeightsPrimvar()
    if not (ind and ind.HasAuthoredValue()) and not (wts and wts.HasAuthoredValue()):
        return None
    if not ind or not wts or not ind.HasAuthoredValue() or not wts.HasAuthoredValue():
        return "only one of primvars:skel:jointIndices / jointWeights is authored (or has a bad type)"
    if ind.GetElementSize() != wts.GetElementSize():
        return f"jointIndices elementSize {ind.GetElementSize()} != jointWeights elementSize {wts.GetElementSize()}"
    if ind.GetElementSize() <= 0:
        return f"invalid joint influence elementSize {ind.GetElementSize()}"
    if ind.GetInterpolation() != wts.GetInterpolation():
        return f"jointIndices interpolation {ind.GetInterpolation()!r} != jointWeights {wts.GetInterpolation()!r}"
    return f"joint influence interpolation {ind.GetInterpolation()!r} is neither 'constant' nor 'vertex'"


def read_joint_influences(query: UsdSkel.SkinningQuery, point_count: int, path: str):
    """Joint influences of one skinning target, per point, in the binding's own joint order.

    Args:
        query: A skinning query with joint influences (``HasJointInfluences()``).
        point_count: Number of points to skin; constant influences are repeated for each.
        path: Prim path, for messages.

    Returns:
        ``(indices, weights)``: int32 and float32, shape [point_count, elementSize].

    Raises:
        InputError: Array sizes that UsdSkel cannot skin with, or non-finite weights.
    """
    time = Usd.TimeCode.EarliestTime()
    k = int(query.GetNumInfluencesPerComponent())
    raw_i = query.GetJointIndicesPrimvar().ComputeFlattened(time)
    raw_w = query.GetJointWeightsPrimvar().ComputeFlattened(time)
    indices = np.asarray(raw_i if raw_i is not None else [], dtype=np.int64).ravel()
    weights = np.asarray(raw_w if raw_w is not None else [], dtype=np.float64).ravel()
    if len(indices) != len(weights):
        raise InputError(
            f"{path}: primvars:skel:jointIndices has {len(indices)} entries but jointWeights has {len(weights)}"
        )
    if query.IsRigidlyDeformed():
        if len(indices) != k:
            raise InputError(
                f"{path}: constant joint influences need exactly elementSize = {k} entries, found {len(indices)}"
            )
        indices = np.tile(indices, (point_count, 1))
        weights = np.tile(weights, (point_count, 1))
    else:
        if len(indices) % k:
            raise InputError(f"{path}: {len(indices)} joint influences is not a multiple of elementSize {k}")
        if len(indices) != point_count * k:
            raise InputError(
                f"{path}: {len(indices)} joint influences, expected point count {point_count} x "
                f"elementSize {k} = {point_count * k}"
            )
        indices = indices.reshape(point_count, k)
        weights = weights.reshape(point_count, k)
    if not np.all(np.isfinite(weights)):
        raise InputError(f"{path}: primvars:skel:jointWeights contains NaN or infinite values")
    return indices.astype(np.int32), weights.astype(np.float32)


def _read_blend_shapes(prim, point_count: int, path: str):
    """Sub-shapes of one prim as scene.BlendShapes plus the pxr query (for per-frame weights)."""
    bsq = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(prim))
    offsets = bsq.ComputeSubShapePointOffsets()
    point_indices = bsq.ComputeBlendShapePointIndices()
    all_idx, all_off, start = [], [], [0]
    for s in range(bsq.GetNumSubShapes()):
        off = np.asarray(offsets[s], dtype=np.float32).reshape(-1, 3)
        idx = np.asarray(point_indices[bsq.GetBlendShapeIndex(s)], dtype=np.int64).ravel()
        if len(off) == 0:
            pass  # null shape, or a shape without offsets: UsdSkel skips it
        elif len(idx) == 0:
            if len(off) != point_count:
                raise InputError(
                    f"{path}: blend shape {bsq.GetBlendShape(bsq.GetBlendShapeIndex(s)).GetPath()} "
                    f"has {len(off)} offsets and no pointIndices, but the prim has {point_count} points"
                )
            idx = np.arange(point_count)
        elif len(idx) != len(off):
            raise InputError(
                f"{path}: blend shape {bsq.GetBlendShape(bsq.GetBlendShapeIndex(s)).GetPath()} has "
                f"{len(off)} offsets but {len(idx)} pointIndices"
            )
        elif idx.min() < 0 or idx.max() >= point_count:
            raise InputError(
                f"{path}: blend shape {bsq.GetBlendShape(bsq.GetBlendShapeIndex(s)).GetPath()} has a "
                f"point index outside [0, {point_count})"
            )
        if len(off):
            if not np.all(np.isfinite(off)):
                raise InputError(f"{path}: blend shape offsets contain NaN or infinite values")
            all_idx.append(idx)
            all_off.append(off)
        start.append(start[-1] + len(off))
    shapes = BlendShapes(
        point_indices=np.concatenate(all_idx).astype(np.int32) if all_idx else np.zeros(0, np.int32),
        offsets=np.concatenate(all_off).astype(np.float32) if all_off else np.zeros((0, 3), np.float32),
        subshape_start=np.asarray(start, dtype=np.int32),
    )
    return shapes, bsq


class SkelReader:
    """UsdSkel bindings of a stage, read once; :meth:`pose` evaluates one frame.

    Args:
        stage: An open ``Usd.Stage``.
        mesh_paths: Prim paths to read bindings for (meshes, or any point-based or skinnable prim when its point
            count is given in ``point_counts``). None: every ``Mesh`` that is a skinning target.
        point_counts: Optional point count per prim path, overriding the ``points`` attribute (at the earliest
            time); needed for prims without points.
        normalize_weights: Normalise each point's joint weights to sum 1 (UsdSkel does not).

    Raises:
        InputError: Invalid skinning data (see the module docstring).
    """

    def __init__(self, stage: Usd.Stage, mesh_paths=None, *, point_counts=None, normalize_weights=False):
        self.stage = stage
        self.skeletons: list[Skeleton] = []
        self.bindings: dict[str, SkinBinding] = {}
        self.skipped: dict[str, str] = {}
        self._skel_queries: list[UsdSkel.SkeletonQuery] = []
        # The skeleton prims themselves: an instance's skeleton query is its prototype's, placed nowhere.
        self._skel_prims: list[Usd.Prim] = []
        self._targets: dict[str, _Target] = {}
        self._normalize = normalize_weights
        wanted = None if mesh_paths is None else {str(p) for p in mesh_paths}
        counts = {str(k): int(v) for k, v in (point_counts or {}).items()}
        self._cache = UsdSkel.Cache()
        predicate = Usd.TraverseInstanceProxies()
        skel_index: dict[tuple[str, str], int] = {}

        roots = []
        it = iter(Usd.PrimRange.Stage(stage, predicate))
        for prim in it:
            if prim.IsA(UsdSkel.Root):
                roots.append(UsdSkel.Root(prim))
                it.PruneChildren()

        for root in roots:
            self._cache.Populate(root, predicate)
            for binding in self._cache.ComputeSkelBindings(root, predicate):
                skel = binding.GetSkeleton()
                skel_query = self._cache.GetSkelQuery(skel)
                targets = [q for q in binding.GetSkinningTargets() if self._is_wanted(q.GetPrim(), wanted)]
                if not targets:
                    continue
                if not skel_query:
                    for q in targets:
                        self.skipped[str(q.GetPrim().GetPath())] = (
                            f"skeleton {skel.GetPath()} is invalid for UsdSkel (bad joint topology?)"
                        )
                    continue
                anim = skel_query.GetAnimQuery()
                key = (str(skel.GetPath()), str(anim.GetPrim().GetPath()) if anim else "")
                if key not in skel_index:
                    skel_index[key] = len(self.skeletons)
                    self.skeletons.append(
                        Skeleton(path=str(skel.GetPath()), joint_count=len(skel_query.GetJointOrder()))
                    )
                    self._skel_queries.append(skel_query)
                    self._skel_prims.append(skel.GetPrim())
                for q in targets:
                    path = str(q.GetPrim().GetPath())
                    if path in self.bindings or path in self.skipped:
                        continue
                    self._read_target(q, skel_index[key], skel_query, counts.get(path), path)

        self._note_unbound(roots, wanted)

    @staticmethod
    def _is_wanted(prim, wanted) -> bool:
        if wanted is None:
            return prim.IsA(UsdGeom.Mesh)
        return str(prim.GetPath()) in wanted

    def _note_unbound(self, roots, wanted) -> None:
        """Record wanted prims (every Mesh when none were named) that UsdSkel does not skin at all."""
        root_paths = [root.GetPath() for root in roots]
        for prim in Usd.PrimRange.Stage(self.stage, Usd.TraverseInstanceProxies()):
            path = str(prim.GetPath())
            if path in self.bindings or path in self.skipped:
                continue
            if not ((wanted is None and prim.IsA(UsdGeom.Mesh)) or (wanted is not None and path in wanted)):
                continue
            root = next((r for r in root_paths if prim.GetPath().HasPrefix(r)), None)
            if root is not None:
                self.skipped[path] = (
                    f"under SkelRoot {root} but not a UsdSkel skinning target (no skel:skeleton "
                    "bound, or below a typeless prim that UsdSkel ignores)"
                )
            elif UsdSkel.BindingAPI(prim).GetJointIndicesPrimvar().HasAuthoredValue():
                self.skipped[path] = "has joint influences but no SkelRoot ancestor (UsdSkel skins only below one)"

    def _read_target(self, query, skeleton_index: int, skel_query, point_count: int | None, path: str) -> None:
        prim = query.GetPrim()
        if point_count is None:
            if not prim.IsA(UsdGeom.PointBased):
                self.skipped[path] = "not a point-based prim (give its point count to skin it)"
                return
            pts = UsdGeom.PointBased(prim).GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
            point_count = len(pts) if pts is not None else 0

        has_blend = query.HasBlendShapes()
        if query.HasJointInfluences():
            if query.IsRigidlyDeformed():
                # Validate the one constant row even when the prim has no points, then repeat it per point.
                indices, weights = read_joint_influences(query, 1, path)
                indices = self._to_skeleton_order(query, skel_query, indices, weights, path)
                indices = np.repeat(indices, point_count, axis=0)
                weights = np.repeat(weights, point_count, axis=0)
            else:
                indices, weights = read_joint_influences(query, point_count, path)
                indices = self._to_skeleton_order(query, skel_query, indices, weights, path)
            if self._normalize and weights.size:
                total = weights.sum(axis=1, keepdims=True, dtype=np.float64)
                weights = np.where(total > 0, weights / np.where(total > 0, total, 1), 0).astype(np.float32)
        else:
            reason = _influence_rejection(query)
            if reason is not None:
                self.skipped[path] = f"joint influences ignored by UsdSkel: {reason}"
            elif not has_blend:
                self.skipped[path] = "no joint influences and no blend shapes"
            if not has_blend:
                return
            indices = np.zeros((point_count, 0), dtype=np.int32)
            weights = np.zeros((point_count, 0), dtype=np.float32)

        method = str(query.GetSkinningMethod())
        if method not in SKINNING_METHODS:
            raise InputError(f"{path}: unknown skinning method {method!r} (expected classicLinear or dualQuaternion)")
        geom_bind = np.array(query.GetGeomBindTransform(Usd.TimeCode.EarliestTime()), dtype=np.float64)
        if not np.all(np.isfinite(geom_bind)):
            raise InputError(f"{path}: primvars:skel:geomBindTransform contains NaN or infinite values")

        blend_shapes, bsq = None, None
        if has_blend:
            order = query.GetBlendShapeOrder() or []
            blend_shapes, bsq = _read_blend_shapes(prim, point_count, path)
            if len(order) != bsq.GetNumBlendShapes():
                raise InputError(
                    f"{path}: skel:blendShapes names {len(order)} shapes but skel:blendShapeTargets "
                    f"has {bsq.GetNumBlendShapes()} targets"
                )

        self.bindings[path] = SkinBinding(
            skeleton_index=skeleton_index,
            joint_indices=np.ascontiguousarray(indices, dtype=np.int32),
            joint_weights=np.ascontiguousarray(weights, dtype=np.float32),
            geom_bind_transform=geom_bind,
            method=method,
            blend_shapes=blend_shapes,
        )
        self._targets[path] = _Target(skeleton_index, query, bsq)

    @staticmethod
    def _to_skeleton_order(query, skel_query, indices, weights, path: str) -> np.ndarray:
        """Map binding-order joint indices to the skeleton's order (what the joint mapper does to transforms)."""
        skel_joints = [str(j) for j in skel_query.GetJointOrder()]
        binding_joints = query.GetJointOrder()
        if binding_joints is None:
            joint_count = len(skel_joints)
            mapping = np.arange(joint_count, dtype=np.int64)
            where = "skeleton " + str(skel_query.GetSkeleton().GetPath())
        else:
            lookup = {name: i for i, name in enumerate(skel_joints)}
            mapping = np.array([lookup.get(str(name), -1) for name in binding_joints], dtype=np.int64)
            joint_count = len(mapping)
            where = "skel:joints"
        bad = (indices < 0) | (indices >= joint_count)
        if np.any(bad):
            first = int(indices[bad][0])
            raise InputError(f"{path}: joint index {first} out of range ({where} has {joint_count} joints)")
        if indices.size == 0:
            return indices.astype(np.int32)
        mapped = mapping[indices]
        missing = (mapped < 0) & (weights != 0)
        if np.any(missing):
            name = binding_joints[int(indices[missing][0])]
            raise InputError(
                f"{path}: skel:joints names joint {name!r}, which skeleton "
                f"{skel_query.GetSkeleton().GetPath()} does not have"
            )
        # Unknown joints with zero weight contribute nothing; any valid index will do.
        return np.where(mapped < 0, 0, mapped).astype(np.int32)

    def binding_for(self, mesh_path) -> SkinBinding | None:
        """The binding of a prim path, or None when it is not skinned."""
        return self.bindings.get(str(mesh_path))

    def pose(self, time) -> SkelPose:
        """Skinning transforms, skeleton-to-world transforms and sub-shape weights at one time code.

        Raises:
            InputError: Non-finite joint transforms, or animation data UsdSkel cannot evaluate.
        """
        t = Usd.TimeCode(time)
        xform_cache = UsdGeom.XformCache(t)
        skinning, to_world = [], []
        for skel, skel_query, skel_prim in zip(self.skeletons, self._skel_queries, self._skel_prims, strict=True):
            xforms = skel_query.ComputeSkinningTransforms(t)
            arr = np.array(xforms, dtype=np.float64).reshape(-1, 4, 4) if xforms is not None else None
            if arr is None or len(arr) != skel.joint_count:
                raise InputError(f"{skel.path}: UsdSkel cannot compute skinning transforms at time {time}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{skel.path}: joint transforms at time {time} contain NaN or infinite values")
            world = np.array(xform_cache.GetLocalToWorldTransform(skel_prim), dtype=np.float64)
            if not np.all(np.isfinite(world)):
                raise InputError(f"{skel.path}: local-to-world transform at time {time} is not finite")
            skinning.append(arr)
            to_world.append(world)

        weights: dict[str, np.ndarray | None] = {}
        anim_weights: dict[int, Vt.FloatArray | None] = {}
        for path, target in self._targets.items():
            weights[path] = None
            if target.blend_shape_query is None:
                continue
            si = target.skeleton_index
            if si not in anim_weights:
                anim = self._skel_queries[si].GetAnimQuery()
                w = anim.ComputeBlendShapeWeights(t) if anim else None
                anim_weights[si] = w if w is not None and len(w) else None
            if anim_weights[si] is None or target.skinning_query.GetBlendShapeMapper() is None:
                continue
            local = target.skinning_query.GetBlendShapeMapper().Remap(anim_weights[si])
            if local is None:
                continue  # null mapper: none of the mesh's blend shapes is animated
            local_np = np.asarray(local, dtype=np.float32)
            if not np.all(np.isfinite(local_np)):
                raise InputError(f"{path}: blend shape weights at time {time} contain NaN or infinite values")
            result = target.blend_shape_query.ComputeSubShapeWeights(local)
            if result is None:
                raise InputError(f"{path}: UsdSkel cannot compute sub-shape weights at time {time}")
            sub_w, _, sub_idx = result
            dense = np.zeros(target.blend_shape_query.GetNumSubShapes(), dtype=np.float32)
            dense[np.asarray(sub_idx, dtype=np.int64)] = np.asarray(sub_w, dtype=np.float32)
            weights[path] = dense
        return SkelPose(skinning, to_world, weights)


def read_skin_bindings(stage: Usd.Stage, mesh_prims=None) -> tuple[list[Skeleton], dict[str, SkinBinding]]:
    """Skeletons and bindings of a stage (see :class:`SkelReader`).

    Args:
        stage: An open ``Usd.Stage``.
        mesh_prims: Prims or prim paths to read; None for every skinned ``Mesh``.

    Returns:
        ``(skeletons, bindings)`` with bindings keyed by prim path string.
    """
    paths = None if mesh_prims is None else [p.GetPath() if hasattr(p, "GetPath") else p for p in mesh_prims]
    reader = SkelReader(stage, paths)
    return reader.skeletons, reader.bindings

"""The disk method on the host: elements, hierarchy refit and occlusion passes for one frame of points.

:class:`DiskOcclusion` holds everything that is fixed for a scene (topology, the grouping, which parts are
open) and, per frame, runs ``elements -> refit -> burial -> visibility`` on the Warp device. Burial (when a closed
part and another part exist) finds each vertex's winding number of the other closed parts: buried receivers are 0
and buried elements stop emitting; after the microbuffer walk, receivers it finds mostly shut also add their own
closed part's winding number (a part folded into itself), which needs no other part. One pass is sharded across
threads: Warp CPU launches run on one thread each and release the GIL.

Two ways to turn the hierarchy into visibility (:attr:`DiskSettings.visibility`):

- ``"microbuffer"`` (default): every receiver rasterises its occluders into a small grid over its cosine-weighted
  hemisphere (Christensen's point-based occlusion), with the exact triangles of close elements. Overlapping
  occluders shadow once, so one pass is right where Bunnell's sum double-shadows, and open parts need no special
  case (inward-wound and buried receivers are 0 without a walk).
- ``"sum"``: Bunnell's sum of element shadow terms, with extra passes that weight each emitter by its own
  accessibility (GPU Gems 2, ch. 14), Hoberock and Jia's exact near field, and winding-number burial.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from warp_ao.adjacency import vertex_triangle_table
from warp_ao.hierarchy import build_hierarchy, burial_flags
from warp_ao.kernels import burial as burial_kernels
from warp_ao.kernels import elements as elements_kernels
from warp_ao.kernels import form_factors as form_factor_kernels
from warp_ao.kernels import hierarchy as hierarchy_kernels
from warp_ao.kernels import microbuffer as microbuffer_kernels
from warp_ao.kernels import shadow_sum as shadow_sum_kernels
from warp_ao.kernels import surface_steps as surface_steps_kernels
from warp_ao.kernels.tuning import (
    BURIAL_NEAR_FIELD,
    BURIAL_REFINE,
    BURIED_WINDING,
    LEAF_MOMENT_SHARE,
    NEAR_REACH,
    SELF_BURIAL_GATE,
)
from warp_ao.microbuffer_cells import cell_cones, cell_samples, cell_sh_table, cell_table, disk_row_masks
from warp_ao.parallel import BalancedRanges, checked_device, default_workers, run_sharded
from warp_ao.scene import InputError
from warp_ao.topology import surface_parts
from warp_ao.transfer import rotation_table

SHADOW_TERMS = {
    "form-factor": form_factor_kernels.SHADOW_FORM_FACTOR,
    "listing-14-1": form_factor_kernels.SHADOW_LISTING_14_1,
}
"""Selectable shadow terms (see :mod:`warp_ao.kernels.form_factors`)."""

COMBINES = ("last", "blend", "weighted-min")
"""How the last two passes are combined into the result."""

VISIBILITIES = ("microbuffer", "sum")
"""How occluders combine: rasterised into a hemisphere buffer, or Bunnell's summed shadow terms with passes."""

MAX_RESOLUTION = math.isqrt(microbuffer_kernels.MAX_CELLS)
"""Largest microbuffer, cells per side: the kernels' fixed buffer of ``MAX_CELLS`` (24 x 24 cells over the unit
disk, 484 inside it)."""

EMITTER_SIDES = ("auto", "back", "front", "both")
"""Which side of an emitter casts shadows; ``auto`` is back for closed parts and both sides for open parts."""


def _checked_points(points, name: str, count: int | None = None) -> np.ndarray:
    """``points`` as float32 [n, 3], finite, and ``count`` of them when given.

    Raises:
        InputError: Another shape or length, or a NaN or infinite coordinate.
    """
    try:
        array = np.asarray(points, dtype=np.float32)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be numbers of shape [vertex_count, 3]: {error}") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError(f"{name} must have shape [vertex_count, 3], got {array.shape}")
    if count is not None and len(array) != count:
        raise InputError(f"{name} must hold {count} points, one per vertex, got {len(array)}")
    if not np.isfinite(array).all():
        raise InputError(f"{name} contain NaN or infinite coordinates")
    return array


def _checked_indices(values, name: str, bound: int, *, shape: str) -> np.ndarray:
    """``values`` as int64, each a whole number in [0, bound).

    Raises:
        InputError: Values that are not whole numbers, or that lie outside [0, bound).
    """
    try:
        array = np.asarray(values)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be whole numbers of shape {shape}: {error}") from None
    if array.dtype == bool or not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise InputError(f"{name} must be whole numbers of shape {shape}, got dtype {array.dtype}")
    if np.issubdtype(array.dtype, np.floating):
        if not np.isfinite(array).all() or (array != np.round(array)).any():
            raise InputError(f"{name} must be whole numbers, got a fractional or non-finite value")
    array = array.astype(np.int64)
    if array.size and (array.min() < 0 or array.max() >= bound):
        raise InputError(f"{name} must lie in [0, {bound}), got values from {array.min()} to {array.max()}")
    return array


@dataclass(frozen=True)
class DiskSettings:
    """Settings of the disk method: the options a user may change. The method's fixed tuning constants are in
    :mod:`warp_ao.kernels.tuning`; the measurements behind both are in ``docs/history.md``.

    Attributes:
        visibility: One of :data:`VISIBILITIES`.
        resolution: Cells per side of the microbuffer (``visibility="microbuffer"``), 2 to :data:`MAX_RESOLUTION`.
            Finer cells near the horizon give occluders that lie one behind another there cells of their own. A
            coarse rim cell spans many degrees of elevation and sums their footprints where the nearest hides the
            rest (seen from a finger, the fingers beside it). Cost grows with the cell count.
        passes: Occlusion passes of ``visibility="sum"``; pass k > 1 weights each emitter by its own accessibility
            from pass k - 1. The microbuffer needs one pass.
        shadow_term: ``"form-factor"`` or ``"listing-14-1"`` (``visibility="sum"``).
        refine: Descend into a group when closer than ``refine`` bounding radii; ``math.inf`` is brute force.
        max_solid_angle: Also descend into a group whose area over squared distance (about the solid angle it
            subtends, steradians) exceeds this: an error-driven criterion; ``math.inf`` turns it off. The default
            brings the demo's and CesiumMan's own temporal noise under the reference's. A crowd, whose receivers
            open distant figures much farther out, pays most for it: 0.1 suits a crowd that can spare accuracy.
        emitter_side: One of :data:`EMITTER_SIDES`. For the microbuffer it picks which side of a group counts for
            its projected area (a closed part is seen once, through its back-facing side).
        leaf_size: Elements per lowest group.
        branching: Children per inner node.
        buried: Fade receivers inside other closed parts (winding numbers
            :data:`warp_ao.kernels.tuning.BURIED_WINDING`) to accessibility 0, which is what every ray from there
            finds. With the sum it also stops them shadowing others twice; with the microbuffer it closes the few per
            cent of gaps its far footprints leave in an enclosure, and a receiver buried in full is not walked. The
            emitted area of elements there fades to 0 as well: the enclosing surface already shadows every ray from
            outside that would meet them. With the microbuffer a receiver inside its own part (a fold) fades too
            (:data:`warp_ao.kernels.tuning.SELF_BURIAL_GATE`); its element keeps emitting.
        near_field: Elements closer than this many disk radii shadow with their exact triangles: rasterised through
            each cell's rays (microbuffer, see ``elevation_step``), or as horizon-clipped form factors (sum;
            Hoberock & Jia's near field). With the sum, 0 keeps disks everywhere; the microbuffer rasterises an
            element's triangles within :data:`warp_ao.kernels.tuning.NEAR_REACH` times its reach whatever this is.
        near_field_other: Microbuffer: the near field for elements of other parts than the receiver's (never less
            than ``near_field``). Far footprints of different parts in one cell can only be combined by a fixed rule,
            and parts that lie one behind another near the horizon (fingers beside fingers, a stack of plates) or
            tile a cell side by side follow neither rule exactly: their exact triangles make a union of the cell's
            rays. The default brings the own temporal noise of the contact scenes under the references'; a
            character of one part pays nothing for it.
        elevation_step: Microbuffer near field: a cell whose directions span more than this in sine of elevation
            (towards the rim; the outermost reach from the horizon to 0.44 at 24 x 24) gets one ray per step of its
            span, and every cell at least :data:`warp_ao.kernels.tuning.MIN_CELL_RAYS` at distinct heights and
            azimuths, instead of one ray through its centroid, which misses occluders near the horizon and flips
            the whole cell when an edge crosses it; ``math.inf`` gives every cell one ray.
        combine: ``visibility="sum"``: how the last two passes make the result: ``"last"`` (the last pass), ``"blend"``
            (0.6 last + 0.4 previous, the GPU Gems 2 CD), ``"weighted-min"`` (0.7 min + 0.3 max, GPU Gems 3).
    """

    visibility: str = "microbuffer"
    resolution: int = 24
    passes: int = 2
    shadow_term: str = "form-factor"
    refine: float = 3.0
    emitter_side: str = "auto"
    leaf_size: int = 4
    branching: int = 4
    buried: bool = True
    near_field: float = 4.0
    near_field_other: float = 7.0
    combine: str = "last"
    max_solid_angle: float = 0.05
    elevation_step: float = 0.1

    def updated(self, **options) -> DiskSettings:
        """A copy with the options that are not None replaced, validated."""
        settings = dataclasses.replace(self, **{k: v for k, v in options.items() if v is not None})
        settings.validate()
        return settings

    def validate(self) -> None:
        """Raise :class:`InputError` for out-of-range settings."""
        if self.visibility not in VISIBILITIES:
            raise InputError(f"unknown visibility {self.visibility!r}; choose from {', '.join(VISIBILITIES)}")
        for name in ("resolution", "passes", "leaf_size", "branching"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise InputError(f"{name} must be a whole number, got {value!r}")
        if not 2 <= self.resolution <= MAX_RESOLUTION:
            raise InputError(f"resolution must be 2 to {MAX_RESOLUTION} cells, got {self.resolution}")
        if self.leaf_size < 1:
            raise InputError(f"leaf_size must be at least 1 element, got {self.leaf_size}")
        if self.branching < 2:
            raise InputError(f"branching must be at least 2 children, got {self.branching}")
        if self.passes < 1:
            raise InputError(f"passes must be at least 1, got {self.passes}")
        if self.shadow_term not in SHADOW_TERMS:
            raise InputError(f"unknown shadow term {self.shadow_term!r}; choose from {', '.join(SHADOW_TERMS)}")
        if not self.refine >= 1.0:
            raise InputError(f"refine must be >= 1 bounding radius, got {self.refine}")
        if not self.max_solid_angle >= 0.0:
            raise InputError(f"max_solid_angle must be >= 0 steradians, got {self.max_solid_angle}")
        if not self.near_field >= 0.0:
            raise InputError(f"near_field must be >= 0 disk radii, got {self.near_field}")
        if not self.near_field_other >= 0.0:
            raise InputError(f"near_field_other must be >= 0 disk radii, got {self.near_field_other}")
        if not self.elevation_step > 0.0:
            raise InputError(f"elevation_step must be > 0, got {self.elevation_step}")
        if self.combine not in COMBINES:
            raise InputError(f"unknown pass combination {self.combine!r}; choose from {', '.join(COMBINES)}")
        if self.emitter_side not in EMITTER_SIDES:
            raise InputError(f"unknown emitter side {self.emitter_side!r}; choose from {', '.join(EMITTER_SIDES)}")


class DiskOcclusion:
    """Per-frame disk-based accessibility for a fixed set of triangle meshes.

    Args:
        triangles: Triangle vertex indices into the concatenated vertices, shape [triangle_count, 3].
        rest_points: Rest-pose vertex positions (world units), shape [vertex_count, 3]; used for grouping and
            for finding open parts.
        mesh_vertex_start: First vertex of each mesh plus the end, shape [mesh_count + 1].
        receivers: Vertices whose accessibility is returned, shape [receiver_count]; default all.
        settings: Disk-method settings.
        workers: Threads one pass is sharded across; default every core.
        device: Warp device.
        template: Another instance over the same triangles, grouping points and settings whose host-side parts,
            hierarchy and triangle tables this one shares (read-only) instead of building them again: the second
            and later bakers of a multi-threaded bake.

    Raises:
        InputError: Points that are not [vertex_count, 3] or not finite; triangles that are not [triangle_count, 3]
            whole numbers in [0, vertex_count); mesh starts that do not rise from 0 to vertex_count; receivers
            outside [0, vertex_count); fewer than 1 worker; invalid settings.
    """

    def __init__(
        self,
        triangles: np.ndarray,
        rest_points: np.ndarray,
        mesh_vertex_start: np.ndarray | None = None,
        *,
        receivers: np.ndarray | None = None,
        settings: DiskSettings | None = None,
        workers: int | None = None,
        device: str = "cpu",
        template: DiskOcclusion | None = None,
        transfer_coefficients: int = 0,
    ):
        self.settings = settings or DiskSettings()
        self.settings.validate()
        self.device = checked_device(device)
        self.workers = workers or default_workers()
        rest = _checked_points(rest_points, "rest_points")
        self.vertex_count = len(rest)
        tris = _checked_indices(triangles, "triangles", self.vertex_count, shape="[triangle_count, 3]")
        if not (tris.ndim == 2 and tris.shape[1] == 3) and not (tris.ndim == 1 and tris.size % 3 == 0):
            raise InputError(f"triangles must have shape [triangle_count, 3], got {tris.shape}")
        tris = tris.reshape(-1, 3).astype(np.int32)
        if mesh_vertex_start is None:
            mesh_vertex_start = np.array([0, self.vertex_count])
        mesh_vertex_start = _checked_indices(
            mesh_vertex_start, "mesh_vertex_start", self.vertex_count + 1, shape="[mesh_count + 1]"
        )
        if (
            mesh_vertex_start.ndim != 1
            or len(mesh_vertex_start) < 2
            or mesh_vertex_start[0] != 0
            or mesh_vertex_start[-1] != self.vertex_count
            or (np.diff(mesh_vertex_start) < 0).any()
        ):
            raise InputError(
                f"mesh_vertex_start must rise from 0 to the vertex count {self.vertex_count}, shape [mesh_count + 1]"
            )
        if receivers is not None:
            receivers = _checked_indices(receivers, "receivers", self.vertex_count, shape="[receiver_count]")
            if receivers.ndim != 1:
                raise InputError(f"receivers must have shape [receiver_count], got {receivers.shape}")
        if workers is not None and (
            isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1
        ):
            raise InputError(f"workers must be a whole number of at least 1, got {workers!r}")
        if template is not None:
            # Only the grouping's settings shape what a template shares (the target-error check's presets share one).
            grouping = ("leaf_size", "branching")
            same = all(getattr(template.settings, k) == getattr(self.settings, k) for k in grouping)
            if not same or template.vertex_count != self.vertex_count:
                raise ValueError("a template must have the same grouping settings and vertex count")
            self.vertex_orientation, self.hierarchy = template.vertex_orientation, template.hierarchy
            tri_start, tri_ids = template._tri_table
            self.ray_offset = template.ray_offset
        else:
            # Welded connected parts: closed outward, closed inward, or open; the grouping keeps parts apart.
            part, self.vertex_orientation = surface_parts(rest, tris)
            self.hierarchy = build_hierarchy(
                rest,
                mesh_vertex_start,
                part=part,
                leaf_size=self.settings.leaf_size,
                branching=self.settings.branching,
            )
            tri_start, tri_ids = vertex_triangle_table(tris, self.vertex_count)
            # Near-field rays start this far above the surface (the ray tracer's default for the same scene); the
            # baker's ray-traced methods take it too, so that both start from the same points every frame.
            extent = np.ptp(rest, axis=0) if len(rest) else np.zeros(3)
            self.ray_offset = 1.0e-4 * max(float(np.linalg.norm(extent)), 1.0e-12)
        self._tri_table = (tri_start, tri_ids)
        h = self.hierarchy
        node_count = h.node_count

        side = self._node_sides()
        with wp.ScopedDevice(device):
            self._triangles = wp.array(tris.reshape(-1), dtype=wp.int32)
            self._tri_start = wp.array(tri_start, dtype=wp.int32)
            self._tri_ids = wp.array(tri_ids, dtype=wp.int32)
            self._vertex_node = wp.array(h.vertex_node, dtype=wp.int32)
            self._node_skip = wp.array(h.node_skip, dtype=wp.int32)
            self._levels = [wp.array(level, dtype=wp.int32) for level in h.levels]
            self._node_side = wp.array(side, dtype=wp.int32)
            self._node_part = wp.array(h.node_part, dtype=wp.int32)
            self._node_vertex = wp.array(h.node_vertex, dtype=wp.int32)
            self._vertex_orientation = wp.array(self.vertex_orientation.astype(np.float32), dtype=wp.float32)
            self.node_dipole = wp.zeros(node_count, dtype=wp.vec3)
            self.node_flux = wp.zeros(node_count, dtype=wp.vec3)
            self.node_moment = wp.zeros(node_count, dtype=elements_kernels.normal_moment_t)
            self.node_quartic = wp.zeros((node_count, elements_kernels.QUARTIC_ENTRIES), dtype=wp.float32)
            cell_weight, cell_point = cell_table(self.settings.resolution)
            self._cell_weight = wp.array(cell_weight, dtype=wp.float32)
            self._cell_row_inside = wp.array(disk_row_masks(cell_weight, self.settings.resolution), dtype=wp.int32)
            inverse = np.zeros_like(cell_weight, dtype=np.float32)
            inside = cell_weight > 0.0
            inverse[inside] = 1.0 / (np.pi * cell_weight[inside].astype(np.float32))
            self._cell_inverse_weight = wp.array(inverse, dtype=wp.float32)
            self._cell_point = wp.array(cell_point, dtype=wp.vec3)
            sample_start, sample_point = cell_samples(self.settings.resolution, self.settings.elevation_step)
            self._cell_sample_start = wp.array(sample_start, dtype=wp.int32)
            self._cell_sample = wp.array(sample_point, dtype=wp.vec3)
            self._cell_cone = wp.array(
                cell_cones(self.settings.resolution, self.settings.elevation_step), dtype=wp.vec4
            )
            self._disk_cells = int(np.count_nonzero(cell_weight > 0.0))
            # Radiance transfer (the microbuffer's): each cell's SH means, and the rotation into world axes.
            self.transfer_coefficients = int(transfer_coefficients)
            if self.transfer_coefficients not in (0, 9, 16):
                raise ValueError(f"transfer_coefficients must be 0, 9 or 16, got {transfer_coefficients}")
            if self.transfer_coefficients and self.settings.visibility != "microbuffer":
                raise ValueError("the radiance transfer needs the microbuffer visibility")
            count = self.transfer_coefficients
            directions, rotation = rotation_table(count) if count else (np.zeros((0, 3)), np.zeros((0, 0)))
            self._cell_sh = wp.array(
                cell_sh_table(self.settings.resolution, count) if count else np.zeros((0, 0)),
                dtype=wp.float32,
            )
            self._sh_directions = wp.array(directions, dtype=wp.vec3)
            self._sh_inverse = wp.array(rotation, dtype=wp.float32)
            self.node_position = wp.zeros(node_count, dtype=wp.vec3)
            self.node_normal = wp.zeros(node_count, dtype=wp.vec3)
            self.node_area = wp.zeros(node_count, dtype=wp.float32)
            self.node_radius = wp.zeros(node_count, dtype=wp.float32)
            self.node_reach = wp.zeros(node_count, dtype=wp.float32)
            self.node_near = wp.zeros(node_count, dtype=wp.vec2)
            self.node_centroid_offset = wp.zeros(node_count, dtype=wp.vec3)
            self.node_spread = wp.zeros(node_count, dtype=elements_kernels.normal_moment_t)
            self._ones = wp.ones(node_count, dtype=wp.float32)
            self._node_weight = wp.ones(node_count, dtype=wp.float32)
            self._node_weight_back = wp.ones(node_count, dtype=wp.float32)
            # Elements whose shadow can block light from their back side need that side's accessibility too.
            back_sides = [int(elements_kernels.SIDE_BOTH), int(elements_kernels.SIDE_INVERTED)]
            two_sided = np.nonzero(np.isin(side[h.vertex_node], back_sides))[0]
            self._two_sided_node = wp.array(h.vertex_node[two_sided], dtype=wp.int32)
            self._back_accessibility = wp.zeros(len(two_sided), dtype=wp.float32)
            self._back_bent = wp.zeros(len(two_sided), dtype=wp.vec3)
            self._back_winding = wp.zeros(len(two_sided), dtype=wp.float32)
            self._all_accessibility = wp.zeros(self.vertex_count, dtype=wp.float32)
            self._all_bent = wp.zeros(self.vertex_count, dtype=wp.vec3)
            self._all_winding = wp.zeros(self.vertex_count, dtype=wp.float32)
            # Burial by other parts needs a closed part and another part that it could enclose (or be enclosed by);
            # a closed part alone can still fold into itself (the self-burial pass after the walk).
            closed = self.settings.buried and bool((self.vertex_orientation != 0).any())
            leaf_parts = h.node_part[h.node_vertex >= 0]
            # (Not len(np.unique(...)) > 1: numpy 2.4's plain unique imports numpy.ma, 80 ms on the first call.)
            self._burial = closed and bool((leaf_parts != leaf_parts[0]).any())
            self._self_burial = closed
            self._vertex_winding = wp.zeros(self.vertex_count, dtype=wp.float32)
            self._surface_step = wp.zeros(self.vertex_count, dtype=wp.vec3)
            if closed:
                flags = burial_flags(h.node_skip, h.node_vertex, h.node_part, self.vertex_orientation)
                self._node_burial_flags = wp.array(flags, dtype=wp.int32)
                # The burial walks' arrays, bundled once: the struct holds the arrays, so each frame's refit shows.
                self._burial_tree = burial_kernels.burial_tree(
                    node_skip=self._node_skip,
                    node_position=self.node_position,
                    node_normal=self.node_normal,
                    node_area=self.node_area,
                    node_radius=self.node_radius,
                    node_reach=self.node_reach,
                    node_dipole=self.node_dipole,
                    node_part=self._node_part,
                    node_burial_flags=self._node_burial_flags,
                    node_vertex=self._node_vertex,
                    vertex_node=self._vertex_node,
                    vertex_orientation=self._vertex_orientation,
                    vertex_step=self._surface_step,
                    triangles=self._triangles,
                    vertex_triangle_start=self._tri_start,
                    vertex_triangles=self._tri_ids,
                )
            if receivers is None:
                self.receivers = np.arange(self.vertex_count)
                self._receiver_node = self._vertex_node
            else:
                self.receivers = np.asarray(receivers, dtype=np.int64)
                self._receiver_node = wp.array(h.vertex_node[self.receivers], dtype=wp.int32)
            self._accessibility = wp.zeros(len(self.receivers), dtype=wp.float32)
            self._bent = wp.zeros(len(self.receivers), dtype=wp.vec3)
            self._winding = wp.zeros(len(self.receivers), dtype=wp.float32)
            self._walk_count = wp.zeros(len(self.receivers), dtype=wp.vec3i)
            self._transfer = wp.zeros((len(self.receivers) if count else 0, count), dtype=wp.float32)
        self._microbuffer_arrays = self._bundle_microbuffer_arrays()
        self._microbuffer_settings = microbuffer_kernels.microbuffer_settings(
            resolution=self.settings.resolution,
            refine=self.settings.refine,
            max_solid_angle=min(self.settings.max_solid_angle, 1.0e30),
            near_field=self.settings.near_field,
            near_field_other=self.settings.near_field_other,
            near_reach=NEAR_REACH,
            leaf_share=LEAF_MOMENT_SHARE,
            ray_offset=self.ray_offset,
            buried=BURIED_WINDING if self.settings.buried else None,
            disk_cells=self._disk_cells,
        )
        # Load (compile or fetch from the kernel cache) before threads race to do it.
        for module in (
            elements_kernels,
            surface_steps_kernels,
            hierarchy_kernels,
            burial_kernels,
            microbuffer_kernels,
            shadow_sum_kernels,
        ):
            wp.load_module(module, device=device)
        self._pool = ThreadPoolExecutor(self.workers) if self.workers > 1 else None
        # The microbuffer's receivers, one contiguous range per thread, re-cut every frame to equal measured times;
        # and each range's packed launches (the walk, then the self-burial pass where there is one), re-aimed at the
        # range's receivers before each replay.
        self._microbuffer_ranges = BalancedRanges(self._receiver_node.shape[0], self.workers)
        # (slot, gathering): [launches, (first receiver, count) aimed at]
        self._recorded_microbuffer: dict[tuple[int, bool], list] = {}
        self._recorded_gather_target: wp.array | None = None  # what the packed gathering launches write
        self._recorded_update: tuple[wp.array, list[wp.Launch]] | None = None  # (points, launches)
        self._recorded_refit: list[wp.Launch] | None = None
        # The gather's radiosity per node and an all-ones albedo, made on its first call.
        self._node_value: wp.array | None = None
        self._unit_albedo: wp.array | None = None

    def _bundle_microbuffer_arrays(self) -> tuple:
        """The microbuffer walk's arrays in its structs, bundled once: they hold the arrays themselves, which every
        frame refills in place. Returns ``(nodes, surface, cells, outputs)``."""
        k = microbuffer_kernels
        nodes = k.fill_struct(
            hierarchy_kernels.HierarchyArrays,
            skip=self._node_skip,
            position=self.node_position,
            normal=self.node_normal,
            area=self.node_area,
            radius=self.node_radius,
            flux=self.node_flux,
            moment=self.node_moment,
            quartic=self.node_quartic,
            reach=self.node_reach,
            near=self.node_near,
            centroid_offset=self.node_centroid_offset,
            spread=self.node_spread,
            side=self._node_side,
            part=self._node_part,
            dipole=self.node_dipole,
            vertex=self._node_vertex,
        )
        surface = k.fill_struct(
            hierarchy_kernels.SurfaceArrays,
            vertex_node=self._vertex_node,
            vertex_orientation=self._vertex_orientation,
            vertex_winding=self._vertex_winding,
            vertex_step=self._surface_step,
            triangles=self._triangles,
            vertex_triangle_start=self._tri_start,
            vertex_triangles=self._tri_ids,
        )
        cells = k.fill_struct(
            k.CellArrays,
            weight=self._cell_weight,
            row_inside=self._cell_row_inside,
            inverse_weight=self._cell_inverse_weight,
            point=self._cell_point,
            sample_start=self._cell_sample_start,
            sample=self._cell_sample,
            cone=self._cell_cone,
            sh=self._cell_sh,
            sh_directions=self._sh_directions,
            sh_inverse=self._sh_inverse,
        )
        outputs = k.receiver_outputs(
            self._accessibility, self._bent, self._walk_count, self._transfer, device=self.device
        )
        return nodes, surface, cells, outputs

    def _node_sides(self) -> np.ndarray:
        """Shadow-casting side of every node (``SIDE_*``), decided per welded connected part."""
        h = self.hierarchy
        k = elements_kernels
        mode = self.settings.emitter_side
        if mode != "auto":
            value = {"back": k.SIDE_BACK, "front": k.SIDE_FRONT, "both": k.SIDE_BOTH}[mode]
            return np.full(h.node_count, int(value), dtype=np.int32)
        by_orientation = np.array([int(k.SIDE_INVERTED), int(k.SIDE_BOTH), int(k.SIDE_BACK)], dtype=np.int32)
        leaves = h.node_vertex >= 0
        leaf_side = np.full(h.node_count, -1, dtype=np.int32)
        leaf_side[leaves] = by_orientation[self.vertex_orientation[h.node_vertex[leaves]] + 1]
        # Parts are whole subtrees, so most inner nodes hold one part; a node over several takes the side most of
        # its leaves have.
        side = leaf_side.copy()
        inner = np.nonzero(~leaves)[0]
        counts = []
        for value in by_orientation:
            prefix = np.concatenate([[0], np.cumsum(leaf_side == value)])
            counts.append(prefix[h.node_skip[inner]] - prefix[inner])
        side[inner] = by_orientation[np.argmax(np.stack(counts), axis=0)]
        return side

    def close(self) -> None:
        """Stop the worker threads."""
        pool = getattr(self, "_pool", None)  # absent when __init__ failed early
        if pool is not None:
            pool.shutdown()
            self._pool = None

    def __del__(self):
        self.close()

    def update(self, points) -> None:
        """Recompute elements and refit the hierarchy for this frame's points.

        Args:
            points: World-space vertex positions, shape [vertex_count, 3]: a numpy array (checked to be finite) or a
                vec3 ``wp.array`` of vertex_count on this device (its values are the caller's to check: reading
                them back would cost a copy every frame).

        Raises:
            InputError: Points of another shape, length, dtype or device, or (numpy) NaN or infinite coordinates.
        """
        if isinstance(points, wp.array):
            self._check_vertex_array(points, "points")
        else:
            points = wp.array(_checked_points(points, "points", self.vertex_count), dtype=wp.vec3, device=self.device)
        if self.vertex_count == 0:
            return
        # The same points array every frame (a baker's, refilled in place): replay the launches packed for it
        # (packing a launch's arguments costs 30-60 us of Python, a sizeable share of a small mesh's frame).
        if self._recorded_update is None or self._recorded_update[0] is not points:
            self._recorded_update = (points, self._record_update(points))
        for command in self._recorded_update[1]:
            command.launch()
        self._refit()
        if self._burial:
            self._bury()

    _FRAME_ARRAYS = (
        "node_position",
        "node_normal",
        "node_area",
        "node_radius",
        "node_dipole",
        "node_flux",
        "node_moment",
        "node_quartic",
        "node_reach",
        "node_centroid_offset",
        "node_spread",
        "_vertex_winding",
        "_surface_step",
    )
    """What :meth:`update` computes for a frame before the walks (elements, surface steps, burial and the refit
    groups), except the near radii (``node_near``), which the walk settings decide."""

    def frame_state(self) -> dict[str, wp.array]:
        """A copy of this frame's elements, groups and burial (after :meth:`update`), for :meth:`adopt_frame`."""
        return {name: wp.clone(getattr(self, name)) for name in self._FRAME_ARRAYS}

    def adopt_frame(self, state: dict[str, wp.array]) -> None:
        """Take a frame from another instance's :meth:`frame_state` instead of :meth:`update`: the same triangles,
        grouping and burial, other walk settings (the target error's presets). The groups are refit with this
        instance's near field, so the result is :meth:`update`'s bit for bit (the refit after burial reads only
        the elements), without its elements and burial walks."""
        for name in self._FRAME_ARRAYS:
            wp.copy(getattr(self, name), state[name])
        if self.vertex_count:
            self._refit()

    def _record_update(self, points) -> list[wp.Launch]:
        """The packed launches of :meth:`update` before the refit: elements, then surface steps."""
        elements = elements_kernels.compute_elements(
            points,
            self._triangles,
            self._tri_start,
            self._tri_ids,
            self._vertex_node,
            self._vertex_orientation,
            self.node_position,
            self.node_normal,
            self.node_area,
            self.node_radius,
            self.node_dipole,
            self.node_flux,
            self.node_moment,
            self.node_quartic,
            self.node_reach,
            self.node_centroid_offset,
            self.node_spread,
            device=self.device,
            record_cmd=True,
        )
        steps = surface_steps_kernels.surface_steps(
            self._vertex_node,
            self.node_position,
            self.node_normal,
            self._triangles,
            self._tri_start,
            self._tri_ids,
            self._surface_step,
            device=self.device,
            record_cmd=True,
        )
        return [elements, steps]

    def _refit(self) -> None:
        """Every group from its children, deepest level first (launches packed once and replayed)."""
        if self._recorded_refit is None:
            self._recorded_refit = self._record_refit()
        for command in self._recorded_refit:
            command.launch()

    def _record_refit(self) -> list[wp.Launch]:
        return hierarchy_kernels.refit_nodes(
            self._levels,
            self._node_skip,
            self.node_position,
            self.node_normal,
            self.node_area,
            self.node_radius,
            self.node_dipole,
            self.node_flux,
            self.node_moment,
            self.node_quartic,
            self.node_reach,
            self.node_centroid_offset,
            self.node_spread,
            self.node_near,
            near_field=self.settings.near_field,
            near_field_other=self.settings.near_field_other,
            near_reach=NEAR_REACH,
            device=self.device,
            record_cmd=True,
        )

    def _bury(self) -> None:
        """Winding numbers of the other closed parts at every vertex; buried elements stop emitting."""

        def launch(first: int, n: int) -> None:
            burial_kernels.burial_pass(
                self._burial_tree,
                self._vertex_winding,
                refine=BURIAL_REFINE,
                near_field=BURIAL_NEAR_FIELD,
                ray_offset=self.ray_offset,
                vertex_start=first,
                vertex_count=n,
                device=self.device,
            )

        run_sharded(launch, self.vertex_count, workers=self.workers, device=self.device, pool=self._pool)
        hierarchy_kernels.bury_emitters(
            self._vertex_node,
            self._vertex_winding,
            self.node_area,
            self.node_flux,
            self.node_moment,
            self.node_quartic,
            self.node_spread,
            buried=BURIED_WINDING,
            device=self.device,
        )
        # Groups again, from the elements that still emit (the winding dipoles stay as the burial walk used them).
        self._refit()

    def _microbuffer(self, radiance=None) -> None:
        """The microbuffer walk of every receiver, gathering ``radiance`` (a ``RadianceArrays``) as well if given."""

        def record(first: int, n: int):
            return microbuffer_kernels.microbuffer_pass(
                self._receiver_node,
                *self._microbuffer_arrays,
                settings=self._microbuffer_settings,
                radiance=radiance,
                receiver_start=first,
                receiver_count=n,
                device=self.device,
                record_cmd=True,
            )

        def record_self_burial(first: int, n: int):
            return burial_kernels.self_burial_pass(
                self._receiver_node,
                self._burial_tree,
                self._vertex_winding,
                self._accessibility,
                refine=BURIAL_REFINE,
                near_field=BURIAL_NEAR_FIELD,
                ray_offset=self.ray_offset,
                buried=BURIED_WINDING,
                gate=SELF_BURIAL_GATE,
                receiver_start=first,
                receiver_count=n,
                device=self.device,
                record_cmd=True,
            )

        def launch(first: int, n: int) -> None:
            # Every other argument stays the same from frame to frame (the arrays are refilled in place), so each
            # range's launches are packed on the first frame and replayed with the range's first receiver and count:
            # packing the arguments again would cost Python time every frame.
            slot = (first_to_slot[first], radiance is not None)
            aimed = self._recorded_microbuffer.get(slot)
            if aimed is None:
                commands = [record(first, n)]
                if self._self_burial:
                    commands.append(record_self_burial(first, n))
                aimed = self._recorded_microbuffer[slot] = [commands, (first, n)]
            commands, at = aimed
            if at != (first, n):
                for command in commands:
                    command.set_dim(n)
                    command.set_param_by_name("receiver_offset", first)
                aimed[1] = (first, n)
            for command in commands:
                command.launch()

        if self._receiver_node.shape[0] == 0:
            return
        if radiance is not None and self._recorded_gather_target is not radiance.gathered:
            # The packed gathering launches hold the arrays they write: pack them again for another target.
            self._recorded_microbuffer = {key: value for key, value in self._recorded_microbuffer.items() if not key[1]}
            self._recorded_gather_target = radiance.gathered
        first_to_slot = {first: slot for slot, (first, _) in enumerate(self._microbuffer_ranges.ranges())}
        self._microbuffer_ranges.run(launch, self._pool, device=self.device)

    def gather(self, irradiance: wp.array, out: wp.array, *, albedo: wp.array | None = None) -> None:
        """One bounce of light through the microbuffer's visibility, at every vertex, for the last :meth:`update`.

        Every vertex reflects ``albedo * irradiance`` from its front side (its radiosity, ``pi`` times its radiance);
        groups take their elements' area-weighted mean. Each vertex's microbuffer then takes the radiosity of what
        covers each of its cells (:func:`warp_ao.kernels.microbuffer.microbuffer_pass` with ``radiance``), with this
        instance's cells and near field whatever its ``visibility``. :meth:`compute` with ``gather=`` does the same
        in the accessibility's own walk.

        Args:
            irradiance: Irradiance of every vertex, vec3 ``wp.array`` of shape [vertex_count] on this device.
            out: The irradiance each vertex gathers (written), vec3 ``wp.array`` of shape [vertex_count].
            albedo: Per-vertex albedo in [0, 1], vec3 ``wp.array`` of shape [vertex_count]; None for 1 (then
                ``irradiance`` is the radiosity itself).

        Raises:
            InputError: Arrays of another shape, dtype or device.
        """
        radiance = self._radiance(irradiance, out, albedo)
        if radiance is None:
            return
        k = microbuffer_kernels
        nodes, surface, cells, _ = self._microbuffer_arrays
        outputs = k.receiver_outputs(self._all_accessibility, self._all_bent, device=self.device)

        def launch(first: int, n: int) -> None:
            k.microbuffer_pass(
                self._vertex_node,
                nodes,
                surface,
                cells,
                outputs,
                settings=self._microbuffer_settings,
                radiance=radiance,
                receiver_start=first,
                receiver_count=n,
                device=self.device,
            )

        run_sharded(launch, self.vertex_count, workers=self.workers, device=self.device, pool=self._pool)

    def walk_arrays(self) -> tuple:
        """The hierarchy's and the surface's arrays as the walks read them, refilled in place every frame:
        ``(HierarchyArrays, SurfaceArrays)`` of :mod:`warp_ao.kernels.hierarchy` (for the lighting's own walks)."""
        nodes, surface, _, _ = self._microbuffer_arrays
        return nodes, surface

    @property
    def gathers_in_walk(self) -> bool:
        """Whether :meth:`compute` can gather a bounce in its own walk: the microbuffer visibility, with every
        vertex a receiver (the bounce after needs every vertex's light)."""
        return self.settings.visibility == "microbuffer" and self._receiver_node is self._vertex_node

    def _radiance(self, irradiance, out, albedo):
        """The gather's :class:`~warp_ao.kernels.microbuffer.RadianceArrays`, every node's radiosity refit from
        ``albedo * irradiance`` (None when there are no vertices)."""
        if albedo is None:
            if self._unit_albedo is None:
                self._unit_albedo = wp.ones(self.vertex_count, dtype=wp.vec3, device=self.device)
            albedo = self._unit_albedo
        for name, array in (("irradiance", irradiance), ("out", out), ("albedo", albedo)):
            self._check_vertex_array(array, name)
        if self.vertex_count == 0:
            return None
        # (Imported here: parsing the lighting kernels costs an unlit bake's start-up about 0.05 s.)
        from warp_ao.kernels import lighting as lighting_kernels

        if self._node_value is None:
            self._node_value = wp.zeros(self.hierarchy.node_count, dtype=wp.vec3, device=self.device)
        lighting_kernels.refit_values(
            self._levels,
            self._node_skip,
            self._vertex_node,
            self.node_area,
            albedo,
            irradiance,
            self._node_value,
            device=self.device,
        )
        return microbuffer_kernels.radiance_arrays(self._node_value, out)

    def _check_vertex_array(self, array, name: str) -> None:
        """Raise :class:`InputError` unless ``array`` is a vec3 ``wp.array`` of one entry per vertex on this device."""
        if not isinstance(array, wp.array) or array.dtype != wp.vec3 or array.shape != (self.vertex_count,):
            got = f"{array.shape} of {array.dtype}" if isinstance(array, wp.array) else type(array).__name__
            raise InputError(f"{name} must be a wp.array of {self.vertex_count} wp.vec3, got {got}")
        if array.device != wp.get_device(self.device):
            raise InputError(f"{name} must be on device {self.device}, got {array.device}")

    def _pass(self, receiver_node, weight, weight_back, accessibility, bent, winding, normal_sign=1.0) -> None:
        count = receiver_node.shape[0]
        shadow = int(SHADOW_TERMS[self.settings.shadow_term])

        nodes, surface, _, _ = self._microbuffer_arrays

        def launch(first: int, n: int) -> None:
            shadow_sum_kernels.occlusion_pass(
                receiver_node,
                nodes,
                surface,
                weight,
                weight_back,
                accessibility,
                bent,
                winding,
                shadow=shadow,
                refine=self.settings.refine,
                near_field=self.settings.near_field,
                max_solid_angle=min(self.settings.max_solid_angle, 1.0e30),
                normal_sign=normal_sign,
                buried=BURIED_WINDING if self.settings.buried else None,
                receiver_start=first,
                receiver_count=n,
                device=self.device,
            )

        run_sharded(launch, count, workers=self.workers, device=self.device, pool=self._pool)

    def compute(self, points=None, *, gather=None) -> tuple[np.ndarray, np.ndarray]:
        """Accessibility and bent normals of the receivers for one frame.

        Args:
            points: World-space vertex positions, shape [vertex_count, 3]; None reuses the last :meth:`update`.
            gather: ``(irradiance, out, albedo)`` to gather one bounce of that light in the same walk, as
                :meth:`gather` does (the same values), where :attr:`gathers_in_walk` holds; the accessibility is the
                same bit for bit.

        Raises:
            ValueError: ``gather`` where :attr:`gathers_in_walk` does not hold.

        Returns:
            ``(accessibility, bent_normal)``: per-receiver accessibility in [0, 1], float32, shape
            [receiver_count], and unit bent normals in world space, float32, shape [receiver_count, 3].
        """
        if points is not None:
            self.update(points)
        if gather is not None:
            if not self.gathers_in_walk:
                raise ValueError("gathering in the walk needs the microbuffer visibility and every vertex a receiver")
            irradiance, out, albedo = gather
            self._microbuffer(self._radiance(irradiance, out, albedo))
            return self._accessibility.numpy().copy(), self._bent.numpy().copy()
        if self.settings.visibility == "microbuffer":
            self._microbuffer()
            return self._accessibility.numpy().copy(), self._bent.numpy().copy()
        passes = self.settings.passes
        weight = weight_back = self._ones
        for _ in range(passes - 1):
            # Every element is an emitter, so intermediate passes need every element's accessibility, and
            # two-sided elements also that of their back side.
            self._pass(
                self._vertex_node, weight, weight_back, self._all_accessibility, self._all_bent, self._all_winding
            )
            if self._two_sided_node.shape[0] > 0:
                self._pass(
                    self._two_sided_node,
                    weight,
                    weight_back,
                    self._back_accessibility,
                    self._back_bent,
                    self._back_winding,
                    -1.0,
                )
            for receivers, values, target in (
                (self._vertex_node, self._all_accessibility, self._node_weight),
                (self._two_sided_node, self._back_accessibility, self._node_weight_back),
            ):
                if receivers.shape[0] == 0:
                    continue
                shadow_sum_kernels.scatter_weights(receivers, values, target, device=self.device)
                hierarchy_kernels.refit_weights(
                    self._levels, self._node_skip, self.node_area, target, device=self.device
                )
            weight, weight_back = self._node_weight, self._node_weight_back
        self._pass(self._receiver_node, weight, weight_back, self._accessibility, self._bent, self._winding)
        accessibility = self._accessibility.numpy().copy()
        if passes > 1 and self.settings.combine != "last":
            # Passes alternate between over- and under-occlusion; blend the last two.
            previous = self._all_accessibility.numpy()[self.receivers]
            if self.settings.combine == "blend":
                accessibility = 0.6 * accessibility + 0.4 * previous  # GPU Gems 2 CD
            else:
                low, high = np.minimum(accessibility, previous), np.maximum(accessibility, previous)
                accessibility = 0.7 * low + 0.3 * high  # GPU Gems 3 weighted minimum
        return accessibility, self._bent.numpy().copy()

    def transfer(self) -> np.ndarray:
        """The receivers' SH radiance transfer from the last :meth:`compute` (``transfer_coefficients`` > 0).

        The walk projects each cell's open share onto SH (:func:`warp_ao.microbuffer_cells.cell_sh_table`); the
        self-burial fade that follows it scales the accessibility, and scales the transfer alike here, so that
        ``2 sqrt(pi) T_0`` is the accessibility (to Y_0's six digits).

        Returns:
            World-axes coefficients (:mod:`warp_ao.transfer`), float32, shape [receiver_count, coefficients].

        Raises:
            ValueError: Made without a transfer.
        """
        if not self.transfer_coefficients:
            raise ValueError("this DiskOcclusion computes no transfer (transfer_coefficients=0)")
        transfer = self._transfer.numpy().copy()
        if self._self_burial:
            walked = transfer[:, 0] / np.float32(0.282095)
            accessibility = self._accessibility.numpy()
            faded = (accessibility < walked) & (walked > 0.0)
            transfer[faded] *= (accessibility[faded] / walked[faded])[:, None]
        return transfer

    def surface_steps(self) -> np.ndarray:
        """This frame's step along the surface of every vertex, which ray origins take as well as ``ray_offset``
        along the normal (the near field's and a ray tracer's alike; see
        :func:`warp_ao.kernels.surface_steps.surface_steps`).

        Returns:
            Unit directions perpendicular to the element normals (0 where a vertex has no triangle), float32,
            shape [vertex_count, 3].
        """
        return self._surface_step.numpy().copy()

    def walk_counts(self) -> np.ndarray:
        """What each receiver's walk did in the last :meth:`compute`, for cost studies (the microbuffer's cost grows
        with them: see ``tools/crowd_scaling.py``).

        Returns:
            Per receiver: hierarchy nodes visited, far footprints drawn into its buffer and near-field triangles
            rasterised (0, 0, 0 where the receiver needs no walk: degenerate, facing inward or buried in full),
            int32, shape [receiver_count, 3].

        Raises:
            ValueError: The settings' visibility is ``"sum"``, whose passes keep no counts.
        """
        if self.settings.visibility != "microbuffer":
            raise ValueError("walk counts are kept by the microbuffer visibility only")
        return self._walk_count.numpy().reshape(-1, 3).astype(np.int32)

    def elements(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This frame's disk elements in vertex order.

        Returns:
            ``(position, normal, area)``: shapes [vertex_count, 3], [vertex_count, 3], [vertex_count];
            world units, unit normals (zero where degenerate), world units squared.
        """
        leaf = self.hierarchy.vertex_node
        return (
            self.node_position.numpy()[leaf],
            self.node_normal.numpy()[leaf],
            self.node_area.numpy()[leaf],
        )

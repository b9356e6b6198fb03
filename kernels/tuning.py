"""The disk method's tuning constants: one home, one rule.

The rule: a number the method was tuned with, that a user is not meant to change, is defined here and only here.

- The kernels read the ones made with ``wp.constant`` at compile time (the microbuffer walk reads them in its
  inner loops, where the compiler folds them).
- The host passes the others to the kernel launchers by keyword; no launcher has a default for them, so no
  launcher can disagree with the baker.
- The options a user may change are the fields of :class:`warp_ao.occlusion.DiskSettings`. Their defaults are
  the measured choices, and the docstrings there say what each field does.

Each docstring says what the constant is and why it has its value. The measurements behind the values are in
``docs/history.md`` ("Tuning constants: the measurements behind the values").
"""

import warp as wp

# --- The microbuffer's far footprints (compile time) ------------------------------------------------------------

SPLAT_SIZE = wp.constant(0.1)
"""Far footprints narrower than this are shared bilinearly among the four nearest cells instead of drawn as
ellipses. It is the diameter of a disk, in units of the buffer disk's radius. On grids of 20 x 20 and coarser the
cell's width is larger and takes its place. A splat keeps the footprint's area exactly and costs less than an
ellipse. Binning a footprint into one cell would leave aliased holes between the cells that many small footprints
happen to miss."""

FOOTPRINT_EDGE = wp.constant(0.115)
"""Narrowest soft edge of a far footprint's ellipse, in units of the buffer disk's radius: the ellipse's coverage
ramps from 1 to 0 across it. On grids of 17 x 17 and coarser the cell's width is larger and takes its place, as the
anti-aliasing filter. Neighbouring elements' ellipses do not tile their surface. The ramps overlap across the seams
and fill the gaps that the cap of 1 per cell would otherwise leave."""

FAR_SPREAD = wp.constant(0.05)
"""Least spread of where a cell's far footprints lie, in cell widths. Some cells are partly blocked by exact
triangles. The far footprints there lie behind those triangles, so the share of them that falls on the blocked
rays shadows nothing more. That share is read from the cell's rays, weighted by a Gaussian about the footprints'
centroid. The Gaussian's variance is the footprints' own variance plus this squared, which keeps one footprint's
position from being trusted more finely than this."""

NEST_SHARE = wp.constant(0.25)
"""Share of nesting when different parts' far footprints combine in a cell. The cover is ``(1 - NEST_SHARE)``
times the cover of independent occluders, plus ``NEST_SHARE`` times the larger of the two covers. Parts that stand
on one ground all rise from the horizon, so near it the far parts hide behind the near ones, and independence
counts them twice. Nesting every part (1) leaves scenes too light, because most parts in a cell lie side by side."""

# --- The microbuffer's near field and element footprints (host) -------------------------------------------------

NEAR_REACH = 1.5
"""An element also rasterises its exact triangles for receivers within this many times its reach (the radius that
covers its triangles), besides ``DiskSettings.near_field`` disk radii. On a compact element the two limits agree:
its reach is about 2.6 disk radii. An irregular element, such as a coarse mesh's long triangles, is a poor disk well
beyond 4 of its radii. The hierarchy refit opens groups by the same limit, so both take this value."""

LEAF_MOMENT_SHARE = 0.5
"""The share, for an element's far footprint, of the gap between its net projected area ``|flux . v|`` and its
bound ``sqrt(area * v . moment . v)`` that its two sides add. An element's few triangles fold over a crease at
most, so they show little along the crease and most across it. A share of that gap draws this, where a fixed
isotropic share draws them the same from every direction. Groups take the fourth-order expansion of
:func:`warp_ao.kernels.microbuffer.node_projected_area` instead."""

MIN_CELL_RAYS = 6
"""Fewest near-field rays in a microbuffer cell when ``DiskSettings.elevation_step`` is finite. A cell with one
ray flips all its share of the hemisphere at once, from one frame to the next, when an edge crosses that ray."""

CELL_SUPERSAMPLE = 16
"""Samples per cell side with which the microbuffer's cell tables measure each cell's part of the unit disk: its
share of the hemisphere, its direction and its rays' shares. The tables are built once per resolution, so a fine
grid costs nothing per frame."""

# --- Burial and folds (host) ------------------------------------------------------------------------------------

BURIED_WINDING = (0.3, 0.6)
"""Winding numbers of the other closed parts over which a receiver fades from open to buried (accessibility 0),
and over which an element's emitted area fades to 0. A smooth step rather than a threshold at 0.5 keeps receivers
near another part's surface from popping between frames."""

BURIAL_REFINE = 2.0
"""The burial walk takes a group's dipole beyond this many bounding radii. The occlusion walk's limit is
``DiskSettings.refine``. A winding number only has to fall on the right side of the fade, so the burial walk can
be coarser than the occlusion walk."""

BURIAL_NEAR_FIELD = 2.0
"""The burial walk sums exact triangle solid angles within this many disk radii. The occlusion walk's limit is
``DiskSettings.near_field``. It can be coarser for the same reason as :data:`BURIAL_REFINE`."""

SELF_BURIAL_GATE = 0.5
"""Receivers whose microbuffer walk finds less open than this are tested for lying inside their own closed part,
where it folds into itself (:func:`warp_ao.kernels.burial.self_burial_pass`). Inside a fold the walk leaves little
open, so testing only these receivers finds the folds while walking few receivers twice."""

# --- Lighting (compile time) -------------------------------------------------------------------------------------

GATHER_STEP = wp.constant(1.0e-3)
"""How far a receiver on another surface moves into its own triangles for the gather, in its element's radii.

A floor vertex under a wall (and the wall's bottom vertex on the floor) would otherwise sit on a corner of the
other surface's nearest triangles, which the near field must skip (their form factor from a corner is undefined),
and it would lose the half of its hemisphere that the other surface fills. A thousandth of a radius gives the limit
from inside the vertex's own triangles to well under a percent and keeps those corners clear of ``same_point``."""

CLOSED_FAR_SIDE_LIGHT = wp.constant(1.0e-3)
"""Weight of a closed part's far-side element's own light in a microbuffer cell it covers, per unit of cover.

The gathering walk (:func:`warp_ao.kernels.microbuffer.microbuffer_pass` with ``radiance``) draws a closed part's
silhouette from the elements that show the receiver their back, as the occlusion does; their own radiosity is that
of the part's far side, not of the surface the receiver sees. The part's elements that face the receiver lend their
light to the same cells instead (without cover). A far-side element's light counts only where no facing one reached
the cell: a thousandth keeps it a fallback without a second set of sums."""

"""Mesh hygiene report: welded shells, which are open, how closed ones are oriented, and which parts are buried.

Assets from glTF and DCC exports arrive as many separate shells that overlap, some open (cloth, plates), some
wound inward, some hidden inside others. Before disk elements are built this module tells, per mesh:

* the vertex count before and after welding coincident positions (UV and normal seams split vertices);
* its shells (welded connected parts) and, per shell, open (some edge used by one triangle) or closed;
* the orientation of its closed shells by signed volume: outward, inverted or mixed, and which shells have
  triangles wound against their neighbours;
* the share of its vertices buried inside another closed shell (of any mesh), by the generalized winding number
  (Jacobson et al. 2013): |w| > 0.5 over that shell's triangles, so nearly closed shells count too.

Nothing here imports ``pxr``: it works on a :class:`warp_ao.scene.Scene` and one frame of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from warp_ao.scene import FramePose, Scene
from warp_ao.topology import welded_surface

BURIED_WINDING = 0.5 + 1e-3
"""|Winding number| of another closed shell above which a vertex counts as buried. A vertex on that shell's surface
(a box standing on a floor shares the floor's plane) has exactly 1/2 and is not buried."""

_CHUNK = 1 << 22  # (vertex, triangle) pairs per winding-number block: bounded memory


@dataclass
class ShellReport:
    """One welded connected part of a mesh.

    Attributes:
        vertex_count: Vertices of the mesh on this shell (before welding).
        triangle_count: Non-degenerate triangles (after welding).
        closed: True when every edge is shared by two or more triangles.
        signed_volume: Enclosed volume by the divergence theorem (scene units cubed), > 0 when the normals point
            outward; meaningful for closed shells only.
        buried_share: Share of the shell's vertices inside another closed shell.
        winding_consistent: False when two of its triangles share an edge running the same way in both (some faces
            flipped against their neighbours), so that no one orientation holds over the shell.
    """

    vertex_count: int
    triangle_count: int
    closed: bool
    signed_volume: float
    buried_share: float = 0.0
    winding_consistent: bool = True

    @property
    def orientation(self) -> str:
        """``"outward"``, ``"inverted"`` (closed, negative volume) or ``"open"``."""
        if not self.closed:
            return "open"
        return "inverted" if self.signed_volume < 0.0 else "outward"


@dataclass
class MeshHygiene:
    """Hygiene of one mesh.

    Attributes:
        path: Mesh prim path.
        vertex_count: Vertices as authored.
        welded_vertex_count: Distinct positions after welding.
        shells: Its shells, largest first.
        buried_share: Share of the mesh's vertices inside another closed shell, in [0, 1].
    """

    path: str
    vertex_count: int
    welded_vertex_count: int
    shells: list[ShellReport] = field(default_factory=list)
    buried_share: float = 0.0

    @property
    def open_shell_count(self) -> int:
        return sum(not s.closed for s in self.shells)

    @property
    def inconsistent_shell_count(self) -> int:
        """Shells with some triangles wound against their neighbours."""
        return sum(not s.winding_consistent for s in self.shells)

    @property
    def closure(self) -> str:
        """``"closed"`` (every shell closed), ``"open"`` (every shell open), ``"partly open"`` or ``"empty"``."""
        if not self.shells:
            return "empty"
        if self.open_shell_count == 0:
            return "closed"
        return "open" if self.open_shell_count == len(self.shells) else "partly open"

    @property
    def orientation(self) -> str:
        """Of the closed shells: ``"outward"``, ``"inverted"``, ``"mixed"``, or ``"none"`` (no closed shell)."""
        kinds = {s.orientation for s in self.shells if s.closed}
        if not kinds:
            return "none"
        return kinds.pop() if len(kinds) == 1 else "mixed"

    def line(self) -> str:
        """One printable line."""
        closed = len(self.shells) - self.open_shell_count
        inverted = sum(s.orientation == "inverted" for s in self.shells)
        orientation = self.orientation
        if orientation == "mixed":
            orientation += f" ({closed - inverted} outward, {inverted} inverted)"
        return (
            f"{self.path}: {self.vertex_count:,} vertices ({self.welded_vertex_count:,} welded), "
            f"{len(self.shells)} shell{'s' if len(self.shells) != 1 else ''} {self.closure} "
            f"({closed} closed, {self.open_shell_count} open), orientation {orientation}, "
            + (f"winding inconsistent in {self.inconsistent_shell_count}, " if self.inconsistent_shell_count else "")
            + f"buried {100.0 * self.buried_share:.1f}%"
        )


def winding_numbers(points: np.ndarray, triangles: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Generalized winding number of a triangle soup at query points (1 inside a closed outward surface, 0 outside).

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        queries: Query positions, shape [query_count, 3].

    Returns:
        Sum of the signed solid angles of the triangles over 4 pi, float64, shape [query_count]; -1 inside an
        inverted closed surface, fractional near holes.
    """
    p = np.asarray(points, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(q))
    if len(tris) == 0 or len(q) == 0:
        return out
    v0, v1, v2 = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    step = max(1, _CHUNK // len(tris))
    for start in range(0, len(q), step):
        x = q[start : start + step, None, :]
        a, b, c = v0[None] - x, v1[None] - x, v2[None] - x
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("qtk,qtk->qt", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("qtk,qtk->qt", a, b) * lc
            + np.einsum("qtk,qtk->qt", b, c) * la
            + np.einsum("qtk,qtk->qt", c, a) * lb
        )
        # Van Oosterom & Strackee: the solid angle of a triangle seen from x is 2 atan2(det, den). A point in a
        # triangle's plane sees it edge-on (0), not as the +-2 pi atan2 gives inside it.
        angle = 2.0 * np.arctan2(det, den)
        angle[np.abs(det) <= 1e-9 * la * lb * lc] = 0.0
        out[start : start + step] = angle.sum(axis=1) / (4.0 * math.pi)
    return out


@dataclass
class _Part:
    mesh: int
    vertices: np.ndarray  # global vertex ids (unwelded) on the part
    triangles: np.ndarray  # global, welded-valid triangles
    closed: bool
    winding_consistent: bool
    volume: float


def _scene_parts(points: np.ndarray, triangles: np.ndarray, mesh_start: np.ndarray) -> tuple[list[_Part], np.ndarray]:
    """Welded shells of every mesh (each welded on its own, in one pass over the scene), in mesh order, and the
    welded vertex count of each mesh."""
    surface = welded_surface(points, triangles, mesh_start=mesh_start)
    label = surface.component[surface.welded]
    tri_label = surface.triangle_part
    mesh_of = np.repeat(np.arange(len(mesh_start) - 1), np.diff(mesh_start))
    welded_counts = np.bincount(mesh_of[np.unique(surface.welded)], minlength=len(mesh_start) - 1)
    # Vertices and triangles grouped by part label, each group in its original order.
    by_vertex = np.argsort(label, kind="stable")
    by_triangle = np.argsort(tri_label, kind="stable")
    vertex_labels, vertex_first = np.unique(label[by_vertex], return_index=True)
    vertex_end = np.append(vertex_first[1:], len(label))
    triangle_labels, triangle_first = np.unique(tri_label[by_triangle], return_index=True)
    triangle_end = np.append(triangle_first[1:], len(tri_label))
    used = surface.used()
    parts = []
    for k, lab in enumerate(vertex_labels):
        if not used[lab]:
            continue  # vertices on no triangle
        t = np.searchsorted(triangle_labels, lab)
        mine = by_triangle[triangle_first[t] : triangle_end[t]]
        parts.append(
            _Part(
                mesh=int(mesh_of[lab]),
                vertices=by_vertex[vertex_first[k] : vertex_end[k]],
                triangles=surface.triangles[mine],
                closed=not surface.open[lab],
                winding_consistent=not surface.inconsistent[lab],
                volume=float(surface.volume[mine].sum()),
            )
        )
    return parts, welded_counts


def mesh_hygiene(scene: Scene, points: np.ndarray | None = None) -> list[MeshHygiene]:
    """Hygiene of every mesh of a scene for one frame of points.

    Args:
        scene: The scene (topology and, when ``points`` is None, each mesh's ``rest_points``).
        points: One frame's points of all meshes, concatenated in scene order, in one common space (world points,
            e.g. :meth:`warp_ao.geometry.SceneGeometry.update`), shape [scene.vertex_count, 3]; None uses each
            mesh's rest points, which share a space only when the meshes are authored in one (bind space).

    Returns:
        One :class:`MeshHygiene` per mesh, in scene order.
    """
    if points is None:
        all_points = (
            np.concatenate([np.asarray(m.rest_points, dtype=np.float64) for m in scene.meshes])
            if scene.meshes
            else np.zeros((0, 3))
        )
    else:
        all_points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(all_points) != scene.vertex_count:
            raise ValueError(f"points has {len(all_points)} rows, the scene {scene.vertex_count} vertices")
    mesh_start = np.concatenate([[0], np.cumsum([m.point_count for m in scene.meshes], dtype=np.int64)])
    triangles = [m.triangles().astype(np.int64) + mesh_start[k] for k, m in enumerate(scene.meshes)]
    parts, welded_counts = _scene_parts(
        all_points, np.concatenate(triangles) if triangles else np.zeros((0, 3), dtype=np.int64), mesh_start
    )

    buried = np.zeros(len(all_points), dtype=bool)
    # Points sorted along x: each closed shell's box takes its candidates from one slice, not from every point
    # (a PointInstancer's 20,000 rocks over 160k points: 2 minutes -> seconds).
    by_x = np.argsort(all_points[:, 0], kind="stable")
    sorted_x = all_points[by_x, 0]
    own = np.zeros(len(all_points), dtype=bool)
    for part in parts:
        if not part.closed or len(part.triangles) == 0:
            continue
        corners = all_points[np.unique(part.triangles)]
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        near = np.sort(by_x[np.searchsorted(sorted_x, lo[0], "left") : np.searchsorted(sorted_x, hi[0], "right")])
        own[part.vertices] = True  # a shell does not bury itself
        keep = np.all((all_points[near] >= lo) & (all_points[near] <= hi), axis=1) & ~own[near] & ~buried[near]
        own[part.vertices] = False
        candidates = near[keep]
        if len(candidates):
            w = winding_numbers(all_points, part.triangles, all_points[candidates])
            buried[candidates[np.abs(w) > BURIED_WINDING]] = True

    by_mesh: list[list[_Part]] = [[] for _ in scene.meshes]
    for part in parts:
        by_mesh[part.mesh].append(part)
    reports, offset = [], 0
    for index, mesh in enumerate(scene.meshes):
        n = mesh.point_count
        shells = [
            ShellReport(
                vertex_count=len(p.vertices),
                triangle_count=len(p.triangles),
                closed=p.closed,
                signed_volume=p.volume,
                buried_share=float(buried[p.vertices].mean()) if len(p.vertices) else 0.0,
                winding_consistent=p.winding_consistent,
            )
            for p in by_mesh[index]
        ]
        shells.sort(key=lambda s: -s.vertex_count)
        reports.append(
            MeshHygiene(
                path=mesh.path,
                vertex_count=n,
                welded_vertex_count=int(welded_counts[index]),
                shells=shells,
                buried_share=float(buried[offset : offset + n].mean()) if n else 0.0,
            )
        )
        offset += n
    return reports


def scene_hygiene(scene: Scene, pose: FramePose | None = None) -> list[MeshHygiene]:
    """:func:`mesh_hygiene` on the world points of ``pose`` (skinned and transformed), or the rest points."""
    if pose is None:
        return mesh_hygiene(scene)
    from warp_ao.geometry import SceneGeometry

    geometry = SceneGeometry(scene)
    points = geometry.update(pose).numpy().copy()
    return mesh_hygiene(scene, points)


def report_lines(reports: list[MeshHygiene]) -> list[str]:
    """Printable report: one line per mesh (one for all the PointInstancer instances of a prototype mesh, which share
    its path: the first one's, with the range of their buried shares), then a summary line."""
    by_path: dict[str, list[MeshHygiene]] = {}
    for report in reports:
        by_path.setdefault(report.path, []).append(report)
    lines = []
    for group in by_path.values():
        line = group[0].line()
        if len(group) > 1:
            shares = [100.0 * r.buried_share for r in group]
            line += f" (the first of {len(group):,} instances; buried {min(shares):.1f}-{max(shares):.1f}%)"
        lines.append(line)
    shells = sum(len(r.shells) for r in reports)
    open_shells = sum(r.open_shell_count for r in reports)
    inverted = sum(s.orientation == "inverted" for r in reports for s in r.shells)
    vertices = sum(r.vertex_count for r in reports)
    buried = sum(r.buried_share * r.vertex_count for r in reports)
    lines.append(
        f"hygiene: {len(reports)} meshes, {shells} shells ({open_shells} open, {inverted} inverted), "
        f"buried {100.0 * buried / vertices if vertices else 0.0:.1f}% of {vertices:,} vertices"
    )
    return lines

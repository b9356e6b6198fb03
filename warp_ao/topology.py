"""Mesh hygiene on the host: welding, connected parts, which parts are open and how closed ones are oriented.

Meshes converted from glTF split vertices at UV and normal seams, so a closed body looks open edge-wise.
Welding coincident positions first gives the true surface; a connected part with no boundary edge is closed.

trimesh groups the rows (welded positions, shared edges); what it cannot do is written here, each with the reason
beside it. trimesh is imported inside the functions: importing it adds about a fifth to ``import warp_ao``, which
the API and a CLI ``--help`` need without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def weld_vertices(
    points: np.ndarray, *, tolerance: float | None = None, mesh_start: np.ndarray | None = None
) -> np.ndarray:
    """Canonical index per vertex after merging vertices closer than ``tolerance``.

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        tolerance: Merge distance (world units); default 1e-6 of the bounding-box diagonal (of each mesh's box).
        mesh_start: First vertex of each mesh and the vertex count, int, shape [mesh_count + 1]: vertices of
            different meshes never merge. None: all points are one mesh.

    Returns:
        Representative vertex per vertex (the lowest index of its cluster), int64, shape [vertex_count].
    """
    from trimesh.grouping import unique_rows

    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    start = np.array([0, len(p)] if mesh_start is None else mesh_start, dtype=np.int64)
    sizes = np.diff(start)
    mesh = np.repeat(np.arange(len(sizes)), sizes)
    finite = np.isfinite(p).all(axis=1)
    filled = sizes > 0
    # Each mesh's box over its finite points (0 and 0 for a mesh with none).
    lo = np.zeros((len(sizes), 3))
    hi = np.zeros((len(sizes), 3))
    lo[filled] = np.minimum.reduceat(np.where(finite[:, None], p, np.inf), start[:-1][filled], axis=0)
    hi[filled] = np.maximum.reduceat(np.where(finite[:, None], p, -np.inf), start[:-1][filled], axis=0)
    has_finite = np.zeros(len(sizes), dtype=bool)
    has_finite[filled] = np.add.reduceat(finite.astype(np.int64), start[:-1][filled]) > 0
    lo[~has_finite] = 0.0
    step = np.empty(len(sizes))
    for k in range(len(sizes)):
        diagonal = float(np.linalg.norm(hi[k] - lo[k])) if has_finite[k] else 0.0
        step[k] = tolerance if tolerance is not None else (1e-6 * diagonal if diagonal > 0 else 1e-12)
    # Quantised here, not by trimesh's merge_vertices: that rounds to absolute decimal digits (1e-8 by default),
    # and a weld must follow the mesh's size (a scene in centimetres or kilometres) and leave non-finite points
    # apart. Neighbours across a cell border stay separate, which only leaves a seam open in a rare near-tie and
    # never merges distinct points.
    cells = np.zeros((len(p), 4), dtype=np.int64)
    cells[finite, :3] = np.floor((p[finite] - lo[mesh[finite]]) / step[mesh[finite], None]).astype(np.int64)
    cells[~finite, :3] = -1 - np.arange(np.count_nonzero(~finite))[:, None]
    cells[:, 3] = mesh
    first, inverse = unique_rows(cells)  # the first (lowest) index of each cell
    return first[inverse.reshape(-1)].astype(np.int64)


def connected_components(triangles: np.ndarray, vertex_count: int) -> np.ndarray:
    """Label of the connected part of each vertex (vertices joined by triangle edges).

    Written here: ``trimesh.graph.connected_components`` needs scipy or networkx, neither of which warp-ao depends
    on, and the grouping wants the smallest vertex index of each part as its label.

    Args:
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        vertex_count: Number of vertices.

    Returns:
        Component label per vertex (the smallest vertex index of its part), int64, shape [vertex_count].
    """
    parent = np.arange(vertex_count, dtype=np.int64)
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(tris) == 0:
        return parent
    a = np.concatenate([tris[:, 0], tris[:, 1]])
    b = np.concatenate([tris[:, 1], tris[:, 2]])
    while True:
        # Hook each edge's larger root under the smaller, then compress paths; O(log n) rounds.
        pa, pb = parent[a], parent[b]
        lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
        changed = lo != hi
        if not changed.any():
            break
        np.minimum.at(parent, hi[changed], lo[changed])
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return parent


@dataclass
class WeldedSurface:
    """A triangle mesh after welding, split into connected parts.

    Part labels are vertex indices (the smallest of the part), so every per-part array has one entry per vertex and
    is read at a label.

    Attributes:
        welded: Representative vertex per vertex (:func:`weld_vertices`), int64, shape [vertex_count].
        triangles: The triangles in representative indices, those that welding collapsed dropped, int64, shape
            [kept_count, 3].
        component: Part label per representative vertex, int64, shape [vertex_count]; ``component[welded]`` is
            each vertex's part.
        open: Per label, True when the part has an edge used by exactly one triangle, bool, shape [vertex_count].
        inconsistent: Per label, True when two of the part's triangles share an edge running the same way (trimesh's
            winding test, edge by edge), bool, shape [vertex_count].
        volume: Signed volume of each kept triangle's tetrahedron with the origin (divergence theorem; a closed
            part's sum is > 0 with outward normals), float64, shape [kept_count].
    """

    welded: np.ndarray
    triangles: np.ndarray
    component: np.ndarray
    open: np.ndarray
    inconsistent: np.ndarray
    volume: np.ndarray

    @property
    def triangle_part(self) -> np.ndarray:
        """Part label of each kept triangle, int64, shape [kept_count]."""
        return self.component[self.triangles[:, 0]] if len(self.triangles) else np.zeros(0, dtype=np.int64)

    def used(self) -> np.ndarray:
        """Which representative vertices lie on a kept triangle, bool, shape [vertex_count]."""
        used = np.zeros(len(self.welded), dtype=bool)
        used[self.triangles.reshape(-1)] = True
        return used


def welded_surface(
    points: np.ndarray, triangles: np.ndarray, *, winding: bool = True, mesh_start: np.ndarray | None = None
) -> WeldedSurface:
    """Weld a triangle mesh, label its connected parts, and find which parts are open or inconsistently wound.

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        winding: Test the winding (a second grouping of the edges); False leaves ``inconsistent`` all False.
        mesh_start: As for :func:`weld_vertices`: meshes welded apart, each with its own tolerance.

    Returns:
        The :class:`WeldedSurface`.
    """
    from trimesh.geometry import faces_to_edges
    from trimesh.grouping import group_rows

    vertex_count = len(points)
    p = np.asarray(points, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    welded = weld_vertices(p, mesh_start=mesh_start)
    wt = welded[tris] if len(tris) else np.zeros((0, 3), dtype=np.int64)
    wt = wt[(wt[:, 0] != wt[:, 1]) & (wt[:, 1] != wt[:, 2]) & (wt[:, 0] != wt[:, 2])]
    component = connected_components(wt, vertex_count)
    open_part = np.zeros(vertex_count, dtype=bool)
    inconsistent = np.zeros(vertex_count, dtype=bool)
    if len(wt) == 0:
        return WeldedSurface(welded, wt, component, open_part, inconsistent, np.zeros(0))
    edges = faces_to_edges(wt)
    edges_sorted = np.sort(edges, axis=1)
    # Open: an edge of one triangle. trimesh's is_watertight asks for every edge in exactly two triangles, which
    # would call a part with a fin (an edge in three) open; here only a boundary edge opens a part.
    open_part[component[edges_sorted[group_rows(edges_sorted, require_count=1), 0]]] = True
    if winding:
        # trimesh's is_winding_consistent, per part: an edge in two triangles runs opposite ways in them.
        pairs = group_rows(edges_sorted, require_count=2).reshape(-1, 2)
        same_way = edges[pairs[:, 0], 1] != edges[pairs[:, 1], 0]
        inconsistent[component[edges[pairs[same_way, 0], 0]]] = True
    # Signed volume per triangle, summed per part by the callers: trimesh's Trimesh.volume is one total per mesh,
    # and a Trimesh per part costs 1-2 ms (20,000 instanced rocks: half a minute).
    volume = np.einsum("ij,ij->i", p[wt[:, 0]], np.cross(p[wt[:, 1]], p[wt[:, 2]])) / 6.0
    return WeldedSurface(welded, wt, component, open_part, inconsistent, volume)


def surface_parts(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected parts of a triangle mesh after welding, and how each part bounds space.

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        triangles: Triangle vertex indices, shape [triangle_count, 3].

    Returns:
        ``(part, orientation)``: per vertex, the label of its welded connected part (int64, shape [vertex_count]),
        and per vertex the orientation of that part (int8, shape [vertex_count]): +1 for a closed part with
        outward normals, -1 for a closed part whose normals point inward (negative signed volume), 0 for an open
        part (one with an edge used by exactly one triangle) or a vertex on no triangle.
    """
    vertex_count = len(points)
    surface = welded_surface(points, triangles, winding=False)
    part = surface.component[surface.welded]
    if len(surface.triangles) == 0:
        return part, np.zeros(vertex_count, dtype=np.int8)
    part_volume = np.zeros(vertex_count)
    np.add.at(part_volume, surface.triangle_part, surface.volume)
    orientation = np.where(part_volume[part] < 0.0, -1, 1).astype(np.int8)
    orientation[surface.open[part] | ~surface.used()[surface.welded]] = 0
    return part, orientation


def open_vertex_mask(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Which vertices lie on an open connected part (one with a boundary edge), after welding.

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        triangles: Triangle vertex indices, shape [triangle_count, 3].

    Returns:
        True where the vertex's welded part is open, bool, shape [vertex_count].
    """
    return surface_parts(points, triangles)[1] == 0

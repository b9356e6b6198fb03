"""Mesh hygiene on the host: welding, connected parts, and which parts are open.

Meshes converted from glTF split vertices at UV and normal seams, so a closed body looks open edge-wise.
Welding coincident positions first gives the true surface; a connected part with no boundary edge is closed.
"""

from __future__ import annotations

import numpy as np


def weld_vertices(points: np.ndarray, *, tolerance: float | None = None) -> np.ndarray:
    """Canonical index per vertex after merging vertices closer than ``tolerance``.

    Args:
        points: Vertex positions, shape [vertex_count, 3].
        tolerance: Merge distance (world units); default 1e-6 of the bounding-box diagonal.

    Returns:
        Representative vertex per vertex (the lowest index of its cluster), int64, shape [vertex_count].
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    finite = np.isfinite(p).all(axis=1)
    lo = p[finite].min(axis=0) if finite.any() else np.zeros(3)
    diagonal = float(np.linalg.norm(p[finite].max(axis=0) - lo)) if finite.any() else 0.0
    if tolerance is None:
        tolerance = 1e-6 * diagonal if diagonal > 0 else 1e-12
    # Quantise to cells of the tolerance; neighbours across a cell border stay separate, which only leaves a seam
    # open in a rare near-tie and never merges distinct points.
    cells = np.zeros((len(p), 3), dtype=np.int64)
    cells[finite] = np.floor((p[finite] - lo) / tolerance).astype(np.int64)
    cells[~finite] = -1 - np.arange(np.count_nonzero(~finite))[:, None]
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    return first[inverse.reshape(-1)].astype(np.int64)


def connected_components(triangles: np.ndarray, vertex_count: int) -> np.ndarray:
    """Label of the connected part of each vertex (vertices joined by triangle edges).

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
    p = np.asarray(points, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    welded = weld_vertices(p)
    wt = welded[tris]
    keep = (wt[:, 0] != wt[:, 1]) & (wt[:, 1] != wt[:, 2]) & (wt[:, 0] != wt[:, 2])
    wt = wt[keep]
    component = connected_components(wt, vertex_count)
    part = component[welded]
    if len(wt) == 0:
        return part, np.zeros(vertex_count, dtype=np.int8)
    edges = np.concatenate([wt[:, [0, 1]], wt[:, [1, 2]], wt[:, [2, 0]]])
    edges.sort(axis=1)
    key = edges[:, 0] * vertex_count + edges[:, 1]
    unique, counts = np.unique(key, return_counts=True)
    open_part = np.zeros(vertex_count, dtype=bool)
    open_part[component[unique[counts == 1] // vertex_count]] = True
    # Signed volume per part (divergence theorem): negative means the normals point inward.
    volume = np.einsum("ij,ij->i", p[wt[:, 0]], np.cross(p[wt[:, 1]], p[wt[:, 2]])) / 6.0
    part_volume = np.zeros(vertex_count)
    np.add.at(part_volume, component[wt[:, 0]], volume)
    used = np.zeros(vertex_count, dtype=bool)
    used[wt.reshape(-1)] = True
    orientation = np.where(part_volume[part] < 0.0, -1, 1).astype(np.int8)
    orientation[open_part[part] | ~used[welded]] = 0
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

"""Vertex-to-triangle adjacency, built once from the topology on the host: the CSR table every per-vertex kernel
gathers over (elements, surface steps, the near field), so that no kernel needs atomics.
"""

from __future__ import annotations

import numpy as np


def vertex_triangle_table(triangles: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR table of the triangles adjacent to each vertex.

    Args:
        triangles: Triangle vertex indices, shape [triangle_count, 3].
        vertex_count: Number of vertices (unreferenced vertices get empty rows).

    Returns:
        ``(start, triangle_ids)``: int32 arrays of shape [vertex_count + 1] and [3 * triangle_count]; the triangles
        of vertex ``v`` are ``triangle_ids[start[v]:start[v + 1]]``. A triangle that names a vertex twice is listed
        once per corner, which is harmless: degenerate triangles have zero area.
    """
    flat = np.asarray(triangles, dtype=np.int64).reshape(-1)
    tri_ids = np.repeat(np.arange(len(flat) // 3, dtype=np.int64), 3)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=vertex_count)
    start = np.zeros(vertex_count + 1, dtype=np.int32)
    np.cumsum(counts, out=start[1:])
    return start, tri_ids[order].astype(np.int32)

"""Grouping of disk elements into a hierarchy, built once from the rest pose.

Topology never changes, so the grouping is built once per mesh and only the node values are refitted each
frame (:mod:`warp_ao.kernels.hierarchy`). Nodes are stored in depth-first preorder: a node's first child is
``node + 1`` and ``skip[node]`` is the node after its subtree, which gives the seed's stackless
``next``/``child`` walk. One tree covers every mesh: groups of whole parts above each part's own subtree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warp_ao.kernels import burial as burial_kernels


@dataclass
class Hierarchy:
    """The fixed part of the element hierarchy.

    Attributes:
        node_skip: Preorder skip ("next") index per node, int32, shape [node_count]; a leaf has
            ``node_skip[i] == i + 1``.
        vertex_node: Leaf node of each vertex, int32, shape [vertex_count].
        node_vertex: Vertex of each leaf node, or -1 for an inner node, int32, shape [node_count].
        levels: Inner-node indices grouped by depth, deepest first (refit order); each int32.
        node_part: Connected part of every element below the node, or -1 when they belong to several parts,
            int32, shape [node_count].
    """

    node_skip: np.ndarray
    vertex_node: np.ndarray
    node_vertex: np.ndarray
    levels: list[np.ndarray]
    node_part: np.ndarray

    @property
    def node_count(self) -> int:
        return len(self.node_skip)


def _split(ids: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median split of ``ids`` along the longest axis of their bounding box."""
    p = positions[ids]
    axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
    half = len(ids) // 2
    order = np.argpartition(p[:, axis], half)
    return ids[order[:half]], ids[order[half:]]


def _split_parts(ids: np.ndarray, part: np.ndarray, positions: np.ndarray, count: int) -> list[np.ndarray]:
    """Split ``ids`` into up to ``count`` groups of whole parts, ordered along the longest axis of part centres."""
    labels, inverse, sizes = np.unique(part[ids], return_inverse=True, return_counts=True)
    centre = np.zeros((len(labels), 3))
    np.add.at(centre, inverse, positions[ids])
    centre /= sizes[:, None]
    axis = int(np.argmax(centre.max(axis=0) - centre.min(axis=0)))
    order = np.argsort(centre[:, axis], kind="stable")
    if len(labels) <= count:
        bins = np.arange(len(labels))
    else:
        # Cut the ordered parts where the running element count crosses equal shares; a dominant part could
        # take every share, so fall back to halving the list of parts then.
        cumulative = np.cumsum(sizes[order])
        bins = np.minimum((cumulative - sizes[order]) * count // cumulative[-1], count - 1)
        if bins.min() == bins.max():
            bins = (np.arange(len(labels)) * 2) // len(labels)
    group_of_label = np.empty(len(labels), dtype=np.int64)
    group_of_label[order] = bins
    group = group_of_label[inverse]
    return [ids[group == g] for g in range(count) if np.any(group == g)]


def build_hierarchy(
    rest_positions: np.ndarray,
    mesh_vertex_start: np.ndarray,
    *,
    part: np.ndarray | None = None,
    leaf_size: int = 4,
    branching: int = 4,
) -> Hierarchy:
    """Group the elements of all meshes by recursive median splits of their positions.

    Parts stay apart for as long as a group holds more than one: upper groups gather whole parts (by their centres
    along the longest axis, balanced by element count), so every part is a whole subtree (a receiver can tell its own
    part from others'). Without ``part`` every mesh is one part.

    Args:
        rest_positions: Element positions to group by (world units; the baker uses the first frame's), shape
            [vertex_count, 3].
        mesh_vertex_start: First vertex of each mesh plus the end, shape [mesh_count + 1].
        part: Connected-part label per vertex, shape [vertex_count]; None treats each mesh as one part.
        leaf_size: Largest group whose children are the elements themselves.
        branching: Children per inner node above the leaf groups (a power of two: 2, 4 or 8).

    Returns:
        The preorder hierarchy over all meshes.
    """
    positions = np.asarray(rest_positions, dtype=np.float64)
    vertex_count = len(positions)
    starts = np.asarray(mesh_vertex_start, dtype=np.int64)
    if part is None:
        part = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    part = np.asarray(part, dtype=np.int64)
    splits = max(1, int(round(np.log2(max(branching, 2)))))
    skip: list[int] = []
    node_vertex: list[int] = []
    depth: list[int] = []

    def emit(ids: np.ndarray, level: int) -> None:
        index = len(skip)
        if len(ids) == 1:
            skip.append(index + 1)
            node_vertex.append(int(ids[0]))
            depth.append(level)
            return
        skip.append(-1)
        node_vertex.append(-1)
        depth.append(level)
        if part[ids].min() != part[ids].max():
            children = _split_parts(ids, part, positions, branching)
        elif len(ids) <= leaf_size:
            children = [ids[i : i + 1] for i in range(len(ids))]
        else:
            children = [ids]
            for _ in range(splits):
                children = [
                    half for group in children for half in (_split(group, positions) if len(group) > 1 else (group,))
                ]
        for child in children:
            emit(child, level + 1)
        skip[index] = len(skip)

    # One tree over every mesh: groups of whole parts above the parts' own groups, so that a receiver passes a distant
    # crowd of meshes in a few nodes instead of visiting every mesh's root. (Group posed points, not a shared rest
    # pose: skinned copies of one character all rest in the same place.)
    if vertex_count:
        emit(np.arange(vertex_count), 0)

    node_skip = np.asarray(skip, dtype=np.int32)
    node_vertex_arr = np.asarray(node_vertex, dtype=np.int32)
    depth_arr = np.asarray(depth, dtype=np.int32)
    vertex_node = np.full(vertex_count, -1, dtype=np.int32)
    leaves = np.nonzero(node_vertex_arr >= 0)[0]
    vertex_node[node_vertex_arr[leaves]] = leaves
    inner = np.nonzero(node_vertex_arr < 0)[0]
    levels = []
    if len(inner):
        for d in range(int(depth_arr[inner].max()), -1, -1):
            level = inner[depth_arr[inner] == d].astype(np.int32)
            if len(level):
                levels.append(level)
    # Parts are whole subtrees, so their leaves are contiguous in preorder: a subtree is one part exactly when
    # its first and last leaves are.
    is_leaf = node_vertex_arr >= 0
    leaf_part = np.where(is_leaf, part[np.maximum(node_vertex_arr, 0)], -1)
    index = np.arange(len(node_skip))
    prev_leaf = np.maximum.accumulate(np.where(is_leaf, index, -1))
    next_leaf = np.minimum.accumulate(np.where(is_leaf, index, len(index))[::-1])[::-1]
    node_part = leaf_part.astype(np.int32)
    if len(inner):
        first = leaf_part[next_leaf[inner + 1]]
        last = leaf_part[prev_leaf[node_skip[inner] - 1]]
        node_part[inner] = np.where(first == last, first, -1)
    return Hierarchy(node_skip, vertex_node, node_vertex_arr, levels, node_part)


def burial_flags(
    node_skip: np.ndarray, node_vertex: np.ndarray, node_part: np.ndarray, vertex_orientation
) -> np.ndarray:
    """``BURIAL_CLOSED | BURIAL_WHOLE`` flags of every node of a threaded hierarchy (see
    :func:`warp_ao.kernels.burial.burial_pass`).

    Args:
        node_skip: Preorder skip index per node, shape [node_count].
        node_vertex: Vertex of each leaf, -1 for groups, shape [node_count].
        node_part: Part of every element below each node, -1 for several parts, shape [node_count].
        vertex_orientation: +1 / -1 on closed parts, 0 on open ones, shape [vertex_count].

    Returns:
        Int32 flags, shape [node_count].
    """
    node_skip = np.asarray(node_skip, dtype=np.int64)
    node_vertex = np.asarray(node_vertex, dtype=np.int64)
    node_part = np.asarray(node_part, dtype=np.int64)
    nodes = np.arange(len(node_skip))
    leaf = node_vertex >= 0
    closed_leaf = leaf & (np.asarray(vertex_orientation)[np.maximum(node_vertex, 0)] != 0)
    leaves_below = np.concatenate([[0], np.cumsum(leaf)])
    closed_below = np.concatenate([[0], np.cumsum(closed_leaf)])
    part_leaves = np.bincount(node_part[leaf], minlength=int(node_part.max(initial=0)) + 1)
    count = leaves_below[node_skip] - leaves_below[nodes]
    whole = (node_part < 0) | (count == part_leaves[np.maximum(node_part, 0)])
    flags = np.where(closed_below[node_skip] > closed_below[nodes], int(burial_kernels.BURIAL_CLOSED), 0)
    flags |= np.where(whole, int(burial_kernels.BURIAL_WHOLE), 0)
    return flags.astype(np.int32)

"""A threaded (stackless) bounding-volume hierarchy over 2D segments, built in NumPy.

The tree is a median split on the longest centroid axis with leaves of at most ``LEAF_SIZE``
segments. It is stored as *four* threaded layouts, one per ray-direction quadrant
(q = [d_x < 0] + 2 [d_y < 0]): in each layout the nodes are in depth-first pre-order with the
child nearer to the ray origin along the split axis first, so the traversal visits near geometry
first and prunes far boxes against the closest hit found so far. In a layout the first child of
node ``i`` is ``i + 1``, and every node has an *escape* link: the next node in pre-order after its
subtree (the layout end when there is none). The kernel traverses it without a stack::

    node = base(q); end = base(q) + n_nodes
    while node < end:
        if ray hits box(node) closer than the best hit:
            if leaf: test segments [start, start + count); node = escape[node]
            else:    node = node + 1
        else:
            node = escape[node]

Segments are reordered so that every leaf holds a contiguous range; ``order`` maps the new
position to the original segment index (the kernel works on the reordered arrays).

The relay wall is kept out of the tree (``separate_wall``): it is one long segment whose box
would span the scene and be visited by nearly every ray; the kernel tests it on its own before
the traversal (this alone made Bunny rays ~1.7x faster).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_SIZE = 4


@dataclass
class ThreadedBVH:
    box: np.ndarray      # (4 n_nodes, 4) float64: min_x, min_y, max_x, max_y (4 layouts)
    start: np.ndarray    # (4 n_nodes,) uint32 first segment of a leaf (in reordered order)
    count: np.ndarray    # (4 n_nodes,) uint32 segments in a leaf (0 for inner nodes)
    escape: np.ndarray   # (4 n_nodes,) uint32 escape link (layout end = done)
    order: np.ndarray    # (n_segments,) original index of each reordered segment
    n_nodes: int         # nodes per layout
    separate_wall: bool = False   # the last segment (the relay wall) is not in the tree

    @property
    def n_layouts(self) -> int:
        return 4


def build(p0: np.ndarray, p1: np.ndarray, leaf_size: int = LEAF_SIZE,
          pad: float = 1e-5) -> ThreadedBVH:
    """Median-split BVH over the segments p0[i]–p1[i]; boxes padded by ``pad`` metres."""
    lo = np.minimum(p0, p1) - pad
    hi = np.maximum(p0, p1) + pad
    cen = 0.5 * (p0 + p1)
    nodes = []   # (box, axis, children or None, leaf start, leaf count)
    order = []

    def rec(idx: np.ndarray) -> int:
        me = len(nodes)
        nodes.append(None)
        box = np.concatenate([lo[idx].min(0), hi[idx].max(0)])
        if len(idx) <= leaf_size:
            nodes[me] = (box, 0, None, len(order), len(idx))
            order.extend(idx.tolist())
            return me
        c = cen[idx]
        axis = int(np.argmax(c.max(0) - c.min(0)))
        srt = idx[np.argsort(c[:, axis], kind="stable")]
        half = len(srt) // 2
        a = rec(srt[:half])
        b = rec(srt[half:])
        nodes[me] = (box, axis, (a, b), 0, 0)
        return me

    rec(np.arange(len(p0)))
    n = len(nodes)
    boxes, starts, counts, escapes = [], [], [], []
    for q in range(4):
        neg = (bool(q & 1), bool(q & 2))   # direction negative along x, y
        base = q * n

        def emit(i):
            box, axis, ch, st, cnt = nodes[i]
            me = len(boxes)
            boxes.append(box)
            starts.append(st)
            counts.append(cnt)
            escapes.append(0)
            if ch is not None:
                a, b = ch
                if neg[axis]:          # moving toward smaller coordinates: upper half first
                    a, b = b, a
                emit(a)
                emit(b)
            escapes[me] = len(boxes)
        emit(0)
        assert len(boxes) == base + n
    return ThreadedBVH(np.array(boxes), np.array(starts, np.uint32), np.array(counts, np.uint32),
                       np.array(escapes, np.uint32), np.array(order, np.int64), n)

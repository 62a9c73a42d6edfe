"""A threaded (stackless) bounding-volume hierarchy over 2D segments, built in NumPy.

Nodes are stored in depth-first pre-order, so the left child of node ``i`` is ``i + 1``. Each
node has an *escape* link: the next node in pre-order after its subtree (``n_nodes`` when there
is none). The kernel traverses it without a stack::

    node = 0
    while node < n_nodes:
        if ray hits box(node) closer than the best hit:
            if leaf: test segments [start, start + count); node = escape[node]
            else:    node = node + 1
        else:
            node = escape[node]

Segments are reordered so that every leaf holds a contiguous range; ``order`` maps the new
position to the original segment index (the kernel works on the reordered arrays and keeps the
original ids where they matter).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_SIZE = 4


@dataclass
class ThreadedBVH:
    box: np.ndarray      # (n_nodes, 4) float64: min_x, min_y, max_x, max_y
    start: np.ndarray    # (n_nodes,) uint32 first segment of a leaf (in reordered order)
    count: np.ndarray    # (n_nodes,) uint32 segments in a leaf (0 for inner nodes)
    escape: np.ndarray   # (n_nodes,) uint32 escape link (n_nodes = done)
    order: np.ndarray    # (n_segments,) original index of each reordered segment

    @property
    def n_nodes(self) -> int:
        return len(self.box)


def build(p0: np.ndarray, p1: np.ndarray, leaf_size: int = LEAF_SIZE,
          pad: float = 1e-5) -> ThreadedBVH:
    """Median-split BVH over the segments p0[i]–p1[i]; boxes padded by ``pad`` metres."""
    lo = np.minimum(p0, p1) - pad
    hi = np.maximum(p0, p1) + pad
    cen = 0.5 * (p0 + p1)
    boxes, starts, counts, escapes = [], [], [], []
    order = []

    def rec(idx: np.ndarray) -> None:
        node = len(boxes)
        boxes.append(np.concatenate([lo[idx].min(0), hi[idx].max(0)]))
        starts.append(0)
        counts.append(0)
        escapes.append(0)
        if len(idx) <= leaf_size:
            starts[node] = len(order)
            counts[node] = len(idx)
            order.extend(idx.tolist())
        else:
            c = cen[idx]
            ext = c.max(0) - c.min(0)
            axis = int(np.argmax(ext))
            srt = idx[np.argsort(c[:, axis], kind="stable")]
            half = len(srt) // 2
            rec(srt[:half])
            rec(srt[half:])
        escapes[node] = len(boxes)  # next pre-order node after this subtree

    rec(np.arange(len(p0)))
    return ThreadedBVH(np.array(boxes), np.array(starts, np.uint32),
                       np.array(counts, np.uint32), np.array(escapes, np.uint32),
                       np.array(order, np.int64))

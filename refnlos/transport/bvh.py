"""A threaded (stackless) bounding-volume hierarchy over 2D segments, built in NumPy.

Two builds. ``median``: split at the median centroid of the longest axis, leaves of at most
``leaf_size`` segments. ``sah``: a surface-area-heuristic split — in 2D the *perimeter*
heuristic, since a random line meets a convex box with probability proportional to its
perimeter. At each node, for both axes, the segments are sorted by centroid and the split
minimising ``P(left)·n_left + P(right)·n_right`` is taken; a node of at most ``leaf_size``
segments becomes a leaf when testing its segments is cheaper than one more level
(``TRAVERSAL_COST``). On the Bunny (779 segments) it needs 19 % fewer traversal iterations than
a median split for rays leaving the surface uniformly (48.4 against 59.4 per 16-lane packet);
inside an NLOS render the two trees cost the same (44.5 lane-iterations per path vertex, packet
maxima included), because the mix of cheap and expensive rays in a SIMD packet, not the tree,
sets the cost: a ray needs 17.4 iterations on average, its packet waits for the slowest of 16.
The SAH build also costs more (37 against 8 ms for the Bunny, at every render), so renders use
the median split (:func:`refnlos.transport.scene_data.prepare`); ``method="sah"`` is kept for
comparison and for scenes of very uneven segment sizes. The path loop's own rays (they leave a
segment) use the direction cells (:mod:`refnlos.transport.direction_cells`) where they can be
built; the tree serves shadow rays, fluence renders and scenes too large for the cells.

The tree is stored as *four* threaded layouts, one per ray-direction quadrant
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

:func:`item_records` packs segments and nodes into one table (see there) so that a traversal
step gathers one 4-float record and one 2-word record, whichever it visits.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Most segments in a leaf.
LEAF_SIZE = 4
#: Cost of one node visit relative to one segment test (SAH leaf criterion).
TRAVERSAL_COST = 2.0
#: Leaf records pack ``start << COUNT_BITS | count`` into one 32-bit word.
COUNT_BITS = 8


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


def _perimeter(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return 2.0 * ((hi[..., 0] - lo[..., 0]) + (hi[..., 1] - lo[..., 1]))


def build(p0: np.ndarray, p1: np.ndarray, leaf_size: int = LEAF_SIZE,
          pad: float = 1e-5, method: str = "median") -> ThreadedBVH:
    """BVH over the segments p0[i]–p1[i]; boxes padded by ``pad`` metres.

    Parameters
    ----------
    p0, p1 : (N, 2) arrays
        Segment end points (metres).
    leaf_size : int
        Most segments per leaf (< 2**COUNT_BITS).
    pad : float
        Box padding (metres), so that axis-aligned segments have boxes of non-zero width.
    method : {"sah", "median"}
        Perimeter-heuristic split, or the median of the longest centroid axis.
    """
    if not 1 <= leaf_size < (1 << COUNT_BITS):
        raise ValueError(f"leaf_size: {leaf_size} must be in [1, {(1 << COUNT_BITS) - 1}]")
    if method not in ("sah", "median"):
        raise ValueError(f"method: {method!r} must be 'sah' or 'median'")
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    lo = np.minimum(p0, p1) - pad
    hi = np.maximum(p0, p1) + pad
    cen = 0.5 * (p0 + p1)
    nodes = []   # (box, axis, children or None, leaf start, leaf count)
    order = []

    def leaf(me, idx, box):
        nodes[me] = (box, 0, None, len(order), len(idx))
        order.extend(idx.tolist())
        return me

    def split_median(idx):
        c = cen[idx]
        axis = int(np.argmax(c.max(0) - c.min(0)))
        srt = idx[np.argsort(c[:, axis], kind="stable")]
        return axis, srt, len(srt) // 2, None

    def split_sah(idx):
        n = len(idx)
        best = (np.inf, 0, None, 0)
        k_all = np.arange(1, n)
        for axis in (0, 1):
            srt = idx[np.argsort(cen[idx, axis], kind="stable")]
            l_lo = np.minimum.accumulate(lo[srt], 0)
            l_hi = np.maximum.accumulate(hi[srt], 0)
            r_lo = np.minimum.accumulate(lo[srt][::-1], 0)[::-1]
            r_hi = np.maximum.accumulate(hi[srt][::-1], 0)[::-1]
            cost = (_perimeter(l_lo[:-1], l_hi[:-1]) * k_all
                    + _perimeter(r_lo[1:], r_hi[1:]) * (n - k_all))
            k = int(np.argmin(cost))
            if cost[k] < best[0]:
                best = (float(cost[k]), axis, srt, k + 1)
        cost, axis, srt, k = best
        return axis, srt, k, cost

    def rec(idx: np.ndarray) -> int:
        me = len(nodes)
        nodes.append(None)
        box = np.concatenate([lo[idx].min(0), hi[idx].max(0)])
        if len(idx) == 1:
            return leaf(me, idx, box)
        if method == "median":
            if len(idx) <= leaf_size:
                return leaf(me, idx, box)
            axis, srt, k, _ = split_median(idx)
        else:
            axis, srt, k, cost = split_sah(idx)
            # Leaf if testing all its segments beats one more level: n·P <= C_t·P + cost.
            p = float(_perimeter(box[:2], box[2:]))
            if len(idx) <= leaf_size and len(idx) * p <= TRAVERSAL_COST * p + cost:
                return leaf(me, idx, box)
        a = rec(srt[:k])
        b = rec(srt[k:])
        nodes[me] = (box, axis, (a, b), 0, 0)
        return me

    if len(p0) == 0:
        raise ValueError("build: no segments")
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
                # Near child first: the one with the smaller box centre along the split axis
                # for a ray moving toward larger coordinates, the larger one otherwise.
                ca = nodes[a][0][axis] + nodes[a][0][axis + 2]
                cb = nodes[b][0][axis] + nodes[b][0][axis + 2]
                if (ca > cb) != neg[axis]:
                    a, b = b, a
                emit(a)
                emit(b)
            escapes[me] = len(boxes)
        emit(0)
        assert len(boxes) == base + n
    return ThreadedBVH(np.array(boxes), np.array(starts, np.uint32), np.array(counts, np.uint32),
                       np.array(escapes, np.uint32), np.array(order, np.int64), n)


def item_records(tree: ThreadedBVH, seg_pe: np.ndarray, seg_aux: np.ndarray):
    """One table of traversal *items*: the ``N`` segments first, then the ``4 n_nodes`` nodes.

    Returns ``(rec4, rec2)``: ``rec4`` (N + 4 n_nodes, 4) float32 — a segment's (p0_x, p0_y,
    e_x, e_y) or a node's box (min_x, min_y, max_x, max_y); ``rec2`` (N + 4 n_nodes, 2) uint32 —
    a segment's float32 bits of (1/|e|, cull sign) or a node's (escape item,
    start << COUNT_BITS | count). Node items are numbered from N, so escape links point into
    the same table and the layout of quadrant q spans items [N + q n_nodes, N + (q+1) n_nodes).
    """
    n_seg = len(seg_pe)
    if n_seg >= (1 << (32 - COUNT_BITS)):
        raise ValueError(f"item_records: {n_seg} segments exceed the "
                         f"{(1 << (32 - COUNT_BITS)) - 1} a packed leaf record can address")
    rec4 = np.concatenate([np.asarray(seg_pe, np.float32), tree.box.astype(np.float32)])
    seg_words = np.ascontiguousarray(seg_aux, dtype=np.float32).view(np.uint32)
    node_words = np.stack([tree.escape.astype(np.uint64) + n_seg,
                           (tree.start.astype(np.uint64) << COUNT_BITS) | tree.count], 1)
    rec2 = np.concatenate([seg_words, node_words.astype(np.uint32)])
    return np.ascontiguousarray(rec4), np.ascontiguousarray(rec2)

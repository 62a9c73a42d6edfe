"""Direction cells: exact candidate lists for rays that leave a segment.

Built once per geometry: one float64 Dr.Jit kernel for the (origin piece, target) pair terms,
one NumPy sort of 64-bit (cell, entry word) keys for the lists.

Every ray of the path loop starts on a segment (the laser spot on the relay wall, or the
previous hit). Its possible first hits depend only on *where* on that segment it starts and
*which way* it goes, so the rays are binned by (origin piece, direction bin):

- an *origin piece* is a segment, or one of ``ceil(|e| / PIECE_M)`` equal parts of a long one
  (``PIECE_M`` = 5 mm: the relay wall has ~400 pieces, a long Bunny facet 2–3);
- a *direction bin* is one of ``N_BINS`` equal intervals of the pseudo-angle
  ``pa(d) ∈ [0, 4)`` (monotone in the polar angle, no trigonometry:
  ``y/(|x|+|y|)`` mapped per quadrant, see :func:`refnlos.transport.intersect.pseudo_angle`).

A cell lists every segment that *some* ray of the cell can hit: segment j is in the cell of
piece k and bin b iff the directions from points of k to points of j (the angular span of the
parallelogram ``S_j ⊖ S_k``, widened for the spawn offset and the end tolerance by ``PAD_M``)
meet bin b. No occlusion is assumed, so the list is a superset of the hits and the closest hit
found by testing it is the brute-force one (when two segments are hit at the same t, either
may be reported, as with the BVH). Entries are sorted by the lower bound
``lb = dist(S_k, S_j) − 2 PAD_M`` of the ray parameter, so the kernel stops as soon as the best
hit is closer than the next entry's bound (:func:`refnlos.transport.intersect.intersect_cells`).
A ray from the Bunny's outer surface pointing into free space has an empty list; one crossing
the Bunny tests the few segments of the first crossing. The relay wall is not listed (the
kernel tests it first, on its own).

Entry word: ``j | lbq << 16`` with the bound quantised *down* to ``lb_scale_m`` units
(``lbq = floor(lb / lb_scale_m)``), so scenes need fewer than 2^16 segments.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .intersect import pseudo_angle
from .rays import SPAWN_END_MARGIN_M

#: Direction bins over the full circle.
N_BINS = 1024
#: Length of an origin piece (metres); long segments (the relay wall) are cut into pieces.
PIECE_M = 0.005
#: Most pieces per segment.
MAX_PIECES = 1024
#: Padding (metres) of origins and targets: covers the spawn offset (1 µm), the segment end
#: tolerance (1 µm) and float32 rounding of the kernel's positions and piece boundaries; plus
#: ``PAD_ULPS`` float32 units of the largest coordinate (scenes far from the origin).
PAD_M = 3e-6
PAD_ULPS = 16
#: The tracer's spawn margin from segment ends (metres; :mod:`.rays`).
END_MARGIN_M = SPAWN_END_MARGIN_M
#: Largest (origin pieces × targets) pair count that is built (else the BVH alone is used).
MAX_PAIRS = 1 << 22
#: Largest number of list entries (4 bytes each) that is built (else the BVH alone is used):
#: the Bunny needs 3.8 M; a soup of 800 random 3 cm segments would need 21 M.
MAX_ENTRIES = 1 << 23
#: Largest number of cells (origin pieces × direction bins; 4 bytes each) that is built.
MAX_CELLS = 1 << 23
#: Largest segment index an entry word holds.
MAX_SEGMENTS = 1 << 16


@dataclass
class DirectionCells:
    origin: np.ndarray    # (n_segments, 2) uint32: first piece, number of pieces
    start: np.ndarray     # (n_pieces * n_bins + 1,) uint32: cell c lists entries [start[c], start[c+1])
    entry: np.ndarray     # (n_entries,) uint32: segment | quantised lower bound << 16
    lb_scale_m: float     # metres per unit of the quantised bound
    n_bins: int = N_BINS

    @property
    def n_entries(self) -> int:
        return len(self.entry)


def _pairs(T, A, Bp, oseg, P, Q, targets, n_bins, pad_m):
    """Per (origin piece k, target j) pair: the first direction bin and the number of bins its
    rays to j can fall in, and the quantised distance bound (Dr.Jit, float64, one kernel).
    Returns NumPy arrays (k, j, b_lo, count, lbq) of the pairs with j not k's own segment, and
    the bound's scale (metres per unit)."""
    dr = T.dr
    F, U = T.Float64, T.UInt32
    n_org, n_t = len(A), len(P)
    lane = dr.arange(U, n_org * n_t)
    k = lane // n_t
    jt = lane - k * n_t

    def col(x, i, idx):
        return dr.gather(F, F(np.ascontiguousarray(x[:, i])), idx)

    ax, ay, bx, by = col(A, 0, k), col(A, 1, k), col(Bp, 0, k), col(Bp, 1, k)
    px, py, qx, qy = col(P, 0, jt), col(P, 1, jt), col(Q, 0, jt), col(Q, 1, jt)

    def pt_seg(x, y, s0x, s0y, s1x, s1y):
        dx, dy = s1x - s0x, s1y - s0y
        L2 = dx * dx + dy * dy
        t = dr.clip(((x - s0x) * dx + (y - s0y) * dy) / dr.select(L2 > 0, L2, 1.0), 0.0, 1.0)
        rx, ry = x - (s0x + t * dx), y - (s0y + t * dy)
        return dr.sqrt(rx * rx + ry * ry)

    def cross(ux, uy, vx, vy):
        return ux * vy - uy * vx

    dmin = dr.minimum(dr.minimum(pt_seg(ax, ay, px, py, qx, qy), pt_seg(bx, by, px, py, qx, qy)),
                      dr.minimum(pt_seg(px, py, ax, ay, bx, by), pt_seg(qx, qy, ax, ay, bx, by)))
    d1 = cross(bx - ax, by - ay, px - ax, py - ay)
    d2 = cross(bx - ax, by - ay, qx - ax, qy - ay)
    d3 = cross(qx - px, qy - py, ax - px, ay - py)
    d4 = cross(qx - px, qy - py, bx - px, by - py)
    dmin = dr.select((d1 * d2 <= 0) & (d3 * d4 <= 0), 0.0, dmin)
    # Angular span of the parallelogram S_j ⊖ S_k (0 is outside it when dmin > 2 pad),
    # widened by the padding as seen from dmin.
    phi0 = dr.atan2(py - ay, px - ax)
    lo = dr.zeros(F, dr.width(lane))
    hi = dr.zeros(F, dr.width(lane))
    for vx, vy in ((px - bx, py - by), (qx - ax, qy - ay), (qx - bx, qy - by)):
        d = dr.atan2(vy, vx) - phi0
        d = d - 2 * np.pi * dr.floor((d + np.pi) / (2 * np.pi))
        lo = dr.minimum(lo, d)
        hi = dr.maximum(hi, d)
    widen = dr.asin(dr.minimum(1.0, 2 * pad_m / dr.maximum(dmin, 1e-300))) + 1e-5
    lo = phi0 + lo - widen
    hi = phi0 + hi + widen
    full = (dmin <= 2 * pad_m) | (hi - lo >= np.pi)
    scale_bins = n_bins / 4.0

    def bin_of(phi):
        s, c = dr.sincos(phi)
        return dr.minimum(dr.floor(pseudo_angle((c, s)) * scale_bins), n_bins - 1)

    b_lo = bin_of(lo)
    b_hi = bin_of(hi)
    span = b_hi - b_lo
    count = dr.select(full, n_bins, dr.select(span < 0, span + n_bins, span) + 1)
    b_lo = dr.select(full, 0.0, b_lo)
    lb = dr.maximum(dmin - 2 * pad_m, 0.0)
    keep = U(np.ascontiguousarray(oseg, np.uint32))
    valid = dr.gather(U, keep, k) != dr.gather(U, U(np.ascontiguousarray(targets, np.uint32)), jt)
    dr.eval(lb, b_lo, count, valid)
    lb_np = lb.numpy()
    ok = valid.numpy()
    lb_scale = max(float(lb_np[ok].max()) if ok.any() else 0.0, 1e-9 * 65535) / 65535.0
    kk = k.numpy()[ok].astype(np.int64)
    jj = targets[jt.numpy()[ok]].astype(np.int64)
    lbq = np.floor(lb_np[ok] / lb_scale).astype(np.int64)
    return (kk, jj, b_lo.numpy()[ok].astype(np.int64), count.numpy()[ok].astype(np.int64), lbq,
            lb_scale)


def _lists(k, j, b_lo, count, lbq, n_org, n_bins):
    """The cells' lists from the pairs of :func:`_pairs`: (entry (n,) uint32, start
    (n_org n_bins + 1,) uint32). A list holds the entry word ``j | lbq << 16`` of every pair
    (k, j) whose bins cover its bin, in increasing bound lbq, then increasing j.

    The entries of a cell (k, b) are sorted by (lbq, j) and the cells follow each other, so
    the order is that of the 64-bit key ``(k n_bins + b) << 32 | word`` (all keys distinct:
    a pair covers a bin once): one sort of the keys, whose low half is then the entry.
    (:func:`_lists_reference`, the stable radix sorts this replaces, gives the same arrays.)"""
    count = np.asarray(count, np.int64)
    word = (np.asarray(j, np.int64) | (np.asarray(lbq, np.int64) << 16)).astype(np.uint32)
    # per entry: its pair's first cell, plus its bin offset (mod n_bins)
    n = int(count.sum())
    off = np.arange(n, dtype=np.int64)
    off -= np.repeat(np.cumsum(count) - count, count)
    off += np.repeat(np.asarray(b_lo, np.int64), count)
    off %= n_bins
    off += np.repeat(np.asarray(k, np.int64) * n_bins, count)       # the cell
    key = off.astype(np.uint64)
    key <<= np.uint64(32)
    key |= np.repeat(word, count).astype(np.uint64)
    key.sort()
    entry = (key & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    per_cell = np.bincount((key >> np.uint64(32)).astype(np.int64), minlength=n_org * n_bins)
    start = np.concatenate([[0], np.cumsum(per_cell)]).astype(np.uint32)
    return entry, start


def _lists_reference(k, j, b_lo, count, lbq, n_org, n_bins):
    """:func:`_lists` as it was built before (three stable radix sorts); the tests' reference."""
    # Pairs in increasing bound, expanded to (cell, pair) entries, then stably grouped by
    # cell (two 16-bit radix passes: bin, then origin): each list is in increasing bound.
    by_lb = np.argsort(lbq.astype(np.uint16), kind="stable")
    count, b_lo, k = count[by_lb], b_lo[by_lb].astype(np.int32), k[by_lb].astype(np.int32)
    word = (j[by_lb] | (lbq[by_lb] << 16)).astype(np.uint32)
    rep = np.repeat(np.arange(len(count), dtype=np.int32), count)
    bins = np.arange(len(rep), dtype=np.int32)
    bins -= np.repeat((np.cumsum(count) - count).astype(np.int32), count)
    bins += b_lo[rep]
    bins %= n_bins
    kk = k[rep]
    srt = np.argsort(bins.astype(np.uint16), kind="stable")
    srt = srt[np.argsort(kk[srt].astype(np.uint16), kind="stable")] if n_org <= 65536 else \
        srt[np.argsort(kk[srt], kind="stable")]
    entry = word[rep[srt]]
    per_cell = np.bincount(kk.astype(np.int64) * n_bins + bins, minlength=n_org * n_bins)
    start = np.concatenate([[0], np.cumsum(per_cell)]).astype(np.uint32)
    return entry, start


#: Paths per origin–target pair from which a render builds its direction cells when the caller
#: leaves the choice to it (``render(cells=None)``): the build costs ∝ the pairs, the paths it
#: speeds up save ∝ their count. Measured on the Bunny (779 segments, 6.1e5 pairs) on a new
#: scene, 2 cores: the cells' build (~0.25 s) paid off past ~0.9e6 connect paths, ~1e6
#: vicinity paths (BVH traversal 0.093 / 0.173 / 0.691 s against cells 0.40 / 0.41 / 0.64 s at
#: 1e4 / 1e5 / 1e6 connect paths; benchmarks/RESULTS.md measures the consequence).
PATHS_PER_PAIR = 1.5


def pair_count(p0: np.ndarray, e: np.ndarray, wall_id: int = -1,
               piece_m: float = PIECE_M) -> int:
    """The origin–target pairs :func:`build` would compute for these segments (cheap: no
    geometry beyond the lengths)."""
    L = np.linalg.norm(np.asarray(e, float), axis=1)
    if len(L) == 0:
        return 0
    pieces = np.clip(np.ceil(L / piece_m), 1, MAX_PIECES).astype(np.int64)
    n_targets = len(L) - (1 if 0 <= wall_id < len(L) else 0)
    return int(pieces.sum()) * n_targets


def worth_building(n_paths: int, p0: np.ndarray, e: np.ndarray, wall_id: int = -1) -> bool:
    """Whether a render of ``n_paths`` paths (all spots) gains from building the direction
    cells of a new scene: ``n_paths ≥ PATHS_PER_PAIR × pairs`` (the BVH traverses the same
    closest hits without them)."""
    return n_paths >= PATHS_PER_PAIR * pair_count(p0, e, wall_id)


def build(p0: np.ndarray, e: np.ndarray, wall_id: int = -1, *, T=None, n_bins: int = N_BINS,
          piece_m: float = PIECE_M, pad_m: float = PAD_M, end_margin_m: float = END_MARGIN_M):
    """Direction cells of the segments p0[i] + [0, 1] e[i] (metres), or None when the scene is
    too large (more than ``MAX_PAIRS`` origin–target pairs, ``MAX_CELLS`` cells,
    ``MAX_ENTRIES`` list entries or ``MAX_SEGMENTS`` segments).

    Parameters
    ----------
    p0, e : (N, 2) arrays
        Segment start points and edge vectors, in the kernel's segment order.
    wall_id : int
        The relay wall (an origin, never a target: the kernel tests it on its own); −1: none.
    T : the backend's type namespace (:func:`refnlos.runtime.backend.types`) that computes
        the pair terms (float64); default LLVM.
    n_bins : int
        Direction bins over the circle.
    piece_m : float
        Origin piece length (metres).
    pad_m : float
        Padding (metres) of origins and of targets, before the ``PAD_ULPS`` float32 units of the
        largest coordinate are added.
    end_margin_m : float
        Rays start at least this far from a segment end (the tracer's spawn margin), so a
        piece at a segment end starts or stops there: neighbours that share the end point are
        then listed only for the directions that can reach them.
    """
    p0 = np.asarray(p0, float)
    e = np.asarray(e, float)
    n = len(p0)
    if n >= MAX_SEGMENTS or n == 0:
        return None
    L = np.linalg.norm(e, axis=1)
    pieces = np.clip(np.ceil(L / piece_m), 1, MAX_PIECES).astype(np.int64)
    is_target = np.arange(n) != wall_id
    targets = np.nonzero(is_target)[0]
    n_org = int(pieces.sum())
    if n_org * len(targets) > MAX_PAIRS or n_org * n_bins > MAX_CELLS or len(targets) == 0:
        return None
    scale = max(float(np.abs(p0).max()), float(np.abs(p0 + e).max()), 1.0)
    pad_m = pad_m + PAD_ULPS * scale * 2.0 ** -24
    first = np.concatenate([[0], np.cumsum(pieces)[:-1]])
    oseg = np.repeat(np.arange(n), pieces)
    opiece = np.arange(n_org) - first[oseg]
    # Piece k of segment i covers u in [k/n_i, (k+1)/n_i], clipped to the spawn margins.
    m = np.minimum(end_margin_m / np.maximum(L, 1e-300), 0.5)[oseg]
    fa = np.clip(opiece / pieces[oseg], m, 1.0 - m)[:, None]
    fb = np.clip((opiece + 1) / pieces[oseg], m, 1.0 - m)[:, None]
    A = p0[oseg] + e[oseg] * fa
    Bp = p0[oseg] + e[oseg] * fb
    if T is None:
        from ..runtime.backend import types
        T = types("llvm")
    k, j, b_lo, count, lbq, lb_scale = _pairs(T, A, Bp, oseg, p0[targets], p0[targets] + e[targets],
                                              targets, n_bins, pad_m)

    if int(count.sum()) > MAX_ENTRIES:
        return None
    entry, start = _lists(k, j, b_lo, count, lbq, n_org, n_bins)
    origin = np.stack([first, pieces], 1).astype(np.uint32)
    return DirectionCells(origin=origin, start=start, entry=entry, lb_scale_m=lb_scale,
                          n_bins=n_bins)


#: Builds kept by :func:`cached_build` (a render of the same geometry reuses its cells).
CACHE_SIZE = 2
_cache: "OrderedDict[str, DirectionCells | None]" = OrderedDict()


def _from_disk(key):
    """The cells stored by an earlier process (:mod:`refnlos.runtime.disk_cache`), None when
    that build found the scene too large, False when nothing is stored."""
    from ..runtime import disk_cache

    z = disk_cache.load("direction_cells", key)
    if z is None:
        return False
    if bool(z["none"]):
        return None
    return DirectionCells(origin=z["origin"], start=z["start"], entry=z["entry"],
                          lb_scale_m=float(z["lb_scale_m"]), n_bins=int(z["n_bins"]))


def _to_disk(key, cells):
    from ..runtime import disk_cache

    if cells is None:
        disk_cache.store("direction_cells", key, dict(none=np.bool_(True)))
    else:
        disk_cache.store("direction_cells", key, dict(
            none=np.bool_(False), origin=cells.origin, start=cells.start, entry=cells.entry,
            lb_scale_m=np.float64(cells.lb_scale_m), n_bins=np.int64(cells.n_bins)))


def cached_build(p0: np.ndarray, e: np.ndarray, wall_id: int = -1, *, T=None):
    """:func:`build` with the default parameters, memoised on the geometry (the last
    ``CACHE_SIZE`` distinct geometries): repeated renders of one scene build it once
    (~0.2 s for the Bunny on 2 cores), and a fresh process finds it on disk
    (:mod:`refnlos.runtime.disk_cache`)."""
    p0 = np.ascontiguousarray(p0, float)
    e = np.ascontiguousarray(e, float)
    params = (wall_id, N_BINS, PIECE_M, PAD_M, PAD_ULPS, END_MARGIN_M, MAX_PAIRS, MAX_CELLS,
              MAX_ENTRIES)
    key = hashlib.sha1(p0.tobytes() + e.tobytes() + repr(params).encode()).hexdigest()
    if key in _cache:
        _cache.move_to_end(key)
        return _cache[key]
    cells = _from_disk(key)
    if cells is False:             # not on disk: build (and store for the next process)
        cells = build(p0, e, wall_id, T=T)
        _to_disk(key, cells)
    _cache[key] = cells
    while len(_cache) > CACHE_SIZE:
        _cache.popitem(last=False)
    return cells

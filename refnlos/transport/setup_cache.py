"""Caches of the per-render set-up that depends only on the geometry and the SPADs.

A warm render of a scene that was rendered before (same segments, same SPADs, same backend)
reuses what its set-up computed then, instead of recomputing it:

- the connect estimator's shadow-ray occluder lists
  (:func:`refnlos.transport.tracer.build_occluder_intervals`; ~0.03 s for the Bunny with 64 SPADs
  on 2 cores since its broad phase, 0.13 s by the former segments × SPADs × segments kernel;
  also kept on disk);
- the BVH over the hidden segments (:func:`refnlos.transport.bvh.build`: a Python build,
  ~20 ms for the Bunny's 779 segments, the largest fixed cost of a warm render);
- the scene's physically-suspicious notes (:func:`refnlos.scene.validate.suspicious_scene_notes`,
  segments × device legs);
- ``auto``'s connection probability (:mod:`refnlos.transport.thinning`: a pilot of
  8 × 16 384 paths with fixed seeds, keyed by the prepared scene data and the kernel's
  arguments; also kept on disk). A stale entry could only change the variance, not the
  expectation: every p gives an unbiased H;
- the deterministic estimator's bounce-3 quadrature H (:mod:`refnlos.transport.deterministic`;
  ~0.25 s for the Bunny with 128 SPADs), keyed by the whole prepared scene data and the
  capture's bins: it has no random input. Kept only up to :data:`MAX_QUADRATURE_BYTES`.

The occluder lists and the quadrature H are also kept on disk for later processes
(:mod:`refnlos.runtime.disk_cache`).

Each cache is keyed by a SHA-1 of the exact input bytes (float32 segment records and SPAD
positions as uploaded, the wall index, the build constants and the backend), so a hit returns
what the build would return for these inputs: H stays bit-identical (up to the order of the
candidates inside one occluder list, which the visibility test does not depend on). Each
cache keeps the last :data:`CACHE_SIZE` distinct inputs (least recently used evicted), as
:func:`refnlos.transport.direction_cells.cached_build` does; :func:`clear` empties them.
"""
from __future__ import annotations

import dataclasses
import hashlib
import threading
from collections import OrderedDict

import numpy as np

from ..runtime.memo import IdentityMemo, clear_all

#: Distinct inputs kept per cache.
CACHE_SIZE = 2

_occluders: "OrderedDict[str, object]" = OrderedDict()
_quadrature: "OrderedDict[str, object]" = OrderedDict()
_bvhs: "OrderedDict[str, object]" = OrderedDict()
_notes: "OrderedDict[str, object]" = OrderedDict()
_thinning: "OrderedDict[str, object]" = OrderedDict()
#: Largest quadrature H (bytes, float64) that is kept.
MAX_QUADRATURE_BYTES = 64 << 20
#: Hits and misses per cache (diagnostics; tests read them).
stats = {"occluders": [0, 0], "quadrature": [0, 0], "bvh": [0, 0], "notes": [0, 0],
         "thinning": [0, 0]}
#: Renders in several threads of one process (studio tabs, a threaded Dask worker) share the
#: caches: lookups and insertions hold this lock (a build runs outside it).
_LOCK = threading.Lock()


def clear() -> None:
    """Empty every cache and memo (and reset :data:`stats`)."""
    clear_all()                       # the identity memos (runtime.memo), _SD_KEYS included
    with _LOCK:
        _occluders.clear()
        _quadrature.clear()
        _bvhs.clear()
        _notes.clear()
        _thinning.clear()
        for v in stats.values():
            v[0] = v[1] = 0


def content_key(*parts) -> str:
    """SHA-1 of the bytes of NumPy arrays and the ``repr`` of everything else, in order."""
    h = hashlib.sha1()
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"|")
    return h.hexdigest()


def _lookup(cache, name, key, build):
    with _LOCK:
        if key in cache:
            cache.move_to_end(key)
            stats[name][0] += 1
            return cache[key]
        stats[name][1] += 1
    value = build()
    with _LOCK:
        cache[key] = value
        while len(cache) > CACHE_SIZE:
            cache.popitem(last=False)
    return value


def cached_shadow_tables(T, g, n_seg: int, n_spads: int, build, constants=(), derive=None):
    """``build(T, g, n_seg, n_spads)`` (:func:`refnlos.transport.tracer.build_occluder_intervals`)
    memoised on its inputs: the uploaded float32 segment records ``g.seg_pe`` and ``g.seg_aux``
    (culling), the SPADs ``g.spads``, the wall index, the ``constants`` (version, interval
    cap, tolerances, build limit) and the backend. The (head, intervals) arrays are evaluated,
    opaque Dr.Jit arrays, shared by the renders that hit (nothing writes to them).

    ``derive(head, intervals)``: NumPy uint32 arrays computed from the build's NumPy result
    and those same inputs (:func:`refnlos.transport.tracer.visible_spads`), appended to the
    tuple as opaque UInt32 arrays (kept in memory only: cheap to derive from the disk copy)."""
    key = content_key("occluders", T.name, int(n_seg), int(n_spads),
                      np.asarray(g.seg_pe.numpy()), np.asarray(g.seg_aux.numpy()),
                      np.asarray(g.spads.numpy()),
                      g.wall_index(),
                      tuple(constants))

    def make():
        from ..runtime import disk_cache

        z = disk_cache.load("occluders", key)      # an earlier process's build
        if z is not None and z["head"].shape == (int(n_seg) * int(n_spads), 2) and \
                z["intervals"].ndim == 2 and z["intervals"].shape[1] == 2:
            out = (z["head"], z["intervals"])
        else:
            out = build(T, g, n_seg, n_spads)
            if out is None:
                return None
            disk_cache.store("occluders", key, dict(head=out[0], intervals=out[1]))
        extra = () if derive is None else tuple(derive(*out))
        return _opaque_intervals(T, *out) + tuple(_opaque_u32(T, a) for a in extra)

    return _lookup(_occluders, "occluders", key + ("+derive" if derive is not None else ""), make)


def _opaque_u32(T, a):
    from ..runtime.backend import aligned_array

    v = np.ascontiguousarray(a, np.uint32).ravel()
    x = T.UInt32(aligned_array(v if len(v) else np.zeros(4, np.uint32), np.uint32))
    T.dr.make_opaque(x)
    return x


def _opaque_intervals(T, head, iv):
    """(head, intervals) of the shadow-interval build as flat, opaque Dr.Jit arrays."""
    from ..runtime.backend import aligned_array

    v = np.ascontiguousarray(iv, np.float32).ravel()
    x = T.Float(aligned_array(v if len(v) else np.zeros(2, np.float32), np.float32))
    T.dr.make_opaque(x)
    return _opaque_u32(T, head), x


def cached_bvh(p0, p1, method):
    """``bvh.build(p0, p1, method=method)`` memoised on the float64 end points and the method.
    The tree is shared by the renders that hit: callers must not modify it (replace fields
    with ``dataclasses.replace``)."""
    from . import bvh as _bvh

    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    key = content_key("bvh", str(method), _bvh.LEAF_SIZE, p0, p1)

    def make():
        from ..runtime import disk_cache

        z = disk_cache.load("bvh", key)            # an earlier process's build (Bunny: ~20 ms)
        if z is not None:
            tree = _bvh_from_arrays(z, len(p0))
            if tree is not None:
                return tree
        tree = _bvh.build(p0, p1, method=method)
        disk_cache.store("bvh", key, dict(box=tree.box, start=tree.start, count=tree.count,
                                          escape=tree.escape, order=tree.order,
                                          n_nodes=np.int64(tree.n_nodes)))
        return tree

    return _lookup(_bvhs, "bvh", key, make)


def _bvh_from_arrays(z, n_segments: int):
    """The :class:`refnlos.transport.bvh.ThreadedBVH` of a disk-cache entry, or None when its
    arrays do not have the shapes and types of a tree over ``n_segments`` segments."""
    from . import bvh as _bvh

    try:
        n = int(z["n_nodes"])
        m = _bvh.ThreadedBVH(box=np.asarray(z["box"], np.float64),
                             start=np.asarray(z["start"]), count=np.asarray(z["count"]),
                             escape=np.asarray(z["escape"]), order=np.asarray(z["order"]),
                             n_nodes=n)
    except (KeyError, TypeError, ValueError):
        return None
    rows = m.n_layouts * n
    if m.box.shape != (rows, 4) or m.order.shape != (n_segments,) or any(
            a.shape != (rows,) or a.dtype != np.uint32 for a in (m.start, m.count, m.escape)) \
            or m.order.dtype.kind not in "iu" or (n_segments and not (
                0 <= m.order.min() and m.order.max() < n_segments)):
        return None
    return m


def cached_notes(soup, points, build):
    """``build()`` (a list of warning texts) memoised on the hidden segments ``soup``
    (end points) and ``points`` (a tuple of arrays: the wall, SPADs, laser spots, devices)."""
    key = content_key("notes", np.asarray(soup.p0, float), np.asarray(soup.p1, float),
                      *[np.asarray(p, float) for p in points])
    return list(_lookup(_notes, "notes", key, lambda: tuple(build())))


def _feed(h, obj, depth=0):
    """Feed the content of ``obj`` (arrays, dataclasses, objects, containers) to hash ``h``."""
    if depth > 8:
        raise ValueError("setup_cache: structure too deep to hash")
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__name__.encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _feed(h, getattr(obj, f.name), depth + 1)
    elif isinstance(obj, dict):
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode())
            _feed(h, obj[k], depth + 1)
    elif isinstance(obj, (list, tuple)):
        h.update(b"(")
        for v in obj:
            _feed(h, v, depth + 1)
        h.update(b")")
    elif hasattr(obj, "__dict__") and not isinstance(obj, type):
        h.update(type(obj).__name__.encode())
        _feed(h, vars(obj), depth + 1)
    else:
        h.update(repr(obj).encode())
    h.update(b"|")


def deep_key(*parts) -> str:
    """SHA-1 of the content of ``parts`` (every array, field and attribute, recursively)."""
    h = hashlib.sha1()
    for p in parts:
        _feed(h, p)
    return h.hexdigest()


#: deep_key of frozen scene data (every array read-only, as :func:`prepare` memoises them).
SD_KEYS_SIZE = 4
_SD_KEYS = IdentityMemo(SD_KEYS_SIZE)


def _frozen(obj) -> bool:
    """Every array field of the dataclass ``obj`` is read-only (its content cannot change)."""
    return all(not (isinstance(v, np.ndarray) and v.flags.writeable)
               for v in (getattr(obj, f.name) for f in dataclasses.fields(obj)))


def scene_data_key(sd) -> str:
    """``deep_key(sd)``, memoised on the identity of ``sd`` when it is frozen (the memoised
    result of :func:`refnlos.transport.scene_data.prepare`): the ~0.4 ms hash of the
    Bunny's arrays is taken once per prepared scene, not at every render."""
    hit = _SD_KEYS.get(sd)
    if hit is not None:
        return hit
    key = deep_key(sd)
    if dataclasses.is_dataclass(sd) and _frozen(sd):
        _SD_KEYS.put((sd,), key)
    return key


def cached_quadrature(backend, mode, n_rows, n_spads, n_bins, n_spots, features, params, sd,
                      build):
    """The bounce-3 quadrature H of a render (``build()`` on a miss), keyed by its prepared
    scene data ``sd`` (geometry, materials, SPADs, laser spots, devices, BVH), its mode, rows,
    SPADs, bins, laser spots, kernel ``features`` and backend name, and the capture ``params``
    (a tuple: bin width, start, count, first_and_last, radius, specialise). The returned array
    is read-only (the caller adds it to H)."""
    key = content_key("quadrature", str(backend), str(mode), int(n_rows), int(n_spads),
                      int(n_bins), int(n_spots), sorted(dict(features).items()),
                      tuple(params), scene_data_key(sd))
    nbytes = 8 * int(n_rows) * int(n_spads) * int(n_bins)
    if nbytes > MAX_QUADRATURE_BYTES:
        stats["quadrature"][1] += 1
        return build()

    def make():
        from ..runtime import disk_cache

        z = disk_cache.load("quadrature", key)    # an earlier process's build
        if z is not None and z["H"].shape == (int(n_rows), int(n_spads), int(n_bins)):
            H = np.array(z["H"], np.float64)
        else:
            H = np.asarray(build(), np.float64)
            disk_cache.store("quadrature", key, dict(H=H))
        H.setflags(write=False)
        return H

    return _lookup(_quadrature, "quadrature", key, make)


def cached_thinning(key_parts, build):
    """``build()`` → (connection probability, pilot statistics dict) memoised on
    ``key_parts`` (:func:`refnlos.transport.thinning.pilot_probability`: the pilot's
    constants, the prepared scene data key, the kernel's arguments), in memory and on
    disk."""
    key = content_key("thinning", *key_parts)
    names = ("V", "M", "c0", "c1", "paths_per_spot")

    def make():
        from ..runtime import disk_cache

        z = disk_cache.load("thinning", key)
        if z is not None:
            try:
                p = float(z["p"])
                st = {k: float(z[k]) for k in names if k in z}
                if 0.0 < p <= 1.0:
                    return p, st
            except (KeyError, TypeError, ValueError):
                pass
        p, st = build()
        disk_cache.store("thinning", key, dict(p=np.float64(p), **{
            k: np.float64(st[k]) for k in names if k in st}))
        return p, st

    return _lookup(_thinning, "thinning", key, make)

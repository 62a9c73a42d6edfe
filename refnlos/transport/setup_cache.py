"""Caches of the per-render set-up that depends only on the geometry and the SPADs.

A warm render of a scene that was rendered before (same segments, same SPADs, same backend)
reuses what its set-up computed then, instead of recomputing it:

- the connect estimator's shadow-ray occluder lists
  (:func:`refnlos.transport.tracer.build_occluder_lists`; ~0.8 s for the Bunny with 128 SPADs
  on 2 cores: one kernel of segments × SPADs × segments lanes);
- the deterministic estimator's quadrature nodes (:mod:`refnlos.transport.deterministic`).

Each cache is keyed by a SHA-1 of the exact input bytes (float32 segment records and SPAD
positions as uploaded, the wall index, the build constants and the backend), so a hit returns
what the build would return for these inputs: H stays bit-identical (up to the order of the
candidates inside one occluder list, which the visibility test does not depend on). Each
cache keeps the last :data:`CACHE_SIZE` distinct inputs (least recently used evicted), as
:func:`refnlos.transport.direction_cells.cached_build` does; :func:`clear` empties them.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

#: Distinct inputs kept per cache.
CACHE_SIZE = 2

_occluders: "OrderedDict[str, object]" = OrderedDict()
_nodes: "OrderedDict[str, object]" = OrderedDict()
#: Hits and misses per cache (diagnostics; tests read them).
stats = {"occluders": [0, 0], "nodes": [0, 0]}


def clear() -> None:
    """Empty every cache (and reset :data:`stats`)."""
    _occluders.clear()
    _nodes.clear()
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
    if key in cache:
        cache.move_to_end(key)
        stats[name][0] += 1
        return cache[key]
    stats[name][1] += 1
    value = build()
    cache[key] = value
    while len(cache) > CACHE_SIZE:
        cache.popitem(last=False)
    return value


def cached_occluder_lists(T, g, n_seg: int, n_spads: int):
    """:func:`refnlos.transport.tracer.build_occluder_lists` memoised on its inputs: the
    uploaded float32 segment records ``g.seg_pe`` and SPADs ``g.spads``, the wall index, the
    list constants and the backend. The lists are evaluated, opaque Dr.Jit arrays, shared by
    the renders that hit (nothing writes to them)."""
    from . import tracer as _tr

    key = content_key("occluders", T.name, int(n_seg), int(n_spads),
                      np.asarray(g.seg_pe.numpy()), np.asarray(g.spads.numpy()),
                      int(g.wall_id[0]) if hasattr(g.wall_id, "__getitem__") else g.wall_id,
                      _tr.OCCLUDER_LIST, _tr.OCCLUDER_PAD_M, _tr.OCCLUDER_BUILD_MAX)
    return _lookup(_occluders, "occluders", key,
                   lambda: _tr.build_occluder_lists(T, g, n_seg, n_spads))


def cached_nodes(key_parts, build):
    """The quadrature nodes of :mod:`refnlos.transport.deterministic` for ``key_parts``
    (hashed with :func:`content_key`), built by ``build()`` on a miss. The cached NumPy arrays
    are made read-only."""
    def make():
        value = build()
        for a in value:
            if isinstance(a, np.ndarray):
                a.setflags(write=False)
        return value

    return _lookup(_nodes, "nodes", content_key("nodes", *key_parts), make)

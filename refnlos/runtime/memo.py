"""Identity memos: a few results keyed on the identity of the immutable objects they were
computed from (the flattened geometry of a scene's shape tuple, the prepared scene data of a
scene, its set-up keys and notes, float32 copies of cached arrays).

A memo holds a reference to its key objects, so their ids cannot be reused by other objects
while an entry is kept; a hit also checks that the held objects *are* the ones asked about.
Each memo keeps its newest ``size`` entries. :func:`clear_all` empties every memo (called by
:func:`refnlos.transport.setup_cache.clear`, with the content-keyed caches).
"""
from __future__ import annotations

import threading

_ALL: list = []
_LOCK = threading.Lock()


class IdentityMemo:
    """``get(*objs)`` → the value stored by ``put(objs, value)`` for those very objects, or
    None. The key is the id of the first object; the others (and ``extra``, compared with
    ``==``) must match too."""

    def __init__(self, size: int):
        self.size = int(size)
        self._d: dict = {}
        with _LOCK:
            _ALL.append(self)

    def get(self, *objs, extra=None):
        hit = self._d.get(id(objs[0]))
        if hit is None or len(hit[0]) != len(objs) or hit[1] != extra or \
                not all(a is b for a, b in zip(hit[0], objs)):
            return None
        return hit[2]

    def put(self, objs, value, extra=None):
        """Store ``value`` for ``objs`` (a tuple; held until the entry is dropped); returns
        ``value``."""
        with _LOCK:
            self._d.pop(id(objs[0]), None)
            while len(self._d) >= self.size:
                self._d.pop(next(iter(self._d)), None)
            self._d[id(objs[0])] = (tuple(objs), extra, value)
        return value

    def clear(self):
        with _LOCK:
            self._d.clear()

    def __len__(self):
        return len(self._d)


def clear_all() -> None:
    """Empty every :class:`IdentityMemo`."""
    for m in list(_ALL):
        m.clear()

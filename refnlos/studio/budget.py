"""The studio's memory budget: one ledger shared by every tab of a server, and the plan of what a
tab's render will allocate, checked *before* anything is allocated.

The CLI's rule (:func:`refnlos.runtime.resources.check_memory`: a render may plan 80 % of what
is available now) is a guard for one process doing one thing. A server with many tabs needs
more: each tab's render passes that rule on its own while all of them together exhaust the
machine (issue #35: a 10^7-bin capture passed the rule and the server reached 14.5 GB; a
10^5-segment scene got it OOM-killed at 23 GB). So the studio

- sizes one budget for the whole server (:func:`default_budget_bytes`: a fraction of the
  machine's memory, ``refnlos studio --memory-budget``),
- plans each render from the scene alone (:func:`render_plan`: the engine's own H plan from
  :func:`refnlos.transport.render.check_render_memory`, the bounce-3 quadrature's nodes, the
  per-segment set-up, the reconstruction of :func:`refnlos.imaging.pipeline.check_memory`, the
  frames and the studio's own copies of H),
- reserves the plan in the ledger before the render starts (:meth:`MemoryBudget.reserve`;
  refused with a one-line :class:`StudioMemoryError` listing the items, what the other tabs
  hold and the budget), hands the engine the tab's share as its ``available_memory`` so that
  the engine's own check applies the same budget, and
- shrinks the reservation to what stays (the last capture and image, for the downloads) when
  the render ends, and drops it when the tab closes (:func:`return_memory` gives freed memory
  back to the system).
"""
from __future__ import annotations

import math
import os
import re
import threading
from typing import Dict, List, Optional, Sequence, Tuple

from ..runtime import resources
from ..runtime.resources import format_bytes, return_memory  # noqa: F401 (re-exported)

#: The time axis of H is summed into at most this many columns for display (the downloads keep
#: every bin).
H_DISPLAY_COLUMNS = 640
#: Fluence picture: pixels (width, height).
FLUENCE_RESOLUTION = (320, 180)

__all__ = ["MemoryBudget", "StudioMemoryError", "default_budget_bytes", "parse_size",
           "render_plan", "retained_plan", "message_plan", "frame_size", "h_entries",
           "return_memory", "machine_memory_bytes",
           "DEFAULT_BUDGET_FRACTION", "QUADRATURE_BYTES_PER_LANE", "SEGMENT_BYTES",
           "MESSAGE_BYTES_FACTOR"]

#: Default budget: this share of the machine's memory (the smaller of physical memory and the
#: process's cgroup limit).
DEFAULT_BUDGET_FRACTION = 0.5
#: Host bytes per lane (quadrature node x laser spot) of the bounce-3 quadrature
#: (``transport/deterministic.py``: ``_nodes`` and ``_node_connections``), which the engine's
#: memory check does not count. Measured: 112-124 B per lane (Line, single mode, 3.2e5-1.1e7
#: lanes, peak RSS minus the RSS before); 160 with margin.
QUADRATURE_BYTES_PER_LANE = 160
#: Host bytes per flattened segment of a render's set-up (BVH, scene data, shadow-interval
#: lists), beyond the quadrature. Measured: 2.8 KB per segment (peak RSS, 10^5 short random
#: segments, estimator connect, two batches); 4 KiB with margin.
SEGMENT_BYTES = 4096
#: A message of n bytes needs about this many times n while it is parsed into a Scene (JSON
#: objects, the loader's tables and the frozen shapes; tracemalloc peak 15.6x for a 3.9 MB
#: message of 10^5 segments).
MESSAGE_BYTES_FACTOR = 24


class StudioMemoryError(MemoryError):
    """A request that does not fit in the studio's memory budget (one line: the items, the
    budget, what other tabs hold, the fix)."""


def machine_memory_bytes() -> Optional[int]:
    """The machine's memory as this process sees it: the smaller of physical memory
    (``MemTotal``) and the cgroup limit; None when unknown."""
    total = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    total = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if total is None:
        try:
            total = int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            total = None
    for version, base in resources._cgroup_dirs():
        name = "memory.max" if version == 2 else "memory.limit_in_bytes"
        lim = resources._read_int(os.path.join(base, name))
        if lim is not None and lim < (1 << 60):
            total = lim if total is None else min(total, lim)
    return total


def default_budget_bytes(fraction: float = DEFAULT_BUDGET_FRACTION) -> int:
    """``fraction`` of :func:`machine_memory_bytes` (4 GiB when the machine's memory is
    unknown)."""
    m = machine_memory_bytes()
    return int(fraction * m) if m else 4 << 30


_SIZE_RE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*([kmgt]?i?b?|%)?\s*$", re.I)
_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9,
          "t": 1e12, "tb": 1e12, "ki": 1 << 10, "kib": 1 << 10, "mi": 1 << 20, "mib": 1 << 20,
          "gi": 1 << 30, "gib": 1 << 30, "ti": 1 << 40, "tib": 1 << 40}


def parse_size(text: str, field: str = "--memory-budget") -> int:
    """``"4GiB"``, ``"512 MB"``, ``"2g"``, ``"1000000"`` (bytes) or ``"25%"`` (of the machine's
    memory) → bytes; ValueError naming ``field`` otherwise."""
    m = _SIZE_RE.match(str(text))
    if not m:
        raise ValueError(f"{field}: {text!r} is not a size (e.g. 4GiB, 512MB, 25%)")
    value, unit = float(m.group(1)), (m.group(2) or "").lower()
    if unit == "%":
        if not 0 < value <= 100:
            raise ValueError(f"{field}: {text!r} must be a percentage in (0, 100]")
        return default_budget_bytes(value / 100.0)
    n = value * _UNITS[unit]
    if not (math.isfinite(n) and n >= 1 << 20):
        raise ValueError(f"{field}: {text!r} must be at least 1 MiB")
    return int(n)


class MemoryBudget:
    """One memory budget shared by every tab: a ledger of reservations (owner → planned
    bytes), thread-safe.

    Parameters
    ----------
    total : bytes the studio's planned allocations may use in all (default
        :func:`default_budget_bytes`).
    """

    def __init__(self, total: Optional[int] = None):
        self.total = int(default_budget_bytes() if total is None else total)
        self._lock = threading.Lock()
        self._held: Dict[object, int] = {}

    @property
    def used(self) -> int:
        with self._lock:
            return sum(self._held.values())

    def held(self, owner) -> int:
        with self._lock:
            return self._held.get(owner, 0)

    def left_for(self, owner) -> int:
        """Bytes ``owner`` may plan in all (the budget minus what the others hold)."""
        with self._lock:
            return self.total - sum(v for k, v in self._held.items() if k is not owner)

    def reserve(self, owner, items: Sequence[Tuple[str, int]], what: str,
                fix: str = "") -> int:
        """Replace ``owner``'s reservation by the sum of ``items`` when it fits in the budget
        beside the other owners' reservations, else raise :class:`StudioMemoryError` (the
        owner's old reservation is dropped then too: its old request is over). Returns the
        bytes reserved."""
        need = int(sum(max(0, int(b)) for _, b in items))
        with self._lock:
            others = sum(v for k, v in self._held.items() if k is not owner)
            if need + others > self.total:
                self._held.pop(owner, None)
                parts = ", ".join(f"{label} {format_bytes(b)}" for label, b in items if b > 0)
                shared = (f"; other tabs hold {format_bytes(others)} of it" if others else "")
                raise StudioMemoryError(
                    f"{what}: needs {format_bytes(need)} of memory ({parts}), more than the "
                    f"studio's memory budget of {format_bytes(self.total)} allows{shared} "
                    f"(refnlos studio --memory-budget). {fix}".rstrip())
            self._held[owner] = need
        return need

    def try_reserve(self, owner, nbytes: int) -> bool:
        """Reserve ``nbytes`` for ``owner`` when they fit (True), else change nothing."""
        with self._lock:
            others = sum(v for k, v in self._held.items() if k is not owner)
            if int(nbytes) + others > self.total:
                return False
            self._held[owner] = int(nbytes)
            return True

    def release(self, owner) -> None:
        with self._lock:
            self._held.pop(owner, None)


# --------------------------------------------------------------------------------------------
# Plans (label, bytes) of what a tab allocates
# --------------------------------------------------------------------------------------------

def _n_spots(scene) -> int:
    mode = scene.capture.mode
    if mode == "single":
        return 1
    if mode == "confocal":
        return int(scene.spads.count)
    lp = scene.capture.laser_points
    return int(scene.spads.count) if lp is None else len(lp)


def _geometry(scene):
    """(flattened segments, total length in metres) of the hidden scene."""
    import numpy as np

    from ..scene.geometry import flatten_scene

    soup = flatten_scene(scene)   # memoised: the render reuses it
    if len(soup) == 0:
        return 0, 0.0
    d = np.asarray(soup.p1, float) - np.asarray(soup.p0, float)
    return len(soup), float(np.hypot(d[:, 0], d[:, 1]).sum())


def _quadrature_nodes(scene, n_segments: int, length_m: float) -> float:
    """An upper bound of the bounce-3 quadrature's nodes (cells of Δt/8 on every hidden
    segment, ``deterministic._nodes``; delta materials counted too), 0 when the estimator
    does not use the quadrature."""
    c = scene.capture
    if c.estimator not in ("auto", "deterministic") or not c.bounce_min <= 3 <= c.bounce_max:
        return 0.0
    h = float(c.delta_t_m) / 8.0
    if not h > 0:
        return math.inf
    return length_m / h + n_segments   # Σ ceil(L_i / h) <= Σ L_i / h + n


def h_entries(scene) -> int:
    """Entries of the capture's H: laser rows x SPADs x time bins."""
    rows = _n_spots(scene) if scene.capture.mode == "exhaustive" else 1
    return int(rows) * int(scene.spads.count) * int(scene.capture.n_bins)


def render_plan(scene, frame_bytes: int = 0) -> List[Tuple[str, int]]:
    """What a tab's render of ``scene`` allocates at most, as (label, bytes): the engine's
    H plan (:func:`refnlos.transport.render.check_render_memory`, its own rule), the
    quadrature nodes and the set-up per segment (not in the engine's plan), the studio's
    copies of H (the running estimate of two runs combined in float64, the capture kept for
    the downloads, the display sums, a download being written), the reconstruction
    (:func:`refnlos.imaging.pipeline.check_memory`) and the frames (``frame_bytes``: the
    encoded frame and the one waiting to be sent)."""
    from ..imaging.pipeline import BYTES_PER_H_ENTRY, BYTES_PER_VOXEL
    from ..runtime.backend import resolve_backend
    from ..transport.render import check_render_memory
    from ..transport.tracer import default_lanes

    if not scene.is_nlos:   # no relay wall: the fluence picture is the render
        return [(f"set-up of {len(scene.objects)} shapes", SEGMENT_BYTES * len(scene.objects)),
                ("fluence pictures", 64 * FLUENCE_RESOLUTION[0] * FLUENCE_RESOLUTION[1]),
                ("frames", 2 * int(frame_bytes))]
    c = scene.capture
    rows = _n_spots(scene) if c.mode == "exhaustive" else 1
    n_spads = int(scene.spads.count)
    n = h_entries(scene)
    engine = check_render_memory(
        c.mode, rows, n_spads, int(c.n_bins), default_lanes(resolve_backend()),
        deterministic=c.estimator in ("auto", "deterministic"), available=1 << 62)
    segs, length = _geometry(scene)
    nodes = _quadrature_nodes(scene, segs, length)
    lanes = nodes * _n_spots(scene)
    quad = QUADRATURE_BYTES_PER_LANE * lanes
    nx, ny = scene.reconstruction.resolution
    return [
        ("engine H plan (accumulator, result, kernel H, lane state)", int(engine)),
        (f"bounce-3 quadrature ({lanes:.3g} node-spot lanes)",
         int(quad) if math.isfinite(quad) else 1 << 62),
        (f"set-up of {segs} segments", SEGMENT_BYTES * segs),
        ("studio copies of H (two runs combined in float64, the kept capture, display, "
         "download)", (8 + 8 + 8 + 4 + 4 + 4 + 8) * n),
        ("reconstruction", BYTES_PER_VOXEL * int(nx) * int(ny) + BYTES_PER_H_ENTRY * n),
        ("frames", 2 * int(frame_bytes)),
    ]


def retained_plan(scene, frame_bytes: int = 0) -> List[Tuple[str, int]]:
    """What a tab keeps after its render ended: the last capture (float32 H) and image, the
    re-imaging of a reconstruction-only edit, a download being written, the last frame."""
    from ..imaging.pipeline import BYTES_PER_H_ENTRY, BYTES_PER_VOXEL

    if not scene.is_nlos:
        return [("frames", 2 * int(frame_bytes))]
    n = h_entries(scene)
    nx, ny = scene.reconstruction.resolution
    return [("kept capture and download", (4 + 8) * n),
            ("reconstruction", BYTES_PER_VOXEL * int(nx) * int(ny) + BYTES_PER_H_ENTRY * n),
            ("frames", 2 * int(frame_bytes))]


def message_plan(nbytes: int) -> List[Tuple[str, int]]:
    """What parsing a message of ``nbytes`` bytes needs (:data:`MESSAGE_BYTES_FACTOR`)."""
    return [(f"parsing a message of {format_bytes(nbytes)}", MESSAGE_BYTES_FACTOR * int(nbytes))]


def frame_size(scene, phase: bool = False, fluence: bool = False) -> int:
    """Bytes of one encoded frame of ``scene`` (float32 arrays; H summed to at most 640
    columns)."""

    nx, ny = scene.reconstruction.resolution
    rows_shown = int(scene.spads.count)
    b = 4 * int(nx) * int(ny) * (2 if phase else 1)
    b += 4 * rows_shown * min(int(scene.capture.n_bins), H_DISPLAY_COLUMNS)
    if fluence or not scene.is_nlos:
        b += 4 * FLUENCE_RESOLUTION[0] * FLUENCE_RESOLUTION[1]
    return b + 64 * 1024   # header, phasor kernel plot

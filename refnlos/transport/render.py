"""Public entry points of the engine: :func:`render` and :func:`render_progressive`.

Normalisation (REFERENCE §2): every lane of a batch traces one light path of *unit* laser power;
the deposits of all batches are summed in float64 and divided by the number of paths traced per
laser spot, so H estimates ∫_bin L_o(x_s → x_s0, t) dt independently of the sample count and the
batch size. Batch b uses the PCG32 stream (initstate, initseq) = splitmix64-derived from
(seed, b), each lane its own sequence, so a render is reproducible for a given seed, backend and
batch size.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import sys
import threading
import time
import warnings
from types import SimpleNamespace
from typing import Callable, Iterator, Optional

import numpy as np

from ..capture import Capture
from ..materials import registry as _materials
from ..options import CaptureMode, Estimator
from ..scene.geometry import flatten_scene
from ..scene.model import Scene
from ..runtime import backend as _backend
from ..runtime.resources import check_memory
from .scene_data import TransportError, general_features, prepare
from ..runtime.memo import IdentityMemo
from .temporal import build_temporal
from .tracer import Kernel, default_lanes, record_buffer_bytes

#: True once a kernel launch was abandoned by an interruption (its worker thread still runs
#: in Dr.Jit): the command line then ends the process with ``os._exit`` after writing its
#: result, instead of waiting for the launch at interpreter exit.
ABANDONED = False
#: Name of the worker threads of interruptible launches.
WORKER_NAME = "refnlos-batch"


_RUNNING = 0
_RUNNING_LOCK = threading.Lock()


def abandoned_launches() -> int:
    """How many kernel launches are still running in worker threads (after an interruption:
    the abandoned ones)."""
    with _RUNNING_LOCK:
        return _RUNNING

#: Default number of light paths per batch, summed over the laser spots of the batch.
DEFAULT_LANES = 1 << 20
_MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def batch_seed(seed: int, batch: int):
    """(initstate, initseq) of batch ``batch`` of a render with ``seed`` (64-bit integers)."""
    s = _splitmix64((int(seed) & _MASK64) ^ _splitmix64(int(batch) + 1))
    q = _splitmix64(s ^ 0xDA3E39CB94B95BDB)
    return s, q


#: Bytes of per-lane kernel state counted by the memory check (loop state, RNG, ...).
LANE_STATE_BYTES = 256


#: Bytes of the bounded blocks in which H is transposed when written (refnlos.io.hdf5).
WRITE_BLOCK_BYTES = 64 << 20
#: Largest --threads / threads= accepted (more worker threads than this is a typo).
MAX_THREADS = 1024


def check_threads(threads, field: str = "threads", error=None):
    """``threads`` (None or an integer in [1, :data:`MAX_THREADS`]), else ``error`` (default
    :class:`TransportError`) naming ``field``: the one check of ``render(threads=)`` and the
    command line's ``--threads``."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(
            threads, (int, np.integer)) or not 1 <= threads <= MAX_THREADS):
        raise (error or TransportError)(
            f"{field}: {threads!r} must be an integer in [1, {MAX_THREADS}] (CPU worker "
            f"threads; this machine has {os.cpu_count()} cores)")
    return threads


def check_render_memory(mode: str, n_rows: int, n_spads: int, n_bins: int, n_lanes: int, *,
                        deterministic: bool = False, kernel_float64: bool = False,
                        available: Optional[int] = None, extra=()) -> int:
    """Check that a render's large allocations fit in the available memory (before any work).

    Counted: the float64 H accumulator, the float32 result, the H of one kernel launch (float32,
    float64 with ``kernel_float64``) and its host copy, the bounce-3 quadrature H
    (``deterministic``, float64), the per-lane kernel state, the block in which H is transposed
    when it is written, and the ``extra`` (label, bytes) items of the caller (e.g. the previous
    part of a resumed render). The available memory respects cgroup and ``ulimit -v`` limits
    (:func:`refnlos.runtime.resources.available_memory_bytes`). Raises
    :class:`TransportError` naming the sizes and the fix. Returns the total.
    """
    n = int(n_rows) * int(n_spads) * int(n_bins)
    shape = f"{mode} H {n_rows} x {n_spads} x {n_bins}" if mode == "exhaustive" else (
        f"{mode} H {n_spads} x {n_bins}")
    kb = 8 if kernel_float64 else 4
    items = [("H accumulator (float64)", 8 * n), ("H result (float32)", 4 * n),
             (f"kernel H + host copy (float{8 * kb})", 2 * kb * n)]
    if deterministic:
        items.append(("bounce-3 quadrature H (float64)", 8 * n))
    items.append((f"lane state ({n_lanes} lanes)", LANE_STATE_BYTES * int(n_lanes)))
    items.append(("H written (transposed block)", min(4 * n, WRITE_BLOCK_BYTES)))
    items.extend((str(label), int(b)) for label, b in extra)
    return check_memory(
        items, what=f"capture ({shape})", available=available, error=TransportError,
        fix="Reduce capture.n_bins, the SPAD count (spads.count) or the laser points "
            "(capture.laser_points), or use a smaller batch_size / fewer lanes.")


#: A scene whose relay wall midpoint is farther than this from the origin (metres) is traced
#: relative to that midpoint (see :func:`scene_offset`).
SHIFT_THRESHOLD_M = 100.0
#: Coordinates (after any shift) whose float32 spacing exceeds this fraction of a time bin
#: (or of the capture radius) give a PrecisionWarning.
PRECISION_FRACTION = 1.0 / 50.0

_POINT_FIELDS = ("p0", "p1", "center", "position", "start", "end", "origin", "target")


class PrecisionWarning(UserWarning):
    """The scene's coordinates are too large for float32 positions at its time resolution."""


def scene_offset(scene: Scene) -> tuple:
    """(x, y) the scene is traced relative to: the relay wall's midpoint when it lies more
    than :data:`SHIFT_THRESHOLD_M` from the origin, else (0, 0) (nothing changes)."""
    w = scene.wall
    if w is None:
        return (0.0, 0.0)
    cx = 0.5 * (float(w.p0[0]) + float(w.p1[0]))
    cy = 0.5 * (float(w.p0[1]) + float(w.p1[1]))
    if math.hypot(cx, cy) <= SHIFT_THRESHOLD_M:
        return (0.0, 0.0)
    return (cx, cy)


def _shift(obj, dx: float, dy: float):
    if isinstance(obj, (list, tuple)) and not (len(obj) == 2 and all(
            isinstance(v, (int, float)) for v in obj)):
        return type(obj)(_shift(o, dx, dy) for o in obj)
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        return obj
    changes = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if f.name in _POINT_FIELDS and isinstance(v, (tuple, list)) and len(v) == 2:
            changes[f.name] = (float(v[0]) + dx, float(v[1]) + dy)
        elif f.name in ("points", "laser_points") and v is not None:
            changes[f.name] = tuple((float(p[0]) + dx, float(p[1]) + dy) for p in v)
        elif f.name in ("x_min", "x_max"):
            changes[f.name] = float(v) + dx
        elif f.name in ("y_min", "y_max"):
            changes[f.name] = float(v) + dy
        elif f.name in ("objects", "emitters") or dataclasses.is_dataclass(v):
            if f.name not in ("material", "reconstruction"):
                changes[f.name] = _shift(v, dx, dy)
    return dataclasses.replace(obj, **changes) if changes else obj


def translate_scene(scene: Scene, dx: float, dy: float) -> Scene:
    """The scene moved by (dx, dy) metres (every shape, emitter, the wall, SPADs, laser and
    sensor devices, laser points and bounds), in float64. The reconstruction grid is left."""
    return _shift(scene, float(dx), float(dy))


def check_precision(scene: Scene, soup=None) -> None:
    """Warn when the largest coordinate's float32 spacing exceeds
    :data:`PRECISION_FRACTION` of the time bin or the capture radius. ``soup``:
    ``flatten_scene(scene)`` when the caller has it."""
    if soup is None:
        soup = flatten_scene(scene)
    pts = [np.abs(soup.p0).max() if len(soup) else 0.0,
           np.abs(soup.p1).max() if len(soup) else 0.0]
    for d in (scene.laser.origin, scene.sensor.origin):
        pts.append(max(abs(float(d[0])), abs(float(d[1]))))
    big = float(max(pts))
    ulp = float(np.spacing(np.float32(big))) if big > 0 else 0.0
    res = min(scene.capture.delta_t_m, scene.capture.capture_radius_m)
    if ulp > PRECISION_FRACTION * res:
        warnings.warn(
            f"scene: coordinates up to {big:.3g} m from the relay wall give float32 positions "
            f"spaced {ulp:.2g} m, more than {PRECISION_FRACTION:.2g} of the time bin / capture "
            f"radius ({res:.3g} m): times will be off by up to a few bins; make the scene "
            "smaller or the bins wider", PrecisionWarning, stacklevel=4)


#: Notes of frozen (memoised) scene data, soup and wall → notes.
_NOTES = IdentityMemo(4)


def _warn_suspicious(scene: Scene, sd, soup=None) -> None:
    """SceneWarnings for geometry on the relay wall and blocked device legs (the notes are
    memoised on the geometry: :func:`refnlos.transport.setup_cache.cached_notes`)."""
    from ..scene.validate import SceneWarning, suspicious_scene_notes
    from .setup_cache import cached_notes

    if soup is None:
        soup = flatten_scene(scene)
    notes = _NOTES.get(sd, soup, scene.wall)  # memoised scene data: same segments, points
    if notes is None:
        w = scene.wall
        points = (np.zeros((0, 2)) if w is None else np.array([w.p0, w.p1], float), sd.spads,
                  sd.laser_spots, sd.laser_origin, sd.sensor_origin)
        notes = cached_notes(soup, points, lambda: suspicious_scene_notes(
            scene, soup, sd.spads, sd.laser_spots, sd.laser_origin, sd.sensor_origin))
        if not sd.spads.flags.writeable and not sd.laser_spots.flags.writeable:
            _NOTES.put((sd, soup, scene.wall), notes)
    for note in notes:
        warnings.warn(f"scene {scene.name!r}: {note}", SceneWarning, stacklevel=4)


def _interrupted(exc: BaseException):
    """The KeyboardInterrupt (or subclass, e.g. a SIGTERM's) that caused ``exc`` directly or
    through its chain, or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _version() -> str:
    try:
        from .. import __version__
        return __version__
    except Exception:  # pragma: no cover
        return "unknown"


def check_gpu_render_memory(mode: str, n_rows: int, n_spads: int, n_bins: int, n_lanes: int, *,
                            kernel_float64: bool = False,
                            available: Optional[int] = None, extra=()) -> int:
    """Check that the GPU part of a CUDA render fits in the GPU's free memory (before any work):
    the H of one kernel launch, the per-lane kernel state and ``extra`` (name, bytes) items
    such as the connecting-vertex buffer (the accumulator and the result stay on the host,
    :func:`check_render_memory`). Same rule as every memory check
    (:func:`refnlos.runtime.resources.check_memory` with ``device="cuda"``); no check when the
    free GPU memory is unknown. Raises :class:`TransportError`; returns the GPU bytes."""
    n = int(n_rows) * int(n_spads) * int(n_bins)
    kb = 8 if kernel_float64 else 4
    items = [(f"kernel H (float{8 * kb})", kb * n),
             (f"lane state ({n_lanes} lanes)", LANE_STATE_BYTES * int(n_lanes))] + list(extra)
    return check_memory(
        items, what=f"capture on the GPU ({mode} H {n_rows} x {n_spads} x {n_bins})",
        available=available, error=TransportError, device="cuda",
        fix="Reduce capture.n_bins or the SPAD / laser point count, use a smaller batch_size / "
            "fewer lanes, or render with backend='llvm'.")


_IR_LOCK = threading.Lock()
_IR_DEPTH = 0
_IR_SAVED = None


#: Dr.Jit's packet gathers in the render kernels (one 16-byte load per lane for a 4-float
#: record instead of four scalar gathers). They need aligned sources: every array the
#: kernels gather from is uploaded 64-byte aligned (runtime.backend.aligned_array), so the IR
#: does not depend on where NumPy's allocator put an input, and warm renders find their
#: kernels in the cache (tests/transport/test_auto_estimator.py). Before the uploads were
#: aligned, packet fusion varied from render to render and recompiled the Bunny's kernels;
#: they were off. On 2 AVX2 cores, one process, interleaved rounds, H bit-identical: fig6
#: Bunny kernel times off → on path loop 297 → 188 ms, connection launch 487 → 449 ms; render
#: wall time on / off: fig6 (auto) 0.84, Bunny vicinity 0.81, Line vicinity 0.82, three
#: segments connect 0.84 (6 rounds each).
PACKET_GATHERS = True


@contextlib.contextmanager
def stable_kernel_ir():
    """Dr.Jit's packet gathers set to :data:`PACKET_GATHERS` while the block traces and
    launches kernels, then the previous setting back (nested and concurrent blocks: restored
    when the last one ends), so that every render kernel is traced with the same gather mode
    whatever the process set (the studio turns packet ops off for its other kernels). The
    gathered values, and so H, are bit-identical either way."""
    global _IR_DEPTH, _IR_SAVED
    dr = _backend.drjit()
    flag = dr.JitFlag.PacketOps
    with _IR_LOCK:
        if _IR_DEPTH == 0:
            _IR_SAVED = bool(dr.flag(flag))
            if _IR_SAVED != PACKET_GATHERS:
                dr.set_flag(flag, PACKET_GATHERS)
        _IR_DEPTH += 1
    try:
        yield
    finally:
        with _IR_LOCK:
            _IR_DEPTH -= 1
            if _IR_DEPTH == 0 and _IR_SAVED != PACKET_GATHERS:
                dr.set_flag(flag, _IR_SAVED)


#: Paths per laser spot in one batch of a render with a ``rel_error`` target (when no
#: batch_size is given): the error is estimated from the spread of the batches.
REL_ERROR_BATCH = 1024
#: Batches traced before the first estimate of the error (fewer give too noisy a spread).
REL_ERROR_MIN_BATCHES = 4
#: What ``rel_error`` measures (also in the capture metadata, ``rel_error_statistic``).
REL_ERROR_STATISTIC = (
    "rms over SPADs (and laser rows) with a non-zero steady sum of the relative standard error "
    "of the steady per-SPAD sum sum_t H[s, t]; the standard error is the batch-to-batch spread "
    "of the Monte Carlo part, sqrt(sum_b n_b (S_b - S)^2 / ((B - 1) N)), relative to the total "
    "S + S_quadrature")


def check_rel_error(rel_error):
    """``rel_error`` as a float in (0, 1), or None; :class:`TransportError` otherwise."""
    if rel_error is None:
        return None
    if isinstance(rel_error, bool) or not isinstance(rel_error, (int, float, np.floating)) or \
            not (0.0 < float(rel_error) < 1.0):
        raise TransportError(f"rel_error: {rel_error!r} must be a number in (0, 1), the "
                             "target relative standard error of H (e.g. 0.01 for 1 %)")
    return float(rel_error)


def resolve_estimator(estimator: str, bounce_min: int, bounce_max: int, *,
                      extruded: bool = False, temporal: bool = False, laser: bool = True):
    """(engine estimator, {bounce order: estimator}) of a requested ``estimator``.

    ``auto`` takes, per bounce order, the cheapest estimator for a given accuracy: the
    quadrature of :mod:`refnlos.transport.deterministic` for the third bounce (the order it
    covers; exact up to its cell size, no variance) and the unbiased connection to every SPAD
    for the other orders; the engine then runs ``deterministic``. Where the quadrature does not
    apply (bounce 3 outside [bounce_min, bounce_max], temporal profiles, a light spread other
    than a laser: ``laser=False``) ``auto`` is ``connect``. With ``extruded`` the quadrature
    adds the line-source delays of its two legs
    (:func:`refnlos.transport.deterministic.extruded_delays`). ``vicinity`` is used only when
    asked for (Flatland emulation). Bounce-3 paths through a delta vertex (mirror, glass) are
    deposited by the vicinity rule under ``connect`` and ``deterministic`` alike
    (REFERENCE §4); the map names the estimator of the diffuse paths.
    """
    est = estimator
    if estimator == "auto":
        est = "deterministic" if (bounce_min <= 3 <= bounce_max and not temporal
                                  and laser) else "connect"
    per = {}
    for k in range(int(bounce_min), int(bounce_max) + 1):
        if est == "deterministic":
            per[str(k)] = "deterministic" if k == 3 else "connect"
        else:
            per[str(k)] = est
    return est, per


def rel_error_estimate(batch_sums, paths, H_det_steady=None) -> float:
    """The ``rel_error`` statistic (:data:`REL_ERROR_STATISTIC`) of a render so far.

    Parameters
    ----------
    batch_sums : list of (n_b, S_b)
        Paths per spot of batch b and its steady per-SPAD sum (n_rows, n_spads) per path.
    paths : int
        Total paths per spot N = sum_b n_b.
    H_det_steady : (n_rows, n_spads) array, optional
        Steady sum of the quadrature part (no variance).

    Returns inf with fewer than two batches or no non-zero steady sum.
    """
    if len(batch_sums) < 2 or paths <= 0:
        return float("inf")
    n = np.array([b[0] for b in batch_sums], np.float64)
    S = np.stack([b[1] for b in batch_sums])
    mean = np.tensordot(n, S, 1) / paths
    var = np.tensordot(n, (S - mean) ** 2, 1) / (len(n) - 1)
    se = np.sqrt(var / paths)
    total = mean + (0.0 if H_det_steady is None else H_det_steady)
    ok = total > 0
    if not ok.any():
        return float("inf")
    return float(np.sqrt(np.mean((se[ok] / total[ok]) ** 2)))


#: float32 copies of read-only float64 arrays (the cached bounce-3 quadrature H).
_F32 = IdentityMemo(2)


def _float32_copy(a: np.ndarray) -> np.ndarray:
    """A new, writable ``a.astype(float32)``; the conversion of a read-only ``a`` (which cannot
    change) is done once and then copied (a copy takes ~0.45× the conversion's time)."""
    if a.flags.writeable:
        return a.astype(np.float32)
    hit = _F32.get(a)
    if hit is None:
        hit = _F32.put((a,), a.astype(np.float32))
    return hit.copy()


class _Run:
    """Validated parameters and the compiled kernel of one render."""

    def __init__(self, scene: Scene, samples, seed, estimator, mode, backend, batch_size,
                 threads, specialise=True, bvh=None, tally=False, lanes=None, first_batch=0,
                 extruded=False, available_memory=None, occluder_lists=True,
                 wavelength_nm=None, reproducible=False, emitter_profile=None,
                 sensor_profile=None, scattering_delays=None, cells=None, extra_memory=(),
                 interruptible=False, rel_error=None, internal_force_trace=False,
                 compact=True, connection_probability=None):
        if not isinstance(scene, Scene):
            raise TypeError(f"render: scene must be a refnlos Scene, got {type(scene).__name__}")
        cap = scene.capture
        self.scene = scene
        self.mode = CaptureMode.canonical(mode or cap.mode, error=TransportError)
        self.estimator = Estimator.canonical(estimator or cap.estimator, error=TransportError)
        self.rel_error = check_rel_error(
            rel_error if rel_error is not None else getattr(cap, "rel_error", None))
        self.samples = int(cap.samples if samples is None else samples)
        if self.samples < 1:
            raise TransportError(f"samples: {self.samples} must be >= 1 light paths per spot")
        self.seed = cap.seed if seed is None else seed
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or \
                not 0 <= int(self.seed) <= _MASK64:
            raise TransportError(f"seed: {self.seed!r} must be a non-negative 64-bit integer "
                                 f"(0 .. {_MASK64}), as capture.seed in a scene file")
        self.seed = int(self.seed)
        if not (cap.delta_t_m > 0 and math.isfinite(cap.delta_t_m)):
            raise TransportError(f"capture.delta_t_m: {cap.delta_t_m} must be positive")
        if cap.n_bins < 1:
            raise TransportError(f"capture.n_bins: {cap.n_bins} must be >= 1")
        if cap.bounce_min < 1 or cap.bounce_max < cap.bounce_min:
            raise TransportError(
                f"capture.bounce_min/bounce_max: [{cap.bounce_min}, {cap.bounce_max}] must satisfy "
                "1 <= bounce_min <= bounce_max")
        # Every estimator needs r: connect and deterministic use the vicinity rule for wall hits
        # after a specular vertex.
        if not cap.capture_radius_m > 0:
            raise TransportError(
                f"capture.capture_radius_m: {cap.capture_radius_m} must be > 0")
        check_threads(threads)
        self.backend = _backend.resolve_backend(backend)
        self.T = _backend.types(self.backend)
        self.threads = threads   # for this render's launches only (_backend.threads_for)
        # Far from the origin, float32 positions in the kernel lose the time resolution:
        # trace the scene shifted to its relay wall (float64 shift, exact for path lengths)
        # and shift the capture's points back. Scenes near the origin are not touched.
        self.offset = scene_offset(scene)
        traced = translate_scene(scene, -self.offset[0], -self.offset[1]) \
            if self.offset != (0.0, 0.0) else scene
        soup = flatten_scene(traced)   # once: precision check, scene data, notes
        check_precision(traced, soup)
        self.sd = prepare(traced, self.mode, bvh=bvh, soup=soup)
        _warn_suspicious(traced, self.sd, soup)
        n_spots = len(self.sd.laser_spots)
        n_rows = n_spots if self.mode == "exhaustive" else 1
        self.first_batch = int(first_batch)
        if self.first_batch < 0:
            raise TransportError(f"first_batch: {first_batch} must be >= 0 (the index of the "
                                 "first batch to trace)")
        self.extruded = bool(extruded)
        self.reproducible = bool(reproducible)
        self.temporal = build_temporal(
            scene, emitter_profile=emitter_profile, sensor_profile=sensor_profile,
            scattering_delays=scattering_delays, bounce_max=cap.bounce_max)
        # The light device's spread (LaserDevice.spread): paths start at the laser spot, or
        # at the first hit of a ray drawn from the device (tracer._start_spread).
        lz = scene.laser
        self.spread = None if lz.is_laser or not scene.is_nlos else \
            (lz.spread, float(lz.spread_rad), float(lz.width_m))
        if self.spread is not None and self.mode != "single":
            raise TransportError(
                f"laser.spread: {lz.spread!r} is not a laser, and a {self.mode} capture moves "
                "a laser spot over the wall; use mode='single' or spread 'laser'")
        if self.spread is not None and self.estimator == "deterministic":
            raise TransportError(
                f"estimator: 'deterministic' (the bounce-3 quadrature from the laser spot) "
                f"needs a laser; laser.spread is {lz.spread!r}: use estimator='connect' "
                "(or 'auto', which then is connect)")
        self.used, self.per_bounce = resolve_estimator(
            self.estimator, cap.bounce_min, cap.bounce_max, extruded=self.extruded,
            temporal=self.temporal is not None, laser=self.spread is None)
        n_lanes = int(lanes) if lanes else default_lanes(self.backend)
        if batch_size is None:
            batch_size = max(1, min(self.samples, DEFAULT_LANES // n_spots))
            if self.rel_error is not None:  # batches small enough to stop early
                batch_size = max(1, min(batch_size, REL_ERROR_BATCH))
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise TransportError(f"batch_size: {batch_size} must be >= 1 paths per spot")
        records = []
        if self.used != "vicinity" and not self.extruded and self.temporal is None:
            # the connecting vertices of a batch, recorded for the connection launch
            records.append(("connection vertex buffer", record_buffer_bytes(
                self.batch_size * n_spots, cap.bounce_max,
                self.sd.features.get("has_dispersion", False))))
        host = []                     # host-only work (not on a GPU)
        if self.used == "deterministic" and self.extruded and \
                cap.bounce_min <= 3 <= cap.bounce_max:
            from .deterministic import extruded_host_bytes
            host.append(("extruded quadrature (host)", extruded_host_bytes(
                len(self.sd.spads), cap.n_bins, cap.delta_t_m, self.mode == "exhaustive")))
        check_render_memory(self.mode, n_rows, len(self.sd.spads), cap.n_bins, n_lanes,
                            deterministic=self.used == "deterministic",
                            kernel_float64=bool(reproducible), available=available_memory,
                            extra=list(extra_memory) + records + host)
        self.n_spots = n_spots
        if self.backend == "cuda":  # the GPU's share, against the GPU's free memory
            check_gpu_render_memory(self.mode, n_rows, len(self.sd.spads), cap.n_bins, n_lanes,
                                    kernel_float64=bool(reproducible), extra=records)
        if self.temporal is not None and self.estimator == "deterministic":
            raise TransportError(
                "estimator: 'deterministic' (bounce-3 quadrature) cannot sample the temporal "
                "profiles (emitter_profile / sensor_profile / scattering_delays); use "
                "estimator='connect'")
        det = self.used == "deterministic" and cap.bounce_min <= 3 <= cap.bounce_max
        self._kernel = None
        self._kernel_kw = dict(
            mode=self.mode, estimator="connect" if self.used == "deterministic" else self.used,
            skip_bounce=3 if det else 0,
            bounce_min=cap.bounce_min, bounce_max=cap.bounce_max, delta_t_m=cap.delta_t_m,
            t_start_m=cap.t_start_m, n_bins=cap.n_bins, first_and_last=cap.first_and_last,
            capture_radius_m=cap.capture_radius_m, specialise=specialise, tally=tally,
            lanes=lanes, extruded=self.extruded, occluder_lists=occluder_lists,
            wavelength_nm=wavelength_nm, accumulate64=bool(reproducible),
            temporal=self.temporal, cells=cells, compact=compact)
        if self.spread is not None:   # (absent for a laser: the laser kernels' keys as before)
            self._kernel_kw["spread"] = self.spread
        # What the kernel would report, known before it is built.
        self.n_rows, self.n_bins = n_rows, int(cap.n_bins)
        self.lanes = n_lanes
        self.features = dict(self.sd.features) if specialise else \
            general_features(self.sd.features)
        # Nothing left to the Monte Carlo paths: the window is bounce 3 alone, the quadrature
        # covers it, and no delta material (the only bounce-3 paths the quadrature leaves to
        # the tracer, see refnlos.transport.deterministic) is in the scene. The kernel's H
        # would be exactly zero: it is not launched (metadata["paths_traced"] = 0), and it is
        # not even built when the quadrature is in the cache.
        # (features: has_<material> is True for every material a segment uses)
        delta = self._has_delta = any(self.sd.features.get(t.flag)
                                      for t in _materials.types() if t.is_delta)
        self.trace = not (det and cap.bounce_min == cap.bounce_max == 3 and not tally
                          and not delta and not internal_force_trace)
        if cells is None:
            # Direction cells only where they pay for their build on this render's paths
            # (direction_cells.worth_building; none when no path is traced). The BVH finds
            # the same closest hits; the cells are faster per ray, their build ∝ pairs.
            from . import direction_cells as _cells

            cells = self.trace and self.sd.bvh is not None and _cells.worth_building(
                self.samples * n_spots, self.sd.p0, self.sd.e, self.sd.wall_id)
        self._kernel_kw["cells"] = bool(cells)
        if connection_probability is not None and not (
                isinstance(connection_probability, (int, float, np.floating, np.integer))
                and not isinstance(connection_probability, bool)
                and 0.0 < float(connection_probability) <= 1.0):
            raise TransportError(
                f"connection_probability: {connection_probability!r} must be a number in "
                "(0, 1] (the share of connecting vertices that connect, each weighted 1 / p)")
        if connection_probability is not None and self.used == "vicinity":
            raise TransportError("connection_probability: the vicinity estimator has no "
                                 "connections; use estimator='connect' or 'auto'")
        if self.trace:
            self.kernel  # built now: its errors come before any work
        # Connection thinning (refnlos.transport.thinning): auto connects a share p of the
        # connecting vertices where a pilot finds that cheaper for the same accuracy (scenes
        # with a delta material: their vicinity part can carry the variance).
        self.connection_probability, self.thinning_pilot = 1.0, None
        if connection_probability is not None:
            self.connection_probability = float(connection_probability)
        elif self.estimator == "auto" and self.trace and self._thinning_applies():
            from . import thinning
            from .setup_cache import scene_data_key

            key = (self.T.name, scene_data_key(self.sd), sorted(
                (k, repr(v)) for k, v in self._kernel_kw.items()
                if k not in ("lanes", "cells", "occluder_lists")))   # (same paths, same H)
            with self._kernel_scope():
                p, st = thinning.pilot_probability(self.kernel, len(self.sd.spads),
                                                   batch_seed, key)
            self.connection_probability, self.thinning_pilot = p, dict(st)
        if self.trace and self.connection_probability < 1.0:
            self.kernel.set_connection_probability(self.connection_probability)
        self.flux = None
        self.backhits = 0
        self.interruptible = bool(interruptible)
        self.abandoned = False
        self.n_batches = -(-self.samples // self.batch_size)
        self.H_det = None
        self.rel_estimate = float("inf")
        if det:
            from .deterministic import third_bounce_quadrature
            from .setup_cache import cached_quadrature

            params = (cap.delta_t_m, cap.t_start_m, cap.n_bins, cap.first_and_last,
                      cap.capture_radius_m, specialise) + (("extruded",) if self.extruded
                                                           else ())

            def build():
                kernel = self.kernel
                with self._kernel_scope():
                    return third_bounce_quadrature(kernel, extruded=self.extruded)

            self.H_det = cached_quadrature(
                self.T.name, self.mode, self.n_rows, len(self.sd.spads), self.n_bins,
                len(self.sd.laser_spots), self.features, params, self.sd, build)

    def _kernel_scope(self):
        """The block of a kernel build or launch of this render: a stable kernel IR
        (:func:`stable_kernel_ir`) on this render's threads (``threads_for``), both restored
        after it."""
        stack = contextlib.ExitStack()
        stack.enter_context(stable_kernel_ir())
        stack.enter_context(_backend.threads_for(self.threads))
        return stack

    def _thinning_applies(self) -> bool:
        """auto's pilot can lower the connection probability: connections in a second launch
        (not extruded, no temporal terms) and a delta material in the scene (otherwise the
        vicinity part is empty and p = 1 is best, :mod:`refnlos.transport.thinning`)."""
        sd = self.sd
        if not (self.used in ("connect", "deterministic") and not self.extruded
                and self.temporal is None and bool(self._kernel_kw.get("compact"))
                and self._has_delta):
            return False
        # a non-delta hidden segment (something to connect from; the mirrors of Flatland's
        # fig10 / fig11 alone have none)
        hidden = np.ones(len(sd.mat), bool)
        if sd.wall_id >= 0:
            hidden[sd.wall_id] = False
        kinds = set(np.unique(np.asarray(sd.kinds)[np.asarray(sd.mat)[hidden]]).tolist())
        return any(not _materials.by_kind(int(k)).is_delta for k in kinds)

    @property
    def kernel(self) -> Kernel:
        """The compiled :class:`~refnlos.transport.tracer.Kernel` of this render (built on
        first use)."""
        if self._kernel is None:
            # its set-up kernels too (shadow intervals, cells)
            with self._kernel_scope():
                self._kernel = Kernel(self.T, self.sd, **self._kernel_kw)
        return self._kernel

    def batches(self):
        """Yield (batch index, paths per spot in it, H sum of the batch, vertices); the H sum
        is None when the Monte Carlo part is known to be zero (``self.trace`` False)."""
        for i in range(self.n_batches):
            b = self.first_batch + i
            n = min(self.batch_size, self.samples - i * self.batch_size)
            s, q = batch_seed(self.seed, b)
            if not self.trace:
                yield b, n, None, 0
                continue
            try:
                if self.interruptible and \
                        threading.current_thread() is threading.main_thread():
                    H, nv = self._run_in_thread(n, s, q)
                else:
                    H, nv = self._launch(n, s, q)
            except RuntimeError as e:
                # Ctrl-C while Dr.Jit traces the loop body arrives wrapped in a RuntimeError
                # ("dr.while_loop(): encountered an exception"): hand it on as what it is.
                stop = _interrupted(e)
                if stop is not None:
                    raise stop.with_traceback(None) from None
                raise
            self.backhits += self.kernel.last_backhits
            if self.kernel.last_flux is not None:
                self.flux = self.kernel.last_flux if self.flux is None else (
                    self.flux + self.kernel.last_flux)
            yield b, n, H, nv

    def _launch(self, n, s, q):
        """``self.kernel.run(n, s, q)`` with a stable kernel IR (:func:`stable_kernel_ir`), so
        a warm render finds its kernel in Dr.Jit's cache instead of recompiling it."""
        kernel = self.kernel
        with self._kernel_scope():
            return kernel.run(n, s, q)

    def _run_in_thread(self, n, s, q):
        """One kernel launch in a worker thread while the main thread waits in short steps,
        so that a signal (Ctrl-C, SIGTERM) is handled at once instead of after the launch.
        On an interruption the launch is abandoned (its paths are not counted; the worker
        keeps the CPU until it ends: the command line exits without waiting for it, a Python
        program waits for it at exit, see :data:`ABANDONED`). Same kernel, same
        random streams: the result is that of ``self.kernel.run``."""
        global ABANDONED
        box = {}
        done = threading.Event()

        def work():
            global _RUNNING
            try:
                box["result"] = self._launch(n, s, q)
            except BaseException as e:  # handed to the main thread
                box["error"] = e
            finally:
                with _RUNNING_LOCK:
                    _RUNNING -= 1
                done.set()

        # Not a daemon: a Python program that goes on after the interruption waits for the
        # launch at exit (a daemon thread inside Dr.Jit would abort the interpreter's exit).
        # The wait uses an Event, not Thread.join: a KeyboardInterrupt inside join() can mark
        # a running thread as stopped (CPython's bpo-45274 handling), and the interpreter
        # would then exit under it.
        worker = threading.Thread(target=work, name=WORKER_NAME, daemon=False)
        with _RUNNING_LOCK:
            global _RUNNING
            _RUNNING += 1
        try:
            worker.start()
        except BaseException:
            if not worker.ident:  # never started
                with _RUNNING_LOCK:
                    _RUNNING -= 1
            raise
        try:
            while not done.wait(0.05):
                pass
        except BaseException:
            if not done.is_set():
                self.abandoned = True
                ABANDONED = True
            raise
        if "error" in box:
            raise box["error"]
        return box["result"]

    def capture(self, H_sum, paths, vertices, elapsed, interrupted=False,
                batches_done=0) -> Capture:
        sd, cap = self.sd, self.scene.capture
        if self.H_det is not None and not self.trace:
            H = _float32_copy(self.H_det)   # H_sum is zero: 0 / paths + H_det
        elif self.H_det is not None and self.H_det.size != H_sum.size:
            H = (H_sum / max(paths, 1) + self.H_det).astype(np.float32)
        elif self.H_det is not None:
            # (H_sum / paths + H_det) in float64, rounded once to float32, in blocks: the same
            # values as the whole-array expression without its two float64 temporaries.
            H = np.empty(H_sum.shape, np.float32)
            fs, fd, fo = H_sum.reshape(-1), self.H_det.reshape(-1), H.reshape(-1)
            step = 1 << 22
            for i in range(0, fo.size, step):
                fo[i:i + step] = fs[i:i + step] / max(paths, 1) + fd[i:i + step]
        else:
            # Divide in float64, round once to float32, without a float64 temporary.
            H = np.empty(H_sum.shape, np.float32)
            np.divide(H_sum, float(max(paths, 1)), out=H, casting="unsafe")
        if self.mode != "exhaustive":
            H = H[0]
        n_l = len(sd.laser_spots)
        shifted = self.offset != (0.0, 0.0)
        off = np.asarray(self.offset, np.float64)

        def back(pts):  # points of the traced (shifted) scene -> scene coordinates
            return np.asarray(pts, np.float64) + off if shifted else pts

        meta = dict(
            estimator=self.estimator, estimator_used=self.used,
            estimator_per_bounce=dict(self.per_bounce), seed=self.seed, samples=int(paths),
            bounce_min=cap.bounce_min, bounce_max=cap.bounce_max, backend=self.backend,
            batch_size=self.batch_size, elapsed_s=float(elapsed), scene_name=self.scene.name,
            paths_per_second=float(paths * n_l / elapsed) if elapsed > 0 else float("nan"),
            vertices=int(vertices), version=_version(), mode=self.mode,
            paths_traced=int(paths) if self.trace else 0,
            capture_radius_m=cap.capture_radius_m, interrupted=bool(interrupted),
            threads=self.threads, bvh=sd.bvh is not None, first_batch=self.first_batch,
            direction_cells=bool(self._kernel_kw.get("cells")),
            reproducible=self.reproducible, lanes=self.lanes,
            batches_done=int(batches_done), extruded=self.extruded,
            # specialisation: the material / effect branches compiled into the kernel, and
            # those left out because the scene does not use them (all in with specialise=False)
            kernel_features=sorted(k for k, v in self.features.items()
                                   if k.startswith("has_") and v),
            kernel_left_out=sorted(k for k, v in self.features.items()
                                   if k.startswith("has_") and not v),
            # share of the connecting vertices connected (weight 1 / p), thinning module
            connection_probability=float(self.connection_probability),
        )
        if self.thinning_pilot is not None:
            meta["connection_pilot"] = dict(self.thinning_pilot)
        if self.rel_error is not None:
            meta.update(rel_error_target=self.rel_error,
                        rel_error_estimate=float(self.rel_estimate),
                        rel_error_reached=bool(self.rel_estimate <= self.rel_error),
                        rel_error_statistic=REL_ERROR_STATISTIC)
        if self.temporal is not None:
            meta.update(self.temporal.metadata)   # reprs of the given profiles
        if self.flux is not None:
            # Diagnostic: flux arriving at vertex k (index k), per path and laser spot.
            meta["flux_per_bounce"] = (self.flux / max(paths * n_l, 1)).tolist()
            meta["inside_hits"] = int(self.backhits)
        if self.offset != (0.0, 0.0):
            meta["traced_offset_m"] = list(self.offset)
        if self.spread is not None:
            # the imaging of this capture drops |x0 − x_l| (Capture.laser_delta = 0)
            meta.update(light_spread=self.spread[0], light_spread_rad=self.spread[1],
                        light_width_m=self.spread[2])
        return Capture(
            H=H, mode=self.mode, spad_points=back(sd.spads),
            spad_normals=sd.spad_normals,
            laser_points=back(sd.laser_spots),
            laser_normals=np.tile(sd.wall_n, (n_l, 1)),
            laser_origin=back(sd.laser_origin),
            sensor_origin=back(sd.sensor_origin),
            delta_t_m=cap.delta_t_m, t_start_m=cap.t_start_m,
            first_and_last=cap.first_and_last, samples=int(paths), metadata=meta)


def trace_batch(run: "_Run", b: int, n: int):
    """Batch ``b`` of ``run`` (``n`` paths per spot) traced alone: the same kernel launch, with
    the same random stream ``batch_seed(run.seed, b)``, as :meth:`_Run.batches` makes for it.
    Returns (H, vertices, inside hits, flux): the kernel's un-normalised H of the batch (None
    when the Monte Carlo part is zero, ``run.trace`` False). The seam of
    :mod:`refnlos.transport.distributed`."""
    if not run.trace:
        return None, 0, 0, None
    s, q = batch_seed(run.seed, int(b))
    H, nv = run._launch(int(n), s, q)
    k = run.kernel
    return H, nv, int(k.last_backhits), k.last_flux


def distributed_engine() -> SimpleNamespace:
    """What :mod:`refnlos.transport.distributed` runs a render with (handed in, so that module
    imports nothing of this one): the ``_Run`` class, :func:`trace_batch`, the memory check,
    the callback namespace and the ``rel_error`` statistic. Picklable (by reference)."""
    return SimpleNamespace(Run=_Run, trace_batch=trace_batch,
                           check_render_memory=check_render_memory, info=_info,
                           rel_error_estimate=rel_error_estimate,
                           REL_ERROR_MIN_BATCHES=REL_ERROR_MIN_BATCHES)


def render_distributed(scene: Scene, client, **kwargs) -> Capture:
    """:func:`render` with its batches as tasks of the Dask ``client``, summed here in batch
    order in float64: bitwise the H of one machine where that is reproducible (``threads=1``
    or ``reproducible=True``). Keywords: those of :func:`render` plus ``checkpoint`` (a
    ``.npz`` path: finished batches kept, resumed on any cluster size), ``checkpoint_s`` and
    ``batches_per_task``; see :func:`refnlos.transport.distributed.run_distributed` and
    ``docs/distributed.md``."""
    from .distributed import run_distributed

    return run_distributed(distributed_engine(), scene, client, **kwargs)


def render_progressive(scene: Scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
                       estimator: Optional[str] = None, mode: Optional[str] = None,
                       backend: Optional[str] = None, batch_size: Optional[int] = None,
                       threads: Optional[int] = None, progress: bool = False,
                       callback: Optional[Callable] = None, first_batch: int = 0,
                       extruded: bool = False, reproducible: bool = False,
                       emitter_profile=None, sensor_profile=None, scattering_delays=None,
                       rel_error: Optional[float] = None,
                       **internal) -> Iterator[Capture]:
    """Render batch by batch, yielding the running estimate after each batch.

    Each yielded :class:`~refnlos.capture.Capture` is normalised by the paths traced so far
    (``.samples``). Parameters are those of :func:`render`.
    """
    run = _Run(scene, samples, seed, estimator, mode, backend, batch_size, threads,
               first_batch=first_batch, extruded=extruded, reproducible=reproducible,
               emitter_profile=emitter_profile, sensor_profile=sensor_profile,
               scattering_delays=scattering_delays, rel_error=rel_error, **internal)
    for acc in _accumulate(run, progress, callback):
        yield run.capture(acc.H_sum, acc.paths, acc.vertices, acc.elapsed,
                          batches_done=acc.done)


def _accumulate(run, progress, callback):
    """Run the batches of ``run``, yielding the running sums after each one (one namespace,
    updated in place: H_sum, paths, vertices, done, elapsed). Shared by :func:`render` and
    :func:`render_progressive`; a KeyboardInterrupt propagates to the caller."""
    acc = SimpleNamespace(
        H_sum=np.zeros((run.n_rows, len(run.sd.spads), run.n_bins)) if run.trace else None,
        paths=0, vertices=0, done=0, elapsed=0.0)
    t0 = time.perf_counter()
    bar = _bar(progress, run)
    sums = []
    det_steady = None if run.H_det is None or run.rel_error is None else run.H_det.sum(-1)
    try:
        for b, n, H, nv in run.batches():
            if H is not None:   # None: a batch of the Monte Carlo part that is zero
                acc.H_sum += H
            if run.rel_error is not None:
                sums.append((n, np.zeros((run.n_rows, len(run.sd.spads))) if H is None
                             else H.sum(-1, dtype=np.float64) / n))
            del H
            acc.paths += n
            acc.vertices += nv
            acc.done += 1
            if bar is not None:
                bar.update(1)
            acc.elapsed = time.perf_counter() - t0
            if callback is not None:
                callback(_info(run, b, acc.paths, acc.vertices, acc.elapsed))
            if run.rel_error is not None and acc.done >= REL_ERROR_MIN_BATCHES:
                run.rel_estimate = rel_error_estimate(sums, acc.paths, det_steady)
                if run.rel_estimate <= run.rel_error:
                    yield acc
                    return
            yield acc
    finally:
        if bar is not None:
            bar.close()


class _TextBar:
    """A one-line progress bar on stderr for terminals and logs: ``desc: n/total batches
    [elapsed, ETA]``, redrawn at most every :data:`MIN_REDRAW_S` and at the end. tqdm's
    package import alone took ~48 ms of a fresh ``refnlos run`` (its ``__init__`` reads its
    version through importlib.metadata); notebooks keep tqdm's widget."""

    MIN_REDRAW_S = 0.1

    def __init__(self, total: int, desc: str, stream=None):
        self.total, self.desc, self.n = int(total), desc, 0
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self.shown = -1.0
        self._draw()

    def _draw(self) -> None:
        el = time.perf_counter() - self.t0
        eta = (f", {el / self.n * (self.total - self.n):.1f} s left"
               if 0 < self.n < self.total else "")
        try:
            self.stream.write(f"\r{self.desc}: {self.n}/{self.total} batches "
                              f"[{el:.1f} s{eta}]")
            self.stream.flush()
        except (OSError, ValueError):     # a closed or broken stream: no bar, no error
            pass
        self.shown = el

    def update(self, k: int = 1) -> None:
        self.n += int(k)
        if self.n >= self.total or time.perf_counter() - self.t0 - self.shown >= \
                self.MIN_REDRAW_S:
            self._draw()

    def close(self) -> None:
        try:
            self.stream.write("\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass


def _bar(progress, run):
    if not progress:
        return None
    desc = f"render {run.scene.name} ({run.estimator}, {run.mode})"
    if "ipykernel" in sys.modules:     # a notebook: tqdm's widget bar
        from tqdm.auto import tqdm
        return tqdm(total=run.n_batches, unit="batch", desc=desc)
    return _TextBar(run.n_batches, desc)


def _info(run, b, paths, vertices, elapsed):
    return SimpleNamespace(batch=b, n_batches=run.n_batches, samples=paths, vertices=vertices,
                           elapsed_s=elapsed, total_samples=run.samples)


def render(scene: Scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
           estimator: Optional[str] = None, mode: Optional[str] = None,
           backend: Optional[str] = None, batch_size: Optional[int] = None,
           threads: Optional[int] = None, progress: bool = False,
           callback: Optional[Callable] = None, first_batch: int = 0, extruded: bool = False,
           reproducible: bool = False, emitter_profile=None, sensor_profile=None,
           scattering_delays=None, rel_error: Optional[float] = None, client=None,
           **internal) -> Capture:
    """Simulate the transient NLOS capture H of ``scene``.

    Parameters
    ----------
    scene : Scene
        An NLOS scene (with a relay wall). Capture settings come from ``scene.capture``; the
        keyword arguments below override them.
    samples : int, optional
        Light paths per laser spot (default ``scene.capture.samples``).
    seed : int, optional
        Random seed (default ``scene.capture.seed``).
    estimator : {"auto", "connect", "vicinity", "deterministic"}, optional
        ``auto`` (the default of scenes that name no estimator): per bounce order the cheapest
        one, the bounce-3 quadrature of ``deterministic`` and ``connect`` for the other orders
        (``connect`` alone where the quadrature does not apply: temporal profiles, bounce 3
        not recorded; with ``extruded`` the quadrature adds the line-source delays);
        ``metadata["estimator_used"]`` and ``metadata["estimator_per_bounce"]`` record the
        choice (:func:`resolve_estimator`).
        On a scene with a delta material (mirror, glass) ``auto`` also connects only a share
        p of the connecting vertices, each weighted 1 / p (unbiased), where a pilot of fixed
        seeds finds that cheaper for the same steady accuracy (the vicinity-rule part of H
        then carries the variance; :mod:`refnlos.transport.thinning`);
        ``metadata["connection_probability"]`` records p (1: every vertex connects).
        ``connect``: unbiased deterministic connection of every hidden vertex to every SPAD;
        ``vicinity``: Flatland's capture disc of radius ``capture_radius_m`` (biased by O(r));
        ``deterministic``: bounce 3 by quadrature over the hidden segments
        (:mod:`refnlos.transport.deterministic`; extruded too) plus ``connect`` for
        bounces >= 4.
    mode : {"single", "confocal", "exhaustive"}, optional
    backend : {"llvm", "cuda"}, optional
    batch_size : int, optional
        Paths per laser spot in one kernel launch (default: about 2^20 lanes per launch).
    threads : int, optional
        CPU worker threads of the LLVM backend.
    progress : bool
        Show a progress bar over the batches (a line on stderr; tqdm's widget in a
        notebook).
    callback : callable, optional
        Called after every batch with a namespace (batch, n_batches, samples, vertices,
        elapsed_s, total_samples). Raising ``KeyboardInterrupt`` in it stops the render like
        Ctrl-C.
    first_batch : int
        Index of the first batch to trace (default 0). Batch b always uses the random stream
        ``batch_seed(seed, b)``, so a render of ``samples`` paths from ``first_batch = k``
        traces exactly batches k, k+1, ... of an uninterrupted run with the same
        ``batch_size`` (what :mod:`refnlos.checkpointing` uses to resume).
        ``metadata["first_batch"]`` and ``metadata["batches_done"]`` record them.
    extruded : bool
        Transient of the z-invariant 3D scene lit by a line source (REFERENCE §7): every path
        segment of in-plane length r gets the 3D OPL r · sec φ, φ ~ (2/π) cos² φ independently
        per segment, i.e. τ ~ p_r(τ) = 4r³ / (π τ³ √(τ² − r²)) (mean 4r/π;
        :mod:`refnlos.transport.extrusion`). A specular chain (mirror / dielectric vertices
        between two non-delta vertices) shares one φ over its unfolded length (in-plane OPL,
        n·d inside media); each connection segment y → x_s draws its own φ. The device legs
        |x0 − x1| and |x_s − x_s0| keep their in-plane length (the 3D source is a strip at the
        laser spot, the sensor focuses on x_s at z = 0). Weights are unchanged, so the steady
        state equals the flatland one. Exact for Lambertian surfaces and mirrors; for
        dielectrics and rough materials it is the flatland BSDF with a 3D delay (an
        approximation of the true 3D scene). With ``deterministic`` (and ``auto``) bounce 3
        is the quadrature with each of its two legs' delay laws added exactly
        (:func:`refnlos.transport.deterministic.extruded_delays`; no variance, ~0.1 % L2 on
        3 mm bins); the other orders are traced.
    reproducible : bool
        Accumulate H in float64 inside each kernel launch (default: float32 atomic adds). The
        float32 result is then bitwise identical between runs with the same seed, batch_size
        and backend, whatever the thread count (measured: 0 differing bins, vs. ~25 % of the
        non-zero bins with float32 atomics and 2 threads), at up to ~2x the kernel time on
        cheap scenes. See ``docs/reproducibility.md`` for exactly what changes the result.
    emitter_profile : TimeProfile, optional
        The laser's time profile L_e(Δt0) (:mod:`refnlos.transport.temporal`:
        ``DeltaProfile(delay_m=0)``, ``GaussianProfile(fwhm_m, mean_m=0)``,
        ``ExponentialDelay(lifetime_m)``, ``GateResponse(t_open_m, t_close_m)``,
        ``TabulatedProfile(times_m, weights)``; OPL metres). One delay per light path is
        sampled at emission and added to its time. Default: a delta pulse at t = 0.
    sensor_profile : TimeProfile, optional
        The sensor's temporal importance W_e as an impulse response (jitter, IRF, a box
        ``GateResponse``): one delay per deposit (connect: per connection, vicinity: per
        deposit). Default: an ideal sensor.
    scattering_delays : mapping, optional
        ``{material: TimeProfile}``: a delay is sampled at every scattering event on a segment
        whose material equals (dataclass equality) the key, e.g.
        ``{Diffuse(0.8): ExponentialDelay(lifetime_m=0.05)}`` for a fluorescent-like surface.
        The relay wall's material counts too (its vertices x1, x_s and, in connect mode, the
        x_s of every connection) when it is equal to a key. A key that is no material of the
        scene is an error.

        The profiles are normalised delay densities, so they only move energy in time: with
        emitter and sensor profiles, H = H_δ ⊗ L_e ⊗ W_e (H_δ: the delta-pulse result), and a
        path with j delayed scattering events is convolved j times. They are sampled inside
        the path integral (not convolved afterwards): each draws from a separate random
        stream, so the spatial paths equal those of the render without profiles (same seed).
        Energy moved past the time window is lost as for any late path. Their code is compiled
        only when given; ``metadata`` records their ``repr`` (``emitter_profile``,
        ``sensor_profile``, ``scattering_delays``). Not available with
        ``estimator="deterministic"``.

    rel_error : float, optional
        Accuracy target in (0, 1): stop once the estimated relative standard error of H reaches
        it (``samples`` is then the most paths traced per spot). The statistic: the rms over
        SPADs (and laser rows) with a non-zero steady sum of the relative standard error of the
        steady per-SPAD sum S[s] = sum_t H[s, t], the standard error estimated from the spread
        of the independent batches (:func:`rel_error_estimate`; the quadrature part of
        ``deterministic`` / ``auto`` has none and counts in the denominator only). The first
        estimate comes after ``REL_ERROR_MIN_BATCHES`` batches of ``REL_ERROR_BATCH`` paths per
        spot (unless ``batch_size`` is given). ``metadata`` records ``rel_error_target``,
        ``rel_error_estimate``, ``rel_error_reached`` and ``rel_error_statistic``.

    wavelength_nm : float, optional (keyword)
        Dielectrics with Sellmeier coefficients (REFERENCE §3) are dispersive: each path gets a
        wavelength λ uniform in [380, 780] nm (a white source) and n(λ) = √(n²(λ)) (Tantalum's
        function returns n²). ``wavelength_nm`` fixes λ. The OPL inside uses this (phase)
        index n(λ)·d, not the group index.
    bvh, cells : optional (keyword; comparisons and tests)
        ``bvh``: None (automatic: brute force up to 24 segments, else a median-split BVH),
        False, ``"median"`` or ``"sah"``. ``cells=False``: the path loop's rays traverse the
        BVH instead of the direction cells (:mod:`refnlos.transport.direction_cells`); both
        give the same closest hits. ``cells=None`` (default): the cells are built where they
        pay for their build on this render's paths
        (:func:`refnlos.transport.direction_cells.worth_building`: paths of all spots ≥
        1.5 × origin–target pairs; never when no path is traced); ``metadata
        ["direction_cells"]`` says which.
    compact : bool (keyword; comparisons and tests)
        ``False``: the connect estimator connects inside the path loop instead of recording
        the connecting vertices for a second launch (:class:`refnlos.transport.tracer.
        ConnectionRecords`); the same deposits, summed in another order.

    client : distributed.Client, optional
        Trace the batches as tasks of this Dask client and sum them in batch order on this
        machine (:func:`refnlos.transport.distributed.render_distributed`; its ``checkpoint``
        and ``batches_per_task`` keywords pass through): bitwise the H of one machine where
        that is reproducible (``threads=1`` or ``reproducible=True``), see
        ``docs/distributed.md``.

    Returns
    -------
    Capture
        H[s, t] (single, confocal) or H[l, s, t] (exhaustive), normalised per traced path. On
        Ctrl-C the partial, correctly normalised result of the finished batches is returned with
        ``metadata["interrupted"] = True``.

    Notes
    -----
    Memory is checked before anything is allocated (:func:`check_render_memory`, against
    ``MemAvailable``). Reproducibility: see ``docs/reproducibility.md``.
    """
    if client is not None:
        return render_distributed(
            scene, client, samples=samples, seed=seed, estimator=estimator, mode=mode,
            backend=backend, batch_size=batch_size, threads=threads, progress=progress,
            callback=callback, first_batch=first_batch, extruded=extruded,
            reproducible=reproducible, emitter_profile=emitter_profile,
            sensor_profile=sensor_profile, scattering_delays=scattering_delays,
            rel_error=rel_error, **internal)
    run = _Run(scene, samples, seed, estimator, mode, backend, batch_size, threads,
               first_batch=first_batch, extruded=extruded, reproducible=reproducible,
               emitter_profile=emitter_profile, sensor_profile=sensor_profile,
               scattering_delays=scattering_delays, rel_error=rel_error, **internal)
    acc = SimpleNamespace(
        H_sum=np.zeros((run.n_rows, len(run.sd.spads), run.n_bins)) if run.trace else None,
        paths=0, vertices=0, done=0, elapsed=0.0)
    interrupted = False
    signum = None
    t0 = time.perf_counter()
    try:
        for acc in _accumulate(run, progress, callback):
            pass
    except KeyboardInterrupt as e:
        interrupted = True
        signum = getattr(e, "signum", None)
    cap = run.capture(acc.H_sum, acc.paths, acc.vertices, time.perf_counter() - t0,
                      interrupted, batches_done=acc.done)
    if interrupted:
        import signal as _signal

        cap.metadata["partial"] = True
        cap.metadata["interrupted_by"] = _signal.Signals(signum or _signal.SIGINT).name
    return cap

"""One studio session (one browser tab): a worker thread that renders the tab's scene batch by
batch through the public API and hands each batch's H and reconstruction to the page.

The worker owns the running :func:`refnlos.api.render_progressive` generator. An edit that
changes what is rendered (geometry, devices, capture settings) closes it and starts a new one
before the next batch; an edit of the reconstruction settings only (camera, filter, λ, σ, grid,
extent, gate time) re-images the running H at once and the render goes on. Sessions share the
engine: one batch (or one reconstruction) runs at a time (``ENGINE_LOCK``), so several tabs
interleave batch by batch. Frames are "latest wins": a slow page skips frames, never queues them.

Threads and fairness: a session owns no thread. Every session of a server is served by one
bounded :class:`EnginePool` (:data:`POOL_WORKERS` threads whatever the number of tabs): a
session with work is *ready*; a worker takes the ready session that has used the least engine
time (a tab waiting for the first frame of an edit, or a fresh tab, gets a head start of
:data:`URGENT_CREDIT_S`), runs one step of it (one batch and its frame, one re-imaging, one
fluence refinement) and puts it back. A tab therefore waits at most one step of each other tab
for its first frame, and the per-tab limits of :mod:`refnlos.studio.protocol` bound a step. A
closed tab leaves the pool at once; its render is closed by the worker that holds it (or at
once when none does).

Imaging a frame is cancellable (issue #34): an image estimated to take longer than
:data:`STRIP_ABOVE_S` is computed in horizontal strips of about :data:`STRIP_S` each (the same
voxels, one :func:`refnlos.api.reconstruct` call per strip, the engine lock taken per strip), and
a new edit, Stop or a closed tab ends it between two strips; the page is told that an image is
being computed (``status`` ``imaging`` with its progress) when it is expected to take more than
:data:`BUSY_ABOVE_S`. The steady-state camera (it sums every gate: ~130 s for one 910 × 512
image of 64 SPADs × 3333 bins on 2 cores) is imaged on a coarser grid that takes about
:data:`STEADY_FRAME_S`, and the frame says so (``notice``). Batches last at most
:data:`MAX_BATCH_S` (an edit or Stop waits for at most one batch); when imaging a frame takes
longer than a batch, batches are imaged only as often as imaging takes (at least half the time
traces paths). The paths/s a frame reports is the tracing rate (paths over the time spent in
batches), not paths over wall time (which counted the imaging in between: 797 paths/s after a
steady-state render).

Memory: before a render starts its plan (:func:`refnlos.studio.budget.render_plan`) is
reserved in the server's shared :class:`~refnlos.studio.budget.MemoryBudget`; a render that
does not fit is refused with a one-line error before anything is allocated. The reservation
shrinks to what the tab keeps when the render ends, and is dropped when the tab closes.
"""
from __future__ import annotations

import contextlib
import json
import math
import sys
import threading
import time
import traceback
import warnings
from typing import Callable, Optional

import numpy as np

from .. import api
from ..scene.model import ReconstructionSettings, Scene
from . import budget as _budget
from .budget import FLUENCE_RESOLUTION, H_DISPLAY_COLUMNS  # noqa: F401 (re-exported)

__all__ = ["Session", "EnginePool", "ENGINE_LOCK", "encode_frame", "decode_frame", "render_key",
           "H_DISPLAY_COLUMNS", "TARGET_BATCH_S", "POOL_WORKERS", "default_pool",
           "default_budget"]


def stable_kernel_ir() -> None:
    """Turn off Dr.Jit's packet gathers in the studio process for the kernels outside a render
    (the fluence pictures), so that a geometry edit reuses their compiled kernels.

    History: whether Dr.Jit fuses a run of gathers into one packet load depended on the
    alignment of NumPy-made inputs: the Bunny's tracer kernel had 1088–1146 operations
    (distinct hashes) in successive renders of the same scene, so edits recompiled it in 2–15
    of ~95 launches. The render kernels now upload every input aligned and trace with their own
    setting (:data:`refnlos.transport.render.PACKET_GATHERS`, whatever this switch says), and
    keep one hash per kernel across edits (``tests/studio/test_session_kernels.py``). The flag
    is process-wide; the CLI and the API keep Dr.Jit's default.
    """
    from ..runtime.backend import drjit

    dr = drjit()
    if dr.flag(dr.JitFlag.PacketOps):
        dr.set_flag(dr.JitFlag.PacketOps, False)

class _TicketLock:
    """A first-come-first-served lock: tabs waiting for the engine take turns (a plain Lock
    lets the thread that just released it take it again at once)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._next = 0
        self._serving = 0

    def __enter__(self):
        with self._cond:
            ticket = self._next
            self._next += 1
            while ticket != self._serving:
                self._cond.wait()

    def __exit__(self, *exc):
        with self._cond:
            self._serving += 1
            self._cond.notify_all()


#: One engine call at a time over all sessions (Dr.Jit kernels use every core anyway), in
#: turn: several tabs interleave batch by batch.
ENGINE_LOCK = _TicketLock()

#: Worker threads of an :class:`EnginePool` (all tabs together): one in the engine, one
#: imaging / encoding a frame or taking the next step meanwhile.
POOL_WORKERS = 2
#: Head start (s of engine time) of a session waiting for the first frame of an edit.
URGENT_CREDIT_S = 2.0


class EnginePool:
    """A bounded pool of worker threads that runs the steps of every ready session, the one
    that has used the least engine time first (see the module's docstring).

    Parameters
    ----------
    workers : number of threads (started on first use; they live as long as the pool).
    """

    def __init__(self, workers: int = POOL_WORKERS, name: str = "studio-engine"):
        self.workers = max(1, int(workers))
        self.name = name
        self._cond = threading.Condition()
        self._ready: dict = {}        # session -> None (insertion-ordered set)
        self._running: set = set()
        self._threads: list = []
        self._shutdown = False
        self.steps = 0

    def _start_threads(self) -> None:
        while len(self._threads) < self.workers:
            t = threading.Thread(target=self._worker, daemon=True,
                                 name=f"{self.name}-{len(self._threads)}")
            self._threads.append(t)
            t.start()

    @property
    def threads(self) -> int:
        return sum(t.is_alive() for t in self._threads)

    def _floor(self) -> float:
        """The least engine time of the sessions ready or running (a session that becomes
        ready again starts there, so that idle time is not banked)."""
        vs = [x._vtime for x in list(self._ready) + list(self._running)]
        return min(vs) if vs else 0.0

    def wake(self, session: "Session") -> None:
        """``session`` has work: make it ready (or run it again after its current step)."""
        with self._cond:
            if self._shutdown or session._closed:
                return
            if session in self._running:
                session._rewake = True
                return
            if session not in self._ready:
                session._vtime = max(session._vtime, self._floor())
                self._ready[session] = None
                self._start_threads()
                self._cond.notify()

    def leave(self, session: "Session") -> bool:
        """Take a closed ``session`` out of the pool; True when no worker holds it (the
        caller then closes its render), False when a worker will when its step ends."""
        with self._cond:
            self._ready.pop(session, None)
            return session not in self._running

    def shutdown(self) -> None:
        with self._cond:
            self._shutdown = True
            self._ready.clear()
            self._cond.notify_all()

    def _pick(self) -> "Session":
        return min(self._ready, key=lambda x: (
            x._vtime - (URGENT_CREDIT_S if x._urgent() else 0.0), x._order))

    def _worker(self) -> None:
        while True:
            with self._cond:
                while not self._ready and not self._shutdown:
                    self._cond.wait()
                if self._shutdown:
                    return
                s = self._pick()
                del self._ready[s]
                self._running.add(s)
                s._rewake = False
            t0 = time.perf_counter()
            waited0 = s._waited
            more = False
            try:
                more = s._step()
            except BaseException as e:  # noqa: BLE001 - a worker never dies with a session
                try:
                    s._error(e)
                except Exception:  # noqa: BLE001
                    pass
            # the step's time less its wait for the engine lock (another tab's turn)
            dt = time.perf_counter() - t0 - (s._waited - waited0)
            with self._cond:
                self.steps += 1
                self._running.discard(s)
                s._vtime += dt
                finish = s._closed
                if not finish and (more or s._rewake) and not self._shutdown:
                    self._ready[s] = None
                    self._cond.notify()
                s._rewake = False
            if finish:
                s._finish()


_DEFAULTS: dict = {}
_DEFAULTS_LOCK = threading.Lock()


def default_pool() -> EnginePool:
    """The pool of sessions created without one (tests, scripts)."""
    with _DEFAULTS_LOCK:
        if "pool" not in _DEFAULTS:
            _DEFAULTS["pool"] = EnginePool()
        return _DEFAULTS["pool"]


def default_budget() -> "_budget.MemoryBudget":
    """The memory budget of sessions created without one."""
    with _DEFAULTS_LOCK:
        if "budget" not in _DEFAULTS:
            _DEFAULTS["budget"] = _budget.MemoryBudget()
        return _DEFAULTS["budget"]
#: Wanted duration of one batch (s): the batch size follows the session's measured paths/s.
TARGET_BATCH_S = 0.035
#: A render whose batches take less than this fraction of the wanted time relaunches with
#: larger batches (the first render of a session, or a much cheaper scene than the last).
RELAUNCH_BELOW = 0.3
#: How long a connect render runs without the shadow intervals before it builds them (s): an
#: edit within this time never waits for the ~0.8 s build (Bunny).
QUICK_PHASE_S = 1.5
#: Wanted duration of a quick-phase batch (s): short, so that an edit preempts it soon.
QUICK_BATCH_S = 0.03
#: Imaging + sending a frame slower than this (s; large grids): batches grow to as long, so
#: that at least half the time traces paths. Below it, batches stay at TARGET_BATCH_S (the
#: update rate matters more).
FRAME_S_LARGE = 0.25
#: Longest batch (s): an edit, Stop or a closed tab waits at most one batch.
MAX_BATCH_S = 0.15
#: An image expected to take longer than this (s) is computed in strips, cancellable between
#: them.
STRIP_ABOVE_S = 0.15
#: Wanted duration of one strip (s).
STRIP_S = 0.1
#: Most blocks of one image (each call filters H again), and the fewest voxels of a block.
MAX_BLOCKS = 64
MAX_BLOCKS_VOXELS_MIN = 64
#: An image expected to take longer than this (s) is announced to the page (busy indicator).
BUSY_ABOVE_S = 0.3
#: The steady-state camera is imaged on a grid coarse enough for about this long (s) per image
#: (the frame's ``notice`` names both grids).
STEADY_FRAME_S = 1.0
#: Imaging cost model: seconds per (voxel x H row) for the confocal / time-gated cameras and
#: per (voxel x H row x time bin) for the steady-state camera, per capture mode, before the
#: session has measured its own (measured: Line, 2 cores: 1.7e-9 s per voxel-row at
#: 910 x 512; steady-state 1.3e-9 s per voxel-row-bin at 56 x 32 in one call, 2.9e-9 in the
#: blocks of a 74 x 42 image; exhaustive rows cost more, 0.4 s per 256 x 144 image of
#: 16 x 16 rows). Images of at least COST_MIN_UNITS units update
#: the session's own figure (smaller ones are dominated by fixed costs).
COST_PRIOR = {("gated", "single"): 2e-9, ("gated", "confocal"): 2e-9,
              ("gated", "exhaustive"): 4e-8, ("steady", "single"): 2.5e-9,
              ("steady", "confocal"): 2.5e-9, ("steady", "exhaustive"): 4e-8}
COST_MIN_UNITS = 1e7
#: First batch size (paths per laser spot) of a session, before any rate is known.
FIRST_BATCH = 2000
#: Fluence picture: paths per refinement; refined this many times per render (its pixels:
#: budget.FLUENCE_RESOLUTION, which plans their memory).
FLUENCE_SAMPLES = 100_000
FLUENCE_ROUNDS = 4
#: Memory is given back to the system (:func:`refnlos.studio.budget.return_memory`) when a
#: render that had reserved more than this ends or is closed.
_RETURN_MEMORY_ABOVE = 64 << 20

_MAGIC = b"RNS1"

# An image computed in blocks: the blocks behind the relay wall would each warn (a different
# extent every time, so every one printed on the server's stderr); the page marks that region
# itself (hatched) and the frame's notice says when the whole grid lies behind the wall.
warnings.filterwarnings("ignore", message=r"extent: the grid .* lies entirely behind the relay "
                        r"wall", module=r"refnlos\.api")


def render_key(scene: Scene) -> Scene:
    """What decides the rendered H: the scene without its reconstruction settings."""
    return scene.replace(reconstruction=ReconstructionSettings(), name="", description="")


def encode_frame(header: dict, arrays: dict) -> bytes:
    """One binary websocket frame: ``RNS1``, uint32 header length, the JSON header (padded to
    4 bytes; ``header["arrays"]`` lists name, shape and byte offset of each array), then the
    float32 arrays."""
    parts, meta, off = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a, dtype=np.float32)
        meta.append({"name": name, "shape": list(a.shape), "offset": off})
        parts.append(a.tobytes())
        off += a.nbytes
    h = dict(header, arrays=meta)
    hb = json.dumps(h, allow_nan=False).encode("utf-8")
    hb += b" " * (-len(hb) % 4)
    return _MAGIC + len(hb).to_bytes(4, "little") + hb + b"".join(parts)


def decode_frame(data: bytes):
    """(header, {name: float32 array}) of a frame written by :func:`encode_frame`."""
    if data[:4] != _MAGIC:
        raise ValueError("not a studio frame")
    n = int.from_bytes(data[4:8], "little")
    header = json.loads(data[8:8 + n].decode("utf-8"))
    body = memoryview(data)[8 + n:]
    out = {}
    for m in header["arrays"]:
        count = int(np.prod(m["shape"])) if m["shape"] else 1
        out[m["name"]] = np.frombuffer(body, np.float32, count, m["offset"]).reshape(m["shape"])
    return header, out


def _finite_or_none(x):
    return float(x) if x is not None and math.isfinite(x) else None


def _fmt_s(t: float) -> str:
    return f"{t:.2g} s" if t < 10 else f"{t:.0f} s"


def _behind_wall_notice(setup, extent) -> Optional[str]:
    """A notice when the whole grid lies behind the relay wall (the engine's own warning is
    not shown by the studio: see the warnings filter above)."""
    if not setup:
        return None
    x0, x1, y0, y1 = (float(v) for v in extent)
    (px_, py_), (nx_, ny_) = setup["wall"][0], setup["normal"]
    if all((cx - px_) * nx_ + (cy - py_) * ny_ < -1e-9
           for cx, cy in ((x0, y0), (x0, y1), (x1, y0), (x1, y1))):
        return ("extent: the whole grid lies behind the relay wall: it shows only the mirror "
                "image of the hidden scene; move the extent in front of the wall")
    return None


class _Cancelled(Exception):
    """An image being computed was ended by an edit, Stop or a closed tab."""


def h_display(H: np.ndarray, columns: int = H_DISPLAY_COLUMNS):
    """(H summed over groups of k bins, k): at most ``columns`` time columns for display."""
    H = np.asarray(H, dtype=np.float32)
    if H.ndim == 3:  # exhaustive: show the first laser row
        H = H[0]
    n = H.shape[-1]
    k = max(1, -(-n // columns))
    pad = (-n) % k
    if pad:
        H = np.concatenate([H, np.zeros(H.shape[:-1] + (pad,), np.float32)], axis=-1)
    return H.reshape(H.shape[0], -1, k).sum(axis=-1), k


class _Render:
    """The render of one scene: the running estimate of H after every batch.

    It runs as one or two :func:`refnlos.api.render_progressive` runs (the second starts at the
    first's next batch index, so its random streams are new; the running estimate is the
    path-weighted mean of the two, both normalised per path, as
    :func:`refnlos.imaging.progressive` combines independent batches):

    - ``connect`` or ``auto`` estimator: a *quick* run first, without the shadow intervals
      (``occluder_lists=False``: the same exact visibility through the BVH). Building the lists
      costs ~0.8 s per geometry for the Bunny (780 segments × 64 SPADs × 780 segments) and
      would delay the first image of every edit; the quick run's batches are slower, but a
      first image comes at once. After ``QUICK_PHASE_S`` without a new edit, the rest of the
      paths run with the lists (full speed).
    - otherwise, or when the quick phase is over: batches of about ``target_s``; a run whose
      batches are far shorter (``RELAUNCH_BELOW``) relaunches once with larger ones.

    ``phase`` names the run of the last batch (``"quick"`` or ``"main"``) so that the session
    keeps one paths/s figure per kernel.
    """

    def __init__(self, scene: Scene, bs_quick: int, bs_main: int,
                 available_memory: Optional[int] = None):
        self.scene = scene
        self._mem = {} if available_memory is None else {"available_memory": available_memory}
        self.total = int(scene.capture.samples)
        self.n_max = max(1, (1 << 20) // max(1, scene.spads.n_spads))
        self.bs_main = self._clamp(bs_main)
        self.quick = scene.capture.estimator in ("connect", "auto")   # auto: connect + quadrature
        self.bs = self._clamp(bs_quick) if self.quick else self.bs_main
        self.phase = "quick" if self.quick else "main"
        self.base = None          # (H·paths float64, paths, elapsed_s) of the first run
        self.relaunched = False
        self.batch_s = None
        self.batch_paths = self.bs
        self.trace_s = 0.0        # time spent in batches (the tracing rate's denominator)
        self.t_start = time.perf_counter()
        stable_kernel_ir()
        # cells=False: the direction cells cost ~0.4 s to build for the Bunny at every
        # geometry edit; the BVH finds the same closest hits (render's docstring).
        # The quick run connects every vertex (connection_probability=1: auto's thinning
        # pilot, ~80 ms for the glass scene of the benchmarks, would delay the first image);
        # the main run lets auto choose (refnlos.transport.thinning).
        self.gen = api.render_progressive(
            scene, batch_size=self.bs, cells=False, **self._mem,
            **({"occluder_lists": False, "connection_probability": 1.0} if self.quick else {}))

    def _clamp(self, bs) -> int:
        return int(min(max(int(bs), 200), self.n_max, self.total))

    def close(self) -> None:
        self.gen.close()

    def next(self, target_s: float = TARGET_BATCH_S):
        """The running capture after one more batch (StopIteration when done); ``target_s`` is
        the wanted batch time of the main run."""
        t0 = time.perf_counter()
        cap = next(self.gen)
        # the batch alone (the run's elapsed_s also counts the time spent imaging between
        # batches, while the generator waits)
        self.batch_s = time.perf_counter() - t0
        self.trace_s += self.batch_s
        done = int(cap.metadata.get("batches_done", 1))
        self.batch_paths = self.bs        # the batch size that took batch_s
        self.batch_phase = self.phase
        out = self._combined(cap)
        remaining = self.total - out.samples
        if self.relaunched or remaining <= 0:
            return out
        if self.quick and time.perf_counter() - self.t_start > QUICK_PHASE_S:
            self._relaunch(out, cap, done, self.bs_main, "main", remaining)
        elif (not self.quick and done >= 2 and 0 < self.batch_s < RELAUNCH_BELOW * target_s
                and remaining > 4 * self.bs):
            self._relaunch(out, cap, done, self.bs * target_s / self.batch_s, "main",
                           remaining)
        return out

    def _relaunch(self, out, cap, done, bs, phase, remaining):
        self.gen.close()
        self.base = (out.H.astype(np.float64) * out.samples, out.samples,
                     float(out.metadata.get("elapsed_s") or 0.0))
        first = int(cap.metadata.get("first_batch", 0)) + done
        self.relaunched = True
        self.bs = int(min(self._clamp(bs), remaining))
        self.phase = phase
        self.gen = api.render_progressive(self.scene, samples=remaining, batch_size=self.bs,
                                          first_batch=first, cells=False, **self._mem)

    def rate(self, cap) -> Optional[float]:
        """Paths per second of the tracing (all laser spots): the running estimate's paths
        over the time spent in batches (imaging between batches not counted)."""
        if not self.trace_s > 0:
            return None
        return cap.samples * len(cap.laser_points) / self.trace_s

    def _combined(self, cap):
        if self.base is None:
            return cap
        H0, n0, el0 = self.base
        n = n0 + cap.samples
        H = ((H0 + cap.H.astype(np.float64) * cap.samples) / n).astype(np.float32)
        el = el0 + float(cap.metadata.get("elapsed_s") or 0.0)
        md = dict(cap.metadata, samples=int(n), elapsed_s=el)
        md["paths_per_second"] = n * len(cap.laser_points) / el if el > 0 else float("nan")
        return cap.replace(H=H, samples=int(n), metadata=md)


class Session:
    """A tab's render loop, run step by step by an :class:`EnginePool`.

    Parameters
    ----------
    sid : str, the session token (also names its downloads).
    emit_json : callable(dict), thread-safe: sends a text message to the page (never dropped).
    emit_frame : callable(bytes), thread-safe: sends a frame (latest wins).
    scene : the first scene.
    pool : the pool that runs the session (default :func:`default_pool`).
    budget : the memory budget shared with the other tabs (default :func:`default_budget`).
    """

    _count = 0

    def __init__(self, sid: str, emit_json: Callable[[dict], None],
                 emit_frame: Callable[[bytes], None], scene: Scene, *,
                 pool: Optional[EnginePool] = None,
                 budget: Optional["_budget.MemoryBudget"] = None):
        self.sid = sid
        self._emit_json = emit_json
        self._emit_frame = emit_frame
        self._cond = threading.Condition()
        self._pending: Optional[tuple] = (0, scene, time.perf_counter())
        self._closed = False
        self._stop = False
        self.fluence_on = False
        self.phase_on = False
        self.overlay_on = False      # frames carry the true hidden geometry
        self._view_dirty = False
        self.scene: Scene = scene
        self.capture = None
        self.recon = None
        self.seq = 0
        self._edit_latency: Optional[float] = None
        self._frame_s = 0.0          # time to image + encode one frame (s), last measured
        self._last_frame_end = 0.0   # perf_counter() when the last frame was sent
        self._unsent = False         # the running capture has batches not imaged yet
        self._cost: dict = {}        # measured imaging cost per unit (COST_PRIOR's keys)
        self._rate = None            # tracing rate of the last render (paths/s)
        self._frame_extras = None    # (key, set-up / axes / geometry of the frames)
        self.render_id = 0
        self.batches = 0
        self._rates: dict = {}      # measured paths/s per spot: "quick" and "main" kernels
        self._fluence = None
        self._fluence_rounds = 0
        self._kernel_plot = None     # (key, phasor kernel) of the filter plot
        self._gen = None             # the running _Render
        self._t_edit = None          # arrival of the edit whose first frame is due
        self._t_edit_fluence = None
        self._finished = threading.Event()
        self._finish_lock = threading.Lock()
        self._vtime = 0.0            # engine time used (s), for the pool's fair order
        self._waited = 0.0           # time spent waiting for ENGINE_LOCK (s)
        self._rewake = False
        Session._count += 1
        self._order = Session._count
        self._pool = pool if pool is not None else default_pool()
        self._budget = budget if budget is not None else default_budget()
        self._pool.wake(self)

    # -- called from the event loop -----------------------------------------------------
    def submit_scene(self, seq: int, scene: Scene, received_at: Optional[float] = None) -> None:
        """A new scene (edit, open, upload): the worker picks it up before its next batch.
        ``received_at`` (``time.perf_counter()``) is when its message arrived (default: now);
        frames report ``edit_to_frame_s`` from then."""
        with self._cond:
            self._pending = (seq, scene, time.perf_counter() if received_at is None
                             else received_at)
        self._pool.wake(self)

    def set_view(self, fluence: bool, phase: bool, overlay: bool = False) -> None:
        with self._cond:
            self.fluence_on, self.phase_on = bool(fluence), bool(phase)
            self.overlay_on = bool(overlay)
            self._view_dirty = True
        self._pool.wake(self)

    def stop(self) -> None:
        """Stop the running render (the last frame stays)."""
        with self._cond:
            self._stop = True
        self._pool.wake(self)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the render and leave the pool (the tab closed): at once when no worker is in
        one of this session's steps, else when that step ends (waited for up to
        ``timeout`` s)."""
        with self._cond:
            self._closed = True
        if self._pool.leave(self):
            self._finish()
        self._finished.wait(timeout)

    @property
    def alive(self) -> bool:
        """Whether the session still has (or may run) a render: False once it is closed and
        its render is closed."""
        return not self._finished.is_set()

    def _finish(self) -> None:
        """Close the render, drop the memory reservation and what the tab kept (once)."""
        with self._finish_lock:
            if self._finished.is_set():
                return
            gen, self._gen = self._gen, None
            big = self._budget.held(self) > _RETURN_MEMORY_ABOVE
            try:
                if gen is not None:
                    gen.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
            self.capture = self.recon = self._fluence = None
            self._budget.release(self)
            if big:
                _budget.return_memory()
            self._finished.set()

    # -- the worker -----------------------------------------------------------------------
    @contextlib.contextmanager
    def _engine(self):
        """ENGINE_LOCK, the wait for it counted apart (it is not this tab's engine time)."""
        t0 = time.perf_counter()
        with ENGINE_LOCK:
            self._waited += time.perf_counter() - t0
            yield

    def _urgent(self) -> bool:
        """Waiting for the first frame of an edit (or of the tab)."""
        return self._pending is not None or self._t_edit is not None

    def _has_work(self) -> bool:
        return bool(not self._closed and (self._pending or self._stop or self._view_dirty
                                          or self._gen is not None or self._fluence_due()))

    def _step(self) -> bool:
        """One unit of work (see the module's docstring); True when more work is due."""
        try:
            self._step_inner()
        except Exception as e:  # noqa: BLE001 - the session reports, the pool goes on
            self._close_render()
            self._error(e)
        with self._cond:
            return self._has_work()

    def _close_render(self, retained: bool = False) -> None:
        """Close the running render; the reservation shrinks to what the tab keeps
        (``retained``) or is dropped."""
        gen, self._gen = self._gen, None
        big = self._budget.held(self) > _RETURN_MEMORY_ABOVE
        if gen is not None:
            gen.close()
        if retained and self.capture is not None:
            try:
                self._budget.reserve(self, _budget.retained_plan(
                    self.scene, _budget.frame_size(self.scene, self.phase_on, self.fluence_on)),
                    what="the tab's last capture")
            except _budget.StudioMemoryError:
                pass
        else:
            self._budget.release(self)
        if big:
            _budget.return_memory()

    def _step_inner(self) -> None:
        with self._cond:
            if self._closed:
                return
            pending, self._pending = self._pending, None
            stop, self._stop = self._stop, False
            view_dirty, self._view_dirty = self._view_dirty, False
        if stop:
            # the render (if any) ends; an image being computed was ended by the stop
            # request itself (between two strips); the page always gets an answer
            running = self._gen is not None
            if running:
                self._close_render(retained=True)
            self._t_edit = None
            self._emit_json({"type": "status", "state": "stopped", "seq": self.seq,
                             "render_was_running": running})
        if pending is not None:
            seq, scene, self._t_edit = pending
            self._edit_latency = None
            same = self.capture is not None and render_key(scene) == render_key(self.scene)
            if same:   # reconstruction settings only: re-image the running H
                try:
                    plan = (_budget.render_plan if self._gen is not None
                            else _budget.retained_plan)
                    self._budget.reserve(self, plan(scene, _budget.frame_size(
                        scene, self.phase_on, self.fluence_on)), what=f"scene {scene.name!r}",
                        fix="Use a coarser grid or close other tabs.")
                except _budget.StudioMemoryError as e:
                    self.seq = seq
                    self._t_edit = None
                    self._close_render()
                    self.capture = self.recon = None
                    self._error(e)
                    return
                self.scene, self.seq = scene, seq
                if self._send(self._t_edit, self._gen is None):
                    self._unsent = False
                self._t_edit = None
                return
            self.scene, self.seq = scene, seq
            self._close_render()
            self._gen = self._start(scene)
            if self._gen is None:
                self._t_edit_fluence = self._t_edit   # fluence-only scenes time their
                self._t_edit = None                   # first picture instead
                return
        elif view_dirty and self.recon is not None and self._gen is None:
            self._send(None, True)
        elif view_dirty:
            self._last_frame_end = 0.0    # the next batch is imaged
        gen = self._gen
        if gen is not None:
            try:
                with self._engine():
                    if self._closed:
                        return
                    # on large grids a batch should take about as long as imaging
                    # and sending its frame, so that half the time traces paths
                    cap = gen.next(self._batch_target())
            except StopIteration:
                if self._unsent:     # the last batches were not imaged yet
                    self._send(None, True)
                    self._unsent = False
                self._rate = self._gen.rate(self.capture) if (
                    self._gen is not None and self.capture is not None) else self._rate
                self._close_render(retained=True)
                self._emit_json({"type": "status", "state": "done", "seq": self.seq,
                                 "samples": int(self.capture.samples)
                                 if self.capture is not None else 0,
                                 "paths_per_s": _finite_or_none(self._rate)})
                return
            except Exception as e:  # noqa: BLE001 - shown in the page, render stops
                self._close_render()
                self.capture = self.recon = None
                self._error(e)
                return
            self.capture = cap
            self.batches += 1
            self._rate = gen.rate(cap)
            if gen.batch_s and gen.batch_s > 0 and self.batches > 1:
                # paths per spot per second, per kernel (the first batch of a run
                # also pays its set-up)
                self._rates[gen.batch_phase] = gen.batch_paths / gen.batch_s
            # a frame per batch, unless a frame takes FRAME_S_LARGE or more (large grids, the
            # steady-state camera): then as often as imaging takes (at least half the time
            # traces paths; batches stay short so that an edit or Stop is taken soon); the
            # first frame of an edit at once
            if (self._t_edit is not None or self._frame_s < FRAME_S_LARGE
                    or time.perf_counter() - self._last_frame_end >= self._frame_s):
                self._unsent = not self._send(self._t_edit, False)
                self._t_edit = None
            else:
                self._unsent = True
            if self._fluence_due():   # refined between batches, shown with the next
                self._refine_fluence()
        elif self._fluence_due():
            self._refine_fluence()
            if self.scene.is_nlos:
                self._send(None, True)
            else:
                self._send_fluence_only()

    def _start(self, scene: Scene):
        self.render_id += 1
        self.capture = None
        self.recon = None
        self.batches = 0
        self._fluence = None
        self._fluence_rounds = 0
        self._rate = None
        self._unsent = False
        # the plan of the whole render, reserved before anything is allocated
        try:
            self._budget.reserve(
                self, _budget.render_plan(scene, _budget.frame_size(
                    scene, self.phase_on, self.fluence_on)),
                what=f"scene {scene.name!r}",
                fix="Reduce capture.n_bins, spads.count, the grid or the scene's size (or its "
                    "Δt: the bounce-3 quadrature cuts the hidden curves into cells of Δt/8), "
                    "or close other tabs.")
        except Exception as e:  # noqa: BLE001 - StudioMemoryError, or a plan that fails
            self._fluence_rounds = 1 << 30   # nothing to refine either
            self._error(e)
            return None
        if not scene.is_nlos:   # no relay wall, no H: the fluence picture is the render
            return None
        # the batch size from the paths/s of the session's last render (a relaunch, with its
        # second set-up and possibly a second kernel compilation, only when far off)
        target = self._batch_target()
        rq, rm = self._rates.get("quick"), self._rates.get("main")
        bs_quick = FIRST_BATCH if rq is None else rq * QUICK_BATCH_S
        bs_main = (4 * FIRST_BATCH if rm is None else rm * target)
        try:
            return _Render(scene, bs_quick, bs_main, available_memory=self._engine_memory())
        except Exception as e:  # noqa: BLE001
            self._budget.release(self)
            self._error(e)
            return None

    def _engine_memory(self) -> Optional[int]:
        """``available_memory`` for the engine's own check: this tab's share of the budget
        (what the other tabs do not hold), or what the machine has free when that is less;
        scaled by the engine's rule (it plans at most 80 % of what it is told)."""
        from ..runtime.resources import DEFAULT_FRACTION, available_memory_bytes

        share = self._budget.left_for(self)
        real = available_memory_bytes()
        return int(max(0, min(share / DEFAULT_FRACTION, real if real is not None else share
                              / DEFAULT_FRACTION)))

    def _batch_target(self) -> float:
        """Wanted batch time (s): as long as a frame on large grids (half the time traces
        paths), else TARGET_BATCH_S. (Shorter batches, 12–20 ms so that a frame would come
        every 0.095 s, were tried: on the Line at 256×144 under load they gave 7.8–13 frames/s
        against 7.4–9.8 with 35 ms batches, but 2–4× fewer paths/s, 29–62k against 115–151k
        per spot: imaging, not the batch, sets the frame rate.) At most MAX_BATCH_S: an edit
        or Stop waits for one batch; frames slower than that skip batches instead."""
        t = self._frame_s if self._frame_s >= FRAME_S_LARGE else TARGET_BATCH_S
        return min(t, MAX_BATCH_S)

    def _fluence_due(self) -> bool:
        if not self.scene.is_nlos:
            return self._fluence_rounds < self._fluence_only_rounds()
        return (self.fluence_on and self.capture is not None
                and self._fluence_rounds < FLUENCE_ROUNDS)

    def _fluence_only_rounds(self) -> int:
        """Refinements of a scene without a relay wall: its capture.samples paths in all,
        at most 200 rounds."""
        return int(min(200, max(1, -(-self.scene.capture.samples // FLUENCE_SAMPLES))))

    def _send_fluence_only(self) -> None:
        if self._fluence is None:
            return
        n = self._fluence_rounds * FLUENCE_SAMPLES
        t_edit = getattr(self, "_t_edit_fluence", None)
        self._t_edit_fluence = None
        b = self.scene.bounds
        header = {
            "type": "frame", "seq": self.seq, "render": self.render_id,
            "batches": self._fluence_rounds, "samples": n,
            "total": self._fluence_only_rounds() * FLUENCE_SAMPLES, "paths_per_s": None,
            "elapsed_s": None, "eta_s": None,
            "final": self._fluence_rounds >= self._fluence_only_rounds(),
            "edit_to_frame_s": None if t_edit is None else time.perf_counter() - t_edit,
            "fluence_only": True, "fluence_rounds": self._fluence_rounds,
            "fluence_extent": [b.center[0] - b.half_size[0], b.center[0] + b.half_size[0],
                               b.center[1] - b.half_size[1], b.center[1] + b.half_size[1]],
        }
        self._emit_frame(encode_frame(header, {"fluence": self._fluence}))

    def _refine_fluence(self) -> None:
        try:
            with self._engine():
                img = api.render_fluence(self.scene, resolution=FLUENCE_RESOLUTION,
                                         samples=FLUENCE_SAMPLES,
                                         seed=self.scene.capture.seed + 7919 * self._fluence_rounds)
        except Exception as e:  # noqa: BLE001
            self._fluence_rounds = FLUENCE_ROUNDS
            self._error(e)
            return
        k = self._fluence_rounds
        self._fluence = img if self._fluence is None else (self._fluence * k + img) / (k + 1)
        self._fluence_rounds += 1

    # -- imaging ------------------------------------------------------------------------------
    def _cancel_due(self) -> bool:
        """An edit, Stop or the tab's close is waiting: an image being computed ends."""
        return self._closed or self._stop or self._pending is not None

    def _cost_key(self, camera: str, cap):
        return ("steady" if camera == "steady-state" else "gated",
                cap.mode if cap.mode in ("single", "confocal", "exhaustive") else "single")

    def _reconstruct(self):
        """(Reconstruction, notice, imaging seconds) of the running capture with the scene's
        settings; raises :class:`_Cancelled` when an edit, Stop or a close ends it."""
        cap = self.capture
        kw = api.reconstruction_kwargs(self.scene.reconstruction)
        nx, ny = (int(v) for v in kw["resolution"])
        steady = kw.get("camera") == "steady-state"
        rows = int(np.prod(cap.H.shape[:-1])) if cap.H.ndim > 1 else 1
        per_voxel = rows * (int(cap.n_bins) if steady else 1)
        key = self._cost_key(kw.get("camera"), cap)
        c = self._cost.get(key, COST_PRIOR.get(key, 2e-9))
        est = c * nx * ny * per_voxel
        notice = None
        budget_s = STEADY_FRAME_S          # read at call time (tests change it)
        if steady and est > budget_s:
            f = math.sqrt(budget_s / est)
            nx2 = max(8, int(nx * f))
            ny2 = max(8, int(round(nx2 * ny / nx)))
            if nx2 * ny2 < nx * ny:
                kw["resolution"] = (nx2, ny2)
                notice = (f"steady-state camera: imaged on {nx2}×{ny2} voxels instead of "
                          f"{nx}×{ny} to stay live (it sums all {cap.n_bins} gates: about "
                          f"{_fmt_s(est)} per image at {nx}×{ny} here); choose a coarser grid "
                          f"(imaged as asked up to about {_fmt_s(budget_s)}) or the confocal "
                          "camera")
                est = c * nx2 * ny2 * per_voxel
        t0, w0 = time.perf_counter(), self._waited
        mx, my = kw["resolution"]
        if est <= STRIP_ABOVE_S or my < 2:
            with self._engine():
                rec = api.reconstruct(cap, **kw)
        else:
            rec = self._reconstruct_in_strips(cap, kw, est)
        dt = time.perf_counter() - t0 - (self._waited - w0)
        units = mx * my * per_voxel
        if units >= COST_MIN_UNITS and dt > 0:
            old = self._cost.get(key)
            new = dt / units
            self._cost[key] = new if old is None else 0.5 * (old + new)
        return rec, notice, dt

    def _reconstruct_in_strips(self, cap, kw: dict, est: float):
        """The image of ``kw`` computed as horizontal strips of about STRIP_S each (the same
        voxel centres; image-space filters applied to the whole image), the engine lock taken
        per strip; an edit, Stop or a close ends it between strips (:class:`_Cancelled`).
        Announced to the page (``status`` ``imaging``) when it is expected to take more than
        BUSY_ABOVE_S."""
        from ..imaging import Reconstruction
        from ..imaging import filters as _filters
        from ..imaging.reconstruction import voxel_grid

        nx, ny = (int(v) for v in kw["resolution"])
        x0, x1, y0, y1 = (float(v) for v in kw["extent"])
        filt = kw.get("filter", "phasor")
        post = filt in ("laplacian", "log")       # filters of the image, after the sum
        part_kw = dict(kw, filter="none") if post else dict(kw)
        # blocks of whole voxel tiles (the kernels pad the grid to tiles of TILE x TILE
        # voxels: a strip of 4 rows would cost as much as one of 8): rows of the full width
        # while a tile row fits in STRIP_S, else tile rows cut into column blocks; at most
        # MAX_BLOCKS calls (each filters H again)
        try:
            from ..imaging.backprojection import TILE as tile
        except ImportError:
            tile = 8
        per_voxel = est / (nx * ny)
        target = max(MAX_BLOCKS_VOXELS_MIN, STRIP_S / per_voxel if per_voxel > 0 else nx * ny,
                     nx * ny / MAX_BLOCKS)
        if target >= nx * tile:
            hb, wb = tile * max(1, int(target // (nx * tile))), nx
        else:
            hb, wb = tile, min(nx, tile * max(1, int(target // (tile * tile))))
        rcuts = list(range(0, ny, hb)) + [ny]
        ccuts = list(range(0, nx, wb)) + [nx]
        busy = est > BUSY_ABOVE_S
        t_start = last = time.perf_counter()
        info = {"type": "status", "state": "imaging", "seq": self.seq,
                "camera": kw.get("camera"), "grid": [nx, ny], "expected_s": float(est)}
        if busy:
            self._emit_json(dict(info, progress=0.0))
        n_blocks = (len(rcuts) - 1) * (len(ccuts) - 1)
        k = 0
        grid_rows = []
        dxm, dym = (x1 - x0) / nx, (y1 - y0) / ny
        for j0, j1 in zip(rcuts[:-1], rcuts[1:]):
            row = []
            for i0, i1 in zip(ccuts[:-1], ccuts[1:]):
                if self._cancel_due():
                    raise _Cancelled()
                part_kw["resolution"] = (i1 - i0, j1 - j0)
                part_kw["extent"] = (x0 + dxm * i0, x0 + dxm * i1 if i1 < nx else x1,
                                     y0 + dym * j0, y0 + dym * j1 if j1 < ny else y1)
                with self._engine():
                    if self._cancel_due():
                        raise _Cancelled()
                    row.append(api.reconstruct(cap, **part_kw))
                k += 1
                now = time.perf_counter()
                if busy and now - last > 0.15 and k < n_blocks:
                    last = now
                    done = k / n_blocks
                    self._emit_json(dict(info, progress=done,
                                         eta_s=(now - t_start) * (1 - done) / done))
            grid_rows.append(row)
        parts = [p for row in grid_rows for p in row]

        def mosaic(get):
            return np.concatenate([np.concatenate([get(p) for p in row], axis=1)
                                   for row in grid_rows], axis=0)

        x_m, y_m = voxel_grid((nx, ny), (x0, x1, y0, y1))
        first = parts[0]
        params = dict(first.params, resolution=(nx, ny), extent=(x0, x1, y0, y1),
                      blocks=len(parts))
        image = mosaic(lambda p: p.image)
        if post:
            image = _filters.filter_image(image, filt, kw.get("log_size_px", 45),
                                          kw.get("log_sigma_px", 1.5)).astype(np.float32)
            params["filter"] = filt
            if filt == "log":
                params.update(log_size_px=int(kw.get("log_size_px", 45)),
                              log_sigma_px=float(kw.get("log_sigma_px", 1.5)))
            return Reconstruction(image, x_m, y_m, first.camera, filt, params=params)
        phase = (mosaic(lambda p: p.phase)
                 if all(p.phase is not None for p in parts) else None)
        z = (mosaic(lambda p: p.complex_image)
             if all(p.complex_image is not None for p in parts) else None)
        return Reconstruction(image, x_m, y_m, first.camera, first.filter, phase=phase,
                              complex_image=z, params=params)

    def _extras(self, cap) -> dict:
        """What the page draws over the frames of this render (cached per render): the
        relay wall, SPADs and laser spot(s) (:func:`refnlos.plot.setup.setup_of`, as the
        command line's figures), the SPAD axis of H (:func:`refnlos.plot.capture.spad_axis`)
        and the true hidden geometry (segments, for the overlay)."""
        key = self.render_id
        if self._frame_extras is not None and self._frame_extras[0] == key:
            return self._frame_extras[1]
        out: dict = {"setup": None, "spad_axis": None, "geometry": None}
        try:
            from ..plot.setup import hidden_segments, setup_of

            st = setup_of(cap, self.scene)
            out["setup"] = {
                "wall": [list(map(float, st.wall_p0)), list(map(float, st.wall_p1))],
                "normal": list(map(float, st.normal)),
                "spads": np.asarray(st.spads, float).round(7).tolist(),
                "laser_spots": np.asarray(st.laser_spots, float).round(7).tolist(),
                "mode": st.mode}
            out["geometry"] = np.asarray(hidden_segments(self.scene), np.float32).reshape(-1, 4)
        except Exception:  # noqa: BLE001 - the pictures go without the overlay
            traceback.print_exc(file=sys.stderr)
        try:
            from ..plot.capture import spad_axis

            pos, label = spad_axis(cap)
            out["spad_axis"] = {"pos": np.asarray(pos, float).round(7).tolist(),
                                "label": label}
        except Exception:  # noqa: BLE001
            traceback.print_exc(file=sys.stderr)
        self._frame_extras = (key, out)
        return out

    @staticmethod
    def _labels(rec, cap) -> dict:
        """Colour-bar labels (quantity and unit) and the title of a reconstruction, as the
        command line's figures name them (:mod:`refnlos.plot.capture`)."""
        try:
            from ..io.images import as_image_data
            from ..plot import capture as _pc

            d = as_image_data(rec)
            h_unit = (cap.metadata or {}).get("H_unit") or None
            return {"image": _pc._quantity(d, "image", None, h_unit),
                    "real": _pc._quantity(d, "real", None, h_unit),
                    "phase": _pc._quantity(d, "phase", None, h_unit),
                    "title": _pc._title(d),
                    "H": f"H ({h_unit or _pc.H_UNIT})"}
        except Exception:  # noqa: BLE001 - plain labels
            return {"image": "I", "real": "Re I", "phase": "phase of I (rad)",
                    "title": f"{rec.camera} / {rec.filter}", "H": "H"}

    def _send(self, t_edit: Optional[float], final: bool) -> bool:
        """Image the running capture and send the frame; False when nothing was sent (no
        capture, an error, or the image was cancelled by an edit, Stop or a close)."""
        if self.capture is None:
            return False
        t0, w0 = time.perf_counter(), self._waited
        try:
            rec, notice, recon_s = self._reconstruct()
        except _Cancelled:
            self._emit_json({"type": "status", "state": "imaging-cancelled", "seq": self.seq})
            return False
        except Exception as e:  # noqa: BLE001 - e.g. a grid over the memory limit
            self._error(e)
            return False
        self.recon = rec
        cap = self.capture
        md = cap.metadata
        total = int(self.scene.capture.samples)
        if self._gen is not None:
            self._rate = self._gen.rate(cap)
        rate = self._rate
        el = float(md.get("elapsed_s") or 0.0)
        per_spot = cap.samples / el if el > 0 else None
        eta = (total - cap.samples) / per_spot if per_spot else None
        Hd, k = h_display(cap.H)
        arrays = {"image": rec.image, "H": Hd}
        if self.phase_on and rec.phase is not None:
            arrays["phase"] = rec.phase
        if self.fluence_on and self._fluence is not None:
            arrays["fluence"] = self._fluence
        extras = self._extras(cap)
        behind = _behind_wall_notice(extras.get("setup"), rec.extent)
        if behind:
            notice = f"{notice} · {behind}" if notice else behind
        if self.overlay_on and extras.get("geometry") is not None:
            arrays["geometry"] = extras["geometry"]
        if rec.filter == "phasor":   # the virtual illumination kernel, for its plot
            from ..imaging.filters import phasor_kernel

            r = self.scene.reconstruction
            key = (cap.delta_t_m, r.wavelength_m, r.sigma_m)
            if self._kernel_plot is None or self._kernel_plot[0] != key:
                self._kernel_plot = (key, phasor_kernel(*key))
            k_t = self._kernel_plot[1]
            kernel_half_m = (len(k_t) - 1) / 2 * cap.delta_t_m
            if len(k_t) > 2048:   # display only: every j-th sample
                k_t = k_t[::-(-len(k_t) // 2048)]
            arrays["kernel_re"] = k_t.real
            arrays["kernel_im"] = k_t.imag
        else:
            kernel_half_m = None
        b = self.scene.bounds
        gen = self._gen
        header = {
            "kernel_half_m": kernel_half_m,
            "type": "frame", "seq": self.seq, "render": self.render_id, "batches": self.batches,
            "samples": int(cap.samples), "total": total,
            "paths_per_s": _finite_or_none(rate), "elapsed_s": el,
            "eta_s": _finite_or_none(eta), "final": bool(final),
            "edit_to_frame_s": None if t_edit is None else time.perf_counter() - t_edit,
            "extent": [float(v) for v in rec.extent], "camera": rec.camera,
            "filter": rec.filter, "peak": list(rec.peak()),
            "gate_time_m": _finite_or_none(rec.params.get("gate_time_m", 0.0)),
            "resolution": [int(rec.image.shape[1]), int(rec.image.shape[0])],
            "requested_resolution": [int(v) for v in self.scene.reconstruction.resolution],
            "notice": notice, "recon_s": float(recon_s),
            "batch_s": _finite_or_none(gen.batch_s) if gen is not None and gen.batch_s
            else None,
            "labels": self._labels(rec, cap),
            "setup": extras.get("setup"), "spad_axis": extras.get("spad_axis"),
            "n_bins": int(cap.n_bins),
            "H_bins_per_column": k, "delta_t_m": cap.delta_t_m, "t_start_m": cap.t_start_m,
            "H_laser_rows": int(cap.H.shape[0]) if cap.H.ndim == 3 else None,
            "H_max": float(np.max(cap.H)) if cap.H.size else 0.0,
            "H_min": float(np.min(cap.H)) if cap.H.size else 0.0,
            "fluence_extent": [b.center[0] - b.half_size[0], b.center[0] + b.half_size[0],
                               b.center[1] - b.half_size[1], b.center[1] + b.half_size[1]],
            "fluence_rounds": self._fluence_rounds,
        }
        if t_edit is not None:
            self._edit_latency = header["edit_to_frame_s"]
        # every frame of one edit carries the latency of its first frame (a slow page may skip
        # that one: frames are latest-wins)
        header["edit_to_frame_s"] = self._edit_latency
        self._emit_frame(encode_frame(header, arrays))
        self._last_frame_end = time.perf_counter()
        self._frame_s = self._last_frame_end - t0 - (self._waited - w0)
        return True

    def _error(self, e: BaseException) -> None:
        # the API's user errors (SceneError, TransportError, ...) are ValueErrors with a
        # one-line message naming the field; anything else is a bug: its traceback goes to
        # the server's stderr too
        if isinstance(e, ArithmeticError):
            # e.g. the engine's ZeroDivisionError on an extreme time bin (issue #35): a bug of
            # the engine's range checks, shown as what to change
            traceback.print_exception(e, file=sys.stderr)
            c = self.scene.capture
            msg = (f"capture: the engine cannot compute with these settings "
                   f"({type(e).__name__}); check capture.delta_t_m = {c.delta_t_m!r}, "
                   f"capture.capture_radius_m = {c.capture_radius_m!r} and capture.n_bins = "
                   f"{c.n_bins}")
        else:
            if not isinstance(e, (ValueError, MemoryError)):
                traceback.print_exception(e, file=sys.stderr)
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        self._emit_json({"type": "error", "seq": self.seq, "message": msg[:2000]})

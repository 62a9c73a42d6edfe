"""One studio session (one browser tab): a worker thread that renders the tab's scene batch by
batch through the public API and hands each batch's H and reconstruction to the page.

The worker owns the running :func:`refnlos.api.render_progressive` generator. An edit that
changes what is rendered (geometry, devices, capture settings) closes it and starts a new one
before the next batch; an edit of the reconstruction settings only (camera, filter, λ, σ, grid,
extent, gate time) re-images the running H at once and the render goes on. Sessions share the
engine: one batch (or one reconstruction) runs at a time (``ENGINE_LOCK``), so several tabs
interleave batch by batch. Frames are "latest wins": a slow page skips frames, never queues them.
"""
from __future__ import annotations

import json
import math
import sys
import threading
import time
import traceback
from typing import Callable, Optional

import numpy as np

from .. import api
from ..scene.model import ReconstructionSettings, Scene

__all__ = ["Session", "ENGINE_LOCK", "encode_frame", "decode_frame", "render_key",
           "H_DISPLAY_COLUMNS", "TARGET_BATCH_S"]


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
#: The time axis of H is summed into at most this many columns for display (the downloads keep
#: every bin).
H_DISPLAY_COLUMNS = 640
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
#: First batch size (paths per laser spot) of a session, before any rate is known.
FIRST_BATCH = 2000
#: Fluence picture: pixels and paths per refinement; refined this many times per render.
FLUENCE_RESOLUTION = (320, 180)
FLUENCE_SAMPLES = 100_000
FLUENCE_ROUNDS = 4

_MAGIC = b"RNS1"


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

    def __init__(self, scene: Scene, bs_quick: int, bs_main: int):
        self.scene = scene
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
        self.t_start = time.perf_counter()
        stable_kernel_ir()
        # cells=False: the direction cells cost ~0.4 s to build for the Bunny at every
        # geometry edit; the BVH finds the same closest hits (render's docstring).
        # The quick run connects every vertex (connection_probability=1: auto's thinning
        # pilot, ~80 ms for the glass scene of the benchmarks, would delay the first image);
        # the main run lets auto choose (refnlos.transport.thinning).
        self.gen = api.render_progressive(
            scene, batch_size=self.bs, cells=False,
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
                                          first_batch=first, cells=False)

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
    """A tab's render loop.

    Parameters
    ----------
    sid : str, the session token (also names its downloads).
    emit_json : callable(dict), thread-safe: sends a text message to the page (never dropped).
    emit_frame : callable(bytes), thread-safe: sends a frame (latest wins).
    scene : the first scene.
    """

    def __init__(self, sid: str, emit_json: Callable[[dict], None],
                 emit_frame: Callable[[bytes], None], scene: Scene):
        self.sid = sid
        self._emit_json = emit_json
        self._emit_frame = emit_frame
        self._cond = threading.Condition()
        self._pending: Optional[tuple] = (0, scene, time.perf_counter())
        self._closed = False
        self._stop = False
        self.fluence_on = False
        self.phase_on = False
        self._view_dirty = False
        self.scene: Scene = scene
        self.capture = None
        self.recon = None
        self.seq = 0
        self._edit_latency: Optional[float] = None
        self._frame_s = 0.0          # time to image + encode one frame (s), last measured
        self.render_id = 0
        self.batches = 0
        self._rates: dict = {}      # measured paths/s per spot: "quick" and "main" kernels
        self._fluence = None
        self._fluence_rounds = 0
        self._kernel_plot = None     # (key, phasor kernel) of the filter plot
        self._thread = threading.Thread(target=self._loop, name=f"studio-{sid[:6]}",
                                        daemon=True)
        self._thread.start()

    # -- called from the event loop -----------------------------------------------------
    def submit_scene(self, seq: int, scene: Scene, received_at: Optional[float] = None) -> None:
        """A new scene (edit, open, upload): the worker picks it up before its next batch.
        ``received_at`` (``time.perf_counter()``) is when its message arrived (default: now);
        frames report ``edit_to_frame_s`` from then."""
        with self._cond:
            self._pending = (seq, scene, time.perf_counter() if received_at is None
                             else received_at)
            self._cond.notify()

    def set_view(self, fluence: bool, phase: bool) -> None:
        with self._cond:
            self.fluence_on, self.phase_on = bool(fluence), bool(phase)
            self._view_dirty = True
            self._cond.notify()

    def stop(self) -> None:
        """Stop the running render (the last frame stays)."""
        with self._cond:
            self._stop = True
            self._cond.notify()

    def close(self, timeout: float = 10.0) -> None:
        """Stop the render and end the worker (the tab closed)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # -- the worker -----------------------------------------------------------------------
    def _loop(self) -> None:
        gen = None
        t_edit = None
        try:
            while True:
                with self._cond:
                    while not (self._closed or self._pending or self._stop or self._view_dirty
                               or gen is not None or self._fluence_due()):
                        self._cond.wait()
                    if self._closed:
                        break
                    pending, self._pending = self._pending, None
                    stop, self._stop = self._stop, False
                    view_dirty, self._view_dirty = self._view_dirty, False
                if stop and gen is not None:
                    gen.close()
                    gen = None
                    self._emit_json({"type": "status", "state": "stopped", "seq": self.seq})
                if pending is not None:
                    seq, scene, t_edit = pending
                    self._edit_latency = None
                    same = self.capture is not None and render_key(scene) == render_key(self.scene)
                    self.scene, self.seq = scene, seq
                    if same:   # reconstruction settings only: re-image the running H
                        self._send(t_edit, gen is None)
                        t_edit = None
                        continue
                    if gen is not None:
                        gen.close()
                    gen = self._start(scene)
                    if gen is None:
                        self._t_edit_fluence = t_edit   # fluence-only scenes time their
                        continue                        # first picture instead
                elif view_dirty and self.recon is not None and gen is None:
                    self._send(None, True)
                if gen is not None:
                    try:
                        with ENGINE_LOCK:
                            # on large grids a batch should take about as long as imaging
                            # and sending its frame, so that half the time traces paths
                            cap = gen.next(self._batch_target())
                    except StopIteration:
                        gen = None
                        self._emit_json({"type": "status", "state": "done", "seq": self.seq,
                                         "samples": int(self.capture.samples)
                                         if self.capture is not None else 0})
                        continue
                    except Exception as e:  # noqa: BLE001 - shown in the page, render stops
                        gen = None
                        self._error(e)
                        continue
                    self.capture = cap
                    self.batches += 1
                    if gen.batch_s and gen.batch_s > 0 and self.batches > 1:
                        # paths per spot per second, per kernel (the first batch of a run
                        # also pays its set-up)
                        self._rates[gen.batch_phase] = gen.batch_paths / gen.batch_s
                    self._send(t_edit, False)
                    t_edit = None
                    if self._fluence_due():   # refined between batches, shown with the next
                        self._refine_fluence()
                elif self._fluence_due():
                    self._refine_fluence()
                    if self.scene.is_nlos:
                        self._send(None, True)
                    else:
                        self._send_fluence_only()
        except Exception as e:  # noqa: BLE001 - the worker must report, not die silently
            self._error(e)
        finally:
            if gen is not None:
                gen.close()

    def _start(self, scene: Scene):
        self.render_id += 1
        self.capture = None
        self.recon = None
        self.batches = 0
        self._fluence = None
        self._fluence_rounds = 0
        if not scene.is_nlos:   # no relay wall, no H: the fluence picture is the render
            return None
        # the batch size from the paths/s of the session's last render (a relaunch, with its
        # second set-up and possibly a second kernel compilation, only when far off)
        target = self._batch_target()
        rq, rm = self._rates.get("quick"), self._rates.get("main")
        bs_quick = FIRST_BATCH if rq is None else rq * QUICK_BATCH_S
        bs_main = (4 * FIRST_BATCH if rm is None else rm * target)
        try:
            return _Render(scene, bs_quick, bs_main)
        except Exception as e:  # noqa: BLE001
            self._error(e)
            return None

    def _batch_target(self) -> float:
        """Wanted batch time (s): as long as a frame on large grids (half the time traces
        paths), else TARGET_BATCH_S. (Shorter batches, 12–20 ms so that a frame would come
        every 0.095 s, were tried: on the Line at 256×144 under load they gave 7.8–13 frames/s
        against 7.4–9.8 with 35 ms batches, but 2–4× fewer paths/s, 29–62k against 115–151k
        per spot: imaging, not the batch, sets the frame rate.)"""
        return self._frame_s if self._frame_s >= FRAME_S_LARGE else TARGET_BATCH_S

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
            with ENGINE_LOCK:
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

    def _reconstruct(self):
        kw = api.reconstruction_kwargs(self.scene.reconstruction)
        with ENGINE_LOCK:
            return api.reconstruct(self.capture, **kw)

    def _send(self, t_edit: Optional[float], final: bool) -> None:
        if self.capture is None:
            return
        t0 = time.perf_counter()
        try:
            rec = self._reconstruct()
        except Exception as e:  # noqa: BLE001 - e.g. a grid over the memory limit
            self._error(e)
            return
        self.recon = rec
        cap = self.capture
        md = cap.metadata
        total = int(self.scene.capture.samples)
        rate = md.get("paths_per_second")
        el = float(md.get("elapsed_s") or 0.0)
        per_spot = cap.samples / el if el > 0 else None
        eta = (total - cap.samples) / per_spot if per_spot else None
        Hd, k = h_display(cap.H)
        arrays = {"image": rec.image, "H": Hd}
        if self.phase_on and rec.phase is not None:
            arrays["phase"] = rec.phase
        if self.fluence_on and self._fluence is not None:
            arrays["fluence"] = self._fluence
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
        header = {
            "kernel_half_m": kernel_half_m,
            "type": "frame", "seq": self.seq, "render": self.render_id, "batches": self.batches,
            "samples": int(cap.samples), "total": total,
            "paths_per_s": _finite_or_none(rate), "elapsed_s": el,
            "eta_s": _finite_or_none(eta), "final": bool(final),
            "edit_to_frame_s": None if t_edit is None else time.perf_counter() - t_edit,
            "extent": [float(v) for v in rec.extent], "camera": rec.camera,
            "filter": rec.filter, "peak": list(rec.peak()),
            "H_bins_per_column": k, "delta_t_m": cap.delta_t_m, "t_start_m": cap.t_start_m,
            "H_laser_rows": int(cap.H.shape[0]) if cap.H.ndim == 3 else None,
            "H_max": float(np.max(cap.H)) if cap.H.size else 0.0,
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
        self._frame_s = time.perf_counter() - t0

    def _error(self, e: BaseException) -> None:
        # the API's user errors (SceneError, TransportError, ...) are ValueErrors with a
        # one-line message naming the field; anything else is a bug: its traceback goes to
        # the server's stderr too
        if not isinstance(e, (ValueError, MemoryError)):
            traceback.print_exception(e, file=sys.stderr)
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        self._emit_json({"type": "error", "seq": self.seq, "message": msg})

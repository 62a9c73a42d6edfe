"""Long renders that lose nothing: periodic checkpoints, Ctrl-C / SIGTERM / SIGHUP, ``--resume``.

:func:`render_to_file` drives :func:`refnlos.transport.render_progressive` and writes the running
estimate (a complete, correctly normalised capture with its sample count) to the output file every
``checkpoint_s`` seconds and at the end. Writes are atomic (temporary file + rename), so a render
killed with SIGKILL leaves the last checkpoint readable. ``resume=True`` reads that file and traces
only the missing batches, with the same per-batch seeds as an uninterrupted run, and merges the two
estimates weighted by their path counts.

Hardening (issue 14):

* the output is locked for the whole render (:func:`refnlos.io._atomic.output_lock`): a second
  process writing the same file is refused at once instead of both failing;
* SIGINT, SIGTERM and SIGHUP stop the render at once (the kernel launches run in a worker
  thread, :meth:`refnlos.transport.render._Run._run_in_thread`; the running launch is
  abandoned, a Python program waits for it at exit, the command line does not) and keep the
  correctly normalised result of the finished batches, marked ``"interrupted": true`` and ``"partial": true`` (with
  ``"interrupted_by"``); every checkpoint is marked partial too, so a file left by SIGKILL never
  looks complete;
* a checkpoint write that fails (disk full, ...) warns (:class:`CheckpointWarning`) and the
  render goes on;
* the checkpoint stores ``render_hash``, a SHA-256 of everything that determines the render
  (the scene model without its sample count, the effective mode and estimator, the seed, the
  temporal profiles, extrusion, reproducible accumulation, a fixed wavelength), and
  ``--resume`` refuses a file whose hash differs, naming what differs when it can.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import signal
import threading
import time
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from .capture import Capture


class ResumeError(ValueError):
    """The file to resume does not belong to this render (other scene, seed or batch size)."""


class CheckpointWarning(RuntimeWarning):
    """A checkpoint could not be written; the render goes on."""


class RenderInterrupted(KeyboardInterrupt):
    """A render stopped by a signal (SIGINT, SIGTERM or SIGHUP); ``signum`` names it."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


#: Signals that stop a render and keep the partial result.
STOP_SIGNALS = tuple(s for s in (signal.SIGINT, getattr(signal, "SIGTERM", None),
                                 getattr(signal, "SIGHUP", None)) if s is not None)

#: Exit status of a command whose render was stopped by signal ``s``: 128 + s (130 for
#: SIGINT, 143 for SIGTERM, 129 for SIGHUP), the shell convention.


def exit_status_for(signum: int) -> int:
    return 128 + int(signum)


@contextlib.contextmanager
def stop_signals_raise():
    """Within the block SIGTERM and SIGHUP raise :class:`RenderInterrupted` like Ctrl-C does
    (main thread only; elsewhere a no-op). The first signal's number is kept in the
    exception."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}

    def handler(signum, frame):
        raise RenderInterrupted(signum)

    for s in STOP_SIGNALS:
        try:
            old[s] = signal.signal(s, handler)
        except (OSError, ValueError):  # pragma: no cover
            pass
    try:
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(s, h)


@contextlib.contextmanager
def stop_signals_deferred():
    """Within the block (writing the final result) stop signals are remembered, not raised,
    so a second Ctrl-C cannot abort the write; yields a list that receives their numbers."""
    got: list = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    old = {}
    for s in STOP_SIGNALS:
        try:
            old[s] = signal.signal(s, lambda signum, frame: got.append(signum))
        except (OSError, ValueError):  # pragma: no cover
            pass
    try:
        yield got
    finally:
        for s, h in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(s, h)


def _profile_repr(value):
    if value is None:
        return None
    if isinstance(value, dict):
        return {repr(k): repr(v) for k, v in value.items()}
    return repr(value)


def render_fingerprint(scene, **render_kwargs) -> dict:
    """Everything that determines a render's per-path estimate (not its sample count): the
    scene model (as canonical TOML, sample count and reconstruction settings left out, so an
    edit of the file that does not change the scene does not matter), the effective mode,
    estimator and seed, and the render options that change what is traced."""
    import dataclasses

    from .scene.model import ReconstructionSettings

    cap = scene.capture
    mode = render_kwargs.get("mode") or cap.mode
    estimator = render_kwargs.get("estimator") or cap.estimator
    seed = render_kwargs.get("seed")
    seed = cap.seed if seed is None else seed
    try:
        from .scene import dumps_toml

        plain = dataclasses.replace(
            scene, description="", reconstruction=ReconstructionSettings(),
            capture=dataclasses.replace(cap, samples=1, seed=0, mode=mode,
                                        estimator=estimator))
        scene_text = dumps_toml(plain)
    except Exception:  # a scene the TOML writer cannot express: its repr
        scene_text = repr(scene)
    return {
        "scene": hashlib.sha256(scene_text.encode("utf-8")).hexdigest(),
        "mode": mode, "estimator": estimator, "seed": int(seed),
        "extruded": bool(render_kwargs.get("extruded")),
        "reproducible": bool(render_kwargs.get("reproducible")),
        "wavelength_nm": render_kwargs.get("wavelength_nm"),
        "emitter_profile": _profile_repr(render_kwargs.get("emitter_profile")),
        "sensor_profile": _profile_repr(render_kwargs.get("sensor_profile")),
        "scattering_delays": _profile_repr(render_kwargs.get("scattering_delays")),
    }


def render_hash(fingerprint: dict) -> str:
    """SHA-256 (hex) of a :func:`render_fingerprint`."""
    text = json.dumps(fingerprint, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def merge_captures(a: Capture, b: Capture) -> Capture:
    """The estimate over the paths of both ``a`` and ``b`` (weighted by ``samples``).

    Computed in float64 in bounded blocks (memory: the float32 result plus one block)."""
    if a.H.shape != b.H.shape:
        raise ResumeError(f"cannot merge captures of shapes {a.H.shape} and {b.H.shape}")
    n = a.samples + b.samples
    wa, wb = a.samples / max(n, 1), b.samples / max(n, 1)
    H = np.empty(a.H.shape, np.float32)
    fa, fb, fo = a.H.reshape(-1), b.H.reshape(-1), H.reshape(-1)
    step = 1 << 22
    for i in range(0, fo.size, step):
        blk = fa[i:i + step].astype(np.float64) * wa
        blk += fb[i:i + step].astype(np.float64) * wb
        fo[i:i + step] = blk
    meta = dict(b.metadata)
    meta["batches_done"] = a.metadata.get("batches_done", 0) + b.metadata.get("batches_done", 0)
    meta["elapsed_s"] = a.metadata.get("elapsed_s", 0.0) + b.metadata.get("elapsed_s", 0.0)
    meta["vertices"] = a.metadata.get("vertices", 0) + b.metadata.get("vertices", 0)
    meta["samples"] = int(n)  # the total, not the last segment's count
    meta["resumed"] = True
    el = meta["elapsed_s"]
    if "paths_per_second" in meta and el > 0:
        meta["paths_per_second"] = float(n * max(1, len(b.laser_points)) / el)
    return b.replace(H=H, samples=n, metadata=meta)


def render_to_file(scene, path, *, scene_text: Optional[str] = None,
                   scene_format: Optional[str] = None, checkpoint_s: float = 60.0,
                   resume: bool = False, **render_kwargs) -> Capture:
    """Render ``scene`` into the tal-format file ``path`` with checkpoints.

    Parameters
    ----------
    scene : Scene
    path : output ``.h5`` file; rewritten atomically at each checkpoint, locked against other
        writers for the whole render (:class:`refnlos.io._atomic.OutputLockedError`).
    scene_text, scene_format : the scene source embedded in the file (for provenance/resume).
    checkpoint_s : seconds between checkpoints (0: only at the end / on interrupt).
    resume : continue the partial render stored in ``path`` up to ``samples`` paths per spot;
        refused (:class:`ResumeError`) when the file's ``render_hash`` (or seed, scene name,
        mode, estimator, profiles) differs from this render's.
    **render_kwargs : passed to :func:`refnlos.transport.render_progressive`.

    Returns the final (or, after SIGINT / SIGTERM / SIGHUP, the partial) capture, also written
    to ``path``. A partial one has ``metadata["interrupted"] = True``, ``["partial"] = True``
    and ``["interrupted_by"]`` (the signal name); an interruption before the first batch
    finished raises :class:`RenderInterrupted` (nothing to keep).
    """
    import math

    from .io._atomic import output_lock

    if not (isinstance(checkpoint_s, (int, float)) and math.isfinite(checkpoint_s)
            and checkpoint_s >= 0):
        raise ValueError(f"checkpoint_s: {checkpoint_s!r} must be a finite number of seconds "
                         ">= 0 (0 disables checkpoints)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(path), stop_signals_raise():
        return _render_to_file(scene, path, scene_text, scene_format, checkpoint_s, resume,
                               render_kwargs)


def _check_resume(path, previous, scene, render_kwargs, fingerprint, digest) -> None:
    meta = previous.metadata
    for key, want in (("seed", render_kwargs.get("seed", scene.capture.seed)),
                      ("scene_name", scene.name), ("mode", fingerprint["mode"]),
                      ("estimator", fingerprint["estimator"])):
        if key in meta and want is not None and str(meta[key]) != str(want):
            raise ResumeError(f"--resume: {path} was rendered with {key}={meta[key]!r}, "
                              f"this run has {want!r}")
    for key in ("emitter_profile", "sensor_profile", "scattering_delays", "extruded"):
        want = render_kwargs.get(key)
        have = meta.get(key)
        if key == "extruded":
            want, have = bool(want), bool(have)
        elif want is not None:
            want = _profile_repr(want)
        if (want or None) != (have or None) and str(want) != str(have):
            raise ResumeError(f"--resume: {path} was rendered with {key}={have!r}, this run "
                              f"has {want!r}")
    have = meta.get("render_hash")
    if have is None:
        warnings.warn(f"--resume: {path} has no render_hash (written by an older refnlos); "
                      "only its seed, scene name, mode, estimator and profiles were checked",
                      CheckpointWarning, stacklevel=3)
        return
    if have != digest:
        old = meta.get("render_fingerprint") or {}
        diff = [k for k in fingerprint if k in old and str(old[k]) != str(fingerprint[k])]
        what = ", ".join(diff) if diff else "the render settings"
        if diff == ["scene"]:
            what = "the scene (geometry, materials, devices or capture settings)"
        raise ResumeError(f"--resume: {path} was rendered with other inputs ({what} differ); "
                          "resume with the same scene and options, or render to a new file")


def _render_to_file(scene, path, scene_text, scene_format, checkpoint_s, resume,
                    render_kwargs) -> Capture:
    from .io.hdf5 import read_capture, write_capture
    from .transport.render import _accumulate, _Run

    previous = None
    samples = render_kwargs.get("samples") or scene.capture.samples
    fingerprint = render_fingerprint(scene, **render_kwargs)
    digest = render_hash(fingerprint)
    if resume:
        if not path.exists():
            raise FileNotFoundError(f"--resume: {path} does not exist (nothing to resume)")
        previous = read_capture(path)
        _check_resume(path, previous, scene, render_kwargs, fingerprint, digest)
        meta = previous.metadata
        if previous.samples >= samples:
            return previous
        render_kwargs["batch_size"] = int(meta.get("batch_size") or
                                          render_kwargs.get("batch_size") or 0) or None
        render_kwargs["first_batch"] = int(meta.get("batches_done", 0))
        render_kwargs["samples"] = samples - previous.samples

    def combined(cap: Capture, partial: bool, by: Optional[str] = None) -> Capture:
        out = merge_captures(previous, cap) if previous is not None else cap
        out.metadata.update(scene_text=scene_text or "", scene_format=scene_format or "",
                            samples_requested=int(samples), render_hash=digest,
                            render_fingerprint=fingerprint, partial=bool(partial),
                            interrupted=bool(partial))
        if by:
            out.metadata["interrupted_by"] = by
        else:
            out.metadata.pop("interrupted_by", None)
        return out

    progress = bool(render_kwargs.pop("progress", False))
    callback = render_kwargs.pop("callback", None)
    # Memory: besides the render's own arrays, the capture built at a checkpoint and, when
    # resuming, the previous part and the merged result (float32 each).
    n = int(scene.capture.n_bins) * max(1, scene.spads.n_spads)
    if (render_kwargs.get("mode") or scene.capture.mode) == "exhaustive":
        n *= max(1, len(scene.capture.laser_points or ()) or scene.spads.n_spads)
    extra = [("checkpoint capture (float32)", 4 * n)]
    if previous is not None:
        extra += [("resumed part (float32)", 4 * n), ("merged result (float32)", 4 * n)]
    run = _Run(scene, render_kwargs.pop("samples", None), render_kwargs.pop("seed", None),
               render_kwargs.pop("estimator", None), render_kwargs.pop("mode", None),
               render_kwargs.pop("backend", None), render_kwargs.pop("batch_size", None),
               render_kwargs.pop("threads", None), extra_memory=extra,
               interruptible=render_kwargs.pop("interruptible", True), **render_kwargs)
    acc = None
    stopped_by = None
    t0 = time.perf_counter()
    last_write = time.monotonic()

    def snapshot():
        return run.capture(acc.H_sum, acc.paths, acc.vertices, time.perf_counter() - t0,
                           batches_done=acc.done)

    try:
        for acc in _accumulate(run, progress, callback):
            if checkpoint_s and time.monotonic() - last_write >= checkpoint_s:
                try:
                    write_capture(path, combined(snapshot(), True, "checkpoint"))
                except (OSError, ValueError) as e:  # disk full, ...: keep rendering
                    warnings.warn(f"checkpoint not written ({e}); the render goes on and "
                                  "retries at the next checkpoint", CheckpointWarning,
                                  stacklevel=2)
                last_write = time.monotonic()
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        if acc is None or acc.done == 0:
            raise RenderInterrupted(signum) from None
        stopped_by = signal.Signals(signum).name
    if acc is None or acc.done == 0:
        raise RuntimeError("render produced no batch")
    with stop_signals_deferred():
        last = snapshot()
        if stopped_by:
            last.metadata["interrupted"] = True
            final = combined(last, True, stopped_by)
        else:
            final = combined(last, False)
        write_capture(path, final)
    return final

"""Long renders that lose nothing: periodic checkpoints, Ctrl-C, ``--resume``.

:func:`render_to_file` drives :func:`refnlos.transport.render_progressive` and writes the running
estimate (a complete, correctly normalised capture with its sample count) to the output file every
``checkpoint_s`` seconds and at the end. Writes are atomic (temporary file + rename), so a render
killed with SIGKILL leaves the last checkpoint readable. ``resume=True`` reads that file and traces
only the missing batches, with the same per-batch seeds as an uninterrupted run, and merges the two
estimates weighted by their path counts.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np

from .capture import Capture


class ResumeError(ValueError):
    """The file to resume does not belong to this render (other scene, seed or batch size)."""


def merge_captures(a: Capture, b: Capture) -> Capture:
    """The estimate over the paths of both ``a`` and ``b`` (weighted by ``samples``)."""
    if a.H.shape != b.H.shape:
        raise ResumeError(f"cannot merge captures of shapes {a.H.shape} and {b.H.shape}")
    n = a.samples + b.samples
    H = (a.H.astype(np.float64) * a.samples + b.H.astype(np.float64) * b.samples) / max(n, 1)
    meta = dict(b.metadata)
    meta["batches_done"] = a.metadata.get("batches_done", 0) + b.metadata.get("batches_done", 0)
    meta["elapsed_s"] = a.metadata.get("elapsed_s", 0.0) + b.metadata.get("elapsed_s", 0.0)
    meta["vertices"] = a.metadata.get("vertices", 0) + b.metadata.get("vertices", 0)
    meta["resumed"] = True
    return b.replace(H=H.astype(np.float32), samples=n, metadata=meta)


def render_to_file(scene, path, *, scene_text: Optional[str] = None,
                   scene_format: Optional[str] = None, checkpoint_s: float = 60.0,
                   resume: bool = False, **render_kwargs) -> Capture:
    """Render ``scene`` into the tal-format file ``path`` with checkpoints.

    Parameters
    ----------
    scene : Scene
    path : output ``.h5`` file; rewritten atomically at each checkpoint.
    scene_text, scene_format : the scene source embedded in the file (for provenance/resume).
    checkpoint_s : seconds between checkpoints (0: only at the end / on interrupt).
    resume : continue the partial render stored in ``path`` up to ``samples`` paths per spot.
    **render_kwargs : passed to :func:`refnlos.transport.render_progressive`.

    Returns the final (or, after Ctrl-C, the partial) capture, also written to ``path``.
    """
    from .io.hdf5 import read_capture, write_capture
    from .transport import render_progressive

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    previous = None
    samples = render_kwargs.get("samples") or scene.capture.samples
    if resume:
        if not path.exists():
            raise FileNotFoundError(f"--resume: {path} does not exist (nothing to resume)")
        previous = read_capture(path)
        meta = previous.metadata
        for key, want in (("seed", render_kwargs.get("seed", scene.capture.seed)),
                          ("scene_name", scene.name)):
            if key in meta and want is not None and str(meta[key]) != str(want):
                raise ResumeError(f"--resume: {path} was rendered with {key}={meta[key]!r}, "
                                  f"this run has {want!r}")
        for key in ("emitter_profile", "sensor_profile", "scattering_delays", "extruded"):
            want = render_kwargs.get(key)
            have = meta.get(key)
            if key == "extruded":
                want, have = bool(want), bool(have)
            elif want is not None:
                want = repr(want) if key != "scattering_delays" else {
                    repr(k): repr(v) for k, v in want.items()}
            if (want or None) != (have or None) and str(want) != str(have):
                raise ResumeError(f"--resume: {path} was rendered with {key}={have!r}, this run "
                                  f"has {want!r}")
        if previous.samples >= samples:
            return previous
        render_kwargs["batch_size"] = int(meta.get("batch_size") or
                                          render_kwargs.get("batch_size") or 0) or None
        render_kwargs["first_batch"] = int(meta.get("batches_done", 0))
        render_kwargs["samples"] = samples - previous.samples

    def combined(cap: Capture) -> Capture:
        out = merge_captures(previous, cap) if previous is not None else cap
        out.metadata.update(scene_text=scene_text or "", scene_format=scene_format or "",
                            samples_requested=int(samples))
        return out

    last = None
    last_write = time.monotonic()
    try:
        for cap in render_progressive(scene, **render_kwargs):
            last = cap
            if checkpoint_s and time.monotonic() - last_write >= checkpoint_s:
                write_capture(path, combined(cap))
                last_write = time.monotonic()
    except KeyboardInterrupt:
        if last is None:
            raise
        last.metadata["interrupted"] = True
    if last is None:
        raise RuntimeError("render produced no batch")
    final = combined(last)
    write_capture(path, final)
    return final

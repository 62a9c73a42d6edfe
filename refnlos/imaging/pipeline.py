"""Backprojection reconstruction: capture checks, settings, H filter, kernel, image filter.

:func:`reconstruct` (one image), :func:`reconstruct_video` (time-gated frames in one kernel
launch) and :func:`progressive` (a stream of capture batches); option names are resolved by
:mod:`refnlos.options` (``filter="laplacian_of_gaussian"`` is ``"log"``). Memory is checked by
the rule every refnlos check uses (:mod:`refnlos.runtime.resources`) before anything is allocated.
"""
from __future__ import annotations

import warnings
from typing import Iterable, Iterator, Optional, Sequence

import numpy as np

from refnlos.imaging import filters
from refnlos.imaging.backprojection import backproject, capture_rows
from refnlos.imaging.reconstruction import (DEFAULT_EXTENT, DEFAULT_RESOLUTION, Reconstruction,
                                            VideoReconstruction, voxel_grid)
from refnlos.options import Camera, Filter, Interpolation, PhasorMethod
from refnlos.runtime import resources
from refnlos.runtime.backend import resolve_backend

FILTERS = Filter.values()
CAMERAS = Camera.values()

__all__ = ["reconstruct", "reconstruct_video", "progressive", "check_capture", "check_memory",
           "ReconstructionWarning", "ReconstructionMemoryError", "FILTERS", "CAMERAS"]


def check_capture(capture) -> None:
    """Validate a capture for imaging (clear errors naming the field)."""
    for attr in ("H", "mode", "spad_points", "laser_points", "delta_t_m"):
        if not hasattr(capture, attr):
            raise TypeError(f"capture: expected a refnlos.capture.Capture, got "
                            f"{type(capture).__name__} without .{attr}")
    H = np.asarray(capture.H)
    want = 3 if capture.mode == "exhaustive" else 2
    if H.ndim != want:
        raise ValueError(f"capture.H: mode {capture.mode!r} needs a {want}-D array, got shape "
                         f"{H.shape} (is capture.mode right?)")
    if capture.mode == "exhaustive" and H.shape[0] != len(capture.laser_points):
        raise ValueError(f"capture.H: {H.shape[0]} laser rows but {len(capture.laser_points)} "
                         "laser_points (exhaustive capture with a mode mismatch)")
    if capture.mode == "single" and len(capture.laser_points) != 1:
        raise ValueError(f"capture.laser_points: a single capture has one laser spot, got "
                         f"{len(capture.laser_points)} (use mode='exhaustive')")
    if capture.mode == "confocal" and not np.allclose(capture.laser_points,
                                                      capture.spad_points, atol=1e-9):
        raise ValueError("capture.laser_points: a confocal capture needs laser_points equal to "
                         "spad_points (use mode='exhaustive' for separate laser spots)")
    if not np.all(np.isfinite(H)):
        raise ValueError("capture.H: contains NaN or inf values; clean the capture first")
    if not (np.isfinite(capture.t_start_m)):
        raise ValueError(f"capture.t_start_m: {capture.t_start_m!r} must be finite")


class ReconstructionWarning(UserWarning):
    """A reconstruction runs, but its settings are probably not what was meant."""


#: Bytes of working memory per voxel and frame (kernel outputs re/im, the complex field, the
#: magnitude and the image copies) and per histogram entry of the filtered H (complex128, the
#: kernel's packed float32 table of each bin with its successor, and the backend's copy of it).
BYTES_PER_VOXEL = 40
BYTES_PER_H_ENTRY = 48
#: Memory a reconstruction may use (bytes); None: the rule of every refnlos memory check,
#: :data:`refnlos.runtime.resources.DEFAULT_FRACTION` of the available memory.
MAX_BYTES: Optional[int] = None


class ReconstructionMemoryError(resources.InsufficientMemoryError, ValueError):
    """A reconstruction's planned arrays do not fit in memory (also a ValueError: the fix is a
    parameter value)."""


#: GPU bytes per voxel and frame (the kernel's re/im float32 outputs) and per entry of H (its
#: packed float32 upload: re/im of the bin and of its successor), checked against the GPU's
#: free memory for the CUDA backend.
GPU_BYTES_PER_VOXEL = 8
GPU_BYTES_PER_H_ENTRY = 16


def check_memory(resolution, n_frames: int, capture, *, available: Optional[int] = None,
                 backend: Optional[str] = None, available_gpu: Optional[int] = None) -> int:
    """Estimated bytes of a reconstruction of ``capture`` on a ``resolution`` grid with
    ``n_frames`` gate times; raises :class:`ReconstructionMemoryError` naming the grid before
    anything is allocated when it exceeds the limit (:data:`MAX_BYTES` when set, else the rule
    of :func:`refnlos.runtime.resources.check_memory`). With ``backend`` ``cuda`` the kernel's
    arrays are also checked against the GPU's free memory (``available_gpu``, default: asked
    from the driver; unknown → not checked). Returns the host bytes."""
    try:
        nx, ny = (int(v) for v in resolution)
    except (TypeError, ValueError):
        raise ValueError(f"resolution: {resolution!r} must be a pair (nx, ny) of integers")
    frames = max(int(n_frames), 1)
    n_h = int(np.asarray(capture.H).size)
    items = [(f"voxel grid x frames ({BYTES_PER_VOXEL} bytes per voxel and frame)",
              BYTES_PER_VOXEL * max(nx, 0) * max(ny, 0) * frames),
             (f"filtered H ({BYTES_PER_H_ENTRY} bytes per entry)", BYTES_PER_H_ENTRY * n_h)]
    kw = dict(available=available)
    if MAX_BYTES is not None:
        kw = dict(available=int(MAX_BYTES), fraction=1.0)
    what = f"resolution: a {nx}x{ny} grid x {n_frames} frame(s) on H {tuple(np.shape(capture.H))}"
    need = resources.check_memory(items, what=what, error=ReconstructionMemoryError,
                                  fix="Use a coarser grid (e.g. 910x512) or fewer gate times.",
                                  **kw)
    if available_gpu is not None or resolve_backend(backend) == "cuda":
        gpu = [(f"kernel output ({GPU_BYTES_PER_VOXEL} bytes per voxel and frame)",
                GPU_BYTES_PER_VOXEL * max(nx, 0) * max(ny, 0) * frames),
               (f"H upload ({GPU_BYTES_PER_H_ENTRY} bytes per entry)",
                GPU_BYTES_PER_H_ENTRY * n_h)]
        resources.check_memory(gpu, what=what + " on the GPU", device="cuda",
                               available=available_gpu, error=ReconstructionMemoryError,
                               fix="Use a coarser grid, fewer gate times or backend='llvm'.")
    return need


def _check_extent_side(capture, extent) -> None:
    """Warn when the whole voxel grid lies behind the relay wall (the side away from the
    hidden scene): the wall normal at the SPADs points to the hidden scene."""
    n = np.asarray(capture.spad_normals, float).mean(axis=0) if len(capture.spad_normals) else \
        np.zeros(2)
    if not np.linalg.norm(n) > 1e-9 or len(capture.spad_points) == 0:
        return
    n = n / np.linalg.norm(n)
    x0, x1, y0, y1 = (float(v) for v in extent)
    corners = np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])
    side = (corners[:, None, :] - capture.spad_points[None, :, :]) @ n
    if np.all(side < -1e-9):
        warnings.warn(
            f"extent: the grid {tuple(extent)} lies entirely behind the relay wall (the hidden "
            f"scene is on the side of the wall normal {tuple(np.round(n, 6))}); the image shows "
            "only the mirror image of the hidden scene. Move the extent in front of the wall",
            ReconstructionWarning, stacklevel=4)


def _settings(capture, camera, filter, wavelength_m, sigma_m, cycles, resolution, extent,
              interpolation, log_size_px, log_sigma_px, support_sigmas, phasor_method,
              n_frames=1, backend=None):
    check_capture(capture)
    camera = Camera.canonical(camera)
    filt = Filter.canonical("none" if filter is None else filter)
    interpolation = Interpolation.canonical(interpolation)
    check_memory(resolution, n_frames, capture, backend=backend)
    x_m, y_m = voxel_grid(resolution, extent)
    _check_extent_side(capture, extent)
    sigma = None
    if filt == "phasor":
        if wavelength_m is None or not (np.isfinite(wavelength_m) and wavelength_m > 0):
            raise ValueError(f"wavelength_m: {wavelength_m!r} must be a positive length in "
                             "metres (Flatland default 0.03)")
        sigma = filters.phasor_sigma(wavelength_m, sigma_m, cycles)
        if wavelength_m < 2 * capture.delta_t_m:
            raise ValueError(
                f"wavelength_m: {wavelength_m} m is below the Nyquist limit 2·delta_t_m = "
                f"{2 * capture.delta_t_m} m of the capture's bins; use wavelength_m >= "
                f"{2 * capture.delta_t_m} (Flatland uses 0.02-0.10)")
        phasor_method = PhasorMethod.canonical(phasor_method)
    if filt == "log":
        filters.log_kernel(log_size_px, log_sigma_px)  # validates
    params = dict(camera=camera, filter=filt, resolution=tuple(int(v) for v in resolution),
                  extent=tuple(float(v) for v in extent), interpolation=interpolation,
                  mode=capture.mode, delta_t_m=float(capture.delta_t_m),
                  t_start_m=float(capture.t_start_m),
                  first_and_last=bool(capture.first_and_last))
    if filt == "phasor":
        params.update(wavelength_m=float(wavelength_m), sigma_m=float(sigma),
                      cycles=None if cycles is None else float(cycles),
                      support_sigmas=float(support_sigmas), phasor_method=phasor_method)
    if filt == "log":
        params.update(log_size_px=int(log_size_px), log_sigma_px=float(log_sigma_px))
    return camera, filt, x_m, y_m, sigma, params


def _filtered_H(capture, filt, wavelength_m, sigma, support_sigmas, phasor_method):
    """The H the kernel reads: phasor-filtered (``fft``: float32 transforms, complex64, as the
    float32 kernel consumes it; ``direct``: the float64 reference sum) or as captured."""
    if filt == "phasor":
        return filters.phasor_filter(capture.H, capture.delta_t_m, wavelength_m, sigma,
                                     support_sigmas=support_sigmas, method=phasor_method,
                                     single=phasor_method == "fft")
    return capture.H


def reconstruct(capture, *, camera: str = "confocal", filter: str = "phasor",
                wavelength_m: float = 0.03, sigma_m: float = 0.03,
                cycles: Optional[float] = None,
                resolution: Sequence[int] = DEFAULT_RESOLUTION,
                extent: Sequence[float] = DEFAULT_EXTENT, gate_time_m: float = 0.0,
                interpolation: str = "linear", log_size_px: int = 45,
                log_sigma_px: float = 1.5, support_sigmas: float = 3.0,
                phasor_method: str = "fft", laser_delta: Optional[float] = None,
                steady_gate_stride: int = 1, backend: Optional[str] = None) -> Reconstruction:
    """Backprojection reconstruction of a capture (Flatland's cameras and filters).

    Parameters
    ----------
    capture : :class:`refnlos.capture.Capture` (``single``, ``confocal`` or ``exhaustive``).
    camera : ``confocal`` (I = |Σ H_f(t = |s − x_v| + |x_l − x_v| + κ + t_g)|), ``time-gated``
        (without |x_l − x_v|) or ``steady-state`` (sum of the time-gated magnitudes over the
        gates t_g = gΔt, g = 0 … N_t − 1).
    filter : ``none``, ``phasor`` (time-domain phasor kernel, complex), ``laplacian`` (3×3) or
        ``log`` (MATLAB ``fspecial('log', log_size_px, log_sigma_px)``) on the image.
    wavelength_m : phasor wavelength λ (metres; ≥ 2·delta_t_m).
    sigma_m : phasor Gaussian σ (metres), unless ``cycles`` is given (σ = cycles·λ/6, tal's pf).
    resolution : (nx, ny) voxels.
    extent : (x0, x1, y0, y1) metres of the voxel grid.
    gate_time_m : t_g (OPL metres) added to every delay (confocal and time-gated cameras).
    interpolation : ``linear`` (between bin centres) or ``nearest`` (the bin holding t).
    log_size_px, log_sigma_px : LoG kernel size and σ in pixels.
    support_sigmas : half-width of the phasor kernel in σ.
    phasor_method : ``fft`` or ``direct`` time convolution (identical to float rounding).
    laser_delta : δ, 1 for a laser device (its distance to the spot is part of the OPL), else 0;
        None: the capture's (:attr:`~refnlos.capture.Capture.laser_delta`: 0 for a light spread
        other than ``laser``, as Flatland's backprojection drops that distance).
    steady_gate_stride : steady-state only, evaluate every k-th gate (1 = all).
    backend : ``llvm``, ``cuda`` or None (``$REFNLOS_BACKEND``, default llvm).

    Returns
    -------
    :class:`Reconstruction`.
    """
    camera, filt, x_m, y_m, sigma, params = _settings(
        capture, camera, filter, wavelength_m, sigma_m, cycles, resolution, extent,
        interpolation, log_size_px, log_sigma_px, support_sigmas, phasor_method,
        backend=backend)
    if not np.isfinite(gate_time_m):
        raise ValueError(f"gate_time_m: {gate_time_m!r} must be a finite OPL in metres")
    if camera == "steady-state" and gate_time_m != 0:
        raise ValueError(f"gate_time_m: {gate_time_m} is ignored by the steady-state camera "
                         "(it sums all gates); leave gate_time_m=0 or use camera='time-gated'")
    if int(steady_gate_stride) != steady_gate_stride or steady_gate_stride < 1:
        raise ValueError(f"steady_gate_stride: {steady_gate_stride!r} must be an integer >= 1")
    Hf = _filtered_H(capture, filt, wavelength_m, sigma, support_sigmas,
                     params.get("phasor_method", phasor_method))
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    rows = capture_rows(capture, Hf, laser_delta=laser_delta)
    out = backproject(
        rows, x_m, y_m, delta_t_m=capture.delta_t_m, t_start_m=capture.t_start_m,
        camera=camera, gate_times_m=[gate_time_m], interpolation=params["interpolation"],
        steady_gate_stride=int(steady_gate_stride), backend=backend,
        return_phase=filt == "phasor")
    field, mag, phase = out if len(out) == 3 else out + (None,)
    params.update(gate_time_m=float(gate_time_m), laser_delta=float(laser_delta),
                  steady_gate_stride=int(steady_gate_stride), samples=int(capture.samples))
    if camera == "confocal" and capture.light_spread != "laser":
        # Flatland's disclaimer: "the confocal virtual camera model only supports laser
        # emitters" (the distance |x_l − x_v| assumes every path entered at the laser spot).
        params["note"] = (f"the confocal camera assumes a laser; this capture's light spread "
                          f"is {capture.light_spread!r} (use the time-gated camera)")
    return _finish(field, mag[0], x_m, y_m, camera, filt, params, log_size_px, log_sigma_px,
                   phase)


def _finish(field, mag, x_m, y_m, camera, filt, params, log_size_px, log_sigma_px,
            phase=None):
    if filt in ("laplacian", "log"):
        img = filters.filter_image(mag, filt, log_size_px, log_sigma_px)
        return Reconstruction(img.astype(np.float32), x_m, y_m, camera, filt, params=params)
    if filt == "phasor" and field is not None:
        f = field[0]
        ph = phase[0] if phase is not None else np.angle(f).astype(np.float32)
        return Reconstruction(mag, x_m, y_m, camera, filt, phase=ph, complex_image=f,
                              params=params)
    return Reconstruction(mag, x_m, y_m, camera, filt, params=params)


def reconstruct_video(capture, gate_times_m: Sequence[float], *, camera: str = "time-gated",
                      filter: str = "phasor", wavelength_m: float = 0.03,
                      sigma_m: float = 0.03, cycles: Optional[float] = None,
                      resolution: Sequence[int] = DEFAULT_RESOLUTION,
                      extent: Sequence[float] = DEFAULT_EXTENT, interpolation: str = "linear",
                      log_size_px: int = 45, log_sigma_px: float = 1.5,
                      support_sigmas: float = 3.0, phasor_method: str = "fft",
                      laser_delta: Optional[float] = None,
                      backend: Optional[str] = None) -> VideoReconstruction:
    """Frames of the time-gated (or confocal) camera at the gate times ``gate_times_m`` (OPL
    metres), in one kernel launch. Parameters as in :func:`reconstruct`; frames are magnitudes
    (image-space filters are applied per frame)."""
    gates = np.asarray(gate_times_m, dtype=np.float64).reshape(-1)
    camera, filt, x_m, y_m, sigma, params = _settings(
        capture, camera, filter, wavelength_m, sigma_m, cycles, resolution, extent,
        interpolation, log_size_px, log_sigma_px, support_sigmas, phasor_method,
        n_frames=max(len(gates), 1), backend=backend)
    if camera == "steady-state":
        raise ValueError("camera: the steady-state camera has no gate times; use "
                         "camera='time-gated' (or 'confocal') for a video")
    if len(gates) == 0 or not np.all(np.isfinite(gates)):
        raise ValueError(f"gate_times_m: needs one or more finite OPLs in metres, got {gates!r}")
    Hf = _filtered_H(capture, filt, wavelength_m, sigma, support_sigmas,
                     params.get("phasor_method", phasor_method))
    laser_delta = capture.laser_delta if laser_delta is None else float(laser_delta)
    rows = capture_rows(capture, Hf, laser_delta=laser_delta)
    _, mag = backproject(rows, x_m, y_m, delta_t_m=capture.delta_t_m,
                         t_start_m=capture.t_start_m, camera=camera, gate_times_m=gates,
                         interpolation=params["interpolation"], backend=backend)
    if filt in ("laplacian", "log"):
        mag = np.stack([filters.filter_image(m, filt, log_size_px, log_sigma_px) for m in mag])
    params.update(laser_delta=float(laser_delta), samples=int(capture.samples))
    return VideoReconstruction(mag, gates, x_m, y_m, camera, filt, params=params)


def progressive(captures: Iterable, **kw) -> Iterator[Reconstruction]:
    """Reconstruct the running estimate of a stream of independent capture batches.

    Each item of ``captures`` is an independent estimate of the same measurement (same mode,
    geometry and bins); the running estimate is their mean weighted by ``samples`` (equal
    weights when ``samples`` is 0). Yields one :class:`Reconstruction` per batch, with
    ``params["batches"]`` and ``params["samples"]`` of the running estimate. ``kw`` as in
    :func:`reconstruct`.
    """
    acc = None
    wsum = 0.0
    n = 0
    first = None
    total_samples = 0
    for cap in captures:
        check_capture(cap)
        if first is None:
            first = cap
        elif cap.H.shape != first.H.shape or cap.delta_t_m != first.delta_t_m:
            raise ValueError(f"captures: batch {n} has H.shape {cap.H.shape} / delta_t_m "
                             f"{cap.delta_t_m}, the first had {first.H.shape} / "
                             f"{first.delta_t_m}")
        w = float(cap.samples) if cap.samples > 0 else 1.0
        acc = cap.H.astype(np.float64) * w if acc is None else acc + cap.H.astype(np.float64) * w
        wsum += w
        n += 1
        total_samples += int(cap.samples)
        running = first.replace(H=(acc / wsum).astype(np.float32), samples=total_samples)
        rec = reconstruct(running, **kw)
        rec.params.update(batches=n, samples=total_samples)
        yield rec

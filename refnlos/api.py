"""The public Python API: load a scene, render it, add noise, reconstruct, save.

Every function here is a thin composition of the modules that own each step of the data flow
(scene → transport → capture → noise → imaging → io); the CLI (:mod:`refnlos.cli`) calls only these.

Example
-------
>>> import refnlos
>>> scene = refnlos.load_scene("Line")                     # a built-in, a .toml or a Flatland .json
>>> cap = refnlos.render(scene, samples=200_000, seed=1)   # Capture: H[s, t], grids, metadata
>>> rec = refnlos.reconstruct(cap, camera="confocal", filter="phasor", wavelength_m=0.06)
>>> refnlos.save_capture("line.h5", cap); refnlos.save_image("line.png", rec)
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence, Tuple, Union

from .capture import Capture


# -- scene ------------------------------------------------------------------------------------
def load_scene(source: Union[str, os.PathLike]):
    """Load a scene from a refnlos ``.toml`` file, a Flatland ``.json`` file or a built-in name.

    Returns a :class:`refnlos.scene.model.Scene`; raises :class:`refnlos.scene.errors.SceneError`
    naming the file, the field, the bad value and what is allowed.
    """
    from .scene import load_scene as _load

    return _load(source)


def scene_source_text(source: Union[str, os.PathLike]) -> tuple[str, str]:
    """(text, format) of a scene source, to embed in capture files: the file text for files, the
    built-in's TOML for built-in names."""
    p = Path(source)
    if p.suffix.lower() in (".toml", ".json") and p.is_file():
        fmt = "flatland-json" if p.suffix.lower() == ".json" else "refnlos-toml"
        return p.read_text(encoding="utf-8-sig"), fmt
    from .scene import dumps_toml

    return dumps_toml(load_scene(source)), "refnlos-toml"


# -- light transport ----------------------------------------------------------------------------
# The wrappers below spell out the signatures of the functions they call (so ``help()`` and
# editors show them) but import those modules only when called (``import refnlos`` starts no
# Dr.Jit). tests/test_imports.py checks that each signature equals its implementation's.
def _forward(local: dict, *positional: str) -> dict:
    """Keyword arguments of a wrapper's call: its parameters minus ``positional`` and the
    catch-all ``internal``, plus the contents of ``internal``."""
    kw = {k: v for k, v in local.items() if k not in positional and k != "internal"}
    kw.update(local.get("internal") or {})
    return kw


def render(scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
           estimator: Optional[str] = None, mode: Optional[str] = None,
           backend: Optional[str] = None, batch_size: Optional[int] = None,
           threads: Optional[int] = None, progress: bool = False,
           callback: Optional[Callable] = None, first_batch: int = 0, extruded: bool = False,
           reproducible: bool = False, emitter_profile=None, sensor_profile=None,
           scattering_delays=None, rel_error: Optional[float] = None, client=None,
           **internal) -> Capture:
    """Render the NLOS measurement H of ``scene`` (full reference:
    :func:`refnlos.transport.render`).

    ``samples`` (paths per laser spot; default the scene's), ``seed``, ``estimator``
    (``auto`` | ``vicinity`` | ``connect`` | ``deterministic``), ``mode`` (``single`` | ``confocal`` |
    ``exhaustive``), ``backend`` (``llvm`` | ``cuda``; names and aliases of
    :mod:`refnlos.options`), ``batch_size``, ``threads``, ``progress``, ``callback``,
    ``first_batch`` (resume), ``extruded`` (3D line source), ``reproducible`` (bitwise-identical
    H), ``emitter_profile`` / ``sensor_profile`` / ``scattering_delays`` (temporal terms),
    ``rel_error`` (stop at this estimated relative standard error of H), ``client`` (a Dask
    client: the batches run on its workers, summed here in batch order, bitwise the H of one
    machine; ``checkpoint=PATH`` resumes; docs/distributed.md).
    """
    kw = _forward(locals(), "scene")  # before any other local name exists
    from .transport import render as _render

    return _render(scene, **kw)


def render_progressive(scene, *, samples: Optional[int] = None, seed: Optional[int] = None,
                       estimator: Optional[str] = None, mode: Optional[str] = None,
                       backend: Optional[str] = None, batch_size: Optional[int] = None,
                       threads: Optional[int] = None, progress: bool = False,
                       callback: Optional[Callable] = None, first_batch: int = 0,
                       extruded: bool = False, reproducible: bool = False,
                       emitter_profile=None, sensor_profile=None, scattering_delays=None,
                       rel_error: Optional[float] = None,
                       **internal) -> Iterator[Capture]:
    """Yield the running estimate of H after each batch (normalised by the paths so far);
    arguments as in :func:`render` (:func:`refnlos.transport.render_progressive`)."""
    kw = _forward(locals(), "scene")  # before any other local name exists
    from .transport import render_progressive as _rp

    return _rp(scene, **kw)


def render_fluence(scene, resolution: Tuple[int, int] = (512, 288), *,
                   extent: Optional[Tuple[float, float, float, float]] = None,
                   samples: int = 1_000_000, seed: int = 0, max_bounces: int = 16,
                   time_gates: Optional[Sequence[float]] = None,
                   backend: Optional[str] = None, batch_size: int = 1 << 20,
                   threads: Optional[int] = None, wavelength_nm: Optional[float] = None):
    """Steady-state (or time-gated) fluence picture of a scene (track-length estimate; see
    :func:`refnlos.transport.render_fluence`)."""
    kw = _forward(locals(), "scene", "resolution")  # before any other local name exists
    from .transport import render_fluence as _rf

    return _rf(scene, resolution, **kw)


# -- sensor -----------------------------------------------------------------------------------
def add_noise(capture: Capture, *, jitter_fwhm_m: Optional[float] = None,
              jitter_fwhm_ps: Optional[float] = None, photons: Optional[float] = None,
              dark_counts_per_bin: float = 0.0, pileup_cycles: Optional[int] = None,
              afterpulse_prob: float = 0.0, afterpulse_delay_m: float = 0.3,
              seed: int = 0) -> Capture:
    """Apply sensor noise to a capture (see :func:`refnlos.noise.add_noise`): Gaussian jitter
    (FWHM in OPL metres or picoseconds), a photon budget (Poisson), dark counts per bin,
    first-photon pile-up, afterpulsing."""
    kw = _forward(locals(), "capture")  # before any other local name exists
    from .noise import add_noise as _noise

    return _noise(capture, **kw)


# -- imaging ----------------------------------------------------------------------------------
def reconstruct(capture: Capture, *, camera: str = "confocal", filter: str = "phasor",
                wavelength_m: float = 0.03, sigma_m: float = 0.03,
                cycles: Optional[float] = None,
                resolution: Sequence[int] = (910, 512),
                extent: Sequence[float] = (-1.78, 1.78, -1.0, 1.0), gate_time_m: float = 0.0,
                interpolation: str = "linear", log_size_px: int = 45,
                log_sigma_px: float = 1.5, support_sigmas: float = 3.0,
                phasor_method: str = "fft", laser_delta: Optional[float] = None,
                steady_gate_stride: int = 1, backend: Optional[str] = None):
    """Image the hidden scene from a capture: backprojection with Flatland's cameras
    (``confocal``, ``time-gated``, ``steady-state``) and filters (``none``, ``phasor``,
    ``laplacian``, ``log``; every alias of :mod:`refnlos.options`, e.g.
    ``"laplacian_of_gaussian"``). Full reference: :func:`refnlos.imaging.reconstruct`.
    Returns a :class:`refnlos.imaging.Reconstruction`.
    """
    kw = _forward(locals(), "capture")  # before any other local name exists
    from .imaging import reconstruct as _rec
    from .scene.validate import validate_reconstruction_kwargs

    validate_reconstruction_kwargs(kw)  # the scene file's rules and messages
    _check_phasor_length(capture, kw)
    return _rec(capture, **kw)


def _check_phasor_length(capture, kwargs) -> None:
    """Refuse a phasor envelope far longer than the capture (its kernel would need memory
    without bound: ±3σ of σ = 10^6 m is 2·10^9 bins of 3 mm)."""
    import math

    from .options import Filter

    if Filter.canonical(kwargs.get("filter", "phasor"), "filter") != "phasor":
        return
    from .imaging.filters import phasor_sigma

    wl = kwargs.get("wavelength_m", 0.03)
    sigma = phasor_sigma(wl, kwargs.get("sigma_m", 0.03), kwargs.get("cycles"))
    support = float(kwargs.get("support_sigmas", 3.0))
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma_m: the phasor envelope sigma {sigma!r} must be a positive "
                         "number of metres")
    bins = support * sigma / capture.delta_t_m
    window = capture.n_bins * capture.delta_t_m
    if bins > 4 * capture.n_bins + 100_000:
        raise ValueError(
            f"sigma_m: the phasor envelope (±{support:g} sigma = ±{support * sigma:.4g} m) is "
            f"far longer than the capture's time window ({window:.4g} m, {capture.n_bins} "
            f"bins); use sigma_m (or cycles * wavelength_m / 6) below "
            f"{(4 * capture.n_bins + 100_000) * capture.delta_t_m / support:.4g} m")


def reconstruction_kwargs(settings) -> dict:
    """Keyword arguments for :func:`reconstruct` from a scene's
    :class:`~refnlos.scene.model.ReconstructionSettings`."""
    d = dataclasses.asdict(settings)
    d["resolution"] = tuple(d["resolution"])
    d["extent"] = tuple(d["extent"])
    return d


# -- files ------------------------------------------------------------------------------------
def save_capture(path, capture: Capture, **kwargs) -> None:
    """Write a capture in tal's HDF5 format (atomically)."""
    from .io.hdf5 import write_capture

    write_capture(path, capture, **kwargs)


def load_capture(path) -> Capture:
    """Read a capture from a tal-format HDF5 file (refnlos's or tal's own)."""
    from .io.hdf5 import read_capture

    return read_capture(path)


def save_image(path, image, **kwargs) -> None:
    """Write a reconstruction: ``.npy``/``.npz``/``.h5`` (lossless float) or ``.png``."""
    from .io.images import save_image as _save

    _save(path, image, **kwargs)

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
from typing import Iterator, Union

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
def render(scene, **kwargs) -> Capture:
    """Render the NLOS measurement H of ``scene`` (see :func:`refnlos.transport.render`).

    Keyword arguments: ``samples`` (paths per laser spot), ``seed``, ``estimator``
    (``vicinity`` | ``connect`` | ``deterministic``), ``mode`` (``single`` | ``confocal`` |
    ``exhaustive``), ``backend`` (``llvm`` | ``cuda``), ``batch_size``, ``threads``,
    ``progress``, ``callback``.
    """
    from .transport import render as _render

    return _render(scene, **kwargs)


def render_progressive(scene, **kwargs) -> Iterator[Capture]:
    """Yield the running estimate of H after each batch (normalised by the paths so far)."""
    from .transport import render_progressive as _rp

    return _rp(scene, **kwargs)


def render_fluence(scene, **kwargs):
    """Steady-state (or time-gated) fluence picture of a scene (track-length estimate)."""
    from .transport import render_fluence as _rf

    return _rf(scene, **kwargs)


# -- sensor -----------------------------------------------------------------------------------
def add_noise(capture: Capture, **kwargs) -> Capture:
    """Apply sensor noise to a capture (see :func:`refnlos.noise.add_noise`)."""
    from .noise import add_noise as _noise

    return _noise(capture, **kwargs)


# -- imaging ----------------------------------------------------------------------------------
def reconstruct(capture: Capture, **kwargs):
    """Image the hidden scene from a capture (see :func:`refnlos.imaging.reconstruct`)."""
    from .imaging import reconstruct as _rec
    from .scene.validate import validate_reconstruction_kwargs

    validate_reconstruction_kwargs(kwargs)  # the scene file's rules and messages
    _check_phasor_length(capture, kwargs)
    return _rec(capture, **kwargs)


def _check_phasor_length(capture, kwargs) -> None:
    """Refuse a phasor envelope far longer than the capture (its kernel would need memory
    without bound: ±3σ of σ = 10^6 m is 2·10^9 bins of 3 mm)."""
    import math

    if kwargs.get("filter", "phasor") != "phasor":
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

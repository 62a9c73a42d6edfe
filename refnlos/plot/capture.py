"""Pictures of captures and reconstructions (headless, Agg ``Figure`` objects, no pyplot)."""
from __future__ import annotations

import os
from typing import Union

import numpy as np

from ..io.images import as_image_data, tone_map
from ._figure import new_axes, save_figure

PathLike = Union[str, os.PathLike]


def plot_H(capture, ax=None, *, laser_index: int = 0, tone: str = "linear", cmap: str = "hot",
           log_decades: float = 3.0, colorbar: bool = True):
    """Draw the measurement H as an image: SPAD index (vertical) against time (OPL metres,
    horizontal), normalised by its maximum and tone-mapped. Returns the axes.

    Parameters
    ----------
    capture : a :class:`~refnlos.capture.Capture`.
    laser_index : which laser spot of an exhaustive capture to show.
    tone, cmap, log_decades : as :func:`refnlos.io.images.save_image`.
    """
    H = capture.H
    title = f"H ({capture.mode})"
    if capture.mode == "exhaustive":
        if not 0 <= laser_index < H.shape[0]:
            raise ValueError(f"plot_H: laser_index={laser_index} is outside 0..{H.shape[0] - 1}")
        H = H[laser_index]
        title = f"H, laser spot {laser_index} of {capture.n_lasers}"
    fig, ax = new_axes(ax, figsize=(7.0, 3.6))
    t0 = capture.t_start_m
    t1 = t0 + capture.n_bins * capture.delta_t_m
    im = ax.imshow(tone_map(H, tone, log_decades=log_decades), cmap=cmap, vmin=0.0, vmax=1.0,
                   origin="lower", aspect="auto", interpolation="nearest",
                   extent=(t0, t1, -0.5, H.shape[0] - 0.5))
    ax.set_xlabel("time (optical path length, m)")
    ax.set_ylabel("SPAD index")
    ax.set_title(title + (f", {tone}" if tone != "linear" else ""))
    if colorbar:
        fig.colorbar(im, ax=ax, label="H / max H" if tone == "linear" else f"{tone}(H / max H)")
    return ax


def plot_reconstruction(recon, ax=None, overlay_scene=None, *, tone: str = "linear",
                        cmap: str = "hot", log_decades: float = 3.0, colorbar: bool = True,
                        phase: bool = False):
    """Draw a reconstruction (y up, metre axes when it has ``x_m`` / ``y_m``), normalised by
    its maximum. ``overlay_scene`` (a Scene) draws the true hidden geometry and the relay wall
    on top (cyan). ``phase=True`` shows the phase instead (cyclic ``twilight`` colormap).
    Returns the axes."""
    d = as_image_data(recon, "recon")
    fig, ax = new_axes(ax, figsize=(7.0, 4.2))
    extent = d.extent
    flip = d.y_m is not None and len(d.y_m) > 1 and d.y_m[-1] < d.y_m[0]
    if phase:
        if d.phase is None:
            raise ValueError("plot_reconstruction: phase=True but this reconstruction has no "
                             "phase")
        vals, kw, label = d.phase, dict(cmap="twilight", vmin=-np.pi, vmax=np.pi), "phase (rad)"
    else:
        vals = tone_map(d.image, tone, log_decades=log_decades)
        kw, label = dict(cmap=cmap, vmin=0.0, vmax=1.0), "I / max I"
    if flip:
        vals = vals[::-1]
        extent = (extent[0], extent[1], extent[3], extent[2])
    im = ax.imshow(vals, origin="lower", extent=extent, interpolation="nearest",
                   aspect="equal" if d.x_m is not None else "auto", **kw)
    if overlay_scene is not None:
        from ..io.images import _segments_of
        from matplotlib.collections import LineCollection

        segs = _segments_of(overlay_scene)
        ax.add_collection(LineCollection(segs, colors="cyan", linewidths=1.0))
        ax.set_xlim(min(extent[0], extent[1]), max(extent[0], extent[1]))
        ax.set_ylim(min(extent[2], extent[3]), max(extent[2], extent[3]))
    if d.x_m is not None:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    parts = [p for p in (d.camera, d.filter) if p]
    ax.set_title(" / ".join(parts) if parts else "reconstruction")
    if colorbar:
        fig.colorbar(im, ax=ax, label=label, shrink=0.85)
    return ax


def save_H_png(capture, path: PathLike, *, dpi: int = 150, **kwargs) -> None:
    """:func:`plot_H` into a new figure saved atomically to ``path``."""
    fig, ax = new_axes(None, figsize=(7.0, 3.6))
    plot_H(capture, ax, **kwargs)
    save_figure(fig, path, dpi=dpi)


def save_reconstruction_png(recon, path: PathLike, *, overlay_scene=None, dpi: int = 150,
                            **kwargs) -> None:
    """:func:`plot_reconstruction` (with axes and colour bar) saved atomically to ``path``.
    For the bare pixel-exact picture use :func:`refnlos.io.images.save_image`."""
    fig, ax = new_axes(None, figsize=(7.0, 4.2))
    plot_reconstruction(recon, ax, overlay_scene, **kwargs)
    save_figure(fig, path, dpi=dpi)


__all__ = ["plot_H", "plot_reconstruction", "save_H_png", "save_reconstruction_png"]

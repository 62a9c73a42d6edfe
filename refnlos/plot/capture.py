"""Pictures of captures and reconstructions a researcher can read (headless, Agg ``Figure``
objects, no pyplot).

- :func:`plot_H`: H against the SPAD position on the wall (metres) and time (optical path
  length in metres on the bottom axis, nanoseconds on the top axis), colour bar in H's unit.
- :func:`plot_reconstruction`: the image on metre axes with a colour bar naming its quantity
  and unit, the relay wall, SPADs and laser spot(s) drawn over it, the mirror region behind the
  wall hatched, optionally the true hidden geometry. Signed images (Laplacian / LoG filters,
  the real part of a phasor image) use a diverging colour map centred on zero (zero is the
  middle colour, the limits are ±max|I|); non-negative ones Flatland's "hot" from 0 to max.

Values are shown in absolute units (no normalisation by the maximum): H is the radiance leaving
x_s toward the sensor integrated over the bin (OPL metres), for a laser of unit power
(REFERENCE §2): (W m⁻¹ rad⁻¹)·m / W = rad⁻¹. The backprojection sums H values (the phasor and
Laplacian kernels are dimensionless), so the images share that unit; the LoG kernel (MATLAB's
``fspecial('log')``) adds px⁻². A capture or image whose ``metadata["H_unit"]`` /
``params["value_unit"]`` says otherwise (an imported Flatland download: Flatland's own raw
scale) is labelled with that.

The bare Flatland-style picture (pixel for pixel, no axes) is
:func:`refnlos.io.images.save_image` (``refnlos run`` writes it as ``image_raw.png``).
"""
from __future__ import annotations

import os
from typing import Optional, Union

import numpy as np

from ..io.images import as_image_data
from ._figure import new_axes, save_figure

PathLike = Union[str, os.PathLike]

#: Speed of light, m/s (time axes in ns from OPL metres).
C_M_PER_S = 299_792_458.0
#: Unit of refnlos's H (REFERENCE §2) and of its backprojections.
H_UNIT = "rad⁻¹ for 1 W of laser"
#: Colour maps: non-negative values, signed values (diverging, centred on zero), phase (cyclic).
CMAP_POSITIVE = "hot"
CMAP_SIGNED = "RdBu_r"
CMAP_PHASE = "twilight"
PARTS = ("image", "real", "phase")


def opl_m_to_ns(t_m):
    """OPL metres → nanoseconds (t / c)."""
    return np.asarray(t_m, dtype=np.float64) / C_M_PER_S * 1e9


def ns_to_opl_m(t_ns):
    """Nanoseconds → OPL metres."""
    return np.asarray(t_ns, dtype=np.float64) * 1e-9 * C_M_PER_S


def _tone(tone: str) -> str:
    from ..options import ToneMap

    return ToneMap.canonical(tone, error=ValueError)


def value_norm(values: np.ndarray, tone: str = "linear", *, log_decades: float = 3.0,
               signed: Optional[bool] = None):
    """The matplotlib ``Normalize`` of a picture of ``values``.

    Non-negative values: [0, max] (``linear``), √ (``sqrt``, PowerNorm 0.5) or the top
    ``log_decades`` decades (``log``). Signed values (``signed`` True, or None and a negative
    value present): limits ±max|v| so that 0 maps to 0.5, the centre of a diverging map
    (``linear``; ``sqrt``: sign(v)·√|v|; ``log``: SymLogNorm, linear within max·10^−decades).
    """
    from matplotlib import colors

    tone = _tone(tone)
    if not log_decades > 0:
        raise ValueError(f"log_decades: {log_decades!r} must be positive")
    v = np.asarray(values, dtype=np.float64)
    fin = v[np.isfinite(v)]
    if signed is None:
        signed = bool(fin.size) and float(fin.min()) < 0
    if signed:
        m = float(np.max(np.abs(fin))) if fin.size else 0.0
        m = m if m > 0 else 1.0
        if tone == "sqrt":
            def fwd(x):
                return np.sign(x) * np.sqrt(np.abs(x))

            return colors.FuncNorm((fwd, lambda y: np.sign(y) * y * y), vmin=-m, vmax=m)
        if tone == "log":
            return colors.SymLogNorm(linthresh=m * 10.0 ** (-log_decades), linscale=0.1,
                                     vmin=-m, vmax=m, base=10)
        return colors.Normalize(vmin=-m, vmax=m)
    hi = float(fin.max()) if fin.size else 0.0
    hi = hi if hi > 0 else 1.0
    if tone == "sqrt":
        return colors.PowerNorm(0.5, vmin=0.0, vmax=hi, clip=True)
    if tone == "log":
        return colors.LogNorm(vmin=hi * 10.0 ** (-log_decades), vmax=hi, clip=True)
    return colors.Normalize(vmin=0.0, vmax=hi, clip=False)


def _cmap(name):
    import matplotlib

    try:
        cm = matplotlib.colormaps[name] if isinstance(name, str) else name
    except KeyError:
        raise ValueError(f"cmap: {name!r} is not a matplotlib colormap (try 'hot', 'RdBu_r', "
                         "'inferno', 'twilight')") from None
    return cm.with_extremes(bad="0.5")


def _displayable(values, norm):
    """Values a LogNorm can show (≤ vmin clipped up to vmin, not masked)."""
    from matplotlib import colors

    v = np.asarray(values, dtype=np.float64)
    if isinstance(norm, colors.LogNorm):
        v = np.where(np.isfinite(v), np.maximum(v, norm.vmin), v)
    return v


# --------------------------------------------------------------------------------------------
# H
# --------------------------------------------------------------------------------------------


def spad_axis(capture):
    """(positions (S,), label): the SPADs' y (metres) when they lie on a vertical wall, else
    their distance along the wall from the first SPAD."""
    pts = np.asarray(capture.spad_points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2 or np.ptp(pts[:, 0]) <= 1e-9 * max(1.0, float(np.abs(pts).max())):
        return pts[:, 1].copy(), "SPAD position y (m)"
    t = pts[-1] - pts[0]
    t = t / np.linalg.norm(t)
    return (pts - pts[0]) @ t, "SPAD position along the wall (m)"


def _uniform(pos: np.ndarray) -> bool:
    if len(pos) < 3:
        return True
    d = np.diff(pos)
    return bool(np.all(np.abs(d - d.mean()) <= 1e-6 * max(abs(float(d.mean())), 1e-12)))


def plot_H(capture, ax=None, *, laser_index: int = 0, tone: str = "linear", cmap=None,
           log_decades: float = 3.0, colorbar: bool = True, unit: Optional[str] = None):
    """Draw the measurement H: SPAD position on the wall (metres, vertical) against time
    (horizontal: optical path length in metres on the bottom axis, nanoseconds on the top
    axis), in absolute units (colour bar: H and its unit). Returns the axes.

    Parameters
    ----------
    capture : a :class:`~refnlos.capture.Capture`.
    laser_index : which laser spot of an exhaustive capture to show.
    tone : ``linear``, ``sqrt`` or ``log`` (the top ``log_decades`` decades).
    cmap : colour map (default: "hot"; a diverging map for signed H).
    unit : colour-bar unit (default: ``capture.metadata["H_unit"]`` or :data:`H_UNIT`).
    """
    H = np.asarray(capture.H)
    title = f"H ({capture.mode})"
    if capture.mode == "exhaustive":
        if not 0 <= laser_index < H.shape[0]:
            raise ValueError(f"plot_H: laser_index={laser_index} is outside 0..{H.shape[0] - 1}")
        H = H[laser_index]
        title = f"H, laser spot {laser_index} of {capture.n_lasers}"
    fig, ax = new_axes(ax, figsize=(7.0, 3.8))
    t0 = float(capture.t_start_m)
    t1 = t0 + capture.n_bins * float(capture.delta_t_m)
    pos, ylabel = spad_axis(capture)
    order = np.argsort(pos, kind="stable")
    pos, Hs = pos[order], H[order]
    norm = value_norm(Hs, tone, log_decades=log_decades)
    signed = norm.vmin is not None and norm.vmin < 0
    cm = _cmap(cmap or (CMAP_SIGNED if signed else CMAP_POSITIVE))
    vals = _displayable(Hs, norm)
    if _uniform(pos):
        half = 0.5 * (pos[-1] - pos[0]) / (len(pos) - 1) if len(pos) > 1 else 0.005
        im = ax.imshow(vals, cmap=cm, norm=norm, origin="lower", aspect="auto",
                       interpolation="nearest",
                       extent=(t0, t1, pos[0] - half, pos[-1] + half))
    else:
        mid = 0.5 * (pos[1:] + pos[:-1])
        yedges = np.concatenate([[pos[0] - (mid[0] - pos[0])], mid,
                                 [pos[-1] + (pos[-1] - mid[-1])]])
        xedges = capture.bin_edges_m
        im = ax.pcolormesh(xedges, yedges, vals, cmap=cm, norm=norm, shading="flat")
    ax.set_xlabel("time: optical path length (m)")
    ax.set_ylabel(ylabel)
    sec = ax.secondary_xaxis("top", functions=(opl_m_to_ns, ns_to_opl_m))
    sec.set_xlabel("time (ns)")
    ax.set_title(title + (f", {tone}" if tone != "linear" else ""))
    if colorbar:
        u = unit or (capture.metadata or {}).get("H_unit") or H_UNIT
        _colorbar_ticks(fig.colorbar(im, ax=ax, label=f"H ({u})"), norm)
    return ax


# --------------------------------------------------------------------------------------------
# reconstructions
# --------------------------------------------------------------------------------------------


def _complex_of(recon, d):
    z = getattr(recon, "complex_image", None)
    if z is not None:
        return np.asarray(z)
    if d.phase is not None:
        return np.asarray(d.image, np.float64) * np.exp(1j * np.asarray(d.phase, np.float64))
    return None


def _quantity(d, part: str, unit: Optional[str], h_unit: Optional[str] = None):
    """Colour-bar label: the quantity shown and its unit (``unit``, else the image's
    ``params["value_unit"]``, else the unit of the H it was imaged from, ``h_unit`` or
    refnlos's :data:`H_UNIT`, with px⁻² for the LoG kernel)."""
    filt = (d.filter or "").lower()
    u = unit or d.params.get("value_unit")
    if u is None:
        u = (h_unit or H_UNIT) + (", px⁻²" if filt == "log" else "")
    steady = (d.camera or "") == "steady-state"
    if part == "phase":
        return "phase of I (rad)"
    if part == "real":
        return f"Re I ({u})"
    if filt == "laplacian":
        q = "Laplacian of the backprojection"
    elif filt == "log":
        q = "LoG of the backprojection"
    elif steady:
        q = "I = Σ_gates |Σ_s H_f|"
    elif filt == "phasor":
        q = "|I| = |Σ_s H_f|"
    else:
        q = "I = |Σ_s H|" if filt in ("none", "") else "I"
    return f"{q} ({u})"


def _title(d) -> str:
    parts = [p for p in (d.camera, d.filter) if p]
    title = " / ".join(parts) if parts else "reconstruction"
    wl, sg = d.params.get("wavelength_m"), d.params.get("sigma_m")
    if d.filter == "phasor" and wl is not None and sg is not None:
        title += f" (λ = {100 * float(wl):.3g} cm, σ = {100 * float(sg):.3g} cm)"
    g = d.params.get("gate_time_m")
    if g is not None and (d.camera == "time-gated" or (d.camera == "confocal" and g != 0)):
        title += f", gate t_g = {float(g):.4g} m ({float(opl_m_to_ns(g)):.4g} ns)"
    return title


def plot_reconstruction(recon, ax=None, overlay_scene=None, *, setup=None,
                        tone: str = "linear", cmap=None, log_decades: float = 3.0,
                        colorbar: bool = True, phase: bool = False, part: str = "image",
                        mark_behind_wall: bool = True, legend: bool = True,
                        unit: Optional[str] = None, cax=None):
    """Draw a reconstruction on metre axes (y up) in absolute units. Returns the axes.

    Parameters
    ----------
    recon : a Reconstruction, an :class:`~refnlos.io.images.ImageData` or an (ny, nx) array.
    overlay_scene : a Scene whose true hidden geometry is drawn on top (thin cyan lines); when
        ``setup`` is None its relay wall, SPADs and laser spot are drawn too.
    setup : what the capture was taken with (a Scene, a Capture or a
        :class:`~refnlos.plot.setup.Setup`): the relay wall, SPADs and laser spot(s) are drawn,
        and the region behind the wall is hatched (``mark_behind_wall``).
    tone : ``linear``, ``sqrt`` or ``log`` (top ``log_decades`` decades).
    cmap : colour map (default: "hot" for non-negative images, the diverging "RdBu_r" with 0
        at its centre for signed ones, "twilight" for the phase).
    part : ``image`` (the image as stored: |I| for the phasor / none filters, the signed
        image for Laplacian / LoG), ``real`` (Re I of a complex phasor image; signed) or
        ``phase``. ``phase=True`` is ``part="phase"``.
    unit : colour-bar unit (default: ``params["value_unit"]``, the capture's
        ``metadata["H_unit"]`` when ``setup`` is a capture, or :data:`H_UNIT`).
    cax : axes for the colour bar (default: space taken from ``ax``).
    """
    from .setup import draw_behind_wall, draw_geometry, draw_setup, setup_of

    d = as_image_data(recon, "recon")
    if phase:
        part = "phase"
    if part not in PARTS:
        raise ValueError(f"plot_reconstruction: part={part!r} is not one of {', '.join(PARTS)}")
    fig, ax = new_axes(ax, figsize=(7.6, 4.2))
    extent = d.extent
    flip = d.y_m is not None and len(d.y_m) > 1 and d.y_m[-1] < d.y_m[0]
    if part == "phase":
        if d.phase is None:
            raise ValueError("plot_reconstruction: phase=True but this reconstruction has no "
                             "phase")
        from matplotlib import colors

        vals = np.asarray(d.phase, np.float64)
        norm = colors.Normalize(vmin=-np.pi, vmax=np.pi)
        cm = _cmap(cmap or CMAP_PHASE)
    else:
        if part == "real":
            z = _complex_of(recon, d)
            vals = np.real(z) if z is not None else np.asarray(d.image, np.float64)
            norm = value_norm(vals, tone, log_decades=log_decades, signed=True)
        else:
            vals = np.asarray(d.image, np.float64)
            norm = value_norm(vals, tone, log_decades=log_decades)
        signed = norm.vmin is not None and norm.vmin < 0
        cm = _cmap(cmap or (CMAP_SIGNED if signed else CMAP_POSITIVE))
        vals = _displayable(vals, norm)
    if flip:
        vals = vals[::-1]
        extent = (extent[0], extent[1], extent[3], extent[2])
    im = ax.imshow(vals, origin="lower", extent=extent, interpolation="nearest",
                   aspect="equal" if d.x_m is not None else "auto", cmap=cm, norm=norm,
                   zorder=1)
    xlim = (min(extent[0], extent[1]), max(extent[0], extent[1]))
    ylim = (min(extent[2], extent[3]), max(extent[2], extent[3]))
    st = setup_of(setup if setup is not None else overlay_scene)
    h_unit = getattr(st, "H_unit", None)
    if d.x_m is not None:
        if st is not None and mark_behind_wall:
            draw_behind_wall(ax, st, (*xlim, *ylim))
        if overlay_scene is not None:
            draw_geometry(ax, overlay_scene)
        if st is not None:
            draw_setup(ax, st)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    ax.set_title(_title(d))
    if legend and d.x_m is not None and (st is not None or overlay_scene is not None):
        ax.legend(loc="lower left", fontsize=6, framealpha=0.75, handlelength=1.5)
    if colorbar:
        if cax is not None:
            cb = fig.colorbar(im, cax=cax, label=_quantity(d, part, unit, h_unit))
        else:
            cb = fig.colorbar(im, ax=ax, label=_quantity(d, part, unit, h_unit), shrink=0.9)
        _colorbar_ticks(cb, norm)
    return ax


def _colorbar_ticks(cb, norm) -> None:
    """Ticks inside [vmin, vmax] for the √ norms (matplotlib's own run past vmax there)."""
    from matplotlib import colors, ticker

    if isinstance(norm, (colors.PowerNorm, colors.FuncNorm)):
        t = ticker.MaxNLocator(nbins=6).tick_values(norm.vmin, norm.vmax)
        span = norm.vmax - norm.vmin
        cb.set_ticks(t[(t >= norm.vmin - 1e-12 * span) & (t <= norm.vmax + 1e-12 * span)])


def save_H_png(capture, path: PathLike, *, dpi: int = 150, **kwargs) -> None:
    """:func:`plot_H` into a new figure saved atomically to ``path``."""
    fig, ax = new_axes(None, figsize=(7.0, 3.8))
    plot_H(capture, ax, **kwargs)
    save_figure(fig, path, dpi=dpi)


def figure_layout(extent, *, axes_height_in: float = 3.2):
    """(figsize, axes rect, colour-bar rect) in inches / figure fractions for an image of
    ``extent`` (x0, x1, y0, y1) at equal aspect: fixed margins, no layout engine (a
    constrained layout cost ~0.13 s of every figure). The axes box has the image's aspect."""
    x0, x1, y0, y1 = (float(v) for v in extent)
    r = abs(x1 - x0) / abs(y1 - y0) if y1 != y0 else 1.0
    h = axes_height_in
    w = r * h
    if w > 8.0:
        w, h = 8.0, 8.0 / r
    elif w < 2.6:
        w, h = 2.6, 2.6 / r if r > 0 else axes_height_in
    left, right_bar, gap, bar, bottom, top = 0.75, 0.8, 0.12, 0.15, 0.55, 0.4
    W = left + w + gap + bar + right_bar
    Hh = bottom + h + top
    ax_rect = (left / W, bottom / Hh, w / W, h / Hh)
    cb_rect = ((left + w + gap) / W, bottom / Hh, bar / W, h / Hh)
    return (W, Hh), ax_rect, cb_rect


def reconstruction_figure(recon, *, overlay_scene=None, setup=None, **kwargs):
    """A new headless figure holding :func:`plot_reconstruction` (returns the Figure), laid
    out by :func:`figure_layout`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d = as_image_data(recon, "recon")
    figsize, ax_rect, cb_rect = figure_layout(d.extent)
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    ax = fig.add_axes(ax_rect)
    cax = fig.add_axes(cb_rect) if kwargs.get("colorbar", True) else None
    plot_reconstruction(recon, ax, overlay_scene, setup=setup, cax=cax, **kwargs)
    return fig


def save_reconstruction_png(recon, path: PathLike, *, overlay_scene=None, setup=None,
                            dpi: int = 150, **kwargs) -> None:
    """:func:`plot_reconstruction` (axes, colour bar, set-up) saved atomically to ``path``.
    For the bare pixel-exact picture use :func:`refnlos.io.images.save_image`."""
    fig = reconstruction_figure(recon, overlay_scene=overlay_scene, setup=setup, **kwargs)
    save_figure(fig, path, dpi=dpi)


__all__ = ["plot_H", "plot_reconstruction", "save_H_png", "save_reconstruction_png",
           "reconstruction_figure", "figure_layout", "value_norm", "spad_axis", "opl_m_to_ns", "ns_to_opl_m",
           "H_UNIT", "CMAP_POSITIVE", "CMAP_SIGNED", "CMAP_PHASE"]

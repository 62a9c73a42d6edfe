"""Figures of the validation report (matplotlib, Agg canvas, no pyplot state).

Every function writes one modest PNG (dpi 80) into the report folder and returns its file name,
which goes into :attr:`validation.report.CaseResult.figures`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from refnlos.plot._figure import save_figure

DPI = 80


def _figure(nrows, ncols, figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _fname(name: str, suffix: str) -> str:
    return name.replace("/", "_").replace(" ", "_") + suffix + ".png"


def _time_window(*Hs, pad=20):
    """Bin range [lo, hi) holding the non-zero part of the histograms (plus a margin)."""
    nz = np.zeros(Hs[0].shape[-1], bool)
    for H in Hs:
        nz |= np.abs(H).reshape(-1, H.shape[-1]).max(axis=0) > 0
    idx = np.nonzero(nz)[0]
    if len(idx) == 0:
        return 0, Hs[0].shape[-1]
    return max(0, idx[0] - pad), min(len(nz), idx[-1] + pad + 1)


def compare_H(out: Path, name: str, H_ref: np.ndarray, H_est: np.ndarray, *, delta_t_m: float,
              t_start_m: float = 0.0, steady_ref: Optional[np.ndarray] = None,
              steady_est: Optional[np.ndarray] = None, steady_se: Optional[np.ndarray] = None,
              ref_label: str = "analytic", est_label: str = "refnlos") -> str:
    """H images side by side (reference, refnlos, residual), per-SPAD time-integrated values with
    their standard errors, and the time curves of three SPADs. ``H_*`` are (n_spads, n_bins)."""
    H_ref = np.asarray(H_ref, float)
    H_est = np.asarray(H_est, float)
    lo, hi = _time_window(H_ref, H_est)
    t = t_start_m + delta_t_m * (np.arange(lo, hi) + 0.5)
    fig, ax = _figure(1, 5, (17, 3.4))
    vmax = max(H_ref[:, lo:hi].max(), 1e-300)
    ext = (t[0], t[-1], H_ref.shape[0] - 0.5, -0.5)
    for a, H, title in ((ax[0, 0], H_ref, ref_label), (ax[0, 1], H_est, est_label)):
        im = a.imshow(H[:, lo:hi], aspect="auto", cmap="hot", vmin=0, vmax=vmax, extent=ext,
                      interpolation="nearest")
        a.set_title(f"H, {title}")
        a.set_xlabel("t (OPL m)")
        a.set_ylabel("SPAD")
    fig.colorbar(im, ax=ax[0, 1])
    res = (H_est - H_ref)[:, lo:hi]
    rmax = max(np.abs(res).max(), 1e-300)
    im = ax[0, 2].imshow(res, aspect="auto", cmap="RdBu_r", vmin=-rmax, vmax=rmax, extent=ext,
                         interpolation="nearest")
    ax[0, 2].set_title(f"residual ({est_label} − {ref_label})")
    ax[0, 2].set_xlabel("t (OPL m)")
    fig.colorbar(im, ax=ax[0, 2])
    s_ref = H_ref.sum(-1) if steady_ref is None else steady_ref
    s_est = H_est.sum(-1) if steady_est is None else steady_est
    spad = np.arange(len(s_ref))
    a = ax[0, 3]
    a.plot(spad, s_ref, "k-", label=ref_label)
    if steady_se is not None:
        a.errorbar(spad, s_est, yerr=3 * np.asarray(steady_se), fmt=".", color="C1",
                   label=f"{est_label} ±3 SE")
    else:
        a.plot(spad, s_est, ".", color="C1", label=est_label)
    a.set_title("time-integrated H per SPAD")
    a.set_xlabel("SPAD")
    a.legend(fontsize=7)
    a = ax[0, 4]
    peak = int(np.argmax(s_ref))
    for k, s in enumerate(sorted({0, peak, len(s_ref) - 1})):
        a.plot(t, H_ref[s, lo:hi], "-", color=f"C{k}", lw=1, label=f"{ref_label} s={s}")
        a.plot(t, H_est[s, lo:hi], ".", color=f"C{k}", ms=2, label=f"{est_label} s={s}")
    a.set_title("H(t) of three SPADs")
    a.set_xlabel("t (OPL m)")
    a.legend(fontsize=6)
    fig.suptitle(name)
    fn = _fname(name, "")
    save_figure(fig, Path(out) / fn, dpi=DPI)
    return fn


def steady_compare(out: Path, name: str, ref: np.ndarray, ref_se: Optional[np.ndarray],
                   est: np.ndarray, est_se: Optional[np.ndarray], *, ref_label: str,
                   est_label: str) -> str:
    """Per-SPAD time-integrated H of two estimates and their relative difference (±3 SE)."""
    fig, ax = _figure(1, 2, (10, 3.4))
    spad = np.arange(len(ref))
    kw = dict(fmt=".", capsize=0)
    ax[0, 0].errorbar(spad, ref, yerr=None if ref_se is None else 3 * ref_se, label=ref_label,
                      **kw)
    ax[0, 0].errorbar(spad + 0.15, est, yerr=None if est_se is None else 3 * est_se,
                      label=est_label, **kw)
    ax[0, 0].set_xlabel("SPAD")
    ax[0, 0].set_title("time-integrated H (refnlos units)")
    ax[0, 0].legend(fontsize=7)
    rel = est / ref - 1
    se = np.sqrt((0 if est_se is None else est_se) ** 2 + (0 if ref_se is None else ref_se) ** 2)
    ax[0, 1].errorbar(spad, 100 * rel, yerr=300 * se / np.abs(ref), fmt=".")
    ax[0, 1].axhline(0, color="k", lw=0.5)
    ax[0, 1].set_xlabel("SPAD")
    ax[0, 1].set_ylabel("%")
    ax[0, 1].set_title(f"{est_label} / {ref_label} − 1 (±3 SE)")
    fig.suptitle(name)
    fn = _fname(name, "")
    save_figure(fig, Path(out) / fn, dpi=DPI)
    return fn


def convergence(out: Path, name: str, curves: Dict[str, tuple]) -> str:
    """Log-log relative error vs N with fitted slopes and the N^-1/2 guide.

    ``curves[label] = (N, err, slope, slope_se)``."""
    fig, ax = _figure(1, 1, (6, 4.2))
    a = ax[0, 0]
    for k, (label, (N, err, slope, se)) in enumerate(curves.items()):
        N, err = np.asarray(N, float), np.asarray(err, float)
        a.loglog(N, err, "o", color=f"C{k}", label=f"{label}: slope {slope:.3f} ± {se:.3f}")
        c = np.exp(np.mean(np.log(err) + 0.5 * np.log(N)))
        a.loglog(N, c * N ** -0.5, "--", color=f"C{k}", lw=0.8)
    a.set_xlabel("light paths N")
    a.set_ylabel("relative L2 error of H")
    a.set_title("convergence (dashed: N^-1/2 guides)")
    a.legend(fontsize=7)
    fn = _fname(name, "")
    save_figure(fig, Path(out) / fn, dpi=DPI)
    return fn


def images(out: Path, name: str, imgs: Sequence[np.ndarray], titles: Sequence[str],
           extent=None) -> str:
    """Reconstructions side by side, each normalised by its maximum (colormap ``hot``)."""
    fig, ax = _figure(1, len(imgs), (3.6 * len(imgs), 3.4))
    for a, im, title in zip(ax[0], imgs, titles):
        im = np.asarray(im, float)
        a.imshow(im / max(im.max(), 1e-300), origin="lower", cmap="hot", extent=extent,
                 aspect="equal")
        a.set_title(title, fontsize=9)
    fig.suptitle(name)
    fn = _fname(name, "")
    save_figure(fig, Path(out) / fn, dpi=DPI)
    return fn


def table(out: Path, name: str, header: Sequence[str], rows: Sequence[Sequence[str]],
          title: str = "") -> str:
    """A table as a figure."""
    fig, ax = _figure(1, 1, (1.6 * len(header), 0.32 * (len(rows) + 2) + 0.4))
    a = ax[0, 0]
    a.axis("off")
    tb = a.table(cellText=[list(r) for r in rows], colLabels=list(header), loc="center")
    tb.auto_set_font_size(False)
    tb.set_fontsize(8)
    tb.scale(1, 1.2)
    a.set_title(title or name, fontsize=9)
    fn = _fname(name, "")
    save_figure(fig, Path(out) / fn, dpi=DPI)
    return fn

"""Validation group ``tal/``: refnlos captures through tal (y-tal) and back.

A refnlos capture (connect estimator) is written with :func:`refnlos.io.hdf5.write_capture`,
read with ``tal.io.read_capture`` and reconstructed with ``tal.reconstruct.bp`` (unfiltered),
``fbp`` (tal's ``pf`` filter, then bp) and ``pf_dev`` (tal's phasor-field RSD), and with
:func:`refnlos.imaging.reconstruct` on the same voxels (z = 0 plane), the confocal camera
(tal's CONFOCAL_TIME_GATED), ``nearest`` time interpolation (tal's bin lookup).

Metrics (deterministic comparisons of two imaging codes on the same data, not statistical: k
is not applicable), two per algorithm:

- ``tal/<mode>/<algo>``: the Pearson correlation of the two magnitude images over all voxels,
  pass ≥ 0.99 (invariant to scale and offset: a shape check);
- ``tal/<mode>/<algo>/maxnorm``: max over voxels of |I/max I − I_tal/max I_tal|, each image
  divided by its own maximum only (no fitted scale or offset: tal normalises its phasor kernel
  by the envelope sum, refnlos does not, and max-normalisation removes exactly that). Tolerance:
  the time-lookup discretisation scale of the same capture, the max-normalised difference
  between refnlos's own ``nearest`` and ``linear`` time interpolation (two valid bin lookups
  of one algorithm; a tie rounded to the other bin changes a voxel by that order), floored at
  1e-5 (float32). For pf_dev (tal's RSD propagator against refnlos's phasor backprojection, two
  different discretisations of the phasor-field integral) the tolerance is the phasor pulse's
  own scale: the same lookup scale computed for the phasor-filtered reconstruction.
tal 0.20's pf_dev refuses confocal captures ("does not support confocal or custom captures")
and fails on captures with t_accounts_first_and_last_bounces = True and several SPADs, so it is
run on the single capture rendered without the first and last legs.

**tal's pf_dev reads H one bin late** (found for #35, measured on the quick capture; an emulation
of its kernel reproduces pf_dev to 2.5e-6 of the maximum). Bin n of a tal capture covers
[t_start + nΔt, t_start + (n + 1)Δt) (tal's own bp reads it with floor, as refnlos's ``nearest``
does: they agree to 1.7e-7). pf_dev instead takes sample n at the bin's *start*, t_start + nΔt
(half a bin before its centre), and its kernel ``fftshift(K)`` of even length nf (1980 here)
centres the Gaussian envelope at (nf − 1)/2, another half sample off the carrier's origin: its
image at gate 0 is refnlos's at gate t_g = +Δt. Each half bin alone moves the max-normalised image
by 1.8 % of its maximum (the exact phasor sum with samples at bin starts vs centres); both
together are the 4.1 % that failed this check before (0.0406 > 0.0181 on the quick capture; 0.0388
> 0.0209 in the full report). So pf_dev is compared with refnlos's phasor backprojection at
``gate_time_m = TAL_PF_DEV_LAG_BINS·Δt`` and ``linear`` interpolation (pf_dev's RSD phase
e^{i2πfd} is exact in d, a band-limited reading, not a bin lookup): they then agree to 0.47 %,
the rest being pf_dev's truncated frequency window (mean ± 3 of its σ_idx: 0.23 % against the
untruncated sum). The unaligned difference stays in the case's notes.
"""
from __future__ import annotations

import importlib.util
import tempfile
import time
from pathlib import Path

import numpy as np

from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray

from . import plots
from .report import CaseResult
from .suite import case

CORR_MIN = 0.99
EXTENT = (-0.3, 0.9, -0.6, 0.6)
WAVELENGTH_M = 0.06
SIGMA_M = 0.06


def _scene(n_spads):
    return Scene(name="tal-two-segments",
                 objects=(Segment((0.2, 0.35), (0.35, 0.05)), Segment((0.55, -0.1),
                                                                     (0.5, -0.4))),
                 spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(bounce_min=3, bounce_max=3, delta_t_m=0.003,
                                         n_bins=1500))


def _tal_volume(rec):
    X, Y = np.meshgrid(rec.x_m, rec.y_m, indexing="xy")
    return np.stack([X, Y, np.zeros_like(X)], -1).reshape(-1, 3).astype(np.float32)


def _as_image(out, shape):
    out = np.abs(np.asarray(out))
    n = shape[0] * shape[1]
    if out.size != n:  # all gates: take t_g = 0
        out = out.reshape(-1, n)[0]
    return out.reshape(shape)


MAXNORM_FLOOR = 1e-5

#: tal 0.20 pf_dev's time lag in bins: half a bin from sampling bins at their start, half a bin
#: from the fftshift of its even-length phasor kernel (module docs)
TAL_PF_DEV_LAG_BINS = 1.0


def _maxnorm_diff(a, b) -> float:
    """max |a / max a − b / max b| over voxels (each magnitude image by its own maximum)."""
    a, b = np.abs(np.asarray(a, float)), np.abs(np.asarray(b, float))
    return float(np.max(np.abs(a / a.max() - b / b.max())))


def _corr(a, b):
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


@case("tal/reconstruct")
def tal_reconstruct(full: bool, out: Path):
    if importlib.util.find_spec("tal") is None:
        return [CaseResult("tal/reconstruct", "tal", "-", float("nan"), 0.0,
                           error="tal (y-tal) not installed")]
    import tal
    import tal.reconstruct.bp as bp
    import tal.reconstruct.fbp as fbp
    import tal.reconstruct.pf_dev as pf_dev
    from tal.enums import CameraSystem, VolumeFormat

    from refnlos.imaging import reconstruct
    from refnlos.io.hdf5 import write_capture
    from refnlos.transport import render

    try:  # tal logs at INFO by default
        tal.set_log_level(tal.LogLevel.WARNING)
    except Exception:  # pragma: no cover - older tal
        pass
    res_xy = (48, 48) if full else (32, 32)
    results = []
    for mode in (("single", "confocal") if full else ("single",)):
        t0 = time.perf_counter()
        sc = _scene(64 if mode == "single" else 32)
        n = (1_000_000 if mode == "single" else 100_000) if full else 200_000
        cap = render(sc, samples=n, seed=7, estimator="connect", mode=mode)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "capture.hdf5"
            write_capture(path, cap)
            data = tal.io.read_capture(str(path))
        t_render = time.perf_counter() - t0
        kw = dict(resolution=res_xy, extent=EXTENT, camera="confocal", interpolation="nearest")
        pairs = {}
        rec = reconstruct(cap, filter="none", **kw)
        vol = _tal_volume(rec)
        shape = rec.image.shape
        common = dict(volume_xyz=vol, volume_format=VolumeFormat.N_3,
                      camera_system=CameraSystem.CONFOCAL_TIME_GATED, progress=False)
        pairs["bp"] = (rec.image, lambda: bp.solve(data, **common),
                       "filter none")
        rec_pf = reconstruct(cap, filter="phasor", wavelength_m=WAVELENGTH_M, sigma_m=SIGMA_M,
                             **kw)
        pairs["fbp"] = (rec_pf.image,
                        lambda: fbp.solve(data, wl_mean=WAVELENGTH_M, wl_sigma=SIGMA_M, **common),
                        f"phasor λ = σ = {WAVELENGTH_M} m")
        # tal 0.20 pf_dev fails on captures with t_accounts_first_and_last_bounces = True and
        # several SPADs (np.isclose on the per-SPAD offset array in fft_and_compensate_014):
        # give it the same scene rendered without the first and last legs.
        sc0 = sc.with_capture(first_and_last=False)
        cap0 = render(sc0, samples=n, seed=7, estimator="connect", mode=mode)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "capture0.hdf5"
            write_capture(path, cap0)
            data0 = tal.io.read_capture(str(path))
        rec_pf0 = reconstruct(cap0, filter="phasor", wavelength_m=WAVELENGTH_M,
                              sigma_m=SIGMA_M, **kw)
        # pf_dev's own time convention (one bin late, module docs), read band-limited (linear)
        lag_m = TAL_PF_DEV_LAG_BINS * float(cap0.delta_t_m)
        rec_pf0_tal = reconstruct(cap0, filter="phasor", wavelength_m=WAVELENGTH_M,
                                  sigma_m=SIGMA_M, **dict(kw, interpolation="linear"),
                                  gate_time_m=lag_m)
        pf_kw = dict(common)
        pf_kw.update(nt=int(data0.H.shape[0]),
                     compensate_invsq=bool(float(data0.t_start) != 0.0))
        pairs["pf_dev"] = (rec_pf0_tal.image,
                           lambda: pf_dev.solve(data0, wl_mean=WAVELENGTH_M, wl_sigma=SIGMA_M,
                                                **pf_kw),
                           f"phasor λ = σ = {WAVELENGTH_M} m, capture without first/last legs (tal "
                           "pf_dev defect, see the module docs); tal RSD vs refnlos phasor BP "
                           f"read linearly at tal's time convention (t_g = +{lag_m:g} m, one bin)")
        if mode == "confocal":  # tal 0.20: "pf_dev does not support confocal captures"
            del pairs["pf_dev"]
        # the time-lookup discretisation scale of each algorithm: refnlos nearest vs linear
        kw_lin = dict(kw, interpolation="linear")
        lookup = {"bp": _maxnorm_diff(rec.image, reconstruct(cap, filter="none",
                                                             **kw_lin).image),
                  "fbp": _maxnorm_diff(rec_pf.image, reconstruct(
                      cap, filter="phasor", wavelength_m=WAVELENGTH_M, sigma_m=SIGMA_M,
                      **kw_lin).image),
                  "pf_dev": _maxnorm_diff(rec_pf0.image, reconstruct(
                      cap0, filter="phasor", wavelength_m=WAVELENGTH_M, sigma_m=SIGMA_M,
                      **kw_lin).image)}
        for algo, (img, run, what) in pairs.items():
            name = f"tal/{mode}/{algo}"
            t1 = time.perf_counter()
            try:
                ref = _as_image(run(), shape)
            except Exception as e:  # a tal failure is reported, not hidden
                results.append(CaseResult(name, f"tal.reconstruct.{algo}", "Pearson corr.",
                                          float("nan"), CORR_MIN, higher_is_better=True,
                                          error=f"{type(e).__name__}: {e}"))
                continue
            c = _corr(img, ref)
            dmax = _maxnorm_diff(img, ref)
            unaligned = ""
            if algo == "pf_dev":
                unaligned = (f" Without the one-bin lag (refnlos nearest at t_g = 0) the "
                             f"difference is {_maxnorm_diff(rec_pf0.image, ref):.2e}.")
            tol_max = max(lookup[algo], MAXNORM_FLOOR)
            fig = plots.images(out, name, [img, ref], [f"refnlos ({what})",
                                                       f"tal.reconstruct.{algo}"],
                               extent=EXTENT)
            results.append(CaseResult(
                name, f"tal.reconstruct.{algo}", "Pearson correlation of |I| (scale-free)", c,
                CORR_MIN, higher_is_better=True,
                seconds=time.perf_counter() - t1 + t_render / len(pairs), figures=[fig],
                notes=(f"{mode} capture of two segments, {len(cap.spad_points)} SPADs, 3 mm "
                       f"bins × {cap.H.shape[-1]}, connect {n:.2g} paths; HDF5 round trip "
                       f"refnlos → tal; {res_xy[0]}×{res_xy[1]} voxels over {EXTENT}; refnlos "
                       f"confocal camera, {what}, nearest interpolation. Max-normalised images "
                       f"differ by at most {dmax:.2e}.")))
            results.append(CaseResult(
                f"{name}/maxnorm", f"tal.reconstruct.{algo}",
                "max |I/max I − I_tal/max I_tal| (no fitted scale; tol = refnlos nearest vs "
                "linear lookup)", dmax, tol_max, seconds=0.0,
                notes=(f"Tolerance {tol_max:.2e}: max-normalised difference of refnlos's own "
                       f"nearest and linear time interpolation of the same capture "
                       f"({lookup[algo]:.2e}; floor {MAXNORM_FLOOR:g}). Before this check only "
                       "the scale-free correlation was gated." + unaligned)))
    return results

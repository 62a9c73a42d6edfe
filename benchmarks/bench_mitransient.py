"""refnlos versus mitransient on an all-Lambertian scene (Flatland's Line, one diffuse segment,
bounce window [3, 3], 64 SPADs × 3333 bins).

Both simulate the same z-invariant 3D scene (REFERENCE §7): refnlos with
``render(..., extruded=True)`` (per-segment line-source delays; falls back to the flatland render
when the engine has no extruded mode, whose steady state is the same), mitransient through
``validation.extruded_mitsuba.render_extruded`` (20 m tall extrusion, ``transient_path``,
``max_depth = 3``) at increasing samples per SPAD.

- **Steady state** (time-integrated H per SPAD): reference = the analytic third bounce
  (``third_bounce_steady``; for mitransient the finite-height version
  ``third_bounce_steady_finite_height``, so neither curve carries a bias). refnlos's curve is
  the flatland render, whose time integral is the z-invariant 3D steady state exactly (the
  extruded transient has a heavy delay tail, ∝ τ⁻⁴, part of which leaves the 10 m window).
- **Transient** H[s, t] (only with the extruded mode): reference = one long refnlos extruded
  render; its own error, from two independent halves, is recorded as ``ref_error`` and removed
  in quadrature from the measured errors (``transient_error``; raw values are kept).

Times are wall-clock per call (after a warm-up call that compiles the kernels); each point is the
median over REPEATS seeds (5 while a call takes < 0.5 s). "time to 1 % / 5 %" interpolates the curves (log-log).
"""
import time

import numpy as np
import pytest

import refnlos
from _common import (REPEATS, SMOKE, interp_time_to, median, rel_l2, reps_for, scene, shrink,
                     size, with_capture)

HALF_HEIGHT_M = 10.0
TIME_CAP_S = size(8.0, 0.05)        # stop a curve once one call takes longer than this
R_N0, R_NMAX = size(250, 200), size(250 * 4**9, 800)
M_SPP0, M_SPPMAX = size(256, 16), size(1 << 20, 32)
REF_PATHS = size(20_000_000, 2_000)
STOP = size(0.003, 10.0)


def _scene():
    sc = with_capture(scene("line"), bounce_min=3, bounce_max=3)
    return shrink(sc)


def _has_extruded(sc) -> bool:
    try:
        refnlos.render(sc, samples=10, estimator="connect", threads=2, extruded=True)
        return True
    except TypeError:
        return False


def _curve(fn, n0, nmax, key):
    """Error/time points of ``fn(n, seed) -> {error name: value}`` for n = n0·4^k, until the
    ``key`` error is below STOP or one call takes longer than TIME_CAP_S."""
    pts = []
    n = n0
    while n <= nmax:
        errs, times = {}, []
        for rep in range(reps_for(pts[-1]["time_s"] if pts else None)):
            t0 = time.perf_counter()
            e = fn(n, 2000 + rep)
            times.append(time.perf_counter() - t0)
            for k, v in e.items():
                errs.setdefault(k, []).append(v)
        p = dict(samples=n, time_s=median(times), times=times)
        for k, v in errs.items():
            p[k] = median(v)
            p[k + "_runs"] = v
        pts.append(p)
        if p[key] < STOP or p["time_s"] > TIME_CAP_S:
            break
        n *= 4
    return pts


def test_refnlos_vs_mitransient(record):
    pytest.importorskip("mitsuba")
    from validation import analytic
    from validation import extruded_mitsuba as em

    sc = _scene()
    ref_steady = analytic.third_bounce_steady(sc)
    ref_steady_fh = em.third_bounce_steady_finite_height(sc, HALF_HEIGHT_M)
    extruded = _has_extruded(sc)

    ref_H, ref_err = None, None
    if extruded:
        half = REF_PATHS // 2
        a = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=77,
                           extruded=True).H.astype(np.float64)
        b = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=78,
                           extruded=True).H.astype(np.float64)
        ref_H = 0.5 * (a + b)
        ref_err = float(np.linalg.norm(a - b) / (2 * np.linalg.norm(ref_H)))

    def corrected(e):
        """Error against the true H: the reference's own (independent) error removed in
        quadrature, E|H − ref|² = |H − H*|² + |ref − H*|²."""
        return float(np.sqrt(max(e * e - ref_err * ref_err, 0.0)))

    # steady state: the flatland render (its time integral is the 3D steady state exactly,
    # REFERENCE §7; the extruded transient's heavy delay tail leaves the 10 m window)
    def refnlos_steady(n, seed):
        H = refnlos.render(sc, samples=n, estimator="connect", threads=2, seed=seed).H
        return {"steady_error": rel_l2(H.sum(-1), ref_steady)}

    def refnlos_transient(n, seed):
        H = refnlos.render(sc, samples=n, estimator="connect", threads=2, seed=seed,
                           extruded=True).H
        e = rel_l2(H, ref_H)
        return {"transient_error_raw": e, "transient_error": corrected(e)}

    def mitsuba_fn(spp, seed):
        tr, st = em.render_extruded(sc, spp=spp, seed=seed, return_steady=True, max_depth=3,
                                    half_height_m=HALF_HEIGHT_M)
        out = {"steady_error": rel_l2(st, ref_steady_fh)}
        if ref_H is not None:
            e = rel_l2(tr, ref_H)
            out.update(transient_error_raw=e, transient_error=corrected(e))
        return out

    refnlos_steady(R_N0, 1)       # compile
    mitsuba_fn(M_SPP0, 1)         # compile / load plugins
    curves = {"refnlos_steady": _curve(refnlos_steady, R_N0, R_NMAX, "steady_error")}
    if extruded:
        refnlos_transient(R_N0, 1)
        curves["refnlos_transient"] = _curve(refnlos_transient, 4 * R_N0, R_NMAX,
                                             "transient_error")
    curves["mitransient"] = _curve(mitsuba_fn, M_SPP0, M_SPPMAX, "steady_error")

    summary = {}
    for quantity in ("steady", "transient"):
        rc = curves.get(f"refnlos_{quantity}")
        if rc is None:
            continue
        ek = f"{quantity}_error"
        mc = [p for p in curves["mitransient"] if p.get(ek) is not None]
        for target in (0.05, 0.01):
            tr = interp_time_to([p[ek] for p in rc], [p["time_s"] for p in rc], target)
            tm = interp_time_to([p[ek] for p in mc], [p["time_s"] for p in mc], target)
            summary[f"{quantity}@{target:g}"] = dict(
                refnlos_s=tr, mitransient_s=tm,
                ratio=(tm / tr) if (tr and tm) else None,
                mitransient_extrapolated_s=_extrapolate([p[ek] for p in mc],
                                                        [p["time_s"] for p in mc], target),
                refnlos_extrapolated_s=_extrapolate([p[ek] for p in rc],
                                                    [p["time_s"] for p in rc], target))
    record.update(kind="mitransient", scene=sc.name, extruded=extruded, runs=REPEATS,
                  runs_short=reps_for(None), half_height_m=HALF_HEIGHT_M,
                  ref_paths=REF_PATHS if extruded else None, ref_error=ref_err,
                  curves=curves, summary=summary, n_spads=sc.spads.count,
                  n_bins=sc.capture.n_bins)
    assert all(curves.values())
    if not SMOKE:
        for c in curves.values():
            k = "transient_error" if "transient_error" in c[0] and "steady_error" not in c[0] \
                else "steady_error"
            assert c[-1][k] < c[0][k]


def _extrapolate(errors, times, target):
    """Time to ``target`` from an error ∝ time^(-1/2) fit through the last point (only used
    when the curve itself does not reach ``target``)."""
    if not errors or min(errors) <= target:
        return None
    return float(times[-1] * (errors[-1] / target) ** 2)

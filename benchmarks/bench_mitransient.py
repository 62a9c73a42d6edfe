"""refnlos versus mitransient on an all-Lambertian scene (Flatland's Line, one diffuse segment,
bounce window [3, 3], 64 SPADs × 3333 bins).

Both simulate the same z-invariant 3D scene (REFERENCE §7): refnlos with
``render(..., extruded=True)`` (per-segment line-source delays; falls back to the flatland render
when the engine has no extruded mode, whose steady state is the same), mitransient through
``validation.extruded_mitsuba.render_extruded`` (20 m tall extrusion, ``transient_path``,
``max_depth = 3``) at increasing samples per SPAD.

- **Steady state** (time-integrated H per SPAD): reference = the analytic third bounce
  (``third_bounce_steady``; for mitransient the finite-height version
  ``third_bounce_steady_finite_height``, so neither curve carries a bias).
- **Transient** H[s, t] (only with the extruded mode): reference = one long refnlos extruded
  render (its own error, from two independent halves, is recorded as ``ref_error``).

Times are wall-clock per call (after a warm-up call that compiles the kernels); each point is the
median over REPEATS seeds. "time to 1 % / 5 %" interpolates the curves (log-log).
"""
import time

import numpy as np
import pytest

import refnlos
from _common import (REPEATS, SMOKE, interp_time_to, median, rel_l2, scene, shrink, size,
                     with_capture)

HALF_HEIGHT_M = 10.0
TIME_CAP_S = size(20.0, 0.05)       # stop a curve once one call takes longer than this
R_N0, R_NMAX = size(1_000, 200), size(10_000_000, 800)
M_SPP0, M_SPPMAX = size(1024, 16), size(1 << 20, 32)
REF_PATHS = size(20_000_000, 2_000)


def _scene():
    sc = with_capture(scene("line"), bounce_min=3, bounce_max=3)
    return shrink(sc)


def _has_extruded(sc) -> bool:
    try:
        refnlos.render(sc, samples=10, estimator="connect", threads=2, extruded=True)
        return True
    except TypeError:
        return False


def _curve(fn, n0, nmax, stop_error, key="steady"):
    pts = []
    n = n0
    while n <= nmax:
        errs, trans, times = [], [], []
        for rep in range(REPEATS):
            t0 = time.perf_counter()
            e_s, e_t = fn(n, 2000 + rep)
            times.append(time.perf_counter() - t0)
            errs.append(e_s)
            trans.append(e_t)
        p = dict(samples=n, time_s=median(times), steady_error=median(errs),
                 transient_error=None if trans[0] is None else median(trans), times=times,
                 steady_errors=errs)
        pts.append(p)
        last = p["transient_error"] if key == "transient" else p["steady_error"]
        if last < stop_error or p["time_s"] > TIME_CAP_S:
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
    kw = dict(extruded=True) if extruded else {}

    ref_H, ref_err = None, None
    if extruded:
        half = REF_PATHS // 2
        a = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=77, **kw).H
        b = refnlos.render(sc, samples=half, estimator="connect", threads=2, seed=78, **kw).H
        ref_H = 0.5 * (a.astype(np.float64) + b)
        ref_err = float(np.linalg.norm(a - b) / (2 * np.linalg.norm(ref_H)))

    def refnlos_fn(n, seed):
        H = refnlos.render(sc, samples=n, estimator="connect", threads=2, seed=seed, **kw).H
        return (rel_l2(H.sum(-1), ref_steady),
                None if ref_H is None else rel_l2(H, ref_H))

    def mitsuba_fn(spp, seed):
        tr, st = em.render_extruded(sc, spp=spp, seed=seed, return_steady=True, max_depth=3,
                                    half_height_m=HALF_HEIGHT_M)
        return (rel_l2(st, ref_steady_fh), None if ref_H is None else rel_l2(tr, ref_H))

    refnlos_fn(R_N0, 1)       # compile
    mitsuba_fn(M_SPP0, 1)     # compile / load plugins
    stop = 0.003 if not SMOKE else 10.0
    key = "transient" if extruded else "steady"
    r_pts = _curve(refnlos_fn, R_N0, R_NMAX, stop, key)
    m_pts = _curve(mitsuba_fn, M_SPP0, M_SPPMAX, stop, "steady")

    summary = {}
    for quantity in ("steady", "transient"):
        if quantity == "transient" and ref_H is None:
            continue
        for target in (0.05, 0.01):
            ek = f"{quantity}_error"
            tr = interp_time_to([p[ek] for p in r_pts], [p["time_s"] for p in r_pts], target)
            tm = interp_time_to([p[ek] for p in m_pts], [p["time_s"] for p in m_pts], target)
            summary[f"{quantity}@{target:g}"] = dict(
                refnlos_s=tr, mitransient_s=tm,
                ratio=(tm / tr) if (tr and tm) else None,
                mitransient_extrapolated_s=_extrapolate([p[ek] for p in m_pts],
                                                        [p["time_s"] for p in m_pts], target),
                refnlos_extrapolated_s=_extrapolate([p[ek] for p in r_pts],
                                                    [p["time_s"] for p in r_pts], target))
    record.update(kind="mitransient", scene=sc.name, extruded=extruded, runs=REPEATS,
                  half_height_m=HALF_HEIGHT_M, ref_paths=REF_PATHS if extruded else None,
                  ref_error=ref_err, refnlos=r_pts, mitransient=m_pts, summary=summary,
                  n_spads=sc.spads.count, n_bins=sc.capture.n_bins)
    assert r_pts and m_pts
    if not SMOKE:
        assert r_pts[-1]["steady_error"] < r_pts[0]["steady_error"]
        assert m_pts[-1]["steady_error"] < m_pts[0]["steady_error"]


def _extrapolate(errors, times, target):
    """Time to ``target`` from an error ∝ time^(-1/2) fit through the last point (only used
    when the curve itself does not reach ``target``)."""
    if not errors or min(errors) <= target:
        return None
    return float(times[-1] * (errors[-1] / target) ** 2)

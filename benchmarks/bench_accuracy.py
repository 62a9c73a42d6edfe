"""Accuracy versus time: relative L2 error of H against the analytic third bounce
(validation.analytic.third_bounce, Flatland's Line, bounce window [3, 3], 64 SPADs × 3333 bins,
single laser spot) versus the wall-clock time of ``render()`` (kernel compiled by a warm-up run
at each point's own sample count),
for ``connect``, ``vicinity`` at several capture radii (≤ half the SPAD spacing, 7.8 mm) and
``deterministic``. Each point: the median error and the median time over REPEATS seeds (5 while a
render takes < 0.5 s).
The sample count grows ×4 until the error is below 0.5 % or one render takes longer than
``TIME_CAP_S``.
"""
import pytest

import refnlos
import time

from _common import REPEATS, SMOKE, median, reps_for, rel_l2, scene, shrink, size, with_capture

TIME_CAP_S = size(8.0, 0.05)
N0 = size(10_000, 500)
N_MAX = size(10_000 * 4**7, 2_000)     # 164 M paths
TARGET_STOP = 0.005

CONFIGS = [("connect", None), ("vicinity", 0.001), ("vicinity", 0.0035), ("vicinity", 0.007),
           ("deterministic", None)]


def _line():
    sc = with_capture(scene("line"), bounce_min=3, bounce_max=3)
    return shrink(sc)


_REF = {}


def _reference(sc):
    key = (sc.spads.count, sc.capture.n_bins)
    if key not in _REF:
        from validation.analytic import third_bounce
        _REF[key] = third_bounce(sc)
    return _REF[key]


@pytest.mark.parametrize("estimator,radius_m", CONFIGS)
def test_accuracy_vs_time(record, estimator, radius_m):
    sc = _line()
    if radius_m is not None:
        sc = with_capture(sc, capture_radius_m=radius_m)
    ref = _reference(sc)
    points = []
    n = N0
    while n <= N_MAX:
        # warm-up at this very sample count (a kernel compiled for another batch size may be
        # recompiled inside the timed runs)
        refnlos.render(sc, samples=n, estimator=estimator, threads=2, seed=999)
        errs, times = [], []
        for rep in range(reps_for(points[-1]["time_s"] if points else None)):
            t0 = time.perf_counter()
            cap = refnlos.render(sc, samples=n, estimator=estimator, threads=2, seed=1000 + rep)
            times.append(time.perf_counter() - t0)
            errs.append(rel_l2(cap.H, ref))
        points.append(dict(samples=n, error=median(errs), time_s=median(times), errors=errs,
                           times=times))
        if points[-1]["error"] < TARGET_STOP or points[-1]["time_s"] > TIME_CAP_S:
            break
        if estimator == "deterministic" and len(points) >= 3:
            break   # bounce 3 is quadrature: the error does not depend on the samples
        n *= 4
    label = estimator if radius_m is None else f"vicinity r={radius_m * 1e3:g} mm"
    record.update(kind="accuracy", estimator=estimator, radius_m=radius_m, label=label,
                  scene=sc.name, n_spads=sc.spads.count, n_bins=sc.capture.n_bins,
                  runs=REPEATS, runs_short=reps_for(None), points=points)
    assert all(p["error"] > 0 for p in points)
    if estimator == "connect" and not SMOKE:
        # unbiased: the error falls like N^-1/2 (factor 2 per ×4 samples, ± MC scatter)
        assert points[-1]["error"] < 0.7 * points[0]["error"]

"""Validation group ``convergence/``: Monte Carlo error vs the number of light paths N.

For each estimator the relative L2 error of the binned H (1 cm bins) against its exact
reference is measured at a geometric sequence of N; at each N the error is the root mean square
over ``SEEDS`` independent seeds (so E[err²] ∝ 1/N exactly for an unbiased estimator whose
paths are independent). The standard error of each log(RMS) follows from the seed spread of
err² (delta method: SE(log RMS) = SE(mean err²) / (2 mean err²)); a weighted least-squares
line through (log N, log err) gives the slope and its standard error from those point errors;
the case passes when |slope + 1/2| ≤ k · SE with k = 3 (SE floored at 0.01 so a very precise
fit does not demand a slope exact to rounding). A second check is the goodness of fit: the
reduced χ² of the weighted fit must not exceed the 99.9 % quantile of χ²(dof)/dof — an error
curve that is not a power law (e.g. non-independent paths) fails it even when the slope is
close to −1/2.

- connect: the Line scene (16 SPADs, bounce 3), reference the analytic third bounce.
- vicinity: the same, reference the disc average of the analytic H (r = 3.5 mm), since vicinity
  converges to it, not to the point value.
- deterministic: the V pair (4 SPADs, bounces 3-4); bounce 3 is exact quadrature, the error is
  that of its Monte Carlo part (bounce 4), reference analytic third + fourth bounce.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from refnlos.scene import load_scene
from refnlos.scene.model import SpadArray

from . import analytic as A
from .cases_analytic import disc_average_third, v_pair_scene
from . import plots
from .report import CaseResult
from .suite import case

SEEDS = 6
K_SLOPE = 3.0
SLOPE_SE_FLOOR = 0.01


def fit_slope(N, err, log_se):
    """Weighted least-squares slope of log err vs log N (weights 1/SE²) and its standard error
    from the point errors ``log_se``; also the reduced χ² of the fit."""
    x, y = np.log(np.asarray(N, float)), np.log(np.asarray(err, float))
    w = 1.0 / np.asarray(log_se, float) ** 2
    X = np.c_[np.ones_like(x), x]
    cov = np.linalg.inv(X.T @ (w[:, None] * X))
    coef = cov @ (X.T @ (w * y))
    r = y - X @ coef
    chi2 = float(np.sum(w * r * r)) / max(len(x) - 2, 1)
    return float(coef[1]), float(math.sqrt(cov[1, 1])), chi2


def _errors(scene, ref, estimator, Ns, base_seed=5000):
    from refnlos.transport import render

    norm = np.linalg.norm(ref)
    errs, log_se = [], []
    for j, n in enumerate(Ns):
        e2 = []
        for s in range(SEEDS):
            H = render(scene, samples=int(n), seed=base_seed + 100 * j + s,
                       estimator=estimator).H.astype(np.float64)
            e2.append((np.linalg.norm(H - ref) / norm) ** 2)
        e2 = np.array(e2)
        errs.append(math.sqrt(e2.mean()))
        log_se.append(e2.std(ddof=1) / math.sqrt(len(e2)) / (2 * e2.mean()))
    return np.array(errs), np.array(log_se)


@case("convergence/estimators")
def estimators(full: bool, out: Path):
    line = load_scene("Line").replace(spads=SpadArray(count=16)).with_capture(
        bounce_min=3, bounce_max=3, delta_t_m=0.01, n_bins=1000)

    H_line = A.third_bounce(line)
    H_disc = disc_average_third(line, line.capture.capture_radius_m)
    v = v_pair_scene(4, 3, 4)
    H_v = A.third_bounce(v) + A.fourth_bounce(v, outer_cells=16)
    if full:
        plan = {"connect": (line, H_line, np.geomspace(1e4, 1e6, 5)),
                "vicinity": (line, H_disc, np.geomspace(3e5, 3e7, 5)),
                "deterministic": (v, H_v, np.geomspace(1e4, 1e6, 5))}
    else:
        plan = {"connect": (line, H_line, np.geomspace(1e4, 1.6e5, 5)),
                "vicinity": (line, H_disc, np.geomspace(3e5, 4.8e6, 5)),
                "deterministic": (v, H_v, np.geomspace(1e4, 1.6e5, 5))}
    curves, res = {}, []
    for est, (sc, ref, Ns) in plan.items():
        t0 = time.perf_counter()
        err, log_se = _errors(sc, ref, est, Ns)
        slope, se, chi2 = fit_slope(Ns, err, log_se)
        curves[est] = (Ns, err, slope, se)
        tol = K_SLOPE * max(se, SLOPE_SE_FLOOR)
        res.append(CaseResult(
            f"convergence/{est}", "N^-1/2", "|fitted log-log slope + 1/2|", abs(slope + 0.5),
            tol, k=K_SLOPE, seconds=time.perf_counter() - t0,
            notes=(f"slope {slope:.4f} ± {se:.4f} (SE from the seed spread, floored at "
                   f"{SLOPE_SE_FLOOR} in the tolerance; reduced χ² {chi2:.2f}); N = "
                   + ", ".join(f"{n:.3g}" for n in Ns) + "; RMS rel. L2 over "
                   f"{SEEDS} seeds = " + ", ".join(f"{e:.3e}" for e in err)
                   + f"; scene {sc.name}, 1 cm bins.")))
        from scipy.stats import chi2 as _chi2

        dof = len(Ns) - 2
        res.append(CaseResult(
            f"convergence/{est}/chi2", "power law N^-1/2", "reduced χ² of the log-log fit",
            chi2, float(_chi2.ppf(0.999, dof) / dof), notes=f"{dof} degrees of freedom; "
            "threshold = 99.9 % quantile of χ²(dof)/dof."))
    res[0].figures = [plots.convergence(out, "convergence/estimators", curves)]
    return res

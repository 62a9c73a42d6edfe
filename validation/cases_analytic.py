"""Validation group ``analytic/``: the engine against the exact quadrature of
:mod:`validation.analytic` (third and fourth bounce of straight Lambertian segments).

Statistics
----------
Every Monte Carlo estimate is rendered with ``N_SEEDS = 32`` independent seeds (the quick
subset: 16, dof 15, threshold t₁₅ = 5.48), each with 8/32 (8/16) of the paths the earlier
8-seed runs used (the same total cost; :func:`per_seed`). Per
SPAD the time-integrated value S_s = Σ_n H[s, n] of each seed gives the mean and its standard
error SE_s = std_s / √32, and t_s = (mean_s − ref_s) / SE_s is Student-t with 31 degrees of
freedom. The test, as printed in the report's metric: max_s |t_s| ≤ t₃₁,crit, the Student-t
critical value with the two-sided tail probability of k = 4 normal standard errors
(2Φ(−4) = 6.3e-5; :func:`t_threshold`: t₃₁ = 4.62), so that for 64 independent SPADs an unbiased
run fails with P ≈ 0.4 %. (With 8 seeds the same tail sits at |t₇| ≈ 8.5: a bias of several
standard errors passed; with 31 dof the threshold is within 25 % of the normal one.) The
fraction of SPADs with normal-equivalent |z| ≤ 3 is reported too (:func:`t_to_z`).
The binned shape is compared by the relative L2 of the seed-mean histogram beyond the seed
noise, √(L2² − L2_noise²) with L2 = ‖H̄ − H_ref‖ / ‖H_ref‖ and L2_noise = √(Σ SE²_bin) / ‖H_ref‖
(E L2² = bias² + noise²), against the 1 % target; both raw values are in the notes.

Vicinity (Flatland's capture disc of radius r) estimates the disc average
(1/2r) ∫_{−r}^{r} H(x_s + u t̂) du, not the point value: it is compared with that average of the
analytic H, computed by the midpoint rule over about ``DISC_NODES`` points of the disc (each
point an exact analytic evaluation, its own first-and-last time |x − x_s0|), on pieces split at
the wall points where H(x) has a kink (:func:`disc_breaks`: where a hidden segment's line, or a
line through two hidden end points, crosses the wall). Without the split a SPAD whose disc
holds the crossing of a segment's line (H ∝ distance to it on one side, 0 on the other) had a
1.4 % error (analytic/grazing, SPAD 36). For the fourth bounce the
disc average of the time-integrated H uses Simpson's rule on (x_s − r, x_s, x_s + r) (error
O(r⁴)); its binned H is compared with the point value (the O(r) time smear is in the notes).

The deterministic estimator has no seed noise at bounce 3; its tolerance is the quadrature's
own error bound (one cell of length h = Δt/8 at each of two visibility or end boundaries,
2h / L of a segment of length L), not statistical.
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

from refnlos.scene import load_scene
from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray

from . import analytic as A
from . import plots
from .report import CaseResult
from .suite import case

N_SEEDS = 32
#: the quick subset (part of the default tests) uses 16 seeds: the test is the same Student-t
#: test with its own dof (15, threshold 5.48), at half the per-render overhead of 32 seeds
N_SEEDS_QUICK = 16
K_SIGMA = 4.0
L2_TARGET = 0.01
DISC_NODES = 24
BASE_SEED = 1000

# -- scenes ------------------------------------------------------------------------------------

V_PAIR = (Segment((0.3, 0.05), (0.65, 0.45)), Segment((0.65, -0.45), (0.3, -0.05)))


def third_bounce_scene(name: str, full: bool = True) -> Scene:
    """Scenes of the third-bounce cases (bounce 3 only, Flatland's 64 SPADs; Flatland's native
    3 mm bins when ``full``, 1 cm bins × 1000 in the quick subset)."""
    cap = dict(bounce_min=3, bounce_max=3)
    if not full:
        cap.update(delta_t_m=0.01, n_bins=1000)
    if name == "parallel":
        return load_scene("Line").with_capture(**cap)
    if name == "tilted":
        return load_scene("Rotated segment").with_capture(**cap)
    objs = {
        # spans y ∈ [0.35, 0.85]: mostly beyond the SPAD aperture y ∈ [−0.5, 0.5]
        "offaxis": (Segment((0.55, 0.35), (0.95, 0.85)),),
        # almost perpendicular to the wall, 8 cm from it: grazing angles at the SPADs and the
        # laser spot; its line passes between SPADs, which see one side or the other
        "grazing": (Segment((0.3, -0.02), (1.12, 0.06)),),
        # B in front of A shadows part of A from the laser spot and from the SPADs
        "occlusion": (Segment((0.0, 0.3), (0.0, -0.3)), Segment((0.35, 0.2), (0.55, -0.1))),
    }[name]
    return Scene(name=f"analytic-{name}", objects=objs, capture=CaptureSettings(**cap))


def v_pair_scene(n_spads: int, bounce_min=4, bounce_max=4) -> Scene:
    """Two facing segments (a V opening toward the wall): the fourth bounce A → B and B → A."""
    return Scene(name="analytic-v-pair", objects=V_PAIR, spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(bounce_min=bounce_min, bounce_max=bounce_max,
                                         delta_t_m=0.01, n_bins=1000))


# -- statistics helpers (shared with the other case modules) --------------------------------------


def seeds_for(full: bool) -> int:
    """Independent seeds of a case: N_SEEDS (full run, the report) or N_SEEDS_QUICK."""
    return N_SEEDS if full else N_SEEDS_QUICK


def per_seed(n_at_8_seeds: int, full: bool) -> int:
    """Paths per seed for :func:`seeds_for` seeds at the total cost of 8 seeds ×
    ``n_at_8_seeds`` (the counts below were set for 8 seeds)."""
    return max(1, int(n_at_8_seeds) * 8 // seeds_for(full))


def t_threshold(k: float, dof) -> float:
    """The Student-t critical value with the two-sided tail probability of k normal standard
    errors, 2Φ(−k): the threshold on |t| with ``dof`` degrees of freedom."""
    from scipy import stats

    return float(stats.t.isf(stats.norm.sf(k), dof)) if np.isfinite(dof) else float(k)


def seed_runs(scene: Scene, *, estimator: str, samples: int, n_seeds: int = N_SEEDS,
              base_seed: int = BASE_SEED, mode: Optional[str] = None, **kw):
    """H of ``n_seeds`` independent renders, float64, shape (n_seeds, *H.shape), and the last
    capture."""
    from refnlos.transport import render

    runs = []
    for i in range(n_seeds):
        cap = render(scene, samples=samples, seed=base_seed + i, estimator=estimator, mode=mode,
                     **kw)
        runs.append(cap.H.astype(np.float64))
    return np.stack(runs), cap


def seed_stats(runs: np.ndarray):
    """(mean, standard error) over the first axis (independent seeds)."""
    n = runs.shape[0]
    return runs.mean(0), runs.std(0, ddof=1) / math.sqrt(n)


def t_to_z(t, dof):
    """The standard-normal score with the same two-sided tail probability as Student's t.

    A mean over n seeds divided by its *estimated* standard error is t-distributed with
    n − 1 degrees of freedom, not normal: with 8 seeds P(|t| > 4) = 5.2e-3 (normal: 6.3e-5),
    so the maximum over 64 independent SPADs exceeds 4 in 28 % of unbiased runs. Mapping each t
    to z = sign(t) Φ⁻¹(1 − F_t(−|t|; dof)) restores the normal tail the k-SE threshold assumes.
    ``dof`` may be an array (Welch–Satterthwaite) or ``inf`` (no change).
    """
    from scipy import stats

    t = np.asarray(t, float)
    dof = np.broadcast_to(np.asarray(dof, float), t.shape)
    with np.errstate(invalid="ignore"):
        sf = stats.t.sf(np.abs(t), np.where(np.isfinite(dof), dof, 1e12))
        z = np.sign(t) * stats.norm.isf(sf)
    # where the tail probability underflows (|t| huge) keep |t|: it is already far past k
    return np.where(np.isfinite(z) & (np.abs(z) <= np.abs(t) + 1e-12), z, t)


def welch_dof(se_a, n_a, se_b, n_b):
    """Welch–Satterthwaite degrees of freedom of √(SE_a² + SE_b²) from n_a and n_b samples."""
    a, b = np.asarray(se_a, float) ** 2, np.asarray(se_b, float) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        nu = (a + b) ** 2 / (a ** 2 / (n_a - 1) + b ** 2 / (n_b - 1))
    return np.where(np.isfinite(nu), nu, min(n_a, n_b) - 1.0)


def z_scores(mean, se, ref, rel_floor=1e-6, dof=None):
    """(mean − ref) / SE with a float32-rounding floor on SE; 0 where both sides are 0.

    ``dof``: degrees of freedom of the SE estimate (n_seeds − 1); the t statistic is then
    mapped to its normal-equivalent score (:func:`t_to_z`). None: returned as is."""
    den = np.sqrt(se ** 2 + (rel_floor * np.abs(ref)) ** 2)
    diff = mean - ref
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(den > 0, diff / den, np.where(diff == 0, 0.0, np.inf))
    return z if dof is None else t_to_z(z, dof)


def _norm_sf(k: float) -> float:
    return 0.5 * math.erfc(k / math.sqrt(2))


def excess_l2(l2: float, l2_noise: float) -> float:
    """The relative L2 that is not seed noise: √(max(L2² − L2_noise², 0)).

    E‖H̄ − H_ref‖² = ‖bias‖² + Σ SE², so this estimates ‖bias‖ / ‖H_ref‖ (its own spread is
    ≈ √(2 / n_bins) L2_noise², small for thousands of bins)."""
    return math.sqrt(max(l2 * l2 - l2_noise * l2_noise, 0.0))


def compare_runs(name: str, runs: np.ndarray, H_ref: np.ndarray, *, out: Path, delta_t_m: float,
                 reference: str, notes: str, t_start_m: float = 0.0,
                 steady_ref: Optional[np.ndarray] = None, H_ref_binned_note: str = "",
                 k: float = K_SIGMA, l2_target: float = L2_TARGET, figure: bool = True,
                 l2_ref: Optional[np.ndarray] = None) -> List[CaseResult]:
    """Seed runs (n, ..., T) vs a reference H (..., T): the per-SPAD z test and the binned L2.

    ``steady_ref`` (…,) overrides the time-integrated reference (default H_ref summed);
    ``l2_ref`` overrides the reference of the binned L2 (default H_ref)."""
    T = runs.shape[-1]
    R = runs.reshape(runs.shape[0], -1, T)
    H_ref = np.asarray(H_ref, float).reshape(-1, T)
    l2_ref = H_ref if l2_ref is None else np.asarray(l2_ref, float).reshape(-1, T)
    ss_ref = H_ref.sum(-1) if steady_ref is None else np.asarray(steady_ref, float).reshape(-1)
    m_s, se_s = seed_stats(R.sum(-1))
    t_raw = z_scores(m_s, se_s, ss_ref)
    dof = R.shape[0] - 1
    z = t_to_z(t_raw, dof)
    tmax = float(np.max(np.abs(t_raw)))
    t_crit = t_threshold(k, dof)
    within3 = float(np.mean(np.abs(z) <= 3))
    m_H, se_H = seed_stats(R)
    norm = np.linalg.norm(l2_ref)
    l2 = float(np.linalg.norm(m_H - l2_ref) / norm)
    l2_noise = float(np.sqrt(np.sum(se_H ** 2)) / norm)
    l2_bias = excess_l2(l2, l2_noise)
    rel = m_s / np.where(ss_ref != 0, ss_ref, np.nan) - 1
    figs = []
    if figure:
        figs.append(plots.compare_H(out, name, l2_ref, m_H, delta_t_m=delta_t_m,
                                    t_start_m=t_start_m, steady_ref=ss_ref, steady_est=m_s,
                                    steady_se=se_s))
    stat = (f"{notes} {R.shape[1]} rows (SPADs). Test: max |t| ≤ {t_crit:.3f} = the "
            f"Student-t critical value for {dof} dof at the two-sided tail of {k:g} normal SE "
            f"({2 * _norm_sf(k):.2g}); max normal-equivalent |z| "
            f"{float(np.max(np.abs(z))):.2f}."
            f" Time-integrated: fraction of |z| ≤ 3: "
            f"{within3:.3f}; median |rel. diff| {np.nanmedian(np.abs(rel)):.2e}, median rel. SE "
            f"{np.nanmedian(se_s / np.abs(ss_ref + 1e-300)):.2e}. Binned L2 {l2:.3e}, "
            f"noise-predicted L2 {l2_noise:.3e}. {H_ref_binned_note}")
    return [
        CaseResult(name, reference,
                   f"max over SPADs of |t| (time-integrated H; Student t, {dof} dof, "
                   f"threshold = {k:g}σ normal tail)", tmax, t_crit, k=k,
                   figures=figs, notes=stat.strip()),
        CaseResult(f"{name}/l2", reference,
                   f"rel. L2 of binned H beyond seed noise (Δt = {delta_t_m * 1e3:g} mm)",
                   l2_bias, l2_target,
                   notes=(f"√(L2² − L2_noise²): measured L2 {l2:.3e}, noise-predicted L2 "
                          f"{l2_noise:.3e} (seed SE).")),
    ]


def compare_deterministic(name: str, H: np.ndarray, H_ref: np.ndarray, *, tol_steady: float,
                          out: Path, delta_t_m: float, reference: str, notes: str,
                          l2_target: float = L2_TARGET) -> List[CaseResult]:
    """A noise-free estimate vs the reference: max per-SPAD relative error of the time integral
    (tolerance = the quadrature's error bound) and the binned relative L2."""
    H = np.asarray(H, float).reshape(-1, H.shape[-1])
    H_ref = np.asarray(H_ref, float).reshape(-1, H.shape[-1])
    s, s_ref = H.sum(-1), H_ref.sum(-1)
    scale = np.abs(s_ref).max()
    err = float(np.max(np.abs(s - s_ref)) / scale)
    l2 = float(np.linalg.norm(H - H_ref) / np.linalg.norm(H_ref))
    fig = plots.compare_H(out, name, H_ref, H, delta_t_m=delta_t_m)
    return [
        CaseResult(name, reference, "max |ΔS_s| / max S_s (time-integrated H)", err, tol_steady,
                   figures=[fig], notes=notes),
        CaseResult(f"{name}/l2", reference, f"rel. L2 of binned H (Δt = {delta_t_m * 1e3:g} mm)",
                   l2, l2_target, notes=notes),
    ]


def disc_points(scene: Scene, spads: np.ndarray, r: float, n: int) -> np.ndarray:
    """Midpoint nodes of each SPAD's capture disc [x_s − r t̂, x_s + r t̂], shape (n, S, 2)."""
    t = np.asarray(scene.wall.tangent, float)
    u = -r + (np.arange(n) + 0.5) * (2 * r / n)
    return spads[None, :, :] + u[:, None, None] * t[None, None, :]


def disc_breaks(scene: Scene) -> np.ndarray:
    """Arc lengths along the wall tangent (from wall.p0) where the third-bounce H(x) can have a
    kink: the wall crossings of every hidden segment's line (the same-side rule switches the
    segment off there) and of every line through two hidden end points (visibility events)."""
    seg = A.hidden_segments(scene)
    P = np.unique(np.concatenate([seg.p0, seg.p1]), axis=0)
    w0 = np.asarray(scene.wall.p0, float)
    t = np.asarray(scene.wall.tangent, float)
    n = np.asarray(scene.wall.normal, float)
    i, j = np.triu_indices(len(P), 1)
    a, b = P[i], P[j]
    ha, hb = (a - w0) @ n, (b - w0) @ n
    ok = np.abs(ha - hb) > 1e-12 * (1 + np.abs(ha) + np.abs(hb))
    lam = ha[ok] / (ha[ok] - hb[ok])
    x = a[ok] + lam[:, None] * (b[ok] - a[ok])
    return np.unique((x - w0) @ t)


def _disc_nodes(scene: Scene, spads: np.ndarray, r: float, n: int):
    """Midpoint nodes and weights (summing to 1 per SPAD) of each SPAD's disc, split at
    :func:`disc_breaks`. Returns (points (m, 2), weights (m,), SPAD index (m,))."""
    t = np.asarray(scene.wall.tangent, float)
    w0 = np.asarray(scene.wall.p0, float)
    brk = disc_breaks(scene)
    pts, wts, idx = [], [], []
    for s, xs in enumerate(spads):
        u_s = float((xs - w0) @ t)
        inner = brk[(brk > u_s - r) & (brk < u_s + r)] - u_s
        edges = np.concatenate([[-r], inner, [r]])
        for lo, hi in zip(edges[:-1], edges[1:]):
            if hi - lo <= 0:
                continue
            m = max(1, int(math.ceil(n * (hi - lo) / (2 * r) - 1e-9)))
            u = lo + (np.arange(m) + 0.5) * ((hi - lo) / m)
            pts.append(xs[None, :] + u[:, None] * t[None, :])
            wts.append(np.full(m, (hi - lo) / m / (2 * r)))
            idx.append(np.full(m, s))
    return np.concatenate(pts), np.concatenate(wts), np.concatenate(idx)


def disc_average_third(scene: Scene, r: float, n: int = DISC_NODES, *, confocal=False):
    """(1/2r) ∫ H(x_s + u t̂) du of the analytic third bounce: midpoint rule with about n
    nodes per disc, on pieces split at the kinks of H (:func:`disc_breaks`)."""
    spads = np.asarray(scene.spads.positions(), float)
    pts, w, idx = _disc_nodes(scene, spads, r, n)
    if not confocal:
        H = A.third_bounce(scene, spads=pts)
        out = np.zeros((len(spads), H.shape[-1]))
        np.add.at(out, idx, w[:, None] * H)
        return out
    out = []
    for s in range(len(spads)):
        k = idx == s
        H = A.third_bounce(scene, laser_spot=spads[s], spads=pts[k])
        out.append((w[k, None] * H).sum(0))
    return np.stack(out)


def _deterministic_tol(scene: Scene) -> float:
    h = scene.capture.delta_t_m / 8
    L = min(np.linalg.norm(np.subtract(o.p1, o.p0)) for o in scene.objects)
    return 2 * h / L


def _counts(full: bool, estimator: str) -> int:
    return {("connect", False): 300_000, ("connect", True): 2_000_000,
            ("vicinity", False): 15_000_000, ("vicinity", True): 250_000_000}[(estimator, full)]


# -- cases --------------------------------------------------------------------------------------


def _third_bounce_case(geom: str, full: bool, out: Path, estimators) -> List[CaseResult]:
    sc = third_bounce_scene(geom, full)
    cap = sc.capture
    bins = f"{cap.delta_t_m * 1e3:g} mm bins × {cap.n_bins}"
    t0 = time.perf_counter()
    H_ref = A.third_bounce(sc)
    t_ref = time.perf_counter() - t0
    res = []
    for est in estimators:
        name = f"analytic/{geom}/{est}"
        t0 = time.perf_counter()
        if est == "deterministic":
            from refnlos.transport import render

            H = render(sc, samples=1, seed=BASE_SEED, estimator="deterministic").H
            tol = _deterministic_tol(sc)
            rs = compare_deterministic(
                name, H, H_ref, tol_steady=tol, out=out, delta_t_m=cap.delta_t_m,
                reference="analytic quadrature",
                notes=(f"Deterministic bounce-3 quadrature (cells Δt/8); tolerance 2h/L = "
                       f"{tol:.2e} (h = {cap.delta_t_m / 8 * 1e3:.3g} mm), not statistical. "
                       f"{bins}, {sc.spads.count} SPADs."))
        else:
            n = per_seed(_counts(full, est), full)
            runs, _ = seed_runs(sc, estimator=est, samples=n, n_seeds=seeds_for(full))
            notes = (f"{sc.spads.count} SPADs, {bins}, bounce 3, "
                     f"{seeds_for(full)} seeds × {n:.2g} paths; analytic reference {t_ref:.1f} s.")
            if est == "vicinity":
                r = cap.capture_radius_m
                ref = disc_average_third(sc, r)
                notes += (f" Reference: disc average over r = {r * 1e3:g} mm "
                          f"({DISC_NODES}-node midpoint rule); point-value L2 difference of "
                          f"that average {np.linalg.norm(ref - H_ref) / np.linalg.norm(H_ref):.3f}"
                          " (the O(r) bias the disc average accounts for).")
            else:
                ref = H_ref
            rs = compare_runs(name, runs, ref, out=out, delta_t_m=cap.delta_t_m,
                              reference="analytic quadrature" + (
                                  " (disc average)" if est == "vicinity" else ""), notes=notes)
        dt = time.perf_counter() - t0
        for r_ in rs:
            r_.seconds = dt / len(rs)
        res += rs
    return res


@case("analytic/parallel")
def parallel(full: bool, out: Path):
    """Flatland's Line scene: one segment parallel to the wall."""
    return _third_bounce_case("parallel", full, out, ("connect", "vicinity", "deterministic"))


@case("analytic/tilted")
def tilted(full: bool, out: Path):
    """Flatland's Rotated segment."""
    if not full:
        return []
    return _third_bounce_case("tilted", full, out, ("connect", "vicinity", "deterministic"))


@case("analytic/offaxis")
def offaxis(full: bool, out: Path):
    """A segment mostly outside the SPAD aperture."""
    if not full:
        return []
    return _third_bounce_case("offaxis", full, out, ("connect", "vicinity", "deterministic"))


@case("analytic/grazing")
def grazing(full: bool, out: Path):
    """A segment seen at grazing angles (nearly perpendicular to the wall)."""
    if not full:
        return []
    return _third_bounce_case("grazing", full, out, ("connect", "vicinity", "deterministic"))


@case("analytic/occlusion")
def occlusion(full: bool, out: Path):
    """Two segments, one shadowing the other (exact visibility in the reference)."""
    ests = ("connect", "vicinity", "deterministic") if full else ("connect", "deterministic")
    return _third_bounce_case("occlusion", full, out, ests)


@case("analytic/confocal")
def confocal(full: bool, out: Path):
    """Confocal capture of the Line (laser spot = each SPAD in turn), 16 SPADs."""
    sc = load_scene("Line").replace(spads=SpadArray(count=16)).with_capture(
        bounce_min=3, bounce_max=3, **({} if full else dict(delta_t_m=0.01, n_bins=1000)))
    H_ref = A.third_bounce_confocal(sc)
    bins = f"{sc.capture.delta_t_m * 1e3:g} mm bins"
    res = []
    for est in (("connect", "vicinity") if full else ("connect",)):
        n = per_seed(_counts(full, est) // 2, full)
        t0 = time.perf_counter()
        runs, _ = seed_runs(sc, estimator=est, samples=n, mode="confocal",
                            n_seeds=seeds_for(full))
        notes = (f"16 SPADs confocal, {bins}, bounce 3, {seeds_for(full)} seeds × {n:.2g} paths "
                 "per laser spot.")
        ref = H_ref
        if est == "vicinity":
            ref = disc_average_third(sc, sc.capture.capture_radius_m, confocal=True)
            notes += f" Reference: disc average (r = {sc.capture.capture_radius_m * 1e3:g} mm)."
        rs = compare_runs(f"analytic/confocal/{est}", runs, ref, out=out,
                          delta_t_m=sc.capture.delta_t_m, reference="analytic quadrature",
                          notes=notes)
        for r_ in rs:
            r_.seconds = (time.perf_counter() - t0) / len(rs)
        res += rs
    return res


@case("analytic/exhaustive")
def exhaustive(full: bool, out: Path):
    """Exhaustive 16 × 16 capture of the Rotated segment: H[l, s, t]."""
    if not full:
        return []
    sc = load_scene("Rotated segment").replace(spads=SpadArray(count=16)).with_capture(
        bounce_min=3, bounce_max=3, delta_t_m=0.01, n_bins=1000)
    t0 = time.perf_counter()
    H_ref = A.third_bounce_exhaustive(sc)
    n = per_seed(400_000, full)
    runs, _ = seed_runs(sc, estimator="connect", samples=n, mode="exhaustive",
                        n_seeds=seeds_for(full))
    rs = compare_runs("analytic/exhaustive/connect", runs, H_ref, out=out, delta_t_m=0.01,
                      reference="analytic quadrature",
                      notes=(f"16 laser spots × 16 SPADs (256 rows in the z test), 1 cm bins, "
                             f"bounce 3, {seeds_for(full)} seeds × {n:.2g} paths per laser spot."),
                      figure=False)
    rs[0].figures = [plots.compare_H(out, "analytic/exhaustive/connect", H_ref[5], runs.mean(0)[5],
                                     delta_t_m=0.01)]
    rs[0].notes += " Figure: laser spot 5."
    for r_ in rs:
        r_.seconds = (time.perf_counter() - t0) / len(rs)
    return rs


@case("analytic/fourth_bounce")
def fourth_bounce(full: bool, out: Path):
    """Fourth bounce between two facing segments (a V), against validation.analytic's
    fourth_bounce; connect, vicinity (bounce 4 only) and deterministic (bounces 3-4: quadrature
    for 3 plus its Monte Carlo connect part for 4)."""
    n_spads = 16 if full else 4
    cells = 32 if full else 16
    sc = v_pair_scene(n_spads)
    t0 = time.perf_counter()
    H4 = A.fourth_bounce(sc, outer_cells=cells)
    t_ref = time.perf_counter() - t0
    res = []
    ests = ("connect", "vicinity", "deterministic") if full else ("connect", "deterministic")
    for est in ests:
        t0 = time.perf_counter()
        name = f"analytic/fourth_bounce/{est}"
        notes = (f"V pair, {n_spads} SPADs, 1 cm bins × 1000; analytic fourth bounce with "
                 f"{cells} outer cells per unit u ({t_ref:.1f} s, bins ~1e-3 of the peak bin).")
        if est == "connect":
            n = per_seed(4_000_000 if full else 1_000_000, full)
            runs, _ = seed_runs(sc, estimator=est, samples=n, n_seeds=seeds_for(full))
            rs = compare_runs(name, runs, H4, out=out, delta_t_m=0.01,
                              reference="analytic 4th bounce",
                              notes=notes + f" Bounce 4 only, {seeds_for(full)} seeds × {n:.2g} paths.")
        elif est == "vicinity":
            n = per_seed(250_000_000, full)
            r = sc.capture.capture_radius_m
            runs, _ = seed_runs(sc, estimator=est, samples=n, n_seeds=seeds_for(full))
            spads = np.asarray(sc.spads.positions(), float)
            t = np.asarray(sc.wall.tangent, float)
            pts = np.concatenate([spads - r * t, spads, spads + r * t])
            S3 = A.fourth_bounce_steady(sc, spads=pts, outer_cells=cells).reshape(3, -1)
            simpson = (S3[0] + 4 * S3[1] + S3[2]) / 6
            rs = compare_runs(
                name, runs, H4, steady_ref=simpson, out=out, delta_t_m=0.01,
                reference="analytic 4th bounce (disc average)",
                notes=notes + (f" Bounce 4 only, {seeds_for(full)} seeds × {n:.2g} paths, r = "
                               f"{r * 1e3:g} mm. z test against the Simpson disc average of "
                               f"the time-integrated H (differs from the point value by "
                               f"{np.max(np.abs(simpson / S3[1] - 1)):.1e} relative); binned L2 "
                               "against the point value (O(r) time smear not removed)."))
        else:
            sc34 = v_pair_scene(n_spads, 3, 4)
            H3 = A.third_bounce(sc34)
            n = per_seed(4_000_000 if full else 1_000_000, full)
            runs, _ = seed_runs(sc34, estimator="deterministic", samples=n,
                                n_seeds=seeds_for(full))
            rs = compare_runs(name, runs, H3 + H4, out=out, delta_t_m=0.01,
                              reference="analytic 3rd + 4th bounce",
                              notes=notes + (f" Bounces 3-4 (bounce 3 by the engine's "
                                             f"quadrature, its 4th-bounce Monte Carlo part "
                                             f"gives the SE), {seeds_for(full)} seeds × {n:.2g} paths."))
        for r_ in rs:
            r_.seconds = (time.perf_counter() - t0) / len(rs)
        res += rs
    return res


"""Validation group ``mitsuba/``: refnlos against mitransient's render of the z-invariant
(extruded) 3D scene (:mod:`validation.extruded_mitsuba`, REFERENCE §7).

(a) Steady state, absolute value, no fitted scale. Per SPAD the time-integrated refnlos H
    (connect, 32 seeds, 16 in the quick subset, SE from the seeds) times the finite-height factor κ_s = H_Z / H_∞ of the
    analytic third bounce (the extruded scene is ±Z = 10 m tall; κ from
    :func:`validation.extruded_mitsuba.third_bounce_steady_finite_height`) is compared with
    (π/2) × mitransient's steady measurement (SE from its independent passes):
    z_s = (m_mi − κ m_rn) / √(SE_mi² + κ² SE_rn²) (a t statistic with Welch–Satterthwaite
    degrees of freedom, mapped to its normal score), pass max |z| ≤ 4; and the median per-SPAD
    relative difference against the 1 % target.
(a') Steady state with a mirror (``mitsuba/steady_mirror``): a Lambertian segment and a perfect
    mirror (refnlos ``Mirror``, Mitsuba two-sided ``conductor`` with ``material = none``) placed
    so that the laser spot lights the segment directly and through the mirror; bounces 3–4
    (Mitsuba ``max_depth = 4``). κ_s is the image-method finite-height factor of
    :func:`validation.extruded_mitsuba.steady_with_mirrors` (unfolded mirror legs); the emitter
    strip is 2 cm wide (its O(w²) error is below 1e-4 here, see the notes) to make the
    strip-through-mirror paths, which Mitsuba finds only by BSDF sampling, less noisy.
(b) Transient: refnlos's ``extruded=True`` mode (3D line-source delays, REFERENCE §7) vs the
    mitransient transient on 1 cm bins: the relative L2 *beyond both renders' Monte Carlo
    noise*, √(L2² − L2_noise²) with L2_noise² = Σ (SE_rn² + SE_mi²) / ‖H_mi‖² (each SE from the
    render's own independent seeds; E L2² = bias² + noise²), against the 1 % bias target
    (L2_TARGET_TRANSIENT). Before, the raw L2 was compared with 3 % while the noise alone was
    ~1.8 %, so a ~2.4 % bias passed. Raw L2 and both noise terms are in the notes. Skipped with a
    clear error when the installed refnlos has no extruded mode.

Mitsuba is optional: without mitsuba/mitransient every case returns an error saying so.
"""
from __future__ import annotations

import importlib.util
import math
import time
from pathlib import Path

import numpy as np

import refnlos
from refnlos.scene import load_scene
from refnlos.scene.model import CaptureSettings, LaserDevice, Mirror, Scene, Segment, SpadArray

from . import analytic as A
from . import plots
from .cases_analytic import (K_SIGMA, excess_l2, per_seed, seed_runs, seed_stats, seeds_for,
                             t_threshold, t_to_z, welch_dof)
from .report import CaseResult
from .suite import case

HALF_HEIGHT_M = 10.0
MEDIAN_TARGET = 0.01
L2_TARGET_TRANSIENT = 0.01     # bias beyond both renders' noise


def _test_note(dof, n_rn: int) -> str:
    """The statistical test of the steady cases, as printed in the report."""
    d = np.asarray(dof, float)
    return (f"Test: per SPAD the Welch t statistic, (m_mi − κ m_rn) / √(SE_mi² + κ² SE_rn²), "
            f"with Welch–Satterthwaite dof {d.min():.1f} … {d.max():.1f} (mitransient passes "
            f"and {n_rn} refnlos seeds), mapped to the normal score of the same tail "
            f"probability; pass max |z| ≤ {K_SIGMA:g}, i.e. |t| ≤ "
            f"{t_threshold(K_SIGMA, float(d.min())):.2f} at the smallest dof.")


def _unavailable(name):
    """[a failed CaseResult] when mitsuba/mitransient are not installed, else None."""
    if importlib.util.find_spec("mitsuba") is None or importlib.util.find_spec(
            "mitransient") is None:
        return [CaseResult(name, "mitransient", "-", float("nan"), 0.0,
                           error="mitsuba/mitransient not installed "
                                 "(pip install refnlos[validation])")]
    return None


def _scenes():
    cap = CaptureSettings(bounce_min=3, bounce_max=3, delta_t_m=0.01, n_bins=1000)
    spads = SpadArray(count=16)
    return {
        "segment": load_scene("Line").replace(spads=spads, capture=cap),
        "occlusion": Scene(name="mitsuba-occlusion",
                           objects=(Segment((0.0, 0.3), (0.0, -0.3)),
                                    Segment((0.35, 0.2), (0.55, -0.1))),
                           spads=spads, capture=cap),
        "bunny": load_scene("Bunny").replace(spads=spads, capture=cap),
    }


def _steady(name: str, sc: Scene, full: bool, out: Path):
    from . import extruded_mitsuba as X

    t0 = time.perf_counter()
    spp = (1 << 22) if full else (1 << 20)
    m_mi, se_mi, n_pass = X.steady_state_2d_equivalent(sc, spp=spp, seeds=(0, 1),
                                                       half_height_m=HALF_HEIGHT_M,
                                                       return_passes=True)
    t_mi = time.perf_counter() - t0
    n = per_seed(2_000_000 if full else 300_000, full)
    runs, _ = seed_runs(sc, estimator="connect", samples=n, n_seeds=seeds_for(full))
    m_rn, se_rn = seed_stats(runs.sum(-1))
    a_inf = A.third_bounce_steady(sc)
    kappa = X.third_bounce_steady_finite_height(sc, HALF_HEIGHT_M) / a_inf
    ref, ref_se = kappa * m_rn, kappa * se_rn
    dof = welch_dof(se_mi, n_pass, ref_se, seeds_for(full))
    z = t_to_z((m_mi - ref) / np.sqrt(se_mi ** 2 + ref_se ** 2), dof)
    rel = m_mi / ref - 1
    test = _test_note(dof, seeds_for(full))
    fig = plots.steady_compare(out, f"mitsuba/steady/{name}", ref, ref_se, m_mi, se_mi,
                               ref_label="refnlos × κ", est_label="mitransient × π/2")
    notes = (f"{sc.spads.count} SPADs, extruded height ±{HALF_HEIGHT_M:g} m, mitransient "
             f"transient_path (llvm_ad_mono) {spp} spp per SPAD × 2 seeds ({t_mi:.0f} s); refnlos "
             f"connect {seeds_for(full)} seeds × {n:.2g} paths; bounce 3. Finite-height factor κ "
             f"{kappa.min():.5f} … {kappa.max():.5f}. Median rel. SE: mitransient "
             f"{np.median(se_mi / m_mi):.1e}, refnlos {np.median(se_rn / m_rn):.1e}; fraction "
             f"|z| ≤ 3: {np.mean(np.abs(z) <= 3):.2f}; max |rel. diff| {np.max(np.abs(rel)):.2e}. "
             + test)
    dt = time.perf_counter() - t0
    return [
        CaseResult(f"mitsuba/steady/{name}", "mitransient (extruded, ×π/2)",
                   "max over SPADs of |z| (time-integrated H, absolute)", float(np.max(np.abs(z))),
                   K_SIGMA, k=K_SIGMA, seconds=dt / 2, figures=[fig], notes=notes),
        CaseResult(f"mitsuba/steady/{name}/median", "mitransient (extruded, ×π/2)",
                   "median per-SPAD |relative difference|", float(np.median(np.abs(rel))),
                   MEDIAN_TARGET, seconds=dt / 2,
                   notes="Absolute value, no fitted scale factor (target 1 %)."),
    ]


@case("mitsuba/steady")
def steady(full: bool, out: Path):
    """Absolute steady-state agreement with mitransient: a segment, occlusion, the Bunny."""
    missing = _unavailable("mitsuba/steady")
    if missing:
        return missing
    res = []
    for name, sc in _scenes().items():
        if name != "segment" and not full:
            continue
        res += _steady(name, sc, full, out)
    return res


def mirror_scene(n_spads: int = 8) -> Scene:
    """A Lambertian segment facing the wall and a short mirror perpendicular to the wall above
    the laser spot (y = 0.8, outside the SPAD span): x_l → mirror → segment → x_s exists, the
    segment → mirror → x_s paths miss the SPAD span (so both tools sample every path type
    without a point-to-point connection through the mirror). Bounces 3–4, 1 cm bins."""
    return Scene(name="mitsuba-mirror",
                 objects=(Segment((0.3, 0.3), (0.3, -0.3)),
                          Segment((1.0, 0.95), (1.15, 0.95), material=Mirror())),
                 laser=LaserDevice(origin=(0.9, 0.0), target=(1.2, 0.8)),
                 spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(bounce_min=3, bounce_max=4, delta_t_m=0.01,
                                         n_bins=1000))


MIRROR_STRIP_M = 0.02


@case("mitsuba/steady_mirror")
def steady_mirror(full: bool, out: Path):
    """Absolute steady state of a diffuse + mirror scene, bounces 3-4 (mitransient max_depth 4)."""
    name = "mitsuba/steady_mirror"
    missing = _unavailable(name)
    if missing:
        return missing
    from . import extruded_mitsuba as X

    sc = mirror_scene(16 if full else 8)
    t0 = time.perf_counter()
    spp = (1 << 23) if full else (1 << 21)
    m_mi, se_mi, n_pass = X.steady_state_2d_equivalent(
        sc, spp=spp, seeds=(0, 1), half_height_m=HALF_HEIGHT_M, max_depth=4,
        strip_width_m=MIRROR_STRIP_M, return_passes=True)
    t_mi = time.perf_counter() - t0
    n = per_seed(2_000_000 if full else 300_000, full)
    runs, _ = seed_runs(sc, estimator="connect", samples=n, n_seeds=seeds_for(full))
    m_rn, se_rn = seed_stats(runs.sum(-1))
    h_inf = X.steady_with_mirrors(sc)
    h3 = X.steady_with_mirrors(sc, bounce_max=3)
    kappa = X.steady_with_mirrors(sc, HALF_HEIGHT_M) / h_inf
    # strip width: the Lambertian strip is the average of laser spots across it (Gauss, 3 nodes)
    t = np.asarray(sc.wall.tangent, float)
    x_l = A.laser_spot(sc)
    g = np.sqrt(3 / 5) * MIRROR_STRIP_M / 2
    h_strip = (5 * X.steady_with_mirrors(sc, laser_spot=x_l - g * t, n_nodes=4000)
               + 8 * X.steady_with_mirrors(sc, laser_spot=x_l, n_nodes=4000)
               + 5 * X.steady_with_mirrors(sc, laser_spot=x_l + g * t, n_nodes=4000)) / 18
    strip_err = float(np.max(np.abs(
        h_strip / X.steady_with_mirrors(sc, laser_spot=x_l, n_nodes=4000) - 1)))
    ref, ref_se = kappa * m_rn, kappa * se_rn
    dof = welch_dof(se_mi, n_pass, ref_se, seeds_for(full))
    z = t_to_z((m_mi - ref) / np.sqrt(se_mi ** 2 + ref_se ** 2), dof)
    rel = m_mi / ref - 1
    test = _test_note(dof, seeds_for(full))
    z_img = (m_rn - h_inf) / se_rn
    fig = plots.steady_compare(out, name, ref, ref_se, m_mi, se_mi,
                               ref_label="refnlos × κ", est_label="mitransient × π/2")
    notes = (f"{sc.spads.count} SPADs, Lambertian segment + perfect mirror, bounces 3-4 "
             f"(mirror paths {np.mean(1 - h3 / h_inf):.0%} of H), extruded height "
             f"±{HALF_HEIGHT_M:g} m, emitter strip {MIRROR_STRIP_M * 100:g} cm wide (its "
             f"error vs a line source, 3-node Gauss over the strip of the image-method H: "
             f"{strip_err:.1e}); mitransient transient_path max_depth 4, {spp} spp per SPAD × 2 "
             f"seeds ({t_mi:.0f} s, {n_pass} passes); refnlos connect {seeds_for(full)} seeds × "
             f"{n:.2g} paths. Image-method finite-height factor κ {kappa.min():.5f} … "
             f"{kappa.max():.5f}. Median rel. SE: mitransient {np.median(se_mi / m_mi):.1e}, "
             f"refnlos {np.median(se_rn / m_rn):.1e}; max |rel. diff| "
             f"{np.max(np.abs(rel)):.2e}. refnlos vs the image-method quadrature (infinite "
             f"height): max |rel. diff| {np.max(np.abs(m_rn / h_inf - 1)):.1e}, max |t| "
             f"{np.max(np.abs(z_img)):.2f} ({seeds_for(full) - 1} dof). " + test)
    dt = time.perf_counter() - t0
    return [
        CaseResult(name, "mitransient (extruded, ×π/2)",
                   "max over SPADs of |z| (time-integrated H, absolute)", float(np.max(np.abs(z))),
                   K_SIGMA, k=K_SIGMA, seconds=dt / 2, figures=[fig], notes=notes),
        CaseResult(f"{name}/median", "mitransient (extruded, ×π/2)",
                   "median per-SPAD |relative difference|", float(np.median(np.abs(rel))),
                   MEDIAN_TARGET, seconds=dt / 2,
                   notes="Absolute value, no fitted scale factor (target 1 %)."),
    ]


def _versus_mitransient(out, name, H_mi, H, l2_noise, label, noise_name, t0, notes):
    """The case ``name``: rel. L2 of ``H`` against mitransient's ``H_mi`` beyond the noise L2
    ``l2_noise`` (removed in quadrature), with its figure; ``notes(l2)`` describes it."""
    l2 = float(np.linalg.norm(H - H_mi) / np.linalg.norm(H_mi))
    fig = plots.compare_H(out, name, H_mi, H, delta_t_m=0.01, ref_label="mitransient",
                          est_label=label)
    return CaseResult(name, "mitransient (extruded, ×π/2)",
                      f"rel. L2 of binned H beyond {noise_name} (Δt = 1 cm)",
                      excess_l2(l2, l2_noise), L2_TARGET_TRANSIENT,
                      seconds=time.perf_counter() - t0, figures=[fig], notes=notes(l2))


@case("mitsuba/transient")
def transient(full: bool, out: Path):
    """refnlos extruded=True vs mitransient, bin by bin (1 cm bins)."""
    missing = _unavailable("mitsuba/transient/segment")
    if missing:
        return missing
    from . import extruded_mitsuba as X

    names = ("segment", "occlusion", "bunny") if full else ("segment",)
    res = []
    for nm in names:
        sc = _scenes()[nm]
        if not full:
            sc = sc.replace(spads=SpadArray(count=2))
        t0 = time.perf_counter()
        # 8 mitransient seeds at a quarter of the spp each (the cost of the earlier 2 seeds):
        # the per-bin variance of the reference then has 7 dof, so its noise L2 (removed in
        # quadrature below) is itself known to a few per cent
        n_mi_seeds = 8
        spp = ((1 << 23) if full else (1 << 22)) // 4
        Hs = [X.render_extruded(sc, spp=spp, seed=s, half_height_m=HALF_HEIGHT_M)
              for s in range(n_mi_seeds)]
        H_mi = np.mean(Hs, axis=0)
        se_mi = np.std(Hs, axis=0, ddof=1) / math.sqrt(n_mi_seeds)
        n = per_seed(4_000_000 if full else 1_000_000, full)
        runs, _ = seed_runs(sc, estimator="connect", samples=n, extruded=True,
                            n_seeds=seeds_for(full))
        m_rn, se_rn = seed_stats(runs)
        norm = np.linalg.norm(H_mi)
        l2_noise = float(np.sqrt(np.sum(se_rn ** 2 + se_mi ** 2)) / norm)
        mi_alone = np.sqrt(np.sum(se_mi ** 2)) / norm
        res.append(_versus_mitransient(
            out, f"mitsuba/transient/{nm}", H_mi, m_rn, l2_noise, "refnlos extruded",
            "both renders' seed noise", t0,
            lambda l2: (f"{sc.spads.count} SPADs, bounce 3, 1 cm bins; mitransient {spp} spp × "
                        f"{n_mi_seeds} seeds (finite height ±{HALF_HEIGHT_M:g} m), refnlos "
                        f"extruded connect {seeds_for(full)} seeds × {n:.2g} paths. "
                        f"√(L2² − L2_noise²): measured L2 {l2:.3e}, noise-predicted L2 (both "
                        f"renders' seed SE) {l2_noise:.3e} (mitransient alone {mi_alone:.3e}, "
                        f"refnlos alone {np.sqrt(np.sum(se_rn ** 2)) / norm:.3e}).")))
        # refnlos's default for this bounce: the extruded quadrature (no variance) against
        # the same mitransient renders
        t0 = time.perf_counter()
        H_q = refnlos.render(sc, samples=1, estimator="deterministic", extruded=True).H
        res.append(_versus_mitransient(
            out, f"mitsuba/transient/{nm}/quadrature", H_mi, H_q, mi_alone,
            "refnlos extruded quadrature", "mitransient's seed noise", t0,
            lambda l2: ("refnlos estimator='deterministic' (auto's choice) with extruded=True: "
                        "the bounce-3 quadrature with each leg's delay law added exactly. "
                        f"√(L2² − L2_noise²): measured L2 {l2:.3e}, mitransient's seed noise "
                        f"{mi_alone:.3e}.")))
    return res

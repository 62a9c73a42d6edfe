"""The quantitative checks of every figure (thresholds derived in each rule) and run_figure.

Part of :mod:`validation.paper` (split by concern from the former single module).
"""
from __future__ import annotations

import math
import time
from typing import Callable, Dict, List

import numpy as np

from .specs import BAND_M, FIGURES, FigureSpec, RAYLEIGH_CONTRAST
from .metrics import (BUNNY_EAR_BOX, BUNNY_HEAD_BOX, band_energy_fraction, bunny_feature_contrast,
                      distance_map, facet_modulation, line_sharpness, localisation_gain,
                      mirror_points, normal_hits_aperture, profile_peaks, relative_field_error,
                      sample_segments, scene_segments, segment_uniformity, segment_visibility,
                      specular_paths)
from .runner import (REFUTED, Check, FigureResult, Runner, _run_fig13, _run_fig14, _run_fig8,
                     _run_standard)


def _dist(res: FigureResult, i: int = 0, segments=None):
    r = res.panels[i].recon
    if segments is None:
        scene = res.captures[res.panels[i].capture_key][0]
        segments = scene_segments(scene)
    return distance_map(r.x_m, r.y_m, segments)


def display_contrast(image: np.ndarray, dist: np.ndarray, band_m: float = BAND_M) -> float:
    """Contrast of the *displayed* picture (Flatland's normalisation, REFERENCE §5: by the maximum
    for magnitude images, min–max for the signed Laplacian / LoG images): mean displayed value
    within ``band_m`` of the geometry / median displayed value elsewhere."""
    from refnlos.io.images import tone_map

    v = tone_map(image, "linear")
    bg = float(np.median(v[dist > band_m]))
    return float(v[dist <= band_m].mean() / max(bg, 1e-6))


def checks_fig4(res: FigureResult) -> None:
    scene = res.captures[res.panels[0].capture_key][0]
    cap = res.captures[res.panels[0].capture_key][1]
    d = _dist(res)
    seg = scene_segments(scene)[0]
    fr, dc, sharp = {}, {}, {}
    for p in res.panels:
        r = p.recon
        fr[p.label] = band_energy_fraction(r.image, d)
        dc[p.label] = display_contrast(r.image, d)
        sharp[p.label] = line_sharpness(r.image, r.x_m, r.y_m, seg[0], seg[1], d,
                                        signed=r.complex_image is None)
    lap, log_, ph = (p.label for p in res.panels)
    # predicted phasor envelope width: the time τ = |x_l − x| + |x − s| changes across the line
    # at |∂τ/∂u| = |n·(x − x_l)/|x − x_l| + n·(x − s)/|x − s||; a Gaussian pulse of σ in time is
    # a Gaussian of σ / |∂τ/∂u| across the line (FWHM 2.355 σ / ⟨|∂τ/∂u|⟩ over the SPADs)
    rec_ph = res.panels[2].scene.reconstruction
    c = 0.5 * (seg[0] + seg[1])
    tng = (seg[1] - seg[0]) / np.linalg.norm(seg[1] - seg[0])
    nrm = np.array([-tng[1], tng[0]])
    xl = np.asarray(cap.laser_points[0], float)
    sp = np.asarray(cap.spad_points, float)
    dtau = np.abs(nrm @ (c - xl) / np.linalg.norm(c - xl)
                  + ((c - sp) @ nrm) / np.linalg.norm(c - sp, axis=1))
    pred_ph = 2 * math.sqrt(2 * math.log(2)) * float(rec_ph.sigma_m) / float(dtau.mean())
    res.numbers.update({
        "energy_within_2cm": fr, "display_contrast": dc,
        "fwhm_envelope_m": {k: v["fwhm_envelope_m"] for k, v in sharp.items()},
        "fwhm_signed_m": {k: v["fwhm_signed_m"] for k, v in sharp.items()},
        "ridge_rms_m": {k: v["ridge_rms_m"] for k, v in sharp.items()},
        "snr": {k: v["snr"] for k, v in sharp.items()},
        "phasor_envelope_fwhm_predicted_m": pred_ph})
    res.checks += [
        Check("fig4 energy-within-2cm phasor / Laplacian", fr[ph] / fr[lap], ">", 1.0,
              "the phasor filter band-passes the data in time before backprojection; the 3x3 "
              "Laplacian high-passes the backprojected image, its ellipse tails and noise alike"),
        Check("fig4 SNR of the line phasor / Laplacian", sharp[ph]["snr"] / sharp[lap]["snr"],
              ">", 1.0, "as above; SNR = (mean |I| on the line − background mean) / background "
              "std, a signal-to-artefact ratio here (the background is backprojection "
              "artefacts: the same at 1e5 and 1e6 paths)"),
        Check("fig4 displayed contrast phasor / LoG (display only)", dc[ph] / dc[log_], ">", 1.0,
              "the phasor image is a magnitude (background 0); a signed image-space filter "
              "leaves the background at its mid-level in Flatland's min–max display",
              kind="display"),
        Check("fig4 displayed contrast phasor / Laplacian (display only)", dc[ph] / dc[lap], ">",
              1.0, "as above", kind="display"),
        Check("fig4 the paper's 'the phasor filter gives the sharpest image', against the LoG: "
              "line width (envelope FWHM) phasor / LoG", sharp[ph]["fwhm_envelope_m"]
              / sharp[log_]["fwhm_envelope_m"], "<", 1.0,
              f"REFUTED by this reproduction: the LoG (σ = 1.5 px = 5.9 mm) acts on a "
              f"backprojection with 3 mm time bins; the phasor field's envelope is its σ = 3 cm "
              f"pulse mapped across the line, FWHM ≈ 2.355 σ / ⟨|∂τ/∂u|⟩ = "
              f"{pred_ph * 1000:.0f} mm for this geometry", expect=REFUTED),
        Check("fig4 phasor envelope FWHM / its prediction 2.355 σ / ⟨|∂τ/∂u|⟩, |ratio − 1|",
              abs(sharp[ph]["fwhm_envelope_m"] / pred_ph - 1.0), "<", 0.25,
              "the incoherent-sum estimate ignores the phase variation across SPADs, which "
              "narrows the coherent sum somewhat; 25 %")]


def checks_fig5(res: FigureResult) -> None:
    scene = res.captures[res.panels[0].capture_key][0]
    r = res.panels[0].recon
    segs = scene_segments(scene)
    dists = [distance_map(r.x_m, r.y_m, s[None]) for s in segs]
    vis = segment_visibility(r.image, dists)
    ap = (scene.spads.start[1], scene.spads.end[1])
    pred = [normal_hits_aperture(s[0], s[1], scene.wall.p0[0], ap) for s in segs]
    res.numbers.update({"segment_visibility": vis, "normal_hits_aperture": pred})
    vis_in = min(v for v, p in zip(vis, pred) if p)
    vis_out = max([v for v, p in zip(vis, pred) if not p] or [0.0])
    res.checks.append(Check(
        "fig5 dimmest in-aperture segment / brightest out-of-aperture segment",
        vis_in / max(vis_out, 1e-12), ">", 1.0,
        "a diffuse segment whose normal ray hits the wall inside the SPAD aperture is "
        "reconstructed, one whose normal points outside it falls in the missing cone"))


def checks_fig6(res: FigureResult) -> None:
    d = _dist(res)
    g = {p.label: localisation_gain(p.recon.image, d) for p in res.panels}
    a, b = (p.recon.normalized().ravel() for p in res.panels)
    corr = float(np.corrcoef(a, b)[0, 1])
    res.numbers.update({"localisation_gain": g, "correlation": corr})
    for lab, v in g.items():
        res.checks.append(Check(f"fig6 localisation gain ({lab})", v, ">", 1.0,
                                "mean |I| within 2 cm of the Bunny above the mean elsewhere "
                                "(1 = no information on the object's location)"))


def checks_fig7(res: FigureResult) -> None:
    out = {}
    for p in res.panels:
        r = p.recon
        iy = int(np.argmin(np.abs(r.y_m)))
        line = r.image[max(iy - 2, 0):iy + 3].mean(axis=0)
        sel = r.x_m < 1.2
        out[p.label] = profile_peaks(line[sel], r.x_m[sel], min_rel=1e-4)[:6]
    conf, tg = (p.label for p in res.panels)
    res.numbers["peaks_along_y0"] = out
    # confocal camera: the segment at x = 0.4 and its image through the wall-segment cavity
    # (bounce 5: x = 1.2 - 2 * 0.8 = -0.4)
    c = out[conf]
    res.checks.append(Check("fig7 confocal camera: |brightest peak x − 0.4| (m)",
                            abs(c[0][0] - 0.4) if c else math.inf, "<", 0.03,
                            "the confocal camera focuses the third bounce on the segment "
                            "(x = 0.4 m); tolerance 3 cm ≈ λ"))
    sec = [x for x, v in c[1:] if x < 0.2]
    res.checks.append(Check("fig7 confocal camera: |inter-reflection peak x − (−0.4)| (m)",
                            abs(sec[0] + 0.4) if sec else math.inf, "<", 0.05,
                            "bounce 5 (wall → segment → wall → segment) looks like a segment "
                            "1.6 m behind the wall, x = −0.4 m"))
    # time-gated camera at t = 0: focuses the virtual laser spot mirrored by the segment,
    # x = 2 * 0.4 - 1.2 = -0.4
    t = out[tg]
    res.checks.append(Check("fig7 time-gated camera (t=0): |brightest peak x − (−0.4)| (m)",
                            abs(t[0][0] + 0.4) if t else math.inf, "<", 0.05,
                            "at gate 0 the time-gated camera images where the light seems to "
                            "come from: the laser spot mirrored by the segment line, x = −0.4 m"))


def checks_fig8(res: FigureResult) -> None:
    from refnlos.scene.facets import FLATLAND_MODIFIABLE_SEGMENTS

    base = np.array(FLATLAND_MODIFIABLE_SEGMENTS["Three segments"], float)  # vertical, upper, lower
    names = ("vertical", "upper", "lower")
    scene4 = res.captures[res.panels[1].capture_key][0]
    facets = scene_segments(scene4)                          # 3 × 26 facets, in base order
    nf = len(facets) // 3
    s1 = base[0]                                             # (0, 0.2)–(0, −0.2): first segment
    r3, r4, ra, rv = (p.recon for p in res.panels)
    x, y = r3.x_m, r3.y_m
    lam = float(scene4.reconstruction.wavelength_m)
    X, Y = np.meshgrid(x, y)
    e3, e4 = (np.asarray(r.image, np.float64) ** 2 for r in (r3, r4))

    def frac(e, m):
        return float(e[m].sum() / e.sum())

    def peak(r, mask=None):
        img = np.where(X < 1.15, np.asarray(r.image, float), 0.0)
        if mask is not None:
            img = np.where(mask, img, 0.0)
        iy, ix = np.unravel_index(int(np.argmax(img)), img.shape)
        return np.array([x[ix], y[iy]])

    p3, p4 = peak(r3), peak(r4)
    d_true = distance_map(x, y, facets)
    # -- where the paper's 4th-bounce energy goes -----------------------------------------------
    bins = ((0, 0.01), (0.01, 0.02), (0.02, 0.05), (0.05, 0.1), (0.1, 0.3), (0.3, math.inf))
    energy_by_distance = {f"{lo * 100:g}-{hi * 100:g} cm": {
        "3rd": frac(e3, (d_true >= lo) & (d_true < hi)),
        "4th": frac(e4, (d_true >= lo) & (d_true < hi))} for lo, hi in bins}
    per_seg = {}
    for k, name in enumerate(names):
        a, b = base[k]
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([-t[1], t[0]])
        n = n if n[0] > 0 else -n                             # toward the wall
        rel = np.stack([X - a[0], Y - a[1]], -1)
        off, along = rel @ n, (rel @ t) / np.linalg.norm(b - a)
        dk = distance_map(x, y, facets[k * nf:(k + 1) * nf])
        inside = (along > 0) & (along < 1) & (d_true > BAND_M)
        behind = inside & (off < -BAND_M) & (off > -0.06)
        near = (dk <= 0.03) & (along > 0.05) & (along < 0.95)
        per_seg[name] = {
            "on_2cm": {"3rd": frac(e3, dk <= BAND_M), "4th": frac(e4, dk <= BAND_M)},
            "behind_2_6cm": {"3rd": frac(e3, behind), "4th": frac(e4, behind)},
            "offset_toward_wall_m": {
                lab: float((e * off)[near].sum() / e[near].sum()) for lab, e in
                (("3rd", e3), ("4th", e4))}}
    # mirror images of each segment about every other segment's line
    mirror_masks = {}
    for kb in range(3):
        for ka in range(3):
            if ka != kb:
                img = mirror_points(facets[ka * nf:(ka + 1) * nf].reshape(-1, 2),
                                    *base[kb]).reshape(-1, 2, 2)
                mirror_masks[f"{names[ka]} about {names[kb]}"] = distance_map(x, y, img) <= BAND_M
    mirror_energy = {}
    union = {excl: np.zeros(X.shape, bool) for excl in (BAND_M, lam)}
    for key, m in mirror_masks.items():
        mirror_energy[key] = {}
        for excl in (BAND_M, lam):
            mm = m & (d_true > excl)
            union[excl] |= mm
            mirror_energy[key][f"beyond {excl * 100:g} cm"] = {"3rd": frac(e3, mm),
                                                               "4th": frac(e4, mm)}
    mirror_union = {f"beyond {excl * 100:g} cm": {"3rd": frac(e3, m), "4th": frac(e4, m)}
                    for excl, m in union.items()}
    # -- can the specular condition be met? ----------------------------------------------------
    spads = np.asarray(res.captures[res.panels[1].capture_key][1].spad_points, float)
    lspot = np.asarray(res.captures[res.panels[1].capture_key][1].laser_points[0], float)
    A, nA, ia = sample_segments(base, 200)
    sp_lines = specular_paths(A, nA, base, spads, lspot, base, source_segment=ia)
    A, nA, ia = sample_segments(facets, 8)
    sp_fac = specular_paths(A, nA, facets, spads, lspot, facets, source_segment=ia)
    seg_a, seg_b = ia[sp_fac["ia"]] // nf, sp_fac["ib"] // nf
    cross = seg_a != seg_b
    adjacent = (np.abs(ia[sp_fac["ia"]] - sp_fac["ib"]) == 1) & ~cross
    ix = np.clip(np.round((sp_fac["image"][:, 0] - x[0]) / (x[1] - x[0])).astype(int), 0,
                 len(x) - 1)
    iy = np.clip(np.round((sp_fac["image"][:, 1] - y[0]) / (y[1] - y[0])).astype(int), 0,
                 len(y) - 1)
    cross_mask = np.zeros(X.shape, bool)
    cross_mask[iy[cross], ix[cross]] = True
    from scipy.ndimage import binary_dilation

    cross_mask = binary_dilation(cross_mask, iterations=3) & (d_true > lam)
    def toward_wall(k):
        t = (base[k][1] - base[k][0]) / np.linalg.norm(base[k][1] - base[k][0])
        n = np.array([-t[1], t[0]])
        return n if n[0] > 0 else -n

    groove_depth = np.array([-(img - base[k][0]) @ toward_wall(k) for img, k in
                             zip(sp_fac["image"][adjacent], seg_b[adjacent])])
    specular = {
        "tested_triples_lines": int(len(sample_segments(base, 200)[0]) * 3 * len(spads)),
        "valid_between_segment_lines": int(len(sp_lines["ia"])),
        "facet_triples_valid": int(len(sp_fac["ia"])),
        "facet_share_adjacent_facets_same_groove": float(adjacent.mean()) if len(adjacent) else 0.0,
        "facet_share_between_segments": float(cross.mean()) if len(cross) else 0.0,
        "groove_image_depth_behind_segment_line_m": [float(groove_depth.min()), float(groove_depth.max())]
        if len(groove_depth) else [],
        "cross_segment_image_centroid": sp_fac["image"][cross].mean(0).tolist() if cross.any()
        else [],
        "cross_segment_image_energy": {"3rd": frac(e3, cross_mask), "4th": frac(e4, cross_mask)}}
    # -- the variant: a mirror on the line through the laser spot -------------------------------
    scene_v = res.captures[res.panels[3].capture_key][0]
    mseg = scene_segments(scene_v)[-1]
    image_geom = mirror_points(facets.reshape(-1, 2), *mseg).reshape(-1, 2, 2)
    d_img = distance_map(x, y, image_geom)
    d_real_v = distance_map(x, y, np.concatenate([facets, mseg[None]]))
    away = d_real_v > lam
    pv = peak(rv, away)
    iyv, ixv = int(np.argmin(np.abs(y - pv[1]))), int(np.argmin(np.abs(x - pv[0])))
    loc_err = float(d_img[iyv, ixv])
    ev = np.asarray(rv.image, np.float64) ** 2
    at_image = (d_img <= BAND_M) & away
    lpts = facets.reshape(-1, 2)
    mismatch = float(np.max(np.abs(np.linalg.norm(lpts - lspot, axis=1)
                                   - np.linalg.norm(image_geom.reshape(-1, 2) - lspot, axis=1))))
    A, nA, ia = sample_segments(facets, 8)
    sp_v = specular_paths(A, nA, mseg[None], spads, lspot, np.concatenate([facets, mseg[None]]))
    variant = {
        "mirror_segment": mseg.tolist(),
        "laser_leg_mismatch_max_m": mismatch,
        "specular_triples_via_mirror": int(len(sp_v["ia"])),
        "spads_seeing_the_mirror_image": int(np.unique(sp_v["js"]).size),
        "peak_away_from_real_geometry": pv.tolist(),
        "peak_value_over_image_max": float(np.asarray(rv.image)[iyv, ixv] / np.max(rv.image)),
        "peak_distance_to_mirror_image_m": loc_err,
        "energy_at_mirror_image": {"variant": frac(ev, at_image), "paper 4th": frac(e4, at_image),
                                   "paper 3rd": frac(e3, at_image)}}
    # intensity-weighted x of the image near the first segment (|y| < 0.15, within 5 cm)
    d1 = distance_map(x, y, base[:1])
    near = (d1 < 0.05) & (np.abs(Y) < 0.15)
    xbar = [float(((np.asarray(r.image, float) ** 2) * X)[near].sum()
                  / (np.asarray(r.image, float) ** 2)[near].sum()) for r in (r3, r4, ra)]
    res.numbers.update({
        "peak_3rd": p3.tolist(), "peak_4th": p4.tolist(),
        "xbar_near_first_segment": dict(zip(("3rd", "4th", "all"), xbar)),
        "energy_by_distance_from_geometry": energy_by_distance,
        "energy_per_segment": per_seg,
        "energy_on_mirror_images_of_segments": mirror_energy,
        "energy_on_mirror_images_union": mirror_union,
        "specular_configurations": specular,
        "mirror_variant": variant})
    res.checks += [
        Check("fig8 4th-bounce minus 3rd-bounce image position at the first segment, x (m)",
              xbar[1] - xbar[0], "<", 0.0,
              "a fourth-bounce path l → A → B → s through a diffuse B is focused near its last "
              "scatterer B, delayed by r_lA + r_AB − r_lB ≥ 0 (triangle inequality): the "
              "confocal camera places it on or behind the geometry, away from the wall"),
        Check("fig8 4th-bounce peak x − first-segment x (m)", float(p4[0] - s1[0][0]), "<", 0.0,
              "same delay argument: the 4th-bounce peak lies behind the first segment's line"),
        Check("fig8 paper geometry: specular paths l → A → B* → s between the three segments' "
              "lines", float(specular["valid_between_segment_lines"]), "<", 0.5,
              f"the stationary point of r_AB + r_Bs (mirror law on B's line) must lie on B and "
              f"be seen from the SPADs for the 4th bounce to image A' (A mirrored about B); "
              f"tested {specular['tested_triples_lines']} (A, B, SPAD) triples, visibility and "
              f"lit sides included: none exists in the Z geometry"),
        Check("fig8 paper config: energy on the mirror images of the segments about each "
              "other's lines (beyond λ of the geometry), 4th / 3rd bounce",
              mirror_union[f"beyond {lam * 100:g} cm"]["4th"]
              / max(mirror_union[f"beyond {lam * 100:g} cm"]["3rd"], 1e-30), "<", 1.0,
              "no specular configuration, so no 4th-bounce image there: its energy is at or "
              "below the 3rd-bounce image's (side lobes and noise) at the same voxels; within λ "
              "of the geometry the voxels belong to the segments' own images (point spread ≈ λ)"),
        Check("fig8 VARIANT: distance of the 4th-bounce peak (beyond λ of any real surface) "
              "from the analytic mirror image of the object (m)", loc_err, "<", lam / 2,
              "the mirror lies on a line through the laser spot, so |l − A| = |l − A'|: the "
              "specular paths arrive at |l − A| + |A' − s|, exactly the confocal camera's time "
              "for the voxel A'; tolerance λ/2 = 2 cm"),
        Check("fig8 VARIANT: energy within 2 cm of the mirror image, variant / paper 4th bounce",
              variant["energy_at_mirror_image"]["variant"]
              / max(variant["energy_at_mirror_image"]["paper 4th"], 1e-30), ">", 1.0,
              "with a specular second scatterer the mirror image of the object is formed; "
              "without it (the paper's diffuse Z) nothing is there")]


def checks_fig9(res: FigureResult) -> None:
    C = {}
    periods = {"1.47 cm facets": 2 * 1.5 / 102, "5 cm facets": 2 * 1.5 / 30}
    for p in res.panels:
        fs, lam = p.label.split(", ")
        r = p.recon
        C[p.label] = {name: facet_modulation(r.image, r.x_m, r.y_m, 0.8, per, (-1.2, -0.05),
                                             0.5 * per + 0.02) for name, per in periods.items()}
    res.numbers["facet_modulation"] = C
    own = {k: v[k.split(", ")[0]] for k, v in C.items() if not k.startswith("no facets")}
    res.numbers["own_period_modulation"] = own
    res.checks += [
        Check("fig9 1.47 cm facets at λ = 2 cm: modulation", own["1.47 cm facets, λ = 2cm"], ">",
              RAYLEIGH_CONTRAST, "resolved: fundamental modulation above the Rayleigh dip 0.10"),
        Check("fig9 1.47 cm facets at λ = 6 cm: modulation", own["1.47 cm facets, λ = 6cm"], "<",
              RAYLEIGH_CONTRAST, "not resolved: the 2.9 cm facet period is below λ = 6 cm"),
        Check("fig9 5 cm facets at λ = 6 cm: modulation", own["5 cm facets, λ = 6cm"], ">",
              RAYLEIGH_CONTRAST, "resolved: the 10 cm facet period is above λ = 6 cm"),
        Check("fig9 5 cm facets at λ = 10 cm / λ = 2 cm modulation",
              own["5 cm facets, λ = 10cm"] / max(own["5 cm facets, λ = 2cm"], 1e-12), "<", 1.0,
              "longer virtual wavelengths resolve less"),
    ]
    for lam in ("2cm", "6cm", "10cm"):
        v = C[f"no facets, λ = {lam}"]["1.47 cm facets"]
        res.checks.append(Check(f"fig9 plain segment at λ = {lam}: modulation at the 2.9 cm "
                                "period (control)", v, "<", RAYLEIGH_CONTRAST,
                                "no facets, no periodic component"))


def _uniformity_checks(res: FigureResult, order: List[int], prefix: str, rule: str) -> None:
    d = _dist(res)
    seg = scene_segments(res.captures[res.panels[0].capture_key][0])[0]
    u = [segment_uniformity(p.recon.image, p.recon.x_m, p.recon.y_m, seg[0], seg[1])
         for p in res.panels]
    g = [localisation_gain(p.recon.image, d) for p in res.panels]
    res.numbers["segment_uniformity"] = {p.label: v for p, v in zip(res.panels, u)}
    res.numbers["localisation_gain"] = {p.label: v for p, v in zip(res.panels, g)}
    for a, b in zip(order[:-1], order[1:]):
        res.checks.append(Check(f"{prefix} uniformity '{res.panels[a].label}' / "
                                f"'{res.panels[b].label}'", u[a] / max(u[b], 1e-12), ">", 1.0,
                                rule))


def checks_fig10(res: FigureResult) -> None:
    d = _dist(res)
    seg = scene_segments(res.captures[res.panels[0].capture_key][0])[0]
    clutter = {p.label: 1.0 - band_energy_fraction(p.recon.image, d) for p in res.panels}
    res.numbers["energy_outside_2cm"] = clutter
    res.numbers["segment_uniformity"] = {
        p.label: segment_uniformity(p.recon.image, p.recon.x_m, p.recon.y_m, seg[0], seg[1])
        for p in res.panels}
    dif, mid, low, mir = (p.label for p in res.panels)
    rule = ("backprojection assumes light scattered into every direction; a narrow lobe sends "
            "each segment point's light to few SPADs, whose ellipses are not cancelled by "
            "the others: more energy off the segment (arcs)")
    res.checks += [
        Check("fig10 energy off the segment: mirror / rough σ = 0.2", clutter[mir] / clutter[low],
              ">", 1.0, rule),
        Check("fig10 energy off the segment: rough σ = 0.2 / diffuse", clutter[low] / clutter[dif],
              ">", 1.0, rule),
        Check("fig10 |energy off the segment: rough σ = 0.4 / diffuse − 1|",
              abs(clutter[mid] / clutter[dif] - 1.0), "<", 0.05,
              "the σ = 0.4 lobe (normal distribution sech²(θ/2σ²), 2σ² = 0.32 rad, reflected "
              "lobe ≈ 60° wide) is wider than the ±23° the SPAD aperture subtends: "
              "indistinguishable from diffuse")]


def checks_fig11(res: FigureResult) -> None:
    d = _dist(res)
    g = {p.label: localisation_gain(p.recon.image, d) for p in res.panels}
    res.numbers["localisation_gain"] = g
    for fs in ("10 cm", "3.33 cm", "2 cm"):
        res.checks.append(Check(f"fig11 {fs} facets: gain diffuse / mirror",
                                g[f"{fs}, diffuse"] / g[f"{fs}, mirror"], ">", 1.0,
                                "diffuse facets scatter toward every SPAD, mirror facets only "
                                "along their specular directions"))


def checks_fig12(res: FigureResult) -> None:
    _uniformity_checks(res, [0, 1, 2], "fig12",
                       "the relay wall must scatter the laser spot and the hidden light in every "
                       "direction; a rough-mirror wall (σ 0.4, then σ 0.2) sends it into a lobe "
                       "around the specular direction and only part of the segment is imaged")
    sig = [float(np.abs(p.recon.complex_image).max()) if p.recon.complex_image is not None
           else float(p.recon.image.max()) for p in res.panels]
    res.numbers["peak_field"] = {p.label: v for p, v in zip(res.panels, sig)}
    res.checks.append(Check("fig12 σ = 0.2 wall: image peak, laser aimed at y = −0.25 / y = 0",
                            sig[3] / max(sig[2], 1e-30), ">", 1.0,
                            "aimed at y = −0.25 m the wall's specular reflection of the laser "
                            "hits the segment (mirror path (0, −0.6) → (1.2, −0.25) → (0, 0.1)); "
                            "aimed at y = 0 it passes above it (y = 0.6)"))


def checks_fig13(res: FigureResult) -> None:
    ref = res.panels[0].recon
    errs = {}
    for p in res.panels[1:]:
        errs[p.label] = relative_field_error(p.recon.complex_image, ref.complex_image)
    jit = res.panels[1].recon
    # the noise part relative to the jitter-only image (same blur), linear in H
    nerr = {p.label: relative_field_error(p.recon.complex_image, jit.complex_image)
            for p in res.panels[2:]}
    res.numbers.update({"relative_error_vs_reference": errs,
                        "relative_noise_error_vs_jitter_only": nerr})
    ratio = nerr["High noise"] / nerr["Low noise"]
    res.numbers["noise_error_ratio_high_low"] = ratio
    res.checks += [
        Check("fig13 noise error ratio (5e4 vs 5e5 photons) / √10", ratio / math.sqrt(10), ">",
              0.8, "Poisson counts: the image is linear in H, the noise std grows as √M_p, "
                   "the signal as M_p, so the relative error scales as 1/√M_p (×√10)"),
        Check("fig13 noise error ratio (5e4 vs 5e5 photons) / √10 ", ratio / math.sqrt(10), "<",
              1.25, "as above (upper bound)")]


def checks_fig14(res: FigureResult) -> None:
    from refnlos.scene.builtin import builtin_scene

    segs = scene_segments(builtin_scene("Bunny"))
    r1 = res.panels[0].recon
    d = distance_map(r1.x_m, r1.y_m, segs)
    out = {}
    for name, box in (("ear", BUNNY_EAR_BOX), ("head", BUNNY_HEAD_BOX)):
        out[name] = {p.label: bunny_feature_contrast(p.recon.image, p.recon.x_m, p.recon.y_m,
                                                     d, box) for p in res.panels}
    res.numbers["feature_contrast"] = out
    res.numbers["feature_level_vs_image_max"] = {
        name: {p.label: bunny_feature_contrast(p.recon.image, p.recon.x_m, p.recon.y_m, d, box,
                                               relative_to_max=True) for p in res.panels}
        for name, box in (("ear", BUNNY_EAR_BOX), ("head", BUNNY_HEAD_BOX))}
    s, x = res.panels[0].label, res.panels[1].label
    for name in ("ear", "head"):
        res.checks.append(Check(f"fig14 {name} contrast: exhaustive / single spot",
                                out[name][x] / out[name][s], ">", 1.0,
                                "illuminating from 128 spots adds the directions that reach the "
                                "parts of the contour a single spot leaves in the missing cone"))


CHECKS: Dict[str, Callable[[FigureResult], None]] = {
    "fig4": checks_fig4, "fig5": checks_fig5, "fig6": checks_fig6, "fig7": checks_fig7,
    "fig8": checks_fig8, "fig9": checks_fig9, "fig10": checks_fig10, "fig11": checks_fig11,
    "fig12": checks_fig12, "fig13": checks_fig13, "fig14": checks_fig14}

RUNNERS: Dict[str, Callable[[FigureSpec, Runner], FigureResult]] = {
    "fig8": _run_fig8, "fig13": _run_fig13, "fig14": _run_fig14}


def run_figure(key: str, runner: Runner) -> FigureResult:
    """Render, reconstruct and check one figure (no files written)."""
    if key not in FIGURES:
        raise ValueError(f"--figure: {key!r} is not one of {', '.join(FIGURES)}")
    spec = FIGURES[key]
    t0 = time.perf_counter()
    res = RUNNERS.get(key, _run_standard)(spec, runner)
    CHECKS[key](res)
    res.wall_s = time.perf_counter() - t0
    return res



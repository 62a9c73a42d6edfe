"""Output: pictures, npz, the gallery README, metrics.json, and main().

Part of :mod:`validation.paper` (split by concern from the former single module).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

from .specs import ARTICLE_DIR, FIGURES
from .runner import (DISPLAY, HOLDS, NOISE_FIGURES, NOISE_K, NOISE_SEEDS, REFUTED, FigureResult,
                     Runner)
from .checks import run_figure


def _fig(nrows, ncols, w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w * ncols, h * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def write_figure_png(res: FigureResult, path: Path, dpi: int = 80) -> None:
    from refnlos.plot._figure import save_figure
    from refnlos.plot.capture import plot_reconstruction

    spec = res.spec
    items = [(p, "linear") for p in res.panels] + [(res.panels[i], "log")
                                                   for i in spec.log_panels]
    n = len(items)
    ncols = spec.ncols
    nrows = -(-n // ncols)
    fig, axes = _fig(nrows, ncols, 4.3, 2.75)
    for i, (p, tone) in enumerate(items):
        ax = axes[i // ncols][i % ncols]
        plot_reconstruction(p.recon, ax, colorbar=False, tone=tone, log_decades=4.0)
        ax.set_title(p.label + (" (log, 4 decades)" if tone == "log" else ""), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
    for j in range(n, nrows * ncols):
        axes[j // ncols][j % ncols].set_axis_off()
    fig.suptitle(spec.title, fontsize=11)
    save_figure(fig, path, dpi=dpi)


def write_setup_png(res: FigureResult, path: Path, dpi: int = 80) -> None:
    from refnlos.plot._figure import save_figure
    from refnlos.plot.capture import plot_H
    from refnlos.plot.scene import plot_scene

    keys = [k for k in res.captures]
    labels = {}
    for p in res.panels:
        labels.setdefault(p.capture_key, p.label)
    ncols = min(len(keys), 3)
    groups = -(-len(keys) // ncols)
    fig, axes = _fig(2 * groups, ncols, 4.6, 2.5)
    for i, k in enumerate(keys):
        scene, cap = res.captures[k]
        ax_s = axes[2 * (i // ncols)][i % ncols]
        ax_h = axes[2 * (i // ncols) + 1][i % ncols]
        plot_scene(scene, ax_s, legend=False)
        ax_s.set_title(f"{labels.get(k, '')}: geometry", fontsize=8)
        plot_H(cap, ax_h, colorbar=False, laser_index=len(cap.laser_points) // 2
               if cap.mode == "exhaustive" else 0)
        ax_h.set_title(f"H ({cap.mode}{', laser spot 64 of 128' if cap.mode == 'exhaustive' else ''})",
                       fontsize=8)
        hit = np.nonzero(cap.H.reshape(-1, cap.H.shape[-1]).sum(axis=0))[0]
        if len(hit):
            t1 = min(cap.t_start_m + (hit[-1] + 1) * cap.delta_t_m, cap.t_start_m +
                     cap.n_bins * cap.delta_t_m)
            t0 = cap.t_start_m + hit[0] * cap.delta_t_m
            ax_h.set_xlim(max(0.0, t0 - 0.2), min(t1, t0 + 4.0))
        for ax in (ax_s, ax_h):
            ax.tick_params(labelsize=6)
            ax.xaxis.label.set_size(7)
            ax.yaxis.label.set_size(7)
    for j in range(len(keys), groups * ncols):
        axes[2 * (j // ncols)][j % ncols].set_axis_off()
        axes[2 * (j // ncols) + 1][j % ncols].set_axis_off()
    fig.suptitle(res.spec.title + " — setups and measurements", fontsize=10)
    save_figure(fig, path, dpi=dpi)


def write_npz(res: FigureResult, path: Path) -> None:
    arrays = {}
    r0 = res.panels[0].recon
    arrays["x_m"], arrays["y_m"] = r0.x_m, r0.y_m
    for i, p in enumerate(res.panels):
        arrays[f"image_{i}"] = p.recon.image.astype(np.float32)
    labels = [p.label for p in res.panels]
    for j, (k, (scene, cap)) in enumerate(res.captures.items()):
        H = cap.H if cap.mode != "exhaustive" else cap.H[len(cap.laser_points) // 2]
        arrays[f"H_{j}"] = np.asarray(H, np.float32)
    np.savez_compressed(path, labels=np.array(labels), **arrays)


def _fmt_params(scene, samples, mode, recon_scene=None) -> str:
    c = scene.capture
    r = (recon_scene if recon_scene is not None else scene).reconstruction
    filt = r.filter
    if filt == "phasor":
        filt += f" λ = {r.wavelength_m * 100:g} cm, σ = {r.sigma_m * 100:g} cm"
    return (f"{mode}, {scene.spads.count} SPADs y ∈ [{scene.spads.start[1]:g}, "
            f"{scene.spads.end[1]:g}], bounces [{c.bounce_min}, {c.bounce_max}], "
            f"Δt = {c.delta_t_m:g} m, N_t = {c.n_bins}, {samples:.3g} paths"
            f"{' per spot' if mode != 'single' else ''}, {c.estimator}; {r.camera} camera, "
            f"{filt}, {r.resolution[0]}×{r.resolution[1]}, t_g = {r.gate_time_m:g} m")


def figure_markdown(res: FigureResult) -> str:
    spec = res.spec
    k = spec.key
    lines = [f"## {spec.title}", "", spec.caption, "", findings_markdown(k, res.numbers), "",
             f"![{k}]({k}/{k}.png)", "",
             f"<details><summary>setups and H</summary>\n\n![{k} setup]({k}/{k}_setup.png)\n\n"
             "</details>", "",
             "| panel | configuration | parameters | render (s) | reconstruct (s) |",
             "|---|---|---|---|---|"]
    for p in res.panels:
        scene, cap = res.captures[p.capture_key]
        rt = f"{p.render_s:.1f}" if p.shared_with is None else f"shared ({p.shared_with})"
        params = _fmt_params(scene, p.samples, cap.mode, p.scene)
        if p.notes:
            params += f"; {p.notes}"
        lines.append(f"| {p.label} | `{p.config}` | {params} | {rt} | {p.recon_s:.1f} |")
    lines += ["", f"Figure wall time: {res.wall_s:.1f} s.", "", "Checks:", ""]
    for c in res.checks:
        flag = "" if c.as_expected else " **(unexpected)**"
        lines.append(f"- **{c.state.upper()}**{flag} {c.name}: {c.criterion()} — {c.rule}.")
    lines += ["", "Numbers: `" + json.dumps(_jsonable(res.numbers), ensure_ascii=False) + "`", ""]
    return "\n".join(lines)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        return round(float(v), 5)
    if isinstance(v, (int, np.integer)):
        return int(v)
    return v


#: What the reproduction shows, per figure (verified on the gallery's pictures and numbers).
FINDINGS: Dict[str, str] = {
    "fig5": "The vertical and the upper segments are reconstructed; the lower-left segment, "
            "whose normal ray meets the wall below the SPAD aperture, is nearly invisible "
            "(missing cone).",
    "fig6": "Both setups image the wall-facing contour of the Bunny (and its mirror image "
            "behind the planar wall, x > 1.2 m, inherent to backprojection from a line "
            "aperture); the confocal scan adds the upper ear and more of the back contour.",
    "fig9": "The 1.47 cm facets are resolved only at λ = 2 cm, the 5 cm facets at λ = 2 and "
            "6 cm, none at λ = 10 cm, and the plain segment shows no component at the facet "
            "period: the paper's result.",
    "fig10": "The diffuse and σ = 0.4 segments give the same image; σ = 0.2 and the perfect "
             "mirror put more energy off the segment (ellipse arcs of the few SPADs each point "
             "reaches). Here the segment is centred in front of the aperture, so even the "
             "mirror sends every point's specular ray into it and the segment stays visible.",
    "fig11": "Diffuse facets image the line at every facet size (the 10 cm facets as separate "
             "dashes); rough (σ = 0.4) facets are close to diffuse; mirror facets (a 45° "
             "zig-zag, i.e. 90° V-grooves) image it worst, with strong ellipse arcs.",
    "fig12": "A rough-mirror wall degrades the image: at σ = 0.4 the segment is still complete, "
             "at σ = 0.2 only the upper part, nearest the wall's specular reflection of the "
             "laser (which passes above the segment, at y = 0.6 m), stays lit. Aiming the laser "
             "so that this reflection hits the segment (y = −0.25) makes the image several "
             "times brighter and lights more of it.",
    "fig13": "Jitter of 160 ps (4.8 cm of OPL, comparable to λ = 6 cm) attenuates and blurs "
             "the phasor field but keeps the shape; 5e5 photons add little, 5e4 photons a "
             "visible speckle. The noise error grows by √10 from 5e5 to 5e4 photons, as "
             "Poisson statistics predict.",
    "fig14": "Illuminating all 128 points brings out the ear and the head, which a single "
             "laser spot at the wall centre leaves dim (their normals miss the directions that "
             "one spot lights).",
}


def _findings_fig4(n: dict) -> str:
    f, e, snr, rr = (n["fwhm_envelope_m"], n["energy_within_2cm"], n["snr"], n["ridge_rms_m"])
    lap, log_, ph = list(f)
    widest = max(f, key=f.get)
    word = "*widest*" if widest == ph else ("narrower than the " + widest)
    return (
        "As in the paper's picture, the 3×3 Laplacian leaves a low-contrast image with ringing "
        "arcs and the phasor filter a clean line on a black background. But measured fairly — "
        "every filter's line as an *envelope* (phasor |field|; the analytic-signal magnitude of "
        "the signed Laplacian / LoG sections), the measure of sharpness being the width of that "
        f"line-spread profile — the phasor line is the {word}: envelope FWHM "
        f"{f[ph] * 1e3:.1f} mm (predicted 2.355 σ / ⟨|∂τ/∂u|⟩ = "
        f"{n['phasor_envelope_fwhm_predicted_m'] * 1e3:.0f} mm from its σ = 3 cm pulse) vs "
        f"{f[log_] * 1e3:.1f} mm for the LoG (σ = 1.5 px = 5.9 mm) and {f[lap] * 1e3:.1f} mm "
        f"for the noise-dominated Laplacian. Energy within 2 cm: LoG {e[log_]:.2f}, phasor "
        f"{e[ph]:.2f}, Laplacian {e[lap]:.2f}; the line's signal-to-background ratio: LoG "
        f"{snr[log_]:.1f}, phasor {snr[ph]:.1f}, Laplacian {snr[lap]:.1f} (the background is "
        f"deterministic backprojection artefacts); ridge RMS: phasor {rr[ph] * 1e3:.1f} mm, LoG "
        f"{rr[log_] * 1e3:.1f} mm, Laplacian {rr[lap] * 1e3:.1f} mm. The checks below say which "
        "of the paper's comparisons hold at this noise: **'the phasor filter gives the sharpest "
        "image' is tested against the Laplacian and against the LoG separately; the displayed "
        "contrast (Flatland shows the signed LoG min–max, on a mid-grey background) is "
        "display-only.**")


def _findings_fig7(n: dict) -> str:
    c = n["peaks_along_y0"].get("Confocal camera", [])
    sec = [(x, v) for x, v in c[1:] if x < 0.2]
    copy = (f" (x = {sec[0][0]:.2f} m at {sec[0][1] * 100:.2g} % of the peak, log panel)"
            if sec else "")
    return ("The confocal camera focuses on the segment (x = 0.4 m); its wall–segment "
            f"inter-reflections appear as fainter copies 0.8 m further back each{copy}. The "
            "time-gated camera at t = 0 focuses the laser spot mirrored by the segment "
            "(x = −0.4 m), the 'infinity mirror' source.")


def _findings_fig8(n: dict) -> str:
    lam = "4 cm"
    ebd, ps, sp, mv = (n["energy_by_distance_from_geometry"], n["energy_per_segment"],
                       n["specular_configurations"], n["mirror_variant"])
    within = {k: ebd["0-1 cm"][k] + ebd["1-2 cm"][k] for k in ("3rd", "4th")}
    mu = n["energy_on_mirror_images_union"]
    r4 = {k: v["4th"] / max(v["3rd"], 1e-30) for k, v in mu.items()}
    far = [k for k in r4 if k != "beyond 2 cm"]
    far = far[0] if far else "beyond 2 cm"
    cse = sp["cross_segment_image_energy"]
    gd = sp["groove_image_depth_behind_segment_line_m"] or [float("nan")] * 2
    ea = mv["energy_at_mirror_image"]
    return (
        "**In the paper's configuration (diffuse Z, 1.54 cm facets) the 4th bounce does "
        f"not image a mirror reflection of the object.** {within['4th']:.0%} of its energy lies "
        f"within 2 cm of the faceted geometry (3rd bounce: {within['3rd']:.0%}): on the vertical "
        f"segment ({ps['vertical']['on_2cm']['4th']:.0%}) and the upper one "
        f"({ps['upper']['on_2cm']['4th']:.0%}), shifted "
        f"{-ps['vertical']['offset_toward_wall_m']['4th'] * 1e3:.0f} mm (vertical) and "
        f"{-ps['upper']['offset_toward_wall_m']['4th'] * 1e3:.0f} mm (upper) behind the surface "
        "(energy-weighted, within 3 cm), i.e. the inter-reflections inside the V-grooves and "
        "across the corner, imaged at their last scatterer. Specular paths l → A → B* → s "
        f"between the three segments' lines: {sp['valid_between_segment_lines']} of "
        f"{sp['tested_triples_lines']:,} tested (A, B, SPAD) triples (visibility and lit sides "
        "included). At the mirror images of the segments about each other, farther than "
        f"λ = {lam} from the geometry, the 4th-bounce energy is {r4[far]:.2g} × the 3rd-bounce "
        f"image's at the same voxels (counted from 2 cm: {r4.get('beyond 2 cm', float('nan')):.2g}"
        " ×). The facets do create specular paths: "
        f"{sp['facet_share_adjacent_facets_same_groove']:.0%} inside one groove, where the "
        "mirror image of a facet about its neighbour is the facet continued "
        f"{gd[0] * 100:.1f}–{gd[1] * 100:.1f} cm behind the segment, and "
        f"{sp['facet_share_between_segments']:.0%} between segments, whose 4th-bounce energy "
        f"is {cse['4th'] / max(cse['3rd'], 1e-30):.2g} × the 3rd bounce's there. "
        "**Variant (4th panel, not in the paper):** the same 4th-bounce configuration plus one "
        "flat Mirror on a line through the laser spot (so |x_l − A| = |x_l − A'| and the "
        "confocal camera times the mirror world exactly). Its 4th-bounce image peaks "
        f"{mv['peak_distance_to_mirror_image_m'] * 1e3:.1f} mm from the analytic mirror image of "
        f"the Z and puts {ea['variant']:.0%} of its energy within 2 cm of it (paper's "
        f"configuration: {ea['paper 4th']:.2%}): the mechanism behind the paper's statement needs "
        "a specular second scatterer whose specular point is seen from the aperture.")


#: findings whose numbers come from the run itself (res.numbers), never typed in
FINDINGS_FROM_NUMBERS: Dict[str, Callable[[dict], str]] = {
    "fig4": _findings_fig4, "fig7": _findings_fig7, "fig8": _findings_fig8}


def findings_markdown(key: str, numbers: Optional[dict] = None) -> str:
    """The per-figure findings paragraph of the gallery; for the figures of
    FINDINGS_FROM_NUMBERS every number is formatted from ``numbers`` (this run's)."""
    if key in FINDINGS_FROM_NUMBERS:
        if numbers is None:
            return ""
        try:
            return f"**Result.** {FINDINGS_FROM_NUMBERS[key](numbers)}"
        except (KeyError, IndexError, TypeError, ValueError) as e:
            return f"**Result.** (findings text unavailable: {type(e).__name__} {e})"
    return f"**Result.** {FINDINGS[key]}" if key in FINDINGS else ""


DIFFERENCES = """\
## What refnlos does differently from Flatland

- **Normalised H.** Flatland's histogram is a raw sum of deposits (no 1/N), so its brightness
  scales with the sample count and the batch size. refnlos divides by the paths traced per laser
  spot: H estimates ∫_bin L_o(x_s → x_s0, t) dt for a unit-power laser (REFERENCE §2), the same
  number at any sample count (the `--samples-scale` previews have the same H as the full run, only
  noisier).
- **Estimator.** Flatland deposits path vertices that land within r = 3.5 mm of a SPAD (vicinity
  estimator, biased by O(r)). The gallery uses the loader's default, refnlos's `auto` estimator: the
  third bounce by deterministic quadrature (no variance) and the other orders by the unbiased
  `connect` estimator (every hidden-scene vertex connected to every SPAD with a visibility test);
  both agree with the vicinity estimator in expectation (tests/transport) at much lower variance.
- **Rough-mirror relay wall (Fig. 12).** Flatland's wall pdf hard-codes the roughness σ = 0.5 and
  evaluates it at the wrong angle, so its 'σ = 0.2' and 'σ = 0.4' walls are not the walls the
  configuration names. refnlos uses the configured roughness (`wall_roughness` 0.2 / 0.4) in its
  microfacet BSDF (refnlos/transport/microfacet.py, reciprocity and energy tests in
  tests/transport), for the laser → wall → scene and the scene → wall → sensor bounces alike.
- **Rough and mirror materials (Figs. 10, 11).** Tantalum's rough mirror has no masking and no
  D/pdf weight; refnlos's is white-furnace tested (REFERENCE §3).
- **Jitter (Fig. 13).** Flatland's noise script labels a FWHM of 0.05 m as "50 ps" (0.05 m of OPL
  is 167 ps), uses a Gaussian twice as wide as its label and a circular FFT convolution. refnlos
  takes the FWHM in ps (160 ps = 4.80 cm of OPL here), builds a bin-integrated Gaussian of that
  FWHM and convolves linearly (light pushed past the window is lost).
- **Exhaustive capture (Fig. 14).** Flatland's configurations know only the Non-confocal and
  Confocal methods; refnlos renders H[l, s, t] for 128 × 128 (laser, SPAD) pairs and the confocal camera sums the full
  ellipsoidal backprojection over all pairs.
"""


def count_states(results: List[FigureResult]) -> Dict[str, int]:
    """Checks per state (holds / refuted / display-only) and those not in their expected
    state."""
    cs = [c for r in results for c in r.checks]
    out = {st: sum(c.state == st for c in cs) for st in (HOLDS, REFUTED, DISPLAY)}
    out["unexpected"] = sum(not c.as_expected for c in cs)
    out["total"] = len(cs)
    return out


def write_readme(results: List[FigureResult], out: Path, scale: float, total_s: float,
                 figures_run: List[str], stamp: str = "git unknown (uncommitted)") -> None:
    dirty = "uncommitted" in stamp
    head = [
        f"# Looking Around Flatland, reproduced with refnlos ({stamp})",
        "",
        "Every panel is rendered and reconstructed from the paper's own Flatland configuration "
        "(`data/flatland/article_scenes/<fig>/<name>.json`, loaded with `refnlos.load_scene`) with "
        "exactly its capture and reconstruction blocks; Figs. 13–14 are the supplementary "
        "experiments. Regenerate with",
        "",
        "    flock /tmp/refnlos-heavy.lock python3 -m refnlos paper -o docs/paper"
        + ("" if scale == 1.0 else f" --samples-scale {scale:g}"),
        "",
        f"Samples scale: **{scale:g}** (× every configuration's sample count"
        + ("; the full counts" if scale == 1.0 else "") + "). "
        f"Total run time: **{total_s / 60:.1f} min** for {', '.join(figures_run)} on "
        f"{os.cpu_count()} CPU cores (LLVM backend). "
        "Render times are the engine's wall time; a capture shared by several panels (identical "
        "capture block, the loader gives every configuration seed 0) is rendered once.",
        "",
        "The float data (`<fig>/<fig>.npz`: the float32 reconstructions, voxel centres and H of "
        "each distinct capture) are not committed (tens of MB); the command above reproduces "
        "them bit for bit on the same backend. `metrics.json` holds every number below.",
        "",
    ]
    n = count_states(results)
    noisy = sorted({r.spec.key for r in results for c in r.checks if c.spread is not None})
    head += [f"Quantitative checks ({n['total']}): **{n[HOLDS]} hold, {n[REFUTED]} refuted, "
             f"{n[DISPLAY]} display-only**"
             + (f"; **{n['unexpected']} not in the state this reproduction expects**"
                if n["unexpected"] else "") + ". A claim *holds* when its value is beyond the "
             "threshold by more than its noise margin, *refuted* otherwise (the numbers are in "
             "each line); display-only checks describe the displayed picture and count as "
             "neither. " + (f"Noise margins: {NOISE_K:g} × the seed-to-seed standard deviation "
                            f"of the check's value over {NOISE_SEEDS} renders (the "
                            f"configuration's seed and {NOISE_SEEDS - 1} more) for "
                            f"{', '.join(noisy)}; the other figures' values are far from "
                            "their thresholds and carry no margin." if noisy else
                            "No noise margins in this run (seed reruns not done)."), ""]
    body = [figure_markdown(r) for r in results]
    if dirty:
        body = [b.replace("![fig", "![(uncommitted code) fig") for b in body]
    (out / "README.md").write_text("\n".join(head + body + [DIFFERENCES]), encoding="utf-8")


def noise_margins(res: FigureResult, runner: Runner, n_seeds: int = NOISE_SEEDS) -> None:
    """Re-run figure ``res`` with seeds 1 … n_seeds − 1 (same samples) and set each claim's
    ``spread`` (sample std of its value over the n_seeds renders, the gallery's included) and
    ``margin`` = NOISE_K × spread."""
    vals = {c.name: [c.value] for c in res.checks if c.kind != "display"}
    for sd in range(1, n_seeds):
        runner.log(f"  noise margin: {res.spec.key} with seed {sd}")
        r = run_figure(res.spec.key, Runner(runner.scale, runner.resolution, runner.log,
                                            seed=sd))
        for c in r.checks:
            if c.name in vals:
                vals[c.name].append(c.value)
    for c in res.checks:
        v = np.asarray(vals.get(c.name, []), float)
        if len(v) > 1 and np.all(np.isfinite(v)):
            c.spread = float(v.std(ddof=1))
            c.margin = NOISE_K * c.spread
            c.n_seeds = len(v)


def main(figures: Optional[List[str]] = None, output: str = "docs/paper",
         samples_scale: float = 1.0, noise_seeds: int = NOISE_SEEDS) -> int:
    """Run the figures (all when None), write the gallery to ``output``; exit status 0 when every
    check is in its expected state (holds, or refuted where this reproduction established that
    the paper's statement does not hold), 1 otherwise. ``noise_seeds``: renders per figure of
    NOISE_FIGURES for the noise margins (1: none). Writing ``docs/paper`` itself needs a clean
    tree (:mod:`validation.provenance`)."""
    if not (samples_scale > 0 and math.isfinite(samples_scale)):
        print(f"--samples-scale: {samples_scale!r} must be a positive number", file=sys.stderr)
        return 2
    keys = list(FIGURES) if not figures else list(figures)
    bad = [k for k in keys if k not in FIGURES]
    if bad:
        print(f"--figure: {bad[0]!r} is not one of {', '.join(FIGURES)}", file=sys.stderr)
        return 2
    if not ARTICLE_DIR.is_dir():
        print(f"paper: the Flatland configurations are missing: {ARTICLE_DIR} (set "
              "REFNLOS_FLATLAND_DATA to the folder holding article_scenes/)", file=sys.stderr)
        return 2
    from .. import provenance as P

    out = Path(output)
    committed = out.resolve() == (P.ROOT / "docs" / "paper").resolve()
    stamp = P.require_clean("docs/paper/README.md", allow_dirty=not committed)
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(samples_scale)
    results = []
    t0 = time.perf_counter()
    metrics_path = out / "metrics.json"
    metrics = {}
    if figures and metrics_path.exists():
        try:
            metrics = json.loads(metrics_path.read_text())
        except ValueError:
            metrics = {}
    for k in keys:
        print(f"{k}: {FIGURES[k].title}", flush=True)
        res = run_figure(k, runner)
        if noise_seeds > 1 and k in NOISE_FIGURES:
            noise_margins(res, runner, noise_seeds)
        d = out / k
        d.mkdir(exist_ok=True)
        write_figure_png(res, d / f"{k}.png")
        write_setup_png(res, d / f"{k}_setup.png")
        write_npz(res, d / f"{k}.npz")
        for c in res.checks:
            print("  " + c.line(), flush=True)
        print(f"  {res.wall_s:.1f} s", flush=True)
        metrics[k] = dict(numbers=_jsonable(res.numbers), wall_s=round(res.wall_s, 2),
                          samples_scale=samples_scale,
                          checks=[dict(name=c.name, value=_jsonable(c.value), op=c.op,
                                       threshold=c.threshold, state=c.state, kind=c.kind,
                                       expect=c.expect, margin=_jsonable(c.margin),
                                       spread=_jsonable(c.spread), n_seeds=c.n_seeds,
                                       as_expected=c.as_expected)
                                  for c in res.checks])
        results.append(res)
        # drop the big captures of finished figures (the exhaustive H is 218 MB)
        res.captures = {kk: (s, c if c.mode != "exhaustive" else c.replace(
            H=c.H[len(c.laser_points) // 2: len(c.laser_points) // 2 + 1],
            laser_points=c.laser_points[len(c.laser_points) // 2:][:1],
            laser_normals=c.laser_normals[:1])) for kk, (s, c) in res.captures.items()}
    total = time.perf_counter() - t0
    metrics_path.write_text(json.dumps(metrics, indent=1, ensure_ascii=False))
    write_readme(results, out, samples_scale, total, keys, stamp=stamp)
    n = count_states(results)
    print(f"paper: {total / 60:.1f} min; {n[HOLDS]} hold, {n[REFUTED]} refuted, {n[DISPLAY]} "
          f"display-only, {n['unexpected']} unexpected; gallery in {out}", flush=True)
    return 0 if n["unexpected"] == 0 else 1



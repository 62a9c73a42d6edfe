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
from typing import Dict, List, Optional

import numpy as np

from .specs import ARTICLE_DIR, FIGURES
from .runner import FigureResult, Runner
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
    lines = [f"## {spec.title}", "", spec.caption, "", findings_markdown(k), "",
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
        lines.append(f"- **{'PASS' if c.passed else 'FAIL'}** {c.name}: {c.value:.4g} "
                     f"{c.op} {c.threshold:.4g} — {c.rule}.")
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
    "fig4": "As in the paper's picture, the 3×3 Laplacian leaves a low-contrast image with "
            "ringing arcs and the phasor filter a clean line on a black background. But measured "
            "fairly — every filter's line as an *envelope* (phasor |field|; the analytic-signal "
            "magnitude of the signed Laplacian / LoG sections), the measure of sharpness being "
            "the width of that line-spread profile — the phasor line is the *widest*: envelope "
            "FWHM 36.7 mm (predicted 2.355 σ / ⟨|∂τ/∂u|⟩ = 41 mm from its σ = 3 cm pulse) vs "
            "22.8 mm for the LoG (σ = 1.5 px = 5.9 mm) and 9.3 mm for the noise-dominated "
            "Laplacian. The LoG also wins on energy within 2 cm (0.69 vs 0.42) and on the "
            "line's signal-to-background ratio (38.7 vs 22.8; the background is deterministic "
            "backprojection artefacts, the same at 1e5 paths); ridge localisation is a tie "
            "(RMS 1.1 mm phasor, 1.4 mm LoG, 10.6 mm Laplacian; voxel 3.9 mm). The phasor beats "
            "the Laplacian on energy, SNR and localisation. **'The phasor filter gives the "
            "sharpest image' holds against the Laplacian and for the displayed picture "
            "(Flatland shows the signed LoG min–max, i.e. on a mid-grey background), not for "
            "sharpness against the LoG.**",
    "fig5": "The vertical and the upper segments are reconstructed; the lower-left segment, "
            "whose normal ray meets the wall below the SPAD aperture, is nearly invisible "
            "(missing cone).",
    "fig6": "Both setups image the wall-facing contour of the Bunny (and its mirror image "
            "behind the planar wall, x > 1.2 m, inherent to backprojection from a line "
            "aperture); the confocal scan adds the upper ear and more of the back contour.",
    "fig7": "The confocal camera focuses on the segment (x = 0.4 m); its wall–segment "
            "inter-reflections appear as fainter copies 0.8 m further back each (x = −0.4 m "
            "at 0.3 % of the peak, log panel). The time-gated camera at t = 0 focuses the laser spot mirrored "
            "by the segment (x = −0.4 m), the 'infinity mirror' source.",
    "fig8": "**In the paper's configuration (diffuse Z, 1.54 cm facets) the 4th bounce does "
            "not image a mirror reflection of the object.** 93 % of its energy lies within 2 cm "
            "of the faceted geometry (3rd bounce: 86 %): on the vertical segment (71 %) and the "
            "upper one (22 %) near their shared corner, shifted 8 mm (vertical) and 14 mm "
            "(upper) behind the surface, i.e. the inter-reflections inside the 1.5 cm V-grooves "
            "and across the corner, imaged at their last scatterer. No specular path "
            "l → A → B* → s exists between the three segments' lines (0 of 115 200 tested "
            "(A, B, SPAD) triples, visibility and lit sides included), so nothing is formed at "
            "the mirror image of a segment about another: farther than λ = 4 cm from the "
            "geometry the 4th-bounce energy there is 0.48 × the 3rd-bounce image's at the same "
            "voxels (counted from 2 cm it is 1.4 ×: the 2–6 cm halo behind the corner). The "
            "facets do create specular paths: 94 % inside one groove, where the mirror image "
            "of a facet about its neighbour is the facet continued 0.9–2.9 cm behind the "
            "segment (below the λ = 4 cm resolution, so indistinguishable from the diffuse "
            "delay shift), and 6 % between segments (the upper segment seen in the vertical "
            "segment's 45° facets), whose 4th-bounce energy is 9 × below the 3rd bounce's. "
            "'All bounces' is dominated by the 3rd bounce. **Variant (4th panel, not in the "
            "paper):** the same 4th-bounce configuration plus one flat Mirror on a line "
            "through the laser spot (so |x_l − A| = |x_l − A'| and the confocal camera times "
            "the mirror world exactly). Its 4th-bounce image peaks 4.0 mm from the analytic "
            "mirror image of the Z and puts 53 % of its energy within 2 cm of it (paper's "
            "configuration: 0.02 %): the mechanism behind the paper's statement needs a "
            "specular second scatterer whose specular point is seen from the aperture.",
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


def findings_markdown(key: str) -> str:
    """The per-figure findings paragraph of the gallery."""
    return f"**Result.** {FINDINGS[key]}" if key in FINDINGS else ""


DIFFERENCES = """\
## What refnlos does differently from Flatland

- **Normalised H.** Flatland's histogram is a raw sum of deposits (no 1/N), so its brightness
  scales with the sample count and the batch size. refnlos divides by the paths traced per laser
  spot: H estimates ∫_bin L_o(x_s → x_s0, t) dt for a unit-power laser (REFERENCE §2), the same
  number at any sample count (the `--samples-scale` previews have the same H as the full run, only
  noisier).
- **Estimator.** Flatland deposits path vertices that land within r = 3.5 mm of a SPAD (vicinity
  estimator, biased by O(r)). The gallery uses the loader's default, refnlos's unbiased `connect`
  estimator (every hidden-scene vertex connected to every SPAD with a visibility test), which
  agrees with the vicinity estimator in expectation (tests/transport) at much lower variance.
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


def write_readme(results: List[FigureResult], out: Path, scale: float, total_s: float,
                 figures_run: List[str]) -> None:
    head = [
        "# Looking Around Flatland, reproduced with refnlos",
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
    n_pass = sum(c.passed for r in results for c in r.checks)
    n_all = sum(len(r.checks) for r in results)
    head += [f"Quantitative checks: **{n_pass} / {n_all} pass**.", ""]
    body = [figure_markdown(r) for r in results]
    (out / "README.md").write_text("\n".join(head + body + [DIFFERENCES]), encoding="utf-8")


def main(figures: Optional[List[str]] = None, output: str = "docs/paper",
         samples_scale: float = 1.0) -> int:
    """Run the figures (all when None), write the gallery to ``output``; exit status 0 when every
    check passes, 1 otherwise."""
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
    out = Path(output)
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
                                       threshold=c.threshold, passed=c.passed)
                                  for c in res.checks])
        results.append(res)
        # drop the big captures of finished figures (the exhaustive H is 218 MB)
        res.captures = {kk: (s, c if c.mode != "exhaustive" else c.replace(
            H=c.H[len(c.laser_points) // 2: len(c.laser_points) // 2 + 1],
            laser_points=c.laser_points[len(c.laser_points) // 2:][:1],
            laser_normals=c.laser_normals[:1])) for kk, (s, c) in res.captures.items()}
    total = time.perf_counter() - t0
    metrics_path.write_text(json.dumps(metrics, indent=1, ensure_ascii=False))
    write_readme(results, out, samples_scale, total, keys)
    print(f"paper: {total / 60:.1f} min; gallery in {out}", flush=True)
    return 0 if all(c.passed for r in results for c in r.checks) else 1



"""Figure specifications: the Flatland configurations, panels and constants of every figure.

Part of :mod:`validation.paper` (split by concern from the former single module).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple


DATA_DIR = Path(os.environ.get("REFNLOS_FLATLAND_DATA", Path(__file__).resolve().parents[2] / "scenes" / "flatland"))
ARTICLE_DIR = DATA_DIR / "article_scenes"

#: Fig. 14: paths traced per laser spot of the exhaustive 128 × 128 Bunny capture (× samples
#: scale). 128 × 8000 = 1.02e6 paths in all, the same budget as the single-spot capture of
#: Fig. 6 (1e6 paths), so the comparison is at equal cost; about 1.5 min on 2 cores.
EXHAUSTIVE_SAMPLES_PER_SPOT = 8000

#: Fig. 13: the sensor models (jitter FWHM in ps, photon budget M_p).
NOISE_JITTER_PS = 160.0
NOISE_LEVELS = (("Reference", None, None), ("Jitter only", NOISE_JITTER_PS, None),
                ("Low noise", NOISE_JITTER_PS, 5e5), ("High noise", NOISE_JITTER_PS, 5e4))

BAND_M = 0.02          # "within 2 cm of the true geometry"
RAYLEIGH_CONTRAST = (1 - 8 / math.pi ** 2) / (1 + 8 / math.pi ** 2)  # 0.105, see facet_modulation


# ================================================================================================
# Figure definitions
# ================================================================================================
@dataclass
class PanelSpec:
    """One reconstruction of a figure: a label and its Flatland configuration (relative to
    ``ARTICLE_DIR``)."""

    label: str
    config: str


@dataclass
class FigureSpec:
    key: str
    title: str
    panels: List[PanelSpec]
    ncols: int
    caption: str
    row_labels: Optional[List[str]] = None
    col_labels: Optional[List[str]] = None
    #: panels shown a second time with a logarithmic display (4 decades)
    log_panels: Tuple[int, ...] = ()


def _p(label, cfg):
    return PanelSpec(label, cfg)


FIGURES: Dict[str, FigureSpec] = {
    "fig4": FigureSpec("fig4", "Fig. 4 — filters on the Rotated segment", [
        _p("Laplacian", "fig4/Laplacian.json"), _p("LoG", "fig4/LoG.json"),
        _p("Phasor (λ = 4 cm, σ = 3 cm)", "fig4/Phasor-based.json")], 3,
        "The same capture (64 SPADs over [−1, 1] m, 1e6 paths) reconstructed with the confocal "
        "camera and the three filters."),
    "fig5": FigureSpec("fig5", "Fig. 5 — Three segments", [
        _p("Three segments (phasor λ = 4 cm)", "fig5/Three segments.json")], 1,
        "Three diffuse segments (ρ = 0.8); the lower-left one turns its normal away from the "
        "SPAD aperture."),
    "fig6": FigureSpec("fig6", "Fig. 6 — confocal vs non-confocal capture of the Bunny", [
        _p("Confocal setup", "fig6/Confocal setup.json"),
        _p("Non-confocal setup", "fig6/Non-confocal setup.json")], 2,
        "128 SPADs over [−1, 1] m, 1e6 paths (per laser spot), phasor λ = 6 cm."),
    "fig7": FigureSpec("fig7", "Fig. 7 — camera models on the Infinity mirror", [
        _p("Confocal camera", "fig7/Confocal camera.json"),
        _p("Time-gated camera (t = 0)", "fig7/Time-gated camera.json")], 3,
        "A diffuse segment parallel to the wall; wall–segment inter-reflections (bounces 5, 7, "
        "…) are part of the capture window [3, 11]. Third picture: the confocal camera on a "
        "log scale (4 decades) shows the inter-reflection images at x = −0.4 and −1.2 m.",
        log_panels=(0,)),
    "fig8": FigureSpec("fig8", "Fig. 8 — third, fourth and all bounces (Three segments, faceted)", [
        _p("3rd bounce", "fig8/3rd-bounce.json"), _p("4th bounce", "fig8/4th-bounce.json"),
        _p("All bounces [3, 11]", "fig8/All bounces.json"),
        _p("VARIANT (not in the paper): 4th bounce + a mirror", "fig8/4th-bounce.json")], 4,
        "Three segments modified with 1.54 cm facets, 5.0e6 paths, phasor λ = 4 cm. The fourth "
        "panel is an added variant, not a configuration of the paper: the 4th-bounce "
        "configuration with one flat Mirror segment added on the line through the laser spot "
        "(drawn in its setup picture)."),
    "fig9": FigureSpec("fig9", "Fig. 9 — facet size vs virtual wavelength (Custom segment)", [
        _p(f"{f}, λ = {w}", f"fig9/{c} {w}.json")
        for f, c in (("1.47 cm facets", "1.4cm-facets"), ("5 cm facets", "5cm-facets"),
                     ("no facets", "Non-faceted"))
        for w in ("2cm", "6cm", "10cm")], 3,
        "A 1.5 m segment at y = 0.8 m, faceted with 1.47 cm or 5 cm zig-zag facets or plain; "
        "phasor λ = σ = 2, 6, 10 cm.",
        row_labels=["1.47 cm facets", "5 cm facets", "no facets"],
        col_labels=["λ = 2 cm", "λ = 6 cm", "λ = 10 cm"]),
    "fig10": FigureSpec("fig10", "Fig. 10 — reflectance of the hidden object", [
        _p("Diffuse", "fig10/Diffuse.json"), _p("Rough mirror σ = 0.4", "fig10/Mid roughness.json"),
        _p("Rough mirror σ = 0.2", "fig10/Low roughness.json"),
        _p("Perfect mirror", "fig10/Perfect mirror.json")], 4,
        "The Line segment with four materials, 1e7 paths, phasor λ = 3 cm."),
    "fig11": FigureSpec("fig11", "Fig. 11 — facet size × material (Line, faceted)", [
        _p(f"{fs}, {m}", f"fig11/{c}_{k}.json")
        for fs, c in (("10 cm", "10cm"), ("3.33 cm", "33mm"), ("2 cm", "2cm"))
        for m, k in (("diffuse", "diff"), ("rough σ = 0.4", "rough"), ("mirror", "mirror"))], 3,
        "The Line segment re-faceted with 10, 3.33 and 2 cm facets of a diffuse, rough "
        "(σ = 0.4) or mirror material, 1e7 paths, phasor λ = 3 cm.",
        row_labels=["10 cm facets", "3.33 cm facets", "2 cm facets"],
        col_labels=["diffuse", "rough mirror σ = 0.4", "mirror"]),
    "fig12": FigureSpec("fig12", "Fig. 12 — roughness of the relay wall", [
        _p("Diffuse wall", "fig12/Diffuse.json"),
        _p("Rough-mirror wall σ = 0.4", "fig12/Mid roughness.json"),
        _p("σ = 0.2, laser at y = 0", "fig12/Low roughness 1.json"),
        _p("σ = 0.2, laser at y = −0.25", "fig12/Low roughness 2.json")], 4,
        "The Line segment behind a diffuse or rough-mirror relay wall, 1e7 paths, phasor "
        "λ = 3 cm. In 'laser at y = −0.25' the wall's specular reflection of the laser hits "
        "the segment."),
    "fig13": FigureSpec("fig13", "Fig. 13 (supplement) — sensor noise on the Bunny", [
        _p(name, "fig6/Non-confocal setup.json") for name, _, _ in NOISE_LEVELS], 4,
        "The non-confocal Bunny capture of Fig. 6 with jitter (FWHM 160 ps = 4.80 cm of OPL) and "
        "Poisson counting noise for a photon budget of 5e5 / 5e4 photons "
        "(refnlos.noise.add_noise)."),
    "fig14": FigureSpec("fig14", "Fig. 14 (supplement) — exhaustive capture vs single-point "
                        "illumination of the Bunny", [
        _p("Single laser spot (wall centre)", "fig6/Non-confocal setup.json"),
        _p("Exhaustive 128 × 128", "fig6/Non-confocal setup.json")], 2,
        "The 128 SPAD points over [−1, 1] m are also the laser spots of the exhaustive capture; "
        "its reconstruction sums the confocal-camera backprojection over all 128 × 128 "
        "(laser, SPAD) pairs."),
}



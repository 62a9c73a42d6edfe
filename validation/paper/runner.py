"""Running a figure: result types, the capture/reconstruction runner and the non-standard figures.

Part of :mod:`validation.paper` (split by concern from the former single module).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..analytic import laser_spot
from .specs import ARTICLE_DIR, EXHAUSTIVE_SAMPLES_PER_SPOT, FigureSpec, NOISE_LEVELS


#: the three states of a check in the gallery
HOLDS, REFUTED, DISPLAY = "holds", "refuted", "display-only"

#: checks whose value is noisy enough to need a margin: their figures are re-rendered with
#: NOISE_SEEDS − 1 further seeds by :func:`noise_margins` (gallery runs only)
NOISE_SEEDS = 4
NOISE_K = 3.0
NOISE_FIGURES = ("fig4", "fig10", "fig11", "fig12", "fig13")


@dataclass
class Check:
    """One quantitative check: a measured ``value`` against ``threshold`` (``op``: '>' or '<').

    ``kind``: ``"claim"`` (a statement of the paper, or a physics prediction, that the
    measurement either supports or refutes) or ``"display"`` (a property of the displayed
    picture only, reported, never counted as support). ``expect``: the state this reproduction
    established (``holds``, or ``refuted`` where the paper's statement does not hold, said so in
    the findings); :attr:`as_expected` is what the exit status and the tests gate on.
    ``noisy``: the value moves from seed to seed; ``margin`` = NOISE_K × its seed-to-seed
    standard deviation ``spread`` (set by :func:`noise_margins`), and the claim holds only
    beyond ``threshold ± margin``; inside the margin it is not supported (refuted at this noise).
    """

    name: str
    value: float
    op: str
    threshold: float
    rule: str
    kind: str = "claim"
    expect: str = HOLDS
    noisy: bool = False
    margin: float = 0.0
    spread: Optional[float] = None
    n_seeds: int = 1

    @property
    def state(self) -> str:
        if self.kind == "display":
            return DISPLAY
        v, t, m = self.value, self.threshold, self.margin
        ok = v > t + m if self.op == ">" else v < t - m
        return HOLDS if bool(ok) else REFUTED

    @property
    def as_expected(self) -> bool:
        return self.state == (DISPLAY if self.kind == "display" else self.expect)

    @property
    def passed(self) -> bool:
        """Kept for callers: the claim holds (display-only checks never 'pass')."""
        return self.state == HOLDS

    def criterion(self) -> str:
        m = (f" + {self.margin:.3g}" if self.op == ">" else f" − {self.margin:.3g}") \
            if self.margin else ""
        noise = ""
        if self.spread is not None:
            noise = (f" (margin {NOISE_K:g} × seed-to-seed std {self.spread:.3g} over "
                     f"{self.n_seeds} seeds)")
        return f"{self.value:.4g} {self.op} {self.threshold:.4g}{m}{noise}"

    def line(self) -> str:
        flag = "" if self.as_expected else " [UNEXPECTED: expected " + (
            DISPLAY if self.kind == "display" else self.expect) + "]"
        return f"{self.state.upper()} {self.name}: {self.criterion()}{flag}"


@dataclass
class PanelResult:
    label: str
    config: str
    recon: object
    capture_key: str
    samples: int
    render_s: float
    recon_s: float
    shared_with: Optional[str] = None
    notes: str = ""
    scene: object = None  # the panel's own scene (its reconstruction block)


@dataclass
class FigureResult:
    spec: FigureSpec
    panels: List[PanelResult]
    captures: Dict[str, Tuple[object, object]]  # key -> (scene, capture)
    checks: List[Check] = field(default_factory=list)
    numbers: Dict[str, object] = field(default_factory=dict)
    wall_s: float = 0.0


def _config_dict(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8-sig"))


def _capture_key(path: Path, samples: int, extra: str = "") -> str:
    d = _config_dict(path)
    d.pop("reconstruction", None)
    d.pop("superimpose_geometry", None)
    return json.dumps(d, sort_keys=True) + f"|{samples}|{extra}"


def scaled(n: int, scale: float) -> int:
    return max(1, int(round(n * scale)))


class Runner:
    """Renders (cached per identical capture block and sample count: the loader gives every
    configuration seed 0, so identical blocks give identical captures) and reconstructs."""

    def __init__(self, samples_scale: float = 1.0, resolution=None, log=print, seed: int = 0):
        self.scale = float(samples_scale)
        self.resolution = resolution
        self.log = log
        #: 0: the configurations' own seed (the gallery); other values: the noise-margin reruns
        self.seed = int(seed)
        self.cache: Dict[str, Tuple[object, object, str]] = {}

    def scene(self, config: str):
        import refnlos

        return refnlos.load_scene(ARTICLE_DIR / config)

    def capture(self, config: str, label: str, scene=None, samples=None, mode=None):
        """(scene, capture, render seconds, key, shared_with)."""
        import refnlos

        path = ARTICLE_DIR / config
        scene = scene if scene is not None else refnlos.load_scene(path)
        n = scaled(scene.capture.samples, self.scale) if samples is None else int(samples)
        key = _capture_key(path, n, (mode or "") + (f"|seed{self.seed}" if self.seed else ""))
        if key in self.cache:
            sc, cap, first = self.cache[key]
            return scene, cap, 0.0, key, first
        if mode is not None:
            scene = dataclasses.replace(scene, capture=dataclasses.replace(scene.capture,
                                                                           mode=mode))
        t0 = time.perf_counter()
        cap = refnlos.render(scene, samples=n, **({"seed": self.seed} if self.seed else {}))
        dt = time.perf_counter() - t0
        self.log(f"  render {config} ({scene.capture.mode if mode is None else mode}, {n} paths"
                 f"{' per spot' if (mode or scene.capture.mode) != 'single' else ''}): "
                 f"{dt:.1f} s")
        if cap.mode != "exhaustive":
            self.cache[key] = (scene, cap, label)
        return scene, cap, dt, key, None

    def recon_kwargs(self, scene, **over):
        from refnlos import api

        kw = api.reconstruction_kwargs(scene.reconstruction)
        if self.resolution is not None:
            kw["resolution"] = tuple(self.resolution)
        kw.update(over)
        return kw

    def reconstruct(self, capture, scene, **over):
        import refnlos

        t0 = time.perf_counter()
        rec = refnlos.reconstruct(capture, **self.recon_kwargs(scene, **over))
        return rec, time.perf_counter() - t0


def _run_standard(spec: FigureSpec, runner: Runner) -> FigureResult:
    panels, captures = [], {}
    for p in spec.panels:
        scene, cap, rt, key, shared = runner.capture(p.config, p.label)
        rec, rs = runner.reconstruct(cap, scene)
        captures.setdefault(key, (scene, cap))
        panels.append(PanelResult(p.label, p.config, rec, key, int(cap.samples), rt, rs, shared,
                                  scene=scene))
    return FigureResult(spec, panels, captures)


#: Fig. 8 variant (not in the paper): a flat Mirror segment on the line through the laser spot
#: x_l, turned FIG8_MIRROR_ANGLE_DEG below the direction from x_l to the object (−x), over
#: x ∈ FIG8_MIRROR_X_M. Why this placement: (1) x_l on the mirror line makes the mirror image
#: of the laser spot x_l itself, so |x_l − A| = |x_l − A'|: a specular path x_l → A → B* → s
#: (length |x_l − A| + |A' − s|) has exactly the confocal camera's time for the voxel A', which
#: must then be imaged at A' with no laser-leg offset; (2) x_l is seen from the mirror at grazing
#: incidence, so the mirror adds no x_l → mirror → object paths; (3) 20° puts the image of the
#: vertical segment, (0.15, −0.62)–(0.41, −0.92), inside the reconstruction grid and > 10 cm
#: from every real surface and from the laser device; (4) x ∈ [0.55, 1.12] covers the specular
#: points B* of the vertical segment for the SPADs y > 0 (those on the object's side of the
#: mirror line). The price: the mirror hides the object from the SPADs y < 0.
FIG8_MIRROR_ANGLE_DEG = 20.0
FIG8_MIRROR_X_M = (0.55, 1.12)


def fig8_mirror_segment(spot, angle_deg: float = FIG8_MIRROR_ANGLE_DEG,
                        x_range_m: Tuple[float, float] = FIG8_MIRROR_X_M) -> np.ndarray:
    """(2, 2) end points of the Fig. 8 variant's mirror: on the line through ``spot`` at
    ``angle_deg`` below the −x direction, between x = x_range_m[1] and x_range_m[0]."""
    a = math.radians(angle_deg)
    u = np.array([-math.cos(a), -math.sin(a)])
    spot = np.asarray(spot, float)
    return np.stack([spot + u * (spot[0] - x) / math.cos(a) for x in
                     (x_range_m[1], x_range_m[0])])


def fig8_mirror_scene(scene):
    """The Fig. 8 variant: ``scene`` plus the mirror of :func:`fig8_mirror_segment`."""
    from refnlos.scene.model import Mirror, Segment

    m = fig8_mirror_segment(laser_spot(scene))
    return scene.replace(objects=tuple(scene.objects) + (
        Segment(p0=tuple(map(float, m[0])), p1=tuple(map(float, m[1])), material=Mirror()),))


def _run_fig8(spec: FigureSpec, runner: Runner) -> FigureResult:
    import refnlos

    paper_spec = dataclasses.replace(spec, panels=spec.panels[:3])
    res = _run_standard(paper_spec, runner)
    res.spec = spec
    pv = spec.panels[3]
    scene = fig8_mirror_scene(runner.scene(pv.config))
    n = scaled(scene.capture.samples, runner.scale)
    t0 = time.perf_counter()
    cap = refnlos.render(scene, samples=n)
    rt = time.perf_counter() - t0
    runner.log(f"  render fig8 mirror variant ({n} paths): {rt:.1f} s")
    rec, rs = runner.reconstruct(cap, scene)
    key = f"fig8 mirror variant|{n}"
    res.captures[key] = (scene, cap)
    m = fig8_mirror_segment(laser_spot(scene))
    res.panels.append(PanelResult(pv.label, pv.config, rec, key, int(cap.samples), rt, rs, None,
                                  "plus a Mirror segment ({:.3f}, {:.3f})–({:.3f}, {:.3f}) on "
                                  "the line through the laser spot".format(*m.ravel()),
                                  scene=scene))
    return res


def _run_fig13(spec: FigureSpec, runner: Runner) -> FigureResult:
    from refnlos.noise import add_noise

    scene, cap, rt, key, shared = runner.capture(spec.panels[0].config, "Fig. 6 non-confocal")
    panels = []
    captures = {key: (scene, cap)}
    for i, (name, jit, photons) in enumerate(NOISE_LEVELS):
        t0 = time.perf_counter()
        c = cap if jit is None else add_noise(cap, jitter_fwhm_ps=jit, photons=photons,
                                              seed=13 + runner.seed)
        tn = time.perf_counter() - t0
        rec, rs = runner.reconstruct(c, scene)
        notes = "" if jit is None else (f"jitter FWHM {jit:g} ps" + (
            f", {photons:.0e} photons" if photons else "") + f" (noise {tn:.1f} s)")
        k = key if jit is None else f"{key}|noise{i}"
        if jit is not None:
            captures[k] = (scene, c)
        panels.append(PanelResult(name, spec.panels[0].config, rec, k, int(cap.samples),
                                  rt if i == 0 else 0.0, rs + tn,
                                  (shared or None) if i == 0 else "Reference", notes))
    return FigureResult(spec, panels, captures)


def _run_fig14(spec: FigureSpec, runner: Runner) -> FigureResult:
    cfg = spec.panels[0].config
    scene, cap1, rt1, key1, shared = runner.capture(cfg, "single")
    rec1, rs1 = runner.reconstruct(cap1, scene)
    n = scaled(EXHAUSTIVE_SAMPLES_PER_SPOT, runner.scale)
    sceneX, capX, rtX, keyX, _ = runner.capture(cfg, "exhaustive", samples=n, mode="exhaustive")
    recX, rsX = runner.reconstruct(capX, sceneX)
    panels = [PanelResult(spec.panels[0].label, cfg, rec1, key1, int(cap1.samples), rt1, rs1,
                          shared),
              PanelResult(spec.panels[1].label, cfg, recX, keyX, int(capX.samples), rtX, rsX,
                          None, f"{n} paths per laser spot × 128 spots "
                                f"= {128 * n:.3g} paths")]
    # keep only one laser row of the exhaustive H for the npz / picture (218 MB in full)
    return FigureResult(spec, panels, {key1: (scene, cap1), keyX: (sceneX, capX)})



"""validation.paper: the paper's experiments at reduced sample counts, and its metrics against
independent expectations.

Each figure test runs the figure exactly as the gallery does (its own Flatland configuration,
seed 0) but with ``samples_scale`` small enough to stay fast, and asserts every physics check of
the figure (thresholds derived in validation/paper.py, not tuned). The metric tests check the
helpers on synthetic images whose answer is known in closed form.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

paper = pytest.importorskip("validation.paper")

pytestmark = pytest.mark.skipif(not paper.ARTICLE_DIR.is_dir(),
                                reason="Flatland article_scenes not available")


def _assert_checks(res):
    bad = [c.line() for c in res.checks if not c.passed]
    assert res.checks, "figure produced no checks"
    assert not bad, "\n".join(bad)


# -- metrics against closed forms -----------------------------------------------------------
def test_distance_map_matches_point_segment_distance():
    x = np.linspace(-1, 1, 41)
    y = np.linspace(-0.5, 0.5, 21)
    seg = np.array([[[0.0, -0.2], [0.0, 0.2]]])
    d = paper.distance_map(x, y, seg)
    X, Y = np.meshgrid(x, y)
    expect = np.where(np.abs(Y) <= 0.2, np.abs(X), np.hypot(X, np.abs(Y) - 0.2))
    assert np.max(np.abs(d - expect)) < 1e-12


def test_fwhm_of_gaussian():
    u = np.linspace(-1, 1, 4001)
    s = 0.07
    assert paper.fwhm(u, np.exp(-u ** 2 / (2 * s * s))) == pytest.approx(
        2 * math.sqrt(2 * math.log(2)) * s, rel=1e-4)


def test_rayleigh_contrast_is_the_sinc2_dip():
    # two incoherent sinc^2 images at the Rayleigh separation: midpoint 2 sinc^2(1/2) = 8/pi^2
    mid = 2 * (math.sin(math.pi / 2) / (math.pi / 2)) ** 2
    assert paper.RAYLEIGH_CONTRAST == pytest.approx((1 - mid) / (1 + mid), rel=1e-12)


@pytest.mark.parametrize("m", [0.0, 0.1, 0.5])
def test_facet_modulation_recovers_sinusoid_depth(m):
    x = np.linspace(-1.78, 1.78, 910)
    y = np.linspace(-1, 1, 512)
    period = 0.1
    prof = 1.0 + m * np.cos(2 * np.pi * x / period + 0.3)
    img = np.zeros((len(y), len(x)))
    img[np.argmin(np.abs(y - 0.8))] = prof
    c = paper.facet_modulation(img, x, y, 0.8, period, (-1.2, -0.05), 0.02)
    # the running mean over one period of a sampled cosine leaves < 2 % of it
    assert c == pytest.approx(m, abs=0.02 * max(m, 0.01) + 1e-3)


def test_relative_field_error_is_scale_free():
    rng = np.random.default_rng(3)
    ref = rng.normal(size=1000) + 1j * rng.normal(size=1000)
    noise = 0.1 * (rng.normal(size=1000) + 1j * rng.normal(size=1000))
    e = paper.relative_field_error(7.5 * (ref + noise), ref)
    # least-squares scale a = 7.5 (1 + <ref, noise>/|ref|^2): error ≈ |noise_perp| / |ref|
    assert e == pytest.approx(np.linalg.norm(noise) / np.linalg.norm(ref), rel=0.05)


def test_normal_hits_aperture_three_segments():
    from refnlos.scene.builtin import builtin_scene

    segs = paper.scene_segments(builtin_scene("Three segments"))
    got = [paper.normal_hits_aperture(s[0], s[1], 1.2, (-0.5, 0.5)) for s in segs]
    # vertical segment: normal (1, 0) hits y = 0; upper: −30° normal from (0.1, 0.373) hits
    # y = 0.373 − 1.1 tan 30° = −0.26; lower: from (−0.1, −0.373) hits y = −1.12
    assert got == [True, True, False]


# -- figures at reduced sample counts --------------------------------------------------------
def test_fig4_phasor_sharpest():
    res = paper.run_figure("fig4", paper.Runner(0.1))
    _assert_checks(res)
    # the LoG line is narrower than the phasor's (its σ = 1.5 px = 5.9 mm vs λ = 4 cm): a
    # documented difference from the paper's claim, see the gallery
    w = res.numbers["fwhm_across_m"]
    assert w["LoG"] < w["Phasor (λ = 4 cm, σ = 3 cm)"]


def test_fig5_missing_cone():
    _assert_checks(paper.run_figure("fig5", paper.Runner(0.1)))


def test_fig7_cameras_and_interreflections():
    _assert_checks(paper.run_figure("fig7", paper.Runner(0.1)))


def test_fig8_fourth_bounce_behind():
    _assert_checks(paper.run_figure("fig8", paper.Runner(0.02)))


def test_fig9_facets_vs_wavelength():
    _assert_checks(paper.run_figure("fig9", paper.Runner(0.1)))


def test_fig10_hidden_reflectance():
    _assert_checks(paper.run_figure("fig10", paper.Runner(0.02)))


def test_fig12_wall_roughness():
    _assert_checks(paper.run_figure("fig12", paper.Runner(0.02)))


def test_fig13_noise_scales_as_inverse_sqrt_photons():
    # the Bunny at 1e4 paths; the √10 law holds for any H
    _assert_checks(paper.run_figure("fig13", paper.Runner(0.01, resolution=(455, 256))))


def test_fig11_facets_times_material():
    _assert_checks(paper.run_figure("fig11", paper.Runner(0.01)))


def test_fig6_bunny_setups():
    _assert_checks(paper.run_figure("fig6", paper.Runner(0.01, resolution=(455, 256))))


@pytest.mark.slow
def test_fig14_exhaustive_reveals_ear_and_head():
    _assert_checks(paper.run_figure("fig14", paper.Runner(0.02, resolution=(228, 128))))


def test_main_rejects_bad_arguments(tmp_path: Path, capsys):
    assert paper.main(["fig99"], str(tmp_path), 1.0) == 2
    assert "fig99" in capsys.readouterr().err
    assert paper.main(["fig4"], str(tmp_path), 0.0) == 2


def test_main_writes_the_gallery(tmp_path: Path):
    rc = paper.main(["fig5"], str(tmp_path), 0.05)
    assert rc == 0
    for f in ("fig5/fig5.png", "fig5/fig5_setup.png", "fig5/fig5.npz", "README.md",
              "metrics.json"):
        assert (tmp_path / f).stat().st_size > 0, f
    d = np.load(tmp_path / "fig5/fig5.npz")
    assert d["image_0"].shape == (512, 910) and d["H_0"].shape == (64, 3333)
    assert "PASS" in (tmp_path / "README.md").read_text(encoding="utf-8")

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
    # every check in the state this reproduction established (holds; refuted where the paper's
    # claim does not hold, e.g. fig4's phasor-vs-LoG sharpness; display-only)
    bad = [c.line() for c in res.checks if not c.as_expected]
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
    assert paper.fwhm(np.exp(-u ** 2 / (2 * s * s)), x=u) == pytest.approx(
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
    # the LoG line envelope is narrower than the phasor's (its σ = 1.5 px = 5.9 mm vs the
    # phasor's σ = 3 cm pulse): a documented difference from the paper's claim, see the gallery
    w = res.numbers["fwhm_envelope_m"]
    assert w["LoG"] < w["Phasor (λ = 4 cm, σ = 3 cm)"]


def test_mirror_points_reflects_about_a_line():
    p = np.array([[0.3, 0.5], [-1.0, 2.0]])
    # about y = x: (x, y) -> (y, x)
    assert np.allclose(paper.mirror_points(p, (0, 0), (1, 1)), p[:, ::-1], atol=1e-15)


def test_specular_paths_single_mirror_closed_form():
    # mirror y = 0 over x ∈ [−1, 1], source A = (0, 0.5) lit from below by (−1, 0.3); a SPAD
    # at (1, 0.5): the mirror law puts B* at (0.5, 0) and the image A' at (0, −0.5)
    mirror = np.array([[[-1.0, 0.0], [1.0, 0.0]]])
    r = paper.specular_paths(np.array([[0.0, 0.5]]), np.array([[0.0, 1.0]]), mirror,
                             np.array([[1.0, 0.5], [3.0, -0.5]]), (-1.0, 0.3), mirror)
    assert list(r["js"]) == [0]          # the SPAD below the mirror line sees nothing
    assert np.allclose(r["point"][0], [0.5, 0.0]) and np.allclose(r["image"][0], [0.0, -0.5])
    # an occluder across A → B* removes the path
    occ = np.concatenate([mirror, [[[0.2, 0.1], [0.3, 0.4]]]])
    assert len(paper.specular_paths(np.array([[0.0, 0.5]]), np.array([[0.0, 1.0]]), mirror,
                                    np.array([[1.0, 0.5]]), (-1.0, 0.3), occ)["js"]) == 0
    # lit from above, A sends no light down to the mirror (a two-sided surface reflects on
    # the side it is lit from)
    assert len(paper.specular_paths(np.array([[0.0, 0.5]]), np.array([[0.0, 1.0]]), mirror,
                                    np.array([[1.0, 0.5]]), (0.0, 2.0), mirror)["js"]) == 0


def test_three_segments_have_no_specular_path_between_their_lines():
    # the argument of the gallery's Fig. 8 finding, by hand: the upper segment mirrored about
    # x = 0 lies at y > 0.2, so the line from its image to any SPAD (x = 1.2, |y| ≤ 0.5)
    # crosses x = 0 above the vertical segment; the other pairs face away from each other
    from refnlos.scene.facets import FLATLAND_MODIFIABLE_SEGMENTS

    base = np.array(FLATLAND_MODIFIABLE_SEGMENTS["Three segments"], float)
    A, nA, ia = paper.sample_segments(base, 50)
    spads = np.stack([np.full(64, 1.2), -0.5 + (np.arange(64) + 0.5) / 64], 1)
    r = paper.specular_paths(A, nA, base, spads, (1.2, 0.0), base, source_segment=ia)
    assert len(r["ia"]) == 0
    # positive control: the same routine finds the paths through the Fig. 8 variant's mirror
    # (on a line through the laser spot); from the vertical segment only for the SPADs on its
    # side of the mirror line (y > 0)
    m = paper.fig8_mirror_segment((1.2, 0.0))
    occ = np.concatenate([base, m[None]])
    r = paper.specular_paths(A, nA, m[None], spads, (1.2, 0.0), occ)
    vert = ia[r["ia"]] == 0
    assert vert.sum() > 0 and np.all(spads[r["js"][vert], 1] > 0)


def test_fig8_mirror_geometry():
    # the variant's mirror lies on a line through the laser spot: every point and its image are
    # equidistant from the spot, and the spot is seen at grazing incidence
    spot = np.array([1.2, 0.0006])
    m = paper.fig8_mirror_segment(spot)
    t = (m[1] - m[0]) / np.linalg.norm(m[1] - m[0])
    assert abs(np.cross(t, spot - m[0])) < 1e-12
    pts = np.array([[0.0, -0.2], [0.0, 0.2], [0.1, 0.373]])
    img = paper.mirror_points(pts, *m)
    assert np.allclose(np.linalg.norm(pts - spot, axis=1), np.linalg.norm(img - spot, axis=1))
    # the image of the vertical segment lies inside the reconstruction grid (|y| < 1)
    assert np.all(np.abs(img[:2, 1]) < 1.0) and np.all(img[:2, 0] < 1.2)


def test_line_sharpness_of_a_gaussian_line():
    x = np.linspace(-1, 1, 801)
    y = np.linspace(-1, 1, 801)
    X, Y = np.meshgrid(x, y)
    s = 0.01
    p0, p1 = np.array([0.0, -0.5]), np.array([0.0, 0.5])
    d = paper.distance_map(x, y, np.array([[p0, p1]]))
    img = np.exp(-X ** 2 / (2 * s * s))
    r = paper.line_sharpness(img, x, y, p0, p1, d, signed=False)
    assert r["fwhm_envelope_m"] == pytest.approx(2.3548 * s, rel=0.02)
    assert r["ridge_rms_m"] < 1e-3
    # a signed Ricker (−G'') line: its central lobe is 1.25 σ wide, its analytic envelope wider
    ricker = (1 - X ** 2 / s ** 2) * np.exp(-X ** 2 / (2 * s * s))
    r = paper.line_sharpness(ricker, x, y, p0, p1, d, signed=True)
    assert r["fwhm_signed_m"] == pytest.approx(1.2535 * s, rel=0.05)
    assert r["fwhm_envelope_m"] > r["fwhm_signed_m"]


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
    text = (tmp_path / "README.md").read_text(encoding="utf-8")
    assert "**HOLDS**" in text and "refuted" in text
    # a tmp output folder is never the committed gallery: stamped with the commit, uncommitted
    # changes labelled
    assert text.splitlines()[0].startswith("# Looking Around Flatland") and "(git " in \
        text.splitlines()[0]


def test_check_states_count_refuted_and_display_separately():
    C = paper.Check
    holds = C("a", 1.3, ">", 1.0, "r")
    inside_margin = C("b", 1.13, ">", 1.0, "r", margin=3 * 0.05, spread=0.05, n_seeds=4)
    refuted_expected = C("c", 1.61, "<", 1.0, "r", expect=paper.REFUTED)
    display = C("d", 1e4, ">", 1.0, "r", kind="display")
    assert [c.state for c in (holds, inside_margin, refuted_expected, display)] == [
        paper.HOLDS, paper.REFUTED, paper.REFUTED, paper.DISPLAY]
    # 1.13 > 1 but within 3 × 0.05 of it: not supported at this noise, and unexpected
    assert not inside_margin.as_expected and refuted_expected.as_expected and display.as_expected
    res = paper.FigureResult(spec=None, panels=[], captures={},
                             checks=[holds, inside_margin, refuted_expected, display])
    assert paper.count_states([res]) == {paper.HOLDS: 1, paper.REFUTED: 2, paper.DISPLAY: 1,
                                         "unexpected": 1, "total": 4}


def test_findings_are_formatted_from_the_run_numbers():
    """The findings paragraphs of Figs. 4, 7, 8 carry the run's own numbers (here those of the
    committed metrics.json), not typed-in ones: changing a number changes the text."""
    import copy
    import json

    m = json.loads((Path(__file__).resolve().parents[2] / "docs" / "paper"
                    / "metrics.json").read_text(encoding="utf-8"))
    for key in ("fig4", "fig7", "fig8"):
        n = m[key]["numbers"]
        text = paper.findings_markdown(key, n)
        assert text.startswith("**Result.**") and "unavailable" not in text, text[:200]
        assert paper.findings_markdown(key, None) == ""
    n = copy.deepcopy(m["fig4"]["numbers"])
    ph = [k for k in n["fwhm_envelope_m"] if k.startswith("Phasor")][0]
    n["fwhm_envelope_m"][ph] = 0.0123
    assert "12.3 mm" in paper.findings_markdown("fig4", n)
    n = copy.deepcopy(m["fig8"]["numbers"])
    n["mirror_variant"]["peak_distance_to_mirror_image_m"] = 0.0071
    assert "7.1 mm from the analytic mirror image" in paper.findings_markdown("fig8", n)

"""The extruded 3D Mitsuba scene against the 2D analytic reference (absolute value, no fit)."""
import importlib.util
import math

import numpy as np
import pytest

from refnlos.scene.model import Diffuse, Scene, Segment, SpadArray
from validation import analytic as A
from validation import extruded_mitsuba as X

def _need_mitransient():
    """Skip when the optional validation extra is missing (mitransient must not be imported
    before a Mitsuba variant is set, so only look it up)."""
    pytest.importorskip("mitsuba")
    if importlib.util.find_spec("mitransient") is None:
        pytest.skip("mitransient is not installed (pip install refnlos[validation])")


LINE = Scene(objects=(Segment((0.0, 0.2), (0.0, -0.2), Diffuse(0.5)),), spads=SpadArray(count=4))


def test_finite_height_factor():
    """κ → 1 for Z → ∞; for r1 = r2 = r and large Z the deficit is the two z-tails,
    ≈ 2 · (4/3π)(r/Z)³ (leading order)."""
    r = np.array([0.7, 1.3])
    np.testing.assert_allclose(X.finite_height_factor(r, r, 1e7), 1.0, rtol=1e-10)
    Z = 200.0
    k = X.finite_height_factor(r, r, Z)
    np.testing.assert_allclose(1 - k, 2 * 4 / (3 * math.pi) * (r / Z) ** 3, rtol=2e-2)


def test_rect_to_world_maps_segment_and_normal():
    M = X._rect_to_world((1.0, -1.0), (1.0, 1.0), 10.0, (-1.0, 0.0))
    corners = M @ np.array([[-1, -1, 0, 1], [1, 1, 0, 1]]).T
    np.testing.assert_allclose(sorted(corners[1]), [-1, 1])
    np.testing.assert_allclose(corners[0], [1, 1])
    np.testing.assert_allclose(sorted(corners[2]), [-10, 10])
    assert np.linalg.det(M[:3, :3]) > 0
    np.testing.assert_allclose(M[:3, 2], [-1, 0, 0])  # rectangle normal = wall normal
    # local x runs from p0 to p1 (pixel columns follow the SPAD order)
    np.testing.assert_allclose((M @ [-1, 0, 0, 1])[:2], [1, -1])


def test_build_dict():
    ext = X.build_extruded(LINE, n_bins=10, strip_width_m=2e-3)
    d = ext.scene_dict
    assert ext.strip_radiance == pytest.approx(0.5 / (math.pi * 2e-3))
    assert d["hidden_0"]["bsdf"]["type"] == "twosided"
    assert d["wall_spads"]["sensor"]["film"]["width"] == 4
    x0, xs0 = np.array(LINE.laser.origin), np.array(LINE.sensor.origin)
    t0 = np.linalg.norm(x0 - ext.laser_spot) + np.linalg.norm(ext.spads - xs0, axis=1)
    np.testing.assert_allclose(ext.offsets_m, t0 - 1e-3)
    with pytest.raises(ValueError, match="equally spaced"):
        X.build_extruded(LINE, spads=[(1.2, 0.1), (1.2, 0.2), (1.2, 0.5)])
    with pytest.raises(ValueError, match="emitter strip"):
        X.build_extruded(LINE, spads=[(1.2, float(A.laser_spot(LINE)[1]))])


def test_smoke_render_low_spp():
    """Tiny render: finite, non-negative, Σ transient = steady when the window holds all times,
    no arrival before the 2D earliest time (z-offsets only delay), right order of magnitude."""
    _need_mitransient()
    sc = LINE.replace(spads=SpadArray(count=2))
    H, S = X.render_extruded(sc, spp=4096, delta_t_m=0.1, n_bins=600, return_steady=True)
    assert H.shape == (2, 600) and np.all(np.isfinite(H)) and np.all(H >= 0)
    np.testing.assert_allclose(H.sum(axis=1), S, rtol=1e-4)
    H2 = A.third_bounce(sc, delta_t_m=0.1, n_bins=600)
    for s in range(2):
        assert np.nonzero(H[s])[0][0] >= np.nonzero(H2[s])[0][0]
    a = A.third_bounce_steady(sc)
    assert np.all(np.abs(S / a - 1) < 0.2)


def _check_absolute(spp, seeds, half_height_m):
    m, se = X.steady_state_2d_equivalent(LINE, spp=spp, seeds=seeds, half_height_m=half_height_m)
    a_inf = A.third_bounce_steady(LINE)
    a_fin = X.third_bounce_steady_finite_height(LINE, half_height_m)
    z = (m - a_fin) / se
    assert np.all(np.abs(z) < 4), (m / a_fin - 1, se / m)
    bias = np.abs(a_fin / a_inf - 1)
    assert np.all(np.abs(m - a_inf) < 4 * se + bias * a_inf)
    return m, se, a_inf, a_fin


def test_steady_state_absolute_quick():
    """Steady state of the extruded scene == 2D analytic H in absolute value, ~0.5 % SE."""
    _need_mitransient()
    m, se, _, _ = _check_absolute(1 << 20, (0, 1), 10.0)
    assert np.all(se / m < 0.02)


@pytest.mark.slow
def test_steady_state_absolute_1e7():
    """The key check at 10⁷ samples per SPAD × 4 seeds (~0.1 % SE). Measured (llvm_ad_mono,
    2 cores, ~10 s): relative difference to the infinite-height 2D H −0.09 … −0.20 % with SE
    0.10 %, against the predicted finite-height bias −0.17 %; with Z = 40 m: +0.07 … +0.13 %
    (SE 0.2 %, predicted bias −0.003 %)."""
    _need_mitransient()
    m, se, a_inf, a_fin = _check_absolute(10_000_000, (0, 1, 2, 3), 10.0)
    assert np.all(se / m < 3e-3)
    print("rel diff (inf height):", m / a_inf - 1, "rel diff (finite):", m / a_fin - 1,
          "rel se:", se / m)


# -- mirrors ----------------------------------------------------------------------------------


def test_steady_with_mirrors_reduces_to_the_analytic_third_bounce():
    """No mirror: the image-method midpoint rule (own visibility tests) equals the exact
    quadrature of validation.analytic on the two-segment occlusion scene (O(1/n) at the
    shadow edges: 2e-5 with 20000 nodes)."""
    from validation.cases_analytic import third_bounce_scene

    sc = third_bounce_scene("occlusion", full=False).replace(spads=SpadArray(count=8))
    h = X.steady_with_mirrors(sc, n_nodes=20000)
    ref = A.third_bounce_steady(sc)
    assert np.max(np.abs(h / ref - 1)) < 1e-4
    hz = X.steady_with_mirrors(sc, 10.0, n_nodes=20000)
    ref_z = X.third_bounce_steady_finite_height(sc, 10.0)
    assert np.max(np.abs(hz / ref_z - 1)) < 1e-4


def test_mirror_scene_paths_and_engine():
    """The mitsuba/steady_mirror scene: bounce 3 of the image method is the analytic third
    bounce of the segment alone (the mirror blocks nothing); the mirror adds 38 % at bounce 4;
    and refnlos's connect estimator (bounces 3-4) agrees with the image-method value within
    4 SE (8 seeds, t → z)."""
    from refnlos.transport import render
    from validation.cases_analytic import t_to_z
    from validation.cases_mitsuba import mirror_scene

    sc = mirror_scene(4)
    h3 = X.steady_with_mirrors(sc, bounce_max=3, n_nodes=4000)
    a3 = A.third_bounce_steady(sc.replace(objects=sc.objects[:1]))
    assert np.max(np.abs(h3 / a3 - 1)) < 1e-6
    h4 = X.steady_with_mirrors(sc, n_nodes=4000)
    assert np.all((h4 / h3 - 1 > 0.55) & (h4 / h3 - 1 < 0.70))  # 38 % of H4 = 61 % of H3
    S = np.array([render(sc, samples=100_000, seed=300 + i, estimator="connect").H.sum(-1)
                  for i in range(8)], dtype=np.float64)
    z = t_to_z((S.mean(0) - h4) / (S.std(0, ddof=1) / math.sqrt(8)), 7)
    assert np.max(np.abs(z)) < 4, z
    # the engine without the mirror path (bounce 3 only) is far off h4: the test can fail
    S3 = render(sc.with_capture(bounce_max=3), samples=100_000, seed=300,
                estimator="connect").H.sum(-1)
    assert np.all(S3 / h4 < 0.7)


def test_build_dict_mirror_and_bad_material():
    from refnlos.scene.model import Dielectric, Mirror
    from validation.cases_mitsuba import mirror_scene

    ext = X.build_extruded(mirror_scene(4), n_bins=4, max_depth=4)
    bsdfs = [v["bsdf"] for k, v in ext.scene_dict.items() if k.startswith("hidden_")]
    assert bsdfs[0]["material"]["type"] == "diffuse"
    mir = bsdfs[1]
    assert mir["type"] == "twosided" and mir["material"]["type"] == "conductor"
    assert mir["material"]["material"] == "none"
    assert mir["material"]["specular_reflectance"]["value"] == 1.0
    assert ext.integrator_dict["max_depth"] == 4
    sc = Scene(objects=(Segment((0.3, 0.3), (0.3, -0.3), material=Mirror(0.5)),))
    assert X.extruded_segments(sc).value[0] == 0.5
    bad = Scene(objects=(Segment((0.3, 0.3), (0.3, -0.3), material=Dielectric()),))
    with pytest.raises(ValueError, match=r"objects\[0\]\.material: Dielectric"):
        X.build_extruded(bad, n_bins=4)


@pytest.mark.slow
def test_mirror_steady_state_absolute_quick(tmp_path):
    """mitransient with a two-sided perfect conductor vs refnlos (the suite case, quick; also
    run by tests/validation/test_suite_quick.py, hence slow here)."""
    _need_mitransient()
    from validation.cases_mitsuba import steady_mirror

    res = steady_mirror(False, tmp_path)
    assert all(r.passed for r in res), [(r.name, r.measured, r.tolerance) for r in res]

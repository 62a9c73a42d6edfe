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

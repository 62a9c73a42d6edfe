"""Checks of the analytic (quadrature) reference against independent expectations: a closed-form
point-patch product formula, bin-sum = unbinned steady state, quadrature refinement, a brute-force
NumPy Monte Carlo of the same integral (its own visibility test), exact occlusion fractions by
symmetry, the time support, and Helmholtz reciprocity of exhaustive captures."""
import math

import numpy as np
import pytest

from refnlos.scene.model import (Box, Circle, Diffuse, Mirror, RelayWall, Scene, Segment,
                                 SpadArray)
from validation import analytic as A

RHO_W = 0.5
X_L = np.array([1.2, 0.05])


def _scene(objects, n_spads=8, **cap):
    sc = Scene(objects=tuple(objects), spads=SpadArray(count=n_spads))
    return sc.with_capture(**cap) if cap else sc


def three_segments():
    m = Diffuse(0.8)
    return (Segment((0, 0.2), (0, -0.2), m), Segment((0, 0.2), (0.2, 0.54641), m),
            Segment((-0.2, -0.54641), (0, -0.2), m))


# ------------------------------------------------------------------------------------------
# independent brute-force Monte Carlo (shares no code with validation.analytic)
# ------------------------------------------------------------------------------------------


def _blocked(p, y, q0, q1):
    """Boolean per sample: the open segment p–y[k] properly crosses segment q0–q1."""
    def cr(ax, ay, bx, by):
        return ax * by - ay * bx
    d = y - p
    o1 = cr(d[:, 0], d[:, 1], q0[0] - p[0], q0[1] - p[1])
    o2 = cr(d[:, 0], d[:, 1], q1[0] - p[0], q1[1] - p[1])
    e = q1 - q0
    o3 = cr(e[0], e[1], p[0] - q0[0], p[1] - q0[1])
    o4 = cr(e[0], e[1], y[:, 0] - q0[0], y[:, 1] - q0[1])
    return (o1 * o2 < 0) & (o3 * o4 < 0)


def _mc_third(segs, x_l, spads, rho_w, n_w, n_samples, rng, t0=None, edges=None):
    """Per SPAD: (mean, standard error) of the steady third bounce, or of binned values."""
    nb = 1 if edges is None else len(edges) - 1
    means = np.zeros((len(spads), nb))
    ses = np.zeros((len(spads), nb))
    for s, x_s in enumerate(spads):
        est = np.zeros((n_samples, nb))
        for i, (a, b, rho) in enumerate(segs):
            a, b = np.asarray(a, float), np.asarray(b, float)
            L = np.linalg.norm(b - a)
            n = np.array([-(b - a)[1], (b - a)[0]]) / L
            u = rng.random(n_samples)
            y = a + u[:, None] * (b - a)
            dl, ds = y - x_l, y - x_s
            rl, rs = np.linalg.norm(dl, axis=1), np.linalg.norm(ds, axis=1)
            cl, cs = dl @ n_w / rl, ds @ n_w / rs
            hl, hs = (x_l - y) @ n, (x_s - y) @ n
            f = (rho_w / 2) ** 2 * (rho / 2) * cl * np.abs(hl) / rl / rl * np.abs(hs) / rs * cs / rs
            ok = (cl > 0) & (cs > 0) & (hl * hs > 0)
            for j, (c, d, _) in enumerate(segs):
                if j != i:
                    c, d = np.asarray(c, float), np.asarray(d, float)
                    ok &= ~_blocked(x_l, y, c, d) & ~_blocked(x_s, y, c, d)
            val = np.where(ok, f * L, 0.0)
            if edges is None:
                est[:, 0] += val
            else:
                t = t0[s] + rl + rs
                k = np.searchsorted(edges, t, side="right") - 1
                inside = (k >= 0) & (k < nb)
                est[np.nonzero(inside)[0], k[inside]] += val[inside]
        means[s] = est.mean(axis=0)
        ses[s] = est.std(axis=0, ddof=1) / math.sqrt(n_samples)
    return means, ses


# ------------------------------------------------------------------------------------------


def test_point_patch_equals_product_formula():
    """(a) A tiny patch: steady H = ε · (ρw/2)²(ρo/2) cos_l cos_yl / r_l · cos_ys cos_s / r_s."""
    eps = 1e-4
    c = np.array([0.3, 0.15])
    tang = np.array([math.cos(1.1), math.sin(1.1)])
    p0, p1 = c - 0.5 * eps * tang, c + 0.5 * eps * tang
    rho_o = 0.7
    sc = _scene([Segment(tuple(p0), tuple(p1), Diffuse(rho_o))])
    spads = np.array(sc.spads.positions())
    H = A.third_bounce_steady(sc, laser_spot=X_L)
    n = np.array([-tang[1], tang[0]])
    n_w = np.array([-1.0, 0.0])
    dl = c - X_L
    rl = np.linalg.norm(dl)
    for s, x_s in enumerate(spads):
        ds = c - x_s
        rs = np.linalg.norm(ds)
        want = (eps * (RHO_W / 2) ** 2 * (rho_o / 2) * (n_w @ dl / rl) * abs(n @ dl / rl) / rl
                * abs(n @ ds / rs) * (n_w @ ds / rs) / rs)
        assert H[s] == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("objects", [three_segments(), (Box(-0.2, 0.0, -0.2, 0.2),)])
def test_bins_sum_to_steady(objects):
    """(b) Σ_n H[s, n] (binned quadrature) equals the unbinned steady state to 1e-6."""
    sc = _scene(objects, n_spads=16, delta_t_m=0.003, n_bins=3333)
    H = A.third_bounce(sc)
    S = A.third_bounce_steady(sc)
    assert np.all(S > 0)
    np.testing.assert_allclose(H.sum(axis=1), S, rtol=1e-6)


def test_refinement_converged():
    """(c) Doubling the Gauss–Legendre order and halving the cells changes H < 1e-7 (relative)."""
    sc = _scene(three_segments(), n_spads=8, delta_t_m=0.003, n_bins=1500, t_start_m=3.0)
    H = A.third_bounce(sc)
    H2 = A.third_bounce(sc, order=16, kappa=0.15)
    Hc = A.third_bounce(sc, order=4, kappa=0.6)
    err = np.abs(H2 - H).max() / H.max()
    assert err < 1e-7
    # the coarse rule is measurably worse, so the comparison can fail
    assert np.abs(Hc - H2).max() / H.max() > err
    # unbinned (long cells): the same refinement
    S = A.third_bounce_steady(sc)
    S2 = A.third_bounce_steady(sc, order=16, kappa=0.15)
    Sc = A.third_bounce_steady(sc, order=2, kappa=3.0)
    assert np.abs(S2 - S).max() / S.max() < 1e-7
    assert np.abs(Sc - S2).max() / S.max() > 1e-7


def test_monte_carlo_agrees():
    """(d) Brute-force MC (uniform points, own visibility) vs quadrature: steady per SPAD within
    4 standard errors, coarse bins within 5."""
    objects = [Segment((0.0, 0.25), (0.1, -0.25), Diffuse(0.5)),
               Segment((0.5, 0.12), (0.45, -0.02), Diffuse(0.3)),
               Segment((0.3, -0.3), (0.2, -0.1), Diffuse(0.9))]
    sc = _scene(objects, n_spads=6)
    segs = [(o.p0, o.p1, o.material.albedo) for o in objects]
    spads = np.array(sc.spads.positions())
    x_l = A.laser_spot(sc)
    n_w = np.array(sc.wall.normal)
    rng = np.random.default_rng(1)
    m, se = _mc_third(segs, x_l, spads, RHO_W, n_w, 1_000_000, rng)
    S = A.third_bounce_steady(sc)
    z = (m[:, 0] - S) / se[:, 0]
    assert np.all(np.abs(z) < 4), z
    assert np.all(se[:, 0] / S < 3e-3)  # the check is sharp (≤ 0.3 % standard error)
    # binned: Δt = 0.1 m windows with first_and_last
    edges = np.arange(3.5, 6.0, 0.1)
    x0 = np.array(sc.laser.origin)
    xs0 = np.array(sc.sensor.origin)
    t0 = np.linalg.norm(x0 - x_l) + np.linalg.norm(spads - xs0, axis=1)
    mb, seb = _mc_third(segs, x_l, spads, RHO_W, n_w, 400_000, rng, t0=t0, edges=edges)
    Hb = A.third_bounce(sc, delta_t_m=0.1, n_bins=len(edges) - 1, t_start_m=3.5)
    assert Hb.sum() > 0.99 * S.sum()  # the window holds the response
    nz = seb > 0
    zb = (mb[nz] - Hb[nz]) / seb[nz]
    assert np.all(np.abs(zb) < 5), zb
    assert np.all(Hb[~nz] == 0)  # no MC sample there ⇒ quadrature support must be empty too


def test_occlusion_fractions():
    """(e) Fully hidden → 0 exactly; half hidden (symmetric setup, x_l = x_s) → exactly 1/2."""
    target = Segment((0.0, -0.2), (0.0, 0.2), Diffuse(0.5))
    x = (1.2, 0.0)
    spads = [x]
    free = A.third_bounce_steady(_scene([target]), laser_spot=x, spads=spads)[0]
    black = Diffuse(0.0)
    # occluder at x = 0.6 spanning y ∈ [0, 0.1]: its shadow from (1.2, 0) on x = 0 is y ∈ [0, 0.2]
    half = A.third_bounce_steady(_scene([target, Segment((0.6, 0.0), (0.6, 0.1), black)]),
                                 laser_spot=x, spads=spads)[0]
    full = A.third_bounce_steady(_scene([target, Segment((0.6, -0.15), (0.6, 0.15), black)]),
                                 laser_spot=x, spads=spads)[0]
    assert free > 0
    assert half == pytest.approx(0.5 * free, rel=1e-9)
    assert full == 0.0
    # a segment partly behind the wall's line contributes only its front part
    a = A.third_bounce_steady(_scene([Segment((0.8, 0.3), (1.5, 0.3))]), laser_spot=x,
                              spads=[(1.2, -0.2)])[0]
    b = A.third_bounce_steady(_scene([Segment((0.8, 0.3), (1.2, 0.3))]), laser_spot=x,
                              spads=[(1.2, -0.2)])[0]
    assert a == pytest.approx(b, rel=1e-9) and a > 0
    # a segment whose line separates x_l and x_s transmits nothing (reflection only)
    sep = A.third_bounce_steady(_scene([Segment((0.5, 0.0), (0.9, 0.0))]), laser_spot=(1.2, 0.3),
                                spads=[(1.2, -0.3)])[0]
    assert sep == 0.0


def test_time_support():
    """(f) Nonzero bins lie exactly between min and max of t(u) = t0 + r_l + r_s."""
    a, b = np.array([0.1, -0.3]), np.array([0.4, 0.35])
    sc = _scene([Segment(tuple(a), tuple(b))], n_spads=5, delta_t_m=0.003, n_bins=2000)
    H = A.third_bounce(sc)
    x_l = A.laser_spot(sc)
    x0, xs0 = np.array(sc.laser.origin), np.array(sc.sensor.origin)
    u = np.linspace(0, 1, 2_000_001)
    y = a + u[:, None] * (b - a)
    for s, x_s in enumerate(sc.spads.positions()):
        t = (np.linalg.norm(x0 - x_l) + np.linalg.norm(np.asarray(x_s) - xs0)
             + np.linalg.norm(y - x_l, axis=1) + np.linalg.norm(y - x_s, axis=1))
        nz = np.nonzero(H[s])[0]
        assert nz[0] == int(t.min() // 0.003) and nz[-1] == int(t.max() // 0.003)
        assert len(nz) == nz[-1] - nz[0] + 1  # contiguous support (no occluder here)


def test_exhaustive_reciprocity_and_confocal():
    """Helmholtz reciprocity: H[l, s] == H[s, l] (same device for laser and sensor); confocal
    rows equal the exhaustive diagonal."""
    sc = _scene(three_segments(), n_spads=5, delta_t_m=0.01, n_bins=500)
    E = A.third_bounce_exhaustive(sc)
    assert E.shape == (5, 5, 500) and E.max() > 0
    np.testing.assert_allclose(E, E.transpose(1, 0, 2), rtol=0, atol=1e-12 * E.max())
    C = A.third_bounce_confocal(sc)
    np.testing.assert_allclose(C, E[np.arange(5), np.arange(5)], rtol=1e-12)


def test_laser_spot_and_errors():
    sc = Scene()
    x = A.laser_spot(sc)
    o, t = np.array(sc.laser.origin), np.array(sc.laser.target)
    assert x[0] == pytest.approx(1.2)
    assert (x - o)[1] * (t - o)[0] == pytest.approx((x - o)[0] * (t - o)[1])  # on the ray
    with pytest.raises(ValueError, match="Circle"):
        A.third_bounce_steady(Scene(objects=(Circle((0, 0), 0.2),)))
    with pytest.raises(ValueError, match="Mirror"):
        A.third_bounce_steady(Scene(objects=(Segment((0, 0), (0, 1), Mirror()),)))
    with pytest.raises(ValueError, match="off the relay wall"):
        A.third_bounce_steady(Scene(objects=(Segment((0, 0), (0, 1)),)), spads=[(1.0, 0.0)])
    with pytest.raises(ValueError, match="misses the relay wall"):
        A.laser_spot(Scene(wall=RelayWall((1.2, 0.5), (1.2, 1.0))))


# ------------------------------------------------------------------------------------------
# fourth bounce
# ------------------------------------------------------------------------------------------


def _mc_fourth(segs, x_l, spads, rho_w, n_w, n_samples, rng):
    """Brute-force MC of the steady fourth bounce: uniform (y1, y2) over ordered pairs."""
    means, ses = np.zeros(len(spads)), np.zeros(len(spads))
    segs = [(np.asarray(a, float), np.asarray(b, float), r) for a, b, r in segs]
    for s, x_s in enumerate(spads):
        est = np.zeros(n_samples)
        for i, (a, b, ra) in enumerate(segs):
            for j, (c, d, rb) in enumerate(segs):
                if i == j:
                    continue
                La, Lb = np.linalg.norm(b - a), np.linalg.norm(d - c)
                na = np.array([-(b - a)[1], (b - a)[0]]) / La
                nb = np.array([-(d - c)[1], (d - c)[0]]) / Lb
                y1 = a + rng.random(n_samples)[:, None] * (b - a)
                y2 = c + rng.random(n_samples)[:, None] * (d - c)
                d1, d12, d2 = y1 - x_l, y2 - y1, y2 - x_s
                r1, r12, r2 = (np.linalg.norm(v, axis=1) for v in (d1, d12, d2))
                cl, cs = d1 @ n_w / r1, d2 @ n_w / r2
                f = ((rho_w / 2) ** 2 * (ra / 2) * (rb / 2) * cl * np.abs(d1 @ na) / r1 / r1
                     * np.abs(d12 @ na) * np.abs(d12 @ nb) / r12 ** 3
                     * np.abs(d2 @ nb) / r2 * cs / r2)
                ok = (cl > 0) & (cs > 0)
                ok &= ((x_l - y1) @ na) * (d12 @ na) > 0  # same side at y1
                ok &= ((-d12) @ nb) * ((x_s - y2) @ nb) > 0  # same side at y2
                for k, (e, g, _) in enumerate(segs):
                    if k != i:
                        ok &= ~_blocked(x_l, y1, e, g)
                    if k != j:
                        ok &= ~_blocked(x_s, y2, e, g)
                    if k not in (i, j):
                        ok &= ~_blocked_pairs(y1, y2, e, g)
                est += np.where(ok, f * La * Lb, 0.0)
        means[s] = est.mean()
        ses[s] = est.std(ddof=1) / math.sqrt(n_samples)
    return means, ses


def _blocked_pairs(p, y, q0, q1):
    def cr(ax, ay, bx, by):
        return ax * by - ay * bx
    d = y - p
    o1 = cr(d[:, 0], d[:, 1], q0[0] - p[:, 0], q0[1] - p[:, 1])
    o2 = cr(d[:, 0], d[:, 1], q1[0] - p[:, 0], q1[1] - p[:, 1])
    e = q1 - q0
    o3 = cr(e[0], e[1], p[:, 0] - q0[0], p[:, 1] - q0[1])
    o4 = cr(e[0], e[1], y[:, 0] - q0[0], y[:, 1] - q0[1])
    return (o1 * o2 < 0) & (o3 * o4 < 0)


FOURTH_OBJECTS = [Segment((0.1, 0.05), (0.5, 0.45), Diffuse(0.8)),  # a V opening to the wall
                  Segment((0.5, -0.45), (0.1, -0.05), Diffuse(0.6)),
                  Segment((0.35, -0.06), (0.35, 0.06), Diffuse(0.0))]  # black occluder between


def test_fourth_bounce_monte_carlo_and_bins():
    """Fourth bounce: steady state vs brute-force MC (4 SE per SPAD); the occluder matters;
    Σ bins == steady; outer refinement (measured: steady 1e-5 → 3e-6 from 32 → 64 cells; bins
    ~1.5e-3 of the peak bin at 32 → 64 cells, converging like h^1.3)."""
    sc = _scene(FOURTH_OBJECTS, n_spads=2, delta_t_m=0.01, n_bins=600)
    S = A.fourth_bounce_steady(sc, outer_cells=32)
    S2 = A.fourth_bounce_steady(sc, outer_cells=64)
    assert np.all(S > 0)
    assert np.abs(S2 - S).max() / S.max() < 1e-4
    free = A.fourth_bounce_steady(_scene(FOURTH_OBJECTS[:2], n_spads=2), outer_cells=32)
    assert np.all(free > 1.1 * S)  # the occluder removes a sizeable part (≈ 24 %)
    segs = [(o.p0, o.p1, o.material.albedo) for o in FOURTH_OBJECTS]
    m, se = _mc_fourth(segs, A.laser_spot(sc), np.array(sc.spads.positions()), RHO_W,
                       np.array(sc.wall.normal), 400_000, np.random.default_rng(2))
    z = (m - S2) / se
    assert np.all(np.abs(z) < 4), z
    assert np.all(se / S2 < 2e-3)
    H = A.fourth_bounce(sc, outer_cells=16)
    np.testing.assert_allclose(H.sum(axis=1), A.fourth_bounce_steady(sc, outer_cells=16),
                               rtol=1e-9)
    H2 = A.fourth_bounce(sc, outer_cells=32)
    assert np.abs(H2 - H).sum() / H2.sum() < 1e-2

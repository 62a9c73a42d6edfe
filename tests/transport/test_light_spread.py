"""NLOS light spreads (``LaserDevice.spread``, Flatland's ``light_source.spread``).

Independent expectations: on a scene with only the relay wall, the flux reaching vertex x1 is
the share of the emitted power aimed at the wall (an angle ratio, or a cosine-weighted
quadrature for the area source), and the first-bounce H of a diffuse wall is
H_s = (ρ/2)·E(x_s), the 2D Lambertian radiance f·E of the irradiance E at the SPAD point
(point source: E = cos θ / (2π d); cone: 2π / angle times that; beam: 1 / strip length). A beam
of vanishing width, or a cone of vanishing angle, is the laser again. Tolerances are 4 standard
errors of the Monte Carlo estimates (binomial for the flux share; the SPAD-to-SPAD spread of the
H ratio over √n for the means; the seed-to-seed spread for the laser limits).
"""
import dataclasses
import math

import numpy as np
import pytest

from refnlos import reconstruct, render
from refnlos.scene import SceneError, builtin_scene, dumps_toml, loads_flatland_json, loads_toml
from refnlos.scene.model import CaptureSettings, LaserDevice, Scene
from refnlos.transport.scene_data import TransportError

N = 400_000
RHO = 0.5                                  # the default wall's albedo
ORIGIN = np.array([0.0, -0.6])             # LaserDevice() origin
WALL_Y = (-1.0, 1.0)                       # the default wall, x = 1.2


def _wall_only(spread, samples=N, **laser):
    return Scene(name=f"wall-{spread}", objects=(), laser=LaserDevice(spread=spread, **laser),
                 capture=CaptureSettings(bounce_min=1, bounce_max=1, estimator="vicinity",
                                         samples=samples))


def _first_bounce(spread, seed=3, **laser):
    c = render(_wall_only(spread, **laser), tally=True, seed=seed)
    return c, float(c.metadata["flux_per_bounce"][1]), c.H.astype(np.float64).sum(axis=1)


def _point_irradiance(xs):
    v = xs - ORIGIN
    d = np.linalg.norm(v, axis=1)
    return np.abs(v[:, 0]) / d / (2 * math.pi * d)


def _angle(p):
    return math.atan2(p[1] - ORIGIN[1], p[0] - ORIGIN[0])


def _assert_ratio(S, expect, inside):
    """mean of H_s / expected over the SPADs ``inside`` is 1 within 4 standard errors."""
    r = S[inside] / expect[inside]
    se = r.std(ddof=1) / math.sqrt(inside.sum())
    assert abs(r.mean() - 1.0) < 4 * se + 0.01, (r.mean(), se)   # + O(r) vicinity bias


def test_point_source_flux_share_and_irradiance():
    c, flux, S = _first_bounce("point")
    share = (_angle((1.2, WALL_Y[1])) - _angle((1.2, WALL_Y[0]))) / (2 * math.pi)   # 0.19879
    assert abs(flux - share) < 4 * math.sqrt(share * (1 - share) / N), (flux, share)
    _assert_ratio(S, RHO / 2 * _point_irradiance(c.spad_points), np.ones(len(S), bool))
    # time: a first-bounce path x0 → x1 → x_s0 (the sensor sits at the device) is 2|x0 − x_s|
    d = np.linalg.norm(c.spad_points - ORIGIN, axis=1)
    peak = c.H.argmax(axis=1)
    assert np.all(np.abs(peak - np.floor(2 * d / c.delta_t_m)) <= 3), peak   # r = 3.5 mm
    assert c.metadata["light_spread"] == "point" and c.laser_delta == 0.0


def test_cone_source_share_and_irradiance():
    c, flux, S = _first_bounce("cone")
    lo_w, hi_w = _angle((1.2, WALL_Y[0])), _angle((1.2, WALL_Y[1]))
    aim = _angle(LaserDevice().target)
    half = 0.15 * math.pi
    share = (min(hi_w, aim + half) - max(lo_w, aim - half)) / (2 * half)        # 0.99195
    assert abs(flux - share) < 4 * math.sqrt(share * (1 - share) / N) + 1e-6, (flux, share)
    ang = np.arctan2(c.spad_points[:, 1] - ORIGIN[1], c.spad_points[:, 0] - ORIGIN[0])
    inside = np.abs(ang - aim) < half - 0.02
    expect = RHO / 2 * _point_irradiance(c.spad_points) * (2 * math.pi / (0.3 * math.pi))
    _assert_ratio(S, expect, inside)
    assert np.all(S[np.abs(ang - aim) > half + 0.02] == 0)


def test_beam_source_lights_a_strip_uniformly():
    c, flux, S = _first_bounce("beam")
    assert flux == 1.0                     # every ray of the beam meets the long wall
    aim = np.array(LaserDevice().target) - ORIGIN
    aim /= np.linalg.norm(aim)
    strip = 0.4 / abs(aim[0])              # the beam's footprint on the wall x = 1.2 (m)
    spot_y = LaserDevice().target[1]
    y = c.spad_points[:, 1]
    inside = np.abs(y - spot_y) < strip / 2 - 0.01
    _assert_ratio(S, np.full(len(S), RHO / 2 / strip), inside)
    assert np.all(S[np.abs(y - spot_y) > strip / 2 + 0.01] == 0)


def test_area_source_cosine_emission():
    c, flux, S = _first_bounce("area")
    aim = np.array(LaserDevice().target) - ORIGIN
    aim /= np.linalg.norm(aim)
    perp = np.array([-aim[1], aim[0]])
    # quadrature: strip position u (uniform over 0.4 m), emission angle θ with density cos θ / 2
    u = (np.arange(400) + 0.5) / 400 - 0.5
    th = ((np.arange(2000) + 0.5) / 2000 - 0.5) * math.pi
    o = ORIGIN + 0.4 * u[:, None, None] * perp
    w = np.cos(th)[None, :, None] * aim + np.sin(th)[None, :, None] * perp
    t = (1.2 - o[..., 0]) / w[..., 0]
    yh = o[..., 1] + t * w[..., 1]
    hit = (t > 0) & (yh >= WALL_Y[0]) & (yh <= WALL_Y[1])
    share = float((hit * np.cos(th)[None, :] / 2).sum() * (math.pi / 2000) / 400)
    assert abs(flux - share) < 4 * math.sqrt(share * (1 - share) / N) + 2e-3, (flux, share)
    # irradiance at x_s: ∫ du / 0.4 · (cos θ_e / 2) · cos θ_i / d over the strip
    E = []
    for xs in c.spad_points:
        v = xs - (ORIGIN + 0.4 * u[:, None] * perp)
        d = np.linalg.norm(v, axis=1)
        cos_e = np.clip(v @ aim / d, 0, None)
        E.append(np.mean(cos_e / 2 * np.abs(v[:, 0]) / d / d))
    _assert_ratio(S, RHO / 2 * np.array(E), np.ones(len(S), bool))


@pytest.mark.parametrize("spread,laser", [("beam", dict(width_m=1e-7)),
                                          ("cone", dict(spread_rad=1e-7))])
def test_vanishing_spread_is_the_laser(spread, laser):
    """Line, bounce window [3, 11], connect: the steady per-SPAD H of a beam 0.1 µm wide (a
    cone of 0.1 µrad) agrees with the laser's within 4 seed standard errors."""
    sc = builtin_scene("Line").with_capture(samples=40_000, estimator="connect")
    ref = [render(sc, seed=s).H.astype(np.float64).sum() for s in (1, 2, 3, 4)]
    sp = render(sc.replace(laser=dataclasses.replace(sc.laser, spread=spread, **laser)),
                seed=7).H.astype(np.float64).sum()
    se = np.std(ref, ddof=1)
    assert abs(sp - np.mean(ref)) < 4 * se * math.sqrt(1 + 1 / 4), (sp, ref)


def test_spread_rules_and_files():
    line = builtin_scene("Line")
    point = line.replace(laser=dataclasses.replace(line.laser, spread="Point", width_m=0.3))
    assert point.laser.spread == "point"            # aliases canonicalised
    with pytest.raises(SceneError, match="laser.spread"):
        from refnlos.scene import validate_scene
        validate_scene(point.with_capture(mode="confocal"))
    with pytest.raises(TransportError, match="deterministic"):
        render(point.with_capture(samples=10, estimator="deterministic"))
    with pytest.raises(TransportError, match="laser.spread"):
        render(point.with_capture(samples=10), mode="confocal")
    back = loads_toml(dumps_toml(point))
    assert back.laser == point.laser
    assert loads_toml(dumps_toml(line)).laser == line.laser
    assert "spread" not in dumps_toml(line)         # a laser scene's file is unchanged
    import json
    from pathlib import Path
    src = Path(__file__).resolve().parents[2] / "scenes/flatland/article_scenes"
    cfg = json.loads((src / "fig5/Three segments.json").read_text())

    def flatland(spread, method):
        c = json.loads(json.dumps(cfg))
        c["light_source"]["spread"] = spread
        c["capture"]["method"] = method
        return loads_flatland_json(json.dumps(c))

    cone = flatland("Cone", "Non-confocal")
    assert cone.laser.spread == "cone" and cone.laser.spread_rad == pytest.approx(0.3 * math.pi)
    assert cone.laser.width_m == pytest.approx(0.4)
    with pytest.raises(SceneError, match="light_source.spread"):
        flatland("Area", "Confocal")


def test_imaging_drops_the_device_leg():
    """A spread capture images with δ = 0 (no |x0 − x_l|), and the confocal camera says it
    assumes a laser."""
    line = builtin_scene("Line").with_capture(samples=2000)
    c = render(line.replace(laser=dataclasses.replace(line.laser, spread="cone")), seed=1)
    assert c.laser_delta == 0.0
    r = reconstruct(c, camera="time-gated", filter="none", resolution=(32, 18))
    assert r.params["laser_delta"] == 0.0 and "note" not in r.params
    r = reconstruct(c, camera="confocal", filter="none", resolution=(32, 18))
    assert "assumes a laser" in r.params["note"]
    laser = render(line, seed=1)
    assert reconstruct(laser, filter="none", resolution=(32, 18)).params["laser_delta"] == 1.0


def test_fluence_picture_follows_the_spread():
    """The fluence picture of an NLOS scene emits from its light device by its spread: an
    isotropic point lights the region behind the device (x < 0), the laser does not."""
    from refnlos.transport.fluence import device_emitter, render_fluence
    from refnlos.scene.model import AreaEmitter

    line = builtin_scene("Line")
    pics = {}
    for spread in ("laser", "point"):
        sc = line.replace(laser=dataclasses.replace(line.laser, spread=spread))
        pics[spread] = render_fluence(sc, (64, 36), samples=20_000, max_bounces=0)
    behind = (slice(None), slice(0, 10))        # columns x < −1.2 m, left of the device
    assert pics["laser"][behind].sum() == 0 and pics["point"][behind].sum() > 0
    a = device_emitter(LaserDevice(spread="area"))
    assert isinstance(a, AreaEmitter)
    aim = np.subtract(LaserDevice().target, LaserDevice().origin)
    e = np.subtract(a.p1, a.p0)
    assert np.dot([-e[1], e[0]], aim) > 0 and abs(np.dot(e, aim)) < 1e-12
    assert math.isclose(np.linalg.norm(e), 0.4)

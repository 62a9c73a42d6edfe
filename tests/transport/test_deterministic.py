"""estimator="deterministic": bounce-3 quadrature (+ connect MC for bounces >= 4)."""
import numpy as np
import pytest

from refnlos.scene.model import CaptureSettings, Diffuse, Polygon, Scene, Segment, SpadArray
from refnlos.transport import render
from validation.analytic import third_bounce, third_bounce_confocal

from _bunny import bunny_polygon_points
from _helpers import batch_estimates, mean_and_stderr

TILTED = Segment((0.5355, 0.2349), (0.3645, -0.2349))


def _scene(objs, n_spads=16, **cap):
    kw = dict(bounce_min=3, bounce_max=3, n_bins=3333)
    kw.update(cap)
    return Scene(name="det", objects=tuple(objs), spads=SpadArray(count=n_spads),
                 capture=CaptureSettings(**kw))


@pytest.mark.parametrize("mode", ["single", "confocal"])
def test_quadrature_matches_analytic(mode):
    sc = _scene([TILTED, Segment((0.0, 0.2), (0.0, -0.2))])
    cap = render(sc, estimator="deterministic", mode=mode, samples=1)
    ref = third_bounce(sc) if mode == "single" else third_bounce_confocal(sc)
    # Node-wise visibility: O(h) error where one segment shadows the other (h = Δt/8).
    np.testing.assert_allclose(cap.steady_state(), ref.sum(-1), rtol=1e-3)
    assert np.linalg.norm(cap.H - ref) / np.linalg.norm(ref) < 3e-3


def test_higher_bounces_match_connect():
    """Bounces 3-5 of two facing segments: quadrature + MC vs. pure connect MC."""
    sc = _scene([TILTED, Segment((0.0, 0.2), (0.0, -0.2))], n_spads=8, bounce_max=5)
    det, _ = batch_estimates(sc, 200_000, 16, estimator="deterministic", seed=1)
    con, _ = batch_estimates(sc, 200_000, 16, estimator="connect", seed=2)
    md, ed = mean_and_stderr(det.sum(-1))
    mc, ec = mean_and_stderr(con.sum(-1))
    z = np.abs(md - mc) / np.hypot(ed, ec)
    assert np.all(z < 4), z
    assert np.all(ed < ec)          # the quadrature removed the bounce-3 variance


def test_bunny_self_occlusion_matches_connect():
    pts = bunny_polygon_points()
    if pts is None:
        pytest.skip("Bunny CSV not available")
    sc = _scene([Polygon(tuple(map(tuple, pts)), Diffuse(0.5))], n_spads=8)
    det = render(sc, estimator="deterministic", samples=1).steady_state()
    con, _ = batch_estimates(sc, 400_000, 16, estimator="connect", seed=3)
    m, e = mean_and_stderr(con.sum(-1))
    assert np.all(np.abs(det - m) < 4 * e + 2e-3 * det), (det / m)


def test_quadrature_memory_is_planned_and_split_into_launches(monkeypatch):
    """#35 item 4: the quadrature's nodes and lanes are planned before any is built (a plan
    beyond the available memory is refused, naming the nodes and the fix), and a launch holds at
    most QUADRATURE_LANES_MAX lanes: split, H equals the one-launch H to
    float32 accumulation (the deposits' order changes; 2e-6 of the maximum). Here 8 launches of
    one spot each, where the default makes one launch of all 8."""
    from refnlos.runtime import disk_cache
    from refnlos.transport import deterministic as D
    from refnlos.transport import setup_cache
    from refnlos.transport.scene_data import TransportError

    with pytest.raises(TransportError, match=r"bounce-3 quadrature nodes \(100000, host\).*"
                                             r"larger capture.delta_t_m"):
        D.check_quadrature_memory(100_000, 64, available=1 << 20)
    assert D.check_quadrature_memory(1000, 8, available=1 << 30) == (
        D.NODE_HOST_BYTES * 1000 + D.QUADRATURE_LANE_BYTES * 8000)
    sc = _scene([TILTED, Segment((0.0, 0.2), (0.0, -0.2))], n_spads=8)
    monkeypatch.setenv(disk_cache.ENV_DIR, "off")
    setup_cache.clear()
    one = render(sc, estimator="deterministic", mode="confocal", samples=1).H
    launches = []
    real = D._node_connections
    monkeypatch.setattr(D, "_node_connections",
                        lambda K, nodes, spots, **k: launches.append(len(nodes[0]) * len(spots))
                        or real(K, nodes, spots, **k))
    monkeypatch.setattr(D, "QUADRATURE_LANES_MAX", 3000)
    setup_cache.clear()
    split = render(sc, estimator="deterministic", mode="confocal", samples=1).H
    n_nodes = launches[0]                 # 2401 nodes: one confocal spot per launch
    assert launches == [n_nodes] * 8 and n_nodes <= 3000 < 2 * n_nodes, launches
    assert np.max(np.abs(split - one)) <= 2e-6 * np.max(one)
    assert np.max(one) > 0

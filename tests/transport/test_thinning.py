"""Connection thinning (refnlos.transport.thinning): auto connects a share p of the connecting
vertices on scenes with a delta material.

Independent expectations: the optimum against a grid search of the variance × cost objective;
unbiasedness against renders that connect every vertex (other seeds; tolerance from the
spread of the seeds); p = 1 against the kernel without thinning, bit for bit; a repeated pilot
against the first one.
"""
import dataclasses
import math

import numpy as np
import pytest

from refnlos.scene import load_scene
from refnlos.scene.model import Circle, Dielectric
from refnlos.transport import render, setup_cache, thinning
from refnlos.transport.render import TransportError


def _lens():
    """Flatland's Line seen through a glass circle (n = 1.5): the benchmarks' glass scene."""
    base = load_scene("Line")
    glass = Circle(center=(0.55, 0.0), radius_m=0.15, material=Dielectric(ior=1.5))
    sc = dataclasses.replace(base, name="Glass circle + Line", objects=base.objects + (glass,))
    return dataclasses.replace(sc, capture=dataclasses.replace(sc.capture, bounce_min=3,
                                                               bounce_max=5))


def _steady(cap):
    return np.asarray(cap.H, np.float64).sum(-1)


def _objective(V, M, c0, c1, p):
    return (V - M + M / p) * (c0 + p * c1)


@pytest.mark.parametrize("V, M, c0, c1", [(1.59, 1.5e-3, 1.65, 1.38), (10.0, 1.0, 1.0, 4.0),
                                          (5.0, 0.5, 3.0, 0.2), (2.0, 1.9, 1.0, 1.0)])
def test_optimal_probability_minimises_variance_times_cost(V, M, c0, c1):
    """The rounded p is within the rounding step of the grid optimum of (V − M + M/p)(c0 + p c1)
    over [P_MIN, 1]: the objective at p is at most 1 % above the grid's minimum (a step of
    2^(1/4) off the optimum costs ≤ 0.7 % on this convex objective)."""
    p = thinning.optimal_probability(V, M, c0, c1)
    grid = np.geomspace(thinning.P_MIN, 1.0, 20001)
    best = _objective(V, M, c0, c1, grid).min()
    assert thinning.P_MIN <= p <= 1.0
    assert _objective(V, M, c0, c1, p) <= 1.01 * best
    k = math.log2(p) * thinning.P_STEPS
    assert abs(k - round(k)) < 1e-9          # a power of 2^(1/4)


def test_optimal_probability_keeps_every_connection_when_they_carry_the_variance():
    # V <= M: the connections carry all the variance (no vicinity part) -> p = 1
    assert thinning.optimal_probability(1.0, 1.0, 1.0, 1.0) == 1.0
    assert thinning.optimal_probability(0.5, 1.0, 1.0, 10.0) == 1.0
    # degenerate or non-finite statistics -> p = 1 (the unthinned kernel)
    for bad in [(float("nan"), 1.0, 1.0, 1.0), (1.0, 0.0, 1.0, 1.0), (2.0, 1.0, 0.0, 1.0),
                (2.0, 1.0, 1.0, 0.0), (float("inf"), 1.0, 1.0, 1.0)]:
        assert thinning.optimal_probability(*bad) == 1.0
    # a vanishing connection part is clipped at P_MIN
    assert thinning.optimal_probability(1.0, 1e-12, 1.0, 1.0) == thinning.P_MIN


@pytest.mark.parametrize("scene, p", [("line", 0.25), ("lens", 0.125)])
def test_thinned_connections_are_unbiased(scene, p):
    """connect with a share p of the connections (weight 1/p) against connect with every
    connection, other seeds. Per SPAD, the steady sums of 8 renders on each side give the
    standard errors; the difference of the means divided by the combined error is t-like
    (7 dof per side): |z| of the sum over SPADs < 5 (two-sided p ~ 1e-3 for t_7) and the rms
    of the per-SPAD z < 2 (expected ~1.2 with 7 dof)."""
    sc = load_scene("Line") if scene == "line" else _lens()
    n, k = (20_000, 8) if scene == "line" else (60_000, 8)
    thin = np.stack([_steady(render(sc, samples=n, seed=100 + i, estimator="connect",
                                    connection_probability=p)) for i in range(k)])
    full = np.stack([_steady(render(sc, samples=n, seed=200 + i, estimator="connect"))
                     for i in range(k)])
    assert thin.sum() > 0 and full.sum() > 0
    a, b = thin.sum(1), full.sum(1)
    z_tot = (a.mean() - b.mean()) / math.sqrt(a.var(ddof=1) / k + b.var(ddof=1) / k)
    assert abs(z_tot) < 5, z_tot
    se = np.sqrt(thin.var(0, ddof=1) / k + full.var(0, ddof=1) / k)
    ok = se > 0
    z = (thin.mean(0) - full.mean(0))[ok] / se[ok]
    assert np.sqrt(np.mean(z ** 2)) < 2.0


def test_probability_one_is_the_kernel_without_thinning_and_auto_skips_scenes_without_delta():
    sc = load_scene("Line")
    kw = dict(samples=5000, seed=3, estimator="connect", reproducible=True, threads=1)
    a = render(sc, **kw)
    b = render(sc, connection_probability=1.0, **kw)
    assert np.array_equal(a.H, b.H) and a.H.sum() > 0
    assert a.metadata["connection_probability"] == 1.0
    # no delta material: auto runs no pilot and connects every vertex
    before = list(setup_cache.stats["thinning"])
    c = render(load_scene("Bunny"), samples=2000, seed=1)
    assert c.metadata["estimator"] == "auto" and c.metadata["connection_probability"] == 1.0
    assert "connection_pilot" not in c.metadata
    # a mirror alone (Flatland's fig10 / fig11): no non-delta hidden vertex to connect from
    from refnlos.scene.model import Mirror
    base = load_scene("Line")
    mirror = dataclasses.replace(base, objects=tuple(
        dataclasses.replace(o, material=Mirror()) for o in base.objects))
    m = render(mirror, samples=2000, seed=1).metadata
    assert "has_mirror" in m["kernel_features"]
    assert m["connection_probability"] == 1.0 and "connection_pilot" not in m
    assert setup_cache.stats["thinning"] == before


def test_auto_thins_through_glass_reproducibly(monkeypatch):
    """auto on the glass scene: the pilot finds the connection part's second moment far below
    the variance (the vicinity-rule deposits through the glass carry it), so p < 1 and p is
    the optimum of its own statistics; the pilot has fixed seeds, so after the caches are
    emptied the same seed gives the same p and (reproducible accumulation, one thread) the
    same H bit for bit."""
    sc = _lens()
    kw = dict(samples=20_000, seed=5, reproducible=True, threads=1)
    first = render(sc, **kw)
    m = first.metadata
    p, st = m["connection_probability"], m["connection_pilot"]
    assert m["estimator_used"] == "deterministic" and p < 1.0
    assert st["M"] < 0.1 * st["V"] and st["c0"] > 0 and st["c1"] > 0
    assert p == thinning.optimal_probability(st["V"], st["M"], st["c0"], st["c1"])
    hits = setup_cache.stats["thinning"][0]
    again = render(sc, **kw)
    assert setup_cache.stats["thinning"][0] == hits + 1          # memory hit
    assert np.array_equal(first.H, again.H)
    setup_cache.clear()
    monkeypatch.setenv("REFNLOS_SETUP_CACHE_DIR", "off")   # no disk entry: the pilot again
    misses = setup_cache.stats["thinning"][1]
    fresh = render(sc, **kw)
    assert setup_cache.stats["thinning"][1] == misses + 1
    assert fresh.metadata["connection_probability"] == p
    assert np.array_equal(first.H, fresh.H)
    # the default accumulation (float32 atomics, two threads): the same p from a new pilot
    setup_cache.clear()
    assert render(sc, samples=2000, seed=5).metadata["connection_probability"] == p


@pytest.mark.parametrize("bad", [0, 0.0, -0.5, 1.5, True, "half", float("nan")])
def test_connection_probability_is_checked_before_any_work(bad):
    with pytest.raises(TransportError, match="connection_probability"):
        render(load_scene("Line"), samples=100, estimator="connect", connection_probability=bad)


def test_connection_probability_with_vicinity_is_refused():
    with pytest.raises(TransportError, match="connection_probability.*vicinity"):
        render(load_scene("Line"), samples=100, estimator="vicinity",
               connection_probability=0.5)

"""The connect estimator's compacted connections (:class:`refnlos.transport.tracer.
ConnectionRecords`): the path loop records its connecting vertices and a second launch connects
them. The deposits are those of the connections made inside the path loop (``compact=False``),
only summed in another order: with float64 accumulation (``reproducible=True``) the two H are
bit for bit equal; in float32, within float32 reordering error."""
import dataclasses

import numpy as np
import pytest

from refnlos.scene.model import (BK7_SELLMEIER_B, BK7_SELLMEIER_C, CaptureSettings, Circle,
                                 Dielectric, Diffuse, Polygon, RoughDielectric, RoughMirror, Scene,
                                 Segment, SpadArray)
from refnlos.transport import render, tracer
from refnlos.transport.render import _Run
from refnlos.transport.scene_data import TransportError

from _bunny import bunny_polygon_points

PTS = bunny_polygon_points()


def _bunny(b_min=3, b_max=8):
    return Scene(name="bunny", objects=(Polygon(tuple(map(tuple, PTS)), Diffuse(0.6)),),
                 spads=SpadArray(count=24),
                 capture=CaptureSettings(bounce_min=b_min, bounce_max=b_max))


def _pair(sc, samples, **kw):
    a = render(sc, samples=samples, seed=7, estimator="connect", **kw)
    b = render(sc, samples=samples, seed=7, estimator="connect", compact=False, **kw)
    assert b.H.sum() > 0
    return a.H, b.H


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_compacted_connections_are_the_in_loop_ones():
    sc = _bunny()
    a, b = _pair(sc, 40_000, reproducible=True)
    assert np.array_equal(a, b)
    # float32 accumulation: each bin sums at most ~10^4 deposits in a different order; the
    # difference is bounded by (terms · ε32) of the bin's magnitude, far below 1e-4
    a, b = _pair(sc, 40_000)
    assert np.max(np.abs(a - b)) <= 1e-4 * b.max()
    for mode in ("confocal", "exhaustive"):
        a, b = _pair(dataclasses.replace(sc, spads=SpadArray(count=6)), 4_000, mode=mode,
                     reproducible=True)
        assert np.array_equal(a, b), mode


def test_compacted_connections_with_rough_and_dispersive_materials():
    """Rough materials (microfacet tables in the vertex) and a dispersive dielectric (the
    path's wavelength recorded with the vertex)."""
    bk7 = Dielectric(sellmeier_b=BK7_SELLMEIER_B, sellmeier_c=BK7_SELLMEIER_C)
    sc = Scene(name="mixed", objects=(
        Segment((0.5355, 0.2349), (0.3645, -0.2349), RoughMirror(roughness=0.4, reflectance=0.8)),
        Segment((0.0, 0.3), (0.0, -0.3)),
        Circle((0.3, 0.45), 0.08, RoughDielectric(roughness=0.3, ior=1.5)),
        Circle((0.3, -0.45), 0.08, bk7)),
        spads=SpadArray(count=16), capture=CaptureSettings(bounce_min=3, bounce_max=7))
    run = _Run(sc, 1, 0, "connect", None, None, None, None)
    assert run.features["has_rough_mirror"] and run.features["has_rough_dielectric"]
    assert run.features["has_dispersion"]
    a, b = _pair(sc, 30_000, reproducible=True)
    assert np.array_equal(a, b)


@pytest.mark.skipif(PTS is None, reason="Bunny CSV not available")
def test_a_full_buffer_traces_the_batch_again_in_the_loop(monkeypatch):
    """More connecting vertices than the buffer holds: the batch is traced again with the
    connections in the path loop (nothing lost), and the kernel stays so."""
    sc = _bunny()
    ref = render(sc, samples=20_000, seed=3, estimator="connect", compact=False,
                 reproducible=True, batch_size=10_000)
    monkeypatch.setattr(tracer, "RECORD_BUDGET_BYTES", 40 * 500)   # 500 records
    run = _Run(sc, 20_000, 3, "connect", None, None, 10_000, None, reproducible=True)
    H = sum(h for _, _, h, _ in run.batches())
    assert run.kernel.compact is False and run.kernel.last_records > 500
    assert np.array_equal((H / 20_000).astype(np.float32)[0], ref.H)


def test_memory_check_counts_the_buffer():
    sc = Scene(name="two", objects=(Segment((0.0, 0.2), (0.0, -0.2)),),
               spads=SpadArray(count=4), capture=CaptureSettings(bounce_min=3, bounce_max=9))
    with pytest.raises(TransportError, match="connection vertex buffer"):
        render(sc, samples=1_000, estimator="connect", available_memory=1)
    # 1,000 paths x (9 - 2) vertices x 40 bytes
    assert tracer.record_buffer_bytes(1_000, 9) == 1_000 * 7 * 40
    assert tracer.record_buffer_bytes(10 ** 9, 9) <= tracer.RECORD_BUDGET_BYTES

"""Resuming at a batch index (first_batch) and the memory check before allocating."""
import numpy as np
import pytest

from refnlos.checkpointing import merge_captures
from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray
from refnlos.transport import render, render_progressive
from refnlos.transport.render import check_render_memory
from refnlos.runtime.resources import available_memory_bytes, check_memory, InsufficientMemoryError
from refnlos.transport.scene_data import TransportError

SC = Scene(name="line", objects=(Segment((0.0, 0.2), (0.0, -0.2)),), spads=SpadArray(count=8),
           capture=CaptureSettings(bounce_min=3, bounce_max=5, n_bins=3333))


def test_split_render_merges_to_the_full_render():
    full = render(SC, samples=40_000, batch_size=10_000, seed=21)
    a = render(SC, samples=20_000, batch_size=10_000, seed=21)
    b = render(SC, samples=20_000, batch_size=10_000, seed=21, first_batch=2)
    assert (a.metadata["first_batch"], a.metadata["batches_done"]) == (0, 2)
    assert (b.metadata["first_batch"], b.metadata["batches_done"]) == (2, 2)
    assert full.metadata["batches_done"] == 4
    m = merge_captures(a, b)
    assert m.samples == full.samples and m.metadata["batches_done"] == 4
    # Same batches, same seeds: equal up to float32 rounding (two roundings in the merge) and
    # the order of atomic float32 additions inside a batch.
    np.testing.assert_allclose(m.H, full.H, rtol=2e-5, atol=1e-7 * full.H.max())
    # A different first batch traces different paths.
    c = render(SC, samples=20_000, batch_size=10_000, seed=21, first_batch=1)
    assert not np.allclose(c.H, b.H, rtol=1e-3)


def test_progressive_first_batch_metadata():
    caps = list(render_progressive(SC, samples=30_000, batch_size=10_000, seed=3, first_batch=5))
    assert [c.metadata["batches_done"] for c in caps] == [1, 2, 3]
    assert all(c.metadata["first_batch"] == 5 for c in caps)
    with pytest.raises(TransportError, match="first_batch"):
        render(SC, samples=10, first_batch=-1)


def test_available_memory_is_known_here():
    avail = available_memory_bytes()
    assert avail is not None and avail > 1 << 28


def test_memory_check_names_sizes_and_fix():
    # 128 lasers x 128 SPADs x 3333 bins (218 MB of float32) fits in 24 GiB ...
    need = check_render_memory("exhaustive", 128, 128, 3333, 1 << 17, available=24 << 30)
    n = 128 * 128 * 3333
    # + the block H is transposed in when it is written (64 MiB at most)
    assert need == 20 * n + 256 * (1 << 17) + min(4 * n, 64 << 20)
    # ... and on this machine.
    check_render_memory("exhaustive", 128, 128, 3333, 1 << 17)
    # 1 GiB available: refused, with the sizes and the fix in the message.
    with pytest.raises(TransportError) as ei:
        check_render_memory("exhaustive", 128, 128, 3333, 1 << 17, available=1 << 30)
    msg = str(ei.value)
    for word in ("128 x 128 x 3333", "float64", "n_bins", "batch_size", "1.0 GiB"):
        assert word in msg, (word, msg)
    # Through render(): refused before any tracing.
    with pytest.raises(TransportError, match="n_bins"):
        render(SC, samples=10, available_memory=10_000)
    with pytest.raises(InsufficientMemoryError, match="x 2.0 KiB"):
        check_memory([("x", 2048)], available=1000)


def test_reproducible_is_bitwise_identical_across_runs_and_threads():
    kw = dict(samples=100_000, seed=9, batch_size=50_000, reproducible=True)
    a = render(SC, threads=2, **kw)
    b = render(SC, threads=2, **kw)
    c = render(SC, threads=1, **kw)
    assert a.metadata["reproducible"] is True
    assert np.array_equal(a.H, b.H) and np.array_equal(a.H, c.H)
    # Same paths as the float32-atomic default (only the summation differs).
    d = render(SC, threads=2, **{**kw, "reproducible": False})
    np.testing.assert_allclose(d.H, a.H, rtol=1e-5, atol=1e-6 * a.H.max())


@pytest.mark.parametrize("estimator", ["vicinity", "connect", "connect+profiles"])
def test_paths_do_not_depend_on_the_lanes(estimator):
    """Each path has its own random stream (tracer.path_rng; a lane is reseeded when it starts
    its next path; the temporal delays' streams too), so the lane count is a speed setting
    only: one path per lane, ~7 and 30 paths per lane trace the same paths (the same vertex
    count) and, with float64 sums, give the same H bit for bit."""
    import refnlos
    from refnlos.transport.temporal import ExponentialDelay, GaussianProfile

    sc = refnlos.load_scene("Bunny")
    kw = dict(samples=30_000, estimator=estimator.split("+")[0], seed=11, reproducible=True)
    if estimator.endswith("+profiles"):
        kw.update(emitter_profile=GaussianProfile(0.05), sensor_profile=ExponentialDelay(0.02))
    caps = [render(sc, lanes=n, **kw) for n in (30_000, 4096, 1000)]
    assert [c.metadata["lanes"] for c in caps] == [30_000, 4096, 1000]
    assert len({c.metadata["vertices"] for c in caps}) == 1
    assert caps[0].metadata["vertices"] > 60_000          # paths were traced
    for c in caps[1:]:
        assert np.array_equal(c.H, caps[0].H)

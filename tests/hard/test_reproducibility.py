"""Reproducibility: the same seed, backend and thread count give the same H — bit for bit with
one worker thread; with several threads the float32 atomic adds into H happen in a
thread-dependent order, so H may differ in the last bits (bound below). Batch size changes the
random streams, not the expectation: H agrees within Monte Carlo error."""
import numpy as np
import pytest

from refnlos.scene.model import Box, CaptureSettings, Scene, Segment, SpadArray
from refnlos.transport import render

from validation.cases_hard import batches, steady_stats

SCENE = Scene(name="repro", objects=(Segment((0.0, 0.2), (0.0, -0.2)), Box(0.3, 0.5, -0.5, -0.3)),
              spads=SpadArray(count=16),
              capture=CaptureSettings(bounce_min=3, bounce_max=5, n_bins=1000, t_start_m=4.0))

#: Documented bound for multi-threaded renders: per bin, relative to the bin (float32 sums of
#: the deposits of one launch in another order: a few ulps of the bin value)...
REL_BIN = 1e-5
#: ... plus this fraction of max|H| for bins that hold only a few deposits.
ABS_FRAC = 1e-6


def test_single_thread_bitwise():
    a = render(SCENE, samples=200_000, seed=3, threads=1, batch_size=100_000).H
    b = render(SCENE, samples=200_000, seed=3, threads=1, batch_size=100_000).H
    assert np.array_equal(a, b)
    c = render(SCENE, samples=200_000, seed=4, threads=1, batch_size=100_000).H
    assert not np.array_equal(a, c)                       # the seed matters


@pytest.mark.parametrize("threads", [2])
def test_multi_thread_within_rounding(threads):
    a = render(SCENE, samples=300_000, seed=3, threads=threads, batch_size=100_000).H
    b = render(SCENE, samples=300_000, seed=3, threads=threads, batch_size=100_000).H
    diff = np.abs(a.astype(np.float64) - b)
    bound = REL_BIN * np.abs(a) + ABS_FRAC * np.abs(a).max()
    assert np.all(diff <= bound), float((diff / np.maximum(bound, 1e-30)).max())
    # the same paths: identical support and totals to float32 rounding
    assert np.array_equal(a != 0, b != 0)
    assert abs(a.sum() - b.sum()) <= 1e-6 * a.sum()


def test_batch_size_changes_nothing_but_noise():
    e1, _ = batches(SCENE, 400_000, 16, seed=5)            # batch 25 000
    e2, _ = batches(SCENE, 400_000, 4, seed=5)             # batch 100 000
    m1, s1 = steady_stats(e1)
    m2, s2 = steady_stats(e2)
    z = np.abs(m1 - m2) / np.hypot(s1, s2)
    # 4 batches: a Student t with 3 dof has heavy tails; 6 covers it at the 16-SPAD maximum
    assert z.max() < 6.0, z
    assert abs(m1.sum() / m2.sum() - 1) < 4 * np.hypot(s1.sum(), s2.sum()) / m2.sum()

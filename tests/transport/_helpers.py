"""Shared helpers of the transport tests: per-batch estimates for Monte Carlo error bars."""
import numpy as np

from refnlos.transport import render_progressive


def batch_estimates(scene, samples, n_batches, **kw):
    """Independent per-batch estimates of H (shape (n_batches, *H.shape)) from one progressive
    render: batch b = (n_b mean_b − n_{b−1} mean_{b−1}) / size_b."""
    bs = samples // n_batches
    out, prev, prev_n = [], 0.0, 0
    for cap in render_progressive(scene, samples=bs * n_batches, batch_size=bs, **kw):
        tot = cap.H.astype(np.float64) * cap.samples
        out.append((tot - prev) / (cap.samples - prev_n))
        prev, prev_n = tot, cap.samples
    return np.stack(out), cap


def mean_and_stderr(est):
    n = est.shape[0]
    return est.mean(0), est.std(0, ddof=1) / np.sqrt(n)

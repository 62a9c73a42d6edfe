"""Shared helpers of the transport tests: per-batch estimates for Monte Carlo error bars."""
import numpy as np

from validation.cases_hard import batches


def batch_estimates(scene, samples, n_batches, **kw):
    """Independent per-batch estimates of H (shape (n_batches, *H.shape)) from one progressive
    render, and the final capture (:func:`validation.cases_hard.batches`)."""
    return batches(scene, samples, n_batches, **kw)


def mean_and_stderr(est):
    n = est.shape[0]
    return est.mean(0), est.std(0, ddof=1) / np.sqrt(n)

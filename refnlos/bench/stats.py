"""Statistics of regression benchmarks: the tests and intervals behind every verdict.

Timings are compared on the log scale (a slowdown is a ratio). The pieces:

- :func:`mann_whitney`: the two-sided Mann–Whitney U test of two samples of round times (exact
  for small samples without ties, SciPy's normal approximation otherwise). It assumes the
  rounds are independent; rounds of one process (one *pass*) share that process's offset.
- :func:`pass_welch`: Welch's t test on the per-pass medians of log time, the test that sees
  between-process noise; used when each side has at least :data:`MIN_PASSES_FOR_WELCH` passes.
- :func:`bootstrap_ratio`: the ratio of a statistic (median or mean) of two samples with its
  percentile-bootstrap interval. A sample of 3 or more passes is resampled by whole passes
  (the cluster bootstrap), so the interval includes the between-process spread; with one or
  two passes the rounds are resampled within each pass.
- :func:`stratified_mann_whitney`, :func:`paired_ratio`: the test and the ratio of an
  *interleaved session* (pass k of both sides ran back to back): van Elteren's stratified U
  test with the pairs as strata, and the median over the pairs of each pair's ratio with its
  bootstrap interval over the pairs; the machine's drift from pair to pair cancels in both.
- :func:`holm`: Holm–Bonferroni adjusted p-values (family-wise error over the benchmarks).
- :func:`robust_sd`, :func:`passes_needed`, :func:`min_attainable_p`: the spread of a
  benchmark (1.4826 × MAD of log time), how many passes a comparison needs to detect a
  relative change with a given power, and the smallest p-value the exact U test can give.

Every random draw uses a generator seeded from the caller's seed (the reports are
reproducible). SciPy is imported inside the functions that use it.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np

#: Bootstrap resamples of :func:`bootstrap_ratio`.
N_BOOT = 2000
#: Two-sided level of every test and interval.
ALPHA = 0.05
#: The pass-level Welch test is used when both sides have at least this many passes.
MIN_PASSES_FOR_WELCH = 3
#: MAD → standard deviation of a normal sample.
MAD_SD = 1.4826


def _positive(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=float).ravel()
    if a.size == 0:
        raise ValueError(f"{what}: no values")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{what}: every timing must be a finite positive number of seconds")
    return a


def mann_whitney(a: Sequence[float], b: Sequence[float]) -> dict:
    """Two-sided Mann–Whitney U test of samples ``a`` and ``b``.

    Returns
    -------
    dict
        ``u`` (the U statistic of ``b`` against ``a``: large when ``b`` is larger), ``p`` (the
        two-sided p-value; 1.0 when both samples are one repeated value) and ``method``
        (``"exact"`` or ``"asymptotic"``).
    """
    from scipy.stats import mannwhitneyu

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    if a.size == 0 or b.size == 0:
        return {"u": math.nan, "p": math.nan, "method": "none"}
    if np.all(np.concatenate([a, b]) == a[0]):
        return {"u": 0.5 * a.size * b.size, "p": 1.0, "method": "exact"}
    ties = np.unique(np.concatenate([a, b])).size < a.size + b.size
    method = "exact" if (not ties and a.size <= 20 and b.size <= 20) else "asymptotic"
    r = mannwhitneyu(b, a, alternative="two-sided", method=method)
    return {"u": float(r.statistic), "p": float(r.pvalue), "method": method}


def stratified_mann_whitney(a_passes, b_passes) -> dict:
    """Van Elteren's stratified Mann–Whitney test: pass k of ``a`` against pass k of ``b``
    (the two passes of pair k of an interleaved session ran back to back), the U statistics
    of the strata summed with weights 1 / (n_k + 1) and referred to the normal distribution
    (tie-corrected variance). The machine's drift from pair to pair drops out; the rounds of
    each pass still count.

    Returns
    -------
    dict
        ``p`` (two-sided; 1.0 when every value is the same), ``z``, ``strata``.
    """
    t = e = v = 0.0
    k = 0
    for pa, pb in zip(a_passes, b_passes):
        pa, pb = np.asarray(pa, float), np.asarray(pb, float)
        m, n = pa.size, pb.size
        if m == 0 or n == 0:
            continue
        both = np.concatenate([pa, pb])
        N = m + n
        # U of b against a: pairs with b above a, ties counting one half
        u = float(np.sum(pb[:, None] > pa[None, :]) + 0.5 * np.sum(pb[:, None] == pa[None, :]))
        _, counts = np.unique(both, return_counts=True)
        ties = float(np.sum(counts ** 3 - counts)) / (N * (N - 1)) if N > 1 else 0.0
        w = 1.0 / (N + 1)
        t += w * u
        e += w * m * n / 2.0
        v += w * w * m * n / 12.0 * ((N + 1) - ties)
        k += 1
    if k == 0:
        return {"p": math.nan, "z": math.nan, "strata": 0}
    if v <= 0:
        return {"p": 1.0, "z": 0.0, "strata": k}
    z = (t - e) / math.sqrt(v)
    return {"p": float(math.erfc(abs(z) / math.sqrt(2.0))), "z": float(z), "strata": k}


def paired_ratio(a_passes, b_passes, *, stat: str = "median", n_boot: int = N_BOOT,
                 alpha: float = ALPHA, seed: int = 0) -> Tuple[float, float, float]:
    """(ratio, lo, hi) of an interleaved session: the median over the pairs of each pair's
    ``stat(b_k) / stat(a_k)``, with the (1 − alpha) percentile-bootstrap interval of that
    median over the pairs. The drift of the machine from pair to pair cancels in each pair's
    ratio."""
    r = np.array([_statistic(np.asarray(pb, float), stat) / _statistic(np.asarray(pa, float),
                                                                      stat)
                  for pa, pb in zip(a_passes, b_passes)])
    if r.size == 0 or not np.all(np.isfinite(r)) or np.any(r <= 0):
        raise ValueError("paired ratio: every pass needs positive timings")
    lr = np.log(r)
    est = float(np.exp(np.median(lr)))
    if r.size == 1:
        return est, est, est
    rng = np.random.default_rng(seed)
    m = np.sort(np.median(lr[rng.integers(0, r.size, size=(n_boot, r.size))], axis=1))
    lo = float(np.exp(m[int(math.floor(alpha / 2 * (n_boot - 1)))]))
    hi = float(np.exp(m[int(math.ceil((1 - alpha / 2) * (n_boot - 1)))]))
    return est, lo, hi


def min_attainable_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p-value of the exact U test with ``n_a`` and ``n_b`` values
    (complete separation): 2 / C(n_a + n_b, n_a)."""
    if n_a < 1 or n_b < 1:
        return 1.0
    log_c = math.lgamma(n_a + n_b + 1) - math.lgamma(n_a + 1) - math.lgamma(n_b + 1)
    return min(1.0, math.exp(math.log(2.0) - log_c))


def split_passes(data: Sequence[float], rounds_per_pass: Optional[Sequence[int]]):
    """``data`` cut into its passes (a list of arrays); one pass when ``rounds_per_pass`` is
    None or does not add up to ``len(data)``."""
    x = np.asarray(data, float)
    if not rounds_per_pass or sum(int(n) for n in rounds_per_pass) != x.size:
        return [x]
    out, i = [], 0
    for n in rounds_per_pass:
        n = int(n)
        if n > 0:
            out.append(x[i:i + n])
        i += n
    return out


def pass_welch(a_passes, b_passes) -> dict:
    """Welch's t test on the per-pass medians of log time (two-sided).

    Returns
    -------
    dict
        ``p`` (NaN when a side has fewer than 2 passes), ``t``, ``dof`` and ``n_a``, ``n_b``
        (passes per side).
    """
    ma = np.array([np.median(np.log(p)) for p in a_passes if len(p)])
    mb = np.array([np.median(np.log(p)) for p in b_passes if len(p)])
    out = {"p": math.nan, "t": math.nan, "dof": math.nan, "n_a": int(ma.size),
           "n_b": int(mb.size)}
    if ma.size < 2 or mb.size < 2:
        return out
    va, vb = ma.var(ddof=1) / ma.size, mb.var(ddof=1) / mb.size
    diff = mb.mean() - ma.mean()
    if va + vb == 0:
        out.update(p=1.0 if diff == 0 else 0.0, t=0.0 if diff == 0 else math.copysign(
            math.inf, diff), dof=float(ma.size + mb.size - 2))
        return out
    from scipy.stats import t as student_t

    se = math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (ma.size - 1) + vb ** 2 / (mb.size - 1)) \
        if (va > 0 or vb > 0) else float(ma.size + mb.size - 2)
    t = diff / se
    out.update(p=float(2 * student_t.sf(abs(t), dof)), t=float(t), dof=float(dof))
    return out


def _statistic(x: np.ndarray, stat: str, axis=-1):
    if stat == "median":
        return np.median(x, axis=axis)
    if stat == "mean":
        return np.mean(x, axis=axis)
    raise ValueError(f"statistic: {stat!r} is not 'median' or 'mean'")


#: From this many passes on, the bootstrap resamples whole passes (a cluster bootstrap).
MIN_PASSES_FOR_CLUSTER = 3


def _resample_stat(passes, n_boot: int, rng, stat: str) -> np.ndarray:
    """``n_boot`` bootstrap replicates of ``stat`` of a sample made of ``passes``.

    One or two passes: the rounds are resampled (within each pass, keeping its size: two passes
    say too little about the between-pass spread to resample them). From
    :data:`MIN_PASSES_FOR_CLUSTER` passes on: whole passes are resampled with replacement (the
    cluster bootstrap), so the replicates carry the between-process spread; the rounds of a
    pass are kept as they are (resampling them too would count their spread twice)."""
    sizes = np.array([len(p) for p in passes])
    if len(passes) < MIN_PASSES_FOR_CLUSTER:
        parts = [p[rng.integers(0, len(p), size=(n_boot, len(p)))] for p in passes]
        return _statistic(np.concatenate(parts, axis=1), stat)
    chosen = rng.integers(0, len(passes), size=(n_boot, len(passes)))
    if np.all(sizes == sizes[0]):
        grid = np.stack(passes)                                   # (P, R)
        return _statistic(grid[chosen].reshape(n_boot, -1), stat)
    return np.array([_statistic(np.concatenate([passes[j] for j in row]), stat)
                     for row in chosen])


def _resample(passes, n_boot: int, rng) -> np.ndarray:
    """(n_boot, n) resampled rounds, each pass resampled within itself (the plain bootstrap
    for one pass)."""
    return np.concatenate([p[rng.integers(0, len(p), size=(n_boot, len(p)))] for p in passes],
                          axis=1)


def bootstrap_ratio(a, b, *, stat: str = "median", n_boot: int = N_BOOT,
                    alpha: float = ALPHA, seed: int = 0, a_passes=None,
                    b_passes=None) -> Tuple[float, float, float]:
    """(ratio, lo, hi): ``stat(b) / stat(a)`` and its (1 − alpha) percentile-bootstrap
    interval, ``a`` and ``b`` resampled independently.

    ``a_passes`` / ``b_passes``: rounds per pass of each sample (:func:`split_passes`); with
    3 or more passes whole passes are resampled (:func:`_resample_stat`). For two sides of
    an interleaved session use :func:`paired_ratio`.
    """
    a = _positive(a, "base timings")
    b = _positive(b, "new timings")
    ratio = float(_statistic(b, stat) / _statistic(a, stat))
    rng = np.random.default_rng(seed)
    pa = split_passes(a, a_passes)
    pb = split_passes(b, b_passes)
    if a.size == 1 and b.size == 1:
        return ratio, ratio, ratio
    ra = _resample_stat(pa, n_boot, rng, stat)
    rb = _resample_stat(pb, n_boot, rng, stat)
    r = np.sort(rb / ra)
    lo = float(r[int(math.floor(alpha / 2 * (n_boot - 1)))])
    hi = float(r[int(math.ceil((1 - alpha / 2) * (n_boot - 1)))])
    return ratio, lo, hi


def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm–Bonferroni adjusted p-values (NaN kept as NaN)."""
    p = np.asarray(pvalues, float)
    out = np.full(p.shape, np.nan)
    ok = ~np.isnan(p)
    q = p[ok]
    if q.size == 0:
        return out
    order = np.argsort(q, kind="stable")
    adj = np.empty(q.size)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, (q.size - rank) * q[i])
        adj[i] = min(1.0, running)
    out[ok] = adj
    return out


def robust_sd(x: Sequence[float]) -> float:
    """1.4826 × the median absolute deviation of log(x): the relative spread of a timing that a
    few outliers do not inflate (0 for fewer than 2 values)."""
    v = np.log(_positive(x, "timings"))
    if v.size < 2:
        return 0.0
    return float(MAD_SD * np.median(np.abs(v - np.median(v))))


def spread_components(passes) -> Tuple[float, float]:
    """(within, between): the robust within-pass spread of log time (pooled over passes: the
    median absolute difference of two rounds of one pass / 0.954, a normal σ, which stays
    unbiased for passes of 2 or 3 rounds) and the between-pass spread of the pass medians
    beyond what the within spread explains (0 for one pass)."""
    diffs = []
    for p in passes:
        lp = np.log(np.asarray(p, float))
        if lp.size >= 2:
            i, j = np.triu_indices(lp.size, 1)
            diffs.append(np.abs(lp[i] - lp[j]))
    s_w = float(np.median(np.concatenate(diffs)) / 0.9539) if diffs else 0.0
    if len(passes) < 2:
        return s_w, 0.0
    meds = np.array([np.median(np.log(p)) for p in passes])
    n = np.mean([len(p) for p in passes])
    var_b = float(np.var(meds, ddof=1)) - (math.pi / 2) * s_w ** 2 / max(n, 1.0)
    return s_w, math.sqrt(max(var_b, 0.0))


def passes_needed(s_within: float, s_between: float, rounds_per_pass: int, change: float, *,
                  alpha: float = ALPHA, power: float = 0.9, family: int = 1) -> int:
    """Passes per side for a two-sided test at level ``alpha / family`` (Bonferroni over the
    benchmarks) to detect a relative change ``change`` (0.1 = 10 %) with probability
    ``power``, for a median of log time with within-pass spread ``s_within`` over
    ``rounds_per_pass`` rounds and a between-pass spread ``s_between``:
    P = 2 (z_α + z_β)² (s_b² + (π/2) s_w² / R) / ln(1 + change)²."""
    from statistics import NormalDist

    if change <= 0:
        raise ValueError("change: must be > 0 (a relative change such as 0.1 for 10 %)")
    z = NormalDist().inv_cdf(1 - alpha / (2 * max(family, 1))) + NormalDist().inv_cdf(power)
    var_pass = s_between ** 2 + (math.pi / 2) * s_within ** 2 / max(rounds_per_pass, 1)
    return max(1, int(math.ceil(2 * z * z * var_pass / math.log1p(change) ** 2)))

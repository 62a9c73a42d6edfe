"""Connection thinning: the share of connecting vertices that ``auto`` connects.

Under ``connect`` (and the Monte Carlo part of ``deterministic``) H has two parts (REFERENCE
§4): the *vicinity part*, wall vertices whose predecessor was a delta vertex (mirror, glass),
deposited by the vicinity rule inside the path loop, and the *connection part*, every
non-delta hidden vertex connected to every SPAD in a second launch. On a scene seen through
glass the vicinity part carries most of the variance, and the connections (~5.5 ns per vertex
and SPAD on 2 AVX2 cores, against ~45 ns per traced vertex) cost as much as the paths. Then
connecting only a random share p of the vertices, each weighted 1 / p, gives the same
expectation (unbiased: E[B / p] = 1 for a coin B of probability p) for less work.

With per-path (per laser spot) variances of the steady per-SPAD sums, summed over the SPADs
(the quantity behind ``steady_rms``, benchmarks/bench_auto.py):

- V: the variance of the render without thinning;
- M = Var(X_C) + E[X_C]²: the second moment of a path's connection part (thinning adds
  (1 / p − 1) M: an upper bound when a path has several connecting vertices, each with its
  own coin);
- c0, c1: the cost per path of the path loop (vertices traced) and of the connections
  (connecting vertices × SPADs × :data:`PAIR_COST`, in units of one traced vertex),

the variance × cost of a render, (V − M + M / p)(c0 + p c1), is smallest at
p* = sqrt(M c0 / ((V − M) c1)), and p = 1 when V ≤ M (the connections carry the variance:
every scene without a delta material, where the vicinity part is empty).

:func:`pilot_probability` estimates V, M, c0 and c1 from :data:`PILOT_BATCHES` launches of
:data:`PILOT_PATHS` paths with fixed seeds (not the render's: p depends only on the scene and
the capture, so a seed gives the same H in every process), and rounds p* to a power of
2^(1/4) in [:data:`P_MIN`, 1]. The pilot's paths are not part of H. The result is cached per
prepared scene and kernel (memory and disk, :mod:`refnlos.runtime.disk_cache`).
"""
from __future__ import annotations

import math

import numpy as np

#: Time of one (connecting vertex, SPAD) connection / time of one traced vertex of the path
#: loop: measured with Dr.Jit's kernel history on 2 AVX2 cores, the glass scene of
#: benchmarks/_common.lens_scene (64 SPADs) 5.5 ns / 45 ns and the Bunny (128 SPADs)
#: 5.6 ns / 42 ns.
PAIR_COST = 0.125
#: Paths (summed over the laser spots) of one pilot launch, and the launches.
PILOT_PATHS = 16_384
PILOT_BATCHES = 8
#: Seed of the pilot's batches (fixed: the pilot does not depend on the render's seed).
PILOT_SEED = 0x7069_6C6F_7430
#: Smallest probability (each kept connection then weighs 64).
P_MIN = 1.0 / 64
#: p is rounded to a power of 2^(1 / P_STEPS) (a pilot that differs in the last float bits
#: gives the same p).
P_STEPS = 4


def optimal_probability(V: float, M: float, c0: float, c1: float) -> float:
    """The connection probability of least variance × cost, rounded (see the module text).

    Parameters
    ----------
    V : float
        Per-path variance of the steady per-SPAD sums (summed over SPADs), all connecting.
    M : float
        Per-path second moment of the connection part (summed over SPADs).
    c0, c1 : float
        Cost per path of the path loop and of the connections (same unit).

    Returns
    -------
    float in [P_MIN, 1]
    """
    if not (V > M and M > 0 and c0 > 0 and c1 > 0) or not all(
            math.isfinite(v) for v in (V, M, c0, c1)):
        return 1.0
    p = math.sqrt(M * c0 / ((V - M) * c1))
    if p >= 1.0:
        return 1.0
    k = round(P_STEPS * math.log2(max(p, P_MIN)))
    return float(min(1.0, max(P_MIN, 2.0 ** (k / P_STEPS))))


def pilot_statistics(kernel, n_spads: int, batch_seed) -> dict:
    """V, M, c0, c1 (see the module text) of ``kernel`` (a connect-estimator
    :class:`~refnlos.transport.tracer.Kernel` that records its connecting vertices), from
    :data:`PILOT_BATCHES` launches; ``batch_seed(seed, b)`` gives the launches' seeds."""
    per_spot = max(1, PILOT_PATHS // max(kernel.n_spots, 1))
    saved = kernel.connect_p
    kernel.connect_p, kernel.split = None, True
    tot, con, verts, pairs = [], [], 0, 0
    try:
        for b in range(PILOT_BATCHES):
            s, q = batch_seed(PILOT_SEED, b)
            H, nv = kernel.run(per_spot, s, q)
            H_path = kernel.last_H_path
            if H_path is None:      # the connections ran inside the path loop: no split
                return {}
            S = H.sum(-1, dtype=np.float64) / per_spot
            S_path = H_path.reshape(H.shape).sum(-1, dtype=np.float64) / per_spot
            tot.append(S)
            con.append(S - S_path)
            verts += int(nv)
            pairs += int(kernel.last_records or 0) * int(n_spads)
    finally:
        kernel.connect_p, kernel.split, kernel.last_H_path = saved, False, None
    tot, con = np.stack(tot), np.stack(con)
    n = per_spot * PILOT_BATCHES               # paths per spot of the whole pilot
    V = float(per_spot * tot.var(0, ddof=1).sum())
    M = float(per_spot * con.var(0, ddof=1).sum() + (con.mean(0) ** 2).sum())
    c0 = verts / n
    c1 = PAIR_COST * pairs / n
    return dict(V=V, M=M, c0=c0, c1=c1, paths_per_spot=n)


def pilot_probability(kernel, n_spads: int, batch_seed, key_parts=()) -> tuple:
    """(p, pilot statistics) for ``kernel``, cached on ``key_parts`` (the prepared scene data
    key, the kernel's constructor arguments, the backend) in memory and on disk."""
    from . import setup_cache

    def build():
        st = pilot_statistics(kernel, n_spads, batch_seed)
        p = optimal_probability(st["V"], st["M"], st["c0"], st["c1"]) if st else 1.0
        return p, st

    constants = (PAIR_COST, PILOT_PATHS, PILOT_BATCHES, PILOT_SEED, P_MIN, P_STEPS)
    return setup_cache.cached_thinning(constants + tuple(key_parts), build)

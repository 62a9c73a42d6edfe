"""Throughput of the light tracer: path vertices/s and paths/s per scene, estimator, capture mode
and thread count (Capture.metadata["vertices"], ["elapsed_s"]; medians over 5 renders after one
warm-up render of the same size that compiles the kernel; min–max of the runs recorded).

Implausible measurements are re-run, not reported: a bimodal set of runs (a jump of more than
BIMODAL_GAP× between sorted runs: another process took the cores for some of them) is repeated
up to MAX_ATTEMPTS times; a 2-thread / 1-thread speed-up above the usable core count (physically
impossible) re-measures both thread counts interleaved in the 2-thread test. Every attempt's
runs are recorded, and what is still implausible after the attempts is flagged in the record.

``elapsed_s`` is the engine's own clock (batches: kernel launch, H download and accumulation);
``wall_s`` is the whole ``render()`` call (scene preparation and kernel set-up included).
Exhaustive captures use 128 SPADs × 128 laser spots × 3333 bins (218 MB of float32 H).
"""
import pytest

import refnlos
import time

from _common import (REPEATS, SCENES, SMOKE, is_bimodal, median, run_bench, scene, shrink, size,
                     spread, usable_cpus, with_spads)

MAX_ATTEMPTS = 3
#: (key, estimator, mode) -> the 1-thread test's record, for the 2-thread speed-up check
_ONE_THREAD: dict = {}

#: paths per render (summed over laser spots) with 2 threads, ≈ 0.3 s of kernel time each.
PATHS = {
    "connect": dict(line=150_000, three=150_000, infinity=300_000, bunny=5_000, lens=30_000,
                    rough=100_000),
    "vicinity": dict(line=2_000_000, three=2_000_000, infinity=2_000_000, bunny=1_500_000,
                     lens=100_000, rough=1_000_000),
}
MODES = ("single", "confocal", "exhaustive")
ROUNDS = size(max(REPEATS, 5), 1)
EXHAUSTIVE_SPADS = size(128, 6)
THREADS = (1, 2)
SCENE_KEYS = SCENES if not SMOKE else ("line", "lens")


def _scene(key, mode):
    sc = scene(key)
    if mode == "exhaustive":
        sc = with_spads(sc, EXHAUSTIVE_SPADS)
    return shrink(sc, sc.spads.count if mode == "exhaustive" else None)


@pytest.mark.parametrize("threads", THREADS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("estimator", ("connect", "vicinity"))
@pytest.mark.parametrize("key", SCENE_KEYS)
def test_throughput(benchmark, record, key, estimator, mode, threads):
    sc = _scene(key, mode)
    n_spots = (sc.spads.count if mode in ("confocal", "exhaustive") else 1)
    total = size(PATHS[estimator][key], 2_000)
    per_spot = max(1, total // n_spots)
    benchmark.group = f"throughput {mode}"
    caps, walls = run_bench(benchmark, lambda: refnlos.render(sc, samples=per_spot, estimator=estimator,
                                                       mode=mode, threads=threads, seed=7),
                             rounds=ROUNDS)
    paths = per_spot * n_spots

    def render():
        return refnlos.render(sc, samples=per_spot, estimator=estimator, mode=mode,
                              threads=threads, seed=7)

    def rates(cs):
        return ([c.metadata["vertices"] / c.metadata["elapsed_s"] for c in cs],
                [paths / c.metadata["elapsed_s"] for c in cs])

    def again(th):
        cs, ws = [], []
        for _ in range(ROUNDS):
            t0 = time.perf_counter()
            cs.append(refnlos.render(sc, samples=per_spot, estimator=estimator, mode=mode,
                                     threads=th, seed=7))
            ws.append(time.perf_counter() - t0)
        return cs, ws

    vps, pps = rates(caps)
    attempts = [pps]
    while not SMOKE and is_bimodal(pps) and len(attempts) < MAX_ATTEMPTS:
        caps, walls = again(threads)
        vps, pps = rates(caps)
        attempts.append(pps)
    flags = ["bimodal"] if is_bimodal(pps) else []
    if len(attempts) > 1:
        flags.append(f"re-run ×{len(attempts) - 1} (bimodal)")
    cores = usable_cpus()
    one = _ONE_THREAD.get((key, estimator, mode))
    speedup_attempts = []
    if threads == 2 and one is not None and not SMOKE:
        sp = median(pps) / one["paths_per_s"]
        speedup_attempts.append(sp)
        while sp > cores and len(speedup_attempts) < MAX_ATTEMPTS:
            c1, c2 = [], []          # interleaved 1-thread / 2-thread renders
            for _ in range(ROUNDS):
                c1 += again(1)[0][:1]
                c2 += again(2)[0][:1]
            p1, p2 = rates(c1)[1], rates(c2)[1]
            sp = median(p2) / median(p1)
            speedup_attempts.append(sp)
            caps, vps, pps = c2, rates(c2)[0], p2
        if len(speedup_attempts) > 1:
            flags.append(f"2 thr / 1 thr {speedup_attempts[0]:.3g}× > {cores} cores: re-measured "
                         f"interleaved ×{len(speedup_attempts) - 1}")
        if sp > cores:
            flags.append(f"IMPOSSIBLE speed-up {sp:.3g}× > {cores} cores")
    record.update(
        kind="throughput", scene=sc.name, key=key, estimator=estimator, mode=mode,
        threads=threads, n_spads=sc.spads.count, n_spots=n_spots, n_bins=sc.capture.n_bins,
        paths=paths, vertices=int(median([c.metadata["vertices"] for c in caps])),
        runs=len(caps), wall_s=median(walls), elapsed_s=median([c.metadata["elapsed_s"] for c in caps]),
        vertices_per_s=median(vps), paths_per_s=median(pps),
        vertices_per_s_runs=vps, paths_per_s_runs=pps, paths_per_s_spread=spread(pps),
        vertices_per_s_spread=spread(vps), attempts=attempts, flags=flags,
        speedup_attempts=speedup_attempts, usable_cpus=cores,
        backend=caps[-1].metadata["backend"])
    if threads == 1:
        _ONE_THREAD[(key, estimator, mode)] = dict(record)
    assert all(c.H.shape[-1] == sc.capture.n_bins for c in caps)
    assert record["vertices"] >= paths

"""Throughput of the light tracer: path vertices/s and paths/s per scene, estimator, capture mode
and thread count (Capture.metadata["vertices"], ["elapsed_s"]; medians over 5 renders after one
warm-up render that compiles the kernel).

``elapsed_s`` is the engine's own clock (batches: kernel launch, H download and accumulation);
``wall_s`` is the whole ``render()`` call (scene preparation and kernel set-up included).
Exhaustive captures use 128 SPADs × 128 laser spots × 3333 bins (218 MB of float32 H).
"""
import pytest

import refnlos
from _common import REPEATS, SCENES, SMOKE, median, run_bench, scene, shrink, size, with_spads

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
    vps = [c.metadata["vertices"] / c.metadata["elapsed_s"] for c in caps]
    pps = [paths / c.metadata["elapsed_s"] for c in caps]
    record.update(
        kind="throughput", scene=sc.name, key=key, estimator=estimator, mode=mode,
        threads=threads, n_spads=sc.spads.count, n_spots=n_spots, n_bins=sc.capture.n_bins,
        paths=paths, vertices=int(median([c.metadata["vertices"] for c in caps])),
        runs=len(caps), wall_s=median(walls), elapsed_s=median([c.metadata["elapsed_s"] for c in caps]),
        vertices_per_s=median(vps), paths_per_s=median(pps),
        vertices_per_s_runs=vps, backend=caps[-1].metadata["backend"])
    assert all(c.H.shape[-1] == sc.capture.n_bins for c in caps)
    assert record["vertices"] >= paths

"""What the acceleration structure buys on the Bunny (779 segments + the relay wall): path
vertices/s of the same vicinity render with the SAH-built threaded BVH, the median-split BVH
(the default) and brute force (every segment tested per ray),
interleaved in one process, threads = 2, medians over the runs; kernels compiled first.
"""
import time

import pytest

import refnlos
from _common import REPEATS, median, scene, shrink, size

AB_REPEATS = size(max(REPEATS, 5), 1)
#: paths per render: ≈ 0.3 s of kernel time for the BVH variants (brute force gets fewer).
PATHS = dict(sah=1_500_000, median=1_500_000, brute=60_000)
VARIANTS = dict(sah="sah", median="median", brute=False)


@pytest.mark.parametrize("estimator", ("vicinity",))
def test_bvh_build(record, estimator):
    sc = shrink(scene("bunny"))
    n = {k: size(v, 500) for k, v in PATHS.items()}
    for k, b in VARIANTS.items():
        refnlos.render(sc, samples=max(1, n[k] // 10), estimator=estimator, threads=2, bvh=b)
    vps = {k: [] for k in VARIANTS}
    wall = {k: [] for k in VARIANTS}
    for rep in range(AB_REPEATS):
        for k, b in VARIANTS.items():
            t0 = time.perf_counter()
            cap = refnlos.render(sc, samples=n[k], estimator=estimator, threads=2, seed=rep,
                                 bvh=b)
            wall[k].append(time.perf_counter() - t0)
            vps[k].append(cap.metadata["vertices"] / cap.metadata["elapsed_s"])
    med = {k: median(v) for k, v in vps.items()}
    record.update(kind="bvh", scene=sc.name, estimator=estimator, samples=n, runs=AB_REPEATS,
                  vertices_per_s=med, raw=vps, wall_s={k: median(v) for k, v in wall.items()},
                  sah_vs_median=med["sah"] / med["median"], sah_vs_brute=med["sah"] / med["brute"])
    assert all(v > 0 for v in med.values())

"""What the acceleration structures buy on the Bunny (779 segments + the relay wall): path
vertices/s of the same vicinity render with the direction cells (built for the path
loop's rays, :mod:`refnlos.transport.direction_cells`), the median-split threaded BVH alone,
the SAH-built BVH alone and brute force (every segment tested per ray), interleaved in one
process, threads = 2, medians over the runs; kernels compiled (and cells built) first.
Also the build times of the BVH and of the cells (median of 3).
"""
import time

import numpy as np
import pytest

import refnlos
from refnlos.transport import bvh as _bvh
from refnlos.transport import direction_cells as _dc
from refnlos.transport.scene_data import prepare
from _common import REPEATS, median, scene, shrink, size

AB_REPEATS = size(max(REPEATS, 5), 1)
#: paths per render: ≈ 0.1-0.5 s of kernel time for the cells and BVH variants (brute force
#: gets fewer).
PATHS = dict(cells=1_500_000, median=1_500_000, sah=1_500_000, brute=60_000)
VARIANTS = dict(cells=dict(bvh="median", cells=True), median=dict(bvh="median", cells=False),
                sah=dict(bvh="sah", cells=False), brute=dict(bvh=False))


def _build_times(sc):
    sd = prepare(sc, "single", bvh="median")
    hid = np.arange(sd.n_segments) != sd.wall_id
    p0, p1 = sd.p0[hid], sd.p0[hid] + sd.e[hid]
    order = sd.bvh.order
    wall = int(np.nonzero(order == sd.wall_id)[0][0])
    out = {}
    for k, fn in (("bvh_median", lambda: _bvh.build(p0, p1, method="median")),
                  ("bvh_sah", lambda: _bvh.build(p0, p1, method="sah")),
                  ("cells", lambda: _dc.build(sd.p0[order], sd.e[order], wall))):
        fn()
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        out[k] = median(ts)
    cells = _dc.build(sd.p0[order], sd.e[order], wall)
    return out, int(cells.n_entries), int(cells.entry.nbytes + cells.start.nbytes + cells.origin.nbytes)


@pytest.mark.parametrize("estimator", ("vicinity",))
def test_bvh_build(record, estimator):
    sc = shrink(scene("bunny"))
    n = {k: size(v, 500) for k, v in PATHS.items()}
    for k, kw in VARIANTS.items():
        # warm-up at the timed sample count (no recompile left for the timed runs)
        refnlos.render(sc, samples=n[k], estimator=estimator, threads=2, seed=10_000, **kw)
    vps = {k: [] for k in VARIANTS}
    wall = {k: [] for k in VARIANTS}
    for rep in range(AB_REPEATS):
        for k, kw in VARIANTS.items():
            t0 = time.perf_counter()
            cap = refnlos.render(sc, samples=n[k], estimator=estimator, threads=2, seed=rep, **kw)
            wall[k].append(time.perf_counter() - t0)
            vps[k].append(cap.metadata["vertices"] / cap.metadata["elapsed_s"])
    med = {k: median(v) for k, v in vps.items()}
    build_s, n_entries, cell_bytes = _build_times(sc)
    record.update(kind="bvh", scene=sc.name, estimator=estimator, samples=n, runs=AB_REPEATS,
                  vertices_per_s=med, raw=vps, wall_s={k: median(v) for k, v in wall.items()},
                  cells_vs_median=float(np.median(np.array(vps["cells"]) / np.array(vps["median"]))),
                  sah_vs_median=med["sah"] / med["median"], median_vs_brute=med["median"] / med["brute"],
                  cells_vs_brute=med["cells"] / med["brute"], build_s=build_s,
                  cell_entries=n_entries, cell_bytes=cell_bytes)
    assert all(v > 0 for v in med.values())

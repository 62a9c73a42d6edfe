"""Set-up time of a new scene (no cache) before and after issue #32's culled shadow-candidate
build, side by side in one process (a by-hand script, not run by the tests).

    REFNLOS_SETUP_CACHE_DIR=off PYTHONPATH=. python3 benchmarks/setup_before_after.py [N ...]

"before" swaps the former code back in: the brute-force candidate build
(tracer._shadow_candidates_bruteforce, one lane per segment x SPAD x segment triple) and the
direction cells' former list sorts (direction_cells._lists_reference); "after" is the code as
it is. Each
configuration is rendered 3 times (connect estimator, 1e4 paths, 64 SPADs), each time on a
scene moved by a new 0.1 mm step so no cache can hit, after a warm-up render at another size
(compiled kernels). Columns: median (min-max) seconds of the shadow candidates, of the
direction cells and of the rest of the render (set-up and tracing).
"""
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

os.environ["REFNLOS_SETUP_CACHE_DIR"] = "off"
warnings.simplefilter("ignore")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "transport"))

from refnlos.scene.model import CaptureSettings, Diffuse, Polygon, Scene, SpadArray  # noqa: E402
from refnlos.transport import direction_cells, render, setup_cache, tracer  # noqa: E402

from _bunny import bunny_polygon_points  # noqa: E402

_NEW = tracer._shadow_candidates
_NEW_LISTS = direction_cells._lists


def _old(T, g, n_seg, n_spads, limit=None):
    """The former build_occluder_intervals' candidates (brute force, retried at the size)."""
    cap = 4 * n_seg * n_spads + 1024
    n, pair, t = tracer._shadow_candidates_bruteforce(T, g, n_seg, n_spads, cap)
    if limit is not None and n > limit:
        return None                                   # (the caller then uses the BVH only)
    if n > cap:
        n, pair, t = tracer._shadow_candidates_bruteforce(T, g, n_seg, n_spads, n)
    return pair.numpy()[:n].astype(np.int64), t.numpy()[:2 * n].reshape(-1, 2)


clock = {"cand": 0.0, "cells": 0.0}


def _timed(key, f):
    def w(*a, **k):
        t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            clock[key] += time.perf_counter() - t0
    return w


_BUILD = direction_cells.build
direction_cells.build = _timed("cells", _BUILD)


def _scene(points):
    return Scene(name="s", objects=(Polygon(tuple(map(tuple, points)), Diffuse(0.6)),),
                 spads=SpadArray(count=64), capture=CaptureSettings(bounce_min=3, bounce_max=4))


def ring(n, step):
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([0.5 + 0.2 * np.cos(a), 0.2 * np.sin(a)], 1) + 1e-4 * step


def bunny(step):
    return bunny_polygon_points() + 1e-4 * step


def one(points, impl):
    tracer._shadow_candidates = _timed("cand", _old if impl == "before" else _NEW)
    direction_cells._lists = direction_cells._lists_reference if impl == "before" else _NEW_LISTS
    setup_cache.clear()
    direction_cells._cache.clear()
    clock["cand"] = clock["cells"] = 0.0
    t0 = time.perf_counter()
    render(_scene(points), samples=10_000, seed=1, estimator="connect")
    total = time.perf_counter() - t0
    return clock["cand"], clock["cells"], total - clock["cand"] - clock["cells"]


def fmt(v):
    v = np.asarray(v)
    return f"{np.median(v):7.3f} ({v.min():.3f}-{v.max():.3f})"


def main(sizes):
    step = 1
    for impl in ("before", "after"):
        one(ring(150, step), impl)                    # warm-up: kernels compiled
        step += 1
    print(f"{'scene':>12} {'impl':>6} {'shadow candidates':>24} {'direction cells':>24} "
          f"{'rest':>24} {'total':>24}")
    for name in ["bunny"] + [f"ring{n}" for n in sizes]:
        for impl in ("before", "after"):
            rows = []
            for _ in range(3):
                pts = bunny(step) if name == "bunny" else ring(int(name[4:]), step)
                step += 1
                rows.append(one(pts, impl))
            r = np.array(rows)
            print(f"{name:>12} {impl:>6} {fmt(r[:, 0]):>24} {fmt(r[:, 1]):>24} "
                  f"{fmt(r[:, 2]):>24} {fmt(r.sum(1)):>24}", flush=True)


def past_guards(sizes):
    """The culled candidate build alone (tracer._shadow_candidates, called directly), also
    where OCCLUDER_BUILD_MAX keeps renders on the BVH (N >= ~2048 with 64 SPADs)."""
    from refnlos.transport.render import _Run

    print("shadow candidates alone (after), median (min-max) of 3:")
    for n in sizes:
        ts = []
        for _ in range(3):
            run = _Run(_scene(ring(n, len(ts) + 7)), 1, 0, "connect", None, None, None, None,
                       occluder_lists=False, cells=False)
            g = run.kernel.g
            t0 = time.perf_counter()
            _NEW(run.T, g, len(g.seg_pe.numpy()) // 4, 64)
            ts.append(time.perf_counter() - t0)
        print(f"  ring{n:<6d} {fmt(ts)}", flush=True)


if __name__ == "__main__":
    sizes = [int(a) for a in sys.argv[1:]] or [100, 400, 1600, 3200]
    main(sizes)
    past_guards(sizes)

"""The worker side of a study: plain data in, plain data out (imported by the executor,
:mod:`refnlos.compare.execute`, and by the cell wrapper, :mod:`refnlos.compare.robust`).

- :func:`render_task`: the cached render of a scene (its file path);
- :func:`ground_truth_task`: the :class:`~refnlos.compare.groundtruth.GroundTruth` of a scene;
- :func:`cell_task`: noise → method → metrics for one cell (never raises for a failing method).
"""
from __future__ import annotations

import functools
import os
import threading
import time
from typing import Dict, Optional

import numpy as np

from .cache import cached_render
from .methods import call_method, resolve_method
from .metrics import is_image_metric, score
from .sensor import apply_sensor


def render_task(scene, cache_dir: str, threads: Optional[int] = None) -> str:
    """Render (or find in the cache) the capture of ``scene``; returns its file path. The
    worker gives the render's freed memory back to the system afterwards (a long-lived worker
    kept it, #35)."""
    from ..runtime.resources import return_memory

    try:
        return cached_render(scene, cache_dir, threads=threads)
    finally:
        return_memory()


def ground_truth_task(scene, x_m, y_m, mode, info):
    from .groundtruth import ground_truth

    return ground_truth(scene, x_m, y_m, mode=mode, info=info)


@functools.lru_cache(maxsize=8)
def _load_capture(path: str):
    from .. import api

    return api.load_capture(path)


def _image_only_metrics(img, threshold):
    from .metrics import normalise

    I = normalise(img)
    m = I.mean()
    return {"peak_to_mean": float(1.0 / m) if m > 0 else float("nan"),
            "detected_fraction": float((I >= threshold).mean())}


class _PeakRSS:
    """Peak growth of the process's resident set during a ``with`` block (bytes), sampled every
    millisecond from /proc/self/statm by a thread (NaN where /proc is missing). It counts every
    allocation of the call, Dr.Jit's buffers included; allocations shorter than the sampling
    interval can be missed. (tracemalloc is not used: it crashes Dr.Jit's worker threads.)"""

    def __init__(self, interval_s: float = 1e-3):
        self.interval_s = interval_s
        self.peak_bytes = float("nan")

    @staticmethod
    def _rss():
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            return None

    def __enter__(self):
        self._base = self._rss()
        self._max = self._base
        self._stop = threading.Event()
        if self._base is not None:
            self._t = threading.Thread(target=self._watch, daemon=True)
            self._t.start()
        return self

    def _watch(self):
        while not self._stop.wait(self.interval_s):
            r = self._rss()
            if r is not None and r > self._max:
                self._max = r

    def __exit__(self, *exc):
        self._stop.set()
        if self._base is not None:
            self._t.join()
            r = self._rss()
            self._max = max(self._max, r or 0)
            self.peak_bytes = float(self._max - self._base)
        return False


def _private(cap):
    """A copy of the capture's arrays for one method call: the loaded capture is cached per
    worker (and a noise-free cell gets it as it is), so a method that writes into
    ``capture.H`` must not change what the next method on that worker sees."""
    import copy

    return cap.replace(H=np.array(cap.H, copy=True), spad_points=cap.spad_points.copy(),
                       spad_normals=cap.spad_normals.copy(),
                       laser_points=cap.laser_points.copy(),
                       laser_normals=cap.laser_normals.copy(),
                       laser_origin=np.array(cap.laser_origin, copy=True),
                       sensor_origin=np.array(cap.sensor_origin, copy=True),
                       metadata=copy.deepcopy(cap.metadata))


def cell_task(capture_path: str, gt, cell: dict) -> dict:
    """Noise → method → metrics for one cell. Never raises for a failing method: returns
    ``{"status": "error", "error": "..."}``."""
    from .external import flatland_weighting

    try:
        cap = _load_capture(capture_path)
        if cell["weighting"] == "flatland":
            cap = flatland_weighting(cap)
        cap = _private(apply_sensor(cap, cell["sensor"], cell["noise_seed"]))
        fn = resolve_method(cell["method"]["target"])
        from .methods import VoxelGrid

        grid = VoxelGrid(tuple(cell["grid"]["resolution"]), tuple(cell["grid"]["extent"]))
        params = {k: (tuple(v) if isinstance(v, list) else v)
                  for k, v in cell["method"]["params"]}
        if cell["method"]["target"] == "noise":
            params.setdefault("seed", int(cell["seed"]))
        with _PeakRSS() as mem:
            t0 = time.perf_counter()
            img, normals = call_method(fn, cap, grid, params, ground_truth=gt)
            runtime = time.perf_counter() - t0
        peak = mem.peak_bytes
        if not np.all(np.isfinite(img)):
            raise ValueError("the method returned NaN or inf voxels")
        wanted = cell["metrics"]
        out: Dict[str, float] = {}
        if gt is not None:
            names = [m for m in wanted if is_image_metric(m)]
            out.update(score(img, gt, metrics=names, normals=normals,
                             **cell["metric_options"]))
        else:
            out.update(_image_only_metrics(img, cell["metric_options"]["threshold"]))
        if "runtime_s" in wanted:
            out["runtime_s"] = float(runtime)
        if "peak_memory_mib" in wanted:
            out["peak_memory_mib"] = float(peak / 2**20)
        image = img.astype(np.float32) if cell["save_image"] else None
        return {"status": "ok", "error": "", "metrics": out, "image": image}
    except Exception as e:  # a failing cell is a result, not the end of the study
        msg = f"{type(e).__name__}: {e}".replace("\n", " ")
        return {"status": "error", "error": msg[:2000], "metrics": {}, "image": None}

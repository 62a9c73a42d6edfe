"""New-scene cost of every phase against the number of segments N (issue #32 item 3).

Scenes: N random diffuse segments in [0.3, 0.9] × [−0.4, 0.4] m, each 3 cm × √(100 / N) long
(the covered area stays about the same), 64 SPADs × 3333 bins, bounce window [3, 4], the default
estimator (``auto``: the bounce-3 quadrature, ``connect`` for bounce 4), PATHS paths. Every
render is a new scene: each setup cache (memory and disk) emptied before it; Dr.Jit's kernels
compiled by a first render at another N. Phases are timed by wrapping the functions that do them
(the engine is not changed): *prepare* (flattening, scene data, the suspicious-scene notes;
without the BVH), *BVH*
(``bvh.build``), *shadow tables* (``tracer.build_occluder_intervals``), *direction cells*
(``direction_cells.build``), *quadrature* (``third_bounce_quadrature``: its nodes and their
connections), *trace and rest* (the rest of the render: batches of paths, H, kernel set-up). The size guards switch the
shadow tables (N ≳ 2048 with 64 SPADs) and the direction cells (N ≳ 1800) off; the render then
uses BVH shadow rays and BVH traversal. Slope: least squares of log(set-up time) on log N over
the sizes measured (set-up = every phase but trace).
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

import refnlos
from _common import SMOKE, median, new_scene, size
from refnlos.scene.model import CaptureSettings, Diffuse, Scene, Segment, SpadArray

# the device legs of random scenes cross segments (a timing benchmark: the warning is noise)
pytestmark = pytest.mark.filterwarnings("ignore:scene 'random")

SIZES = size((100, 300, 1000, 3000, 10_000, 30_000, 100_000), (50, 200))
PATHS = size(100_000, 2_000)
ROUNDS = size(3, 1)
PHASES = ("prepare", "bvh", "shadow_tables", "direction_cells", "quadrature")


def _scene(n, seed):
    rng = np.random.default_rng(seed)
    c = np.column_stack([rng.uniform(0.3, 0.9, n), rng.uniform(-0.4, 0.4, n)])
    a = rng.uniform(0, np.pi, n)
    h = 0.5 * 0.03 * math.sqrt(100 / n)
    d = np.column_stack([np.cos(a), np.sin(a)]) * h
    segs = tuple(Segment(tuple(p - q), tuple(p + q), Diffuse(0.6)) for p, q in zip(c, d))
    return Scene(name=f"random{n}", objects=segs, spads=SpadArray(count=64),
                 capture=CaptureSettings(bounce_min=3, bounce_max=4, samples=PATHS,
                                         n_bins=size(3333, 1500)))


class _Clock:
    """Wraps the phase functions; nested time (the BVH inside prepare) is not counted twice."""

    def __init__(self):
        import importlib

        bvh, direction_cells, render, tracer, deterministic = (
            importlib.import_module(f"refnlos.transport.{m}")
            for m in ("bvh", "direction_cells", "render", "tracer", "deterministic"))

        self.t = dict.fromkeys(PHASES, 0.0)
        self._stack = []
        self._undo = []
        for mod, name, phase in ((render, "prepare", "prepare"),
                                 (render, "flatten_scene", "prepare"),
                                 (render, "_warn_suspicious", "prepare"),
                                 (bvh, "build", "bvh"),
                                 (tracer, "build_occluder_intervals", "shadow_tables"),
                                 (direction_cells, "build", "direction_cells"),
                                 (deterministic, "third_bounce_quadrature", "quadrature")):
            f = getattr(mod, name)
            if getattr(f, "_clocked", False):
                continue
            setattr(mod, name, self._wrap(f, phase))
            self._undo.append((mod, name, f))

    def _wrap(self, f, phase):
        def w(*a, **k):
            t0 = time.perf_counter()
            self._stack.append(0.0)
            try:
                return f(*a, **k)
            finally:
                inner = self._stack.pop()
                dt = time.perf_counter() - t0
                self.t[phase] += dt - inner
                if self._stack:
                    self._stack[-1] += dt
        w._clocked = True
        return w

    def restore(self):
        for mod, name, f in reversed(self._undo):
            setattr(mod, name, f)


def _one(n, seed, clock):
    sc = _scene(n, seed)
    for k in clock.t:
        clock.t[k] = 0.0
    with new_scene():
        t0 = time.perf_counter()
        cap = refnlos.render(sc, seed=seed)
        total = time.perf_counter() - t0
    phases = dict(clock.t)
    phases["trace"] = total - sum(phases.values())
    return total, phases, cap.metadata.get("estimator_per_bounce")


def test_setup_scaling(record):
    clock = _Clock()
    try:
        _one(150, 1, clock)                           # kernels compiled (another N)
        rows = []
        for n in SIZES:
            runs = [_one(n, 100 + r, clock) for r in range(ROUNDS)]
            row = dict(n_segments=n, total_s=median([r[0] for r in runs]),
                       totals=[r[0] for r in runs], per_bounce=runs[0][2])
            for p in PHASES + ("trace",):
                row[p + "_s"] = median([r[1][p] for r in runs])
            row["setup_s"] = sum(row[p + "_s"] for p in PHASES)
            rows.append(row)
    finally:
        clock.restore()
    ns = np.log([r["n_segments"] for r in rows])
    slope = float(np.polyfit(ns, np.log([max(r["setup_s"], 1e-6) for r in rows]), 1)[0]) \
        if len(rows) > 1 else float("nan")
    record.update(kind="setup_scaling", rows=rows, setup_slope=slope, paths=PATHS,
                  rounds=ROUNDS, n_spads=64,
                  cache_state="new scene: every setup cache emptied before each render; "
                              "kernels compiled",
                  what="random diffuse segments, 3 cm × sqrt(100/N) long, in [0.3, 0.9] × "
                       "[-0.4, 0.4] m; 64 SPADs, bounce window [3, 4], auto estimator")
    assert SMOKE or all(r["total_s"] > 0 for r in rows)

"""Benchmark of the comparison harness (not a timed test; run it as a script):

    python3 benchmarks/bench_compare.py [--repeats 3] [-o benchmarks/results/bench_compare.json]

1. Study throughput (cells/s) on a LocalCluster of 1 vs 2 workers, renders already cached, the
   runs alternating; cells/s = (cells − 1) / (time of the last − the first finished cell), and
   the wall time of the whole ``run_study`` (cluster start included, report excluded).
2. The render cache: the same study with a cold cache (a fresh folder: every capture rendered)
   and a warm one (the same folder again: nothing rendered), 2 workers.

Medians with min–max over the repeats. The machine may be shared: compare only ratios measured
in one run. (pytest collects bench_*.py here; this file defines no test.)
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__" and str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))      # the checkout this script belongs to

STUDY = """
[study]
name = "bench"
seeds = [0, 1, 2]
[grid]
resolution = [64, 64]
extent = [0.1, 1.15, -0.6, 0.6]
[[scenes]]
name = "Bunny"
builtin = "Bunny"
[[scenes]]
name = "target"
family = "resolution_target"
separation_m = [0.1, 0.2]
[capture]
spads = 32
delta_t_m = 0.006
n_bins = 800
t_start_m = 0.6
samples = 50000
[sensor]
photons = ["none", 5e6, 5e5, 5e4]
jitter_ps = [0, 160]
[[methods]]
name = "bp-phasor"
method = "backprojection"
filter = "phasor"
wavelength_m = 0.08
cycles = 4
[[methods]]
name = "bp-laplacian"
method = "backprojection"
filter = "laplacian"
[[methods]]
method = "fk"
[[methods]]
method = "lct"
[[methods]]
method = "rsd"
wavelength_m = 0.08
cycles = 4
"""


def _run(study, workers, cache, tmp):
    from refnlos.compare import run_study

    out = Path(tempfile.mkdtemp(dir=tmp))
    stamps = []
    t0 = time.perf_counter()
    s = run_study(study, out, workers=workers, cache_dir=cache, progress=False, report=False,
                  on_cell=lambda rec: stamps.append(time.perf_counter()))
    wall = time.perf_counter() - t0
    shutil.rmtree(out)
    assert s["errors"] == 0, s
    n = len(stamps)
    return {"cells": n, "wall_s": wall,
            "cells_per_s": (n - 1) / (stamps[-1] - stamps[0]) if n > 1 else float("nan")}


def _summary(vals):
    return {"median": statistics.median(vals), "min": min(vals), "max": max(vals),
            "n": len(vals)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("-o", "--output", default=str(Path(__file__).parent / "results" /
                                                  "bench_compare.json"))
    args = ap.parse_args(argv)
    from refnlos.compare.spec import parse_study, tomllib

    study = parse_study(tomllib.loads(STUDY))
    tmp = Path(tempfile.mkdtemp(prefix="bench_compare_"))
    try:
        cache = tmp / "cache"
        _run(study, 2, cache, tmp)                        # warm the render cache (and JIT)
        runs = {1: [], 2: []}
        for _ in range(args.repeats):
            for w in (1, 2):
                runs[w].append(_run(study, w, cache, tmp))
        cold, warm = [], []
        for i in range(max(2, args.repeats - 1)):
            c = tmp / f"cold{i}"
            cold.append(_run(study, 2, c, tmp))
            warm.append(_run(study, 2, c, tmp))
        res = {
            "cells": study.n_cells, "cpu_count": os.cpu_count(),
            "workers_1": {"cells_per_s": _summary([r["cells_per_s"] for r in runs[1]]),
                          "wall_s": _summary([r["wall_s"] for r in runs[1]])},
            "workers_2": {"cells_per_s": _summary([r["cells_per_s"] for r in runs[2]]),
                          "wall_s": _summary([r["wall_s"] for r in runs[2]])},
            "cache_cold_wall_s": _summary([r["wall_s"] for r in cold]),
            "cache_warm_wall_s": _summary([r["wall_s"] for r in warm]),
        }
        res["speedup_2_over_1"] = (res["workers_2"]["cells_per_s"]["median"] /
                                   res["workers_1"]["cells_per_s"]["median"])
        res["cache_cold_over_warm"] = (res["cache_cold_wall_s"]["median"] /
                                       res["cache_warm_wall_s"]["median"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(res, indent=2) + "\n")
    f = lambda s: f"{s['median']:.2f} ({s['min']:.2f}–{s['max']:.2f})"  # noqa: E731
    print(f"study of {res['cells']} cells on {res['cpu_count']} cores (median, min–max of "
          f"{args.repeats} runs)")
    print(f"| 1 worker | {f(res['workers_1']['cells_per_s'])} cells/s | wall "
          f"{f(res['workers_1']['wall_s'])} s |")
    print(f"| 2 workers | {f(res['workers_2']['cells_per_s'])} cells/s | wall "
          f"{f(res['workers_2']['wall_s'])} s |")
    print(f"speed-up 2/1 workers: x{res['speedup_2_over_1']:.2f}")
    print(f"cache cold {f(res['cache_cold_wall_s'])} s, warm {f(res['cache_warm_wall_s'])} s: "
          f"x{res['cache_cold_over_warm']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Throughput of the workloads users run on scenes the engine has never seen (issue #32 item 4).

Each workload runs as its own ``refnlos`` process (the command a user types), with refnlos's
set-up cache off (``REFNLOS_SETUP_CACHE_DIR=off``), a new output folder and a new, empty render
cache: every scene is new, every figure is a computation. Dr.Jit's kernel cache is warm (one
untimed run of the same command first, on other scenes: compiling is not the workload).
Peak memory is the command's peak resident set (``ru_maxrss`` read by a small launcher
process, :data:`_LAUNCH`).

- ``refnlos dataset``: random-segment scenes (3 segments each, 64 confocal SPADs × 3333 bins,
  10⁴ paths per spot, 128×128 ground truth), written to HDF5 shards: scenes per second.
- ``refnlos compare``: a study of random-segment scenes × 2 photon budgets × 2 seeds ×
  3 methods (phasor backprojection, f-k, LCT), 32 SPADs: cells per second (a cell = one
  scene × sensor × seed × method, its reconstruction and its metrics).

The studio's edit → image latency on the Bunny (each edit moves the Bunny: a new scene) is
``benchmarks/bench_studio.py`` (a browser is needed; its figures are in docs/studio).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, SMOKE, median, size, spread

ROUNDS = size(3, 1)
DATASET_SCENES = size(24, 2)
STUDY_SEEDS = size(4, 1)


#: A small launcher that starts the command and prints its peak RSS (kB). Not ``wait4`` from
#: here: Linux carries the exec-ing process's high-water RSS into the child's ``ru_maxrss``
#: (the benchmark process is GBs, so every child read as its size); the launcher is small, so
#: its child's figure is its own.
_LAUNCH = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:])\n"
    "_, st, ru = os.wait4(p.pid, 0)\n"
    "print('PEAK_RSS_KB', ru.ru_maxrss, file=sys.stderr)\n"
    "sys.exit(os.waitstatus_to_exitcode(st))\n")


def _run(args, cwd):
    """(wall s, peak RSS MiB) of ``python -m refnlos *args`` as a new process."""
    env = dict(os.environ, REFNLOS_SETUP_CACHE_DIR="off")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _LAUNCH, sys.executable, "-m", "refnlos", *args],
                       cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    kb = [int(line.split()[1]) for line in p.stderr.splitlines()
          if line.startswith("PEAK_RSS_KB ")]
    return wall, kb[-1] / 1024.0


def _dataset_spec(folder: Path, seed: int, count: int) -> Path:
    p = folder / f"ds{seed}.toml"
    p.write_text(f"""[dataset]
family = "random_segments"
count = {count}
shard_size = 8
seed = {seed}
[family]
count = 3
region = [0.3, 0.9, -0.4, 0.4]
length_m = [0.1, 0.3]
[capture]
spads = 64
samples = {size(10_000, 500)}
[grid]
resolution = [128, 128]
""")
    return p


def test_dataset_throughput(record):
    with tempfile.TemporaryDirectory(prefix="refnlos-ds-") as d:
        d = Path(d)
        _run(["dataset", str(_dataset_spec(d, 999, 2)), "-o", str(d / "warm"), "--workers",
              "0", "--cache", str(d / "cache-warm"), "--no-progress"], d)   # kernels compiled
        walls, peaks = [], []
        for r in range(ROUNDS):
            spec = _dataset_spec(d, 100 + r, DATASET_SCENES)
            w, m = _run(["dataset", str(spec), "-o", str(d / f"out{r}"), "--workers", "0",
                         "--cache", str(d / f"cache{r}"), "--no-progress"], d)
            walls.append(w)
            peaks.append(m)
    record.update(kind="workload", workload="refnlos dataset", items="scenes",
                  count=DATASET_SCENES, rounds=ROUNDS, wall_s=median(walls), walls=walls,
                  wall_spread=spread(walls), per_second=DATASET_SCENES / median(walls),
                  peak_rss_mib=max(peaks),
                  what="random_segments scenes (3 segments), 64 SPADs × 3333 bins, "
                       f"{size(10_000, 500):,} paths per spot, 128×128 ground truth, in-process "
                       "(--workers 0), one new process",
                  cache_state="new scenes: set-up cache off, empty render cache, new output")


def _study(folder: Path, seed0: int) -> Path:
    p = folder / f"study{seed0}.toml"
    seeds = ", ".join(str(seed0 + i) for i in range(STUDY_SEEDS))
    p.write_text(f"""[study]
name = "workload"
seeds = [0, 1]
render_seed = 1
[grid]
resolution = [64, 64]
extent = [-0.25, 1.15, -0.6, 0.6]
[[scenes]]
name = "random"
family = "random_segments"
count = 3
region = [0.3, 0.9, -0.4, 0.4]
length_m = [0.1, 0.3]
seeds = [{seeds}]
[capture]
spads = 32
samples = {size(10_000, 500)}
[sensor]
photons = [1e5, 1e6]
[[methods]]
name = "bp-phasor"
method = "backprojection"
filter = "phasor"
[[methods]]
method = "fk"
[[methods]]
method = "lct"
""")
    return p


def test_compare_throughput(record):
    cells = STUDY_SEEDS * 2 * 2 * 3
    with tempfile.TemporaryDirectory(prefix="refnlos-cmp-") as d:
        d = Path(d)
        _run(["compare", str(_study(d, 900)), "-o", str(d / "warm"), "--workers", "0",
              "--cache", str(d / "cache-warm"), "--no-progress"], d)        # kernels compiled
        walls, peaks = [], []
        for r in range(ROUNDS):
            w, m = _run(["compare", str(_study(d, 100 + 10 * r)), "-o", str(d / f"out{r}"),
                         "--workers", "0", "--cache", str(d / f"cache{r}"), "--no-progress"], d)
            walls.append(w)
            peaks.append(m)
    record.update(kind="workload", workload="refnlos compare", items="cells", count=cells,
                  rounds=ROUNDS, wall_s=median(walls), walls=walls, wall_spread=spread(walls),
                  per_second=cells / median(walls), peak_rss_mib=max(peaks),
                  what=f"{STUDY_SEEDS} random_segments scenes × 2 photon budgets × 2 seeds × "
                       "3 methods (phasor BP, f-k, LCT), 32 confocal SPADs, 64×64 grid, "
                       "in-process (--workers 0), one new process, report included",
                  cache_state="new scenes: set-up cache off, empty render cache, new output")
    assert not SMOKE or cells > 0

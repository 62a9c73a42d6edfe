"""JIT compile time apart from steady-state time.

Each measurement is a fresh Python process that renders the same small capture three times:
- **cold**: HOME points at an empty temporary directory, so Dr.Jit's kernel cache (~/.drjit) is
  empty and the first render compiles the kernel with LLVM;
- **warm disk**: a second fresh process with the same HOME, whose first render loads the kernel
  from the disk cache;
- **warm in-process**: the second and third renders of a process (kernel in memory).
JIT cost = first-render wall − warm-in-process wall (same process). Medians over REPEATS fresh
HOMEs.
"""
import json

import pytest

from _common import REPEATS, SMOKE, fresh_home, median, run_python, size

CODE = r"""
import json, sys, time
t0 = time.perf_counter()
import refnlos
from _common import scene, shrink
t_import = time.perf_counter() - t0
sc = scene(sys.argv[1] if len(sys.argv) > 1 else "{key}")
sc = shrink(sc)
walls, el = [], []
for i in range(3):
    a = time.perf_counter()
    cap = refnlos.render(sc, samples={samples}, estimator="{estimator}", mode="{mode}",
                         threads=2, seed=i)
    walls.append(time.perf_counter() - a)
    el.append(cap.metadata["elapsed_s"])
print(json.dumps(dict(import_s=t_import, walls=walls, elapsed=el)))
"""

KERNELS = [("line", "connect", "single"), ("line", "vicinity", "single"),
           ("lens", "connect", "single"), ("line", "connect", "exhaustive")]
if SMOKE:
    KERNELS = KERNELS[:1]


@pytest.mark.parametrize("key,estimator,mode", KERNELS)
def test_jit_cold_vs_warm(record, key, estimator, mode):
    samples = size(20_000 if mode != "exhaustive" else 100, 500)
    code = CODE.format(key=key, estimator=estimator, mode=mode, samples=samples)
    from _common import ROOT
    env_path = {"PYTHONPATH": f"{ROOT}:{ROOT / 'benchmarks'}"}
    cold, warm = [], []
    for _ in range(REPEATS):
        with fresh_home() as home:
            env = dict(env_path, HOME=home)
            cold.append(run_python(code, env))
            warm.append(run_python(code, env))
    first_cold = [r["walls"][0] for r in cold]
    first_warm = [r["walls"][0] for r in warm]
    steady = [median(r["walls"][1:]) for r in cold + warm]
    record.update(
        kind="jit", key=key, estimator=estimator, mode=mode, samples=samples, runs=REPEATS,
        cold_first_s=median(first_cold), warm_disk_first_s=median(first_warm),
        warm_inprocess_s=median(steady),
        jit_cold_s=median([r["walls"][0] - median(r["walls"][1:]) for r in cold]),
        jit_disk_s=median([r["walls"][0] - median(r["walls"][1:]) for r in warm]),
        import_s=median([r["import_s"] for r in cold + warm]),
        process_cold_s=median([r["wall_s"] for r in cold]),
        process_warm_s=median([r["wall_s"] for r in warm]),
        raw=json.loads(json.dumps(dict(cold=cold, warm=warm))))
    assert record["cold_first_s"] > 0 and record["warm_inprocess_s"] > 0

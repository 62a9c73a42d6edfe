"""Calibration of ``refnlos bench compare`` at a small scale (issue #36, "Done when").

Timings are seeded draws from the noise model of a shared 2-core machine
(tests/bench/bench_synthetic.py: lognormal rounds, per-process offsets, outliers and
disturbance episodes spanning several passes of both sides, detected by the CPU accounting
80 % of the time). Each comparison is one interleaved session of 8 undisturbed pairs of
passes x 5 rounds over 8 benchmarks (a pair with a pass the CPU accounting marked disturbed is
run again, as ``refnlos bench continuous`` does, up to 16 pairs). The rates on many more
sessions of the same model, measured by ``python3 benchmarks/bench_regression.py
--calibration --sessions 300`` (docs/regression.md): A/A sessions with a false flag 0/300, a
30 % slowdown flagged in 299-300/300, a 3 % change in 0/300. One real timing (a small
CPU-bound function, interleaved round by round) closes it.
"""
import time

import numpy as np

from bench_synthetic import BENCHMARKS, interleaved_pair
from refnlos.bench.compare import compare_runs

NAMES = list(BENCHMARKS)
RUNS = 20
DESIGN = dict(passes=8, rounds=5)


def _flags(factors, seed0):
    out = []
    for i in range(RUNS):
        base, new = interleaved_pair(seed0 + i, factors=factors, **DESIGN)
        out.append(set(compare_runs(base, new)["regressions"]))
    return out


def test_a_a_flags_nothing_in_at_least_95_percent_of_20_runs():
    flags = _flags({}, 10_000)
    clean = sum(1 for f in flags if not f)
    assert clean >= 19, flags


def test_planted_30_percent_slowdown_is_flagged_every_time():
    target = NAMES[1]                       # the Bunny warm render: 25 ms, 10 % spread
    flags = _flags({target: 1.30}, 20_000)
    assert all(target in f for f in flags), flags
    assert sum(1 for f in flags if f == {target}) >= 19, flags    # and nothing else


def test_planted_3_percent_change_inside_the_noise_is_not_flagged():
    target = NAMES[0]                       # the Line warm render: 45 ms, 6 % spread
    flags = _flags({target: 1.03}, 30_000)
    assert not any(target in f for f in flags), flags


def _work(n):
    s = 0
    for i in range(n):
        s += i * i
    return s


def _real_runs(n_base, n_new, passes=6, rounds=5):
    """Round-by-round interleaved timings of _work(n_base) and _work(n_new) as run files."""
    data = {"base": [], "new": []}
    _work(n_base), _work(n_new)                          # warm-up
    for _ in range(passes * rounds):
        for side, n in (("base", n_base), ("new", n_new)):
            t0 = time.perf_counter()
            _work(n)
            data[side].append(time.perf_counter() - t0)
    runs = []
    for side in ("base", "new"):
        d = data[side]
        row = {"fullname": "tests/bench::work", "name": "work",
               "extra_info": {"refnlos_rounds_per_pass": [rounds] * passes},
               "stats": {"data": d, "median": float(np.median(d))}}
        runs.append({"refnlos": {"session": "real"}, "benchmarks": [row]})
    return runs


def test_a_real_30_percent_slowdown_of_a_tiny_function_is_flagged_and_a_a_is_not():
    """~1.5 s of real timing on this (shared) machine: 30 rounds per side of a ~3 ms loop."""
    base, slow = _real_runs(30_000, 39_000)
    c = compare_runs(base, slow)
    assert c["regressions"] == ["tests/bench::work"], c["rows"]
    r = c["rows"][0]
    assert 1.15 < r["ratio"] < 1.5 and r["lo"] > 1.0
    a, b = _real_runs(30_000, 30_000)
    assert compare_runs(a, b)["regressions"] == []

"""How long ``refnlos bench continuous`` needs to see a 10 % regression (issue #36), and how
well its decision rule is calibrated. By hand, not part of make_results (no test functions)::

    python3 benchmarks/bench_regression.py [--pairs 4] [--renders 3] [-o OUT.json]
    python3 benchmarks/bench_regression.py --calibration [--sessions 300]

**Power** (default): the benchmark is the Bunny *new-scene* render of bench_mitransient.py
(Flatland's Bunny, 779 segments, 128 SPADs × 3333 bins, bounce 3, ``auto``, ``extruded=True``,
250 paths, 2 threads, every set-up cache emptied before each call: the quadrature, occluder
lists, BVH and prepared scene rebuilt, as for a scene never rendered before).

1. *Measured*: ``--pairs`` pairs of fresh Python processes, the two of a pair back to back
   (as the two passes of a pair of an interleaved session); each imports refnlos, renders
   once untimed (kernel compilation) and then ``--renders`` timed new-scene renders. Per
   process: the time from its start to its first timed render (the fixed cost of a pass, plus
   pytest's own start measured on an empty test) and the render times; the CPU time other
   processes used meanwhile (the machine is shared). The spread of the process medians is
   split into a part the two processes of a pair share (the machine's drift over minutes:
   s_drift, from the pair means) and a part of their own (s_own, from the differences within
   the pairs), each beyond what the within-process spread explains.
2. *Simulated*: interleaved sessions of P passes × R rounds per side, each round's log time =
   the measured median + the pair's drift N(0, s_drift²) (the same for both passes of a pair)
   + the pass's own offset N(0, s_own²) + a residual drawn from the measured within-process
   residuals (outliers and all), the head side × 1.10; each session decided by
   :func:`refnlos.bench.compare.compare_runs` exactly as ``bench continuous`` decides (paired
   cluster bootstrap, Mann–Whitney U). Power = share of sessions flagged, for
   ``--fail-on median:5%`` and for any significant slowdown (``median:0%``; ``median:10%``
   would flag a true 10 % change half of the time at best). The smallest P with power ≥ 95 %
   is found by doubling then bisection, for R = 3, 5, 10, and the session's wall time is
   2 P (T_pass + (1 + R) t_render) (one untimed warm-up render per pass).

**Calibration** (``--calibration``): the rates behind tests/bench/test_bench_calibration.py on
many more sessions of its noise model (tests/bench/bench_synthetic.py; 8 undisturbed pairs of
passes × 5 rounds, 8 benchmarks): A/A sessions with any flag, a planted 30 % slowdown
flagged, a planted 3 % and 10 % change flagged; ``--independent`` compares the same files as
two independent runs (the unpaired rule).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WORKER = r"""
import json, os, sys, time
t_start = float(sys.argv[1])
os.environ["REFNLOS_SETUP_CACHE_DIR"] = "off"
import dataclasses
import refnlos
from refnlos.transport import setup_cache
sc = refnlos.load_scene("Bunny")
sc = dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=128, points=None))
sc = dataclasses.replace(sc, capture=dataclasses.replace(sc.capture, bounce_min=3, bounce_max=3))
def render(seed):
    setup_cache.clear()
    return refnlos.render(sc, samples=250, estimator="auto", threads=2, seed=seed, extruded=True)
render(1000)
first = time.time() - t_start
ts = []
for i in range(int(sys.argv[2])):
    t0 = time.perf_counter()
    render(i)
    ts.append(time.perf_counter() - t0)
print(json.dumps({"to_first_s": first, "renders_s": ts}))
"""


def _busy():
    from refnlos.bench.run import _busy_seconds, _children_cpu

    return _busy_seconds(), _children_cpu(), time.perf_counter()


def measure(pairs: int, renders: int) -> dict:
    """The real renders (module docstring, step 1)."""
    out = []
    b0 = _busy()
    for _ in range(2 * pairs):
        p = subprocess.run([sys.executable, "-c", WORKER, repr(time.time()), str(renders)],
                           capture_output=True, text=True, cwd=str(ROOT), timeout=600,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
        if p.returncode != 0:
            raise SystemExit(f"render worker failed:\n{p.stderr[-2000:]}")
        out.append(json.loads(p.stdout.strip().splitlines()[-1]))
    b1 = _busy()
    others = max(0.0, (b1[0] - b0[0]) - (b1[1] - b0[1])) / (b1[2] - b0[2]) \
        if b0[0] is not None else None
    # pytest's own start (plugins, collection, benchmark JSON) on an empty benchmark
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        Path(d, "test_empty.py").write_text(
            "def test_e(benchmark):\n    benchmark.pedantic(lambda: None, rounds=1)\n")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", d,
                        f"--benchmark-json={d}/o.json"], capture_output=True, cwd=d, timeout=300)
        pytest_s = time.perf_counter() - t0
    return {"processes": out, "others_cores": others, "pytest_start_s": pytest_s,
            "load1": os.getloadavg()[0]}


def noise_model(m: dict) -> dict:
    from refnlos.bench import stats as S

    passes = [np.asarray(p["renders_s"]) for p in m["processes"]]
    s_w, s_b = S.spread_components(passes)
    resid = np.concatenate([np.log(p) - np.median(np.log(p)) for p in passes])
    med = np.array([np.median(np.log(p)) for p in passes])
    n = np.mean([len(p) for p in passes])
    within = (math.pi / 2) * s_w ** 2 / n               # variance of one process median
    diffs = med[0::2] - med[1::2]
    means = 0.5 * (med[0::2] + med[1::2])
    var_own = max(float(np.mean(diffs ** 2)) / 2 - within, 0.0)
    var_drift = max(float(np.var(means, ddof=1)) - var_own / 2 - within / 2, 0.0) \
        if means.size > 1 else 0.0
    t_med = float(np.median(np.concatenate(passes)))
    t_pass = float(np.median([p["to_first_s"] for p in m["processes"]])) + m["pytest_start_s"]
    return {"t_render_s": t_med, "s_within": s_w, "s_between": s_b,
            "s_own": math.sqrt(var_own), "s_drift": math.sqrt(var_drift), "residuals": resid,
            "t_pass_fixed_s": t_pass}


def _session(rng, model, P, R, factor):
    runs = []
    data = {"base": [], "head": []}
    for _ in range(P):
        drift = rng.normal(0.0, model["s_drift"])
        for side in ("base", "head"):
            off = drift + rng.normal(0.0, model["s_own"])
            r = rng.choice(model["residuals"], R)
            f = factor if side == "head" else 1.0
            data[side].append(model["t_render_s"] * f * np.exp(off + r))
    for side in ("base", "head"):
        d = np.concatenate(data[side])
        runs.append({"refnlos": {"session": "sim"}, "benchmarks": [
            {"fullname": "bunny new scene", "stats": {"data": [float(x) for x in d]},
             "extra_info": {"refnlos_rounds_per_pass": [R] * P}}]})
    return runs


def power(model, P, R, factor=1.10, sessions=200, seed=0):
    """(power at median:5 %, power at median:0 %) of P × R sessions."""
    from refnlos.bench.compare import compare_runs

    rng = np.random.default_rng(seed)
    hit5 = hit0 = 0
    for _ in range(sessions):
        a, b = _session(rng, model, P, R, factor)
        row = compare_runs(a, b, "median:5%", n_boot=1000)["rows"][0]
        sig = row["p_holm"] < 0.05 and row["lo"] > 1.0
        hit0 += sig
        hit5 += sig and row["ratio"] > 1.05
    return hit5 / sessions, hit0 / sessions


_POWER = {}


def smallest_p(model, R, which, target=0.95, p_max=256, sessions=200):
    """The fewest passes per side with power >= ``target`` (None beyond ``p_max``) and the
    powers evaluated on the way {P: power}."""
    lo, hi = 1, 2
    cache = {}

    def pw(P):
        if (R, P) not in _POWER:
            _POWER[(R, P)] = power(model, P, R, sessions=sessions, seed=P)
        cache[P] = _POWER[(R, P)][which]
        return cache[P]

    while pw(hi) < target:
        lo, hi = hi, hi * 2
        if hi > p_max:
            return None, cache
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if pw(mid) >= target:
            hi = mid
        else:
            lo = mid
    return hi, cache


def calibration(sessions: int, independent: bool = False) -> dict:
    """Rates of the decision rule on the synthetic sessions; ``independent``: the two files
    compared as two independent runs (no common session: the unpaired rule of two
    ``refnlos bench run`` files)."""
    sys.path.insert(0, str(ROOT / "tests" / "bench"))
    from bench_synthetic import BENCHMARKS, interleaved_pair

    from refnlos.bench.compare import compare_runs

    names = list(BENCHMARKS)
    out = {}
    for label, factors in (("A/A", {}), ("30 % (Bunny warm, 10 % spread)", {names[1]: 1.3}),
                           ("30 % (1.9 s, 2 % spread)", {names[3]: 1.3}),
                           ("30 % (0.9 ms, 12 % spread)", {names[6]: 1.3}),
                           ("3 % (Line warm, 6 % spread)", {names[0]: 1.03}),
                           ("10 % (Line warm)", {names[0]: 1.10})):
        false_runs = planted = 0
        for i in range(sessions):
            a, b = interleaved_pair(500_000 + i, passes=8, rounds=5, factors=factors)
            if independent:
                a["refnlos"]["session"] = b["refnlos"]["session"] = None
            regs = set(compare_runs(a, b, n_boot=1000)["regressions"])
            big = {n for n, f in factors.items() if f >= 1.1}
            false_runs += bool(regs - big)
            planted += bool(factors) and next(iter(factors)) in regs
        out[label] = {"sessions": sessions, "sessions_with_a_false_flag": false_runs,
                      "planted_flagged": planted if factors else None}
        print(f"{label:34s} sessions with a false flag {false_runs}/{sessions}"
              + (f", planted change flagged {planted}/{sessions}" if factors else ""),
              flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=4, help="pairs of measured processes")
    ap.add_argument("--renders", type=int, default=3, help="timed renders per process")
    ap.add_argument("--sessions", type=int, default=150, help="simulated sessions per point")
    ap.add_argument("--calibration", action="store_true")
    ap.add_argument("--independent", action="store_true",
                    help="calibration: compare the two sides as independent runs (unpaired)")
    ap.add_argument("-o", "--output", default=None, help="also write the numbers as JSON")
    a = ap.parse_args()
    if a.calibration:
        res = {"calibration": calibration(a.sessions, a.independent),
               "independent": a.independent}
    else:
        t0 = time.perf_counter()
        m = measure(a.pairs, a.renders)
        model = noise_model(m)
        print(f"measured {2 * a.pairs} processes x {a.renders} Bunny new-scene renders in "
              f"{time.perf_counter() - t0:.0f} s on this shared machine (load average "
              f"{m['load1']:.2f}; other processes used {m['others_cores'] or 0:.2f} cores "
              "meanwhile: the spread includes theirs)")
        for i, p in enumerate(m["processes"]):
            print(f"  process {i}: start to first timed render {p['to_first_s']:.2f} s; renders "
                  + ", ".join(f"{x:.3f}" for x in p["renders_s"]) + " s")
        print(f"  median render {model['t_render_s']:.3f} s; spread within a process "
              f"{model['s_within']:.1%}, between processes {model['s_between']:.1%} (drift "
              f"shared by a pair {model['s_drift']:.1%}, a process's own "
              f"{model['s_own']:.1%}); fixed "
              f"cost of a pass {model['t_pass_fixed_s']:.1f} s (process start, import, "
              f"warm-up render, pytest {m['pytest_start_s']:.1f} s)")
        rows = []
        for R in (3, 5, 10):
            for which, rule in ((0, "median:5%"), (1, "median:0%")):
                P, cache = smallest_p(model, R, which, sessions=a.sessions)
                wall = None if P is None else 2 * P * (model["t_pass_fixed_s"] +
                                                       (1 + R) * model["t_render_s"])
                rows.append({"rounds": R, "rule": rule, "passes_per_side": P, "wall_s": wall,
                             "power_at": {str(k): v for k, v in sorted(cache.items())}})
                print(f"  R = {R:2d} rounds/pass, --fail-on {rule}: "
                      + (f"{P} passes per side for 95 % power -> {wall / 60:.1f} min"
                         if P else "not reached within 256 passes"), flush=True)
        best = {rule: min((r for r in rows if r["rule"] == rule and r["wall_s"]),
                          key=lambda r: r["wall_s"], default=None)
                for rule in ("median:5%", "median:0%")}
        for rule, r in best.items():
            if r:
                fa = power(dict(model), r["passes_per_side"], r["rounds"], factor=1.0,
                           sessions=a.sessions, seed=99)[0 if rule == "median:5%" else 1]
                r["aa_flag_rate"] = fa
                print(f"=> a 10 % regression of the Bunny new-scene render: `bench continuous "
                      f"--passes {r['passes_per_side']}` with {r['rounds']} rounds per pass, "
                      f"--fail-on {rule}: about {r['wall_s'] / 60:.1f} min on 2 cores for 95 % "
                      f"power (A/A sessions flagged at that size: {fa:.1%})")
        res = {"measurement": {k: v for k, v in m.items()},
               "model": {k: v for k, v in model.items() if k != "residuals"}, "rows": rows,
               "best": best}
    if a.output:
        Path(a.output).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

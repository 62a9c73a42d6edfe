"""Seeded synthetic timings with the noise of a shared 2-core machine, written as
pytest-benchmark JSON run files (the format ``refnlos bench run`` writes).

Per benchmark and side, ``passes`` pytest processes of ``rounds`` rounds each. A round time is
``median × pass offset × lognormal(σ_w) × disturbance``:

- a per-pass offset, lognormal with σ_b = 2 % (memory placement, CPU frequency: what one
  process shares);
- a within-pass lognormal spread σ_w of 2 … 12 % per benchmark;
- outliers: a round is slowed ×1.3 … ×2.5 with probability 5 % (another process took the
  core for part of it);
- bimodality: a pass is *disturbed* with probability 20 %, and then half of its rounds are
  slowed ×1.5 (two populations, as the bimodal runs RESULTS.md notes).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

#: name -> (median seconds, within-pass σ of log time)
BENCHMARKS = {
    "benchmarks/bench_throughput.py::test_throughput[line-connect-single-2]": (0.045, 0.06),
    "benchmarks/bench_throughput.py::test_throughput[bunny-connect-single-2]": (0.025, 0.10),
    "benchmarks/bench_throughput.py::test_throughput[bunny-vicinity-confocal-2]": (0.40, 0.04),
    "benchmarks/bench_throughput.py::test_throughput[lens-connect-exhaustive-1]": (1.9, 0.02),
    "benchmarks/bench_imaging.py::test_reconstructions_per_second[256x144]": (0.015, 0.08),
    "benchmarks/bench_imaging.py::test_reconstructions_per_second[910x512]": (0.17, 0.05),
    "benchmarks/bench_toy.py::test_tiny_call": (0.0009, 0.12),
    "benchmarks/bench_toy.py::test_new_scene_bunny": (1.47, 0.07),
}
SIGMA_PASS = 0.02
P_OUTLIER, OUTLIER = 0.03, (1.3, 2.5)
P_DISTURBED, DISTURBED_SHARE, DISTURBED_FACTOR = 0.2, 0.5, 1.5


def draw(rng, median: float, sigma: float, passes: int, rounds: int, factor: float = 1.0):
    """Round times (passes × rounds, flattened in pass order) of one benchmark."""
    out = []
    for _ in range(passes):
        t = median * factor * np.exp(rng.normal(0.0, SIGMA_PASS)) * \
            np.exp(rng.normal(0.0, sigma, rounds))
        t *= np.where(rng.random(rounds) < P_OUTLIER, rng.uniform(*OUTLIER, rounds), 1.0)
        if rng.random() < P_DISTURBED:
            t *= np.where(rng.random(rounds) < DISTURBED_SHARE, DISTURBED_FACTOR, 1.0)
        out.append(t)
    return np.concatenate(out)


def run_dict(seed: int, *, passes: int = 4, rounds: int = 5, factors=None, benchmarks=None,
             commit: str = "0" * 40, node: str = "vm") -> dict:
    """A run file's content: every benchmark of ``benchmarks`` (default :data:`BENCHMARKS`)
    drawn with ``seed``; ``factors`` {name: slowdown factor} plants changes."""
    rng = np.random.default_rng(seed)
    factors = factors or {}
    rows = []
    for name, (med, sig) in (benchmarks or BENCHMARKS).items():
        data = draw(rng, med, sig, passes, rounds, factors.get(name, 1.0))
        rows.append({"group": None, "name": name.split("::")[1], "fullname": name,
                     "params": None, "param": None,
                     "extra_info": {"refnlos_rounds_per_pass": [rounds] * passes,
                                    "refnlos_cache_state": "cached"},
                     "options": {},
                     "stats": {"min": float(data.min()), "max": float(data.max()),
                               "median": float(np.median(data)), "mean": float(data.mean()),
                               "rounds": int(data.size), "data": [float(x) for x in data],
                               "iterations": 1}})
    return {"machine_info": {"node": node, "cpu": {"brand_raw": "AMD EPYC"}},
            "commit_info": {"id": commit, "dirty": False, "time": "2026-12-25T00:00:00"},
            "benchmarks": rows, "datetime": "2026-12-25T00:00:00", "version": "5.2.3",
            "refnlos": {"commit": commit, "dirty": False, "backend": "llvm", "threads": 2,
                        "machine": {"node": node, "cpu": "AMD EPYC"}, "passes": []}}


def write_run(path, seed: int, **kw) -> Path:
    path = Path(path)
    path.write_text(json.dumps(run_dict(seed, **kw)))
    return path


#: Disturbance episodes along the sequence of passes of an interleaved session: a busy period
#: starts before a pass with probability P_START and goes on with probability P_STAY (about
#: 14 % of the passes are busy); in a busy pass each round is slowed ×1.2 … ×1.5 with
#: probability BUSY_SHARE. The CPU accounting of ``refnlos bench run`` marks a busy pass as
#: disturbed with probability P_DETECT, a quiet one with probability P_FALSE_ALARM.
P_START, P_STAY, BUSY_SHARE, BUSY = 0.08, 0.5, 0.5, (1.2, 1.5)
P_DETECT, P_FALSE_ALARM = 0.8, 0.05


def interleaved_pair(seed: int, *, passes: int = 4, rounds: int = 5, factors=None,
                     benchmarks=None, rerun_disturbed: bool = True):
    """(base, new) run files' contents of one interleaved session (pairs A B, B A, ...): the
    within-pass noise, pass offsets and outliers of :func:`draw`, and disturbance episodes
    that span consecutive passes of both sides (another engineer's job running for a while).
    ``factors`` {name: slowdown factor} plants changes in the new side.

    As ``refnlos bench continuous`` does (``rerun_disturbed``), a pair with a pass that the
    CPU accounting marked disturbed does not count: pairs are added until ``passes`` pairs are
    unmarked or ``2 × passes`` pairs ran; without, exactly ``passes`` pairs."""
    rng = np.random.default_rng(seed)
    factors = factors or {}
    benchmarks = benchmarks or BENCHMARKS
    busy, data = False, {s: {n: [] for n in benchmarks} for s in ("base", "new")}
    flags = {"base": [], "new": []}
    k = clean = 0
    while (clean if rerun_disturbed else k) < passes and k < 2 * passes:
        for side in (("base", "new") if k % 2 == 0 else ("new", "base")):
            busy = rng.random() < (P_STAY if busy else P_START)
            flags[side].append(bool(rng.random() < (P_DETECT if busy else P_FALSE_ALARM)))
            for name, (med, sig) in benchmarks.items():
                f = factors.get(name, 1.0) if side == "new" else 1.0
                t = med * f * np.exp(rng.normal(0.0, SIGMA_PASS)) * \
                    np.exp(rng.normal(0, sig, rounds))
                t *= np.where(rng.random(rounds) < P_OUTLIER, rng.uniform(*OUTLIER, rounds), 1.0)
                if busy:
                    t *= np.where(rng.random(rounds) < BUSY_SHARE, rng.uniform(*BUSY, rounds),
                                  1.0)
                data[side][name].append(t)
        clean += not (flags["base"][-1] or flags["new"][-1])
        k += 1
    runs = []
    for side in ("base", "new"):
        run = run_dict(0, passes=1, rounds=1, benchmarks=benchmarks)
        for row in run["benchmarks"]:
            d = np.concatenate(data[side][row["fullname"]])
            row["stats"].update(data=[float(x) for x in d], rounds=int(d.size),
                                median=float(np.median(d)), min=float(d.min()),
                                max=float(d.max()), mean=float(d.mean()))
            row["extra_info"]["refnlos_rounds_per_pass"] = [rounds] * k
            row["extra_info"]["refnlos_pass_disturbed"] = list(flags[side])
        run["refnlos"]["session"] = f"synthetic-{seed}"
        run["refnlos"]["passes"] = [{"index": j, "warmup": False, "disturbed": f,
                                     "others_cores": 0.9 if f else 0.05}
                                    for j, f in enumerate(flags[side])]
        runs.append(run)
    return runs[0], runs[1]

"""Fixed costs of a warm render (issue 17): wall time against engine time, side by side.

By hand, not part of make_results::

    python3 benchmarks/bench_fixed_costs.py [--baseline /path/to/other/checkout] [--rounds 5]

Each checkout (this one, and ``--baseline`` when given) runs in its own Python process with
``PYTHONPATH`` set to it; the processes alternate round by round so both see the same machine
load. In a process every configuration is rendered once to warm up (kernel compilation,
caches), then once per round. Reported per configuration: median wall and engine
(``metadata["elapsed_s"]``) time with the min–max spread over the rounds, the wall/engine
ratio and the paths traced. Scene: Flatland's fig6 Non-confocal Bunny (128 SPADs, bounces
3–11, Δt 3 mm); 10^4 paths. ``auto`` and ``rel_error`` only exist in this checkout (skipped
in a baseline without them). Also timed: ``import refnlos.imaging`` and a ``refnlos --help``
process, fresh interpreters.

Measured 2026-12-16 on the shared 2-core EPYC (load average 2.4–3.5; 7 rounds, median
[min–max], s; baseline = main 3e40b26, which lacks these changes), warm, fig6 Bunny 128 SPADs:

=================  ===================  ===================  ==========================
10^4 paths         main wall            this branch wall      this branch wall / engine
=================  ===================  ===================  ==========================
connect            1.494 [1.190–1.625]  0.203 [0.185–0.221]  1.16
deterministic      1.440 [1.110–1.704]  0.154 [0.144–0.163]  1.26
auto               —                    0.152 [0.145–0.161]  1.25
=================  ===================  ===================  ==========================

To 1 % (rel_error=0.01): connect 0.522 [0.244–0.672] s (16 384 paths), auto 0.127
[0.122–0.136] s (4 096 paths, the minimum of 4 batches): auto / connect = 0.24.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUNNY = str(ROOT / "scenes" / "flatland" / "article_scenes" / "fig6" / "Non-confocal setup.json")

CONFIGS = [
    ("connect 1e4", dict(estimator="connect", samples=10_000)),
    ("deterministic 1e4", dict(estimator="deterministic", samples=10_000)),
    ("auto 1e4", dict(estimator="auto", samples=10_000)),
    ("connect to 1%", dict(estimator="connect", samples=10 ** 6, rel_error=0.01)),
    ("auto to 1%", dict(estimator="auto", samples=10 ** 6, rel_error=0.01)),
]

WORKER = r"""
import json, sys, time, warnings
warnings.simplefilter("ignore")
import refnlos
from refnlos.scene import load_scene
from refnlos.options import Estimator
scene = load_scene(sys.argv[1])
configs = json.loads(sys.argv[2])
have_auto = "auto" in Estimator.values()
for line in sys.stdin:
    out = {}
    for name, kw in configs:
        if not have_auto and (kw.get("estimator") == "auto" or "rel_error" in kw):
            continue
        t = time.perf_counter()
        cap = refnlos.render(scene, seed=int(line), **kw)
        out[name] = [time.perf_counter() - t, cap.metadata["elapsed_s"], cap.samples]
    print(json.dumps(out), flush=True)
"""


def _spawn(checkout: Path):
    env = dict(os.environ, PYTHONPATH=str(checkout))
    return subprocess.Popen([sys.executable, "-c", WORKER, BUNNY, json.dumps(CONFIGS)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                            cwd=str(checkout), stderr=subprocess.DEVNULL)


def _ask(p, seed):
    p.stdin.write(f"{seed}\n")
    p.stdin.flush()
    return json.loads(p.stdout.readline())


def _fresh(checkout: Path, args, n=5):
    env = dict(os.environ, PYTHONPATH=str(checkout))
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        subprocess.run([sys.executable] + args, env=env, cwd=str(checkout), check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        ts.append(time.perf_counter() - t)
    return ts


def _fmt(v):
    return f"{statistics.median(v):.3f} [{min(v):.3f}–{max(v):.3f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout to compare")
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    sides = {"this": ROOT}
    if a.baseline is not None:
        sides["baseline"] = a.baseline.resolve()
    procs = {k: _spawn(v) for k, v in sides.items()}
    for k, p in procs.items():      # warm-up: compile, fill the caches
        _ask(p, 1000)
    res = {k: {} for k in sides}
    for r in range(a.rounds):
        for k, p in procs.items():
            for name, v in _ask(p, r).items():
                res[k].setdefault(name, []).append(v)
    for p in procs.values():
        p.stdin.close()
        p.wait()
    print(f"Bunny fig6 Non-confocal, warm, {a.rounds} rounds (median [min–max], seconds)")
    for k in sides:
        print(f"\n== {k}: {sides[k]}")
        for name, rows in res[k].items():
            wall = [x[0] for x in rows]
            eng = [x[1] for x in rows]
            ratio = [x[0] / x[1] for x in rows]
            print(f"{name:20s} wall {_fmt(wall)}  engine {_fmt(eng)}  wall/engine "
                  f"{statistics.median(ratio):.2f}  paths {int(statistics.median(x[2] for x in rows))}")
        imp = _fresh(sides[k], ["-c", "import refnlos.imaging"])
        cli = _fresh(sides[k], ["-m", "refnlos", "--help"])
        print(f"{'import refnlos.imaging':20s} {_fmt(imp)} (fresh process, incl. interpreter)")
        print(f"{'refnlos --help':20s} {_fmt(cli)} (fresh process)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The prepared device check of issue #17: the engine and the imaging on CUDA against LLVM.

On a machine with an NVIDIA GPU, from the checkout (a few minutes):

    python3 scripts/gpu_check.py -o "$OUT"

Checks (each a number against an independent expectation; the tolerances are stated in the
output):

- ``statistics``: Flatland's Line, bounces 3–5, ``connect``: per SPAD the steady H of
  ``SEEDS`` independent renders on each backend; z = Δmean / √(se₁² + se₂²) with |z| < 5 for
  every SPAD and |z| < 4 for their sum; the transient L2 between the two means within 1.5×
  the L2 their seed noise predicts.
- ``quadrature``: the bounce-3 quadrature (``deterministic``, Bunny, 64 SPADs; flatland and
  extruded) on both backends: no variance, so equal to float32 rounding (rel. L2 < 1e-4).
- ``throughput``: warm renders of 2^20 Line paths (connect, vicinity): paths/s and vertices/s
  per backend (median of ``ROUNDS``), recorded, not judged.
- ``imaging``: confocal phasor backprojection at 910 × 512 of the same capture on both
  backends: volumes equal to float32 rounding (rel. L2 < 1e-4) and reconstructions per second.

Writes ``gpu_check.json`` and ``gpu_check.md`` to the output folder; exit status 1 when a
check fails. Without a GPU, ``--backend llvm`` runs every check LLVM against LLVM (the test
suite does so with ``--quick``), so the script itself is tested where no GPU is lent.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SEEDS = 8
ROUNDS = 3
RESOLUTION = (910, 512)
EXTENT = (-1.78, 1.78, -1.0, 1.0)


def _line(n_spads=None):
    import refnlos

    sc = refnlos.load_scene("Line").with_capture(bounce_min=3, bounce_max=5)
    if n_spads:
        import dataclasses
        sc = dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=n_spads))
    return sc


def _bunny(n_spads):
    import dataclasses

    import refnlos

    sc = refnlos.load_scene("Bunny").with_capture(bounce_min=3, bounce_max=3)
    return dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=n_spads))


def check_statistics(backend, reference, quick):
    import refnlos

    sc = _line(16 if quick else None)
    n = 20_000 if quick else 1_000_000
    # independent seeds on the two sides (the same seed on both would trace nearly the same
    # paths: a test that cannot fail)
    A, B = (np.stack([refnlos.render(sc, samples=n, estimator="connect", seed=1000 * k + s,
                                     backend=b).H.astype(np.float64) for s in range(SEEDS)])
            for k, b in ((1, backend), (2, reference)))
    ma, mb = A.mean(0), B.mean(0)
    sa, sb = (X.std(0, ddof=1) / math.sqrt(SEEDS) for X in (A, B))
    se_a, se_b = (X.sum(-1).std(0, ddof=1) / math.sqrt(SEEDS) for X in (A, B))
    z = (ma.sum(-1) - mb.sum(-1)) / np.sqrt(se_a ** 2 + se_b ** 2)
    # the sum over SPADs (the SPADs of one render share its paths: correlated, so the
    # z of their sum is the joint test, not a mean of z²)
    ta, tb = A.sum((-2, -1)), B.sum((-2, -1))
    z_total = float((ta.mean() - tb.mean()) / math.sqrt((ta.var(ddof=1) + tb.var(ddof=1))
                                                        / SEEDS))
    l2 = float(np.linalg.norm(ma - mb) / np.linalg.norm(mb))
    noise = float(np.sqrt(np.sum(sa ** 2 + sb ** 2)) / np.linalg.norm(mb))
    ok = bool(np.all(np.abs(z) < 5) and abs(z_total) < 4 and l2 < 1.5 * noise)
    return dict(ok=ok, paths=n, seeds=SEEDS, n_spads=len(z), max_abs_z=float(np.abs(z).max()),
                z_total=z_total, transient_l2=l2, transient_noise_l2=noise,
                rule="|z| < 5 per SPAD and < 4 for their sum; transient L2 < 1.5 × noise")


def check_quadrature(backend, reference, quick):
    import refnlos
    from refnlos.transport import setup_cache

    sc = _bunny(16 if quick else 64)
    out = {}
    ok = True
    for extruded in (False, True):
        H = {}
        for b in (backend, reference):
            setup_cache.clear()
            H[b] = refnlos.render(sc, samples=1, estimator="deterministic", backend=b,
                                  extruded=extruded).H.astype(np.float64)
        l2 = float(np.linalg.norm(H[backend] - H[reference]) / np.linalg.norm(H[reference]))
        out["extruded" if extruded else "flatland"] = l2
        ok &= l2 < 1e-4
    return dict(ok=bool(ok), rel_l2=out, rule="rel. L2 < 1e-4 (float32 rounding)")


def check_throughput(backend, reference, quick):
    import refnlos

    sc = _line()
    n = 1 << (14 if quick else 20)
    out = {}
    for b in (backend, reference):
        for est in ("connect", "vicinity"):
            refnlos.render(sc, samples=n, estimator=est, backend=b, seed=1)   # warm-up
            walls, verts = [], 0
            for r in range(ROUNDS):
                t0 = time.perf_counter()
                cap = refnlos.render(sc, samples=n, estimator=est, backend=b, seed=2 + r)
                walls.append(time.perf_counter() - t0)
                verts = cap.metadata["vertices"]
            t = float(np.median(walls))
            out[f"{b}/{est}"] = dict(paths=n, wall_s=t, wall_runs=walls, paths_per_s=n / t,
                                     vertices_per_s=verts / t)
    return dict(ok=True, results=out, rule="recorded, not judged")


def check_imaging(backend, reference, quick):
    import refnlos

    sc = _line(16 if quick else None)
    cap = refnlos.render(sc, samples=2_000 if quick else 20_000, mode="confocal",
                         estimator="connect", seed=3)
    res = (91, 51) if quick else RESOLUTION
    vols, rates = {}, {}
    for b in (backend, reference):
        def once():
            return refnlos.reconstruct(cap, camera="confocal", filter="phasor",
                                       wavelength_m=0.03, sigma_m=0.03, resolution=res,
                                       extent=EXTENT, backend=b)
        once()                                                      # warm-up
        walls = []
        for _ in range(ROUNDS):
            t0 = time.perf_counter()
            rec = once()
            walls.append(time.perf_counter() - t0)
        vols[b] = np.asarray(rec.image, np.float64)
        rates[b] = dict(wall_s=float(np.median(walls)), wall_runs=walls,
                        per_second=1.0 / float(np.median(walls)))
    l2 = float(np.linalg.norm(vols[backend] - vols[reference]) / np.linalg.norm(vols[reference]))
    return dict(ok=bool(l2 < 1e-4), resolution=list(res), rel_l2=l2, rates=rates,
                rule="rel. L2 of the images < 1e-4 (float32 rounding)")


CHECKS = {"statistics": check_statistics, "quadrature": check_quadrature,
          "throughput": check_throughput, "imaging": check_imaging}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="cuda", help="backend under test (default cuda)")
    ap.add_argument("--reference", default="llvm", help="reference backend (default llvm)")
    ap.add_argument("-o", "--out", default=os.environ.get("OUT") or "gpu_check",
                    help="output folder (default $OUT, else ./gpu_check)")
    ap.add_argument("--quick", action="store_true", help="small sizes (a test of the script)")
    ap.add_argument("--only", action="append", choices=sorted(CHECKS),
                    help="run only this check (repeat)")
    a = ap.parse_args(argv)
    import refnlos
    from refnlos.runtime.backend import types

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    result = dict(backend=a.backend, reference=a.reference, quick=a.quick,
                  refnlos=getattr(refnlos, "__version__", "?"), checks={})
    try:
        types(a.backend)
        refnlos.render(_line(4), samples=100, backend=a.backend, estimator="connect")
    except Exception as exc:                        # noqa: BLE001 (reported, then exit 1)
        result["checks"]["backend"] = dict(ok=False, error=f"{type(exc).__name__}: {exc}")
    else:
        for name in a.only or list(CHECKS):
            t0 = time.perf_counter()
            try:
                r = CHECKS[name](a.backend, a.reference, a.quick)
            except Exception as exc:                # noqa: BLE001 (reported, then exit 1)
                r = dict(ok=False, error=f"{type(exc).__name__}: {exc}")
            r["seconds"] = time.perf_counter() - t0
            result["checks"][name] = r
            print(f"[{'PASS' if r['ok'] else 'FAIL'}] {name} ({r['seconds']:.1f} s)", flush=True)
    result["ok"] = all(c["ok"] for c in result["checks"].values())
    tmp = out / ".gpu_check.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, out / "gpu_check.json")
    lines = [f"# Device check: {a.backend} against {a.reference}\n",
             "| check | result | rule |", "|---|---|---|"]
    for name, r in result["checks"].items():
        lines.append(f"| {name} | {'pass' if r['ok'] else 'FAIL'} | {r.get('rule', '')} |")
    lines.append("\n```json\n" + json.dumps(result["checks"], indent=1) + "\n```\n")
    (out / "gpu_check.md").write_text("\n".join(lines))
    print(f"{'all checks pass' if result['ok'] else 'a check FAILED'}; {out / 'gpu_check.md'}")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())

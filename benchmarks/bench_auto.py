"""Accuracy per second of the default estimator (``auto``) against each single estimator, and
the paper's fig6 Bunny end to end (issue #17).

Error measure (issue #17's "rms steady error per SPAD"): with S_s = Σ_t H[s, t] the steady
signal of SPAD s, ``steady_rms = sqrt(mean_s (S_s − S_ref,s)²) / sqrt(mean_s S_ref,s²)`` (the
curves and the times to 1 % / 5 % use it); also recorded: the per-SPAD relative
``sqrt(mean_s ((S_s − S_ref,s) / S_ref,s)²)`` (what ``rel_error`` targets; dominated by the
darkest SPADs behind glass) and the transient relative L2 error of H. At each sample count the
estimators are timed interleaved (their order rotated every repeat), so their ratios are side
by side. Time: the wall time of a ``refnlos.render`` call on a new scene (the same scene and
sample count rendered once before, so the kernels are compiled, but every setup cache —
quadrature H, thinning pilot, occluder lists, direction cells, BVH, prepared scene, memory and
disk — emptied before each timed call: the set-up is computed, issue #32), fixed costs per
call included, median over the repeats.

References, independent of the estimator under test where one exists:

- Line, bounce 3: the analytic third bounce (validation.analytic.third_bounce).
- Bunny (128 SPADs), bounce 3: a long ``connect`` render (unbiased), REF_PATHS paths; its own
  error is estimated from two independent halves and reported.
- Glass circle + Line (dielectric, benchmarks._common.lens_scene), bounces 3–5: a long
  ``connect`` render likewise.

Each curve grows the sample count ×4 from N0 until the error is below STOP_ERROR or one render
takes longer than TIME_CAP_S; every point is SHORT_ROUNDS rounds (seeds) while one render takes
less than SHORT_S, else benchmarks._common.reps_for's; ``deterministic`` (bounce 3 only: its error does not depend on the
samples) and scenes where it does not apply are marked. Time to 1 % / 5 % is interpolated
log-log on each curve (benchmarks._common.interp_time_to).
"""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

import refnlos

from _common import (ROOT, SHORT_REPEATS, SHORT_S, SMOKE, interp_time_to, median, new_scene,
                     reps_for,
                     rel_l2, scene, shrink, size, spread, with_capture, with_spads)

TIME_CAP_S = size(3.0, 0.05)
#: Rounds per point while one render is short (< SHORT_S): "auto vs the best single estimator"
#: is the median of per-round ratios of interpolated times, and at 5 rounds its spread on the
#: glass scene, where auto and connect do the same work, was 1.04×–1.30× (scheduler noise).
#: (benchmarks._common's SHORT_REPEATS and SHORT_S: every suite uses the same rule)
SHORT_ROUNDS, SHORT_S = SHORT_REPEATS, SHORT_S
#: fig6 end to end: warm rounds (~1 s each) and fresh-process rounds (~2 s each, with and
#: without --rel-error); medians of 3 moved by ~20 % between two runs of the same code.
FIG6_ROUNDS, FIG6_CLI_ROUNDS = size(7, 1), size(5, 1)
N0 = size(1_000, 300)
N_MAX = size(1_000 * 4 ** 8, 1_200)
STOP_ERROR = 0.003
REF_PATHS = dict(bunny=size(2_000_000, 4_000), lenses=size(32_000_000, 4_000))
FIG6 = ROOT / "scenes" / "flatland" / "article_scenes" / "fig6" / "Non-confocal setup.json"


def steady_rms(H, ref) -> float:
    """rms over SPADs of the steady-signal error, relative to the rms steady signal:
    sqrt(mean_s (S_s − S_ref,s)²) / sqrt(mean_s S_ref,s²) (robust to SPADs that see almost
    nothing, which dominate a per-SPAD relative error behind glass)."""
    s = np.asarray(H, np.float64).reshape(-1, np.shape(H)[-1]).sum(-1)
    r = np.asarray(ref, np.float64).reshape(-1, np.shape(ref)[-1]).sum(-1)
    return float(np.sqrt(np.mean((s - r) ** 2) / max(np.mean(r ** 2), 1e-300)))


def steady_rel_rms(H, ref) -> float:
    """rms over SPADs of the per-SPAD relative steady error (SPADs with S_ref,s > 0): the
    quantity ``rel_error`` targets."""
    s = np.asarray(H, np.float64).reshape(-1, np.shape(H)[-1]).sum(-1)
    r = np.asarray(ref, np.float64).reshape(-1, np.shape(ref)[-1]).sum(-1)
    ok = r > 0
    return float(np.sqrt(np.mean(((s[ok] - r[ok]) / r[ok]) ** 2)))


def _line():
    return shrink(with_capture(scene("line"), bounce_min=3, bounce_max=3))


def _bunny():
    return shrink(with_capture(with_spads(scene("bunny"), 128), bounce_min=3, bounce_max=3),
                  n_spads=16)


def _lenses():
    # benchmarks._common.lens_scene: the Line seen through a glass circle (n = 1.5)
    return shrink(with_capture(scene("lens"), bounce_min=3, bounce_max=5))


_REF: dict = {}


def _reference(key, sc):
    """(reference H, its own steady_rms error estimate or 0 for an analytic one)."""
    if key in _REF:
        return _REF[key]
    if key == "line":
        from validation.analytic import third_bounce

        ref, err = third_bounce(sc), 0.0
    else:
        half = REF_PATHS[key] // 2
        a = refnlos.render(sc, samples=half, estimator="connect", seed=7001).H
        b = refnlos.render(sc, samples=half, estimator="connect", seed=7002).H
        ref = 0.5 * (a + b)
        # (a − b) / 2 has the same standard deviation as the reference (a + b) / 2: its steady
        # rms estimates the reference's own error
        err = steady_rms(0.5 * (a - b) + ref, ref)
    _REF[key] = (ref, err)
    return _REF[key]


SCENES = {"line": _line, "bunny": _bunny, "lenses": _lenses}
ESTIMATORS = ("auto", "connect", "deterministic", "vicinity")


@pytest.mark.parametrize("key", list(SCENES))
def test_auto_accuracy_vs_time(record, key):
    """One curve per estimator; at each sample count the estimators whose curve goes on are
    timed interleaved (rep-major), so the ratios between them are side by side."""
    sc = SCENES[key]()
    ests = [e for e in ESTIMATORS if not (e == "deterministic" and sc.capture.bounce_max != 3)]
    ref, ref_err = _reference(key, sc)
    curves = {e: dict(points=[], resolved=None, per_bounce=None, connection_probability=None)
              for e in ests}
    n = N0
    while n <= N_MAX:
        live = [e for e in ests if not curves[e].get("done")]
        if not live:
            break
        for e in live:                                   # warm-up at this very sample count
            first = refnlos.render(sc, samples=n, estimator=e, seed=999)
            curves[e]["resolved"] = first.metadata.get("estimator_used",
                                                       first.metadata.get("estimator"))
            curves[e]["per_bounce"] = first.metadata.get("estimator_per_bounce")
            # auto's connection thinning (refnlos.transport.thinning): 1 = every vertex
            curves[e]["connection_probability"] = first.metadata.get("connection_probability")
        last = max((curves[e]["points"][-1]["time_s"] for e in live if curves[e]["points"]),
                   default=None)
        runs = {e: dict(errs=[], rel=[], terrs=[], times=[], engine=[]) for e in live}
        rounds = SHORT_ROUNDS if (not SMOKE and (last is None or last < SHORT_S)) \
            else reps_for(last)
        for rep in range(rounds):
            # interleaved, the order rotated every repeat (the first of a round is not always
            # the same estimator)
            k = rep % len(live)
            for e in live[k:] + live[:k]:
                with new_scene():      # its set-up computed (no cache of an earlier render)
                    t0 = time.perf_counter()
                    cap = refnlos.render(sc, samples=n, estimator=e, seed=2000 + rep)
                    dt = time.perf_counter() - t0
                r = runs[e]
                r["times"].append(dt)
                r["engine"].append(float(cap.metadata.get("elapsed_s", float("nan"))))
                r["errs"].append(steady_rms(cap.H, ref))
                r["rel"].append(steady_rel_rms(cap.H, ref))
                r["terrs"].append(rel_l2(cap.H, ref))
        for e in live:
            r, c = runs[e], curves[e]
            c["points"].append(dict(samples=n, steady_rms=median(r["errs"]),
                                    steady_rel_rms=median(r["rel"]),
                                    transient_l2=median(r["terrs"]), time_s=median(r["times"]),
                                    time_spread=spread(r["times"]), engine_s=median(r["engine"]),
                                    errors=r["errs"], times=r["times"]))
            p = c["points"][-1]
            if (p["steady_rms"] < STOP_ERROR or p["time_s"] > TIME_CAP_S
                    or (c["resolved"] == "deterministic" and sc.capture.bounce_max == 3
                        and len(c["points"]) >= 3)):
                c["done"] = True   # (quadrature only: the error does not fall with samples)
        n *= 4
    out = {}
    for e, c in curves.items():
        e_ = [p["steady_rms"] for p in c["points"]]
        t_ = [p["time_s"] for p in c["points"]]
        out[e] = dict(resolved=c["resolved"], per_bounce=c["per_bounce"], points=c["points"],
                      connection_probability=c["connection_probability"],
                      time_to_1pct_s=interp_time_to(e_, t_, 0.01),
                      time_to_5pct_s=interp_time_to(e_, t_, 0.05))
    record.update(kind="auto_accuracy", scene=key, scene_name=sc.name, n_spads=sc.spads.count,
                  bounces=[sc.capture.bounce_min, sc.capture.bounce_max],
                  reference="analytic" if key == "line" else f"connect {REF_PATHS[key]} paths",
                  reference_steady_rms=ref_err, curves=out)
    assert all(np.isfinite(p["steady_rms"]) for c in out.values() for p in c["points"])
    pts = out["connect"]["points"]
    if not SMOKE and len(pts) >= 3:
        # unbiased: the error falls like N^-1/2 (×0.5 per ×4 samples, ± MC scatter)
        assert pts[-1]["steady_rms"] < 0.7 * pts[0]["steady_rms"]


# -- fig6 Bunny end to end -----------------------------------------------------------------------
def _fig6():
    sc = refnlos.load_scene(FIG6)
    if SMOKE:
        sc = dataclasses.replace(
            shrink(sc), reconstruction=dataclasses.replace(sc.reconstruction,
                                                           resolution=(91, 51)))
        sc = with_capture(sc, samples=2_000)
    return sc


def test_fig6_end_to_end(record):
    """The paper's fig6 non-confocal Bunny as configured (its samples, bounces 3–11, its
    910×512 phasor reconstruction) with the default estimator, as a new scene (every setup
    cache emptied: its set-up computed; kernels compiled) in one process, and as a fresh
    ``refnlos run`` process (Dr.Jit's kernel cache warm; refnlos's set-up cache off;
    refnlos's bytecode compiled, as an installed package has it), also with
    ``--rel-error 0.01``. Re-renders with the set-up cached (memory, or a disk cache filled by
    an earlier process) are recorded apart: a lookup, not a computation."""
    sc = _fig6()
    refnlos.reconstruct(refnlos.render(sc))           # warm-up (kernels compiled)
    walls, renders, engines, recons, cached = [], [], [], [], []
    for rep in range(FIG6_ROUNDS):
        with new_scene():          # every setup cache empty: the scene's set-up computed
            t0 = time.perf_counter()
            cap = refnlos.render(sc, seed=100 + rep)
            t1 = time.perf_counter()
            refnlos.reconstruct(cap)
            t2 = time.perf_counter()
        walls.append(t2 - t0)
        renders.append(t1 - t0)
        recons.append(t2 - t1)
        engines.append(float(cap.metadata.get("elapsed_s", float("nan"))))
        # the same scene again, its set-up (quadrature H, occluder lists) cached: a lookup
        t0 = time.perf_counter()
        refnlos.reconstruct(refnlos.render(sc, seed=100 + rep))
        cached.append(time.perf_counter() - t0)
    # the same with an accuracy target instead of the configured path count
    refnlos.render(sc, rel_error=0.01)                # warm-up
    tgt_walls, tgt_paths, tgt_est = [], [], []
    for rep in range(3 if not SMOKE else 1):
        with new_scene():
            t0 = time.perf_counter()
            c = refnlos.render(sc, seed=200 + rep, rel_error=0.01)
            refnlos.reconstruct(c)
            tgt_walls.append(time.perf_counter() - t0)
        tgt_paths.append(int(c.samples))
        tgt_est.append(float(c.metadata.get("rel_error_estimate", float("nan"))))
    cli, cli_tgt, cli_cold = [], [], None
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cfg = FIG6
    cli_cached = []
    with tempfile.TemporaryDirectory(prefix="refnlos-fig6-") as d:
        # The timed processes run with the set-up cache off (each computes its scene's set-up:
        # a new scene); one pass with a private cache on disk (refnlos.runtime.disk_cache),
        # filled by its first process, is the labelled "cached: lookup" row.
        env["REFNLOS_SETUP_CACHE_DIR"] = "off"
        cache_dir = str(Path(d) / "setup-cache")
        if SMOKE:
            cfg = Path(d) / "fig6.toml"
            from refnlos.scene.toml_io import dumps_toml

            cfg.write_text(dumps_toml(sc), encoding="utf-8")

        def run(rep, *extra, cache=None):
            t0 = time.perf_counter()
            e = env if cache is None else dict(env, REFNLOS_SETUP_CACHE_DIR=cache)
            p = subprocess.run([sys.executable, "-m", "refnlos", "run", str(cfg), "-o",
                                str(Path(d) / f"run{rep}"), *extra], capture_output=True,
                               text=True, env=e, cwd=d, timeout=600)
            assert p.returncode == 0, p.stderr[-2000:]
            return time.perf_counter() - t0

        cli_cold = run("cold")
        # Bytecode: an installed refnlos has its .pyc files (pip compiles them); this
        # machine's environment sets PYTHONDONTWRITEBYTECODE, so a checkout's processes
        # compile every module again (~0.2 s). One run as the environment is, then the
        # package compiled in place (its __pycache__ folders, git-ignored), as pip does.
        # (Not PYTHONPYCACHEPREFIX: that moves every package's cache, NumPy's included,
        # and the processes then compiled all of them: 3.2 -> 6.6 s.)
        cli_src = run("src")
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "refnlos")],
                       check=True, env=env, capture_output=True, timeout=600)
        for rep in range(FIG6_CLI_ROUNDS):
            cli.append(run(rep))
            cli_tgt.append(run(f"t{rep}", "--rel-error", "0.01"))
        run("fill", cache=cache_dir)       # fills the private cache
        for rep in range(FIG6_CLI_ROUNDS):
            cli_cached.append(run(f"c{rep}", cache=cache_dir))
    record.update(kind="fig6_e2e", scene=sc.name, estimator=cap.metadata.get("estimator"),
                  estimator_used=cap.metadata.get("estimator_used"),
                  samples=int(cap.samples), resolution=list(sc.reconstruction.resolution),
                  wall_s=median(walls), wall_spread=spread(walls), render_s=median(renders),
                  engine_s=median(engines), reconstruct_s=median(recons),
                  cache_state="new scene: every setup cache emptied before each timed "
                              "round; REFNLOS_SETUP_CACHE_DIR=off for the timed processes",
                  cached_wall_s=median(cached), cached_walls=cached,
                  cli_cached_s=median(cli_cached), cli_cached_runs=cli_cached,
                  cli_s=median(cli), cli_spread=spread(cli), walls=walls, cli_runs=cli,
                  cli_setup_cache_cold_s=cli_cold, cli_no_bytecode_s=cli_src,
                  cli_rel_error_s=median(cli_tgt),
                  cli_rel_error_spread=spread(cli_tgt), cli_rel_error_runs=cli_tgt,
                  rel_error_target=0.01, rel_error_wall_s=median(tgt_walls),
                  rel_error_walls=tgt_walls, rel_error_paths=tgt_paths,
                  rel_error_estimates=tgt_est)
    assert np.isfinite(record["wall_s"])

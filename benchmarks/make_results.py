#!/usr/bin/env python3
"""Regenerate benchmarks/RESULTS.md (tables + PNG plots) from one run of the benchmark suites.

Usage (serialised with the other heavy jobs on a shared machine)::

    flock /tmp/refnlos-heavy.lock python3 benchmarks/make_results.py

It runs ``pytest benchmarks --benchmark-json=benchmarks/results/benchmark.json`` with
``REFNLOS_BENCH_RECORD=benchmarks/results/records.json`` (every suite records its medians and raw
runs there, see ``benchmarks/conftest.py``), then writes ``RESULTS.md`` and the figures next to
it. Options: ``--out DIR`` (default ``benchmarks/``), ``--smoke`` (tiny sizes,
``--benchmark-disable``: a check that everything runs, numbers meaningless), ``--records FILE``
(skip the run and rebuild the report from an existing records file), ``-k EXPR`` (pytest
selection).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import statistics
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

TARGETS = dict(mitransient=100.0, recon_small=50.0, recon_large=20.0, specialise=1.3,
               vertices_line=50e6, vertices_bunny=20e6,
               # issue #17: default (auto) vs plain connect to 1 % on the Bunny's third bounce,
               # auto vs the best single estimator, fig6 end to end warm / as a CLI process,
               # a warm default render's wall time over its engine time
               auto_vs_connect=0.25, auto_vs_best=1.10, fig6_warm_s=1.0, fig6_cli_s=2.0,
               wall_over_engine=1.5)


def _vertex_rate(K, key):
    """Vicinity / single / 2 threads vertices/s of a throughput scene (None if absent)."""
    for r in K.get("throughput", []):
        if (r["key"], r["estimator"], r["mode"], r["threads"]) == (key, "vicinity", "single", 2):
            return r["vertices_per_s"]
    return None


# -- running ----------------------------------------------------------------------------------
def run_suites(out: Path, smoke: bool, k: str | None) -> tuple[Path, float, str]:
    res = out / "results"
    res.mkdir(parents=True, exist_ok=True)
    records = res / "records.json"
    if records.exists():
        records.unlink()
    # no benchmark reads a result from refnlos's set-up cache on disk (issue #32); the rows
    # that time a cached re-render on purpose pass their own cache folder and say so
    env = dict(os.environ, REFNLOS_BENCH_RECORD=str(records), REFNLOS_SETUP_CACHE_DIR="off")
    cmd = [sys.executable, "-m", "pytest", str(HERE), "-q", "-p", "no:cacheprovider",
           "-W", "ignore::DeprecationWarning"]
    if smoke:
        env["REFNLOS_BENCH_SMOKE"] = "1"
        cmd.append("--benchmark-disable")
    else:
        env.pop("REFNLOS_BENCH_SMOKE", None)
        cmd += [f"--benchmark-json={res / 'benchmark.json'}", "--benchmark-sort=name",
                "--benchmark-columns=median,rounds"]
    if k:
        cmd += ["-k", k]
    import threading
    loads, stop = [], threading.Event()

    def sample_load():
        while not stop.wait(5.0):
            loads.append(os.getloadavg()[0])

    th = threading.Thread(target=sample_load, daemon=True)
    th.start()
    t0 = time.perf_counter()
    log = res / "pytest.log"
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=str(ROOT), env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    dt = time.perf_counter() - t0
    stop.set()
    text = log.read_text()
    tail = text[-4000:]
    print(tail)
    if not records.exists():
        raise SystemExit(f"benchmark run wrote no records (rc {rc})")
    (res / "load.json").write_text(json.dumps(loads))
    return records, dt, tail if rc != 0 else ""


# -- environment ------------------------------------------------------------------------------
def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    ram = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                ram = int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return dict(cpu=cpu, logical_cpus=os.cpu_count(), usable_cpus=usable, ram_bytes=ram,
                os=f"{platform.system()} {platform.release()}", python=platform.python_version())


def versions() -> dict:
    import importlib.metadata as md
    out = {}
    for name in ("refnlos", "drjit", "mitsuba", "mitransient", "y-tal", "numpy", "scipy",
                 "pytest-benchmark"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "not installed"
    return out


def backend_info() -> dict:
    info = {}
    try:
        from refnlos.runtime.backend import configure_llvm, drjit
        info["libllvm"] = configure_llvm()
        info["drjit_default_threads"] = int(drjit().thread_count())
    except Exception as exc:   # pragma: no cover
        info["error"] = repr(exc)
    info["backend"] = os.environ.get("REFNLOS_BACKEND", "llvm")
    return info


def git_state(allow_dirty: bool = True) -> str:
    """``git <sha>`` of the measured code (``+ uncommitted changes`` when dirty and
    ``allow_dirty``; SystemExit on a dirty tree otherwise), see validation/provenance.py."""
    sys.path.insert(0, str(ROOT))
    from validation import provenance as P

    return P.require_clean("benchmarks/RESULTS.md", allow_dirty=allow_dirty)


# -- formatting -------------------------------------------------------------------------------
def fmt(x, unit="", digits=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if isinstance(x, str):
        return x
    a = abs(x)
    if a != 0 and (a >= 1e5 or a < 1e-3):
        s = f"{x:.{digits - 1}e}"
    elif a >= 100:
        s = f"{x:,.0f}"
    else:
        s = f"{x:.{digits}g}"
    return s + unit


def fmt_s(x):
    if x is None:
        return "—"
    if x < 1e-3:
        return f"{x * 1e6:.0f} µs"
    if x < 1:
        return f"{x * 1e3:.3g} ms"
    return f"{x:.3g} s"


def fmt_bytes(b):
    if b is None:
        return "—"
    for unit, f in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(b) >= f:
            return f"{b / f:.3g} {unit}"
    return f"{b:.0f} B"


def ratio(x):
    return "—" if x is None else f"{x:.3g}×"


def _is_bimodal(runs, gap=2.0):
    v = sorted(float(x) for x in (runs or []) if x is not None and x > 0)
    return any(b > gap * a for a, b in zip(v[:-1], v[1:]))


def _runs_spread(runs):
    v = [float(x) for x in (runs or []) if x is not None]
    return (min(v), max(v)) if len(v) >= 2 else None


def with_spread(text, runs=None, lohi=None, f=None):
    """``text`` followed by the [min–max] of the runs behind it (every median in the report
    carries its spread; runs from the records, or an explicit (lo, hi))."""
    lohi = lohi or _runs_spread(runs)
    if not lohi:
        return text
    f = f or (lambda x: f"{x:.3g}")
    return f"{text} [{f(lohi[0])}–{f(lohi[1])}]"


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


# -- report -----------------------------------------------------------------------------------
def by_kind(records):
    d = {}
    for r in records:
        d.setdefault(r.get("kind", "?"), []).append(r)
    return d


# ---- the default estimator (bench_auto.py) ----------------------------------------------------
AUTO_SCENES = (("line", "Line, bounce 3, 64 SPADs, vs analytic"),
               ("bunny", "Bunny, bounce 3, 128 SPADs, vs long connect"),
               ("lenses", "Glass circle + Line (dielectric), bounces 3–5, vs long connect"))


def median_int(xs):
    xs = sorted(int(x) for x in xs)
    return xs[len(xs) // 2] if xs else 0


def _auto_by_scene(K):
    out = {}
    for r in K.get("auto_accuracy", []):
        out[r["scene"]] = {e: dict(c, estimator=e, reference_steady_rms=r["reference_steady_rms"])
                           for e, c in r["curves"].items()}
    return out


def _auto_best_single(curves, level):
    """(estimator, time to level) of the fastest single estimator of one scene (None if none
    reached it)."""
    best = None
    for est, r in curves.items():
        if est == "auto":
            continue
        t = r.get(f"time_to_{level}pct_s")
        if t and (best is None or t < best[1]):
            best = (est, t)
    return best


def _paired_ratios(curve_a, curve_b, level):
    """Per-round ratios of the interpolated times to ``level`` % of two curves measured in the
    same rounds (bench_auto times the estimators interleaved, their order rotated every round):
    round r's time of each point gives round r's curve; its time to the level is interpolated
    on the (median) errors. Returns the list of ratios a / b (rounds where both reach it)."""
    from _common import interp_time_to

    out = []

    def upto(points):
        # the points the interpolation reads: up to the first one at or below the level (the
        # later, longer points have fewer rounds and would cut the rounds of the short ones)
        i = next((j for j, p in enumerate(points) if p["steady_rms"] <= level / 100), None)
        return points if i is None else points[:i + 1]

    pa, pb = upto(curve_a["points"]), upto(curve_b["points"])
    if not pa or not pb:
        return out
    n = min(min(len(p["times"]) for p in pa), min(len(p["times"]) for p in pb))
    for r in range(n):
        ta = interp_time_to([p["steady_rms"] for p in pa], [p["times"][r] for p in pa],
                            level / 100)
        tb = interp_time_to([p["steady_rms"] for p in pb], [p["times"][r] for p in pb],
                            level / 100)
        if ta and tb:
            out.append(ta / tb)
    return out


def _share(p: float) -> str:
    """auto's connection probability as a fraction (1/32) or a decimal (0.0884)."""
    inv = 1.0 / p
    return f"1/{round(inv)}" if abs(inv - round(inv)) < 1e-9 else f"{p:.3g}"


def _auto_worst(K):
    """(median per-round ratio, scene key, level %, best single estimator, per-round ratios,
    ratio of the medians) of the scene and level where auto is slowest against the fastest
    single estimator; None without auto curves."""
    S = _auto_by_scene(K)
    worst = None
    for key, _ in AUTO_SCENES:
        c = S.get(key, {})
        if "auto" not in c:
            continue
        for lvl in (5, 1):
            best = _auto_best_single(c, lvl)
            ta = c["auto"].get(f"time_to_{lvl}pct_s")
            if best and ta:
                # side by side: the median of the per-round ratios (the ratio of the two
                # medians alongside; at a few ms per render the rounds are bimodal)
                pr = _paired_ratios(c["auto"], c[best[0]], lvl)
                q = float(statistics.median(pr)) if pr else ta / best[1]
                if worst is None or q > worst[0]:
                    worst = (q, key, lvl, best[0], pr, ta / best[1])
    return worst


def _auto_headline(K):
    rows = []
    S = _auto_by_scene(K)
    b = S.get("bunny", {})
    if "auto" in b and "connect" in b:
        ta, tc = b["auto"].get("time_to_1pct_s"), b["connect"].get("time_to_1pct_s")
        r = ta / tc if (ta and tc) else None
        rows.append(["default (auto) vs plain connect, Bunny bounce 3 (128 SPADs) to 1 % "
                     "steady rms", f"≤ {TARGETS['auto_vs_connect']}×",
                     f"{r:.3g}× ({fmt_s(ta)} vs {fmt_s(tc)})" if r else
                     f"auto {fmt_s(ta) if ta else 'not reached'}, connect "
                     f"{fmt_s(tc) if tc else 'not reached'}",
                     _ok(1 / r, 1 / TARGETS["auto_vs_connect"]) if r else "—"])
    worst = _auto_worst(K)
    if worst:
        q, key, lvl, best, pr, qm = worst
        rows.append(["default (auto) vs the best single estimator, time to 5 % / 1 % (worst "
                     "scene; median of the per-round ratios)", f"≤ {TARGETS['auto_vs_best']}×",
                     f"{q:.3g}×" + (f" [{min(pr):.3g}×–{max(pr):.3g}×]" if pr else "")
                     + f" ({key}, {lvl} %, best: {best}; ratio of the medians {qm:.3g}×)",
                     _ok(1 / q, 1 / TARGETS["auto_vs_best"])])
    for r in K.get("fig6_e2e", []):
        rows.append(["fig6 Bunny end to end (render + 910×512), new scene (setup caches "
                     "emptied; kernels compiled)", f"≤ {TARGETS['fig6_warm_s']:g} s",
                     with_spread(fmt_s(r["wall_s"]), r.get("walls"), f=fmt_s),
                     _ok(1 / r["wall_s"], 1 / TARGETS["fig6_warm_s"])])
        rows.append(["fig6 Bunny end to end, fresh `refnlos run` process, set-up cache off",
                     f"≤ {TARGETS['fig6_cli_s']:g} s",
                     with_spread(fmt_s(r["cli_s"]), r.get("cli_runs"), f=fmt_s),
                     _ok(1 / r["cli_s"], 1 / TARGETS["fig6_cli_s"])])
        if r.get("cached_wall_s"):
            rows.append(["fig6 re-render of the same scene, set-up cached in memory "
                         "(*cached: lookup*, not a computation)", "(no target)",
                         with_spread(fmt_s(r["cached_wall_s"]), r.get("cached_walls"),
                                     f=fmt_s), ""])
        if r.get("cli_cached_s"):
            rows.append(["fig6 fresh `refnlos run`, set-up cache on disk filled by an earlier "
                         "process (*cached: lookup*)", "(no target)",
                         with_spread(fmt_s(r["cli_cached_s"]), r.get("cli_cached_runs"),
                                     f=fmt_s), ""])
        if r.get("cli_rel_error_s"):
            rows.append(["fig6 Bunny end to end with `--rel-error 0.01`, fresh `refnlos run` "
                         "process", f"≤ {TARGETS['fig6_cli_s']:g} s",
                         with_spread(fmt_s(r["cli_rel_error_s"]), r.get("cli_rel_error_runs"),
                                     f=fmt_s), _ok(1 / r["cli_rel_error_s"],
                                                   1 / TARGETS["fig6_cli_s"])])
        if r.get("rel_error_wall_s"):
            rows.append(["fig6 Bunny end to end with `rel_error=0.01` (render + 910×512), new "
                         "scene",
                         f"≤ {TARGETS['fig6_warm_s']:g} s",
                         with_spread(fmt_s(r["rel_error_wall_s"]), r.get("rel_error_walls"),
                                     f=fmt_s) + f" ({median_int(r['rel_error_paths']):,} paths)",
                         _ok(1 / r["rel_error_wall_s"], 1 / TARGETS["fig6_warm_s"])])
        q = r["render_s"] / r["engine_s"] if r.get("engine_s") else None
        if q:
            rows.append(["fig6 warm default render: wall time / engine time",
                         f"≤ {TARGETS['wall_over_engine']}×", f"{q:.3g}×",
                         _ok(1 / q, 1 / TARGETS["wall_over_engine"])])
    return rows


def auto_section(K) -> list:
    S = _auto_by_scene(K)
    if not S and not K.get("fig6_e2e"):
        return []
    md = ["## Accuracy per second of the default estimator (auto)\n"]
    md.append("`benchmarks/bench_auto.py`. Error (*steady rms*): the rms over SPADs of the "
              "error of the steady (time-summed) signal per SPAD, relative to the rms steady "
              "signal, against the reference named per scene (its own error, estimated from two "
              "independent halves, in the last column); *per-SPAD relative*: the rms of each "
              "SPAD's relative steady error (what `rel_error` targets; dominated by the darkest "
              "SPADs). Time: the wall time of a `render()` call on a new scene (scene and sample "
              "count rendered once before, so the kernels are compiled, but every setup cache — "
              "quadrature H, thinning pilot, occluder lists, direction cells, BVH, prepared "
              "scene, memory and disk — emptied before each timed call; everything else "
              "per call included), median over the seeds [min–max] (11 seeds while a render "
              "takes < 0.5 s, then 3); at each sample count the "
              "estimators are timed interleaved, their order rotated every repeat (side by side). Samples ×4 per step from 1 000 "
              "until the steady rms is < 0.3 % or a render takes > 3 s. `auto` resolves per bounce "
              "order (column *resolved*: the engine estimator, and which orders the quadrature "
              "covers).\n")
    md.append("![auto accuracy vs time](auto_accuracy.png)\n")
    rows = []
    for key, title in AUTO_SCENES:
        c = S.get(key, {})
        for est in ("auto", "connect", "deterministic", "vicinity"):
            r = c.get(est)
            if r is None:
                continue
            pts = r["points"]
            pb = r.get("per_bounce") or {}
            res = r.get("resolved", est)
            if pb and len(set(pb.values())) > 1:
                res += " (" + ", ".join(f"{k}: {v}" for k, v in sorted(pb.items(), key=lambda kv: int(kv[0]))
                                        if v != "connect") + "; rest connect)"
            elif pb:
                res += f" (bounce{'s' if len(pb) > 1 else ''} {', '.join(sorted(pb, key=int))})"
            cp = r.get("connection_probability")
            if cp is not None and cp < 1:
                res += f"; connecting {_share(cp)} of the vertices"
            t5, t1 = r.get("time_to_5pct_s"), r.get("time_to_1pct_s")
            rows.append([title if est == "auto" else "", est, res,
                         f"{pts[0]['samples']:,} … {pts[-1]['samples']:,}",
                         with_spread(f"{pts[-1]['steady_rms']:.3g}", pts[-1].get("errors")),
                         f"{pts[-1]['steady_rel_rms']:.3g}", f"{pts[-1]['transient_l2']:.3g}",
                         with_spread(fmt_s(pts[-1]["time_s"]), pts[-1].get("times"), f=fmt_s),
                         fmt_s(t5) if t5 else "not reached", fmt_s(t1) if t1 else "not reached",
                         f"{r.get('reference_steady_rms', 0):.2g}"])
    if rows:
        md.append(table(["scene", "estimator", "resolved", "paths", "last steady rms",
                         "last per-SPAD relative", "last transient L2", "last time", "time to 5 %", "time to 1 %",
                         "reference's error"], rows))
        md.append("")
    for r in K.get("fig6_e2e", []):
        md.append(f"**fig6 Bunny end to end** ({r['scene']}, its configuration: {r['samples']:,} "
                  f"paths, bounces 3–11, {r['resolution'][0]}×{r['resolution'][1]} phasor; "
                  f"estimator `{r.get('estimator')}` → `{r.get('estimator_used') or r.get('estimator')}`): a new scene in one process "
                  "(every setup cache emptied, kernels compiled) "
                  f"{with_spread(fmt_s(r['wall_s']), r.get('walls'), f=fmt_s)} (render "
                  f"{fmt_s(r['render_s'])} of which engine {fmt_s(r['engine_s'])}, reconstruction "
                  f"{fmt_s(r['reconstruct_s'])}); as a fresh `refnlos run` process (Dr.Jit's "
                  f"kernel cache warm, refnlos's set-up cache off, refnlos's bytecode "
                  f"compiled as `pip install` leaves it) "
                  f"{with_spread(fmt_s(r['cli_s']), r.get('cli_runs'), f=fmt_s)}" + (
                      f" ({fmt_s(r['cli_no_bytecode_s'])} without the bytecode: this "
                      "machine's environment sets PYTHONDONTWRITEBYTECODE, so a checkout "
                      "compiles every module in every process)"
                      if r.get("cli_no_bytecode_s") else "") + (
                      f", {fmt_s(r['cli_setup_cache_cold_s'])} for the first process" if
                      r.get("cli_setup_cache_cold_s") else "") + (
                      f"; *cached: lookup* (a disk cache filled by an earlier process, not a "
                      f"computation) {fmt_s(r['cli_cached_s'])}" if r.get("cli_cached_s")
                      else "") + (
                      f"; with `--rel-error 0.01` "
                      f"{with_spread(fmt_s(r['cli_rel_error_s']), r.get('cli_rel_error_runs'), f=fmt_s)}"
                      if r.get("cli_rel_error_s") else "") + "." + (
                      f" With `rel_error=0.01` instead of the configured path count (the render "
                      f"stops at an estimated 1 % per-SPAD steady standard error): "
                      f"{with_spread(fmt_s(r['rel_error_wall_s']), r.get('rel_error_walls'), f=fmt_s)}"
                      f" end to end, {median_int(r['rel_error_paths']):,} paths."
                      if r.get("rel_error_wall_s") else "") + "\n")
    return md


def plot_auto(K, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    S = _auto_by_scene(K)
    keys = [k for k, _ in AUTO_SCENES if k in S]
    if not keys:
        return
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 4.0), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for est, r in sorted(S[key].items()):
            t = [p["time_s"] for p in r["points"]]
            e = [p["steady_rms"] for p in r["points"]]
            ax.loglog(t, e, "o-", ms=4, label=est, lw=2.2 if est == "auto" else 1.2)
        for lvl in (0.05, 0.01):
            ax.axhline(lvl, color="grey", lw=0.6, ls=":")
        ax.set_title(dict(AUTO_SCENES)[key], fontsize=9)
        ax.set_xlabel("warm wall time per render (s)")
        ax.set_ylabel("steady rms error per SPAD")
        ax.grid(True, which="both", alpha=0.2)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_accuracy(acc, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, ax = plt.subplots(figsize=(7, 4.6))
    anchor = None
    for r in acc:
        t = [p["time_s"] for p in r["points"]]
        e = [p["error"] for p in r["points"]]
        ax.loglog(t, e, "o-", label=r["label"], ms=4)
        if r["estimator"] == "connect" and t:
            anchor = (t[0], e[0])
    if anchor:
        tt = np.geomspace(anchor[0], anchor[0] * 1e4, 10)
        ax.loglog(tt, anchor[1] * (tt / anchor[0]) ** -0.5, "k--", lw=1,
                  label=r"$\propto t^{-1/2}$ ($N^{-1/2}$)")
    for lvl in (0.05, 0.01):
        ax.axhline(lvl, color="grey", lw=0.6, ls=":")
    ax.set_xlabel("wall-clock time per render (s)")
    ax.set_ylabel("relative L2 error of H")
    ax.set_title("Line, bounce 3, 64 SPADs × 3333 bins vs analytic")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_throughput(thr, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    sel = [r for r in thr if r["threads"] == 2]
    scenes = list(dict.fromkeys(r["scene"] for r in sel))
    combos = [(e, m) for e in ("connect", "vicinity") for m in ("single", "confocal",
                                                                "exhaustive")]
    fig, ax = plt.subplots(figsize=(9, 4.4))
    w = 0.8 / len(combos)
    for i, (e, m) in enumerate(combos):
        vals = []
        for s in scenes:
            r = [x for x in sel if x["scene"] == s and x["estimator"] == e and x["mode"] == m]
            vals.append(r[0]["paths_per_s"] if r else np.nan)
        ax.bar(np.arange(len(scenes)) + (i - len(combos) / 2 + 0.5) * w, vals, w,
               label=f"{e}, {m}")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(scenes)))
    ax.set_xticklabels(scenes, fontsize=8, rotation=10)
    ax.set_ylabel("light paths / s (2 threads)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, axis="y", which="both", alpha=0.2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_mitransient(m, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    c = m["curves"]
    quantities = ["steady"] + (["transient"] if "refnlos_transient" in c else [])
    fig, axes = plt.subplots(1, len(quantities), figsize=(5.2 * len(quantities), 4.2),
                             squeeze=False)
    for ax, q in zip(axes[0], quantities):
        series = [("refnlos default (auto), new scene", c[f"refnlos_{q}"], "o-")]
        if f"refnlos_{q}_cached" in c:   # a lookup, drawn apart (grey, dotted)
            series.append(("refnlos auto, cached: lookup (not a computation)",
                           c[f"refnlos_{q}_cached"], "D:"))
        if f"refnlos_{q}_connect" in c:
            series.append(("refnlos connect", c[f"refnlos_{q}_connect"], "^-"))
        series.append(("mitransient", c["mitransient"], "s-"))
        for who, pts, style in series:
            pts = [p for p in pts if p.get(f"{q}_error") is not None]
            ax.loglog([p["time_s"] for p in pts], [max(p[f"{q}_error"], 1e-5) for p in pts],
                      style, label=who, ms=4)
        for lvl in (0.05, 0.01):
            ax.axhline(lvl, color="grey", lw=0.6, ls=":")
        ax.set_xlabel("wall-clock time per call (s)")
        ax.set_ylabel("relative L2 error")
        ax.set_title(f"{q} H, {m.get('scene', 'Line')} extruded to 3D", fontsize=9)
        ax.grid(True, which="both", alpha=0.2)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


_PHASE_NAMES = (("prepare", "prepare"), ("bvh", "BVH"), ("shadow_tables", "shadow tables"),
                ("direction_cells", "direction cells"), ("quadrature", "quadrature"),
                ("trace", "trace and rest"))


def plot_scaling(rec, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = rec["rows"]
    n = [r["n_segments"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for key, name in _PHASE_NAMES:
        v = [max(r[key + "_s"], 1e-5) for r in rows]
        ax.loglog(n, v, "o-", ms=3, label=name)
    ax.loglog(n, [r["setup_s"] for r in rows], "k-", lw=2,
              label=f"set-up (slope {rec['setup_slope']:.2f})")
    ax.set_xlabel("segments N")
    ax.set_ylabel("seconds per render (new scene)")
    ax.set_title(f"new-scene cost per phase, {rec['paths']:,} paths, 64 SPADs", fontsize=9)
    ax.grid(True, which="both", alpha=0.2)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def new_scene_section(K, out) -> list:
    """Issue #32: the set-up of a new scene against N, and the workloads' throughput."""
    md = []
    sc = (K.get("setup_scaling") or [None])[0]
    wl = K.get("workload", [])
    if not (sc or wl):
        return md
    md.append("## New scenes: set-up against N, and the workloads\n")
    if sc:
        md.append(f"`benchmarks/bench_scaling.py`: {sc['what']}; {sc['paths']:,} paths; "
                  f"{sc['cache_state']}. Median of {sc['rounds']} scenes per N (each a new "
                  "random scene). Phases are timed by wrapping the engine's functions (nested "
                  "time counted once); *trace and rest* is the rest of the render (its paths, H, the "
                  "kernel's set-up). The shadow tables "
                  "and direction cells are switched off past their size guards (the render "
                  "then uses BVH shadow rays and BVH traversal).\n")
        rows = []
        for r in sc["rows"]:
            rows.append([f"{r['n_segments']:,}"] + [fmt_s(r[k + "_s"]) for k, _ in _PHASE_NAMES]
                        + [fmt_s(r["setup_s"]), fmt_s(r["total_s"]),
                           f"{r['setup_s'] / r['trace_s']:.2g}" if r["trace_s"] > 0 else "—"])
        md.append(table(["N"] + [n for _, n in _PHASE_NAMES] +
                        ["set-up", "render", "set-up / trace"], rows))
        md.append(f"\nLog-log slope of the set-up time in N: **{sc['setup_slope']:.2f}** "
                  f"(target ≤ 1.2); over N ≥ 1000 only: {_slope(sc['rows'], 1000):.2f}.\n")
        try:
            plot_scaling(sc, out / "scaling.png")
            md.append("![set-up scaling](scaling.png)\n")
        except Exception as e:  # a plot must not lose the report
            md.append(f"(plot failed: {e})\n")
    if wl:
        md.append("`benchmarks/bench_workloads.py`: each workload as its own `refnlos` "
                  "process, refnlos's set-up cache off, a new output folder and an empty "
                  "render cache (every scene new); Dr.Jit's kernel cache warm from one untimed "
                  "run on other scenes; peak memory = the process's peak resident set.\n")
        md.append(table(["workload", "what", "items", "wall (median [min–max])", "per second",
                         "peak RSS"],
                        [[w["workload"], w["what"], f"{w['count']} {w['items']}",
                          with_spread(fmt_s(w["wall_s"]), w.get("walls"), f=fmt_s),
                          f"{w['per_second']:.3g} {w['items']}/s",
                          f"{w['peak_rss_mib']:.0f} MiB"] for w in wl]))
        md.append("\nThe studio's edit → image latency on the Bunny (each edit moves it: a new "
                  "scene) is measured in a browser by `benchmarks/bench_studio.py`; its "
                  "figures are in `docs/studio/README.md`.\n")
    return md


def _slope(rows, n_min):
    import numpy as np
    r = [x for x in rows if x["n_segments"] >= n_min]
    if len(r) < 2:
        return float("nan")
    return float(np.polyfit(np.log([x["n_segments"] for x in r]),
                            np.log([max(x["setup_s"], 1e-6) for x in r]), 1)[0])


def plot_imaging_memory(mi, rates, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    rows = mi["rows"] if mi else []
    if rows:
        v = np.array([r["voxels"] for r in rows], float)
        m = np.array([r["peak_delta"] for r in rows], float) / 2**20
        axes[0].plot(v, m, "o", label="measured")
        vv = np.linspace(0, v.max(), 20)
        axes[0].plot(vv, (mi["bytes_per_voxel"] * vv + mi["intercept_bytes"]) / 2**20, "--",
                     label=f"fit: {mi['bytes_per_voxel']:.0f} B/voxel")
        axes[0].set_xlabel("voxels")
        axes[0].set_ylabel("peak RSS growth (MiB)")
        axes[0].set_title("imaging memory (confocal + phasor)", fontsize=9)
        axes[0].legend(fontsize=8)
    if rates:
        v = [r["voxels"] for r in rates]
        axes[1].loglog(v, [r["per_second"] for r in rates], "o-", label="reconstructions/s")
        axes[1].set_xlabel("voxels")
        axes[1].set_ylabel("reconstructions / s")
        axes[1].set_title("confocal camera + phasor, 64 SPADs × 3333 bins", fontsize=9)
        axes[1].grid(True, which="both", alpha=0.2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def interp_time(points, key, target):
    sys.path.insert(0, str(HERE))
    from _common import interp_time_to
    pts = [p for p in points if p.get(key) is not None]
    return interp_time_to([p[key] for p in pts], [p["time_s"] for p in pts], target)


def _loads(out: Path):
    f = out / "results" / "load.json"
    try:
        v = sorted(json.loads(f.read_text()))
    except (OSError, ValueError):
        return None
    return (v[len(v) // 2], v[-1]) if v else None


def build_report(records, out: Path, runtime_s, command, failures, smoke):
    K = by_kind(records)
    md = []
    mach, ver, be = machine(), versions(), backend_info()
    now = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    git = None
    try:
        run = json.loads((out / "results" / "run.json").read_text())
        now, git = run.get("date", now), run.get("git")
    except (OSError, ValueError):
        pass
    if git is None:
        git = git_state(allow_dirty=True)
    git = git if git.startswith("git ") else f"git {git}"
    dirty = "uncommitted" in git or "unknown" in git
    md.append(f"# refnlos benchmarks: what accuracy costs in time ({git})\n")
    if dirty:
        md.append("> **Measured on uncommitted code**: every table and figure below is from a "
                  "tree with uncommitted changes to the measured code; it cannot be reproduced "
                  "from a commit.\n")
    if smoke:
        md.append("> **SMOKE RUN** (REFNLOS_BENCH_SMOKE=1): tiny sizes, single runs; the numbers "
                  "below only show that the suites execute.\n")
    md.append(f"Generated {now} by `{command}` in {runtime_s / 60:.1f} min "
              f"({git}).\n")
    md.append("Every figure is a median over repeated runs (the count is given per table); "
              "every comparison is a ratio of two medians measured in the same run, on the same "
              "machine, one after the other (A/B runs interleaved where noted). Raw per-run "
              "values: `benchmarks/results/records.json` (and pytest-benchmark's "
              "`benchmarks/results/benchmark.json`).\n")
    md.append("## Machine\n")
    md.append(table(["", ""], [
        ["CPU", mach["cpu"]],
        ["cores", f"{mach['usable_cpus']} usable ({mach['logical_cpus']} logical)"],
        ["RAM", fmt_bytes(mach["ram_bytes"])],
        ["OS / Python", f"{mach['os']} / {mach['python']}"],
        ["backend", f"Dr.Jit LLVM (CPU), libLLVM `{be.get('libllvm', '?')}`"],
        ["threads", f"render(threads=1 or 2) as stated; imaging and mitransient use Dr.Jit's "
                    f"default pool ({be.get('drjit_default_threads', '?')} threads); tal runs "
                    "in 1 process (its default)"],
        ["versions", ", ".join(f"{k} {v}" for k, v in ver.items())],
    ]))
    loads = _loads(out)
    md.append("\nThe machine is shared: other sessions' tests may run at the same time (heavy "
              "jobs are serialised with a lock, ordinary test runs are not)" + (
                  f"; the 1-minute load average during this run was median {loads[0]:.2f}, "
                  f"max {loads[1]:.2f} on {mach['usable_cpus']} cores" if loads else "") +
              ". Ratios from the same run are more trustworthy than absolute times; a load "
              "above the core count means another process competed for the CPUs.\n")

    # ---- headline
    head = []
    acc = K.get("accuracy", [])
    mt = (K.get("mitransient") or [None])[0]
    rates = sorted(K.get("recon_rate", []), key=lambda r: r["voxels"])
    spec = K.get("specialise", [])
    tal_rows = sorted(K.get("tal", []), key=lambda r: r["resolution"][0])
    for rec in (mt, (K.get("mitransient_bunny") or [None])[0]):
        if not rec:
            continue
        for key, s in rec["summary"].items():
            q, tgt = key.split("@")
            rr, ex = _mt_ratio(s)
            if _mt_cached(q):   # a lookup: never a headline, a target or a ratio (#32)
                continue
            head.append([f"refnlos vs mitransient, {rec.get('scene', 'Line')}, {q} H to "
                         f"{float(tgt):.0%}, new scene",
                         f"≥ {TARGETS['mitransient']:.0f}×",
                         ratio(rr) + (" (extrapolated)" if ex else ""),
                         _ok(rr, TARGETS["mitransient"])])
    for r in rates:
        tgt = TARGETS["recon_small"] if r["voxels"] <= 256 * 144 else TARGETS["recon_large"]
        head.append([f"reconstructions/s, confocal + phasor, {r['resolution'][0]}×"
                     f"{r['resolution'][1]}", f"≥ {tgt:g}/s", f"{r['per_second']:.3g}/s",
                     _ok(r["per_second"], tgt)])
    for r in K.get("imaging_yardstick", []):
        head.append([f"confocal phasor backprojection / random-gather yardstick per voxel and "
                     f"row, {r['resolution'][0]}×{r['resolution'][1]}", "≤ 1×",
                     ratio(r["ratio"]), "met" if r["ratio"] <= 1.0 else "**missed**"])
    for r in K.get("imaging_rows", []):
        head.append([f"exhaustive / single-spot imaging cost per (laser, SPAD) row, "
                     f"{r['resolution'][0]}×{r['resolution'][1]}", "≤ 1×", ratio(r["ratio"]),
                     "met" if r["ratio"] <= 1.0 else "**missed**"])
    for r in tal_rows:
        head.append([f"refnlos vs tal BP, {r['resolution'][0]}×{r['resolution'][1]}", "—",
                     ratio(r["bp_ratio"]), ""])
        head.append([f"refnlos vs tal phasor BP, {r['resolution'][0]}×{r['resolution'][1]}",
                     "—", ratio(r["phasor_ratio"]), ""])
    diff = [r for r in spec if r["key"] in ("line", "three", "bunny")]
    if diff:
        best = max(r["ratio"] for r in diff)
        worst = min(r["ratio"] for r in diff)
        head.append(["specialised vs general kernel (diffuse-only scenes)",
                     f"≥ {TARGETS['specialise']}×", f"{worst:.3g}× … {best:.3g}×",
                     _ok(worst, TARGETS["specialise"]) if worst >= TARGETS["specialise"]
                     else ("partly" if best >= TARGETS["specialise"] else "missed")])
    for key, name in (("line", "Line"), ("bunny", "Bunny")):
        v = _vertex_rate(K, key)
        if v is not None:
            tgt = TARGETS[f"vertices_{key}"]
            head.append([f"path vertices/s, {name}, vicinity, single, 2 threads",
                         f"≥ {tgt / 1e6:g} M/s", f"{v / 1e6:.3g} M/s", _ok(v, tgt)])
    conn = [r for r in acc if r["estimator"] == "connect"]
    vic = [r for r in acc if r["estimator"] == "vicinity" and abs((r["radius_m"] or 0) - 0.0035)
           < 1e-9]
    if conn and vic:
        for tgt in (0.05, 0.01):
            tc = interp_time(conn[0]["points"], "error", tgt)
            tv = interp_time(vic[0]["points"], "error", tgt)
            head.append([f"connect vs vicinity (r = 3.5 mm), time to {tgt:.0%}", "—",
                         ratio(tv / tc) if (tc and tv) else
                         (f"vicinity not reached ({fmt_s(tc)} for connect)" if tc else "—"),
                         ""])
    head += _auto_headline(K)
    md.append("## Headline\n")
    md.append(table(["measurement", "target", "measured", ""], head))
    md.append("")

    md += auto_section(K)

    # ---- throughput
    thr = K.get("throughput", [])
    if thr:
        md.append("## Throughput\n")
        runs = max(r["runs"] for r in thr)
        md.append(f"Median over {runs} renders after one warm-up render of the same size "
                  "(which compiles the kernel). `paths/s` and `vertices/s` use the engine's own clock "
                  "(`metadata['elapsed_s']`: kernel launches, H download and accumulation); "
                  "`wall` is the whole `render()` call (scene preparation and kernel set-up "
                  "included). Single/confocal: 64 SPADs × 3333 bins; exhaustive: 128 laser "
                  "spots × 128 SPADs × 3333 bins (218 MB of H). `vertices` counts traced path "
                  "vertices (connect additionally casts one shadow ray per vertex and SPAD). "
                  "2 thr / 1 thr below 1 happens for renders of ≲ 0.1 s, where thread "
                  "start-up and the other processes on this 2-core machine dominate; the "
                  "heavier scenes show the scaling.\n")
        md.append("![throughput](throughput.png)\n")
        rows = []
        keyf = lambda r: (r["scene"], r["estimator"], r["mode"])  # noqa: E731
        groups = {}
        for r in thr:
            groups.setdefault(keyf(r), {})[r["threads"]] = r
        cores = max([r.get("usable_cpus") or 0 for r in thr] + [os.cpu_count() or 1])
        flagged = 0
        for (s, e, m), g in groups.items():
            r1, r2 = g.get(1), g.get(2)
            ref = r2 or r1
            sp = (r2["paths_per_s"] / r1["paths_per_s"]) if (r1 and r2) else None
            flags = [f for r in (r1, r2) if r for f in r.get("flags", [])]
            if sp is not None and sp > cores and not any("IMPOSSIBLE" in f for f in flags):
                flags.append(f"IMPOSSIBLE speed-up {sp:.3g}× > {cores} cores")
            for r in (r1, r2):
                if r and "bimodal" not in r.get("flags", []) and \
                        _is_bimodal(r.get("paths_per_s_runs")):
                    flags.append("bimodal")
            flagged += bool(flags)
            rows.append([s, e, m, f"{ref['paths']:,}",
                         with_spread(fmt(r1["paths_per_s"]), r1.get("paths_per_s_runs"), f=fmt)
                         if r1 else "—",
                         with_spread(fmt(r2["paths_per_s"]), r2.get("paths_per_s_runs"), f=fmt)
                         if r2 else "—",
                         with_spread(fmt(r1["vertices_per_s"]), r1.get("vertices_per_s_runs"),
                                     f=fmt) if r1 else "—",
                         with_spread(fmt(r2["vertices_per_s"]), r2.get("vertices_per_s_runs"),
                                     f=fmt) if r2 else "—",
                         ratio(sp), fmt_s(ref["wall_s"]), "; ".join(flags) or "—"])
        md.append("Every rate is the median [min–max] of its runs. *Flags*: a bimodal set of "
                  "runs (a jump of more than 2× between sorted runs) is re-run up to twice, and "
                  "a 2-thread / 1-thread speed-up above the usable core count (physically "
                  "impossible) is re-measured with interleaved 1- and 2-thread renders; what "
                  "is still implausible afterwards is flagged, not hidden"
                  + (f" ({flagged} rows flagged in this run)." if flagged else
                     " (no row flagged in this run).") + "\n")
        md.append(table(["scene", "estimator", "mode", "paths/render", "paths/s 1 thr",
                         "paths/s 2 thr", "vertices/s 1 thr", "vertices/s 2 thr",
                         "2 thr / 1 thr", "wall (2 thr)", "flags"], rows))
        md.append("")

    # ---- JIT
    jit = K.get("jit", [])
    if jit:
        md.append("## JIT compile time versus steady state\n")
        md.append(f"Fresh processes, median over {jit[0]['runs']} fresh HOME directories. "
                  "*cold*: empty Dr.Jit kernel cache (`HOME` = new temp dir, so `~/.drjit` is "
                  "empty); *warm disk*: a second fresh process with the same HOME; *warm "
                  "in-process*: second/third render in the same process. JIT = first-render "
                  "wall − warm-in-process wall.\n")
        rows = [[r["key"], r["estimator"], r["mode"], f"{r['samples']:,}",
                 fmt_s(r["cold_first_s"]), fmt_s(r["warm_disk_first_s"]),
                 fmt_s(r["warm_inprocess_s"]), fmt_s(r["jit_cold_s"]), fmt_s(r["jit_disk_s"]),
                 fmt_s(r["import_s"])] for r in jit]
        md.append(table(["scene", "estimator", "mode", "paths/spot", "1st render cold",
                         "1st render warm disk", "warm in-process", "JIT cold",
                         "cache load (warm disk)", "import refnlos"], rows))
        md.append("")

    # ---- accuracy
    if acc:
        md.append("## Accuracy versus time\n")
        md.append(f"Flatland's Line (one 40 cm diffuse segment), bounce window [3, 3], 64 SPADs "
                  f"× 3333 bins, single laser spot; relative L2 error of H against "
                  "`validation.analytic.third_bounce`, versus the wall-clock time of one "
                  f"`render(threads=2)` call. Each point: median error and median time over "
                  f"{acc[0]['runs']} seeds [min–max], each point after a warm-up render at its own sample "
                  f"count; samples ×4 per step until the error is < 0.5 % or a "
                  "render takes > 8 s. Time to 1 % / 5 % is interpolated in log-log (*not "
                  "reached*: not within the measured range).\n")
        md.append("![accuracy vs time](accuracy_vs_time.png)\n")
        rows = []
        for r in acc:
            pts = r["points"]
            t5 = interp_time(pts, "error", 0.05)
            t1 = interp_time(pts, "error", 0.01)
            rows.append([r["label"], f"{pts[0]['samples']:,} … {pts[-1]['samples']:,}",
                         with_spread(f"{pts[-1]['error']:.3g}", pts[-1].get("errors")),
                         with_spread(fmt_s(pts[-1]["time_s"]), pts[-1].get("times"), f=fmt_s),
                         fmt_s(t5) if t5 else "not reached", fmt_s(t1) if t1 else "not reached"])
        md.append(table(["estimator", "paths", "last error", "last time", "time to 5 %",
                         "time to 1 %"], rows))
        for r in acc:
            pts = r["points"]
            if r["estimator"] == "vicinity" and len(pts) >= 2 and pts[-1]["error"] > 0.01:
                f = pts[-1]["error"] / pts[-2]["error"]
                md.append(f"- {r['label']}: the last ×4 in paths changed the error by ×{f:.2f} "
                          "(×0.5 for pure variance): " + (
                              "the curve has reached its **bias floor** — the capture disc of "
                              "width 2r blurs the arrival time at each SPAD by up to "
                              "2r·|sin θ|, a large part of a 3 mm bin, so the transient H "
                              "never converges to the analytic one." if f > 0.75 else
                              "still variance-dominated."))
        det = [r for r in acc if r["estimator"] == "deterministic"]
        if det:
            md.append(f"\n`deterministic` computes bounce 3 by quadrature, so its error "
                      f"({det[0]['points'][-1]['error']:.2g}, the float32 H and bin-edge "
                      "quadrature) does not depend on the number of paths.")
        md.append("")

    # ---- mitransient
    if mt:
        md.append("## Versus mitransient (3D, z-invariant extrusion)\n")
        hh = mt.get("half_height_m", 10.0)
        md.append(f"Flatland's Line (one diffuse segment) extruded to a ±{hh:g} m tall "
                  "z-invariant 3D scene lit by a line source (REFERENCE §7); mitransient "
                  "renders it with `validation.extruded_mitsuba.render_extruded` "
                  "(`transient_path`, `max_depth = 3`) at increasing samples per SPAD.\n")
        if mt.get("steady_half_heights_m"):
            md.append(f"mitransient at its fairest settings: {mt.get('settings', '')}. The "
                      "steady state is unbiased at any extrusion height (its reference is the "
                      "finite-height analytic value), so it was measured at ±"
                      + ", ±".join(f"{h:g}" for h in mt["steady_half_heights_m"])
                      + f" m and the fastest, ±{mt['best_steady_half_height_m']:g} m, is "
                      "mitransient's figure below. The transient needs every path arriving "
                      f"inside the {mt.get('t_max_m', 0):g} m window: half height ≥ "
                      f"{mt.get('transient_min_half_height_m', 0):.2f} m (√(t_max² − (2d)²), "
                      f"d the geometry's distance from the wall), hence ±{hh:g} m.\n")
        md.append("- **Steady state** (time-integrated H per SPAD) against the analytic third "
                  "bounce (for mitransient its finite-height version, so neither carries a "
                  "bias). refnlos: the flatland render, whose time integral *is* the 3D steady "
                  "state (REFERENCE §7), with its default estimator (`auto`: the bounce-3 "
                  "quadrature, rows *steady*) and with plain `connect` (Monte Carlo against "
                  "Monte Carlo, rows *steady (connect)*). Every refnlos call of these rows "
                  "renders a new scene: each setup cache (memory and disk: the quadrature H, "
                  "occluder lists, direction cells, BVH, prepared scene) is emptied before it, "
                  "so its time is the computation of the answer; the rows *(auto, cached: "
                  "lookup)* re-render the scene with its stored quadrature H and are a lookup, "
                  "shown apart with no target and no ratio.")
        if mt["extruded"]:
            md.append("- **Transient** H[s, t]: refnlos `render(..., extruded=True)` (per-segment "
                      "line-source delays) with its default estimator (`auto`: the bounce-3 "
                      "quadrature, each leg's delay law added by FFT convolution; rows "
                      "*transient*) and plain `connect` (rows *transient (connect)*), each call "
                      "a new scene as above. Reference = a long refnlos extruded `connect` render "
                      f"({mt['ref_paths']:,} paths); its own error, {mt['ref_error']:.2g} (from "
                      "two independent halves), is removed in quadrature from every measured "
                      "error (raw values in the records; the quadrature's raw error is the "
                      "reference's own, so its corrected error is below what the reference "
                      "resolves).\n")
        else:
            md.append("- **Transient**: not compared — the engine had no extruded mode when this "
                      "ran (fallback: steady state only).\n")
        md.append(f"{mt['n_spads']} SPADs × {mt['n_bins']} bins; wall-clock time per call after "
                  f"a warm-up call at the point's own size (both tools); each point the median "
                  f"[min–max in 'all points'] over {mt['runs_short']} seeds while a "
                  f"call takes < 0.5 s, else {mt['runs']}. Where a curve does not reach a "
                  "target, the time is extrapolated from its last point with error ∝ t^-1/2 "
                  "and marked.\n")
        md.append("![mitransient](mitransient.png)\n")
        md.append(_mt_summary_table(mt["summary"]))
        md.append(_new_scene_note(mt))
        lm = mt.get("last_measured") or {}
        if lm:
            md.append("\nWithout extrapolation — the ratio at mitransient's largest measured "
                      "point: its error there, and the time refnlos's measured curve needs for "
                      "the same error:\n")
            md.append(table(["H", "mitransient spp/SPAD (largest measured)", "its error",
                             "mitransient time", "refnlos time, same error",
                             "mitransient / refnlos"],
                            [[q, f"{v['mitransient_spp']:,}" if v.get("mitransient_spp") else "—",
                              fmt(v.get("error")), fmt_s(v.get("mitransient_s")),
                              fmt_s(v.get("refnlos_s")), ratio(v.get("ratio"))]
                             for q, v in lm.items()]))
        rows = []
        for name, pts in mt["curves"].items():
            for p in pts:
                rows.append([name, f"{p['samples']:,}",
                             with_spread(fmt_s(p["time_s"]), p.get("times"), f=fmt_s),
                             with_spread(fmt(p.get("steady_error")), p.get("steady_error_runs"),
                                         f=fmt),
                             with_spread(fmt(p.get("transient_error")),
                                         p.get("transient_error_runs"), f=fmt),
                             fmt(p.get("transient_error_raw"))])
        md.append("\n<details><summary>all points</summary>\n")
        md.append(table(["curve", "paths (refnlos) / spp per SPAD (mitransient)", "time",
                         "steady error", "transient error", "transient error (raw)"], rows))
        md.append("\n</details>\n")
    mb = (K.get("mitransient_bunny") or [None])[0]
    if mb:
        md.append("### The Bunny (occluding geometry)\n")
        md.append(f"`bench_mitransient.py::test_refnlos_vs_mitransient_bunny`: Flatland's Bunny "
                  f"(779 segments), {mb['n_spads']} SPADs × {mb['n_bins']} bins, bounce 3, "
                  f"extruded ±{mb['half_height_m']:g} m for mitransient ({mb['settings']}). "
                  "Reference: a long refnlos `connect` render "
                  f"({mb['ref_paths']:,} paths; its own steady error {mb['ref_error']:.2g} from "
                  "two independent halves, removed in quadrature from every measured error); "
                  "mitransient's reference is that × κ, the finite-height factor of the "
                  f"unoccluded analytic steady state ({mb['kappa_min']:.5f} … "
                  f"{mb['kappa_max']:.5f}). Transient: refnlos `render(..., extruded=True)` "
                  "(auto: the extruded quadrature; and connect; each call a new scene, every "
                  "setup cache emptied) "
                  "against a long extruded connect render of as many paths (its own error "
                  f"{mb.get('ref_error_transient', float('nan')):.2g}, removed likewise); "
                  f"±{mb['half_height_m']:g} m holds every path of the "
                  f"{mb.get('t_max_m', 0):g} m window (needs ≥ "
                  f"{mb.get('transient_min_half_height_m', 0):.2f} m). Same timing rules as "
                  "the Line.\n")
        md.append("![mitransient, Bunny](mitransient_bunny.png)\n")
        md.append(_mt_summary_table(mb["summary"]))
        md.append(_new_scene_note(mb))
        lm = mb.get("last_measured") or {}
        md.append("\nAt mitransient's largest measured point:\n")
        md.append(table(["H", "mitransient spp/SPAD", "its error", "mitransient time",
                         "refnlos time, same error", "mitransient / refnlos"],
                        [[q, f"{v['mitransient_spp']:,}", fmt(v.get("error")),
                          fmt_s(v.get("mitransient_s")), fmt_s(v.get("refnlos_s")),
                          ratio(v.get("ratio"))] for q, v in lm.items()]))
        rows = [[name, f"{p['samples']:,}", with_spread(fmt_s(p["time_s"]), p.get("times"),
                                                         f=fmt_s),
                 with_spread(fmt(p.get("steady_error")), p.get("steady_error_runs"), f=fmt),
                 fmt(p.get("steady_error_raw")),
                 with_spread(fmt(p.get("transient_error")), p.get("transient_error_runs"),
                             f=fmt), fmt(p.get("transient_error_raw"))]
                for name, pts in mb["curves"].items() for p in pts]
        md.append("\n<details><summary>all points</summary>\n")
        md.append(table(["curve", "paths / spp per SPAD", "time", "steady error",
                         "steady error (raw)", "transient error", "transient error (raw)"],
                        rows))
        md.append("\n</details>\n")

    # ---- imaging
    if tal_rows or rates:
        md.append("## Imaging: versus tal, and reconstructions per second\n")
    if tal_rows:
        md.append(f"Same H (Line, single laser spot, {tal_rows[0]['n_spads']} SPADs × "
                  f"{tal_rows[0]['n_bins']} bins), same voxel grid over Flatland's extent. BP: "
                  "refnlos confocal camera, no filter, nearest bin vs "
                  "`tal.reconstruct.bp.solve(camera_system=DIRECT_LIGHT)` (fraction of voxels "
                  "agreeing to 1e-4 of the peak in the last column). Phasor: refnlos "
                  "`filter='phasor'` vs tal `filter_H('pf')` + `bp.solve`. Both tools get "
                  "one untimed warm-up call on the same grid. Medians [min–max] over "
                  f"{tal_rows[0]['refnlos_runs']} (refnlos) / {tal_rows[0]['tal_runs']} (tal) "
                  "runs.\n")
        rows = [[f"{r['resolution'][0]}×{r['resolution'][1]}",
                 with_spread(fmt_s(r["refnlos_bp_s"]), r.get("refnlos_bp_runs"), f=fmt_s),
                 with_spread(fmt_s(r["tal_bp_s"]), r.get("tal_bp_runs"), f=fmt_s),
                 ratio(r["bp_ratio"]),
                 with_spread(fmt_s(r["refnlos_phasor_s"]), r.get("refnlos_phasor_runs"), f=fmt_s),
                 with_spread(fmt_s(r["tal_phasor_s"]), r.get("tal_phasor_runs"), f=fmt_s),
                 ratio(r["phasor_ratio"]),
                 f"{r['bp_agreement']:.4f}"] for r in tal_rows]
        md.append(table(["grid", "refnlos BP", "tal BP", "tal / refnlos", "refnlos phasor",
                         "tal pf + BP", "tal / refnlos", "BP agreement"], rows))
        for r in K.get("tal_pf_dev", []):
            md.append(f"\n`tal.reconstruct.pf_dev` at {r['resolution'][0]}×{r['resolution'][1]}: "
                      f"{r['status']}; {fmt_s(r['tal_pf_dev_s'])} vs refnlos phasor "
                      f"{fmt_s(r['refnlos_phasor_s'])} → {ratio(r['ratio'])}.")
        md.append("")
    if rates:
        md.append(f"Confocal capture ({rates[0]['n_spads']} SPADs × {rates[0]['n_bins']} bins), "
                  "confocal camera + phasor filter (λ = σ = 3 cm), median over "
                  f"{rates[0]['runs']} calls of `refnlos.reconstruct` (the phasor filter timed "
                  "alone in the same run).\n")
        rows = [[f"{r['resolution'][0]}×{r['resolution'][1]}", f"{r['voxels']:,}",
                 with_spread(fmt_s(r["wall_s"]), r.get("wall_runs"), f=fmt_s),
                 f"{r['per_second']:.3g}", fmt_s(r["filter_s"]),
                 fmt_s(r["backprojection_s"])] for r in rates]
        md.append(table(["grid", "voxels", "time", "reconstructions/s", "of which phasor filter",
                         "backprojection + rest"], rows))
        md.append("")
    ys, rws = K.get("imaging_yardstick", []), K.get("imaging_rows", [])
    if ys:
        md.append("Cost per voxel and capture row (ns), interleaved in one process: the confocal "
                  "phasor backprojection (kernel alone, and the whole `reconstruct`) against the "
                  "machine's yardstick, a plain Dr.Jit kernel of linearly interpolated random "
                  "gathers over the same H_f (four scalar gathers per lane and row). Median "
                  "[min–max] of the per-round ratios.\n")
        md.append(table(["grid", "rows", "backprojection", "reconstruct", "yardstick",
                         "backprojection / yardstick", "reconstructions/s"],
                        [[f"{r['resolution'][0]}×{r['resolution'][1]}", r["rows"],
                          f"{r['backprojection_ns_per_voxel_row']:.3g}",
                          f"{r['reconstruct_ns_per_voxel_row']:.3g}",
                          f"{r['yardstick_ns_per_voxel_row']:.3g}",
                          with_spread(ratio(r["ratio"]), lohi=r.get("ratio_spread"), f=ratio),
                          f"{r['reconstructions_per_s']:.3g}"] for r in ys]))
        md.append("")
    if rws:
        md.append("Exhaustive versus single-spot imaging per (laser, SPAD) row (confocal camera "
                  "+ phasor filter, whole `reconstruct`, interleaved rounds): the exhaustive "
                  "capture keeps the first laser spots of a 128 × 128 render.\n")
        md.append(table(["grid", "single (rows)", "exhaustive (rows)", "single ns/voxel/row",
                         "exhaustive ns/voxel/row", "exhaustive / single",
                         "128 × 128 estimate"],
                        [[f"{r['resolution'][0]}×{r['resolution'][1]}",
                          f"{fmt_s(r['single_s'])} ({r['n_spads']})",
                          f"{fmt_s(r['exhaustive_s'])} ({r['exhaustive_rows']})",
                          f"{r['single_ns_per_voxel_row']:.3g}",
                          f"{r['exhaustive_ns_per_voxel_row']:.3g}",
                          with_spread(ratio(r["ratio"]), lohi=r.get("ratio_spread"), f=ratio),
                          fmt_s(r["exhaustive_128x128_estimate_s"])] for r in rws]))
        md.append("")

    # ---- specialisation
    if spec or K.get("culling") or K.get("bounces"):
        md.append("## Specialisation, time-window culling, bounce window\n")
        runs = (spec or K.get("culling") or K.get("bounces"))[0]["runs"]
        md.append(f"Interleaved A/B renders in one process (threads = 2), median [min–max] "
                  f"over {runs} pairs, each variant compiled first by a render of the timed "
                  "size; ratios: median of the medians [min–max of the per-pair ratios]. "
                  "Bounces 3..11 unless stated.\n")
    if spec:
        md.append("**Material specialisation** (`specialise=False` compiles the general kernel "
                  "with the mirror / dielectric / rough branches):\n")
        rows = [[r["scene"], r["estimator"], f"{r['samples']:,}",
                 with_spread(fmt_s(r["times"]["specialised"]),
                             (r.get("raw") or {}).get("specialised"), f=fmt_s),
                 with_spread(fmt_s(r["times"]["general"]), (r.get("raw") or {}).get("general"),
                             f=fmt_s),
                 with_spread(ratio(r["ratio"]), lohi=r.get("ratio_spread"),
                             f=lambda x: f"{x:.3g}×")] for r in spec]
        md.append(table(["scene", "estimator", "paths", "specialised", "general",
                         "general / specialised"], rows))
        md.append("")
    cul = K.get("culling", [])
    if cul:
        md.append("**Time-window culling**: the engine has no on/off switch (a path stops "
                  "once τ + dist(x, wall) + min_s |x_s − x_s0| ≥ t_max); emulated by keeping "
                  "3333 bins and stretching Δt: t_max = 1000 m (culling never fires before "
                  "bounce 11 or escape) vs Flatland's 10 m vs 3 m.\n")
        rows = [[r["scene"], r["estimator"], f"{r['samples']:,}",
                 *(with_spread(fmt_s(r["times"][k]), (r.get("raw") or {}).get(k), f=fmt_s)
                   for k in ("t_max=3 m", "t_max=10 m", "t_max=1000 m")),
                 with_spread(ratio(r["ratio_1000_vs_10"]), lohi=r.get("ratio_spread"),
                             f=lambda x: f"{x:.3g}×"),
                 " / ".join(f"{r['vertices_per_path'][k]:.2f}" for k in
                            ("t_max=3 m", "t_max=10 m", "t_max=1000 m"))] for r in cul]
        md.append(table(["scene", "estimator", "paths", "t_max 3 m", "t_max 10 m",
                         "t_max 1000 m (≈ no culling)", "no culling / 10 m",
                         "vertices/path (3 / 10 / 1000 m)"], rows))
        md.append("")
    for r in cul:
        if r["key"] == "closed":
            md.append(f"In the enclosure ({r['estimator']}) switching culling off "
                      f"(t_max = 1000 m) costs {r['ratio_1000_vs_10']:.3g}× the time of the 10 m "
                      "window; in the open scenes paths leave the absorbing scene box long "
                      "before 10 m of path length, so the window rarely decides.")
    md.append("")
    bnc = K.get("bounces", [])
    if bnc:
        md.append("**Bounce window** 3..3 versus 3..11:\n")
        rows = [[r["scene"], r["estimator"], f"{r['samples']:,}",
                 *(with_spread(fmt_s(r["times"][k]), (r.get("raw") or {}).get(k), f=fmt_s)
                   for k in ("3..3", "3..11")),
                 with_spread(ratio(r["ratio"]), lohi=r.get("ratio_spread"),
                             f=lambda x: f"{x:.3g}×"),
                 f"{r['vertices_per_path']['3..3']:.2f} / {r['vertices_per_path']['3..11']:.2f}"]
                for r in bnc]
        md.append(table(["scene", "estimator", "paths", "3..3", "3..11", "3..11 / 3..3",
                         "vertices/path"], rows))
        md.append("")

    bv = K.get("bvh", [])
    if bv:
        md.append("## Acceleration structures (Bunny)\n")
        md.append(f"The same vicinity render of the Bunny (779 segments + wall): the direction "
                  f"cells (default for the path loop's rays, exact candidate lists per origin "
                  f"piece and direction bin), the median-split threaded BVH alone, the SAH BVH "
                  f"alone and brute force, interleaved in one process, threads = 2, median over "
                  f"{bv[0]['runs']} runs (`benchmarks/bench_bvh.py`). Cells / BVH is the median "
                  "of the per-round ratios.\n")
        rows = [[r["scene"], r["estimator"], *(with_spread(
                    f"{r['vertices_per_s'][k]:.3g}", (r.get("raw") or {}).get(k)) for k in
                    ("cells", "median", "sah", "brute")),
                 ratio(r["cells_vs_median"]), ratio(r["sah_vs_median"]),
                 ratio(r["median_vs_brute"])] for r in bv if "cells" in r["vertices_per_s"]]
        md.append(table(["scene", "estimator", "vertices/s cells", "vertices/s median BVH",
                         "vertices/s SAH BVH", "vertices/s brute force", "cells / median BVH",
                         "SAH / median", "median BVH / brute force"], rows))
        for r in bv:
            if "build_s" in r:
                b = r["build_s"]
                md.append(f"\nBuild times (median of 3): median BVH {fmt_s(b['bvh_median'])}, "
                          f"SAH BVH {fmt_s(b['bvh_sah'])}, direction cells {fmt_s(b['cells'])} "
                          f"({r['cell_entries']:,} list entries, {fmt_bytes(r['cell_bytes'])}; "
                          "built once per geometry and process, then reused).\n")
        md.append("")

    # ---- new scenes: set-up scaling, workloads (issue #32)
    md += new_scene_section(K, out)
    # ---- memory
    mr, mimg, mo = K.get("memory_render", []), K.get("memory_imaging", []), K.get(
        "memory_oversize", [])
    if mr or mimg or mo:
        md.append("## Memory\n")
        md.append("Peak resident memory of a fresh subprocess minus its baseline after a tiny "
                  "warm-up of the same kind (Dr.Jit, LLVM and the kernel already loaded); "
                  "tracemalloc cannot see Dr.Jit allocations. `getrusage().ru_maxrss` cannot be "
                  "used in a child of the benchmark process: Linux carries the parent's "
                  "high-water mark across fork + exec (every child would report the parent's "
                  "peak), so the child resets its own mark after the warm-up "
                  "(`/proc/self/clear_refs` ← 5) and reports VmHWM − VmRSS(baseline) from "
                  "/proc/self/status. One run each.\n")
    if mr:
        rows = [[r["mode"], "×".join(str(v) for v in r["shape"]), f"{r['samples']:,}",
                 fmt_bytes(r["H_bytes"]), fmt_bytes(r["peak_delta"]),
                 f"{r['ratio']:.2f}×", fmt_s(r["time_s"])] for r in mr]
        md.append(table(["render", "H shape", "paths/spot", "H (float32)", "peak growth",
                         "peak / H", "time"], rows))
        md.append("")
    if mimg:
        r = mimg[0]
        md.append("![imaging memory and rate](imaging.png)\n")
        rows = [[f"{x['resolution'][0]}×{x['resolution'][1]}", f"{x['voxels']:,}",
                 fmt_bytes(x["peak_delta"]), fmt_s(x["time_s"])] for x in r["rows"]]
        md.append(table(["imaging grid", "voxels", "peak growth", "time"], rows))
        md.append(f"\nLinear fit: **{r['bytes_per_voxel']:.0f} bytes per voxel** "
                  f"(+ {fmt_bytes(r['intercept_bytes'])}) for confocal + phasor on "
                  f"{r['n_spads']} SPADs × {r['n_bins']} bins.\n")
    for r in mo:
        md.append(f"Over-large request, exhaustive {r['n_spads']} × {r['n_spads']} × "
                  f"{r['n_bins']:,} ({fmt_bytes(r['requested_bytes'])} of float32 H): "
                  f"{'refused' if r['error'] else '**accepted (bug)**'} after "
                  f"{fmt_s(r['time_s'])} with peak growth {fmt_bytes(r['peak_delta'])}:\n\n"
                  f"> {r['error']}\n")

    # ---- gaps
    md.append("## Targets missed, why, and what would close them\n")
    md.append(analysis(K))
    if failures:
        md.append("\n## Failures in this run\n\n```\n" + failures[-3000:] + "\n```\n")
    md.append("\n## Reproduce\n")
    md.append("```\nflock /tmp/refnlos-heavy.lock python3 benchmarks/make_results.py\n"
              "# one suite: python3 -m pytest benchmarks/bench_imaging.py --benchmark-json=x.json\n"
              "# smoke (tiny, < 1 min): REFNLOS_BENCH_SMOKE=1 python3 -m pytest benchmarks "
              "--benchmark-disable\n```\n")
    return "\n".join(md)


def _mt_summary_table(summary) -> str:
    """The times to each target and their ratio (extrapolated values marked), new scenes
    only; the cached lookups follow in a table of their own, without mitransient."""
    rows, cached = [], []
    for key, s in summary.items():
        q, tgt = key.split("@")
        if _mt_cached(q):
            r_t, r_x = s["refnlos_s"], s.get("refnlos_extrapolated_s")
            cached.append([q, f"{float(tgt):.0%}", fmt_s(r_t) if r_t else
                           (f"≈ {fmt_s(r_x)} (extrap.)" if r_x else "—")])
            continue
        r_t, r_x = s["refnlos_s"], s.get("refnlos_extrapolated_s")
        m_t, m_x = s["mitransient_s"], s.get("mitransient_extrapolated_s")
        r_txt = fmt_s(r_t) if r_t else (f"≈ {fmt_s(r_x)} (extrap.)" if r_x else "—")
        m_txt = fmt_s(m_t) if m_t else (f"≈ {fmt_s(m_x)} (extrap.)" if m_x else "—")
        rr = _mt_ratio(s)
        rows.append([q, f"{float(tgt):.0%}", r_txt, m_txt,
                     ratio(rr[0]) + (" (extrap.)" if rr[1] else "")])
    out = table(["H (new scene)", "rel. L2 target", "refnlos", "mitransient",
                 "mitransient / refnlos"], rows)
    if cached:
        out += ("\n\nCached re-renders (a lookup of the stored quadrature H of the scene just "
                "rendered, not a computation; no target, no ratio):\n\n"
                + table(["H", "rel. L2 target", "refnlos, cached: lookup"], cached))
    return out


def _new_scene_note(rec) -> str:
    """What the transient's render of a new scene costs, from its smallest point."""
    pts = (rec.get("curves") or {}).get("refnlos_transient")
    q = rec.get("extruded_quadrature") or {}
    if not pts:
        return ""
    t = pts[0]["time_s"]
    txt = (f"\nThe transient `auto` render of a new scene (every setup cache emptied) takes "
           f"{fmt_s(t)} at its smallest point")
    if q.get("seconds"):
        txt += (f", of which the extruded delays' FFT convolutions took {fmt_s(q['seconds'])} "
                f"({q.get('pairs', 0):,} node–SPAD connections, {q.get('class_pairs', 0):,} "
                f"(length class pair, SPAD) rows, FFT length {q.get('fft_length', 0):,}); the "
                "rest is the scene's preparation (flattening, BVH, the occluder tables of the "
                "shadow tests) and the node kernel")
    return txt + ".\n"


def _mt_cached(quantity) -> bool:
    """Rows of a cached re-render ("cached: lookup"): no headline, no target, no ratio."""
    return "cached" in quantity


def _mt_ratio(s):
    """(mitransient / refnlos time ratio, whether any side was extrapolated)."""
    r = s["refnlos_s"] or s.get("refnlos_extrapolated_s")
    m = s["mitransient_s"] or s.get("mitransient_extrapolated_s")
    if not (r and m):
        return None, False
    return m / r, not (s["refnlos_s"] and s["mitransient_s"])


def _ok(x, tgt):
    if x is None:
        return ""
    return "met" if x >= tgt else "**missed**"


def analysis(K) -> str:
    """Explain every missed target with the profile numbers measured in this run."""
    out = []
    rates = sorted(K.get("recon_rate", []), key=lambda r: r["voxels"])
    for r in rates:
        tgt = TARGETS["recon_small"] if r["voxels"] <= 256 * 144 else TARGETS["recon_large"]
        if r["per_second"] < tgt:
            out.append(
                f"- **Reconstructions/s at {r['resolution'][0]}×{r['resolution'][1]}**: "
                f"{r['per_second']:.3g}/s < {tgt:g}/s. Profile: phasor filter "
                f"{fmt_s(r['filter_s'])}, backprojection and the rest "
                f"{fmt_s(r['backprojection_s'])} per call. " + (
                    "The filter dominates: it is a float64/complex128 FFT convolution per SPAD "
                    "in NumPy; a float32 rfft-based filter (or filtering once per capture and "
                    "caching H_f across reconstructions) would remove most of it."
                    if r["filter_s"] > r["backprojection_s"] else
                    "The backprojection dominates: one distance and one packed H_f gather per "
                    "voxel and SPAD on 2 CPU threads (see the yardstick table for how it "
                    "compares with the machine's gather rate); the CUDA backend or a "
                    "coarser-to-finer grid would close it."))
    for mt in ((K.get("mitransient") or [None])[0], (K.get("mitransient_bunny") or [None])[0]):
        if not mt:
            continue
        for key, s in mt["summary"].items():
            rr, ex = _mt_ratio(s)
            if _mt_cached(key.split("@")[0]):
                continue
            if rr is not None and rr < TARGETS["mitransient"]:
                q, tgt = key.split("@")
                r_t = s["refnlos_s"] or s.get("refnlos_extrapolated_s")
                out.append(
                    f"- **mitransient ratio, {mt.get('scene', 'Line')}, {q} H to "
                    f"{float(tgt):.0%}**: {rr:.3g}× < "
                    f"{TARGETS['mitransient']:.0f}×{' (extrapolated)' if ex else ''}; refnlos "
                    f"needs {fmt_s(r_t)}. " + (
                        "At a few milliseconds a refnlos call is dominated by fixed costs "
                        "(scene preparation, kernel set-up, H download, thread wake-up, and "
                        "scheduler spikes on this shared machine; see the smallest-sample "
                        "points of the curves table), so the ratio at loose targets measures "
                        "overheads, not tracing; it grows towards the per-path ratio for "
                        "tighter targets."
                        if (r_t or 1) < 0.05 else
                        "Plain connect, Monte Carlo against Monte Carlo: the extruded "
                        "transient spreads each path's energy over many bins (the random "
                        "per-segment delays), so it needs more paths for the same transient "
                        "error than in flatland. refnlos's default (auto) computes this "
                        "bounce by quadrature (rows without '(connect)')."
                        if "connect" in q else
                        "The quadrature's time is its set-up: scene preparation, the node "
                        "kernel and the FFT convolutions of the extruded delays."))
    for key, name in (("line", "Line"), ("bunny", "Bunny")):
        v = _vertex_rate(K, key)
        if v is not None and v < TARGETS[f"vertices_{key}"]:
            out.append(
                f"- **Path vertices/s on {name}**: {v / 1e6:.3g} M/s < "
                f"{TARGETS[f'vertices_{key}'] / 1e6:g} M/s. " + (
                    "The path loop's rays already use the direction cells (see the "
                    "acceleration-structure section for cells against the BVH in this run); "
                    "what remains is "
                    "the per-vertex work (material gathers, BSDF sampling, the capture-disc "
                    "deposit, path regeneration) and the load of this shared machine — see the "
                    "interleaved A/B of the acceleration-structure section." if key == "bunny" else
                    "Few segments: brute force; the time is the per-vertex work."))
    spec = K.get("specialise", [])
    low = [r for r in spec if r["ratio"] < TARGETS["specialise"]]
    if low:
        rows = ", ".join(f"{r['scene']}/{r['estimator']} {r['ratio']:.2f}×" for r in low)
        out.append(
            f"- **Specialisation below {TARGETS['specialise']}×** for {rows}. The general "
            "kernel's extra material branches are evaluated per vertex (masked), which costs "
            "work and register pressure in proportion to the BSDF's share of the time. With "
            "the connect estimator on the Bunny most of a vertex's time goes to its 64 "
            "connections (shadow rays through the occluder lists, the same code in both "
            "kernels), so the general kernel is only slightly slower there; the spread "
            "columns of the specialisation table show how much these ratios move between the "
            "runs of this measurement.")
    for r in K.get("fig6_e2e", []):
        if r["wall_s"] > TARGETS["fig6_warm_s"]:
            out.append(
                f"- **fig6 end to end {fmt_s(r['wall_s'])} > {TARGETS['fig6_warm_s']:g} s (new "
                f"scene)**: the "
                f"render is {fmt_s(r['render_s'])}, of which the engine {fmt_s(r['engine_s'])} — "
                f"the configuration's {r['samples']:,} paths, whose bounces 4–11 `auto` still "
                "traces with `connect` (the quadrature covers bounce 3 only), and the scene's "
                "set-up (quadrature, occluder tables, direction cells: issue #32). The accuracy "
                "target (`rel_error`) row shows what the same answer to 1 % costs; the fresh "
                "process adds start-up (imports, kernel tracing).")
    for r in K.get("imaging_yardstick", []):
        if r["ratio"] > 1.0:
            out.append(
                f"- **Confocal phasor backprojection / yardstick {r['ratio']:.3g}× > 1×** at "
                f"{r['resolution'][0]}×{r['resolution'][1]}: the backprojection's packed H_f "
                "gather and its distance per voxel and row cost more than the yardstick's "
                "random gathers on this run's machine state; the spread of the rounds is in the "
                "yardstick table.")
    for r in K.get("imaging_rows", []):
        if r["ratio"] > 1.0:
            lo, hi = (r.get("ratio_spread") or (None, None))[:2]
            out.append(
                f"- **Exhaustive / single-spot imaging per row {r['ratio']:.3g}× > 1×** at "
                f"{r['resolution'][0]}×{r['resolution'][1]}: a (laser, SPAD) row of either "
                "capture costs one distance and one packed H_f gather per voxel (the laser "
                "term once per laser and launch), so the per-row costs are equal by "
                f"construction; the single-spot image ({fmt_s(r['single_s'])} for "
                f"{r['n_spads']} rows) is short enough that the scheduler noise of this "
                "shared machine moves its median" + (
                    f" — the per-round ratios spread over {lo:.3g}×–{hi:.3g}×" if lo else "")
                + ". Laser × SPAD tiles that compute each distance once per tile were "
                "measured and gave no gain (the gathers, not the square roots, bound it).")
    S = _auto_by_scene(K)
    b = S.get("bunny", {})
    if "auto" in b and "connect" in b:
        ta, tc = b["auto"].get("time_to_1pct_s"), b["connect"].get("time_to_1pct_s")
        if ta and tc and ta / tc > TARGETS["auto_vs_connect"]:
            out.append(
                f"- **auto vs plain connect on the Bunny {ta / tc:.3g}× > "
                f"{TARGETS['auto_vs_connect']}×**: auto's bounce-3 quadrature took "
                f"{fmt_s(ta)} against connect's {fmt_s(tc)} to 1 %; the quadrature's cost does "
                "not depend on the paths, so this is its fixed cost on this run's machine.")
    for r in K.get("fig6_e2e", []):
        if r.get("cli_s") and r["cli_s"] > TARGETS["fig6_cli_s"]:
            out.append(
                f"- **fig6 end to end as a fresh process {fmt_s(r['cli_s'])} > "
                f"{TARGETS['fig6_cli_s']:g} s**: the in-process end to end takes "
                f"{fmt_s(r['wall_s'])}; "
                "the rest is the process's start-up (the Python interpreter, the imports of "
                "NumPy, Dr.Jit and h5py, tracing the kernels that Dr.Jit then finds in "
                "its cache) and writing the output "
                "files.")
        if r.get("cli_rel_error_s") and r["cli_rel_error_s"] > TARGETS["fig6_cli_s"]:
            out.append(
                f"- **fig6 with `--rel-error 0.01` as a fresh process "
                f"{fmt_s(r['cli_rel_error_s'])} > {TARGETS['fig6_cli_s']:g} s**: the render "
                "stops after a few thousand paths; what remains is the process's start-up "
                "and output files (see the fresh-process row).")
        if r.get("rel_error_wall_s") and r["rel_error_wall_s"] > TARGETS["fig6_warm_s"]:
            out.append(
                f"- **fig6 with `rel_error=0.01` (new scene) {fmt_s(r['rel_error_wall_s'])} > "
                f"{TARGETS['fig6_warm_s']:g} s**: more batches were needed than usual to "
                "estimate the error below the target (paths in the row).")
        q = r["render_s"] / r["engine_s"] if r.get("engine_s") else None
        if q and q > TARGETS["wall_over_engine"]:
            out.append(
                f"- **fig6 warm render wall / engine {q:.3g}× > "
                f"{TARGETS['wall_over_engine']}×**: the time outside the kernels (scene "
                "preparation, kernel set-up, H download) grew against the engine's.")
    worst = _auto_worst(K)
    if worst and worst[0] > TARGETS["auto_vs_best"]:
        q, key, lvl, best, pr, qm = worst
        c = S.get(key, {})
        resolved = (c.get("auto") or {}).get("per_bounce") or {}
        how = ", ".join(f"bounce {b}: {e}" for b, e in sorted(resolved.items())) or "—"
        cp = (c.get("auto") or {}).get("connection_probability")
        if cp is not None and cp < 1:
            how += f", connecting {_share(cp)} of the vertices"
        out.append(
            f"- **auto vs the best single estimator {q:.3g}× > {TARGETS['auto_vs_best']}×** "
            f"({key}, time to {lvl} %): auto resolves to {how}; the fastest single estimator "
            f"there is `{best}`. " + (
                "auto never resolves to `vicinity` (issue #17's scope: vicinity only when "
                "asked, for Flatland emulation). Through glass the vicinity-rule deposits "
                "carry the variance, so auto connects only the share of the vertices its "
                "pilot finds cheapest (refnlos.transport.thinning); what is left is the "
                "pilot's estimate of that share and the connections it keeps. "
                if best == "vicinity" else
                "The difference is the cost of auto's own choice on this scene. ")
            + (f"The per-round ratios spread over {min(pr):.3g}×–{max(pr):.3g}×." if pr
               else ""))
    if not out:
        out.append("All targets with a stated threshold were met in this run.")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--records", type=Path)
    ap.add_argument("-k")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    t0 = time.perf_counter()
    failures = ""
    if a.records:
        records_path, runtime = a.records, 0.0
        meta = a.records.with_name("run.json")
        if meta.exists():
            runtime = json.loads(meta.read_text()).get("runtime_s", 0.0)
    else:
        # the committed RESULTS.md needs a clean tree; smoke runs and other --out folders are
        # stamped "uncommitted" when it is dirty (checked before the long run starts)
        committed = a.out.resolve() == HERE.resolve() and not a.smoke
        stamp = git_state(allow_dirty=not committed)
        records_path, runtime, failures = run_suites(a.out, a.smoke, a.k)
        (records_path.with_name("run.json")).write_text(json.dumps(
            dict(runtime_s=runtime, smoke=a.smoke, k=a.k, git=stamp,
                 date=_dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"))))
    records = json.loads(Path(records_path).read_text())
    K = by_kind(records)
    if K.get("accuracy"):
        plot_accuracy(K["accuracy"], a.out / "accuracy_vs_time.png")
    if K.get("auto_accuracy"):
        plot_auto(K, a.out / "auto_accuracy.png")
    if K.get("throughput"):
        plot_throughput(K["throughput"], a.out / "throughput.png")
    if K.get("mitransient"):
        plot_mitransient(K["mitransient"][0], a.out / "mitransient.png")
    if K.get("mitransient_bunny"):
        plot_mitransient(K["mitransient_bunny"][0], a.out / "mitransient_bunny.png")
    if K.get("memory_imaging") or K.get("recon_rate"):
        plot_imaging_memory((K.get("memory_imaging") or [None])[0],
                            sorted(K.get("recon_rate", []), key=lambda r: r["voxels"]),
                            a.out / "imaging.png")
    cmd = "python3 benchmarks/make_results.py" + (" --smoke" if a.smoke else "")
    text = build_report(records, a.out, runtime or (time.perf_counter() - t0), cmd, failures,
                        a.smoke)
    (a.out / "RESULTS.md").write_text(text)
    print(f"wrote {a.out / 'RESULTS.md'} ({len(records)} records, "
          f"{(time.perf_counter() - t0) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

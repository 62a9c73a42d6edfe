"""Shared pieces of the refnlos benchmark suites: sizes (full vs smoke), the benchmark scenes,
error metrics, repeated timing and the subprocess helpers (fresh-process JIT timings, peak RSS).

Every suite records its numbers in ``benchmark.extra_info`` (medians over ``REPEATS`` runs,
plus the raw per-run values) so that :mod:`benchmarks.make_results` can build RESULTS.md from
one ``--benchmark-json`` file. Nothing here is imported by the package or by ``tests/``.
"""
from __future__ import annotations

import contextlib

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FLATLAND = Path(__file__).resolve().parents[1] / "scenes" / "flatland" / "article_scenes" / "fig10" / "Mid roughness.json"

#: REFNLOS_BENCH_SMOKE=1 shrinks every size so the whole suite runs in seconds (tests/).
SMOKE = os.environ.get("REFNLOS_BENCH_SMOKE", "") not in ("", "0")
#: Repeated runs per measurement; every reported figure is the median over them.
REPEATS = 1 if SMOKE else int(os.environ.get("REFNLOS_BENCH_REPEATS", "3"))


def size(full, smoke):
    """``smoke`` under REFNLOS_BENCH_SMOKE, else ``full``."""
    return smoke if SMOKE else full


# -- scenes -------------------------------------------------------------------------------------
def _with_capture(scene, **kw):
    return dataclasses.replace(scene, capture=dataclasses.replace(scene.capture, **kw))


def lens_scene():
    """NLOS scene with a dielectric in the hidden scene: Flatland's Line (40 cm diffuse segment
    at x = 0) seen through a glass circle (n = 1.5, r = 15 cm) at (0.55, 0)."""
    import refnlos
    from refnlos.scene.model import Circle, Dielectric

    base = refnlos.load_scene("Line")
    glass = Circle(center=(0.55, 0.0), radius_m=0.15, material=Dielectric(ior=1.5))
    return dataclasses.replace(base, name="Glass circle + Line", objects=base.objects + (glass,))


def rough_scene():
    """Flatland's fig10 "Mid roughness" configuration (rough-mirror segment, σ = 0.4)."""
    import refnlos

    if FLATLAND.is_file():
        sc = refnlos.load_scene(FLATLAND)
        return dataclasses.replace(sc, name="Mid roughness (fig10)")
    from refnlos.scene.model import RoughMirror

    base = refnlos.load_scene("Line")
    obj = dataclasses.replace(base.objects[0], material=RoughMirror(roughness=0.4))
    return dataclasses.replace(base, name="Mid roughness (TOML)", objects=(obj,))


def closed_scene():
    """Flatland's Line inside a diffuse enclosure (ρ = 0.5 ceiling, floor and back wall, the relay
    wall closing it): paths rarely escape, so the time window decides when they stop."""
    import refnlos
    from refnlos.scene.model import Diffuse, Segment

    base = refnlos.load_scene("Line")
    d = Diffuse(albedo=0.5)
    walls = (Segment(p0=(-1.5, 0.95), p1=(1.19, 0.95), material=d),
             Segment(p0=(1.19, -0.95), p1=(-1.5, -0.95), material=d),
             Segment(p0=(-1.5, -0.95), p1=(-1.5, 0.95), material=d))
    return dataclasses.replace(base, name="Line in a diffuse enclosure",
                               objects=base.objects + walls)


def scene(key: str):
    """A benchmark scene by key, with the Flatland capture defaults (bounces 3..11,
    Δt = 3 mm, 3333 bins, 64 SPADs)."""
    import refnlos

    builders = {"line": lambda: refnlos.load_scene("Line"),
                "three": lambda: refnlos.load_scene("Three segments"),
                "infinity": lambda: refnlos.load_scene("Infinity mirror"),
                "bunny": lambda: refnlos.load_scene("Bunny"),
                "lens": lens_scene, "rough": rough_scene, "closed": closed_scene}
    return builders[key]()


SCENES = ("line", "three", "infinity", "bunny", "lens", "rough")


def with_spads(sc, n_spads: int, n_bins: int | None = None):
    """``sc`` with ``n_spads`` SPADs (default span), and ``n_bins`` bins if given."""
    sc = dataclasses.replace(sc, spads=dataclasses.replace(sc.spads, count=int(n_spads),
                                                           points=None))
    if n_bins is not None:
        sc = _with_capture(sc, n_bins=int(n_bins))
    return sc


def with_capture(sc, **kw):
    return _with_capture(sc, **kw)


#: Smoke-size captures: 8 SPADs, 1500 bins over the same 10 m window (Δt = 6.7 mm: tal's pf
#: filter needs λ = 3 cm plus 3σ in frequency below Nyquist).
SMOKE_SPADS, SMOKE_BINS = 8, 1500


def shrink(sc, n_spads=None):
    """``sc`` itself, or under REFNLOS_BENCH_SMOKE a small capture over the same time window
    (``n_spads`` SPADs, default 8)."""
    if not SMOKE:
        return sc
    t_max = sc.capture.t_start_m + sc.capture.n_bins * sc.capture.delta_t_m
    sc = with_spads(sc, n_spads or SMOKE_SPADS)
    return _with_capture(sc, n_bins=SMOKE_BINS, delta_t_m=(t_max - sc.capture.t_start_m)
                         / SMOKE_BINS)


# -- metrics --------------------------------------------------------------------------------------
def rel_l2(a, ref) -> float:
    a = np.asarray(a, np.float64)
    ref = np.asarray(ref, np.float64)
    return float(np.linalg.norm(a - ref) / np.linalg.norm(ref))


def median(xs):
    return float(statistics.median(xs))


def spread(xs):
    """(min, max) of the runs behind a median, or None for fewer than 2 runs."""
    xs = [float(x) for x in xs if x is not None]
    return (min(xs), max(xs)) if len(xs) >= 2 else None


#: a gap of more than this factor between consecutive sorted runs splits them into two modes
BIMODAL_GAP = 2.0


def is_bimodal(xs, gap: float = BIMODAL_GAP) -> bool:
    """True when the sorted positive runs have a jump of more than ``gap``× between neighbours
    (e.g. [1.5, 1.7, 1.7, 13.5, 15.4]: two populations, the median is one of them by chance)."""
    v = sorted(float(x) for x in xs if x is not None and x > 0)
    return any(b > gap * a for a, b in zip(v[:-1], v[1:]))


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


#: Repeats of a point whose call takes less than SHORT_S (or of unknown duration): where the
#: scheduler noise of a shared machine matters most, a median of 5 still moved by ~2× between
#: runs of the same code (RESULTS.md's Line steady-state point at 250 paths: 616 µs, while a
#: quiet warm process takes ~0.23 ms).
SHORT_REPEATS, SHORT_S = 11, 0.5


def reps_for(time_s) -> int:
    """Repeats for a point whose call takes about ``time_s`` (None: unknown): SHORT_REPEATS
    while it is short (< SHORT_S), else REPEATS."""
    if SMOKE:
        return 1
    return max(REPEATS, SHORT_REPEATS) if (time_s is None or time_s < SHORT_S) else REPEATS


def timed(fn, repeats=None, warmup=0):
    """Run ``fn()`` ``warmup`` + ``repeats`` times; return (list of wall seconds, last result)."""
    repeats = REPEATS if repeats is None else repeats
    out = None
    for _ in range(warmup):
        out = fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return ts, out


def run_bench(benchmark, fn, rounds=None, warmup=1):
    """Time ``fn`` with pytest-benchmark (``rounds`` rounds after ``warmup``; with
    ``--benchmark-disable`` it runs once). Returns (results of the timed rounds, their wall
    seconds); the results' metadata carry the engine's own timings."""
    rounds = REPEATS if rounds is None else rounds
    results, walls = [], []

    def call():
        t0 = time.perf_counter()
        r = fn()
        walls.append(time.perf_counter() - t0)
        results.append(r)
        return r

    benchmark.pedantic(call, rounds=rounds, iterations=1, warmup_rounds=0 if SMOKE else warmup)
    k = min(rounds, len(results))
    return results[-k:], walls[-k:]


def interp_time_to(errors, times, target):
    """Log-log interpolated time at which an error curve first reaches ``target`` (None if
    never; the first time if already below at the first point)."""
    e = np.asarray(errors, float)
    t = np.asarray(times, float)
    below = np.nonzero(e <= target)[0]
    if len(below) == 0:
        return None
    i = int(below[0])
    if i == 0:
        return float(t[0])
    le0, le1 = np.log(e[i - 1]), np.log(e[i])
    lt0, lt1 = np.log(t[i - 1]), np.log(t[i])
    f = (np.log(target) - le0) / (le1 - le0) if le1 != le0 else 1.0
    return float(np.exp(lt0 + f * (lt1 - lt0)))


# -- subprocesses ---------------------------------------------------------------------------------
def run_python(code: str, env_extra=None, timeout=600) -> dict:
    """Run ``code`` in a fresh Python process (repository root on sys.path); its last stdout
    line must be a JSON object, which is returned (with ``wall_s`` of the whole process)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(env_extra or {})
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=timeout, cwd=str(ROOT))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"subprocess failed (rc {p.returncode}):\n{p.stderr[-3000:]}")
    out = json.loads(p.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    return out


def fresh_home():
    """A temporary HOME (Dr.Jit keeps its kernel cache in ~/.drjit) as a TemporaryDirectory."""
    return tempfile.TemporaryDirectory(prefix="refnlos-bench-home-")


@contextlib.contextmanager
def new_scene(on=True):
    """Every setup cache (memory and disk) empty for the block: the quadrature H, occluder
    lists, direction cells, BVH and prepared scene are rebuilt, as for a scene the engine has
    never seen (issue #32: a benchmark of an answer times its computation, not a lookup).
    Dr.Jit's compiled kernels are kept (compiling before timing is fair)."""
    if not on:
        yield
        return
    from refnlos.runtime import disk_cache
    from refnlos.transport import setup_cache

    old = os.environ.get(disk_cache.ENV_DIR)
    os.environ[disk_cache.ENV_DIR] = "off"
    setup_cache.clear()
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(disk_cache.ENV_DIR, None)
        else:
            os.environ[disk_cache.ENV_DIR] = old

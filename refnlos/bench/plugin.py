"""pytest plugin loaded into every benchmark pass of ``refnlos bench run`` / ``continuous``.

It must work in any tree that is measured, including an older commit whose ``refnlos`` has no
``bench`` package: ``refnlos bench`` copies this file as ``refnlos_bench_plugin.py`` into a
temporary folder on the pass's ``PYTHONPATH`` and loads it with ``-p refnlos_bench_plugin``.
So it imports nothing from ``refnlos.bench`` and only looks at ``refnlos`` modules that the
benchmarks themselves imported.

What it does:

- drops duplicate test items (pytest collects a ``bench_*.py`` file twice when it is named on
  the command line: once by ``benchmarks/conftest.py``, once as an explicit argument);
- records per benchmark row its **cache state** in ``extra_info["refnlos_cache_state"]``:
  measured from :data:`refnlos.transport.setup_cache.stats` and the calls of its ``clear``
  during the test (:func:`classify`: *new scene* when the caches were emptied or missed once
  per timed round, *cached* when they were hit once per round, *no set-up cache* when the
  timed call does not look them up, e.g. imaging), or, where that module is not there (an
  older tree, a suite that does not import refnlos), inferred from the test's name
  and parameters (``new_scene``/``cold`` → new scene, ``warm``/``cached`` → cached), with
  ``extra_info["refnlos_cache_source"]`` saying which;
- adds ``refnlos_pass`` to the JSON: the Dr.Jit backend and thread count, versions, the
  process id and the set-up cache folder;
- generates pytest-benchmark's ``machine_info`` itself, with the CPU read from
  ``/proc/cpuinfo`` (pytest-benchmark asks py-cpuinfo, which takes ~1.5 s per process: a
  third of a short pass).
"""
from __future__ import annotations

import os
import platform
import sys

import pytest

_STATE_KEY = "refnlos_cache_state"
_SOURCE_KEY = "refnlos_cache_source"


def pytest_collection_modifyitems(session, config, items):
    seen, keep = set(), []
    for it in items:
        if it.nodeid in seen:
            continue
        seen.add(it.nodeid)
        keep.append(it)
    if len(keep) != len(items):
        items[:] = keep


_CLEARS = [0]


def _setup_cache():
    """The measured tree's set-up cache module when the benchmarks imported refnlos (its
    ``clear`` wrapped once to count the calls), else None."""
    if "refnlos" not in sys.modules:
        return None
    try:
        import importlib

        mod = importlib.import_module("refnlos.transport.setup_cache")
    except Exception:   # noqa: BLE001 - an older tree without it: infer from the name
        return None
    clear = getattr(mod, "clear", None)
    if callable(clear) and not getattr(clear, "_refnlos_bench_counted", False):
        def counted(*a, **k):
            _CLEARS[0] += 1
            return clear(*a, **k)

        counted._refnlos_bench_counted = True
        mod.clear = counted
    return mod


def _cache_stats():
    mod = _setup_cache()
    st = getattr(mod, "stats", None) if mod is not None else None
    if not isinstance(st, dict):
        return None
    try:
        return {k: (int(v[0]), int(v[1])) for k, v in st.items()}
    except (TypeError, ValueError, IndexError):
        return None


def _rounds(bench):
    st = getattr(bench, "stats", None)
    inner = getattr(st, "stats", None)
    n = getattr(inner, "rounds", None)
    try:
        return int(n) if n is not None else None
    except (TypeError, ValueError):
        return None


def infer_from_name(name: str):
    """The cache state a test's name and parameters suggest, or None."""
    low = name.lower().replace("-", "_")
    if "new_scene" in low or "cold" in low or "uncached" in low:
        return "new scene"
    if "warm" in low or "cached" in low:
        return "cached"
    return None


def classify(before, after, rounds, clears=0):
    """The cache state of a benchmark's timed rounds from the set-up cache counters
    ``before`` / ``after`` its test ({cache: (hits, misses)}), its ``rounds`` and the number of
    ``setup_cache.clear()`` calls during the test: *new scene* when the caches were emptied or
    missed once per round, *cached* when they were hit once per round, else *no set-up cache*
    (the timed call does not look them up, e.g. a reconstruction)."""
    if before is None or after is None:
        return None
    rounds = max(int(rounds or 1), 1)
    if clears >= rounds:
        return "new scene"
    if any(after.get(k, (0, 0))[0] < h or after.get(k, (0, 0))[1] < m
           for k, (h, m) in before.items()):
        return "new scene"                      # the counters were reset: clear() ran
    d = {k: (after[k][0] - before.get(k, (0, 0))[0], after[k][1] - before.get(k, (0, 0))[1])
         for k in after}
    if max((m for _, m in d.values()), default=0) >= rounds:
        return "new scene"
    if sum(h for h, _ in d.values()) >= rounds:
        return "cached"
    return "no set-up cache"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    before = _cache_stats()
    clears0 = _CLEARS[0]
    yield
    bench = getattr(item, "funcargs", {}).get("benchmark")
    info = getattr(bench, "extra_info", None)
    if not isinstance(info, dict):
        return
    after = _cache_stats()
    if before is None and after is not None:    # refnlos imported by the test itself
        before = {k: (0, 0) for k in after}
    state = classify(before, after, _rounds(bench), _CLEARS[0] - clears0)
    if state is not None:
        info.setdefault(_STATE_KEY, state)
        info.setdefault(_SOURCE_KEY, "measured (refnlos.transport.setup_cache.stats)")
        return
    guess = infer_from_name(item.name)
    info.setdefault(_STATE_KEY, guess or "unknown")
    info.setdefault(_SOURCE_KEY, "inferred from the test name" if guess else
                    "unknown (no set-up cache counters, nothing in the name)")


def _pass_info():
    out = {"pid": os.getpid(), "python": platform.python_version(),
           "backend": os.environ.get("REFNLOS_BACKEND") or "llvm",
           "setup_cache_dir": os.environ.get("REFNLOS_SETUP_CACHE_DIR"), "threads": None,
           "drjit": None, "refnlos": None}
    dr = sys.modules.get("drjit")
    if dr is not None:
        try:
            out["threads"] = int(dr.thread_count())
        except Exception:   # noqa: BLE001 - a diagnostic, never a failure
            pass
        out["drjit"] = getattr(dr, "__version__", None)
    rn = sys.modules.get("refnlos")
    if rn is not None:
        out["refnlos"] = getattr(rn, "__version__", None)
        out["refnlos_path"] = os.path.dirname(getattr(rn, "__file__", "") or "")
    return out


def _cpu():
    cpu = {"brand_raw": platform.processor() or "unknown", "arch": platform.machine(),
           "count": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu["brand_raw"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return cpu


@pytest.hookimpl(tryfirst=True)
def pytest_benchmark_generate_machine_info(config):
    return {"node": platform.node(), "processor": platform.processor(),
            "machine": platform.machine(), "python_compiler": platform.python_compiler(),
            "python_implementation": platform.python_implementation(),
            "python_implementation_version": platform.python_version(),
            "python_version": platform.python_version(), "python_build": platform.python_build(),
            "release": platform.release(), "system": platform.system(), "cpu": _cpu()}


def pytest_benchmark_update_json(config, benchmarks, output_json):
    output_json["refnlos_pass"] = _pass_info()

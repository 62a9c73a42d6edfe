"""Regression benchmarks (issue #36, docs/regression.md): did anything get slower, less
accurate or worse at its job, beyond the noise?

- :mod:`refnlos.bench.run`: ``refnlos bench run`` — the benchmark suites in passes, every raw
  timing in one pytest-benchmark JSON file with commit, machine, backend, CPU load and cache
  state (:mod:`refnlos.bench.plugin` inside each pass);
- :mod:`refnlos.bench.compare`: ``refnlos bench compare`` — ratio, 95 % interval, significance
  test and the regression verdict (:mod:`refnlos.bench.stats`);
- :mod:`refnlos.bench.continuous`: ``refnlos bench continuous`` — two commits in temporary
  worktrees, interleaved passes, compared;
- :mod:`refnlos.bench.history`: ``refnlos bench history`` — each benchmark across commits;
- :mod:`refnlos.bench.accuracy`: ``refnlos validate --compare`` — validation cases that moved
  beyond their noise;
- :mod:`refnlos.bench.quality`: ``refnlos compare --baseline`` — methods that got worse.

The names below are imported on first use (``import refnlos.bench`` loads nothing heavy).
"""
_EXPORTS = {
    "bench_run": "run", "QUICK": "run",
    "compare_runs": "compare", "compare_files": "compare", "format_comparison": "compare",
    "parse_fail_on": "compare", "Threshold": "compare",
    "bench_continuous": "continuous",
    "write_history": "history", "history_rows": "history",
    "compare_results": "accuracy", "load_results": "accuracy", "format_results": "accuracy",
    "compare_tables": "quality", "read_results": "quality", "format_quality": "quality",
    "load_run": "files", "BenchError": "files",
    "mann_whitney": "stats", "bootstrap_ratio": "stats", "holm": "stats",
    "passes_needed": "stats",
}


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'refnlos.bench' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)

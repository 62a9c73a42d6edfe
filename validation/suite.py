"""``refnlos validate``: run every validation case and write the report.

Cases are registered with :func:`case` and grouped (``analytic``, ``mitsuba``, ``tal``,
``resolution``, ``convergence``, ``hard``). Each case is a function ``f(full: bool, out: Path) ->
CaseResult | list[CaseResult]``; ``full`` selects the larger sample counts. A failing case (or one
that raises) makes the command exit non-zero.
"""
from __future__ import annotations

import importlib
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Dict, List, Optional

from .report import CaseResult, write_report

_CASES: Dict[str, Callable] = {}
_GROUP_MODULES = ("validation.cases_analytic", "validation.convergence",
                  "validation.cases_mitsuba", "validation.cases_tal",
                  "validation.cases_resolution", "validation.cases_hard")


def case(name: str):
    """Register a validation case under ``name`` (``group/case``)."""

    def deco(fn):
        _CASES[name] = fn
        return fn

    return deco


def _load_groups() -> None:
    for mod in _GROUP_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:  # a missing dependency inside an existing module is an error
                raise


def registered_cases() -> List[str]:
    _load_groups()
    return sorted(_CASES)


def run_cases(names: Optional[List[str]] = None, *, full: bool = False,
              output: Path = Path("validation/report")) -> List[CaseResult]:
    _load_groups()
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    selected = sorted(_CASES) if not names else [
        n for n in sorted(_CASES) if any(n == s or n.startswith(s.rstrip("/") + "/")
                                         for s in names)]
    if names and not selected:
        raise ValueError(f"--case: no case matches {names}; cases: {', '.join(sorted(_CASES))}")
    # Validation never reads a result from a cache (issue #32): the set-up cache on disk is
    # off for the run, and the in-memory set-up caches are emptied before every case, so each
    # case computes its quadrature, shadow tables and cells itself.
    from refnlos.runtime import disk_cache
    from refnlos.transport import setup_cache

    old_dir = os.environ.get(disk_cache.ENV_DIR)
    os.environ[disk_cache.ENV_DIR] = "off"
    try:
        return _run_selected(selected, full, output, setup_cache)
    finally:
        if old_dir is None:
            os.environ.pop(disk_cache.ENV_DIR, None)
        else:
            os.environ[disk_cache.ENV_DIR] = old_dir


def _run_selected(selected, full, output, setup_cache) -> List[CaseResult]:
    results: List[CaseResult] = []
    for name in selected:
        setup_cache.clear()
        t0 = time.perf_counter()
        try:
            res = _CASES[name](full, output)
            res = res if isinstance(res, list) else [res]
        except Exception as e:  # a crashing case is a failing case, with its reason
            traceback.print_exc()
            res = [CaseResult(name, "-", "-", float("nan"), 0.0, error=f"{type(e).__name__}: {e}")]
        dt = time.perf_counter() - t0
        for r in res:
            if not r.seconds:
                r.seconds = dt / len(res)
            mark = "PASS" if r.passed else "FAIL"
            print(f"[{mark}] {r.name}: {r.metric} = {r.measured:.4g} (tol {r.tolerance:.4g}) "
                  f"{r.seconds:.1f}s", flush=True)
        results.extend(res)
    return results


def main(full: bool = False, output="validation/report", cases=None,
         allow_dirty: bool = False) -> int:
    """Run the cases and write the report. Writing the committed report
    (``validation/report``) needs a clean tree (measured code committed; see
    :mod:`validation.provenance`); any other output folder, or ``allow_dirty``, is stamped
    "uncommitted" when the tree is dirty."""
    from . import provenance as P

    committed = Path(output).resolve() == (P.ROOT / "validation" / "report").resolve()
    stamp = P.require_clean("validation/report/README.md",
                            allow_dirty=allow_dirty or not committed)
    t0 = time.perf_counter()
    results = run_cases(cases, full=full, output=Path(output))
    total = time.perf_counter() - t0
    path = write_report(results, output, total_s=total, mode="full" if full else "quick",
                        stamp=stamp)
    n_pass = sum(r.passed for r in results)
    print(f"{n_pass}/{len(results)} cases pass; report: {path}")
    return 0 if n_pass == len(results) else 1

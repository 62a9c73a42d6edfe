"""Which commit a report was generated from, and which code each report measures.

Every generated report (``validation/report/README.md``, ``docs/paper/README.md``,
``benchmarks/RESULTS.md``, ``docs/comparison/README.md``) carries ``git <40-hex sha>`` on its first line. A generator calls
:func:`require_clean` before any long work: it refuses a tree whose *measured* code has
uncommitted changes (the report outputs themselves may be dirty, they are being rewritten), unless
``allow_dirty`` (env ``REFNLOS_REPORT_ALLOW_DIRTY=1``, or an output folder other than the committed one), in which case the
stamp and every figure caption say "uncommitted".

``MEASURED_PATHS`` names, per report, the paths whose content the report's numbers depend on;
``tests/test_reports_fresh.py`` fails when any of them differs between the stamped commit and
HEAD.
"""
from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path
from typing import Dict, Optional, Tuple

ROOT = Path(__file__).resolve().parent.parent

#: the engine layers every report measures (scene → transport → capture → noise → imaging)
ENGINE = ("refnlos/scene", "refnlos/transport", "refnlos/imaging", "refnlos/capture.py",
          "refnlos/noise.py",
          "refnlos/api.py",       # render / reconstruct / load_scene as the reports call them
          "refnlos/runtime",      # the Dr.Jit backend choice (split out of transport/)
          "refnlos/materials",    # material kernels (sample / eval) the tracer compiles
          "refnlos/options.py")   # option names and aliases the loaders and kernels resolve

#: report file -> the paths it measures (git pathspecs relative to the repository root)
MEASURED_PATHS: Dict[str, Tuple[str, ...]] = {
    "validation/report/README.md": ENGINE + (
        "refnlos/io/hdf5.py",               # tal cases write/read captures in tal's format
        "validation/analytic.py", "validation/cases_analytic.py", "validation/cases_hard.py",
        "validation/cases_mitsuba.py", "validation/cases_resolution.py",
        "validation/cases_tal.py", "validation/convergence.py", "validation/extruded_mitsuba.py",
        "validation/tal_interop.py", "validation/suite.py", "validation/report.py",
        "validation/plots.py",
        "refnlos/plot/_figure.py"),         # save_figure of every case's figure
    "docs/paper/README.md": ENGINE + (
        "validation/paper.py", "validation/paper",        # one module, or the split package
        "validation/analytic.py",                         # laser_spot
        "refnlos/io/images.py",                         # tone_map of the display-only checks
        "refnlos/plot",                                 # plot_reconstruction / plot_H / plot_scene
        "scenes/flatland"),
    "benchmarks/RESULTS.md": ENGINE + (
        "validation/extruded_mitsuba.py",   # the mitransient peer's scene builder
        "validation/analytic.py",           # accuracy references of bench_accuracy
        # the suites make_results.py runs (not the by-hand scripts without tests,
        # bench_studio.py and bench_compare.py, which RESULTS.md does not report)
        "benchmarks/_common.py", "benchmarks/conftest.py", "benchmarks/make_results.py",
        "benchmarks/bench_accuracy.py", "benchmarks/bench_auto.py", "benchmarks/bench_bvh.py",
        "benchmarks/bench_imaging.py",
        "benchmarks/bench_jit.py", "benchmarks/bench_memory.py",
        "benchmarks/bench_mitransient.py", "benchmarks/bench_specialise.py",
        "benchmarks/bench_throughput.py", "benchmarks/bench_scaling.py",
        "benchmarks/bench_workloads.py",
        # bench_auto times `refnlos run` end to end: the CLI and the pictures it draws
        "refnlos/cli.py", "refnlos/plot"),
    # the method-comparison study (`refnlos compare docs/comparison/study.toml`): the engine, the
    # comparison harness that runs and scores it, and the study's own definition
    "docs/comparison/README.md": ENGINE + ("refnlos/compare", "docs/comparison/study.toml"),
}

#: measured paths that exist only on some branches (a module and the package it was split
#: into, code moved between layers): the stale-report test does not require them to exist
MAY_BE_ABSENT = ("refnlos/runtime", "refnlos/options.py", "validation/paper.py",
                 "validation/paper")

#: outputs of the generators: being rewritten, so their dirtiness does not count
OUTPUTS = ("validation/report", "docs/paper", "docs/comparison", "benchmarks/RESULTS.md", "benchmarks/results",
           ":(glob)benchmarks/*.png")

STAMP_RE = re.compile(r"\bgit ([0-9a-f]{7,40})\b")


def _git(*args: str, strip: bool = True) -> Optional[str]:
    try:
        p = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if p.returncode != 0:
        return None
    return p.stdout.strip() if strip else p.stdout


def head_commit() -> Optional[str]:
    """The full sha of HEAD, or None outside a git checkout."""
    return _git("rev-parse", "HEAD")


def dirty_paths(report: str) -> list:
    """Measured paths of ``report`` with uncommitted changes (tracked or untracked)."""
    out = _git("status", "--porcelain", "--", *MEASURED_PATHS[report], strip=False)
    return [] if not out else [ln[3:] for ln in out.splitlines() if ln.strip()]


def allow_dirty_env() -> bool:
    return os.environ.get("REFNLOS_REPORT_ALLOW_DIRTY", "") not in ("", "0")


def require_clean(report: str, allow_dirty: bool = False) -> str:
    """The stamp for ``report``: ``git <sha>`` from a clean tree, or ``git <sha> + uncommitted
    changes`` when ``allow_dirty``. Raises SystemExit (one line) on a dirty tree otherwise."""
    sha = head_commit()
    if sha is None:
        if allow_dirty or allow_dirty_env():
            return "git unknown (not a git checkout: uncommitted)"
        raise SystemExit(f"{report}: not in a git checkout, cannot stamp the report with a "
                         "commit; set REFNLOS_REPORT_ALLOW_DIRTY=1 to label it uncommitted")
    dirty = dirty_paths(report)
    if not dirty:
        return f"git {sha}"
    if allow_dirty or allow_dirty_env():
        return f"git {sha} + uncommitted changes"
    raise SystemExit(f"{report}: uncommitted changes in measured code ({', '.join(dirty[:5])}"
                     f"{' …' if len(dirty) > 5 else ''}); commit them first, or set "
                     "REFNLOS_REPORT_ALLOW_DIRTY=1 to label every figure 'uncommitted'")


def is_uncommitted(stamp: str) -> bool:
    return "uncommitted" in stamp


def stamped_commit(first_line: str) -> Optional[str]:
    """The sha in a report's first line (None if absent)."""
    m = STAMP_RE.search(first_line)
    return m.group(1) if m else None

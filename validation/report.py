"""Validation results and the Markdown report that lists them.

A case returns a :class:`CaseResult`: what was compared with what, the metric, the tolerance (with
the number k of standard errors it stands for, where it is statistical), the measured value, pass or
fail, the wall time, and the figures it drew. :func:`write_report` writes ``README.md`` with the
table and the PNGs beside it, atomically.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional


@dataclass
class CaseResult:
    """One validation case.

    Attributes
    ----------
    name : case id, e.g. ``analytic/segment_parallel/connect``.
    reference : what the result is compared against (``analytic quadrature``, ``mitransient``...).
    metric : what is measured (``rel. L2 of binned H``, ``max |z| per SPAD``...).
    measured : the measured value.
    tolerance : the pass threshold on ``measured`` (``measured <= tolerance`` passes unless
        ``higher_is_better``).
    k : the number of standard errors the tolerance stands for (None if not statistical).
    seconds : wall time of the case.
    figures : PNG file names (relative to the report folder).
    notes : free text (sample counts, settings).
    """

    name: str
    reference: str
    metric: str
    measured: float
    tolerance: float
    k: Optional[float] = None
    higher_is_better: bool = False
    seconds: float = 0.0
    figures: List[str] = field(default_factory=list)
    notes: str = ""
    error: Optional[str] = None

    @property
    def passed(self) -> bool:
        if self.error is not None or self.measured != self.measured:  # NaN fails
            return False
        if self.higher_is_better:
            return self.measured >= self.tolerance
        return self.measured <= self.tolerance


def _fmt(x: float) -> str:
    if x != x:
        return "NaN"
    if x == 0 or 1e-3 <= abs(x) < 1e4:
        return f"{x:.4g}"
    return f"{x:.3e}"


def render_markdown(results: List[CaseResult], *, title: str, total_s: float,
                    mode: str, stamp: str = "git unknown (uncommitted)") -> str:
    """The report text; its first line names the commit (``stamp``, see
    :func:`validation.provenance.require_clean`), and every figure is captioned "uncommitted"
    when the stamp says so."""
    dirty = "uncommitted" in stamp
    lines = [f"# {title} ({stamp})", "",
             f"Generated {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')} by "
             f"`refnlos validate --{mode}` on {platform.node() or 'this machine'} "
             f"({os.cpu_count()} cores, Python {platform.python_version()}). "
             f"Total wall time {total_s:.1f} s. "
             f"{sum(r.passed for r in results)}/{len(results)} cases pass.", "",
             "Statistical tolerances: where k is given, the threshold is k standard errors "
             "(normal tail; a t statistic from few seeds is either compared with the Student-t "
             "critical value of its degrees of freedom, named in its metric, or mapped to the "
             "normal score of the same tail probability, as its notes say); the standard error "
             "comes from independent seeds of the same run. Every other tolerance is stated with "
             "its origin in the case's notes.", "",
             "| case | reference | metric | tolerance | k | measured | pass | time (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        op = "≥" if r.higher_is_better else "≤"
        k = "" if r.k is None else f"{r.k:g}"
        status = "✅" if r.passed else ("❌ " + (r.error or ""))
        lines.append(f"| `{r.name}` | {r.reference} | {r.metric} | {op} {_fmt(r.tolerance)} | "
                     f"{k} | {_fmt(r.measured)} | {status} | {r.seconds:.1f} |")
    lines.append("")
    for r in results:
        if r.figures or r.notes:
            lines += [f"## {r.name}", ""]
            if r.notes:
                lines += [r.notes, ""]
            for f in r.figures:
                cap = f"{r.name} (uncommitted code)" if dirty else r.name
                lines += [f"![{cap}]({f})", ""]
    return "\n".join(lines)


def write_report(results: List[CaseResult], folder, *, title="refnlos validation report",
                 total_s: float = 0.0, mode: str = "quick",
                 stamp: str = "git unknown (uncommitted)") -> Path:
    """Write ``folder/README.md`` (atomically) and return its path. ``stamp``: the commit line
    from :func:`validation.provenance.require_clean`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    text = render_markdown(results, title=title, total_s=total_s, mode=mode, stamp=stamp)
    out = folder / "README.md"
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return out

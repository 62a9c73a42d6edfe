"""Validation results and the Markdown report that lists them.

A case returns a :class:`CaseResult`: what was compared with what, the metric, the tolerance (with
the number k of standard errors it stands for, where it is statistical), the measured value, pass or
fail, the wall time, and the figures it drew. :func:`write_report` writes ``README.md`` with the
table and the PNGs beside it, atomically, and ``results.json`` (:func:`results_json`: per case
name, metric, value, tolerance, pass, and its standard error where the case is statistical),
the baseline ``refnlos validate --compare BASE.json`` reads (refnlos/bench/accuracy.py).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple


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
    std_error : the standard error of ``measured`` where the case knows it (None: see
        :func:`standard_error` for how ``results.json`` then estimates it).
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
    std_error: Optional[float] = None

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


#: the seed noise an "L2 beyond seed noise" case names in its notes, and the SPAD rows its
#: companion case (the same name without "/l2") names in its own
_NOISE_L2 = re.compile(r"noise-predicted L2 ([0-9.]+(?:e[+-]?[0-9]+)?)")
_ROWS = re.compile(r"(\d+) rows \(SPADs\)")


def standard_error(r: CaseResult, companion_notes: str = "") -> Tuple[Optional[float],
                                                                       Optional[str]]:
    """(standard error of ``r.measured``, where it comes from), or (None, None).

    1. ``r.std_error`` when the case set it (``"case"``);
    2. where ``k`` is given the tolerance is k standard errors (the report's definition), so
       SE = |tolerance| / k (``"tolerance / k"``; for a max-|t| statistic that is the
       statistic's own scale, conservative for the spread of a maximum);
    3. an L2 "beyond seed noise" case, b = √(L2² − n²) with n the noise-predicted L2 of its
       notes: with D independent noisy bins, Var(L2²) ≈ (4 b² n² + 2 n⁴) / D, and SE(b) ≈
       √(b² + SD(L2²)) − b (SD(L2²) / 2b for a large b, SD(L2²)^½ at b = 0). D is taken as
       the number of SPAD rows (at least one noisy bin per row) that the companion case's
       notes name (``companion_notes``), else 1: an upper bound of the SE either way
       (``"seed noise of the L2 (notes), D = rows"``);
    4. otherwise None: the value has no noise estimate (deterministic estimators, counts, and
       fixed-seed statistics; ``refnlos validate --compare`` then reports any move beyond
       float rounding).
    """
    if _num(r.std_error) is not None:
        return float(r.std_error), "case"
    if _num(r.k) and _num(r.tolerance) is not None:
        return abs(float(r.tolerance)) / float(r.k), "tolerance / k"
    m = _NOISE_L2.search(r.notes or "")
    b = _num(r.measured)
    if m and "beyond" in r.metric and b is not None:
        n = float(m.group(1))
        rows = _ROWS.search(companion_notes or "")
        d = max(int(rows.group(1)), 1) if rows else 1
        b = max(b, 0.0)
        sd_l2sq = math.sqrt((4 * b * b * n * n + 2 * n ** 4) / d)
        return math.sqrt(b * b + sd_l2sq) - b, f"seed noise of the L2 (notes), D = {d}"
    return None, None


def _num(x) -> Optional[float]:
    """A finite number as a float (NumPy scalars included), else None."""
    if x is None or isinstance(x, (str, bytes)):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def results_json(results: List[CaseResult], *, mode: str = "quick",
                 stamp: str = "git unknown (uncommitted)", total_s: float = 0.0) -> dict:
    """The machine-readable results: per case ``name``, ``reference``, ``metric``, ``value``,
    ``tolerance``, ``higher_is_better``, ``k``, ``passed``, ``error``, ``standard_error`` and
    ``standard_error_source`` (:func:`standard_error`), ``seconds``; non-finite values are null
    with their text in ``value_text``."""
    cases = []
    notes = {r.name: r.notes for r in results}
    for r in results:
        se, src = standard_error(r, notes.get(r.name[:-3], "") if r.name.endswith("/l2")
                                 else "")
        v = _num(r.measured)
        cases.append(dict(name=r.name, reference=r.reference, metric=r.metric, value=v,
                          value_text=None if v is not None else str(r.measured),
                          tolerance=_num(r.tolerance),
                          higher_is_better=bool(r.higher_is_better), k=_num(r.k),
                          passed=bool(r.passed), error=None if r.error is None else str(r.error),
                          standard_error=_num(se), standard_error_source=src,
                          seconds=_num(r.seconds)))
    return {"format": "refnlos-validation-results", "version": 1, "stamp": stamp,
            "mode": mode, "generated": _dt.datetime.now().isoformat(timespec="seconds"),
            "machine": platform.node() or "unknown", "total_s": _num(total_s), "cases": cases}


def write_report(results: List[CaseResult], folder, *, title="refnlos validation report",
                 total_s: float = 0.0, mode: str = "quick",
                 stamp: str = "git unknown (uncommitted)") -> Path:
    """Write ``folder/README.md`` and ``folder/results.json`` (atomically) and return the
    README's path. ``stamp``: the commit line from :func:`validation.provenance.require_clean`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    text = render_markdown(results, title=title, total_s=total_s, mode=mode, stamp=stamp)
    out = folder / "README.md"
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    res = folder / "results.json"
    tmp = res.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results_json(results, mode=mode, stamp=stamp, total_s=total_s),
                              indent=1, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, res)
    return out

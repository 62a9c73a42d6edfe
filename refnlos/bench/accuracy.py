"""Accuracy baselines: ``refnlos validate --compare BASE.json`` (and ``refnlos bench accuracy
BASE.json NEW.json``) flags validation cases whose metric moved beyond its own statistical
noise, even while it still passes its tolerance.

The validation suite writes ``results.json`` beside its report (``validation/report.py``):
per case the metric's ``value``, ``tolerance``, direction, pass/fail and, where the case is
statistical, ``standard_error`` with its source. Per case present in both files:

- **with a standard error** (either side): z = (new − base) / √(SE_base² + SE_new²), the two
  runs' noise being independent. A move is *beyond the noise* when |z| exceeds the two-sided
  family-wise 5 % critical value over the cases compared (Bonferroni: z > 3.6 for 139 cases;
  ``z_crit`` overrides it) and the move is larger than the float-rounding floor below.
- **without one** (deterministic estimators, counts, fixed-seed statistics whose noise the
  case does not report): the case gives the same value run to run up to float rounding
  (docs/reproducibility.md), so any move larger than the floor max(1e-4 × |value|,
  1 % × |tolerance|) is reported; the verdict says "no noise estimate".

A move toward failing is a **drift** (exit status 1), a move away is *better* (reported);
a case that passed and now fails, or that is missing from the new run, is also reported and
fails the comparison.
"""
from __future__ import annotations

import math
from pathlib import Path
from statistics import NormalDist
from typing import List, Optional

from .files import BenchError, read_json

#: Relative float-rounding floor of a move (of the larger |value|).
REL_FLOOR = 1e-4
#: Floor of a move as a share of the case's tolerance.
TOL_FLOOR = 0.01
ALPHA = 0.05


def load_results(path) -> dict:
    """A validation ``results.json`` (or the report folder holding one), checked.

    Raises
    ------
    BenchError
        naming the file and what is missing, and how to make one.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    data = read_json(p, "validation results")
    if not isinstance(data, dict) or data.get("format") != "refnlos-validation-results":
        raise BenchError(f"validation results {p}: not a refnlos validation results.json "
                         "(field 'format' is not 'refnlos-validation-results'); it is written "
                         "by `refnlos validate -o DIR` as DIR/results.json")
    cases = data.get("cases")
    if not isinstance(cases, list):
        raise BenchError(f"validation results {p}: no 'cases' list")
    for i, c in enumerate(cases):
        if not isinstance(c, dict) or not c.get("name"):
            raise BenchError(f"validation results {p}: cases[{i}] has no 'name'")
        for key in ("value", "tolerance"):
            if c.get(key) is not None and not isinstance(c[key], (int, float)):
                raise BenchError(f"validation results {p}: case {c['name']!r}: '{key}' must be "
                                 "a number or null")
    return data


def z_critical(n_cases: int, alpha: float = ALPHA) -> float:
    """Two-sided Bonferroni critical value of |z| over ``n_cases`` cases."""
    return NormalDist().inv_cdf(1 - alpha / (2 * max(n_cases, 1)))


def _worse(c: dict, delta: float) -> bool:
    return delta < 0 if c.get("higher_is_better") else delta > 0


def compare_results(base: dict, new: dict, *, z_crit: Optional[float] = None,
                    alpha: float = ALPHA) -> dict:
    """Compare two validation results (dicts from :func:`load_results`).

    Returns
    -------
    dict
        ``rows`` (per case: ``name``, ``metric``, ``base``, ``new``, ``tolerance``, ``delta``,
        ``se`` (combined, or None), ``z``, ``floor``, ``verdict``: drift | better | same |
        newly failing | fixed | missing in new | new case | error), ``drifts`` (names that fail
        the comparison), ``z_crit``, ``compared``.
    """
    bc = {c["name"]: c for c in base["cases"]}
    nc = {c["name"]: c for c in new["cases"]}
    both = [n for n in sorted(bc) if n in nc]
    zc = z_crit if z_crit is not None else z_critical(len(both), alpha)
    rows: List[dict] = []
    for name in sorted(set(bc) | set(nc)):
        b, n = bc.get(name), nc.get(name)
        if n is None:
            rows.append(dict(name=name, metric=b.get("metric"), verdict="missing in new"))
            continue
        if b is None:
            rows.append(dict(name=name, metric=n.get("metric"), verdict="new case"))
            continue
        row = dict(name=name, metric=n.get("metric"), base=b.get("value"), new=n.get("value"),
                   tolerance=n.get("tolerance"), passed_base=bool(b.get("passed")),
                   passed_new=bool(n.get("passed")), delta=None, se=None, z=None, floor=None,
                   se_source=n.get("standard_error_source") or b.get("standard_error_source"))
        if b.get("passed") and not n.get("passed"):
            row["verdict"] = "newly failing"
        elif not b.get("passed") and n.get("passed"):
            row["verdict"] = "fixed"
        else:
            row["verdict"] = "same"
        bv, nv = b.get("value"), n.get("value")
        if bv is None or nv is None:
            if row["verdict"] == "same" and (bv is None) != (nv is None):
                row["verdict"] = "error" if nv is None else "fixed"
            rows.append(row)
            continue
        delta = float(nv) - float(bv)
        tol = n.get("tolerance") if n.get("tolerance") is not None else b.get("tolerance")
        floor = max(REL_FLOOR * max(abs(bv), abs(nv)), TOL_FLOOR * abs(tol or 0.0))
        ses = [c.get("standard_error") for c in (b, n) if c.get("standard_error") is not None]
        se = math.sqrt(sum(s * s for s in ses) * (2 / len(ses))) if ses else None
        row.update(delta=delta, floor=floor, se=se)
        moved = abs(delta) > floor
        if se is not None and se > 0:
            z = delta / se
            row["z"] = z
            moved = moved and abs(z) > zc
        if moved and row["verdict"] == "same":
            row["verdict"] = "drift" if _worse(n, delta) else "better"
            if se is None:
                row["verdict"] += " (no noise estimate)"
        rows.append(row)
    fails = {"drift", "drift (no noise estimate)", "newly failing", "missing in new", "error"}
    drifts = [r["name"] for r in rows if r["verdict"] in fails]
    return dict(rows=rows, drifts=drifts, z_crit=zc, compared=len(both),
                base_stamp=base.get("stamp"), new_stamp=new.get("stamp"))


def _g(x) -> str:
    if x is None:
        return "n/a"
    return f"{x:.4g}"


def format_results(cmp: dict, *, all_rows: bool = False) -> str:
    """The comparison as text: every case that moved (``all_rows``: every case), then the
    rule and the verdict."""
    rows = [r for r in cmp["rows"] if all_rows or r["verdict"] != "same"]
    head = ("case", "base", "new", "tolerance", "change", "noise (SE)", "z", "verdict")
    table = []
    for r in rows:
        table.append((r["name"], _g(r.get("base")), _g(r.get("new")), _g(r.get("tolerance")),
                      "n/a" if r.get("delta") is None else f"{r['delta']:+.3g}",
                      "none" if r.get("se") is None else f"{r['se']:.3g}",
                      "" if r.get("z") is None else f"{r['z']:+.1f}", r["verdict"]))
    lines = []
    if table:
        widths = [max(len(str(x[i])) for x in [head] + table) for i in range(len(head))]
        lines.append("  ".join(c.ljust(w) for c, w in zip(head, widths)).rstrip())
        lines.append("  ".join("-" * w for w in widths))
        lines += ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip()
                  for row in table]
        lines.append("")
    lines.append(f"rule: a case moved when |change| > max({REL_FLOOR:g} x |value|, "
                 f"{TOL_FLOOR:.0%} of its tolerance) and, where it has a standard error, "
                 f"|z| > {cmp['z_crit']:.2f} (family-wise 5% over {cmp['compared']} cases); "
                 "drift = toward failing")
    if cmp["drifts"]:
        lines.append(f"{len(cmp['drifts'])} case{'' if len(cmp['drifts']) == 1 else 's'} got "
                     "worse: " + ", ".join(cmp["drifts"]))
    else:
        lines.append(f"no case moved toward failing beyond its noise ({cmp['compared']} "
                     "compared)")
    return "\n".join(lines)


def compare_files(base_path, new_path, **kw) -> dict:
    """:func:`compare_results` of two results files (or report folders)."""
    return compare_results(load_results(base_path), load_results(new_path), **kw)

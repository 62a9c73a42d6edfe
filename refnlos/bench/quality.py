"""Method-quality baselines: ``refnlos compare STUDY.toml -o NEW --baseline OLD/results.parquet``
(and ``refnlos bench quality OLD/results.parquet NEW/results.parquet``) flags, per method and
metric, the changes of a method's quality between two runs of a study.

Both tables are the tidy ``results.parquet`` of ``refnlos compare`` (refnlos/compare/results.py).
The cells are matched by what they measure — scene (and its parameters), capture condition,
sensor condition, method label, seed and metric — not by ``cell_id``, which changes with the
method's code. Failed or timed-out cells count with their metric's worst value (as in the
study report, :func:`refnlos.compare.report.with_failures`): a method that now crashes on a
scene got worse there. Quality and one-sided metrics are compared (``roles``); cost metrics
(run time, memory) are left to ``refnlos bench``.

Per group — each (method, metric) over every matched cell, and each (method, metric, scene)
(``by``) — the paired differences new − base are signed so that positive is better and
summarised by :func:`refnlos.compare.stats.paired`: the median difference with its 95 % bootstrap
interval and the two-sided Wilcoxon signed-rank p-value. A change is flagged when the
**bootstrap interval excludes zero** and the **Holm-adjusted p < 0.05** (Holm within each level:
the overall groups, the per-scene groups), the rule the study report uses for "separated".
*Worse* fails the comparison (exit status 1); *better* is reported. Use case: "my new version
of the method got worse on occluded scenes" shows as a worse (method, metric, scene) group.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

from .files import BenchError, write_text

#: What identifies a cell's measurement across two runs of a study (besides method + metric).
KEY_COLUMNS = ("scene", "scene_params", "spads", "aperture_m", "delta_t_m", "n_bins", "mode",
               "bounce_min", "bounce_max", "estimator", "samples", "weighting", "photons",
               "sensor", "jitter_ps", "dark_counts_per_bin", "photons_unit", "background_cps",
               "method", "seed", "metric")
REQUIRED = ("scene", "method", "seed", "metric", "value", "status")
ROLES = ("quality", "one-sided")
ALPHA = 0.05


def read_results(path):
    """A study's results table: a ``results.parquet`` / ``.csv`` file or the study folder.

    Raises
    ------
    BenchError
        when the file is missing, unreadable or lacks a required column.
    """
    import pandas as pd

    p = Path(path)
    if p.is_dir():
        cand = [p / "results.parquet", p / "results.csv"]
        p = next((c for c in cand if c.is_file()), cand[0])
    if not p.is_file():
        raise BenchError(f"--baseline {path}: no such results table (give OLD/results.parquet "
                         "written by `refnlos compare`)")
    try:
        df = pd.read_parquet(p) if p.suffix == ".parquet" else pd.read_csv(p)
    except Exception as e:  # noqa: BLE001 - pyarrow / pandas raise many types
        raise BenchError(f"results table {p}: cannot be read ({type(e).__name__}: {e})") \
            from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise BenchError(f"results table {p}: missing column(s) {', '.join(missing)}; give a "
                         "results.parquet written by `refnlos compare`")
    return df


def _scored(df, roles):
    """The rows that score a method (``roles``), failed cells as their metrics' worst values."""
    from ..compare.metrics import metric_info
    from ..compare.report import with_failures

    df = df.copy()
    for col, default in (("control", ""), ("role", ""), ("better", ""), ("unit", "")):
        if col not in df.columns:
            df[col] = default
    df["control"] = df["control"].fillna("")
    ok = df[df.status == "ok"]
    full = with_failures(df, ok).reset_index(drop=True)   # failed cells: worst values

    def fill(col, attr):        # the failed cells' rows carry the error row's empty columns
        miss = full[col].isna() | (full[col].astype(str) == "")
        if miss.any():
            full.loc[miss, col] = full.loc[miss, "metric"].map(
                lambda m: getattr(metric_info(m), attr, "") if metric_info(m) else "")

    fill("role", "role")
    fill("better", "better")
    fill("unit", "unit")
    return full[full.role.isin(tuple(roles))]


def _keyed(df, keys):
    """``df`` with ``_key``: a 64-bit hash of the key columns (numbers as float64, NaN equal to
    NaN; text as str), the same for the same measurement in a Parquet or a CSV table."""
    import pandas as pd

    cols = {}
    for c in keys:
        col = df[c]
        if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
            cols[c] = col.astype("float64")
        else:
            cols[c] = col.astype(object).where(col.notna(), "").astype(str)
    out = df.copy()
    out["_key"] = pd.util.hash_pandas_object(pd.DataFrame(cols), index=False).to_numpy()
    return out


def compare_tables(base, new, *, by: Sequence[str] = ("scene",), roles: Sequence[str] = ROLES,
                   alpha: float = ALPHA, seed: int = 0) -> dict:
    """Compare two study tables (pandas DataFrames as :func:`read_results` returns).

    Returns
    -------
    dict
        ``rows`` (per group: ``level`` ("all" or the ``by`` column), ``method``, ``metric``,
        ``where`` (the ``by`` value or "all"), ``unit``, ``better``, ``n`` (pairs),
        ``median_diff`` (new − base, positive = better), ``lo``, ``hi``, ``p``, ``p_holm``,
        ``wins`` (pairs where new is better), ``losses``, ``inf``, ``verdict``: worse | better |
        not separated | same), ``worse`` (the worse rows), ``matched`` (pairs), ``only_base``,
        ``only_new`` (unmatched measurements).
    """
    from ..compare.stats import holm, paired

    b = _scored(base, roles)
    n = _scored(new, roles)
    keys = [c for c in KEY_COLUMNS if c in b.columns and c in n.columns]
    b, n = _keyed(b, keys), _keyed(n, keys)
    b = b.drop_duplicates("_key")
    n = n.drop_duplicates("_key")
    cols = ["_key", "method", "metric", "value", "better"] + [c for c in ("unit",) if c in
                                                               n.columns] + \
        [c for c in by if c in n.columns and c not in ("method", "metric")]
    m = n[cols].merge(b[["_key", "value"]], on="_key", suffixes=("_new", "_base"))
    if m.empty:
        raise BenchError("the baseline and the new table have no measurement in common "
                         "(scene, conditions, method, seed, metric): was the baseline run on "
                         "another study?")
    rows = []
    levels = [("all", None)] + [(c, c) for c in by if c in m.columns]
    for level, col in levels:
        group_cols = ["method", "metric"] + ([col] if col else [])
        part = []
        for gkey, g in m.groupby(group_cols, sort=True):
            gkey = gkey if isinstance(gkey, tuple) else (gkey,)
            better = str(g["better"].iloc[0])
            sg = 1.0 if better == "higher" else -1.0
            r = paired(sg * g["value_new"].to_numpy(float), sg * g["value_base"].to_numpy(float),
                       seed=seed)
            part.append(dict(level=level, method=gkey[0], metric=gkey[1],
                             where=str(gkey[2]) if col else "all",
                             unit=str(g["unit"].iloc[0]) if "unit" in g else "",
                             better=better, n=r["n"], median_diff=r["median_diff"], lo=r["lo"],
                             hi=r["hi"], p=r["p"], wins=r["wins"], losses=r["losses"],
                             inf=r["inf"]))
        adj = holm([r["p"] for r in part])
        for r, pa in zip(part, adj):
            r["p_holm"] = float(pa)
            sig = bool(math.isfinite(pa) and pa < alpha)
            if r["wins"] == 0 and r["losses"] == 0:
                r["verdict"] = "same"
            elif sig and r["hi"] < 0:
                r["verdict"] = "worse"
            elif sig and r["lo"] > 0:
                r["verdict"] = "better"
            else:
                r["verdict"] = "not separated"
        rows += part
    worse = [r for r in rows if r["verdict"] == "worse"]
    return dict(rows=rows, worse=worse, matched=int(len(m)),
                only_base=int((~b["_key"].isin(n["_key"])).sum()),
                only_new=int((~n["_key"].isin(b["_key"])).sum()), alpha=alpha,
                by=[c for c in by if c in m.columns])


def _fmt(v, unit):
    from ..compare.report import _fmt as f

    return f(v, unit)


def format_quality(cmp: dict, *, all_rows: bool = False) -> str:
    """The flagged groups (``all_rows``: every group) as a Markdown table, then the rule and
    the verdict."""
    rows = cmp["rows"] if all_rows else [r for r in cmp["rows"] if r["verdict"] in
                                         ("worse", "better")]
    rows = sorted(rows, key=lambda r: (r["verdict"] != "worse", r["level"] != "all",
                                       r["method"], r["metric"], r["where"]))
    lines = [f"Baseline comparison: {cmp['matched']} matched measurements "
             f"({cmp['only_base']} only in the baseline, {cmp['only_new']} only in the new run).",
             ""]
    if rows:
        lines += ["| verdict | method | metric | where | pairs | median change (new − base) "
                  "[95% CI] | new better / worse | p (Holm) |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            sg = 1.0 if r["better"] == "higher" else -1.0
            if r["inf"]:
                change = "∞ involved: sign only"
            else:
                lo, hi = sorted((sg * r["lo"], sg * r["hi"]))
                change = (f"{_fmt(sg * r['median_diff'], r['unit'])} [{_fmt(lo, r['unit'])}, "
                          f"{_fmt(hi, r['unit'])}] ({r['better']} is better)")
            lines.append(f"| {r['verdict']} | {r['method']} | {r['metric']} | "
                         f"{r['where'] if r['level'] == 'all' else r['level'] + ' ' + r['where']}"
                         f" | {r['n']} | {change} | {r['wins']} / {r['losses']} | "
                         f"{r['p_holm']:.2g} |")
        lines.append("")
    lines.append(f"Rule: per method and metric (all cells, and per {', '.join(cmp['by']) or '-'}),"
                 " a change is flagged when the 95 % bootstrap interval of the median paired "
                 "difference excludes 0 and the Holm-adjusted Wilcoxon signed-rank p < "
                 f"{cmp['alpha']:g} (Holm within each level); failed cells count as the "
                 "metric's worst value.")
    if cmp["worse"]:
        items = sorted({(r["method"], r["metric"], r["where"]) for r in cmp["worse"]})
        lines.append(f"{len(items)} worse: " + "; ".join(
            f"{m} {k}" + ("" if w == "all" else f" on {w}") for m, k, w in items))
    else:
        lines.append("No method got worse beyond the seed and scene spread.")
    return "\n".join(lines)


def compare_files(base_path, new_path, **kw) -> dict:
    """:func:`compare_tables` of two results tables (files or study folders)."""
    return compare_tables(read_results(base_path), read_results(new_path), **kw)


def write_baseline_report(cmp: dict, out_dir, base_path) -> Path:
    """``out_dir/baseline.md`` (the flagged groups) and ``out_dir/baseline.csv`` (every group),
    written atomically; returns the Markdown path."""
    import pandas as pd

    out_dir = Path(out_dir)
    text = f"# Against the baseline {base_path}\n\n" + format_quality(cmp) + "\n"
    md = write_text(out_dir / "baseline.md", text)
    write_text(out_dir / "baseline.csv", pd.DataFrame(cmp["rows"]).to_csv(index=False))
    return md

"""``refnlos bench history RUN.json… -o DIR``: each benchmark across commits, per machine.

The runs are ordered by their commit's time (pytest-benchmark's ``commit_info.time``), then by
the time they were measured. For every benchmark the history is one line per machine: the
median round time at each run with its 95 % bootstrap interval; a point where the change from
the previous run of the same machine is a regression by the rule of
:mod:`refnlos.bench.compare` is drawn in red and listed. Written into ``DIR``:

- ``history.csv``: benchmark, machine, run label, commit, dirty, commit time, measured time,
  rounds, median, lo, hi (seconds), regression (against the previous run of that machine);
- ``plots/NN.png``: one figure per benchmark (log time axis);
- ``index.html``: the figures with their names and the regressions found, openable from disk.
"""
from __future__ import annotations

import html
import math
import re
from pathlib import Path
from typing import List, Sequence

import numpy as np

from .files import BenchError, bench_key, load_run, machine_key, run_label, write_text
from . import stats as S


def _sort_key(run: dict):
    ci = run.get("commit_info") or {}
    return (str(ci.get("time") or ""), str(run.get("datetime") or ""))


def history_rows(runs: Sequence[dict], fail_on=None, *, n_boot: int = S.N_BOOT) -> List[dict]:
    """Tidy rows of the history (module docstring) of ``runs`` (run-file dicts, any order)."""
    from .compare import compare_runs

    runs = sorted(runs, key=_sort_key)
    rows = []
    last_by_machine = {}
    for i, run in enumerate(runs):
        mk = machine_key(run)
        prev = last_by_machine.get(mk)
        regress = set()
        if prev is not None:
            regress = set(compare_runs(prev, run, fail_on, n_boot=n_boot)["regressions"])
        last_by_machine[mk] = run
        ci = run.get("commit_info") or {}
        ref = run.get("refnlos") or {}
        for b in run["benchmarks"]:
            data = np.asarray(b["stats"]["data"], float)
            pp = (b.get("extra_info") or {}).get("refnlos_rounds_per_pass")
            med, lo, hi = _median_ci(data, pp, n_boot, seed=i)
            rows.append(dict(benchmark=bench_key(b), group=b.get("group"), machine=mk,
                             run=i, label=run_label(run),
                             commit=ref.get("commit") or ci.get("id"),
                             dirty=bool(ref.get("dirty", ci.get("dirty"))),
                             commit_time=ci.get("time"), measured=run.get("datetime"),
                             rounds=int(data.size), median=med, lo=lo, hi=hi,
                             regression=bench_key(b) in regress))
    return rows


def _median_ci(data, pp, n_boot, seed):
    """The median of ``data`` and its 95 % (two-stage) bootstrap interval."""
    passes = S.split_passes(data, pp)
    med = float(np.median(data))
    if data.size < 2:
        return med, med, med
    rng = np.random.default_rng(seed)
    m = np.sort(np.median(S._resample(passes, n_boot, rng), axis=1))
    return med, float(m[int(0.025 * (n_boot - 1))]), float(m[int(math.ceil(0.975 *
                                                                           (n_boot - 1)))])


def _csv(rows) -> str:
    cols = ["benchmark", "machine", "label", "commit", "dirty", "commit_time", "measured",
            "rounds", "median", "lo", "hi", "regression"]

    def cell(v):
        t = "" if v is None else str(v)
        return '"' + t.replace('"', '""') + '"' if any(c in t for c in ',"\n') else t

    return "\n".join([",".join(cols)] + [",".join(cell(r[c]) for c in cols) for r in rows]) + "\n"


def _slug(i: int, name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9]+", "-", name.rsplit("/", 1)[-1]).strip("-")[:60]
    return f"{i:03d}-{s}.png"


def plot_history(rows: Sequence[dict], out_dir) -> List[Path]:
    """One PNG per benchmark under ``out_dir/plots`` (matplotlib's Agg canvas, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    (out_dir / "plots").mkdir(parents=True, exist_ok=True)
    names = sorted({r["benchmark"] for r in rows})
    labels = {}
    for r in rows:
        labels[r["run"]] = r["label"]
    xs = sorted(labels)
    paths = []
    for i, name in enumerate(names):
        fig = Figure(figsize=(max(5.0, 0.6 * len(xs) + 2.5), 3.2), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        for mk in sorted({r["machine"] for r in rows if r["benchmark"] == name}):
            pts = [r for r in rows if r["benchmark"] == name and r["machine"] == mk]
            x = [xs.index(r["run"]) for r in pts]
            med = np.array([r["median"] for r in pts])
            err = np.array([[r["median"] - r["lo"] for r in pts], [r["hi"] - r["median"]
                                                                    for r in pts]])
            ax.errorbar(x, med, yerr=err, marker="o", ms=4, capsize=3, lw=1, label=mk)
            bad = [(xx, r["median"]) for xx, r in zip(x, pts) if r["regression"]]
            if bad:
                ax.plot([b[0] for b in bad], [b[1] for b in bad], "o", ms=11, mfc="none",
                        mec="red", mew=2, label="regression")
        ax.set_yscale("log")
        ax.set_xticks(range(len(xs)))
        ax.set_xticklabels([labels[x] for x in xs], rotation=30, ha="right", fontsize=7)
        ax.set_ylabel("median round time (s)")
        ax.set_title(name.rsplit("/", 1)[-1], fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        p = out_dir / "plots" / _slug(i, name)
        from ..io._atomic import atomic_path

        with atomic_path(p) as tmp:
            fig.savefig(tmp, format="png")
        paths.append(p)
    return paths


def write_history(run_paths: Sequence, out_dir, fail_on=None) -> dict:
    """Read the run files, write ``history.csv``, the plots and ``index.html`` into
    ``out_dir``.

    Returns
    -------
    dict
        ``rows``, ``plots`` (paths), ``index`` (path), ``regressions`` ((label, benchmark)
        pairs).
    """
    if not run_paths:
        raise BenchError("history: give at least one run file")
    runs = [load_run(p) for p in run_paths]
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise BenchError(f"-o {out_dir}: exists and is not a folder; give a folder name")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = history_rows(runs, fail_on)
    write_text(out_dir / "history.csv", _csv(rows))
    plots = plot_history(rows, out_dir)
    names = sorted({r["benchmark"] for r in rows})
    regressions = [(r["label"], r["benchmark"]) for r in rows if r["regression"]]
    parts = ["<!doctype html><meta charset='utf-8'><title>refnlos benchmark history</title>",
             "<h1>refnlos benchmark history</h1>",
             f"<p>{len(runs)} runs, {len(names)} benchmarks. Points: median round time with "
             "its 95 % bootstrap interval; red rings: a regression against the previous run "
             "of the same machine (refnlos bench compare's rule).</p>"]
    if regressions:
        parts.append("<h2>Regressions</h2><ul>" + "".join(
            f"<li>{html.escape(lbl)}: {html.escape(b)}</li>" for lbl, b in regressions) +
            "</ul>")
    for name, p in zip(names, plots):
        parts.append(f"<h3>{html.escape(name)}</h3><img src='plots/{html.escape(p.name)}'>")
    index = write_text(out_dir / "index.html", "\n".join(parts) + "\n")
    return dict(rows=rows, plots=plots, index=index, regressions=regressions)

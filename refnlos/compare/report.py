"""The study report: Markdown with PNG plots, regenerated from the results table alone.

``write_report(out_dir)`` reads ``results.parquet`` (and ``study.json`` for provenance and the
kept images listed in the table's ``image`` column) and writes ``README.md`` plus
``plots/*.png``: each metric against the photon budget per method (median over scenes and
seeds, one panel per jitter), image mosaics scene × method at the best and the worst sensor
condition, the measured two-point resolution on resolution targets, and conclusions whose every
number is computed from the table here.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .metrics import HIGHER_IS_BETTER, IMAGE_METRICS, UNITS
from .results import read_table


def _sensor_order(df):
    s = df.drop_duplicates("sensor")[["sensor", "photons"]]
    s = s.assign(key=s["photons"].fillna(np.inf)).sort_values("key")
    return list(s["sensor"])


def _fmt(v, unit=""):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, float) and math.isinf(v):
        return "∞"
    if unit == "m":
        return f"{v * 100:.2f} cm"
    if abs(v) >= 100 or (abs(v) < 1e-2 and v != 0):
        return f"{v:.3g}"
    return f"{v:.3f}"


def _plot_metric(df, metric, path, sensors):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df[(df.metric == metric) & (df.status == "ok")]
    jit = sorted(d.jitter_ps.unique())
    fig, axes = plt.subplots(1, len(jit), figsize=(4.2 * len(jit), 3.2), squeeze=False,
                             sharey=True)
    for ax, j in zip(axes[0], jit):
        dj = d[d.jitter_ps == j]
        for m in sorted(dj.method.unique()):
            med = dj[dj.method == m].replace([np.inf], np.nan).groupby("sensor")["value"].median()
            ys = [med.get(s, np.nan) for s in sensors]
            ax.plot(range(len(sensors)), ys, marker="o", label=m)
        ax.set_xticks(range(len(sensors)))
        ax.set_xticklabels(sensors, rotation=0, fontsize=8)
        ax.set_xlabel("photon budget M_p")
        ax.set_title(f"jitter {j:g} ps", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"{metric} [{UNITS.get(metric, '1')}]")
    axes[0][-1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _mosaic(df, out_dir, sensor, jitter, path, seed):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = df[(df.sensor == sensor) & (df.jitter_ps == jitter) & (df.seed == seed) &
           (df.image != "")].drop_duplicates("cell_id")
    scenes = sorted(d.scene.unique())[:12]
    methods = sorted(d.method.unique())
    if not scenes or not methods:
        return False
    study = json.loads((out_dir / "study.json").read_text()) if (out_dir /
                                                                 "study.json").is_file() else {}
    ext = study.get("grid", {}).get("extent")
    fig, axes = plt.subplots(len(scenes), len(methods), squeeze=False,
                             figsize=(1.5 * len(methods), 1.5 * len(scenes)))
    for i, s in enumerate(scenes):
        for j, m in enumerate(methods):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            row = d[(d.scene == s) & (d.method == m)]
            if len(row) and (out_dir / row.image.iloc[0]).is_file():
                img = np.load(out_dir / row.image.iloc[0]).astype(np.float32)
                img = np.maximum(img, 0)
                img = img / img.max() if img.max() > 0 else img
                ax.imshow(img, origin="lower", cmap="hot", extent=ext, vmin=0, vmax=1)
            if i == 0:
                ax.set_title(m, fontsize=7)
            if j == 0:
                ax.set_ylabel(s[:18], fontsize=6)
    fig.tight_layout(pad=0.2)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return True


def _median_table(df, sensor, jitter, metrics):
    d = df[(df.sensor == sensor) & (df.jitter_ps == jitter) & (df.status == "ok")]
    g = d.groupby(["method", "metric"])["value"].median().unstack()
    return g[[m for m in metrics if m in g.columns]]


def two_point_resolution(df, dip: float):
    """method × sensor × jitter → smallest separation (metres) whose median contrast over seeds
    is ≥ ``dip`` (NaN: none resolved); from the ``two_point_contrast`` rows."""
    d = df[(df.metric == "two_point_contrast") & (df.status == "ok") &
           df.separation_m.notna()]
    if d.empty:
        return None
    med = d.groupby(["method", "sensor", "jitter_ps", "separation_m"])["value"].median()
    res = med[med >= dip].reset_index().groupby(["method", "sensor", "jitter_ps"])[
        "separation_m"].min()
    allk = med.reset_index()[["method", "sensor", "jitter_ps"]].drop_duplicates()
    return allk.merge(res.reset_index(), how="left")


def write_report(out_dir) -> Path:
    """Write ``README.md`` and ``plots/`` of a study folder from its table (module docstring)."""
    out_dir = Path(out_dir)
    df = read_table(out_dir)
    study = json.loads((out_dir / "study.json").read_text()) if (out_dir /
                                                                 "study.json").is_file() else {}
    prov = study.get("provenance", {})
    plots = out_dir / "plots"
    plots.mkdir(exist_ok=True)
    sensors = _sensor_order(df)
    jit = sorted(df.jitter_ps.unique())
    ok = df[df.status == "ok"]
    n_cells = df.cell_id.nunique()
    n_err = df[df.status != "ok"].cell_id.nunique()
    metrics = [m for m in IMAGE_METRICS + ("runtime_s", "peak_memory_mib")
               if m in set(ok.metric)]
    lines = []
    if prov:
        sha = str(prov.get('commit', 'unknown'))
        stamp = (f"git {sha[:-len('-dirty')]} + uncommitted changes" if sha.endswith("-dirty")
                 else f"git {sha}")
        lines.append(f"Generated from {stamp} by "
                     f"`{prov.get('command', '')}` in {prov.get('elapsed_s', float('nan')):.0f} s "
                     f"({prov.get('workers', '?')} workers, {prov.get('machine', '')}).")
        lines.append("")
    lines += [f"# Method comparison: {study.get('name', out_dir.name)}", "",
              f"{n_cells} cells ({n_err} failed): {df.scene.nunique()} scenes × "
              f"{df[['spads', 'aperture_m', 'delta_t_m', 'mode']].drop_duplicates().shape[0]} "
              f"capture condition(s) × {len(sensors)} photon budgets ({', '.join(sensors)}) × "
              f"{len(jit)} jitter(s) ({', '.join(f'{j:g} ps' for j in jit)}) × "
              f"{df.seed.nunique()} seeds × {df.method.nunique()} methods. Table: "
              "`results.parquet` / `results.csv` (one row per cell × metric). Metric "
              "definitions: `refnlos/compare/metrics.py` and docs/comparison/METRICS.md.", ""]
    lines += ["Scenes: " + ", ".join(f"`{s}`" for s in sorted(df.scene.unique())) + ".", "",
              "Methods: " + ", ".join(
                  f"`{m}` ({t} {p})" for m, t, p in
                  df.drop_duplicates("method")[["method", "method_target", "method_params"]]
                  .itertuples(index=False)) + ".", ""]
    best_s, worst_s = sensors[-1], sensors[0]
    best_j, worst_j = jit[0], jit[-1]
    for title, s, j in (("Noise-free" if best_s == "noise-free" else f"M_p = {best_s}", best_s,
                         best_j),
                        (f"Hardest condition: M_p = {worst_s}", worst_s, worst_j)):
        t = _median_table(df, s, j, metrics)
        if t.empty:
            continue
        lines += [f"## {title}, jitter {j:g} ps: medians over scenes and seeds", "",
                  "| method | " + " | ".join(f"{m} [{UNITS.get(m, '1')}]" for m in t.columns)
                  + " |", "|---" * (len(t.columns) + 1) + "|"]
        for meth, row in t.iterrows():
            lines.append(f"| {meth} | " + " | ".join(
                _fmt(row[m]) for m in t.columns) + " |")
        lines.append("")
    lines += ["## Metrics against the photon budget", ""]
    for m in metrics:
        p = plots / f"{m}.png"
        _plot_metric(df, m, p, sensors)
        lines += [f"![{m}](plots/{m}.png)", ""]
    lines += ["## Image mosaics (scene × method, seed "
              f"{study.get('mosaic_seed', 0)})", ""]
    for s, j, name in ((best_s, best_j, "mosaic_best"), (worst_s, worst_j, "mosaic_worst")):
        if _mosaic(df, out_dir, s, j, plots / f"{name}.png", study.get("mosaic_seed", 0)):
            lines += [f"M_p = {s}, jitter {j:g} ps:", "", f"![{name}](plots/{name}.png)", ""]
    dip = float(study.get("resolution_dip", 0.2))
    res = two_point_resolution(df, dip)
    if res is not None:
        lines += ["## Two-point resolution (resolution targets)", "",
                  f"Smallest patch separation whose median two-point contrast is ≥ {dip:g}:", "",
                  "| method | " + " | ".join(f"{s}, {j:g} ps" for s in sensors for j in jit) +
                  " |", "|---" * (len(sensors) * len(jit) + 1) + "|"]
        for meth in sorted(res.method.unique()):
            r = res[res.method == meth]
            cells = []
            for s in sensors:
                for j in jit:
                    v = r[(r.sensor == s) & (r.jitter_ps == j)].separation_m
                    cells.append(_fmt(float(v.iloc[0]), "m") if len(v) and
                                 np.isfinite(v.iloc[0]) else "not resolved")
            lines.append(f"| {meth} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Conclusions (every number from the table)", ""]
    lines += _conclusions(df, sensors, jit, res)
    errs = df[df.status != "ok"].drop_duplicates("cell_id")
    if len(errs):
        lines += ["", "## Failed cells", ""]
        for e, n in errs.groupby("error").size().sort_values(ascending=False).head(10).items():
            lines.append(f"- {n} cell(s): {e}")
    path = out_dir / "README.md"
    tmp = out_dir / ".README.md.tmp"
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def _conclusions(df, sensors, jit, res):
    ok = df[df.status == "ok"]
    out = []
    for metric in ("chamfer_m", "completeness", "localisation_mean_m", "energy_near"):
        d = ok[ok.metric == metric]
        if d.empty:
            continue
        hib = HIGHER_IS_BETTER[metric]
        for s, j in ((sensors[-1], jit[0]), (sensors[0], jit[-1])):
            med = d[(d.sensor == s) & (d.jitter_ps == j)].groupby("method")["value"].median()
            med = med.dropna()
            if med.empty:
                continue
            best = med.idxmax() if hib else med.idxmin()
            worst = med.idxmin() if hib else med.idxmax()
            u = UNITS[metric]
            out.append(f"- {metric} at M_p = {s}, jitter {j:g} ps: best `{best}` "
                       f"({_fmt(float(med[best]), u)}), worst `{worst}` "
                       f"({_fmt(float(med[worst]), u)}), median over "
                       f"{d[(d.sensor == s) & (d.jitter_ps == j)].scene.nunique()} scenes × "
                       f"{d.seed.nunique()} seeds.")
    d = ok[ok.metric == "chamfer_m"]
    if not d.empty and len(sensors) > 1:
        a = d[(d.sensor == sensors[-1]) & (d.jitter_ps == jit[0])].groupby("method")[
            "value"].median()
        b = d[(d.sensor == sensors[0]) & (d.jitter_ps == jit[-1])].groupby("method")[
            "value"].median()
        ratio = (b / a).dropna()
        if len(ratio):
            m = ratio.idxmin()
            out.append(f"- Most robust to noise (chamfer ratio {sensors[0]}/{jit[-1]:g} ps over "
                       f"{sensors[-1]}/{jit[0]:g} ps): `{m}` (× {ratio[m]:.2f}); least robust: "
                       f"`{ratio.idxmax()}` (× {ratio.max():.2f}).")
    rt = ok[ok.metric == "runtime_s"].groupby("method")["value"].median()
    if len(rt):
        out.append(f"- Median run time per reconstruction: fastest `{rt.idxmin()}` "
                   f"({rt.min() * 1e3:.1f} ms), slowest `{rt.idxmax()}` "
                   f"({rt.max() * 1e3:.1f} ms).")
    if res is not None and len(res):
        r = res[(res.sensor == sensors[-1]) & (res.jitter_ps == jit[0])].dropna()
        if len(r):
            best = r.separation_m.min()
            who = ", ".join(f"`{m}`" for m in sorted(r[r.separation_m == best].method))
            out.append(f"- Finest two-point resolution at M_p = {sensors[-1]}, jitter "
                       f"{jit[0]:g} ps: {best * 100:.1f} cm, resolved by {who}.")
    return out or ["- (no successful cells)"]

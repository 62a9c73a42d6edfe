"""Method-quality baselines: ``refnlos compare STUDY --baseline OLD/results.parquet`` and
``refnlos bench quality`` flag, per method and metric (overall and per scene), the changes
whose bootstrap interval excludes zero."""
import itertools
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from refnlos.bench.cli import quality_against
from refnlos.bench.quality import compare_tables, read_results
from refnlos.cli import main
from refnlos.compare.results import COLUMNS

ROOT = Path(__file__).resolve().parents[2]
SCENES = ("Bunny", "occluded target", "two depths")
METHODS = ("bp-phasor", "fk", "oracle")
METRICS = {"fscore_2cm": ("1", "higher", "quality"), "chamfer_m": ("m", "lower", "quality"),
           "runtime_s": ("s", "lower", "cost")}


def _table(seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for scene, method, photons, s in itertools.product(SCENES, METHODS, (1.0, 10.0, 100.0),
                                                       range(5)):
        cell = f"{scene}-{method}-{photons}-{s}"
        for metric, (unit, better, role) in METRICS.items():
            v = rng.uniform(0.3, 0.9) if metric == "fscore_2cm" else rng.uniform(0.01, 0.08)
            row = {c: "" for c in COLUMNS}
            row.update(cell_id=cell, scene=scene, kind="builtin", scene_params="{}",
                       separation_m=math.nan, spads=64, aperture_m=1.0, delta_t_m=0.006,
                       n_bins=1000, mode="confocal", bounce_min=3, bounce_max=11,
                       estimator="connect", samples=50000, weighting="refnlos", photons=photons,
                       sensor=f"{photons:.0e}/laser_spot", jitter_ps=60.0,
                       dark_counts_per_bin=0.0, photons_unit="laser_spot", background_cps=1100.0,
                       method=method, method_target=method, method_params="[]",
                       control="oracle" if method == "oracle" else "", seed=s, metric=metric,
                       value=v, unit=unit, better=better, role=role, status="ok")
            rows.append(row)
    return pd.DataFrame(rows, columns=COLUMNS)


def _new_version(base, seed=1):
    """bp-phasor changed: tiny symmetric differences everywhere, and 0.06 lower F-score
    (±0.01) on the occluded scene; fk now fails on 'two depths'."""
    rng = np.random.default_rng(seed)
    new = base.copy()
    bp = new.method == "bp-phasor"
    new.loc[bp, "value"] += rng.uniform(-0.003, 0.003, bp.sum()) * new.loc[bp, "value"]
    occ = bp & (new.scene == "occluded target") & (new.metric == "fscore_2cm")
    new.loc[occ, "value"] -= rng.normal(0.06, 0.01, occ.sum())
    new.loc[new.metric == "runtime_s", "value"] *= 3.0          # cost: not compared
    fk = (new.method == "fk") & (new.scene == "two depths")
    failed = new[fk].drop_duplicates("cell_id").copy()
    failed["metric"], failed["value"], failed["status"] = "error", math.nan, "error"
    failed["role"] = failed["better"] = failed["unit"] = ""
    failed["error"] = "RuntimeError: planted"
    return pd.concat([new[~fk], failed], ignore_index=True)


def test_planted_regression_on_one_scene_is_flagged_there_and_nothing_else():
    base = _table()
    cmp = compare_tables(base, _new_version(base))
    worse = {(r["method"], r["metric"], r["where"]) for r in cmp["worse"]}
    per_scene = {w for w in worse if w[2] != "all"}
    assert per_scene == {("bp-phasor", "fscore_2cm", "occluded target"),
                         ("fk", "fscore_2cm", "two depths"), ("fk", "chamfer_m", "two depths")}
    overall = {w for w in worse if w[2] == "all"}
    assert overall <= {("bp-phasor", "fscore_2cm", "all"), ("fk", "fscore_2cm", "all"),
                       ("fk", "chamfer_m", "all")}
    assert not [r for r in cmp["rows"] if r["metric"] == "runtime_s"]     # cost left out
    occ = next(r for r in cmp["worse"] if r["where"] == "occluded target")
    assert occ["hi"] < 0 < -occ["lo"] and occ["n"] == 15 and occ["losses"] == 15
    assert occ["median_diff"] == pytest.approx(-0.06, abs=0.015)
    oracle = [r for r in cmp["rows"] if r["method"] == "oracle"]
    assert {r["verdict"] for r in oracle} == {"same"}


def test_same_table_flags_nothing_and_unrelated_tables_are_refused():
    base = _table()
    cmp = compare_tables(base, base.copy())
    assert cmp["worse"] == [] and {r["verdict"] for r in cmp["rows"]} == {"same"}
    other = _table()
    other["scene"] = "elsewhere"
    with pytest.raises(ValueError, match="no measurement in common"):
        compare_tables(base, other)


def test_cli_and_the_compare_baseline_step(capsys, tmp_path):
    base = _table()
    bp, np_ = tmp_path / "old" / "results.parquet", tmp_path / "new" / "results.parquet"
    bp.parent.mkdir()
    np_.parent.mkdir()
    base.to_parquet(bp, index=False)
    _new_version(base).to_parquet(np_, index=False)
    rc = main(["bench", "quality", str(bp), str(np_.parent)])
    out = capsys.readouterr().out
    assert rc == 1 and "bp-phasor fscore_2cm on occluded target" in out, out
    # what `refnlos compare ... --baseline OLD/results.parquet` does after the study ran
    rc = quality_against(read_results(bp), bp, np_.parent)
    out = capsys.readouterr().out
    assert rc == 1 and (np_.parent / "baseline.md").is_file()
    assert "| worse | bp-phasor | fscore_2cm | scene occluded target | 15 |" in \
        (np_.parent / "baseline.md").read_text()
    assert len(pd.read_csv(np_.parent / "baseline.csv")) > 0
    rc = main(["bench", "quality", str(bp), str(bp)])
    assert rc == 0 and "No method got worse" in capsys.readouterr().out
    # a missing baseline fails before any work
    rc = main(["compare", "--report-only", "-o", str(np_.parent), "--baseline",
               str(tmp_path / "nope.parquet")])
    err = capsys.readouterr().err
    assert rc == 2 and "no such results table" in err


def test_planted_regression_in_the_committed_study_table():
    """The committed study (docs/comparison/results.parquet, 2 metrics): bp-phasor's F-score at
    2 cm lowered by 0.1 on the occluded target only."""
    path = ROOT / "docs" / "comparison" / "results.parquet"
    if not path.is_file():
        pytest.skip("the committed study table is not in this checkout")
    df = read_results(path)
    df = df[df.metric.isin(["fscore_2cm", "chamfer_m"])]
    new = df.copy()
    sel = (new.method == "bp-phasor") & (new.scene == "occluded target") & \
        (new.metric == "fscore_2cm")
    new.loc[sel, "value"] = (new.loc[sel, "value"] - 0.1).clip(lower=0)
    cmp = compare_tables(df, new)
    assert {(r["method"], r["metric"], r["where"]) for r in cmp["worse"]} == {
        ("bp-phasor", "fscore_2cm", "occluded target")}
    assert compare_tables(df, df.copy())["worse"] == []


STUDY = '''
[study]
name = "baseline-e2e"
seeds = [0, 1, 2, 3, 4, 5, 6, 7]
[grid]
resolution = [24, 24]
extent = [0.1, 1.15, -0.6, 0.6]
[[scenes]]
name = "seg"
builtin = "Rotated segment"
[capture]
spads = 8
delta_t_m = 0.012
n_bins = 220
t_start_m = 2.8
samples = 2000
[sensor]
photons = ["none", 5e4]
jitter_ps = [0]
[[methods]]
name = "bp-phasor"
method = "backprojection"
filter = "phasor"
wavelength_m = {wavelength}
'''


def test_compare_baseline_end_to_end(capsys, tmp_path):
    """`refnlos compare STUDY -o NEW --baseline OLD/results.parquet` on a tiny study (16 cells,
    ~6 s a run): the same method again flags nothing (exit 0); the method 'bp-phasor' in a
    new version (a 6x longer phasor wavelength: a blurrier image) is flagged worse on the
    1 cm F-score (exit 1)."""
    old, same, new = (tmp_path / n for n in ("old", "same", "new"))
    cache = tmp_path / "cache"
    for folder, wl in ((old, 0.1), (same, 0.1), (new, 0.6)):
        study = tmp_path / f"{folder.name}.toml"
        study.write_text(STUDY.format(wavelength=wl))
        args = ["compare", str(study), "-o", str(folder), "--workers", "0", "--no-progress",
                "--cache", str(cache)]
        if folder is not old:
            args += ["--baseline", str(old / "results.parquet")]
        rc = main(args)
        out = capsys.readouterr().out
        if folder is same:
            assert rc == 0 and "No method got worse" in out, out
        elif folder is new:
            assert rc == 1, out
            assert "bp-phasor fscore_1cm on seg" in out
            assert "| worse | bp-phasor | fscore_1cm | all |" in (new / "baseline.md").read_text()

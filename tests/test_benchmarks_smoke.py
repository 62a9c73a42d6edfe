"""Smoke test of the benchmark suites (benchmarks/): every suite runs at tiny sizes
(REFNLOS_BENCH_SMOKE=1, --benchmark-disable) in a subprocess, records its figures, and
benchmarks/make_results.py turns the records into a report with its plots.

The numbers of a smoke run are meaningless (single runs of tiny renders); what is checked is
that every measurement executes, records the fields the report reads, and that the figures are
internally consistent (positive times, errors in range, ratios equal to the quotient of their
medians, the over-large request refused before allocating).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
KINDS = {"throughput", "jit", "accuracy", "mitransient", "tal", "tal_pf_dev", "recon_rate",
         "specialise", "culling", "bounces", "memory_render", "memory_imaging",
         "memory_oversize", "bvh", "imaging_yardstick", "imaging_rows", "auto_accuracy",
         "fig6_e2e", "mitransient_bunny"}


@pytest.fixture(scope="module")
def smoke_records(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    rec = out / "records.json"
    env = dict(os.environ, REFNLOS_BENCH_SMOKE="1", REFNLOS_BENCH_RECORD=str(rec))
    p = subprocess.run([sys.executable, "-m", "pytest", str(ROOT / "benchmarks"), "-q",
                        "-p", "no:cacheprovider", "--benchmark-disable", "-x"],
                       cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-4000:]
    return out, json.loads(rec.read_text())


def test_every_suite_runs_and_records(smoke_records):
    _, records = smoke_records
    kinds = {r["kind"] for r in records}
    missing = KINDS - kinds
    # mitransient / tal are optional extras: only they may be missing (skipped)
    assert missing <= {"mitransient", "mitransient_bunny", "tal", "tal_pf_dev"}, missing
    for r in records:
        if r["kind"] == "throughput":
            assert r["paths_per_s"] > 0 and r["vertices_per_s"] >= r["paths_per_s"]
        if r["kind"] == "accuracy":
            assert all(0 < p["error"] and p["time_s"] > 0 for p in r["points"])
        if r["kind"] == "specialise":
            t = r["times"]
            assert r["ratio"] == pytest.approx(t["general"] / t["specialised"])
        if r["kind"] == "bvh":
            v = r["vertices_per_s"]
            assert r["sah_vs_median"] == pytest.approx(v["sah"] / v["median"])
        if r["kind"] in ("imaging_yardstick", "imaging_rows"):
            assert r["ratio"] > 0 and r["voxels"] > 0
        if r["kind"] == "imaging_yardstick":
            assert r["backprojection_ns_per_voxel_row"] > 0 and r["yardstick_ns_per_voxel_row"] > 0
        if r["kind"] == "imaging_rows":
            assert r["exhaustive_rows"] == r["n_lasers"] * r["n_spads"]
        if r["kind"] == "auto_accuracy":
            for c in r["curves"].values():
                assert all(0 <= p["steady_rms"] and p["time_s"] > 0 for p in c["points"])
            a = r["curves"]["auto"]   # the resolution is recorded per bounce order
            assert a["resolved"] in ("deterministic", "connect") and a["per_bounce"]
        if r["kind"] == "fig6_e2e":
            assert 0 < r["render_s"] < r["wall_s"] and r["cli_s"] > 0
        if r["kind"] == "memory_oversize":
            assert r["error"] and "exhaustive" in r["error"]
        if r["kind"] == "throughput":
            # every median carries its runs; implausible measurements are flagged, not hidden
            assert isinstance(r["flags"], list) and r["paths_per_s_runs"]
            assert min(r["paths_per_s_runs"]) <= r["paths_per_s"] <= max(r["paths_per_s_runs"])
        if r["kind"] == "mitransient":
            assert r["best_steady_half_height_m"] in r["steady_half_heights_m"]
            # the transient extrusion holds the window: h ≥ √(t_max² − (2d)²)
            assert r["half_height_m"] >= r["transient_min_half_height_m"] - 1e-9
            for v in r["last_measured"].values():
                if v["ratio"] is not None:
                    assert v["ratio"] == pytest.approx(v["mitransient_s"] / v["refnlos_s"])


def test_report_is_generated(smoke_records):
    out, records = smoke_records
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "make_results.py"),
                        "--records", str(out / "records.json"), "--out", str(out)],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    text = (out / "RESULTS.md").read_text()
    # stamped with the commit on its first line (uncommitted changes labelled as such)
    assert text.splitlines()[0].startswith("# refnlos benchmarks") and "(git " in \
        text.splitlines()[0]
    assert "in the run before" not in text
    for heading in ("## Machine", "## Headline", "## Throughput", "## Accuracy versus time",
                    "## Memory", "## Targets missed",
                    "## Acceleration structures (Bunny)"):
        assert heading in text
    for png in ("accuracy_vs_time.png", "throughput.png", "imaging.png"):
        assert (out / png).stat().st_size > 1000

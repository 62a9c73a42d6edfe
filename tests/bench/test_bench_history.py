"""``refnlos bench history``: each benchmark across commits, per machine, regressions marked."""
import csv
import json

from bench_synthetic import interleaved_pair
from refnlos.cli import main

BENCHES = {"benchmarks/bench_a.py::test_fast": (0.02, 0.03),
           "benchmarks/bench_a.py::test_slow": (0.5, 0.03)}


def test_history_plots_each_benchmark_and_marks_the_regression(capsys, tmp_path):
    paths = []
    factors = [1.0, 1.0, 1.4, 1.4]                  # commit 3 slows test_fast by 40 %
    for i, f in enumerate(factors):
        _, run = interleaved_pair(100 + i, passes=6, rounds=5, benchmarks=BENCHES,
                                  factors={"benchmarks/bench_a.py::test_fast": f})
        sha = f"{i + 1:x}" * 40
        run["commit_info"] = {"id": sha, "dirty": False, "time": f"2026-12-2{i}T10:00:00"}
        run["refnlos"]["commit"] = sha
        p = tmp_path / f"run{i}.json"
        p.write_text(json.dumps(run))
        paths.append(p)
    out = tmp_path / "hist"
    rc = main(["bench", "history", *map(str, reversed(paths)), "-o", str(out)])   # any order
    text = capsys.readouterr().out
    assert rc == 0
    assert text.splitlines()[0] == f"regression at {'3' * 10}: benchmarks/bench_a.py::test_fast"
    assert "2 benchmarks over 4 runs" in text
    rows = list(csv.DictReader((out / "history.csv").open()))
    assert len(rows) == 8
    fast = [r for r in rows if r["benchmark"].endswith("test_fast")]
    assert [r["label"] for r in fast] == [f"{c * 10}" for c in "1234"]      # commit order
    assert [r["regression"] for r in fast] == ["False", "False", "True", "False"]
    for r in rows:
        assert float(r["lo"]) <= float(r["median"]) <= float(r["hi"])
    pngs = sorted((out / "plots").glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 5000 for p in pngs)
    html = (out / "index.html").read_text()
    assert "Regressions" in html and all(p.name in html for p in pngs)

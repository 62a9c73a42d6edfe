"""``refnlos bench compare``: given two pytest-benchmark JSON files it flags exactly the
benchmarks whose raw timings differ significantly beyond the threshold, and its exit status
says whether any did."""
import json

import numpy as np
import pytest

from bench_synthetic import BENCHMARKS, interleaved_pair, run_dict
from refnlos.bench.compare import (compare_runs, format_comparison, parse_fail_on,
                                   summary_stats)
from refnlos.cli import main

NAMES = list(BENCHMARKS)


def _cli(capsys, *args):
    try:
        rc = main([str(a) for a in args])
    except SystemExit as e:     # argparse errors
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def _pair(tmp_path, factors, seed=7):
    base, new = interleaved_pair(seed, passes=8, rounds=5, factors=factors)
    a, b = tmp_path / "base.json", tmp_path / "new.json"
    a.write_text(json.dumps(base))
    b.write_text(json.dumps(new))
    return a, b


def test_flags_exactly_the_slowed_benchmarks_and_exits_1(capsys, tmp_path):
    slowed = {NAMES[0]: 1.40, NAMES[5]: 1.25}
    factors = dict(slowed, **{NAMES[2]: 0.70, NAMES[3]: 1.03})    # one faster, one within noise
    a, b = _pair(tmp_path, factors)
    rc, out, err = _cli(capsys, "bench", "compare", a, b, "--fail-on", "median:10%",
                        "--json", tmp_path / "cmp.json")
    assert rc == 1, out + err
    last = out.strip().splitlines()[-1]
    assert last.startswith("2 regressions: ")
    named = set(last.split(": ", 1)[1].split(", "))
    assert named == {n.rsplit("/", 1)[-1] for n in slowed}
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    verdicts = {r["name"]: r["verdict"] for r in cmp["rows"]}
    assert {n for n, v in verdicts.items() if v == "regression"} == set(slowed)
    assert verdicts[NAMES[2]] == "faster"
    assert verdicts[NAMES[3]] != "regression"
    for r in cmp["rows"]:
        assert r["lo"] <= r["ratio"] <= r["hi"]
    assert "REGRESSION (+" in out and "[95% CI]" in out


def test_a_a_files_exit_0(capsys, tmp_path):
    a, b = _pair(tmp_path, {})
    rc, out, _ = _cli(capsys, "bench", "compare", a, b)
    assert rc == 0 and out.strip().endswith(f"no regression among {len(NAMES)} benchmarks")
    rc, out, _ = _cli(capsys, "bench", "compare", a, a)
    assert rc == 0


def test_the_threshold_and_the_significance_must_both_hold(tmp_path):
    rng = np.random.default_rng(5)

    def run(factor):
        d = 1.9 * factor * rng.lognormal(0.0, 0.01, 40)
        return {"benchmarks": [{"fullname": "quiet", "stats": {"data": list(d)}}]}

    base, new = run(1.0), run(1.07)
    # a significant 7 % slowdown of a quiet benchmark: below a 10 % threshold, above 5 %
    c10 = compare_runs(base, new, "median:10%")
    c5 = compare_runs(base, new, "median:5%")
    row = c10["rows"][0]
    assert row["significant"] and row["verdict"] == "slower (below threshold)"
    assert c10["regressions"] == [] and c5["regressions"] == ["quiet"]
    assert compare_runs(base, new, "median:10%,mean:5%")["regressions"] == ["quiet"]
    # an absolute threshold in seconds: 7 % of 1.9 s = 0.13 s
    assert compare_runs(base, new, "median:0.05")["regressions"] == ["quiet"]
    assert compare_runs(base, new, "median:0.5")["regressions"] == []
    # a big change on two rounds only is beyond the threshold but not significant
    tiny = {"benchmarks": [{"fullname": "x", "stats": {"data": [1.0, 1.1]}}]}
    slow = {"benchmarks": [{"fullname": "x", "stats": {"data": [2.0, 2.1]}}]}
    c = compare_runs(tiny, slow)
    assert c["regressions"] == [] and "cannot reach" in " ".join(c["rows"][0]["notes"])


def test_plain_pytest_benchmark_files_and_mismatches(tmp_path):
    rng = np.random.default_rng(0)

    def plain(name_data, node="vm"):
        return {"machine_info": {"node": node, "cpu": {"brand_raw": "X"}},
                "commit_info": {"id": "a" * 40, "dirty": False},
                "benchmarks": [{"fullname": n, "name": n, "group": None, "extra_info": {},
                                "stats": summary_stats(d)} for n, d in name_data.items()]}

    base = plain({"a": rng.lognormal(-3, 0.03, 20), "b": rng.lognormal(-3, 0.03, 20)})
    new = plain({"a": rng.lognormal(-3, 0.03, 20) * 1.5, "c": rng.lognormal(-3, 0.03, 20)},
                node="other")
    c = compare_runs(base, new)
    v = {r["name"]: r["verdict"] for r in c["rows"]}
    assert v == {"a": "regression", "b": "only in base", "c": "only in new"}
    assert any("different machines" in w for w in c["warnings"])
    base["benchmarks"][0]["extra_info"]["refnlos_cache_state"] = "new scene"
    new["benchmarks"][0]["extra_info"]["refnlos_cache_state"] = "cached"
    c = compare_runs(base, new)
    assert "cache state differs" in " ".join(c["rows"][0]["notes"])
    text = format_comparison(c)
    assert "only in base" in text and "1 regression: a" in text


def test_disturbed_passes_are_left_out():
    """A pass that the CPU accounting marked disturbed (and that is slow) is left out when
    enough undisturbed passes remain: no regression; unmarked, the same data is one."""
    rng = np.random.default_rng(3)
    base_d = rng.lognormal(np.log(0.05), 0.02, 40)
    new_d = rng.lognormal(np.log(0.05), 0.02, 40)
    new_d[:20] *= 1.6                             # passes 0-3 ran beside another job
    dist = [True] * 4 + [False] * 4

    def run(d, disturbed):
        info = {"refnlos_rounds_per_pass": [5] * 8}
        if disturbed is not None:
            info["refnlos_pass_disturbed"] = disturbed
        return {"benchmarks": [{"fullname": "t", "extra_info": info,
                                "stats": {"data": list(d)}}]}

    flagged = compare_runs(run(base_d, None), run(new_d, None))
    assert flagged["regressions"] == ["t"]
    left_out = compare_runs(run(base_d, [False] * 8), run(new_d, dist))
    assert left_out["regressions"] == []
    assert "left out the disturbed passes: 0 of base, 4 of new" in left_out["rows"][0]["notes"]


@pytest.mark.parametrize("text, needle", [("min:5%", "minimum has no sampling interval"),
                                          ("median:abc", "is not STAT:N%"),
                                          ("p90:10%", "is not STAT:N%"),
                                          ("median:-1%", "must be >= 0")])
def test_bad_fail_on(capsys, tmp_path, text, needle):
    with pytest.raises(ValueError, match=needle):
        parse_fail_on(text)
    a, b = _pair(tmp_path, {})
    rc, _, err = _cli(capsys, "bench", "compare", a, b, "--fail-on", text)
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_bad_files_fail_with_one_line_naming_the_field(capsys, tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(run_dict(1)))
    no_data = tmp_path / "nodata.json"
    r = run_dict(1)
    del r["benchmarks"][0]["stats"]["data"]
    no_data.write_text(json.dumps(r))
    not_json = tmp_path / "x.json"
    not_json.write_text("{")
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"benchmarks": [{"fullname": "zzz", "stats": {"data": [1.0]}}]}))
    for path, needle in ((no_data, "stats.data"), (not_json, "not a JSON file"),
                         (tmp_path / "missing.json", "no such file"),
                         (other, "no benchmark in common")):
        rc, _, err = _cli(capsys, "bench", "compare", good, path)
        assert rc == 2 and needle in err and "Traceback" not in err, err

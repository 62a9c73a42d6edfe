"""Accuracy baselines: the validation suite's results.json, and ``refnlos validate --compare`` /
``refnlos bench accuracy`` flagging cases whose metric moved beyond their own noise, also
inside the tolerance."""
import json

import pytest

from refnlos.bench.accuracy import compare_results, load_results
from refnlos.cli import main
from validation.report import CaseResult, standard_error, write_report


def _cases(l2=0.001, tmax=1.5, det=3.7e-6, nan_count=0.0, ssim=0.95, extra=()):
    return [
        # a statistical case with k: SE = tolerance / k
        CaseResult("analytic/x/connect", "analytic", "max over SPADs of |t|", tmax, 4.622, k=4,
                   notes="Flatland's Line. 64 rows (SPADs). Test: max |t| ..."),
        # an L2 "beyond seed noise" case: SE = the noise-predicted L2 in its notes
        CaseResult("analytic/x/connect/l2", "analytic", "rel. L2 of binned H beyond seed noise",
                   l2, 0.01, notes="√(L2² − L2_noise²): measured L2 1.4e-03, noise-predicted "
                                   "L2 1.000e-03 (seed SE)."),
        # deterministic: no noise estimate
        CaseResult("analytic/x/deterministic", "analytic", "max |ΔS_s| / max S_s", det, 9.1e-4),
        CaseResult("hard/nan", "-", "NaN/inf entries in H", nan_count, 0.0),
        CaseResult("tal/ssim", "tal", "SSIM", ssim, 0.9, higher_is_better=True,
                   std_error=0.004),
        *extra,
    ]


def _write(tmp_path, name, cases):
    d = tmp_path / name
    write_report(cases, d, stamp="git test")
    return d / "results.json"


def test_results_json_per_case_and_its_standard_error(tmp_path):
    import numpy as np

    numpy_case = CaseResult("np/case", "-", "rel. L2", np.float32(0.002), np.float64(0.01),
                            k=np.int64(4), higher_is_better=np.bool_(False))
    p = _write(tmp_path, "r", _cases() + [numpy_case, CaseResult(
        "boom", "-", "-", float("nan"), 0.0, error="RuntimeError: x")])
    data = load_results(p)
    assert data["format"] == "refnlos-validation-results" and data["stamp"] == "git test"
    c = {x["name"]: x for x in data["cases"]}
    assert c["analytic/x/connect"]["standard_error"] == pytest.approx(4.622 / 4)
    assert c["analytic/x/connect"]["standard_error_source"] == "tolerance / k"
    # b = 0.1 %, n = 0.1 %, D = 64 rows: SD(L2²) = √((4 b² n² + 2 n⁴) / 64) = 3.06e-7,
    # SE(b) = √(b² + SD) − b = 1.43e-4
    assert c["analytic/x/connect/l2"]["standard_error"] == pytest.approx(1.429e-4, rel=1e-3)
    assert c["analytic/x/connect/l2"]["standard_error_source"] == \
        "seed noise of the L2 (notes), D = 64"
    assert c["analytic/x/deterministic"]["standard_error"] is None
    assert c["tal/ssim"]["standard_error"] == 0.004 and c["tal/ssim"]["higher_is_better"]
    assert c["boom"]["value"] is None and c["boom"]["value_text"] == "nan"
    assert c["np/case"]["value"] == pytest.approx(0.002) and c["np/case"]["passed"] is True
    assert c["np/case"]["standard_error"] == pytest.approx(0.0025)
    assert not c["boom"]["passed"] and c["analytic/x/connect"]["passed"]
    assert set(c["analytic/x/connect"]) >= {"name", "metric", "value", "tolerance", "passed",
                                            "standard_error"}
    assert (tmp_path / "r" / "README.md").is_file()
    assert standard_error(CaseResult("a", "-", "-", 1.0, 2.0)) == (None, None)
    json.loads(p.read_text())                      # strict JSON: no NaN


def test_planted_drift_inside_the_tolerance_is_reported(capsys, tmp_path):
    """The issue's example: an L2 moving from 0.1 % to 0.8 % against a 1 % gate."""
    base = _write(tmp_path, "base", _cases())
    new = _write(tmp_path, "new", _cases(l2=0.008))
    rc = main(["bench", "accuracy", str(base), str(new)])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "1 case got worse: analytic/x/connect/l2" in out
    cmp = compare_results(load_results(base), load_results(new))
    row = next(r for r in cmp["rows"] if r["name"] == "analytic/x/connect/l2")
    assert row["verdict"] == "drift" and row["passed_new"] and row["z"] > cmp["z_crit"]


def test_moves_within_the_noise_or_float_rounding_are_not_reported(capsys, tmp_path):
    base = _write(tmp_path, "base", _cases())
    # max|t| 1.5 -> 2.5 (SE 1.16: within noise), L2 0.100 % -> 0.115 % (SE 0.014 %: z 0.8),
    # deterministic value at float-rounding level 3.7e-6 -> 3.9e-6 (< 1 % of its tolerance)
    new = _write(tmp_path, "new", _cases(l2=0.00115, tmax=2.5, det=3.9e-6))
    rc = main(["bench", "accuracy", str(base), str(new)])
    out = capsys.readouterr().out
    assert rc == 0 and "no case moved toward failing" in out, out
    rc = main(["bench", "accuracy", str(base), str(base)])
    assert rc == 0


def test_deterministic_moves_better_moves_and_new_failures(tmp_path):
    base = load_results(_write(tmp_path, "base", _cases()))
    worse = load_results(_write(tmp_path, "w", _cases(det=5e-4, ssim=0.97)))
    c = {r["name"]: r["verdict"] for r in compare_results(base, worse)["rows"]}
    assert c["analytic/x/deterministic"] == "drift (no noise estimate)"
    assert c["tal/ssim"] == "better"                              # +0.02 = 3.5 SE, higher
    fail = load_results(_write(tmp_path, "f", _cases(nan_count=3.0)[:-1]))
    cmp = compare_results(base, fail)
    v = {r["name"]: r["verdict"] for r in cmp["rows"]}
    assert v["hard/nan"] == "newly failing" and v["tal/ssim"] == "missing in new"
    assert set(cmp["drifts"]) == {"hard/nan", "tal/ssim"}


@pytest.fixture
def planted_case():
    """A validation case registered for the test (the suite's own registry and report): an L2
    beyond seed noise (noise 0.1 %) whose value the test sets."""
    from validation import suite

    state = {"l2": 0.001}

    def planted(full, out):
        return CaseResult("bench_test/planted/l2", "analytic", "rel. L2 of binned H beyond seed "
                          "noise", state["l2"], 0.01,
                          notes="√(L2² − L2_noise²): measured L2 1.4e-03, noise-predicted L2 "
                                "1.000e-03 (seed SE).")

    suite._load_groups()
    suite.case("bench_test/planted")(planted)
    yield state
    suite._CASES.pop("bench_test/planted", None)


def test_validate_compare_runs_the_suite_then_compares(capsys, tmp_path, planted_case):
    """`refnlos validate --case C -o DIR --compare BASE.json`: the suite runs, writes
    DIR/results.json, and the case that drifted from 0.1 % to 0.8 % (gate 1 %) is reported."""
    base = tmp_path / "v1"
    assert main(["validate", "--case", "bench_test/planted", "-o", str(base)]) == 0
    capsys.readouterr()
    planted_case["l2"] = 0.008
    rc = main(["validate", "--case", "bench_test/planted", "-o", str(tmp_path / "v2"),
               "--compare", str(base / "results.json")])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "1/1 cases pass" in out and "1 case got worse: bench_test/planted/l2" in out
    planted_case["l2"] = 0.0012                      # within the noise: exit 0
    rc = main(["validate", "--case", "bench_test/planted", "-o", str(tmp_path / "v3"),
               "--compare", str(base)])              # the report folder works too
    assert rc == 0, capsys.readouterr().out
    # a bad baseline fails before the suite runs
    rc = main(["validate", "--case", "bench_test/planted", "-o", str(tmp_path / "v4"),
               "--compare", str(tmp_path / "nope.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "no such file" in err and not (tmp_path / "v4").exists()

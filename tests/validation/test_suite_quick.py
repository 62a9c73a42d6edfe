"""The quick subset of the validation suite (``refnlos validate --quick``) for the groups
analytic/, mitsuba/, tal/, resolution/, convergence/: every case must pass.

Each case carries its own independent expectation (analytic quadrature, mitransient, tal, the
REFERENCE §9 laws) and a tolerance of k standard errors from independent seeds; see
validation/cases_*.py. Cases listed in KNOWN_ENGINE_ISSUES are engine defects the suite found
(reported to the owners); they are run and printed but not asserted until fixed.
"""
import importlib.util

import pytest

from validation.suite import run_cases

GROUPS = ["analytic", "mitsuba", "tal", "resolution", "convergence"]

#: case name -> reason (an engine defect found by the suite, reported; remove when fixed)
KNOWN_ENGINE_ISSUES: dict = {}


def test_quick_suite_passes(tmp_path):
    if importlib.util.find_spec("mitsuba") is None or importlib.util.find_spec("tal") is None:
        pytest.skip("the validation extra (mitsuba, mitransient, y-tal) is not installed")
    results = run_cases(GROUPS, full=False, output=tmp_path)
    names = {r.name for r in results}
    for g in GROUPS:
        assert any(n.startswith(g + "/") for n in names), f"no case ran for group {g}"
    failed = [f"{r.name}: {r.metric} = {r.measured:.4g} (tol {r.tolerance:.4g}) {r.error or ''}"
              for r in results if not r.passed and not any(
                  r.name == k or r.name.startswith(k + "/") for k in KNOWN_ENGINE_ISSUES)]
    assert not failed, "\n".join(failed)
    assert (tmp_path / "analytic_parallel_connect.png").is_file()

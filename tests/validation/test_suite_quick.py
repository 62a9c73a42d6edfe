"""The quick subset of the validation suite (``refnlos validate --quick``), one test per group
(analytic/, mitsuba/, tal/, resolution/, convergence/): every case of the group must pass.

Each case carries its own independent expectation (analytic quadrature, mitransient, tal, the
REFERENCE §9 laws) and a tolerance of k standard errors from independent seeds; see
validation/cases_*.py. A group is skipped only when the exact peer tool it compares against is
missing (mitsuba + mitransient for mitsuba/, y-tal for tal/); the analytic, resolution and
convergence groups need nothing beyond refnlos and always run. Known engine defects are listed in
KNOWN_ENGINE_ISSUES and run as strict xfails, so a fix is noticed.
"""
import importlib.util

import pytest

from validation.suite import run_cases

#: group -> the modules it needs (beyond refnlos)
GROUP_NEEDS = {
    "analytic": (),
    "mitsuba": ("mitsuba", "mitransient"),
    "tal": ("tal",),
    "resolution": (),
    "convergence": (),
}

#: case name -> reason (a failing criterion found by the suite, reported as a finding, not
#: loosened; strict: the test fails when it starts passing, so remove it then)
KNOWN_ENGINE_ISSUES: dict = {
    # (empty: tal/single/pf_dev/maxnorm, listed here until #35, was tal's pf_dev reading H one
    # bin late; validation/cases_tal.py's docs give the numbers and tests/validation/
    # test_criteria.py::test_tal_pf_dev_reads_one_bin_late pins the cause)
}


def _known(name: str) -> bool:
    return any(name == k or name.startswith(k + "/") for k in KNOWN_ENGINE_ISSUES)


@pytest.mark.parametrize("group", sorted(GROUP_NEEDS))
def test_quick_group_passes(group, tmp_path):
    missing = [m for m in GROUP_NEEDS[group] if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"{group}/ compares against {', '.join(missing)}, not installed "
                    "(pip install refnlos[validation])")
    results = run_cases([group], full=False, output=tmp_path)
    assert any(r.name.startswith(group + "/") for r in results), f"no case ran for group {group}"
    failed = [f"{r.name}: {r.metric} = {r.measured:.4g} (tol {r.tolerance:.4g}) {r.error or ''}"
              for r in results if not r.passed and not _known(r.name)]
    assert not failed, "\n".join(failed)
    fixed = [r.name for r in results if r.passed and _known(r.name)]
    assert not fixed, f"known engine issues now pass (remove them from KNOWN_ENGINE_ISSUES): {fixed}"
    if group == "analytic":
        assert (tmp_path / "analytic_parallel_connect.png").is_file()

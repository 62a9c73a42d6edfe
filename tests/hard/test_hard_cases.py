"""Hard cases at the fast sizes (the same functions run by ``refnlos validate`` as ``hard/*``
with larger sizes). Each result compares the engine with an independent expectation (analytic
quadrature, closed form, conservation law or a second estimator) and includes a NaN/inf check;
see validation/cases_hard.py for the reference of every case."""
import numpy as np
import pytest

from validation import cases_hard as ch

# Known engine defects: result name -> reason (xfail strict, so a fix is noticed).
KNOWN_BUGS = {}


def _run(name):
    return ch.HARD_CASES[name](False)


@pytest.mark.parametrize("name", sorted(ch.HARD_CASES))
def test_hard_case(name):
    results = _run(name)
    assert results, name
    failures = []
    for r in results:
        if r.name in KNOWN_BUGS:
            continue  # asserted by test_known_bug (strict xfail)
        assert r.error is None, (r.name, r.error)
        assert np.isfinite(r.measured), (r.name, r.measured)
        if not r.passed:
            failures.append(f"{r.name}: {r.metric} = {r.measured:.4g} > {r.tolerance:.4g} "
                            f"({r.notes})")
    assert not failures, "\n".join(failures)
    # every case includes a NaN/inf check
    assert any("finite" in r.name for r in results), name


def _case_of(result_name: str) -> str:
    """hard/<case>/<check> -> <case>"""
    return result_name.split("/")[1]


if KNOWN_BUGS:  # (none today) collected only when there are some, so no empty-parameter skip
    @pytest.mark.parametrize("result_name", [
        pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_BUGS[n]))
        for n in sorted(KNOWN_BUGS)])
    def test_known_bug(result_name):
        """A known engine defect: fails today (xfail strict), so the day it passes is noticed."""
        res = {r.name: r for r in _run(_case_of(result_name))}
        r = res[result_name]
        assert r.error is None and r.passed, f"{r.metric} = {r.measured:.4g} > {r.tolerance:.4g}"


def test_vicinity_at_wall_end_is_unbiased():
    """The vicinity deposit divides by the wall length inside the disc (half at a wall end)."""
    res = {r.name: r for r in ch.hard_spad_wall_ends(False)}
    r = res["hard/spad_wall_ends/vicinity"]
    assert r.passed, f"{r.measured:.3g} standard errors; {r.notes}"


def test_registered_in_validation_suite():
    from validation.suite import registered_cases

    names = registered_cases()
    for n in ch.HARD_CASES:
        assert f"hard/{n}" in names

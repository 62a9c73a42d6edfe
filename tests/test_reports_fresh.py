"""The committed reports are not stale: each one's first line names the commit it was generated
from (``git <sha>``), and the code it measures (validation/provenance.py MEASURED_PATHS: the
engine layers refnlos/scene, transport, imaging, capture.py, noise.py plus the report's own
cases / checks / benchmark code) is identical at that commit and at HEAD.

Expectation: ``git diff --quiet <stamp> HEAD -- <measured paths>`` exits 0 — a brute-force
comparison of the measured files' contents, so a later commit that touches only other code
(e.g. refnlos/compare or refnlos/studio) does not make a report stale, and any commit that
changes measured code does. Skipped only when git is missing or this is not a git checkout.
"""
import shutil
import subprocess
from pathlib import Path

import pytest

from validation import provenance as P

ROOT = Path(__file__).resolve().parents[1]


def _git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)


def _in_git_checkout() -> bool:
    if shutil.which("git") is None:
        return False
    p = _git("rev-parse", "--is-inside-work-tree")
    return p.returncode == 0 and p.stdout.strip() == "true"


pytestmark = pytest.mark.skipif(not _in_git_checkout(),
                                reason="git missing or not a git checkout")


def _paths_exist_in_head(paths):
    """Every pathspec names something tracked (a typo would make the check vacuous)."""
    for spec in paths:
        if spec in P.MAY_BE_ABSENT:
            continue
        out = _git("ls-files", "--", spec).stdout.strip()
        assert out, f"MEASURED_PATHS entry {spec!r} matches no tracked file"
    assert _git("ls-files", "--", "validation/paper.py", "validation/paper").stdout.strip(), \
        "neither validation/paper.py nor the validation/paper package is tracked"


@pytest.mark.parametrize("report", sorted(P.MEASURED_PATHS))
def test_report_is_fresh(report):
    paths = P.MEASURED_PATHS[report]
    _paths_exist_in_head(paths)
    f = ROOT / report
    assert f.is_file(), f"{report} is missing"
    first = f.read_text(encoding="utf-8").splitlines()[0]
    sha = P.stamped_commit(first)
    assert sha, (f"{report}: first line has no 'git <sha>' stamp ({first[:80]!r}); "
                 "regenerate it from a clean commit")
    assert not P.is_uncommitted(first), (f"{report} was generated from uncommitted code "
                                         f"({first[:100]!r}); regenerate it from a clean commit")
    p = _git("cat-file", "-e", f"{sha}^{{commit}}")
    assert p.returncode == 0, f"{report}: stamped commit {sha} is not in this history"
    d = _git("diff", "--stat", sha, "HEAD", "--", *paths)
    assert d.returncode == 0, d.stderr
    assert not d.stdout.strip(), (
        f"{report} is stale: generated from {sha[:12]}, and measured code changed since:\n"
        f"{d.stdout.strip()[-1500:]}\nregenerate it (README: Tests, validation, benchmarks)")


def test_measured_paths_are_precise(tmp_path):
    """A change under refnlos/studio is not measured by any report, one under refnlos/compare
    only by the comparison study, the CLI only by RESULTS.md; a change to the engine is measured by all four (pathspec matching checked with git itself)."""
    for report, paths in P.MEASURED_PATHS.items():
        def matched(path):
            out = _git("ls-files", "--", *paths).stdout.split()
            return path in out
        assert matched("refnlos/transport/render.py"), report
        assert matched("refnlos/scene/model.py"), report
        measured = _git("ls-files", "--", *paths).stdout.split()
        assert not any(p.startswith("refnlos/studio") for p in measured), report
        # the CLI only by RESULTS.md, whose bench_auto times `refnlos run` end to end
        assert ("refnlos/cli.py" in measured) == (report == "benchmarks/RESULTS.md"), report
        # the comparison harness is measured by the comparison study only
        assert (any(p.startswith("refnlos/compare/") for p in measured)
                == (report == "docs/comparison/README.md")), report
    v = _git("ls-files", "--", *P.MEASURED_PATHS["validation/report/README.md"]).stdout.split()
    assert "validation/cases_analytic.py" in v and "validation/paper.py" not in v
    assert not any(p.startswith("validation/report/") for p in v)
    b = _git("ls-files", "--", *P.MEASURED_PATHS["benchmarks/RESULTS.md"]).stdout.split()
    assert "benchmarks/make_results.py" in b and "benchmarks/RESULTS.md" not in b
    # every suite make_results.py runs (bench_*.py with tests, collected by
    # benchmarks/conftest.py) is measured; by-hand scripts without tests (bench_studio.py,
    # bench_compare.py: not in RESULTS.md) are not
    suites = [p for p in _git("ls-files", "--", ":(glob)benchmarks/bench_*.py").stdout.split()
              if "\ndef test_" in (ROOT / p).read_text(encoding="utf-8")]
    assert suites and set(suites) <= set(b), set(suites) - set(b)


def test_generators_refuse_a_dirty_tree(tmp_path, monkeypatch):
    """require_clean on a scratch repository: clean → 'git <sha>'; an uncommitted change to
    measured code → SystemExit naming the file (or the 'uncommitted' label when allowed); a
    change to a report output or to unmeasured code does not count."""
    def g(*a):
        subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True)

    g("init", "-q")
    g("config", "user.email", "t@example.invalid")
    g("config", "user.name", "t")
    (tmp_path / "refnlos").mkdir()
    (tmp_path / "refnlos" / "noise.py").write_text("x = 1\n")
    (tmp_path / "refnlos" / "studio.py").write_text("y = 1\n")
    (tmp_path / "validation" / "report").mkdir(parents=True)
    (tmp_path / "validation" / "report" / "README.md").write_text("# old\n")
    g("add", "-A")
    g("commit", "-qm", "c")
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True,
                         text=True).stdout.strip()
    monkeypatch.setattr(P, "ROOT", tmp_path)
    monkeypatch.delenv("REFNLOS_REPORT_ALLOW_DIRTY", raising=False)
    rep = "validation/report/README.md"
    assert P.require_clean(rep) == f"git {sha}"
    (tmp_path / "validation" / "report" / "README.md").write_text("# new\n")
    (tmp_path / "refnlos" / "studio.py").write_text("y = 2\n")
    assert P.require_clean(rep) == f"git {sha}"
    (tmp_path / "refnlos" / "noise.py").write_text("x = 2\n")
    with pytest.raises(SystemExit, match="refnlos/noise.py"):
        P.require_clean(rep)
    assert P.require_clean(rep, allow_dirty=True) == f"git {sha} + uncommitted changes"
    monkeypatch.setenv("REFNLOS_REPORT_ALLOW_DIRTY", "1")
    assert P.is_uncommitted(P.require_clean(rep))
    assert P.stamped_commit(f"# t ({P.require_clean(rep)})") == sha

"""``refnlos bench continuous BASE HEAD``: both commits built in temporary worktrees, run
interleaved, compared; on a tiny planted example (a repository whose HEAD commit slows one of
two benchmarks), about 15 s."""
import json
import subprocess
import textwrap

import pytest

from refnlos.cli import main

BENCH = '''
import time

DELAY = {delay}


def test_changed(benchmark):
    benchmark.pedantic(time.sleep, args=(DELAY,), rounds=6, warmup_rounds=1, iterations=1)


def test_same(benchmark):
    benchmark.pedantic(time.sleep, args=(0.003,), rounds=6, warmup_rounds=1, iterations=1)
'''


def _git(repo, *args):
    return subprocess.run(["git", "-c", "user.email=bench@test", "-c", "user.name=bench",
                           *args], cwd=repo, check=True, capture_output=True,
                          text=True).stdout.strip()


@pytest.fixture
def planted_repo(tmp_path):
    repo = tmp_path / "repo"
    (repo / "benchmarks").mkdir(parents=True)
    _git(repo, "init", "-q", "-b", "main")
    f = repo / "benchmarks" / "test_toy.py"
    f.write_text(textwrap.dedent(BENCH.format(delay=0.003)))
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "base")
    _git(repo, "checkout", "-q", "-b", "slow")
    f.write_text(textwrap.dedent(BENCH.format(delay=0.006)))    # HEAD: twice as slow
    _git(repo, "commit", "-qam", "planted slowdown")
    return repo


def test_continuous_flags_the_planted_slowdown_and_removes_its_worktrees(capsys, tmp_path,
                                                                         planted_repo):
    out = tmp_path / "out"
    status_before = _git(planted_repo, "status", "--porcelain")
    rc = main(["bench", "continuous", "main", "slow", "benchmarks", "--repo", str(planted_repo),
               "--passes", "3", "-o", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 1, text
    assert "1 regression: test_toy.py::test_changed" in text
    assert "3 interleaved passes per side" in text
    base = json.loads((out / "base.json").read_text())
    head = json.loads((out / "head.json").read_text())
    assert base["refnlos"]["session"] == head["refnlos"]["session"]
    assert base["refnlos"]["commit"] == _git(planted_repo, "rev-parse", "main")
    assert head["refnlos"]["commit"] == _git(planted_repo, "rev-parse", "slow")
    cmp = json.loads((out / "comparison.json").read_text())
    v = {r["name"].split("::")[1]: r for r in cmp["rows"]}
    assert v["test_changed"]["verdict"] == "regression" and v["test_changed"]["paired"]
    assert 1.6 < v["test_changed"]["ratio"] < 2.4
    assert v["test_same"]["verdict"] != "regression"
    for b in base["benchmarks"]:
        assert b["extra_info"]["refnlos_rounds_per_pass"] == [6, 6, 6]
    # the worktrees are gone and the checkout is untouched
    assert len(_git(planted_repo, "worktree", "list").splitlines()) == 1
    assert _git(planted_repo, "rev-parse", "--abbrev-ref", "HEAD") == "slow"
    assert _git(planted_repo, "status", "--porcelain") == status_before
    assert (out / "comparison.txt").read_text().startswith("bench continuous main")


def test_continuous_refuses_a_bad_ref_and_a_folder_outside_git(capsys, tmp_path, planted_repo):
    rc = main(["bench", "continuous", "no-such-branch", "slow", "--repo", str(planted_repo)])
    err = capsys.readouterr().err
    assert rc == 2 and "ref 'no-such-branch': not a commit" in err
    rc = main(["bench", "continuous", "main", "--repo", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "not inside a git repository" in err

"""``refnlos bench continuous BASE_REF HEAD_REF``: both commits measured interleaved in one
session, then compared.

1. **Build**: each ref is checked out with ``git worktree add --detach`` into a temporary
   folder (the main checkout's files and branch are not touched) and byte-compiled
   (``compileall``: refnlos is pure Python, so that is the whole build). The worktrees are
   removed afterwards (``git worktree remove --force`` and ``git worktree prune``), also
   after an error or Ctrl-C.
2. **Interleaved passes**: pass k of the base and pass k of the head run back to back, in the
   order A B, B A, A B, … (each pair balanced, so a linear drift of the machine and a
   "second process runs warmer" effect both cancel), each pass its own pytest process with the
   tree's own code on ``PYTHONPATH`` (:func:`refnlos.bench.run.run_pass`).
3. **How many**: with ``passes="auto"``, after every pair the spread of both sides decides how
   many passes per side a ``--fail-on`` change needs (90 % power; between ``min_passes`` and
   ``max_passes``, within the time budget). A pair with a *disturbed* pass (other processes
   took more than a quarter of the cores, :func:`refnlos.bench.run.run_pass`) does not count:
   another pair is run (at most ``2 × max_passes`` pairs), and the comparison leaves the
   disturbed passes out where enough others remain.
4. **Compare**: the merged runs (``DIR/base.json``, ``DIR/head.json``) with the rule of
   :mod:`refnlos.bench.compare`.
"""
from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Optional, Sequence

from .files import BenchError, write_json, write_text
from . import run as R


def _git(repo: Path, *args, check: bool = True) -> str:
    p = subprocess.run(["git", *args], cwd=str(repo), capture_output=True, text=True,
                       timeout=300)
    if check and p.returncode != 0:
        raise BenchError(f"git {' '.join(args)} failed in {repo}: {p.stderr.strip()[-500:]}")
    return p.stdout.strip()


def repo_root(start=None) -> Path:
    """The top folder of the git repository containing ``start`` (default: the current
    folder)."""
    start = Path(start or Path.cwd())
    if not start.is_dir():
        raise BenchError(f"--repo {start}: no such folder")
    p = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=str(start),
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise BenchError(f"{start}: not inside a git repository; run `refnlos bench continuous` "
                         "in a clone of refnlos or give --repo DIR")
    return Path(p.stdout.strip())


def resolve_ref(repo: Path, ref: str) -> str:
    """The full commit sha of ``ref`` (a branch, tag, sha, ``HEAD~2``...)."""
    p = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}"],
                       cwd=str(repo), capture_output=True, text=True)
    if p.returncode != 0 or not p.stdout.strip():
        raise BenchError(f"ref {ref!r}: not a commit of {repo} (give a branch, tag or sha)")
    return p.stdout.strip()


@contextlib.contextmanager
def worktree(repo: Path, sha: str, dest: Path):
    """A detached worktree of ``sha`` at ``dest`` for the ``with`` block, then removed."""
    _git(repo, "worktree", "add", "--detach", "--quiet", str(dest), sha)
    try:
        yield dest
    finally:
        _git(repo, "worktree", "remove", "--force", str(dest), check=False)
        _git(repo, "worktree", "prune", check=False)


def build(tree: Path) -> float:
    """Byte-compile ``tree``'s Python packages (refnlos is pure Python); returns seconds."""
    t0 = time.perf_counter()
    targets = [str(p) for p in (tree / "refnlos", tree / "benchmarks") if p.is_dir()]
    if targets:
        p = subprocess.run([sys.executable, "-m", "compileall", "-q", *targets],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise BenchError(f"building {tree}: compileall failed: {p.stdout[-800:]}"
                             f"{p.stderr[-800:]}")
    return time.perf_counter() - t0


def bench_continuous(base_ref: str, head_ref: str = "HEAD", suites: Sequence[str] = (), *,
                     repo=None, output=None, quick: bool = False, passes="auto",
                     min_passes: int = 3, max_passes: Optional[int] = None,
                     time_budget_s: Optional[float] = None, fail_on=None, alpha: float = 0.05,
                     pytest_args: Sequence[str] = (), pass_timeout_s: Optional[float] = None,
                     progress: bool = True, command: str = "") -> dict:
    """Measure ``base_ref`` and ``head_ref`` interleaved and compare them (module docstring).

    Parameters
    ----------
    base_ref, head_ref : git refs of ``repo`` (default repository: the one holding the current
        folder).
    suites : benchmark suites (:func:`refnlos.bench.run.resolve_suites`, resolved in the head
        tree; a suite missing from the base tree is left out there).
    output : folder for ``base.json``, ``head.json`` and ``comparison.txt`` (default: a new
        temporary folder, kept and named in the output).
    quick : :data:`refnlos.bench.run.QUICK` and a
        :data:`refnlos.bench.run.QUICK_CONTINUOUS_BUDGET_S` budget for both sides.
    passes : passes per side, or ``"auto"`` (``min_passes`` … ``max_passes``).
    fail_on, alpha : the comparison's rule (:func:`refnlos.bench.compare.compare_runs`).

    Returns
    -------
    dict
        ``comparison`` (as :func:`refnlos.bench.compare.compare_runs`), ``base``, ``head``
        (paths of the run files), ``text`` (the printed report), ``elapsed_s``.
    """
    from .compare import compare_runs, format_comparison, parse_fail_on

    rules = parse_fail_on(fail_on)
    change = min((t.value for t in rules if t.kind == "rel"), default=0.10) or 0.05
    repo = repo_root(Path(repo).resolve() if repo else None)
    shas = resolve_ref(repo, base_ref), resolve_ref(repo, head_ref)
    fixed = None if passes == "auto" else int(passes)
    if fixed is not None and fixed < 1:
        raise BenchError("--passes: must be >= 1 (or auto)")
    max_passes = max_passes or (fixed or R.MAX_PASSES)
    budget = time_budget_s if time_budget_s is not None else (
        R.QUICK_CONTINUOUS_BUDGET_S if quick else None)
    if quick and pass_timeout_s is None:
        pass_timeout_s = 120.0
    out_dir = Path(output) if output else Path(tempfile.mkdtemp(prefix="refnlos-continuous-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    session = uuid.uuid4().hex
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="refnlos-worktrees-") as tmp:
        tmp = Path(tmp)
        with worktree(repo, shas[0], tmp / "base") as ta, \
                worktree(repo, shas[1], tmp / "head") as tb:
            bt = build(ta) + build(tb)
            R._print(f"built {base_ref} ({shas[0][:10]}) and {head_ref} ({shas[1][:10]}) in "
                     f"{bt:.1f} s", progress)
            sel = R.resolve_suites(tb, suites, quick)
            sides = {"base": (ta, R.selection_in(ta, sel)), "head": (tb, R.selection_in(tb, sel))}
            for k, (t, s) in sides.items():
                if not s:
                    raise BenchError(f"{k} tree ({t}) has none of the suites {sel}")
            results = {"base": [], "head": []}
            target = fixed or min_passes
            k = clean = 0
            work = tmp / "passes"
            work.mkdir()
            most = fixed or 2 * max_passes
            while (clean if fixed is None else k) < target and k < most:
                order = ("base", "head") if k % 2 == 0 else ("head", "base")
                for side in order:
                    t, s = sides[side]
                    r = R.run_pass(t, s, work, k, label=side, pytest_args=pytest_args,
                                   timeout_s=pass_timeout_s)
                    R._print(R._pass_line(r["info"], r["json"]), progress)
                    if r["json"] is None:
                        raise BenchError(f"{side} ({t}): pass {k} wrote no benchmark JSON "
                                         f"(pytest exit {r['info']['rc']}): "
                                         f"{r['info'].get('log_tail', '')[-1500:]}")
                    results[side].append(r)
                k += 1
                if not (results["base"][-1]["info"]["disturbed"] or
                        results["head"][-1]["info"]["disturbed"]):
                    clean += 1
                elif fixed is None:
                    R._print(f"pair {k - 1} disturbed: run another one (disturbed passes are "
                             "left out of the comparison where enough others remain)", progress)
                if fixed is None:
                    merged = [R.merge_passes(results[sd], tree=sides[sd][0],
                                             selection=sides[sd][1]) for sd in results]
                    target = min(max_passes, max(min_passes,
                                                 R.more_passes_needed(merged, change,
                                                                      alpha=alpha)))
                    per_pair = (time.perf_counter() - t0) / k
                    if budget is not None and clean < target and \
                            time.perf_counter() - t0 + per_pair > budget:
                        R._print(f"time budget {budget:.0f} s reached after {k} passes per "
                                 f"side, {clean} undisturbed pairs (the spread asks for "
                                 f"{target})", progress)
                        break
            runs = {}
            for side, ref, sha in (("base", base_ref, shas[0]), ("head", head_ref, shas[1])):
                runs[side] = R.merge_passes(results[side], tree=sides[side][0],
                                            selection=sides[side][1], quick=quick,
                                            command=command, ref=ref)
                runs[side]["refnlos"].update(interleaved="A B, B A, ...", session=session,
                                             commit=sha,
                                             dirty=False, dirty_paths=[], tree=f"worktree of {ref}")
    elapsed = time.perf_counter() - t0
    for side in runs:
        runs[side]["refnlos"]["elapsed_s"] = elapsed
    pa = write_json(out_dir / "base.json", runs["base"])
    pb = write_json(out_dir / "head.json", runs["head"])
    cmp = compare_runs(runs["base"], runs["head"], rules, alpha=alpha)
    text = (f"bench continuous {base_ref} ({shas[0][:10]}) -> {head_ref} ({shas[1][:10]}): "
            f"{k} interleaved passes per side in {elapsed:.0f} s\n"
            + format_comparison(cmp, base_label=base_ref, new_label=head_ref))
    write_text(out_dir / "comparison.txt", text + "\n")
    write_json(out_dir / "comparison.json", cmp)
    return dict(comparison=cmp, base=pa, head=pb, text=text, elapsed_s=elapsed,
                output=out_dir)

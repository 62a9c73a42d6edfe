"""``refnlos bench run [SUITES] -o RUN.json``: run benchmark suites, keep every raw timing.

A run is made of **passes**: each pass is one pytest process over the selected suites with
pytest-benchmark's ``--benchmark-json`` and the plugin :mod:`refnlos.bench.plugin` (cache state
per row, Dr.Jit backend and threads). Several passes of the same benchmark are merged into
one pytest-benchmark row: ``stats.data`` holds the rounds of every pass in order,
``extra_info["refnlos_rounds_per_pass"]`` how many came from each pass, so that the comparison
can see the between-process spread (:mod:`refnlos.bench.compare`).

Noise discipline:

- **warm-up**: every suite times its rounds after untimed warm-up calls (kernel compilation,
  caches); ``warmup_passes`` extra passes are run first and discarded;
- **rounds from the spread**: with ``passes="auto"`` the first passes measure each
  benchmark's within-pass and between-pass spread, and passes are added until the noisiest
  benchmark could show the ``--fail-on`` change with 90 % power at the family-wise level
  (:func:`refnlos.bench.stats.passes_needed`), within ``max_passes`` and ``time_budget_s``;
- **CPU load**: per pass, the load average before it and the CPU time other processes used
  while it ran (``/proc/stat`` busy time minus the pass's own CPU time, in cores); a pass
  where others used more than :data:`DISTURBED_CORES` of the usable cores is marked
  *disturbed* and warned about; with ``passes="auto"`` it does not count toward the passes
  needed (another is run, at most ``2 × max_passes`` in all), and the comparison leaves it
  out where enough undisturbed passes remain;
- **A/A**: ``refnlos bench compare RUN.json RUN2.json`` of two runs of the same tree is the
  calibration run (docs/regression.md).

``--quick`` selects :data:`QUICK` (three benchmarks, about 6 s per pass on 2 cores) and a time
budget, so that a smoke comparison stays under 2 minutes.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from .files import BenchError, bench_key, read_json, write_json

#: The benchmarks of ``--quick`` (node ids relative to the tree): a warm connect render of
#: the Line and of the Bunny (single laser spot, 2 threads) and a 256×144 confocal + phasor
#: reconstruction.
QUICK = ("benchmarks/bench_throughput.py::test_throughput[line-connect-single-2]",
         "benchmarks/bench_throughput.py::test_throughput[bunny-connect-single-2]",
         "benchmarks/bench_imaging.py::test_reconstructions_per_second[256x144]")
#: Time budget of a ``--quick`` run (one side) and of ``continuous --quick`` (both sides).
QUICK_RUN_BUDGET_S = 50.0
QUICK_CONTINUOUS_BUDGET_S = 95.0
#: A pass is *disturbed* when other processes used more than this share of the usable cores.
DISTURBED_CORES = 0.25
#: Default most passes of an automatic run (per side).
MAX_PASSES = 8
PLUGIN_MODULE = "refnlos_bench_plugin"


# -- the tree and its suites ----------------------------------------------------------------------
def checkout_root() -> Path:
    """The source checkout this package runs from (it holds ``benchmarks/``)."""
    root = Path(__file__).resolve().parents[2]
    if not (root / "benchmarks").is_dir():
        raise BenchError("`refnlos bench run` needs a source checkout of refnlos with its "
                         "benchmarks/ folder (not part of the installed package); run it in a "
                         "clone, or give --tree DIR")
    return root


def resolve_suites(tree: Path, suites: Sequence[str], quick: bool = False) -> List[str]:
    """pytest arguments (paths or node ids relative to ``tree``) of ``suites``.

    A suite is a name (``throughput`` → ``benchmarks/bench_throughput.py``), a file name or
    path, a folder, or a node id (``FILE::test[params]``). None and not ``quick``: the whole
    ``benchmarks/`` folder; ``quick``: :data:`QUICK` (plus ``suites`` if given).

    Raises
    ------
    BenchError
        naming a suite that is not in ``tree`` and the suites that are.
    """
    tree = Path(tree)
    out: List[str] = list(QUICK) if quick else []
    for s in suites or ():
        path, sep, rest = s.partition("::")
        cands = [path, f"benchmarks/{path}", f"benchmarks/bench_{path}.py",
                 f"benchmarks/{path}.py"]
        hit = next((c for c in cands if (tree / c).exists()), None)
        if hit is None:
            have = sorted(p.stem[len("bench_"):] for p in (tree / "benchmarks").glob("bench_*.py"))
            raise BenchError(f"suite {s!r}: no such file in {tree} (suites: "
                             f"{', '.join(have) or 'none'}; or give a path or a node id "
                             "FILE::test)")
        out.append(hit + (sep + rest if sep else ""))
    if not out:
        if not (tree / "benchmarks").is_dir():
            raise BenchError(f"{tree}: no benchmarks/ folder; name the suites to run")
        out = ["benchmarks"]
    return out


def selection_in(tree: Path, selection: Sequence[str]) -> List[str]:
    """The part of ``selection`` whose files exist in ``tree`` (a benchmark added on one side of
    a comparison is missing on the other)."""
    return [s for s in selection if (Path(tree) / s.partition("::")[0]).exists()]


# -- environment ---------------------------------------------------------------------------------
def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def machine() -> dict:
    """Host name, CPU model, logical / usable CPUs, memory, OS and Python of this machine."""
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    ram = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                ram = int(line.split()[1]) * 1024
                break
    except OSError:
        pass
    return dict(node=platform.node(), cpu=cpu, logical_cpus=os.cpu_count(),
                usable_cpus=usable_cpus(), ram_bytes=ram,
                os=f"{platform.system()} {platform.release()}",
                python=platform.python_version())


def _git(tree: Path, *args, strip: bool = True) -> Optional[str]:
    try:
        p = subprocess.run(["git", *args], cwd=str(tree), capture_output=True, text=True,
                           timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if p.returncode != 0:
        return None
    return p.stdout.strip() if strip else p.stdout


def git_state(tree: Path) -> dict:
    """``commit`` (full sha or None), ``dirty`` (uncommitted changes to tracked or untracked
    files outside the ignored ones) and ``dirty_paths`` (the first 20) of ``tree``."""
    sha = _git(tree, "rev-parse", "HEAD")
    st = _git(tree, "status", "--porcelain", "--untracked-files=normal", strip=False)
    paths = [ln[3:] for ln in (st or "").splitlines() if ln.strip()]
    return dict(commit=sha, dirty=bool(paths) if st is not None else None,
                dirty_paths=paths[:20], branch=_git(tree, "rev-parse", "--abbrev-ref", "HEAD"))


def _busy_seconds() -> Optional[float]:
    """CPU seconds the whole machine spent busy since boot (``/proc/stat``), or None."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()
    except OSError:
        return None
    if not parts or parts[0] != "cpu":
        return None
    v = [int(x) for x in parts[1:]]
    # user nice system idle iowait irq softirq steal (guest is inside user)
    busy = v[0] + v[1] + v[2] + (v[5] if len(v) > 5 else 0) + (v[6] if len(v) > 6 else 0) + \
        (v[7] if len(v) > 7 else 0)
    return busy / os.sysconf("SC_CLK_TCK")


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def plugin_dir(parent: Path) -> Path:
    """A folder holding this package's pytest plugin as ``refnlos_bench_plugin.py`` (it must
    load in any measured tree, also one whose refnlos has no bench package)."""
    d = Path(parent) / "plugin"
    d.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(__file__).with_name("plugin.py"), d / f"{PLUGIN_MODULE}.py")
    return d


# -- one pass -------------------------------------------------------------------------------------
def run_pass(tree: Path, selection: Sequence[str], workdir: Path, index: int, *,
             label: str = "", pytest_args: Sequence[str] = (), timeout_s: Optional[float] = None,
             env: Optional[Dict[str, str]] = None, warmup: bool = False) -> dict:
    """Run one pass (a pytest process) of ``selection`` in ``tree``.

    Returns
    -------
    dict
        ``json`` (the pass's pytest-benchmark output, or None when it wrote none), ``records``
        (the suites' ``REFNLOS_BENCH_RECORD`` records, or None), and ``info``: ``index``,
        ``side``, ``warmup``, ``start`` (ISO time), ``wall_s``, ``rc``, ``load1_before``,
        ``others_cores`` (CPU used by other processes while it ran, in cores; None where
        ``/proc/stat`` is unavailable), ``disturbed``, ``log_tail`` (on failure).
    """
    tree = Path(tree)
    workdir = Path(workdir)
    out = workdir / f"pass-{label or 'run'}-{index:03d}.json"
    rec = workdir / f"records-{label or 'run'}-{index:03d}.json"
    log = workdir / f"pass-{label or 'run'}-{index:03d}.log"
    for p in (out, rec):
        if p.exists():
            p.unlink()
    plug = plugin_dir(workdir)
    e = dict(os.environ)
    e.update(env or {})
    e["PYTHONPATH"] = os.pathsep.join([str(plug), str(tree)] + (
        [e["PYTHONPATH"]] if e.get("PYTHONPATH") else []))
    e["REFNLOS_BENCH_RECORD"] = str(rec)
    e.pop("REFNLOS_BENCH_SMOKE", None)
    cmd = [sys.executable, "-m", "pytest", *selection, "-q", "-p", "no:cacheprovider",
           "-p", PLUGIN_MODULE, "-W", "ignore::DeprecationWarning",
           f"--benchmark-json={out}", "--benchmark-columns=median,rounds", *pytest_args]
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    busy0, cpu0, t0 = _busy_seconds(), _children_cpu(), time.perf_counter()
    start = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    with open(log, "w") as f:
        try:
            rc = subprocess.run(cmd, cwd=str(tree), env=e, stdout=f, stderr=subprocess.STDOUT,
                                timeout=timeout_s).returncode
        except subprocess.TimeoutExpired:
            rc = 124
    wall = time.perf_counter() - t0
    busy1, cpu1 = _busy_seconds(), _children_cpu()
    others = None
    if busy0 is not None and busy1 is not None and wall > 0:
        others = max(0.0, (busy1 - busy0) - (cpu1 - cpu0)) / wall
    cores = usable_cpus()
    info = dict(index=index, side=label or None, warmup=warmup, start=start, wall_s=wall, rc=rc,
                load1_before=load1, others_cores=others, usable_cpus=cores,
                disturbed=bool(others is not None and others > DISTURBED_CORES * cores))
    data = read_json(out, "pass output") if out.is_file() else None
    records = None
    if rec.is_file():
        try:
            records = read_json(rec, "records")
        except BenchError:
            records = None
    if rc != 0 or data is None:
        info["log_tail"] = log.read_text(errors="replace")[-3000:]
    return dict(json=data, records=records, info=info)


# -- merging passes -------------------------------------------------------------------------------
def merge_passes(passes: Sequence[dict], *, tree: Path, selection: Sequence[str],
                 quick: bool = False, command: str = "", ref: Optional[str] = None) -> dict:
    """One pytest-benchmark run file from the non-warm-up ``passes`` of :func:`run_pass`.

    Each benchmark's ``stats.data`` is the concatenation of its rounds over the passes (the
    other ``stats`` fields recomputed), ``extra_info`` the first pass's plus
    ``refnlos_rounds_per_pass``, ``refnlos_pass_disturbed`` (per pass: other processes took the
    cores, :func:`run_pass`) and ``refnlos_cache_state`` (``mixed: ...`` when the passes
    disagree). The ``refnlos`` section holds the commit, dirty flag, machine, backend, threads,
    the passes' CPU load and their records.

    Raises
    ------
    BenchError
        when no pass produced benchmark output (the last pass's log tail in the message).
    """
    from .compare import summary_stats

    timed = [p for p in passes if not p["info"]["warmup"]]
    with_json = [p for p in timed if p["json"] is not None]
    if not with_json:
        tail = timed[-1]["info"].get("log_tail", "") if timed else ""
        raise BenchError(f"no benchmark ran (pytest wrote no benchmark JSON; exit status "
                         f"{timed[-1]['info']['rc'] if timed else '?'}): {tail[-1500:]}")
    first = with_json[0]["json"]
    rows: Dict[str, dict] = {}
    order: List[str] = []
    for p in with_json:
        seen = set()
        for b in p["json"].get("benchmarks", []):
            k = bench_key(b)
            if k in seen:
                continue
            seen.add(k)
            data = list((b.get("stats") or {}).get("data") or [])
            if k not in rows:
                order.append(k)
                rows[k] = dict(b, extra_info=dict(b.get("extra_info") or {}), _data=[],
                               _pp=[], _states=[], _dist=[])
            rows[k]["_data"] += data
            rows[k]["_pp"].append(len(data))
            rows[k]["_dist"].append(bool(p["info"].get("disturbed")))
            rows[k]["_states"].append((b.get("extra_info") or {}).get("refnlos_cache_state"))
    benchmarks = []
    for k in order:
        r = rows.pop(k)
        data, pp, states = r.pop("_data"), r.pop("_pp"), r.pop("_states")
        dist = r.pop("_dist")
        if not data:
            continue
        r["stats"] = summary_stats(data)
        r["extra_info"]["refnlos_rounds_per_pass"] = pp
        r["extra_info"]["refnlos_pass_disturbed"] = dist
        uniq = sorted({s for s in states if s})
        if uniq:
            r["extra_info"]["refnlos_cache_state"] = uniq[0] if len(uniq) == 1 else \
                "mixed: " + ", ".join(uniq)
        benchmarks.append(r)
    pass_info = [p["info"] for p in passes]
    bk = (first.get("refnlos_pass") or {})
    threads = sorted({(p["json"].get("refnlos_pass") or {}).get("threads") for p in with_json}
                     - {None})
    records = [p["records"] for p in timed if p["records"] is not None]
    git = git_state(tree)
    out = {k: v for k, v in first.items() if k not in ("benchmarks", "refnlos_pass")}
    out["benchmarks"] = benchmarks
    out["refnlos"] = dict(
        format=1, command=command, tree=str(tree), ref=ref, commit=git["commit"],
        dirty=git["dirty"], dirty_paths=git["dirty_paths"], branch=git["branch"],
        machine=machine(), backend=bk.get("backend"),
        threads=threads[0] if len(threads) == 1 else (threads or None),
        drjit=bk.get("drjit"), refnlos_version=bk.get("refnlos"), selection=list(selection),
        quick=bool(quick), passes=pass_info, records=records,
        disturbed_passes=sum(1 for p in pass_info if p["disturbed"] and not p["warmup"]))
    return out


# -- how many passes ----------------------------------------------------------------------------
def more_passes_needed(side_runs: Sequence[dict], change: float, *, alpha: float = 0.05,
                       power: float = 0.9) -> int:
    """Passes per side that the noisiest benchmark of the merged runs ``side_runs`` needs to
    detect a relative ``change`` (:func:`refnlos.bench.stats.passes_needed`, Bonferroni over the
    benchmarks; disturbed passes left out as the comparison does). Before the second pass the
    between-pass spread is taken as half the within spread."""
    from . import stats as S
    from .compare import clean_rounds

    need, names = 1, set()
    for run in side_runs:
        for b in run.get("benchmarks", []):
            names.add(bench_key(b))
    for run in side_runs:
        for b in run.get("benchmarks", []):
            data, pp, _ = clean_rounds(b)
            passes = S.split_passes(data, pp)
            s_w, s_b = S.spread_components(passes)
            if len(passes) < 2:
                s_b = 0.5 * s_w
            r = max(1, int(round(sum(len(p) for p in passes) / len(passes))))
            need = max(need, S.passes_needed(s_w, s_b, r, change, alpha=alpha, power=power,
                                             family=len(names)))
    return need


def _print(msg: str, progress: bool):
    if progress:
        print(msg, file=sys.stderr, flush=True)


def _pass_line(info: dict, json_) -> str:
    n = len(json_.get("benchmarks", [])) if json_ else 0
    load = "" if info["others_cores"] is None else f", others used {info['others_cores']:.2f} cores"
    flag = " DISTURBED" if info["disturbed"] else ""
    fail = f", pytest exit {info['rc']}" if info["rc"] else ""
    return (f"pass {info['index']}{' (' + info['side'] + ')' if info['side'] else ''}"
            f"{' warm-up' if info['warmup'] else ''}: {n} benchmarks in {info['wall_s']:.1f} s"
            f"{load}{fail}{flag}")


def bench_run(output, suites: Sequence[str] = (), *, tree=None, quick: bool = False,
              passes="auto", min_passes: int = 3, max_passes: Optional[int] = None,
              warmup_passes: int = 0,
              time_budget_s: Optional[float] = None, change: float = 0.10,
              pytest_args: Sequence[str] = (), pass_timeout_s: Optional[float] = None,
              progress: bool = True, command: str = "") -> dict:
    """Run ``suites`` of ``tree`` (default: this checkout) in passes and write one run file.

    Parameters
    ----------
    output : the run file to write (JSON, atomically).
    suites : see :func:`resolve_suites`.
    quick : :data:`QUICK` and a :data:`QUICK_RUN_BUDGET_S` time budget.
    passes : a number of passes, or ``"auto"`` (from the observed spread, module docstring).
    min_passes, max_passes : the fewest and most passes of ``"auto"`` (default 3, so that the
        pass-level test applies, and :data:`MAX_PASSES`).
    warmup_passes : passes run first and discarded.
    time_budget_s : no new pass starts once the run would exceed it (``"auto"`` only).
    change : the relative change ``"auto"`` sizes the run for (the ``--fail-on`` threshold).

    Returns
    -------
    dict
        the run file's content.
    """
    tree = Path(tree).resolve() if tree else checkout_root()
    selection = resolve_suites(tree, suites, quick)
    fixed = None if passes == "auto" else int(passes)
    if fixed is not None and fixed < 1:
        raise BenchError("--passes: must be >= 1 (or auto)")
    max_passes = max_passes or (fixed or MAX_PASSES)
    budget = time_budget_s if time_budget_s is not None else (QUICK_RUN_BUDGET_S if quick
                                                              else None)
    if quick and pass_timeout_s is None:
        pass_timeout_s = 120.0
    t0 = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory(prefix="refnlos-bench-") as tmp:
        tmp = Path(tmp)
        i = 0
        for _ in range(warmup_passes):
            r = run_pass(tree, selection, tmp, i, pytest_args=pytest_args, warmup=True,
                         timeout_s=pass_timeout_s)
            _print(_pass_line(r["info"], r["json"]), progress)
            results.append(r)
            i += 1
        target = fixed or min_passes
        done = clean = 0
        most = fixed or 2 * max_passes
        while (clean if fixed is None else done) < target and done < most:
            r = run_pass(tree, selection, tmp, i, pytest_args=pytest_args,
                         timeout_s=pass_timeout_s)
            _print(_pass_line(r["info"], r["json"]), progress)
            results.append(r)
            i += 1
            done += 1
            clean += not r["info"]["disturbed"]
            if r["json"] is None:
                break
            if fixed is None:
                merged = merge_passes(results, tree=tree, selection=selection, quick=quick)
                target = min(max_passes, max(min_passes, more_passes_needed([merged], change)))
                per = (time.perf_counter() - t0) / len(results)
                if budget is not None and clean < target and \
                        time.perf_counter() - t0 + per > budget:
                    _print(f"time budget {budget:.0f} s reached after {done} passes (the "
                           f"spread asks for {target})", progress)
                    break
        run = merge_passes(results, tree=tree, selection=selection, quick=quick,
                           command=command)
    run["refnlos"]["elapsed_s"] = time.perf_counter() - t0
    write_json(output, run)
    if run["refnlos"]["disturbed_passes"]:
        _print(f"warning: {run['refnlos']['disturbed_passes']} disturbed passes (other processes "
               f"used more than {DISTURBED_CORES:.0%} of the {usable_cpus()} cores); the "
               "timings are noisier than usual", progress)
    return run

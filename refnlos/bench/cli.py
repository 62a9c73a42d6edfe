"""``refnlos bench`` on the command line, and the baseline options of ``refnlos validate
--compare`` and ``refnlos compare --baseline``.

:func:`add_parser` registers ``bench`` and its subcommands on the main parser's subparsers;
:func:`main` runs one. Importing this module is cheap (NumPy, SciPy, pandas and pytest are
imported by the subcommands that use them). Exit status: 0 nothing got worse; 1 a regression,
drift or worse method was found (each one named); 2 bad input (a file, an option, a ref).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

_DEF_FAIL = "median:10%"


def _fail_on_arg(p):
    p.add_argument("--fail-on", action="append", default=None, metavar="STAT:N%",
                   help="a regression is a slowdown beyond this (median:10%%, mean:5%%, or "
                        "median:0.002 for seconds; repeat or comma-separate; default "
                        f"{_DEF_FAIL.replace('%', '%%')}) that is also significant")


def _passes_args(p):
    p.add_argument("--quick", action="store_true",
                   help="a small subset (warm Line and Bunny renders, a 256x144 "
                        "reconstruction) in a time budget: a smoke comparison under 2 minutes")
    p.add_argument("--passes", default="auto", metavar="N|auto",
                   help="pytest processes per side; auto (default): from the observed spread, "
                        "enough for the --fail-on change with 90%% power")
    p.add_argument("--min-passes", type=int, default=3, help="fewest passes of auto (default 3)")
    p.add_argument("--max-passes", type=int, default=None,
                   help="most passes of auto (default 8)")
    p.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="start no pass that would end after S seconds (auto only; --quick: "
                        "50 s for run, 95 s for continuous)")
    p.add_argument("-k", dest="keyword", default=None, metavar="EXPR",
                   help="pytest -k selection inside the suites")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``bench`` (run, compare, continuous, history, accuracy, quality)."""
    p = subparsers.add_parser(
        "bench", help="regression benchmarks: run, compare two runs, compare two commits",
        description="Regression benchmarks (docs/regression.md): timings with a significance "
                    "test, validation accuracy and method quality against a baseline.")
    sub = p.add_subparsers(dest="bench_command", metavar="SUBCOMMAND")

    q = sub.add_parser("run", help="run benchmark suites, write one pytest-benchmark JSON",
                       description="Run the suites of benchmarks/ in passes (one pytest process "
                                   "each) and write every raw timing, the commit, dirty flag, "
                                   "machine, Dr.Jit backend and threads, CPU load and each "
                                   "row's cache state to one pytest-benchmark JSON file.")
    q.add_argument("suites", nargs="*", help="suite names (throughput, imaging, ...), files or "
                                             "node ids (default: all of benchmarks/)")
    q.add_argument("-o", "--output", required=True, metavar="RUN.json", help="run file")
    q.add_argument("--tree", default=None, metavar="DIR",
                   help="the checkout to measure (default: this one)")
    q.add_argument("--warmup-passes", type=int, default=0,
                   help="passes run first and discarded (default 0)")
    _passes_args(q)
    _fail_on_arg(q)

    q = sub.add_parser("compare", help="compare two run files: ratio, 95%% interval, test",
                       description="Per benchmark: the ratio new/base of the medians with its "
                                   "95% bootstrap interval and a Mann-Whitney U test "
                                   "(Holm-adjusted). Exit 1 when a benchmark is slower beyond "
                                   "--fail-on and significantly so.")
    q.add_argument("base", help="base run file (pytest-benchmark JSON)")
    q.add_argument("new", help="new run file")
    _fail_on_arg(q)
    q.add_argument("--alpha", type=float, default=0.05,
                   help="family-wise significance level (default 0.05)")
    q.add_argument("--json", default=None, metavar="OUT.json",
                   help="also write the comparison as JSON")

    q = sub.add_parser("continuous", help="build two commits, run them interleaved, compare",
                       description="Check out BASE_REF and HEAD_REF in temporary git worktrees, "
                                   "run their benchmarks interleaved (A B, B A, ...) in one "
                                   "session and compare them like `bench compare`.")
    q.add_argument("base_ref", help="base commit (branch, tag, sha)")
    q.add_argument("head_ref", nargs="?", default="HEAD", help="head commit (default HEAD)")
    q.add_argument("suites", nargs="*", help="suites (as for `bench run`)")
    q.add_argument("--repo", default=None, metavar="DIR",
                   help="the git repository (default: the one of the current folder)")
    q.add_argument("-o", "--output", default=None, metavar="DIR",
                   help="folder for base.json, head.json, comparison.txt (default: a new "
                        "temporary folder)")
    q.add_argument("--alpha", type=float, default=0.05, help="family-wise level (default 0.05)")
    _passes_args(q)
    _fail_on_arg(q)

    q = sub.add_parser("history", help="plot each benchmark across commits",
                       description="Order run files by commit time and plot each benchmark's "
                                   "median (95% interval) per machine; regressions against the "
                                   "previous run are marked. Writes DIR/index.html, "
                                   "DIR/history.csv and DIR/plots/*.png.")
    q.add_argument("runs", nargs="+", help="run files")
    q.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    _fail_on_arg(q)

    q = sub.add_parser("accuracy", help="compare two validation results.json files",
                       description="Flag validation cases whose metric moved beyond its own "
                                   "statistical noise (as `refnlos validate --compare`).")
    q.add_argument("base", help="base results.json (or its report folder)")
    q.add_argument("new", help="new results.json (or its report folder)")
    q.add_argument("--z", type=float, default=None,
                   help="|z| beyond which a move counts (default: family-wise 5%%)")
    q.add_argument("--all", action="store_true", help="list every case, not only those moved")

    q = sub.add_parser("quality", help="compare two method-comparison tables",
                       description="Flag per method and metric (overall and per scene) the "
                                   "quality changes whose bootstrap interval excludes zero (as "
                                   "`refnlos compare --baseline`).")
    q.add_argument("base", help="baseline results.parquet (or its study folder)")
    q.add_argument("new", help="new results.parquet (or its study folder)")
    q.add_argument("--by", action="append", default=None, metavar="COLUMN",
                   help="also compare per value of this column (default: scene; repeat)")
    q.add_argument("--all", action="store_true", help="list every group, not only flagged ones")
    return p


def _passes(text) -> object:
    from .files import BenchError

    if str(text) == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        raise BenchError(f"--passes: {text!r} is not a whole number or 'auto'") from None
    if n < 1:
        raise BenchError("--passes: must be >= 1 (or auto)")
    return n


def _change(fail_on) -> float:
    from .compare import parse_fail_on

    rel = [t.value for t in parse_fail_on(fail_on) if t.kind == "rel"]
    return (min(rel) if rel else 0.10) or 0.05


def _cmd_run(args) -> int:
    from .run import bench_run

    extra = ["-k", args.keyword] if args.keyword else []
    _change(args.fail_on)    # a bad --fail-on fails before any work
    run = bench_run(args.output, args.suites, tree=args.tree, quick=args.quick,
                    passes=_passes(args.passes), min_passes=args.min_passes,
                    max_passes=args.max_passes, warmup_passes=args.warmup_passes,
                    time_budget_s=args.time_budget, change=_change(args.fail_on),
                    pytest_args=extra, progress=not args.no_progress,
                    command="refnlos " + " ".join(sys.argv[1:]))
    ref = run["refnlos"]
    print(f"bench run: {len(run['benchmarks'])} benchmarks, "
          f"{len([p for p in ref['passes'] if not p['warmup']])} passes in "
          f"{ref['elapsed_s']:.1f} s ({ref['commit'] and ref['commit'][:10]}"
          f"{'*' if ref['dirty'] else ''}, {ref['backend']}, {ref['threads']} threads); "
          f"wrote {args.output}")
    return 0


def _cmd_compare(args) -> int:
    from .compare import compare_files, exit_status, format_comparison
    from .files import write_json

    cmp = compare_files(args.base, args.new, args.fail_on, alpha=args.alpha)
    print(format_comparison(cmp, base_label=Path(args.base).name, new_label=Path(args.new).name))
    if args.json:
        write_json(args.json, cmp)
    return exit_status(cmp)


def _cmd_continuous(args) -> int:
    from .compare import exit_status
    from .continuous import bench_continuous

    extra = ["-k", args.keyword] if args.keyword else []
    r = bench_continuous(args.base_ref, args.head_ref, args.suites, repo=args.repo,
                         output=args.output, quick=args.quick, passes=_passes(args.passes),
                         min_passes=args.min_passes, max_passes=args.max_passes,
                         time_budget_s=args.time_budget, fail_on=args.fail_on,
                         alpha=args.alpha, pytest_args=extra, progress=not args.no_progress,
                         command="refnlos " + " ".join(sys.argv[1:]))
    print(r["text"])
    print(f"wrote {r['base']}, {r['head']} and {Path(r['output']) / 'comparison.txt'}")
    return exit_status(r["comparison"])


def _cmd_history(args) -> int:
    from .compare import parse_fail_on
    from .history import write_history

    parse_fail_on(args.fail_on)
    h = write_history(args.runs, args.output, args.fail_on)
    for label, name in h["regressions"]:
        print(f"regression at {label}: {name}")
    print(f"bench history: {len(h['plots'])} benchmarks over {len(args.runs)} runs; wrote "
          f"{h['index']}")
    return 0


def _cmd_accuracy(args) -> int:
    from .accuracy import compare_files, format_results

    cmp = compare_files(args.base, args.new, z_crit=args.z)
    print(format_results(cmp, all_rows=args.all))
    return 1 if cmp["drifts"] else 0


def _cmd_quality(args) -> int:
    from .quality import compare_files, format_quality

    cmp = compare_files(args.base, args.new, by=tuple(args.by or ("scene",)))
    print(format_quality(cmp, all_rows=args.all))
    return 1 if cmp["worse"] else 0


_COMMANDS = {"run": _cmd_run, "compare": _cmd_compare, "continuous": _cmd_continuous,
             "history": _cmd_history, "accuracy": _cmd_accuracy, "quality": _cmd_quality}


def main(args) -> int:
    """Run the ``bench`` subcommand of parsed ``args``; 2 (with the usage) when none is given."""
    from .files import BenchError

    if not getattr(args, "bench_command", None):
        print("refnlos bench: give a subcommand: " + ", ".join(_COMMANDS) +
              " (see `refnlos bench --help`)", file=sys.stderr)
        return 2
    if args.bench_command in ("run", "continuous") and args.min_passes < 1:
        raise BenchError("--min-passes: must be >= 1")
    return _COMMANDS[args.bench_command](args)


# -- the baseline options of `refnlos validate` and `refnlos compare` -----------------------------
def load_validation_baseline(path) -> dict:
    """The ``--compare BASE.json`` of ``refnlos validate``, read and checked before the suite
    runs (:class:`refnlos.bench.files.BenchError` on a bad file)."""
    from .accuracy import load_results

    return load_results(path)


def validation_against(base: dict, new_path) -> int:
    """Print the comparison of the suite's new ``results.json`` with ``base``; 1 when a case
    drifted toward failing, else 0."""
    from .accuracy import compare_results, format_results, load_results

    cmp = compare_results(base, load_results(new_path))
    print(format_results(cmp))
    return 1 if cmp["drifts"] else 0


def load_quality_baseline(path):
    """The ``--baseline OLD/results.parquet`` of ``refnlos compare``, read and checked before
    the study runs."""
    from .quality import read_results

    return read_results(path)


def quality_against(base, base_path, out_dir) -> int:
    """Compare the study table in ``out_dir`` with ``base``, print the flagged changes and write
    ``out_dir/baseline.md`` and ``baseline.csv``; 1 when a method got worse, else 0."""
    from .quality import compare_tables, format_quality, read_results, write_baseline_report

    cmp = compare_tables(base, read_results(out_dir))
    print(format_quality(cmp))
    print(f"wrote {write_baseline_report(cmp, out_dir, base_path)}")
    return 1 if cmp["worse"] else 0

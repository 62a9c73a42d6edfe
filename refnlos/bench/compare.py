"""``refnlos bench compare BASE.json NEW.json``: per benchmark the ratio of the new timing to
the base one with its 95 % interval, a significance test, and the verdict.

The decision rule, per benchmark present in both files (``--fail-on median:10%`` by default).
Two designs are told apart:

*Two independent runs* (two ``refnlos bench run`` files, or plain pytest-benchmark files):

1. **Ratio**: median(new) / median(base) of the raw round times (``mean:`` thresholds use the
   means), with its 95 % percentile-bootstrap interval (2000 resamples; of whole passes when
   a side holds 3 or more, so a between-process offset widens it:
   :func:`refnlos.bench.stats.bootstrap_ratio`).
2. **Test**: the two-sided Mann–Whitney U test of the rounds.

*One interleaved session* (``refnlos bench continuous``: both files carry the same
``refnlos.session``, pass k of the base ran next to pass k of the head), from 3 pairs:

1. **Ratio**: the median over the pairs of each pair's median(new) / median(base), with the
   95 % bootstrap interval of that median over the pairs
   (:func:`refnlos.bench.stats.paired_ratio`);
2. **Test**: van Elteren's stratified U test, the pairs as strata
   (:func:`refnlos.bench.stats.stratified_mann_whitney`).

The machine's drift from pair to pair (another job starting, the CPU clock) cancels in both;
it does not cancel between independent runs, which is why ``continuous`` is the command for a
decision on a shared machine.

Then, in both designs:

3. **Significance** = the p-value, Holm-adjusted over the benchmarks compared (family-wise
   5 %), below alpha **and** the 95 % interval excluding 1. (Welch's t on the pass medians is
   reported as ``p_pass`` but does not decide: with 3-8 passes it has too few degrees of
   freedom to see a 30 % slowdown through a shared machine's noise.)
4. **Disturbed passes** (other processes used more than a quarter of the cores while the pass
   ran, measured by ``refnlos bench run``) are left out of a side when at least 3 undisturbed
   passes remain (in a session: the whole pair); the exclusion uses only the CPU accounting,
   never the timings. With fewer, every pass counts and a regression found on them carries a
   warning (interleaving still balances a load that lasts the whole session).
5. **Regression** = significant, slower, and the point change beyond the threshold (a
   relative threshold on the ratio, or an absolute one in seconds on the difference).
   *Faster* is reported the same way and never fails.

The command exits with status 1 when any benchmark is a regression, naming each one, and 0
otherwise. Warnings (not verdicts): different machines, backends or thread counts, a
disturbed pass (CPU taken by other processes), a different cache state (new scene vs cached),
and too few rounds for the test to ever reach significance.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from typing import Dict, List, Optional, Sequence

import numpy as np

from .files import (BenchError, bench_key, load_run, machine_key, pass_disturbed,
                    rounds_per_pass)
from . import stats as S

#: ``--fail-on`` default.
DEFAULT_FAIL_ON = "median:10%"
#: Disturbed passes are left out of a side when at least this many undisturbed ones remain.
MIN_CLEAN_PASSES = 3


@dataclasses.dataclass(frozen=True)
class Threshold:
    """One ``--fail-on`` rule: ``stat`` (median | mean) and a relative (``rel``, 0.1 = 10 %)
    or absolute (``abs``, seconds) size of the slowdown that counts."""

    stat: str
    kind: str
    value: float

    def text(self) -> str:
        if self.kind == "rel":
            return f"{self.stat}:{self.value * 100:g}%"
        return f"{self.stat}:{self.value:g}s"


_FAIL_RE = re.compile(r"^\s*(median|mean|min|max)\s*:\s*([0-9.eE+-]+)\s*(%|s)?\s*$")


def parse_fail_on(texts) -> List[Threshold]:
    """``--fail-on`` values (``median:10%``, ``mean:5%``, ``median:0.002`` seconds; several
    allowed, comma-separated or repeated) as :class:`Threshold` rules.

    Raises
    ------
    BenchError
        naming the value and the accepted forms.
    """
    if texts is None:
        texts = [DEFAULT_FAIL_ON]
    if isinstance(texts, str):
        texts = [texts]
    out = []
    for text in texts:
        for part in str(text).split(","):
            m = _FAIL_RE.match(part)
            if not m:
                raise BenchError(f"--fail-on: {part!r} is not STAT:N% or STAT:SECONDS with STAT "
                                 "median or mean (e.g. median:10%)")
            stat, num, unit = m.group(1), float(m.group(2)), m.group(3)
            if stat in ("min", "max"):
                raise BenchError(f"--fail-on: {part!r}: a {stat}imum has no sampling interval "
                                 "to test; use median (or mean)")
            if not math.isfinite(num) or num < 0:
                raise BenchError(f"--fail-on: {part!r}: the threshold must be >= 0")
            if unit == "%":
                out.append(Threshold(stat, "rel", num / 100.0))
            else:
                out.append(Threshold(stat, "abs", num))
    if not out:
        raise BenchError("--fail-on: no threshold given (e.g. median:10%)")
    return out


def _seed(name: str, seed: int) -> int:
    return int.from_bytes(hashlib.sha1(f"{seed}:{name}".encode()).digest()[:8], "little")


def clean_rounds(b: dict, also=None):
    """(data, rounds per pass, excluded passes) of benchmark ``b`` without its disturbed
    passes (other processes took the cores while they ran, measured by ``refnlos bench run``)
    when at least :data:`MIN_CLEAN_PASSES` of its passes are undisturbed; else every pass
    (excluded -1: too few undisturbed passes to decide on). The exclusion depends only on the
    CPU accounting, never on the timings. ``also``: more passes to leave out (the disturbed
    partners of an interleaved session)."""
    data = list(b["stats"]["data"])
    pp, dist = rounds_per_pass(b), pass_disturbed(b)
    if dist is not None and also is not None and len(also) == len(dist):
        dist = [x or y for x, y in zip(dist, also)]
    if not pp or not dist or not any(dist):
        return data, pp, 0
    passes = S.split_passes(data, pp)
    keep = [p for p, d in zip(passes, dist) if not d]
    if len(keep) < MIN_CLEAN_PASSES:
        return data, pp, -1
    return [float(x) for p in keep for x in p], [len(p) for p in keep], len(passes) - len(keep)


def _cache_state(b: dict) -> Optional[str]:
    return (b.get("extra_info") or {}).get("refnlos_cache_state")


def _environment_warnings(base: dict, new: dict) -> List[str]:
    w = []
    mb, mn = machine_key(base), machine_key(new)
    if mb != mn:
        w.append(f"the runs come from different machines ({mb} vs {mn}): a ratio mixes the "
                 "change with the machines' difference")
    rb, rn = base.get("refnlos") or {}, new.get("refnlos") or {}
    for key, what in (("backend", "Dr.Jit backend"), ("threads", "Dr.Jit thread count")):
        if rb.get(key) is not None and rn.get(key) is not None and rb[key] != rn[key]:
            w.append(f"different {what}: {rb[key]} vs {rn[key]}")
    for label, r in (("base", rb), ("new", rn)):
        bad = [p for p in r.get("passes") or [] if p.get("disturbed") and not p.get("warmup")]
        if bad:
            worst = max(p.get("others_cores", 0.0) or 0.0 for p in bad)
            w.append(f"{label}: {len(bad)} of {len(r['passes'])} passes were disturbed (other "
                     f"processes used up to {worst:.2f} cores while they ran)")
        if r.get("dirty"):
            w.append(f"{label}: measured on a tree with uncommitted changes "
                     f"({(r.get('commit') or '?')[:10]}*)")
    return w


def compare_runs(base: dict, new: dict, fail_on=None, *, alpha: float = S.ALPHA,
                 n_boot: int = S.N_BOOT, seed: int = 0) -> dict:
    """Compare two run files' contents (dicts as :func:`refnlos.bench.files.load_run` returns).

    Parameters
    ----------
    base, new : the two runs.
    fail_on : ``--fail-on`` text(s) or a list of :class:`Threshold` (default median:10%).
    alpha : family-wise level of the significance test (Holm over the benchmarks compared).
    n_boot : bootstrap resamples of each interval.
    seed : seed of the bootstrap generators (each benchmark's is derived from its name).

    Returns
    -------
    dict
        ``rows`` (one dict per benchmark: ``name``, ``group``, ``n_base``, ``n_new``,
        ``passes_base``, ``passes_new``, ``base``, ``new`` (the statistic of each side, seconds),
        ``ratio``, ``lo``, ``hi``, ``p_mw``, ``p_strat`` (sessions), ``p_pass``, ``p`` (the
        deciding one), ``p_holm``, ``significant``, ``paired``, ``disturbed``, ``verdict``
        (regression | faster | slower (below threshold) | faster (below threshold) | same |
        only in base | only in new), ``threshold``, ``notes``), ``regressions`` (names),
        ``warnings``, ``thresholds``, ``alpha``, ``compared``.
    """
    rules = fail_on if (isinstance(fail_on, list) and fail_on and
                        isinstance(fail_on[0], Threshold)) else parse_fail_on(fail_on)
    sa, sn = (base.get("refnlos") or {}).get("session"), (new.get("refnlos") or {}).get("session")
    paired = bool(sa) and sa == sn
    stats_used = sorted({r.stat for r in rules}, key=["median", "mean"].index)
    bb = {bench_key(b): b for b in base.get("benchmarks", [])}
    nb = {bench_key(b): b for b in new.get("benchmarks", [])}
    names = sorted(set(bb) | set(nb))
    rows, common = [], []
    for name in names:
        b, n = bb.get(name), nb.get(name)
        group = (b or n).get("group")
        if b is None or n is None:
            rows.append(dict(name=name, group=group, verdict="only in new" if b is None else
                             "only in base", notes=[]))
            continue
        da, dn = pass_disturbed(b), pass_disturbed(n)
        partners = bool(paired and da is not None and dn is not None and len(da) == len(dn))
        a_data, a_pp, a_ex = clean_rounds(b, dn if partners else None)
        b_data, b_pp, b_ex = clean_rounds(n, da if partners else None)
        pa_list, pb_list = S.split_passes(a_data, a_pp), S.split_passes(b_data, b_pp)
        pair = bool(paired and len(pa_list) == len(pb_list)
                    and len(pa_list) >= S.MIN_PASSES_FOR_CLUSTER)
        mw = S.mann_whitney(a_data, b_data)
        pw = S.pass_welch(pa_list, pb_list)
        use_pass = (pw["n_a"] >= S.MIN_PASSES_FOR_WELCH and pw["n_b"] >= S.MIN_PASSES_FOR_WELCH
                    and not math.isnan(pw["p"]))
        strat = S.stratified_mann_whitney(pa_list, pb_list) if pair else None
        p = strat["p"] if pair else mw["p"]
        per_stat = {}
        for k, st in enumerate(stats_used):
            if pair:
                per_stat[st] = S.paired_ratio(pa_list, pb_list, stat=st, n_boot=n_boot,
                                              seed=_seed(name, seed) + k)
            else:
                per_stat[st] = S.bootstrap_ratio(a_data, b_data, stat=st, n_boot=n_boot,
                                                 alpha=0.05, seed=_seed(name, seed) + k,
                                                 a_passes=a_pp, b_passes=b_pp)
        st0 = stats_used[0]
        ratio, lo, hi = per_stat[st0]
        notes = []
        disturbed = a_ex < 0 or b_ex < 0
        if disturbed:
            notes.append("fewer than 3 undisturbed passes (or pairs) on a side: every pass "
                         "counts, disturbed ones too")
        elif a_ex or b_ex:
            notes.append(f"left out the disturbed passes: {a_ex} of base, {b_ex} of new")
        cb, cn = _cache_state(b), _cache_state(n)
        if cb and cn and cb != cn:
            notes.append(f"cache state differs: base {cb}, new {cn}")
        rows.append(dict(name=name, group=group, n_base=len(a_data), n_new=len(b_data),
                         passes_base=len(a_pp) if a_pp else 1,
                         passes_new=len(b_pp) if b_pp else 1, stat=st0,
                         base=float(S._statistic(np.asarray(a_data), st0)),
                         new=float(S._statistic(np.asarray(b_data), st0)),
                         ratio=ratio, lo=lo, hi=hi, p_mw=mw["p"],
                         p_strat=strat["p"] if strat else None,
                         p_pass=pw["p"] if use_pass else None, p=p, per_stat=per_stat,
                         paired=pair, disturbed=disturbed,
                         cache_base=cb, cache_new=cn, notes=notes))
        common.append(rows[-1])
    adj = S.holm([r["p"] for r in common])
    m = len(common)
    for r, pa in zip(common, adj):
        r["p_holm"] = float(pa)
        verdict, hit = None, None
        for rule in rules:
            ratio, lo, hi = r["per_stat"][rule.stat]
            base_v = r["base"] if rule.stat == r["stat"] else \
                float(S._statistic(np.asarray(clean_rounds(bb[r["name"]])[0]), rule.stat))
            big = (ratio - 1.0 > rule.value) if rule.kind == "rel" else \
                (base_v * (ratio - 1.0) > rule.value)
            if pa < alpha and lo > 1.0 and big:
                verdict, hit = "regression", rule
                break
        if verdict is None:
            ratio, lo, hi = r["ratio"], r["lo"], r["hi"]
            rule = rules[0]
            if pa < alpha and lo > 1.0:
                verdict = "slower (below threshold)"
            elif pa < alpha and hi < 1.0:
                base_v = r["base"]
                big = (1.0 / ratio - 1.0 > rule.value) if rule.kind == "rel" else \
                    (base_v * (1.0 - ratio) > rule.value)
                verdict, hit = ("faster", rule) if big else ("faster (below threshold)", None)
            else:
                verdict = "same"
        r["significant"] = bool(pa < alpha and (r["lo"] > 1.0 or r["hi"] < 1.0))
        r["verdict"] = verdict
        r["threshold"] = hit.text() if hit else None
        floor = S.min_attainable_p(r["n_base"], r["n_new"])
        if not r["paired"] and floor * max(m, 1) > alpha and m:
            r["notes"].append(f"{r['n_base']} vs {r['n_new']} rounds: the U test cannot reach "
                              f"p < {alpha / max(m, 1):.2g} (Holm's first step over {m}): "
                              "run more rounds (`refnlos bench run --passes N`)")
    regressions = [r["name"] for r in rows if r.get("verdict") == "regression"]
    warnings = _environment_warnings(base, new)
    shaky = [r["name"] for r in rows if r.get("disturbed") and r.get("verdict") == "regression"]
    if shaky:
        warnings.append(f"{len(shaky)} regression(s) rest on passes that ran beside other jobs "
                        "(fewer than 3 undisturbed passes): "
                        + ", ".join(short_name(x) for x in shaky) + "; a rerun on a quieter "
                        "machine confirms them")
    return dict(rows=rows, regressions=regressions, warnings=warnings,
                thresholds=[t.text() for t in rules], alpha=alpha, compared=m)


def _fmt_s(x: Optional[float]) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    for unit, f in (("s", 1.0), ("ms", 1e-3), ("µs", 1e-6), ("ns", 1e-9)):
        if abs(x) >= f or unit == "ns":
            return f"{x / f:.4g} {unit}"
    return f"{x:g} s"


def _fmt_p(p) -> str:
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "n/a"
    return f"{p:.2g}"


def short_name(name: str) -> str:
    """``benchmarks/bench_x.py::test_y[p]`` → ``bench_x.py::test_y[p]``."""
    return name.rsplit("/", 1)[-1]


def format_comparison(cmp: dict, *, base_label: str = "base", new_label: str = "new") -> str:
    """The comparison as a plain-text table, then the warnings and the verdict lines."""
    rows = cmp["rows"]
    head = ("benchmark", f"{base_label}", f"{new_label}", "ratio [95% CI]", "p (Holm)",
            "rounds", "verdict")
    table = []
    for r in rows:
        if "ratio" not in r:
            table.append((short_name(r["name"]), "", "", "", "", "", r["verdict"]))
            continue
        verdict = r["verdict"]
        if verdict == "regression":
            verdict = f"REGRESSION ({(r['ratio'] - 1) * 100:+.1f}% > {r['threshold']})"
        elif verdict == "faster":
            verdict = f"faster ({(r['ratio'] - 1) * 100:+.1f}%)"
        elif verdict == "same":
            verdict = ("not separated (p small, interval includes 1)"
                       if r.get("p_holm", 1.0) < cmp["alpha"] else "no significant change")
        table.append((short_name(r["name"]), f"{r['stat']} {_fmt_s(r['base'])}",
                      _fmt_s(r["new"]), f"{r['ratio']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}]",
                      _fmt_p(r.get("p_holm")),
                      f"{r['n_base']}/{r['n_new']}"
                      + (f" ({r['passes_base']} pairs)" if r.get("paired") else
                         f" ({r['passes_base']}/{r['passes_new']} passes)"
                         if max(r["passes_base"], r["passes_new"]) > 1 else ""),
                      verdict))
    widths = [max(len(str(x[i])) for x in [head] + table) for i in range(len(head))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(head, widths)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in table]
    lines.append("")
    paired = any(r.get("paired") for r in rows)
    test = ("van Elteren's U test stratified by pair, ratio = median of the pairs' ratios"
            if paired else "Mann-Whitney U on the rounds")
    lines.append(f"rule: regression = slower beyond {' or '.join(cmp['thresholds'])} and "
                 f"significant ({test}, Holm-adjusted p < {cmp['alpha']:g} over "
                 f"{cmp['compared']} benchmarks, and the 95% bootstrap interval excludes 1); "
                 "disturbed passes left out where enough others remain")
    for r in rows:
        for note in r.get("notes", []):
            lines.append(f"note: {short_name(r['name'])}: {note}")
    for w in cmp["warnings"]:
        lines.append(f"warning: {w}")
    if cmp["regressions"]:
        lines.append(f"{len(cmp['regressions'])} regression"
                     f"{'' if len(cmp['regressions']) == 1 else 's'}: "
                     + ", ".join(short_name(n) for n in cmp["regressions"]))
    else:
        shaky = [r for r in rows if r.get("disturbed") and r.get("verdict") != "regression"]
        if shaky:
            lines.append(f"no regression found among {cmp['compared']} benchmarks, but "
                         f"{len(shaky)} of them ran with fewer than 3 undisturbed passes (or "
                         "pairs): inconclusive there; rerun on a quieter machine or give a "
                         "larger --time-budget")
        else:
            lines.append(f"no regression among {cmp['compared']} benchmarks")
    return "\n".join(lines)


def compare_files(base_path, new_path, fail_on=None, **kw) -> dict:
    """:func:`compare_runs` of two run files (read and checked by
    :func:`refnlos.bench.files.load_run`)."""
    base, new = load_run(base_path), load_run(new_path)
    if not set(map(bench_key, base["benchmarks"])) & set(map(bench_key, new["benchmarks"])):
        raise BenchError(f"{base_path} and {new_path} have no benchmark in common (compare "
                         "runs of the same suites)")
    return compare_runs(base, new, fail_on, **kw)


def exit_status(cmp: dict) -> int:
    """1 when the comparison found a regression, else 0."""
    return 1 if cmp["regressions"] else 0


def summary_stats(data: Sequence[float]) -> Dict[str, float]:
    """pytest-benchmark's ``stats`` fields of ``data`` (round times, seconds), computed by its
    own :class:`pytest_benchmark.stats.Stats` when installed."""
    try:
        from pytest_benchmark.stats import Stats
    except ImportError:     # pragma: no cover - pytest-benchmark is a dev dependency
        Stats = None
    data = [float(x) for x in data]
    if Stats is not None:
        st = Stats()
        for x in data:
            st.update(x)
        d = st.as_dict()
    else:                   # pragma: no cover
        import statistics

        srt = sorted(data)
        n = len(srt)
        q1 = statistics.median(srt[:n // 2]) if n > 1 else srt[0]
        q3 = statistics.median(srt[(n + 1) // 2:]) if n > 1 else srt[0]
        d = dict(min=srt[0], max=srt[-1], mean=statistics.mean(srt),
                 stddev=statistics.stdev(srt) if n > 1 else 0.0, rounds=n,
                 median=statistics.median(srt), iqr=q3 - q1, q1=q1, q3=q3, iqr_outliers=0,
                 stddev_outliers=0, outliers="0;0", ld15iqr=srt[0], hd15iqr=srt[-1],
                 ops=1.0 / statistics.mean(srt), total=sum(srt))
    d["data"] = data
    d["iterations"] = 1
    return d

"""Bounds and folders of ``refnlos compare`` and ``refnlos dataset`` (#35 item 7), and a fuzz of
study files: every input is refused in one bounded line before any work, or runs.

Each refusal below was a failure found by the #35 attack: a family of 2,000,000 segments and a
dataset of 10^9 scenes ran out of memory, ``-o ""`` wrote into the current folder (and replaced a
README.md there), and two ``compare`` runs on one folder were both allowed.
"""
import copy
import random
import subprocess
import sys
import textwrap
import time
import tracemalloc

import pytest

from compare_helpers import TINY, subprocess_env
from refnlos.compare import StudyError, parse_study
from refnlos.compare import families as fam
from refnlos.compare import spec as spec_mod
from refnlos.compare.dataset import MAX_DATASET_SCENES, parse_dataset_spec
from refnlos.compare.execute import check_output_folder, run_study
from refnlos.compare.spec import tomllib

BASE = tomllib.loads(TINY)


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a render or a reconstruction starts."""
    import refnlos.api

    def fail(*a, **k):
        raise AssertionError("work started before the input was refused")

    monkeypatch.setattr(refnlos.api, "render", fail)
    monkeypatch.setattr(refnlos.api, "reconstruct", fail)


def _study(**edits):
    d = copy.deepcopy(BASE)
    for path, value in edits.items():
        node = d
        *head, last = path.split(".")
        for k in head:
            node = node[int(k)] if isinstance(node, list) else node[k]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return d


def test_family_segment_count_is_bounded(no_work):
    d = _study()
    d["scenes"][1] = {"name": "r", "family": "random_segments", "count": 2_000_000}
    t0 = time.perf_counter()
    with pytest.raises(StudyError, match=r"count: 2000000 segments is more than 10000"):
        parse_study(d)
    assert time.perf_counter() - t0 < 1.0          # refused before any geometry is built
    d["scenes"][1]["count"] = fam.MAX_RANDOM_SEGMENTS  # the bound itself is allowed
    assert parse_study(d).scenes[1].scene.objects.__len__() == fam.MAX_RANDOM_SEGMENTS


def test_scene_expansion_is_bounded_before_building(no_work, monkeypatch):
    built = []
    real = fam.build_family
    monkeypatch.setattr(fam, "build_family", lambda *a, **k: built.append(1) or real(*a, **k))
    d = _study()
    d["scenes"][1]["seeds"] = list(range(spec_mod.MAX_SCENES))   # + the built-in scene
    with pytest.raises(StudyError, match=r"expands to 10000 scenes .* 10001 in all"):
        parse_study(d)
    assert built == []


def test_cell_count_and_capture_size_are_bounded(no_work):
    d = _study()
    d["study"]["seeds"] = list(range(300_000))     # 2 scenes x 2 budgets x 3 methods x 3e5
    with pytest.raises(StudyError, match=r"3600000 cells .* more than 1000000 per study"):
        parse_study(d)
    d = _study(**{"capture.n_bins": 10_000_000, "capture.spads": 8})   # 8e7 > 5e7 cells
    with pytest.raises(StudyError, match=r"\[capture\] n_bins: 8 SPADs x 10000000 bins = 8e\+07"):
        parse_study(d)


def test_dataset_count_is_bounded(no_work):
    data = {"dataset": {"family": "random_segments", "count": 10 ** 9},
            "capture": {"spads": 8, "n_bins": 100}}
    with pytest.raises(StudyError, match=r"\[dataset\] count: 1000000000 scenes is more than"):
        parse_dataset_spec(data)
    data["dataset"]["count"] = MAX_DATASET_SCENES
    assert parse_dataset_spec(data).count == MAX_DATASET_SCENES


def test_output_folder_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "README.md").write_text("mine")
    for bad in ("", "  "):
        with pytest.raises(ValueError, match=r"output: .* is empty; name a new folder"):
            check_output_folder(bad, ("study.json",), "study")
    with pytest.raises(ValueError, match=r"holds files that are not a study's \(README.md\)"):
        check_output_folder(".", ("study.json", "cells"), "study")
    assert (tmp_path / "README.md").read_text() == "mine"
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        check_output_folder("f", ("study.json",), "study")
    (tmp_path / "old" / "cells").mkdir(parents=True)        # an earlier study's folder
    assert check_output_folder("old", ("study.json", "cells"), "study").name == "old"
    assert check_output_folder("new", ("study.json",), "study").name == "new"


def test_cli_refuses_empty_output_and_keeps_readme(tmp_path, tiny_study):
    work = tmp_path / "work"
    work.mkdir()
    (work / "README.md").write_text("mine")
    for out in ("", "."):
        p = subprocess.run([sys.executable, "-m", "refnlos", "compare", str(tiny_study),
                            "-o", out, "--workers", "0"], cwd=work, env=subprocess_env(),
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        assert "output:" in p.stderr and "Traceback" not in p.stderr
    assert (work / "README.md").read_text() == "mine"
    assert sorted(x.name for x in work.iterdir()) == ["README.md"]


def test_second_run_on_one_folder_is_refused(tmp_path, tiny_study):
    """A second ``compare`` on a folder another process is writing is refused at once."""
    from refnlos.compare import load_study
    from refnlos.io._atomic import OutputLockedError

    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from refnlos.io._atomic import output_lock
        with output_lock({str(out / 'study.json')!r}):
            print('held', flush=True)
            time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True, env=subprocess_env())
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        with pytest.raises(OutputLockedError, match=r"another refnlos process \(pid \d+\)"):
            run_study(load_study(tiny_study), out, workers=0, progress=False)
        assert time.perf_counter() - t0 < 5.0
        assert not (out / "cells").exists()      # nothing written by the refused run
    finally:
        holder.kill()
        holder.wait()


# ------------------------------------------------------------------------------ fuzz
def _rand_value(rng, depth=0):
    c = rng.randrange(14)
    if c == 0:
        return rng.randint(-10, 10)
    if c == 1:
        return 10 ** rng.randint(3, 400) * rng.choice([1, -1])      # far beyond float range
    if c == 2:
        return rng.uniform(-1e3, 1e3)
    if c == 3:
        return rng.choice([float("nan"), float("inf"), -float("inf"), 1e308, 5e-324, -0.0])
    if c == 4:
        return rng.choice(["", "none", "x" * rng.randint(1, 5000), "../../etc/passwd",
                           "segments_csv", "Bunny", "phasor", "confocal", "exhaustive", "é\x00",
                           "a.toml", "/dev/zero.json"])
    if c == 5:
        return rng.choice([True, False])
    if c == 6 and depth < 3:
        return [_rand_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    if c == 7 and depth < 3:
        return {str(_rand_value(rng, depth + 1))[:10]: _rand_value(rng, depth + 1)}
    if c == 8:
        return [rng.randint(-3, 3), rng.randint(-3, 3)]
    return rng.choice([[], {}, rng.randint(0, 5), "1", [[1, 2]]])


def _mutate(rng, d):
    d = copy.deepcopy(d)
    for _ in range(rng.randint(1, 4)):
        node, path = d, []
        while isinstance(node, (dict, list)) and node and rng.random() < 0.7:
            k = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
            path.append((node, k))
            node = node[k]
        if not path:
            d[str(_rand_value(rng))[:8]] = _rand_value(rng)
            continue
        parent, k = path[-1]
        r = rng.random()
        if r < 0.15 and isinstance(parent, dict):
            del parent[k]
        elif r < 0.3 and isinstance(parent, dict):
            parent[str(_rand_value(rng))[:12]] = _rand_value(rng)
        else:
            parent[k] = _rand_value(rng)
    return d


def test_fuzz_study_files(tmp_path, no_work):
    """3000 mutated studies (the parsed form of a TOML file, values of every TOML type and
    beyond: 400-digit integers, NaN, 5000-character strings, NUL bytes, nested tables) and 300
    byte-level corruptions of the TOML text: each is valid or refused with one StudyError line of
    at most 600 characters + the path; nothing else is raised, no work starts, memory stays
    small. (Before #35 the same generator raised OverflowError, TypeError, AttributeError and
    OSError from the parser.)"""
    from refnlos.compare import load_study

    rng = random.Random(35)
    tracemalloc.start()
    kinds = {"ok": 0, "refused": 0}
    try:
        for i in range(3000):
            d = _mutate(rng, BASE)
            try:
                parse_study(d, str(tmp_path / "s.toml"))
                kinds["ok"] += 1
            except StudyError as e:
                msg = str(e)
                assert "\n" not in msg and len(msg) <= spec_mod.MAX_ERROR_CHARS, msg[:200]
                kinds["refused"] += 1
        text = TINY.encode()
        for i in range(300):
            b = bytearray(text)
            for _ in range(rng.randint(1, 8)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            p = tmp_path / f"f{i}.toml"
            p.write_bytes(bytes(b))
            try:
                load_study(p)
                kinds["ok"] += 1
            except StudyError as e:
                assert "\n" not in str(e), str(e)[:200]
                kinds["refused"] += 1
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert kinds["refused"] > 2000 and kinds["ok"] > 50, kinds     # both paths exercised
    assert peak < 100e6, peak

"""Chaos test (issue 14): renders of one small study-sized job killed at random moments by
SIGKILL or SIGTERM and resumed until complete, and two writers racing on one output, end with
the result of a clean render and never a corrupt or half-written file.

Expectation: batch b always uses the random stream of (seed, b) and ``--resume`` continues at
the first missing batch, so however often a render is killed and resumed it traces exactly the
paths of the clean render; the only difference is the float32 rounding of the weighted merge
of the parts (|ΔH| <= 1e-5 · max H per merge, far below the Monte Carlo error of the job,
which is the statistical equality the issue asks for). After every kill the file on disk must
be a complete capture (or absent before the first checkpoint) whose sample count is a whole
number of batches, marked partial.

Default run: 1 job with 1 random interruption plus one race (~15 s). ``-m slow``: 20 jobs
(``REFNLOS_CHAOS_N`` overrides).
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from refnlos.io.hdf5 import read_capture
from refnlos.scene import dumps_toml
from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray
from refnlos.transport import render

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 12_000_000
BATCH = 100_000
SEED = 11


def _scene():
    return Scene(name="chaos", objects=(Segment((0.0, 0.2), (0.0, -0.2)),),
                 spads=SpadArray(count=8),
                 capture=CaptureSettings(bounce_min=3, bounce_max=3, n_bins=400, t_start_m=4.8,
                                         samples=SAMPLES, seed=SEED))


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    d = tmp_path_factory.mktemp("chaos")
    scene = d / "chaos.toml"
    scene.write_text(dumps_toml(_scene()), encoding="utf-8")
    clean = render(_scene(), batch_size=BATCH)
    return scene, clean


def _popen(scene, out, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-m", "refnlos", "render", str(scene), "-o", str(out),
         "--batch-size", str(BATCH), "--checkpoint-s", "0.2", "--no-progress", *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _check_file_on_disk(out):
    """After a kill: absent, or a complete capture of whole batches marked partial."""
    if not out.exists():
        return 0
    cap = read_capture(out)              # raises on a corrupt / half-written file
    assert cap.samples % BATCH == 0 and 0 < cap.samples <= SAMPLES
    assert np.all(np.isfinite(cap.H))
    if cap.samples < SAMPLES:
        assert cap.metadata["partial"] is True
    return cap.samples


def _chaos_job(scene, out, rng, interruptions):
    """Run the job to completion, interrupting it ``interruptions`` times at random moments;
    return (kills by signal name, processes started)."""
    kills = {"SIGKILL": 0, "SIGTERM": 0}
    started = 0
    for k in range(interruptions + 1):
        resume = out.exists()
        proc = _popen(scene, out, *(["--resume"] if resume else []))
        started += 1
        if k == interruptions:
            stdout, stderr = proc.communicate(timeout=300)
            assert proc.returncode == 0, (stdout, stderr)
            break
        time.sleep(rng.uniform(0.3, 3.0))
        sig = rng.choice([signal.SIGKILL, signal.SIGTERM])
        if proc.poll() is None:
            proc.send_signal(sig)
            kills[signal.Signals(sig).name] += 1
        stdout, stderr = proc.communicate(timeout=120)
        assert "Traceback" not in stderr, stderr
        if sig == signal.SIGTERM and proc.returncode not in (0, -signal.SIGTERM):
            # (-SIGTERM: stopped while Python was still starting, before the handlers)
            assert proc.returncode == 143, (proc.returncode, stderr)
        _check_file_on_disk(out)
    return kills, started


def _assert_like_clean(out, clean):
    cap = read_capture(out)
    assert cap.samples == SAMPLES and cap.metadata["partial"] is False
    scale = float(np.abs(clean.H).max())
    assert np.max(np.abs(cap.H.astype(np.float64) - clean.H)) <= 1e-5 * scale
    assert abs(float(cap.H.sum()) / float(clean.H.sum()) - 1) < 1e-5
    leftovers = sorted(n for n in os.listdir(out.parent) if n.startswith(f".{out.name}."))
    assert leftovers == [], leftovers        # no temporary or lock file left behind


def _race(scene, out, clean):
    """Two writers on one output: one renders, the other is refused at once (or, if it
    started after the first finished, renders the same result); the file is never corrupt."""
    a = _popen(scene, out)
    b = _popen(scene, out)
    (oa, ea), (ob, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    codes = sorted([a.returncode, b.returncode])
    assert codes in ([0, 0], [0, 1]), (codes, ea, eb)
    if codes == [0, 1]:
        refused = ea if a.returncode == 1 else eb
        assert "another refnlos process" in refused and "Traceback" not in refused
    _assert_like_clean(out, clean)
    return codes


def _run(job, tmp_path, n_jobs, interruptions, seed=1234):
    scene, clean = job
    rng = random.Random(seed)
    total = {"SIGKILL": 0, "SIGTERM": 0}
    for j in range(n_jobs):
        out = tmp_path / f"job{j}" / "c.h5"
        out.parent.mkdir()
        kills, _ = _chaos_job(scene, out, rng, interruptions)
        for k, v in kills.items():
            total[k] += v
        _assert_like_clean(out, clean)
    race = _race(scene, tmp_path / "race.h5", clean)
    print(f"chaos: {n_jobs} jobs, {total['SIGKILL']} SIGKILL + {total['SIGTERM']} SIGTERM, "
          f"race exit codes {race}: all equal to the clean render")
    return total


def test_chaos_short(job, tmp_path):
    _run(job, tmp_path, n_jobs=1, interruptions=1)


@pytest.mark.slow
def test_chaos_long(job, tmp_path):
    n = int(os.environ.get("REFNLOS_CHAOS_N", "20"))
    total = _run(job, tmp_path, n_jobs=n, interruptions=3, seed=99)
    assert sum(total.values()) >= n       # the interruptions really happened

"""Long renders lose nothing: atomic checkpoints (partial H + sample count), SIGKILL leaves the
last checkpoint readable, ``--resume`` continues with the same per-batch seeds to the same
result as an uninterrupted render, Ctrl-C (SIGINT) keeps the result so far (exit status 130)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from refnlos.checkpointing import ResumeError, merge_captures, render_to_file
from refnlos.io.hdf5 import read_capture
from refnlos.scene import dumps_toml
from refnlos.scene.model import CaptureSettings, Scene, Segment, SpadArray
from refnlos.transport import render

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 30_000_000  # long enough (several seconds) to be interrupted mid-run
BATCH = 50_000


def _scene(samples=SAMPLES):
    # connect: a bounce-3-only render with the default (auto) is the quadrature alone and does
    # not trace paths, so it would finish at once
    return Scene(name="ckpt", objects=(Segment((0.0, 0.2), (0.0, -0.2)),),
                 spads=SpadArray(count=8),
                 capture=CaptureSettings(bounce_min=3, bounce_max=3, n_bins=400, t_start_m=4.8,
                                         samples=samples, seed=5, estimator="connect"))


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "ckpt.toml"
    p.write_text(dumps_toml(_scene()), encoding="utf-8")
    return p


def _start(scene_file, out, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-m", "refnlos", "render", str(scene_file), "-o", str(out),
         "--batch-size", str(BATCH), "--checkpoint-s", "0.5", "--no-progress", *extra],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(proc, out, timeout=60.0):
    t0 = time.monotonic()
    while not out.exists():
        if proc.poll() is not None:
            raise AssertionError(f"render ended before a checkpoint: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("no checkpoint written")
        time.sleep(0.05)


def _check_partial(cap):
    assert 0 < cap.samples < SAMPLES
    assert cap.samples % BATCH == 0                      # whole batches only
    assert cap.metadata["batch_size"] == BATCH
    assert np.all(np.isfinite(cap.H)) and cap.H.sum() > 0


def test_render_to_file_writes_checkpoints(tmp_path):
    out = tmp_path / "cap.h5"
    seen = []
    import refnlos.io.hdf5 as h5

    orig = h5.write_capture

    def spy(path, capture, **kw):
        orig(path, capture, **kw)
        seen.append(read_capture(path).samples)          # a complete file after every write

    h5.write_capture = spy
    try:
        cap = render_to_file(_scene(200_000), out, checkpoint_s=1e-9, batch_size=50_000)
    finally:
        h5.write_capture = orig
    assert seen[:4] == [50_000, 100_000, 150_000, 200_000]   # one checkpoint per batch
    assert cap.samples == 200_000 and read_capture(out).samples == 200_000
    assert not (tmp_path / "cap.h5.tmp").exists()
    ref = render(_scene(200_000), batch_size=50_000)
    # the checkpointed file is the render (same seeds; float atomics of the worker threads may
    # change the last bits, see tests/hard/test_reproducibility.py)
    H = read_capture(out).H
    assert np.max(np.abs(H - ref.H)) <= 1e-6 * float(np.abs(ref.H).max())


def test_sigkill_leaves_last_checkpoint_readable(tmp_path, scene_file):
    out = tmp_path / "cap.h5"
    proc = _start(scene_file, out)
    _wait_for_checkpoint(proc, out)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    cap = read_capture(out)
    _check_partial(cap)
    assert cap.metadata.get("batches_done", cap.samples // BATCH) == cap.samples // BATCH


def test_resume_after_sigkill_matches_uninterrupted(tmp_path, scene_file):
    out = tmp_path / "cap.h5"
    proc = _start(scene_file, out)
    _wait_for_checkpoint(proc, out)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    partial = read_capture(out)
    _check_partial(partial)
    proc = _start(scene_file, out, "--resume")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    resumed = read_capture(out)
    assert resumed.samples == SAMPLES and resumed.metadata.get("resumed") is True
    full = render(_scene(), batch_size=BATCH)
    # same seeds per batch: the same paths; only the float32 merge of the two parts rounds
    scale = float(np.abs(full.H).max())
    assert np.max(np.abs(resumed.H - full.H)) <= 1e-5 * scale
    assert np.allclose(resumed.H.sum(), full.H.sum(), rtol=1e-6)


def test_sigint_keeps_result_so_far(tmp_path, scene_file):
    out = tmp_path / "cap.h5"
    proc = _start(scene_file, out)
    _wait_for_checkpoint(proc, out)
    time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr
    cap = read_capture(out)
    _check_partial(cap)
    assert cap.metadata["interrupted"] is True
    assert "interrupted" in stdout


def test_resume_rejects_other_render(tmp_path):
    out = tmp_path / "cap.h5"
    render_to_file(_scene(100_000), out, checkpoint_s=0, batch_size=50_000)
    with pytest.raises(ResumeError, match="seed"):
        render_to_file(_scene(200_000), out, resume=True, seed=99, batch_size=50_000)
    with pytest.raises(FileNotFoundError):
        render_to_file(_scene(), tmp_path / "missing.h5", resume=True)
    # already complete: nothing to do
    again = render_to_file(_scene(100_000), out, resume=True)
    assert again.samples == 100_000


def test_merge_weights_by_samples():
    a = render(_scene(100_000), seed=1)
    b = render(_scene(300_000), seed=2)
    m = merge_captures(a, b)
    assert m.samples == 400_000
    want = (a.H.astype(np.float64) * 1 + b.H.astype(np.float64) * 3) / 4
    assert np.allclose(m.H, want, rtol=1e-6, atol=1e-12)


def test_resume_rejects_other_temporal_profile(tmp_path):
    from refnlos.transport import GaussianProfile

    out = tmp_path / "cap.h5"
    render_to_file(_scene(100_000), out, checkpoint_s=0, batch_size=50_000,
                   emitter_profile=GaussianProfile(0.03))
    with pytest.raises(ResumeError, match="emitter_profile"):
        render_to_file(_scene(200_000), out, resume=True, batch_size=50_000)
    with pytest.raises(ResumeError, match="emitter_profile"):
        render_to_file(_scene(200_000), out, resume=True, batch_size=50_000,
                       emitter_profile=GaussianProfile(0.05))
    done = render_to_file(_scene(200_000), out, resume=True, batch_size=50_000,
                          emitter_profile=GaussianProfile(0.03))
    assert done.samples == 200_000

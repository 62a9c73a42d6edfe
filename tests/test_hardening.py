"""Issue 14, case by case: every command refuses bad values and unusable outputs with one line
before any work, never loses finished work (signals, failed checkpoint writes, concurrent
writers), never writes NaN/inf with exit status 0, and resumes only its own render.

Each test asserts against an independent expectation: the value the user typed must appear in
the message, files must be unchanged byte for byte, partial results must agree with a clean
render within the Monte Carlo error, sizes follow from the shapes.
"""
from __future__ import annotations

import dataclasses
import errno
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from refnlos import api
from refnlos.checkpointing import (CheckpointWarning, render_fingerprint,
                                   render_hash, render_to_file)

from _cli_helpers import cli, scene_and_capture, tiny_scene
from refnlos.io._atomic import (atomic_path, lock_path_for, output_lock,
                                remove_stale_temporaries, tmp_path_for)
from refnlos.io.hdf5 import CaptureFileError, read_capture
from refnlos.scene import dumps_toml
from refnlos.scene.errors import SceneError
from refnlos.scene.model import (Box, Mirror, Segment)
from refnlos.transport import resources
from refnlos.transport.render import (PrecisionWarning, check_render_memory, render,
                                      translate_scene)

ROOT = Path(__file__).resolve().parents[1]
GRID = ["--grid", "24x16", "--extent", "-0.6", "0.6", "-0.5", "0.5"]


def _scene(samples=20_000, **cap):
    return tiny_scene(name="hard-tiny", samples=samples, **cap)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return scene_and_capture(tmp_path_factory.mktemp("hard"), _scene())


def one_line(rc, err, *needles, status=2):
    assert rc == status, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


# == 1. one validation of every option value ==================================================
@pytest.mark.parametrize("args, needles", [
    (["--gate-time-m", "-1"], ["--gate-time-m", "gate_time_m = -1.0", "non-negative"]),
    (["--checkpoint-s", "-1"], ["--checkpoint-s", "'-1'", ">= 0"]),
    (["--checkpoint-s", "nan"], ["--checkpoint-s", "'nan'", "finite"]),
    (["--seed", "-1"], ["--seed", "'-1'", "non-negative 64-bit"]),
    (["--seed", str(1 << 64)], ["--seed", str(1 << 64), "non-negative 64-bit"]),
    (["--threads", "100000"], ["threads", "100000", "[1, 1024]"]),
    (["--extent", "0", "1e300", "0", "1"], ["--extent", "1e+300", "±1e+06 m"]),
    (["--grid", "100000x100000"], ["--grid", "[100000, 100000]", "[1, 65536]"]),
    (["--grid", "60000x60000"], ["--grid", "3600000000 voxels"]),
    (["--samples", "1e16"], ["--samples", "10000000000000000", "positive number"]),
])
def test_bad_option_values_are_one_line_errors_before_work(capsys, files, tmp_path, args,
                                                           needles):
    d, scene, _ = files
    out = tmp_path / "x.h5"
    cmd = "run" if args[0] in ("--gate-time-m", "--extent", "--grid") else "render"
    target = tmp_path / "o" if cmd == "run" else out
    t0 = time.perf_counter()
    rc, _, err = cli(capsys, cmd, scene, "-o", target, "--no-progress", *args)
    one_line(rc, err, *needles)
    assert time.perf_counter() - t0 < 5.0
    assert not out.exists() and not (tmp_path / "o" / "capture.h5").exists()


def test_reconstruct_values_share_the_scene_rules(capsys, files, tmp_path):
    """The same rule and message from the CLI, the API and a scene file."""
    d, scene, cap_path = files
    rc, _, err = cli(capsys, "reconstruct", cap_path, "-o", tmp_path / "i.npy",
                     "--extent", "0", "1e300", "0", "1")
    line = one_line(rc, err, "--extent", "reconstruction.extent")
    assert not (tmp_path / "i.npy").exists()
    with pytest.raises(SceneError) as api_err:
        api.reconstruct(read_capture(cap_path), extent=(0, 1e300, 0, 1))
    text = dumps_toml(_scene()).replace("extent = [-0.6, 0.6, -0.5, 0.5]",
                                        "extent = [0, 1e300, 0, 1]")
    assert "1e300" in text
    from refnlos.scene import loads_toml

    with pytest.raises(SceneError) as file_err:
        loads_toml(text, source="s.toml")
    rule = "must have coordinates within ±1e+06 m"
    assert rule in line and rule in str(api_err.value) and rule in str(file_err.value)
    rc, _, err = cli(capsys, "reconstruct", cap_path, "-o", tmp_path / "i.npy",
                     "--gate-time-m", "-1")
    one_line(rc, err, "--gate-time-m", "non-negative")


def test_scene_file_messages_match_the_value(tmp_path):
    from refnlos.scene import loads_flatland_json, loads_toml

    text = dumps_toml(_scene()).replace("bounce_max = 3", "bounce_max = 1000000000")
    with pytest.raises(SceneError, match=r"bounce_max = 1000000000: must be a bounce index in "
                                         r"\[1, 1000\]"):
        loads_toml(text)
    text = dumps_toml(_scene()).replace("resolution = [24, 16]", "resolution = [100000, 100000]")
    with pytest.raises(SceneError, match=r"two integers in \[1, 65536\]"):
        loads_toml(text)
    src = sorted((ROOT / "scenes" / "flatland" / "article_scenes").rglob("*.json"))[0]
    flat = json.loads(src.read_text(encoding="utf-8-sig"))
    flat["capture"]["num_spads"] = 64.5
    with pytest.raises(SceneError, match=r"num_spads = 64\.5: .*fractional number 64\.5"):
        loads_flatland_json(json.dumps(flat))


def test_noise_errors_name_the_option(capsys, files, tmp_path):
    d, scene, cap = files
    out = tmp_path / "n.h5"
    rc, _, err = cli(capsys, "noise", cap, "-o", out, "--dark-counts", "1e300")
    one_line(rc, err, "--dark-counts", "1e+300", "[0, 1e+15]")
    rc, _, err = cli(capsys, "noise", cap, "-o", out, "--pileup-cycles", "2.5")
    one_line(rc, err, "--pileup-cycles", "2.5", "integer")
    rc, _, err = cli(capsys, "noise", cap, "-o", out, "--photons", "-3")
    one_line(rc, err, "--photons", "-3")
    rc, _, err = cli(capsys, "noise", cap, "-o", out, "--seed", "-1")
    one_line(rc, err, "--seed", "'-1'")
    assert not out.exists()
    # the largest accepted dark count rate still gives a finite file
    rc, _, err = cli(capsys, "noise", cap, "-o", out, "--dark-counts", "1e15", "--photons", "1e3")
    assert rc == 0, err
    H = read_capture(out).H
    assert np.all(np.isfinite(H)) and abs(H.mean() / 1e15 - 1) < 1e-3


# == 2. output paths checked before any work ===================================================
def test_outputs_that_destroy_inputs_are_refused(capsys, files, tmp_path):
    d, scene, cap = files
    before_cap, before_scene = cap.read_bytes(), scene.read_bytes()
    rc, _, err = cli(capsys, "reconstruct", cap, "-o", cap)
    one_line(rc, err, "is an input")
    rc, _, err = cli(capsys, "noise", cap, "-o", cap)
    one_line(rc, err, "is an input")
    rc, _, err = cli(capsys, "render", scene, "-o", scene)
    one_line(rc, err, str(scene), ".h5", ".toml")
    assert cap.read_bytes() == before_cap and scene.read_bytes() == before_scene


@pytest.mark.parametrize("cmd, name, needle", [
    ("render", "out.png", "a capture is written as .h5 / .hdf5, not .png"),
    ("reconstruct", "out.txt", "an image is written as"),
    ("show", "out.h5", "a scene picture is written as"),
])
def test_output_suffix_must_match_the_format(capsys, files, tmp_path, cmd, name, needle):
    d, scene, cap = files
    src = cap if cmd == "reconstruct" else scene
    rc, _, err = cli(capsys, cmd, src, "-o", tmp_path / name)
    one_line(rc, err, needle)
    assert not (tmp_path / name).exists()


def test_unusable_output_locations_fail_before_work(capsys, files, tmp_path):
    d, scene, cap = files
    folder = tmp_path / "existing.h5"
    folder.mkdir()
    rc, _, err = cli(capsys, "render", scene, "-o", folder)
    one_line(rc, err, "is an existing folder")
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    rc, _, err = cli(capsys, "render", scene, "-o", blocker / "sub" / "c.h5")
    one_line(rc, err, "is a file, not a folder")
    rc, _, err = cli(capsys, "run", scene, "-o", blocker)
    one_line(rc, err, "is an existing file, not a folder")
    # a folder where nothing can be created (root ignores chmod; /proc refuses everybody)
    t0 = time.perf_counter()
    rc, _, err = cli(capsys, "render", scene, "-o", "/proc/refnlos-test/c.h5",
                     "--samples", "100000000")
    one_line(rc, err, "cannot create the folder")
    assert time.perf_counter() - t0 < 5.0          # refused before the long render


def test_trailing_slash_names_a_folder_not_the_file(capsys, files, tmp_path):
    """``-o existing.h5/`` wrote existing.h5 (Path() drops the slash, #35 item 8)."""
    d, scene, cap = files
    out = tmp_path / "x.h5"
    rc, _, err = cli(capsys, "render", scene, "-o", str(out) + "/")
    one_line(rc, err, "ends with '/'", f"e.g. {out}")
    assert not out.exists()


def test_full_disk_is_an_environment_error(capsys, files, tmp_path, monkeypatch):
    """A full disk exits 1 in one line (the README's rule), not 2 with HDF5's multi-line text.
    HDF5 raises OSError without errno and puts ``errno = 28`` in its message (as it did on a
    200 KiB tmpfs, #35 item 8); a plain OSError(ENOSPC) is the same."""
    import refnlos.io.hdf5 as h5

    d, scene, cap = files
    h5py_text = ("Can't synchronously write data (file write failed: time = Fri Dec 25\n, "
                 "filename = 'x', file descriptor = 4, errno = 28, error message = 'No space "
                 "left on device')")
    for exc in (OSError(h5py_text), OSError(errno.ENOSPC, "No space left on device")):
        real = h5.write_capture

        def full(path, capture, *a, _exc=exc, **k):
            try:
                raise _exc
            except OSError as e:
                raise CaptureFileError(path, None, f"cannot write the file ({e})") from e

        monkeypatch.setattr(h5, "write_capture", full)
        rc, _, err = cli(capsys, "render", scene, "-o", tmp_path / "c.h5", "--samples", "1000",
                         "--no-progress")
        monkeypatch.setattr(h5, "write_capture", real)
        one_line(rc, err, "No space left on device", "free some space", status=1)


# == 3. resume only the same render =============================================================
def test_resume_refuses_other_mode_estimator_or_edited_scene(tmp_path, capsys):
    scene_file = tmp_path / "s.toml"
    scene_file.write_text(dumps_toml(_scene()), encoding="utf-8")
    out = tmp_path / "s.h5"
    base = ["render", scene_file, "-o", out, "--samples", "20000", "--batch-size", "10000",
            "--seed", "4", "--no-progress", "--checkpoint-s", "0"]
    rc, _, err = cli(capsys, *base[:5], "10000", *base[6:])
    assert rc == 0, err
    before = out.read_bytes()
    for extra, needle in ((["--mode", "confocal"], "mode"),
                          (["--estimator", "vicinity"], "estimator")):
        rc, _, err = cli(capsys, *base, "--resume", *extra)
        one_line(rc, err, "--resume", needle)
    edited = dataclasses.replace(_scene(), objects=(Segment((0.0, 0.25), (0.0, -0.2)),))
    scene_file.write_text(dumps_toml(edited), encoding="utf-8")
    rc, _, err = cli(capsys, *base, "--resume")
    one_line(rc, err, "--resume", "the scene")
    assert out.read_bytes() == before
    # a rewrite of the file that keeps the scene (comments, order) resumes
    scene_file.write_text("# same scene, new comment\n" + dumps_toml(_scene()), encoding="utf-8")
    rc, out_text, err = cli(capsys, *base, "--resume")
    assert rc == 0, err
    cap = read_capture(out)
    assert cap.samples == 20000 and cap.metadata["resumed"] is True
    # info reports the file's total sample count, not the last segment's
    rc, text, err = cli(capsys, "info", out)
    assert rc == 0 and json.loads(text)["samples"] == 20000


def test_render_hash_covers_what_changes_the_render():
    s = _scene()
    h = render_hash(render_fingerprint(s))
    assert h == render_hash(render_fingerprint(s, samples=999))     # sample count: no
    assert h == render_hash(render_fingerprint(dataclasses.replace(s, description="other")))
    for kw in (dict(mode="confocal"), dict(estimator="vicinity"), dict(seed=4),
               dict(extruded=True), dict(reproducible=True)):
        assert render_hash(render_fingerprint(s, **kw)) != h, kw
    assert render_hash(render_fingerprint(s.with_capture(n_bins=401))) != h


# == 4. unique temporary files, one writer per output ==========================================
def test_temporary_names_are_unique_and_stale_ones_removed(tmp_path):
    target = tmp_path / "cap.h5"
    names = {tmp_path_for(target).name for _ in range(50)}
    assert len(names) == 50 and all(n.startswith(".cap.h5.") and n.endswith(".h5")
                                    for n in names)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    stale = tmp_path / f".cap.h5.{dead}.0badc0de.tmp.h5"
    stale.write_bytes(b"x")
    mine = tmp_path_for(target)
    mine.write_bytes(b"y")          # a live writer's (this process) temp: kept
    assert remove_stale_temporaries(target) == 1
    assert not stale.exists() and mine.exists()
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"z")
    assert target.read_bytes() == b"z"


def test_second_writer_is_refused_while_the_first_keeps_its_result(tmp_path, files, capsys):
    d, scene, cap = files
    out = tmp_path / "shared.h5"
    code = ("import sys, time; sys.path.insert(0, %r)\n"
            "from refnlos.io._atomic import output_lock\n"
            "with output_lock(%r):\n    print('locked', flush=True); time.sleep(30)\n"
            % (str(ROOT), str(out)))
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, _, err = cli(capsys, "render", scene, "-o", out, "--no-progress")
        one_line(rc, err, "another refnlos process", f"pid {holder.pid}", status=1)
        rc, _, err = cli(capsys, "noise", cap, "-o", out)
        one_line(rc, err, "another refnlos process", status=1)
    finally:
        holder.kill()
        holder.wait()
    # the lock died with its holder: the output can be written now, and re-entrantly here
    with output_lock(out), output_lock(out):
        rc, _, err = cli(capsys, "render", scene, "-o", out, "--no-progress")
    assert rc == 0, err
    assert not lock_path_for(out).exists()
    # while this process holds it, another process cannot take it
    with output_lock(out):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode != 0 and "OutputLockedError" in r.stderr


# == 5. interruption keeps a correctly normalised, marked partial result ========================
SLOW = 40_000_000
BATCH = 50_000


def _start(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "refnlos", *map(str, args)], cwd=ROOT,
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def _wait_for(path, proc, timeout=60.0):
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout, "no file written"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def slow_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("slow")
    p = d / "slow.toml"
    # connect: bounce 3 alone with the default (auto) is the quadrature, which traces no
    # paths and finishes at once; these tests need a render that runs for seconds
    p.write_text(dumps_toml(_scene(SLOW, seed=5, estimator="connect")), encoding="utf-8")
    return p


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_keep_a_marked_partial_result(tmp_path, slow_scene, sig, status):
    out = tmp_path / "c.h5"
    proc = _start(["render", slow_scene, "-o", out, "--batch-size", BATCH, "--checkpoint-s",
                   "0.3", "--no-progress"])
    _wait_for(out, proc)
    ck = read_capture(out)                          # a checkpoint says it is partial
    assert ck.metadata["partial"] is True and ck.metadata["interrupted"] is True
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == status, (stdout, stderr)
    assert "Traceback" not in stderr
    cap = read_capture(out)
    assert cap.metadata["interrupted"] is True and cap.metadata["partial"] is True
    assert cap.metadata["interrupted_by"] == signal.Signals(sig).name
    assert 0 < cap.samples < SLOW and cap.samples % BATCH == 0
    assert f"interrupted by {signal.Signals(sig).name}" in stdout
    # correctly normalised: the per-path estimate of a clean render of the same paths
    clean = render(_scene(cap.samples, seed=5, estimator="connect"), batch_size=BATCH)
    scale = float(np.abs(clean.H).max())
    assert np.max(np.abs(cap.H - clean.H)) <= 1e-5 * scale


def test_run_after_ctrl_c_says_the_result_is_partial(tmp_path, slow_scene):
    out = tmp_path / "run"
    proc = _start(["run", slow_scene, "-o", out, "--batch-size", BATCH, "--no-progress", *GRID])
    _wait_for(out / "scene.png", proc)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (stdout, stderr)
    assert "partial" in stderr and "Traceback" not in stderr
    cap = read_capture(out / "capture.h5")
    assert cap.metadata["interrupted"] is True and 0 < cap.samples < SLOW
    assert (out / "image.npz").exists()


def test_failed_checkpoint_write_warns_and_the_render_goes_on(tmp_path, monkeypatch):
    from refnlos.io import hdf5

    real = hdf5.write_capture
    calls = []

    def flaky(path, cap, **kw):
        calls.append(cap.metadata.get("partial"))
        if len(calls) <= 2:
            raise CaptureFileError(path, None, "cannot write the file ([Errno 28] No space "
                                               "left on device)")
        return real(path, cap, **kw)

    monkeypatch.setattr(hdf5, "write_capture", flaky)
    out = tmp_path / "c.h5"
    with pytest.warns(CheckpointWarning, match="No space left"):
        cap = render_to_file(_scene(200_000), out, checkpoint_s=1e-9, batch_size=50_000)
    assert calls[:2] == [True, True] and calls[-1] is False    # two failed checkpoints, then ok
    assert cap.samples == 200_000 and read_capture(out).samples == 200_000
    ref = render(_scene(200_000), batch_size=50_000)
    assert np.max(np.abs(cap.H - ref.H)) <= 1e-5 * float(ref.H.max())


# == 6. memory ==================================================================================
def test_render_memory_counts_every_copy():
    n = 64 * 10_000_000
    total = check_render_memory("single", 1, 64, 10_000_000, 1 << 17, deterministic=True,
                                available=1 << 62)
    want = 8 * n + 4 * n + 2 * 4 * n + 8 * n + 256 * (1 << 17) + (64 << 20)
    assert total == want
    with pytest.raises(Exception, match=r"H written \(transposed block\)"):
        check_render_memory("single", 1, 64, 10_000_000, 1 << 17, available=1 << 30)


def test_available_memory_respects_cgroup_limits(tmp_path, monkeypatch):
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "memory.max").write_text(f"{3 << 30}\n")
    (v2 / "memory.current").write_text(f"{1 << 30}\n")
    v1 = tmp_path / "v1"
    v1.mkdir()
    (v1 / "memory.limit_in_bytes").write_text(f"{5 << 30}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{(5 << 30) - (1 << 29)}\n")
    monkeypatch.setattr(resources, "_cgroup_dirs", lambda root="": [(2, str(v2))])
    assert resources.cgroup_memory_left_bytes() == 2 << 30
    assert resources.available_memory_bytes() <= 2 << 30
    monkeypatch.setattr(resources, "_cgroup_dirs", lambda root="": [(2, str(v2)), (1, str(v1))])
    assert resources.cgroup_memory_left_bytes() == 1 << 29
    (v2 / "memory.max").write_text("max\n")
    monkeypatch.setattr(resources, "_cgroup_dirs", lambda root="": [(2, str(v2))])
    assert resources.cgroup_memory_left_bytes() is None


def test_available_memory_respects_ulimit_v():
    code = ("import resource, sys; sys.path.insert(0, %r)\n"
            "resource.setrlimit(resource.RLIMIT_AS, (3 << 30, resource.RLIM_INFINITY))\n"
            "from refnlos.transport import resources as r\n"
            "print(r.rlimit_as_left_bytes(), r.available_memory_bytes())" % str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    left, avail = map(int, out.stdout.split())
    assert 0 < left < 3 << 30 and avail <= left


@pytest.fixture
def huge_declared(tmp_path):
    """A < 2 MB file declaring H of (10^7, 64) float32 (2.4 GiB), never written (fill)."""
    import h5py

    src = read_capture_tiny(tmp_path)
    path = tmp_path / "huge.h5"
    with h5py.File(src, "r") as f, h5py.File(path, "w") as g:
        for k in f:
            if k != "H":
                f.copy(k, g)
        for k, v in f.attrs.items():
            g.attrs[k] = v
        g.create_dataset("H", shape=(10_000_000, 64), dtype=np.float32, chunks=(1 << 14, 64),
                         compression="gzip")
    assert path.stat().st_size < 2_000_000
    return path


def read_capture_tiny(tmp_path):
    p = tmp_path / "tiny.h5"
    api.save_capture(p, render(api.load_scene("Line"), samples=2_000))   # 64 SPADs
    return p


def test_info_on_a_huge_declared_H_is_fast(capsys, huge_declared):
    t0 = time.perf_counter()
    rc, out, err = cli(capsys, "info", huge_declared)
    assert rc == 0, err
    assert time.perf_counter() - t0 < 5.0
    info = json.loads(out)
    assert info["H_shape"] == [64, 10_000_000] and "not computed" in str(info["H_sum"])


def test_reader_checks_declared_size_before_reading(huge_declared, monkeypatch):
    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 1 << 30)
    t0 = time.perf_counter()
    with pytest.raises(CaptureFileError, match=r"dataset 'H'.*reading H of shape "
                                               r"\(10000000, 64\).*needs"):
        read_capture(huge_declared)
    assert time.perf_counter() - t0 < 2.0


# == 7. precision far from the origin ===========================================================
@pytest.mark.parametrize("offset", [1e4, 1e6 - 10.0])
def test_scene_far_from_the_origin_renders_like_at_the_origin(offset):
    """Translation changes no path length: the same seed gives the same H (the scene is traced
    relative to its relay wall in float64), and the capture's points are moved back."""
    s = api.load_scene("Line")
    ref = render(s, samples=20_000, seed=4, batch_size=10_000)
    far = render(translate_scene(s, offset, -0.5 * offset), samples=20_000, seed=4,
                 batch_size=10_000)
    l1 = np.abs(far.H.astype(np.float64) - ref.H).sum() / np.abs(ref.H).sum()
    assert l1 < 1e-4, l1                         # was 12.5 % (1e4) and 148 % (1e6) in float32
    assert np.allclose(far.spad_points - ref.spad_points, [offset, -0.5 * offset], atol=1e-6)
    assert far.metadata["traced_offset_m"] == pytest.approx([offset + 0.0, -0.5 * offset],
                                                            abs=2.0)


def test_scene_near_the_origin_is_traced_unchanged_and_huge_scenes_warn():
    s = api.load_scene("Line")
    near = translate_scene(s, 50.0, 0.0)             # below the shift threshold
    cap = render(near, samples=2_000, seed=1)
    assert "traced_offset_m" not in cap.metadata
    big = dataclasses.replace(s, objects=s.objects + (Segment((900.0, -1.0), (900.0, 1.0)),))
    with pytest.warns(PrecisionWarning, match="float32 positions"):
        render(big, samples=1_000, seed=1)


# == 8. environment problems, junk outputs, suspicious scenes ====================================
def test_disk_full_on_reconstruct_is_one_line(capsys, files, tmp_path, monkeypatch):
    d, scene, cap = files

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)          # (image.npz: stored)
    rc, _, err = cli(capsys, "reconstruct", cap, "-o", tmp_path / "img.npz", *GRID)
    one_line(rc, err, "No space left on device", "free some space", status=1)
    assert sorted(os.listdir(tmp_path)) == []        # no temporary or partial file


def test_broken_pipe_on_info_has_no_traceback(files):
    d, scene, cap = files
    p = subprocess.run(f"{sys.executable} -m refnlos info {cap} | head -c 1", shell=True,
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)
    assert p.stdout == "{" and "Traceback" not in p.stderr and "Error" not in p.stderr, p.stderr


def test_fluence_without_seed_and_scenes_without_a_wall(capsys, files, tmp_path):
    d, scene, cap = files
    rc, out, err = cli(capsys, "render", scene, "-o", tmp_path / "c.h5", "--no-progress",
                       "--fluence", tmp_path / "f.png", "--samples", "20000")
    assert rc == 0, err
    assert (tmp_path / "f.png").stat().st_size > 0
    rc, _, err = cli(capsys, "render", "Cornell box", "-o", tmp_path / "cb.h5")
    one_line(rc, err, "no relay wall", "--fluence")
    rc, _, err = cli(capsys, "run", "Prism", "-o", tmp_path / "prism")
    one_line(rc, err, "no relay wall")
    rc, out, err = cli(capsys, "render", "Prism", "--fluence", tmp_path / "prism.png",
                       "--samples", "20000")
    assert rc == 0, err
    assert (tmp_path / "prism.png").stat().st_size > 0 and not (tmp_path / "cb.h5").exists()


def test_geometry_on_the_relay_wall_warns():
    from refnlos.scene.validate import SceneWarning

    s = _scene(2_000)
    (x0, y0), (x1, y1) = s.wall.p0, s.wall.p1
    piece = Segment((x0 + 0.3 * (x1 - x0), y0 + 0.3 * (y1 - y0)),
                    (x0 + 0.6 * (x1 - x0), y0 + 0.6 * (y1 - y0)))
    on_wall = dataclasses.replace(s, objects=s.objects + (piece,))
    with pytest.warns(SceneWarning, match="lie on the relay wall"):
        render(on_wall, samples=1_000)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)
        render(s, samples=1_000)                   # the plain scene: no warning


def test_laser_enclosed_in_a_mirror_box_warns():
    from refnlos.scene.validate import SceneWarning

    s = _scene(2_000)
    ox, oy = s.laser.origin
    box = Box(ox - 0.05, ox + 0.05, oy - 0.05, oy + 0.05, material=Mirror(1.0))
    with pytest.warns(SceneWarning, match="laser device's line of sight"):
        render(dataclasses.replace(s, objects=s.objects + (box,)), samples=1_000)


def test_api_applies_the_same_limits(files):
    """Seeds, counts and threads from Python meet the command line's rules."""
    from refnlos.transport.scene_data import TransportError

    d, scene, cap_path = files
    with pytest.raises(TransportError, match="seed: 18446744073709551616 must be a "
                                             "non-negative 64-bit integer"):
        render(_scene(1_000), seed=1 << 64)
    with pytest.raises(TransportError, match=r"threads: 100000 must be an integer in \[1, 1024\]"):
        render(_scene(1_000), threads=100_000)
    cap = read_capture(cap_path)
    with pytest.raises(ValueError, match="dark_counts_per_bin: 1e\\+300 must be at most 1e\\+15"):
        api.add_noise(cap, photons=10.0, dark_counts_per_bin=1e300)
    with pytest.raises(ValueError, match="seed: -1 must be a non-negative 64-bit integer"):
        api.add_noise(cap, photons=10.0, seed=-1)
    with pytest.raises(ValueError, match="jitter_fwhm_m: .* far longer than the capture"):
        api.add_noise(cap, jitter_fwhm_m=1e6)


def _read_stderr_until(proc, text, timeout=120.0) -> str:
    """What ``proc`` wrote on stderr up to (and including) the first ``text`` (raw reads: a
    progress bar ends its lines with carriage returns)."""
    import select

    fd, seen, t0 = proc.stderr.fileno(), b"", time.monotonic()
    while text.encode() not in seen:
        assert proc.poll() is None, seen.decode(errors="replace")
        assert time.monotonic() - t0 < timeout, f"no {text!r} on stderr: {seen!r}"
        if select.select([fd], [], [], 0.5)[0]:
            seen += os.read(fd, 65536)
    return seen.decode(errors="replace")


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_first_batch_is_interrupted_promptly(tmp_path, slow_scene, sig, status):
    """Ctrl-C (or SIGTERM) inside a long first kernel launch ends the command at once (the
    launch runs in a worker thread; main waited for the whole launch, 16 s here) and says
    nothing was kept.

    The signal is sent once the progress bar shows 0 of 2 batches (set-up done, the first
    launch begun; a fixed sleep hit the start-up on a slow machine, where the command rightly
    says only "interrupted") and the 50 M-path launch takes many seconds."""
    out = tmp_path / "c.h5"
    proc = subprocess.Popen([sys.executable, "-m", "refnlos", "render", str(slow_scene), "-o",
                             str(out), "--samples", "100000000", "--batch-size", "50000000"],
                            cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    head = _read_stderr_until(proc, "0/2")
    time.sleep(0.5)                      # inside the first launch
    assert proc.poll() is None
    t0 = time.perf_counter()
    proc.send_signal(sig)
    stdout, rest = proc.communicate(timeout=120)
    latency = time.perf_counter() - t0
    stderr = head + rest.decode(errors="replace")
    assert proc.returncode == status, stderr
    assert latency < 3.0, latency
    assert "before the first batch finished" in stderr and "Traceback" not in stderr
    assert not out.exists()


def test_threaded_launches_give_the_same_bits(tmp_path):
    """The interruptible (worker-thread) launches of render_to_file trace the same paths:
    with float64 accumulation the result equals render()'s bit for bit."""
    a = render_to_file(_scene(200_000), tmp_path / "a.h5", checkpoint_s=0, batch_size=50_000,
                       reproducible=True)
    b = render(_scene(200_000), batch_size=50_000, reproducible=True)
    assert np.array_equal(a.H, b.H)


def test_threads_option_covers_the_command_and_is_restored(capsys, files, tmp_path,
                                                           monkeypatch):
    """``--threads 1``: the render's launches and the imaging run on one worker thread; after
    the command Dr.Jit's pool is back to its size (an in-process caller is not left on one)."""
    import drjit as dr

    import refnlos.api as api

    d, scene, _ = files
    seen = {}
    rec = api.reconstruct

    def spy(*a, **k):
        seen["reconstruct"] = int(dr.thread_count())
        return rec(*a, **k)

    monkeypatch.setattr(api, "reconstruct", spy)
    before = int(dr.thread_count())
    rc, _, err = cli(capsys, "run", scene, "-o", tmp_path / "o", "--no-progress",
                     "--samples", "2000", "--threads", "1")
    assert rc == 0, err
    assert seen == {"reconstruct": 1}
    assert int(dr.thread_count()) == before

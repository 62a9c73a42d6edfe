"""tal-format HDF5 captures: exact round trips, tal interoperability, malformed files, atomicity."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from refnlos.capture import Capture
from refnlos.io import hdf5
from refnlos.io.hdf5 import CaptureFileError, read_capture, write_capture

from _io_captures import build_capture

MODES = ("single", "confocal", "exhaustive")
TAL_KEYS = {"H", "H_format", "sensor_xyz", "sensor_grid_xyz", "sensor_grid_normals",
            "sensor_grid_format", "laser_xyz", "laser_grid_xyz", "laser_grid_normals",
            "laser_grid_format", "delta_t", "t_start", "t_accounts_first_and_last_bounces",
            "scene_info"}


def assert_same_capture(a: Capture, b: Capture):
    assert b.mode == a.mode
    assert b.H.dtype == np.float32 and b.H.shape == a.H.shape
    assert np.array_equal(b.H.view(np.uint32), a.H.view(np.uint32))  # bit for bit
    for name in ("spad_points", "spad_normals", "laser_points", "laser_normals",
                 "laser_origin", "sensor_origin"):
        assert np.array_equal(getattr(b, name), getattr(a, name)), name
    assert b.delta_t_m == a.delta_t_m and b.t_start_m == a.t_start_m
    assert b.first_and_last is a.first_and_last
    assert b.samples == a.samples


# ---------------------------------------------------------------------------------------------
# round trips and layout
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_round_trip_is_exact(tmp_path, make_capture, mode):
    cap = make_capture(mode, first_and_last=(mode != "confocal"))
    path = tmp_path / f"{mode}.h5"
    write_capture(path, cap, scene_text="name = 'x'\n[capture]\nmode = 'single'\n",
                  scene_format="refnlos-toml")
    back = read_capture(path)
    assert_same_capture(cap, back)
    want = dict(cap.metadata, scene_text="name = 'x'\n[capture]\nmode = 'single'\n",
                scene_format="refnlos-toml")
    assert back.metadata == want
    assert type(back.metadata["big"]) is int and back.metadata["tiny"] == 1e-5
    assert "scene_text" not in cap.metadata  # the capture passed in is not modified


@pytest.mark.parametrize("mode", MODES)
def test_file_layout_is_tal(tmp_path, make_capture, mode):
    cap = make_capture(mode)
    path = tmp_path / "c.h5"
    write_capture(path, cap)
    with h5py.File(path, "r") as f:
        assert set(f.keys()) == TAL_KEYS  # tal's reader rejects any other top-level key
        H = f["H"][()]
        fmt = int(f["H_format"][0])
        assert h5py.check_enum_dtype(f["H_format"].dtype)["T_Si"] == 3
        assert f["sensor_grid_xyz"].shape == (cap.n_spads, 3)
        assert f["laser_grid_xyz"].shape == (cap.n_lasers, 3)
        assert np.all(f["sensor_grid_xyz"][:, 2] == 0) and f["laser_xyz"][2] == 0
        assert float(f["delta_t"][()]) == cap.delta_t_m
    if mode == "exhaustive":
        assert fmt == 4 and H.shape == (cap.n_bins, cap.n_lasers, cap.n_spads)  # T_Li_Si
        l, s, t = 2, 4, 17
        assert H[t, l, s] == cap.H[l, s, t]
    else:
        assert fmt == 3 and H.shape == (cap.n_bins, cap.n_spads)  # T_Si
        assert H[17, 4] == cap.H[4, 17]


def test_exhaustive_blockwise_transpose(tmp_path, make_capture, monkeypatch):
    # Force one laser row per block so the bounded-memory path is the one exercised.
    monkeypatch.setattr(hdf5, "_BLOCK_BYTES", 1)
    cap = make_capture("exhaustive", n_lasers=5)
    write_capture(tmp_path / "e.h5", cap)
    assert_same_capture(cap, read_capture(tmp_path / "e.h5"))


def test_compression_is_lossless(tmp_path, make_capture):
    cap = make_capture("single", n_bins=400)
    write_capture(tmp_path / "z.h5", cap, compression_level=4)
    with h5py.File(tmp_path / "z.h5", "r") as f:
        assert f["H"].compression == "gzip"
    assert_same_capture(cap, read_capture(tmp_path / "z.h5"))


# ---------------------------------------------------------------------------------------------
# malformed files
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def good_file(tmp_path):
    path = tmp_path / "good.h5"
    write_capture(path, build_capture("single"))
    return path


def _edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


def _expect(path, dataset, *words):
    with pytest.raises(CaptureFileError) as ei:
        read_capture(path)
    e = ei.value
    assert e.dataset == dataset
    msg = str(e)
    assert str(path) in msg and (dataset is None or f"'{dataset}'" in msg)
    for w in words:
        assert w in msg, msg
    return e


@pytest.mark.parametrize("name", ["H", "H_format", "sensor_grid_xyz", "laser_grid_xyz",
                                  "delta_t"])
def test_missing_dataset_is_named(good_file, name):
    _edit(good_file, lambda f: f.__delitem__(name))
    _expect(good_file, name, "missing")


def test_missing_device_when_times_include_it(good_file):
    _edit(good_file, lambda f: f.__delitem__("laser_xyz"))
    _expect(good_file, "laser_xyz", "t_accounts_first_and_last_bounces")


def test_wrong_shapes_are_named(tmp_path, good_file):
    def extra_spad(f):
        H = f["H"][()]
        del f["H"]
        f["H"] = np.concatenate([H, H[:, :1]], axis=1)
    _edit(good_file, extra_spad)
    _expect(good_file, "H", "sensor points", "sensor_grid_xyz has 6")

    p2 = tmp_path / "b.h5"
    write_capture(p2, build_capture("single"))

    def three_d(f):
        H = f["H"][()]
        del f["H"]
        f["H"] = H[:, :, None]
    _edit(p2, three_d)
    _expect(p2, "H", "T_Si needs 2 axes")

    p3 = tmp_path / "c.h5"
    write_capture(p3, build_capture("single"))

    def bad_grid(f):
        g = f["sensor_grid_xyz"][()]
        del f["sensor_grid_xyz"]
        f["sensor_grid_xyz"] = g[:, :2]
    _edit(p3, bad_grid)
    _expect(p3, "sensor_grid_xyz", "(N, 3)")


def test_nan_in_H_is_named(good_file):
    def poison(f):
        f["H"][7, 2] = np.nan
    _edit(good_file, poison)
    e = _expect(good_file, "H", "1 NaN")
    assert "[2, 7]" in str(e)  # refnlos order [spad, bin]


@pytest.mark.parametrize("value", [0, 9])
def test_unknown_H_format(good_file, value):
    def set_fmt(f):
        del f["H_format"]
        f["H_format"] = np.array([value], np.int32)
    _edit(good_file, set_fmt)
    _expect(good_file, "H_format", f"unknown value {value}", "T_Si (3)")


def test_bad_delta_t(good_file):
    def neg(f):
        del f["delta_t"]
        f["delta_t"] = -0.003
    _edit(good_file, neg)
    _expect(good_file, "delta_t", "positive")


def test_not_hdf5_and_missing_file(tmp_path):
    p = tmp_path / "notes.h5"
    p.write_text("this is not an HDF5 file\n")
    _expect(p, None, "not a readable HDF5 file")
    _expect(tmp_path / "absent.h5", None, "no such file")


def test_truncated_files_raise_capture_file_error(tmp_path, make_capture):
    src = tmp_path / "full.h5"
    write_capture(src, make_capture("exhaustive", n_bins=200))
    data = src.read_bytes()
    for frac in (0.02, 0.1, 0.3, 0.5, 0.8, 0.95):
        p = tmp_path / f"cut{frac}.h5"
        p.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(CaptureFileError) as ei:
            read_capture(p)
        assert str(p) in str(ei.value)
    p = tmp_path / "cut_last.h5"
    p.write_bytes(data[:-1])
    try:  # one byte short may still be readable (HDF5 pads); if not, it must be our error
        read_capture(p)
    except CaptureFileError:
        pass


# ---------------------------------------------------------------------------------------------
# atomic writes
# ---------------------------------------------------------------------------------------------


def test_crash_mid_write_keeps_previous_file(tmp_path, make_capture, monkeypatch):
    path = tmp_path / "cap.h5"
    first = make_capture("single", seed=1)
    write_capture(path, first)
    before = path.read_bytes()

    def boom(f, H, mode, level):
        f.create_dataset("H", data=np.zeros((3, 3), np.float32))  # partly written, then crash
        raise RuntimeError("simulated crash")
    monkeypatch.setattr(hdf5, "_write_H", boom)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_capture(path, make_capture("single", seed=2))
    assert path.read_bytes() == before
    assert not (tmp_path / "cap.h5.tmp").exists()
    assert_same_capture(first, read_capture(path))
    assert sorted(os.listdir(tmp_path)) == ["cap.h5"]


def test_kill_mid_write_keeps_previous_file(tmp_path):
    """A real SIGKILL in the middle of writing H: the target is still the old, complete file."""
    path = tmp_path / "cap.h5"
    first = build_capture("single", seed=5)
    write_capture(path, first)
    before = path.read_bytes()
    code = textwrap.dedent(f"""
        import os, signal, sys
        sys.path[:0] = {[str(Path(__file__).parent), os.getcwd()]!r}
        from _io_captures import build_capture
        from refnlos.io import hdf5
        real = hdf5._write_H
        def dying(f, H, mode, level):
            real(f, H, mode, level)
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        hdf5._write_H = dying
        hdf5.write_capture({str(path)!r}, build_capture("exhaustive", seed=6))
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=str(Path(__file__).parents[2]),
                          capture_output=True, timeout=120)
    assert proc.returncode == -9, proc.stderr.decode()
    assert path.read_bytes() == before
    assert_same_capture(first, read_capture(path))
    # the next write replaces the stale temporary file
    write_capture(path, first)
    assert not (tmp_path / "cap.h5.tmp").exists()


def test_unwritable_folder_is_capture_file_error(tmp_path, make_capture):
    with pytest.raises(CaptureFileError, match="cannot write"):
        write_capture(tmp_path / "no" / "such" / "dir.h5", make_capture("single"))


def test_nonfinite_H_is_written_with_a_warning_and_read_on_request(tmp_path, make_capture):
    cap = make_capture("confocal")
    cap.H[1, 4] = np.inf
    with pytest.warns(hdf5.CaptureFileWarning, match="1 NaN or infinite"):
        write_capture(tmp_path / "bad.h5", cap)
    with pytest.raises(CaptureFileError, match="allow_nonfinite=True"):
        read_capture(tmp_path / "bad.h5")
    with pytest.warns(hdf5.CaptureFileWarning):
        back = read_capture(tmp_path / "bad.h5", allow_nonfinite=True)
    assert np.array_equal(back.H.view(np.uint32), cap.H.view(np.uint32))
